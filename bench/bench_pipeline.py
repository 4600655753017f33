"""The whole CLI pipeline, step by step, each step against the peer it has, in one run.

    make bench                       (installs vtk, a benchmark-only dependency)
    .venv/bin/python bench/bench_pipeline.py [--case siemens|synthetic ...]

Cases: the Siemens head phantom series (512x512x209, from ../shared/data), the
synthetic phantom sampled to the same size (written as DICOM) and, with ``--case headsq``,
VTK's real head at a quarter of its resolution (tests/data), each with MediaPipe's
canonical face adapted onto the CT skin, T_max 30 mm, the LOCAL fix: what
``blender -b --command facetissue run --ct CT --face FACE --out OUT.blend
--max-thickness 0.03`` does, here through ``run_pipeline`` in the bpy module, in a fresh
process. Each step's seconds come from the pipeline's own clock.

Peers, measured in the same run on the same data:
- the CT import against VTK (vtkFlyingEdges3D + vtkCleanPolyData + vtkQuadricDecimation at
  both thresholds, the volume given in memory: its read is not counted, which favours VTK);
- our decimation against VTK's quadric decimation (clean included), on the same surfaces;
- the tissue's rays against a bare Python loop of BVHTree.ray_cast over the same rays on a
  tree built beforehand;
- the first steady state of an expression (the model built, factorised, solved) against
  one sparse direct solve (SuperLU factorisation and solve) of the model's rest Hessian;
- LOCAL on the tissue rebuilt with the 30 mm cap against the report's SCALE fix of it, and
  against itself with its second start run after the first in one process.
Goals (issue 21): the whole pipeline <= 20 s, the import <= 0.15x VTK, LOCAL <= 3 s, the
10k-node steady state <= 0.5 s cold. Timed assertions stay out of the tests; this prints.
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "bench"))
from timing import best_of  # noqa: E402

SIEMENS = ROOT.parent / "shared" / "data" / "ct-phantom-siemens-dicom" / "dicom"
MEDIAPIPE = (ROOT.parent / "shared" / "data" / "face-mediapipe-canonical"
             / "canonical_face_model.obj")
HEADSQ = ROOT / "tests" / "data" / "headsq_quarter_raw.nrrd"  # a real head, tiny
SHAPE = (209, 512, 512)  # the Siemens series' slices, rows, columns


def synthetic(folder: pathlib.Path) -> str:
    """The analytic phantom sampled on the Siemens series' grid size."""
    from devext import core, load_extension

    ext = load_extension(register=False)
    ph = core(ext, "phantom")
    run = core(ext, "progress").run
    box = ph.HeadPhantom()
    extent = np.array(box.upper) - np.array(box.lower)
    spacing = tuple(float(e / n) for e, n in zip(extent, SHAPE))
    vol = run(ph.HeadPhantom(spacing=spacing).volume())
    run(ph.write_dicom_series(vol, str(folder), series_description="synthetic"))
    return str(folder)


def ours(ct: str, out: str) -> dict:
    """The pipeline as the CLI runs it, in this (fresh) process."""
    from devext import load_extension

    ext = load_extension()
    pipeline = __import__(f"{ext.__name__}.operators.pipeline", fromlist=["x"])
    t = time.perf_counter()
    r = pipeline.run_pipeline(ct, str(MEDIAPIPE), out, max_thickness=0.03)
    r["wall_seconds"] = time.perf_counter() - t
    return r


def rays(blend: str) -> dict:
    """The tissue's rays against the bare ray_cast loop, on the pipeline's own face."""
    from devext import core, load_extension

    ext = load_extension()
    import bpy
    from mathutils.bvhtree import BVHTree

    bpy.ops.wm.open_mainfile(filepath=blend)
    md = __import__(f"{ext.__name__}.scene.meshes", fromlist=["x"])
    s = bpy.context.scene.facetissue
    tis = core(ext, "prisms")
    fv, ft = md.world_vertices(s.face), md.mesh_triangles(s.face.data)
    wv, wt = md.world_vertices(s.exo_surface), md.mesh_triangles(s.exo_surface.data)
    t = time.perf_counter()
    bvh = BVHTree.FromPolygons(wv.tolist(), wt.tolist())
    t_tree = time.perf_counter() - t
    seed = tis.seed_surface(fv, ft)
    origins, directions = seed.vertices.tolist(), (-seed.normals).tolist()

    def floor():
        ray_cast = bvh.ray_cast
        for o, d in zip(origins, directions):
            ray_cast(o, d)

    return {"rays": len(origins), "exo_triangles": len(wt), "tree": t_tree,
            "floor": best_of(floor), "ours": best_of(lambda: tis.cast_rays(seed, bvh))}


def steady(blend: str) -> dict:
    """The first expression on the pipeline's tissue against one sparse direct solve."""
    from devext import load_extension

    ext = load_extension()
    import bpy
    import scipy.sparse.linalg as sla

    bpy.ops.wm.open_mainfile(filepath=blend)
    assert bpy.ops.facetissue.add_muscle_template() == {'FINISHED'}
    cache = __import__(f"{ext.__name__}.operators.motion_model", fromlist=["x"]).cache
    cache.clear()
    t = time.perf_counter()
    assert bpy.ops.facetissue.bake_expression(preset="smile") == {'FINISHED'}
    t_cold = time.perf_counter() - t
    sim = cache.simulation
    # the same expression again, the model kept: what the first costs more (an expression
    # of another preset takes another number of Newton steps: smile 31, browRaise 16)
    t = time.perf_counter()
    assert bpy.ops.facetissue.bake_expression(preset="smile") == {'FINISHED'}
    t_warm = time.perf_counter() - t
    hessian = sim.hessian(sim.x0, np.zeros(len(sim.muscles.muscles)))
    rhs = np.ones(hessian.shape[0])

    def direct():
        sla.splu(hessian.tocsc()).solve(rhs)

    return {"nodes": int(len(sim.ms.positions)), "dofs": int(hessian.shape[0]), "cold": t_cold,
            "warm": t_warm, "direct": best_of(direct)}


def local(blend: str) -> dict:
    """LOCAL on the pipeline's tissue rebuilt with the 30 mm cap: its second start beside
    the first (as the pipeline runs it) and after it in one process, against the
    report's SCALE fix of the same prisms."""
    from devext import core, load_extension

    ext = load_extension()
    import bpy

    bpy.ops.wm.open_mainfile(filepath=blend)
    assert bpy.ops.facetissue.build_tissue(max_thickness=0.03) == {'FINISHED'}
    ops = __import__(f"{ext.__name__}.operators.tissue_ops", fromlist=["x"])
    scene = __import__(f"{ext.__name__}.scene.tissue", fromlist=["x"])
    fixes = core(ext, "fixes")
    outer, inner, tris = scene.read_tissue(scene.tissue_object(bpy.context))
    wall, on_wall = ops.FACETISSUE_OT_fix_inverted._wall(bpy.context, inner)
    out = {"prisms": len(tris)}
    # once untimed: scipy's optimiser imported, caches warm, so the first timed run is
    # not charged for them
    fixes.fix_locally(outer, inner, tris, wall, on_wall, parallel=False)
    for name, run in (("beside", lambda: fixes.fix_locally(outer, inner, tris, wall, on_wall)),
                      ("serial", lambda: fixes.fix_locally(outer, inner, tris, wall, on_wall,
                                                           parallel=False)),
                      ("scale", lambda: fixes.fix_by_scaling(outer, inner, tris))):
        t = time.perf_counter()
        fix = run()
        out[name] = time.perf_counter() - t
        out[name + "_summary"] = fix.summary
    return out


def _child(flag: str, *args: str) -> dict:
    run = subprocess.run([sys.executable, __file__, flag, *args], check=True,
                         capture_output=True, text=True, env={**os.environ})
    # Blender prints its own lines too; ours is the one marked
    return json.loads([line for line in run.stdout.splitlines()
                       if line.startswith("BENCH ")][-1][len("BENCH "):])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", action="append", choices=["siemens", "synthetic", "headsq"])
    for hidden in ("--ours", "--rays", "--steady", "--local"):
        parser.add_argument(hidden, nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    for flag, fn in (("ours", ours), ("rays", rays), ("steady", steady), ("local", local)):
        if getattr(args, flag):
            print("BENCH " + json.dumps(fn(*getattr(args, flag)), default=str), flush=True)
            return
    if not MEDIAPIPE.exists():
        print(f"bench_pipeline: needs {MEDIAPIPE}; skipped")
        return
    import bench_ct_import as ct_bench

    with tempfile.TemporaryDirectory(prefix="facetissue-bench-") as tmp:
        tmp = pathlib.Path(tmp)
        for name in args.case or ["siemens", "synthetic"]:
            if name == "siemens" and not SIEMENS.is_dir():
                print(f"siemens: skipped, {SIEMENS} is not there")
                continue
            ct = str(SIEMENS) if name == "siemens" else str(HEADSQ) if name == "headsq" \
                else synthetic(tmp / name)
            blend = str(tmp / f"{name}.blend")
            mine = _child("--ours", ct, blend)
            st, vol = ct_bench.stages(ct, repeats=1)
            vtk_ = ct_bench.peer(vol, repeats=1)
            ray = _child("--rays", blend)
            solve = _child("--steady", blend)
            steps = mine.get("steps", {})
            print(f"\n{name}: {'x'.join(str(n) for n in vol.shape[::-1])} voxels; "
                  f"the whole pipeline {mine['wall_seconds']:.1f} s (goal <= 20 s)")
            for step, seconds in steps.items():
                print(f"  {step:44s} {seconds:6.2f} s")
            t_import = steps.get("CT import", np.nan)
            print(f"  import against VTK (read not counted)        {t_import:6.2f} / "
                  f"{vtk_['total']:.2f} s  ratio {t_import / vtk_['total']:.2f} (goal <= 0.15)")
            print(f"  decimation against VTK's quadric             {st['decimation']:6.2f} / "
                  f"{vtk_['clean_and_decimate']:.2f} s  ratio "
                  f"{st['decimation'] / vtk_['clean_and_decimate']:.2f}")
            print(f"  iso-surface against flying edges             {st['iso_surface']:6.2f} / "
                  f"{vtk_['flying_edges']:.2f} s  ratio "
                  f"{st['iso_surface'] / vtk_['flying_edges']:.2f}")
            print(f"  {ray['rays']} rays against a bare ray_cast loop       "
                  f"{ray['ours'] * 1000:6.1f} / {ray['floor'] * 1000:.1f} ms  ratio "
                  f"{ray['ours'] / ray['floor']:.2f} (the tree on {ray['exo_triangles']:,} "
                  f"triangles: {ray['tree']:.2f} s)")
            print(f"  first steady state ({solve['nodes']:,} nodes) against a direct solve "
                  f"{solve['cold']:6.2f} / {solve['direct']:.2f} s  ratio "
                  f"{solve['cold'] / solve['direct']:.2f} (goal <= 0.5 s; the same "
                  f"expression again {solve['warm']:.2f} s)")
            print(f"  LOCAL on the tissue (30 mm cap)              "
                  f"{steps.get('LOCAL fix', np.nan):6.2f} s (goal <= 3 s)")
            print(f"  {mine['fix']}")
            fix = _child("--local", blend)
            print(f"  LOCAL rebuilt, against SCALE ({fix['prisms']} prisms)      "
                  f"{fix['beside']:6.2f} / {fix['scale']:.3f} s  ratio "
                  f"{fix['beside'] / fix['scale']:.0f}; its second start after the first, "
                  f"in one process: {fix['serial']:.2f} s (ratio "
                  f"{fix['beside'] / fix['serial']:.2f})")
            print(f"  LOCAL: {fix['beside_summary']}")
            print(f"  SCALE: {fix['scale_summary']}")


if __name__ == "__main__":
    main()
