"""Six flat walls that move along their own normals, pushed inward by p S(t).

Wall order everywhere: (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi); the box on axis a spans
[walls[a], walls[a + 3]].  A wall's coordinate is the position of its plane; forces on
walls are given along +e_a, so the particles push a lo wall negative and a hi wall positive.
"""

from __future__ import annotations

import jax.numpy as jnp


def box_lengths(walls):
    return walls[..., 3:] - walls[..., :3]


def wall_areas(walls):
    """Current area S_k of each of the six walls (product of the two other box lengths)."""
    lengths = box_lengths(walls)
    areas = jnp.stack(
        [lengths[..., 1] * lengths[..., 2], lengths[..., 0] * lengths[..., 2],
         lengths[..., 0] * lengths[..., 1]],
        axis=-1,
    )
    return jnp.concatenate([areas, areas], axis=-1)


def nearest_walls(positions, walls):
    """Gap (N, 3) of each particle to the nearer wall of each axis, and whether that is the
    hi wall.  A sphere touches at most one wall per axis while the box is wider than d."""
    gap_lo = positions - walls[:3] - 0.5
    gap_hi = walls[3:] - positions - 0.5
    near_hi = gap_hi < gap_lo
    return jnp.where(near_hi, gap_hi, gap_lo), near_hi


def near_wall_slots(positions, walls, reach, capacity: int):
    """Indices (capacity,) of the particles within ``reach`` of any wall, padded with N, and
    how many there are (more than ``capacity`` means the slots overflowed)."""
    gap, _ = nearest_walls(positions, walls)
    near = jnp.min(gap, axis=1) < reach
    n = positions.shape[0]
    slots = jnp.nonzero(near, size=capacity, fill_value=n)[0].astype(jnp.int32)
    return slots, jnp.sum(near)


def forces_on_walls(normal_forces, near_hi):
    """(6,) force along +e_a on each wall from the (N, 3) nearest-wall normal forces."""
    on_lo = -jnp.sum(jnp.where(near_hi, 0.0, normal_forces), axis=0)
    on_hi = jnp.sum(jnp.where(near_hi, normal_forces, 0.0), axis=0)
    return jnp.concatenate([on_lo, on_hi])


def pressure_forces(walls, pressure):
    """(6,) applied force on each wall along +e_a: p S pushes every wall inward."""
    signs = jnp.asarray([1, 1, 1, -1, -1, -1], walls.dtype)
    return signs * pressure * wall_areas(walls)
