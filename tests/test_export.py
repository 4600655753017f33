"""Step 5: every format read back by an independent reader, wedges positive in each
format's own node order, the mass-spring model at rest and stable, bad input."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import ROOT, core, ft
from shapes import box_wall, ridge_face

pytestmark = pytest.mark.bpy
FORMATS = (".vtu", ".msh", ".inp", ".feb", ".json", ".csv")


def md():
    return __import__(f"{ft.__name__}.scene.meshes", fromlist=["x"])


def attribute(me, name, dtype=np.float32):
    out = np.empty(len(me.attributes[name].data), dtype)
    me.attributes[name].data.foreach_get("value", out)
    return out


@pytest.fixture
def tissue_scene(bpy_scene):
    """A ridge face over a box, built and fixed: a tissue with no inverted prism."""
    bpy = bpy_scene
    verts, tris = ridge_face(slope=0.3, nx=21, ny=11)
    for name, (v, t) in (("Face", (verts, tris)), ("Wall", box_wall())):
        obj = bpy.data.objects.new(name, md().mesh_from_arrays(name, v, t))
        bpy.context.scene.collection.objects.link(obj)
    s = bpy.context.scene.facetissue
    s.face, s.exo_surface = bpy.data.objects["Face"], bpy.data.objects["Wall"]
    assert bpy.ops.facetissue.build_tissue() == {'FINISHED'}
    assert bpy.ops.facetissue.fix_inverted(method='LOCAL') == {'FINISHED'}
    assert not attribute(s.tissue.data, "prism_inverted", bool).any()
    co = md().mesh_vertices(s.tissue.data).astype(np.float64)
    n = len(verts)
    wedges = np.concatenate([tris + n, tris], axis=1)
    return bpy, co, wedges


def export(bpy, path, **kw):
    return bpy.ops.facetissue.export_tissue(filepath=str(path), **kw)


def positive(points, wedges):
    return (core.export.wedge_volumes(points, wedges) > 0).all()


def vtk_wedge_checks(vtk, path):
    """What current VTK says of a .vtu's wedges: their point ids, vtkCellValidator's
    states, vtkCellSizeFilter's and vtkMeshQuality's volumes."""
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(path))
    reader.Update()
    grid = reader.GetOutput()
    assert all(grid.GetCellType(k) == vtk.VTK_WEDGE for k in range(grid.GetNumberOfCells()))
    ids = np.array([[grid.GetCell(k).GetPointId(i) for i in range(6)]
                    for k in range(grid.GetNumberOfCells())])
    validator = vtk.vtkCellValidator()
    validator.SetInputData(grid)
    validator.Update()
    states = vtk_to_numpy(validator.GetOutput().GetCellData().GetArray("ValidityState"))
    size = vtk.vtkCellSizeFilter()
    size.SetInputData(grid)
    size.Update()
    volume = vtk_to_numpy(size.GetOutput().GetCellData().GetArray("Volume"))
    quality = vtk.vtkMeshQuality()
    quality.SetInputData(grid)
    quality.SetWedgeQualityMeasureToVolume()
    quality.Update()
    measured = vtk_to_numpy(quality.GetOutput().GetCellData().GetArray("Quality"))
    return grid, ids, states.astype(int), volume, measured


def test_vtu_read_by_meshio_and_vtk(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    path = tmp_path / "tissue.vtu"
    assert export(bpy, path) == {'FINISHED'}
    import meshio

    m = meshio.read(path)
    assert m.cells[0].type == "wedge"
    assert len(m.cells[0].data) == len(wedges)
    np.testing.assert_allclose(m.points, co, atol=1e-6)
    assert set(m.point_data) >= {"thickness", "layer"}
    vtk = pytest.importorskip("vtk", reason="VTK is not installed here (make test has it)")
    major, minor = vtk.vtkVersion.GetVTKMajorVersion(), vtk.vtkVersion.GetVTKMinorVersion()
    assert (major, minor) >= (9, 6), "test with the current VTK wheel (9.6 changed vtkWedge)"
    grid, ids, states, volume, measured = vtk_wedge_checks(vtk, path)
    assert grid.GetNumberOfPoints() == len(co) and grid.GetNumberOfCells() == len(wedges)
    # The file holds our order (inner triangle first, its normal toward the skin's), the
    # order VTK 9.6+ calls positive, as Gmsh, Abaqus and FEBio do.
    np.testing.assert_array_equal(ids, wedges)
    status = vtk.vtkCellStatus  # VTK 9.6 moved the states out of vtkCellValidator
    wrong = int(status.FacesAreOrientedIncorrectly) | int(status.WrongNumberOfPoints) | \
        int(status.IntersectingEdges)
    print(f"VTK {vtk.vtkVersion.GetVTKVersion()}: vtkCellValidator "
          f"{np.count_nonzero(states == 0)} of {len(states)} wedges valid, "
          f"{np.count_nonzero(states & int(status.Nonconvex))} called non-convex; "
          f"vtkCellSizeFilter volumes {volume.min():.3e}..{volume.max():.3e} m^3, "
          f"vtkMeshQuality {measured.min():.3e}..")
    assert not (states & wrong).any(), "vtkCellValidator finds wedges oriented wrongly"
    assert (volume > 0).all() and (measured > 0).all()
    # The old order, for VTK 9.5 and older: every wedge reversed, negative in current VTK.
    legacy = tmp_path / "legacy.vtu"
    assert export(bpy, legacy, legacy_vtk=True) == {'FINISHED'}
    _g, ids, states, volume, measured = vtk_wedge_checks(vtk, legacy)
    np.testing.assert_array_equal(ids, wedges[:, [0, 2, 1, 3, 5, 4]])
    assert (volume < 0).all() and (measured < 0).all()
    assert (states & int(status.FacesAreOrientedIncorrectly)).all()


def test_gmsh_and_abaqus_read_back(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    import meshio

    for ext in (".msh", ".inp"):
        path = tmp_path / f"tissue{ext}"
        assert export(bpy, path) == {'FINISHED'}
        m = meshio.read(path)
        cells = [c for c in m.cells if c.type == "wedge"]
        assert len(cells) == 1, ext
        np.testing.assert_array_equal(cells[0].data, wedges)
        assert len(m.points) == len(co) and positive(m.points, cells[0].data), ext
    text = (tmp_path / "tissue.msh").read_text()
    assert text.startswith("$MeshFormat\n4.1 0 8")
    inp = (tmp_path / "tissue.inp").read_text().upper()
    assert "TYPE=C3D6" in inp and "NSET=SKIN" in inp and "NSET=BONE" in inp


def test_febio_model(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    path = tmp_path / "tissue.feb"
    assert export(bpy, path) == {'FINISHED'}
    root = ET.parse(path).getroot()
    assert root.tag == "febio_spec" and root.get("version") == "4.0"
    nodes = root.find("Mesh/Nodes")
    points = np.array([[float(x) for x in node.text.split(",")] for node in nodes])
    assert [int(node.get("id")) for node in nodes] == list(range(1, len(co) + 1))
    np.testing.assert_allclose(points, co, atol=1e-7)
    elements = root.find("Mesh/Elements")
    assert elements.get("type") == "penta6"
    conn = np.array([[int(x) for x in e.text.split(",")] for e in elements]) - 1
    np.testing.assert_array_equal(conn, wedges)
    assert positive(points, conn)  # penta6: nodes 1-3 a triangle facing nodes 4-6
    material = root.find("Material/material")
    assert material.get("type") == "neo-Hookean" and float(material.find("E").text) > 0
    bone = root.find("Mesh/NodeSet[@name='Bone']")
    n = len(co) // 2
    assert [int(x) for x in bone.text.split(",")] == list(range(n + 1, 2 * n + 1))
    bc = root.find("Boundary/bc")
    assert bc.get("node_set") == "Bone" and bc.get("type") == "zero displacement"
    assert root.find("MeshDomains/SolidDomain").get("mat") == material.get("name")
    assert int(root.find("Control/time_steps").text) > 0


def simulate(doc, steps, kick, rng):
    x = np.array([nd["position"] for nd in doc["nodes"]])
    m = np.array([nd["mass"] for nd in doc["nodes"]])
    fixed = np.array([nd["fixed"] for nd in doc["nodes"]])
    ij = np.array([sp["nodes"] for sp in doc["springs"]])
    rest = np.array([sp["rest_length"] for sp in doc["springs"]])
    k = np.array([sp["stiffness"] for sp in doc["springs"]])
    dt, c = doc["time_step"], doc["damping"]
    x0 = x.copy()

    def forces(x):
        d = x[ij[:, 1]] - x[ij[:, 0]]
        length = np.linalg.norm(d, axis=1)
        f = (k * (length - rest) / length)[:, None] * d
        out = np.zeros_like(x)
        for a in range(3):
            out[:, a] += np.bincount(ij[:, 0], f[:, a], len(x))
            out[:, a] -= np.bincount(ij[:, 1], f[:, a], len(x))
        return out

    def energy(x, v):
        length = np.linalg.norm(x[ij[:, 1]] - x[ij[:, 0]], axis=1)
        return 0.5 * np.sum(k * (length - rest) ** 2) + 0.5 * np.sum(m[:, None] * v * v)

    rest_force = forces(x)
    x[~fixed] += rng.normal(size=(int((~fixed).sum()), 3)) * kick / np.sqrt(3)
    v = np.zeros_like(x)
    largest, energies = [], [energy(x, v)]
    for _ in range(steps):
        v += dt * (forces(x) - c * v) / m[:, None]
        v[fixed] = 0.0
        x += dt * v
        largest.append(np.abs(x - x0).max())
        energies.append(energy(x, v))
    return rest_force, np.array(largest), np.array(energies), x, x0, fixed


def test_mass_spring_at_rest_and_stable(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    path = tmp_path / "tissue.json"
    assert export(bpy, path) == {'FINISHED'}
    doc = json.loads(path.read_text())
    n = len(co) // 2
    layers = [nd["layer"] for nd in doc["nodes"]]
    assert layers.count("skin") == layers.count("fascia") == layers.count("bone") == n
    assert all(nd["fixed"] == (nd["layer"] == "bone") for nd in doc["nodes"])
    assert {sp["kind"] for sp in doc["springs"]} == {"epidermis", "dermal-fatty", "fascia",
                                                      "muscle"}
    x = np.array([nd["position"] for nd in doc["nodes"]])
    ij = np.array([sp["nodes"] for sp in doc["springs"]])
    rest = np.array([sp["rest_length"] for sp in doc["springs"]])
    np.testing.assert_allclose(np.linalg.norm(x[ij[:, 0]] - x[ij[:, 1]], axis=1), rest,
                               rtol=1e-9)
    total = sum(nd["mass"] for nd in doc["nodes"] if nd["layer"] != "bone")
    assert 0 < total < 1.0  # kg: a 40 x 80 mm patch of tissue 20-30 mm thick
    rng = np.random.default_rng(5)
    rest_force, largest, energies, x_end, x0, fixed = simulate(doc, 1000, 0.001, rng)
    assert np.abs(rest_force).max() < 1e-9  # zero net force as exported
    print(f"mass-spring: dt {doc['time_step']:.2e} s, c {doc['damping']:.2e} N s/m; largest "
          f"displacement {largest[0] * 1000:.2f} mm at the start, {largest.max() * 1000:.2f}"
          f" mm at most, {largest[-1] * 1000:.2f} mm after 1000 steps; energy "
          f"{energies[0]:.2e} J -> at most {energies.max():.2e} -> {energies[-1]:.2e}")
    # Bounded: the kick's energy is never exceeded (damping only takes energy away), so no
    # node can run off; the largest displacement stays within a few kicks.
    assert np.isfinite(energies).all() and energies.max() <= 1.05 * energies[0]
    assert energies[-1] < energies[0] and largest.max() < 0.01
    np.testing.assert_array_equal(x_end[fixed], x0[fixed])


def test_mass_spring_file_follows_its_schema(tissue_scene, tmp_path):
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is not installed here "
                                     "(make test has it; the physics above runs without)")
    bpy, _co, _wedges = tissue_scene
    path = tmp_path / "tissue.json"
    assert export(bpy, path) == {'FINISHED'}
    schema = json.loads((ROOT / "docs" / "mass_spring.schema.json").read_text())
    jsonschema.validate(json.loads(path.read_text()), schema)


def test_csv_and_hand_edits_are_exported(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    s = bpy.context.scene.facetissue
    me = s.tissue.data
    n = len(co) // 2
    moved = co.copy()
    moved[n + 5, 2] += 0.001  # a hand fix: one inner point raised by 1 mm
    me.vertices.foreach_set("co", moved.astype(np.float32).ravel())
    me.update()
    path = tmp_path / "tissue.csv"
    assert export(bpy, path) == {'FINISHED'}
    rows = path.read_text().splitlines()
    assert rows[0] == "vertex,x,y,z,thickness_mm,reason" and len(rows) == n + 1
    thickness = float(rows[6].split(",")[4])
    assert thickness == pytest.approx(np.linalg.norm(moved[5] - moved[n + 5]) * 1000, abs=1e-3)


def test_bad_input_leaves_no_file(tissue_scene, tmp_path):
    bpy, co, wedges = tissue_scene
    s = bpy.context.scene.facetissue
    with pytest.raises(RuntimeError, match="unknown extension"):
        export(bpy, tmp_path / "tissue.stl")
    with pytest.raises(RuntimeError, match="does not exist"):
        export(bpy, tmp_path / "missing" / "tissue.vtu")
    # A file where the folder should be: no one can write there, root neither (as CI runs).
    (tmp_path / "afile").write_text("not a folder")
    with pytest.raises(RuntimeError, match="cannot write .*afile is a file, not a folder"):
        export(bpy, tmp_path / "afile" / "tissue.vtu")
    (tmp_path / "afile").unlink()
    # Inverted prisms: refused with their count, unless allowed.
    me = s.tissue.data
    n = len(co) // 2
    broken = co.copy()
    broken[n + 60, 0] += 0.02
    me.vertices.foreach_set("co", broken.astype(np.float32).ravel())
    me.update()
    with pytest.raises(RuntimeError, match=r"\d+ inverted prisms"):
        export(bpy, tmp_path / "tissue.vtu")
    assert export(bpy, tmp_path / "tissue.vtu", allow_inverted=True) == {'FINISHED'}
    # A failing writer leaves neither a partial file nor its temporary.
    target = tmp_path / "tissue.json"
    target.write_text("the previous export")
    ex = core.export

    def failing(tmp):
        with open(tmp, "w") as fh:
            fh.write("half")
        raise OSError(28, "No space left on device")

    with pytest.raises(core.errors.FaceTissueError, match="No space left"):
        ex.atomic_write(str(target), failing)
    assert target.read_text() == "the previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tissue.json", "tissue.vtu"]
    s.tissue = None
    assert not bpy.ops.facetissue.export_tissue.poll()
    with pytest.raises(RuntimeError, match="Build the tissue first"):
        bpy.ops.facetissue.export_tissue('EXEC_DEFAULT', filepath=str(tmp_path / "x.vtu"))
    assert not (tmp_path / "x.vtu").exists()


# -- small models, exact figures (no scene) ------------------------------------------------------

def one_prism(height=0.01, reason=None):
    """One face triangle (legs 3 and 4 mm) at z = height above its inner triangle at z = 0."""
    inner = np.array([[0.0, 0.0, 0.0], [0.003, 0.0, 0.0], [0.0, 0.004, 0.0]])
    return core.export.TissueModel(inner + [0.0, 0.0, height], inner, np.array([[0, 1, 2]]),
                                   reason=reason)


def test_wedge_volumes_are_exact_under_affine_maps():
    """The unit right wedge has volume 1/2; any affine image of it det(A) / 2, its quads
    staying planar: the five faces close it whatever the map."""
    ex = core.export
    unit = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1]])
    wedge = np.arange(6)[None, :]
    assert ex.wedge_volumes(unit, wedge) == pytest.approx([0.5], abs=1e-15)
    rng = np.random.default_rng(3)
    for _ in range(4):
        a = rng.normal(size=(3, 3))
        if np.linalg.det(a) < 0:
            a[:, 0] *= -1
        points = unit @ a.T + rng.normal(size=3)
        np.testing.assert_allclose(ex.wedge_volumes(points, wedge), [np.linalg.det(a) / 2],
                                   rtol=1e-12)
    # a sheared wedge (the top triangle slid aside): area times height
    model = one_prism(0.01)
    sheared = model.points + np.r_[np.zeros((3, 3)), np.tile([0.002, -0.001, 0.0], (3, 1))]
    skin_first = np.concatenate([model.triangles, model.triangles + 3], axis=1)
    np.testing.assert_allclose(ex.wedge_volumes(model.points, model.wedges), [6e-6 * 0.01],
                               rtol=1e-12)
    np.testing.assert_allclose(ex.wedge_volumes(sheared, model.wedges), [6e-6 * 0.01],
                               rtol=1e-12)
    np.testing.assert_allclose(ex.wedge_volumes(sheared, skin_first), [-6e-6 * 0.01],
                               rtol=1e-12)
    # two wedges at once, each its own
    two = np.concatenate([unit, unit * [2.0, 1.0, 3.0] + 5.0])
    np.testing.assert_allclose(ex.wedge_volumes(two, np.array([range(6), range(6, 12)])),
                               [0.5, 3.0], rtol=1e-12)


def test_a_model_knows_its_nodes_and_layers():
    ex = core.export
    model = one_prism(0.01)
    assert model.n == 3
    np.testing.assert_allclose(model.thickness, 0.01, rtol=1e-12)
    np.testing.assert_array_equal(model.wedges, [[3, 4, 5, 0, 1, 2]])
    np.testing.assert_array_equal(model.points[:3], model.outer)
    np.testing.assert_array_equal(model.points[3:], model.inner)
    np.testing.assert_array_equal(model.layer, [ex.SKIN] * 3 + [ex.BONE] * 3)
    assert ex.VTU_SWAP == [0, 2, 1, 3, 5, 4]


def test_export_summaries_and_small_files(tmp_path):
    ex = core.export
    model = one_prism(0.01, reason=np.array([0, 11, 5]))
    assert ex.export(str(tmp_path / "a.vtu"), model) == "a.vtu: 6 nodes, 1 wedges"
    assert ex.export(str(tmp_path / "a.msh"), model) == "a.msh: 6 nodes, 1 wedges"
    assert ex.export(str(tmp_path / "a.inp"), model) == "a.inp: 6 nodes, 1 wedges"
    assert ex.export(str(tmp_path / "A.FEB"), model) == "A.FEB: 6 nodes, 1 penta6, bone fixed"
    assert ex.export(str(tmp_path / "a.csv"), model) == "a.csv: 3 vertices"
    text = ex.export(str(tmp_path / "a.json"), model)
    assert text.startswith("a.json: 9 masses, ") and " prism layers, time step " in text
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["format"] == "facetissue-mass-spring" and doc["version"] == 1
    rows = (tmp_path / "a.csv").read_text().splitlines()
    assert rows[1:] == ["0,0.000000,0.000000,0.010000,10.0000,0",
                        "1,0.003000,0.000000,0.010000,10.0000,11",
                        "2,0.000000,0.004000,0.010000,10.0000,5"]
    ex.export(str(tmp_path / "b.csv"), one_prism(0.0125))  # no reasons known: -1
    assert (tmp_path / "b.csv").read_text().splitlines()[2] == \
        "1,0.003000,0.000000,0.012500,12.5000,-1"
    import meshio

    inp = meshio.read(tmp_path / "a.inp")
    np.testing.assert_array_equal(inp.point_sets["SKIN"], [0, 1, 2])
    np.testing.assert_array_equal(inp.point_sets["BONE"], [3, 4, 5])
    vtu = meshio.read(tmp_path / "a.vtu")
    np.testing.assert_allclose(vtu.point_data["thickness"], 0.01, rtol=1e-12)
    np.testing.assert_array_equal(vtu.point_data["layer"], [ex.SKIN] * 3 + [ex.BONE] * 3)
    with pytest.raises(core.errors.FaceTissueError, match=r"unknown extension '\(none\)'"):
        ex.export(str(tmp_path / "noext"), model)
    with pytest.raises(core.errors.FaceTissueError, match=r"unknown extension '\.stl'"):
        ex.export(str(tmp_path / "a.stl"), model)


def test_febio_file_declares_its_encoding_material_and_node_sets(tmp_path):
    """Chabanas, Luboz and Payan 2003's soft tissue: E = 15 kPa; v = 0.45."""
    ex = core.export
    path = tmp_path / "a.feb"
    ex.export(str(path), one_prism(0.01))
    assert path.read_bytes().startswith(b"<?xml version='1.0' encoding='ISO-8859-1'?>")
    root = ET.parse(path).getroot()
    material = root.find("Material/material")
    assert float(material.find("E").text) == 15000.0
    assert float(material.find("v").text) == 0.45
    assert float(material.find("density").text) == 1050.0
    assert root.find("Mesh/NodeSet[@name='Skin']").text == "1,2,3"
    assert root.find("Mesh/NodeSet[@name='Bone']").text == "4,5,6"
    assert [e.text for e in root.find("Mesh/Elements")] == ["4,5,6,1,2,3"]
    assert root.find("Mesh/Nodes")[1].text == "0.003,0,0.01"


def test_nothing_to_export_or_inverted_is_refused():
    ex = core.export
    model = one_prism(0.01)
    ex.check_exportable(model, np.zeros(1, bool), False)
    ex.check_exportable(model, np.ones(1, bool), True)
    with pytest.raises(core.errors.FaceTissueError, match="^1 inverted prisms"):
        ex.check_exportable(model, np.ones(1, bool), False)
    empty = ex.TissueModel(model.outer, model.inner, np.zeros((0, 3), np.int64))
    with pytest.raises(core.errors.FaceTissueError, match="no prisms to export"):
        ex.check_exportable(empty, np.zeros(0, bool), False)
