"""Command line: ``jaxcompact run`` and ``jaxcompact show``.

Scene validation happens before JAX is imported, so bad input fails in a fraction of a
second with a message that names the key, and nothing is written.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import textwrap
import time
from pathlib import Path

from .scene import (
    KEYS,
    InputError,
    SceneError,
    key_help,
    load_scene,
    parse_overrides,
    parse_pairs,
    read_toml,
)

#: As near the process start as this module can see (the interpreter and the light
#: imports above come before it): the origin of ``run --profile``.
_STARTED = time.perf_counter()


def _columns() -> int:
    """The terminal's width, as argparse reads it ($COLUMNS, else the terminal), 80 when it
    is unknown (output piped or redirected)."""
    return max(40, shutil.get_terminal_size((80, 24)).columns)


def _scene_help(columns: int | None = None) -> str:
    """The scene-key table of the help texts, wrapped to the terminal (less the 2 columns
    argparse keeps free)."""
    width = (columns or _columns()) - 2
    indent = " " * 25
    return "\n".join(textwrap.fill(key_help(key), width=width, initial_indent=f"  {key:<22s} ",
                                   subsequent_indent=indent) for key in KEYS)


def _para(text: str) -> str:
    """Wrapped the way argparse wraps, for the raw-text formatter the key tables need."""
    return textwrap.fill(text, width=_columns() - 2)


SCENE_HELP = _scene_help()


def _out_file(name: str, example: str = "run.h5") -> Path:
    """Checked before any work, so a bad --out costs nothing and writes nothing."""
    out = Path(name)
    if out.is_dir():
        raise InputError("--out", f"{out} is a directory; give a file name such as "
                                  f"{out / example}")
    if not out.parent.is_dir():
        raise InputError("--out", f"directory {out.parent} does not exist")
    return out


class _Timer:
    """Wall-clock phases of ``run --profile``; the step loop is split at its first chunk,
    which carries the compilation of the compiled loop."""

    def __init__(self, progress):
        self.progress = progress
        self.marks: list[tuple[str, float]] = [("start", _STARTED)]
        self.chunks: list[tuple[int, float]] = []

    def mark(self, name: str) -> None:
        self.marks.append((name, time.perf_counter()))

    def __call__(self, info, final: bool = False) -> None:
        now = time.perf_counter()
        if final:
            # The loop ends with its last chunk; the final measures come after it.
            self.marks.append(("loop", self.chunks[-1][1] if self.chunks else now))
        else:
            self.chunks.append((int(info["step"]), now))
        self.progress(info, final)

    def report(self, steps0: int) -> str:
        labels = {"import": "imports (Python, JAX, jaxcompact)",
                  "setup": "set-up (packing or state file, lists, first forces)",
                  "loop": "step loop", "measures": "final measures",
                  "write": "writing the run file"}
        at = dict(self.marks)
        total = self.marks[-1][1] - _STARTED
        lines, outside = [], None
        for (_, t0), (name, t) in zip(self.marks, self.marks[1:], strict=False):
            lines.append(f"  {labels[name]:<54s}{t - t0:8.2f} s")
            if name != "loop":
                continue
            if len(self.chunks) < 2:
                lines.append("    (one chunk: compilation and stepping cannot be told apart; "
                             "give more steps than series_every)")
                continue
            (first, first_at), (last, last_at) = self.chunks[0], self.chunks[-1]
            per_step = (last_at - first_at) / (last - first)
            lines.append(f"  {f'  first chunk, {first - steps0} steps, with compilation':<54s}"
                         f"{first_at - at['setup']:8.2f} s")
            lines.append(f"  {f'  later chunks, {last - first} steps':<54s}"
                         f"{last_at - first_at:8.2f} s  ({1e3 * per_step:.3g} ms/step)")
            outside = total - per_step * (last - steps0)
        if outside is not None:
            lines.append(f"  {'outside the steady step loop (compilation included)':<54s}"
                         f"{outside:8.2f} s")
        lines.append(f"  {'total':<54s}{total:8.2f} s")
        return "profile (wall-clock):\n" + "\n".join(lines)


def _check_toml(name: str, what: str = "sweep file") -> None:
    """A missing or broken TOML file is refused before JAX loads (in a fraction of a
    second); the full check of its tables and scenes follows."""
    read_toml(name, what)


def cmd_run(args) -> int:
    from .store import run_id

    scene = load_scene(args.scene, parse_overrides(args.set))
    out = _out_file(args.out)
    if out.exists() and not args.overwrite:
        raise InputError("--out", f"{out} exists; give --overwrite to replace it, or "
                                  "another file name")
    if scene.refusal():
        raise SceneError("sigma_c_mpa", f"refused: {scene.refusal()}")
    for warning in scene.warnings():
        print(f"warning: {warning}", file=sys.stderr)
    print(f"jaxcompact run {run_id(scene)}: N = {scene.n_particles}, sigma_c = "
          f"{scene.sigma_c_mpa:g} MPa, p = {scene.pressure_mpa:g} MPa, sigma_e = "
          f"{scene.sigma_e_mpa:g} MPa, eta* = {scene.eta_star:.4g}, {scene.dtype}",
          file=sys.stderr)
    from .simulation import Compaction, Progress, _jax
    from .store import save_results

    _jax()
    # The progress line and the summary count one clock, from the start of the command.
    timer = _Timer(Progress(started=_STARTED))
    timer.mark("import")
    compaction = Compaction(scene)
    timer.mark("setup")
    steps0 = int(compaction.state.step)
    result = compaction.run(timer if args.profile else timer.progress)
    timer.mark("measures")
    save_results(out, [result])
    timer.mark("write")
    s = result.scalars
    print(f"status      {s['status']}{'  (' + s['failure'] + ')' if s['failure'] else ''}")
    print(f"converged   {s['converged']} ({s['stop_reason']})  after {s['steps']} steps "
          f"({s['sim_time']:.4g} s simulated)")
    if s["status"] == "failed":
        print("results     none: a failed run's values are stored as NaN (its series show "
              "what happened up to the failure)")
    else:
        print(f"void ratio  {s['void_ratio']:.5f}   packing fraction "
              f"{s['packing_fraction']:.5f}")
        print(f"Z = {s['Z']:.4f}   Z+ = {s['Z_plus']:.4f}   Z- = {s['Z_minus']:.4f}   "
              f"wall contacts {s['n_wall_contacts']}")
        print(f"beta+ = {s['beta_plus']:.4g}   beta- = {s['beta_minus']:.4g}")
    print(f"written     {out}")
    print(f"wall clock  {time.perf_counter() - _STARTED:.1f} s since the command started "
          "(imports, set-up, steps, measures, writing)")
    if args.profile:
        print(timer.report(steps0))
    return 0 if s["status"] == "done" else 1


def cmd_sweep(args) -> int:
    _check_toml(args.sweep)  # before JAX loads, as the scene checks below cannot be
    _out_file(args.out, "campaign.h5")
    from .sweep import choose_executor, describe, load_sweep, select

    campaign = select(load_sweep(args.sweep, parse_overrides(args.set)),
                      parse_pairs(args.only, "--only"))
    out = _out_file(args.out, "campaign.h5")
    if args.time_limit is not None and args.time_limit <= 0:
        raise InputError("--time-limit", f"must be > 0 hours, got {args.time_limit}")
    if args.scheduler and args.executor != "dask":
        raise InputError("--scheduler", "only applies to --executor dask")
    executor, batch = choose_executor(args.executor, args.batch, args.workers)
    warned = {w for scene in campaign.scenes for w in scene.warnings()}
    for warning in sorted(warned):
        print(f"warning: {warning}", file=sys.stderr)
    print(describe(campaign), file=sys.stderr)
    from .store import StoreLocked
    from .sweep import run_campaign

    try:
        summary = run_campaign(campaign, out, batch=batch, executor=executor,
                               scheduler=args.scheduler, workers=args.workers,
                               task_size=args.task_size,
                               with_configuration=args.configurations,
                               retry_failed=args.retry_failed, time_limit_h=args.time_limit,
                               order=args.order, append=args.append)
    except StoreLocked as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2
    from .store import run_attributes

    stored = run_attributes(out)
    wanted = {run_id: scene for run_id, scene in zip(_ids(campaign), campaign.scenes,
                                                      strict=True)}
    done = [r for r in wanted if stored.get(r, {}).get("status") == "done"]
    failed = sum(stored.get(r, {}).get("status") == "failed" for r in wanted)
    pending = len(wanted) - len(done) - failed
    # stop_ratio = 0 asks for exactly max_steps: such runs are never meant to converge.
    judged = [r for r in done if wanted[r].stop_ratio > 0]
    converged = sum(bool(stored[r]["converged"]) for r in judged)
    print(f"{out}: {len(done)} done ({converged} of {len(judged)} converged), {failed} failed, "
          f"{pending} pending of {len(wanted)} runs ({summary['stored']} run now, "
          f"{summary['traces']} compilation(s) of the batched step)")
    if judged and converged < len(judged) / 2:
        lead = ("none" if converged == 0 else f"only {converged}") + f" of {len(judged)}"
        print(f"warning: {lead} done runs converged ({len(judged) - converged} hit "
              "max_steps before their stop rule). 'fit' and 'figures' leave them out of "
              "the fits unless given --include-unconverged; to let them finish, raise "
              "max_steps (--set max_steps=...) and write to a new --out", file=sys.stderr)
    return 0 if pending == 0 and failed == 0 else 1


def _ids(campaign):
    from .store import run_id

    return [run_id(scene) for scene in campaign.scenes]


#: The parameters ``sensitivity`` differentiates by and the scene keys they scale
#: (jaxcompact.sensitivity.PARAMETERS and ENSEMBLE_KEYS, here so that a wrong name is
#: refused before JAX loads).
SENSITIVITY_KEYS = {"sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa",
                    "sigma_e": "sigma_e_mpa"}
SENSITIVITY_PARAMETERS = tuple(SENSITIVITY_KEYS)
#: The ensemble's defaults.  h = 0.75 is a slope over a factor 4.5 in the parameter, the
#: spacing of the reference campaign's sigma_e grid; at h = 0.1 eight seeds gave a standard
#: error as large as the slope itself (docs/sensitivity.md).
ENSEMBLE_SEEDS = 8
ENSEMBLE_H = 0.75
#: One line per mode for --help: which question each answers.
SENSITIVITY_MODES = (
    ("ensemble", "how the final porosity depends on the parameter"),
    ("forward", "the derivative after exactly --steps steps (early flight)"),
    ("reverse", "the same as forward, by jax.grad (memory ~ sqrt(steps))"),
)


def _sensitivity_input(args, scene) -> list[str]:
    """Every option checked against the mode before JAX loads; the parameters to use."""
    wrt = list(dict.fromkeys(args.wrt or ["sigma_e"]))
    for name in wrt:
        if name not in SENSITIVITY_PARAMETERS:
            raise InputError("--wrt", f"must be one of {', '.join(SENSITIVITY_PARAMETERS)}, "
                                      f"got {name!r}")
    for name in wrt:
        if getattr(scene, SENSITIVITY_KEYS[name]) <= 0:
            raise InputError("--wrt", f"{name} = 0 has no logarithm"
                             + (" (adhesion is switched off)" if name == "sigma_c" else ""))
    if args.mode == "ensemble":
        if args.steps is not None:
            raise InputError("--steps", "applies to --mode forward or reverse (a derivative "
                                        "after a fixed number of steps); the ensemble runs "
                                        "each compaction to its stop rule (cap it with --set "
                                        "max_steps=...)")
        if args.seeds is not None and args.seeds < 2:
            raise InputError("--seeds", f"needs at least 2 seeds for a standard error, got "
                                        f"{args.seeds}")
        if args.h is not None and not (math.isfinite(args.h) and args.h > 0):
            raise InputError("--h", f"must be a finite step > 0 in ln(parameter), got "
                                    f"{args.h}")
        if args.batch is not None and args.batch < 1:
            raise InputError("--batch", f"must be >= 1, got {args.batch}")
    else:
        for flag, value in (("--seeds", args.seeds), ("--h", args.h), ("--batch", args.batch)):
            if value is not None:
                raise InputError(flag, "applies to --mode ensemble")
        if args.steps is not None and args.steps < 1:
            raise InputError("--steps", f"must be >= 1, got {args.steps}")
    if args.json and not Path(args.json).parent.exists():
        raise InputError("--json", f"directory {Path(args.json).parent} does not exist")
    return wrt


def cmd_sensitivity(args) -> int:
    import json

    scene = load_scene(args.scene, parse_overrides(args.set))
    wrt = _sensitivity_input(args, scene)
    if args.mode == "ensemble":
        out = _sensitivity_ensemble(args, scene, wrt)
    else:
        out = _sensitivity_pathwise(args, scene, wrt)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"written     {args.json}")
    return 0


def _sensitivity_pathwise(args, scene, wrt) -> dict:
    from .sensitivity import VALIDITY_STEPS, sensitivity

    steps = 1000 if args.steps is None else args.steps
    if steps > VALIDITY_STEPS:
        print(f"warning: beyond about {VALIDITY_STEPS} steps pathwise derivatives of a "
              "compaction are dominated by contact switching and chaos (docs/sensitivity.md)",
              file=sys.stderr)
    print(f"jaxcompact sensitivity: N = {scene.n_particles}, {steps} steps, {args.mode} mode, "
          f"d/d ln of {', '.join(wrt)}", file=sys.stderr)
    result = sensitivity(scene, wrt, steps, args.mode)
    out = result.to_json()
    print(f"void ratio after {steps} steps: {out['void_ratio']:.10g}")
    for name in result.wrt:
        print(f"  d e / d ln {name:<9s} = {out['derivative'][name]: .6e}   "
              f"d phi / d ln {name:<9s} = {out['derivative_packing_fraction'][name]: .6e}")
    # The number answers a narrower question than the command's name suggests: say so
    # beside it, not only in the docs.
    print(f"horizon: the derivative after exactly {steps} steps, the early flight before\n"
          "         most particles meet, not the final packing; for how the final porosity\n"
          "         depends on a parameter use --mode ensemble")
    print(f"cost {out['cost_vs_forward']:.2f} x a forward run ({out['derivative_s']:.3g} s), "
          f"peak memory {out['peak_memory_mb']:.1f} MB (forward {out['forward_memory_mb']:.1f})")
    return out


def _sensitivity_ensemble(args, scene, wrt) -> dict:
    from .sensitivity import ensemble_sensitivity

    seeds = ENSEMBLE_SEEDS if args.seeds is None else args.seeds
    h = ENSEMBLE_H if args.h is None else args.h
    total = 2 * seeds * len(wrt)
    print(f"jaxcompact sensitivity: N = {scene.n_particles}, ensemble mode, d/d ln of "
          f"{', '.join(wrt)}: {total} full compactions (2 x {seeds} seeds"
          f"{' x ' + str(len(wrt)) + ' parameters' if len(wrt) > 1 else ''}), each to its stop "
          f"rule or max_steps = {scene.max_steps}", file=sys.stderr)
    finished = [0]

    def progress(result):
        finished[0] += 1
        s, r = result.scene, result.scalars
        # A run differs from the scene in the one parameter it moves.
        name = next(p for p in wrt
                    if getattr(s, SENSITIVITY_KEYS[p]) != getattr(scene, SENSITIVITY_KEYS[p]))
        up = getattr(s, SENSITIVITY_KEYS[name]) > getattr(scene, SENSITIVITY_KEYS[name])
        print(f"  run {finished[0]}/{total}: {name} x e^({'+' if up else '-'}{h:g}), seed "
              f"{s.seed}: e = {r['void_ratio']:.5f} after {r['steps']} steps "
              f"({r['stop_reason']}, {r['wall_time_s']:.0f} s)", file=sys.stderr, flush=True)

    result = ensemble_sensitivity(scene, wrt, h, seeds, args.batch, progress)
    out = result.to_json()
    print(f"mean void ratio of {out['runs']} full compactions: {out['void_ratio']:.6g} "
          f"({out['converged']} converged, mean {out['steps']} steps)")
    print((f"{'d / d ln':<10s}" + "".join(f"  {head:<21s}" for head in ("e", "phi", "Z")))
          .rstrip())
    for name in out["wrt"]:
        print(f"{name:<10s}" + "".join(
            f"  {out[key][name]: .3e} +- {out[err][name]:.1e}" for key, err in (
                ("derivative", "stderr"),
                ("derivative_packing_fraction", "stderr_packing_fraction"),
                ("derivative_Z", "stderr_Z"))))
    print(f"the mean over {seeds} seeds ({scene.seed}-{scene.seed + seeds - 1}) of paired slopes, "
          f"each seed run at\nthe parameter x e^(+-{h:g}) (a factor {math.exp(2 * h):.3g}); +- "
          "one standard error over the seeds")
    print(f"cost {out['runs']} full compactions, {out['derivative_s']:.3g} s (batch width "
          f"{out['batch']})")
    capped = out["runs"] - out["converged"] - out["failed"]
    if capped:
        print(f"warning: {capped} of {out['runs']} runs reached max_steps before their stop "
              "rule: their void ratios are of the state there, not of a final packing (raise "
              "max_steps with --set)", file=sys.stderr)
    if out["failed"]:
        print(f"warning: {out['failed']} run(s) failed: the slopes of their seeds are NaN",
              file=sys.stderr)
    return out


#: show's default table: (header, attribute, width, format).  Each column is as wide as
#: its widest cell; where the table would not fit the terminal (80 columns when unknown),
#: the columns of SHOW_OPTIONAL go, in that order, and the footer says so.
SHOW_COLUMNS = [("sigma_c", "sigma_c_mpa", 8, "{:.4g}"), ("p", "pressure_mpa", 6, "{:.3g}"),
                ("sigma_e", "sigma_e_mpa", 9, "{:.4g}"), ("N", "n_particles", 6, "{}"),
                ("status", "status", 6, "{}"), ("conv", "converged", 4, "{}"),
                ("steps", "steps", 8, "{}"), ("e", "void_ratio", 7, "{:.4f}"),
                ("Z", "Z", 6, "{:.3f}"), ("Z+", "Z_plus", 6, "{:.3f}"),
                ("Z-", "Z_minus", 6, "{:.3f}")]
#: show --wide: every scalar under its attribute name.
WIDE_COLUMNS = ["sigma_c_mpa", "pressure_mpa", "sigma_e_mpa", "n_particles", "seed", "status",
                "converged", "stop_reason", "steps", "void_ratio", "Z", "Z_plus", "Z_minus",
                "beta_plus", "beta_minus"]
SHOW_OPTIONAL = ("Z-", "Z+", "steps")
#: Short headers for scene keys that vary across a file (the families' keys).
SHOW_SHORT = {"wall_mass_ratio": "m_w/m", "initial_void_ratio": "e_i", "restitution": "eps_n",
              "kinetic_pressure_mpa": "p_k", "initial_speed_m_s": "v_k",
              "wall_mass_rule": "m_w_rule", "wall_adhesion": "w_adh", "wall_friction": "mu_w",
              "pair_damping_mass": "damp_m", "damping_velocity": "damp_v",
              "normal_clamp": "clamp", "n_particles": "N", "dt_factor": "dt_f",
              "stationary_window": "window", "max_steps": "cap", "series_every": "every",
              "contact_timing": "timing", "stop_rule": "stop"}


def _cell(value, width: int, fmt: str = "{:.5g}") -> str:
    if isinstance(value, bool):
        text = "yes" if value else "no"
    elif isinstance(value, float):
        text = fmt.format(value)
    else:
        text = str(value)
    return f"{text:>{width}s}"


def cmd_merge(args) -> int:
    from .store import StoreLocked, describe_copies, merge_campaigns

    try:
        added, left_out = merge_campaigns(args.out, args.files)
    except StoreLocked as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2
    print(f"merged {added} run(s) into {args.out}")
    for line in describe_copies(left_out):
        print(line if line.startswith(" ") else f"notice: {line}", file=sys.stderr)
    return 0


def cmd_show(args) -> int:
    from .store import LATER_KEYS, PROVENANCE_KEYS, read_runs

    runs = read_runs(args.file)
    sizes = sorted({run["attrs"].get("n_particles") for run in runs.values()}, key=str)
    if args.wide:
        columns = [(c, c, max(len(c), 11), "{:.5g}") for c in WIDE_COLUMNS]
    else:
        # One N for the whole file is said once, above the table, not in every row.
        columns = [c for c in SHOW_COLUMNS if c[0] != "N" or len(sizes) > 1]
    # A family's runs differ from the main grid's in a key no column shows (alpha_n,
    # wall_mass_ratio, initial_void_ratio, seed, ...): each key that varies gets one.
    shown = {c[1] for c in columns}
    # A key added after a file was written reads as the value every earlier run had.
    for run in runs.values():
        for key, value in LATER_KEYS.items():
            run["attrs"].setdefault(key, value)
    varying = [k for k in KEYS if k not in shown and len(
        {repr(run["attrs"].get(k)) for run in runs.values()}) > 1]
    columns[3:3] = [(SHOW_SHORT.get(k, k), k, 1, "{:.4g}") for k in varying]

    def order(item):
        attrs = item[1]["attrs"]
        keys = ("n_particles", "sigma_c_mpa", "pressure_mpa", "sigma_e_mpa", *varying, "seed")
        # Numbers sort as numbers, anything else (text, absent) after them as text.
        return tuple((0, v, "") if isinstance(v := attrs.get(k, 0), int | float) else
                     (1, 0, str(v)) for k in keys) + (item[0],)

    rows = [(rid, run["attrs"]) for rid, run in sorted(runs.items(), key=order)]
    dropped = []
    if not args.wide:
        # Each column as wide as its widest cell; then fit the terminal.
        columns = [(h, a, max([len(h)] + [len(_cell(attrs.get(a, ""), 0, f).strip())
                                          for _, attrs in rows]), f)
                   for h, a, _, f in columns]
        rid_width = max([6] + [len(rid) for rid, _ in rows])
        # A status column of "done" alone says what the footer's count says: it goes
        # first.  Then the varying keys, the last first: conv, e and Z always stay.
        all_done = all(attrs.get("status") == "done" for _, attrs in rows)
        optional = (["status"] if all_done else []) + list(SHOW_OPTIONAL) + [
            SHOW_SHORT.get(k, k) for k in reversed(varying)]
        for name in optional:
            if rid_width + sum(w + 1 for _, _, w, _ in columns) <= _columns():
                break
            dropped += [h for h, _, _, _ in columns if h == name]
            columns = [c for c in columns if c[0] != name]
    rid_width = max([16 if args.wide else 6] + [len(rid) for rid, _ in rows])
    print(f"{'run_id':<{rid_width}s} " + " ".join(f"{h:>{w}s}" for h, _, w, _ in columns))
    for rid, attrs in rows:
        print(f"{rid:<{rid_width}s} "
              + " ".join(_cell(attrs.get(a, ""), w, f) for _, a, w, f in columns))
    statuses = [attrs.get("status") for _, attrs in rows]
    converged = sum(bool(attrs.get("converged")) for _, attrs in rows)
    print(f"{len(runs)} runs: {statuses.count('done')} done ({converged} converged), "
          f"{statuses.count('failed')} failed")
    if not args.wide and rows:
        short = [f"{SHOW_SHORT[k]}: {k}" for k in varying if k in SHOW_SHORT and k != "n_particles"]
        notes = [("" if len(sizes) > 1 else f"N = {sizes[0]}; ") + "sigma_c, p, sigma_e in MPa; "
                 "e: void ratio; conv: converged" + "".join(f"; {s}" for s in short) + "."]
        if dropped:
            notes.append(f"Not shown, to fit {_columns()} columns: {', '.join(dropped)}.")
        notes.append("--wide adds seed, stop_reason and the tail exponents beta+ and beta-.")
        unrecorded = sum(not any(k in attrs for k in PROVENANCE_KEYS) for _, attrs in rows)
        if unrecorded:
            notes.append(f"{unrecorded} of {len(rows)} runs were written before runs recorded "
                         "the code that made them (no git_commit or versions).")
        print(textwrap.fill(" ".join(notes), width=_columns()))
    return 0


def _read_campaigns(args) -> dict:
    """The options checked and the runs read, before JAX loads: a bad option or a missing
    or broken file is refused in a fraction of a second."""
    from .store import describe_copies, first_copies, read_runs

    if args.bootstrap < 20:
        raise InputError("--bootstrap", f"must be >= 20, got {args.bootstrap}")
    if not args.p_ref > 0:
        raise InputError("--p-ref", f"must be a positive pressure in MPa, got {args.p_ref}")
    if not 0 < args.level < 1:
        raise InputError("--level", f"must be in (0, 1), got {args.level}")
    if args.gamma is not None and not math.isfinite(args.gamma):
        raise InputError("--gamma", f"must be a finite number, got {args.gamma}")
    runs, left_out = first_copies(read_runs(path) for path in args.file)
    for line in describe_copies(left_out):
        print(line if line.startswith(" ") else f"notice: {line}", file=sys.stderr)
    if not runs:
        raise ValueError(f"{', '.join(args.file)} hold(s) no runs")
    return runs


def _analyse(args, runs: dict):
    from .scaling import analyse, campaign_table

    campaign_table(runs, measure=args.measure)  # bad input is one line, before any progress
    print(f"fitting the joint model to {len(runs)} runs ({args.bootstrap} bootstrap "
          "resamples) ...", file=sys.stderr, flush=True)

    return analyse(runs, p_ref_mpa=args.p_ref, include_unconverged=args.include_unconverged,
                   bootstrap=args.bootstrap, level=args.level, measure=args.measure,
                   gamma=args.gamma)


def _finite(value):
    """JSON has no NaN: undefined numbers are written as null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _num(value) -> str:
    return "undefined" if value is None else f"{value:.4g}"


def _ci(entry) -> str:
    return f"{_num(entry['value'])}  [{_num(entry['ci_low'])}, {_num(entry['ci_high'])}]"


def _fit_summary(analysis) -> list[str]:
    """What was left out, first: counts by flag, the outliers, and a hint when the
    convergence flag is what empties the fit."""
    out = analysis.to_json()
    counts = out["flag_counts"]
    lines = [f"{out['n_runs']} runs, {out['n_used']} used in the fits; flagged: "
             + (", ".join(f"{k} {v}" for k, v in counts.items()) or "none")
             + " (a run can carry several flags)"]
    for entry in out["outliers"]:
        lines.append(f"  outlier {entry['run_id']}: e residual {entry['residual_e']:+.4f} "
                     f"({entry['z']:+.1f} robust sd)")
    unconverged = counts.get("not_converged", 0)
    if unconverged and (unconverged >= out["n_runs"] / 2 or out["master_curve"] is None):
        lines.append(f"  {unconverged} of {out['n_runs']} runs are excluded as not converged; "
                     "--include-unconverged uses them")
    return lines


def cmd_fit(args) -> int:
    import json

    if args.json and not Path(args.json).parent.is_dir():
        raise InputError("--json", f"directory {Path(args.json).parent} does not exist")
    analysis = _analyse(args, _read_campaigns(args))
    out = _finite(analysis.to_json())
    level = f"{100 * analysis.settings['level']:g} %"
    for line in _fit_summary(analysis):
        print(line)
    gamma = out["collapse_exponent"]
    if gamma is not None:
        how = "fixed" if gamma["fixed"] else f"{level} bootstrap CI"
        print(f"collapse exponent gamma of e in eta (p/sigma_e)^gamma ({how}; 0 is eta, "
              f"1/2 is eta*): {_ci(gamma)}")
    for key, name in (("Z_plus", "Z+"), ("Z_minus", "Z-")):
        if (entry := out[f"collapse_exponent_{key}"]) is not None:
            if not entry["determined"]:
                print(f"collapse exponent of {name:<3s} not determined by the data: "
                      f"{entry['not_determined']} (fitted {_ci(entry)})")
                continue
            extra = f", {len(entry['outliers'])} outlier(s) left out" if entry["outliers"] else ""
            print(f"collapse exponent of {name:<3s} {_ci(entry)}  ({entry['n_points']} runs"
                  f"{extra})")
    if (e := out["e_min"]) is not None:
        if e["determined"]:
            print(f"e_min       {_ci(e)}  (pinned by {e['n']} runs with fitted e_r < "
                  f"{analysis.settings['plateau_e_r']:g})")
        else:
            print(f"e_min       not determined by the data: {e['not_determined']}")
    if (law := out["e_max_law"]) is not None:
        print(f"e_max law   p_ref = {law['p_ref_mpa']:g} MPa   delta_e = {_ci(law['delta_e'])}"
              f"   C = {_ci(law['C'])}")
        if not law["determined"]:
            print(f"e_max       not determined by the data: {law['not_determined']}")
    if (m := out["master_curve"]) is not None:
        print(f"master curve, joint fit in e ({m['n_points']} runs, rms residual in e = "
              f"{m['rms_e']:.4f}, R^2 in e = {m['r2_e']:.3f}, {level} bootstrap CIs; "
              "x = eta (p/sigma_e)^gamma)")
        if "single_power_law" in m:
            law = m["single_power_law"]
            print(f"  the two laws merged: s = 1/(c x^alpha), alpha = {law['exponent']:.4g}, "
                  f"c = {law['amplitude']:.4g}")
        else:
            for key in ("A", "alpha", "beta", "eta_star_m", "s_m"):
                print(f"  {key:<11s} {_ci(m[key])}")
    undefined = []
    for name, entry in out["collapse"].items():
        if entry["value"] is None:
            undefined.append(name)
        else:
            print(f"collapse    {name:<42s} {entry['value']:.3f}  (n = {entry['n']})")
    if undefined:
        print(f"collapse    {len(undefined)} metric(s) undefined (fewer than 4 usable runs or "
              f"no spread): {', '.join(undefined)}")
    for note in analysis.notes:
        print(f"note: {note}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"written     {args.json}")
    return 0


def cmd_figures(args) -> int:
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    for fmt in formats:
        if fmt not in ("png", "pdf", "svg"):
            raise InputError("--formats", f"png, pdf or svg, got {fmt!r}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise InputError("--out", f"{args.out} is a file; give a folder")
    started = time.perf_counter()
    runs = _read_campaigns(args)
    analysis = _analyse(args, runs)
    from .figures import make_figures

    tty = sys.stderr.isatty()

    def shown(i, n, stem):
        line = (f"drawing figure {i + 1:>2d} of {n}: {stem:<28s} "
                f"[{time.perf_counter() - started:.0f} s]")
        print(("\r" if tty else "") + line, end="" if tty and i + 1 < n else "\n",
              file=sys.stderr, flush=True)

    files, notices = make_figures(runs, analysis, args.out, formats, progress=shown)
    if tty:
        print(file=sys.stderr)
    for notice in notices:
        print(f"notice: {notice}", file=sys.stderr)
    print(f"{len(files)} files written in {args.out} ({time.perf_counter() - started:.0f} s)")
    return 0


def cmd_export(args) -> int:
    from .export import export_vtk

    try:
        files = export_vtk(args.file, args.vtk, run_id=args.run)
    except KeyError as err:
        raise ValueError(err.args[0]) from None
    for name in files:
        print(f"written     {name}")
    return 0


def _add_set(parser: argparse.ArgumentParser, text: str) -> None:
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=text)


def build_parser() -> argparse.ArgumentParser:
    scene_help = _scene_help()
    parser = argparse.ArgumentParser(
        prog="jaxcompact",
        description=_para("Dynamic compaction of cohesive granular materials (DEM on JAX)."),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=_para("Scene keys (TOML, physical units; top level or under [scene]):") + "\n"
        + scene_help,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run", help="run one compaction and write RUN.h5",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_para("Run one compaction described by a scene file (live progress on "
                          "stderr, a summary on stdout). Exit code 0: the run ended, converged "
                          "or at max_steps (then written with converged = false); 1: the run "
                          "failed (written with status 'failed', its result values NaN); 2: "
                          "bad input (nothing written)."),
        epilog="Scene keys:\n" + scene_help)
    run.add_argument("scene", help="scene TOML file")
    run.add_argument("--out", required=True,
                     help="HDF5 file to write; an existing file is refused unless "
                          "--overwrite is given")
    run.add_argument("--overwrite", action="store_true",
                     help="replace --out if it exists (atomically, when the run has ended)")
    run.add_argument("--profile", action="store_true",
                     help="print where the wall-clock time went: imports, set-up, the step "
                          "loop (its first chunk, with compilation, apart), final measures, "
                          "writing")
    _add_set(run, "override a scene key (TOML literal), may repeat")
    run.set_defaults(func=cmd_run)
    sweep = sub.add_parser(
        "sweep", help="run (or resume) a campaign and write CAMPAIGN.h5",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_para("Run every point of a sweep file that CAMPAIGN.h5 does not hold "
                          "yet, at the fastest this machine gives with no options: on a CPU "
                          "one pinned, single-threaded worker process per core, each run "
                          "alone; on a GPU (or with --batch) scenes that share N, dtype, "
                          "physics switches and box run as one compiled, vmapped batch whose "
                          "finished slots are refilled. "
                          "Each finished run is stored at once and atomically: a killed sweep "
                          "loses only the runs in flight, and rerunning the same command "
                          "resumes it. The last line counts the runs done, converged, failed "
                          "and pending. Exit code 0: all runs done; 1: some failed or are "
                          "still pending; 2: bad input."),
        epilog=_para("Sweep file: a [scene] table of base keys, a [grid] table of lists "
                     "(their Cartesian product; 'replicas = k' repeats each point with k "
                     "seeds) and optional [[point]] tables.") + "\n\nScene keys:\n"
        + scene_help)
    sweep.add_argument("sweep", help="sweep TOML file")
    sweep.add_argument("--out", required=True, help="campaign HDF5 file (created or resumed)")
    sweep.add_argument("--batch", type=int, default=None,
                       help="slots per compiled batch; given alone, one in-process batch "
                            "(--executor local). Default: 1 per worker process on a CPU, 16 "
                            "on a GPU (there use hundreds)")
    sweep.add_argument("--executor", choices=("processes", "local", "dask"), default=None,
                       help="processes: one pinned, single-threaded worker process per "
                            "core, each run alone (the default on a CPU); local: in this "
                            "process, the batch split over all local JAX devices (the "
                            "default on a GPU); dask: batches as tasks on a Dask cluster")
    sweep.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="address of a running Dask scheduler (default: start a "
                            "LocalCluster)")
    sweep.add_argument("--workers", type=int, default=None,
                       help="worker processes (--executor processes, implied when given "
                            "alone) or LocalCluster workers, one thread each (default: one "
                            "per core)")
    sweep.add_argument("--task-size", type=int, default=None,
                       help="runs per Dask task (default 4 x batch)")
    sweep.add_argument("--order", choices=("spread", "file"), default="spread",
                       help="spread (default): points in bit-reversed order, so a campaign "
                            "stopped early samples the whole grid evenly; file: as listed")
    sweep.add_argument("--append", action="store_true",
                       help="add the runs to an --out that holds another campaign (refused "
                            "without it); the file keeps its first campaign's name and sweep "
                            "text and lists the added ones")
    sweep.add_argument("--configurations", action="store_true",
                       help="also store final positions, velocities, spins and contacts")
    sweep.add_argument("--retry-failed", action="store_true",
                       help="run again the points stored as failed")
    sweep.add_argument("--time-limit", type=float, default=None, metavar="HOURS",
                       help="start no new run after this many hours (runs in flight "
                            "finish); rerun to resume")
    _add_set(sweep, "override a scene key at every point (TOML literal), may repeat")
    sweep.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                       help="run only the points whose scene has KEY = VALUE (TOML literal; "
                            "may repeat: values of one key are alternatives, different keys "
                            "must all hold), e.g. one N per process")
    sweep.set_defaults(func=cmd_sweep)
    modes = "\n".join(f"  {name + (' (default)' if name == 'ensemble' else ''):<20s}{text}"
                      for name, text in SENSITIVITY_MODES)
    sens = sub.add_parser(
        "sensitivity", help="how the void ratio depends on ln sigma_e, ln sigma_c or ln p",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_para("How the void ratio (and packing fraction and Z) depends on the log "
                          "of sigma_e, sigma_c or the pressure, the other physical inputs held "
                          "fixed. Which mode answers which question:") + "\n" + modes
        + "\n\n" + _para(
            "ensemble: d E[e] / d ln(parameter) of full compactions, each run to its stop "
            "rule: for each of --seeds seeds the same packing is run at the parameter x "
            "e^(+h) and x e^(-h), and the slopes of these pairs are averaged, with a "
            "standard error over the seeds. Its cost is 2 x seeds full compactions per "
            "parameter (16 by default): measured on a shared 2-core CPU, about 5 minutes at "
            "N = 200 and 8-25 minutes at N = 500.")
        + "\n\n" + _para(
            "forward, reverse: the pathwise derivative after exactly --steps steps, through "
            "the compiled simulation (forward: jax.jvp, about 3 forward runs of --steps steps, "
            "memory as one; reverse: jax.grad through a checkpointed scan, 11-14 forward "
            "runs, memory ~ sqrt(steps)). It equals the central difference of two "
            "'jaxcompact run's with max_steps = STEPS and stop_ratio = 0, and loses meaning "
            "beyond a few hundred to a thousand steps, once contacts switch: the flight "
            "before the particles meet, not where a compaction ends.")
        + "\n\n" + _para("Exit code 2: bad input."),
        epilog="Scene keys:\n" + scene_help)
    sens.add_argument("scene", help="scene TOML file")
    sens.add_argument("--wrt", action="append", default=[],
                      help="sigma_e (default), sigma_c or pressure; may repeat")
    sens.add_argument("--mode", choices=[name for name, _ in SENSITIVITY_MODES],
                      default="ensemble", help="ensemble (default), forward or reverse (above)")
    sens.add_argument("--seeds", type=int, default=None, metavar="K",
                      help=f"ensemble: seeds, from the scene's seed on (default "
                           f"{ENSEMBLE_SEEDS}, at least 2)")
    sens.add_argument("--h", type=float, default=None, metavar="H",
                      help=f"ensemble: the step in ln(parameter), the slope's resolution "
                           f"(default {ENSEMBLE_H}: a factor e^(2H) = "
                           f"{math.exp(2 * ENSEMBLE_H):.2f} between a pair's runs)")
    sens.add_argument("--batch", type=int, default=None, metavar="B",
                      help="ensemble: slots per compiled batch (default 1 on a CPU, 16 on a "
                           "GPU)")
    sens.add_argument("--steps", type=int, default=None,
                      help="forward, reverse: the horizon in steps (default 1000)")
    sens.add_argument("--json", default=None, metavar="OUT.json",
                      help="write the result (keys wrt, steps, mode, void_ratio, derivative, "
                           "cost_vs_forward, peak_memory_mb, ...; the ensemble adds stderr, "
                           "stderr_packing_fraction, stderr_Z, h, seeds, slopes, runs, "
                           "converged)")
    _add_set(sens, "override a scene key (TOML literal), may repeat")
    sens.set_defaults(func=cmd_sensitivity)
    for name, text, func in (
            ("fit", "fit the joint model of e (e_min, the e_max law, the master curve and "
                    "the collapse exponent), the collapse exponents of Z+ and Z-; collapse "
                    "metrics",
             cmd_fit),
            ("figures", "draw the reference study's figures from a campaign file",
             cmd_figures)):
        cmd = sub.add_parser(name, help=text, description=text + " (the reference "
                             "study's scaling analysis, docs/analysis.md: one joint model "
                             "of e in all usable runs, bootstrap CIs over runs; flagged "
                             "runs are shown, never used in fits: failed, not converged, "
                             "sigma_c/sigma_e > 0.05, outliers of the joint fit). Exit code 2: "
                             "bad input.")
        cmd.add_argument("file", nargs="+",
                         help="campaign (or run) HDF5 file(s); several are analysed as one set "
                              "of runs, e.g. the main grid with its damping, wall-mass and "
                              "initial-void families (a run in two files counts once)")
        cmd.add_argument("--p-ref", type=float, default=0.01, metavar="MPA",
                         help="reference pressure p_Delta of the e_max law (default 0.01 MPa; "
                              "the fitted curve does not depend on it)")
        cmd.add_argument("--include-unconverged", action="store_true",
                         help="use runs that hit max_steps before their stop rule")
        cmd.add_argument("--bootstrap", type=int, default=400,
                         help="bootstrap resamples for the confidence intervals (default 400)")
        cmd.add_argument("--level", type=float, default=0.9,
                         help="confidence level of the bootstrap intervals (default 0.9)")
        cmd.add_argument("--measure", choices=("box", "bulk"), default="box",
                         help="box (default): the whole-box scalars (void_ratio, Z, ...); "
                              "bulk: those of the box's interior (run attributes bulk_void_ratio, "
                              "bulk_Z, ...)")
        cmd.add_argument("--gamma", type=float, default=None, metavar="G",
                         help="fix the collapse exponent of e in eta (p/sigma_e)^G (0.5: "
                              "the reference's eta* form; default: fitted)")
        cmd.set_defaults(func=func)
        if name == "fit":
            cmd.add_argument("--json", default=None, metavar="FIT.json",
                             help="write the fit (keys collapse_exponent, "
                                  "collapse_exponent_Z_plus, collapse_exponent_Z_minus, e_min, "
                                  "e_max_law, master_curve, outliers, collapse, ...)")
        else:
            cmd.add_argument("--out", required=True, metavar="DIR", help="output folder")
            cmd.add_argument("--formats", default="png,pdf",
                             help="comma-separated: png, pdf, svg (default png,pdf)")
    export = sub.add_parser(
        "export", help="write a run's final configuration as VTK files (ParaView, OVITO)",
        description="Write particles.vtu (diameter, velocity, spin, coordination), "
                    "contacts.vtu (segments with f_n, |f_t|, tensile flag) and walls.vtu for "
                    "one run, or for every run stored with its configuration (one folder "
                    "each). Exit code 2: bad input.")
    export.add_argument("file", help="run or campaign HDF5 file")
    export.add_argument("--run", default=None, metavar="ID", help="the run to export")
    export.add_argument("--vtk", required=True, metavar="DIR", help="output folder")
    export.set_defaults(func=cmd_export)
    merge = sub.add_parser(
        "merge", help="fold campaign files of one sweep file into one",
        description="Add the runs of FILE... to OUT (created if missing): pieces of one sweep "
                    "file run apart, e.g. one --only slice per core, each with its own --out. "
                    "Runs OUT already holds are kept; files of different sweep files are "
                    "refused. Exit code 2: bad input.")
    merge.add_argument("out", help="campaign HDF5 file to write (created or extended)")
    merge.add_argument("files", nargs="+", help="campaign HDF5 files to fold in")
    merge.set_defaults(func=cmd_merge)
    show = sub.add_parser(
        "show", help="print a table of the runs in an HDF5 file",
        description="Print one line per run of a run or campaign file (unmerged parts of a "
                    "running sweep included): the scene's sigma_c, p and sigma_e, status, "
                    "whether it converged, steps, void ratio e and coordination Z, Z+, Z-, "
                    "then counts of done, converged and failed runs. Exit code 2: bad input.")
    show.add_argument("file", help="run or campaign HDF5 file")
    show.add_argument("--wide", action="store_true",
                      help="every stored scalar under its attribute name, with seed, "
                           "stop_reason and the force-tail exponents beta+ and beta- (wider "
                           "than 100 columns)")
    show.set_defaults(func=cmd_show)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, InputError) as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # Output piped into head and the like: the reader has what it wanted.
        sys.stderr.close()
        return 0
    except (FileNotFoundError, ValueError, OSError) as err:
        print(f"jaxcompact: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Finished runs are already stored; a sweep rerun resumes from them.
        print("jaxcompact: interrupted (stored runs are kept; rerun the same command to "
              "resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
