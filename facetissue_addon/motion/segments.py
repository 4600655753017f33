"""Bone segments: pieces of bone that move rigidly, and the tissue that follows them.

A segment is a set of face vertices; the bone (inner) nodes of their prisms ride on one
rigid piece of bone (the mandible, a genioplasty's chin). Moving a segment moves those
bone nodes, and the pieces of exo-surface under the vertices' skin and fascia nodes
(the skull contact), by the segment's rigid transform relative to its rest; bone nodes
in no segment stay where they are. The steady state of the tissue with the bone so
posed is the soft-tissue prediction of the move (mass-spring planning, as Mollemans et
al. 2007 with a mass-tensor model).

The model is exactly invariant under rigid motion: its springs act on the distances
between nodes (not linearised), its volumes and folding guard on determinants, the
skull contact moves with the bone. So a rigid move of all the bone moves the face
rigidly, however large the rotation; a large move is solved in increments, each one
started from the last with the segments' nodes carried rigidly.
"""

from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceTissueError
from ..face import mediapipe
from .mass_spring import BONE
from .muscles import activation_vector
from .simulation import Simulation, Solve, inverted_prisms

MANDIBLE, CHIN = "Mandible", "Chin"
# increments of a large move: at most this rotation (radians) or translation (m) each
MAX_TURN, MAX_SHIFT = np.radians(4.0), 3e-3
MAX_INCREMENTS = 64
# the cheeks ride on the mandible this far below the mouth's corners (m): above, they
# lie over the teeth's crowns and are tied to the bone only at the vestibule's fold
CHEEK_MARGIN = 10e-3
# the soft-tissue points the prediction reports (MediaPipe's landmarks)
REPORT_POINTS = {"soft pogonion": mediapipe.SOFT_POGONION,
                 "labrale superius": mediapipe.LABRALE_SUPERIUS,
                 "labrale inferius": mediapipe.LABRALE_INFERIUS,
                 "subnasale": mediapipe.SUBNASALE, "menton": mediapipe.SOFT_MENTON}


@dataclass
class Rigid:
    """x -> R x + t."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_matrix(cls, m) -> "Rigid":
        """From a 4 x 4 (an object's world matrix relative to its rest); its rotation
        part is orthonormalised (an Empty scaled by the artist moves no bone)."""
        m = np.asarray(m, np.float64).reshape(4, 4)
        u, _s, vt = np.linalg.svd(m[:3, :3])
        r = u @ vt
        if np.linalg.det(r) < 0:
            raise FaceTissueError("a bone segment's transform mirrors: bone moves rigidly")
        return cls(r, m[:3, 3].copy())

    @classmethod
    def about(cls, pivot, axis=(1.0, 0.0, 0.0), angle: float = 0.0,
              shift=(0.0, 0.0, 0.0)) -> "Rigid":
        """A turn of ``angle`` (radians) about ``axis`` through ``pivot``, then a shift."""
        from scipy.spatial.transform import Rotation

        axis = np.asarray(axis, np.float64)
        r = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        p = np.asarray(pivot, np.float64)
        return cls(r, p - r @ p + np.asarray(shift, np.float64))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) @ self.rotation.T + self.translation

    def angle(self) -> float:
        return float(np.arccos(np.clip((np.trace(self.rotation) - 1) / 2, -1.0, 1.0)))

    def part(self, s: float) -> "Rigid":
        """The fraction ``s`` of the move (the rotation's angle and the translation
        scaled, about the same fixed axis)."""
        from scipy.spatial.transform import Rotation

        rv = Rotation.from_matrix(self.rotation).as_rotvec()
        r = Rotation.from_rotvec(rv * s).as_matrix()
        # the screw's fixed point: the translation's part off the axis turns with it
        return Rigid(r, _partial_translation(self.rotation, self.translation, r, s))

    def is_identity(self, tol: float = 1e-12) -> bool:
        return bool(np.abs(self.rotation - np.eye(3)).max() <= tol
                    and np.abs(self.translation).max() <= tol)


def _partial_translation(r_full, t_full, r_part, s):
    """The translation of a screw motion's fraction s: the rotation's fixed point c (the
    least-squares solution of (I - R) c = t off the axis) stays fixed, the slide along
    the axis scales with s."""
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(r_full).as_rotvec()
    angle = np.linalg.norm(rv)
    if angle < 1e-12:
        return s * np.asarray(t_full)
    axis = rv / angle
    slide = axis * (axis @ t_full)
    c = np.linalg.lstsq(np.eye(3) - r_full, t_full - slide, rcond=None)[0]
    return c - r_part @ c + s * slide


@dataclass
class Segment:
    name: str
    vertices: np.ndarray  # (K,) face vertex indices
    pivot: np.ndarray  # (3,) m: the segment's rest (its Empty's place)


@dataclass
class Prediction:
    solve: Solve
    skin: np.ndarray  # (N, 3) the face's vertices
    displacement: np.ndarray  # (N,) m
    increments: int
    converged: bool
    residual: float  # N, the largest net force left (the last increment)
    unconverged: list = field(default_factory=list)  # fractions of the move whose
    # increment did not converge
    inverted: int = 0  # prisms inverted in the result
    flips: int = 0  # skin triangles turned over
    report: dict = field(default_factory=dict)  # point -> (skin, bone, ratio) m, m, -


def tied_vertices(ms) -> np.ndarray:
    """(N,) bool: face vertices whose bone node holds some tissue (a spring or a
    volume of a prism ends on it)."""
    used = np.zeros(3 * ms.n, bool)
    used[ms.springs.ravel()] = True
    used[ms.wedges.ravel()] = True
    return used[2 * ms.n:] & (ms.layers[2 * ms.n:] == BONE)


def check_segment(ms, name: str, vertices) -> np.ndarray:
    """The vertices of a segment, checked: some, all on the face, and some of them tied
    to the bone."""
    v = np.unique(np.asarray(vertices, np.int64).ravel())
    if not len(v):
        raise FaceTissueError(f"bone segment {name!r}: its vertex group is empty")
    if v.min() < 0 or v.max() >= ms.n:
        raise FaceTissueError(f"bone segment {name!r}: its vertices are not all on the "
                              f"face ({ms.n} vertices)")
    if not tied_vertices(ms)[v].any():
        raise FaceTissueError(f"bone segment {name!r}: none of its {len(v)} vertices has a "
                              "prism tied to the bone, so it moves no tissue")
    return v


def labels(n: int, segments) -> np.ndarray:
    """(N,) the segment (index into ``segments``) of each face vertex, -1 for none. A
    vertex in two segments rides on the smaller (the chin cut from the mandible: its
    Empty is the mandible's child, so it follows the jaw too)."""
    out = np.full(n, -1)
    order = sorted(range(len(segments)), key=lambda k: -len(segments[k].vertices))
    for k in order:
        out[np.asarray(segments[k].vertices, np.int64)] = k
    return out


def carried(positions: np.ndarray, n: int, vertex_labels, transforms) -> np.ndarray:
    """Every node (any layer) of a segment's vertices moved by its transform."""
    out = np.array(positions, np.float64, copy=True)
    node_labels = np.tile(vertex_labels, len(out) // n)
    for k, t in enumerate(transforms):
        sel = node_labels == k
        if sel.any():
            out[sel] = t.apply(out[sel])
    return out


def pose(sim: Simulation, vertex_labels: np.ndarray, transforms) -> None:
    """Holds each segment's bone nodes at their rest moved by its transform, carries the
    exo-surface under its vertices' nodes and its vertices' rigid carriers (for the
    vertices of no prism) with it."""
    n = sim.n
    sim.anchor = carried(sim.x0, n, vertex_labels, transforms)
    sim.base = sim.anchor[:n].copy()
    if len(sim.lip_pairs):  # lip on lip: the upper lip's rest direction turns with its bone
        normal = sim.lip_rest_normal.copy()
        upper = vertex_labels[sim.lip_pairs[:, 0] % n]
        for k, t in enumerate(transforms):
            normal[upper == k] = normal[upper == k] @ t.rotation.T
        sim.lip_normal = normal
    # the skin's guard: each skin triangle's rest normal turns with its bone, as the flip
    # test has it
    sim.skin_normal = turned_with_bone(sim.skin_rest_normal, sim.skin_tris, vertex_labels,
                                       transforms)
    _pose_muscles(sim, vertex_labels, transforms)
    # a bone triangle across a cut (its bone nodes on different pieces) is torn, no bone:
    # the guard keeps the tissue above it no more (its lower triangle's corners)
    lower = sim.guard[:, :3]
    lab = np.asarray(vertex_labels)[lower % n]
    torn = (lower >= 2 * n).all(axis=1) & (lab != lab[:, :1]).any(axis=1)
    sim.unguarded = np.zeros(sim.guard.shape, bool)
    sim.unguarded[torn, 3:] = True
    if sim.nearest is None:
        return
    # the upper lip keeps off the teeth under a moved bone (Simulation.allowed_posed)
    posed = bool((np.asarray(vertex_labels) >= 0).any())
    sim.allowed = sim.allowed_posed if posed else sim.allowed_rest
    sim.tied = posed
    q, nrm, shape = (a.copy() for a in sim.skull_rest)
    free_labels = vertex_labels[sim.free % n]
    for k, t in enumerate(transforms):
        sel = free_labels == k
        if not sel.any():
            continue
        r = t.rotation
        q[sel] = t.apply(q[sel])
        nrm[sel] = nrm[sel] @ r.T
        shape[sel] = np.einsum("ij,kjl,ml->kim", r, shape[sel], r)
    sim.skull_point, sim.skull_normal, sim.skull_shape = q, nrm, shape


def bone_force(sim: Simulation, transforms) -> float:
    """The force a solve's tolerance is relative to when the bone moves: a median spring
    stretched by the largest move of a bone node."""
    bone = sim.x0[2 * sim.n:]
    move = max([float(np.linalg.norm(t.apply(bone) - bone, axis=1).max()) for t in transforms]
               + [0.0])
    return float(np.median(sim.ms.stiffness)) * move


def _pose_muscles(sim: Simulation, vertex_labels, transforms) -> None:
    """A muscle's head is on the bone: it rides on the segment of the bone node nearest
    to it (the mentalis and depressor anguli oris on the mandible), its pull's plane
    turned with it."""
    forces = sim.muscles
    if not len(forces.nodes):
        return
    if not hasattr(sim, "_muscle_rest"):
        bone = sim.x0[2 * sim.n:]
        heads = np.array([m.head for m in forces.muscles]).reshape(-1, 3)
        nearest = np.argmin(np.linalg.norm(bone[None] - heads[:, None], axis=2), axis=1)
        sim._muscle_rest = (forces.centres.copy(), forces.planes.copy(), nearest)
    centres, planes, head_vertex = sim._muscle_rest
    centres, planes = centres.copy(), planes.copy()
    node_label = np.asarray(vertex_labels)[head_vertex][forces.owner]
    for k, t in enumerate(transforms):
        sel = node_label == k
        if sel.any():
            centres[sel] = t.apply(centres[sel])
            planes[sel] = np.einsum("ij,kjl,ml->kim", t.rotation, planes[sel], t.rotation)
    forces.centres, forces.planes = centres, planes


def increments_for(transforms) -> int:
    worst = 1
    for t in transforms:
        k = max(t.angle() / MAX_TURN, float(np.linalg.norm(t.translation)) / MAX_SHIFT)
        worst = max(worst, int(np.ceil(k - 1e-9)))
    return min(worst, MAX_INCREMENTS)


def turned_with_bone(normals: np.ndarray, triangles: np.ndarray, vertex_labels,
                     transforms) -> np.ndarray:
    """(F, 3) each triangle's ``normals`` turned by its bone: the segment of most of its
    vertices (unturned for none)."""
    lab = np.asarray(vertex_labels)[triangles]
    major = np.where(lab[:, 1] == lab[:, 2], lab[:, 1], lab[:, 0])
    out = np.array(normals, np.float64, copy=True)
    for k, t in enumerate(transforms):
        sel = major == k
        out[sel] = out[sel] @ t.rotation.T
    return out


def flipped_triangles(rest: np.ndarray, now: np.ndarray, triangles: np.ndarray,
                      vertex_labels=None, transforms=()) -> np.ndarray:
    """(F,) bool: skin triangles whose normal has turned 90 degrees or more from its rest
    normal turned by its bone (the segment of most of its vertices), so a piece moved
    rigidly is no flip, however far it turns."""
    def normals(p):
        a, b, c = p[triangles[:, 0]], p[triangles[:, 1]], p[triangles[:, 2]]
        return np.cross(b - a, c - a)
    before = normals(rest)
    if vertex_labels is not None and len(transforms):
        before = turned_with_bone(before, triangles, vertex_labels, transforms)
    proper = np.linalg.norm(before, axis=1) > 0  # a degenerate triangle has no side
    return proper & (np.einsum("ij,ij->i", before, normals(now)) <= 0)


def predict(sim: Simulation, segments, transforms, activations=None,
            max_iterations: int = 200, increments: int | None = None) -> Prediction:
    """The steady state with each segment's bone moved by its transform (``Rigid``),
    under ``activations`` (none by default). Large moves are taken in increments."""
    if len(segments) != len(transforms):
        raise FaceTissueError(f"{len(transforms)} transforms for {len(segments)} segments")
    ms, n = sim.ms, sim.n
    for seg in segments:
        check_segment(ms, seg.name, seg.vertices)
    vertex_labels = labels(n, segments)
    a = activation_vector(sim.muscles.muscles, activations)
    steps = increments or increments_for(transforms)
    force = bone_force(sim, transforms)
    lu = sim._factor(None, sim.x0, np.zeros_like(a), None, None)  # minimise's, at rest
    x = sim.x0.copy()
    before = [Rigid() for _ in transforms]
    unconverged = []
    solve = None
    done, ds, taken = 0.0, 1.0 / steps, 0
    while done < 1.0 - 1e-12:
        s = min(done + ds, 1.0)
        now = [t.part(s) for t in transforms]
        # the step's own motion of each segment carries its nodes to the start
        rigid = carried(x, n, vertex_labels, [relative(b, c) for b, c in zip(before, now)])
        pose(sim, vertex_labels, now)
        start = _start(sim, x, rigid, a, lu, vertex_labels)
        if start is None:
            start = x.copy()  # every start folds a prism: from where the tissue is
            start[ms.fixed] = sim.anchor[ms.fixed]
            if not np.isfinite(sim.energy(start, a)):
                if ds <= 1.0 / (4 * MAX_INCREMENTS):
                    reset(sim)  # the model stays usable
                    raise FaceTissueError(
                        f"the bone's move folds a prism at {100 * s:.1f}% of the way, before "
                        "the tissue can follow, even in the smallest increments")
                ds *= 0.5  # a shorter increment: the tissue follows closer behind
                continue
        solve = sim.minimise(start, a, None, None, max_iterations, key=None,
                             force_scale=force, preconditioner=lu)
        # the last factorisation made on the way is the nearest to the next increment
        if solve.preconditioner is not None:
            lu = solve.preconditioner
        taken += 1
        if not solve.converged:
            unconverged.append(round(s, 4))
        x, before, done = solve.positions, now, s
        ds = min(2.0 * ds, 1.0 / steps)  # past what folded, longer increments again
    rest_skin = sim.x0[:n]
    skin = solve.skin
    flips = int(flipped_triangles(rest_skin, skin, ms.triangles, vertex_labels,
                                  transforms).sum())
    result = Prediction(solve, skin, np.linalg.norm(skin - rest_skin, axis=1), taken,
                        not unconverged, solve.residual, unconverged,
                        int(inverted_prisms(ms, solve.positions, sim.unguarded).sum()), flips)
    if mediapipe.is_mediapipe(n, ms.face_triangles if ms.face_triangles is not None
                              else ms.triangles):
        bone = np.linalg.norm(sim.anchor[2 * n:] - sim.x0[2 * n:], axis=1)
        for label, v in REPORT_POINTS.items():
            d, b = float(result.displacement[v]), float(bone[v])
            result.report[label] = (d, b, d / b if b > 1e-9 else None)
    reset(sim)  # the model (cached by the operators) back at rest
    return result


def _start(sim: Simulation, x, rigid, a, lu, vertex_labels):
    """Newton's start for an increment (the bone already posed): of the segments' nodes
    carried rigidly (exact when all the bone moves as one) and the tissue's linear
    response to the bone's move (smooth across a segment's edge, where the rigid carry
    shears the prisms), the one of lower energy; None when both fold a prism."""
    best, lowest = None, np.inf
    one = bool((vertex_labels == vertex_labels[0]).all())  # all the bone as one: exact
    for trial in (rigid,) if one else (rigid, sim.follow(x, a, sim.anchor, lu)):
        trial = trial.copy()
        trial[sim.ms.fixed] = sim.anchor[sim.ms.fixed]
        e = sim.energy(trial, a)
        if e < lowest:
            best, lowest = trial, e
    return best


def reset(sim: Simulation) -> None:
    """Back at rest: every bone segment home."""
    pose(sim, np.full(sim.n, -1), [])


# -- segments from the face's landmarks ----------------------------------------------------

def suggest(outer: np.ndarray, inner: np.ndarray, triangles) -> list[Segment]:
    """Mandible and Chin for a face of MediaPipe's topology (z up, x across):

    - Mandible: the face below the lips' slit between the mouth's corners and below the
      corners' height outside them (the lower lip, chin and jaw line, the cheeks from
      ``CHEEK_MARGIN`` below the occlusal plane), its pivot between the condyles: the
      midpoint of the bone under the face's outermost contour points (234, 454, just
      in front of the ears), turning about the axis across (x);
    - Chin (genioplasty): below the mentolabial sulcus (sm, 18), between the mental
      foramina (about the mouth's corners across), its pivot the bone under soft
      pogonion."""
    outer = np.asarray(outer, np.float64)
    inner = np.asarray(inner, np.float64)
    if not mediapipe.is_mediapipe(len(outer), triangles):
        raise FaceTissueError("suggesting bone segments needs a face of MediaPipe's "
                              f"topology (468 vertices), not {len(outer)} vertices")
    corners = outer[list(mediapipe.MUSCLE_LANDMARKS["mouth_corner"])]
    corner_z = float(corners[:, 2].mean())
    mid_x = float(corners[:, 0].mean())
    half = 0.5 * float(np.abs(corners[0, 0] - corners[1, 0]))
    upper = np.asarray(mediapipe.UPPER_LIP_INNER)
    lower = np.asarray(mediapipe.LOWER_LIP_INNER)
    # between the corners, all below the slit (the middle of the lips' inner contours):
    # the whole lower lip, or its corner's triangles straddle the cut and fold
    slit = 0.5 * (outer[upper] + outer[lower])
    order = np.argsort(slit[:, 0])
    slit_z = np.interp(outer[:, 0], slit[order, 0], slit[order, 2])
    inside = (outer[:, 0] > slit[:, 0].min()) & (outer[:, 0] < slit[:, 0].max())
    below = np.where(inside, outer[:, 2] < slit_z, outer[:, 2] < corner_z - CHEEK_MARGIN)
    below[upper] = False
    below[np.setdiff1d(lower, upper)] = True  # without the corners
    mandible = np.flatnonzero(below)
    ears = inner[[234, 454]]
    pivot = ears.mean(axis=0)
    sulcus_z = float(outer[18, 2])
    chin = np.flatnonzero((outer[:, 2] < sulcus_z) & (np.abs(outer[:, 0] - mid_x) < half))
    return [Segment(MANDIBLE, mandible, pivot),
            Segment(CHIN, chin, inner[mediapipe.SOFT_POGONION].copy())]


# -- the jaw -----------------------------------------------------------------------------------

# ARKit's jaw blendshapes as moves of the Mandible at full strength: jawOpen turns it
# about the condyles' axis, the others slide it (Left and Right the patient's own).
JAW_OPEN_ANGLE = np.radians(12.0)
JAW_SLIDE = 5e-3  # m
JAW_PRESETS = ("jawOpen", "jawForward", "jawLeft", "jawRight")


def anterior(outer: np.ndarray) -> np.ndarray:
    """The face's forward direction, horizontal (z up): toward pronasale from the face's
    middle (MediaPipe's vertex order), else toward the face's mean normal side."""
    outer = np.asarray(outer, np.float64)
    tip = outer[mediapipe.PRONASALE] if len(outer) == mediapipe.VERTICES else outer[
        np.argmax(np.linalg.norm(outer - outer.mean(axis=0), axis=1))]
    d = tip - outer.mean(axis=0)
    d[2] = 0.0
    if np.linalg.norm(d) < 1e-9:
        raise FaceTissueError("the face has no forward direction to move the jaw along")
    return d / np.linalg.norm(d)


def jaw_pose(name: str, mandible: Segment, outer: np.ndarray, strength: float = 1.0) -> Rigid:
    """The Mandible's move for an ARKit jaw preset at ``strength`` (0..1): jawOpen the
    chin down about the axis across through the condyles' pivot."""
    if name not in JAW_PRESETS:
        raise FaceTissueError(f"unknown jaw pose {name!r}: use one of {', '.join(JAW_PRESETS)}")
    if not 0.0 <= strength <= 1.0:
        raise FaceTissueError(f"jaw strength {strength:g} is outside 0-1")
    forward = anterior(outer)
    across = np.cross(np.array([0.0, 0.0, 1.0]), forward)  # horizontal, across the face
    across /= np.linalg.norm(across)
    if name == "jawOpen":
        # the sign that takes the front of the jaw down
        turn = Rigid.about(mandible.pivot, across, JAW_OPEN_ANGLE * strength)
        front = mandible.pivot + forward * 0.05
        if turn.apply(front)[2] > front[2]:
            turn = Rigid.about(mandible.pivot, across, -JAW_OPEN_ANGLE * strength)
        return turn
    if name == "jawForward":
        return Rigid(np.eye(3), forward * JAW_SLIDE * strength)
    left = np.array([1.0, 0.0, 0.0])  # +x is the patient's left (mediapipe.py)
    sign = 1.0 if name == "jawLeft" else -1.0
    return Rigid(np.eye(3), sign * left * JAW_SLIDE * strength)


# -- a bake that follows keyframed segments ---------------------------------------------------

def between(a: Rigid, b: Rigid, s: float) -> Rigid:
    """The fraction ``s`` of the way from pose ``a`` to pose ``b`` (the screw between)."""
    r = b.rotation @ a.rotation.T
    d = Rigid(r, b.translation - r @ a.translation).part(s)
    return Rigid(d.rotation @ a.rotation, d.rotation @ a.translation + d.translation)


def compose(a: Rigid, b: Rigid) -> Rigid:
    """a after b: x -> a(b(x))."""
    return Rigid(a.rotation @ b.rotation, a.rotation @ b.translation + a.translation)


def inverse(a: Rigid) -> Rigid:
    return Rigid(a.rotation.T, -a.rotation.T @ a.translation)


def relative(a: Rigid, b: Rigid) -> Rigid:
    """The move from pose ``a`` to pose ``b``: b a^-1."""
    r = b.rotation @ a.rotation.T
    return Rigid(r, b.translation - r @ a.translation)


REFINE = 2  # a substep that does not converge is taken again in halves, this deep


def _substep(sim, stepper, halves, vertex_labels, a0, a1, b0, b1, s0, s1, depth=0):
    """The step from fraction s0 to s1 of a frame (activations a, bone poses b); taken
    again as two halves (a stepper of half the step) when it does not converge.
    (solve, steps taken)."""
    n = sim.n
    now = [between(a, b, s1) for a, b in zip(b0, b1)]
    last = [between(a, b, s0) for a, b in zip(b0, b1)]
    moves = [relative(p, q) for p, q in zip(last, now)]
    pose(sim, vertex_labels, now)
    state = stepper.state
    solve = stepper.step(a0 + (a1 - a0) * s1,
                         carry=lambda x: carried(x, n, vertex_labels, moves))
    if solve.converged or depth >= len(halves):
        return solve, 1
    half = halves[depth]
    half.state = state  # from where this step began
    mid = 0.5 * (s0 + s1)
    taken = 0
    for lo, hi in ((s0, mid), (mid, s1)):
        solve, k = _substep(sim, half, halves, vertex_labels, a0, a1, b0, b1, lo, hi, depth + 1)
        taken += k
    stepper.state = half.state
    return solve, taken


def animate(sim: Simulation, activations, segments, bone, frames, fps: float = 24.0,
            substeps: int = 2):
    """``simulation.animate`` with the bone following keyframed segments: ``bone(frame)``
    (or ``bone[frame]``) gives each segment's ``Rigid`` at that frame; within a frame,
    each substep takes its share of the move, the segments' nodes carried with it.
    Yields ``simulation.Frame``; the model is back at rest after the last."""
    from .simulation import Frame, Stepper

    frames = list(frames)
    if not frames:
        return None
    if fps <= 0 or substeps < 1:
        raise FaceTissueError(f"a bake needs a positive frame rate and at least one substep "
                              f"(fps {fps}, substeps {substeps})")
    for seg in segments:
        check_segment(sim.ms, seg.name, seg.vertices)
    n = sim.n
    vertex_labels = labels(n, segments)

    def at(table, frame):
        if table is None:
            return None  # the muscles' own activations
        return table(frame) if callable(table) else table[frame]

    names = sim.muscles.muscles
    stepper = Stepper(sim, 1.0 / (fps * substeps))
    halves = [Stepper(sim, 1.0 / (fps * substeps * 2 ** d)) for d in range(1, REFINE + 1)]
    stepper.force_scale = bone_force(sim, [t for f in frames for t in at(bone, f)])
    for half in halves:
        half.force_scale = stepper.force_scale
    before_a = activation_vector(names, at(activations, frames[0]))
    before_b = list(at(bone, frames[0]))
    # the first frame's bone: where the tissue starts, in its steady state there
    if any(not t.is_identity() for t in before_b):
        first = predict(sim, segments, before_b, before_a)
        stepper.state.positions = first.solve.positions.copy()
    try:
        for count, frame in enumerate(frames, start=1):
            target_a = activation_vector(names, at(activations, frame))
            target_b = list(at(bone, frame))
            every, taken = True, 0
            for k in range(1, substeps + 1):
                solve, steps = _substep(sim, stepper, halves, vertex_labels, before_a, target_a,
                                        before_b, target_b, (k - 1) / substeps, k / substeps)
                every &= solve.converged
                taken += steps
            solve.converged = every  # a frame converged when each of its substeps did
            solve.substeps = taken
            before_a, before_b = target_a, target_b
            yield Frame(count / len(frames), f"frame {frame} ({count} of {len(frames)})", frame,
                        solve.skin.copy(), solve)
    finally:
        reset(sim)
    return stepper.state
