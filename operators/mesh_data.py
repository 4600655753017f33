"""Numpy arrays to and from Blender meshes, in bulk (``foreach_set``/``foreach_get``)."""

import bpy
import numpy as np


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray,
                     smooth: bool = True) -> bpy.types.Mesh:
    """A triangle mesh from (N, 3) vertices and (F, 3) vertex indices."""
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(vertices))
    me.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    me.loops.add(faces.size)
    me.loops.foreach_set("vertex_index", faces.ravel())
    me.polygons.add(len(faces))
    me.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    if smooth:
        me.polygons.foreach_set("use_smooth", np.ones(len(faces), dtype=bool))
    me.update(calc_edges=True)
    return me


def mesh_vertices(me: bpy.types.Mesh) -> np.ndarray:
    co = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def to_world(obj, local: np.ndarray) -> np.ndarray:
    """Points in the object's coordinates to world space (float64)."""
    m = np.array(obj.matrix_world)
    return np.asarray(local, np.float64) @ m[:3, :3].T + m[:3, 3]


def to_local(obj, world: np.ndarray) -> np.ndarray:
    """World points to the object's coordinates."""
    inv = np.linalg.inv(np.array(obj.matrix_world))
    return np.asarray(world, np.float64) @ inv[:3, :3].T + inv[:3, 3]


def world_vertices(obj) -> np.ndarray:
    return to_world(obj, mesh_vertices(obj.data))


def mesh_triangles(me: bpy.types.Mesh) -> np.ndarray:
    """(F, 3) vertex indices; the mesh must be all triangles."""
    me.calc_loop_triangles()
    tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    return tris.reshape(-1, 3)


def mesh_from_polygons(name: str, vertices: np.ndarray, loops: np.ndarray,
                       loop_starts: np.ndarray) -> bpy.types.Mesh:
    """A mesh of any polygons: ``loops`` the vertex indices of all polygons in a row,
    ``loop_starts`` where each polygon begins."""
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(vertices))
    me.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    me.loops.add(len(loops))
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(loops, dtype=np.int32))
    me.polygons.add(len(loop_starts))
    me.polygons.foreach_set("loop_start", np.ascontiguousarray(loop_starts, dtype=np.int32))
    me.update(calc_edges=True)
    return me


def mesh_polygons(me: bpy.types.Mesh) -> tuple[np.ndarray, np.ndarray]:
    """(loops' vertex indices, polygons' loop starts)."""
    loops = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loops)
    starts = np.empty(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get("loop_start", starts)
    return loops, starts


def set_attribute(me: bpy.types.Mesh, name: str, domain: str, kind: str,
                  values: np.ndarray) -> None:
    """Create or replace a generic attribute and fill it in one call."""
    attr = me.attributes.get(name)
    if attr is not None and (attr.domain != domain or attr.data_type != kind):
        me.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = me.attributes.new(name, kind, domain)
    field = {"FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector"}.get(kind, "value")
    attr.data.foreach_set(field, np.ascontiguousarray(values).ravel())


def get_attribute(me: bpy.types.Mesh, name: str, domain: str, dtype=np.float32):
    """A point/face attribute as an array, or None when the mesh has none of that name."""
    attr = me.attributes.get(name)
    if attr is None or attr.domain != domain:
        return None
    out = np.empty(len(attr.data), dtype=dtype)
    attr.data.foreach_get("value", out)
    return out


def set_colours(me: bpy.types.Mesh, name: str, corner_rgba: np.ndarray) -> None:
    """A corner colour attribute (linear RGBA) made the one Solid mode shows."""
    set_attribute(me, name, 'CORNER', 'FLOAT_COLOR', corner_rgba.astype(np.float32))
    attr = me.color_attributes[name]
    me.color_attributes.active_color = attr
    me.color_attributes.render_color_index = me.color_attributes.find(name)
