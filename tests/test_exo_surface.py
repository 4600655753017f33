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
