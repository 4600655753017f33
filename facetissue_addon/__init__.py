"""Face Tissue core: CT volumes, iso-surfaces, height maps, registration, tissue, export.

Plain numpy (and mathutils where Blender's spatial structures help); no bpy.
"""
