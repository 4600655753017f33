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
