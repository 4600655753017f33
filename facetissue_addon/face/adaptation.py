"""The generic face becomes the subject's: a non-rigid fit onto a scan or the CT skin.

The report adapts its generic facial mesh to the subject's Cyberware scan (section 4,
after Lee 1993) before registering it to the CT. Here the fit is in the spirit of
optimal-step non-rigid ICP (Amberg, Romdhani and Vetter 2007): each vertex is pulled
to its closest point on the target while a stiffness term keeps the deformation
smooth, and the stiffness is lowered step by step so that the face first follows the
target's overall shape and then its details. Matches are dropped where they would
join the wrong surfaces: on the target's boundary (a hole or the scan's edge),
between surfaces facing apart, and farther than the start's own distances allow.

The unknowns are the vertex positions X; the start X0 is the registered generic
face. Each round solves the sparse linear least squares

    min  sum_i w_i |X_i - c_i|^2  +  a sum_i |L (X - X0)_i|^2  +  b sum_l |X_l - t_l|^2

with c_i the matched closest points, L the umbrella Laplacian of the face (so the
penalty is on the displacement's bending: a displacement that is locally affine
costs nothing, like Amberg's smoothness of per-vertex affine transforms), and t_l
the landmark pairs as soft constraints. Vertex count, order, faces, UVs and groups
never change: only positions move.

World space, float64, any length unit (the face's own scale sets the distances).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..cholesky import factor_spd
from ..errors import FaceTissueError
from ..geometry import closest_on_mesh, welded
from ..progress import Progress, Step, scaled
from ..tissue.prisms import fan_fronts, topology, vertex_normals
from .registration import fit_transform, refine_icp

# The stiffness values are for a face whose mean edge is REFERENCE_EDGE long: a finer
# mesh gets a stiffer bending term, so the same schedule smooths over the same
# distance whatever the resolution (the umbrella Laplacian of a smooth field scales
# with the edge length squared). A length in metres, so the edge is measured in metres:
# Settings.metres_per_unit (the scene's unit scale) makes millimetres fit as metres.
REFERENCE_EDGE = 0.008  # metres: about MediaPipe's canonical face at real size
STIFFNESS_START, STIFFNESS_END, STIFFNESS_STEPS = 100.0, 0.1, 7
MAX_ANGLE = np.radians(60.0)  # matches between surfaces facing farther apart are dropped


@dataclass
class Match:
    """Closest target points of a set of query points."""

    points: np.ndarray  # (K, 3)
    normals: np.ndarray  # (K, 3) unit, outward
    on_boundary: np.ndarray  # (K,) bool: on a triangle that touches the target's boundary
    second: np.ndarray | None = None  # (K,) bool: from the second target (both_targets)
    # (K, 3) the normals the tissue's pillars take, where not ``normals`` (both_targets)
    pillar_normals: np.ndarray | None = None


Nearest = Callable[[np.ndarray], Match]


@dataclass
class Settings:
    stiffness: tuple[float, ...] = field(default_factory=lambda: schedule(
        STIFFNESS_START, STIFFNESS_END, STIFFNESS_STEPS))
    iterations: int = 3  # rounds of matching and solving per stiffness value
    landmark_weight: float = 10.0  # per pair, against 1 per matched vertex
    max_angle: float = MAX_ANGLE
    tolerance: float = 5e-5  # relative to the face's size: a round that moves less stops
    metres_per_unit: float = 1.0  # the coordinates' unit (Blender: the scene's unit scale)

    def check(self) -> None:
        if not self.stiffness or any(not np.isfinite(a) or a <= 0 for a in self.stiffness):
            raise FaceTissueError("the stiffness schedule needs one or more positive values")
        if self.iterations < 1:
            raise FaceTissueError(f"iterations must be 1 or more, not {self.iterations}")
        if self.landmark_weight < 0:
            raise FaceTissueError(f"the landmark weight must be 0 or more, not "
                                  f"{self.landmark_weight}")
        if not (np.isfinite(self.metres_per_unit) and self.metres_per_unit > 0):
            raise FaceTissueError(f"metres per unit must be positive, not {self.metres_per_unit}")


def schedule(start: float, end: float, steps: int) -> tuple[float, ...]:
    """Stiffness lowered geometrically from ``start`` to ``end`` in ``steps`` values."""
    if steps < 1 or start <= 0 or end <= 0:
        raise FaceTissueError("the stiffness schedule needs positive start and end values and "
                              "1 or more steps")
    if steps == 1:
        return (float(start),)
    return tuple(float(x) for x in np.geomspace(start, end, steps))


@dataclass
class Distances:
    """Distance from the face's inner (non-boundary) vertices to the target."""

    median: float
    p95: float
    max: float

    def text(self, unit: float = 1e-3, name: str = "mm") -> str:
        return (f"median {self.median / unit:.2f} {name}, 95% {self.p95 / unit:.2f} {name}, "
                f"max {self.max / unit:.2f} {name}")


@dataclass
class Adaptation:
    vertices: np.ndarray  # (N, 3) the adapted face
    normals: np.ndarray  # (N, 3) the target's (skin's) normal under each vertex, else its own
    before: Distances
    after: Distances
    matched: float  # fraction of vertices matched in the last round
    rounds: int
    flipped: int  # triangles whose normal turned more than 90 degrees from the start's
    edge_ratio: tuple[float, float]  # 0.5th and 99.5th percentile of edge length ratios
    notes: list[str] = field(default_factory=list)
    shares: tuple[float, float] | None = None  # of the face: matched on the first, second

    def summary(self, unit: float = 1e-3, name: str = "mm") -> str:
        text = (f"distance to the target {self.before.text(unit, name)} -> "
                f"{self.after.text(unit, name)} ({self.rounds} rounds, "
                f"{self.matched:.0%} of the face matched)")
        if self.shares is not None:
            text += (f"; matched on the scan {self.shares[0]:.0%}, on the CT skin "
                     f"{self.shares[1]:.0%}")
        if self.flipped:
            text += f"; {self.flipped} triangles flipped"
        return text


def umbrella_laplacian(n: int, edges: np.ndarray):
    """The sparse (N, N) L with (L x)_i = x_i - mean of x over i's neighbours."""
    import scipy.sparse as sp

    i = np.concatenate([edges[:, 0], edges[:, 1]])
    j = np.concatenate([edges[:, 1], edges[:, 0]])
    degree = np.bincount(i, minlength=n).astype(np.float64)
    w = -1.0 / np.maximum(degree[i], 1.0)
    lap = sp.coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
    return (sp.identity(n, format="csr") + lap) if n else lap


def inner_vertices(triangles: np.ndarray, n: int) -> np.ndarray:
    """(N,) bool: vertices of some triangle and not on the mesh's boundary."""
    used = np.zeros(n, bool)
    used[np.asarray(triangles).ravel()] = True
    edge = topology(triangles, n).boundary
    used[edge.ravel()] = False
    return used


def edge_ratios(before: np.ndarray, after: np.ndarray, edges: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(before[edges[:, 0]] - before[edges[:, 1]], axis=1)
    b = np.linalg.norm(after[edges[:, 0]] - after[edges[:, 1]], axis=1)
    return b / np.maximum(a, 1e-30)


SLIVER = 0.01  # of the median triangle area: a triangle this thin has no orientation to keep


def _area_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F, 3) each triangle's normal, twice its area long."""
    p = vertices[triangles]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def slivers(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F,) bool: triangles of less than SLIVER of the median area (a decimated mesh's)."""
    area = np.linalg.norm(_area_normals(vertices, triangles), axis=1)
    return area < SLIVER * np.median(area)


def flipped_triangles(before: np.ndarray, after: np.ndarray, triangles: np.ndarray,
                      skip_slivers: bool = False) -> np.ndarray:
    """(F,) bool: triangles whose normal points against the same triangle's before;
    ``skip_slivers``: not the slivers (whose normal is noise)."""
    flipped = np.einsum("ij,ij->i", _area_normals(before, triangles),
                        _area_normals(after, triangles)) <= 0
    return flipped & ~slivers(before, triangles) if skip_slivers else flipped


def turn_cosines(before: np.ndarray, after: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F,) the cosine of the angle each triangle's normal turned through; -1 for a
    triangle with no area on either side (it has no orientation left)."""
    a, b = _area_normals(before, triangles), _area_normals(after, triangles)
    size = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.divide(np.einsum("ij,ij->i", a, b), size, out=np.full(len(size), -1.0),
                     where=size > 0)


EDGE_RANGE = (0.5, 2.0)  # an adapted edge stays within this of its generic length
FAN_FRONT = 0.05  # cosine: a vertex keeps a pillar direction this far in front of its fan
# cosine: the fold guard holds a triangle back from turning past 87 degrees (or further
# than it already had), so that the face stored in float32 cannot take it over 90
FLIP_MARGIN = 0.05


def _unfolded(x0, x, new, tris, topo, thin, generic_fronts, rounds: int = 10):
    """``new``, but where it would flip a triangle (turn it within FLIP_MARGIN of 90
    degrees, unless ``x`` had it turned that far already and it turns back), fold a
    vertex's fan (leave less than
    FAN_FRONT between the best pillar direction and the most nearly edge-on of its
    triangles, where the generic face had twice that) or squash or stretch an edge beyond
    EDGE_RANGE of the generic face's, the vertices around only part way from ``x``
    (halved, then not moved): ``x`` does none of these, so neither does the result.
    ``thin``: the generic face's slivers (their orientation is noise)."""
    edges = topo.edges
    t = np.ones(len(x))
    # A fan keeps FAN_FRONT in front of it; one the generic face has nearly folded
    # already (a decimation's crumpled spot) is left as it is.
    guarded = generic_fronts >= 2 * FAN_FRONT
    held = np.full(len(x), FAN_FRONT)
    margin, direction = fan_fronts(x, tris, enough=held, skip=thin, only=guarded)
    front = np.minimum(held, margin) - 1e-9
    fan_check = guarded.copy()
    folds = np.zeros(len(x), bool)
    turned = turn_cosines(x0, x, tris)
    tri_ok, edge_ok = np.ones(len(tris), bool), np.ones(len(edges), bool)
    tri_check, edge_check = np.ones(len(tris), bool), np.ones(len(edges), bool)
    for k in range(rounds + len(x)):
        candidate = x + t[:, None] * (new - x)
        # only what a changed step can have changed is looked at again
        tc, ec = np.flatnonzero(tri_check), np.flatnonzero(edge_check)
        turn = turn_cosines(x0, candidate, tris[tc])
        tri_ok[tc] = thin[tc] | (turn > FLIP_MARGIN) | ((turn >= turned[tc]) & (turn > 0))
        ratio = edge_ratios(x0, candidate, edges[ec])
        edge_ok[ec] = (ratio >= EDGE_RANGE[0]) & (ratio <= EDGE_RANGE[1])
        near = np.zeros(len(x), bool)
        near[tris[~tri_ok].ravel()] = True
        near[edges[~edge_ok].ravel()] = True
        if not near.any() and fan_check.any():  # the dearer test once the others pass
            folds[fan_check] = (fan_fronts(candidate, tris, direction, front, skip=thin,
                                           only=fan_check)[0] < front)[fan_check]
            fan_check[:] = False
            near |= folds
        if not near.any():
            return candidate
        near[topo.cols[near[topo.rows]]] = True
        t[near] = t[near] * 0.5 if k < rounds else 0.0
        tri_check = near[tris].any(axis=1)
        edge_check = near[edges].any(axis=1)
        changed = near.copy()  # a fan changes with any of its vertices
        changed[topo.cols[near[topo.rows]]] = True
        fan_check |= changed & guarded
    return x


DRIFT_RINGS = 6  # an unmatched vertex moves at most as far as the matched ones this near
DRIFT_SLACK = 1.25


def bounded_drift(x0: np.ndarray, x: np.ndarray, matched: np.ndarray, edges: np.ndarray,
                  rings: int = DRIFT_RINGS) -> tuple[np.ndarray, int]:
    """``x`` with each unmatched vertex's displacement from ``x0`` no longer than
    DRIFT_SLACK x the largest of the matched vertices within ``rings`` edges (the whole
    matched set's when none is that near): the bending term alone leaves a part with
    no target free to swing. Returns (x, how many were held)."""
    disp = x - x0
    length = np.linalg.norm(disp, axis=1)
    if matched.all() or not matched.any():
        return x, 0
    bound = np.where(matched, length, -1.0)
    a, b = edges[:, 0], edges[:, 1]
    for _ in range(rings):
        grown = bound.copy()
        np.maximum.at(grown, a, bound[b])
        np.maximum.at(grown, b, bound[a])
        bound = grown
    bound = np.where(bound < 0, length[matched].max(), bound) * DRIFT_SLACK
    over = ~matched & (length > bound + 1e-12)
    if not over.any():
        return x, 0
    out = x.copy()
    out[over] = x0[over] + disp[over] * (bound[over] / length[over])[:, None]
    return out, int(over.sum())


def _pcg_solve(system, rhs, lu, start, tolerance=1e-10, iterations=200):
    """Conjugate gradients on each column, preconditioned by a nearby factorisation."""
    from scipy.sparse.linalg import LinearOperator, cg

    n = system.shape[0]
    m = LinearOperator((n, n), matvec=lu.solve)
    out = np.empty_like(rhs)
    for k in range(rhs.shape[1]):
        x, info = cg(system, rhs[:, k], x0=start[:, k], M=m, rtol=tolerance, maxiter=iterations)
        if info != 0:  # not converged: the exact system, factorised
            return factor(system).solve(rhs)
        out[:, k] = x
    return out


def factor(system):
    """The symmetric positive definite system factored (``cholesky.factor_spd``)."""
    return factor_spd(system)


def adapt(vertices: np.ndarray, triangles: np.ndarray, nearest: Nearest,
          settings: Settings | None = None, landmarks: tuple[np.ndarray, np.ndarray] | None = None,
          ) -> Step[Adaptation]:
    """Deform ``vertices`` onto the target ``nearest`` describes (generator: yields Progress).

    ``landmarks``: (face vertex indices, target points) pairs, kept as soft constraints.
    """
    import scipy.sparse as sp

    settings = settings or Settings()
    settings.check()
    x0 = np.asarray(vertices, np.float64)
    tris = np.asarray(triangles, np.int64).reshape(-1, 3)
    n = len(x0)
    if len(tris) == 0:
        raise FaceTissueError("the face has no polygons: adaptation needs its triangles")
    topo = topology(tris, n)
    edges = topo.edges
    used = np.zeros(n, bool)
    used[tris.ravel()] = True
    inner = inner_vertices(tris, n)
    size = float(np.linalg.norm(np.ptp(x0[used], axis=0)))
    mean_edge = float(np.mean(np.linalg.norm(x0[edges[:, 0]] - x0[edges[:, 1]], axis=1)))
    if not size > 0 or not mean_edge > 0:
        raise FaceTissueError("the face is degenerate (all its vertices in one place)")
    lap = umbrella_laplacian(n, edges)
    bending = (lap.T @ lap).tocsc()
    # Stiffness per the schedule, for this mesh's resolution (see REFERENCE_EDGE).
    resolution = (REFERENCE_EDGE / (mean_edge * settings.metres_per_unit)) ** 4
    bending_x0 = bending @ x0

    if landmarks is not None and len(landmarks[0]):
        lm_index = np.asarray(landmarks[0], np.int64)
        lm_target = np.asarray(landmarks[1], np.float64).reshape(-1, 3)
        if lm_index.min() < 0 or lm_index.max() >= n:
            raise FaceTissueError(f"a landmark names face vertex {int(lm_index.max())}, but the "
                                  f"face has {n} vertices")
    else:
        lm_index = np.zeros(0, np.int64)
        lm_target = np.zeros((0, 3))
    lm_w = np.zeros(n)
    np.add.at(lm_w, lm_index, settings.landmark_weight)
    lm_rhs = np.zeros((n, 3))
    np.add.at(lm_rhs, lm_index, settings.landmark_weight * lm_target)

    first = nearest(x0)
    d0 = np.linalg.norm(first.points - x0, axis=1)
    before = _distance_stats(d0, inner if inner.any() else used)
    # Matches beyond this are noise, a wrong surface or another part of the body: the
    # start's own spread sets it, never more than a fifth of the face's size.
    reach = min(max(4.0 * float(np.percentile(d0[used], 90)), 0.02 * size), 0.2 * size)
    cos_max = np.cos(settings.max_angle)

    thin = slivers(x0, tris)
    generic_fronts = fan_fronts(x0, tris, skip=thin)[0]
    factored = (None, None)
    x = x0.copy()
    total = len(settings.stiffness) * settings.iterations
    done = 0
    rounds = 0
    matched = 0.0
    shares = None
    held = 0
    yield Progress(0.0, "matching the face to the target")
    for stage, alpha in enumerate(settings.stiffness):
        a = alpha * resolution
        for it in range(settings.iterations):
            match = first if rounds == 0 else nearest(x)
            normals = vertex_normals(x, tris)
            d = np.linalg.norm(match.points - x, axis=1)
            facing = np.einsum("ij,ij->i", normals, match.normals) >= cos_max
            ok = used & ~match.on_boundary & facing & (d <= reach)
            matched = float(ok[used].mean())
            if match.second is not None:
                shares = (float((ok & ~match.second)[used].mean()),
                          float((ok & match.second)[used].mean()))
                if rounds == 0 and not (ok & ~match.second).any():
                    raise FaceTissueError(
                        f"no face vertex has a match on the target (the scan) within "
                        f"{reach * 1000:.0f} mm facing the same way: register the scan onto "
                        "the CT skin (Register Scan to CT) and the face onto the scan")
            if not ok.any():
                raise FaceTissueError(
                    f"no face vertex has a match on the target within {reach * 1000:.0f} mm "
                    "facing the same way: register the face onto the target first (Align "
                    "from Pairs, Refine on Surface)")
            w = ok.astype(np.float64)
            rhs = w[:, None] * match.points + a * bending_x0 + lm_rhs
            # Vertices of no triangle follow nothing: pin them where they are.
            loose = ~used
            rhs[loose] += x0[loose]
            system = sp.diags(w + lm_w + loose.astype(np.float64)) + a * bending
            if factored[0] != alpha:  # once per stiffness
                factored = (alpha, factor(system))
                new = factored[1].solve(rhs)
            else:  # the matches changed a little: the stage's factorisation preconditions
                new = _pcg_solve(system.tocsr(), rhs, factored[1], x)
            new[loose] = x0[loose]  # exactly, not to the solver's round-off
            new, held = bounded_drift(x0, new, ok, edges)
            # A round may fold a thin part (the lips' slit, an eyelid) over itself: there
            # the vertices go only part of the way. Last, so that nothing after it (the
            # drift bound pulls vertices back) can fold what it left unfolded.
            new = _unfolded(x0, x, new, tris, topo, thin, generic_fronts)
            step = float(np.abs(new - x).max())
            x = new
            rounds += 1
            done += 1
            yield Progress(done / total, f"stiffness {alpha:g} ({stage + 1} of "
                                         f"{len(settings.stiffness)}), round {it + 1}")
            if step < settings.tolerance * size:
                done += settings.iterations - it - 1
                break
    last = nearest(x)
    after = _distance_stats(np.linalg.norm(last.points - x, axis=1), inner if inner.any() else used)
    normals = vertex_normals(x, tris)
    facing = np.einsum("ij,ij->i", normals, last.normals) >= cos_max
    on = used & ~last.on_boundary & facing
    normals[on] = (last.normals if last.pillar_normals is None else last.pillar_normals)[on]
    ratio = edge_ratios(x0, x, edges)
    flipped = int(flipped_triangles(x0, x, tris, skip_slivers=True).sum())
    notes = []
    if held:
        notes.append(f"{held} unmatched vertices held to their matched neighbours' "
                     "displacement (no target under them)")
    if flipped:
        notes.append(f"{flipped} triangles flipped against the generic face: raise the "
                     "stiffness's last value")
    return Adaptation(x, normals, before, after, matched, rounds, flipped,
                      (float(np.percentile(ratio, 0.5)), float(np.percentile(ratio, 99.5))),
                      notes, shares)


def _distance_stats(d: np.ndarray, where: np.ndarray) -> Distances:
    d = d[where]
    return Distances(float(np.median(d)), float(np.percentile(d, 95)), float(d.max()))


def mesh_target(vertices: np.ndarray, triangles: np.ndarray) -> Nearest:
    """Closest points on a triangle mesh (vectorised: ``geometry.closest_on_mesh``), with
    its boundary marked and its normals interpolated from its vertex normals (smooth, as
    the skin is)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0:
        raise FaceTissueError("the target has no faces: a surface to fit onto needs triangles")
    # One vertex where the file split it (STL, glTF's UV seams): a seam is no edge, and
    # its normal is both sides'
    same = welded(v)
    joined = same[t]
    boundary_vertex = np.zeros(len(v), bool)
    boundary_vertex[topology(joined, len(v)).boundary.ravel()] = True
    boundary_face = boundary_vertex[joined].any(axis=1)
    vertex_n = vertex_normals(v, joined)[same]
    closest = closest_on_mesh(v, t)

    def nearest(points: np.ndarray) -> Match:
        tri, bary = closest(np.asarray(points, np.float64))
        where = np.einsum("kj,kjc->kc", bary, v[t[tri]])
        normals = np.einsum("kj,kjc->kc", bary, vertex_n[t[tri]])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
        return Match(where, normals, boundary_face[tri])

    return nearest


def both_targets(first: Nearest, second: Nearest, gate: float = 0.002) -> Nearest:
    """The first target (the scan) where it covers, the second (the CT skin it is
    registered onto) where it does not: past its edge, in its holes, or where the
    scan's closest point is more than ``gate`` farther than the skin's.

    The pillars' normals (``Match.pillar_normals``) are the second's wherever it lies
    within ``gate``: the two are one surface there, and a scan's normals carry its mesh's
    irregularity and its noise (15 degrees off the skin's at a sliver of a re-meshed
    scan), which would tilt the tissue's pillars and so change the thickness; the scan's
    own only where it holds what the CT does not (hair, clothes). The matching keeps the
    scan's own normals (its points' planes)."""

    def nearest(points: np.ndarray) -> Match:
        a, b = first(points), second(points)
        da = np.linalg.norm(a.points - points, axis=1)
        db = np.linalg.norm(b.points - points, axis=1)
        use_b = a.on_boundary | (da > db + gate)
        pick = use_b[:, None]
        normals = np.where(pick, b.normals, a.normals)
        return Match(np.where(pick, b.points, a.points), normals,
                     np.where(use_b, b.on_boundary, a.on_boundary), use_b,
                     np.where((db <= gate)[:, None], b.normals, normals))

    return nearest


@dataclass
class FaceFit:
    start: np.ndarray  # 4x4: the face's placement before the non-rigid fit (local to world)
    start_text: str  # how the start was found
    adaptation: Adaptation


def fit_face(local: np.ndarray, matrix: np.ndarray, triangles: np.ndarray, nearest: Nearest,
             settings: Settings | None = None,
             pairs: tuple[np.ndarray, np.ndarray] | None = None, mode: str = "SIMILARITY",
             icp_iterations: int = 30) -> Step[FaceFit]:
    """The whole adaptation of a face: a start from the landmark pairs (face vertex
    indices, target points) when there are any, refined by ICP onto the target (the
    mode's freedom), then the non-rigid fit with the pairs as soft constraints.

    ``local`` (N, 3) the face's vertices in its own coordinates, ``matrix`` its
    placement now. Returns the start placement and the adapted vertices (world).
    """
    local = np.asarray(local, np.float64)
    m = np.asarray(matrix, np.float64)
    used = np.zeros(len(local), bool)
    used[np.asarray(triangles, np.int64).ravel()] = True
    yield Progress(0.0, "placing the face on the target")
    # Corrections are found in world space and put before the placement, so RIGID keeps
    # the face's size (its file's units live in the placement).
    starts = [("from its placement", m)]
    if pairs is not None and len(pairs[0]):
        index, points = np.asarray(pairs[0], np.int64), np.asarray(pairs[1], np.float64)
        # The pairs name CT points; on another target (a scan), their nearest points on it.
        points = nearest(points).points
        fit = fit_transform(local[index] @ m[:3, :3].T + m[:3, 3], points, mode)
        starts.append((f"from {len(index)} pairs (RMS {fit.rms * 1000:.2f} mm)", fit.matrix @ m))
        pairs = (index, points)

    def icp_nearest(p):
        match = nearest(p)
        return match.points, match.normals

    # ICP from each start; the one that ends nearer the target wins (pairs picked roughly
    # must not undo a placement that was already good).
    best = None
    for text, start in starts:
        icp = refine_icp(local[used] @ start[:3, :3].T + start[:3, 3], np.eye(4), icp_nearest,
                         mode=mode, iterations=icp_iterations)
        if best is None or icp.rms_after < best[1].rms_after:
            best = (text, icp, icp.matrix @ start)
    text, icp, m = best
    text += f", ICP {icp.rms_before * 1000:.2f} -> {icp.rms_after * 1000:.2f} mm"
    world = local @ m[:3, :3].T + m[:3, 3]
    adaptation = yield from scaled(adapt(world, triangles, nearest, settings, pairs), 0.1, 1.0)
    return FaceFit(m, text, adaptation)

