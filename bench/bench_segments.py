"""Bone segments: the soft-tissue prediction of a chin advanced 6 mm, against one sparse
direct solve (scipy's SuperLU: assemble, factorise and solve) of the same model's
Hessian, measured in the same run.

    .venv/bin/python bench/bench_segments.py [--face 800]

The tissue: the phantom's face (the front of its skin ellipsoid, --face vertices) over
its skull ellipsoid, as bench_simulation.py. The segment: the face's vertices within
20 mm of its lowest point across and 25 mm above it (a chin). Timed: the prediction
cold (the model built), warm (the model kept), a rigid move of all the bone (10 degrees
and 5 mm: the exact answer is the rigidly moved rest, so it is checked too). Each time
is the best of three runs; the last column is each time over the peer's.
"""

import argparse
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from bench_simulation import Core, model_of  # noqa: E402
from timing import best_of  # noqa: E402

MM = 1e-3


def main():
    from devext import load_extension

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--face", type=int, default=800)
    args = parser.parse_args()
    core = Core(load_extension(register=False))
    seg = core.segments
    case, simulation = model_of(core, args.face)
    ms, _sim = simulation()
    sim = core.simulation.Simulation(ms, [], _sim.nearest)
    o = case.outer
    low = o[np.argmin(o[:, 2])]
    chin = seg.Segment("Chin", np.flatnonzero((np.abs(o[:, 0] - low[0]) < 0.02)
                                              & (o[:, 2] < low[2] + 0.025)), low)
    forward = np.array([0.0, -1.0, 0.0])  # the phantom faces -y
    advance = seg.Rigid(np.eye(3), forward * 6 * MM)
    print(f"tissue: {ms.n:,} face vertices, {len(ms.positions):,} nodes ({sim.dofs:,} DOFs); "
          f"chin segment {len(chin.vertices)} vertices")
    rhs = np.random.default_rng(0).normal(size=sim.dofs)
    # the peer: scipy's sparse direct solve (SuperLU) of the model's rest Hessian
    # (assemble, factorise, then solve)
    t_factor = best_of(lambda: core.cholesky.factor_spd(
        sim.hessian(sim.x0, np.zeros(0)), "SUPERLU").solve(rhs))
    last = {}

    def cold():
        fresh_ms, _s = simulation()
        fresh = core.simulation.Simulation(fresh_ms, [], _s.nearest)
        last["cold"] = seg.predict(fresh, [chin], [advance])

    t_cold = best_of(cold)
    t_warm = best_of(lambda: last.__setitem__("warm", seg.predict(sim, [chin], [advance])))
    p = last["warm"]
    v = int(np.argmin(np.linalg.norm(o - low, axis=1)))
    print(f"  chin +6 mm: {p.increments} increments, residual {p.residual:.2g} N "
          f"(tolerance {p.solve.tolerance:.2g}), converged {p.converged}; the chin's lowest "
          f"skin point {p.displacement[v] / MM:.2f} mm, {p.flips} flips, {p.inverted} inverted")
    everything = seg.Segment("all", np.arange(ms.n), o.mean(axis=0))
    turn = seg.Rigid.about(o.mean(axis=0), (0.3, 1.0, 0.2), np.radians(10), (5 * MM, 0, 0))
    t_rigid = best_of(lambda: last.__setitem__("rigid", seg.predict(sim, [everything], [turn])))
    err = np.linalg.norm(last["rigid"].skin - turn.apply(o), axis=1).max()
    print(f"  rigid 10 deg + 5 mm: off rigid {err / MM:.2g} mm")
    print(f"  peer: one sparse direct solve       {t_factor * 1000:8.1f} ms  1.00")
    for label, t in (("prediction, cold (model built)", t_cold),
                     ("prediction, warm (model kept)", t_warm),
                     ("rigid move of all the bone", t_rigid)):
        print(f"  {label:<34} {t * 1000:8.1f} ms  {t / t_factor:.2f}")


if __name__ == "__main__":
    main()
