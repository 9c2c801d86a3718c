"""The campaign's time step, chosen by speed against error: the tables of
docs/contact_timing.md, "Speed against error in a campaign".

    python studies/dt_choice.py run && python studies/dt_choice.py table

Every setting runs `sweeps/dt_choice.toml` (the speed_vs_error points, the stiffness pair
and the plateau at p = 0.01, three seeds) into its own store, data/dt_choice_<name>.h5.
The reference is dt_factor 0.05 with the step law: its seed-to-seed scatter is the noise
floor, and a setting passes at a point when its seed mean of e, Z, Z+ and Z- lies within
that scatter of the reference's mean (the larger of the two settings' standard errors of
the mean, times two).  The speed is the total steps and wall time to the stop.

    python studies/dt_choice.py run [--settings dt005 dt01 ...] [--seeds 1 2 3]
    python studies/dt_choice.py run --cpu 0 --settings dt005 &    # or a queue per core
    python studies/dt_choice.py run --cpu 1 --settings dt01 dt01_resolved dt02_resolved &
    python studies/dt_choice.py table
    python studies/dt_choice.py cost [--cpu 0]   # ms per step, side by side (quiet machine)

`run` is resumable (each store is a campaign file) and uses the default sweep (one pinned
worker per core).  Seeds go in order, every setting's seed 1 before any seed 2.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ROOT / "sweeps" / "dt_choice.toml"

RESOLVED = ['contact_timing="resolved"', 'damping_velocity="implicit"']


def _at_dt(dt: float) -> list[str]:
    """The stop window, sampling and cap of the sweep file (at dt_factor 0.1) carried to
    another dt_factor at the same simulated time."""
    scale = 0.1 / dt
    return [f"dt_factor={dt}", f"stationary_window={round(10000 * scale)}",
            f"series_every={round(1000 * scale)}", f"max_steps={round(200000 * scale)}"]


#: name -> (label, --set overrides); the first is the reference
SETTINGS: dict[str, tuple[str, list[str]]] = {
    "dt005": ("dt 0.05, step law (reference)", _at_dt(0.05)),
    "dt01": ("dt 0.1, step law (today)", []),
    "dt01_resolved": ("dt 0.1, resolved + implicit", RESOLVED),
    "dt02_resolved": ("dt 0.2, resolved + implicit", RESOLVED + _at_dt(0.2)),
    "dt015_resolved": ("dt 0.15, resolved + implicit", RESOLVED + _at_dt(0.15)),
    "dt02": ("dt 0.2, step law", _at_dt(0.2)),
}
DEFAULT_RUN = ["dt005", "dt01", "dt01_resolved", "dt015_resolved"]
# The stores in data/ hold dt005 and dt01 with seeds 1-3, dt01_resolved and dt015_resolved
# with seeds 1-2, dt02_resolved seed 1 at 4 points (stopped once it had blown up) and dt02
# seed 1 at the pair and the plateau (--only sigma_c_mpa=118.0 --only sigma_c_mpa=3.031).

POINTS = [  # (label, sigma_c, p, sigma_e)
    ("cohesionless soft, p = 1", 0.002, 1.0, 500.0),
    ("sigma_c 10, p = 0.1", 10.0, 0.1, 1e4),
    ("sigma_c 1, p = 0.1", 1.0, 0.1, 1e4),
    ("cohesionless, p = 0.1", 0.002, 0.1, 1e4),
    ("pair: soft (3.03, 500)", 3.031, 0.1, 500.0),
    ("pair: stiff (3.03, 2e5)", 3.031, 0.1, 2e5),
    ("plateau 118 @ 0.01", 118.0, 0.01, 1e4),
]
MEASURES = ("void_ratio", "Z", "Z_plus", "Z_minus")


def store(name: str) -> Path:
    return ROOT / "data" / f"dt_choice_{name}.h5"


def run(args) -> int:
    for seed in args.seeds:
        for name in args.settings:
            command = [str(Path(sys.executable).parent / "jaxcompact"), "sweep", str(SWEEP),
                       "--out", str(store(name)), "--only", f"seed={seed}"]
            for item in SETTINGS[name][1]:
                command += ["--set", item]
            if args.cpu is not None:  # one queue per core: no core idles at a sweep's tail
                command = ["taskset", "-c", str(args.cpu)] + command + ["--workers", "1"]
            print(" ".join(command), flush=True)
            code = subprocess.call(command)
            if code not in (0, 1):
                return code
    return 0


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(abs(a), abs(b))


def _runs(name: str) -> list[dict]:
    from jaxcompact.store import read_runs

    if not store(name).exists():
        return []
    return [r["attrs"] for r in read_runs(store(name)).values()
            if r["attrs"]["status"] == "done"]


def _at(runs, sigma_c, p, sigma_e):
    return [r for r in runs if _close(r["sigma_c_mpa"], sigma_c)
            and _close(r["pressure_mpa"], p) and _close(r["sigma_e_mpa"], sigma_e)]


def _stats(runs, key):
    values = np.array([float(r[key]) for r in runs])
    mean = float(values.mean()) if len(values) else math.nan
    sem = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return mean, sem, values


def table(args) -> int:
    names = [n for n in SETTINGS if store(n).exists()]
    runs = {n: _runs(n) for n in names}
    reference = names[0] if names and names[0] == "dt005" else None
    if reference is None:
        print("no reference store (dt005) yet")
        return 1
    print("Seed means (n seeds; ±: standard error of the mean); 'ok' where the difference "
          "from the reference is within twice the larger standard error.\n")
    header = "| point | setting | seeds | " + " | ".join(MEASURES) + \
             " | steps | wall s | capped |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    totals = {n: [0, 0.0, 0] for n in names}
    passes = {n: [0, 0] for n in names}
    for label, sc, p, se in POINTS:
        ref_runs = _at(runs[reference], sc, p, se)
        for n in names:
            here = _at(runs[n], sc, p, se)
            if not here:
                continue
            cells = []
            for key in MEASURES:
                mean, sem, _ = _stats(here, key)
                text = f"{mean:.3f}"
                if len(here) > 1:
                    text += f" ±{sem:.3f}"
                if n != reference and ref_runs:
                    rmean, rsem, _ = _stats(ref_runs, key)
                    floor = 2 * np.nanmax([sem, rsem])
                    if math.isfinite(floor):
                        ok = abs(mean - rmean) <= floor
                        passes[n][0] += ok
                        passes[n][1] += 1
                        text += f" ({mean - rmean:+.3f}{'' if ok else ' !'})"
                cells.append(text)
            steps = sum(int(r["steps"]) for r in here)
            wall = sum(float(r["wall_time_s"]) for r in here)
            capped = sum(not bool(r["converged"]) for r in here)
            totals[n][0] += steps
            totals[n][1] += wall
            totals[n][2] += len(here)
            print(f"| {label} | {SETTINGS[n][0]} | {len(here)} | " + " | ".join(cells) +
                  f" | {steps / len(here):.0f} | {wall / len(here):.0f} | {capped} |")
    print("\n| setting | runs | steps per run | wall s per run | ms per step | wall time "
          "against dt 0.1 step law (per run) | measures within the scatter |")
    print("|---|---|---|---|---|---|---|")
    base = totals.get("dt01")
    for n in names:
        steps, wall, count = totals[n]
        if not count:
            continue
        ratio = (wall / count) / (base[1] / base[2]) if base and base[2] else math.nan
        inside = f"{passes[n][0]}/{passes[n][1]}" if passes[n][1] else "-"
        print(f"| {SETTINGS[n][0]} | {count} | {steps / count:.0f} | {wall / count:.1f} | "
              f"{1e3 * wall / steps:.3f} | {ratio:.2f} | {inside} |")
    print("\nWall times come from the stores (one pinned worker per core, both cores busy); "
          "runs at a point differ by seed, so compare totals over the same seeds.")
    return 0


def cost(args) -> int:
    """ms per step of each setting on the same compaction (the plateau point at p = 0.01,
    seed 1, after its first 2000 steps), alternating settings over the repeats: the per-step
    price of each scheme, apart from how many steps it takes."""
    import os
    import time

    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
        os.environ["XLA_FLAGS"] = ("--xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1")
    from jaxcompact.scene import Scene, parse_overrides, read_toml
    from jaxcompact.simulation import Compaction

    base = read_toml(SWEEP, "sweep file")[1]["scene"]
    base.update(sigma_c_mpa=118.0, pressure_mpa=0.01, sigma_e_mpa=1e4)
    sims = {}
    for name in args.settings:
        sim = Compaction(Scene.from_dict(dict(base, **parse_overrides(SETTINGS[name][1]))))
        sim.advance_steps(2000)
        sims[name] = sim
    times = {name: [] for name in sims}
    for _ in range(args.repeats):
        for name, sim in sims.items():
            start, started = int(sim.state.step), time.perf_counter()
            sim.advance_steps(args.steps)
            done = int(sim.state.step) - start
            if done < args.steps:
                raise SystemExit(f"{name}: the stop test fired inside the timing")
            times[name].append((time.perf_counter() - started) / done)
    first = None
    print(f"| setting | ms per step (best of {args.repeats} x {args.steps} steps) | against "
          f"{SETTINGS[args.settings[0]][0]} |")
    print("|---|---|---|")
    for name, values in times.items():
        best = min(values)
        first = first or best
        print(f"| {SETTINGS[name][0]} | {1e3 * best:.3f} | {best / first:.3f} |")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="run (or resume) the settings' stores")
    p_run.add_argument("--settings", nargs="+", default=DEFAULT_RUN, choices=list(SETTINGS))
    p_run.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p_run.add_argument("--cpu", type=int, default=None,
                       help="run this queue as one worker on this core (start one queue "
                            "per core, with different settings)")
    sub.add_parser("table", help="the speed-against-error table")
    p_cost = sub.add_parser("cost", help="ms per step of each setting, side by side")
    p_cost.add_argument("--settings", nargs="+", default=["dt01", "dt01_resolved"],
                        choices=list(SETTINGS))
    p_cost.add_argument("--steps", type=int, default=2000)
    p_cost.add_argument("--repeats", type=int, default=5)
    p_cost.add_argument("--cpu", type=int, default=None)
    args = parser.parse_args()
    return {"run": run, "table": table, "cost": cost}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
