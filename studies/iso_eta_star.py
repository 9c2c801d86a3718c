"""The tables of docs/reproduction.md, "Along iso-eta* lines": does e depend on eta* alone,
and does the particles' overlap explain what is left of sigma_e at fixed eta*
(sweeps/iso_eta_star.toml).

    python studies/iso_eta_star.py [--file data/iso_eta_star.h5]   (prints markdown tables)

The campaign (p = 0.1 MPa, N = 500, float64, seeds 1-3) runs three iso-eta* lines,
eta* = sigma_c / sqrt(p sigma_e) = 0.03, 0.1 and 0.3, and the iso-eta line
sigma_c = 3.031 MPa (eta = 30.31), each at sigma_e = 500, 2236, 1e4, 44720 and 2e5 MPa.
Failed and unconverged runs are counted and left out.  For each line:

1. e, Z, Z+ and Z-: mean and seed standard deviation at each sigma_e; the least-squares
   slope against log10(sigma_e) over all runs of the line (each seed a point) with its
   standard error, and the slope in units of the pooled seed standard deviation.  If e is
   a function of eta* alone, an iso-eta* line is flat; the iso-eta line is expected to
   fall (stiffer particles denser at fixed eta, the reference's finding 1).
2. The overlap <delta>/d of the final particle-particle contacts, from the final
   positions (delta = d - |x_i - x_j|), with the force law's (f_n + f_c) / k_n / d as a
   cross-check (at rest the viscous term vanishes), against sigma_c/sigma_e (the bonded
   pair's equilibrium overlap f_c/k_n in diameters) and p/sigma_e; and the fit
   <delta>/d = a sigma_c/sigma_e + b p/sigma_e over all runs.
3. The overlap-corrected void ratio e_rigid = (1 + e) / (1 - <delta>/d)^3 - 1 (the same
   packing of rigid spheres, larger by d / (d - <delta>) in every direction), its slope
   beside that of e, and the share of the change of e from sigma_e = 2e5 to 500 that the
   correction removes; and both slopes again without the soft end (sigma_e = 500).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from jaxcompact.store import read_runs

ETA_STARS = (0.03, 0.1, 0.3)
ISO_ETA_SIGMA_C = 3.031
SOFT, STIFF = 500.0, 200000.0
QUANTITIES = (("e", "e"), ("Z", "Z"), ("Z_plus", "Z+"), ("Z_minus", "Z-"))


def line_of(a) -> str | None:
    """The line a run belongs to: "eta* = 0.03" ... or "eta = 30.31"; None otherwise."""
    sc, p, se = a["sigma_c_mpa"], a["pressure_mpa"], a["sigma_e_mpa"]
    if not math.isclose(p, 0.1, rel_tol=1e-3):
        return None
    if math.isclose(sc, ISO_ETA_SIGMA_C, rel_tol=1e-3):
        return f"eta = {ISO_ETA_SIGMA_C / p:.2f}"
    eta_star = sc / math.sqrt(p * se)
    for target in ETA_STARS:
        if math.isclose(eta_star, target, rel_tol=5e-3):
            return f"eta* = {target:g}"
    return None


def overlaps(run) -> tuple[float, float]:
    """<delta>/d of the final contacts: from the positions, and from (f_n + f_c) / k_n."""
    a, final = run["attrs"], run["final"]
    d = float(a["diameter_m"])
    contacts = final["contacts"]
    i, j = contacts[:, 0].astype(int), contacts[:, 1].astype(int)
    x = final["positions"]
    geometric = d - np.linalg.norm(x[i] - x[j], axis=1)
    f_c = a["sigma_c_mpa"] * 1e6 * d * d
    k_n = a["sigma_e_mpa"] * 1e6 * d
    from_force = (contacts[:, 2] + f_c) / k_n
    return float(geometric.mean() / d), float(from_force.mean() / d)


def load(path):
    """{line: [row]} with one row per converged run, and the counts left out."""
    lines: dict[str, list[dict]] = {}
    left_out = {"failed": 0, "unconverged": 0, "not on a line": 0}
    total = 0
    for _, run in read_runs(path).items():
        a = run["attrs"]
        total += 1
        line = line_of(a)
        if line is None:
            left_out["not on a line"] += 1
            continue
        if a.get("status") != "done":
            left_out["failed"] += 1
            continue
        if not a.get("converged", False):
            left_out["unconverged"] += 1
            continue
        if "final" not in run or "contacts" not in run["final"]:
            raise SystemExit(f"{path}: run without final contacts (sweep with "
                             "--configurations)")
        geometric, from_force = overlaps(run)
        e = float(a["void_ratio"])
        row = {"sigma_c": float(a["sigma_c_mpa"]), "sigma_e": float(a["sigma_e_mpa"]),
               "p": float(a["pressure_mpa"]), "seed": int(a["seed"]), "e": e,
               "Z": float(a["Z"]), "Z_plus": float(a["Z_plus"]),
               "Z_minus": float(a["Z_minus"]), "delta": geometric, "delta_f": from_force,
               "e_rigid": (1.0 + e) / (1.0 - geometric) ** 3 - 1.0}
        lines.setdefault(line, []).append(row)
    return lines, left_out, total


def slope(rows, key) -> tuple[float, float, float]:
    """Least-squares slope of key against log10(sigma_e) over the runs, its standard error,
    and the pooled seed standard deviation at fixed sigma_e."""
    x = np.log10([r["sigma_e"] for r in rows])
    y = np.array([r[key] for r in rows])
    if len(set(x)) < 2:
        return math.nan, math.nan, math.nan
    b, c = np.polyfit(x, y, 1)
    ssr = float(np.sum((y - (b * x + c)) ** 2))
    sxx = float(np.sum((x - x.mean()) ** 2))
    se = math.sqrt(ssr / (len(x) - 2) / sxx) if len(x) > 2 else math.nan
    groups = [y[x == v] for v in set(x)]
    dof = sum(len(g) - 1 for g in groups)
    pooled = (math.sqrt(sum(float(np.sum((g - g.mean()) ** 2)) for g in groups) / dof)
              if dof else math.nan)
    return float(b), se, pooled


def by_sigma_e(rows):
    out: dict[float, list[dict]] = {}
    for r in rows:
        out.setdefault(r["sigma_e"], []).append(r)
    return dict(sorted(out.items()))


def _ms(values) -> str:
    values = np.asarray(values, float)
    if len(values) < 2:
        return f"{values.mean():.4f}"
    return f"{values.mean():.4f} ± {values.std(ddof=1):.4f}"


def table_quantities(lines) -> None:
    sigma_es = sorted({r["sigma_e"] for rows in lines.values() for r in rows})
    for key, name in QUANTITIES:
        print(f"\n### {name} along each line (mean ± seed sd, n)\n")
        print("| line | " + " | ".join(f"sigma_e = {s:g}" for s in sigma_es)
              + f" | slope d{name}/dlog10(sigma_e) ± se | slope / seed sd |")
        print("|---" * (len(sigma_es) + 3) + "|")
        for line, rows in lines.items():
            groups = by_sigma_e(rows)
            cells = [f"{_ms([r[key] for r in groups[s]])} ({len(groups[s])})"
                     if s in groups else "-" for s in sigma_es]
            b, se, pooled = slope(rows, key)
            print(f"| {line} | " + " | ".join(cells)
                  + f" | {b:+.4f} ± {se:.4f} | {b / pooled:+.2f} |")


def table_overlap(lines) -> None:
    print("\n### Overlap of the final contacts, <delta>/d (mean over the seeds)\n")
    everything = [r for rows in lines.values() for r in rows]
    design = np.array([[r["sigma_c"] / r["sigma_e"], r["p"] / r["sigma_e"]]
                       for r in everything])
    target = np.array([r["delta"] for r in everything])
    (a, b), *_ = np.linalg.lstsq(design, target, rcond=None)
    print("| line | sigma_e | sigma_c/sigma_e | p/sigma_e | <delta>/d geometric | "
          "(f_n + f_c)/k_n/d | fit / measured |")
    print("|---" * 7 + "|")
    for line, rows in lines.items():
        for s, group in by_sigma_e(rows).items():
            sc = group[0]["sigma_c"]
            geo = np.mean([r["delta"] for r in group])
            force = np.mean([r["delta_f"] for r in group])
            fit = a * sc / s + b * group[0]["p"] / s
            print(f"| {line} | {s:g} | {sc / s:.3e} | {group[0]['p'] / s:.3e} | "
                  f"{geo:.3e} | {force:.3e} | {fit / geo:.3f} |")
    print(f"\nFit over {len(everything)} runs: <delta>/d = {a:.3f} sigma_c/sigma_e + "
          f"{b:.3f} p/sigma_e")


def change(groups, key) -> float:
    """Mean of key at sigma_e = 2e5 less its mean at sigma_e = 500."""
    return float(np.mean([r[key] for r in groups[STIFF]])
                 - np.mean([r[key] for r in groups[SOFT]]))


def table_rigid(lines) -> None:
    print("\n### Overlap-corrected void ratio e_rigid = (1 + e)/(1 - <delta>/d)^3 - 1\n")
    sigma_es = sorted({r["sigma_e"] for rows in lines.values() for r in rows})
    print("| line | " + " | ".join(f"sigma_e = {s:g}" for s in sigma_es)
          + " | slope of e ± se | slope of e_rigid ± se | e(2e5) - e(500) | "
          "e_rigid(2e5) - e_rigid(500) | share removed |")
    print("|---" * (len(sigma_es) + 6) + "|")
    for line, rows in lines.items():
        groups = by_sigma_e(rows)
        cells = [_ms([r["e_rigid"] for r in groups[s]]) if s in groups else "-"
                 for s in sigma_es]
        b, se, _ = slope(rows, "e")
        br, ser, _ = slope(rows, "e_rigid")
        if SOFT in groups and STIFF in groups:
            de, der = change(groups, "e"), change(groups, "e_rigid")
            ends = f"{de:+.4f} | {der:+.4f} | {(de - der) / de:+.2f}"
        else:
            ends = "- | - | -"
        print(f"| {line} | " + " | ".join(cells)
              + f" | {b:+.4f} ± {se:.4f} | {br:+.4f} ± {ser:.4f} | {ends} |")
    print("\nshare removed = (change of e - change of e_rigid) / change of e: 1 where the "
          "overlap explains the change, 0 where it explains none, < 0 where the "
          "correction widens it.")
    print("\nThe same slopes without the soft end (sigma_e >= 2236 MPa):\n")
    print("| line | slope of e ± se | slope of e_rigid ± se |")
    print("|---|---|---|")
    for line, rows in lines.items():
        stiff = [r for r in rows if r["sigma_e"] > SOFT]
        b, se, _ = slope(stiff, "e")
        br, ser, _ = slope(stiff, "e_rigid")
        print(f"| {line} | {b:+.4f} ± {se:.4f} | {br:+.4f} ± {ser:.4f} |")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--file", default="data/iso_eta_star.h5")
    args = parser.parse_args(argv)
    lines, left_out, total = load(args.file)
    lines = dict(sorted(lines.items(), key=lambda kv: (kv[0].startswith("eta ="), kv[0])))
    used = sum(len(rows) for rows in lines.values())
    print(f"{args.file}: {total} runs, {used} used; left out: "
          + ", ".join(f"{n} {why}" for why, n in left_out.items()))
    table_quantities(lines)
    table_overlap(lines)
    table_rigid(lines)


if __name__ == "__main__":
    main()
