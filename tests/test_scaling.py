"""The scaling fits on synthetic data drawn from the laws themselves: recovery of known
parameters, one optimum from several starts, p_Delta invariance and bootstrap coverage."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcompact.scaling import fit_e_max, fit_master_curve


def synthetic(rng, n=40, noise=0.05):
    alpha, beta = rng.uniform(0.2, 0.6), rng.uniform(1.0, 2.0)
    eta_m, s_m = 10 ** rng.uniform(-2, 0), 10 ** rng.uniform(-0.5, 0.5)
    big_a = 1 / (2 * s_m)
    a, b = big_a * eta_m**-alpha, big_a * eta_m**-beta
    x = np.geomspace(1e-5, 1e2, n)
    s = np.exp(noise * rng.standard_normal(n)) / (a * x**alpha + b * x**beta)
    return x, s, {"alpha": alpha, "beta": beta, "eta_star_m": eta_m, "s_m": s_m}


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_master_curve_recovers_known_parameters(seed):
    rng = np.random.default_rng(seed)
    x, s, truth = synthetic(rng)
    fit = fit_master_curve(x, s, bootstrap=200, seed=seed)
    assert fit.start_spread < 1e-10  # every start reached the same optimum
    assert fit.r2 > 0.99
    assert abs(fit.values["alpha"] - truth["alpha"]) < 0.03
    assert abs(fit.values["beta"] - truth["beta"]) < 0.05
    assert fit.values["eta_star_m"] == pytest.approx(truth["eta_star_m"], rel=0.15)
    assert fit.values["s_m"] == pytest.approx(truth["s_m"], rel=0.15)
    # The pinning: A = 1/(2 s_m), and the curve passes through (eta*_m, s_m).
    assert fit.values["A"] == pytest.approx(1 / (2 * fit.values["s_m"]))
    v = fit.values
    s_at_m = 1 / (v["a"] * v["eta_star_m"] ** v["alpha"] + v["b"] * v["eta_star_m"] ** v["beta"])
    assert s_at_m == pytest.approx(v["s_m"], rel=1e-9)


def test_bootstrap_intervals_cover_the_truth_at_about_their_level():
    rng = np.random.default_rng(7)
    hits, widths, trials = 0, [], 20
    for k in range(trials):
        x, s, truth = synthetic(rng, n=30, noise=0.08)
        fit = fit_master_curve(x, s, bootstrap=100, starts=4, seed=k)
        lo, hi = fit.ci["alpha"]
        hits += lo <= truth["alpha"] <= hi
        widths.append(hi - lo)
    # Nominal 90 %: 20 trials give 18 on average; 15 or fewer would mean intervals too
    # narrow (binomial probability 4 %), and the widths must be informative.
    assert hits >= 16
    assert np.mean(widths) < 0.1


def test_e_max_law_does_not_depend_on_the_reference_pressure():
    rng = np.random.default_rng(3)
    p = np.array([0.01, 0.05, 0.1, 0.5, 1.0])
    e_min = 0.55
    truth = e_min + 0.9 / (1 + 0.4 * 0.9 * np.log(p / 0.01))
    noisy = truth + 0.005 * rng.standard_normal(len(p))
    fits = [fit_e_max(p, noisy, e_min, p_ref) for p_ref in (0.01, 0.1, 1.0)]
    grid = np.geomspace(0.01, 1.0, 20)
    for other in fits[1:]:
        np.testing.assert_allclose(other.e_max(grid), fits[0].e_max(grid), rtol=1e-8)
        assert other.C == pytest.approx(fits[0].C, rel=1e-6)
        # Delta_e trades off with p_ref exactly as the law says.
        expected = fits[0].delta_e / (1 + fits[0].C * fits[0].delta_e
                                      * np.log(other.p_ref_mpa / 0.01))
        assert other.delta_e == pytest.approx(expected, rel=1e-6)
    assert fits[0].delta_e == pytest.approx(0.9, abs=0.05)


def test_two_plateau_e_max_fit_is_the_exact_solution():
    # Two plateaus of a real campaign fix (Delta_e, C) exactly; L-BFGS used to reach zero
    # loss and then wander off to Delta_e = 1e-10, C = -5.6 with a loss of 0.5.
    p, e_min = np.array([0.05, 0.1]), 0.9385826218712381
    e_max = np.array([1.6474376622359193, 1.6521522332362135])
    lp, inv = np.log(p / 0.01), 1.0 / (e_max - e_min)
    c = (inv[1] - inv[0]) / (lp[1] - lp[0])  # 1/(e_max - e_min) = 1/Delta_e + C ln(p/p_ref)
    fit = fit_e_max(p, e_max, e_min)
    assert fit.delta_e == pytest.approx(1.0 / (inv[0] - c * lp[0]), rel=1e-9)
    assert fit.C == pytest.approx(c, rel=1e-6)
    assert fit.loss < 1e-20


def test_e_max_bootstrap_fits_each_draw_as_it_would_be_fitted_alone():
    # Three plateaus from the reduced campaign; 100 draws of them once left a vmapped
    # L-BFGS line search running for ever. Now each draw is fitted on its own.
    from jaxcompact.scaling import _e_max_ci, _e_max_fitter, _e_max_start

    plateaus = {"pressure": np.array([0.05, 0.1, 1.0]),
                "e_max": np.array([1.64373747, 1.66138562, 1.61463175]),
                "error": np.array([0.01260312, 0.00963711, 0.00576351])}
    e_min, level = 0.9385826218712381, 0.9
    ci = _e_max_ci(plateaus, e_min, 0.01, bootstrap=100, level=level, seed=0)
    point = fit_e_max(plateaus["pressure"], plateaus["e_max"], e_min)
    assert ci["delta_e"][0] < point.delta_e < ci["delta_e"][1]
    assert ci["C"][0] < point.C < ci["C"][1]
    lp = np.log(plateaus["pressure"] / 0.01)
    draws = plateaus["e_max"] - e_min + plateaus["error"] * np.random.default_rng(
        0).standard_normal((100, 3))
    x0 = np.array([_e_max_start(lp, d) for d in draws])
    single, mapped = _e_max_fitter(500)
    together, _ = mapped(x0, lp, draws)
    alone = np.array([np.asarray(single(x, lp, d)[0])
                      for x, d in zip(x0, draws, strict=True)])
    np.testing.assert_allclose(np.asarray(together), alone, rtol=1e-9, atol=1e-12)
