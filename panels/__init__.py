"""The Face Tissue tab in the 3D viewport sidebar, and the menu entries."""

import bpy

from . import ct_panel, registration_panel, skull_panel, tissue_panel

classes = (ct_panel.classes + skull_panel.classes + registration_panel.classes
           + tissue_panel.classes)


def menu_import(self, _context):
    self.layout.operator("facetissue.import_ct", text="CT Volume (Face Tissue)")


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    registration_panel.register()


def unregister():
    registration_panel.unregister()
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
