"""The subject's face in Blender: scans through Blender's importers, the generic face
adapted onto the CT skin or a scan, the scan's colour on the face, thickness at the
landmarks against the CT and the table, and bad input."""

import re
import sys

import numpy as np
import pytest
from conftest import (
    ROOT,
    SHARED_DATA,
    SIEMENS_DICOM,
    core_module,
    ft,
    scene_snapshot,
)

sys.path.insert(0, str(ROOT / "demo"))
import synthetic_scan  # noqa: E402

pytestmark = pytest.mark.bpy
MM = 1e-3
MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"
needs_siemens = pytest.mark.data(SIEMENS_DICOM, MEDIAPIPE_OBJ)


def md():
    return __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])


def core(name):
    return core_module(name)


def module(name):
    return __import__(f"{ft.__name__}.{name}", fromlist=["x"])


def ops(name):
    return __import__(f"{ft.__name__}.operators.{name}", fromlist=["x"])


@pytest.fixture(scope="session")
def siemens_face(registered, tmp_path_factory):
    """A .blend: the Siemens CT, its exo-surface, MediaPipe's face placed by ICP from a
    start centred on the skin (as the pipeline places it), not adapted."""
    bpy = registered
    path = tmp_path_factory.mktemp("siemens") / "placed.blend"
    bpy.ops.wm.read_homefile(use_empty=True)
    s = bpy.context.scene.facetissue
    assert bpy.ops.facetissue.import_ct(filepath=str(SIEMENS_DICOM)) == {'FINISHED'}
    bpy.ops.facetissue.height_map()
    bpy.ops.facetissue.suggest_bad_mask()
    bpy.ops.facetissue.build_exo_surface(fill='BIHARMONIC')
    assert bpy.ops.facetissue.import_scan(filepath=str(MEDIAPIPE_OBJ), role='FACE') \
        == {'FINISHED'}
    ops("pipeline").centre_on(s.face, s.ct_skin)
    assert bpy.ops.facetissue.refine_icp(iterations=50) == {'FINISHED'}
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def open_blend(bpy, path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.context.scene.facetissue


def polygons(me):
    loops, starts = md().mesh_polygons(me)
    return loops.copy(), starts.copy()


def fit_metrics(face, target):
    """What the issue measures, from the mesh as stored: distance of the inner vertices to
    the target (an independent BVH closest point), flips and edge lengths against the
    generic shape (the FT Generic key)."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    m = md()
    tris = m.mesh_triangles(face.data)
    generic = m.key_coordinates(face.data.shape_keys.key_blocks["FT Generic"])
    adapted = m.mesh_vertices(face.data)
    world = m.world_vertices(face)
    tree = BVHTree.FromPolygons(m.world_vertices(target).tolist(),
                                m.mesh_triangles(target.data).tolist())
    inner = core("adaptation").inner_vertices(tris, len(world))
    d = np.array([(tree.find_nearest(Vector(p))[0] - Vector(p)).length for p in world[inner]])
    edges = core("prisms").topology(tris, len(world)).edges
    ratio = core("adaptation").edge_ratios(generic, adapted, edges)
    flips = core("adaptation").flipped_triangles(generic.astype(np.float64),
                                                 adapted.astype(np.float64), tris)
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "flipped": int(flips.sum()), "edges_in_range": float(np.mean((ratio >= 0.5)
                                                                         & (ratio <= 2.0)))}


def check_fit(face, target, before, label):
    loops, starts, uv, groups = before
    r = fit_metrics(face, target)
    print(f"{label}: distance median {r['median'] / MM:.3f} mm, 95% {r['p95'] / MM:.3f} mm, "
          f"{r['flipped']} flipped, {r['edges_in_range']:.2%} of edges in 0.5x-2x")
    assert r["median"] <= 0.5 * MM and r["p95"] <= 1.5 * MM
    assert r["flipped"] == 0 and r["edges_in_range"] >= 0.99
    me = face.data
    now = polygons(me)
    np.testing.assert_array_equal(now[0], loops)
    np.testing.assert_array_equal(now[1], starts)
    np.testing.assert_array_equal(md().uv_array(me), uv)
    assert [vg.name for vg in face.vertex_groups] == groups
    return r


def import_skin_scan(bpy, s, folder, fmt="obj", **options):
    """A synthetic scan of the scene's own CT skin (tests/synthetic_scan.py), written to
    ``folder`` and imported: the truth is the skin and the scanner's frame."""
    m = md()
    path = synthetic_scan.make_scan(ft, m.world_vertices(s.ct_skin),
                                    m.mesh_triangles(s.ct_skin.data), folder, fmt, **options)
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    return path


def reflectance_and_uvs(image, face):
    """The image's (H, W, 3) colours (float64) and each face vertex's UV (a seam's vertex
    takes one of its corners')."""
    w, h = image.size
    px = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(px)
    me = face.data
    corner_vertex = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", corner_vertex)
    vertex_uv = np.zeros((len(me.vertices), 2))
    vertex_uv[corner_vertex] = md().uv_array(me)
    return px.reshape(h, w, 4)[..., :3].astype(np.float64), vertex_uv


def face_state(face):
    return (*polygons(face.data), md().uv_array(face.data), [vg.name for vg in face.vertex_groups])


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_mediapipe_face_adapted_onto_the_ct_skin(bpy_scene, siemens_face):
    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    face = s.face
    assert face.data.uv_layers.keys() == ["UVMap"]  # Blender's importer kept the UVs
    assert bpy.ops.facetissue.add_landmark_groups() == {'FINISHED'}
    before = face_state(face)
    placed = md().world_vertices(face)
    assert bpy.ops.facetissue.adapt_face(target='CT_SKIN') == {'FINISHED'}
    r = check_fit(face, s.ct_skin, before, "MediaPipe onto the Siemens CT skin")
    # Pinned from this data (measured: 0.028 / 0.74 mm, every edge in range), so a
    # regression shows.
    # measured 0.028 / 0.737 mm
    assert r["median"] < 0.035 * MM and r["p95"] < 0.8 * MM and r["edges_in_range"] == 1.0
    # The shape before adaptation is the FT Generic key, where the start placed it.
    key = face.data.shape_keys.key_blocks["FT Generic"]
    assert key.value == 0.0
    generic_world = md().to_world(face, md().key_coordinates(key))
    moved = core("registration").fit_transform(placed, generic_world, "SIMILARITY")
    assert moved.residuals.max() < 1e-6  # the generic shape, only placed again (by ICP)
    assert "distance to the target median" in s.adapt_report and "->" in s.adapt_report
    assert "ft_skin_normal" in face.data.attributes
    # Blending back: the key's slider; restoring: the generic shape is the mesh again.
    assert bpy.ops.facetissue.restore_generic_face() == {'FINISHED'}
    np.testing.assert_allclose(md().world_vertices(face), generic_world, atol=1e-6)
    assert face.data.shape_keys is None


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_thickness_at_the_landmarks_is_the_cts_own(bpy_scene, siemens_face):
    """The tissue at each landmark against the CT measured skin-to-bone along the skin's
    normal. The truth is the bone mesh alone: where that ray meets no bone within 40 mm
    (the nasal aperture, where the exo-surface closes the hole), the landmark is left out."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    assert bpy.ops.facetissue.adapt_face(target='CT_SKIN') == {'FINISHED'}
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    m = md()
    thickness = np.linalg.norm(np.diff(m.mesh_vertices(s.tissue.data).reshape(2, -1, 3),
                                       axis=0)[0], axis=1)
    bone = BVHTree.FromPolygons(m.world_vertices(s.ct_bone).tolist(),
                                m.mesh_triangles(s.ct_bone.data).tolist())
    skin = core("adaptation").mesh_target(m.world_vertices(s.ct_skin),
                                         m.mesh_triangles(s.ct_skin.data))
    face_world = m.world_vertices(s.face)
    errors, left_out = {}, []
    for site in core("landmarks").sites_from_mediapipe():
        i = site.vertices[0]
        hit = skin(face_world[[i]])
        p, n = Vector(hit.points[0]), Vector(hit.normals[0])
        to_bone = bone.ray_cast(p - n * 1e-5, -n, 0.04)
        if to_bone[0] is None:
            left_out.append(site.label)
            continue
        errors[site.label] = abs(thickness[i] - to_bone[3]) / MM
        print(f"{site.label:12s} tissue {thickness[i] / MM:6.2f} mm, CT {to_bone[3] / MM:6.2f} mm")
    print(f"landmark thickness against the CT's bone: {errors}; no bone under {left_out}")
    assert left_out == ["rhi", "mio (right)", "mio (left)"]
    # measured 0.75 mm at most (mid-supraorbital, left); the goal 1 mm. Menton, under the
    # chin, is 2.13 mm thin: the cylinder's radial rays graze the mandible's lower edge
    # there, and the exo-surface passes inside it (docs/limits.md).
    assert max(e for k, e in errors.items() if k != "me") < 0.8
    assert errors["me"] == pytest.approx(2.13, abs=0.15)


@pytest.mark.slow
@needs_siemens
def test_a_scan_registers_the_face_adapts_and_takes_its_colour(bpy_scene, siemens_face,
                                                              tmp_path):
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    m = md()
    import_skin_scan(bpy, s, tmp_path / "scan")
    scan = s.scan
    image_of = module("scene.materials").image_of
    assert scan.data.uv_layers and image_of(scan.data.materials[0]) is not None
    assert "mm" in s.scan_report and "a texture" in s.scan_report
    # The scanner's frame back to the CT's: the true placement is known.
    truth = synthetic_scan.scanner_to_ct() @ np.array(scan.matrix_world)
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    local = m.mesh_vertices(scan.data).astype(np.float64)
    err = np.linalg.norm(m.world_vertices(scan) - (local @ truth[:3, :3].T + truth[:3, 3]),
                         axis=1)
    print(f"scan registration: {np.median(err) / MM:.5f} mm median, {err.max() / MM:.5f} max "
          f"from the true placement; {s.scan_report}")
    assert err.max() < 0.001 * MM  # measured 0.00005 mm
    before = face_state(s.face)
    assert bpy.ops.facetissue.refine_icp(target='SCAN') == {'FINISHED'}
    assert bpy.ops.facetissue.adapt_face(target='SCAN') == {'FINISHED'}
    r = check_fit(s.face, scan, before, "MediaPipe onto the synthetic scan")
    # Past the scan's edge the face follows the CT skin (both are targets), and the scan
    # is that skin's own front: the union's truth is the skin.
    skin = fit_metrics(s.face, s.ct_skin)
    print(f"... and from the CT skin: {skin['median'] / MM:.3f} mm median, "
          f"{skin['p95'] / MM:.3f} mm 95%")
    # measured 0.026 / 0.753 mm from the scan, 0.030 / 0.794 mm from the skin (the issue
    # asks 0.3 / 1.0 mm where the scan covers)
    assert r["median"] < 0.035 * MM and r["p95"] < 0.8 * MM
    assert skin["median"] < 0.04 * MM and skin["p95"] < 0.85 * MM
    # The colour: at each landmark vertex the image holds the scan's colour at the scan's
    # closest point (found here by an exact closest-point query).
    assert bpy.ops.facetissue.transfer_reflectance(resolution=1024) == {'FINISHED'}
    image = bpy.data.images["FT Reflectance"]
    assert tuple(image.size) == (1024, 1024) and image.packed_file is not None
    px, vertex_uv = reflectance_and_uvs(image, s.face)
    me = s.face.data
    rf = core("reflectance")
    colours = module("scene.face").scan_colours(scan)
    sv = m.world_vertices(scan)
    tree = BVHTree.FromPolygons(sv.tolist(), colours.triangles.tolist())
    ids = [i for site in core("landmarks").sites_from_mediapipe() for i in site.vertices]
    fw = m.world_vertices(s.face)
    truth = []
    for i in ids:
        loc, _n, tri, _d = tree.find_nearest(Vector(fw[i]))
        bary = core("geometry").barycentric(np.array([loc]), sv[colours.triangles[[tri]]])
        truth.append(colours.at(np.array([tri]), bary)[0])
    delta = core("colour").delta_e(rf.bilinear(px, vertex_uv[ids]), np.array(truth))
    print(f"reflectance at the landmarks: Delta E 1976 max {delta.max():.2f}, "
          f"median {np.median(delta):.2f}; the worst at {np.array(ids)[np.argsort(delta)[-3:]]}"
          f" ({np.sort(delta)[-3:]})")
    # measured 0.49 (at MediaPipe vertex 18) / 0.09; a just noticeable
    # difference is 2.3
    assert delta.max() < 0.55 and np.median(delta) < 0.1
    assert s.face.data.materials[0].name == "FT Reflectance"
    # The tissue's outer faces wear the face's UVs and material.
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    tme = s.tissue.data
    f = len(m.mesh_triangles(me))
    assert tme.materials[0].name == "FT Reflectance" and "UVMap" in tme.uv_layers
    index = np.empty(len(tme.polygons), np.int32)
    tme.polygons.foreach_get("material_index", index)
    assert (index[:f] == 0).all() and (index[f:] == len(me.materials)).all()
    _v, face_loops, _p = m.loop_triangle_arrays(me)
    np.testing.assert_allclose(m.uv_array(tme)[:3 * f], m.uv_array(me)[face_loops.ravel()])
    # The adapted face has no fold (a fan no pillar can be in front of), and the tissue on
    # it is fixed: the mouth's corners crowd there, pillars 4 and 14 mm long side by side.
    fw, tris = m.world_vertices(s.face).astype(np.float64), m.mesh_triangles(me)
    assert core("prisms").fan_fronts(fw, tris)[0].min() > 0.02  # measured 0.033
    assert bpy.ops.facetissue.build_tissue(max_thickness=0.03) == {'FINISHED'}
    assert bpy.ops.facetissue.fix_inverted(method='LOCAL') == {'FINISHED'}
    print(f"the tissue on the scan's face: {s.tissue_report}")
    # measured 157 -> 0 (the count is the build's), none shortened (LOCAL's choices move
    # with rounding: docs/limits.md)
    fixed = re.match(r"(\d+) -> 0 inverted", s.tissue_report)
    assert fixed and abs(int(fixed[1]) - 157) <= 3
    shortened = re.search(r"(\d+) pillars shortened", s.tissue_report)
    assert shortened is None or int(shortened[1]) <= 20
    assert bpy.ops.facetissue.check_prisms() == {'FINISHED'}
    assert s.tissue_report.startswith("0 of 898 prisms inverted")


def _read_ascii_ply(path):
    """(vertices, (K, 3) colours 0-1, triangles) of the synthetic scan's ascii PLY."""
    lines = path.read_text().splitlines()
    n_v = int(next(x for x in lines if x.startswith("element vertex")).split()[-1])
    body = lines[lines.index("end_header") + 1:]
    vert = np.array([x.split() for x in body[:n_v]], np.float64)
    tris = np.array([x.split()[1:] for x in body[n_v:]], np.int64)
    return vert[:, :3], vert[:, 3:] / 255.0, tris


def _random_turn(rng, degrees):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


@pytest.mark.slow
@needs_siemens
def test_a_partial_scan_in_a_random_pose_covers_only_where_it_is(bpy_scene, siemens_face,
                                                               tmp_path):
    """Issue 19 on part of a face: the upper face only (no mouth, no chin), a hole at each
    eye, in millimetres, turned 35 degrees about a random axis 1.3 m off. Truth from the
    file itself: its vertices taken back to the CT, its colours as written. A face vertex
    is covered when the CT skin under it is on the scan (within 0.3 mm, 2 mm inside its
    edges), uncovered when the scan is 3 mm or more from that skin point."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree
    from scipy.spatial import cKDTree

    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    m = md()
    rng = np.random.default_rng(19)
    to_scanner = np.eye(4)
    to_scanner[:3, :3] = _random_turn(rng, 35.0)
    to_scanner[:3, 3] = rng.normal(size=3) / np.sqrt(3) * 1.3
    path = synthetic_scan.make_scan(ft, m.world_vertices(s.ct_skin),
                                    m.mesh_triangles(s.ct_skin.data), tmp_path / "part", "ply",
                                    to_scanner=to_scanner, upper_only=True, eye_holes=0.012)
    file_v, file_rgb, file_t = _read_ascii_ply(path)
    back = np.linalg.inv(to_scanner)
    true_v = file_v / 1000 @ back[:3, :3].T + back[:3, 3]
    assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
    assert ": mm)" in s.scan_report
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    print(s.scan_report)
    assert "global search" in s.scan_report
    # the scan where it belongs: each imported vertex at its file vertex taken back
    d_scan, _i = cKDTree(true_v).query(m.world_vertices(s.scan))
    print(f"partial scan: {np.median(d_scan) / MM:.4f} mm median, "
          f"{np.percentile(d_scan, 95) / MM:.4f} mm 95% from its true place")
    # measured 0.0107 / 0.0156 mm (the goal 0.3 / 0.6)
    assert np.median(d_scan) < 0.014 * MM and np.percentile(d_scan, 95) < 0.02 * MM

    before = face_state(s.face)
    assert bpy.ops.facetissue.refine_icp(target='SCAN') == {'FINISHED'}
    assert bpy.ops.facetissue.adapt_face(target='SCAN') == {'FINISHED'}
    print(s.adapt_report)
    assert bpy.ops.facetissue.transfer_reflectance(resolution=1024) == {'FINISHED'}
    print(s.reflectance_report)
    loops, starts, uv, groups = before
    np.testing.assert_array_equal(polygons(s.face.data)[0], loops)
    np.testing.assert_array_equal(polygons(s.face.data)[1], starts)
    np.testing.assert_array_equal(m.uv_array(s.face.data), uv)
    shape = fit_metrics(s.face, s.ct_skin)
    assert shape["flipped"] == 0 and shape["edges_in_range"] >= 0.99

    scan_tree = BVHTree.FromPolygons(true_v.tolist(), file_t.tolist())
    skin_tree = BVHTree.FromPolygons(m.world_vertices(s.ct_skin).tolist(),
                                     m.mesh_triangles(s.ct_skin.data).tolist())
    edges = np.sort(np.concatenate([file_t[:, [0, 1]], file_t[:, [1, 2]], file_t[:, [2, 0]]]),
                    axis=1)
    e, counts = np.unique(edges, axis=0, return_counts=True)
    rim = e[counts == 1]
    t = np.linspace(0.0, 1.0, 9)[:, None, None]
    rim_points = (true_v[rim[:, 0]] * (1 - t) + true_v[rim[:, 1]] * t).reshape(-1, 3)
    rim_tree = cKDTree(rim_points)
    fw = m.world_vertices(s.face).astype(np.float64)
    inner = np.flatnonzero(core("adaptation").inner_vertices(m.mesh_triangles(s.face.data),
                                                             len(fw)))
    covered, uncovered, to_scan, to_skin, colour_truth = [], [], [], [], []
    for i in inner:
        skin_point = skin_tree.find_nearest(Vector(fw[i]))[0]
        on_scan, _n, _tri, off_scan = scan_tree.find_nearest(skin_point)
        inside = rim_tree.query(np.array(on_scan))[0] > 2 * MM
        covered.append(off_scan < 0.3 * MM and inside)
        uncovered.append(off_scan >= 3 * MM)
        loc, _n, tri, dist = scan_tree.find_nearest(Vector(fw[i]))
        to_scan.append(dist)
        to_skin.append((skin_point - Vector(fw[i])).length)
        a, b, c = true_v[file_t[tri]]
        w = np.linalg.lstsq(np.stack([b - a, c - a], 1), np.array(loc) - a, rcond=None)[0]
        colour_truth.append(file_rgb[file_t[tri]].T @ np.array([1 - w.sum(), *w]))
    covered, uncovered = np.array(covered), np.array(uncovered)
    to_scan, to_skin = np.array(to_scan), np.array(to_skin)
    print(f"face vertices: {covered.sum()} covered, {uncovered.sum()} uncovered of {len(inner)}")
    # measured 231 and 155: the mouth, the chin and the eyes are not on the scan
    assert abs(covered.sum() - 231) <= 12 and abs(uncovered.sum() - 155) <= 12
    fit_in, fit_out = to_scan[covered], to_skin[uncovered]
    print(f"covered: {np.median(fit_in) / MM:.3f} / {np.percentile(fit_in, 95) / MM:.3f} mm "
          f"from the scan; uncovered: {np.median(fit_out) / MM:.3f} / "
          f"{np.percentile(fit_out, 95) / MM:.3f} mm from the CT skin (median / 95%)")
    # measured 0.020 / 0.080 and 0.053 / 1.753 mm (the goals 0.3 / 1.0 covered, 1.0 / 3.0
    # uncovered); a triangle at the inner lower lip turned 90 degrees and flipped in
    # float32 until the fold guard kept a margin (FLIP_MARGIN)
    assert np.median(fit_in) < 0.025 * MM and np.percentile(fit_in, 95) < 0.1 * MM
    assert np.median(fit_out) < 0.065 * MM and np.percentile(fit_out, 95) < 1.9 * MM

    cov_attr = s.face.data.attributes["ft_reflectance_coverage"]
    values = np.empty(len(fw), np.float32)
    cov_attr.data.foreach_get("value", values)
    values = values[inner]
    right_in, right_out = (values[covered] == 1).mean(), (values[uncovered] == 0).mean()
    print(f"ft_reflectance_coverage right on {right_in:.1%} of covered, {right_out:.1%} of "
          "uncovered vertices")
    assert right_in >= 0.98 and right_out >= 0.98  # measured 100% and 100% (the goal 90%)

    # a byte image: sRGB, as the file's colours
    px, vertex_uv = reflectance_and_uvs(bpy.data.images["FT Reflectance"], s.face)
    texel = np.clip((vertex_uv[inner] * 1024).astype(int), 0, 1023)
    got = px[texel[:, 1], texel[:, 0]]
    error = np.abs(got - np.array(colour_truth)).max(axis=1)[covered]
    print(f"colour where covered: max channel error median {np.median(error):.4f}, "
          f"95% {np.percentile(error, 95):.4f}")
    # measured 0.0016 / 0.0026 (the goal: a median of 0.03)
    assert np.median(error) < 0.002 and np.percentile(error, 95) < 0.0035


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_a_ply_scan_in_the_cts_frame_stays_and_gives_its_vertex_colours(bpy_scene, siemens_face,
                                                                        tmp_path):
    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    m = md()
    import_skin_scan(bpy, s, tmp_path / "ply", "ply", in_ct_frame=True)
    assert "vertex colours" in s.scan_report
    before = m.world_vertices(s.scan)
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    moved = np.linalg.norm(m.world_vertices(s.scan) - before, axis=1)
    print(f"a scan already in place: moved {moved.max() / MM:.4f} mm at most; {s.scan_report}")
    assert "from where it was" in s.scan_report and moved.max() < 0.001 * MM  # 0.0000 mm
    assert bpy.ops.facetissue.refine_icp(target='SCAN') == {'FINISHED'}
    assert bpy.ops.facetissue.adapt_face(target='SCAN') == {'FINISHED'}
    assert bpy.ops.facetissue.transfer_reflectance(resolution=256) == {'FINISHED'}
    assert "256x256" in s.reflectance_report


@pytest.mark.slow
@needs_siemens
def test_the_siemens_scan_registers_from_any_pose_by_the_search_alone(bpy_scene, siemens_face,
                                                                      tmp_path):
    """Issue 19: the global search's own starts ended at 38% overlap on the Siemens skin,
    and its scan (8 degrees off) registered only through the centred guess. Now the
    search's own starts find it, as it comes and turned at random (where that guess
    cannot help). Truth: the scanner's frame and the random pose."""
    import scan_cases as sc

    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    m = md()
    import_skin_scan(bpy, s, tmp_path / "scan")
    world = m.world_vertices(s.scan).astype(np.float64)
    to_ct = synthetic_scan.scanner_to_ct()
    truth = world @ to_ct[:3, :3].T + to_ct[:3, 3]
    skin = m.world_vertices(s.ct_skin), m.mesh_triangles(s.ct_skin.data)
    for label, pose in (("as it comes", np.eye(4)),
                        ("turned at random", sc.random_pose(np.random.default_rng(31)))):
        moved = sc.apply(pose, world)
        r = core("registration").register_scan(moved, *skin, name="scan")
        err = np.linalg.norm(sc.apply(r.matrix, moved) - truth, axis=1)
        print(f"Siemens scan {label}: {r.start}, the centred guess won: {r.centred}; "
              f"overlap {r.overlap:.0%}; error median {np.median(err) / MM:.5f}, max "
              f"{err.max() / MM:.5f} mm")
        assert not r.centred and r.overlap > 0.99
        assert err.max() < 0.001 * MM  # measured 0.00005 mm both


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_thickness_report_in_the_panel_and_in_files(bpy_scene, siemens_face, tmp_path):
    import json

    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    csv_path, json_path = tmp_path / "report.csv", tmp_path / "report.json"
    assert bpy.ops.facetissue.thickness_report(filepath=str(csv_path)) == {'FINISHED'}
    assert bpy.ops.facetissue.thickness_report(filepath=str(json_path)) == {'FINISHED'}
    rows = csv_path.read_text().splitlines()
    assert len(rows) == 17 and rows[0].startswith("landmark,name,vertices,thickness_mm")
    doc = json.loads(json_path.read_text())
    assert doc["landmarks_from"] == "MediaPipe's canonical vertices" and len(doc["rows"]) == 16
    assert len(s.thickness_rows) == 16
    g = s.thickness_rows[0]
    assert g.landmark == "g" and g.mean == 5.5 and g.sd == 1.0
    assert g.z == pytest.approx((g.thickness - 5.5) / 1.0, abs=1e-4)
    assert g.flagged == (abs(g.z) > 2)
    # Vertex groups win over the built-in vertices.
    group = s.face.vertex_groups.new(name="g")
    group.add([151], 1.0, 'REPLACE')
    assert bpy.ops.facetissue.thickness_report() == {'FINISHED'}
    assert "vertex groups" in s.thickness_report and len(s.thickness_rows) == 1


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_bad_input_leaves_the_scene_as_it_was(bpy_scene, siemens_face, tmp_path):
    bpy = bpy_scene
    s = open_blend(bpy, siemens_face)
    m = md()
    face_before = m.world_vertices(s.face)

    def unchanged():
        np.testing.assert_array_equal(m.world_vertices(s.face), face_before)
        assert s.face.data.shape_keys is None

    with pytest.raises(RuntimeError, match="no scan to adapt the face to"):
        bpy.ops.facetissue.adapt_face(target='SCAN')
    # A scan with no faces (a point cloud): refused, nothing of it left in the scene.
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                     "property float y\nproperty float z\nend_header\n0 0 0\n100 0 0\n0 100 0\n")
    snap = scene_snapshot(bpy)
    with pytest.raises(RuntimeError, match="no faces"):
        bpy.ops.facetissue.import_scan(filepath=str(cloud))
    assert scene_snapshot(bpy) == snap and s.scan is None
    with pytest.raises(RuntimeError, match="not a mesh Face Tissue reads"):
        bpy.ops.facetissue.import_scan(filepath=str(tmp_path / "scan.xyz"))
    # A target farther away than any match.
    import_skin_scan(bpy, s, tmp_path / "far", "ply", in_ct_frame=True)
    s.scan.location.z += 1.0
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError, match="no face vertex has a match"):
        bpy.ops.facetissue.adapt_face(target='SCAN')
    unchanged()
    # A face whose topology changed since its landmark groups were set.
    assert bpy.ops.facetissue.add_landmark_groups() == {'FINISHED'}
    bpy.context.view_layer.objects.active = s.face
    bpy.ops.object.mode_set(mode='EDIT')
    bpy.ops.mesh.select_all(action='SELECT')
    bpy.ops.mesh.subdivide()
    bpy.ops.object.mode_set(mode='OBJECT')
    with pytest.raises(RuntimeError, match="topology changed since its landmark groups"):
        bpy.ops.facetissue.adapt_face(target='CT_SKIN')
    s.face = None
    with pytest.raises(RuntimeError, match="no face to adapt"):
        bpy.ops.facetissue.adapt_face(target='CT_SKIN')


def test_scans_in_every_format_keep_their_colour_and_units(bpy_scene, tmp_path):
    bpy = bpy_scene
    s = bpy.context.scene.facetissue
    m = md()
    x, y, t = __import__("shapes").grid(20, 20, -0.1, 0.1, -0.12, 0.12)
    v = np.stack([x, -0.1 + 0.0 * x, y], axis=1)  # a sheet facing -Y, 31 cm across
    ply = synthetic_scan.make_scan(ft, v, t, tmp_path / "ply", "ply", faces=500)
    assert bpy.ops.facetissue.import_scan(filepath=str(ply)) == {'FINISHED'}
    assert s.scan.data.color_attributes and "(312.4 units across: mm)" in s.scan_report
    # glTF (metres by its definition) and STL written by Blender's own exporters.
    obj_path = synthetic_scan.make_scan(ft, v, t, tmp_path / "obj", "obj", faces=500)
    assert bpy.ops.facetissue.import_scan(filepath=str(obj_path)) == {'FINISHED'}
    assert "a texture" in s.scan_report
    bpy.ops.object.select_all(action='DESELECT')
    s.scan.select_set(True)
    glb, stl = tmp_path / "scan.glb", tmp_path / "scan.stl"
    bpy.ops.export_scene.gltf(filepath=str(glb), use_selection=True)
    bpy.ops.wm.stl_export(filepath=str(stl), export_selected_objects=True)
    size = md().world_vertices(s.scan)
    for path, colour in ((glb, "a texture"), (stl, "no colour")):
        assert bpy.ops.facetissue.import_scan(filepath=str(path)) == {'FINISHED'}
        assert colour in s.scan_report, s.scan_report
        assert np.ptp(m.world_vertices(s.scan), axis=0).max() == pytest.approx(
            np.ptp(size, axis=0).max(), rel=1e-3)
    # A size no unit explains: taken as the nearest, said, and settable.
    (tmp_path / "odd.obj").write_text("v 0 0 0\nv 4 0 0\nv 0 4 0\nf 1 2 3\n")
    assert bpy.ops.facetissue.import_scan(filepath=str(tmp_path / "odd.obj")) == {'FINISHED'}
    assert "no unit gives a face or head size" in s.scan_report
    assert bpy.ops.facetissue.scan_units(units='INCHES') == {'FINISHED'}
    assert np.ptp(m.world_vertices(s.scan), axis=0).max() == pytest.approx(4 * 0.0254, rel=1e-5)


# mm: mouth corners (right, left) and brow middles. LOCAL's choices move with rounding: the
# tissue's inner points nudged by 2e-8 m (a float32 step) before the fix, five times, and
# bpy 5.0 and Blender 4.3 as they come, gave these spans (the corners at the mouth, where
# LOCAL crowds pillars, the widest; the same tissue then gives the same expression within
# 0.05 mm). The pins are the spans with a margin, the same on both platforms.
SIEMENS_EXPRESSIONS = {"smile": (7.29, 9.39), "up": (6.80, 8.66), "brows": (3.30, 3.66),
                       "frown": (-9.03, -6.81), "pucker": (1.85, 2.40)}


@pytest.mark.slow
@pytest.mark.real_blender
@needs_siemens
def test_expressions_on_the_siemens_tissue_are_plausible(bpy_scene, tmp_path):
    """Issue 14's plausibility, as `make demo` shows it: the headless pipeline (MediaPipe's
    face adapted onto the CT skin, T_max 30 mm, LOCAL fix), the template, five presets."""
    bpy = bpy_scene
    r = ops("pipeline").run_pipeline(str(SIEMENS_DICOM), str(MEDIAPIPE_OBJ),
                                     str(tmp_path / "siemens.blend"), None, max_thickness=0.03)
    print(f"Siemens tissue: {r['fix']}")
    # measured: 161 -> 0 inverted, mean 14.28 -> 14.30 mm (14.29-14.31 over the rounding
    # nudges above and both platforms), nothing shortened
    fixed = re.match(r"161 -> 0 inverted prisms, mean thickness 14.28 -> ([\d.]+) mm", r["fix"])
    assert fixed and abs(float(fixed[1]) - 14.30) <= 0.02
    assert "shortened" not in r["fix"]
    s = bpy.context.scene.facetissue
    assert bpy.ops.facetissue.add_muscle_template() == {'FINISHED'}
    face = s.face
    m = np.array(face.matrix_world)[:3, :3]
    moved = {}
    for preset in ("smile", "browRaise", "frown", "lipPucker"):
        assert bpy.ops.facetissue.bake_expression(preset=preset) == {'FINISHED'}
        keys = face.data.shape_keys.key_blocks
        co, base = (np.empty(len(face.data.vertices) * 3, np.float32) for _ in range(2))
        keys[preset].data.foreach_get("co", co)
        keys["Basis"].data.foreach_get("co", base)
        moved[preset] = (co - base).reshape(-1, 3).astype(np.float64) @ m.T / MM
    corners, brows = [61, 291], [105, 334]  # the patient's right, left (LPS: left is +x)
    smile = moved["smile"][corners]
    inward = np.array([1.0, -1.0]) * moved["lipPucker"][corners, 0]
    print(f"Siemens: smile corners {np.round(np.linalg.norm(smile, axis=1), 2)} mm (up "
          f"{np.round(smile[:, 2], 2)}), brows up {np.round(moved['browRaise'][brows, 2], 2)}"
          f", frown corners {np.round(moved['frown'][corners, 2], 2)}, pucker in "
          f"{np.round(inward, 2)} mm")
    # The issue's ranges: smile 5-15 mm up and out or back, brow raise 3-10 mm up.
    assert ((np.linalg.norm(smile, axis=1) >= 5) & (np.linalg.norm(smile, axis=1) <= 15)).all()
    out = np.array([-1.0, 1.0]) * smile[:, 0]
    assert (smile[:, 2] > 0).all() and ((out > 0) | (smile[:, 1] > 0)).all()
    assert ((moved["browRaise"][brows, 2] >= 3) & (moved["browRaise"][brows, 2] <= 10)).all()
    # What the README gives: the measured spans (above), 0.3 mm of margin (0.1 at the brows)
    for name, got in (("smile", np.linalg.norm(smile, axis=1)), ("up", smile[:, 2]),
                      ("brows", moved["browRaise"][brows, 2]),
                      ("frown", moved["frown"][corners, 2]), ("pucker", inward)):
        lo, hi = SIEMENS_EXPRESSIONS[name]
        margin = 0.1 if name == "brows" else 0.3
        assert ((got >= lo - margin) & (got <= hi + margin)).all(), (name, got)


@pytest.mark.slow
@needs_siemens
def test_thickness_from_a_scan_run_is_the_ct_skin_runs(bpy_scene, siemens_face, tmp_path):
    """Issue 19: the tissue at the landmarks, the face adapted onto a scan of the skin
    (re-meshed, registered from the scanner's frame), against the face adapted onto the
    CT skin (the goal: within 0.5 mm)."""
    bpy = bpy_scene
    m = md()
    ids = [site.vertices[0] for site in core("landmarks").sites_from_mediapipe()]

    def landmark_thickness(s):
        assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
        t = np.linalg.norm(np.diff(m.mesh_vertices(s.tissue.data).reshape(2, -1, 3),
                                   axis=0)[0], axis=1)
        return t[ids]

    s = open_blend(bpy, siemens_face)
    assert bpy.ops.facetissue.adapt_face(target='CT_SKIN') == {'FINISHED'}
    ct_run = landmark_thickness(s)
    s = open_blend(bpy, siemens_face)
    import_skin_scan(bpy, s, tmp_path / "scan")
    assert bpy.ops.facetissue.register_scan() == {'FINISHED'}
    assert bpy.ops.facetissue.refine_icp(target='SCAN') == {'FINISHED'}
    assert bpy.ops.facetissue.adapt_face(target='SCAN') == {'FINISHED'}
    print(s.adapt_report)
    scan_run = landmark_thickness(s)
    diff = np.abs(scan_run - ct_run)
    print(f"landmark thickness, scan run against CT-skin run: median {np.median(diff) / MM:.3f}"
          f", at most {diff.max() / MM:.3f} mm")
    # measured 0.100 median, 0.389 mm at most (sm). The pillars take the CT skin's
    # normals where the scan lies on it: with the scan's own (15 degrees off the skin's at
    # a sliver of the re-meshed scan, at mso left) it was 0.149 / 0.836 mm. What is left:
    # the two faces lie 0.35 mm apart along the skin (median), 0.6 mm at sm.
    assert np.median(diff) < 0.12 * MM and diff.max() < 0.45 * MM  # the goal: 0.5 mm


@pytest.mark.slow
@pytest.mark.data(MEDIAPIPE_OBJ)
def test_local_on_a_real_heads_tissue_as_measured(bpy_scene, tmp_path, monkeypatch):
    """Issue 21's LOCAL on a real head: VTK's headsq (tests/data) through the headless
    pipeline, MediaPipe's face adapted onto its CT skin, T_max 30 mm. Its nose-base
    pillars end on the exo-surface's fill over the nasal aperture (docs/limits.md): they
    are shortened, and the tissue loses 8.3% (the goal is 5%). Both of LOCAL's starts
    are needed here: the one run in the worker gives what it gives in this process. And
    that head's own skin as a fine, noisy face: LOCAL thins it by 17.5%, as measured."""
    ct = ROOT / "tests" / "data" / "headsq_quarter_raw.nrrd"
    r = ops("pipeline").run_pipeline(str(ct), str(MEDIAPIPE_OBJ), str(tmp_path / "headsq.blend"),
                                     None, max_thickness=0.03)
    print(f"headsq tissue: {r['fix']}")
    # measured: 126 -> 0 inverted, mean 9.61 -> 8.81 mm, 25 pillars shortened by 74%
    fixed = re.match(r"126 -> 0 inverted prisms, mean thickness 9.61 -> ([\d.]+) mm", r["fix"])
    assert fixed and abs(float(fixed[1]) - 8.81) <= 0.03
    shortened = re.search(r"(\d+) pillars shortened as a last resort, by (\d+)%", r["fix"])
    assert shortened and abs(int(shortened[1]) - 25) <= 2 and abs(int(shortened[2]) - 74) <= 3
    # the tissue rebuilt: here both starts are needed, and the second one's turn from the
    # worker is the same to the last bit as the one made in this process after the first
    bpy = bpy_scene
    assert bpy.ops.facetissue.build_tissue(max_thickness=0.03) == {'FINISHED'}
    scene_tissue = __import__(f"{ft.__name__}.scene.tissue", fromlist=["x"])
    outer, inner, tris = scene_tissue.read_tissue(scene_tissue.tissue_object(bpy.context))
    wall, on_wall = ops("tissue_ops").FACETISSUE_OT_fix_inverted._wall(bpy.context, inner)
    worker, fixes = core_module("worker"), core_module("fixes")
    taken = []
    result = worker.Worker.result

    def spy(self):
        taken.append(result(self))
        return taken[-1]

    monkeypatch.setattr(worker.Worker, "result", spy)
    beside = fixes.fix_locally(outer, inner, tris, wall, on_wall)
    monkeypatch.undo()
    here = fixes.fix_locally(outer, inner, tris, wall, on_wall, parallel=False)
    assert len(taken) == 1 and taken[0] is not None
    np.testing.assert_array_equal(beside.inner, here.inner)
    assert beside.summary == here.summary == r["fix"]
    # The hard case (docs/limits.md): headsq's own CT skin cut to its face and decimated,
    # a fine and noisy face, over the same exo-surface with the same cap.
    md = __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])
    s = bpy.context.scene.facetissue
    sv, sf = md.world_vertices(s.ct_skin).astype(np.float64), md.mesh_triangles(s.ct_skin.data)
    middle = md.world_vertices(s.face).mean(axis=0)
    c = sv[sf].mean(axis=1)
    keep = (c[:, 1] < middle[1] + 0.02) & (np.abs(c[:, 2] - middle[2]) < 0.09) \
        & (np.abs(c[:, 0] - middle[0]) < 0.07)
    used = np.unique(sf[keep])
    remap = np.full(len(sv), -1)
    remap[used] = np.arange(len(used))
    fv, ff = core_module("surfaces").decimate(sv[used], remap[sf[keep]], 6000)
    tis = core_module("prisms")
    from mathutils.bvhtree import BVHTree

    ev = md.world_vertices(s.exo_surface).astype(np.float64)
    bvh = BVHTree.FromPolygons(ev.tolist(), md.mesh_triangles(s.exo_surface.data).tolist())
    seed = tis.seed_surface(fv, ff)
    built = tis.build(seed, tis.cast_rays(seed, bvh), max_thickness=0.03)
    wall = fixes.Wall(bvh)
    on_wall = np.linalg.norm(wall.project(built.inner) - built.inner, axis=1) < 1e-5
    fine = fixes.fix_locally(fv, built.inner, ff, wall, on_wall)
    print(f"headsq's own skin as the face ({len(fv)} vertices): {fine.summary}")
    # measured: 3,108 vertices, 1,436 -> 14 inverted (11 where the face folds), 9.47 ->
    # 7.81 mm, 340 pillars shortened by 85%
    assert len(fv) == 3108 and fine.before == 1436
    assert abs(fine.after - 14) <= 2 and abs(fine.unfixable - 11) <= 2
    assert abs(fine.mean_before / MM - 9.47) <= 0.01 and abs(fine.mean_after / MM - 7.81) <= 0.05
    assert abs(fine.shortened - 340) <= 15 and abs(fine.shortened_by - 0.85) <= 0.03


@pytest.mark.slow
@pytest.mark.data(MEDIAPIPE_OBJ)
def test_local_on_mediapipe_over_the_phantom_thins_it_as_measured(bpy_scene, tmp_path):
    """The GUI session's face (docs/limits.md): the synthetic phantom's CT (1.5 x 1.2 x
    1.2 mm voxels), MediaPipe's face placed by ICP and adapted onto its CT skin, a 20 mm
    cap. LOCAL rights every prism but thins the nose's base and the lower lip: their
    pillars cross between skin and bone, and only shortening rights them."""
    bpy = bpy_scene
    vol = core_module("progress").run(core_module("phantom").HeadPhantom(
        spacing=(1.5, 1.2, 1.2)).volume())
    core_module("progress").run(core_module("phantom").write_dicom_series(vol, str(tmp_path)))
    assert bpy.ops.facetissue.import_ct(filepath=str(tmp_path), target_faces=20000) \
        == {'FINISHED'}
    assert bpy.ops.facetissue.height_map(resolution_theta=256, resolution_height=256) \
        == {'FINISHED'}
    bpy.ops.facetissue.new_masks()
    assert bpy.ops.facetissue.build_exo_surface(fill='BIHARMONIC') == {'FINISHED'}
    s = bpy.context.scene.facetissue
    assert bpy.ops.facetissue.import_scan(filepath=str(MEDIAPIPE_OBJ), role='FACE') \
        == {'FINISHED'}
    ops("pipeline").centre_on(s.face, s.ct_skin)
    assert bpy.ops.facetissue.refine_icp() == {'FINISHED'}
    assert bpy.ops.facetissue.adapt_face(target='CT_SKIN') == {'FINISHED'}
    assert bpy.ops.facetissue.build_tissue(max_thickness=0.02) == {'FINISHED'}
    assert bpy.ops.facetissue.fix_inverted(method='LOCAL') == {'FINISHED'}
    print(f"phantom, MediaPipe adapted, 20 mm cap: {s.tissue_report}")
    # measured: 47 -> 0 inverted, 15.00 -> 13.60 mm (-9.3%), 56 pillars shortened by 73%
    fixed = re.match(r"47 -> 0 inverted prisms, mean thickness 15.00 -> ([\d.]+) mm",
                     s.tissue_report)
    assert fixed and abs(float(fixed[1]) - 13.60) <= 0.05
    shortened = re.search(r"(\d+) pillars shortened as a last resort, by (\d+)%",
                          s.tissue_report)
    assert shortened and abs(int(shortened[1]) - 56) <= 3 and abs(int(shortened[2]) - 73) <= 3

