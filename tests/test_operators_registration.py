"""Step 3 in Blender: landmark pairs, the fit applied to the face's matrix, refinement."""

import numpy as np
import pytest
from conftest import SHARED_DATA, SIEMENS_DICOM, ft, scene_snapshot

pytestmark = pytest.mark.bpy


def similarity():
    a = np.radians(25)
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = 1.2 * r
    m[:3, 3] = (0.02, -0.01, 0.03)
    return m


@pytest.fixture
def reg_scene(bpy_scene, phantom_import):
    """The CT skin, and as the face its front patch whose mesh sits elsewhere: moved by
    the inverse of a known similarity, so the right face matrix is that similarity."""
    bpy = bpy_scene
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    sv, sf = phantom_import.skin.vertices.astype(np.float64), phantom_import.skin.faces
    skin = bpy.data.objects.new("CT Skin", md.mesh_from_arrays("CT Skin", sv, sf))
    bpy.context.scene.collection.objects.link(skin)
    front = sf[(sv[sf][:, :, 1] < -0.06).all(axis=1)]
    used = np.unique(front)
    remap = np.full(len(sv), -1)
    remap[used] = np.arange(len(used))
    m = similarity()
    inv = np.linalg.inv(m)
    local = sv[used] @ inv[:3, :3].T + inv[:3, 3]
    face = bpy.data.objects.new("Face", md.mesh_from_arrays("Face", local, remap[front]))
    bpy.context.scene.collection.objects.link(face)
    s = bpy.context.scene.facetissue
    s.face, s.ct_skin = face, skin
    return bpy, used, m


def placement_error(world, truth, label):
    """(median, 95th percentile) in metres of the registered vertices from their truth,
    printed in mm."""
    err = np.linalg.norm(world - truth, axis=1)
    median, p95 = float(np.median(err)), float(np.percentile(err, 95))
    print(f"{label}: error median {median * 1000:.4f}, 95% {p95 * 1000:.4f} mm")
    return median, p95


def add_pairs(bpy, used, picks):
    for i in picks:
        assert bpy.ops.facetissue.landmark_add(source_index=int(i),
                                               target_index=int(used[i])) == {'FINISHED'}


def test_pairs_align_the_face_matrix(reg_scene):
    bpy, used, m = reg_scene
    s = bpy.context.scene.facetissue
    add_pairs(bpy, used, np.linspace(0, len(used) - 1, 7).astype(int))
    assert len(s.landmarks) == 7 and tuple(s.landmarks[2].target_co) != (0, 0, 0)
    mesh_before = s.face.data.vertices[5].co.copy()
    assert bpy.ops.facetissue.align_landmarks(mode='SIMILARITY') == {'FINISHED'}
    np.testing.assert_allclose(np.array(s.face.matrix_world), m, rtol=1e-5, atol=1e-6)
    assert s.face.data.vertices[5].co == mesh_before  # the mesh is not touched
    assert all(0 <= lm.residual < 1e-6 for lm in s.landmarks)
    assert "RMS" in s.registration_report
    s.landmarks[0].enabled = False
    scale = np.linalg.det(np.array(s.face.matrix_world)[:3, :3])
    assert bpy.ops.facetissue.align_landmarks(mode='RIGID') == {'FINISHED'}
    r = np.array(s.face.matrix_world)[:3, :3]
    # Rigid: the face keeps its size (a file's units live in the object's scale).
    assert np.linalg.det(r) == pytest.approx(scale, rel=1e-6)
    assert s.landmarks[0].residual == -1.0


def test_refinement_reduces_the_surface_distance(reg_scene):
    bpy, used, m = reg_scene
    s = bpy.context.scene.facetissue
    add_pairs(bpy, used, np.linspace(0, len(used) - 1, 6).astype(int))
    bpy.ops.facetissue.align_landmarks(mode='SIMILARITY')
    off = np.array(s.face.matrix_world)
    off[:3, 3] += (0.003, -0.002, 0.002)
    from mathutils import Matrix

    s.face.matrix_world = Matrix(off.tolist())
    assert bpy.ops.facetissue.refine_icp(iterations=40) == {'FINISHED'}
    err = np.abs(np.array(s.face.matrix_world) - m).max()
    assert err < 1e-3, err
    assert "surface RMS" in s.registration_report


def test_bad_pairs_leave_the_face_where_it_was(reg_scene):
    bpy, used, _m = reg_scene
    s = bpy.context.scene.facetissue
    add_pairs(bpy, used, [0, 50])
    before = (np.array(s.face.matrix_world), scene_snapshot(bpy))
    with pytest.raises(RuntimeError, match="at least 3 enabled pairs"):
        bpy.ops.facetissue.align_landmarks()
    s.landmarks[1].source_index = 10**7
    add_pairs(bpy, used, [100])
    with pytest.raises(RuntimeError, match="no longer exists"):
        bpy.ops.facetissue.align_landmarks()
    with pytest.raises(RuntimeError, match="select exactly one vertex"):
        bpy.ops.facetissue.landmark_add()  # nothing selected
    np.testing.assert_array_equal(np.array(s.face.matrix_world), before[0])
    s.face = None
    with pytest.raises(RuntimeError, match="no face set"):
        bpy.ops.facetissue.refine_icp()


def test_pairs_from_the_edit_mode_selection_and_save_reload(reg_scene, tmp_path):
    import bmesh

    bpy, used, _m = reg_scene
    s = bpy.context.scene.facetissue
    face, skin = s.face, s.ct_skin
    for obj in (face, skin):
        obj.select_set(True)
    bpy.context.view_layer.objects.active = face
    bpy.ops.object.mode_set(mode='EDIT')
    for obj, index in ((face, 12), (skin, int(used[12]))):
        bm = bmesh.from_edit_mesh(obj.data)
        for v in bm.verts:
            v.select = v.index == index
        bmesh.update_edit_mesh(obj.data)
    assert bpy.ops.facetissue.landmark_add() == {'FINISHED'}
    bpy.ops.object.mode_set(mode='OBJECT')
    lm = s.landmarks[0]
    assert (lm.source_index, lm.target_index) == (12, int(used[12]))
    path = str(tmp_path / "pairs.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    s = bpy.context.scene.facetissue
    assert len(s.landmarks) == 1 and s.landmarks[0].source_index == 12
    assert s.face.name == "Face" and s.ct_skin.name == "CT Skin"


MEDIAPIPE = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"
# MediaPipe landmark indices: nose tip, chin, forehead, eye outer corners, mouth corners,
# cheek edges (right = the patient's right)
LANDMARKS = {"nose tip": 1, "chin": 152, "forehead": 10, "right eye": 33, "left eye": 263,
             "right mouth": 61, "left mouth": 291, "right cheek": 234, "left cheek": 454}


@pytest.mark.slow
@pytest.mark.data(SIEMENS_DICOM, MEDIAPIPE)
def test_mediapipe_face_onto_the_siemens_skin(bpy_scene):
    """The real case: a generic face (cm) registered by 9 pairs to a real CT skin."""
    bpy = bpy_scene
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    assert bpy.ops.facetissue.import_ct(filepath=str(SIEMENS_DICOM)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    assert bpy.ops.facetissue.import_scan(filepath=str(MEDIAPIPE), role='FACE') == {'FINISHED'}
    local = md.world_vertices(s.face)  # centimetres told from its size, y up, face toward +z
    skin = md.world_vertices(s.ct_skin)
    # The artist's picks, made here from a rough placement: the face's nose tip on the
    # skin's most anterior point of the head, then each landmark's nearest skin vertex.
    head = skin[skin[:, 2] > np.percentile(skin[:, 2], 60)]
    nose_ct = head[np.argmin(head[:, 1])]
    rough = nose_ct - local[LANDMARKS["nose tip"]]
    for i in LANDMARKS.values():
        j = int(np.argmin(np.linalg.norm(skin - (local[i] + rough), axis=1)))
        bpy.ops.facetissue.landmark_add(source_index=i, target_index=j)
    assert bpy.ops.facetissue.align_landmarks(mode='SIMILARITY') == {'FINISHED'}
    pairs_rms = float(np.sqrt(np.mean([lm.residual ** 2 for lm in s.landmarks])))
    assert bpy.ops.facetissue.refine_icp(iterations=50) == {'FINISHED'}
    report = s.registration_report
    print(f"MediaPipe -> Siemens: pairs RMS {pairs_rms * 1000:.2f} mm; {report}")
    after = float(report.split("-> ")[1].split(" mm")[0])
    before = float(report.split("surface RMS ")[1].split(" ->")[0])
    assert after < before and after < 5.0  # mm: a generic face on a mannequin's face


SHEAR = np.array([[1.0, 0.15, 0.0], [0.0, 1.0, 0.1], [0.05, 0.0, 0.95]])


@pytest.mark.parametrize("operator", ["align_landmarks", "refine_icp"])
def test_affine_keeps_its_shear_after_blender_updates(reg_scene, operator):
    """An object holds location, rotation and scale only: what an affine fit has beyond a
    similarity goes into the mesh, so the world vertices are the fit's, as stored."""
    bpy, used, _m = reg_scene
    s = bpy.context.scene.facetissue
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    skin = md.world_vertices(s.ct_skin)
    truth = skin[used]  # where the face's vertices belong
    # The face's mesh: the truth moved by the inverse of a sheared affine.
    affine = np.eye(4)
    affine[:3, :3] = SHEAR
    affine[:3, 3] = (0.004, -0.003, 0.002)
    inv = np.linalg.inv(affine)
    md.set_vertices(s.face, truth @ inv[:3, :3].T + inv[:3, 3])
    s.face.matrix_world.identity()
    bpy.context.view_layer.update()
    s.register_mode = 'AFFINE'
    if operator == "align_landmarks":
        add_pairs(bpy, used, np.linspace(0, len(used) - 1, 8).astype(int))
        assert bpy.ops.facetissue.align_landmarks(mode='AFFINE') == {'FINISHED'}
    else:
        # A start 1 mm off: ICP in AFFINE mode recovers the shear.
        off = np.eye(4)
        off[:3, :3] = SHEAR
        off[:3, 3] = affine[:3, 3] + 0.001
        md.apply_transform(s.face, off)
        assert bpy.ops.facetissue.refine_icp(iterations=200) == {'FINISHED'}
    bpy.context.view_layer.update()
    world = md.world_vertices(s.face)
    err = np.linalg.norm(world - truth, axis=1)
    m = np.array(s.face.matrix_world)[:3, :3]
    print(f"AFFINE by {operator}: world vertices {err.max() * 1e6:.3f} um from the truth at "
          f"most; object scale {np.linalg.svd(m, compute_uv=False)}")
    limit = 1e-6 if operator == "align_landmarks" else 0.05e-3
    assert err.max() < limit
    # The object keeps a similarity: equal singular values, no shear left to lose.
    sv = np.linalg.svd(m, compute_uv=False)
    assert np.ptp(sv) < 1e-6 * sv.max()
    if operator == "align_landmarks":
        assert all(0 <= lm.residual < 1e-6 for lm in s.landmarks)


# -- a scan as a scanner delivers it (issue 19) ---------------------------------------------

def _turn(axis, degrees):
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]],
                 float)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def write_binary_ply(path, v, f, rgb):
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    vert = np.zeros(len(v), [("p", "<f4", 3), ("c", "u1", 3)])
    vert["p"], vert["c"] = v, rgb
    face = np.zeros(len(f), [("n", "u1"), ("i", "<i4", 3)])
    face["n"], face["i"] = 3, f
    with open(path, "wb") as fh:
        fh.write(header.encode())
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def write_binary_stl(path, v, f):
    """Every triangle on its own, as STL stores them (no shared vertices)."""
    tri = np.zeros(len(f), [("n", "<f4", 3), ("p", "<f4", (3, 3)), ("a", "<u2")])
    tri["p"] = v[f]
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    tri["n"] = n / np.linalg.norm(n, axis=1, keepdims=True)
    with open(path, "wb") as fh:
        fh.write(b"Face Tissue test scan".ljust(80, b" "))
        fh.write(np.uint32(len(f)).tobytes())
        fh.write(tri.tobytes())


def write_glb(path, v, f, uv, rgb):
    """A binary glTF of triangles that share no vertex (as a scanner's texture atlas splits
    them): ``v`` (N, 3) and ``f`` (F, 3) as the file holds them (glTF: Y up), ``uv`` and
    ``rgb`` (linear, 0-1) per corner (F, 3, 2) and (F, 3, 3)."""
    import json

    pos = np.ascontiguousarray(v[f].reshape(-1, 3), "<f4")
    tex = np.ascontiguousarray(uv.reshape(-1, 2), "<f4")
    col = np.ascontiguousarray(rgb.reshape(-1, 3), "<f4")
    blobs = [pos.tobytes(), tex.tobytes(), col.tobytes()]
    offsets = np.cumsum([0] + [len(b) for b in blobs])
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "scan"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1,
                                                   "COLOR_0": 2}}]}],
        "buffers": [{"byteLength": int(offsets[-1])}],
        "bufferViews": [{"buffer": 0, "byteOffset": int(o), "byteLength": len(b)}
                        for o, b in zip(offsets, blobs)],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": len(tex), "type": "VEC2"},
            {"bufferView": 2, "componentType": 5126, "count": len(col), "type": "VEC3"}],
    }
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = b"".join(blobs)
    with open(path, "wb") as fh:
        fh.write(b"glTF" + np.array([2, 12 + 8 + len(text) + 8 + len(body)], "<u4").tobytes())
        fh.write(np.array([len(text), 0x4E4F534A], "<u4").tobytes() + text)
        fh.write(np.array([len(body), 0x004E4942], "<u4").tobytes() + body)


@pytest.fixture
def head_scene(bpy_scene):
    """The face-like head of tests/scan_cases.py as the CT skin (no turn maps it onto
    itself, so the scan's true place is known)."""
    import scan_cases as sc

    bpy = bpy_scene
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    sv, sf = sc.skin_mesh()
    skin = bpy.data.objects.new("CT Skin", md.mesh_from_arrays("CT Skin", sv, sf))
    bpy.context.scene.collection.objects.link(skin)
    bpy.context.scene.facetissue.ct_skin = skin
    return bpy, md


@pytest.mark.slow
def test_a_binary_ply_in_metres_y_up_turned_with_a_hole_and_a_loose_piece(head_scene,
                                                                        tmp_path):
    import scan_cases as sc

    bpy, md = head_scene
    v, f = sc.face_scan()  # with the hole under the nose
    # a loose piece below the chin: a small disc, not joined to the face
    disc_u, disc_f = sc.sphere_grid(12, 6)
    disc = disc_u * [0.01, 0.01, 0.002] + [0.0, -0.10, -0.12]
    verts = np.concatenate([v, disc])
    faces = np.concatenate([f, disc_f + len(v)])
    # Y up (the file's +Y is the head's up), turned 40 deg about up, 12 about the side,
    # 1.5 m from the origin: the file's frame from the CT's
    y_up = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    r = _turn((1, 0, 0), 12) @ _turn((0, 1, 0), 40) @ y_up
    shift = np.array([0.9, 1.1, -0.5])
    path = tmp_path / "scan.ply"
    rgb = np.full((len(verts), 3), (200, 150, 120))
    write_binary_ply(path, verts @ r.T + shift, faces, rgb)
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    print(s.scan_report)
    assert ": m)" in s.scan_report and "dropped 1 loose piece" in s.scan_report
    scan = s.scan
    assert len(scan.data.vertices) == len(v)
    assert scan.data.color_attributes  # the colours came with it
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    print(s.scan_report)
    assert "global search" in s.scan_report
    # Blender's PLY importer keeps the file's axes: the truth is the inverse of r, shift
    world = md.world_vertices(scan)
    local = md.mesh_vertices(scan.data).astype(np.float64)
    truth = (local - shift) @ r  # back to the CT
    median, p95 = placement_error(world, truth, "binary PLY")
    # measured 0.0020 / 0.0029 mm, in bpy 5.0 and Blender 4.3 alike (the goal 0.3 / 0.6)
    assert median < 0.0026e-3 and p95 < 0.0035e-3


def test_a_scan_registers_from_pairs_in_a_csv(head_scene, tmp_path):
    """Issue 19: with 3 or more pairs (scan points as imported, CT points in mm) the
    registration starts from their fit, not from a search. Truth: the pose drawn. Too few
    pairs, or a file without the scan's columns, are refused and nothing moves."""
    import scan_cases as sc

    bpy, md = head_scene
    v, f = sc.face_scan(160, 80, upper_only=True)
    pose = sc.random_pose(np.random.default_rng(31))
    q = sc.apply(pose, v) * 1000  # the file in mm; Blender's PLY importer keeps its axes
    path = tmp_path / "scan.ply"
    write_binary_ply(path, q, f, np.full((len(v), 3), 180))
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    picks = np.linspace(0, len(v) - 1, 4).astype(int)
    local = md.mesh_vertices(s.scan.data).astype(np.float64)
    # picked by hand, as an artist clicks: the scan's vertex, the skin 0.5 mm off
    ct_mm = v[picks] * 1000 + [0.3, -0.4, 0.0]
    rows = ["scan_x,scan_y,scan_z,ct_x,ct_y,ct_z"] + [
        ",".join(f"{c:.6f}" for c in (*local[i], *ct_mm[k])) for k, i in enumerate(picks)]
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(rows) + "\n")
    before = np.array(s.scan.matrix_world)
    for bad, match in ((rows[:3], "2 landmark pairs, at least 3"),
                       ([rows[0].replace("scan_", "face_")] + rows[1:], "columns scan_x")):
        wrong = tmp_path / "wrong.csv"
        wrong.write_text("\n".join(bad) + "\n")
        with pytest.raises(RuntimeError, match=match):
            bpy.ops.facetissue.register_scan(pairs_file=str(wrong))
        np.testing.assert_array_equal(np.array(s.scan.matrix_world), before)
    assert bpy.ops.facetissue.register_scan(pairs_file=str(pairs)) == {'FINISHED'}
    print(s.scan_report)
    assert "from 4 pairs" in s.scan_report
    median, p95 = placement_error(md.world_vertices(s.scan), v, "from pairs")
    # measured 0.0032 / 0.0046 mm (the goal 0.3 / 0.6)
    assert median < 0.004e-3 and p95 < 0.006e-3


@pytest.mark.slow  # measured 5.5 s (49 s before the search was sped up): it all runs
def test_a_sphere_is_refused_and_nothing_moves(head_scene, tmp_path):
    import scan_cases as sc

    bpy, md = head_scene
    u, f = sc.sphere_grid(40, 20)
    path = tmp_path / "ball.ply"
    write_binary_ply(path, u * 0.045 + [0.3, 1.2, 0.1], f, np.zeros((len(u), 3)))
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    before = np.array(s.scan.matrix_world)
    with pytest.raises(RuntimeError, match=r"ball does not fit the CT skin"):
        bpy.ops.facetissue.register_scan()
    np.testing.assert_array_equal(np.array(s.scan.matrix_world), before)


@pytest.mark.slow
def test_a_textured_obj_in_mm_facing_away_upper_face_only(head_scene, tmp_path):
    import scan_cases as sc
    from PIL import Image

    bpy, md = head_scene
    v, f = sc.face_scan(upper_only=True)
    uv = (v[:, [0, 2]] - v[:, [0, 2]].min(axis=0)) / np.ptp(v[:, [0, 2]], axis=0)
    r = _turn((0, 1, 0), 180) @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # Y up
    shift = np.array([120.0, -40.0, 900.0])  # mm
    vs = v @ r.T * 1000 + shift
    img = np.zeros((64, 64, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, 64).astype(np.uint8)[None]
    Image.fromarray(img).save(tmp_path / "scan.png")
    (tmp_path / "scan.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd scan.png\n")
    with open(tmp_path / "scan.obj", "w") as fh:
        fh.write("mtllib scan.mtl\nusemtl skin\n")
        fh.writelines(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in vs)
        fh.writelines(f"vt {a:.6f} {b:.6f}\n" for a, b in uv)
        fh.writelines(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in f)
    assert bpy.ops.facetissue.import_scan(filepath=str(tmp_path / "scan.obj")) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    assert ": mm)" in s.scan_report and "texture" in s.scan_report
    before = md.world_vertices(s.scan)
    # Blender's OBJ importer turns the file's (x, y, z) to (x, -z, y)
    file_xyz = np.stack([before[:, 0], before[:, 2], -before[:, 1]], axis=1) * 1000
    truth = (file_xyz - shift) @ r / 1000
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    print(s.scan_report)
    median, p95 = placement_error(md.world_vertices(s.scan), truth, "textured OBJ")
    # measured 0.0020 / 0.0027 mm, in bpy 5.0 and Blender 4.3 alike (the goal 0.3 / 0.6)
    assert median < 0.0026e-3 and p95 < 0.0033e-3


# STL and glTF: formats that split the surface (STL every triangle, glTF at UV seams; a
# scanner's atlas has many), in a random pose and unit. Truth: the pose the test drew.
UNIT_OF = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# Blender's importers: STL keeps the file's axes, glTF turns its Y up into Z up
TO_BLENDER = {"stl": np.eye(3), "glb": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])}


def _scan_colour(p):
    """A colour (linear, 0-1) of CT-frame points: a gradient, so a corner's is known."""
    return np.clip((p - [-0.08, -0.11, -0.1]) / 0.2, 0.0, 1.0)


def _scan_uv(p, right):
    """UVs of CT-frame points, two islands (the face's halves): the midline a seam."""
    uv = (p[:, [0, 2]] + 0.1) / 0.2 * [0.5, 1.0]
    return uv + np.where(right, 0.5, 0.0)[:, None] * [1.0, 0.0]


def _write_split_scan(kind, folder, seed):
    """The face-front scan with its hole under the nose and a loose disc below the chin,
    posed and scaled at random, as ``kind`` (stl or glb): (path, pose, unit, face vertices)."""
    import scan_cases as sc

    rng = np.random.default_rng(seed)
    v, f = sc.face_scan()
    disc_u, disc_f = sc.sphere_grid(12, 6)
    verts = np.concatenate([v, disc_u * [0.01, 0.01, 0.002] + [0.0, -0.10, -0.12]])
    faces = np.concatenate([f, disc_f + len(v)])
    pose = sc.random_pose(rng)
    unit = str(rng.choice(list(UNIT_OF)))
    q = sc.apply(pose, verts) / UNIT_OF[unit]  # the file's coordinates
    path = folder / f"scan.{kind}"
    if kind == "stl":
        write_binary_stl(path, q, faces)
    else:
        corners = verts[faces]
        right = np.repeat(corners.mean(axis=1)[:, 0] > 0, 3)
        uv = _scan_uv(corners.reshape(-1, 3), right) * [1.0, -1.0] + [0.0, 1.0]  # glTF's V
        write_glb(path, q, faces, uv, _scan_colour(corners.reshape(-1, 3)))
    return path, pose, unit, v


def _truth(world, kind, pose):
    """Where the imported vertices (world, metres) belong on the CT: the drawn pose undone."""
    q = world @ TO_BLENDER[kind]  # back to the file's axes (the inverse of a rotation)
    return (q - pose[:3, 3]) @ pose[:3, :3]


@pytest.mark.parametrize("kind,seed", [("stl", 11), ("glb", 12)])
def test_a_split_scan_is_one_piece_again_with_its_uvs_and_colours(head_scene, tmp_path, kind,
                                                                 seed):
    import scan_cases as sc

    bpy, md = head_scene
    path, pose, unit, v = _write_split_scan(kind, tmp_path, seed)
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    print(f"{kind} in {unit}: {s.scan_report}")
    assert f": {unit})" in s.scan_report and "dropped 1 loose piece" in s.scan_report
    me = s.scan.data
    # every vertex of the face once: the soup joined, the disc gone, nothing else merged
    assert len(me.vertices) == len(v) and len(me.polygons) == len(sc.face_scan()[1])
    truth = _truth(md.world_vertices(s.scan), kind, pose)
    from scipy.spatial import cKDTree

    d, _i = cKDTree(v).query(truth)
    assert d.max() < 1e-6  # each at one of the face's own vertices (float32 in the file)
    if kind == "glb":
        assert "joined" in s.scan_report
        loops, _starts = md.mesh_polygons(me)
        p = truth[loops]
        right = np.repeat(p.reshape(-1, 3, 3).mean(axis=1)[:, 0] > 0, 3)
        # the seam's corners keep their own island's UVs, every corner its colour
        np.testing.assert_allclose(md.uv_array(me), _scan_uv(p, right), atol=1e-5)
        colour = me.color_attributes.active_color
        assert colour.domain == 'CORNER'
        rgba = np.empty(len(colour.data) * 4, np.float32)
        colour.data.foreach_get("color", rgba)
        np.testing.assert_allclose(rgba.reshape(-1, 4)[:, :3], _scan_colour(p), atol=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("kind,seed", [("stl", 21), ("glb", 22)])
def test_a_split_scan_registers_from_a_random_pose_and_unit(head_scene, tmp_path, kind, seed):
    bpy, md = head_scene
    path, pose, unit, _v = _write_split_scan(kind, tmp_path, seed)
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    s = bpy.context.scene.facetissue
    assert f": {unit})" in s.scan_report
    truth = _truth(md.world_vertices(s.scan), kind, pose)
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    print(s.scan_report)
    assert "global search" in s.scan_report
    median, p95 = placement_error(md.world_vertices(s.scan), truth, f"{kind} in {unit}")
    # measured 0.0021 / 0.0030 (STL), 0.0019 / 0.0030 mm (glTF), in bpy 5.0 and Blender 4.3
    assert median < 0.0026e-3 and p95 < 0.0036e-3


@pytest.mark.parametrize("kind", ["glb", "stl", "obj"])
def test_a_face_from_a_splitting_format_is_one_surface_again(bpy_scene, tmp_path, kind):
    """A face given as glTF or STL (every triangle on its own, as these formats split a
    mesh) is joined where its file split it; an OBJ face keeps its vertices as made,
    coincident ones too (a closed mouth's lips can be)."""
    import scan_cases as sc

    bpy = bpy_scene
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    v, f = sc.face_scan()
    path = tmp_path / f"face.{kind}"
    if kind == "glb":
        corners = v[f].reshape(-1, 3)
        right = np.repeat(v[f].mean(axis=1)[:, 0] > 0, 3)
        write_glb(path, v[:, [0, 2, 1]] * [1, 1, -1], f,
                  _scan_uv(corners, right) * [1.0, -1.0] + [0.0, 1.0], _scan_colour(corners))
    elif kind == "stl":
        write_binary_stl(path, v, f)
    else:  # two coincident vertices: one corner of the first triangle copied
        copy = np.concatenate([v, v[f[0, :1]]])
        faces = f.copy()
        faces[0, 0] = len(v)
        path.write_text("".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in copy)
                        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    assert bpy.ops.facetissue.import_scan(filepath=str(path), role='FACE', units='METERS',
                                          ) == {'FINISHED'}
    me = bpy.context.scene.facetissue.face.data
    assert len(me.polygons) == len(f)
    assert len(me.vertices) == len(v) + (kind == "obj")
    # one surface: every inner edge has two triangles (a split file would give none)
    tris = md.mesh_triangles(me)
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _u, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).mean() > 0.9
    if kind == "glb":  # the seam's corners keep their own island's UVs
        loops, _starts = md.mesh_polygons(me)
        p = md.world_vertices(bpy.context.scene.facetissue.face)[loops]
        right = np.repeat(p.reshape(-1, 3, 3).mean(axis=1)[:, 0] > 0, 3)
        np.testing.assert_allclose(md.uv_array(me), _scan_uv(p, right), atol=1e-5)
