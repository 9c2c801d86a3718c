"""A sphere hitting a fixed wall against the closed-form damped oscillation (docs/physics.md)."""

import math

import numpy as np
import pytest

from jaxcompact import analytic
from jaxcompact.scene import alpha_from_restitution, restitution_from_alpha

from .conftest import make_compaction, reduced_fc

ALPHA = alpha_from_restitution(math.sqrt(0.2))
FC = 0.01
GAP0 = 1e-3


# The damping switches on and off with the contact, which keeps an impact first order in dt
# (the damping inside a contact is second order: tests/test_protocol_options.py):
# tolerances are set at dt_factor = 0.005, and a separate test checks that the error does
# shrink with dt.
DT_FACTOR = 0.005
DT = DT_FACTOR * math.pi / math.sqrt(2)


def impact(v0, fc, alpha, steps, dt_factor=DT_FACTOR, gap0=GAP0):
    """Gap of a lone sphere (N = 1) to the x_lo wall after each step."""
    positions = [[0.5 + gap0, 5.0, 5.0]]
    velocities = [[-v0, 0.0, 0.0]]
    # The reference's wall collision carries f_c: an adhesive wall.
    keys = dict(friction=0.0, alpha_n=alpha, dt_factor=dt_factor, wall_adhesion=True,
                **reduced_fc(fc))
    sim = make_compaction(positions, velocities, [10.0, 10.0, 10.0], **keys)
    gaps, speeds = [], []
    for _ in range(steps):
        sim.advance_steps(1)
        gaps.append(float(sim.state.positions[0, 0]) - 0.5)
        speeds.append(float(sim.state.velocities[0, 0]))
    dt = float(sim.params.dt)
    return np.arange(1, steps + 1) * dt, np.array(gaps), np.array(speeds), sim


def exact_gap(t, v0, fc, alpha):
    t_contact = GAP0 / v0
    inside = analytic.wall_gap(np.maximum(t - t_contact, 0.0), v0, fc, alpha)
    return np.where(t < t_contact, GAP0 - v0 * t, inside)


def gap_error(v0, fc, alpha, dt_factor):
    outcome = analytic.wall_impact(v0, fc, alpha)
    t_end = GAP0 / v0 + outcome["exit_time"]
    dt = dt_factor * math.pi / math.sqrt(2)
    t, gaps, _, _ = impact(v0, fc, alpha, int(0.95 * t_end / dt) + 1, dt_factor)
    depth = outcome["max_overlap"]
    return np.max(np.abs(gaps - exact_gap(t, v0, fc, alpha))) / depth, -gaps.min() / depth


def test_overlap_history_follows_the_damped_oscillation():
    v0 = 2.0 * analytic.critical_velocity(FC, ALPHA)
    error, depth_ratio = gap_error(v0, FC, ALPHA, DT_FACTOR)
    assert error < 5e-3
    assert depth_ratio == pytest.approx(1.0, abs=5e-3)


def test_overlap_error_shrinks_with_the_time_step():
    v0 = 2.0 * analytic.critical_velocity(FC, ALPHA)
    coarse, _ = gap_error(v0, FC, ALPHA, 4 * DT_FACTOR)
    fine, _ = gap_error(v0, FC, ALPHA, DT_FACTOR)
    assert fine < 0.4 * coarse  # first order would give 0.25


def test_exit_speed_of_a_rebound_matches_the_closed_form():
    v0 = 1.5 * analytic.critical_velocity(FC, ALPHA)
    outcome = analytic.wall_impact(v0, FC, ALPHA)
    assert not outcome["stuck"]
    steps = int((GAP0 / v0 + outcome["exit_time"]) / DT) + 200
    _, gaps, speeds, _ = impact(v0, FC, ALPHA, steps)
    assert gaps[-1] > 0  # left the wall
    assert speeds[-1] == pytest.approx(outcome["exit_speed"], rel=5e-3)


@pytest.mark.parametrize("dt_factor", [DT_FACTOR, 0.05, 0.1])
@pytest.mark.parametrize("factor, stuck", [(0.9, True), (1.1, False)])
def test_critical_velocity_separates_sticking_from_rebound(factor, stuck, dt_factor):
    """Also at the default (0.05) and campaign (0.1) time steps."""
    v_crit = analytic.critical_velocity(FC, ALPHA)
    # The reference study's estimate 2 alpha f_c would call every case here a rebound.
    assert v_crit > 5 * 2 * ALPHA * FC
    v0 = factor * v_crit
    assert analytic.wall_impact(v0, FC, ALPHA)["stuck"] is stuck
    dt = dt_factor * math.pi / math.sqrt(2)
    steps = int(8 * math.pi / dt)  # several oscillation periods
    _, gaps, _, _ = impact(v0, FC, ALPHA, steps, dt_factor)
    if stuck:
        assert gaps.max() < 0 or np.all(gaps[np.argmin(gaps):] < 0)
        assert gaps[-1] == pytest.approx(-FC, abs=0.3 * FC)  # settling on delta_c
    else:
        assert gaps[-1] > 0


def test_restitution_without_adhesion_equals_nominal():
    v0 = 0.01
    outcome = analytic.wall_impact(v0, 0.0, ALPHA)
    assert outcome["exit_speed"] / v0 == pytest.approx(restitution_from_alpha(ALPHA), rel=1e-12)
    assert restitution_from_alpha(ALPHA) == pytest.approx(math.sqrt(0.2), rel=1e-12)
    # Where inside a step the contact begins moves a single run's restitution by about one
    # step's damping impulse (2 alpha_n dt, 0.55 % here): average over that phase.
    ratios = []
    for phase in np.arange(8) / 8:
        gap0 = GAP0 + phase * v0 * DT
        steps = int((gap0 / v0 + outcome["exit_time"]) / DT) + 100
        _, _, _, sim = impact(v0, 0.0, ALPHA, 1, gap0=gap0)
        sim.advance_steps(steps - 1)  # one call: only the exit matters here
        assert float(sim.state.positions[0, 0]) > 0.5
        ratios.append(float(sim.state.velocities[0, 0]) / v0)
    assert np.mean(ratios) == pytest.approx(math.sqrt(0.2), rel=5e-3)


def test_prefactor_is_exact_for_the_equation():
    """c(alpha) from the closed form agrees with a direct high-accuracy ODE solve."""
    from scipy.integrate import solve_ivp

    for alpha in (0.1, 0.25, 0.5):
        c = analytic.critical_velocity_prefactor(alpha)
        for factor, stuck in ((0.999, True), (1.001, False)):
            def rhs(_, y, alpha=alpha):
                return [y[1], -y[0] - 2 * alpha * y[1] - 1.0]

            def leave(_, y):
                return y[0]

            leave.direction = 1
            sol = solve_ivp(rhs, (0, 60), [0.0, -factor * c], events=leave, rtol=1e-11,
                            atol=1e-13)
            assert (len(sol.t_events[0]) == 0) is stuck
