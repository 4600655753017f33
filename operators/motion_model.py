"""The tissue's mass-spring model and its simulation, kept while the tissue, the skull and
the muscles stay as they are: a factorised model answers an expression in a second, and
the live preview in tens of milliseconds."""

import numpy as np

from ..facetissue_addon.errors import FaceTissueError
from ..facetissue_addon.face.registration import tree_nearest
from ..facetissue_addon.motion import mass_spring
from ..facetissue_addon.motion import simulation as sim
from ..scene.meshes import mesh_vertices, world_tree
from ..scene.roles import mesh_object
from ..scene.tissue import tissue_model


class ModelCache:
    def __init__(self):
        self.clear()

    def clear(self):
        self.key = self.ms = self.nearest = self.simulation = self.preview = None
        self.muscle_key = None
        self.bone = None  # the simulation without muscles, for the bone segments

    def model(self, context):
        """(mass-spring model, the exo-surface's nearest-point function)."""
        model, inverted = tissue_model(context)
        wall = mesh_object(context, "exo_surface", faces=False,
                           purpose="set: the skull keeps the tissue out of the bone")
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
            self.ms = mass_spring.build(model)
            self.nearest = tree_nearest(world_tree(wall))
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
            # the rest factorisation and the skull's pieces carry over from any simulation
            # of this model: a muscle edited, or the template added, costs no new one
            self.simulation = sim.Simulation(ms, muscles, nearest, like=self._like())
            self.preview = None
            self.muscle_key = muscle_key
        return self.simulation

    def bone_simulation(self, context):
        """The model without muscles (a surgical prediction moves bone only)."""
        self.model(context)
        return self._bone()

    def _bone(self):
        if self.bone is None:
            self.bone = sim.Simulation(self.ms, [], self.nearest, like=self._like())
        return self.bone

    def _like(self):
        return self.simulation if self.simulation is not None else self.bone

    def warm(self):
        """After ``model``: its skull pieces and rest factorisation made now (the muscles
        were just placed), so the first expression costs what later ones do."""
        self._bone().warm()

cache = ModelCache()
