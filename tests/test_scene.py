"""Scene validation: every bad value fails with a message naming the key and the range."""

import math
import re
import subprocess
import sys

import numpy as np
import pytest

from jaxcompact.cli import main
from jaxcompact.scene import (
    InputError,
    Scene,
    SceneError,
    alpha_from_restitution,
    load_scene,
)

BAD = [
    ("n_particles", 0, ">= 1"),
    ("n_particles", 2.5, "integer"),
    ("sigma_c_mpa", -1.0, ">= 0"),
    ("sigma_c_mpa", "big", "number"),
    ("pressure_mpa", 0.0, "> 0"),
    ("sigma_e_mpa", -5.0, "> 0"),
    ("sigma_e_mpa", math.inf, "finite"),
    ("friction", -0.1, ">= 0"),
    ("alpha_n", 1.0, "[0, 1)"),
    ("restitution", 0.0, "(0, 1]"),
    ("restitution", 1.5, "(0, 1]"),
    ("kt_over_kn", 0.0, "> 0"),
    ("wall_mass_ratio", 0.0, "> 0"),
    ("initial_void_ratio", 0.5, "[1.2, 20]"),
    ("kinetic_pressure_mpa", -1e-4, ">= 0"),
    ("wall_adhesion", 1, "true or false"),
    ("diameter_m", 0.0, "> 0"),
    ("density_kg_m3", -2.0, "> 0"),
    ("walls", "open", '"pressure" or "fixed"'),
    ("initial_state", "/nonexistent/state.h5", "existing HDF5"),
    ("seed", -3, ">= 0"),
    ("dt_factor", 0.5, "(0, 0.2]"),
    ("dt_factor", 0.0, "(0, 0.2]"),
    ("stop_ratio", -1e-7, "[0, 1)"),
    ("max_steps", 0, ">= 1"),
    ("dtype", "float16", '"float32", "float64" or "mixed"'),
    ("skin", 0.0, "(0, 2]"),
    ("series_every", 0, ">= 1"),
    ("stop_rule", "never", '"energy" or "stationary"'),
    ("stationary_window", 0, ">= 1"),
    ("stationary_tol", 0.5, "(0, 0.1]"),
    ("stop_counts_rotation", "yes", "true or false"),
    ("colour", "red", "unknown key"),
]


@pytest.mark.parametrize("key, value, message", BAD)
def test_bad_value_is_rejected_with_its_key_and_range(key, value, message):
    with pytest.raises(SceneError) as err:
        Scene.from_dict({key: value})
    assert err.value.key == key
    assert f"'{key}'" in str(err.value) and message in str(err.value)


def test_alpha_and_restitution_together_are_rejected():
    with pytest.raises(SceneError, match="not both"):
        Scene.from_dict({"alpha_n": 0.2, "restitution": 0.5})


def test_defaults_and_units():
    scene = Scene.from_dict({})
    assert scene.alpha_n == pytest.approx(alpha_from_restitution(math.sqrt(0.2)))
    assert scene.alpha_n == pytest.approx(0.248, abs=1e-3)
    red = scene.reduced()
    assert red["fc"] == pytest.approx(scene.sigma_c_mpa / scene.sigma_e_mpa)
    assert red["pressure"] == pytest.approx(scene.pressure_mpa / scene.sigma_e_mpa)
    # p_k = rho phi_i v_k^2 in physical units
    v_k = red["speed"] * scene.velocity_unit_m_s
    phi = 1 / (1 + scene.initial_void_ratio)
    p_k = scene.density_kg_m3 * phi * v_k**2
    assert p_k == pytest.approx(scene.kinetic_pressure_mpa * 1e6, rel=1e-12)
    assert scene.eta_star == pytest.approx(scene.sigma_c_mpa / math.sqrt(
        scene.pressure_mpa * scene.sigma_e_mpa))


def test_soft_scene_is_warned_about():
    scene = Scene.from_dict({"sigma_c_mpa": 8000.0, "sigma_e_mpa": 1e4})
    assert any("range of validity" in w for w in scene.warnings())
    assert not Scene.from_dict({}).warnings()


def test_damping_past_its_measured_step_limit_is_warned_about():
    # The damping family's settings: 0.5 x 0.1 and 0.75 x 0.05 ran normally, 0.75 x 0.1 not.
    def warned(**keys):
        return any("damping may be unstable" in w for w in Scene.from_dict(keys).warnings())

    assert warned(alpha_n=0.75, dt_factor=0.1)
    assert warned(alpha_n=0.75, dt_factor=0.1, damping_velocity="implicit")
    assert not warned(alpha_n=0.5, dt_factor=0.1)
    assert not warned(alpha_n=0.75, dt_factor=0.05)
    assert not warned(alpha_n=0.75, dt_factor=0.1, damping_velocity="half_step")


def test_scene_file_and_overrides(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[scene]\nn_particles = 40\npressure_mpa = 0.5\n")
    scene = load_scene(path, {"seed": 3})
    assert (scene.n_particles, scene.pressure_mpa, scene.seed) == (40, 0.5, 3)
    path.write_text("[scene]\nn_particles = 40\n[grid]\nx = [1]\n")
    with pytest.raises(InputError, match=r"unknown table \[grid\]"):
        load_scene(path)
    path.write_text("seed = 1\n[scene]\nn_particles = 40\n")
    with pytest.raises(InputError, match="'seed' is outside \\[scene\\]"):
        load_scene(path)
    path.write_text("n_particles = \n")
    with pytest.raises(InputError, match="not valid TOML") as err:
        load_scene(path)
    assert err.value.source == f"scene file {path}"


@pytest.mark.parametrize("key, near", [
    ("sigma_c", "sigma_c_mpa"),
    ("presure_mpa", "pressure_mpa"),
    ("n_particle", "n_particles"),
])
def test_unknown_key_suggests_the_nearest(key, near):
    with pytest.raises(SceneError) as err:
        Scene.from_dict({key: 1.0})
    assert err.value.key == key
    assert str(err.value) == f"scene key '{key}': unknown key (did you mean '{near}'?)"


def test_unknown_key_without_a_near_one_points_to_the_list():
    with pytest.raises(SceneError) as err:
        Scene.from_dict({"colour": "red"})
    assert "did you mean" not in str(err.value)
    assert "'jaxcompact run --help' lists the scene keys" in str(err.value)
    assert len(str(err.value)) < 100


@pytest.mark.parametrize("setting, message", [
    ("pressure_mpa=-1", "'pressure_mpa': must be > 0"),
    ("walls=open", "'walls'"),
    ("nonsense", "--set: takes key=value, got 'nonsense'"),
    ("sigma_c=2", "scene key 'sigma_c': unknown key (did you mean 'sigma_c_mpa'?)"),
    ("dtype=7", "'dtype': must be a string"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, setting, message):
    scene = tmp_path / "s.toml"
    scene.write_text("n_particles = 40\n")
    out = tmp_path / "run.h5"
    code = main(["run", str(scene), "--out", str(out), "--set", setting])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_cli_rejects_bad_input_without_loading_jax(tmp_path):
    code = (
        "import sys\n"
        "from jaxcompact.cli import main\n"
        f"rc = main(['run', {str(tmp_path / 'missing.toml')!r}, '--out', 'o.h5'])\n"
        "print(rc, 'jax' in sys.modules, 'jax_md' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert "does not exist" in proc.stderr
    assert proc.stdout.split() == ["2", "False", "False"]


def _run_cli(capsys, *argv):
    code = main(list(argv))
    return code, capsys.readouterr().err


def test_cli_missing_scene_file_is_named_as_a_file(tmp_path, capsys):
    code, err = _run_cli(capsys, "run", str(tmp_path / "nope.toml"), "--out",
                         str(tmp_path / "o.h5"))
    assert code == 2
    assert err == f"jaxcompact: error: scene file {tmp_path / 'nope.toml'}: does not exist\n"
    assert not (tmp_path / "o.h5").exists()


def test_cli_bad_toml_is_named_as_a_file(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text("n_particles = 40\npressure_mpa = \n")
    code, err = _run_cli(capsys, "run", str(scene), "--out", str(tmp_path / "o.h5"))
    assert code == 2
    assert err.startswith(f"jaxcompact: error: scene file {scene}: not valid TOML: ")
    assert "line 2" in err and "scene key" not in err
    assert not (tmp_path / "o.h5").exists()


@pytest.mark.parametrize("out, message", [
    ("missing_dir/o.h5", "--out: directory {tmp}/missing_dir does not exist"),
    (".", "--out: {tmp} is a directory; give a file name such as {tmp}/run.h5"),
])
def test_cli_bad_out_is_named_as_an_option(tmp_path, capsys, out, message):
    scene = tmp_path / "s.toml"
    scene.write_text("n_particles = 40\n")
    target = tmp_path / out if out != "." else tmp_path
    before = sorted(tmp_path.iterdir())
    code, err = _run_cli(capsys, "run", str(scene), "--out", str(target))
    assert code == 2
    assert err == "jaxcompact: error: " + message.format(tmp=tmp_path) + "\n"
    assert sorted(tmp_path.iterdir()) == before


def test_cli_missing_campaign_file_is_named_as_a_file(tmp_path, capsys):
    code, err = _run_cli(capsys, "show", str(tmp_path / "none.h5"))
    assert code == 2
    assert err == f"jaxcompact: error: file {tmp_path / 'none.h5'}: does not exist\n"


@pytest.mark.parametrize("command", ["run", "sweep", "sensitivity", "show", "fit", "figures"])
def test_help_is_wrapped_and_shows_readable_defaults(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 100
    description = text.split("\n\n")[1]
    assert not description.startswith("positional"), "no description"
    assert "default None" not in text
    assert "0.00017543859649122808" not in text
    if command == "run":
        flat = " ".join(text.split())  # as read, whatever the wrapping
        assert "(default 0.2481, from restitution sqrt(0.2))" in flat
        assert "(default sqrt(0.2) = 0.4472)" in flat
        assert "(default p_0 = 0.01)" in flat
        assert "(default 2e-7)" in flat


def _readme_key_rows():
    """(names, separator, default cell) of each row of the scene-key table (docs/scenes.md,
    which the README links to)."""
    from pathlib import Path

    section = (Path(__file__).parents[1] / "docs" / "scenes.md").read_text()
    rows = []
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        names = re.findall(r"`([a-z0-9_]+)`", cells[0])
        separator = " / " if " / " in cells[0] else ", "
        rows.append((names, separator, cells[1]))
    return rows


def _readme_default(cell: str):
    if cell.startswith("= `"):
        return None  # "= `friction`": the default is another key's value
    if cell.startswith('"'):
        return cell.strip('"')
    if cell in ("true", "false"):
        return cell == "true"
    number = cell.replace(" ", "")
    if "/" in number:
        top, bottom = number.split("/")
        return float(top) / float(bottom)
    return float(number)


def test_readme_key_table_agrees_with_the_scene_keys():
    from jaxcompact.scene import KEYS

    rows = _readme_key_rows()
    listed = [name for names, _, _ in rows for name in names]
    assert sorted(listed) == sorted(KEYS), "docs/scenes.md and KEYS list different keys"
    assert len(listed) == len(set(listed)), "a key is listed twice"
    checked = 0
    for names, separator, cell in rows:
        if separator == " / ":
            continue  # alternatives (alpha_n / restitution): one default for the pair
        parts = cell.split(", ") if len(names) > 1 else [cell]
        assert len(parts) == len(names), (names, cell)
        for name, part in zip(names, parts, strict=True):
            want, got = KEYS[name][1], _readme_default(part)
            if isinstance(want, bool) or want is None or isinstance(want, str):
                assert got == want, (name, part, want)
            else:
                assert got == pytest.approx(want, rel=1e-3), (name, part, want)
            checked += 1
    assert checked >= len(KEYS) - 4
    # The CLI help is rendered from the same table: every key, with its default.
    from jaxcompact.cli import SCENE_HELP
    from jaxcompact.scene import key_help

    flat = " ".join(SCENE_HELP.split())
    for name in KEYS:
        assert f"{name} {' '.join(key_help(name).split())}" in flat, name


def test_a_single_sphere_needs_a_box_that_holds_it():
    from jaxcompact.simulation import initial_configuration

    lone = Scene.from_dict({"n_particles": 1})  # valid: a configuration may be given
    with pytest.raises(SceneError, match="0.962 d wide, too narrow for one sphere") as err:
        initial_configuration(lone)
    assert err.value.key == "initial_void_ratio"
    config = initial_configuration(Scene.from_dict({"n_particles": 1,
                                                    "initial_void_ratio": 3.0}))
    assert config["positions"].shape == (1, 3) and np.all(config["box"] > 1.0)
