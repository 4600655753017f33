"""Face Tissue: facial soft-tissue models from a CT scan and a face mesh."""

from . import operators, panels


def register():
    operators.register()
    panels.register()


def unregister():
    panels.unregister()
    operators.unregister()
