"""DICOM: series found, sorted and placed (gantry tilt, missing slices, mixed sizes),
rescaled without losing precision; enhanced multi-frame CT and DICOMDIR; every transfer
syntax decodes to the HU of the uncompressed copy (lossless ones give the identical
volume and meshes, lossy ones stay within their codec's error); damaged frames and
missing plugins refused by name; coarser grids read within the memory check.
"""

import os
import shutil
import tracemalloc

import numpy as np
import pytest
from conftest import SIEMENS_DICOM, core
from dicom_helpers import (
    NEAR,
    SYNTAXES,
    enhanced_copy,
    have_imagecodecs,
    make_dicomdir,
    to_8_bits,
    transcode_series,
)

# pydicom and its codecs come from the bundled wheels in a real Blender
pytestmark = pytest.mark.wheels


def run(step, report=None):
    return core.progress.run(step, report)


@pytest.fixture(scope="module")
def small_phantom():
    return run(core.phantom.HeadPhantom(spacing=(4.0, 2.5, 2.5)).volume())


@pytest.fixture(scope="module")
def classic(small_phantom, tmp_path_factory):
    folder = tmp_path_factory.mktemp("classic")
    paths = run(core.phantom.write_dicom_series(small_phantom, str(folder)))
    return folder, paths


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


def edit(path, **attrs):
    import pydicom

    ds = pydicom.dcmread(path)
    for k, v in attrs.items():
        setattr(ds, k, v)
    ds.save_as(path)


NEEDS_IMAGECODECS = pytest.mark.skipif(
    not have_imagecodecs(), reason="imagecodecs (a development package, `make venv`) encodes "
    "the JPEG and JPEG-LS copies; it is not in this Python")
# Measured on the phantom below (max, mean |HU error|): JPEG 2000 at 8:1 86/8.6, JPEG
# Extended at quality 95 10/1.5, JPEG Baseline (8 bits, HU = 8 v - 1024) 64/7.6.
# measured: max / mean HU 86 / 8.6, 10 / 1.5, 64 / 7.6; near-lossless 2 / 1.2 (at NEAR)
LOSSY_BOUNDS = {"jpeg2000": (100, 9.5), "jpeg-extended": (12, 1.7),
                "jpeg-baseline": (72, 8.4), "jpeg-ls-near-lossless": (NEAR, NEAR)}


@pytest.fixture(scope="module")
def raw_series(small_phantom, tmp_path_factory):
    folder = tmp_path_factory.mktemp("codecs")
    paths = run(core.phantom.write_dicom_series(small_phantom, str(folder / "raw")))
    return folder, paths


@pytest.fixture(scope="module")
def raw_import(raw_series):
    return run(core.ct_import.import_ct(str(raw_series[0] / "raw"), target_faces=0))


def _copy(raw_series, name):
    folder, paths = raw_series
    out = folder / name
    if not out.exists():
        src = paths
        if name == "jpeg-baseline":  # 8 bits: compared with the uncompressed 8-bit copy
            os.makedirs(folder / "raw8", exist_ok=True)
            src = [to_8_bits(p, str(folder / "raw8" / os.path.basename(p))) for p in paths]
        transcode_series(src, str(out), name)
    return out


def _mark(name):
    return [NEEDS_IMAGECODECS] if SYNTAXES[name][2] == "imagecodecs" else []


# -- enhanced multi-frame ------------------------------------------------------------------------

def test_enhanced_copy_imports_to_the_identical_volume_and_meshes(classic, tmp_path):
    folder, paths = classic
    enhanced_copy(paths, str(tmp_path / "enhanced.dcm"))
    ref = run(core.ct_import.import_ct(str(folder), target_faces=0))
    got = run(core.ct_import.import_ct(str(tmp_path), target_faces=0))
    np.testing.assert_array_equal(got.volume.hu, ref.volume.hu)
    assert got.volume.hu.dtype == np.int16
    np.testing.assert_allclose(got.volume.index_to_world, ref.volume.index_to_world, atol=1e-12)
    for a, b in ((got.bone, ref.bone), (got.skin, ref.skin)):
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.vertices, b.vertices)
    assert got.volume.calibrated is True  # RescaleType HU in each frame's transformation
    assert any("enhanced copy" in n and "52 images" in n for n in got.notes)


def test_enhanced_shared_rescale_and_two_stacks(classic, tmp_path):
    folder, paths = classic
    enhanced_copy(paths, str(tmp_path / "two.dcm"), rescale_per_frame=False,
                  extra_stack=paths[:20])
    ref = run(core.volume_io.load_volume(str(folder)))
    got = run(core.volume_io.load_volume(str(tmp_path)))
    np.testing.assert_array_equal(got.hu, ref.hu)
    assert any("stack 1" in n and "left out 20 of" in n for n in got.notes), got.notes


def test_enhanced_without_positions_is_refused(classic, tmp_path):
    enhanced_copy(classic[1], str(tmp_path / "nopos.dcm"), positions=False)
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume_io.load_volume(str(tmp_path)))
    msg = str(e.value)
    assert "nopos.dcm" in msg and "without per-frame positions" in msg


def test_pydicom_enhanced_ct_sample():
    """pydicom-data's Enhanced CT (2 frames 10 mm apart, rescale -1024 in the shared
    functional groups, RescaleType US): placed, rescaled, and not taken as HU."""
    import pydicom
    from pydicom.data import get_testdata_file

    path = get_testdata_file("eCT_Supplemental.dcm", download=False)
    if path is None:
        pytest.skip("eCT_Supplemental.dcm is in pydicom-data (a development package, "
                    "`make venv`), not in this Python")
    vol = run(core.volume_io.load_volume(path))
    assert vol.shape == (2, 512, 512)
    np.testing.assert_allclose(vol.spacing_mm, [10.0, 0.388672, 0.388672], rtol=1e-6)
    raw = pydicom.dcmread(path).pixel_array.astype(np.int32)
    # the slice normal (row x column) is -Z here: the frame higher up comes first
    np.testing.assert_array_equal(vol.hu, raw[::-1] - 1024)
    assert vol.calibrated is False and "RescaleType US" in vol.calibration


# -- DICOMDIR and the series list ------------------------------------------------------------------

@pytest.fixture(scope="module")
def disc(classic, tmp_path_factory):
    """A DICOMDIR over two CT series: the phantom (52 slices) and a second of 12."""
    folder = tmp_path_factory.mktemp("disc")
    other = run(core.phantom.write_dicom_series(
        core.volume.Volume(np.full((12, 20, 24), -1000, np.int16), np.diag([0.003, 0.001,
                                                                           0.001, 1.0]),
                           "x"), str(folder / "src2"), series_description="scout-ish"))
    dicomdir = make_dicomdir(classic[1] + other, str(folder / "cd"))
    shutil.rmtree(folder / "src2")
    return dicomdir


def test_dicomdir_lists_and_imports_its_series(disc, classic):
    infos = run(core.dicom.list_series(disc))
    assert [(i.description, i.images) for i in infos] == [("Face Tissue phantom", 52),
                                                          ("scout-ish", 12)]
    big = infos[0]
    assert big.size == (96, 78) and big.slice_spacing == pytest.approx(4.0)
    assert big.spacing == pytest.approx((2.5, 2.5)) and big.thickness == pytest.approx(4.0)
    assert "78x96x52" in big.details() and "4 mm apart" in big.details()
    ref = run(core.volume_io.load_volume(str(classic[0])))
    for path in (disc, os.path.dirname(disc)):  # the DICOMDIR, or the folder it is in
        got = run(core.volume_io.load_volume(path))
        np.testing.assert_array_equal(got.hu, ref.hu)
        assert any("DICOMDIR holds 2 series" in n and "largest" in n for n in got.notes)
    small = run(core.volume_io.load_volume(disc, series_uid=infos[1].uid))
    assert small.shape == (12, 20, 24)
    assert any("series asked for" in n and infos[1].uid in n for n in small.notes)


def test_unknown_series_uid_lists_the_series(disc):
    with pytest.raises(core.errors.FaceTissueError, match=r"no series 1\.2\.3 here \(the "
                       r"series are: .*Face Tissue phantom"):
        run(core.volume_io.load_volume(disc, series_uid="1.2.3"))


def test_dicomdir_whose_files_are_missing(disc, tmp_path):
    cd = tmp_path / "cd"
    shutil.copytree(os.path.dirname(disc), cd)
    infos = run(core.dicom.list_series(str(cd)))
    import pydicom

    files = sorted(p for p in cd.rglob("*") if p.is_file() and p.name != "DICOMDIR")
    big = [p for p in files if pydicom.dcmread(p, stop_before_pixels=True).SeriesInstanceUID
           == infos[0].uid]
    for p in big[:3]:
        p.unlink()
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume_io.load_volume(str(cd)))
    msg = str(e.value)
    assert "DICOMDIR" in msg and "3 file(s) of the series" in msg and "not on the disc" in msg
    # the other series still imports, and the note says what is missing
    small = run(core.volume_io.load_volume(str(cd), series_uid=infos[1].uid))
    assert any("3 file(s) of other series" in n for n in small.notes)
    for p in files:
        if p.exists():
            p.unlink()
    with pytest.raises(core.errors.FaceTissueError, match="none of the 64 files"):
        run(core.volume_io.load_volume(str(cd)))


# -- coarser grids ---------------------------------------------------------------------------------

def test_voxel_size_gives_block_means(classic, small_phantom):
    vol = run(core.volume_io.load_volume(str(classic[0]), voxel_size_mm=8.0))
    assert vol.shape == (26, 32, 26)  # blocks of 2 slices, 3 x 3 pixels
    np.testing.assert_allclose(vol.spacing_mm, [8.0, 7.5, 7.5])
    block = small_phantom.hu[10:12, 30:33, 9:12].astype(np.float64).mean()
    assert vol.hu[5, 10, 3] == np.rint(block)
    # a block's centre: the mean of its voxels' places
    fine = small_phantom.index_to_world
    np.testing.assert_allclose(vol.to_world(np.array([[5.0, 10.0, 3.0]]))[0],
                               fine[:3, :3] @ [10.5, 31.0, 10.0] + fine[:3, 3], atol=1e-9)
    assert any("7.5 x 7.5 x 8 mm grid as asked" in n for n in vol.notes)


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_four_times_over_memory_reads_coarser_within_it(phantom_dicom, phantom_volume):
    """The full phantom (16.7 M voxels, 33 MB) with a quarter of the memory it needs."""
    need = phantom_volume.hu.nbytes * core.volume.WORKING_SET_FACTOR
    limit = int(need / 4)
    seen = []
    tracemalloc.start()
    try:
        vol = run(core.volume_io.load_volume(str(phantom_dicom), memory_limit=limit), seen.append)
        _now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"limit {limit / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB, shape {vol.shape}")
    assert vol.shape == (205, 159, 128)  # 1 x 1.5 x 1.5 mm
    assert peak < 0.85 * limit  # measured 9.3 of 12 MiB
    assert any("too big for memory: read at a coarser 1.5 x 1.5 x 1 mm grid" in n
               for n in vol.notes)
    fractions = [p.fraction for p in seen if p.message.startswith("reading CT slices")]
    assert len(fractions) > 10 and fractions == sorted(fractions)


def test_dicom_phantom_round_trip(phantom_volume, phantom_dicom):
    vol = load(phantom_dicom)
    assert vol.hu.dtype == np.int16
    np.testing.assert_array_equal(vol.hu, phantom_volume.hu)
    np.testing.assert_allclose(vol.index_to_world, phantom_volume.index_to_world, atol=1e-9)
    assert any("Face Tissue phantom" in n for n in vol.notes)


def test_dicom_sorted_by_position_not_name_or_instance_number(tmp_path):
    vol = small_volume()
    paths = write_series(vol, tmp_path)
    # names and InstanceNumbers are shuffled/reversed by the writer; scramble InstanceNumber more
    for n, p in enumerate(paths):
        edit(p, InstanceNumber=(n * 7) % len(paths) + 1)
    got = load(tmp_path)
    np.testing.assert_array_equal(got.hu, vol.hu)


def test_dicom_one_file_picks_its_series(tmp_path):
    write_series(small_volume((8, 10, 12), seed=1), tmp_path / "a")
    small = write_series(small_volume((4, 10, 12), seed=2), tmp_path / "b")
    for p in small:  # both series in one folder
        shutil.move(p, tmp_path / "a" / ("small_" + os.path.basename(p)))
    whole = load(tmp_path / "a")
    assert whole.shape == (8, 10, 12)
    assert any("largest CT series" in n and "also present" in n for n in whole.notes)
    one = load(tmp_path / "a" / ("small_" + os.path.basename(small[0])))
    assert one.shape == (4, 10, 12)
    assert any("chosen by the file" in n for n in one.notes)


def test_dicom_missing_slice_is_found_and_resampled(tmp_path):
    vol = small_volume((7, 10, 12))
    paths = write_series(vol, tmp_path)
    os.remove(paths[3])
    got = load(tmp_path)
    assert got.shape == (7, 10, 12)
    assert any("1 missing slice" in n for n in got.notes)
    np.testing.assert_allclose(got.hu[3], (vol.hu[2].astype(float) + vol.hu[4]) / 2, atol=0.5)
    np.testing.assert_array_equal(got.hu[[0, 1, 2, 4, 5, 6]], vol.hu[[0, 1, 2, 4, 5, 6]])
    np.testing.assert_allclose(got.index_to_world, vol.index_to_world, atol=1e-9)


def test_dicom_gantry_tilt_kept_exact(tmp_path):
    a = small_volume().index_to_world.copy()
    a[1, 0] = np.tan(np.radians(12)) * a[2, 0]  # slices shift posteriorly as they go up
    vol = small_volume(affine=a)
    write_series(vol, tmp_path)
    got = load(tmp_path)
    assert any("gantry tilt of 12.00 degrees" in n for n in got.notes)
    np.testing.assert_allclose(got.index_to_world, a, atol=1e-9)


def test_dicom_mixed_sizes_keep_the_main_stack(tmp_path):
    import pydicom

    vol = small_volume((6, 10, 12))
    paths = write_series(vol, tmp_path / "main")
    other = write_series(small_volume((1, 5, 5)), tmp_path / "other")
    uid = pydicom.dcmread(paths[0]).SeriesInstanceUID
    edit(other[0], SeriesInstanceUID=uid)
    shutil.move(other[0], tmp_path / "main" / "scout.dcm")
    got = load(tmp_path / "main")
    assert got.shape == (6, 10, 12)
    assert any("mixed image sizes" in n for n in got.notes)


def test_dicom_fractional_rescale_keeps_precision(tmp_path):
    vol = small_volume()
    paths = write_series(vol, tmp_path)
    for p in paths:
        edit(p, RescaleSlope="0.5", RescaleIntercept="-1024.25")
    got = load(tmp_path)
    assert got.hu.dtype == np.float32
    raw = (vol.hu.astype(np.int32) + 1024).clip(0, 4095)
    np.testing.assert_allclose(got.hu, raw * 0.5 - 1024.25, atol=1e-3)


def test_dicom_errors_name_the_file_and_problem(tmp_path):
    err = core.errors.FaceTissueError
    with pytest.raises(err, match="no such file"):
        load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(err, match="empty"):
        load(tmp_path / "empty")
    (tmp_path / "text").mkdir()
    (tmp_path / "text" / "readme.txt").write_text("not a scan")
    with pytest.raises(err, match="no DICOM images"):
        load(tmp_path / "text")
    mr = write_series(small_volume(), tmp_path / "mr")
    for p in mr:
        edit(p, Modality="MR")
    with pytest.raises(err, match=r"no CT series in the folder \(found MR series"):
        load(tmp_path / "mr")
    with pytest.raises(err, match="is MR, not CT"):
        load(mr[0])


def _native_file(path, pixels, bits_allocated, bits_stored, signed, implicit):
    """One slice whose Pixel Data is the given words, unused high bits and all."""
    import pydicom
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import (
        CTImageStorage,
        ExplicitVRLittleEndian,
        ImplicitVRLittleEndian,
        generate_uid,
    )

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID, ds.Modality = generate_uid(), "CT"
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = bits_allocated, bits_stored, bits_stored - 1
    ds.PixelRepresentation = int(signed)
    ds.PixelData = pixels.astype(pixels.dtype.newbyteorder("<")).tobytes()
    ds.add_new(0x7FE10010, "OB", b"\x01\x02")  # a private element after the pixels
    ds.save_as(path, enforce_file_format=True)
    return str(path)


@pytest.mark.parametrize("implicit", [False, True])
@pytest.mark.parametrize("kind", ["u16 12 bits", "i16 12 bits", "i16 16 bits", "u8 odd"])
def test_native_pixels_read_straight_from_the_file_as_pydicom_decodes_them(tmp_path, kind,
                                                                           implicit):
    import pydicom

    rng = np.random.default_rng(3)
    if kind == "u16 12 bits":  # garbage in the 4 unused bits: they must be cleared
        words = rng.integers(0, 2**16, (7, 9)).astype(np.uint16)
        want = words & 0x0FFF
        args = (16, 12, False)
    elif kind == "i16 12 bits":  # 12-bit two's complement: bit 11 is the sign
        want = rng.integers(-2048, 2048, (7, 9)).astype(np.int16)
        words = (want.astype(np.int32) & 0x0FFF | 0x5000).astype(np.uint16).view(np.int16)
        args = (16, 12, True)
    elif kind == "i16 16 bits":
        words = want = rng.integers(-32768, 32768, (7, 9)).astype(np.int16)
        args = (16, 16, True)
    else:  # 5 x 5 bytes: the value is padded to an even length
        words = want = rng.integers(0, 256, (5, 5)).astype(np.uint8)
        args = (8, 8, False)
    path = _native_file(tmp_path / "s.dcm", words, *args, implicit)
    header = core.dicom._header(path)
    (img,) = core.dicom._images(path, header)
    assert img.native is not None and img.native[0] == header.pixels_at + (8 if implicit else 12)
    got = core.dicom.decode_frames(path)[0]
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, pydicom.dcmread(path).pixel_array)


def test_compressed_and_short_pixels_are_not_read_straight(raw_series, tmp_path):
    _, paths = raw_series
    jpeg = transcode_series(paths[:1], str(tmp_path / "rle"), "rle")[0]
    assert core.dicom._images(jpeg, core.dicom._header(jpeg))[0].native is None
    # Pixel Data shorter than Rows x Columns: pydicom's read names the damage
    short = _native_file(tmp_path / "short.dcm", np.zeros((4, 4), np.uint16), 16, 12, False,
                         False)
    import pydicom

    ds = pydicom.dcmread(short)
    ds.Rows = 5
    ds.save_as(short)
    assert core.dicom._images(short, core.dicom._header(short))[0].native is None


@pytest.mark.data(SIEMENS_DICOM)
def test_siemens_slices_read_straight_equal_pydicom():
    import pydicom

    files = sorted(SIEMENS_DICOM.iterdir())
    for f in files[::70]:
        (img,) = core.dicom._images(str(f), core.dicom._header(str(f)))
        at = pydicom.dcmread(f, defer_size=1024).get_item("PixelData", keep_deferred=True)
        assert img.native == (at.value_tell, "<u2")  # pydicom's own offset of the value
        np.testing.assert_array_equal(core.dicom.decode_frames(str(f))[0],
                                      pydicom.dcmread(f).pixel_array)


def test_dicom_truncated_slice(tmp_path):
    paths = write_series(small_volume(), tmp_path)
    with open(paths[2], "r+b") as f:
        f.truncate(os.path.getsize(paths[2]) - 50)
    with pytest.raises(core.errors.FaceTissueError) as e:
        load(tmp_path)
    assert os.path.basename(paths[2]) in str(e.value)
    assert "truncated" in str(e.value) or "corrupt" in str(e.value)


def test_dicom_garbage_in_a_compressed_frame(tmp_path):
    """JPEG-LS decodes now (test_dicom_codecs.py); a frame that only looks like it is named."""
    import pydicom
    from pydicom.encaps import encapsulate

    paths = write_series(small_volume(), tmp_path)
    ds = pydicom.dcmread(paths[1])
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.80"  # JPEG-LS lossless
    ds.PixelData = encapsulate([b"\xff\xd8not-really-jpeg-ls\xff\xd9"])
    ds["PixelData"].is_undefined_length = True
    ds.save_as(paths[1])
    with pytest.raises(core.errors.FaceTissueError) as e:
        load(tmp_path)
    msg = str(e.value)
    assert os.path.basename(paths[1]) in msg and "corrupt or truncated pixel data" in msg


# -- compressed syntaxes ---------------------------------------------------------------------

@pytest.mark.parametrize("name", [pytest.param(n, marks=_mark(n)) for n in SYNTAXES
                                  if SYNTAXES[n][1]])
def test_lossless_syntax_gives_identical_volume_and_meshes(raw_series, raw_import, name):
    folder = _copy(raw_series, name)
    import pydicom

    assert str(pydicom.dcmread(next(folder.iterdir())).file_meta.TransferSyntaxUID) \
        == SYNTAXES[name][0]
    got = run(core.ct_import.import_ct(str(folder), target_faces=0))
    ref = raw_import
    np.testing.assert_array_equal(got.volume.hu, ref.volume.hu)
    np.testing.assert_array_equal(got.volume.index_to_world, ref.volume.index_to_world)
    for a, b in ((got.bone, ref.bone), (got.skin, ref.skin)):
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.vertices, b.vertices)


@pytest.mark.parametrize("name", [pytest.param(n, marks=_mark(n)) for n in SYNTAXES
                                  if not SYNTAXES[n][1]])
def test_lossy_syntax_within_codec_error(raw_series, name):
    folder = _copy(raw_series, name)
    ref = run(core.volume_io.load_volume(str(raw_series[0] / ("raw8" if name == "jpeg-baseline"
                                                             else "raw"))))
    got = run(core.volume_io.load_volume(str(folder)))
    err = np.abs(got.hu.astype(np.int32) - ref.hu)
    worst, mean = LOSSY_BOUNDS[name]
    print(f"{name}: max {err.max()} HU, mean {err.mean():.2f} HU")
    assert err.max() <= worst and err.mean() <= mean
    assert err.max() > 0  # lossy indeed: the copy is not the raw series by mistake


@NEEDS_IMAGECODECS
def test_lossy_jpeg_surfaces_stay_put(raw_series, raw_import):
    """12-bit JPEG at quality 95 moves the surfaces by hundredths of a millimetre."""
    from scipy.spatial import cKDTree

    got = run(core.ct_import.import_ct(str(_copy(raw_series, "jpeg-extended")), target_faces=0))
    for a, b in ((got.bone, raw_import.bone), (got.skin, raw_import.skin)):
        d = cKDTree(b.vertices).query(a.vertices)[0] * 1000
        print(f"{a.name}: median {np.median(d):.3f} mm, 99% {np.percentile(d, 99):.3f} mm")
        # measured bone 0.008 / 0.075 mm, skin 0.006 / 0.054 mm
        assert np.median(d) < 0.01 and np.percentile(d, 99) < 0.09


# -- the pydicom project's own sample files ----------------------------------------------------

def _sample(name):
    from pydicom.data import get_testdata_file

    path = get_testdata_file(name, download=False)  # never the network
    if path is None:
        pytest.skip(f"{name} is in pydicom-data (a development package, `make venv`), "
                    "not in this Python")
    return path


SAMPLE_PAIRS = [
    # pydicom's test files: one 64x64 MR slice
    ("MR_small.dcm", "MR_small_RLE.dcm"),
    ("MR_small.dcm", "MR_small_jpeg_ls_lossless.dcm"),
    ("MR_small.dcm", "MR_small_jp2klossless.dcm"),
    ("MR_small.dcm", "MR_small_bigendian.dcm"),
    # pydicom-data: a 10-frame enhanced MR
    ("emri_small.dcm", "emri_small_RLE.dcm"),
    ("emri_small.dcm", "emri_small_jpeg_ls_lossless.dcm"),
    ("emri_small.dcm", "emri_small_jpeg_2k_lossless.dcm"),
    ("emri_small.dcm", "emri_small_big_endian.dcm"),
]


@pytest.mark.parametrize("raw, compressed", SAMPLE_PAIRS)
def test_pydicom_samples_decode_like_their_uncompressed_copy(raw, compressed):
    a = core.dicom.decode_frames(_sample(raw))
    b = core.dicom.decode_frames(_sample(compressed))
    assert a.shape == b.shape and a.shape[0] == (10 if raw.startswith("emri") else 1)
    np.testing.assert_array_equal(a, b)


def test_pydicom_jpeg_lossless_and_extended_samples():
    """JPEG Lossless (process 14, SV1) and JPEG Extended (12 bits) from pydicom-data: the
    end-of-image check accepts real encoders' output, and the values are the known ones."""
    import pydicom

    for name in ("JPEG-LL.dcm", "JPGExtended.dcm", "JPGLosslessP14SV1_1s_1f_8b.dcm"):
        path = _sample(name)
        ours = core.dicom.decode_frames(path)[0]
        np.testing.assert_array_equal(ours, pydicom.dcmread(path).pixel_array)
    ll = core.dicom.decode_frames(_sample("JPEG-LL.dcm"))[0]
    assert ll.shape == (1024, 256) and ll.max() == 278


def test_damaged_samples_are_refused_by_name():
    err = core.errors.FaceTissueError
    short = _sample("emri_small_jpeg_2k_lossless_too_short.dcm")
    with pytest.raises(err, match="emri_small_jpeg_2k_lossless_too_short.dcm") as e:
        core.dicom.decode_frames(short)
    assert "cut short" in str(e.value) or "corrupt" in str(e.value)
    # pydicom's own JPEG Extended sample that libjpeg and Pillow both fail on
    lossy = _sample("JPEG-lossy.dcm")
    with pytest.raises(err, match="JPEG-lossy.dcm: corrupt or truncated pixel data"):
        core.dicom.decode_frames(lossy)


# -- damaged frames and missing plugins ---------------------------------------------------------

def _cut_frames(folder, which, keep=0.5):
    """Cut the JPEG stream of one file's frame to ``keep`` of its length, re-encapsulated."""
    import pydicom
    from pydicom.encaps import encapsulate, generate_frames

    path = sorted(folder.iterdir())[which]
    ds = pydicom.dcmread(path)
    frame = next(generate_frames(ds.PixelData, number_of_frames=1))
    ds.PixelData = encapsulate([frame[:int(len(frame) * keep)]])
    ds.save_as(path)
    return path


@NEEDS_IMAGECODECS
def test_jpeg_ls_stream_cut_in_half_is_refused(raw_series, tmp_path):
    import shutil

    folder = tmp_path / "cut"
    shutil.copytree(_copy(raw_series, "jpeg-ls-lossless"), folder)
    path = _cut_frames(folder, 5)
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume_io.load_volume(str(folder)))
    msg = str(e.value)
    assert os.path.basename(path) in msg and "cut short (no end-of-image marker)" in msg


def test_jpeg2000_and_rle_damage_is_refused(raw_series, tmp_path):
    import shutil

    import pydicom
    from pydicom.encaps import encapsulate, generate_frames

    for name, problem in (("jpeg2000-lossless", "cut short"),
                          ("rle", "corrupt or truncated pixel data")):
        folder = tmp_path / name
        shutil.copytree(_copy(raw_series, name), folder)
        path = sorted(folder.iterdir())[3]
        ds = pydicom.dcmread(path)
        frame = next(generate_frames(ds.PixelData, number_of_frames=1))
        ds.PixelData = encapsulate([frame[: len(frame) // 2]])
        ds.save_as(path)
        with pytest.raises(core.errors.FaceTissueError) as e:
            run(core.volume_io.load_volume(str(folder)))
        assert path.name in str(e.value) and problem in str(e.value), str(e.value)


def test_missing_plugin_names_the_syntax(raw_series, monkeypatch):
    """As if the bundled pylibjpeg had not installed: JPEG 2000 has Pillow too, so both go."""
    from pydicom.pixels import get_decoder

    folder = _copy(raw_series, "jpeg2000-lossless")
    decoder = get_decoder(SYNTAXES["jpeg2000-lossless"][0])
    monkeypatch.setattr(decoder, "_available", {})  # the plugins pydicom found at import
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume_io.load_volume(str(folder)))
    msg = str(e.value)
    assert "JPEG 2000 Image Compression (Lossless Only)" in msg and "cannot decode" in msg
    assert "1.2.840.10008.1.2.4.90" in msg and ".dcm" in msg


def test_syntax_without_any_decoder_is_named(raw_series, tmp_path):
    import pydicom
    from pydicom.encaps import encapsulate

    folder = tmp_path / "mpeg"
    folder.mkdir()
    for p in raw_series[1][:3]:
        ds = pydicom.dcmread(p)
        ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.100"  # MPEG2 Main Profile
        ds.PixelData = encapsulate([b"\x00\x00\x01\xb3" + b"\x00" * 60])
        ds["PixelData"].is_undefined_length = True
        ds.save_as(folder / os.path.basename(p))
    with pytest.raises(core.errors.FaceTissueError, match=r"MPEG2 Main Profile.*\(1\.2\.840\."
                       r"10008\.1\.2\.4\.100\), which Face Tissue cannot decode"):
        run(core.volume_io.load_volume(str(folder)))
