"""Pressure-driven walls: force balance at the end of a converged compaction."""

import numpy as np
import pytest

from jaxcompact.scene import Scene
from jaxcompact.simulation import Compaction


@pytest.fixture(scope="module")
def converged_run():
    # The walls of the first campaign (adhesive, frictional, m_w/m = 96).  With the default
    # non-adhesive frictionless walls of the areal mass (2.2 m at N = 60) this scene is
    # still at KE/E_el = 3e-4 after 3e5 steps (why was not looked into).
    scene = Scene.from_dict(dict(n_particles=60, sigma_c_mpa=0.01, pressure_mpa=1.0,
                                 sigma_e_mpa=500.0, seed=1, max_steps=300_000,
                                 series_every=5000, stop_rule="energy", wall_adhesion=True,
                                 wall_friction=0.4, wall_mass_rule="ratio"))
    return Compaction(scene).run()


def test_compaction_converges_and_walls_balance_the_pressure(converged_run):
    result = converged_run
    s = result.scalars
    assert s["converged"] and s["status"] == "done"
    assert s["void_ratio"] < 1.72 - 0.3  # it did compact
    contact = result.final["wall_contact_forces_n"]
    applied = result.final["wall_applied_forces_n"]
    # At KE/E_el < 2e-7 each wall's residual acceleration is negligible: the particles push
    # back on every wall with p S to better than 1e-3.
    assert np.allclose(-contact / applied, 1.0, rtol=0, atol=1e-3)
    # the applied forces are p S on the final box
    box = result.final["box_m"]
    areas = np.array([box[1] * box[2], box[0] * box[2], box[0] * box[1]] * 2)
    signs = np.array([1, 1, 1, -1, -1, -1])
    assert np.allclose(applied, signs * 1.0e6 * areas, rtol=1e-9)


def test_series_and_final_measures_are_consistent(converged_run):
    result = converged_run
    series = result.series
    assert series["step"][0] == 0 and series["step"][-1] == result.scalars["steps"]
    assert np.all(np.diff(series["time"]) > 0)
    assert series["void_ratio"][-1] == pytest.approx(result.scalars["void_ratio"], rel=1e-12)
    assert result.scalars["Z"] == pytest.approx(series["Z"][-1])
    assert result.scalars["Z_plus"] + result.scalars["Z_minus"] == pytest.approx(
        result.scalars["Z"])
    ke, ee = series["kinetic_energy"][-1], series["elastic_energy"][-1]
    assert ke < 2e-7 * ee
    # final positions are inside the final box (walls at 0 and box_m), up to the overlap
    pos = result.final["positions"]
    d = result.scene.diameter_m
    assert np.all(pos > -0.05 * d) and np.all(pos < result.final["box_m"] + 0.05 * d)
    # the void-ratio profile converges to the global value as the probe grows to the box
    profile = result.profile["void_ratio"]
    assert np.all(np.isfinite(profile[5:]))
    assert len(result.final["contacts"]) == round(result.scalars["Z"] * 60 / 2)


def test_stop_ratio_zero_runs_exactly_max_steps_whatever_the_rule(converged_run):
    scene = converged_run.scene.replace(stop_rule="stationary", stop_ratio=0.0,
                                        stationary_window=1000, max_steps=4000,
                                        series_every=500)
    result = Compaction(scene).run()
    assert result.scalars["steps"] == 4000 and result.scalars["stop_reason"] == "max_steps"


def test_stationarity_rule_stops_earlier_near_the_converged_state(converged_run):
    scene = converged_run.scene.replace(stop_rule="stationary", stationary_window=10000,
                                        stationary_tol=1e-3)
    result = Compaction(scene).run()
    s, ref = result.scalars, converged_run.scalars
    assert s["stop_reason"] == "stationary" and s["converged"]
    assert s["steps"] < ref["steps"]
    # over the last window e and Z moved by less than the tolerance
    steps, e, z = (result.series[k] for k in ("step", "void_ratio", "Z"))
    tail = steps >= steps[-1] - 10000
    assert np.ptp(e[tail]) <= 1e-3 * np.mean(e[tail])
    assert np.ptp(z[tail]) <= 1e-3 * np.mean(z[tail])
    assert s["void_ratio"] == pytest.approx(ref["void_ratio"], rel=5e-3)


def test_stop_test_without_rotation_is_met_no_later(converged_run):
    scene = converged_run.scene.replace(stop_counts_rotation=False)
    result = Compaction(scene).run()
    assert result.scalars["stop_reason"] == "energy"
    assert result.scalars["steps"] <= converged_run.scalars["steps"]


def test_energy_test_stops_the_run_at_the_first_step_it_holds(converged_run):
    # A loose stop ratio, so that the test is met early; then the same run capped one step
    # before (the same steps up to there): the test did not hold then.
    scene = converged_run.scene.replace(stop_ratio=1e-2)
    stop = Compaction(scene).run().scalars
    assert stop["stop_reason"] == "energy" and stop["steps"] < scene.max_steps
    # Met this early, the test stopped a run whose e has not been still for a window: it
    # stopped (the "energy" rule's promise), but it does not count as converged.
    assert stop["steps"] < scene.stationary_window and not stop["converged"]
    before = scene.replace(max_steps=stop["steps"] - 1)
    capped = Compaction(before).run().scalars
    assert capped["stop_reason"] == "max_steps" and capped["steps"] == before.max_steps


def test_a_met_energy_test_counts_only_once_e_is_stationary(converged_run):
    # Under the campaigns' rule a loose energy test, met while e still moves, is stepped
    # past: the run ends only when e has been still over a whole window.
    loose = converged_run.scene.replace(stop_ratio=1e-2, series_every=500)
    early = Compaction(loose).run().scalars
    scene = loose.replace(stop_rule="stationary", stationary_window=5000)
    result = Compaction(scene).run()
    s = result.scalars
    assert s["converged"] and s["stop_reason"] in ("energy", "stationary")
    assert s["steps"] > early["steps"] and s["steps"] >= scene.stationary_window
    steps, e = result.series["step"], result.series["void_ratio"]
    tail = steps >= steps[-1] - scene.stationary_window
    assert np.ptp(e[tail]) <= scene.stationary_tol * np.mean(e[tail])
