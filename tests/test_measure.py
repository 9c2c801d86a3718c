"""Tests of the host-side measurements (jaxcompact.measure)."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from jaxcompact.measure import (
    MIN_TAIL_SAMPLES,
    SPHERE_BOX_VOLUME_ABS_ERROR,
    coordination,
    default_profile_radii,
    force_pdf,
    force_tail_exponents,
    packing_fraction,
    sphere_box_volume,
    void_ratio,
    void_ratio_profile,
)

SIMPLE_CUBIC_VOID_RATIO = 6.0 / math.pi - 1.0


def ball_volume(radius):
    return 4.0 / 3.0 * math.pi * radius**3


def simple_cubic(cells):
    """Touching unit spheres on a simple cubic lattice filling [0, cells]^3."""
    axis = np.arange(cells) + 0.5
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)


# ---------------------------------------------------------------------------------------
# Global void ratio
# ---------------------------------------------------------------------------------------


def test_void_ratio_of_simple_cubic_lattice():
    cells = 7
    n = cells**3
    e = void_ratio([cells, cells, cells], n)
    phi = packing_fraction([cells, cells, cells], n)
    assert e == pytest.approx(SIMPLE_CUBIC_VOID_RATIO, rel=1e-14)
    assert phi == pytest.approx(math.pi / 6.0, rel=1e-14)
    assert e == pytest.approx(1.0 / phi - 1.0, rel=1e-14)


def test_void_ratio_is_scale_free():
    # Doubling every length (box and diameter) leaves the void ratio unchanged.
    box = np.array([3.0, 4.0, 5.5])
    assert void_ratio(2.0 * box, 40, diameter=2.0) == pytest.approx(void_ratio(box, 40))
    assert packing_fraction(box, 80) == pytest.approx(2.0 * packing_fraction(box, 40))


# ---------------------------------------------------------------------------------------
# Sphere volume inside a box
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [0.5, 0.83])
def test_sphere_clear_of_the_box_faces_counts_whole_or_nothing(radius):
    lo, hi = np.zeros(3), np.array([4.0, 5.0, 6.0])
    centres = np.array([[2.0, 2.5, 3.0], [radius, radius, radius], [-radius, 2.0, 3.0],
                        [2.0, 2.0, 6.0 + radius + 1e-9]])
    volumes = sphere_box_volume(centres, lo, hi, radius)
    np.testing.assert_allclose(volumes, [ball_volume(radius)] * 2 + [0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("radius", [0.5, 0.83])
def test_centre_on_face_edge_corner_gives_half_quarter_eighth(radius):
    lo, hi = np.zeros(3), np.array([3.0, 3.0, 3.0])
    centres = np.array([
        [0.0, 1.5, 1.5],  # face
        [1.5, 3.0, 1.5],  # face
        [0.0, 0.0, 1.5],  # edge
        [3.0, 1.5, 0.0],  # edge
        [0.0, 0.0, 0.0],  # corner
        [3.0, 3.0, 3.0],  # corner
    ])
    expected = ball_volume(radius) * np.array([1 / 2, 1 / 2, 1 / 4, 1 / 4, 1 / 8, 1 / 8])
    np.testing.assert_allclose(
        sphere_box_volume(centres, lo, hi, radius), expected,
        rtol=0, atol=SPHERE_BOX_VOLUME_ABS_ERROR * radius**3,
    )


def test_box_inside_sphere_gives_box_volume():
    radius = 1.0
    lo, hi = np.array([-0.3, -0.2, -0.4]), np.array([0.25, 0.35, 0.1])
    assert np.sum((np.maximum(np.abs(lo), np.abs(hi))) ** 2) < radius**2
    volume = sphere_box_volume(np.zeros((1, 3)), lo, hi, radius)[0]
    assert volume == pytest.approx(np.prod(hi - lo), abs=1e-15)


@pytest.mark.parametrize("radius", [0.5, 1.3])
def test_volumes_of_a_partition_add_up(radius):
    # Cutting the space into 8 boxes at an arbitrary point inside the sphere puts every
    # piece on the path for spheres cut on three axes; the pieces must add up exactly.
    rng = np.random.default_rng(7)
    centre = np.array([[0.2, -0.1, 0.3]])
    far = 10.0
    for _ in range(20):
        cut = centre[0] + rng.uniform(-radius, radius, 3) * 0.9
        total = 0.0
        for corner in np.ndindex(2, 2, 2):
            lo = np.where(np.array(corner) == 0, -far, cut)
            hi = np.where(np.array(corner) == 0, cut, far)
            total += sphere_box_volume(centre, lo, hi, radius)[0]
        assert total == pytest.approx(ball_volume(radius), rel=0, abs=8e-15 * radius**3)


def test_cap_from_one_face():
    # Only one face cuts the sphere: the spherical cap of height r - h.
    radius, h = 0.5, 0.17
    volume = sphere_box_volume(np.array([[0.0, 0.0, 0.0]]), [h, -5.0, -5.0], [5.0, 5.0, 5.0],
                               radius)[0]
    assert volume == pytest.approx(math.pi * (radius - h) ** 2 * (2 * radius + h) / 3, rel=1e-14)


def _reference_ball_box_volume(lo, hi, radius):
    """Nested adaptive quadrature of the chord length, independent of the module's formulas."""
    (x_lo, y_lo, z_lo), (x_hi, y_hi, z_hi) = lo, hi

    def kinks(values, start, stop, rho2):
        points = [s * math.sqrt(rho2 - v * v) for v in values if v * v < rho2 for s in (1, -1)]
        return [p for p in points if start < p < stop] or None

    def slice_area(z):
        rho2 = radius**2 - z * z
        if rho2 <= 0.0:
            return 0.0
        rho = math.sqrt(rho2)
        start, stop = max(x_lo, -rho), min(x_hi, rho)
        if stop <= start:
            return 0.0

        def chord(x):
            half = math.sqrt(max(rho2 - x * x, 0.0))
            return max(0.0, min(y_hi, half) - max(y_lo, -half))

        return quad(chord, start, stop, points=kinks((y_lo, y_hi), start, stop, rho2),
                    epsabs=1e-15, epsrel=1e-13, limit=200)[0]

    start, stop = max(z_lo, -radius), min(z_hi, radius)
    corners = [math.hypot(x, y) for x in (x_lo, x_hi) for y in (y_lo, y_hi)]
    z_kinks = kinks((x_lo, x_hi, y_lo, y_hi, *corners), start, stop, radius**2)
    return quad(slice_area, start, stop, points=z_kinks, epsabs=1e-15, epsrel=1e-13,
                limit=200)[0]


# The reference's own round-off makes quad warn; its error is still ~1e-15.
@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_matches_independent_quadrature_to_stated_precision():
    radius = 1.0
    rng = np.random.default_rng(11)
    lo = rng.uniform(-1.1, 0.5, (6, 3))
    hi = lo + rng.uniform(0.2, 1.6, (6, 3))
    for box_lo, box_hi in zip(lo, hi, strict=True):
        volume = sphere_box_volume(np.zeros((1, 3)), box_lo, box_hi, radius)[0]
        reference = _reference_ball_box_volume(box_lo, box_hi, radius)
        assert abs(volume - reference) <= SPHERE_BOX_VOLUME_ABS_ERROR * radius**3


def test_matches_monte_carlo_for_spheres_straddling_faces():
    rng = np.random.default_rng(2024)
    radius = 0.5
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.8, 3.0])  # 0.8 < d: two y faces
    n_spheres, n_points = 40, 200_000
    # Centres within a radius of the box surface: faces, edges and corners all occur.
    centres = rng.uniform(lo - radius, hi + radius, (n_spheres, 3))
    snap = rng.integers(0, 2, (n_spheres, 3)).astype(bool)
    near = np.where(rng.random((n_spheres, 3)) < 0.5, lo, hi)
    centres = np.where(snap, near + rng.uniform(-radius, radius, (n_spheres, 3)), centres)
    volumes = sphere_box_volume(centres, lo, hi, radius)
    assert np.count_nonzero((volumes > 0) & (volumes < ball_volume(radius) - 1e-12)) > 30
    for centre, volume in zip(centres, volumes, strict=True):
        points = centre + rng.uniform(-radius, radius, (n_points, 3))
        hit = (np.sum((points - centre) ** 2, axis=1) < radius**2) & np.all(
            (points > lo) & (points < hi), axis=1)
        p = hit.mean()
        estimate = 8 * radius**3 * p
        standard_error = 8 * radius**3 * math.sqrt(max(p * (1 - p), 1.0 / n_points) / n_points)
        assert abs(volume - estimate) < 5 * standard_error


def test_sphere_box_volume_rejects_bad_input():
    with pytest.raises(ValueError):
        sphere_box_volume(np.zeros((2, 3)), [0, 0, 0], [1, 0, 1])
    with pytest.raises(ValueError):
        sphere_box_volume(np.zeros((2, 2)), [0, 0, 0], [1, 1, 1])


# ---------------------------------------------------------------------------------------
# Void-ratio profile
# ---------------------------------------------------------------------------------------


def test_profile_of_simple_cubic_lattice_is_exact_when_faces_cut_through_centres():
    # Faces through sphere centres (r half-integer) or between spheres (r integer) hold a
    # whole number of unit cells, so e(r) is the lattice value exactly.
    cells = 20
    positions = simple_cubic(cells)
    half_length = cells / 2
    radii = np.arange(1, 21) * 0.5
    profile = void_ratio_profile(positions, np.zeros(3), np.full(3, cells), radii / half_length)
    np.testing.assert_allclose(profile, SIMPLE_CUBIC_VOID_RATIO, rtol=0, atol=1e-12)


def test_profile_of_simple_cubic_lattice_approaches_lattice_value_at_large_r():
    # A face at a generic height leaves a partial layer: the slab volume per unit area
    # differs from the mean by at most pi(u/12 - u^3/3) <= 0.0504 (u = 1/sqrt(12)), so
    # |e(r) - e_lattice| <= (1 + e) * 6 (2r)^2 0.0504 / (pi/6 (2r)^3) ~ 0.55 / r,
    # plus edge terms of order 1/r^2.  Counting by centres errs by ~0.24 at r = 5.2.
    cells = 20
    positions = simple_cubic(cells)
    r_over_L = np.linspace(0.5, 1.0, 41)
    radii = r_over_L * cells / 2
    profile = void_ratio_profile(positions, np.zeros(3), np.full(3, cells), r_over_L)
    deviation = np.abs(profile - SIMPLE_CUBIC_VOID_RATIO)
    assert np.all(deviation <= 0.55 / radii + 1.0 / radii**2)
    assert deviation[-1] < 1e-12


def test_profile_uses_half_the_shortest_side():
    # In an elongated box the cube at r/L = 1 spans the short side and holds 4^3 cells.
    positions = simple_cubic(8)
    positions = positions[positions[:, 0] < 4.0]
    box_hi = np.array([4.0, 8.0, 8.0])
    centre = box_hi / 2
    inside = np.all(np.abs(positions - centre) < 2.0, axis=1)
    profile = void_ratio_profile(positions, np.zeros(3), box_hi, [1.0])
    assert np.count_nonzero(inside) == 64
    assert profile[0] == pytest.approx(SIMPLE_CUBIC_VOID_RATIO, abs=1e-12)


@pytest.mark.parametrize("bad", [0.0, -0.2, 1.0001, math.nan])
def test_profile_rejects_r_over_L_outside_unit_interval(bad):
    with pytest.raises(ValueError):
        void_ratio_profile(simple_cubic(2), np.zeros(3), np.full(3, 2.0), [0.5, bad])


def test_default_profile_radii():
    radii = default_profile_radii()
    assert radii.shape == (20,)
    assert radii[0] == pytest.approx(0.1) and radii[-1] == 1.0
    assert np.all(np.diff(radii) > 0)
    # Centred on a sphere, every probe holds particle volume.
    profile = void_ratio_profile(simple_cubic(5), np.zeros(3), np.full(3, 5.0), radii)
    assert profile.shape == (20,) and np.all(np.isfinite(profile))
    # Centred on the hole between 8 spheres, the smallest probe (half-side 0.2, corner at
    # 0.35 < sqrt(3)/2 - 1/2 = 0.37 from the centre) holds none.
    profile = void_ratio_profile(simple_cubic(4), np.zeros(3), np.full(3, 4.0), radii)
    assert profile[0] == math.inf and np.all(np.isfinite(profile[1:]))


# ---------------------------------------------------------------------------------------
# Force statistics
# ---------------------------------------------------------------------------------------


def truncated_exponential_quantile(u, rate, lower, upper):
    """Inverse CDF of the density proportional to exp(rate x) on [lower, upper]."""
    width = upper - lower
    if abs(rate) * width < 1e-12:
        return lower + u * width
    return lower + np.log1p(u * np.expm1(rate * width)) / rate


def mle_standard_error(rate, lower, upper, n):
    """Asymptotic s.e. of the MLE, 1 / sqrt(n Var(x)), Var from the truncated model."""
    width = upper - lower
    t = rate * width
    variance = width**2 / 12.0 if abs(t) < 1e-4 else width**2 * (
        1.0 / t**2 - 1.0 / (4.0 * math.sinh(t / 2) ** 2))
    return 1.0 / math.sqrt(n * variance)


def synthetic_forces(rng, beta_plus, beta_minus, n_per_tail):
    minus = truncated_exponential_quantile(rng.random(n_per_tail), beta_minus, -0.5, 0.0)
    plus = truncated_exponential_quantile(rng.random(n_per_tail), -beta_plus, 0.0, 1.5)
    # Forces outside both windows must not influence either rate.
    outside = np.concatenate([rng.uniform(-3.0, -0.5001, 500), rng.uniform(1.5001, 6.0, 500)])
    return np.concatenate([minus, plus, outside])


@pytest.mark.parametrize(
    "seed, beta_plus, beta_minus",
    [(1, 2.5, 6.0), (2, 4.0, -1.5), (3, -0.7, 3.0), (4, 0.0, 0.0), (5, 9.0, 15.0)],
)
def test_tail_rates_recovered_from_random_samples(seed, beta_plus, beta_minus):
    rng = np.random.default_rng(seed)
    n = 20_000
    forces = synthetic_forces(rng, beta_plus, beta_minus, n)
    fitted_plus, fitted_minus = force_tail_exponents(forces)
    assert abs(fitted_plus - beta_plus) < 5 * mle_standard_error(-beta_plus, 0.0, 1.5, n)
    assert abs(fitted_minus - beta_minus) < 5 * mle_standard_error(beta_minus, -0.5, 0.0, n)


@pytest.mark.parametrize("beta_plus, beta_minus", [(3.0, 5.0), (-2.0, -4.0), (1e-3, -2e-4)])
def test_tail_rates_from_stratified_samples_are_exact(beta_plus, beta_minus):
    # Evenly spaced quantiles have the model mean up to O(1/n^2), so the MLE must hit the
    # rate to that accuracy; this pins the signs and the small-rate series.
    n = 4000
    u = (np.arange(n) + 0.5) / n
    minus = truncated_exponential_quantile(u, beta_minus, -0.5, 0.0)
    plus = truncated_exponential_quantile(u, -beta_plus, 0.0, 1.5)
    fitted_plus, fitted_minus = force_tail_exponents(np.concatenate([minus, plus]))
    assert fitted_plus == pytest.approx(beta_plus, abs=1e-5)
    assert fitted_minus == pytest.approx(beta_minus, abs=1e-5)


def test_tail_with_too_few_samples_is_nan():
    rng = np.random.default_rng(5)
    plus = rng.uniform(0.01, 1.5, 500)
    few = rng.uniform(-0.5, -0.01, MIN_TAIL_SAMPLES - 1)
    beta_plus, beta_minus = force_tail_exponents(np.concatenate([plus, few]))
    assert math.isfinite(beta_plus) and math.isnan(beta_minus)
    enough = rng.uniform(-0.5, -0.01, MIN_TAIL_SAMPLES)
    assert math.isfinite(force_tail_exponents(np.concatenate([plus, enough]))[1])
    assert all(math.isnan(b) for b in force_tail_exponents(np.array([2.0, -1.0])))


def test_force_pdf_is_a_normalised_density():
    rng = np.random.default_rng(9)
    samples = rng.uniform(-0.5, 1.5, 100_000)
    centres, density = force_pdf(samples, bins=40)
    widths = np.diff(np.linspace(samples.min(), samples.max(), 41))
    assert centres.shape == density.shape == (40,)
    assert np.sum(density * widths) == pytest.approx(1.0)
    # Uniform on an interval of length 2: density 1/2, within binomial noise.
    assert np.all(np.abs(density - 0.5) < 5 * math.sqrt(0.5 * 40 / 2 / 100_000))


# ---------------------------------------------------------------------------------------
# Coordination
# ---------------------------------------------------------------------------------------


def test_coordination_on_hand_made_contacts():
    # 4 particles, 5 contacts: three compressive (one exactly 0), two tensile.
    forces = np.array([1.0, -0.5, 0.0, 2.0, -1e-3])
    result = coordination(forces, 4)
    assert result["Z"] == 2.5
    assert result["Z_plus"] == 1.5
    assert result["Z_minus"] == 1.0
    assert (result["n_contacts"], result["n_plus"], result["n_minus"]) == (5, 3, 2)


def test_coordination_sum_rule_and_edge_cases():
    rng = np.random.default_rng(3)
    forces = rng.normal(size=1001)
    forces[::7] = 0.0
    result = coordination(forces, 377)
    assert result["Z"] == result["Z_plus"] + result["Z_minus"]
    assert result["Z"] == pytest.approx(2 * 1001 / 377, rel=1e-15)
    assert coordination(np.array([]), 10)["Z"] == 0.0
    with pytest.raises(ValueError):
        coordination(np.array([1.0, math.nan]), 3)
    with pytest.raises(ValueError):
        coordination(np.array([1.0]), 0)
