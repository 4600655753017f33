"""Section 5 in numpy: rays, rules, filling, prisms, inversion and its fixes."""

import numpy as np
import pytest
from conftest import core
from shapes import box_wall, flat_face, grid, plane_wall, ridge_face

MM = 1e-3


def bvh(vertices, triangles):
    from mathutils.bvhtree import BVHTree

    return BVHTree.FromPolygons(np.asarray(vertices).tolist(), np.asarray(triangles).tolist())


def build(face, wall, **rules):
    t = core.prisms
    seed = t.seed_surface(*face)
    return t.build(seed, t.cast_rays(seed, bvh(*wall)), **rules)


@pytest.fixture(scope="module")
def phantom_case(phantom, phantom_import):
    """The phantom's CT skin in front (the face) and its analytic outer skull (the wall)."""
    wv, wt = core.phantom.ellipsoid_mesh(phantom.skull_centre, phantom.skull_outer, 256, 128)
    sv, sf = phantom_import.skin.vertices.astype(np.float64), phantom_import.skin.faces
    front = sf[(sv[sf][:, :, 1] < -0.04).all(axis=1)]
    used = np.unique(front)
    remap = np.full(len(sv), -1)
    remap[used] = np.arange(len(used))
    return (sv[used], remap[front]), (wv * MM, wt)


# -- small cases by hand --------------------------------------------------------------------------

def test_topology_of_two_triangles_by_hand():
    """Triangles 0 1 2 and 2 1 3 share the edge 1-2: five edges, four on the boundary in
    their triangle's winding."""
    topo = core.prisms.topology(np.array([[0, 1, 2], [2, 1, 3]]), 4)
    np.testing.assert_array_equal(topo.rows, [0, 0, 1, 1, 2, 1, 2, 2, 3, 3])
    np.testing.assert_array_equal(topo.cols, [1, 2, 2, 3, 3, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(topo.edges, [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]])
    np.testing.assert_array_equal(topo.boundary, [[0, 1], [1, 3], [2, 0], [3, 2]])
    seed = core.prisms.seed_surface(np.eye(4)[:, :3], np.array([[0, 1, 2], [2, 1, 3]]))
    np.testing.assert_array_equal(np.sort(seed.neighbours(1)), [0, 2, 3])
    assert seed.n == 4 and seed.neighbour_pairs()[0] is seed.topology.rows


def test_vertex_normals_weigh_each_triangle_by_its_angle():
    """A cube's corner, outward toward -x -y -z, its x edge 2 long: at the origin three
    right angles; at (0, 1, 0) atan(2) of the -z triangle and 45 degrees of the -x one."""
    t = core.prisms
    v = np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]])
    tris = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 3]])
    n = t.vertex_normals(v, tris)
    np.testing.assert_allclose(n[0], -np.ones(3) / np.sqrt(3), atol=1e-15)
    y = -(np.pi / 4 * np.array([1.0, 0, 0]) + np.arctan(2.0) * np.array([0, 0, 1.0]))
    np.testing.assert_allclose(n[2], y / np.linalg.norm(y), atol=1e-15)
    np.testing.assert_allclose(n[1], [0.0, -1 / np.sqrt(2), -1 / np.sqrt(2)], atol=1e-15)
    np.testing.assert_array_equal(n[4], 0.0)  # a vertex of no triangle: no normal
    # a triangle without area adds nothing, and its lone vertex gets no normal
    v2 = np.concatenate([v, [[7.0, 7, 7], [8, 8, 8], [9, 9, 9]]])
    n2 = t.vertex_normals(v2, np.concatenate([tris, [[5, 6, 7]]]))
    np.testing.assert_allclose(n2[:5], n, atol=1e-15)
    np.testing.assert_array_equal(n2[5:], 0.0)
    # nor one hanging off the corner (collinear with the origin): the corner's stays
    v3 = np.concatenate([v, [[-1.0, -1, -1], [-2, -2, -2]]])
    n3 = t.vertex_normals(v3, np.concatenate([tris, [[0, 5, 6]]]))
    np.testing.assert_allclose(n3[:5], n, atol=1e-15)


def book(alpha=60.0, beta=20.0, l1=1.0, l2=10.0):
    """Two triangles hinged on the y axis at the origin, unit normals alpha degrees toward
    +x and beta toward -x off +z, the second 10 times the first's area."""
    a, b = np.radians(alpha), np.radians(beta)
    v = np.array([[0.0, 0, 0], [0, 1, 0], l1 * np.array([np.cos(a), 0, -np.sin(a)]),
                  l2 * np.array([-np.cos(b), 0, -np.sin(b)])])
    n1, n2 = np.array([np.sin(a), 0, np.cos(a)]), np.array([-np.sin(b), 0, np.cos(b)])
    return v, np.array([[0, 2, 1], [0, 1, 3]]), n1, n2


def test_fan_fronts_of_a_hinge_aim_between_its_two_normals():
    """The best pillar at the hinge halves the 80 degrees between the normals: 20 degrees
    toward +x, cos 40 in front of both; the area-weighted normal leans to the large one."""
    t = core.prisms
    v, tris, n1, n2 = book()
    margin, direction = t.fan_fronts(v, tris)
    half = np.array([np.sin(np.radians(20)), 0, np.cos(np.radians(20))])
    np.testing.assert_allclose(margin, [np.cos(np.radians(40))] * 2 + [1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(direction, [half, half, n1, n2], atol=1e-12)
    # good enough from the start: the area-weighted normal kept
    start = 1.0 * n1 + 10.0 * n2
    start /= np.linalg.norm(start)
    enough = min(start @ n1, start @ n2)
    assert enough < np.cos(np.radians(40)) - 0.1
    margin, direction = t.fan_fronts(v, tris, enough=enough - 1e-9)
    np.testing.assert_allclose(margin[:2], enough, atol=1e-12)
    np.testing.assert_allclose(direction[0], start, atol=1e-12)
    # a given start, already enough
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    margin, direction = t.fan_fronts(v, tris, up, 0.3)
    np.testing.assert_allclose(margin, [np.cos(np.radians(60))] * 2 + [0.5, np.cos(0.349066)],
                               atol=1e-6)
    np.testing.assert_array_equal(direction, up)
    # the large triangle skipped (a sliver): the small one's normal alone
    margin, direction = t.fan_fronts(v, tris, skip=np.array([False, True]))
    np.testing.assert_allclose(margin, 1.0, atol=1e-12)
    np.testing.assert_allclose(direction[:3], [n1, n1, n1], atol=1e-12)
    # only vertex 2 looked at: the others get 1
    margin, direction = t.fan_fronts(v, tris, only=np.array([False, False, True, False]))
    np.testing.assert_allclose(margin, 1.0, atol=1e-12)
    np.testing.assert_allclose(direction[2], n1, atol=1e-12)
    margin, _d = t.fan_fronts(v, tris, skip=np.array([False, True]),
                              only=np.array([True, False, False, False]))
    np.testing.assert_allclose(margin[0], 1.0, atol=1e-12)
    # folded past upright (the normals 160 degrees apart the other way): -z in front of
    # both by cos 80; folded flat (antiparallel normals): nothing in front of both
    v, tris, _n1, _n2 = book(100.0, 100.0, 1.0, 1.0)
    margin, direction = t.fan_fronts(v, tris)
    assert margin[0] == pytest.approx(np.cos(np.radians(80)), abs=1e-9)
    np.testing.assert_allclose(direction[0], [0.0, 0.0, -1.0], atol=1e-9)
    v, tris, _n1, _n2 = book(90.0, 90.0, 1.0, 3.0)
    margin, _d = t.fan_fronts(v, tris)
    assert abs(margin[0]) < 1e-9


def min_norm_point(n):
    """The point of the triangle of three vectors nearest the origin: inside, on an
    edge or a corner, whichever is nearest of those that exist."""
    candidates = list(n)
    w = np.linalg.solve(n @ n.T, np.ones(3))
    if (w > 0).all():
        candidates.append((w / w.sum()) @ n)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        a, b = n[i], n[j]
        s = np.clip(-(a @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        candidates.append(a + s * (b - a))
    return min(candidates, key=np.linalg.norm)


def test_fan_fronts_of_an_uneven_pyramid_converge_on_the_best_direction():
    """An apex over three base points at 0, 100 and 230 degrees (radii 1, 2, 0.5): the
    best pillar is along the point of its normals' hull nearest the origin, in front of
    all three by that point's length (0.4301); 24 Frank-Wolfe steps come within 5e-5,
    8 steps short by 0.0075."""
    t = core.prisms
    ang, rad = np.radians([0.0, 100.0, 230.0]), np.array([1.0, 2.0, 0.5])
    v = np.r_[[[0.0, 0.0, 1.0]], np.c_[rad * np.cos(ang), rad * np.sin(ang), np.zeros(3)]]
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])
    p = v[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.linalg.norm(n, axis=1)[:, None]
    best = min_norm_point(n)
    margin, direction = t.fan_fronts(v, tris)
    gap = np.linalg.norm(best) - margin[0]
    assert 2e-5 < gap < 1e-4
    assert margin[0] == pytest.approx((n @ direction[0]).min(), abs=1e-12)
    np.testing.assert_allclose(direction[0], best / np.linalg.norm(best), atol=2e-4)
    short = np.linalg.norm(best) - t.fan_fronts(v, tris, iterations=8)[0][0]
    assert 0.005 < short < 0.01
    # enough asked for: the search stops there, as soon as it is reached
    assert 0.40 <= t.fan_fronts(v, tris, enough=0.40)[0][0] < 0.42


def test_given_normals_win_where_they_exist():
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    given = np.zeros((9, 3))
    given[0] = [0.0, 3.0, 4.0]  # made unit
    given[4] = [0.0, 0.0, 2.0]
    seed = t.seed_surface(verts, tris, normals=given)
    np.testing.assert_allclose(seed.normals[0], [0.0, 0.6, 0.8], atol=1e-15)
    np.testing.assert_allclose(seed.normals[1:], np.tile([0.0, 0, 1], (8, 1)), atol=1e-15)
    assert seed.triangles.dtype == np.int64 and seed.vertices.dtype == np.float64


def test_inward_faces_are_refused_past_half_their_vertices():
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    seed = t.seed_surface(verts, tris)
    t.check_outward(seed, np.array([0.0, 0.0, -0.05]))  # all outward
    t.check_outward(seed, np.array([0.0, 0.0, 0.01]))  # in the face's plane: none inward
    with pytest.raises(core.errors.FaceTissueError, match="inward .* at 100% of its vertices"):
        t.check_outward(seed, np.array([0.0, 0.0, 0.05]))
    # a wall centre above 4 of 9 vertices (x < 0) and below the rest: 44% inward, accepted
    tilted = seed.vertices.copy()
    tilted[:, 2] += np.where(verts[:, 0] < 0, -0.02, 0.02)
    seed4 = t.SeedSurface(tilted, seed.triangles, seed.normals, seed.topology)
    t.check_outward(seed4, np.array([0.0, 0.0, 0.0]))
    seed5 = t.SeedSurface(-tilted, seed.triangles, seed.normals, seed.topology)
    with pytest.raises(core.errors.FaceTissueError, match="at 67% of its vertices"):
        t.check_outward(seed5, np.array([0.0, 0.0, 0.0]))
    # exactly half inward is not past half; a vertex of no triangle (no normal) has no say
    v = np.array([[0.0, 0, 0.01], [1, 0, 0.01], [0, 1, -0.01], [1, 1, -0.01], [2, 2, -0.01]])
    normals = np.array([[0.0, 0, 1]] * 4 + [[0.0, 0, 0]])
    t.check_outward(t.SeedSurface(v, seed.triangles, normals, seed.topology), np.zeros(3))


def test_weighted_fill_weights_by_hand():
    """1 / distance times exp(-(angle / 30 degrees)^2); never below 1e-12, and coincident
    vertices as 1 nm apart."""
    t = core.prisms

    def unit(deg):
        r = np.radians(deg)
        return [np.sin(r), 0.0, np.cos(r)]

    v = np.array([[0.0, 0, 0], [0.002, 0, 0], [0, 0.001, 0], [1.0, 0, 0]])
    normals = np.array([unit(0), unit(30), unit(60), unit(180)])
    seed = t.SeedSurface(v, np.array([[0, 1, 2]]), normals, t.topology([[0, 1, 2]], 4))
    rows, cols = np.array([0, 0, 1, 0, 1]), np.array([1, 2, 2, 3, 0])
    w = t.fill_weights(seed, "WEIGHTED", rows, cols)
    want = [np.exp(-1) / 0.002, np.exp(-4) / 0.001, np.exp(-1) / np.hypot(0.002, 0.001),
            1e-12, np.exp(-1) / 0.002]
    np.testing.assert_allclose(w, want, rtol=1e-12)
    same = t.SeedSurface(np.r_[v[:3], v[:1]],
                         seed.triangles, np.array([unit(0)] * 4), seed.topology)
    assert t.fill_weights(same, "WEIGHTED", np.array([0]), np.array([3]))[0] == \
        pytest.approx(1e9, rel=1e-12)
    np.testing.assert_array_equal(t.fill_weights(seed, "UNIFORM", rows, cols), 1.0)
    assert len(t.fill_weights(seed, "UNIFORM")) == len(seed.topology.rows)


def test_fill_takes_the_least_bad_first_by_hand():
    """A 3 x 3 grid valued by index, vertices 1, 2, 5 bad: 1 and 5 (two bad neighbours
    each, two good) first from their good ones, 1 = (0 + 4) / 2, 5 = (4 + 8) / 2; then 2
    (no good neighbour before) from them: (2 + 6) / 2."""
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    seed = t.seed_surface(verts, tris)
    np.testing.assert_array_equal(np.sort(seed.neighbours(2)), [1, 5])
    values = np.arange(9.0)
    bad = np.isin(np.arange(9), [1, 2, 5])
    out, unreached = t.fill_from_neighbours(seed, values, bad, "UNIFORM")
    np.testing.assert_allclose(out, [0, 2, 4, 3, 4, 6, 6, 7, 8], atol=1e-15)
    assert not unreached.any() and bad.sum() == 3  # the caller's mask untouched
    # 4 bad as well: 0's corner ... 4 has 3 bad of 6 neighbours, 1 and 5 three of four
    bad[4] = True
    out, _u = t.fill_from_neighbours(seed, values, bad, "UNIFORM")
    np.testing.assert_allclose(out[4], np.mean([0, 3, 7, 8]), atol=1e-15)
    np.testing.assert_allclose(out[[1, 5]], [np.mean([0, out[4]]), np.mean([out[4], 8])],
                               atol=1e-15)


def test_rules_and_the_user_by_hand():
    """Five vertices of a fan: a hit, a miss, the back of the wall, too thick, a problem;
    the user's 3 mm on the miss; the rest filled."""
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    seed = t.seed_surface(verts, tris)
    d = np.full(9, 0.01)
    d[1], d[3] = np.inf, 0.02
    back = np.zeros(9, bool)
    back[2] = True
    problem = np.zeros(9, bool)
    problem[5] = True
    user = np.zeros(9)
    user[1], user[7] = 0.003, 0.05
    th = t.thickness_from_rays(seed, t.RayHits(d, back), max_thickness=0.015,
                               problem=problem, user=user, fill="UNIFORM")
    assert list(th.reason) == [t.HIT, t.USER, t.BACK_FACING + t.FILLED, t.TOO_THICK + t.FILLED,
                               t.HIT, t.PROBLEM + t.FILLED, t.HIT, t.USER, t.HIT]
    assert th.capped == 1 and th.no_source == 0
    np.testing.assert_allclose(th.values[[0, 1, 4, 6, 7, 8]],
                               [0.01, 0.003, 0.01, 0.01, 0.015, 0.01], rtol=1e-12)
    # 3 from its neighbours 0, 4, 6 and the user's capped 7: (3 x 10 + 15) / 4 mm
    np.testing.assert_allclose(th.values[3], 0.01125, rtol=1e-12)
    # no maximum: 3 is a hit, 7 the user's 50 mm uncapped
    th = t.thickness_from_rays(seed, t.RayHits(d, back), user=user, fill="UNIFORM")
    assert th.reason[3] == t.HIT and th.values[3] == 0.02 and th.capped == 0
    assert th.values[7] == 0.05


def test_tissue_summary_by_hand():
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    seed = t.seed_surface(verts, tris)
    th = t.Thickness(np.array([0.0105, 0.012, 0.02, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01]),
                     np.array([0, 11, 12, 0, 0, 0, 0, 0, 5]), no_source=0, capped=0)
    model = t.Tissue(seed, th, verts, np.array([True, False] * 4))
    assert model.summary == ("8 prisms, thickness 10.0-20.0 mm (mean 11.4), 2 of 9 vertices "
                             "filled, 4 inverted")
    th.no_source, th.capped = 3, 2
    assert model.summary.endswith("4 inverted; 3 given the median (no neighbour to fill from)"
                                  "; 2 user thicknesses capped at the maximum")


def test_a_tissue_mesh_edited_out_of_its_layout_is_refused():
    t = core.prisms
    verts, tris = flat_face(n=3, half=0.01)
    n, f = len(verts), len(tris)
    loops, starts = t.tissue_polygons(n, tris)
    points = np.concatenate([verts, verts - [0, 0, 0.01]])
    outer, inner, tri = t.read_prisms(points, loops, starts, f)
    np.testing.assert_array_equal(outer, verts)
    np.testing.assert_array_equal(tri, tris)
    # the inner triangles are the face's reversed, shifted by n; the sides' quads on the
    # boundary edges, each skin, bone, bone, skin
    np.testing.assert_array_equal(loops[3 * f:6 * f].reshape(-1, 3), tris[:, ::-1] + n)
    sides = loops[6 * f:].reshape(-1, 4)
    assert len(sides) == 8 and (sides[:, [1, 2]] - n == sides[:, [0, 3]]).all()
    np.testing.assert_array_equal(starts[:2 * f], np.arange(0, 6 * f, 3))
    err = core.errors.FaceTissueError
    with pytest.raises(err, match="prism layout"):
        t.read_prisms(points, loops, starts, 0)
    with pytest.raises(err, match="prism layout"):
        t.read_prisms(points, loops, starts[:2 * f - 1], f)
    t.read_prisms(points, loops[:6 * f], starts[:2 * f], f)  # the sides may go
    quad = np.insert(loops, 3, loops[0])  # the first face triangle made a quad
    with pytest.raises(err, match="no longer triangles"):
        t.read_prisms(points, quad, np.r_[starts[:1], starts[1:] + 1], f)
    swapped = loops.copy()
    swapped[3 * f] += 1  # an inner triangle no longer its face triangle's
    with pytest.raises(err, match="no longer pair"):
        t.read_prisms(points, swapped, starts, f)
    beyond = loops.copy()
    beyond[0] = n  # a face triangle with a bone vertex
    with pytest.raises(err, match="no longer pair"):
        t.read_prisms(points, beyond, starts, f)


def test_thickness_matches_the_exact_ray_ellipsoid_distance(phantom, phantom_case):
    face, wall = phantom_case
    model = build(face, wall)
    seed = model.seed
    exact = phantom.tissue_thickness(seed.vertices, -seed.normals)
    hit = model.thickness.reason == core.prisms.HIT
    assert hit.mean() > 0.95
    err = np.abs(model.thickness.values - exact)[hit] / MM
    print(f"thickness error: median {np.median(err):.4f} mm, 95% {np.percentile(err, 95):.4f}"
          f" mm over {hit.sum()} vertices")
    # measured 0.0070 / 0.0112 mm (the goal 0.1 / 0.3 mm)
    assert np.median(err) < 0.008 and np.percentile(err, 95) < 0.013
    # The phantom's tissue is 10-40 mm; filled vertices sit in that range too.
    assert 0.009 < model.thickness.values.min() and model.thickness.values.max() < 0.045


def test_every_rule_gives_its_reason():
    t = core.prisms
    verts, tris = flat_face(n=11, half=0.02, z=0.01)
    # The wall: three boxes side by side, the middle one (under the face's middle row)
    # 10 mm lower. Columns past x = 15 mm miss them all: no hit. The face stays flat, so
    # every pillar is vertical: 10 mm thick, 20 mm over the low box.
    boxes = [box_wall(half=(0.015, 0.099, 0.05), centre=(0.0, -0.101, -0.05)),
             box_wall(half=(0.015, 0.002, 0.05), centre=(0.0, 0.0, -0.06)),
             box_wall(half=(0.015, 0.099, 0.05), centre=(0.0, 0.101, -0.05))]
    wall_v = np.concatenate([b[0] for b in boxes])
    wall_t = np.concatenate([b[1] + 8 * k for k, b in enumerate(boxes)])
    x, y = verts[:, 0], verts[:, 1]
    seed = t.seed_surface(verts, tris)
    rays = t.cast_rays(seed, bvh(wall_v, wall_t))
    n = seed.n
    problem = np.zeros(n, bool)
    problem[(np.abs(x + 0.012) < 1e-9) & (np.abs(y + 0.012) < 1e-9)] = True
    user = np.zeros(n)
    user_vertex = np.flatnonzero((np.abs(x) < 1e-9) & (np.abs(y - 0.016) < 1e-9))
    user[user_vertex] = 0.004
    # A maximum between the 10 mm and the 20 mm: the middle row is too thick.
    inside = np.abs(x) <= 0.015
    middle = inside & (np.abs(y) < 1e-9)
    np.testing.assert_allclose(rays.distance[middle], 0.02, atol=1e-6)
    model = t.build(seed, rays, max_thickness=0.015, problem=problem, user=user)
    r = model.thickness.reason
    assert (r[~inside] == t.NO_HIT + t.FILLED).all()
    assert (r[middle] == t.TOO_THICK + t.FILLED).all() and middle.sum() == 7
    assert (r[problem] == t.PROBLEM + t.FILLED).all()
    assert r[user_vertex] == t.USER and model.thickness.values[user_vertex] == pytest.approx(0.004)
    hits = inside & ~problem & (user == 0) & ~middle
    assert (r[hits] == t.HIT).all()
    np.testing.assert_allclose(model.thickness.values[hits], 0.01, atol=1e-6)
    # Filled from neighbours: between the hits' 10 mm and the user's 4 mm.
    filled = r >= t.FILLED
    assert ((model.thickness.values[filled] >= 0.004 - 1e-9)
            & (model.thickness.values[filled] <= 0.01 + 1e-9)).all()


def test_max_thickness_rejects_and_nothing_thicker_remains():
    t = core.prisms
    verts, tris = ridge_face(slope=0.3)
    model = build((verts, tris), plane_wall(), max_thickness=0.02, fill="UNIFORM")
    r = model.thickness.reason
    assert (r == t.TOO_THICK + t.FILLED).sum() > 50
    assert model.thickness.values.max() <= 0.02 + 1e-12
    user = np.full(len(verts), 0.05)  # the artist asks for more than the maximum: capped
    capped = build((verts, tris), plane_wall(), max_thickness=0.02, user=user)
    assert capped.thickness.capped == len(verts) and capped.thickness.values.max() <= 0.02
    with pytest.raises(core.errors.FaceTissueError, match="every hit is thicker"):
        build((verts, tris), plane_wall(), max_thickness=0.005)


def test_back_of_the_wall_is_rejected():
    t = core.prisms
    verts, tris = flat_face(n=9, half=0.01, z=-0.02)  # inside the box: the ray meets its back
    wall = box_wall(half=(0.2, 0.2, 0.05), centre=(0.0, 0.0, -0.05))
    seed = t.seed_surface(verts, tris)
    rays = t.cast_rays(seed, bvh(*wall))
    assert rays.back_facing.all()
    with pytest.raises(core.errors.FaceTissueError, match="no ray from the face"):
        t.thickness_from_rays(seed, rays)


def test_weighted_fill_does_not_leak_across_a_crease():
    """A vertex just past a 90-degree fold, rejected: its side is 30 mm, the other 10 mm."""
    t = core.prisms
    x, y, tris = grid(9, 9, -0.008, 0.008, -0.008, 0.008)
    verts = np.stack([np.minimum(x, 0.0), y, -np.maximum(x, 0.0)], 1)  # right half bent down
    seed = t.seed_surface(verts, tris)
    values = np.where(x <= 1e-9, 0.01, 0.03)
    bad = np.zeros(seed.n, bool)
    target = int(np.flatnonzero((np.abs(x - 0.002) < 1e-9) & (np.abs(y) < 1e-9))[0])
    bad[target] = True
    uniform, _ = t.fill_from_neighbours(seed, values, bad, "UNIFORM")
    weighted, _ = t.fill_from_neighbours(seed, values, bad, "WEIGHTED")
    nb = seed.neighbours(target)
    assert uniform[target] == pytest.approx(values[nb].mean())
    assert uniform[target] < weighted[target] < 0.03
    assert 0.03 - weighted[target] < 0.5 * (0.03 - uniform[target])
    with pytest.raises(core.errors.FaceTissueError, match="unknown fill"):
        t.fill_weights(seed, "NEAREST")


def test_fill_runs_least_bad_first_until_none_remain():
    t = core.prisms
    verts, tris = flat_face(n=15)
    seed = t.seed_surface(verts, tris)
    values = np.full(seed.n, 0.01)
    bad = np.linalg.norm(verts[:, :2], axis=1) < 0.012  # a hole in the middle
    values[bad] = np.nan
    out, unreached = t.fill_from_neighbours(seed, values, bad, "UNIFORM")
    assert not unreached.any() and np.allclose(out, 0.01)
    # The same hole from rays: every vertex of it reached from its good neighbours.
    rays = t.RayHits(np.where(bad, np.inf, 0.01), np.zeros(seed.n, bool))
    th = t.thickness_from_rays(seed, rays)
    assert th.no_source == 0 and (th.reason[bad] == t.NO_HIT + t.FILLED).all()
    # A piece of face with no good vertex at all is given the median and reported.
    island_v, island_t = flat_face(n=5, half=0.005, z=0.05)
    both_v = np.concatenate([verts, island_v + [0.05, 0.0, 0.0]])
    both_t = np.concatenate([tris, island_t + len(verts)])
    seed = t.seed_surface(both_v, both_t)
    distance = np.full(seed.n, 0.01)
    distance[:len(verts)][bad] = 0.02
    distance[len(verts):] = np.inf  # the island's rays meet nothing
    model = t.build(seed, t.RayHits(distance, np.zeros(seed.n, bool)))
    assert model.thickness.no_source == 25
    np.testing.assert_allclose(model.thickness.values[len(verts):],
                               np.median(distance[:len(verts)]))
    assert "25 given the median (no neighbour to fill from)" in model.summary


def test_corner_jacobians_and_inversion():
    t = core.prisms
    outer = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1.0]])
    inner = outer - [0, 0, 1]
    tri = np.array([[0, 1, 2]])
    j = t.corner_jacobians(outer, inner, tri)
    np.testing.assert_allclose(j, 1.0)  # unit right prism: |e1 x e2| * height
    assert not t.inverted_prisms(outer, inner, tri).any()
    crossed = inner.copy()
    crossed[0] = [1.5, 0.2, 0.0]  # the first pillar leans past the second: inner flips
    assert t.inverted_prisms(outer, crossed, tri).all()
    assert t.inverted_prisms(outer, outer, tri).all()  # zero thickness: zero Jacobians


def folded_face():
    """A flat patch (1 mm grid) whose middle vertex slid 1.5 mm in its plane, past its
    neighbours: the triangles on that side flip, the fan folds flat over itself."""
    verts, tris = flat_face(n=7, half=0.003)
    k = 3 * 7 + 3  # the middle vertex
    verts[k] += [0.0015, 0.0, 0.0]
    return verts, tris, k


def test_fan_fronts_find_the_fold():
    t = core.prisms
    verts, tris = flat_face()
    margin, direction = t.fan_fronts(verts, tris)
    np.testing.assert_allclose(margin, 1.0)
    np.testing.assert_allclose(direction, np.tile([0.0, 0.0, 1.0], (len(verts), 1)), atol=1e-12)
    # A ridge of slope 0.3 either side: the crest's fans are in front of a vertical
    # pillar by cos(atan(0.3)), and the search finds it from the area-weighted normal.
    verts, tris = ridge_face(slope=0.3)
    margin, _d = t.fan_fronts(verts, tris)
    assert margin.min() == pytest.approx(np.cos(np.arctan(0.3)), abs=1e-3)
    verts, tris, k = folded_face()
    margin, _d = t.fan_fronts(verts, tris)
    assert margin[k] <= 1e-9 and margin.max() == pytest.approx(1.0)


def test_tissue_mesh_layout_is_closed_and_readable(phantom_case):
    t = core.prisms
    verts, tris = ridge_face()
    model = build((verts, tris), plane_wall())
    n, f = len(verts), len(tris)
    loops, starts = t.tissue_polygons(n, tris)
    np.testing.assert_array_equal(loops[:3 * f].reshape(-1, 3), tris)
    sizes = np.diff(np.append(starts, len(loops)))
    assert (sizes[:2 * f] == 3).all() and (sizes[2 * f:] == 4).all()
    # Closed and consistently oriented: every directed edge once, its reverse once.
    edges = []
    for s, k in zip(starts, sizes):
        poly = loops[s:s + k]
        edges += list(zip(poly, np.roll(poly, -1)))
    edges = set(map(tuple, edges))
    assert len(edges) == sum(sizes) and all((b, a) in edges for a, b in edges)
    allv = np.concatenate([verts, model.inner])
    outer, inner, tri = t.read_prisms(allv, loops, starts, f)
    np.testing.assert_array_equal(tri, tris)
    np.testing.assert_allclose(inner, model.inner)
    with pytest.raises(core.errors.FaceTissueError, match="prism layout"):
        t.read_prisms(allv[:-1], loops, starts, f)


def test_bad_faces_are_refused():
    t = core.prisms
    err = core.errors.FaceTissueError
    with pytest.raises(err, match="no polygons"):
        t.seed_surface(np.zeros((3, 3)), np.zeros((0, 3), int))
    verts, tris = flat_face()
    seed = t.seed_surface(verts, tris[:, ::-1])
    with pytest.raises(err, match="point inward"):
        t.check_outward(seed, np.array([0.0, 0.0, -0.05]))
    far = plane_wall()[0] + [1.0, 0, 0]
    seed = t.seed_surface(verts, tris)
    with pytest.raises(err, match="no ray from the face"):
        t.thickness_from_rays(seed, t.cast_rays(seed, bvh(far, plane_wall()[1])))


def test_reason_codes_are_the_documented_ones():
    """`ft_reason` as docs/guide-tissue.md gives it to scripts: 0 hit, 1 no hit, 2 back of
    the wall, 3 too thick, 4 problem vertex, 5 user thickness; +10 when filled."""
    t = core.prisms
    assert (t.HIT, t.NO_HIT, t.BACK_FACING, t.TOO_THICK, t.PROBLEM, t.USER, t.FILLED) == \
        (0, 1, 2, 3, 4, 5, 10)


def test_corner_jacobians_of_a_sheared_prism_far_from_the_origin():
    """Outer triangle (2 x 3 mm legs) at (10, 20, 30) m, inner one 4 mm below and 1 mm
    aside: every corner is twice the area times the height, 2 * 3 * 4 = 24 mm^3."""
    a = np.array([10.0, 20.0, 30.0])
    outer = a + np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0], [0.0, 0.003, 0.0]])
    inner = outer + np.array([0.001, 0.0, -0.004])
    j = core.prisms.corner_jacobians(outer, inner, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(j, np.full((1, 6), 24e-9), rtol=1e-7)
    flipped = core.prisms.corner_jacobians(outer, outer - (inner - outer), np.array([[0, 1, 2]]))
    np.testing.assert_allclose(flipped, np.full((1, 6), -24e-9), rtol=1e-7)


def test_every_ray_too_thick_is_refused_with_the_cap_and_the_thinnest():
    face = flat_face(n=5, half=0.01, z=0.012)
    wall = plane_wall(z=0.0)
    with pytest.raises(core.errors.FaceTissueError,
                       match=r"maximum thickness \(5\.0 mm; the thinnest is 12\.0 mm\)"):
        build(face, wall, max_thickness=0.005)


def test_fan_fronts_with_every_triangle_skipped_gives_the_untouched_answer():
    """Every triangle a sliver: no vertex has a fan, so each gets margin 1 (as a vertex of
    no triangle does), not a numpy casting error."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    t = np.array([[0, 1, 2], [1, 3, 2]])
    margin, direction = core.prisms.fan_fronts(v, t, skip=np.ones(2, bool))
    assert np.array_equal(margin, np.ones(4)) and direction.shape == (4, 3)
