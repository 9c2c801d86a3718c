"""The table of docs/sensitivity.md, "Four estimates at three points of the grid":
d e / d ln sigma_e of a whole compaction on the campaign's protocol, four ways, at three
points of the main grid (dense, intermediate, plateau; sigma_e = 10^4).

    jaxcompact sweep sweeps/sensitivity_p0.toml --out data/sensitivity_p0.h5
    python studies/sensitivity_protocol.py windows --points intermediate plateau --windows 100 1000
    python studies/sensitivity_protocol.py table

The four estimates:

* the campaign's own differences: e between neighbouring converged sigma_e of the point
  (one seed each) in the campaign store;
* the joint fit's master-curve slope (`jaxcompact fit` of the same store);
* the paired-seed ensemble slope: `jaxcompact sweep sweeps/sensitivity_p0.toml --out
  data/sensitivity_p0.h5` (four seeds at sigma_e = 2236 and 44 720 MPa, the same seed on
  both sides);
* the pathwise derivative: over the first window only (the derivative inside its horizon),
  and the windowed estimator summed over the whole compaction
  (`jaxcompact.sensitivity.windowed_slope`).

    python studies/sensitivity_protocol.py windows --cpu 0 --points dense plateau \\
        --windows 100 1000 [--seed 1] [--set KEY=VALUE ...]   # one queue per core
    python studies/sensitivity_protocol.py table [--campaign data/table1_cpu_p0.h5]

`windows` writes one JSON per (point, window, seed) under data/sensitivity_windows/ and
skips those already there (resumable).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CAMPAIGN_SWEEP = ROOT / "sweeps" / "table1_cpu_p0.toml"
ENSEMBLE_SWEEP = ROOT / "sweeps" / "sensitivity_p0.toml"
OUT = ROOT / "data" / "sensitivity_windows"
SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

POINTS = {  # name -> (sigma_c, p, sigma_e) MPa
    "dense": (0.02297, 0.1, 1e4),
    "intermediate": (3.031, 0.1, 1e4),
    "plateau": (118.0, 0.1, 1e4),
}


def _scene(name: str, overrides: dict, seed: int):
    from jaxcompact.scene import Scene
    from jaxcompact.sweep import read_toml

    _, data = read_toml(CAMPAIGN_SWEEP, "sweep file")
    sc, p, se = POINTS[name]
    keys = dict(data["scene"], sigma_c_mpa=sc, pressure_mpa=p, sigma_e_mpa=se, seed=seed,
                **overrides)
    return Scene.from_dict(keys)


def _label(name: str, window: int, seed: int, overrides: list[str]) -> Path:
    tag = "".join(c for c in "_".join(overrides) if c.isalnum() or c in "_.")
    return OUT / f"{name}_w{window}_s{seed}{'_' + tag if tag else ''}.json"


def windows(args) -> int:
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
        os.environ["XLA_FLAGS"] = SINGLE_THREAD  # before jax is imported
    from jaxcompact.scene import parse_overrides
    from jaxcompact.sensitivity import windowed_slope

    overrides = parse_overrides(args.set)
    OUT.mkdir(parents=True, exist_ok=True)
    for name in args.points:
        for window in args.windows:
            path = _label(name, window, args.seed, args.set)
            if path.exists():
                continue
            scene = _scene(name, overrides, args.seed)

            def shown(info, name=name, window=window):
                print(f"{name} W={window}: step {info['step']}, e {info['void_ratio']:.4f}, "
                      f"Z {info['Z']:.2f}, sum so far {info['slope']:+.4g}", flush=True)

            result = windowed_slope(scene, "sigma_e", window, progress=shown)
            record = dict(result.to_json(), point=name, seed=args.seed, set=args.set,
                          scene={k: getattr(scene, k) for k in (
                              "sigma_c_mpa", "pressure_mpa", "sigma_e_mpa", "dt_factor",
                              "contact_timing", "damping_velocity", "kinetic_pressure_mpa")})
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(record))
            tmp.replace(path)
            print(f"{name} W={window}: sum {result.slope:+.4g} over {len(result.steps)} "
                  f"windows, e {result.void_ratio:.4f} ({result.stop_reason}); "
                  f"{result.forward_s:.0f} s forward, {result.derivative_s:.0f} s jvp",
                  flush=True)
    return 0


def _close(a, b):
    return abs(a - b) <= 1e-6 * max(abs(a), abs(b))


def table(args) -> int:
    import numpy as np

    from jaxcompact.scaling import analyse, collapse_variable, master_slope_sigma_e
    from jaxcompact.store import read_runs

    campaign = [r["attrs"] for r in read_runs(args.campaign).values()
                if r["attrs"]["status"] == "done"]
    analysis = analyse(read_runs(args.campaign))
    ensemble = []
    if Path(args.ensemble).exists():
        ensemble = [r["attrs"] for r in read_runs(args.ensemble).values()
                    if r["attrs"]["status"] == "done"]
    from jaxcompact.sweep import read_toml

    initial = float(read_toml(CAMPAIGN_SWEEP, "sweep file")[1]["scene"]["initial_void_ratio"])
    print(f"campaign {args.campaign} ({len(campaign)} runs), ensemble {args.ensemble} "
          f"({len(ensemble)} runs); d e / d ln sigma_e at sigma_e = 10^4 MPa\n")
    print("| point | campaign, between its converged sigma_e (MPa) | joint fit | "
          "ensemble (seeds) | "
          "pathwise, first window | windowed sum (W, seed: sum at fixed steps (at fixed "
          "physical time); windows; share of the last half) |")
    print("|---|---|---|---|---|---|")
    for name, (sc, p, se) in POINTS.items():
        at = {float(r["sigma_e_mpa"]): r for r in campaign
              if _close(r["sigma_c_mpa"], sc) and _close(r["pressure_mpa"], p)}
        cells = []
        e = {k: float(v["void_ratio"]) for k, v in at.items() if bool(v["converged"])}
        keys = sorted(e)
        steps = [f"{a:g}-{b:g}: {(e[b] - e[a]) / math.log(b / a):+.4f}"
                 for a, b in zip(keys, keys[1:], strict=False)]
        cells.append("; ".join(steps) or "-")
        fit = "-"
        if analysis.master is not None and analysis.e_max_fit is not None:
            values = analysis.master.curve()
            span = analysis.e_max_fit.e_max(p) - analysis.e_max_fit.e_min
            x = float(collapse_variable(sc, p, se, values["gamma"]))
            fit = f"{float(master_slope_sigma_e(values, span, x)):+.4f}"
        cells.append(fit)
        pairs = {}
        for r in ensemble:
            if _close(r["sigma_c_mpa"], sc) and _close(r["pressure_mpa"], p):
                pairs.setdefault(int(r["seed"]), {})[float(r["sigma_e_mpa"]) > se] = r
        slopes = [(v[True]["void_ratio"] - v[False]["void_ratio"])
                  / math.log(v[True]["sigma_e_mpa"] / v[False]["sigma_e_mpa"])
                  for v in pairs.values() if len(v) == 2]
        if len(slopes) >= 2:
            arr = np.asarray(slopes, float)
            cells.append(f"{arr.mean():+.4f} ± {arr.std(ddof=1) / math.sqrt(len(arr)):.4f} "
                         f"({len(arr)}: {', '.join(f'{s:+.3f}' for s in arr)})")
        else:
            cells.append("-")
        first, summed = [], []
        for path in sorted(OUT.glob(f"{name}_w*_s*.json")):
            rec = json.loads(path.read_text())
            inc = np.asarray(rec["increments"])
            half = inc[len(inc) // 2:].sum() / rec["slope"] if rec["slope"] else math.nan
            tag = f" {' '.join(rec['set'])}" if rec["set"] else ""
            first.append(f"W={rec['window']}{tag}: {inc[0]:+.4g}")
            start = rec.get("void_ratio_start", initial)
            fixed = rec["slope"] + 0.5 * (rec["void_ratio"] - start)
            summed.append(f"W={rec['window']}, s{rec['seed']}{tag}: {rec['slope']:+.4g} "
                          f"(fixed time {fixed:+.4g}); {len(inc)}; {half:.2f}")
        cells.append("; ".join(first) or "-")
        cells.append("; ".join(summed) or "-")
        print(f"| {name} ({sc:g}, {p:g}) | " + " | ".join(cells) + " |")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("windows", help="run the windowed estimator (resumable)")
    w.add_argument("--points", nargs="+", default=list(POINTS), choices=list(POINTS))
    w.add_argument("--windows", nargs="+", type=int, default=[100, 1000])
    w.add_argument("--seed", type=int, default=1)
    w.add_argument("--cpu", type=int, default=None)
    w.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    t = sub.add_parser("table", help="the comparison table")
    t.add_argument("--campaign", default=str(ROOT / "data" / "table1_cpu_p0.h5"))
    t.add_argument("--ensemble", default=str(ROOT / "data" / "sensitivity_p0.h5"))
    args = parser.parse_args()
    return windows(args) if args.command == "windows" else table(args)


if __name__ == "__main__":
    sys.exit(main())
