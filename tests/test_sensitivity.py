"""Derivatives through the compiled simulation: forward = reverse, = central differences of
real runs on a short horizon, and = the analytic derivative of a wall impact."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxcompact import analytic
from jaxcompact.scene import Scene, SceneError

from .conftest import make_compaction

STEPS = 150
WRT = ["sigma_e", "sigma_c", "pressure"]
KEYS = {"sigma_e": "sigma_e_mpa", "sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa"}


@pytest.fixture(scope="module")
def packed():
    """A small packing compacted until it has contacts: the short horizon then starts
    from a contact network (reduced configuration) rather than from a loose gas."""
    from jaxcompact.simulation import Compaction

    scene = Scene.from_dict({"n_particles": 24, "sigma_c_mpa": 20.0, "pressure_mpa": 1.0,
                             "seed": 4, "stop_ratio": 0.0, "max_steps": 3000})
    sim = Compaction(scene)
    sim.advance_steps(3000)
    state = sim.state
    walls = np.asarray(state.walls)
    config = {"positions": np.asarray(state.positions) - walls[:3],
              "velocities": np.asarray(state.velocities), "spins": np.asarray(state.spins),
              "box": walls[3:] - walls[:3]}
    return scene.replace(max_steps=STEPS), config, len(sim.pair_contacts()["i"])


@pytest.fixture(scope="module")
def both_modes(packed):
    from jaxcompact.sensitivity import sensitivity

    scene, config, _ = packed
    return {mode: sensitivity(scene, WRT, STEPS, mode, configuration=config)
            for mode in ("forward", "reverse")}


def contacts_after(scene, config, steps):
    from jaxcompact.simulation import Compaction

    sim = Compaction(scene, configuration=config)
    sim.advance_steps(steps)
    c = sim.pair_contacts()
    return set(zip(c["i"].tolist(), c["j"].tolist(), strict=True)), sim


def test_forward_and_reverse_agree_to_rounding(both_modes):
    fwd, rev = both_modes["forward"], both_modes["reverse"]
    assert fwd.values["void_ratio"] == rev.values["void_ratio"]
    for name in WRT:
        a, b = fwd.derivatives["void_ratio"][name], rev.derivatives["void_ratio"][name]
        assert a == pytest.approx(b, rel=1e-10, abs=1e-15)
    # Checkpointing: the backward pass stores block boundaries, not every step.
    assert rev.peak_memory_mb < 60


def test_derivatives_match_central_differences_of_real_runs(packed, both_modes):
    scene, config, n_contacts = packed
    assert n_contacts >= 10
    base, _ = contacts_after(scene, config, 0)
    end, _ = contacts_after(scene, config, STEPS)
    assert base == end, "the check needs a horizon over which no contact opens or closes"
    h = 1e-5
    for name in WRT:
        key = KEYS[name]
        values = []
        for sign in (1, -1):
            changed = scene.replace(**{key: getattr(scene, key) * math.exp(sign * h)})
            cfg = dict(config)
            if name == "sigma_e":  # physical velocities fixed: reduced ones scale
                cfg["velocities"] = config["velocities"] * math.exp(-sign * h / 2)
            _, sim = contacts_after(changed, cfg, STEPS)
            walls = np.asarray(sim.state.walls)
            values.append(np.prod(walls[3:] - walls[:3]) / (scene.n_particles * math.pi / 6) - 1)
        fd = (values[0] - values[1]) / (2 * h)
        ad = both_modes["forward"].derivatives["void_ratio"][name]
        assert ad == pytest.approx(fd, rel=1e-4), name
        assert abs(ad) > 1e-9  # a derivative that is really there


# --- a wall impact: the exit speed has a closed form ------------------------------------
ALPHA = 0.25
FC = 0.01
GAP0 = 1e-3
DT_FACTOR = 0.005


def simulated_exit(v0: float, dt_factor: float):
    from jaxcompact.sensitivity import sensitivity

    positions = [[0.5 + GAP0, 5.0, 5.0], [7.0, 5.0, 5.0]]
    velocities = [[-v0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    sim = make_compaction(positions, velocities, [10.0, 10.0, 10.0], friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, sigma_c_mpa=FC * 1.0e4)
    outcome = analytic.wall_impact(v0, FC, ALPHA)
    dt = float(sim.params.dt)
    steps = int(1.2 * (GAP0 / v0 + outcome["exit_time"]) / dt)
    config = {"positions": np.asarray(positions), "velocities": np.asarray(velocities),
              "spins": np.zeros((2, 3)), "box": np.array([10.0, 10.0, 10.0])}
    return sensitivity(sim.scene, ["sigma_c", "sigma_e"], steps, "forward",
                       configuration=config,
                       observable=lambda s: {"exit_velocity": s.velocities[0, 0]})


def analytic_exit(v0: float, log_sc: float = 0.0, log_se: float = 0.0) -> float:
    """Reduced exit velocity with sigma_c and sigma_e scaled (physical v0 fixed)."""
    v = v0 * math.exp(-0.5 * log_se)
    fc = FC * math.exp(log_sc - log_se)
    return analytic.wall_impact(v, fc, ALPHA)["exit_speed"]


@pytest.mark.parametrize("ratio", [1.5, 3.0])
def test_wall_impact_exit_speed_derivatives_match_the_closed_form(ratio):
    v0 = ratio * analytic.critical_velocity(FC, ALPHA)
    h = 1e-6
    exact = {"sigma_c": (analytic_exit(v0, h, 0) - analytic_exit(v0, -h, 0)) / (2 * h),
             "sigma_e": (analytic_exit(v0, 0, h) - analytic_exit(v0, 0, -h)) / (2 * h)}
    errors = {}
    for dt_factor in (DT_FACTOR, DT_FACTOR / 2):
        result = simulated_exit(v0, dt_factor)
        assert result.values["exit_velocity"] == pytest.approx(analytic_exit(v0), rel=5e-3)
        errors[dt_factor] = {name: abs(result.derivatives["exit_velocity"][name] - exact[name])
                             / abs(exact[name]) for name in exact}
    for name in exact:
        # First order in dt (half-step damping, like the value itself), and small.
        assert errors[DT_FACTOR][name] < 2e-2
        assert errors[DT_FACTOR / 2][name] < 0.7 * errors[DT_FACTOR][name]


def test_cli_sensitivity_writes_the_json_keys(tmp_path):
    from jaxcompact.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text("[scene]\nn_particles = 12\nsigma_c_mpa = 1.0\nstop_ratio = 0.0\n")
    out = tmp_path / "s.json"
    assert main(["sensitivity", str(scene), "--wrt", "sigma_e", "--steps", "40",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("wrt", "steps", "mode", "void_ratio", "derivative", "cost_vs_forward",
                "peak_memory_mb"):
        assert key in data
    assert data["steps"] == 40 and data["wrt"] == ["sigma_e"] and data["mode"] == "forward"
    assert set(data["derivative"]) == {"sigma_e"}
    assert main(["sensitivity", str(scene), "--wrt", "mu"]) == 2
    assert main(["sensitivity", str(scene), "--steps", "0"]) == 2


def test_sigma_c_zero_has_no_log_derivative():
    from jaxcompact.sensitivity import sensitivity

    with pytest.raises(SceneError):
        sensitivity(Scene.from_dict({"n_particles": 4, "sigma_c_mpa": 0.0}), ["sigma_c"], 5)
