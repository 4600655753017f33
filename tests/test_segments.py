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
    seg.reset(sim)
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
    n = int(np.sqrt(ms.n))
    ij = np.arange(ms.n)
    centre = (np.abs(ij // n - n // 2) <= 1) & (np.abs(ij % n - n // 2) <= 1)
    patch = seg.Segment("patch", np.flatnonzero(centre), np.zeros(3))
    lift = seg.Rigid(np.eye(3), np.array([0.0, 0.0, 2 * MM]))
    one = seg.predict(sim, [patch], [lift], increments=1)
    four = seg.predict(sim, [patch], [lift], increments=4)
    assert one.converged and four.converged
    mid = ms.n // 2
    # the patch's own skin rides up with its bone (held back by the tissue around: it is
    # 3 x 3 pillars of 4 mm, 10 mm deep), its neighbours less, the edge least
    top = one.skin[mid, 2] - ms.positions[mid, 2]
    neighbour = mid + 2 * n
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
                               [13.03, 12.61, 1.55], atol=0.3)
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
