"""Section 5 in numpy: rays, rules, filling, prisms, inversion and its fixes."""


import numpy as np
import pytest
from conftest import SHARED_DATA, core, read_mesh
from shapes import flat_face, gaussian_ridge, plane_wall, ridge_face

MM = 1e-3


def bvh(vertices, triangles):
    from mathutils.bvhtree import BVHTree

    return BVHTree.FromPolygons(np.asarray(vertices).tolist(), np.asarray(triangles).tolist())


def build(face, wall, **rules):
    t = core.prisms
    seed = t.seed_surface(*face)
    return t.build(seed, t.cast_rays(seed, bvh(*wall)), **rules)


MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"


MOUTH_CORNERS = [61, 291, 78, 308]


def wall_of(verts, tris):
    return core.fixes.Wall(bvh(verts, tris))


def pillar_ratio(outer, before, after):
    return np.linalg.norm(outer - after, axis=1) / np.linalg.norm(outer - before, axis=1)


def folded_face():
    """A flat patch (1 mm grid) whose middle vertex slid 1.5 mm in its plane, past its
    neighbours: the triangles on that side flip, the fan folds flat over itself."""
    verts, tris = flat_face(n=7, half=0.003)
    k = 3 * 7 + 3  # the middle vertex
    verts[k] += [0.0015, 0.0, 0.0]
    return verts, tris, k


@pytest.mark.bpy
@pytest.mark.data(MEDIAPIPE_OBJ)
def test_closed_lips_keep_their_thickness(registered):
    """MediaPipe's closed lips (a slit whose sides face each other) on a smooth wall 11.5 mm
    behind the face: the mouth corners' prisms keep their pillars."""
    t = core.prisms
    verts, tris = read_mesh(MEDIAPIPE_OBJ, 0.01)
    topo = t.topology(tris, len(verts))

    def smooth(x, k=30):
        for _ in range(k):
            total = np.stack([np.bincount(topo.rows, x[topo.cols, i], len(x)) for i in range(3)], 1)
            x = 0.5 * x + 0.5 * total / np.bincount(topo.rows, minlength=len(x))[:, None]
        return x

    normal = smooth(t.vertex_normals(verts, tris))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    wall = smooth(verts - 0.0115 * normal)
    centre = wall.mean(axis=0)
    wall = centre + (wall - centre) * [1.15, 1.0, 1.15]  # wide enough for the edge's rays
    model = build((verts, tris), (wall, tris))
    corner = np.isin(tris, MOUTH_CORNERS).any(axis=1)
    thickness = model.thickness.values[MOUTH_CORNERS] / MM
    assert int((model.inverted & corner).sum()) == 4 and (np.abs(thickness - 12.8) < 1.1).all()
    fix = core.fixes.fix_locally(verts, model.inner, tris, wall_of(wall, tris))
    ratio = pillar_ratio(verts, model.inner, fix.inner)
    print(f"MediaPipe on a smooth wall: {fix.summary}; mouth corners keep "
          f"{ratio[MOUTH_CORNERS].min():.0%}, every pillar {ratio.min():.0%} at least")
    assert fix.after == 0 and fix.shortened == 0
    assert ratio[MOUTH_CORNERS].min() > 0.95 and ratio.min() > 0.85
    assert abs(fix.mean_after / fix.mean_before - 1) < 0.01


@pytest.mark.bpy
def test_local_fix_keeps_the_thickness_where_scaling_thins_it():
    verts, tris = ridge_face(slope=0.3)
    model = build((verts, tris), plane_wall())
    before = int(model.inverted.sum())
    assert before > 20
    scale = core.fixes.fix_by_scaling(verts, model.inner, tris)
    assert scale.after == 0 and scale.scale < 0.5
    assert scale.mean_after < 0.5 * scale.mean_before
    wall = wall_of(*plane_wall())
    local = core.fixes.fix_locally(verts, model.inner, tris, wall)
    print(f"ridge: {before} inverted; SCALE x{scale.scale:.3f} mean "
          f"{scale.mean_after / MM:.2f} mm; LOCAL mean {local.mean_after / MM:.2f} mm "
          f"of {local.mean_before / MM:.2f}; {local.summary}")
    assert local.after == 0 and local.turned > 0 and local.shortened == 0
    assert abs(local.mean_after / local.mean_before - 1) < 0.01
    assert pillar_ratio(verts, model.inner, local.inner).min() > 0.85
    moved = np.linalg.norm(local.inner - model.inner, axis=1) > 0
    assert moved.sum() < len(verts)  # only a region around the crest
    # keep='BONE': every inner point on the wall, the thickness as it falls.
    bone = core.fixes.fix_locally(verts, model.inner, tris, wall, keep='BONE')
    assert bone.after == 0 and bone.off_wall == 0
    np.testing.assert_allclose(bone.inner[:, 2], 0.0, atol=1e-6)
    with pytest.raises(core.errors.FaceTissueError, match="unknown keep"):
        core.fixes.fix_locally(verts, model.inner, tris, wall, keep='SKIN')


@pytest.mark.bpy
def test_a_fold_of_the_face_is_reported_not_hidden():
    verts, tris, k = folded_face()
    inner = verts - [0.0, 0.0, 0.005]
    wall = plane_wall(z=verts[:, 2].min() - 0.005)
    fix = core.fixes.fix_locally(verts, inner, tris, wall_of(*wall))
    assert fix.after > 0 and fix.unfixable > 0
    assert "the face folds over itself there" in fix.summary


@pytest.mark.bpy
@pytest.mark.parametrize("kind, max_thickness, measured", [
    # the bump's case stays in make test; the ridges (more prisms to turn) in test-slow
    pytest.param("ridge", 0.0, 640, marks=pytest.mark.slow),
    pytest.param("diagonal", 0.03, 824, marks=pytest.mark.slow), ("bump", 0.0, 226)])
def test_steep_ridges_are_fixed_without_thinning(kind, max_thickness, measured):
    verts, tris = gaussian_ridge(kind)
    wall = plane_wall(size=0.3, z=-0.01)
    model = build((verts, tris), wall, max_thickness=max_thickness)
    assert len(tris) == 12800 and int(model.inverted.sum()) == measured
    fix = core.fixes.fix_locally(verts, model.inner, tris, wall_of(*wall))
    ratio = pillar_ratio(verts, model.inner, fix.inner)
    print(f"{kind}, max {max_thickness * 1000:.0f} mm: {fix.summary}; shortest pillar "
          f"{ratio.min():.0%} of its length")
    assert fix.after == 0 and int(core.fixes.stored_inverted(verts, fix.inner, tris).sum()) == 0
    assert abs(fix.mean_after / fix.mean_before - 1) < 0.01  # measured within 0.1%
    assert ratio.min() > 0.85 and fix.shortened == 0


def test_untangle_runs_on_one_blas_thread_and_gives_the_threads_back():
    import scipy.optimize  # noqa: F401  (loads scipy's own OpenBLAS)
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    before = blas_threads()
    with core.threads.one_blas_thread():
        assert blas_threads() and set(blas_threads()) == {1}
    assert blas_threads() == before
