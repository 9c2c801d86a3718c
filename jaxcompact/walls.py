"""Six flat walls that move along their own normals, pushed inward by p S(t).

Wall order everywhere: (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi); the box on axis a spans
[walls[a], walls[a + 3]].  A wall's coordinate is the position of its plane, and its
"outward" force is positive along +e_a for the hi walls and -e_a for the lo walls.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: Unit normal of each wall as seen from a particle (pointing from the particle to the wall).
WALL_NORMALS = np.array(
    [[-1, 0, 0], [0, -1, 0], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64
)
#: +1 for hi walls, -1 for lo walls: the sign of the wall normal along its axis.
WALL_SIGNS = np.array([-1, -1, -1, 1, 1, 1], dtype=np.float64)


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


def wall_gaps(positions, walls):
    """(N, 6) normal gaps: centre-to-plane distance minus the radius 1/2."""
    lo = positions - walls[:3] - 0.5
    hi = walls[3:] - positions - 0.5
    return jnp.concatenate([lo, hi], axis=-1)


def wall_velocity_vectors(wall_velocities):
    """(6, 3) velocity vector of each wall (it moves along its axis only)."""
    axes = jnp.abs(jnp.asarray(WALL_NORMALS, wall_velocities.dtype))
    return wall_velocities[:, None] * axes


def pressure_forces(walls, pressure):
    """(6,) applied force on each wall along +e_a: p S pushes every wall inward."""
    return -jnp.asarray(WALL_SIGNS, walls.dtype) * pressure * wall_areas(walls)


def contact_forces_on_walls(normal_forces):
    """(6,) force along +e_a on each wall from (N, 6) particle-wall normal forces f_n."""
    return jnp.asarray(WALL_SIGNS, normal_forces.dtype) * jnp.sum(normal_forces, axis=0)
