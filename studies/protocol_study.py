"""The candidates' tables of docs/protocol.md ("Results"; the same measures for the
campaigns in docs/reproduction.md): one row per candidate protocol, with the measures of
the reference study's findings 1-4 (docs/reproduction.md) that decide between them.

    python studies/protocol_study.py data/protocol_study.h5 data/protocol_study_b.h5 \\
        data/protocol_study_c.h5 data/protocol_study_d.h5 data/table1_cpu.h5 [--measure bulk]
    python studies/protocol_study.py FILE.h5 [MORE.h5 ...] [--measure box|bulk] [--bootstrap K]
        (prints a markdown table)

Runs are grouped by the scene keys that define a protocol (wall adhesion, wall friction,
wall mass, the agitation, the pair damping mass) and, when several files are given, by
file too (so a campaign run with an older integrator stays apart).  Only the study's
sub-grid points are kept from a larger campaign.  For each candidate:

* gamma: the exponent of the collapse variable eta (p/sigma_e)^gamma that minimises the
  collapse metric D of e (scaling.collapse_metric), on a grid of gamma in [-0.25, 1],
  with the 5-95 % range over bootstrap resamples of the runs.  gamma = 1/2 is eta*
  (the reference), gamma = 0 is eta (stiffness does not matter);
* D of e on eta and on eta*;
* e_max per p: e of the run with the largest rigid sigma_c at each p (mean over sigma_e);
* whether any run at the lowest p ends above e_i (finding 3), and its largest e;
* Z, Z+ and Z- at large eta (>= 100);
* wall locking: the share of the run's samples in which the box stalls (relative change
  of e below 1e-5 per sample) while Z < 2, averaged over the runs.

Rigid runs only (sigma_c/sigma_e <= 0.05); not-converged runs are kept and counted, since
most stiff runs hit the step cap at this size.
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

import numpy as np

from jaxcompact.scaling import collapse_metric, eta, eta_star
from jaxcompact.scene import RIGID_LIMIT
from jaxcompact.store import read_runs

PROTOCOL_KEYS = ("wall_adhesion", "wall_friction", "wall_mass_rule", "wall_mass_ratio",
                 "kinetic_pressure_mpa", "pair_damping_mass")
STUDY_SIGMA_C = (0.02297, 3.031, 34.82, 118.0)
STUDY_PRESSURE = (0.01, 0.1, 1.0)
STUDY_SIGMA_E = (500.0, 10000.0, 200000.0)
GAMMAS = np.linspace(-0.25, 1.0, 51)
STALL = 1e-5
LARGE_ETA = 100.0


def _on_grid(value, grid) -> bool:
    return any(math.isclose(value, g, rel_tol=1e-3) for g in grid)


def load(paths, measure: str):
    prefix = "bulk_" if measure == "bulk" else ""
    rows = []
    for path in paths:
        for rid, run in read_runs(path).items():
            a = run["attrs"]
            if a.get("status") != "done":
                continue
            if not (_on_grid(a["sigma_c_mpa"], STUDY_SIGMA_C)
                    and _on_grid(a["pressure_mpa"], STUDY_PRESSURE)
                    and _on_grid(a["sigma_e_mpa"], STUDY_SIGMA_E)):
                continue
            if a["sigma_c_mpa"] / a["sigma_e_mpa"] > RIGID_LIMIT:
                continue
            if prefix + "void_ratio" not in a:
                raise SystemExit(f"{path}: run {rid} has no '{prefix}void_ratio' "
                                 "(stored before bulk measures existed); use --measure box")
            # Older files lack the newer keys: they ran with wall friction = friction,
            # the fixed wall-mass ratio and the particle-mass pair damping.
            protocol = (
                bool(a.get("wall_adhesion", True)),
                float(a.get("wall_friction", a.get("friction", 0.4))),
                str(a.get("wall_mass_rule", "ratio")),
                float(a.get("wall_mass_ratio", 96.0)),
                float(a.get("kinetic_pressure_mpa", 0.0)),
                str(a.get("pair_damping_mass", "particle")),
                Path(path).name,
            )
            series = run.get("series", {})
            e_series = np.asarray(series.get("void_ratio", []), float)
            z_series = np.asarray(series.get("Z", []), float)
            stalled = 0.0
            if len(e_series) > 1:
                change = np.abs(np.diff(e_series)) / e_series[1:]
                stalled = float(np.mean((change < STALL) & (z_series[1:] < 2.0)))
            rows.append({
                "protocol": protocol,
                "sigma_c": a["sigma_c_mpa"], "p": a["pressure_mpa"], "sigma_e": a["sigma_e_mpa"],
                "e": a[prefix + "void_ratio"], "Z": a[prefix + "Z"],
                "Z_plus": a[prefix + "Z_plus"], "Z_minus": a[prefix + "Z_minus"],
                "e_i": a["initial_void_ratio"], "e_peak": float(np.max(e_series))
                if len(e_series) else math.nan,
                "converged": bool(a.get("converged", False)), "stalled": stalled,
            })
    return rows


def best_gamma(sc, p, se, e):
    values = [collapse_metric(eta(sc, p) * (p / se) ** g, e)["value"] for g in GAMMAS]
    values = np.asarray(values)
    if not np.any(np.isfinite(values)):
        return math.nan
    return float(GAMMAS[np.nanargmin(values)])


def summarise(rows, bootstrap: int = 100, seed: int = 0):
    sc, p, se, e = (np.array([r[k] for r in rows], float) for k in ("sigma_c", "p", "sigma_e",
                                                                    "e"))
    out = {"runs": len(rows), "converged": sum(r["converged"] for r in rows)}
    out["gamma"] = best_gamma(sc, p, se, e)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(bootstrap if len(rows) >= 6 else 0):
        k = rng.integers(0, len(rows), len(rows))
        draws.append(best_gamma(sc[k], p[k], se[k], e[k]))
    draws = np.asarray([d for d in draws if np.isfinite(d)])
    out["gamma_lo"], out["gamma_hi"] = ((float(np.percentile(draws, 5)),
                                         float(np.percentile(draws, 95)))
                                        if len(draws) else (math.nan, math.nan))
    out["D_eta"] = collapse_metric(eta(sc, p), e)["value"]
    out["D_eta_star"] = collapse_metric(eta_star(sc, p, se), e)["value"]
    e_max = {}
    for pressure in sorted(set(p)):
        at = p == pressure
        top = sc[at].max()
        e_max[pressure] = float(np.mean(e[at & (sc == top)]))
    out["e_max"] = e_max
    lowest = p == p.min()
    out["e_peak_low_p"] = float(np.nanmax([r["e_peak"] for r, m in zip(rows, lowest,
                                                                       strict=True) if m]))
    out["e_end_low_p"] = float(e[lowest].max())
    out["above_e_i"] = bool(np.any(e[lowest] > np.array([r["e_i"] for r in rows])[lowest]))
    large = eta(sc, p) >= LARGE_ETA
    for key in ("Z", "Z_plus", "Z_minus"):
        vals = np.array([r[key] for r in rows], float)[large]
        out[key] = (float(np.mean(vals)), float(np.std(vals))) if len(vals) else (math.nan, 0)
    out["stalled"] = float(np.mean([r["stalled"] for r in rows]))
    return out


def describe(protocol) -> str:
    adhesion, friction, rule, ratio, p_k, damping, name = protocol
    walls = f"walls {'adhesive' if adhesion else 'non-adhesive'}, mu_w = {friction:g}"
    mass = (f"m_w = {ratio:g} m (N/17657)^(2/3)" if rule == "areal" else f"m_w/m = {ratio:g}")
    return f"{walls}; {mass}; p_k = {p_k:.3g} MPa; pair damping: {damping} mass [{name}]"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--measure", choices=("box", "bulk"), default="box")
    parser.add_argument("--bootstrap", type=int, default=100)
    args = parser.parse_args(argv)
    # A bootstrap resample often repeats a run: its local fits are then exactly determined.
    warnings.filterwarnings("ignore", message="Polyfit may be poorly conditioned")
    rows = load(args.files, args.measure)
    groups: dict[tuple, list] = {}
    for row in rows:
        groups.setdefault(row["protocol"], []).append(row)
    print(f"measure: {args.measure}; {len(rows)} rigid runs on the study grid")
    header = ("| candidate | runs (conv.) | gamma [5-95 %] | D(eta) | D(eta*) | e_max at p = "
              + ", ".join(f"{q:g}" for q in STUDY_PRESSURE)
              + " | e_peak / e_end at lowest p | Z, Z+, Z- at eta >= 100 | stalled |")
    print(header)
    print("|---" * 9 + "|")
    for protocol, group in sorted(groups.items(), key=lambda kv: str(kv[0])):
        s = summarise(group, args.bootstrap)
        e_max = ", ".join(f"{s['e_max'].get(q, math.nan):.3f}" for q in STUDY_PRESSURE)
        z = ", ".join(f"{s[k][0]:.2f}±{s[k][1]:.2f}" for k in ("Z", "Z_plus", "Z_minus"))
        print(f"| {describe(protocol)} | {s['runs']} ({s['converged']}) | "
              f"{s['gamma']:.2f} [{s['gamma_lo']:.2f}, {s['gamma_hi']:.2f}] | "
              f"{s['D_eta']:.2f} | {s['D_eta_star']:.2f} | {e_max} | "
              f"{s['e_peak_low_p']:.3f} / {s['e_end_low_p']:.3f}"
              f"{' (> e_i)' if s['above_e_i'] else ''} | {z} | {100 * s['stalled']:.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
