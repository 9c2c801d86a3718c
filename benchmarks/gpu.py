"""Particle-steps per second and memory of vmapped batches, for a GPU: one command.

    python benchmarks/gpu.py [--steps 2000] [--configs 2000x16 2000x64 2000x256 17657x1 17657x4]
        [--dtype float32] [--out gpu.json]

Each configuration NxB runs B real compactions of the grid centre (N particles, sigma_c
spread over 0.01-10 MPa, p = 0.1 MPa, sigma_e = 1e4 MPa, one seed each, stop_ratio = 0 and
a fixed step count, so every member does the same work) in one compiled, vmapped batch of
width B, the way ``jaxcompact sweep`` runs a campaign on a GPU.  The batch runs twice:
the first pass compiles (its time is printed apart), the second is timed.  Memory is the
device's peak in use where the backend reports it (GPUs do), else XLA's plan of the
compiled batched step (arguments, outputs and temporaries; CPUs).  A configuration that
does not fit is reported as such and the next one runs.

The script runs unchanged on a CPU; ``--smoke`` is the suite's tiny version (N = 40,
B = 1 and 2, 20 steps).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from jaxcompact.scene import Scene


def scenes(n: int, width: int, steps: int, dtype: str) -> list[Scene]:
    sigma_c = np.geomspace(0.01, 10.0, 7)
    return [Scene.from_dict({
        "n_particles": n, "sigma_c_mpa": float(sigma_c[i % len(sigma_c)]),
        "pressure_mpa": 0.1, "sigma_e_mpa": 1.0e4, "seed": 1 + i, "stop_ratio": 0.0,
        "max_steps": steps, "dtype": dtype, "series_every": max(steps // 2, 1)})
        for i in range(width)]


def peak_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def planned_bytes(batch) -> int | None:
    """XLA's memory plan of the batch's compiled advance (arguments + outputs + temps)."""
    import jax.numpy as jnp

    try:
        compiled = batch.advance.lower(batch.states, batch.neighbors, batch.params,
                                       jnp.zeros(batch.width, jnp.int64)).compile()
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - a backend without the analysis
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def measure(n: int, width: int, steps: int, dtype: str) -> dict:
    from jaxcompact.batch import Batch

    results: list = []
    started = time.perf_counter()
    Batch(scenes(n, width, steps, dtype), width, results.append).run()
    first = time.perf_counter() - started
    results.clear()
    batch = Batch(scenes(n, width, steps, dtype), width, results.append)
    started = time.perf_counter()
    batch.run()
    elapsed = time.perf_counter() - started
    done = sum(int(r.scalars["steps"]) for r in results)
    memory, source = peak_bytes(), "device peak"
    if memory is None:
        memory, source = planned_bytes(batch), "XLA plan of the step"
    return {"n": n, "batch": width, "dtype": dtype, "steps_per_run": steps, "steps": done,
            "compile_and_first_pass_s": first, "wall_s": elapsed,
            "particle_steps_per_s": done * n / elapsed, "memory_bytes": memory,
            "memory_source": source, "failed": sum(r.scalars["status"] != "done"
                                                   for r in results)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+",
                        default=["2000x16", "2000x64", "2000x256", "17657x1", "17657x4"])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--out", default=None, help="also write the rows as JSON here")
    parser.add_argument("--smoke", action="store_true",
                        help="tiny sizes (N = 40, B = 1 and 2, 20 steps): the suite's check")
    args = parser.parse_args(argv)
    if args.smoke:
        args.configs, args.steps = ["40x1", "40x2"], 20
    import jax

    device = jax.devices()[0]
    print(f"device: {device.platform} {getattr(device, 'device_kind', '')}; {args.dtype}; "
          f"{args.steps} steps per run", flush=True)
    print("|     N |   B | compile + 1st pass s | wall s | M particle-steps/s | memory MB | "
          "memory from |")
    print("|------:|----:|---------------------:|-------:|-------------------:|----------:|"
          "---|")
    rows = []
    for config in args.configs:
        n, width = (int(v) for v in config.lower().split("x"))
        try:
            row = measure(n, width, args.steps, args.dtype)
        except Exception as err:  # noqa: BLE001 - out of memory: report it, go on
            print(f"| {n:5d} | {width:3d} | did not run: {type(err).__name__}: "
                  f"{str(err).splitlines()[0][:80]} |", flush=True)
            continue
        rows.append(row)
        memory = "n/a" if row["memory_bytes"] is None else f"{row['memory_bytes'] / 2**20:.0f}"
        print(f"| {n:5d} | {width:3d} | {row['compile_and_first_pass_s']:20.1f} | "
              f"{row['wall_s']:6.1f} | {row['particle_steps_per_s'] / 1e6:18.3f} | "
              f"{memory:>9s} | {row['memory_source']} |", flush=True)
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"device": str(device), "rows": rows}, handle, indent=1)
    return 0 if rows and all(r["failed"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
