"""Step 5, Export: the tissue to mass-spring and FEM solvers."""

import bpy

from .sidebar import SidebarPanel, next_step


class FACETISSUE_PT_export(SidebarPanel, bpy.types.Panel):
    bl_label = "5 Export"
    bl_idname = "FACETISSUE_PT_export"

    def draw(self, context):
        layout = self.layout
        s = context.scene.facetissue
        col = layout.column()
        col.enabled = s.tissue is not None
        col.operator("facetissue.export_tissue", icon='EXPORT',
                     text="Export Tissue..." if s.tissue else "Export Tissue (build it first)")
        col.label(text=".vtu .msh .inp .feb .json .csv: the extension picks")
        if s.export_report:
            layout.label(text=s.export_report, icon='INFO')
        next_step(layout, "6 Animate", [] if s.tissue else ["build the tissue"])


classes = (FACETISSUE_PT_export,)
