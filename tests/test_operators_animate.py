"""Step 6 in Blender: muscles on the MediaPipe face over the generic skull (the report's
experiment), expressions baked to shape keys, a keyframed bake to a point cache the
Mesh Cache modifier plays, the live preview, glTF carrying the shape keys, bad input."""

import sys

import numpy as np
import pytest
from conftest import ROOT, SHARED_DATA, ft, scene_snapshot

pytestmark = pytest.mark.bpy
MM = 1e-3
SKULL_OBJ = SHARED_DATA / "skull-yahoojapan" / "skull.obj"
MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"
needs_data = pytest.mark.data(SKULL_OBJ, MEDIAPIPE_OBJ)
MOUTH_CORNERS = (61, 291)  # the patient's right, left
BROW_MIDDLES = (105, 334)


def module(name):
    return __import__(f"{ft.__name__}.{name}", fromlist=["x"])


def md():
    return module("scene.meshes")


@pytest.fixture(scope="module")
def skull_scene(registered, tmp_path_factory):
    """A .blend: the MediaPipe face on the generic skull, its tissue fixed (LOCAL), the
    muscle template placed."""
    bpy = registered
    sys.path.insert(0, str(ROOT / "demo"))
    import mediapipe_case

    bpy.ops.wm.read_homefile(use_empty=True)
    mediapipe_case.mediapipe_on_skull(bpy, ft, SKULL_OBJ, MEDIAPIPE_OBJ)
    assert bpy.ops.facetissue.add_muscle_template() == {'FINISHED'}
    path = tmp_path_factory.mktemp("animate") / "skull.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def open_scene(bpy, path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.context.scene.facetissue


def key_motion(face, name):
    """World displacement of every face vertex in a shape key."""
    keys = face.data.shape_keys.key_blocks
    m = np.array(face.matrix_world)[:3, :3]
    return (md().key_coordinates(keys[name]) - md().key_coordinates(keys["Basis"])) @ m.T


@needs_data
def test_the_template_places_muscles_that_can_be_keyframed(bpy_scene, skull_scene):
    bpy = bpy_scene
    open_scene(bpy, skull_scene)
    coll = bpy.data.collections["FT Muscles"]
    names = sorted(o.name for o in coll.objects)
    assert len(names) == 17 and "orbicularis_oris" in names
    assert {"zygomaticus_major.L", "zygomaticus_major.R", "frontalis_inner.L",
            "corrugator.R", "mentalis.L", "risorius.R"} <= set(names)
    zyg = bpy.data.objects["zygomaticus_major.L"]
    assert zyg.facetissue_muscle.kind == 'LINEAR' and len(zyg.data.vertices) == 2
    assert bpy.data.objects["orbicularis_oris"].facetissue_muscle.kind == 'SPHINCTER'
    # The head on the skull (the exo-surface), the tail on the patient's left cheek.
    head, tail = md().world_vertices(zyg)
    assert tail[0] > 0 and head[2] > tail[2]
    zyg.facetissue_muscle.activation = 0.7
    assert zyg.keyframe_insert("facetissue_muscle.activation", frame=5)
    assert zyg.facetissue_muscle.activation == pytest.approx(0.7)


@pytest.mark.slow
@pytest.mark.real_blender
@needs_data
def test_expressions_are_plausible_and_proper(bpy_scene, skull_scene):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    sim = module("facetissue_addon.motion.simulation")
    motion_model = module("operators.motion_model")
    face = s.face
    found = {}
    for preset in ("smile", "browRaise", "frown", "lipPucker", "browLower"):
        assert bpy.ops.facetissue.bake_expression(preset=preset) == {'FINISHED'}
        assert preset in face.data.shape_keys.key_blocks
        found[preset] = key_motion(face, preset)
        # No prism of the model inverted at full activation.
        simulation = motion_model.cache.simulation
        presets = module("facetissue_addon.motion.muscles")
        solve = sim.steady_state(simulation, presets.preset(preset))
        assert not sim.inverted_prisms(simulation.ms, solve.positions).any(), preset
    smile = found["smile"][list(MOUTH_CORNERS)]
    print("smile, mouth corners (mm, LPS):", np.round(smile / MM, 1).tolist())
    for side, d in zip((-1, 1), smile):  # right corner out is -x, left +x
        assert 5 * MM <= np.linalg.norm(d) <= 15 * MM
        assert d[2] > 0 and (side * d[0] > 0 or d[1] > 0)  # up, and out or back
    raise_ = found["browRaise"][list(BROW_MIDDLES)]
    print("brow raise, brow middles (mm):", np.round(raise_ / MM, 1).tolist())
    assert (raise_[:, 2] >= 3 * MM).all() and (raise_[:, 2] <= 10 * MM).all()
    assert (found["frown"][list(MOUTH_CORNERS), 2] < -2 * MM).all()  # corners down
    # Zero activation: nothing moves.
    zero = sim.steady_state(motion_model.cache.simulation, {})
    assert np.abs(zero.positions - motion_model.cache.simulation.x0).max() < 1e-6


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
@pytest.mark.real_blender  # Blender's own point cache and glTF exporter
@needs_data
def test_a_keyframed_bake_plays_back_from_its_point_cache(bpy_scene, skull_scene, tmp_path):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "anim.blend"))  # the cache goes beside
    zyg = bpy.data.objects["zygomaticus_major.R"]
    for frame, value in ((1, 0.0), (6, 1.0), (10, 1.0)):
        zyg.facetissue_muscle.activation = value
        zyg.keyframe_insert("facetissue_muscle.activation", frame=frame)
    assert bpy.ops.facetissue.simulate(frame_start=1, frame_end=10) == {'FINISHED'}
    face = s.face
    mod = face.modifiers["FT Expressions"]
    assert mod.type == 'MESH_CACHE' and mod.cache_format == 'PC2'
    path = bpy.path.abspath(mod.filepath)
    assert path.startswith(str(tmp_path))
    frames, start, rate = module("facetissue_addon.motion.pointcache").read_pc2(path)
    assert frames.shape == (10, len(face.data.vertices), 3) and start == 1 and rate == 1
    rest = md().mesh_vertices(face.data)
    np.testing.assert_allclose(frames[0], rest, atol=1e-6)  # frame 1: at rest
    scene = bpy.context.scene
    moved = []
    m = np.array(face.matrix_world)[:3, :3]
    for frame in (1, 4, 8):
        scene.frame_set(frame)
        evaluated = face.evaluated_get(bpy.context.evaluated_depsgraph_get())
        co = md().mesh_vertices(evaluated.data)
        np.testing.assert_allclose(co, frames[frame - 1], atol=1e-6)  # what plays is baked
        moved.append(np.linalg.norm((co[61] - rest[61]) @ m.T))
    print(f"bake: the right mouth corner at frames 1, 4, 8: "
          f"{[round(x / MM, 2) for x in moved]} mm")
    assert moved[0] < 1e-6 and 0 < moved[1] < moved[2] and moved[2] > 3 * MM
    assert "10 frames baked" in s.animate_report


@needs_data
def test_a_muscle_placed_warms_the_model_for_the_first_expression(bpy_scene, skull_scene):
    """Issue 21: the first expression after the muscles are placed costs what later ones
    do. Placing a muscle makes the rest factorisation; the muscles' simulation shares it
    (and the skull's pieces), and a muscle edited makes none again."""
    bpy = bpy_scene
    open_scene(bpy, skull_scene)
    cache = module("operators.motion_model").cache
    muscles = module("scene.muscles")
    cache.clear()
    zyg = bpy.data.objects["zygomaticus_major.L"]
    assert bpy.ops.facetissue.add_muscle(head_vertex=50, tail_vertex=61, force=2.0) \
        == {'FINISHED'}
    rest = cache.bone
    assert rest is not None and rest.factorisations == 1 and "static" in rest._shared["factors"]
    first = cache.simulation_for(bpy.context, muscles.scene_muscles(bpy.context.scene))
    assert first._shared is rest._shared and first.skull_point is rest.skull_point
    zyg.facetissue_muscle.force *= 1.5  # an edited muscle: a new simulation, the same rest
    second = cache.simulation_for(bpy.context, muscles.scene_muscles(bpy.context.scene))
    assert second is not first and second._shared is rest._shared
    assert first.factorisations == second.factorisations == 0


@needs_data
def test_live_preview_follows_the_activations(bpy_scene, skull_scene):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    assert bpy.ops.facetissue.live_preview() == {'FINISHED'} and s.live_preview
    face = s.face
    frontalis = bpy.data.objects["frontalis_inner.L"]
    lift = []
    for a in (0.25, 0.5, 1.0):
        frontalis.facetissue_muscle.activation = a
        lift.append(key_motion(face, "FT Live")[336, 2])  # the left inner brow
    print(f"live preview: the inner brow up {[round(x / MM, 2) for x in lift]} mm")
    assert 0 < lift[0] < lift[1] < lift[2]
    # A slider dragged: a factorisation the preview had to make is kept for the next
    # update, not made again at each one.
    preview = __import__(f"{ft.__name__}.operators.motion_model", fromlist=["x"]).cache.preview
    made = preview.sim.factorisations
    zygomaticus = bpy.data.objects["zygomaticus_major.L"].facetissue_muscle
    for a in np.linspace(0.1, 1.0, 10):
        zygomaticus.activation = float(a)
    print(f"live preview: {preview.sim.factorisations - made} factorisations in 10 updates")
    # as docs/guide-animate.md says: 2 under the bpy module and in Blender 4.3 (measured)
    assert preview.sim.factorisations - made <= 2
    assert bpy.ops.facetissue.live_preview() == {'FINISHED'} and not s.live_preview
    assert "FT Live" not in face.data.shape_keys.key_blocks


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
@pytest.mark.real_blender  # Blender's own point cache and glTF exporter
@needs_data
def test_shape_keys_go_out_through_gltf(bpy_scene, skull_scene, tmp_path):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    assert bpy.ops.facetissue.bake_expression(preset='mouthSmileLeft') == {'FINISHED'}
    face = s.face
    want = key_motion(face, "mouthSmileLeft")
    rest_ours = md().to_world(face, md().key_coordinates(face.data.shape_keys.reference_key))
    n_ours = len(face.data.vertices)
    bpy.ops.object.select_all(action='DESELECT')
    face.select_set(True)
    bpy.context.view_layer.objects.active = face
    path = tmp_path / "face.glb"
    bpy.ops.export_scene.gltf(filepath=str(path), use_selection=True, export_morph=True,
                              export_apply=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    imported = next(o for o in bpy.data.objects if o.type == 'MESH')
    keys = [k.name for k in imported.data.shape_keys.key_blocks]
    assert keys == ["Basis", "mouthSmileLeft"]
    got = key_motion(imported, "mouthSmileLeft")
    # glTF splits vertices at UV seams: match them to ours by their rest position.
    from scipy.spatial import cKDTree

    rest = md().to_world(imported, md().key_coordinates(imported.data.shape_keys.reference_key))
    distance, ours = cKDTree(rest_ours).query(rest)
    assert distance.max() < 1e-5 and len(np.unique(ours)) == n_ours
    np.testing.assert_allclose(got, want[ours], atol=1e-5)
    assert np.linalg.norm(want, axis=1).max() > 3 * MM  # a smile, not nothing


@needs_data
def test_bad_input_is_refused_and_changes_nothing(bpy_scene, skull_scene, tmp_path):
    bpy = bpy_scene
    s = open_scene(bpy, skull_scene)
    motion_model = module("operators.motion_model")
    animation = module("scene.animation")
    motion_model.cache.clear()
    # An activation keyed outside 0-1.
    zyg = bpy.data.objects["zygomaticus_major.L"]
    zyg.keyframe_insert("facetissue_muscle.activation", frame=1)
    curve = zyg.animation_data.action and animation.fcurves(zyg.animation_data.action)[0]
    curve.keyframe_points[0].co[1] = 1.5
    before = scene_snapshot(bpy)
    with pytest.raises(RuntimeError, match="activation 1.5 is outside 0-1"):
        bpy.ops.facetissue.simulate(frame_start=1, frame_end=3)
    assert scene_snapshot(bpy) == before and "FT Expressions" not in s.face.modifiers
    curve.keyframe_points[0].co[1] = 0.5
    # A muscle whose head is off the skull.
    verts = md().mesh_vertices(zyg.data)
    verts[0] += (0.0, -0.05, 0.0)  # 5 cm in front of the face
    zyg.data.vertices.foreach_set("co", verts.ravel())
    zyg.data.update()
    with pytest.raises(RuntimeError, match="off the skull"):
        bpy.ops.facetissue.bake_expression(preset='smile')
    assert "smile" not in (s.face.data.shape_keys.key_blocks if s.face.data.shape_keys else [])
    # A tissue with inverted prisms: refused, with how many.
    tissue = s.tissue.data
    co = md().mesh_vertices(tissue)
    n = len(co) // 2
    co[n + 10] += (0.0, 0.0, 0.03)
    tissue.vertices.foreach_set("co", co.ravel())
    tissue.update()
    with pytest.raises(RuntimeError, match=r"\d+ of [\d,]+ prisms are inverted"):
        bpy.ops.facetissue.bake_expression(preset='smile')
    # No tissue.
    s.tissue = None
    with pytest.raises(RuntimeError, match="no tissue"):
        bpy.ops.facetissue.add_muscle_template()


def test_the_template_needs_mediapipe_or_landmark_groups(bpy_scene):
    """A face that has neither: the template says what it needs."""
    bpy = bpy_scene
    sys.path.insert(0, str(ROOT / "tests"))
    from shapes import box_wall, ridge_face

    verts, tris = ridge_face(slope=0.1, height=0.02)
    s = bpy.context.scene.facetissue
    for name, (v, t) in (("Face", (verts, tris)), ("Wall", box_wall())):
        obj = bpy.data.objects.new(name, md().mesh_from_arrays(name, v, t))
        bpy.context.scene.collection.objects.link(obj)
    s.face, s.exo_surface = bpy.data.objects["Face"], bpy.data.objects["Wall"]
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    assert bpy.ops.facetissue.fix_inverted() == {'FINISHED'}
    with pytest.raises(RuntimeError, match="neither MediaPipe's canonical topology"):
        bpy.ops.facetissue.add_muscle_template()
    # One muscle from two vertices of the tissue, as picked in Edit Mode.
    n = len(verts)
    assert bpy.ops.facetissue.add_muscle(kind='LINEAR', head_vertex=n + 40,
                                         tail_vertex=300, name="test") == {'FINISHED'}
    muscle = bpy.data.objects["test"]
    assert muscle.facetissue_muscle.is_muscle and muscle.users_collection[0].name == "FT Muscles"
    with pytest.raises(RuntimeError, match="select exactly two vertices"):
        bpy.ops.facetissue.add_muscle(kind='LINEAR')
