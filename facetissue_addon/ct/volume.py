"""CT volumes in one frame: Hounsfield units on a grid placed in DICOM patient space.

World coordinates are DICOM patient coordinates (LPS) in metres: +X patient
left, +Y posterior, +Z superior. Every reader converts its header to that frame
and keeps origin, direction and full HU precision.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceTissueError
from ..progress import Progress, Step

MM = 0.001  # metres per millimetre


# Processing holds the volume plus a few slabs of float32; refuse a volume
# whose int16 copy would not leave room for that.
WORKING_SET_FACTOR = 1.5


@dataclass
class Volume:
    """HU samples ``hu[a0, a1, a2]`` and the affine from array index to world metres.

    For DICOM the axes are (slice, row, column). ``index_to_world`` maps a
    homogeneous index column vector (a0, a1, a2, 1) to LPS metres.
    """

    hu: np.ndarray
    index_to_world: np.ndarray
    source: str
    description: str = ""
    notes: list[str] = field(default_factory=list)
    # What the header says of the values: True (Hounsfield units), False (not HU, e.g. a
    # cone-beam scan; the reason in ``calibration``), None (it does not say).
    calibrated: bool | None = None
    calibration: str = ""
    # The value padding pixels (PixelPaddingValue: outside a round field of view) were read
    # as; the histogram leaves it out, so AUTO levels never calibrate by the padding.
    padding_value: float | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.hu.shape)

    @property
    def spacing_mm(self) -> np.ndarray:
        return np.linalg.norm(self.index_to_world[:3, :3], axis=0) / MM

    def to_world(self, ijk: np.ndarray) -> np.ndarray:
        """Array-index coordinates (N, 3) to world metres (N, 3)."""
        a = self.index_to_world
        return ijk @ a[:3, :3].T + a[:3, 3]

    def summary(self) -> str:
        s = self.spacing_mm
        shape = "x".join(str(n) for n in self.shape[::-1])
        return (f"{self.description or os.path.basename(self.source)}: {shape} voxels, "
                f"{s[2]:.3g} x {s[1]:.3g} x {s[0]:.3g} mm, "
                f"HU {float(self.hu.min()):.0f}..{float(self.hu.max()):.0f}")


def available_memory() -> int | None:
    """Bytes the system can still give us, or None where it can't be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    if hasattr(os, "sysconf"):
        try:
            return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            pass
    return None


def fits_in_memory(shape, itemsize: int, limit: int | None = None) -> bool:
    need = int(np.prod(shape, dtype=np.int64)) * itemsize
    limit = available_memory() if limit is None else limit
    return limit is None or need * WORKING_SET_FACTOR <= limit


def check_fits_in_memory(shape, itemsize: int, source: str, limit: int | None = None,
                         hint: str = "Crop or downsample the scan first.") -> None:
    """Refuse, before allocating, a volume that would not fit while being processed."""
    need = int(np.prod(shape, dtype=np.int64)) * itemsize
    limit = available_memory() if limit is None else limit
    if limit is not None and need * WORKING_SET_FACTOR > limit:
        dims = "x".join(str(int(n)) for n in shape[::-1])
        raise FaceTissueError(
            f"{source}: the volume is too big for memory: {dims} voxels need "
            f"{need / 2**30:.2f} GiB ({need * WORKING_SET_FACTOR / 2**30:.2f} GiB while "
            "processing) "
            f"and only {limit / 2**30:.2f} GiB are available. {hint}")


# Coarser grids tried, in multiples of the finest spacing, when a scan is too big.
COARSER_STEPS = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 16.0)
MIN_COARSE_SAMPLES = 8  # a coarser grid keeps at least this many samples on each axis


@dataclass
class Grid:
    """How the slices read become the volume's slices, on a uniform and maybe coarser grid.

    Target slice j lies at ``lo[j] + frac[j]`` between two slices read (linear
    interpolation; ``frac`` is 0 where a slice read is exactly there). Output slice k
    is the mean of targets k*g .. k*g+g-1 and of ``rows`` x ``cols`` blocks in plane,
    so ``factors`` = (g, rows, cols); a remainder at the far edges is left out.
    """

    lo: np.ndarray
    hi: np.ndarray
    frac: np.ndarray
    size: tuple[int, int]  # rows, columns of a slice read
    factors: tuple[int, int, int] = (1, 1, 1)
    dtype: np.dtype = np.dtype(np.int16)

    @property
    def shape(self) -> tuple[int, int, int]:
        g, fr, fc = self.factors
        return len(self.lo) // g, self.size[0] // fr, self.size[1] // fc

    @property
    def coarse(self) -> bool:
        return self.factors != (1, 1, 1)

    def affine(self, fine: np.ndarray) -> np.ndarray:
        """The affine of the output grid from that of the uniform fine grid."""
        a = fine.copy()
        for axis, f in enumerate(self.factors):
            a[:3, axis] = fine[:3, axis] * f
            a[:3, 3] += fine[:3, axis] * (f - 1) / 2  # a block's centre
        return a


def uniform_targets(positions: np.ndarray, step: float):
    """Uniform slice positions from the first to the last, and each one's two neighbours."""
    n = int(round((positions[-1] - positions[0]) / step)) + 1
    target = positions[0] + step * np.arange(n)
    if n == len(positions) and np.allclose(np.diff(positions), step, rtol=0.01, atol=1e-3):
        idx = np.arange(n)
        return idx, idx, np.zeros(n)
    hi = np.clip(np.searchsorted(positions, target, side="right"), 1, len(positions) - 1)
    lo = hi - 1
    frac = (target - positions[lo]) / (positions[hi] - positions[lo])
    exact = frac <= 1e-9
    hi = np.where(exact, lo, hi)
    return lo, hi, np.where(exact, 0.0, np.clip(frac, 0.0, 1.0))


def coarse_factors(spacing_mm, voxel_size_mm: float) -> tuple[int, int, int]:
    """Integer block sizes per axis that come nearest to ``voxel_size_mm``, never below 1."""
    return tuple(max(1, int(round(voxel_size_mm / s))) for s in spacing_mm)


def plan_grid(grid: Grid, spacing_mm, voxel_size_mm: float, source: str,
              memory_limit: int | None, notes: list[str]) -> Grid:
    """Choose the grid's block factors: ``voxel_size_mm`` when given (> 0), else the
    finest grid that fits in memory (the scan's own when it fits)."""
    spacing_mm = np.asarray(spacing_mm, float)
    coarse_dtype = np.dtype(np.int16) if grid.dtype == np.int16 else np.dtype(np.float32)

    def sized(factors):
        dtype = grid.dtype if factors == (1, 1, 1) else coarse_dtype
        return Grid(grid.lo, grid.hi, grid.frac, grid.size, factors, dtype)

    native = sized((1, 1, 1))
    if voxel_size_mm > 0:
        out = sized(coarse_factors(spacing_mm, voxel_size_mm))
        check_fits_in_memory(out.shape, out.dtype.itemsize, source, memory_limit,
                             "Choose a coarser voxel size.")
        if out.coarse:
            notes.append(f"resampled to a {_size_text(spacing_mm, out.factors)} grid as asked "
                         f"(voxel size {voxel_size_mm:g} mm), block means while reading")
        else:
            notes.append(f"voxel size {voxel_size_mm:g} mm is not coarser than the scan's: "
                         "kept the scan's own grid")
        return out
    if fits_in_memory(native.shape, native.dtype.itemsize, memory_limit):
        return native
    for k in COARSER_STEPS[1:]:
        out = sized(coarse_factors(spacing_mm, k * spacing_mm.min()))
        if min(out.shape) < MIN_COARSE_SAMPLES:  # too coarse to be of use
            break
        if out.coarse and fits_in_memory(out.shape, out.dtype.itemsize, memory_limit):
            dims = "x".join(str(n) for n in native.shape[::-1])
            notes.append(f"the scan ({dims} voxels) is too big for memory: read at a coarser "
                         f"{_size_text(spacing_mm, out.factors)} grid (block means while "
                         "reading); pass a voxel size to choose another")
            return out
    check_fits_in_memory(native.shape, native.dtype.itemsize, source, memory_limit,
                         "Not even a grid 16 times coarser fits: crop the scan first.")
    return native  # not reached: the check above refused


def _size_text(spacing_mm, factors) -> str:
    s = np.asarray(spacing_mm) * factors  # slice, row, column
    return f"{s[2]:.3g} x {s[1]:.3g} x {s[0]:.3g} mm"


def _block_mean(a: np.ndarray, fr: int, fc: int) -> np.ndarray:
    rows, cols = a.shape[0] // fr * fr, a.shape[1] // fc * fc
    a = a[:rows, :cols]
    if fr == 1 and fc == 1:
        return a
    return a.reshape(rows // fr, fr, cols // fc, fc).mean(axis=(1, 3), dtype=np.float32)


def read_on_grid(grid: Grid, read, what: str = "CT slices") -> Step[np.ndarray]:
    """The output volume, reading each input slice once, in order (``read(i)`` gives
    slice i in HU): memory is the output and a few slices."""
    out = np.empty(grid.shape, grid.dtype)
    n_out = grid.shape[0]
    g, fr, fc = grid.factors
    if not grid.coarse and not grid.frac.any():
        for k in range(n_out):
            if k % 8 == 0:
                yield Progress(k / n_out, f"reading {what} ({k}/{n_out})")
            out[k] = read(int(grid.lo[k]))
        return out
    # Each input slice adds its weight to the output slices it takes part in.
    n_t = n_out * g
    lo, hi, frac = grid.lo[:n_t], grid.hi[:n_t], grid.frac[:n_t]
    last = np.where(frac > 0, hi, lo).reshape(n_out, g).max(axis=1)
    first = lo.reshape(n_out, g).min(axis=1)
    acc: dict[int, np.ndarray] = {}
    done = 0
    n_in = int(last[-1]) + 1
    for i in range(int(first[0]), n_in):
        if i % 8 == 0:
            yield Progress(i / n_in, f"reading {what} ({i}/{n_in})")
        w = np.where(lo == i, 1.0 - frac, 0.0) + np.where((hi == i) & (frac > 0), frac, 0.0)
        targets = np.flatnonzero(w > 0)
        if len(targets):
            plane = _block_mean(np.asarray(read(i)), fr, fc)
            for j in targets:
                k = int(j) // g
                weight = np.float32(w[j] / g)
                if k in acc:
                    acc[k] += plane * weight
                else:
                    acc[k] = plane * weight
        while done < n_out and last[done] <= i:
            a = acc.pop(done)
            out[done] = np.rint(a) if grid.dtype == np.int16 else a
            done += 1
    return out


def store_hu(values: np.ndarray, slope: float = 1.0, intercept: float = 0.0) -> np.ndarray:
    """Rescale to HU, in int16 when that is exact, float32 when it is not."""
    exact_int = (float(slope).is_integer() and float(intercept).is_integer()
                 and np.issubdtype(values.dtype, np.integer))
    if exact_int:
        lo = int(values.min()) * slope + intercept if values.size else 0
        hi = int(values.max()) * slope + intercept if values.size else 0
        lo, hi = min(lo, hi), max(lo, hi)
        if lo >= -32768 and hi <= 32767:
            if slope == 1 and intercept == 0:
                return values.astype(np.int16, copy=False)
            stored = (int(values.min()), int(values.max())) if values.size else (0, 0)
            if min(*stored, stored[0] * slope, stored[1] * slope) >= -32768 \
                    and max(*stored, stored[0] * slope, stored[1] * slope) <= 32767:
                # every step stays in int16's range, so it is done there, in place
                out = values.astype(np.int16)
                if slope != 1:
                    out *= np.int16(slope)
                if intercept != 0:
                    out += np.int16(intercept)
                return out
            # in int32 so the product cannot wrap before it is back in range
            return (values.astype(np.int32) * int(slope) + int(intercept)).astype(np.int16)
    return (values.astype(np.float32) * np.float32(slope) + np.float32(intercept)).astype(
        np.float32, copy=False)
