"""The tables of docs/performance.md, "Stop rules" and "Time step, precision, skin", on
which the campaign files' stop settings rest: what the stop rule, dt_factor, dtype and
skin cost in accuracy, and what they save.

    python studies/speed_vs_error.py --n 500 --max-steps 300000 --part stop
    python studies/speed_vs_error.py --part numerics
    python studies/speed_vs_error.py [--n 500] [--max-steps 400000] [--part stop|numerics|all]

Part "stop": one long run per reference scene, sampled every 1000 steps (e, Z, Z+, Z-,
beta+, beta-, KE/E_el with and without spin energy).  Every stop rule is then evaluated on
that same trajectory (a stop rule does not change the trajectory before it fires): where
it would have stopped, and the error of each measure there against the end of the run.

Part "numerics": one scene run for a fixed number of steps with each dt_factor, dtype and
skin; the final measures against the reference settings, and the wall time.  A second
seed of the reference settings shows the sample-to-sample scatter: differences below it
are chaos, not numerical error.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxcompact import measure
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction, stationary

SCENES = [(0.002, 1.0, 500.0), (10.0, 0.1, 1e4), (1.0, 0.1, 1e4), (0.002, 0.1, 1e4)]
MEASURES = ("void_ratio", "Z", "Z_plus", "Z_minus", "beta_plus", "beta_minus")


def sample(sim: Compaction) -> dict:
    contacts = sim.pair_contacts()
    n = sim.scene.n_particles
    coord = measure.coordination(contacts["f_n"], n)
    fc = float(sim.params.fc)
    bp, bm = measure.force_tail_exponents(contacts["f_n"] / fc) if fc > 0 else (np.nan,) * 2
    walls = np.asarray(sim.state.walls)
    s = sim.state
    elastic = float(s.elastic)
    return {"step": int(s.step), "void_ratio": measure.void_ratio(walls[3:] - walls[:3], n),
            "Z": coord["Z"], "Z_plus": coord["Z_plus"], "Z_minus": coord["Z_minus"],
            "beta_plus": bp, "beta_minus": bm,
            "ratio": float(s.kinetic) / elastic if elastic > 0 else np.inf,
            "ratio_trans": (float(s.kinetic) - float(s.rotational)) / elastic
            if elastic > 0 else np.inf}


def trajectory(scene: Scene, every: int):
    sim = Compaction(scene)
    samples = [sample(sim)]
    started = time.perf_counter()
    while samples[-1]["step"] < scene.max_steps and not sim.converged():
        sim.advance_steps(every)
        samples.append(sample(sim))
    return samples, time.perf_counter() - started


def first(samples, rule):
    for k in range(len(samples)):
        if rule(samples[: k + 1]):
            return k
    return None


def stop_part(n: int, max_steps: int) -> None:
    rules = {"ratio 2e-7 (reference)": lambda ss: ss[-1]["ratio"] < 2e-7}
    for r in (1e-6, 1e-5, 1e-4):
        rules[f"ratio {r:g}"] = lambda ss, r=r: ss[-1]["ratio"] < r
    rules["ratio 2e-7 no spin"] = lambda ss: ss[-1]["ratio_trans"] < 2e-7
    for window in (10_000, 20_000, 50_000):
        for tol in (1e-3, 1e-4):
            rules[f"stationary {window // 1000}k {tol:g}"] = (
                lambda ss, w=window, t=tol: stationary(ss, w, t))
    for sigma_c, p, sigma_e in SCENES:
        scene = Scene.from_dict(dict(n_particles=n, sigma_c_mpa=sigma_c, pressure_mpa=p,
                                     sigma_e_mpa=sigma_e, seed=1, max_steps=max_steps,
                                     stop_ratio=0.0))
        samples, wall = trajectory(scene, 1000)
        end = samples[-1]
        print(f"\nscene sigma_c={sigma_c:g} p={p:g} sigma_e={sigma_e:g} N={n}: "
              f"{end['step']} steps in {wall:.0f} s, final KE/E_el = {end['ratio']:.2e} "
              f"(no spin {end['ratio_trans']:.2e}); errors against the last sample")
        print(f"  {'rule':<24} {'step':>7} {'saved':>6} " +
              " ".join(f"{m[:10]:>10}" for m in MEASURES))
        for name, rule in rules.items():
            k = first(samples, rule)
            if k is None:
                print(f"  {name:<24} {'never':>7}")
                continue
            s = samples[k]
            errors = []
            for m in MEASURES:
                ref = end[m]
                err = (s[m] - ref) / abs(ref) if ref and np.isfinite(ref) else np.nan
                errors.append(f"{100 * err:>9.2f}%")
            saved = 1.0 - s["step"] / end["step"]
            print(f"  {name:<24} {s['step']:>7d} {100 * saved:>5.0f}% " + " ".join(errors),
                  flush=True)


def numerics_part(n: int, steps: int) -> None:
    base = dict(n_particles=n, sigma_c_mpa=1.0, pressure_mpa=0.1, sigma_e_mpa=1e4, seed=1,
                stop_ratio=0.0, max_steps=steps, series_every=steps)
    variants = [("reference dt 0.05 f64 skin 0.2", {})]
    variants += [(f"dt_factor {f:g}", {"dt_factor": f}) for f in (0.025, 0.1, 0.15)]
    variants += [("float32", {"dtype": "float32"}), ("mixed", {"dtype": "mixed"})]
    variants += [(f"skin {s:g}", {"skin": s}) for s in (0.1, 0.4)]
    # Chaos: another packing of the same scene is the noise floor of every comparison.
    variants += [("seed 2 (noise floor)", {"seed": 2})]
    print(f"\nnumerics: sigma_c=1 p=0.1 sigma_e=1e4, N={n}, the same simulated time as "
          f"{steps} steps at dt_factor 0.05")
    print(f"  {'variant':<32} {'wall s':>7} {'rebuilds':>8} " +
          " ".join(f"{m[:10]:>10}" for m in MEASURES))
    reference = None
    for name, change in variants:
        keys = dict(base, **change)
        keys["max_steps"] = int(round(steps * 0.05 / keys.get("dt_factor", 0.05)))
        keys["series_every"] = keys["max_steps"]
        sim = Compaction(Scene.from_dict(keys))
        sim.advance_steps(10)
        started = time.perf_counter()
        result = sim.run()
        wall = time.perf_counter() - started
        values = result.scalars
        if reference is None:
            reference = values
        errors = []
        for m in MEASURES:
            ref = reference[m]
            err = (values[m] - ref) / abs(ref) if ref and np.isfinite(ref) else np.nan
            errors.append(f"{100 * err:>9.2f}%")
        print(f"  {name:<32} {wall:>7.1f} {values['neighbor_rebuilds']:>8d} " +
              " ".join(errors), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--max-steps", type=int, default=400_000)
    parser.add_argument("--numerics-steps", type=int, default=40_000)
    parser.add_argument("--part", default="all", choices=["stop", "numerics", "all"])
    args = parser.parse_args()
    if args.part in ("numerics", "all"):
        numerics_part(args.n, args.numerics_steps)
    if args.part in ("stop", "all"):
        stop_part(args.n, args.max_steps)


if __name__ == "__main__":
    main()
