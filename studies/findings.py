"""The per-finding tables of docs/reproduction.md (the reference study's findings 1-8,
one by one) from a campaign's files:

    python studies/findings.py data/table1_configurations_cpu_p0.h5 data/table1_cpu_p0.h5 \\
        data/damping_cpu_p0.h5 data/wall_mass_cpu_p0.h5 data/initial_void_cpu_p0.h5

Prints, from the stored runs alone (a run id counts once, the first file's copy, and the
families are those of ``jaxcompact fit``):

* finding 1: e of the stiffness pair's column (sigma_c = 3.031, p = 0.1) against sigma_e;
* finding 3: the loosest runs (the largest final e) and every run that ends above its e_i;
* finding 4: Z, Z+ and Z- at eta >= 100 over the rigid, converged main-grid runs;
* finding 5: for every stored copy of a run with its contacts (``--configurations``; a
  family's copy of a main-grid scene may hold them where the main file's does not), the
  tensile share, the tail exponents and the mean compressive force in units of
  f_c = sigma_c d^2;
* findings 6 and 7: e of the wall-mass, initial-void and damping families against their
  lever, beside the main-grid run at the same point (``*``: at the step cap, not
  converged).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from jaxcompact.scaling import campaign_table
from jaxcompact.scene import RIGID_LIMIT, InputError
from jaxcompact.store import first_copies, read_runs

LARGE_ETA = 100.0
FAMILIES = (("wall_mass", "wall_mass_ratio", "finding 6, wall mass"),
            ("initial_void", "initial_void_ratio", "finding 6, initial void ratio"),
            ("damping", "alpha_n", "finding 7, damping"))


def _e(t, i) -> str:
    return f"{t['void_ratio'][i]:.3f}" + ("" if t["converged"][i] else "*")


def _at(t, sigma_c, p):
    return np.isclose(t["sigma_c"], sigma_c, rtol=1e-3) & np.isclose(t["pressure"], p,
                                                                      rtol=1e-3)


def stiffness(t) -> None:
    rows = np.flatnonzero((t["family"] == "main") & _at(t, 3.031, 0.1))
    rows = rows[np.argsort(t["sigma_e"][rows])]
    print("finding 1: sigma_c = 3.031, p = 0.1; e against sigma_e")
    print("  " + (", ".join(f"{t['sigma_e'][i]:g}: {_e(t, i)}" for i in rows)
                  or "no main-grid runs there"))


def _describe(t, i) -> str:
    return (f"{t['sigma_c'][i]:g}, {t['pressure'][i]:g}, {t['sigma_e'][i]:g}, "
            f"m_w/m {t['wall_mass_ratio'][i]:g}, e_i {t['initial_void_ratio'][i]:g}, "
            f"alpha_n {t['alpha_n'][i]:.3f}: {_e(t, i)}")


def loosest(t) -> None:
    order = np.argsort(-t["void_ratio"])
    print("finding 3: the five loosest runs (sigma_c, p, sigma_e in MPa)")
    for i in order[:5]:
        print("  " + _describe(t, i))
    above = [i for i in order if t["void_ratio"][i] > t["initial_void_ratio"][i]]
    print(f"  runs ending above their e_i: {len(above)}")
    for i in above:
        print("    " + _describe(t, i))


def coordination(t) -> None:
    rows = ((t["family"] == "main") & t["converged"]
            & (t["sigma_c"] / t["sigma_e"] <= RIGID_LIMIT) & (t["eta"] >= LARGE_ETA))
    print(f"finding 4: eta >= {LARGE_ETA:g}, {int(rows.sum())} rigid converged main-grid "
          "runs (mean +- standard error; sd)")
    for key in ("Z", "Z_plus", "Z_minus"):
        v = t[key][rows]
        if len(v) > 1:
            print(f"  {key}: {v.mean():.2f} +- {v.std(ddof=1) / math.sqrt(len(v)):.2f}; "
                  f"sd {v.std(ddof=1):.2f}")


def force_pdfs(copies) -> None:
    rows = sorted(copies, key=lambda r: (r["attrs"]["sigma_c_mpa"], r["attrs"]["pressure_mpa"],
                                         r["attrs"]["initial_void_ratio"]))
    print("finding 5: runs with contacts (sigma_c, p, e_i: eta*, tensile share, beta+, "
          "beta-, mean compressive f_n / f_c)")
    for r in rows:
        a = r["attrs"]
        f_n = np.asarray(r["final"]["contacts"])[:, 2] / (a["sigma_c_mpa"] * 1e6
                                                          * a["diameter_m"] ** 2)
        if not len(f_n):
            continue
        eta_star = a["sigma_c_mpa"] / math.sqrt(a["pressure_mpa"] * a["sigma_e_mpa"])
        print(f"  {a['sigma_c_mpa']:g}, {a['pressure_mpa']:g}, {a['initial_void_ratio']:g}: "
              f"{eta_star:.3g}, {100 * np.mean(f_n < 0):.0f} %, {a['beta_plus']:.1f}, "
              f"{a['beta_minus']:.1f}, {f_n[f_n > 0].mean():.3g}")


def family(t, name: str, key: str, label: str) -> None:
    members = np.flatnonzero(t["family"] == name)
    if not len(members):
        return
    points = sorted({(t["sigma_c"][i], t["pressure"][i], t["sigma_e"][i]) for i in members})
    table = {}
    for sigma_c, p, sigma_e in points:
        here = (_at(t, sigma_c, p) & np.isclose(t["sigma_e"], sigma_e, rtol=1e-3)
                & np.isin(t["family"], ["main", name]))
        table[(sigma_c, p, sigma_e)] = {round(float(t[key][i]), 3): i for i in np.flatnonzero(here)}
    levels = sorted({v for row in table.values() for v in row})
    print(f"{label}: e at {key} = " + ", ".join(f"{v:g}" for v in levels))
    for (sigma_c, p, sigma_e), row in table.items():
        cells = [_e(t, row[v]) if v in row else "-" for v in levels]
        print(f"  {sigma_c:g}, {p:g}, {sigma_e:g}: " + ", ".join(cells))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+")
    args = parser.parse_args(argv)
    try:
        held = [read_runs(path) for path in args.files]
    except InputError as err:
        print(f"findings: error: {err}", file=sys.stderr)
        return 2
    runs, _ = first_copies(held)
    done = {rid: r for rid, r in runs.items() if r["attrs"].get("status") == "done"}
    if not done:
        print(f"findings: error: {', '.join(args.files)} hold(s) no done runs", file=sys.stderr)
        return 2
    t = campaign_table(done)
    print(f"{len(done)} done runs")
    stiffness(t)
    loosest(t)
    coordination(t)
    force_pdfs([r for h in held for r in h.values()
                if r["attrs"].get("status") == "done" and "contacts" in r.get("final", {})])
    for name, key, label in FAMILIES:
        family(t, name, key, label)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
