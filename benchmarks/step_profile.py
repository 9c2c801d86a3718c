"""The kernels of one compiled step and what each costs, from JAX's profiler.

    python benchmarks/step_profile.py [--scene soft|peer] [--n 17657] [--dtype float32]
        [--stage 3000] [--steps 20] [--top 25] [--slot-sum chain|reduce]

``soft``: the stiffness pair's soft point of ``sweeps/finite_size.toml`` (from a fresh
packing, advanced ``--stage`` steps), stepped on its contact sub-list as a run is between
rebuilds.  ``peer``: the peers' scene (``benchmarks/peer_scene.py``) as it starts.  One
step is compiled on its own and called ``--steps`` times under ``jax.profiler``; the
trace's kernel events (XLA's fusions, gathers, library reductions) are summed per name
and printed per step, the largest first, with each one's output shape from the compiled
HLO.  The profiler's own overhead makes the total exceed an unprofiled step; read the
shares.  ``--slot-sum reduce`` profiles the step with XLA's reduce for the slot sums
instead of the package's chain of adds (``forces.slot_sum``).

Run it on a quiet machine, one pinned single-threaded process:

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python benchmarks/step_profile.py
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
from large_n_breakdown import soft_point
from peer_scene import reduced_configuration, scene_keys

from jaxcompact import forces, integrate
from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction

#: Trace events that are the runtime's, not a kernel of the program.
RUNTIME = re.compile(r"Thunk|Execute|Pjit|block_until_ready|trace|\$")


def add_slot_sum_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--slot-sum", choices=("chain", "reduce"), default="chain",
                        help="reduce: XLA's reduce instead of forces.slot_sum's chain")


def apply_slot_sum(args) -> None:
    """``--slot-sum reduce``: the slot sums as the package did them before the chain."""
    if args.slot_sum == "reduce":
        forces._per_particle = lambda vec: jnp.stack([jnp.sum(c, axis=0) for c in vec], axis=0).T


def compaction(args) -> tuple[Compaction, object, object]:
    """The scene's compaction, and the state and list a step runs on."""
    if args.scene == "peer":
        c = Compaction(Scene.from_dict(scene_keys(args.n, args.dtype)),
                       configuration=reduced_configuration(args.n))
    else:
        c = Compaction(soft_point(args.n, args.dtype))
        c.advance_steps(args.stage)
    state, idx = c.state, c.neighbors.idx
    width = integrate.contact_width(idx.shape[1])
    if width < idx.shape[1]:
        sel, _, sub, over = jax.jit(integrate.contact_sublist, static_argnums=3)(
            state.positions, idx, integrate.CONTACT_MARGIN, width)
        if not bool(over):
            state = state._replace(history=integrate.springs_to_sublist(state.history, sel))
            idx = sub
    return c, state, idx


def kernel_shapes(hlo: str) -> dict[str, str]:
    """Output shape of each instruction of the compiled program's entry computation."""
    entry = hlo[hlo.index("\nENTRY"):]
    found = re.findall(r"^\s+%?([\w.\-]+) = (\S+) ", entry, re.M)
    return dict(found)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=("soft", "peer"), default="soft")
    parser.add_argument("--n", type=int, default=17657)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--stage", type=int, default=3000)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--top", type=int, default=25)
    add_slot_sum_option(parser)
    args = parser.parse_args()
    apply_slot_sum(args)
    c, state, idx = compaction(args)
    step = jax.jit(lambda s, i: integrate.step(s, i, c.params, c.physics))
    shapes = kernel_shapes(step.lower(state, idx).compile().as_text())
    jax.block_until_ready(step(state, idx))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        for _ in range(args.steps):
            jax.block_until_ready(step(state, idx))
        jax.profiler.stop_trace()
        trace = next(Path(tmp).rglob("*.trace.json.gz"))
        events = json.load(gzip.open(trace))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total: collections.Counter = collections.Counter()
    for event in events:
        if event.get("ph") == "X" and not RUNTIME.search(event["name"]):
            total[event["name"]] += event["dur"] / args.steps / 1e3  # ms per step
    kernels = sum(total.values())
    print(f"{args.scene}, N = {args.n}, {args.dtype}, slot sums: {args.slot_sum}; list "
          f"{tuple(c.neighbors.idx.shape)}, the step's {tuple(idx.shape)}; kernels "
          f"{kernels:.2f} ms per step (profiled)")
    print("| kernel | output | ms per step | share |")
    print("|---|---|---:|---:|")
    for name, ms in total.most_common(args.top):
        print(f"| {name} | {shapes.get(name, '')} | {ms:.3f} | {ms / kernels:.1%} |")
    reductions = sum(ms for name, ms in total.items() if name.startswith("ynn"))
    print(f"\nlibrary reductions (ynn_*): {reductions:.2f} ms, {reductions / kernels:.0%}")


if __name__ == "__main__":
    main()
