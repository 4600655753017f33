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
