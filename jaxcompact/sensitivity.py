"""Derivatives of a compaction's outcome with respect to the log of material parameters,
through the compiled simulation (forward mode ``jax.jvp`` or reverse mode ``jax.grad``).

The differentiated path is a fixed number of steps K in a ``lax.scan`` (the stop tests
and the host logic stay outside it).  The neighbour list is rebuilt inside the scan with
the same skin test as the production integrator, through ``lax.cond`` (a single system,
so the cond really branches).  Reverse mode checkpoints twice: the scan runs over blocks
of about sqrt(K) steps and each block is recomputed in the backward pass, so memory grows
as sqrt(K) carries instead of K.

Parameters are physical: the derivative with respect to ln sigma_e holds sigma_c, p, the
kinetic pressure and the initial physical positions, velocities and spins fixed.  In
reduced units (k_n = 1) that is f_c = sigma_c/sigma_e, p/sigma_e and initial velocities and
spins scaled as sigma_e^(-1/2), at a fixed number of steps of fixed reduced dt, i.e. exactly
what the finite difference of two ``jaxcompact run``s with ``max_steps = K, stop_ratio = 0``
gives.

Pathwise derivatives of a long compaction are not meaningful (contact switching and
chaos): see docs/sensitivity.md for the measured horizon.  How the final porosity of full
compactions depends on a parameter is :func:`ensemble_slope`'s (paired seeds, finite step),
which ``jaxcompact sensitivity`` runs by default (:func:`ensemble_sensitivity`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.spatial import cKDTree

from . import measure
from .batch import Batch
from .integrate import (
    compute_forces,
    kinetic_energy,
    next_drift_exceeds,
    rebuild,
    rotational_energy,
    step,
)
from .scene import InputError, Scene
from .simulation import Compaction
from .system import stop_reason

#: Parameters one can differentiate by, with the exponents of (sigma_c, p, sigma_e) in the
#: reduced f_c and pressure and of sigma_e in the initial reduced velocities.
PARAMETERS = ("sigma_c", "pressure", "sigma_e")
#: Horizon (steps) beyond which the CLI warns that pathwise derivatives lose meaning;
#: measured in docs/sensitivity.md.
VALIDITY_STEPS = 1000
#: The scene key each parameter scales.
ENSEMBLE_KEYS = {"sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa", "sigma_e": "sigma_e_mpa"}


def _jax():
    jax.config.update("jax_enable_x64", True)
    return jax


@dataclasses.dataclass
class Sensitivity:
    wrt: list[str]
    steps: int
    mode: str
    values: dict[str, float]
    derivatives: dict[str, dict[str, float]]  # observable -> parameter -> d obs / d ln param
    forward_s: float
    derivative_s: float
    compile_s: float
    peak_memory_mb: float
    forward_memory_mb: float
    rebuilds: int

    def to_json(self) -> dict[str, Any]:
        return {
            "wrt": self.wrt,
            "steps": self.steps,
            "mode": self.mode,
            "void_ratio": self.values["void_ratio"],
            "derivative": self.derivatives["void_ratio"],
            "packing_fraction": self.values["packing_fraction"],
            "derivative_packing_fraction": self.derivatives["packing_fraction"],
            "Z": self.values["Z"],
            # Z counts contacts: piecewise constant, so its pathwise derivative is zero
            # wherever it exists (an ensemble estimate is in docs/sensitivity.md).
            "derivative_Z": {p: 0.0 for p in self.wrt},
            "cost_vs_forward": self.derivative_s / self.forward_s,
            "forward_s": self.forward_s,
            "derivative_s": self.derivative_s,
            "compile_s": self.compile_s,
            "peak_memory_mb": self.peak_memory_mb,
            "forward_memory_mb": self.forward_memory_mb,
            "neighbor_rebuilds": self.rebuilds,
        }


def void_ratio_of(state, n: int):
    lengths = state.walls[3:] - state.walls[:3]
    return jnp.prod(lengths) / (n * math.pi / 6.0) - 1.0


class Differentiable:
    """A scene's initial state and the pure map (log-scales of parameters) -> final state
    after exactly ``steps`` steps."""

    def __init__(self, scene: Scene, steps: int, configuration=None,
                 capacity_multiplier: float = 2.0):
        if steps < 1:
            raise InputError("--steps", f"must be >= 1, got {steps}")
        self.jax = _jax()
        self.scene = scene
        self.steps = steps
        self.capacity_multiplier = capacity_multiplier
        self.compaction = Compaction(scene, configuration=configuration,
                                     capacity_multiplier=capacity_multiplier)
        self.block = checkpoint_block(steps)

    def _initial(self, log_scales):
        """State and params with (sigma_c, p, sigma_e) multiplied by exp(log_scales)."""
        c = self.compaction
        state, params = held(c.state, c.neighbors, c.params, c.physics, log_scales)
        state = state._replace(kinetic=kinetic_energy(state, params, c.physics),
                               rotational=rotational_energy(state, c.physics))
        return state, params

    def final(self, log_scales, remat: bool = False, trajectory: bool = False):
        """(final state, overflow, too_fast, rebuilds) after ``steps`` steps; with
        ``trajectory`` also the void ratio after every step, shape (steps,)."""
        c = self.compaction
        state, params = self._initial(log_scales)
        return advance_path(state, c.neighbors, params, c.physics, c.skin, self.steps,
                            remat=remat, trajectory=trajectory, block=self.block)


def held(state, neighbors, params, physics, log_scales):
    """A state and its params with (sigma_c, p, sigma_e) multiplied by exp(log_scales), the
    physical state held: reduced velocities, spins and wall velocities scale as
    sigma_e^(-1/2); the stored forces and the springs' last increments move by their
    change with the parameters.  At log_scales = 0 it is the state itself, so the
    differentiated path is the production run's (evaluating the forces afresh would
    advance the springs a second time)."""
    sc, sp, se = (jnp.exp(x) for x in log_scales)
    moved = params._replace(fc=params.fc * sc / se, pressure=params.pressure * sp / se)
    scaled = state._replace(velocities=state.velocities * se ** -0.5,
                            spins=state.spins * se ** -0.5,
                            wall_velocities=state.wall_velocities * se ** -0.5)
    now = compute_forces(scaled, neighbors.idx, moved, physics)
    then = compute_forces(state, neighbors.idx, params, physics)

    def shifted(a, b, c):
        return None if a is None else a + b - c

    scaled = scaled._replace(
        forces=shifted(state.forces, now.forces, then.forces),
        torques=shifted(state.torques, now.torques, then.torques),
        wall_forces=shifted(state.wall_forces, now.wall_forces, then.wall_forces),
        history=shifted(state.history, now.history, then.history),
        wall_history=shifted(state.wall_history, now.wall_history, then.wall_history))
    return scaled, moved


def checkpoint_block(steps: int) -> int:
    """The reverse mode's block length: about sqrt(steps), and where it costs little
    memory a divisor of ``steps``.  Steps left over after the last whole block are a
    second scan of another length, whose body and backward pass XLA compiles again (at
    N = 24, 150 steps, the derivative's lowering and compilation took 28-33 s with blocks of
    12 and a rest of 6, 20-24 s with blocks of 15).  The memory is the block-boundary
    carries plus one block's: ceil(steps / b) + b."""
    plain = max(1, math.isqrt(steps))
    cost = -(-steps // plain) + plain
    divisors = [d for d in range(1, plain + 1) if steps % d == 0]
    best = min((steps // d + d, -d) for d in divisors + [steps // d for d in divisors])
    return -best[1] if best[0] <= 1.25 * cost else plain


def advance_path(state, neighbors, params, physics, skin: float, steps: int,
                 remat: bool = False, trajectory: bool = False, block: int | None = None):
    """``steps`` steps of the production integrator as a differentiable ``lax.scan``, the
    neighbour list rebuilt inside it with the production skin test.  Returns (final state,
    overflow, too_fast, rebuilds), and with ``trajectory`` the void ratio after every step.
    ``remat`` checkpoints every step and blocks of ``block`` steps (reverse mode)."""

    def one(carry, _):
        s, nbrs, overflow, too_fast, rebuilds = carry
        need = next_drift_exceeds(s, params, physics, 0.5 * skin)

        def fresh(args):
            t, n = args
            t, n, failed = rebuild(t, n, skin)
            return t, n, failed

        s, nbrs, failed = lax.cond(need, fresh, lambda a: (a[0], a[1], jnp.asarray(False)),
                                   (s, nbrs))
        too_fast = too_fast | (need & next_drift_exceeds(s, params, physics, 0.5 * skin))
        s = step(s, nbrs.idx, params, physics)
        out = void_ratio_of(s, s.positions.shape[0]) if trajectory else None
        return (s, nbrs, overflow | failed, too_fast, rebuilds + need.astype(jnp.int32)), out

    body = jax.checkpoint(one) if remat else one

    def run(carry, length):
        return lax.scan(body, carry, None, length=length)[0]

    carry = (state, neighbors, jnp.asarray(False), jnp.asarray(False),
             jnp.asarray(0, jnp.int32))
    if trajectory:
        carry, history = lax.scan(body, carry, None, length=steps)
        s, _, overflow, too_fast, rebuilds = carry
        return s, overflow, too_fast, rebuilds, history
    if not remat:
        carry = run(carry, steps)
    else:
        block = block or checkpoint_block(steps)
        blocks, rest = divmod(steps, block)
        block_fn = jax.checkpoint(lambda cr: run(cr, block))
        carry = lax.scan(lambda cr, _: (block_fn(cr), None), carry, None,
                         length=blocks)[0]
        if rest:
            carry = jax.checkpoint(lambda cr: run(cr, rest))(carry)
    s, _, overflow, too_fast, rebuilds = carry
    return s, overflow, too_fast, rebuilds


def _observables(state, n):
    e = void_ratio_of(state, n)
    return {"void_ratio": e, "packing_fraction": 1.0 / (1.0 + e)}


def _memory_mb(compiled) -> float:
    stats = compiled.memory_analysis()
    if stats is None:
        return float("nan")
    total = (stats.temp_size_in_bytes + stats.argument_size_in_bytes
             + stats.output_size_in_bytes)
    return total / 2**20


def sensitivity(scene: Scene, wrt: list[str], steps: int, mode: str = "forward",
                configuration=None, observable: Callable | None = None) -> Sensitivity:
    """d(observable)/d ln(param) after exactly ``steps`` steps of ``scene``.

    ``observable(state) -> dict of scalars`` replaces the default (void ratio, packing
    fraction); ``configuration`` (reduced units) replaces the scene's packing.
    """
    for name in wrt:
        if name not in PARAMETERS:
            raise InputError("--wrt", f"must be one of {', '.join(PARAMETERS)}, got {name!r}")
    if not wrt:
        raise InputError("--wrt", "name at least one parameter")
    if mode not in ("forward", "reverse"):
        raise InputError("--mode", f'must be "forward" or "reverse", got {mode!r}')
    wrt = list(dict.fromkeys(wrt))
    if "sigma_c" in wrt and scene.sigma_c_mpa == 0:
        raise InputError("--wrt", "sigma_c = 0 has no logarithm (adhesion is switched off)")
    multiplier = 2.0
    while True:
        model = Differentiable(scene, steps, configuration, capacity_multiplier=multiplier)
        out = _run(model, wrt, mode, observable)
        if out is not None:
            return out
        multiplier *= 1.5  # a rebuild overflowed: redo with more room


def _run(model: Differentiable, wrt, mode, observable):
    jax = model.jax
    n = model.scene.n_particles
    index = [PARAMETERS.index(p) for p in wrt]
    observe = observable or (lambda s: _observables(s, n))
    dtype = model.compaction.dtype

    def scales(x):
        full = jnp.zeros(3, dtype)
        return full.at[jnp.asarray(index)].set(x)

    def outcome(x, remat=False):
        s, overflow, too_fast, rebuilds = model.final(scales(x), remat=remat)
        return observe(s), (overflow, too_fast, rebuilds, s)

    x0 = jnp.zeros(len(index), dtype)
    t0 = time.perf_counter()
    forward = jax.jit(lambda x: outcome(x)).lower(x0).compile()
    if mode == "forward":
        derivative = jax.jit(lambda x: jax.jacfwd(lambda y: outcome(y), has_aux=True)(x))
    else:
        derivative = jax.jit(lambda x: jax.jacrev(lambda y: outcome(y, remat=True),
                                                  has_aux=True)(x))
    derivative = derivative.lower(x0).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    values, (overflow, too_fast, rebuilds, final) = forward(x0)
    jax.block_until_ready(values)
    forward_s = time.perf_counter() - t0
    if bool(overflow):
        return None
    if bool(too_fast):
        raise RuntimeError("a particle moved more than skin/2 in one step: raise 'skin' or "
                           "lower 'dt_factor'")
    t0 = time.perf_counter()
    jac, _ = derivative(x0)
    jax.block_until_ready(jac)
    derivative_s = time.perf_counter() - t0

    values = {k: float(v) for k, v in values.items()}
    values["Z"] = _coordination(np.asarray(final.positions, np.float64))
    derivatives = {k: {p: float(np.asarray(v)[i]) for i, p in enumerate(wrt)}
                   for k, v in jac.items()}
    return Sensitivity(list(wrt), model.steps, mode, values, derivatives, forward_s,
                       derivative_s, compile_s, _memory_mb(derivative), _memory_mb(forward),
                       int(rebuilds))


def _coordination(positions: np.ndarray) -> float:
    """Z = 2 N_c / N over every overlapping pair (a k-d tree on the host, once)."""
    pairs = cKDTree(positions).query_pairs(r=1.0, output_type="ndarray")
    return measure.mean_coordination(len(pairs), len(positions))


@dataclasses.dataclass
class EnsembleSlope:
    wrt: str
    h: float
    seeds: list[int]
    slopes: list[float]        # per seed: (e(+h) - e(-h)) / 2h, the same seed on both sides
    mean: float
    stderr: float
    void_ratio: float          # mean over seeds and both sides
    converged: int             # runs (of 2 x seeds) that met their stop rule
    # The same paired differences of the packing fraction and of Z.  Z counts contacts, so
    # its pathwise derivative is zero; the expectation's slope is not.
    slopes_packing_fraction: list[float]
    mean_packing_fraction: float
    stderr_packing_fraction: float
    packing_fraction: float
    slopes_Z: list[float]
    mean_Z: float
    stderr_Z: float
    Z: float
    failed: int                # runs that failed (non-finite energy, crossed walls)
    steps: list[int]           # per run, in the order (seed, +h), (seed, -h), ...
    neighbor_rebuilds: int     # over all runs
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def ensemble_slope(scene: Scene, wrt: str, h: float = 0.1, seeds: int = 8,
                   batch: int = 16,
                   progress: Callable[[Any], None] | None = None) -> EnsembleSlope:
    """d E[e] / d ln(param) of full compactions (to their stop rules): the mean over seeds of
    central differences at a finite step h, each seed run on both sides (common random
    numbers, so the packing-to-packing scatter cancels in each difference).  All 2 x seeds
    runs go through one refilled batch; ``progress(result)`` sees each as it ends.

    Pathwise derivatives of a full compaction are dominated by contact switching and chaos;
    this estimator differentiates the expectation instead, at the resolution h (a slope
    over a factor exp(2h) in the parameter), with a standard error from the seeds.
    """
    if wrt not in PARAMETERS:
        raise InputError("--wrt", f"must be one of {', '.join(PARAMETERS)}, got {wrt!r}")
    if not h > 0:
        raise InputError("h", f"must be > 0, got {h}")
    if seeds < 2:
        raise InputError("seeds", f"needs at least 2 seeds for an error bar, got {seeds}")
    key = ENSEMBLE_KEYS[wrt]
    value = getattr(scene, key)
    if value <= 0:
        raise InputError("--wrt", f"{key} = {value} has no logarithm")
    scenes = []
    for k in range(seeds):
        for sign in (1, -1):
            scenes.append(scene.replace(seed=scene.seed + k,
                                        **{key: value * math.exp(sign * h)}))
    results = {}

    def done(r):
        results[(r.scene.seed, getattr(r.scene, key) > value)] = r
        if progress is not None:
            progress(r)

    t0 = time.perf_counter()
    Batch(scenes, batch, done).run()
    wall_s = time.perf_counter() - t0
    pairs = [(results[(scene.seed + k, True)], results[(scene.seed + k, False)])
             for k in range(seeds)]
    runs = [r for pair in pairs for r in pair]

    def paired(name):
        slopes = [(plus.scalars[name] - minus.scalars[name]) / (2 * h) for plus, minus in pairs]
        arr = np.asarray(slopes, np.float64)
        return ([float(x) for x in slopes], float(arr.mean()),
                float(arr.std(ddof=1) / math.sqrt(len(arr))),
                float(np.mean([r.scalars[name] for r in runs])))

    e_slopes, e_mean, e_err, e = paired("void_ratio")
    phi_slopes, phi_mean, phi_err, phi = paired("packing_fraction")
    z_slopes, z_mean, z_err, z = paired("Z")
    return EnsembleSlope(
        wrt, h, [scene.seed + k for k in range(seeds)], e_slopes, e_mean, e_err, e,
        int(sum(bool(r.scalars["converged"]) for r in runs)),
        phi_slopes, phi_mean, phi_err, phi, z_slopes, z_mean, z_err, z,
        int(sum(r.scalars["status"] == "failed" for r in runs)),
        [int(r.scalars["steps"]) for r in runs],
        int(sum(int(r.scalars["neighbor_rebuilds"]) for r in runs)), wall_s)


@dataclasses.dataclass
class EnsembleSensitivity:
    """The ensemble estimate for several parameters, one :class:`EnsembleSlope` each, as
    ``jaxcompact sensitivity --mode ensemble`` reports it."""
    slopes: list[EnsembleSlope]
    batch: int

    def to_json(self) -> dict[str, Any]:
        """The pathwise mode's keys (those that do not apply are null) with the standard
        errors and the ensemble's own."""
        by = {s.wrt: s for s in self.slopes}
        runs = [n for s in self.slopes for n in s.steps]
        wall = sum(s.wall_s for s in self.slopes)
        return {
            "wrt": list(by),
            # Each run stops on its own rule, so there is no one horizon: the mean length.
            "steps": int(round(float(np.mean(runs)))),
            "mode": "ensemble",
            "void_ratio": float(np.mean([s.void_ratio for s in self.slopes])),
            "derivative": {p: s.mean for p, s in by.items()},
            "stderr": {p: s.stderr for p, s in by.items()},
            "packing_fraction": float(np.mean([s.packing_fraction for s in self.slopes])),
            "derivative_packing_fraction": {p: s.mean_packing_fraction for p, s in by.items()},
            "stderr_packing_fraction": {p: s.stderr_packing_fraction for p, s in by.items()},
            "Z": float(np.mean([s.Z for s in self.slopes])),
            "derivative_Z": {p: s.mean_Z for p, s in by.items()},
            "stderr_Z": {p: s.stderr_Z for p, s in by.items()},
            # In units of one full compaction: the ensemble is its runs.
            "cost_vs_forward": float(len(runs)),
            "forward_s": wall / len(runs),
            "derivative_s": wall,
            "compile_s": None,
            "peak_memory_mb": None,
            "forward_memory_mb": None,
            "neighbor_rebuilds": sum(s.neighbor_rebuilds for s in self.slopes),
            "h": self.slopes[0].h,
            "seeds": self.slopes[0].seeds,
            "batch": self.batch,
            "slopes": {p: s.slopes for p, s in by.items()},
            "runs": len(runs),
            "converged": sum(s.converged for s in self.slopes),
            "failed": sum(s.failed for s in self.slopes),
        }


def ensemble_sensitivity(scene: Scene, wrt: list[str], h: float, seeds: int,
                         batch: int | None = None,
                         progress: Callable[[Any], None] | None = None
                         ) -> EnsembleSensitivity:
    """:func:`ensemble_slope` for each parameter of ``wrt`` in turn (2 x seeds full
    compactions each).  ``batch`` None: width 1 on a CPU backend, where a run alone steps
    faster than a member of a batch, 16 otherwise (a GPU), as a sweep chooses."""
    if batch is None:
        batch = 1 if _jax().default_backend() == "cpu" else 16
    if batch < 1:
        raise InputError("--batch", f"must be >= 1, got {batch}")
    return EnsembleSensitivity([ensemble_slope(scene, p, h, seeds, batch, progress)
                                for p in dict.fromkeys(wrt)], batch)


@dataclasses.dataclass
class WindowedSlope:
    wrt: str
    window: int
    steps: list[int]           # the step at the end of each window
    increments: list[float]    # per window: d e(window's end) / d ln(param), state held
    cumulative: list[float]    # their running sum
    slope: float               # the sum over the whole compaction
    slope_fixed_time: float    # the same with every window at a fixed physical duration
    void_ratio_start: float
    void_ratio: float
    stop_reason: str
    forward_s: float
    derivative_s: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def windowed_slope(scene: Scene, wrt: str = "sigma_e", window: int = 200,
                   progress: Callable[[dict[str, Any]], None] | None = None,
                   configuration=None) -> WindowedSlope:
    """A pathwise estimator for a whole compaction: the run is cut into windows shorter
    than the derivative's horizon; at each window's start the tangent is reset (the state
    held at its physical value: reduced velocities, spins and wall velocities scaled as
    sigma_e^(-1/2), the stored forces moved by their change with the parameter), one jvp
    gives the derivative of the void ratio at the window's end,
    and the sum over windows is the estimate.  The run itself is the production run to its
    stop rule (energy, stationarity or max_steps), in steps of ``window``, from the scene's
    packing or ``configuration`` (reduced units).

    What it leaves out is the dependence of each window's starting state on the parameter
    (that is what makes the full pathwise derivative chaotic); docs/sensitivity.md measures
    whether what is left is the campaign's slope.  Windows are a fixed number of steps;
    ``slope_fixed_time`` is the sum with windows of a fixed physical duration instead (for
    sigma_e, whose change rescales the time step).
    """
    if wrt not in PARAMETERS:
        raise InputError("--wrt", f"must be one of {', '.join(PARAMETERS)}, got {wrt!r}")
    if window < 1:
        raise InputError("window", f"must be >= 1, got {window}")
    if wrt == "sigma_c" and scene.sigma_c_mpa == 0:
        raise InputError("--wrt", "sigma_c = 0 has no logarithm (adhesion is switched off)")
    sim = Compaction(scene, configuration=configuration, capacity_multiplier=2.0)
    n = scene.n_particles
    index = PARAMETERS.index(wrt)
    dtype = sim.dtype
    compiled: dict[float, Callable] = {}

    def make(skin: float):
        physics = sim.physics

        def increment(x, state, neighbors, params):
            scales = jnp.zeros(3, dtype).at[index].set(x)
            scaled, moved = held(state, neighbors, params, physics, scales)
            s, overflow, _, _ = advance_path(scaled, neighbors, moved, physics, skin, window)
            return void_ratio_of(s, n), overflow.astype(dtype)

        def tangent(state, neighbors, params):
            x0 = jnp.zeros((), dtype)
            (_, overflow), (d, _) = jax.jvp(
                lambda x: increment(x, state, neighbors, params), (x0,), (jnp.ones_like(x0),))
            return d, overflow

        return jax.jit(tangent)

    def sample() -> dict[str, Any]:
        walls = np.asarray(sim.state.walls)
        return {"step": int(sim.state.step),
                "void_ratio": measure.void_ratio(walls[3:] - walls[:3], n),
                "Z": measure.mean_coordination(len(sim.pair_contacts()["i"]), n)}

    samples = [sample()]
    steps, increments = [], []
    forward_s = derivative_s = 0.0
    while True:
        # The batch's own stop rules, so that the run ends where a campaign's would.
        met = sim.converged()
        reason = stop_reason(scene, samples, met)
        if reason is not None:
            break
        if met:
            sim.hold_energy_test()  # met, but e still moves: the campaign steps on too
        if sim.skin not in compiled:
            compiled[sim.skin] = make(sim.skin)
        t0 = time.perf_counter()
        d, overflow = compiled[sim.skin](sim.state, sim.neighbors, sim.params)
        d = float(d)
        derivative_s += time.perf_counter() - t0
        if float(overflow):
            sim.reallocate()  # the window's own rebuild overflowed: a wider list, again
            continue
        t0 = time.perf_counter()
        start = int(sim.state.step)
        sim.advance_steps(window)
        forward_s += time.perf_counter() - t0
        if int(sim.state.step) != start + window:
            raise RuntimeError("the run stopped inside a window (its state blew up)")
        steps.append(int(sim.state.step))
        increments.append(d)
        if steps[-1] % scene.series_every < window or steps[-1] >= scene.max_steps:
            samples.append(sample())
            if progress is not None:
                progress(dict(samples[-1], slope=float(np.sum(increments))))
    cumulative = np.cumsum(increments).tolist() if increments else []
    walls = np.asarray(sim.state.walls)
    end = measure.void_ratio(walls[3:] - walls[:3], n)
    slope = float(cumulative[-1]) if cumulative else 0.0
    # A window of W steps lasts W dt, and dt goes as sigma_e^(-1/2): at a fixed physical
    # duration it holds W (1 + h/2) steps, which adds (rate) W / 2 = (its change of e) / 2
    # per window, (e_end - e_start) / 2 over the run (the mean rate over each window).
    fixed_time = slope + (0.5 * (end - samples[0]["void_ratio"]) if wrt == "sigma_e" else 0.0)
    return WindowedSlope(wrt, window, steps, increments, cumulative, slope, fixed_time,
                         samples[0]["void_ratio"], end, reason, forward_s, derivative_s)
