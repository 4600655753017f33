"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""

import numpy as np
import pytest
from conftest import assert_annotations_resolve, core
from shapes import grid

MM = 1e-3


def patch(n=25, half=0.06):
    x, y, t = grid(n, n, -half, half, -half, half)
    return np.stack([x, y, np.zeros_like(x)], axis=1), t


def bump_target(half=0.09, n=121, height=0.02, sigma=0.025, hole=None):
    """A dense surface z = bump facing +z, optionally with a round hole."""
    x, y, t = grid(n, n, -half, half, -half, half)
    z = height * np.exp(-(x ** 2 + y ** 2) / (2 * sigma ** 2))
    v = np.stack([x, y, z], axis=1)
    if hole is not None:
        cx, cy, r = hole
        centre = v[t].mean(axis=1)
        t = t[np.hypot(centre[:, 0] - cx, centre[:, 1] - cy) > r]
    return v, t


def exact_bump_distance(p, height=0.02, sigma=0.025):
    """Vertical gap to the analytic bump: an upper bound of the distance, tight where flat."""
    return np.abs(p[:, 2] - height * np.exp(-(p[:, 0] ** 2 + p[:, 1] ** 2) / (2 * sigma ** 2)))


def run_fit(v, t, target, **settings):
    ad = core.adaptation
    nearest = ad.mesh_target(*target)
    return core.progress.run(ad.adapt(v, t, nearest, ad.Settings(**settings)))


@pytest.mark.bpy  # mathutils' BVHTree
def test_a_flat_patch_takes_the_shape_of_a_bump():
    v, t = patch()
    result = run_fit(v, t, bump_target())
    a = result.after
    print(f"patch onto a bump: {result.summary()}")
    assert result.before.p95 > 15 * MM  # the bump is 20 mm high
    assert a.median < 0.01 * MM and a.p95 < 0.05 * MM, result.summary()
    inner = core.adaptation.inner_vertices(t, len(v))
    assert np.percentile(exact_bump_distance(result.vertices[inner]), 95) < 0.25 * MM
    assert result.flipped == 0
    ratio = core.adaptation.edge_ratios(v, result.vertices, core.prisms.topology(t, len(v)).edges)
    assert np.mean((ratio > 0.5) & (ratio < 2.0)) == 1.0
    assert result.vertices.shape == v.shape  # same vertices, same order


@pytest.mark.bpy
def test_no_match_across_a_hole_or_the_targets_edge():
    v, t = patch()
    # A hole in the bump's side: the patch spans it smoothly instead of sinking into it.
    with_hole = run_fit(v, t, bump_target(hole=(0.03, 0.0, 0.012)))
    over = np.hypot(v[:, 0] - 0.03, v[:, 1]) < 0.008
    gap = exact_bump_distance(with_hole.vertices[over])
    print(f"over the hole: max {gap.max() / MM:.2f} mm from the surface the hole cut out")
    assert gap.max() < 1.0 * MM
    # A target smaller than the patch: the part beyond its edge is not pulled onto the edge.
    small = run_fit(v, t, bump_target(half=0.03, n=61))
    beyond = np.abs(v[:, 0]) > 0.045  # 15 mm and more beyond the target's edge at x = 30 mm
    out = np.abs(small.vertices[beyond, 0]) - 0.03
    print(f"beyond the edge: at least {out.min() / MM:.1f} mm out (15 mm at the start)")
    assert out.min() > 10 * MM
    assert small.flipped == 0


@pytest.mark.bpy
def test_no_match_between_surfaces_facing_apart():
    v, t = patch(half=0.03)
    v[:, 2] = 0.004
    # A thin plate: its top 2 mm below the patch faces it, its bottom faces away.
    bx, by, bt = grid(41, 41, -0.05, 0.05, -0.05, 0.05)
    top = np.stack([bx, by, np.full_like(bx, 0.002)], axis=1)
    bottom = np.stack([bx, by, np.full_like(bx, -0.0)], axis=1)
    verts = np.concatenate([top, bottom])
    tris = np.concatenate([bt, bt[:, ::-1] + len(top)])
    result = run_fit(v, t, (verts, tris))
    assert np.abs(result.vertices[:, 2] - 0.002).max() < 0.05 * MM  # onto the top only


def test_a_target_split_at_every_triangle_fits_as_the_whole_one():
    """Issue 19: STL stores each triangle on its own, glTF splits at UV seams. The split
    target has the same fit as the joined one: its seams are no edges, its normals smooth."""
    v, t = patch()
    tv, tt = bump_target()
    soup = (tv[tt].reshape(-1, 3), np.arange(tt.size).reshape(-1, 3))
    whole, split = run_fit(v, t, (tv, tt)), run_fit(v, t, soup)
    probe = v + [0.0, 0.0, 0.01]
    a, b = core.adaptation.mesh_target(tv, tt)(probe), core.adaptation.mesh_target(*soup)(probe)
    gap = np.abs(split.vertices - whole.vertices).max()
    print(f"split target: {b.on_boundary.mean():.0%} of matches on its edge (joined "
          f"{a.on_boundary.mean():.0%}), fits {gap:.1e} m apart")
    np.testing.assert_array_equal(a.on_boundary, b.on_boundary)
    np.testing.assert_allclose(b.normals, a.normals, atol=1e-12)
    assert gap < 1e-9


@pytest.mark.bpy
def test_far_targets_and_bad_settings_are_refused():
    ad = core.adaptation
    v, t = patch()
    far = bump_target()
    far = (far[0] + [0.0, 0.0, 1.0], far[1])
    with pytest.raises(core.errors.FaceTissueError, match="no face vertex has a match"):
        run_fit(v, t, far)
    with pytest.raises(core.errors.FaceTissueError, match="positive"):
        ad.Settings(stiffness=(1.0, -1.0)).check()
    with pytest.raises(core.errors.FaceTissueError, match="no faces"):
        ad.mesh_target(np.zeros((3, 3)), np.zeros((0, 3), int))
    assert ad.schedule(100, 0.1, 4) == pytest.approx((100, 10, 1, 0.1))


def test_landmark_pairs_pull_their_vertices():
    pytest.importorskip("mathutils")
    ad = core.adaptation
    v, t = patch()
    target = bump_target()
    k = 12 * 25 + 12  # the middle vertex
    goal = np.array([[0.0, 0.0, 0.02 + 0.003]])  # 3 mm above the bump's top
    nearest = ad.mesh_target(*target)
    on = core.progress.run(ad.adapt(v, t, nearest, ad.Settings(landmark_weight=1000.0),
                                    landmarks=(np.array([k]), goal)))
    off = core.progress.run(ad.adapt(v, t, nearest, ad.Settings(landmark_weight=0.0),
                                     landmarks=(np.array([k]), goal)))
    assert np.linalg.norm(on.vertices[k] - goal[0]) < 0.5 * MM
    assert np.linalg.norm(off.vertices[k] - goal[0]) > 2.5 * MM




@pytest.mark.bpy
def test_millimetres_and_metres_give_the_same_fit():
    """The schedule's stiffness is set by the face's edge in metres: the same face and
    target in millimetres, said to be in millimetres, end where they end in metres (a
    slip in the unit would stiffen the millimetre fit by 10^12). The target is jittered
    by 0.1 mm: on an exact grid, rounding picks among equidistant triangles."""
    v, t = patch()
    tv, tt = bump_target()
    tv = tv + np.random.default_rng(0).normal(size=tv.shape) * 0.1 * MM
    in_metres = run_fit(v, t, (tv, tt))
    in_mm = run_fit(v * 1000, t, (tv * 1000, tt), metres_per_unit=0.001)
    gap = np.abs(in_mm.vertices / 1000 - in_metres.vertices).max()
    print(f"millimetres against metres: {gap:.2e} m apart")
    assert gap < 1e-12 and in_mm.rounds == in_metres.rounds  # measured 2.5e-15
    # A face read in mm and one read in m (float32, as Blender stores them), placed alike
    # (world metres both)
    f32 = v.astype(np.float32).astype(np.float64)
    from_mm = (v * 1000).astype(np.float32).astype(np.float64) / 1000
    gap = np.abs(run_fit(from_mm, t, (tv, tt)).vertices - run_fit(f32, t, (tv, tt)).vertices)
    assert gap.max() < 1e-6  # 1 um; measured 2e-9 m from inputs 1.8e-9 m apart
    # and a finer patch of the same size smooths over the same distance
    fine_v, fine_t = patch(n=49)
    fine = run_fit(fine_v, fine_t, bump_target())
    assert fine.after.median < 0.01 * MM and fine.after.p95 < 0.05 * MM, fine.summary()
    with pytest.raises(core.errors.FaceTissueError, match="metres per unit"):
        run_fit(v, t, (tv, tt), metres_per_unit=0.0)


def bump_normals(p, height=0.02, sigma=0.025):
    z = height * np.exp(-(p[:, 0] ** 2 + p[:, 1] ** 2) / (2 * sigma ** 2))
    n = np.stack([p[:, 0] * z / sigma ** 2, p[:, 1] * z / sigma ** 2, np.ones(len(p))], axis=1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.bpy
def test_the_pillars_take_the_skins_normals_where_the_scan_lies_on_it():
    """Issue 19: a scan's normals carry its noise (0.1 mm on a 1.5 mm grid tilts them by
    degrees), and the tissue's pillars follow the stored normals: where the scan lies on
    the CT skin they are the skin's, where it holds what the CT does not (a part 6 mm off
    it, hair), its own. Truth: the analytic bump's normals."""
    ad = core.adaptation
    v, t = patch()
    skin = bump_target()
    sv, st = bump_target()
    sv = sv + [0.0, 0.0, 1.0] * np.random.default_rng(4).normal(0, 0.1 * MM, (len(sv), 1))
    hair = sv[:, 1] > 0.04
    sv[hair, 2] += 6 * MM
    scan = ad.mesh_target(sv, st)

    def tilt(a, where):
        cos = np.einsum("ij,ij->i", a.normals[where], bump_normals(a.vertices[where]))
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    both = core.progress.run(ad.adapt(v, t, ad.both_targets(scan, ad.mesh_target(*skin))))
    alone = core.progress.run(ad.adapt(v, t, scan))
    on = core.adaptation.inner_vertices(t, len(v)) & (v[:, 1] < 0.03)
    print(f"pillar tilt on the skin: {np.median(tilt(both, on)):.3f} / {tilt(both, on).max():.3f}"
          f" deg (the scan's own {np.median(tilt(alone, on)):.2f} / {tilt(alone, on).max():.2f})")
    # measured 0.020 / 0.103 deg, the scan's own 1.83 / 5.96
    assert tilt(both, on).max() < 0.2 and np.median(tilt(alone, on)) > 1.2
    # on the hair (points on it, 6 mm off the skin), the scan's own normals
    on_hair = sv[hair & (np.abs(sv[:, 0]) < 0.05) & (sv[:, 1] < 0.08)]
    match = ad.both_targets(scan, ad.mesh_target(*skin))(on_hair)
    assert not match.second.any()
    np.testing.assert_allclose(match.pillar_normals, scan(on_hair).normals, atol=1e-12)


def test_part_of_a_face_follows_the_scan_where_it_covers_and_the_skin_elsewhere():
    """Issue 19: the scan is the upper face with a hole under the nose; the face follows
    it there and the CT skin (both targets) elsewhere, instead of stopping where the scan
    ends. Truth: the analytic head of tests/scan_cases.py."""
    import scan_cases as sc

    ad = core.adaptation
    skin_v, skin_f = sc.skin_mesh(240, 120)
    scan_v, scan_f = sc.face_scan(200, 100, upper_only=True)
    unit, faces = sc.sphere_grid(90, 46, phase=0.031)
    keep = unit[:, 1] < -0.55
    # the generic face: the head's front with a smaller nose and chin, 3 mm too far out
    saved = list(sc.FEATURES)
    sc.FEATURES[:] = [(d, w, h * 0.6) for d, w, h in saved]
    try:
        generic = sc.surface(unit) + unit * 0.003
    finally:
        sc.FEATURES[:] = saved
    face_v, face_f = sc.compact(generic, faces, keep)
    skin = ad.mesh_target(skin_v, skin_f)
    runs = {}
    for name, target in (("scan", ad.mesh_target(scan_v, scan_f)),
                         ("both", ad.both_targets(ad.mesh_target(scan_v, scan_f), skin))):
        a = core.progress.run(ad.adapt(face_v, face_f, target))
        d = np.linalg.norm(skin(a.vertices).points - a.vertices, axis=1)
        covered = np.linalg.norm(ad.mesh_target(scan_v, scan_f)(a.vertices).points
                                 - a.vertices, axis=1) < 0.001
        runs[name] = (a, d, covered)
        print(f"{name}: {a.summary()}; covered {np.median(d[covered]) * 1000:.3f} / "
              f"{np.percentile(d[covered], 95) * 1000:.3f} mm, not covered "
              f"{np.median(d[~covered]) * 1000:.3f} / {np.percentile(d[~covered], 95) * 1000:.3f}"
              f" mm ({(~covered).mean():.0%} of the face)")
    a, d, covered = runs["both"]
    assert a.shares is not None and a.shares[0] > 0.3 and a.shares[1] > 0.2
    # measured 0.005 / 0.034 mm covered, 0.002 / 0.025 not (goals 0.3 / 1.0 and 1.0 / 3.0)
    assert np.median(d[covered]) < 0.008e-3 and np.percentile(d[covered], 95) < 0.05e-3
    assert np.median(d[~covered]) < 0.004e-3 and np.percentile(d[~covered], 95) < 0.04e-3
    _a, d1, c1 = runs["scan"]
    assert np.percentile(d1[~c1], 95) > 1.0e-3  # onto the scan alone it stops (1.98 mm)


def test_unmatched_vertices_move_no_farther_than_their_matched_neighbours():
    """Issue 19: a strip, its first half matched and moved 1 mm, its second half (no
    target under it) swung 20 mm: held to 1.25 mm near the matched part."""
    ad = core.adaptation
    n = 40
    x0 = np.stack([np.arange(n) * 0.002, np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    matched = np.arange(n) < 20
    x = x0.copy()
    x[matched, 2] = 0.001
    x[~matched, 2] = np.linspace(0.001, 0.020, 20)
    out, held = ad.bounded_drift(x0, x, matched, edges)
    moved = np.linalg.norm(out - x0, axis=1)
    assert held == 19 and moved.max() <= 1.25e-3 + 1e-12
    np.testing.assert_array_equal(out[matched], x[matched])
    assert ad.bounded_drift(x0, x, np.ones(n, bool), edges)[1] == 0


# -- issue 18: the parts on tiny inputs with answers by hand -------------------------------

@pytest.mark.parametrize("kw,match", [
    (dict(stiffness=()), "one or more positive"),
    (dict(stiffness=(1.0, float("nan"))), "one or more positive"),
    (dict(stiffness=(2.0, 0.0)), "one or more positive"),
    (dict(iterations=0), "iterations must be 1 or more, not 0"),
    (dict(landmark_weight=-0.5), "landmark weight must be 0 or more, not -0.5"),
    (dict(metres_per_unit=float("nan")), "metres per unit"),
    (dict(metres_per_unit=-1.0), "metres per unit must be positive, not -1.0"),
])
def test_bad_settings_are_refused(kw, match):
    with pytest.raises(core.errors.FaceTissueError, match=match):
        core.adaptation.Settings(**kw).check()


def test_the_default_settings_and_schedule():
    """The schedule: 100 down to 0.1 in 7 geometric steps (a factor of sqrt(10) each);
    3 rounds each, landmarks 10 times a match, 60 degrees, 5e-5 of the size, metres."""
    ad = core.adaptation
    s = ad.Settings()
    s.check()
    ad.Settings(iterations=1, landmark_weight=0.0, stiffness=(1e-9,)).check()
    np.testing.assert_allclose(s.stiffness, 10.0 ** (2.0 - 0.5 * np.arange(7)), rtol=1e-12)
    assert (s.iterations, s.landmark_weight, s.tolerance, s.metres_per_unit) == (3, 10.0, 5e-5,
                                                                                 1.0)
    assert s.max_angle == pytest.approx(np.pi / 3, abs=1e-15)
    assert ad.REFERENCE_EDGE == 0.008  # metres: the schedule's values are for this edge
    assert ad.schedule(5.0, 0.1, 1) == (5.0,)
    for bad in ((1.0, 0.1, 0), (0.0, 0.1, 3), (1.0, 0.0, 3), (-1.0, 0.1, 3), (1.0, -0.1, 3)):
        with pytest.raises(core.errors.FaceTissueError, match="positive start and end"):
            ad.schedule(*bad)


def test_the_summaries_read_by_hand():
    ad = core.adaptation
    before, after = ad.Distances(0.0031, 0.0045, 0.0102), ad.Distances(1e-5, 2.6e-5, 0.0001)
    assert before.text() == "median 3.10 mm, 95% 4.50 mm, max 10.20 mm"
    assert before.text(1.0, "m") == "median 0.00 m, 95% 0.00 m, max 0.01 m"
    a = ad.Adaptation(np.zeros((1, 3)), np.zeros((1, 3)), before, after, 0.87, 12, 0,
                      (0.9, 1.1))
    assert a.summary() == ("distance to the target median 3.10 mm, 95% 4.50 mm, max 10.20 mm"
                           " -> median 0.01 mm, 95% 0.03 mm, max 0.10 mm (12 rounds, 87% of "
                           "the face matched)")
    a.flipped, a.shares = 3, (0.25, 0.5)
    assert a.summary().endswith("matched); matched on the scan 25%, on the CT skin 50%; "
                                "3 triangles flipped")


def test_the_umbrella_laplacian_inner_vertices_and_edge_ratios_by_hand():
    ad = core.adaptation
    # a path 0 - 1 - 2 and a vertex 3 of no edge
    lap = ad.umbrella_laplacian(4, np.array([[0, 1], [1, 2]])).toarray()
    np.testing.assert_array_equal(lap, [[1, -1, 0, 0], [-0.5, 1, -0.5, 0], [0, -1, 1, 0],
                                        [0, 0, 0, 1]])
    assert ad.umbrella_laplacian(0, np.zeros((0, 2), np.int64)).shape == (0, 0)
    # a 3 x 3 grid and a vertex 9 of no triangle: the middle (4) is the only inner one
    _x, _y, t = grid(3, 3, 0.0, 1.0, 0.0, 1.0)
    np.testing.assert_array_equal(ad.inner_vertices(t, 10), np.arange(10) == 4)
    before = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [1, 2, 0]], float)
    after = np.array([[0, 0, 0], [3, 0, 0], [1, 1, 0], [1, 1, 0]], float)
    ratio = ad.edge_ratios(before, after, np.array([[0, 1], [1, 2], [2, 3], [0, 2]]))
    np.testing.assert_allclose(ratio, [3.0, np.sqrt(5) / 2, 0.0, np.sqrt(2) / np.sqrt(5)],
                               rtol=1e-15)
    moved = after.copy()
    moved[3] = [1, 1, 1e-31]
    assert ad.edge_ratios(before, moved, np.array([[2, 3]]))[0] == pytest.approx(0.1)


def test_slivers_and_flipped_triangles_by_hand():
    """Areas 1, 1, 1, 0.009 and 0.011 (times the same): below 1% of the median (1) the
    sliver; a triangle turned over or flattened flips, one turned 89 degrees does not."""
    ad = core.adaptation
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0.009, 0], [0, 0.011, 0]], float)
    t = np.array([[0, 1, 2], [0, 1, 2], [0, 1, 2], [0, 1, 3], [0, 1, 4]])
    np.testing.assert_array_equal(ad.slivers(v, t), [False, False, False, True, False])
    after = v.copy()
    after[2] = [0, -1, 0]  # triangles 0-2 turned over
    tilted = np.array([[0, 0, 0], [2, 0, 0], [0, np.cos(np.radians(89)), np.sin(np.radians(89))]])
    flat = np.array([[0, 0, 0], [2, 0, 0], [1, 0, 0], [0, -0.009, 0], [0, 0.011, 0]], float)
    np.testing.assert_array_equal(ad.flipped_triangles(v, after, t), [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(ad.flipped_triangles(v, flat, t), [1, 1, 1, 1, 0])
    np.testing.assert_array_equal(ad.flipped_triangles(v, flat, t, skip_slivers=True),
                                  [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(ad.flipped_triangles(v[:3], tilted, t[:1]), [False])


def test_a_triangle_turned_near_a_right_angle_counts_as_flipped_for_the_guard():
    """The fold guard holds a triangle back from turning within FLIP_MARGIN (a cosine of
    0.05) of 90 degrees, so that storing the face in float32 cannot take one over: turned
    88.5 degrees about its first edge it goes half way, turned 86 degrees all the way."""
    ad = core.adaptation
    assert ad.FLIP_MARGIN == 0.05
    x0 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    tris = np.array([[0, 1, 2]])
    topo = core.prisms.topology(tris, 3)
    fronts = core.prisms.fan_fronts(x0, tris)[0]
    for degrees, share in ((88.5, 0.5), (86.0, 1.0)):
        new = x0.copy()
        a = np.radians(degrees)
        new[2] = [0.0, np.cos(a), np.sin(a)]
        got = ad._unfolded(x0, x0, new, tris, topo, np.zeros(1, bool), fronts)
        np.testing.assert_array_equal(got, x0 + share * (new - x0))
    # the cosines by hand: 3/5, a flat triangle -1, the scale of either side no matter
    after = np.array([[0, 0, 0], [1, 0, 0], [0, 3, 4], [0, 0, 0], [2, 0, 0], [4, 0, 0]], float)
    both = np.array([[0, 1, 2], [3, 4, 5]])
    np.testing.assert_allclose(ad.turn_cosines(np.r_[x0, 7 * x0], after, both), [0.6, -1.0],
                               rtol=1e-15)
    # a face already turned past the margin (an earlier round's) may turn back, not on
    x = x0.copy()
    x[2] = [0.0, np.cos(np.radians(88.5)), np.sin(np.radians(88.5))]
    for degrees, share in ((89.5, 0.0), (80.0, 1.0)):
        new = x0.copy()
        a = np.radians(degrees)
        new[2] = [0.0, np.cos(a), np.sin(a)]
        got = ad._unfolded(x0, x, new, tris, topo, np.zeros(1, bool), fronts)
        np.testing.assert_allclose(got, x + share * (new - x), atol=1e-15)


def test_a_step_that_would_flip_or_squash_goes_part_of_the_way():
    """One triangle, its third corner asked to cross the first edge (mirrored, every edge
    its length): halved, it would sit on the first corner; a quarter of the way, its edge
    is half the generic one, just within 0.5 to 2. As a sliver (no orientation) it goes
    all the way. A middle vertex asked to squash its edge to 0.2: halved, 0.6."""
    ad = core.adaptation
    x0 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    tris = np.array([[0, 1, 2]])
    topo = core.prisms.topology(tris, 3)
    new = x0.copy()
    new[2] = [0, -1, 0]
    fronts = core.prisms.fan_fronts(x0, tris)[0]
    got = ad._unfolded(x0, x0, new, tris, topo, np.zeros(1, bool), fronts)
    np.testing.assert_array_equal(got, [[0, 0, 0], [1, 0, 0], [0, 0.5, 0]])
    # the same triangle as a sliver, beside one that stays: all the way
    x0 = np.r_[x0, [[0.5, -1.0, 0.0]]]
    tris = np.array([[0, 1, 2], [0, 3, 1]])
    new = np.r_[new, x0[3:]]
    thin = np.array([True, False])
    got = ad._unfolded(x0, x0, new, tris, core.prisms.topology(tris, 4), thin,
                       core.prisms.fan_fronts(x0, tris, skip=thin)[0])
    np.testing.assert_array_equal(got, new)
    got = ad._unfolded(x0, x0, new, tris, core.prisms.topology(tris, 4), ~thin,
                       core.prisms.fan_fronts(x0, tris, skip=~thin)[0])
    np.testing.assert_array_equal(got[2], [0, 0.5, 0])
    # a 3 x 3 grid, 1 apart: the middle moved 0.8 towards (2, 1)
    gx, gy, gt = grid(3, 3, 0.0, 2.0, 0.0, 2.0)
    g0 = np.stack([gx, gy, np.zeros(9)], axis=1)
    gtopo = core.prisms.topology(gt, 9)
    gfronts = core.prisms.fan_fronts(g0, gt)[0]
    for shift, expect in ((0.5, 1.5), (0.8, 1.4), (0.99, 1.495)):
        new = g0.copy()
        new[4, 0] += shift
        got = ad._unfolded(g0, g0, new, gt, gtopo, np.zeros(len(gt), bool), gfronts)
        assert got[4, 0] == pytest.approx(expect, abs=1e-15)
        np.testing.assert_array_equal(np.delete(got, 4, axis=0), np.delete(g0, 4, axis=0))
    # a lift out of the plane that keeps every edge within range: all the way
    new = g0.copy()
    new[:, 2] = 0.1
    np.testing.assert_array_equal(ad._unfolded(g0, g0, new, gt, gtopo, np.zeros(8, bool),
                                               gfronts), new)
    # 10 halvings at most (400 / 1024 = 0.39 fits; 800 / 1024 does not): then where it was
    for shift, expect in ((400.0, 1.0 + 400.0 / 1024), (800.0, 1.0)):
        new = g0.copy()
        new[4, 0] += shift
        got = ad._unfolded(g0, g0, new, gt, gtopo, np.zeros(len(gt), bool), gfronts)
        assert got[4, 0] == pytest.approx(expect, abs=1e-12)


def test_unmatched_drift_is_bound_by_the_matched_within_six_rings():
    """A strip of 30: vertices 0-3 matched and moved 2 mm, 4-9 matched and still, 10-29
    unmatched and moved 3 mm. 10-15 have still matched vertices within 6 edges: held
    still; 16-29 have none: held to 1.25 x the largest matched move, 2.5 mm."""
    ad = core.adaptation
    n = 30
    x0 = np.stack([np.arange(n) * 0.002, np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    matched = np.arange(n) < 10
    x = x0.copy()
    x[:4, 2] = 0.002
    x[10:] += [0.0, 0.0018, 0.0024]  # 3 mm
    out, held = ad.bounded_drift(x0, x, matched, edges)
    assert held == 20
    np.testing.assert_array_equal(out[:10], x[:10])
    np.testing.assert_array_equal(out[10:16], x0[10:16])
    np.testing.assert_allclose(out[16:] - x0[16:], np.tile([0.0, 0.0015, 0.002], (14, 1)),
                               atol=1e-15)
    nothing = ad.bounded_drift(x0, x, np.zeros(n, bool), edges)
    assert nothing[0] is x and nothing[1] == 0
    # within the bound: as it was
    x[10:, 1:] = [0.0, 0.0]
    x[16:, 2] = 0.0025
    out, held = ad.bounded_drift(x0, x, matched, edges)
    assert held == 0 and out is x
    # 1.5e-12 beyond the bound: held (the slack for rounding is 1e-12)
    x[16:, 2] = 0.0025
    x[20, 2] = 0.002 * 1.25 + 1.5e-12
    out, held = ad.bounded_drift(x0, x, matched, edges)
    assert held == 1 and out[20, 2] == 0.002 * 1.25


def test_a_flat_patch_over_a_plane_drops_onto_it_exactly():
    """A patch 3 mm over a larger plane: every vertex matched, the translation bends
    nothing, so the fit is the plane itself after one round; then each round moves
    nothing and each stiffness stops after one (2 + 6 rounds). A vertex of no triangle
    stays where it is."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    v = np.concatenate([v + [0, 0, 0.003], [[0.5, 0.5, 0.5]]])  # and a loose vertex
    target = patch(11, 0.05)
    seen = []
    a = core.progress.run(ad.adapt(v, t, ad.mesh_target(*target)), seen.append)
    np.testing.assert_allclose(a.vertices[:-1], v[:-1] - [0, 0, 0.003], atol=1e-15)
    np.testing.assert_array_equal(a.vertices[-1], [0.5, 0.5, 0.5])
    assert a.rounds == 8 and a.matched == 1.0 and a.flipped == 0 and a.notes == []
    assert a.before.median == pytest.approx(0.003, abs=1e-15) and a.after.max < 1e-15
    assert a.edge_ratio == pytest.approx((1.0, 1.0), abs=1e-12)
    np.testing.assert_allclose(a.normals[:-1], np.tile([0, 0, 1.0], (81, 1)), atol=1e-15)
    fractions = [p.fraction for p in seen]
    # a stiffness that stops early counts its rounds left as done
    assert fractions == pytest.approx([k / 21 for k in (0, 1, 2, 4, 7, 10, 13, 16, 19)])
    assert seen[1].message == "stiffness 100 (1 of 7), round 1"


def test_the_reach_is_4_times_the_starts_90th_percentile_and_a_fifth_of_the_size():
    """A patch 8.5 cm across (its diagonal 12 cm) 20 mm over a plane: within 4 x 20 mm,
    and within a fifth of 12 cm (24 mm), so matched; 25 mm over it: beyond 24 mm."""
    ad = core.adaptation
    v, t = patch(5, 0.0425)
    target = ad.mesh_target(*patch(11, 0.2))
    one = ad.Settings(stiffness=(1.0,), iterations=1)
    a = core.progress.run(ad.adapt(v + [0, 0, 0.02], t, target, one))
    assert a.matched == 1.0 and a.after.max < 1e-12
    with pytest.raises(core.errors.FaceTissueError, match="within 24 mm facing the same way"):
        core.progress.run(ad.adapt(v + [0, 0, 0.025], t, target, one))
    with pytest.raises(core.errors.FaceTissueError, match="names face vertex 25, but the face "
                                                          "has 25 vertices"):
        core.progress.run(ad.adapt(v, t, target, one, (np.array([3, 25]), np.zeros((2, 3)))))
    with pytest.raises(core.errors.FaceTissueError, match="no polygons"):
        core.progress.run(ad.adapt(v, np.zeros((0, 3), int), target))
    with pytest.raises(core.errors.FaceTissueError, match="degenerate"):
        core.progress.run(ad.adapt(np.zeros((25, 3)), t, target))
    # apart, but each triangle in one place: no edge to set the stiffness by
    two = np.repeat(np.array([[0.0, 0, 0], [0.05, 0, 0]]), 3, axis=0)
    with pytest.raises(core.errors.FaceTissueError, match="degenerate"):
        core.progress.run(ad.adapt(two, np.array([[0, 1, 2], [3, 4, 5]]), target))


def test_the_target_marks_its_edge_and_gives_smooth_normals():
    ad = core.adaptation
    v, t = patch(5, 0.02)  # 1 cm apart
    near = ad.mesh_target(v, t)
    points = np.array([[0.004, -0.003, 0.01], [0.013, 0.002, -0.02], [-0.001, 0.017, 0.0]])
    m = near(points)
    np.testing.assert_allclose(m.points, points * [1, 1, 0], atol=1e-15)
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1.0], (3, 1)), atol=1e-15)
    np.testing.assert_array_equal(m.on_boundary, [False, True, True])
    assert m.second is None and m.pillar_normals is None


def test_both_targets_pick_the_scan_unless_it_is_off_or_2_mm_farther():
    ad = core.adaptation
    p = np.zeros((4, 3))
    up, side = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])

    def target(dist, normal, edge):
        def nearest(points):
            return ad.Match(points + np.c_[np.zeros((4, 2)), dist], np.tile(normal, (4, 1)),
                            np.asarray(edge))
        return nearest

    # the scan: 1, 4, 1 and 3.5 mm off (the third on its edge); the skin 1.5 mm under all
    scan = target(np.array([1.0, 4.0, 1.0, 3.5]) * MM, side, [False, False, True, False])
    skin = target(np.array([-1.5, -1.5, -1.5, -2.5]) * MM, up, [False, False, False, True])
    m = ad.both_targets(scan, skin)(p)
    np.testing.assert_array_equal(m.second, [False, True, True, False])
    np.testing.assert_allclose(m.points[:, 2], np.array([1.0, -1.5, -1.5, 3.5]) * MM)
    np.testing.assert_array_equal(m.normals, [side, up, up, side])
    np.testing.assert_array_equal(m.on_boundary, [False, False, False, False])
    # the skin's normals for the pillars where it is within 2 mm
    np.testing.assert_array_equal(m.pillar_normals, [up, up, up, side])
    # exactly the gate farther is not farther than it (binary-exact distances)
    exact = ad.both_targets(target(np.full(4, 0.75), side, [False] * 4),
                            target(np.full(4, -0.5), up, [False] * 4), gate=0.25)(p)
    assert not exact.second.any()
    wide = ad.both_targets(scan, skin, gate=0.003)(p)
    np.testing.assert_array_equal(wide.second, [False, False, True, False])
    np.testing.assert_array_equal(wide.pillar_normals, [up, up, up, up])


def test_the_annotations_resolve():
    assert_annotations_resolve(core.adaptation)


def test_the_fits_report_is_its_own_result():
    """The figures an adaptation reports are those of the face it returns: distances to
    the target of the inner vertices, the edge ratios' 0.5th and 99.5th percentiles, the
    flipped triangles."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    tv, tt = bump_target(half=0.05, n=51)
    nearest = ad.mesh_target(tv, tt)
    a = core.progress.run(ad.adapt(v + [0, 0, 0.004], t, nearest,
                                   ad.Settings(stiffness=(10.0, 1.0), iterations=2)))
    inner = ad.inner_vertices(t, len(v))
    d = np.linalg.norm(nearest(a.vertices).points - a.vertices, axis=1)[inner]
    assert (a.after.median, a.after.p95, a.after.max) == pytest.approx(
        (np.median(d), np.percentile(d, 95), d.max()), abs=1e-15)
    d0 = np.linalg.norm(nearest(v + [0, 0, 0.004]).points - v - [0, 0, 0.004], axis=1)[inner]
    assert (a.before.median, a.before.p95, a.before.max) == pytest.approx(
        (np.median(d0), np.percentile(d0, 95), d0.max()), abs=1e-15)
    ratio = ad.edge_ratios(v, a.vertices, core.prisms.topology(t, len(v)).edges)
    assert a.edge_ratio == pytest.approx((np.percentile(ratio, 0.5), np.percentile(ratio, 99.5)),
                                         abs=1e-15)
    assert a.edge_ratio[0] < a.edge_ratio[1]  # the bump stretches some edges more
    assert a.flipped == 0 and a.rounds == 4 and a.matched == 1.0


def _plane_target(z, x0=-0.1, x1=0.1, n=21, pillar=None):
    from shapes import grid

    x, y, t = grid(n, n, x0, x1, -0.1, 0.1)
    near = core.adaptation.mesh_target(np.stack([x, y, np.full_like(x, z)], 1), t)
    if pillar is None:
        return near

    def with_pillars(p):
        m = near(p)
        m.pillar_normals = np.tile(pillar, (len(p), 1))
        return m
    return with_pillars


def test_a_face_on_a_scan_and_the_skin_reports_the_shares_and_the_pillars_normals():
    """The scan (z = 1 mm) covers x < 0 only; the skin (z = 0) all: the patch's 4 columns
    at x < 0 are matched on the scan, the 5 others on the skin. The adapted normals are the
    pillars' where the target gives them."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    v = v + [0, 0, 0.003]
    scan = _plane_target(0.001, -0.1, 0.0, n=21)
    both = ad.both_targets(scan, _plane_target(0.0))
    one = ad.Settings(stiffness=(1.0,), iterations=1)
    a = core.progress.run(ad.adapt(v, t, both, one))
    assert a.shares == pytest.approx((36 / 81, 45 / 81)) and a.matched == 1.0
    assert "matched on the scan 44%, on the CT skin 56%" in a.summary()
    far = ad.both_targets(_plane_target(1.0), _plane_target(0.0))
    with pytest.raises(core.errors.FaceTissueError, match=r"match on the target \(the scan\)"):
        core.progress.run(ad.adapt(v, t, far, one))
    tilted = np.array([0.0, 0.6, 0.8])
    b = core.progress.run(ad.adapt(v, t, _plane_target(0.0, pillar=tilted), one))
    np.testing.assert_allclose(b.normals, np.tile(tilted, (81, 1)), atol=1e-15)


def test_the_face_starts_from_the_pairs_when_its_placement_is_off_the_target():
    """The face (in centimetres, its placement scaling it to metres) lies 3 mm over a
    plane target but 0.5 m to its side; four pairs name CT points 1 mm over the target
    (their nearest target points count). ICP from the placement cannot reach the target,
    from the pairs it lands: that start wins."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    local = v * 100.0
    m = np.diag([0.01, 0.01, 0.01, 1.0])
    m[:3, 3] = (0.5, 0.0, 0.003)
    target = _plane_target(0.0)
    index = np.array([0, 8, 72, 80, 40])
    aside = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 0]]) * 0.002
    ct = v[index] + [0, 0, 0.001] + aside  # picked 2 mm aside, the last exactly
    # the pairs' own RMS (a rigid fit onto the target under them, by registration.py)
    world = local[index] @ m[:3, :3].T + m[:3, 3]
    rms = core.registration.fit_transform(world, ct * [1, 1, 0], "RIGID").rms
    fit = core.progress.run(ad.fit_face(local, m, t, target, ad.Settings(stiffness=(1.0,),
                                                                           iterations=1),
                                        pairs=(index, ct), mode="RIGID"))
    assert 1.5e-3 < rms < 2.0e-3
    assert fit.start_text.startswith(f"from 5 pairs (RMS {rms * 1000:.2f} mm), ICP ")
    world = local @ fit.start[:3, :3].T + fit.start[:3, 3]
    np.testing.assert_allclose(world[:, 2], 0.0, atol=1e-9)  # on the target (a plane)
    assert np.abs(world - v).max() < 0.001  # the picks' 2 mm aside pull it a little round
    np.testing.assert_allclose(fit.adaptation.vertices[:, 2], 0.0, atol=1e-9)
    # no pairs, the placement 3 mm over the target: ICP takes it down
    m[0, 3] = 0.0
    alone = core.progress.run(ad.fit_face(local, m, t, target, ad.Settings(stiffness=(1.0,),
                                                                             iterations=1)))
    assert alone.start_text == "from its placement, ICP 3.00 -> 0.00 mm"
    np.testing.assert_allclose(alone.start[:3, 3], [0, 0, 0], atol=1e-12)


def test_what_is_matched_in_a_round_by_hand():
    """A target given point by point: 1 mm under the patch (9 x 9, 6 cm), 6 mm under 4
    vertices and 4 mm (exactly the reach) under 1 (6%: the 90th percentile stays 1 mm, so
    the reach is 4 mm: the 4 are not matched, the 1 is), normals turned 60 degrees (the
    limit itself) under 9 (matched), 61 under 9 (not), the target's edge under 4 (not).
    Stiff and one round: the share matched is that of the start."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    x, y = v[:, 0], v[:, 1]
    far = (x > 0.029) & (np.abs(y) < 0.016)
    at_reach = far & (np.abs(y) < 0.001)
    tilt = np.where(x < -0.029, 60.0, np.where(np.abs(x) < 0.001, 61.0, 0.0))
    edge = (x > 0.0074) & (x < 0.0076) & (y > 0.0074)
    assert (far.sum(), (tilt == 60).sum(), (tilt == 61).sum(), edge.sum()) == (5, 9, 9, 4)

    def nearest(p):
        # the start's vertices by position (the patch hardly moves, stiff as it is)
        k = np.argmin(np.linalg.norm(p[:, None, :2] - v[None, :, :2], axis=2), axis=1)
        h = np.where(at_reach[k], 0.004, np.where(far[k], 0.006, 0.001))
        a = np.radians(tilt[k])
        n = np.stack([np.sin(a), np.zeros(len(p)), np.cos(a)], 1)
        return ad.Match(p - np.c_[np.zeros((len(p), 2)), h], n, edge[k])

    stiff = ad.Settings(stiffness=(1e6,), iterations=1)
    a = core.progress.run(ad.adapt(v, t, nearest, stiff))
    assert a.matched == (81 - 4 - 9 - 4) / 81
    wide = core.progress.run(ad.adapt(v, t, nearest, ad.Settings(stiffness=(1e6,), iterations=1,
                                                                  max_angle=np.radians(62))))
    assert wide.matched == (81 - 4 - 4) / 81
    # where none is inner (a strip of two triangles), the distances are of every vertex
    strip = core.progress.run(ad.adapt(v[[0, 1, 9, 10]], np.array([[0, 2, 3], [0, 3, 1]]),
                                       lambda p: ad.Match(p - [0, 0, 0.002],
                                                          np.tile([0, 0, 1.0], (len(p), 1)),
                                                          np.zeros(len(p), bool)), stiff))
    assert strip.before.median == pytest.approx(0.002) and strip.before.max == pytest.approx(
        0.002)
    with pytest.raises(core.errors.FaceTissueError, match="names face vertex 3, but the face "
                                                          "has 81 vertices"):
        core.progress.run(ad.adapt(v, t, nearest, stiff, (np.array([-1, 3]), np.zeros((2, 3)))))


def test_the_stiffness_sets_how_far_one_round_bends_the_patch():
    """One round onto a bump at stiffness 10 (for an edge of 8 mm: the patch's 7.5 mm
    sides stiffen it by (8 / 7.9)^4): how far the middle comes down, measured, and the
    same at 10 times the stiffness for a patch whose edges are 10^(1/4) longer in the
    scene's units (metres per unit)."""
    ad = core.adaptation
    v, t = patch(9, 0.03)
    target = ad.mesh_target(*bump_target(half=0.05, n=51))
    one = core.progress.run(ad.adapt(v, t, target, ad.Settings(stiffness=(10.0,),
                                                               iterations=1)))
    lift = one.vertices[40, 2]
    print(f"one round at stiffness 10: the middle {lift * 1000:.4f} mm up")
    assert 0.0128 < lift < 0.0134  # measured 13.12 mm
    k = 10 ** 0.25
    scaled = core.progress.run(ad.adapt(v, t, target, ad.Settings(
        stiffness=(1.0,), iterations=1, metres_per_unit=1 / k)))
    assert scaled.vertices[40, 2] == pytest.approx(lift, rel=1e-9)


def test_conjugate_gradients_fall_back_to_the_exact_solve():
    import scipy.sparse as sp

    ad = core.adaptation
    n = 30
    rng = np.random.default_rng(11)
    lap = ad.umbrella_laplacian(n, np.stack([np.arange(n - 1), np.arange(1, n)], 1))
    system = (sp.identity(n) * 0.5 + lap.T @ lap).tocsr()
    rhs = rng.normal(size=(n, 3))
    exact = np.linalg.solve(system.toarray(), rhs)
    near = ad.factor((sp.identity(n) * 0.55 + lap.T @ lap).tocsr())
    got = ad._pcg_solve(system, rhs, near, np.zeros((n, 3)))
    np.testing.assert_allclose(got, exact, rtol=1e-8, atol=1e-9)
    poor = ad.factor(sp.identity(n, format="csr") * 3.0)
    once = ad._pcg_solve(system, rhs, poor, np.zeros((n, 3)), iterations=1)
    np.testing.assert_allclose(once, exact, rtol=1e-12, atol=1e-12)


def _wings(degrees):
    """Two triangles hinged on x = 0 (A = (0, -1), B = (0, 1)), their far corners at
    (+-1, 0), both lifted by ``degrees`` about the hinge (a V): no triangle flips and no
    edge changes length, but the hinge's fans fold."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    v = np.array([[0, -1, 0], [0, 1, 0], [c, 0, s], [-c, 0, s]], float)
    return v, np.array([[0, 2, 1], [0, 1, 3]])


@pytest.mark.parametrize("generic,asked,expect", [
    (0.0, 88.0, "halfway"),  # the hinge's front would be cos 88 = 0.035 < 0.05
    (0.0, 85.0, "all"),  # cos 85 = 0.087: in front enough
    (81.4, 88.0, "halfway"),  # a generic front of 0.15 (>= 2 x 0.05) is guarded
    (85.4, 88.0, "all"),  # one of 0.08 was nearly folded already: left as it is
])
def test_a_step_that_would_fold_a_fan_goes_halfway(generic, asked, expect):
    ad = core.adaptation
    x0, tris = _wings(generic)
    new, _t = _wings(asked)
    topo = core.prisms.topology(tris, 4)
    thin = np.zeros(2, bool)
    fronts = core.prisms.fan_fronts(x0, tris, skip=thin)[0]
    got = ad._unfolded(x0, x0, new, tris, topo, thin, fronts)
    np.testing.assert_allclose(got, new if expect == "all" else (x0 + new) / 2, atol=1e-15)


def test_a_fan_folded_already_may_stay_as_it_is():
    """The current face has the hinge folded (an earlier round's): a step that keeps its
    fans as they are (a lift) goes all the way; one folding it further (89.5 degrees) stays
    where it was (any part of the way folds it further)."""
    ad = core.adaptation
    x0, tris = _wings(0.0)
    x, _t = _wings(88.0)
    topo = core.prisms.topology(tris, 4)
    thin = np.zeros(2, bool)
    fronts = core.prisms.fan_fronts(x0, tris, skip=thin)[0]
    lift = x + [0.0, 0.0, 0.01]
    np.testing.assert_array_equal(ad._unfolded(x0, x, lift, tris, topo, thin, fronts), lift)
    further, _t = _wings(89.5)
    np.testing.assert_array_equal(ad._unfolded(x0, x, further, tris, topo, thin, fronts), x)
