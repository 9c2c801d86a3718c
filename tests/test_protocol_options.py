"""Scene options of the protocol study: wall friction and adhesion, the wall-mass rule,
the two readings of the initial agitation, pair damping at the reduced mass, the
second-order damping, and the interior (bulk) measures."""

import math

import numpy as np
import pytest

from jaxcompact import measure
from jaxcompact.scene import REFERENCE_N, Scene, SceneError, alpha_from_restitution

from .conftest import make_compaction, reduced_fc

ALPHA = alpha_from_restitution(math.sqrt(0.2))


def test_sphere_sliding_on_a_frictionless_wall_keeps_its_tangential_speed():
    """Adhesion holds the sphere on the wall; with wall_friction = 0 nothing acts along the
    wall, so it slides on at v0 and never spins (with friction it would roll at 5/7 v0)."""
    fc, v0 = 0.01, 0.1
    positions = [[0.5 - fc, 5.0, 5.0], [7.0, 5.0, 5.0]]
    velocities = [[0.0, v0, 0.0], [0.0, 0.0, 0.0]]
    sim = make_compaction(positions, velocities, [10.0, 10.0, 10.0], friction=0.4,
                          wall_adhesion=True, wall_friction=0.0, dt_factor=0.05,
                          **reduced_fc(fc))
    assert sim.physics.friction and not sim.physics.wall_friction
    assert sim.state.wall_history is None  # no wall springs in the compiled program
    dt = float(sim.params.dt)
    # Three times the sliding time 2 v0 / (7 mu f_c) it would have with friction (2.2 d,
    # short of the y walls).
    sim.advance_steps(int(3 * 2 * v0 / (7 * 0.4 * fc) / dt))
    assert float(sim.state.positions[0, 0]) < 0.5  # still on the wall
    assert float(sim.state.velocities[0, 1]) == pytest.approx(v0, rel=1e-12)
    assert np.abs(np.asarray(sim.state.spins)).max() == 0.0


def test_walls_default_to_the_protocol_study_choice():
    # docs/protocol.md: non-adhesive, frictionless walls of the areal wall mass, whatever
    # the particles' friction.
    scene = Scene.from_dict({"friction": 0.3, "sigma_c_mpa": 3.0})
    assert (scene.wall_adhesion, scene.wall_friction, scene.wall_mass_rule) == (
        False, 0.0, "areal")
    assert Scene.from_dict({"friction": 0.3, "wall_friction": 0.3}).wall_friction == 0.3
    with pytest.raises(SceneError, match="wall_friction"):
        Scene.from_dict({"wall_friction": -0.1})


def test_areal_wall_mass_keeps_the_reference_mass_per_face_area():
    # Faces scale as the box side squared, N^(2/3) at fixed e_i and aspect.
    ref = Scene.from_dict({"n_particles": REFERENCE_N, "wall_mass_rule": "areal"})
    assert ref.wall_mass == pytest.approx(96.0, rel=1e-12)
    small = Scene.from_dict({"n_particles": 500, "wall_mass_rule": "areal"})
    assert small.wall_mass == pytest.approx(96.0 * (500 / REFERENCE_N) ** (2 / 3), rel=1e-12)
    assert small.wall_mass == pytest.approx(8.92, abs=0.01)
    assert small.reduced()["wall_mass"] == small.wall_mass
    # The reference's range m_w/m = 24 ... 384 maps to about 2 ... 36 at N = 500.
    assert small.replace(wall_mass_ratio=24.0).wall_mass == pytest.approx(2.23, abs=0.01)
    assert small.replace(wall_mass_ratio=384.0).wall_mass == pytest.approx(35.7, abs=0.1)
    fixed = Scene.from_dict({"n_particles": 500, "wall_mass_rule": "ratio"})
    assert fixed.wall_mass == 96.0
    with pytest.raises(SceneError, match="wall_mass_rule"):
        Scene.from_dict({"wall_mass_rule": "per-area"})


def test_both_readings_of_the_initial_agitation():
    # v_k = 1e-3 m/s at rho = 2500, e_i = 1.72: p_k = rho phi_i v_k^2 = 0.919 mPa.
    slow = Scene.from_dict({"initial_speed_m_s": 1e-3})
    assert slow.kinetic_pressure_mpa == pytest.approx(2500 * 1e-6 / 2.72 * 1e-6, rel=1e-12)
    assert slow.initial_speed_m_s == pytest.approx(1e-3, rel=1e-12)
    # the stated reading p_0/57, and the default p_0 that the regime map chose
    stated = Scene.from_dict({"kinetic_pressure_mpa": 0.01 / 57})
    assert stated.initial_speed_m_s == pytest.approx(math.sqrt(0.01 / 57 * 1e6 * 2.72 / 2500))
    default = Scene.from_dict({})
    assert default.kinetic_pressure_mpa == pytest.approx(0.01)
    assert default.initial_speed_m_s == pytest.approx(math.sqrt(0.01 * 1e6 * 2.72 / 2500))
    with pytest.raises(SceneError, match="not both"):
        Scene.from_dict({"initial_speed_m_s": 1e-3, "kinetic_pressure_mpa": 1e-4})
    with pytest.raises(SceneError, match="initial_speed_m_s"):
        Scene.from_dict({"initial_speed_m_s": -1.0})


def _head_on(dt_factor, **keys):
    """Exit speed over entry speed of a cohesionless head-on collision."""
    speed = 0.05
    sim = make_compaction([[5.0, 6.0, 6.0], [6.02, 6.0, 6.0]],
                          [[speed, 0.0, 0.0], [-speed, 0.0, 0.0]], [12.0, 12.0, 12.0],
                          friction=0.4, alpha_n=ALPHA, dt_factor=dt_factor, **keys)
    dt = float(sim.params.dt)
    sim.advance_steps(int((0.02 / speed + 2 * math.pi) / dt))  # approach plus the contact
    assert len(sim.pair_contacts()["i"]) == 0  # apart again
    v = np.asarray(sim.state.velocities)
    assert np.allclose(v[0], -v[1], atol=1e-15)
    return abs(v[1, 0]) / speed


@pytest.mark.parametrize("mass, alpha_pair", [("reduced", ALPHA),
                                              ("particle", math.sqrt(2) * ALPHA)])
def test_binary_restitution_follows_the_damping_mass(mass, alpha_pair):
    """With m_eff = m/2 the pair rebounds with the nominal eps_n = sqrt(0.2); damping with
    the particle mass gives the pair a damping ratio sqrt(2) alpha_n (docs/physics.md)."""
    expected = math.exp(-math.pi * alpha_pair / math.sqrt(1 - alpha_pair**2))
    # 1 %: the damping force still switches on and off with the contact, a first-order
    # error (0.6 % here for the stronger particle-mass damping).
    assert _head_on(0.005, pair_damping_mass=mass) == pytest.approx(expected, rel=1e-2)


def _adhered_oscillation_error(dt_factor, fc=0.05, u0=0.02, periods=3, **keys):
    """Max error of a sphere oscillating inside its adhesive wall contact (it never leaves,
    so the force never switches) against the closed-form damped oscillation."""
    gap0 = -fc + u0
    sim = make_compaction([[0.5 + gap0, 5.0, 5.0], [7.0, 5.0, 5.0]],
                          [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [10.0, 10.0, 10.0],
                          friction=0.0, alpha_n=ALPHA, dt_factor=dt_factor, wall_adhesion=True,
                          **reduced_fc(fc), **keys)
    dt = float(sim.params.dt)
    w = math.sqrt(1 - ALPHA**2)
    steps = int(periods * 2 * math.pi / w / dt)
    gaps = []
    for _ in range(steps):
        sim.advance_steps(1)
        gaps.append(float(sim.state.positions[0, 0]) - 0.5)
    t = dt * np.arange(1, steps + 1)
    exact = -fc + u0 * np.exp(-ALPHA * t) * (np.cos(w * t) + ALPHA / w * np.sin(w * t))
    assert np.all(np.array(gaps) < 0)
    return np.max(np.abs(np.array(gaps) - exact)) / u0


def test_damped_contact_is_second_order_in_the_time_step():
    """Damping at the predicted end-of-step velocity: halving dt divides the error of a
    damped contact by about 4 (half-step velocities give 2)."""
    coarse = _adhered_oscillation_error(0.1)
    fine = _adhered_oscillation_error(0.05)
    assert coarse / fine > 3.5
    assert fine < 1e-2


def test_bulk_measures_of_a_simple_cubic_lattice():
    """6 x 6 x 6 spheres at unit spacing filling a 6 d box: 64 have their centres at least
    1 d from every wall; each has 6 neighbours; the inset box [1, 5]^3 holds exactly those
    64 spheres (the outer layer only touches it), so e = 64 / (64 pi/6) - 1 = 6/pi - 1."""
    grid = np.arange(6) + 0.5
    x = np.array(np.meshgrid(grid, grid, grid, indexing="ij")).reshape(3, -1).T
    diff = x[None, :, :] - x[:, None, :]
    close = np.isclose(np.linalg.norm(diff, axis=-1), 1.0)
    i, j = np.nonzero(np.triu(close))
    # tensile along x, compressive along y and z
    fn = np.where(np.abs(diff[i, j, 0]) > 0.5, -0.5, 0.7)
    lo, hi = np.zeros(3), np.full(3, 6.0)
    assert np.count_nonzero(measure.interior_mask(x, lo, hi, 1.0)) == 64
    out = measure.bulk_measures(x, lo, hi, i, j, fn, 1.0, width=1.0)
    assert out["bulk_n_particles"] == 64 and out["bulk_width"] == 1.0
    assert out["bulk_void_ratio"] == pytest.approx(6 / math.pi - 1, rel=1e-9)
    assert out["bulk_packing_fraction"] == pytest.approx(math.pi / 6, rel=1e-9)
    assert out["bulk_Z"] == 6.0
    assert out["bulk_Z_minus"] == 2.0 and out["bulk_Z_plus"] == 4.0
    # The whole box, for contrast: the walls' layer lowers Z.
    assert measure.coordination(fn, len(x))["Z"] == pytest.approx(2 * 540 / 216)
    empty = measure.bulk_measures(x, lo, hi, i, j, fn, 1.0, width=3.0)
    assert empty["bulk_n_particles"] == 0 and math.isnan(empty["bulk_Z"])
    assert math.isnan(empty["bulk_void_ratio"])


def test_half_step_damping_is_first_order():
    """The LAMMPS-like scheme (damping at the half-step velocity) stays available; on the
    same damped contact halving dt only halves its error."""
    coarse = _adhered_oscillation_error(0.1, damping_velocity="half_step")
    fine = _adhered_oscillation_error(0.05, damping_velocity="half_step")
    ratio = coarse / fine
    assert ratio > 1.6 and ratio < 2.5  # first order gives 2
