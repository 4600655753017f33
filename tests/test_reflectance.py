"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import assert_annotations_resolve, core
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


# -- issue 18: exact answers on tiny inputs, so a slip in the arithmetic shows -------------

def _centres_inside(tri_uv, resolution):
    """Truth by brute force: every texel centre, its barycentrics by a linear solve."""
    rows, cols = np.mgrid[0:resolution, 0:resolution]
    p = np.stack([(cols.ravel() + 0.5) / resolution, (rows.ravel() + 0.5) / resolution], 1)
    a = np.array([[tri_uv[0][0], tri_uv[1][0], tri_uv[2][0]],
                  [tri_uv[0][1], tri_uv[1][1], tri_uv[2][1]], [1.0, 1.0, 1.0]])
    w = np.linalg.solve(a, np.c_[p, np.ones(len(p))].T).T
    inside = (w >= -1e-9).all(axis=1)
    return rows.ravel()[inside], cols.ravel()[inside], w[inside]


@pytest.mark.parametrize("tri_uv,resolution", [
    ([(0.1, 0.2), (0.8, 0.35), (0.3, 0.9)], 20),  # counter-clockwise
    ([(0.3, 0.9), (0.8, 0.35), (0.1, 0.2)], 20),  # the same, clockwise
    ([(0.05, 0.6), (0.95, 0.1), (0.7, 0.97)], 13),
])
def test_rasterized_texels_are_the_centres_inside_with_their_barycentrics(tri_uv, resolution):
    rf = core.reflectance
    rows, cols, w = _centres_inside(tri_uv, resolution)
    tex = rf.rasterize(np.array([tri_uv], float), resolution)
    got = dict(zip(zip(tex.rows.tolist(), tex.cols.tolist()), tex.bary))
    assert set(got) == set(zip(rows.tolist(), cols.tolist())) and len(tex.rows) == len(rows)
    np.testing.assert_allclose([got[k] for k in zip(rows.tolist(), cols.tolist())], w,
                               atol=1e-12)
    assert (tex.triangle == 0).all()


def test_rasterized_texels_are_in_row_order_and_a_shared_edge_goes_to_the_first():
    rf = core.reflectance
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    tex = rf.rasterize(uv, 16)
    key = tex.rows * 16 + tex.cols
    np.testing.assert_array_equal(key, np.arange(256))  # row 0 first, columns within it
    # below the diagonal (and on it) the first triangle: 16 * 17 / 2 texels
    np.testing.assert_array_equal(tex.triangle, (tex.rows > tex.cols).astype(int))
    assert (tex.triangle == 0).sum() == 136
    # an edge-on triangle first covers nothing and shifts no one's texels
    flat = np.array([[[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]])
    tex2 = rf.rasterize(np.concatenate([flat, uv]), 16)
    np.testing.assert_array_equal(tex2.triangle, tex.triangle + 1)
    with pytest.raises(core.errors.FaceTissueError, match="covers no texel"):
        rf.rasterize(flat, 16)


def test_rasterized_texels_stay_in_the_image_when_a_triangle_runs_past_it():
    """A triangle over the layout's edges: only the texels in the image, all of those
    under it (texel centres at integers: x + y <= 7 and y <= x on an 8 x 8 image)."""
    rf = core.reflectance
    corners = [[-0.5, -0.5], [1.5, -0.5], [-0.5, 1.5]]
    for k in range(3):  # each corner first: the texels on the long edge are in each time
        left = rf.rasterize(np.array([np.roll(corners, k, axis=0)]), 8)
        assert len(left.rows) == 36 and (left.rows + left.cols <= 7).all()
    right = rf.rasterize(np.array([[[-0.5, -0.5], [1.5, -0.5], [1.5, 1.5]]]), 8)
    assert len(right.rows) == 36 and (right.rows <= right.cols).all()
    assert right.cols.max() == 7 and right.rows.max() == 7 and right.rows.min() == 0
    np.testing.assert_allclose(right.bary.sum(axis=1), 1.0)
    assert (right.bary >= 0).all() and (right.bary <= 1).all()


def test_bilinear_wraps_as_a_texture_repeats():
    """At uv (0, 0) the four corner texels weigh a quarter each; at (1, 0.5) the first and
    last column's middles' mean (a 4 x 3 image)."""
    rf = core.reflectance
    image = np.array([[1.0, 2.0, 4.0], [8.0, 16.0, 32.0], [64.0, 128.0, 256.0],
                      [512.0, 1024.0, 2048.0]])[..., None]
    got = rf.bilinear(image, np.array([[0.0, 0.0], [1.0, 0.625], [0.5, 1.0]]))[:, 0]
    np.testing.assert_allclose(got, [(1 + 4 + 512 + 2048) / 4, (256 + 64) / 2, (2 + 1024) / 2],
                               rtol=1e-12)


def test_dilation_grows_the_margin_by_its_texels_and_takes_the_nearest_colour():
    """One filled texel: the texels within 8 (Euclidean, 197 lattice points of the disc of
    radius 8, its rim included) take its colour; a second one's side takes the second's."""
    rf = core.reflectance
    image = np.zeros((41, 41, 3))
    filled = np.zeros((41, 41), bool)
    image[20, 20], filled[20, 20] = (0.25, 0.5, 0.75), True
    out = rf.dilate(image, filled)
    grown = out[..., 0] > 0
    assert grown.sum() == 197 and grown[20, 28] and grown[12, 20] and not grown[20, 29]
    np.testing.assert_array_equal(out[grown], np.tile([0.25, 0.5, 0.75], (197, 1)))
    assert rf.dilate(image, filled, margin=1)[..., 0].astype(bool).sum() == 5
    image[20, 30], filled[20, 30] = (1.0, 1.0, 1.0), True
    two = rf.dilate(image, filled, margin=3)
    assert two[20, 22, 0] == 0.25 and two[20, 27, 0] == 1.0 and two[20, 25, 0] == 0.0
    # nothing to grow into, or nothing to grow from: as it was
    noise = np.random.default_rng(0).random((41, 41, 3))
    for mask in (np.ones((41, 41), bool), np.zeros((41, 41), bool)):
        np.testing.assert_array_equal(rf.dilate(noise, mask), noise)


def _degenerate_uv():
    return np.array([[[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]]), np.zeros((1, 3, 3))


@pytest.mark.parametrize("resolution,match", [
    (7, "resolution 7"), (8, "covers no texel"), (16384, "covers no texel"),
    (16385, "resolution 16385"),
])
def test_bake_takes_8_to_16384_texels(resolution, match):
    rf = core.reflectance
    uv, corners = _degenerate_uv()
    with pytest.raises(core.errors.FaceTissueError, match=match):
        core.progress.run(rf.bake(corners, uv, lambda p: np.zeros((len(p), 3)), resolution))


def _square_layout(lo=0.0, hi=1.0):
    uv = np.array([[[lo, lo], [hi, lo], [hi, hi]], [[lo, lo], [hi, hi], [lo, hi]]], float)
    return uv, np.concatenate([uv, np.zeros((2, 3, 1))], axis=2)


def test_bake_reports_each_chunk_as_its_share_of_the_texels():
    rf = core.reflectance
    uv, corners = _square_layout()
    step = rf.bake(corners, uv, lambda p: np.full((len(p), 3), 0.5), 16, chunk=100)
    fractions = []
    try:
        while True:
            fractions.append(next(step).fraction)
    except StopIteration:
        pass
    stops = [100, 200, 256]
    np.testing.assert_allclose(fractions, [0.0, *(0.05 + 0.9 * s / 256 for s in stops), 1.0],
                               rtol=1e-12)
    # the default chunk is 200,000 texels: a 512 x 512 image takes two
    calls = []
    step = rf.bake(corners, uv, lambda p: calls.append(len(p)) or np.zeros((len(p), 3)), 512)
    assert len(list(_progress(step))) == 4 and calls == [200_000, 512 * 512 - 200_000]


def _progress(step):
    try:
        while True:
            yield next(step)
    except StopIteration:
        return


def test_bake_colours_each_texel_at_its_point_and_clips_to_0_1():
    """The colour is a function of the texel's point on the face (here its x and y): an
    exact ramp; values beyond 0..1 are clipped and alpha is 1."""
    rf = core.reflectance
    uv, corners = _square_layout()
    corners = corners * [2.0, 3.0, 1.0] + [-0.5, 0.25, 0.0]  # the face: another square

    def colour(p):
        return np.stack([p[:, 0], p[:, 1], p[:, 0] * 4 - 1], axis=1)

    image = core.progress.run(rf.bake(corners, uv, colour, 8))
    rows, cols = np.mgrid[0:8, 0:8]
    x, y = (cols + 0.5) / 8 * 2.0 - 0.5, (rows + 0.5) / 8 * 3.0 + 0.25
    np.testing.assert_allclose(image[..., 0], np.clip(x, 0, 1), atol=1e-12)
    np.testing.assert_allclose(image[..., 1], np.clip(y, 0, 1), atol=1e-12)
    np.testing.assert_allclose(image[..., 2], np.clip(x * 4 - 1, 0, 1), atol=1e-12)
    np.testing.assert_array_equal(image[..., 3], 1.0)
    assert image.shape == (8, 8, 4)  # RGBA


def test_bake_grows_a_margin_of_8_texels_and_fills_what_the_gate_left():
    """A layout of the middle 8 x 8 texels of 32: coloured, its 8 texels of margin too,
    the rest black. A sampler that gives NaN for half of it (a gated one): every texel
    takes its nearest coloured one's colour."""
    rf = core.reflectance
    uv, corners = _square_layout(12 / 32, 20 / 32)
    image = core.progress.run(rf.bake(corners, uv, lambda p: np.full((len(p), 3), 0.5), 32))
    rows, cols = np.mgrid[0:32, 0:32]
    dr = np.maximum(np.maximum(12 - rows, rows - 19), 0)
    dc = np.maximum(np.maximum(12 - cols, cols - 19), 0)
    expect = np.where(np.hypot(dr, dc) <= 8, 0.5, 0.0)
    np.testing.assert_array_equal(image[..., 0], expect)
    np.testing.assert_array_equal(image[..., 3], 1.0)

    def gated(p):
        out = np.full((len(p), 3), 0.25)
        out[:, 1] = p[:, 0] * 0 + 0.75
        out[p[:, 0] > 0.5] = np.nan
        return out

    half = core.progress.run(rf.bake(corners, uv, gated, 32))
    np.testing.assert_array_equal(half[..., 0], 0.25)
    np.testing.assert_array_equal(half[..., 1], 0.75)
    with pytest.raises(core.errors.FaceTissueError, match="nowhere near"):
        core.progress.run(rf.bake(corners, uv, lambda p: np.full((len(p), 3), np.nan), 32))


def _two_triangle_scan():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) * 0.01
    t = np.array([[0, 1, 2], [0, 2, 3]])
    return v, t


def test_scan_colours_come_from_the_texture_then_the_corners_then_the_vertices():
    rf = core.reflectance
    _v, t = _two_triangle_scan()
    tex = np.full((2, 2, 3), 0.2)
    uv = np.full((2, 3, 2), 0.5)
    vertex = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    corner = np.array([[[1, 1, 1]] * 3, [[0.3, 0.6, 0.9]] * 3], float)
    bary = np.array([[0.5, 0.25, 0.25], [0.2, 0.3, 0.5]])
    tri = np.array([0, 1])
    # material 0 textured, material 1 not: the second point's colour from elsewhere
    both = rf.ScanColours(t, uv, np.array([0, 1]), [tex, None], vertex, corner)
    np.testing.assert_allclose(both.at(tri, bary), [[0.2] * 3, [0.3, 0.6, 0.9]])
    verts = rf.ScanColours(t, uv, np.array([0, 1]), [tex, None], vertex_colours=vertex)
    np.testing.assert_allclose(verts.at(tri, bary), [[0.2] * 3, [0.0, 0.3, 0.5]])
    grey = rf.ScanColours(t, uv, np.array([0, 1]), [tex, None])
    np.testing.assert_allclose(grey.at(tri, bary), [[0.2] * 3, [0.5] * 3])
    # no material indices: every triangle the first material's
    one = rf.ScanColours(t, uv, None, [tex], vertex_colours=vertex)
    np.testing.assert_allclose(one.at(tri, bary), [[0.2] * 3] * 2)
    # a texture with alpha: its colour only
    rgba = np.concatenate([tex, np.full((2, 2, 1), 0.9)], axis=2)
    np.testing.assert_allclose(rf.ScanColours(t, uv, None, [rgba]).at(tri, bary), [[0.2] * 3] * 2)
    # corners alone, vertices alone
    np.testing.assert_allclose(rf.ScanColours(t, corner_colours=corner).at(tri, bary),
                               [[1, 1, 1], [0.3, 0.6, 0.9]])
    np.testing.assert_allclose(rf.ScanColours(t, vertex_colours=vertex).at(tri, bary),
                               [[0.25, 0.25, 0.0], [0.0, 0.3, 0.5]])


@pytest.mark.parametrize("kind,ok", [
    ("texture", True), ("vertex", True), ("corner", True), ("no texture image", False),
    ("textures without uv", False), ("nothing", False),
])
def test_a_scan_without_any_colour_is_refused(kind, ok):
    rf = core.reflectance
    _v, t = _two_triangle_scan()
    uv, tex = np.zeros((2, 3, 2)), np.zeros((2, 2, 3))
    colours = {"texture": rf.ScanColours(t, uv, textures=[None, tex]),
               "vertex": rf.ScanColours(t, vertex_colours=np.zeros((4, 3))),
               "corner": rf.ScanColours(t, corner_colours=np.zeros((2, 3, 3))),
               "no texture image": rf.ScanColours(t, uv, textures=[None]),
               "textures without uv": rf.ScanColours(t, textures=[tex]),
               "nothing": rf.ScanColours(t)}[kind]
    if ok:
        colours.check("scan.obj")
    else:
        with pytest.raises(core.errors.FaceTissueError, match="scan.obj has no colour"):
            colours.check("scan.obj")


def test_samplers_take_the_closest_scan_points_colour_and_the_gate_cuts_at_2_mm():
    rf = core.reflectance
    v, t = _two_triangle_scan()
    vertex = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    colours = rf.ScanColours(t, vertex_colours=vertex)
    # over the scan's (0.25, 0.5) and (0.75, 0.25) cm points 1.9 and 2.1 mm up, 1.9 mm
    # down, and over (0.25, 0.75) 2.5 mm up
    points = np.array([[0.0025, 0.005, 0.0019], [0.0075, 0.0025, 0.0021],
                       [0.0075, 0.0025, -0.0019], [0.0025, 0.0075, 0.0025]])
    expect = np.array([_bary_colour(vertex, xy) for xy in ([0.25, 0.5], [0.75, 0.25],
                                                           [0.75, 0.25], [0.25, 0.75])])
    np.testing.assert_allclose(rf.scan_sampler(v, colours)(points), expect, atol=1e-12)
    gated = rf.gated_sampler(v, colours)(points)
    np.testing.assert_allclose(gated[[0, 2]], expect[[0, 2]], atol=1e-12)
    assert np.isnan(gated[[1, 3]]).all()  # 2.1 and 2.5 mm up
    wide = rf.gated_sampler(v, colours, gate=0.003)(points)
    np.testing.assert_allclose(wide, expect, atol=1e-12)


def _bary_colour(vertex, xy):
    """Colour at the scan square's point (x, y) (cm), linear over the triangle under it
    (0, 1, 2 below the diagonal, 0, 2, 3 above), by hand."""
    x, y = xy
    if y <= x:
        w = [1 - x, x - y, y]
        return w[0] * vertex[0] + w[1] * vertex[1] + w[2] * vertex[2]
    w = [1 - y, x, y - x]
    return w[0] * vertex[0] + w[1] * vertex[2] + w[2] * vertex[3]


def test_coverage_unit_or_not_normals_and_the_gate_itself():
    """Face normals of any length count by their direction; a vertex exactly 2 mm over the
    scan is within the gate."""
    rf = core.reflectance
    v, t = _two_triangle_scan()
    points = np.array([[0.005, 0.004, 0.002], [0.005, 0.004, 0.001], [0.005, 0.004, 0.001]])
    tilt = np.radians(55.0)
    normals = np.array([[0, 0, 3.0], [0, 0, -0.2], [np.sin(tilt) * 5, 0, np.cos(tilt) * 5]])
    np.testing.assert_array_equal(rf.coverage(points, normals, v, t), [1, 1, 1])
    np.testing.assert_array_equal(rf.coverage(points, normals, v, t, max_angle=np.radians(50)),
                                  [1, 1, 0])
    np.testing.assert_array_equal(rf.coverage(points, normals, v, t, gate=0.0015), [0, 1, 1])


def test_the_annotations_resolve():
    """Every annotation of the module names a type (a slip in one, ``|`` for ``&``, breaks
    the tools that read them)."""
    assert_annotations_resolve(core.reflectance)


def test_the_limits_themselves_count_as_within():
    """A point exactly 2 mm over the scan takes its colour; a face normal exactly at the
    largest angle is facing (cos 0.8, binary-exact)."""
    rf = core.reflectance
    v, t = _two_triangle_scan()
    colours = rf.ScanColours(t, vertex_colours=np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0],
                                                         [0, 1, 0]], float))
    got = rf.gated_sampler(v, colours)(np.array([[0.005, 0.004, 0.002]]))
    assert np.isfinite(got).all()
    points = np.array([[0.005, 0.004, 0.001]])
    cover = rf.coverage(points, np.array([[0.0, 0.6, 0.8]]), v, t, max_angle=np.arccos(0.8))
    np.testing.assert_array_equal(cover, [1])
