"""Bone and skin iso-surfaces from a CT volume: marching cubes, cleanup, decimation.

Marching cubes runs slab by slab, each cropped to where the threshold is crossed: memory
stays near the int16 volume, progress moves, and a cancel lands between slabs. Slab
seams are welded (both slabs interpolate the same shared voxel edges, in frames that
differ only by their crop).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceTissueError
from ..progress import Progress, Step
from .decimation import AGG, DecimationWorker, simplify
from .volume import MM, Volume

SLAB_SLICES = 16
CHUNK_FACES = 100_000
COUCH_MAX_MM = 30.0  # couch and head boards are thinner than this front to back
HEAD_SEARCH_MM = 60.0  # the top of the head is this close to the body's centre line
HANG_MM = 20.0  # parts of the body joined only from below, such as an ear's rim
COUCH_MIN_WIDTH_MM = 100.0  # a couch is at least this wide beside the body
INTERMEDIATE_FACTOR = 4


@dataclass
class Surface:
    """A triangle mesh in world metres with outward normals (right-hand winding)."""

    name: str
    vertices: np.ndarray  # (N, 3) float32, metres
    faces: np.ndarray  # (F, 3) int32
    threshold: float
    stats: dict = field(default_factory=dict)


def _axial_first(vol: Volume) -> tuple[np.ndarray, np.ndarray]:
    """A view of the HU array whose axis 0 is the one closest to world Z, and its affine."""
    ax = int(np.argmax(np.abs(vol.index_to_world[2, :3])))
    order = [ax] + [a for a in range(3) if a != ax]
    affine = vol.index_to_world.copy()
    affine[:3, :3] = vol.index_to_world[:3, order]
    return np.transpose(vol.hu, order), affine


@dataclass
class _Region:
    """Where the iso-surface can be: slices with voxels above the threshold, each slice's
    row and column extent (one voxel of margin), and an estimate of its triangle count
    (one marching-cubes vertex per voxel edge crossed, about two triangles per vertex)."""

    slices: slice
    rows: np.ndarray  # (n_slices, 2) first and one-past-last row per slice
    cols: np.ndarray
    estimated_faces: int

    def crop(self, s: int, e: int) -> tuple[slice, slice]:
        """The in-plane box of slices s..e inclusive, as slices."""
        r, c = self.rows[s:e + 1], self.cols[s:e + 1]
        live = r[:, 1] > r[:, 0]
        if not live.any():
            return slice(0, 0), slice(0, 0)
        return (slice(int(r[live, 0].min()), int(r[live, 1].max())),
                slice(int(c[live, 0].min()), int(c[live, 1].max())))


def _extent(any_: np.ndarray, n: int) -> np.ndarray:
    """Per row of a (slices, n) boolean array: [first True - 1, last True + 2), clipped."""
    has = any_.any(axis=1)
    first = np.argmax(any_, axis=1)
    last = n - np.argmax(any_[:, ::-1], axis=1)
    out = np.stack([np.maximum(first - 1, 0), np.minimum(last + 1, n)], axis=1)
    out[~has] = 0
    return out


class BodyRegion:
    """Where the patient is, on a grid of 2x2x2 voxel blocks (see ``body_region``).

    Both surfaces are taken inside it: bone-dense rods in a couch or a holder are
    not bone, and the skin does not wrap the couch.
    """

    def __init__(self, coarse: np.ndarray):
        self.coarse = coarse

    def fine(self, s: int, e: int, rows: slice, cols: slice) -> np.ndarray:
        """The region over slices s..e inclusive and the given rows and columns."""
        c = self.coarse[s // 2:e // 2 + 1, rows.start // 2:(rows.stop + 1) // 2,
                        cols.start // 2:(cols.stop + 1) // 2]
        f = c.repeat(2, axis=0).repeat(2, axis=1).repeat(2, axis=2)
        return f[s % 2:s % 2 + e - s + 1, rows.start % 2:rows.start % 2 + rows.stop - rows.start,
                 cols.start % 2:cols.start % 2 + cols.stop - cols.start]


def _couch_levels(removed: np.ndarray, ap: int, block_mm: float) -> np.ndarray:
    """Front-back levels that hold a couch: a band the opening removed across a wide
    stretch of many slices. Where the body lies on the couch the opening cannot
    part them (body and board make one long run); these levels can."""
    from scipy import ndimage

    other = 3 - ap  # the in-plane axis across the body
    wide = removed.sum(axis=other) * block_mm >= COUCH_MIN_WIDTH_MM  # (slices, levels)
    levels = wide.mean(axis=0) >= 0.3
    levels = ndimage.binary_dilation(levels) if levels.any() else levels
    shape = [1, 1, 1]
    shape[ap] = len(levels)
    return levels.reshape(shape)


def _hung_from_the_head(solid: np.ndarray, superior_first: bool, block_mm: float) -> np.ndarray:
    """The head and what hangs from it, slice by slice down from the top of the head.

    Frames that stand on the couch beside the head (and touch the shoulders) join
    the body only from below; they are left out above that join. The top of the
    head is the first piece, going down, within HEAD_SEARCH_MM of the body's axis.
    """
    from scipy import ndimage

    pieces, _n = ndimage.label(solid)
    sizes = np.bincount(pieces.ravel())
    sizes[0] = 0
    largest = pieces == int(np.argmax(sizes))
    idx = np.argwhere(largest[::4, ::2, ::2]) * [4, 2, 2]
    axis = idx[:, 1:].mean(axis=0)  # the body's centre line, in (row, column)
    labels, _n = ndimage.label(solid, structure=_INPLANE)
    order = list(range(solid.shape[0]))
    if not superior_first:
        order.reverse()
    rows, cols = np.indices(solid.shape[1:])
    near_axis = np.hypot(rows - axis[0], cols - axis[1]) * block_mm < HEAD_SEARCH_MM
    body = np.zeros_like(solid)
    prev = None
    for k in order:
        lab = labels[k]
        if prev is None:
            keep = np.unique(lab[largest[k] & near_axis])
        else:
            keep = np.unique(lab[prev])
        keep = keep[keep > 0]
        if not len(keep):
            if prev is not None:
                break
            continue
        body[k] = np.isin(lab, keep)
        prev = body[k]
    if not body.any():  # no head at the top of the scan: the largest piece will do
        return largest
    # What hangs off the body within a short reach (the rim of an ear above its root).
    reach = max(int(round(HANG_MM / block_mm)), 1)
    return ndimage.binary_dilation(body, iterations=reach, mask=largest) | body


def body_region(vol: Volume, threshold: float) -> BodyRegion | None:
    """The body at the skin threshold (None when nothing is above it).

    A block is solid when most of its voxels are above the threshold, so a few
    voxels of foam or padding do not join things. Couch levels are taken out,
    then the head and what hangs from it is the body, with one block of margin.
    """
    from scipy import ndimage

    hu, affine = _axial_first(vol)
    n0, n1, n2 = hu.shape
    c0, c1, c2 = (n0 + 1) // 2, (n1 + 1) // 2, (n2 + 1) // 2
    solid = np.zeros((c0, c1, c2), bool)
    pad = np.zeros((SLAB_SLICES, 2 * c1, 2 * c2), np.uint8)
    for s in range(0, n0, SLAB_SLICES):  # SLAB_SLICES is even: slabs hold whole blocks
        m = hu[s:s + SLAB_SLICES]
        k = len(m)
        pad[:] = 0
        np.greater(m, threshold, out=pad[:k, :n1, :n2], casting="unsafe")
        counts = pad[0:k + k % 2:2] + pad[1:k + k % 2:2]
        counts = counts[:, 0::2] + counts[:, 1::2]
        counts = counts[:, :, 0::2] + counts[:, :, 1::2]
        solid[s // 2:s // 2 + len(counts)] = counts >= 4
    # A couch or head board is a band across the body's front-back axis, thinner than
    # COUCH_MAX_MM and much wider than the body: an opening along that axis finds it,
    # and its front-back levels are taken out everywhere, under the body too.
    ap = 1 + int(np.argmax(np.abs(affine[1, 1:3])))  # array axis nearest world Y
    block_mm = 2 * float(np.mean(np.linalg.norm(affine[:3, 1:3], axis=0))) / MM
    step_mm = 2 * np.linalg.norm(affine[:3, ap]) / MM
    length = 2 * int(np.ceil(COUCH_MAX_MM / step_mm / 2)) + 1  # odd: a centred window
    # Opening by a line, as running minimum then maximum: linear in the grid's size.
    opened = ndimage.maximum_filter1d(
        ndimage.minimum_filter1d(solid.view(np.uint8), length, axis=ap, mode="constant"),
        length, axis=ap, mode="constant").view(bool)
    candidate = solid & ~_couch_levels(solid & ~opened, ap, block_mm)
    del opened
    if not candidate.any():
        return None
    body = _hung_from_the_head(candidate, affine[2, 0] < 0, block_mm)

    # One block of margin takes in the partial-volume voxels at the body's surface
    # (a 3x3x3 dilation, as running maxima along each axis).
    body = body.view(np.uint8)
    for axis in range(3):
        body = ndimage.maximum_filter1d(body, 3, axis=axis, mode="constant")
    body = body.view(bool)
    return BodyRegion(body)


def _region(hu: np.ndarray, threshold: float, body: BodyRegion | None) -> _Region | None:
    n0, n1, n2 = hu.shape
    rows = np.zeros((n0, 2), np.int64)
    cols = np.zeros((n0, 2), np.int64)
    crossings = 0
    prev = None
    for s in range(0, n0, SLAB_SLICES):
        m = hu[s:s + SLAB_SLICES] > threshold
        if body is not None:
            m &= body.fine(s, s + len(m) - 1, slice(0, n1), slice(0, n2))
        rows[s:s + len(m)] = _extent(m.any(axis=2), n1)
        cols[s:s + len(m)] = _extent(m.any(axis=1), n2)
        crossings += int(np.count_nonzero(m[:, 1:] != m[:, :-1]))
        crossings += int(np.count_nonzero(m[:, :, 1:] != m[:, :, :-1]))
        crossings += int(np.count_nonzero(m[1:] != m[:-1]))
        if prev is not None:
            crossings += int(np.count_nonzero(prev != m[0]))
        prev = m[-1]
    live = np.flatnonzero(rows[:, 1] > rows[:, 0])
    if len(live) == 0:
        return None
    slices = slice(max(int(live[0]) - 1, 0), min(int(live[-1]) + 2, n0))
    return _Region(slices, rows, cols, 2 * crossings)


_INPLANE = np.zeros((3, 3, 3), bool)
_INPLANE[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]


class _Buffers:
    """Arrays reused from slab to slab: fresh large arrays cost a page fault per page."""

    def __init__(self):
        self.flat: dict[str, np.ndarray] = {}

    def get(self, name: str, shape, dtype) -> np.ndarray:
        size = int(np.prod(shape))
        buf = self.flat.get(name)
        if buf is None or buf.size < size or buf.dtype != np.dtype(dtype):
            buf = self.flat[name] = np.empty(max(size, 1), dtype)
        return buf[:size].reshape(shape)


def _fill_enclosed_air(field_: np.ndarray, threshold: float, buffers: _Buffers) -> int:
    """Raise air enclosed within each axial slice above the threshold; return voxels changed.

    Airways, sinuses and nostrils are enclosed in the slices that cut them, so
    the skin iso-surface becomes the outer body surface only. Any cavity
    enclosed in 3D is enclosed in every slice through it.
    """
    from scipy import ndimage

    air = np.less_equal(field_, threshold, out=buffers.get("air", field_.shape, bool))
    labels = buffers.get("labels", field_.shape, np.int32)
    n = ndimage.label(air, structure=_INPLANE, output=labels)
    if n == 0:
        return 0
    outside = np.zeros(n + 1, bool)
    for edge in (labels[:, 0, :], labels[:, -1, :], labels[:, :, 0], labels[:, :, -1]):
        outside[np.unique(edge)] = True
    outside[0] = True
    holes = np.take(~outside, labels, out=air)
    field_[holes] = np.float32(threshold + 1.0)
    return int(np.count_nonzero(holes))


class _Chunks:
    """Marching-cubes output gathered slab by slab and pre-decimated in chunks.

    A chunk of about CHUNK_FACES triangles is decimated to its share with its
    open borders kept exactly, so the next chunk still welds onto it; the
    decimator then never holds the whole full-resolution surface, which is
    what bounds the import's memory.
    """

    def __init__(self, affine: np.ndarray, target_faces: int, estimated_faces: int,
                 centre_mm: np.ndarray, worker: DecimationWorker | None = None):
        self.a = affine[:3, :3] / MM
        self.t = affine[:3, 3] / MM - centre_mm
        # scikit-image winds faces with normals toward lower values, and bone and body are
        # higher; a left-handed voxel frame mirrors the winding once more.
        self.flip = np.linalg.det(self.a) > 0
        self.target_faces = target_faces
        # Chunks keep their share of INTERMEDIATE_FACTOR x the target; the final pass
        # takes the whole, so the decimator's memory follows the chunk, not the scan.
        self.keep = min(INTERMEDIATE_FACTOR * target_faces / max(estimated_faces, 1), 1.0)
        self.pending: list[tuple[np.ndarray, np.ndarray, int]] = []
        # (verts, faces) decimated, or (verts, faces, True) sent to the worker and kept
        # until its result comes back (decimated here if the worker dies)
        self.done: list[tuple] = []
        self.raw_faces = 0
        self.seconds_decimation = 0.0
        self.worker = worker

    def add(self, verts: np.ndarray, faces: np.ndarray, first_slice: int):
        self.pending.append((verts, faces, first_slice))
        self.raw_faces += len(faces)
        if sum(len(f) for _, f, _ in self.pending) >= CHUNK_FACES:
            self.flush()

    def flush(self):
        if not self.pending:
            return
        offsets = np.cumsum([0] + [len(v) for v, _, _ in self.pending[:-1]])
        v = np.concatenate([v for v, _, _ in self.pending])
        f = np.concatenate([f + np.int32(o) for (_, f, _), o in zip(self.pending, offsets)])
        seams = np.array([k for _, _, k in self.pending[1:]], np.float32)
        self.pending = []
        if len(seams):
            v, f = _weld_planes(v, f, seams)
        v_mm = v.astype(np.float64) @ self.a.T + self.t
        del v
        if self.flip:
            f = f[:, [0, 2, 1]]
        f = np.ascontiguousarray(f, dtype=np.int32)
        if not (self.target_faces and self.keep < 0.8):
            self.done.append((v_mm, f))
        elif self.worker is not None and self.worker.submit(v_mm, f, 1 - self.keep):
            self.done.append((v_mm, f, True))
        else:
            t = time.perf_counter()
            self.done.append(simplify(v_mm, f, 1 - self.keep))
            self.seconds_decimation += time.perf_counter() - t
        self._take(2)

    def _take(self, most: int):
        """Take the worker's results while more than ``most`` chunks wait on it (or while
        one is ready): this process holds at most that many full-resolution chunks."""
        t = time.perf_counter()
        while self.worker is not None and self.worker.waiting and (
                self.worker.waiting > most or self.worker.ready()):
            k = next(i for i, d in enumerate(self.done) if len(d) == 3)
            got = self.worker.result()
            if got is None:  # the worker died: what it held is decimated here
                self.worker = None
                break
            self.done[k] = got
        if self.worker is None:
            self.done = [simplify(d[0], d[1], 1 - self.keep) if len(d) == 3 else d
                         for d in self.done]
        self.seconds_decimation += time.perf_counter() - t

    def merged(self) -> tuple[np.ndarray, np.ndarray]:
        self.flush()
        self._take(0)
        if not self.done:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
        offsets = np.cumsum([0] + [len(v) for v, _ in self.done[:-1]])
        v = np.concatenate([v for v, _ in self.done])
        f = np.concatenate([f + np.int32(o) for (_, f), o in zip(self.done, offsets)])
        self.done = []
        if len(offsets) > 1:
            # Decimation kept the chunks' open borders as they were: weld the shared ones.
            v, f = _merge_close(v, f, _border_vertices(f), 1e-4 * float(np.abs(self.a).max()))
        return v, f


def _marching_cubes_slabs(hu: np.ndarray, region: _Region, threshold: float, outer_only: bool,
                          body: BodyRegion | None, chunks: _Chunks, start: float,
                          stop: float) -> Step[int]:
    from skimage.measure import marching_cubes

    k0, k1 = region.slices.start, region.slices.stop - 1  # inclusive range of slices
    filled = 0
    buffers = _Buffers()
    starts = list(range(k0, k1, SLAB_SLICES))
    for i, s in enumerate(starts):
        e = min(s + SLAB_SLICES, k1)
        yield Progress(start + (stop - start) * i / len(starts),
                       f"marching cubes, slices {s}-{e} of {hu.shape[0]}")
        rows, cols = region.crop(s, e)
        if rows.stop - rows.start < 2 or cols.stop - cols.start < 2:
            chunks.flush()
            continue
        src = hu[s:e + 1, rows, cols]
        field_ = buffers.get("field", src.shape, np.float32)
        np.copyto(field_, src, casting="unsafe")
        if body is not None:  # outside the body is air, whatever the couch holds
            field_[~body.fine(s, e, rows, cols)] = np.float32(-1024.0)
        if outer_only:
            filled += _fill_enclosed_air(field_, threshold, buffers)
        at_edge = (body is not None or rows.start == 0 or cols.start == 0
                   or rows.stop == hu.shape[1] or cols.stop == hu.shape[2] or s == 0
                   or e == hu.shape[0] - 1)
        # The crop has a margin below the threshold, except where it meets the scan's edge.
        if at_edge and not field_.min() < threshold:
            chunks.flush()  # nothing here: what came before cannot weld to what comes after
            continue
        v, f, _n, _val = marching_cubes(field_, level=threshold, allow_degenerate=False)
        v += np.array([s, rows.start, cols.start], np.float32)
        chunks.add(v, f.astype(np.int32), s)
    return filled


def _merge_close(v: np.ndarray, f: np.ndarray, candidates: np.ndarray, tol: float):
    """Merge candidate vertices closer than ``tol``; drop faces that collapse, unused vertices.

    Two slabs (or chunks) compute a shared vertex from the same two voxels but
    in differently cropped frames, so the copies can differ in the last bit.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    remap = np.arange(len(v), dtype=np.int64)
    if len(candidates) > 1:
        pairs = cKDTree(v[candidates]).query_pairs(tol, output_type="ndarray")
        if len(pairs):
            n = len(candidates)
            g = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])),
                           shape=(n, n))
            _, label = connected_components(g, directed=False)
            first = np.full(label.max() + 1, n)
            np.minimum.at(first, label, np.arange(n))
            remap[candidates] = candidates[first[label]]
    f = remap[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    new_index = np.cumsum(used) - 1
    return v[used], new_index[f].astype(np.int32)


def _border_vertices(f: np.ndarray) -> np.ndarray:
    """Vertices on open edges (edges of one triangle only)."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1).astype(np.int64)
    keys = e[:, 0] << 32 | e[:, 1]
    uniq, counts = np.unique(keys, return_counts=True)
    once = uniq[counts == 1]
    return np.unique(np.concatenate([once >> 32, once & 0xFFFFFFFF]))


def _weld_planes(v: np.ndarray, f: np.ndarray, planes: np.ndarray):
    """Merge the vertices two slabs both made on their shared slice planes."""
    return _merge_close(v, f, np.flatnonzero(np.isin(v[:, 0], planes)), 1e-4)


def _components(n_verts: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = np.concatenate([faces[:, 0], faces[:, 1]])
    b = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_verts, n_verts))
    n, labels = connected_components(graph, directed=False)
    return n, labels[faces[:, 0]]


def signed_volumes(verts: np.ndarray, faces: np.ndarray, face_labels: np.ndarray, n: int):
    """Enclosed volume per component, positive for outward normals.

    Taken about each component's own centre, so an open sheet (a couch cut by
    the field of view) encloses about nothing, whatever its distance from the origin.
    """
    counts = np.maximum(np.bincount(face_labels, minlength=n), 1)
    centre = np.zeros((n, 3))
    for i in range(3):
        centre[:, i] = np.bincount(face_labels, verts[faces[:, 0], i], minlength=n) / counts
    vol6 = np.zeros(n)
    for s in range(0, len(faces), 1 << 18):  # in blocks: (F, 3, 3) float64 at once is large
        f, lab = faces[s:s + (1 << 18)], face_labels[s:s + (1 << 18)]
        c = centre[lab]
        p0, p1, p2 = (verts[f[:, i]].astype(np.float64) - c for i in range(3))
        vol6 += np.bincount(lab, np.einsum("ij,ij->i", p0, np.cross(p1, p2)), minlength=n)
    return vol6 / 6.0


def _remove_small_pieces(verts_mm, faces, outer_only: bool, min_fraction: float):
    n, face_labels = _components(len(verts_mm), faces)
    counts = np.bincount(face_labels, minlength=n)
    if outer_only:
        # The body encloses far more than any couch, cable or speck.
        size = np.abs(signed_volumes(verts_mm, faces, face_labels, n))
        keep = size >= 0.2 * size.max()
    else:
        keep = counts >= max(min_fraction * counts.max(), 64)
    kept_faces = faces[keep[face_labels]]
    used = np.zeros(len(verts_mm), bool)
    used[kept_faces.ravel()] = True
    new_index = (np.cumsum(used) - 1).astype(faces.dtype)
    removed = int(n - keep.sum())
    return verts_mm[used], new_index[kept_faces], removed, int(counts[~keep].sum())


def decimate(verts: np.ndarray, faces: np.ndarray, target_faces: int):
    """Quadric decimation to about ``target_faces`` triangles (fast-simplification)."""
    import fast_simplification

    if target_faces <= 0 or len(faces) <= target_faces:
        return verts, faces
    reduction = 1.0 - target_faces / len(faces)
    centre = verts.mean(axis=0)  # small coordinates keep float32 quadrics accurate
    v, f = fast_simplification.simplify((verts - centre).astype(np.float32),
                                        faces.astype(np.int32), target_reduction=reduction,
                                        agg=AGG)
    return v + centre, f


def iso_surface(vol: Volume, threshold: float, name: str, *, outer_only: bool,
                target_faces: int, min_piece_fraction: float = 0.002,
                body: BodyRegion | None = None,
                worker: DecimationWorker | None = None) -> Step[Surface]:
    """One iso-surface in world metres, cleaned and decimated (generator: yields Progress).

    ``outer_only`` keeps only the outer body surface: air enclosed in a slice is
    filled and only pieces enclosing a body-sized volume are kept (the skin).
    Otherwise pieces smaller than ``min_piece_fraction`` of the largest are
    removed (noise, specks of calcification). With ``body``, only what lies in
    the body region is taken (see BodyRegion).
    """
    t0 = time.perf_counter()
    hu, affine = _axial_first(vol)
    yield Progress(0.0, f"{name}: finding the {threshold:g} HU region")
    region = _region(hu, threshold, body)
    lo, hi = float(vol.hu.min()), float(vol.hu.max())
    if region is None or lo >= threshold:
        raise FaceTissueError(
            f"{vol.source}: no {name} surface at {threshold:g} HU: the scan's values are "
            f"{lo:.0f} to {hi:.0f} HU, so nothing is {'above' if region is None else 'below'} "
            "the threshold. Choose a threshold inside that range.")
    rows, cols = region.crop(region.slices.start, region.slices.stop - 1)
    mid = np.array([(b.start + b.stop) / 2 for b in (region.slices, rows, cols)])
    centre_mm = (affine[:3, :3] @ mid + affine[:3, 3]) / MM  # keeps decimation coordinates small
    chunks = _Chunks(affine, target_faces, region.estimated_faces, centre_mm, worker)
    filled = yield from _marching_cubes_slabs(hu, region, threshold, outer_only, body, chunks,
                                              0.02, 0.45)
    v_mm, f = chunks.merged()
    raw_faces = chunks.raw_faces
    t_mc = time.perf_counter()
    if len(f) < 4:
        raise FaceTissueError(f"{vol.source}: no {name} surface at {threshold:g} HU")
    yield Progress(0.45, f"{name}: removing small pieces from {len(f):,} triangles")
    v_mm, f, removed, removed_faces = _remove_small_pieces(v_mm, f, outer_only, min_piece_fraction)
    if not len(f):  # specks only: no surface, not an empty one
        raise FaceTissueError(
            f"{vol.source}: no {name} surface at {threshold:g} HU, only {removed} small "
            f"piece(s) of {removed_faces:,} triangles in all: choose a threshold inside the "
            f"{name}'s values")
    t_clean = time.perf_counter()
    yield Progress(0.5, f"{name}: decimating {len(f):,} to {target_faces:,} triangles"
                   if target_faces and len(f) > target_faces else f"{name}: {len(f):,} triangles")
    v_mm, f = decimate(v_mm, f, target_faces)
    # Collapsing a thin bridge can cut a sliver loose: clean once more.
    v_mm, f, removed2, removed_faces2 = _remove_small_pieces(v_mm, f, outer_only,
                                                             min_piece_fraction)
    removed, removed_faces = removed + removed2, removed_faces + removed_faces2
    t_dec = time.perf_counter()
    stats = {
        "marching_cubes_triangles": raw_faces,
        "pieces_removed": removed,
        "triangles_removed": removed_faces,
        "enclosed_air_voxels_filled": filled,
        "triangles": int(len(f)),
        "vertices": int(len(v_mm)),
        "seconds_iso_surface": t_mc - t0 - chunks.seconds_decimation,
        "seconds_cleanup": t_clean - t_mc,
        "seconds_decimation": t_dec - t_clean + chunks.seconds_decimation,
    }
    yield Progress(1.0, f"{name}: {len(f):,} triangles")
    return Surface(name, ((np.asarray(v_mm, np.float64) + centre_mm) * MM).astype(np.float32),
                   np.ascontiguousarray(f, dtype=np.int32), float(threshold), stats)
