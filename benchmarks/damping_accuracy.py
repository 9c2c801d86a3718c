"""Accuracy of the damped contact against closed forms, for several contact schemes.

    python benchmarks/damping_accuracy.py [--phases 8] [--dt-factors 0.05 0.1 0.2]
        [--schemes step/predicted resolved/implicit ...]

Prints, at each dt_factor, the relative error of
* the exit speed of a wall impact at 1.4 and 3 v_crit (closed form, jaxcompact.analytic),
* the restitution of a cohesionless wall impact and of a head-on binary collision
  (nominal eps_n = sqrt(0.2), the pair damped at its reduced mass),
* the stick/rebound decision at 0.95 and 1.05 v_crit (how many phases decide right),
* the largest gap error of a sphere oscillating inside its adhesive wall contact (the
  contact never opens, so no force switches on or off),
with adhesive walls (``wall_adhesion``, off by default in scenes) and, for the binary
collision, no adhesion at all (``sigma_c_mpa = 0``; the scene default is adhesive),
each averaged over ``phases`` starting gaps spread over one step's travel, since where
the contact begins inside a step changes a single run's error.  The contact begins after
the first step (gap 1e-3 plus one to two steps' travel): a contact already inside the
first force window is an artefact of the start (the first half kick covers only half of
it), not of where the contact begins.  A scheme is ``contact_timing/damping_velocity``:
"step" switches a contact's forces at step ends, "resolved" resolves its onset and
release inside the step; "predicted" evaluates the damping at the end-of-step velocity
predicted from the last forces, "half_step" at the half-step velocity (LAMMPS
nve/sphere), "implicit" at the prediction corrected for the change of the contact's own
force (docs/contact_timing.md).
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
from tests.conftest import make_compaction, reduced_fc  # noqa: E402

ALPHA = alpha_from_restitution(math.sqrt(0.2))
FC = 0.01
BOX = [12.0, 12.0, 12.0]


def _dt(dt_factor):
    return dt_factor * math.pi / math.sqrt(2)


def _keys(scheme):
    timing, damping = scheme.split("/")
    return dict(contact_timing=timing, damping_velocity=damping)


def _gaps(speed, dt_factor, phases):
    return 1e-3 + speed * _dt(dt_factor) * (1.0 + np.arange(phases) / phases)


def wall_exit(v0, fc, dt_factor, scheme, gap, periods=3, check=True):
    sim = make_compaction([[0.5 + gap, 6.0, 6.0], [9.0, 6.0, 6.0]],
                          [[-v0, 0.0, 0.0], [0.0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, wall_adhesion=True,
                          **_keys(scheme), **reduced_fc(fc))
    sim.advance_steps(int((gap / v0 + periods * math.pi) / _dt(dt_factor)))
    if not check:
        return float(sim.state.positions[0, 0]) - 0.5
    assert float(sim.state.positions[0, 0]) > 0.5, "still in contact"
    return float(sim.state.velocities[0, 0])


def binary_exit(v0, dt_factor, scheme, gap):
    sim = make_compaction([[5.0, 6.0, 6.0], [6.0 + gap, 6.0, 6.0]],
                          [[v0, 0.0, 0.0], [-v0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, **_keys(scheme),
                          **reduced_fc(0.0))
    sim.advance_steps(int((gap / (2 * v0) + 3 * math.pi) / _dt(dt_factor)))
    assert len(sim.pair_contacts()["i"]) == 0, "still in contact"
    return -float(sim.state.velocities[0, 0])


def held_error(dt_factor, scheme, fc=0.05, u0=0.02):
    sim = make_compaction([[0.5 - fc + u0, 6.0, 6.0], [9.0, 6.0, 6.0]],
                          [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, wall_adhesion=True,
                          **_keys(scheme), **reduced_fc(fc))
    dt, w = _dt(dt_factor), math.sqrt(1 - ALPHA**2)
    worst = 0.0
    for k in range(1, int(6 * math.pi / w / dt)):
        sim.advance_steps(1)
        t = k * dt
        exact = -fc + u0 * math.exp(-ALPHA * t) * (math.cos(w * t) + ALPHA / w * math.sin(w * t))
        worst = max(worst, abs(float(sim.state.positions[0, 0]) - 0.5 - exact))
    return worst / u0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phases", type=int, default=8)
    parser.add_argument("--dt-factors", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    parser.add_argument("--schemes", nargs="+",
                        default=["step/predicted", "resolved/predicted", "resolved/implicit"])
    parser.add_argument("--no-held", action="store_true", help="skip the held contact")
    args = parser.parse_args()
    schemes = args.schemes
    v_crit = analytic.critical_velocity(FC, ALPHA)
    eps = math.sqrt(0.2)
    print(f"alpha_n = {ALPHA:.4f}, f_c = {FC} k_n d, v_crit = {v_crit:.4g}; mean (min, max) "
          f"relative error over {args.phases} contact phases")
    print(f"{'case':<34} {'dt_factor':>9} " + " ".join(f"{s:>26}" for s in schemes))
    for dt_factor in args.dt_factors:
        rows = []
        for label, fc, v0 in (("wall exit speed, 1.4 v_crit", FC, 1.4 * v_crit),
                              ("wall exit speed, 3 v_crit", FC, 3.0 * v_crit),
                              ("wall restitution, f_c = 0", 0.0, 0.01)):
            exact = analytic.wall_impact(v0, fc, ALPHA)["exit_speed"]
            gaps = _gaps(v0, dt_factor, args.phases)
            rows.append((label, [[wall_exit(v0, fc, dt_factor, s, g) / exact - 1 for g in gaps]
                                 for s in schemes]))
        gaps = _gaps(0.02, dt_factor, args.phases)
        rows.append(("binary restitution, f_c = 0",
                     [[binary_exit(0.01, dt_factor, s, g) / (0.01 * eps) - 1 for g in gaps]
                      for s in schemes]))
        for label, errors in rows:
            cells = [f"{np.mean(e):+.2%} ({np.min(e):+.2%}, {np.max(e):+.2%})" for e in errors]
            print(f"{label:<34} {dt_factor:>9} " + " ".join(f"{c:>26}" for c in cells),
                  flush=True)
        for factor in (0.95, 1.05):
            v0 = factor * v_crit
            stuck = analytic.wall_impact(v0, FC, ALPHA)["stuck"]
            cells = []
            for s in schemes:
                # 8 periods: a stuck sphere has long settled inside the wall's reach
                right = sum((wall_exit(v0, FC, dt_factor, s, g, periods=8, check=False) < 0)
                            is stuck for g in _gaps(v0, dt_factor, args.phases))
                cells.append(f"{right}/{args.phases} right")
            label = f"{'sticks' if stuck else 'rebounds'} at {factor} v_crit"
            print(f"{label:<34} {dt_factor:>9} " + " ".join(f"{c:>26}" for c in cells),
                  flush=True)
        if not args.no_held:
            held = [f"{held_error(dt_factor, s):.2%}" for s in schemes]
            print(f"{'held contact, max gap error':<34} {dt_factor:>9} "
                  + " ".join(f"{c:>26}" for c in held), flush=True)


if __name__ == "__main__":
    main()
