"""The scan's colour (the report's Cyberware reflectance data) carried onto the face's UVs.

Every texel of the face's UV layout that a face triangle covers is a point on the
face; its colour is the scan's colour at the closest point of the scan, looked up
through the scan's own UVs in its texture, or interpolated from its vertex (or
corner) colours. Texels next to the layout's islands take their neighbours' colour
(a margin), so filtering at the islands' edges does not bleed the background in.

Colours are sRGB-encoded floats 0..1, as 8-bit images and byte colour attributes
store them; CIELAB distances (Delta E 1976) measure how alike two colours look.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import FaceTissueError
from ..geometry import closest_on_mesh
from ..progress import Progress, Step

MARGIN = 8  # texels of margin around the UV islands


@dataclass
class Texels:
    """The texels a UV layout covers: image row and column, triangle, barycentrics."""

    rows: np.ndarray  # (K,) int
    cols: np.ndarray  # (K,) int
    triangle: np.ndarray  # (K,) int
    bary: np.ndarray  # (K, 3)


def rasterize(uv: np.ndarray, resolution: int) -> Texels:
    """Texel centres inside each UV triangle (``uv`` (F, 3, 2), 0..1, v up).

    A texel on an edge shared by two triangles goes to the first; image row 0 is v = 0
    (Blender's pixel order).
    """
    uv = np.asarray(uv, np.float64) * resolution - 0.5  # texel centres at integers
    rows, cols, tri, bary = [], [], [], []
    lo = np.floor(uv.min(axis=1)).astype(np.int64)
    hi = np.ceil(uv.max(axis=1)).astype(np.int64)
    # a triangle past the image's far (near) side gets an empty range here
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, resolution - 1)
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    eps = 1e-9
    for f in np.flatnonzero(np.abs(area) > 1e-12):
        xs = np.arange(lo[f, 0], hi[f, 0] + 1)
        ys = np.arange(lo[f, 1], hi[f, 1] + 1)
        x, y = np.meshgrid(xs, ys)
        x, y = x.ravel(), y.ravel()
        w1 = ((x - a[f, 0]) * (c[f, 1] - a[f, 1]) - (c[f, 0] - a[f, 0]) * (y - a[f, 1])) / area[f]
        w2 = ((b[f, 0] - a[f, 0]) * (y - a[f, 1]) - (x - a[f, 0]) * (b[f, 1] - a[f, 1])) / area[f]
        w0 = 1.0 - w1 - w2
        inside = (w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps)
        if inside.any():
            rows.append(y[inside])
            cols.append(x[inside])
            tri.append(np.full(int(inside.sum()), f))
            bary.append(np.stack([w0[inside], w1[inside], w2[inside]], axis=1))
    if not rows:
        raise FaceTissueError("the face's UV map covers no texel: unwrap the face first")
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    tri, bary = np.concatenate(tri), np.concatenate(bary)
    # One texel, one triangle: the first that covers it.
    key = rows * resolution + cols
    _, first = np.unique(key, return_index=True)
    return Texels(rows[first], cols[first], tri[first], np.clip(bary[first], 0.0, 1.0))


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample an (H, W, C) image at UVs (K, 2), wrapping as textures repeat."""
    h, w = image.shape[:2]
    x = np.asarray(uv[:, 0], np.float64) * w - 0.5
    y = np.asarray(uv[:, 1], np.float64) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1 = x0 % w, (x0 + 1) % w
    y0, y1 = y0 % h, (y0 + 1) % h
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def dilate(image: np.ndarray, filled: np.ndarray, margin: int = MARGIN) -> np.ndarray:
    """Empty texels within ``margin`` of the filled ones take the nearest one's colour."""
    from scipy.ndimage import distance_transform_edt

    if filled.all() or not filled.any():
        return image
    distance, (rows, cols) = distance_transform_edt(~filled, return_indices=True)
    grow = ~filled & (distance <= margin)
    out = image.copy()
    out[grow] = image[rows[grow], cols[grow]]
    return out


# Closest scan points -> their colours (sRGB, (K, 3)).
ColourAt = Callable[[np.ndarray], np.ndarray]


def bake(face_points: np.ndarray, uv: np.ndarray, colour_at: ColourAt, resolution: int,
         chunk: int = 200_000) -> Step[np.ndarray]:
    """An (R, R, 4) sRGB image of the scan's colour on the face's UV layout.

    ``face_points`` (F, 3, 3) the face triangles' corners (world), ``uv`` (F, 3, 2) their UVs.
    """
    if resolution < 8 or resolution > 16384:
        raise FaceTissueError(f"resolution {resolution}: use 8 to 16384 texels")
    yield Progress(0.0, "laying out the texels")
    texels = rasterize(uv, resolution)
    points = np.einsum("kj,kjc->kc", texels.bary, face_points[texels.triangle])
    colours = np.empty((len(points), 3))
    for start in range(0, len(points), chunk):
        stop = min(start + chunk, len(points))
        colours[start:stop] = colour_at(points[start:stop])
        yield Progress(0.05 + 0.9 * stop / len(points),
                       f"{stop:,} of {len(points):,} texels coloured")
    image = np.zeros((resolution, resolution, 3))
    filled = np.zeros((resolution, resolution), bool)
    covered = np.isfinite(colours[:, 0])  # a gated sampler leaves NaN where it has none
    image[texels.rows[covered], texels.cols[covered]] = colours[covered]
    filled[texels.rows[covered], texels.cols[covered]] = True
    if not filled.any():
        raise FaceTissueError("the scan is nowhere near the face: no texel took its colour "
                              "(register the scan and adapt the face first)")
    # uncovered texels from the nearest covered ones, then the margin as before
    image = dilate(image, filled, margin=resolution if not covered.all() else MARGIN)
    out = np.ones((resolution, resolution, 4))
    out[..., :3] = np.clip(image, 0.0, 1.0)
    yield Progress(1.0, f"{len(points):,} texels")
    return out


@dataclass
class ScanColours:
    """What a scan's colour comes from: a texture per material through its UVs, or
    colours at its vertices or corners."""

    triangles: np.ndarray  # (T, 3) vertex indices
    uv: np.ndarray | None = None  # (T, 3, 2) per triangle corner
    material: np.ndarray | None = None  # (T,) index into textures
    textures: list | None = None  # (H, W, 3) sRGB arrays, None where a material has none
    vertex_colours: np.ndarray | None = None  # (V, 3) sRGB
    corner_colours: np.ndarray | None = None  # (T, 3, 3) sRGB per triangle corner

    def check(self, name: str) -> None:
        has_texture = (self.uv is not None and self.textures is not None
                       and any(t is not None for t in self.textures))
        if not has_texture and self.vertex_colours is None and self.corner_colours is None:
            raise FaceTissueError(f"{name} has no colour: neither a texture through a UV map "
                                  "nor vertex colours")

    def at(self, triangle: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """sRGB colours at points given by scan triangle and barycentrics."""
        out = np.full((len(triangle), 3), np.nan)
        if self.uv is not None and self.textures is not None:
            uv = np.einsum("kj,kjc->kc", bary, self.uv[triangle])
            mat = self.material[triangle] if self.material is not None \
                else np.zeros(len(triangle), np.int64)
            for m, tex in enumerate(self.textures):
                if tex is None:
                    continue
                sel = mat == m
                if sel.any():
                    out[sel] = bilinear(tex, uv[sel])[:, :3]
        todo = np.isnan(out[:, 0])
        if todo.any() and self.corner_colours is not None:
            out[todo] = np.einsum("kj,kjc->kc", bary[todo], self.corner_colours[triangle[todo]])
            todo = np.isnan(out[:, 0])
        if todo.any() and self.vertex_colours is not None:
            corners = self.vertex_colours[self.triangles[triangle[todo]]]
            out[todo] = np.einsum("kj,kjc->kc", bary[todo], corners)
            todo = np.isnan(out[:, 0])
        out[todo] = 0.5  # a material with no texture on a textured scan: neutral grey
        return out


def scan_sampler(vertices: np.ndarray, colours: ScanColours) -> ColourAt:
    """Colour at the closest scan point."""
    closest = closest_on_mesh(vertices, colours.triangles)

    def colour_at(points: np.ndarray) -> np.ndarray:
        tri, bary = closest(points)
        return colours.at(tri, bary)

    return colour_at


GATE = 0.002  # metres: a face point takes the scan's colour only with the scan this near
GATE_ANGLE = np.radians(60.0)  # and facing the same way (within this)


def gated_sampler(vertices: np.ndarray, colours: ScanColours, gate: float = GATE) -> ColourAt:
    """Colour at the closest scan point, NaN where that is farther than ``gate`` (a hole
    in the scan, past its edge): those texels are filled from the covered ones."""
    v = np.asarray(vertices, np.float64)
    closest = closest_on_mesh(v, colours.triangles)

    def colour_at(points: np.ndarray) -> np.ndarray:
        tri, bary = closest(points)
        out = colours.at(tri, bary)
        where = np.einsum("kj,kjc->kc", bary, v[colours.triangles[tri]])
        out[np.linalg.norm(where - points, axis=1) > gate] = np.nan
        return out

    return colour_at


def coverage(face_vertices: np.ndarray, face_normals: np.ndarray, scan_vertices: np.ndarray,
             scan_triangles: np.ndarray, gate: float = GATE,
             max_angle: float = GATE_ANGLE) -> np.ndarray:
    """(N,) float: 1 where a face vertex takes the scan's colour (the scan within ``gate``
    and its surface turned less than ``max_angle`` from the face's), 0 where filled."""
    v = np.asarray(scan_vertices, np.float64)
    t = np.asarray(scan_triangles, np.int64)
    tri, bary = closest_on_mesh(v, t)(np.asarray(face_vertices, np.float64))
    where = np.einsum("kj,kjc->kc", bary, v[t[tri]])
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])[tri]
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    n = np.asarray(face_normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    # a scan's winding is not always outward: the angle between the surfaces, not sides
    facing = np.abs(np.einsum("ij,ij->i", fn, n)) >= np.cos(max_angle)
    near = np.linalg.norm(where - face_vertices, axis=1) <= gate
    return (near & facing).astype(np.float32)
