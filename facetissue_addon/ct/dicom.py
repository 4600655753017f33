"""DICOM CT: find the series (a folder, one file, a DICOMDIR), place every frame, decode.

Images are single-frame files or the frames of a multi-frame (enhanced) file, each
placed by its own position: frames from the per-frame Plane Position (Patient), the
shared or per-frame Pixel Measures, Plane Orientation and Pixel Value Transformation.
Slices are sorted by their position along the slice normal (never by file name or
InstanceNumber) and spaced by those positions (never by SliceThickness). Missing or
uneven slices are resampled onto a uniform grid, a gantry tilt is kept exact as a
sheared grid, and every such finding is said in the notes.

Compressed pixel data is decoded by pydicom's plugins (pylibjpeg with libjpeg,
openjpeg and rle, and Pillow, all bundled). Each compressed frame is checked before it
is decoded: libjpeg decodes a JPEG-LS stream cut short without a word, so a frame must
end with its end-of-image marker and decode to its full size.
"""

from __future__ import annotations

import os
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceTissueError
from ..progress import Progress, Step, scaled
from .volume import Grid, Volume, plan_grid, read_on_grid, store_hu, uniform_targets

CT_SOP_CLASSES = {
    "1.2.840.10008.5.1.4.1.1.2",  # CT Image Storage
    "1.2.840.10008.5.1.4.1.1.2.1",  # Enhanced CT Image Storage
    "1.2.840.10008.5.1.4.1.1.2.2",  # Legacy Converted Enhanced CT Image Storage
}
HEADER_TAGS = [
    "SeriesInstanceUID", "SeriesDescription", "SeriesNumber", "Modality", "SOPClassUID",
    "ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
    "RescaleSlope", "RescaleIntercept", "RescaleType", "BitsStored", "BitsAllocated",
    "PixelRepresentation", "NumberOfFrames", "InstanceNumber", "ImageType", "SliceThickness",
    "ConvolutionKernel", "Manufacturer", "ManufacturerModelName", "SamplesPerPixel",
    "PhotometricInterpretation", "SharedFunctionalGroupsSequence",
    "PerFrameFunctionalGroupsSequence", "PixelPaddingValue", "PixelPaddingRangeLimit",
]
# Padding (the outside of a round field of view) reads as air, or the lowest value the
# stored bits allow where that is above air; the histogram leaves that value out.
PADDING_HU = -1024.0
# Words in the manufacturer, model, description or image type of cone-beam scanners,
# whose grey values are not calibrated Hounsfield units.
CONE_BEAM_WORDS = (
    "CBCT", "CONE BEAM", "CONE-BEAM", "CONEBEAM", "PLANMECA", "CARESTREAM", "SIRONA",
    "DENTSPLY", "VATECH", "MORITA", "NEWTOM", "CEFLA", "KAVO", "IMAGING SCIENCES", "I-CAT",
    "SOREDEX", "MYRAY", "ACTEON", "XORAN", "CURVEBEAM", "PREXION", "INSTRUMENTARIUM",
    "ASAHI", "OWANDY", "ORTHOPANTOMOGRAPH",
)
# whole words only: a short name can hide inside a longer word of a description
_CONE_BEAM = re.compile(r"\b(" + "|".join(re.escape(w) for w in CONE_BEAM_WORDS) + r")\b")
JPEG_FAMILY = {
    "1.2.840.10008.1.2.4.50", "1.2.840.10008.1.2.4.51", "1.2.840.10008.1.2.4.57",
    "1.2.840.10008.1.2.4.70", "1.2.840.10008.1.2.4.80", "1.2.840.10008.1.2.4.81",
}
JPEG_2000_FAMILY = {
    "1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.4.91", "1.2.840.10008.1.2.4.92",
    "1.2.840.10008.1.2.4.93", "1.2.840.10008.1.2.4.201", "1.2.840.10008.1.2.4.202",
    "1.2.840.10008.1.2.4.203",
}
RLE = "1.2.840.10008.1.2.5"
IMPLICIT_LITTLE = "1.2.840.10008.1.2"
EXPLICIT_LITTLE = "1.2.840.10008.1.2.1"
DEFLATED = "1.2.840.10008.1.2.1.99"


@dataclass
class _Image:
    """One frame to place: a single-frame file, or frame ``frame`` of a multi-frame file."""

    path: str
    frame: int
    frames: int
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
    samples: int = 1
    thickness: float | None = None
    kernel: str = ""
    stack: str = ""
    rescale_type: str = ""
    maker: str = ""  # manufacturer, model, image type: what says "cone beam"
    padding: tuple[float, float] | None = None  # stored values, PixelPaddingValue (to limit)
    # (file offset, dtype) of uncompressed little-endian pixels, found by the header pass:
    # read straight from the file, with no second parse of the header
    native: tuple[int, str] | None = None

    @property
    def name(self) -> str:
        base = os.path.basename(self.path)
        return base if self.frames == 1 else f"{base} frame {self.frame + 1}"


@dataclass
class SeriesInfo:
    """What the series picker shows of one series."""

    uid: str
    description: str
    modality: str
    images: int
    size: tuple[int, int]  # rows, columns (the most common)
    spacing: tuple[float, float] | None  # between rows, between columns (mm)
    slice_spacing: float | None  # median distance between slice positions (mm)
    thickness: float | None
    kernel: str
    files: int

    @property
    def is_ct(self) -> bool:
        return self.modality == "CT"

    def label(self) -> str:
        name = self.description or "(no description)"
        return f"{name}: {self.images} images, {self.dimensions()}"

    def dimensions(self) -> str:
        return f"{self.size[1]}x{self.size[0]}x{self.images}"

    def details(self) -> str:
        parts = [self.dimensions()]
        if self.spacing is not None:
            parts.append(f"{self.spacing[1]:.3g} x {self.spacing[0]:.3g} mm pixels")
        if self.slice_spacing is not None:
            parts.append(f"{self.slice_spacing:.3g} mm apart")
        if self.thickness is not None:
            parts.append(f"{self.thickness:.3g} mm thick")
        if self.kernel:
            parts.append(f"kernel {self.kernel}")
        return ", ".join(parts)


@dataclass
class _Header:
    ds: object  # pydicom Dataset: the header tags only
    pixels_at: int  # file offset where reading stopped: the Pixel Data element, if any
    pixels_head: bytes  # the 12 bytes there: that element's tag, VR and length


def _header(path: str) -> _Header | None:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        with open(path, "rb") as fh:
            # pydicom stops at Pixel Data and leaves the file there: its offset is kept so
            # that native pixels are read without a second parse
            ds = pydicom.dcmread(fh, stop_before_pixels=True, specific_tags=HEADER_TAGS)
            at = fh.tell()
            return _Header(ds, at, fh.read(12))
    except (InvalidDicomError, OSError, EOFError, ValueError, TypeError, KeyError,
            AttributeError):
        # Not a DICOM file (or not one we can parse): the folder may hold other files.
        return None


def _float_list(value, n: int):
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        return None
    return np.array(out) if len(out) == n and np.all(np.isfinite(out)) else None


def _number(value, default=None):
    if not isinstance(value, str | bytes) and hasattr(value, "__getitem__"):
        value = value[0] if len(value) else None  # a multi-valued element: its first
    try:
        out = float(value)
    except (TypeError, ValueError):
        return default
    return out if np.isfinite(out) else default


def _text(value) -> str:
    if value is None:
        return ""
    if not isinstance(value, str) and hasattr(value, "__iter__"):
        return "\\".join(str(v) for v in value).strip()
    return str(value).strip()


def _group_item(group, sequence: str):
    """The first item of a functional group's sequence, or None."""
    if group is None or sequence not in group:
        return None
    seq = group[sequence].value
    return seq[0] if len(seq) else None


def _native(header: _Header, frames: int, size: tuple[int, int],
            samples: int) -> tuple[int, str] | None:
    """Where a single-frame, uncompressed, little-endian, one-sample image's pixels lie,
    read from the Pixel Data element's own header; None for anything else."""
    ds = header.ds
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "") or "")
    bits = int(_number(ds.get("BitsAllocated"), 0) or 0)
    if ts not in (IMPLICIT_LITTLE, EXPLICIT_LITTLE) or frames != 1 or samples != 1 \
            or bits not in (8, 16):
        return None
    head = header.pixels_head
    if len(head) < 8 or head[:4] != b"\xe0\x7f\x10\x00":  # (7FE0,0010) little-endian
        return None
    if ts == IMPLICIT_LITTLE:
        length, start = int.from_bytes(head[4:8], "little"), 8
    elif len(head) == 12 and head[4:6] in (b"OW", b"OB"):
        length, start = int.from_bytes(head[8:12], "little"), 12
    else:
        return None
    nbytes = size[0] * size[1] * bits // 8
    if length not in (nbytes, nbytes + nbytes % 2):  # undefined length is 0xFFFFFFFF
        return None
    signed = int(ds.get("PixelRepresentation", 0) or 0) == 1
    return header.pixels_at + start, ("<i" if signed else "<u") + str(bits // 8)


def _images(path: str, header: _Header) -> list[_Image]:
    """The frames a file holds (one for a single-frame image), or none."""
    ds = header.ds
    if "SeriesInstanceUID" not in ds:
        return []
    frames = int(_number(ds.get("NumberOfFrames"), 1) or 1)
    shared_seq = ds.get("SharedFunctionalGroupsSequence")
    shared = shared_seq[0] if shared_seq else None
    per = ds.get("PerFrameFunctionalGroupsSequence")
    per = list(per) if per is not None and len(per) == frames else None

    def value(i, sequence, keyword):
        """Per-frame functional group first, then the shared one, then the top level."""
        for group in ((per[i] if per else None), shared):
            item = _group_item(group, sequence)
            if item is not None and keyword in item:
                return item.get(keyword)
        return ds.get(keyword)

    pad = _number(ds.get("PixelPaddingValue"))
    limit = _number(ds.get("PixelPaddingRangeLimit"), pad)
    common = dict(
        padding=None if pad is None else (min(pad, limit), max(pad, limit)),
        path=path, frames=frames, series=str(ds.SeriesInstanceUID),
        description=str(ds.get("SeriesDescription", "")).strip(),
        modality=str(ds.get("Modality", "")).strip().upper(),
        size=(int(ds.get("Rows", 0) or 0), int(ds.get("Columns", 0) or 0)),
        bits_stored=int(ds.get("BitsStored", 16) or 16),
        signed=int(ds.get("PixelRepresentation", 0) or 0) == 1,
        samples=int(ds.get("SamplesPerPixel", 1) or 1),
        kernel=_text(ds.get("ConvolutionKernel")),
        maker=" ".join(_text(ds.get(k)) for k in ("Manufacturer", "ManufacturerModelName",
                                                  "ImageType", "SeriesDescription")).upper(),
    )
    common["native"] = _native(header, frames, common["size"], common["samples"])
    out = []
    for i in range(frames):
        spacing = _float_list(value(i, "PixelMeasuresSequence", "PixelSpacing"), 2)
        stack = _group_item(per[i] if per else None, "FrameContentSequence")
        # Only per-frame positions place the frames of a multi-frame file: a shared or
        # top-level one would put every frame at one place.
        item = _group_item(per[i] if per else None, "PlanePositionSequence")
        if item is not None:
            position = _float_list(item.get("ImagePositionPatient"), 3)
        else:
            position = _float_list(ds.get("ImagePositionPatient"), 3) if frames == 1 else None
        out.append(_Image(
            frame=i,
            position=position,
            orientation=_float_list(
                value(i, "PlaneOrientationSequence", "ImageOrientationPatient"), 6),
            spacing=None if spacing is None else (float(spacing[0]), float(spacing[1])),
            slope=_number(value(i, "PixelValueTransformationSequence", "RescaleSlope"),
                          1.0) or 1.0,
            intercept=_number(value(i, "PixelValueTransformationSequence",
                                    "RescaleIntercept"), 0.0),
            rescale_type=_text(value(i, "PixelValueTransformationSequence",
                                     "RescaleType")).upper(),
            thickness=_number(value(i, "PixelMeasuresSequence", "SliceThickness")),
            stack=str(stack.get("StackID", "")) if stack is not None else "",
            **common))
    return out


def _list_files(folder: str) -> list[str]:
    files = []
    for root, _dirs, names in os.walk(folder):
        for name in names:
            if name.upper() == "DICOMDIR" or name.startswith("."):
                continue
            files.append(os.path.join(root, name))
    files.sort()
    return files


def find_dicomdir(path: str) -> str | None:
    """The DICOMDIR that ``path`` names or that sits at the top of the folder ``path``."""
    if os.path.isdir(path):
        for name in ("DICOMDIR", "dicomdir"):
            if os.path.isfile(os.path.join(path, name)):
                return os.path.join(path, name)
        return None
    return path if os.path.basename(path).upper() == "DICOMDIR" else None


# A folder is read for series only when it looks like DICOM: a DICOMDIR, or a DICOM file
# among its first entries (browsing a home folder must not walk it all).
PROBE_FILES = 16
PROBE_FOLDERS = 8


def looks_like_dicom(folder: str) -> bool:
    """A DICOMDIR, or a file with the DICOM preamble among the first few files of the
    folder or of its first subfolders (a series per subfolder is common)."""
    if find_dicomdir(folder) is not None:
        return True
    probed = 0
    for depth, (root, dirs, names) in enumerate(os.walk(folder)):
        dirs.sort()
        del dirs[4:]  # the first subfolders only
        for name in sorted(names)[:PROBE_FILES]:
            if name.startswith("."):
                continue
            probed += 1
            try:
                with open(os.path.join(root, name), "rb") as f:
                    f.seek(128)
                    if f.read(4) == b"DICM":
                        return True
            except OSError:
                pass
        if probed >= PROBE_FILES or depth >= PROBE_FOLDERS:
            break
    return False


def _dicomdir_files(dicomdir: str) -> tuple[list[str], dict[str, list[str]]]:
    """The files a DICOMDIR references that exist, and the missing ones by series.

    Read from its directory records in order (a SERIES record, then its images), not
    through pydicom's FileSet, which drops the records of missing files without a word.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(dicomdir)
        records = ds.DirectoryRecordSequence
    except (InvalidDicomError, OSError, EOFError, ValueError, TypeError, KeyError,
            AttributeError) as e:
        raise FaceTissueError(f"{dicomdir}: not a readable DICOMDIR ({e})") from e
    root = os.path.dirname(dicomdir)
    files, missing = [], defaultdict(list)
    series = ""
    for rec in records:
        if str(rec.get("DirectoryRecordType", "")).upper() == "SERIES":
            series = str(rec.get("SeriesInstanceUID", ""))
        file_id = rec.get("ReferencedFileID")
        if file_id is None:
            continue
        parts = [file_id] if isinstance(file_id, str) else list(file_id)
        p = os.path.join(root, *parts)
        if not os.path.isfile(p) and os.path.isfile(os.path.join(root, *(s.lower()
                                                                          for s in parts))):
            p = os.path.join(root, *(s.lower() for s in parts))  # a disc copied lower-case
        if os.path.isfile(p):
            files.append(p)
        else:
            missing[series].append(p)
    return sorted(files), missing


def _describe(series: list[_Image]) -> str:
    s = series[0]
    name = f"'{s.description}'" if s.description else s.series
    return f"{s.modality} series {name} ({len(series)} images)"


@dataclass
class _Found:
    """Every series found at a path, and what was noticed on the way."""

    where: str
    by_series: dict[str, list[_Image]]
    notes: list[str] = field(default_factory=list)
    chosen_file: str | None = None
    first: _Image | None = None
    missing: dict[str, list[str]] = field(default_factory=dict)
    dicomdir: str | None = None


def _find(path: str) -> Step[_Found]:
    dicomdir = find_dicomdir(path)
    missing: dict[str, list[str]] = {}
    chosen_file = None
    if dicomdir is not None:
        where = dicomdir
        files, missing = _dicomdir_files(dicomdir)
        n_missing = sum(len(v) for v in missing.values())
        if not files:
            first = next((p for v in missing.values() for p in v), "")
            raise FaceTissueError(
                f"{dicomdir}: none of the {n_missing} files the DICOMDIR lists is on the disc "
                f"(the first: {first}); copy the whole folder the DICOMDIR is in")
    else:
        folder = path if os.path.isdir(path) else os.path.dirname(path)
        where = folder
        chosen_file = None if os.path.isdir(path) else path
        files = _list_files(folder)
        if not files:
            raise FaceTissueError(f"{folder}: the folder is empty")
    first = None
    if chosen_file is not None:
        header = _header(chosen_file)
        if header is None:
            raise FaceTissueError(f"{chosen_file}: not a DICOM file (and not .nrrd, .nii or .tif)")
        images = _images(chosen_file, header)
        if not images:
            raise FaceTissueError(f"{chosen_file}: a DICOM file without a series (no image)")
        first = images[0]
        if first.modality != "CT":
            raise FaceTissueError(
                f"{chosen_file}: the image is {first.modality or 'of no modality'}, not CT; "
                "Face Tissue needs Hounsfield units from a CT scan")
    by_series: dict[str, list[_Image]] = defaultdict(list)
    skipped = 0
    for n, f in enumerate(files):
        if n % 32 == 0:
            yield Progress(0.1 * n / len(files), f"reading DICOM headers ({n}/{len(files)})")
        header = _header(f)
        images = [] if header is None else _images(f, header)
        if not images:
            skipped += 1
            continue
        by_series[images[0].series].extend(images)
    found = _Found(where, dict(by_series), [], chosen_file, first, missing, dicomdir)
    if skipped:
        found.notes.append(f"{skipped} file(s) in the {'DICOMDIR' if dicomdir else 'folder'} "
                           "are not DICOM images and were ignored")
    if not by_series:
        raise FaceTissueError(f"{where}: no DICOM images in the "
                              f"{'DICOMDIR' if dicomdir else 'folder'} ({len(files)} files)")
    return found


def _slice_spacing(images: list[_Image]) -> float | None:
    placed = [s for s in images if s.position is not None and s.orientation is not None]
    if len(placed) < 2:
        return None
    normal = np.cross(placed[0].orientation[:3], placed[0].orientation[3:])
    d = np.diff(np.unique(np.round([s.position @ normal for s in placed], 3)))
    return float(np.median(d)) if len(d) else None


def _info(images: list[_Image]) -> SeriesInfo:
    s = images[0]
    size = Counter(i.size for i in images).most_common(1)[0][0]
    thick = [i.thickness for i in images if i.thickness is not None]
    return SeriesInfo(s.series, s.description, s.modality, len(images), size, s.spacing,
                      _slice_spacing(images), float(np.median(thick)) if thick else None,
                      s.kernel, len({i.path for i in images}))


def list_series(path: str) -> Step[list[SeriesInfo]]:
    """Every series at ``path`` (a folder, one of its files, a DICOMDIR), the largest
    CT series first, then the other CT series, then the rest."""
    found = yield from _find(path)
    infos = [_info(v) for v in found.by_series.values()]
    infos.sort(key=lambda i: (not i.is_ct, -i.images, i.description))
    return infos


def _choose(found: _Found, series_uid: str) -> tuple[list[_Image], list[str]]:
    by_series, notes, where = found.by_series, list(found.notes), found.where
    ct = {uid: s for uid, s in by_series.items() if s[0].modality == "CT"}
    if series_uid:
        if series_uid not in by_series:
            listed = "; ".join(f"{uid} ({_describe(s)})" for uid, s in by_series.items())
            raise FaceTissueError(f"{where}: no series {series_uid} here (the series are: "
                                  f"{listed})")
        series = by_series[series_uid]
        if series[0].modality != "CT":
            raise FaceTissueError(f"{where}: series {series_uid} is {_describe(series)}, not "
                                  "CT; Face Tissue needs Hounsfield units from a CT scan")
        notes.append(f"imported the series asked for, {_describe(series)} "
                     f"(UID {series_uid})")
    elif not ct:
        found_ = ", ".join(_describe(s) for s in by_series.values())
        raise FaceTissueError(f"{where}: no CT series in the "
                              f"{'DICOMDIR' if found.dicomdir else 'folder'} (found {found_})")
    elif found.chosen_file is not None:
        series = by_series[found.first.series]
        notes.append(f"series chosen by the file picked: {_describe(series)} "
                     f"(UID {series[0].series})")
    else:
        series = max(ct.values(), key=len)
        if len(by_series) > 1:
            others = ", ".join(_describe(s) for s in by_series.values() if s is not series)
            notes.append(f"the {'DICOMDIR' if found.dicomdir else 'folder'} holds "
                         f"{len(by_series)} series; imported the largest CT series, "
                         f"{_describe(series)} (UID {series[0].series}; also present: "
                         f"{others}); choose another in the series picker or with series_uid")
        else:
            notes.append(f"imported {_describe(series)} (UID {series[0].series})")
    lost = found.missing.get(series[0].series, [])
    if lost:
        raise FaceTissueError(
            f"{found.dicomdir}: {len(lost)} file(s) of the series that the DICOMDIR lists are "
            f"not on the disc (the first: {lost[0]}); copy the whole folder the DICOMDIR is in")
    others = sum(len(v) for k, v in found.missing.items() if k != series[0].series)
    if others:
        notes.append(f"the DICOMDIR lists {others} file(s) of other series that are not on "
                     "the disc")
    return series, notes


def _on_a_line(pos: np.ndarray, t: np.ndarray):
    """Positions as p = p0 + t * w, with w . normal = 1; and how far off that line they are."""
    w = np.linalg.lstsq(t[:, None], pos - pos[0], rcond=None)[0][0]
    return w, float(np.abs(pos - pos[0] - t[:, None] * w).max())


def _split_stacks(stack: list[_Image], normal: np.ndarray, notes: list[str], where: str):
    """Slices in one orientation but not on one line: several stacks side by side (as an
    enhanced file may hold). Keep the largest, placed by its in-plane offset."""
    pos = np.array([s.position for s in stack])
    offset = pos - np.outer(pos @ normal, normal)
    keys = [tuple(np.round(o, 0)) for o in offset]
    groups = Counter(keys)
    if len(groups) < 2:
        return stack
    main, count = groups.most_common(1)[0]
    kept = [s for s, k in zip(stack, keys) if k == main]
    notes.append(f"the images lie in {len(groups)} stacks side by side: kept the largest "
                 f"({count} slices), left out {len(stack) - count}")
    return kept


def _geometry(series: list[_Image], notes: list[str]):
    """Keep one consistent stack; return it sorted, its slice positions along the normal, affine."""
    first = series[0]
    where = os.path.dirname(first.path)
    unplaced = Counter(s.path for s in series if s.frames > 1 and s.position is None)
    for path, n in unplaced.items():
        frames = next(s.frames for s in series if s.path == path)
        if n == frames:
            raise FaceTissueError(
                f"{path}: a multi-frame file ({frames} frames) without per-frame positions "
                "(Plane Position (Patient) in the Per-frame Functional Groups): its frames "
                "cannot be placed")
    usable = [s for s in series if s.position is not None and s.orientation is not None
              and s.spacing is not None and min(s.size) > 0]
    if len(usable) < len(series):
        notes.append(f"{len(series) - len(usable)} image(s) without position, orientation or "
                     "pixel spacing were left out")
    if len(usable) < 2:
        raise FaceTissueError(f"{where}: the CT series has {len(usable)} usable slice(s); "
                              "a volume needs at least 2")
    key = lambda s: (s.size, tuple(np.round(s.orientation, 4)),  # noqa: E731
                     tuple(np.round(s.spacing, 4)), s.stack)
    groups = Counter(key(s) for s in usable)
    main, count = groups.most_common(1)[0]
    if len(groups) > 1:
        other = [f"{n} of {k[0][1]}x{k[0][0]}" + (f" (stack {k[3]})" if k[3] else "")
                 for k, n in groups.items() if k != main]
        notes.append(f"mixed image sizes, orientations or stacks in the series: kept the "
                     f"{count} slices of {main[0][1]}x{main[0][0]}"
                     + (f" (stack {main[3]})" if main[3] else "")
                     + f", left out {', '.join(other)}")
    stack = [s for s in usable if key(s) == main]
    row_dir, col_dir = stack[0].orientation[:3], stack[0].orientation[3:]
    normal = np.cross(row_dir, col_dir)
    if np.linalg.norm(normal) < 0.5:
        raise FaceTissueError(f"{where}: ImageOrientationPatient {stack[0].orientation.tolist()} "
                              "is not two perpendicular directions")
    normal /= np.linalg.norm(normal)

    def sorted_stack(stack):
        proj = np.array([s.position @ normal for s in stack])
        order = np.argsort(proj, kind="stable")
        return [stack[i] for i in order], proj[order]

    stack, proj = sorted_stack(stack)
    pos = np.array([s.position for s in stack])
    _w, off_line = _on_a_line(pos, proj - proj[0])
    if off_line > 0.1:
        stack, proj = sorted_stack(_split_stacks(stack, normal, notes, where))
    keep = np.concatenate([[True], np.diff(proj) > 1e-3])
    if not keep.all():
        notes.append(f"{int((~keep).sum())} slice(s) at a duplicate position were left out")
        stack = [s for s, k in zip(stack, keep) if k]
        proj = proj[keep]
    if len(stack) < 2:
        raise FaceTissueError(f"{where}: all slices of the CT series are at one position")
    pos = np.array([s.position for s in stack])
    t = proj - proj[0]
    w, off_line = _on_a_line(pos, t)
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


def _pixel_dtype(stack: list[_Image]) -> np.dtype:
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


# -- pixel data -------------------------------------------------------------------------------

def _decoder(ts, path: str):
    """pydicom's decoder for the transfer syntax, or a clear error naming it."""
    from pydicom.pixels import get_decoder

    try:
        decoder = get_decoder(ts)
    except NotImplementedError:
        decoder = None
    if decoder is None or not decoder.is_available:
        missing = "" if decoder is None else "; ".join(decoder.missing_dependencies)
        raise FaceTissueError(
            f"{path}: compressed with {ts.name} ({ts}), which Face Tissue cannot decode"
            + (f" (no plugin available: {missing})" if missing else "")
            + "; decompress the series first (for example `gdcmconv --raw` or `dcmdjpeg`)")
    return decoder


def _check_frame(data: bytes, ts: str, img: _Image) -> None:
    """Refuse a compressed frame that is cut short or damaged (decoders may not).

    A JPEG, JPEG-LS or JPEG 2000 stream ends with its end marker (FFD9), which its coded
    data cannot hold; encoders may pad a byte or two after it (00 or FF).
    """
    head, tail = bytes(data[:12]), bytes(data[-8:])
    problem = None
    if ts in JPEG_FAMILY:
        if head[:2] != b"\xff\xd8":
            problem = "it does not start with a JPEG start-of-image marker"
        elif b"\xff\xd9" not in tail:
            problem = "its JPEG stream is cut short (no end-of-image marker)"
    elif ts in JPEG_2000_FAMILY:
        if head[:4] != b"\xff\x4f\xff\x51" and head[4:8] != b"jP  ":
            problem = "it does not start with a JPEG 2000 codestream or file signature"
        elif b"\xff\xd9" not in tail:
            problem = "its JPEG 2000 codestream is cut short (no end-of-codestream marker)"
    elif ts == RLE:
        if len(data) < 64:
            problem = "its RLE header is cut short"
        else:
            header = np.frombuffer(bytes(data[:64]), "<u4")
            n, offsets = int(header[0]), header[1:int(header[0]) + 1]
            if not 1 <= n <= 15 or np.any(np.diff(offsets.astype(np.int64)) <= 0) \
                    or offsets[0] != 64 or offsets[-1] >= len(data):
                problem = "its RLE header does not match its data (cut short or damaged)"
    if problem:
        raise FaceTissueError(f"{img.path}: damaged pixel data in {img.name}: {problem}")


def _read_native(img: _Image) -> np.ndarray | None:
    """The stored values straight from the file, as pydicom decodes them (unused high bits
    cleared, or the sign extended); None when the file is shorter than its header says,
    so that pydicom's read names the damage."""
    offset, dtype = img.native
    n = img.size[0] * img.size[1]
    with open(img.path, "rb") as fh:
        fh.seek(offset)
        arr = np.fromfile(fh, dtype, count=n)
    if arr.size != n:
        return None
    bits = arr.dtype.itemsize * 8
    if img.bits_stored < bits:
        shift = bits - max(img.bits_stored, 1)
        np.left_shift(arr, shift, out=arr)
        np.right_shift(arr, shift, out=arr)
    return arr.reshape(img.size)


class _PixelReader:
    """Decoded frames, one at a time; the file of a multi-frame image stays open."""

    def __init__(self):
        self.path = None
        self.ds = None
        self.ts = None
        self.fh = None
        self.offset = None  # file offset of a native PixelData value read lazily
        self.decoder = None

    def close(self):
        if self.fh is not None:
            self.fh.close()
        self.path = self.ds = self.fh = None

    def _open(self, img: _Image):
        import pydicom
        from pydicom.errors import InvalidDicomError
        from pydicom.uid import UID

        self.close()
        try:
            meta = pydicom.filereader.read_file_meta_info(img.path)
            ts = UID(meta.get("TransferSyntaxUID") or "1.2.840.10008.1.2")
            decoder = _decoder(ts, img.path)
            # Native pixel data beyond 1 MB is read frame by frame from the file.
            defer = None if ts.is_compressed or ts == DEFLATED else 2**20
            ds = pydicom.dcmread(img.path, defer_size=defer)
        except (InvalidDicomError, OSError, EOFError, ValueError, KeyError) as e:
            raise FaceTissueError(f"{img.path}: corrupt DICOM file ({e})") from e
        if "PixelData" not in ds:
            raise FaceTissueError(f"{img.path}: the image has no pixel data (or the file is "
                                  "cut short before its end)")
        raw = ds.get_item("PixelData")
        self.path, self.ds, self.ts, self.decoder = img.path, ds, ts, decoder
        if getattr(raw, "value", b"") is None:  # deferred: read from the file
            self.fh = open(img.path, "rb")  # kept open for the next frames; close() closes it
            self.offset = raw.value_tell

    def _options(self) -> dict:
        ds = self.ds
        opts = dict(rows=int(ds.Rows), columns=int(ds.Columns),
                    samples_per_pixel=int(ds.get("SamplesPerPixel", 1) or 1),
                    bits_allocated=int(ds.BitsAllocated), bits_stored=int(ds.BitsStored),
                    pixel_representation=int(ds.get("PixelRepresentation", 0) or 0),
                    photometric_interpretation=str(ds.get("PhotometricInterpretation",
                                                          "MONOCHROME2")),
                    number_of_frames=int(_number(ds.get("NumberOfFrames"), 1) or 1),
                    pixel_keyword="PixelData")
        if opts["samples_per_pixel"] > 1:
            opts["planar_configuration"] = int(ds.get("PlanarConfiguration", 0) or 0)
        return opts

    def frame(self, img: _Image) -> np.ndarray:
        """Stored values of one frame, (rows, columns), luminance for a colour image."""
        if img.native is not None:
            arr = _read_native(img)
            if arr is not None:
                return arr
        if img.path != self.path:
            self._open(img)
        try:
            arr = self._decode(img)
        except (ValueError, EOFError, OSError, RuntimeError, NotImplementedError,
                AttributeError, KeyError, TypeError) as e:
            why = " ".join(str(e).split())  # pydicom's lines, one per plugin, on one line
            raise FaceTissueError(f"{img.path}: corrupt or truncated pixel data in "
                                  f"{img.name} ({why[:400]})") from e
        want = img.size + ((img.samples,) if img.samples > 1 else ())
        if arr.shape != want:
            raise FaceTissueError(f"{img.path}: pixel data of {img.name} is {arr.shape}, "
                                  f"the header says {want}")
        if img.samples == 3:
            arr = np.rint(arr.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
            arr = arr.astype(np.int16 if img.bits_stored <= 8 else np.float32)
        return arr

    def _decode(self, img: _Image) -> np.ndarray:
        from pydicom.encaps import encapsulate, get_frame

        if self.ts.is_compressed:
            ext = None
            if "ExtendedOffsetTable" in self.ds:
                ext = (self.ds.ExtendedOffsetTable, self.ds.ExtendedOffsetTableLengths)
            try:
                data = get_frame(self.ds.PixelData, img.frame, number_of_frames=img.frames,
                                 extended_offsets=ext)
            except (ValueError, EOFError, KeyError, IndexError) as e:
                raise FaceTissueError(f"{img.path}: corrupt or truncated pixel data: "
                                      f"{img.name} not found ({e})") from e
            _check_frame(data, self.ts, img)
            opts = self._options()
            opts["number_of_frames"] = 1
            return self.decoder.as_array(encapsulate([data]), index=0, **opts)[0]
        if self.fh is not None:
            self.fh.seek(self.offset)
            opts = self._options()
            opts["transfer_syntax_uid"] = self.ts
            return self.decoder.as_array(self.fh, index=img.frame, **opts)[0]
        return self.decoder.as_array(self.ds, index=img.frame)[0]


def _calibration(stack: list[_Image]) -> tuple[bool | None, str]:
    """What the headers say of the values: HU, not HU (and why), or nothing."""
    types = {s.rescale_type for s in stack if s.rescale_type}
    if any(t not in ("HU", "HOUNSFIELD", "HOUNSFIELD UNITS") for t in types):
        return False, f"RescaleType {', '.join(sorted(types))}, not HU"
    found = _CONE_BEAM.search(stack[0].maker)
    if found is not None:
        return False, f"a cone-beam scan ({found.group(1).lower()} in the header)"
    if stack[0].samples > 1:
        return False, "a colour image"
    if types:
        return True, "RescaleType HU"
    return None, ""


def _lowest_hu(img: _Image) -> float:
    """The lowest value the image's stored bits can give, in HU."""
    lowest = -(2 ** (img.bits_stored - 1)) if img.signed else 0
    return min(lowest * img.slope, (2 ** img.bits_stored - 1 + lowest) * img.slope) \
        + img.intercept


def read_dicom_series(path: str, memory_limit: int | None = None, series_uid: str = "",
                      voxel_size_mm: float = 0.0) -> Step[Volume]:
    found = yield from _find(path)
    series, notes = _choose(found, series_uid)
    stack, proj, affine = _geometry(series, notes)
    rows, cols = stack[0].size
    step = float(np.median(np.diff(proj)))
    lo, hi, frac = uniform_targets(proj, step)
    dtype = np.dtype(np.float32) if frac.any() else _pixel_dtype(stack)
    if any(s.samples > 1 for s in stack):
        notes.append("colour images: read as their luminance (0.299 R + 0.587 G + 0.114 B)")
    where = os.path.dirname(stack[0].path)
    spacing = np.linalg.norm(affine[:3, :3], axis=0) / 1e-3
    grid = plan_grid(Grid(lo, hi, frac, (rows, cols), dtype=dtype), spacing, voxel_size_mm,
                     where, memory_limit, notes)
    pixels = _PixelReader()

    padded = [0]
    fill = max(PADDING_HU, min(_lowest_hu(s) for s in stack))

    def read(i: int) -> np.ndarray:
        s = stack[i]
        stored = pixels.frame(s)
        hu = store_hu(stored, s.slope, s.intercept)
        if s.padding is not None:
            pad = (stored >= s.padding[0]) & (stored <= s.padding[1])
            padded[0] += int(pad.sum())
            hu[pad] = fill
        return hu

    try:
        hu = yield from scaled(read_on_grid(grid, read), 0.1, 1.0)
    finally:
        pixels.close()
    first = stack[0]
    if padded[0]:
        pads = sorted({s.padding for s in stack if s.padding is not None})
        what = ", ".join(f"{a:g}" if a == b else f"{a:g} to {b:g}" for a, b in pads)
        notes.append(f"PixelPaddingValue {what}: {padded[0]:,} padding pixels read as air")
    desc = first.description or "CT"
    calibrated, why = _calibration(stack)
    return Volume(hu, grid.affine(affine), where, desc, notes, calibrated, why,
                  padding_value=fill if padded[0] else None)



def decode_frames(path: str) -> np.ndarray:
    """Every frame of one DICOM file, checked and decoded: (frames, rows, columns) stored
    values (luminance for colour)."""
    header = _header(path)
    images = [] if header is None else _images(path, header)
    if not images:
        raise FaceTissueError(f"{path}: not a DICOM image")
    pixels = _PixelReader()
    try:
        return np.stack([pixels.frame(img) for img in images])
    finally:
        pixels.close()
