"""Iso-surfaces against the phantom's analytic truth, and the mesh properties later steps need."""

import time

import numpy as np
import pytest
from conftest import SIEMENS_DICOM, assert_annotations_resolve, core


def edges_shared_twice(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return np.all(counts == 2)


def enclosed_volume(s):
    n, labels = core.surfaces._components(len(s.vertices), s.faces)
    return core.surfaces.signed_volumes(s.vertices.astype(np.float64), s.faces, labels, n), n


# -- small exact cases (hand-computed truth) ---------------------------------------------------

def _cube(lo=0.0, side=2.0):
    """A closed cube, outward (right-hand) winding, of ``side``: volume side^3."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * side + lo
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int32)
    return v, f


def test_extent_crop_and_region_by_hand():
    s = core.surfaces
    rows = np.array([[0, 0, 1, 1, 0, 0, 0, 0], [0] * 8, [1, 0, 0, 0, 0, 0, 0, 1],
                     [0, 0, 0, 0, 0, 0, 1, 0]], bool)
    # [first - 1, last + 2) clipped to [0, 8]; nothing: [0, 0)
    np.testing.assert_array_equal(s._extent(rows, 8), [[1, 5], [0, 0], [0, 8], [5, 8]])
    r = s._Region(slice(0, 4), s._extent(rows, 8), np.array([[2, 4], [0, 0], [1, 3], [0, 6]]),
                  0)
    assert r.crop(0, 0) == (slice(1, 5), slice(2, 4))
    assert r.crop(0, 3) == (slice(0, 8), slice(0, 6))
    assert r.crop(1, 1) == (slice(0, 0), slice(0, 0))
    assert r.crop(1, 2) == (slice(0, 8), slice(1, 3))
    # a 3 x 3 x 3 block of bone in an 8^3 scan: 6 faces of 9 voxel edges crossed, about two
    # triangles a vertex; its slices and a voxel of margin each side
    hu = np.full((8, 8, 8), -1000, np.int16)
    hu[2:5, 3:6, 1:4] = 1000
    reg = s._region(hu, 0.0, None)
    assert reg.estimated_faces == 2 * 54
    assert reg.slices == slice(1, 6)
    np.testing.assert_array_equal(reg.rows[2:5], [[2, 7]] * 3)
    np.testing.assert_array_equal(reg.cols[2:5], [[0, 5]] * 3)
    assert not reg.rows[[0, 1, 5, 6, 7]].any()
    assert s._region(hu, 1000.0, None) is None  # nothing above the threshold
    # across slabs: a block on both sides of a slab's border counts its crossings once
    tall = np.full((2 * s.SLAB_SLICES, 4, 4), -1000, np.int16)
    tall[s.SLAB_SLICES - 2:s.SLAB_SLICES + 2, 1:3, 1:3] = 1000  # 4 x 2 x 2
    reg = s._region(tall, 0.0, None)
    assert reg.estimated_faces == 2 * (2 * 4 + 4 * 8)
    assert reg.slices == slice(s.SLAB_SLICES - 3, s.SLAB_SLICES + 3)
    # a block from a slab's first slice: its face on the border counted once too
    tall[:] = -1000
    tall[s.SLAB_SLICES:s.SLAB_SLICES + 4, 1:3, 1:3] = 1000
    assert s._region(tall, 0.0, None).estimated_faces == 2 * (2 * 4 + 4 * 8)


def test_body_region_fine_picks_its_voxels():
    coarse = np.arange(3 * 3 * 3).reshape(3, 3, 3)
    b = core.surfaces.BodyRegion(coarse)
    # voxel (i, j, k) lies in block (i // 2, j // 2, k // 2)
    i, j, k = np.indices((6, 6, 6))
    full = coarse[i // 2, j // 2, k // 2]
    for s, e, rows, cols in ((0, 5, slice(0, 6), slice(0, 6)), (1, 4, slice(1, 4), slice(3, 6)),
                             (3, 3, slice(2, 5), slice(1, 2)), (5, 5, slice(5, 6), slice(0, 3))):
        np.testing.assert_array_equal(b.fine(s, e, rows, cols), full[s:e + 1, rows, cols])


def test_enclosed_air_is_filled_within_a_slice():
    s = core.surfaces
    f = np.full((2, 7, 7), 500.0, np.float32)
    f[:, 2:5, 2:5] = -800.0  # a 3 x 3 hole each slice, enclosed
    f[0, 3, 3] = 100.0  # at the threshold's level: air (<=)
    f[1, 0, 3] = -800.0  # air on the slice's edge: outside
    f[1, 6, 6] = -800.0
    f[0, 6, 3] = f[0, 3, 6] = f[0, 3, 0] = -800.0  # on the last row, last column, first
    n = s._fill_enclosed_air(f, 100.0, s._Buffers())
    assert n == 18
    assert (f[:, 2:5, 2:5] == 101.0).all()
    assert f[1, 0, 3] == -800.0 and f[1, 6, 6] == -800.0
    assert f[0, 6, 3] == f[0, 3, 6] == f[0, 3, 0] == -800.0
    none = np.full((1, 4, 4), 500.0, np.float32)
    assert s._fill_enclosed_air(none, 100.0, s._Buffers()) == 0


def test_mesh_pieces_volumes_and_welds_by_hand():
    s = core.surfaces
    v, f = _cube(lo=100.0, side=2.0)  # far from the origin: about its own centre
    n, lab = s._components(len(v), f)
    assert n == 1 and (lab == 0).all()
    np.testing.assert_allclose(s.signed_volumes(v, f, lab, 1), [8.0], rtol=1e-12)
    np.testing.assert_allclose(s.signed_volumes(v, f[:, [0, 2, 1]], lab, 1), [-8.0], rtol=1e-12)
    # two cubes, the second of side 1
    v2, f2 = _cube(lo=-50.0, side=1.0)
    both_v, both_f = np.concatenate([v, v2]), np.concatenate([f, f2 + 8])
    n, lab = s._components(len(both_v), both_f)
    assert n == 2
    np.testing.assert_allclose(np.sort(s.signed_volumes(both_v, both_f, lab, 2)), [1.0, 8.0],
                               rtol=1e-12)
    # outer only: kept if it encloses a fifth of the largest (8) or more
    vs, fs = _cube(lo=-50.0, side=1.6 ** (1 / 3) * 1.0001)  # just over a fifth of 8: kept
    out = s._remove_small_pieces(np.concatenate([v, vs]), np.concatenate([f, fs + 8]), True, 0)
    assert out[2] == 0
    vs, fs = _cube(lo=-50.0, side=1.6 ** (1 / 3) * 0.9999)
    out = s._remove_small_pieces(np.concatenate([v, vs]), np.concatenate([f, fs + 8]), True, 0)
    assert out[2] == 1 and len(out[0]) == 8 and out[1].max() == 7
    # not outer only: pieces of under 64 triangles go (a cube has 12), whatever the share
    out = s._remove_small_pieces(both_v, both_f, False, 0.0)
    assert out[2] == 2 and len(out[1]) == 0
    # open edges: a lone triangle's three corners; a closed cube has none
    assert len(s._border_vertices(f)) == 0
    np.testing.assert_array_equal(s._border_vertices(np.array([[4, 9, 7]])), [4, 7, 9])
    np.testing.assert_array_equal(s._border_vertices(np.array([[0, 1, 2], [0, 2, 3]])),
                                  [0, 1, 2, 3])
    # two triangles sharing an edge whose copies differ in the last bits: welded
    pts = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 1, 0.0], [0, 0, 1], [0, 1, 1]], float)
    pts[3] += 5e-5
    tri = np.array([[0, 1, 2], [3, 5, 4]])
    wv, wf = s._merge_close(pts, tri, np.arange(6), 1e-4)
    assert len(wv) == 4 and len(s._border_vertices(wf)) == 4 and len(wf) == 2
    wv, wf = s._merge_close(pts, tri, np.arange(6), 4e-5)  # the copy too far: kept apart
    assert len(wv) == 5
    # a triangle collapsed by the weld is dropped, and its vertex no more used
    flat = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1e-5], [0, 1, 0]], float)
    wv, wf = s._merge_close(flat, np.array([[0, 1, 2], [0, 1, 3]]), np.arange(4), 1e-4)
    assert len(wf) == 1 and len(wv) == 3
    # a slab seam: only the vertices on the shared planes are welded
    pts2 = pts.copy()
    pts2[:, 0] = [3, 3, 3, 3, 3, 4]
    pts2[3] = pts2[1] + [0, 5e-5, 0]
    wv, wf = s._weld_planes(pts2, tri, np.array([3.0], np.float32))
    assert len(wv) == 4
    wv, wf = s._weld_planes(pts2, tri, np.array([4.0], np.float32))
    assert len(wv) == 6


def test_decimate_and_axial_first_by_hand():
    s = core.surfaces
    v, f = _cube()
    assert s.decimate(v, f, 0)[1] is f and s.decimate(v, f, 12)[1] is f
    assert s.decimate(v, f, 13)[1] is f
    hu = np.arange(24).reshape(2, 3, 4)
    a = np.zeros((4, 4))
    a[0, 0], a[1, 1], a[2, 2], a[3, 3] = 1.0, 1.0, 1.0, 1.0
    view, affine = s._axial_first(core.volume.Volume(hu, a, "z last"))
    assert view.shape == (4, 2, 3) and view[1, 0, 2] == hu[0, 2, 1]
    np.testing.assert_array_equal(affine[:3, :3], [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    a2 = np.diag([1.0, 1.0, 1.0, 1.0])[[1, 2, 0, 3]]  # axis 0 along world z already
    view, affine = s._axial_first(core.volume.Volume(hu, a2, "z first"))
    assert view.shape == (2, 3, 4) and np.array_equal(affine, a2)


def _ball_volume(affine, n=24, radius=8.0):
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float32) - (n - 1) / 2
    hu = np.where(np.sqrt(x * x + y * y + z * z) < radius, 1000, -1000).astype(np.int16)
    return core.volume.Volume(hu, affine, "ball")


def test_a_ball_either_handed_is_outward_and_decimated_to_its_target():
    s, err = core.surfaces, core.errors.FaceTissueError
    right = np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]]  # slices along z
    left = right.copy()
    left[0, 2] = -0.001  # columns run to -x: the other hand
    assert np.linalg.det(right[:3, :3]) < 0 < np.linalg.det(left[:3, :3])
    for affine in (right, left):
        ball = core.progress.run(s.iso_surface(_ball_volume(affine), 0.0, "ball",
                                               outer_only=False, target_faces=0))
        vols, n = enclosed_volume(ball)
        # a radius of 8 voxels of 1 mm: 4/3 pi 8^3 mm^3, less a little (facets inside)
        assert n == 1 and vols[0] * 1e9 == pytest.approx(4 / 3 * np.pi * 8 ** 3, rel=0.05)
        assert edges_shared_twice(ball.faces) and ball.threshold == 0.0
        assert ball.stats["marching_cubes_triangles"] == len(ball.faces)
    start = time.perf_counter()
    small = core.progress.run(s.iso_surface(_ball_volume(right), 0.0, "ball", outer_only=True,
                                            target_faces=300))
    took = time.perf_counter() - start
    assert len(small.faces) == pytest.approx(300, rel=0.05)
    # the three stages' seconds (the chunks' decimation counted with decimation) are each
    # some of the time it took, and add up to no more
    seconds = [small.stats[f"seconds_{k}"] for k in ("iso_surface", "cleanup", "decimation")]
    assert min(seconds) >= 0 and sum(seconds) <= took
    assert small.stats["marching_cubes_triangles"] > 3 * len(small.faces)
    assert enclosed_volume(small)[0][0] > 0
    with pytest.raises(err, match="values are -1000 to 1000 HU, so nothing is above"):
        core.progress.run(s.iso_surface(_ball_volume(right), 1000.0, "bone", outer_only=False,
                                        target_faces=0))
    with pytest.raises(err, match="values are -1000 to 1000 HU, so nothing is below"):
        core.progress.run(s.iso_surface(_ball_volume(right), -1000.5, "bone",
                                        outer_only=False, target_faces=0))


def test_progress_names_the_slices_and_no_triangle_is_degenerate():
    """Voxels exactly at the threshold make zero-area triangles unless marching cubes is
    told not to; the progress names each slab's slices of the scan's."""
    s = core.surfaces
    n = 2 * s.SLAB_SLICES + 5
    hu = np.full((n, 12, 10), -1000, np.int16)
    hu[3:n - 3, 3:9, 3:7] = 1000
    hu[np.random.default_rng(0).random(hu.shape) < 0.15] = 0  # voxels at the threshold
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "block")
    seen = []
    surf = core.progress.run(s.iso_surface(vol, 0.0, "block", outer_only=False,
                                           target_faces=0), seen.append)
    v = surf.vertices.astype(np.float64)
    f = surf.faces
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                axis=1)
    assert area.min() > 0
    slabs = [p.message for p in seen if p.message.startswith("marching cubes")]
    # bone (above 0) from slice 3: the region from one before, slabs of SLAB_SLICES
    assert slabs[0] == f"marching cubes, slices 2-{2 + s.SLAB_SLICES} of {n}"
    assert slabs[1:] == [f"marching cubes, slices {2 + s.SLAB_SLICES}-{n - 3} of {n}"]
    assert seen[-1].fraction == 1.0 and seen[0].fraction == 0.0


def _plate_case(plate_width, thick=10):
    """A head (a box 50 mm front to back, 40 mm across) with a plate ``thick`` mm thick
    pressed on its back, ``plate_width`` mm across; slices 3 mm apart, 1 mm voxels in plane
    (2 mm blocks), rows toward the back (+y), columns across (+x)."""
    cols = plate_width + 20
    hu = np.full((20, 90 + thick, cols), -1000, np.int16)
    mid = cols // 2
    hu[2:18, 20:70, mid - 20:mid + 20] = 0  # the head
    hu[:, 70:70 + thick, 10:10 + plate_width] = 0  # the plate
    affine = np.zeros((4, 4))
    affine[0, 2], affine[1, 1], affine[2, 0], affine[3, 3] = 0.001, 0.001, 0.003, 1.0
    return core.volume.Volume(hu, affine, "plate"), mid


def test_a_plate_on_the_head_is_a_couch_only_when_wide():
    """A couch is a thin band 100 mm wide or more beside the body (here its two wings
    beside the head: 80 mm of a plate 120 mm wide, 120 of one 160 wide)."""
    s = core.surfaces
    narrow, mid = _plate_case(120)
    body = s.body_region(narrow, -300.0)
    full = body.fine(0, 19, slice(0, 100), slice(0, narrow.hu.shape[2]))
    assert full[10, 75, 15] and full[10, 40, mid]  # the plate's wing is the body's
    wide, mid = _plate_case(160)
    body = s.body_region(wide, -300.0)
    full = body.fine(0, 19, slice(0, 100), slice(0, wide.hu.shape[2]))
    assert not full[:, 74:80, :].any() and full[10, 40, mid]  # a couch: taken out
    assert not full[10, 40, 5]  # nor is the air beside it the body's
    edge, mid = _plate_case(140)  # wings of exactly 100 mm: a couch
    full = s.body_region(edge, -300.0).fine(0, 19, slice(0, 100), slice(0, 160))
    assert not full[:, 74:80, :].any() and full[10, 40, mid]
    # a couch is one in 30% of the slices or more (here 3 of 10 blocks' slices): a plate
    # in only 2 of them stays the body's
    for slices, couch in ((6, True), (4, False)):
        part, mid = _plate_case(160)
        part.hu[slices:, 70:80] = -1000
        full = s.body_region(part, -300.0).fine(0, 19, slice(0, 100), slice(0, 180))
        assert full[2, 75, 15] == (not couch), slices
    # a couch 24 mm thick is still thinner than 30 mm: taken out too
    thick, mid = _plate_case(160, thick=24)
    full = s.body_region(thick, -300.0).fine(0, 19, slice(0, 114), slice(0, 180))
    assert not full[:, 74:94, :].any() and full[10, 40, mid]


def test_body_blocks_are_solid_with_half_their_voxels():
    """A block of 2 x 2 x 2 voxels is solid with 4 or more above the threshold; the body
    is the solid blocks and one block of margin."""
    s = core.surfaces
    for above, reaches in ((4, True), (3, False)):
        hu = np.full((18, 16, 16), -1000, np.int16)  # a last slab of 2 slices
        hu[4:12, 4:12, 4:12] = 0  # blocks 2 to 5 solid
        block = np.zeros((2, 2, 2), bool)
        block.flat[:above] = True
        hu[12:14, 6:8, 6:8][block] = 0  # block (6, 3, 3): solid with 4
        vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "b")
        coarse = s.body_region(vol, -300.0).coarse
        want = np.zeros((9, 8, 8), bool)
        want[1:7, 1:7, 1:7] = True
        if reaches:
            want[5:8, 2:5, 2:5] = True
        np.testing.assert_array_equal(coarse, want, err_msg=str(above))


def _frames_case(top_empty=False):
    """A head on a neck (rows and columns 8-11, every slice) between two frames (columns
    0-1 and 18-19, the same rows) that join it only in the bottom slice, through bars
    (columns 2-7 and 12-17). Slice 0 is the top (or slice 1, under an empty one)."""
    solid = np.zeros((6 + top_empty, 20, 20), bool)
    s = solid[int(top_empty):]
    s[:, 8:12, 8:12] = True
    s[:, 8:12, 0:2] = s[:, 8:12, 18:20] = True
    s[5, 8:12, 2:8] = s[5, 8:12, 12:18] = True
    return solid


def test_the_head_and_what_hangs_from_it_by_hand():
    """Down from the top piece within HEAD_SEARCH_MM of the body's axis (columns 9, rows 9:
    the frames are 9 blocks away), slice by slice what touches the slice above: the
    head, then the whole bottom slice; what hangs off that within HANG_MM (reach 2 blocks
    of 10 mm, 1 of 50 mm) comes back: the frames' two (one) slices above the bars."""
    s = core.surfaces
    for block_mm, reach in ((10.0, 2), (50.0, 1)):
        solid = _frames_case()
        want = np.zeros_like(solid)
        want[:, 8:12, 8:12] = True
        want[5] = solid[5]
        want[5 - reach:5] |= solid[5 - reach:5] & ~want[5 - reach:5]
        got = s._hung_from_the_head(solid, True, block_mm)
        np.testing.assert_array_equal(got, want, err_msg=str(block_mm))
        # the top last: the same, upside down
        np.testing.assert_array_equal(s._hung_from_the_head(solid[::-1].copy(), False,
                                                            block_mm), want[::-1])
    # an empty slice on top is passed over
    solid = _frames_case(top_empty=True)
    got = s._hung_from_the_head(solid, True, 10.0)
    assert not got[0].any() and not got[1:4, :, :2].any() and got[4:, 8:12, :2].all()
    # a head that stops: what lies below the gap is not the head's, though it touches
    # the slice above the gap's column
    solid = np.zeros((6, 12, 12), bool)
    solid[0:3, 4:8, 4:8] = True
    solid[4:6, 4:8, 4:8] = True  # a smaller piece below an empty slice
    got = s._hung_from_the_head(solid, True, 10.0)
    np.testing.assert_array_equal(got, solid & (np.arange(6) < 3)[:, None, None])
    # no piece near the axis (a ring 8 to 10 blocks out): the largest piece will do
    rows, cols = np.indices((30, 30))
    ring = np.abs(np.hypot(rows - 14.5, cols - 14.5) - 9.0) < 1.0
    solid = np.repeat(ring[None], 4, axis=0)
    np.testing.assert_array_equal(s._hung_from_the_head(solid, True, 10.0), solid)


def test_pieces_go_below_their_share_of_the_largest():
    """Not outer only: a piece stays with min_fraction of the largest's triangles or more
    (96 of 768 at 1/8 exactly), and 64 at least."""
    from shapes import grid

    s = core.surfaces
    pieces = []
    for nx, ny, x0 in ((25, 17, 0.0), (9, 7, 100.0)):  # 768 and 96 triangles
        x, y, t = grid(nx, ny, x0, x0 + 10.0, 0.0, 10.0)
        pieces.append((np.stack([x, y, np.zeros_like(x)], 1), t))
    (va, fa), (vb, fb) = pieces
    v, f = np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])
    assert (len(fa), len(fb)) == (768, 96)
    for fraction, removed in ((0.125, 0), (0.1328125, 1)):  # 96 and 102 of 768
        kv, kf, n, n_faces = s._remove_small_pieces(v, f, False, fraction)
        assert (n, n_faces, len(kf)) == (removed, 96 * removed, 768 + 96 * (1 - removed))
        assert len(kv) == len(va) + len(vb) * (1 - removed)
        np.testing.assert_array_equal(kv[kf[:768]], va[fa])


def test_the_body_starts_at_the_top_of_the_head_either_way_up():
    """The frames' case as a scan (blocks of 2 x 2 x 2 voxels of 5 mm, rows front to back
    made 120 mm deep): the top is the first slice when slices run down (world z falling),
    the last when they run up. The frames' top slices are not the body's, nor their
    one block of margin; the bars' slice is."""
    s = core.surfaces
    blocks = np.zeros((6, 20, 20), bool)
    frames = _frames_case()
    blocks[:, 4:16] = frames[:, 8:9]  # every row as row 8
    hu = np.where(blocks.repeat(2, 0).repeat(2, 1).repeat(2, 2), 0, -1000).astype(np.int16)
    for down in (True, False):
        affine = np.zeros((4, 4))
        affine[0, 2], affine[1, 1], affine[2, 0], affine[3, 3] = 0.005, 0.005, 0.005, 1.0
        if down:
            affine[2, 0] = -0.005
        vol = core.volume.Volume(hu if down else hu[::-1].copy(), affine, "frames")
        coarse = s.body_region(vol, -300.0).coarse
        if not down:
            coarse = coarse[::-1]
        assert coarse.shape == (6, 20, 20)
        assert not coarse[:2, :, :2].any() and not coarse[:2, :, 18:].any(), down
        assert coarse[5, 4:16].all() and coarse[:, 4:16, 8:12].all()
        assert coarse[2:, 4:16, :2].all()  # reach 2 blocks, and a block of margin


def test_accuracy_against_analytic_surfaces(phantom, phantom_import):
    """Decimated to 50k triangles, both surfaces stay near the truth (measured: bone 0.177 /
    0.292 mm, skin 0.180 / 0.303 mm, median / 95th percentile)."""
    bone, skin = phantom_import.bone, phantom_import.skin
    assert len(bone.faces) == pytest.approx(50000, rel=0.01)
    assert len(skin.faces) == pytest.approx(50000, rel=0.01)
    for surf, truth in ((bone, phantom.skull_distance), (skin, phantom.skin_distance)):
        p = surf.vertices.astype(np.float64)
        far = ~phantom.near_features(p)
        assert far.mean() > 0.9
        d = truth(p[far]) * 1000
        print(f"{surf.name}: median {np.median(d):.3f} mm, 95% {np.percentile(d, 95):.3f} mm")
        assert np.median(d) < 0.20
        assert np.percentile(d, 95) < 0.33


def test_skin_is_the_outer_body_only(phantom, phantom_import):
    skin = phantom_import.skin
    vols, n = enclosed_volume(skin)
    assert n == 1, "couch, specks and the sinus must not be part of the skin"
    a, b, c = phantom.skin_radii
    assert vols[0] * 1e9 == pytest.approx(4 / 3 * np.pi * a * b * c, rel=0.01)  # outward normals
    p = skin.vertices.astype(np.float64)
    d = phantom.skin_distance(p) * 1000
    # Nothing inside the body: no airway or sinus wall, no couch behind the head. Where the
    # nostril leaves the sloping skin it is open within the slices: a shallow dimple, as in life.
    near = phantom.near_features(p)
    assert d[~near].max() < 1.0
    assert d[near].max() < 6.0 < phantom.sinus_centre[2] - (-55.0)
    assert p[:, 1].max() < (phantom.skin_centre[1] + phantom.skin_radii[1] + 1) / 1000
    assert phantom_import.skin.stats["enclosed_air_voxels_filled"] > 0


def test_bone_outward_with_marker_on_patient_left(phantom, phantom_import):
    bone = phantom_import.bone
    vols, n = enclosed_volume(bone)
    assert vols.sum() > 0
    shell = 4 / 3 * np.pi * (np.prod(phantom.skull_outer) - np.prod(phantom.skull_inner))
    assert vols.sum() * 1e9 == pytest.approx(shell, rel=0.08)  # less the holes, plus the marker
    p = bone.vertices.astype(np.float64)
    bump = phantom.outer_skull_distance(p) * 1000 > 3.0  # well outside the skull ellipsoid
    q = p * 1000
    outside = np.sum((q / phantom.skull_outer) ** 2, axis=1) > 1
    m = np.array(phantom.marker_centre)
    near = lambda c: np.sum(bump & outside & (np.linalg.norm(q - c, axis=1)  # noqa: E731
                                              < phantom.marker_radius + 1.5))
    assert near(m) > 20 and near(m * [-1, 1, 1]) == 0
    assert phantom_import.bone.stats["pieces_removed"] >= 1  # the noise specks


def test_slab_seams_are_welded_into_a_closed_surface():
    """A ball crossing several slabs comes out as one closed 2-manifold of genus 0."""
    n = 3 * core.surfaces.SLAB_SLICES + 5
    z, y, x = np.mgrid[:n, :40, :40].astype(np.float32)
    r = np.sqrt(((z - n / 2) / (n / 2 - 3)) ** 2 + ((y - 20) / 15) ** 2 + ((x - 20) / 15) ** 2)
    hu = np.where(r < 1, 1000, -1000).astype(np.int16)
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0]), "ball")
    s = core.progress.run(core.surfaces.iso_surface(vol, 0.0, "ball", outer_only=False,
                                                    target_faces=0))
    assert edges_shared_twice(s.faces)
    v, f = len(s.vertices), len(s.faces)
    assert v - f * 3 // 2 + f == 2  # Euler characteristic V - E + F
    vols, ncomp = enclosed_volume(s)
    assert ncomp == 1 and vols[0] > 0


def test_balls_slabs_apart_come_out_closed_and_whole():
    """Two balls (radii 5 and 4 voxels of 1 mm) with an empty slab between: each is
    marching cubes' own chunk, the chunks are merged into one mesh of two closed pieces."""
    s = core.surfaces
    n = 3 * s.SLAB_SLICES
    z, y, x = np.mgrid[:n, :16, :16].astype(np.float32)
    hu = np.full((n, 16, 16), -1000, np.int16)
    for centre, radius in ((7.0, 5), (n - 8.0, 4)):
        hu[np.sqrt((z - centre) ** 2 + (y - 7.5) ** 2 + (x - 7.5) ** 2) < radius] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "balls")
    surf = core.progress.run(s.iso_surface(vol, 0.0, "balls", outer_only=False,
                                           target_faces=0))
    assert edges_shared_twice(surf.faces)
    vols, pieces = enclosed_volume(surf)
    assert pieces == 2
    np.testing.assert_allclose(vols * 1e9, 4 / 3 * np.pi * np.array([5, 4]) ** 3, rtol=0.15)
    z = surf.vertices[:, 2] * 1000
    assert 2.4 < z.min() < 2.6 and n - 4.6 < z.max() < n - 4.4  # voxels 3 and n - 5 inside


def test_a_slab_wholly_above_the_threshold_at_the_scan_edge_makes_nothing():
    """Bone filling slices 0-20 of the scan: the first slab (0-16) has no crossing and is
    passed over; the second makes the one plane at slice 20.5, 8 x 8 vertices."""
    s = core.surfaces
    hu = np.full((40, 8, 8), -1000, np.int16)
    hu[:21] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "slab")
    surf = core.progress.run(s.iso_surface(vol, 0.0, "slab", outer_only=False,
                                           target_faces=0))
    assert (len(surf.vertices), len(surf.faces)) == (64, 98)
    np.testing.assert_allclose(surf.vertices[:, 2], 0.0205, rtol=1e-6)
    # a target of all 98 triangles: nothing to decimate, and the progress says so
    seen = []
    surf = core.progress.run(s.iso_surface(vol, 0.0, "slab", outer_only=False,
                                           target_faces=98), seen.append)
    assert len(surf.faces) == 98 and not any("decimating" in p.message for p in seen)
    assert [p.message for p in seen].count("slab: 98 triangles") == 2  # then, and at the end


def test_chunks_are_decimated_only_below_four_fifths():
    """A 5 x 5 x 10 box crosses 2 (25 + 50 + 50) = 250 voxel edges: an estimate of 500
    triangles. Chunks keep INTERMEDIATE_FACTOR x the target's share of them: at a target
    of 100 exactly 0.8, kept whole; at 99, 0.792, decimated before the last pass."""
    s = core.surfaces
    hu = np.full((16, 11, 11), -1000, np.int16)
    hu[3:13, 3:8, 3:8] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "box")
    assert s._region(hu, 0.0, None).estimated_faces == 500
    for target, whole in ((100, True), (99, False)):
        seen = []
        surf = core.progress.run(s.iso_surface(vol, 0.0, "box", outer_only=False,
                                               target_faces=target), seen.append)
        raw = surf.stats["marching_cubes_triangles"]
        going = [p.message for p in seen if p.message.startswith("box: decimating")]
        assert len(going) == 1 and going[0].endswith(f" to {target} triangles")
        count = int(going[0].split()[2].replace(",", ""))
        if whole:
            assert count == raw
        else:
            assert abs(count - 0.792 * raw) < 0.02 * raw


def test_a_plate_one_voxel_thick_on_the_scan_edge_is_taken():
    """Bone in row 0 only (slices 2-17, columns 1-6), or column 0 only: its crop is two
    rows (columns), the row and its margin, enough for marching cubes: the plate's face
    half a voxel in."""
    s = core.surfaces
    for axis in (1, 2):
        hu = np.full((20, 8, 8), -1000, np.int16)
        if axis == 1:
            hu[2:18, 0, 1:7] = 1000
        else:
            hu[2:18, 1:7, 0] = 1000
        vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]],
                                 "plate")
        surf = core.progress.run(s.iso_surface(vol, 0.0, "plate", outer_only=False,
                                               target_faces=0))
        assert len(surf.faces) > 64
        world = 1 if axis == 1 else 0  # rows run along world y, columns along x
        assert surf.vertices[:, world].max() == pytest.approx(0.0005, abs=1e-7)
    # a scan one column wide has no cube to march through: no surface, said so
    hu = np.full((20, 8, 1), -1000, np.int16)
    hu[2:18, 2:6] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "strip")
    with pytest.raises(core.errors.FaceTissueError, match="no plate surface at 0 HU$"):
        core.progress.run(s.iso_surface(vol, 0.0, "plate", outer_only=False, target_faces=0))


def test_either_handed_voxel_frame_gives_outward_normals(phantom_import):
    """The phantom's (slice, row, column) frame is left-handed; headsq's slices run inferior,
    which makes it right-handed. Normals point out of both."""
    import os

    assert np.linalg.det(phantom_import.volume.index_to_world[:3, :3]) < 0
    path = os.path.join(os.path.dirname(__file__), "data", "headsq_quarter_raw.nrrd")
    result = core.progress.run(core.ct_import.import_ct(path, target_faces=5000))
    assert np.linalg.det(result.volume.index_to_world[:3, :3]) > 0
    for s in (result.bone, result.skin):
        vols, _ = enclosed_volume(s)
        assert vols.sum() > 0, s.name
    vols, n = enclosed_volume(result.skin)
    assert n == 1


def test_no_surface_at_threshold_says_the_range(phantom_volume):
    with pytest.raises(core.errors.FaceTissueError, match=r"values are -1024 to 1200 HU"):
        core.progress.run(core.surfaces.iso_surface(phantom_volume, 4000.0, "bone",
                                                    outer_only=False, target_faces=100))
    with pytest.raises(core.errors.FaceTissueError, match="must be above the skin threshold"):
        core.progress.run(core.ct_import.import_ct("", -500.0, 200.0, volume=phantom_volume))


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_memory_stays_near_the_volume(phantom_volume):
    """Slabs keep the extra memory of one surface within 3x the int16 volume."""
    import tracemalloc

    tracemalloc.start()
    core.progress.run(core.surfaces.iso_surface(phantom_volume, -300.0, "skin", outer_only=True,
                                                target_faces=20000))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 3 * phantom_volume.hu.nbytes, peak / phantom_volume.hu.nbytes


@pytest.mark.slow
@pytest.mark.data(SIEMENS_DICOM)
def test_real_siemens_phantom_surfaces():
    result = core.progress.run(core.ct_import.import_ct(str(SIEMENS_DICOM)))
    skin, bone = result.skin, result.bone
    vols, n = enclosed_volume(skin)
    assert n == 1 and vols[0] > 0.005  # one body (m^3)
    # The couch board starts 105 mm behind the scanner's centre (+Y, posterior) and the
    # holder's frames stand beside the head: neither is skin, nor bone.
    assert skin.vertices[:, 1].max() < -0.1 and bone.vertices[:, 1].max() < -0.1
    assert np.abs(bone.vertices[:, 0]).max() < 0.23
    assert len(skin.faces) == pytest.approx(50000, rel=0.01)
    assert len(bone.faces) == pytest.approx(50000, rel=0.01)
    assert enclosed_volume(bone)[0].sum() > 0


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_couch_touching_the_head_is_not_skin_or_bone():
    """A couch plate pressed against the back of the head: the skin stops at the head."""
    ph = core.phantom.HeadPhantom(spacing=(1.5, 1.2, 1.2), couch_y=(94.0, 104.0))
    vol = core.progress.run(ph.volume())
    result = core.progress.run(core.ct_import.import_ct("", volume=vol, target_faces=20000))
    back = (ph.skin_centre[1] + ph.skin_radii[1]) / 1000  # the head's back, +Y
    assert result.skin.vertices[:, 1].max() < back + 0.002
    assert result.skin.vertices[:, 0].max() < (ph.skin_radii[0] + 2) / 1000  # not couch-wide
    d = ph.skin_distance(result.skin.vertices.astype(np.float64)) * 1000
    far = ~ph.near_features(result.skin.vertices.astype(np.float64))
    # where the plate presses on the head the skin follows the plate's face
    assert np.median(d[far]) < 0.5


def test_specks_alone_are_no_surface_and_say_so():
    """One bright voxel: on the scan's face its iso-surface is 4 triangles, inside it 8;
    either is a speck (under 64 triangles), so there is no bone surface, said with the
    specks (an empty surface came back before). A surface of under 4 triangles is none
    at all."""
    s, err = core.surfaces, core.errors.FaceTissueError
    affine = np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]]
    for where, count in (((0, 5, 5), 4), ((5, 5, 5), 8)):
        hu = np.full((11, 11, 11), -1000, np.int16)
        hu[where] = 1000
        with pytest.raises(err, match=rf"no bone surface at 0 HU, only 1 small piece\(s\) of "
                                      rf"{count} triangles in all"):
            core.progress.run(s.iso_surface(core.volume.Volume(hu, affine, "speck"), 0.0,
                                            "bone", outer_only=False, target_faces=0))
    hu = np.full((11, 11, 11), -1000, np.int16)
    hu[0, 0, 5] = 1000  # on an edge of the scan: 2 triangles
    with pytest.raises(err, match=r"speck: no bone surface at 0 HU$"):
        core.progress.run(s.iso_surface(core.volume.Volume(hu, affine, "speck"), 0.0, "bone",
                                        outer_only=False, target_faces=0))


# -- issue 18, more parts by hand ----------------------------------------------------------

def test_the_head_is_found_near_the_axis_off_the_middle_of_the_scan():
    """The frames' case 10 columns right of the scan's middle, in a scan 40 wide: the
    body's axis is at row 9.5, column 19.5, and the head (columns 18-21) lies on it;
    the left frame (columns 10-11) lies within 6 blocks of row 9.5, column 9.5, not of
    the axis."""
    s = core.surfaces
    solid = np.zeros((6, 20, 40), bool)
    solid[:, :, 10:30] = _frames_case()
    want = np.zeros_like(solid)
    want[:, 8:12, 18:22] = True
    want[5] = solid[5]
    want[3:5] |= solid[3:5]  & ~want[3:5]
    np.testing.assert_array_equal(s._hung_from_the_head(solid, True, 10.0), want)


def test_enclosed_air_filled_is_counted_once():
    s = core.surfaces
    hu = np.full((12, 12, 12), -1000, np.int16)
    hu[2:10, 2:10, 2:10] = 1000
    hu[5:7, 5:7, 5:7] = -1000  # 2 x 2 x 2 of air inside
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "box")
    surf = core.progress.run(s.iso_surface(vol, 0.0, "skin", outer_only=True, target_faces=0))
    assert surf.stats["enclosed_air_voxels_filled"] == 8


def test_blocks_on_the_scans_far_edges_count_only_their_voxels():
    s = core.surfaces
    affine = np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]]
    for half, solid in ((True, False), (False, True)):
        hu = np.full((16, 16, 17), -1000, np.int16)  # the last column's blocks: 4 voxels
        hu[4:12:2 if half else 1, 4:12, 16] = 0
        got = s.body_region(core.volume.Volume(hu, affine, "edge"), -300.0)
        assert (got is not None) == solid
        hu = np.full((17, 16, 16), -1000, np.int16)  # the last slice's blocks
        hu[16, 4:12, 4:12:2 if half else 1] = 0
        got = s.body_region(core.volume.Volume(hu, affine, "edge"), -300.0)
        assert (got is not None) == solid


def test_one_enclosed_pocket_alone_is_filled():
    """A crop all above the threshold but one voxel (a scan's edge): its one air piece is
    enclosed, and filled."""
    s = core.surfaces
    f = np.full((1, 5, 5), 500.0, np.float32)
    f[0, 2, 2] = -800.0
    assert s._fill_enclosed_air(f, 100.0, s._Buffers()) == 1 and f[0, 2, 2] == 101.0


def test_an_open_sheet_far_away_encloses_nothing():
    """Volumes about each piece's own centre: a flat square at z = 100 encloses 0 (about
    the origin its triangles would span 2 x 2 x 100 / 3); a closed cube still its own."""
    s = core.surfaces
    v = np.array([[0, 0, 100.0], [2, 0, 100], [2, 2, 100], [0, 2, 100]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(s.signed_volumes(v, f, np.zeros(2, np.int64), 1), [0.0],
                               atol=1e-12)
    cv, cf = _cube(lo=5.0, side=2.0)
    both_v, both_f = np.concatenate([v, cv]), np.concatenate([f, cf + 4])
    lab = np.r_[np.zeros(2, np.int64), np.ones(12, np.int64)]
    np.testing.assert_allclose(s.signed_volumes(both_v, both_f, lab, 2), [0.0, 8.0],
                               atol=1e-12)


def test_the_progress_moves_through_the_stages():
    """Two slabs: found the region (0), marching cubes from 2% to 45% (each slab at its
    share), removing small pieces at 45%, decimating at 50%, done."""
    s = core.surfaces
    n = 2 * s.SLAB_SLICES + 5
    hu = np.full((n, 12, 10), -1000, np.int16)
    hu[3:n - 3, 3:9, 3:7] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "block")
    seen = []
    core.progress.run(s.iso_surface(vol, 0.0, "block", outer_only=False, target_faces=0),
                      seen.append)
    assert [p.fraction for p in seen] == pytest.approx([0.0, 0.02, 0.235, 0.45, 0.5, 1.0],
                                                       abs=1e-12)
    assert seen[3].message.startswith("block: removing small pieces from ")


class _Worker:
    """A decimation worker in this process: never ready before it is asked; ``dies``
    makes every result None, as a worker that ended."""

    def __init__(self, dies=False, decimates=True):
        self.dies, self.decimates, self.sent = dies, decimates, []

    def submit(self, verts, faces, reduction):
        self.sent.append((verts, faces, reduction))
        return True

    @property
    def waiting(self):
        return len(self.sent)

    def ready(self):
        return False

    def result(self):
        v, f, reduction = self.sent.pop(0)
        if self.dies:
            return None
        return core.decimation.simplify(v, f, reduction) if self.decimates else (v, f[:1])


def test_chunks_of_100000_triangles_and_at_most_two_at_the_worker():
    s = core.surfaces
    worker = _Worker(decimates=False)
    chunks = s._Chunks(np.eye(4) * 0.001, 1, 10 ** 7, np.zeros(3), worker)
    tri = np.tile(np.array([[0, 1, 2]], np.int32), (50000, 1))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    chunks.add(v, tri, 5)
    assert not worker.sent and not chunks.done  # 50,000: pending
    held = []
    for k in range(7):
        chunks.add(v + 10 * k, tri, 5 + k)  # 100,000 with the one before: a chunk
        held.append(worker.waiting)
    assert held == [1, 1, 2, 2, 2, 2, 2]


def test_a_worker_that_dies_leaves_its_chunks_decimated_here_alike():
    """The chunks a dead worker held are decimated in this process to the same share: the
    surface as without a worker (the ball at 300 triangles: its chunk decimated first)."""
    s = core.surfaces
    right = np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]]
    z, y, x = np.mgrid[:24, :24, :24].astype(np.float32) - 11.5
    hu = np.where(np.sqrt(x * x + y * y + z * z) < 8.0, 1000, -1000).astype(np.int16)
    vol = core.volume.Volume(hu, right, "ball")
    alone = core.progress.run(s.iso_surface(vol, 0.0, "ball", outer_only=False,
                                            target_faces=300))
    for worker in (_Worker(), _Worker(dies=True)):
        got = core.progress.run(s.iso_surface(vol, 0.0, "ball", outer_only=False,
                                              target_faces=300, worker=worker))
        assert worker.sent == []
        np.testing.assert_array_equal(got.faces, alone.faces)
        np.testing.assert_array_equal(got.vertices, alone.vertices)


def test_a_plate_34_mm_thick_is_no_couch_and_32_is():
    """Thinner than 30 mm, to the 2 mm blocks: the opening's window is 17 blocks (34 mm),
    so a plate of 16 blocks is a couch and one of 17 is not (it stays the body's)."""
    s = core.surfaces
    for thick, couch in ((32, True), (34, False)):
        vol, mid = _plate_case(160, thick=thick)
        full = s.body_region(vol, -300.0).fine(0, 19, slice(0, 90 + thick), slice(0, 180))
        assert full[10, 75, 15] == (not couch) and full[10, 40, mid], thick


def test_volumes_of_more_triangles_than_one_block():
    """signed_volumes sums 2^18 triangles at a time: 21,846 cubes of side 1, 2, 3 (262,152
    triangles, 8 past a block) each enclose side^3."""
    s = core.surfaces
    count = 21846
    v, f = _cube(side=1.0)
    sides = 1.0 + np.arange(count) % 3
    verts = (v[None] * sides[:, None, None] + 10.0 * np.arange(count)[:, None, None])
    faces = f[None] + 8 * np.arange(count)[:, None, None]
    labels = np.repeat(np.arange(count), 12)
    got = s.signed_volumes(verts.reshape(-1, 3), faces.reshape(-1, 3), labels, count)
    assert len(labels) == 2 ** 18 + 8
    np.testing.assert_allclose(got, sides ** 3, rtol=1e-9)


def test_pieces_are_kept_down_to_a_500th_of_the_largest_by_default():
    """A plate of 78 x 100 voxels and one of 4 x 4 beside it: the small one's triangles
    are between 1/500 and 1/250 of the large one's, and it stays (the default share is
    0.002); at 0.004 it goes."""
    s = core.surfaces
    hu = np.full((5, 100, 104), -1000, np.int16)
    hu[2, 2:80, 2:102] = 1000
    hu[2, 90:94, 10:14] = 1000
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0])[[2, 1, 0, 3]], "plates")
    surf = core.progress.run(s.iso_surface(vol, 0.0, "bone", outer_only=False,
                                           target_faces=0))
    n, labels = s._components(len(surf.vertices), surf.faces)
    sizes = np.sort(np.bincount(labels))
    assert n == 2 and 0.002 < sizes[0] / sizes[1] < 0.004 and surf.stats["pieces_removed"] == 0
    surf = core.progress.run(s.iso_surface(vol, 0.0, "bone", outer_only=False,
                                           target_faces=0, min_piece_fraction=0.004))
    assert surf.stats["pieces_removed"] == 1 and len(surf.faces) == sizes[1]


def test_the_annotations_resolve():
    assert_annotations_resolve(core.surfaces)
