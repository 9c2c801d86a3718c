"""Velocity-Verlet step and the compiled chunked advance.

The step follows LAMMPS/LIGGGHTS ``nve/sphere``: half kick, drift, forces evaluated with
the half-step velocities (damping and the tangential increment), half kick.  A chunk is
one compiled ``while_loop`` of steps that also rebuilds the neighbour list whenever the
next drift could take a particle more than skin/2 from where the list was built, and
stops early on the energy test, on a non-finite state, or on a list overflow.  Between
rebuilds a single run steps on a contact sub-list of the list (:func:`make_advance`).  The
host sees only chunk ends.
"""

from __future__ import annotations

import collections
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .contact import Physics
from .forces import PairedList, TieredList, mirror, pair_geometry, total_forces
from .neighbors import remap_history
from .state import Params, State
from .walls import near_wall_slots, pressure_forces

#: Moment of inertia of a sphere, m d^2 / 10, in reduced units.
INERTIA = 0.1


def rotational_energy(state: State, physics: Physics):
    if not physics.rotation:
        return jnp.zeros((), state.velocities.dtype)
    return 0.5 * INERTIA * jnp.sum(state.spins**2)


def kinetic_energy(state: State, params: Params, physics: Physics):
    """Translational and rotational energy of the particles plus the walls', as the
    reference's stop test counts it (docs/physics.md)."""
    energy = 0.5 * jnp.sum(state.velocities**2) + rotational_energy(state, physics)
    if physics.moving_walls:
        energy = energy + 0.5 * params.wall_mass * jnp.sum(state.wall_velocities**2)
    return energy


def compute_forces(state: State, idx, params: Params, physics: Physics,
                   predicted=None) -> State:
    """Forces at the current positions and velocities, stored into the state.

    ``predicted`` = (particle, wall) velocities at which the damping is evaluated (the
    step passes its prediction of the end-of-step velocities); None: the state's own."""
    result = total_forces(state.positions, state.velocities, state.spins, state.walls,
                          state.wall_velocities, idx, state.history, state.wall_history,
                          state.wall_slots, params, physics, predicted)
    wall_forces = result.wall_contact_forces
    if physics.moving_walls:
        wall_forces = wall_forces + pressure_forces(state.walls, params.pressure)
    return state._replace(forces=result.forces, torques=result.torques,
                          history=result.history, wall_history=result.wall_history,
                          wall_forces=wall_forces, elastic=result.elastic)


def step(state: State, idx, params: Params, physics: Physics) -> State:
    """One velocity-Verlet step (unit particle mass).

    The damping is evaluated at the end-of-step velocities predicted with the old forces,
    v(t) + dt F(t): its error per step is then O(dt^3), so it is second order like the
    rest of the scheme; the half-step velocities of LAMMPS's nve/sphere make it first order
    (5 % off a wall impact's exit speed at dt_factor 0.05); ``damping_velocity =
    "half_step"`` keeps that scheme for step-by-step comparisons with LAMMPS.  The
    tangential increment keeps the half-step velocity, which is the midpoint rule for the
    spring's elongation."""
    half = 0.5 * params.dt
    velocities = state.velocities + half * state.forces
    spins = state.spins
    if physics.rotation:
        spins = spins + (half / INERTIA) * state.torques
    walls, wall_velocities = state.walls, state.wall_velocities
    if physics.moving_walls:
        wall_velocities = wall_velocities + (half / params.wall_mass) * state.wall_forces
        walls = walls + params.dt * wall_velocities
    predicted = None
    if physics.damping and physics.predicted_damping:
        wall_predicted = wall_velocities
        if physics.moving_walls:
            wall_predicted = wall_velocities + (half / params.wall_mass) * state.wall_forces
        predicted = (velocities + half * state.forces, wall_predicted)
    positions = state.positions + params.dt * velocities
    state = state._replace(positions=positions, velocities=velocities, spins=spins,
                           walls=walls, wall_velocities=wall_velocities)
    state = compute_forces(state, idx, params, physics, predicted)
    velocities = state.velocities + half * state.forces
    if physics.rotation:
        spins = state.spins + (half / INERTIA) * state.torques
    if physics.moving_walls:
        wall_velocities = state.wall_velocities + (half / params.wall_mass) * state.wall_forces
    state = state._replace(velocities=velocities, spins=spins, wall_velocities=wall_velocities,
                           step=state.step + 1)
    return state._replace(kinetic=kinetic_energy(state, params, physics),
                          rotational=rotational_energy(state, physics))


def stop_energy(state: State, params: Params):
    """Kinetic energy the stop test compares: all of it, or without the spins' share."""
    return state.kinetic - (1.0 - params.rotation_in_stop) * state.rotational


def converged(state: State, params: Params):
    """The reference's stop test KE/E_el < stop_ratio (docs/physics.md; never met with
    stop_ratio = 0)."""
    return (state.elastic > 0) & (stop_energy(state, params) < params.stop_ratio * state.elastic)


def blown_up(state: State):
    return ~(jnp.isfinite(state.kinetic) & jnp.isfinite(state.elastic))


def drift_exceeds(state: State, params: Params, reference, limit):
    """Would the next drift put any particle more than ``limit`` from ``reference``?"""
    drift = params.dt * (state.velocities + 0.5 * params.dt * state.forces)
    moved = state.positions + drift - reference
    return jnp.max(jnp.sum(moved**2, axis=-1)) > limit**2


def next_drift_exceeds(state: State, params: Params, physics: Physics, half_skin):
    """Would the next drift put any particle, or any wall, more than skin/2 from where it
    was at the last list build?  (Then a pair or a particle-wall contact could be missed.)"""
    half = 0.5 * params.dt
    exceeds = drift_exceeds(state, params, state.reference_positions, half_skin)
    if physics.moving_walls:
        wall_drift = params.dt * (state.wall_velocities
                                  + (half / params.wall_mass) * state.wall_forces)
        wall_moved = state.walls + wall_drift - state.reference_walls
        exceeds = exceeds | (jnp.max(jnp.abs(wall_moved)) > half_skin)
    return exceeds


def rebuild(state: State, neighbors, skin: float):
    """Fresh neighbour (and near-wall) lists at the current positions, springs remapped.

    Returns ``(state, neighbors, overflow)``; on overflow the old, valid lists are kept.
    """
    fresh = neighbors.update(state.positions)
    overflow = fresh.did_buffer_overflow.astype(bool)
    slots = None
    if state.wall_slots is not None:
        slots, near = near_wall_slots(state.positions, state.walls, skin,
                                      state.wall_slots.shape[0])
        overflow = overflow | (near > slots.shape[0])
    history = remap_history(neighbors.idx, fresh.idx, state.history)
    kept = jax.tree_util.tree_map(
        lambda old, new: jnp.where(overflow, old, new),
        (neighbors, state.history, state.reference_positions, state.wall_slots,
         state.reference_walls),
        (fresh, history, state.positions, slots, state.walls))
    neighbors, history, reference, slots, reference_walls = kept
    state = state._replace(history=history, reference_positions=reference, wall_slots=slots,
                           reference_walls=reference_walls)
    return state, neighbors, overflow


class ChunkInfo(NamedTuple):
    overflow: jnp.ndarray  # the list built at the end overflowed (state still valid)
    rebuilds: jnp.ndarray
    too_fast: jnp.ndarray  # one step would move a particle more than skin/2 from a fresh list
    refreshes: jnp.ndarray  # contact sub-lists built (0 when the chunk steps on the full list)
    fallbacks: jnp.ndarray  # sub-list periods stepped on the full list instead (see below)
    paired: jnp.ndarray  # sub-list periods stepped on the paired sub-list


#: XLA:CPU's preferred vector width for the step loops, in bits.  On this project's AVX-512
#: machine XLA's default timed like 256-bit vectors; with 512 a step took 0.90 of the
#: default's at N = 500 and 0.92 at N = 2000 (float64, interleaved in one process;
#: docs/performance.md).
#: A CPU without AVX-512 keeps its own widest vectors: the setting is a preference.
CPU_VECTOR_BITS = 512


def compile_loop(fn):
    """``jax.jit`` of a step loop, with :data:`CPU_VECTOR_BITS` when the backend is a CPU."""
    if jax.default_backend() != "cpu":
        return jax.jit(fn)
    return jax.jit(fn, compiler_options={"xla_cpu_prefer_vector_width": CPU_VECTOR_BITS})


#: How many times each compiled chunk was traced (one per shape; the sweep logs it).
TRACES: collections.Counter = collections.Counter()

#: Margin (in d) of the contact sub-list: the pairs of the neighbour list within this gap
#: of contact, refreshed from the list whenever a particle has moved half of it.
CONTACT_MARGIN = 0.05


#: Sub-list width for lists up to DENSE_LIST_WIDTH slots: at most 12 unit spheres fit
#: around one with their centres within 1.045 d (13 need 1.0453 d: Tammes), so with overlaps
#: small a row within the 0.05 d margin rarely holds more.  Lists that wide come from the
#: default skin (12-24 slots in the finite-size series' runs); wider ones, from skins
#: widened for deformable particles, keep 0.6 of their width (not measured).
DENSE_SUBLIST_WIDTH = 12
DENSE_LIST_WIDTH = 32
#: The narrowest sub-list, and the whole sub-list of lists up to NARROW_LIST_WIDTH slots:
#: the widest row within the margin held 8-9 partners at the stages measured at N = 500,
#: 2000 and 5000, and a step costs in proportion to the slots, 0.89-0.92 of a 10-slot
#: sub-list's at 9 (benchmarks/sublist_width.py; docs/performance.md).  A period with a
#: fuller row (10 in the jammed state) steps on a wider sub-list (:func:`wider_widths`) or
#: the full list: the same sums, so the trajectory depends on this width only by rounding.
SUBLIST_MIN_WIDTH = 9
#: Lists are rounded up to a multiple of neighbors.LIST_QUANTUM, so the 13-15-slot lists of
#: N = 500-17 657 are 16 wide; they keep the 9 slots they had unrounded.
NARROW_LIST_WIDTH = 16

#: The tiered contact list (forces.TieredList): 6 slots for every row, and the further
#: partners of at most 15 % of the rows.  Within the 0.05 d margin at N = 17 657 (step
#: 3000) 7.9 % of the rows held more than 6 partners, 1.1 % more than 7; a step on the
#: tiers cost 0.64 of the 10-slot sub-list's (docs/performance.md).  A period with more
#: such rows steps on the plain sub-list.  The tiers took the place of a 10-slot sub-list
#: for periods whose widest row fits it: every variant is one more compiled step loop,
#: and XLA:CPU maps memory for each compiled kernel (a process may hold 65 530 maps).
TIER_WIDTH = 6
TIER_ROWS = 0.15
#: The tiers only from this N on: at N = 500, 2000 and 5000 a step on them cost 1.1-1.5x
#: the plain sub-list's (benchmarks/tiered_list.py), and they make a compiled chunk 1.7x
#: as long to compile.
TIER_MIN_N = 10_000


def tier_rows(n: int) -> int:
    """Rows of the second tier for N particles (static)."""
    return max(1, math.ceil(TIER_ROWS * n))


def split_tiers(sub, springs, count, width: int, rows: int):
    """The sub-list ``sub`` (N, W) and its springs (3, W, N) as a :class:`TieredList` of
    ``width`` main slots and at most ``rows`` further rows, and its springs (main, rest);
    ``count`` (N,) are the rows' partners."""
    n = sub.shape[0]
    listed = jnp.nonzero(count > width, size=rows, fill_value=n)[0].astype(jnp.int32)
    at, real = jnp.minimum(listed, n - 1), listed < n
    rest = jnp.where(real[:, None], sub[at, width:], n).astype(sub.dtype)
    tiers = TieredList(sub[:, :width], listed, rest)
    if springs is None:
        return tiers, None
    far = jnp.where(real[None, None, :], springs[:, width:][:, :, at], 0.0)
    return tiers, (springs[:, :width], far.astype(springs.dtype))


def join_tiers(springs, listed, n: int):
    """(main, rest) springs of a :class:`TieredList` back to the sub-list's (3, W, N)."""
    if springs is None:
        return None
    main, rest = springs
    full = jnp.concatenate([main, jnp.zeros((3, rest.shape[1], n), main.dtype)], axis=1)
    return full.at[:, main.shape[1]:, listed].set(rest, mode="drop")


#: The paired sub-list (forces.PairedList): room for this many pairs per particle.  Within
#: the 0.05 d margin the N = 500 grid's states measured hold 2.4-2.9 pairs per particle,
#: 3.3 at its most cohesive point (sigma_c = 400).  The room past the law's first segment
#: (forces.PAIR_SEGMENT, 2.5) costs a step 3-6 % when it holds no pair (17-22 % before the
#: segments; docs/performance.md, "The paired sub-list").  A period with more pairs steps
#: on the plain sub-lists (the tiers from their N on).
PAIR_CAPACITY = 3.5
#: The paired sub-list from this N on (as the wider sub-lists).  From the tiers' N on, a
#: period whose pairs do not fit steps on the tiers: at N = 17 657 a period lasts about 29
#: steps, and once the pairs' build cost 1.7 ms instead of 6.9 (about half a step) whole
#: runs there stepped in 0.65-0.72 of the tiers' time a step (0.61-0.84 before the law's
#: segments).
PAIR_MIN_N = 500


def pair_capacity(n: int) -> int:
    """Pairs of the paired sub-list for N particles (static)."""
    return max(1, math.ceil(PAIR_CAPACITY * n))


def pair_count(idx, keep):
    """The pairs among the kept slots of the Dense list ``idx`` (each sits in two rows)."""
    rows = jnp.arange(idx.shape[0], dtype=idx.dtype)[None, :]
    return jnp.sum(keep & (rows < idx.T))


def split_pairs(sub, springs, capacity: int):
    """The symmetric sub-list ``sub`` (N, W) and its springs (3, W, N) as a
    :class:`~jaxcompact.forces.PairedList` of ``capacity`` pairs, the pairs' springs
    (3, 1, P), and the number of pairs (the list is complete when it is at most
    ``capacity``).

    Built once a period, so its cost counts where periods are short (about 29 steps at
    N = 17 657).  XLA:CPU's cumulative sum over all N * W slots and ``jnp.nonzero`` on
    them took 5.3 of the 6.9-7.4 ms of the first build there, and its (N, W, W) search for
    each mirrored slot's pair 2.5 ms; this one ranks the slots row by row and places each
    pair with one scatter, and takes 1.7 ms (the same lists to the bit;
    docs/performance.md, "The paired sub-list")."""
    n, w = sub.shape
    cols = sub.T  # (W, N): the PairedList's layout
    valid = cols < n
    owned = valid & (jnp.arange(n, dtype=sub.dtype)[None] < cols)  # the row is the first
    within, total = [], jnp.zeros(n, jnp.int32)
    for k in range(w):  # each row's owned slots up to slot k: W adds, not a scan
        total = total + owned[k].astype(jnp.int32)
        within.append(total)
    ends = jnp.cumsum(total, dtype=jnp.int32)  # (N,): each row's pairs end here
    count = ends[-1]
    rank = jnp.where(owned, (ends - total)[None] + jnp.stack(within) - 1, capacity)
    # Each pair's slot * N + row, from the one owned slot that ranks it.
    code = jnp.full(capacity, w * n, jnp.int32).at[rank.reshape(-1)].set(
        jnp.arange(w * n, dtype=jnp.int32), mode="drop")
    pair = jnp.arange(capacity, dtype=jnp.int32)
    real = pair < count
    slot, row = jnp.minimum(code // n, w - 1), code % n
    first = jnp.where(real, row, n).astype(sub.dtype)
    second = jnp.where(real, cols[slot, row], n).astype(sub.dtype)
    # A mirrored slot's pair sits in its partner's row, at the slot that row gave it.
    partner, back = jnp.minimum(second, n - 1), jnp.zeros(capacity, jnp.int32)
    for k in range(1, w):
        back = jnp.where(cols[k][partner] == first, k, back)
    source = rank.at[back, second].set(pair, mode="drop")  # padding (second = N) dropped
    source = jnp.where(source < capacity, source, capacity)
    paired = PairedList(first, second, source, valid & ~owned)
    if springs is None:
        return paired, None, count
    picked = springs[:, slot, row]  # (3, P)
    return paired, jnp.where(real[None], picked, 0.0)[:, None, :].astype(springs.dtype), count


def join_pairs(springs, paired):
    """The pairs' springs (3, 1, P) back to every slot of the sub-list (3, W, N): a
    mirrored slot's spring is its pair's, negated (as the plain sub-list's law leaves it)."""
    if springs is None:
        return None
    return jnp.stack([mirror(c, paired, True) for c in springs])


#: The wider sub-lists only from this N on: at N = 60 one made a chunk 1.43x as long to
#: compile (10.2 s against 7.2, medians of three, no cache), at N = 500 1.09x (6.8 s against
#: 6.3), and small runs are short, so there the compilation is the larger part.
WIDER_MIN_N = 500


def wider_widths(width: int, list_width: int) -> tuple[int, ...]:
    """Slots of the wider sub-lists (static) for the periods whose widest row within the
    margin does not fit the ``width``-slot one: one slot more, and
    :data:`DENSE_SUBLIST_WIDTH`, each if narrower than the list.

    In the jammed state of the N = 500 grid's long runs the widest row held 10 partners,
    one more than the 9-slot sub-list, at every sample taken, and a strongly cohesive run
    (sigma_c = 400) held 12 on a 16-slot list for its first 50 000 steps.  Those periods
    stepped on the whole 12- or 16-slot list: a step 1.3x and 1.85x the 9-slot sub-list's
    (docs/performance.md).  An unused wider sub-list costs a step nothing measurable
    (0.95 and 1.01).  Below :data:`WIDER_MIN_N` particles there are none."""
    return tuple(w for w in sorted({width + 1, DENSE_SUBLIST_WIDTH}) if width < w < list_width)


def contact_width(list_width: int) -> int:
    """Slots of the contact sub-list for a neighbour list ``list_width`` wide (static).

    The widest row within 0.05 d of contact held 7-9 partners at the stages measured at
    N = 500 and 17 657 (benchmarks/contact_sublist.py, sublist_width.py); a sub-list
    period with a wider row steps on the full list, so a width too small costs speed,
    never correctness.  Capping the width at 12 for the 24-slot list of a whole N = 17 657
    run cost 0.82 of the run's wall time (0 fallbacks, the same e and Z to the bit;
    docs/performance.md)."""
    if list_width <= NARROW_LIST_WIDTH:
        return SUBLIST_MIN_WIDTH
    width = max(SUBLIST_MIN_WIDTH, math.ceil(0.6 * list_width))
    if list_width <= DENSE_LIST_WIDTH:
        width = min(width, DENSE_SUBLIST_WIDTH)
    return width


def contact_sublist(positions, idx, margin, width: int):
    """The slots of the Dense list ``idx`` (N, M) whose gap is below ``margin``, packed to
    the front of each row in list order, ``width`` of them per row.

    Returns ``(sel, inv, sub, over)``: ``sel`` (width, N) the list slot of each sub-list
    slot (M = none), ``inv`` (M, N) the sub-list slot of each list slot (width = none),
    ``sub`` (N, width) the partners (N = none, like the list's padding), and ``over``,
    True when some row has more than ``width`` such partners (then the sub-list is
    incomplete and must not be used)."""
    return pack_sublist(idx, *within_margin(positions, idx, margin), width)


def within_margin(positions, idx, margin):
    """(keep, place) of the list's slots: whether each is within ``margin`` of contact,
    and its place among its row's kept slots (M, N); the widest row holds
    ``place[-1].max() + 1``."""
    gap, _, _, valid = pair_geometry(positions, idx)
    keep = valid & (gap < margin)  # (M, N)
    return keep, jnp.cumsum(keep, axis=0, dtype=jnp.int32) - 1


def pack_sublist(idx, keep, place, width: int):
    """:func:`contact_sublist` from :func:`within_margin`'s ``keep`` and ``place``."""
    n, m = idx.shape
    over = jnp.any(place[-1] >= width)
    target = jnp.where(keep & (place < width), place, width)
    rows = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None, :], (m, n))
    slot = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32)[:, None], (m, n))
    sel = jnp.full((width, n), m, jnp.int32).at[target, rows].set(slot, mode="drop")
    inv = jnp.full((m, n), width, jnp.int32).at[slot, rows].set(target, mode="drop")
    sub = jnp.where(sel < m, jnp.take_along_axis(idx.T, jnp.minimum(sel, m - 1), axis=0), n)
    return sel, inv, sub.T.astype(idx.dtype), over


def springs_to_sublist(history, sel):
    """Springs (3, M, N) of the list's slots -> (3, width, N) of the sub-list's."""
    if history is None:
        return None
    m = history.shape[1]
    picked = jnp.take_along_axis(history, jnp.minimum(sel, m - 1)[None], axis=1)
    return jnp.where((sel < m)[None], picked, 0.0).astype(history.dtype)


def springs_to_list(history, inv):
    """Springs (3, width, N) of the sub-list -> (3, M, N) of the list (zero elsewhere:
    every pair outside the sub-list was out of contact, so its spring was zero)."""
    if history is None:
        return None
    padded = jnp.concatenate([history, jnp.zeros_like(history[:, :1])], axis=1)
    return jnp.take_along_axis(padded, inv[None], axis=1)


@functools.cache
def make_advance(physics: Physics, skin: float, margin: float = CONTACT_MARGIN,
                 width: int | None = None, use_tiers: bool = True,
                 wider: tuple[int, ...] | None = None, use_pairs: bool = True):
    """:func:`advance_program`, compiled (:func:`compile_loop`)."""
    return compile_loop(advance_program(physics, skin, margin, width, use_tiers, wider,
                                        use_pairs))


def advance_program(physics: Physics, skin: float, margin: float = CONTACT_MARGIN,
                    width: int | None = None, use_tiers: bool = True,
                    wider: tuple[int, ...] | None = None, use_pairs: bool = True):
    """``advance(state, neighbors, params, n_steps) -> (state, neighbors, info)``, to be
    compiled on its own (:func:`make_advance`) or inside a larger program.

    Runs up to ``n_steps`` steps (a traced number, so chunk length never recompiles).
    A list that overflows when rebuilt is never used: the chunk ends with the state and the
    last valid list, and ``info.overflow`` tells the host to reallocate.

    With ``margin`` > 0 (and a list wider than :func:`contact_width`), the steps use a
    contact sub-list: the list's pairs within ``margin`` of contact, rebuilt from the list
    (a gap pass, no cell search) whenever a particle has moved ``margin``/2 since, so that
    no pair outside it can touch before then.  The law then runs on about half the slots
    of a reference-size list (whose width is set by its most crowded row and its skin).
    The springs move to the sub-list's slots and back exactly; the forces are the same sums
    in the same order, so the trajectory equals the full list's to rounding.  A period in
    which some row has more than the sub-list's width within the margin, or a particle
    would drift margin/2 in one step, runs on the narrowest of the wider sub-lists
    ``wider`` that its widest row fits (None: :func:`wider_widths`; none with the tiers,
    whose runs did not fall back), and on the full list when none does.  ``width``: the
    sub-list's slots, None for :func:`contact_width` of the list's width (benchmarks
    compare others: a fixed width also switches the tiers off).

    A period in which at most :func:`tier_rows` rows hold more than :data:`TIER_WIDTH`
    partners within the margin steps on the sub-list split in two tiers
    (:class:`~jaxcompact.forces.TieredList`; ``use_tiers``): the same pairs, each row's sum
    its first slots' chain plus its further slots' chain, so equal to the plain sub-list's
    to rounding.

    From :data:`PAIR_MIN_N` on (``use_pairs``), a period whose pairs within the margin fit
    :func:`pair_capacity` steps on the paired sub-list
    (:class:`~jaxcompact.forces.PairedList`), before the tiers and the wider sub-lists:
    the law once per pair instead of once per slot of each of its two rows, every slot's
    value its pair's, summed in the plain sub-list's order, so equal to it to rounding.
    """
    half_skin = 0.5 * skin
    fixed_width = width

    def advance(state: State, neighbors, params: Params, n_steps):
        TRACES[(physics, skin, 1)] += 1  # runs only when traced: counts compilations
        limit = state.step + n_steps
        width = contact_width(neighbors.idx.shape[1]) if fixed_width is None else fixed_width
        use_sublist = margin > 0 and width < neighbors.idx.shape[1]
        n = neighbors.idx.shape[0]
        rows = tier_rows(n)
        tiered = use_tiers and fixed_width is None and width > TIER_WIDTH and n >= TIER_MIN_N
        if tiered:
            spares = ()
        elif wider is None:
            spares = wider_widths(width, neighbors.idx.shape[1]) if n >= WIDER_MIN_N else ()
        else:
            spares = tuple(sorted(w for w in wider if width < w < neighbors.idx.shape[1]))

        pairs = None
        if use_pairs and fixed_width is None and use_sublist and n >= PAIR_MIN_N:
            pairs = pair_capacity(n)
            pair_slots = max((width, *spares))  # the widest sub-list: its slots cost little

        def running(s):
            return (s.step < limit) & ~converged(s, params) & ~blown_up(s)

        def inner_cond(s):
            return running(s) & ~next_drift_exceeds(s, params, physics, half_skin)

        def on_full_list(s, nbrs):
            return lax.while_loop(inner_cond, lambda t: step(t, nbrs.idx, params, physics), s)

        def on_sublists(s, nbrs):
            """Steps until the list itself needs a rebuild, each sub-list period on a fresh
            sub-list."""

            def period(carry):
                s, refreshes, fallbacks, paired = carry
                keep, place = within_margin(s.positions, nbrs.idx, margin)
                reference = s.positions
                widest = jnp.max(place[-1]) + 1
                drifts = drift_exceeds(s, params, reference, 0.5 * margin)
                over = (widest > width) | drifts

                def sub_cond(t):
                    return inner_cond(t) & ~drift_exceeds(t, params, reference, 0.5 * margin)

                def with_sublist(w):
                    def run(s):
                        sel, inv, sub, _ = pack_sublist(nbrs.idx, keep, place, w)
                        t = s._replace(history=springs_to_sublist(s.history, sel))
                        t = lax.while_loop(sub_cond, lambda t: step(t, sub, params, physics),
                                           t)
                        return t._replace(history=springs_to_list(t.history, inv))
                    return run

                def with_tiers(s):
                    sel, inv, sub, _ = pack_sublist(nbrs.idx, keep, place, width)
                    tiers, springs = split_tiers(sub, springs_to_sublist(s.history, sel),
                                                 place[-1] + 1, TIER_WIDTH, rows)
                    t = s._replace(history=springs)
                    t = lax.while_loop(sub_cond, lambda t: step(t, tiers, params, physics), t)
                    springs = join_tiers(t.history, tiers.rows, n)
                    return t._replace(history=springs_to_list(springs, inv))

                def with_pairs(s):
                    sel, inv, sub, _ = pack_sublist(nbrs.idx, keep, place, pair_slots)
                    paired, springs, _ = split_pairs(sub, springs_to_sublist(s.history, sel),
                                                     pairs)
                    t = s._replace(history=springs)
                    t = lax.while_loop(sub_cond, lambda t: step(t, paired, params, physics), t)
                    return t._replace(history=springs_to_list(join_pairs(t.history, paired),
                                                              inv))

                branches = [lambda s: on_full_list(s, nbrs), with_sublist(width)]
                choice = jnp.where(over, 0, 1)
                full = over
                if tiered:
                    crowded = jnp.sum(place[-1] + 1 > TIER_WIDTH)
                    branches.append(with_tiers)
                    choice = jnp.where(~over & (crowded <= rows), 2, choice)
                for w in reversed(spares):  # the narrowest that fits wins
                    branches.append(with_sublist(w))
                    fits = ~drifts & (widest <= w)
                    choice = jnp.where(over & fits, len(branches) - 1, choice)
                    full = full & ~fits
                if pairs is not None:  # unless the state holds more pairs than it has room
                    branches.append(with_pairs)
                    fits = (~drifts & (widest <= pair_slots)
                            & (pair_count(nbrs.idx, keep) <= pairs))
                    choice = jnp.where(fits, len(branches) - 1, choice)
                    full = full & ~fits
                    paired = paired + fits.astype(jnp.int32)
                s = lax.switch(choice, branches, s)
                return s, refreshes + 1, fallbacks + full.astype(jnp.int32), paired

            zero = jnp.asarray(0, jnp.int32)
            return lax.while_loop(lambda c: inner_cond(c[0]), period, (s, zero, zero, zero))

        def outer_cond(carry):
            s, _, overflow, _, idle, _, _, _ = carry
            return running(s) & ~overflow & (idle < 2)

        def outer_body(carry):
            s, nbrs, _, rebuilds, idle, refreshes, fallbacks, paired = carry
            before = s.step
            if use_sublist:
                s, fresh, fell, on_pairs = on_sublists(s, nbrs)
                refreshes, fallbacks = refreshes + fresh, fallbacks + fell
                paired = paired + on_pairs
            else:
                s = on_full_list(s, nbrs)
            # No step right after a rebuild means a single drift exceeds skin/2.
            idle = jnp.where(s.step == before, idle + 1, 0)
            s, nbrs, overflow = rebuild(s, nbrs, skin)
            return s, nbrs, overflow, rebuilds + 1, idle, refreshes, fallbacks, paired

        zero = jnp.asarray(0, jnp.int32)
        init = (state, neighbors, jnp.asarray(False), zero, zero, zero, zero, zero)
        state, neighbors, overflow, rebuilds, idle, refreshes, fallbacks, paired = (
            lax.while_loop(outer_cond, outer_body, init))
        return state, neighbors, ChunkInfo(overflow, rebuilds, idle >= 2, refreshes,
                                           fallbacks, paired)

    return advance


class BatchInfo(NamedTuple):
    overflow: jnp.ndarray  # scalar: a member's rebuilt list overflowed (all states valid)
    rebuilds: jnp.ndarray  # (B,) list builds of each member in the chunk
    too_fast: jnp.ndarray  # (B,) a fresh list could not take a single step
    refreshes: jnp.ndarray  # (B,) contact sub-lists built (0: the vmapped program has none)
    fallbacks: jnp.ndarray  # (B,) sub-list periods stepped on the full list instead
    paired: jnp.ndarray  # (B,) sub-list periods stepped on the paired sub-list


def _where(mask, new, old):
    """Per-member select over the leading (batch) axis of two pytrees."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _gather(tree, ids):
    return jax.tree_util.tree_map(lambda x: jnp.take(x, ids, axis=0, mode="clip"), tree)


def _scatter(tree, ids, mask, sub):
    """Write ``sub`` back at rows ``ids`` where ``mask``; ids past the batch are dropped."""
    return jax.tree_util.tree_map(
        lambda full, part: full.at[ids].set(
            jnp.where(mask.reshape(mask.shape + (1,) * (part.ndim - 1)), part,
                      jnp.take(full, ids, axis=0, mode="clip")), mode="drop"),
        tree, sub)


@functools.cache
def make_batched_advance(physics: Physics, skin: float, batch: int):
    """Compiled ``advance(states, neighbors, params, n_steps) -> (states, neighbors, info)``
    for ``batch`` systems stacked on a leading axis (``n_steps`` is per member; 0 idles a
    slot).

    Each member follows exactly the schedule of :func:`make_advance`: it is stepped while
    it runs and rebuilt when *its own* next drift could exceed skin/2, plus once at the end
    of the chunk.  Under ``vmap`` a per-member ``cond`` would rebuild every member at every
    step, so the step loop instead pauses the whole batch as soon as any running member
    needs a list, rebuilds only the members that do (gathered, at most ``width`` at a time),
    and goes on.  A member's trajectory therefore does not depend on its batch companions.
    """
    if batch == 1:
        return _width_one(physics, skin)
    half_skin = 0.5 * skin
    width = max(1, -(-batch // 8))
    v_step = jax.vmap(lambda s, idx, p: step(s, idx, p, physics))
    v_exceeds = jax.vmap(lambda s, p: next_drift_exceeds(s, p, physics, half_skin))
    v_rebuild = jax.vmap(lambda s, n: rebuild(s, n, skin))
    v_converged = jax.vmap(converged)
    v_blown = jax.vmap(blown_up)

    def advance(states: State, neighbors, params: Params, n_steps):
        TRACES[(physics, skin, batch)] += 1
        limit = states.step + n_steps
        worked = n_steps > 0

        def running(s):
            return (s.step < limit) & ~v_converged(s, params) & ~v_blown(s)

        def inner_cond(carry):
            s, _ = carry
            live = running(s)
            return jnp.any(live) & ~jnp.any(live & v_exceeds(s, params))

        def outer_cond(carry):
            s, _, overflow, idle, _, _ = carry
            return jnp.any(running(s)) & ~overflow & ~jnp.any(idle >= 2)

        def outer_body(carry):
            s, nbrs, overflow, idle, stepped, rebuilds = carry

            def inner_body(c):
                t, moved = c
                live = running(t)
                return _where(live, v_step(t, nbrs.idx, params), t), moved | live

            s, stepped = lax.while_loop(inner_cond, inner_body, (s, stepped))
            need = running(s) & v_exceeds(s, params)
            ids = jnp.nonzero(need, size=width, fill_value=batch)[0]
            valid = ids < batch
            fresh_s, fresh_n, failed = v_rebuild(_gather(s, ids), _gather(nbrs, ids))
            ok = valid & ~failed
            s = _scatter(s, ids, ok, fresh_s)
            nbrs = _scatter(nbrs, ids, ok, fresh_n)
            # A member rebuilt twice without a step in between outruns any fresh list.
            again = jnp.where(jnp.take(stepped, ids, mode="clip"), 0,
                              jnp.take(idle, ids, mode="clip") + 1)
            idle = idle.at[ids].set(again, mode="drop")
            stepped = stepped.at[ids].set(False, mode="drop")
            rebuilds = rebuilds.at[ids].add(1, mode="drop")
            return s, nbrs, overflow | jnp.any(valid & failed), idle, stepped, rebuilds

        zeros = jnp.zeros(batch, jnp.int32)
        init = (states, neighbors, jnp.asarray(False), zeros, jnp.zeros(batch, bool), zeros)
        states, neighbors, overflow, idle, _, rebuilds = lax.while_loop(
            outer_cond, outer_body, init)
        too_fast = idle >= 2

        def closing(args):
            # Every member that ran ends the chunk on a fresh list, as a single run does.
            s, nbrs = args
            fresh_s, fresh_n, failed = v_rebuild(s, nbrs)
            mask = worked & ~v_blown(s) & ~failed
            return (_where(mask, fresh_s, s), _where(mask, fresh_n, nbrs),
                    jnp.any(worked & ~v_blown(s) & failed), mask.astype(jnp.int32))

        def skip(args):
            return args[0], args[1], jnp.asarray(False), zeros

        states, neighbors, late, closed = lax.cond(
            ~overflow & ~jnp.any(too_fast), closing, skip, (states, neighbors))
        none = jnp.zeros_like(rebuilds)
        return states, neighbors, BatchInfo(overflow | late, rebuilds + closed, too_fast,
                                            none, none, none)

    return compile_loop(advance)


def _width_one(physics: Physics, skin: float):
    """The batched interface around :func:`make_advance` for a batch of one (a single run):
    the same schedule as an unbatched advance, without the per-step selects over the
    whole state that the vmapped program pays for members that may idle.  Measured on the
    peer scene (N = 17 657, float32): 9.6 ms per step through the vmapped program against
    5.8-7.4 ms unbatched.  The slot axis is taken off and put back inside the compiled
    program: done eagerly, leaf by leaf, it cost 76 ms per chunk at N = 500 (9 % of a
    3000-step run)."""
    single = advance_program(physics, skin)  # compile options go on the outer jit only
    row = functools.partial(jax.tree_util.tree_map, lambda x: x[0])
    stack = functools.partial(jax.tree_util.tree_map, lambda x: x[None])

    def advance(states: State, neighbors, params: Params, n_steps):
        state, nbrs, info = single(row(states), row(neighbors), row(params), n_steps[0])
        return stack(state), stack(nbrs), BatchInfo(info.overflow, info.rebuilds[None],
                                                    info.too_fast[None],
                                                    info.refreshes[None],
                                                    info.fallbacks[None],
                                                    info.paired[None])

    return compile_loop(advance)


@functools.cache
def make_helpers(physics: Physics):
    """Compiled force evaluation and kinetic energy, shared by every system of a physics."""
    forces = jax.jit(lambda s, idx, p: compute_forces(s, idx, p, physics))
    kinetic = jax.jit(lambda s, p: s._replace(kinetic=kinetic_energy(s, p, physics),
                                              rotational=rotational_energy(s, physics)))
    return forces, kinetic
