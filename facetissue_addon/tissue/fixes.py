"""Inverted prisms fixed: the report's uniform scaling (``fix_by_scaling``) and, as its
future work asks, a local fix that keeps the thickness (``fix_locally``): pillars turned
at their length, inner points slid along the exo-surface, shortening only as the last
resort.
"""

import time
from dataclasses import dataclass

import numpy as np

from ..errors import FaceTissueError
from ..geometry import bvh_closest
from ..progress import Progress, Step, run, scaled
from ..threads import one_blas_thread
from ..worker import WAIT, Worker
from .prisms import Topology, fan_fronts, inverted_prisms, topology

# -- fixing inverted prisms --------------------------------------------------------------------

# A fix leaves every corner at least this proper: the sine of the angle between a pillar
# and its triangle's plane. Far above what float32 rounding of the stored mesh can undo
# (about 1e-6 for millimetre triangles of 0.2 m faces), so the mesh written has no
# inverted prism when the fix's arrays have none.
MARGIN = 1e-3
KEEPS = ("THICKNESS", "BONE")


def _last_cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """np.cross along the last axis, broadcast, to the last bit (the same products and
    differences as geometry.cross), without np.cross's axis bookkeeping: untangle calls
    it thousands of times on a few hundred rows, where that costs more than the
    arithmetic."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    np.multiply(u[..., 1], v[..., 2], out=out[..., 0])
    out[..., 0] -= u[..., 2] * v[..., 1]
    np.multiply(u[..., 2], v[..., 0], out=out[..., 1])
    out[..., 1] -= u[..., 0] * v[..., 2]
    np.multiply(u[..., 0], v[..., 1], out=out[..., 2])
    out[..., 2] -= u[..., 1] * v[..., 0]
    return out


def relative_jacobians(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 6) corner Jacobians over |triangle normal| x |pillar|: the sine of each
    pillar's angle to its triangle's plane (positive when proper)."""
    a, b, c, pillars, lengths = _corners_and_pillars(outer, inner, triangles)
    ai, bi, ci = (np.take(inner, triangles[:, k], axis=0) for k in range(3))
    return np.stack(_sines(_last_cross(b - a, c - a), pillars, lengths)
                    + _sines(_last_cross(bi - ai, ci - ai), pillars, lengths), axis=1)


def _corners_and_pillars(outer, inner, triangles):
    """The face triangles' corners, the pillars from ``inner`` at each and their lengths."""
    a, b, c = (np.take(outer, triangles[:, k], axis=0) for k in range(3))
    pillars = [corner - np.take(inner, triangles[:, k], axis=0)
               for k, corner in enumerate((a, b, c))]
    return a, b, c, pillars, [np.linalg.norm(p, axis=1) for p in pillars]


def _sines(normal, pillars, lengths):
    ln = np.linalg.norm(normal, axis=1)
    return [np.einsum("ij,ij->i", normal, p) / np.maximum(ln * lp, 1e-300)
            for p, lp in zip(pillars, lengths)]


MID_LAYER = 0.5  # the fascia's place down each pillar in the mass-spring model


def _improper(outer, inner, triangles, margin=MARGIN):
    """Prisms a fix must still right: any corner below ``margin``, the corners of the
    triangle half way down the pillars included, so the two layers the mass-spring
    model splits each prism into are proper too."""
    bad = (relative_jacobians(outer, inner, triangles) <= margin).any(axis=1)
    mid = outer + MID_LAYER * (inner - outer)
    # the middle triangle's corners only (its face triangle's are the prism's own)
    _a, _b, _c, pillars, lengths = _corners_and_pillars(outer, mid, triangles)
    am, bm, cm = (np.take(mid, triangles[:, k], axis=0) for k in range(3))
    low = np.stack(_sines(_last_cross(bm - am, cm - am), pillars, lengths), axis=1)
    return bad | (low <= margin).any(axis=1)


def stored_inverted(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Inverted prisms as the mesh will store them (float32), as Check Prisms finds them."""
    o32 = np.asarray(outer, np.float32).astype(np.float64)
    i32 = np.asarray(inner, np.float32).astype(np.float64)
    return inverted_prisms(o32, i32, triangles)


class Wall:
    """The exo-surface for the fixes: closest points, and rays (mathutils' BVHTree)."""

    def __init__(self, bvh, near: float | None = None):
        self._bvh, self.near = bvh, near
        self._cast = bvh.ray_cast

    def within(self, near: float) -> "Wall":
        """The same wall, its closest points searched within ``near`` first: the tree
        then prunes most of its nodes (3x faster on a head's exo-surface); points
        farther away search it all. The same points either way."""
        return Wall(self._bvh, near)

    def project(self, points: np.ndarray, within: np.ndarray | None = None) -> np.ndarray:
        """Closest points; ``within``: a bound on each point's distance, when known."""
        return bvh_closest(self._bvh, points, self.near if within is None else within)[:, 0]

    def cast(self, origins: np.ndarray, directions: np.ndarray):
        """Front-facing hits along each ray: (points, found)."""
        from mathutils import Vector

        cast = self._cast
        out = np.asarray(origins, np.float64).copy()
        found = np.zeros(len(out), bool)
        for k, (o, d) in enumerate(zip(out.tolist(), np.asarray(directions).tolist())):
            hit = cast(Vector(o), Vector(d))
            if hit[0] is not None and hit[1].dot(Vector(d)) < 0:
                out[k] = hit[0]
                found[k] = True
        return out, found


@dataclass
class Fix:
    inner: np.ndarray
    before: int  # inverted prisms
    after: int  # as the mesh stores them (float32)
    mean_before: float  # metres
    mean_after: float
    scale: float = 1.0  # SCALE: the factor applied to every thickness
    unfixable: int = 0  # prisms whose face triangle no pillar change can right
    turned: int = 0  # LOCAL: pillars that changed direction
    off_wall: int = 0  # of those, inner points left off the exo-surface
    off_wall_median: float = 0.0  # metres
    off_wall_max: float = 0.0
    shortened: int = 0  # pillars shortened as the last resort
    shortened_by: float = 0.0  # their mean shortening, a fraction of their length

    @property
    def summary(self) -> str:
        text = (f"{self.before} -> {self.after} inverted prisms, mean thickness "
                f"{self.mean_before * 1000:.2f} -> {self.mean_after * 1000:.2f} mm")
        if self.scale != 1.0:
            text += f" (all thickness x{self.scale:.3f})"
        if self.turned:
            text += f"; {self.turned} pillars turned"
            if self.off_wall:
                text += (f", {self.off_wall} of their inner points kept off the exo-surface to "
                         f"keep their thickness ({self.off_wall_median * 1000:.1f} mm median, "
                         f"{self.off_wall_max * 1000:.1f} mm at most)")
        if self.shortened:
            text += (f"; {self.shortened} pillars shortened as a last resort, by "
                     f"{self.shortened_by:.0%} on average")
        if self.unfixable:
            text += (f"; {self.unfixable} cannot be fixed by moving inner points (their face "
                     "triangle is degenerate, or the face folds over itself there: smooth the "
                     "face and build again)")
        return text


def _pillar_lengths(outer, inner):
    return np.linalg.norm(outer - inner, axis=1)


def _unfixable(outer, inner, triangles):
    """Prisms no pillar can right: their face triangle has no area (all six Jacobians
    are zero whatever the inner points do)."""
    p = outer[triangles]
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    scale = np.maximum(np.max(np.ptp(outer, axis=0)), 1e-300) ** 2
    return area <= 1e-12 * scale


def fix_by_scaling(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray) -> Fix:
    """The report's way: shrink every pillar by one factor until no prism is inverted.

    Pillars keep their direction and their length ratios. Steps of 5% as in the
    report, then bisection to the largest factor that works (with MARGIN, so the
    stored mesh agrees).
    """
    before = inverted_prisms(outer, inner, triangles)
    unfixable = _unfixable(outer, inner, triangles)
    pillars = outer - inner
    mean = float(_pillar_lengths(outer, inner).mean())

    def inverted_at(s):
        return int(np.count_nonzero(_improper(outer, outer - s * pillars, triangles)
                                    & ~unfixable))

    good, bad = 1.0, None
    if inverted_at(1.0):
        bad, good = 1.0, 0.95
        while inverted_at(good) and good > 1e-3:
            bad, good = good, good * 0.95
        for _ in range(30):
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if not inverted_at(mid) else (good, mid)
    new_inner = outer - good * pillars
    return Fix(new_inner, int(before.sum()),
               int(stored_inverted(outer, new_inner, triangles).sum()), mean,
               float(_pillar_lengths(outer, new_inner).mean()), good, int(unfixable.sum()))


def _face_normals(outer, triangles):
    p = outer[triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def relax_on_wall(*args, **kwargs) -> np.ndarray:
    """``relax_on_wall_step`` run to its end."""
    return run(relax_on_wall_step(*args, **kwargs))


def relax_on_wall_step(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray,
                       topo: Topology, wall: Wall, on_wall: np.ndarray, length: np.ndarray,
                       rings: int = 12, iterations: int = 100) -> Step[np.ndarray]:
    """Inner points slid along the wall, each pillar keeping its length: a Laplacian
    relaxation of the inner points of the inverted prisms and rings around them, put
    back on the wall where it meets the sphere of each pillar's length. Untangles the
    small folds of a fine face (decimation noise under thick tissue); a step that
    makes things worse is never kept. Boundary vertices move along the boundary only.
    """
    n = len(outer)
    rows, cols = topo.rows, topo.cols
    boundary = np.zeros(n, bool)
    edges = topo.boundary
    boundary[edges.ravel()] = True
    both = np.concatenate([edges, edges[:, ::-1]])
    inside = ~boundary[rows]
    rows = np.concatenate([rows[inside], both[:, 0]])
    cols = np.concatenate([cols[inside], both[:, 1]])
    degree = np.bincount(rows, minlength=n).astype(np.float64)
    q = inner.copy()
    bad = _improper(outer, q, triangles)
    best, best_count = q.copy(), int(bad.sum())
    region = np.zeros(n, bool)
    region[triangles[bad].ravel()] = True
    for ring in range(rings):
        if not best_count:
            break
        yield Progress(ring / rings, f"sliding inner points along the exo-surface, ring {ring + 1}")
        region[cols[region[rows]]] = True
        moving = region & (degree > 0) & on_wall
        if not moving.any():  # no inner point of the region on the wall: grow it
            continue
        edge = moving[rows]
        r_rows, r_cols = rows[edge], cols[edge]
        stale = 0
        for it in range(iterations):
            mean = np.stack([np.bincount(r_rows, q[r_cols, k], n) for k in range(3)], 1)
            mean /= np.maximum(degree, 1.0)[:, None]
            q[moving] = 0.5 * q[moving] + 0.5 * mean[moving]
            if it % 20 == 19:
                q[moving] = on_wall_at_length(outer[moving], q[moving], length[moving], wall,
                                              iterations=6)
                count = int(_improper(outer, q, triangles).sum())
                if count < best_count:
                    best, best_count, stale = q.copy(), count, 0
                else:
                    stale += 1
                if not count or stale >= 2:  # no better for 40 steps: grow instead
                    break
        q = best.copy()
        region[triangles[_improper(outer, q, triangles)].ravel()] = True
    return best


FRONT = 0.1  # cosine: how far in front of its face triangles a turned pillar aims


def turn_pillars(*args, **kwargs) -> np.ndarray:
    """``turn_pillars_step`` run to its end."""
    return run(turn_pillars_step(*args, **kwargs))


def turn_pillars_step(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray,
                      topo: Topology, length: np.ndarray | None = None, rings: int = 40,
                      iterations: int = 10, patience: int = 8,
                      fan: np.ndarray | None = None) -> Step[np.ndarray]:
    """Inner points of pillars turned, each keeping its length, until no prism is improper.

    Where prisms are inverted the pillars cross: their directions are smoothed over
    the region of those prisms, grown a ring at a time, so neighbouring pillars run
    nearly parallel (a prism whose three pillars are parallel is proper exactly when
    they point into the face triangle's front); each direction is kept in front of
    every face triangle around its vertex. What is left is untangled by ``untangle``.
    ``fan``: ``fan_fronts(outer, triangles)[0]`` when the caller has it.
    """
    n = len(outer)
    rows, cols = topo.rows, topo.cols
    now = _pillar_lengths(outer, inner)
    length = now if length is None else length
    d = (outer - inner) / np.maximum(now, 1e-300)[:, None]
    fn = _face_normals(outer, triangles)
    corner_vertex = triangles.ravel()
    corner_face = np.repeat(np.arange(len(triangles)), 3)
    # A fan close to folding leaves a narrow cone of directions in front of all its
    # triangles: aim at half of what it has.
    if fan is None:
        fan = fan_fronts(outer, triangles)[0]
    aim = np.clip(0.5 * fan, 1e-3, FRONT)
    corner_aim = aim[corner_vertex]
    q = inner.copy()
    region = np.zeros(n, bool)
    best, stalled = None, 0
    for ring in range(rings):
        bad = _improper(outer, q, triangles)
        count = int(bad.sum())
        if not count:
            break
        yield Progress(0.3 * ring / rings, f"turning pillars: {count} prisms improper")
        # Smoothing that helps no more (a fold it cannot open): leave it to untangle.
        stalled = stalled + 1 if best is not None and count >= best else 0
        best = count if best is None else min(best, count)
        if stalled >= patience:
            break
        region[triangles[bad].ravel()] = True
        region[cols[region[rows]]] = True
        edge = region[rows]
        r_rows, r_cols = rows[edge], cols[edge]
        count = np.maximum(np.bincount(r_rows, minlength=n), 1)[:, None]
        in_region = region[corner_vertex]
        c_vertex, c_face = corner_vertex[in_region], corner_face[in_region]
        c_aim = corner_aim[in_region]
        for _ in range(iterations):
            mean = np.stack([np.bincount(r_rows, d[r_cols, k], n) for k in range(3)], 1) / count
            d[region] = 0.5 * d[region] + 0.5 * mean[region]
            for _push in range(3):  # in front of every face triangle around the vertex
                # (the region's corners: a push moves only the region's directions)
                dots = np.einsum("ij,ij->i", d[c_vertex], fn[c_face])
                low = dots < c_aim
                if not low.any():
                    break
                push = np.stack([np.bincount(c_vertex[low],
                                             fn[c_face[low], k] * (c_aim - dots)[low],
                                             n) for k in range(3)], 1)
                d[region] += push[region]
            d[region] /= np.maximum(np.linalg.norm(d[region], axis=1, keepdims=True), 1e-300)
            q[region] = outer[region] - length[region, None] * d[region]
    for attempt in range(8):
        bad = _improper(outer, q, triangles)
        if not bad.any():
            break
        yield Progress(0.3 + 0.7 * attempt / 8,
                       f"untangling {int(bad.sum())} prisms (attempt {attempt + 1} of 8)")
        region = np.zeros(n, bool)
        region[triangles[bad].ravel()] = True
        for _ in range(2 + attempt):
            region[cols[region[rows]]] = True
        # each attempt over a wider region, the prisms' barrier weighing more
        q = untangle(outer, q, triangles, length, region, weight=4.0 ** attempt)
    return q


def turn_pillars_arrays(outer, inner, tris, triangles, length, fan, patience):
    """The worker's task (``worker.Worker``): ``turn_pillars`` from ``inner`` over the
    topology of ``triangles``, with ``patience`` as a one-number array."""
    topo = topology(triangles, len(outer))
    return (turn_pillars(outer, inner, tris, topo, length, patience=int(patience[0]),
                         fan=fan),)


BARRIER = 0.05  # the relative corner Jacobian untangle aims at, above MARGIN


def untangle(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray, length: np.ndarray,
             region: np.ndarray, iterations: int = 300, weight: float = 1.0) -> np.ndarray:
    """The inner points of ``region`` moved to make their prisms proper, keeping each
    pillar's length: L-BFGS on a quadratic barrier below BARRIER on all six corner
    Jacobians of the prisms around the region (times ``weight``), plus the pillars'
    length change."""
    from scipy.optimize import minimize

    prisms = triangles[region[triangles].any(axis=1)]
    corners = outer[prisms]  # (P, 3, 3): the face triangles' corners
    n_out = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    scale = np.linalg.norm(n_out, axis=1) * length[prisms].mean(axis=1)
    scale = np.maximum(scale, 1e-300)[:, None]
    idx = np.flatnonzero(region)
    ref = float(np.mean(length[idx]))
    start = inner.copy()

    def unpack(x):
        q = start.copy()
        q[idx] = x.reshape(-1, 3)
        return q

    n_points = len(start)
    outer_idx = outer[idx]
    weight_scale = weight / scale

    def energy(x):
        # the three corners of every prism at once: the objective is evaluated thousands
        # of times on a few hundred prisms, where numpy's per-call cost is most of it
        q = unpack(x)
        inside = np.take(q, prisms, axis=0)  # (P, 3, 3)
        w = corners - inside  # the pillars
        e1, e2 = inside[:, 1] - inside[:, 0], inside[:, 2] - inside[:, 0]
        n_in = _last_cross(e1, e2)
        # the face triangle's corners, J = n_out . w (dJ/dq_k = -n_out), and the inner
        # triangle's, J = (e1 x e2) . w_k
        short_out = np.maximum(BARRIER - np.einsum("pkj,pj->pk", w, n_out) / scale, 0.0)
        short_in = np.maximum(BARRIER - np.einsum("pkj,pj->pk", w, n_in) / scale, 0.0)
        total = weight * (float(np.sum(short_out ** 2)) + float(np.sum(short_in ** 2)))
        # the gradient from the prisms near the barrier only: the others add zeros
        rows = np.flatnonzero(np.max(short_out + short_in, axis=1))
        ws, w, e1, e2 = weight_scale[rows], w[rows], e1[rows], e2[rows]
        c_out, c_in = 2 * ws * short_out[rows], -2 * ws * short_in[rows]
        n_in = n_in[rows]
        g = c_out[:, :, None] * n_out[rows, None, :] - c_in[:, :, None] * n_in[:, None, :]
        # through the inner normal: dJ/dq_b = e2 x w, dJ/dq_c = w x e1, dJ/dq_a the rest
        gb = np.einsum("pk,pkj->pj", c_in, _last_cross(e2[:, None, :], w))
        gc = np.einsum("pk,pkj->pj", c_in, _last_cross(w, e1[:, None, :]))
        g[:, 1] += gb
        g[:, 2] += gc
        g[:, 0] -= gb + gc
        # one bincount over (point, axis): each sum in the same order as one per axis
        on = (3 * prisms[rows])[:, :, None] + np.arange(3)
        grad = np.bincount(on.ravel(), g.ravel(), 3 * n_points).reshape(-1, 3) if len(rows) \
            else np.zeros((n_points, 3))  # (bincount of nothing counts in integers)
        r = x.reshape(-1, 3) - outer_idx
        lr = np.sqrt(np.add.reduce(r * r, axis=1))  # np.linalg.norm's sum, without its checks
        change = (lr - length[idx]) / ref
        total += np.sum(change ** 2)
        grad[idx] += (2 * change / ref)[:, None] * r / np.maximum(lr, 1e-300)[:, None]
        return total, grad[idx].ravel()

    with one_blas_thread():
        result = minimize(energy, inner[idx].ravel(), jac=True, method="L-BFGS-B",
                          options={"maxiter": iterations})
    return unpack(result.x)


def _pillars_between(outer, q, goal, t):
    """Inner points part way from ``q`` to ``goal``: each pillar's length moves linearly
    and its direction along the great circle, so no pillar is shortened on the way."""
    out = q.copy()
    rows = np.flatnonzero(t > 0)
    if not len(rows):
        return out
    o, t = outer[rows], t[rows]
    a, b = o - q[rows], o - goal[rows]
    la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    ua = a / np.maximum(la, 1e-300)[:, None]
    ub = b / np.maximum(lb, 1e-300)[:, None]
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", ua, ub), -1.0, 1.0))
    sin = np.sin(angle)
    near = sin < 1e-6
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * angle) / np.where(near, 1.0, sin))
    wb = np.where(near, t, np.sin(t * angle) / np.where(near, 1.0, sin))
    u = wa[:, None] * ua + wb[:, None] * ub
    u /= np.maximum(np.linalg.norm(u, axis=1), 1e-300)[:, None]
    out[rows] = o - ((1.0 - t) * la + t * lb)[:, None] * u
    return out


def move_toward(outer: np.ndarray, inner: np.ndarray, goal: np.ndarray, triangles: np.ndarray,
                movable: np.ndarray, rounds: int = 8, passes: int = 4) -> np.ndarray:
    """Each movable inner point as far toward its goal as keeps every prism proper.

    Never makes a proper configuration improper: a step that would is halved for the
    vertices of the prisms it spoils; after ``rounds`` halvings those vertices and their
    neighbours stay put. Only the prisms around movable points are checked: no other
    changes.
    """
    q = inner.copy()
    movable = np.asarray(movable, bool)
    near = movable[triangles].any(axis=1)
    tris = triangles[near]
    if not len(tris):
        return q
    for _ in range(passes):
        t = movable.astype(np.float64)
        for k in range(rounds + 64):
            candidate = _pillars_between(outer, q, goal, t)
            bad = _improper(outer, candidate, tris)
            if not bad.any():
                break
            spoiled = np.zeros(len(q), bool)
            spoiled[tris[bad].ravel()] = True
            if k < rounds:
                t[spoiled] *= 0.5
                t[t < 1.0 / 64] = 0.0
            else:  # give up on these and what is around them
                spoiled[tris[spoiled[tris].any(axis=1)].ravel()] = True
                t[spoiled] = 0.0
        else:
            break
        if not (t > 0).any():
            break
        q = candidate
    return q


def on_wall_at_length(outer: np.ndarray, near: np.ndarray, length: np.ndarray, wall: Wall,
                      iterations: int = 12) -> np.ndarray:
    """For each skin point, the point of the wall at ``length`` from it nearest ``near``:
    alternating projections onto the wall and onto the sphere (they meet, as each
    pillar's own ray met the wall at that length)."""
    x, bound = near.copy(), None
    for _ in range(iterations):
        on = wall.project(x, bound)
        r = on - outer
        x = outer + r * (length / np.maximum(np.linalg.norm(r, axis=1), 1e-300))[:, None]
        # x is as near the wall as the point it came from: a bound the tree prunes by
        bound = np.linalg.norm(x - on, axis=1) * (1 + 1e-9) + 1e-12
    return wall.project(x, bound)


def untangle_shortened(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray,
                       bad: np.ndarray, length: np.ndarray, topo: Topology
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Prisms no length rights (a sliver's needle, two of its vertices microns apart
    under pillars of other directions): ``untangle`` at the pillars' shortened lengths
    over their vertices and a ring around them (two, three if that is not enough, the
    barrier weighing more each time); then each of those pillars grows back toward its
    own ``length``, as far as every prism stays proper. (inner points, the vertices
    moved)."""
    region = np.zeros(len(outer), bool)
    region[triangles[bad].ravel()] = True
    now = _pillar_lengths(outer, inner)
    for _rings in range(3):
        region[topo.cols[region[topo.rows]]] = True
        for weight in (1.0, 16.0, 256.0):
            q = untangle(outer, inner, triangles, now, region, weight=weight)
            if not _improper(outer, q, triangles).any():
                moved = region & (np.linalg.norm(q - inner, axis=1) > 0)
                unit = (outer[moved] - q[moved]) / np.maximum(
                    _pillar_lengths(outer[moved], q[moved]), 1e-300)[:, None]
                goal = q.copy()
                goal[moved] = outer[moved] - length[moved][:, None] * unit
                return move_toward(outer, q, goal, triangles, moved), moved
    return inner, np.zeros(len(outer), bool)


def _second_start(second: Worker) -> Step[list | None]:
    """The worker's turned inner points, waited for between progress reports (so a
    cancel ends the wait); None when the worker died or hangs (past the worker's WAIT)."""
    deadline = time.monotonic() + WAIT
    while not second.ready():
        if time.monotonic() > deadline or not second.alive:
            return None
        yield Progress(0.7, "turning pillars from where the rays met the exo-surface")
        time.sleep(0.005)
    return second.result()


def fix_locally(*args, **kwargs) -> Fix:
    """``fix_locally_step`` run to its end."""
    return run(fix_locally_step(*args, **kwargs))


def fix_locally_step(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray,
                     wall: Wall | None = None, on_wall: np.ndarray | None = None,
                     keep: str = "THICKNESS", shortest: float = 0.0, change: float = 0.1,
                     parallel: bool = True) -> Step[Fix]:
    """Fix inverted prisms without thinning the tissue (the report's future work).

    1. Turn the pillars that cross, each keeping its length (``turn_pillars``): the
       prisms are proper, the thickness is the same.
    2. Undo every turn that was not needed (each inner point back toward where its ray
       met the wall, as far as the prisms stay proper).
    3. Put the turned inner points back on the exo-surface: moved along it to where
       the pillar has its length again; else along the pillar, when that changes its
       length by ``change`` at most (keep 'THICKNESS'), or whatever it changes (keep
       'BONE': the inner surface lies on the exo-surface, the thickness follows).
    4. The last resort, only if prisms are still inverted: shorten their pillars, 10%
       at a time, down to ``shortest`` of their length, one behind a face triangle of
       its vertex turned in front of them all; reported, with by how much. Down to 0
       (the default) and still improper (a sliver's needle under pillars of other
       directions): untangled at those lengths, then grown back as far as the prisms
       stay proper (``untangle_shortened``). Where the face folds over itself (no
       direction is in front of a vertex's triangles) nothing can; those prisms are
       reported as such.

    ``wall`` is the exo-surface; ``on_wall`` the inner points that lie on it (all when
    None). Only the inner points of inverted prisms and of rings around them move.
    ``parallel``: the second start of step 1 in a worker process (else here, after the
    first, when that leaves prisms improper); the same result either way.
    """
    if keep not in KEEPS:
        raise FaceTissueError(f"unknown keep {keep!r}: use one of {', '.join(KEEPS)}")
    n = len(outer)
    inner = np.asarray(inner, np.float64)
    before = inverted_prisms(outer, inner, triangles)
    unfixable = _unfixable(outer, inner, triangles)
    mean = float(_pillar_lengths(outer, inner).mean())
    length = _pillar_lengths(outer, inner)
    topo = topology(triangles, n)
    fixable = ~unfixable
    if not _improper(outer, inner, triangles)[fixable].any():
        return Fix(inner.copy(), int(before.sum()),
                   int(stored_inverted(outer, inner, triangles).sum()), mean, mean,
                   unfixable=int(unfixable.sum()))
    tris = triangles[fixable]
    fan, frontal = fan_fronts(outer, tris)  # the face does not move: once for every step
    # Turning from the slid inner points first, over as few rings as helps; where that
    # leaves a prism improper (a fold the sliding made harder), from where the rays met
    # the wall, smoothing as far as it takes. The second start runs beside the first in
    # a worker process (the same result to the last bit), so it costs no time when needed.
    second = None
    if wall is not None and parallel:
        second = Worker(".tissue.fixes:turn_pillars_arrays", ("numpy", "scipy", "threadpoolctl"))
        if not second.submit(outer, inner, tris, triangles, length, fan, np.array([40]),
                             block=False):
            second = None
    try:  # (a cancel closes this step here too: the worker ends with it)
        best = None
        if wall is not None:
            # the inner points move by a fraction of their pillars: most stay that near
            wall = wall.within(0.3 * float(np.median(length)))
            on_wall = np.ones(n, bool) if on_wall is None else np.asarray(on_wall, bool)
            slid = yield from scaled(relax_on_wall_step(outer, inner, tris, topo, wall,
                                                        on_wall, length), 0.0, 0.25)
            q = yield from scaled(turn_pillars_step(outer, slid, tris, topo, length,
                                                    patience=8, fan=fan), 0.25, 0.7)
            best = (int(_improper(outer, q, tris).sum()), q, slid)
        if best is None or best[0]:
            got = None
            if second is not None:
                got = yield from _second_start(second)
            if got is None:
                q = yield from scaled(turn_pillars_step(outer, inner, tris, topo, length,
                                                        patience=40, fan=fan), 0.7, 0.85)
            else:
                q = got[0]
            count = int(_improper(outer, q, tris).sum())
            if best is None or count < best[0]:
                best = (count, q, inner)
    finally:
        if second is not None:
            second.close(wait=0)  # its result taken, or not wanted
    _count, q, slid = best
    yield Progress(0.85, "putting the turned inner points back on the exo-surface")
    turned = np.linalg.norm(q - slid, axis=1) > 1e-9
    q = move_toward(outer, q, slid, tris, turned)
    if wall is not None:
        off = on_wall & (np.linalg.norm(q - slid, axis=1) > 1e-9)
        if off.any():
            goal = q.copy()
            goal[off] = on_wall_at_length(outer[off], q[off], length[off], wall)
            q = move_toward(outer, q, goal, tris, off)
        off = on_wall & (np.linalg.norm(wall.project(q) - q, axis=1) > 1e-6)
        if off.any():
            pillar = outer[off] - q[off]
            hits, found = wall.cast(outer[off],
                                    -pillar / np.linalg.norm(pillar, axis=1)[:, None])
            goal = q.copy()
            rows = np.flatnonzero(off)[found]
            new_length = _pillar_lengths(outer[rows], hits[found])
            take = np.ones(len(rows), bool) if keep == "BONE" \
                else np.abs(new_length - length[rows]) <= change * length[rows]
            goal[rows[take]] = hits[found][take]
            moving = np.zeros(n, bool)
            moving[rows[take]] = True
            q = move_toward(outer, q, goal, tris, moving)
    # The last resort: shorter pillars, each turned in front of all its face triangles
    # if it was behind one (a short pillar in front of them makes its prisms proper).
    bad = _improper(outer, q, triangles) & fixable
    shortened = np.zeros(n, bool)
    steps = int(np.ceil(np.log(max(shortest, 1e-3)) / np.log(0.9)))
    for k in range(steps):
        if not bad.any():
            break
        yield Progress(0.9, f"shortening the pillars of {int(bad.sum())} prisms by 10% "
                       f"(round {k + 1})")
        shrink = np.zeros(n, bool)
        shrink[triangles[bad].ravel()] = True
        shortened |= shrink
        now = _pillar_lengths(outer[shrink], q[shrink])
        target = np.maximum(now * 0.9, shortest * length[shrink])
        pillar = np.zeros((n, 3))
        pillar[shrink] = (outer[shrink] - q[shrink]) / np.maximum(now, 1e-300)[:, None]
        # Only pillars behind a face triangle, or within MARGIN of its plane (no length
        # makes that corner proper): turning the others spoils their neighbours.
        behind = shrink & (fan_fronts(outer, tris, pillar, -np.inf, only=shrink)[0] <= MARGIN)
        pillar[behind] = frontal[behind]
        q[shrink] = outer[shrink] - pillar[shrink] * target[:, None]
        bad = _improper(outer, q, triangles) & fixable
    if bad.any() and shortest == 0.0:
        # shortened all the way and still improper (no length rights it): untangled at
        # the lengths it has now; a ``shortest`` above 0 leaves what is left for the hand
        q, _moved = untangle_shortened(outer, q, triangles, bad, length, topo)
        bad = _improper(outer, q, triangles) & fixable
    after_length = _pillar_lengths(outer, q)
    turned = np.linalg.norm(q - inner, axis=1) > 1e-9
    if bad.any():  # a fold of the face itself: no direction in front of a vertex's fan
        folded = fan_fronts(outer, triangles)[0] <= 0
        unfixable |= bad & folded[triangles].any(axis=1)
    fix = Fix(q, int(before.sum()), int(stored_inverted(outer, q, triangles).sum()), mean,
              float(after_length.mean()), unfixable=int(unfixable.sum()),
              turned=int((turned & ~shortened).sum()), shortened=int(shortened.sum()))
    if shortened.any():
        fix.shortened_by = float(np.mean(1.0 - after_length[shortened] / length[shortened]))
    if wall is not None:
        gap = np.linalg.norm(wall.project(q[turned]) - q[turned], axis=1)
        gap = gap[on_wall[turned] & (gap > 1e-4)]
        if len(gap):
            fix.off_wall = len(gap)
            fix.off_wall_median, fix.off_wall_max = float(np.median(gap)), float(gap.max())
    return fix


