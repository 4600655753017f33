"""phantom.py, the synthetic head whose analytic truth is the project's yardstick, checked
against independent formulas: distances to an ellipsoid by brute force (a dense
parametric search refined by scipy), ray crossings of spheres by hand, the layout of its
features from the ellipsoid equations, its voxels against the materials and the ramp
(noise off, a coarse grid), its DICOM series read back by pydicom, its meshes closed."""

import numpy as np
import pytest
from conftest import core

RADII = (80.0, 100.0, 92.0)  # the skin's, mm
CENTRE = (0.0, -4.0, -2.0)


def brute_distance(p, centre, radii):
    """The distance from p to the ellipsoid surface: the nearest of a dense grid of surface
    points, refined by Nelder-Mead over the two angles."""
    from scipy.optimize import minimize

    c, r = np.asarray(centre, float), np.asarray(radii, float)

    def surface(th, ph):
        return c + r * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)],
                                -1)

    th, ph = np.meshgrid(np.linspace(0, np.pi, 181), np.linspace(-np.pi, np.pi, 361),
                         indexing="ij")
    d = np.linalg.norm(surface(th, ph) - p, axis=-1)
    k = np.unravel_index(np.argmin(d), d.shape)
    best = minimize(lambda a: np.linalg.norm(surface(a[0], a[1]) - p), [th[k], ph[k]],
                    method="Nelder-Mead", options=dict(xatol=1e-12, fatol=1e-13, maxiter=4000))
    return float(best.fun)


def test_ellipsoid_distance_is_the_brute_force_one():
    ph = core.phantom
    rng = np.random.default_rng(2)
    # inside and outside, near and far, in every octant
    u = rng.normal(size=(12, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    scale = np.array([0.3, 0.7, 0.95, 0.99, 1.01, 1.1, 1.5, 2.5, 0.5, 0.9, 1.05, 1.3])
    p = np.asarray(CENTRE) + u * np.asarray(RADII) * scale[:, None]
    got = ph.ellipsoid_distance(p, CENTRE, RADII)
    truth = [brute_distance(q, CENTRE, RADII) for q in p]
    np.testing.assert_allclose(got, truth, rtol=1e-7, atol=1e-7)
    # on the axes, by hand: outside along x, inside near the smallest radius's pole
    c = np.asarray(CENTRE)
    axes = c + np.array([[90.0, 0, 0], [0, 0, -80.0], [10.0, 0, 0], [0, -130.0, 0]])
    np.testing.assert_allclose(ph.ellipsoid_distance(axes, CENTRE, RADII),
                               [10.0, 12.0, 70.0, 30.0], rtol=1e-10)


def test_ellipsoid_signed_distance_first_order():
    ph = core.phantom
    # a sphere: exact (r - R)
    p = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 10.0], [1.0, 1.0, 1.0]], np.float32)
    np.testing.assert_allclose(ph._ellipsoid_sd(p, (0, 0, 0), (5, 5, 5)),
                               [0.0, 5.0, np.sqrt(3) - 5], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ph._sphere_sd(p, (0, 0, 0), 5.0), [0.0, 5.0, np.sqrt(3) - 5],
                               rtol=1e-6)
    np.testing.assert_allclose(ph._sphere_sd(p, (3, 4, 0), 2.0), [-2.0, np.sqrt(125) - 2,
                                                                  np.sqrt(14) - 2], rtol=1e-6)
    # an ellipsoid: zero on it, the sign of the side, and to first order the distance
    rng = np.random.default_rng(3)
    u = rng.normal(size=(8, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    on = np.asarray(CENTRE) + u * RADII
    np.testing.assert_allclose(ph._ellipsoid_sd(on.astype(np.float32), CENTRE, RADII), 0.0,
                               atol=2e-4)
    for f in (0.99, 1.01):
        q = np.asarray(CENTRE) + u * RADII * f
        sd = ph._ellipsoid_sd(q.astype(np.float32), CENTRE, RADII)
        truth = np.array([brute_distance(x, CENTRE, RADII) for x in q]) * np.sign(f - 1)
        np.testing.assert_allclose(sd, truth, rtol=0.03)


def test_ray_crossings_of_spheres_by_hand():
    ph = core.phantom
    c, r = np.zeros(3), np.full(3, 2.0)
    o = np.array([[-10.0, 0, 0], [0, 0, 0], [-10.0, 2.0, 0], [-10.0, 2.5, 0], [10.0, 0, 0],
                  [-2.0, 0, 0], [0, 0, 0.5]])
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0],
                  [1.0, 0, 0], [0, 0, 1.0]])
    # outside toward it: 8; from the centre: the radius; grazing (the discriminant exactly
    # 0): a hit at 10; passing by: none; pointing away: none; starting on it, inward: the
    # far side 4 on; inside, off centre: 1.5
    np.testing.assert_allclose(ph.ray_ellipsoid(o, d, c, r), [8, 2, 10, np.inf, np.inf, 4, 1.5],
                               rtol=1e-14)
    # a near crossing (t below 1) is the first one
    near = ph.ray_ellipsoid(np.array([[-2.5, 0, 0]]), np.array([[1.0, 0, 0]]), c, r)
    assert near.tolist() == [0.5]
    # an ellipsoid: from its centre, each semi-axis; a direction twice as long, half the t
    e = np.array([3.0, 5.0, 7.0])
    dirs = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, 2.0]])
    np.testing.assert_allclose(ph.ray_ellipsoid(np.tile([1.0, 2, 3], (4, 1)), dirs, [1, 2, 3], e),
                               [3, 5, 7, 3.5], rtol=1e-14)
    # a ray along x at (y, z) = (1, 2) from far off: x = 1 - 3 sqrt(1 - 1/25 - 4/49)
    t = ph.ray_ellipsoid(np.array([[-20.0, 1, 2]]), np.array([[1.0, 0, 0]]), [0, 0, 0], e)
    assert t[0] == pytest.approx(20 - 3 * np.sqrt(1 - 1 / 25 - 4 / 49), rel=1e-13)


def test_the_phantoms_grid():
    ph = core.phantom.HeadPhantom()
    # 192 x 238 x 204 mm at 0.75 x 0.75 x 1 mm: 257 columns, 318 rows (238 / 0.75 rounds
    # to 317), 205 slices
    assert ph.shape == (205, 318, 257)
    a = ph.index_to_world
    truth = np.array([[0, 0, 0.75e-3, -0.096], [0, 0.75e-3, 0, -0.112], [1e-3, 0, 0, -0.104],
                      [0, 0, 0, 1.0]])
    np.testing.assert_allclose(a, truth, rtol=1e-15)
    coarse = core.phantom.HeadPhantom(spacing=(4.0, 3.0, 2.0))
    assert coarse.shape == (52, 80, 97)
    np.testing.assert_allclose(np.diag(coarse.index_to_world[[2, 1, 0]][:, :3]),
                               [4e-3, 3e-3, 2e-3], rtol=1e-15)


def on_ellipsoid(p, centre, radii):
    return float(np.sum(((np.asarray(p) - centre) / np.asarray(radii)) ** 2))


def test_features_sit_where_the_description_says():
    ph = core.phantom.HeadPhantom()
    outer = np.array(ph.skull_outer)
    left, right = ph.orbit_centres
    for centre, x, z in ((left, -32, 12), (right, 32, 12), (ph.nasal_centre, 0, -22)):
        assert on_ellipsoid(centre, 0, outer) == pytest.approx(1.0, abs=1e-12)
        assert (centre[0], centre[2]) == (x, z) and centre[1] < -50  # in front: -y (LPS)
    assert left[1] == pytest.approx(-88 * np.sqrt(1 - (32 / 70) ** 2 - (12 / 80) ** 2),
                                    rel=1e-12)
    m = ph.marker_centre
    assert on_ellipsoid(m, 0, outer) == pytest.approx(1.0, abs=1e-12)
    assert m[0] > 60 and (m[1], m[2]) == (0.0, 25.0)  # +X: the patient's left
    assert ph._on_skull_front(70.0, 0.0) == (70.0, 0.0, 0.0)  # the rim: y = 0
    assert ph._on_skull_front(80.0, 0.0)[1] == 0.0  # past it: clamped, not NaN
    f32 = np.float32

    def at(*pts):
        return np.array(pts, f32)

    # signed distances at the features' own centres and beside them
    np.testing.assert_allclose(ph.holes_sd(at(left, right, ph.nasal_centre)), [-17, -17, -12],
                               atol=1e-4)
    mid = (70 + 63) / 2  # half way through the shell on +x, the marker above
    np.testing.assert_allclose(ph.bone_sd(at((0, 0, -(80 + 73) / 2), (-mid, 0, 0), m,
                                             (-10, 0, 0), (0, 0, -120))),
                               [-3.5, -3.5, -9, 53, 40], atol=2e-3)
    assert ph.bone_sd(at(left))[0] > 0 and ph.bone_sd(at(ph.nasal_centre))[0] > 0  # holes
    s = np.array([0.0, -86.0, -40.0])  # the sinus, in the facial tissue
    assert ph.sinus_centre == tuple(s) and (ph.skin_centre, ph.skin_radii) == (CENTRE, RADII)
    np.testing.assert_allclose(ph.airway_sd(at(s, s + (0, 0, -20), s + (0, 0, 10),
                                               s + (0, 4.5, -20))), [-5, -2.5, 5, 2], atol=1e-4)
    np.testing.assert_allclose(ph.couch_sd(at((0, 116, 0), (0, 100, 0), (0, 125, 0))),
                               [-4, 12, 5], atol=1e-5)
    # a sinus off the midline: its channel follows it
    aside = core.phantom.HeadPhantom(sinus_centre=(10.0, -80.0, -40.0))
    np.testing.assert_allclose(aside.airway_sd(at((10, -80, -60), (13, -84, -60), (10, -80, -40))),
                               [-2.5, 2.5, -5], atol=1e-4)


@pytest.fixture(scope="module")
def quiet():
    """The phantom at 4 mm, noise off."""
    ph = core.phantom.HeadPhantom(spacing=(4.0, 4.0, 4.0), noise_hu=0.0)
    seen = []
    vol = core.progress.run(ph.volume(), seen.append)
    return ph, vol, seen


def voxel_centres(ph, vol):
    nz, ny, nx = vol.hu.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([k, j, i, np.ones_like(k)], -1).reshape(-1, 4).astype(float)
    return (idx @ vol.index_to_world.T)[:, :3] * 1e3  # mm


def test_voxels_hold_the_materials(quiet):
    ph, vol, seen = quiet
    assert vol.hu.dtype == np.int16 and vol.hu.shape == ph.shape == (52, 61, 49)
    assert (vol.source, vol.description) == ("synthetic phantom", "Face Tissue head phantom")
    assert vol.notes == ["synthetic phantom with analytic ground truth"]
    p = voxel_centres(ph, vol)
    hu = vol.hu.reshape(-1)
    ramp = 4.0 * 1.2
    f32 = p.astype(np.float32)
    skin = core.phantom._ellipsoid_sd(f32, ph.skin_centre, ph.skin_radii)
    bone = ph.bone_sd(f32)
    air = ph.airway_sd(f32)
    couch = ph.couch_sd(f32)
    # half a ramp (and a hair) from a boundary, a voxel is wholly on its side
    half = ramp / 2 + 0.01
    clear = (np.abs(bone) > half) & (np.abs(air) > half) & (np.abs(couch) > half)
    specks = hu == 1200
    # deep in each material, its value exactly
    far_air = air > half
    for sel, value in ((clear & far_air & (skin < -half) & (bone > half), 40),
                       (clear & (skin > half) & (couch > half), -1000),
                       (far_air & (bone < -half) & (skin < -half), 800),
                       (far_air & (couch < -half) & (skin > half), 0),
                       ((air < -half) & (skin < -half) & (bone > half), -1000)):  # the sinus
        assert sel.sum() > 0 and np.all(hu[sel & ~specks] == value), value
    # across the skin, the partial-volume ramp: air to tissue linearly over 4.8 mm
    edge = clear & far_air & ~specks & (np.abs(skin) < ramp / 2)
    occupancy = np.clip(0.5 - skin[edge] / ramp, 0, 1)
    np.testing.assert_allclose(hu[edge], -1000 + 1040 * occupancy, atol=0.51)
    assert edge.sum() > 500
    # the specks: 2 x 2 x 2 blocks of 1200 in the air (as many as measured)
    assert specks.sum() == 8 * 9
    assert np.all(skin[specks] > -ramp)  # in the air, or at most its edge
    # progress: every 16th slice, then ready
    assert [q.fraction for q in seen] == [0.0, 16 / 52, 32 / 52, 48 / 52, 1.0]
    assert seen[-1].message == "phantom ready"


def test_the_noise_is_gaussian_at_its_level():
    ph = core.phantom.HeadPhantom(spacing=(6.0, 6.0, 6.0))
    vol = core.progress.run(ph.volume())
    p = voxel_centres(ph, vol).astype(np.float32)
    skin = core.phantom._ellipsoid_sd(p, ph.skin_centre, ph.skin_radii)
    deep_air = (skin > 10) & (ph.couch_sd(p) > 10)
    values = vol.hu.reshape(-1)[deep_air & (vol.hu.reshape(-1) != 1200)].astype(float)
    assert np.mean(values) == pytest.approx(-1000, abs=0.5)
    assert np.std(values) == pytest.approx(10.0, abs=0.5)
    # clipped at -1024 (a CT's floor): some noise below it
    assert vol.hu.min() == -1024
    # the noise as drawn (every pinned figure downstream depends on it)
    assert vol.hu[0, 0, :6].tolist() == [-1000, -997, -1003, -1009, -1005, -1010]
    # another seed, another noise; the same seed, the same
    again = core.progress.run(core.phantom.HeadPhantom(spacing=(6.0, 6.0, 6.0)).volume())
    np.testing.assert_array_equal(again.hu, vol.hu)
    other = core.progress.run(core.phantom.HeadPhantom(spacing=(6.0, 6.0, 6.0), seed=8).volume())
    assert np.any(other.hu != vol.hu)


def test_the_truths_in_metres():
    ph = core.phantom.HeadPhantom()
    mm = 1e-3
    c = np.array(CENTRE)
    # 5 mm outside the skin on its z axis, 3 mm inside on its x axis
    pts = np.array([c + (0, 0, 92 + 5), c + (80 - 3, 0, 0)]) * mm
    np.testing.assert_allclose(ph.skin_distance(pts), [5 * mm, 3 * mm], rtol=1e-9)
    # between the skull's ellipsoids on +x: 2 mm from the outer (70), 5 from the inner (63)
    q = np.array([[68.0, 0, 0], [66.0, 0, 0], [0, 0, 100.0]]) * mm
    np.testing.assert_allclose(ph.skull_distance(q), [2 * mm, 3 * mm, 20 * mm], rtol=1e-9)
    np.testing.assert_allclose(ph.outer_skull_distance(q), [2 * mm, 4 * mm, 20 * mm], rtol=1e-9)
    # and on +y (the outer 88, the inner 81)
    q = np.array([[0, 85.0, 0], [0, 83.0, 0]]) * mm
    np.testing.assert_allclose(ph.skull_distance(q), [3 * mm, 2 * mm], rtol=1e-9)
    assert ph.bone_sd(np.array([[0, 84.5, 0]], np.float32))[0] == pytest.approx(-3.5, abs=2e-3)
    # tissue thickness: from the skin on +x inward to the outer skull
    skin_x = np.array([[80.0, -4.0, -2.0]]) * mm
    t = ph.tissue_thickness(skin_x, np.array([[-1.0, 0, 0]]))
    assert t[0] == pytest.approx((80 - 70 * np.sqrt(1 - (4 / 88) ** 2 - (2 / 80) ** 2)) * mm,
                                 rel=1e-12)
    # the tissue over the skull: 8 mm at the back, about 16 mm over the face
    back, front = np.array([[0.0, 96.0, -2.0], [0.0, -104.0, -2.0]]) * mm
    down = np.sqrt(1 - (2 / 80) ** 2)  # the skull's outer ellipsoid at z = -2 mm
    t = ph.tissue_thickness(np.array([back, front]), np.array([[0, -1.0, 0], [0, 1.0, 0]]))
    np.testing.assert_allclose(t, [(96 - 88 * down) * mm, (104 - 88 * down) * mm], rtol=1e-12)
    # features: near an orbit, the marker and the airway; not on the back of the head
    near = ph.near_features(np.array([ph.orbit_centres[0], ph.marker_centre,
                                      ph.sinus_centre, (0.0, 88.0, 0.0)]) * mm)
    assert near.tolist() == [True, True, True, False]
    # the margin: 3 mm outside the marker's sphere is near with 4, not with 2
    out = np.array([[ph.marker_centre[0] + 9 + 3, 0.0, 25.0]]) * mm
    assert ph.near_features(out).tolist() == [True]
    assert ph.near_features(out, margin_mm=2.0).tolist() == [False]
    # exactly the margin from the nasal hole (16 mm above its centre, radius 12): not near
    nasal = np.array(ph.nasal_centre)
    edge = np.array([nasal + (0, 0, 16.0), nasal + (0, 0, 15.99)]) * mm
    assert ph.near_features(edge).tolist() == [False, True]


def test_a_dicom_series_read_back(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    hu = np.arange(5 * 4 * 5, dtype=np.int16).reshape(5, 4, 5) * 25 - 1100  # -1100 .. 1375
    hu[0, 0, 0] = 3500
    a = np.array([[0, 0, 0.5e-3, -0.01], [0, 0.6e-3, 0, 0.02], [2e-3, 0, 0, 0.03], [0, 0, 0, 1]])
    vol = core.volume.Volume(hu, a, "test")
    seen = []
    paths = core.progress.run(core.phantom.write_dicom_series(vol, str(tmp_path / "s")),
                              seen.append)
    assert len(paths) == 5 and [q.fraction for q in seen] == [0.0, 1.0]
    names = sorted(p.rsplit("/", 1)[1] for p in paths)
    assert names == [f"IM{k:04d}.dcm" for k in range(5)]
    for k, path in enumerate(paths):
        ds = pydicom.dcmread(path)
        assert ds.Modality == "CT" and int(ds.InstanceNumber) == 5 - k
        np.testing.assert_allclose([float(x) for x in ds.ImagePositionPatient],
                                   [-10.0, 20.0, 30.0 + 2.0 * k], atol=1e-6)
        np.testing.assert_allclose([float(x) for x in ds.ImageOrientationPatient],
                                   [1, 0, 0, 0, 1, 0], atol=1e-6)
        np.testing.assert_allclose([float(x) for x in ds.PixelSpacing], [0.6, 0.5], atol=1e-6)
        assert float(ds.SliceThickness) == pytest.approx(2.0)
        assert (ds.Rows, ds.Columns) == (4, 5)
        assert (ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation) == \
            (16, 12, 11, 0)
        assert (float(ds.RescaleIntercept), float(ds.RescaleSlope)) == (-1024.0, 1.0)
        # stored unsigned, 12 bits: -1100 clipped to -1024, 3500 to 3071
        truth = np.clip(hu[k].astype(int), -1024, 3071)
        np.testing.assert_array_equal(ds.pixel_array.astype(int) - 1024, truth)
        assert str(ds.PatientName) == "FaceTissue^Phantom"
    # into a folder that is there already
    assert len(core.progress.run(core.phantom.write_dicom_series(vol, str(tmp_path)))) == 5
    # the file names do not follow the slices (a permutation by a fixed seed, as measured)
    assert [p.rsplit("/", 1)[1][2:6] for p in paths] == ["0004", "0000", "0001", "0002", "0003"]


def test_ellipsoid_meshes_are_closed_outward_and_on_it():
    verts, tris = core.phantom.ellipsoid_mesh((1.0, 2.0, 3.0), (3.0, 4.0, 5.0), 16, 8)
    assert verts.shape == (2 + 7 * 16, 3) and tris.shape == (2 * 16 + 2 * 6 * 16, 3)
    np.testing.assert_allclose([on_ellipsoid(v, (1, 2, 3), (3, 4, 5)) for v in verts], 1.0,
                               rtol=1e-12)
    np.testing.assert_allclose(verts[0], [1, 2, 8])
    np.testing.assert_allclose(verts[-1], [1, 2, -2])
    # closed: every edge twice, once each way; Euler characteristic 2
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    fwd = {tuple(x) for x in e}
    assert len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)
    assert len(verts) - len(e) // 2 + len(tris) == 2
    # outward: the enclosed volume positive, near 4/3 pi abc
    p = verts[tris] - [1.0, 2.0, 3.0]
    vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    assert 0.8 * 80 * np.pi < vol < 80 * np.pi
    fine = core.phantom.ellipsoid_mesh((0, 0, 0), (3.0, 4.0, 5.0))
    assert len(fine[0]) == 2 + 127 * 256
    # by default the first longitude is at 0 (y = 0); the phase turns the longitudes
    assert fine[0][1][1] == 0.0 and fine[0][1][0] > 0
    turned, _t = core.phantom.ellipsoid_mesh((0, 0, 0), (1.0, 1.0, 1.0), 4, 2, phase=0.25)
    assert turned[1].tolist() == pytest.approx([np.cos(0.25), np.sin(0.25), 0.0], abs=1e-12)
