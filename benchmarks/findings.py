"""The per-finding tables of docs/reproduction.md (SPEC 7) from a campaign's files.

    python benchmarks/findings.py data/table1_configurations_cpu_p0.h5 data/table1_cpu_p0.h5 \\
        data/damping_cpu_p0.h5 data/wall_mass_cpu_p0.h5 data/initial_void_cpu_p0.h5

Prints, from the stored runs alone (a run id counts once, the first file's copy, as in
``jaxcompact fit``):

* finding 1: e of the stiffness pair's column (sigma_c = 3.031, p = 0.1) against sigma_e;
* finding 3: the loosest runs (the largest final e) and every run that ends above its e_i;
* finding 4: Z, Z+ and Z- at eta >= 100 over the rigid, converged main-grid runs;
* finding 5: for every stored copy of a run with its contacts (``--configurations``), the tensile
  share, the tail exponents and the mean compressive force in units of f_c = sigma_c d^2;
* findings 6 and 7: e of the wall-mass, initial-void and damping families against their
  lever (``*``: at the step cap, not converged).
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict

import numpy as np

from jaxcompact.scene import RIGID_LIMIT
from jaxcompact.store import read_runs

MAIN = {"wall_mass_ratio": 96.0, "initial_void_ratio": 1.72}
LARGE_ETA = 100.0


def _close(a, b) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-3)


def load(paths) -> tuple[list[dict], list[dict]]:
    """The done runs, a run id once (the first file's copy), and every stored copy that
    holds its contacts (a family's copy of a main-grid scene may, where the main file's
    does not)."""
    runs: dict[str, dict] = {}
    with_contacts = []
    for path in paths:
        for rid, run in read_runs(path).items():
            runs.setdefault(rid, run)
            if run["attrs"].get("status") == "done" and "contacts" in run.get("final", {}):
                with_contacts.append(run)
    return [r for r in runs.values() if r["attrs"].get("status") == "done"], with_contacts


def _main_grid(a, alpha_main) -> bool:
    return (all(_close(a[k], v) for k, v in MAIN.items())
            and _close(a["alpha_n"], alpha_main))


def _e(a) -> str:
    return f"{a['void_ratio']:.3f}" + ("" if a["converged"] else "*")


def stiffness(runs, alpha_main) -> None:
    rows = sorted((r["attrs"] for r in runs if _main_grid(r["attrs"], alpha_main)
                   and _close(r["attrs"]["sigma_c_mpa"], 3.031)
                   and _close(r["attrs"]["pressure_mpa"], 0.1)),
                  key=lambda a: a["sigma_e_mpa"])
    print("finding 1: sigma_c = 3.031, p = 0.1; e against sigma_e")
    print("  " + ", ".join(f"{a['sigma_e_mpa']:g}: {_e(a)}" for a in rows))


def loosest(runs) -> None:
    attrs = sorted((r["attrs"] for r in runs), key=lambda a: -a["void_ratio"])
    print("finding 3: the five loosest runs (sigma_c, p, sigma_e, m_w/m, e_i, alpha_n: e)")
    for a in attrs[:5]:
        print(f"  {a['sigma_c_mpa']:g}, {a['pressure_mpa']:g}, {a['sigma_e_mpa']:g}, "
              f"{a['wall_mass_ratio']:g}, {a['initial_void_ratio']:g}, "
              f"{a['alpha_n']:.3f}: {_e(a)}")
    above = [a for a in attrs if a["void_ratio"] > a["initial_void_ratio"]]
    print(f"  runs ending above their e_i: {len(above)}")
    for a in above:
        print(f"    {a['sigma_c_mpa']:g}, {a['pressure_mpa']:g}, {a['sigma_e_mpa']:g}, "
              f"m_w/m {a['wall_mass_ratio']:g}, e_i {a['initial_void_ratio']:g}, "
              f"alpha_n {a['alpha_n']:.3f}: {_e(a)}")


def coordination(runs, alpha_main) -> None:
    rows = [r["attrs"] for r in runs if _main_grid(r["attrs"], alpha_main)
            and r["attrs"]["converged"]
            and r["attrs"]["sigma_c_mpa"] / r["attrs"]["sigma_e_mpa"] <= RIGID_LIMIT
            and r["attrs"]["sigma_c_mpa"] / r["attrs"]["pressure_mpa"] >= LARGE_ETA]
    print(f"finding 4: eta >= {LARGE_ETA:g}, {len(rows)} rigid converged main-grid runs "
          "(mean +- standard error; sd)")
    for key in ("Z", "Z_plus", "Z_minus"):
        v = np.array([a[key] for a in rows])
        if len(v) > 1:
            print(f"  {key}: {v.mean():.2f} +- {v.std(ddof=1) / math.sqrt(len(v)):.2f}; "
                  f"sd {v.std(ddof=1):.2f}")


def force_pdfs(runs) -> None:
    rows = sorted(runs,
                  key=lambda r: (r["attrs"]["sigma_c_mpa"], r["attrs"]["pressure_mpa"],
                                 r["attrs"]["initial_void_ratio"]))
    print("finding 5: runs with contacts (sigma_c, p, e_i: eta*, tensile share, beta+, "
          "beta-, mean compressive f_n / f_c)")
    for r in rows:
        a = r["attrs"]
        fc = a["sigma_c_mpa"] * 1e6 * a["diameter_m"] ** 2
        f_n = np.asarray(r["final"]["contacts"])[:, 2] / fc
        if not len(f_n):
            continue
        eta_star = a["sigma_c_mpa"] / math.sqrt(a["pressure_mpa"] * a["sigma_e_mpa"])
        compressive = f_n[f_n > 0]
        print(f"  {a['sigma_c_mpa']:g}, {a['pressure_mpa']:g}, {a['initial_void_ratio']:g}: "
              f"{eta_star:.3g}, {100 * np.mean(f_n < 0):.0f} %, {a['beta_plus']:.1f}, "
              f"{a['beta_minus']:.1f}, {compressive.mean():.3g}")


def family(runs, key: str, label: str, alpha_main) -> None:
    others = {k: v for k, v in MAIN.items() if k != key}
    table: dict[tuple, dict] = defaultdict(dict)
    for r in runs:
        a = r["attrs"]
        if not (all(_close(a[k], v) for k, v in others.items())
                and (key == "alpha_n" or _close(a["alpha_n"], alpha_main))):
            continue
        if not _close(a["sigma_e_mpa"], 1e4):
            continue
        table[(a["sigma_c_mpa"], a["pressure_mpa"])][round(float(a[key]), 3)] = a
    levels = sorted({v for row in table.values() for v in row})
    # a family's points are those run at more than one level of its lever
    points = {k: row for k, row in table.items() if len(row) > 1}
    if not points:
        return
    print(f"{label}: sigma_e = 1e4; e at {key} = " + ", ".join(f"{v:g}" for v in levels))
    for (sigma_c, p), row in sorted(points.items()):
        cells = [_e(row[v]) if v in row else "-" for v in levels]
        print(f"  {sigma_c:g}, {p:g}: " + ", ".join(cells))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--alpha-n", type=float, default=0.2481387786849384,
                        help="the main grid's alpha_n (eps_n = sqrt(0.2))")
    args = parser.parse_args(argv)
    runs, with_contacts = load(args.files)
    print(f"{len(runs)} done runs")
    stiffness(runs, args.alpha_n)
    loosest(runs)
    coordination(runs, args.alpha_n)
    force_pdfs(with_contacts)
    family(runs, "wall_mass_ratio", "finding 6, wall mass", args.alpha_n)
    family(runs, "initial_void_ratio", "finding 6, initial void ratio", args.alpha_n)
    family(runs, "alpha_n", "finding 7, damping", args.alpha_n)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
