"""Campaign throughput of two revisions of the package, measured in one run.

    python benchmarks/side_by_side.py [--repeats 2] [--lammps]
        --variant LABEL REV MODE "SWEEP_THROUGHPUT ARGS" [--variant ...]

Each variant runs ``benchmarks/sweep_throughput.py`` (this checkout's copy, so both
revisions are measured by the same code) with the package of git revision REV ("." for
the working tree) first on the import path.  MODE "threads": one process, XLA's threads
over all cores; "per-core": one pinned, single-threaded process per core running the same
arguments side by side, their particle-steps/s summed (how a campaign is run split with
``sweep --only``).  Variants are interleaved ``--repeats`` times, so a drift of the
machine's speed hits every variant alike.  ``--lammps`` also times LAMMPS on the peers'
scene (N = 2000, one core) in each round.  The summary gives the median of each variant and
its ratio to the first.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ROW = re.compile(r"^\|\s*(\d+)\s*\|\s*(\d+)\s*\|\s*[\d.]+\s*\|\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|")
DASK = re.compile(r"= (\d+) runs/h, ([\d.]+) M particle-steps/s")
SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def package_tree(rev: str, scratch: Path) -> Path:
    """A directory holding revision ``rev``'s ``jaxcompact`` package."""
    if rev == ".":
        return ROOT
    target = scratch / rev
    if not target.exists():
        target.mkdir()
        archive = scratch / f"{rev}.tar"
        subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(archive), rev,
                        "jaxcompact"], check=True)
        with tarfile.open(archive) as tar:
            tar.extractall(target, filter="data")
    return target


def _launch(tree: Path, args: list[str], core: int | None):
    env = dict(os.environ, PYTHONPATH=str(tree))
    command = [sys.executable, str(HERE / "sweep_throughput.py"), *args]
    if core is not None:
        env["XLA_FLAGS"] = SINGLE_THREAD
        command = ["taskset", "-c", str(core), *command]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _rate(text: str) -> float:
    """M particle-steps/s of the last measurement sweep_throughput printed."""
    rates = [float(m.group(4)) for m in map(ROW.match, text.splitlines()) if m]
    rates += [float(m.group(2)) for m in map(DASK.search, text.splitlines()) if m]
    if not rates:
        raise RuntimeError("sweep_throughput printed no measurement:\n" + text)
    return rates[-1]


def measure(tree: Path, args: list[str], mode: str) -> float:
    if mode == "threads":
        procs = [_launch(tree, args, None)]
    else:
        procs = [_launch(tree, args, core) for core in range(os.cpu_count() or 1)]
    rates = []
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise RuntimeError(f"sweep_throughput failed ({proc.returncode}):\n{out}")
        rates.append(_rate(out))
    return sum(rates)


def lammps_rate(n: int = 2000, steps: int = 2000) -> float:
    """M particle-steps/s of LAMMPS on the peers' scene of N = ``n``, one pinned core."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); "
            "from peer_scene import lammps_available, run_lammps; lammps_available(); "
            f"print({n} * {steps} / run_lammps({n}, {steps}) / 1e6)")
    out = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", code], check=True,
                         capture_output=True, text=True).stdout
    return float(out.split()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", nargs=4, action="append", required=True,
                        metavar=("LABEL", "REV", "MODE", "ARGS"))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--lammps", action="store_true")
    args = parser.parse_args()
    for _, _, mode, _ in args.variant:
        if mode not in ("threads", "per-core"):
            parser.error(f'MODE must be "threads" or "per-core", got {mode!r}')
    results: dict[str, list[float]] = {label: [] for label, *_ in args.variant}
    lammps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="side-by-side-") as scratch:
        trees = {rev: package_tree(rev, Path(scratch)) for _, rev, _, _ in args.variant}
        for round_ in range(args.repeats):
            for label, rev, mode, extra in args.variant:
                rate = measure(trees[rev], shlex.split(extra), mode)
                results[label].append(rate)
                print(f"round {round_ + 1}: {label:<28} {rate:7.3f} M particle-steps/s",
                      flush=True)
            if args.lammps:
                lammps.append(lammps_rate())
                print(f"round {round_ + 1}: LAMMPS peer scene N = 2000, 1 core "
                      f"{lammps[-1]:7.3f} M particle-steps/s", flush=True)
    first = statistics.median(results[args.variant[0][0]])
    print("\n| variant | revision | mode | arguments | M particle-steps/s (each round) | "
          "median | ratio |")
    print("|---|---|---|---|---|---:|---:|")
    for label, rev, mode, extra in args.variant:
        rates = results[label]
        median = statistics.median(rates)
        print(f"| {label} | {rev} | {mode} | `{extra}` | "
              f"{', '.join(f'{r:.3f}' for r in rates)} | {median:.3f} | {median / first:.2f} |")
    if lammps:
        print(f"| LAMMPS (peer scene, N = 2000, 1 core) | | | | "
              f"{', '.join(f'{r:.2f}' for r in lammps)} | {statistics.median(lammps):.2f} | |")


if __name__ == "__main__":
    main()
