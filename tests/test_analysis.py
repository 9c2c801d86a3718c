"""The campaign analysis (docs/analysis.md) on a real small campaign (sweeps/quick.toml)
and on synthetic tables: flagging, e_min, the e_max law's reference-pressure invariance,
collapse metrics, and the fit / figures / export commands."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxcompact import cli, scaling
from jaxcompact.store import read_runs


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    path = tmp_path_factory.mktemp("quick") / "quick.h5"
    assert cli.main(["sweep", "sweeps/quick.toml", "--out", str(path), "--batch", "8",
                     "--configurations"]) == 0
    return path


@pytest.fixture(scope="module")
def analysis(quick):
    return scaling.analyse(read_runs(quick), include_unconverged=True, bootstrap=50)


def _run(sigma_c, p, sigma_e=1e4, e=1.0, converged=True, status="done", alpha_n=0.25):
    return {"attrs": {"sigma_c_mpa": sigma_c, "pressure_mpa": p, "sigma_e_mpa": sigma_e,
                      "alpha_n": alpha_n, "wall_mass_ratio": 96.0, "initial_void_ratio": 1.72,
                      "n_particles": 100, "void_ratio": e, "packing_fraction": 1 / (1 + e),
                      "Z": 4.0, "Z_plus": 3.0, "Z_minus": 1.0, "beta_plus": 2.0,
                      "beta_minus": 3.0, "converged": converged, "status": status}}


def test_flagging_rules_and_families():
    runs = {"a": _run(0.002, 1.0, e=0.8), "b": _run(0.002, 0.1, e=0.82),
            "c": _run(1.0, 0.1, converged=False), "d": _run(600.0, 0.1, sigma_e=1e4),
            "e": _run(1.0, 0.1, status="failed"), "f": _run(1.0, 0.1, alpha_n=0.75),
            "g": _run(2.0, 0.1)}
    a = scaling.analyse(runs, bootstrap=20)
    flags = dict(zip(a.table["run_id"], a.table["flags"], strict=True))
    assert "not_converged" in flags["c"] and "deformable" in flags["d"]
    assert flags["e"].startswith("failed")
    assert dict(zip(a.table["run_id"], a.table["family"], strict=True))["f"] == "damping"
    # A flagged run stays in the table (never silently dropped) but not in the fits.
    assert len(a.table["run_id"]) == len(runs)
    assert not a.table["used"][list(a.table["run_id"]).index("c")]
    unconverged = scaling.analyse(runs, include_unconverged=True, bootstrap=20)
    assert "not_converged" not in dict(zip(unconverged.table["run_id"],
                                           unconverged.table["flags"], strict=True))["c"]
    # Five usable main runs are too few for the 8-parameter joint model: no fit, said so.
    assert a.e_min is None and a.master is None and a.e_max_fit is None
    assert any(n.startswith("joint model: 3 usable") for n in a.notes), a.notes


def test_collapse_metric_separates_good_and_bad_collapse():
    rng = np.random.default_rng(1)
    x = 10 ** rng.uniform(-4, 1, 60)
    assert scaling.collapse_metric(x, 0.3 * np.log(x) + 1)["value"] < 1e-10
    # y depends on x* = x sqrt(q) only; against x alone the q-scatter shows.
    q = 10 ** rng.uniform(-2, 2, 60)
    y = np.tanh(0.4 * np.log10(x * np.sqrt(q)) + 1) + 0.01 * rng.standard_normal(60)
    good = scaling.collapse_metric(x * np.sqrt(q), y)["value"]
    bad = scaling.collapse_metric(x, y)["value"]
    assert good < 0.1 and bad > 3 * good
    assert scaling.collapse_metric(x, rng.standard_normal(60))["value"] > 0.9


def test_quick_campaign_analysis(quick, analysis):
    t = analysis.table
    families = dict(zip(*np.unique(t["family"].astype(str), return_counts=True), strict=True))
    assert families == {"main": 18, "damping": 4, "wall_mass": 2, "initial_void": 2}
    # e_r is defined with the joint fit's e_min and e_max at each run's pressure; e_r
    # outside (0, 1) is an ordinary residual, not a reason to leave a run out.
    fit = analysis.e_max_fit
    assert fit is not None and fit.e_min == analysis.master.values["e_min"]
    e_r = (t["void_ratio"] - fit.e_min) / (fit.e_max(t["pressure"]) - fit.e_min)
    if analysis.undetermined:
        # 18 main runs of N = 100 need not pin the plateaus (the smoke test's e_min came out
        # negative): e_r, phi_r and s, relative to them, are then undefined, and noted.
        assert set(analysis.undetermined) <= {"e_min", "e_max"}
        assert np.all(np.isnan(t["e_r"])) and np.all(np.isnan(t["phi_r"]))
        assert any("not determined by the data" in note for note in analysis.notes)
    else:
        np.testing.assert_allclose(t["e_r"], e_r, rtol=1e-12)
    main_rows = t["family"] == "main"
    reasons = {r for f in t["flags"] for r in f.split(",") if r}
    assert reasons <= {"failed", "not_converged", "deformable", "outlier"}
    assert analysis.master.n_points == int(np.sum(main_rows & t["used"]))
    # The model's e at each run is e_min + (e_max(p) - e_min) e_r(x).
    x = scaling.collapse_variable(t["sigma_c"], t["pressure"], t["sigma_e"],
                                  analysis.master.gamma)
    model = fit.e_min + (fit.e_max(t["pressure"]) - fit.e_min) * scaling.master_curve_e_r(
        analysis.master.curve(), x)
    np.testing.assert_allclose(t["e_fit"], model, rtol=1e-12)
    rows = main_rows & t["used"]
    rms = np.sqrt(np.mean((t["void_ratio"][rows] - t["e_fit"][rows]) ** 2))
    assert rms == pytest.approx(math.sqrt(analysis.master.loss), rel=1e-6)


def test_e_max_law_invariant_to_reference_pressure(quick, analysis):
    other = scaling.analyse(read_runs(quick), p_ref_mpa=0.1, include_unconverged=True,
                            bootstrap=20)
    p = np.geomspace(0.01, 1.0, 7)
    np.testing.assert_allclose(other.e_max_fit.e_max(p), analysis.e_max_fit.e_max(p),
                               rtol=1e-6)
    assert other.e_max_fit.delta_e != pytest.approx(analysis.e_max_fit.delta_e, rel=1e-3)


def test_fit_command_json(quick, tmp_path, capsys):
    out = tmp_path / "fit.json"
    assert cli.main(["fit", str(quick), "--json", str(out), "--include-unconverged",
                     "--bootstrap", "50"]) == 0
    fit = json.loads(out.read_text())
    assert {"e_min", "e_max_law", "master_curve", "collapse", "collapse_exponent",
            "collapse_exponent_Z_plus", "collapse_exponent_Z_minus", "outliers"} <= set(fit)
    for key in ("collapse_exponent", "collapse_exponent_Z_plus", "collapse_exponent_Z_minus"):
        assert {"value", "ci_low", "ci_high"} <= set(fit[key])
    assert set(fit["e_max_law"]) >= {"delta_e", "C", "p_ref_mpa"}
    for key in ("A", "alpha", "beta", "eta_star_m", "s_m"):
        assert set(fit["master_curve"][key]) == {"value", "ci_low", "ci_high"}
    for key in ("delta_e", "C"):
        entry = fit["e_max_law"][key]
        assert entry["ci_low"] <= entry["ci_high"]
        # A percentile interval may miss the estimate on these few runs (it did on one
        # machine's quick campaign); then the fit must say so.
        if not entry["ci_low"] <= entry["value"] <= entry["ci_high"]:
            assert any(key in note and "excludes the estimate" in note
                       for note in fit["notes"]), fit["notes"]
    assert fit["collapse"]["void_ratio_vs_eta_star"]["n"] >= 5
    assert "damping_void_ratio_vs_alpha_n_eta_star" in fit["collapse"]
    printed = capsys.readouterr().out
    assert "e_min" in printed and "collapse" in printed
    assert cli.main(["fit", str(tmp_path / "missing.h5")]) == 2
    capsys.readouterr()
    assert cli.main(["fit", str(quick), "--bootstrap", "3"]) == 2
    err = capsys.readouterr().err
    assert "--bootstrap: must be >= 20" in err and "scene key" not in err


STEMS = {"series_e_Z", "e_vs_p", "e_vs_sigma_c_fixed_p", "e_vs_sigma_c_fixed_sigma_e",
         "e_vs_eta", "e_phi_vs_eta_star", "e_max_vs_p", "e_r_vs_eta_star", "s_vs_eta_star",
         "e_r_vs_x", "s_vs_x",
         "damping_collapse", "wall_mass_series", "initial_void_series", "profiles",
         "Z_pm_vs_eta", "e_r_vs_Zminus_over_Z", "force_pdf", "beta_vs_eta", "force_network"}


def test_figures_every_kind(quick, analysis, tmp_path):
    from jaxcompact.figures import make_figures

    files, notices = make_figures(read_runs(quick), analysis, tmp_path, ("png",))
    stems = STEMS
    if analysis.undetermined:
        # Plateaus the runs do not pin: the figures of e_r, phi_r and s are skipped, saying so.
        relative = {"e_r_vs_eta_star", "s_vs_eta_star", "e_r_vs_x", "s_vs_x",
                    "e_r_vs_Zminus_over_Z"}
        stems = STEMS - relative
        skipped = {n.split(":")[0] for n in notices if "not determined by the data" in n}
        assert skipped == relative, notices
    assert {f.stem for f in files} == stems, notices
    assert all(f.stat().st_size > 10_000 for f in files)


def test_figures_skip_missing_data_with_notice(quick, tmp_path, capsys):
    # Without configurations (as in a plain campaign) the force figures have no data.
    runs = read_runs(quick)
    for run in runs.values():
        for key in ("positions", "contacts"):
            run["final"].pop(key, None)
    from jaxcompact.figures import make_figures

    files, notices = make_figures(runs, scaling.analyse(runs, bootstrap=20), tmp_path,
                                  ("png",))
    skipped = {n.split(":")[0] for n in notices}
    assert {"force_pdf", "force_network"} <= skipped
    assert {f.stem for f in files} | skipped == STEMS
    assert cli.main(["figures", str(quick), "--out", str(tmp_path / "cli"),
                     "--formats", "png,pdf", "--bootstrap", "20"]) == 0
    assert "notice:" in capsys.readouterr().err
    assert (tmp_path / "cli" / "e_vs_eta.pdf").exists()
    assert cli.main(["figures", str(quick), "--out", str(tmp_path), "--formats", "gif"]) == 2


def test_export_command(quick, tmp_path):
    import meshio

    runs = read_runs(quick)
    rid = sorted(runs)[0]
    assert cli.main(["export", str(quick), "--run", rid, "--vtk", str(tmp_path)]) == 0
    mesh = meshio.read(tmp_path / "particles.vtu")
    np.testing.assert_array_equal(mesh.points, runs[rid]["final"]["positions"])
    assert cli.main(["export", str(quick), "--run", "run-nope", "--vtk", str(tmp_path)]) == 2


def test_master_slope_is_the_derivative_of_the_curve():
    values = {"a": 0.3, "b": 2.0, "alpha": 0.4, "beta": 1.5}
    x, h = np.geomspace(1e-4, 10, 9), 1e-5
    e_r = scaling.master_curve_e_r
    # eta* ~ sigma_e^-1/2: d/d ln sigma_e = -1/2 d/d ln eta*; x = eta (p/sigma_e)^gamma
    # gives -gamma d/d ln x.
    for gamma, vals in ((0.5, values), (0.2, {**values, "gamma": 0.2})):
        numeric = -gamma * 0.7 * (e_r(vals, x * np.exp(h)) - e_r(vals, x * np.exp(-h))) / (2 * h)
        np.testing.assert_allclose(scaling.master_slope_sigma_e(vals, 0.7, x), numeric,
                                   rtol=1e-7)


def test_sigma_e_slopes_are_neighbour_differences():
    grid = [500.0, 2236.0, 1e4, 44720.0, 2e5]
    runs = {}
    for k, se in enumerate(grid):
        for sc in (0.01, 1.0):
            if (k, sc) != (2, 1.0):  # a gap: 2236 and 44720 are not neighbours
                runs[f"r{k}{sc}"] = _run(sc, 0.1, sigma_e=se,
                                         e=1.2 - 0.03 * math.log(se) + sc)
    slopes = scaling.sigma_e_slopes(scaling.analyse(runs, bootstrap=20))
    assert len(slopes["fd_slope"]) == 4 + 2
    np.testing.assert_allclose(slopes["fd_slope"], -0.03, rtol=1e-12)
    mids = np.sqrt(np.multiply(grid[:-1], grid[1:]))
    np.testing.assert_allclose(np.unique(slopes["sigma_e"]), mids, rtol=1e-12)
    np.testing.assert_allclose(slopes["eta_star"],
                               slopes["sigma_c"] / np.sqrt(0.1 * slopes["sigma_e"]))


def test_merged_master_curve_reports_one_law():
    # e_min, ln Delta_e, C, ln a, ln b, alpha, v, gamma: beta = alpha + e^-40.
    params = np.array([0.6, math.log(0.7), 0.0, math.log(3.0), math.log(1.0), 0.8, -40.0, 0.5])
    values = scaling._uncentre(params, 0.0)
    assert all(math.isnan(values[k]) for k in scaling.MASTER_KEYS)
    fit = scaling.MasterFit(params, values, dict.fromkeys(values, (math.nan, math.nan)),
                            0.1, 0.9, np.zeros(3), 0.0, 3)
    law = fit.to_json()["single_power_law"]
    assert law["exponent"] == 0.8 and law["amplitude"] == pytest.approx(4.0)
    assert fit.merged and fit.curve() == {"a": law["amplitude"], "b": 0.0, "alpha": 0.8,
                                          "beta": 0.8, "gamma": 0.5}
    # The one law is the optimum's own two laws summed: slopes drawn from either agree.
    x = np.geomspace(1e-4, 1.0, 7)
    optimum = {"a": 3.0, "b": 1.0, "alpha": 0.8, "beta": 0.8 + math.exp(-40.0)}
    np.testing.assert_allclose(scaling.master_slope_sigma_e(fit.curve(), 0.5, x),
                               scaling.master_slope_sigma_e(optimum, 0.5, x), rtol=1e-12)


def test_fit_output_leads_with_flags_and_suggests_unconverged(tmp_path, capsys):
    from . import campaigns

    runs = campaigns.runs_for(campaigns.TRUTHS["a"], np.random.default_rng(4),
                              sigma_c=campaigns.SIGMA_C[::3], sigma_e=campaigns.SIGMA_E[::2])
    for run in list(runs.values())[::2]:
        run["attrs"]["converged"] = False
    path = tmp_path / "c.h5"
    campaigns.write(path, runs)
    assert cli.main(["fit", str(path), "--bootstrap", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{len(runs)} runs") and "not_converged 30" in lines[0]
    assert "--include-unconverged" in lines[1]
    assert not any("nan" in line for line in lines)
