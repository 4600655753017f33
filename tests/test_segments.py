"""Bone segments: the bone moves and the tissue follows. Rigid invariance (analytic truth:
a rigid move of all the bone has the rigidly moved rest as its exact steady state), the
chin advanced 6 mm and the jaw opened 12 degrees on the MediaPipe face over the generic
skull, bad input."""

import numpy as np
import pytest
import tissue_cases
from conftest import core, require_data
from test_simulation import plane_nearest, slab

MM = 1e-3


def _rigid_case():
    ms = core.mass_spring.build(slab(9, bump=0.001))
    return ms, core.simulation.Simulation(ms, [], plane_nearest(-0.0005))


# -- small exact cases (hand-computed truth, tiny inputs) -------------------------------------

def _synthetic_mediapipe_face():
    """468 vertices with MediaPipe's topology (each NEIGHBOURS ring as a fan) placed by
    hand: mouth corners (61, 291) at x -+25 mm, z 0; the inner lip contours 2 mm above
    and below the slit z = 0.15 |x| from x -20 to 20 mm (their corners 78, 308 on it);
    the sulcus (18) at z -15 mm; the other vertices on a grid. Symmetric
    about x = 0, the nose's tip (4) 50 mm in front (-y)."""
    mp = core.mediapipe
    fans = [(v, a, b) for v, ring in mp.NEIGHBOURS.items()
            for a, b in zip(ring, ring[1:] + ring[:1])]
    tri = np.array(fans)
    outer = np.zeros((468, 3))
    xs, zs = np.array([-55, -40, -24, -21, -10, 0, 10, 21, 24, 40, 55]), np.arange(-45, 30, 5)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    grid = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel() + 0.5], 1) * MM  # 165 points
    named = {61: (-25, 0), 291: (25, 0), 18: (0, -15), 4: (0, 0)}
    upper, lower = np.array(mp.UPPER_LIP_INNER), np.array(mp.LOWER_LIP_INNER)
    for k, (u, lo) in enumerate(zip(upper, lower)):
        x = -20 + 4 * k
        z = 0 if k in (0, 10) else 2
        # the slit a V: z = 0.15 |x| mm (3 mm at its ends, 0 in the middle)
        named[int(u)], named[int(lo)] = (x, 0.15 * abs(x) + z), (x, 0.15 * abs(x) - z)
    rest = [v for v in range(468) if v not in named]
    # grid points first, then the rest mirrored pairs far above (forehead: z 40 mm +)
    outer[rest[:len(grid)]] = grid
    extra = rest[len(grid):]
    for k, v in enumerate(extra):
        outer[v] = ((-1) ** k * (30 + k // 2) * MM, 0.0, (40 + k // 2) * MM)
    for v, (x, z) in named.items():
        outer[v] = (x * MM, 0.0, z * MM)
    # the lips' contours not in x order front to back (the slit is read along x)
    outer[upper, 1] = outer[lower, 1] = ((np.arange(11) * 7) % 11) * 0.1 * MM
    # the tip in front, the face's mean on x = 0: forward is -y exactly
    outer[4] = (0.0, -50 * MM, 0.0)
    if len(extra) % 2:
        outer[extra[-1], 0] = 0.0
    inner = outer + np.array([0.0, 10 * MM, 0.0])
    return outer, inner, tri


def test_suggest_cuts_the_mandible_and_chin_where_the_landmarks_put_them():
    seg, mp = core.segments, core.mediapipe
    outer, inner, tri = _synthetic_mediapipe_face()
    assert mp.is_mediapipe(468, tri) and abs(outer[:, 0].mean()) < 1e-12
    # a vertex exactly at the slit's end (x = -20 mm), between the slit and the cheek's
    # margin: outside the slit's span, so not on the mandible (10 mm below the corners)
    edge = [v for v in range(468) if v not in mp.UPPER_LIP_INNER + mp.LOWER_LIP_INNER][-1]
    outer[edge] = (-20 * MM, 0.0, -5 * MM)
    edge2 = [v for v in range(468) if v not in mp.UPPER_LIP_INNER + mp.LOWER_LIP_INNER][-2]
    outer[edge2] = (20 * MM, 0.0, -5 * MM)
    mandible, chin = seg.suggest(outer, inner, tri)
    x, z = outer[:, 0] / MM, outer[:, 2] / MM
    # by hand: between the slit's ends below z = 0, outside below z = -10 mm; the upper
    # inner contour never, the lower (without its corners) always
    want = np.where((x > -20) & (x < 20), z < 0.15 * np.abs(x), z < -10)
    want[list(mp.UPPER_LIP_INNER)] = False
    want[[v for v in mp.LOWER_LIP_INNER if v not in (78, 308)]] = True
    assert not want[[edge, edge2]].any()
    assert mandible.name == "Mandible" and chin.name == "Chin"
    np.testing.assert_array_equal(mandible.vertices, np.flatnonzero(want))
    # the chin: below the sulcus (z -15 mm), within the corners' half-width (25 mm)
    np.testing.assert_array_equal(chin.vertices, np.flatnonzero((z < -15) & (np.abs(x) < 25)))
    assert 10 < len(chin.vertices) < len(mandible.vertices)
    np.testing.assert_allclose(mandible.pivot, (inner[234] + inner[454]) / 2, atol=1e-15)
    np.testing.assert_allclose(chin.pivot, inner[199], atol=0)
    # the V's bottom counts: grid points 0.5 mm up at x = +-10 mm are under the slit
    assert want[(np.abs(np.abs(x) - 10) < 1e-9) & (np.abs(z - 0.5) < 1e-9)].sum() == 2


def test_jaw_poses_move_the_mandible_their_way():
    seg, err = core.segments, core.errors.FaceTissueError
    outer, inner, _tri = _synthetic_mediapipe_face()
    np.testing.assert_allclose(seg.anterior(outer), [0.0, -1.0, 0.0], atol=1e-12)
    mandible = seg.Segment("Mandible", np.arange(10), np.array([0.01, 0.08, 0.02]))
    fwd = seg.jaw_pose("jawForward", mandible, outer, 0.5)
    np.testing.assert_allclose(fwd.rotation, np.eye(3), atol=0)
    np.testing.assert_allclose(fwd.translation, [0.0, -2.5 * MM, 0.0], atol=1e-15)
    np.testing.assert_allclose(seg.jaw_pose("jawLeft", mandible, outer).translation,
                               [5 * MM, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(seg.jaw_pose("jawRight", mandible, outer, 0.2).translation,
                               [-1 * MM, 0.0, 0.0], atol=1e-15)
    for strength in (1.0, 0.25):
        opened = seg.jaw_pose("jawOpen", mandible, outer, strength)
        assert opened.angle() == pytest.approx(np.radians(12) * strength, abs=1e-12)
        np.testing.assert_allclose(opened.apply(mandible.pivot[None])[0], mandible.pivot,
                                   atol=1e-15)  # about the condyles
        front = mandible.pivot + np.array([0.0, -0.05, 0.0])  # 5 cm in front: goes down
        moved = opened.apply(front[None])[0]
        assert moved[2] - front[2] == pytest.approx(-0.05 * np.sin(np.radians(12) * strength),
                                                    abs=1e-12)
        np.testing.assert_allclose(opened.rotation @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0],
                                   atol=1e-12)  # the axis across (x)
    # a face of any other count: toward the vertex farthest from the middle
    blob = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, -0.01, 0.05],
                     [0.0, -0.03, 0.0]])
    # the middle (2, -6, 10) mm; the farthest its 4th vertex, (-2, -4, 40) mm off it
    np.testing.assert_allclose(seg.anterior(blob), np.array([-1.0, -2.0, 0.0]) / np.sqrt(5),
                               atol=1e-12)
    with pytest.raises(err, match="no forward direction"):
        seg.anterior(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.01], [0.0, 0.0, -0.01]]))
    with pytest.raises(err, match="unknown jaw pose 'jawUp'"):
        seg.jaw_pose("jawUp", mandible, outer)
    for bad in (-0.1, 1.1):
        with pytest.raises(err, match="outside 0-1"):
            seg.jaw_pose("jawOpen", mandible, outer, bad)
    seg.jaw_pose("jawOpen", mandible, outer, 0.0)  # the ends are allowed
    seg.jaw_pose("jawOpen", mandible, outer, 1.0)


def test_small_rigid_helpers_exactly():
    from scipy.spatial.transform import Rotation

    seg = core.segments
    # an Empty's matrix, turned any way and scaled: its rotation (a determinant of 1 in
    # floating point may be a hair under 1: no mirror)
    for r in Rotation.random(20, random_state=4).as_matrix():
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = 1.5 * r, (1.0, 2.0, 3.0)
        got = seg.Rigid.from_matrix(m)
        np.testing.assert_allclose(got.rotation, r, atol=1e-12)
        np.testing.assert_array_equal(got.translation, [1.0, 2.0, 3.0])
    shift = seg.Rigid(np.eye(3), np.array([3.0, -6.0, 9.0]))
    assert shift.angle() == 0.0 and not shift.is_identity() and seg.Rigid().is_identity()
    np.testing.assert_allclose(shift.part(1 / 3).translation, [1.0, -2.0, 3.0], atol=1e-15)
    assert seg.Rigid(np.eye(3), np.full(3, 1e-12)).is_identity()
    assert not seg.Rigid(np.eye(3), np.array([0.0, 2e-12, 0.0])).is_identity()
    quarter = seg.Rigid.about([1.0, 0.0, 0.0], (0.0, 0.0, 2.0), np.pi / 2, (0.0, 0.0, 0.5))
    np.testing.assert_allclose(quarter.apply([[2.0, 0.0, 0.0]]), [[1.0, 1.0, 0.5]], atol=1e-15)
    assert quarter.angle() == pytest.approx(np.pi / 2, abs=1e-12)
    half = quarter.part(0.5)  # 45 degrees about the same axis, half the slide
    assert half.angle() == pytest.approx(np.pi / 4, abs=1e-12)
    np.testing.assert_allclose(half.apply([[1.0, 0.0, 7.0]]), [[1.0, 0.0, 7.25]], atol=1e-14)
    np.testing.assert_allclose(seg.Rigid(np.eye(3) * 0.0 + np.diag([1.0, -1.0, -1.0])).angle(),
                               np.pi, atol=1e-12)
    # between: a quarter of the way from the quarter turn to a pure shift
    a, b = quarter, shift
    q = seg.between(a, b, 0.0)
    np.testing.assert_allclose(q.rotation, a.rotation, atol=1e-12)
    np.testing.assert_allclose(q.translation, a.translation, atol=1e-12)
    q = seg.between(a, b, 1.0)
    np.testing.assert_allclose(q.translation, b.translation, atol=1e-12)
    # increments: 4 degrees or 3 mm each, at most 64
    assert seg.increments_for([seg.Rigid()]) == 1
    assert seg.increments_for([seg.Rigid.about([0, 0, 0], angle=np.radians(10))]) == 3
    assert seg.increments_for([seg.Rigid.about([0, 0, 0], angle=np.radians(8))]) == 2
    assert seg.increments_for([seg.Rigid(np.eye(3), np.array([0.0, 7e-3, 0.0])),
                               seg.Rigid(np.eye(3), np.array([0.0, 0.0, 1e-3]))]) == 3
    assert seg.increments_for([seg.Rigid(np.eye(3), np.array([1.0, 0.0, 0.0]))]) == 64


def test_labels_carry_and_flips_by_hand():
    seg = core.segments
    big = seg.Segment("Mandible", np.array([0, 1, 2, 3]), np.zeros(3))
    small = seg.Segment("Chin", np.array([2, 3]), np.zeros(3))
    for order in ([big, small], [small, big]):
        lab = seg.labels(6, order)
        k_big, k_small = order.index(big), order.index(small)
        np.testing.assert_array_equal(lab, [k_big, k_big, k_small, k_small, -1, -1])
    # carried: every layer's node of a labelled vertex (n = 2, three layers)
    pos = np.arange(18, dtype=float).reshape(6, 3)
    up = seg.Rigid(np.eye(3), np.array([0.0, 0.0, 100.0]))
    got = seg.carried(pos, 2, np.array([-1, 0]), [up])
    np.testing.assert_array_equal(got[[1, 3, 5], 2] - pos[[1, 3, 5], 2], 100.0)
    np.testing.assert_array_equal(got[[0, 2, 4]], pos[[0, 2, 4]])
    # flips: a triangle turned over; one turned 180 degrees by its own bone is no flip;
    # one turned exactly 90 degrees is; a degenerate one never
    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]])
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    real_flipped = seg.flipped_triangles

    def flipped(r, now, *args):  # the same, away from the origin (a corner is no normal)
        return real_flipped(r + [0.5, 0.3, 0.2], now + [0.5, 0.3, 0.2], *args)
    over = rest.copy()
    over[2, 1] = -1.0
    np.testing.assert_array_equal(flipped(rest, over, tri), [True, False])
    np.testing.assert_array_equal(flipped(rest, rest, tri), [False, False])
    side = rest.copy()
    side[2] = (0.0, 0.0, 1.0)  # normal now -y: 90 degrees from +z
    assert flipped(rest, side, tri)[0]
    side[2] = (0.0, 0.01, 1.0)  # just under 90: no flip
    assert not flipped(rest, side, tri)[0]
    turn = seg.Rigid.about([0, 0, 0], (1.0, 0.0, 0.0), np.pi)
    turned = turn.apply(rest)
    lab = np.array([0, 0, 0, -1, -1, -1])
    assert flipped(rest, turned, tri)[0]
    assert not flipped(rest, turned, tri, lab, [turn]).any()
    # the majority: two of three corners on the turned bone decide
    for lab in ([0, 0, -1, -1, -1, -1], [0, -1, 0, -1, -1, -1], [-1, 0, 0, -1, -1, -1]):
        assert not flipped(rest, turned, tri, np.array(lab), [turn])[0], lab
    assert flipped(rest, turned, tri, np.array([0, -1, -1, 0, 0, 0]), [turn])[0]


def test_bone_force_and_torn_guards_by_hand():
    seg = core.segments
    ms, sim = _rigid_case()
    k = float(np.median(ms.stiffness))
    assert seg.bone_force(sim, []) == 0.0
    assert seg.bone_force(sim, [seg.Rigid()]) == 0.0
    lift = seg.Rigid(np.eye(3), np.array([0.0, 3 * MM, 4 * MM]))
    assert seg.bone_force(sim, [seg.Rigid(), lift]) == pytest.approx(k * 5 * MM, rel=1e-12)
    # a turn: the bone node farthest from the axis moves most (the slab's corner)
    turn = seg.Rigid.about([0.0, 0.0, 0.0], (0.0, 0.0, 1.0), np.pi / 3)
    corner = np.abs(ms.positions[2 * ms.n:, :2]).max(axis=0)
    assert seg.bone_force(sim, [turn]) == pytest.approx(k * np.hypot(*corner), rel=1e-12)
    # two segments split at x = 0: the bone triangles across the cut are torn, so the
    # guards on them (the bone-to-fascia wedge and the whole prism) are off above them
    n = ms.n
    x = ms.positions[:n, 0]
    lab = (x > 1e-9).astype(int)
    left = (x < -1e-9)
    seg.pose(sim, lab, [seg.Rigid(), seg.Rigid()])
    across = np.flatnonzero((x[ms.triangles] > 1e-9).any(axis=1)
                            & (x[ms.triangles] < 1e-9).any(axis=1))
    rows = sim.unguarded.any(axis=1)
    lower = np.sort(sim.guard[rows, :3] - 2 * n, axis=1)
    assert len(across) == 2 * 8 and rows.sum() == 2 * len(across)
    assert set(map(tuple, lower)) == set(map(tuple, np.sort(ms.triangles[across], axis=1)))
    assert not sim.unguarded[:, :3].any() and sim.unguarded[rows, 3:].all()
    assert left.any()
    seg.pose(sim, np.zeros(n, int), [seg.Rigid()])  # all on one piece: none torn
    assert not sim.unguarded.any()
    seg.reset(sim)
    assert not sim.unguarded.any() and np.array_equal(sim.anchor, sim.x0)


class _Recorder:
    """A stepper that records each step (its activations, the bone's pose, the state it
    began from) and converges only in steps of ``converges_at`` of a frame or shorter."""

    def __init__(self, h, log, sim, converges_at):
        self.h, self.log, self.sim, self.converges_at = h, log, sim, converges_at
        self.state = ("start", h)

    def step(self, activations, carry=None):
        from types import SimpleNamespace

        began = self.state
        self.log.append((self.h, float(activations[0]), began, float(self.sim.anchor[0, 0])))
        self.state = ("after", self.h, float(activations[0]))
        return SimpleNamespace(converged=self.h <= self.converges_at + 1e-12)


def test_a_substep_that_does_not_converge_is_taken_again_in_halves():
    seg = core.segments
    ms, sim = _rigid_case()
    lab = np.zeros(ms.n, int)
    b0 = [seg.Rigid()]
    b1 = [seg.Rigid(np.eye(3), np.array([0.4, 0.0, 0.0]))]
    a0, a1 = np.array([0.0]), np.array([1.0])
    x0 = float(sim.x0[0, 0])
    for converges_at, want in ((1.0, [1.0]), (0.5, [1.0, 0.5, 1.0]),
                               (0.25, [1.0, 0.5, 0.25, 0.5, 1.0, 0.75, 1.0]),
                               (0.0, [1.0, 0.5, 0.25, 0.5, 1.0, 0.75, 1.0])):
        log = []
        top = _Recorder(1.0, log, sim, converges_at)
        halves = [_Recorder(0.5, log, sim, converges_at), _Recorder(0.25, log, sim,
                                                                   converges_at)]
        solve, taken = seg._substep(sim, top, halves, lab, a0, a1, b0, b1, 0.0, 1.0)
        # each step's activation is its end's fraction, the bone posed there
        assert [a for _h, a, _b, _x in log] == want, converges_at
        np.testing.assert_allclose([x - x0 for *_r, x in log], np.array(want) * 0.4,
                                   atol=1e-12)
        assert taken == {1.0: 1, 0.5: 2, 0.25: 4, 0.0: 4}[converges_at]
        assert solve.converged == (converges_at > 0)
        if converges_at < 1.0:
            # the halves begin where the failed step began, the frame goes on from the last
            assert log[1][2] == ("start", 1.0) and top.state == halves[0].state
            assert top.state[2] == 1.0
    seg.reset(sim)


def test_a_bakes_refinement_steppers_halve_the_step(monkeypatch):
    seg, simulation = core.segments, core.simulation
    made = []

    class Recording(simulation.Stepper):
        def __init__(self, sim, h, *args, **kwargs):
            made.append(self)
            super().__init__(sim, h, *args, **kwargs)

    monkeypatch.setattr(simulation, "Stepper", Recording)
    ms, sim = _rigid_case()
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    lift = seg.Rigid(np.eye(3), np.array([0.0, 0.0, 1 * MM]))
    frames = list(seg.animate(sim, None, [everything], lambda f: [lift], [1], fps=10,
                              substeps=2))
    assert len(frames) == 1 and frames[0].solve.converged
    np.testing.assert_allclose([s.h for s in made], [1 / 20, 1 / 40, 1 / 80], rtol=1e-12)
    k = float(np.median(ms.stiffness))
    assert all(s.force_scale == pytest.approx(k * 1 * MM, rel=1e-9) for s in made)
    np.testing.assert_allclose(frames[0].skin, lift.apply(ms.positions[:ms.n]), atol=1e-4 * MM)
    with pytest.raises(core.errors.FaceTissueError, match="positive frame rate"):
        list(seg.animate(sim, None, [everything], lambda f: [lift], [1], fps=0))
    with pytest.raises(core.errors.FaceTissueError, match="at least one substep"):
        list(seg.animate(sim, None, [everything], lambda f: [lift], [1], substeps=0))
    assert list(seg.animate(sim, None, [everything], lambda f: [lift], [])) == []


def _folding(monkeypatch, sim, folds):
    """The first ``folds`` increments' starts fold a prism (as a bone's move too fast for
    the tissue does): no start, and the tissue where it is folds too."""
    seg = core.segments
    real_start, real_energy = seg._start, sim.energy
    state = {"calls": 0, "fold": False, "at": []}

    def start(sim_, x, rigid, a, lu, labels):
        state["calls"] += 1
        state["fold"] = state["calls"] <= folds
        state["at"].append(float(sim_.anchor[2 * sim_.n, 2] - sim_.x0[2 * sim_.n, 2]))
        return None if state["fold"] else real_start(sim_, x, rigid, a, lu, labels)

    def energy(x, a, *args, **kwargs):
        if state["fold"] and not args and not kwargs:
            state["fold"] = False
            return np.inf
        return real_energy(x, a, *args, **kwargs)

    monkeypatch.setattr(seg, "_start", start)
    monkeypatch.setattr(sim, "energy", energy)
    return state


def test_a_folding_increment_is_halved_then_lengthened_again(monkeypatch):
    seg = core.segments
    ms, sim = _rigid_case()
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    lift = seg.Rigid(np.eye(3), np.array([0.0, 0.0, 1 * MM]))
    state = _folding(monkeypatch, sim, folds=2)
    p = seg.predict(sim, [everything], [lift], increments=4)
    # a quarter folds, an eighth folds, a sixteenth goes; then an eighth, then quarters
    np.testing.assert_allclose(np.array(state["at"]) / MM,
                               [0.25, 0.125, 0.0625, 0.1875, 0.4375, 0.6875, 0.9375, 1.0],
                               atol=1e-12)
    assert p.increments == 6 and p.converged
    np.testing.assert_allclose(p.skin, lift.apply(ms.positions[:ms.n]), atol=1e-4 * MM)


def test_a_move_that_folds_even_in_the_smallest_increments_is_refused(monkeypatch):
    seg = core.segments
    ms, sim = _rigid_case()
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    lift = seg.Rigid(np.eye(3), np.array([0.0, 0.0, 1 * MM]))
    state = _folding(monkeypatch, sim, folds=10 ** 6)
    # halved from the whole move down to 1 / (4 x 64) of it, and no further
    with pytest.raises(core.errors.FaceTissueError, match=r"folds a prism at 0\.4% of the way"):
        seg.predict(sim, [everything], [lift], increments=1)
    assert len(state["at"]) == 9
    assert np.array_equal(sim.anchor, sim.x0)  # the model back at rest


def test_a_bakes_substeps_split_each_frame(monkeypatch):
    """Each frame in ``substeps`` equal steps, each taken again in halves when it does
    not converge: the activations at each step's end, the frames' progress."""
    from types import SimpleNamespace

    from test_simulation import a_muscle

    seg, simulation = core.segments, core.simulation
    log = []

    class Stepper:  # converges only in half steps
        def __init__(self, sim, h):
            self.h, self.state = h, None

        def step(self, activations, carry=None):
            log.append((self.h, float(activations[0])))
            return SimpleNamespace(converged=self.h < 1 / 20 - 1e-12, skin=np.zeros((1, 3)))

    monkeypatch.setattr(simulation, "Stepper", Stepper)
    ms = core.mass_spring.build(slab(5))
    sim = core.simulation.Simulation(ms, [a_muscle(ms)], plane_nearest(-0.0005))
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    frames = list(seg.animate(sim, lambda f: {"test": f / 4}, [everything],
                              lambda f: [seg.Rigid()], [0, 4], fps=10, substeps=2))
    assert [f.fraction for f in frames] == [0.5, 1.0]
    assert [f.message for f in frames] == ["frame 0 (1 of 2)", "frame 4 (2 of 2)"]
    assert all(f.solve.converged and f.solve.substeps == 4 for f in frames)
    # the second frame: 0 to 1 in two substeps, each failing at its whole length
    np.testing.assert_allclose(log[6:], [(1 / 20, 0.5), (1 / 40, 0.25), (1 / 40, 0.5),
                                         (1 / 20, 1.0), (1 / 40, 0.75), (1 / 40, 1.0)])


def _centre_patch_lifted(ms):
    """The slab's middle 3 x 3 vertices as a segment, and a 2 mm lift of it."""
    seg = core.segments
    n = int(np.sqrt(ms.n))
    ij = np.arange(ms.n)
    centre = (np.abs(ij // n - n // 2) <= 1) & (np.abs(ij % n - n // 2) <= 1)
    return (seg.Segment("patch", np.flatnonzero(centre), np.zeros(3)),
            seg.Rigid(np.eye(3), np.array([0.0, 0.0, 2 * MM])))


def test_the_reported_points_by_hand(monkeypatch):
    """On MediaPipe's face the prediction reports points: the skin's move, the bone's
    under it and their ratio (None where the bone stays). Here on the slab, its points
    named as if it were one."""
    seg = core.segments
    ms, sim = _rigid_case()
    patch, lift = _centre_patch_lifted(ms)
    mid, edge = ms.n // 2, 0
    monkeypatch.setattr(seg, "REPORT_POINTS", {"middle": mid, "corner": edge})
    monkeypatch.setattr(seg.mediapipe, "is_mediapipe", lambda count, triangles: True)
    p = seg.predict(sim, [patch], [lift], increments=1)
    skin = np.linalg.norm(p.skin - ms.positions[:ms.n], axis=1)
    d, b, ratio = p.report["middle"]
    assert d == pytest.approx(skin[mid], abs=1e-15) and b == pytest.approx(2 * MM, abs=1e-15)
    assert ratio == pytest.approx(skin[mid] / (2 * MM), rel=1e-12) and 0.5 < ratio < 1
    d, b, ratio = p.report["corner"]
    assert b == 0.0 and ratio is None and d == pytest.approx(skin[edge], abs=1e-15)


def test_rigid_motion_is_exactly_invariant():
    seg = core.segments
    ms, sim = _rigid_case()
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    move = seg.Rigid.about([0.01, 0.0, -0.02], (0.3, 1.0, 0.2), np.radians(10),
                           (5 * MM, -2 * MM, 1 * MM))
    # the energy and its gradient vanish at the rigidly moved rest: nonlinear springs,
    # volumes and guard, the skull carried with the bone (linearised springs would not)
    seg.pose(sim, np.zeros(ms.n, int), [move])
    moved = move.apply(ms.positions)
    e, g, _c = sim.energy(moved, np.zeros(0), gradient=True)
    assert abs(e) < 1e-15 and np.abs(g).max() < 1e-9
    # turned 135 degrees: the skin's guard measures each skin triangle's turn from its
    # rest normal turned with its bone, so it is 1 and costs nothing
    far = seg.Rigid.about([0.01, 0.0, -0.02], (0.3, 1.0, 0.2), np.radians(135))
    seg.pose(sim, np.zeros(ms.n, int), [far])
    np.testing.assert_allclose(sim._skin_turns(far.apply(ms.positions)), 1.0, rtol=1e-12)
    assert abs(sim.energy(far.apply(ms.positions), np.zeros(0))) < 1e-15
    seg.reset(sim)
    np.testing.assert_array_equal(sim.skin_normal, sim.skin_rest_normal)
    p = seg.predict(sim, [everything], [move])
    err = np.linalg.norm(p.skin - move.apply(ms.positions[:ms.n]), axis=1).max()
    print(f"rigid 10 deg, 5 mm: the face off rigid by {err / MM:.2g} mm in {p.increments} "
          f"increments, residual {p.residual:.2g} N")
    assert p.converged and err < 0.05 * MM and p.flips == 0 and p.inverted == 0
    # home again: the rest, exactly
    back = seg.predict(sim, [everything], [seg.Rigid()])
    assert np.abs(back.skin - ms.positions[:ms.n]).max() < 1e-6 * MM * 1e3  # 1 um


def test_a_moved_patch_pulls_its_neighbours_and_increments_agree():
    seg = core.segments
    ms, sim = _rigid_case()
    patch, lift = _centre_patch_lifted(ms)
    one = seg.predict(sim, [patch], [lift], increments=1)
    four = seg.predict(sim, [patch], [lift], increments=4)
    assert one.converged and four.converged
    mid = ms.n // 2
    # the patch's own skin rides up with its bone (held back by the tissue around: it is
    # 3 x 3 pillars of 4 mm, 10 mm deep), its neighbours less, the edge least
    top = one.skin[mid, 2] - ms.positions[mid, 2]
    neighbour = mid + 2 * int(np.sqrt(ms.n))  # two rows over
    rise = one.skin[neighbour, 2] - ms.positions[neighbour, 2]
    print(f"patch lifted 2 mm: its skin {top / MM:.2f} mm, two pillars off {rise / MM:.2f} mm")
    assert 0.05 * MM < rise < top < 2 * MM
    np.testing.assert_allclose(top, 1.25 * MM, atol=0.05 * MM)  # measured 1.25 mm
    assert abs(one.skin[0, 2] - ms.positions[0, 2]) < abs(rise)
    # a steady state does not depend on the path to it (no history in the model)
    assert np.abs(one.skin - four.skin).max() < 1e-3 * MM


def test_rigid_part_and_matrix():
    seg = core.segments
    move = seg.Rigid.about([0.01, 0.02, 0.0], (0.0, 0.0, 1.0), np.radians(30), (0.0, 0.0, 0.01))
    half = move.part(0.5)
    twice = seg.Rigid(half.rotation @ half.rotation,
                      half.rotation @ half.translation + half.translation)
    np.testing.assert_allclose(twice.rotation, move.rotation, atol=1e-12)
    np.testing.assert_allclose(twice.translation, move.translation, atol=1e-12)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = move.rotation * 2.0, move.translation  # a scaled Empty
    got = seg.Rigid.from_matrix(m)
    np.testing.assert_allclose(got.rotation, move.rotation, atol=1e-12)
    both = seg.compose(move, seg.inverse(move))
    np.testing.assert_allclose(both.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(both.translation, 0.0, atol=1e-12)
    np.testing.assert_allclose(seg.relative(half, move).apply([[1.0, 2.0, 3.0]]),
                               half.apply([[1.0, 2.0, 3.0]]), atol=1e-12)
    with pytest.raises(core.errors.FaceTissueError, match="mirrors"):
        seg.Rigid.from_matrix(np.diag([-1.0, 1.0, 1.0, 1.0]))


def test_bad_segments_are_refused_clearly():
    seg, err = core.segments, core.errors.FaceTissueError
    ms, _sim = _rigid_case()
    with pytest.raises(err, match="'Chin'.*empty"):
        seg.check_segment(ms, "Chin", [])
    with pytest.raises(err, match="not all on the face"):
        seg.check_segment(ms, "Chin", [ms.n + 3])
    # a vertex of no prism (an opening's) has no tied bone
    model = slab(5)
    model.openings = np.zeros(len(model.triangles), bool)
    corner = np.flatnonzero((model.triangles == 0).any(axis=1))
    model.openings[corner] = True
    loose = core.mass_spring.build(model)
    with pytest.raises(err, match="no.*prism tied to the bone"):
        seg.check_segment(loose, "Chin", [0])
    with pytest.raises(err, match="MediaPipe"):
        seg.suggest(ms.positions[:ms.n], ms.positions[2 * ms.n:], ms.triangles)


# -- the MediaPipe face on the generic skull ---------------------------------------------------

@pytest.fixture(scope="module")
def mediapipe():
    require_data(tissue_cases.SKULL_OBJ, tissue_cases.MEDIAPIPE_OBJ)
    case = tissue_cases.build(core, "LOCAL", resolution=256)
    mus = core.muscles
    model = core.export.TissueModel(case.outer, case.inner, case.triangles,
                                    openings=core.mediapipe.mouth_slit(case.triangles),
                                    sliding=mus.sliding_vertices(case.outer, case.triangles))
    ms = core.mass_spring.build(model)
    nearest = core.registration.bvh_nearest(case.exo_vertices, case.exo_triangles)
    sim = core.simulation.Simulation(ms, [], nearest)
    return case, ms, sim, core.segments.suggest(case.outer, case.inner, case.triangles)


@pytest.mark.slow
def test_mediapipe_rigid_and_chin(mediapipe):
    case, ms, sim, (mandible, chin) = mediapipe
    seg, mp = core.segments, core.mediapipe
    o = case.outer
    everything = seg.Segment("all", np.arange(ms.n), o.mean(axis=0))
    move = seg.Rigid.about(o.mean(axis=0), (0.3, 1.0, 0.2), np.radians(10), (5 * MM, 0, 0))
    p = seg.predict(sim, [everything], [move])
    assert p.converged and np.linalg.norm(p.skin - move.apply(o), axis=1).max() < 0.05 * MM
    assert np.abs(seg.predict(sim, [everything], [seg.Rigid()]).skin - o).max() < 1e-6
    # the chin advanced 6 mm (anterior is -y: the nose's tip is in front of the face)
    assert o[mp.PRONASALE, 1] < o[:, 1].mean()
    p = seg.predict(sim, [chin], [seg.Rigid(np.eye(3), np.array([0.0, -6 * MM, 0.0]))])
    r = {k: v[0] / MM for k, v in p.report.items()}
    print(f"chin +6 mm: {p.increments} increments, residual {p.residual:.2g} N; "
          + ", ".join(f"{k} {v:.2f} mm" for k, v in r.items())
          + f"; forehead {p.displacement[[10, 151, 9]].max() / MM:.3f} mm")
    ratio = p.report["soft pogonion"][2]
    assert p.converged and p.flips == 0 and p.inverted == 0
    assert 0.6 <= ratio <= 1.05 and r["labrale superius"] < 1.0
    assert p.displacement[[10, 151, 9]].max() < 0.1 * MM
    # measured: pogonion 5.86 mm (0.98), labrale superius 0.06, inferius 3.15, menton 7.07
    # (5.94, 0.04, 3.30, 7.18 before the upper lip's fascia was tied under a moved bone)
    np.testing.assert_allclose([r["soft pogonion"], r["labrale inferius"], r["menton"]],
                               [5.86, 3.15, 7.07], atol=0.1)


@pytest.mark.slow
def test_mediapipe_jaw_opens_about_the_condyles(mediapipe):
    case, ms, sim, (mandible, chin) = mediapipe
    seg, mp = core.segments, core.mediapipe
    o = case.outer
    assert len(mandible.vertices) > len(chin.vertices) and np.isin(chin.vertices,
                                                                   mandible.vertices).all()
    # the chin goes down: +x across (patient's left), so a positive turn about x
    opened = seg.Rigid.about(mandible.pivot, (1.0, 0.0, 0.0), np.radians(12))
    assert opened.apply(case.inner[mp.SOFT_POGONION])[2] < case.inner[mp.SOFT_POGONION, 2]
    p = seg.predict(sim, [mandible], [opened])
    d = (p.skin - o) / MM
    gap = np.linalg.norm(p.skin[13] - p.skin[14]) - np.linalg.norm(o[13] - o[14])
    upper = np.linalg.norm(d[mp.LABRALE_SUPERIUS])
    print(f"jaw 12 deg: {p.increments} increments, residual {p.residual:.2g} N; lower lip "
          f"down {-d[mp.LABRALE_INFERIUS, 2]:.1f} mm, lips part {gap / MM:.1f} mm, upper lip "
          f"{upper:.1f} mm, flips {p.flips}")
    assert p.converged and p.flips == 0 and p.inverted == 0
    assert -d[mp.LABRALE_INFERIUS, 2] >= 5.0 and gap >= 5 * MM
    # measured: lower lip down 13.0 mm, the lips part 12.6 mm; the upper lip goes 1.6 mm
    # (the issue asks for 2 at most): its sliding fascia keeps off the upper teeth and is
    # held where the maxilla carries it (the vestibule's fold), the cheeks ride on the
    # mandible from 10 mm below the corners. Untied it went 2.4 mm, down 2.2
    np.testing.assert_allclose([-d[mp.LABRALE_INFERIUS, 2], gap / MM, upper],
                               [13.03, 12.61, 1.55], atol=0.1)
    assert upper < 2.0


def test_a_bake_follows_keyframed_segments_and_settles():
    seg = core.segments
    ms, sim = _rigid_case()
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    turned = seg.Rigid.about([0.0, 0.0, -0.02], (0.0, 1.0, 0.0), np.radians(10), (0, 0, 2 * MM))

    def bone(frame):  # keyed: rest at frame 1, turned from frame 5 on
        return [seg.between(seg.Rigid(), turned, min(max((frame - 1) / 4, 0.0), 1.0))]

    frames = list(seg.animate(sim, None, [everything], bone, range(1, 41), fps=24,
                              substeps=2))
    assert all(f.solve.converged for f in frames)
    # a rigid move of all the bone: every frame the face's rigid image (no strain), so the
    # last frame is the turned rest
    err = np.abs(frames[-1].skin - turned.apply(ms.positions[:ms.n])).max()
    print(f"bake: the last frame off the turned rest by {err / MM:.2g} mm")
    assert err < 0.05 * MM
    assert np.array_equal(sim.anchor, sim.x0)  # back at rest after the bake


@pytest.mark.slow
def test_mediapipe_chin_does_not_depend_on_the_resolution(mediapipe):
    coarse, _ms, _sim, (_mandible, chin) = mediapipe
    seg, mp, mus = core.segments, core.mediapipe, core.muscles
    fine = tissue_cases.build(core, "LOCAL", resolution=256, subdivided=True)
    n0 = len(coarse.outer)
    assert np.array_equal(fine.outer[:n0], coarse.outer)
    model = core.export.TissueModel(
        fine.outer, fine.inner, fine.triangles,
        openings=mp.mouth_slit(coarse.triangles)[fine.parent],
        sliding=mus.sliding_vertices(fine.outer, fine.triangles, mp.muscle_landmarks()))
    ms = core.mass_spring.build(model)
    sim = core.simulation.Simulation(
        ms, [], core.registration.bvh_nearest(fine.exo_vertices, fine.exo_triangles))
    inside = np.zeros(len(fine.outer), bool)
    inside[chin.vertices] = True
    inside[n0:] = inside[fine.edges].all(axis=1)
    fine_chin = seg.Segment("Chin", np.flatnonzero(inside), chin.pivot)
    advance = seg.Rigid(np.eye(3), np.array([0.0, -6 * MM, 0.0]))
    p = seg.predict(sim, [fine_chin], [advance])
    got = p.displacement[mp.SOFT_POGONION] / MM
    print(f"chin +6 mm on the face subdivided once ({ms.n} vertices): pogonion {got:.2f} mm "
          f"(coarse 5.94), {p.increments} increments, flips {p.flips}")
    assert p.converged and p.flips == 0 and abs(got - 5.94) <= 0.5
    np.testing.assert_allclose(got, 6.29, atol=0.1)  # measured 6.29 mm (1.05 x)


@pytest.mark.slow
def test_mediapipe_lip_does_not_pass_through_lip(mediapipe):
    """The jaw closed 4 degrees past rest pushes the lower lip up into the upper: the lip
    contact holds it (without it, the lower lip's inner edge rises past the upper's)."""
    case, ms, sim, (mandible, _chin) = mediapipe
    seg, mp = core.segments, core.mediapipe
    upper, lower = np.array(mp.UPPER_LIP_INNER[1:-1]), np.array(mp.LOWER_LIP_INNER[1:-1])
    closed = seg.Rigid.about(mandible.pivot, (1.0, 0.0, 0.0), np.radians(-4))

    def lowest_gap():
        p = seg.predict(sim, [mandible], [closed])
        assert p.converged and p.flips == 0 and p.inverted == 0
        return float(((p.skin[upper] - p.skin[lower]) @ np.array([0.0, 0.0, 1.0])).min()) / MM

    assert len(sim.lip_pairs) == 9 + 10  # lips, then lids
    held = lowest_gap()
    pairs = sim.lip_pairs
    sim.lip_pairs = pairs[:0]
    try:
        free = lowest_gap()
    finally:
        sim.lip_pairs = pairs
    print(f"jaw closed 4 deg: the lips' smallest gap {held:.2f} mm with contact, {free:.2f} "
          "without")
    assert held > 0.3 and free < 0.0  # measured 0.53 and -0.19 mm (0.54, -0.09 before)


def test_lip_contact_force_and_stiffness_are_its_energys_derivatives():
    ms, sim = _rigid_case()
    n = int(np.sqrt(ms.n))
    # two rows of skin nodes facing each other, pressed past their allowed gap
    up, low = np.arange(n + 1, 2 * n - 1), np.arange(2 * n + 1, 3 * n - 1)
    sim.lip_pairs = np.stack([up, low], 1)
    sim.lip_rest_normal = sim.lip_normal = np.tile([0.0, -1.0, 0.0], (len(up), 1))
    sim.lip_gap = np.full(len(up), 5 * MM)  # the rows are 4 mm apart: pressed 1 mm
    sim.lip_k = np.full(len(up), 5000.0)  # N/m, stiff enough to show beside the springs
    rng = np.random.default_rng(3)
    x = ms.positions + rng.normal(size=ms.positions.shape) * 1e-4 * ~ms.fixed[:, None]
    a = np.zeros(0)
    e, g, contact = sim.energy(x, a, gradient=True)
    assert sim._lips(x) is not None
    dx = rng.normal(size=x.shape) * 1e-7 * ~ms.fixed[:, None]
    numeric = (sim.energy(x + dx, a) - sim.energy(x - dx, a)) / 2
    np.testing.assert_allclose(numeric, np.sum(g * dx), rtol=1e-5)
    _e, g2, _c = sim.energy(x + dx, a, gradient=True)
    hv = sim._operator(x, a, contact, None)(dx[sim.free].ravel())
    np.testing.assert_allclose(hv, (g2 - g)[sim.free].ravel(), rtol=1e-3,
                               atol=1e-3 * np.abs(hv).max())
    # the assembled Hessian (the preconditioner's) has the contact's part exactly
    v = dx[sim.free].ravel()
    with_lips = sim.hessian(x, a, contact) @ v, sim._operator(x, a, contact, None)(v)
    pairs, sim.lip_pairs = sim.lip_pairs, sim.lip_pairs[:0]
    without = sim.hessian(x, a, contact) @ v, sim._operator(x, a, contact, None)(v)
    sim.lip_pairs = pairs
    part = with_lips[1] - without[1]
    assert np.abs(part).max() > 0.1 * np.abs(hv).max()
    np.testing.assert_allclose(with_lips[0] - without[0], part, atol=1e-9 * np.abs(part).max())


def test_the_lip_tie_force_and_stiffness_are_its_energys_derivatives():
    """The upper lip's fascia tied where its bone carries it (under a posed bone): its
    energy k_c |x - anchor|^2 / 2 exactly, its force and stiffness that energy's
    derivatives, nothing while untied, and a rigid move of all the bone leaves it at 0."""
    ms, sim = _rigid_case()
    n = int(np.sqrt(ms.n))
    sim.tie_nodes = sim.free[(sim.free >= ms.n) & (sim.free < 2 * ms.n)][: n]
    assert len(sim.tie_nodes) > 3
    rng = np.random.default_rng(5)
    x = ms.positions + rng.normal(size=ms.positions.shape) * 1e-4 * ~ms.fixed[:, None]
    a = np.zeros(0)
    untied = sim.energy(x, a)
    sim.tied = True
    offset = x[sim.tie_nodes] - sim.anchor[sim.tie_nodes]
    by_hand = 0.5 * float(np.sum(sim.kc[sim.tie_nodes] * np.sum(offset ** 2, axis=1)))
    assert by_hand > 0
    np.testing.assert_allclose(sim.energy(x, a) - untied, by_hand, rtol=1e-9)
    e, g, contact = sim.energy(x, a, gradient=True)
    dx = rng.normal(size=x.shape) * 1e-7 * ~ms.fixed[:, None]
    numeric = (sim.energy(x + dx, a) - sim.energy(x - dx, a)) / 2
    np.testing.assert_allclose(numeric, np.sum(g * dx), rtol=1e-5)
    _e, g2, _c = sim.energy(x + dx, a, gradient=True)
    v = dx[sim.free].ravel()
    hv = sim._operator(x, a, contact, None)(v)
    np.testing.assert_allclose(hv, (g2 - g)[sim.free].ravel(), rtol=1e-3,
                               atol=1e-3 * np.abs(hv).max())
    tied = sim.hessian(x, a, contact) @ v, hv
    sim.tied = False
    part = tied[1] - sim._operator(x, a, contact, None)(v)
    np.testing.assert_allclose(tied[0] - sim.hessian(x, a, contact) @ v, part,
                               atol=1e-9 * np.abs(part).max())
    at = np.searchsorted(sim.free, sim.tie_nodes)  # the tied nodes' rows: k_c times the move
    np.testing.assert_allclose(part.reshape(-1, 3)[at],
                               sim.kc[sim.tie_nodes, None] * v.reshape(-1, 3)[at], rtol=1e-9)
    # posed: tied by segments.pose; a rigid move of every vertex carries the anchors along
    seg = core.segments
    turned = seg.Rigid.about([0.0, 0.0, -0.02], (0.0, 1.0, 0.0), np.radians(10), (0, 0, 2 * MM))
    seg.pose(sim, np.zeros(ms.n, np.int64), [turned])
    assert sim.tied
    moved = turned.apply(ms.positions)
    np.testing.assert_allclose(sim._tie(moved)[1], 0.0, atol=1e-15)
    seg.pose(sim, np.full(ms.n, -1), [])
    assert not sim.tied and sim._tie(x) is None


def test_muscles_ride_on_the_bone():
    """With a muscle pulling, a rigid move of all the bone moves the steady state
    rigidly: the muscle's head and its plane of pull go with the bone."""
    from test_simulation import a_muscle

    seg = core.segments
    ms = core.mass_spring.build(slab(9, bump=0.001))
    sim = core.simulation.Simulation(ms, [a_muscle(ms, force=3.0)], plane_nearest(-0.0005))
    still = core.simulation.steady_state(sim, {"test": 1.0})
    move = seg.Rigid.about([0.0, 0.01, -0.02], (1.0, 0.2, 0.0), np.radians(20), (0, 3 * MM, 0))
    everything = seg.Segment("all", np.arange(ms.n), np.zeros(3))
    p = seg.predict(sim, [everything], [move], {"test": 1.0})
    err = np.abs(p.skin - move.apply(still.skin)).max()
    pulled = np.abs(still.skin - ms.positions[:ms.n]).max()
    print(f"muscle pulling {pulled / MM:.2f} mm; the bone turned 20 deg: off rigid "
          f"{err / MM:.2g} mm")
    assert pulled > 0.3 * MM and p.converged and err < 1e-3 * MM
    # and the muscle's head is home after the prediction
    again = core.simulation.steady_state(sim, {"test": 1.0})
    assert np.abs(again.skin - still.skin).max() < 1e-6 * MM


@pytest.mark.slow
def test_mediapipe_jaw_presets_alone_and_with_muscles(mediapipe):
    case, ms, _sim, (mandible, _chin) = mediapipe
    seg, mp, mus = core.segments, core.mediapipe, core.muscles
    nearest = core.registration.bvh_nearest(case.exo_vertices, case.exo_triangles)
    sim = core.simulation.Simulation(ms, mus.template(ms, case.triangles, nearest=nearest),
                                     nearest)
    o = case.outer
    upper, lower = np.array(mp.UPPER_LIP_INNER[1:-1]), np.array(mp.LOWER_LIP_INNER[1:-1])
    found = {}
    for jaw, expression in (("jawOpen", "mouthShrugLower"), ("jawForward", None),
                            ("jawForward", "mouthShrugLower"), ("jawLeft", None),
                            ("jawRight", None)):
        move = seg.jaw_pose(jaw, mandible, o)
        p = seg.predict(sim, [mandible], [move], mus.preset(expression) if expression else None)
        gap = float(((p.skin[upper] - p.skin[lower]) @ np.array([0.0, 0.0, 1.0])).min()) / MM
        d = (p.skin[mp.LABRALE_INFERIUS] - o[mp.LABRALE_INFERIUS]) / MM
        print(f"{jaw} + {expression}: lower lip {np.round(d, 1)} mm, smallest lip gap "
              f"{gap:.2f} mm, {p.flips} flips, {p.inverted} inverted")
        assert p.converged and p.inverted == 0 and gap > 0.3, (jaw, expression)
        found[jaw, expression] = (d, p.flips)
    # the jaw's poses move the lower lip their way: down, forward (-y), to the left (+x)
    assert found["jawOpen", "mouthShrugLower"][0][2] < -5.0
    assert found["jawForward", None][0][1] < -1.0
    assert found["jawLeft", None][0][0] > 2.0 and found["jawRight", None][0][0] < -2.0
    # no skin triangle flips (the whole lower lip on the mandible: with its corner's
    # triangles across the cut, jawForward with mentalis flipped 2)
    assert [f for _d, f in found.values()] == [0, 0, 0, 0, 0]
