"""Step 3, the subject's scan (and the generic face) in: through Blender's own importers,
in metres whatever the file's unit."""

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..facetissue_addon import units as un
from ..facetissue_addon.errors import FaceTissueError
from ..scene.face import describe_colour
from ..scene.importers import (
    MESH_FILTER,
    file_units_size,
    import_mesh,
    keep_largest_piece,
    merge_duplicates,
    removed_on_error,
    set_units,
)
from ..scene.meshes import world_vertices
from ..scene.roles import optional_mesh
from .jobs import reports_errors

UNIT_ITEMS = [
    ('AUTO', "Automatic", "Told from the mesh's size (a face or head); asked when it cannot be"),
    ('METERS', "Metres", ""), ('CENTIMETERS', "Centimetres", ""),
    ('MILLIMETERS', "Millimetres", ""), ('INCHES', "Inches", ""),
]


def ct_skin_size(context) -> float | None:
    skin = optional_mesh(context, "ct_skin")
    if skin is None or not len(skin.data.vertices):
        return None
    return un.diagonal(world_vertices(skin))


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
            # a scan's loose pieces (a hand, hair, the chair) are not the face; its pieces
            # are told after the vertices a format split are one again. A face is joined
            # only from the formats that split every mesh (STL, glTF): an OBJ or PLY face
            # keeps its vertices as made, coincident ones too (lips modelled closed)
            splits = path.lower().endswith((".stl", ".glb", ".gltf"))
            merged = merge_duplicates(obj) if self.role == 'SCAN' or splits else 0
            pieces, loose = keep_largest_piece(obj) if self.role == 'SCAN' else (0, 0)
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
        if merged:
            text += f"; joined {merged:,} vertices the file had split"
        if pieces:
            text += (f"; dropped {pieces} loose piece{'s' if pieces > 1 else ''} "
                     f"({loose:,} vertices)")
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
            layout.label(text=f"{obj.name} is {file_units_size(obj):.4g} units across:")
        layout.prop(self, "units")

    def _object(self, context):
        return optional_mesh(context, "scan" if self.role == 'SCAN' else "face")

    @reports_errors
    def execute(self, context):
        obj = self._object(context)
        if obj is None:
            raise FaceTissueError(f"no {self.role.lower()} to set the units of")
        set_units(obj, un.unit_scale(self.units))
        size = un.diagonal(world_vertices(obj))
        self.report({'INFO'}, f"{obj.name}: {un.UNIT_NAMES[self.units]}, {size * 100:.1f} cm "
                    "across")
        return {'FINISHED'}


classes = (FACETISSUE_OT_import_scan, FACETISSUE_OT_scan_units)
