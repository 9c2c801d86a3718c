"""float32 and mixed precision against float64 on the campaign's protocol: the precision
table of docs/performance.md, "Precision: float32 against float64".

    python studies/precision.py run && python studies/precision.py table

Every setting runs `sweeps/dt_choice.toml` (the speed_vs_error points, the stiffness pair
and the plateau at p = 0.01, three seeds; dt_factor 0.1 and a 10 000-step window, as the
campaigns) at one size and dtype into its own store, data/precision_<name>.h5.  At each
size float64 is the reference: its seed-to-seed scatter is the noise floor, and a dtype
passes at a point when its seed mean of e, Z, Z+ and Z- lies within twice the larger
standard error of the mean of the two.  The cost is the wall time per simulated time
(the same dt_factor everywhere, so per step).

    python studies/precision.py run [--settings f64_500 f32_500 ...] [--seeds 1 2 3]
    python studies/precision.py run --cpu 1 &      # one queue per core
    python studies/precision.py table

`run` is resumable (each store is a campaign file).  Seeds go in order, every setting's
seed 1 before any seed 2.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

from dt_choice import MEASURES, POINTS, _at, _stats

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ROOT / "sweeps" / "dt_choice.toml"

#: name -> (N, dtype); float64 of each N is that size's reference
SETTINGS: dict[str, tuple[int, str]] = {
    "f64_500": (500, "float64"),
    "f32_500": (500, "float32"),
    "mixed_500": (500, "mixed"),
    "f64_2000": (2000, "float64"),
    "f32_2000": (2000, "float32"),
    "mixed_2000": (2000, "mixed"),
}
DEFAULT_RUN = ["f64_500", "f32_500", "mixed_500", "f64_2000", "f32_2000"]


def store(name: str) -> Path:
    return ROOT / "data" / f"precision_{name}.h5"


def run(args) -> int:
    for size in sorted({SETTINGS[n][0] for n in args.settings}):
        for seed in args.seeds:
            for name in args.settings:
                n, dtype = SETTINGS[name]
                if n != size:
                    continue
                command = [str(Path(sys.executable).parent / "jaxcompact"), "sweep",
                           str(SWEEP), "--out", str(store(name)), "--only", f"seed={seed}",
                           "--set", f"n_particles={n}", "--set", f'dtype="{dtype}"']
                if args.cpu is not None:
                    command = ["taskset", "-c", str(args.cpu)] + command + ["--workers", "1"]
                print(" ".join(command), flush=True)
                code = subprocess.call(command)
                if code not in (0, 1):
                    return code
    return 0


def _runs(name: str) -> list[dict]:
    from jaxcompact.store import read_runs

    if not store(name).exists():
        return []
    return [r["attrs"] for r in read_runs(store(name)).values()
            if r["attrs"]["status"] == "done"]


def table(args) -> int:
    runs = {n: _runs(n) for n in SETTINGS}
    print("Seed means (± standard error of the mean) and the difference from float64 of "
          "the same N; '!' where it exceeds twice the larger standard error.\n")
    for size in sorted({n for n, _ in SETTINGS.values()}):
        names = [k for k, (n, _) in SETTINGS.items() if n == size and runs[k]]
        reference = f"f64_{size}"
        if reference not in names:
            continue
        print(f"### N = {size}\n")
        header = "| point | dtype | seeds | " + " | ".join(MEASURES) + " | steps | wall s |"
        print(header)
        print("|" + "---|" * (header.count("|") - 1))
        totals = {k: [0, 0.0, 0] for k in names}
        passes = {k: [0, 0, []] for k in names}
        for label, sc, p, se in POINTS:
            ref_runs = _at(runs[reference], sc, p, se)
            for k in names:
                here = _at(runs[k], sc, p, se)
                if not here:
                    continue
                cells = []
                for key in MEASURES:
                    mean, sem, _ = _stats(here, key)
                    text = f"{mean:.3f}" + (f" ±{sem:.3f}" if len(here) > 1 else "")
                    if k != reference and ref_runs:
                        rmean, rsem, _ = _stats(ref_runs, key)
                        known = [x for x in (sem, rsem) if math.isfinite(x)]
                        floor = 2 * max(known) if known else math.nan
                        if math.isfinite(floor):
                            ok = abs(mean - rmean) <= floor
                            passes[k][0] += ok
                            passes[k][1] += 1
                            if not ok:
                                passes[k][2].append(f"{key} at {label}")
                            text += f" ({mean - rmean:+.3f}{'' if ok else ' !'})"
                    cells.append(text)
                steps = sum(int(r["steps"]) for r in here)
                wall = sum(float(r["wall_time_s"]) for r in here)
                totals[k][0] += steps
                totals[k][1] += wall
                totals[k][2] += len(here)
                print(f"| {label} | {SETTINGS[k][1]} | {len(here)} | " + " | ".join(cells) +
                      f" | {steps / len(here):.0f} | {wall / len(here):.0f} |")
        print("\n| dtype | runs | ms per step | against float64 | measures within the "
              "scatter | outside |")
        print("|---|---|---|---|---|---|")
        base = totals[reference]
        for k in names:
            steps, wall, count = totals[k]
            ratio = (wall / steps) / (base[1] / base[0]) if base[0] else math.nan
            inside = f"{passes[k][0]}/{passes[k][1]}" if passes[k][1] else "-"
            print(f"| {SETTINGS[k][1]} | {count} | {1e3 * wall / steps:.3f} | {ratio:.2f} | "
                  f"{inside} | {', '.join(passes[k][2]) or '-'} |")
        print()
    print("Wall times come from the stores (one pinned worker per core, both cores busy).")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="run (or resume) the settings' stores")
    p_run.add_argument("--settings", nargs="+", default=DEFAULT_RUN, choices=list(SETTINGS))
    p_run.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p_run.add_argument("--cpu", type=int, default=None,
                       help="run this queue as one worker on this core")
    sub.add_parser("table", help="the precision table")
    args = parser.parse_args()
    return {"run": run, "table": table}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
