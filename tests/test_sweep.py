"""Campaigns: batched runs equal single runs, refill order, failure isolation, one
compilation per shape, the kill-safe store (a real process killed mid-sweep), Dask and
device sharding."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from jaxcompact.scene import InputError, Scene, SceneError

# Short horizons: the dynamics is chaotic (rounding differences grow ~e-fold every
# ~150 steps here), so "the same run" is checked where rounding has not grown yet.
BASE = dict(n_particles=30, max_steps=1000, series_every=250, stationary_window=500,
            stationary_tol=0.1)
# Runs of different lengths, so that in a batch of 2 the third run fills the slot of the
# short one while the first is still going.
POINTS = [(1.0, 0.1, 0, 1000), (10.0, 1.0, 1, 500), (0.05, 0.5, 2, 1000)]


def campaign_scenes(**extra):
    return [Scene.from_dict({**BASE, "sigma_c_mpa": c, "pressure_mpa": p, "seed": s,
                             "max_steps": n, **extra})
            for c, p, s, n in POINTS]


def by_seed(results):
    return {r.scene.seed: r for r in results}


def assert_same_run(a, b, tol=1e-10):
    assert a.scalars["status"] == b.scalars["status"]
    assert a.scalars["steps"] == b.scalars["steps"]
    assert a.scalars["stop_reason"] == b.scalars["stop_reason"]
    assert a.scalars["Z"] == b.scalars["Z"]
    d = a.scene.diameter_m
    assert np.max(np.abs(a.final["positions"] - b.final["positions"])) / d < tol
    assert abs(a.scalars["void_ratio"] - b.scalars["void_ratio"]) < tol
    np.testing.assert_allclose(a.series["void_ratio"], b.series["void_ratio"], rtol=0,
                               atol=tol)


@pytest.fixture(scope="module")
def runs():
    """The same three scenes as single runs, in a refilled batch of 2 and reversed in a
    batch of 3, with the number of compilations of each batch."""
    from jaxcompact.batch import Batch
    from jaxcompact.integrate import TRACES
    from jaxcompact.simulation import Compaction

    scenes = campaign_scenes()
    single = by_seed(Compaction(s).run() for s in scenes)
    out = {}
    for name, order, width in (("b2", scenes, 2), ("b3", scenes[::-1], 3)):
        results = []
        before = sum(TRACES.values())
        Batch(order, width, results.append).run()
        out[name] = (by_seed(results), sum(TRACES.values()) - before)
    return single, out


def test_batched_runs_equal_single_runs(runs):
    single, batched = runs
    results, _ = batched["b2"]
    assert sorted(results) == [0, 1, 2]
    for seed, result in results.items():
        assert_same_run(result, single[seed])
    assert [results[s].scalars["steps"] for s in (0, 1, 2)] == [1000, 500, 1000]
    # A run alone steps on contact sub-lists between rebuilds; the vmapped batch does not,
    # and each record says which it did.
    for seed, result in results.items():
        assert single[seed].scalars["contact_sublist_refreshes"] > 0
        assert result.scalars["contact_sublist_refreshes"] == 0
        assert result.scalars["contact_sublist_fallbacks"] == 0
        assert result.scalars["contact_sublist_paired"] == 0


def test_refill_order_and_width_do_not_change_results(runs):
    _, batched = runs
    a, _ = batched["b2"]
    b, _ = batched["b3"]
    for seed in a:
        assert_same_run(a[seed], b[seed])


def test_one_compilation_per_shape(runs):
    _, batched = runs
    for results, traces in batched.values():
        assert all(r.scalars["neighbor_reallocations"] == 0 for r in results.values())
        assert traces == 1


def test_a_run_in_a_batch_of_one_is_the_run_alone_whatever_ran_before(runs):
    """At width 1 each run starts on its own lists, as a run alone does, not on lists sized
    by the runs before it in the process: a list's width changes the order of the slot sums,
    and rounding then grows in a chaotic run (a campaign point rerun alone gave e 0.856
    where its sweep had 0.862).  So a sweep run at --batch 1 is the run alone, bit for bit."""
    from jaxcompact.batch import Batch
    from jaxcompact.simulation import Compaction

    single, _ = runs
    # A packing whose list is narrower than the campaign scenes' (8 slots against 12: list
    # widths are rounded, so their own three packings give the same one).
    narrow = Scene.from_dict({**BASE, "sigma_c_mpa": 10.0, "pressure_mpa": 1.0, "seed": 5,
                              "max_steps": 500})
    single = {**single, 5: Compaction(narrow).run()}
    scenes = [*campaign_scenes(), narrow]
    widths = {s.seed: Compaction(s).neighbors.idx.shape[1] for s in scenes}
    # The widest list first, so that lists kept from it would be wider than the others' own.
    order = sorted(scenes, key=lambda s: -widths[s.seed])
    assert widths[order[0].seed] > widths[order[-1].seed]
    results = []
    Batch(order, 1, results.append).run()
    assert sorted(r.scene.seed for r in results) == [0, 1, 2, 5]
    for result in results:
        alone = single[result.scene.seed]
        assert np.array_equal(result.final["positions"], alone.final["positions"])
        assert result.scalars["void_ratio"] == alone.scalars["void_ratio"]
        assert result.scalars["steps"] == alone.scalars["steps"]
        for key in ("contact_sublist_refreshes", "contact_sublist_fallbacks",
                    "contact_sublist_paired"):
            assert result.scalars[key] == alone.scalars[key]


def test_list_overflow_in_a_batch_is_recovered(runs, monkeypatch):
    """A batch whose lists start with no headroom (no multiplier, no rounding) overflows as
    the box shrinks; it grows them and redoes the steps, so no contact is dropped: the runs
    match the single ones."""
    from jaxcompact import neighbors
    from jaxcompact.batch import Batch

    single, _ = runs
    monkeypatch.setattr(neighbors, "LIST_QUANTUM", 1)
    results = []
    Batch(campaign_scenes(), 2, results.append, capacity_multiplier=1.0).run()
    assert sum(r.scalars["neighbor_reallocations"] for r in results) > 0
    for result in results:
        assert_same_run(result, single[result.scene.seed], tol=1e-8)


def test_a_member_that_widens_the_near_wall_list_joins_the_batch(tmp_path):
    """A member needing a wider near-wall list reallocates the batch onto a new list
    template, and its own list must come from that template: a list of the old one carries
    other cell-list functions, and stacking it failed (a second batch at N = 2000 crashed
    on it).  Here a first member kept away from the walls sets a narrow near-wall list and
    a random packing in the same box widens it."""
    from jaxcompact import packing
    from jaxcompact.batch import Batch

    keys = dict(n_particles=60, initial_void_ratio=10.0, max_steps=20, series_every=10,
                stop_ratio=0.0, sigma_c_mpa=1.0)
    random = Scene.from_dict({**keys, "seed": 1})
    box = packing.box_for(60, 10.0)
    grid = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centre = (box / 2 + 1.1 * (grid - 1.5))[:60]  # at least 1.2 d from every wall
    assert np.all(centre > 1.2) and np.all(centre < box - 1.2)
    state = tmp_path / "centre.h5"
    with h5py.File(state, "w") as fh:
        fh["positions"] = centre * random.diameter_m
        fh["velocities"] = np.zeros((60, 3))
        fh.attrs["box_m"] = box * random.diameter_m
    inner = Scene.from_dict({**keys, "initial_state": str(state)})
    results = []
    batch = Batch([inner, random], 2, results.append)
    batch.run()
    assert batch.wall_capacity is not None and batch.wall_capacity > 16  # it was widened
    assert [r.scalars["status"] for r in results] == ["done", "done"]
    assert all(r.scalars["steps"] == 20 for r in results)


def test_failing_member_is_isolated(tmp_path, runs):
    from jaxcompact import packing
    from jaxcompact.batch import Batch

    single, _ = runs
    bad = Scene.from_dict({**BASE, "seed": 7})
    box = packing.box_for(bad.n_particles, bad.initial_void_ratio)
    positions = packing.random_packing(bad.n_particles, box, seed=7)
    velocities = np.zeros_like(positions)
    velocities[0, 0] = 100.0  # d per time unit: one step moves it farther than any skin
    path = tmp_path / "violent.h5"
    with h5py.File(path, "w") as fh:
        d = bad.diameter_m
        fh["positions"] = positions * d
        fh["velocities"] = velocities * bad.velocity_unit_m_s
        fh.attrs["box_m"] = box * d
    violent = bad.replace(initial_state=str(path))
    # The good members start from files too, holding exactly their generated packings, so
    # that all three share one shape (the box of a file-based scene comes from the file).
    from jaxcompact.simulation import initial_configuration

    members = [violent]
    for scene in campaign_scenes()[:2]:
        config = initial_configuration(scene)
        file = tmp_path / f"good{scene.seed}.h5"
        with h5py.File(file, "w") as fh:
            fh["positions"] = config["positions"] * scene.diameter_m
            fh["velocities"] = config["velocities"] * scene.velocity_unit_m_s
            fh.attrs["box_m"] = config["box"] * scene.diameter_m
        members.append(scene.replace(initial_state=str(file)))
    results = []
    batch = Batch(members, 3, results.append)
    batch.run()
    # The skin was widened for the violent member, and narrowed again once it had failed.
    assert batch.skin_increases > 0 and batch.skin == batch.base_skin
    found = by_seed(results)
    assert found[7].scalars["status"] == "failed"
    assert "skin" in found[7].scalars["failure"]
    for seed in (0, 1):
        assert found[seed].scalars["status"] == "done"
        # Wider lists than the single run's only reorder exact zeros in the force sums.
        assert_same_run(found[seed], single[seed], tol=1e-8)


SWEEP = """
[scene]
n_particles = 30
max_steps = {steps}
series_every = 250
stationary_window = 500
[grid]
sigma_c_mpa = [0.05, 1.0, 10.0]
pressure_mpa = [0.1, 1.0]
"""


#: Two runs too short for the stop rule, of the shape the batch tests compile.
SHORT = SWEEP.format(steps=500).replace("[0.05, 1.0, 10.0]", "[0.05, 10.0]") \
    .replace("[0.1, 1.0]", "[0.5]")


def _sweep_cmd(path, out, options=("--batch", "2")):
    return [sys.executable, "-m", "jaxcompact.cli", "sweep", str(path), "--out", str(out),
            *options]


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _stored(out: Path) -> int:
    from jaxcompact.store import run_statuses

    try:
        return len(run_statuses(out))
    except OSError:
        return 0


@pytest.mark.parametrize("options", [("--batch", "2"), ()], ids=["batch", "default"])
def test_killed_sweep_resumes_without_loss_or_duplicates(tmp_path, options):
    """One process with a batch, and the default (on a CPU: a coordinator and a worker
    process per core, the kill hitting the coordinator): the runs stored survive, the
    workers end with their coordinator, and a rerun stores each pending run once."""
    from jaxcompact.store import read_runs

    sweep = tmp_path / "kill.toml"
    sweep.write_text(SWEEP.format(steps=2500))
    out = tmp_path / "kill.h5"
    # The default's executor follows the backend: worker processes on a CPU.
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    # Its output goes to a file: a pipe nobody reads while the test waits would stall the
    # sweep once it filled (64 KiB of progress lines, or a chatty log).
    log = tmp_path / "killed.log"
    with open(log, "wb") as sink:
        proc = subprocess.Popen(_sweep_cmd(sweep, out, options), stdout=sink,
                                stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 300
        while _stored(out) < 1 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        seen = _stored(out)
        assert seen >= 1, "no run was stored within 300 s:\n" + log.read_text()[-2000:]
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    if not options:
        assert workers, "the default sweep started no worker process"
        # A worker whose coordinator has gone ends itself (it polls once a second).
        ended = time.monotonic() + 30
        while any(map(_alive, workers)) and time.monotonic() < ended:
            time.sleep(0.2)
        assert not any(map(_alive, workers))
    # Killed by the signal, not ended on its own: the kill really came mid-sweep.
    assert proc.returncode == -signal.SIGKILL
    before = read_runs(out)  # opens: whatever the kill interrupted, the file is complete
    # Every run stored when the kill came survives it ...
    assert len(before) >= seen
    # ... and the kill left work to resume (the sweep had not ended, see above).
    assert len(before) < 6
    done = subprocess.run(_sweep_cmd(sweep, out, options), capture_output=True, text=True,
                          env=env)
    assert done.returncode == 0, done.stderr
    assert f"{len(before)} of 6 runs already stored" in done.stderr
    # The rerun ran exactly the runs the kill left pending, no more.
    assert f"({6 - len(before)} run now," in done.stdout
    after = read_runs(out)
    assert len(after) == 6
    assert not out.with_name(out.name + ".parts").exists()
    with h5py.File(out, "r") as fh:
        assert len(fh["runs"]) == 6
        assert fh.attrs["schema_version"] == 1
    for rid, run in before.items():
        assert after[rid]["attrs"]["void_ratio"] == run["attrs"]["void_ratio"]
    again = subprocess.run(_sweep_cmd(sweep, out, options), capture_output=True, text=True,
                           env=env)
    assert again.returncode == 0 and "6 of 6 runs already stored" in again.stderr


def test_dask_executor_stores_what_local_stores(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    import tempfile

    from jaxcompact.store import read_runs
    from jaxcompact.sweep import load_sweep, run_campaign

    # Dask's default scratch folder would land in the system temporary directory, here
    # this folder, and stay after the sweep.
    system_tmp = tmp_path / "system_tmp"
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))

    sweep = tmp_path / "dask.toml"
    sweep.write_text(SHORT)
    campaign = load_sweep(sweep)
    quiet = lambda msg: None  # noqa: E731
    run_campaign(campaign, tmp_path / "local.h5", batch=2, log=quiet)
    run_campaign(campaign, tmp_path / "dask.h5", batch=2, executor="dask", workers=1,
                 log=quiet)
    assert list(system_tmp.iterdir()) == []
    local, dask = read_runs(tmp_path / "local.h5"), read_runs(tmp_path / "dask.h5")
    assert sorted(local) == sorted(dask) and len(local) == 2
    for rid in local:
        a, b = local[rid], dask[rid]
        for key in ("status", "steps", "stop_reason", "Z", "seed", "sigma_c_mpa"):
            assert a["attrs"][key] == b["attrs"][key]
        np.testing.assert_allclose(b["series"]["void_ratio"], a["series"]["void_ratio"],
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(b["profile"]["void_ratio"], a["profile"]["void_ratio"],
                                   rtol=0, atol=1e-9)


def _same_runs(a: dict, b: dict) -> None:
    """Two campaigns' stored runs are equal bit for bit (but for the wall-clock time)."""
    assert sorted(a) == sorted(b)
    for rid in a:
        keys = set(a[rid]["attrs"]) - {"wall_time_s"}
        assert keys == set(b[rid]["attrs"]) - {"wall_time_s"}
        for key in keys:
            x, y = a[rid]["attrs"][key], b[rid]["attrs"][key]
            assert x == y or (x != x and y != y), (rid, key, x, y)  # NaN equals NaN here
        for group in ("series", "profile", "final"):
            assert sorted(a[rid][group]) == sorted(b[rid][group])
            for key, value in a[rid][group].items():
                assert np.array_equal(value, b[rid][group][key], equal_nan=True), (rid, key)


def test_default_sweep_runs_on_worker_processes_as_one_process_at_batch_1(tmp_path,
                                                                         monkeypatch):
    """With no executor, batch or workers given, a CPU sweep runs one pinned single-threaded
    worker process per core (two here, one per run), each run alone: the stored runs are
    those of --batch 1 in one process, bit for bit.  The backend is taken as a CPU's
    whatever this machine has (the workers run on the CPU in any case), so the test runs
    everywhere."""
    from jaxcompact import sweep as sweep_module
    from jaxcompact.store import read_runs
    from jaxcompact.sweep import load_sweep, run_campaign
    from jaxcompact.workers import cores

    monkeypatch.setattr(sweep_module.jax, "default_backend", lambda: "cpu")
    sweep = tmp_path / "default.toml"
    sweep.write_text(SHORT)
    campaign = load_sweep(sweep)
    logged = []
    one = run_campaign(campaign, tmp_path / "one.h5", batch=1, log=logged.append)
    assert (one["executor"], one["batch"]) == ("local", 1)
    assert not any("worker process" in line for line in logged)
    default = run_campaign(campaign, tmp_path / "default.h5", log=logged.append)
    assert (default["executor"], default["batch"], default["stored"]) == ("processes", 1, 2)
    workers = min(len(cores()), 2)
    assert any(line.startswith(f"{workers} worker process(es)") for line in logged)
    assert default["traces"] >= 1  # the workers' compilations are counted
    assert not (tmp_path / "default.h5.parts").exists()
    assert not (tmp_path / "default.h5.lock").exists()
    _same_runs(read_runs(tmp_path / "default.h5"), read_runs(tmp_path / "one.h5"))


def test_a_worker_that_dies_is_replaced_and_its_run_stays_pending():
    """A worker killed mid-run (as the kernel's out-of-memory killer would) leaves its run
    pending, and a fresh worker on the same core runs the rest of the campaign."""
    import io

    from jaxcompact.sweep import SweepProgress
    from jaxcompact.workers import cores, run_processes

    # The first run is long, so that it is still running when its worker is killed, as
    # soon as the worker has reported its first chunk's steps.
    long_run = Scene.from_dict({**BASE, "sigma_c_mpa": 1.0, "pressure_mpa": 0.1, "seed": 0,
                                "max_steps": 100000, "stop_ratio": 0.0})
    scenes = [long_run] + campaign_scenes()[1:]
    kept, logged, killed = [], [], []

    class KillingProgress(SweepProgress):
        def show(self, final=False):
            if self.particle_steps > 0 and not killed:
                workers = _worker_children()
                assert len(workers) == 1
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
            super().show(final)

    progress = KillingProgress(len(scenes), 0, stream=io.StringIO(), interval=0.0)
    run_processes(scenes, kept.append, progress, 1, None, logged.append)
    assert killed
    died = [line for line in logged if "ended (exit code -9)" in line]
    assert len(died) == 1 and "a fresh worker takes its core (restart 1)" in died[0], logged
    assert f"on core(s) {cores()[0]}" in logged[0]
    # The killed run stays pending; the fresh worker ran the other two.
    assert sorted(r.scene.seed for r in kept) == [1, 2]
    assert not any(map(_alive, _worker_children()))


def _worker_children() -> list[int]:
    """This process's campaign workers (other tests may leave, e.g., a Dask process)."""
    found = []
    for pid in _children(os.getpid()):
        try:
            if b"workers import serve" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
        except OSError:
            pass
    return found


def test_options_override_the_default_executor(monkeypatch):
    from jaxcompact import sweep

    choose = sweep.choose_executor
    monkeypatch.setattr(sweep.jax, "default_backend", lambda: "cpu")
    assert choose() == ("processes", 1)
    assert choose(workers=3) == ("processes", 1)
    assert choose(batch=4) == ("local", 4)
    assert choose(batch=1) == ("local", 1)  # one process, as in a hand-made per-core slice
    assert choose("local") == ("local", 16)
    assert choose("processes", batch=1, workers=2) == ("processes", 1)
    assert choose("dask", workers=2) == ("dask", 16)
    assert choose("dask", batch=1) == ("dask", 1)
    monkeypatch.setattr(sweep.jax, "default_backend", lambda: "gpu")
    assert choose() == ("local", 16)
    assert choose(batch=256) == ("local", 256)
    for bad, option in ((dict(executor="processes", batch=4), "--batch"),
                        (dict(executor="local", workers=2), "--workers"),
                        (dict(workers=0), "--workers"), (dict(batch=0), "--batch"),
                        (dict(executor="threads"), "--executor")):
        with pytest.raises(InputError) as err:
            choose(**bad)
        assert err.value.source == option


def test_the_log_names_every_physics_switch_that_differs_from_the_default():
    from jaxcompact.contact import Physics
    from jaxcompact.sweep import physics_words

    def words(**keys):
        return physics_words(Physics.for_scene(Scene.from_dict({**BASE, **keys})))

    plain = words()
    for keys, phrase in ((dict(normal_clamp=True), "clamped at zero"),
                         (dict(contact_timing="resolved"), "resolved inside the step"),
                         (dict(damping_velocity="implicit"), "implicit"),
                         (dict(damping_velocity="half_step"), "half-step"),
                         (dict(dtype="mixed"), "mixed precision")):
        assert phrase not in plain and phrase in words(**keys), keys


def test_sweep_says_when_no_run_converged(tmp_path, capsys):
    from jaxcompact.cli import main
    from jaxcompact.store import read_runs

    # The dask test's local campaign (same shape, so no new compilation): 500 steps are
    # too few for the stop rule at any point.
    sweep = tmp_path / "short.toml"
    sweep.write_text(SHORT)
    out = tmp_path / "short.h5"
    assert main(["sweep", str(sweep), "--out", str(out), "--batch", "2"]) == 0
    captured = capsys.readouterr()
    assert [r["attrs"]["stop_reason"] for r in read_runs(out).values()] == ["max_steps"] * 2
    assert "2 done (0 of 2 converged), 0 failed, 0 pending of 2 runs" in captured.out
    warning = [line for line in captured.err.splitlines() if line.startswith("warning:")]
    assert warning == [
        "warning: none of 2 done runs converged (2 hit max_steps before their stop rule). "
        "'fit' and 'figures' leave them out of the fits unless given "
        "--include-unconverged; to let them finish, raise max_steps (--set max_steps=...) "
        "and write to a new --out"]


def test_batch_axis_is_split_over_two_devices(tmp_path, runs):
    single, _ = runs
    script = textwrap.dedent(f"""
        import numpy as np, jax
        from jaxcompact.batch import Batch
        from jaxcompact.scene import Scene
        assert len(jax.devices()) == 2
        base = {BASE!r}
        scenes = [Scene.from_dict({{**base, "sigma_c_mpa": c, "pressure_mpa": p, "seed": s,
                                   "max_steps": n}})
                  for c, p, s, n in {POINTS!r}]
        results = []
        b = Batch(scenes, 2, results.append)
        seen = []
        b.on_chunk = lambda batch: seen.append(len(batch.states.positions.sharding.device_set))
        b.run()
        assert min(seen) == 2, seen
        np.savez({str(tmp_path / "sharded.npz")!r},
                 **{{str(r.scene.seed): r.final["positions"] for r in results}})
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    sharded = np.load(tmp_path / "sharded.npz")
    for seed, result in single.items():
        d = result.scene.diameter_m
        assert np.max(np.abs(sharded[str(seed)] - result.final["positions"])) / d < 1e-10


# --- campaign files and the store (no simulation) ---------------------------------------
def sweep_text(tmp_path, text: str, overrides=None):
    """The campaign of a sweep file with this (indented) text."""
    from jaxcompact.sweep import load_sweep

    path = tmp_path / "c.toml"
    path.write_text(textwrap.dedent(text))
    return load_sweep(path, overrides)


def test_sweep_file_expands_grid_replicas_and_points(tmp_path):
    campaign = sweep_text(tmp_path, """
        [scene]
        n_particles = 40
        seed = 5
        [grid]
        sigma_c_mpa = [0.1, 1.0, 10.0]
        pressure_mpa = [0.01, 1.0]
        replicas = 2
        [[point]]
        sigma_c_mpa = 400.0
        pressure_mpa = 0.5
    """, {"max_steps": 10})
    assert len(campaign.scenes) == (3 * 2 + 1) * 2
    combos = {(s.sigma_c_mpa, s.pressure_mpa, s.seed) for s in campaign.scenes}
    assert (10.0, 0.01, 6) in combos and (400.0, 0.5, 5) in combos
    assert all(s.max_steps == 10 and s.n_particles == 40 for s in campaign.scenes)


def test_grid_tables_run_the_union_of_their_products(tmp_path):
    scenes = sweep_text(tmp_path, """
        [scene]
        n_particles = 40
        seed = 1
        [[grid]]
        alpha_n = [0.05, 0.25]
        sigma_c_mpa = [0.1, 1.0]
        replicas = 2
        [[grid]]
        alpha_n = [0.75]
        sigma_c_mpa = [0.1, 1.0, 10.0]
        dt_factor = [0.05]
    """).scenes
    assert len(scenes) == (2 * 2 + 3) * 2
    by_alpha = {}
    for s in scenes:
        by_alpha.setdefault(s.alpha_n, set()).add((s.sigma_c_mpa, s.dt_factor, s.seed))
    default_dt = Scene.from_dict({}).dt_factor
    assert by_alpha[0.05] == {(c, default_dt, k) for c in (0.1, 1.0) for k in (1, 2)}
    assert by_alpha[0.75] == {(c, 0.05, k) for c in (0.1, 1.0, 10.0) for k in (1, 2)}


@pytest.mark.parametrize("text, key, message", [
    ("[grid]\nsigma_c_mpa = 1.0\n", "sigma_c_mpa",
     "[grid] values must be a non-empty list, got 1.0"),
    ("[grid]\nsigma_cc = [1.0]\n", "sigma_cc", "unknown key in [grid] (did you mean "
                                               "'sigma_c_mpa'?)"),
    ("[grid]\npressure_mpa = [0.1, -1.0]\n", "pressure_mpa",
     "must be > 0, got -1.0 (campaign point 1: pressure_mpa = -1.0)"),
])
def test_bad_sweep_files_name_the_key(tmp_path, text, key, message):
    from jaxcompact.sweep import load_sweep

    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SceneError) as err:
        load_sweep(path)
    assert err.value.key == key
    assert str(err.value) == f"scene key '{key}': {message}"


@pytest.mark.parametrize("text, message", [
    ("[grid]\nreplicas = 0\n", "[grid] replicas must be an integer >= 1, got 0"),
    ("[[grid]]\nreplicas = 2\n[[grid]]\nreplicas = 3\n",
     "the [[grid]] tables give different replicas: [2, 3]"),
    ("grid = 3\n", "[grid] must be a table, or [[grid]] an array of tables"),
    ("[scenes]\nx = 1\n", "unknown table [scenes] (did you mean 'scene'?) (allowed: "
                           "[scene], [grid] or [[grid]], [[point]])"),
    ("[scene\n", "not valid TOML: "),
])
def test_bad_sweep_files_name_the_file(tmp_path, text, message):
    from jaxcompact.sweep import load_sweep

    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_sweep(path)
    assert err.value.source == f"sweep file {path}"
    assert str(err.value).startswith(f"sweep file {path}: {message}")


def test_cli_sweep_rejects_bad_input_without_writing(tmp_path):
    from jaxcompact.cli import main

    path = tmp_path / "bad.toml"
    path.write_text("[grid]\npressure_mpa = [0.1, -1.0]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "x.h5")]) == 2
    good = tmp_path / "good.toml"
    good.write_text("[scene]\nn_particles = 10\n")
    assert main(["sweep", str(good), "--out", str(tmp_path / "x.h5"), "--batch", "0"]) == 2
    for options in (["--executor", "processes", "--batch", "4"],
                    ["--executor", "local", "--workers", "2"], ["--workers", "0"]):
        assert main(["sweep", str(good), "--out", str(tmp_path / "x.h5"), *options]) == 2
    assert not (tmp_path / "x.h5").exists()


def _fake_result(seed: int, status: str = "done"):
    from jaxcompact.simulation import Result

    scene = Scene.from_dict({"n_particles": 10, "seed": seed})
    scalars = {"void_ratio": 1.0 + seed, "status": status, "failure": "", "steps": 3}
    return Result(scene, scalars, {"step": np.arange(3)}, {"r_over_L": np.ones(2),
                                                           "void_ratio": np.ones(2)},
                  {"positions": np.zeros((10, 3)), "box_m": np.ones(3)})


def test_store_parts_merge_once_and_lock(tmp_path):
    from jaxcompact.store import CampaignStore, StoreLocked, read_runs, run_id

    out = tmp_path / "c.h5"
    store = CampaignStore(out, {"campaign": "t"})
    store.add(_fake_result(1))
    store.add(_fake_result(2, "failed"))
    # Readers see unmerged parts; a second writer is refused.
    assert len(read_runs(out)) == 2
    with pytest.raises(StoreLocked):
        CampaignStore(out)
    store.close()
    assert not out.with_name("c.h5.parts").exists()
    # A part left by a writer killed after its merge but before cleaning up is not
    # stored twice, and a half-written temporary is discarded.
    parts = out.with_name("c.h5.parts")
    parts.mkdir()
    with h5py.File(out, "r") as src, h5py.File(parts / "dup.h5", "w") as dst:
        dst.attrs["schema_version"] = 1
        src.copy(src["runs"], dst, name="runs")
    (parts / f".{run_id(_fake_result(3).scene)}.tmp-999").write_bytes(b"partial")
    (tmp_path / ".c.h5.tmp-999").write_bytes(b"partial")
    with CampaignStore(out) as again:
        assert again.statuses == {run_id(_fake_result(1).scene): "done",
                                  run_id(_fake_result(2).scene): "failed"}
    with h5py.File(out, "r") as fh:
        assert len(fh["runs"]) == 2
        assert fh.attrs["campaign"] == "t"
        # Campaigns store no configurations unless asked.
        assert "positions" not in fh["runs"][run_id(_fake_result(1).scene)]["final"]
    assert not list(tmp_path.glob(".c.h5.tmp-*"))


def test_spread_order_samples_the_whole_grid_early():
    from jaxcompact.sweep import load_sweep, spread_order

    assert sorted(spread_order(275)) == list(range(275))
    scenes = load_sweep("sweeps/table1_cpu.toml").scenes
    first = [scenes[i] for i in spread_order(len(scenes))[:32]]
    assert len({s.sigma_c_mpa for s in first}) == 11
    assert len({s.pressure_mpa for s in first}) == 5
    assert len({s.sigma_e_mpa for s in first}) == 5
    # File order would have spent those 32 runs on the two lowest sigma_c.
    assert len({s.sigma_c_mpa for s in scenes[:32]}) == 2


def test_only_selects_a_slice_of_the_sweep_file(tmp_path):
    from jaxcompact.cli import main
    from jaxcompact.sweep import load_sweep, select

    path = tmp_path / "c.toml"
    path.write_text(textwrap.dedent("""
        [scene]
        seed = 1
        [grid]
        n_particles = [20, 40]
        sigma_c_mpa = [0.1, 3.031]
        replicas = 2
    """))
    campaign = load_sweep(path)
    picked = select(campaign, [("n_particles", 40), ("seed", 1)])
    assert {(s.n_particles, s.sigma_c_mpa, s.seed) for s in picked.scenes} == \
        {(40, 0.1, 1), (40, 3.031, 1)}
    # Values of one key are alternatives; an int matches a float key.
    both = select(campaign, [("seed", 1), ("seed", 2), ("sigma_c_mpa", 3.031)])
    assert sorted((s.n_particles, s.seed) for s in both.scenes) == \
        [(20, 1), (20, 2), (40, 1), (40, 2)]
    assert select(campaign, []) is campaign
    with pytest.raises(SceneError, match="did you mean 'n_particles'"):
        select(campaign, [("n_particle", 40)])
    with pytest.raises(InputError, match=r"selects none of the 8 runs .*n_particles: 20, 40"):
        select(campaign, [("n_particles", 500)])
    assert main(["sweep", str(path), "--out", str(tmp_path / "x.h5"),
                 "--only", "n_particles=500"]) == 2
    assert not (tmp_path / "x.h5").exists()


def test_show_gives_a_column_to_each_key_that_varies(tmp_path, capsys):
    """A family's file (here: two wall masses) would otherwise print rows that look alike."""
    from jaxcompact.cli import main
    from jaxcompact.simulation import Result
    from jaxcompact.store import CampaignStore

    with CampaignStore(tmp_path / "w.h5", {"campaign": "w"}) as store:
        for ratio in (384.0, 24.0):
            scene = Scene.from_dict({"n_particles": 10, "wall_mass_ratio": ratio})
            store.add(Result(scene, {"void_ratio": ratio / 100, "status": "done", "steps": 3},
                             {"step": np.arange(3)}, {}, {"box_m": np.ones(3)}))
    assert main(["show", str(tmp_path / "w.h5")]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[0].split()
    assert header[:5] == ["run_id", "sigma_c", "p", "sigma_e", "m_w/m"]
    assert [line.split()[4] for line in lines[1:3]] == ["24", "384"]  # sorted by it
    assert "seed" not in header  # the same in both runs


def test_merge_folds_pieces_of_one_sweep_file_into_one(tmp_path, capsys):
    from jaxcompact.cli import main
    from jaxcompact.store import CampaignStore, read_runs, run_id

    def piece(name, seeds, campaign="t"):
        with CampaignStore(tmp_path / name, {"campaign": campaign,
                                             "campaign_toml": "[scene]\n"}) as store:
            for seed in seeds:
                store.add(_fake_result(seed))
        return str(tmp_path / name)

    a, b = piece("a.h5", [1, 2]), piece("b.h5", [2, 3])
    out = tmp_path / "all.h5"
    assert main(["merge", str(out), a, b]) == 0
    assert "merged 3 run(s)" in capsys.readouterr().out
    runs = read_runs(out)
    assert set(runs) == {run_id(_fake_result(s).scene) for s in (1, 2, 3)}
    assert runs[run_id(_fake_result(3).scene)]["attrs"]["void_ratio"] == 4.0
    with h5py.File(out, "r") as fh:
        assert fh.attrs["campaign"] == "t"
    # Again: nothing new.  Into an existing piece: only what it lacks.
    assert main(["merge", str(out), a, b]) == 0
    assert "merged 0 run(s)" in capsys.readouterr().out
    assert main(["merge", a, b]) == 0
    assert "merged 1 run(s)" in capsys.readouterr().out
    assert len(read_runs(a)) == 3
    # Pieces of another sweep file are refused, and nothing is written.
    other = piece("other.h5", [7], campaign="u")
    assert main(["merge", str(out), other]) == 2
    assert "different sweep files" in capsys.readouterr().err
    assert len(read_runs(out)) == 3
    assert not list(tmp_path.glob("*.lock"))
    # A piece whose last run is still a part file (its sweep was killed before merging):
    # the part is folded in, and a piece that a sweep is writing now is refused.
    store = CampaignStore(tmp_path / "killed.h5", {"campaign": "t", "campaign_toml": "x"},
                          merge_every_s=1e9)
    store.add(_fake_result(4))
    store.add(_fake_result(5))
    assert (tmp_path / "killed.h5.parts").exists()
    assert main(["merge", str(out), str(tmp_path / "killed.h5")]) == 2
    assert "being written" in capsys.readouterr().err
    store._lock.close()  # the kill: the lock goes, the part files stay
    (tmp_path / "killed.h5.lock").unlink()
    assert main(["merge", str(out), str(tmp_path / "killed.h5")]) == 0
    assert "merged 2 run(s)" in capsys.readouterr().out
    assert len(read_runs(out)) == 5
