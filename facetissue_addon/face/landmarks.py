"""Craniofacial landmarks on the face, and the tissue thickness there against published means.

The table is the 2024 update of the T-Table, the global tallied facial soft tissue
depths of adults: Hona, T. W. P. T. and Stephan, C. N. (2024), which adds the studies
of 2018-2023 to Stephan's 2018 T-Table (the first T-Table: Stephan and Simpson 2008,
J Forensic Sci 53(6)). Grand means and SDs in millimetres, sexes and ancestries
pooled, as the T-Table gives them.

Landmarks come from the face's vertex groups named by the abbreviations (``g``,
``n``, ...; a bilateral group holds one vertex on each side), or, for a face with
MediaPipe's canonical topology (468 vertices, its triangles), from the vertex
indices below, picked on the canonical mesh's midline profile and the eye centres
(its +x is the patient's left).
"""

from __future__ import annotations

import csv
import io
import json
import zlib
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import FaceTissueError
from ..files import atomic_write
from . import mediapipe as mp


@dataclass(frozen=True)
class Landmark:
    abbreviation: str
    name: str
    mean: float  # mm
    sd: float  # mm
    bilateral: bool
    note: str = ""


# Hona and Stephan 2024 T-Table: adult grand means and SDs (mm).
T_TABLE = (
    Landmark("g", "glabella", 5.5, 1.0, False),
    Landmark("n", "nasion", 6.0, 1.5, False,
             "the table pairs n with soft-tissue sellion (n-se'), not the skin point along "
             "the normal: compare with care"),
    Landmark("rhi", "rhinion", 3.0, 1.0, False),
    Landmark("mp", "mid-philtrum", 11.5, 2.5, False),
    Landmark("sm", "supramentale", 11.0, 2.0, False),
    Landmark("pg", "pogonion", 11.0, 2.5, False),
    Landmark("gn", "gnathion", 7.5, 2.5, False),
    Landmark("me", "menton", 7.0, 2.5, False),
    Landmark("zy", "zygion", 7.5, 3.0, True),
    Landmark("go", "gonion", 12.5, 6.0, True),
    Landmark("mso", "mid-supraorbital", 7.0, 2.0, True),
    Landmark("mio", "mid-infraorbital", 6.5, 3.0, True),
)
BY_ABBREVIATION = {lm.abbreviation: lm for lm in T_TABLE}
NOT_NORMAL_PAIRS = ("n-se'", "ss-sn'")  # table pairs measured between two named points
FLAG_SD = 2.0

def edges_crc(triangles: np.ndarray) -> int:
    """A fingerprint of a mesh's topology: its unique edges, whatever the faces' order."""
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return zlib.crc32(np.ascontiguousarray(np.unique(e, axis=0)).tobytes())


def topology_fingerprint(n_vertices: int, triangles: np.ndarray) -> str:
    return f"{n_vertices}:{edges_crc(triangles)}"


@dataclass
class Site:
    """Where one landmark is on the face: vertices and their weights, and which side."""

    abbreviation: str
    side: str  # "" for midline, "right" or "left" (the patient's)
    vertices: tuple[int, ...]
    weights: tuple[float, ...]

    @property
    def label(self) -> str:
        return self.abbreviation + (f" ({self.side})" if self.side else "")


def sites_from_mediapipe() -> list[Site]:
    sites = []
    for lm in T_TABLE:
        ids = mp.THICKNESS_SITES[lm.abbreviation]
        if lm.bilateral:
            sites += [Site(lm.abbreviation, side, (i,), (1.0,))
                      for side, i in zip(("right", "left"), ids)]
        else:
            sites.append(Site(lm.abbreviation, "", ids, (1.0,)))
    return sites


def sites_from_groups(groups: dict[str, tuple[np.ndarray, np.ndarray]],
                      left_of: np.ndarray) -> list[Site]:
    """Sites from vertex groups: name -> (vertex indices, weights) of the groups named by
    an abbreviation; ``left_of`` (N,) bool says which vertices are on the patient's left
    (a bilateral group's vertices are split by it)."""
    sites = []
    for lm in T_TABLE:
        if lm.abbreviation not in groups:
            continue
        ids, w = groups[lm.abbreviation]
        ids = np.asarray(ids, np.int64)
        w = np.asarray(w, np.float64)
        keep = w > 0
        ids, w = ids[keep], w[keep]
        if not len(ids):
            continue
        if lm.bilateral:
            for side, on in (("right", ~left_of[ids]), ("left", left_of[ids])):
                if on.any():
                    sites.append(Site(lm.abbreviation, side, tuple(int(i) for i in ids[on]),
                                      tuple(float(x) for x in w[on])))
        else:
            sites.append(Site(lm.abbreviation, "", tuple(int(i) for i in ids),
                              tuple(float(x) for x in w)))
    return sites


def sites(groups: dict[str, tuple[np.ndarray, np.ndarray]], vertices: np.ndarray,
          triangles: np.ndarray, name: str = "the face") -> tuple[list[Site], str]:
    """(sites, where they came from): the face's vertex groups named by the table's
    abbreviations, else MediaPipe's canonical vertices. ``vertices`` (N, 3) world (LPS:
    +X is the patient's left), to split bilateral groups."""
    if groups:
        left = vertices[:, 0] > np.median(vertices[:, 0])
        return sites_from_groups(groups, left), "vertex groups"
    if mp.is_mediapipe(len(vertices), triangles):
        return sites_from_mediapipe(), "MediaPipe's canonical vertices"
    raise FaceTissueError(
        f"{name} has neither landmark vertex groups (named "
        + ", ".join(lm.abbreviation for lm in T_TABLE)
        + ") nor MediaPipe's canonical topology: add the groups in Object Data > Vertex Groups")


def read_pairs(path: str, source: str = "face") -> tuple[np.ndarray, np.ndarray]:
    """Landmark pairs from a CSV with the header ``face_x,face_y,face_z,ct_x,ct_y,ct_z``
    (``scan_x`` ... for a scan's, ``source="scan"``): (points in the face's or the scan's
    mesh coordinates, as imported, CT points in patient millimetres)."""
    columns = ", ".join(f"{source}_{a}" for a in "xyz")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        points = np.array([[float(r[f"{source}_{a}"]) for a in "xyz"] for r in rows])
        ct = np.array([[float(r[f"ct_{a}"]) for a in "xyz"] for r in rows])
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise FaceTissueError(f"{path}: not a landmark file with columns {columns}, ct_x, "
                              f"ct_y, ct_z ({e})") from e
    if len(rows) < 3:
        raise FaceTissueError(f"{path}: {len(rows)} landmark pairs, at least 3 are needed")
    return points.reshape(-1, 3), ct.reshape(-1, 3)


@dataclass
class Row:
    landmark: str  # label: abbreviation and side
    name: str
    vertices: str
    thickness_mm: float
    mean_mm: float
    sd_mm: float
    z: float
    flagged: bool  # beyond FLAG_SD standard deviations
    note: str


@dataclass
class ThicknessReport:
    rows: list[Row]
    source: str  # where the landmarks came from

    @property
    def flagged(self) -> list[Row]:
        return [r for r in self.rows if r.flagged]

    def summary(self) -> str:
        text = (f"{len(self.rows)} landmarks ({self.source}): "
                f"{len(self.flagged)} beyond {FLAG_SD:g} SD")
        if self.flagged:
            text += " (" + ", ".join(f"{r.landmark} {r.thickness_mm:.1f} mm, z {r.z:+.1f}"
                                     for r in self.flagged) + ")"
        return text

    def lines(self) -> list[str]:
        out = [f"{'landmark':18s} {'mm':>6s} {'table':>11s} {'z':>6s}"]
        for r in self.rows:
            out.append(f"{r.landmark:18s} {r.thickness_mm:6.1f} {r.mean_mm:5.1f} ± "
                       f"{r.sd_mm:<4.1f} {r.z:+6.1f}{'  !' if r.flagged else ''}")
        out.append("Table: Hona and Stephan 2024 T-Table, adult means; not normal thicknesses "
                   "in the table: " + ", ".join(NOT_NORMAL_PAIRS))
        return out

    def csv_text(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["landmark", "name", "vertices", "thickness_mm", "mean_mm", "sd_mm", "z",
                    "beyond_2sd", "note"])
        for r in self.rows:
            w.writerow([r.landmark, r.name, r.vertices, f"{r.thickness_mm:.3f}",
                        f"{r.mean_mm:g}", f"{r.sd_mm:g}", f"{r.z:.3f}", int(r.flagged), r.note])
        return buf.getvalue()

    def json_text(self) -> str:
        return json.dumps({
            "table": "Hona and Stephan 2024 T-Table (adult grand means and SDs, mm)",
            "landmarks_from": self.source,
            "flag": f"|z| > {FLAG_SD:g}",
            "not_normal_thickness_pairs": list(NOT_NORMAL_PAIRS),
            "rows": [asdict(r) for r in self.rows],
        }, indent=2)


def thickness_report(sites: list[Site], thickness: np.ndarray, source: str) -> ThicknessReport:
    """``thickness`` (N,) metres per face vertex (the tissue's outer layer)."""
    if not sites:
        raise FaceTissueError("the face has no craniofacial landmarks: add vertex groups named "
                              + ", ".join(lm.abbreviation for lm in T_TABLE)
                              + " (or use a face with MediaPipe's canonical topology)")
    rows = []
    n = len(thickness)
    for site in sites:
        ids = np.asarray(site.vertices, np.int64)
        if ids.max() >= n:
            raise FaceTissueError(f"landmark {site.label} names vertex {int(ids.max())}, but the "
                                  f"face has {n}: its landmarks were set on another mesh")
        w = np.asarray(site.weights, np.float64)
        value = float(np.sum(thickness[ids] * w) / np.sum(w)) * 1000.0
        lm = BY_ABBREVIATION[site.abbreviation]
        z = (value - lm.mean) / lm.sd
        rows.append(Row(site.label, lm.name, " ".join(str(i) for i in ids), value, lm.mean,
                        lm.sd, z, bool(abs(z) > FLAG_SD), lm.note))
    return ThicknessReport(rows, source)


def write_report(path: str, report: ThicknessReport) -> None:
    lower = path.lower()
    if lower.endswith(".csv"):
        text = report.csv_text()
    elif lower.endswith(".json"):
        text = report.json_text()
    else:
        raise FaceTissueError(f"{path}: the thickness report is written as .csv or .json")

    def write(tmp):
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)

    atomic_write(path, write)
