"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import core


def test_thickness_report_against_the_table():
    lmk = core.landmarks
    thickness = np.full(468, 0.006)
    thickness[9] = 0.0085  # glabella 8.5 mm: 3 SD above 5.5 +- 1.0
    report = lmk.thickness_report(lmk.sites_from_mediapipe(), thickness, "MediaPipe")
    rows = {r.landmark: r for r in report.rows}
    assert len(rows) == 16 and {"zy (right)", "zy (left)", "mio (left)"} <= set(rows)
    g = rows["g"]
    assert g.thickness_mm == pytest.approx(8.5) and g.z == pytest.approx(3.0) and g.flagged
    assert not rows["n"].flagged and "n-se'" in rows["n"].note
    assert rows["go (left)"].z == pytest.approx((6.0 - 12.5) / 6.0)
    text = report.csv_text().splitlines()
    assert text[0].startswith("landmark,name,vertices,thickness_mm,mean_mm,sd_mm,z")
    assert len(text) == 17 and text[1].startswith("g,glabella,9,8.500,5.5,1,3.000,1")
    import json

    doc = json.loads(report.json_text())
    assert doc["not_normal_thickness_pairs"] == ["n-se'", "ss-sn'"]
    assert "g 8.5 mm" in report.summary()
    # Groups: a bilateral group's vertices split by side, weights averaged.
    left = np.zeros(10, bool)
    left[5:] = True
    sites = lmk.sites_from_groups({"zy": (np.array([1, 7]), np.array([1.0, 1.0])),
                                   "g": (np.array([2, 3]), np.array([1.0, 3.0]))}, left)
    labels = {s.label: s for s in sites}
    assert set(labels) == {"g", "zy (right)", "zy (left)"}
    t = np.zeros(10)
    t[2], t[3] = 0.004, 0.008
    assert lmk.thickness_report(sites, t, "groups").rows[0].thickness_mm == pytest.approx(7.0)
    with pytest.raises(core.errors.FaceTissueError, match="no craniofacial landmarks"):
        lmk.thickness_report([], t, "none")


# Hona and Stephan (2024), the T-Table's adult grand means and SDs (mm), as published.
PUBLISHED = {"g": (5.5, 1.0), "n": (6.0, 1.5), "rhi": (3.0, 1.0), "mp": (11.5, 2.5),
             "sm": (11.0, 2.0), "pg": (11.0, 2.5), "gn": (7.5, 2.5), "me": (7.0, 2.5),
             "zy": (7.5, 3.0), "go": (12.5, 6.0), "mso": (7.0, 2.0), "mio": (6.5, 3.0)}
BILATERAL = {"zy", "go", "mso", "mio"}


def test_the_table_is_the_published_one_and_cannot_be_changed():
    import dataclasses

    lmk = core.landmarks
    assert {lm.abbreviation: (lm.mean, lm.sd) for lm in lmk.T_TABLE} == PUBLISHED
    assert {lm.abbreviation for lm in lmk.T_TABLE if lm.bilateral} == BILATERAL
    with pytest.raises(dataclasses.FrozenInstanceError):
        lmk.T_TABLE[0].mean = 9.0


def test_the_topology_fingerprint_ignores_order_and_sees_a_flipped_edge():
    lmk = core.landmarks
    quads = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    same = np.roll(quads[::-1], 1, axis=1)  # faces reordered, corners rotated
    flipped = np.array([[0, 1, 3], [1, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert lmk.topology_fingerprint(6, quads) == lmk.topology_fingerprint(6, same)
    assert lmk.topology_fingerprint(6, quads) != lmk.topology_fingerprint(6, flipped)
    assert lmk.topology_fingerprint(6, quads) != lmk.topology_fingerprint(7, quads)
    # the same corners in each place of the faces, other edges (0-4, not 0-1)
    assert lmk.edges_crc(np.array([[0, 1, 2], [3, 4, 5]])) != lmk.edges_crc(
        np.array([[0, 4, 2], [3, 1, 5]]))
    assert lmk.edges_crc(np.array([[0, 1, 2], [3, 4, 5]]).ravel()) == lmk.edges_crc(
        np.array([[5, 3, 4], [2, 1, 0]]))  # flat, as foreach_get gives it; either winding


def test_groups_give_sites_by_their_weighted_vertices_and_sides():
    lmk = core.landmarks
    left = np.array([False, False, True, True, False])
    groups = {"g": (np.array([0, 1, 4]), np.array([1.0, 0.0, 0.5])),
              "zy": (np.array([1, 2, 3]), np.array([0.5, 0.0, 1.0])),
              "none": (np.array([0]), np.array([1.0]))}
    sites = {s.label: s for s in lmk.sites_from_groups(groups, left)}
    assert set(sites) == {"g", "zy (right)", "zy (left)"}
    assert sites["g"].vertices == (0, 4) and sites["g"].weights == (1.0, 0.5)
    assert sites["zy (right)"].vertices == (1,) and sites["zy (left)"].vertices == (3,)


def test_a_face_with_neither_groups_nor_mediapipe_topology_is_refused_by_name():
    lmk = core.landmarks
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    with pytest.raises(core.errors.FaceTissueError,
                       match=r"the scan's face has neither landmark vertex groups \(named g, n"):
        lmk.sites({}, v, np.array([[0, 1, 2]]), name="the scan's face")


# -- issue 18: the parts on tiny inputs with answers by hand ---------------------------------

def _mediapipe_like():
    """468 vertices whose triangles hold every edge the topology test asks for (each
    named vertex with each of its ring, as degenerate triangles: only edges count)."""
    ring = [(v, u) for v, us in core.mediapipe.NEIGHBOURS.items() for u in us]
    return np.zeros((468, 3)), np.array([(v, u, u) for v, u in ring])


def test_sites_split_groups_at_the_median_x_and_else_take_mediapipes():
    lmk = core.landmarks
    # x 0..4: the median is 2, the left the vertices past it (3 and 4), not 2 itself
    v = np.c_[np.arange(5.0), np.zeros((5, 2))]
    groups = {"zy": (np.array([1, 2, 3]), np.array([1.0, 1.0, 1.0]))}
    got, source = lmk.sites(groups, v, np.zeros((0, 3)))
    assert source == "vertex groups"
    assert [(s.label, s.vertices) for s in got] == [("zy (right)", (1, 2)), ("zy (left)", (3,))]
    v, t = _mediapipe_like()
    got, source = lmk.sites({}, v, t)
    assert source == "MediaPipe's canonical vertices"
    assert [s.label for s in got] == [s.label for s in lmk.sites_from_mediapipe()]
    assert got[0] == lmk.Site("g", "", (9,), (1.0,))
    assert got[8] == lmk.Site("zy", "right", (227,), (1.0,))
    assert got[9] == lmk.Site("zy", "left", (447,), (1.0,))
    assert got[-1].label == "mio (left)" and got[-1].vertices == (450,)
    with pytest.raises(core.errors.FaceTissueError, match=r"zy, go, mso, mio\) nor MediaPipe"):
        lmk.sites({}, v, t[1:])


def test_groups_without_weight_or_without_a_side_give_no_site():
    lmk = core.landmarks
    left = np.array([False, False, True, True])
    groups = {"n": (np.array([0, 1]), np.array([0.0, 0.0])),  # no weight: no site
              "go": (np.array([2, 3]), np.array([0.5, 1.0])),  # left only
              "mso": (np.array([0, 1]), np.array([1.0, 0.25]))}  # right only
    got = lmk.sites_from_groups(groups, left)
    assert got == [lmk.Site("go", "left", (2, 3), (0.5, 1.0)),
                   lmk.Site("mso", "right", (0, 1), (1.0, 0.25))]


def test_a_thickness_exactly_2_sd_off_is_not_flagged():
    """g 7.5 and 3.5 mm (5.5 +- 2 x 1.0), mso 11 mm (7 + 2 x 2): z exactly +-2, within
    the flag; 7.8125 mm (2^-7 m) is past it. The last vertex of the face is its own."""
    lmk = core.landmarks
    sites = [lmk.Site("g", "", (0,), (1.0,)), lmk.Site("g", "", (1,), (1.0,)),
             lmk.Site("mso", "left", (2,), (1.0,)), lmk.Site("g", "", (3,), (1.0,))]
    report = lmk.thickness_report(sites, np.array([0.0075, 0.0035, 0.011, 2.0 ** -7]), "hand")
    assert [r.z for r in report.rows] == [2.0, -2.0, 2.0, (7.8125 - 5.5) / 1.0]
    assert [r.flagged for r in report.rows] == [False, False, False, True]
    assert report.rows[2].landmark == "mso (left)" and report.rows[2].thickness_mm == 11.0
    assert report.summary() == "4 landmarks (hand): 1 beyond 2 SD (g 7.8 mm, z +2.3)"
    with pytest.raises(core.errors.FaceTissueError,
                       match=r"landmark mso \(left\) names vertex 4, but the face has 4"):
        lmk.thickness_report([lmk.Site("mso", "left", (1, 4), (1.0, 1.0))], np.zeros(4), "x")


def test_the_report_as_lines_csv_and_json(tmp_path):
    import json

    lmk = core.landmarks
    sites = [lmk.Site("g", "", (0,), (1.0,)), lmk.Site("zy", "right", (1, 2), (1.0, 1.0))]
    report = lmk.thickness_report(sites, np.array([0.0085, 0.007, 0.009]), "hand")
    assert report.lines() == [
        "landmark               mm       table      z",
        "g                     8.5   5.5 ± 1.0    +3.0  !",
        "zy (right)            8.0   7.5 ± 3.0    +0.2",
        "Table: Hona and Stephan 2024 T-Table, adult means; not normal thicknesses in the "
        "table: n-se', ss-sn'"]
    assert report.summary() == "2 landmarks (hand): 1 beyond 2 SD (g 8.5 mm, z +3.0)"
    text = report.json_text()
    assert text.splitlines()[1] == '  "table": "Hona and Stephan 2024 T-Table (adult grand ' \
        'means and SDs, mm)",'
    doc = json.loads(text)
    assert doc["flag"] == "|z| > 2" and doc["landmarks_from"] == "hand"
    assert doc["rows"][1]["vertices"] == "1 2" and doc["rows"][1]["flagged"] is False
    for name, expect in (("r.CSV", report.csv_text()), ("r.Json", text)):
        lmk.write_report(str(tmp_path / name), report)
        assert (tmp_path / name).read_text(encoding="utf-8") == expect
    assert report.csv_text().splitlines()[2] == "zy (right),zygion,1 2,8.000,7.5,3,0.167,0,"
    with pytest.raises(core.errors.FaceTissueError, match=r"r\.txt: the thickness report is"):
        lmk.write_report(str(tmp_path / "r.txt"), report)
    quiet = lmk.thickness_report(sites[1:], np.array([0.0085, 0.007, 0.009]), "hand")
    assert quiet.summary() == "1 landmarks (hand): 0 beyond 2 SD"


def test_pairs_read_from_a_csv_three_at_least(tmp_path):
    lmk = core.landmarks
    head = "face_x,face_y,face_z,ct_x,ct_y,ct_z\n"
    rows = ["1,2,3,10,20,30\n", "4,5,6,40,50,60\n", "7,8,9.5,70,80,90\n", "0,0,1,0,0,-1\n"]
    path = tmp_path / "pairs.csv"
    path.write_text(head + "".join(rows[:3]))
    face, ct = lmk.read_pairs(str(path))
    np.testing.assert_array_equal(face, [[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])
    np.testing.assert_array_equal(ct, [[10, 20, 30], [40, 50, 60], [70, 80, 90]])
    path.write_text(head + "".join(rows))
    face, ct = lmk.read_pairs(str(path))
    assert face.shape == ct.shape == (4, 3) and ct[3, 2] == -1.0
    path.write_text(head + "".join(rows[:2]))
    with pytest.raises(core.errors.FaceTissueError, match="2 landmark pairs, at least 3"):
        lmk.read_pairs(str(path))
    path.write_text("face_x,face_y,ct_x,ct_y,ct_z\n1,2,3,4,5\n")
    with pytest.raises(core.errors.FaceTissueError, match="not a landmark file"):
        lmk.read_pairs(str(path))
    with pytest.raises(core.errors.FaceTissueError, match="not a landmark file"):
        lmk.read_pairs(str(tmp_path / "missing.csv"))
