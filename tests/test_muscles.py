"""Muscles (Waters 1987 zones, Lee et al. 1995 forces on the fascia), the standard set on
MediaPipe's topology or on landmark groups, and the expression presets."""

import numpy as np
import pytest
import tissue_cases
from conftest import core, read_mesh, require_data
from shapes import grid

MM = 1e-3


def slab_ms(n=15, spacing=0.004, thickness=0.01):
    half = spacing * (n - 1) / 2
    x, y, t = grid(n, n, -half, half, -half, half)
    outer = np.stack([x, y, np.full_like(x, thickness)], 1)
    inner = np.stack([x, y, np.zeros_like(x)], 1)
    return core.mass_spring.build(core.export.TissueModel(outer, inner, t))


# -- small exact cases (hand-computed truth) ---------------------------------------------------

def test_node_areas_and_a_muscles_defaults_by_hand():
    mus = core.muscles
    ms = slab_ms(n=5)  # 4 mm squares: 16 mm^2 around an inner node (a third of 6 triangles)
    areas = mus.node_areas(ms)
    fascia = areas[ms.n:2 * ms.n].reshape(5, 5)
    assert not areas[:ms.n].any() and not areas[2 * ms.n:].any()
    np.testing.assert_allclose(fascia[1:-1, 1:-1], 16e-6, rtol=1e-12)
    assert fascia.sum() == pytest.approx(16e-6 * 16, rel=1e-12)  # the slab's 16 mm x 16 mm
    m = mus.Muscle("m", mus.LINEAR, [0, 0, 0], [0.03, 0.04, 0.0])
    assert m.length == pytest.approx(0.05) and m.radii == pytest.approx((0.05, 0.075))
    assert mus.Muscle("m", mus.LINEAR, [0, 0, 0], [0.05, 0, 0], fall_off_start=0.02,
                      fall_off_end=0.03).radii == (0.02, 0.03)
    assert mus.Muscle("m", mus.LINEAR, [0, 0, 0], [0.05, 0, 0], fall_off_start=0.02).radii \
        == pytest.approx((0.02, 0.03))
    s = mus.Muscle("s", mus.SPHINCTER, [0, 0, 0], [0.02, 0, 0], normal=[0.0, 0.5, 1.0])
    assert s.semi_axes == pytest.approx((0.02, 0.012))
    assert mus.Muscle("s", mus.SPHINCTER, [0, 0, 0], [0.02, 0, 0], minor=0.005).semi_axes \
        == pytest.approx((0.02, 0.005))
    ex, ey, nrm = s.frame()
    np.testing.assert_allclose(ex, [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(nrm, np.array([0, 0.5, 1.0]) / np.hypot(0.5, 1.0), atol=1e-15)
    np.testing.assert_allclose(ey, np.cross(nrm, ex), atol=1e-15)
    np.testing.assert_allclose(mus.Muscle("s", mus.SPHINCTER, [0, 0, 0], [0, 0, 0.02]).frame()[2],
                               [0, -1, 0], atol=1e-15)  # facing -y without a normal
    with pytest.raises(core.errors.FaceTissueError, match="unknown kind 'RING'"):
        mus.Muscle("r", "RING", [0, 0, 0], [1, 0, 0])


def test_waters_weights_by_hand():
    """Waters 1987: cos(mu / Omega pi / 2) across, cos((1 - D / Rs) pi / 2) before the
    insertion and cos((D - Rs) / (Rf - Rs) pi / 2) past it, over the node's area."""
    mus = core.muscles
    ms = slab_ms()
    n = 15
    head, tail = 7 * n + 1, 7 * n + 6
    m = mus.linear_muscle(ms, "m", head, tail, zone_angle=np.radians(35), fall_off_end=0.03)
    z = mus.zone(ms, m)
    p = ms.positions[ms.n:2 * ms.n] - m.head
    dist = np.linalg.norm(p, axis=1)
    axis = (m.tail - m.head) / m.length
    mu = np.arccos(np.clip(p @ axis / np.maximum(dist, 1e-12), -1, 1))
    rs, rf = m.length, 0.03
    w = np.where(mu < np.radians(35), np.cos(mu / np.radians(35) * np.pi / 2), 0.0) * np.where(
        dist <= rs, np.cos((1 - dist / rs) * np.pi / 2),
        np.cos(np.clip((dist - rs) / (rf - rs), 0, 1) * np.pi / 2))
    w *= mus.node_areas(ms)[ms.n:2 * ms.n]
    keep = np.flatnonzero(w > 1e-9 * w.max())
    np.testing.assert_array_equal(np.sort(z.nodes), keep + ms.n)
    got = np.zeros(ms.n)
    got[z.nodes - ms.n] = z.weights
    np.testing.assert_allclose(got[keep], w[keep] / w[keep].sum(), rtol=1e-10)
    # a sphincter: 1 - rho over the ellipse, times the area
    s = mus.sphincter_muscle(ms, "s", 7 * n + 7, 7 * n + 11, minor=0.006)
    zs = mus.zone(ms, s)
    ex, ey, _n = s.frame()
    d = ms.positions[ms.n:2 * ms.n] - s.head
    rho = np.sqrt((d @ ex / 0.016) ** 2 + (d @ ey / 0.006) ** 2)
    ws = np.clip(1 - rho, 0, None) * mus.node_areas(ms)[ms.n:2 * ms.n]
    got = np.zeros(ms.n)
    got[zs.nodes - ms.n] = zs.weights
    np.testing.assert_allclose(got, ws / ws.sum(), rtol=1e-10, atol=1e-15)
    for bad in (0.0, np.pi):
        with pytest.raises(core.errors.FaceTissueError, match="zone angle"):
            mus.zone(ms, mus.Muscle("b", mus.LINEAR, m.head, m.tail, zone_angle=bad))
    with pytest.raises(core.errors.FaceTissueError, match="fall-off must end past"):
        mus.zone(ms, mus.Muscle("b", mus.LINEAR, m.head, m.tail, fall_off_start=0.02,
                                fall_off_end=0.02))
    with pytest.raises(core.errors.FaceTissueError, match="same point"):
        mus.zone(ms, mus.Muscle("b", mus.LINEAR, m.head, m.head))


def test_muscle_pull_by_hand():
    """A linear muscle pulls its zone toward its head with its force in all (where the
    nodes are far from the head against its core), along the skull; a sphincter pulls
    toward its centre in its plane, stiffer the smaller it is."""
    mus = core.muscles
    ms = slab_ms()
    n = 15
    lin = mus.linear_muscle(ms, "lin", 7 * n + 1, 7 * n + 8, force=0.7)
    sph = mus.sphincter_muscle(ms, "sph", 7 * n + 7, 7 * n + 11, force=0.4)
    forces = mus.MuscleForces.of(ms, [lin, sph])
    x = ms.positions
    e, g, _h = forces.energy_gradient(x, np.array([0.5, 1.0]))
    own = forces.owner == 0
    d = x[forces.nodes[own]] - lin.head
    d[:, 2] = 0.0  # along the skull (the slab's pillars are vertical)
    rho = np.sqrt(np.sum(d * d, axis=1) + (0.2 * lin.length) ** 2)
    w = forces.weights[own]
    np.testing.assert_allclose(g[own], (0.5 * 0.7 * w / rho)[:, None] * d, rtol=1e-10,
                               atol=1e-15)
    e_lin = np.sum(0.5 * 0.7 * w * (rho - 0.2 * lin.length))
    ds = x[forces.nodes[~own]] - sph.head
    ex, ey, _n = sph.frame()
    dp = np.outer(ds @ ex, ex) + np.outer(ds @ ey, ey)
    k = 0.4 * forces.weights[~own] / np.sqrt(np.prod(sph.semi_axes))
    np.testing.assert_allclose(g[~own], k[:, None] * dp, rtol=1e-10, atol=1e-15)
    e_sph = 0.5 * np.sum(k * np.sum(dp * dp, axis=1))
    assert e == pytest.approx(e_lin + e_sph, rel=1e-10)
    assert 0.5 * 0.7 * 0.8 < np.sum(np.linalg.norm(g[own], axis=1)) < 0.5 * 0.7
    with pytest.raises(core.errors.FaceTissueError, match="share a name"):
        mus.MuscleForces.of(ms, [lin, lin])
    empty = mus.MuscleForces.of(ms, [])
    assert empty.energy_gradient(x, np.zeros(0))[0] == 0.0


def test_activations_presets_and_checks_by_hand():
    mus, err = core.muscles, core.errors.FaceTissueError
    ms = slab_ms(n=7)
    a = mus.linear_muscle(ms, "a", 3 * 7 + 1, 3 * 7 + 4, activation=0.25)
    b = mus.linear_muscle(ms, "b", 2 * 7 + 1, 2 * 7 + 4)
    np.testing.assert_array_equal(mus.activation_vector([a, b], None), [0.25, 0.0])
    np.testing.assert_array_equal(mus.activation_vector([a, b], {"b": 1.0}), [0.0, 1.0])
    np.testing.assert_array_equal(mus.activation_vector([a, b], [0.0, 1.0]), [0.0, 1.0])
    with pytest.raises(err, match="no muscle named 'c'"):
        mus.activation_vector([a, b], {"c": 0.5})
    with pytest.raises(err, match="1 activations for 2 muscles"):
        mus.activation_vector([a, b], [0.5])
    for bad in (-0.01, 1.01, np.nan):
        with pytest.raises(err, match="muscle 'b': activation .* outside 0-1"):
            mus.activation_vector([a, b], [0.5, bad])
    assert mus.preset("frown", 0.25) == {"depressor_anguli_oris.L": 0.25,
                                         "depressor_anguli_oris.R": 0.25}
    assert mus.preset("lipPucker", 0.0) == {"orbicularis_oris": 0.0}
    assert mus.preset("lipPucker", 1.0) == {"orbicularis_oris": 1.0}
    for bad in (-0.1, 1.1):
        with pytest.raises(err, match="strength .* outside 0-1"):
            mus.preset("smile", bad)
    # the checks: activation, force, finite ends, the head on the skull, the tail in the
    # tissue (7 x 7 slab of 4 mm, 10 mm thick)
    head, tail = a.head, a.tail
    mus.check(ms, mus.Muscle("ok", mus.LINEAR, head, tail, activation=1.0, force=0.0))
    for kw, msg in (({"activation": 1.5}, "activation 1.5 is outside"),
                    ({"activation": -0.5}, "activation -0.5 is outside"),
                    ({"force": -1.0}, "force must not be negative")):
        with pytest.raises(err, match=msg):
            mus.check(ms, mus.Muscle("m", mus.LINEAR, head, tail, **kw))
    with pytest.raises(err, match="not finite"):
        mus.check(ms, mus.Muscle("m", mus.LINEAR, head, tail + [np.nan, 0, 0]))
    mus.check(ms, mus.Muscle("m", mus.LINEAR, head + [0, 0, 1.9e-3], tail))
    with pytest.raises(err, match="head is 2.1 mm off the skull"):
        mus.check(ms, mus.Muscle("m", mus.LINEAR, head + [0, 0, 2.1e-3], tail))
    mus.check(ms, mus.Muscle("m", mus.LINEAR, head, tail + [0, 0, 4.9e-3]))
    with pytest.raises(err, match="tail is 5.1 mm from the tissue's fascia"):
        mus.check(ms, mus.Muscle("m", mus.LINEAR, head, tail + [0, 0, 5.1e-3]))
    with pytest.raises(err, match="centre is 30.0 mm from the tissue"):
        mus.check(ms, mus.Muscle("s", mus.SPHINCTER, tail + [0, 0, 0.03], tail + [0, 0, 0.02]))
    with pytest.raises(err, match="head and tail are on one pillar"):
        mus.linear_muscle(ms, "p", 8, 8 + ms.n)
    with pytest.raises(err, match="head vertex 98 is not a vertex"):
        mus.linear_muscle(ms, "p", 2 * ms.n, 8)
    with pytest.raises(err, match="head vertex -1 is not a vertex"):
        mus.linear_muscle(ms, "p", -1, 8)


def _slab_landmarks():
    """The template's landmark groups on a 15 x 15 slab of 4 mm (vertex 15 i + j at
    x = 4 (i - 7) mm, y = 4 (j - 7) mm): the mouth low (j = 4), the brows high (j = 11),
    the patient's left at +x; the left mouth corner a group of three along y."""
    at = {"mouth_corner": (9, 4), "zygoma": (12, 7), "infraorbital": (10, 8),
          "upper_lip": (8, 5), "mandible": (10, 1), "masseter": (13, 4),
          "lower_incisors": (8, 2), "chin": (8, 0), "forehead_inner": (8, 14),
          "forehead_outer": (11, 14), "brow_inner": (8, 11), "brow_middle": (10, 11),
          "brow_outer": (11, 11), "nasal_root": (8, 9), "brow_corrugator": (9, 11)}
    groups = {"mouth_middle": [7 * 15 + 4]}
    for name, (i, j) in at.items():
        groups[f"{name}.L"] = [15 * i + j]
        groups[f"{name}.R"] = [15 * (14 - i) + j]
    groups["mouth_corner.L"] = [15 * 9 + 3, 15 * 9 + 4, 15 * 9 + 5]
    return groups


def test_the_template_and_the_sliding_tissue_on_landmark_groups():
    mus, err = core.muscles, core.errors.FaceTissueError
    ms = slab_ms()
    lm = _slab_landmarks()
    assert set(lm) == set(mus.landmark_names())
    muscles = mus.template(ms, landmarks=lm)
    names = {f"{m[0]}.{s}" for m in mus.TEMPLATE for s in "LR"} | {"orbicularis_oris"}
    assert {m.name for m in muscles} == names and len(muscles) == 17
    by = {m.name: m for m in muscles}
    p = ms.positions
    n = ms.n
    z = by["zygomaticus_major.L"]  # zygoma (bone) to the mouth corner (fascia)
    np.testing.assert_array_equal(z.head, p[2 * n + 15 * 12 + 7])
    np.testing.assert_array_equal(z.tail, p[n + 15 * 9 + 4])  # the group's middle
    assert z.zone_angle == pytest.approx(np.radians(15.0)) and z.force == 14.0
    assert z.fall_off_end == pytest.approx(1.3 * z.length) and z.kind == mus.LINEAR
    c = by["corrugator.R"]
    np.testing.assert_array_equal(c.head, p[2 * n + 15 * 6 + 9])
    np.testing.assert_array_equal(c.tail, p[n + 15 * 5 + 11])
    assert c.force == 1.5 and c.zone_angle == pytest.approx(np.radians(15.0))
    assert by["mentalis.L"].zone_angle == pytest.approx(np.radians(20.0))
    o = by["orbicularis_oris"]
    left = p[n + np.array(lm["mouth_corner.L"])].mean(axis=0)
    right = p[n + 15 * 5 + 4]
    half = 0.5 * (left - right)
    np.testing.assert_array_equal(o.head, p[7 * 15 + 4])  # the skin's mouth middle
    np.testing.assert_allclose(o.tail, o.head + 1.25 * half, atol=1e-15)
    assert o.minor == pytest.approx(0.65 * 1.25 * np.linalg.norm(half)) and o.force == 12.0
    with pytest.raises(err, match="landmark vertex groups missing: chin.R"):
        mus.template(ms, landmarks={k: v for k, v in lm.items() if k != "chin.R"})
    with pytest.raises(err, match=r"landmark 'chin.L': its vertices are not on the face"):
        mus.template(ms, landmarks={**lm, "chin.L": [ms.n]})
    with pytest.raises(err, match="neither MediaPipe's canonical topology"):
        mus.template(ms)
    # sliding: the lips inside orbicularis' ellipse (10 mm across, 6.5 mm up and down,
    # about the mouth's middle at y = -12 mm), the forehead from 5 mm under the lowest
    # brow (y = 16 mm) up, but the slab's edge and the ring inside it
    outer = p[:n]
    sliding = mus.sliding_vertices(outer, ms.triangles, lm)
    i, j = np.divmod(np.arange(n), 15)
    x, y = 4.0 * (i - 7), 4.0 * (j - 7)
    lips = (x / 10.0) ** 2 + ((y + 12.0) / 6.5) ** 2 < 1.0
    forehead = (y + 12.0 >= 28.0 - 5.0) & (i >= 2) & (i <= 12) & (j <= 12)
    np.testing.assert_array_equal(sliding, lips | forehead)
    assert lips.sum() >= 5 and forehead.sum() >= 20
    with pytest.raises(err, match="MediaPipe's topology or with the landmark groups"):
        mus.sliding_vertices(outer, ms.triangles)
    openings, soft = mus.soft_parts(outer, ms.triangles, lm)
    assert openings is None and np.array_equal(soft, sliding)
    assert mus.soft_parts(outer, ms.triangles) == (None, None)


def test_zone_wide_behind_the_head_and_heads_on_the_exo_surface():
    from shapes import plane_wall

    mus, err = core.muscles, core.errors.FaceTissueError
    ms = slab_ms()
    n = 15
    # a zone of 150 degrees reaches behind the head (mu past 90 degrees)
    m = mus.linear_muscle(ms, "m", 7 * n + 5, 7 * n + 9, zone_angle=np.radians(150))
    z = mus.zone(ms, m)
    p = ms.positions[z.nodes] - m.head
    axis = (m.tail - m.head) / m.length
    behind = p @ axis < -1e-9
    assert behind.any()
    # Waters' weights by hand over all the fascia (the angular part past 90 degrees)
    q = ms.positions[ms.n:2 * ms.n] - m.head
    dist = np.linalg.norm(q, axis=1)
    mu = np.arccos(np.clip(q @ axis / np.maximum(dist, 1e-12), -1, 1))
    rs, rf = m.radii
    w = np.where(mu < np.radians(150), np.cos(mu / np.radians(150) * np.pi / 2), 0.0) * np.where(
        dist <= rs, np.cos((1 - dist / rs) * np.pi / 2),
        np.cos(np.clip((dist - rs) / (rf - rs), 0, 1) * np.pi / 2))
    w *= mus.node_areas(ms)[ms.n:2 * ms.n]
    got = np.zeros(ms.n)
    got[z.nodes - ms.n] = z.weights
    np.testing.assert_allclose(got, np.where(w > 1e-9 * w.max(), w, 0) / w[w > 1e-9 * w.max()]
                               .sum(), rtol=1e-10, atol=1e-15)
    # the head checked against the exo-surface when there is one (a plane 1 mm above)
    wall = core.registration.bvh_nearest(*plane_wall(z=0.001))
    mus.check(ms, mus.Muscle("h", mus.LINEAR, m.head + [0, 0, 2.9e-3], m.tail), wall)
    with pytest.raises(err, match="head is 2.1 mm off the skull's exo-surface"):
        mus.check(ms, mus.Muscle("h", mus.LINEAR, m.head + [0, 0, 3.1e-3], m.tail), wall)
    with pytest.raises(err, match=r"share a name: \['m'\]$"):
        mus.MuscleForces.of(ms, [m, m, mus.linear_muscle(ms, "other", 7 * n + 5, 7 * n + 9)])


def test_the_templates_table_and_its_ends():
    """The standard set as the notes give it (zone angle in degrees, Rf / Rs, force N),
    and a template muscle's ends: the head's bone node and the tail's fascia node."""
    mus = core.muscles
    lin = mus.LINEAR
    assert mus.TEMPLATE == [
        ("zygomaticus_major", lin, "zygoma", "mouth_corner", 15.0, 1.3, 14.0),
        ("levator_labii_superioris", lin, "infraorbital", "upper_lip", 15.0, 1.3, 4.0),
        ("depressor_anguli_oris", lin, "mandible", "mouth_corner", 15.0, 1.3, 8.0),
        ("risorius", lin, "masseter", "mouth_corner", 15.0, 1.3, 8.0),
        ("mentalis", lin, "lower_incisors", "chin", 20.0, 1.3, 4.0),
        ("frontalis_inner", lin, "forehead_inner", "brow_inner", 20.0, 1.3, 9.0),
        ("frontalis_outer", lin, "forehead_outer", "brow_outer", 20.0, 1.3, 9.0),
        ("corrugator", lin, "nasal_root", "brow_corrugator", 15.0, 1.3, 1.5)]
    assert mus.SPHINCTER_TEMPLATE == ("orbicularis_oris", 1.25, 0.65, 12.0)
    ms = slab_ms()
    by = {m.name: m for m in mus.template(ms, landmarks=_slab_landmarks())}
    for name, _kind, _head, _tail, angle, reach, force in mus.TEMPLATE:
        for side in "LR":
            m = by[f"{name}.{side}"]
            assert m.zone_angle == pytest.approx(np.radians(angle)) and m.force == force
            assert m.fall_off_end == pytest.approx(reach * m.length)
    z = by["zygomaticus_major.L"]
    assert z.attachment == 2 * ms.n + 15 * 12 + 7 and z.insertion == ms.n + 15 * 9 + 4
    f = by["frontalis_inner.R"]
    assert f.attachment == 2 * ms.n + 15 * 6 + 14 and f.insertion == ms.n + 15 * 6 + 11


def test_waters_zone():
    mus = core.muscles
    ms = slab_ms()
    n = 15
    m = mus.linear_muscle(ms, "m", 7 * n + 1, 7 * n + 8, zone_angle=np.radians(30))
    rs, rf = m.radii
    assert rs == pytest.approx(m.length) and rf == pytest.approx(1.5 * m.length)
    z = mus.zone(ms, m)
    assert z.weights.sum() == pytest.approx(1.0) and (z.weights > 0).all()
    p = ms.positions[z.nodes] - m.head
    dist = np.linalg.norm(p, axis=1)
    axis = (m.tail - m.head) / m.length
    angle = np.degrees(np.arccos(np.clip(p @ axis / dist, -1, 1)))
    assert angle.max() < 30.0 and dist.max() < rf and (z.nodes >= ms.n).all()
    # the weight (over the node's area) peaks at the insertion, where R and A are 1
    areas = mus.node_areas(ms)[z.nodes]
    assert z.nodes[np.argmax(z.weights / areas)] == m.insertion
    s = mus.sphincter_muscle(ms, "s", 7 * n + 7, 7 * n + 12, minor=0.01)
    zs = mus.zone(ms, s)
    ex, ey, _n = s.frame()
    d = ms.positions[zs.nodes] - s.head
    rho = np.sqrt((d @ ex / s.semi_axes[0]) ** 2 + (d @ ey / s.semi_axes[1]) ** 2)
    assert rho.max() < 1.0 and zs.nodes[np.argmax(zs.weights / mus.node_areas(ms)[zs.nodes])] \
        in np.flatnonzero(np.linalg.norm(ms.positions - s.head, axis=1) < 0.0045)


def test_muscle_forces_are_the_gradient_of_their_energy():
    mus = core.muscles
    ms = slab_ms()
    n = 15
    muscles = [mus.linear_muscle(ms, "lin", 7 * n + 1, 7 * n + 8, force=0.7),
               mus.sphincter_muscle(ms, "sph", 7 * n + 7, 7 * n + 12, force=0.4)]
    forces = mus.MuscleForces.of(ms, muscles)
    rng = np.random.default_rng(2)
    x = ms.positions + rng.normal(size=ms.positions.shape) * MM
    a = np.array([0.8, 0.6])
    e, g, h = forces.energy_gradient(x, a, hessian=True)
    nodes = forces.nodes
    largest = np.abs(g).max()
    for k in rng.choice(len(nodes), 12, replace=False):
        for axis in range(3):
            step = np.zeros_like(x)
            step[nodes[k], axis] = 1e-7
            fd = (forces.energy_gradient(x + step, a)[0] - forces.energy_gradient(x - step, a)[0])
            exact = g[nodes == nodes[k]][:, axis].sum()
            # measured: 6e-10 of the largest force at most (central differences' own error)
            assert abs(fd / 2e-7 - exact) < 1e-9 * largest
    # the Hessian blocks are the gradient's derivative, and positive semi-definite
    k = int(np.argmax(forces.linear))
    step = np.zeros_like(x)
    step[nodes[k]] = [1e-7, -2e-7, 0.5e-7]
    dg = (forces.energy_gradient(x + step, a)[1][k] - forces.energy_gradient(x - step, a)[1][k])
    change = h[k] @ step[nodes[k]]
    assert np.abs(dg / 2 - change).max() < 1e-9 * np.abs(change).max()  # measured 1.5e-10
    assert np.linalg.eigvalsh(h).min() > -1e-9
    # a linear muscle pulls along the skull: no part along the node's pillar
    pillar = ms.positions[nodes[k] - ms.n] - ms.positions[nodes[k] + ms.n]
    assert abs(g[k] @ pillar) < 1e-9 * np.linalg.norm(g[k]) * np.linalg.norm(pillar)


@pytest.fixture(scope="module")
def canonical():
    """MediaPipe's canonical face (no skull needed) over a 10 mm thick tissue."""
    require_data(tissue_cases.MEDIAPIPE_OBJ)
    v, f = read_mesh(tissue_cases.MEDIAPIPE_OBJ, 0.01)
    normals = core.prisms.vertex_normals(v, f)
    return v, f, core.export.TissueModel(v, v - normals * 0.01, f)


def test_template_on_mediapipe_and_on_landmark_groups(canonical):
    mus = core.muscles
    v, f, model = canonical
    assert core.mediapipe.is_mediapipe(len(v), f)
    ms = core.mass_spring.build(model)
    muscles = mus.template(ms, f)
    names = [m.name for m in muscles]
    assert [m.name for m in mus.template(ms)] == names  # the model knows its face
    expected = [f"{m}.{s}" for m, *_rest in mus.TEMPLATE for s in "LR"] + ["orbicularis_oris"]
    assert names == expected and len(muscles) == 17
    centre = v[:, 0].mean()
    for m in muscles:
        if m.kind == mus.LINEAR:
            side = 1 if m.name.endswith(".L") else -1  # the patient's left is +x
            assert side * (m.tail[0] - centre) > 0 and side * (m.head[0] - centre) > 0, m.name
            assert m.insertion >= ms.n and m.attachment >= 2 * ms.n
    smile = {m.name: m for m in muscles}["zygomaticus_major.L"]
    assert smile.insertion - ms.n == 291 and smile.head[2] > smile.tail[2]  # up to the zygoma
    # the same set from vertex groups on a face without MediaPipe's topology
    groups = core.mediapipe.muscle_landmarks()
    shuffled = np.roll(f, 1, axis=0)[:, ::-1][:, [2, 0, 1]]  # same triangles, new order
    assert core.mediapipe.is_mediapipe(len(v), shuffled)
    bare = core.mass_spring.build(core.export.TissueModel(v, model.inner, f[:-40]))
    assert not core.mediapipe.is_mediapipe(bare.n, bare.triangles)
    with pytest.raises(core.errors.FaceTissueError, match="neither MediaPipe's canonical"):
        mus.template(bare)
    again = mus.template(bare, landmarks=groups)
    assert [m.name for m in again] == names
    np.testing.assert_allclose(again[0].tail, muscles[0].tail)
    del groups["chin.L"]
    with pytest.raises(core.errors.FaceTissueError, match="missing: chin.L"):
        mus.template(bare, landmarks=groups)


def test_mediapipe_slit_and_sliding_tissue(canonical):
    mus = core.muscles
    v, f, _model = canonical
    slit = core.mediapipe.mouth_slit(f)
    assert slit.sum() == 18  # the strip between the lips' inner contours
    upper, lower = set(core.mediapipe.UPPER_LIP_INNER), set(core.mediapipe.LOWER_LIP_INNER)
    for tri in f[slit]:
        assert set(tri) <= upper | lower and set(tri) & (upper - lower) and \
            set(tri) & (lower - upper)
    sliding = mus.sliding_vertices(v, f)
    lm = core.mediapipe.muscle_landmarks()
    assert sliding[[lm["mouth_corner.L"], lm["mouth_corner.R"], 0, 17]].all()  # the lips
    assert sliding[[lm["brow_middle.L"], lm["brow_inner.R"]]].all()  # the brows, forehead
    assert not sliding[[lm["zygoma.L"], lm["chin.R"], 10, 152]].any()  # cheek, chin, edges


def test_presets():
    mus = core.muscles
    names = {f"{m}.{s}" for m, *_rest in mus.TEMPLATE for s in "LR"} | {"orbicularis_oris"}
    for name, acts in mus.PRESETS.items():
        assert set(acts) <= names and all(0 < a <= 1 for a in acts.values()), name
        assert name in mus.FACS
    for arkit in ("mouthSmileLeft", "mouthSmileRight", "browInnerUp", "browOuterUpLeft",
                  "browDownLeft", "mouthFrownLeft", "mouthPucker"):
        assert arkit in mus.PRESETS
    assert mus.preset("smile", 0.5) == {"zygomaticus_major.L": 0.5, "zygomaticus_major.R": 0.5}
    assert set(mus.preset("browRaise")) == {"frontalis_inner.L", "frontalis_inner.R",
                                            "frontalis_outer.L", "frontalis_outer.R"}
    with pytest.raises(core.errors.FaceTissueError, match="unknown expression"):
        mus.preset("grin")
