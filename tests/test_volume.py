"""ct/volume.py on tiny inputs worked by hand: the Volume's spacing, places and summary;
the memory checks at their exact limits; uniform slice targets (an even series, a missing
slice, uneven spacing, ties at the exactness limit); the coarser grids plan_grid tries,
in order, and where it stops; reading onto a grid (interpolated, block means, progress);
HU rescaling exact in int16 where it can be, in place.
"""

import io
import tracemalloc
import warnings

import numpy as np
import pytest
from conftest import assert_annotations_resolve, core

MiB = 2**20


def run(step, report=None):
    return core.progress.run(step, report)


def grid(lo, hi, frac, size, factors=(1, 1, 1), dtype=np.int16):
    return core.volume.Grid(np.asarray(lo), np.asarray(hi), np.asarray(frac, float), size,
                            factors, np.dtype(dtype))


def test_annotations_resolve():
    assert_annotations_resolve(core.volume)


# -- the Volume ------------------------------------------------------------------------------

def test_volume_spacing_places_and_summary():
    a = np.array([[0.0, 0.0, 0.00025, 0.010],
                  [0.0, 0.0005, 0.0, -0.020],
                  [0.002, 0.0, 0.0, 0.125],
                  [0.0, 0.0, 0.0, 1.0]])
    # columns: slice 2 mm along z, row 0.5 mm along y, column 0.25 mm along x
    hu = np.zeros((2, 3, 4), np.int16)
    hu[0, 0, 0], hu[1, 2, 3] = -1000, 1500
    vol = core.volume.Volume(hu, a, "/some/where/scan.nrrd")
    assert vol.shape == (2, 3, 4)
    np.testing.assert_allclose(vol.spacing_mm, [2.0, 0.5, 0.25], rtol=1e-12)
    got = vol.to_world(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(got, [[0.010, -0.020, 0.125],
                                     [0.010 + 0.00075, -0.020 + 0.001, 0.125 + 0.002]],
                               atol=1e-15)
    assert vol.summary() == "scan.nrrd: 4x3x2 voxels, 0.25 x 0.5 x 2 mm, HU -1000..1500"
    vol.description = "Head CT"
    assert vol.summary().startswith("Head CT: 4x3x2 voxels")
    assert vol.calibrated is None and vol.calibration == "" and vol.padding_value is None


# -- memory ----------------------------------------------------------------------------------

def test_available_memory_from_meminfo(monkeypatch):
    text = "MemTotal:       8000 kB\nMemFree:    100 kB\nMemAvailable:    1536 kB\n"
    monkeypatch.setattr(core.volume, "open", lambda path: io.StringIO(text), raising=False)
    assert core.volume.available_memory() == 1536 * 1024


def test_available_memory_falls_back_on_sysconf(monkeypatch):
    pages = {"SC_AVPHYS_PAGES": 300, "SC_PAGE_SIZE": 4096}
    monkeypatch.setattr(core.volume.os, "sysconf", lambda name: pages[name])

    def no_file(path):
        raise FileNotFoundError(path)

    monkeypatch.setattr(core.volume, "open", no_file, raising=False)
    assert core.volume.available_memory() == 300 * 4096
    # a meminfo without the line: sysconf too
    monkeypatch.setattr(core.volume, "open", lambda path: io.StringIO("MemTotal: 5 kB\n"),
                        raising=False)
    assert core.volume.available_memory() == 300 * 4096

    def fails(name):
        raise ValueError(name)

    monkeypatch.setattr(core.volume.os, "sysconf", fails)
    assert core.volume.available_memory() is None


def test_fits_in_memory_at_its_exact_limit(monkeypatch):
    fits = core.volume.fits_in_memory
    assert core.volume.WORKING_SET_FACTOR == 1.5
    # 2 x 2 x 2 int16 = 16 bytes, 24 while processing
    assert fits((2, 2, 2), 2, 24) and not fits((2, 2, 2), 2, 23)
    assert fits((1, 3, 2), 4, 36) and not fits((1, 3, 2), 4, 35)
    monkeypatch.setattr(core.volume, "available_memory", lambda: 24)
    assert fits((2, 2, 2), 2) and not fits((2, 2, 3), 2)
    monkeypatch.setattr(core.volume, "available_memory", lambda: None)  # cannot tell: go on
    assert fits((2000, 2000, 2000), 8)


def test_check_fits_in_memory_names_the_sizes(monkeypatch):
    check = core.volume.check_fits_in_memory
    check((2, 2, 2), 2, "scan", 24)  # exactly fits
    with pytest.raises(core.errors.FaceTissueError) as e:
        check((2, 2, 2), 2, "scan", 23)
    assert str(e.value).startswith("scan: the volume is too big for memory: 2x2x2 voxels")
    # 2 GiB (3 GiB while processing) against 2.5 GiB; the dimensions last axis first
    with pytest.raises(core.errors.FaceTissueError) as e:
        check((1024, 512, 2048), 2, "big.nrrd", 5 * 2**29)
    assert str(e.value) == (
        "big.nrrd: the volume is too big for memory: 2048x512x1024 voxels need 2.00 GiB "
        "(3.00 GiB while processing) and only 2.50 GiB are available. "
        "Crop or downsample the scan first.")
    with pytest.raises(core.errors.FaceTissueError, match=r"available\. Try less\.$"):
        check((2, 2, 2), 2, "scan", 23, hint="Try less.")
    monkeypatch.setattr(core.volume, "available_memory", lambda: 23)
    with pytest.raises(core.errors.FaceTissueError, match="only 0.00 GiB"):
        check((2, 2, 2), 2, "scan")
    monkeypatch.setattr(core.volume, "available_memory", lambda: 24)
    check((2, 2, 2), 2, "scan")
    monkeypatch.setattr(core.volume, "available_memory", lambda: None)
    check((2000, 2000, 2000), 8, "scan")


# -- grids -----------------------------------------------------------------------------------

def test_grid_shape_and_affine():
    g = core.volume.Grid(np.arange(9), np.arange(9), np.zeros(9), (10, 13))
    assert g.factors == (1, 1, 1) and g.dtype == np.int16
    assert g.shape == (9, 10, 13) and not g.coarse
    c = grid(np.arange(9), np.arange(9), np.zeros(9), (10, 13), (2, 3, 4))
    assert c.shape == (4, 3, 3) and c.coarse
    assert grid([0], [0], [0], (1, 1), (1, 2, 1)).coarse
    assert grid([0], [0], [0], (1, 1), (1, 1, 2)).coarse
    assert grid([0], [0], [0], (1, 1), (2, 1, 1)).coarse
    fine = np.array([[0.0, 0.5, 0.25, 1.0],
                     [0.0, 0.0, 0.5, 2.0],
                     [2.0, 0.0, 0.0, 3.0],
                     [0.0, 0.0, 0.0, 1.0]])
    got = grid([0], [0], [0], (1, 1), (2, 3, 1)).affine(fine)
    want = fine.copy()
    want[:3, 0] *= 2
    want[:3, 1] *= 3
    # a block's centre: half a block less half a voxel along each axis
    want[:3, 3] = [1.0, 2.0, 3.0] + 0.5 * fine[:3, 0] + 1.0 * fine[:3, 1]
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(fine[:3, 3], [1.0, 2.0, 3.0])  # not changed in place


def test_uniform_targets_even_series_reads_each_slice():
    lo, hi, frac = core.volume.uniform_targets(np.array([10.0, 12.0, 14.0, 16.0]), 2.0)
    np.testing.assert_array_equal(lo, [0, 1, 2, 3])
    np.testing.assert_array_equal(hi, [0, 1, 2, 3])
    np.testing.assert_array_equal(frac, [0, 0, 0, 0])
    # 1% of the step (plus 1 micrometre) off is still even
    lo, hi, frac = core.volume.uniform_targets(np.array([0.0, 1.0105, 2.0]), 1.0)
    np.testing.assert_array_equal(hi, [0, 1, 2])
    np.testing.assert_array_equal(frac, [0, 0, 0])


def test_uniform_targets_uneven_series_is_interpolated():
    # 11.5 micrometres off: more than 1% + 1 micrometre, less than 2% or 1% + 2 micrometres
    p = np.array([0.0, 1.0115, 2.0])
    lo, hi, frac = core.volume.uniform_targets(p, 1.0)
    np.testing.assert_array_equal(lo, [0, 0, 1])
    np.testing.assert_array_equal(hi, [0, 1, 2])
    np.testing.assert_allclose(frac, [0.0, 1.0 / 1.0115, 1.0], rtol=1e-12)


def test_uniform_targets_missing_slice():
    p = np.array([10.0, 12.0, 14.0, 18.0, 20.0])
    lo, hi, frac = core.volume.uniform_targets(p, 2.0)
    np.testing.assert_array_equal(lo, [0, 1, 2, 2, 3, 3])
    np.testing.assert_array_equal(hi, [0, 1, 2, 3, 3, 4])
    np.testing.assert_array_equal(frac, [0.0, 0.0, 0.0, 0.5, 0.0, 1.0])


def test_uniform_targets_exactness_limit_and_the_last_slice_overshot():
    # the target at 4 lies 1.5e-9 of the way past slice 2: not exact (limit 1e-9)
    p = np.array([0.0, 2.0, 4.0 - 6e-9, 8.0, 10.0])
    lo, hi, frac = core.volume.uniform_targets(p, 2.0)
    np.testing.assert_array_equal(lo, [0, 1, 2, 2, 3, 3])
    np.testing.assert_array_equal(hi, [0, 1, 3, 3, 3, 4])
    np.testing.assert_allclose(frac, [0, 0, 6e-9 / (4 + 6e-9), (2 + 6e-9) / (4 + 6e-9), 0, 1],
                               rtol=1e-6, atol=0)
    # a target exactly 1e-9 of the way past a slice is on it (found by search: 1.0000000117e-7
    # past the slice at 0, of 100.0000012 to the next)
    far, step = 100.00000116860974, 1.0000001000000012
    assert (-1.0 + step) / far == 1e-9
    lo, hi, frac = core.volume.uniform_targets(np.array([-1.0, 0.0, far]), step)
    assert (lo[1], hi[1], frac[1]) == (1, 1, 0.0) and (lo[2], hi[2]) == (1, 2)
    # past the last slice: 3 is read as the last slice
    lo, hi, frac = core.volume.uniform_targets(np.array([0.0, 1.0, 2.9]), 1.0)
    np.testing.assert_array_equal(lo, [0, 1, 1, 1])
    np.testing.assert_array_equal(hi, [0, 1, 2, 2])
    np.testing.assert_allclose(frac, [0.0, 0.0, 1.0 / 1.9, 1.0], rtol=1e-12)


def test_coarse_factors():
    assert core.volume.coarse_factors((1.0, 3.0, 0.5), 1.0) == (1, 1, 2)
    assert core.volume.coarse_factors((4.0, 0.7, 0.25), 1.5) == (1, 2, 6)


def test_plan_grid_voxel_size_as_asked():
    notes = []
    g = grid(np.arange(10), np.arange(10), np.zeros(10), (40, 60), dtype=np.int16)
    out = core.volume.plan_grid(g, (4.0, 0.7, 0.25), 1.5, "scan", 10**12, notes)
    assert out.factors == (1, 2, 6) and out.dtype == np.int16 and out.size == (40, 60)
    assert out.lo is g.lo and out.hi is g.hi and out.frac is g.frac
    assert notes == ["resampled to a 1.5 x 1.4 x 4 mm grid as asked (voxel size 1.5 mm), "
                     "block means while reading"]
    notes = []
    out = core.volume.plan_grid(g, (1.0, 1.0, 1.0), 0.5, "scan", 10**12, notes)
    assert out.factors == (1, 1, 1) and out.dtype == np.int16
    assert notes == ["voxel size 0.5 mm is not coarser than the scan's: kept the scan's "
                     "own grid"]
    notes = []
    out = core.volume.plan_grid(g, (0.5, 0.5, 0.5), 1.0, "scan", 10**12, notes)
    assert out.factors == (2, 2, 2)
    # 5 x 20 x 30 int16 = 6000 bytes, 9000 while processing
    core.volume.plan_grid(g, (0.5, 0.5, 0.5), 1.0, "scan", 9000, [])
    with pytest.raises(core.errors.FaceTissueError, match=r"^scan: .*Choose a coarser voxel "
                       r"size\.$"):
        core.volume.plan_grid(g, (0.5, 0.5, 0.5), 1.0, "scan", 8999, [])


def test_plan_grid_keeps_the_scan_when_it_fits():
    notes = []
    for dtype in (np.int16, np.float32, np.float64):
        g = grid(np.arange(10), np.arange(10), np.zeros(10), (40, 60), dtype=dtype)
        out = core.volume.plan_grid(g, (1.0, 1.0, 1.0), 0.0, "scan", 10**12, notes)
        assert out.factors == (1, 1, 1) and out.dtype == dtype
    assert notes == []
    # 20 x 40 x 60 int16 = 96,000 bytes, 144,000 while processing; one byte less: a grid
    # twice as coarse (the first step that is coarser: 1.5 mm, rounded to 2)
    g = grid(np.arange(20), np.arange(20), np.zeros(20), (40, 60))
    assert core.volume.plan_grid(g, (1.0, 1.0, 1.0), 0.0, "s", 144000, notes).factors \
        == (1, 1, 1)
    assert notes == []
    assert core.volume.plan_grid(g, (1.0, 1.0, 1.0), 0.0, "s", 143999, notes).factors \
        == (2, 2, 2)
    assert len(notes) == 1


def test_plan_grid_tries_each_coarser_step_in_order(monkeypatch):
    tried = []

    def never(shape, itemsize, limit=None):
        tried.append((tuple(int(n) for n in shape), itemsize))
        return False

    monkeypatch.setattr(core.volume, "fits_in_memory", never)
    g = grid(np.arange(256), np.arange(256), np.zeros(256), (512, 512), dtype=np.float64)
    with pytest.raises(core.errors.FaceTissueError) as e:
        core.volume.plan_grid(g, (2.0, 1.0, 1.0), 0.0, "scan", 1000, [])
    assert str(e.value).startswith("scan: the volume is too big for memory: 512x512x256 ")
    assert str(e.value).endswith("Not even a grid 16 times coarser fits: crop the scan first.")
    # steps 1.25 .. 16 of the finest spacing (1 mm): slices 2 mm, rounded half to even;
    # 1.25 gives the scan's own grid, so is not tried
    factors = [(1, 2), (1, 2), (1, 2), (2, 3), (2, 4), (2, 5), (3, 6), (4, 8), (5, 10),
               (6, 12), (8, 16)]
    assert tried == [((256, 512, 512), 8)] + [((256 // s, 512 // r, 512 // r), 4)
                                             for s, r in factors]


def test_plan_grid_stops_before_a_grid_of_fewer_than_8_samples(monkeypatch):
    tried = []

    def never(shape, itemsize, limit=None):
        tried.append(tuple(int(n) for n in shape))
        return False

    monkeypatch.setattr(core.volume, "fits_in_memory", never)
    g = grid(np.arange(64), np.arange(64), np.zeros(64), (64, 64))
    with pytest.raises(core.errors.FaceTissueError, match="Not even a grid 16 times"):
        core.volume.plan_grid(g, (1.0, 1.0, 1.0), 0.0, "scan", 1000, [])
    # 64 / 8 = 8 samples is tried; 64 / 10 = 6 is too coarse
    assert [s[0] for s in tried] == [64, 32, 32, 32, 21, 16, 12, 10, 8]


def test_plan_grid_reads_coarser_when_too_big():
    g = grid(np.arange(256), np.arange(256), np.zeros(256), (512, 512), dtype=np.int16)
    notes = []
    # factors (1, 2, 2): 256 x 256 x 256 x 2 bytes x 1.5 = 48 MiB; (2, 3, 3): 128 x 170 x
    # 170 x 2 x 1.5 = 10.6 MiB
    out = core.volume.plan_grid(g, (2.0, 1.0, 1.0), 0.0, "scan", 20 * MiB, notes)
    assert out.factors == (2, 3, 3) and out.dtype == np.int16
    assert notes == ["the scan (512x512x256 voxels) is too big for memory: read at a coarser "
                     "3 x 3 x 4 mm grid (block means while reading); pass a voxel size to "
                     "choose another"]
    out = core.volume.plan_grid(g, (2.0, 1.0, 1.0), 0.0, "scan", 48 * MiB, [])
    assert out.factors == (1, 2, 2)
    f = grid(np.arange(256), np.arange(256), np.zeros(256), (512, 512), dtype=np.float64)
    out = core.volume.plan_grid(f, (2.0, 1.0, 1.0), 0.0, "scan", 96 * MiB, [])
    assert out.factors == (1, 2, 2) and out.dtype == np.float32


# -- reading onto a grid ---------------------------------------------------------------------

def _planes(n, rows, cols):
    rng = np.random.default_rng(5)
    return rng.integers(-40, 40, (n, rows, cols)).astype(np.int16)


def _reader(planes, calls):
    def read(i):
        calls.append(i)
        return planes[i]

    return read


def _block(plane, fr, fc):
    """Block means by brute force."""
    rows, cols = plane.shape[0] // fr, plane.shape[1] // fc
    out = np.zeros((rows, cols))
    for r in range(rows):
        for c in range(cols):
            out[r, c] = plane[r * fr:(r + 1) * fr, c * fc:(c + 1) * fc].astype(float).mean()
    return out


def test_read_on_grid_straight(monkeypatch):
    planes = _planes(20, 3, 4)
    calls, seen = [], []
    g = grid(np.arange(20), np.arange(20), np.zeros(20), (3, 4))
    out = run(core.volume.read_on_grid(g, _reader(planes, calls), "pages"), seen.append)
    assert out.dtype == np.int16
    np.testing.assert_array_equal(out, planes)
    assert calls == list(range(20))
    assert [(p.fraction, p.message) for p in seen] == [
        (0.0, "reading pages (0/20)"), (0.4, "reading pages (8/20)"),
        (0.8, "reading pages (16/20)")]


def test_read_on_grid_interpolates_between_slices():
    planes = _planes(4, 2, 3)
    calls, seen = [], []
    lo, hi, frac = [0, 1, 1, 2, 2], [0, 1, 2, 2, 3], [0.0, 0.0, 0.75, 0.0, 0.5]
    g = grid(lo, hi, frac, (2, 3), dtype=np.float32)
    out = run(core.volume.read_on_grid(g, _reader(planes, calls)), seen.append)
    p = planes.astype(float)
    want = [p[0], p[1], 0.25 * p[1] + 0.75 * p[2], p[2], 0.5 * p[2] + 0.5 * p[3]]
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, want)  # quarters of small integers: exact
    assert calls == [0, 1, 2, 3]
    assert [(p.fraction, p.message) for p in seen] == [(0.0, "reading CT slices (0/4)")]


def test_read_on_grid_block_means_of_interpolated_targets():
    """Two targets per output slice, 2 x 3 blocks in plane (a remainder row and column left
    out); slice 3 has no weight and is not read; the last target lies exactly on slice 5."""
    planes = _planes(7, 5, 7)
    calls, seen = [], []
    lo = [0, 0, 1, 4, 4, 5]
    hi = [0, 1, 2, 4, 5, 6]  # the exact last target names the next slice: never read
    frac = [0.0, 0.25, 0.5, 0.0, 0.5, 0.0]
    g = grid(lo, hi, frac, (5, 7), (2, 2, 3), np.float32)
    out = run(core.volume.read_on_grid(g, _reader(planes, calls)), seen.append)
    b = [_block(p, 2, 3) for p in planes]
    want = [0.875 * b[0] + 0.125 * b[1], 0.25 * b[1] + 0.25 * b[2] + 0.5 * b[4],
            0.25 * b[4] + 0.75 * b[5]]
    assert out.shape == (3, 2, 2) and out.dtype == np.float32
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-4)
    assert calls == [0, 1, 2, 4, 5]
    assert [(p.fraction, p.message) for p in seen] == [(0.0, "reading CT slices (0/6)")]


def test_read_on_grid_block_means_rounded_to_int16():
    planes = _planes(20, 3, 8)
    planes[0, 0, :4] = [-1, -2, -2, -1]  # mean -1.5: rounds to -2 (half to even), not -1
    calls, seen = [], []
    g = grid(np.arange(20), np.arange(20), np.zeros(20), (3, 8), (1, 1, 4))
    out = run(core.volume.read_on_grid(g, _reader(planes, calls), "pages"), seen.append)
    assert out.dtype == np.int16 and out.shape == (20, 3, 2)
    np.testing.assert_array_equal(out, np.rint([_block(p, 1, 4) for p in planes]))
    assert out[0, 0, 0] == -2
    assert calls == list(range(20))
    assert [(p.fraction, p.message) for p in seen] == [
        (0.0, "reading pages (0/20)"), (0.4, "reading pages (8/20)"),
        (0.8, "reading pages (16/20)")]


def test_block_mean():
    a = np.arange(35, dtype=np.int16).reshape(5, 7) ** 2
    np.testing.assert_allclose(core.volume._block_mean(a, 2, 3), _block(a, 2, 3), rtol=1e-6)
    np.testing.assert_allclose(core.volume._block_mean(a, 2, 1), _block(a, 2, 1), rtol=1e-6)
    np.testing.assert_allclose(core.volume._block_mean(a, 1, 3), _block(a, 1, 3), rtol=1e-6)
    same = core.volume._block_mean(a, 1, 1)
    assert same.dtype == np.int16
    np.testing.assert_array_equal(same, a)


# -- HU --------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype, values, slope, intercept, want", [
    (np.uint16, [0, 33791], 1, -1024, [-1024, 32767]),  # the top of int16 exactly
    (np.int16, [-32768, 0], 1, 1000, [-31768, 1000]),
    (np.int16, [-31744, 5], 1, -1024, [-32768, -1019]),  # the bottom exactly
    (np.int16, [-5, 7], 1, 1, [-4, 8]),
    (np.uint8, [0, 255], 2, 1, [1, 511]),
    (np.int16, [-7, 9], 0, 5, [5, 5]),
    (np.int16, [-11000, 10000, 0, 7], 3, 1000, [-32000, 31000, 1000, 1021]),
    (np.int16, [0, 11000], -3, 1000, [1000, -32000]),
    (np.int16, [-20, 30], -2, 0, [40, -60]),
])
def test_store_hu_exact_in_int16(dtype, values, slope, intercept, want):
    v = np.array(values, dtype)
    before = v.copy()
    hu = core.volume.store_hu(v, slope, intercept)
    assert hu.dtype == np.int16
    np.testing.assert_array_equal(hu, want)
    np.testing.assert_array_equal(v, before)  # the input is not changed in place


@pytest.mark.parametrize("dtype, values, slope, intercept, want", [
    (np.uint16, [0, 33792], 1, -1024, [-1024, 32768]),  # one past the top
    (np.int16, [-32768, 0], 1, -1, [-32769, -1]),  # one past the bottom
    (np.int16, [32767, 0], 1, 1, [32768, 1]),
    (np.uint16, [0, 20000], 2, -1024, [-1024, 38976]),
    (np.int16, [-20000, 0], 2, 0, [-40000, 0]),
    (np.uint16, [0, 4095], 0.5, -1024.25, [-1024.25, 1023.25]),
    (np.uint16, [0, 4095], 2, 0.5, [0.5, 8190.5]),
    (np.float32, [1.5, -2.25], 1, 0, [1.5, -2.25]),
])
def test_store_hu_float_where_int16_cannot_be_exact(dtype, values, slope, intercept, want):
    hu = core.volume.store_hu(np.array(values, dtype), slope, intercept)
    assert hu.dtype == np.float32
    np.testing.assert_array_equal(hu, np.float32(want))


def test_store_hu_defaults_and_no_copy():
    v = np.array([[-1000, 3000]], np.int16)
    assert core.volume.store_hu(v) is v  # int16 as it is: no copy
    np.testing.assert_array_equal(core.volume.store_hu(np.uint8([[3, 200]])), [[3, 200]])
    assert core.volume.store_hu(np.uint8([3])).dtype == np.int16
    empty = core.volume.store_hu(np.zeros((0, 4), np.uint16), 1, -1024)
    assert empty.dtype == np.int16 and empty.shape == (0, 4)


@pytest.mark.parametrize("values, intercept", [
    ([-32768, 0, 7], 1000),  # stored values down to int16's least
    ([32767, 0, 7], -1000),  # and up to its most
    ([0, 4095, 7], -1024),
])
def test_store_hu_rescales_in_place_in_int16(values, intercept):
    """Within int16 all the way, no int32 copy: the peak is about the output's size."""
    v = np.resize(np.array(values, np.int16), 2**20)
    tracemalloc.start()
    try:
        hu = core.volume.store_hu(v, 1, intercept)
        _now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert hu.dtype == np.int16 and hu[2] == 7 + intercept
    assert peak < 1.5 * v.nbytes  # measured 2 MiB, one int16 copy; int32 work takes 10


@pytest.mark.parametrize("dtype, values, slope, intercept, want", [
    (np.uint16, [40000, 40001], 1, -40000, [0, 1]),
    (np.int32, [-40000, -39999], 1, 40000, [0, 1]),
    (np.int16, [-11000, -5000], 3, 33000, [0, 18000]),
    (np.int16, [5000, 11000], -3, 33000, [18000, 0]),
    (np.int16, [5000, 11000], 3, -33000, [-18000, 0]),
    (np.int16, [-11000, -5000], -3, -33000, [0, -18000]),
])
def test_store_hu_intercept_beyond_int16(dtype, values, slope, intercept, want):
    """Stored values or their products past int16 go through int32: no int16 of an
    intercept beyond it (numpy 2 refuses that, numpy 1 warns)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hu = core.volume.store_hu(np.array(values, dtype), slope, intercept)
    assert hu.dtype == np.int16
    np.testing.assert_array_equal(hu, want)
