"""Host-side measurements on the final state of a compaction.

Everything here works on NumPy arrays in reduced units (particle diameter d = 1 unless a
``diameter``/``radius`` argument says otherwise) and never imports JAX, so it can run on
stored results without a device.

* :func:`void_ratio`, :func:`packing_fraction` -- global void ratio and packing fraction.
* :func:`sphere_box_volume` -- volume of each sphere inside an axis-aligned box.
* :func:`void_ratio_profile`, :func:`default_profile_radii` -- e(r) inside a centred cube.
* :func:`force_tail_exponents`, :func:`force_pdf` -- the two exponential tails of the
  PDF of f_n/f_c and a histogram for plotting.
* :func:`coordination` -- Z, Z+ and Z- from the particle-particle normal forces.
* :func:`regime_times` -- when the particles aggregate against when the walls arrive.
* :func:`trailing_window` -- mean and spread of a series over a run's last steps.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import brentq

__all__ = [
    "void_ratio",
    "packing_fraction",
    "sphere_box_volume",
    "void_ratio_profile",
    "default_profile_radii",
    "force_tail_exponents",
    "force_pdf",
    "coordination",
    "regime_times",
    "trailing_window",
    "SPHERE_BOX_VOLUME_ABS_ERROR",
    "MIN_TAIL_SAMPLES",
]

# Bound on |computed - exact| / r**3 of sphere_box_volume.  The formulas are exact; this
# is the round-off allowance, checked in the tests against symmetric exact cases and an
# independent adaptive quadrature (the measured worst case is about 1e-15).
SPHERE_BOX_VOLUME_ABS_ERROR = 1e-12

# Smallest number of samples for which a tail rate is estimated at all.
MIN_TAIL_SAMPLES = 20


# ---------------------------------------------------------------------------------------
# Global void ratio
# ---------------------------------------------------------------------------------------


def _solid_volume(n_particles: int, diameter: float) -> float:
    return n_particles * math.pi * diameter**3 / 6.0


def void_ratio(box_lengths: ArrayLike, n_particles: int, *, diameter: float = 1.0) -> float:
    """Void ratio ``e = V_box / V_s - 1`` of ``n_particles`` spheres in a box.

    ``V_box = prod(box_lengths)`` and ``V_s = n * pi * d**3 / 6``.

    Args:
        box_lengths: (3,) inner side lengths of the box (wall-to-wall distances).
        n_particles: number of spheres.
        diameter: sphere diameter (1 in reduced units).

    Caveat: ``V_s`` is the sum of the sphere volumes, so the volume shared by overlapping
    soft spheres is counted twice; at large overlaps (high ``p / sigma_e``) ``e`` is an
    under-estimate of the true pore fraction and can become negative.
    """
    lengths = np.asarray(box_lengths, dtype=float)
    if lengths.shape != (3,):
        raise ValueError(f"box_lengths must have shape (3,), got {lengths.shape}")
    if n_particles <= 0:
        raise ValueError("n_particles must be positive")
    return float(np.prod(lengths) / _solid_volume(n_particles, diameter) - 1.0)


def packing_fraction(
    box_lengths: ArrayLike, n_particles: int, *, diameter: float = 1.0
) -> float:
    """Packing fraction ``phi = V_s / V_box = 1 / (1 + e)``.

    Same arguments and the same caveat (overlaps counted twice) as :func:`void_ratio`.
    """
    lengths = np.asarray(box_lengths, dtype=float)
    if lengths.shape != (3,):
        raise ValueError(f"box_lengths must have shape (3,), got {lengths.shape}")
    if n_particles <= 0:
        raise ValueError("n_particles must be positive")
    return float(_solid_volume(n_particles, diameter) / np.prod(lengths))


# ---------------------------------------------------------------------------------------
# Volume of a sphere inside a box
# ---------------------------------------------------------------------------------------


def _cap_below(height: np.ndarray, radius: float) -> np.ndarray:
    """Volume of a ball of ``radius`` below the plane at signed ``height`` from its centre."""
    h = np.clip(height, -radius, radius)
    return math.pi * (radius + h) ** 2 * (2.0 * radius - h) / 3.0


def _disk_corner(a: np.ndarray, b: np.ndarray, rho2: np.ndarray) -> np.ndarray:
    """Area of the disk ``x**2 + y**2 < rho2`` with ``x > a``, ``y > b``, for a, b >= 0."""
    inside = a * a + b * b < rho2
    b = np.minimum(b, np.sqrt(np.maximum(rho2, 0.0)))
    w = np.sqrt(np.maximum(rho2 - b * b, 0.0))
    a = np.minimum(a, w)
    v = np.sqrt(np.maximum(rho2 - a * a, 0.0))
    # Integral of (sqrt(rho2 - x**2) - b) over a < x < w, with arctan2 so that a disk of
    # radius 0 needs no special case.
    area = 0.5 * rho2 * (np.arctan2(w, b) - np.arctan2(a, v)) - 0.5 * (w * b + a * v) + a * b
    return np.where(inside, np.maximum(area, 0.0), 0.0)


def _zone_primitive(a: np.ndarray, z: np.ndarray, radius: float) -> np.ndarray:
    """A primitive in z of ``arccos(a / sqrt(r^2 - z^2))`` for a >= 0, z^2 <= r^2 - a^2.

    ``z acos(a/rho) - a asin(z/s) + r atan(a z / (r sqrt(s^2 - z^2)))``, ``s^2 = r^2 - a^2``
    (integration by parts, then the standard integral of 1/((r^2-z^2) sqrt(s^2-z^2))).
    Written with arctan2 and ``acos = pi/2 - atan2`` so that the pole (rho = 0) at
    a = 0 takes its limit value.
    """
    t = np.sqrt(np.maximum(radius * radius - a * a - z * z, 0.0))
    return (
        z * (0.5 * math.pi - np.arctan2(a, t))
        - a * np.arctan2(z, t)
        + radius * np.arctan2(a * z, radius * t)
    )


def _ball_octant(a: np.ndarray, b: np.ndarray, c: np.ndarray, radius: float) -> np.ndarray:
    """Volume of the ball of ``radius`` at the origin with x > a, y > b, z > c (a, b, c >= 0).

    Divergence theorem, ``V = (1/3) * surface integral of p . n``: the spherical part contributes
    ``r * area``, the face x = a contributes ``-a * area(face)``, and so on.  By
    Archimedes the spherical area is ``r * int_c^z_m phi(z) dz`` with
    ``phi = acos(a/rho) - asin(b/rho)`` the angle of the slice circle inside the
    quadrant and ``z_m^2 = r^2 - a^2 - b^2``; the faces are disk corners.
    """
    r2 = radius * radius
    inside = a * a + b * b + c * c < r2
    z_top = np.sqrt(np.maximum(r2 - a * a - b * b, 0.0))
    c = np.minimum(c, z_top)

    def zone(z: np.ndarray) -> np.ndarray:
        # asin(b/rho) = pi/2 - acos(b/rho)
        return _zone_primitive(a, z, radius) + _zone_primitive(b, z, radius) - 0.5 * math.pi * z

    sphere_term = r2 * (zone(z_top) - zone(c))
    face_terms = (
        a * _disk_corner(b, c, r2 - a * a)
        + b * _disk_corner(a, c, r2 - b * b)
        + c * _disk_corner(a, b, r2 - c * c)
    )
    return np.where(inside, np.maximum((sphere_term - face_terms) / 3.0, 0.0), 0.0)


def _axis_terms(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Write the indicator of lo < x < hi as a sum of c_i 1[x > t_i] with t_i >= 0.

    Valid inside integrals over a ball centred at 0 whose other factors do not depend on
    the sign of x: there 1[x > t] for t < 0 equals 2 * 1[x > 0] - 1[x > -t].  Returns
    (m, 3) thresholds (0, |lo|, |hi|) and (m, 3) coefficients.
    """
    lo_neg = lo < 0.0
    hi_neg = hi < 0.0
    thresholds = np.stack([np.zeros_like(lo), np.abs(lo), np.abs(hi)], axis=-1)
    coefficients = np.stack(
        [
            2.0 * lo_neg - 2.0 * hi_neg,
            np.where(lo_neg, -1.0, 1.0),
            np.where(hi_neg, 1.0, -1.0),
        ],
        axis=-1,
    )
    return thresholds, coefficients


def _ball_box_volume(rel_lo: np.ndarray, rel_hi: np.ndarray, radius: float) -> np.ndarray:
    """Exact volume of the ball of ``radius`` at 0 inside the box [rel_lo, rel_hi], (m, 3).

    The box indicator is a product over axes of 1[x_k > lo_k] - 1[x_k > hi_k]; with
    :func:`_axis_terms` this expands into 27 octant volumes with non-negative corners.
    """
    lo = np.clip(rel_lo, -radius, radius)
    hi = np.clip(rel_hi, -radius, radius)
    t, coef = _axis_terms(lo, hi)
    weights = coef[:, 0, :, None, None] * coef[:, 1, None, :, None] * coef[:, 2, None, None, :]
    octants = _ball_octant(
        t[:, 0, :, None, None], t[:, 1, None, :, None], t[:, 2, None, None, :], radius
    )
    return np.maximum(np.sum(weights * octants, axis=(1, 2, 3)), 0.0)


def sphere_box_volume(
    centres: ArrayLike,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
    radius: float = 0.5,
) -> np.ndarray:
    """Volume of each sphere that lies inside the axis-aligned box ``[box_lo, box_hi]``.

    For each sphere, per axis ``k``, the box is either clear of the sphere, cuts it, or
    misses it.  Then

    * a sphere missed on any axis gives 0, one clear on all axes ``4/3 pi r^3``;
    * a sphere cut on one axis only gives the exact cap difference
      ``V(h_hi) - V(h_lo)``, ``V(h) = pi (r + h)^2 (2r - h) / 3`` (ball below height h);
    * otherwise (cut on two or three axes) the box indicator is expanded, axis by axis,
      into indicators of half-spaces ``x_k > t`` with ``t >= 0`` (using the ball's mirror
      symmetry for faces on the far side of the centre), which turns the volume into 27
      octant volumes ``V(a, b, c) = |ball with x > a, y > b, z > c|``.  Each octant volume
      is closed-form, from the divergence theorem
      ``V = (1/3) [r * S - a A_x - b A_y - c A_z]`` with ``A_x`` the (closed-form) area
      of the face ``x = a`` inside the ball and ``S = r int_c^z_m phi(z) dz`` the spherical
      area (Archimedes), ``phi = acos(a/rho) - asin(b/rho)``, ``rho^2 = r^2 - z^2``,
      integrated analytically.

    Precision: exact up to round-off; the tests hold it to
    ``|error| <= SPHERE_BOX_VOLUME_ABS_ERROR * r**3`` (1e-12 r^3) and the measured worst
    case is about 1e-15 r^3.

    Args:
        centres: (n, 3) sphere centres.
        box_lo: (3,) lower corner of the box.
        box_hi: (3,) upper corner of the box, ``box_hi > box_lo``.
        radius: sphere radius (0.5 for unit diameter).

    Returns:
        (n,) volumes.

    Caveat: each sphere is treated alone; where soft spheres overlap, the shared lens is
    counted once per sphere, so a sum over spheres exceeds the solid volume.
    """
    centres = np.asarray(centres, dtype=float)
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    if centres.ndim != 2 or centres.shape[1] != 3:
        raise ValueError(f"centres must have shape (n, 3), got {centres.shape}")
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError("box_lo and box_hi must have shape (3,)")
    if not np.all(hi > lo):
        raise ValueError("box_hi must exceed box_lo on every axis")
    if not radius > 0.0:
        raise ValueError("radius must be positive")

    rel_lo = lo - centres
    rel_hi = hi - centres
    clear = (rel_lo <= -radius) & (rel_hi >= radius)
    missed = (rel_hi <= -radius) | (rel_lo >= radius)
    any_missed = np.any(missed, axis=1)
    n_cut = np.sum(~clear, axis=1)

    volume = np.zeros(centres.shape[0])
    volume[(n_cut == 0)] = 4.0 / 3.0 * math.pi * radius**3

    single = (n_cut == 1) & ~any_missed
    if np.any(single):
        axis = np.argmax(~clear[single], axis=1)
        rows = np.nonzero(single)[0]
        volume[single] = _cap_below(rel_hi[rows, axis], radius) - _cap_below(
            rel_lo[rows, axis], radius
        )

    multiple = (n_cut >= 2) & ~any_missed
    if np.any(multiple):
        volume[multiple] = _ball_box_volume(rel_lo[multiple], rel_hi[multiple], radius)
    return volume


# ---------------------------------------------------------------------------------------
# Void-ratio profile
# ---------------------------------------------------------------------------------------


def default_profile_radii(n: int = 20) -> np.ndarray:
    """``n`` evenly spaced probe sizes r/L from 0.1 to 1.0 (both included)."""
    return np.linspace(0.1, 1.0, n)


def void_ratio_profile(
    positions: ArrayLike,
    box_lo: ArrayLike,
    box_hi: ArrayLike,
    r_over_L: ArrayLike,
    *,
    radius: float = 0.5,
) -> np.ndarray:
    """Void ratio ``e(r) = V_cube / V_s(cube) - 1`` inside cubes centred on the box centre.

    The cube has side ``2r`` with ``r = (r/L) * L`` and ``L = min(box_hi - box_lo) / 2``,
    so ``r/L = 1`` makes it touch the two nearest walls.  ``V_s(cube)`` is the particle
    volume inside the cube, each sphere's share counted by :func:`sphere_box_volume`
    (to its stated precision), not by whether its centre is inside.

    Args:
        positions: (n, 3) sphere centres.
        box_lo, box_hi: (3,) corners of the container.
        r_over_L: (k,) probe sizes, each in (0, 1].
        radius: sphere radius (0.5 for unit diameter).

    Returns:
        (k,) void ratios; ``inf`` for a probe that holds no particle volume.

    Raises:
        ValueError: if any ``r/L`` lies outside (0, 1].

    Caveat: for ``r`` of a few diameters the cube holds only a handful of spheres and
    ``e(r)`` reflects the local structure (e.g. a sphere sitting at the centre), not a
    material property; compare profiles at ``r`` well above ``d``.
    """
    positions = np.asarray(positions, dtype=float)
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    ratios = np.atleast_1d(np.asarray(r_over_L, dtype=float))
    if ratios.ndim != 1:
        raise ValueError("r_over_L must be one-dimensional")
    if not np.all((ratios > 0.0) & (ratios <= 1.0)):
        raise ValueError("every r/L must lie in (0, 1]")
    centre = 0.5 * (lo + hi)
    half_length = 0.5 * float(np.min(hi - lo))
    profile = np.empty(ratios.shape)
    for i, ratio in enumerate(ratios):
        r = ratio * half_length
        solid = float(np.sum(sphere_box_volume(positions, centre - r, centre + r, radius)))
        cube = (2.0 * r) ** 3
        profile[i] = cube / solid - 1.0 if solid > 0.0 else np.inf
    return profile


# ---------------------------------------------------------------------------------------
# Force statistics
# ---------------------------------------------------------------------------------------


def _unit_mean(t: float) -> float:
    """Mean of u on [0, 1] under the density proportional to exp(t u)."""
    if t < 0.0:
        return 1.0 - _unit_mean(-t)
    if t < 1e-2:
        # 1/(1 - exp(-t)) - 1/t cancels catastrophically at small t.
        t2 = t * t
        return 0.5 + t * (1.0 / 12.0 - t2 * (1.0 / 720.0 - t2 * (1.0 / 30240.0 - t2 / 1209600.0)))
    return -1.0 / math.expm1(-t) - 1.0 / t


def _truncated_exponential_rate(samples: np.ndarray, lower: float, upper: float) -> float:
    """MLE of ``lam`` for samples on [lower, upper] with density proportional to exp(lam x).

    The likelihood equation is ``mean(x) = d/dlam log int exp(lam x) dx``, i.e. the model
    mean equals the sample mean; the model mean increases monotonically with ``lam``.
    """
    width = upper - lower
    target = (float(np.mean(samples)) - lower) / width
    bound = 1e6  # in units of 1/width; beyond it the tail is a spike at one end
    if target <= _unit_mean(-bound):
        return -math.inf
    if target >= _unit_mean(bound):
        return math.inf
    t = brentq(lambda s: _unit_mean(s) - target, -bound, bound, xtol=1e-14, rtol=1e-14)
    return t / width


def force_tail_exponents(
    fn_over_fc: ArrayLike,
    *,
    minus_range: tuple[float, float] = (-0.5, 0.0),
    plus_range: tuple[float, float] = (0.0, 1.5),
    min_samples: int = MIN_TAIL_SAMPLES,
) -> tuple[float, float]:
    """Rates of the two exponential tails of the PDF of ``x = f_n / f_c``.

    Model: ``P(x) ∝ exp(beta_minus x)`` on [-0.5, 0] and ``P(x) ∝ exp(-beta_plus x)`` on
    [0, 1.5].  Each rate is the maximum-likelihood estimate for the samples inside its
    (closed) interval alone, under a truncated exponential: for samples on [a, b] with
    density ``lam exp(lam x) / (exp(lam b) - exp(lam a))`` the MLE solves

        mean(x) = d/dlam log int_a^b exp(lam x) dx
                = a + w (1 / (1 - exp(-lam w)) - 1 / (lam w)),  w = b - a,

    (``(a + b) / 2`` at ``lam = 0``), found with Brent's method.  Then
    ``beta_minus = lam`` on [-0.5, 0] and ``beta_plus = -lam`` on [0, 1.5]; either may be
    negative.  No histogram is involved, so the estimate does not depend on a bin width.

    Args:
        fn_over_fc: (m,) normal contact forces over the adhesion force (tensile < 0).
        minus_range, plus_range: the fitting intervals.
        min_samples: fewest samples in an interval for which a rate is returned.

    Returns:
        ``(beta_plus, beta_minus)``; a tail whose interval holds fewer than
        ``min_samples`` (20) samples gives ``nan``.  A tail whose samples all sit at one
        end gives ``±inf``.

    Caveat: the estimate is the best exponential fit on the interval whatever the true
    shape is; a PDF that is not exponential there (a peak inside the interval) still gets
    a finite rate, so check it against :func:`force_pdf`.  A sample exactly at 0 belongs
    to both intervals.
    """
    x = np.asarray(fn_over_fc, dtype=float).ravel()
    x = x[np.isfinite(x)]

    def rate(lower: float, upper: float) -> float:
        if not upper > lower:
            raise ValueError("a fitting interval must have upper > lower")
        inside = x[(x >= lower) & (x <= upper)]
        if inside.size < min_samples:
            return math.nan
        return _truncated_exponential_rate(inside, lower, upper)

    beta_minus = rate(*minus_range)
    beta_plus = -rate(*plus_range)
    return beta_plus, beta_minus


def force_pdf(
    fn_over_fc: ArrayLike,
    bins: int | ArrayLike = 50,
    *,
    range: tuple[float, float] | None = None,  # noqa: A002 - mirrors numpy.histogram
) -> tuple[np.ndarray, np.ndarray]:
    """Histogram estimate of the PDF of ``f_n / f_c`` for plotting.

    Args:
        fn_over_fc: (m,) normalised normal forces.
        bins: number of bins or (nbins + 1,) bin edges, as in ``numpy.histogram``.
        range: (lower, upper) of the bins when ``bins`` is a number.

    Returns:
        ``(centres, density)``, each (nbins,), with ``sum(density * bin_widths) = 1``.

    Caveat: the density is normalised over the samples inside the bins only; forces
    outside ``range``/the edges are dropped, which raises the curve.
    """
    x = np.asarray(fn_over_fc, dtype=float).ravel()
    density, edges = np.histogram(x[np.isfinite(x)], bins=bins, range=range, density=True)
    return 0.5 * (edges[:-1] + edges[1:]), density


# ---------------------------------------------------------------------------------------
# Coordination
# ---------------------------------------------------------------------------------------


def mean_coordination(n_contacts, n_particles: int) -> float:
    """Z = 2 m / n: m particle-particle contacts (each pair once) among n particles,
    rattlers included, wall contacts not.  The one definition: the time series, the stop
    rule, :func:`coordination` and the sensitivity tools all count with it."""
    return 2.0 * float(n_contacts) / n_particles


def coordination(fn: ArrayLike, n_particles: int) -> dict[str, float]:
    """Coordination numbers from particle-particle normal forces.

    With ``m`` contacts (each pair listed once) among ``n`` particles:
    ``Z = 2 m / n``, ``Z_plus = 2 m_plus / n`` over compressive contacts (``f_n >= 0``) and
    ``Z_minus = 2 m_minus / n`` over tensile ones (``f_n < 0``).  A contact with
    ``f_n == 0`` exactly is counted as compressive, so ``Z = Z_plus + Z_minus`` holds
    exactly (``Z`` is computed as that sum, within one rounding of ``2 m / n``).

    Args:
        fn: (m,) normal forces of the particle-particle contacts, compressive positive.
        n_particles: all particles, rattlers included.

    Returns:
        dict with ``Z``, ``Z_plus``, ``Z_minus`` and the counts ``n_contacts``,
        ``n_plus``, ``n_minus``.

    Raises:
        ValueError: for a non-finite force or a non-positive ``n_particles``.

    Caveat: rattlers (particles with no contact) are in ``n``, so Z is lower than the
    mean coordination of the load-bearing network; wall contacts are not included.
    """
    forces = np.asarray(fn, dtype=float).ravel()
    if n_particles <= 0:
        raise ValueError("n_particles must be positive")
    if not np.all(np.isfinite(forces)):
        raise ValueError("normal forces must be finite")
    n_minus = int(np.count_nonzero(forces < 0.0))
    n_contacts = int(forces.size)
    n_plus = n_contacts - n_minus
    z_plus = mean_coordination(n_plus, n_particles)
    z_minus = mean_coordination(n_minus, n_particles)
    return {
        # The sum rather than 2 m / n so that the identity holds to the last bit.
        "Z": z_plus + z_minus,
        "Z_plus": z_plus,
        "Z_minus": z_minus,
        "n_contacts": n_contacts,
        "n_plus": n_plus,
        "n_minus": n_minus,
    }


# ---------------------------------------------------------------------------------------
# The interior (bulk) of the box
# ---------------------------------------------------------------------------------------

#: Distance from every wall, in d, beyond which a particle counts as interior.  In the
#: e(r/L) profiles of the first reduced campaign (178 converged rigid runs, N = 500) the
#: void ratio of the probe cube is flat within about 5 % from 1.5 d to 0.2 d from the walls
#: and jumps only in the last layer (the gap between the wall and the spheres that touch
#: it); one diameter leaves that first layer (centres at 0.5 d) out and keeps most of a
#: small box.
BULK_WIDTH = 1.0


def interior_mask(positions: ArrayLike, box_lo: ArrayLike, box_hi: ArrayLike,
                  width: float = BULK_WIDTH) -> np.ndarray:
    """(n,) True for the particles whose centres lie at least ``width`` from every wall."""
    x = np.asarray(positions, dtype=float)
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    return np.all((x - lo >= width) & (hi - x >= width), axis=1)


def bulk_measures(positions: ArrayLike, box_lo: ArrayLike, box_hi: ArrayLike,
                  i: ArrayLike, j: ArrayLike, fn: ArrayLike, fc: float,
                  width: float = BULK_WIDTH, *, radius: float = 0.5) -> dict[str, float]:
    """e, phi, Z, Z+, Z-, beta+ and beta- of the interior of the box.

    The void ratio is that of the box inset by ``width`` on every side, with the particle
    volume inside it counted exactly (:func:`sphere_box_volume`).  Z and Z+- are the mean
    contact counts of the interior particles (contacts with any partner); beta+- are fitted
    on the contacts with at least one interior particle.  ``i, j, fn``: the pair contacts,
    each once.  Quantities with nothing to measure are NaN; ``bulk_n_particles`` says how
    many particles are interior.
    """
    x = np.asarray(positions, dtype=float)
    lo = np.asarray(box_lo, dtype=float) + width
    hi = np.asarray(box_hi, dtype=float) - width
    inside = interior_mask(x, box_lo, box_hi, width)
    n_inside = int(np.count_nonzero(inside))
    out = {"bulk_width": float(width), "bulk_n_particles": n_inside}
    nan = float("nan")
    if np.all(hi > lo):
        solid = float(np.sum(sphere_box_volume(x, lo, hi, radius)))
        volume = float(np.prod(hi - lo))
        out["bulk_void_ratio"] = volume / solid - 1.0 if solid > 0 else nan
        out["bulk_packing_fraction"] = solid / volume
    else:
        out["bulk_void_ratio"] = out["bulk_packing_fraction"] = nan
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    forces = np.asarray(fn, dtype=float)
    ends_i, ends_j = inside[i], inside[j]
    if n_inside:
        # Each contact counts once for each of its interior ends.
        per_end = np.concatenate([forces[ends_i], forces[ends_j]])
        z_minus = float(np.count_nonzero(per_end < 0)) / n_inside
        z_plus = float(per_end.size) / n_inside - z_minus
        out.update(bulk_Z=z_plus + z_minus, bulk_Z_plus=z_plus, bulk_Z_minus=z_minus)
    else:
        out.update(bulk_Z=nan, bulk_Z_plus=nan, bulk_Z_minus=nan)
    touching = forces[ends_i | ends_j]
    if fc > 0 and touching.size:
        out["bulk_beta_plus"], out["bulk_beta_minus"] = force_tail_exponents(touching / fc)
    else:
        out["bulk_beta_plus"] = out["bulk_beta_minus"] = nan
    return out


# ---------------------------------------------------------------------------------------
# Regime: aggregation against wall arrival
# ---------------------------------------------------------------------------------------

#: Z at which the particles count as aggregated (a loose network, well below jamming).
AGGREGATED_Z = 3.0


def _first_crossing(time: np.ndarray, values: np.ndarray, level: float) -> float:
    """The first time ``values`` reaches ``level``, linearly interpolated between the two
    samples around it; NaN if it never does (0 if it starts there)."""
    above = np.nonzero(values >= level)[0]
    if not len(above):
        return float("nan")
    k = int(above[0])
    if k == 0:
        return float(time[0])
    t0, t1, v0, v1 = time[k - 1], time[k], values[k - 1], values[k]
    return float(t0 + (t1 - t0) * (level - v0) / (v1 - v0))


def regime_times(time: ArrayLike, Z: ArrayLike, walls: ArrayLike,
                 diameter: float = 1.0) -> dict[str, float]:
    """Which comes first: the particles' aggregation or the walls' arrival (docs/regime.md).

    ``aggregation_time`` is the first time Z reaches :data:`AGGREGATED_Z`.
    ``wall_travel_time`` is the first time the walls' mean |displacement| from their start
    reaches half of its largest value in the run: the time scale of the walls' approach.
    (A fixed distance does not serve: in a 500-particle box the walls of a loose run move
    0.2-0.3 d in all, and a box that first expands moves them outwards.)  Their ratio
    ``wall_over_aggregation`` is below 1 when the walls sweep the particles together before
    these aggregate on their own, and above 1 in the regime the reference describes at low
    p.  Read from the time series (``series_every`` sets the resolution), interpolated
    linearly between samples; NaN where a level is never reached.

    Args:
        time: (k,) sample times, any unit (the results come in it).
        Z: (k,) coordination numbers.
        walls: (k, 6) wall positions (lo x, y, z, hi x, y, z), in the unit of ``diameter``.
    """
    time = np.asarray(time, np.float64)
    walls = np.asarray(walls, np.float64)
    travel = np.mean(np.abs(walls - walls[0]), axis=1) / diameter
    aggregation = _first_crossing(time, np.asarray(Z, np.float64), AGGREGATED_Z)
    arrival = (_first_crossing(time, travel, 0.5 * float(travel.max()))
               if travel.max() > 0 else float("nan"))
    return {"aggregation_time": aggregation, "wall_travel_time": arrival,
            "wall_over_aggregation": arrival / aggregation if aggregation > 0
            else float("nan")}


def trailing_window(step: ArrayLike, values: ArrayLike, window: int) -> tuple[float, float]:
    """Mean and half-range of ``values`` over the samples of the trailing ``window`` steps.

    A run can end on its energy test while its void ratio still wanders (an aggregate that
    turns between frictionless walls): its last value then depends on the phase at which
    the test fired, and the window's mean does not."""
    step = np.asarray(step)
    values = np.asarray(values, np.float64)
    inside = step >= step[-1] - window
    chosen = values[inside]
    return float(np.mean(chosen)), float(0.5 * (chosen.max() - chosen.min()))
