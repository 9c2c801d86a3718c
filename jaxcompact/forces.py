"""Total forces and torques: neighbour-slot pairs plus the six walls, one contact law.

Inside this module vectors are component-first and particles last: (3, slot, N).  XLA on
CPUs vectorises along the last axis, which must therefore be the long one (N), not the
handful of neighbour slots.  Per-particle results are returned as (N, 3) like the State.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .contact import (
    ContactParams,
    Physics,
    add,
    contact_law,
    cross,
    dot,
    norm,
    safe_rsqrt,
    scale,
)
from .walls import forces_on_walls, nearest_walls


class TieredList(NamedTuple):
    """A contact list in two tiers: every row's first partners in a narrow Dense list, and
    the further partners of the few rows that have more in a short list of those rows.

    Within 0.05 d of contact a row holds 4.6 partners on average at N = 17 657 but up to
    10, and a Dense list pads every row to the fullest; with 6 slots for all and the rest
    for the 8 % of rows that need them, the law runs on 6.4 slots per particle instead of
    10-12 (docs/performance.md, "The tiered contact list")."""

    main: jnp.ndarray  # (N, W1) partners, N = none
    rows: jnp.ndarray  # (K,) particles with more than W1 partners, N = none
    rest: jnp.ndarray  # (K, W2) their further partners, N = none


class PairedList(NamedTuple):
    """A symmetric contact sub-list whose pairs are evaluated once each, as a flat list
    of pairs, and handed to both rows' sums in the sub-list's own slot order.

    The law gives the two rows of a pair exact negatives (force and spring) and the same
    torque and energy, so slot s of row i takes the value of its pair, negated where the
    pair's first particle is the partner: every sum has the plain sub-list's terms in its
    order.  The law runs on each pair once, instead of twice and on every padding slot of
    the sub-list (docs/performance.md, "The paired sub-list")."""

    first: jnp.ndarray  # (P,) the pair's first particle (the lower index), N = none
    second: jnp.ndarray  # (P,) its second, N = none
    source: jnp.ndarray  # (W, N) the pair of each sub-list slot, P = none
    mirrored: jnp.ndarray  # (W, N) the slot's particle is its pair's second


class ForceResult(NamedTuple):
    forces: jnp.ndarray  # (N, 3)
    torques: jnp.ndarray  # (N, 3)
    wall_contact_forces: jnp.ndarray  # (6,) along +e_a, from particles only
    history: jnp.ndarray | None  # (3, M, N)
    wall_history: jnp.ndarray | None  # (3, 3, N)
    elastic: jnp.ndarray  # scalar, all springs


def contact_params(params, wall: bool = False) -> ContactParams:
    """The law's parameters for pair contacts, or for particle-wall ones (``wall``): a
    pair is damped at its reduced mass (``pair_damping`` scales alpha_n), a wall contact at
    the particle's own mass, and walls have their own friction coefficient."""
    if wall:
        return ContactParams(params.fc, params.alpha_n, params.kt, params.mu_wall, params.dt)
    return ContactParams(params.fc, params.alpha_n * params.pair_damping, params.kt, params.mu,
                         params.dt)


def _gather(columns, partner):
    """(3, N) -> 3-tuple of (M, N): one 1-D gather per component (fast on CPUs)."""
    return tuple(columns[k][partner] for k in range(3))


def slot_sum(values):
    """Sum (slot, N) over the slots as a chain of adds in slot order.

    XLA:CPU hands ``jnp.sum(axis=0)`` with its fused producers to a library reduction
    that cost 0.75-0.8 ms for each of the six force and torque sums at N = 17 657 and
    7 slots (XLA's profile), over half of a step; the chain fuses into one elementwise
    loop with them.  A step then cost 0.43 (the peers' scene), 0.55 (N = 17 657 on
    its sub-list) and 0.92 (N = 500, 2000) of the reduction's, interleaved in one
    process (docs/performance.md)."""
    if values.shape[0] == 0:  # a list with no slots (a lone particle)
        return jnp.zeros(values.shape[1:], values.dtype)
    total = values[0]
    for slot in range(1, values.shape[0]):
        total = total + values[slot]
    return total


def _per_particle(vec):
    """Sum a 3-tuple of (slot, N) arrays over the slots into (N, 3).

    The sums are stacked component-first and transposed after: stacked along axis 1, XLA
    fused the six chains into one loop over the (N, 3) result, whose inner axis is the
    three components, and it did not vectorise along N.  A step took 0.92-0.94 of that
    one's at N = 500 (float64, interleaved in one process; docs/performance.md)."""
    return jnp.stack([slot_sum(c) for c in vec], axis=0).T


def _law_slots(gap, normal, v_rel, history, params: ContactParams, *, friction: bool,
               **options):
    """The contact law on (slot, N) contacts, per slot: (force, cross(normal, f_t) or
    None, f_n, new history, energy), the vectors as 3-tuples of (slot, N)."""
    f_n, f_t, history, energy = contact_law(gap, normal, v_rel, history, params,
                                            friction=friction, **options)
    force = scale(normal, -f_n)
    turn = None
    if friction:
        force = add(force, f_t)
        turn = cross(normal, f_t)
    return force, turn, f_n, history, energy


def _apply_law(gap, normal, v_rel, history, params: ContactParams, *, friction: bool,
               **options):
    """The contact law on (slot, N) contacts, summed into per-particle force and torque."""
    force, turn, f_n, history, energy = _law_slots(gap, normal, v_rel, history, params,
                                                   friction=friction, **options)
    torque = None if turn is None else 0.5 * _per_particle(turn)
    return _per_particle(force), torque, f_n, history, jnp.sum(energy)


def pair_geometry(positions, idx, own=None):
    """Gap (M, N), unit normal i -> j (3-tuple of (M, N)), partner index and validity mask.

    ``idx`` is jax-md's Dense list (N, M); slot s of particle i is element [s, i] here.
    ``own`` (R, 3), if given, are the positions of the particles of ``idx``'s R rows (a
    block of rows of the whole list); the partners are looked up in ``positions``.
    """
    n = positions.shape[0]
    slots = idx.T
    valid = slots < n
    partner = jnp.where(valid, slots, 0)
    columns = positions.T if own is None else own.T
    others = _gather(positions.T, partner)
    separation = tuple(others[k] - columns[k][None, :] for k in range(3))
    distance_sq = dot(separation, separation)
    inverse = safe_rsqrt(distance_sq)
    distance = distance_sq * inverse
    normal = scale(separation, inverse)
    gap = jnp.where(valid, distance - 1.0, 1.0)
    return gap, normal, partner, valid


def _pair_relative_velocity(velocities, spins, partner, normal, spinning: bool,
                            own_velocities=None, own_spins=None):
    """Velocity of i's contact point relative to its partner's, 3-tuple of (M, N); the
    ``own_`` arrays are those of the rows' particles when the rows are a block."""
    v_cols = (velocities if own_velocities is None else own_velocities).T
    v_partner = _gather(velocities.T, partner)
    v_rel = tuple(v_cols[k][None, :] - v_partner[k] for k in range(3))
    if spinning:
        w_cols = (spins if own_spins is None else own_spins).T
        w_partner = _gather(spins.T, partner)
        spin_sum = tuple(w_cols[k][None, :] + w_partner[k] for k in range(3))
        v_rel = add(v_rel, scale(cross(spin_sum, normal), 0.5))
    return v_rel


def pair_forces(positions, velocities, spins, idx, history, params, physics: Physics,
                predicted=None):
    """Forces from the particle-particle contacts listed in the Dense neighbour ``idx``.

    Each pair sits in both rows, so each row computes the force on its own particle: no
    scatter, and the two evaluations are exact negatives of each other.  ``predicted``
    (N, 3), if given, are the velocities the damping uses (see :func:`contact_law`).
    Returns forces (N, 3), torques (N, 3) or None, the new history (3, M, N), energy.

    With ``physics.pair_float32`` (dtype "mixed") the separations, distances and overlaps
    are float64 and everything after the overlap (normal, velocities, springs, the law and
    its sums) float32: the overlap is the one small difference of large numbers.  At
    N = 500 a step costs 0.70-0.75 of float64's in a batch of 8, about 0.9 for a run alone
    (README, Performance).
    """
    law = contact_params(params)
    if physics.pair_float32:
        low = jnp.float32
        velocities, spins = velocities.astype(low), spins.astype(low)
        predicted = None if predicted is None else predicted.astype(low)
        law = ContactParams(*(jnp.asarray(x, low) for x in law))
    if isinstance(idx, TieredList):
        force, torque, history, energy = _tiered_rows(
            positions, velocities, spins, predicted, idx, history, law, physics)
    elif isinstance(idx, PairedList):
        force, torque, history, energy = _paired_rows(
            positions, velocities, spins, predicted, idx, history, law, physics)
    else:
        force, torque, history, energy = _pair_rows(
            positions, velocities, spins, predicted, None, idx, history, law, physics)
    energy = 0.5 * energy
    if physics.pair_float32:
        dt = positions.dtype
        force, energy = force.astype(dt), energy.astype(dt)
        torque = None if torque is None else torque.astype(dt)
    return force, torque, history, energy


def _tiered_rows(positions, velocities, spins, predicted, tiers: TieredList, history, law,
                 physics: Physics):
    """:func:`_pair_rows` on a :class:`TieredList`; ``history`` = (main, rest) springs,
    (3, W1, N) and (3, W2, K).  Each row's sum is its main slots' chain plus, for the rows
    listed, their further slots' chain."""
    n = positions.shape[0]
    main_springs, rest_springs = (None, None) if history is None else history
    force, torque, main, energy = _pair_rows(
        positions, velocities, spins, predicted, None, tiers.main, main_springs, law, physics)
    at = jnp.minimum(tiers.rows, n - 1)  # a padding row has no partners: it adds zeros
    own = (positions[at], velocities[at], spins[at],
           None if predicted is None else predicted[at])
    f_rest, t_rest, rest, e_rest = _pair_rows(
        positions, velocities, spins, predicted, own, tiers.rest, rest_springs, law, physics)
    force = force.at[tiers.rows].add(f_rest, mode="drop")
    if torque is not None:
        torque = torque.at[tiers.rows].add(t_rest, mode="drop")
    return force, torque, None if history is None else (main, rest), energy + e_rest


def mirror(values, paired: PairedList, negate: bool):
    """(P,) values of the pairs -> (W, N) of every slot of the sub-list, negated in the
    mirrored slots where ``negate`` (zero for padding)."""
    flat = jnp.concatenate([values.reshape(-1), jnp.zeros((1,), values.dtype)])
    picked = flat[paired.source]
    return jnp.where(paired.mirrored, -picked, picked) if negate else picked


#: The paired list's pairs in two segments: the first, room for this many pairs per
#: particle, always runs the law; the rest only in a period whose pairs overflow it.  The
#: law costs the same for a padding pair as for a real one, and the N = 500 grid's states
#: and the reference size's soft point hold 2.3-2.9 pairs per particle: a step with room
#: for 2.5 took 0.82-0.85 of one with room for 3.5 (docs/performance.md, "The paired
#: sub-list").
PAIR_SEGMENT = 2.5


def _paired_rows(positions, velocities, spins, predicted, paired: PairedList, history, law,
                 physics: Physics):
    """:func:`_pair_rows` on a :class:`PairedList`: the law once per pair, its results
    mirrored onto every slot of the sub-list and summed in its order, as the plain
    sub-list sums them; ``history`` (3, 1, P) are the pairs' springs."""
    n, size = positions.shape[0], paired.first.shape[0]
    split = min(size, max(1, math.ceil(PAIR_SEGMENT * n)))

    def nothing(operands, fn):
        return jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(fn, operands))

    def segment(first, second, history):
        always = first[0] <= n  # true, but XLA cannot tell

        def stored(values):
            return jax.lax.cond(always, lambda v: v, lambda v: nothing(v, lambda u: u),
                                values)

        def contacts(_):
            at = jnp.minimum(first, n - 1)  # padding pairs add zeros
            # Gathered component-first (the law's layout): rows of (N, 3) gathered and
            # transposed cost more than the law's own gathers of partner data.
            own = tuple(None if x is None else x.T[:, at].T
                        for x in (positions, velocities, spins, predicted))
            return _pair_contacts(positions, velocities, spins, predicted, own,
                                  second[:, None], physics, store=stored)

        def law_once(operands):
            return _pair_law(*operands, law, physics, per_slot=True, store=stored)

        # Each stage in a branch of its own (``stored``: the contacts' gap and normal, the
        # spring before its shrink), so that its results are stored once.  Fused into
        # their consumers, XLA evaluated the law again for every slot of the gathers below
        # (1.6-1.8x the plain sub-list's step at N = 500), and the geometry and the spring
        # again in each of their consumers (0.79 of the plain step with room for 3 pairs
        # per particle, against 0.48 staged; docs/performance.md).
        operands = jax.lax.cond(always, contacts, lambda o: nothing(o, contacts), None)
        return jax.lax.cond(always, law_once, lambda o: nothing(o, law_once),
                            (*operands, history))

    parts = [segment(paired.first[:split], paired.second[:split], history[..., :split])]
    if split < size:  # the rest: padding only, unless the pairs overflow the first
        rest = (paired.first[split:], paired.second[split:], history[..., split:])
        parts.append(jax.lax.cond(paired.first[split] < n, lambda r: segment(*r),
                                  lambda r: nothing(r, lambda u: segment(*u)), rest))
    force, turn, history, energy = jax.tree_util.tree_map(
        lambda *xs: jnp.concatenate(xs, axis=-1), *parts)
    force = _per_particle(tuple(mirror(c, paired, True) for c in force))
    torque = None
    if turn is not None:  # a mirrored contact turns its particle the same way
        torque = 0.5 * _per_particle(tuple(mirror(c, paired, False) for c in turn))
    return force, torque, history, jnp.sum(mirror(energy, paired, False))


def _pair_rows(positions, velocities, spins, predicted, own, idx, history, law,
               physics: Physics, per_slot: bool = False):
    """The pair law on the rows of ``idx``; ``own`` = (positions, velocities, spins,
    predicted) of those rows' particles, or None when the rows are the whole list.
    ``per_slot``: :func:`_law_slots`'s per-slot results instead of the rows' sums."""
    contacts = _pair_contacts(positions, velocities, spins, predicted, own, idx, physics)
    return _pair_law(*contacts, history, law, physics, per_slot)


def _pair_contacts(positions, velocities, spins, predicted, own, idx, physics: Physics,
                   store=None):
    """(gap, normal, relative velocity, gap rate or None) of the slots of ``idx``;
    ``store``, if given, is called on (gap, normal) and returns them (see
    :func:`_paired_rows`)."""
    x_own, v_own, w_own, p_own = (None,) * 4 if own is None else own
    gap, normal, partner, _ = pair_geometry(positions, idx, x_own)
    if store is not None:
        gap, normal = store((gap, normal))
    if physics.pair_float32:
        gap, normal = gap.astype(jnp.float32), tuple(c.astype(jnp.float32) for c in normal)
    v_rel = _pair_relative_velocity(velocities, spins, partner, normal, physics.friction,
                                    v_own, w_own)
    gap_rate = None
    if physics.damping and predicted is not None:
        v_cols = (predicted if p_own is None else p_own).T
        v_partner = _gather(predicted.T, partner)
        gap_rate = -dot(tuple(v_cols[k][None, :] - v_partner[k] for k in range(3)), normal)
    return gap, normal, v_rel, gap_rate


def _pair_law(gap, normal, v_rel, gap_rate, history, law, physics: Physics,
              per_slot: bool = False, store=None):
    """The law on contacts from :func:`_pair_contacts`: summed per row, or per slot;
    ``store`` as :func:`~jaxcompact.contact.contact_law`'s."""
    law_fn = _law_slots if per_slot else _apply_law
    force, torque, _, history, energy = law_fn(
        gap, normal, v_rel, history, law, friction=physics.friction,
        adhesion=physics.adhesion, damping=physics.damping, gap_rate=gap_rate,
        clamp=physics.clamp, resolved=physics.resolved, implicit=physics.implicit_damping,
        kappa=2.0, store=store)  # two unit masses
    return force, torque, history, energy


@functools.partial(jax.jit, static_argnums=3)
def contact_normal_forces(state, idx, params, physics: Physics):
    """Gap, normal force and |tangential force| of every neighbour slot, (M, N) each."""
    gap, normal, partner, _ = pair_geometry(state.positions, idx)
    v_rel = _pair_relative_velocity(state.velocities, state.spins, partner, normal,
                                    physics.friction)
    f_n, _, _, _ = contact_law(gap, normal, v_rel, None, contact_params(params),
                               friction=False, adhesion=physics.adhesion,
                               damping=physics.damping, clamp=physics.clamp)
    if physics.friction:
        f_t = params.kt * norm(state.history)
    else:
        f_t = jnp.zeros_like(f_n)
    return gap, f_n, f_t


def wall_forces(positions, velocities, spins, walls, wall_velocities, wall_history, slots,
                params, physics: Physics, predicted=None):
    """Forces from the walls on the particles listed in ``slots`` (those within reach of a
    wall at the last rebuild, padded with N; None: every particle); each has one contact
    per axis, with the nearer wall.  ``wall_history`` (3, 3, N) is stored per particle.
    ``predicted``, if given, is (particle velocities (N, 3), wall velocities (6,)) for the
    damping (see :func:`contact_law`).

    Returns forces (N, 3), torques or None, the (6,) normal force on each wall along +e_a,
    the new wall history (3, 3, N) and the elastic energy.
    """
    frictional = physics.wall_friction
    damp_v = None if predicted is None else predicted[0]
    if slots is None:  # every particle (cheaper than a list when most touch a wall)
        x, v, w, history = positions, velocities, spins, wall_history
        gap, near_hi = nearest_walls(x, walls)
    else:
        valid = slots < positions.shape[0]
        member = jnp.where(valid, slots, 0)
        x, v, w = positions[member], velocities[member], spins[member]
        if damp_v is not None:
            damp_v = damp_v[member]
        history = wall_history[:, :, member] if frictional else None
        gap, near_hi = nearest_walls(x, walls)
        gap = jnp.where(valid[:, None], gap, 1.0)
    gap, near_hi = gap.T, near_hi.T  # (axis, K)
    sign = jnp.where(near_hi, 1.0, -1.0).astype(positions.dtype)  # normal along its axis
    eye = jnp.eye(3, dtype=positions.dtype)
    # component c of the normal of the contact on axis a: eye[c, a] * sign[a]
    normal = tuple(eye[c][:, None] * sign for c in range(3))

    def relative(v, wall_v):
        v_cols = v.T
        v_rel = tuple(jnp.broadcast_to(v_cols[c][None, :], gap.shape) for c in range(3))
        if physics.moving_walls:
            wall_speed = jnp.where(near_hi, wall_v[3:, None], wall_v[:3, None])
            v_rel = tuple(v_rel[c] - eye[c][:, None] * wall_speed for c in range(3))
        return v_rel

    v_rel = relative(v, wall_velocities)
    if frictional:
        v_rel = add(v_rel, scale(cross(tuple(c[None, :] for c in w.T), normal), 0.5))
    gap_rate = None
    if physics.damping and damp_v is not None:
        gap_rate = -dot(relative(damp_v, predicted[1]), normal)
    kappa = 1.0
    if physics.implicit_damping and physics.moving_walls:
        kappa = 1.0 + 1.0 / params.wall_mass
    force, torque, f_n, history, energy = _apply_law(
        gap, normal, v_rel, history, contact_params(params, wall=True), friction=frictional,
        adhesion=physics.wall_adhesion, damping=physics.damping, gap_rate=gap_rate,
        clamp=physics.clamp, resolved=physics.resolved, implicit=physics.implicit_damping,
        kappa=kappa)
    if slots is None:
        return force, torque, forces_on_walls(f_n.T, near_hi.T), history, energy
    # Padding slots (index N) are dropped: every real particle appears once.
    force = jnp.zeros_like(positions).at[slots].add(force, mode="drop")
    if frictional:
        torque = jnp.zeros_like(positions).at[slots].add(torque, mode="drop")
        wall_history = wall_history.at[:, :, slots].set(history, mode="drop")
    return force, torque, forces_on_walls(f_n.T, near_hi.T), wall_history, energy


def total_forces(positions, velocities, spins, walls, wall_velocities, idx, history,
                 wall_history, wall_slots, params, physics: Physics,
                 predicted=None) -> ForceResult:
    """All forces; ``predicted`` = (particle, wall) velocities for the damping, or None."""
    f_pair, t_pair, history, e_pair = pair_forces(
        positions, velocities, spins, idx, history, params, physics,
        None if predicted is None else predicted[0])
    f_wall, t_wall, on_walls, wall_history, e_wall = wall_forces(
        positions, velocities, spins, walls, wall_velocities, wall_history, wall_slots,
        params, physics, predicted)
    torques = jnp.zeros_like(positions)
    for part in (t_pair, t_wall):
        if part is not None:
            torques = torques + part
    return ForceResult(f_pair + f_wall, torques, on_walls, history, wall_history,
                       e_pair + e_wall)
