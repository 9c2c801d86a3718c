"""Initial configurations: box sizing, random sphere packings, random directions.

Reduced units: the particle diameter is 1. The box spans ``[0, L]`` on each
axis and is bounded by six flat walls.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .neighbors import jax_md, round_up, sharing_cell_lists

__all__ = [
    "MAX_PACKING_FRACTION",
    "box_for",
    "random_packing",
    "random_directions",
]

#: Highest packing fraction ``random_packing`` accepts: void ratio 1.2, i.e.
#: phi = 1 / 2.2 ~ 0.4545. Random packings can be relaxed far beyond this (random
#: close packing is ~0.64), but the cost rises steeply and the result drifts
#: from a uniform random configuration towards a compressed one, so denser
#: requests are refused up front.
MAX_PACKING_FRACTION = 1.0 / 2.2

_SPHERE_VOLUME = math.pi / 6.0

# The soft repulsion acts out to (1 + min_gap) * (1 + _SIGMA_MARGIN). A
# harmonic minimum is only approached asymptotically; with this margin the
# hard constraint already holds while small soft overlaps remain, so the
# minimisation can stop early instead of waiting for exactly zero energy.
_SIGMA_MARGIN = 0.02
# The wall term starts this far inside the allowed region, for the same reason.
_WALL_MARGIN = 0.01
# Same stiffness as a pair contact: at the zero-energy end state the wall
# penetration vanishes whatever the stiffness, and a stiffer wall would need a
# smaller FIRE time step to keep the integration stable.
_WALL_STIFFNESS = 1.0
# FIRE's largest time step; velocity Verlet goes unstable once
# dt * omega_max > 2, and crowded contacts raise omega_max above 1.
_FIRE_DT_MAX = 0.4
# Stronger velocity mixing than FIRE's usual 0.1: particles shot out of deep
# initial overlaps otherwise fly several diameters, and every such excursion
# forces extra neighbour-list rebuilds, which dominate the run time.
_FIRE_ALPHA_START = 0.3
# Verlet skin of the neighbour list. A rebuild costs far more than a step,
# and the early relaxation moves particles a lot, so the skin is generous;
# much larger and the rebuilds themselves (cost ~ cutoff**6) get too slow.
_NEIGHBOUR_SKIN = 0.6
_STEPS_PER_CHUNK = 500
# Steps between on-device checks of the constraints within a chunk.
_STEPS_PER_TEST = 10
# 20000 steps: a hundred times what loose packings need.
_MAX_CHUNKS = 40
#: Capacities of the relaxation's neighbour list are rounded up to multiples of this, so
#: that packings of different seeds share a few compiled shapes.
_CAPACITY_BUCKET = 8
#: Default clearance between spheres, and from the walls, of a random packing [d].
MIN_GAP = 1e-3
_MAX_REALLOCATIONS = 20


def box_for(
    n_particles: int,
    void_ratio: float,
    aspect: Sequence[float] = (25.0, 25.0, 40.0),
) -> np.ndarray:
    """Box lengths ``(Lx, Ly, Lz)`` with the shape of ``aspect`` for a given void ratio.

    The box is ``aspect`` scaled uniformly so that the packing fraction
    ``phi = n * pi / 6 / (Lx * Ly * Lz)`` equals ``1 / (1 + void_ratio)``.
    For example ``box_for(17657, 1.72)`` is about ``25 x 25 x 40``.

    Caveat: only the ratios of ``aspect`` matter; its absolute size is ignored.
    The packing fraction is computed from the full box volume, so the layer
    next to the walls, which spheres fill less efficiently, is counted as
    available space.
    """
    n = _as_count(n_particles, "n_particles")
    if n == 0:
        raise ValueError("box_for needs at least one particle")
    void_ratio = float(void_ratio)
    if not math.isfinite(void_ratio) or void_ratio <= 0.0:
        raise ValueError(f"void_ratio must be finite and > 0, got {void_ratio}")
    shape = np.asarray(aspect, dtype=np.float64)
    if shape.shape != (3,) or not np.all(np.isfinite(shape)) or np.any(shape <= 0):
        raise ValueError(f"aspect must be three positive finite numbers, got {aspect!r}")
    volume = n * _SPHERE_VOLUME * (1.0 + void_ratio)
    scale = (volume / np.prod(shape)) ** (1.0 / 3.0)
    return shape * scale


def random_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` float64 unit vectors drawn uniformly on the unit sphere.

    Normalised isotropic Gaussian vectors, which are exactly uniform in
    direction.

    Caveat: consumes a data-dependent amount of ``rng`` output (degenerate
    draws are redrawn), so the stream position afterwards is not a fixed
    function of ``n``; in practice the redraw never happens.
    """
    n = _as_count(n, "n")
    out = rng.standard_normal((n, 3))
    norm = np.linalg.norm(out, axis=1)
    # Near-zero vectors would normalise to garbage directions.
    bad = norm < 1e-12
    while np.any(bad):
        out[bad] = rng.standard_normal((int(bad.sum()), 3))
        norm = np.linalg.norm(out, axis=1)
        bad = norm < 1e-12
    return out / norm[:, None]


def random_packing(
    n_particles: int,
    box: Sequence[float] | np.ndarray,
    seed: int,
    min_gap: float = MIN_GAP,
) -> np.ndarray:
    """Random non-overlapping unit-diameter spheres in a walled box.

    Returns ``(n, 3)`` float64 centres such that every coordinate lies in
    ``[0.5 + min_gap, L - 0.5 - min_gap]`` and every pair of centres is at
    least ``1 + min_gap`` apart. The result is a deterministic function of
    ``seed`` (and the other arguments).

    Method: centres are drawn uniformly at random, which creates many
    overlaps; these are removed by minimising a soft harmonic pair repulsion
    (range slightly above ``1 + min_gap``) plus a harmonic wall term with the
    FIRE minimiser, using a neighbour list. The minimisation runs in
    compiled chunks; between chunks the exact constraints are checked in
    float64 and it stops as soon as they hold. Plain random sequential
    addition would jam near phi ~ 0.33 in a walled box; this reaches the
    packing fractions of loose granular samples (e.g. 0.37) quickly.

    Raises ``ValueError`` for invalid or impossible requests (packing
    fraction above ``MAX_PACKING_FRACTION``, a box too small for one sphere,
    or for two) and ``RuntimeError`` if the constraints still fail after a large
    number of minimisation steps.

    Caveat: the positions are not an equilibrium hard-sphere ensemble. The
    relaxation pushes particles just out of their overlaps, so the pair
    distribution has a sharp peak at about 1.02 - 1.03 (many near-contacts)
    and particles pushed outward pile up against the walls (a dense layer
    with centres ~0.51 from each wall, then a depleted one); the bulk density
    is uniform. Bitwise determinism holds for a given platform; other devices
    or library versions may produce different (equally valid) packings. Tiny
    or thin boxes, a few diameters across, can fail with ``RuntimeError``
    even below the packing fraction limit.
    """
    n = _as_count(n_particles, "n_particles")
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (3,) or not np.all(np.isfinite(box)) or np.any(box <= 0):
        raise ValueError(f"box must be three positive finite lengths, got {box!r}")
    min_gap = float(min_gap)
    if not math.isfinite(min_gap) or min_gap < 0.0:
        raise ValueError(f"min_gap must be finite and >= 0, got {min_gap}")
    seed = int(seed)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float64)

    lo = 0.5 + min_gap
    hi = box - 0.5 - min_gap
    if np.any(hi < lo):
        raise ValueError(
            f"box {box.tolist()} is too small: every side must be at least "
            f"1 + 2 * min_gap = {1.0 + 2.0 * min_gap} to hold one sphere"
        )
    if n >= 2 and float(np.linalg.norm(hi - lo)) < 1.0 + min_gap:
        raise ValueError(
            f"box {box.tolist()} cannot hold {n} spheres: centres must lie in a "
            f"region whose diagonal {float(np.linalg.norm(hi - lo)):.4f} is shorter "
            f"than the required pair distance {1.0 + min_gap}"
        )
    phi = n * _SPHERE_VOLUME / float(np.prod(box))
    if phi > MAX_PACKING_FRACTION * (1.0 + 1e-9):
        raise ValueError(
            f"requested packing fraction {phi:.4f} (void ratio {1.0 / phi - 1.0:.4f}) "
            f"exceeds the supported maximum {MAX_PACKING_FRACTION} "
            f"(void ratio >= {1.0 / MAX_PACKING_FRACTION - 1.0:.4f}); "
            "use a larger box or fewer particles"
        )

    # Start inside the wall term's flat region so walls only act on particles
    # that get pushed outward.
    margin = np.minimum(_WALL_MARGIN, 0.5 * (hi - lo))
    wall_lo = lo + margin
    wall_hi = hi - margin
    rng = np.random.default_rng(seed)
    start = wall_lo + rng.random((n, 3)) * (wall_hi - wall_lo)
    if _satisfied(start, lo, hi, 1.0 + min_gap):
        return start

    return _relax(start, box, min_gap, wall_lo, wall_hi, lo, hi)


def _as_count(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    value = int(value)
    if value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value}")
    return value


def _satisfied(pos: np.ndarray, lo: float, hi: np.ndarray, min_dist: float) -> bool:
    if np.any(pos < lo) or np.any(pos > hi):
        return False
    pairs = cKDTree(pos).query_pairs(min_dist, output_type="ndarray")
    if len(pairs) == 0:
        return True
    # query_pairs is inclusive at min_dist, which the constraint allows.
    d = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    return bool(np.all(d >= min_dist))


def _soft_sphere(dr, sigma, epsilon, alpha):
    """jax-md's ``energy.soft_sphere`` (a float alpha), the same operations: importing
    ``jax_md.energy`` imports flax, e3nn-jax and ml_collections for its neural-network
    potentials, 1.4-2.0 s of every process that packs (a sweep's workers, ``jaxcompact
    run``), for this one function."""
    util = jax_md("util")
    dr = dr / sigma
    return util.safe_mask(dr < 1.0, lambda d: epsilon / alpha * (jnp.float32(1.0) - d) ** alpha,
                          dr, jnp.float32(0.0))


@functools.lru_cache(maxsize=8)
def _relaxer(box: tuple, min_gap: float, wall_lo: tuple, wall_hi: tuple):
    """Builds the jitted pieces for one box; cached so that repeated calls whose
    neighbour-list capacities match reuse the compiled code."""
    minimize, partition, space = jax_md("minimize", "partition", "space")

    # float32 throughout, whatever the caller's x64 setting: it is faster, and
    # gives the same result either way. The hard constraints are checked
    # afterwards in float64.
    f32 = jnp.float32
    sigma = (1.0 + min_gap) * (1.0 + _SIGMA_MARGIN)
    box_np = np.asarray(box, dtype=np.float32)
    wall_lo_j = jnp.asarray(wall_lo, dtype=f32)
    wall_hi_j = jnp.asarray(wall_hi, dtype=f32)
    # Keep the positions handed to the cell list inside [0, L): projecting
    # onto the box never increases distances, so the list stays a superset
    # of the true neighbours even if a particle overshoots a wall.
    clip_hi = jnp.asarray(box_np * (1.0 - 1e-6), dtype=f32)

    displacement, shift = space.free()
    neighbour_fn = sharing_cell_lists(partition.neighbor_list(
        displacement,
        box_np,
        r_cutoff=sigma,
        dr_threshold=_NEIGHBOUR_SKIN,
        format=partition.Dense,
    ))

    def pair_energy(pos, neighbor):
        # Written out rather than via smap so the sum stays in float32
        # (smap asks for a float64 accumulator, which warns without x64).
        idx = neighbor.idx
        real = idx < pos.shape[0]
        other = pos[jnp.where(real, idx, 0)]
        dr = space.distance(pos[:, None, :] - other)
        e = _soft_sphere(dr, f32(sigma), f32(1.0), f32(2.0))
        # Dense lists hold each pair twice.
        return 0.5 * jnp.sum(jnp.where(real, e, 0.0))

    def total_energy(pos, neighbor):
        below = jnp.maximum(wall_lo_j - pos, 0.0)
        above = jnp.maximum(pos - wall_hi_j, 0.0)
        walls = 0.5 * _WALL_STIFFNESS * jnp.sum(below * below + above * above)
        return pair_energy(pos, neighbor) + walls

    init_fn, apply_fn = minimize.fire_descent(
        total_energy,
        shift,
        dt_start=0.25 * _FIRE_DT_MAX,
        dt_max=_FIRE_DT_MAX,
        alpha_start=_FIRE_ALPHA_START,
    )

    def for_list(pos):
        return jnp.clip(pos, 0.0, clip_hi)

    # Early exit test, in float32 with a little slack so that whatever passes
    # it passes the exact float64 check on the host as well.
    slack = 1e-4
    dist_ok = f32((1.0 + min_gap) + slack)
    lo_ok = f32(0.5 + min_gap + slack)
    hi_ok = jnp.asarray(np.asarray(box) - 0.5 - min_gap - slack, dtype=f32)

    def looks_done(pos, neighbor):
        idx = neighbor.idx
        real = idx < pos.shape[0]
        dr = space.distance(pos[:, None, :] - pos[jnp.where(real, idx, 0)])
        pairs_ok = jnp.all(jnp.where(real, dr >= dist_ok, True))
        walls_ok = jnp.all((pos >= lo_ok) & (pos <= hi_ok))
        return pairs_ok & walls_ok

    def fire_step(_, carry):
        state, nbrs = carry
        nbrs = nbrs.update(for_list(state.position))
        state = apply_fn(state, neighbor=nbrs)
        return state, nbrs

    @jax.jit
    def chunk(state, nbrs):
        """Up to _STEPS_PER_CHUNK FIRE steps, stopping early once done."""

        def keep_going(carry):
            _, nbrs, blocks, done = carry
            return (blocks < _STEPS_PER_CHUNK // _STEPS_PER_TEST) & ~done

        def block(carry):
            state, nbrs, blocks, _ = carry
            state, nbrs = jax.lax.fori_loop(0, _STEPS_PER_TEST, fire_step, (state, nbrs))
            # Refresh first: the Verlet guarantee (no missing pair closer
            # than the cutoff) holds only right after an update.
            nbrs = nbrs.update(for_list(state.position))
            overflow = jnp.asarray(nbrs.did_buffer_overflow).astype(bool)
            done = overflow | looks_done(state.position, nbrs)
            return state, nbrs, blocks + 1, done

        state, nbrs, _, _ = jax.lax.while_loop(
            keep_going, block, (state, nbrs, jnp.int32(0), jnp.bool_(False))
        )
        return state, nbrs

    def bucket(capacity):
        return round_up(capacity, _CAPACITY_BUCKET)

    def allocate(pos, extra_capacity=0):
        # (Its cell-list closure is shared by every allocation: sharing_cell_lists.)
        nbrs = neighbour_fn.allocate(for_list(pos), extra_capacity=extra_capacity)
        # The capacities are static too and differ from seed to seed; rounded up to a
        # few buckets (a function of this configuration alone, so the packing stays a
        # deterministic function of the seed) they recompile `chunk` only rarely.
        n = pos.shape[0]
        width = max(min(bucket(nbrs.max_occupancy), n - 1), nbrs.idx.shape[1])
        # Padding slots hold the index N, as jax-md's own empty slots do.
        idx = jnp.pad(nbrs.idx, ((0, 0), (0, width - nbrs.idx.shape[1])), constant_values=n)
        changes = {"max_occupancy": width, "idx": idx}
        if nbrs.cell_list_capacity is not None:
            changes["cell_list_capacity"] = bucket(nbrs.cell_list_capacity)
        return nbrs.set(**changes)

    init = jax.jit(init_fn)
    return allocate, init, chunk


def _relax(start, box, min_gap, wall_lo, wall_hi, lo, hi) -> np.ndarray:
    allocate, init, chunk = _relaxer(
        tuple(float(x) for x in box),
        min_gap,
        tuple(float(x) for x in wall_lo),
        tuple(float(x) for x in wall_hi),
    )
    min_dist = 1.0 + min_gap
    pos = jnp.asarray(start, dtype=jnp.float32)
    nbrs = allocate(pos)
    state = init(pos, neighbor=nbrs)
    extra = 0
    reallocations = 0
    chunks = 0
    while chunks < _MAX_CHUNKS:
        new_state, new_nbrs = chunk(state, nbrs)
        if bool(new_nbrs.did_buffer_overflow):
            # Forces after an overflow miss pairs, so the chunk is redone
            # from its start with a bigger list.
            reallocations += 1
            if reallocations > _MAX_REALLOCATIONS:
                raise RuntimeError(
                    "random_packing: neighbour list kept overflowing; "
                    "the configuration is too dense to relax"
                )
            extra += max(4, new_nbrs.idx.shape[1] // 4)
            nbrs = allocate(new_state.position, extra_capacity=extra)
            continue
        state, nbrs = new_state, new_nbrs
        chunks += 1
        pos64 = np.asarray(state.position, dtype=np.float64)
        if not np.all(np.isfinite(pos64)):
            raise RuntimeError("random_packing: minimisation produced non-finite positions")
        if _satisfied(pos64, lo, hi, min_dist):
            return pos64
    raise RuntimeError(
        f"random_packing: overlaps remain after {_MAX_CHUNKS * _STEPS_PER_CHUNK} "
        "minimisation steps; try a larger box, fewer particles or a smaller min_gap"
    )
