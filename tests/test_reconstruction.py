"""A face from the skull alone (reconstruction.py): pegs, the thickness field, the offset
surface and the adapted face, measured against the synthetic phantom's analytic skin."""

import csv
import io

import numpy as np
import pytest
from conftest import assert_annotations_resolve, core

MM = 1e-3
# Where the synthetic generic face's landmark vertices are: (x, z) mm on its front.
SITE_XZ = {
    "g": [(0, 42)], "n": [(0, 30)], "rhi": [(0, 8)], "mp": [(0, -38)], "sm": [(0, -50)],
    "pg": [(0, -58)], "gn": [(0, -64)], "me": [(0, -70)], "zy": [(-52, 0), (52, 0)],
    "go": [(-48, -52), (48, -52)], "mso": [(-32, 36), (32, 36)], "mio": [(-32, -12), (32, -12)],
}


def generic_face():
    """A front cap of an ellipsoid narrower and flatter than the phantom's skin (a
    'generic' face the reconstruction must bend onto the subject), in centimetres, and
    its landmark sites."""
    xs, zs = np.linspace(-60, 60, 41), np.linspace(-76, 62, 47)
    x, z = np.meshgrid(xs, zs, indexing="ij")
    a, b, c = 74.0, 90.0, 88.0
    y = -b * np.sqrt(np.clip(1 - (x / a) ** 2 - (z / c) ** 2, 0.05, None)) + 10.0
    pts = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(len(pts)).reshape(x.shape)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    # outward (towards -y): winding checked by the normals
    tris = np.concatenate([q[:, [0, 2, 1]], q[:, [0, 3, 2]]])
    n = core.prisms.vertex_normals(pts, tris)
    if np.median(n[:, 1]) > 0:
        tris = tris[:, ::-1]
    sites = []
    Site = core.landmarks.Site
    for lm in core.landmarks.T_TABLE:
        for side, (sx, sz) in zip(("right", "left") if lm.bilateral else ("",),
                                  SITE_XZ[lm.abbreviation]):
            # the patient's right is -x (LPS)
            i = int(np.argmin((pts[:, 0] - sx) ** 2 + (pts[:, 2] - sz) ** 2))
            sites.append(Site(lm.abbreviation, side, (i,), (1.0,)))
    return pts / 10.0, tris, sites


@pytest.fixture(scope="module")
def exo(phantom_import):
    hm, exo_surface = core.heightmap, core.exo_surface
    v, f = phantom_import.bone.vertices.astype(np.float64), phantom_import.bone.faces
    frame = hm.frame_for(v, 256, 256, hm.least_shadowed_center(v, f))
    radius = hm.radial_map(v, f, frame)
    ev, et, _filled = exo_surface.exo_surface(radius, frame)
    return core.reconstruction.Exo.build(ev, et, v)


@pytest.fixture(scope="module")
def table_run(exo):
    return run(exo)


def run(exo, moved=None, placed=None):
    r = core.reconstruction
    local, tris, sites = generic_face()
    matrix = np.diag([0.01, 0.01, 0.01, 1.0])  # centimetres
    return core.progress.run(r.reconstruct(exo, local, matrix, tris, sites, r.POOLED, moved,
                                           placed=placed))


def front(points, phantom):
    """The face proper: in front, away from the phantom's holes (the generic face keeps
    its own shape there) and the cap's edge."""
    p = points / MM
    return ~phantom.near_features(points, 6.0) & (np.abs(p[:, 0]) < 50) & (p[:, 2] > -60) \
        & (p[:, 2] < 55)


def test_pegs_at_the_true_depths_rebuild_the_analytic_skin(exo, phantom, table_run):
    """Pegs whose tips are on the phantom's skin (ray from the foot along the normal onto
    the analytic ellipsoid): the face between them follows the skin."""
    r = core.reconstruction
    first = table_run
    hp = core.phantom
    moved = {}
    for p in first.pegs:
        t = hp.ray_ellipsoid(p.bone[None] / MM, p.normal[None], phantom.skin_centre,
                             phantom.skin_radii)[0]
        moved[p.label] = p.bone + p.normal * t * MM
    rec = run(exo, moved, first.start)  # a re-run: the placement and the pegs' feet kept
    assert all(p.source == "peg moved by the artist" for p in rec.pegs)
    d = phantom.skin_distance(rec.vertices)
    on = front(rec.vertices, phantom)
    stats = r.distance_stats(d[on])
    # The tips are on the skin: the face passes through them.
    tips = np.array([rec.vertices[p.vertex] for p in rec.pegs])
    print(f"true pegs: {stats.text()}; tips {np.max(phantom.skin_distance(tips)) / MM:.2f} mm")
    # measured: median 0.05 mm, 100% within 2.5 mm, 90% 0.25 mm; tips 0.02 mm
    assert stats.median < 0.15 * MM and stats.within > 0.99 and stats.p90 < 0.5 * MM
    assert np.max(phantom.skin_distance(tips)) < 0.3 * MM


def test_table_pegs_give_the_tables_face(exo, phantom, table_run):
    """With the table's depths (5.5-12.5 mm) on a phantom whose face has 16 mm: the face
    lies the table's shortfall inside the skin, and the CSV lists every peg."""
    r = core.reconstruction
    rec = table_run
    assert len(rec.pegs) == 16
    assert all(p.source == f"{r.TABLE}, pooled" for p in rec.pegs)
    # every peg's depth is the table's, along the exo-surface's normal
    for p in rec.pegs:
        lm = core.landmarks.BY_ABBREVIATION[p.abbreviation]
        assert p.depth == lm.mean
        assert abs(np.linalg.norm(p.tip - p.bone) - lm.mean * MM) < 1e-9
    # the field goes through the pegs
    feet = np.array([p.bone for p in rec.pegs])
    near = core.geometry.closest_on_mesh(exo.vertices, exo.triangles)
    tri, bary = near(feet)
    at_feet = np.einsum("kj,kj->k", bary, rec.field[exo.triangles[tri]])
    assert np.abs(at_feet - [p.depth for p in rec.pegs]).max() < 0.6
    # the face's depth over the phantom's outer skull, where the truth is 14-17 mm
    on = front(rec.vertices, phantom)
    inside = phantom.skin_distance(rec.vertices[on])
    print(f"table pegs: median {np.median(inside) / MM:.2f} mm from the phantom's skin")
    assert 6.5 * MM < np.median(inside) < 8.5 * MM  # measured 7.50 mm
    rows = list(csv.DictReader(io.StringIO(r.csv_text(rec.pegs))))
    assert [row["landmark"] for row in rows] == [p.label for p in rec.pegs]
    assert {"landmark", "table_mean_mm", "table_sd_mm", "value_mm", "source"} <= set(rows[0])


def test_choices_fall_back_to_pooled_and_bad_ones_are_refused():
    r = core.reconstruction
    mean, sd, source = r.table_depth("pg", r.Choice(sex="FEMALE", bmi="OBESE"))
    assert (mean, sd) == (11.0, 2.5) and "no sex female, BMI obese values" in source
    with pytest.raises(core.errors.FaceTissueError, match="sex"):
        r.table_depth("pg", r.Choice(sex="X"))


def test_no_skull_is_refused():
    r = core.reconstruction
    with pytest.raises(core.errors.FaceTissueError, match="no bone"):
        r.check_skull(np.zeros((0, 3)))
    with pytest.raises(core.errors.FaceTissueError, match="no skull"):
        r.check_skull(np.random.default_rng(0).random((50, 3)) * 0.02)


def test_best_constant_offset():
    r = core.reconstruction
    offset, share = r.best_constant_offset(np.array([5.0, 5.5, 6.0, 20.0]))
    assert share == 0.75 and 3.5 <= offset <= 7.5


# -- issue 18: the parts on tiny inputs with answers by hand -------------------------------

def plane_exo(n=11, half=0.05, bone=None, bone_triangles=None):
    """A flat exo-surface z = 0 facing +z (its normals exactly (0, 0, 1)), 1 cm apart."""
    from shapes import grid

    x, y, t = grid(n, n, -half, half, -half, half)
    v = np.stack([x, y, np.zeros_like(x)], axis=1)
    return core.reconstruction.Exo.build(v, t, bone, bone_triangles)


def test_the_table_is_pooled_and_its_mean_depth_is_8_mm():
    r = core.reconstruction
    assert r.table_depth("mp") == (11.5, 2.5, f"{r.TABLE}, pooled")
    assert r.table_depth("go", r.Choice(age="60+")) == (
        12.5, 6.0, f"{r.TABLE}, pooled (the table gives no age 60+ values)")
    # the 12 landmarks' means (glabella 5.5 ... mid-infraorbital 6.5) add up to 96 mm
    assert r.default_depth() == 8.0
    for bad, what in ((r.Choice(age="20s"), "age group"), (r.Choice(bmi="THIN"), "BMI class")):
        with pytest.raises(core.errors.FaceTissueError, match=f"unknown {what}"):
            r.table_depth("g", bad)
    with pytest.raises(core.errors.FaceTissueError, match="'xx' is not in the"):
        r.table_depth("xx")
    assert len({r.POOLED, r.Choice()}) == 1  # a choice can key a cache (frozen)
    assert r.OFFSETS[0] == 0.0 and r.OFFSETS[-1] == 30.0 and len(r.OFFSETS) == 121


def test_a_skull_is_at_least_80_mm_across():
    r = core.reconstruction
    box = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    r.check_skull(box * [0.12, 0.1, 0.081])
    with pytest.raises(core.errors.FaceTissueError, match="79 mm across at its narrowest.*"
                                                          "over 80 mm"):
        r.check_skull(box * [0.12, 0.079, 0.1], "bone.ply")
    with pytest.raises(core.errors.FaceTissueError, match="no bone"):
        r.check_skull(box[:3] * 0.2)
    r.check_skull(box[:4] * 0.2 + [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0.2, 0.2, 0.2]])


def test_the_exo_surface_over_a_hole_is_more_than_3_mm_from_the_bone():
    """Bone points under the plane's vertices at 2.9 and 3.1 mm: the farther are over a
    hole; with the bone's triangles (one big one under the middle), the distance to its
    surface counts, not to its corners."""
    r = core.reconstruction
    ex = plane_exo()
    with pytest.raises(core.errors.FaceTissueError, match="no triangles"):
        r.Exo.build(ex.vertices, np.zeros((0, 3), int))
    assert not ex.over_hole.any()
    np.testing.assert_allclose(ex.centre, ex.vertices.mean(axis=0), atol=1e-15)
    np.testing.assert_array_equal(ex.normals, np.tile([0.0, 0.0, 1.0], (len(ex.vertices), 1)))
    depth = np.where(ex.vertices[:, 0] < 0, 0.0029, 0.0031)
    bone = ex.vertices - np.c_[np.zeros((len(depth), 2)), depth]
    got = plane_exo(bone=bone).over_hole
    np.testing.assert_array_equal(got, ex.vertices[:, 0] >= 0)
    big = np.array([[-1.0, -1.0, -0.001], [1.0, -1.0, -0.001], [0.0, 1.0, -0.001]])
    assert plane_exo(bone=big).over_hole.all()  # its corners are far
    assert not plane_exo(bone=big, bone_triangles=np.array([[0, 1, 2]])).over_hole.any()
    deep = big - [0, 0, 0.004]
    assert plane_exo(bone=deep, bone_triangles=np.array([[0, 1, 2]])).over_hole.all()
    d = ex.directions(np.array([[0.0, 0.0, 2.0], [3.0, 4.0, 0.0]]) + ex.centre)
    np.testing.assert_allclose(d, [[0, 0, 1], [0.6, 0.8, 0]], atol=1e-15)


def sphere_exo():
    import scan_cases as sc

    unit, faces = sc.sphere_grid(24, 12)
    return core.reconstruction.Exo.build(unit * 0.09 + [0.01, -0.02, 0.03], faces)


def test_the_thickness_field_holds_a_depth_linear_in_the_direction():
    """The thin-plate spline (its degree-1 part unbent) reproduces a depth that is linear
    in the direction exactly, clipped to the pegs' range; fewer than 4 pegs, or all one
    depth, give their mean everywhere."""
    r = core.reconstruction
    ex = sphere_exo()
    d = ex.directions(ex.vertices)
    pick = np.array([5, 40, 77, 120, 150, 199, 230, 260])
    truth = 10.0 + 2.0 * d[:, 0] - 3.0 * d[:, 2]
    feet = ex.vertices[pick]
    for k in (4, 8):
        field = r.thickness_field(ex, feet[:k], truth[pick[:k]])
        lo, hi = truth[pick[:k]].min(), truth[pick[:k]].max()
        np.testing.assert_allclose(field, np.clip(truth, lo, hi), atol=1e-6)
    np.testing.assert_array_equal(r.thickness_field(ex, feet[:3], [4.0, 5.0, 9.0]), 6.0)
    np.testing.assert_array_equal(r.thickness_field(ex, feet, np.full(8, 7.5)), 7.5)
    with pytest.raises(core.errors.FaceTissueError, match="no pegs"):
        r.thickness_field(ex, feet[:0], [])
    # off a sphere the same: the field lives on the directions from the centre
    np.testing.assert_allclose(r.thickness_field(ex, ex.centre + 2 * (feet - ex.centre),
                                                 truth[pick]),
                               np.clip(truth, truth[pick].min(), truth[pick].max()), atol=1e-6)


def test_the_offset_surface_is_the_field_along_the_normals_and_skips_holes_and_edges():
    r = core.reconstruction
    ex = plane_exo()
    field = np.arange(len(ex.vertices), dtype=float)
    off = r.offset_surface(ex, field)
    np.testing.assert_allclose(off, ex.vertices + np.c_[np.zeros((121, 2)), field * MM],
                               atol=1e-15)
    np.testing.assert_allclose(r.offset_surface(ex, 5.0)[:, 2], 0.005, atol=1e-15)
    ex.over_hole[5 * 11 + 5] = True  # the middle vertex
    near = r.offset_target(ex, r.offset_surface(ex, 2.0))
    points = np.array([[0.021, -0.012, 0.01],  # an inner triangle
                       [0.001, 0.002, -0.01],  # one at the hole's vertex
                       [0.048, 0.031, 0.003]])  # one on the edge
    m = near(points)
    np.testing.assert_allclose(m.points, points * [1, 1, 0] + [0, 0, 0.002], atol=1e-15)
    np.testing.assert_allclose(m.normals, np.tile([0, 0, 1.0], (3, 1)), atol=1e-15)
    np.testing.assert_array_equal(m.on_boundary, [False, True, True])


def test_pegs_stand_on_the_bone_under_the_landmark_and_a_moved_tip_sets_the_depth():
    r, Site = core.reconstruction, core.landmarks.Site
    ex = plane_exo()
    face = np.array([[0.01, 0.02, 0.012], [0.03, -0.02, 0.009], [-0.01, 0.0, 0.011]])
    sites = [Site("pg", "", (0,), (1.0,)), Site("zy", "right", (2, 1), (1.0, 3.0)),
             Site("zy", "left", (1,), (1.0,))]
    pegs = r.place_pegs(ex, face, sites)
    assert [p.label for p in pegs] == ["pg", "zy (right)", "zy (left)"]
    assert [p.vertex for p in pegs] == [0, 2, 1]
    np.testing.assert_allclose(pegs[0].bone, [0.01, 0.02, 0.0], atol=1e-15)
    np.testing.assert_allclose(pegs[1].bone, [0.02, -0.015, 0.0], atol=1e-15)  # weighted
    np.testing.assert_allclose(pegs[0].normal, [0, 0, 1.0], atol=1e-15)
    assert (pegs[0].mean, pegs[0].sd, pegs[0].depth) == (11.0, 2.5, 11.0)
    np.testing.assert_allclose(pegs[0].tip, [0.01, 0.02, 0.011], atol=1e-15)
    assert pegs[0].moved_tip is None and pegs[0].source == f"{r.TABLE}, pooled"
    # tips moved 0.04 mm (kept as the table's), 0.06 mm up and 0.06 mm aside
    moved = {"pg": [0.01, 0.02, 0.01104], "zy (right)": [0.02, -0.015, 0.00756],
             "zy (left)": [0.03006, -0.02, 0.0075]}
    again = r.place_pegs(ex, face, sites, moved=moved)
    assert again[0].source == f"{r.TABLE}, pooled" and again[0].depth == 11.0
    assert again[0].moved_tip is None
    assert again[1].source == r.MOVED_SOURCE and again[1].depth == pytest.approx(7.56, abs=1e-9)
    np.testing.assert_array_equal(again[1].tip, moved["zy (right)"])
    assert again[2].source == r.MOVED_SOURCE and again[2].depth == pytest.approx(7.5, abs=1e-9)
    np.testing.assert_allclose(again[2].bone, [0.03, -0.02, 0.0], atol=1e-15)


def test_the_pegs_csv_is_in_millimetres():
    r = core.reconstruction
    peg = r.Peg("zy (left)", "zy", 3, np.array([0.01, -0.0205, 0.03]), np.array([0, 0, 1.0]),
                7.5, 3.0, 7.5, "table")
    moved = r.Peg("g", "g", 4, np.array([0.0, 0.0, 0.0]), np.array([0, 1.0, 0]), 5.5, 1.0,
                  6.25, r.MOVED_SOURCE, np.array([0.0, 0.00625, 0.001]))
    np.testing.assert_allclose(peg.tip, [0.01, -0.0205, 0.0375], atol=1e-15)
    rows = list(csv.reader(io.StringIO(r.csv_text([peg, moved]))))
    assert rows[1] == ["zy (left)", "zygion", "7.5", "3", "7.50", "table", "10.00", "-20.50",
                       "30.00", "10.00", "-20.50", "37.50"]
    assert rows[2] == ["g", "glabella", "5.5", "1", "6.25", r.MOVED_SOURCE, "0.00", "0.00",
                       "0.00", "0.00", "6.25", "1.00"]


def test_distances_and_the_best_constant_offset_by_hand(tmp_path):
    r = core.reconstruction
    d = np.array([0.0, 1.0, 2.0, 2.5, 4.0, 6.0]) * MM
    s = r.distance_stats(d)
    assert s.median == pytest.approx(2.25 * MM, abs=1e-15) and s.count == 6
    assert s.within == 4 / 6  # 2.5 mm itself is within
    assert s.p90 == pytest.approx(5.0 * MM, abs=1e-15)
    assert s.text() == "median 2.25 mm, 67% within 2.5 mm, 90% 5.00 mm (6 vertices)"
    # the first (thinnest) offset that fits the most: 7.5 - 2.5 = 5.0, or 3.75 on the
    # quarter-millimetre steps, 0.5 near the bone
    assert r.best_constant_offset(np.array([5.0, 7.5, 20.0])) == (5.0, 2 / 3)
    assert r.best_constant_offset(np.array([5.0, 5.5, 6.25, 20.0])) == (3.75, 0.75)
    assert r.best_constant_offset(np.array([0.2, 0.5, 3.0])) == (0.5, 1.0)
    assert r.best_constant_offset(np.array([33.0, 33.5])) == (0.0, 0.0)  # beyond 30 mm
    path = tmp_path / "pegs.csv"
    peg = r.Peg("g", "g", 0, np.zeros(3), np.array([0, 0, 1.0]), 5.5, 1.0, 5.5, "table")
    r.write_csv(str(path), [peg])
    assert path.read_text(encoding="utf-8") == r.csv_text([peg])


def test_the_reconstruction_reports_its_steps_and_sums_itself_up(exo, table_run):
    r = core.reconstruction
    rec = table_run
    assert rec.summary().startswith(
        f"face from the skull: 16 pegs (0 moved), thickness {rec.field.min():.1f}-"
        f"{rec.field.max():.1f} mm; ")
    # clipped to the pegs' 3.0 (rhinion) to 12.5 mm (gonion); measured 3.002 at least
    assert 3.0 < rec.field.min() < 3.01 and rec.field.max() == 12.5
    assert rec.summary().endswith(f"{rec.adaptation.after.text()} from the offset surface")
    local, tris, sites = generic_face()
    seen = []
    step = r.reconstruct(exo, local, np.diag([0.01, 0.01, 0.01, 1.0]), tris, sites,
                         settings=core.adaptation.Settings(stiffness=(1.0,), iterations=1),
                         placed=rec.start)
    again = core.progress.run(step, seen.append)
    fractions = [p.fraction for p in seen]
    assert fractions[:2] == [0.0, 0.1] and fractions[2] == pytest.approx(0.2)
    assert fractions[-1] == pytest.approx(1.0) and fractions == sorted(fractions)
    np.testing.assert_array_equal(again.start, rec.start)
    with pytest.raises(core.errors.FaceTissueError, match="no landmark sites"):
        core.progress.run(r.reconstruct(exo, local, np.eye(4), tris, []))


def test_the_annotations_resolve():
    assert_annotations_resolve(core.reconstruction)


def test_the_thickness_field_smooths_by_1e_4_by_default():
    """Depths that no plane holds: the spline passes near, not through, the pegs, by how
    much it smooths (the default: 1e-4)."""
    r = core.reconstruction
    ex = sphere_exo()
    pick = np.array([5, 40, 77, 120, 150, 199, 230, 260])
    depths = np.array([5.0, 9.0, 6.5, 12.0, 3.0, 8.0, 11.0, 7.0])
    feet = ex.vertices[pick]
    field = r.thickness_field(ex, feet, depths)
    np.testing.assert_array_equal(field, r.thickness_field(ex, feet, depths, smoothing=1e-4))
    exact = r.thickness_field(ex, feet, depths, smoothing=0.0)
    np.testing.assert_allclose(exact[pick], np.clip(depths, 3.0, 12.0), atol=1e-9)
    assert 0 < np.abs(field[pick] - depths).max() < 0.1


def test_an_empty_bone_marks_no_hole():
    ex = plane_exo(bone=np.zeros((0, 3)))
    assert not ex.over_hole.any() and len(ex.over_hole) == 121


def test_the_limits_themselves_are_within():
    """A bone exactly 80 mm across is a skull; exo-surface exactly the hole distance from
    the bone is not over a hole."""
    r = core.reconstruction
    box = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    r.check_skull(box * [0.12, 0.1, 0.08])
    ex = plane_exo()
    bone = ex.vertices - [0.0, 0.0, r.HOLE_DISTANCE]
    assert not plane_exo(bone=bone).over_hole.any()
