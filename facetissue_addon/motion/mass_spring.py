"""The one mass-spring model of the tissue: what the .json export writes and what the
simulation runs (Lee, Terzopoulos and Waters 1995, section 4, "Realistic modeling for
facial animation", SIGGRAPH 95; the report's [YDK95]).

Point masses on three layers: the skin (epidermis) nodes ``0..N-1`` at the face's
vertices, the fascia nodes ``N..2N-1`` part way down each pillar, the bone nodes
``2N..3N-1`` at the inner points, fixed. Springs join them: within the epidermis and
within the fascia along the face's edges, and across the dermal-fatty layer (skin to
fascia) and the muscle layer (fascia to bone), straight down each pillar and across
each prism's sides. Each layer of each prism is a wedge whose volume is kept
(section 4, the volume-preservation force). SI units throughout.

The model is built from the tissue as it is (hand edits included): rest lengths and
rest volumes are measured on it, so at rest every force is zero.
"""

from dataclasses import dataclass, field

import numpy as np

from ..errors import FaceTissueError
from ..geometry import cross
from ..tissue.prisms import corner_jacobians, topology

SKIN, BONE, FASCIA = 0, 1, 2  # node layers; the JSON names them
LAYER_NAMES = {SKIN: "skin", FASCIA: "fascia", BONE: "bone"}
DENSITY = 1050.0  # kg/m^3, soft tissue

# A wedge's closed surface as triangles (corner indices into its six nodes: the lower
# triangle 0, 1, 2 wound like the face triangle, then the upper 3, 4, 5) with weights:
# the caps once, each side quad as the mean of its two splits into triangles, so the
# volume does not depend on a choice of diagonal (the sides of a prism need not be flat).
_CAPS = [(0, 2, 1), (3, 4, 5)]
_SIDES = [(0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)]
WEDGE_FACES = np.array(_CAPS + [t for a, b, c, d in _SIDES
                                for t in ((a, b, c), (a, c, d), (a, b, d), (b, c, d))])
WEDGE_WEIGHTS = np.array([1.0, 1.0] + [0.5] * 12)


@dataclass
class MassSpringParameters:
    """Defaults after the 1995 paper's scheme: a stiff epidermis, a soft dermal-fatty
    layer, a firmer muscle layer, the fascia between. Each spring's stiffness is its
    layer's constant over its rest length (k = c / L, so a chain of a layer's springs
    acts like one spring whatever the mesh size)."""

    fascia_fraction: float = 0.5  # fascia at this fraction of each pillar from the skin
    density: float = DENSITY  # kg/m^3
    constants: dict = field(default_factory=lambda: {  # c in N: k = c / L
        "epidermis": 2.0, "dermal-fatty": 0.1, "fascia": 1.0, "muscle": 0.4})
    damping_ratio: float = 0.05  # of critical damping, for a median spring and node
    safety: float = 0.5  # the time step as a fraction of the explicit stability limit
    # Lee et al. 1995 eq. 2, biphasic springs: past the strain epsilon_c a spring's
    # stiffness rises from alpha to beta (collagen taking over from elastin).
    biphasic_strain: float = 0.15  # epsilon_c
    biphasic_factor: float = 4.0  # beta / alpha; 1 turns it off
    # Lee et al. 1995 eq. 3, volume preservation, as an energy per wedge
    # k_v (V - V_rest)^2 / (2 V_rest): k_v is a bulk modulus, Pa.
    volume_constant: float = 20e3
    # A prism whose smallest corner Jacobian is below this fraction of the median is a
    # sliver (a fix shortened it to almost nothing, as on MediaPipe's closed lips): it
    # carries no tissue and is left out like an opening. Its springs would be floored
    # stiff and a hair from folding: they would pin its vertices to the bone.
    sliver: float = 0.01


@dataclass
class MassSpring:
    positions: np.ndarray  # (M, 3) rest positions, M = 3N
    masses: np.ndarray  # (M,)
    layers: np.ndarray  # (M,) SKIN, FASCIA, BONE
    fixed: np.ndarray  # (M,) bool: bone nodes, and nodes of no prism
    springs: np.ndarray  # (S, 2)
    rest_length: np.ndarray  # (S,)
    stiffness: np.ndarray  # (S,) alpha, N/m
    kinds: list[str]  # (S,)
    time_step: float  # s, stable for semi-implicit Euler with every force of the model
    damping: float  # N s/m on every node
    n: int = 0  # face vertices
    triangles: np.ndarray | None = None  # (F, 3) the prisms' face triangles (no openings)
    wedges: np.ndarray | None = None  # (W, 6) the wedges that keep their volume: node
    # indices, lower triangle then upper (dermal-fatty, then muscle layer unless sliding)
    rest_volume: np.ndarray | None = None  # (W,) m^3, signed (positive when proper)
    volume_constant: float = 0.0  # k_v, Pa
    biphasic_strain: float = np.inf
    biphasic_factor: float = 1.0
    openings: int = 0  # face triangles left out as openings (the lip slit)
    slivers: int = 0  # face triangles left out as slivers
    face_triangles: np.ndarray | None = None  # (F0, 3) every face triangle, left out or not
    sliding: np.ndarray | None = None  # (N,) bool: fascia not tied to the bone
    wedge_prism: np.ndarray | None = None  # (W,) the prism (row of triangles) of each wedge

    @property
    def skin(self) -> np.ndarray:
        return np.arange(self.n)

    @property
    def fascia(self) -> np.ndarray:
        return np.arange(self.n, 2 * self.n)


def wedge_volumes(points: np.ndarray, wedges: np.ndarray,
                  gradient: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Signed volume of each wedge (positive when its lower triangle's right-hand normal
    points toward the upper one) by the divergence theorem over its closed surface;
    with ``gradient``, also d(volume)/d(corner), (W, 6, 3)."""
    p = corners_of(points, wedges)
    p -= p.mean(axis=0)  # volumes are small next to the coordinates
    volume = np.zeros(len(wedges))
    grad = np.zeros_like(p) if gradient else None
    for (a, b, c), w in zip(WEDGE_FACES, WEDGE_WEIGHTS):
        bc = cross(p[b], p[c])
        volume += w * np.sum(p[a] * bc, axis=0)
        if gradient:
            grad[a] += w * bc
            grad[b] += w * cross(p[c], p[a])
            grad[c] += w * cross(p[a], p[b])
    if gradient:
        return volume / 6.0, wedge_major(grad) / 6.0
    return volume / 6.0


def corners_of(points: np.ndarray, wedges: np.ndarray) -> np.ndarray:
    """(K, 3, W) contiguous: each wedge corner's coordinates a row (so the vector
    arithmetic runs over contiguous memory), gathered a corner at a time from the
    points' coordinates as rows (eight times faster than a strided transpose of
    ``points[wedges]``)."""
    rows = np.ascontiguousarray(np.asarray(points, np.float64).T)
    index = np.ascontiguousarray(np.asarray(wedges).T)
    out = np.empty((len(index), 3, index.shape[1]))
    for k, corner in enumerate(index):
        # 'clip': numpy buffers a take into ``out`` that may raise (the indices are the
        # model's own nodes)
        np.take(rows, corner, axis=1, out=out[k], mode="clip")
    return out


def wedge_major(a: np.ndarray) -> np.ndarray:
    """(K, 3, W) (``corners_of``'s layout) to a contiguous (W, K, 3)."""
    return np.ascontiguousarray(np.transpose(a, (2, 0, 1)))


def volume_scale(rest_volume: np.ndarray) -> np.ndarray:
    """The V_rest the volume energy divides by: at least a quarter of the median (as a
    spring's length for its stiffness), so a prism a fix shortened to almost nothing is
    not stiffer without bound."""
    v = np.abs(rest_volume)
    return np.maximum(v, 0.25 * float(np.median(v)) if len(v) else 0.0) + 1e-18


def layer_wedges(n: int, triangles: np.ndarray) -> np.ndarray:
    """(2F, 6): each prism's dermal-fatty wedge (fascia triangle, skin triangle), then each
    muscle-layer wedge (bone triangle, fascia triangle)."""
    t = np.asarray(triangles, np.int64)
    return np.concatenate([np.concatenate([t + n, t], axis=1),
                           np.concatenate([t + 2 * n, t + n], axis=1)])


def build(model, params: MassSpringParameters | None = None) -> MassSpring:
    """The mass-spring model of a tissue (``export.TissueModel``: ``outer``, ``inner``,
    ``triangles``, optional ``openings``, a (F,) bool of face triangles that are an
    opening of the face, such as the lip slit: no prism, no spring, no mass there, so
    nothing glues its sides; optional ``sliding``, a (N,) bool of vertices whose fascia
    is not tied to the bone, such as the lips over the teeth (the oral vestibule): no
    muscle-layer spring from their fascia node, the layer's volume and the skull still
    hold it). Slivers (``params.sliver``) are left out like openings."""
    params = params or MassSpringParameters()
    outer = np.asarray(model.outer, np.float64)
    inner = np.asarray(model.inner, np.float64)
    n = len(outer)
    f = params.fascia_fraction
    if not 0.0 < f < 1.0:
        raise FaceTissueError(f"the fascia fraction must be between 0 and 1, not {f}")
    if params.biphasic_factor < 1.0 or params.biphasic_strain <= 0:
        raise FaceTissueError("biphasic springs stiffen past a positive strain: the factor "
                              f"must be 1 or more (is {params.biphasic_factor}), the strain "
                              f"positive (is {params.biphasic_strain})")
    t = np.asarray(model.triangles, np.int64).reshape(-1, 3)
    openings = getattr(model, "openings", None)
    opening = np.zeros(len(t), bool) if openings is None else np.asarray(openings, bool)
    if len(opening) != len(t):
        raise FaceTissueError(f"{len(opening)} opening flags for {len(t)} triangles")
    if len(t) == 0 or (t.max() >= n if len(t) else False):
        raise FaceTissueError("the tissue has no prisms" if len(t) == 0 else
                              "the tissue's triangles name vertices it does not have")
    jac = corner_jacobians(outer, inner, t).min(axis=1)
    typical = float(np.median(jac[~opening])) if (~opening).any() else 0.0
    sliver = ~opening & (jac < params.sliver * typical) & (jac > 0)
    all_triangles = t
    t = t[~opening & ~sliver]
    if len(t) == 0:
        raise FaceTissueError("the tissue has no prisms (all are openings or slivers)")
    fascia = outer - f * (outer - inner)
    positions = np.concatenate([outer, fascia, inner])
    skin, mid, bone = np.arange(n), np.arange(n, 2 * n), np.arange(2 * n, 3 * n)
    layers = np.concatenate([np.full(n, SKIN), np.full(n, FASCIA), np.full(n, BONE)])
    wedges = layer_wedges(n, t)
    volume = wedge_volumes(positions, wedges)
    # Masses: each wedge gives a sixth of its mass to each corner.
    masses = np.bincount(wedges.ravel(), np.repeat(params.density * np.abs(volume) / 6.0, 6),
                         3 * n)
    edges = topology(t, n).edges
    i, j = edges[:, 0], edges[:, 1]
    groups = [
        ("epidermis", np.stack([skin[i], skin[j]], 1)),
        ("fascia", np.stack([mid[i], mid[j]], 1)),
        ("dermal-fatty", np.concatenate([np.stack([skin, mid], 1),
                                         np.stack([skin[i], mid[j]], 1),
                                         np.stack([skin[j], mid[i]], 1)])),
        ("muscle", np.concatenate([np.stack([mid, bone], 1),
                                   np.stack([mid[i], bone[j]], 1),
                                   np.stack([mid[j], bone[i]], 1)])),
    ]
    sliding = getattr(model, "sliding", None)
    sliding = np.zeros(n, bool) if sliding is None else np.asarray(sliding, bool).reshape(n)
    # The fascia of a sliding vertex is held off the bone by the skull alone: no spring
    # to the bone, and no muscle-layer volume in a prism that has one.
    muscle = groups[3][1]
    groups[3] = ("muscle", muscle[~sliding[muscle[:, 0] - n]])
    held = np.concatenate([np.ones(len(t), bool), ~sliding[t].any(axis=1)])
    wedge_prism = np.tile(np.arange(len(t)), 2)[held]
    springs = np.concatenate([g for _k, g in groups])
    # each spring's kind as its group's number (70k strings made and sorted one by one
    # cost more than the rest of the build)
    code = np.repeat(np.arange(len(groups)), [len(g) for _k, g in groups])
    constant = np.array([params.constants[k] for k, _g in groups])[code]
    rest = np.linalg.norm(positions[springs[:, 0]] - positions[springs[:, 1]], axis=1)
    used = np.zeros(3 * n, bool)
    used[wedges.ravel()] = True
    keep = (rest > 1e-9) & used[springs[:, 0]] & used[springs[:, 1]]
    springs, rest, constant, code = springs[keep], rest[keep], constant[keep], code[keep]
    kinds = np.array([k for k, _g in groups])[code]
    # Near-zero pillars (a prism shortened to almost nothing by a fix) would make a
    # spring stiffer and a node lighter without bound, and the stable time step with
    # them: stiffness uses at least a quarter of the typical length of its kind, and a
    # node weighs at least a tenth of the typical node of its layer.
    floor = np.zeros(len(rest))
    for group in np.unique(code):
        sel = code == group
        floor[sel] = 0.25 * np.median(rest[sel])
    stiffness = constant / np.maximum(rest, floor)
    fixed = (layers == BONE) | ~used
    for layer in (SKIN, FASCIA, BONE):
        sel = (layers == layer) & used
        if sel.any():
            masses[sel] = np.maximum(masses[sel], 0.1 * np.median(masses[sel]))
    masses[~used] = 1.0  # loose vertices: fixed, their mass never matters
    # Signed, so the rest is an equilibrium even for an inverted wedge (the simulation
    # refuses those; the export may write them).
    wedges, rest_volume = wedges[held], volume[held]
    kv = params.volume_constant
    # Explicit stability: omega_max^2 <= max over nodes of the block Gershgorin row sum
    # of the stiffness matrix over mass: springs in their stiff phase (beta, at both
    # ends: 2 sum k) and the volume term's (k_v / V) |g_i| sum_j |g_j|.
    k_sum = np.zeros(3 * n)
    stiff = stiffness * params.biphasic_factor
    for end in (0, 1):
        k_sum += np.bincount(springs[:, end], stiff, 3 * n)
    if kv > 0:
        _v, g = wedge_volumes(positions, wedges, gradient=True)
        norm = np.linalg.norm(g, axis=2)
        row = norm * (norm.sum(axis=1) * kv / volume_scale(rest_volume))[:, None]
        k_sum += np.bincount(wedges.ravel(), row.ravel(), 3 * n)
    free = ~fixed
    omega_max = np.sqrt(np.max(2.0 * k_sum[free] / masses[free]))
    dt = params.safety * 2.0 / omega_max
    m_med, k_med = float(np.median(masses[free])), float(np.median(stiffness))
    damping = params.damping_ratio * 2.0 * np.sqrt(k_med * m_med)
    damping = min(damping, 0.5 * float(masses[free].min()) / dt)  # stays stable explicitly
    return MassSpring(positions, masses, layers, fixed, springs, rest, stiffness,
                      kinds.tolist(), float(dt), float(damping), n, t, wedges, rest_volume,
                      float(kv), float(params.biphasic_strain), float(params.biphasic_factor),
                      int(opening.sum()), int(sliver.sum()), all_triangles, sliding,
                      wedge_prism)
