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


def mesh_triangles(me: bpy.types.Mesh) -> np.ndarray:
    """(F, 3) vertex indices; the mesh must be all triangles."""
    me.calc_loop_triangles()
    tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    return tris.reshape(-1, 3)
