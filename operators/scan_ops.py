"""Step 3, the subject's face: the optical scan in, the generic face adapted to it (or to
the CT skin), the scan's colour carried onto the face, thickness at the landmarks."""

import contextlib
import os

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper
from mathutils import Matrix

from ..facetissue_addon import adaptation as ad
from ..facetissue_addon import landmarks as lmk
from ..facetissue_addon import reflectance as rf
from ..facetissue_addon import units as un
from ..facetissue_addon.errors import FaceTissueError
from .jobs import JobOperator, reports_errors
from .mesh_data import (
    apply_transform,
    key_coordinates,
    loop_triangle_arrays,
    mesh_triangles,
    mesh_vertices,
    set_attribute,
    set_vertices,
    shape_crc,
    to_local,
    uv_array,
    world_vertices,
)

MESH_FILTER = "*.obj;*.ply;*.stl;*.glb;*.gltf"
MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".glb", ".gltf")
GENERIC_KEY = "FT Generic"
SKIN_NORMAL = "ft_skin_normal"
REFLECTANCE = "FT Reflectance"
LANDMARK_STAMP = "ft_landmark_topology"
UNIT_ITEMS = [
    ('AUTO', "Automatic", "Told from the mesh's size (a face or head); asked when it cannot be"),
    ('METERS', "Metres", ""), ('CENTIMETERS', "Centimetres", ""),
    ('MILLIMETERS', "Millimetres", ""), ('INCHES', "Inches", ""),
]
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
    empties are dropped. Returns (object, unit guess or None, notes).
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
    obj.matrix_world = Matrix.Scale(scale, 4) @ obj.matrix_world
    context.view_layer.update()
    obj["ft_source"] = path
    obj["ft_metres_per_unit"] = scale
    return obj, guess


def read_mesh_file(context, path: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """World vertices (metres, ``scale`` metres per file unit) and triangles of a mesh
    file, through Blender's importers, leaving no Blender data behind."""
    before = data_snapshot()
    try:
        obj, _guess = import_mesh(context, path, scale=scale)
        return world_vertices(obj), mesh_triangles(obj.data)
    finally:
        remove_new_data(before)


def ct_skin_size(context) -> float | None:
    skin = context.scene.facetissue.ct_skin
    if skin is None or skin.type != 'MESH' or not len(skin.data.vertices):
        return None
    return un.diagonal(world_vertices(skin))


def describe_colour(obj) -> str:
    me = obj.data
    textured = any(image_of(m) is not None for m in me.materials if m is not None)
    if textured and me.uv_layers:
        return "a texture"
    if me.color_attributes:
        return "vertex colours"
    return "no colour"


class FACETISSUE_OT_import_scan(bpy.types.Operator, ImportHelper):
    """Import the subject's optical scan (or the generic face) through Blender's own
    importers: OBJ with its .mtl texture, PLY with vertex colours, STL, glTF"""

    bl_idname = "facetissue.import_scan"
    bl_label = "Import Scan"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: StringProperty(name="File Path", subtype='FILE_PATH')
    filter_glob: StringProperty(default=MESH_FILTER, options={'HIDDEN'})
    units: EnumProperty(name="Units", items=UNIT_ITEMS, default='AUTO',
                        description="The length unit of the file's coordinates")
    scale: FloatProperty(name="Metres per Unit", default=0.0, min=0.0,
                         description="Metres per unit of the file (0: use Units)")
    role: EnumProperty(
        name="Use As", default='SCAN',
        items=[('SCAN', "Scan", "The subject's optical scan (Scan in panel 3)"),
               ('FACE', "Face", "The generic face mesh to adapt (Face in panel 3)")],
        description="Which of the pipeline's meshes the file is")

    @reports_errors
    def execute(self, context):
        s = context.scene.facetissue
        path = bpy.path.abspath(self.filepath)
        with removed_on_error():
            obj, guess = import_mesh(context, path, self.units, self.scale, ct_skin_size(context))
        if self.role == 'SCAN':
            s.scan = obj
        else:
            s.face = obj
        me = obj.data
        size = un.diagonal(world_vertices(obj))
        text = (f"{obj.name}: {len(me.vertices):,} vertices, {len(me.polygons):,} faces, "
                f"{size * 100:.1f} cm across, {describe_colour(obj)}")
        if guess is not None:
            text += f" ({guess.text()})"
        if self.role == 'SCAN':
            s.scan_report = text
        if guess is not None and not guess.certain:
            self.report({'WARNING'}, text + ": set the units (Units in the redo panel, or "
                        "Set Units in panel 3)")
            if not bpy.app.background and context.window is not None:
                bpy.ops.facetissue.scan_units('INVOKE_DEFAULT', role=self.role,
                                              units=guess.unit)
        else:
            self.report({'INFO'}, text)
        return {'FINISHED'}

    def draw(self, _context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "role")
        layout.prop(self, "units")


class FACETISSUE_OT_scan_units(bpy.types.Operator):
    """Say which length unit the scan's (or face's) file used: it is scaled to match"""

    bl_idname = "facetissue.scan_units"
    bl_label = "Set Units"
    bl_options = {'REGISTER', 'UNDO'}

    units: EnumProperty(name="Units", items=UNIT_ITEMS[1:], default='MILLIMETERS')
    role: EnumProperty(name="Mesh", items=[('SCAN', "Scan", ""), ('FACE', "Face", "")],
                       default='SCAN')

    @classmethod
    def poll(cls, context):
        return context.scene.facetissue.scan is not None or context.scene.facetissue.face

    def invoke(self, context, _event):
        return context.window_manager.invoke_props_dialog(self, width=360)

    def draw(self, context):
        obj = self._object(context)
        layout = self.layout
        if obj is not None:
            raw = un.diagonal(world_vertices(obj)) / float(obj.get("ft_metres_per_unit", 1.0))
            layout.label(text=f"{obj.name} is {raw:.4g} units across:")
        layout.prop(self, "units")

    def _object(self, context):
        s = context.scene.facetissue
        return s.scan if self.role == 'SCAN' else s.face

    @reports_errors
    def execute(self, context):
        obj = self._object(context)
        if obj is None:
            raise FaceTissueError(f"no {self.role.lower()} to set the units of")
        old = float(obj.get("ft_metres_per_unit", 1.0))
        new = un.unit_scale(self.units)
        obj.matrix_world = Matrix.Scale(new / old, 4) @ obj.matrix_world
        obj["ft_metres_per_unit"] = new
        context.view_layer.update()
        size = un.diagonal(world_vertices(obj))
        self.report({'INFO'}, f"{obj.name}: {un.UNIT_NAMES[self.units]}, {size * 100:.1f} cm "
                    "across")
        return {'FINISHED'}


# -- adaptation ---------------------------------------------------------------------------------

def target_object(context, target: str):
    s = context.scene.facetissue
    obj = s.scan if target == 'SCAN' else s.ct_skin
    what = "scan" if target == 'SCAN' else "CT skin"
    if obj is None or obj.type != 'MESH':
        raise FaceTissueError(f"no {what} to adapt the face to: "
                              + ("import the scan (panel 3)" if target == 'SCAN'
                                 else "import a CT or pick the skin mesh"))
    if obj == s.face:
        raise FaceTissueError(f"the face and the {what} are the same object")
    if len(obj.data.polygons) == 0:
        raise FaceTissueError(f"{obj.name} has no faces to fit the face onto")
    return obj


def the_face(context):
    face = context.scene.facetissue.face
    if face is None or face.type != 'MESH':
        raise FaceTissueError("no face set: pick the generic face mesh in panel 3")
    if len(face.data.polygons) == 0:
        raise FaceTissueError(f"{face.name} has no polygons to adapt")
    return face


def check_landmark_topology(face, triangles) -> None:
    """A face whose topology changed since its landmark groups were set would report
    thickness at the wrong places."""
    stamp = face.data.get(LANDMARK_STAMP)
    if stamp is None:
        return
    now = lmk.topology_fingerprint(len(face.data.vertices), triangles)
    if stamp != now:
        raise FaceTissueError(
            f"{face.name}'s topology changed since its landmark groups were set "
            f"({stamp.split(':')[0]} vertices then, {len(face.data.vertices)} now): set the "
            "groups again (Add Landmark Groups, or by hand) or restore the mesh")


def pair_targets(context, face):
    """The enabled landmark pairs as (face vertex indices, CT world points)."""
    s = context.scene.facetissue
    skin = s.ct_skin
    index, points = [], []
    if skin is None or skin.type != 'MESH':
        return None
    sv = None
    n = len(face.data.vertices)
    for k, lm in enumerate(s.landmarks):
        if not lm.enabled:
            continue
        if not 0 <= lm.source_index < n:
            raise FaceTissueError(f"pair {k + 1}: face vertex {lm.source_index} no longer "
                                  f"exists ({face.name} has {n})")
        if sv is None:
            sv = world_vertices(skin)
        if not 0 <= lm.target_index < len(sv):
            raise FaceTissueError(f"pair {k + 1}: CT skin vertex {lm.target_index} no longer "
                                  f"exists")
        index.append(lm.source_index)
        points.append(sv[lm.target_index])
    if not index:
        return None
    return np.array(index, np.int64), np.array(points, np.float64)


def write_adapted_face(face, start: np.ndarray, world: np.ndarray,
                       normals: np.ndarray) -> None:
    """The adapted shape into the face's mesh; the shape before it kept as the shape key
    FT Generic (value 0; its slider blends back toward the generic face); the target's
    normals under the vertices as the point attribute ``ft_skin_normal``.

    ``start`` is the placement the fit started from: the object takes its similarity
    part and the rest goes into the mesh and every key, so FT Generic is the generic
    face where the start put it.
    """
    me = face.data
    if me.shape_keys is None:
        face.shape_key_add(name="Basis", from_mix=False)
    apply_transform(face, start)
    generic = me.shape_keys.key_blocks.get(GENERIC_KEY)
    if generic is None:
        generic = face.shape_key_add(name=GENERIC_KEY, from_mix=False)
    generic.value = 0.0
    set_vertices(face, to_local(face, world))
    write_skin_normals(face, normals)


def write_skin_normals(face, world_normals: np.ndarray) -> None:
    """The skin's normals (world) on the face, in its own frame, stamped with its shape: the
    tissue's rays follow them while the face keeps that shape."""
    me = face.data
    rotation = np.array(face.matrix_world)[:3, :3]
    rotation = rotation / np.linalg.norm(rotation, axis=0)
    set_attribute(me, SKIN_NORMAL, 'POINT', 'FLOAT_VECTOR',
                  (world_normals @ rotation).astype(np.float32))
    me[SKIN_NORMAL + "_crc"] = shape_crc(mesh_vertices(me))


def skin_normals(face) -> np.ndarray | None:
    """The skin's normals (world) stored on the face, or None once its shape changed."""
    me = face.data
    attr = me.attributes.get(SKIN_NORMAL)
    if attr is None or attr.domain != 'POINT' or attr.data_type != 'FLOAT_VECTOR' \
            or me.get(SKIN_NORMAL + "_crc") != shape_crc(mesh_vertices(me)):
        return None
    n = np.empty(len(attr.data) * 3, np.float32)
    attr.data.foreach_get("vector", n)
    rotation = np.array(face.matrix_world)[:3, :3]
    rotation = rotation / np.linalg.norm(rotation, axis=0)
    return n.reshape(-1, 3).astype(np.float64) @ rotation.T


class FACETISSUE_OT_adapt_face(JobOperator, bpy.types.Operator):
    """Deform the generic face onto the subject's scan or the CT skin (non-rigid ICP with
    the stiffness lowered step by step); vertices, faces, UVs and groups stay the same"""

    bl_idname = "facetissue.adapt_face"
    bl_label = "Adapt Face"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Adapting the face"

    target: EnumProperty(
        name="Target", default='CT_SKIN',
        items=[('SCAN', "Scan", "The subject's optical scan"),
               ('CT_SKIN', "CT Skin", "The skin surface of the CT")],
        description="The surface the face is deformed onto")
    use_modal: bpy.props.BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        s = context.scene.facetissue
        face = the_face(context)
        target = target_object(context, self.target)
        if face.mode == 'EDIT':
            face.update_from_editmode()
        tris = mesh_triangles(face.data)
        check_landmark_topology(face, tris)
        nearest = ad.mesh_target(world_vertices(target), mesh_triangles(target.data))
        settings = ad.Settings(ad.schedule(s.stiffness_start, s.stiffness_end, s.stiffness_steps),
                               s.adapt_iterations, s.landmark_weight)
        self._face_name = face.name
        return ad.fit_face(mesh_vertices(face.data).astype(np.float64),
                           np.array(face.matrix_world), tris, nearest, settings,
                           pair_targets(context, face), s.register_mode)

    def finish(self, context, result):
        s = context.scene.facetissue
        face = bpy.data.objects[self._face_name]
        if face.mode == 'EDIT':
            bpy.ops.object.mode_set(mode='OBJECT')
        write_adapted_face(face, result.start, result.adaptation.vertices,
                           result.adaptation.normals)
        a = result.adaptation
        s.adapt_report = f"{a.summary()}; start {result.start_text}"
        if a.flipped:
            self.report({'WARNING'}, s.adapt_report)
        return s.adapt_report


class FACETISSUE_OT_restore_generic_face(bpy.types.Operator):
    """Put the face back to its shape before adaptation (the FT Generic shape key)"""

    bl_idname = "facetissue.restore_generic_face"
    bl_label = "Restore Generic Face"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        face = context.scene.facetissue.face
        keys = face.data.shape_keys if face is not None and face.type == 'MESH' else None
        return keys is not None and GENERIC_KEY in keys.key_blocks

    @reports_errors
    def execute(self, context):
        face = the_face(context)
        if face.mode == 'EDIT':
            bpy.ops.object.mode_set(mode='OBJECT')
        keys = face.data.shape_keys
        generic = keys.key_blocks[GENERIC_KEY]
        co = key_coordinates(generic)
        face.shape_key_remove(generic)
        set_vertices(face, co)
        if len(keys.key_blocks) == 1:  # only the basis is left
            face.shape_key_clear()
        self.report({'INFO'}, f"{face.name}: the generic shape is back")
        return {'FINISHED'}


# -- reflectance --------------------------------------------------------------------------------

def image_of(material):
    """The image that colours a material: the one feeding its surface's colour, else the
    first image texture it has."""
    if material is None or material.node_tree is None:
        return None
    nodes = material.node_tree.nodes
    todo = [n for n in nodes if n.type == 'BSDF_PRINCIPLED']
    seen = set()
    while todo:
        node = todo.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.type == 'TEX_IMAGE' and node.image is not None:
            return node.image
        for socket in node.inputs:
            if node.type == 'BSDF_PRINCIPLED' and socket.name != "Base Color":
                continue
            todo += [link.from_node for link in socket.links]
    return next((n.image for n in nodes if n.type == 'TEX_IMAGE' and n.image is not None), None)


def image_srgb(image) -> np.ndarray | None:
    """(H, W, 3) sRGB-encoded colours of an image, or None when it has no pixels."""
    w, h = image.size
    if w == 0 or h == 0 or not image.has_data and not _loads(image):
        return None
    px = np.empty(w * h * image.channels, np.float32)
    image.pixels.foreach_get(px)
    rgb = px.reshape(h, w, image.channels)[..., :3].astype(np.float64)
    if rgb.shape[2] < 3:
        rgb = np.repeat(rgb[..., :1], 3, axis=2)
    if image.is_float and image.colorspace_settings.name not in ("sRGB", "Non-Color"):
        rgb = rf.linear_to_srgb(rgb.reshape(-1, 3)).reshape(h, w, 3)
    return rgb


def _loads(image) -> bool:
    try:
        image.pixels[0]
    except (IndexError, RuntimeError):
        return False
    return image.has_data


def scan_colours(scan) -> rf.ScanColours:
    me = scan.data
    tris, loops, poly = loop_triangle_arrays(me)
    colours = rf.ScanColours(tris)
    uv = uv_array(me)
    textures = [image_of(m) for m in me.materials]
    if uv is not None and any(t is not None for t in textures):
        mat = np.empty(len(me.polygons), np.int32)
        me.polygons.foreach_get("material_index", mat)
        colours.uv = uv[loops]
        colours.material = mat[poly]
        colours.textures = [None if t is None else image_srgb(t) for t in textures]
    attr = me.color_attributes.active_color
    if attr is not None:
        rgba = np.empty(len(attr.data) * 4, np.float32)
        attr.data.foreach_get("color_srgb", rgba)
        rgb = rgba.reshape(-1, 4)[:, :3].astype(np.float64)
        if attr.domain == 'POINT':
            colours.vertex_colours = rgb
        elif attr.domain == 'CORNER':
            colours.corner_colours = rgb[loops]
    colours.check(scan.name)
    return colours


def reflectance_material(uv_name: str, image):
    mat = bpy.data.materials.get(REFLECTANCE) or bpy.data.materials.new(REFLECTANCE)
    if bpy.app.version < (5, 0, 0):  # 5.0 gives every material its nodes
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next((n for n in nodes if n.type == 'BSDF_PRINCIPLED'), None) \
        or nodes.new("ShaderNodeBsdfPrincipled")
    tex = next((n for n in nodes if n.type == 'TEX_IMAGE'), None) \
        or nodes.new("ShaderNodeTexImage")
    uvnode = next((n for n in nodes if n.type == 'UVMAP'), None) or nodes.new("ShaderNodeUVMap")
    tex.image = image
    uvnode.uv_map = uv_name
    tex.location, uvnode.location = (-400, 300), (-650, 300)
    links.new(uvnode.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.5
    mat.diffuse_color = (0.8, 0.62, 0.52, 1.0)  # Solid mode, Material colour
    return mat


class FACETISSUE_OT_transfer_reflectance(JobOperator, bpy.types.Operator):
    """Carry the scan's colour (its texture through its UVs, or its vertex colours) onto
    the face's own UV map: the image FT Reflectance, with a material on the face (and on
    the tissue's outer faces)"""

    bl_idname = "facetissue.transfer_reflectance"
    bl_label = "Transfer Reflectance"
    bl_options = {'REGISTER', 'UNDO'}
    job_title = "Reflectance"

    resolution: IntProperty(name="Resolution", default=2048, min=64, max=16384,
                            description="Width and height of the image (texels)")
    use_modal: bpy.props.BoolProperty(options={'HIDDEN', 'SKIP_SAVE'})

    def make_step(self, context):
        face = the_face(context)
        scan = target_object(context, 'SCAN')
        if face.mode == 'EDIT':
            face.update_from_editmode()
        me = face.data
        layer = me.uv_layers.active
        if layer is None:
            raise FaceTissueError(f"{face.name} has no UV map to carry the colour onto: "
                                  "unwrap it first (Edit Mode > UV > Smart UV Project)")
        tris, loops, _poly = loop_triangle_arrays(me)
        points = world_vertices(face)[tris]
        uv = uv_array(me, layer)[loops]
        sampler = rf.scan_sampler(world_vertices(scan), scan_colours(scan))
        self._names = (face.name, layer.name, scan.name)
        return rf.bake(points, uv, sampler, self.resolution)

    def finish(self, context, result):
        face_name, uv_name, scan_name = self._names
        res = result.shape[0]
        image = bpy.data.images.get(REFLECTANCE)
        if image is not None and tuple(image.size) != (res, res):
            image.scale(res, res)
        if image is None:
            image = bpy.data.images.new(REFLECTANCE, res, res, alpha=False)
        image.pixels.foreach_set(np.ascontiguousarray(result, np.float32).ravel())
        image.pack()
        mat = reflectance_material(uv_name, image)
        from .tissue_ops import copy_face_look

        face = bpy.data.objects[face_name]
        use_material(face.data, mat)
        tissue = context.scene.facetissue.tissue
        if tissue is not None and tissue.type == 'MESH':
            # The tissue's outer faces look like the face (a tissue of another face is left).
            copy_face_look(face, tissue.data, int(tissue.data.get("ft_prisms", 0)))
        text = f"{scan_name}'s colour on {face_name}'s UV map '{uv_name}': {res}x{res} image"
        context.scene.facetissue.reflectance_report = text
        return text


def use_material(me, mat) -> None:
    """``mat`` in the first slot, every polygon on it."""
    if len(me.materials):
        me.materials[0] = mat
    else:
        me.materials.append(mat)
    me.polygons.foreach_set("material_index", np.zeros(len(me.polygons), np.int32))
    me.update()


# -- landmarks and the thickness report ---------------------------------------------------------

def vertex_group_weights(obj, names) -> dict:
    """{group name: (vertex indices, weights)} for the object's groups of those names."""
    groups = {vg.index: vg.name for vg in obj.vertex_groups if vg.name in names}
    if not groups:
        return {}
    import bmesh

    out = {name: ([], []) for name in groups.values()}
    bm = bmesh.new()
    try:
        bm.from_mesh(obj.data)
        layer = bm.verts.layers.deform.active
        if layer is None:
            return {}
        for v in bm.verts:
            for k, w in v[layer].items():
                if k in groups:
                    out[groups[k]][0].append(v.index)
                    out[groups[k]][1].append(w)
    finally:
        bm.free()
    return {name: (np.array(ids, np.int64), np.array(w)) for name, (ids, w) in out.items()
            if ids}


def landmark_sites(face, triangles):
    """The face's landmarks: its vertex groups named by the table's abbreviations, else
    MediaPipe's canonical vertices."""
    names = [lm.abbreviation for lm in lmk.T_TABLE]
    groups = vertex_group_weights(face, names)
    if groups:
        check_landmark_topology(face, triangles)
        world = world_vertices(face)
        left = world[:, 0] > np.median(world[:, 0])  # LPS: +X is the patient's left
        return lmk.sites_from_groups(groups, left), "vertex groups"
    if lmk.is_mediapipe(len(face.data.vertices), triangles):
        return lmk.sites_from_mediapipe(), "MediaPipe's canonical vertices"
    raise FaceTissueError(
        f"{face.name} has neither landmark vertex groups (named " + ", ".join(names)
        + ") nor MediaPipe's canonical topology: add the groups in Object Data > Vertex Groups")


class FACETISSUE_OT_add_landmark_groups(bpy.types.Operator):
    """Add vertex groups for the craniofacial landmarks (g, n, rhi, ...) to a face with
    MediaPipe's canonical topology, to see and move them"""

    bl_idname = "facetissue.add_landmark_groups"
    bl_label = "Add Landmark Groups"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        face = the_face(context)
        if face.mode == 'EDIT':
            bpy.ops.object.mode_set(mode='OBJECT')
        tris = mesh_triangles(face.data)
        if not lmk.is_mediapipe(len(face.data.vertices), tris):
            raise FaceTissueError(f"{face.name} does not have MediaPipe's canonical topology: "
                                  "make the groups by hand, named "
                                  + ", ".join(lm.abbreviation for lm in lmk.T_TABLE))
        for abbreviation, ids in lmk.MEDIAPIPE.items():
            old = face.vertex_groups.get(abbreviation)
            if old is not None:
                face.vertex_groups.remove(old)
            face.vertex_groups.new(name=abbreviation).add(list(ids), 1.0, 'REPLACE')
        face.data[LANDMARK_STAMP] = lmk.topology_fingerprint(len(face.data.vertices), tris)
        self.report({'INFO'}, f"{len(lmk.MEDIAPIPE)} landmark groups on {face.name}")
        return {'FINISHED'}


class FACETISSUE_OT_thickness_report(bpy.types.Operator):
    """Tissue thickness at the craniofacial landmarks against the published adult means
    (Hona and Stephan 2024 T-Table): value, mean and SD, z-score, beyond 2 SD flagged"""

    bl_idname = "facetissue.thickness_report"
    bl_label = "Thickness Report"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: StringProperty(name="File Path", subtype='FILE_PATH', default="",
                             description="Also write the report here (.csv or .json)")

    @reports_errors
    def execute(self, context):
        from .tissue_ops import read_tissue, tissue_object

        s = context.scene.facetissue
        face = the_face(context)
        if face.mode == 'EDIT':
            face.update_from_editmode()
        tris = mesh_triangles(face.data)
        sites, source = landmark_sites(face, tris)
        outer, inner, _t = read_tissue(tissue_object(context))
        fv = world_vertices(face)
        if len(outer) != len(fv) or np.abs(outer - fv).max() > 1e-5:
            raise FaceTissueError(f"the tissue was not built from {face.name} as it is now "
                                  "(it was adapted or moved since): build the tissue again")
        report = lmk.thickness_report(sites, np.linalg.norm(outer - inner, axis=1), source)
        if self.filepath:
            lmk.write_report(bpy.path.abspath(self.filepath), report)
        s.thickness_rows.clear()
        for r in report.rows:
            row = s.thickness_rows.add()
            row.landmark, row.thickness, row.mean, row.sd = (r.landmark, r.thickness_mm,
                                                             r.mean_mm, r.sd_mm)
            row.z, row.flagged = r.z, r.flagged
        s.thickness_report = report.summary()
        for line in report.lines():
            print(f"Face Tissue: {line}")
        self.report({'WARNING'} if report.flagged else {'INFO'}, s.thickness_report)
        return {'FINISHED'}


classes = (FACETISSUE_OT_import_scan, FACETISSUE_OT_scan_units, FACETISSUE_OT_adapt_face,
           FACETISSUE_OT_restore_generic_face, FACETISSUE_OT_transfer_reflectance,
           FACETISSUE_OT_add_landmark_groups, FACETISSUE_OT_thickness_report)
