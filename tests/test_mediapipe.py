"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import SHARED_DATA, core, read_mesh

MEDIAPIPE_OBJ = SHARED_DATA / "face-mediapipe-canonical" / "canonical_face_model.obj"


@pytest.mark.data(MEDIAPIPE_OBJ)
@pytest.mark.bpy
def test_mediapipe_landmarks_sit_where_they_are_named(registered):
    v, t = read_mesh(MEDIAPIPE_OBJ, 0.01)  # LPS: +x the patient's left, -y the front, +z up
    assert core.mediapipe.is_mediapipe(len(v), t)
    assert core.mediapipe.is_mediapipe(len(v), t[::-1][:, [0, 2, 1]])  # edges, whatever the order
    assert not core.mediapipe.is_mediapipe(len(v), t[(t != 0).all(axis=1)])  # vertex 0's fan gone
    mp = core.mediapipe.THICKNESS_SITES
    for name in ("g", "n", "rhi", "mp", "sm", "pg", "gn", "me"):
        assert abs(v[mp[name][0], 0]) < 1e-9, name  # on the midline
    z = {name: v[ids[0], 2] for name, ids in mp.items()}
    assert z["g"] > z["n"] > z["rhi"] > z["mp"] > z["sm"] > z["pg"] > z["gn"] > z["me"]
    assert v[mp["g"][0], 1] < v[mp["n"][0], 1]  # glabella in front of nasion
    for name in ("zy", "go", "mso", "mio"):
        right, left = (v[i] for i in mp[name])
        assert right[0] < 0 < left[0], name  # the patient's right, then left
        np.testing.assert_allclose(right * [-1, 1, 1], left, atol=1e-9)
    assert z["mso"] > z["mio"]


# Where the template's landmarks are, as docs (mediapipe.py) give them: the patient's
# left vertex, millimetres from the canonical mesh's centre (its vertices' mean), x left,
# z up.
DOCUMENTED_MUSCLE_LANDMARKS = {
    "zygoma": (63, 1.5), "mouth_corner": (24.6, -36.7), "infraorbital": (32.7, 21.5),
    "upper_lip": (14.3, -28.2), "mandible": (40.7, -73.2), "masseter": (65.8, -32.6),
    "lower_incisors": (7.7, -54.2), "chin": (12.2, -71.6), "forehead_inner": (18.9, 89.1),
    "forehead_outer": (51.3, 81.6), "brow_inner": (14, 56.9), "brow_middle": (39.9, 57.9),
    "brow_outer": (49.9, 54.8), "nasal_root": (7.7, 38.6)}


@pytest.mark.data(MEDIAPIPE_OBJ)
@pytest.mark.bpy
def test_the_topology_tables_are_the_canonical_meshs(registered):
    """Every table of vertex ids against the canonical OBJ itself: the neighbour rings
    are the mesh's own, the lips' inner contours run along its edges from corner to
    corner, each lid pair lies one above the other, the muscle landmarks sit where the
    docs say and mirror across the midline."""
    mp = core.mediapipe
    v, t = read_mesh(MEDIAPIPE_OBJ, 0.01)
    mm = v * 1000.0
    rings = {i: set() for i in range(len(v))}
    for a, b in np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]).tolist():
        rings[a].add(b)
        rings[b].add(a)
    assert len(mp.NEIGHBOURS) == 55
    assert all(set(ring) == rings[k] for k, ring in mp.NEIGHBOURS.items())
    for contour in (mp.UPPER_LIP_INNER, mp.LOWER_LIP_INNER):
        assert (contour[0], contour[-1]) == (78, 308)
        assert all(b in rings[a] for a, b in zip(contour[:-1], contour[1:]))
    upper, lower = np.array(mp.UPPER_LIP_INNER[1:-1]), np.array(mp.LOWER_LIP_INNER[1:-1])
    assert (mm[upper, 2] > mm[lower, 2]).all()
    lids = np.array(mp.EYELID_PAIRS)
    gap = mm[lids[:, 0]] - mm[lids[:, 1]]
    assert np.abs(gap[:, 0]).max() < 1e-6 and (gap[:, 2] > 3.5).all() and (gap[:, 2] < 7).all()
    right, left = mm[lids[:5]], mm[lids[5:]]
    assert (right[..., 0] < 0).all()
    np.testing.assert_allclose(right * [-1, 1, 1], left, atol=1e-6)
    centre = mm.mean(axis=0)
    for name, (left_id, right_id) in mp.MUSCLE_LANDMARKS.items():
        np.testing.assert_allclose(mm[right_id] * [-1, 1, 1], mm[left_id], atol=1e-6,
                                   err_msg=name)
        if name in DOCUMENTED_MUSCLE_LANDMARKS:
            np.testing.assert_allclose((mm[left_id] - centre)[[0, 2]],
                                       DOCUMENTED_MUSCLE_LANDMARKS[name], atol=0.5,
                                       err_msg=name)
