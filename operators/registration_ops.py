"""Step 3, registration: landmark pairs, the closed-form fit, surface refinement."""

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.face import registration as reg
from ..facetissue_addon.face.landmarks import read_pairs
from ..scene.attributes import selected_vertices
from ..scene.meshes import (
    apply_transform,
    mesh_triangles,
    mesh_vertices,
    object_mode,
    to_world,
    world_vertices,
)
from ..scene.roles import distinct, mesh_object
from .jobs import reports_errors

MODE_ITEMS = [
    ('RIGID', "Rigid", "Rotation and translation"),
    ('SIMILARITY', "Similarity", "Rotation, uniform scale and translation"),
    ('AFFINE', "Affine", "Any 4x4 affine transform (needs 4 pairs not in one plane)"),
]


def face_and_skin(context):
    face = mesh_object(context, "face", faces=False)
    skin = mesh_object(context, "ct_skin", faces=False)
    distinct((face, "face"), (skin, "CT skin"))
    return face, skin


def _selected_vertex(obj) -> int:
    if obj.mode == 'EDIT':
        obj.update_from_editmode()
    idx = np.flatnonzero(selected_vertices(obj.data))
    if len(idx) != 1:
        raise FaceTissueError(f"{obj.name}: select exactly one vertex (in Edit Mode), "
                              f"{len(idx)} are selected")
    return int(idx[0])


def pair_points(context):
    """Enabled pairs as (face local points, CT world points, their list indices)."""
    face, skin = face_and_skin(context)
    fv = mesh_vertices(face.data).astype(np.float64)
    sv = world_vertices(skin)
    src, dst, rows = [], [], []
    for k, lm in enumerate(context.scene.facetissue.landmarks):
        if not lm.enabled:
            continue
        if not (0 <= lm.source_index < len(fv)):
            raise FaceTissueError(f"pair {k + 1}: face vertex {lm.source_index} no longer "
                                  f"exists ({face.name} has {len(fv)})")
        if not (0 <= lm.target_index < len(sv)):
            raise FaceTissueError(f"pair {k + 1}: CT skin vertex {lm.target_index} no longer "
                                  f"exists ({skin.name} has {len(sv)})")
        src.append(fv[lm.source_index])
        dst.append(sv[lm.target_index])
        rows.append(k)
    return np.array(src).reshape(-1, 3), np.array(dst).reshape(-1, 3), rows


def place_face(context, face, matrix: np.ndarray) -> None:
    """The face to ``matrix`` (local to world): an affine's shear goes into the mesh, and
    the picked face points of the pairs follow it."""
    with object_mode(face):
        baked = apply_transform(face, matrix)
    if not np.allclose(baked, np.eye(3), atol=1e-9):
        for lm in context.scene.facetissue.landmarks:
            lm.source_co = (baked @ np.array(lm.source_co)).tolist()


class FACETISSUE_OT_landmark_add(bpy.types.Operator):
    """Add a pair: the selected face vertex and the selected CT skin vertex (both in Edit
    Mode at once), or the given vertex indices"""

    bl_idname = "facetissue.landmark_add"
    bl_label = "Add Landmark Pair"
    bl_options = {'REGISTER', 'UNDO'}

    source_index: IntProperty(name="Face Vertex", default=-1, min=-1,
                              description="Vertex of the face (-1: the selected one)")
    target_index: IntProperty(name="CT Skin Vertex", default=-1, min=-1,
                              description="Vertex of the CT skin (-1: the selected one)")

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face, skin = face_and_skin(context)
        i = self.source_index if self.source_index >= 0 else _selected_vertex(face)
        j = self.target_index if self.target_index >= 0 else _selected_vertex(skin)
        for obj, k in ((face, i), (skin, j)):
            if k >= len(obj.data.vertices):
                raise FaceTissueError(f"{obj.name} has no vertex {k} "
                                      f"({len(obj.data.vertices)} vertices)")
        lm = s.landmarks.add()
        lm.source_index, lm.target_index = i, j
        lm.source_co = face.data.vertices[i].co
        lm.target_co = skin.matrix_world @ skin.data.vertices[j].co
        lm.name = f"{len(s.landmarks)}"
        s.landmarks_index = len(s.landmarks) - 1
        self.report({'INFO'}, f"pair {len(s.landmarks)}: face vertex {i}, CT skin vertex {j}")
        return {'FINISHED'}


class _OnActivePair:
    @classmethod
    def poll(cls, context):
        s = context.scene.facetissue
        return 0 <= s.landmarks_index < len(s.landmarks)


class FACETISSUE_OT_landmark_remove(_OnActivePair, bpy.types.Operator):
    """Remove the active landmark pair"""

    bl_idname = "facetissue.landmark_remove"
    bl_label = "Remove Landmark Pair"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        s = context.scene.facetissue
        s.landmarks.remove(s.landmarks_index)
        s.landmarks_index = min(s.landmarks_index, len(s.landmarks) - 1)
        return {'FINISHED'}


class FACETISSUE_OT_landmark_move(_OnActivePair, bpy.types.Operator):
    """Move the active landmark pair up or down the list"""

    bl_idname = "facetissue.landmark_move"
    bl_label = "Move Landmark Pair"
    bl_options = {'REGISTER', 'UNDO'}

    direction: EnumProperty(items=[('UP', "Up", ""), ('DOWN', "Down", "")])

    def execute(self, context):
        s = context.scene.facetissue
        i = s.landmarks_index
        j = i - 1 if self.direction == 'UP' else i + 1
        if 0 <= j < len(s.landmarks):
            s.landmarks.move(i, j)
            s.landmarks_index = j
        return {'FINISHED'}


class FACETISSUE_OT_align_landmarks(bpy.types.Operator):
    """Move the face onto the CT skin by the least-squares transform of the enabled pairs
    (the face object's matrix; its mesh is not touched)"""

    bl_idname = "facetissue.align_landmarks"
    bl_label = "Align from Pairs"
    bl_options = {'REGISTER', 'UNDO'}

    mode: EnumProperty(name="Mode", items=MODE_ITEMS, default='SIMILARITY')

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face, _skin = face_and_skin(context)
        src, dst, rows = pair_points(context)
        # Fitted in world space and put before the face's placement: RIGID keeps its size.
        m = np.array(face.matrix_world)
        fit = reg.fit_transform(src @ m[:3, :3].T + m[:3, 3], dst, self.mode)
        place_face(context, face, fit.matrix @ m)
        # What Blender holds now, not what was computed: the residuals of the pairs.
        world = world_vertices(face)
        index = [s.landmarks[k].source_index for k in rows]
        residuals = np.linalg.norm(world[index] - dst, axis=1)
        for lm in s.landmarks:
            lm.residual = -1.0
        for k, r in zip(rows, residuals):
            s.landmarks[k].residual = float(r)
        worst = int(np.argmax(residuals))
        rms = float(np.sqrt(np.mean(residuals ** 2)))
        s.registration_report = (
            f"{self.mode.lower()} from {len(rows)} pairs: RMS {rms * 1000:.2f} mm, "
            f"largest {residuals[worst] * 1000:.2f} mm (pair {rows[worst] + 1})")
        s.register_mode = self.mode
        self.report({'INFO'}, s.registration_report)
        return {'FINISHED'}


class FACETISSUE_OT_refine_icp(bpy.types.Operator):
    """Refine the face's placement on the CT skin surface (point-to-plane ICP, trimming the
    face parts with no CT counterpart), keeping the registration mode's freedom"""

    bl_idname = "facetissue.refine_icp"
    bl_label = "Refine on Surface"
    bl_options = {'REGISTER', 'UNDO'}

    iterations: IntProperty(name="Iterations", default=50, min=1, max=1000)
    target: EnumProperty(
        name="Onto", default='CT_SKIN',
        items=[('CT_SKIN', "CT Skin", "The skin surface of the CT"),
               ('SCAN', "Scan", "The subject's optical scan (registered onto the CT)")],
        description="The surface the face is placed on")

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face, skin = face_and_skin(context)
        if self.target == 'SCAN':
            skin = s.scan
            if skin is None or skin.type != 'MESH':
                raise FaceTissueError("no scan set: import it first (Import Scan)")
        sv = world_vertices(skin)
        nearest = reg.bvh_nearest(sv, mesh_triangles(skin.data))
        start = np.array(face.matrix_world)
        result = reg.refine_icp(world_vertices(face), np.eye(4), nearest, mode=s.register_mode,
                                iterations=self.iterations)
        place_face(context, face, result.matrix @ start)
        rms = reg.surface_rms(world_vertices(face), nearest)
        s.registration_report = (f"surface RMS {result.rms_before * 1000:.2f} -> "
                                 f"{rms * 1000:.2f} mm ({result.iterations} rounds, "
                                 f"{result.kept_fraction:.0%} of the face matched)")
        self.report({'INFO'}, s.registration_report)
        return {'FINISHED'}


class FACETISSUE_OT_register_scan(bpy.types.Operator):
    """Register the subject's scan onto the CT skin (rigid) from any pose: from where it is
    when it already lies on the skin, else by a global search over orientations and
    trimmed ICP, or from 3 or more landmark pairs in a CSV; refused (nothing moved) when no
    pose puts most of the scan on the skin"""

    bl_idname = "facetissue.register_scan"
    bl_label = "Register Scan to CT"
    bl_options = {'REGISTER', 'UNDO'}

    iterations: IntProperty(name="Iterations", default=30, min=1, max=1000,
                            description="Rounds of the final trimmed ICP on the scan")
    pairs_file: StringProperty(
        name="Pairs", subtype='FILE_PATH', default="",
        description="Optional CSV of 3 or more landmark pairs to start from: scan_x, scan_y, "
                    "scan_z (the scan mesh's coordinates) and ct_x, ct_y, ct_z (patient mm)")

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        scan = s.scan
        if scan is None or scan.type != 'MESH':
            raise FaceTissueError("no scan set: import it first (Import Scan)")
        if s.ct_skin is None or s.ct_skin.type != 'MESH':
            raise FaceTissueError("no CT skin set: import a CT or pick the skin mesh")
        if scan.mode == 'EDIT':
            bpy.ops.object.mode_set(mode='OBJECT')
        before = world_vertices(scan)
        pairs = None
        if self.pairs_file:
            local, ct_mm = read_pairs(bpy.path.abspath(self.pairs_file), "scan")
            pairs = (to_world(scan, local), ct_mm / 1000.0)
        result = reg.register_scan(before, world_vertices(s.ct_skin),
                                   mesh_triangles(s.ct_skin.data), name=scan.name, pairs=pairs,
                                   iterations=self.iterations)
        apply_transform(scan, result.matrix @ np.array(scan.matrix_world))  # rigid
        after = world_vertices(scan)
        moved = float(np.median(np.linalg.norm(after - before, axis=1)))
        s.scan_report = (f"{scan.name} onto the CT skin ({result.start}): trimmed RMS "
                         f"{result.residual * 1000:.2f} mm, {result.overlap:.0%} of the scan "
                         f"within {reg.OVERLAP_GATE * 1000:.0f} mm of the skin, moved "
                         f"{moved * 1000:.1f} mm")
        self.report({'INFO'}, s.scan_report)
        return {'FINISHED'}


classes = (FACETISSUE_OT_landmark_add, FACETISSUE_OT_landmark_remove,
           FACETISSUE_OT_landmark_move, FACETISSUE_OT_align_landmarks, FACETISSUE_OT_refine_icp,
           FACETISSUE_OT_register_scan)
