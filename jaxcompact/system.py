"""One system from a Scene: initial state, compiled stepping, neighbour-list reallocation,
skin widening and the run's record (``System.result``).

The host loop that drives a system to its stop rules is ``batch.Batch`` (a campaign's
many systems, or a single run as a batch of one); ``simulation.Compaction`` is a
``System`` whose ``run`` is that batch of one.  This module imports neither, so the
imports go one way: simulation -> batch -> system.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from . import measure, packing, store
from .contact import Physics
from .forces import contact_normal_forces
from .integrate import converged, make_advance, make_helpers
from .neighbors import empty_history, make_neighbor_fns, on_new_list
from .scene import Scene, SceneError
from .state import Params, State
from .walls import near_wall_slots, nearest_walls, pressure_forces

#: Minimum growth factor of the neighbour capacity on reallocation.
GROWTH = 1.25
#: Use a near-wall list only while it holds less than this fraction of the particles.
WALL_LIST_LIMIT = 0.4
#: Widest neighbour skin (in d) the run may widen to before it gives up.
MAX_SKIN = 1.6


#: Coordination above which a run has left the model of rigid spheres with small overlaps:
#: 12 is the kissing number, the most equal spheres that can touch one without overlapping.
#: Measured at N = 500 (docs/physics.md, "Scenes the model refuses"): sigma_c/sigma_e = 0.24
#: at p = 0.01 MPa collapses to Z = 14 within 3000 steps while the released bond energy
#: blows the box out to e = 9, and then crawls on a 1.6 d skin; rigid runs stay below 7.
MAX_COORDINATION = 12.0


def beyond_the_model(z: float, step: int) -> str:
    return (f"at step {step} Z = {z:.3g} exceeds {MAX_COORDINATION:g}, the kissing number of "
            "equal spheres: "
            "the particles overlap so deeply that the run has left the model of rigid "
            "spheres with small overlaps (its sigma_c/sigma_e sets the equilibrium overlap)")


class TooFast(RuntimeError):
    """A particle outran the neighbour-list skin within one step."""


@dataclasses.dataclass
class Result:
    """Outcome of one compaction, in physical units (SI for arrays, MPa for stresses)."""

    scene: Scene
    scalars: dict[str, Any]
    series: dict[str, np.ndarray]
    profile: dict[str, np.ndarray]
    final: dict[str, np.ndarray]


def refused_result(scene: Scene) -> Result:
    """The record of a scene the model refuses (:meth:`Scene.refusal`): failed before its
    first step, with the reason and no result values."""
    nan = float("nan")
    scalars = {key: nan for key in store.RESULT_KEYS}
    scalars.update({"steps": 0, "sim_time": 0.0, "converged": False, "stop_reason": "refused",
                    "status": "failed", "failure": f"refused before the first step: "
                                                   f"{scene.refusal()}", "wall_time_s": 0.0})
    return Result(scene, scalars, {"step": np.zeros(0, np.int64), "time": np.zeros(0)},
                  {"r_over_L": np.zeros(0), "void_ratio": np.zeros(0)}, {})


def _jax():
    jax.config.update("jax_enable_x64", True)
    _use_compilation_cache(jax)
    return jax


#: Environment variable: a directory for the compiled-program cache, or 0 to switch it off.
CACHE_VARIABLE = "JAXCOMPACT_CACHE"


def compilation_cache_dir() -> Path | None:
    """Where compiled programs persist between processes: $JAXCOMPACT_CACHE, else
    $XDG_CACHE_HOME/jaxcompact/xla (~/.cache/...); None when switched off (0)."""
    setting = os.environ.get(CACHE_VARIABLE, "").strip()
    if setting.lower() in ("0", "off", "false", "no"):
        return None
    if setting:
        return Path(setting).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcompact" / "xla"


def _use_compilation_cache(jax) -> None:
    """JAX's persistent compilation cache, on by default: a run spends most of its
    start-up compiling (the step loop, and jax-md's list allocation op by op), and the same
    shapes recur in every run and sweep.  Measured on the peer scene (N = 17 657), the time
    outside the steady step loop fell from 22.4 s to 10.8 s on a second run (loaded 2-core
    machine).  A cache directory set for JAX itself is left alone."""
    if getattr(_use_compilation_cache, "done", False):
        return
    _use_compilation_cache.done = True
    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return
    path = compilation_cache_dir()
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"notice: no compilation cache ({path}: {err.strerror}); set {CACHE_VARIABLE} "
              "to a writable directory, or to 0", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Small programs too: jax-md's allocation runs op by op, each a compilation of its own.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def _update_list(neighbors, positions):
    """A rebuild of ``neighbors`` at ``positions`` (compiled once per list structure)."""
    global _UPDATE
    if _UPDATE is None:
        _UPDATE = _jax().jit(lambda nbrs, x: nbrs.update(x))
    return _UPDATE(neighbors, positions)


_UPDATE = None


def state_group(fh, path):
    """The group of an initial_state file that holds the state, and its box lengths [m]:
    the root (attribute box_m), or the final/ group of a run file that holds one run."""
    if "positions" not in fh and "runs" in fh:
        runs = list(fh["runs"])
        if len(runs) != 1:
            raise SceneError("initial_state", f"{path} holds {len(runs)} runs; a run file "
                             "with one run, or a file of one state, is needed")
        group = fh["runs"][runs[0]]["final"]
        if "positions" not in group or "box_m" not in group:
            raise SceneError("initial_state", f"{path}'s run was stored without its "
                             "configuration (rerun the sweep with --configurations)")
        return group, np.asarray(group["box_m"], np.float64)
    if "box_m" not in fh.attrs:
        raise SceneError("initial_state", f"{path} needs datasets 'positions', "
                         "'velocities' and the attribute 'box_m'")
    return fh, np.asarray(fh.attrs["box_m"], np.float64)


def read_initial_state(scene: Scene) -> dict[str, np.ndarray]:
    """Positions etc. of ``scene.initial_state`` converted to reduced units (validated)."""
    path = scene.initial_state
    try:
        with h5py.File(path, "r") as fh:
            group, box = state_group(fh, path)
            if "positions" not in group or "velocities" not in group:
                raise SceneError("initial_state", f"{path} needs datasets 'positions', "
                                 "'velocities' and the attribute 'box_m'")
            positions = np.asarray(group["positions"], np.float64)
            velocities = np.asarray(group["velocities"], np.float64)
            spins = np.asarray(group["spins"], np.float64) if "spins" in group else None
            restart = {key: np.asarray(group[key], np.float64) for key in RESTART_KEYS
                       if key in group}
    except OSError as err:
        raise SceneError("initial_state", f"{path} is not a readable HDF5 file: {err}") from None
    n = scene.n_particles
    for name, arr in (("positions", positions), ("velocities", velocities), ("spins", spins)):
        if arr is not None and arr.shape != (n, 3):
            raise SceneError("initial_state", f"'{name}' has shape {arr.shape}, expected "
                             f"({n}, 3) for n_particles = {n}")
        if arr is not None and not np.all(np.isfinite(arr)):
            raise SceneError("initial_state", f"'{name}' holds non-finite values")
    if box.shape != (3,) or np.any(box <= 0):
        raise SceneError("initial_state", f"box_m must be three positive lengths, got {box}")
    d = scene.diameter_m
    if np.any(positions < 0) or np.any(positions > box):
        raise SceneError("initial_state", "positions must lie inside the box [0, box_m]")
    config = {
        "positions": positions / d,
        "velocities": velocities / scene.velocity_unit_m_s,
        "spins": (np.zeros_like(positions) if spins is None else spins * scene.time_unit_s),
        "box": box / d,
    }
    config.update(_restart_state(scene, restart, path))
    return config


#: Optional initial_state datasets (a run's final/ holds them): with all of the first three,
#: the run continues the stored trajectory instead of starting it afresh.
RESTART_KEYS = ("forces_n", "torques_nm", "wall_velocities_m_s", "springs", "wall_springs",
                "wall_contact_forces_n", "wall_applied_forces_n")


def _restart_state(scene: Scene, found: dict[str, np.ndarray], path) -> dict[str, np.ndarray]:
    """The stored last forces, springs and wall velocities, validated, in reduced units."""
    n = scene.n_particles
    core = ("forces_n", "torques_nm", "wall_velocities_m_s")
    if not any(key in found for key in core):
        return {}
    missing = [key for key in core + ("wall_contact_forces_n", "wall_applied_forces_n")
               if key not in found]
    if missing:
        raise SceneError("initial_state", f"{path} has some restart datasets but not "
                         f"{', '.join(missing)}; store all of a run's final/ or none")
    shapes = {"forces_n": (n, 3), "torques_nm": (n, 3), "wall_velocities_m_s": (6,),
              "wall_contact_forces_n": (6,), "wall_applied_forces_n": (6,)}
    for key, arr in found.items():
        if key in shapes and arr.shape != shapes[key]:
            raise SceneError("initial_state", f"'{key}' has shape {arr.shape}, expected "
                             f"{shapes[key]}")
        if key in ("springs", "wall_springs") and (arr.ndim != 2 or arr.shape[1] != 5):
            raise SceneError("initial_state", f"'{key}' must have rows of 5 (index, index, "
                             f"spring x, y, z), got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise SceneError("initial_state", f"'{key}' holds non-finite values")
    for key, limit in (("springs", n), ("wall_springs", 3)):
        if key in found and len(found[key]):
            i, other = found[key][:, 0], found[key][:, 1]
            if np.any(i < 0) or np.any(i >= n) or np.any(other < 0) or np.any(other >= limit):
                raise SceneError("initial_state", f"'{key}' holds indices out of range")
    d, force = scene.diameter_m, scene.force_unit_n
    out = {
        "forces": found["forces_n"] / force,
        "torques": found["torques_nm"] / (force * d),
        "wall_velocities": found["wall_velocities_m_s"] / scene.velocity_unit_m_s,
        # The state's wall forces are the particles' push plus the applied pressure.
        "wall_forces": (found["wall_contact_forces_n"] + found["wall_applied_forces_n"]) / force,
    }
    for key in ("springs", "wall_springs"):
        if key in found:
            rows = found[key].copy()
            rows[:, 2:] /= d
            out[key] = rows
    return out


def initial_configuration(scene: Scene) -> dict[str, np.ndarray]:
    """Reduced positions, velocities, spins and box lengths for the scene."""
    if scene.initial_state:
        return read_initial_state(scene)
    box = packing.box_for(scene.n_particles, scene.initial_void_ratio)
    if float(box.min()) < 1.0 + 2.0 * packing.MIN_GAP:
        # Few spheres at a dense e_i make a box narrower than one sphere (N = 1 at
        # e_i = 1.72: 0.962 d).  Checked here, not in the scene: a configuration given
        # directly (tests, benchmarks) needs no packing.
        raise SceneError("initial_void_ratio",
                         f"{scene.initial_void_ratio} gives {scene.n_particles} sphere(s) a "
                         f"box {float(box.min()):.3f} d wide, too narrow for one sphere: "
                         "raise it, or place the spheres with initial_state")
    positions = packing.random_packing(scene.n_particles, box, seed=scene.seed)
    rng = np.random.default_rng([scene.seed, 1])
    speed = scene.reduced()["speed"]
    velocities = speed * packing.random_directions(scene.n_particles, rng)
    return {"positions": positions, "velocities": velocities,
            "spins": np.zeros_like(positions), "box": box}


def _restored(state, config, idx, physics, dtype):
    """``state`` with a restart's forces, wall velocities and springs (reduced units); a
    spring goes to the slot of its partner in the new list ``idx``."""
    n = state.positions.shape[0]
    state = state._replace(
        forces=jnp.asarray(config["forces"], dtype),
        torques=jnp.asarray(config["torques"], dtype) if physics.rotation else state.torques,
        wall_velocities=jnp.asarray(config["wall_velocities"], dtype),
        wall_forces=jnp.asarray(config["wall_forces"], dtype))
    springs = config.get("springs")
    if state.history is not None and springs is not None and len(springs):
        i, j = springs[:, 0].astype(np.int64), springs[:, 1].astype(np.int64)
        slots = np.asarray(idx)[i] == j[:, None]
        if not np.all(slots.any(axis=1)):
            raise SceneError("initial_state", "a stored spring joins two particles that are "
                             "not neighbours: the springs do not belong to these positions")
        history = np.zeros(state.history.shape)
        history[:, np.argmax(slots, axis=1), i] = springs[:, 2:].T
        state = state._replace(history=jnp.asarray(history, state.history.dtype))
    walls = config.get("wall_springs")
    if state.wall_history is not None and walls is not None and len(walls):
        history = np.zeros((3, 3, n))
        history[:, walls[:, 1].astype(np.int64), walls[:, 0].astype(np.int64)] = walls[:, 2:].T
        state = state._replace(wall_history=jnp.asarray(history, dtype))
    return state


class Progress:
    """A one-line live progress display on stderr (rewritten in place on a terminal).

    The bracketed seconds are wall-clock time since ``started`` (a ``time.perf_counter``
    value; default: when the display was made); ``jaxcompact run`` passes the start of
    the command, so the progress and its summary count the same time."""

    def __init__(self, stream=None, interval: float = 0.5, started: float | None = None):
        self.stream = stream or sys.stderr
        self.interval = interval if self.stream.isatty() else 10.0
        self.last = 0.0
        self.started = time.perf_counter() if started is None else started

    def __call__(self, info: dict[str, Any], final: bool = False) -> None:
        now = time.perf_counter()
        if not final and now - self.last < self.interval:
            return
        self.last = now
        ratio = info["kinetic"] / info["elastic"] if info["elastic"] > 0 else math.inf
        line = (f"step {info['step']:>9d}  t = {info['sim_time']:.4g} s  "
                f"e = {info['void_ratio']:.5f}  Z = {info['Z']:.3f}  KE/E_el = {ratio:.3g}  "
                f"[{now - self.started:.0f} s]")
        end = "\n" if final or not self.stream.isatty() else ""
        self.stream.write(("\r" if self.stream.isatty() else "") + line + end)
        self.stream.flush()


class System:
    """Compiled pieces for one scene shape and its current state; ``batch.Batch`` drives it
    (``simulation.Compaction.run`` for a single run)."""

    def __init__(self, scene: Scene, configuration: dict[str, np.ndarray] | None = None,
                 capacity_multiplier: float = 1.25, neighbor_fns=None, min_capacity: int = 0,
                 neighbor_template=None):
        """``configuration`` (reduced units: positions, velocities, spins, box) replaces the
        scene's packing or initial_state; ``capacity_multiplier`` sizes the neighbour list.
        A batch passes its shared ``neighbor_fns`` and capacity, so that every member's
        list has the same structure and width."""
        if scene.refusal():
            raise SceneError("sigma_c_mpa", scene.refusal())
        jax = _jax()
        self.jax, self.jnp = jax, jnp
        self.scene = scene
        self.dtype = jnp.float32 if scene.dtype == "float32" else jnp.float64
        self.physics = Physics.for_scene(scene)
        self.params = Params.from_scene(scene, self.dtype)
        config = configuration if configuration is not None else initial_configuration(scene)
        n = scene.n_particles
        for key in ("positions", "velocities", "spins"):
            if np.shape(config[key]) != (n, 3):
                raise ValueError(f"configuration '{key}' must have shape ({n}, 3)")
        self.box0 = np.asarray(config["box"], np.float64)
        self.skin = scene.skin
        self.capacity_multiplier = capacity_multiplier
        if neighbor_fns is None:
            neighbor_fns = make_neighbor_fns(self.box0, self.skin, capacity_multiplier)
        self.neighbor_fns = neighbor_fns
        self.advance = make_advance(self.physics, self.skin)
        self.skin_increases = 0
        self._forces, self._kinetic = make_helpers(self.physics)
        dt = self.dtype
        positions = jnp.asarray(config["positions"], dt)
        self.neighbors = None
        if neighbor_template is not None:
            # A batch's members share the template's structure (and skip an allocation).
            fresh = _update_list(neighbor_template, positions)
            if not bool(fresh.did_buffer_overflow):
                self.neighbors = fresh
        if self.neighbors is None:
            self.neighbors = self._allocate(positions, at_least=min_capacity)
        zeros = jnp.zeros_like(positions)
        friction = self.physics.friction
        rotation = self.physics.rotation
        walls = jnp.asarray(np.concatenate([np.zeros(3), self.box0]), dt)
        state = State(
            positions=positions,
            velocities=jnp.asarray(config["velocities"], dt),
            spins=jnp.asarray(config["spins"], dt) if rotation else zeros,
            forces=zeros, torques=zeros,
            history=(empty_history(self.neighbors.idx, self.physics.history_dtype(dt))
                     if friction else None),
            wall_history=(jnp.zeros((3, 3, positions.shape[0]), dt)
                          if self.physics.wall_friction else None),
            walls=walls, wall_velocities=jnp.zeros(6, dt), wall_forces=jnp.zeros(6, dt),
            reference_positions=positions, wall_slots=self._wall_slots(positions, walls),
            reference_walls=walls, step=jnp.asarray(0, jnp.int64),
            kinetic=jnp.asarray(0.0, dt), elastic=jnp.asarray(0.0, dt),
            rotational=jnp.asarray(0.0, dt),
        )
        if "forces" in config:
            state = _restored(state, config, self.neighbors.idx, self.physics, dt)
            # The last step's forces go on unchanged: evaluating them again would advance
            # the springs a second time and use the full-step velocities.  Only the elastic
            # energy (for the first stop test) comes from an evaluation.
            elastic = self._forces(state, self.neighbors.idx, self.params).elastic
            state = state._replace(elastic=elastic)
        else:
            state = self._forces(state, self.neighbors.idx, self.params)
        self.state = self._kinetic(state, self.params)
        self.reallocations = 0
        self.rebuilds = 0
        self.sublist_refreshes = 0
        self.sublist_fallbacks = 0
        self.sublist_paired = 0
        self.skin_widenings = 0  # set by the batch that ran it
        self.stop_params = None  # the params with the scene's stop_ratio, once held

    def _allocate(self, positions, at_least: int = 0):
        at_least = min(at_least, positions.shape[0] - 1)  # a Dense list holds at most N - 1
        nbrs, extra = self.neighbor_fns.allocate(positions), 0
        while nbrs.idx.shape[1] < at_least:  # rounding may land short of at_least once
            extra += at_least - nbrs.idx.shape[1]
            nbrs = self.neighbor_fns.allocate(positions, extra_capacity=extra)
        if nbrs.did_buffer_overflow:
            raise RuntimeError("neighbour list allocation overflowed")
        return nbrs

    def _widen_skin(self) -> None:
        """Double the skin when a particle outruns skin/2 in one step (violent scenes such
        as sigma_c/sigma_e ~ 1); past MAX_SKIN the run fails rather than miss contacts."""
        if self.skin >= MAX_SKIN:
            raise TooFast(
                f"at step {int(self.state.step)} a particle moves more than skin/2 = "
                f"{self.skin / 2:g} d in one step even with the widest skin: lower 'dt_factor'")
        self.skin = min(2.0 * self.skin, MAX_SKIN)
        self.neighbor_fns = make_neighbor_fns(self.box0, self.skin, self.capacity_multiplier)
        self.advance = make_advance(self.physics, self.skin)
        old, state = self.neighbors, self.state
        self.neighbors = self._allocate(state.positions)
        self.state = on_new_list(state, old.idx, self.neighbors,
                                 self._wall_slots(state.positions, state.walls))
        self.skin_increases += 1
        print(f"notice: step {int(state.step)}: a particle moved more than half the skin in "
              f"one step; skin widened to {self.skin:g} d", file=sys.stderr)

    def _wall_slots(self, positions, walls, at_least: int = 0):
        """Near-wall list, or None while a list would hold most particles anyway: its gather
        and scatter then cost more than testing everyone (measured: +25 % per step at
        N = 2000 with half the particles listed, -12 % at N = 17 657 with a quarter)."""
        n = positions.shape[0]
        _, count = near_wall_slots(positions, walls, self.skin, 1)
        capacity = max(math.ceil(GROWTH * int(count)) + 16, at_least)
        if capacity > WALL_LIST_LIMIT * n:
            return None
        slots, _ = near_wall_slots(positions, walls, self.skin, capacity)
        return slots

    def reallocate(self) -> None:
        """Fresh, larger neighbour and near-wall lists at the current positions; springs
        follow their partners."""
        old = self.neighbors
        state = self.state
        fresh = old.update(state.positions)
        if fresh.did_buffer_overflow:
            # Grow by at least a quarter: every new capacity is a recompilation.
            grown = max(math.ceil(GROWTH * old.idx.shape[1]), old.idx.shape[1] + 4)
            fresh = self._allocate(state.positions, at_least=grown)
        self.neighbors = fresh
        slots = None
        if state.wall_slots is not None:
            slots = self._wall_slots(state.positions, state.walls,
                                     at_least=state.wall_slots.shape[0])
        self.state = on_new_list(state, old.idx, fresh, slots)
        self.reallocations += 1

    def advance_steps(self, n_steps: int) -> None:
        """Advance by up to n_steps (less when the stop test is met or the state blows up)."""
        target = int(self.state.step) + n_steps
        while True:
            remaining = target - int(self.state.step)
            if remaining <= 0:
                return
            state, nbrs, info = self.advance(self.state, self.neighbors, self.params,
                                             self.jnp.asarray(remaining, self.jnp.int64))
            self.state, self.neighbors = state, nbrs
            self.rebuilds += int(info.rebuilds)
            self.sublist_refreshes += int(info.refreshes)
            self.sublist_fallbacks += int(info.fallbacks)
            self.sublist_paired += int(info.paired)
            if bool(info.too_fast):
                self._widen_skin()
                continue
            if bool(info.overflow):
                self.reallocate()
                continue
            return

    # --- diagnostics -----------------------------------------------------------------------
    def pair_contacts(self) -> dict[str, np.ndarray]:
        """Particle-particle contacts, each once (i < j), reduced units.

        f_n is the contact law evaluated with the current (full-step) velocities; |f_t| is
        k_t times the stored spring, i.e. the tangential force of the last step.
        """
        gap, f_n, f_t = (np.asarray(a).T for a in contact_normal_forces(
            self.state, self.neighbors.idx, self.params, self.physics))
        idx = np.asarray(self.neighbors.idx)
        rows = np.repeat(np.arange(idx.shape[0])[:, None], idx.shape[1], axis=1)
        touching = (gap < 0) & (rows < idx)  # padding (idx = N) is never > a row
        return {"i": rows[touching], "j": idx[touching], "f_n": f_n[touching],
                "f_t": f_t[touching], "gap": gap[touching]}

    def wall_contact_count(self) -> int:
        gaps, _ = nearest_walls(self.state.positions, self.state.walls)
        return int(np.sum(np.asarray(gaps) < 0))

    def converged(self) -> bool:
        """The energy stop test at the scene's stop_ratio, evaluated exactly as inside the
        compiled loop (also once :meth:`hold_energy_test` has switched it off there)."""
        params = self.params if self.stop_params is None else self.stop_params
        return bool(converged(self.state, params))

    def hold_energy_test(self) -> None:
        """Step on past a met energy test that does not count yet (``energy_counts``): the
        compiled loop no longer stops there, :meth:`converged` still tests it."""
        if self.stop_params is None:
            self.stop_params = self.params
            self.params = self.params._replace(
                stop_ratio=self.jnp.zeros_like(self.params.stop_ratio))

    def blown_up(self) -> bool:
        s = self.state
        return not (math.isfinite(float(s.kinetic)) and math.isfinite(float(s.elastic)))

    def result(self, samples, reason: str, failure: str, wall_time: float) -> Result:
        """The run's record at its current state: scalars, series from ``samples``,
        e(r/L) profile and final configuration (SI units)."""
        scene = self.scene
        d = scene.diameter_m
        n = scene.n_particles
        state = self.state
        walls = np.asarray(state.walls, np.float64)
        lengths = walls[3:] - walls[:3]
        contacts = self.pair_contacts()
        fc = float(self.params.fc)
        coordination = measure.coordination(contacts["f_n"], n)
        if fc > 0 and len(contacts["f_n"]):
            beta_plus, beta_minus = measure.force_tail_exponents(contacts["f_n"] / fc)
        else:
            beta_plus = beta_minus = float("nan")
        radii = measure.default_profile_radii()
        profile = measure.void_ratio_profile(np.asarray(state.positions, np.float64),
                                             walls[:3], walls[3:], radii)
        wall_contact = np.asarray(state.wall_forces, np.float64)
        applied = np.asarray(self._pressure_forces(), np.float64)
        force_unit = scene.force_unit_n
        scalars = {
            "void_ratio": measure.void_ratio(lengths, n),
            "packing_fraction": measure.packing_fraction(lengths, n),
            "Z": coordination["Z"],
            "Z_plus": coordination["Z_plus"],
            "Z_minus": coordination["Z_minus"],
            "beta_plus": beta_plus,
            "beta_minus": beta_minus,
            "n_wall_contacts": self.wall_contact_count(),
            "steps": int(state.step),
            "sim_time": int(state.step) * float(self.params.dt) * scene.time_unit_s,
            "converged": is_converged(scene, samples, reason),
            "stop_reason": reason,
            "status": "failed" if failure else "done",
            "failure": failure,
            "kinetic_energy_j": float(state.kinetic) * force_unit * d,
            "elastic_energy_j": float(state.elastic) * force_unit * d,
            "wall_time_s": wall_time,
            "neighbor_rebuilds": self.rebuilds,
            "neighbor_reallocations": self.reallocations,
            "neighbor_capacity": int(self.neighbors.idx.shape[1]),
            # a run whose crowded rows keep overflowing the sub-list is slower; say so
            "contact_sublist_refreshes": self.sublist_refreshes,
            "contact_sublist_fallbacks": self.sublist_fallbacks,
            "contact_sublist_paired": self.sublist_paired,
            "final_skin": self.skin,
            # the skin returns to the scene's once a violent phase has passed: say it happened
            "skin_widenings": self.skin_widenings,
        }
        scalars.update(measure.bulk_measures(
            np.asarray(state.positions, np.float64), walls[:3], walls[3:], contacts["i"],
            contacts["j"], contacts["f_n"], fc))
        series = {
            "step": np.array([s["step"] for s in samples], np.int64),
            "time": np.array([s["sim_time"] for s in samples]),
            "void_ratio": np.array([s["void_ratio"] for s in samples]),
            "Z": np.array([s["Z"] for s in samples]),
            "kinetic_energy": np.array([s["kinetic"] for s in samples]) * force_unit * d,
            "elastic_energy": np.array([s["elastic"] for s in samples]) * force_unit * d,
            "walls": np.array([s["walls"] for s in samples]) * d,
            "n_wall_contacts": np.array([s["wall_contacts"] for s in samples], np.int64),
            "adhesion_energy": np.array([s["adhesion"] for s in samples]) * force_unit * d,
        }
        regime = measure.regime_times(series["time"], series["Z"], series["walls"], d)
        scalars["aggregation_time_s"] = regime["aggregation_time"]
        scalars["wall_travel_time_s"] = regime["wall_travel_time"]
        scalars["wall_over_aggregation"] = regime["wall_over_aggregation"]
        mean, spread = measure.trailing_window(series["step"], series["void_ratio"],
                                               scene.stationary_window)
        scalars["void_ratio_window_mean"] = mean
        scalars["void_ratio_window_spread"] = spread
        if failure:
            # A failed run has no result: its last state is not one (the series keep what
            # happened up to the failure).
            scalars.update(store.failed_values(scalars))
        contact_table = np.column_stack([
            contacts["i"].astype(np.float64), contacts["j"].astype(np.float64),
            contacts["f_n"] * force_unit, contacts["f_t"] * force_unit,
        ]) if len(contacts["i"]) else np.zeros((0, 4))
        final = {
            **self._restart_data(),
            "positions": (np.asarray(state.positions, np.float64) - walls[:3]) * d,
            "velocities": np.asarray(state.velocities, np.float64) * scene.velocity_unit_m_s,
            "spins": np.asarray(state.spins, np.float64) / scene.time_unit_s,
            "contacts": contact_table,
            "box_m": lengths * d,
            "wall_contact_forces_n": (wall_contact - applied) * force_unit,
            "wall_applied_forces_n": applied * force_unit,
        }
        return Result(scene, scalars, series, {"r_over_L": radii, "void_ratio": profile}, final)

    def _restart_data(self) -> dict[str, np.ndarray]:
        """What a restart needs beyond positions and velocities, in SI (store.CONFIGURATION)."""
        scene, state = self.scene, self.state
        d, force = scene.diameter_m, scene.force_unit_n
        out = {
            "forces_n": np.asarray(state.forces, np.float64) * force,
            "torques_nm": np.asarray(state.torques, np.float64) * force * d,
            "wall_velocities_m_s": (np.asarray(state.wall_velocities, np.float64)
                                    * scene.velocity_unit_m_s),
        }
        if state.history is not None:
            history = np.asarray(state.history, np.float64)  # (3, M, N)
            idx = np.asarray(self.neighbors.idx)
            i, s = np.nonzero(np.any(history != 0, axis=0).T & (idx < idx.shape[0]))
            out["springs"] = np.column_stack([i, idx[i, s], history[:, s, i].T * d])
        if state.wall_history is not None:
            history = np.asarray(state.wall_history, np.float64)  # (3, 3, N)
            axis, i = np.nonzero(np.any(history != 0, axis=0))
            out["wall_springs"] = np.column_stack([i, axis, history[:, axis, i].T * d])
        return out

    def _pressure_forces(self):
        if not self.physics.moving_walls:
            return np.zeros(6)
        return pressure_forces(self.state.walls, self.params.pressure)


def stop_reason(scene: Scene, samples: list[dict[str, Any]], converged: bool) -> str | None:
    """The single run's stop rules, checked between chunks in this order: "energy" (the
    compiled test met; under the "stationary" rule only once e has also been stationary
    over the window, see :func:`energy_counts`), "stationary" (with that rule),
    "max_steps"; None: go on."""
    if converged and (scene.stop_rule == "energy" or energy_counts(scene, samples)):
        return "energy"
    if scene.stop_rule == "stationary" and scene.stop_ratio > 0 and stationary(
            samples, scene.stationary_window, scene.stationary_tol):
        return "stationary"
    if samples[-1]["step"] >= scene.max_steps:
        return "max_steps"
    return None


def energy_counts(scene: Scene, samples: list[dict[str, Any]]) -> bool:
    """Does a met energy test mean a settled run?  Only if the void ratio has also been
    stationary over the trailing window: in the N = 500 main grid five runs at
    sigma_c = 400, sigma_e = 2236 met KE/E_el < 2e-7 while e still swung by 0.01-0.53
    (one after 9030 steps, less than one window)."""
    return stationary(samples, scene.stationary_window, scene.stationary_tol, ("void_ratio",))


def is_converged(scene: Scene, samples: list[dict[str, Any]], reason: str) -> bool:
    """The result's ``converged``: stopped by the stationarity rule, or by an energy test
    that :func:`energy_counts` (under the "energy" rule too, which stops there anyway)."""
    if reason == "stationary":
        return True
    return reason == "energy" and energy_counts(scene, samples)


def stationary(samples: list[dict[str, Any]], window: int, tol: float,
               keys: tuple[str, ...] = ("void_ratio", "Z")) -> bool:
    """True when, over the trailing ``window`` steps, each of ``keys`` (the void ratio and
    Z) varied by at most ``tol`` relative to its mean (needs samples spanning the whole
    window)."""
    last = samples[-1]["step"]
    if last - samples[0]["step"] < window:
        return False
    start = len(samples) - 1  # from the end: a long run's samples are many
    while start > 0 and samples[start - 1]["step"] >= last - window:
        start -= 1
    trailing = samples[start:]
    for key in keys:
        values = np.array([s[key] for s in trailing])
        mean = np.mean(values)
        if mean <= 0 or (values.max() - values.min()) > tol * mean:
            return False
    return True
