"""Step 6, the tissue moves: muscles on the face (Waters 1987), the mass-spring model
(Lee, Terzopoulos and Waters 1995) solved for expressions, baked to shape keys and to a
point cache the artist scrubs.

A muscle is a mesh object in the "FT Muscles" collection: a LINEAR muscle's two
vertices are its head (on the exo-surface) and its tail (its insertion); a
SPHINCTER's first three are its centre and the ends of its long and short semi-axes,
the rest a ring to see it by. Move the vertices to move the muscle. Its activation
(0-1) and its settings are ``object.facetissue_muscle``; the activation can be
keyframed.
"""

import os

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..facetissue_addon import muscles as mus
from ..facetissue_addon import pointcache
from ..facetissue_addon import simulation as sim
from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.registration import bvh_nearest
from .export_ops import tissue_model
from .jobs import JobOperator, reports_errors
from .mesh_data import (
    mesh_triangles,
    mesh_vertices,
    object_mode,
    to_local,
    world_vertices,
)
from .tissue_ops import tissue_object

MUSCLES = "FT Muscles"
LIVE_KEY = "FT Live"
LINEAR_COLOUR = (0.85, 0.15, 0.15, 1.0)
SPHINCTER_COLOUR = (0.95, 0.55, 0.10, 1.0)
PRESET_ITEMS = [(name, name, f"FACS {mus.FACS.get(name, '')}: " + ", ".join(
    f"{m} {a:g}" for m, a in acts.items())) for name, acts in mus.PRESETS.items()]


# -- muscles as objects -----------------------------------------------------------------------

def muscle_objects(scene=None):
    scene = scene or bpy.context.scene
    return [o for o in scene.objects if o.type == 'MESH' and o.facetissue_muscle.is_muscle]


def muscle_from_object(obj) -> mus.Muscle:
    """The core's muscle from its object: geometry from the vertices (world), the rest
    from ``facetissue_muscle``."""
    p = obj.facetissue_muscle
    v = world_vertices(obj)
    if p.kind == 'LINEAR':
        if len(v) < 2:
            raise FaceTissueError(f"muscle {obj.name!r} lost its vertices: add it again")
        return mus.Muscle(obj.name, mus.LINEAR, v[0], v[1], zone_angle=p.zone_angle,
                          fall_off_start=p.fall_off_start, fall_off_end=p.fall_off_end,
                          force=p.force, activation=p.activation)
    if len(v) < 3:
        raise FaceTissueError(f"muscle {obj.name!r} lost its vertices: add it again")
    return mus.Muscle(obj.name, mus.SPHINCTER, v[0], v[1], force=p.force,
                      activation=p.activation, minor=float(np.linalg.norm(v[2] - v[0])),
                      normal=np.array(p.normal))


def muscle_geometry(m: mus.Muscle) -> np.ndarray:
    """The display vertices of a muscle (world): see the module's text."""
    if m.kind == mus.LINEAR:
        return np.stack([m.head, m.tail])
    ex, ey, _n = m.frame()
    lx, ly = m.semi_axes
    angle = np.linspace(0, 2 * np.pi, 33)[:-1]
    ring = m.head + np.cos(angle)[:, None] * lx * ex + np.sin(angle)[:, None] * ly * ey
    return np.concatenate([[m.head, m.head + lx * ex, m.head + ly * ey], ring])


def write_muscle(context, m: mus.Muscle):
    """Create or update the object of a muscle (by name) in the FT Muscles collection."""
    coll = bpy.data.collections.get(MUSCLES)
    if coll is None:
        coll = bpy.data.collections.new(MUSCLES)
    if coll.name not in context.scene.collection.children:
        context.scene.collection.children.link(coll)
    verts = muscle_geometry(m)
    if m.kind == mus.LINEAR:
        edges = np.array([[0, 1]])
    else:
        ring = np.arange(3, len(verts))
        edges = np.concatenate([np.stack([ring, np.roll(ring, -1)], 1), [[0, 1], [0, 2]]])
    me = bpy.data.meshes.new(m.name)
    me.from_pydata(verts.tolist(), edges.tolist(), [])  # a few vertices: no bulk needed
    obj = bpy.data.objects.get(m.name)
    if obj is not None and obj.type == 'MESH' and obj.facetissue_muscle.is_muscle:
        old = obj.data
        obj.data = me
        if old.users == 0:
            bpy.data.meshes.remove(old)
    else:
        obj = bpy.data.objects.new(m.name, me)
        coll.objects.link(obj)
    obj.matrix_world.identity()
    obj.display_type = 'WIRE'
    obj.show_in_front = True
    obj.color = LINEAR_COLOUR if m.kind == mus.LINEAR else SPHINCTER_COLOUR
    p = obj.facetissue_muscle
    p.is_muscle = True
    p.kind = m.kind
    p.force, p.activation = m.force, m.activation
    p.zone_angle, p.fall_off_start, p.fall_off_end = (m.zone_angle, m.fall_off_start,
                                                      m.fall_off_end)
    if m.normal is not None:
        p.normal = m.frame()[2].tolist()
    return obj


# -- the model ----------------------------------------------------------------------------------

class _Cache:
    """The last model and simulation, kept while the tissue and the muscles stay as they
    are: a factorised model answers an expression in a second, and the live preview in
    tens of milliseconds."""

    def __init__(self):
        self.clear()

    def clear(self):
        self.key = self.ms = self.nearest = self.simulation = self.preview = None
        self.muscle_key = None

    def model(self, context):
        s = context.scene.facetissue
        model, inverted = tissue_model(context)
        wall = s.exo_surface
        if wall is None or wall.type != 'MESH':
            raise FaceTissueError("no exo-surface set: the skull keeps the tissue out of the "
                                  "bone (build it in panel 2)")
        wv = mesh_vertices(wall.data)
        key = (hash(model.outer.tobytes()), hash(model.inner.tobytes()),
               hash(np.asarray(model.triangles).tobytes()), wall.name, hash(wv.tobytes()),
               hash(np.array(wall.matrix_world).tobytes()))
        if key != self.key:
            if inverted.any():
                raise FaceTissueError(
                    f"{int(inverted.sum())} of {len(inverted):,} prisms are inverted: the "
                    "simulation needs proper prisms. Check Prisms selects them; fix them "
                    "(Fix Inverted Prisms, or by hand) and simulate again")
            self.clear()
            from ..facetissue_addon import mass_spring

            self.ms = mass_spring.build(model)
            self.nearest = bvh_nearest(world_vertices(wall), mesh_triangles(wall.data))
            self.key = key
        return self.ms, self.nearest

    def simulation_for(self, context, muscles):
        ms, nearest = self.model(context)
        if not muscles:
            raise FaceTissueError("no muscles: add the template (Add Muscle Template) or a "
                                  "muscle (two vertices selected on the tissue)")
        muscle_key = tuple((m.name, m.kind, tuple(np.round(m.head, 9)), tuple(np.round(m.tail, 9)),
                            m.zone_angle, m.fall_off_start, m.fall_off_end, m.force, m.minor)
                           for m in muscles)
        if muscle_key != self.muscle_key or self.simulation is None:
            self.simulation = sim.Simulation(ms, muscles, nearest)
            self.preview = None
            self.muscle_key = muscle_key
        return self.simulation


cache = _Cache()


def face_landmarks(face):
    """The muscle template's landmark vertex groups of the face, if it has them all."""
    if face is None:
        return None
    from .scan_ops import vertex_group_weights

    groups = vertex_group_weights(face, set(mus.landmark_names()))
    if not groups:
        return None
    return {name: ids for name, (ids, _w) in groups.items()}


def current_activations(context):
    return {o.name: float(o.facetissue_muscle.activation) for o in muscle_objects(context.scene)}


def the_face(context):
    face = context.scene.facetissue.face
    if face is None or face.type != 'MESH':
        raise FaceTissueError("no face set: the expressions go onto the face (panel 3)")
    return face


def face_positions(face, world: np.ndarray) -> np.ndarray:
    """Skin positions (world) as the face's own coordinates."""
    if len(world) != len(face.data.vertices):
        raise FaceTissueError(f"the tissue has {len(world)} skin points, {face.name} "
                              f"{len(face.data.vertices)} vertices: build the tissue from "
                              "this face again")
    return to_local(face, world)


def write_shape_key(face, name: str, local: np.ndarray, value: float = 0.0):
    if face.mode == 'EDIT':
        bpy.ops.object.mode_set(mode='OBJECT')
    if face.data.shape_keys is None:
        face.shape_key_add(name="Basis", from_mix=False)
    key = face.data.shape_keys.key_blocks.get(name) or face.shape_key_add(name=name,
                                                                          from_mix=False)
    key.data.foreach_set("co", np.ascontiguousarray(local, np.float32).ravel())
    key.value = value
    face.data.update()
    return key


# -- operators ------------------------------------------------------------------------------------

def _selected_in_order(obj) -> list[int]:
    """The tissue's selected vertices, in the order they were selected where Blender
    remembers it."""
    import bmesh

    if obj.mode == 'EDIT':
        bm = bmesh.from_edit_mesh(obj.data)
        order = [e.index for e in bm.select_history if isinstance(e, bmesh.types.BMVert)]
        chosen = [v.index for v in bm.verts if v.select]
        return order + [i for i in chosen if i not in order]
    sel = np.zeros(len(obj.data.vertices), bool)
    obj.data.vertices.foreach_get("select", sel)
    return np.flatnonzero(sel).tolist()


class FACETISSUE_OT_add_muscle(bpy.types.Operator):
    """Add a muscle from two vertices of the tissue (Edit Mode): LINEAR, its head on the
    skull under the first, its insertion at the second; SPHINCTER, its centre at the
    first and its long semi-axis to the second"""

    bl_idname = "facetissue.add_muscle"
    bl_label = "Add Muscle"
    bl_options = {'REGISTER', 'UNDO'}

    kind: EnumProperty(name="Kind", default='LINEAR', items=[
        ('LINEAR', "Linear", "Pulls its insertion toward its head on the skull"),
        ('SPHINCTER', "Sphincter", "Contracts toward its centre (orbicularis oris)")])
    name: StringProperty(name="Name", default="", description="The muscle's name "
                         "(a default one when empty)")
    head_vertex: IntProperty(name="Head Vertex", default=-1, min=-1,
                             description="Tissue vertex of the head or centre (-1: selected)")
    tail_vertex: IntProperty(name="Tail Vertex", default=-1, min=-1,
                             description="Tissue vertex of the tail or side (-1: selected)")
    force: bpy.props.FloatProperty(name="Force", default=8.0, min=0.0, soft_max=50.0,
                                   description="Newtons at full activation")

    @reports_errors
    def execute(self, context):
        tissue = tissue_object(context)
        head, tail = self.head_vertex, self.tail_vertex
        if head < 0 or tail < 0:
            picked = _selected_in_order(tissue)
            if len(picked) != 2:
                raise FaceTissueError(f"select exactly two vertices of {tissue.name} in Edit "
                                      f"Mode (head, then tail), {len(picked)} are selected")
            head, tail = picked
        with object_mode(tissue):
            ms, nearest = cache.model(context)
        name = self.name or f"{self.kind.lower()}.{len(muscle_objects(context.scene)) + 1:03d}"
        if self.kind == 'LINEAR':
            m = mus.linear_muscle(ms, name, head, tail, nearest, force=self.force)
        else:
            m = mus.sphincter_muscle(ms, name, head, tail, force=self.force)
        write_muscle(context, m)
        self.report({'INFO'}, f"muscle {name}: {m.length * 1000:.1f} mm")
        return {'FINISHED'}


class FACETISSUE_OT_add_muscle_template(bpy.types.Operator):
    """Place the standard muscles (zygomaticus major, levator labii superioris, depressor
    anguli oris, risorius, mentalis, frontalis inner and outer, corrugator, left and right;
    orbicularis oris) on a face with MediaPipe's topology or with landmark vertex groups"""

    bl_idname = "facetissue.add_muscle_template"
    bl_label = "Add Muscle Template"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        ms, nearest = cache.model(context)
        face = s.face
        landmarks = None
        if face is not None and face.type == 'MESH' and len(face.data.vertices) == ms.n:
            tris = mesh_triangles(face.data)
            if not mus.has_mediapipe_topology(ms.n, tris):
                landmarks = face_landmarks(face)
        muscles = mus.template(ms, landmarks=landmarks, nearest=nearest)
        for m in muscles:
            write_muscle(context, m)
        self.report({'INFO'}, f"{len(muscles)} muscles in the collection {MUSCLES}")
        return {'FINISHED'}


class FACETISSUE_OT_bake_expression(bpy.types.Operator):
    """Solve the tissue's steady state for an expression (a preset, or the muscles'
    activations now) and store it as a shape key on the face"""

    bl_idname = "facetissue.bake_expression"
    bl_label = "Bake Expression"
    bl_options = {'REGISTER', 'UNDO'}

    name: StringProperty(name="Shape Key", default="",
                         description="The shape key's name (the preset's when empty)")
    preset: EnumProperty(name="Preset", items=[('CURRENT', "Current Activations",
                                                "The muscles' activations as they are now")]
                         + PRESET_ITEMS, default='smile')
    strength: bpy.props.FloatProperty(name="Strength", default=1.0, min=0.0, max=1.0,
                                      subtype='FACTOR')

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face = the_face(context)
        muscles = [muscle_from_object(o) for o in muscle_objects(context.scene)]
        simulation = cache.simulation_for(context, muscles)
        if self.preset == 'CURRENT':
            activations = current_activations(context)
            activations = {k: v * self.strength for k, v in activations.items()}
        else:
            activations = mus.preset(self.preset, self.strength)
            missing = [k for k in activations if k not in {m.name for m in muscles}]
            if missing:
                raise FaceTissueError(f"the preset {self.preset} needs the muscles "
                                      f"{', '.join(missing)}: add the muscle template")
        solve = sim.steady_state(simulation, activations)
        if not solve.converged:
            self.report({'WARNING'}, f"the solve stopped after {solve.iterations} steps before "
                        "converging: the shape is the last one")
        name = self.name or (self.preset if self.preset != 'CURRENT' else "expression")
        write_shape_key(face, name, face_positions(face, solve.skin))
        moved = np.linalg.norm(solve.skin - simulation.x0[:simulation.n], axis=1)
        s.animate_report = (f"{name}: skin moved {moved.max() * 1000:.1f} mm at most "
                            f"({solve.iterations} Newton steps)")
        self.report({'INFO'}, s.animate_report)
        return {'FINISHED'}


def keyed_activations(scene, muscles, frames):
    """{frame: {muscle: activation}} as the keyframes (or the values) give them."""
    out = {}
    curves = {}
    for obj in muscles:
        action = obj.animation_data.action if obj.animation_data else None
        curve = None
        if action is not None:
            curve = next((fc for fc in _fcurves(action)
                          if fc.data_path == "facetissue_muscle.activation"), None)
        curves[obj.name] = (curve, float(obj.facetissue_muscle.activation))
    for f in frames:
        out[f] = {name: float(c.evaluate(f)) if c is not None else value
                  for name, (c, value) in curves.items()}
    return out


def _fcurves(action):
    """An action's F-curves (Blender 4.4+ keeps them in layered slots too)."""
    if hasattr(action, "fcurves") and len(action.fcurves):
        return list(action.fcurves)
    curves = []
    for layer in getattr(action, "layers", ()):
        for strip in layer.strips:
            for bag in getattr(strip, "channelbags", ()):
                curves.extend(bag.fcurves)
    return curves


def cache_path(face) -> str:
    """Where a face's point cache goes: beside the .blend, or in Blender's temporary
    folder while the file has not been saved."""
    name = bpy.path.clean_name(face.name) + ".pc2"
    if bpy.data.filepath:
        return "//" + os.path.join("facetissue_cache", name)
    return os.path.join(bpy.app.tempdir or "/tmp", "facetissue_cache", name)


class FACETISSUE_OT_simulate(JobOperator, bpy.types.Operator):
    """Simulate the muscles' keyframed activations over the frames and bake the face's
    motion to a point cache (a Mesh Cache modifier on the face plays it back)"""

    bl_idname = "facetissue.simulate"
    bl_label = "Simulate"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Simulating the tissue"

    frame_start: IntProperty(name="Start", default=1, description="First frame")
    frame_end: IntProperty(name="End", default=100, description="Last frame")
    use_modal: bpy.props.BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        if self.frame_end < self.frame_start:
            raise FaceTissueError(f"the last frame ({self.frame_end}) is before the first "
                                  f"({self.frame_start})")
        face = the_face(context)
        objects = muscle_objects(context.scene)
        muscles = [muscle_from_object(o) for o in objects]
        simulation = cache.simulation_for(context, muscles)
        frames = list(range(self.frame_start, self.frame_end + 1))
        keyed = keyed_activations(context.scene, objects, frames)
        for acts in keyed.values():  # before any work: bad keys are bad input
            mus.activation_vector(muscles, acts)
        self._face, self._frames = face.name, []
        self._fps = context.scene.render.fps / context.scene.render.fps_base
        return _frames_of(sim.animate(simulation, keyed, frames, fps=self._fps, substeps=1))

    def finish(self, context, frames):
        face = bpy.data.objects[self._face]
        local = np.stack([face_positions(face, f.skin) for f in frames])
        path = cache_path(face)
        os.makedirs(os.path.dirname(bpy.path.abspath(path)), exist_ok=True)
        pointcache.write_pc2(bpy.path.abspath(path), local, self.frame_start)
        mod = face.modifiers.get("FT Expressions") or face.modifiers.new("FT Expressions",
                                                                          'MESH_CACHE')
        mod.cache_format = 'PC2'
        mod.filepath = path
        mod.frame_start = self.frame_start
        mod.time_mode = 'FRAME'
        mod.play_mode = 'SCENE'
        mod.deform_mode = 'OVERWRITE'
        mod.forward_axis, mod.up_axis = 'POS_Y', 'POS_Z'  # the face's own axes
        s = context.scene.facetissue
        moved = max(float(np.abs(f.skin - frames[0].skin).max()) for f in frames)
        s.animate_report = (f"{len(frames)} frames baked to {path} (Mesh Cache modifier "
                            f"'FT Expressions' on {face.name}); the skin moved up to "
                            f"{moved * 1000:.1f} mm")
        if not bpy.data.filepath:
            s.animate_report += ": save the .blend, the cache is in a temporary folder"
        return s.animate_report

    def invoke(self, context, _event):
        self.use_modal = True
        scene = context.scene
        self.frame_start, self.frame_end = scene.frame_start, scene.frame_end
        return self.execute(context)


def _frames_of(bake):
    frames = []
    while True:
        try:
            frame = next(bake)
        except StopIteration:
            return frames
        frames.append(frame)
        yield frame


class FACETISSUE_OT_live_preview(bpy.types.Operator):
    """Show the muscles' activations on the face as they are dragged (the steady state,
    a few Newton steps each time): on, or off"""

    bl_idname = "facetissue.live_preview"
    bl_label = "Live Preview"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        face = the_face(context)
        if s.live_preview:
            s.live_preview = False
            keys = face.data.shape_keys
            if keys is not None and LIVE_KEY in keys.key_blocks:
                face.shape_key_remove(keys.key_blocks[LIVE_KEY])
            cache.preview = None
            self.report({'INFO'}, "live preview off")
            return {'FINISHED'}
        muscles = [muscle_from_object(o) for o in muscle_objects(context.scene)]
        simulation = cache.simulation_for(context, muscles)
        if simulation.n * 3 > LIVE_NODES:
            raise FaceTissueError(f"the model has {simulation.n * 3:,} nodes: the live preview "
                                  f"is for {LIVE_NODES:,} at most (Bake Expression solves any)")
        cache.preview = sim.Preview(simulation, iterations=1)
        s.live_preview = True
        update_live_preview(context.scene)
        self.report({'INFO'}, "live preview on: drag the activations")
        return {'FINISHED'}


LIVE_NODES = 6000  # the preview keeps up with a slider (>= 10 updates a second) to about this


def update_live_preview(scene) -> None:
    """The face's FT Live shape key from the muscles' activations now (the preview's
    property callback)."""
    s = scene.facetissue
    face = s.face
    if not s.live_preview or cache.preview is None or face is None:
        return
    try:
        skin = cache.preview.update(current_activations(bpy.context))
    except FaceTissueError as e:  # a muscle added meanwhile: switch the preview off
        s.live_preview = False
        print(f"Face Tissue: live preview off: {e}")
        return
    if len(skin) == len(face.data.vertices) and face.mode != 'EDIT':
        write_shape_key(face, LIVE_KEY, face_positions(face, skin), value=1.0)


classes = (FACETISSUE_OT_add_muscle, FACETISSUE_OT_add_muscle_template,
           FACETISSUE_OT_bake_expression, FACETISSUE_OT_simulate, FACETISSUE_OT_live_preview)
