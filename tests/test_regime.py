"""The regime measure (aggregation against wall arrival) and the series it reads."""

import math

import numpy as np
import pytest

from jaxcompact import measure

from .conftest import make_compaction, reduced_fc


def test_aggregation_and_wall_times_on_known_series():
    time = np.linspace(0.0, 10.0, 101)
    Z = np.minimum(time, 4.0)  # reaches 3 at t = 3 exactly
    travel = 0.3 * (1.0 - np.exp(-time / 2.0))  # half of its largest value at t ~ 2 ln 2
    walls = np.zeros((len(time), 6))
    walls[:, :3] = travel[:, None]  # lo walls in, hi walls out by the same amount
    walls[:, 3:] = 10.0 - travel[:, None]
    out = measure.regime_times(time, Z, walls)
    assert out["aggregation_time"] == pytest.approx(3.0, rel=1e-12)
    t_half = -2.0 * math.log(1.0 - 0.5 * travel.max() / 0.3)
    assert out["wall_travel_time"] == pytest.approx(t_half, abs=2e-3)  # linear interpolation
    assert out["wall_over_aggregation"] == pytest.approx(t_half / 3.0, abs=1e-3)


def test_a_box_that_first_expands_counts_its_outward_travel():
    time = np.linspace(0.0, 4.0, 41)
    walls = np.zeros((len(time), 6))
    walls[:, 3:] = 10.0 + np.sin(np.pi * time / 4.0)[:, None]  # out and back
    out = measure.regime_times(time, np.zeros_like(time), walls)
    assert math.isnan(out["aggregation_time"])  # never aggregated
    assert math.isnan(out["wall_over_aggregation"])
    assert out["wall_travel_time"] == pytest.approx(4.0 / 6.0, abs=0.01)  # sin = 1/2


def test_trailing_window_mean_does_not_depend_on_the_stopping_phase():
    step = np.arange(0, 100_001, 100)
    e = 1.5 + 0.03 * np.sin(2 * np.pi * step / 7000.0)
    means = [measure.trailing_window(step[:k], e[:k], 20_000)[0] for k in (800, 850, 900)]
    assert np.ptp(means) < 0.003  # the last values differ by up to 0.06
    _, spread = measure.trailing_window(step, e, 20_000)
    assert spread == pytest.approx(0.03, rel=5e-3)  # samples miss the peaks by < 0.1 %


def test_series_count_wall_contacts_and_the_adhesion_energy():
    """Step 0 of a hand-made state: one overlapping pair, one sphere in a wall."""
    fc = 0.01
    positions = [[3.0, 3.0, 3.0], [3.99, 3.0, 3.0], [0.48, 3.0, 3.0]]
    sim = make_compaction(positions, np.zeros((3, 3)), [6.0, 6.0, 6.0], friction=0.0,
                          wall_adhesion=True, max_steps=1, **reduced_fc(fc))
    result = sim.run()
    scene = sim.scene
    unit = scene.force_unit_n * scene.diameter_m
    assert result.series["n_wall_contacts"][0] == 1
    assert result.series["adhesion_energy"][0] / unit == pytest.approx(fc * (0.01 + 0.02),
                                                                       rel=1e-9)
    for key in ("aggregation_time_s", "wall_travel_time_s", "wall_over_aggregation",
                "void_ratio_window_mean", "void_ratio_window_spread"):
        assert key in result.scalars
