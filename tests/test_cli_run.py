"""`jaxcompact run` end to end: HDF5 layout, round trip, restart from a stored state."""

import h5py
import numpy as np
import pytest

from jaxcompact.cli import main
from jaxcompact.store import SCHEMA_VERSION, read_runs

SCENE = """
[scene]
n_particles = 40
sigma_c_mpa = 1.0
pressure_mpa = 0.5
sigma_e_mpa = 1.0e3
seed = 4
max_steps = 1500
series_every = 500
"""


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    scene = tmp / "scene.toml"
    scene.write_text(SCENE)
    out = tmp / "run.h5"
    assert main(["run", str(scene), "--out", str(out), "--set", "friction=0.3"]) == 0
    return scene, out


def test_file_layout_matches_the_schema(run_file):
    _, out = run_file
    with h5py.File(out, "r") as fh:
        assert fh.attrs["schema_version"] == SCHEMA_VERSION
        (group,) = fh["runs"].values()
        for key in ("void_ratio", "packing_fraction", "Z", "Z_plus", "Z_minus", "beta_plus",
                    "beta_minus", "n_wall_contacts", "steps", "sim_time", "converged",
                    "status", "failure", "sigma_c_mpa", "friction", "walls", "dtype"):
            assert key in group.attrs, key
        assert group.attrs["friction"] == pytest.approx(0.3)
        for name in ("series/time", "series/void_ratio", "series/Z", "series/kinetic_energy",
                     "series/elastic_energy", "profile/r_over_L", "profile/void_ratio",
                     "final/positions", "final/velocities", "final/spins", "final/contacts"):
            assert name in group, name
        assert group["final/positions"].shape == (40, 3)
        assert group["series/time"].shape == (4,)  # steps 0, 500, 1000, 1500
        contacts = group["final/contacts"][()]
        assert contacts.shape[1] == 4 and len(contacts) == round(group.attrs["Z"] * 20)


def test_show_prints_the_runs(run_file, capsys):
    _, out = run_file
    assert main(["show", str(out)]) == 0
    text = capsys.readouterr().out
    header, row = text.splitlines()[:2]
    assert header.split() == ["run_id", "sigma_c", "p", "sigma_e", "status", "conv", "steps",
                              "e", "Z", "Z+", "Z-"]
    assert row.split()[:4] == [next(iter(read_runs(out))), "1", "0.5", "1000"]
    assert "N = 40;" in text
    assert max(len(line) for line in text.splitlines()) <= 100
    assert main(["show", "--wide", str(out)]) == 0
    wide = capsys.readouterr().out
    assert {"seed", "stop_reason", "beta_plus", "beta_minus"} <= set(wide.split())


def test_restart_from_a_stored_state_continues_the_same_system(run_file, tmp_path):
    scene, out = run_file
    run = next(iter(read_runs(out).values()))
    state = tmp_path / "state.h5"
    with h5py.File(state, "w") as fh:
        fh["positions"] = run["final"]["positions"]
        fh["velocities"] = run["final"]["velocities"]
        fh["spins"] = run["final"]["spins"]
        fh.attrs["box_m"] = run["final"]["box_m"]
    again = tmp_path / "again.h5"
    assert main(["run", str(scene), "--out", str(again), "--set", f'initial_state="{state}"',
                 "--set", "max_steps=1"]) == 0
    rerun = next(iter(read_runs(again).values()))
    # one step later the box and packing are where the first run left them
    assert rerun["attrs"]["void_ratio"] == pytest.approx(run["attrs"]["void_ratio"], rel=1e-3)
    assert np.allclose(rerun["final"]["positions"], run["final"]["positions"], atol=1e-3 * 1e-4)


def test_bad_initial_state_is_rejected(tmp_path, capsys):
    state = tmp_path / "bad.h5"
    with h5py.File(state, "w") as fh:
        fh["positions"] = np.zeros((3, 3))
        fh["velocities"] = np.zeros((3, 3))
        fh.attrs["box_m"] = [1e-3, 1e-3, 1e-3]
    scene = tmp_path / "s.toml"
    scene.write_text(f'n_particles = 40\ninitial_state = "{state}"\n')
    assert main(["run", str(scene), "--out", str(tmp_path / "o.h5")]) == 2
    assert "expected (40, 3)" in capsys.readouterr().err
