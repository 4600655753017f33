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


# -- the parts, on tiny inputs worked by hand (first: they are quick) ----------------------

def test_annotations_resolve():
    from conftest import assert_annotations_resolve

    assert_annotations_resolve(core.dicom)


def image(z, x=0.0, y=0.0, **kw):
    """One placed slice: rows along +x (0.25 mm apart), columns along +y (0.5 mm)."""
    fields = dict(path=f"/scan/s{z:g}.dcm", frame=0, frames=1, series="1.2.3",
                  description="head", modality="CT", position=np.array([x, y, z], float),
                  orientation=np.array([1.0, 0, 0, 0, 1.0, 0]), spacing=(0.5, 0.25),
                  size=(4, 6), slope=1.0, intercept=-1024.0, bits_stored=12, signed=False)
    fields.update(kw)
    return core.dicom._Image(**fields)


def geometry(series):
    notes = []
    stack, proj, affine = core.dicom._geometry(series, notes)
    return stack, proj, affine, notes


def test_image_name_and_series_info():
    assert image(1).name == "s1.dcm"
    assert image(1, frame=1, frames=3).name == "s1.dcm frame 2"
    info = core.dicom.SeriesInfo("1.2", "head", "CT", 40, (4, 6), (0.5, 0.25), 1.25, 2.5,
                                 "FC01", 3)
    assert info.is_ct and not core.dicom.SeriesInfo("1", "", "MR", 1, (1, 1), None, None,
                                                    None, "", 1).is_ct
    assert info.dimensions() == "6x4x40"
    assert info.label() == "head: 40 images, 6x4x40"
    assert info.details() == ("6x4x40, 0.25 x 0.5 mm pixels, 1.25 mm apart, 2.5 mm thick, "
                              "kernel FC01")
    bare = core.dicom.SeriesInfo("1", "", "CT", 2, (4, 6), None, None, None, "", 1)
    assert bare.details() == "6x4x2" and bare.label() == "(no description): 2 images, 6x4x2"


def test_header_values():
    d = core.dicom
    np.testing.assert_array_equal(d._float_list(["1", "2.5"], 2), [1.0, 2.5])
    assert d._float_list(["1", "2.5"], 3) is None
    assert d._float_list(["1", "x"], 2) is None and d._float_list(None, 2) is None
    assert d._float_list(["1", "inf"], 2) is None
    assert d._number("3.5") == 3.5 and d._number(b"2") == 2.0
    assert d._number([4, 5]) == 4.0 and d._number([], 7) == 7
    assert d._number("x", 7) == 7 and d._number("nan", 7) == 7 and d._number(None) is None
    assert d._text(None) == "" and d._text(" a ") == "a" and d._text(["A", "B"]) == "A\\B"
    assert d._text(7) == "7"


def _dataset(**attrs):
    import pydicom

    ds = pydicom.Dataset()
    for k, v in attrs.items():
        setattr(ds, k, v)
    return ds


def _one(ds, path="/scan/x.dcm"):
    return core.dicom._images(path, core.dicom._Header(ds, 0, b""))


def test_images_read_from_a_header():
    ds = _dataset(SeriesInstanceUID="1.2.3", SeriesDescription=" Head ", Modality="CT ",
                  Rows=4, Columns=6, BitsStored=12, PixelRepresentation=1,
                  ConvolutionKernel=["FC", "01"], Manufacturer="Acme",
                  ManufacturerModelName="X1", ImageType=["ORIGINAL", "PRIMARY"],
                  PixelPaddingValue=-2000, PixelPaddingRangeLimit=-3000,
                  ImagePositionPatient=[1, 2, 3], ImageOrientationPatient=[1, 0, 0, 0, 1, 0],
                  PixelSpacing=[0.5, 0.25], RescaleSlope="0", RescaleIntercept="-1000",
                  RescaleType="hu", SliceThickness="1.25")
    (img,) = _one(ds)
    assert (img.series, img.description, img.modality, img.size) == ("1.2.3", "Head", "CT",
                                                                     (4, 6))
    assert img.frames == 1 and img.frame == 0 and img.bits_stored == 12 and img.signed
    assert img.samples == 1 and img.kernel == "FC\\01" and img.stack == ""
    assert img.maker == "ACME X1 ORIGINAL\\PRIMARY HEAD"
    assert img.padding == (-3000, -2000)
    np.testing.assert_array_equal(img.position, [1, 2, 3])
    np.testing.assert_array_equal(img.orientation, [1, 0, 0, 0, 1, 0])
    assert img.spacing == (0.5, 0.25) and img.thickness == 1.25
    assert img.slope == 1.0 and img.intercept == -1000.0 and img.rescale_type == "HU"
    assert img.native is None  # no transfer syntax: pydicom decodes it
    # the padding's limit below or above; no limit: the one value
    ds.PixelPaddingRangeLimit = -1000
    assert _one(ds)[0].padding == (-2000, -1000)
    del ds.PixelPaddingRangeLimit
    assert _one(ds)[0].padding == (-2000, -2000)
    del ds.PixelPaddingValue
    assert _one(ds)[0].padding is None
    # defaults where the header says nothing
    bare = _dataset(SeriesInstanceUID="9")
    (img,) = _one(bare)
    assert img.size == (0, 0) and img.bits_stored == 16 and not img.signed
    assert img.samples == 1 and img.slope == 1.0 and img.intercept == 0.0
    assert img.position is None and img.spacing is None and img.thickness is None
    assert img.modality == "" and img.maker == "   "
    bare.Rows, bare.Columns = None, 5  # an empty value
    assert _one(bare)[0].size == (0, 5)
    bare.Rows, bare.Columns = 3, None
    assert _one(bare)[0].size == (3, 0)
    assert _one(_dataset(Modality="CT")) == []  # no series: not an image


def test_images_of_a_multi_frame_header():
    from pydicom.sequence import Sequence

    def group(**seqs):
        g = _dataset()
        for name, item in seqs.items():
            setattr(g, name, Sequence([item]))
        return g

    per = [group(PlanePositionSequence=_dataset(ImagePositionPatient=[0, 0, z]),
                 FrameContentSequence=_dataset(StackID=sid),
                 PixelValueTransformationSequence=_dataset(RescaleSlope="2",
                                                           RescaleIntercept=str(c)))
           for z, sid, c in ((5, "1", -1000), (7, "1", -1010), (9, "2", -1020))]
    per[2].PixelMeasuresSequence = Sequence([_dataset(PixelSpacing=[0.7, 0.6])])
    shared = group(PixelMeasuresSequence=_dataset(PixelSpacing=[0.5, 0.25],
                                                  SliceThickness="2"),
                   PlaneOrientationSequence=_dataset(ImageOrientationPatient=[0, 1, 0, 0, 0,
                                                                              -1]))
    ds = _dataset(SeriesInstanceUID="1.2", Modality="CT", NumberOfFrames=3, Rows=4, Columns=6,
                  ImagePositionPatient=[9, 9, 9], PixelSpacing=[3, 3], RescaleIntercept="5",
                  SharedFunctionalGroupsSequence=Sequence([shared]),
                  PerFrameFunctionalGroupsSequence=Sequence(per))
    imgs = _one(ds, "/scan/multi.dcm")
    assert [i.frame for i in imgs] == [0, 1, 2] and all(i.frames == 3 for i in imgs)
    assert [i.name for i in imgs] == ["multi.dcm frame 1", "multi.dcm frame 2",
                                      "multi.dcm frame 3"]
    assert [i.position.tolist() for i in imgs] == [[0, 0, 5], [0, 0, 7], [0, 0, 9]]
    assert [i.spacing for i in imgs] == [(0.5, 0.25), (0.5, 0.25), (0.7, 0.6)]
    assert [i.intercept for i in imgs] == [-1000, -1010, -1020]
    assert [i.slope for i in imgs] == [2, 2, 2] and [i.stack for i in imgs] == ["1", "1", "2"]
    assert all(i.thickness == 2 for i in imgs)
    np.testing.assert_array_equal(imgs[1].orientation, [0, 1, 0, 0, 0, -1])
    # without per-frame positions, the top level's one does not place the frames
    for g in per:
        del g.PlanePositionSequence
    assert all(i.position is None for i in _one(ds))
    # per-frame groups that do not match the frames: the shared ones and the top level
    ds.NumberOfFrames = 2
    imgs = _one(ds)
    assert [i.intercept for i in imgs] == [5, 5] and imgs[0].spacing == (0.5, 0.25)


def test_files_dicomdir_and_the_dicom_probe(tmp_path):
    d = core.dicom

    def dicom_file(p):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"\0" * 128 + b"DICM" + b"\0" * 8)

    def other(p):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"\0" * 140)

    (tmp_path / "a").mkdir()
    for name in ("DICOMDIR", ".hidden", "x", "sub/y"):
        other(tmp_path / "a" / name)
    assert d._list_files(str(tmp_path / "a")) == [str(tmp_path / "a" / "sub" / "y"),
                                                  str(tmp_path / "a" / "x")]
    assert d.find_dicomdir(str(tmp_path / "a")) == str(tmp_path / "a" / "DICOMDIR")
    assert d.find_dicomdir(str(tmp_path / "a" / "DICOMDIR")) == str(tmp_path / "a" / "DICOMDIR")
    assert d.find_dicomdir(str(tmp_path / "a" / "x")) is None
    other(tmp_path / "low" / "dicomdir")
    assert d.find_dicomdir(str(tmp_path / "low")) == str(tmp_path / "low" / "dicomdir")
    assert d.find_dicomdir(str(tmp_path / "a" / "sub")) is None
    assert d.looks_like_dicom(str(tmp_path / "a"))  # its DICOMDIR
    # the 16th file is looked at, the 17th is not
    for n in (15, 16):
        f = tmp_path / f"files{n}"
        for k in range(n):
            other(f / f"f{k:02d}")
        dicom_file(f / "z.dcm")
        assert d.looks_like_dicom(str(f)) == (n == 15)
    dicom_file(tmp_path / "dot" / ".z.dcm")
    other(tmp_path / "dot" / "a")
    assert not d.looks_like_dicom(str(tmp_path / "dot"))
    # the first 4 subfolders only
    for k in range(5):
        other(tmp_path / "subs" / f"s{k}" / "a")
    dicom_file(tmp_path / "subs" / "s4" / "b")
    assert not d.looks_like_dicom(str(tmp_path / "subs"))
    dicom_file(tmp_path / "subs" / "s3" / "b")
    assert d.looks_like_dicom(str(tmp_path / "subs"))
    # after 16 files, no more folders
    for k in range(16):
        other(tmp_path / "full" / f"f{k:02d}")
    dicom_file(tmp_path / "full" / "sub" / "b")
    assert not d.looks_like_dicom(str(tmp_path / "full"))
    # folders nested 9 deep: the 9th (8 below the top) is looked at, the 10th is not
    for depth in (8, 9):
        deep = tmp_path / f"deep{depth}"
        dicom_file(deep.joinpath(*[f"d{k}" for k in range(depth)], "b"))
        assert d.looks_like_dicom(str(deep)) == (depth == 8)


def test_geometry_sorts_places_and_spaces():
    stack, proj, affine, notes = geometry([image(9), image(5), image(7)])
    assert [s.position[2] for s in stack] == [5, 7, 9]
    np.testing.assert_array_equal(proj, [5, 7, 9])
    want = np.eye(4)
    want[:3, 0] = [0, 0, 0.002]  # slice step 2 mm along the normal
    want[:3, 1] = [0, 0.0005, 0]  # between rows (PixelSpacing[0]) along the columns
    want[:3, 2] = [0.00025, 0, 0]  # between columns along the rows
    want[:3, 3] = [0, 0, 0.005]
    np.testing.assert_allclose(affine, want, rtol=0, atol=1e-15)
    assert notes == []


def test_geometry_leaves_out_what_cannot_be_placed():
    stack, _p, _a, notes = geometry([image(1), image(3), image(5),
                                     image(7, position=None), image(9, spacing=None),
                                     image(11, size=(0, 6))])
    assert len(stack) == 3
    assert notes == ["3 image(s) without position, orientation or pixel spacing were left out"]
    # a multi-frame file: some frames unplaced is fine, all of them is not
    part = [image(1, path="/scan/m.dcm", frames=2, frame=0),
            image(2, path="/scan/m.dcm", frames=2, frame=1, position=None), image(3), image(5)]
    assert len(geometry(part)[0]) == 3
    whole = [image(1, path="/scan/m.dcm", frames=2, frame=k, position=None) for k in (0, 1)]
    with pytest.raises(core.errors.FaceTissueError, match=r"^/scan/m\.dcm: a multi-frame file "
                       r"\(2 frames\) without per-frame positions"):
        geometry(whole + [image(3), image(5)])
    with pytest.raises(core.errors.FaceTissueError,
                       match=r"^/scan: the CT series has 1 usable slice\(s\)"):
        geometry([image(1), image(3, orientation=None)])
    with pytest.raises(core.errors.FaceTissueError, match="all slices of the CT series are "
                       "at one position"):
        geometry([image(1), image(1, x=1e-4)])


def test_geometry_keeps_the_main_stack():
    mixed = [image(z) for z in (1, 3, 5)] + [image(2, size=(3, 3)), image(4, stack="2")]
    stack, _p, _a, notes = geometry(mixed)
    assert [s.position[2] for s in stack] == [1, 3, 5]
    assert notes == ["mixed image sizes, orientations or stacks in the series: kept the 3 "
                     "slices of 6x4, left out 1 of 3x3, 1 of 6x4 (stack 2)"]
    stack, _p, _a, notes = geometry([image(z, stack="A") for z in (1, 3)] + [image(5)])
    assert notes[0].startswith("mixed image sizes, orientations or stacks in the series: "
                               "kept the 2 slices of 6x4 (stack A), left out 1 of 6x4")
    # side by side: the largest stack, found by its place across the slices
    side = [image(z) for z in (0, 2, 4, 6)] + [image(z, x=50.0) for z in (1, 3)]
    stack, proj, _a, notes = geometry(side)
    np.testing.assert_array_equal(proj, [0, 2, 4, 6])
    assert notes == ["the images lie in 2 stacks side by side: kept the largest (4 slices), "
                     "left out 2"]
    # 0.15 mm apart, but on either side of a whole millimetre: still two stacks
    near = [image(z, x=0.45) for z in (0, 2, 4, 6, 8, 10)] + [image(z, x=0.6) for z in (1, 3)]
    stack, proj, _a, notes = geometry(near)
    np.testing.assert_array_equal(proj, [0, 2, 4, 6, 8, 10])
    assert notes[0].startswith("the images lie in 2 stacks side by side")
    with pytest.raises(core.errors.FaceTissueError, match=r"do not lie on a line \(off by up "
                       r"to 0\.\d\d mm\)"):
        geometry([image(z, x=0.2 if z == 4 else 0.0) for z in (0, 2, 4, 6, 8)])


def test_geometry_orientation_duplicates_and_spacing_notes():
    with pytest.raises(core.errors.FaceTissueError, match=r"ImageOrientationPatient "
                       r"\[1\.0, 0\.0, 0\.0, 1\.0, 0\.0, 0\.0\] is not two perpendicular"):
        geometry([image(z, orientation=np.array([1.0, 0, 0, 1, 0, 0])) for z in (1, 3)])
    # 30 degrees apart: the normal is exactly half long, still taken
    slant = np.array([1.0, 0, 0, np.sqrt(0.75), 0.5, 0])
    assert len(geometry([image(z, orientation=slant) for z in (1, 3)])[0]) == 2
    # 1 micrometre apart is one position (exactly: 0.001 - 0 is 0.001)
    stack, proj, _a, notes = geometry([image(z) for z in (0.0, 0.001, 2.0, 4.0)])
    np.testing.assert_array_equal(proj, [0, 2, 4])
    assert notes == ["1 slice(s) at a duplicate position were left out"]
    _s, _p, affine, notes = geometry([image(z) for z in (0, 2, 4, 8)])
    assert notes == ["1 missing slice(s) (spacing 2 to 4 mm, median 2 mm): resampled onto a "
                     "uniform 2 mm grid by linear interpolation"]
    np.testing.assert_allclose(affine[:3, 0], [0, 0, 0.002], rtol=0, atol=1e-15)
    _s, _p, _a, notes = geometry([image(z) for z in (0, 2, 4, 6, 8, 14)])
    assert notes[0].startswith("2 missing slice(s) (spacing 2 to 6 mm")
    _s, _p, _a, notes = geometry([image(z) for z in (0, 2, 4.5, 6.5)])
    assert notes == ["uneven slice spacing (spacing 2 to 2.5 mm, median 2 mm): resampled onto "
                     "a uniform 2 mm grid by linear interpolation"]
    # 1% of the step plus 1 micrometre is even: 0.03 mm at 2.9 mm is not
    assert geometry([image(z) for z in (0, 2, 4.02, 6.02)])[3] == []
    # 0.0305 mm off at 2.9 mm: above 0.029 + 0.001, below 0.058 + 0.001 or 0.029 + 0.002
    assert geometry([image(z) for z in (0, 2.9, 5.8, 8.7305)])[3][0].startswith(
        "uneven slice spacing")
    # a tilt of 0.015 degrees is said, 0.005 is not (the limit is 0.01)
    for deg, said in ((0.015, True), (0.005, False)):
        tan = np.tan(np.radians(deg))
        notes = geometry([image(z, y=z * tan) for z in (0, 2, 4)])[3]
        assert any(n.startswith("gantry tilt of 0.0") for n in notes) == said


def test_pixel_dtype():
    def dtype(**kw):
        return core.dicom._pixel_dtype([image(1, **kw)])

    i16, f32 = np.dtype(np.int16), np.dtype(np.float32)
    assert dtype() == i16  # 12 bits unsigned, -1024: -1024 .. 3071
    assert dtype(bits_stored=16, intercept=-32768.0) == i16  # -32768 .. 32767
    assert dtype(bits_stored=16, intercept=-32767.0) == f32
    assert dtype(bits_stored=16, intercept=-32769.0) == f32
    assert dtype(bits_stored=15, intercept=0.0) == i16 and dtype(bits_stored=15,
                                                                 intercept=1.0) == f32
    assert dtype(bits_stored=16, signed=True, intercept=0.0) == i16
    assert dtype(bits_stored=16, signed=True, intercept=1.0) == f32
    assert dtype(bits_stored=16, signed=True, intercept=-1.0) == f32
    assert dtype(bits_stored=12, signed=True, slope=16.0, intercept=0.0) == i16
    assert dtype(bits_stored=12, signed=True, slope=16.0, intercept=15.0) == i16
    assert dtype(bits_stored=12, signed=True, slope=16.0, intercept=16.0) == f32
    assert dtype(bits_stored=12, signed=True, slope=16.0, intercept=-1.0) == f32
    assert dtype(bits_stored=12, signed=True, slope=17.0, intercept=0.0) == f32
    assert dtype(bits_stored=12, slope=-8.0, intercept=0.0) == i16
    assert dtype(bits_stored=12, slope=-9.0, intercept=0.0) == f32
    assert dtype(bits_stored=20, intercept=-32768.0) == i16  # taken as 16 bits
    assert dtype(bits_stored=0, intercept=32766.0) == i16  # taken as 1 bit: 0 or 1
    assert dtype(bits_stored=0, intercept=32767.0) == f32
    assert dtype(slope=0.5) == f32 and dtype(intercept=-1024.5) == f32
    assert core.dicom._pixel_dtype([image(1), image(3, bits_stored=16)]) == f32


def test_lowest_hu():
    low = core.dicom._lowest_hu
    assert low(image(1)) == -1024  # 12 bits unsigned
    assert low(image(1, signed=True, slope=0.5, intercept=100.0)) == -924
    assert low(image(1, signed=True, slope=2.0, intercept=0.0)) == -4096
    assert low(image(1, bits_stored=8, slope=-1.0, intercept=0.0)) == -255
    assert low(image(1, bits_stored=8, slope=-2.0, intercept=3.0)) == -507
    assert low(image(1, bits_stored=8, signed=True, slope=-1.0, intercept=0.0)) == -127
    assert low(image(1, bits_stored=16, signed=True, slope=1.0, intercept=0.0)) == -32768


def test_calibration():
    cal = core.dicom._calibration
    assert cal([image(1)]) == (None, "")
    assert cal([image(1, rescale_type="HU"), image(3)]) == (True, "RescaleType HU")
    assert cal([image(1, rescale_type="HOUNSFIELD UNITS")]) == (True, "RescaleType HU")
    assert cal([image(1, rescale_type="US"), image(2, rescale_type="HU")]) == (
        False, "RescaleType HU, US, not HU")
    assert cal([image(1, maker="PLANMECA PROMAX")]) == (
        False, "a cone-beam scan (planmeca in the header)")
    assert cal([image(1, maker="SIEMENS SOMATOM MORITATE")]) == (None, "")  # a word inside
    assert cal([image(1, samples=3)]) == (False, "a colour image")


def test_check_frame_by_hand():
    check = core.dicom._check_frame
    img = image(1)
    jpeg, j2k, rle = "1.2.840.10008.1.2.4.70", "1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.5"

    def refused(data, ts):
        with pytest.raises(core.errors.FaceTissueError) as e:
            check(data, ts, img)
        assert str(e.value).startswith("/scan/s1.dcm: damaged pixel data in s1.dcm: ")
        return str(e.value).split("s1.dcm: ")[-1]

    check(b"\xff\xd8" + b"\x01" * 20 + b"\xff\xd9", jpeg, img)
    check(b"\xff\xd8" + b"\x01" * 20 + b"\xff\xd9" + b"\0" * 6, jpeg, img)  # padded
    assert refused(b"\xff\xd8" + b"\x01" * 20 + b"\xff\xd9" + b"\0" * 7, jpeg) == \
        "its JPEG stream is cut short (no end-of-image marker)"
    assert refused(b"\xff\xd9" + b"\x01" * 20 + b"\xff\xd9", jpeg) == \
        "it does not start with a JPEG start-of-image marker"
    check(b"\xff\x4f\xff\x51" + b"\x01" * 20 + b"\xff\xd9", j2k, img)
    check(b"\0\0\0\x0cjP  \r\n\x87\n" + b"\x01" * 20 + b"\xff\xd9", j2k, img)  # a JP2 file
    assert refused(b"\xff\x4f\xff\x52" + b"\x01" * 20 + b"\xff\xd9", j2k) == \
        "it does not start with a JPEG 2000 codestream or file signature"
    assert refused(b"\xff\x4f\xff\x51" + b"\x01" * 20, j2k) == \
        "its JPEG 2000 codestream is cut short (no end-of-codestream marker)"
    check(b"\x01" * 10, "1.2.840.10008.1.2.1.99", img)  # not checked

    def rle_frame(n, offsets, size):
        head = np.zeros(16, "<u4")
        head[0] = n
        head[1:1 + len(offsets)] = offsets
        return head.tobytes() + b"\x01" * (size - 64)

    check(rle_frame(1, [64], 65), rle, img)
    check(rle_frame(2, [64, 100], 101), rle, img)
    check(rle_frame(15, list(range(64, 79)), 79), rle, img)
    assert refused(b"\0" * 63, rle) == "its RLE header is cut short"
    damaged = "its RLE header does not match its data (cut short or damaged)"
    for frame in (rle_frame(0, [], 80), rle_frame(16, [], 80), rle_frame(2, [64, 64], 101),
                  rle_frame(2, [64, 100], 100), rle_frame(1, [65], 80),
                  rle_frame(2, [64, 63], 101)):
        assert refused(frame, rle) == damaged


def test_choose_a_series():
    def found(by_series, **kw):
        return core.dicom._Found("/scan", by_series, **kw)

    ct3 = [image(z, series="a") for z in (1, 3, 5)]
    ct2 = [image(z, series="b", description="") for z in (1, 3)]
    mr5 = [image(z, series="m", modality="MR", description="t1") for z in range(5)]
    series, notes = core.dicom._choose(found({"a": ct3}), "")
    assert series is ct3 and notes == ["imported CT series 'head' (3 images) (UID a)"]
    series, notes = core.dicom._choose(found({"b": ct2, "m": mr5, "a": ct3}, notes=["n"]), "")
    assert series is ct3
    assert notes == ["n", "the folder holds 3 series; imported the largest CT series, CT "
                     "series 'head' (3 images) (UID a; also present: CT series b (2 images), "
                     "MR series 't1' (5 images)); choose another in the series picker or "
                     "with series_uid"]
    series, notes = core.dicom._choose(found({"a": ct3, "b": ct2}, chosen_file="/scan/x",
                                             first=ct2[0]), "")
    assert series is ct2 and notes == ["series chosen by the file picked: CT series b "
                                       "(2 images) (UID b)"]
    series, notes = core.dicom._choose(found({"a": ct3, "b": ct2}), "b")
    assert series is ct2 and notes == ["imported the series asked for, CT series b (2 images) "
                                       "(UID b)"]
    one = [image(1, series="one", description="scout")]  # asked for by its UID: one image
    assert core.dicom._choose(found({"a": ct3, "one": one}), "one")[0] is one
    with pytest.raises(core.errors.FaceTissueError, match=r"^/scan: series m is MR series "
                       r"'t1' \(5 images\), not CT"):
        core.dicom._choose(found({"a": ct3, "m": mr5}), "m")
    with pytest.raises(core.errors.FaceTissueError, match=r"^/scan: no CT series in the "
                       r"DICOMDIR \(found MR series 't1' \(5 images\)\)"):
        core.dicom._choose(found({"m": mr5}, dicomdir="/scan/DICOMDIR"), "")
    lost = {"a": ["/scan/1", "/scan/2"], "b": ["/scan/3"]}
    with pytest.raises(core.errors.FaceTissueError, match=r"^/scan/DICOMDIR: 2 file\(s\) of "
                       r"the series .* \(the first: /scan/1\)"):
        core.dicom._choose(found({"a": ct3}, missing=lost, dicomdir="/scan/DICOMDIR"), "")
    series, notes = core.dicom._choose(found({"b": ct2}, missing={"a": ["/1", "/2"]},
                                             dicomdir="/scan/DICOMDIR"), "")
    assert notes[-1] == ("the DICOMDIR lists 2 file(s) of other series that are not on the "
                         "disc")


def test_series_info_of_images():
    imgs = [image(z, thickness=t) for z, t in ((1, 2.0), (3, 3.0), (3.0004, None), (7, 5.0))]
    imgs.append(image(9, size=(2, 2), path="/scan/s7.dcm"))
    info = core.dicom._info(imgs)
    assert (info.uid, info.images, info.size, info.spacing, info.files) == (
        "1.2.3", 5, (4, 6), (0.5, 0.25), 4)
    assert info.thickness == 3.0  # the median of those given
    assert info.slice_spacing == 2.0  # 1, 3, 7, 9 (3.0004 is 3 to the micrometre)
    assert core.dicom._slice_spacing([image(1), image(3, position=None)]) is None
    assert core.dicom._slice_spacing([image(1), image(1)]) is None
    assert core.dicom._info([image(1)]).thickness is None


def test_progress_of_the_header_pass_and_the_slices(classic):
    seen = []
    vol = run(core.dicom.read_dicom_series(str(classic[0])), seen.append)
    assert vol.shape == (52, 96, 78)
    # the headers take the first tenth, the slices the rest
    assert [(p.fraction, p.message) for p in seen] == [
        (0.0, "reading DICOM headers (0/52)"), (0.1 * 32 / 52, "reading DICOM headers (32/52)")
    ] + [(0.1 + 0.9 * (k / 52), f"reading CT slices ({k}/52)") for k in range(0, 52, 8)]


def test_padding_reads_as_air_or_the_lowest_value(tmp_path):
    import pydicom

    vol = small_volume((3, 10, 12))
    paths = write_series(vol, tmp_path)
    stored = (vol.hu.astype(np.int32) + 1024).clip(0, 4095)
    pad = int(np.unique(stored)[5])  # stored values up to this one (some are it) are padding
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.add_new(0x00280120, "US", int(stored.min()))  # PixelPaddingValue
        ds.add_new(0x00280121, "US", pad)  # PixelPaddingRangeLimit
        ds.RescaleIntercept = "-1000"
        ds.save_as(p)
    got = load(tmp_path)
    # the lowest the 12 stored bits give is -1000 HU, above air
    is_pad = stored <= pad
    assert 0 < is_pad.sum() < is_pad.size
    np.testing.assert_array_equal(got.hu, np.where(is_pad, -1000, stored - 1000))
    assert got.padding_value == -1000 and got.description == "Face Tissue phantom"
    assert len(got.notes) == 2 and not any("colour" in n for n in got.notes)
    assert any(n == f"PixelPaddingValue {int(stored.min())} to {pad}: {int(is_pad.sum()):,} "
               "padding pixels read as air" for n in got.notes), got.notes
    # the lowest below air: read as air; one value alone
    for p in paths:
        edit(p, RescaleIntercept="-1100")
        ds = pydicom.dcmread(p)
        del ds.PixelPaddingRangeLimit
        ds.save_as(p)
    got = load(tmp_path)
    one = stored == stored.min()
    np.testing.assert_array_equal(got.hu, np.where(one, -1024, stored - 1100))
    assert got.padding_value == -1024
    assert any(n.startswith(f"PixelPaddingValue {int(stored.min())}: ") for n in got.notes)


def test_colour_images_are_read_as_their_luminance(tmp_path):
    import pydicom

    vol = small_volume((3, 5, 7))
    paths = write_series(vol, tmp_path)
    rgb = np.random.default_rng(4).integers(0, 256, (3, 5, 7, 3)).astype(np.uint8)
    for p in paths:
        ds = pydicom.dcmread(p)
        k = int(round((float(ds.ImagePositionPatient[2]) - float(
            vol.index_to_world[2, 3]) * 1000) / 2.0))  # the slice's index: 2 mm apart
        ds.SamplesPerPixel, ds.PhotometricInterpretation, ds.PlanarConfiguration = 3, "RGB", 0
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 8, 8, 7
        ds.RescaleIntercept = "0"
        ds.PixelData = rgb[k].tobytes()
        ds.save_as(p)
    got = load(tmp_path)
    lum = np.rint(rgb.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
    assert got.hu.dtype == np.int16
    np.testing.assert_array_equal(got.hu, lum)
    assert got.calibrated is False and got.calibration == "a colour image"
    assert "colour images: read as their luminance (0.299 R + 0.587 G + 0.114 B)" in got.notes



def test_other_files_and_a_file_of_no_modality(tmp_path):
    paths = write_series(small_volume((3, 4, 5)), tmp_path)
    (tmp_path / "notes.txt").write_text("not a scan")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "x.bin").write_bytes(b"\0" * 10)
    got = load(tmp_path)
    assert "2 file(s) in the folder are not DICOM images and were ignored" in got.notes
    edit(paths[0], Modality="")
    with pytest.raises(core.errors.FaceTissueError, match=r"the image is of no modality, not "
                       r"CT; Face Tissue needs Hounsfield units"):
        load(paths[0])
    # one image of its own series (an MR scout) is named beside the CT series
    edit(paths[0], Modality="MR", SeriesInstanceUID="1.2.9")
    got = load(tmp_path)
    assert any("also present: MR series 'Face Tissue phantom' (1 images)" in n
               for n in got.notes), got.notes


def test_dicomdir_of_a_disc_copied_lower_case(disc, tmp_path):
    cd = tmp_path / "cd"
    shutil.copytree(os.path.dirname(disc), cd)
    for p in sorted(cd.rglob("*"), key=lambda p: -len(p.parts)):  # deepest first
        if p.name != "DICOMDIR":
            p.rename(p.with_name(p.name.lower()))
    files, missing = core.dicom._dicomdir_files(str(cd / "DICOMDIR"))
    assert len(files) == 64 and not missing
    assert all(f == f.lower() or "DICOMDIR" in f for f in (os.path.relpath(f, cd)
                                                           for f in files))
    gone = files[0]
    os.remove(gone)
    files, missing = core.dicom._dicomdir_files(str(cd / "DICOMDIR"))
    assert len(files) == 63
    # named as the DICOMDIR names it
    (lost,) = [p for v in missing.values() for p in v]
    assert lost.lower() == gone.lower() and lost != gone


def test_a_series_over_two_folders_is_named_by_its_first_slice(tmp_path):
    import pydicom

    paths = write_series(small_volume((4, 4, 5)), tmp_path / "all")
    by_z = sorted(paths, key=lambda p: float(pydicom.dcmread(p).ImagePositionPatient[2]))
    for k, p in enumerate(by_z):  # the lowest slice in a, the next in b, ...
        sub = tmp_path / "all" / "ab"[k % 2]
        sub.mkdir(exist_ok=True)
        shutil.move(p, sub / os.path.basename(p))
    got = load(tmp_path / "all")
    assert got.source == str(tmp_path / "all" / "a") and got.shape == (4, 4, 5)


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
