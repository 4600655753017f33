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


@pytest.mark.data(MEDIAPIPE_OBJ)
@pytest.mark.bpy
def test_the_soft_tissue_points_and_the_slit_on_the_canonical_mesh(registered):
    """Down the midline: pronasale (the most anterior vertex of all), subnasale, labrale
    superius, the inner lips (13 over 14), labrale inferius, soft pogonion (the most
    anterior below labrale inferius), soft menton (the lowest). The slit: a triangle
    strip between the inner contours, one triangle on each contour edge (18 in all)."""
    mp = core.mediapipe
    v, t = read_mesh(MEDIAPIPE_OBJ, 0.01)
    midline = np.flatnonzero(np.abs(v[:, 0]) < 1e-9)
    down = [mp.PRONASALE, mp.SUBNASALE, mp.LABRALE_SUPERIUS, *mp.MOUTH_INNER,
            mp.LABRALE_INFERIUS, mp.SOFT_POGONION, mp.SOFT_MENTON]
    assert set(down) <= set(midline.tolist())
    assert (np.diff(v[down, 2]) < 0).all()
    assert mp.PRONASALE == int(np.argmin(v[:, 1]))
    assert mp.SOFT_MENTON == midline[np.argmin(v[midline, 2])]
    chin = midline[v[midline, 2] < v[mp.LABRALE_INFERIUS, 2]]
    assert mp.SOFT_POGONION == chin[np.argmin(v[chin, 1])]
    slit = t[mp.mouth_slit(t)]
    assert len(slit) == 2 * (len(mp.UPPER_LIP_INNER) - 1) - 2
    corners = set(mp.UPPER_LIP_INNER) | set(mp.LOWER_LIP_INNER)
    assert set(slit.ravel().tolist()) == corners
    for contour in (mp.UPPER_LIP_INNER, mp.LOWER_LIP_INNER):
        for a, b in zip(contour[:-1], contour[1:]):
            assert ((slit == a).any(axis=1) & (slit == b).any(axis=1)).sum() == 1, (a, b)


# -- issue 18: the parts on tiny inputs with answers by hand ---------------------------------

def _rings(reverse=False):
    """Triangles holding every ring edge the topology test asks for, and nothing else of
    note (the third corner is vertex 467, in no ring): only edges count, either way."""
    ring = [(u, v) if reverse else (v, u) for v, us in core.mediapipe.NEIGHBOURS.items()
            for u in us]
    return np.array([(a, b, 467) for a, b in ring])


def test_the_topology_is_told_by_its_rings_whatever_their_winding():
    mp = core.mediapipe
    t = _rings()
    assert mp.is_mediapipe(468, t) and mp.is_mediapipe(468, _rings(reverse=True))
    assert not mp.is_mediapipe(467, t) and not mp.is_mediapipe(469, t)
    assert not mp.is_mediapipe(468, t[1:])  # one ring edge gone
    assert not mp.is_mediapipe(468, np.zeros((0, 3), np.int64))
    assert not mp.is_mediapipe(468, np.r_[t, [[0, 1, -1]]])
    assert not mp.is_mediapipe(468, np.r_[t, [[0, 1, 468]]])
    assert mp.is_mediapipe(468, t.ravel())  # flat, as foreach_get gives it


def test_the_muscle_landmarks_by_group_name():
    got = core.mediapipe.muscle_landmarks()
    assert len(got) == 2 * 15 + 1 and got["mouth_middle"] == (13, 14)
    assert got["zygoma.L"] == 352 and got["zygoma.R"] == 123
    assert got["brow_corrugator.L"] == 296 and got["brow_corrugator.R"] == 66


def test_the_slit_is_the_triangles_across_the_inner_lips():
    mp = core.mediapipe
    t = np.array([[78, 191, 95],  # the corner: 78 on both contours
                  [13, 14, 82],  # upper, lower, upper
                  [13, 82, 81],  # upper only
                  [88, 178, 87],  # lower only
                  [78, 308, 13],  # both corners and an upper: nothing only lower
                  [78, 308, 14],  # nothing only upper
                  [13, 14, 0]])  # one corner on neither
    np.testing.assert_array_equal(mp.mouth_slit(t), [1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(mp.mouth_slit(t.ravel()), mp.mouth_slit(t))


def test_above_the_slit_between_the_corners():
    """Inner contours 2 apart about the slit z = x / 8, from the corner 78 (x = -5) to
    308 (x = 5): a vertex is above when strictly over the slit and strictly between the
    corners' x."""
    mp = core.mediapipe
    outer = np.full((468, 3), 100.0)
    x = np.arange(-4.0, 5.0)
    outer[list(mp.UPPER_LIP_INNER[1:-1])] = np.c_[x, np.zeros(9), x / 8 + 1]
    outer[list(mp.LOWER_LIP_INNER[1:-1])] = np.c_[x, np.zeros(9), x / 8 - 1]
    outer[78], outer[308] = (-5.0, 0.0, -5 / 8), (5.0, 0.0, 5 / 8)
    probes = {1: (2.0, 0.25 + 2 ** -10, True), 2: (2.0, 0.25, False),  # on the slit
              3: (2.0, 0.0, False), 5: (-3.5, -0.4, True), 6: (5.0, 5.0, False),
              7: (-5.0, 5.0, False), 8: (4.75, 0.6, True), 9: (-4.75, -0.6, False)}
    for i, (px, pz, _above) in probes.items():
        outer[i] = (px, 7.0, pz)
    got = mp.above_slit(outer)
    for i, (_px, _pz, above) in probes.items():
        assert got[i] == above, i
    assert got[list(mp.UPPER_LIP_INNER[1:-1])].all()
    assert not got[list(mp.LOWER_LIP_INNER)].any() and not got[[78, 308]].any()
    assert not got[400]  # 100 is past the corners
