"""DICOM CT series: choose the series, order the slices by position, build the grid.

Slices are sorted by their position along the slice normal (never by file name
or InstanceNumber) and spaced by those positions (never by SliceThickness).
Missing or uneven slices are resampled onto a uniform grid, a gantry tilt is
kept exact as a sheared grid, and every such finding is said in the notes.
"""

from __future__ import annotations

import os
from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from .errors import FaceTissueError
from .progress import Progress, Step
from .volume import Volume, check_fits_in_memory, store_hu

CT_SOP_CLASSES = {
    "1.2.840.10008.5.1.4.1.1.2",  # CT Image Storage
    "1.2.840.10008.5.1.4.1.1.2.1",  # Enhanced CT Image Storage
}
HEADER_TAGS = [
    "SeriesInstanceUID", "SeriesDescription", "SeriesNumber", "Modality", "SOPClassUID",
    "ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
    "RescaleSlope", "RescaleIntercept", "BitsStored", "PixelRepresentation", "NumberOfFrames",
    "InstanceNumber", "ImageType",
]


@dataclass
class _Slice:
    path: str
    series: str
    description: str
    modality: str
    position: np.ndarray | None
    orientation: np.ndarray | None
    spacing: tuple[float, float] | None
    size: tuple[int, int]
    slope: float
    intercept: float
    bits_stored: int
    signed: bool
    frames: int


def _header(path: str):
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        return pydicom.dcmread(path, stop_before_pixels=True, specific_tags=HEADER_TAGS)
    except (InvalidDicomError, OSError, EOFError, ValueError, TypeError, KeyError):
        # Not a DICOM file (or not one we can parse): the folder may hold other files.
        return None


def _float_list(value, n: int):
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        return None
    return np.array(out) if len(out) == n and np.all(np.isfinite(out)) else None


def _to_slice(path: str, ds) -> _Slice | None:
    if "SeriesInstanceUID" not in ds:
        return None
    spacing = _float_list(ds.get("PixelSpacing"), 2)
    return _Slice(
        path=path,
        series=str(ds.SeriesInstanceUID),
        description=str(ds.get("SeriesDescription", "")).strip(),
        modality=str(ds.get("Modality", "")).strip().upper(),
        position=_float_list(ds.get("ImagePositionPatient"), 3),
        orientation=_float_list(ds.get("ImageOrientationPatient"), 6),
        spacing=None if spacing is None else (float(spacing[0]), float(spacing[1])),
        size=(int(ds.get("Rows", 0) or 0), int(ds.get("Columns", 0) or 0)),
        slope=float(ds.get("RescaleSlope", 1.0) or 1.0),
        intercept=float(ds.get("RescaleIntercept", 0.0) or 0.0),
        bits_stored=int(ds.get("BitsStored", 16) or 16),
        signed=int(ds.get("PixelRepresentation", 0) or 0) == 1,
        frames=int(ds.get("NumberOfFrames", 1) or 1),
    )


def _list_files(folder: str) -> list[str]:
    files = []
    for root, _dirs, names in os.walk(folder):
        for name in names:
            if name.upper() == "DICOMDIR" or name.startswith("."):
                continue
            files.append(os.path.join(root, name))
    files.sort()
    return files


def _describe(series: list[_Slice]) -> str:
    s = series[0]
    name = f"'{s.description}'" if s.description else s.series
    return f"{s.modality} series {name} ({len(series)} images)"


def scan_series(path: str) -> Step[tuple[list[_Slice], list[str]]]:
    """Find the CT series to import from a folder, or from one file of it."""
    folder = path if os.path.isdir(path) else os.path.dirname(path)
    chosen_file = None if os.path.isdir(path) else path
    files = _list_files(folder)
    if not files:
        raise FaceTissueError(f"{folder}: the folder is empty")
    if chosen_file is not None:
        ds = _header(chosen_file)
        if ds is None:
            raise FaceTissueError(f"{chosen_file}: not a DICOM file (and not .nrrd, .nii or .tif)")
        first = _to_slice(chosen_file, ds)
        if first is None:
            raise FaceTissueError(f"{chosen_file}: a DICOM file without a series (no image)")
        if first.modality != "CT":
            raise FaceTissueError(
                f"{chosen_file}: the image is {first.modality or 'of no modality'}, not CT; "
                "Face Tissue needs Hounsfield units from a CT scan")
    by_series: dict[str, list[_Slice]] = defaultdict(list)
    skipped = 0
    for n, f in enumerate(files):
        if n % 32 == 0:
            yield Progress(0.1 * n / len(files), f"reading DICOM headers ({n}/{len(files)})")
        ds = _header(f)
        s = None if ds is None else _to_slice(f, ds)
        if s is None:
            skipped += 1
            continue
        by_series[s.series].append(s)
    notes = []
    if skipped:
        notes.append(f"{skipped} file(s) in the folder are not DICOM images and were ignored")
    if not by_series:
        raise FaceTissueError(f"{folder}: no DICOM images in the folder ({len(files)} files)")
    ct = {uid: s for uid, s in by_series.items() if s[0].modality == "CT"}
    if not ct:
        found = ", ".join(_describe(s) for s in by_series.values())
        raise FaceTissueError(f"{folder}: no CT series in the folder (found {found})")
    if chosen_file is not None:
        series = by_series[first.series]
        notes.append(f"series chosen by the file picked: {_describe(series)}")
    else:
        series = max(ct.values(), key=len)
        if len(by_series) > 1:
            others = ", ".join(_describe(s) for s in by_series.values() if s is not series)
            notes.append(f"the folder holds {len(by_series)} series; imported the largest CT "
                         f"series, {_describe(series)} (also present: {others})")
        else:
            notes.append(f"imported {_describe(series)}")
    return series, notes


def _geometry(series: list[_Slice], notes: list[str]):
    """Keep one consistent stack; return it sorted, its slice positions along the normal, affine."""
    first = series[0]
    where = os.path.dirname(first.path)
    if any(s.frames > 1 for s in series):
        raise FaceTissueError(f"{where}: multi-frame (enhanced) CT files are not supported; "
                              "export the series as single-frame images")
    usable = [s for s in series if s.position is not None and s.orientation is not None
              and s.spacing is not None and min(s.size) > 0]
    if len(usable) < len(series):
        notes.append(f"{len(series) - len(usable)} image(s) without position, orientation or "
                     "pixel spacing were left out")
    if len(usable) < 2:
        raise FaceTissueError(f"{where}: the CT series has {len(usable)} usable slice(s); "
                              "a volume needs at least 2")
    key = lambda s: (s.size, tuple(np.round(s.orientation, 4)), tuple(np.round(s.spacing, 4)))  # noqa: E731
    groups = Counter(key(s) for s in usable)
    main, count = groups.most_common(1)[0]
    if len(groups) > 1:
        other = [f"{n} of {k[0][1]}x{k[0][0]}" for k, n in groups.items() if k != main]
        notes.append(f"mixed image sizes or orientations in the series: kept the {count} slices "
                     f"of {main[0][1]}x{main[0][0]}, left out {', '.join(other)}")
    stack = [s for s in usable if key(s) == main]
    row_dir, col_dir = stack[0].orientation[:3], stack[0].orientation[3:]
    normal = np.cross(row_dir, col_dir)
    if np.linalg.norm(normal) < 0.5:
        raise FaceTissueError(f"{where}: ImageOrientationPatient {stack[0].orientation.tolist()} "
                              "is not two perpendicular directions")
    normal /= np.linalg.norm(normal)
    proj = np.array([s.position @ normal for s in stack])
    order = np.argsort(proj, kind="stable")
    stack = [stack[i] for i in order]
    proj = proj[order]
    keep = np.concatenate([[True], np.diff(proj) > 1e-3])
    if not keep.all():
        notes.append(f"{int((~keep).sum())} slice(s) at a duplicate position were left out")
        stack = [s for s, k in zip(stack, keep) if k]
        proj = proj[keep]
    if len(stack) < 2:
        raise FaceTissueError(f"{where}: all slices of the CT series are at one position")
    pos = np.array([s.position for s in stack])
    # Positions as a line: p = p0 + (proj - proj0) * w, with w . normal = 1.
    t = proj - proj[0]
    w = np.linalg.lstsq(t[:, None], pos - pos[0], rcond=None)[0][0]
    off_line = np.abs(pos - pos[0] - t[:, None] * w).max()
    if off_line > 0.1:
        raise FaceTissueError(f"{where}: the slice positions do not lie on a line "
                              f"(off by up to {off_line:.2f} mm); cannot build a volume")
    tilt = np.degrees(np.arccos(np.clip(1.0 / np.linalg.norm(w), -1.0, 1.0)))
    if tilt > 0.01:
        notes.append(f"gantry tilt of {tilt:.2f} degrees: kept exact as a sheared voxel grid")
    d = np.diff(proj)
    step = float(np.median(d))
    uneven = np.abs(d - step) > 0.01 * step + 1e-3
    if uneven.any():
        gaps = np.round(d / step).astype(int)
        missing = int(np.sum(np.maximum(gaps - 1, 0)[uneven]))
        desc = (f"{missing} missing slice(s)" if missing else "uneven slice spacing")
        notes.append(f"{desc} (spacing {d.min():.3g} to {d.max():.3g} mm, median {step:.3g} mm): "
                     f"resampled onto a uniform {step:.3g} mm grid by linear interpolation")
    rs, cs = stack[0].spacing  # PixelSpacing: between rows, between columns
    affine = np.eye(4)
    affine[:3, 0] = w * step * 1e-3
    affine[:3, 1] = col_dir * rs * 1e-3
    affine[:3, 2] = row_dir * cs * 1e-3
    affine[:3, 3] = pos[0] * 1e-3
    return stack, proj, affine


def _pixel_dtype(stack: list[_Slice]) -> np.dtype:
    """int16 when every slice's rescale maps its stored range exactly into int16."""
    for s in stack:
        if not (float(s.slope).is_integer() and float(s.intercept).is_integer()):
            return np.dtype(np.float32)
        bits = min(max(s.bits_stored, 1), 16)
        lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if s.signed else (0, 2**bits - 1)
        a, b = sorted((lo * s.slope + s.intercept, hi * s.slope + s.intercept))
        if a < -32768 or b > 32767:
            return np.dtype(np.float32)
    return np.dtype(np.int16)


def _read_pixels(s: _Slice) -> np.ndarray:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(s.path)
    except (InvalidDicomError, OSError, EOFError, ValueError) as e:
        raise FaceTissueError(f"{s.path}: corrupt DICOM file ({e})") from e
    meta = getattr(ds, "file_meta", None)
    ts = None if meta is None else meta.get("TransferSyntaxUID")
    if ts is not None and ts.is_compressed:
        from pydicom.pixels import get_decoder

        try:
            available = get_decoder(ts).is_available
        except NotImplementedError:
            available = False
        if not available:
            raise FaceTissueError(
                f"{s.path}: compressed with {ts.name} ({ts}), which Face Tissue cannot decode; "
                "decompress the series first (for example `gdcmconv --raw` or `dcmdjpeg`)")
    if "PixelData" not in ds:
        raise FaceTissueError(f"{s.path}: the image has no pixel data")
    try:
        arr = ds.pixel_array
    except (ValueError, EOFError, OSError, RuntimeError, NotImplementedError, AttributeError) as e:
        raise FaceTissueError(f"{s.path}: corrupt or truncated pixel data ({e})") from e
    if arr.shape != s.size:
        raise FaceTissueError(f"{s.path}: pixel data is {arr.shape}, the header says {s.size}")
    return arr


def read_dicom_series(path: str, memory_limit: int | None = None) -> Step[Volume]:
    series, notes = yield from scan_series(path)
    stack, proj, affine = _geometry(series, notes)
    rows, cols = stack[0].size
    step = float(np.median(np.diff(proj)))
    n_out = int(round((proj[-1] - proj[0]) / step)) + 1
    uniform = n_out == len(stack) and np.allclose(np.diff(proj), step, rtol=0.01, atol=1e-3)
    dtype = _pixel_dtype(stack)
    check_fits_in_memory((len(stack) + (0 if uniform else n_out), rows, cols), dtype.itemsize,
                         os.path.dirname(stack[0].path), memory_limit)
    hu = np.empty((len(stack), rows, cols), dtype=dtype)
    for k, s in enumerate(stack):
        if k % 8 == 0:
            yield Progress(0.1 + 0.9 * k / len(stack), f"reading CT slices ({k}/{len(stack)})")
        hu[k] = store_hu(_read_pixels(s), s.slope, s.intercept)
    if not uniform:
        target = proj[0] + step * np.arange(n_out)
        hi = np.clip(np.searchsorted(proj, target, side="right"), 1, len(proj) - 1)
        lo = hi - 1
        f = ((target - proj[lo]) / (proj[hi] - proj[lo])).astype(np.float32)
        out = np.empty((n_out, rows, cols), dtype=np.float32)
        for k in range(n_out):
            out[k] = hu[lo[k]] * (1 - f[k]) + hu[hi[k]] * f[k]
        hu = out
    first = stack[0]
    desc = first.description or "CT"
    return Volume(hu, affine, os.path.dirname(first.path), desc, notes)
