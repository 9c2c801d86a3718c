"""Export a stored run's final configuration as VTK XML unstructured grids (.vtu).

Three files per run, so each can be styled on its own in ParaView or OVITO:
``particles.vtu`` (one vertex per sphere; glyph by ``diameter``), ``contacts.vtu`` (one line
per particle-particle contact, coloured by force) and ``walls.vtu`` (the six wall quads).
All coordinates are in the frame of the stored positions, whose origin is the lower walls'
corner, so the walls enclose the particles.  Files are binary and uncompressed: the most
widely readable flavour of .vtu.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .scene import InputError
from .store import read_runs

_CONFIG = ("positions", "velocities", "spins", "contacts")


def export_vtk(path: str | Path, out_dir: str | Path, run_id: str | None = None) -> list[Path]:
    """Write particles/contacts/walls .vtu files for runs in the store ``path``.

    With ``run_id``, that run goes into ``out_dir``.  Without it, a file holding one run is
    exported into ``out_dir``; a file holding several exports every run that has a
    configuration into ``out_dir/<run_id>/`` (runs without one are skipped).

    Returns the files written.  Raises ``KeyError`` for an unknown run id and ``ValueError``
    when the chosen run (or, exporting all, every run) was stored without a configuration.
    """
    runs = read_runs(path)
    out_dir = Path(out_dir)
    if run_id is not None:
        if run_id not in runs:
            ids = sorted(runs)
            more = f" (and {len(ids) - 5} more)" if len(ids) > 5 else ""
            raise KeyError(f"run {run_id!r} is not in {path}; available: "
                           f"{', '.join(ids[:5]) or 'none'}{more}")
        return _export_run(run_id, runs[run_id], out_dir)
    if len(runs) == 1:
        (rid, run), = runs.items()
        return _export_run(rid, run, out_dir)
    chosen = sorted(rid for rid, run in runs.items() if _has_configuration(run))
    if not chosen:
        raise ValueError(f"none of the {len(runs)} runs in {path} was stored with a "
                         "configuration; rerun the sweep with --configurations")
    files: list[Path] = []
    for rid in chosen:
        files += _export_run(rid, runs[rid], out_dir / rid)
    return files


def _meshio():
    try:  # meshio is the optional "vtk" extra: imported only by an export
        import meshio
    except ImportError:
        raise InputError("export", "needs the optional package meshio: pip install -e "
                                   "\".[vtk]\" (or pip install meshio)") from None
    return meshio


def _has_configuration(run: dict) -> bool:
    return all(key in run.get("final", {}) for key in _CONFIG)


def _export_run(rid: str, run: dict, out_dir: Path) -> list[Path]:
    meshio = _meshio()

    if not _has_configuration(run):
        raise ValueError(f"run {rid} was stored without a configuration (no final/positions); "
                         "rerun the sweep with --configurations to export it")
    final = run["final"]
    positions = np.asarray(final["positions"], np.float64)
    n = len(positions)
    contacts = np.asarray(final["contacts"], np.float64).reshape(-1, 4)
    pairs = contacts[:, :2].astype(np.int64)
    f_n, f_t = contacts[:, 2], contacts[:, 3]
    coordination = np.bincount(pairs.ravel(), minlength=n).astype(np.int32)
    diameter = np.full(n, float(run["attrs"]["diameter_m"]))

    out_dir.mkdir(parents=True, exist_ok=True)
    meshes = {
        "particles.vtu": meshio.Mesh(
            positions, [("vertex", np.arange(n).reshape(-1, 1))],
            point_data={"diameter": diameter,
                        "velocity": np.asarray(final["velocities"], np.float64),
                        "spin": np.asarray(final["spins"], np.float64),
                        "coordination": coordination}),
        "contacts.vtu": meshio.Mesh(
            positions, [("line", pairs)],
            point_data={"diameter": diameter},
            cell_data={"f_n": [f_n], "f_t": [f_t], "f_n_abs": [np.abs(f_n)],
                       "tensile": [(f_n < 0).astype(np.int32)]}),
        "walls.vtu": _walls_mesh(run),
    }
    files = []
    for name, mesh in meshes.items():
        target = out_dir / name
        meshio.write(target, mesh, file_format="vtu", binary=True, compression=None)
        files.append(target)
    return files


def _walls_mesh(run: dict):
    """Six quads, wall k = [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi][k], from the last wall row."""
    meshio = _meshio()

    final = run["final"]
    if "walls" in run.get("series", {}) and len(run["series"]["walls"]):
        walls = np.asarray(run["series"]["walls"][-1], np.float64)
        lo, hi = np.zeros(3), walls[3:] - walls[:3]  # shifted into the particles' frame
    else:
        lo, hi = np.zeros(3), np.asarray(final["box_m"], np.float64)
    points = []
    for k in range(6):
        a, b, c = k % 3, (k + 1) % 3, (k + 2) % 3
        for u, v in ((lo[b], lo[c]), (hi[b], lo[c]), (hi[b], hi[c]), (lo[b], hi[c])):
            p = np.empty(3)
            p[a], p[b], p[c] = (lo if k < 3 else hi)[a], u, v
            points.append(p)
    cell_data = {"wall": [np.arange(6, dtype=np.int32)]}
    if "wall_contact_forces_n" in final:
        cell_data["normal_force"] = [np.asarray(final["wall_contact_forces_n"], np.float64)]
    return meshio.Mesh(np.array(points), [("quad", np.arange(24).reshape(6, 4))],
                       cell_data=cell_data)
