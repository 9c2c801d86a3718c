"""VTK export: files written from a real short run read back equal to the store."""

from __future__ import annotations

import dataclasses

import h5py
import meshio
import numpy as np
import pytest

from jaxcompact.export import export_vtk
from jaxcompact.store import SCHEMA_VERSION, read_runs, run_id, save_results, write_run


@pytest.fixture(scope="module")
def result():
    from jaxcompact import load_scene
    from jaxcompact.simulation import Compaction

    # 3000 steps: long enough for the walls to close in and form contacts (300 form none).
    scene = load_scene("scenes/default.toml", {"n_particles": 50, "max_steps": 3000,
                                               "stop_ratio": 0.0, "dtype": "float64"})
    return Compaction(scene).run()


@pytest.fixture(scope="module")
def store(result, tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "run.h5"
    (rid,) = save_results(path, [result])
    return path, rid, read_runs(path)[rid]


def cells(mesh, kind):
    (block,) = mesh.cells
    assert block.type == kind
    return block.data


def test_particles_and_contacts_match_store(store, tmp_path):
    path, rid, run = store
    final = run["final"]
    files = export_vtk(path, tmp_path)
    assert sorted(f.name for f in files) == ["contacts.vtu", "particles.vtu", "walls.vtu"]
    assert all(f.parent == tmp_path and f.stat().st_size > 0 for f in files)

    particles = meshio.read(tmp_path / "particles.vtu")
    n = run["attrs"]["n_particles"]
    np.testing.assert_array_equal(particles.points, final["positions"])
    np.testing.assert_array_equal(cells(particles, "vertex").ravel(), np.arange(n))
    data = particles.point_data
    np.testing.assert_array_equal(data["diameter"], np.full(n, run["attrs"]["diameter_m"]))
    np.testing.assert_array_equal(data["velocity"], final["velocities"])
    np.testing.assert_array_equal(data["spin"], final["spins"])

    stored = final["contacts"]
    assert len(stored) > 0, "the run must have contacts for this test to mean anything"
    i, j = stored[:, 0].astype(int), stored[:, 1].astype(int)
    np.testing.assert_array_equal(data["coordination"],
                                  np.bincount(i, minlength=n) + np.bincount(j, minlength=n))
    assert data["coordination"].sum() == 2 * len(stored)

    contacts = meshio.read(tmp_path / "contacts.vtu")
    np.testing.assert_array_equal(contacts.points, final["positions"])
    np.testing.assert_array_equal(cells(contacts, "line"), np.column_stack([i, j]))
    cd = {k: v[0] for k, v in contacts.cell_data.items()}
    np.testing.assert_array_equal(cd["f_n"], stored[:, 2])
    np.testing.assert_array_equal(cd["f_t"], stored[:, 3])
    np.testing.assert_array_equal(cd["f_n_abs"], np.abs(stored[:, 2]))
    np.testing.assert_array_equal(cd["tensile"], (stored[:, 2] < 0).astype(int))
    assert np.issubdtype(cd["tensile"].dtype, np.integer)


def test_walls_match_final_wall_positions(store, tmp_path):
    path, rid, run = store
    export_vtk(path, tmp_path, run_id=rid)
    walls = meshio.read(tmp_path / "walls.vtu")
    quads = walls.points[cells(walls, "quad")]  # (6, 4, 3)
    final_walls = run["series"]["walls"][-1]
    origin = final_walls[:3]  # stored positions are relative to the lower walls
    lo, hi = final_walls[:3] - origin, final_walls[3:] - origin
    np.testing.assert_allclose(hi, run["final"]["box_m"], rtol=1e-12)
    for k in range(6):
        axis, plane = k % 3, (lo if k < 3 else hi)[k % 3]
        np.testing.assert_allclose(quads[k, :, axis], plane, atol=1e-15)
        for other in {0, 1, 2} - {axis}:  # the quad spans the whole face
            assert sorted(set(quads[k, :, other])) == sorted({lo[other], hi[other]})
    np.testing.assert_array_equal(walls.cell_data["wall"][0], np.arange(6))
    np.testing.assert_array_equal(walls.cell_data["normal_force"][0],
                                  run["final"]["wall_contact_forces_n"])
    # Every particle lies within the walls' box (same frame).
    assert np.all(run["final"]["positions"] > lo) and np.all(run["final"]["positions"] < hi)


def test_unknown_run_id(store, tmp_path):
    path, rid, _ = store
    with pytest.raises(KeyError, match=rid):
        export_vtk(path, tmp_path, run_id="run-nope")


def test_run_without_configuration(result, tmp_path):
    path = tmp_path / "bare.h5"
    (rid,) = save_results(path, [result], with_configuration=False)
    with pytest.raises(ValueError, match="--configurations"):
        export_vtk(path, tmp_path / "out")
    with pytest.raises(ValueError, match="without a configuration"):
        export_vtk(path, tmp_path / "out", run_id=rid)


def _write_store(path, results_and_flags):
    with h5py.File(path, "w") as fh:
        fh.attrs["schema_version"] = SCHEMA_VERSION
        runs = fh.create_group("runs")
        ids = []
        for res, with_config in results_and_flags:
            ids.append(run_id(res.scene))
            write_run(runs.create_group(ids[-1]), res, with_config)
    return ids


def test_all_runs_into_subfolders_skipping_bare(result, tmp_path):
    other = [dataclasses.replace(result, scene=result.scene.replace(seed=s)) for s in (7, 8)]
    path = tmp_path / "many.h5"
    with_cfg, also_cfg, bare = _write_store(
        path, [(result, True), (other[0], True), (other[1], False)])
    files = export_vtk(path, tmp_path / "out")
    assert {f.parent.name for f in files} == {with_cfg, also_cfg}
    assert len(files) == 6 and all(f.exists() for f in files)
    assert not (tmp_path / "out" / bare).exists()

    none_path = tmp_path / "none.h5"
    _write_store(none_path, [(r, False) for r in other])
    with pytest.raises(ValueError, match="--configurations"):
        export_vtk(none_path, tmp_path / "none")


def test_run_without_contacts_still_exports(result, tmp_path):
    final = dict(result.final, contacts=np.zeros((0, 4)))
    path = tmp_path / "empty.h5"
    save_results(path, [dataclasses.replace(result, final=final)])
    files = export_vtk(path, tmp_path)
    assert len(files) == 3
    particles = meshio.read(tmp_path / "particles.vtu")
    assert not particles.point_data["coordination"].any()


def test_export_without_meshio_names_the_extra(monkeypatch):
    import sys

    from jaxcompact import export
    from jaxcompact.scene import InputError

    monkeypatch.setitem(sys.modules, "meshio", None)  # import meshio now fails
    with pytest.raises(InputError) as err:
        export._meshio()
    assert str(err.value) == ('export: needs the optional package meshio: pip install -e '
                              '".[vtk]" (or pip install meshio)')
