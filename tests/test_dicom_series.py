"""Enhanced multi-frame CT, DICOMDIR, the series list behind the picker, coarser grids."""

import os
import shutil
import tracemalloc

import numpy as np
import pytest
from conftest import core
from dicom_helpers import enhanced_copy, make_dicomdir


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
    ref = run(core.volume.load_volume(str(folder)))
    got = run(core.volume.load_volume(str(tmp_path)))
    np.testing.assert_array_equal(got.hu, ref.hu)
    assert any("stack 1" in n and "left out 20 of" in n for n in got.notes), got.notes


def test_enhanced_without_positions_is_refused(classic, tmp_path):
    enhanced_copy(classic[1], str(tmp_path / "nopos.dcm"), positions=False)
    with pytest.raises(core.errors.FaceTissueError) as e:
        run(core.volume.load_volume(str(tmp_path)))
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
    vol = run(core.volume.load_volume(path))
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
    ref = run(core.volume.load_volume(str(classic[0])))
    for path in (disc, os.path.dirname(disc)):  # the DICOMDIR, or the folder it is in
        got = run(core.volume.load_volume(path))
        np.testing.assert_array_equal(got.hu, ref.hu)
        assert any("DICOMDIR holds 2 series" in n and "largest" in n for n in got.notes)
    small = run(core.volume.load_volume(disc, series_uid=infos[1].uid))
    assert small.shape == (12, 20, 24)
    assert any("series asked for" in n and infos[1].uid in n for n in small.notes)


def test_unknown_series_uid_lists_the_series(disc):
    with pytest.raises(core.errors.FaceTissueError, match=r"no series 1\.2\.3 here \(the "
                       r"series are: .*Face Tissue phantom"):
        run(core.volume.load_volume(disc, series_uid="1.2.3"))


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
        run(core.volume.load_volume(str(cd)))
    msg = str(e.value)
    assert "DICOMDIR" in msg and "3 file(s) of the series" in msg and "not on the disc" in msg
    # the other series still imports, and the note says what is missing
    small = run(core.volume.load_volume(str(cd), series_uid=infos[1].uid))
    assert any("3 file(s) of other series" in n for n in small.notes)
    for p in files:
        if p.exists():
            p.unlink()
    with pytest.raises(core.errors.FaceTissueError, match="none of the 64 files"):
        run(core.volume.load_volume(str(cd)))


# -- coarser grids ---------------------------------------------------------------------------------

def test_voxel_size_gives_block_means(classic, small_phantom):
    vol = run(core.volume.load_volume(str(classic[0]), voxel_size_mm=8.0))
    assert vol.shape == (26, 32, 26)  # blocks of 2 slices, 3 x 3 pixels
    np.testing.assert_allclose(vol.spacing_mm, [8.0, 7.5, 7.5])
    block = small_phantom.hu[10:12, 30:33, 9:12].astype(np.float64).mean()
    assert vol.hu[5, 10, 3] == np.rint(block)
    # a block's centre: the mean of its voxels' places
    fine = small_phantom.index_to_world
    np.testing.assert_allclose(vol.to_world(np.array([[5.0, 10.0, 3.0]]))[0],
                               fine[:3, :3] @ [10.5, 31.0, 10.0] + fine[:3, 3], atol=1e-9)
    assert any("7.5 x 7.5 x 8 mm grid as asked" in n for n in vol.notes)


def test_four_times_over_memory_reads_coarser_within_it(phantom_dicom, phantom_volume):
    """The full phantom (16.7 M voxels, 33 MB) with a quarter of the memory it needs."""
    need = phantom_volume.hu.nbytes * core.volume.WORKING_SET_FACTOR
    limit = int(need / 4)
    seen = []
    tracemalloc.start()
    try:
        vol = run(core.volume.load_volume(str(phantom_dicom), memory_limit=limit), seen.append)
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
