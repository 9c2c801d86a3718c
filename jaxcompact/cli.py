"""Command line: ``jaxcompact run`` and ``jaxcompact show``.

Scene validation happens before JAX is imported, so bad input fails in a fraction of a
second with a message that names the key, and nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .scene import KEYS, SceneError, load_scene, parse_value

SCENE_HELP = "\n".join(f"  {key:<22s} {desc} (default {default!r})"
                       for key, (_, default, desc) in KEYS.items())


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise SceneError(pair, "--set takes key=value")
        key, value = pair.split("=", 1)
        out[key.strip()] = parse_value(value.strip())
    return out


def cmd_run(args) -> int:
    from .store import run_id

    scene = load_scene(args.scene, _overrides(args.set))
    out = Path(args.out)
    if not out.parent.exists():
        raise SceneError("--out", f"directory {out.parent} does not exist")
    for warning in scene.warnings():
        print(f"warning: {warning}", file=sys.stderr)
    print(f"jaxcompact run {run_id(scene)}: N = {scene.n_particles}, sigma_c = "
          f"{scene.sigma_c_mpa:g} MPa, p = {scene.pressure_mpa:g} MPa, sigma_e = "
          f"{scene.sigma_e_mpa:g} MPa, eta* = {scene.eta_star:.4g}, {scene.dtype}",
          file=sys.stderr)
    from .simulation import Compaction, Progress
    from .store import save_results

    compaction = Compaction(scene)
    result = compaction.run(Progress())
    save_results(out, [result])
    s = result.scalars
    print(f"status      {s['status']}{'  (' + s['failure'] + ')' if s['failure'] else ''}")
    print(f"converged   {s['converged']} ({s['stop_reason']})  after {s['steps']} steps "
          f"({s['sim_time']:.4g} s simulated, {s['wall_time_s']:.1f} s wall)")
    print(f"void ratio  {s['void_ratio']:.5f}   packing fraction {s['packing_fraction']:.5f}")
    print(f"Z = {s['Z']:.4f}   Z+ = {s['Z_plus']:.4f}   Z- = {s['Z_minus']:.4f}   "
          f"wall contacts {s['n_wall_contacts']}")
    print(f"beta+ = {s['beta_plus']:.4g}   beta- = {s['beta_minus']:.4g}")
    print(f"written     {out}")
    return 0 if s["status"] == "done" else 1


def cmd_show(args) -> int:
    from .store import read_runs

    runs = read_runs(args.file)
    cols = ["sigma_c_mpa", "pressure_mpa", "sigma_e_mpa", "n_particles", "status", "converged",
            "steps", "void_ratio", "Z", "Z_plus", "Z_minus", "beta_plus", "beta_minus"]
    print("run_id            " + " ".join(f"{c:>12s}" for c in cols))
    for rid, run in sorted(runs.items()):
        attrs = run["attrs"]
        cells = []
        for c in cols:
            v = attrs.get(c, "")
            cells.append(f"{v:>12.5g}" if isinstance(v, float) else f"{str(v):>12s}")
        print(f"{rid:<18s}" + " ".join(cells))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxcompact",
        description="Dynamic compaction of cohesive granular materials (DEM on JAX).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Scene keys (TOML, physical units; top level or under [scene]):\n" + SCENE_HELP,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run", help="run one compaction and write RUN.h5",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run one compaction described by a scene file (live progress on stderr, "
                    "a summary on stdout). Exit code 0: done; 1: the run failed (written "
                    "with status 'failed'); 2: bad input (nothing written).",
        epilog="Scene keys:\n" + SCENE_HELP)
    run.add_argument("scene", help="scene TOML file")
    run.add_argument("--out", required=True, help="HDF5 file to write (replaced atomically)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scene key (TOML literal), may repeat")
    run.set_defaults(func=cmd_run)
    show = sub.add_parser("show", help="print a table of the runs in an HDF5 file")
    show.add_argument("file")
    show.set_defaults(func=cmd_show)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except SceneError as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, OSError) as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
