"""Bone and skin iso-surfaces from a CT volume: marching cubes, cleanup, decimation.

Marching cubes runs slab by slab over the threshold's bounding box: memory
stays near the int16 volume, progress moves, and a cancel lands between slabs.
Slab seams are welded exactly (both slabs interpolate the same shared edges).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import FaceTissueError
from .progress import Progress, Step
from .volume import MM, Volume

SLAB_SLICES = 32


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


def _bounding_box(hu: np.ndarray, threshold: float) -> tuple[slice, slice, slice] | None:
    any0 = np.zeros(hu.shape[0], bool)
    any1 = np.zeros(hu.shape[1], bool)
    any2 = np.zeros(hu.shape[2], bool)
    for s in range(0, hu.shape[0], SLAB_SLICES):
        m = hu[s:s + SLAB_SLICES] > threshold
        any0[s:s + SLAB_SLICES] = m.any(axis=(1, 2))
        any1 |= m.any(axis=(0, 2))
        any2 |= m.any(axis=(0, 1))
    if not any0.any():
        return None
    box = []
    for a, n in zip((any0, any1, any2), hu.shape):
        idx = np.flatnonzero(a)
        box.append(slice(max(idx[0] - 1, 0), min(idx[-1] + 2, n)))
    return tuple(box)


_INPLANE = np.zeros((3, 3, 3), bool)
_INPLANE[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]


def _fill_enclosed_air(field_: np.ndarray, threshold: float) -> int:
    """Raise air enclosed within each axial slice above the threshold; return voxels changed.

    Airways, sinuses and nostrils are enclosed in the slices that cut them, so
    the skin iso-surface becomes the outer body surface only. Any cavity
    enclosed in 3D is enclosed in every slice through it.
    """
    from scipy import ndimage

    air = field_ <= threshold
    labels, n = ndimage.label(air, structure=_INPLANE)
    if n == 0:
        return 0
    outside = np.zeros(n + 1, bool)
    for edge in (labels[:, 0, :], labels[:, -1, :], labels[:, :, 0], labels[:, :, -1]):
        outside[np.unique(edge)] = True
    outside[0] = True
    holes = ~outside[labels]
    field_[holes] = np.float32(threshold + 1.0)
    return int(holes.sum())


def _marching_cubes_slabs(hu: np.ndarray, box, threshold: float, outer_only: bool,
                          start: float, stop: float) -> Step[tuple[np.ndarray, np.ndarray, int]]:
    from skimage.measure import marching_cubes

    k0, k1 = box[0].start, box[0].stop - 1  # inclusive range of slices
    offsets = np.array([0, box[1].start, box[2].start], np.float32)
    verts, faces, seams = [], [], []
    n_verts = 0
    filled = 0
    starts = list(range(k0, k1, SLAB_SLICES))
    for i, s in enumerate(starts):
        e = min(s + SLAB_SLICES, k1)
        yield Progress(start + (stop - start) * i / len(starts),
                       f"marching cubes, slices {s}-{e} of {hu.shape[0]}")
        field_ = hu[s:e + 1, box[1], box[2]].astype(np.float32)
        if outer_only:
            filled += _fill_enclosed_air(field_, threshold)
        if not (field_.min() < threshold < field_.max()):
            continue
        v, f, _n, _val = marching_cubes(field_, level=threshold, allow_degenerate=False)
        v += offsets
        v[:, 0] += s
        verts.append(v)
        faces.append(f.astype(np.int32) + np.int32(n_verts))
        n_verts += len(v)
        if s > k0:
            seams.append(s)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), filled
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    if seams:
        v, f = _weld_planes(v, f, np.array(seams, np.float32))
    return v, f, filled


def _weld_planes(v: np.ndarray, f: np.ndarray, planes: np.ndarray):
    """Merge the vertices two slabs both made on their shared slice planes."""
    on_seam = np.isin(v[:, 0], planes)
    idx = np.flatnonzero(on_seam)
    # One int64 key per position: slice (< 2^11), row and column in 1/4096 voxel (< 2^22 each).
    q = np.round(v[idx].astype(np.float64) * [1.0, 4096.0, 4096.0]).astype(np.int64)
    keys = (q[:, 0] << 44) | (q[:, 1] << 22) | q[:, 2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    remap = np.arange(len(v), dtype=f.dtype)
    remap[idx] = idx[first[inverse.ravel()]]
    f = remap[f]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    new_index = (np.cumsum(used) - 1).astype(f.dtype)
    return v[used], new_index[f]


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
    tri = verts[faces].astype(np.float64)  # (F, 3, 3)
    counts = np.maximum(np.bincount(face_labels, minlength=n), 1)
    centre = np.stack([np.bincount(face_labels, tri[:, :, i].mean(axis=1), minlength=n)
                       for i in range(3)], axis=1) / counts[:, None]
    tri -= centre[face_labels][:, None, :]
    vol6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    return np.bincount(face_labels, vol6, minlength=n) / 6.0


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
    # agg=8 halves the time of the default 7 at the same error (measured on head CTs).
    v, f = fast_simplification.simplify((verts - centre).astype(np.float32),
                                        faces.astype(np.int32), target_reduction=reduction, agg=8)
    return v + centre, f


def iso_surface(vol: Volume, threshold: float, name: str, *, outer_only: bool,
                target_faces: int, min_piece_fraction: float = 0.002) -> Step[Surface]:
    """One iso-surface in world metres, cleaned and decimated (generator: yields Progress).

    ``outer_only`` keeps only the outer body surface: air enclosed in a slice is
    filled and only pieces enclosing a body-sized volume are kept (the skin).
    Otherwise pieces smaller than ``min_piece_fraction`` of the largest are
    removed (noise, specks of calcification).
    """
    t0 = time.perf_counter()
    hu, affine = _axial_first(vol)
    yield Progress(0.0, f"{name}: finding the {threshold:g} HU region")
    box = _bounding_box(hu, threshold)
    lo, hi = float(vol.hu.min()), float(vol.hu.max())
    if box is None or lo >= threshold:
        raise FaceTissueError(
            f"{vol.source}: no {name} surface at {threshold:g} HU: the scan's values are "
            f"{lo:.0f} to {hi:.0f} HU, so nothing is {'above' if box is None else 'below'} "
            "the threshold. Choose a threshold inside that range.")
    v, f, filled = yield from _marching_cubes_slabs(hu, box, threshold, outer_only, 0.02, 0.45)
    t_mc = time.perf_counter()
    if len(f) < 4:
        raise FaceTissueError(f"{vol.source}: no {name} surface at {threshold:g} HU")
    yield Progress(0.45, f"{name}: removing small pieces from {len(f):,} triangles")
    a = affine[:3, :3] / MM
    v_mm = (v @ a.T.astype(np.float32)) + (affine[:3, 3] / MM).astype(np.float32)
    del v
    if np.linalg.det(a) < 0:  # a left-handed voxel frame mirrors the winding
        f = f[:, [0, 2, 1]]
    # scikit-image winds faces with normals toward lower values; bone and body are higher.
    f = f[:, [0, 2, 1]]
    raw_faces = len(f)
    v_mm, f, removed, removed_faces = _remove_small_pieces(v_mm, f, outer_only, min_piece_fraction)
    t_clean = time.perf_counter()
    yield Progress(0.5, f"{name}: decimating {len(f):,} to {target_faces:,} triangles"
                   if target_faces and len(f) > target_faces else f"{name}: {len(f):,} triangles")
    v_mm, f = decimate(v_mm, f, target_faces)
    t_dec = time.perf_counter()
    stats = {
        "marching_cubes_triangles": raw_faces,
        "pieces_removed": removed,
        "triangles_removed": removed_faces,
        "enclosed_air_voxels_filled": filled,
        "triangles": int(len(f)),
        "vertices": int(len(v_mm)),
        "seconds_marching_cubes": t_mc - t0,
        "seconds_cleanup": t_clean - t_mc,
        "seconds_decimation": t_dec - t_clean,
    }
    yield Progress(1.0, f"{name}: {len(f):,} triangles")
    return Surface(name, (np.asarray(v_mm, np.float64) * MM).astype(np.float32),
                   np.ascontiguousarray(f, dtype=np.int32), float(threshold), stats)
