"""Derivatives through the compiled simulation: forward = reverse, = central differences of
real runs on a short horizon, and = the analytic derivative of a wall impact."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxcompact import analytic
from jaxcompact.scene import InputError, Scene

from .conftest import make_compaction

STEPS = 150
WRT = ["sigma_e", "sigma_c", "pressure"]
KEYS = {"sigma_e": "sigma_e_mpa", "sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa"}


@pytest.fixture(scope="module")
def packed():
    """A small packing compacted until it has contacts: the short horizon then starts
    from a contact network (reduced configuration) rather than from a loose gas."""
    from jaxcompact.simulation import Compaction

    # The walls and agitation of the first campaign (adhesive, frictional, m_w/m = 96,
    # p_k = p_0/57): this packing's contact network holds over the horizon with them.
    scene = Scene.from_dict({"n_particles": 24, "sigma_c_mpa": 20.0, "pressure_mpa": 1.0,
                             "seed": 4, "stop_ratio": 0.0, "max_steps": 3000,
                             "wall_adhesion": True, "wall_friction": 0.4,
                             "wall_mass_rule": "ratio", "kinetic_pressure_mpa": 0.01 / 57})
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


def test_checkpoint_blocks_divide_the_horizon_where_that_costs_little_memory():
    from jaxcompact.sensitivity import checkpoint_block

    for steps in (1, 2, 3, 7, 97, 144, 150, 997, 1000, 4999, 5000, 20000):
        def carries(b, steps=steps):
            return -(-steps // b) + b

        block, plain = checkpoint_block(steps), math.isqrt(steps)
        # Brute force over every divisor: the cheapest within the bound, else sqrt.
        cheap = [d for d in range(1, steps + 1)
                 if steps % d == 0 and carries(d) <= 1.25 * carries(plain)]
        if cheap:
            assert steps % block == 0, steps
            assert carries(block) == min(carries(d) for d in cheap), steps
        else:
            assert block == plain, steps
    assert checkpoint_block(150) == 15 and checkpoint_block(5000) == 100  # no rest left
    assert checkpoint_block(997) == 31 and checkpoint_block(97) == 9  # primes: sqrt, a rest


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
            if name == "sigma_e":  # physical velocities and spins fixed: reduced ones scale
                cfg["velocities"] = config["velocities"] * math.exp(-sign * h / 2)
                cfg["spins"] = config["spins"] * math.exp(-sign * h / 2)
            _, sim = contacts_after(changed, cfg, STEPS)
            walls = np.asarray(sim.state.walls)
            values.append(np.prod(walls[3:] - walls[:3]) / (scene.n_particles * math.pi / 6) - 1)
        fd = (values[0] - values[1]) / (2 * h)
        ad = both_modes["forward"].derivatives["void_ratio"][name]
        assert ad == pytest.approx(fd, rel=1e-4), name
        assert abs(ad) > 1e-9  # a derivative that is really there


# --- a wall impact: the overlap during contact has a closed form -------------------------
# The sphere starts touching the wall, moving in, and the horizon ends before it leaves:
# no contact opens or closes, so the pathwise derivative is the true one.  (Across an
# exit the adhesive force jumps by f_c, and the pathwise derivative of the exit speed
# misses the jump's share, at any dt: see docs/sensitivity.md.)
ALPHA = 0.25
FC = 0.01
DT_FACTOR = 0.005
WRT_IMPACT = ["sigma_c", "sigma_e"]


def simulated_gap(v0: float, dt_factor: float, horizon: float):
    from jaxcompact.sensitivity import sensitivity

    positions = [[0.5 - 1e-12, 5.0, 5.0], [7.0, 5.0, 5.0]]
    velocities = [[-v0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    sim = make_compaction(positions, velocities, [10.0, 10.0, 10.0], friction=0.0,
                          alpha_n=ALPHA, dt_factor=dt_factor, sigma_c_mpa=FC * 1.0e4,
                          wall_adhesion=True)
    steps = int(round(horizon / float(sim.params.dt)))
    config = {"positions": np.asarray(positions), "velocities": np.asarray(velocities),
              "spins": np.zeros((2, 3)), "box": np.array([10.0, 10.0, 10.0])}
    result = sensitivity(sim.scene, WRT_IMPACT, steps, "forward", configuration=config,
                         observable=lambda s: {"gap": s.positions[0, 0] - 0.5})
    return result, steps * float(sim.params.dt)


def closed_form_gap(t: float, v0: float, log_sc: float = 0.0, log_se: float = 0.0) -> float:
    """Reduced gap at reduced time t with sigma_c, sigma_e scaled (physical v0 fixed)."""
    return float(analytic.wall_gap(t, v0 * math.exp(-0.5 * log_se),
                                   FC * math.exp(log_sc - log_se), ALPHA))


@pytest.mark.parametrize("ratio", [0.5, 3.0])  # sticking and rebounding impacts
def test_overlap_derivatives_match_the_closed_form(ratio):
    v0 = ratio * analytic.critical_velocity(FC, ALPHA)
    t_min, _ = analytic._extremum_times(v0, FC, ALPHA)
    h = 1e-6
    errors = []
    for dt_factor in (DT_FACTOR, DT_FACTOR / 2):
        result, t = simulated_gap(v0, dt_factor, 0.8 * t_min)
        exact = {
            "sigma_c": (closed_form_gap(t, v0, h, 0) - closed_form_gap(t, v0, -h, 0)) / (2 * h),
            "sigma_e": (closed_form_gap(t, v0, 0, h) - closed_form_gap(t, v0, 0, -h)) / (2 * h),
        }
        depth = abs(closed_form_gap(t, v0))
        assert result.values["gap"] == pytest.approx(closed_form_gap(t, v0), rel=5e-3)
        errors.append({k: abs(result.derivatives["gap"][k] - exact[k]) / depth for k in exact})
        for k in exact:
            assert abs(exact[k]) > 0.05 * depth  # the parameter matters
    for k in WRT_IMPACT:
        assert errors[0][k] < 5e-3, (k, errors)
        assert errors[1][k] < 0.7 * errors[0][k], (k, errors)  # the dt error, shrinking


def test_cli_sensitivity_pathwise_writes_the_json_keys_and_its_horizon(tmp_path, capsys):
    from jaxcompact.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text("[scene]\nn_particles = 12\nsigma_c_mpa = 1.0\nstop_ratio = 0.0\n")
    out = tmp_path / "s.json"
    assert main(["sensitivity", str(scene), "--mode", "forward", "--wrt", "sigma_e",
                 "--steps", "40", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("wrt", "steps", "mode", "void_ratio", "derivative", "cost_vs_forward",
                "peak_memory_mb"):
        assert key in data
    assert data["steps"] == 40 and data["wrt"] == ["sigma_e"] and data["mode"] == "forward"
    assert set(data["derivative"]) == {"sigma_e"}
    printed = " ".join(capsys.readouterr().out.split())
    assert "the derivative after exactly 40 steps, the early flight" in printed
    assert "not the final packing" in printed and "--mode ensemble" in printed


def test_sigma_c_zero_has_no_log_derivative():
    from jaxcompact.sensitivity import sensitivity

    with pytest.raises(InputError) as err:
        sensitivity(Scene.from_dict({"n_particles": 4, "sigma_c_mpa": 0.0}), ["sigma_c"], 5)
    assert str(err.value) == "--wrt: sigma_c = 0 has no logarithm (adhesion is switched off)"


# A tiny ensemble shared by the estimator's test and the command's (one compilation).
ENSEMBLE_SCENE = {"n_particles": 20, "sigma_c_mpa": 1.0, "pressure_mpa": 1.0, "seed": 2,
                  "stop_ratio": 0.0, "max_steps": 400}
ENSEMBLE_ARGS = {"wrt": "pressure", "h": 0.2, "seeds": 2, "batch": 4}


@pytest.fixture(scope="module")
def paired():
    from jaxcompact.sensitivity import ensemble_slope

    scene = Scene.from_dict(ENSEMBLE_SCENE)
    return scene, ensemble_slope(scene, **ENSEMBLE_ARGS)


def test_ensemble_slope_is_the_mean_of_paired_differences(paired):
    from jaxcompact.simulation import Compaction

    scene, out = paired
    for seed, slope in zip(out.seeds, out.slopes, strict=True):
        e = [Compaction(scene.replace(seed=seed, pressure_mpa=math.exp(s * 0.2))).run()
             .scalars["void_ratio"] for s in (1, -1)]
        assert slope == pytest.approx((e[0] - e[1]) / 0.4, rel=1e-9, abs=1e-12)
    assert out.mean == pytest.approx(np.mean(out.slopes))
    assert out.slopes[0] < 0 and out.slopes[1] < 0  # more pressure, denser
    assert out.mean_packing_fraction > 0 and len(out.steps) == 4


def test_cli_ensemble_mode_is_ensemble_slope(paired, tmp_path, capsys):
    from jaxcompact.cli import main
    from jaxcompact.sensitivity import Sensitivity

    scene, direct = paired
    toml = tmp_path / "s.toml"
    toml.write_text("[scene]\n" + "".join(f"{k} = {v}\n" for k, v in ENSEMBLE_SCENE.items()))
    out = tmp_path / "e.json"
    # No --mode: the ensemble is the default.
    assert main(["sensitivity", str(toml), "--wrt", "pressure", "--h", "0.2", "--seeds", "2",
                 "--batch", "4", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["mode"] == "ensemble" and data["wrt"] == ["pressure"]
    # The same runs, so the same numbers to the bit.
    assert data["derivative"] == {"pressure": direct.mean}
    assert data["stderr"] == {"pressure": direct.stderr}
    assert data["slopes"] == {"pressure": direct.slopes}
    assert data["void_ratio"] == direct.void_ratio
    assert data["derivative_packing_fraction"] == {"pressure": direct.mean_packing_fraction}
    assert data["stderr_packing_fraction"] == {"pressure": direct.stderr_packing_fraction}
    assert data["derivative_Z"] == {"pressure": direct.mean_Z}
    assert data["stderr_Z"] == {"pressure": direct.stderr_Z}
    assert data["seeds"] == direct.seeds == [2, 3] and data["h"] == 0.2
    assert data["runs"] == 4 and data["converged"] == direct.converged
    assert data["steps"] == round(np.mean(direct.steps))
    assert data["stderr"]["pressure"] > 0
    # Every key of the pathwise mode is there (null where it does not apply).
    pathwise = Sensitivity(["pressure"], 1, "forward",
                           {"void_ratio": 0.0, "packing_fraction": 0.0, "Z": 0.0},
                           {"void_ratio": {"pressure": 0.0},
                            "packing_fraction": {"pressure": 0.0}},
                           1.0, 1.0, 0.0, 0.0, 0.0, 0).to_json()
    assert set(pathwise) <= set(data)
    captured = capsys.readouterr()
    assert f"pressure    {direct.mean: .3e} +- {direct.stderr:.1e}" in captured.out
    assert "run 4/4" in captured.err
    if direct.converged < 4:
        assert "reached max_steps before their stop rule" in captured.err


@pytest.mark.parametrize("args, message", [
    (["--seeds", "1"], "--seeds: needs at least 2 seeds for a standard error, got 1"),
    (["--h", "0"], "--h: must be a finite step > 0 in ln(parameter), got 0.0"),
    (["--h", "-0.1"], "--h: must be a finite step > 0 in ln(parameter), got -0.1"),
    (["--h", "nan"], "--h: must be a finite step > 0 in ln(parameter), got nan"),
    (["--batch", "0"], "--batch: must be >= 1, got 0"),
    (["--wrt", "mu"], "--wrt: must be one of sigma_c, pressure, sigma_e, got 'mu'"),
    (["--wrt", "sigma_c", "--set", "sigma_c_mpa=0.0"],
     "--wrt: sigma_c = 0 has no logarithm (adhesion is switched off)"),
    (["--steps", "500"], "--steps: applies to --mode forward or reverse"),
    (["--mode", "forward", "--seeds", "4"], "--seeds: applies to --mode ensemble"),
    (["--mode", "reverse", "--h", "0.5"], "--h: applies to --mode ensemble"),
    (["--mode", "forward", "--steps", "0"], "--steps: must be >= 1, got 0"),
    (["--json", "/nonexistent-dir/x.json"], "--json: directory /nonexistent-dir does not exist"),
])
def test_cli_sensitivity_refuses_bad_input(tmp_path, capsys, args, message):
    from jaxcompact.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text("[scene]\nn_particles = 12\nsigma_c_mpa = 1.0\n")
    assert main(["sensitivity", str(scene), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxcompact: error: " + message), err
    assert len(err.splitlines()) == 1


def test_cli_knows_the_parameters_of_the_estimators():
    from jaxcompact import cli, sensitivity

    assert cli.SENSITIVITY_PARAMETERS == sensitivity.PARAMETERS
    assert cli.SENSITIVITY_KEYS == sensitivity.ENSEMBLE_KEYS


def test_the_first_window_of_the_windowed_estimator_is_the_pathwise_derivative(
        packed, both_modes):
    from jaxcompact.sensitivity import sensitivity, windowed_slope

    scene, config, _ = packed
    half = STEPS // 2
    one = windowed_slope(scene, "sigma_e", window=STEPS, configuration=config)
    assert one.steps == [STEPS] and one.stop_reason == "max_steps"
    # Both differentiate the production run itself (its springs advanced once at the start).
    assert both_modes["forward"].values["void_ratio"] == pytest.approx(one.void_ratio, rel=1e-12)
    assert one.slope == pytest.approx(both_modes["forward"].derivatives["void_ratio"]["sigma_e"],
                                      rel=1e-10)
    # Two windows: the first is the pathwise derivative over its own length (which the
    # central differences above check), the second starts afresh from the run's state, so
    # the sum is not the derivative over both (the tangent carried across is dropped).
    two = windowed_slope(scene, "sigma_e", window=half, configuration=config)
    short = sensitivity(scene, ["sigma_e"], half, "forward", configuration=config)
    assert two.steps == [half, STEPS]
    assert two.increments[0] == pytest.approx(short.derivatives["void_ratio"]["sigma_e"],
                                              rel=1e-10)
    assert two.cumulative[-1] == pytest.approx(sum(two.increments), rel=1e-14)
    assert two.void_ratio == pytest.approx(one.void_ratio, rel=1e-12)  # the same run
    assert abs(two.increments[1]) > 1e-9
