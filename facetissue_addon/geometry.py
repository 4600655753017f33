"""Small geometry shared by the steps: points in triangles."""

from itertools import chain
from operator import itemgetter

import numpy as np


def bvh_closest(tree, points: np.ndarray, within=None) -> np.ndarray:
    """(K, 2, 3): each point's closest point on a BVHTree's surface and that face's normal.
    ``within``: a distance most points are known to be within (a number, or one for each
    point), searched first (the tree then prunes most of its nodes); a point farther
    searches within four and sixteen times that, then all of it. The same points either
    way."""
    find = tree.find_nearest
    # BVHTree answers one point at a time: plain tuples in and out, and map's loop, keep
    # the Python around the queries small (numpy rows made into Vectors, one by one,
    # cost as much again)
    listed = np.asarray(points, np.float64).tolist()
    if within is None:
        found = list(map(find, listed))
    else:
        reach = np.broadcast_to(np.asarray(within, np.float64), (len(listed),))
        found = list(map(find, listed, reach.tolist()))
        # (a search of all of a fine exo-surface costs as much as a hundred near ones)
        for times in (4.0, 16.0, None):
            far = [k for k, f in enumerate(found) if f[0] is None]
            if not far:
                break
            for k in far:
                found[k] = find(listed[k]) if times is None else find(listed[k],
                                                                       times * reach[k])
    # one stream of floats: numpy takes a list of Vector pairs apart six times slower
    return np.fromiter(chain.from_iterable(chain.from_iterable(map(itemgetter(0, 1), found))),
                       np.float64, 6 * len(found)).reshape(-1, 2, 3)


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points (K, 3) in their triangles (K, 3, 3), clipped in."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1 - v - w, v, w], axis=1), 0.0, 1.0)
    return bary / bary.sum(axis=1, keepdims=True)


def closest_on_mesh(vertices: np.ndarray, triangles: np.ndarray, candidates: int = 4):
    """A function: points (K, 3) -> (triangle, barycentrics) of their closest mesh points.

    Vectorised for the millions of texels: each point tries the ``candidates``
    triangles whose centroids are nearest it, projected and clipped onto each, and
    keeps the closest. On a scan denser than its distance to the face (an adapted
    face lies on its target) that is the closest point.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    corners = v[tri]
    tree = cKDTree(corners.mean(axis=1))
    k = min(candidates, len(tri))

    def closest(points: np.ndarray):
        points = np.asarray(points, np.float64)
        _d, index = tree.query(points, k=k)
        index = index.reshape(len(points), k)
        best = np.full(len(points), np.inf)
        best_tri = index[:, 0].copy()
        best_bary = np.zeros((len(points), 3))
        for j in range(k):
            t = index[:, j]
            bary = barycentric(points, corners[t])
            d = np.linalg.norm(np.einsum("kj,kjc->kc", bary, corners[t]) - points, axis=1)
            better = d < best
            best[better], best_tri[better], best_bary[better] = d[better], t[better], bary[better]
        return best_tri, best_bary

    return closest


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (3, ...) arrays, coordinates first (a row array's ``.T``): the
    same products and differences as ``np.cross``, without its axis bookkeeping, which
    costs more than the arithmetic on small arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= a[2] * b[1]
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= a[0] * b[2]
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= a[1] * b[0]
    return out


def welded(vertices: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """(N,) for each vertex the first one at its place (itself when alone): the one vertex
    that formats splitting a surface (STL's every triangle, glTF's UV seams) made many.
    ``tolerance`` 0: the same coordinates exactly, else within a grid of that step."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    keys = v if tolerance <= 0 else np.round(v / tolerance)
    out = np.arange(len(v))
    # one number per vertex, the same for copies: only vertices sharing it are compared
    # row by row (most meshes have no copies, and a row-wise unique of all is slow)
    k = keys @ np.array([1.0, np.sqrt(2.0), np.pi])
    order = np.argsort(k, kind="stable")
    same_k = k[order][1:] == k[order][:-1]
    shared = np.zeros(len(v), bool)
    shared[order[1:][same_k]] = shared[order[:-1][same_k]] = True
    if shared.any():
        rows = np.flatnonzero(shared)
        _u, first, same = np.unique(keys[rows], axis=0, return_index=True,
                                    return_inverse=True)
        out[rows] = rows[first[same.ravel()]]
    return out


def largest_piece(vertices: np.ndarray, triangles: np.ndarray,
                  tolerance: float = 1e-7) -> tuple[np.ndarray, int]:
    """(kept vertices mask, number of pieces dropped): the largest connected piece of a
    mesh (by triangle count), vertices at one place joined (STL and OBJ split them)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    if not len(t):
        return np.zeros(len(v), bool), 0
    same = welded(v, tolerance)
    tt = same[t]
    n = len(v)
    a = np.concatenate([tt[:, 0], tt[:, 1]])
    b = np.concatenate([tt[:, 1], tt[:, 2]])
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    used = np.zeros(n, bool)
    used[tt.ravel()] = True
    tri_label = label[tt[:, 0]]
    sizes = np.bincount(tri_label, minlength=count)
    best = int(np.argmax(sizes))
    pieces = int(np.count_nonzero(sizes))
    return label[same] == best, pieces - 1
