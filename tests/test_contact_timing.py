"""Contact onset and release resolved inside the step (scene key contact_timing) and the
damping at the contact's own implicit end-of-step rate (damping_velocity = "implicit").

At the campaigns' dt_factor 0.1 the step-switched law misses a single impact's closed form
by several per cent, depending on where inside a step the contact begins; the resolved law
with the implicit damping meets it within 1 % on average and 3 % at worst
(docs/contact_timing.md).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcompact import analytic
from jaxcompact.contact import ContactParams, Physics, contact_law, in_contact
from jaxcompact.scene import SceneError, alpha_from_restitution

from .conftest import make_compaction, reduced_fc, scene_for

ALPHA = alpha_from_restitution(math.sqrt(0.2))
FC = 0.01
BOX = [12.0, 12.0, 12.0]
OLD = dict(contact_timing="step", damping_velocity="predicted")
NEW = dict(contact_timing="resolved", damping_velocity="implicit")
PHASES = 4


def _dt(dt_factor):
    return dt_factor * math.pi / math.sqrt(2)


def _gaps(speed, dt_factor):
    """Starting gaps spreading the contact's onset over one step (after the first step)."""
    return 1e-3 + speed * _dt(dt_factor) * (1.0 + np.arange(PHASES) / PHASES)


def _wall(v0, fc, dt_factor, gap, periods=3, **keys):
    """A sphere thrown at the adhesive x_lo wall: (gap, speed) after ``periods`` pi."""
    sim = make_compaction([[0.5 + gap, 6.0, 6.0], [9.0, 6.0, 6.0]],
                          [[-v0, 0.0, 0.0], [0.0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, wall_adhesion=True,
                          **reduced_fc(fc), **keys)
    sim.advance_steps(int((gap / v0 + periods * math.pi) / _dt(dt_factor)))
    return float(sim.state.positions[0, 0]) - 0.5, float(sim.state.velocities[0, 0])


def _binary(v0, dt_factor, gap, **keys):
    sim = make_compaction([[5.0, 6.0, 6.0], [6.0 + gap, 6.0, 6.0]],
                          [[v0, 0.0, 0.0], [-v0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, **reduced_fc(0.0), **keys)
    sim.advance_steps(int((gap / (2 * v0) + 3 * math.pi) / _dt(dt_factor)))
    assert len(sim.pair_contacts()["i"]) == 0
    return -float(sim.state.velocities[0, 0])


def _errors(case, keys, dt_factor=0.1):
    v_crit = analytic.critical_velocity(FC, ALPHA)
    if case == "binary":
        v0 = 0.01
        return np.array([_binary(v0, dt_factor, g, **keys) / (v0 * math.sqrt(0.2)) - 1
                         for g in _gaps(2 * v0, dt_factor)])
    v0 = case * v_crit
    exact = analytic.wall_impact(v0, FC, ALPHA)["exit_speed"]
    out = []
    for g in _gaps(v0, dt_factor):
        gap, speed = _wall(v0, FC, dt_factor, g, **keys)
        assert gap > 0
        out.append(speed / exact - 1)
    return np.array(out)


def _meets(errors):
    return abs(np.mean(errors)) <= 0.01 and np.max(np.abs(errors)) <= 0.03


@pytest.mark.parametrize("case", [1.4, 3.0, "binary"])
def test_resolved_timing_meets_the_closed_forms_at_the_campaign_step(case):
    """Exit speed at 1.4 and 3 v_crit and the cohesionless binary restitution, over
    PHASES positions of the onset inside a step, at dt_factor 0.1."""
    assert not _meets(_errors(case, OLD))
    assert _meets(_errors(case, NEW))


@pytest.mark.parametrize("factor", [0.95, 1.05])
def test_resolved_timing_decides_stick_or_rebound(factor):
    v0 = factor * analytic.critical_velocity(FC, ALPHA)
    stuck = analytic.wall_impact(v0, FC, ALPHA)["stuck"]
    assert stuck is (factor < 1)
    for g in _gaps(v0, 0.1):
        gap, _ = _wall(v0, FC, 0.1, g, periods=8, **NEW)
        assert (gap < 0) is stuck


def test_the_switches_are_static_and_off_by_default():
    default = Physics.for_scene(scene_for(1))
    assert not default.resolved and not default.implicit_damping
    new = Physics.for_scene(scene_for(1, **NEW))
    assert new.resolved and new.implicit_damping and new.predicted_damping
    assert not Physics.for_scene(scene_for(1, alpha_n=0.0, **NEW)).implicit_damping
    with pytest.raises(SceneError):
        scene_for(1, contact_timing="exact")


def test_window_weight_and_mean_elastic_force():
    """w is the part of the window [t - dt/2, t + dt/2] in which the linearly continued
    gap is negative, f_e the window mean of max(-gap, 0); both continuous in the gap."""
    dt, rate = 0.2, -0.05
    span = abs(rate) * dt
    gaps = np.linspace(-1.5 * span, 1.5 * span, 601)
    w, f_e = (np.asarray(x) for x in in_contact(jnp.asarray(gaps), rate, dt, True))
    s = np.linspace(-0.5, 0.5, 20001)
    linear = gaps[:, None] + rate * dt * s[None, :]
    assert np.allclose(w, np.mean(linear < 0, axis=1), atol=1e-3)
    assert np.allclose(f_e, np.mean(np.maximum(-linear, 0), axis=1), atol=1e-3 * span)
    assert float(in_contact(jnp.asarray(0.0), rate, dt, True)[0]) == 0.5
    assert np.max(np.abs(np.diff(f_e))) <= 1.01 * (gaps[1] - gaps[0])  # no jump
    # the same at a release (the rate's sign does not matter)
    w_out, _ = in_contact(jnp.asarray(gaps), -rate, dt, True)
    assert np.array_equal(np.asarray(w_out), w)


def test_spring_increment_counts_only_the_time_since_the_onset():
    params = ContactParams(fc=jnp.asarray(0.0), alpha_n=jnp.asarray(0.0), kt=jnp.asarray(1.5),
                           mu=jnp.asarray(10.0), dt=jnp.asarray(0.1))
    normal = jnp.array([1.0, 0.0, 0.0])
    # approaching at 0.05 (gap rate -0.05), sliding along y at 0.02; the gap, -0.002, was
    # crossed 0.04 before the step's end
    v_rel = jnp.array([0.05, 0.02, 0.0])
    keys = dict(friction=True, adhesion=False, damping=False)
    _, _, xi_new, _ = contact_law(jnp.asarray(-0.002), normal, v_rel, jnp.zeros(3), params,
                                  resolved=True, **keys)
    _, _, xi_old, _ = contact_law(jnp.asarray(-0.002), normal, v_rel, jnp.zeros(3), params,
                                  **keys)
    assert float(xi_new[1]) == pytest.approx(0.02 * 0.04, rel=1e-12)
    assert float(xi_old[1]) == pytest.approx(0.02 * 0.1, rel=1e-12)


@pytest.mark.parametrize("offset", [0.0, 0.45])
def test_pair_collision_conserves_momentum_with_the_new_scheme(offset):
    """Both rows of a pair get the same weights: action and reaction stay opposite."""
    positions = [[5.0, 6.0, 6.0], [6.0137, 6.0 + offset, 6.0]]
    velocities = [[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]]
    spins = [[0.0, 0.0, 0.02], [0.01, -0.03, 0.0]]
    sim = make_compaction(positions, velocities, BOX, spins=spins, friction=0.4,
                          dt_factor=0.1, **reduced_fc(0.001), **NEW)
    p0 = np.asarray(sim.state.velocities).sum(axis=0)
    touched = False
    for _ in range(10):
        sim.advance_steps(5)
        touched |= len(sim.pair_contacts()["i"]) > 0
    assert touched
    v = np.asarray(sim.state.velocities)
    assert np.allclose(v.sum(axis=0), p0, atol=1e-14)
    assert np.array_equal(v[0], -v[1])  # opposite forces, bit for bit
    assert abs(float(sim.state.spins[0, 2]) - 0.02) > 1e-5
