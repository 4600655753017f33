"""Registration from point pairs, and surface refinement (core)."""

import numpy as np
import pytest
from conftest import core


def rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def apply(m, p):
    return p @ m[:3, :3].T + m[:3, 3]


def known_similarity():
    m = np.eye(4)
    m[:3, :3] = 1.37 * rotation((0.3, -1.0, 0.5), 40)
    m[:3, 3] = (0.12, -0.31, 0.05)
    return m


@pytest.fixture
def face_points():
    return np.random.default_rng(0).normal(0, 0.05, (200, 3))


def test_similarity_from_exact_pairs(face_points):
    m = known_similarity()
    fit = core.registration.fit_transform(face_points, apply(m, face_points), "SIMILARITY")
    np.testing.assert_allclose(fit.matrix, m, rtol=1e-6, atol=1e-9)
    assert fit.rms < 1e-9


def test_rms_equals_the_noise_on_the_pairs(face_points):
    rng = np.random.default_rng(1)
    noise = rng.normal(size=face_points.shape)
    noise *= 0.0005 / np.sqrt(np.mean(np.sum(noise ** 2, axis=1)))  # 0.5 mm RMS
    m = known_similarity()
    fit = core.registration.fit_transform(face_points, apply(m, face_points) + noise,
                                          "SIMILARITY")
    assert fit.rms == pytest.approx(0.0005, rel=0.05)
    assert len(fit.residuals) == len(face_points)


def test_rigid_never_scales_and_affine_recovers_a_shear(face_points):
    m = known_similarity()
    rigid = core.registration.fit_transform(face_points, apply(m, face_points), "RIGID")
    r = rigid.matrix[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    shear = np.eye(4)
    shear[:3, :3] = [[1.0, 0.3, 0.0], [0.0, 1.1, 0.0], [0.1, 0.0, 0.9]]
    shear[:3, 3] = (0.01, 0.02, -0.03)
    fit = core.registration.fit_transform(face_points, apply(shear, face_points), "AFFINE")
    np.testing.assert_allclose(fit.matrix, shear, atol=1e-9)


@pytest.mark.parametrize("case,match", [
    ("two pairs", "at least 3 enabled pairs"),
    ("affine three", "at least 4 enabled pairs"),
    ("affine plane", "in one plane"),
    ("collinear", "on one line"),
    ("coincident", "share one"),
    ("mirrored", "mirrored"),
    ("bad mode", "unknown registration mode"),
])
def test_degenerate_pairs_are_refused(face_points, case, match):
    p = face_points[:8].copy()
    q = apply(known_similarity(), p)
    mode = "SIMILARITY"
    if case == "two pairs":
        p, q = p[:2], q[:2]
    elif case == "affine three":
        p, q, mode = p[:3], q[:3], "AFFINE"
    elif case == "affine plane":
        p[:, 2] = 0.0
        mode = "AFFINE"
    elif case == "collinear":
        p = np.outer(np.linspace(0, 1, 8), [1.0, 2.0, 3.0])
    elif case == "coincident":
        p[3] = p[1]
    elif case == "mirrored":
        q = q * [-1, 1, 1]
    elif case == "bad mode":
        mode = "PROJECTIVE"
    with pytest.raises(core.errors.FaceTissueError, match=match):
        core.registration.fit_transform(p, q, mode)


def bumpy_surface(n, lo, hi, offset=0.0):
    """A face-like height field: nose, brows and cheeks on a curved sheet (metres)."""
    xs = np.linspace(lo, hi, n) + offset
    x, y = np.meshgrid(xs, xs)
    z = (-0.6 * (x ** 2 + y ** 2) + 0.02 * np.exp(-(x ** 2 + (y + 0.01) ** 2) / 0.0004)
         + 0.008 * np.exp(-((np.abs(x) - 0.035) ** 2 + (y - 0.03) ** 2) / 0.0003)
         + 0.006 * np.exp(-((np.abs(x) - 0.05) ** 2 + (y + 0.03) ** 2) / 0.0006))
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([b, d, c], -1).reshape(-1, 3)])
    return v, f.astype(np.int32)


@pytest.mark.parametrize("mode", ["RIGID", "SIMILARITY"])
def test_icp_from_5_degrees_and_5_mm_off(registered, mode):
    """The face covers only part of the skin; ICP recovers the pose (measured: 0.002 mm)."""
    reg = core.registration
    skin_v, skin_f = bumpy_surface(220, -0.11, 0.11)
    face_v, _ = bumpy_surface(60, -0.06, 0.05, offset=0.0013)  # other samples, a part only
    face_v = face_v[face_v[:, 1] < 0.03]  # and less of it: no forehead
    start = np.eye(4)
    start[:3, :3] = rotation((1.0, 0.6, 0.2), 5.0)
    start[:3, 3] = np.array([3.0, -3.0, 2.0]) / np.sqrt(22.0) * 0.005  # 5 mm
    result = reg.refine_icp(face_v, start, reg.bvh_nearest(skin_v, skin_f), mode=mode,
                            iterations=60)
    err = np.linalg.norm(apply(result.matrix, face_v) - face_v, axis=1)
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"{mode}: rms to the true pose {rms * 1000:.3f} mm after {result.iterations} "
          f"rounds; surface rms {result.rms_before * 1000:.2f} -> {result.rms_after * 1000:.3f} mm")
    assert rms < 0.005e-3
    assert result.rms_after < result.rms_before


def test_icp_that_slides_away_gives_the_best_placement_it_saw(face_points):
    """A surface that gives way as ICP chases it (each query finds it farther off, as a
    face sliding off a head that is not a face's): the start is the best ICP sees, and
    the start is what it returns."""
    reg = core.registration
    normal = np.array([0.0, 0.0, 1.0])
    calls = []

    def receding(p):
        calls.append(1)
        return p + 0.001 * len(calls) ** 2 * normal, np.broadcast_to(normal, p.shape).copy()

    start = np.eye(4)
    result = reg.refine_icp(face_points, start, receding, mode="RIGID", iterations=20)
    assert len(calls) > 2  # it did try
    assert result.rms_after == result.rms_before
    np.testing.assert_array_equal(result.matrix, start)


# -- a scan from any pose (issue 19): truth is the random pose the test draws ------------------

@pytest.fixture(scope="module")
def head_skin():
    import scan_cases

    return scan_cases.skin_mesh()


def _from_any_pose(head_skin, seed, upper_only=False, millimetres=False, noise=0.0,
                   extra=False):
    import scan_cases as sc

    rng = np.random.default_rng(seed)
    v, _f = sc.face_scan(upper_only=upper_only)
    scan = v + rng.normal(0, noise, v.shape) if noise else v.copy()
    truth = scan.copy()
    top = np.zeros(len(scan), bool)
    if extra:  # a part the CT does not hold: hair over the forehead, 6 mm thick
        top = scan[:, 2] > np.percentile(scan[:, 2], 80)
        out = scan[top] - sc.SKIN_CENTRE
        scan[top] += 0.006 * out / np.linalg.norm(out, axis=1, keepdims=True)
    pose = sc.random_pose(rng)
    moved = sc.apply(pose, scan)
    if millimetres:  # as the file holds it; the unit is told from the size, as on import
        guess = core.units.guess_units(moved * 1000)
        assert guess.unit == "MILLIMETERS" and guess.certain
        moved = moved * 1000 * guess.scale
    r = core.registration.register_scan(moved, *head_skin, name="scan.ply")
    err = np.linalg.norm(sc.apply(r.matrix, moved) - truth, axis=1)[~top]
    print(f"seed {seed}: {r.start}; residual {r.residual * 1000:.3f} mm, overlap "
          f"{r.overlap:.0%}; error median {np.median(err) * 1000:.4f}, 95% "
          f"{np.percentile(err, 95) * 1000:.4f} mm")
    return r, err


@pytest.mark.slow
@pytest.mark.parametrize("seed,upper_only,millimetres,noise,extra", [
    (0, False, False, 0.0, False),
    (1, True, True, 0.0, False),  # the upper face only (no mouth, no chin), in mm
    (2, False, True, 0.0002, False),  # 0.2 mm of scanner noise
    (3, False, False, 0.0, True),  # a fifth of it 6 mm off the skin (hair)
])
def test_a_scan_registers_from_any_pose(head_skin, seed, upper_only, millimetres, noise,
                                        extra):
    r, err = _from_any_pose(head_skin, seed, upper_only, millimetres, noise, extra)
    assert "global search" in r.start
    # measured: 0.002 / 0.003 mm without noise; the done-when goal 0.3 / 0.6 mm
    limit = (0.01e-3, 0.02e-3) if not noise else (0.1e-3, 0.2e-3)
    assert np.median(err) < limit[0] and np.percentile(err, 95) < limit[1]
    assert r.overlap > (0.78 if extra else 0.97)


@pytest.mark.slow
def test_a_sphere_is_refused_naming_the_scan(head_skin):
    import scan_cases as sc

    unit, _f = sc.sphere_grid(60, 30)
    sphere = sc.apply(sc.random_pose(np.random.default_rng(5)), unit * 0.045)  # 90 mm
    with pytest.raises(core.errors.FaceTissueError, match=r"sphere\.ply does not fit"):
        core.registration.register_scan(sphere, *head_skin, name="sphere.ply")


def test_three_pairs_give_the_start(head_skin):
    import scan_cases as sc

    v, _f = sc.face_scan(upper_only=True)
    pose = sc.random_pose(np.random.default_rng(9))
    moved = sc.apply(pose, v)
    picks = np.linspace(0, len(v) - 1, 3).astype(int)
    noisy = v[picks] + np.random.default_rng(3).normal(0, 0.003, (3, 3))  # rough picks
    r = core.registration.register_scan(moved, *head_skin, name="scan",
                                        pairs=(moved[picks], noisy))
    err = np.linalg.norm(sc.apply(r.matrix, moved) - v, axis=1)
    assert r.start == "from 3 pairs" and np.percentile(err, 95) < 0.02e-3


def test_a_mirrored_fit_is_turned_into_the_nearest_rotation():
    """An ICP or pair step whose least-squares matrix mirrors (det < 0) gives the nearest
    proper rotation, never a reflection or a flattened matrix."""
    reg = core.registration
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))  # a rotation
    m = np.eye(4)
    m[:3, :3] = q @ np.diag([1.4, 1.2, -1.0])  # the mirrored axis the least stretched
    for mode, scale in (("RIGID", 1.0), ("SIMILARITY", 1.2)):
        r = reg._project(m, mode)[:3, :3] / scale
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        # the nearest rotation turns the least stretched axis back: q itself
        np.testing.assert_allclose(r, q, atol=1e-12)


def test_the_search_grid_reads_distances_to_its_step():
    """The global search scores its starts on a grid of distances to the skin: within a
    grid step of the true distance (analytic: a plane), the cap beyond it and outside."""
    reg = core.registration
    x, y = np.meshgrid(np.linspace(-0.1, 0.1, 201), np.linspace(-0.1, 0.1, 201))
    plane = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)  # 1 mm apart
    field = reg.distance_field(plane, 0.02, 0.003)
    rng = np.random.default_rng(0)
    q = np.c_[rng.uniform(-0.09, 0.09, (2000, 2)), rng.uniform(-0.03, 0.03, 2000)]
    d = field(q)
    truth = np.minimum(np.abs(q[:, 2]), 0.02)
    print(f"grid distance error: median {np.median(np.abs(d - truth)) * 1000:.2f}, max "
          f"{np.abs(d - truth).max() * 1000:.2f} mm")
    assert np.abs(d - truth).max() < 0.003  # one step (measured 2.50 mm at most)
    assert (field(np.array([[0.0, 0.0, 5.0], [-3.0, 0.2, 0.0]])) == 0.02).all()
    # a grid that would be too big takes a coarser step (a whole-body CT's skin): here
    # 10,000 cells, a step of 6.5 mm (measured 6.38 mm at most)
    coarse = np.abs(reg.distance_field(plane, 0.02, 0.003, max_cells=10000)(q) - truth)
    print(f"on the coarse grid: max {coarse.max() * 1000:.2f} mm")
    assert 0.003 < coarse.max() < 0.0065


def test_patch_normals_are_their_mean_planes():
    reg = core.registration
    import scan_cases as sc

    unit, _f = sc.sphere_grid(200, 100)
    ball = unit * 0.09
    centres = ball[::997]
    n = reg.patch_normals(ball, centres)
    radial = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    cos = np.abs(np.einsum("ij,ij->i", n, radial))
    print(f"patch normals against the sphere's: {np.degrees(np.arccos(cos.min())):.3f} deg "
          "at most")
    assert cos.min() > np.cos(np.radians(1.0))
