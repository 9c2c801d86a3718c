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
      final/{forces_n,torques_nm,wall_velocities_m_s[,springs][,wall_springs]}  what a
             restart needs to continue the same trajectory (see CONFIGURATION)

A file is written whole into a temporary sibling and renamed over the target, so a reader
(or a killed writer) only ever sees a complete file.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import shutil
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from . import __version__
from .scene import InputError

SCHEMA_VERSION = 1


#: Scene keys added after campaigns were stored, at the value every earlier run had: a
#: scene at that value keeps the name it had before the key existed, so old campaign files
#: resume and merge with new code.
LATER_KEYS = {"normal_clamp": False, "contact_timing": "step"}


def run_id(scene) -> str:
    """A stable name for a scene: the same scene always maps to the same group."""
    values = {k: v for k, v in scene.to_dict().items()
              if not (k in LATER_KEYS and v == LATER_KEYS[k])}
    canonical = json.dumps(values, sort_keys=True, default=str)
    return "run-" + hashlib.sha1(canonical.encode()).hexdigest()[:12]


#: The result values of a run: a failed run has none, so they are stored (and, for files
#: written before this rule, read) as NaN, and nothing downstream can take a failed run's
#: last state for a result.
RESULT_KEYS = ("void_ratio", "packing_fraction", "Z", "Z_plus", "Z_minus", "beta_plus",
               "beta_minus", "n_wall_contacts", "void_ratio_window_mean",
               "void_ratio_window_spread", "bulk_void_ratio", "bulk_packing_fraction",
               "bulk_Z", "bulk_Z_plus", "bulk_Z_minus", "bulk_beta_plus", "bulk_beta_minus")

#: What made a run, written with every run: the package's version and git commit (empty
#: outside a git checkout; "+dirty" when the package's files differ from that commit) and
#: the versions of the libraries that compute it.
PROVENANCE_KEYS = ("jaxcompact_version", "git_commit", "jax_version", "jaxlib_version",
                   "jax_md_version")


@functools.cache
def provenance() -> dict[str, str]:
    """The code that makes runs in this process (see :data:`PROVENANCE_KEYS`)."""
    def version(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return ""

    return {"jaxcompact_version": __version__, "git_commit": _git_commit(),
            "jax_version": version("jax"), "jaxlib_version": version("jaxlib"),
            "jax_md_version": version("jax-md")}


def _git_commit() -> str:
    package = Path(__file__).resolve().parent
    if not (package.parent / ".git").exists():
        return ""  # an installed copy, not a checkout: its version says what it is
    try:
        head = subprocess.run(["git", "-C", str(package.parent), "rev-parse", "HEAD"],
                              capture_output=True, text=True, timeout=10, check=True)
        changed = subprocess.run(["git", "-C", str(package.parent), "status", "--porcelain",
                                  "--untracked-files=no", "--", package.name],
                                 capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return ""
    return head.stdout.strip() + ("+dirty" if changed.stdout.strip() else "")


def failed_values(attrs: dict[str, Any]) -> dict[str, Any]:
    """``attrs`` of a run with every result value NaN when the run failed."""
    if attrs.get("status") != "failed":
        return attrs
    return {**attrs, **{k: float("nan") for k in RESULT_KEYS if k in attrs}}


def _attr(value: Any):
    if isinstance(value, bool | np.bool_):
        return np.bool_(value)
    if value is None:
        return ""
    return value


#: final/ datasets stored only with the configuration: the state a restart continues from
#: (springs: (k, 5) rows (i, j, spring vector [m]) of every neighbour slot holding one, each
#: pair from both sides; wall_springs: (k, 5) rows (i, axis, spring [m])).
CONFIGURATION = ("positions", "velocities", "spins", "contacts", "forces_n", "torques_nm",
                 "wall_velocities_m_s", "springs", "wall_springs")


def write_run(group, result, with_configuration: bool = True) -> None:
    for key, value in result.scene.to_dict().items():
        group.attrs[key] = _attr(value)
    for key, value in result.scalars.items():
        group.attrs[key] = _attr(value)
    for key, value in provenance().items():
        group.attrs.setdefault(key, value)
    for name, data in (("series", result.series), ("profile", result.profile)):
        sub = group.create_group(name)
        for key, value in data.items():
            sub.create_dataset(key, data=np.asarray(value))
    final = group.create_group("final")
    for key, value in result.final.items():
        if with_configuration or key not in CONFIGURATION:
            final.create_dataset(key, data=np.asarray(value), compression="gzip")


def save_results(path: str | Path, results, with_configuration: bool = True) -> list[str]:
    """Write results (a list of :class:`~jaxcompact.simulation.Result`) atomically."""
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
    """Every run's attributes and datasets as plain numpy/python values (a campaign's
    not yet merged parts included)."""
    path = Path(path)
    if path.is_dir() or not path.name:
        raise InputError(f"file {path}", "is a folder; give a run or campaign file (.h5)")
    files = [path]
    parts = path.with_name(path.name + ".parts")
    if parts.exists():
        files += sorted(parts.glob("*.h5"))
    elif not path.is_file():
        raise InputError(f"file {path}", "does not exist" if not path.exists()
                         else "is not a file")
    if not path.exists() and len(files) > 1:
        files = files[1:]
    out: dict[str, dict[str, Any]] = {}
    for name in files:
        try:
            fh = h5py.File(name, "r")
        except OSError as err:
            raise InputError(f"file {name}", f"is not a readable HDF5 file ({err})") from None
        with fh:
            _check_schema(fh, name)
            for rid, group in fh["runs"].items():
                attrs = failed_values({k: _plain(v) for k, v in group.attrs.items()})
                run: dict[str, Any] = {"attrs": attrs, "file": str(name)}
                for sub in ("series", "profile", "final"):
                    if sub in group:
                        run[sub] = {k: np.asarray(v) for k, v in group[sub].items()}
                out.setdefault(rid, run)
    return out


def _check_schema(fh, name) -> None:
    """A file jaxcompact did not write, or wrote in another layout, is refused in words."""
    if "schema_version" not in fh.attrs or "runs" not in fh:
        raise InputError(f"file {name}", "is an HDF5 file but not a jaxcompact run or "
                         "campaign file (no schema_version and runs group)")
    version = int(fh.attrs["schema_version"])
    if version != SCHEMA_VERSION:
        raise InputError(f"file {name}", f"was written in layout version {version}; this "
                         f"jaxcompact reads version {SCHEMA_VERSION}")


def first_copies(files) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """The runs of several files read with :func:`read_runs`, each run id once: a run id
    names one scene, and the first file's copy is kept (the files' order is the user's).
    Also returns one record per copy left out: the run id, the file used and the file
    left out, the result values in which the two copies differ, and each copy's commit,
    so that a caller can say which copy it used and why."""
    runs: dict[str, dict[str, Any]] = {}
    left_out: list[dict[str, Any]] = []
    for held in files:
        for rid, run in held.items():
            if rid not in runs:
                runs[rid] = run
                continue
            kept = runs[rid]
            left_out.append(_copies(rid, kept.get("file", ""), kept["attrs"],
                                    run.get("file", ""), run["attrs"]))
    return runs, left_out


def _copies(rid: str, used, kept: dict, other_file, other: dict) -> dict[str, Any]:
    """The record of a run id held twice: the files, the result values in which the two
    copies differ, and each copy's commit."""
    return {"run_id": rid, "used": str(used), "left_out": str(other_file),
            "differ": {k: (kept.get(k), other.get(k)) for k in RESULT_KEYS
                       if not _same(kept.get(k), other.get(k))},
            "commits": (kept.get("git_commit", "unrecorded"),
                        other.get("git_commit", "unrecorded"))}


def describe_copies(left_out: list[dict[str, Any]], most: int = 5) -> list[str]:
    """Lines that say, for copies of one run id in several files, which copy was used and
    why, and where the copies disagree (the same scene run by different code)."""
    if not left_out:
        return []
    differing = [c for c in left_out if c["differ"]]
    lines = [f"{len(left_out)} run(s) are held by more than one file; the copy in the file "
             "given first is used (a run id names one scene)"
             + (f"; {len(differing)} of them differ between the files:" if differing
                else "; every pair of copies agrees in its results")]
    for c in differing[:most]:
        key, (a, b) = next(iter(c["differ"].items()))
        lines.append(f"  {c['run_id']}: {key} {a:.6g} in {c['used']} (used; commit "
                     f"{c['commits'][0] or 'unknown'}) against {b:.6g} in {c['left_out']} "
                     f"(commit {c['commits'][1] or 'unknown'})")
    if len(differing) > most:
        lines.append(f"  ... and {len(differing) - most} more")
    return lines


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)
    return a == b


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode()
    return value


def _fsync(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


class StoreLocked(RuntimeError):
    """Another process is writing this campaign file."""


class CampaignStore:
    """One HDF5 file per campaign that a crash cannot corrupt.

    Each finished run is first written whole into its own part file
    ``CAMPAIGN.h5.parts/<run_id>.h5`` (via a temporary name and a rename).  Parts are merged
    into ``CAMPAIGN.h5`` by building a complete new copy and renaming it over the old one, so
    at every instant the campaign file is a complete file.  A kill loses only the runs in
    flight; the parts it leaves are merged when the store is opened again, and a run already
    in the file is never written twice.  One writer at a time (a lock file says so).
    """

    def __init__(self, path: str | Path, attrs: dict[str, Any] | None = None,
                 with_configuration: bool = False, merge_every_s: float = 600.0):
        self.path = Path(path)
        self.parts = self.path.with_name(self.path.name + ".parts")
        self.attrs = dict(attrs or {})
        self.with_configuration = with_configuration
        self.merge_every_s = merge_every_s
        self._clock = time.monotonic
        self._last_merge = self._clock()
        self._lock = open(self.path.with_name(self.path.name + ".lock"), "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            raise StoreLocked(f"{self.path} is being written by another process") from None
        # Temporaries of a writer that was killed are incomplete by construction.
        for stale in list(self.path.parent.glob(f".{self.path.name}.tmp-*")) + (
                list(self.parts.glob(".*.tmp-*")) if self.parts.exists() else []):
            stale.unlink()
        self.merge()
        self.statuses = run_statuses(self.path) if self.path.exists() else {}

    def add(self, result) -> str:
        """Persist one finished run (atomically); returns its run id."""

        rid = run_id(result.scene)
        self.write_part(rid, lambda runs: write_run(runs.create_group(rid), result,
                                                    self.with_configuration))
        self.statuses[rid] = result.scalars["status"]
        if self._clock() - self._last_merge > self.merge_every_s:
            self.merge()
        return rid

    def write_part(self, rid: str, fill) -> None:
        """Write run ``rid`` whole as its own part file (a temporary name, fsync, rename);
        ``fill(runs)`` writes the run's group into the part's ``runs`` group."""
        self.parts.mkdir(exist_ok=True)
        tmp = self.parts / f".{rid}.tmp-{os.getpid()}"
        with h5py.File(tmp, "w") as fh:
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fill(fh.create_group("runs"))
        _fsync(tmp)
        os.replace(tmp, self.parts / f"{rid}.h5")

    def merge(self) -> None:
        """Fold every part into the campaign file (a new complete copy, then a rename)."""
        parts = sorted(self.parts.glob("*.h5")) if self.parts.exists() else []
        self._last_merge = self._clock()
        if not parts and self.path.exists():
            return
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        try:
            if self.path.exists():
                shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "a") as fh:
                version = int(fh.attrs.get("schema_version", SCHEMA_VERSION))
                if version != SCHEMA_VERSION:
                    raise ValueError(f"{self.path}: schema_version {version}, expected "
                                     f"{SCHEMA_VERSION}")
                fh.attrs["schema_version"] = SCHEMA_VERSION
                for key, value in self.attrs.items():
                    fh.attrs[key] = _attr(value)
                runs = fh.require_group("runs")
                for part in parts:
                    with h5py.File(part, "r") as src:
                        for rid, group in src["runs"].items():
                            if rid not in runs:
                                src.copy(group, runs, name=rid)
            _fsync(tmp)
            os.replace(tmp, self.path)
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        finally:
            if tmp.exists():
                tmp.unlink()
        for part in parts:
            part.unlink()
        if self.parts.exists() and not any(self.parts.iterdir()):
            self.parts.rmdir()

    def close(self) -> None:
        self.merge()
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()
        lock = Path(self._lock.name)
        if lock.exists():
            lock.unlink()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def merge_campaigns(out: str | Path, sources) -> tuple[int, list[dict[str, Any]]]:
    """Fold the runs of campaign files ``sources`` (pieces of one sweep file run apart, for
    example one ``--only`` slice per core) into ``out``; returns how many runs were added,
    and the copies left out (as :func:`first_copies` records them).

    A run already in ``out``, or in an earlier source, is kept as it is (a run id names one
    scene, so both copies are the same scene, though perhaps run by other code).  Sources
    must come from a sweep file of the same name as ``out``'s.
    ``out`` is written like a sweep writes it: under its lock, as a complete new copy."""
    out = Path(out)
    names = {}
    for path in [out, *sources] if out.exists() else list(sources):
        path = Path(path)
        if not path.exists():
            raise InputError(f"file {path}", "does not exist")
        with h5py.File(path, "r") as fh:
            names[path] = str(fh.attrs.get("campaign", ""))
            if "runs" not in fh:
                raise InputError(f"file {path}", "holds no runs group: not a campaign file")
    if len(set(names.values())) > 1:
        listed = ", ".join(f"{p} ({n or 'unnamed'})" for p, n in names.items())
        raise InputError("merge", f"the files come from different sweep files: {listed}")
    for path in sources:
        # A killed (or running) sweep's last runs are still part files beside its file:
        # folded in under the piece's own lock first, which also refuses a piece that a
        # sweep is writing now.
        if Path(str(path) + ".parts").exists():
            CampaignStore(path).close()
    attrs = {}
    with h5py.File(Path(sources[0]), "r") as fh:
        for key in ("campaign", "campaign_toml"):
            if key in fh.attrs:
                attrs[key] = fh.attrs[key]
    store = CampaignStore(out, attrs)
    try:
        have = {rid: out for rid in store.statuses}
        added = 0
        left_out: list[dict[str, Any]] = []
        for path in sources:
            with h5py.File(path, "r") as src:
                for rid, group in src["runs"].items():
                    if rid in have:
                        left_out.append(_copy_record(rid, have[rid], path, group))
                        continue
                    store.write_part(rid, lambda runs, g=group, r=rid: src.copy(g, runs,
                                                                                name=r))
                    have[rid] = path
                    added += 1
    finally:
        store.close()
    return added, left_out


def _copy_record(rid: str, kept_file, other_file, other_group) -> dict[str, Any]:
    """A :func:`first_copies` record for a run id met twice while merging."""
    kept_file = Path(kept_file)
    parts = kept_file.with_name(kept_file.name + ".parts") / f"{rid}.h5"
    with h5py.File(parts if parts.exists() else kept_file, "r") as fh:
        kept = {k: _plain(v) for k, v in fh["runs"][rid].attrs.items()}
    other = {k: _plain(v) for k, v in other_group.attrs.items()}
    return _copies(rid, kept_file, failed_values(kept), other_file, failed_values(other))


def run_statuses(path: str | Path) -> dict[str, str]:
    """run_id -> status of every run in a campaign file and its unmerged parts."""
    return {rid: attrs["status"] for rid, attrs in run_attributes(path, ("status",)).items()}


def run_attributes(path: str | Path, keys=("status", "converged", "stop_ratio")
                   ) -> dict[str, dict[str, Any]]:
    """run_id -> the named attributes of every run in a campaign file and its unmerged parts,
    without reading any dataset (a missing status reads as "done", others as None)."""
    path = Path(path)
    files = [path] if path.exists() else []
    parts = path.with_name(path.name + ".parts")
    if parts.exists():
        files += sorted(parts.glob("*.h5"))
    out: dict[str, dict[str, Any]] = {}
    for name in files:
        with h5py.File(name, "r") as fh:
            for rid, group in fh["runs"].items():
                out[rid] = {k: _plain(group.attrs.get(k, "done" if k == "status" else None))
                            for k in keys}
    return out
