"""A step on the two-tier contact list against the plain sub-lists, on a real compaction.

    python benchmarks/tiered_list.py [--n 17657] [--dtype float32] [--stage 3000]
        [--rows 0.08 0.1 0.15 0.2] [--tier-width 6] [--steps 50] [--repeats 9]

The stiffness pair's soft point of ``sweeps/finite_size.toml`` (from a fresh packing)
advances ``--stage`` steps; there its contact sub-list (the pairs within 0.05 d of
contact, 12 slots) is stepped ``--steps`` times in one compiled loop as it is, cut to the
10 slots its widest row needs, and split in two tiers (``forces.TieredList``: the first
``--tier-width`` slots of every row, and the further partners of the crowded rows, for a
second tier of each ``--rows`` fraction of N).  The variants are timed interleaved, as
medians over ``--repeats``, and the largest position difference from the 12-slot end is
printed (the tiers sum the same pairs in another order).
Run it on a quiet machine, one pinned single-threaded process:
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/tiered_list.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from jax import lax
from step_profile import compaction

from jaxcompact import integrate
from jaxcompact.forces import TieredList


def step_loops(variants: dict, c, steps: int, repeats: int) -> tuple[dict, dict]:
    """Each variant's ``(state, list)`` stepped ``steps`` times in one compiled loop of
    the compaction ``c``'s step: the ends, and the medians over ``repeats`` of the seconds
    per step, timed interleaved."""
    fns, ends = {}, {}
    for name, (s, idx) in variants.items():
        loop = jax.jit(lambda s, i: lax.fori_loop(
            0, steps, lambda _, t: integrate.step(t, i, c.params, c.physics), s))
        fns[name] = loop.lower(s, idx).compile()
        ends[name] = fns[name](s, idx)
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            started = time.perf_counter()
            jax.block_until_ready(fn(*variants[name]))
            times[name].append((time.perf_counter() - started) / steps)
    return ends, {name: sorted(t)[repeats // 2] for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--stage", type=int, default=3000)
    parser.add_argument("--rows", type=float, nargs="+", default=[0.08, 0.1, 0.15, 0.2])
    parser.add_argument("--tier-width", type=int, default=6)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    args.scene = "soft"
    c, state, sub = compaction(args)
    n, w1 = sub.shape[0], args.tier_width
    count = jnp.sum(sub < n, axis=1)
    widest = int(count.max())
    print(f"N = {n}, {args.dtype}, step {args.stage}: list {tuple(c.neighbors.idx.shape)}, "
          f"sub-list {tuple(sub.shape)}, widest row {widest}, rows with more than {w1}: "
          f"{int(jnp.sum(count > w1))} ({float(jnp.mean(count > w1)):.1%})")
    variants = {f"sub-list, {sub.shape[1]} slots": (state, sub)}
    if widest < sub.shape[1]:
        variants[f"sub-list, {widest} slots"] = (
            state._replace(history=state.history[:, :widest]), sub[:, :widest])
    for fraction in args.rows:
        rows = max(1, int(fraction * n))
        if int(jnp.sum(count > w1)) > rows:
            print(f"second tier of {rows} rows: too short for this stage, skipped")
            continue
        tiers, springs = integrate.split_tiers(sub, state.history, count, w1, rows)
        assert isinstance(tiers, TieredList)
        variants[f"tiers, {w1} + {sub.shape[1] - w1} x {rows} rows"] = (
            state._replace(history=springs), tiers)
    ends, times = step_loops(variants, c, args.steps, args.repeats)
    first = next(iter(ends))
    base = times[first]
    print("| variant | ms per step | against the first | M particle-steps/s | "
          "max position difference |")
    print("|---|---:|---:|---:|---:|")
    for name in ends:
        t = times[name]
        dx = float(jnp.max(jnp.abs(ends[name].positions - ends[first].positions)))
        print(f"| {name} | {1e3 * t:.3f} | {t / base:.3f} | {n / t / 1e6:.2f} | {dx:.1e} |")


if __name__ == "__main__":
    main()
