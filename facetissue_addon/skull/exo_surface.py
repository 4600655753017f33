"""Step 2, the skull exo-surface (section 3.3 of the report): the height map's bad cells
filled from their neighbours, the least bad first (``fill_by_badness``, the report's way)
or by a biharmonic inpainting (``fill_biharmonic``), and the closed grid mesh over it."""

from __future__ import annotations

import numpy as np

from ..cholesky import factor_spd
from ..errors import FaceTissueError
from .heightmap import CylinderFrame, hole_rims

# -- closing holes -------------------------------------------------------------------------

def _neighbour_sum(values: np.ndarray, wrap: bool) -> np.ndarray:
    """Sum over the 8 neighbours; theta wraps on a full circle, heights do not."""
    padded = np.pad(values, ((1, 1), (0, 0)))
    padded = np.pad(padded, ((0, 0), (1, 1)), mode="wrap" if wrap else "constant")
    h, w = values.shape
    total = np.zeros_like(values)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            if dr == 1 and dc == 1:
                continue
            total += padded[dr:dr + h, dc:dc + w]
    return total


def fill_by_badness(radius: np.ndarray, bad: np.ndarray, wrap: bool) -> np.ndarray:
    """Section 3.3: bad cells, least bad first, take the mean of their valid neighbours.

    Badness is the number of bad neighbours. Each round fills the bad cells of the
    lowest badness that have a valid neighbour, until none are left.
    """
    r = np.where(bad, 0.0, radius).astype(np.float64)
    bad = bad.copy()
    if bad.all():
        raise FaceTissueError("every cell of the height map is bad: nothing to fill from")
    while bad.any():
        valid = (~bad).astype(np.float64)
        n_valid = _neighbour_sum(valid, wrap)
        candidates = bad & (n_valid > 0)
        if not candidates.any():
            raise FaceTissueError("bad cells with no path to a valid cell remain")
        badness = 8 - n_valid
        least = badness[candidates].min()
        take = candidates & (badness == least)
        r[take] = (_neighbour_sum(r * valid, wrap)[take] / n_valid[take])
        bad[take] = False
    return r.astype(np.float32)


def _neumann_laplacian(n: int):
    """The 1D second difference with half-sample reflection at both ends (scipy.ndimage's
    ``laplace`` in its default mode), as a sparse matrix: symmetric, constants its null space."""
    from scipy import sparse

    main = np.full(n, -2.0)
    main[[0, -1]] += 1.0
    return sparse.diags([np.ones(n - 1), main, np.ones(n - 1)], [-1, 0, 1], format="csr")


def _biharmonic_system(shape: tuple[int, int]):
    """The grid's biharmonic operator, the square of its reflecting Laplacian: row i is the
    13-point stencil Damelin and Hoang's inpainting (scikit-image) puts at cell i."""
    from scipy import sparse

    rows, cols = shape
    lap = (sparse.kron(_neumann_laplacian(rows), sparse.identity(cols))
           + sparse.kron(sparse.identity(rows), _neumann_laplacian(cols))).tocsr()
    return (lap @ lap).tocsr()


def fill_biharmonic(radius: np.ndarray, bad: np.ndarray, wrap: bool) -> np.ndarray:
    """A smooth inpainting of the bad cells, theta wrapping around: the biharmonic one of
    scikit-image (Damelin and Hoang 2018), with its equations solved as what they are.

    The bad cells' equations are (L^2)[bad, bad] u = -(L^2)[bad, good] r, with L the
    reflecting Laplacian: the Gram matrix of L's bad columns, so symmetric and positive
    definite while one cell is good. A symmetric ordering and no pivoting then factor it
    with a third less fill than scikit-image's general LU, in a quarter of the time on a
    head's 171k unknowns (the same cells to float32, but a few at its last bit).
    """
    if bad.all():
        raise FaceTissueError("every cell of the height map is bad: nothing to fill from")
    if not bad.any():
        return radius.astype(np.float32)
    # a full circle is padded by a quarter turn each side, so the seam lies inside
    pad = radius.shape[1] // 4 if wrap else 0
    img = np.pad(radius.astype(np.float64), ((0, 0), (pad, pad)), mode="wrap").ravel()
    mask = np.pad(bad, ((0, 0), (pad, pad)), mode="wrap").ravel()
    unknown, known = np.flatnonzero(mask), np.flatnonzero(~mask)
    system = _biharmonic_system((radius.shape[0], radius.shape[1] + 2 * pad))[unknown]
    rhs = -(system[:, known] @ img[known])
    factor = factor_spd(system[:, unknown])
    # clipped to the good cells' range as scikit-image does: rows with no good cell overshoot
    img[unknown] = np.clip(factor.solve(rhs), img[known].min(), img[known].max())
    return img.reshape(radius.shape[0], -1)[:, pad:pad + radius.shape[1]].astype(np.float32)


# -- the exo-surface mesh --------------------------------------------------------------------

def grid_mesh(radius: np.ndarray, frame: CylinderFrame, keep: np.ndarray | None = None,
              caps: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and outward triangles (F, 3) over the kept cells, seam welded.

    A cell is kept where ``keep`` is true and its radius is positive; triangles with a
    vertex in a dropped cell are dropped; unused vertices are removed. On a full
    circle, ``caps`` closes the top and bottom rows with a flat fan to the axis, so
    the surface is closed where the cylinder cannot see (the crown, the skull base).
    """
    rows, cols = radius.shape
    ok = radius > 0 if keep is None else keep & (radius > 0)
    idx = np.arange(rows * cols).reshape(rows, cols)
    c_next = np.roll(idx, -1, axis=1)
    last = cols if frame.full_circle else cols - 1
    a, b = idx[:-1, :last], c_next[:-1, :last]  # (r, c), (r, c+1)
    c, d = idx[1:, :last], c_next[1:, :last]  # (r+1, c), (r+1, c+1)
    # theta x z points outward, so (r,c) (r,c+1) (r+1,c) and (r,c+1) (r+1,c+1) (r+1,c)
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)])
    pts = frame.points(radius.astype(np.float64)).reshape(-1, 3)
    flat_ok = ok.ravel()
    if caps and frame.full_circle:
        z = frame.heights()
        centres = np.array([[*frame.center, z[0]], [*frame.center, z[-1]]])
        bottom, top = rows * cols, rows * cols + 1
        ring_b, ring_t = idx[0], idx[-1]
        fans = np.concatenate([
            np.stack([np.full(cols, bottom), np.roll(ring_b, -1), ring_b], -1),  # faces down
            np.stack([np.full(cols, top), ring_t, np.roll(ring_t, -1)], -1)])  # faces up
        tris = np.concatenate([tris, fans])
        pts = np.concatenate([pts, centres])
        flat_ok = np.concatenate([flat_ok, [True, True]])
    tris = tris[flat_ok[tris].all(axis=1)]
    used = np.zeros(len(pts), bool)
    used[tris.ravel()] = True
    new_index = np.cumsum(used) - 1
    return pts[used].astype(np.float32), new_index[tris].astype(np.int32)


FILLS = ("BIHARMONIC", "BADNESS")


def exo_surface(radius: np.ndarray, frame: CylinderFrame, fill: str = "BIHARMONIC",
                painted: np.ndarray | None = None, keep: np.ndarray | None = None):
    """The closed exo-surface of a height map: (vertices, triangles, cells filled).

    Every fill recomputes the holes and their rims, and the cells ``painted`` in the
    bad mask; cells not in ``keep`` (the use mask) are left out of the surface. Bad cells
    left out are filled too, though not kept: as data, a hole's zero radius would pull
    the kept cells beside it toward the axis. The count is of the cells kept.
    """
    if fill not in FILLS:
        raise FaceTissueError(f"unknown fill {fill!r}: use one of {', '.join(FILLS)}")
    bad = hole_rims(radius, frame)
    if painted is not None:
        bad |= painted
    fill_cells = fill_biharmonic if fill == "BIHARMONIC" else fill_by_badness
    filled = fill_cells(radius, bad, frame.full_circle)
    if keep is not None:
        filled = np.where(keep, filled, 0.0)
        bad &= keep
    verts, tris = grid_mesh(filled, frame, keep)
    return verts, tris, int(bad.sum())
