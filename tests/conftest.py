"""Shared builders: small hand-made systems run through the real compiled simulator."""

from __future__ import annotations

import os
import shutil
import tempfile

import numpy as np
import pytest

from jaxcompact.scene import Scene

SIGMA_E = 1.0e4  # MPa; reduced force f = sigma / SIGMA_E

_XLA_CACHE = None
_SMALL_PROGRAMS = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                   "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}
_SET: list[str] = []


def pytest_configure(config):
    """One persistent XLA compilation cache for the session, in a temporary folder removed
    at the end.  The environment variable reaches the subprocesses the tests start (a
    sweep that is killed and resumed, the CLI), so a shape compiled once is not compiled
    again in each of them.  Set before JAX is imported, which reads it then."""
    global _XLA_CACHE
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _XLA_CACHE = tempfile.mkdtemp(prefix="jaxcompact-tests-xla-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
        # Small programs too, as the package's own cache keeps them (system.py): a
        # subprocess would otherwise compile again the hundred-odd programs of a run's
        # set-up that take under JAX's default second each.  test_sweep and test_cli_run
        # took 188 s with this against 247 and 256 s without.
        for name, value in _SMALL_PROGRAMS.items():
            if name not in os.environ:
                os.environ[name] = value
                _SET.append(name)


#: XLA:CPU maps memory for every compiled kernel, and a process may hold at most
#: vm.max_map_count maps (65 530 by default): the whole suite in one process crossed it
#: and crashed in a compilation-cache write (a segmentation fault).  Between test modules
#: the compiled programs are dropped once the process holds this many; later tests reload
#: what they need from the session's persistent cache.
MAP_LIMIT = 40_000


def _maps() -> int:
    try:
        with open(f"/proc/{os.getpid()}/maps") as handle:
            return sum(1 for _ in handle)
    except OSError:  # not Linux: no such limit to mind
        return 0


def pytest_runtest_teardown(item, nextitem):
    if nextitem is not None and nextitem.module is item.module:
        return
    if _maps() > MAP_LIMIT:
        import gc

        import jax

        jax.clear_caches()
        gc.collect()


def pytest_unconfigure(config):
    if _XLA_CACHE is not None:
        for name in ["JAX_COMPILATION_CACHE_DIR", *_SET]:
            os.environ.pop(name, None)
        shutil.rmtree(_XLA_CACHE, ignore_errors=True)


def scene_for(n: int, **keys) -> Scene:
    # dt_factor pinned at the 0.05 these closed-form tests were written for (a contact
    # spans 20 steps), apart from the scene default the campaigns chose.
    base = dict(n_particles=n, sigma_e_mpa=SIGMA_E, walls="fixed", stop_ratio=0.0,
                max_steps=10**9, dtype="float64", dt_factor=0.05)
    base.update(keys)
    return Scene.from_dict(base)


def reduced_fc(fc: float) -> dict:
    """Scene keys giving the reduced adhesion force fc."""
    return {"sigma_c_mpa": fc * SIGMA_E}


def make_compaction(positions, velocities, box, spins=None, capacity_multiplier=1.25, **keys):
    from jaxcompact.simulation import Compaction

    positions = np.asarray(positions, np.float64)
    config = {
        "positions": positions,
        "velocities": np.asarray(velocities, np.float64),
        "spins": np.zeros_like(positions) if spins is None else np.asarray(spins, np.float64),
        "box": np.asarray(box, np.float64),
    }
    scene = scene_for(len(positions), **keys)
    return Compaction(scene, configuration=config, capacity_multiplier=capacity_multiplier)


@pytest.fixture(scope="session")
def compaction_factory():
    return make_compaction
