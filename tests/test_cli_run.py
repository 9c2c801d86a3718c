"""`jaxcompact run` end to end: HDF5 layout, round trip, restart from a stored state."""

import os
import subprocess
import sys
import tomllib

import h5py
import numpy as np
import pytest

from jaxcompact.batch import Batch
from jaxcompact.cli import main
from jaxcompact.scene import Scene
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


def test_restart_continues_the_trajectory_of_a_straight_run(run_file, tmp_path):
    # Pressure walls, cohesion, particle and wall friction: springs, wall springs and wall
    # velocities must all come through the file.
    scene, _ = run_file
    keys = ["--set", "friction=0.3", "--set", "wall_friction=0.3", "--set",
            "wall_adhesion=true", "--set", "stop_ratio=0.0", "--set", "seed=5"]
    straight, first, second = (tmp_path / f"{name}.h5" for name in ("straight", "a", "b"))
    assert main(["run", str(scene), "--out", str(straight), "--set", "max_steps=2000",
                 *keys]) == 0
    assert main(["run", str(scene), "--out", str(first), "--set", "max_steps=1000",
                 *keys]) == 0
    assert main(["run", str(scene), "--out", str(second), "--set", "max_steps=1000",
                 "--set", f'initial_state="{first}"', *keys]) == 0
    a = next(iter(read_runs(first).values()))
    assert len(a["final"]["springs"]) > 10 and len(a["final"]["wall_springs"]) > 0
    assert np.any(a["final"]["wall_velocities_m_s"] != 0)
    end, restarted = (next(iter(read_runs(f).values())) for f in (straight, second))
    d = end["attrs"]["diameter_m"]
    # The straight run's box moved; the restart put its lo walls at 0 again.
    shift = np.asarray(end["final"]["positions"]) - np.asarray(restarted["final"]["positions"])
    assert np.max(np.abs(shift)) / d < 1e-6
    np.testing.assert_allclose(restarted["final"]["box_m"], end["final"]["box_m"],
                               rtol=0, atol=1e-6 * d)
    assert restarted["attrs"]["void_ratio"] == pytest.approx(end["attrs"]["void_ratio"],
                                                             rel=1e-9)
    # A campaign's batch continues it the same way.
    batched = []
    values = {**tomllib.loads(SCENE)["scene"], "friction": 0.3, "wall_friction": 0.3,
              "wall_adhesion": True, "stop_ratio": 0.0, "seed": 5, "max_steps": 1000,
              "initial_state": str(first)}
    Batch([Scene.from_dict(values)], 1, batched.append).run()
    np.testing.assert_allclose(batched[0].final["positions"], restarted["final"]["positions"],
                               rtol=0, atol=1e-9 * d)
    # Without the restart data (positions, velocities and spins only) the same check fails.
    bare, third = tmp_path / "bare.h5", tmp_path / "c.h5"
    with h5py.File(bare, "w") as fh:
        for key in ("positions", "velocities", "spins"):
            fh[key] = a["final"][key]
        fh.attrs["box_m"] = a["final"]["box_m"]
    assert main(["run", str(scene), "--out", str(third), "--set", "max_steps=1000",
                 "--set", f'initial_state="{bare}"', *keys]) == 0
    other = next(iter(read_runs(third).values()))
    apart = np.asarray(end["final"]["positions"]) - np.asarray(other["final"]["positions"])
    assert np.max(np.abs(apart)) / d > 1e-4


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


def test_profile_says_where_the_time_went(run_file, tmp_path, capsys):
    scene, _ = run_file
    assert main(["run", str(scene), "--out", str(tmp_path / "p.h5"), "--set", "friction=0.3",
                 "--profile"]) == 0
    text = capsys.readouterr().out.split("profile (wall-clock):\n", 1)[1]
    seconds = {line[:56].strip(): float(line[56:].split(" s")[0]) for line in text.splitlines()}
    phases = ["imports (Python, JAX, jaxcompact)",
              "set-up (packing or state file, lists, first forces)", "step loop",
              "final measures", "writing the run file"]
    assert all(seconds[p] >= 0 for p in phases)
    # The phases tile the run: they add up to the total, up to the printed rounding.
    assert sum(seconds[p] for p in phases) <= seconds["total"] + 0.03
    assert seconds["total"] - sum(seconds[p] for p in phases) < 0.5  # argument parsing only
    chunks = seconds["first chunk, 500 steps, with compilation"] + \
        seconds["later chunks, 1000 steps"]
    assert chunks == pytest.approx(seconds["step loop"], abs=0.05)
    assert 0 < seconds["outside the steady step loop (compilation included)"] <= \
        seconds["total"]


def test_compilation_cache_location_and_switch(tmp_path, monkeypatch):
    from jaxcompact.simulation import CACHE_VARIABLE, compilation_cache_dir

    monkeypatch.setenv(CACHE_VARIABLE, "0")
    assert compilation_cache_dir() is None
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "c"))
    assert compilation_cache_dir() == tmp_path / "c"
    monkeypatch.delenv(CACHE_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compilation_cache_dir() == tmp_path / "xdg" / "jaxcompact" / "xla"
    # In a fresh process the first compilation lands in the cache, unless switched off.
    code = ("from jaxcompact.simulation import _jax\n"
            "jax = _jax()\n"
            "print(jax.jit(lambda x: 2.0 * x + 1.0)(jax.numpy.arange(3.0)))\n")
    # Without the suite's own cache settings: the package's must make a tiny program land.
    env = {k: v for k, v in os.environ.items()
           if k != "JAX_COMPILATION_CACHE_DIR" and not k.startswith("JAX_PERSISTENT_CACHE_")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    subprocess.run([sys.executable, "-c", code], env={**env, CACHE_VARIABLE: "0"},
                   check=True, capture_output=True)
    assert not (tmp_path / "xdg").exists()
    subprocess.run([sys.executable, "-c", code], env={**env, CACHE_VARIABLE: str(tmp_path / "on")},
                   check=True, capture_output=True)
    assert any((tmp_path / "on").iterdir()), "nothing was cached"
