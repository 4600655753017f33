"""Step 3, Registration: the pairs, the fit, the refinement; the pairs drawn in the viewport."""

import blf
import bpy
import gpu
from bpy_extras.view3d_utils import location_3d_to_region_2d
from gpu_extras.batch import batch_for_shader
from mathutils import Vector

from .sidebar import SidebarPanel, next_step


class FACETISSUE_UL_landmarks(bpy.types.UIList):
    def draw_item(self, _context, layout, _data, item, _icon, _active_data, _prop, index):
        row = layout.row(align=True)
        row.prop(item, "enabled", text="")
        row.label(text=f"{index + 1}: face {item.source_index} \u2192 CT {item.target_index}")
        row.label(text=f"{item.residual * 1000:.2f} mm" if item.residual >= 0 else "")


class FACETISSUE_PT_registration(SidebarPanel, bpy.types.Panel):
    bl_label = "3 Registration"
    bl_idname = "FACETISSUE_PT_registration"

    def draw(self, context):
        layout = self.layout
        s = context.scene.facetissue
        col = layout.column()
        col.use_property_split = True
        col.prop(s, "face")
        col.prop(s, "ct_skin", text="CT Skin")
        row = layout.row()
        row.template_list("FACETISSUE_UL_landmarks", "", s, "landmarks", s, "landmarks_index",
                          rows=4)
        side = row.column(align=True)
        side.operator("facetissue.landmark_add", icon='ADD', text="")
        side.operator("facetissue.landmark_remove", icon='REMOVE', text="")
        side.separator()
        side.operator("facetissue.landmark_move", icon='TRIA_UP', text="").direction = 'UP'
        side.operator("facetissue.landmark_move", icon='TRIA_DOWN', text="").direction = 'DOWN'
        if s.face is None or s.ct_skin is None:
            layout.label(text="Set the face and the CT skin first", icon='INFO')
        else:
            layout.label(text="Add: one vertex selected on each, both in Edit Mode",
                         icon='RESTRICT_SELECT_OFF')
        layout.prop(s, "register_mode", expand=True)
        row = layout.row(align=True)
        row.enabled = s.face is not None and s.ct_skin is not None
        row.operator("facetissue.align_landmarks", icon='CON_TRANSLIKE').mode = s.register_mode
        row.operator("facetissue.refine_icp", icon='SNAP_FACE')
        layout.prop(s, "show_landmarks")
        if s.registration_report:
            layout.label(text=s.registration_report, icon='INFO')
        next_step(layout, "4 Tissue", [what for what, ok in (
            ("pick the face", s.face is not None),
            ("build the exo-surface", s.exo_surface is not None)) if not ok])


def _pair_positions(context):
    s = context.scene.facetissue
    face, skin = s.face, s.ct_skin
    pairs = []
    for k, lm in enumerate(s.landmarks):
        a = face.matrix_world @ Vector(lm.source_co) if face else Vector(lm.source_co)
        if face and 0 <= lm.source_index < len(face.data.vertices):
            a = face.matrix_world @ face.data.vertices[lm.source_index].co
        b = Vector(lm.target_co)
        if skin and 0 <= lm.target_index < len(skin.data.vertices):
            b = skin.matrix_world @ skin.data.vertices[lm.target_index].co
        pairs.append((k, a, b, lm.enabled))
    return pairs


drawn = {"pairs": 0}  # how many times the pairs were drawn (checked by the GUI test)


def draw_pairs_3d():
    context = bpy.context
    s = getattr(context.scene, "facetissue", None)
    if s is None or not s.show_landmarks or not len(s.landmarks):
        return
    pairs = _pair_positions(context)
    shader = gpu.shader.from_builtin('UNIFORM_COLOR')
    lines = [p for _k, a, b, _e in pairs for p in (a, b)]
    gpu.state.blend_set('ALPHA')
    gpu.state.line_width_set(2.0)
    shader.uniform_float("color", (1.0, 0.8, 0.1, 0.9))
    batch_for_shader(shader, 'LINES', {"pos": lines}).draw(shader)
    gpu.state.point_size_set(8.0)
    shader.uniform_float("color", (0.2, 0.7, 1.0, 1.0))
    batch_for_shader(shader, 'POINTS', {"pos": [a for _k, a, _b, _e in pairs]}).draw(shader)
    shader.uniform_float("color", (1.0, 0.3, 0.3, 1.0))
    batch_for_shader(shader, 'POINTS', {"pos": [b for _k, _a, b, _e in pairs]}).draw(shader)
    gpu.state.blend_set('NONE')
    drawn["pairs"] += 1


def draw_pairs_labels():
    context = bpy.context
    s = getattr(context.scene, "facetissue", None)
    if s is None or not s.show_landmarks or not len(s.landmarks):
        return
    region, rv3d = context.region, context.region_data
    font = 0
    blf.size(font, 14)
    for k, a, _b, enabled in _pair_positions(context):
        xy = location_3d_to_region_2d(region, rv3d, a)
        if xy is not None:
            blf.color(font, 1.0, 1.0, 1.0, 1.0 if enabled else 0.4)
            blf.position(font, xy.x + 6, xy.y + 6, 0)
            blf.draw(font, str(k + 1))


classes = (FACETISSUE_UL_landmarks, FACETISSUE_PT_registration)
_handles = []


def register():
    _handles.append(bpy.types.SpaceView3D.draw_handler_add(draw_pairs_3d, (), 'WINDOW',
                                                           'POST_VIEW'))
    _handles.append(bpy.types.SpaceView3D.draw_handler_add(draw_pairs_labels, (), 'WINDOW',
                                                           'POST_PIXEL'))


def unregister():
    while _handles:
        bpy.types.SpaceView3D.draw_handler_remove(_handles.pop(), 'WINDOW')
