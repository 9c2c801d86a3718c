"""Where a reference-size step's time goes: one real compaction (the stiffness pair's soft
point of ``sweeps/finite_size.toml``, N = 17 657 by default) measured at several stages.

    python benchmarks/large_n_breakdown.py [--n 17657] [--stages 500 5000 20000]
        [--margins 0.02 0.05 0.1] [--evaluations 50] [--repeats 3] [--dtype float64]

The run advances from a fresh packing to each stage (cumulative step counts) and there
reports, with the stage's list:

* the slots: the list's width M (its capacity: every particle is padded to the most
  crowded one), partners per row within the list (mean, max), the share of the M x N
  slots that are real contacts (gap < 0) and that lie within a margin of contact, and the
  widest row within each margin (the width a contact sub-list of that margin would need);
* XLA's cost analysis of one compiled step and of the pair forces alone: bytes accessed
  and flops, the bytes set against a measured copy bandwidth of this machine (one core);
* timings, medians over ``--repeats`` of ``--evaluations`` calls inside one compiled loop:
  a step, the pair forces with the stage's list, and the pair forces with the list cut to
  the slots within each margin (compacted per row): the most a contact sub-list of that
  margin could save on the pair forces, before the cost of refreshing it;
* the pair forces over blocks of ``--row-blocks`` rows (``lax.map``), the lever "keep a
  block's intermediates in the cache";
* the list rebuilds while the stage ran (their interval in steps) and the cost of one;
* the advance's wall time against its steps times the step's cost: the time outside the
  step loop (rebuilds, chunk ends, measures).

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/large_n_breakdown.py
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxcompact.forces import pair_forces, pair_geometry
from jaxcompact.integrate import step
from jaxcompact.measure import void_ratio
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction
from jaxcompact.walls import box_lengths

ROOT = Path(__file__).resolve().parent.parent


def soft_point(n: int, dtype: str) -> Scene:
    sweep = tomllib.loads((ROOT / "sweeps" / "finite_size.toml").read_text())
    keys = dict(sweep["scene"])
    keys.update(n_particles=n, sigma_c_mpa=3.031, sigma_e_mpa=500.0, dtype=dtype,
                stop_ratio=0.0, max_steps=10**7)
    return Scene.from_dict(keys)


def copy_bandwidth(megabytes: int = 512) -> float:
    """Bytes per second moved (read + write) by a large array copy on this core."""
    a = np.ones(megabytes * 2**20 // 8)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(5):
        started = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - started)
    return 2 * a.nbytes / best


def cost(fn, *args) -> tuple[float, float]:
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(analysis, list):  # older JAX returns one dict per device
        analysis = analysis[0]
    return float(analysis.get("bytes accessed", np.nan)), float(analysis.get("flops", np.nan))


def compacted(idx: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The slots of ``idx`` (N, M) where ``keep``, packed to the left of each row."""
    n = idx.shape[0]
    width = max(int(keep.sum(1).max()), 1)
    order = np.argsort(~keep, axis=1, kind="stable")
    packed = np.take_along_axis(np.where(keep, idx, n), order, axis=1)[:, :width]
    return packed


def timed(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - started)
    return float(np.median(times))


def blocked_pair_forces(state, idx, params, physics, block: int):
    """The pair forces as ``lax.map`` over blocks of ``block`` rows, each block's partners
    gathered from the whole arrays (rows padded to whole blocks with empty rows): the lever
    "keep a block's intermediates in the cache".  Equal to ``pair_forces`` to rounding."""
    from jaxcompact.forces import _pair_rows, contact_params

    positions, velocities, spins = state.positions, state.velocities, state.spins
    n, width = idx.shape
    count = -(-n // block)
    pad = count * block - n
    ids = jnp.minimum(jnp.arange(count * block), n - 1).reshape(count, block)
    slots = jnp.pad(idx, ((0, pad), (0, 0)), constant_values=n).reshape(count, block, width)
    springs = None
    if state.history is not None:
        springs = jnp.pad(state.history, ((0, 0), (0, 0), (0, pad)))
        springs = springs.reshape(3, width, count, block).transpose(2, 0, 1, 3)

    def one(args):
        rows, sl, h = args
        own = (positions[rows], velocities[rows], spins[rows], velocities[rows])
        return _pair_rows(positions, velocities, spins, velocities, own, sl, h,
                          contact_params(params), physics)

    f, _, h, e = lax.map(one, (ids, slots, springs))
    if h is not None:
        h = h.transpose(1, 2, 0, 3).reshape(3, width, count * block)[:, :, :n]
    return f.reshape(count * block, 3)[:n], h, 0.5 * jnp.sum(e)


def evaluations(state, params, physics, count: int, slots, springs, block=None):
    """``count`` pair-force evaluations in one compiled loop (positions nudged each time,
    so that none is hoisted out of the loop)."""
    n = state.positions.shape[0]

    def body(k, carry):
        total, h = carry
        nudged = state._replace(positions=state.positions + 1e-12 * k, history=h)
        if block is None:
            force, _, h, _ = pair_forces(nudged.positions, nudged.velocities, nudged.spins,
                                         slots, h, params, physics, nudged.velocities)
        else:
            force, h, _ = blocked_pair_forces(nudged, slots, params, physics, block)
        return total + force, h

    zeros = jnp.zeros((n, 3), state.positions.dtype)
    return jax.jit(lambda: lax.fori_loop(0, count, body, (zeros, springs)))


def stepping(state, idx, params, physics, count: int):
    return jax.jit(lambda: lax.fori_loop(0, count, lambda k, t: step(t, idx, params, physics),
                                         state))


def measure_stage(c, args, bandwidth, before, rebuilds_before, advance_s, first):
    state, idx = c.state, c.neighbors.idx
    physics, params, evals = c.physics, c.params, args.evaluations
    n, width = idx.shape
    steps = int(state.step) - before
    rebuilds = c.rebuilds - rebuilds_before
    gap = np.asarray(pair_geometry(state.positions, idx)[0]).T  # (N, M)
    listed = np.asarray(idx) < n
    partners = listed.sum(1)
    e = void_ratio(np.asarray(box_lengths(state.walls)), n)
    print(f"\n## stage: step {int(state.step)} (e = {e:.3f})")
    print(f"list width M = {width}; partners per row: mean {partners.mean():.2f}, "
          f"max {partners.max()}; slots that are contacts: "
          f"{np.mean(gap < 0):.3f} of M x N ({np.sum(gap < 0) / n:.2f} per row)")
    within = {}
    for m in args.margins:
        keep = listed & (gap < m)
        within[m] = compacted(np.asarray(idx), keep)
        print(f"  within {m:g} d of contact: {keep.mean():.3f} of M x N, widest row "
              f"{within[m].shape[1]}")
    step_s = timed(stepping(state, idx, params, physics, evals), args.repeats) / evals
    step_bytes, step_flops = cost(lambda s: step(s, idx, params, physics), state)
    pair_bytes, pair_flops = cost(
        lambda s: pair_forces(s.positions, s.velocities, s.spins, idx, s.history,
                              params, physics, s.velocities)[:3:2], state)
    pair_s = timed(evaluations(state, params, physics, evals, idx, state.history),
                   args.repeats) / evals
    update = jax.jit(lambda x: c.neighbors.update(x).idx)
    rebuild_s = timed(lambda: update(state.positions), args.repeats)
    print(f"step: {1e3 * step_s:.2f} ms ({n / step_s / 1e6:.3f} M particle-steps/s); "
          f"XLA: {step_bytes / 1e6:.1f} MB accessed ({step_bytes / step_s / 1e9:.1f} GB/s "
          f"= {step_bytes / step_s / bandwidth:.2f} of the copy bandwidth), "
          f"{step_flops / 1e6:.1f} Mflop")
    print(f"pair forces: {1e3 * pair_s:.2f} ms = {pair_s / step_s:.2f} of a step; "
          f"XLA: {pair_bytes / 1e6:.1f} MB, {pair_flops / 1e6:.1f} Mflop")
    for m, slots in within.items():
        springs = None if state.history is None else \
            jnp.zeros((3, slots.shape[1], n), state.history.dtype)
        t = timed(evaluations(state, params, physics, evals, jnp.asarray(slots), springs),
                  args.repeats) / evals
        print(f"  pair forces on the slots within {m:g} d (width {slots.shape[1]}): "
              f"{1e3 * t:.2f} ms = {t / pair_s:.2f} of the full list's; a step would "
              f"cost {(step_s - pair_s + t) / step_s:.2f} of today's")
    for block in args.row_blocks:
        t = timed(evaluations(state, params, physics, evals, idx, state.history, block),
                  args.repeats) / evals
        print(f"  pair forces over blocks of {block} rows: {1e3 * t:.2f} ms = "
              f"{t / pair_s:.2f} of one pass")
    outside = advance_s - steps * step_s
    print(f"rebuilds in the stage: {rebuilds} over {steps} steps "
          f"(one per {steps / max(rebuilds, 1):.0f}); one rebuild {1e3 * rebuild_s:.1f} ms "
          f"= {rebuild_s / step_s:.1f} steps; advance {advance_s:.1f} s against "
          f"{steps * step_s:.1f} s of steps: {outside:.1f} s "
          f"({outside / advance_s:.1%}) outside the step loop's steps"
          + (" (this stage includes the compilation)" if first else ""))
    return int(state.step), width, pair_s / step_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--stages", type=int, nargs="+", default=[500, 5000, 20000])
    parser.add_argument("--margins", type=float, nargs="+", default=[0.02, 0.05, 0.1])
    parser.add_argument("--row-blocks", type=int, nargs="*", default=[1024, 4096])
    parser.add_argument("--evaluations", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dtype", default="float64")
    args = parser.parse_args()

    bandwidth = copy_bandwidth()
    print(f"copy bandwidth, one core: {bandwidth / 1e9:.1f} GB/s (read + write)")
    c = Compaction(soft_point(args.n, args.dtype))
    print(f"N = {args.n}, {args.dtype}, skin {c.skin:g}; physics {c.physics}")
    rows = []
    for target in args.stages:
        before, rebuilds_before = int(c.state.step), c.rebuilds
        started = time.perf_counter()
        c.advance_steps(target - before)
        advance_s = time.perf_counter() - started
        rows.append(measure_stage(c, args, bandwidth, before, rebuilds_before, advance_s,
                                  not rows))
    print("\n| step | M | pair forces / step |")
    print("|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} |")


if __name__ == "__main__":
    main()
