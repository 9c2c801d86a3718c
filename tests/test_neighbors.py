"""Neighbour list, rebuilds and history remapping against an all-pairs reference."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcompact.integrate import (
    compute_forces,
    contact_sublist,
    contact_width,
    make_advance,
    springs_to_list,
    springs_to_sublist,
    step,
)
from jaxcompact.neighbors import LIST_QUANTUM, remap_history

from .conftest import make_compaction, reduced_fc
from .test_energy import lattice_gas

# Adhesive, frictional walls of 5 m: the near-wall list and its springs are under test.
KEYS = dict(friction=0.4, walls="pressure", pressure_mpa=1e-3 * 1e4, wall_mass_ratio=5.0,
            wall_mass_rule="ratio", wall_adhesion=True, wall_friction=0.4,
            **reduced_fc(0.005))


def squeezed_gas(skin, capacity_multiplier=1.25):
    positions, velocities, box = lattice_gas(seed=2, spacing=1.15, speed=0.04)
    return make_compaction(positions, velocities, box, skin=skin,
                           capacity_multiplier=capacity_multiplier, **KEYS)


def all_pairs_reference(sim, steps):
    """The same system integrated with every pair in every row, every particle tested
    against the walls, and no rebuild at all."""
    n = sim.scene.n_particles
    idx = jnp.asarray(np.array([[j for j in range(n) if j != i] for i in range(n)]))
    state = sim.state._replace(history=jnp.zeros((3, n - 1, n)),
                               wall_slots=jnp.arange(n, dtype=jnp.int32))
    state = compute_forces(state, idx, sim.params, sim.physics)

    @jax.jit
    def run(s):
        return jax.lax.fori_loop(0, steps, lambda _, t: step(t, idx, sim.params, sim.physics), s)

    return run(state)


def near_wall_list(sim, spare):
    from jaxcompact.walls import near_wall_slots

    s = sim.state
    _, count = near_wall_slots(s.positions, s.walls, sim.skin, 1)
    slots, _ = near_wall_slots(s.positions, s.walls, sim.skin, int(count) + spare)
    sim.state = s._replace(wall_slots=slots)
    return int(count)


def test_rebuilding_list_matches_all_pairs_reference():
    sim = squeezed_gas(skin=0.1)
    near_wall_list(sim, spare=8)  # small systems test every particle; force the list here
    steps = 3000
    reference = all_pairs_reference(sim, steps)
    sim.advance_steps(steps)
    assert sim.rebuilds > 50  # the small skin forces a rebuild every few dozen steps
    # capacities rounded up (fewer compiled shapes), and the list still every pair's
    nbrs = sim.neighbors
    assert nbrs.idx.shape[1] % LIST_QUANTUM == 0 and nbrs.cell_list_capacity % LIST_QUANTUM == 0
    assert sim.wall_contact_count() > 0
    assert len(sim.pair_contacts()["i"]) > 20
    assert np.allclose(sim.state.positions, reference.positions, rtol=0, atol=1e-10)
    assert np.allclose(sim.state.spins, reference.spins, rtol=0, atol=1e-9)
    assert np.allclose(sim.state.walls, reference.walls, rtol=0, atol=1e-10)
    # the springs themselves: each list slot holds the spring of the same pair as the reference
    idx = np.asarray(sim.neighbors.idx)
    hist = np.asarray(sim.state.history)
    ref_hist = np.asarray(reference.history)
    n = idx.shape[0]
    for i in range(n):
        for s, j in enumerate(idx[i]):
            if j < n:
                ref_slot = j if j < i else j - 1
                assert np.allclose(hist[:, s, i], ref_hist[:, ref_slot, i], atol=1e-10)


def test_overflow_is_recovered_without_changing_the_result():
    tight = squeezed_gas(skin=0.3, capacity_multiplier=1.0)
    ample = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    # near-wall slots with no room to spare vs. every particle
    count = near_wall_list(tight, spare=0)
    ample.state = ample.state._replace(wall_slots=None)
    for sim in (tight, ample):
        sim.advance_steps(4000)
    assert tight.reallocations >= 1 and ample.reallocations == 0
    assert tight.neighbors.idx.shape[1] < ample.neighbors.idx.shape[1]
    slots = tight.state.wall_slots  # grown, or replaced by every particle
    assert slots is None or slots.shape[0] > count
    assert np.allclose(tight.state.positions, ample.state.positions, rtol=0, atol=1e-11)
    assert np.allclose(tight.state.velocities, ample.state.velocities, rtol=0, atol=1e-11)


def test_remap_moves_springs_with_their_partners():
    old_idx = jnp.array([[1, 2, 4], [0, 4, 4], [0, 4, 4], [4, 4, 4]])
    hist = jnp.arange(4 * 3 * 3, dtype=jnp.float64).reshape(4, 3, 3) + 1.0
    hist = jnp.where((old_idx < 4)[..., None], hist, 0.0)
    new_idx = jnp.array([[2, 3, 1, 4], [4, 0, 4, 4], [3, 4, 4, 4], [0, 4, 4, 4]])
    # stored as (component, slot, particle)
    out = np.transpose(np.asarray(remap_history(old_idx, new_idx, hist.transpose(2, 1, 0))),
                       (2, 1, 0))
    assert np.array_equal(out[0, 0], hist[0, 1]) and np.array_equal(out[0, 2], hist[0, 0])
    assert np.all(out[0, 1] == 0)  # new partner 3: a fresh spring
    assert np.array_equal(out[1, 1], hist[1, 0])
    assert np.all(out[2] == 0) and np.all(out[3] == 0)
    assert np.all(out[0, 3] == 0)  # padding never inherits a spring


def test_contact_sublist_holds_the_pairs_within_its_margin_in_list_order():
    rng = np.random.default_rng(5)
    n, m, margin = 60, 9, 0.3
    positions = rng.uniform(0.0, 4.0, (n, 3))
    idx = np.full((n, m), n)
    for i in range(n):
        near = [j for j in np.argsort(np.linalg.norm(positions - positions[i], axis=1))
                if j != i][:rng.integers(0, m + 1)]
        idx[i, :len(near)] = rng.permutation(near)
    gaps = np.linalg.norm(positions[np.minimum(idx, n - 1)] - positions[:, None], axis=2) - 1
    within = (idx < n) & (gaps < margin)
    widest = int(within.sum(1).max())
    history = jnp.asarray(rng.normal(size=(3, m, n)) * within.T[None])
    for width, overflows in ((widest, False), (widest - 1, True)):
        sel, inv, sub, over = contact_sublist(jnp.asarray(positions), jnp.asarray(idx),
                                              margin, width)
        assert bool(over) == overflows
        if overflows:
            continue
        sub = np.asarray(sub)
        for i in range(n):
            expected = idx[i][within[i]]
            assert np.array_equal(sub[i, :len(expected)], expected)
            assert np.all(sub[i, len(expected):] == n)
        springs = springs_to_sublist(history, sel)
        assert np.array_equal(np.asarray(springs_to_list(springs, inv)), np.asarray(history))
        for i in range(n):
            for t in range(width):
                if sub[i, t] < n:
                    s = list(idx[i]).index(sub[i, t])
                    assert np.array_equal(springs[:, t, i], history[:, s, i])


def test_contact_sublist_steps_equal_the_full_lists_and_fall_back_when_it_cannot_serve():
    """The same chunk on the full list, on contact sub-lists, and with a margin so thin
    that every sub-list period falls back to the full list."""
    base = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    width = base.neighbors.idx.shape[1]
    assert contact_width(width) < width  # the sub-list is in use
    steps = jnp.asarray(3000)
    ends = {}
    for margin in (0.0, 0.05, 1e-9):
        advance = make_advance(base.physics, base.skin, margin)
        state, nbrs, info = advance(base.state, base.neighbors, base.params, steps)
        assert not bool(info.overflow) and int(state.step) == 3000
        ends[margin] = (state, info)
    full, sub, thin = (ends[m] for m in (0.0, 0.05, 1e-9))
    assert int(full[1].refreshes) == 0
    assert int(sub[1].refreshes) > 20 and int(sub[1].fallbacks) == 0
    assert int(thin[1].fallbacks) == int(thin[1].refreshes) > 0
    assert int(np.sum(np.asarray(full[0].history[0]) != 0)) > 20  # springs are under test
    for state, _ in (sub, thin):
        assert np.allclose(state.positions, full[0].positions, rtol=0, atol=1e-11)
        assert np.allclose(state.spins, full[0].spins, rtol=0, atol=1e-10)
        assert np.allclose(state.history, full[0].history, rtol=0, atol=1e-11)
        assert np.allclose(state.walls, full[0].walls, rtol=0, atol=1e-11)


def test_periods_whose_widest_row_overflows_the_sublist_step_on_the_wider_one():
    """A sub-list one slot narrower than the widest row within the margin: every period
    steps on the wider sub-list (none on the full list), and the chunk still ends where
    the full list's does."""
    import jaxcompact.integrate as integrate

    base = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    base.advance_steps(1000)
    place = integrate.within_margin(base.state.positions, base.neighbors.idx,
                                    integrate.CONTACT_MARGIN)[1]
    widest = int(jnp.max(place[-1])) + 1
    assert widest + 2 < base.neighbors.idx.shape[1]
    steps = jnp.asarray(1500)
    full = make_advance(base.physics, base.skin, 0.0)(base.state, base.neighbors,
                                                      base.params, steps)[0]
    state, _, info = make_advance(base.physics, base.skin, width=widest - 1,
                                   wider=(widest + 2,))(
        base.state, base.neighbors, base.params, steps)
    assert int(info.refreshes) > 20 and int(info.fallbacks) == 0
    for key in ("positions", "spins", "history", "walls"):
        assert np.allclose(getattr(state, key), getattr(full, key), rtol=0, atol=1e-10), key


def test_sublist_periods_on_tiers_or_not_equal_the_full_lists(monkeypatch):
    """With the tiers' first tier cut to 3 slots, a squeezed gas starts with few enough
    rows beyond 3 partners to step on the tiers and ends with too many, whose periods must
    run on the plain sub-list: the chunk still ends where the full list's does."""
    import jaxcompact.integrate as integrate

    base = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    steps = jnp.asarray(1500)
    full = make_advance(base.physics, base.skin, 0.0)(base.state, base.neighbors,
                                                      base.params, steps)[0]
    monkeypatch.setattr(integrate, "TIER_WIDTH", 3)
    monkeypatch.setattr(integrate, "TIER_MIN_N", 0)
    # Built outside make_advance's cache, so no later test gets these tiers.
    advance = make_advance.__wrapped__(base.physics, base.skin)
    state, nbrs, info = advance(base.state, base.neighbors, base.params, steps)
    crowded = jax.jit(lambda s, idx: jnp.sum(integrate.within_margin(
        s.positions, idx, integrate.CONTACT_MARGIN)[1][-1] + 1 > 3))
    rows = integrate.tier_rows(base.scene.n_particles)
    assert int(crowded(base.state, base.neighbors.idx)) <= rows
    assert int(crowded(state, nbrs.idx)) > rows
    assert int(info.refreshes) > 20 and int(info.fallbacks) == 0
    for key in ("positions", "spins", "history", "walls"):
        assert np.allclose(getattr(state, key), getattr(full, key), rtol=0, atol=1e-10), key


@pytest.mark.parametrize("walls", ["fixed"])
def test_fixed_walls_never_move(walls):
    positions, velocities, box = lattice_gas(seed=4, speed=0.1)
    sim = make_compaction(positions, velocities, box, walls=walls, **reduced_fc(0.002))
    start = np.asarray(sim.state.walls).copy()
    sim.advance_steps(2000)
    assert sim.wall_contact_count() >= 0
    assert np.array_equal(np.asarray(sim.state.walls), start)
    assert np.all(np.asarray(sim.state.wall_velocities) == 0)


def test_jax_md_is_imported_without_its_package_init():
    """Only the submodules we use are loaded (the package's own __init__ imports all of
    them, 12 s of start-up); any other one still resolves on attribute access."""
    code = (
        "import sys\n"
        "from jaxcompact.neighbors import jax_md\n"
        "partition, space = jax_md('partition', 'space')\n"
        "assert 'jax_md.rigid_body' not in sys.modules and 'jax_md.energy' not in sys.modules\n"
        "import jax_md as package\n"
        "assert package.partition is partition\n"
        "assert package.util.__name__ == 'jax_md.util'\n"
        "try:\n"
        "    package.no_such_module\n"
        "except AttributeError:\n"
        "    print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "ok"


def test_lists_allocated_apart_share_their_static_structure():
    """Two allocations at different positions with equal capacities are the same pytree
    structure (so jitted functions taking them compile once), and the functions are shared
    by every run of one box and skin."""
    from jaxcompact.neighbors import make_neighbor_fns

    sim = squeezed_gas(0.2)
    fns = make_neighbor_fns(sim.box0, 0.2)
    assert make_neighbor_fns(np.array(sim.box0), 0.2) is fns
    x = sim.state.positions
    a = fns.allocate(x)
    b = fns.allocate(x + 1e-3)
    assert (a.max_occupancy, a.cell_list_capacity) == (b.max_occupancy, b.cell_list_capacity)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    assert np.array_equal(np.asarray(b.update(x).idx), np.asarray(a.idx))


def _brute_pairs(x, cutoff):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


def test_cell_sorted_build_finds_every_pair_of_a_brute_force_search():
    """Every pair closer than the cutoff, and no other, in each row, for centres inside,
    on the edge of and far outside the cell grid (walls that moved out); the list of a
    row holds each partner once."""
    from jaxcompact.neighbors import make_neighbor_fns

    rng = np.random.default_rng(3)
    box = np.array([6.0, 5.0, 7.0])
    x = rng.uniform(0.0, 1.0, (400, 3)) * box
    x[:10] = rng.uniform(-3.0, 10.0, (10, 3))  # outside the grid's margin
    x[10:14] = x[14:18] + 1e-3  # near-coincident pairs
    skin = 0.3
    fns = make_neighbor_fns(box, skin)
    nbrs = fns.allocate(jnp.asarray(x))
    assert not bool(nbrs.did_buffer_overflow)
    moved = x + rng.normal(0.0, 0.05, x.shape)
    fresh = jax.jit(lambda nb, y: nb.update(y))(nbrs, jnp.asarray(moved))
    for positions, lists in ((x, nbrs), (moved, fresh)):
        d = _brute_pairs(positions, 1.0 + skin)
        idx = np.asarray(lists.idx)
        n = len(positions)
        for i in range(n):
            row = idx[i][idx[i] < n]
            assert len(set(row)) == len(row)
            expected = set(np.nonzero(d[i] < 1.0 + skin - 1e-9)[0])
            assert expected <= set(row)
            assert np.all(d[i, row] < 1.0 + skin + 1e-9)


def test_cell_sorted_build_reports_overflow_of_its_capacities():
    """A list too narrow for a row, or candidate runs too short for a crowded cell, says
    so (the caller reallocates) instead of dropping partners silently."""
    import dataclasses

    from jaxcompact.neighbors import make_neighbor_fns

    rng = np.random.default_rng(4)
    box = np.array([6.0, 6.0, 6.0])
    x = jnp.asarray(rng.uniform(0.0, 1.0, (300, 3)) * box)
    nbrs = make_neighbor_fns(box, 0.2).allocate(x)
    crowded = x.at[:40].set(jnp.asarray(box / 2) + 0.01 * jnp.arange(40.0)[:, None])
    assert bool(nbrs.update(crowded).did_buffer_overflow)
    narrow = dataclasses.replace(nbrs, idx=nbrs.idx[:, :2], max_occupancy=2)
    assert bool(narrow.update(x).did_buffer_overflow)
    assert not bool(nbrs.update(x).did_buffer_overflow)


def chunk_equals_the_plain_sublists(base, monkeypatch, switch: str, patches: dict,
                                    plain=None):
    """1500 steps of ``base`` with the variant on (the integrate settings ``patches``) and
    off (make_advance's ``switch`` False; or ``plain``, such a chunk's (state, info) from
    an earlier call) end within rounding of each other, with every sub-list period served
    by a sub-list.  Returns the variant's ChunkInfo and the plain chunk's (state, info)."""
    import jaxcompact.integrate as integrate

    steps = jnp.asarray(1500)
    if plain is None:
        state, _, info = make_advance.__wrapped__(base.physics, base.skin,
                                                  **{switch: False})(
            base.state, base.neighbors, base.params, steps)
        plain = state, info
    for name, value in patches.items():
        monkeypatch.setattr(integrate, name, value)
    state, _, info = make_advance.__wrapped__(base.physics, base.skin)(
        base.state, base.neighbors, base.params, steps)
    assert int(info.refreshes) > 20 and int(info.fallbacks) == 0
    assert int(state.step) == int(plain[0].step)
    for key in ("positions", "spins", "history", "walls"):
        assert np.allclose(getattr(state, key), getattr(plain[0], key), rtol=0,
                           atol=1e-10), key
    return info, plain


def margin_sublist(base):
    """The state, N, contact sub-list and its springs of ``base`` as a chunk builds them."""
    import jaxcompact.integrate as integrate

    s, n = base.state, base.scene.n_particles
    width = contact_width(base.neighbors.idx.shape[1])
    sel, _, sub, over = contact_sublist(s.positions, base.neighbors.idx,
                                        integrate.CONTACT_MARGIN, width)
    assert not bool(over)
    return s, n, sub, springs_to_sublist(s.history, sel)


def test_tiered_sublist_steps_equal_the_plain_sublists(monkeypatch):
    """Every sub-list period on two tiers (2 main slots, every row allowed further ones)
    against the plain sub-list: the same pairs summed in another order, so the same chunk
    to rounding; and one force evaluation on the tiers, whose second tier holds real
    contacts, equals the plain sub-list's."""
    import jaxcompact.integrate as integrate
    from jaxcompact.forces import TieredList

    base = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    base.advance_steps(1000)
    info, _ = chunk_equals_the_plain_sublists(base, monkeypatch, "use_tiers",
                                              {"TIER_WIDTH": 2, "TIER_ROWS": 1.0,
                                               "TIER_MIN_N": 0})
    assert int(info.paired) == 0  # this gas is below PAIR_MIN_N: the tiers serve
    s, n, sub, springs = margin_sublist(base)
    count = jnp.sum(sub < n, axis=1)
    tiers, split = integrate.split_tiers(sub, springs, count, 2, n)
    assert isinstance(tiers, TieredList) and int(jnp.sum(tiers.rest < n)) > 10
    assert np.array_equal(np.asarray(integrate.join_tiers(split, tiers.rows, n)),
                          np.asarray(springs))
    one = compute_forces(s._replace(history=springs), sub, base.params, base.physics)
    two = compute_forces(s._replace(history=split), tiers, base.params, base.physics)
    assert np.allclose(two.forces, one.forces, rtol=0, atol=1e-13)
    assert np.allclose(two.torques, one.torques, rtol=0, atol=1e-13)
    assert np.allclose(integrate.join_tiers(two.history, tiers.rows, n), one.history,
                       rtol=0, atol=1e-15)
    assert np.isclose(float(two.elastic), float(one.elastic), rtol=1e-13)


def test_paired_sublist_steps_equal_the_plain_sublists(monkeypatch):
    """Every sub-list period on the paired sub-list (each pair evaluated once) against the
    plain sub-list: the same terms summed in the same order, so the same chunk to
    rounding (the law's products may be rounded apart from the sums); and one force
    evaluation on the pairs, mirrored into every slot, equals the plain sub-list's, with
    the pairs in one segment of the law or in two."""
    import jaxcompact.forces as forces
    import jaxcompact.integrate as integrate

    base = squeezed_gas(skin=0.3, capacity_multiplier=3.0)
    base.advance_steps(1000)
    s, n, sub, springs = margin_sublist(base)
    capacity = integrate.pair_capacity(n)
    paired, split, count = integrate.split_pairs(sub, springs, capacity)
    # Real contacts on both sides of the pairs, and room for them all.
    assert int(jnp.sum(paired.mirrored)) == int(count) > 10 and int(count) <= capacity
    assert int(count) * 2 == int(jnp.sum(sub < n))
    assert np.array_equal(np.asarray(integrate.join_pairs(split, paired)),
                          np.asarray(springs))
    one = compute_forces(s._replace(history=springs), sub, base.params, base.physics)
    # The pairs fill the law's first segment, then overflow it into the second.
    for segment in (forces.PAIR_SEGMENT, 0.5 * int(count) / n):
        monkeypatch.setattr(forces, "PAIR_SEGMENT", segment)
        two = compute_forces(s._replace(history=split), paired, base.params, base.physics)
        # The law is compiled in one piece here (its branch) and op by op for the plain
        # list.
        assert np.allclose(two.forces, one.forces, rtol=0, atol=1e-13)
        assert np.allclose(two.torques, one.torques, rtol=0, atol=1e-13)
        assert np.allclose(integrate.join_pairs(two.history, paired), one.history,
                           rtol=0, atol=1e-15)
        assert np.isclose(float(two.elastic), float(one.elastic), rtol=1e-13)
    # A chunk with the pairs overflowing the first segment, against the plain sub-lists.
    info, plain = chunk_equals_the_plain_sublists(base, monkeypatch, "use_pairs",
                                                  {"PAIR_MIN_N": 0})
    # The chunk counts its paired periods: here every one, and none with the pairs off.
    assert int(info.paired) == int(info.refreshes) and int(plain[1].paired) == 0
    # Where the tiers are compiled too (from TIER_MIN_N on), the pairs serve before them;
    # each chunk is held to the same plain one (the tiers equal it to rounding, above).
    monkeypatch.setattr(forces, "PAIR_SEGMENT", 2.5)
    info, _ = chunk_equals_the_plain_sublists(base, monkeypatch, "use_pairs",
                                              {"TIER_MIN_N": 0, "TIER_WIDTH": 2,
                                               "TIER_ROWS": 1.0}, plain)
    assert int(info.paired) == int(info.refreshes)
    # And a period whose pairs overflow the room steps on the tiers instead.
    info, _ = chunk_equals_the_plain_sublists(base, monkeypatch, "use_pairs",
                                              {"PAIR_CAPACITY": 0.5}, plain)
    assert int(info.paired) == 0
