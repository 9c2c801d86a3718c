"""Particle-steps per second of one system, beside LAMMPS on the same scene and machine.

    python benchmarks/throughput.py [--sizes 2000 17657] [--steps 2000] [--no-lammps]
        [--damping-velocity half_step predicted]

Prints a table: N, dtype, damping scheme, ms/step, M particle-steps/s, neighbour-list
share, rebuilds, and LAMMPS gran/hooke/history/omp (1 thread) measured in the same run.
The peers' scene uses LAMMPS's half-step damping; "predicted" times the project's default
scheme on the same scene.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from peer_scene import lammps_available, reduced_configuration, run_lammps, scene_keys  # noqa: E402

from jaxcompact.scene import Scene  # noqa: E402


def measure(n: int, dtype: str, steps: int, damping_velocity: str = "half_step") -> dict:
    import jax

    from jaxcompact.neighbors import remap_history
    from jaxcompact.simulation import Compaction

    keys = dict(scene_keys(n, dtype), damping_velocity=damping_velocity)
    sim = Compaction(Scene.from_dict(keys), configuration=reduced_configuration(n))
    sim.advance_steps(50)  # compile
    jax.block_until_ready(sim.state.positions)
    rebuilds0, started = sim.rebuilds, time.perf_counter()
    sim.advance_steps(steps)
    jax.block_until_ready(sim.state.positions)
    elapsed = time.perf_counter() - started
    rebuilds = sim.rebuilds - rebuilds0

    @jax.jit
    def rebuild(nbrs, positions, history):
        fresh = nbrs.update(positions)
        return fresh, remap_history(nbrs.idx, fresh.idx, history)

    out = rebuild(sim.neighbors, sim.state.positions, sim.state.history)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(5):
        out = rebuild(sim.neighbors, sim.state.positions, sim.state.history)
    jax.block_until_ready(out)
    per_rebuild = (time.perf_counter() - t0) / 5
    return {"ms_per_step": 1e3 * elapsed / steps, "mps": n * steps / elapsed / 1e6,
            "nbr_share": rebuilds * per_rebuild / elapsed, "rebuilds": rebuilds,
            "capacity": int(sim.neighbors.idx.shape[1]),
            "contacts": len(sim.pair_contacts()["i"]) * 2 / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 17657])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--no-lammps", action="store_true")
    parser.add_argument("--damping-velocity", nargs="+", default=["half_step"],
                        choices=("half_step", "predicted"))
    args = parser.parse_args()
    import jax

    print(f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} cores visible")
    use_lammps = not args.no_lammps and lammps_available()
    print(f"{'N':>6} {'dtype':>8} {'damping':>9} {'ms/step':>9} {'M p-steps/s':>12} "
          f"{'nbr share':>10} {'rebuilds':>8} {'slots':>5} {'Z':>5} {'LAMMPS M/s':>11} "
          f"{'ratio':>6}")
    for n in args.sizes:
        lammps_mps = np.nan
        if use_lammps:
            lammps_mps = n * args.steps / run_lammps(n, args.steps) / 1e6
        for dtype, scheme in ((d, v) for d in args.dtypes for v in args.damping_velocity):
            r = measure(n, dtype, args.steps, scheme)
            print(f"{n:>6} {dtype:>8} {scheme:>9} {r['ms_per_step']:>9.2f} {r['mps']:>12.2f} "
                  f"{100 * r['nbr_share']:>9.1f}% {r['rebuilds']:>8d} {r['capacity']:>5d} "
                  f"{r['contacts']:>5.2f} {lammps_mps:>11.2f} {r['mps'] / lammps_mps:>6.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
