"""The contact sub-list against the full neighbour list, on real compactions.

    python benchmarks/contact_sublist.py [--n 500 17657] [--stages 300 3000]
        [--steps 2000 200] [--repeats 3]

For each N (the stiffness pair's soft point of ``sweeps/finite_size.toml`` at that size,
float64, from a fresh packing) the run advances to each stage and there times the same
chunk of steps with ``make_advance(..., margin=0)`` (every step on the full list) and with
the default margin (steps on contact sub-lists), interleaved, as medians over
``--repeats``.  It prints the list's width M, the sub-list's width, the widest row within
the margin, the sub-lists built and the periods that fell back to the full list, the
largest position difference between the two ends, and the ratio of their costs.

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/contact_sublist.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from large_n_breakdown import soft_point

from jaxcompact.forces import pair_geometry
from jaxcompact.integrate import CONTACT_MARGIN, contact_width, make_advance
from jaxcompact.simulation import Compaction


def timed(fn, *args) -> float:
    started = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - started


def measure(c: Compaction, steps: int, repeats: int) -> dict:
    state, nbrs, params, physics = c.state, c.neighbors, c.params, c.physics
    n, width = nbrs.idx.shape
    gap = np.asarray(pair_geometry(state.positions, nbrs.idx)[0])
    widest = int((gap < CONTACT_MARGIN).sum(0).max())
    k = jnp.asarray(steps)
    full = make_advance(physics, c.skin, 0.0)
    sub = make_advance(physics, c.skin)
    ends = {name: fn(state, nbrs, params, k) for name, fn in (("full", full), ("sub", sub))}
    jax.block_until_ready(ends)
    times = {"full": [], "sub": []}
    for _ in range(repeats):  # interleaved, so that both see the same machine
        for name, fn in (("full", full), ("sub", sub)):
            times[name].append(timed(fn, state, nbrs, params, k))
    info = ends["sub"][2]
    done = int(ends["full"][0].step) - int(state.step)
    per_step = {name: 1e3 * float(np.median(t)) / done for name, t in times.items()}
    return dict(step=int(state.step), width=width, sub_width=contact_width(width),
                widest=widest, steps=done, refreshes=int(info.refreshes),
                fallbacks=int(info.fallbacks),
                dx=float(jnp.max(jnp.abs(ends["full"][0].positions - ends["sub"][0].positions))),
                full_ms=per_step["full"], sub_ms=per_step["sub"],
                ratio=per_step["sub"] / per_step["full"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[500, 17657])
    parser.add_argument("--stages", type=int, nargs="+", default=[300, 3000])
    parser.add_argument("--steps", type=int, nargs="+", default=[2000, 200],
                        help="steps timed per stage, one value per N")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"margin {CONTACT_MARGIN} d; float64; {jax.devices()[0].platform}")
    print("| N | step | M | sub-list width | widest row within the margin | sub-lists built "
          "(fallbacks) in the chunk | max dx | ms/step full | ms/step sub | sub / full |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, steps in zip(args.n, args.steps, strict=True):
        c = Compaction(soft_point(n, "float64"))
        for stage in args.stages:
            c.advance_steps(stage - int(c.state.step))
            r = measure(c, steps, args.repeats)
            print(f"| {n} | {r['step']} | {r['width']} | {r['sub_width']} | {r['widest']} | "
                  f"{r['refreshes']} ({r['fallbacks']}) in {r['steps']} | {r['dx']:.1e} | "
                  f"{r['full_ms']:.3f} | {r['sub_ms']:.3f} | {r['ratio']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
