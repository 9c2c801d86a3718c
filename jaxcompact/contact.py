"""The contact law of SPEC section 2, one pure function for every contact.

Particle-particle and particle-wall contacts call the same :func:`contact_law`; what differs
between them (geometry, the partner's velocity, whether adhesion acts) is decided by the
caller.  Reduced units: k_n = 1 and the damping mass is the particle mass m = 1.

Vectors are component-first: (3, ...) arrays or 3-tuples of arrays, and the law works on
the three components separately, so every operation is elementwise on long arrays of
contacts.  XLA on CPUs vectorises and fuses that far better than (..., 3) arrays.

The terms of the law are switched on and off with static flags (:class:`Physics`), so a
scene without friction has no tangential springs in its compiled program at all.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# float64 scenes need x64; every array is created with an explicit dtype, so float32
# scenes stay float32.
jax.config.update("jax_enable_x64", True)


class Physics(NamedTuple):
    """Which terms exist in the compiled program (static, hashable)."""

    friction: bool = True  # tangential springs with history between particles
    adhesion: bool = True  # constant pull f_c between touching particles
    wall_adhesion: bool = True  # the same pull between particles and walls
    damping: bool = True  # viscous normal damping
    moving_walls: bool = True  # pressure-driven walls; False: walls never move
    wall_friction: bool = True  # tangential springs between particles and walls
    predicted_damping: bool = True  # damping at predicted end-of-step velocities
    pair_float32: bool = False  # dtype "mixed": the pair law in float32 after the overlap
    clamp: bool = False  # f_n = max(f_e + f_v, 0) - f_c: the damping never pulls

    @property
    def rotation(self) -> bool:
        """Particles spin only where some contact carries a tangential force."""
        return self.friction or self.wall_friction

    @classmethod
    def for_scene(cls, scene) -> Physics:
        fc_on = scene.sigma_c_mpa > 0
        return cls(
            friction=scene.friction > 0,
            adhesion=fc_on,
            wall_adhesion=fc_on and scene.wall_adhesion,
            damping=scene.alpha_n > 0,
            moving_walls=scene.walls == "pressure",
            wall_friction=scene.wall_friction > 0,
            predicted_damping=scene.damping_velocity == "predicted",
            pair_float32=scene.dtype == "mixed",
            # Without damping f_e >= 0 already: the clamp is absent from the program.
            clamp=scene.normal_clamp and scene.alpha_n > 0,
        )

    def history_dtype(self, state_dtype):
        """dtype of the pair springs: float32 under "mixed", else the state's."""
        return jnp.float32 if self.pair_float32 else state_dtype


class ContactParams(NamedTuple):
    """Reduced parameters the law reads (traced, so a sweep compiles once)."""

    fc: jnp.ndarray
    alpha_n: jnp.ndarray
    kt: jnp.ndarray
    mu: jnp.ndarray
    dt: jnp.ndarray


def dot(a, b):
    """Dot product of component-first vectors (3, ...) or 3-tuples of arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """Cross product of component-first vectors, as a 3-tuple of arrays."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def scale(a, factor):
    return (a[0] * factor, a[1] * factor, a[2] * factor)


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def safe_sqrt(sq):
    """sqrt with a zero (not NaN) derivative at 0."""
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def norm(vec):
    return safe_sqrt(dot(vec, vec))


def safe_rsqrt(sq):
    """1/sqrt(sq) where sq > 0, else 0 (one rsqrt instead of a sqrt and a division)."""
    positive = sq > 0
    return jnp.where(positive, jax.lax.rsqrt(jnp.where(positive, sq, 1.0)), 0.0)


def contact_law(
    gap,
    normal,
    v_rel,
    history,
    params: ContactParams,
    *,
    friction: bool,
    adhesion: bool,
    damping: bool,
    gap_rate=None,
    clamp: bool = False,
):
    """Forces of a batch of contacts.

    Args:
      gap: (...) normal gap delta_n (< 0 in contact).
      normal: (3, ...) unit normal from the particle towards its partner.
      v_rel: (3, ...) velocity of the particle's contact point relative to the partner's.
      history: (3, ...) tangential spring elongation xi from the previous step (or None
        when ``friction`` is off).
      params: reduced contact parameters.
      gap_rate: (...) d delta_n/dt the damping uses; None: -v_rel . normal.  The integrator
        passes the rate at velocities predicted to the end of the step, which makes the
        damping second order in dt, while the spring keeps the mid-step v_rel (the
        midpoint rule for its increment).
      clamp: the elastic plus viscous force is set to zero where negative, before the
        adhesion: f_n = max(f_e + f_v, 0) - f_c (the reference code's law, in which the
        damping never pulls; only the adhesion does).

    Returns:
      f_n (...): normal force, positive = repulsive (0 out of contact);
      f_t (3, ...): tangential force on the particle (None without friction);
      history (3, ...): the new elongation, zero out of contact (None without friction);
      energy (...): elastic energy of the normal and tangential springs.

    Caveat: the force on the particle is ``-f_n * normal + f_t``; the partner receives its
    negative.  Coulomb's limit uses only the elastic repulsion f_e = -k_n delta_n.
    """
    touching = gap < 0
    f_elastic = jnp.where(touching, -gap, 0.0)
    f_n = f_elastic
    if damping:
        if gap_rate is None:
            gap_rate = -dot(v_rel, normal)
        f_n = f_n - 2.0 * params.alpha_n * gap_rate
        if clamp:
            f_n = jnp.maximum(f_n, 0.0)
    if adhesion:
        f_n = f_n - params.fc
    f_n = jnp.where(touching, f_n, 0.0)
    energy = 0.5 * f_elastic**2
    if not friction:
        return f_n, None, None, energy

    # Bring the old spring into the new tangent plane, keeping its length (SPEC 2).
    old_sq = dot(history, history)
    projected = sub(history, scale(normal, dot(history, normal)))
    length_ratio = safe_sqrt(old_sq) * safe_rsqrt(dot(projected, projected))
    v_tangent = sub(v_rel, scale(normal, dot(v_rel, normal)))
    xi = add(scale(projected, length_ratio), scale(v_tangent, params.dt))
    xi_sq = dot(xi, xi)
    limit = params.mu * f_elastic
    # Coulomb: |k_t xi| > mu f_e  <=>  k_t^2 xi^2 > (mu f_e)^2 (both sides >= 0)
    sliding = params.kt**2 * xi_sq > limit**2
    shrink = jnp.where(touching,
                       jnp.where(sliding, limit * safe_rsqrt(params.kt**2 * xi_sq), 1.0), 0.0)
    xi = scale(xi, shrink)
    energy = energy + 0.5 * params.kt * dot(xi, xi)
    return f_n, jnp.stack(scale(xi, -params.kt)), jnp.stack(xi), energy
