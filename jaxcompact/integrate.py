"""Velocity-Verlet step and the compiled chunked advance.

The step follows LAMMPS/LIGGGHTS ``nve/sphere``: half kick, drift, forces evaluated with
the half-step velocities (damping and the tangential increment), half kick.  A chunk is
one compiled ``while_loop`` of steps that also rebuilds the neighbour list whenever the
next drift could take a particle more than skin/2 from where the list was built, and
stops early on the energy test, on a non-finite state, or on a list overflow.  The host
sees only chunk ends.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .contact import Physics
from .forces import total_forces
from .neighbors import remap_history
from .state import Params, State
from .walls import near_wall_slots, pressure_forces

#: Moment of inertia of a sphere, m d^2 / 10, in reduced units.
INERTIA = 0.1


def rotational_energy(state: State, physics: Physics):
    if not physics.friction:
        return jnp.zeros((), state.velocities.dtype)
    return 0.5 * INERTIA * jnp.sum(state.spins**2)


def kinetic_energy(state: State, params: Params, physics: Physics):
    """Translational and rotational energy of the particles plus the walls' (SPEC 1)."""
    energy = 0.5 * jnp.sum(state.velocities**2) + rotational_energy(state, physics)
    if physics.moving_walls:
        energy = energy + 0.5 * params.wall_mass * jnp.sum(state.wall_velocities**2)
    return energy


def compute_forces(state: State, idx, params: Params, physics: Physics) -> State:
    """Forces at the current positions and velocities, stored into the state."""
    result = total_forces(state.positions, state.velocities, state.spins, state.walls,
                          state.wall_velocities, idx, state.history, state.wall_history,
                          state.wall_slots, params, physics)
    wall_forces = result.wall_contact_forces
    if physics.moving_walls:
        wall_forces = wall_forces + pressure_forces(state.walls, params.pressure)
    return state._replace(forces=result.forces, torques=result.torques,
                          history=result.history, wall_history=result.wall_history,
                          wall_forces=wall_forces, elastic=result.elastic)


def step(state: State, idx, params: Params, physics: Physics) -> State:
    """One velocity-Verlet step (unit particle mass)."""
    half = 0.5 * params.dt
    velocities = state.velocities + half * state.forces
    spins = state.spins
    if physics.friction:
        spins = spins + (half / INERTIA) * state.torques
    walls, wall_velocities = state.walls, state.wall_velocities
    if physics.moving_walls:
        wall_velocities = wall_velocities + (half / params.wall_mass) * state.wall_forces
        walls = walls + params.dt * wall_velocities
    positions = state.positions + params.dt * velocities
    state = state._replace(positions=positions, velocities=velocities, spins=spins,
                           walls=walls, wall_velocities=wall_velocities)
    state = compute_forces(state, idx, params, physics)
    velocities = state.velocities + half * state.forces
    if physics.friction:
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
    """The SPEC stop test KE/E_el < stop_ratio (never met with stop_ratio = 0)."""
    return (state.elastic > 0) & (stop_energy(state, params) < params.stop_ratio * state.elastic)


def blown_up(state: State):
    return ~(jnp.isfinite(state.kinetic) & jnp.isfinite(state.elastic))


def next_drift_exceeds(state: State, params: Params, physics: Physics, half_skin):
    """Would the next drift put any particle, or any wall, more than skin/2 from where it
    was at the last list build?  (Then a pair or a particle-wall contact could be missed.)"""
    half = 0.5 * params.dt
    drift = params.dt * (state.velocities + half * state.forces)
    moved = state.positions + drift - state.reference_positions
    exceeds = jnp.max(jnp.sum(moved**2, axis=-1)) > half_skin**2
    if physics.moving_walls:
        wall_drift = params.dt * (state.wall_velocities
                                  + (half / params.wall_mass) * state.wall_forces)
        wall_moved = state.walls + wall_drift - state.reference_walls
        exceeds = exceeds | (jnp.max(jnp.abs(wall_moved)) > half_skin)
    return exceeds


class ChunkInfo(NamedTuple):
    overflow: jnp.ndarray  # the list built at the end overflowed (state still valid)
    rebuilds: jnp.ndarray
    too_fast: jnp.ndarray  # one step would move a particle more than skin/2 from a fresh list


@functools.cache
def make_advance(physics: Physics, skin: float):
    """Compiled ``advance(state, neighbors, params, n_steps) -> (state, neighbors, info)``.

    Runs up to ``n_steps`` steps (a traced number, so chunk length never recompiles).
    A list that overflows when rebuilt is never used: the chunk ends with the state and the
    last valid list, and ``info.overflow`` tells the host to reallocate.
    """
    half_skin = 0.5 * skin

    def advance(state: State, neighbors, params: Params, n_steps):
        limit = state.step + n_steps

        def running(s):
            return (s.step < limit) & ~converged(s, params) & ~blown_up(s)

        def inner_cond(s):
            return running(s) & ~next_drift_exceeds(s, params, physics, half_skin)

        def outer_cond(carry):
            s, _, overflow, _, idle = carry
            return running(s) & ~overflow & (idle < 2)

        def outer_body(carry):
            s, nbrs, _, rebuilds, idle = carry
            before = s.step
            s = lax.while_loop(inner_cond, lambda t: step(t, nbrs.idx, params, physics), s)
            # No step right after a rebuild means a single drift exceeds skin/2.
            idle = jnp.where(s.step == before, idle + 1, 0)
            fresh = nbrs.update(s.positions)
            overflow = fresh.did_buffer_overflow.astype(bool)
            slots = None
            if s.wall_slots is not None:
                slots, near = near_wall_slots(s.positions, s.walls, skin,
                                              s.wall_slots.shape[0])
                overflow = overflow | (near > slots.shape[0])
            history = remap_history(nbrs.idx, fresh.idx, s.history)
            kept = jax.tree_util.tree_map(
                lambda old, new: jnp.where(overflow, old, new),
                (nbrs, s.history, s.reference_positions, s.wall_slots, s.reference_walls),
                (fresh, history, s.positions, slots, s.walls))
            nbrs, history, reference, slots, reference_walls = kept
            s = s._replace(history=history, reference_positions=reference, wall_slots=slots,
                           reference_walls=reference_walls)
            return s, nbrs, overflow, rebuilds + 1, idle

        init = (state, neighbors, jnp.asarray(False), jnp.asarray(0, jnp.int32),
                jnp.asarray(0, jnp.int32))
        state, neighbors, overflow, rebuilds, idle = lax.while_loop(outer_cond, outer_body, init)
        return state, neighbors, ChunkInfo(overflow, rebuilds, idle >= 2)

    return jax.jit(advance)


@functools.cache
def make_helpers(physics: Physics):
    """Compiled force evaluation and kinetic energy, shared by every system of a physics."""
    forces = jax.jit(lambda s, idx, p: compute_forces(s, idx, p, physics))
    kinetic = jax.jit(lambda s, p: s._replace(kinetic=kinetic_energy(s, p, physics),
                                              rotational=rotational_energy(s, physics)))
    return forces, kinetic
