"""Campaign throughput: sweep points per hour and particle-steps/s versus batch width B,
the gain of refilling finished slots, and (optionally) the Dask executor.

    python benchmarks/sweep_throughput.py [--n 500] [--steps 3000] [--batches 1 4 16 64]
        [--dtype float64] [--refill-runs 16] [--skip-refill]
        [--dask-workers 2 --dask-batch 8] [--set KEY=VALUE ...]

Every run is a real compaction of the grid centre with its own seed and sigma_c (so the
members differ), stop_ratio = 0 and a fixed step count, so runs per hour are comparable
across B.  Compilation is excluded: each B first runs the whole measured sequence once
(its time is the "warm-up s" column: compilation plus one more pass).  The refill
comparison gives the runs step counts spread over a decade and times them (a) in one
refilled batch and (b) as plain batches of B that each wait for their slowest member.
``--set`` overrides scene keys of every run (TOML literals, as ``jaxcompact sweep --set``),
e.g. the walls of a campaign; benchmarks/side_by_side.py runs this script against another
revision of the package.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

from jaxcompact.scene import Scene

#: Scene keys set with --set, applied to every run.
EXTRA: dict = {}


def scenes(count: int, n: int, steps, dtype: str, offset: int = 0) -> list[Scene]:
    sigma_c = np.geomspace(0.01, 10.0, 7)
    steps = np.broadcast_to(np.asarray(steps), (count,))
    return [Scene.from_dict({
        "n_particles": n, "sigma_c_mpa": float(sigma_c[i % len(sigma_c)]),
        "pressure_mpa": 0.1, "sigma_e_mpa": 1.0e4, "seed": offset + i, "stop_ratio": 0.0,
        "max_steps": int(steps[i]), "dtype": dtype, "series_every": 1000, **EXTRA})
        for i in range(count)]


def dense_scene(n: int, steps: int, dtype: str) -> Scene:
    """A dense grid point (sigma_c = 400, p = 1, sigma_e = 2236 MPa; e about 0.72 at N = 500
    after 20 000 steps, its list grown from 12 to 20 slots), run before the measured runs
    by ``--after-dense``: in a campaign the runs that follow a dense one share its process."""
    return Scene.from_dict({
        "n_particles": n, "sigma_c_mpa": 400.0, "pressure_mpa": 1.0, "sigma_e_mpa": 2236.0,
        "seed": 999, "stop_ratio": 0.0, "max_steps": steps, "dtype": dtype,
        "series_every": 1000, **EXTRA})


def run(batch_scenes: list[Scene], width: int, first: Scene | None = None) -> tuple[float, int]:
    """Wall time and steps of ``batch_scenes`` in one Batch of ``width``.  ``first``, if
    given, runs before them in the same batch and is not counted: the time is taken from
    its result on."""
    from jaxcompact.batch import Batch

    results, stamps = [], []

    def done(result):
        results.append(result)
        stamps.append(time.perf_counter())

    started = time.perf_counter()
    Batch(([first] if first else []) + batch_scenes, width, done).run()
    ended = time.perf_counter()
    if first is not None:
        lead = next(k for k, r in enumerate(results) if r.scene.seed == first.seed)
        started = stamps[lead]
        results = results[:lead] + results[lead + 1:]
    return ended - started, sum(r.scalars["steps"] for r in results)


def width_table(args) -> None:
    first = None
    if args.after_dense:
        first = dense_scene(args.n, args.after_dense, args.dtype)
        print(f"after a dense run of {args.after_dense} steps in the same batch (not counted)")
    print(f"\nthroughput vs batch width: N = {args.n}, {args.dtype}, {args.steps} steps per "
          "run, runs = max(B, 4)")
    print("|   B | runs | warm-up s | wall s | M particle-steps/s | runs/h |")
    print("|----:|-----:|----------:|-------:|-------------------:|-------:|")
    for width in args.batches:
        count = max(width, 4)
        t0 = time.perf_counter()
        # The whole measured sequence once: a run's list starts at its own width and grows
        # as it compacts, so these are exactly the shapes the measured runs compile.
        run(scenes(count, args.n, args.steps, args.dtype), width, first)
        compile_s = time.perf_counter() - t0
        elapsed, steps = run(scenes(count, args.n, args.steps, args.dtype), width, first)
        print(f"| {width:3d} | {count:4d} | {compile_s:9.1f} | {elapsed:6.1f} | "
              f"{steps * args.n / elapsed / 1e6:18.3f} | {3600 * count / elapsed:6.0f} |",
              flush=True)


def refill_table(args) -> None:
    count, width = args.refill_runs, args.refill_width
    rng = np.random.default_rng(0)
    lengths = np.round(np.geomspace(args.steps / 10, args.steps, count)).astype(int)
    rng.shuffle(lengths)
    batch = scenes(count, args.n, lengths, args.dtype, offset=20_000)
    run(scenes(width, args.n, 10, args.dtype, offset=10_000), width)  # compile
    refill_s, steps = run(batch, width)
    plain_s = 0.0
    for start in range(0, count, width):
        elapsed, _ = run(batch[start:start + width], width)
        plain_s += elapsed
    print(f"\nrefill vs plain batches: {count} runs of {lengths.min()}-{lengths.max()} steps, "
          f"B = {width}, N = {args.n}")
    print("| schedule | wall s | runs/h | M particle-steps/s |")
    print("|----------|-------:|-------:|-------------------:|")
    for name, elapsed in (("refilled", refill_s), ("plain", plain_s)):
        print(f"| {name:8s} | {elapsed:6.1f} | {3600 * count / elapsed:6.0f} | "
              f"{steps * args.n / elapsed / 1e6:18.3f} |")
    print(f"refill gain: {plain_s / refill_s:.2f}x")


def dask_table(args) -> None:
    from jaxcompact.sweep import _dask_client, run_batch

    width = args.dask_batch
    count = max(4, width) * args.dask_workers
    with contextlib.ExitStack() as stack:
        client = _dask_client(None, args.dask_workers, stack)
        warm = client.map(run_batch, [scenes(width, args.n, 10, args.dtype, offset=30_000 + k)
                                      for k in range(args.dask_workers)],
                          [width] * args.dask_workers, pure=False)
        client.gather(warm)  # each worker compiles once
        pieces = [scenes(count, args.n, args.steps, args.dtype)[k::args.dask_workers]
                  for k in range(args.dask_workers)]
        started = time.perf_counter()
        results = client.gather(client.map(run_batch, pieces, [width] * args.dask_workers,
                                           pure=False))
        elapsed = time.perf_counter() - started
    steps = sum(r.scalars["steps"] for piece in results for r in piece)
    print(f"\ndask LocalCluster, {args.dask_workers} one-thread workers, B = {width}: {count} runs "
          f"in {elapsed:.1f} s = {3600 * count / elapsed:.0f} runs/h, "
          f"{steps * args.n / elapsed / 1e6:.3f} M particle-steps/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--dtype", default="float64")
    parser.add_argument("--batches", type=int, nargs="*", default=[1, 4, 16, 64])
    parser.add_argument("--refill-runs", type=int, default=16)
    parser.add_argument("--refill-width", type=int, default=4)
    parser.add_argument("--skip-refill", action="store_true")
    parser.add_argument("--after-dense", type=int, default=0, metavar="STEPS",
                        help="run a dense scene for STEPS steps before the measured runs "
                             "of each batch, uncounted (what the runs after a dense one pay)")
    parser.add_argument("--dask-workers", type=int, default=0)
    parser.add_argument("--dask-batch", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="scene key of every run (TOML literal); may repeat")
    args = parser.parse_args()
    from jaxcompact.scene import parse_overrides

    EXTRA.update(parse_overrides(args.set))
    import jax

    print(f"devices: {jax.devices()}")
    if args.batches:
        width_table(args)
    if not args.skip_refill:
        refill_table(args)
    if args.dask_workers:
        dask_table(args)


if __name__ == "__main__":
    main()
