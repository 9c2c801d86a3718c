"""HDF5 store: one group per run under /runs/<run_id>, written so a crash never corrupts it.

Schema (``schema_version`` = 1, root attribute), physical units::

    /runs/<run_id>            attrs: every scene key, and the final scalars
                              (void_ratio, packing_fraction, Z, Z_plus, Z_minus, beta_plus,
                              beta_minus, n_wall_contacts, steps, sim_time, converged,
                              status "done"|"failed", failure, ...)
      series/{step,time,void_ratio,Z,kinetic_energy,elastic_energy,walls}
      profile/{r_over_L,void_ratio}
      final/{positions,velocities,spins,contacts,box_m,wall_contact_forces_n,
             wall_applied_forces_n}   contacts: (k, 4) rows (i, j, f_n [N], |f_t| [N])

A file is written whole into a temporary sibling and renamed over the target, so a reader
(or a killed writer) only ever sees a complete file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1


def run_id(scene) -> str:
    """A stable name for a scene: the same scene always maps to the same group."""
    canonical = json.dumps(scene.to_dict(), sort_keys=True, default=str)
    return "run-" + hashlib.sha1(canonical.encode()).hexdigest()[:12]


def _attr(value: Any):
    if isinstance(value, bool | np.bool_):
        return np.bool_(value)
    if value is None:
        return ""
    return value


def write_run(group, result, with_configuration: bool = True) -> None:
    for key, value in result.scene.to_dict().items():
        group.attrs[key] = _attr(value)
    for key, value in result.scalars.items():
        group.attrs[key] = _attr(value)
    for name, data in (("series", result.series), ("profile", result.profile)):
        sub = group.create_group(name)
        for key, value in data.items():
            sub.create_dataset(key, data=np.asarray(value))
    final = group.create_group("final")
    for key, value in result.final.items():
        if with_configuration or key not in ("positions", "velocities", "spins", "contacts"):
            final.create_dataset(key, data=np.asarray(value), compression="gzip")


def save_results(path: str | Path, results, with_configuration: bool = True) -> list[str]:
    """Write results (a list of :class:`~jaxcompact.simulation.Result`) atomically."""
    import h5py

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    ids = []
    try:
        with h5py.File(tmp, "w") as fh:
            fh.attrs["schema_version"] = SCHEMA_VERSION
            runs = fh.create_group("runs")
            for result in results:
                rid = run_id(result.scene)
                write_run(runs.create_group(rid), result, with_configuration)
                ids.append(rid)
            fh.flush()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return ids


def read_runs(path: str | Path) -> dict[str, dict[str, Any]]:
    """Every run's attributes and datasets as plain numpy/python values."""
    import h5py

    out: dict[str, dict[str, Any]] = {}
    with h5py.File(path, "r") as fh:
        version = int(fh.attrs.get("schema_version", -1))
        if version != SCHEMA_VERSION:
            raise ValueError(f"{path}: schema_version {version}, expected {SCHEMA_VERSION}")
        for rid, group in fh["runs"].items():
            run: dict[str, Any] = {"attrs": {k: _plain(v) for k, v in group.attrs.items()}}
            for name in ("series", "profile", "final"):
                if name in group:
                    run[name] = {k: np.asarray(v) for k, v in group[name].items()}
            out[rid] = run
    return out


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode()
    return value
