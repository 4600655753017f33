"""Step 4, the tissue: prisms from the face to the exo-surface, thickness shown on both,
inverted prisms found and fixed."""

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.progress import at_once
from ..facetissue_addon.tissue import fixes
from ..facetissue_addon.tissue import prisms as tis
from ..scene.attributes import (
    get_attribute,
    group_members,
    select_vertices,
    selected_vertices,
    set_attribute,
)
from ..scene.face import skin_normals
from ..scene.meshes import (
    crc,
    edit_mode_synced,
    leave_edit_mode,
    mesh_triangles,
    mesh_vertices,
    object_mode,
    polygon_loops,
    to_world,
    world_tree,
    world_vertices,
)
from ..scene.roles import distinct, mesh_object
from ..scene.tissue import (
    USER_ATTRIBUTE,
    read_tissue,
    refresh_face,
    tissue_object,
    update_tissue,
    write_face_attributes,
    write_tissue,
)
from ..scene.views import show_colours
from .jobs import JobOperator, reports_errors

FILL_ITEMS = [
    ('UNIFORM', "Uniform", "The report's way: the plain mean of the neighbours' thickness"),
    ('WEIGHTED', "Weighted", "Neighbours weighted by nearness and by how alike their normals "
     "are, so thickness does not leak across creases"),
]
KEEP_ITEMS = [
    ('THICKNESS', "Thickness", "Every pillar keeps its length (within 10%); an inner point "
     "that cannot then lie on the exo-surface stays off it (reported)"),
    ('BONE', "Bone", "Every inner point stays on the exo-surface; a turned pillar takes the "
     "length to it (reported as the mean thickness)"),
]
FIX_ITEMS = [
    ('LOCAL', "Local", "Turn the pillars of inverted prisms and their neighbours, inner points "
     "moved along the exo-surface: the tissue keeps its thickness"),
    ('SCALE', "Scale", "The report's way: shrink all thickness by one factor, keeping the "
     "ratios, until no prism is inverted"),
]


# -- reading the scene ---------------------------------------------------------------------

def face_and_wall(context):
    face = mesh_object(context, "face", faces=False)
    wall = mesh_object(context, "exo_surface", faces=False)
    distinct((face, "face"), (wall, "exo-surface"))
    return face, wall


def face_arrays(face):
    """World vertices and triangles (polygons triangulated, in order) of the face's mesh."""
    edit_mode_synced(face)
    if len(face.data.polygons) == 0:
        raise FaceTissueError(f"{face.name} has no polygons: a tissue needs face triangles")
    return world_vertices(face), mesh_triangles(face.data).astype(np.int64)


class _Cache:
    """The last wall tree, face topology and rays: rebuilding with other rules (a new
    maximum thickness, the other fill) casts nothing again, and a face that only moved
    keeps its topology."""

    def __init__(self):
        self.clear()

    def clear(self):
        self.wall_key = self.wall = self.wall_center = None
        self.topology_key = self.topology = self.face_polygons = None
        self.rays_key = self.seed = self.rays = None

    def wall_tree(self, obj):
        me = obj.data
        local = mesh_vertices(me)
        key = (obj.name, len(me.polygons), crc(local, np.array(obj.matrix_world)))
        if key != self.wall_key:
            if len(me.polygons) == 0:
                raise FaceTissueError(f"{obj.name} has no polygons to cast rays against")
            self.wall = world_tree(obj)
            self.wall_center = to_world(obj, local).mean(axis=0)
            self.wall_key = key
        return self.wall, self.wall_center

    def face_loops(self, me):
        """The face's polygon loops, kept with its topology."""
        if self.face_polygons is None or len(self.face_polygons[0]) != len(me.loops):
            self.face_polygons = polygon_loops(me)
        return self.face_polygons

    def seed_and_rays(self, verts, tris, bvh, center, normals=None):
        topology_key = (len(verts), crc(tris))
        key = (crc(verts), topology_key, self.wall_key,
               None if normals is None else crc(normals))
        if key != self.rays_key:
            if topology_key != self.topology_key:
                self.topology = tis.topology(tris, len(verts)) if len(tris) else None
                self.topology_key = topology_key
                self.face_polygons = None
            seed = tis.seed_surface(verts, tris, self.topology, normals)
            tis.check_outward(seed, center)
            self.seed, self.rays = seed, tis.cast_rays(seed, bvh)
            self.rays_key = key
        return self.seed, self.rays


cache = _Cache()


class FACETISSUE_OT_build_tissue(bpy.types.Operator):
    """Extend every face triangle inward along the negative vertex normals to the
    exo-surface: the prismatic tissue model, and the skin thickness on the face"""

    bl_idname = "facetissue.build_tissue"
    bl_label = "Build Tissue"
    bl_options = {'REGISTER', 'UNDO'}

    max_thickness: FloatProperty(
        name="Max Thickness", default=0.0, min=0.0, soft_max=0.05, subtype='DISTANCE',
        unit='LENGTH', description="Thicker hits are rejected and filled from the neighbours "
        "(0: no limit)")
    fill: EnumProperty(name="Fill", items=FILL_ITEMS, default='WEIGHTED',
                       description="How rejected vertices take their thickness from their "
                       "neighbours")
    problem_group: StringProperty(
        name="Problem Group", default="FT Problem",
        description="Vertex group of the face whose vertices cast no ray and are filled from "
        "their neighbours")

    @classmethod
    def poll(cls, context):
        s = context.scene.facetissue
        if s.face is None or s.exo_surface is None:
            cls.poll_message_set("Set the face and the exo-surface first")
            return False
        return True

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face, wall = face_and_wall(context)
        verts, tris = face_arrays(face)
        bvh, center = cache.wall_tree(wall)
        seed, rays = cache.seed_and_rays(verts, tris, bvh, center, skin_normals(face))
        user = get_attribute(face.data, USER_ATTRIBUTE, 'POINT')
        problem = group_members(face, self.problem_group)
        model = tis.build(seed, rays, max_thickness=self.max_thickness, fill=self.fill,
                          problem=problem, user=user)
        leave_edit_mode(face)
        kept = write_tissue(context, model, face)  # sets the colour scale's top
        write_face_attributes(face, model.thickness.values, model.inverted, s.tissue_scale_max,
                              cache.face_loops(face.data))
        show_colours(context)
        s.tissue_report = model.summary
        if kept:
            self.report({'WARNING'}, f"{model.summary}. The tissue had been edited by hand: "
                        f"those edits are kept in the mesh '{kept}'")
        else:
            self.report({'INFO'}, model.summary)
        return {'FINISHED'}


def select_prisms(me, triangles, inverted):
    """Select the inverted prisms' vertices (and what lies between them), nothing else."""
    n = len(me.vertices) // 2
    vsel = np.zeros(len(me.vertices), bool)
    corners = triangles[inverted].ravel()
    vsel[corners] = vsel[corners + n] = True
    select_vertices(me, vsel)


class FACETISSUE_OT_check_prisms(bpy.types.Operator):
    """Find the inverted prisms from the tissue's vertices as they are now, select their
    vertices and colour them red: move inner vertices in Edit Mode, then check again"""

    bl_idname = "facetissue.check_prisms"
    bl_label = "Check Prisms"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        obj = tissue_object(context)
        outer, inner, tris = read_tissue(obj)
        with object_mode(obj):
            thickness, inverted = update_tissue(obj, outer, inner, tris, move_inner=False)
            select_prisms(obj.data, tris, inverted)
        refresh_face(context, thickness, inverted)
        count = int(inverted.sum())
        s = context.scene.facetissue
        s.tissue_report = (f"{count} of {len(tris):,} prisms inverted, thickness "
                           f"{thickness.min() * 1000:.1f}-{thickness.max() * 1000:.1f} mm")
        self.report({'WARNING'} if count else {'INFO'}, s.tissue_report
                    + (": their vertices are selected" if count else ""))
        return {'FINISHED'}


class FACETISSUE_OT_fix_inverted(JobOperator, bpy.types.Operator):
    """Fix the inverted prisms by moving inner points"""

    bl_idname = "facetissue.fix_inverted"
    bl_label = "Fix Inverted Prisms"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Fixing inverted prisms"

    method: EnumProperty(name="Method", items=FIX_ITEMS, default='LOCAL')
    keep: EnumProperty(
        name="Keep", default='THICKNESS', items=KEEP_ITEMS,
        description="LOCAL: what a turned pillar keeps when it cannot keep both")
    shortest: FloatProperty(
        name="Shortest", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
        description="LOCAL: pillars that turning cannot fix are shortened down to this "
        "fraction of their length at most (1: never; what is left stays for fixing by hand)")
    use_modal: BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        obj = tissue_object(context)
        outer, inner, tris = read_tissue(obj)
        self._tissue = obj.name, outer, tris
        if self.method == 'SCALE':
            return at_once(fixes.fix_by_scaling, outer, inner, tris)
        wall, on_wall = self._wall(context, inner)
        # LOCAL takes seconds on a real head: a step, with progress and Esc
        return fixes.fix_locally_step(outer, inner, tris, wall, on_wall, keep=self.keep,
                                      shortest=self.shortest)

    def finish(self, context, fix):
        name, outer, tris = self._tissue
        obj = bpy.data.objects[name]
        with object_mode(obj):
            thickness, inverted = update_tissue(obj, outer, fix.inner, tris)
        refresh_face(context, thickness, inverted)
        context.scene.facetissue.tissue_report = fix.summary
        self.warn = bool(fix.after)
        return fix.summary

    @staticmethod
    def _wall(context, inner):
        """The exo-surface, and which inner points lie on it now."""
        obj = context.scene.facetissue.exo_surface
        if obj is None or obj.type != 'MESH':
            return None, None
        bvh, _center = cache.wall_tree(obj)
        wall = fixes.Wall(bvh)
        return wall, np.linalg.norm(wall.project(inner) - inner, axis=1) < 1e-5


class FACETISSUE_OT_set_thickness(bpy.types.Operator):
    """Set the skin thickness of the face's selected vertices by hand (0 clears it): the
    build then uses it instead of the ray (nose tip, eyelids, ...)"""

    bl_idname = "facetissue.set_thickness"
    bl_label = "Set Thickness"
    bl_options = {'REGISTER', 'UNDO'}

    value: FloatProperty(name="Thickness", default=0.005, min=0.0, soft_max=0.05,
                         subtype='DISTANCE', unit='LENGTH',
                         description="Skin thickness for the selected vertices (0 clears)")

    @classmethod
    def poll(cls, context):
        face = context.scene.facetissue.face
        if face is None or face.mode != 'EDIT':
            cls.poll_message_set("Select the face's vertices in Edit Mode")
            return False
        return True

    @reports_errors
    def execute(self, context):
        face = context.scene.facetissue.face
        with object_mode(face):
            me = face.data
            sel = selected_vertices(me)
            if not sel.any():
                raise FaceTissueError(f"no vertex of {face.name} is selected")
            values = get_attribute(me, USER_ATTRIBUTE, 'POINT')
            if values is None:
                values = np.zeros(len(me.vertices), np.float32)
            values[sel] = self.value
            set_attribute(me, USER_ATTRIBUTE, 'POINT', 'FLOAT', values)
        what = f"{self.value * 1000:.1f} mm" if self.value > 0 else "cleared"
        self.report({'INFO'}, f"thickness {what} on {int(sel.sum())} vertices of {face.name}")
        return {'FINISHED'}


classes = (FACETISSUE_OT_build_tissue, FACETISSUE_OT_check_prisms, FACETISSUE_OT_fix_inverted,
           FACETISSUE_OT_set_thickness)
