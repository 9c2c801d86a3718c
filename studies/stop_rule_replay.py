"""The tables of docs/performance.md, "Stop rules replayed on stored runs": what other
stationarity rules would have saved, and cost in e and Z, on a campaign's stored series.

    python studies/stop_rule_replay.py [--file data/table1_cpu_p0.h5]
        [--scatter data/iso_eta_star.h5]   (prints markdown tables; simulates nothing)

The campaign rule "stationary" stops a run when, over the trailing window
(`stationary_window` steps, 10 000 in the campaigns), e and Z each varied by at most
`stationary_tol` (1e-3) of their mean, or at `max_steps`; a met energy test KE/E_el < 2e-7
stops it too.  Runs that reach the cap mostly have e settled and fail on Z alone: one
contact made or broken moves Z by 2/N = 0.004, more than 1e-3 of its mean at N = 500, so the
rule asks for no contact change over a whole window.  This script
replays rules on every done run's stored series (one sample every `series_every` = 1000
steps, the steps at which the run loop checks its rules) and finds the first sample at which
each rule would have stopped the run; a run the rule does not stop before its stored end
keeps its stored end (no later samples exist).  The window's samples are those at steps
>= step - window (the implemented rule's selection), and no rule fires before the samples
span a whole window.

- "current": `jaxcompact.system.stationary` on e and Z, as implemented.  Runs stored with
  stop_reason "energy" keep their stored end: the energy test cannot be replayed from
  1000-step samples (and the stored series ends there).
- A, "Z to its own fluctuation": e within tol as now; Z's drift over the window, the
  difference of its means over the window's two halves (the first and last n//2 samples
  of its n, the middle one left out when n is odd), at most k times that difference's
  standard error from Z's sample-to-sample scatter within the window
  (sqrt(sd_1^2/n_1 + sd_2^2/n_2), sd with ddof = 1); k = 2 and 3.  Z constant over the
  window passes; a clean step of Z between the halves fails.
- B, "absolute drift of Z": e within tol as now; |least-squares slope of Z against step|
  times the window at most 0.01 (and 0.005) contacts per particle per window.
- C, "e alone" (for reference): e within tol over the window.

Each candidate keeps the energy stop beside it (a stored energy end stays where the
candidate has not fired earlier).  The errors are a rule's e and Z at its stop less the
stored end's: for capped runs the stored end is not settled either, so they understate the
error against where the run would have gone.  For scale, the seed-to-seed scatter of e and
Z at N = 500 (three seeds per point, the same window, tolerance and cap) from the iso-eta*
campaign (`--scatter`), and the number of runs whose error exceeds it.  The last table
takes the capped runs one by one.  Z+ and Z- are not in the stored series, so what a rule
does to them cannot be replayed.
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict

import numpy as np

from jaxcompact.store import read_runs
from jaxcompact.system import stationary

KS = (2.0, 3.0)
DRIFTS = (0.01, 0.005)


def window_slice(steps: np.ndarray, j: int, window: int) -> slice | None:
    """The samples of the trailing window ending at sample j (as the implemented rule takes
    them), or None while the samples do not yet span a whole window."""
    if steps[j] - steps[0] < window:
        return None
    start = int(np.searchsorted(steps[: j + 1], steps[j] - window, side="left"))
    return slice(start, j + 1)


def within(values: np.ndarray, tol: float) -> bool:
    """max - min at most tol times the mean (the implemented rule's test of one key)."""
    mean = float(np.mean(values))
    return mean > 0 and float(values.max() - values.min()) <= tol * mean


def half_drift(z: np.ndarray) -> tuple[float, float]:
    """|mean of the last half - mean of the first half| of Z, and its standard error."""
    h = len(z) // 2
    first, last = z[:h], z[len(z) - h:]
    drift = abs(float(last.mean() - first.mean()))
    se = math.sqrt(float(first.var(ddof=1)) / h + float(last.var(ddof=1)) / h)
    return drift, se


def slope_drift(steps: np.ndarray, z: np.ndarray, window: int) -> float:
    """|least-squares slope of Z against step| times the window."""
    return abs(float(np.polyfit(steps.astype(float), z, 1)[0])) * window


def make_rules():
    """{name: test(run, j, window slice) -> bool} in the order they are reported."""
    def current(run, j, w):
        return stationary(run["samples"][: j + 1], run["window"], run["tol"])

    def e_alone(run, j, w):
        return stationary(run["samples"][: j + 1], run["window"], run["tol"], ("void_ratio",))

    def candidate_a(k):
        def test(run, j, w):
            if not within(run["e"][w], run["tol"]):
                return False
            drift, se = half_drift(run["Z"][w])
            return drift <= k * se
        return test

    def candidate_b(limit):
        def test(run, j, w):
            if not within(run["e"][w], run["tol"]):
                return False
            return slope_drift(run["step"][w], run["Z"][w], run["window"]) <= limit
        return test

    rules = {"current (e and Z within 1e-3)": current}
    for k in KS:
        rules[f"A: Z half-mean drift <= {k:g} se"] = candidate_a(k)
    for limit in DRIFTS:
        rules[f"B: Z slope x window <= {limit:g}"] = candidate_b(limit)
    rules["C: e alone"] = e_alone
    return rules


def load(path):
    runs, failed = [], 0
    for rid, raw in sorted(read_runs(path).items()):
        a = raw["attrs"]
        if a.get("status") != "done":
            failed += 1
            continue
        s = raw["series"]
        step = np.asarray(s["step"], int)
        e = np.asarray(s["void_ratio"], float)
        z = np.asarray(s["Z"], float)
        runs.append({
            "id": rid, "attrs": a, "step": step, "e": e, "Z": z,
            "samples": [{"step": int(t), "void_ratio": float(x), "Z": float(y)}
                        for t, x, y in zip(step, e, z, strict=True)],
            "window": int(a["stationary_window"]), "tol": float(a["stationary_tol"]),
            "end": int(a["steps"]), "reason": str(a["stop_reason"]),
        })
    return runs, failed


def replay(run, test) -> int:
    """Index of the first sample at which the rule stops the run (the last one if none)."""
    steps = run["step"]
    for j in range(len(steps) - 1):
        w = window_slice(steps, j, run["window"])
        if w is not None and test(run, j, w):
            return j
    return len(steps) - 1


def _fmt(values, how) -> str:
    if not len(values):
        return "-"
    return f"{how(np.abs(values)):.2e}"


def seed_scatter(path):
    """Mean over points of the seeds' standard deviation of e and Z (done runs), the number
    of points and runs."""
    groups = defaultdict(list)
    for raw in read_runs(path).values():
        a = raw["attrs"]
        if a.get("status") != "done":
            continue
        key = (round(a["sigma_c_mpa"], 9), round(a["pressure_mpa"], 9),
               round(a["sigma_e_mpa"], 6))
        groups[key].append((float(a["void_ratio"]), float(a["Z"])))
    sds = np.array([np.std(np.array(g), axis=0, ddof=1) for g in groups.values()
                    if len(g) > 1])
    n_runs = sum(len(g) for g in groups.values() if len(g) > 1)
    return sds.mean(axis=0), sds.max(axis=0), len(sds), n_runs


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--file", default="data/table1_cpu_p0.h5")
    parser.add_argument("--scatter", default="data/iso_eta_star.h5",
                        help="campaign with several seeds per point, for the seed scatter")
    args = parser.parse_args(argv)
    runs, failed = load(args.file)
    capped = [r for r in runs if r["reason"] == "max_steps"]
    stored_total = sum(r["end"] for r in runs)
    capped_total = sum(r["end"] for r in capped)
    reasons = defaultdict(int)
    for r in runs:
        reasons[r["reason"]] += 1
    print(f"{args.file}: {len(runs)} done runs ({failed} failed left out); stop reasons: "
          + ", ".join(f"{n} {why}" for why, n in sorted(reasons.items()))
          + f".  Stored steps {stored_total:,}, of them {capped_total:,} "
          f"({capped_total / stored_total:.1%}) in the {len(capped)} capped runs.")

    rules = make_rules()
    stops = {name: [replay(r, test) for r in runs] for name, test in rules.items()}

    # The replay of the implemented rule must give back the stored ends.
    cur = next(iter(rules))
    mismatched = [r["id"] for r, j in zip(runs, stops[cur], strict=True)
                  if int(r["step"][j]) != r["end"]]
    energy = [r for r in runs if r["reason"] == "energy"]
    counts_now = sum(stationary(r["samples"], r["window"], r["tol"], ("void_ratio",))
                     for r in energy)
    print(f"\nCheck: the current rule replayed ends {len(runs) - len(mismatched)} of "
          f"{len(runs)} runs at their stored step"
          + (f" (not: {', '.join(mismatched)})" if mismatched else "") + ".  "
          f"The {len(energy)} energy-stopped runs keep their stored end under every rule "
          f"that does not fire earlier; at that end e was stationary over the window in "
          f"{counts_now} of them; today's code counts a met energy test only then, so "
          f"{len(energy) - counts_now} of them, stored by an earlier revision, would today "
          f"have run on past their stored series, which the replay cannot follow.")

    print("\n### Steps under each rule\n")
    print("| rule | runs stopped before their stored end | of them capped "
          f"(of {len(capped)}) | steps | stored | saving | capped runs' steps | "
          "their saving |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in rules:
        js = stops[name]
        ends = [int(r["step"][j]) for r, j in zip(runs, js, strict=True)]
        early = [end < r["end"] for r, end in zip(runs, ends, strict=True)]
        early_capped = sum(e for r, e in zip(runs, early, strict=True)
                           if r["reason"] == "max_steps")
        total = sum(ends)
        cap_steps = sum(end for r, end in zip(runs, ends, strict=True)
                        if r["reason"] == "max_steps")
        print(f"| {name} | {sum(early)} | {early_capped} | {total:,} | {stored_total:,} | "
              f"{1 - total / stored_total:.1%} | {cap_steps:,} | "
              f"{1 - cap_steps / capped_total:.1%} |")

    mean_sd, max_sd, n_points, n_runs = seed_scatter(args.scatter)
    print(f"\nFor scale, the seed-to-seed scatter ({args.scatter}: {n_points} points, "
          f"{n_runs} runs, N = 500): the mean over points of the seeds' standard deviation "
          f"is {mean_sd[0]:.2e} in e and {mean_sd[1]:.2e} in Z (largest {max_sd[0]:.2e} "
          f"and {max_sd[1]:.2e}).")

    print("\n### e and Z at the rule's stop less the stored end's (runs the rule stops "
          "early)\n")
    print("| rule | runs | stopped early | max \\|de\\| | median \\|de\\| | "
          "\\|de\\| > seed sd | max \\|dZ\\| | median \\|dZ\\| | \\|dZ\\| > seed sd |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in rules:
        for label, want in (("capped", True), ("others", False)):
            de, dz = [], []
            for r, j in zip(runs, stops[name], strict=True):
                if (r["reason"] == "max_steps") != want or int(r["step"][j]) >= r["end"]:
                    continue
                de.append(r["e"][j] - r["e"][-1])
                dz.append(r["Z"][j] - r["Z"][-1])
            over_e = int(np.sum(np.abs(de) > mean_sd[0]))
            over_z = int(np.sum(np.abs(dz) > mean_sd[1]))
            print(f"| {name} | {label} | {len(de)} | {_fmt(de, np.max)} | "
                  f"{_fmt(de, np.median)} | {over_e} | {_fmt(dz, np.max)} | "
                  f"{_fmt(dz, np.median)} | {over_z} |")

    print("\n### The capped runs over their last window\n")
    print("Spreads relative to the window's mean; Z drift and its se as in candidate A; "
          "Z rise: the last window's mean Z less that of the window ending 50 000 steps "
          "earlier; then the step at which each candidate stops (- : not before the "
          "cap).\n")
    short = {name: name.split(":")[0] + (name.split("<=")[-1].strip() if "<=" in name
                                         else "") for name in rules}
    names = list(rules)[1:]
    print("| sigma_c | p | sigma_e | e | e spread | Z | Z spread | Z drift | se | "
          "slope x window | Z rise, last 50k | " + " | ".join(short[n] for n in names)
          + " |")
    print("|---" * (11 + len(names)) + "|")
    tally = defaultdict(int)
    rises = []
    index = {r["id"]: i for i, r in enumerate(runs)}
    for r in sorted(capped, key=lambda r: (r["attrs"]["sigma_c_mpa"],
                                           r["attrs"]["pressure_mpa"],
                                           r["attrs"]["sigma_e_mpa"])):
        a = r["attrs"]
        w = window_slice(r["step"], len(r["step"]) - 1, r["window"])
        e, z = r["e"][w], r["Z"][w]
        drift, se = half_drift(z)
        slope = slope_drift(r["step"][w], z, r["window"])
        earlier = window_slice(r["step"], int(np.searchsorted(r["step"], r["end"] - 50000)),
                               r["window"])
        rise = float(z.mean() - r["Z"][earlier].mean()) if earlier is not None else math.nan
        rises.append(rise)
        tally["e within tol"] += within(e, r["tol"])
        tally["Z within tol"] += within(z, r["tol"])
        tally["slope x window > 0.01"] += slope > 0.01
        tally["Z rose"] += rise > 0
        cells = []
        for n in names:
            j = stops[n][index[r["id"]]]
            cells.append(f"{int(r['step'][j]):,}" if int(r["step"][j]) < r["end"] else "-")
        print(f"| {a['sigma_c_mpa']:g} | {a['pressure_mpa']:g} | {a['sigma_e_mpa']:g} | "
              f"{r['e'][-1]:.4f} | {(e.max() - e.min()) / e.mean():.1e} | {r['Z'][-1]:.3f} | "
              f"{(z.max() - z.min()) / z.mean():.1e} | {drift:.4f} | {se:.4f} | "
              f"{slope:.4f} | {rise:+.3f} | " + " | ".join(cells) + " |")
    print(f"\nOver their last window, {tally['e within tol']} of the {len(capped)} capped runs "
          f"have e within tol and {tally['Z within tol']} Z; Z's slope x window exceeds 0.01 "
          f"in {tally['slope x window > 0.01']}; Z rose over the last 50 000 steps in "
          f"{tally['Z rose']} (median rise {np.nanmedian(rises):+.3f}).")

    print("\nNot replayed: Z+ and Z- (not in the stored series, so what a rule does to them "
          "is unknown), and the energy test (KE/E_el < 2e-7 cannot be checked from "
          "1000-step samples; stored energy stops keep their end).  The errors are against "
          "the stored end, which for a capped run is not settled either.")


if __name__ == "__main__":
    main()
