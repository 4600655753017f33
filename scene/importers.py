"""Meshes from files through Blender's own importers (OBJ with its .mtl, PLY with vertex
colours, STL, glTF), into metres; what a failed import added is removed again."""

import contextlib
import os

import bmesh
import bpy
import numpy as np

from ..facetissue_addon import units as un
from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.geometry import largest_piece, welded
from .meshes import mesh_triangles, mesh_vertices, scale_object, world_vertices

MESH_FILTER = "*.obj;*.ply;*.stl;*.glb;*.gltf"
MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".glb", ".gltf")
# Blender data an importer may add; what a failed import added is removed again.
_DATA = ("objects", "meshes", "materials", "images", "textures", "node_groups", "cameras",
         "lights", "collections", "actions", "armatures", "curves")


def data_snapshot() -> dict:
    return {name: set(getattr(bpy.data, name)) for name in _DATA}


def remove_new_data(before: dict) -> None:
    for name in _DATA:
        data = getattr(bpy.data, name)
        for block in [b for b in data if b not in before[name]]:
            data.remove(block)


@contextlib.contextmanager
def removed_on_error():
    """Whatever Blender data is added inside goes again if the block raises."""
    before = data_snapshot()
    try:
        yield
    except BaseException:
        remove_new_data(before)
        raise


def run_importer(path: str) -> None:
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        raise FaceTissueError(f"{path}: not a mesh Face Tissue reads (use "
                              + ", ".join(MESH_EXTENSIONS) + ")")
    if not os.path.isfile(path):
        raise FaceTissueError(f"{path} does not exist")
    try:
        if ext == ".obj":
            bpy.ops.wm.obj_import(filepath=path)
        elif ext == ".ply":
            bpy.ops.wm.ply_import(filepath=path)
        elif ext == ".stl":
            bpy.ops.wm.stl_import(filepath=path)
        else:
            bpy.ops.import_scene.gltf(filepath=path)
    except RuntimeError as e:
        raise FaceTissueError(f"{path}: Blender's importer failed: "
                              f"{str(e).strip().splitlines()[-1]}") from e


def import_mesh(context, path: str, units: str = 'AUTO', scale: float = 0.0,
                reference: float | None = None):
    """One mesh object from a file, through Blender's own importers, in metres.

    Several meshes in the file are joined (their placement kept); lights, cameras and
    empties are dropped. Returns (object, unit guess or None).
    """
    objects_before = set(bpy.data.objects)
    run_importer(path)
    new = [o for o in bpy.data.objects if o not in objects_before]
    meshes = [o for o in new if o.type == 'MESH']
    if not meshes:
        raise FaceTissueError(f"{path}: the file holds no mesh")
    for obj in meshes:
        if obj.parent is not None:
            world = obj.matrix_world.copy()
            obj.parent = None
            obj.matrix_world = world
    for obj in new:
        if obj.type != 'MESH':
            bpy.data.objects.remove(obj)
    obj = meshes[0]
    if len(meshes) > 1:
        with context.temp_override(active_object=obj, object=obj,
                                   selected_editable_objects=meshes, selected_objects=meshes):
            bpy.ops.object.join()
    context.view_layer.update()
    name = os.path.splitext(os.path.basename(path))[0] or "Mesh"
    obj.name = obj.data.name = name
    if len(obj.data.polygons) == 0:
        raise FaceTissueError(f"{path}: the mesh has no faces (a point cloud?): a scan or a "
                              "face needs its triangles")
    guess = None
    if scale <= 0:
        if units == 'AUTO':
            guess = un.guess_units(world_vertices(obj), reference)
            scale = guess.scale
        else:
            scale = un.unit_scale(units)
    scale_object(obj, scale)
    obj["ft_source"] = path
    obj["ft_metres_per_unit"] = scale
    return obj, guess


def keep_largest_piece(obj) -> tuple[int, int]:
    """The object's mesh cut to its largest connected piece (the face; loose bits of a
    scan go), UVs and colours kept: (pieces dropped, vertices dropped)."""
    me = obj.data
    keep, dropped = largest_piece(mesh_vertices(me), mesh_triangles(me))
    gone = int(np.count_nonzero(~keep))
    if not gone:
        return 0, 0
    bm = bmesh.new()
    bm.from_mesh(me)
    bm.verts.ensure_lookup_table()
    doomed = np.flatnonzero(~keep)
    bmesh.ops.delete(bm, geom=[bm.verts[i] for i in doomed.tolist()], context='VERTS')
    bm.to_mesh(me)
    bm.free()
    me.update()
    return dropped, gone


def merge_duplicates(obj) -> int:
    """The vertices a file split joined again (STL stores every triangle on its own, glTF
    splits at UV seams and sharp edges): a scan is one surface, its seams no holes. UVs
    and corner colours stay on the corners; a merged vertex keeps one of its (equal)
    point colours. Returns how many vertices went."""
    me = obj.data
    v = mesh_vertices(me)
    first = welded(v)
    copies = np.flatnonzero(first != np.arange(len(v)))
    if not len(copies):
        return 0
    bm = bmesh.new()
    bm.from_mesh(me)
    bm.verts.ensure_lookup_table()
    # exact copies only, by their stored coordinates: remove_doubles' distance either
    # missed most copies (Blender 4.3, at 1e-7 of a GLB's size) or joined the slivers of
    # a re-meshed scan (at 1e-5); bmesh takes the map only as BMVert pairs
    verts = bm.verts
    bmesh.ops.weld_verts(bm, targetmap={verts[i]: verts[j]
                                        for i, j in zip(copies.tolist(),
                                                        first[copies].tolist())})
    bm.to_mesh(me)
    bm.free()
    me.update()
    return len(v) - len(me.vertices)


def set_units(obj, scale: float) -> None:
    """The object rescaled from the units it was read in to ``scale`` metres per unit."""
    scale_object(obj, scale / float(obj.get("ft_metres_per_unit", 1.0)))
    obj["ft_metres_per_unit"] = scale


def file_units_size(obj) -> float:
    """The object's diagonal in its file's own units."""
    return un.diagonal(world_vertices(obj)) / float(obj.get("ft_metres_per_unit", 1.0))


def read_mesh_file(context, path: str, scale: float):
    """World vertices (metres, ``scale`` metres per file unit) and triangles of a mesh
    file, through Blender's importers, leaving no Blender data behind."""
    before = data_snapshot()
    try:
        obj, _guess = import_mesh(context, path, scale=scale)
        return world_vertices(obj), mesh_triangles(obj.data)
    finally:
        remove_new_data(before)
