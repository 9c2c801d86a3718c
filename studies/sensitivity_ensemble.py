"""The tables of docs/sensitivity.md, "An estimator for a full compaction" (and its
ensemble point against the campaign): the ensemble slope d E[e] / d ln sigma_e of full
compactions at a few resolutions h, with standard errors over seeds (paired runs), beside
the void ratio's seed-to-seed scatter.

    python studies/sensitivity_ensemble.py --n 200 --seeds 8 --h 0.1 0.75
    python studies/sensitivity_ensemble.py [--n 200] [--seeds 8] [--h 0.1 0.75]
        [--sigma-c 1] [--pressure 0.1] [--sigma-e 1e4] [--batch 16]
        [--sweep sweeps/table1_cpu.toml]

h = 0.75 is half the log-spacing of the campaign's sigma_e grid, so that row is the slope a
campaign measures between neighbouring sigma_e (with the seeds paired).  With --sweep the
scene is that campaign's point (its [scene] keys, --n ignored): the seed-1 pair then is
exactly the two neighbouring campaign runs, and the other seeds show how far a one-seed
campaign difference can stray from the expected slope.
"""

from __future__ import annotations

import argparse
import time

from jaxcompact.scene import Scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--h", type=float, nargs="+", default=[0.1, 0.75])
    parser.add_argument("--sigma-c", type=float, default=1.0)
    parser.add_argument("--pressure", type=float, default=0.1)
    parser.add_argument("--sigma-e", type=float, default=1.0e4)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=200000)
    parser.add_argument("--sweep", default=None, help="take the base scene from this sweep")
    args = parser.parse_args()
    from jaxcompact.sensitivity import ensemble_slope

    point = {"sigma_c_mpa": args.sigma_c, "pressure_mpa": args.pressure,
             "sigma_e_mpa": args.sigma_e}
    if args.sweep:
        import tomllib

        base = tomllib.loads(open(args.sweep).read())["scene"]
        scene = Scene.from_dict({**base, **point})
        args.n = scene.n_particles
    else:
        scene = Scene.from_dict({"n_particles": args.n, **point, "seed": 1, "dt_factor": 0.1,
                                 "stationary_window": 10000, "max_steps": args.max_steps})
    print(f"N = {args.n}, sigma_c = {args.sigma_c:g}, p = {args.pressure:g}, sigma_e = "
          f"{args.sigma_e:g} MPa, {args.seeds} seeds, {scene.dtype}, dt_factor "
          f"{scene.dt_factor:g}, stationarity window {scene.stationary_window} steps, cap "
          f"{scene.max_steps} steps")
    print("| h | d E[e] / d ln sigma_e | std. error | mean e | runs converged | wall s |")
    print("|---:|---:|---:|---:|---:|---:|")
    for h in args.h:
        t0 = time.perf_counter()
        out = ensemble_slope(scene, "sigma_e", h=h, seeds=args.seeds, batch=args.batch)
        print(f"| {h:g} | {out.mean:.4f} | {out.stderr:.4f} | {out.void_ratio:.4f} | "
              f"{out.converged}/{2 * args.seeds} | {time.perf_counter() - t0:.0f} |",
              flush=True)
        print("  per seed: " + ", ".join(f"{s:.3f}" for s in out.slopes), flush=True)


if __name__ == "__main__":
    main()
