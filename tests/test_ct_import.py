"""ct_import.py, step 1: the synthetic phantom (facetissue_addon/ct/phantom.py) at a coarse
4 mm spacing in, bone and skin out, checked against the phantom's analytic surfaces; the
thresholds' checks, the progress it reports, its notes and summaries."""

import inspect
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import assert_annotations_resolve, core

FaceTissueError = core.errors.FaceTissueError
SPACING = 4.0  # mm: coarse, so the whole file runs in seconds


@pytest.fixture(scope="module")
def coarse():
    ph = core.phantom.HeadPhantom(spacing=(SPACING,) * 3)
    return ph, core.progress.run(ph.volume())


def run_with_progress(step):
    seen = []
    result = core.progress.run(step, seen.append)
    return result, seen


def test_import_finds_the_phantoms_skin_and_bone(coarse):
    ph, vol = coarse
    result, seen = run_with_progress(core.ct_import.import_ct("", volume=vol, target_faces=0))
    assert result.volume is vol
    assert (result.bone.name, result.skin.name) == ("bone", "skin")
    assert (result.bone.threshold, result.skin.threshold) == (300.0, -300.0)
    lv = result.levels
    assert (lv.bone, lv.skin, lv.calibrated, lv.auto) == (300.0, -300.0, True, False)
    # the skin on the skin ellipsoid, the bone on the skull's (away from holes and marker),
    # each inset by the level's place in the phantom's ramp (4.8 mm wide at 4 mm voxels):
    # -300 HU is 700/1040 of the way from air to tissue, 0.173 ramps inside the skin;
    # 300 HU is 260/760 from tissue to bone, 0.158 ramps outside the bone
    ramp = 4.8e-3
    skin = result.skin.vertices.astype(float)
    away = ~ph.near_features(skin)
    d = ph.skin_distance(skin[away])
    assert len(skin) > 2000 and away.mean() > 0.95
    assert np.median(d) == pytest.approx((700 / 1040 - 0.5) * ramp, abs=0.1e-3)
    assert np.percentile(d, 99) < 1.6e-3
    bone = result.bone.vertices.astype(float)
    away = ~ph.near_features(bone)
    d = ph.skull_distance(bone[away])
    assert len(bone) > 2000 and away.mean() > 0.95
    assert np.median(d) == pytest.approx((0.5 - 260 / 760) * ramp, abs=0.1e-3)
    assert np.percentile(d, 99) < 1.5e-3
    # the skin is the outer surface alone (the sinus's enclosed air filled, nothing near
    # the skull); the bone is every surface (none filled: the skull's inside too)
    assert ph.outer_skull_distance(skin).min() > 4e-3
    assert result.skin.stats["enclosed_air_voxels_filled"] > 0
    assert result.bone.stats["enclosed_air_voxels_filled"] == 0
    inner = ph.skull_distance(bone) < ph.outer_skull_distance(bone) - 1e-6
    assert inner.mean() > 0.3
    assert 0 < result.seconds < 120
    # the progress: levels at a quarter, the body, then bone to 5..50% and skin to 50..100%
    # of the surfaces' three quarters, the summary at the end
    fractions = [p.fraction for p in seen]
    assert fractions == sorted(fractions)
    assert (seen[0].fraction, seen[0].message) == (0.25, "histogram and levels")
    assert (seen[1].fraction, seen[1].message) == (0.25, "finding the body")
    bone_msgs = [p.fraction for p in seen if p.message.startswith("bone")]
    skin_msgs = [p.fraction for p in seen if p.message.startswith("skin")]
    assert bone_msgs[0] == pytest.approx(0.25 + 0.75 * 0.05, abs=1e-12)
    assert bone_msgs[-1] == pytest.approx(0.25 + 0.75 * 0.5, abs=1e-12)
    assert skin_msgs[0] == pytest.approx(0.25 + 0.75 * 0.5, abs=1e-12)
    assert skin_msgs[-1] == pytest.approx(1.0, abs=1e-12)
    assert seen[-1].fraction == 1.0 and seen[-1].message == result.summary()


def test_notes_tell_the_small_pieces_removed(coarse):
    _ph, vol = coarse
    result = core.progress.run(core.ct_import.import_ct("", volume=vol, target_faces=0))
    notes = result.notes
    assert notes[:len(vol.notes)] == list(vol.notes)
    # the phantom's specks of noise are bone-bright: bone lost pieces, the skin none
    bone = result.bone.stats
    assert bone["pieces_removed"] > 0
    assert (f"bone: removed {bone['pieces_removed']} small disconnected piece(s) "
            f"({bone['triangles_removed']:,} triangles)") in notes
    assert result.skin.stats["pieces_removed"] == 0
    assert not any(n.startswith("skin: removed") for n in notes)
    assert len(notes) == len(vol.notes) + 1  # calibrated HU: no levels note


def test_import_reads_a_file_first(coarse, tmp_path):
    import nrrd

    _ph, vol = coarse
    path = tmp_path / "head.nrrd"
    # the header says 0.5 mm (a head 2.5 cm tall): read on its own grid, not a coarser one
    nrrd.write(str(path), vol.hu, {"spacings": [0.5] * 3}, index_order="C")
    result, seen = run_with_progress(core.ct_import.import_ct(str(path), target_faces=0))
    assert result.volume.hu.shape == vol.hu.shape
    np.testing.assert_allclose(result.volume.spacing_mm, [0.5] * 3)
    # reading takes the first quarter
    assert seen[0].fraction == 0.0 and seen[0].message == "reading head.nrrd"
    reading = [p for p in seen if p.message == result.volume.summary()]
    assert reading[0].fraction == 0.25
    assert any("not anatomical" in n for n in result.notes)
    assert len(result.skin.faces) > 2000


def test_decimation_to_a_target_in_either_process(coarse):
    _ph, vol = coarse
    bone, skin = core.progress.run(core.ct_import.surfaces_from_volume(
        vol, target_faces=3000, parallel=False))
    for s in (bone, skin):
        assert 2700 <= len(s.faces) <= 3000
    bone2, skin2 = core.progress.run(core.ct_import.surfaces_from_volume(vol, target_faces=3000))
    assert abs(len(skin2.faces) - len(skin.faces)) <= 30
    assert 2700 <= len(bone2.faces) <= 3000


def test_the_defaults_are_the_documented_ones():
    ci = core.ct_import
    for fn in (ci.surfaces_from_volume, ci.import_ct):
        p = inspect.signature(fn).parameters
        assert (p["bone_threshold"].default, p["skin_threshold"].default) == (300.0, -300.0)
        assert p["target_faces"].default == 50000
    assert_annotations_resolve(ci)


def test_thresholds_and_targets_are_checked(coarse):
    _ph, vol = coarse
    ci = core.ct_import
    for bone, skin in ((300.0, 300.0), (-500.0, 200.0)):
        with pytest.raises(FaceTissueError, match="must be above the skin threshold"):
            core.progress.run(ci.surfaces_from_volume(vol, bone, skin))
    with pytest.raises(FaceTissueError, match="target faces must be 0"):
        core.progress.run(ci.surfaces_from_volume(vol, target_faces=-1))
    # nothing above the skin threshold: the scan's range told
    with pytest.raises(FaceTissueError, match=r"no skin surface at 3500 HU: the scan's values "
                                              r"are -\d+ to \d+ HU"):
        core.progress.run(ci.import_ct("", 3600.0, 3500.0, volume=vol, target_faces=0))
    # just apart: accepted (a threshold a hair below the bone's)
    bone, skin = core.progress.run(ci.surfaces_from_volume(vol, 300.0, 299.5, target_faces=0))
    assert len(bone.faces) and len(skin.faces)


def test_levels_notes():
    ci = core.ct_import
    hist = SimpleNamespace(air=-980.0, tissue=52.0)
    auto = SimpleNamespace(auto=True, calibrated=False, reason="a CBCT's values",
                           bone=1234.4, skin=-250.6, histogram=hist)
    assert ci._levels_note(auto, 300.0, -300.0) == (
        "the values are not calibrated HU (a CBCT's values): AUTO levels from the histogram, "
        "bone 1234 and skin -251 in the scan's values (300 and -300 HU with its air peak at "
        "-980 taken as -1000 HU and its soft-tissue peak at 52 as 40 HU)")
    given = SimpleNamespace(auto=False, calibrated=False, reason="no air peak")
    assert ci._levels_note(given, 300.0, -300.0) == (
        "the values do not look like calibrated HU (no air peak): the thresholds were used as "
        "given; thresholds AUTO suggests levels from the histogram")
    assert ci._levels_note(SimpleNamespace(auto=False, calibrated=True, reason=""), 1, 0) is None


def test_summaries():
    vol = SimpleNamespace(shape=(30, 20, 10), summary=lambda: "a scan: 10x20x30 voxels")
    bone = SimpleNamespace(faces=np.zeros((12345, 3)))
    skin = SimpleNamespace(faces=np.zeros((678, 3)))
    r = core.ct_import.CTImport(vol, bone, skin, seconds=2.345)
    assert r.short_summary() == "10x20x30 voxels: bone 12,345, skin 678 triangles (2.3 s)"
    assert r.summary() == "a scan: 10x20x30 voxels; bone 12,345 and skin 678 triangles in 2.3 s"
    assert r.notes == [] and r.levels is None
    assert core.ct_import.CTImport(vol, bone, skin).seconds == 0.0
