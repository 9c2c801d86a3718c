"""Steps and wall time to the stop test at the corners and centre of the campaign grid.

    python benchmarks/steps_to_converge.py [--sizes 500 2000] [--max-steps 400000]
        [--stop-rule energy|stationary]

The campaign grid (docs/campaigns.md): sigma_c in [2e-3, 4e2] MPa, sigma_e in [5e2, 2e5]
MPa, p in [0.01, 1] MPa; the centre is (1, 1e4, 0.1).  Prints one row per point: steps,
wall time, whether the stop test was met, and the final e and Z.  This table sizes the
campaigns a machine can run.
"""

from __future__ import annotations

import argparse
import itertools
import time

from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction

CORNERS = [(c, p, e) for c, p, e in itertools.product((2e-3, 4e2), (0.01, 1.0), (5e2, 2e5))]
CENTRE = [(1.0, 0.1, 1e4)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--max-steps", type=int, default=400_000)
    parser.add_argument("--stop-rule", default="energy")
    parser.add_argument("--dtype", default="float64")
    parser.add_argument("--points", default="all", choices=["all", "soft"],
                        help="soft: only the sigma_c/sigma_e = 0.8 corners")
    args = parser.parse_args()
    points = CENTRE + CORNERS
    if args.points == "soft":
        points = [pt for pt in points if pt[0] / pt[2] > 0.05]
    print(f"{'N':>5} {'sigma_c':>8} {'p':>5} {'sigma_e':>8} {'eta*':>9} {'steps':>8} "
          f"{'wall s':>7} {'steps/s':>8} {'stop':>10} {'e':>7} {'Z':>6} {'KE/E_el':>9}")
    for n in args.sizes:
        for sigma_c, p, sigma_e in points:
            scene = Scene.from_dict(dict(
                n_particles=n, sigma_c_mpa=sigma_c, pressure_mpa=p, sigma_e_mpa=sigma_e,
                seed=1, max_steps=args.max_steps, series_every=5000, dtype=args.dtype,
                stop_rule=args.stop_rule))
            sim = Compaction(scene)
            sim.advance_steps(10)  # compile outside the timing
            started = time.perf_counter()
            result = sim.run()
            wall = time.perf_counter() - started
            s = result.scalars
            ke, ee = result.series["kinetic_energy"][-1], result.series["elastic_energy"][-1]
            print(f"{n:>5} {sigma_c:>8.3g} {p:>5.2g} {sigma_e:>8.3g} {scene.eta_star:>9.3g} "
                  f"{s['steps']:>8d} {wall:>7.1f} {s['steps'] / wall:>8.0f} "
                  f"{s['stop_reason']:>10} {s['void_ratio']:>7.4f} {s['Z']:>6.3f} "
                  f"{ke / ee if ee > 0 else float('inf'):>9.2e}", flush=True)


if __name__ == "__main__":
    main()
