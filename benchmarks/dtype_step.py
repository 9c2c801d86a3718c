"""A reference-size step in each dtype, on the contact sub-list, on a real compaction.

    python benchmarks/dtype_step.py [--n 17657] [--stages 300 3000] [--steps 200]
        [--dtypes float64 mixed float32] [--repeats 3]

For each dtype, one run of the stiffness pair's soft point of ``sweeps/finite_size.toml``
(the same packing: the packing does not depend on the dtype) advances to each stage; there
the same chunk of steps (the run's own compiled ``advance``, contact sub-list included) is timed
for every dtype, interleaved, as medians over ``--repeats``.  It prints each dtype's list
width, ms/step, its cost against the first dtype, and e at the stage (so that a dtype whose
run has drifted from the others shows it).

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/dtype_step.py
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from contact_sublist import timed
from large_n_breakdown import soft_point

from jaxcompact.measure import void_ratio
from jaxcompact.simulation import Compaction
from jaxcompact.walls import box_lengths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--stages", type=int, nargs="+", default=[300, 3000])
    parser.add_argument("--steps", type=int, default=200, help="steps timed per stage")
    parser.add_argument("--dtypes", nargs="+", default=["float64", "mixed", "float32"])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"N = {args.n}; {args.steps} steps per chunk; medians of {args.repeats}; "
          f"{jax.devices()[0].platform}")
    runs = {dtype: Compaction(soft_point(args.n, dtype)) for dtype in args.dtypes}
    print("| step | dtype | M | e | steps in the chunk | ms/step | / " + args.dtypes[0] + " |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for stage in args.stages:
        chunks = {}
        for dtype, c in runs.items():
            c.advance_steps(stage - int(c.state.step))
            advance = c.advance  # the run's own compiled steps (the default, sub-list included)
            chunk = (c.state, c.neighbors, c.params, jnp.asarray(args.steps))
            end = advance(*chunk)  # warms up, and gives the steps the chunk really ran
            jax.block_until_ready(end)
            chunks[dtype] = (advance, chunk, int(end[0].step) - int(c.state.step))
        times = {dtype: [] for dtype in runs}
        for _ in range(args.repeats):
            for dtype, (advance, chunk, _) in chunks.items():
                times[dtype].append(timed(advance, *chunk))
        base = None
        for dtype, (_, _, done) in chunks.items():
            ms = 1e3 * float(np.median(times[dtype])) / done
            base = ms if base is None else base
            c = runs[dtype]
            e = void_ratio(np.asarray(box_lengths(c.state.walls)), args.n)
            print(f"| {int(c.state.step)} | {dtype} | {c.neighbors.idx.shape[1]} | "
                  f"{e:.4f} | {done} | {ms:.2f} | {ms / base:.2f} |", flush=True)


if __name__ == "__main__":
    main()
