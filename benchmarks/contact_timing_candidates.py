"""Candidate contact-timing schemes on a one-dimensional copy of the step (docs/contact_timing.md).

    python benchmarks/contact_timing_candidates.py [--phases 8]

The step of jaxcompact.integrate (velocity Verlet, damping at the predicted end-of-step
rate) on the normal gap of a wall impact (kappa = 1) or a head-on pair (kappa = 2, damped
at the reduced mass), with the candidate laws of a contact's onset and release; the
"step", "window" and "implicit" columns reproduce benchmarks/damping_accuracy.py's
step/predicted, resolved/predicted and resolved/implicit columns.  Same cases, onset
positions and closed forms as that benchmark.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from jaxcompact import analytic  # noqa: E402
from jaxcompact.scene import alpha_from_restitution  # noqa: E402

ALPHA = alpha_from_restitution(math.sqrt(0.2))
FC = 0.01
SCHEMES = {
    "step": "forces switched at the samples (the default law)",
    "window": "part of the window [t - dt/2, t + dt/2] in contact, elastic force its mean",
    "window_point": "as window, with the point elastic force max(-gap, 0)",
    "fraction": "part of the step [t - dt, t] in contact, applied at t",
    "fraction_half": "as fraction, the elastic force halved at the crossing step",
    "local": "window, damping rate corrected for the contact's elastic change only",
    "second_pass": "window, forces evaluated again at the new predicted rate",
    "implicit": "window, the contact's own end-of-step rate solved implicitly",
}


def _window(g, rate, dt):
    span = abs(rate) * dt
    if 2 * abs(g) >= span:
        w = 1.0 if g < 0 else 0.0
    else:
        w = 0.5 - g / span
    return w, (-g if w >= 1 else 0.5 * span * w * w)


def _law(g, g0, rate, dt, alpha, fc, scheme):
    damp = -2 * alpha * rate
    if scheme == "step":
        return -g + damp - fc if g < 0 else 0.0
    if scheme.startswith("fraction"):
        if (g0 < 0) == (g < 0):
            w = float(g < 0)
        else:
            w = g / (g - g0) if g < 0 else g0 / (g0 - g)
        elastic = max(-g, 0.0) * (0.5 if scheme == "fraction_half" and w < 1 else 1.0)
        return elastic + w * (damp - fc)
    w, elastic = _window(g, rate, dt)
    return (max(-g, 0.0) if scheme == "window_point" else elastic) + w * (damp - fc)


def run(g, v, kappa, alpha, fc, dt, steps, scheme):
    """Gap and gap rate after ``steps`` steps from contact-free initial forces."""
    a = 0.0
    for _ in range(steps):
        vh = v + 0.5 * dt * a
        g0, g = g, g + dt * vh
        pred = vh + 0.5 * dt * a
        if scheme in ("local", "second_pass", "implicit"):
            w, elastic = _window(g, pred, dt)
            if scheme == "local":
                rate = pred - 0.5 * dt * dt * kappa * vh * w
            elif scheme == "second_pass":
                rate = vh + 0.5 * dt * kappa * (elastic + w * (-2 * alpha * pred - fc))
            else:
                g_prev, r_prev = g - dt * vh, 2 * vh - pred
                w_prev, el_prev = _window(g_prev, r_prev, dt)
                f_prev = el_prev - w_prev * (2 * alpha * r_prev + fc)
                half = 0.5 * dt * kappa
                rate = (pred + half * (elastic - w * fc - f_prev)) / (1 + half * 2 * alpha * w)
            w, elastic = _window(g, rate, dt)
            a = kappa * (elastic + w * (-2 * alpha * rate - fc))
        else:
            a = kappa * _law(g, g0, pred, dt, alpha, fc, scheme)
        v = vh + 0.5 * dt * a
    return g, v


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phases", type=int, default=8)
    parser.add_argument("--dt-factors", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    args = parser.parse_args()
    for name, text in SCHEMES.items():
        print(f"{name:>14}: {text}")
    v_crit = analytic.critical_velocity(FC, ALPHA)
    steps = np.arange(args.phases) / args.phases
    print(f"{'case':<12} {'dt_factor':>9} " + " ".join(f"{s:>24}" for s in SCHEMES))
    for dt_factor in args.dt_factors:
        dt = dt_factor * math.pi / math.sqrt(2)
        for label, fc, v0, kappa in (("wall 1.4", FC, 1.4 * v_crit, 1.0),
                                     ("wall 3", FC, 3.0 * v_crit, 1.0),
                                     ("wall e", 0.0, 0.01, 1.0), ("binary e", 0.0, 0.02, 2.0)):
            alpha = ALPHA if kappa == 1 else ALPHA * math.sqrt(0.5)
            exact = analytic.wall_impact(v0, fc, ALPHA)["exit_speed"]
            cells = []
            for scheme in SCHEMES:
                errors = []
                for gap in 1e-3 + v0 * dt * (1.0 + steps):
                    g, v = run(gap, -v0, kappa, alpha, fc, dt,
                               int((gap / v0 + 3 * math.pi) / dt), scheme)
                    errors.append((v if g > 0 else 0.0) / exact - 1)
                cells.append(f"{np.mean(errors):+.2%} ({np.min(errors):+.1%},"
                             f"{np.max(errors):+.1%})")
            print(f"{label:<12} {dt_factor:>9} " + " ".join(f"{c:>24}" for c in cells))


if __name__ == "__main__":
    main()
