"""Reading CT volumes: every format lands in LPS metres with its HU intact; bad input is named."""

import os

import numpy as np
import pytest
from conftest import SIEMENS_DICOM, core

# pydicom and its codecs come from the bundled wheels in a real Blender
pytestmark = pytest.mark.wheels

HERE = os.path.dirname(__file__)


def load(path, **kw):
    return core.progress.run(core.volume_io.load_volume(str(path), **kw))


def small_volume(shape=(6, 10, 12), seed=0, affine=None):
    rng = np.random.default_rng(seed)
    hu = rng.integers(-1000, 2000, shape).astype(np.int16)
    if affine is None:
        affine = np.eye(4)
        affine[:3, :3] = np.diag([2.0, 0.8, 0.7])[[2, 1, 0]] * 0.001  # slice z, row y, column x
        affine[:3, 3] = [-0.05, 0.02, 0.1]
    return core.volume.Volume(hu, affine, "test")


def write_series(vol, folder, **kw):
    return core.progress.run(core.phantom.write_dicom_series(vol, str(folder), **kw))


# -- small exact cases (hand-computed truth) ---------------------------------------------------

def test_unsigned_values_convert_only_when_they_look_unsigned():
    io = core.volume_io

    def converted(values):
        vol = core.volume.Volume(np.asarray(values, np.int16).reshape(4, 5, 5), np.eye(4), "u")
        before = vol.hu.copy()
        io._unsigned_to_hu(vol)
        if any("HU = value - 1024" in n for n in vol.notes):
            np.testing.assert_array_equal(vol.hu, before.astype(np.int32) - 1024)
            return True
        np.testing.assert_array_equal(vol.hu, before)
        return False

    air = np.zeros(100)
    air[10:] = np.linspace(300, 1001, 90)  # 10% at 0: the 5th percentile 0
    assert converted(air)
    assert not converted(np.minimum(air, 1000))  # the brightest 1000: not past it
    assert converted(np.maximum(air, 1)) and converted(np.where(air == 0, 199, air))
    assert not converted(np.where(air == 0, 200, air))  # air at 200: not near 0
    signed = air.copy()
    signed[50] = -1
    assert not converted(signed)  # a negative value: signed already


def test_nrrd_spaces_and_spacings(tmp_path):
    import nrrd

    data = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4) - 1000  # x, y, z
    origin = np.array([10.0, -20.0, 30.0])
    dirs = np.diag([0.5, 0.25, 2.0])
    ijk = np.array([1, 2, 3])
    for space, flip in (("left-anterior-superior", [1, -1, 1]), ("las", [1, -1, 1]),
                        ("ras", [-1, -1, 1]), ("lps", [1, 1, 1]), ("scanner-xyz", [1, 1, 1]),
                        ("3d-right-handed", [1, 1, 1])):
        path = tmp_path / f"{space}.nrrd"
        nrrd.write(str(path), data, {"space": space, "space directions": dirs,
                                     "space origin": origin})
        vol = load(path)
        want = (origin + ijk @ dirs) * flip / 1000
        np.testing.assert_allclose(vol.to_world(ijk[::-1][None].astype(float))[0], want,
                                   atol=1e-12, err_msg=space)
        assert not any("not anatomical" in n for n in vol.notes), space
    # no space: LPS assumed, said; spacings without directions; no voxel size at all: 1 mm
    path = tmp_path / "plain.nrrd"
    nrrd.write(str(path), data, {"spacings": [0.5, 0.25, 2.0]})
    vol = load(path)
    np.testing.assert_allclose(vol.spacing_mm, [2.0, 0.25, 0.5])
    assert any("space (none) is not anatomical" in n for n in vol.notes)
    assert not any("assuming 1 mm" in n for n in vol.notes)
    nrrd.write(str(path), data, {})
    vol = load(path)
    np.testing.assert_allclose(vol.spacing_mm, [1.0, 1.0, 1.0])
    assert any("assuming 1 mm" in n for n in vol.notes)
    nrrd.write(str(path), np.zeros((3, 4), np.int16), {})
    with pytest.raises(core.errors.FaceTissueError, match=r"expected a 3D NRRD volume.*\[3, 4\]"):
        load(path)


def test_tiff_voxel_sizes_in_microns_and_centimetres(tmp_path):
    import tifffile

    data = np.full((3, 4, 5), -500, np.int16)
    p = tmp_path / "um.tif"
    # a pixel per 100 microns: 0.1 mm; slices 0.25 (the unit's) apart
    tifffile.imwrite(str(p), data, imagej=True, resolution=(0.01, 0.01),
                     metadata={"spacing": 0.25, "unit": "um", "axes": "ZYX"})
    vol = load(p)
    np.testing.assert_allclose(vol.spacing_mm, [0.25, 0.1, 0.1], rtol=1e-6)
    assert not any("assuming 1 mm" in n for n in vol.notes)
    p = tmp_path / "cm.tif"
    tifffile.imwrite(str(p), data, resolution=(40.0, 40.0), resolutionunit="CENTIMETER")
    vol = load(p)  # 40 pixels per cm: 0.25 mm; no slice spacing: 1 mm, said
    np.testing.assert_allclose(vol.spacing_mm, [1.0, 0.25, 0.25], rtol=1e-6)
    assert any("assuming 1 mm" in n for n in vol.notes)
    p = tmp_path / "inch.tif"
    tifffile.imwrite(str(p), data, resolution=(40.0, 40.0), resolutionunit="INCH")
    np.testing.assert_allclose(load(p).spacing_mm, [1.0, 1.0, 1.0])  # inches are not read


def test_nifti_without_a_scale_or_a_frame(tmp_path):
    import nibabel as nib

    raw = np.zeros((4, 3, 2), np.uint16)
    raw[0] = 2000  # raw unsigned CT numbers, air at 0
    img = nib.Nifti1Image(raw, None)  # no frame: voxel sizes only
    img.header.set_zooms((2.0, 1.0, 0.5))
    img.header["scl_slope"], img.header["scl_inter"] = 0.0, np.nan  # no scale: 1 and 0
    nib.save(img, str(tmp_path / "a.nii"))
    vol = load(tmp_path / "a.nii")
    np.testing.assert_array_equal(vol.hu, raw.transpose(2, 1, 0).astype(np.int32) - 1024)
    assert any("no sform or qform" in n for n in vol.notes)
    np.testing.assert_allclose(vol.spacing_mm, [0.5, 1.0, 2.0])
    # a single-volume 4D file is a 3D one; two volumes are not
    nib.save(nib.Nifti1Image(raw[..., None].astype(np.int16) - 1000, np.eye(4)),
             str(tmp_path / "b.nii"))
    vol = load(tmp_path / "b.nii")
    assert vol.shape == (2, 3, 4) and vol.hu.max() == 1000
    nib.save(nib.Nifti1Image(np.zeros((4, 3, 2, 2), np.int16), np.eye(4)), str(tmp_path / "c.nii"))
    with pytest.raises(core.errors.FaceTissueError, match=r"expected a 3D volume.*\(4, 3, 2, 2\)"):
        load(tmp_path / "c.nii")


def test_volume_kinds_and_bad_paths(tmp_path):
    io, err = core.volume_io, core.errors.FaceTissueError
    for name, kind in (("a.NRRD", "nrrd"), ("a.nhdr", "nrrd"), ("a.nii", "nifti"),
                       ("a.nii.gz", "nifti"), ("a.TIF", "tiff"), ("a.tiff", "tiff"),
                       ("IM0001", "dicom"), ("a.dcm", "dicom")):
        assert io.volume_kind(str(tmp_path / name)) == kind, name
    assert io.volume_kind(str(tmp_path)) == "dicom"
    with pytest.raises(err, match="no CT path given"):
        load("")
    with pytest.raises(err, match="no such file or folder"):
        load(tmp_path / "missing.nrrd")
    import nrrd

    nrrd.write(str(tmp_path / "thin.nrrd"), np.zeros((5, 4, 1), np.int16), {})
    with pytest.raises(err, match=r"at least 2 samples on each axis, found \(1, 4, 5\)"):
        load(tmp_path / "thin.nrrd")
    nrrd.write(str(tmp_path / "two.nrrd"), np.zeros((2, 2, 2), np.int16), {})
    assert load(tmp_path / "two.nrrd").shape == (2, 2, 2)
    nrrd.write(str(tmp_path / "flat.nrrd"), np.zeros((2, 2, 2), np.int16),
               {"space directions": np.diag([1.0, 1.0, 0.0])})
    with pytest.raises(err, match="degenerate"):
        load(tmp_path / "flat.nrrd")


def test_nifti_slope_and_rgba_tiff_and_whole_numbers_on_a_coarse_grid(tmp_path):
    import nibabel as nib
    import tifffile

    raw = np.arange(4 * 4 * 4, dtype=np.int16).reshape(4, 4, 4) * 10
    img = nib.Nifti1Image(raw, np.eye(4))
    img.header.set_slope_inter(2.0, -1000.0)
    nib.save(img, str(tmp_path / "s.nii"))
    vol = load(tmp_path / "s.nii")
    np.testing.assert_array_equal(vol.hu, 2 * raw.T.astype(np.int32) - 1000)
    # read coarser, an integer scale keeps whole numbers (int16); a fraction does not
    coarse = load(tmp_path / "s.nii", voxel_size_mm=2.0)
    assert coarse.hu.dtype == np.int16 and coarse.shape == (2, 2, 2)
    np.testing.assert_allclose(coarse.hu, np.rint(_block_means(2 * raw.T - 1000.0, 2)),
                               atol=0.51)
    img.header.set_slope_inter(0.5, 0.25)
    nib.save(img, str(tmp_path / "f.nii"))
    coarse = load(tmp_path / "f.nii", voxel_size_mm=2.0)
    assert coarse.hu.dtype == np.float32
    np.testing.assert_allclose(coarse.hu, _block_means(0.5 * raw.T + 0.25, 2), rtol=1e-6)
    # an int16 TIFF read coarser stays int16
    data = np.arange(4 * 4 * 4, dtype=np.int16).reshape(4, 4, 4) - 100
    tifffile.imwrite(str(tmp_path / "g.tif"), data, imagej=True, resolution=(1.0, 1.0),
                     metadata={"spacing": 1.0, "unit": "mm", "axes": "ZYX"})
    assert load(tmp_path / "g.tif", voxel_size_mm=2.0).hu.dtype == np.int16
    # RGBA pages: the luminance of the colour, the alpha left out
    rgba = np.random.default_rng(8).integers(0, 256, (3, 4, 5, 4)).astype(np.uint8)
    tifffile.imwrite(str(tmp_path / "a.tif"), rgba, photometric="rgb", extrasamples=[2])
    vol = load(tmp_path / "a.tif")
    lum = np.rint(rgba[..., :3].astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
    np.testing.assert_array_equal(vol.hu, lum.astype(np.int16))


def test_nifti_scaled_to_unsigned_looking_values_stays_and_tiny_voxels(tmp_path):
    import nibabel as nib
    import nrrd

    err = core.errors.FaceTissueError
    raw = np.zeros((4, 3, 2), np.int16)
    raw[0] = 600  # scaled by 2: 0 and 1200, as raw unsigned CT numbers would look
    img = nib.Nifti1Image(raw, np.eye(4))
    img.header.set_slope_inter(2.0, 0.0)
    nib.save(img, str(tmp_path / "s.nii"))
    vol = load(tmp_path / "s.nii")
    # a scale in the header says the values are what they mean: no unsigned guess
    np.testing.assert_array_equal(vol.hu, 2 * raw.T.astype(np.int32))
    assert not any("1024" in n for n in vol.notes)
    assert not any("no sform or qform" in n for n in vol.notes)  # it has a frame
    # voxels of 0.0114 mm (1.5e-15 m^3) are small but real; of 0.0099 mm, degenerate
    nrrd.write(str(tmp_path / "tiny.nrrd"), np.zeros((2, 2, 2), np.int16),
               {"space directions": np.eye(3) * 0.0114})
    assert load(tmp_path / "tiny.nrrd").shape == (2, 2, 2)
    nrrd.write(str(tmp_path / "tiny.nrrd"), np.zeros((2, 2, 2), np.int16),
               {"space directions": np.eye(3) * 0.0099})
    with pytest.raises(err, match="degenerate"):
        load(tmp_path / "tiny.nrrd")
    bad = np.eye(3)
    bad[1, 1] = np.nan
    nrrd.write(str(tmp_path / "nan.nrrd"), np.zeros((2, 2, 2), np.int16),
               {"space directions": bad})
    with pytest.raises(err, match="are not a 3x3 matrix"):
        load(tmp_path / "nan.nrrd")
    # only raw NRRD data can be read coarser (gzip is nrrd's default)
    nrrd.write(str(tmp_path / "z.nrrd"), np.zeros((4, 4, 4), np.int16), {})
    with pytest.raises(err, match="only raw-encoded NRRD data can be read coarser"):
        load(tmp_path / "z.nrrd", voxel_size_mm=2.0)


# -- DICOM ------------------------------------------------------------------------------------


def test_too_big_for_memory_refused_before_reading(tmp_path):
    write_series(small_volume(), tmp_path / "d")
    # a DICOM series is read coarser when that fits (test_dicom_series.py); not even that here
    with pytest.raises(core.errors.FaceTissueError, match="too big for memory"):
        load(tmp_path / "d", memory_limit=100)
    header = tmp_path / "huge.nhdr"
    header.write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 4000 4000 4000\n"
                      "encoding: raw\nendian: little\ndata file: huge.raw\n")
    with pytest.raises(core.errors.FaceTissueError, match="too big for memory"):
        load(header, memory_limit=100)


@pytest.mark.data(SIEMENS_DICOM)
def test_real_siemens_series():
    vol = load(SIEMENS_DICOM)
    assert vol.shape == (209, 512, 512)
    np.testing.assert_allclose(vol.spacing_mm, [2.0, 0.9765625, 0.9765625], rtol=1e-6)
    assert vol.hu.dtype == np.int16 and vol.hu.min() == -1024 and vol.hu.max() == 2970


# -- NRRD, NIfTI, TIFF ------------------------------------------------------------------------

def test_nrrd_lps_and_ras(tmp_path):
    import nrrd

    data = np.random.default_rng(3).integers(-1000, 1500, (12, 10, 8)).astype(np.int16)  # x,y,z
    dirs = np.array([[0.8, 0.1, 0.0], [-0.1, 0.8, 0.0], [0.0, 0.0, 2.0]])
    origin = np.array([10.0, -20.0, 30.0])
    for space, flip in (("left-posterior-superior", [1, 1, 1]),
                        ("right-anterior-superior", [-1, -1, 1])):
        path = tmp_path / f"{space}.nrrd"
        nrrd.write(str(path), data, {"space": space, "space directions": dirs,
                                     "space origin": origin, "kinds": ["domain"] * 3})
        vol = load(path)
        assert vol.shape == (8, 10, 12)
        np.testing.assert_array_equal(vol.hu, data.transpose(2, 1, 0))
        # voxel (i, j, k) = (3, 4, 5) of the file sits at origin + dirs^T ijk, flipped to LPS
        want = (origin + np.array([3, 4, 5]) @ dirs) * flip / 1000
        np.testing.assert_allclose(vol.to_world(np.array([[5.0, 4.0, 3.0]]))[0], want, atol=1e-12)


def test_nrrd_detached_header(tmp_path):
    data = np.arange(2 * 3 * 4, dtype="<i2").reshape(4, 3, 2)  # z, y, x in memory
    (tmp_path / "v.raw").write_bytes(data.tobytes())
    (tmp_path / "v.nhdr").write_text(
        "NRRD0004\ntype: short\ndimension: 3\nspace: left-posterior-superior\nsizes: 2 3 4\n"
        "space directions: (1,0,0) (0,1,0) (0,0,1)\nspace origin: (0,0,0)\n"
        "encoding: raw\nendian: little\ndata file: v.raw\n")
    vol = load(tmp_path / "v.nhdr")
    np.testing.assert_array_equal(vol.hu, data)


def test_headsq_real_ct_nrrd():
    vol = load(os.path.join(HERE, "data", "headsq_quarter_raw.nrrd"))
    assert vol.shape == (93, 64, 64)
    np.testing.assert_allclose(vol.spacing_mm, [1.5, 3.2, 3.2])
    assert vol.index_to_world[2, 0] == pytest.approx(-0.0015)  # slices run inferior
    assert any("HU = value - 1024" in n for n in vol.notes)
    assert vol.hu.min() == -1024


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_scaled_and_oriented(tmp_path, suffix):
    import nibabel as nib

    raw = np.random.default_rng(4).integers(0, 3000, (9, 7, 5)).astype(np.uint16)  # i, j, k
    ras = np.array([[-0.9, 0.0, 0.1, 40.0], [0.0, 0.9, 0.0, -30.0], [0.0, 0.0, 2.5, 12.0],
                    [0, 0, 0, 1]])
    img = nib.Nifti1Image(raw, ras)
    img.header.set_slope_inter(1.0, -1024.0)
    path = tmp_path / f"ct{suffix}"
    nib.save(img, str(path))
    vol = load(path)
    assert vol.shape == (5, 7, 9)
    np.testing.assert_array_equal(vol.hu, (raw.astype(np.int32) - 1024).transpose(2, 1, 0))
    ijk = np.array([2.0, 3.0, 4.0, 1.0])
    want = (np.diag([-1, -1, 1, 1]) @ ras @ ijk)[:3] / 1000
    np.testing.assert_allclose(vol.to_world(np.array([[4.0, 3.0, 2.0]]))[0], want, atol=1e-12)


def test_tiff_stack_with_voxel_size(tmp_path):
    import tifffile

    data = np.random.default_rng(5).integers(-1000, 2000, (6, 8, 10)).astype(np.int16)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(str(path), data, imagej=True, resolution=(1 / 0.5, 1 / 0.5),
                     metadata={"spacing": 1.25, "unit": "mm", "axes": "ZYX"})
    vol = load(path)
    np.testing.assert_array_equal(vol.hu, data)
    np.testing.assert_allclose(vol.spacing_mm, [1.25, 0.5, 0.5], rtol=1e-6)
    assert any("no patient orientation" in n for n in vol.notes)


def _block_means(data, f):
    n = [s // f * f for s in data.shape]
    d = data[:n[0], :n[1], :n[2]].astype(np.float64)
    return d.reshape(n[0] // f, f, n[1] // f, f, n[2] // f, f).mean(axis=(1, 3, 5))


def test_nrrd_nifti_tiff_read_coarser_slice_by_slice(tmp_path):
    """voxel_size (and a scan too big for memory) reads block means, one slice at a time."""
    import nibabel as nib
    import nrrd
    import tifffile

    data = np.random.default_rng(6).integers(-1000, 2000, (20, 24, 28)).astype(np.int16)
    nrrd.write(str(tmp_path / "v.nrrd"), data.transpose(2, 1, 0).copy(),
               {"space": "left-posterior-superior", "space directions": np.eye(3),
                "space origin": np.zeros(3), "encoding": "raw"})
    img = nib.Nifti1Image(data.transpose(2, 1, 0).copy(), np.diag([-1.0, -1.0, 1.0, 1.0]))
    nib.save(img, str(tmp_path / "v.nii"))
    tifffile.imwrite(str(tmp_path / "v.tif"), data, imagej=True, resolution=(1.0, 1.0),
                     metadata={"spacing": 1.0, "unit": "mm", "axes": "ZYX"})
    want = np.rint(_block_means(data, 2))
    for name in ("v.nrrd", "v.nii", "v.tif"):
        vol = load(tmp_path / name, voxel_size_mm=2.0)
        assert vol.shape == (10, 12, 14), name
        np.testing.assert_allclose(vol.hu, want, atol=0.51, err_msg=name)
        np.testing.assert_allclose(vol.spacing_mm, [2.0, 2.0, 2.0])
        assert any("grid as asked" in n for n in vol.notes)
        # a quarter of the memory the scan needs: coarser, not refused
        small = load(tmp_path / name, memory_limit=data.nbytes * 1.5 / 4)
        assert small.shape[0] < 20 and any("too big for memory" in n for n in small.notes)


def test_colour_tiff_read_as_luminance(tmp_path):
    import tifffile

    rgb = np.random.default_rng(7).integers(0, 256, (6, 16, 20, 3)).astype(np.uint8)
    tifffile.imwrite(str(tmp_path / "c.tif"), rgb, photometric="rgb")
    vol = load(tmp_path / "c.tif")
    lum = np.rint(rgb.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
    np.testing.assert_array_equal(vol.hu, lum.astype(np.int16))
    assert vol.calibrated is False and any("luminance" in n for n in vol.notes)


def test_corrupt_files_are_named(tmp_path):
    for name in ("bad.nrrd", "bad.nii", "bad.tif"):
        p = tmp_path / name
        p.write_bytes(b"garbage" * 10)
        with pytest.raises(core.errors.FaceTissueError) as e:
            load(p)
        assert name in str(e.value)


@pytest.mark.parametrize("dtype, slope, intercept", [
    (np.uint16, 1, -1024), (np.uint16, 2, -1024), (np.int16, 1, 0), (np.uint8, 8, -1024),
    (np.uint16, 1, -32768),  # stored up to 65535: int16 cannot hold the stored values
    (np.int16, 3, 1000),  # 3 * stored leaves int16 before the intercept brings it back
])
def test_store_hu_is_exact_in_int16_where_it_can_be(dtype, slope, intercept):
    info = np.iinfo(dtype)
    rng = np.random.default_rng(0)
    if slope == 3:
        stored = np.array([-11000, 10000, 0, 7], dtype)  # 3 * -11000 + 1000 = -32000
    else:
        lo = max(info.min, int(np.ceil((-32768 - intercept) / slope)))
        hi = min(info.max, (32767 - intercept) // slope)
        stored = rng.integers(lo, hi + 1, 50).astype(dtype)
        stored[:2] = lo, hi  # both ends of the range that fits
    values = stored.copy()
    hu = core.volume.store_hu(values, slope, intercept)
    assert hu.dtype == np.int16
    np.testing.assert_array_equal(hu, stored.astype(np.int64) * slope + intercept)
    np.testing.assert_array_equal(values, stored)  # the input is not changed in place


def test_store_hu_goes_float_where_int16_cannot_be_exact():
    stored = np.array([0, 4095], np.uint16)
    np.testing.assert_array_equal(core.volume.store_hu(stored, 0.5, -1024.25),
                                  np.float32([-1024.25, 1023.25]))
    wide = core.volume.store_hu(stored, 10, -1024)  # 40950 - 1024 is past int16
    assert wide.dtype == np.float32
    np.testing.assert_array_equal(wide, [-1024, 39926])


def test_annotations_resolve():
    from conftest import assert_annotations_resolve

    assert_annotations_resolve(core.volume_io)


def test_readers_keep_the_scans_grid_by_default(tmp_path):
    """Called on their own (no voxel size, no memory limit), 0.5 mm voxels stay."""
    import nibabel as nib
    import nrrd
    import tifffile

    io = core.volume_io
    data = np.arange(4 * 6 * 8, dtype=np.int16).reshape(4, 6, 8) - 1000  # slice, row, column
    nrrd.write(str(tmp_path / "a.nrrd"), data.T, {"spacings": [0.5, 0.5, 0.5]})
    nib.save(nib.Nifti1Image(data.T.copy(), np.diag([0.5, 0.5, 0.5, 1.0])),
             str(tmp_path / "a.nii"))
    tifffile.imwrite(str(tmp_path / "a.tif"), data, imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 0.5, "unit": "mm"})
    for reader, name in ((io.read_nrrd, "a.nrrd"), (io.read_nifti, "a.nii"),
                         (io.read_tiff, "a.tif")):
        vol = core.progress.run(reader(str(tmp_path / name)))
        assert vol.shape == (4, 6, 8), name
        np.testing.assert_allclose(vol.spacing_mm, [0.5, 0.5, 0.5], rtol=1e-6)
        assert not any("resampled" in n or "coarser" in n for n in vol.notes), vol.notes


def test_single_volume_4d_nifti_on_a_coarser_grid(tmp_path):
    import nibabel as nib

    raw = np.arange(8 * 6 * 4, dtype=np.int16).reshape(8, 6, 4) - 1000  # i, j, k
    nib.save(nib.Nifti1Image(raw[..., None], np.eye(4)), str(tmp_path / "d.nii"))
    vol = load(tmp_path / "d.nii", voxel_size_mm=2.0)
    assert vol.shape == (2, 3, 4)  # k, j, i in blocks of 2
    block = raw[:2, :2, :2].astype(np.float64).mean()  # the first block, by hand
    assert vol.hu[0, 0, 0] == np.rint(block)
