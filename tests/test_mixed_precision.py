"""dtype "mixed": float64 state, positions and overlaps, the pair law in float32."""

import numpy as np

from .conftest import make_compaction, reduced_fc
from .test_two_body import collide


def test_mixed_keeps_a_float64_state_and_float32_springs():
    sim = make_compaction([[5.0, 6.0, 6.0], [6.02, 6.0, 6.0]], np.zeros((2, 3)),
                          [12.0, 12.0, 12.0], friction=0.4, dtype="mixed")
    assert sim.physics.pair_float32
    assert sim.state.positions.dtype == np.float64
    assert sim.state.forces.dtype == np.float64
    assert sim.state.history.dtype == np.float32


def test_mixed_collision_conserves_momentum_and_follows_float64():
    spins = [[0.0, 0.0, 0.02], [0.01, -0.03, 0.0]]
    keys = dict(spins=spins, friction=0.4, **reduced_fc(0.001))
    mixed, (p0, _), (p1, _), touched = collide(0.45, 0.05, dtype="mixed", **keys)
    exact, _, _, _ = collide(0.45, 0.05, dtype="float64", **keys)
    assert touched
    # Each row's force is the exact negative of its partner's in float32 too (the two
    # normals and relative velocities are exact negatives), so momentum stays exact.
    assert np.allclose(p1, p0, atol=1e-14)
    # float32 rounding of forces of order 1e-3 over the 60-step contact: ~1e-9 d.
    for key, tol in (("positions", 1e-7), ("velocities", 1e-6), ("spins", 1e-5)):
        a = np.asarray(getattr(mixed.state, key))
        b = np.asarray(getattr(exact.state, key))
        assert np.max(np.abs(a - b)) < tol * max(1.0, np.max(np.abs(b))), key
    # ... and it is not float64 by accident.
    assert np.max(np.abs(np.asarray(mixed.state.spins) - np.asarray(exact.state.spins))) > 0
