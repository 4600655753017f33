"""Simulation speed: steady state, a 100-frame bake and the live preview, each against one
sparse factorisation of the same model's Hessian, measured in the same run.

    .venv/bin/python bench/bench_simulation.py [--face 3400] [--frames 100] [--small 468]

The tissue: the phantom's face (the front of its skin ellipsoid, --face vertices, so 3 x
--face mass-spring nodes) over its skull ellipsoid, 11-17 mm thick; four linear muscles
(cheeks and brows, left and right, 8 N, 15 degree zones) at full activation move the
skin up to about 5 mm. The peer: one SuperLU factorisation of the rest Hessian on the
free DOFs (what every solve starts from), and CHOLMOD of it where installed. Timed: the
steady state cold (the model built, its factorisation made) and warm (the factorisation
kept, another activation set), a --frames bake at 24 fps (backward Euler, one step a
frame, activations ramped over a second), and the live preview (2 Newton steps per
update, warm-started) on a --small vertex face (MediaPipe's size). Goals: steady state
<= 1 s, bake <= 30 s, preview >= 10 updates/s. Each time is the best of three runs.
"""

import argparse
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))
from timing import best_of  # noqa: E402


class Core:
    def __init__(self, ext):
        self.ext = ext

    def __getattr__(self, name):
        from devext import core

        return core(self.ext, name)


def model_of(core, face, force=8.0):
    import tissue_cases

    case = tissue_cases.ellipsoid_case(core, face)
    tissue = core.export.TissueModel(case.outer, case.inner, case.triangles)
    nearest = core.registration.bvh_nearest(case.exo_vertices, case.exo_triangles)
    xz = case.outer[:, [0, 2]] * 1000

    def vertex(x, z):
        return int(np.argmin(np.linalg.norm(xz - np.array([x, z]), axis=1)))

    def simulation(ms=None, like=None):
        ms = ms or core.mass_spring.build(tissue)
        muscles = []
        for side in (1, -1):
            for name, head, tail in (("cheek", (50, 10), (25, -30)),
                                     ("brow", (30, 75), (30, 45))):
                m = core.muscles.linear_muscle(
                    ms, f"{name}.{side}", vertex(side * head[0], head[1]),
                    vertex(side * tail[0], tail[1]), nearest, zone_angle=np.radians(15),
                    force=force)
                m.fall_off_end = 1.3 * m.length
                muscles.append(m)
        return ms, core.simulation.Simulation(ms, muscles, nearest, like=like)

    def rest(ms):
        """The model's skull pieces and rest factorisation, as placing a muscle makes them."""
        bone = core.simulation.Simulation(ms, [], nearest)
        bone.warm()
        return bone

    simulation.rest = rest
    return case, simulation


def main():
    from devext import load_extension

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--face", type=int, default=3400)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--small", type=int, default=468)
    args = parser.parse_args()
    core = Core(load_extension(register=False))
    sim_mod = core.simulation

    case, simulation = model_of(core, args.face)
    ms, sim = simulation()
    names = [m.name for m in sim.muscles.muscles]
    full = {k: 1.0 for k in names}
    half = {k: 0.5 if "cheek" in k else 0.8 for k in names}
    print(f"tissue: {ms.n:,} face vertices, {len(ms.positions):,} mass-spring nodes "
          f"({len(sim.free):,} free, {sim.dofs:,} DOFs), {len(ms.springs):,} springs, "
          f"{len(ms.wedges):,} prism layers")

    hessian = sim.hessian(sim.x0, np.zeros(len(names)))

    def factorise():
        """The peer: scipy's sparse direct factorisation (SuperLU) of the rest Hessian."""
        core.cholesky.factor_spd(hessian, "SUPERLU")

    def factorise_ours():
        sim.factorise(sim.x0, np.zeros(len(names)))

    def cold():
        _ms, fresh = simulation()
        return sim_mod.steady_state(fresh, full)

    def warm():
        return sim_mod.steady_state(sim, half)

    def first_on_a_warmed_model():
        _ms, fresh = simulation(ms, like=warmed)  # the muscles' simulation, made anew
        return sim_mod.steady_state(fresh, full)

    t_factor = best_of(factorise)
    t_ours = best_of(factorise_ours)
    t_chol = best_of(lambda: core.cholesky.factor_spd(hessian))
    method = core.cholesky.factor_spd(hessian).method
    last = {}
    t_cold = best_of(lambda: last.setdefault("cold", cold()))
    sim_mod.steady_state(sim, full)  # the factorisation kept from here on
    t_warm = best_of(lambda: last.__setitem__("warm", warm()))
    t_rest = best_of(lambda: last.__setitem__("rest", simulation.rest(ms)))
    warmed = last["rest"]
    t_first = best_of(first_on_a_warmed_model)
    solve = last["cold"]
    moved = np.linalg.norm(solve.skin - ms.positions[:ms.n], axis=1).max() * 1000
    print(f"  steady state: {solve.iterations} Newton steps, {solve.linear_iterations} CG, "
          f"largest skin move {moved:.1f} mm, "
          f"{int(sim_mod.inverted_prisms(ms, solve.positions).sum())} inverted")
    print(f"  peer: one SuperLU factorisation     {t_factor * 1000:8.1f} ms  1.00")
    print(f"  ours: the Hessian made and factored {t_ours * 1000:8.1f} ms  "
          f"{t_ours / t_factor:.2f}")
    print(f"  the same matrix by {method:8s}         {t_chol * 1000:8.1f} ms  "
          f"{t_chol / t_factor:.2f}  (the fill's and the adaptation's factoriser)")
    print(f"  steady state, cold (build, factor)  {t_cold * 1000:8.1f} ms  "
          f"{t_cold / t_factor:.2f}")
    print(f"  steady state, warm (factor kept)    {t_warm * 1000:8.1f} ms  "
          f"{t_warm / t_factor:.2f}")
    print(f"  the model warmed (a muscle placed)  {t_rest * 1000:8.1f} ms  "
          f"{t_rest / t_factor:.2f}")
    print(f"  then the first steady state         {t_first * 1000:8.1f} ms  "
          f"{t_first / t_factor:.2f}  (its simulation made anew, sharing the rest)")

    def bake():
        ramp = np.concatenate([np.linspace(0, 1, 24), np.ones(26), np.linspace(1, 0, 24),
                               np.zeros(26)])
        ramp = np.resize(ramp, args.frames)
        steps = 0
        for frame in sim_mod.animate(sim, lambda f: {k: float(ramp[f]) for k in names},
                                     range(args.frames), fps=24, substeps=1):
            steps += frame.solve.iterations
        last["steps"] = steps

    t_bake = best_of(bake, repeats=2)
    print(f"  bake, {args.frames} frames at 24 fps      {t_bake * 1000:8.1f} ms  "
          f"{t_bake / t_factor:.2f}  ({last['steps']} Newton steps)")

    _case, small_sim = model_of(core, args.small)
    _ms, small = small_sim()
    small_names = [m.name for m in small.muscles.muscles]
    preview = sim_mod.Preview(small, iterations=2)
    t0 = time.perf_counter()
    core.cholesky.factor_spd(small.hessian(small.x0, np.zeros(len(small_names))), "SUPERLU")
    t_small_factor = time.perf_counter() - t0
    preview.update({k: 0.0 for k in small_names})  # its factorisation, once
    levels = np.concatenate([np.linspace(0, 1, 11), np.linspace(1, 0, 11)])

    def drag():
        for level in levels:
            preview.update({k: float(level) for k in small_names})

    t_drag = best_of(drag) / len(levels)
    print(f"\npreview: {_ms.n:,} face vertices, {len(_ms.positions):,} nodes")
    print(f"  peer: one SuperLU factorisation     {t_small_factor * 1000:8.1f} ms  1.00")
    print(f"  preview update (slider step 0.1)    {t_drag * 1000:8.1f} ms  "
          f"{t_drag / t_small_factor:.2f}  ({1 / t_drag:.0f} updates/s)")


if __name__ == "__main__":
    main()
