"""The Face Tissue tab in the 3D viewport sidebar, and the menu entries."""

import bpy

from . import ct_panel, export_panel, registration_panel, skull_panel, tissue_panel

classes = (ct_panel.classes + skull_panel.classes + registration_panel.classes
           + tissue_panel.classes + export_panel.classes)


def menu_import(self, _context):
    self.layout.operator("facetissue.import_ct", text="CT Volume (Face Tissue)")


def menu_export(self, _context):
    self.layout.operator("facetissue.export_tissue", text="Facial Tissue (Face Tissue)")


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)
    registration_panel.register()


def unregister():
    registration_panel.unregister()
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
