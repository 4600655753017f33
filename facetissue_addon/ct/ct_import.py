"""Step 1 of the pipeline: a CT scan in, bone and skin surfaces out (no Blender data)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..errors import FaceTissueError
from ..progress import Progress, Step, scaled
from .decimation import DecimationWorker
from .levels import Levels, choose_levels
from .surfaces import Surface, body_region, iso_surface
from .volume import Volume
from .volume_io import load_volume


@dataclass
class CTImport:
    volume: Volume
    bone: Surface
    skin: Surface
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    levels: Levels | None = None

    def short_summary(self) -> str:
        shape = "x".join(str(n) for n in self.volume.shape[::-1])
        return (f"{shape} voxels: bone {len(self.bone.faces):,}, skin {len(self.skin.faces):,} "
                f"triangles ({self.seconds:.1f} s)")

    def summary(self) -> str:
        return (f"{self.volume.summary()}; bone {len(self.bone.faces):,} and skin "
                f"{len(self.skin.faces):,} triangles in {self.seconds:.1f} s")


def surfaces_from_volume(vol: Volume, bone_threshold: float = 300.0,
                         skin_threshold: float = -300.0,
                         target_faces: int = 50000,
                         parallel: bool = True) -> Step[tuple[Surface, Surface]]:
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
    # Decimation runs in a second process while this one marches the next slabs.
    worker = DecimationWorker() if target_faces and parallel else None
    try:
        bone = yield from scaled(iso_surface(vol, bone_threshold, "bone", outer_only=False,
                                             target_faces=target_faces, body=body,
                                             worker=worker), 0.05, 0.5)
        skin = yield from scaled(iso_surface(vol, skin_threshold, "skin", outer_only=True,
                                             target_faces=target_faces, body=body,
                                             worker=worker), 0.5, 1.0)
    finally:  # a cancel, an error or the end: the worker ends with the import
        if worker is not None:
            worker.close()
    return bone, skin


def _levels_note(levels: Levels, bone_hu: float, skin_hu: float) -> str | None:
    if levels.auto:
        h = levels.histogram
        return (f"the values are not calibrated HU ({levels.reason}): AUTO levels from the "
                f"histogram, bone {levels.bone:.0f} and skin {levels.skin:.0f} in the scan's "
                f"values ({bone_hu:g} and {skin_hu:g} HU with its air peak at {h.air:.0f} taken "
                f"as -1000 HU and its soft-tissue peak at {h.tissue:.0f} as 40 HU)")
    if not levels.calibrated:
        return (f"the values do not look like calibrated HU ({levels.reason}): the thresholds "
                "were used as given; thresholds AUTO suggests levels from the histogram")
    return None


def import_ct(path: str, bone_threshold: float = 300.0, skin_threshold: float = -300.0,
              target_faces: int = 50000, memory_limit: int | None = None,
              volume: Volume | None = None, *, thresholds: str = 'HU', series_uid: str = "",
              voxel_size_mm: float = 0.0) -> Step[CTImport]:
    """Read ``path`` (or use ``volume``) and extract both surfaces (generator: yields Progress).

    ``thresholds`` 'HU' uses the thresholds as given; 'AUTO' suggests levels from the
    histogram when the scan is not calibrated HU (see levels.py). ``series_uid`` picks a
    DICOM series; ``voxel_size_mm`` > 0 reads onto a grid that coarse, 0 the scan's own
    grid or, when that is too big for memory, the finest coarser one that fits.
    """
    t0 = time.perf_counter()
    if volume is None:
        volume = yield from scaled(load_volume(path, memory_limit, series_uid, voxel_size_mm),
                                   0.0, 0.25)
    yield Progress(0.25, "histogram and levels")
    levels = choose_levels(volume, bone_threshold, skin_threshold, thresholds)
    bone, skin = yield from scaled(
        surfaces_from_volume(volume, levels.bone, levels.skin, target_faces), 0.25, 1.0)
    notes = list(volume.notes)
    note = _levels_note(levels, bone_threshold, skin_threshold)
    if note:
        notes.append(note)
    for s in (bone, skin):
        removed = s.stats["pieces_removed"]
        if removed:
            notes.append(f"{s.name}: removed {removed} small disconnected piece(s) "
                         f"({s.stats['triangles_removed']:,} triangles)")
    result = CTImport(volume, bone, skin, notes, time.perf_counter() - t0, levels)
    yield Progress(1.0, result.summary())
    return result
