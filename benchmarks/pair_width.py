"""Cost of the pair forces against the width of the Dense neighbour list, and what a half
list would save: the lever "a half neighbour list" of the campaign-throughput work.

    python benchmarks/pair_width.py [--n 500] [--steps 3000] [--repeats 6] [--slot-sum reduce]

One real compaction (N = 500, p = 0.1, sigma_e = 1e4, the campaign's walls) runs
``--steps`` steps; its list is then evaluated, 1000 force evaluations per timing inside
one compiled loop, (a) as it is, (b) padded or cut to other widths (cut lists drop real
neighbours: these rows time the width, not the physics), and (c) as a half list that keeps
each pair once, in row i when (i < j) equals (i + j even), which balances the rows (the
width is its longest row).  A half list also needs the reaction on each partner, a
scatter-add over every slot; (d) adds one of that size.  ``--slot-sum reduce`` sums the
slots into per-particle forces with XLA's reduce instead of the package's chain of adds
(``forces.slot_sum``; XLA's CPU reduce is far from linear in the width: 4 slots cost 0.4
of 12, 6 and 8 slots more than 12).  The variants are interleaved and
the medians printed; run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/pair_width.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from step_profile import add_slot_sum_option, apply_slot_sum

from jaxcompact.forces import pair_forces
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction


def parity_half_list(idx: np.ndarray) -> np.ndarray:
    """Each pair of a full Dense list once: in row i if (i < j) == ((i + j) % 2 == 0)."""
    n = idx.shape[0]
    rows = np.arange(n)[:, None]
    keep = (idx < n) & ((rows < idx) == ((rows + idx) % 2 == 0))
    half = np.full((n, int(keep.sum(1).max())), n, idx.dtype)
    for r in range(n):
        kept = idx[r][keep[r]]
        half[r, :len(kept)] = kept
    return half


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=6)
    add_slot_sum_option(parser)
    args = parser.parse_args()
    apply_slot_sum(args)
    scene = Scene.from_dict({
        "n_particles": args.n, "sigma_c_mpa": 0.1, "pressure_mpa": 0.1, "sigma_e_mpa": 1e4,
        "seed": 3, "stop_ratio": 0.0, "max_steps": 10 * args.steps, "wall_adhesion": False,
        "wall_friction": 0.0})
    c = Compaction(scene)
    state, nbrs, _ = c.advance(c.state, c.neighbors, c.params, jnp.asarray(args.steps))
    idx = np.asarray(nbrs.idx)
    n, width = idx.shape
    history = np.asarray(state.history)

    def at_width(w):
        cut = np.full((n, w), n, idx.dtype)
        cut[:, :min(w, width)] = idx[:, :min(w, width)]
        springs = np.zeros((3, w, n), history.dtype)
        springs[:, :min(w, width)] = history[:, :min(w, width)]
        return jnp.asarray(cut), jnp.asarray(springs)

    def evaluations(slots, springs, reaction: bool):
        def body(k, carry):
            total, h = carry
            force, torque, h, _ = pair_forces(state.positions + 1e-12 * k, state.velocities,
                                              state.spins, slots, h, c.params, c.physics,
                                              state.velocities)
            if reaction:  # a scatter-add of one (3,) value per slot, as a half list needs
                partner = slots.T.reshape(-1)
                per_slot = jnp.broadcast_to(force[None], (slots.shape[1], n, 3)).reshape(-1, 3)
                force = force - jax.ops.segment_sum(per_slot, partner, n + 1)[:n]
            return total + force + torque, h
        return jax.jit(lambda: lax.fori_loop(0, 1000, body, (jnp.zeros((n, 3)), springs)))

    half = parity_half_list(idx)
    half_springs = jnp.zeros((3, half.shape[1], n), history.dtype)
    variants = {f"full list, width {width}": evaluations(jnp.asarray(idx), state.history, False)}
    for w in sorted({4, 6, 8, 10, 12, 16} - {width}):
        variants[f"width {w} ({'padded' if w > width else 'cut'})"] = evaluations(
            *at_width(w), False)
    variants[f"parity half list, width {half.shape[1]}"] = evaluations(
        jnp.asarray(half), half_springs, False)
    variants["the same + reaction scatter-add"] = evaluations(jnp.asarray(half), half_springs,
                                                               True)
    for fn in variants.values():
        jax.block_until_ready(fn())  # compile
    times = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():
            started = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - started)  # s per 1000 = ms per eval
    base = np.median(next(iter(times.values())))
    print(f"slot sums: {args.slot_sum}")
    print(f"N = {n}; neighbours per row within the skin: mean {np.mean((idx < n).sum(1)):.2f} "
          f"(full), {np.mean((half < n).sum(1)):.2f} (half)")
    print("| list | pair forces, ms per evaluation (median) | vs full |")
    print("|---|---:|---:|")
    for name, values in times.items():
        print(f"| {name} | {np.median(values):.3f} | {np.median(values) / base:.2f} |")


if __name__ == "__main__":
    main()
