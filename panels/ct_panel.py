"""Step 1, CT: the scan, its thresholds and the meshes it made."""

import bpy

from .sidebar import SidebarPanel, next_step


class FACETISSUE_PT_ct(SidebarPanel, bpy.types.Panel):
    bl_label = "1 CT"
    bl_idname = "FACETISSUE_PT_ct"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        settings = context.scene.facetissue
        layout.prop(settings, "ct_path", text="Scan")
        col = layout.column(align=True, heading="Thresholds (HU)")
        col.prop(settings, "bone_threshold", text="Bone")
        col.prop(settings, "skin_threshold", text="Skin")
        layout.prop(settings, "target_faces")
        row = layout.row()
        row.enabled = bool(settings.ct_path)
        op = row.operator("facetissue.import_ct", text="Import CT" if settings.ct_path
                          else "Import CT (choose a scan first)", icon='IMPORT')
        op.filepath = settings.ct_path
        op.bone_threshold = settings.bone_threshold
        op.skin_threshold = settings.skin_threshold
        op.target_faces = settings.target_faces
        layout.operator("facetissue.import_ct", text="Browse and Import...", icon='FILEBROWSER')
        box = layout.box()
        box.prop(settings, "ct_bone", text="Bone")
        box.prop(settings, "ct_skin", text="Skin")
        for obj in (settings.ct_bone, settings.ct_skin):
            if obj is not None and obj.type == 'MESH':
                box.label(text=f"{obj.name}: {len(obj.data.polygons):,} triangles")
        if settings.ct_report:
            box.label(text=settings.ct_report, icon='INFO')
        next_step(layout, "2 Skull Surface",
                  [] if (settings.skull or settings.ct_bone) else ["import a CT or pick a skull"])


classes = (FACETISSUE_PT_ct,)
