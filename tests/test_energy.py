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


def pressed_crystal(seed=0, n_side=4, spacing=0.98, wall_gap=0.49, speed=0.002):
    """A simple cubic lattice pressed between fixed walls: every bond and every outer
    sphere's wall contact overlaps by 0.02 d, far more than the thermal motion, so no
    contact ever opens or closes."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    positions = wall_gap + spacing * grid
    velocities = rng.normal(0.0, speed, grid.shape)
    velocities -= velocities.mean(axis=0)
    box = np.full(3, 2 * wall_gap + spacing * (n_side - 1))
    return positions, velocities, box


def energy_error(system, dt_factor, dtype, horizon_steps_at_005, skin=0.3):
    positions, velocities, box = system
    sim = make_compaction(positions, velocities, box, friction=0.0, alpha_n=0.0,
                          sigma_c_mpa=0.0, dt_factor=dt_factor, dtype=dtype, skin=skin)
    steps = int(round(horizon_steps_at_005 * 0.05 / dt_factor))
    chunk = steps // 100
    e0 = float(sim.state.kinetic) + float(sim.state.elastic)
    errors = []
    contacts = []
    for _ in range(100):
        sim.advance_steps(chunk)
        errors.append(float(sim.state.kinetic) + float(sim.state.elastic) - e0)
        contacts.append(len(sim.pair_contacts()["i"]))
    assert int(sim.state.step) == steps
    return np.max(np.abs(errors)) / e0, np.array(contacts)


@pytest.mark.parametrize("dtype", ["float64", "float32", "mixed"])
def test_energy_error_of_a_colliding_gas_is_bounded(dtype):
    # A wide skin: at 0.3 d the gas rebuilds its list every 9 steps and the rebuilds take
    # 80 % of the run; at 1 d still about 300 times, each one a chance to miss a contact.
    error, contacts = energy_error(lattice_gas(), 0.05, dtype, 10_000, skin=1.0)
    assert contacts.sum() > 50  # the gas collided a lot, walls included
    assert error < 1e-2


@pytest.mark.parametrize("dtype", ["float64", "float32", "mixed"])
def test_energy_error_is_second_order_in_the_time_step(dtype):
    # Why not the gas: there every collision starts and ends at a random phase of the
    # step and adds its own O(dt^2) error of random sign, and the gas is chaotic, so the
    # largest error of one run is a random walk: its ratio between dt and dt/2 ranged over
    # 0.12-0.58 across ten seeds.  In the pressed crystal the forces are smooth and the
    # error is the integrator's own: 0.245-0.248 over four seeds (float64).
    coarse, contacts = energy_error(pressed_crystal(), 0.05, dtype, 4000)
    fine, _ = energy_error(pressed_crystal(), 0.025, dtype, 4000)
    assert np.all(contacts == 3 * 4 * 4 * 3)  # every bond held throughout
    ratio = fine / coarse
    assert ratio > 0.2 and ratio < 0.3  # second order gives 0.25, first order 0.5
