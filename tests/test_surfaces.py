"""Iso-surfaces against the phantom's analytic truth, and the mesh properties later steps need."""

import numpy as np
import pytest
from conftest import SIEMENS_DICOM, core


def edges_shared_twice(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return np.all(counts == 2)


def enclosed_volume(s):
    n, labels = core.surfaces._components(len(s.vertices), s.faces)
    return core.surfaces.signed_volumes(s.vertices.astype(np.float64), s.faces, labels, n), n


def test_accuracy_against_analytic_surfaces(phantom, phantom_import):
    """Decimated to 50k triangles, both surfaces stay near the truth (measured: bone 0.177 /
    0.292 mm, skin 0.180 / 0.303 mm, median / 95th percentile)."""
    bone, skin = phantom_import.bone, phantom_import.skin
    assert len(bone.faces) == pytest.approx(50000, rel=0.01)
    assert len(skin.faces) == pytest.approx(50000, rel=0.01)
    for surf, truth in ((bone, phantom.skull_distance), (skin, phantom.skin_distance)):
        p = surf.vertices.astype(np.float64)
        far = ~phantom.near_features(p)
        assert far.mean() > 0.9
        d = truth(p[far]) * 1000
        print(f"{surf.name}: median {np.median(d):.3f} mm, 95% {np.percentile(d, 95):.3f} mm")
        assert np.median(d) < 0.20
        assert np.percentile(d, 95) < 0.33


def test_skin_is_the_outer_body_only(phantom, phantom_import):
    skin = phantom_import.skin
    vols, n = enclosed_volume(skin)
    assert n == 1, "couch, specks and the sinus must not be part of the skin"
    a, b, c = phantom.skin_radii
    assert vols[0] * 1e9 == pytest.approx(4 / 3 * np.pi * a * b * c, rel=0.01)  # outward normals
    p = skin.vertices.astype(np.float64)
    d = phantom.skin_distance(p) * 1000
    # Nothing inside the body: no airway or sinus wall, no couch behind the head. Where the
    # nostril leaves the sloping skin it is open within the slices: a shallow dimple, as in life.
    near = phantom.near_features(p)
    assert d[~near].max() < 1.0
    assert d[near].max() < 6.0 < phantom.sinus_centre[2] - (-55.0)
    assert p[:, 1].max() < (phantom.skin_centre[1] + phantom.skin_radii[1] + 1) / 1000
    assert phantom_import.skin.stats["enclosed_air_voxels_filled"] > 0


def test_bone_outward_with_marker_on_patient_left(phantom, phantom_import):
    bone = phantom_import.bone
    vols, n = enclosed_volume(bone)
    assert vols.sum() > 0
    shell = 4 / 3 * np.pi * (np.prod(phantom.skull_outer) - np.prod(phantom.skull_inner))
    assert vols.sum() * 1e9 == pytest.approx(shell, rel=0.08)  # less the holes, plus the marker
    p = bone.vertices.astype(np.float64)
    bump = phantom.outer_skull_distance(p) * 1000 > 3.0  # well outside the skull ellipsoid
    q = p * 1000
    outside = np.sum((q / phantom.skull_outer) ** 2, axis=1) > 1
    m = np.array(phantom.marker_centre)
    near = lambda c: np.sum(bump & outside & (np.linalg.norm(q - c, axis=1)  # noqa: E731
                                              < phantom.marker_radius + 1.5))
    assert near(m) > 20 and near(m * [-1, 1, 1]) == 0
    assert phantom_import.bone.stats["pieces_removed"] >= 1  # the noise specks


def test_slab_seams_are_welded_into_a_closed_surface():
    """A ball crossing several slabs comes out as one closed 2-manifold of genus 0."""
    n = 3 * core.surfaces.SLAB_SLICES + 5
    z, y, x = np.mgrid[:n, :40, :40].astype(np.float32)
    r = np.sqrt(((z - n / 2) / (n / 2 - 3)) ** 2 + ((y - 20) / 15) ** 2 + ((x - 20) / 15) ** 2)
    hu = np.where(r < 1, 1000, -1000).astype(np.int16)
    vol = core.volume.Volume(hu, np.diag([0.001, 0.001, 0.001, 1.0]), "ball")
    s = core.progress.run(core.surfaces.iso_surface(vol, 0.0, "ball", outer_only=False,
                                                    target_faces=0))
    assert edges_shared_twice(s.faces)
    v, f = len(s.vertices), len(s.faces)
    assert v - f * 3 // 2 + f == 2  # Euler characteristic V - E + F
    vols, ncomp = enclosed_volume(s)
    assert ncomp == 1 and vols[0] > 0


def test_either_handed_voxel_frame_gives_outward_normals(phantom_import):
    """The phantom's (slice, row, column) frame is left-handed; headsq's slices run inferior,
    which makes it right-handed. Normals point out of both."""
    import os

    assert np.linalg.det(phantom_import.volume.index_to_world[:3, :3]) < 0
    path = os.path.join(os.path.dirname(__file__), "data", "headsq_quarter_raw.nrrd")
    result = core.progress.run(core.ct_import.import_ct(path, target_faces=5000))
    assert np.linalg.det(result.volume.index_to_world[:3, :3]) > 0
    for s in (result.bone, result.skin):
        vols, _ = enclosed_volume(s)
        assert vols.sum() > 0, s.name
    vols, n = enclosed_volume(result.skin)
    assert n == 1


def test_no_surface_at_threshold_says_the_range(phantom_volume):
    with pytest.raises(core.errors.FaceTissueError, match=r"values are -1024 to 1200 HU"):
        core.progress.run(core.surfaces.iso_surface(phantom_volume, 4000.0, "bone",
                                                    outer_only=False, target_faces=100))
    with pytest.raises(core.errors.FaceTissueError, match="must be above the skin threshold"):
        core.progress.run(core.ct_import.import_ct("", -500.0, 200.0, volume=phantom_volume))


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_memory_stays_near_the_volume(phantom_volume):
    """Slabs keep the extra memory of one surface within 3x the int16 volume."""
    import tracemalloc

    tracemalloc.start()
    core.progress.run(core.surfaces.iso_surface(phantom_volume, -300.0, "skin", outer_only=True,
                                                target_faces=20000))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 3 * phantom_volume.hu.nbytes, peak / phantom_volume.hu.nbytes


@pytest.mark.data(SIEMENS_DICOM)
def test_real_siemens_phantom_surfaces():
    result = core.progress.run(core.ct_import.import_ct(str(SIEMENS_DICOM)))
    skin, bone = result.skin, result.bone
    vols, n = enclosed_volume(skin)
    assert n == 1 and vols[0] > 0.005  # one body (m^3)
    # The couch board starts 105 mm behind the scanner's centre (+Y, posterior) and the
    # holder's frames stand beside the head: neither is skin, nor bone.
    assert skin.vertices[:, 1].max() < -0.1 and bone.vertices[:, 1].max() < -0.1
    assert np.abs(bone.vertices[:, 0]).max() < 0.23
    assert len(skin.faces) == pytest.approx(50000, rel=0.01)
    assert len(bone.faces) == pytest.approx(50000, rel=0.01)
    assert enclosed_volume(bone)[0].sum() > 0


@pytest.mark.slow  # in make test-slow: keeps make test under 5 minutes
def test_couch_touching_the_head_is_not_skin_or_bone():
    """A couch plate pressed against the back of the head: the skin stops at the head."""
    ph = core.phantom.HeadPhantom(spacing=(1.5, 1.2, 1.2), couch_y=(94.0, 104.0))
    vol = core.progress.run(ph.volume())
    result = core.progress.run(core.ct_import.import_ct("", volume=vol, target_faces=20000))
    back = (ph.skin_centre[1] + ph.skin_radii[1]) / 1000  # the head's back, +Y
    assert result.skin.vertices[:, 1].max() < back + 0.002
    assert result.skin.vertices[:, 0].max() < (ph.skin_radii[0] + 2) / 1000  # not couch-wide
    d = ph.skin_distance(result.skin.vertices.astype(np.float64)) * 1000
    far = ~ph.near_features(result.skin.vertices.astype(np.float64))
    # where the plate presses on the head the skin follows the plate's face
    assert np.median(d[far]) < 0.5
