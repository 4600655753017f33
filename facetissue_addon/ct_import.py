"""Step 1 of the pipeline: a CT scan in, bone and skin surfaces out (no Blender data)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from .errors import FaceTissueError
from .progress import Progress, Step, scaled
from .surfaces import Surface, body_region, iso_surface
from .volume import Volume, load_volume


@dataclass
class CTImport:
    volume: Volume
    bone: Surface
    skin: Surface
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def short_summary(self) -> str:
        shape = "x".join(str(n) for n in self.volume.shape[::-1])
        return (f"{shape} voxels: bone {len(self.bone.faces):,}, skin {len(self.skin.faces):,} "
                f"triangles ({self.seconds:.1f} s)")

    def summary(self) -> str:
        return (f"{self.volume.summary()}; bone {len(self.bone.faces):,} and skin "
                f"{len(self.skin.faces):,} triangles in {self.seconds:.1f} s")


def surfaces_from_volume(vol: Volume, bone_threshold: float = 300.0,
                         skin_threshold: float = -300.0,
                         target_faces: int = 50000) -> Step[tuple[Surface, Surface]]:
    if bone_threshold <= skin_threshold:
        raise FaceTissueError(f"the bone threshold ({bone_threshold:g} HU) must be above the "
                              f"skin threshold ({skin_threshold:g} HU)")
    if target_faces < 0:
        raise FaceTissueError(f"target faces must be 0 (no decimation) or more, not {target_faces}")
    yield Progress(0.0, "finding the body")
    body = body_region(vol, skin_threshold)
    if body is None:
        raise FaceTissueError(
            f"{vol.source}: no skin surface at {skin_threshold:g} HU: the scan's values are "
            f"{float(vol.hu.min()):.0f} to {float(vol.hu.max()):.0f} HU, so nothing is above "
            "the threshold. Choose a threshold inside that range.")
    bone = yield from scaled(iso_surface(vol, bone_threshold, "bone", outer_only=False,
                                         target_faces=target_faces, body=body), 0.05, 0.5)
    skin = yield from scaled(iso_surface(vol, skin_threshold, "skin", outer_only=True,
                                         target_faces=target_faces, body=body), 0.5, 1.0)
    return bone, skin


def import_ct(path: str, bone_threshold: float = 300.0, skin_threshold: float = -300.0,
              target_faces: int = 50000, memory_limit: int | None = None,
              volume: Volume | None = None) -> Step[CTImport]:
    """Read ``path`` (or use ``volume``) and extract both surfaces (generator: yields Progress)."""
    t0 = time.perf_counter()
    if volume is None:
        volume = yield from scaled(load_volume(path, memory_limit), 0.0, 0.25)
    bone, skin = yield from scaled(
        surfaces_from_volume(volume, bone_threshold, skin_threshold, target_faces), 0.25, 1.0)
    notes = list(volume.notes)
    for s in (bone, skin):
        removed = s.stats["pieces_removed"]
        if removed:
            notes.append(f"{s.name}: removed {removed} small disconnected piece(s) "
                         f"({s.stats['triangles_removed']:,} triangles)")
    result = CTImport(volume, bone, skin, notes, time.perf_counter() - t0)
    yield Progress(1.0, result.summary())
    return result
