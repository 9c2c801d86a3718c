"""The package's cell-sorted list build against jax-md's Dense update, on a real compaction.

    python benchmarks/list_build.py [--n 17657] [--dtype float32] [--stage 3000]
        [--repeats 15]

The stiffness pair's soft point of ``sweeps/finite_size.toml`` advances ``--stage`` steps
from a fresh packing; at its positions both builders make the Dense list of the run's
cutoff (1 + skin) on the run's cell grid, compiled on their own and timed interleaved as
medians over ``--repeats``.  It prints both times, the widths, and how many rows hold
other partners (a pair at exactly the cutoff can fall on either side in float32).
Run it on a quiet machine, one pinned single-threaded process:
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/list_build.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from large_n_breakdown import soft_point

from jaxcompact.neighbors import BOX_MARGIN, jax_md
from jaxcompact.simulation import Compaction


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--stage", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    c = Compaction(soft_point(args.n, args.dtype))
    c.advance_steps(args.stage)
    x = c.state.positions
    partition, space = jax_md("partition", "space")
    displacement, _ = space.free()
    theirs = partition.neighbor_list(
        displacement, jnp.asarray(np.asarray(c.box0) * (1.0 + 2.0 * BOX_MARGIN)),
        r_cutoff=1.0 + c.skin, dr_threshold=0.0, capacity_multiplier=1.25,
        format=partition.NeighborListFormat.Dense).allocate(x)
    ours = c.neighbor_fns.allocate(x)
    update = jax.jit(lambda nbrs, y: nbrs.update(y))
    lists = {"jax-md Dense update": theirs, "cell-sorted build (the package's)": ours}
    built = {name: update(nbrs, x) for name, nbrs in lists.items()}
    times = {name: [] for name in lists}
    for _ in range(args.repeats):
        for name, nbrs in lists.items():
            started = time.perf_counter()
            jax.block_until_ready(update(nbrs, x))
            times[name].append(time.perf_counter() - started)
    a, b = (np.asarray(v.idx) for v in built.values())
    n = a.shape[0]
    differ = sum(set(a[i][a[i] < n]) != set(b[i][b[i] < n]) for i in range(n))
    print(f"N = {n}, {args.dtype}, step {args.stage}, cutoff {1.0 + c.skin:g} d; rows whose "
          f"partners differ: {differ}")
    print("| builder | width | ms per build |")
    print("|---|---:|---:|")
    for name in lists:
        print(f"| {name} | {built[name].idx.shape[1]} | "
              f"{1e3 * sorted(times[name])[args.repeats // 2]:.1f} |")


if __name__ == "__main__":
    main()
