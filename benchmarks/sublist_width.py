"""Contact sub-lists of other widths against the default, on a real compaction.

    python benchmarks/sublist_width.py [--n 17657] [--stages 3000 20000] [--steps 200]
        [--widths 10 11 12] [--repeats 5] [--dtype float64]

The stiffness pair's soft point of ``sweeps/finite_size.toml`` (``--dtype``, from a fresh
packing) advances to each stage; there the same chunk of steps is timed with the default
sub-list width (``contact_width`` of the list's width) and with each fixed width, every
variant compiled on its own and all timed interleaved, as medians over ``--repeats``.  It
prints the list width, the widest row within the contact margin, the sub-lists built and
the fallbacks to the full list of each variant, the largest position difference from the
default's end, and the cost against the default.

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/sublist_width.py
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from contact_sublist import timed
from large_n_breakdown import soft_point

from jaxcompact.forces import pair_geometry
from jaxcompact.integrate import CONTACT_MARGIN, contact_width, make_advance
from jaxcompact.simulation import Compaction


def variants(c: Compaction, widths: list[int]) -> dict:
    """The default advance and one per fixed width (each its own compilation)."""
    fns = {"default": make_advance(c.physics, c.skin)}
    for w in widths:
        fns[f"width {w}"] = make_advance(c.physics, c.skin, width=w)
    return fns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--stages", type=int, nargs="+", default=[3000, 20000])
    parser.add_argument("--steps", type=int, default=200, help="steps timed per stage")
    parser.add_argument("--widths", type=int, nargs="+", default=[10, 11, 12])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", default="float64")
    args = parser.parse_args()
    c = Compaction(soft_point(args.n, args.dtype))
    print(f"N = {args.n}, {args.dtype}; {args.steps} steps per chunk; medians of {args.repeats}; "
          f"{jax.devices()[0].platform}")
    print("| step | M | widest row within the margin | variant | sub-lists (fallbacks) | "
          "max dx (d) | ms/step | / default |")
    print("|---:|---:|---:|---|---:|---:|---:|---:|")
    for stage in args.stages:
        c.advance_steps(stage - int(c.state.step))
        m = c.neighbors.idx.shape[1]
        gap = np.asarray(pair_geometry(c.state.positions, c.neighbors.idx)[0])
        widest = int((gap < CONTACT_MARGIN).sum(0).max())
        fns = variants(c, args.widths)
        chunk = (c.state, c.neighbors, c.params, jnp.asarray(args.steps))
        ends = {k: f(*chunk) for k, f in fns.items()}  # warms up every variant
        jax.block_until_ready(ends)
        done = int(ends["default"][0].step) - int(c.state.step)
        times = {k: [] for k in fns}
        for _ in range(args.repeats):
            for k, f in fns.items():
                times[k].append(timed(f, *chunk))
        base = float(np.median(times["default"]))
        for k in fns:
            info = ends[k][2]
            dx = float(jnp.max(jnp.abs(ends[k][0].positions - ends["default"][0].positions)))
            name = f"default ({contact_width(m)})" if k == "default" else k
            t = float(np.median(times[k]))
            print(f"| {int(c.state.step)} | {m} | {widest} | {name} | {int(info.refreshes)} "
                  f"({int(info.fallbacks)}) | {dx:.1e} | {1e3 * t / done:.2f} | "
                  f"{t / base:.3f} |", flush=True)


if __name__ == "__main__":
    main()
