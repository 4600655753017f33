"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""

import numpy as np
import pytest
from conftest import core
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
