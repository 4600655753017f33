"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import core
from shapes import grid


def test_rasterized_texels_cover_the_layout_once():
    rf = core.reflectance
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    tex = rf.rasterize(uv, 16)
    assert len(tex.rows) == 256 and len(np.unique(tex.rows * 16 + tex.cols)) == 256
    np.testing.assert_allclose(tex.bary.sum(axis=1), 1.0)
    half = rf.rasterize(uv[:1], 16)
    assert 120 <= len(half.rows) <= 136
    ramp = np.linspace(0, 1, 8)[None, :, None] * np.ones((8, 1, 3))
    uvs = np.array([[0.5 / 8, 0.5], [3.5 / 8, 0.5], [4.25 / 8, 0.2]])
    np.testing.assert_allclose(rf.bilinear(ramp, uvs)[:, 0], [0.0, 3 / 7, 3.75 / 7], atol=1e-12)


@pytest.mark.bpy
def test_baked_colour_is_the_scans_colour_under_each_texel():
    rf = core.reflectance
    # The face: a square at z = 1 mm over a scan square at z = 0 with a colour ramp.
    x, y, t = grid(11, 11, 0.0, 0.1, 0.0, 0.1)
    face = np.stack([x, y, np.full_like(x, 0.001)], axis=1)
    uv_face = np.stack([x, y], axis=1) / 0.1
    sx, sy, st = grid(31, 31, -0.01, 0.11, -0.01, 0.11)
    scan = np.stack([sx, sy, np.zeros_like(sx)], axis=1)
    colour = np.stack([(sx + 0.01) / 0.12, (sy + 0.01) / 0.12, np.full_like(sx, 0.5)], axis=1)
    sampler = rf.scan_sampler(scan, rf.ScanColours(st, vertex_colours=colour))
    image = core.progress.run(rf.bake(face[t], uv_face[t], sampler, 64))
    rows, cols = np.mgrid[0:64, 0:64]
    expect = np.stack([((cols + 0.5) / 64 * 0.1 + 0.01) / 0.12,
                       ((rows + 0.5) / 64 * 0.1 + 0.01) / 0.12], axis=2)
    np.testing.assert_allclose(image[..., :2], expect, atol=2e-3)
    assert core.colour.delta_e(np.array([[0.5, 0.5, 0.5]]), np.array([[0.5, 0.5, 0.5]]))[0] == 0.0
    assert core.colour.delta_e(np.array([[1.0, 1.0, 1.0]]), np.array([[0.0, 0.0, 0.0]]))[0] \
        == pytest.approx(100.0, abs=0.01)
    with pytest.raises(core.errors.FaceTissueError, match="no colour"):
        rf.ScanColours(st).check("scan")


def test_coverage_is_gated_by_distance_and_by_facing():
    """Issue 19: a scan plane with a square hole; the face 0.5 mm off it. Covered (1)
    where the scan is within 2 mm and parallel, 0 in the hole, off it, or crossing it."""
    rf = core.reflectance
    n = 41
    xs = np.linspace(-0.02, 0.02, n)
    x, y = np.meshgrid(xs, xs)
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)])
    centre = v[tris].mean(axis=1)
    scan_t = tris[~(np.abs(centre[:, :2]) < 0.005).all(axis=1)]  # a 10 mm hole
    face = np.array([[0.012, 0.0, 0.0005], [0.0, 0.0, 0.0005],  # over the scan, the hole
                     [0.012, 0.0, 0.004],  # 4 mm off
                     [-0.012, 0.0, 0.0005]])
    normals = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [1.0, 0, 0]])  # last crosses
    got = rf.coverage(face, normals, v, scan_t)
    np.testing.assert_array_equal(got, [1, 0, 0, 0])
    assert got.dtype == np.float32


def test_bilinear_reads_rows_by_v_and_columns_by_u():
    """A 3 x 5 image whose every texel differs: at texel centres the texel itself, half
    way between two the mean (rows are v, columns u; row 0 is v = 0)."""
    rf = core.reflectance
    h, w = 3, 5
    image = (np.arange(h * w, dtype=float).reshape(h, w, 1) ** 1.5) * np.ones((1, 1, 2))
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    uv = np.stack([(cols.ravel() + 0.5) / w, (rows.ravel() + 0.5) / h], 1)
    np.testing.assert_allclose(rf.bilinear(image, uv), image.reshape(-1, 2), atol=1e-12)
    between = rf.bilinear(image, np.array([[2.0 / w, 1.5 / h], [1.5 / w, 1.0 / h]]))
    np.testing.assert_allclose(between[:, 0], [(image[1, 1, 0] + image[1, 2, 0]) / 2,
                                               (image[0, 1, 0] + image[1, 1, 0]) / 2])


def test_bake_reports_its_progress_from_0_to_1_in_order():
    rf = core.reflectance
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    corners = np.concatenate([uv, np.zeros((2, 3, 1))], axis=2)
    step = rf.bake(corners, uv, lambda p: np.full((len(p), 3), 0.5), 32, chunk=100)
    fractions = []
    try:
        while True:
            fractions.append(next(step).fraction)
    except StopIteration as done:
        image = done.value
    # laying out, one per chunk of 100 texels, the fill
    assert len(fractions) == 2 + -(-1024 // 100) and fractions == sorted(fractions)
    assert fractions[0] == 0.0 and 0.9 < fractions[-1] <= 1.0
    np.testing.assert_allclose(image[..., :3], 0.5)


def test_coverage_is_the_scan_near_and_facing_the_same_way():
    """A scan square at z = 0.1 m (facing +z or -z: the winding does not matter); face
    points 1 mm over it with normals 0, 50 and 70 degrees from its own, and 3 mm over."""
    rf = core.reflectance
    scan = np.array([[-0.1, -0.1, 0.1], [0.1, -0.1, 0.1], [0.1, 0.1, 0.1], [-0.1, 0.1, 0.1]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    points = np.array([[0.01, 0.02, 0.101]] * 3 + [[0.0, 0.0, 0.103]])
    tilt = np.radians([0.0, 50.0, 70.0, 0.0])
    normals = np.stack([np.sin(tilt), np.zeros(4), np.cos(tilt)], 1)
    for t in (tris, tris[:, ::-1]):
        np.testing.assert_array_equal(rf.coverage(points, normals, scan, t), [1, 1, 0, 0])
