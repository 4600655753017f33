"""A face from the skull alone in Blender: the operator, its pegs as Empties the face
follows, the reconstruct command with its peg table, and a CT without bone refused."""

import csv

import numpy as np
import pytest
from conftest import ROOT, SHARED_DATA, SIEMENS_DICOM, core, ft

pytestmark = pytest.mark.bpy
MM = 1e-3
MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"


def ops(name):
    return __import__(f"{ft.__name__}.operators.{name}", fromlist=["x"])


def md():
    return __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])


def stripped(vol, below: float = 200.0):
    """The CT stripped to its bone: everything under ``below`` HU set to air."""
    hu = np.where(vol.hu < below, np.int16(-1000), vol.hu).astype(np.int16)
    return core.volume.Volume(hu, vol.index_to_world, vol.source + " (bone only)",
                              vol.description, [], vol.calibrated, vol.calibration)


def write_ct(vol, folder):
    core.progress.run(core.phantom.write_dicom_series(vol, str(folder)))
    return folder


def face_distances(face_world, tris, skin_v, skin_t):
    """Distance of the face's inner vertices to a true skin (closest points on its mesh)."""
    inner = core.adaptation.inner_vertices(tris, len(face_world))
    closest = core.geometry.closest_on_mesh(skin_v, skin_t, candidates=8)
    tri, bary = closest(face_world[inner])
    q = np.einsum("kj,kjc->kc", bary, skin_v[skin_t[tri]])
    return np.linalg.norm(face_world[inner] - q, axis=1), q


def small_ct(folder, bead_hu: float | None):
    """A 64 mm cube of soft tissue (a 12 mm bead of bone in it, or none): a CT with no
    skull."""
    n = 48
    idx = np.indices((n, n, n)).transpose(1, 2, 3, 0) - n / 2
    r = np.linalg.norm(idx, axis=-1) * 1.33
    hu = np.where(r < 28, 40, -1000).astype(np.int16)
    if bead_hu is not None:
        hu[r < 6] = bead_hu
    a = np.diag([1.33e-3, 1.33e-3, 1.33e-3, 1.0])
    return write_ct(core.volume.Volume(hu, a, "no skull", "a CT without a skull"), folder)


def test_a_ct_without_bone_or_skull_is_refused(registered, tmp_path):
    """No bone: the command says so, exits 1 and writes no .blend and no peg table."""
    face = tmp_path / "face.obj"
    face.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    main = ops("pipeline").main
    for bead, said in ((None, "no bone surface"), (800, "no skull")):
        ct = small_ct(tmp_path / f"ct{bead}", bead)
        out = tmp_path / f"out{bead}.blend"
        messages = []
        log = ops("pipeline")._log
        ops("pipeline")._log = messages.append
        try:
            code = main(["reconstruct", "--ct", str(ct), "--face", str(face), "--out", str(out)])
        finally:
            ops("pipeline")._log = log
        assert code == 1
        assert not out.exists() and not (tmp_path / f"out{bead}_thickness.csv").exists()
        assert any(said in m and "bone" in m for m in messages), messages
    assert main(["reconstruct", "--ct", str(ct), "--face", str(face)]) == 2  # no --out


def csv_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def bone_only_face(bpy, ct_path, tmp_path, name):
    """A CT stripped to its bone, MediaPipe's face rebuilt on it by the reconstruct
    command: (its distances to the CT's own skin (from the full CT), the best constant
    depth over that bone for the same skin points and the share it puts within 2.5 mm)."""
    full = core.progress.run(core.ct_import.import_ct(str(ct_path), target_faces=100000))
    skin_v, skin_t = full.skin.vertices.astype(np.float64), full.skin.faces.astype(np.int64)
    ct = write_ct(stripped(full.volume), tmp_path / "bone")
    out = tmp_path / f"{name}.blend"
    code = ops("pipeline").main(["reconstruct", "--ct", str(ct), "--face", str(MEDIAPIPE_OBJ),
                                 "--out", str(out)])
    assert code == 0 and out.exists()
    rows = csv_rows(tmp_path / f"{name}_thickness.csv")
    assert len(rows) == 16 and all(r["source"].startswith("Hona and Stephan") for r in rows)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    s = bpy.context.scene.facetissue
    m = md()
    world, tris = m.world_vertices(s.face).astype(np.float64), m.mesh_triangles(s.face.data)
    d, on_skin = face_distances(world, tris, skin_v, skin_t)
    stats = core.reconstruction.distance_stats(d)
    # The yardstick: the best constant depth over this bone for the same skin points.
    ev, et = m.world_mesh(s.exo_surface)
    ev, et = ev.astype(np.float64), et.astype(np.int64)
    closest = core.geometry.closest_on_mesh(ev, et, 8)
    tri, bary = closest(on_skin)
    foot = np.einsum("kj,kjc->kc", bary, ev[et[tri]])
    offset, share = core.reconstruction.best_constant_offset(
        np.linalg.norm(on_skin - foot, axis=1) / MM)
    print(f"{name} bone only: {stats.text()}; best constant offset {offset:.2f} mm puts "
          f"{share:.0%} within 2.5 mm")
    pegs = [o for o in bpy.data.collections["FT Pegs"].objects]
    assert len(pegs) == 16 and s.tissue is not None
    return stats, offset, share, (skin_v, skin_t)


def oracle_pegs(bpy, skin_v, skin_t):
    """Each peg's tip moved along its arrow to the true skin (a ray from its foot onto
    the CT's own skin), the face reconstructed again: (its distances' stats, the pegs
    whose ray met the skin)."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    tree = BVHTree.FromPolygons(skin_v.tolist(), skin_t.tolist())
    moved = 0
    for peg in bpy.data.collections["FT Pegs"].objects:
        foot = np.array(peg["ft_foot"])
        out = np.array(peg.matrix_world.translation) - foot
        out /= np.linalg.norm(out)
        hit = tree.ray_cast(Vector(foot), Vector(out))[0]
        if hit is not None:
            peg.location = np.array(hit).tolist()
            moved += 1
    bpy.context.view_layer.update()
    assert bpy.ops.facetissue.reconstruct_face() == {'FINISHED'}
    s, m = bpy.context.scene.facetissue, md()
    world, tris = m.world_vertices(s.face).astype(np.float64), m.mesh_triangles(s.face.data)
    return core.reconstruction.distance_stats(face_distances(world, tris, skin_v, skin_t)[0]), \
        moved


@pytest.mark.slow
@pytest.mark.data(SIEMENS_DICOM, MEDIAPIPE_OBJ)
def test_siemens_bone_only_gives_its_face_back(registered, tmp_path):
    """The Siemens phantom's CT stripped to its bone, MediaPipe's face rebuilt on it,
    against the phantom's own skin from the full CT."""
    stats, offset, share, _skin = bone_only_face(registered, SIEMENS_DICOM, tmp_path, "siemens")
    # Measured: median 4.01 mm, 33% within 2.5 mm, 90% 9.90 mm; the best constant offset
    # (9.25 mm) 53% (at stop 27: 4.25 mm, 33%, 9.95 mm; 9.00 mm, 52%). Far from the
    # issue's goal (1.5 mm, 80%): this phantom's tissue is not the T-Table's (zygion
    # 3.3 mm against 7.5, gonion 4-7 against 12.5) and its thin nasal and orbital bones do
    # not survive the bone threshold (nasion and rhinion 14 mm over the closed
    # exo-surface, against 6 and 3). Pinned so that a change shows.
    assert 3.85 * MM < stats.median < 4.2 * MM and 0.31 < stats.within < 0.35
    assert 9.0 <= offset <= 9.5 and 0.51 < share < 0.55


@pytest.mark.slow
@pytest.mark.data(MEDIAPIPE_OBJ)
def test_a_real_heads_bone_gives_its_face_back(registered, tmp_path):
    """A real human head (VTK's headsq, a quarter of its resolution: tests/data) stripped
    to its bone, MediaPipe's face rebuilt on it, against that head's own skin."""
    ct = ROOT / "tests" / "data" / "headsq_quarter_raw.nrrd"
    stats, offset, share, skin = bone_only_face(registered, ct, tmp_path, "headsq")
    # Measured: median 2.20 mm, 55% within 2.5 mm, 90% 4.67 mm (published computer
    # reconstructions: 54-77% within 2.5 mm); the best constant offset (6.0 mm) 50%. The
    # issue's goal (1.5 mm, 80%) is not met: the errors are of shape, not of depth (their
    # signed median +0.7 mm, the 10th and 90th percentiles -3.7 and +3.5 mm).
    assert 2.1 * MM < stats.median < 2.3 * MM and 0.53 < stats.within < 0.57
    assert 4.5 * MM < stats.p90 < 4.85 * MM
    assert 5.75 <= offset <= 6.25 and 0.48 < share < 0.52
    # The table's depths are most of it: with every peg at this head's own depth (an
    # oracle; gnathion's ray misses the skin), the face comes to 1.51 mm, 74%, 4.10 mm.
    oracle, moved = oracle_pegs(registered, *skin)
    print(f"headsq, pegs at the true depths: {oracle.text()}")
    assert moved == 15
    assert 1.45 * MM < oracle.median < 1.57 * MM and 0.72 < oracle.within < 0.76


@pytest.fixture
def skull_scene(bpy_scene, phantom_import):
    """The synthetic phantom's bone and exo-surface, and the synthetic generic face (in
    centimetres) with its landmark vertex groups, in a scene."""
    import test_reconstruction as tr

    bpy = bpy_scene
    m, roles = md(), __import__(f"{ft.__name__}.scene.roles", fromlist=["x"])
    attributes = __import__(f"{ft.__name__}.scene.attributes", fromlist=["x"])
    hm, exo_surface = core.heightmap, core.exo_surface
    v, f = phantom_import.bone.vertices.astype(np.float64), phantom_import.bone.faces
    frame = hm.frame_for(v, 256, 256, hm.least_shadowed_center(v, f))
    ev, et, _ = exo_surface.exo_surface(hm.radial_map(v, f, frame), frame)
    s = bpy.context.scene.facetissue
    for role, name, verts, tris in (("ct_bone", "bone", v, f), ("exo_surface", "exo", ev, et)):
        roles.put_mesh(bpy.context, role, name, m.mesh_from_arrays(name, verts, tris))
    local, tris, sites = tr.generic_face()
    face = bpy.data.objects.new("generic face", m.mesh_from_arrays("face", local, tris))
    bpy.context.scene.collection.objects.link(face)
    face.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    for lm in core.landmarks.T_TABLE:
        attributes.set_vertex_group(face, lm.abbreviation,
                                    [i for st in sites if st.abbreviation == lm.abbreviation
                                     for i in st.vertices])
    s.face = face
    return bpy, s


@pytest.mark.slow
def test_pegs_are_empties_the_face_follows(skull_scene, phantom, tmp_path):
    bpy, s = skull_scene
    m = md()
    table = tmp_path / "pegs.csv"
    assert bpy.ops.facetissue.reconstruct_face(filepath=str(table)) == {'FINISHED'}
    pegs = {o["ft_peg"]: o for o in bpy.data.collections["FT Pegs"].objects}
    assert len(pegs) == 16 and all(o.type == 'EMPTY' for o in pegs.values())
    first = m.world_vertices(s.face).astype(np.float64)
    rows = {r["landmark"]: r for r in csv_rows(table)}
    assert set(rows) == set(pegs) and float(rows["pg"]["value_mm"]) == 11.0
    # the face passes (nearly) through every peg's tip
    pg = int(s.face.vertex_groups["pg"].index)
    vertex = [v.index for v in s.face.data.vertices
              if any(g.group == pg for g in v.groups)][0]
    tip = np.array(pegs["pg"].location)
    assert np.linalg.norm(first[vertex] - tip) < 1.5 * MM
    # The artist pulls the chin's peg 6 mm out along its arrow and runs again.
    arrow = np.array(pegs["pg"].matrix_world.to_3x3().col[2])  # points to the bone
    pegs["pg"].location = tuple(tip - arrow * 6 * MM)
    bpy.context.view_layer.update()
    assert bpy.ops.facetissue.reconstruct_face(filepath=str(table)) == {'FINISHED'}
    again = m.world_vertices(s.face).astype(np.float64)
    moved = np.linalg.norm(again - first, axis=1)
    rows = {r["landmark"]: r for r in csv_rows(table)}
    print(f"chin peg +6 mm: chin vertex moved {moved[vertex] / MM:.2f} mm, glabella "
          f"{moved[int(np.argmin(np.abs(first[:, 2] - first[vertex, 2] - 0.1)))] / MM:.2f} mm; "
          f"value {rows['pg']['value_mm']} ({rows['pg']['source']})")
    assert rows["pg"]["source"] == "peg moved by the artist"
    assert abs(float(rows["pg"]["value_mm"]) - 17.0) < 0.3
    assert 4.5 * MM < moved[vertex] < 7 * MM
    far = np.linalg.norm(first - first[vertex], axis=1) > 60 * MM
    assert np.median(moved[far]) < 0.5 * MM  # the brow stays
    # the rest stay where the table put them
    assert all(r["source"].startswith("Hona") for k, r in rows.items() if k != "pg")
    # the face carries its tissue like any other
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    assert s.tissue is not None and len(s.tissue.data.polygons) > 0
    # saved and opened again: the pegs are objects, still where the artist left them
    path = tmp_path / "rebuilt.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    pegs = {o["ft_peg"]: o for o in bpy.data.collections["FT Pegs"].objects}
    assert np.linalg.norm(np.array(pegs["pg"].location) - (tip - arrow * 6 * MM)) < 1e-6
