"""Step 1, CT: the scan, its thresholds and the meshes it made."""

import bpy

from ..operators import ct_series
from ..scene.images import histogram_collection, histogram_image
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
        ct_series.draw_series(layout, settings.ct_path, settings, "ct_series")
        layout.row().prop(settings, "ct_thresholds", expand=True)
        col = layout.column(align=True, heading="Thresholds (HU)")
        col.prop(settings, "bone_threshold", text="Bone")
        col.prop(settings, "skin_threshold", text="Skin")
        draw_histogram(layout, settings)
        layout.prop(settings, "target_faces")
        layout.prop(settings, "ct_voxel_size")
        row = layout.row()
        row.enabled = bool(settings.ct_path)
        op = row.operator("facetissue.import_ct", text="Import CT" if settings.ct_path
                          else "Import CT (choose a scan first)", icon='IMPORT')
        op.filepath = settings.ct_path
        op.bone_threshold = settings.bone_threshold
        op.skin_threshold = settings.skin_threshold
        op.target_faces = settings.target_faces
        op.thresholds = settings.ct_thresholds
        op.voxel_size = settings.ct_voxel_size
        choice = settings.ct_series if len(ct_series.series_at(settings.ct_path)) > 1 else ""
        op.series_uid = "" if choice in ("", ct_series.LARGEST) else choice
        op = layout.operator("facetissue.import_ct", text="Browse and Import...",
                             icon='FILEBROWSER')
        op.thresholds = settings.ct_thresholds
        op.voxel_size = settings.ct_voxel_size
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


def draw_histogram(layout, settings) -> None:
    """The last import's histogram with both levels (skin pink, bone ivory), which follow
    the sliders above: where the levels cut the scan's values, at a glance."""
    coll = histogram_collection(settings)
    image = histogram_image()
    if coll is None or image is None:
        return
    box = layout.box()
    col = box.column(align=True)
    col.template_icon(icon_value=image.preview_ensure().icon_id, scale=10.0)
    lo, hi = coll["ft_histogram_range"]
    units = coll.get("ft_histogram_units", "HU")
    row = col.row()
    row.alignment = 'CENTER'
    row.label(text=f"{lo:.0f}")
    row.label(text="HU (auto)" if coll.get("ft_auto") else units)
    row.label(text=f"{hi:.0f}")


classes = (FACETISSUE_PT_ct,)
