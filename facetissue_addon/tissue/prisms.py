"""Section 5: the prismatic tissue model between the seed surface (the face) and the wall
surface (the skull exo-surface).

Every face triangle is extended inward along the negative vertex normals to the
wall; a prism is the face triangle plus the triangle of its vertices' inner
points. Rays are cast once (``cast_rays``) and kept, so the rules and the
filling (``thickness_from_rays``) can be redone at interactive rates when the
artist changes the maximum thickness.

Arrays are world space, metres, float64; vertex normals are unit vectors
pointing out of the face (away from the skull).
"""

import gc
from dataclasses import dataclass

import numpy as np

from ..errors import FaceTissueError

# Why each vertex has the thickness it has (the ``ft_reason`` attribute).
HIT, NO_HIT, BACK_FACING, TOO_THICK, PROBLEM, USER = 0, 1, 2, 3, 4, 5
FILLED = 10  # added to the reason of a vertex whose thickness came from its neighbours
REASON_NAMES = {HIT: "hit", NO_HIT: "no hit", BACK_FACING: "back of the wall",
                TOO_THICK: "too thick", PROBLEM: "problem vertex", USER: "user thickness"}
FILLS = ("UNIFORM", "WEIGHTED")
CREASE_ANGLE = np.radians(30.0)  # WEIGHTED: a neighbour's normal this far off weighs 1/e


@dataclass
class SeedSurface:
    """The face as triangles, with what the rays and the filling need."""

    vertices: np.ndarray  # (N, 3)
    triangles: np.ndarray  # (F, 3) int
    normals: np.ndarray  # (N, 3) unit, angle-weighted
    topology: "Topology"

    @property
    def n(self) -> int:
        return len(self.vertices)

    def neighbour_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        return self.topology.rows, self.topology.cols

    def neighbours(self, i: int) -> np.ndarray:
        return self.topology.cols[self.topology.rows == i]


@dataclass
class Topology:
    """What depends on the triangles only: kept while the face just moves."""

    rows: np.ndarray  # every directed vertex-neighbour pair (rows[k], cols[k]), once each
    cols: np.ndarray
    boundary: np.ndarray  # (B, 2) edges of one triangle only, in that triangle's winding

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) every edge once, smaller vertex first."""
        half = len(self.rows) // 2
        return np.stack([self.rows[:half], self.cols[:half]], axis=1)


def topology(triangles: np.ndarray, n: int) -> Topology:
    t = np.asarray(triangles, np.int64)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.minimum(edges[:, 0], edges[:, 1]) * n + np.maximum(edges[:, 0], edges[:, 1])
    unique, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    a, b = unique // n, unique % n
    return Topology(np.concatenate([a, b]), np.concatenate([b, a]),
                    edges[counts[inverse.ravel()] == 1])


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals (as Blender computes them); zero where undefined."""
    p = vertices[triangles]
    e = [p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]]
    fn = np.cross(e[0], -e[2])
    length = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.divide(fn, length, out=np.zeros_like(fn), where=length > 0)
    normals = np.zeros_like(vertices)
    for k in range(3):
        a, b = -e[(k + 2) % 3], e[k]  # the two edges leaving corner k
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(la * lb, 1e-30)
        w = fn * np.arccos(np.clip(cos, -1.0, 1.0))[:, None]
        for c in range(3):
            normals[:, c] += np.bincount(triangles[:, k], w[:, c], len(vertices))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def fan_fronts(vertices: np.ndarray, triangles: np.ndarray, start: np.ndarray | None = None,
               enough: np.ndarray | float | None = None, iterations: int = 24,
               skip: np.ndarray | None = None, only: np.ndarray | None = None,
               ) -> tuple[np.ndarray, np.ndarray]:
    """How far in front of every triangle around it a pillar at each vertex can point.

    (margin (N,), direction (N, 3)): the direction and its smallest cosine to the unit
    normals of the vertex's triangles: ``start`` (else the area-weighted normal) when
    that is ``enough``, else the best of it and the Frank-Wolfe steps toward the point
    of the normals' hull nearest the origin. The margin is a lower bound of the best
    (exact as the steps converge). The best is at or below 0 where the fan folds over
    itself: no direction is in front of all its triangles, so some prism of the vertex
    is improper whatever its pillar. Vertices whose margin reaches ``enough`` are not
    searched further; ``skip`` (F,) triangles (slivers, whose normal is noise) are left
    out; ``only`` (N,) bool: the vertices to look at (the others get 1, as does a vertex
    of no triangle).
    """
    v = np.asarray(vertices, np.float64)
    tris = np.asarray(triangles, np.int64).reshape(-1, 3)
    n = len(v)
    if only is not None:
        tris = tris[np.asarray(only, bool)[tris].any(axis=1)]
        if skip is not None:
            skip = np.asarray(skip, bool)[np.asarray(only, bool)[
                np.asarray(triangles, np.int64).reshape(-1, 3)].any(axis=1)]
    p = v[tris]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    if skip is not None:
        fn[np.asarray(skip, bool)] = 0.0
    length = np.linalg.norm(fn, axis=1)
    unit = fn / np.maximum(length, 1e-300)[:, None]
    keep = length > 0
    cv, cf = tris[keep].ravel(), np.repeat(np.flatnonzero(keep), 3)
    if only is not None:
        corner = np.asarray(only, bool)[cv]
        cv, cf = cv[corner], cf[corner]
    def smallest_cos(d, vv, ff):
        low = np.ones(n)
        np.minimum.at(low, vv, np.einsum("ij,ij->i", d[vv], unit[ff]))
        return low

    if start is None:
        # float even when no triangle is left (numpy counts an empty list in integers)
        d = np.stack([np.bincount(cv, fn[cf, k], n) for k in range(3)], axis=1).astype(np.float64)
    else:
        d = np.asarray(start, np.float64).copy()
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-300)[:, None]
    best, direction = smallest_cos(d, cv, cf), d.copy()
    goal = np.inf if enough is None else enough
    active = np.broadcast_to(best < goal, (n,)).copy()
    if not active.any():
        return best, direction
    # The best direction is the nearest point to the origin of the hull of the unit
    # normals (when the origin is outside it): Frank-Wolfe toward it from their mean,
    # on the vertices still short of ``enough`` only.
    rows = np.flatnonzero(active)
    local = np.full(n, -1)
    local[rows] = np.arange(len(rows))
    corners = active[cv]
    a_v, a_f = local[cv[corners]], cf[corners]
    m = len(rows)
    count = np.maximum(np.bincount(a_v, minlength=m), 1)[:, None]
    point = np.stack([np.bincount(a_v, unit[a_f, k], m) for k in range(3)], axis=1) / count
    sub_best, sub_dir = best[rows], direction[rows]
    sub_goal = np.broadcast_to(goal, (n,))[rows]
    for _ in range(iterations):
        dots = np.einsum("ij,ij->i", point[a_v], unit[a_f])
        low = np.full(m, np.inf)
        np.minimum.at(low, a_v, dots)
        vertex = np.zeros((m, 3))
        worst = dots <= low[a_v]
        vertex[a_v[worst]] = unit[a_f[worst]]
        step = point - vertex
        size = np.einsum("ij,ij->i", step, step)
        gamma = np.clip(np.einsum("ij,ij->i", point, step) / np.maximum(size, 1e-300), 0.0, 1.0)
        point -= gamma[:, None] * step
        d = point / np.maximum(np.linalg.norm(point, axis=1), 1e-300)[:, None]
        now = np.ones(m)
        np.minimum.at(now, a_v, np.einsum("ij,ij->i", d[a_v], unit[a_f]))
        better = now > sub_best
        sub_best[better], sub_dir[better] = now[better], d[better]
        if (sub_best >= sub_goal).all():
            break
    best[rows], direction[rows] = sub_best, sub_dir
    return best, direction


def seed_surface(vertices: np.ndarray, triangles: np.ndarray,
                 topo: Topology | None = None, normals: np.ndarray | None = None) -> SeedSurface:
    """The face for the rays; ``normals`` (N, 3) where the skin's own normals are known (an
    adapted face keeps its target's), else the face's angle-weighted vertex normals."""
    vertices = np.asarray(vertices, np.float64)
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(triangles) == 0:
        raise FaceTissueError("the face has no polygons: a tissue needs face triangles")
    if topo is None:
        topo = topology(triangles, len(vertices))
    own = vertex_normals(vertices, triangles)
    if normals is not None:
        n = np.asarray(normals, np.float64)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        given = (length[:, 0] > 0) & (np.linalg.norm(own, axis=1) > 0)
        own[given] = n[given] / length[given]
    return SeedSurface(vertices, triangles, own, topo)


def check_outward(seed: SeedSurface, wall_center: np.ndarray) -> None:
    """Refuse a face whose normals point toward the skull: its rays would go outward."""
    used = np.linalg.norm(seed.normals, axis=1) > 0
    outward = np.einsum("ij,ij->i", seed.normals[used], seed.vertices[used] - wall_center)
    if np.mean(outward < 0) > 0.5:
        raise FaceTissueError(
            f"the face's normals point inward (toward the skull) at {np.mean(outward < 0):.0%} "
            "of its vertices: flip them (Edit Mode > Mesh > Normals > Flip) and build again")


@dataclass
class RayHits:
    """Where the ray from each face vertex along its negative normal meets the wall."""

    distance: np.ndarray  # (N,) metres, inf where no hit
    back_facing: np.ndarray  # (N,) bool: the first hit is on the back of the wall


_NO_HIT = (float("nan"), 0.0, 0.0, 0.0)


def cast_rays(seed: SeedSurface, bvh) -> RayHits:
    """One ``BVHTree.ray_cast`` per vertex along its negative normal.

    Back-facing (section 5.1 step 4): the angle between the ray and the outward
    normal of the triangle it hits is 90 degrees or less.
    """
    ray_cast = bvh.ray_cast

    def one(origin, direction):
        # Floats only: keeping every hit's Vectors alive costs more than the casting.
        h = ray_cast(origin, direction)
        n = h[1]
        return _NO_HIT if n is None else (h[3], n[0], n[1], n[2])

    # The lists are objects the garbage collector would scan again and again as they
    # pile up: it is off while they are made.
    collecting = gc.isenabled()
    gc.disable()
    try:
        rows = list(map(one, seed.vertices.tolist(), (-seed.normals).tolist()))
    finally:
        if collecting:
            gc.enable()
    table = np.array(rows, np.float64).reshape(-1, 4)
    distance, normals = table[:, 0].copy(), table[:, 1:]
    hit = ~np.isnan(distance)
    distance[~hit] = np.inf
    back = hit & (np.einsum("ij,ij->i", normals, -seed.normals) >= 0)
    undefined = np.linalg.norm(seed.normals, axis=1) == 0  # a vertex of no triangle
    distance[undefined] = np.inf
    return RayHits(distance, back & ~undefined)


@dataclass
class Thickness:
    values: np.ndarray  # (N,) metres
    reason: np.ndarray  # (N,) int: HIT..USER, + FILLED where taken from the neighbours
    no_source: int = 0  # vertices whose whole piece of face had no thickness to fill from
    capped: int = 0  # user thicknesses reduced to the maximum thickness


def fill_weights(seed: SeedSurface, fill: str, rows: np.ndarray | None = None,
                 cols: np.ndarray | None = None) -> np.ndarray:
    """Weight of each directed neighbour edge (all, or those given): 1, or nearness
    (1 / distance) times normal likeness (exp(-(angle / 30 degrees)^2))."""
    if rows is None:
        rows, cols = seed.neighbour_pairs()
    if fill == "UNIFORM":
        return np.ones(len(rows))
    if fill != "WEIGHTED":
        raise FaceTissueError(f"unknown fill {fill!r}: use one of {', '.join(FILLS)}")
    distance = np.linalg.norm(seed.vertices[rows] - seed.vertices[cols], axis=1)
    cos = np.einsum("ij,ij->i", seed.normals[rows], seed.normals[cols])
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    # Neighbours across a crease (the nose's side, the lips) say little about this vertex.
    weight = np.exp(-(angle / CREASE_ANGLE) ** 2) / np.maximum(distance, 1e-9)
    return np.maximum(weight, 1e-12)  # never zero: a vertex always takes some value


def fill_from_neighbours(seed: SeedSurface, values: np.ndarray, bad: np.ndarray,
                         fill: str = "WEIGHTED") -> tuple[np.ndarray, np.ndarray]:
    """Section 5.1 step 7: bad vertices, least bad first, take the (weighted) mean of their
    good neighbours, until none is left.

    Badness is the number of bad neighbours; each round fills every bad vertex of
    the lowest badness that has a good neighbour. Returns the values and the bad
    vertices that no good vertex could reach.
    """
    values = np.where(bad, 0.0, values)
    bad = bad.copy()
    rows, cols = seed.neighbour_pairs()
    # Only the edges out of bad vertices matter; the rounds work on those alone.
    keep = bad[rows]
    rows, cols = rows[keep], cols[keep]
    weights = fill_weights(seed, fill, rows, cols)
    n = seed.n
    while True:
        good_edge = ~bad[cols]
        n_good = np.bincount(rows, good_edge, n)
        candidates = bad & (n_good > 0)
        if not candidates.any():
            return values, bad
        badness = np.bincount(rows, ~good_edge, n)
        take = candidates & (badness == badness[candidates].min())
        w = np.where(good_edge & take[rows], weights, 0.0)
        total = np.bincount(rows, w * values[cols], n)
        wsum = np.bincount(rows, w, n)
        values[take] = total[take] / wsum[take]
        bad[take] = False


def thickness_from_rays(seed: SeedSurface, rays: RayHits, max_thickness: float = 0.0,
                        problem: np.ndarray | None = None, user: np.ndarray | None = None,
                        fill: str = "WEIGHTED") -> Thickness:
    """Section 5.1 steps 2-7: the rules, the user's thicknesses, then the filling."""
    n = seed.n
    values = rays.distance.copy()
    reason = np.full(n, HIT, np.int32)
    reason[~np.isfinite(values)] = NO_HIT
    reason[rays.back_facing] = BACK_FACING
    if max_thickness > 0:
        reason[(reason == HIT) & (values > max_thickness)] = TOO_THICK
    if problem is not None:
        reason[np.asarray(problem, bool)] = PROBLEM
    capped = 0
    if user is not None:
        user = np.asarray(user, np.float64)
        # The artist's value wins over a ray as well: it is what they asked for.
        given = user > 0
        values[given] = user[given]
        reason[given] = USER
        if max_thickness > 0:
            capped = int(np.count_nonzero(values[given] > max_thickness))
            values[given] = np.minimum(values[given], max_thickness)
    bad = (reason != HIT) & (reason != USER)
    if not (~bad).any() and (reason == TOO_THICK).any():
        raise FaceTissueError(
            f"every hit is thicker than the maximum thickness ({max_thickness * 1000:.1f} mm; "
            f"the thinnest is {values[reason == TOO_THICK].min() * 1000:.1f} mm): raise it")
    if not (~bad).any():
        raise FaceTissueError(
            "no ray from the face reaches the front of the wall (and no thickness is set by "
            "hand): is the face registered onto the skull, outside its exo-surface?")
    values, unreached = fill_from_neighbours(seed, values, bad, fill)
    if unreached.any():
        # Pieces of face with no good vertex at all: the typical thickness is the best guess.
        values[unreached] = np.median(values[~bad])
    reason[bad] += FILLED
    return Thickness(values, reason, int(unreached.sum()), capped)


# -- prisms ------------------------------------------------------------------------------------

def inner_points(seed: SeedSurface, thickness: np.ndarray) -> np.ndarray:
    return seed.vertices - seed.normals * thickness[:, None]


def corner_jacobians(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 6): at each corner of each prism, the determinant of its two edges in its own
    triangle and its edge to the other triangle, signed so a proper prism is positive.

    At a corner the two in-triangle edges' cross product is twice the triangle's
    area along its normal, the same at its three corners; so the six are the outer
    and the inner normal each against the three pillars (outer minus inner point).
    """
    a, b, c = (outer[triangles[:, k]] for k in range(3))
    ai, bi, ci = (inner[triangles[:, k]] for k in range(3))
    n_out = np.cross(b - a, c - a)
    n_in = np.cross(bi - ai, ci - ai)
    pillars = [a - ai, b - bi, c - ci]
    return np.stack([np.einsum("ij,ij->i", n, p) for n in (n_out, n_in) for p in pillars],
                    axis=1)


def inverted_prisms(outer: np.ndarray, inner: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """A prism is inverted where a FEM solver rejects it: a corner Jacobian <= 0."""
    return (corner_jacobians(outer, inner, triangles) <= 0).any(axis=1)


@dataclass
class Tissue:
    seed: SeedSurface
    thickness: Thickness
    inner: np.ndarray  # (N, 3)
    inverted: np.ndarray  # (F,) bool

    @property
    def summary(self) -> str:
        t = self.thickness.values * 1000
        filled = int(np.count_nonzero(self.thickness.reason >= FILLED))
        text = (f"{len(self.seed.triangles):,} prisms, thickness {t.min():.1f}-{t.max():.1f} mm "
                f"(mean {t.mean():.1f}), {filled:,} of {self.seed.n:,} vertices filled, "
                f"{int(self.inverted.sum())} inverted")
        if self.thickness.no_source:
            text += f"; {self.thickness.no_source} given the median (no neighbour to fill from)"
        if self.thickness.capped:
            text += f"; {self.thickness.capped} user thicknesses capped at the maximum"
        return text


def build(seed: SeedSurface, rays: RayHits, **rules) -> Tissue:
    """Steps 2-10 from rays already cast: thickness, inner points, inverted prisms."""
    th = thickness_from_rays(seed, rays, **rules)
    inner = inner_points(seed, th.values)
    return Tissue(seed, th, inner, inverted_prisms(seed.vertices, inner, seed.triangles))


def tissue_polygons(n: int, triangles: np.ndarray,
                    boundary: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The tissue mesh's faces as (loops, loop_starts): the F face triangles, the F inner
    triangles (reversed, so the solid's normals point out), then a quad on every
    boundary edge. Vertices are the face's ``0..N-1`` and their inner points ``N..2N-1``."""
    triangles = np.asarray(triangles, np.int64)
    inner = triangles[:, ::-1] + n
    edges = topology(triangles, n).boundary if boundary is None else boundary
    sides = np.stack([edges[:, 0], edges[:, 0] + n, edges[:, 1] + n, edges[:, 1]], axis=1)
    loops = np.concatenate([triangles.ravel(), inner.ravel(), sides.ravel()])
    f = len(triangles)
    starts = np.concatenate([np.arange(0, 6 * f, 3), 6 * f + np.arange(0, 4 * len(sides), 4)])
    return loops, starts


def read_prisms(vertices: np.ndarray, loops: np.ndarray, loop_starts: np.ndarray,
                prisms: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prisms of a tissue mesh as it is now: (outer points, inner points, triangles).

    Checks that the layout (``tissue_polygons``) is still there after the artist's edits.
    """
    n2 = len(vertices)
    if n2 % 2 or prisms <= 0 or len(loop_starts) < 2 * prisms:
        raise FaceTissueError("the tissue mesh no longer has its prism layout (vertices or "
                              "faces were added or removed): build the tissue again")
    n = n2 // 2
    sizes = np.diff(np.append(loop_starts, len(loops)))
    if (sizes[:2 * prisms] != 3).any():
        raise FaceTissueError("the tissue's first faces are no longer triangles: build the "
                              "tissue again")
    tri = loops[loop_starts[:prisms, None] + np.arange(3)]
    inner_tri = loops[loop_starts[prisms:2 * prisms, None] + np.arange(3)]
    if tri.max() >= n or not np.array_equal(np.sort(inner_tri, axis=1), np.sort(tri, axis=1) + n):
        raise FaceTissueError("the tissue's faces no longer pair each face triangle with its "
                              "inner triangle: build the tissue again")
    return vertices[:n], vertices[n:], tri
