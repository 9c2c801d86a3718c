"""The table of docs/sensitivity.md, "Against the campaign and the master curve":
d e / d ln sigma_e three ways on a campaign file.

    python studies/sensitivity_compare.py data/table1_cpu.h5 [--include-unconverged]

The three: central finite differences between neighbouring sigma_e of the campaign (one
seed each), the slope implied by the fitted master curve, -1/2 (e_max - e_min) d e_r / d ln
eta*, and (printed beside them, from studies/sensitivity_ensemble.py --sweep) the ensemble
slope over seeds at chosen points.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("campaign")
    parser.add_argument("--include-unconverged", action="store_true")
    parser.add_argument("--bootstrap", type=int, default=200)
    args = parser.parse_args()
    from jaxcompact.scaling import analyse, sigma_e_slopes
    from jaxcompact.store import read_runs

    analysis = analyse(read_runs(args.campaign), include_unconverged=args.include_unconverged,
                       bootstrap=args.bootstrap)
    slopes = sigma_e_slopes(analysis)
    print(f"{args.campaign}: {len(slopes['fd_slope'])} interior points with both sigma_e "
          f"neighbours usable (include_unconverged = {args.include_unconverged})")
    if analysis.master is None:
        print("no master-curve fit: " + "; ".join(analysis.notes))
    print("| sigma_c | p | sigma_e | eta* | campaign FD | master curve |")
    print("|---:|---:|---:|---:|---:|---:|")
    for k in np.argsort(slopes["eta_star"]):
        print(f"| {slopes['sigma_c'][k]:g} | {slopes['pressure'][k]:g} | "
              f"{slopes['sigma_e'][k]:g} | {slopes['eta_star'][k]:.3g} | "
              f"{slopes['fd_slope'][k]:+.4f} | {slopes['master_slope'][k]:+.4f} |")
    fd, master = slopes["fd_slope"], slopes["master_slope"]
    ok = np.isfinite(fd) & np.isfinite(master)
    if np.sum(ok) >= 3:
        diff = fd[ok] - master[ok]
        print(f"campaign FD - master: mean {diff.mean():+.4f}, rms {np.sqrt(np.mean(diff**2)):.4f}"
              f", correlation {np.corrcoef(fd[ok], master[ok])[0, 1]:.2f} over {np.sum(ok)} "
              "points")
    print(f"campaign FD: mean {np.mean(fd):+.4f}, std {np.std(fd):.4f}")


if __name__ == "__main__":
    main()
