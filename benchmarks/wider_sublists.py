"""The wider contact sub-lists against none, on one state of an N = 500 grid run.

    python benchmarks/wider_sublists.py [--point 0.006778 0.1 44720] [--n 500]
        [--stage 100000] [--steps 10000] [--repeats 5]

One point of the N = 500 main grid (``sweeps/table1_cpu_p0.toml``'s scene, with its stop
rules switched off; ``--n`` for another size) advances to ``--stage``.  From there the
same chunk is timed with the package's advance (the wider sub-lists of
``integrate.wider_widths``) and with none
(``wider=()``: a period whose widest row within the margin overflows the sub-list steps on
the full list), each compiled on its own and timed interleaved, as medians over
``--repeats``.  It prints the list's width, the widest row within the margin, each
variant's sub-list periods and fallbacks, the largest position difference between the two
ends, and the ratio.

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/wider_sublists.py
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxcompact.integrate import CONTACT_MARGIN, contact_width, make_advance, within_margin
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--point", type=float, nargs=3, default=[0.006778, 0.1, 44720.0],
                        metavar=("SIGMA_C", "P", "SIGMA_E"), help="MPa")
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--stage", type=int, default=100_000)
    parser.add_argument("--steps", type=int, default=10_000, help="steps timed per chunk")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    keys = dict(tomllib.loads((ROOT / "sweeps" / "table1_cpu_p0.toml").read_text())["scene"])
    sigma_c, p, sigma_e = args.point
    keys.update(n_particles=args.n, sigma_c_mpa=sigma_c, pressure_mpa=p, sigma_e_mpa=sigma_e,
                stop_ratio=0.0, stationary_window=10**7, max_steps=10**7)
    c = Compaction(Scene.from_dict(keys))
    c.advance_steps(args.stage)
    m = c.neighbors.idx.shape[1]
    place = within_margin(c.state.positions, c.neighbors.idx, CONTACT_MARGIN)[1]
    print(f"N = {args.n}, the grid point sigma_c = {sigma_c:g}, p = {p:g}, "
          f"sigma_e = {sigma_e:g} MPa at "
          f"step {int(c.state.step)}: list {m} slots, sub-list {contact_width(m)}, widest row "
          f"within the margin {int(jnp.max(place[-1])) + 1}; {args.steps} steps per chunk, "
          f"medians of {args.repeats}")
    fns = {"wider sub-lists (the package's)": make_advance(c.physics, c.skin),
           "none (full list)": make_advance(c.physics, c.skin, wider=())}
    chunk = (c.state, c.neighbors, c.params, jnp.asarray(args.steps, jnp.int64))
    ends = {k: f(*chunk) for k, f in fns.items()}  # warms up both
    jax.block_until_ready(ends)
    times = {k: [] for k in fns}
    for _ in range(args.repeats):
        for k, f in fns.items():
            started = time.perf_counter()
            jax.block_until_ready(f(*chunk))
            times[k].append(time.perf_counter() - started)
    done = int(next(iter(ends.values()))[0].step) - int(c.state.step)
    first, second = (e[0].positions for e in ends.values())
    print(f"largest position difference between the two ends: "
          f"{float(jnp.max(jnp.abs(first - second))):.1e} d")
    print("| variant | sub-list periods (fallbacks) | us/step |")
    print("|---|---:|---:|")
    for k in fns:
        info = ends[k][2]
        print(f"| {k} | {int(info.refreshes)} ({int(info.fallbacks)}) | "
              f"{1e6 * np.median(times[k]) / done:.1f} |")
    a, b = (float(np.median(v)) for v in times.values())
    print(f"wider / none: {a / b:.3f}")


if __name__ == "__main__":
    main()
