"""Section 5 in numpy: rays, rules, filling, prisms, inversion and its fixes."""

import numpy as np
import pytest
from conftest import SHARED_DATA, core, read_mesh
from shapes import box_wall, flat_face, grid, plane_wall, ridge_face

MM = 1e-3


def bvh(vertices, triangles):
    from mathutils.bvhtree import BVHTree

    return BVHTree.FromPolygons(np.asarray(vertices).tolist(), np.asarray(triangles).tolist())


def build(face, wall, **rules):
    t = core.tissue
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
    hit = model.thickness.reason == core.tissue.HIT
    assert hit.mean() > 0.95
    err = np.abs(model.thickness.values - exact)[hit] / MM
    print(f"thickness error: median {np.median(err):.4f} mm, 95% {np.percentile(err, 95):.4f}"
          f" mm over {hit.sum()} vertices")
    # measured 0.0070 / 0.0112 mm (the goal 0.1 / 0.3 mm)
    assert np.median(err) < 0.008 and np.percentile(err, 95) < 0.013
    # The phantom's tissue is 10-40 mm; filled vertices sit in that range too.
    assert 0.009 < model.thickness.values.min() and model.thickness.values.max() < 0.045


def test_every_rule_gives_its_reason():
    t = core.tissue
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
    t = core.tissue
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
    t = core.tissue
    verts, tris = flat_face(n=9, half=0.01, z=-0.02)  # inside the box: the ray meets its back
    wall = box_wall(half=(0.2, 0.2, 0.05), centre=(0.0, 0.0, -0.05))
    seed = t.seed_surface(verts, tris)
    rays = t.cast_rays(seed, bvh(*wall))
    assert rays.back_facing.all()
    with pytest.raises(core.errors.FaceTissueError, match="no ray from the face"):
        t.thickness_from_rays(seed, rays)


def test_weighted_fill_does_not_leak_across_a_crease():
    """A vertex just past a 90-degree fold, rejected: its side is 30 mm, the other 10 mm."""
    t = core.tissue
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
    t = core.tissue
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


MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"
MOUTH_CORNERS = [61, 291, 78, 308]


@pytest.mark.bpy
@pytest.mark.skipif(not MEDIAPIPE_OBJ.exists(), reason=f"needs MediaPipe's face at {MEDIAPIPE_OBJ}")
def test_closed_lips_keep_their_thickness(registered):
    """MediaPipe's closed lips (a slit whose sides face each other) on a smooth wall 11.5 mm
    behind the face: the mouth corners' prisms keep their pillars."""
    t = core.tissue
    verts, tris = read_mesh(MEDIAPIPE_OBJ, 0.01)
    topo = t.topology(tris, len(verts))

    def smooth(x, k=30):
        for _ in range(k):
            total = np.stack([np.bincount(topo.rows, x[topo.cols, i], len(x)) for i in range(3)], 1)
            x = 0.5 * x + 0.5 * total / np.bincount(topo.rows, minlength=len(x))[:, None]
        return x

    normal = smooth(t.vertex_normals(verts, tris))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    wall = smooth(verts - 0.0115 * normal)
    centre = wall.mean(axis=0)
    wall = centre + (wall - centre) * [1.15, 1.0, 1.15]  # wide enough for the edge's rays
    model = build((verts, tris), (wall, tris))
    corner = np.isin(tris, MOUTH_CORNERS).any(axis=1)
    thickness = model.thickness.values[MOUTH_CORNERS] / MM
    assert int((model.inverted & corner).sum()) == 4 and (np.abs(thickness - 12.8) < 1.1).all()
    fix = t.fix_locally(verts, model.inner, tris, wall_of(wall, tris))
    ratio = pillar_ratio(verts, model.inner, fix.inner)
    print(f"MediaPipe on a smooth wall: {fix.summary}; mouth corners keep "
          f"{ratio[MOUTH_CORNERS].min():.0%}, every pillar {ratio.min():.0%} at least")
    assert fix.after == 0 and fix.shortened == 0
    assert ratio[MOUTH_CORNERS].min() > 0.95 and ratio.min() > 0.85
    assert abs(fix.mean_after / fix.mean_before - 1) < 0.01


def test_corner_jacobians_and_inversion():
    t = core.tissue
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


def wall_of(verts, tris):
    return core.tissue.Wall(bvh(verts, tris))


def pillar_ratio(outer, before, after):
    return np.linalg.norm(outer - after, axis=1) / np.linalg.norm(outer - before, axis=1)


@pytest.mark.bpy
def test_local_fix_keeps_the_thickness_where_scaling_thins_it():
    t = core.tissue
    verts, tris = ridge_face(slope=0.3)
    model = build((verts, tris), plane_wall())
    before = int(model.inverted.sum())
    assert before > 20
    scale = t.fix_by_scaling(verts, model.inner, tris)
    assert scale.after == 0 and scale.scale < 0.5
    assert scale.mean_after < 0.5 * scale.mean_before
    wall = wall_of(*plane_wall())
    local = t.fix_locally(verts, model.inner, tris, wall)
    print(f"ridge: {before} inverted; SCALE x{scale.scale:.3f} mean "
          f"{scale.mean_after / MM:.2f} mm; LOCAL mean {local.mean_after / MM:.2f} mm "
          f"of {local.mean_before / MM:.2f}; {local.summary}")
    assert local.after == 0 and local.turned > 0 and local.shortened == 0
    assert abs(local.mean_after / local.mean_before - 1) < 0.01
    assert pillar_ratio(verts, model.inner, local.inner).min() > 0.85
    moved = np.linalg.norm(local.inner - model.inner, axis=1) > 0
    assert moved.sum() < len(verts)  # only a region around the crest
    # keep='BONE': every inner point on the wall, the thickness as it falls.
    bone = t.fix_locally(verts, model.inner, tris, wall, keep='BONE')
    assert bone.after == 0 and bone.off_wall == 0
    np.testing.assert_allclose(bone.inner[:, 2], 0.0, atol=1e-6)
    with pytest.raises(core.errors.FaceTissueError, match="unknown keep"):
        t.fix_locally(verts, model.inner, tris, wall, keep='SKIN')


def folded_face():
    """A flat patch (1 mm grid) whose middle vertex slid 1.5 mm in its plane, past its
    neighbours: the triangles on that side flip, the fan folds flat over itself."""
    verts, tris = flat_face(n=7, half=0.003)
    k = 3 * 7 + 3  # the middle vertex
    verts[k] += [0.0015, 0.0, 0.0]
    return verts, tris, k


def test_fan_fronts_find_the_fold():
    t = core.tissue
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


@pytest.mark.bpy
def test_a_fold_of_the_face_is_reported_not_hidden():
    t = core.tissue
    verts, tris, k = folded_face()
    inner = verts - [0.0, 0.0, 0.005]
    wall = plane_wall(z=verts[:, 2].min() - 0.005)
    fix = t.fix_locally(verts, inner, tris, wall_of(*wall))
    assert fix.after > 0 and fix.unfixable > 0
    assert "the face folds over itself there" in fix.summary


def gaussian_ridge(kind):
    """The issue's steep ridge: a Gaussian 15 mm high, sigma 2.5 mm, on a 1 mm grid."""
    x, y, tris = grid(81, 81, -0.04, 0.04, -0.04, 0.04)
    r2 = {"ridge": x ** 2, "diagonal": ((x + y) / np.sqrt(2)) ** 2, "bump": x ** 2 + y ** 2}[kind]
    return np.stack([x, y, 0.015 * np.exp(-r2 / (2 * 0.0025 ** 2))], axis=1), tris


@pytest.mark.bpy
@pytest.mark.parametrize("kind, max_thickness, measured", [
    ("ridge", 0.0, 640), ("diagonal", 0.03, 824), ("bump", 0.0, 226)])
def test_steep_ridges_are_fixed_without_thinning(kind, max_thickness, measured):
    t = core.tissue
    verts, tris = gaussian_ridge(kind)
    wall = plane_wall(size=0.3, z=-0.01)
    model = build((verts, tris), wall, max_thickness=max_thickness)
    assert len(tris) == 12800 and int(model.inverted.sum()) == measured
    fix = t.fix_locally(verts, model.inner, tris, wall_of(*wall))
    ratio = pillar_ratio(verts, model.inner, fix.inner)
    print(f"{kind}, max {max_thickness * 1000:.0f} mm: {fix.summary}; shortest pillar "
          f"{ratio.min():.0%} of its length")
    assert fix.after == 0 and int(t.stored_inverted(verts, fix.inner, tris).sum()) == 0
    assert abs(fix.mean_after / fix.mean_before - 1) < 0.01  # measured within 0.1%
    assert ratio.min() > 0.85 and fix.shortened == 0


def test_tissue_mesh_layout_is_closed_and_readable(phantom_case):
    t = core.tissue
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
    t = core.tissue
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
