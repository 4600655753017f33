"""Step 6, the muscles (Waters 1987) on the tissue: one from two selected vertices, or the
standard set on a face with MediaPipe's topology or the landmark groups."""

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.face import mediapipe as mp
from ..facetissue_addon.motion import muscles as mus
from ..scene.attributes import selected_in_order
from ..scene.meshes import mesh_triangles, object_mode
from ..scene.muscles import MUSCLES, muscle_objects, write_muscle
from ..scene.tissue import muscle_landmarks_of, tissue_object
from .jobs import reports_errors
from .motion_model import cache


class FACETISSUE_OT_add_muscle(bpy.types.Operator):
    """Add a muscle from two vertices of the tissue (Edit Mode): LINEAR, its head on the
    skull under the first, its insertion at the second; SPHINCTER, its centre at the
    first and its long semi-axis to the second"""

    bl_idname = "facetissue.add_muscle"
    bl_label = "Add Muscle"
    bl_options = {'REGISTER', 'UNDO'}

    kind: EnumProperty(name="Kind", default='LINEAR', items=[
        ('LINEAR', "Linear", "Pulls its insertion toward its head on the skull"),
        ('SPHINCTER', "Sphincter", "Contracts toward its centre (orbicularis oris)")])
    name: StringProperty(name="Name", default="", description="The muscle's name "
                         "(a default one when empty)")
    head_vertex: IntProperty(name="Head Vertex", default=-1, min=-1,
                             description="Tissue vertex of the head or centre (-1: selected)")
    tail_vertex: IntProperty(name="Tail Vertex", default=-1, min=-1,
                             description="Tissue vertex of the tail or side (-1: selected)")
    force: FloatProperty(name="Force", default=8.0, min=0.0, soft_max=50.0,
                         description="Newtons at full activation")

    @reports_errors
    def execute(self, context):
        tissue = tissue_object(context)
        head, tail = self.head_vertex, self.tail_vertex
        if head < 0 or tail < 0:
            picked = selected_in_order(tissue)
            if len(picked) != 2:
                raise FaceTissueError(f"select exactly two vertices of {tissue.name} in Edit "
                                      f"Mode (head, then tail), {len(picked)} are selected")
            head, tail = picked
        with object_mode(tissue):
            ms, nearest = cache.model(context)
        name = self.name or f"{self.kind.lower()}.{len(muscle_objects(context.scene)) + 1:03d}"
        if self.kind == 'LINEAR':
            m = mus.linear_muscle(ms, name, head, tail, nearest, force=self.force)
        else:
            m = mus.sphincter_muscle(ms, name, head, tail, force=self.force)
        write_muscle(context, m)
        cache.warm()
        self.report({'INFO'}, f"muscle {name}: {m.length * 1000:.1f} mm")
        return {'FINISHED'}


class FACETISSUE_OT_add_muscle_template(bpy.types.Operator):
    """Place the standard muscles (zygomaticus major, levator labii superioris, depressor
    anguli oris, risorius, mentalis, frontalis inner and outer, corrugator, left and right;
    orbicularis oris) on a face with MediaPipe's topology or with landmark vertex groups"""

    bl_idname = "facetissue.add_muscle_template"
    bl_label = "Add Muscle Template"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        ms, nearest = cache.model(context)
        face = context.scene.facetissue.face
        landmarks = None
        if face is not None and face.type == 'MESH' and len(face.data.vertices) == ms.n:
            if not mp.is_mediapipe(ms.n, mesh_triangles(face.data)):
                landmarks = muscle_landmarks_of(face)
        muscles = mus.template(ms, landmarks=landmarks, nearest=nearest)
        for m in muscles:
            write_muscle(context, m)
        # the rest factorisation now, while the artist looks: the first expression is warm
        cache.warm()
        self.report({'INFO'}, f"{len(muscles)} muscles in the collection {MUSCLES}")
        return {'FINISHED'}


classes = (FACETISSUE_OT_add_muscle, FACETISSUE_OT_add_muscle_template)
