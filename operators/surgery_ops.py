"""The bone moves and the tissue follows: bone segments (Empties the artist moves and
keyframes), the soft-tissue prediction of a move (a shape key, a displacement map, the
soft-tissue points' moves against the bone's), and the jaw's ARKit poses."""

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, StringProperty

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.motion import muscles as mus
from ..facetissue_addon.motion import segments as segs
from ..scene.muscles import scene_muscles
from ..scene.segments import (
    SEGMENTS,
    add_segment,
    group_vertices,
    scene_segments,
    segment_object_name,
    segment_transform,
    write_displacement_colours,
    write_groups,
)
from ..scene.shape_keys import write_shape_key
from .animate_ops import face_positions, the_face
from .jobs import reports_errors
from .motion_model import cache

JAW_ITEMS = [('NONE', "None", "The Mandible as its Empty has it")] + [
    (name, name, f"ARKit {name}: the Mandible "
     + ("turned 12 degrees about the condyles" if name == "jawOpen" else "slid 5 mm"))
    for name in segs.JAW_PRESETS]
EXPRESSION_ITEMS = [('NONE', "None", "No muscle")] + [
    (name, name, f"FACS {mus.FACS.get(name, '')}") for name in mus.PRESETS]


class FACETISSUE_OT_add_bone_segment(bpy.types.Operator):
    """Make the prisms of the face's vertices in a vertex group ride on one piece of bone:
    an Empty "FT Segment <name>" at the segment's rest, to move, turn and keyframe"""

    bl_idname = "facetissue.add_bone_segment"
    bl_label = "Add Bone Segment"
    bl_options = {'REGISTER', 'UNDO'}

    name: StringProperty(name="Name", default="Chin", description="The segment's name")
    vertex_group: StringProperty(name="Vertex Group", default="",
                                 description="The face's vertex group whose prisms ride on "
                                 "the segment")

    @reports_errors
    def execute(self, context):
        if not self.name.strip():
            raise FaceTissueError("name the bone segment")
        face = the_face(context)
        ms, _nearest = cache.model(context)
        vertices = group_vertices(face, self.vertex_group)
        vertices = segs.check_segment(ms, self.name, vertices)
        tied = vertices[segs.tied_vertices(ms)[vertices]]
        pivot = ms.positions[2 * ms.n + tied].mean(axis=0)  # the middle of its bone
        obj = add_segment(context, self.name, self.vertex_group, pivot)
        cache.warm()  # the skull's pieces and the rest factorisation: the prediction's start
        self.report({'INFO'}, f"{obj.name}: {len(vertices)} vertices ({len(tied)} tied to the "
                    "bone) ride on it; move or turn it, then Predict Soft Tissue")
        return {'FINISHED'}


class FACETISSUE_OT_suggest_bone_segments(bpy.types.Operator):
    """Vertex groups and segments "Mandible" (turning about the condyles) and "Chin" (a
    genioplasty's, the Mandible's child) from the face's landmarks (MediaPipe topology)"""

    bl_idname = "facetissue.suggest_bone_segments"
    bl_label = "Suggest Bone Segments"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        face = the_face(context)
        ms, _nearest = cache.model(context)
        triangles = ms.face_triangles if ms.face_triangles is not None else ms.triangles
        suggested = segs.suggest(ms.positions[:ms.n], ms.positions[2 * ms.n:], triangles)
        for seg in suggested:  # all checked before anything is written
            segs.check_segment(ms, seg.name, seg.vertices)
        if len(face.data.vertices) != ms.n:
            raise FaceTissueError(f"the tissue has {ms.n} skin points, {face.name} "
                                  f"{len(face.data.vertices)} vertices: build the tissue "
                                  "from this face again")
        write_groups(face, {seg.name: seg.vertices for seg in suggested})
        parent = None
        for seg in suggested:
            parent = add_segment(context, seg.name, seg.name, seg.pivot,
                                 parent=parent if seg.name == segs.CHIN else None)
        cache.warm()  # the first prediction costs what later ones do
        self.report({'INFO'}, ", ".join(f"{segment_object_name(s.name)} ({len(s.vertices)} "
                                        "vertices)" for s in suggested))
        return {'FINISHED'}


def _report(name, p, jaw) -> str:
    parts = [f"{name}: {p.increments} increments, residual {p.residual:.2g} N (tolerance "
             f"{p.solve.tolerance:.2g} N" + (", stalled" if p.solve.stalled else "") + ")"
             + ("" if p.converged else "; NOT converged at " + ", ".join(
                 f"{100 * f:.0f}%" for f in p.unconverged) + " of the move")]
    for label, (skin, bone, ratio) in p.report.items():
        parts.append(f"{label} {skin * 1000:.2f} mm" + (
            f" ({ratio:.2f} x the bone's {bone * 1000:.2f} mm)" if ratio is not None else ""))
    parts.append(f"largest {p.displacement.max() * 1000:.2f} mm, {p.flips} triangles "
                 f"flipped, {p.inverted} prisms inverted" + (f"; jaw {jaw}" if jaw else ""))
    return "; ".join(parts)


class FACETISSUE_OT_predict_soft_tissue(bpy.types.Operator):
    """The tissue's steady state with each bone segment moved as its Empty is (relative
    to its rest): a shape key on the face, a displacement colour map, and the soft
    pogonion's, lips', subnasale's and menton's moves against the bone's"""

    bl_idname = "facetissue.predict_soft_tissue"
    bl_label = "Predict Soft Tissue"
    bl_options = {'REGISTER', 'UNDO'}

    name: StringProperty(name="Shape Key", default="FT Prediction")
    jaw: EnumProperty(name="Jaw", items=JAW_ITEMS, default='NONE',
                      description="An ARKit jaw pose for the Mandible, after its Empty's move")
    jaw_strength: FloatProperty(name="Jaw Strength", default=1.0, min=0.0, max=1.0,
                                subtype='FACTOR')
    expression: EnumProperty(name="Muscles", items=EXPRESSION_ITEMS, default='NONE',
                             description="A muscle preset with the bone's move")

    @reports_errors
    def execute(self, context):
        if not self.name.strip():
            raise FaceTissueError("name the prediction's shape key")
        face = the_face(context)
        context.view_layer.update()
        found = scene_segments(context.scene, face)
        if not found:
            raise FaceTissueError(f"no bone segments: add one (Add Bone Segment) or suggest "
                                  f"them; they are Empties in the collection {SEGMENTS!r}")
        segments = [seg for seg, _obj in found]
        moves = [segment_transform(obj) for _seg, obj in found]
        activations = None
        if self.expression != 'NONE':
            muscles = scene_muscles(context.scene)
            simulation = cache.simulation_for(context, muscles)
            activations = mus.preset(self.expression)
            missing = [k for k in activations if k not in {m.name for m in muscles}]
            if missing:
                raise FaceTissueError(f"the preset {self.expression} needs the muscles "
                                      f"{', '.join(missing)}: add the muscle template")
        else:
            simulation = cache.bone_simulation(context)
            activations = np.zeros(len(simulation.muscles.muscles))
        jaw = None
        if self.jaw != 'NONE':
            names = [seg.name for seg in segments]
            if segs.MANDIBLE not in names:
                raise FaceTissueError(f"a jaw pose moves the {segs.MANDIBLE} segment: add it "
                                      "(Suggest Bone Segments)")
            k = names.index(segs.MANDIBLE)
            pose = segs.jaw_pose(self.jaw, segments[k], simulation.x0[:simulation.n],
                                 self.jaw_strength)
            # about the condyles where the Mandible's Empty has put them: M pose M^-1
            pose = segs.compose(segs.compose(moves[k], pose), segs.inverse(moves[k]))
            for j in range(len(segments)):  # the Mandible and its children
                if j == k or found[j][1].parent == found[k][1]:
                    moves[j] = segs.compose(pose, moves[j])
            jaw = f"{self.jaw} {self.jaw_strength:g}"
        if len(face.data.vertices) != simulation.n:
            raise FaceTissueError(f"the tissue has {simulation.n} skin points, {face.name} "
                                  f"{len(face.data.vertices)} vertices: build the tissue "
                                  "from this face again")
        p = segs.predict(simulation, segments, moves, activations)
        write_shape_key(face, self.name, face_positions(face, p.skin), value=1.0)
        top = max(float(np.ceil(p.displacement.max() * 1000)), 1.0) / 1000
        write_displacement_colours(face, p.displacement, top)
        s = context.scene.facetissue
        s.surgery_report = _report(self.name, p, jaw)
        self.report({'INFO'} if p.converged else {'WARNING'}, s.surgery_report)
        return {'FINISHED'}


classes = (FACETISSUE_OT_add_bone_segment, FACETISSUE_OT_suggest_bone_segments,
           FACETISSUE_OT_predict_soft_tissue)
