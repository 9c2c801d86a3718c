"""The study at its own size (docs/reproduction.md): the ten deciding points at
N = 17 657, their trend over N = 500, 2000 and 5000, and the eta* collapse along iso-eta*
lines at N = 500.

    python studies/reference_size.py run            # both cores; resumable: rerun after a stop
    python studies/reference_size.py run --queue 1  # one core's queue only
    python studies/reference_size.py table          # the tables of docs/reproduction.md
    python studies/reference_size.py figure         # docs/figures/size_trend.png

Each piece is one `jaxcompact sweep` with one pinned worker into its own campaign file
under data/, so that a stopped run loses only the runs in flight and rerunning the same
command resumes every piece where it stopped.  The two queues run side by side, one per
core: the reference size on one, the small sizes on the other.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data"

#: sigma_c of the iso-eta* line eta* = 0.1 at p = 0.1 MPa (sweeps/iso_eta_star.toml).
ISO_LINE = (0.7071, 1.495, 3.162, 6.687, 14.14)

#: (sweep file, campaign file, extra sweep arguments), one list per core, in order.
QUEUES: list[list[tuple[str, str, list[str]]]] = [
    [
        ("iso_eta_star.toml", "iso_eta_star.h5", ["--configurations"]),
        ("size_trend.toml", "size_trend.h5", ["--only", "n_particles=2000"]),
        # the dense point at the reference size in float64 (43 min of a core), beside the
        # other queue's reference-size runs, in a file of its own (one writer per file)
        ("reference_size.toml", "reference_size_dense.h5", ["--only", "sigma_c_mpa=0.02297"]),
        # the iso-eta* line eta* = 0.1 at N = 2000, two seeds: the collapse against size
        ("iso_eta_star.toml", "iso_eta_star_n2000.h5",
         ["--set", "n_particles=2000", "--only", "seed=1", "--only", "seed=2",
          *[arg for sc in ISO_LINE for arg in ("--only", f"sigma_c_mpa={sc}")]]),
        ("size_trend.toml", "size_trend.h5", ["--only", "n_particles=5000",
                                              "--only", 'dtype="float64"',
                                              "--only", "seed=1"]),
    ],
    [
        ("reference_size.toml", "reference_size.h5", [
            "--only", "sigma_c_mpa=118.0", "--only", "sigma_c_mpa=400.0",
            "--only", "sigma_c_mpa=3.031"]),
        # seed 2 where a run costs minutes: the plateau at p = 0.1 and 1, the soft end
        ("reference_size.toml", "reference_size.h5", [
            "--set", "seed=2", "--only", "sigma_c_mpa=118.0", "--only", "pressure_mpa=0.1",
            "--only", "pressure_mpa=1.0"]),
        ("reference_size.toml", "reference_size.h5", [
            "--set", "seed=2", "--only", "sigma_c_mpa=3.031", "--only", "sigma_e_mpa=500.0",
            "--only", "sigma_e_mpa=2236.0"]),
        ("reference_size.toml", "reference_size.h5", ["--set", "seed=2"]),
    ],
]


def run_queue(index: int, cores: list[int]) -> int:
    """Run one queue's pieces in order on one core; returns the first failing exit code."""
    core = cores[index % len(cores)]
    os.sched_setaffinity(0, {core})  # the sweep's worker pins to the one core it may use
    worst = 0
    for sweep, out, extra in QUEUES[index]:
        cmd = ["jaxcompact", "sweep", str(ROOT / "sweeps" / sweep), "--out",
               str(DATA / out), "--workers", "1", "--order", "file", *extra]
        print("+", " ".join(cmd), flush=True)
        code = subprocess.call(cmd)
        if code == 2:  # bad input: the rest of the queue would fail the same way
            return code
        worst = worst or code
    return worst


def run(args) -> int:
    cores = sorted(os.sched_getaffinity(0))
    queues = [args.queue] if args.queue is not None else list(range(len(QUEUES)))
    if len(queues) == 1:
        return run_queue(queues[0], cores)
    children = []
    for q in queues:
        pid = os.fork()
        if pid == 0:
            os._exit(run_queue(q, cores))
        children.append(pid)
    codes = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in children]
    return max(codes)


#: The deciding points: (label, sigma_c, p, sigma_e) [MPa].
POINTS = [
    ("dense", 0.02297, 0.1, 1e4),
    ("plateau p = 0.01", 118.0, 0.01, 1e4),
    ("plateau p = 0.1", 118.0, 0.1, 1e4),
    ("plateau p = 1", 118.0, 1.0, 1e4),
    ("loosest", 400.0, 0.01, 1e4),
] + [(f"sigma_c = 3.03, sigma_e = {se:g}", 3.031, 0.1, se)
     for se in (500.0, 2236.0, 1e4, 44720.0, 2e5)]
#: Where each size's runs are: N -> (files, dtype).  N = 500 is the main grid (seed 1)
#: with the iso-eta* campaign's three seeds of the stiffness series.
SOURCES = {
    500: (["table1_cpu_p0.h5", "iso_eta_star.h5"], "float64"),
    2000: (["size_trend.h5"], "float64"),
    5000: (["size_trend.h5"], "float64"),
    17657: (["reference_size.h5", "reference_size_dense.h5"], ("float32", "float64")),
}
#: The regime map's runs of the default regime at N = 500 and 2000 (two seeds each).
REGIME = {500: ["regime_agitation_p0_s1.h5", "regime_agitation_p0_s2.h5"],
          2000: ["regime_agitation_p0_n2000_s1.h5", "regime_agitation_p0_n2000_s2.h5"]}
E_I = 1.72


def _close(a, b) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-3)


def _load(names) -> list[dict]:
    from jaxcompact.store import first_copies, read_runs

    held = [read_runs(DATA / name) for name in names if (DATA / name).exists()
            or (DATA / (name + ".parts")).exists()]
    runs, _ = first_copies(held)
    return [run["attrs"] for run in runs.values()]


def _at(runs, n, dtype, sigma_c, p, sigma_e) -> list[dict]:
    dtypes = (dtype,) if isinstance(dtype, str) else dtype
    found = [a for a in runs if a.get("n_particles") == n and a.get("dtype") in dtypes
             and a.get("status") == "done" and _close(a["sigma_c_mpa"], sigma_c)
             and _close(a["pressure_mpa"], p) and _close(a["sigma_e_mpa"], sigma_e)]
    return sorted(found, key=lambda a: a["seed"])  # derived rows pair seeds by position


def _cell(values, converged) -> str:
    """Mean, with +- half the seeds' range for two or more; * where a run hit its cap."""
    if not values:
        return "—"
    mean = float(np.mean(values))
    text = f"{mean:.3f}"
    if len(values) > 1:
        text += f" ± {0.5 * float(np.ptp(values)):.3f}"
    return text + ("*" if not all(converged) else "")


def _measures(runs_by_n) -> dict:
    """{label: {N: {key: (values, converged)}}} for the points' e, Z, Z+, Z-."""
    out: dict = {}
    for label, sc, p, se in POINTS:
        out[label] = {}
        for n, (runs, dtype) in runs_by_n.items():
            found = _at(runs, n, dtype, sc, p, se)
            out[label][n] = {k: ([a[k] for a in found], [bool(a["converged"]) for a in found])
                             for k in ("void_ratio", "Z", "Z_plus", "Z_minus")}
    return out


def _derived(m, n) -> dict[str, tuple[list, list]]:
    """The opening table's derived rows at size n, per seed where the seeds pair up."""
    def e(label):
        return m[label][n]["void_ratio"]

    def combine(fn, *labels):
        series = [e(label) for label in labels]
        k = min(len(v) for v, _ in series)
        values = [fn(*(v[i] for v, _ in series)) for i in range(k)]
        return values, [all(c[i] for _, c in series) for i in range(k)]

    soft, stiff = "sigma_c = 3.03, sigma_e = 500", "sigma_c = 3.03, sigma_e = 200000"
    return {
        "relative fall (e_max(0.01) - e_max(1)) / (e_max(0.01) - e_min)": combine(
            lambda a, b, c: (a - b) / (a - c), "plateau p = 0.01", "plateau p = 1", "dense"),
        "stiffness effect e(sigma_e = 500) - e(2e5) at sigma_c = 3.03, p = 0.1": combine(
            lambda a, b: a - b, soft, stiff),
        "loosest state against e_i = 1.72": combine(lambda a: a - E_I, "loosest"),
    }


def _regime_times() -> dict:
    """{(N, label): [t_w/t_agg per seed]} for the two loose points."""
    out: dict = {}
    for n, names in REGIME.items():
        runs = _load(names)
        for label, sc, p, se in POINTS[1:5:3]:
            found = [a for a in runs if a.get("n_particles") == n and _close(a["sigma_c_mpa"], sc)
                     and _close(a["pressure_mpa"], p) and _close(a["sigma_e_mpa"], se)]
            out[(n, label)] = [a.get("wall_over_aggregation", math.nan) for a in found]
    for n in (5000, 17657):
        runs, dtype = SOURCES[n][0], SOURCES[n][1]
        held = _load(runs)
        for label, sc, p, se in POINTS[1:5:3]:
            out[(n, label)] = [a.get("wall_over_aggregation", math.nan)
                               for a in _at(held, n, dtype, sc, p, se)]
    return out


def table(args) -> int:
    runs_by_n = {n: (_load(files), dtype) for n, (files, dtype) in SOURCES.items()}
    m = _measures(runs_by_n)
    # a size with no run yet gets no column
    sizes = [n for n in SOURCES if any(m[label][n]["void_ratio"][0] for label, *_ in POINTS)]
    head = "| | " + " | ".join(f"N = {n}" for n in sizes) + " |"
    rule = "|---|" + "---|" * len(sizes)
    print("Void ratio e of the deciding points (mean ± half the seeds' range; * a run at "
          "its cap):\n")
    print(head + "\n" + rule)
    for label, *_ in POINTS:
        print(f"| {label} | " + " | ".join(_cell(*m[label][n]["void_ratio"]) for n in sizes)
              + " |")
    derived = {n: _derived(m, n) for n in sizes}
    for row in derived[sizes[0]]:
        print(f"| {row} | " + " | ".join(_cell(*derived[n][row]) for n in sizes) + " |")
    print("\nZ, Z+, Z- at the plateau point sigma_c = 118, p = 0.1 and the dense point:\n")
    print(head + "\n" + rule)
    for label in ("plateau p = 0.1", "dense"):
        for key, name in (("Z", "Z"), ("Z_plus", "Z+"), ("Z_minus", "Z-")):
            print(f"| {name}, {label} | " + " | ".join(_cell(*m[label][n][key]) for n in sizes)
                  + " |")
    print("\nThe order of arrival at the loose points: t_w/t_agg (wall travel over "
          "aggregation; above 1, the particles aggregate first), per seed:\n")
    times = _regime_times()
    print(head + "\n" + rule)
    for label in ("plateau p = 0.01", "loosest"):
        print(f"| {label} | " + " | ".join(
            ", ".join(f"{v:.2f}" for v in times.get((n, label), [])) or "—" for n in sizes)
              + " |")
    print("\nfloat32 minus float64 at N = 2000, seeds 1 and 2 (float64's seed spread in "
          "brackets):\n")
    runs = runs_by_n[2000][0]
    keys = ("void_ratio", "Z", "Z_plus", "Z_minus")
    print("| point | " + " | ".join(("e" if k == "void_ratio" else k.replace("_plus", "+")
                                      .replace("_minus", "-")) for k in keys) + " |")
    print("|---|" + "---|" * len(keys))
    for label, sc, p, se in POINTS:
        single = {dt: {a["seed"]: a for a in _at(runs, 2000, dt, sc, p, se)}
                  for dt in ("float32", "float64")}
        seeds = sorted(set(single["float32"]) & set(single["float64"]))
        if not seeds:
            continue
        cells = []
        for key in keys:
            diff = [single["float32"][s][key] - single["float64"][s][key] for s in seeds]
            spread = [a[key] for a in single["float64"].values()]
            cells.append(", ".join(f"{d:+.3f}" for d in diff)
                         + (f" ({np.ptp(spread):.3f})" if len(spread) > 1 else ""))
        print(f"| {label} | " + " | ".join(cells) + " |")
    return 0


def figure(args) -> int:
    """docs/figures/size_trend.png: the stiffness series and the plateau against N."""
    from matplotlib.figure import Figure

    runs_by_n = {n: (_load(files), dtype) for n, (files, dtype) in SOURCES.items()}
    m = _measures(runs_by_n)
    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    left, right = fig.subplots(1, 2)
    for ax, labels, x_of, xlabel, title in (
            (left, [p for p in POINTS if p[0].startswith("sigma_c = 3.03")],
             lambda p: p[3], r"$\sigma_e$ [MPa]", r"stiffness series, $\sigma_c$ = 3.03, p = 0.1"),
            (right, [p for p in POINTS if p[0].startswith("plateau")],
             lambda p: p[2], "p [MPa]", r"plateau, $\sigma_c$ = 118, $\sigma_e$ = 10$^4$")):
        for n in SOURCES:
            xs, ys, es = [], [], []
            for point in labels:
                values, _ = m[point[0]][n]["void_ratio"]
                if values:
                    xs.append(x_of(point))
                    ys.append(np.mean(values))
                    es.append(0.5 * np.ptp(values) if len(values) > 1 else 0.0)
            if xs:
                ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=f"N = {n}")
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("void ratio e")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8, frameon=False)
    out = ROOT / "docs" / "figures" / "size_trend.png"
    fig.savefig(out, dpi=120)
    print(f"written {out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run (or resume) the campaigns")
    r.add_argument("--queue", type=int, choices=range(len(QUEUES)), default=None)
    r.set_defaults(func=run)
    sub.add_parser("table", help="print the tables of docs/reproduction.md").set_defaults(
        func=table)
    sub.add_parser("figure", help="draw docs/figures/size_trend.png").set_defaults(
        func=figure)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
