"""Total forces and torques: neighbour-slot pairs plus the six walls, one contact law."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import walls as wall_geometry
from .contact import ContactParams, Physics, contact_law, safe_norm


class ForceResult(NamedTuple):
    forces: jnp.ndarray  # (N, 3)
    torques: jnp.ndarray  # (N, 3)
    wall_contact_forces: jnp.ndarray  # (6,) along +e_a, from particles only
    history: jnp.ndarray | None
    wall_history: jnp.ndarray | None
    elastic: jnp.ndarray  # scalar, all springs


def contact_params(params) -> ContactParams:
    return ContactParams(params.fc, params.alpha_n, params.kt, params.mu, params.dt)


def pair_geometry(positions, idx):
    """Gap (N, M), unit normal i -> j (N, M, 3), safe partner index and validity mask."""
    n = positions.shape[0]
    valid = idx < n
    partner = jnp.where(valid, idx, 0)
    separation = positions[partner] - positions[:, None, :]
    distance = safe_norm(separation)
    normal = separation / jnp.where(distance > 0, distance, 1.0)[..., None]
    gap = jnp.where(valid, distance - 1.0, 1.0)
    return gap, normal, partner, valid


def pair_forces(positions, velocities, spins, idx, history, params, physics: Physics):
    """Forces from the particle-particle contacts listed in the Dense neighbour ``idx``.

    Each pair sits in both rows, so each row computes the force on its own particle: no
    scatter, and the two evaluations are exact negatives of each other.
    """
    gap, normal, partner, _ = pair_geometry(positions, idx)
    v_rel = velocities[:, None, :] - velocities[partner]
    if physics.friction:
        spin_sum = spins[:, None, :] + spins[partner]
        v_rel = v_rel + 0.5 * jnp.cross(spin_sum, normal)
    f_n, f_t, history, energy = contact_law(
        gap, normal, v_rel, history, contact_params(params),
        friction=physics.friction, adhesion=physics.adhesion, damping=physics.damping,
    )
    force = -f_n[..., None] * normal
    torque = None
    if physics.friction:
        force = force + f_t
        torque = 0.5 * jnp.sum(jnp.cross(normal, f_t), axis=1)
    return jnp.sum(force, axis=1), torque, history, 0.5 * jnp.sum(energy)


def wall_forces(positions, velocities, spins, walls, wall_velocities, wall_history, params,
                physics: Physics):
    gap = wall_geometry.wall_gaps(positions, walls)
    normal = jnp.asarray(wall_geometry.WALL_NORMALS, positions.dtype)
    normal_b = jnp.broadcast_to(normal, gap.shape + (3,))
    v_rel = velocities[:, None, :]
    if physics.moving_walls:
        v_rel = v_rel - wall_geometry.wall_velocity_vectors(wall_velocities)[None]
    if physics.friction:
        v_rel = v_rel + 0.5 * jnp.cross(spins[:, None, :], normal_b)
    f_n, f_t, wall_history, energy = contact_law(
        gap, normal_b, v_rel, wall_history, contact_params(params),
        friction=physics.friction, adhesion=physics.wall_adhesion, damping=physics.damping,
    )
    force = -f_n[..., None] * normal_b
    torque = None
    if physics.friction:
        force = force + f_t
        torque = 0.5 * jnp.sum(jnp.cross(normal_b, f_t), axis=1)
    on_walls = wall_geometry.contact_forces_on_walls(f_n)
    return jnp.sum(force, axis=1), torque, on_walls, wall_history, jnp.sum(energy)


def total_forces(positions, velocities, spins, walls, wall_velocities, idx, history,
                 wall_history, params, physics: Physics) -> ForceResult:
    f_pair, t_pair, history, e_pair = pair_forces(
        positions, velocities, spins, idx, history, params, physics)
    f_wall, t_wall, on_walls, wall_history, e_wall = wall_forces(
        positions, velocities, spins, walls, wall_velocities, wall_history, params, physics)
    torques = t_pair + t_wall if physics.friction else jnp.zeros_like(positions)
    return ForceResult(f_pair + f_wall, torques, on_walls, history, wall_history,
                       e_pair + e_wall)
