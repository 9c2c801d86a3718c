"""The joint fit (docs/analysis.md) on synthetic campaign files built like a real campaign: the
Table-1 grid, e from a known joint model plus additive noise of 0.01 in e (this project's
seed-to-seed scatter is about 2 % of e), fitted through `jaxcompact fit`.

The default run checks one parameter set (with one gross outlier planted) and the
invariances; JAXCOMPACT_FULL_FIT=1 adds the other sets (one with gamma = 0) and a coverage
study of the intervals over 20 campaigns (a few minutes on two cores)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from jaxcompact import cli, scaling

from . import campaigns

FULL = pytest.mark.skipif(not os.environ.get("JAXCOMPACT_FULL_FIT"),
                          reason="set JAXCOMPACT_FULL_FIT=1 for every parameter set and the "
                                 "coverage study")


def _fit_json(tmp_path, runs, *extra):
    path, out = tmp_path / "campaign.h5", tmp_path / "fit.json"
    campaigns.write(path, runs)
    assert cli.main(["fit", str(path), "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())


def _check_recovery(fit, truth):
    m, gamma = fit["master_curve"], fit["collapse_exponent"]
    assert m["alpha"]["value"] == pytest.approx(truth["alpha"], rel=0.15)
    assert m["beta"]["value"] == pytest.approx(truth["beta"], rel=0.15)
    assert abs(gamma["value"] - truth["gamma"]) < 0.1
    # The fitted e_r curve against the true one at every grid point.
    sc, p, se = campaigns.grid()
    x = scaling.collapse_variable(sc, p, se, gamma["value"])
    fitted = scaling.master_curve_e_r({k: m[k] if k in "ab" else m[k]["value"]
                                       for k in ("a", "b", "alpha", "beta")}, x)
    assert np.max(np.abs(fitted - campaigns.true_e_r(truth, sc, p, se))) < 0.03
    # Intervals that cover the truth.  Five 90 % intervals would all cover only in about 60 %
    # of campaigns, so a single campaign is held to its 99 % intervals (all five cover in
    # about 95 %); the 90 % level itself is checked by the coverage study.
    for entry, value in ((m["alpha"], truth["alpha"]), (m["beta"], truth["beta"]),
                         (gamma, truth["gamma"]), (fit["e_min"], truth["e_min"]),
                         (fit["e_max_law"]["C"], truth["C"])):
        assert entry["ci_low"] <= value <= entry["ci_high"], (entry, value)


@pytest.fixture(scope="module")
def set_a(tmp_path_factory):
    """Parameter set a with one run pushed 0.3 above its true e."""
    runs = campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(1))
    bad = sorted(runs)[100]
    runs[bad]["attrs"]["void_ratio"] += 0.3
    tmp = tmp_path_factory.mktemp("set_a")
    return runs, bad, tmp


def test_fit_command_recovers_a_noisy_campaign(set_a, capsys):
    runs, bad, tmp = set_a
    fit = _fit_json(tmp, runs, "--bootstrap", "200", "--level", "0.99")
    printed = capsys.readouterr().out
    _check_recovery(fit, campaigns.TRUTHS["a"])
    # The output contract.
    for key in ("A", "alpha", "beta", "eta_star_m", "s_m"):
        assert set(fit["master_curve"][key]) == {"value", "ci_low", "ci_high"}
    assert set(fit["e_max_law"]) >= {"delta_e", "C", "p_ref_mpa"}
    assert {"value", "ci_low", "ci_high"} <= set(fit["e_min"])
    # The planted outlier, and only a handful of others at 4 robust sd, is flagged, named
    # in the JSON and first in the output.
    flagged = [o["run_id"] for o in fit["outliers"]]
    assert bad in flagged and len(flagged) <= 3
    assert fit["flag_counts"]["outlier"] == len(flagged)
    assert printed.splitlines()[0].startswith(f"{len(runs)} runs")
    assert f"outlier {bad}" in printed and "nan (n = 0)" not in printed
    # Z+ and Z- were drawn as steps in eta alone: their own collapse exponents say so.
    for key in ("collapse_exponent_Z_plus", "collapse_exponent_Z_minus"):
        entry = fit[key]
        assert abs(entry["value"]) < 0.1 and entry["ci_low"] <= 0 <= entry["ci_high"]
    assert fit["master_curve"]["n_points"] == fit["n_used"]


def test_fixed_gamma_is_spec_form_and_p_ref_does_not_matter(set_a):
    runs = set_a[0]
    one = scaling.analyse(runs, bootstrap=20, gamma=0.5)
    other = scaling.analyse(runs, bootstrap=20, gamma=0.5, p_ref_mpa=0.1)
    assert one.master.gamma == 0.5 and one.master.gamma_fixed
    # gamma = 1/2: the collapse variable is eta* itself, and the curve passes through the
    # pinned crossover (eta*_m, s_m) with A = 1/(2 s_m).
    t = one.table
    np.testing.assert_allclose(t["x"], t["eta_star"], rtol=1e-12)
    v = one.master.values
    assert v["A"] == pytest.approx(1 / (2 * v["s_m"]))
    s_at_m = 1 / (v["a"] * v["eta_star_m"] ** v["alpha"] + v["b"] * v["eta_star_m"] ** v["beta"])
    assert s_at_m == pytest.approx(v["s_m"], rel=1e-9)
    # The e_max curve does not depend on p_Delta; Delta_e trades off as the law says.
    p = np.geomspace(0.01, 1.0, 7)
    np.testing.assert_allclose(other.e_max_fit.e_max(p), one.e_max_fit.e_max(p), rtol=1e-6)
    assert other.e_max_fit.C == pytest.approx(one.e_max_fit.C, rel=1e-5)
    law = one.e_max_fit
    assert other.e_max_fit.delta_e == pytest.approx(
        law.delta_e / (1 + law.C * law.delta_e * math.log(0.1 / 0.01)), rel=1e-5)


def test_chunked_refits_equal_each_fit_alone(set_a):
    # Bootstrap rows are fitted in fixed-size compiled chunks; each must be the fit it
    # would be alone (a vmapped L-BFGS once ran for ever on some batches).
    runs = set_a[0]
    t = scaling.campaign_table(runs)
    data = scaling._data(t["sigma_c"], t["pressure"], t["sigma_e"], t["void_ratio"],
                         np.ones(len(runs)), 0.01)
    rng = np.random.default_rng(0)
    x0 = scaling._e_starts(data, 3, rng, None)
    weights = rng.multinomial(len(runs), np.full(len(runs), 1 / len(runs)), size=3) * 1.0
    fixed = np.zeros(len(scaling.E_NAMES), bool)
    together, _ = scaling._fit_rows("e", x0, weights, fixed, data, 400)
    alone = np.vstack([scaling._fit_rows("e", x0[k:k + 1], weights[k:k + 1], fixed, data,
                                         400)[0] for k in range(3)])
    np.testing.assert_allclose(together, alone, rtol=1e-9, atol=1e-12)


def test_replicate_weights():
    keys = ["a", "a", "b", "b", "b", "c"]
    y = np.array([1.0, 1.2, 2.0, 2.0, 2.3, 5.0])
    w = scaling.replicate_weights(keys, y)
    var_a, var_b = np.var(y[:2], ddof=1), np.var(y[2:5], ddof=1)
    pooled = (1 * var_a + 2 * var_b) / 3
    dof = scaling.REPLICATE_PRIOR_DOF
    expect_a = pooled / ((var_a + dof * pooled) / (1 + dof))
    expect_b = pooled / ((2 * var_b + dof * pooled) / (2 + dof))
    np.testing.assert_allclose(w, [expect_a] * 2 + [expect_b] * 3 + [1.0])
    assert w[2] < w[0]  # b, the noisier point, weighs less
    np.testing.assert_array_equal(scaling.replicate_weights(["a", "b", "c"], y[:3]), 1.0)


def test_robust_outliers():
    rng = np.random.default_rng(3)
    r = 0.01 * rng.standard_normal(300)
    r[[5, 17]] = [0.2, -0.15]
    flagged, z = scaling.robust_outliers(r, np.ones(300), 4.0)
    assert set(np.flatnonzero(flagged)) == {5, 17}
    assert z[5] == pytest.approx(20, rel=0.15)
    # A weight (1/variance) of 1/4 halves the scaled residual.
    w = np.ones(300)
    w[5] = 1 / 400
    assert not scaling.robust_outliers(r, w, 4.0)[0][5]


def test_measure_bulk_through_the_cli(tmp_path, capsys):
    truth = campaigns.TRUTHS["a"]
    runs = campaigns.runs_for(truth, np.random.default_rng(5), bulk=True)
    box = _fit_json(tmp_path, runs, "--bootstrap", "20")
    bulk = _fit_json(tmp_path, runs, "--bootstrap", "20", "--measure", "bulk")
    assert bulk["settings"]["measure"] == "bulk"
    # The bulk attributes are e - 0.1: the same curve 0.1 lower.
    assert bulk["e_min"]["value"] == pytest.approx(box["e_min"]["value"] - 0.1, abs=1e-6)
    assert bulk["collapse_exponent"]["value"] == pytest.approx(
        box["collapse_exponent"]["value"], abs=1e-6)
    for run in runs.values():
        del run["attrs"]["bulk_Z_minus"]
    path = tmp_path / "nobulk.h5"
    campaigns.write(path, runs)
    capsys.readouterr()
    for command in (["fit", str(path)], ["figures", str(path), "--out", str(tmp_path)]):
        assert cli.main([*command, "--measure", "bulk"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "'bulk_Z_minus'" in err


@FULL
@pytest.mark.parametrize("name", ["b", "c", "eta"])
def test_fit_command_recovers_every_parameter_set(name, tmp_path):
    truth = campaigns.TRUTHS[name]
    runs = campaigns.runs_for(truth, np.random.default_rng(2))
    _check_recovery(_fit_json(tmp_path, runs, "--bootstrap", "200", "--level", "0.99"), truth)


@FULL
def test_intervals_cover_the_truth_at_about_their_level():
    rng = np.random.default_rng(7)
    trials, hits = 20, {"alpha": 0, "beta": 0, "gamma": 0}
    for k in range(trials):
        truth = dict(alpha=rng.uniform(0.5, 1.0), beta=rng.uniform(1.5, 3.0),
                     x_m=10 ** rng.uniform(-2, -1), s_m=10 ** rng.uniform(-0.3, 0.3),
                     C=rng.uniform(0, 0.4), delta_e=rng.uniform(0.6, 0.9),
                     e_min=rng.uniform(0.5, 0.7), gamma=rng.choice([0.0, 0.5]))
        if truth["gamma"] == 0.0:
            truth["x_m"] *= 100  # the same place on the grid in eta as in eta*
        a = scaling.analyse(campaigns.runs_for(truth, rng), bootstrap=100, seed=k)
        for key in hits:
            lo, hi = a.master.ci[key]
            hits[key] += lo <= truth[key] <= hi
    # Nominal 90 %: 20 trials give 18 on average; 14 or fewer happens with probability
    # 1 % for a calibrated interval.
    assert min(hits.values()) >= 15, hits


def test_an_unbounded_z_step_position_is_inf_not_an_error():
    """A bootstrap resample can push the logistic step of Z past any x: x_0 overflows."""
    from jaxcompact.scaling import _uncentre_z

    out = _uncentre_z([1.0, 2.0, 3.0, 800.0, 0.5], 2.0)
    assert out["x_0"] == math.inf and out["gamma"] == 0.5
    assert _uncentre_z([1.0, 2.0, 3.0, 1.0, 0.5], 2.0)["x_0"] == pytest.approx(math.exp(2.0))


def test_fit_reads_several_files_as_one_set_of_runs(tmp_path, capsys):
    """The main grid and a family in files of their own: fitting both equals fitting one
    file holding every run, and a run held by both files counts once."""
    runs = campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(3))
    ids = sorted(runs)
    first = {rid: runs[rid] for rid in ids[: len(ids) // 2 + 5]}
    second = {rid: runs[rid] for rid in ids[len(ids) // 2:]}  # 5 runs in both
    paths = [tmp_path / "first.h5", tmp_path / "second.h5"]
    for path, part in zip(paths, (first, second), strict=True):
        campaigns.write(path, part)
    whole = _fit_json(tmp_path, runs, "--bootstrap", "20")
    out = tmp_path / "pieces.json"
    capsys.readouterr()
    assert cli.main(["fit", *map(str, paths), "--json", str(out), "--bootstrap", "20"]) == 0
    assert "5 run(s) are held by more than one file" in capsys.readouterr().err
    pieces = json.loads(out.read_text())
    assert pieces["n_runs"] == len(runs)
    assert pieces == whole


def test_the_damping_collapse_leaves_out_runs_stopped_by_the_cap():
    truth = campaigns.TRUTHS["a"]
    runs = campaigns.runs_for(truth, np.random.default_rng(4))
    family = campaigns.runs_for(truth, np.random.default_rng(5), pressure=[0.1],
                                sigma_e=[1e4])
    for k, (rid, run) in enumerate(sorted(family.items())):
        run["attrs"]["alpha_n"] = (0.125, 0.5)[k % 2]
        runs["damping-" + rid] = run
    stalled = dict(next(iter(family.values()))["attrs"], alpha_n=0.75, converged=False,
                   void_ratio=3.0, packing_fraction=0.25)
    base = scaling.analyse(runs, bootstrap=20).collapse
    with_stalled = {**runs, "damping-stalled": {"attrs": stalled}}
    key = "damping_void_ratio_vs_alpha_n_eta_star"
    assert scaling.analyse(with_stalled, bootstrap=20).collapse[key] == base[key]
    kept = scaling.analyse(with_stalled, bootstrap=20, include_unconverged=True).collapse
    assert kept[key]["n"] == base[key]["n"] + 1


def test_an_e_min_the_runs_do_not_pin_is_flagged_not_reported(tmp_path, capsys):
    # A campaign whose runs all stay loose (e > 0.5, e_r near its top): the joint model's
    # e_min is an extrapolation of the curve's form, here below zero, a negative void ratio.
    truth = dict(campaigns.TRUTHS["a"], e_min=-3.0, delta_e=4.3, C=0.0)
    runs = campaigns.runs_for(truth, np.random.default_rng(3), sigma_c=campaigns.SIGMA_C[7:])
    runs = {k: r for k, r in runs.items() if r["attrs"]["void_ratio"] > 0.5}
    fit = _fit_json(tmp_path, runs, "--bootstrap", "20")
    printed = capsys.readouterr().out
    e_min = fit["e_min"]
    assert e_min["determined"] is False and e_min["value"] is None
    assert e_min["fitted"] < 0 and "outside (0, e_max)" in e_min["not_determined"]
    assert "e_min       not determined by the data: the fit puts it at" in printed
    assert any(n.startswith("e_min: not determined by the data") for n in fit["notes"])


def test_an_e_min_no_run_comes_near_is_not_determined_even_inside_its_range():
    # Only the six highest sigma_c: every run is loose, and the fitted e_min (0.61, near
    # the truth 0.6 by luck of the curve's form) is pinned by no run at all.
    runs = campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(3),
                              sigma_c=campaigns.SIGMA_C[6:])
    out = scaling.analyse(runs, bootstrap=20).to_json()
    assert out["e_min"]["n"] == 0
    assert out["e_min"]["determined"] is False and out["e_min"]["value"] is None
    assert "no run lies near the dense plateau" in out["e_min"]["not_determined"]


def test_a_z_collapse_whose_step_lies_outside_the_runs_is_not_determined(tmp_path, capsys):
    # sigma_c >= 0.26 MPa: the runs see only the top of the Z steps (at eta = 0.5).
    runs = campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(3),
                              sigma_c=campaigns.SIGMA_C[5:])
    fit = _fit_json(tmp_path, runs, "--bootstrap", "20")
    printed = capsys.readouterr().out
    z = fit["collapse_exponent_Z_minus"]
    assert z["determined"] is False and "outside the runs' x range" in z["not_determined"]
    assert not z["x_range"][0] <= z["model"]["x_0"] <= z["x_range"][1]
    assert "collapse exponent of Z-  not determined by the data" in printed
    # The full grid sees the steps: the exponents are determined there.
    full = scaling.analyse(campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(3)),
                           bootstrap=20).to_json()
    assert full["collapse_exponent_Z_minus"]["determined"]
    assert full["collapse_exponent_Z_plus"]["determined"]


def test_physical_plateaus_pass_and_unphysical_ones_are_named():
    good = scaling.EmaxFit(0.42, 0.06, 0.01, 0.84, 0.0)  # the shipped CPU campaign's law
    pressures, e_i = campaigns.PRESSURE, np.full(5, 1.72)
    assert scaling.unphysical_plateaus(good, pressures, e_i, (0.82, 0.85)) == {}
    assert set(scaling.unphysical_plateaus(good, pressures, e_i, (-0.1, 0.85))) == {"e_min"}
    negative = scaling.EmaxFit(5.5, 0.0, 0.01, -4.265, 0.0)
    assert "-4.265" in scaling.unphysical_plateaus(negative, pressures, e_i)["e_min"]
    loose = scaling.EmaxFit(1.5, 0.0, 0.01, 0.84, 0.0)  # e_max = 2.34 > e_i
    assert set(scaling.unphysical_plateaus(loose, pressures, e_i)) == {"e_max"}
