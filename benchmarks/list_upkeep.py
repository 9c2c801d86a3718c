"""What keeping the lists costs against a step, on a real compaction.

    python benchmarks/list_upkeep.py [--n 17657] [--dtype float32] [--stages 3000]
        [--repeats 15] [--run RUN.h5]

The stiffness pair's soft point of ``sweeps/finite_size.toml`` (from a fresh packing)
advances to each stage; there each piece is compiled on its own and timed as a median of
``--repeats`` calls: a step on the contact sub-list (ten in one compiled loop), the same
on the full list, a sub-list refresh (the gap pass and packing, and the springs moved to
the sub-list and back), and a list rebuild, split into jax-md's ``update`` and the springs'
remap.  ``--run`` reads stored whole runs of the same scene (their steps, rebuilds,
refreshes and wall times) and prints the share of each run's time each kind of upkeep
took at these costs.

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/list_upkeep.py --run data/finite_size_17657_capped_float32.h5
"""

from __future__ import annotations

import argparse

import h5py
import jax
import numpy as np
from contact_sublist import timed
from large_n_breakdown import soft_point

from jaxcompact import integrate
from jaxcompact.neighbors import remap_history
from jaxcompact.simulation import Compaction


def median_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compiles
    return 1e3 * float(np.median([timed(fn, *args) for _ in range(repeats)]))


def stage_costs(c: Compaction, repeats: int) -> dict:
    s, nbrs, params, physics = c.state, c.neighbors, c.params, c.physics
    width = integrate.contact_width(nbrs.idx.shape[1])
    margin = integrate.CONTACT_MARGIN

    def refresh(s):
        sel, inv, sub, _ = integrate.contact_sublist(s.positions, nbrs.idx, margin, width)
        springs = integrate.springs_to_sublist(s.history, sel)
        return sub, integrate.springs_to_list(springs, inv)

    sel, _, sub, _ = jax.jit(integrate.contact_sublist, static_argnums=3)(
        s.positions, nbrs.idx, margin, width)
    on_sub = s._replace(history=integrate.springs_to_sublist(s.history, sel))
    ten = jax.jit(lambda s, idx: jax.lax.fori_loop(
        0, 10, lambda _, t: integrate.step(t, idx, params, physics), s))
    update = jax.jit(nbrs.update)
    fresh = update(s.positions)
    return {
        "M": nbrs.idx.shape[1], "width": width,
        "step": median_ms(ten, on_sub, sub, repeats=repeats) / 10,
        "step on the full list": median_ms(ten, s, nbrs.idx, repeats=repeats) / 10,
        "refresh": median_ms(jax.jit(refresh), s, repeats=repeats),
        "jax-md update": median_ms(update, s.positions, repeats=max(3, repeats // 3)),
        "spring remap": median_ms(jax.jit(remap_history), nbrs.idx, fresh.idx, s.history,
                                  repeats=max(3, repeats // 3)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--stages", type=int, nargs="+", default=[3000])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--run", help="a stored whole run of the same scene")
    args = parser.parse_args()
    c = Compaction(soft_point(args.n, args.dtype))
    print(f"N = {args.n}, {args.dtype}; medians of {args.repeats}; "
          f"{jax.devices()[0].platform}")
    print("| step | M | sub-list width | piece | ms | steps |")
    print("|---:|---:|---:|---|---:|---:|")
    costs = {}
    for stage in args.stages:
        c.advance_steps(stage - int(c.state.step))
        costs = stage_costs(c, args.repeats)
        for piece in ("step", "step on the full list", "refresh", "jax-md update",
                      "spring remap"):
            print(f"| {int(c.state.step)} | {costs['M']} | {costs['width']} | {piece} | "
                  f"{costs[piece]:.2f} | {costs[piece] / costs['step']:.2f} |", flush=True)
    if args.run:
        with h5py.File(args.run, "r") as fh:
            stored = [dict(g.attrs) for g in fh["runs"].values()]
        for attrs in stored:
            wall = float(attrs["wall_time_s"])
            rebuild_s = attrs["neighbor_rebuilds"] * (costs["jax-md update"]
                                                      + costs["spring remap"]) / 1e3
            refresh_s = attrs["contact_sublist_refreshes"] * costs["refresh"] / 1e3
            steps_s = attrs["steps"] * costs["step"] / 1e3
            print(f"\n{args.run}, seed {attrs['seed']}: {attrs['steps']} steps in {wall:.0f} s "
                  f"({attrs['neighbor_rebuilds']} rebuilds, "
                  f"{attrs['contact_sublist_refreshes']} refreshes); at the last stage's "
                  f"costs: steps {steps_s / wall:.0%}, rebuilds {rebuild_s / wall:.0%}, "
                  f"refreshes {refresh_s / wall:.0%}, the rest "
                  f"{1 - (steps_s + rebuild_s + refresh_s) / wall:.0%}")

if __name__ == "__main__":
    main()
