"""Step 2 of the pipeline: the skull as a cylindrical height map, and a closed exo-surface.

Section 3 of the report. The cylinder's axis is world Z through ``center``. Theta
starts at the face direction (-Y) and increases toward +X; column c holds theta_c,
row r holds height z_r (row 0 the lowest). Each cell keeps the largest radius at
which a ray from outside toward the axis meets the skull (its first hit), 0 where
nothing is hit; the sampled points (the report's ip_array) follow from the radius.

The map is made by slicing, as the report does: the triangles that cross each
row's plane give a contour of segments, and each segment is rasterised into the
columns whose rays it crosses, with the exact ray-segment intersection. That is
the same answer as one ray cast per cell, in a few numpy passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import FaceTissueError

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class CylinderFrame:
    """How cells map to space. Columns wrap around when the range is the full circle."""

    center: tuple[float, float]  # x, y of the axis (metres)
    theta_range: tuple[float, float]  # first and last theta (radians); (0, 2 pi) = full
    z_range: tuple[float, float]  # heights of row 0 and of the last row (metres)
    shape: tuple[int, int]  # rows (heights), columns (thetas)

    @property
    def full_circle(self) -> bool:
        return abs(self.theta_range[1] - self.theta_range[0] - TWO_PI) < 1e-9

    @property
    def d_theta(self) -> float:
        span = self.theta_range[1] - self.theta_range[0]
        return span / self.shape[1] if self.full_circle else span / max(self.shape[1] - 1, 1)

    @property
    def d_z(self) -> float:
        return (self.z_range[1] - self.z_range[0]) / max(self.shape[0] - 1, 1)

    def thetas(self) -> np.ndarray:
        return self.theta_range[0] + self.d_theta * np.arange(self.shape[1])

    def heights(self) -> np.ndarray:
        return self.z_range[0] + self.d_z * np.arange(self.shape[0])

    def points(self, radius: np.ndarray) -> np.ndarray:
        """World points (rows, columns, 3) of a radius map: the report's ip_array."""
        t = self.thetas()
        x = self.center[0] + radius * np.sin(t)[None, :]
        y = self.center[1] - radius * np.cos(t)[None, :]
        z = np.broadcast_to(self.heights()[:, None], radius.shape)
        return np.stack([x, y, z], axis=-1)


def theta_of(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Theta in [0, 2 pi): 0 toward -Y, pi/2 toward +X."""
    return np.mod(np.arctan2(x, -y), TWO_PI)


def skull_heights(vertices: np.ndarray, step: float = 0.005) -> tuple[float, float]:
    """The heights of the skull: the whole mesh, or down to the neck when the bone goes on
    into shoulders (a CT of head and chest: the cervical spine is narrow, the shoulders
    wide again). The neck is where the bone's width first falls below NECK_FRACTION of
    the widest above it, with bone as wide as the skull somewhere below."""
    z = vertices[:, 2]
    z0, z1 = float(z.min()), float(z.max())
    n_bins = int((z1 - z0) // step) + 1
    edges = z1 - step * np.arange(n_bins)  # top down: bin k holds edges[k] - step < z <= edges[k]
    k = np.minimum(((z1 - z) // step).astype(np.int64), n_bins - 1)
    order = np.argsort(k, kind="stable")
    k, xy = k[order], vertices[order, :2]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, len(k)])
    span = np.maximum.reduceat(xy, starts, axis=0) - np.minimum.reduceat(xy, starts, axis=0)
    widths = np.zeros(n_bins)
    widths[k[starts]] = np.where(counts > 2, np.hypot(span[:, 0], span[:, 1]), 0.0)
    widest = np.maximum.accumulate(widths)
    narrow = np.flatnonzero((widths < NECK_FRACTION * widest) & (widest > 0))
    for k in narrow:
        if k > 0 and (widths[k:] > 0.8 * widest[k]).any():
            return float(edges[k]), z1
    return z0, z1


NECK_FRACTION = 0.45


def frame_for(vertices: np.ndarray, resolution_theta: int, resolution_height: int,
              center: tuple[float, float] | None = None,
              heights: tuple[float, float] | None = None) -> CylinderFrame:
    """A full-circle frame spanning ``heights`` (the mesh's by default), around ``center``."""
    if resolution_theta < 8 or resolution_height < 2:
        raise FaceTissueError(f"a height map needs at least 8 x 2 cells, not "
                              f"{resolution_theta} x {resolution_height}")
    z0, z1 = heights or (float(vertices[:, 2].min()), float(vertices[:, 2].max()))
    if z1 <= z0:
        raise FaceTissueError("the skull mesh is flat: it has no height to map")
    if center is None:
        center = (float(vertices[:, 0].min() + vertices[:, 0].max()) / 2,
                  float(vertices[:, 1].min() + vertices[:, 1].max()) / 2)
    # A hair inside the extremes, so the first and last rows cut the mesh.
    pad = (z1 - z0) * 1e-4
    return CylinderFrame(center, (0.0, TWO_PI), (z0 + pad, z1 - pad),
                         (int(resolution_height), int(resolution_theta)))


def least_shadowed_center(vertices: np.ndarray, faces: np.ndarray, steps: int = 5,
                          reach: float = 0.15, cells: int = 32,
                          heights: tuple[float, float] | None = None) -> tuple[float, float]:
    """The axis position near the middle from which the skull is seen least obliquely.

    Where rays from outside meet the surface at a grazing angle, the height map
    jumps and hides the surface behind: a radial shadow. Each candidate (a grid
    within ``reach`` of the XY extent around the bounding box's centre) is scored by
    a coarse map's mean slope |grad r| (r d theta and dz) over the cells it hits,
    which is 0 for a circle around its centre.
    """
    segments = contours(vertices, faces, frame_for(vertices, cells, cells, (0.0, 0.0), heights))
    if heights is not None:
        inside = (vertices[:, 2] >= heights[0]) & (vertices[:, 2] <= heights[1])
        lo, hi = vertices[inside, :2].min(axis=0), vertices[inside, :2].max(axis=0)
    else:
        lo, hi = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    best, best_score = (float(mid[0]), float(mid[1])), np.inf
    for fx in np.linspace(-reach, reach, steps):
        for fy in np.linspace(-reach, reach, steps):
            center = (float(mid[0] + fx * half[0]), float(mid[1] + fy * half[1]))
            frame = frame_for(vertices, cells, cells, center, heights)
            r = radial_map(vertices, faces, frame, segments).astype(np.float64)
            hit = r > 0
            slope_t = np.abs(np.roll(r, -1, axis=1) - r) / (np.maximum(r, 1e-9) * frame.d_theta)
            slope_z = np.zeros_like(r)
            slope_z[:-1] = np.abs(r[1:] - r[:-1]) / frame.d_z
            steep = np.minimum(np.hypot(slope_t, slope_z), 10.0)
            both = hit & np.roll(hit, -1, axis=1)
            score = float(steep[both].mean()) if both.any() else np.inf
            if score < best_score - 1e-12:
                best, best_score = center, score
    return best


def contours(vertices: np.ndarray, faces: np.ndarray, frame: CylinderFrame,
             block_triangles: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
    """Each row's plane cut through the mesh: XY segments (P, 2, 2) and their rows (P,).

    The report's contours; they do not depend on where the axis is.
    """
    if len(faces) == 0:
        raise FaceTissueError("the skull mesh has no faces")
    rows = frame.shape[0]
    z0, dz = frame.z_range[0], frame.d_z
    segs, seg_rows = [], []
    for s in range(0, len(faces), block_triangles):
        tri = vertices[faces[s:s + block_triangles]].astype(np.float64)  # (T, 3, 3)
        # each triangle's corners bottom to top: every plane between crosses the long edge
        # lo-hi, and lo-mid below the middle corner, mid-hi above it
        order = np.argsort(tri[:, :, 2], axis=1)
        tri = np.take_along_axis(tri, order[:, :, None], axis=1)
        lo, mid, hi = tri[:, 0], tri[:, 1], tri[:, 2]
        # rows whose plane z_r satisfies min z <= z_r < max z (half open: no double count)
        r0 = np.maximum(np.ceil((lo[:, 2] - z0) / dz).astype(np.int64), 0)
        r1 = np.minimum(np.ceil((hi[:, 2] - z0) / dz).astype(np.int64) - 1, rows - 1)
        t_idx, row = _spans(r0, r1)
        if len(row) == 0:
            continue
        z = z0 + dz * row
        a, m, b = lo[t_idx], mid[t_idx], hi[t_idx]
        seg = np.empty((len(z), 2, 2))
        t = (z - a[:, 2]) / (b[:, 2] - a[:, 2])
        seg[:, 0] = a[:, :2] + t[:, None] * (b[:, :2] - a[:, :2])
        upper = z >= m[:, 2]
        p = np.where(upper[:, None], m, a)
        q = np.where(upper[:, None], b, m)
        t = (z - p[:, 2]) / (q[:, 2] - p[:, 2])
        seg[:, 1] = p[:, :2] + t[:, None] * (q[:, :2] - p[:, :2])
        segs.append(seg)
        seg_rows.append(row)
    if not segs:
        return np.zeros((0, 2, 2)), np.zeros(0, np.int64)
    return np.concatenate(segs), np.concatenate(seg_rows)


def _spans(first: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every integer of each span first[i]..last[i]: (i, value) pairs, flattened."""
    count = np.maximum(last - first + 1, 0)
    owner = np.repeat(np.arange(len(first)), count)
    ramp = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    return owner, np.repeat(first, count) + ramp


def radial_map(vertices: np.ndarray, faces: np.ndarray, frame: CylinderFrame,
               segments: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The radius of each cell's first hit from outside (metres), 0 where nothing is hit."""
    seg, row = contours(vertices, faces, frame) if segments is None else segments
    radius = np.zeros(frame.shape[0] * frame.shape[1], np.float64)
    c = np.asarray(frame.center, np.float64)
    for s in range(0, len(seg), 1 << 18):
        part = seg[s:s + (1 << 18)]
        _rasterise(part[:, 0] - c, part[:, 1] - c, row[s:s + (1 << 18)], frame, radius)
    return radius.reshape(frame.shape).astype(np.float32)


def _rasterise(a: np.ndarray, b: np.ndarray, row: np.ndarray, frame: CylinderFrame,
               radius: np.ndarray) -> None:
    """Each segment a-b (relative to the axis) into the columns whose rays cross it."""
    ta, tb = theta_of(a[:, 0], a[:, 1]), theta_of(b[:, 0], b[:, 1])
    lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
    wraps = hi - lo > math.pi  # the short way round passes theta = 0
    lo, hi = np.where(wraps, hi, lo), np.where(wraps, lo + TWO_PI, hi)
    t0, dt = frame.theta_range[0], frame.d_theta
    c0 = np.ceil((lo - t0) / dt - 1e-9).astype(np.int64)
    c1 = np.floor((hi - t0) / dt + 1e-9).astype(np.int64)
    s_idx, col = _spans(c0, c1)
    if len(col) == 0:
        return
    theta = t0 + dt * col
    n_cols = frame.shape[1]
    if frame.full_circle:
        col = np.mod(col, n_cols)
    keep = (col >= 0) & (col < n_cols)
    s_idx, col, theta = s_idx[keep], col[keep], theta[keep]
    u = np.stack([np.sin(theta), -np.cos(theta)], axis=1)
    pa, d = a[s_idx], b[s_idx] - a[s_idx]
    denom = u[:, 0] * d[:, 1] - u[:, 1] * d[:, 0]
    ok = np.abs(denom) > 1e-18
    s = np.where(ok, (pa[:, 0] * d[:, 1] - pa[:, 1] * d[:, 0]) / np.where(ok, denom, 1.0), 0.0)
    good = ok & (s > 0)
    np.maximum.at(radius, row[s_idx[good]] * n_cols + col[good], s[good])


# -- masks -------------------------------------------------------------------------------

def _filter_by_runs(image: np.ndarray, footprint: np.ndarray, maximum: bool,
                    origin: tuple[int, int]) -> np.ndarray:
    """ndimage's grey max (min) filter, mode 'reflect', for a footprint whose rows are
    runs (a disc): a 1-D running filter per run length, in linear time, then the rows'
    shifts. The same values as ndimage's, whose cost grows with the footprint's area."""
    from scipy import ndimage

    rows, cols = footprint.shape
    c0, c1 = rows // 2 + origin[0], cols // 2 + origin[1]
    padded = np.pad(image, ((rows, rows), (cols, cols)), mode="symmetric")
    running = ndimage.maximum_filter1d if maximum else ndimage.minimum_filter1d
    pick = np.maximum if maximum else np.minimum
    h, w = image.shape
    by_length: dict[int, list[tuple[int, int]]] = {}
    for a in range(rows):
        on = np.flatnonzero(footprint[a])
        if not len(on):
            continue
        if on[-1] - on[0] + 1 != len(on):
            raise ValueError("each row of the footprint must be one run")
        by_length.setdefault(len(on), []).append((a - c0, cols + on[0] - c1))
    out = None
    for length, shifts in by_length.items():
        run = running(padded, size=length, axis=1, origin=-(length // 2))  # [j, j+length)
        for dy, start in shifts:
            part = run[rows + dy:rows + dy + h, start:start + w]
            out = part.copy() if out is None else pick(out, part, out=out)
    return out


def grey_closing(image: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.grey_closing(image, footprint=footprint)`` for a footprint whose
    rows are runs, to the last bit, 8x faster for the 30 mm disc on a head's map."""
    fp = np.asarray(footprint, bool)
    # grey_dilation mirrors the footprint, and moves an even side's centre by one
    dilated = _filter_by_runs(image, fp[::-1, ::-1], True,
                              tuple(0 if n & 1 else -1 for n in fp.shape))
    return _filter_by_runs(dilated, fp, False, (0, 0))


def suggest_bad_cells(radius: np.ndarray, frame: CylinderFrame, depth: float = 0.004,
                      width: float = 0.03, rim: float = 0.003) -> np.ndarray:
    """No-hit cells and cavities: cells well below a closing of their neighbourhood.

    ``depth`` (metres) below the grey closing with a disc ``width`` wide counts as a
    cavity (orbits, nasal aperture); the result grows by ``rim`` (metres) over the
    rounded rims of the holes, so the fill starts from the skull's full height.
    """
    wrap = frame.full_circle
    r_mean = float(np.median(radius[radius > 0])) if (radius > 0).any() else 0.0
    cols = max(int(round(width / max(frame.d_theta * max(r_mean, 1e-6), 1e-9))), 3)
    rows = max(int(round(width / frame.d_z)), 3)
    yy, xx = np.ogrid[-1:1:rows * 1j, -1:1:cols * 1j]
    disc = (yy ** 2 + xx ** 2) <= 1.0
    hit = radius > 0
    # no-hit cells sit at the level of their surroundings before the closing
    base = np.where(hit, radius, 0.0)
    pad_c = cols if wrap else 0
    padded = np.pad(base, ((rows, rows), (0, 0)), mode="edge")
    padded = np.pad(padded, ((0, 0), (pad_c, pad_c)), mode="wrap" if wrap else "edge")
    closed = grey_closing(padded, disc)
    closed = closed[rows:rows + radius.shape[0], pad_c:pad_c + radius.shape[1]]
    return grown(~hit | (closed - base > depth), radius, frame, rim)


RIM = 0.003  # metres: how far a hole's rim curls into it (its rays meet the hole's wall)


def grown(cells: np.ndarray, radius: np.ndarray, frame: CylinderFrame,
          by: float = RIM) -> np.ndarray:
    """Cells grown by ``by`` metres over their neighbours (theta wrapping around)."""
    from scipy import ndimage

    wrap = frame.full_circle
    r_mean = float(np.median(radius[radius > 0])) if (radius > 0).any() else 0.0
    cell = min(frame.d_theta * max(r_mean, 1e-6), frame.d_z)
    grow = max(int(round(by / cell)), 1)
    bad = np.pad(cells, ((0, 0), (grow, grow)), mode="wrap") if wrap else cells
    bad = ndimage.binary_dilation(bad, structure=np.ones((3, 3), bool), iterations=grow)
    return bad[:, grow:grow + radius.shape[1]] if wrap else bad


def hole_rims(radius: np.ndarray, frame: CylinderFrame, rim: float = RIM) -> np.ndarray:
    """The cells every fill recomputes, painted or not: no-hit cells (the holes) grown
    over their rims. A rim cell's ray meets the hole's rounded wall, below the outer
    surface; left as it is, a fill follows its slope into the hole."""
    return grown(radius <= 0, radius, frame, rim)


def cylinder_uv(points: np.ndarray, polygon: np.ndarray, frame: CylinderFrame) -> np.ndarray:
    """(K, 2) UV coordinates that put the height map's cells on a mesh: ``points`` (K, 3)
    world corners of its polygons, ``polygon`` (K,) which polygon each corner is of.

    A cell's centre sits at its theta and height, so a texel lands on the point its ray
    hit. A polygon across the seam gets its low u moved past 1 (the texture repeats).
    """
    t = theta_of(points[:, 0] - frame.center[0], points[:, 1] - frame.center[1])
    rows, cols = frame.shape
    u = (t - frame.theta_range[0]) / (frame.theta_range[1] - frame.theta_range[0])
    u = u + 0.5 / cols
    v = (points[:, 2] - frame.z_range[0]) / (frame.z_range[1] - frame.z_range[0])
    v = v * (rows - 1) / rows + 0.5 / rows
    count = int(polygon.max()) + 1 if len(polygon) else 0
    u_max = np.full(count, -np.inf)
    np.maximum.at(u_max, polygon, u)
    u_min = np.full(count, np.inf)
    np.minimum.at(u_min, polygon, u)
    across = (u_max - u_min > 0.5)[polygon] & (u < 0.5)
    return np.stack([np.where(across, u + 1.0, u), v], axis=1)
