"""The main grid's wall time, from a fixed 24-run sample run with the default command.

    python benchmarks/campaign_time.py [--grid data/table1_cpu_p0.h5] [--sample 24]
        [--large-points 2] [--large-steps 3000] [--no-lammps] [--keep DIR]

The sample: the stored runs of the N = 500 main grid (``--grid``, a campaign of
``sweeps/table1_cpu_p0.toml``) sorted by their steps and cut into ``--sample`` strata of
equal count; each stratum's median run is its sample point, so the sample spans the
grid's costs from its quickest runs to the capped ones.  Those points run with the grid's
own [scene] keys, stop rules and cap, as one ``jaxcompact sweep`` (the default: one pinned
worker per core), timed from outside as a whole process.  The grid's time is then the
sample's wall time scaled by the grid's cost against the sample's: each sample run's own
wall time counts as many times as its stratum has runs.

At N = 17 657 (``--large-points``; 0 skips it) the dearest and the cheapest sample points
per step each run ``--large-steps`` steps at the reference size in float32, one process
per core side by side, and the grid there is extrapolated as every N = 500 run's steps at
the mean measured cost per particle-step of the two, on two cores: steps to the stop rule
at 17 657 were within a factor of two of N = 500's at the points measured
(``docs/reproduction.md``), so read it as an estimate.  One LAMMPS core on the peers'
scene (N = 17 657, 2000 steps) runs in the same process for the comparison, if the
``lammps`` Python module is importable.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
from whole_process import _literal

ROOT = Path(__file__).resolve().parent.parent
GRID_SWEEP = ROOT / "sweeps" / "table1_cpu_p0.toml"


def sample_points(grid_file: Path, count: int) -> list[dict]:
    """The median run of each of ``count`` equal strata of the grid's runs by steps, with
    its stratum's size and the grid's stored steps."""
    from jaxcompact.store import read_runs

    runs = [r["attrs"] for r in read_runs(grid_file).values() if r["attrs"]["status"] == "done"]
    runs.sort(key=lambda a: int(a["steps"]))
    strata = np.array_split(np.arange(len(runs)), count)
    points = []
    for members in strata:
        pick = runs[members[len(members) // 2]]
        points.append({"sigma_c_mpa": float(pick["sigma_c_mpa"]),
                       "pressure_mpa": float(pick["pressure_mpa"]),
                       "sigma_e_mpa": float(pick["sigma_e_mpa"]), "seed": int(pick["seed"]),
                       "weight": len(members), "stored_steps": int(pick["steps"])})
    return points, sum(int(a["steps"]) for a in runs), len(runs)


def write_sweep(path: Path, scene: dict, points: list[dict]) -> None:
    lines = ["[scene]"] + [f"{k} = {_literal(v)}" for k, v in scene.items()]
    for p in points:
        lines += ["", "[[point]]"] + [f"{k} = {_literal(p[k])}" for k in
                                      ("sigma_c_mpa", "pressure_mpa", "sigma_e_mpa", "seed")]
    path.write_text("\n".join(lines) + "\n")


def jaxcompact() -> str:
    return str(Path(sys.executable).parent / "jaxcompact")


def run_sample(scene: dict, points: list[dict], folder: Path) -> tuple[float, dict]:
    sweep, out = folder / "sample.toml", folder / "sample.h5"
    write_sweep(sweep, scene, points)
    started = time.perf_counter()
    subprocess.run([jaxcompact(), "sweep", str(sweep), "--out", str(out)], check=False,
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - started
    from jaxcompact.store import read_runs

    stored = {}
    for r in read_runs(out).values():
        a = r["attrs"]
        stored[(round(a["sigma_c_mpa"], 6), round(a["pressure_mpa"], 6),
                round(a["sigma_e_mpa"], 3), int(a["seed"]))] = a
    return wall, stored


def key(p: dict) -> tuple:
    return (round(p["sigma_c_mpa"], 6), round(p["pressure_mpa"], 6),
            round(p["sigma_e_mpa"], 3), int(p["seed"]))


def large_cost(scene: dict, points: list[dict], steps: int, folder: Path) -> list[float]:
    """Seconds per particle-step at N = 17 657 (float32) of each point, one pinned
    single-threaded process per core, side by side (start-up excluded: the stored run
    wall time)."""
    procs = []
    for k, p in enumerate(points):
        keys = dict(scene, n_particles=17657, dtype="float32", max_steps=steps, stop_ratio=0.0,
                    **{x: p[x] for x in ("sigma_c_mpa", "pressure_mpa", "sigma_e_mpa",
                                         "seed")})
        path = folder / f"large_{k}.toml"
        path.write_text("[scene]\n" + "\n".join(f"{a} = {_literal(b)}"
                                                for a, b in keys.items()) + "\n")
        env = dict(os.environ, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false "
                   "intra_op_parallelism_threads=1")
        procs.append((subprocess.Popen(
            ["taskset", "-c", str(k % (os.cpu_count() or 1)), jaxcompact(), "run", str(path),
             "--out", str(folder / f"large_{k}.h5")], env=env, stdout=subprocess.DEVNULL),
            folder / f"large_{k}.h5"))
    from jaxcompact.store import read_runs

    costs = []
    for proc, out in procs:
        proc.wait()
        a = next(iter(read_runs(out).values()))["attrs"]
        costs.append(float(a["wall_time_s"]) / (int(a["steps"]) * 17657))
    return costs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=Path, default=ROOT / "data" / "table1_cpu_p0.h5")
    parser.add_argument("--sample", type=int, default=24)
    parser.add_argument("--large-points", type=int, default=2)
    parser.add_argument("--large-steps", type=int, default=3000)
    parser.add_argument("--no-lammps", action="store_true")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep the sample's sweep file and store in this folder")
    args = parser.parse_args()
    scene = tomllib.loads(GRID_SWEEP.read_text())["scene"]
    points, grid_steps, grid_runs = sample_points(args.grid, args.sample)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        wall, stored = run_sample(scene, points, folder)
        print(f"sample: {len(points)} runs of the N = 500 main grid ({grid_runs} stored runs, "
              f"{grid_steps} steps), `jaxcompact sweep` with the default executor: "
              f"{wall:.0f} s wall")
        print("| sigma_c | p | sigma_e | seed | stratum | steps (stored grid) | steps | "
              "run s |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        own = weighted = 0.0
        for p in points:
            a = stored.get(key(p))
            if a is None:
                print(f"| {p['sigma_c_mpa']:g} | {p['pressure_mpa']:g} | {p['sigma_e_mpa']:g} "
                      f"| {p['seed']} | {p['weight']} | {p['stored_steps']} | missing | |")
                continue
            t = float(a["wall_time_s"])
            own += t
            weighted += p["weight"] * t
            print(f"| {p['sigma_c_mpa']:g} | {p['pressure_mpa']:g} | {p['sigma_e_mpa']:g} | "
                  f"{p['seed']} | {p['weight']} | {p['stored_steps']} | {int(a['steps'])} | "
                  f"{t:.1f} |")
        grid_wall = wall * weighted / own
        print(f"\nextrapolated N = 500 grid: {grid_wall / 60:.1f} min on this machine's cores "
              f"(the sample's wall time x {weighted / own:.2f}, its runs' cost weighted by "
              "stratum)")
        if args.large_points > 0:
            per_step = sorted(points, key=lambda p: stored[key(p)]["wall_time_s"]
                              / max(int(stored[key(p)]["steps"]), 1) if key(p) in stored
                              else 0.0)
            chosen = [per_step[-1], per_step[0]][:args.large_points]
            costs = large_cost(scene, chosen, args.large_steps, folder)
            for p, c in zip(chosen, costs, strict=True):
                print(f"N = 17 657, float32, ({p['sigma_c_mpa']:g}, {p['pressure_mpa']:g}, "
                      f"{p['sigma_e_mpa']:g}): {1e-6 / c:.2f} M particle-steps/s per core "
                      f"over {args.large_steps} steps (whole run, beside the other)")
            cores = min(os.cpu_count() or 1, 2)
            hours = grid_steps * 17657 * float(np.mean(costs)) / cores / 3600
            print(f"extrapolated N = 17 657 grid: {hours:.1f} h on {cores} cores "
                  "(the grid's N = 500 steps at the measured cost)")
    if not args.no_lammps:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from peer_scene import lammps_available, run_lammps

        if lammps_available():
            seconds = run_lammps(17657, 2000)
            print(f"LAMMPS, one core, peers' scene N = 17 657: "
                  f"{17657 * 2000 / seconds / 1e6:.2f} M particle-steps/s")
        else:
            print("LAMMPS not run: the lammps Python module is not importable")
    return 0


if __name__ == "__main__":
    sys.exit(main())
