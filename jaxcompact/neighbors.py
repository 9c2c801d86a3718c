"""Neighbour lists in a non-periodic box whose walls move, and history remapping.

The lists are jax-md ``NeighborList`` objects in its Dense format, (N, M) partners padded
with N, but built by this module's cell-sorted search (:func:`cell_sorted_build`): jax-md's
own Dense update cost about three times as much at the reference size.  Every ``update``
rebuilds; when to rebuild is our own skin test, so that the tangential history can be
remapped at exactly the moments the slots change.  Cells cover a box larger than the
initial one; centres outside it fall into the edge cells, which keeps every pair within
the cutoff in neighbouring cells.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import math
import sys
import types
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# jax-md scatters int64 cell ids into int32 buffers when x64 is on; the ids are small.
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types",
                        category=FutureWarning)

#: Headroom of the cell grid around the initial box (walls may move outward at low p).
BOX_MARGIN = 0.1
#: A list's width and its candidate runs are rounded up to a multiple of this.  Every new
#: pair of capacities is a new compiled chunk, and the capacities follow each packing (at
#: N = 500 seeds 1-4 gave candidate runs of 15, 14, 12 and 14 and lists 12, 11, 12 and 12
#: wide), so unrounded the runs of one campaign re-traced their chunk run after run: 16
#: runs of 4000 steps at N = 500 compiled 11 times, rounded 6 (whole process 0.91).  At
#: N = 17 657 the longer runs and wider rows cost nothing measurable (build 0.97-0.98, step
#: 0.997-1.04; docs/performance.md).
LIST_QUANTUM = 4


def round_up(count: int, quantum: int) -> int:
    """``count`` rounded up to a multiple of ``quantum``."""
    return -(-int(count) // quantum) * quantum


def jax_md(*names: str):
    """jax-md's submodules ``names``, without running its package ``__init__``.

    That file imports every submodule, and rigid_body evaluates shapes at import time:
    12 s of a 13 s ``jaxcompact run`` start-up outside JAX itself (measured on a loaded
    2-core machine; partition and space alone take 0.1 s).  The package module put in its
    place resolves any other submodule on first attribute access, so later code that
    uses ``jax_md.energy`` and the like in the same process still finds it."""
    if "jax_md" not in sys.modules:
        spec = importlib.util.find_spec("jax_md")
        if spec is None or spec.submodule_search_locations is None:
            raise ImportError("jax-md is not installed (pip install jax-md)")
        package = types.ModuleType("jax_md")
        package.__path__ = list(spec.submodule_search_locations)
        package.__spec__ = spec
        package.__file__ = spec.origin

        def __getattr__(name: str):
            try:
                return importlib.import_module(f"jax_md.{name}")
            except ModuleNotFoundError:
                raise AttributeError(f"module 'jax_md' has no attribute {name!r}") from None

        package.__getattr__ = __getattr__
        sys.modules["jax_md"] = package
    modules = tuple(importlib.import_module(f"jax_md.{name}") for name in names)
    return modules[0] if len(modules) == 1 else modules


def make_neighbor_fns(box_lengths, skin: float, capacity_multiplier: float = 1.25):
    """(allocate, update) pair of Dense lists for spheres of diameter 1 with the given skin;
    one pair per (box, skin, multiplier) in a process, so that the lists of every run of one
    shape have the same static structure and share compiled functions.

    The lists are jax-md ``NeighborList`` objects (every caller reads ``idx``,
    ``did_buffer_overflow`` and ``update`` as jax-md defines them), built by
    :func:`cell_sorted_build` instead of jax-md's Dense update, which cost 100-176 ms
    against 35 ms at N = 17 657: 29 % of a reference-size run's wall time went into its
    rebuilds (docs/performance.md, "The list build")."""
    box = tuple(float(x) for x in np.asarray(box_lengths, dtype=np.float64))
    return _neighbor_fns(box, float(skin), float(capacity_multiplier))


class CellGrid(NamedTuple):
    """Cells at least ``cutoff`` wide over the initial box and BOX_MARGIN around it."""

    origin: tuple
    size: tuple
    shape: tuple  # cells along x, y, z
    cutoff: float

    @classmethod
    def around(cls, box_lengths, cutoff: float) -> CellGrid:
        box = np.asarray(box_lengths, np.float64)
        extent = box * (1.0 + 2.0 * BOX_MARGIN)
        shape = np.maximum(np.floor(extent / cutoff).astype(int), 1)
        return cls(tuple(-BOX_MARGIN * box), tuple(extent / shape), tuple(int(g) for g in shape),
                   float(cutoff))

    def cells(self, positions, xp=jnp):
        """(N, 3) integer cell coordinates; centres outside the grid go to its edge cells,
        which keeps every pair closer than a cell in the same or adjacent cells."""
        origin = xp.asarray(self.origin, positions.dtype)
        size = xp.asarray(self.size, positions.dtype)
        top = xp.asarray([g - 1 for g in self.shape])
        return xp.clip(xp.floor((positions - origin) / size).astype(np.int32), 0, top)

    def run_occupancy(self, positions) -> int:
        """The most centres in three consecutive cells along x (one candidate run)."""
        c = self.cells(np.asarray(positions, np.float64), np)
        gx, gy, gz = self.shape
        counts = np.zeros((gz, gy, gx), int)
        np.add.at(counts, (c[:, 2], c[:, 1], c[:, 0]), 1)
        padded = np.pad(counts, ((0, 0), (0, 0), (1, 1)))
        return int((padded[:, :, :-2] + padded[:, :, 1:-1] + padded[:, :, 2:]).max())


def cell_sorted_build(positions, grid: CellGrid, run_capacity: int, width: int):
    """Dense neighbour list (N, width) of every pair closer than ``grid.cutoff``, padded
    with N; returns ``(idx, occupancy, runs_overflow)``.

    The centres are sorted by cell (x fastest), so the three cells x - 1 .. x + 1 of each
    of the nine (y, z) neighbour columns are one contiguous run of the sorted order: nine
    runs of at most ``run_capacity`` candidates per particle, tested component-first
    (candidates, N) and packed in their order (columns, then cell, then index)."""
    candidates, keep, over = _candidates(positions, grid, run_capacity)
    n = positions.shape[0]
    place = jnp.cumsum(keep, axis=0, dtype=jnp.int32) - 1
    target = jnp.where(keep, place, width)
    rows = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None, :], candidates.shape)
    idx = jnp.full((width, n), n, jnp.int32).at[target, rows].set(candidates, mode="drop")
    return idx.T, jnp.max(place[-1]) + 1, over


def _candidates(positions, grid: CellGrid, run_capacity: int):
    """(candidates (9 run_capacity, N), within the cutoff, some run overflowed)."""
    n = positions.shape[0]
    gx, gy, gz = grid.shape
    c = grid.cells(positions)
    cx, cy, cz = c[:, 0], c[:, 1], c[:, 2]
    cell = (cz * gy + cy) * gx + cx
    order = jnp.argsort(cell, stable=True).astype(jnp.int32)
    start = jnp.searchsorted(cell[order], jnp.arange(gx * gy * gz + 1, dtype=cell.dtype),
                             side="left").astype(jnp.int32)
    x_lo, x_hi = jnp.maximum(cx - 1, 0), jnp.minimum(cx + 1, gx - 1)
    offset = jnp.arange(run_capacity, dtype=jnp.int32)[:, None]
    candidates, valid, over = [], [], jnp.asarray(False)
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            ny, nz = cy + dy, cz + dz
            inside = (ny >= 0) & (ny < gy) & (nz >= 0) & (nz < gz)
            column = (jnp.clip(nz, 0, gz - 1) * gy + jnp.clip(ny, 0, gy - 1)) * gx
            first = start[column + x_lo]
            end = jnp.where(inside, start[column + x_hi + 1], first)
            over = over | jnp.any(end - first > run_capacity)
            at = first[None, :] + offset
            valid.append(at < end[None, :])
            candidates.append(order[jnp.minimum(at, n - 1)])
    candidates = jnp.concatenate(candidates, axis=0)
    valid = jnp.concatenate(valid, axis=0)
    rows = jnp.arange(n, dtype=jnp.int32)[None, :]
    columns = positions.T
    separation = [columns[a][candidates] - columns[a][None, :] for a in range(3)]
    distance_sq = sum(x * x for x in separation)
    keep = valid & (distance_sq < grid.cutoff**2) & (candidates != rows)
    return candidates, keep, over


@functools.lru_cache(maxsize=32)
def _neighbor_fns(box_lengths: tuple, skin: float, capacity_multiplier: float):
    partition = jax_md("partition")
    grid = CellGrid.around(box_lengths, 1.0 + skin)
    error_codes = partition.PartitionErrorCode

    def update_fn(positions, neighbors, **kwargs):
        idx, occupancy, over = cell_sorted_build(positions, grid, neighbors.cell_list_capacity,
                                                 neighbors.max_occupancy)
        error = neighbors.error.update(error_codes.NEIGHBOR_LIST_OVERFLOW,
                                       occupancy > neighbors.max_occupancy)
        error = error.update(error_codes.CELL_LIST_OVERFLOW, over)
        return dataclasses.replace(neighbors, idx=idx.astype(neighbors.idx.dtype),
                                   reference_position=positions, error=error)

    # An allocation's first build, compiled once per shape: run eagerly, its hundred-odd
    # operations would each compile on their own for every new shape.
    first_build = jax.jit(update_fn)

    def allocate(positions, extra_capacity: int = 0, **kwargs):
        """A list sized from ``positions``: its width the fullest row times the multiplier
        (plus ``extra_capacity``), its candidate runs likewise, both rounded up to a
        multiple of LIST_QUANTUM; a caller that finds it overflowed asks again with more
        ``extra_capacity``, which widens both."""
        n = positions.shape[0]
        runs = grid.run_occupancy(positions)
        run_capacity = min(round_up(math.ceil(runs * capacity_multiplier) + 2 + extra_capacity,
                                    LIST_QUANTUM), n)
        occupancy = _occupancy(positions, grid, run_capacity)
        width = min(round_up(int(int(occupancy) * capacity_multiplier + extra_capacity),
                             LIST_QUANTUM), n - 1)
        width = max(width, 1)
        empty = partition.PartitionError(jnp.zeros((), jnp.uint8))
        seed = partition.NeighborList(
            jnp.full((n, width), n, jnp.int32), positions, empty, run_capacity, width,
            partition.NeighborListFormat.Dense, grid.size, None, update_fn)
        return first_build(positions, seed)

    return partition.NeighborListFns(allocate, lambda positions, nbrs, **kw: nbrs.update(
        positions, **kw))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _occupancy(positions, grid: CellGrid, run_capacity: int):
    """Partners of the fullest row (the width a list needs)."""
    return jnp.max(jnp.sum(_candidates(positions, grid, run_capacity)[1], axis=0))


def sharing_cell_lists(fns):
    """jax-md list functions whose allocations all carry the first one's cell-list closure.

    Every jax-md allocation builds a new cell-list closure, equivalent to the others of
    the same functions (same box, cell size and multiplier; the capacity is a field of its
    own).  It is static pytree data, so left alone each allocation would recompile every
    jitted function that takes the list, although the shapes are the same."""
    partition = jax_md("partition")
    first: list = []

    def allocate(positions, extra_capacity: int = 0, **kwargs):
        nbrs = fns.allocate(positions, extra_capacity=extra_capacity, **kwargs)
        if nbrs.cell_list_fn is None:
            return nbrs
        if not first:
            first.append(nbrs.cell_list_fn)
        return nbrs.set(cell_list_fn=first[0])

    return partition.NeighborListFns(allocate, fns.update)


def on_new_list(state, old_idx, fresh, wall_slots):
    """The state moved onto a new neighbour list ``fresh`` (built at its current positions)
    and near-wall list ``wall_slots``: springs follow their partners, and the skin test's
    reference positions and walls restart here.  Every change of list (reallocation, skin
    widening, a member joining a batch) goes through this one function."""
    return state._replace(history=remap_history(old_idx, fresh.idx, state.history),
                          reference_positions=state.positions, wall_slots=wall_slots,
                          reference_walls=state.walls)


def remap_history(old_idx, new_idx, history):
    """Move each spring to the slot its partner occupies in the new list.

    ``history[:, s, i]`` belongs to pair (i, old_idx[i, s]); the result's ``[:, t, i]``
    belongs to (i, new_idx[i, t]) and is zero for a partner that was not in the old list.  Exact
    (no spring is lost while the pair stays within the list's cutoff).
    """
    if history is None:
        return None
    n = old_idx.shape[0]
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    # A partner appears at most once per row, so this sum picks one slot or none.
    return jnp.einsum("ito,doi->dti", match.astype(history.dtype), history)


def empty_history(idx, dtype):
    """Springs (3, M, N) aligned with the slots of the Dense list ``idx`` (N, M)."""
    return jnp.zeros((3, idx.shape[1], idx.shape[0]), dtype)
