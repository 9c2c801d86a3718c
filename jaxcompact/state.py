"""The State pytree: everything that evolves during a compaction, in reduced units."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class State(NamedTuple):
    """Dynamic state of one system.

    positions, velocities, spins, forces, torques: (N, 3).
    history: (3, M, N) tangential spring of the contact in each neighbour slot
      (history[:, s, i] is the spring of pair (i, neighbours.idx[i, s])), or None without
      friction.  Component-first and particle-last, like every array in the force code.
    wall_history: (3, 3, N) springs of the contact with the nearer wall of each axis, or
      None without wall friction.
    walls, wall_velocities, wall_forces: (6,) (see :mod:`jaxcompact.walls`).
    reference_positions: (N, 3) positions at the last neighbour-list build.
    wall_slots: (K,) particles within skin of a wall at the last build, padded with N, or
      None when every particle is tested against the walls (small systems).
    reference_walls: (6,) wall positions at the last build.
    step: int scalar.  kinetic, elastic: energies after the last step (kinetic includes
    the walls and the spins; rotational is the spins' share).
    """

    positions: jnp.ndarray
    velocities: jnp.ndarray
    spins: jnp.ndarray
    forces: jnp.ndarray
    torques: jnp.ndarray
    history: jnp.ndarray | None
    wall_history: jnp.ndarray | None
    walls: jnp.ndarray
    wall_velocities: jnp.ndarray
    wall_forces: jnp.ndarray
    reference_positions: jnp.ndarray
    wall_slots: jnp.ndarray
    reference_walls: jnp.ndarray
    step: jnp.ndarray
    kinetic: jnp.ndarray
    elastic: jnp.ndarray
    rotational: jnp.ndarray


class Params(NamedTuple):
    """Reduced parameters that vary across a sweep: traced arrays, never Python constants."""

    fc: jnp.ndarray
    pressure: jnp.ndarray
    alpha_n: jnp.ndarray
    kt: jnp.ndarray
    mu: jnp.ndarray
    wall_mass: jnp.ndarray
    dt: jnp.ndarray
    stop_ratio: jnp.ndarray
    rotation_in_stop: jnp.ndarray  # 1: the stop test counts spin energy (the reference's), 0: not
    mu_wall: jnp.ndarray  # friction of particle-wall contacts
    pair_damping: jnp.ndarray  # sqrt(m_eff/m) of pair damping: sqrt(1/2), or 1 (docs/physics.md)

    @classmethod
    def from_scene(cls, scene, dtype) -> Params:
        red = scene.reduced()
        values = {k: red[k] for k in cls._fields if k in red}
        values["stop_ratio"] = scene.stop_ratio
        values["rotation_in_stop"] = 1.0 if scene.stop_counts_rotation else 0.0
        return cls(**{k: jnp.asarray(v, dtype) for k, v in values.items()})
