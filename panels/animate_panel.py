"""Step 6, Animate: the muscles and their activations, expressions, the bake."""

import bpy

from .sidebar import SidebarPanel, next_step

MUSCLES = "FT Muscles"


class FACETISSUE_UL_muscles(bpy.types.UIList):
    def draw_item(self, _context, layout, _data, item, _icon, _active_data, _prop, _index):
        p = item.facetissue_muscle
        row = layout.row(align=True)
        row.label(text=item.name, icon='FORCE_MAGNETIC' if p.kind == 'SPHINCTER'
                  else 'CON_TRACKTO')
        row.prop(p, "activation", text="", slider=True)

    def filter_items(self, _context, data, propname):
        items = getattr(data, propname)
        flags = [self.bitflag_filter_item if o.type == 'MESH' and o.facetissue_muscle.is_muscle
                 else 0 for o in items]
        return flags, []


class FACETISSUE_PT_animate(SidebarPanel, bpy.types.Panel):
    bl_label = "6 Animate"
    bl_idname = "FACETISSUE_PT_animate"

    def draw(self, context):
        layout = self.layout
        s = context.scene.facetissue
        coll = bpy.data.collections.get(MUSCLES)
        missing = [what for what, ok in (("build the tissue", s.tissue is not None),
                                         ("build the exo-surface", s.exo_surface is not None))
                   if not ok]
        row = layout.row(align=True)
        row.enabled = not missing
        row.operator("facetissue.add_muscle_template", icon='OUTLINER_OB_ARMATURE',
                     text="Add Muscle Template")
        row = layout.row(align=True)
        row.enabled = not missing
        row.operator("facetissue.add_muscle", text="Linear", icon='ADD').kind = 'LINEAR'
        row.operator("facetissue.add_muscle", text="Sphincter", icon='ADD').kind = 'SPHINCTER'
        layout.label(text="Add: head then tail selected on the tissue (Edit Mode)",
                     icon='RESTRICT_SELECT_OFF')
        if coll is not None and len(coll.objects):
            layout.template_list("FACETISSUE_UL_muscles", "", coll, "objects", s,
                                 "muscle_index", rows=6)
            if 0 <= s.muscle_index < len(coll.objects):
                muscle = coll.objects[s.muscle_index]
                p = muscle.facetissue_muscle
                col = layout.column(align=True)
                col.use_property_split = True
                col.prop(p, "force")
                if p.kind == 'LINEAR':
                    col.prop(p, "zone_angle")
                    col.prop(p, "fall_off_start")
                    col.prop(p, "fall_off_end")
            layout.operator("facetissue.live_preview", icon='PLAY' if not s.live_preview
                            else 'PAUSE', depress=s.live_preview,
                            text="Live Preview" if not s.live_preview else "Stop Live Preview")
        box = layout.box()
        box.label(text="Expressions (shape keys)", icon='SHAPEKEY_DATA')
        row = box.row(align=True)
        row.prop(s, "expression_preset", text="")
        op = row.operator("facetissue.bake_expression", text="Bake")
        op.preset = s.expression_preset
        box.operator("facetissue.bake_expression", text="Bake Current Activations"
                     ).preset = 'CURRENT'
        box = layout.box()
        box.label(text="Simulate the keyframes (point cache)", icon='RENDER_ANIMATION')
        row = box.row(align=True)
        row.prop(context.scene, "frame_start", text="Start")
        row.prop(context.scene, "frame_end", text="End")
        op = box.operator("facetissue.simulate", icon='PHYSICS')
        op.frame_start, op.frame_end = context.scene.frame_start, context.scene.frame_end
        if s.animate_report:
            col = layout.column(align=True)
            for k, part in enumerate(s.animate_report.split("; ")):
                col.label(text=part, icon='INFO' if k == 0 else 'BLANK1')
        if missing:  # the last step: nothing comes next
            next_step(layout, "Animate", missing)


classes = (FACETISSUE_UL_muscles, FACETISSUE_PT_animate)
