"""The reference study's contact law (docs/physics.md), one pure function for every contact.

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
    resolved: bool = False  # contact_timing "resolved": onset and release inside the step
    implicit_damping: bool = False  # damping_velocity "implicit": the contact's own rate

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
            predicted_damping=scene.damping_velocity in ("predicted", "implicit"),
            pair_float32=scene.dtype == "mixed",
            # Without damping f_e >= 0 already: the clamp is absent from the program.
            clamp=scene.normal_clamp and scene.alpha_n > 0,
            resolved=scene.contact_timing == "resolved",
            implicit_damping=scene.damping_velocity == "implicit" and scene.alpha_n > 0,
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
    """1/sqrt(sq) where sq > 0, else 0, as sqrt(sq)/sq.

    XLA:CPU's own rsqrt took 6x a sqrt in float64 and 3x in float32 over a (7, 17 657)
    array, and XLA turns 1/sqrt into it; a sqrt and a division are not.  A float64 step of
    the peers' scene cost 0.73 of the rsqrt one (float32 0.99), and sqrt(sq)/sq is the
    closer to 1/sqrt in float32 (9e-8 against 1.5e-7 of it at most)."""
    positive = sq > 0
    safe = jnp.where(positive, sq, 1.0)
    return jnp.where(positive, jnp.sqrt(safe) / safe, 0.0)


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
    resolved: bool = False,
    implicit: bool = False,
    kappa=1.0,
    store=None,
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
      resolved: contact onset and release resolved inside the step (scene key
        ``contact_timing = "resolved"``, see :func:`timed_contact_law`).
      implicit: the damping at the contact's own end-of-step rate, solved implicitly
        (``damping_velocity = "implicit"``; needs ``gap_rate``, see
        :func:`timed_contact_law`).
      kappa: 1/m_i + 1/m_j of the contact's two bodies (``implicit`` only).
      store: called on the tangential spring's elongation before the Coulomb limit and
        its shrink factor, returns them (None: nothing is called); the paired sub-list
        stores them there (``forces._paired_rows``), so that XLA does not evaluate the
        spring again in each of the law's outputs.

    Returns:
      f_n (...): normal force, positive = repulsive (0 out of contact);
      f_t (3, ...): tangential force on the particle (None without friction);
      history (3, ...): the new elongation, zero out of contact (None without friction);
      energy (...): elastic energy of the normal and tangential springs.

    Caveat: the force on the particle is ``-f_n * normal + f_t``; the partner receives its
    negative.  Coulomb's limit uses only the elastic repulsion f_e = -k_n delta_n.
    """
    if resolved or (implicit and damping and gap_rate is not None):
        return timed_contact_law(gap, normal, v_rel, history, params, friction=friction,
                                 adhesion=adhesion, damping=damping, gap_rate=gap_rate,
                                 clamp=clamp, resolved=resolved,
                                 implicit=implicit and gap_rate is not None, kappa=kappa,
                                 store=store)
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
    f_t, xi, spring_energy = _spring(normal, v_rel, history, params, touching, f_elastic,
                                     store=store)
    return f_n, f_t, xi, energy + spring_energy


def _spring(normal, v_rel, history, params: ContactParams, touching, f_elastic,
            increment=None, store=None):
    """The tangential spring: (f_t, new elongation, its energy).  ``increment`` scales
    this step's elongation increment (the part of the step in contact); None: 1."""
    # Bring the old spring into the new tangent plane, keeping its length, as the
    # reference's law does (docs/physics.md).
    old_sq = dot(history, history)
    projected = sub(history, scale(normal, dot(history, normal)))
    length_ratio = safe_sqrt(old_sq) * safe_rsqrt(dot(projected, projected))
    v_tangent = sub(v_rel, scale(normal, dot(v_rel, normal)))
    step = params.dt if increment is None else params.dt * increment
    xi = add(scale(projected, length_ratio), scale(v_tangent, step))
    xi_sq = dot(xi, xi)
    limit = params.mu * f_elastic
    # Coulomb: |k_t xi| > mu f_e  <=>  k_t^2 xi^2 > (mu f_e)^2 (both sides >= 0)
    sliding = params.kt**2 * xi_sq > limit**2
    shrink = jnp.where(touching,
                       jnp.where(sliding, limit * safe_rsqrt(params.kt**2 * xi_sq), 1.0), 0.0)
    if store is not None:
        xi, shrink = store((xi, shrink))
    xi = scale(xi, shrink)
    return jnp.stack(scale(xi, -params.kt)), jnp.stack(xi), 0.5 * params.kt * dot(xi, xi)


def in_contact(gap, rate, dt, resolved: bool):
    """(w, f_e) of contacts at the end of a step: the part of the force window spent in
    contact and the mean elastic force over it.

    ``resolved`` off: w is 1 where the gap is negative, else 0, and f_e = max(-gap, 0).
    On: velocity Verlet applies a force sampled at t as the impulse dt F over the window
    [t - dt/2, t + dt/2], so w is the part of that window in which the gap, continued
    linearly at its rate, is negative, w = clip(1/2 - gap/(|rate| dt), 0, 1), the same for
    a contact's onset and release, and f_e is the window mean of max(-gap, 0): the point
    value where the window lies inside the contact, else |rate| dt w^2/2 (continuous, with
    a continuous derivative, in the gap)."""
    if not resolved:
        touching = gap < 0
        return jnp.where(touching, 1.0, 0.0).astype(gap.dtype), jnp.where(touching, -gap, 0.0)
    span = jnp.abs(rate) * dt
    outside = 2.0 * jnp.abs(gap) >= span
    w = jnp.where(outside, jnp.where(gap < 0, 1.0, 0.0),
                  0.5 - gap / jnp.where(outside, 1.0, span))
    return w, jnp.where(w >= 1.0, -gap, 0.5 * span * w * w)


def timed_contact_law(gap, normal, v_rel, history, params: ContactParams, *, friction: bool,
                      adhesion: bool, damping: bool, gap_rate, clamp: bool, resolved: bool,
                      implicit: bool, kappa, store=None):
    """:func:`contact_law` with the contact's timing resolved inside the step and/or the
    damping at the contact's own implicit end-of-step rate (same arguments and returns).

    ``resolved`` (scene key ``contact_timing = "resolved"``): the elastic force is its mean
    over the force window and the damping and adhesion are scaled by the part w of the
    window in contact (:func:`in_contact`); the tangential spring's increment is scaled by
    the part of the step since the onset.  A contact that opens and closes inside one
    step is not seen (as before): the gap is continued linearly from the step's end.

    ``implicit`` (``damping_velocity = "implicit"``): the predicted rate ``gap_rate`` (old
    forces) is corrected for the change of this contact's own force over the step,
    r = r_pred + (dt/2) kappa (f_n(r) - f_n,prev), solved for r (linear in r); f_n,prev is
    the contact's force one step back, at the gap - dt r_half and the rate
    2 r_half - r_pred (both known).  The other contacts' forces stay at their old values,
    as in the prediction.  On one contact this is the implicit rule
    v(t + dt) = v(t + dt/2) + (dt/2) F(x(t + dt), v(t + dt)).

    Every quantity is computed from the gap, the normal and the velocity differences, so
    both rows of a pair get the same values and the forces stay exact negatives."""
    dt = params.dt
    rate_half = -dot(v_rel, normal)
    rate = rate_half if gap_rate is None else gap_rate
    fc = params.fc if adhesion else 0.0
    if implicit and damping:
        g_prev, r_prev = gap - dt * rate_half, 2.0 * rate_half - rate
        w_prev, elastic_prev = in_contact(g_prev, r_prev, dt, resolved)
        f_prev = elastic_prev - w_prev * (2.0 * params.alpha_n * r_prev + fc)
        w, elastic = in_contact(gap, rate, dt, resolved)
        half = 0.5 * dt * kappa
        rate = (rate + half * (elastic - w * fc - f_prev)) / (
            1.0 + half * 2.0 * params.alpha_n * w)
    w, f_elastic = in_contact(gap, rate, dt, resolved)
    f_n = f_elastic
    if damping:
        f_n = f_n - w * (2.0 * params.alpha_n * rate)
        if clamp:
            f_n = jnp.maximum(f_n, 0.0)
    if adhesion:
        f_n = f_n - w * params.fc
    touching = gap < 0
    energy = 0.5 * jnp.where(touching, -gap, 0.0) ** 2
    if not friction:
        return f_n, None, None, energy
    increment = None
    if resolved:
        g_prev = gap - dt * rate_half
        onset = touching & (g_prev > 0)
        increment = jnp.where(onset, gap / jnp.where(onset, gap - g_prev, 1.0), 1.0)
    f_t, xi, spring_energy = _spring(normal, v_rel, history, params, touching, f_elastic,
                                     increment, store)
    return f_n, f_t, xi, energy + spring_energy
