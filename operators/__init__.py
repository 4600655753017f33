"""Operators: read the context, call the core, write Blender data."""

import bpy

from . import (
    export_ops,
    handlers,
    import_ct,
    properties,
    registration_ops,
    skull_surface,
    tissue_ops,
)

_modules = (properties, import_ct, skull_surface, registration_ops, tissue_ops, export_ops)
classes = tuple(c for m in _modules for c in m.classes)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    properties.register()
    handlers.register()


def unregister():
    tissue_ops.cache.clear()
    handlers.unregister()
    properties.unregister()
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
