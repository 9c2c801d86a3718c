"""The clamped normal force (scene key normal_clamp): f_n = max(f_e + f_v, 0) - f_c.

Checked against a high-accuracy, phase-by-phase solution of the clamped wall impact
(jaxcompact.analytic), which itself reproduces the closed form of the linear law.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcompact import analytic
from jaxcompact.contact import ContactParams, Physics, contact_law
from jaxcompact.scene import alpha_from_restitution

from .conftest import make_compaction, reduced_fc, scene_for

ALPHA = alpha_from_restitution(math.sqrt(0.2))
FC = 0.01
GAP0 = 1e-3
DT_FACTOR = 0.005


def test_the_ode_solution_reproduces_the_closed_form_without_the_clamp():
    for factor in (1.2, 2.0, 5.0):
        v0 = factor * analytic.critical_velocity(FC, ALPHA)
        exact = analytic.wall_impact(v0, FC, ALPHA)
        solved = analytic.clamped_wall_impact(v0, FC, ALPHA, clamp=False)
        assert solved["exit_speed"] == pytest.approx(exact["exit_speed"], rel=1e-9)
        assert solved["exit_time"] == pytest.approx(exact["exit_time"], rel=1e-9)
    for alpha in (0.1, 0.25):
        # without the clamp the bisection on the solver finds the closed-form threshold
        v_crit = analytic.critical_velocity(1.0, alpha)
        assert analytic.clamped_wall_impact(0.999 * v_crit, 1.0, alpha, clamp=False)["stuck"]
        assert not analytic.clamped_wall_impact(1.001 * v_crit, 1.0, alpha,
                                                clamp=False)["stuck"]


def test_the_clamp_lowers_the_threshold_and_raises_the_exit_speed():
    """The damping no longer pulls on the way out, so an impact leaves more easily."""
    linear = analytic.critical_velocity_prefactor(ALPHA)
    clamped = analytic.clamped_critical_velocity_prefactor(ALPHA)
    assert 0.9 * linear < clamped < 0.99 * linear
    v0 = 2.0 * analytic.critical_velocity(FC, ALPHA)
    assert (analytic.clamped_wall_impact(v0, FC, ALPHA)["exit_speed"]
            > 1.1 * analytic.wall_impact(v0, FC, ALPHA)["exit_speed"])
    # without adhesion the bracket only goes negative at the very end of the contact
    e_lin = analytic.wall_impact(0.01, 0.0, ALPHA)["exit_speed"] / 0.01
    e_clamped = analytic.clamped_wall_impact(0.01, 0.0, ALPHA)["exit_speed"] / 0.01
    assert e_clamped > e_lin


def test_the_law_clamps_only_the_elastic_plus_viscous_part():
    params = ContactParams(*(jnp.asarray(x, jnp.float64) for x in (FC, ALPHA, 1.5, 0.4, 0.1)))
    gap = jnp.asarray([-0.01, -0.01, -0.01, 0.02])
    rate = jnp.asarray([-0.1, 0.0, 0.1, 0.1])  # approaching, at rest, separating, apart
    normal = jnp.stack([jnp.ones(4), jnp.zeros(4), jnp.zeros(4)])
    v_rel = normal * (-rate)
    keys = dict(friction=False, adhesion=True, damping=True, gap_rate=rate)
    plain, _, _, _ = contact_law(gap, normal, v_rel, None, params, **keys)
    clamped, _, _, _ = contact_law(gap, normal, v_rel, None, params, clamp=True, **keys)
    bracket = 0.01 - 2 * ALPHA * np.asarray(rate)
    np.testing.assert_allclose(plain[:3], bracket[:3] - FC, rtol=1e-12)
    np.testing.assert_allclose(clamped[:3], np.maximum(bracket[:3], 0) - FC, rtol=1e-12)
    assert bracket[2] < 0 and float(clamped[2]) == pytest.approx(-FC, rel=1e-12)
    assert float(plain[3]) == float(clamped[3]) == 0.0


def test_the_switch_is_static_and_absent_without_damping():
    assert Physics.for_scene(scene_for(1, normal_clamp=True)).clamp
    assert not Physics.for_scene(scene_for(1, normal_clamp=True, alpha_n=0.0)).clamp
    assert not Physics.for_scene(scene_for(1)).clamp


def _exit_speed(v0, fc, dt_factor, clamp, phase=0.0):
    """A lone sphere (N = 1) thrown at the x_lo wall: its speed well after the contact."""
    dt = dt_factor * math.pi / math.sqrt(2)
    gap0 = GAP0 + phase * v0 * dt
    keys = dict(friction=0.0, alpha_n=ALPHA, dt_factor=dt_factor, wall_adhesion=True,
                normal_clamp=clamp, **reduced_fc(fc))
    sim = make_compaction([[0.5 + gap0, 5.0, 5.0]], [[-v0, 0.0, 0.0]], [10.0, 10.0, 10.0],
                          **keys)
    sim.advance_steps(int((gap0 / v0 + 8 * math.pi) / dt))
    return float(sim.state.positions[0, 0]) - 0.5, float(sim.state.velocities[0, 0])


def test_simulated_clamped_impact_leaves_at_the_solved_speed():
    v0 = 1.5 * analytic.clamped_critical_velocity(FC, ALPHA)
    expected = analytic.clamped_wall_impact(v0, FC, ALPHA)
    linear = analytic.wall_impact(v0, FC, ALPHA)
    assert not expected["stuck"]
    # the two laws differ by far more than the tolerance, so the test tells them apart
    assert abs(expected["exit_speed"] / linear["exit_speed"] - 1) > 0.05
    speeds = [_exit_speed(v0, FC, DT_FACTOR, True, phase)[1] for phase in (0.0, 0.5)]
    assert np.mean(speeds) == pytest.approx(expected["exit_speed"], rel=5e-3)


@pytest.mark.parametrize("factor, stuck", [(0.95, True), (1.05, False)])
def test_clamped_threshold_separates_sticking_from_rebound(factor, stuck):
    v0 = factor * analytic.clamped_critical_velocity(FC, ALPHA)
    assert analytic.clamped_wall_impact(v0, FC, ALPHA)["stuck"] is stuck
    gap, _ = _exit_speed(v0, FC, DT_FACTOR, True)
    assert (gap < 0) is stuck


def test_a_scene_without_the_clamp_keeps_its_earlier_run_id():
    """Campaign files stored before the key existed resume and merge with new code."""
    import hashlib
    import json

    from jaxcompact.store import LATER_KEYS, run_id

    scene = scene_for(10, sigma_c_mpa=3.0)
    before = {k: v for k, v in scene.to_dict().items() if k not in LATER_KEYS}
    digest = hashlib.sha1(json.dumps(before, sort_keys=True, default=str).encode())
    assert run_id(scene) == "run-" + digest.hexdigest()[:12]
    assert run_id(scene.replace(normal_clamp=True)) != run_id(scene)
