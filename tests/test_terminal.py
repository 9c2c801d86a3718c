"""Help and tables fit the terminal: its width where known, 80 columns where not."""

from __future__ import annotations

import os

import numpy as np
import pytest

from jaxcompact.cli import main

from . import campaigns


@pytest.mark.parametrize("columns", [72, 80, 100])
@pytest.mark.parametrize("command", [None, "run", "sweep", "fit", "figures", "show"])
def test_help_fits_the_terminal(command, columns, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", str(columns))
    with pytest.raises(SystemExit):
        main([command, "--help"] if command else ["--help"])
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= columns


def test_help_is_80_columns_when_the_width_is_unknown(capsys, monkeypatch):
    import shutil

    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.setattr(shutil, "get_terminal_size",
                        lambda fallback=(80, 24): os.terminal_size(fallback))
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    lines = capsys.readouterr().out.splitlines()
    assert 70 < max(len(line) for line in lines) <= 80


def _families(tmp_path):
    """A campaign file with a main grid and damping, wall-mass and initial-void families."""
    rng = np.random.default_rng(0)
    runs = campaigns.runs_for(campaigns.TRUTHS["a"], rng, sigma_c=campaigns.SIGMA_C[:3],
                              sigma_e=campaigns.SIGMA_E[:2])
    for i, (key, value) in enumerate([("alpha_n", 0.5), ("wall_mass_ratio", 384.0),
                                      ("initial_void_ratio", 2.5)]):
        rid = sorted(runs)[i]
        runs[f"{rid}-{key}"] = {"attrs": {**runs[rid]["attrs"], key: value, "steps": 200000}}
    # Run ids as the store makes them: "run-" and 12 hex digits.
    runs = {f"run-{i:012x}": run for i, run in enumerate(runs.values())}
    path = tmp_path / "families.h5"
    campaigns.write(path, runs)
    return path


@pytest.mark.parametrize("columns", [80, 100])
def test_show_fits_the_terminal_and_says_what_it_left_out(tmp_path, columns, capsys,
                                                          monkeypatch):
    monkeypatch.setenv("COLUMNS", str(columns))
    assert main(["show", str(_families(tmp_path))]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= columns
    header = text.splitlines()[0].split()
    assert {"alpha_n", "m_w/m", "e_i", "sigma_c", "conv", "e", "Z"} <= set(header)
    flat = " ".join(text.split())
    assert "m_w/m: wall_mass_ratio" in flat and "e_i: initial_void_ratio" in flat
    if columns == 80:
        # every run is done, so the status column goes first (the footer counts them)
        assert "Not shown, to fit 80 columns: status, Z-" in flat
    assert main(["show", "--wide", str(_families(tmp_path))]) == 0
    assert "beta_minus" in capsys.readouterr().out
