"""One compaction from a Scene: ``Compaction(scene).run()`` integrates it to its stop rules
and returns a :class:`Result` (scalars, time series, profile, final configuration).

A single run is a batch of one: ``Compaction.run`` hands itself to ``batch.Batch``, the host
loop that campaigns use too, so the two cannot drift apart.  The system itself (state,
compiled stepping, reallocation, the result record) is ``system.System``; the imports go
one way, simulation -> batch -> system.
"""

from __future__ import annotations

from collections.abc import Callable

from .batch import Batch
from .system import (
    CACHE_VARIABLE,
    GROWTH,
    MAX_SKIN,
    RESTART_KEYS,
    WALL_LIST_LIMIT,
    Progress,
    Result,
    System,
    TooFast,
    _jax,
    compilation_cache_dir,
    initial_configuration,
    read_initial_state,
    state_group,
    stationary,
)

__all__ = ["CACHE_VARIABLE", "GROWTH", "MAX_SKIN", "RESTART_KEYS", "WALL_LIST_LIMIT",
           "Compaction", "Progress", "Result", "System", "TooFast", "_jax",
           "compilation_cache_dir", "initial_configuration", "read_initial_state",
           "state_group", "stationary"]


class Compaction(System):
    """Compiled pieces for one scene shape; ``run`` integrates it to the stop test."""

    def run(self, progress: Callable[..., None] | None = None) -> Result:
        """Integrate from the current state to the stop rules.  A single run is a batch of
        width 1: ``batch.Batch`` owns the host loop (stop rules, failures, skin, sampling)
        for single runs and campaigns alike, so the two cannot drift apart."""
        results: list[Result] = []

        def shown(running) -> None:
            member = running.members[0]
            if member is not None:
                progress(member.samples[-1])

        Batch([self], 1, results.append, shown if progress is not None else None,
              capacity_multiplier=self.capacity_multiplier).run()
        result = results[0]
        if progress is not None:
            series = result.series
            progress({"step": int(series["step"][-1]), "sim_time": float(series["time"][-1]),
                      "void_ratio": float(series["void_ratio"][-1]),
                      "Z": float(series["Z"][-1]),
                      "kinetic": float(series["kinetic_energy"][-1]),
                      "elastic": float(series["elastic_energy"][-1])}, final=True)
        return result
