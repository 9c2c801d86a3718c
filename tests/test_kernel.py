"""Invariances of the force kernel: rotation, translation, i <-> j exchange."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcompact.contact import ContactParams, Physics, contact_law
from jaxcompact.forces import pair_forces, wall_forces
from jaxcompact.state import Params

PARAMS = Params(*(jnp.asarray(v, jnp.float64)
                  for v in (0.01, 1e-5, 0.25, 1.5, 0.4, 96.0, 0.05, 0.0, 1.0, 0.4, 1.0)))


def all_pairs(n):
    return jnp.asarray(np.array([[j for j in range(n) if j != i] for i in range(n)]))


def cluster(seed=3, n=12):
    """A compressed random cluster: many overlaps, random velocities, spins and springs."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1.6, (n, 3))
    v = rng.normal(0, 0.01, (n, 3))
    w = rng.normal(0, 0.02, (n, 3))
    hist = rng.normal(0, 1e-3, (3, n - 1, n))  # component, slot, particle
    idx = np.asarray(all_pairs(n))
    # springs of the pair (i, j) and (j, i) are opposite, as the dynamics keeps them
    for i in range(n):
        for s, j in enumerate(idx[i]):
            if j < i:
                hist[:, s, i] = -hist[:, list(idx[j]).index(i), j]
    return [jnp.asarray(a) for a in (x, v, w, hist)]


def rotate_history(hist, rot):
    return jnp.einsum("ab,bsi->asi", rot, hist)


def rotation(seed=7):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return jnp.asarray(q * np.sign(np.linalg.det(q)))


def test_forces_rotate_with_the_configuration():
    x, v, w, hist = cluster()
    idx = all_pairs(len(x))
    f, t, h, e = pair_forces(x, v, w, idx, hist, PARAMS, Physics())
    assert float(jnp.abs(f).max()) > 1e-3  # there are real contacts
    rot = rotation()
    fr, tr, hr, er = pair_forces(x @ rot.T, v @ rot.T, w @ rot.T, idx,
                                 rotate_history(hist, rot), PARAMS, Physics())
    assert np.allclose(fr, f @ rot.T, atol=1e-14)
    assert np.allclose(tr, t @ rot.T, atol=1e-14)
    assert np.allclose(hr, rotate_history(h, rot), atol=1e-14)
    assert float(er) == pytest.approx(float(e), rel=1e-12)


def test_forces_are_unchanged_by_translation():
    x, v, w, hist = cluster()
    idx = all_pairs(len(x))
    f, t, h, _ = pair_forces(x, v, w, idx, hist, PARAMS, Physics())
    f2, t2, h2, _ = pair_forces(x + jnp.array([3.25, -1.5, 7.0]), v, w, idx, hist, PARAMS,
                                Physics())
    assert np.allclose(f2, f, atol=1e-14) and np.allclose(t2, t, atol=1e-14)
    assert np.allclose(h2, h, atol=1e-16)


def test_newtons_third_law_holds_exactly_for_swapped_pairs():
    rng = np.random.default_rng(1)
    n = jnp.asarray(rng.normal(size=(3, 50)))
    n = n / jnp.linalg.norm(n, axis=0, keepdims=True)
    gap = jnp.asarray(rng.uniform(-0.05, 0.01, 50))
    v_rel = jnp.asarray(rng.normal(0, 0.05, (3, 50)))
    xi = jnp.asarray(rng.normal(0, 0.01, (3, 50)))
    cp = ContactParams(*(jnp.asarray(a) for a in (0.01, 0.25, 1.5, 0.4, 0.05)))
    flags = dict(friction=True, adhesion=True, damping=True)
    fn, ft, h, e = contact_law(gap, n, v_rel, xi, cp, **flags)
    fn2, ft2, h2, e2 = contact_law(gap, -n, -v_rel, -xi, cp, **flags)
    assert np.array_equal(fn, fn2) and np.array_equal(e, e2)
    assert np.array_equal(ft, -ft2) and np.array_equal(h, -h2)
    # and as assembled from both rows of the list: the pair forces cancel
    x, v, w, hist = cluster()
    f, _, _, _ = pair_forces(x, v, w, all_pairs(len(x)), hist, PARAMS, Physics())
    # rows sum in different orders: cancellation to rounding of the largest force
    assert np.allclose(f.sum(axis=0), 0.0, atol=1e-14 * float(jnp.abs(f).max()))


def test_switched_off_terms_are_absent_not_zeroed():
    x, v, w, hist = cluster()
    idx = all_pairs(len(x))
    physics = Physics(friction=False, adhesion=False, damping=False, wall_friction=False)
    f, t, h, _ = pair_forces(x, v, w, idx, None, PARAMS, physics)
    assert t is None and h is None
    # frictionless, cohesionless, undamped: pure Hooke repulsion along the normals
    sep = x[None, :, :] - x[:, None, :]
    r = np.linalg.norm(np.asarray(sep), axis=-1) + np.eye(len(x))
    overlap = np.clip(1.0 - r, 0, None) * (1 - np.eye(len(x)))
    expected = -(overlap[..., None] * np.asarray(sep) / r[..., None]).sum(axis=1)
    assert np.allclose(f, expected, atol=1e-15)


def test_each_wall_pushes_its_particle_inward_and_is_pushed_outward():
    """A particle pressed on each of the six walls feels the same normal force inward."""
    walls = jnp.array([0.0, 0.0, 0.0, 4.0, 4.0, 4.0])
    depth = 0.01
    x = jnp.array([[0.5 - depth, 2, 2], [2, 0.5 - depth, 2], [2, 2, 0.5 - depth],
                   [3.5 + depth, 2, 2], [2, 3.5 + depth, 2], [2, 2, 3.5 + depth]])
    zeros = jnp.zeros_like(x)
    physics = Physics(friction=False, adhesion=False, wall_adhesion=False, damping=False,
                      wall_friction=False)
    slots = jnp.array([5, 0, 1, 2, 3, 4, 6, 6], jnp.int32)  # any order, padded with N
    f, _, on_walls, _, energy = wall_forces(x, zeros, zeros, walls, jnp.zeros(6), None, slots,
                                            PARAMS, physics)
    expected = depth * np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0],
                                 [0, 0, -1]])
    assert np.allclose(f, expected, atol=1e-15)
    # each wall is pushed outward by the same amount
    assert np.allclose(on_walls, depth * np.array([-1, -1, -1, 1, 1, 1]), atol=1e-15)
    assert float(energy) == pytest.approx(6 * 0.5 * depth**2, rel=1e-10)
