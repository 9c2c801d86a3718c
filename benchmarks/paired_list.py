"""A step on the paired contact sub-list against the plain one, on a real compaction.

    python benchmarks/paired_list.py [--scene grid|soft] [--point 0.8944 0.1 1e4]
        [--n 500] [--dtype float64] [--stages 3000 20000] [--capacities 2.5 3 3.5]
        [--steps 200] [--repeats 9]

A point of the main grid (``sweeps/table1_cpu_p0.toml``'s [scene] keys; ``--point``
sigma_c p sigma_e, the grid centre by default; N = 500 by default) or the stiffness pair's
soft point of ``sweeps/finite_size.toml`` (``soft``), from a fresh packing, advances to
each ``--stage``.  There the contact sub-list (the pairs within 0.05 d of contact, on the
narrowest of the package's widths that its fullest row fits) is stepped ``--steps``
times in one compiled loop as it is, on the tiers where N is large enough for them, and
as a paired sub-list (``forces.PairedList``: each pair evaluated once, from the widest
sub-list, with room for each of ``--capacities`` pairs per particle that holds the
state's pairs), and the paired list's build, which a period adds, is timed too.  The
variants are timed interleaved, as medians over ``--repeats``, and each end is compared
with the plain sub-list's: the same terms summed in the same order, so they differ by
rounding only (XLA may fuse a product into a sum in one program and not in the other).
Run it on a quiet machine, one pinned single-threaded process:
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/paired_list.py
"""

from __future__ import annotations

import argparse
import math
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
from large_n_breakdown import soft_point
from tiered_list import step_loops

from jaxcompact import integrate
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction

ROOT = Path(__file__).resolve().parent.parent


def grid_point(n: int, dtype: str, point=(0.8944, 0.1, 1.0e4)) -> Scene:
    """A point (sigma_c, p, sigma_e in MPa) of the main grid, ``sweeps/table1_cpu_p0.toml``'s
    [scene] keys, seed 1, with no stop rule."""
    keys = tomllib.loads((ROOT / "sweeps" / "table1_cpu_p0.toml").read_text())["scene"]
    sigma_c, p, sigma_e = point
    keys.update(n_particles=n, dtype=dtype, sigma_c_mpa=sigma_c, pressure_mpa=p,
                sigma_e_mpa=sigma_e, seed=1, stop_ratio=0.0, max_steps=10**7)
    return Scene.from_dict(keys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=("grid", "soft"), default="grid")
    parser.add_argument("--point", type=float, nargs=3, default=[0.8944, 0.1, 1.0e4],
                        metavar=("SIGMA_C", "P", "SIGMA_E"))
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--dtype", default="float64")
    parser.add_argument("--stages", type=int, nargs="+", default=[3000, 20000])
    parser.add_argument("--capacities", type=float, nargs="+", default=[2.5, 3.0, 3.5])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    scene = (grid_point(args.n, args.dtype, tuple(args.point)) if args.scene == "grid"
             else soft_point(args.n, args.dtype))
    c = Compaction(scene)
    done = 0
    for stage in args.stages:
        c.advance_steps(stage - done)
        done = stage
        state, idx = c.state, c.neighbors.idx
        width = integrate.contact_width(idx.shape[1])
        widths = (width, *integrate.wider_widths(width, idx.shape[1]))
        keep, place = integrate.within_margin(state.positions, idx, integrate.CONTACT_MARGIN)
        widest = int(jnp.max(place[-1])) + 1
        fitting = [w for w in widths if w >= widest]
        if not fitting:
            print(f"step {stage}: a row holds {widest} partners, more than {widths[-1]}: "
                  "the full list, skipped")
            continue
        # The package steps on the narrowest sub-list that fits, and pairs the widest.
        sel, _, sub, _ = integrate.pack_sublist(idx, keep, place, fitting[0])
        wide_sel, _, wide, _ = integrate.pack_sublist(idx, keep, place, widths[-1])
        wide_springs = integrate.springs_to_sublist(state.history, wide_sel)
        state = state._replace(history=integrate.springs_to_sublist(state.history, sel))
        n = sub.shape[0]
        count = jnp.sum(sub < n, axis=1)
        rows = jnp.arange(n, dtype=sub.dtype)[:, None]
        pairs = int(jnp.sum((sub < n) & (rows < sub)))
        print(f"N = {n}, {args.dtype}, step {stage}: list {tuple(idx.shape)}, sub-list "
              f"{tuple(sub.shape)}, partners per row {float(count.mean()):.2f} (widest "
              f"{int(count.max())}), pairs {pairs} ({pairs / n:.2f} per particle)")
        variants = {f"sub-list, {sub.shape[1]} slots": (state, sub, None)}
        if n >= integrate.TIER_MIN_N:  # where the package steps on the tiers instead
            rows_k = integrate.tier_rows(n)
            if int(jnp.sum(count > integrate.TIER_WIDTH)) <= rows_k:
                tiers, split = integrate.split_tiers(sub, state.history, count,
                                                     integrate.TIER_WIDTH, rows_k)
                variants["tiers (the package's from N = 10 000)"] = (
                    state._replace(history=split), tiers, None)
        for factor in args.capacities:
            room = math.ceil(factor * n)
            if pairs > room:
                print(f"paired, {factor} pairs per particle: too few for this stage, skipped")
                continue
            paired, springs, _ = integrate.split_pairs(wide, wide_springs, room)
            variants[f"paired, {factor} pairs per particle"] = (
                state._replace(history=springs), paired, paired)
        # What a period adds before its steps: the pairs and their springs from the list.
        build = jax.jit(integrate.split_pairs, static_argnums=2)
        room = math.ceil(args.capacities[-1] * n)
        jax.block_until_ready(build(wide, wide_springs, room))
        spent = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            jax.block_until_ready(build(wide, wide_springs, room))
            spent.append(time.perf_counter() - started)
        print(f"building the paired list (room for {args.capacities[-1]} pairs per particle, "
              f"once a period): {1e6 * sorted(spent)[args.repeats // 2]:.0f} us")
        ends, times = step_loops({name: v[:2] for name, v in variants.items()}, c,
                                 args.steps, args.repeats)
        first = next(iter(ends))
        base = times[first]
        print("| variant | us per step | against the plain sub-list | "
              "max position difference | same springs' sign |")
        print("|---|---:|---:|---:|---|")
        for name in ends:
            per_step = times[name]
            end, ref = ends[name], ends[first]
            paired = variants[name][2]
            if paired is not None:
                springs = integrate.join_pairs(end.history, paired)[:, :sub.shape[1]]
                end = end._replace(history=springs)
            elif name.startswith("tiers"):
                end = end._replace(history=integrate.join_tiers(end.history,
                                                                variants[name][1].rows, n))
            dx = float(jnp.max(jnp.abs(end.positions - ref.positions)))
            same = bool(jnp.all(jnp.sign(end.history) == jnp.sign(ref.history)))
            print(f"| {name} | {1e6 * per_step:.1f} | {per_step / base:.3f} | {dx:.1e} | "
                  f"{'yes' if same else 'no'} |")

if __name__ == "__main__":
    main()
