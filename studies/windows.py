"""The analysis on the reference's own windows (docs/reproduction.md, "On the reference's
windows"): the joint fit of e, the collapse exponents and the collapse metrics, over the
whole main grid and over its runs inside the eta and eta* ranges of the reference's
Table 1 (eta in [2.5e-3, 4e4], eta* in [3.5e-5, 31.6]).

    python studies/windows.py data/table1_cpu_p0.h5 [--bootstrap 400] [--include-unconverged]

The full product of the reference's stated ranges spans eta* in [4.5e-6, 179], more than
its table's window: its 220 runs may not have been the full product.  Both fits are
printed side by side, so that a finding that holds only on one of them is seen as such.
"""

from __future__ import annotations

import argparse
import math
import sys

from jaxcompact.scaling import analyse
from jaxcompact.scene import eta, eta_star
from jaxcompact.store import first_copies, read_runs

ETA_WINDOW = (2.5e-3, 4e4)
ETA_STAR_WINDOW = (3.5e-5, 31.6)


def inside(attrs) -> bool:
    e = eta(attrs["sigma_c_mpa"], attrs["pressure_mpa"])
    es = eta_star(attrs["sigma_c_mpa"], attrs["pressure_mpa"], attrs["sigma_e_mpa"])
    return (ETA_WINDOW[0] <= e <= ETA_WINDOW[1]
            and ETA_STAR_WINDOW[0] <= es <= ETA_STAR_WINDOW[1])


def _ci(entry) -> str:
    if entry is None or entry.get("value") is None:
        return "not determined" if entry else "—"
    text = f"{entry['value']:.3g} [{entry['ci_low']:.3g}, {entry['ci_high']:.3g}]"
    return text if entry.get("determined", True) else f"not determined ({text})"


def summary(out) -> dict[str, str]:
    m, law = out["master_curve"], out["e_max_law"]
    rows = {"runs in the table / used in the fits": f"{out['n_runs']} / {out['n_used']}",
            "gamma of e": _ci(out["collapse_exponent"]),
            "gamma of Z+": _ci(out["collapse_exponent_Z_plus"]),
            "gamma of Z-": _ci(out["collapse_exponent_Z_minus"]),
            "e_min": _ci(out["e_min"])}
    if law is not None:
        rows["e_max law: delta_e, C"] = f"{_ci(law['delta_e'])}, {_ci(law['C'])}"
        points = law["points"]
        rows["e_max(p) at p = " + ", ".join(f"{p:g}" for p in points["pressure"])] = ", ".join(
            f"{v:.3f}" for v in points["e_max"])
    if m is not None:
        rows["master curve: rms in e, R^2"] = f"{m['rms_e']:.4f}, {m['r2_e']:.3f}"
    for key in ("void_ratio_vs_eta", "void_ratio_vs_eta_star", "e_r_vs_eta_star",
                "Z_plus_vs_eta", "Z_plus_vs_eta_star", "Z_minus_vs_eta",
                "Z_minus_vs_eta_star"):
        entry = out["collapse"].get(key, {})
        value = entry.get("value")
        rows[f"D({key.replace('_vs_', ' | ')})"] = (
            "—" if value is None or not math.isfinite(value) else f"{value:.3f}")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--bootstrap", type=int, default=400)
    parser.add_argument("--include-unconverged", action="store_true")
    args = parser.parse_args(argv)
    runs, _ = first_copies(read_runs(f) for f in args.files)
    within = {rid: run for rid, run in runs.items() if inside(run["attrs"])}
    print(f"{len(runs)} runs; {len(within)} inside eta in {ETA_WINDOW} and eta* in "
          f"{ETA_STAR_WINDOW}\n", file=sys.stderr)
    fits = [summary(analyse(r, bootstrap=args.bootstrap,
                            include_unconverged=args.include_unconverged).to_json())
            for r in (runs, within)]
    print("| | whole grid | inside the reference's windows |")
    print("|---|---|---|")
    for key in fits[0]:
        print(f"| {key} | {fits[0][key]} | {fits[1].get(key, '—')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
