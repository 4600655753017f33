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
