"""The whole process of one `jaxcompact run` of the peers' scene, for one or more revisions
of the package, measured in one run.

    python benchmarks/whole_process.py [--revs . REV ...] [--repeats 2] [--n 17657]
        [--steps 2000] [--dtype float32]

The scene is the peers' (benchmarks/peer_scene.py: pre-packed lattice, six fixed walls,
N = 17 657) from a state file, with skin 0.2 d and ``series_every = 500``.  Each revision
gets a compilation cache of its own: its first run compiles ("cold"), the later ones load
("warm").  The rounds are interleaved (every revision cold, then every revision warm, and
so on), so a drift of the machine's speed hits every revision alike.  Printed per run:
the process's wall time from outside, and ``run --profile``'s imports, set-up, step-loop
rate and time outside the steady step loop.  REV "." is the working tree.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
from peer_scene import reduced_configuration, scene_keys
from side_by_side import package_tree

from jaxcompact.scene import load_scene

PROFILE = {
    "imports": re.compile(r"imports \(Python, JAX, jaxcompact\)\s+([\d.]+) s"),
    "setup": re.compile(r"set-up \(.*?\)\s+([\d.]+) s"),
    "ms_per_step": re.compile(r"later chunks, \d+ steps\s+[\d.]+ s\s+\(([\d.]+) ms/step\)"),
    "outside": re.compile(r"outside the steady step loop \(compilation included\)\s+([\d.]+) s"),
    "total": re.compile(r"^\s+total\s+([\d.]+) s", re.M),
}
RUN = "import sys\nfrom jaxcompact.cli import main\nsys.exit(main(sys.argv[1:]))\n"


def write_scene(directory: Path, n: int, steps: int, dtype: str) -> Path:
    keys = dict(scene_keys(n, dtype), max_steps=steps, skin=0.2, series_every=500)
    scene = load_scene(None, keys)
    config = reduced_configuration(n)
    state = directory / "peer_state.h5"
    with h5py.File(state, "w") as fh:
        fh["positions"] = config["positions"] * scene.diameter_m
        fh["velocities"] = config["velocities"] * scene.velocity_unit_m_s
        fh["spins"] = config["spins"]
        fh.attrs["box_m"] = config["box"] * scene.diameter_m
    keys["initial_state"] = str(state)
    toml = directory / "peer_scene.toml"
    toml.write_text("".join(f"{k} = {_literal(v)}\n" for k, v in keys.items()))
    return toml


def _literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def one_run(tree: Path, toml: Path, cache: Path, out: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree), JAXCOMPACT_CACHE=str(cache))
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", RUN, "run", str(toml), "--out", str(out),
                           "--profile"], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"run failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    out.unlink()
    found = {"process": wall}
    for name, pattern in PROFILE.items():
        match = pattern.search(proc.stdout)
        found[name] = float(match.group(1)) if match else float("nan")
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--revs", nargs="+", default=["."])
    parser.add_argument("--repeats", type=int, default=2, help="warm runs per revision")
    parser.add_argument("--n", type=int, default=17657, choices=(2000, 17657))
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--dtype", default="float32")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="jaxcompact-whole-") as scratch:
        scratch = Path(scratch)
        toml = write_scene(scratch, args.n, args.steps, args.dtype)
        trees = {rev: package_tree(rev, scratch) for rev in args.revs}
        rows: dict[str, list[tuple[str, dict]]] = {rev: [] for rev in args.revs}
        for round_ in range(1 + args.repeats):
            kind = "cold" if round_ == 0 else "warm"
            for rev in args.revs:
                found = one_run(trees[rev], toml, scratch / f"cache-{rev.strip('./') or 'wt'}",
                                scratch / "out.h5")
                rows[rev].append((kind, found))
                print(f"{rev:>10s} {kind}: " + ", ".join(f"{k} {v:.2f}"
                                                        for k, v in found.items()), flush=True)
    print(f"\nN = {args.n}, {args.dtype}, {args.steps} steps, skin 0.2 d, fixed walls, "
          "from a state file (seconds; ms/step of the steady loop)\n")
    print("| revision | cache | process | imports | set-up | ms/step | outside the steady "
          "loop | total (profile) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for rev, found in rows.items():
        for kind in ("cold", "warm"):
            runs = [f for k, f in found if k == kind]
            cell = {key: ", ".join(f"{f[key]:.2f}" for f in runs) for key in runs[0]}
            print(f"| {rev} | {kind} | {cell['process']} | {cell['imports']} | "
                  f"{cell['setup']} | {cell['ms_per_step']} | {cell['outside']} | "
                  f"{cell['total']} |")
    warm = {rev: statistics.median(f["outside"] for k, f in found if k == "warm")
            for rev, found in rows.items()}
    print("\nmedian outside the steady loop, warm: "
          + ", ".join(f"{rev} {v:.2f} s" for rev, v in warm.items()))


if __name__ == "__main__":
    main()
