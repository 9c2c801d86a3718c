"""Closed forms of the contact law: a sphere hitting a fixed wall (docs/physics.md, "Exact
sticking threshold of a wall impact").

Reduced units (m = k_n = 1).  In contact the gap obeys

    delta'' = -delta - 2 alpha_n delta' - f_c,   delta(0) = 0,  delta'(0) = -v_0,

a damped oscillation of u = delta - delta_c about delta_c = -f_c with u(0) = f_c.  The
contact ends when delta first returns to 0; it never does for v_0 below v_crit.

With the clamp of the reference code (scene key ``normal_clamp``) the elastic plus viscous
force never pulls:

    delta'' = max(-delta - 2 alpha_n delta', 0) - f_c,

linear while the bracket is positive and a free fall under the adhesion alone while it is
not.  :func:`clamped_wall_impact` follows it phase by phase with a high-accuracy ODE solver
(each phase is smooth, so the switches are located as events, not stepped over).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq


def _omega(alpha_n: float) -> float:
    if not 0.0 <= alpha_n < 1.0:
        raise ValueError("alpha_n must be in [0, 1) (underdamped)")
    return math.sqrt(1.0 - alpha_n**2)


def wall_gap(t, v0: float, fc: float, alpha_n: float):
    """delta(t) while in contact (valid until the first return to 0)."""
    w = _omega(alpha_n)
    b = (alpha_n * fc - v0) / w
    t = np.asarray(t, dtype=np.float64)
    return -fc + np.exp(-alpha_n * t) * (fc * np.cos(w * t) + b * np.sin(w * t))


def wall_gap_rate(t, v0: float, fc: float, alpha_n: float):
    w = _omega(alpha_n)
    b = (alpha_n * fc - v0) / w
    t = np.asarray(t, dtype=np.float64)
    e = np.exp(-alpha_n * t)
    return e * ((b * w - alpha_n * fc) * np.cos(w * t) - (fc * w + alpha_n * b) * np.sin(w * t))


def _extremum_times(v0: float, fc: float, alpha_n: float):
    """Times of the first minimum and the next maximum of delta(t) (t > 0)."""
    w = _omega(alpha_n)
    b = (alpha_n * fc - v0) / w
    # delta' = 0  <=>  (b w - a fc) cos(wt) = (fc w + a b) sin(wt)
    t_min = math.atan2(b * w - alpha_n * fc, fc * w + alpha_n * b) / w
    if t_min <= 0:
        t_min += math.pi / w
    return t_min, t_min + math.pi / w


def wall_impact(v0: float, fc: float, alpha_n: float) -> dict:
    """Outcome of an impact at speed v0 > 0: contact duration, exit speed, or sticking."""
    if v0 <= 0:
        raise ValueError("v0 must be positive (approaching the wall)")
    w = _omega(alpha_n)
    t_min, t_max = _extremum_times(v0, fc, alpha_n)
    if fc == 0:
        t_exit = math.pi / w
    else:
        if wall_gap(t_max, v0, fc, alpha_n) < 0:
            return {"stuck": True, "exit_time": math.inf, "exit_speed": 0.0,
                    "max_overlap": -float(wall_gap(t_min, v0, fc, alpha_n))}
        t_exit = brentq(lambda t: float(wall_gap(t, v0, fc, alpha_n)), t_min, t_max,
                        xtol=1e-14, rtol=1e-14)
    return {"stuck": False, "exit_time": t_exit,
            "exit_speed": float(wall_gap_rate(t_exit, v0, fc, alpha_n)),
            "max_overlap": -float(wall_gap(t_min, v0, fc, alpha_n))}


def critical_velocity(fc: float, alpha_n: float) -> float:
    """Exact sticking threshold: impacts slower than this stay on the wall.

    v_crit = c(alpha_n) * f_c / sqrt(k_n m); see :func:`critical_velocity_prefactor`.
    """
    return critical_velocity_prefactor(alpha_n) * fc


def critical_velocity_prefactor(alpha_n: float) -> float:
    """c(alpha_n) in v_crit = c(alpha_n) f_c / sqrt(k_n m) (the estimate 2 alpha_n is wrong).

    At the threshold the first maximum of delta after the deepest overlap just touches 0.
    With u = delta + f_c the extrema alternate with ratio exp(-alpha pi / omega_d), so the
    condition is |u_min| = f_c exp(alpha pi / omega_d); solved for v_0 by bisection.
    """
    if alpha_n == 0:
        return 0.0
    def excess(v0: float) -> float:
        _, t_max = _extremum_times(v0, 1.0, alpha_n)
        return float(wall_gap(t_max, v0, 1.0, alpha_n))

    hi = 1.0
    while excess(hi) < 0:
        hi *= 2.0
    return brentq(excess, 1e-9, hi, xtol=1e-14, rtol=1e-13)


def _clamped_phases(v0: float, fc: float, alpha_n: float, until: str, clamp: bool = True):
    """Integrate delta'' = max(-delta - 2 a delta', 0) - f_c (or the linear law without the
    clamp) from delta = 0, delta' = -v0, phase by phase, until ``until`` happens:
    "exit" (delta back to 0 while rising) or "max" (the first maximum of delta after the
    deepest overlap, with the in-contact law continued past delta = 0).
    Returns (time, delta, delta') there."""
    def bracket(_t, y):
        return -y[0] - 2.0 * alpha_n * y[1]

    def linear(_t, y):
        return [y[1], -y[0] - 2.0 * alpha_n * y[1] - fc]

    def free(_t, y):
        return [y[1], -fc]

    def exit_event(_t, y):
        return y[0]

    def max_event(_t, y):
        return y[1]

    exit_event.terminal, exit_event.direction = True, 1.0
    max_event.terminal, max_event.direction = True, -1.0
    stop = exit_event if until == "exit" else max_event
    t, y = 0.0, np.array([0.0, -v0])
    pulling = False  # the bracket starts at 2 a v0 > 0
    horizon = 50.0 * math.pi  # far beyond any first rebound at alpha_n < 1
    while t < horizon:
        switch = lambda t_, y_: bracket(t_, y_)  # noqa: E731
        switch.terminal = True
        switch.direction = 1.0 if pulling else -1.0
        events = [stop, switch] if clamp else [stop]
        sol = solve_ivp(free if pulling else linear, (t, horizon), y, method="DOP853",
                        rtol=1e-12, atol=1e-15, events=events)
        if sol.t_events[0].size:
            return float(sol.t_events[0][0]), float(sol.y_events[0][0][0]), \
                float(sol.y_events[0][0][1])
        if not (clamp and sol.t_events[1].size):
            break
        t, y = float(sol.t_events[1][0]), sol.y_events[1][0]
        pulling = not pulling
    raise RuntimeError("no exit or maximum found")


def clamped_wall_impact(v0: float, fc: float, alpha_n: float, clamp: bool = True) -> dict:
    """Outcome of a wall impact at speed v0 > 0 under the clamped law (``clamp=False``: the
    linear law, which the closed form :func:`wall_impact` solves; the tests compare them).
    The damping then dissipates only while the bracket is positive and the free phases
    conserve energy, so an impact that does not leave on its first rebound never does."""
    if v0 <= 0:
        raise ValueError("v0 must be positive (approaching the wall)")
    _omega(alpha_n)
    if fc > 0 and _clamped_phases(v0, fc, alpha_n, "max", clamp)[1] < 0:
        return {"stuck": True, "exit_time": math.inf, "exit_speed": 0.0}
    t_exit, _, rate = _clamped_phases(v0, fc, alpha_n, "exit", clamp)
    return {"stuck": False, "exit_time": t_exit, "exit_speed": rate}


def clamped_critical_velocity_prefactor(alpha_n: float) -> float:
    """c(alpha_n) in v_crit = c f_c / sqrt(k_n m) under the clamped law: the v0 at which the
    first maximum of delta after the deepest overlap just reaches 0 (by bisection)."""
    if alpha_n == 0:
        return 0.0

    def excess(v0: float) -> float:
        return _clamped_phases(v0, 1.0, alpha_n, "max")[1]

    hi = 1.0
    while excess(hi) < 0:
        hi *= 2.0
    return brentq(excess, 1e-6, hi, xtol=1e-12, rtol=1e-11)


def clamped_critical_velocity(fc: float, alpha_n: float) -> float:
    """Sticking threshold under the clamped law (it scales with f_c, as the linear one)."""
    return clamped_critical_velocity_prefactor(alpha_n) * fc
