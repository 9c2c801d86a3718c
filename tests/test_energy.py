"""Energy conservation of the integrator without dissipation (alpha_n = 0, f_c = 0, mu = 0)."""

import numpy as np
import pytest

from .conftest import make_compaction


def lattice_gas(seed=0, n_side=4, spacing=1.05, speed=0.05):
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    positions = 0.75 + spacing * grid + rng.uniform(-0.02, 0.02, grid.shape)
    velocities = rng.normal(0.0, speed, grid.shape)
    velocities -= velocities.mean(axis=0)
    box = np.full(3, 0.75 * 2 + spacing * (n_side - 1))
    return positions, velocities, box


def energy_error(dt_factor, dtype, horizon_steps_at_005=10_000):
    positions, velocities, box = lattice_gas()
    sim = make_compaction(positions, velocities, box, friction=0.0, alpha_n=0.0,
                          sigma_c_mpa=0.0, dt_factor=dt_factor, dtype=dtype, skin=0.3)
    steps = int(round(horizon_steps_at_005 * 0.05 / dt_factor))
    chunk = steps // 100
    e0 = float(sim.state.kinetic) + float(sim.state.elastic)
    errors = []
    contacts = 0
    for _ in range(100):
        sim.advance_steps(chunk)
        errors.append(float(sim.state.kinetic) + float(sim.state.elastic) - e0)
        contacts += len(sim.pair_contacts()["i"])
    assert int(sim.state.step) == steps
    assert contacts > 50  # the gas collided a lot, walls included
    return np.max(np.abs(errors)) / e0


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_energy_error_is_bounded_and_second_order(dtype):
    coarse = energy_error(0.05, dtype)
    fine = energy_error(0.025, dtype)
    assert coarse < 1e-2
    assert fine < 0.35 * coarse  # second order gives 0.25
