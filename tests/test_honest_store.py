"""What a store holds can be trusted: failed runs have no results, every run says what
made it, nothing is overwritten or mixed without a word, and hard scenes are refused with
their physical reason.  None of these tests steps a simulation."""

import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from jaxcompact.cli import main
from jaxcompact.scene import InputError, Scene
from jaxcompact.store import (
    PROVENANCE_KEYS,
    CampaignStore,
    describe_copies,
    first_copies,
    merge_campaigns,
    provenance,
    read_runs,
    run_id,
)

from .campaigns import write

BASE = {"n_particles": 10, "seed": 1, "max_steps": 100}


def _result(seed: int, e: float = 1.0, status: str = "done", **keys):
    from jaxcompact.simulation import Result

    scene = Scene.from_dict({**BASE, "seed": seed, **keys})
    scalars = {"void_ratio": e, "Z": 4.0, "status": status, "failure": "", "steps": 3,
               "converged": True}
    return Result(scene, scalars, {"step": np.arange(3)},
                  {"r_over_L": np.ones(2), "void_ratio": np.ones(2)},
                  {"positions": np.zeros((10, 3)), "box_m": np.ones(3)})


def _store(path, results, campaign="c"):
    with CampaignStore(path, {"campaign": campaign}) as store:
        for result in results:
            store.add(result)


def test_a_failed_run_read_from_an_old_file_has_no_result_values(tmp_path):
    # Files written before the rule hold the failed run's last state as if it were a result.
    path = tmp_path / "old.h5"
    write(path, {"run-a": {"attrs": {"status": "failed", "failure": "at step 62 ...",
                                     "void_ratio": 0.84, "Z": 5.7, "steps": 62}},
                 "run-b": {"attrs": {"status": "done", "void_ratio": 1.2, "Z": 4.1}}})
    runs = read_runs(path)
    assert np.isnan(runs["run-a"]["attrs"]["void_ratio"]) and np.isnan(runs["run-a"]["attrs"]["Z"])
    assert runs["run-a"]["attrs"]["steps"] == 62  # what happened is kept
    assert runs["run-b"]["attrs"]["void_ratio"] == 1.2


def test_every_run_records_the_code_that_made_it(tmp_path):
    path = tmp_path / "c.h5"
    _store(path, [_result(1)])
    attrs = next(iter(read_runs(path).values()))["attrs"]
    for key in PROVENANCE_KEYS:
        assert key in attrs
    assert attrs["jax_version"] and attrs["jax_md_version"] and attrs["jaxcompact_version"]
    root = Path(__file__).resolve().parent.parent
    if (root / ".git").exists():
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"],
                              capture_output=True, text=True).stdout.strip()
        assert attrs["git_commit"].split("+")[0] == head
    assert provenance()["git_commit"] == attrs["git_commit"]


def test_show_says_which_runs_lack_provenance(tmp_path, capsys):
    path = tmp_path / "old.h5"
    write(path, {"run-a": {"attrs": {"status": "done", "void_ratio": 1.2, "Z": 4.1,
                                     "sigma_c_mpa": 1.0, "pressure_mpa": 0.1,
                                     "sigma_e_mpa": 1e4, "n_particles": 10}}})
    assert main(["show", str(path)]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 runs were written before runs recorded the code" in " ".join(out.split())


def test_copies_of_one_run_in_two_files_are_named_with_the_copy_used(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _store(a, [_result(1, e=1.8253), _result(2)])
    _store(b, [_result(1, e=1.8439), _result(2)])
    runs, left_out = first_copies(read_runs(p) for p in (a, b))
    rid = run_id(_result(1).scene)
    assert runs[rid]["attrs"]["void_ratio"] == 1.8253
    assert len(left_out) == 2
    lines = describe_copies(left_out)
    assert "1 of them differ" in lines[0]
    assert rid in lines[1] and "1.8253" in lines[1] and "1.8439" in lines[1]
    assert f"in {a} (used" in lines[1]


def test_merge_says_which_copy_it_kept(tmp_path, capsys):
    a, b, out = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "out.h5"
    _store(a, [_result(1, e=1.5)])
    _store(b, [_result(1, e=1.6), _result(2)])
    added, left_out = merge_campaigns(out, [a, b])
    assert added == 2 and len(left_out) == 1
    assert left_out[0]["differ"]["void_ratio"] == (1.5, 1.6)
    assert main(["merge", str(tmp_path / "out2.h5"), str(a), str(b)]) == 0
    assert "1.5" in capsys.readouterr().err


SCENE = "[scene]\nn_particles = 10\nmax_steps = 10\n"


def test_run_refuses_to_replace_a_file_without_overwrite(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    out = tmp_path / "run.h5"
    out.write_bytes(b"precious")
    assert main(["run", str(scene), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"


def test_a_scene_past_the_model_is_refused_with_its_reason(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE + "sigma_c_mpa = 400.0\nsigma_e_mpa = 500.0\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "r.h5")]) == 2
    err = capsys.readouterr().err
    assert "refused" in err and "0.8 d" in err and "half a diameter" in err
    assert not (tmp_path / "r.h5").exists()
    assert Scene.from_dict({**BASE, "sigma_c_mpa": 118.0, "sigma_e_mpa": 500.0}).refusal() == ""


def test_a_sweep_stores_refused_points_as_failed_without_stepping(tmp_path):
    from jaxcompact.sweep import load_sweep, run_campaign

    sweep = tmp_path / "hard.toml"
    sweep.write_text(SCENE + "sigma_e_mpa = 500.0\n[grid]\nsigma_c_mpa = [250.0, 400.0]\n")
    out = tmp_path / "hard.h5"
    summary = run_campaign(load_sweep(sweep), out, executor="local", batch=1)
    assert summary["stored"] == 2
    for run in read_runs(out).values():
        a = run["attrs"]
        assert a["status"] == "failed" and a["stop_reason"] == "refused" and a["steps"] == 0
        assert a["failure"].startswith("refused before the first step")
        assert np.isnan(a["void_ratio"]) and not a["converged"]


def test_a_sweep_refuses_a_file_of_another_campaign_unless_told(tmp_path, capsys):
    from jaxcompact.sweep import Campaign, campaign_attrs

    out = tmp_path / "c.h5"
    _store(out, [_result(1)], campaign="first")
    other = tmp_path / "second.toml"
    other.write_text(SCENE)
    assert main(["sweep", str(other), "--out", str(out)]) == 2
    assert "holds the campaign 'first'" in capsys.readouterr().err
    # The campaign of the same name resumes; --append keeps both records.
    assert campaign_attrs(Campaign("first", "x", []), out, False)["campaign"] == "first"
    attrs = campaign_attrs(Campaign("second", "text2", []), out, True)
    assert attrs["campaign"] == "first" and "text2" in attrs["added_campaigns"]


def test_an_empty_sweep_file_is_refused(tmp_path):
    from jaxcompact.sweep import load_sweep

    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing here\n")
    with pytest.raises(InputError, match="nothing to run"):
        load_sweep(empty)
    assert main(["sweep", str(empty), "--out", str(tmp_path / "e.h5")]) == 2
    assert not (tmp_path / "e.h5").exists()


def test_files_that_are_not_campaigns_are_refused_in_words(tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        read_runs(Path("."))
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as fh:
        fh["x"] = 1
    with pytest.raises(InputError, match="not a jaxcompact run or campaign file"):
        read_runs(foreign)
    newer = tmp_path / "newer.h5"
    with h5py.File(newer, "w") as fh:
        fh.attrs["schema_version"] = 7
        fh.create_group("runs")
    with pytest.raises(InputError, match="layout version 7"):
        read_runs(newer)


def test_show_fits_80_columns_and_keeps_the_converged_column(tmp_path, capsys, monkeypatch):
    # A family whose runs differ in several settings (the damping file's kind).
    runs = {}
    for k, (alpha, dt, window, cap) in enumerate([(0.05, 0.1, 10000, 200000),
                                                 (0.75, 0.05, 20000, 400000)]):
        runs[f"run-{k:012d}"] = {"attrs": {
            "sigma_c_mpa": 0.002, "pressure_mpa": 0.1, "sigma_e_mpa": 1e4, "n_particles": 500,
            "alpha_n": alpha, "dt_factor": dt, "stationary_window": window, "max_steps": cap,
            "status": "done", "converged": k == 0, "steps": 12345, "void_ratio": 0.85,
            "Z": 3.7, "Z_plus": 3.0, "Z_minus": 0.7}}
    path = tmp_path / "family.h5"
    write(path, runs)
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["show", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert max(len(line) for line in lines) <= 80
    assert "conv" in lines[0].split() and "alpha_n" in lines[0].split()
