"""Step 3, the subject's face: the generic face adapted to the scan (or to the CT skin),
and the scan's colour carried onto the face's own UV map."""

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.face import adaptation as ad
from ..facetissue_addon.face import reflectance as rf
from ..scene.attributes import set_attribute
from ..scene.face import (
    GENERIC_KEY,
    check_landmark_topology,
    pair_targets,
    scan_colours,
    write_adapted_face,
    write_reflectance,
)
from ..scene.materials import copy_face_look
from ..scene.meshes import (
    edit_mode_synced,
    leave_edit_mode,
    loop_triangle_arrays,
    matrix_of,
    mesh_triangles,
    mesh_vertices,
    uv_array,
    world_mesh,
    world_vertices,
)
from ..scene.roles import distinct, mesh_object, optional_mesh
from ..scene.shape_keys import has_key, restore_from_key
from .jobs import JobOperator, reports_errors

COVERAGE = "ft_reflectance_coverage"
TARGET_ROLES = {'SCAN': "scan", 'CT_SKIN': "ct_skin"}


def the_face(context):
    return mesh_object(context, "face", purpose="to adapt")


def target_object(context, target: str):
    face = optional_mesh(context, "face")
    role = TARGET_ROLES[target]
    obj = mesh_object(context, role, purpose="to adapt the face to")
    distinct((face, "face"), (obj, "scan" if target == 'SCAN' else "CT skin"))
    return obj


class FACETISSUE_OT_adapt_face(JobOperator, bpy.types.Operator):
    """Deform the generic face onto the subject's scan or the CT skin (non-rigid ICP with
    the stiffness lowered step by step); vertices, faces, UVs and groups stay the same"""

    bl_idname = "facetissue.adapt_face"
    bl_label = "Adapt Face"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Adapting the face"

    target: EnumProperty(
        name="Target", default='CT_SKIN',
        items=[('SCAN', "Scan", "The subject's optical scan"),
               ('CT_SKIN', "CT Skin", "The skin surface of the CT")],
        description="The surface the face is deformed onto")
    use_modal: bpy.props.BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        s = context.scene.facetissue
        face = the_face(context)
        target = target_object(context, self.target)
        edit_mode_synced(face)
        tris = mesh_triangles(face.data)
        check_landmark_topology(face, tris)
        nearest = ad.mesh_target(*world_mesh(target))
        skin = optional_mesh(context, "ct_skin")
        if self.target == 'SCAN' and skin is not None and skin is not target:
            # where the scan does not cover (holes, past its edge), the CT skin
            nearest = ad.both_targets(nearest, ad.mesh_target(*world_mesh(skin)))
        settings = ad.Settings(ad.schedule(s.stiffness_start, s.stiffness_end, s.stiffness_steps),
                               s.adapt_iterations, s.landmark_weight,
                               metres_per_unit=context.scene.unit_settings.scale_length)
        self._face_name = face.name
        return ad.fit_face(mesh_vertices(face.data).astype(np.float64), matrix_of(face), tris,
                           nearest, settings, pair_targets(context, face), s.register_mode)

    def finish(self, context, result):
        s = context.scene.facetissue
        face = bpy.data.objects[self._face_name]
        leave_edit_mode(face)
        write_adapted_face(face, result.start, result.adaptation.vertices,
                           result.adaptation.normals)
        a = result.adaptation
        s.adapt_report = f"{a.summary()}; start {result.start_text}"
        self.warn = bool(a.flipped)
        return s.adapt_report


class FACETISSUE_OT_restore_generic_face(bpy.types.Operator):
    """Put the face back to its shape before adaptation (the FT Generic shape key)"""

    bl_idname = "facetissue.restore_generic_face"
    bl_label = "Restore Generic Face"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return has_key(context.scene.facetissue.face, GENERIC_KEY)

    @reports_errors
    def execute(self, context):
        face = the_face(context)
        restore_from_key(face, GENERIC_KEY)
        self.report({'INFO'}, f"{face.name}: the generic shape is back")
        return {'FINISHED'}


class FACETISSUE_OT_transfer_reflectance(JobOperator, bpy.types.Operator):
    """Carry the scan's colour (its texture through its UVs, or its vertex colours) onto
    the face's own UV map: the image FT Reflectance, with a material on the face (and on
    the tissue's outer faces)"""

    bl_idname = "facetissue.transfer_reflectance"
    bl_label = "Transfer Reflectance"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Reflectance"

    resolution: IntProperty(name="Resolution", default=2048, min=64, max=16384,
                            description="Width and height of the image (texels)")
    use_modal: bpy.props.BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        face = the_face(context)
        scan = target_object(context, 'SCAN')
        edit_mode_synced(face)
        me = face.data
        layer = me.uv_layers.active
        if layer is None:
            raise FaceTissueError(f"{face.name} has no UV map to carry the colour onto: "
                                  "unwrap it first (Edit Mode > UV > Smart UV Project)")
        tris, loops, _poly = loop_triangle_arrays(me)
        points = world_vertices(face)[tris]
        uv = uv_array(me, layer)[loops]
        colours = scan_colours(scan)
        sv = world_vertices(scan)
        sampler = rf.gated_sampler(sv, colours)
        fv = world_vertices(face)
        self._coverage = rf.coverage(fv, ad.vertex_normals(fv, mesh_triangles(me)), sv,
                                     colours.triangles)
        self._names = (face.name, layer.name, scan.name)
        return rf.bake(points, uv, sampler, self.resolution)

    def finish(self, context, result):
        face_name, uv_name, scan_name = self._names
        face = bpy.data.objects[face_name]
        write_reflectance(face, uv_name, result)
        # 1 where the face took the scan's colour, 0 where it was filled from there
        set_attribute(face.data, COVERAGE, 'POINT', 'FLOAT', self._coverage)
        tissue = optional_mesh(context, "tissue")
        if tissue is not None:
            # The tissue's outer faces look like the face (a tissue of another face is left).
            copy_face_look(face, tissue.data, int(tissue.data.get("ft_prisms", 0)))
        res = result.shape[0]
        text = (f"{scan_name}'s colour on {face_name}'s UV map '{uv_name}': {res}x{res} image; "
                f"{self._coverage.mean():.0%} of the face covered by the scan (within "
                f"{rf.GATE * 1000:.0f} mm, facing the same way), the rest filled ({COVERAGE})")
        context.scene.facetissue.reflectance_report = text
        return text


classes = (FACETISSUE_OT_adapt_face, FACETISSUE_OT_restore_generic_face,
           FACETISSUE_OT_transfer_reflectance)
