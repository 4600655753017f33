"""mass_spring.py, the model of the tissue (Lee, Terzopoulos and Waters 1995): wedge
volumes against the solid bounded by bilinear sides (Gauss quadrature), and small models
whose nodes, springs, masses, time step and damping are worked out by hand from the
documented rules (k = c / L, a sixth of each wedge's mass to each corner, the Gershgorin
bound of the stiff phase)."""

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import core

FaceTissueError = core.errors.FaceTissueError
KINDS = {"epidermis": 2.0, "dermal-fatty": 0.1, "fascia": 1.0, "muscle": 0.4}  # c, N


def tissue(outer, inner, triangles, openings=None, sliding=None):
    return SimpleNamespace(outer=np.asarray(outer, float), inner=np.asarray(inner, float),
                           triangles=np.asarray(triangles), openings=openings, sliding=sliding)


def params(**kw):
    return core.mass_spring.MassSpringParameters(**kw)


# -- wedge volumes -----------------------------------------------------------------------------

def solid_volume(p):
    """Volume of the solid with lower triangle p[0:3], upper p[3:6], its sides the bilinear
    patches between them: (1/3) of the flux of x through its surface, Gauss quadrature
    (exact: the integrand is a polynomial of degree 2 in each parameter)."""
    p = p - p[0]
    tet = sum(np.dot(a, np.cross(b, c)) for a, b, c in ((p[0], p[2], p[1]), (p[3], p[4], p[5])))
    flux = 0.0
    g, w = np.polynomial.legendre.leggauss(3)
    g, w = (g + 1) / 2, w / 2
    for a, b, c, d in ((0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)):
        a, b, c, d = p[a], p[b], p[c], p[d]
        for u, wu in zip(g, w):
            for v, wv in zip(g, w):
                x = (1 - u) * (1 - v) * a + u * (1 - v) * b + u * v * c + (1 - u) * v * d
                xu = (1 - v) * (b - a) + v * (c - d)
                xv = (1 - u) * (d - a) + u * (c - b)
                flux += wu * wv * np.dot(x, np.cross(xu, xv))
    return tet / 6 + flux / 3


def twisted_wedges(rng, count, offset=0.0):
    """Prisms 1 cm across and 5 mm high, their corners shaken (sides not flat)."""
    base = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0],
                     [0, 0, 0.005], [0.01, 0, 0.005], [0, 0.01, 0.005]])
    pts = base + rng.normal(size=(count, 6, 3)) * 1.5e-3 + offset
    return pts.reshape(-1, 3), np.arange(6 * count).reshape(count, 6)


def test_wedge_volumes_are_the_solids_with_bilinear_sides():
    msm = core.mass_spring
    rng = np.random.default_rng(4)
    points, wedges = twisted_wedges(rng, 6)
    truth = np.array([solid_volume(points[w]) for w in wedges])
    np.testing.assert_allclose(msm.wedge_volumes(points, wedges), truth, rtol=1e-12)
    # a right prism: area times height; upside down (upper below lower): negative
    right = np.array([[0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 5], [2, 0, 5], [0, 3, 5.0]])
    assert msm.wedge_volumes(right, np.arange(6)[None])[0] == pytest.approx(15.0, rel=1e-14)
    flip = np.arange(6)[None][:, [3, 4, 5, 0, 1, 2]]
    assert msm.wedge_volumes(right, flip)[0] == pytest.approx(-15.0, rel=1e-14)
    # a kilometre from the origin (the corners centred first): still to 1e-8
    far, _w = twisted_wedges(np.random.default_rng(4), 6, offset=[1000.0, -2000.0, 500.0])
    np.testing.assert_allclose(msm.wedge_volumes(far, wedges), truth, rtol=1e-8)


def test_wedge_volume_gradients_are_central_differences():
    msm = core.mass_spring
    points, wedges = twisted_wedges(np.random.default_rng(7), 4)
    volume, grad = msm.wedge_volumes(points, wedges, gradient=True)
    assert grad.shape == (4, 6, 3)
    np.testing.assert_allclose(volume, msm.wedge_volumes(points, wedges), rtol=1e-15)
    h = 1e-6
    for w in range(4):
        for k in range(6):
            for c in range(3):
                plus, minus = points[wedges[w]].copy(), points[wedges[w]].copy()
                plus[k, c] += h
                minus[k, c] -= h
                fd = (solid_volume(plus) - solid_volume(minus)) / (2 * h)
                assert grad[w, k, c] == pytest.approx(fd, rel=1e-6, abs=1e-14)


def test_corners_of_and_wedge_major_are_inverse_transposes():
    msm = core.mass_spring
    a = np.arange(2 * 6 * 3, dtype=float).reshape(2, 6, 3)
    cm = msm.corners_of(a.reshape(-1, 3), np.arange(12).reshape(2, 6))
    assert cm.shape == (6, 3, 2) and cm.flags.c_contiguous
    assert cm[4, 1, 1] == a[1, 4, 1]
    back = msm.wedge_major(cm)
    assert back.flags.c_contiguous
    np.testing.assert_array_equal(back, a)
    # random wedges of 6 corners or 3: undone, the gather is numpy's own points[wedges]
    points = np.random.default_rng(2).normal(size=(40, 3))
    for width in (6, 3):
        wedges = np.random.default_rng(width).integers(0, 40, (25, width))
        got = msm.corners_of(points, wedges)
        assert got.shape == (width, 3, 25) and got.flags.c_contiguous
        np.testing.assert_array_equal(msm.wedge_major(got), points[wedges])
        assert got[width - 1, 2, 7] == points[wedges[7, width - 1], 2]


def test_volume_scale_floors_at_a_quarter_of_the_median():
    msm = core.mass_spring
    # |V| 0.5, 4, 4, 8 (one negative): median 4, floor 1
    v = np.array([0.5, -4.0, 4.0, 8.0])
    np.testing.assert_allclose(msm.volume_scale(v), [1.0, 4.0, 4.0, 8.0], rtol=1e-15)
    np.testing.assert_allclose(msm.volume_scale(np.array([2.0, 1.0, 3.0])), [2, 1, 3], rtol=1e-15)
    # all zero: a hair above it, never a division by zero
    assert msm.volume_scale(np.zeros(3)).tolist() == [1e-18] * 3
    assert msm.volume_scale(np.zeros(0)).shape == (0,)


def test_layer_wedges_by_hand():
    msm = core.mass_spring
    got = msm.layer_wedges(4, [[0, 1, 2], [1, 3, 2]])
    assert got.tolist() == [[4, 5, 6, 0, 1, 2], [5, 7, 6, 1, 3, 2],
                            [8, 9, 10, 4, 5, 6], [9, 11, 10, 5, 7, 6]]


# -- one prism, by hand ------------------------------------------------------------------------

A, H = 0.004, 0.01  # a right isosceles triangle's legs, the tissue's thickness (m)


def one_prism():
    tri = np.array([[0.0, 0.0], [A, 0.0], [0.0, A]])
    outer = np.column_stack([tri, np.full(3, H)])
    inner = np.column_stack([tri, np.zeros(3)])
    return tissue(outer, inner, [[0, 1, 2]])


def hand_springs(outer, fascia, inner, edges, constants=KINDS):
    """{(kind, low node, high node): rest length} of one layer of triangles, by the rules:
    along edges in the skin and the fascia, down and across each side between layers."""
    n = len(outer)
    x = np.concatenate([outer, fascia, inner])
    out = {}

    def add(kind, p, q):
        out[(kind, min(p, q), max(p, q))] = float(np.linalg.norm(x[p] - x[q]))

    for i, j in edges:
        add("epidermis", i, j)
        add("fascia", n + i, n + j)
        add("dermal-fatty", i, n + j)
        add("dermal-fatty", j, n + i)
        add("muscle", n + i, 2 * n + j)
        add("muscle", n + j, 2 * n + i)
    for i in range(n):
        add("dermal-fatty", i, n + i)
        add("muscle", n + i, 2 * n + i)
    return out


def springs_of(ms):
    return {(k, int(min(p, q)), int(max(p, q))): (r, s)
            for k, (p, q), r, s in zip(ms.kinds, ms.springs, ms.rest_length, ms.stiffness)}


def test_one_prism_nodes_springs_and_masses_by_hand():
    msm = core.mass_spring
    m = one_prism()
    ms = msm.build(m)
    assert ms.n == 3 and ms.skin.tolist() == [0, 1, 2] and ms.fascia.tolist() == [3, 4, 5]
    fascia = m.outer - 0.5 * (m.outer - m.inner)  # half way down each pillar
    np.testing.assert_allclose(ms.positions, np.concatenate([m.outer, fascia, m.inner]),
                               rtol=0, atol=1e-18)
    assert [msm.LAYER_NAMES[int(k)] for k in ms.layers] == ["skin"] * 3 + ["fascia"] * 3 + \
        ["bone"] * 3
    assert ms.fixed.tolist() == [False] * 6 + [True] * 3
    # 24 springs, each k = c / L
    truth = hand_springs(m.outer, fascia, m.inner, [(0, 1), (1, 2), (0, 2)])
    got = springs_of(ms)
    assert set(got) == set(truth) and len(ms.springs) == 24
    for key, rest in truth.items():
        assert got[key][0] == pytest.approx(rest, rel=1e-14)
        assert got[key][1] == pytest.approx(KINDS[key[0]] / rest, rel=1e-14)
    # two wedges of area A^2 / 2 by half the thickness; a sixth of each (1050 kg/m^3) to
    # each corner
    v = A * A / 2 * H / 2
    assert ms.wedges.tolist() == [[3, 4, 5, 0, 1, 2], [6, 7, 8, 3, 4, 5]]
    np.testing.assert_allclose(ms.rest_volume, [v, v], rtol=1e-12)
    q = 1050.0 * v / 6
    np.testing.assert_allclose(ms.masses, [q] * 3 + [2 * q] * 3 + [q] * 3, rtol=1e-12)
    assert ms.triangles.tolist() == [[0, 1, 2]] and ms.face_triangles.tolist() == [[0, 1, 2]]
    assert ms.wedge_prism.tolist() == [0, 0]
    assert (ms.openings, ms.slivers) == (0, 0) and ms.sliding.tolist() == [False] * 3
    assert ms.volume_constant == 20e3
    assert (ms.biphasic_strain, ms.biphasic_factor) == (0.15, 4.0)


def gershgorin_dt_and_damping(ms, factor, kv, safety=0.5, ratio=0.05):
    """The documented time step: safety * 2 / omega, omega^2 the largest over free nodes of
    2 (sum of beta at the node + the volume rows |g_i| sum_j |g_j| k_v / V) / m; damping
    a ratio of critical for the median spring and free node, at most m_min / (2 dt)."""
    x = ms.positions
    k_sum = np.zeros(len(x))
    for (p, q), k in zip(ms.springs, ms.stiffness):
        k_sum[p] += factor * k
        k_sum[q] += factor * k
    if kv:
        big = max(0.25 * np.median(np.abs(ms.rest_volume)), 0)
        for w in ms.wedges:
            g = np.zeros((6, 3))
            for k in range(6):
                for c in range(3):
                    plus, minus = x[w].copy(), x[w].copy()
                    plus[k, c] += 1e-7
                    minus[k, c] -= 1e-7
                    g[k, c] = (solid_volume(plus) - solid_volume(minus)) / 2e-7
            norm = np.linalg.norm(g, axis=1)
            scale = max(abs(solid_volume(x[w])), big)
            for k in range(6):
                k_sum[w[k]] += norm[k] * norm.sum() * kv / scale
    free = ~ms.fixed
    omega = np.sqrt(np.max(2 * k_sum[free] / ms.masses[free]))
    dt = safety * 2 / omega
    damping = ratio * 2 * np.sqrt(np.median(ms.stiffness) * np.median(ms.masses[free]))
    return dt, min(damping, 0.5 * ms.masses[free].min() / dt)


@pytest.mark.parametrize("kw", [dict(volume_constant=0.0, biphasic_factor=1.0), dict(),
                                dict(volume_constant=5e3, biphasic_factor=2.5, safety=0.3,
                                     damping_ratio=0.2),
                                dict(volume_constant=0.75)])  # a feeble k_v still counts
def test_one_prism_time_step_and_damping_by_hand(kw):
    msm = core.mass_spring
    ms = msm.build(one_prism(), params(**kw))
    p = params(**kw)
    dt, damping = gershgorin_dt_and_damping(ms, p.biphasic_factor, p.volume_constant,
                                            p.safety, p.damping_ratio)
    assert ms.time_step == pytest.approx(dt, rel=1e-6)
    assert ms.damping == pytest.approx(damping, rel=1e-6)
    assert ms.volume_constant == p.volume_constant and ms.biphasic_factor == p.biphasic_factor


def test_damping_is_capped_for_explicit_stability():
    ms = core.mass_spring.build(one_prism(), params(damping_ratio=100.0))
    free = ~ms.fixed
    # uncapped it would be 100 * 2 sqrt(k m) (for the median spring and node), far above
    k, m = np.median(ms.stiffness), np.median(ms.masses[free])
    assert 200 * np.sqrt(k * m) > 0.5 * ms.masses[free].min() / ms.time_step
    assert ms.damping == pytest.approx(0.5 * ms.masses[free].min() / ms.time_step, rel=1e-12)


def test_the_time_step_is_stable_for_the_stiff_phase():
    """The linearised stiff-phase system (every spring at beta) has no frequency above
    2 / dt: semi-implicit Euler stays stable (with the safety of 0.5, none above 1 / dt)."""
    ms = core.mass_spring.build(one_prism(), params(volume_constant=0.0))
    x, n3 = ms.positions, 3 * len(ms.positions)
    k = np.zeros((n3, n3))
    for (p, q), s in zip(ms.springs, ms.stiffness * ms.biphasic_factor):
        d = (x[q] - x[p]) / np.linalg.norm(x[q] - x[p])
        block = s * np.outer(d, d)
        for a, b, sign in ((p, p, 1), (q, q, 1), (p, q, -1), (q, p, -1)):
            k[3 * a:3 * a + 3, 3 * b:3 * b + 3] += sign * block
    free = np.repeat(~ms.fixed, 3)
    mass = np.repeat(ms.masses, 3)[free]
    kf = k[np.ix_(free, free)] / np.sqrt(np.outer(mass, mass))
    omega = np.sqrt(np.linalg.eigvalsh(kf).max())
    assert omega * ms.time_step <= 1.0 + 1e-12
    assert omega * ms.time_step > 0.3  # the bound is not wildly loose


# -- floors, openings, slivers, sliding ----------------------------------------------------------

def test_stiffness_and_mass_floors():
    """Thin tissue (its pillars a fifth of its edges): the dermal-fatty and muscle layers'
    straight-down springs are below a quarter of their kinds' median and take the floor; a
    small triangle's lone corner is below a tenth of its layer's median mass."""
    msm = core.mass_spring
    a, h, d = 0.01, 0.002, 0.0005
    xy = np.array([[0, 0], [a, 0], [0, a], [a / 2 + d, a / 2 + d]])
    outer = np.column_stack([xy, np.full(4, h)])
    inner = np.column_stack([xy, np.zeros(4)])
    tris = [[0, 1, 2], [1, 3, 2]]
    ms = msm.build(tissue(outer, inner, tris), params(volume_constant=0.0))
    truth = hand_springs(outer, (outer + inner) / 2, inner, [(0, 1), (1, 2), (0, 2), (1, 3),
                                                              (2, 3)])
    got = springs_of(ms)
    assert set(got) == set(truth)
    floored = 0
    for kind in KINDS:
        floor = 0.25 * np.median([r for (k, _p, _q), r in truth.items() if k == kind])
        for key, rest in truth.items():
            if key[0] == kind:
                assert got[key][1] == pytest.approx(KINDS[kind] / max(rest, floor), rel=1e-12)
                floored += rest < floor
    assert floored == 8  # the four straight-down springs of both layers
    # masses: big wedges of a^2/2 by h/2, small ones of a d by h/2 (the small triangle's
    # area: half its base a sqrt(2) times its height d sqrt(2))
    big, small = 1050 * a * a / 2 * h / 2 / 6, 1050 * a * d * h / 2 / 6
    skin = np.array([big, big + small, big + small, small])
    assert small < 0.1 * np.median(skin)
    skin[3] = 0.1 * np.median(skin)
    np.testing.assert_allclose(ms.masses[:4], skin, rtol=1e-9)
    fascia = np.array([2 * big, 2 * (big + small), 2 * (big + small), 2 * small])
    fascia[3] = 0.1 * np.median(fascia)
    np.testing.assert_allclose(ms.masses[4:8], fascia, rtol=1e-9)
    bone = np.array([big, big + small, big + small, small])
    bone[3] = 0.1 * np.median(bone)
    np.testing.assert_allclose(ms.masses[8:], bone, rtol=1e-9)


def separate_prisms(legs_heights):
    """Right prisms on disjoint vertices, legs l and height h each: every corner Jacobian
    of one is l^2 h."""
    outer, inner, tris = [], [], []
    for k, (leg, h) in enumerate(legs_heights):
        xy = np.array([[0, 0], [leg, 0], [0, leg]]) + [30.0 * k, 0]
        outer += list(np.column_stack([xy, np.full(3, h)]))
        inner += list(np.column_stack([xy, np.zeros(3)]))
        tris.append([3 * k, 3 * k + 1, 3 * k + 2])
    return np.array(outer), np.array(inner), np.array(tris)


def test_slivers_below_a_hundredth_of_the_median_jacobian():
    msm = core.mass_spring
    # Jacobians 100, 100, 100, 1 (exactly 0.01 of the median: kept), 0.5 (a sliver)
    outer, inner, tris = separate_prisms([(10, 1), (10, 1), (10, 1), (1, 1), (1, 0.5)])
    ms = msm.build(tissue(outer, inner, tris))
    assert (ms.slivers, ms.openings) == (1, 0)
    assert ms.triangles.tolist() == tris[:4].tolist()
    assert ms.face_triangles.tolist() == tris.tolist()
    # the sliver's nodes carry nothing: fixed, mass 1
    assert ms.fixed[12:15].all() and ms.fixed[27:30].all() and not ms.fixed[9:12].any()
    np.testing.assert_array_equal(ms.masses[[12, 13, 14, 27, 28, 29]], 1.0)
    assert not np.isin(ms.springs, [12, 13, 14, 27, 28, 29, 42, 43, 44]).any()
    assert ms.wedge_prism.tolist() == [0, 1, 2, 3] * 2
    # a 2% limit takes both small ones; an opening is not counted as a sliver
    assert msm.build(tissue(outer, inner, tris), params(sliver=0.02)).slivers == 2
    opening = np.array([False, False, False, False, True])
    ms = msm.build(tissue(outer, inner, tris, openings=opening))
    assert (ms.slivers, ms.openings) == (0, 1)
    # a prism folded flat at one corner (Jacobian 0) is not a sliver: it stays
    outer[5, 2] = 0.0
    ms = msm.build(tissue(outer[:12], inner[:12], tris[:4]))
    assert ms.slivers == 0 and len(ms.triangles) == 4


def test_openings_have_no_springs_and_no_mass():
    msm = core.mass_spring
    # a strip of three triangles, the middle one an opening: its edge (2, 3), in no other
    # triangle, has no spring; its two shared edges keep theirs
    xy = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [2, 1]]) * 0.004
    outer = np.column_stack([xy, np.full(5, 0.01)])
    inner = np.column_stack([xy, np.zeros(5)])
    tris = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3]])
    ms = msm.build(tissue(outer, inner, tris, openings=[False, True, False]))
    assert ms.openings == 1 and ms.triangles.tolist() == [[0, 1, 2], [1, 4, 3]]
    truth = hand_springs(outer, (outer + inner) / 2, inner,
                         [(0, 1), (1, 2), (0, 2), (1, 4), (3, 4), (1, 3)])
    assert set(springs_of(ms)) == set(truth)
    assert len(ms.rest_volume) == 4
    # every node is in a kept prism; (2, 3) is the opening's edge alone: no spring along it
    assert ("epidermis", 2, 3) not in springs_of(ms)
    with pytest.raises(FaceTissueError, match="2 opening flags for 3 triangles"):
        msm.build(tissue(outer, inner, tris, openings=[False, True]))
    with pytest.raises(FaceTissueError, match="all are openings or slivers"):
        msm.build(tissue(outer, inner, tris, openings=[True, True, True]))


def test_sliding_fascia_has_no_muscle_springs_or_volumes():
    msm = core.mass_spring
    xy = np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) * 0.004
    outer = np.column_stack([xy, np.full(4, 0.01)])
    inner = np.column_stack([xy, np.zeros(4)])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    sliding = np.array([False, False, False, True])
    ms = msm.build(tissue(outer, inner, tris, sliding=sliding))
    truth = hand_springs(outer, (outer + inner) / 2, inner, [(0, 1), (1, 2), (0, 2), (1, 3),
                                                              (2, 3)])
    # no muscle spring from vertex 3's fascia node (7); the rest all there
    truth = {k for k in truth if not (k[0] == "muscle" and 7 in k[1:])}
    assert set(springs_of(ms)) == truth
    # the second prism touches vertex 3: its muscle-layer wedge is gone
    assert ms.wedges.tolist() == [[4, 5, 6, 0, 1, 2], [5, 7, 6, 1, 3, 2], [8, 9, 10, 4, 5, 6]]
    assert ms.wedge_prism.tolist() == [0, 1, 0]
    assert ms.sliding.tolist() == sliding.tolist()
    # the masses still count every wedge (the bone node 11 of the sliding vertex included)
    v = 0.004 ** 2 / 2 * 0.005
    q = 1050.0 * v / 6
    np.testing.assert_allclose(ms.masses[[0, 3, 4, 7, 8, 11]], [q, q, 2 * q, 2 * q, q, q],
                               rtol=1e-12)


def test_springs_of_no_length_are_left_out():
    """Tissue a few nanometres thick (every prism so: no sliver): straight-down springs
    1.5 nm long are kept, a pillar of no length has none."""
    msm = core.mass_spring
    xy = np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) * 0.004
    h = np.array([3e-9, 3e-9, 3e-9, 0.0])
    outer = np.column_stack([xy, h])
    inner = np.column_stack([xy, np.zeros(4)])
    ms = msm.build(tissue(outer, inner, [[0, 1, 2], [1, 3, 2]]), params(volume_constant=0.0))
    got = springs_of(ms)
    for i in range(3):
        assert got[("dermal-fatty", i, 4 + i)][0] == pytest.approx(1.5e-9, rel=1e-6)
        assert got[("muscle", 4 + i, 8 + i)][0] == pytest.approx(1.5e-9, rel=1e-6)
    assert ("dermal-fatty", 3, 7) not in got and ("muscle", 7, 11) not in got
    assert len(got) == 2 * 5 + 2 * (3 + 2 * 5)
    # 2 nm thick: straight-down springs of exactly 1e-9 m (half of 2e-9, binary-exact) are
    # left out too
    outer[:3, 2] = 2e-9
    got = springs_of(msm.build(tissue(outer, inner, [[0, 1, 2], [1, 3, 2]]),
                               params(volume_constant=0.0)))
    assert not any(key[2] - key[1] == 4 for key in got if key[0] in ("dermal-fatty", "muscle"))
    assert len(got) == 2 * 5 + 2 * (2 * 5)


def test_bad_parameters_and_tissues_are_refused():
    msm = core.mass_spring
    m = one_prism()
    for f in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(FaceTissueError, match="fascia fraction"):
            msm.build(m, params(fascia_fraction=f))
    ms = msm.build(m, params(fascia_fraction=0.25))
    np.testing.assert_allclose(ms.positions[3:6], m.outer - 0.25 * (m.outer - m.inner),
                               atol=1e-18)
    for kw in (dict(biphasic_factor=0.99), dict(biphasic_strain=0.0),
               dict(biphasic_strain=-0.1)):
        with pytest.raises(FaceTissueError, match="biphasic springs stiffen"):
            msm.build(m, params(**kw))
    msm.build(m, params(biphasic_factor=1.0, biphasic_strain=1e-3))
    with pytest.raises(FaceTissueError, match="the tissue has no prisms$"):
        msm.build(tissue(m.outer, m.inner, np.zeros((0, 3), int)))
    with pytest.raises(FaceTissueError, match="vertices it does not have"):
        msm.build(tissue(m.outer, m.inner, [[0, 1, 3]]))
    # the last vertex named is fine
    extra = tissue(np.vstack([m.outer, [1, 1, 1]]), np.vstack([m.inner, [1, 1, 0]]),
                   [[0, 1, 2]])
    ms = msm.build(extra)
    assert ms.fixed[[3, 7, 11]].all() and ms.masses[3] == 1.0


def test_the_defaults_and_a_hand_made_model():
    """The documented defaults; a MassSpring made by hand has linear springs and no volume
    term."""
    p = params()
    assert (p.fascia_fraction, p.density, p.damping_ratio, p.safety) == (0.5, 1050.0, 0.05, 0.5)
    assert p.constants == KINDS
    assert (p.biphasic_strain, p.biphasic_factor, p.volume_constant, p.sliver) == \
        (0.15, 4.0, 20e3, 0.01)
    z = np.zeros(0)
    ms = core.mass_spring.MassSpring(z, z, z, z, z, z, z, [], 1e-3, 0.0)
    assert (ms.n, ms.volume_constant, ms.biphasic_strain, ms.biphasic_factor) == \
        (0, 0.0, np.inf, 1.0)
    assert (ms.openings, ms.slivers) == (0, 0)
    assert ms.skin.tolist() == [] and ms.fascia.tolist() == []
