"""Real compactions from a fresh packing, whole processes, against one LAMMPS core.

    python benchmarks/real_compaction.py [--rounds 2] [--cases centre soft]
        [--variants default recipe batch16] [--runs 16] [--steps 4000]
        [--soft-runs CORES] [--soft-steps 20000] [--lammps-n 17657] [--lammps-steps 2000]
        [--no-lammps] [--no-warm-up]

Cases, each a campaign of real compactions with stop_ratio = 0 and a fixed step count (so
every variant does the same work), each run packing its own random packing:

* ``centre``: the grid centre of ``sweeps/table1_cpu.toml`` (its [scene] keys, N = 500,
  sigma_c = 0.8944, p = 0.1, sigma_e = 1e4 MPa), ``--runs`` seeds of ``--steps`` steps;
* ``soft``: the soft point of the stiffness pair of ``sweeps/finite_size.toml`` (its
  [scene] keys, N = 17 657, sigma_c = 3.031, sigma_e = 500 MPa), its first
  ``--soft-steps`` steps, one seed per core unless ``--soft-runs`` says.

Variants, each timed from outside as whole processes (start-up, imports, packing,
compilation or the compilation cache, stepping, measures, the store and its merge):

* ``default``: ``jaxcompact sweep FILE --out C.h5`` with no other option;
* ``recipe``: the hand-made per-core recipe: one ``sweep --batch 1`` per core, each pinned
  (``taskset``) with single-threaded XLA and its own slice of the seeds (``--only``) and
  ``--out``, then ``jaxcompact merge``;
* ``batch16``: one process at ``--batch 16`` (the sweep's default before the worker
  processes).

Particle-steps are counted from the stored runs.  Rates are given for the whole campaign
and per core used (the cores of this process's affinity mask, at most one per run).  Each
round also times LAMMPS (gran/hooke/history/omp, one thread, pinned) on the peers' scene
(benchmarks/peer_scene.py) and gives the ratios to it; LAMMPS is the optional "bench" extra.
Before the rounds every case and variant runs once, uncounted, at most 4000 steps per run
(``--no-warm-up`` skips it), so that no round compiles what the persistent compilation cache
can hold and no variant pays for the others' compilations.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import h5py
from side_by_side import SINGLE_THREAD, lammps_rate
from whole_process import _literal

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CLI = [sys.executable, "-c", "import sys\nfrom jaxcompact.cli import main\n"
       "sys.exit(main(sys.argv[1:]))\n"]
#: At most this many steps per run in the warm-up pass.
WARM_STEPS = 4000

CASES = {
    "centre": ("table1_cpu.toml", dict(n_particles=500, sigma_c_mpa=0.8944, pressure_mpa=0.1,
                                       sigma_e_mpa=1.0e4)),
    "soft": ("finite_size.toml", dict(n_particles=17657, sigma_c_mpa=3.031,
                                      pressure_mpa=0.1, sigma_e_mpa=500.0)),
}


def cores() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def write_sweep(path: Path, case: str, runs: int, steps: int) -> list[int]:
    """A sweep file of ``runs`` seeds of the case's point, ``steps`` steps each; its seeds."""
    source, point = CASES[case]
    base = tomllib.loads((ROOT / "sweeps" / source).read_text())["scene"]
    keys = {**base, **point, "stop_ratio": 0.0, "max_steps": steps}
    seeds = list(range(1, runs + 1))
    keys.pop("seed", None)
    path.write_text("[scene]\n" + "".join(f"{k} = {_literal(v)}\n" for k, v in keys.items())
                    + f"[grid]\nseed = {seeds}\n")
    return seeds


def _run(command: list[str], env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _finish(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise RuntimeError(f"{' '.join(proc.args[-6:])} failed ({proc.returncode}):\n{out}")


def particle_steps(path: Path) -> int:
    with h5py.File(path, "r") as fh:
        return sum(int(g.attrs["steps"]) * int(g.attrs["n_particles"])
                   for g in fh["runs"].values())


def run_variant(variant: str, sweep: Path, seeds: list[int], out: Path) -> float:
    """Wall seconds of one variant's whole processes, writing the campaign to ``out``."""
    started = time.perf_counter()
    if variant == "default":
        _finish([_run([*CLI, "sweep", str(sweep), "--out", str(out)])])
    elif variant == "batch16":
        _finish([_run([*CLI, "sweep", str(sweep), "--out", str(out), "--batch", "16"])])
    else:
        allowed = cores()[:len(seeds)]
        env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
        pieces, procs = [], []
        for k, core in enumerate(allowed):
            piece = out.with_name(f"{out.stem}-piece{k}.h5")
            only = [arg for seed in seeds[k::len(allowed)] for arg in ("--only", f"seed={seed}")]
            procs.append(_run(["taskset", "-c", str(core), *CLI, "sweep", str(sweep), "--out",
                               str(piece), "--batch", "1", *only], env))
            pieces.append(str(piece))
        _finish(procs)
        _finish([_run([*CLI, "merge", str(out), *pieces])])
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--cases", nargs="+", choices=tuple(CASES), default=list(CASES))
    parser.add_argument("--variants", nargs="+", choices=("default", "recipe", "batch16"),
                        default=["default", "recipe"])
    parser.add_argument("--runs", type=int, default=16, help="runs of the centre case")
    parser.add_argument("--steps", type=int, default=4000, help="steps per centre run")
    parser.add_argument("--soft-runs", type=int, default=None,
                        help="runs of the soft case (default: one per core)")
    parser.add_argument("--soft-steps", type=int, default=20000)
    parser.add_argument("--lammps-n", type=int, default=17657, choices=(2000, 17657))
    parser.add_argument("--lammps-steps", type=int, default=2000)
    parser.add_argument("--no-lammps", action="store_true")
    parser.add_argument("--no-warm-up", action="store_true")
    args = parser.parse_args()
    sizes = {"centre": (args.runs, args.steps),
             "soft": (args.soft_runs or len(cores()), args.soft_steps)}
    rates: dict[tuple[str, str], list[float]] = {}
    lammps: list[float] = []
    print(f"{len(cores())} core(s): {cores()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="real-compaction-") as scratch:
        scratch = Path(scratch)

        def measure(case: str, variant: str, runs: int, steps: int) -> float:
            sweep = scratch / f"{case}.toml"
            seeds = write_sweep(sweep, case, runs, steps)
            out = scratch / f"{case}-{variant}.h5"
            for old in scratch.glob(f"{case}-{variant}*.h5"):
                old.unlink()
            wall = run_variant(variant, sweep, seeds, out)
            return particle_steps(out) / wall / 1e6

        if not args.no_warm_up:
            for case in args.cases:
                for variant in args.variants:
                    runs, steps = sizes[case]
                    rate = measure(case, variant, runs, min(steps, WARM_STEPS))
                    print(f"warm-up: {case} {variant} {rate:.3f} M particle-steps/s",
                          flush=True)
        for round_ in range(1, args.rounds + 1):
            for case in args.cases:
                for variant in args.variants:
                    rate = measure(case, variant, *sizes[case])
                    rates.setdefault((case, variant), []).append(rate)
                    print(f"round {round_}: {case} {variant} {rate:.3f} M particle-steps/s",
                          flush=True)
            if not args.no_lammps:
                lammps.append(lammps_rate(args.lammps_n, args.lammps_steps))
                print(f"round {round_}: LAMMPS peer scene N = {args.lammps_n}, 1 core "
                      f"{lammps[-1]:.3f} M particle-steps/s", flush=True)
    peer = statistics.median(lammps) if lammps else float("nan")
    print("\n| case | variant | runs x steps | M particle-steps/s, whole campaign (each "
          "round) | median | per core | / one LAMMPS core | per core / LAMMPS |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    for (case, variant), found in rates.items():
        runs, steps = sizes[case]
        median = statistics.median(found)
        used = min(len(cores()), runs)
        print(f"| {case} (N = {CASES[case][1]['n_particles']}) | {variant} | {runs} x {steps} | "
              f"{', '.join(f'{r:.3f}' for r in found)} | {median:.3f} | {median / used:.3f} | "
              f"{median / peer:.3f} | {median / used / peer:.3f} |")
    if lammps:
        print(f"| LAMMPS peer scene (N = {args.lammps_n}, {args.lammps_steps} steps) | 1 core | "
              f"| {', '.join(f'{r:.2f}' for r in lammps)} | {peer:.2f} | {peer:.2f} | 1 | 1 |")


if __name__ == "__main__":
    main()
