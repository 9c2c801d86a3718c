"""What a step loop's per-step tests cost: the skin test, the sub-list's drift test and
the energy test, against the bare step, on a real compaction.

    python benchmarks/loop_overhead.py [--n 17657] [--dtype float32] [--stage 3000]
        [--steps 50] [--repeats 9]

The stiffness pair's soft point of ``sweeps/finite_size.toml`` advances ``--stage`` steps;
its contact list (in two tiers, as a run steps it) is then stepped ``--steps`` times in one
compiled loop three ways: a ``fori_loop`` (no test at all), a ``while_loop`` on the step
count alone, and the ``while_loop`` with every test of a run's sub-list period (the step
cap, the energy test, the non-finite test, the next drift against skin/2 for particles and
walls, and against margin/2), with limits that never fire so that every variant takes the
same steps.  Medians over ``--repeats``, interleaved.
Run it on a quiet machine, one pinned single-threaded process:
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/loop_overhead.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from jax import lax
from step_profile import compaction

from jaxcompact import integrate
from jaxcompact.integrate import blown_up, converged, drift_exceeds, next_drift_exceeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--stage", type=int, default=3000)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    args.scene = "soft"
    c, state, sub = compaction(args)
    n = sub.shape[0]
    idx, springs = integrate.split_tiers(sub, state.history, jnp.sum(sub < n, axis=1),
                                         integrate.TIER_WIDTH, integrate.tier_rows(n))
    start = state._replace(history=springs)
    params, physics, k = c.params, c.physics, args.steps

    def step(t):
        return integrate.step(t, idx, params, physics)

    def bare_fori(s):
        return lax.fori_loop(0, k, lambda _, t: step(t), s)

    def bare_while(s):
        limit = s.step + k
        return lax.while_loop(lambda t: t.step < limit, step, s)

    def tested_while(s):
        limit, reference = s.step + k, s.positions

        def running(t):  # limits far beyond reach: the tests run, none fires
            return ((t.step < limit) & ~converged(t, params) & ~blown_up(t)
                    & ~next_drift_exceeds(t, params, physics, 1e9)
                    & ~drift_exceeds(t, params, reference, 1e9))
        return lax.while_loop(running, step, s)

    fns = {name: jax.jit(fn).lower(start).compile() for name, fn in
           (("fori_loop, no test", bare_fori), ("while_loop on the step count", bare_while),
            ("while_loop with every test", tested_while))}
    for name, fn in fns.items():
        taken = int(fn(start).step) - int(start.step)
        if taken != k:
            raise SystemExit(f"{name}: {taken} steps, not {k}")
    times = {name: [] for name in fns}
    for _ in range(args.repeats):
        for name, fn in fns.items():
            started = time.perf_counter()
            jax.block_until_ready(fn(start))
            times[name].append((time.perf_counter() - started) / k)
    base = sorted(times[next(iter(fns))])[args.repeats // 2]
    print(f"N = {n}, {args.dtype}, step {args.stage}, tiered list of {tuple(idx.main.shape)} "
          f"+ {tuple(idx.rest.shape)}")
    print("| loop | ms per step | against the first |")
    print("|---|---:|---:|")
    for name in fns:
        t = sorted(times[name])[args.repeats // 2]
        print(f"| {name} | {1e3 * t:.3f} | {t / base:.3f} |")


if __name__ == "__main__":
    main()
