"""The skull's cylindrical height map and the exo-surface built from it (core only so far)."""

import numpy as np
import pytest
from conftest import core


@pytest.fixture(scope="module")
def skull(phantom_import):
    return phantom_import.bone.vertices.astype(np.float64), phantom_import.bone.faces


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
