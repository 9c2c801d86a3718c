"""Accuracy of the damped contact against closed forms, for both damping schemes.

    python benchmarks/damping_accuracy.py [--phases 8]

Prints, at dt_factor 0.05 (default) and 0.1 (campaigns), the relative error of
* the exit speed of a wall impact at 1.4 and 3 v_crit (closed form, jaxcompact.analytic),
* the restitution of a cohesionless wall impact and of a head-on binary collision
  (nominal eps_n = sqrt(0.2), the pair damped at its reduced mass),
* the largest gap error of a sphere oscillating inside its adhesive wall contact (the
  contact never opens, so no force switches on or off),
each averaged over ``phases`` starting gaps spread over one step's travel, since where
the contact begins inside a step changes a single run's error.  "predicted" evaluates the
damping at the end-of-step velocity predicted from the last forces, "half_step" at the
half-step velocity (LAMMPS nve/sphere).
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


def wall_exit(v0, fc, dt_factor, scheme, gap):
    sim = make_compaction([[0.5 + gap, 6.0, 6.0], [9.0, 6.0, 6.0]],
                          [[-v0, 0.0, 0.0], [0.0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, damping_velocity=scheme,
                          **reduced_fc(fc))
    sim.advance_steps(int((gap / v0 + 3 * math.pi) / _dt(dt_factor)))
    assert float(sim.state.positions[0, 0]) > 0.5, "still in contact"
    return float(sim.state.velocities[0, 0])


def binary_exit(v0, dt_factor, scheme, gap):
    sim = make_compaction([[5.0, 6.0, 6.0], [6.0 + gap, 6.0, 6.0]],
                          [[v0, 0.0, 0.0], [-v0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, damping_velocity=scheme)
    sim.advance_steps(int((gap / (2 * v0) + 3 * math.pi) / _dt(dt_factor)))
    assert len(sim.pair_contacts()["i"]) == 0, "still in contact"
    return -float(sim.state.velocities[0, 0])


def held_error(dt_factor, scheme, fc=0.05, u0=0.02):
    sim = make_compaction([[0.5 - fc + u0, 6.0, 6.0], [9.0, 6.0, 6.0]],
                          [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], BOX, friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, damping_velocity=scheme,
                          **reduced_fc(fc))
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
    args = parser.parse_args()
    v_crit = analytic.critical_velocity(FC, ALPHA)
    eps = math.sqrt(0.2)
    print(f"alpha_n = {ALPHA:.4f}, f_c = {FC} k_n d, v_crit = {v_crit:.4g}; mean (min, max) "
          f"relative error over {args.phases} contact phases")
    print(f"{'case':<34} {'dt_factor':>9} {'predicted':>26} {'half_step':>26}")
    for dt_factor in (0.05, 0.1):
        rows = []
        for label, fc, v0 in (("wall exit speed, 1.4 v_crit", FC, 1.4 * v_crit),
                              ("wall exit speed, 3 v_crit", FC, 3.0 * v_crit),
                              ("wall restitution, f_c = 0", 0.0, 0.01)):
            exact = analytic.wall_impact(v0, fc, ALPHA)["exit_speed"]
            gaps = 1e-3 + v0 * _dt(dt_factor) * np.arange(args.phases) / args.phases
            rows.append((label, [[wall_exit(v0, fc, dt_factor, s, g) / exact - 1 for g in gaps]
                                 for s in ("predicted", "half_step")]))
        gaps = 1e-3 + 0.02 * _dt(dt_factor) * np.arange(args.phases) / args.phases
        rows.append(("binary restitution, f_c = 0",
                     [[binary_exit(0.01, dt_factor, s, g) / (0.01 * eps) - 1 for g in gaps]
                      for s in ("predicted", "half_step")]))
        for label, (pred, half) in rows:
            cells = [f"{np.mean(e):+.2%} ({np.min(e):+.2%}, {np.max(e):+.2%})"
                     for e in (pred, half)]
            print(f"{label:<34} {dt_factor:>9} {cells[0]:>26} {cells[1]:>26}", flush=True)
        held = [held_error(dt_factor, s) for s in ("predicted", "half_step")]
        print(f"{'held contact, max gap error':<34} {dt_factor:>9} {held[0]:>26.2%} "
              f"{held[1]:>26.2%}", flush=True)


if __name__ == "__main__":
    main()
