"""Tabulate the finite-size series of the protocol study (sweeps/finite_size.toml): the
stiffness effect against N, and its extrapolation to the reference's N = 17 657.

    python benchmarks/finite_size.py data/finite_size*.h5 [--measure box|bulk]
        (prints markdown tables)

Points (p = 0.1 MPa): the stiffness pair sigma_c = 3.03 MPa at sigma_e = 500 and 2e5 MPa,
a dense point (sigma_c = 0.023, sigma_e = 1e4) and a plateau point (sigma_c = 118,
sigma_e = 1e4).  Runs are grouped by wall model (wall adhesion, wall friction, wall mass
rule, agitation, pair damping), then by N and seed.  For each N:

* e of each point, mean over the seeds, with the seed range when there are two;
* de = e(sigma_e = 500) - e(sigma_e = 2e5), the stiffness effect at fixed eta;
* de_r = de / (e_plateau - e_dense): the same in the units of the relative void ratio
  e_r, with the dense and plateau points of the same N and seed as e_min and e_max;
* the number of runs and how many converged.

The fits use the sizes below N = 17 657; a pair run at that size is printed beside their
prediction, with de_r estimated from the e_max - e_min span of the largest smaller size
when the dense and plateau points were not run there.

The extrapolation fits de (and de_r) over the sizes by least squares in two forms that
three sizes cannot tell apart well: linear in the box side L ~ N^(1/3) (growth without
bound, the form the first probes suggested), and de(inf) - a / L (a finite-size
correction that saturates).  Both are printed at N = 17 657; the spread between them is
the honest uncertainty of the extrapolation.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from jaxcompact.store import read_runs

REFERENCE_N = 17657
PAIR = (3.031, 0.1, (500.0, 200000.0))
DENSE = (0.02297, 0.1, 10000.0)
PLATEAU = (118.0, 0.1, 10000.0)


def _close(a, b) -> bool:
    return math.isclose(a, b, rel_tol=1e-3)


def _point(a) -> str | None:
    sc, p, se = a["sigma_c_mpa"], a["pressure_mpa"], a["sigma_e_mpa"]
    if not _close(p, 0.1):
        return None
    if _close(sc, PAIR[0]) and _close(se, PAIR[2][0]):
        return "soft"
    if _close(sc, PAIR[0]) and _close(se, PAIR[2][1]):
        return "stiff"
    if _close(sc, DENSE[0]) and _close(se, DENSE[2]):
        return "dense"
    if _close(sc, PLATEAU[0]) and _close(se, PLATEAU[2]):
        return "plateau"
    return None


def load(paths, measure: str):
    """{protocol: {(N, seed): {point: (e, converged)}}}"""
    prefix = "bulk_" if measure == "bulk" else ""
    out: dict[tuple, dict[tuple, dict[str, tuple]]] = {}
    for path in paths:
        for _, run in read_runs(path).items():
            a = run["attrs"]
            point = _point(a)
            if point is None or a.get("status") != "done":
                continue
            protocol = (bool(a.get("wall_adhesion", True)),
                        float(a.get("wall_friction", a.get("friction", 0.4))),
                        str(a.get("wall_mass_rule", "ratio")),
                        float(a.get("kinetic_pressure_mpa", 0.0)),
                        str(a.get("pair_damping_mass", "particle")))
            key = (int(a["n_particles"]), int(a["seed"]))
            out.setdefault(protocol, {}).setdefault(key, {})[point] = (
                float(a[prefix + "void_ratio"]), bool(a.get("converged", False)))
    return out


def fits(sizes, values):
    """Least-squares fits of values against N in the two forms; their values at the
    reference N, or nan when fewer than two sizes."""
    sizes = np.asarray(sizes, float)
    values = np.asarray(values, float)
    if len(set(sizes)) < 2:
        return math.nan, math.nan
    side = sizes ** (1.0 / 3.0)
    linear = np.polyfit(side, values, 1)
    inverse = np.polyfit(1.0 / side, values, 1)
    ref = REFERENCE_N ** (1.0 / 3.0)
    return float(np.polyval(linear, ref)), float(np.polyval(inverse, 1.0 / ref))


def _fmt(values) -> str:
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return "-"
    mean = float(np.mean(values))
    if len(values) == 1:
        return f"{mean:.3f}"
    return f"{mean:.3f} [{min(values):.3f}, {max(values):.3f}]"


def describe(protocol) -> str:
    adhesion, friction, rule, p_k, damping = protocol
    return (f"walls {'adhesive' if adhesion else 'non-adhesive'}, mu_w = {friction:g}, "
            f"wall mass {rule}, p_k = {p_k:.3g} MPa, pair damping {damping} mass")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--measure", choices=("box", "bulk"), default="box")
    args = parser.parse_args(argv)
    data = load(args.files, args.measure)
    if not data:
        raise SystemExit("no run of the finite-size points in " + ", ".join(args.files))
    print(f"measure: {args.measure}; files: {', '.join(Path(f).name for f in args.files)}")
    for protocol, by_size in sorted(data.items(), key=lambda kv: str(kv[0])):
        print(f"\n{describe(protocol)}\n")
        print("| N | seeds | runs (conv.) | e dense | e plateau | e sigma_e 500 | "
              "e sigma_e 2e5 | de | de_r |")
        print("|---" * 9 + "|")
        sizes, de_all, der_all, measured = [], [], [], []
        spans: dict[int, list[float]] = {n: [] for n, _ in by_size}
        for n in sorted({n for n, _ in by_size}):
            seeds = sorted(s for m, s in by_size if m == n)
            cols = {k: [] for k in ("dense", "plateau", "soft", "stiff", "de", "de_r")}
            runs = conv = 0
            for seed in seeds:
                got = by_size[(n, seed)]
                runs += len(got)
                conv += sum(c for _, c in got.values())
                e = {k: v[0] for k, v in got.items()}
                for k in ("dense", "plateau", "soft", "stiff"):
                    cols[k].append(e.get(k, math.nan))
                if "soft" in e and "stiff" in e:
                    de = e["soft"] - e["stiff"]
                    cols["de"].append(de)
                    if n < REFERENCE_N:  # the reference size is what the fits predict
                        sizes.append(n)
                        de_all.append(de)
                    else:
                        measured.append((seed, de))
                    if "dense" in e and "plateau" in e:
                        span = e["plateau"] - e["dense"]
                        cols["de_r"].append(de / span)
                        if n < REFERENCE_N:
                            der_all.append((n, de / span))
                            spans[n].append(span)
            print(f"| {n} | {', '.join(map(str, seeds))} | {runs} ({conv}) | "
                  + " | ".join(_fmt(cols[k]) for k in ("dense", "plateau", "soft", "stiff",
                                                        "de", "de_r")) + " |")
        lin, inv = fits(sizes, de_all)
        print(f"\nde at N = {REFERENCE_N}: {lin:.3f} (linear in L), {inv:.3f} "
              f"(de(inf) - a/L), from {len(de_all)} pairs at N = "
              f"{', '.join(map(str, sorted(set(sizes))))}")
        if der_all:
            lin, inv = fits([n for n, _ in der_all], [v for _, v in der_all])
            print(f"de_r at N = {REFERENCE_N}: {lin:.3f} (linear in L), {inv:.3f} "
                  f"(de_r(inf) - a/L)")
        for seed, de in measured:
            print(f"measured at N = {REFERENCE_N} (seed {seed}): de {de:.3f}", end="")
            near = max((n for n, v in spans.items() if v), default=None)
            if near is None:
                print()
                continue
            # Without the dense and plateau points at this size: the span of the largest
            # smaller size, an estimate only (the span moved by 0.03 from 500 to 5000).
            span = float(np.mean(spans[near]))
            print(f"; de_r about {de / span:.3f} with the e_max - e_min of N = {near} "
                  f"({span:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
