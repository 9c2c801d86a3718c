"""jax-md neighbour lists in a non-periodic box whose walls move, and history remapping.

The list is jax-md's Dense format built with ``space.free()`` and ``dr_threshold = 0``
(every ``update`` rebuilds); when to rebuild is our own skin test, so that the tangential
history can be remapped at exactly the moments the slots change.  Cells are allocated on
a box larger than the initial one; jax-md's cell indices wrap, so centres outside that box
are still found (the free-space distance removes the false candidates).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
import types
import warnings

import jax.numpy as jnp
import numpy as np

# jax-md scatters int64 cell ids into int32 buffers when x64 is on; the ids are small.
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types",
                        category=FutureWarning)

#: Headroom of the cell grid around the initial box (walls may move outward at low p).
BOX_MARGIN = 0.1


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
    """jax-md (allocate, update) pair for spheres of diameter 1 with the given skin; one pair
    per (box, skin, multiplier) in a process, so that the lists of every run of one shape
    have the same static structure and share compiled functions."""
    box = tuple(float(x) for x in np.asarray(box_lengths, dtype=np.float64))
    return _neighbor_fns(box, float(skin), float(capacity_multiplier))


@functools.lru_cache(maxsize=32)
def _neighbor_fns(box_lengths: tuple, skin: float, capacity_multiplier: float):
    partition, space = jax_md("partition", "space")

    displacement, _ = space.free()
    box = jnp.asarray(np.asarray(box_lengths, dtype=np.float64) * (1.0 + 2.0 * BOX_MARGIN))
    fns = partition.neighbor_list(
        displacement,
        box,
        r_cutoff=1.0 + skin,
        dr_threshold=0.0,
        capacity_multiplier=capacity_multiplier,
        format=partition.NeighborListFormat.Dense,
    )
    return sharing_cell_lists(fns)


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
