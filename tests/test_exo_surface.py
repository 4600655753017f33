"""The skull's cylindrical height map and the exo-surface built from it (core only so far)."""


import numpy as np
import pytest
from conftest import SHARED_DATA, SIEMENS_DICOM, core, read_mesh


@pytest.fixture(scope="module")
def skull(phantom_import):
    return phantom_import.bone.vertices.astype(np.float64), phantom_import.bone.faces


@pytest.fixture(scope="module")
def map512(skull):
    """The phantom skull's 512 x 512 height map centred on its axis, its suggested mask,
    and the biharmonic fill under it: shared, as two tests measure the same fill."""
    v, f = skull
    hm = core.heightmap
    frame = hm.frame_for(v, 512, 512, (0.0, 0.0))
    radius = hm.radial_map(v, f, frame)
    bad = hm.suggest_bad_cells(radius, frame)
    return frame, radius, bad, core.exo_surface.fill_biharmonic(radius, bad, True)


SKULL_OBJ = SHARED_DATA / "skull-yahoojapan" / "skull_low_resolution.obj"


def read_skull():
    return read_mesh(SKULL_OBJ, 0.015)  # 1/15 of real size, in millimetres


# -- small maps by hand ---------------------------------------------------------------------------

def test_neighbour_sums_wrap_around_theta_only():
    exo = core.exo_surface
    ones = np.ones((3, 4))
    np.testing.assert_array_equal(exo._neighbour_sum(ones, False),
                                  [[3, 5, 5, 3], [5, 8, 8, 5], [3, 5, 5, 3]])
    np.testing.assert_array_equal(exo._neighbour_sum(ones, True),
                                  [[5, 5, 5, 5], [8, 8, 8, 8], [5, 5, 5, 5]])
    v = np.arange(12.0).reshape(3, 4)
    s = exo._neighbour_sum(v, True)
    # (0, 0): its row's 3 and 1 (wrapped), the next row's 7, 4, 5
    assert s[0, 0] == 3 + 1 + 7 + 4 + 5 and s[1, 3] == 2 + 3 + 0 + 6 + 4 + 10 + 11 + 8
    assert exo._neighbour_sum(v, False)[1, 3] == 2 + 3 + 6 + 10 + 11


def test_fill_by_badness_least_bad_first_by_hand():
    """Cells valued 1..15 (3 x 5, no wrap), the middle row's 2nd to 4th bad: the outer two
    have one bad neighbour, so go first, each the mean of its seven valid ones (48 / 7,
    64 / 7); the middle one, two bad neighbours, then the mean of all eight, 64 / 8."""
    exo = core.exo_surface
    r = np.arange(1.0, 16.0).reshape(3, 5)
    bad = np.zeros((3, 5), bool)
    bad[1, 1:4] = True
    out = exo.fill_by_badness(r, bad, False)
    assert out.dtype == np.float32 and bad.sum() == 3  # the caller's mask untouched
    np.testing.assert_allclose(out[1, 1:4], [48 / 7, 8.0, 64 / 7], rtol=1e-6)
    np.testing.assert_array_equal(out[~bad], r[~bad])
    two = bad.copy()
    two[1, 3] = False
    np.testing.assert_allclose(exo.fill_by_badness(r, two, False)[1, 1:3], [48 / 7, 57 / 7],
                               rtol=1e-6)
    # wrapped: the first column takes from the last
    edge = np.zeros((3, 5), bool)
    edge[1, 0] = True
    filled = exo.fill_by_badness(r, edge, True)
    assert filled[1, 0] == pytest.approx((1 + 2 + 5 + 7 + 10 + 11 + 12 + 15) / 8, rel=1e-6)
    filled = exo.fill_by_badness(r, edge, False)
    assert filled[1, 0] == pytest.approx((1 + 2 + 7 + 11 + 12) / 5, rel=1e-6)
    # squared (no cell the mean of its neighbours): valid cells of the same badness keep
    # their values
    sq = r ** 2
    filled = exo.fill_by_badness(sq, edge, True)
    assert filled[1, 0] == pytest.approx(669 / 8, rel=1e-6)
    np.testing.assert_array_equal(filled[~edge], sq[~edge].astype(np.float32))
    with pytest.raises(core.errors.FaceTissueError, match="every cell"):
        exo.fill_by_badness(r, np.ones((3, 5), bool), True)
    # one valid cell in a corner: its three neighbours (one valid neighbour each) first,
    # then the rest from them: the corner's value everywhere
    corner = np.ones((3, 3), bool)
    corner[0, 0] = False
    np.testing.assert_allclose(exo.fill_by_badness(np.full((3, 3), 0.07), corner, False),
                               0.07, rtol=1e-6)


def test_biharmonic_fill_across_the_seam():
    """r = 80 mm + 10 mm sin(theta) on a full circle, 8 columns either side of the seam
    bad: wrapped, the inpainting sees both sides and follows the sine."""
    exo = core.exo_surface
    theta = np.arange(64) * 2 * np.pi / 64
    r = np.tile(0.08 + 0.01 * np.sin(theta), (16, 1))
    bad = np.zeros(r.shape, bool)
    bad[:, :4] = bad[:, -4:] = True
    out = exo.fill_biharmonic(r, bad, True)
    assert out.dtype == np.float32 and out.shape == r.shape
    err = np.abs(out - r).max()
    assert err < 3e-6  # measured 1.5 um
    # unwrapped the seam is the map's edge: the fill there is 2 mm off (measured 2.05 mm;
    # 1.77 with one column wrapped)
    assert 0.0019 < np.abs(exo.fill_biharmonic(r, bad, False) - r).max() < 0.0022
    np.testing.assert_array_equal(out[~bad], r[~bad].astype(np.float32))
    np.testing.assert_array_equal(exo.fill_biharmonic(r, np.zeros(r.shape, bool), True),
                                  r.astype(np.float32))
    with pytest.raises(core.errors.FaceTissueError, match="every cell"):
        exo.fill_biharmonic(r, np.ones(r.shape, bool), True)


def test_grid_mesh_by_hand():
    """3 rows x 4 columns on a full circle: 2 x 2 x 4 quads' triangles and 2 x 4 fan
    triangles to the axis at the ends, 14 vertices, every edge twice, all outward."""
    hm, exo = core.heightmap, core.exo_surface
    frame = hm.CylinderFrame((0.01, 0.02), (0.0, 2 * np.pi), (0.0, 0.2), (3, 4))
    radius = np.full((3, 4), 0.05)
    pts, tris = exo.grid_mesh(radius, frame)
    assert pts.dtype == np.float32 and tris.dtype == np.int32
    assert pts.shape == (14, 3) and tris.shape == (24, 3)
    np.testing.assert_allclose(pts[:12], frame.points(radius).reshape(-1, 3), atol=1e-7)
    np.testing.assert_allclose(pts[12:], [[0.01, 0.02, 0.0], [0.01, 0.02, 0.2]], atol=1e-7)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _u, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    p = pts.astype(np.float64)[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    out = p.mean(axis=1) - [0.01, 0.02, 0.1]
    assert (np.einsum("ij,ij->i", n, out) > 0).all()
    assert (n[-8:-4, 2] < 0).all() and (n[-4:, 2] > 0).all()  # the bottom fan down, top up
    # uncapped: the quads only; half a circle: no seam, one column of quads fewer
    assert exo.grid_mesh(radius, frame, caps=False)[1].shape == (16, 3)
    half = hm.CylinderFrame((0.0, 0.0), (0.0, np.pi), (0.0, 0.2), (3, 4))
    pts, tris = exo.grid_mesh(radius, half)
    assert pts.shape == (12, 3) and tris.shape == (12, 3)
    # a cell dropped (kept out, or no radius): its triangles and its vertex go
    keep = np.ones((3, 4), bool)
    keep[1, 1] = False
    for r, k in ((radius, keep), (np.where(keep, radius, 0.0), None)):
        pts, tris = exo.grid_mesh(r, frame, k)
        assert pts.shape == (13, 3) and tris.shape == (18, 3) and tris.max() == 12
        dropped = frame.points(radius)[1, 1]
        assert np.linalg.norm(pts - dropped, axis=1).min() > 0.01


def test_exo_surface_fills_the_holes_rims_and_painted_cells_only_where_kept():
    """A 80 mm cylinder with one cell of no hit: the fills give 80 mm everywhere; the
    cells filled are the hole and its rim, plus what is painted, minus what is kept out."""
    hm, exo = core.heightmap, core.exo_surface
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.0, 0.126), (64, 128))
    radius = np.full(frame.shape, 0.08, np.float32)
    radius[30, 40] = 0.0
    rims = hm.hole_rims(radius, frame)
    assert rims.sum() == 25
    for fill in exo.FILLS:
        verts, tris, count = exo.exo_surface(radius, frame, fill)
        assert count == 25 and len(verts) == 64 * 128 + 2 and len(tris) == 2 * 64 * 128
        r = np.hypot(verts[:-2, 0], verts[:-2, 1])
        np.testing.assert_allclose(r, 0.08, atol=1e-6)
    painted = np.zeros(frame.shape, bool)
    painted[10, 10:13] = True
    painted[30, 40] = True  # already a hole
    assert exo.exo_surface(radius, frame, "BADNESS", painted=painted)[2] == 28
    keep = np.ones(frame.shape, bool)
    keep[:, 39:] = False  # the hole and all its rim but column 38 kept out
    verts, tris, count = exo.exo_surface(radius, frame, "BADNESS", painted=painted, keep=keep)
    assert count == 3 + 5 and len(verts) == 64 * 39 + 2
    np.testing.assert_allclose(np.hypot(verts[:-2, 0], verts[:-2, 1]), 0.08, atol=1e-6)
    # each fill by its name: on a sine round the circle they differ in the hole
    wavy = (0.08 + 0.01 * np.sin(frame.thetas()))[None, :] * np.ones((64, 1), np.float32)
    wavy[30, 40] = 0.0
    rims = hm.hole_rims(wavy, frame)
    for name, fill in (("BIHARMONIC", exo.fill_biharmonic), ("BADNESS", exo.fill_by_badness)):
        verts, _t, _c = exo.exo_surface(wavy, frame, name)
        want = frame.points(fill(wavy, rims, True).astype(np.float64))[30, 40]
        np.testing.assert_allclose(verts[30 * 128 + 40], want, atol=1e-7)
    a = exo.fill_biharmonic(wavy, rims, True)[30, 40]
    assert abs(a - exo.fill_by_badness(wavy, rims, True)[30, 40]) > 1e-6
    with pytest.raises(core.errors.FaceTissueError, match="unknown fill 'SMOOTH'"):
        exo.exo_surface(radius, frame, "SMOOTH")


@pytest.mark.parametrize("fill", ["BIHARMONIC", "BADNESS"])
def test_the_part_of_a_hole_kept_out_is_no_data_for_the_part_kept(fill):
    """An 80 mm cylinder with a wide hole that the use mask cuts in two: every cell that
    is data is 80 mm, so the kept part of the hole is filled to 80 mm. Had the kept-out
    part's zero radii counted as data, they would pull it toward the axis."""
    hm, exo = core.heightmap, core.exo_surface
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.0, 0.126), (64, 128))
    radius = np.full(frame.shape, 0.08, np.float32)
    radius[20:41, 60:81] = 0.0
    keep = np.ones(frame.shape, bool)
    keep[:, 70:] = False  # the hole's right half and all beyond it
    rims = hm.hole_rims(radius, frame)
    verts, tris, count = exo.exo_surface(radius, frame, fill, keep=keep)
    assert count == (rims & keep).sum() > 21 * 10 and len(verts) == 64 * 70 + 2
    np.testing.assert_allclose(np.hypot(verts[:-2, 0], verts[:-2, 1]), 0.08, atol=1e-6)


def test_closed_exo_surface_over_the_holes(skull, phantom):
    exo = core.exo_surface
    v, f = skull
    hm = core.heightmap
    frame = hm.frame_for(v, 256, 256, hm.least_shadowed_center(v, f))
    radius = hm.radial_map(v, f, frame)
    bad = hm.suggest_bad_cells(radius, frame)
    assert bad[radius == 0].all()
    for fill in (exo.fill_by_badness, exo.fill_biharmonic):
        filled = fill(radius, bad, frame.full_circle)
        assert (filled > 0).all()
        pts, tris = exo.grid_mesh(filled, frame)
        # closed: every edge has two triangles (the seam is welded, the ends are capped)
        e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert (counts == 2).all()
        assert len(pts) - len(counts) + len(tris) == 2  # a sphere's Euler characteristic
        open_pts, open_tris = exo.grid_mesh(filled, frame, caps=False)
        e = np.sort(np.concatenate([open_tris[:, [0, 1]], open_tris[:, [1, 2]],
                                    open_tris[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert (counts == 1).sum() == 2 * frame.shape[1]
        # outward and not degenerate
        p0, p1, p2 = (pts[tris[:, i]].astype(np.float64) for i in range(3))
        n = np.cross(p1 - p0, p2 - p0)
        assert (np.linalg.norm(n, axis=1) > 0).all()
        centre = np.array([*frame.center, np.mean(frame.z_range)])
        outward = np.einsum("ij,ij->i", n, (p0 + p1 + p2) / 3 - centre)
        assert (outward > 0).mean() > 0.99


def test_exo_surface_accuracy_on_the_phantom(map512, phantom):
    """Away from the holes the exo-surface keeps the input skull's accuracy; in them the
    biharmonic fill follows the analytic skull and the report's neighbour mean sags."""
    exo = core.exo_surface
    frame, radius, bad, filled = map512
    outer = phantom.outer_skull_distance
    on_skull = (radius > 0) & ~bad
    pts = frame.points(radius.astype(np.float64))
    input_error = np.median(outer(pts[on_skull]))  # sampled points lie on the input mesh
    exo_pts, _tris = exo.grid_mesh(filled, frame)
    far = ~phantom.near_features(exo_pts.astype(np.float64), margin_mm=2.0)
    added = np.median(outer(exo_pts[far].astype(np.float64))) - input_error
    print(f"input {input_error * 1000:.3f} mm, exo-surface adds {added * 1000:.3f} mm")
    assert added < 0.0001
    holes = (radius == 0)
    bi = frame.points(filled.astype(np.float64))[holes]
    mean = frame.points(exo.fill_by_badness(radius, bad, True).astype(np.float64))[holes]
    bi_err, mean_err = np.median(outer(bi)), np.median(outer(mean))
    print(f"in the holes: biharmonic {bi_err * 1000:.2f} mm, badness {mean_err * 1000:.2f} mm")
    assert bi_err < input_error + 0.0005


def test_holes_are_filled_from_their_rims_painted_or_not(map512, phantom):
    """Rim cells see the hole's wall, below the outer surface: every fill recomputes them,
    so a fresh (unpainted) biharmonic fill no longer follows them into the hole."""
    exo = core.exo_surface
    hm = core.heightmap
    frame, radius, _suggested_bad, suggested_fill = map512
    holes = radius == 0
    outer = phantom.outer_skull_distance

    def error(fill, bad):
        return fill_error(fill(radius, bad, True))

    def fill_error(filled):
        e = outer(frame.points(filled.astype(np.float64))[holes])
        return float(np.median(e)), float(e.max())

    rims = hm.hole_rims(radius, frame)
    assert (rims >= holes).all() and rims.sum() > holes.sum()
    bi, badness = error(exo.fill_biharmonic, rims), error(exo.fill_by_badness, rims)
    suggested = fill_error(suggested_fill)
    old = error(exo.fill_biharmonic, holes)
    print(f"hole error (median, max mm): unpainted biharmonic {bi[0] * 1000:.2f}, "
          f"{bi[1] * 1000:.2f}; badness {badness[0] * 1000:.2f}, {badness[1] * 1000:.2f}; "
          f"suggested {suggested[0] * 1000:.2f}, {suggested[1] * 1000:.2f}; without the rims "
          f"{old[0] * 1000:.2f}, {old[1] * 1000:.2f}")
    assert bi[0] <= badness[0] and bi[1] <= badness[1]  # no worse than the report's
    assert suggested[0] < 0.0002  # measured 0.18 mm (the goal 0.5 mm)
    # measured 0.17 / 2.27 mm, and 11.4 mm median without the rims
    assert bi[0] < 0.0002 and bi[1] < 0.0025 and old[0] > 0.005


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
@pytest.mark.data(SKULL_OBJ)
def test_real_skull_closes_over_orbits_and_nose():
    exo = core.exo_surface
    v, f = read_skull()
    hm = core.heightmap
    frame = hm.frame_for(v, 256, 256, hm.least_shadowed_center(v, f))
    radius = hm.radial_map(v, f, frame)
    bad = hm.suggest_bad_cells(radius, frame)
    # the face's upper half (orbits, nasal aperture) in front: theta within 40 degrees of -Y
    z = frame.heights()
    t = np.degrees(frame.thetas())
    front = (t < 40) | (t > 320)
    upper_face = (z > np.percentile(v[:, 2], 35)) & (z < np.percentile(v[:, 2], 75))
    assert bad[np.ix_(upper_face, front)].mean() > 0.1
    for fill in (exo.fill_by_badness, exo.fill_biharmonic):
        filled = fill(radius, bad, True)
        assert (filled > 0).all()
        pts, tris = exo.grid_mesh(filled, frame)
        e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert (counts == 2).all()


@pytest.mark.slow
@pytest.mark.data(SIEMENS_DICOM)
def test_siemens_bone_maps_the_skull_and_closes_it():
    """Head and chest: the map stops at the neck, and the exo-surface closes over the face."""
    exo = core.exo_surface
    r = core.progress.run(core.ct_import.import_ct(str(SIEMENS_DICOM), target_faces=50000))
    v, f = r.bone.vertices.astype(np.float64), r.bone.faces
    hm = core.heightmap
    heights = hm.skull_heights(v)
    assert heights[0] > v[:, 2].min() + 0.1  # the shoulders and ribs are left below
    frame = hm.frame_for(v, 256, 256, hm.least_shadowed_center(v, f, heights=heights), heights)
    radius = hm.radial_map(v, f, frame)
    bad = hm.suggest_bad_cells(radius, frame)
    t = np.degrees(frame.thetas())
    z = frame.heights()
    front = (t < 40) | (t > 320)
    face = (z > heights[0] + 0.3 * (heights[1] - heights[0])) & (
        z < heights[0] + 0.7 * (heights[1] - heights[0]))
    assert bad[np.ix_(face, front)].mean() > 0.1  # orbits and nasal aperture marked
    filled = exo.fill_biharmonic(radius, bad, True)
    pts, tris = exo.grid_mesh(filled, frame)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (filled > 0).all() and (counts == 2).all()


@pytest.mark.parametrize("wrap", [False, True])
def test_biharmonic_fill_is_scikit_images_inpainting(wrap):
    """The fill solves Damelin and Hoang's equations itself (a symmetric factorisation):
    the same cells as scikit-image's own solver, on small maps with holes on every edge,
    rows with no good cell, and a hole across the seam."""
    from skimage.restoration import inpaint_biharmonic

    rng = np.random.default_rng(7)
    for rows, cols, share in [(9, 12, 0.3), (14, 10, 0.6), (20, 24, 0.85), (6, 40, 0.5)]:
        radius = rng.uniform(0.04, 0.09, (rows, cols))
        bad = rng.random((rows, cols)) < share
        bad[0, :] = True  # a whole row: the fill clips its overshoot to the good range
        bad[:, 0] |= wrap  # the seam
        pad = cols // 4 if wrap else 0
        expected = inpaint_biharmonic(np.pad(radius, ((0, 0), (pad, pad)), mode="wrap"),
                                      np.pad(bad, ((0, 0), (pad, pad)), mode="wrap"))
        filled = core.exo_surface.fill_biharmonic(radius, bad, wrap)
        assert filled.dtype == np.float32
        np.testing.assert_allclose(filled, expected[:, pad:pad + cols], rtol=0, atol=1e-7)
        assert (filled[~bad] == radius[~bad].astype(np.float32)).all()


def test_biharmonic_fill_reproduces_a_smooth_map():
    """A field whose discrete Laplacian is zero (a plane plus x^2 - y^2) is biharmonic:
    filled back exactly where it is bad, away from the reflecting edges."""
    rows, cols = 30, 30
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float64)
    radius = 0.05 + 1e-4 * (x - 3 * y) + 1e-5 * (x * x - y * y)  # harmonic, so biharmonic
    bad = np.zeros((rows, cols), bool)
    bad[10:20, 8:22] = True
    filled = core.exo_surface.fill_biharmonic(radius, bad, False)
    np.testing.assert_allclose(filled[bad], radius[bad], rtol=0, atol=2e-7)
