"""The skull's cylindrical height map and the exo-surface built from it (core only so far)."""

import numpy as np
import pytest
from conftest import core


@pytest.fixture(scope="module")
def skull(phantom_import):
    return phantom_import.bone.vertices.astype(np.float64), phantom_import.bone.faces


# -- small cases by hand --------------------------------------------------------------------------

def test_frame_geometry_by_hand():
    hm = core.heightmap
    full = hm.CylinderFrame((1.0, 2.0), (0.0, 2 * np.pi), (0.1, 0.5), (5, 8))
    assert full.full_circle and full.d_theta == pytest.approx(np.pi / 4, rel=1e-15)
    assert full.d_z == pytest.approx(0.1, rel=1e-12)
    np.testing.assert_allclose(full.thetas(), np.arange(8) * np.pi / 4, atol=1e-15)
    np.testing.assert_allclose(full.heights(), [0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-15)
    part = hm.CylinderFrame((0.0, 0.0), (0.3, 1.9), (0.0, 1.0), (1, 5))
    assert not part.full_circle and part.d_theta == pytest.approx(0.4, rel=1e-12)
    assert part.d_z == 1.0  # one row: no span to divide
    np.testing.assert_allclose(part.thetas(), [0.3, 0.7, 1.1, 1.5, 1.9], atol=1e-15)
    assert not hm.CylinderFrame((0, 0), (0.0, 2 * np.pi - 1e-6), (0, 1), (2, 8)).full_circle
    assert hm.CylinderFrame((0, 0), (1.0, 1.0 + 2 * np.pi), (0, 1), (2, 8)).full_circle
    one = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.0, 1.0), (2, 1))
    assert one.d_theta == pytest.approx(2 * np.pi)
    # theta 0 looks toward -Y, pi / 2 toward +X; radius 3 around (1, 2)
    pts = full.points(np.full((5, 8), 3.0))
    np.testing.assert_allclose(pts[0, 0], [1.0, -1.0, 0.1], atol=1e-15)
    np.testing.assert_allclose(pts[2, 2], [4.0, 2.0, 0.3], atol=1e-15)
    np.testing.assert_allclose(pts[4, 4], [1.0, 5.0, 0.5], atol=1e-15)
    np.testing.assert_allclose(hm.theta_of(np.array([0.0, 1, 0, -1, -1e-9]),
                                           np.array([-1.0, 0, 1, 0, -1])),
                               [0, np.pi / 2, np.pi, 3 * np.pi / 2, 2 * np.pi - 1e-9],
                               atol=1e-15)
    assert hm.TWO_PI == 2 * np.pi


def test_a_frame_needs_cells_and_height():
    hm = core.heightmap
    box = np.array([[0.0, 0, 0], [1, 1, 1]])
    hm.frame_for(box, 8, 2)
    for cells in ((7, 2), (8, 1)):
        with pytest.raises(core.errors.FaceTissueError, match="at least 8 x 2 cells"):
            hm.frame_for(box, *cells)
    with pytest.raises(core.errors.FaceTissueError, match="flat"):
        hm.frame_for(np.array([[0.0, 0, 1], [1, 1, 1]]), 8, 2)
    frame = hm.frame_for(box, 16, 4, center=(0.25, 0.5), heights=(0.2, 0.7))
    assert frame.center == (0.25, 0.5) and frame.shape == (4, 16)
    assert frame.z_range == pytest.approx((0.2 + 0.5e-4, 0.7 - 0.5e-4), abs=1e-15)
    assert frame.theta_range == (0.0, 2 * np.pi)


def rings(levels):
    """Rings of 8 points (radius r at height z) for ``(z, r)`` pairs."""
    t = np.arange(8) * np.pi / 4
    return np.concatenate([np.c_[r * np.cos(t), r * np.sin(t), np.full(8, z)] for z, r in levels])


@pytest.mark.parametrize("neck, shoulders, cut", [
    (0.04, 0.2, True), (0.04, 0.085, True),  # the neck 0.4 of the head, shoulders 0.85
    (0.05, 0.2, False),  # a neck half the head's width is no neck
    (0.04, 0.075, False)])  # shoulders 0.75 of the head's width are no shoulders
def test_the_skull_stops_at_a_neck_with_shoulders_below(neck, shoulders, cut):
    """Rings every 1.1 mm: the head (radius 0.1) above z = 0.2, the neck below, the
    shoulders below z = 0.1. The top 0.3993; 5 mm bins down from it: bin 40,
    (0.1943, 0.1993], the first all neck."""
    z = 0.0011 * np.arange(364)
    r = np.where(z > 0.2, 0.1, np.where(z > 0.1, neck, shoulders))
    heights = core.heightmap.skull_heights(rings(zip(z, r)))
    assert heights == pytest.approx((0.1993 if cut else 0.0, 0.3993), abs=1e-12)


def test_contours_cut_each_row_once_by_hand():
    """The triangle (0 0 0) (1 0 1) (0 1 2) at rows z = 0.25 .. 1.75: the long edge gives
    (0, z / 2), the lower edge (z, 0), the upper one (2 - z, z - 1)."""
    hm = core.heightmap
    v = np.array([[0.0, 0, 0], [1, 0, 1], [0, 1, 2]])
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.25, 1.75), (4, 8))
    for faces in (np.array([[0, 1, 2]]), np.array([[2, 0, 1]])):
        seg, row = hm.contours(v, faces, frame)
        np.testing.assert_array_equal(row, [0, 1, 2, 3])
        np.testing.assert_allclose(seg, [[[0, 0.125], [0.25, 0]], [[0, 0.375], [0.75, 0]],
                                         [[0, 0.625], [0.75, 0.25]],
                                         [[0, 0.875], [0.25, 0.75]]], atol=1e-15)
    # half open: a row on the lowest corner counts, one on the highest does not
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.0, 2.0), (3, 8))
    seg, row = hm.contours(v, np.array([[0, 1, 2]]), frame)
    np.testing.assert_array_equal(row, [0, 1])
    np.testing.assert_allclose(seg[1], [[0, 0.5], [1, 0]], atol=1e-15)
    # in blocks of one triangle: the same, the second triangle's after the first's
    two = np.array([[0, 1, 2], [0, 1, 2]])
    seg2, row2 = hm.contours(v, two, frame, block_triangles=1)
    np.testing.assert_array_equal(row2, [0, 1, 0, 1])
    np.testing.assert_allclose(seg2, np.concatenate([seg, seg]), atol=1e-15)
    # one row only cuts it: that one segment
    one = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.5, 5.5), (3, 8))
    seg, row = hm.contours(v, np.array([[0, 1, 2]]), one)
    np.testing.assert_array_equal(row, [0])
    np.testing.assert_allclose(seg, [[[0, 0.25], [0.5, 0]]], atol=1e-15)
    above = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (3.0, 4.0), (3, 8))
    seg, row = hm.contours(v, np.array([[0, 1, 2]]), above)
    assert seg.shape == (0, 2, 2) and row.shape == (0,)
    with pytest.raises(core.errors.FaceTissueError, match="no faces"):
        hm.contours(v, np.zeros((0, 3), np.int64), frame)
    owner, value = hm._spans(np.array([2, 5, 3, 0]), np.array([4, 4, 3, 1]))
    np.testing.assert_array_equal(owner, [0, 0, 0, 2, 3, 3])
    np.testing.assert_array_equal(value, [2, 3, 4, 3, 0, 1])


def wall_quads(ys, half=0.01, z=(0.0, 0.1)):
    """Upright squares x in [-half, half] at y = each of ``ys``, as triangles."""
    v, t = [], []
    for y in ys:
        k = len(v)
        v += [[-half, y, z[0]], [half, y, z[0]], [half, y, z[1]], [-half, y, z[1]]]
        t += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return np.array(v), np.array(t)


def test_a_flat_wall_in_front_is_met_at_r_over_cos_theta():
    """Two squares facing the axis at y = -50 and -80 mm (20 mm wide): the columns within
    the outer one's angle meet it first, at 80 mm / cos theta, across the seam; those
    within the inner one's only, it (50 mm / cos theta); the others nothing. The same
    from an axis moved 5 mm along x."""
    hm = core.heightmap
    v, t = wall_quads([-0.05, -0.08])
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.01, 0.09), (3, 64))
    radius = hm.radial_map(v, t, frame).astype(np.float64)
    theta = np.where(frame.thetas() > np.pi, frame.thetas() - 2 * np.pi, frame.thetas())
    def expected(shift):
        front = np.cos(theta) > 0
        want = np.zeros_like(theta)
        for y in (0.05, 0.08):  # the outer one wins where both are met
            inside = front & (np.abs(y * np.tan(theta) + shift) < 0.01)
            want[inside] = y / np.cos(theta[inside])
        return want

    want = expected(0.0)
    assert (want > 0.07).sum() == 3 and (want > 0).sum() == 5  # columns 62 to 2
    np.testing.assert_allclose(radius, np.tile(want, (3, 1)), atol=1e-7)
    moved = hm.CylinderFrame((0.005, 0.0), (0.0, 2 * np.pi), (0.01, 0.09), (3, 64))
    radius = hm.radial_map(v, t, moved).astype(np.float64)
    np.testing.assert_allclose(radius[1], expected(0.005), atol=1e-7)
    # the axis behind the squares (y = -100 mm): they lie toward +Y (theta pi), the one
    # at -50 mm met first from outside there; nothing toward -Y
    behind = hm.CylinderFrame((0.0, -0.1), (0.0, 2 * np.pi), (0.01, 0.09), (3, 64))
    radius = hm.radial_map(v, t, behind)
    assert radius[1, 32] == pytest.approx(0.05, abs=1e-7) and not radius[:, :16].any()


def map_frame(rows=64, cols=128, full=True):
    span = (0.0, 2 * np.pi) if full else (0.0, np.pi)
    return core.heightmap.CylinderFrame((0.0, 0.0), span, (0.0, 0.002 * (rows - 1)),
                                        (rows, cols))


def test_cavities_deeper_than_4_mm_and_holes_are_marked_and_grown_by_their_rims():
    """An 80 mm cylinder (cells 3.9 mm by 2 mm) with 5 x 5 cell pits 10, 6 and 2 mm deep
    and one cell with no hit: the first two and the hole marked, grown by the 3 mm rim
    (two cells); the 2 mm pit is no cavity. A pit at column 0 wraps to 126 and 127."""
    from scipy import ndimage

    hm = core.heightmap
    frame = map_frame()
    radius = np.full(frame.shape, 0.08)
    pits = np.zeros(frame.shape, bool)
    for (r, c), depth in (((10, 30), 0.01), ((30, 60), 0.006), ((50, 90), 0.002),
                          ((30, 0), 0.01)):
        radius[r:r + 5, c:c + 5] -= depth
        pits[r:r + 5, c:c + 5] = depth > 0.004
    radius[50, 20] = 0.0
    pits[50, 20] = True
    bad = hm.suggest_bad_cells(radius, frame)
    wrapped = np.tile(pits, 3)
    want = ndimage.binary_dilation(wrapped, np.ones((3, 3), bool), iterations=2)[:, 128:256]
    assert want[30:35, 126:128].all()
    np.testing.assert_array_equal(bad, want)
    # the holes alone, grown over their 3 mm rims
    rims = hm.hole_rims(radius, frame)
    hole = np.zeros(frame.shape, bool)
    hole[48:53, 18:23] = True
    np.testing.assert_array_equal(rims, hole)
    # 6 mm of rim: three cells
    hole[47:54, 17:24] = True
    np.testing.assert_array_equal(hm.grown(radius <= 0, radius, frame, 0.006), hole)
    # on half a circle nothing wraps: the pit at column 0 grows to column 2 only
    half = map_frame(full=False)
    bad = hm.grown(pits, radius, half, 0.003)
    assert not bad[:, 120:].any() and bad[28:37, 0:7].all() and not bad[28:37, 7].any()


def test_cells_are_sized_by_the_radius_of_the_cells_hit():
    """Most of the map without a hit (rows 0..39 of 64): the cell width is still taken at
    the median radius of the cells hit (80 mm: 3.9 by 2 mm cells), so the 3 mm rim is two
    cells, as is the 30 mm disc's reach."""
    from scipy import ndimage

    hm = core.heightmap
    frame = map_frame()
    radius = np.full(frame.shape, 0.08)
    radius[:40] = 0.0
    rims = hm.hole_rims(radius, frame)
    want = ndimage.binary_dilation(radius <= 0, np.ones((3, 3), bool), iterations=2)
    np.testing.assert_array_equal(rims, want)
    assert rims[41].all() and not rims[42].any()
    assert hm.hole_rims(np.zeros(frame.shape), frame).all()  # no hit at all: all holes
    bad = hm.suggest_bad_cells(radius, frame)
    assert bad[:42].all() and not bad[42:].any()


def test_a_cavity_is_what_a_30_mm_disc_cannot_reach_into():
    """Pits 10 mm deep on the 80 mm cylinder (cells 3.9 by 2 mm; the 30 mm disc 8 columns
    by 15 rows): 10 mm by 78 mm and 60 by 20 mm are too narrow for it, every cell marked;
    in one 40 by 47 mm it fits, and the middle is skin-deep bone, not a cavity (its
    corners, out of the disc's reach, are)."""
    hm = core.heightmap
    frame = map_frame()
    radius = np.full(frame.shape, 0.08)
    pits = {"low": (slice(4, 9), slice(10, 30)), "tall": (slice(20, 50), slice(40, 45)),
            "wide": (slice(30, 50), slice(70, 82))}
    for rows, cols in pits.values():
        radius[rows, cols] -= 0.01
    bad = hm.suggest_bad_cells(radius, frame)
    assert bad[pits["low"]].all() and bad[pits["tall"]].all()
    assert not bad[38:42, 74:78].any() and bad[30, 70] and bad[49, 81]
    assert not bad[:, 90:].any() and not bad[56:, :].any()


def test_the_least_shadowed_axis_is_the_circles_centre():
    """A round tube (radius 80 mm, z 0..0.1) and a small flat triangle off to x = 130 mm
    at z = 0.5: within the tube's heights the box is the tube's, its centre seen
    square-on; over the whole mesh the candidates (5 x 5 within 15% of the box's half
    size) lie right of the tube's centre, and the nearest to it wins."""
    hm = core.heightmap
    t = np.arange(180) * 2 * np.pi / 180
    ring = np.c_[0.08 * np.sin(t), -0.08 * np.cos(t)]
    v = np.concatenate([np.c_[ring, np.zeros(180)], np.c_[ring, np.full(180, 0.1)],
                        [[0.12, 0.0, 0.5], [0.13, 0.0, 0.5], [0.12, 0.01, 0.5]]])
    k = np.arange(180)
    n = (k + 1) % 180
    tris = np.concatenate([np.stack([k, n, 180 + n], 1), np.stack([k, 180 + n, 180 + k], 1),
                           [[360, 361, 362]]])
    assert hm.least_shadowed_center(v, tris, heights=(0.0, 0.1)) == \
        pytest.approx((0.0, 0.0), abs=1e-12)
    lo, hi = -0.08, 0.13
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    assert hm.least_shadowed_center(v, tris) == pytest.approx((mid - 0.15 * half, 0.0),
                                                              abs=1e-12)


def test_cylinder_uv_moves_a_polygon_across_the_seam_past_1():
    hm = core.heightmap
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.02, 0.12), (5, 36))
    theta = np.radians([350.0, 10.0, 10.0, 100.0, 120.0])
    z = np.array([0.02, 0.02, 0.12, 0.07, 0.07])
    points = np.c_[np.sin(theta), -np.cos(theta), z]
    uv = hm.cylinder_uv(points, np.array([0, 0, 0, 1, 1]), frame)
    np.testing.assert_allclose(uv[:, 0], [350 / 360 + 1 / 72, 10 / 360 + 1 / 72 + 1.0,
                                          10 / 360 + 1 / 72 + 1.0, 100 / 360 + 1 / 72,
                                          120 / 360 + 1 / 72], atol=1e-12)
    np.testing.assert_allclose(uv[:, 1], [0.1, 0.1, 0.9, 0.5, 0.5], atol=1e-12)
    assert hm.cylinder_uv(points[:0], np.zeros(0, np.int64), frame).shape == (0, 2)


def test_slicing_equals_one_ray_cast_per_cell(skull):
    """The sliced map is what BVHTree.ray_cast from outside toward the axis gives."""
    import bpy  # noqa: F401  (mathutils comes with it)
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    v, f = skull
    hm = core.heightmap
    frame = hm.frame_for(v, 64, 48, (0.0, 0.0))
    radius = hm.radial_map(v, f, frame)
    tree = BVHTree.FromPolygons(v.tolist(), f.tolist())
    ref = np.zeros(frame.shape)
    far = 0.5
    for i, z in enumerate(frame.heights()):
        for j, t in enumerate(frame.thetas()):
            d = Vector((np.sin(t), -np.cos(t), 0.0))
            hit = tree.ray_cast(Vector((0.0, 0.0, z)) + d * far, -d, far)
            if hit[0] is not None:
                ref[i, j] = far - hit[3]
    assert np.array_equal(ref > 0, radius > 0)
    np.testing.assert_allclose(radius, ref, atol=1e-6)
    assert 0 < (radius == 0).sum() < 0.2 * radius.size  # the orbits and nose: no hit


def test_theta_starts_at_the_face_and_turns_toward_patient_left(skull, phantom):
    v, f = skull
    hm = core.heightmap
    frame = hm.frame_for(v, 360, 64, (0.0, 0.0))
    r = hm.radial_map(v, f, frame)
    row = np.argmin(np.abs(frame.heights() - phantom.marker_centre[2] / 1000))
    col_left = 90  # theta = 90 degrees: +X, the patient's left, where the bump is
    assert r[row, col_left] > r[row, 270] + 0.004
    front = frame.points(r)[row, 0]
    assert front[1] < -0.06 and abs(front[0]) < 1e-3  # column 0 looks at the face (-Y)




@pytest.mark.parametrize("rows, cols", [(3, 3), (5, 5), (6, 9), (7, 4), (30, 61), (31, 60)])
def test_grey_closing_by_runs_is_scipys_to_the_last_bit(rows, cols):
    from scipy import ndimage

    yy, xx = np.ogrid[-1:1:rows * 1j, -1:1:cols * 1j]
    disc = (yy ** 2 + xx ** 2) <= 1.0
    rng = np.random.default_rng(rows * 100 + cols)
    for shape in [(40, 50), (90, 230)]:
        image = rng.normal(size=shape).round(3)  # ties too
        ours = core.heightmap.grey_closing(image, disc)
        assert np.array_equal(ours, ndimage.grey_closing(image, footprint=disc))
    with pytest.raises(ValueError, match="one run"):
        core.heightmap.grey_closing(image, np.array([[1, 0, 1], [1, 1, 1], [1, 1, 1]], bool))


def test_a_frame_by_default_is_centred_on_the_box_and_cuts_its_first_and_last_rows():
    """An off-centre box (x 10..30 mm, y -50..-10 mm, z 5..105 mm): the axis through the
    middle of its footprint, and the first and last rows a hair inside its ends, so
    both cut the mesh (rows on the ends would meet it edge-on)."""
    hm = core.heightmap
    box = np.array([[x, y, z] for x in (0.01, 0.03) for y in (-0.05, -0.01)
                    for z in (0.005, 0.105)])
    frame = hm.frame_for(box, 64, 11)
    assert frame.center == pytest.approx((0.02, -0.03), abs=1e-15)
    (z0, z1), pad = frame.z_range, 0.1 * 1e-4
    assert z0 == pytest.approx(0.005 + pad, abs=1e-12) and z1 == pytest.approx(0.105 - pad,
                                                                               abs=1e-12)
    assert frame.shape == (11, 64) and frame.full_circle
    assert frame.d_z == pytest.approx((0.1 - 2 * pad) / 10, rel=1e-12)


def elliptic_tube(a=0.06, b=0.09, segments=720, z=(0.0, 0.1)):
    """A closed elliptic tube about the z axis, x = a sin t, y = -b cos t (the frame's
    theta), as (vertices, triangles)."""
    t = np.arange(segments) * 2 * np.pi / segments
    ring = np.stack([a * np.sin(t), -b * np.cos(t)], 1)
    v = np.concatenate([np.c_[ring, np.full(segments, z[0])], np.c_[ring, np.full(segments, z[1])]])
    k = np.arange(segments)
    n = (k + 1) % segments
    tris = np.concatenate([np.stack([k, n, segments + n], 1),
                           np.stack([k, segments + n, segments + k], 1)])
    return v, tris


def ellipse_radius(theta, a=0.06, b=0.09):
    return 1.0 / np.sqrt((np.sin(theta) / a) ** 2 + (np.cos(theta) / b) ** 2)


@pytest.mark.parametrize("theta_range", [(0.0, 2 * np.pi), (0.3, 1.9), (4.0, 5.5)])
def test_each_cell_holds_the_radius_its_own_ray_meets(theta_range):
    """Full circle and parts of it: every cell the radius of the ellipse at its own theta
    (analytic), none written from segments outside the frame's range."""
    hm = core.heightmap
    v, tris = elliptic_tube()
    frame = hm.CylinderFrame((0.0, 0.0), theta_range, (0.01, 0.09), (5, 97))
    radius = hm.radial_map(v, tris, frame).astype(np.float64)
    truth = np.broadcast_to(ellipse_radius(frame.thetas()), radius.shape)
    # the chords of 720 segments lie within 1.3 um of the ellipse; float32 adds 5 nm
    assert np.abs(radius - truth).max() < 1.5e-6


def test_more_segments_than_one_block_holds():
    """400 rows of the 720-face tube: 576,000 segments, past the 2^18 of one block of
    rays; every cell still the radius of the ellipse at its theta."""
    hm = core.heightmap
    v, tris = elliptic_tube()
    frame = hm.CylinderFrame((0.0, 0.0), (0.0, 2 * np.pi), (0.001, 0.099), (400, 32))
    seg, _row = hm.contours(v, tris, frame)
    assert len(seg) == 400 * 1440 > 1 << 18  # two triangles per face of the tube
    radius = hm.radial_map(v, tris, frame).astype(np.float64)
    truth = np.broadcast_to(ellipse_radius(frame.thetas()), radius.shape)
    assert np.abs(radius - truth).max() < 1.5e-6


def test_cylinder_uv_puts_each_cell_centre_on_its_texel():
    hm = core.heightmap
    frame = hm.CylinderFrame((0.01, -0.02), (0.0, 2 * np.pi), (0.0, 0.12), (7, 16))
    rows, cols = frame.shape
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    theta, z = frame.thetas()[j.ravel()], frame.heights()[i.ravel()]
    points = np.stack([0.01 + 0.05 * np.sin(theta), -0.02 - 0.05 * np.cos(theta), z], 1)
    uv = hm.cylinder_uv(points, np.arange(len(points)), frame)  # one corner per polygon
    np.testing.assert_allclose(uv[:, 0], (j.ravel() + 0.5) / cols, atol=1e-12)
    np.testing.assert_allclose(uv[:, 1], (i.ravel() + 0.5) / rows, atol=1e-12)
