"""Box sizing, random packings and random directions."""

import math

import numpy as np
import pytest
from scipy import stats

from jaxcompact.packing import MAX_PACKING_FRACTION, box_for, random_directions, random_packing

VOID_RATIO = 1.72  # packing fraction ~0.368, the loose samples the simulator starts from
N = 500


def packing_fraction(n, box):
    return n * math.pi / 6.0 / float(np.prod(box))


def assert_valid(pos, box, min_gap):
    """The exact constraints, brute force over every pair."""
    n = len(pos)
    assert pos.shape == (n, 3)
    assert pos.dtype == np.float64
    assert np.all(np.isfinite(pos))
    assert pos.min() >= 0.5 + min_gap
    assert np.all(pos <= np.asarray(box) - 0.5 - min_gap)
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    d[np.diag_indices(n)] = np.inf
    assert d.min() >= 1.0 + min_gap


@pytest.fixture(scope="module")
def box():
    return box_for(N, VOID_RATIO)


@pytest.fixture(scope="module")
def packings(box):
    """Two seeds, and the first seed again."""
    return (random_packing(N, box, seed=11), random_packing(N, box, seed=12),
            random_packing(N, box, seed=11))


# --- box_for -------------------------------------------------------------------------


@pytest.mark.parametrize("n, void_ratio", [(17657, 1.72), (500, 1.2), (2000, 3.5), (10, 20.0)])
def test_box_for_gives_requested_packing_fraction_and_aspect(n, void_ratio):
    box = box_for(n, void_ratio)
    assert box.shape == (3,) and box.dtype == np.float64
    assert packing_fraction(n, box) == pytest.approx(1.0 / (1.0 + void_ratio), rel=1e-12)
    np.testing.assert_allclose(box / box[0], [1.0, 1.0, 1.6], rtol=1e-12)


def test_box_for_reference_size_and_custom_aspect():
    np.testing.assert_allclose(box_for(17657, 1.72), [25.0, 25.0, 40.0], rtol=0.01)
    box = box_for(1000, 2.0, aspect=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(box / box[0], [1.0, 2.0, 3.0], rtol=1e-12)
    assert packing_fraction(1000, box) == pytest.approx(1.0 / 3.0, rel=1e-12)


@pytest.mark.parametrize("args", [(0, 1.72), (-5, 1.72), (2.5, 1.72), (100, 0.0), (100, -1.0),
                                  (100, float("nan")), (100, 1.72, (1.0, 0.0, 1.0)),
                                  (100, 1.72, (1.0, 1.0))])
def test_box_for_rejects_bad_input(args):
    with pytest.raises(ValueError):
        box_for(*args)


# --- random_packing ------------------------------------------------------------------


def test_packing_satisfies_constraints(packings, box):
    for pos in packings:
        assert len(pos) == N
        assert_valid(pos, box, 1e-3)


@pytest.mark.parametrize("n, void_ratio, min_gap", [(200, 1.0 / MAX_PACKING_FRACTION - 1.0, 1e-3),
                                                     (200, VOID_RATIO, 0.05)])
def test_densest_supported_and_large_gap(n, void_ratio, min_gap):
    box = box_for(n, void_ratio)
    pos = random_packing(n, box, seed=5, min_gap=min_gap)
    assert_valid(pos, box, min_gap)


def test_packing_is_deterministic_per_seed(packings):
    a, b, a_again = packings
    np.testing.assert_array_equal(a, a_again)
    assert np.abs(a - b).mean() > 1.0


def test_packing_is_spread_uniformly(packings, box):
    pos = np.concatenate(packings[:2])
    n = len(pos)
    lo, hi = 0.5, np.asarray(box) - 0.5
    # Standard errors of independent uniform points; excluded volume only
    # makes the real fluctuations smaller, so 4 of them is a loose bound.
    stderr = (hi - lo) / math.sqrt(12.0 * n)
    assert np.all(np.abs(pos.mean(axis=0) - 0.5 * np.asarray(box)) < 4.0 * stderr)
    for axis in range(3):
        lower = np.count_nonzero(pos[:, axis] < 0.5 * box[axis])
        assert abs(lower - n / 2) < 4.0 * math.sqrt(n) / 2
        # A relaxation that crowded particles into the middle or against the
        # walls would show up as a wrong spread.
        assert pos[:, axis].std() == pytest.approx((hi[axis] - lo) / math.sqrt(12.0), rel=0.1)


def test_too_dense_or_impossible_requests_raise():
    with pytest.raises(ValueError, match="packing fraction"):
        random_packing(500, box_for(500, 1.0 / 0.7 - 1.0), seed=0)
    with pytest.raises(ValueError, match="too small"):
        random_packing(1, np.array([0.9, 5.0, 5.0]), seed=0)
    with pytest.raises(ValueError, match="cannot hold"):
        random_packing(2, np.array([1.2, 1.2, 1.5]), seed=0)
    with pytest.raises(ValueError):
        random_packing(-1, np.array([5.0, 5.0, 5.0]), seed=0)
    with pytest.raises(ValueError):
        random_packing(10, np.array([5.0, 5.0]), seed=0)
    with pytest.raises(ValueError):
        random_packing(10, np.array([5.0, 5.0, 5.0]), seed=0, min_gap=-0.1)


def test_trivial_sizes():
    box = np.array([3.0, 4.0, 5.0])
    assert random_packing(0, box, seed=0).shape == (0, 3)
    one = random_packing(1, box, seed=0)
    assert_valid(one, box, 1e-3)


# --- random_directions ---------------------------------------------------------------


def test_random_directions_are_unit_and_isotropic():
    n = 20000
    u = random_directions(n, np.random.default_rng(3))
    assert u.shape == (n, 3) and u.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, rtol=0, atol=1e-12)
    # Each component of a uniform unit vector has variance 1/3.
    assert np.all(np.abs(u.mean(axis=0)) < 4.0 / math.sqrt(3.0 * n))
    # Archimedes: on the uniform sphere every component is uniform on [-1, 1]
    # (normalising a cube-uniform vector, say, would fail this).
    for axis in range(3):
        assert stats.kstest(u[:, axis], "uniform", args=(-1.0, 2.0)).pvalue > 1e-3
    np.testing.assert_array_equal(u, random_directions(n, np.random.default_rng(3)))
    assert random_directions(0, np.random.default_rng(0)).shape == (0, 3)
