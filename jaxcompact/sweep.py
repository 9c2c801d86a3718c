"""Campaigns: expand a sweep file into scenes, batch them by shape, run, store resumably.

Sweep file (TOML)::

    [scene]              # base scene keys (physical units)
    n_particles = 500
    [grid]               # each key maps to a list; the campaign is their Cartesian product
    sigma_c_mpa = [0.002, 0.2, 20]
    pressure_mpa = [0.01, 0.1]
    replicas = 2         # each point with seeds seed, seed + 1, ...
    [[point]]            # optional extra explicit points (keys over the base)
    sigma_c_mpa = 400

``[[grid]]`` (an array of grid tables) instead of ``[grid]`` runs the union of their
products: a family whose one level needs other settings (another time step, say) is a
second grid, not a list of points.  ``replicas`` is the campaign's: the tables that give
it must agree.

Executors: ``processes`` (the default on a CPU) runs one pinned, single-threaded worker
process per core, each run alone at batch width 1, this process writing the store (see
:mod:`jaxcompact.workers`); ``local`` (the default on a GPU, and whenever a batch width is
given) runs every shape group in this process as a refilled, vmapped batch (its batch axis
split over the local JAX devices when there are several); ``dask`` sends pieces of the
groups as tasks to a Dask distributed cluster (a LocalCluster unless a scheduler address is
given) and the client alone writes the store.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import jax

from .batch import Batch, shape_key
from .integrate import TRACES
from .scene import KEYS, InputError, Scene, SceneError, read_toml, suggest, unknown_key
from .store import CampaignStore, _plain, run_id
from .system import refused_result
from .workers import SINGLE_THREAD_XLA, WORKER_BATCH, run_processes

EXECUTORS = ("processes", "local", "dask")
#: Batch width of the in-process executors when none is given.
DEFAULT_BATCH = 16


@dataclasses.dataclass
class Campaign:
    name: str
    text: str
    scenes: list[Scene]


def load_sweep(path: str | Path, overrides: dict[str, Any] | None = None) -> Campaign:
    """Read and validate a sweep file; every scene is checked before anything runs."""
    path = Path(path)
    source = f"sweep file {path}"
    text, data = read_toml(path, "sweep file")
    tables = ("scene", "grid", "point")
    extra = sorted(set(data) - set(tables))
    if extra:
        raise InputError(source, f"unknown table [{extra[0]}]{suggest(extra[0], tables)} "
                                 "(allowed: [scene], [grid] or [[grid]], [[point]])")
    base = dict(data.get("scene", {}))
    grids = data.get("grid", {})
    if isinstance(grids, dict):
        grids = [grids]
    if not isinstance(grids, list) or not all(isinstance(g, dict) for g in grids):
        raise InputError(source, "[grid] must be a table, or [[grid]] an array of tables")
    grids = [dict(g) for g in grids]
    given = [g.pop("replicas") for g in grids if "replicas" in g]
    replicas = given[0] if given else 1
    for value in given:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(source, f"[grid] replicas must be an integer >= 1, got {value!r}")
    if len(set(given)) > 1:
        raise InputError(source, f"the [[grid]] tables give different replicas: {given}")
    combos: list[dict[str, Any]] = []
    for grid in grids:
        for key, values in grid.items():
            if key not in KEYS:
                raise unknown_key(key, " in [grid]")
            if not isinstance(values, list) or not values:
                raise SceneError(key, f"[grid] values must be a non-empty list, got {values!r}")
        if grid:
            combos += [dict(zip(grid, values, strict=True))
                       for values in itertools.product(*grid.values())]
    points = data.get("point", [])
    if not isinstance(points, list) or not all(isinstance(p, dict) for p in points):
        raise InputError(source, "[[point]] must be an array of tables")
    combos += [dict(p) for p in points]
    if not combos:
        if not base:
            raise InputError(source, "holds no [scene], [grid] or [[point]]: nothing to run")
        combos = [{}]  # a [scene] alone is a campaign of one point
    overrides = dict(overrides or {})
    scenes: list[Scene] = []
    seen: set[str] = set()
    for number, combo in enumerate(combos):
        values = {**base, **combo, **overrides}
        seed = values.get("seed", KEYS["seed"][1])
        for replica in range(replicas):
            values["seed"] = seed + replica
            try:
                scene = Scene.from_dict(values)
            except SceneError as err:
                where = ", ".join(f"{k} = {v!r}" for k, v in combo.items()) or "[scene]"
                raise SceneError(err.key, f"{err.message} (campaign point {number}: {where})") \
                    from None
            rid = run_id(scene)
            if rid not in seen:
                seen.add(rid)
                scenes.append(scene)
    return Campaign(path.stem, text, scenes)


def select(campaign: Campaign, only: list[tuple[str, Any]]) -> Campaign:
    """The points of ``campaign`` whose scene has each given key at one of its given values
    (values of one key are alternatives, different keys must all hold): a slice of a sweep
    file to run as its own resumable piece, for example one N per core."""
    if not only:
        return campaign
    wanted: dict[str, list[Any]] = {}
    for key, value in only:
        if key not in KEYS:
            raise unknown_key(key, " in --only")
        wanted.setdefault(key, []).append(value)

    def matches(scene: Scene, key: str) -> bool:
        have = getattr(scene, key)
        return any(have == value or (isinstance(have, float) and not isinstance(value, bool)
                                     and isinstance(value, (int, float))
                                     and math.isclose(have, value, rel_tol=1e-12))
                   for value in wanted[key])

    scenes = [s for s in campaign.scenes if all(matches(s, k) for k in wanted)]
    if not scenes:
        present = "; ".join(
            f"{k}: " + ", ".join(map(repr, sorted({getattr(s, k) for s in campaign.scenes},
                                                   key=repr)))
            for k in wanted)
        raise InputError("--only", f"selects none of the {len(campaign.scenes)} runs of "
                                   f"{campaign.name} (its values: {present})")
    return Campaign(campaign.name, campaign.text, scenes)


def spread_order(n: int) -> list[int]:
    """0..n-1 in bit-reversed (van der Corput) order: every prefix samples the whole range
    evenly, so a campaign stopped early is a coarse version of the full grid rather than its
    first rows."""
    bits = max(1, (n - 1).bit_length())
    return sorted(range(n), key=lambda i: int(f"{i:0{bits}b}"[::-1], 2))


def group_by_shape(scenes: list[Scene]) -> list[list[Scene]]:
    """Scenes that can share one compiled batch, in campaign order."""
    groups: dict[tuple, list[Scene]] = {}
    for scene in scenes:
        groups.setdefault(shape_key(scene), []).append(scene)
    return list(groups.values())


class SweepProgress:
    """Live campaign progress on stderr: runs done / failed / running / pending,
    particle-steps per second, points per hour and an ETA."""

    def __init__(self, total: int, already: int, stream=None, interval: float | None = None):
        self.stream = stream or sys.stderr
        tty = self.stream.isatty()
        self.interval = interval if interval is not None else (1.0 if tty else 30.0)
        self.total, self.already = total, already
        self.done = self.failed = self.running = 0
        self.particle_steps = 0
        self.started = time.perf_counter()
        self.last = 0.0

    def result(self, result) -> None:
        self.done += 1
        self.failed += result.scalars["status"] == "failed"
        if result.scalars["status"] == "failed":
            self.stream.write(f"\nrun failed: {result.scalars['failure']}\n")
        self.show()

    def show(self, final: bool = False) -> None:
        now = time.perf_counter()
        if not final and now - self.last < self.interval:
            return
        self.last = now
        elapsed = now - self.started
        pending = self.total - self.already - self.done - self.running
        rate = self.particle_steps / elapsed if elapsed > 0 else 0.0
        per_hour = 3600.0 * self.done / elapsed if elapsed > 0 else 0.0
        remaining = pending + self.running
        eta = f"{remaining / per_hour:.2f} h" if per_hour > 0 and remaining else "?"
        if not remaining:
            eta = "0"
        line = (f"runs {self.already + self.done}/{self.total} done ({self.failed} failed), "
                f"{self.running} running, {max(pending, 0)} pending | "
                f"{rate / 1e6:.3g} M particle-steps/s, {per_hour:.3g} runs/h | ETA {eta} "
                f"[{elapsed:.0f} s]")
        tty = self.stream.isatty()
        end = "\n" if final or not tty else ""
        self.stream.write(("\r" if tty else "") + line + end)
        self.stream.flush()


def _pieces(group: list[Scene], size: int) -> list[list[Scene]]:
    return [group[i:i + size] for i in range(0, len(group), size)]


def run_batch(scenes: list[Scene], width: int, capacity_multiplier: float = 1.25):
    """Run scenes of one shape as one refilled batch and return their results (the Dask
    task; also usable directly)."""
    results = []
    Batch(scenes, width, results.append, capacity_multiplier=capacity_multiplier).run()
    return results


def choose_executor(executor: str | None = None, batch: int | None = None,
                    workers: int | None = None) -> tuple[str, int]:
    """The executor and batch width a sweep runs with, from what was asked.  Nothing asked:
    the fastest this machine gives, one pinned single-threaded worker process per core at
    batch width 1 on a CPU backend, one in-process batch of 16 otherwise (a GPU).  A batch
    width alone asks for one in-process batch of that width; ``workers`` alone for that many
    worker processes."""
    if executor is not None and executor not in EXECUTORS:
        raise InputError("--executor", "must be " + ", ".join(f'"{e}"' for e in EXECUTORS)
                         + f", got {executor!r}")
    if batch is not None and batch < 1:
        raise InputError("--batch", f"must be >= 1, got {batch}")
    if workers is not None and workers < 1:
        raise InputError("--workers", f"must be >= 1, got {workers}")
    if executor is None:
        if batch is not None:
            executor = "local"
        elif workers is not None:
            executor = "processes"
        else:
            # The backend is looked at only here, once the input has been checked.
            executor = "processes" if jax.default_backend() == "cpu" else "local"
    if executor == "processes":
        if batch not in (None, WORKER_BATCH):
            raise InputError("--batch", f"worker processes run at batch width {WORKER_BATCH}; "
                                        "a wider batch runs in one process (--executor local)")
        return executor, WORKER_BATCH
    if executor == "local" and workers is not None:
        raise InputError("--workers", "applies to --executor processes or dask")
    return executor, batch or DEFAULT_BATCH


def campaign_attrs(campaign: Campaign, out: str | Path, append: bool) -> dict[str, Any]:
    """The root attributes a sweep writes into ``out``.  A file of another campaign (another
    sweep file's name) is refused unless ``append``: then it keeps its own name and sweep
    text, and the added campaigns' names and texts are listed beside them."""
    attrs = {"campaign": campaign.name, "campaign_toml": campaign.text}
    out = Path(out)
    if not out.exists():
        return attrs
    try:
        with h5py.File(out, "r") as fh:
            held = {k: _plain(v) for k, v in fh.attrs.items()}
    except OSError as err:
        raise InputError("--out", f"{out} is not a readable HDF5 file ({err})") from None
    first = str(held.get("campaign", ""))
    if "schema_version" not in held:
        raise InputError("--out", f"{out} is not a jaxcompact campaign file")
    if not first or first == campaign.name:
        return attrs
    if not append:
        raise InputError("--out", f"{out} holds the campaign {first!r}, not "
                                  f"{campaign.name!r}; give another --out, or --append to "
                                  "add these runs to it")
    added = json.loads(held.get("added_campaigns", "[]"))
    if campaign.name not in [a["campaign"] for a in added]:
        added.append({"campaign": campaign.name, "campaign_toml": campaign.text})
    return {"campaign": first, "campaign_toml": held.get("campaign_toml", ""),
            "added_campaigns": json.dumps(added)}


def run_campaign(campaign: Campaign, out: str | Path, batch: int | None = None,
                 executor: str | None = None, scheduler: str | None = None,
                 workers: int | None = None, task_size: int | None = None,
                 with_configuration: bool = False, retry_failed: bool = False,
                 time_limit_h: float | None = None, progress: SweepProgress | None = None,
                 log: Callable[[str], None] | None = None,
                 order: str = "spread", append: bool = False) -> dict[str, Any]:
    """Run every scene of ``campaign`` that ``out`` does not hold yet; returns a summary.
    ``executor``/``batch``/``workers``: see :func:`choose_executor` (left out: the fastest
    for this machine).  ``order``: "spread" (default; see :func:`spread_order`; worker
    processes take the costliest runs, N x max_steps, first) or "file"."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if order not in ("spread", "file"):
        raise InputError("--order", f'must be "spread" or "file", got {order!r}')
    executor, batch = choose_executor(executor, batch, workers)
    attrs = campaign_attrs(campaign, out, append)
    store = CampaignStore(out, attrs, with_configuration=with_configuration)
    try:
        skip = {rid for rid, status in store.statuses.items()
                if status == "done" or not retry_failed}
        scenes = campaign.scenes
        if order == "spread":
            scenes = [scenes[i] for i in spread_order(len(scenes))]
        todo = [s for s in scenes if run_id(s) not in skip]
        already = len(campaign.scenes) - len(todo)
        if already:
            log(f"resuming {out}: {already} of {len(campaign.scenes)} runs already stored")
        refused = [s for s in todo if s.refusal()]
        todo = [s for s in todo if not s.refusal()]
        groups = group_by_shape(todo)
        progress = progress or SweepProgress(len(campaign.scenes), already)
        deadline = None if time_limit_h is None else time.monotonic() + 3600.0 * time_limit_h
        stored = []
        traces = 0

        def keep(result):
            stored.append(store.add(result))
            progress.result(result)

        if refused:
            log(f"{len(refused)} run(s) refused before their first step and stored as failed: "
                f"{refused[0].refusal()}")
            for scene in refused:
                keep(refused_result(scene))

        if executor == "processes":
            if order == "spread":
                # The longest runs first (stable: spread order among equals), so that no
                # core is left with a long run while the others have nothing to do.
                todo.sort(key=lambda s: -s.n_particles * s.max_steps)
            traces = run_processes(todo, keep, progress, workers, deadline, log)
        elif executor == "local":
            _run_local(groups, batch, keep, progress, deadline, log)
        else:
            _run_dask(groups, batch, keep, progress, scheduler, workers,
                      task_size or 4 * batch, deadline, log)
        progress.running = 0
        progress.show(final=True)
    finally:
        store.close()
    return {"stored": len(stored), "already": already, "groups": len(groups),
            "traces": sum(TRACES.values()) + traces, "executor": executor, "batch": batch}


def _run_local(groups, batch, keep, progress, deadline, log) -> None:
    for group in groups:
        if deadline is not None and time.monotonic() > deadline:
            log("time limit reached: the remaining runs stay pending (rerun to resume)")
            return
        first = group[0]
        before = sum(TRACES.values())
        started = progress.particle_steps

        def on_chunk(b, started=started):
            progress.running = b.running
            progress.particle_steps = started + b.particle_steps
            if deadline is not None and time.monotonic() > deadline and b.pending:
                log(f"time limit reached: {len(b.pending)} runs of this group stay pending")
                b.pending.clear()
            progress.show()

        runner = Batch(group, batch, keep, on_chunk)
        log(f"batch of {runner.width} for {len(group)} runs: N = {first.n_particles}, "
            f"{first.dtype}; {physics_words(runner.physics)}")
        runner.run()
        log(f"  compiled the batched step {sum(TRACES.values()) - before} time(s) for this "
            f"group (one per neighbour-list width; {runner.capacity} slots at the end)")


def _dask_client(scheduler, workers, stack: contextlib.ExitStack):
    """A client and, without a scheduler address, the LocalCluster it runs on; ``stack``
    closes them and removes the cluster's scratch space."""
    # Dask is the optional "cluster" extra: imported only when asked for.
    from distributed import Client, LocalCluster

    if scheduler:
        return stack.enter_context(Client(scheduler))
    import dask

    n = workers or os.cpu_count() or 1
    # Dask's default scratch space, a dask-scratch-space folder in the system temporary
    # directory, outlives the cluster.  The scheduler takes its folder from the config
    # and the workers from local_directory, so both point here.
    scratch = stack.enter_context(tempfile.TemporaryDirectory(
        prefix="jaxcompact-dask-", ignore_cleanup_errors=True))
    stack.enter_context(dask.config.set({"temporary-directory": scratch}))
    cluster = stack.enter_context(LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
        local_directory=scratch,
        env={"XLA_FLAGS": SINGLE_THREAD_XLA, "JAX_PLATFORMS": "cpu"}))
    return stack.enter_context(Client(cluster))


def _run_dask(groups, batch, keep, progress, scheduler, workers, task_size, deadline,
              log) -> None:
    from distributed import as_completed  # the optional extra, as in _dask_client

    with contextlib.ExitStack() as stack:
        client = _dask_client(scheduler, workers, stack)
        log(f"dask: {len(client.scheduler_info()['workers'])} workers at "
            f"{client.scheduler.address}")
        tasks = [piece for group in groups for piece in _pieces(group, task_size)]
        futures = {client.submit(run_batch, piece, batch, pure=False): piece
                   for piece in tasks}
        progress.running = min(len(futures) * batch, sum(len(t) for t in tasks))
        for future in as_completed(futures):
            piece = futures[future]
            try:
                results = future.result()
            except Exception as err:  # a lost worker or a crash: the runs stay pending
                log(f"dask task of {len(piece)} runs raised {type(err).__name__}: {err}; "
                    "they stay pending")
                continue
            progress.running = max(progress.running - len(results), 0)
            progress.particle_steps += sum(r.scalars["steps"] * r.scene.n_particles
                                           for r in results)
            for result in results:
                keep(result)
            if deadline is not None and time.monotonic() > deadline:
                log("time limit reached: cancelling the tasks not finished yet")
                for other in futures:
                    other.cancel()
                break


def physics_words(physics) -> str:
    """A batch's physics switches (contact.Physics) in words, for the sweep's log."""
    parts = ["friction" if physics.friction else "frictionless pairs"]
    if physics.adhesion:
        parts.append("adhesion" + (" (walls too)" if physics.wall_adhesion else
                                   " (not at the walls)"))
    else:
        parts.append("no adhesion")
    if physics.damping:
        velocity = ("contact's own (implicit)" if physics.implicit_damping
                    else "predicted end-of-step" if physics.predicted_damping else "half-step")
        parts.append(f"damping at the {velocity} velocity"
                     + (", normal force clamped at zero" if physics.clamp else ""))
    else:
        parts.append("no damping")
    if physics.resolved:
        parts.append("contact onset and release resolved inside the step")
    parts.append("pressure-driven walls" if physics.moving_walls else "fixed walls")
    parts.append("wall friction" if physics.wall_friction else "frictionless walls")
    if physics.pair_float32:
        parts.append("pair law in float32 (mixed precision)")
    return ", ".join(parts)


def describe(campaign: Campaign) -> str:
    groups = group_by_shape(campaign.scenes)
    sizes = sorted({s.n_particles for s in campaign.scenes})
    return (f"campaign {campaign.name}: {len(campaign.scenes)} runs in {len(groups)} shape "
            f"group(s), N = {', '.join(map(str, sizes))}")
