"""Many compactions of one shape as one compiled, vmapped program whose slots are refilled.

A batch has a fixed width B (a static shape).  Every slot holds one run; all slots advance
together by chunks of ``series_every`` steps, each on its own schedule (a member that has
met its stop test is frozen, and list rebuilds are per member, see
:func:`~jaxcompact.integrate.make_batched_advance`).  After each chunk the host samples
every member, applies the same stop rules as a single run, hands finished runs to a
callback and refills their slots with the next pending scenes, so the compiled program
stays full while runs of very different lengths come and go.

Shapes that must agree inside a batch: N, dtype, the physics switches, the initial box
(it sizes the cell grid), skin and series_every.  :func:`shape_key` says which scenes can
share a batch.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# One way only: simulation.Compaction.run is a batch of one and imports this module; a
# batch builds and drives system.System members and never imports simulation.
from . import measure, packing, system
from .contact import Physics
from .forces import pair_geometry
from .integrate import converged, make_batched_advance
from .neighbors import make_neighbor_fns, on_new_list
from .scene import Scene
from .walls import near_wall_slots, nearest_walls


def shape_key(scene: Scene, box=None) -> tuple:
    """Scenes with equal keys can run in one batch (one compilation).  ``box``: the initial
    box in d when it is already known (a prepared configuration)."""
    if box is not None:
        box = tuple(np.round(np.asarray(box, np.float64), 9))
    elif scene.initial_state:
        with h5py.File(scene.initial_state, "r") as fh:
            _, box_m = system.state_group(fh, scene.initial_state)
            box = tuple(np.round(box_m / scene.diameter_m, 9))
    else:
        box = tuple(np.round(packing.box_for(scene.n_particles, scene.initial_void_ratio), 9))
    return (scene.n_particles, scene.dtype, Physics.for_scene(scene), box, scene.skin,
            scene.series_every)


def _scene(item) -> Scene:
    return item.scene if isinstance(item, system.System) else item


def _shape(item) -> tuple:
    """shape_key of a scene, or of a prepared Compaction (whose box is its own)."""
    if not isinstance(item, system.System):
        return shape_key(item)
    return shape_key(item.scene, item.box0)


class Member:
    """One run occupying a slot: its scene, the per-run pieces and its samples."""

    def __init__(self, scene: Scene, compaction: system.System, started: float):
        self.scene = scene
        self.compaction = compaction
        self.samples: list[dict[str, Any]] = []
        self.started = started
        self.rebuilds = compaction.rebuilds  # a prepared compaction may have stepped already
        self.reallocations = compaction.reallocations
        self.refreshes = compaction.sublist_refreshes
        self.fallbacks = compaction.sublist_fallbacks
        self.paired = compaction.sublist_paired
        self.target = 0
        self.needs_wide = False  # it outran the batch's skin, which was widened for it
        # Its energy test was met while e still moved: the compiled loop no longer stops
        # it there (its stop_ratio is 0 in the batch's params), the host tests it instead.
        self.held = False
        self.widenings = 0  # times the skin was widened for it


def _stack(trees):
    jax = system._jax()
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _row(tree, i: int):
    jax = system._jax()
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _set_row(tree, i: int, row):
    jax = system._jax()
    return jax.tree_util.tree_map(lambda full, x: full.at[i].set(x), tree, row)


class Batch:
    """Run ``scenes`` (all of one :func:`shape_key`) through ``width`` refilled slots.

    An item may also be a prepared :class:`~jaxcompact.system.System` (such as a
    :class:`~jaxcompact.simulation.Compaction`), which then goes on from its current
    state: that is how a single run is a batch of width 1.
    ``on_result(result)`` receives every finished run (done or failed) as soon as it ends;
    ``on_chunk(batch)`` is called after every chunk (progress).
    """

    def __init__(self, scenes: Iterable[Scene | system.System], width: int,
                 on_result: Callable[[system.Result], None],
                 on_chunk: Callable[[Batch], None] | None = None,
                 capacity_multiplier: float = 1.25):
        jax = system._jax()
        self.jax, self.jnp = jax, jnp
        self.pending = list(scenes)
        if not self.pending:
            raise ValueError("a batch needs at least one scene")
        first = _scene(self.pending[0])
        keys = {_shape(s) for s in self.pending}
        if len(keys) != 1:
            raise ValueError("scenes of one batch must share N, dtype, physics, box, skin "
                             "and series_every")
        devices = jax.devices()
        # The batch axis is split over the local devices, so the width is a multiple of them.
        width = max(1, min(width, len(self.pending)))
        self.width = -(-width // len(devices)) * len(devices)
        self.devices = devices
        self.on_result = on_result
        self.on_chunk = on_chunk
        self.capacity_multiplier = capacity_multiplier
        self.n = first.n_particles
        self.series_every = first.series_every
        self.physics = Physics.for_scene(first)
        self.skin = self.base_skin = first.skin
        # A prepared Compaction may have widened its skin already.
        if isinstance(self.pending[0], system.System):
            self.skin = self.pending[0].skin
        self.skin_increases = 0
        self.box0 = None
        self.capacity = 0
        self.wall_capacity: int | None = 0  # 0: not decided yet; None: no near-wall list
        self.members: list[Member | None] = [None] * self.width
        self.states = self.neighbors = self.params = None
        self.particle_steps = 0
        self.finished = 0
        self.failed = 0
        self._make_fns = make_neighbor_fns
        self._make_advance = make_batched_advance
        self.neighbor_fns = None
        self.template = None
        self.advance = make_batched_advance(self.physics, self.skin, self.width)
        self._probe = _make_probe(self.physics)
        self._converged = _batched_converged()

    # --- building members -------------------------------------------------------------
    def _new_member(self, item: Scene | system.System) -> Member:
        if isinstance(item, system.System):
            compaction = item
            if self.neighbor_fns is None:
                # Its own list (at the batch's skin, taken from it) is the template: no
                # second allocation (1.7 s at N = 17 657).
                self.box0 = compaction.box0
                self.neighbor_fns = compaction.neighbor_fns
                self.template = compaction.neighbors
                self.capacity = compaction.neighbors.idx.shape[1]
        else:
            config = system.initial_configuration(item)
            if self.neighbor_fns is None:
                self.box0 = np.asarray(config["box"], np.float64)
                self.neighbor_fns = self._make_fns(self.box0, self.skin,
                                                   self.capacity_multiplier)
            compaction = system.System(item, configuration=config,
                                       capacity_multiplier=self.capacity_multiplier,
                                       neighbor_fns=self.neighbor_fns,
                                       neighbor_template=self.template)
        compaction.skin = self.skin
        positions = compaction.state.positions
        if self.template is None:
            # Its own list, allocated at these positions, is the template.
            self.template = compaction.neighbors
            self.capacity = compaction.neighbors.idx.shape[1]
        # The walls first: a wider near-wall list reallocates every member onto a new
        # template, and the member's own list must come from that one (a list of the old
        # template may have another width and cannot be stacked with them).
        self._place_walls(compaction)
        fresh = system._update_list(self.template, positions)
        if fresh.did_buffer_overflow:
            self._reallocate(extra=[positions])
            self._place_walls(compaction)  # at the near-wall width the reallocation chose
            fresh = system._update_list(self.template, positions)
        compaction.state = on_new_list(compaction.state, compaction.neighbors.idx, fresh,
                                       compaction.state.wall_slots)
        compaction.neighbors = fresh
        return Member(compaction.scene, compaction, time.perf_counter())

    def _make_template(self, positions: list, at_least: int):
        """One allocated list whose structure (cell and slot capacities) every member's list
        shares: members' lists are this template's ``update`` at their positions, so the
        batch stacks and compiles once.  Sized so that every given configuration fits."""
        extra = 0
        at_least = min(at_least, self.n - 1)  # a Dense list never holds more than N - 1
        while True:
            template = self.neighbor_fns.allocate(positions[0], extra_capacity=extra)
            short = at_least - template.idx.shape[1]
            if short > 0:
                extra += short
                continue
            if not any(bool(system._update_list(template, x).did_buffer_overflow)
                       for x in positions):
                self.capacity = template.idx.shape[1]
                return template
            extra += max(4, math.ceil((system.GROWTH - 1.0) * template.idx.shape[1]))

    def _wall_need(self, compaction) -> int:
        state = compaction.state
        _, count = near_wall_slots(state.positions, state.walls, self.skin, 1)
        return math.ceil(system.GROWTH * int(count)) + 16

    def _place_walls(self, compaction) -> None:
        """Give a member the batch's near-wall list (same width for everyone)."""
        need = self._wall_need(compaction)
        if self.wall_capacity == 0:
            self.wall_capacity = None if need > system.WALL_LIST_LIMIT * self.n else need
        elif self.wall_capacity is not None and need > self.wall_capacity:
            self.wall_capacity = max(need, math.ceil(system.GROWTH * self.wall_capacity))
            if self.states is not None:
                self._reallocate(grow=False)
        state = compaction.state
        slots = None
        if self.wall_capacity is not None:
            slots, _ = near_wall_slots(state.positions, state.walls, self.skin,
                                       self.wall_capacity)
        compaction.state = state._replace(wall_slots=slots)

    def _put(self, i: int, member: Member) -> None:
        compaction = member.compaction
        state, nbrs, params = compaction.state, compaction.neighbors, compaction.params
        if self.states is None:
            # The first member fixes the structure; idle slots hold copies of it.
            self.states = _stack([state] * self.width)
            self.neighbors = _stack([nbrs] * self.width)
            self.params = _stack([params] * self.width)
        else:
            self.states = _set_row(self.states, i, state)
            self.neighbors = _set_row(self.neighbors, i, nbrs)
            self.params = _set_row(self.params, i, params)
        self.members[i] = member
        member.samples.append(self._snapshots([i])[i])

    def _place(self) -> None:
        """Split the batch axis over the local devices (a no-op on one device)."""
        if len(self.devices) == 1:
            return
        jax = self.jax
        sharding = NamedSharding(Mesh(np.array(self.devices), ("batch",)),
                                 PartitionSpec("batch"))
        self.states, self.neighbors, self.params = jax.device_put(
            (self.states, self.neighbors, self.params), sharding)

    # --- lists ------------------------------------------------------------------------
    def _reallocate(self, extra: list | None = None, grow: bool = True) -> None:
        """Every member on a fresh list of a new, larger template at its current positions
        (springs follow their partners); ``extra`` configurations must fit too."""
        live = [i for i, m in enumerate(self.members) if m is not None] or [0]
        rows = []
        for i in range(self.width):
            # An idle slot may hold a blown-up state; it gets a copy of a live member.
            j = i if self.members[i] is not None else live[0]
            rows.append((_row(self.states, j), _row(self.neighbors, j)))
        positions = [state.positions for state, _ in rows] + list(extra or [])
        at_least = math.ceil(system.GROWTH * self.capacity) if grow and self.capacity else 0
        self.template = self._make_template(positions, at_least)
        if self.wall_capacity is not None:
            needs = [self._wall_need(_Holder(state)) for state, _ in rows]
            if max(needs) > self.wall_capacity:
                self.wall_capacity = max(max(needs),
                                         math.ceil(system.GROWTH * self.wall_capacity))
        states, lists = [], []
        for state, old in rows:
            fresh = system._update_list(self.template, state.positions)
            slots = None
            if self.wall_capacity is not None:
                slots, _ = near_wall_slots(state.positions, state.walls, self.skin,
                                           self.wall_capacity)
            states.append(on_new_list(state, old.idx, fresh, slots))
            lists.append(fresh)
        self.states = _stack(states)
        self.neighbors = _stack(lists)
        self._place()
        for member in self.members:
            if member is not None:
                member.reallocations += 1

    def _widen_skin(self, too_fast: np.ndarray) -> None:
        """Double the batch's skin (like a single run); members that outrun even the widest
        skin fail and the others go on."""
        if self.skin >= system.MAX_SKIN:
            # The step the member reached when it outran the skin, not its last sample's:
            # a violent run fails inside its first chunk.
            steps = np.asarray(self.states.step)
            for i in np.flatnonzero(too_fast):
                member = self.members[i]
                if member is not None:
                    step = int(steps[i])
                    self._finish(i, "failed",
                                 f"at step {step} a particle moves more than skin/2 = "
                                 f"{self.skin / 2:g} d in one step even with the widest "
                                 "skin: lower 'dt_factor'")
            return
        for i in np.flatnonzero(too_fast):
            if self.members[i] is not None:
                self.members[i].needs_wide = True
                self.members[i].widenings += 1
        self.skin = min(2.0 * self.skin, system.MAX_SKIN)
        self.skin_increases += 1
        self.neighbor_fns = self._make_fns(self.box0, self.skin, self.capacity_multiplier)
        self.advance = self._make_advance(self.physics, self.skin, self.width)
        self._reallocate(grow=False)
        print(f"notice: a particle moved more than half the skin in one step; {self._whose} "
              f"skin widened to {self.skin:g} d", file=sys.stderr)

    def _calm(self, i: int) -> bool:
        """Has member i's violent phase passed?  True when its largest one-step drift, of a
        particle or a wall, is below a quarter of the scenes' own skin: half the drift at
        which a fresh list at that skin is outrun, so that narrowing does not flip back at
        once.  Why it matters: at N = 500, sigma_c/sigma_e = 0.24, p = 0.01, a run left on a
        1.6 d skin stepped at about 25 steps/s, against about a thousand on its own skin."""
        state = _row(self.states, i)
        params = _row(self.params, i)
        dt = float(params.dt)
        drift = dt * (np.asarray(state.velocities, np.float64)
                      + 0.5 * dt * np.asarray(state.forces, np.float64))
        largest = float(np.sqrt(np.max(np.sum(drift**2, axis=-1))))
        if self.physics.moving_walls:
            wall = dt * (np.asarray(state.wall_velocities, np.float64) + 0.5 * dt
                         * np.asarray(state.wall_forces, np.float64) / float(params.wall_mass))
            largest = max(largest, float(np.max(np.abs(wall))))
        return largest < 0.25 * self.base_skin

    def _narrow_skin(self) -> None:
        """Back to the scenes' own skin once every member that needed a wider one has left
        or calmed down (:meth:`_calm`): a wide skin multiplies every member's pair work,
        about as (1 + skin)^3.  A member that outruns the narrow skin again widens it again."""
        if self.skin == self.base_skin or self.states is None or self.running == 0:
            return
        for i, member in enumerate(self.members):
            if member is not None and member.needs_wide and self._calm(i):
                member.needs_wide = False
        if any(m is not None and m.needs_wide for m in self.members):
            return
        self.skin = self.base_skin
        self.neighbor_fns = self._make_fns(self.box0, self.skin, self.capacity_multiplier)
        self.advance = self._make_advance(self.physics, self.skin, self.width)
        self._reallocate(grow=False)
        print(f"notice: the runs that needed a wider skin have left or calmed down; "
              f"{self._whose} skin is back to {self.skin:g} d", file=sys.stderr)

    # --- host loop --------------------------------------------------------------------
    def _snapshots(self, which) -> dict[int, dict[str, Any]]:
        step, kinetic, elastic, walls, count, wall_count, bonded = (
            np.asarray(a) for a in self._probe(self.states, self.neighbors.idx, self.params))
        out = {}
        for i in which:
            scene = self.members[i].scene
            w = walls[i].astype(np.float64)
            out[i] = {
                "step": int(step[i]),
                "sim_time": int(step[i]) * float(self.params.dt[i]) * scene.time_unit_s,
                "void_ratio": measure.void_ratio(w[3:] - w[:3], self.n),
                "Z": measure.mean_coordination(int(count[i]), self.n),
                "kinetic": float(kinetic[i]),
                "elastic": float(elastic[i]),
                "walls": w,
                "wall_contacts": int(wall_count[i]),
                "adhesion": float(bonded[i]),
            }
        return out

    def _finish(self, i: int, reason: str, failure: str = "") -> None:
        member = self.members[i]
        compaction = member.compaction
        compaction.state = _row(self.states, i)
        compaction.neighbors = _row(self.neighbors, i)
        compaction.skin = self.skin
        compaction.rebuilds = member.rebuilds
        compaction.reallocations = member.reallocations
        compaction.sublist_refreshes = member.refreshes
        compaction.sublist_fallbacks = member.fallbacks
        compaction.sublist_paired = member.paired
        compaction.skin_widenings = member.widenings
        wall_time = time.perf_counter() - member.started
        result = compaction.result(member.samples, reason, failure, wall_time)
        self.members[i] = None
        self.finished += 1
        self.failed += bool(failure)
        self.on_result(result)

    def _check(self, i: int, converged: np.ndarray) -> bool:
        """The single run's pre-chunk stop rules; True when member i has finished."""
        member = self.members[i]
        reason = system.stop_reason(member.scene, member.samples, bool(converged[i]))
        if reason is None:
            if converged[i] and not member.held:
                # Met, but it does not count yet: step on past it.
                member.held = True
                row = _row(self.params, i)
                self.params = _set_row(self.params, i,
                                       row._replace(stop_ratio=jnp.zeros_like(row.stop_ratio)))
            return False
        self._finish(i, reason)
        return True

    def _energy_met(self) -> np.ndarray:
        """The energy test of every slot at its own scene's stop_ratio (held members'
        compiled stop_ratio is 0)."""
        params = self.params
        if any(m is not None and m.held for m in self.members):
            ratios = np.asarray(params.stop_ratio).copy()
            for i, m in enumerate(self.members):
                if m is not None and m.held:
                    ratios[i] = m.scene.stop_ratio
            params = params._replace(stop_ratio=jnp.asarray(ratios, params.stop_ratio.dtype))
        return np.asarray(self._converged(self.states, params))

    def _start_afresh(self) -> None:
        """Forget the lists and skin of runs that have all left: the next member starts on
        its own lists at the scenes' skin, exactly as that run alone would.  Lists kept
        from earlier runs are at least as wide as the widest of them (a dense run leaves
        2-3x the slots), and a list's width changes the order of the slot sums: rounding
        that grows in a chaotic run, so a sweep point rerun alone would not be the same
        run.  At width 1 this happens between every two runs."""
        if self.skin != self.base_skin:
            self.skin = self.base_skin
            self.neighbor_fns = None
            self.advance = self._make_advance(self.physics, self.skin, self.width)
        self.template = None
        self.capacity = 0
        self.wall_capacity = 0
        self.states = self.neighbors = self.params = None

    def _fill(self) -> None:
        while True:
            if self.states is not None and self.running == 0 and self.pending:
                self._start_afresh()
            changed = False
            for i in range(self.width):
                if self.members[i] is None and self.pending:
                    self._put(i, self._new_member(self.pending.pop(0)))
                    changed = True
            if changed:
                self._place()
            converged = self._energy_met()
            for i in range(self.width):
                if self.members[i] is not None and self._check(i, converged):
                    changed = True
            if not changed:
                return

    @property
    def _whose(self) -> str:
        return "the run's" if self.width == 1 else "the batch's"

    @property
    def running(self) -> int:
        return sum(m is not None for m in self.members)

    def run(self) -> None:
        while True:
            self._narrow_skin()
            self._fill()
            active = [i for i, m in enumerate(self.members) if m is not None]
            if not active:
                return
            for i in active:
                member = self.members[i]
                step = member.samples[-1]["step"]
                member.target = step + min(self.series_every, member.scene.max_steps - step)
            before = np.asarray(self.states.step)
            self._chunk(active)
            after = np.asarray(self.states.step)
            self.particle_steps += int(np.sum(after - before)) * self.n
            active = [i for i in active if self.members[i] is not None]  # some failed
            snaps = self._snapshots(active)
            kinetic = np.asarray(self.states.kinetic)
            elastic = np.asarray(self.states.elastic)
            for i in active:
                member = self.members[i]
                if not (math.isfinite(float(kinetic[i])) and math.isfinite(float(elastic[i]))):
                    self._finish(i, "failed", f"non-finite energy at step {int(after[i])}")
                    continue
                member.samples.append(snaps[i])
                walls = snaps[i]["walls"]
                if not np.all(walls[3:] > walls[:3]):
                    self._finish(i, "failed", f"walls crossed at step {int(after[i])}")
                elif snaps[i]["Z"] > system.MAX_COORDINATION:
                    self._finish(i, "failed", system.beyond_the_model(snaps[i]["Z"],
                                                                      int(after[i])))
            if self.on_chunk is not None:
                self.on_chunk(self)

    def _chunk(self, active: list[int]) -> None:
        """Advance every active member to its target (less if it stops), handling overflow
        and skin widening like a single run's ``advance_steps``."""
        jnp = self.jnp
        while True:
            steps = np.asarray(self.states.step)
            n_steps = np.zeros(self.width, np.int64)
            for i in active:
                if self.members[i] is not None:
                    n_steps[i] = max(self.members[i].target - int(steps[i]), 0)
            if not np.any(n_steps):
                return
            self.states, self.neighbors, info = self.advance(
                self.states, self.neighbors, self.params, jnp.asarray(n_steps))
            rebuilds = np.asarray(info.rebuilds)
            refreshes, fallbacks = np.asarray(info.refreshes), np.asarray(info.fallbacks)
            paired = np.asarray(info.paired)
            for i in active:
                if self.members[i] is not None:
                    self.members[i].rebuilds += int(rebuilds[i])
                    self.members[i].refreshes += int(refreshes[i])
                    self.members[i].fallbacks += int(fallbacks[i])
                    self.members[i].paired += int(paired[i])
            too_fast = np.asarray(info.too_fast)
            if np.any(too_fast):
                self._widen_skin(too_fast)
                continue
            if bool(info.overflow):
                self._reallocate()
                continue
            return


class _Holder:
    """Duck-typed stand-in with a ``state`` attribute, for :meth:`Batch._wall_need`."""

    def __init__(self, state):
        self.state = state


@functools.cache
def _batched_converged():
    jax = system._jax()
    return jax.jit(jax.vmap(converged))


_PROBES: dict = {}


def _make_probe(physics):
    """Compiled per-member step, energies, walls and pair-contact count (for samples)."""
    if physics in _PROBES:
        return _PROBES[physics]
    jax = system._jax()
    def probe(state, idx, params):
        gap, _, _, _ = pair_geometry(state.positions, idx)
        rows = jnp.arange(idx.shape[0])
        touching = (gap < 0) & (rows[None, :] < idx.T)
        wall_gap, _ = nearest_walls(state.positions, state.walls)
        wall_touching = wall_gap < 0
        # The adhesion's potential energy released by the bonds now formed: f_c times the
        # overlap of every adhesive contact (the work the pull did closing them).
        bonded = jnp.sum(jnp.where(touching, -gap, 0.0)) if physics.adhesion else 0.0
        if physics.wall_adhesion:
            bonded = bonded + jnp.sum(jnp.where(wall_touching, -wall_gap, 0.0))
        return (state.step, state.kinetic, state.elastic, state.walls, jnp.sum(touching),
                jnp.sum(wall_touching), params.fc * bonded)

    batched = jax.jit(jax.vmap(probe))
    _PROBES[physics] = batched
    return batched
