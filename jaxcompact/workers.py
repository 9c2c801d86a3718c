"""Per-core worker processes of a campaign: the default way a sweep runs on a CPU.

A campaign's coordinator (``sweep.run_campaign`` with the ``processes`` executor) holds
the store's lock and starts one worker per core it may run on.  Each worker is a fresh
interpreter that pins itself to its core and has single-threaded XLA in its environment
before JAX is imported; it takes one scene at a time from the coordinator, runs it at
batch width 1 (a run alone, bit for bit) and sends the result back, with its particle-steps
after every chunk for the progress line.  Only the coordinator writes the store, each
finished run at once as its own part file, so a kill of any process loses only the runs in
flight and a rerun resumes.  A worker whose coordinator has gone ends itself.

Messages (pickled over a pipe): coordinator -> worker: a Scene, or None to stop; worker ->
coordinator: ("steps", particle-steps of the run so far), ("result", Result, compilations
so far) or ("error", text) for a run that raised (it stays pending).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection, Pipe, wait
from pathlib import Path

from .batch import Batch
from .integrate import TRACES

#: XLA settings for one-thread workers: small systems run faster one per core than split
#: over two (measured in the throughput benchmark), so a CPU campaign runs one per core.
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

#: Batch width of a worker: at N = 500 a member of a B = 8 batch costs 0.84 ms per step
#: against 0.5-0.7 ms for a run alone on one core (benchmarks/sweep_throughput.py).
WORKER_BATCH = 1

#: How a worker starts: pinned first, so that every thread JAX starts inherits the core.
#: The coordinator's own package comes first on the path, whatever the working directory.
#: It ends with os._exit: the interpreter's own teardown, with XLA's compiled programs
#: loaded, took 0.8 s a worker, which the coordinator waited for, worker after worker, at
#: the campaign's end.  A worker holds nothing to write then (its results went over the
#: pipe; only the coordinator writes the store).
_START = ("import os, sys; os.sched_setaffinity(0, {int(sys.argv[1])}); "
          "sys.path.insert(0, sys.argv[3]); "
          "from jaxcompact.workers import serve; serve(int(sys.argv[2])); "
          "sys.stdout.flush(); sys.stderr.flush(); os._exit(0)")
_PACKAGE_PARENT = str(Path(__file__).resolve().parent.parent)

#: Fresh workers started on one core after its worker died, before the core is left idle.
MAX_RESTARTS = 3


def cores() -> list[int]:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def worker_env() -> dict[str, str]:
    """A worker's environment: single-threaded XLA on the CPU, whatever the caller's."""
    flags = os.environ.get("XLA_FLAGS", "")
    return dict(os.environ, XLA_FLAGS=f"{flags} {SINGLE_THREAD_XLA}".strip(),
                JAX_PLATFORMS="cpu")


def _watch_parent(parent: int) -> None:
    """End this worker once its coordinator has gone (killed, for example): a run in
    flight here would otherwise go on with no one to store it."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(3)


def serve(fd: int) -> None:
    """A worker's loop: run each scene the coordinator sends, until None or the pipe ends."""
    conn = Connection(fd)
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    try:
        while True:
            try:
                scene = conn.recv()
            except EOFError:
                return
            if scene is None:
                return
            try:
                results = []
                Batch([scene], WORKER_BATCH, results.append,
                      lambda b: conn.send(("steps", b.particle_steps))).run()
                conn.send(("result", results[0], sum(TRACES.values())))
            except Exception:  # a bug, not a failed run (Batch stores those): report it
                conn.send(("error", traceback.format_exc(limit=8)))
    except KeyboardInterrupt:  # the terminal's Ctrl-C reaches the workers too
        return
    except (BrokenPipeError, ConnectionResetError):  # the coordinator has gone
        return


class Worker:
    """One worker process on one core, seen from the coordinator."""

    def __init__(self, core: int):
        self.core = core
        self.conn, child = Pipe()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _START, str(core), str(child.fileno()), _PACKAGE_PARENT],
            env=worker_env(), pass_fds=(child.fileno(),))
        child.close()
        self.scene = None
        self.steps = 0  # particle-steps of the run in flight
        self.traces = 0

    def give(self, scene) -> None:
        self.scene, self.steps = scene, 0
        self.conn.send(scene)

    def stop(self, wait_s: float = 10.0) -> None:
        """Ask the worker to end (it is idle) or end it (a run in flight is abandoned)."""
        try:
            if self.scene is None:
                self.conn.send(None)
        except OSError:
            pass
        self.conn.close()
        try:
            self.proc.wait(wait_s if self.scene is None else 0.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def run_processes(scenes, keep: Callable, progress, workers: int | None,
                  deadline: float | None, log: Callable[[str], None]) -> int:
    """Run ``scenes`` on per-core workers (in the given order, each to the next free
    worker), handing each finished result to ``keep`` in this process; returns the
    compilations the workers made.  Runs not finished (past ``deadline``, or on a worker
    that died) stay pending.  A worker that dies (killed, out of memory) is replaced on its
    core by a fresh one, at most MAX_RESTARTS times per core, so that one lost process does
    not halve the rest of a campaign."""
    if not scenes:
        return 0
    allowed = cores()
    count = min(workers or len(allowed), len(scenes))
    pending = deque(scenes)
    pool = [Worker(allowed[k % len(allowed)]) for k in range(count)]
    log(f"{count} worker process(es), one thread each, on core(s) "
        f"{', '.join(str(w.core) for w in pool)}, batch of {WORKER_BATCH}")
    finished_steps = 0
    restarts: dict[int, int] = {}

    def next_run(worker: Worker) -> None:
        worker.scene, worker.steps = None, 0
        if pending and deadline is not None and time.monotonic() > deadline:
            log(f"time limit reached: {len(pending)} runs stay pending (rerun to resume)")
            pending.clear()
        if pending:
            worker.give(pending.popleft())

    try:
        for worker in pool:
            next_run(worker)
        while busy := {w.conn: w for w in pool if w.scene is not None}:
            progress.running = len(busy)
            for conn in wait(list(busy), timeout=progress.interval):
                worker = busy[conn]
                try:
                    message = conn.recv()
                except (EOFError, OSError):  # a killed worker's pipe may also be reset
                    code = worker.proc.wait()
                    note = (f"worker on core {worker.core} ended (exit code {code}) during a "
                            f"run of N = {worker.scene.n_particles}: it stays pending")
                    worker.scene, worker.steps = None, 0
                    restarts[worker.core] = restarts.get(worker.core, 0) + 1
                    if pending and restarts[worker.core] <= MAX_RESTARTS:
                        fresh = Worker(worker.core)
                        pool[pool.index(worker)] = fresh
                        note += f"; a fresh worker takes its core (restart {restarts[fresh.core]})"
                        next_run(fresh)
                    log(note)
                    continue
                if message[0] == "steps":
                    worker.steps = message[1]
                elif message[0] == "result":
                    _, result, worker.traces = message
                    finished_steps += result.scalars["steps"] * result.scene.n_particles
                    next_run(worker)
                    progress.particle_steps = finished_steps + sum(w.steps for w in pool)
                    keep(result)
                else:
                    log(f"worker on core {worker.core} raised on a run (it stays "
                        f"pending):\n{message[1]}")
                    next_run(worker)
            progress.particle_steps = finished_steps + sum(w.steps for w in pool)
            progress.show()
    finally:
        for worker in pool:
            worker.stop()
    return sum(w.traces for w in pool)
