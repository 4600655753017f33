"""Bone segments in Blender: the suggested Mandible and Chin on the MediaPipe face over the
generic skull, the chin Empty advanced and the prediction as a shape key with its
displacement map and report, the jaw preset, bad input leaving the scene as it was."""

import sys

import numpy as np
import pytest
from conftest import ROOT, SHARED_DATA, ft

pytestmark = pytest.mark.bpy
MM = 1e-3
SKULL_OBJ = SHARED_DATA / "skull-yahoojapan" / "skull.obj"
MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"
needs_data = pytest.mark.data(SKULL_OBJ, MEDIAPIPE_OBJ)
POGONION, LABRALE_SUPERIUS, LABRALE_INFERIUS = 199, 0, 17


def module(name):
    return __import__(f"{ft.__name__}.{name}", fromlist=["x"])


def snapshot(bpy):
    """Everything the segment operators could add or change."""
    objs = sorted(o.name for o in bpy.data.objects)
    face = bpy.context.scene.facetissue.face
    groups = sorted(g.name for g in face.vertex_groups) if face is not None else []
    keys = (sorted(k.name for k in face.data.shape_keys.key_blocks)
            if face is not None and face.data.shape_keys else [])
    colours = sorted(a.name for a in face.data.color_attributes) if face is not None else []
    return (objs, len(bpy.data.collections), groups, keys, colours,
            bpy.context.scene.facetissue.surgery_report)


def test_the_operators_are_undoable_and_refuse_an_empty_scene(bpy_scene):
    bpy = bpy_scene
    for cls in module("operators.surgery_ops").classes:
        assert {'REGISTER', 'UNDO'} <= cls.bl_options, cls.bl_idname
    before = snapshot(bpy)
    with pytest.raises(RuntimeError, match="face"):
        bpy.ops.facetissue.add_bone_segment(name="Chin", vertex_group="Chin")
    with pytest.raises(RuntimeError, match="face"):
        bpy.ops.facetissue.suggest_bone_segments()
    with pytest.raises(RuntimeError, match="face"):
        bpy.ops.facetissue.predict_soft_tissue()
    assert snapshot(bpy) == before


@pytest.fixture(scope="module")
def skull_scene(registered, tmp_path_factory):
    """A .blend: the MediaPipe face on the generic skull, its tissue fixed (LOCAL)."""
    bpy = registered
    sys.path.insert(0, str(ROOT / "demo"))
    import mediapipe_case

    bpy.ops.wm.read_homefile(use_empty=True)
    mediapipe_case.mediapipe_on_skull(bpy, ft, SKULL_OBJ, MEDIAPIPE_OBJ)
    path = tmp_path_factory.mktemp("surgery") / "skull.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def open_scene(bpy, path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    module("operators.motion_model").cache.clear()
    return bpy.context.scene.facetissue


def key_motion(face, name):
    md = module("scene.meshes")
    keys = face.data.shape_keys.key_blocks
    m = np.array(face.matrix_world)[:3, :3]
    return (md.key_coordinates(keys[name]) - md.key_coordinates(keys["Basis"])) @ m.T


@pytest.mark.slow
@needs_data
def test_bad_segments_leave_the_scene_unchanged(bpy_scene, skull_scene):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    face = s.face
    face.vertex_groups.new(name="Nothing")
    ms, _n = module("operators.motion_model").cache.model(bpy.context)
    untied = np.flatnonzero(~module("facetissue_addon.motion.segments").tied_vertices(ms))
    assert len(untied)  # the lips over the teeth slide: their bone holds nothing
    face.vertex_groups.new(name="Lips").add([int(v) for v in untied[:5]], 1.0, 'REPLACE')
    before = snapshot(bpy)
    for group, message in (("Nothing", "empty"), ("Nowhere", "no vertex group 'Nowhere'"),
                           ("Lips", "no.*prism tied to the bone"), ("", "name the face")):
        with pytest.raises(RuntimeError, match=message):
            bpy.ops.facetissue.add_bone_segment(name="Chin", vertex_group=group)
        assert snapshot(bpy) == before, group
    with pytest.raises(RuntimeError, match="no bone segments"):
        bpy.ops.facetissue.predict_soft_tissue()
    # a tissue gone: a clear error, nothing made
    s.tissue = None
    with pytest.raises(RuntimeError, match="tissue"):
        bpy.ops.facetissue.suggest_bone_segments()
    assert snapshot(bpy) == before


@pytest.mark.slow
@pytest.mark.real_blender
@needs_data
def test_the_chin_advanced_and_the_jaw_opened(bpy_scene, skull_scene):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    face = s.face
    assert bpy.ops.facetissue.suggest_bone_segments() == {'FINISHED'}
    # issue 21: the segments placed, the model is warmed for the first prediction
    cache = module("operators.motion_model").cache
    assert cache.bone.factorisations == 1 and "static" in cache.bone._shared["factors"]
    coll = bpy.data.collections["FT Segments"]
    mandible, chin = bpy.data.objects["FT Segment Mandible"], bpy.data.objects["FT Segment Chin"]
    assert {mandible.name, chin.name} <= {o.name for o in coll.objects}
    assert chin.parent == mandible and {"Mandible", "Chin"} <= set(face.vertex_groups.keys())
    # the Chin advanced 6 mm (forward: toward the nose's tip from the face's middle)
    md = module("scene.meshes")
    v = md.world_vertices(face)
    forward = v[4] - v.mean(axis=0)
    forward[2] = 0.0
    forward /= np.linalg.norm(forward)
    chin.location = (np.array(chin.location) + forward * 6 * MM).tolist()
    warmed = cache.bone
    assert bpy.ops.facetissue.predict_soft_tissue() == {'FINISHED'}
    assert cache.bone is warmed  # the prediction used the warmed simulation
    d = np.linalg.norm(key_motion(face, "FT Prediction"), axis=1) / MM
    print(s.surgery_report)
    print(f"chin +6 mm: pogonion {d[POGONION]:.2f} mm, upper lip {d[LABRALE_SUPERIUS]:.2f}, "
          f"lower lip {d[LABRALE_INFERIUS]:.2f}")
    assert "soft pogonion" in s.surgery_report and "NOT converged" not in s.surgery_report
    assert 0.6 * 6 <= d[POGONION] <= 1.05 * 6 and d[LABRALE_SUPERIUS] < 1.0
    assert "0 triangles flipped, 0 prisms inverted" in s.surgery_report
    np.testing.assert_allclose(d[POGONION], 5.86, atol=0.1)  # measured 5.86 mm (0.98 x)
    assert face.data.color_attributes.active_color.name == "ft_displacement"
    assert face.data.shape_keys.key_blocks["FT Prediction"].value == 1.0
    # home again and the jaw opened by its preset: the lower lip down, the lips parted
    chin.location = (np.array(chin.location) - forward * 6 * MM).tolist()
    assert bpy.ops.facetissue.predict_soft_tissue(name="jaw", jaw='jawOpen') == {'FINISHED'}
    m = key_motion(face, "jaw") / MM
    print(s.surgery_report)
    gap = np.linalg.norm((v[13] + m[13] * MM) - (v[14] + m[14] * MM)) - np.linalg.norm(
        v[13] - v[14])
    print(f"jawOpen: lower lip down {-m[LABRALE_INFERIUS, 2]:.1f} mm, lips part "
          f"{gap / MM:.1f} mm, upper lip {np.linalg.norm(m[LABRALE_SUPERIUS]):.1f} mm")
    assert -m[LABRALE_INFERIUS, 2] >= 5.0 and gap >= 5 * MM
    # measured: lower lip down 13.8 mm, the lips part 14.2 mm, the upper lip 1.1 mm (15.8,
    # 14.8 and 1.8 mm before its sliding fascia was tied to the maxilla; 15.0, 13.6 and
    # 4.8 mm before it kept off the teeth)
    upper = np.linalg.norm(m[LABRALE_SUPERIUS])
    assert upper < 2.0
    np.testing.assert_allclose([-m[LABRALE_INFERIUS, 2], gap / MM, upper], [13.75, 14.20, 1.13],
                               atol=0.3)
    assert "0 triangles flipped" in s.surgery_report


@pytest.mark.slow
@needs_data
def test_simulate_follows_a_keyframed_jaw(bpy_scene, skull_scene, tmp_path):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "jaw.blend"))  # the cache beside
    assert bpy.ops.facetissue.suggest_bone_segments() == {'FINISHED'}
    jaw = bpy.data.objects["FT Segment Mandible"]
    for frame, angle in ((1, 0.0), (5, 12.0), (6, 12.0)):
        jaw.rotation_euler = (np.radians(angle), 0.0, 0.0)  # about the condyles' axis
        jaw.keyframe_insert("rotation_euler", frame=frame)
    assert bpy.ops.facetissue.simulate(frame_start=1, frame_end=6, substeps=2) == {'FINISHED'}
    print(s.animate_report)
    assert "2 substeps" in s.animate_report and "every frame converged" in s.animate_report
    path = bpy.path.abspath(s.face.modifiers["FT Expressions"].filepath)
    frames, _start, _rate = module("facetissue_addon.motion.pointcache").read_pc2(path)
    m = np.array(s.face.matrix_world)[:3, :3]
    down = -((frames[-1] - frames[0]) @ m.T)[LABRALE_INFERIUS, 2] / MM
    print(f"keyframed jaw: the lower lip down {down:.1f} mm at frame 6")
    rest = module("scene.meshes").mesh_vertices(s.face.data)
    np.testing.assert_allclose(frames[0], rest, atol=1e-6)  # frame 1: the jaw at rest
    assert down >= 5.0
    assert bpy.context.scene.frame_current == 1  # the scene's frame put back


class _Layout:
    """Stands in for a panel's layout: records the operators and labels drawn."""

    def __init__(self, drawn):
        self.drawn = drawn

    def __getattr__(self, name):
        if name in ("column", "row", "box"):
            return lambda *a, **k: self
        if name in ("operator", "label", "prop"):
            return lambda *a, **k: self.drawn.append((name, a, k)) or _Props()
        raise AttributeError(name)

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)


class _Props:
    pass


def test_the_panel_draws(bpy_scene):
    bpy = bpy_scene
    panel = bpy.types.FACETISSUE_PT_surgery
    drawn = []
    fake = type("P", (), {"layout": _Layout(drawn)})()
    panel.draw(fake, bpy.context)
    ops = [a[0] for kind, a, _k in drawn if kind == "operator"]
    assert {"facetissue.suggest_bone_segments", "facetissue.add_bone_segment",
            "facetissue.predict_soft_tissue"} <= set(ops)
