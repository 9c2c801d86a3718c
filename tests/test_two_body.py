"""Two-particle collisions: conservation laws and the Coulomb criterion."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcompact.contact import ContactParams, contact_law
from jaxcompact.integrate import INERTIA

from .conftest import make_compaction, reduced_fc

BOX = [12.0, 12.0, 12.0]


def momenta(sim):
    x = np.asarray(sim.state.positions)
    v = np.asarray(sim.state.velocities)
    w = np.asarray(sim.state.spins)
    linear = v.sum(axis=0)
    angular = np.cross(x, v).sum(axis=0) + INERTIA * w.sum(axis=0)
    return linear, angular


def collide(offset, speed, spins=None, steps=600, **keys):
    positions = [[5.0, 6.0, 6.0], [6.02, 6.0 + offset, 6.0]]
    velocities = [[speed, 0.0, 0.0], [-speed, 0.0, 0.0]]
    sim = make_compaction(positions, velocities, BOX, spins=spins, **keys)
    before = momenta(sim)
    touched = False
    for _ in range(steps // 20):
        sim.advance_steps(20)
        touched |= len(sim.pair_contacts()["i"]) > 0
    return sim, before, momenta(sim), touched


@pytest.mark.parametrize("offset", [0.0, 0.45])
def test_frictionless_collisions_conserve_momentum_and_angular_momentum(offset):
    sim, (p0, l0), (p1, l1), touched = collide(offset, 0.05, friction=0.0,
                                               **reduced_fc(0.001))
    assert touched
    assert np.allclose(p1, p0, atol=1e-14)
    assert np.allclose(l1, l0, atol=1e-13)


def test_frictional_oblique_collision_conserves_momentum_and_spins_up():
    spins = [[0.0, 0.0, 0.02], [0.01, -0.03, 0.0]]
    sim, (p0, l0), (p1, l1), touched = collide(0.45, 0.05, spins=spins, friction=0.4,
                                               **reduced_fc(0.001))
    assert touched
    assert np.allclose(p1, p0, atol=1e-14)
    assert abs(float(sim.state.spins[0, 2]) - 0.02) > 1e-4
    # The reference's torque arm is d/2 (docs/physics.md), not the centre-to-contact
    # distance r/2, so angular momentum changes by the torque (d - r) n x f_t while the pair
    # overlaps: tiny, never zero.
    assert 0 < np.linalg.norm(l1 - l0) < 1e-2 * np.linalg.norm(l0)


def test_total_torque_of_a_pair_is_the_overlap_defect():
    """About the origin, sum of x_i x F_i + tau_i = (d - r) n x f_t for one contact."""
    from jaxcompact.contact import Physics
    from jaxcompact.forces import pair_forces
    from jaxcompact.state import Params

    x = jnp.array([[1.0, 2.0, 3.0], [1.9, 2.2, 3.1]])
    v = jnp.array([[0.1, 0.02, 0.0], [-0.1, 0.01, 0.03]])
    w = jnp.array([[0.0, 0.1, 0.2], [0.3, 0.0, -0.1]])
    idx = jnp.array([[1], [0]])
    sep = x[1] - x[0]
    r = float(jnp.linalg.norm(sep))
    n = sep / r
    spring = 0.01 * jnp.cross(n, jnp.array([0.0, 0.0, 1.0]))
    hist = jnp.stack([spring, -spring], axis=1)[:, None, :]  # (component, slot, particle)
    params = Params(*(jnp.asarray(val) for val in (0.01, 0.0, 0.25, 1.5, 0.4, 96.0, 0.05, 0.0,
                                                   1.0, 0.4, 1.0)))
    force, torque, new_hist, _ = pair_forces(x, v, w, idx, hist, params, Physics())
    total = jnp.sum(jnp.cross(x, force), axis=0) + jnp.sum(torque, axis=0)
    f_t = -1.5 * new_hist[:, 0, 0]
    assert np.allclose(total, (1.0 - r) * jnp.cross(n, f_t), atol=1e-16)
    assert np.allclose(force.sum(axis=0), 0.0, atol=1e-17)


def test_head_on_collision_is_symmetric_and_spin_free():
    # dt_factor 0.005: the damping force switches on and off with the contact, a
    # first-order error in dt (see tests/test_protocol_options.py).
    sim, _, _, touched = collide(0.0, 0.05, steps=6000, friction=0.4, dt_factor=0.005)
    assert touched
    v = np.asarray(sim.state.velocities)
    assert np.allclose(v[0], -v[1], atol=1e-15)
    assert np.allclose(np.asarray(sim.state.spins), 0.0, atol=1e-15)
    # Cohesionless binary restitution: the pair is damped at its reduced mass m/2, so it
    # rebounds with the nominal eps_n (docs/physics.md).
    assert abs(v[1, 0]) / 0.05 == pytest.approx(math.sqrt(0.2), rel=1e-2)


PARAMS = ContactParams(fc=jnp.asarray(0.0), alpha_n=jnp.asarray(0.0), kt=jnp.asarray(1.5),
                       mu=jnp.asarray(0.4), dt=jnp.asarray(0.1))


def law(gap, v_t, xi):
    normal = jnp.array([1.0, 0.0, 0.0])
    v_rel = jnp.array([0.0, v_t, 0.0])
    return contact_law(jnp.asarray(gap), normal, v_rel, jnp.asarray(xi), PARAMS,
                       friction=True, adhesion=False, damping=False)


def test_tangential_spring_sticks_below_the_coulomb_limit():
    f_n, f_t, xi, _ = law(-0.01, 0.001, [0.0, 0.002, 0.0])
    # xi grows by v_t dt; f_t = -k_t xi stays below mu f_e = 0.004
    assert np.allclose(xi, [0.0, 0.0021, 0.0], atol=1e-15)
    assert np.allclose(f_t, [0.0, -1.5 * 0.0021, 0.0], atol=1e-15)
    assert float(f_n) == pytest.approx(0.01)


def test_tangential_spring_slides_at_the_coulomb_limit():
    _, f_t, xi, _ = law(-0.01, 0.01, [0.0, 0.004, 0.0])
    assert float(jnp.linalg.norm(f_t)) == pytest.approx(0.4 * 0.01, rel=1e-12)
    assert float(f_t[1]) < 0  # opposes the sliding direction
    assert float(jnp.linalg.norm(xi)) == pytest.approx(0.4 * 0.01 / 1.5, rel=1e-12)


def test_spring_is_rotated_into_the_new_tangent_plane_with_its_length_kept():
    xi_old = jnp.array([0.001, 0.002, 0.0])  # has a normal part after n turned to +x
    _, _, xi, _ = law(-0.5, 0.0, xi_old)
    assert float(xi[0]) == pytest.approx(0.0, abs=1e-18)
    assert float(jnp.linalg.norm(xi)) == pytest.approx(float(jnp.linalg.norm(xi_old)), rel=1e-12)


def test_spring_resets_when_the_contact_opens():
    f_n, f_t, xi, energy = law(0.01, 0.01, [0.0, 0.004, 0.0])
    assert float(f_n) == 0 and float(jnp.abs(f_t).max()) == 0 and float(jnp.abs(xi).max()) == 0
    assert float(energy) == 0


def test_sphere_sliding_on_a_wall_slows_to_rolling_at_five_sevenths():
    """Adhesion holds a sphere on the wall (f_e = f_c); thrown along it, it slides with
    friction mu f_c until v = R omega, at t = 2 v0 / (7 mu f_c), then rolls at 5/7 v0."""
    fc, mu, v0 = 0.01, 0.4, 0.1
    positions = [[0.5 - fc, 5.0, 5.0], [7.0, 5.0, 5.0]]
    velocities = [[0.0, v0, 0.0], [0.0, 0.0, 0.0]]
    sim = make_compaction(positions, velocities, [10.0, 10.0, 10.0], friction=mu,
                          wall_adhesion=True, wall_friction=mu, dt_factor=0.01,
                          **reduced_fc(fc))
    dt = float(sim.params.dt)
    t_slide = 2 * v0 / (7 * mu * fc)
    speeds, spins = [], []
    for _ in range(int(3 * t_slide / dt) // 10):
        sim.advance_steps(10)
        speeds.append(float(sim.state.velocities[0, 1]))
        spins.append(float(sim.state.spins[0, 2]))
    t = dt * 10 * np.arange(1, len(speeds) + 1)
    sliding = t < 0.8 * t_slide
    # Constant kinetic friction mu f_e while sliding: v = v0 - mu f_c t.
    assert np.allclose(np.array(speeds)[sliding], v0 - mu * fc * t[sliding], rtol=0, atol=3e-3 * v0)
    rolling = t > 1.5 * t_slide
    assert np.mean(np.array(speeds)[rolling]) == pytest.approx(5 / 7 * v0, rel=1e-2)
    # Rolling on the x_lo wall along +y: the contact point is still when v_y = omega_z d/2.
    assert 0.5 * np.mean(np.array(spins)[rolling]) == pytest.approx(5 / 7 * v0, rel=1e-2)
