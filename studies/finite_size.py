"""The tables of docs/protocol.md, "Finite-size series": the stiffness effect against N
(sweeps/finite_size.toml) and its extrapolation to the reference's N = 17 657.

    python studies/finite_size.py data/finite_size.h5 data/finite_size_5000.h5 \\
        data/finite_size_17657.h5 [--measure box|bulk]      (prints markdown tables)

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
prediction.  Its de_r uses the dense and plateau points run at that size, and where one
was not run, that point's two extrapolations from the smaller sizes (printed as a range).

    python studies/finite_size.py data/finite_size*.h5 --main-slice data/table1_cpu.h5 \\
        --rate 500=0.9 --rate 17657=0.23

also predicts the cost of a campaign's main slice (p = 0.1 MPa, all sigma_c x sigma_e) at
each size: the N = 500 runs' steps grown by the series' median step growth to that size,
and hours at the per-core rates given (measured rates: docs/performance.md).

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
    """{protocol: {(N, seed): {point: (e, converged, steps)}}}"""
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
                float(a[prefix + "void_ratio"]), bool(a.get("converged", False)),
                int(a["steps"]))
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


def _endpoint(by_size, point: str):
    """e of a dense or plateau point at the reference size: (low, high, how).  Measured
    (mean over the seeds run there) when it ran; otherwise the two fits over the smaller
    sizes bracket it (the span moved by 0.03-0.06 between N = 500 and 5000, so the span
    of the largest smaller size is not the value at the reference size)."""
    here = [got[point][0] for (n, _), got in by_size.items()
            if n == REFERENCE_N and point in got]
    if here:
        e = float(np.mean(here))
        return e, e, f"measured {e:.3f}"
    sizes = [n for (n, _), got in by_size.items() if n < REFERENCE_N and point in got]
    values = [got[point][0] for (n, _), got in by_size.items()
              if n < REFERENCE_N and point in got]
    lin, inv = fits(sizes, values)
    if not (np.isfinite(lin) and np.isfinite(inv)):
        return math.nan, math.nan, "not run, too few sizes to extrapolate"
    return min(lin, inv), max(lin, inv), f"extrapolated {lin:.3f} / {inv:.3f}"


def reference_de_r(de: float, by_size) -> str:
    """de_r of a pair at the reference size, with e_max and e_min measured there or,
    where not run, extrapolated (the range over the two fits)."""
    p_lo, p_hi, p_how = _endpoint(by_size, "plateau")
    d_lo, d_hi, d_how = _endpoint(by_size, "dense")
    if not all(map(np.isfinite, (p_lo, p_hi, d_lo, d_hi))):
        return f"not known (plateau {p_how}, dense {d_how})"
    widest, narrowest = p_hi - d_lo, p_lo - d_hi
    if math.isclose(widest, narrowest):
        value = f"{de / widest:.3f}"
    else:
        value = f"{de / widest:.3f}-{de / narrowest:.3f}"
    return f"{value} (e plateau {p_how}, e dense {d_how})"


def main_slice_cost(path, by_size, rates) -> None:
    """Predicted cost of a campaign's main slice (p = 0.1 MPa, every sigma_c x sigma_e)
    at each size of the series: each run's steps at N = 500 (the campaign file) times the
    median growth of the series' step counts from N = 500 to that size, capped at the
    run's max_steps, times N; hours at a per-core rate given with --rate."""
    steps_500, caps = [], []
    for _, run in read_runs(path).items():
        a = run["attrs"]
        if int(a["n_particles"]) != 500 or not _close(a["pressure_mpa"], 0.1):
            continue
        cap = int(a["max_steps"])
        # A run that never finished (crawling, failed) is counted at the cap.
        done = a.get("status") == "done"
        steps_500.append(int(a["steps"]) if done else cap)
        caps.append(cap)
    if not steps_500:
        print(f"no N = 500, p = 0.1 run in {path}")
        return
    print(f"main slice of {Path(path).name}: {len(steps_500)} runs at N = 500, "
          f"{sum(steps_500) / len(steps_500):.0f} steps per run\n")
    print("| N | step growth from N = 500 (median, [range]) | steps per run | "
          "particle-steps | per-core rate | core-hours |")
    print("|---" * 6 + "|")
    for n in sorted({n for n, _ in by_size}):
        growth = []
        for (m, seed), got in by_size.items():
            base = by_size.get((500, seed), {})
            if m != n:
                continue
            for point, (_, _, steps) in got.items():
                if point in base:
                    growth.append(steps / base[point][2])
        if not growth:
            continue
        g = float(np.median(growth))
        steps = [min(cap, s * g) for s, cap in zip(steps_500, caps, strict=True)]
        work = n * sum(steps)
        rate = rates.get(n)
        hours = f"{work / (rate * 1e6) / 3600:.0f}" if rate else "-"
        rate_txt = f"{rate:g} M/s" if rate else "-"
        print(f"| {n} | {g:.2f} [{min(growth):.2f}, {max(growth):.2f}] | "
              f"{sum(steps) / len(steps):.0f} | {work:.2e} | {rate_txt} | {hours} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--measure", choices=("box", "bulk"), default="box")
    parser.add_argument("--main-slice", metavar="CAMPAIGN.h5",
                        help="also predict the cost of this N = 500 campaign's main slice "
                        "(p = 0.1 MPa) at each size of the series")
    parser.add_argument("--rate", action="append", default=[], metavar="N=M",
                        help="per-core rate at N in M particle-steps/s, for the cost in "
                        "hours (may repeat)")
    args = parser.parse_args(argv)
    try:
        args.rate = {int(k): float(v) for k, v in (r.split("=") for r in args.rate)}
    except ValueError:
        parser.error("--rate takes N=M, e.g. 17657=0.23")
    missing = [f for f in [*args.files, args.main_slice] if f and not Path(f).is_file()]
    if missing:
        parser.error("no such file: " + ", ".join(missing))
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
        for n in sorted({n for n, _ in by_size}):
            seeds = sorted(s for m, s in by_size if m == n)
            cols = {k: [] for k in ("dense", "plateau", "soft", "stiff", "de", "de_r")}
            runs = conv = 0
            for seed in seeds:
                got = by_size[(n, seed)]
                runs += len(got)
                conv += sum(c for _, c, _ in got.values())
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
            print(f"measured at N = {REFERENCE_N} (seed {seed}): de {de:.3f}; de_r "
                  + reference_de_r(de, by_size))
        if args.main_slice:
            print()
            main_slice_cost(args.main_slice, by_size, args.rate)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
