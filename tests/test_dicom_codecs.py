"""Compressed DICOM: every transfer syntax decodes to the HU of the uncompressed copy.

A small phantom series is written uncompressed and transcoded into each syntax (see
dicom_helpers.py); lossless copies must give the identical volume and identical meshes,
lossy ones stay within their codec's error. The pydicom project's own sample pairs are
checked frame by frame. Damaged frames and missing plugins are refused by name.
"""

import os

import numpy as np
import pytest
from conftest import core
from dicom_helpers import NEAR, SYNTAXES, have_imagecodecs, to_8_bits, transcode_series

NEEDS_IMAGECODECS = pytest.mark.skipif(
    not have_imagecodecs(), reason="imagecodecs (a development package, `make venv`) encodes "
    "the JPEG and JPEG-LS copies; it is not in this Python")
# Measured on the phantom below (max, mean |HU error|): JPEG 2000 at 8:1 86/8.6, JPEG
# Extended at quality 95 10/1.5, JPEG Baseline (8 bits, HU = 8 v - 1024) 64/7.6.
# measured: max / mean HU 86 / 8.6, 10 / 1.5, 64 / 7.6; near-lossless 2 / 1.2 (at NEAR)
LOSSY_BOUNDS = {"jpeg2000": (100, 9.5), "jpeg-extended": (12, 1.7),
                "jpeg-baseline": (72, 8.4), "jpeg-ls-near-lossless": (NEAR, NEAR)}


def run(step):
    return core.progress.run(step)


@pytest.fixture(scope="module")
def small_phantom():
    return run(core.phantom.HeadPhantom(spacing=(4.0, 2.5, 2.5)).volume())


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
    ref = run(core.volume.load_volume(str(raw_series[0] / ("raw8" if name == "jpeg-baseline"
                                                             else "raw"))))
    got = run(core.volume.load_volume(str(folder)))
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
        run(core.volume.load_volume(str(folder)))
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
            run(core.volume.load_volume(str(folder)))
        assert path.name in str(e.value) and problem in str(e.value), str(e.value)


def test_missing_plugin_names_the_syntax(raw_series, monkeypatch):
    """As if the bundled pylibjpeg had not installed: JPEG 2000 has Pillow too, so both go."""
    from pydicom.pixels import get_decoder

    folder = _copy(raw_series, "jpeg2000-lossless")
    decoder = get_decoder(SYNTAXES["jpeg2000-lossless"][0])
    monkeypatch.setattr(decoder, "_available", {})  # the plugins pydicom found at import
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume.load_volume(str(folder)))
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
        run(core.volume.load_volume(str(folder)))
