"""AUTO thresholds: levels from the histogram for scans whose values are not HU."""

import numpy as np
import pytest
from conftest import SIEMENS_DICOM, core

# A cone-beam-like copy of the phantom: HU scaled and offset, no HU rescale in the header.
GAIN, OFFSET = 0.6, 750.0


def run(step):
    return core.progress.run(step)


def cbct_like(vol):
    values = np.rint(vol.hu.astype(np.float32) * GAIN + OFFSET).astype(np.int16)
    return core.volume.Volume(values, vol.index_to_world, "cbct-like", "cone-beam-like")


def _distances_mm(a, b):
    from scipy.spatial import cKDTree

    return cKDTree(b.vertices).query(a.vertices)[0] * 1000


# -- small exact cases (hand-computed truth) ---------------------------------------------------

def _hist(air, tissue, counts=(1, 2, 3, 4, 5, 6, 7, 8), lo=0.0, hi=8.0):
    return core.levels.Histogram(np.array(counts), lo, hi, 0.5 * (air + tissue), air, tissue)


def test_the_line_through_the_two_peaks_by_hand():
    h = _hist(150.0, 774.0)  # -1000 HU at 150, 40 HU at 774: 0.6 per HU, offset 750
    assert h.level(-1000.0) == pytest.approx(150.0, abs=1e-12)
    assert h.level(40.0) == pytest.approx(774.0, abs=1e-12)
    assert h.level(300.0) == pytest.approx(930.0, abs=1e-12)
    assert h.level(-300.0) == pytest.approx(570.0, abs=1e-12)
    np.testing.assert_allclose(h.to_hu([150.0, 774.0, 930.0, 0.0]), [-1000.0, 40.0, 300.0, -1250.0],
                               atol=1e-9)
    np.testing.assert_allclose(h.centres, [0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5], atol=1e-15)
    np.testing.assert_allclose(_hist(0.0, 1.0, (1, 1, 1, 1), -2.0, 6.0).centres, [-1, 1, 3, 5],
                               atol=1e-15)
    c, lo, hi = h.shown(False, bins=4)
    np.testing.assert_array_equal(c, [3, 7, 11, 15])
    assert (lo, hi) == (0.0, 8.0)
    c, lo, hi = h.shown(True, bins=2)
    np.testing.assert_array_equal(c, [10, 26])
    assert lo == pytest.approx(-1250.0, abs=1e-9) and hi == pytest.approx(
        -1000 + (8 - 150) / 0.6, abs=1e-9)
    full = core.levels.Histogram(np.ones(512, np.int64), 0.0, 1.0, 0.5, 0.1, 0.9)
    assert len(full.shown(False)[0]) == 128  # the panel's picture: 128 bars


def test_what_looks_like_hu_by_hand():
    # air within 150 of -1000 and soft tissue within 100 of 40, the ends included
    for air, tissue, want in ((-1000, 40, True), (-1150, 40, True), (-850, 40, True),
                              (-1000, 140, True), (-1000, -60, True), (-1151, 40, False),
                              (-849, 40, False), (-1000, 141, False), (-1000, -61, False),
                              (150, 774, False)):
        assert _hist(float(air), float(tissue)).looks_like_hu() is want, (air, tissue)


def test_assess_reasons_by_hand():
    lv, vol_ = core.levels, core.volume.Volume
    hu = np.zeros((2, 2, 2), np.int16)

    def vol(calibrated, calibration=""):
        return vol_(hu, np.eye(4), "v", calibrated=calibrated, calibration=calibration)

    hu_like, other = _hist(-1000.0, 40.0), _hist(150.0, 774.0)
    assert lv.assess(vol(False, "cone-beam"), hu_like) == (False, "cone-beam")
    assert lv.assess(vol(None), None) == (False, "its histogram has no air and body apart")
    assert lv.assess(vol(True, "RescaleType HU"), None) == (True, "RescaleType HU")
    assert lv.assess(vol(None), hu_like) == (True, "air and soft tissue where HU puts them")
    assert lv.assess(vol(True, "RescaleType HU"), other) == (
        False, "its air peak is at 150 and its soft tissue at 774, not near -1000 and 40 HU")
    with pytest.raises(core.errors.FaceTissueError, match="'HU' or 'AUTO', not 'hu'"):
        lv.choose_levels(vol(None), 300.0, -300.0, 'hu')


def _two_peaks(air=100, tissue=700, top=1500, padding=None, shape=(10, 10, 10)):
    """60% of the voxels at ``air``, 30% at ``tissue``, 10% spread up to ``top``."""
    n = int(np.prod(shape))
    v = np.full(n, float(air))
    v[:int(0.3 * n)] = tissue
    v[int(0.3 * n):int(0.4 * n)] = np.linspace(air, top, int(0.1 * n))
    if padding is not None:
        v[-int(0.2 * n):] = padding
    return core.volume.Volume(v.reshape(shape).astype(np.int16), np.eye(4) * 0.001, "p.nrrd",
                              calibrated=False, calibration="a test")


def test_histogram_peaks_of_a_two_valued_scan():
    lv = core.levels
    h = lv.histogram(_two_peaks())
    w = (h.hi - h.lo) / 512
    # 512 bins from the 0.05th to the 99.95th percentile (the top voxel out)
    assert len(h.counts) == 512 and h.counts.sum() == 999
    # the top two voxels 1485 and 1500 (the spread's last steps): 99.95% half way between
    assert h.lo == pytest.approx(100.0) and h.hi == pytest.approx(1492.5, abs=0.01)
    # the peaks' bins: the first (air), and two below the one holding 700 (the 5-bin
    # smoothing spreads the spike over 5 equal bins: the first of them wins)
    assert abs(h.air - (100 + w / 2)) < 0.1 * w
    assert abs(h.tissue - (700 - 2 * w)) < w
    assert h.air < h.split < h.tissue
    levels = lv.choose_levels(_two_peaks(), 300.0, -300.0, 'AUTO')
    # -1000 HU at 100 and 40 at 700: 300 HU at 100 + 1300 * 600 / 1040 = 850
    assert levels.auto and not levels.calibrated
    assert levels.bone == pytest.approx(850.0, abs=3 * w) and levels.skin == pytest.approx(
        100 + 700 * 600 / 1040, abs=3 * w)
    # tagged padding (stored -2000) is left out: the same peaks
    padded = _two_peaks(padding=-2000)
    padded.padding_value = -2000.0
    p = lv.histogram(padded)
    assert p.lo >= 100 - 1e-9 and 798 <= p.counts.sum() <= 800
    assert p.air == pytest.approx(h.air, abs=w) and p.tissue == pytest.approx(h.tissue, abs=w)
    # a body of under 1% of the scan has no peak above the split; 1% has
    for body, want in ((9, None), (10, 1000.0)):
        # air: 0 and 1, and a little 2 to 20 (no padding's lone value, an Otsu split
        # above it); the body at 1000
        values = (np.arange(1000) % 2).astype(np.int16)
        values[body:body + 10] = np.arange(1, 11) * 2
        values[:body] = 1000
        h = lv.histogram(core.volume.Volume(values.reshape(10, 10, 10), np.eye(4), "body"))
        assert (h if h is None else h.tissue) == pytest.approx(want, abs=4), body


def test_untagged_padding_by_hand():
    up = core.levels.untagged_padding
    rest = np.linspace(0.0, 100.0, 98)
    # 2 of 100 at -10: 2% of the scan, 10 below the rest (a tenth of its span 100)
    assert up(np.r_[-10.0, -10.0, rest]) == -10.0
    assert np.isnan(up(np.r_[-9.9, -9.9, rest]))  # the gap too small
    assert np.isnan(up(np.r_[-10.0, rest, 50.0]))  # 1% only
    assert np.isnan(up(np.full(50, -10.0)))  # nothing above it
    assert up(np.r_[np.full(30, -500.0), rest]) == -500.0


@pytest.fixture(scope="module")
def phantom_2mm():
    phantom = core.phantom.HeadPhantom(spacing=(2.0, 1.5, 1.5))
    return phantom, run(phantom.volume())


def test_the_picture_and_the_sample_by_hand():
    lv = core.levels
    assert lv.histogram_picture(np.ones(8), 0.0, 1.0, 0.5, 0.2).shape == (256, 256, 4)
    skin_c, bone_c = (0.95, 0.55, 0.45, 1.0), (0.98, 0.95, 0.80, 1.0)
    # levels on the range's very ends: drawn in the first and the last column
    img = lv.histogram_picture(np.ones(8), 0.0, 7.0, bone=7.0, skin=0.0, size=(8, 20))
    np.testing.assert_allclose(img[:, 0], np.broadcast_to(skin_c, (20, 4)))
    np.testing.assert_allclose(img[:, 6:8], np.broadcast_to(bone_c, (20, 2, 4)))
    assert not np.isclose(img[:, 1:6], skin_c).all(axis=-1).any()
    # a 400^3 scan on a lattice of stride 3 (the smallest within 4 million voxels)
    big = np.broadcast_to(np.int16(0), (400, 400, 400))
    assert lv._sample(big).size == 134 ** 3
    assert lv._sample(np.broadcast_to(np.int16(0), (158, 158, 158))).size == 158 ** 3
    assert lv._sample(np.broadcast_to(np.int16(0), (159, 159, 159))).size == 80 ** 3  # 4.02 M


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_auto_levels_on_a_cone_beam_like_scan_match_the_hu_surfaces(phantom_2mm):
    """Undecimated, both meshes sit on the same voxel edges: a vertex's distance to the
    other mesh's nearest vertex is how far the level moved the surface."""
    phantom, hu = phantom_2mm
    ref = run(core.ct_import.import_ct("", volume=hu, target_faces=0))
    got = run(core.ct_import.import_ct("", volume=cbct_like(hu), thresholds='AUTO',
                                       target_faces=0))
    lv = got.levels
    assert lv.auto and not lv.calibrated and "air peak" in lv.reason
    # the true levels for 300 and -300 HU in the scan's own values
    assert lv.bone == pytest.approx(300 * GAIN + OFFSET, abs=3)  # measured 928 of 930
    assert lv.skin == pytest.approx(-300 * GAIN + OFFSET, abs=3)  # 569 of 570
    for a, b, truth in ((got.bone, ref.bone, phantom.skull_distance),
                        (got.skin, ref.skin, phantom.skin_distance)):
        d = _distances_mm(a, b)
        t = [np.median(truth(p[~phantom.near_features(p)])) * 1000
             for p in (a.vertices.astype(np.float64), b.vertices.astype(np.float64))]
        print(f"{a.name}: {np.median(d):.3f} mm from the HU surface (median), 95% "
              f"{np.percentile(d, 95):.3f} mm; from the truth {t[0]:.3f} mm (HU: {t[1]:.3f})")
        # measured bone 0.012 / 0.031 mm, skin 0.004 / 0.013 mm (the goal 0.5 mm median)
        assert np.median(d) < 0.015 and np.percentile(d, 95) < 0.04
        assert abs(t[0] - t[1]) < 0.02
    assert any("AUTO levels from the histogram" in n for n in got.notes)


def test_as_given_on_an_uncalibrated_scan_says_so(phantom_2mm):
    levels = core.levels.choose_levels(cbct_like(phantom_2mm[1]), 300.0, -300.0, 'HU')
    assert (levels.bone, levels.skin) == (300.0, -300.0) and not levels.calibrated
    note = core.ct_import._levels_note(levels, 300.0, -300.0)
    assert "do not look like calibrated HU" in note and "AUTO" in note


def test_auto_keeps_the_thresholds_of_a_calibrated_scan(phantom_2mm):
    levels = core.levels.choose_levels(phantom_2mm[1], 250.0, -400.0, 'AUTO')
    assert (levels.bone, levels.skin) == (250.0, -400.0)
    assert levels.calibrated and not levels.auto
    h = levels.histogram
    assert h.air == pytest.approx(-1000, abs=10) and h.tissue == pytest.approx(40, abs=10)


def test_header_says_cone_beam(tmp_path):
    """A cone-beam scanner's name in the header marks the values uncalibrated, whatever
    they look like; RescaleType HU marks them calibrated."""
    import pydicom

    vol = run(core.phantom.HeadPhantom(spacing=(6.0, 4.0, 4.0)).volume())
    paths = run(core.phantom.write_dicom_series(vol, str(tmp_path / "a")))
    got = run(core.volume_io.load_volume(str(tmp_path / "a")))
    assert got.calibrated is None and got.calibration == ""  # the values decide
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.Manufacturer = "Planmeca"
        ds.save_as(p)
    got = run(core.volume_io.load_volume(str(tmp_path / "a")))
    assert got.calibrated is False and "planmeca" in got.calibration
    levels = core.levels.choose_levels(got, 300.0, -300.0, 'AUTO')
    assert levels.auto  # the values look like HU here, but the header wins
    for p in paths:
        ds = pydicom.dcmread(p)
        del ds.Manufacturer
        ds.RescaleType = "HU"
        ds.save_as(p)
    assert run(core.volume_io.load_volume(str(tmp_path / "a"))).calibrated is True


def test_auto_without_peaks_is_refused():
    hu = np.zeros((8, 8, 8), np.int16)
    vol = core.volume.Volume(hu, np.eye(4) * 0.001, "flat.nrrd", calibrated=False,
                             calibration="a test")
    with pytest.raises(core.errors.FaceTissueError, match="flat.nrrd: the values are not "
                       "calibrated HU .* no air and soft-tissue peaks"):
        core.levels.choose_levels(vol, 300.0, -300.0, 'AUTO')


@pytest.mark.data(SIEMENS_DICOM)
def test_real_siemens_peaks_are_where_hu_puts_them():
    vol = run(core.volume_io.load_volume(str(SIEMENS_DICOM), voxel_size_mm=2.0))
    h = core.levels.histogram(vol)
    print(f"air {h.air:.0f}, soft tissue {h.tissue:.0f}, Otsu split {h.split:.0f}")
    assert h.air == pytest.approx(-1013, abs=20) and h.tissue == pytest.approx(43, abs=20)
    assert core.levels.assess(vol, h) == (True, "RescaleType HU")


def test_cone_beam_names_are_whole_words():
    calibration = core.dicom._calibration

    def image(maker):
        return core.dicom._Image("p", 0, 1, "s", "", "CT", None, None, None, (1, 1), 1.0, 0.0,
                                 12, False, maker=maker)

    assert calibration([image("PLANMECA PROMAX 3D")])[0] is False
    assert calibration([image("KAVO 3D EXAM DERIVED")])[0] is False
    assert calibration([image("SIEMENS ORIGINAL PRIMARY AXIAL CT PRE-MEDICATION")]) \
        == (None, "")


def _padded_copy(vol, folder, tag: bool):
    """The scan as a scanner with a round field of view writes it: stored 0 outside the
    circle, tagged PixelPaddingValue 0 or not. Made uncalibrated by the header."""
    import pydicom

    paths = run(core.phantom.write_dicom_series(vol, str(folder)))
    rows, cols = vol.hu.shape[1:]
    r, c = np.mgrid[:rows, :cols]
    outside = np.hypot(r - (rows - 1) / 2, c - (cols - 1) / 2) > 0.5 * min(rows, cols)
    for p in paths:
        ds = pydicom.dcmread(p)
        pixels = ds.pixel_array.copy()
        pixels[outside] = 0
        ds.PixelData = pixels.astype("<u2").tobytes()
        ds.Manufacturer = "Planmeca"
        if tag:
            ds.add_new(0x00280120, "US", 0)  # PixelPaddingValue
        ds.save_as(p)
    return outside.mean()


def test_tagged_padding_is_air_and_never_calibrates_auto(phantom_2mm, tmp_path):
    """A third of each slice is padding: tagged, it reads as air and is left out of the
    histogram; untagged, it is found by its gap below the rest."""
    _phantom, hu = phantom_2mm
    cbct = cbct_like(hu)
    truth = (300 * GAIN + OFFSET, -300 * GAIN + OFFSET)
    found = {}
    for tag in (False, True):
        share = _padded_copy(cbct, tmp_path / f"tag{tag}", tag)
        vol = run(core.volume_io.load_volume(str(tmp_path / f"tag{tag}")))
        try:
            levels = core.levels.choose_levels(vol, 300.0, -300.0, 'AUTO')
        except core.errors.FaceTissueError as e:  # the spike hides the peaks
            found[tag] = (np.nan, np.nan, vol)
            print(f"padding {share:.0%} of a slice, tagged {tag}: {e}")
            continue
        found[tag] = (levels.bone, levels.skin, vol)
        print(f"padding {share:.0%} of a slice, tagged {tag}: bone {levels.bone:.0f}, skin "
              f"{levels.skin:.0f} (truth {truth[0]:.0f}, {truth[1]:.0f}); {vol.notes[-1]}")
    bone, skin, vol = found[True]
    assert vol.padding_value == -1024 and any("PixelPaddingValue 0" in n for n in vol.notes)
    assert np.isclose(vol.hu[0][0, 0], -1024)
    assert bone == pytest.approx(truth[0], abs=3) and skin == pytest.approx(truth[1], abs=3)
    # untagged, the lone low value far below the rest is found as padding all the same
    assert found[False][0] == pytest.approx(truth[0], abs=3)
    assert found[False][1] == pytest.approx(truth[1], abs=3)


@pytest.mark.parametrize("pad", [-2000.0, 0.0])
def test_untagged_padding_gives_the_levels_of_no_padding(phantom_2mm, pad):
    """A round field of view padded at -2000 (far below air) or at 0 (below the
    cone-beam-like air at 150), with no tag: the same AUTO levels and surfaces as with
    no padding."""
    _phantom, hu = phantom_2mm
    plain = cbct_like(hu)
    rows, cols = plain.hu.shape[1:]
    r, c = np.mgrid[:rows, :cols]
    radius = np.hypot(r - (rows - 1) / 2, c - (cols - 1) / 2)
    # padding only 3 voxels clear of anything in any slice (the body, its couch, a noise
    # speck), as a scanner's field of view is clear of the body
    from scipy.ndimage import binary_dilation

    body = binary_dilation((plain.hu > -300 * GAIN + OFFSET).any(axis=0), iterations=3)
    outside = (radius > 0.5 * min(rows, cols)) & ~body
    assert outside.mean() > 0.05
    values = plain.hu.copy()
    values[:, outside] = pad
    padded = core.volume.Volume(values, plain.index_to_world, "padded", "padded")
    want = core.levels.choose_levels(plain, 300.0, -300.0, 'AUTO')
    got = core.levels.choose_levels(padded, 300.0, -300.0, 'AUTO')
    print(f"padding {pad:g} untagged: bone {got.bone:.1f} / {want.bone:.1f}, skin "
          f"{got.skin:.1f} / {want.skin:.1f}")
    assert got.bone == pytest.approx(want.bone, abs=1)
    assert got.skin == pytest.approx(want.skin, abs=1)
    if pad == 0.0:  # the padding nearer the air: the surfaces too
        a, b = (run(core.ct_import.import_ct("", volume=v, thresholds='AUTO', target_faces=0))
                for v in (plain, padded))
        for x, y in ((a.bone, b.bone), (a.skin, b.skin)):
            d = _distances_mm(x, y)
            assert np.percentile(d, 99) < 0.05, (x.name, np.percentile(d, 99))
    # and the lowest value of a scan clipped at air (no gap below the rest) stays in
    assert np.isnan(core.levels.untagged_padding(np.r_[np.full(100, -1024.0),
                                                      np.linspace(-1023, 2000, 900)]))


def test_the_histogram_picture_puts_bars_and_levels_where_they_belong():
    """The panel's picture: square-root bars up to 4 pixels under the top, the skin level
    pink and the bone level ivory at their columns between lo and hi; empty counts draw
    no bar (and no division by zero)."""
    hp = core.levels.histogram_picture
    grey, back = (0.55, 0.55, 0.55, 1.0), (0.12, 0.12, 0.12, 1.0)
    skin_c, bone_c = (0.95, 0.55, 0.45, 1.0), (0.98, 0.95, 0.80, 1.0)
    img = hp(np.full(8, 9), -110.0, -103.0, bone=-105.0, skin=-108.0, size=(8, 20))
    assert img.shape == (20, 8, 4)
    np.testing.assert_allclose(img[:, 1:3], np.broadcast_to(skin_c, (20, 2, 4)))
    np.testing.assert_allclose(img[:, 4:6], np.broadcast_to(bone_c, (20, 2, 4)))
    for col in (0, 3, 6, 7):  # bars of equal counts reach h - 4 rows
        np.testing.assert_allclose(img[:16, col], np.broadcast_to(grey, (16, 4)))
        np.testing.assert_allclose(img[16:, col], np.broadcast_to(back, (4, 4)))
    # a level off the picture is not drawn; a tall peak is clipped at the 97th percentile
    img = hp(np.r_[np.full(99, 4), 10000], 0.0, 100.0, bone=150.0, skin=-5.0, size=(100, 20))
    assert not np.isclose(img, skin_c).all(axis=-1).any()
    assert not np.isclose(img, bone_c).all(axis=-1).any()
    assert np.isclose(img[15, :99], grey).all()  # the low bars nearly as tall as the clip
    with np.errstate(all="raise"):
        empty = hp(np.zeros(8), 0.0, 7.0, bone=5.0, skin=2.0, size=(8, 20))
    assert np.isfinite(empty).all() and np.isclose(empty[:, 0], back).all()


def test_a_big_scan_is_sampled_within_the_histograms_budget():
    lv = core.levels
    big = np.broadcast_to(np.int16(0), (400, 400, 400))  # 64 M voxels, no memory
    n = lv._sample(big).size
    assert lv.SAMPLE_VOXELS / 27 < n <= lv.SAMPLE_VOXELS  # a lattice stride of 3: 134^3
    assert lv._sample(np.zeros((10, 10, 10), np.int16)).size == 1000  # small: every voxel
