"""Shared builders: small hand-made systems run through the real compiled simulator."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcompact.scene import Scene

SIGMA_E = 1.0e4  # MPa; reduced force f = sigma / SIGMA_E


def scene_for(n: int, **keys) -> Scene:
    base = dict(n_particles=n, sigma_e_mpa=SIGMA_E, walls="fixed", stop_ratio=0.0,
                max_steps=10**9, dtype="float64")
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
