"""Handlers: painted masks are kept when the file is saved."""

import bpy
from bpy.app.handlers import persistent


@persistent
def repack_painted_images(*_args):
    """Generated images keep their pixels in the .blend only packed, and a painted one is
    dirty, its packed copy stale: pack the height map and the masks as the file is written."""
    for scene in bpy.data.scenes:
        s = scene.facetissue
        for img in (s.height_map, s.use_mask, s.bad_mask):
            if img is not None and (img.packed_file is None or img.is_dirty):
                img.pack()


def register():
    bpy.app.handlers.save_pre.append(repack_painted_images)


def unregister():
    if repack_painted_images in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.remove(repack_painted_images)
