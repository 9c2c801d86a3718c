"""The reference study's scaling analysis (docs/analysis.md): one joint model of the void
ratio e, fitted with optax to all usable runs at once, with a bootstrap over runs for the
confidence intervals, and the collapse exponent gamma of e, Z+ and Z-.

Joint model.  For a run at (sigma_c, p, sigma_e),

    e = e_min + (e_max(p) - e_min) e_r(x),      x = eta (p/sigma_e)^gamma,
    e_max(p) - e_min = Delta_e / (1 + C Delta_e ln(p/p_Delta)),
    e_r = u/(1 + u),   u = 1/s = a x^alpha + b x^beta     (a, b > 0, beta > alpha).

gamma = 1/2 makes x = eta* (the reference's form exactly); gamma = 0 makes x = eta.  The residual is
in e, where the noise lives (it is additive, about 0.01 between seeds): a fit of ln s of
pre-computed e_r would turn that noise into decades near both plateaus.  e_min, Delta_e, C,
the master curve and gamma are fitted together, so no plateau has to be picked by hand and
a run above the plateau (e_r > 1) is an ordinary residual.

Crossover.  With a, b, alpha, beta fixed the curve is fixed; the reference's
s = 1/[A (x/x_m)^alpha + (1/s_m - A)(x/x_m)^beta] is pinned where the two power laws
contribute equally, a x_m^alpha = b x_m^beta, so

    x_m = (a/b)^(1/(beta - alpha)),   A = 1/s_m - A = a x_m^alpha,   s_m = 1/(2A).

x_m is reported as eta_star_m: it is the crossover in the fitted collapse variable x, which
is eta*_m itself when gamma = 1/2.

Z+ and Z- are each fitted as a logistic step in ln x with its own free gamma,

    Z = Z_low + (Z_high - Z_low) / (1 + exp(-k (ln x - ln x_0))),

the one-power-law case of the e model's e_r(x) with free levels: Z+ falls and Z- rises with
cohesion between two levels (the reference study's finding 4, docs/reproduction.md), and
a second power law would add parameters that a coordination number's scatter does not
pin.

Weights.  Where a point (same parameters, different seeds) has replicates, each of its runs
is weighted by 1/var, the variance of its replicates pooled with the campaign's pooled
within-point variance (REPLICATE_PRIOR_DOF degrees of freedom of the pooled value, so two
replicates that agree by chance do not get an infinite weight); runs without replicates get
the pooled variance.  Without any replicates all weights are equal.

Outliers.  After the first fit, the residuals scaled by sqrt(weight) are compared with their
robust scale, 1.4826 times their median absolute deviation; a run beyond OUTLIER_K of those
is flagged "outlier" and the model is fitted once more without it (no second pass).

Uncertainties.  Percentile intervals from a bootstrap over runs: each resample draws the
fitted runs with replacement (as multinomial weights) and is refitted from the optimum; the
outlier set is kept fixed.  All parameters are unconstrained: Delta_e = exp(.), a and b
through their logs, beta = alpha + exp(v) (so the two laws never swap labels between
resamples).  Internally ln x is centred on the mean ln(p/sigma_e) of the fitted runs so that
gamma and the amplitudes are not strongly correlated; reported values are uncentred.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu
from jax.nn import sigmoid

from .scene import RIGID_LIMIT, eta, eta_star, p_crit


def _jax():
    jax.config.update("jax_enable_x64", True)
    return jax


def collapse_variable(sigma_c, pressure, sigma_e, gamma):
    """x = eta (p/sigma_e)^gamma: eta at gamma = 0, eta* at gamma = 1/2."""
    pressure = np.asarray(pressure)
    return eta(np.asarray(sigma_c), pressure) * (pressure / np.asarray(sigma_e)) ** gamma


# --- optimisation ----------------------------------------------------------------------
def _minimise(loss, x0, iterations: int = 400, tol: float = 1e-9):
    """L-BFGS (optax) from x0 until the gradient norm falls below tol or `iterations` are
    spent; jit-friendly.  Most refits start at or near an optimum and stop after a few
    iterations, which is what keeps a 400-resample bootstrap fast.  Returns the best finite
    point met: once an exactly determined fit reaches zero loss, later L-BFGS iterates
    (vanishing gradients in the curvature pairs) can wander off to nonsense (seen on a
    two-plateau e_max fit of a real campaign)."""
    jax = _jax()
    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def body(carry):
        x, state, best_x, best_v = carry
        value, grad = value_and_grad(x, state=state)
        better = jnp.isfinite(value) & (value < best_v)
        best_x, best_v = jnp.where(better, x, best_x), jnp.where(better, value, best_v)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(x, updates), state, best_x, best_v

    def going(carry):
        state = carry[1]
        count, grad = otu.tree_get(state, "count"), otu.tree_get(state, "grad")
        return (count == 0) | ((count < iterations) & (otu.tree_norm(grad) >= tol))

    start = (x0, opt.init(x0), x0, jnp.asarray(jnp.inf, x0.dtype))
    x, _, best_x, best_v = jax.lax.while_loop(going, body, start)
    last = loss(x)
    better = jnp.isfinite(last) & (last < best_v)
    return jnp.where(better, x, best_x), jnp.where(better, last, best_v)


def _each(fit, rows, *shared):
    """fit(*row, *shared) for every row, one after another (lax.map), not vmapped: under
    vmap the line search's while_loop runs until every lane is done, and on some batches
    (seen on 100 bootstrap draws of a real campaign) that point never came, while each fit
    alone ends in milliseconds."""
    return _jax().lax.map(lambda row: fit(*row, *shared), rows)


# --- the models ------------------------------------------------------------------------
# e model parameters: e_min, ln Delta_e, C, ln a', ln b', alpha, v, gamma (a', b' for the
# centred ln x; beta = alpha + exp(v)).  Z model: Z_low, Z_high, k, ln x_0', gamma.
E_NAMES = ("e_min", "log_delta_e", "C", "log_a", "log_b", "alpha", "v", "gamma")
Z_NAMES = ("Z_low", "Z_high", "k", "log_x0", "gamma")


def _log_x(gamma, log_eta, log_ratio):
    return log_eta + gamma * log_ratio


def model_e(params, log_eta, log_ratio, log_p):
    """e of the joint model; log_ratio = ln(p/sigma_e) - centre, log_p = ln(p/p_Delta)."""
    e_min, delta, c = params[0], jnp.exp(params[1]), params[2]
    log_a, log_b, alpha, v, gamma = params[3], params[4], params[5], params[6], params[7]
    lx = _log_x(gamma, log_eta, log_ratio)
    log_u = jnp.logaddexp(log_a + alpha * lx, log_b + (alpha + jnp.exp(v)) * lx)
    return e_min + delta / (1.0 + c * delta * log_p) * sigmoid(log_u)


def model_z(params, log_eta, log_ratio, log_p):
    """Z of the logistic step in ln x (log_p unused: the same call as model_e)."""
    z_low, z_high, k, log_x0, gamma = params[0], params[1], params[2], params[3], params[4]
    lx = _log_x(gamma, log_eta, log_ratio)
    return z_low + (z_high - z_low) * sigmoid(k * (lx - log_x0))


_MODELS = {"e": model_e, "Z": model_z}


@functools.cache
def _fitter(model: str, iterations: int):
    """Jitted: fit every (start, weights) row; parameters where `fixed` is true stay at
    their start value.  One compilation per model and data size."""
    jax = _jax()
    f = _MODELS[model]

    def fit(x0, weights, fixed, scale, log_eta, log_ratio, log_p, y):
        # In units of y's variance (scale), so that one gradient tolerance serves e and Z.
        def loss(p):
            q = jnp.where(fixed, x0, p)
            r = y - f(q, log_eta, log_ratio, log_p)
            return jnp.sum(weights * r**2) / jnp.sum(weights) / scale

        x, value = _minimise(loss, x0, iterations)
        return jnp.where(fixed, x0, x), value * scale

    return jax.jit(lambda x0, weights, *shared: _each(fit, (x0, weights), *shared))


def replicate_weights(keys, y) -> np.ndarray:
    """1/variance per run from the scatter of its replicates (same key), pooled with the
    campaign's within-point variance; equal weights where no point has replicates."""
    y = np.asarray(y, np.float64)
    groups: dict[Any, list[int]] = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    sums = [(len(g) - 1, float(np.var(y[g], ddof=1)) * (len(g) - 1))
            for g in groups.values() if len(g) > 1]
    dof = sum(d for d, _ in sums)
    if dof == 0:
        return np.ones(len(y))
    pooled = sum(s for _, s in sums) / dof
    if pooled <= 0:
        return np.ones(len(y))
    var = np.full(len(y), pooled)
    for g in groups.values():
        if len(g) > 1:
            d = len(g) - 1
            var[g] = (float(np.var(y[g], ddof=1)) * d + REPLICATE_PRIOR_DOF * pooled) / (
                d + REPLICATE_PRIOR_DOF)
    return pooled / var  # relative weights: 1 for a run with the pooled scatter


def robust_outliers(residuals, weights, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(flagged, z): z = residual sqrt(weight) over 1.4826 MAD of those, centred on their
    median; flagged where |z| > k."""
    r = np.asarray(residuals) * np.sqrt(np.asarray(weights))
    centre = np.median(r)
    scale = 1.4826 * np.median(np.abs(r - centre))
    if not scale > 0:
        return np.zeros(len(r), bool), np.zeros(len(r))
    z = (r - centre) / scale
    return np.abs(z) > k, z


# --- derived quantities ----------------------------------------------------------------
MASTER_KEYS = ("A", "alpha", "beta", "eta_star_m", "s_m", "a", "b")


def derived(params) -> dict[str, float]:
    """The master curve's reported quantities from uncentred (ln a, ln b, alpha, v); all NaN
    when the two laws have merged (beta = alpha to rounding): then no crossover exists."""
    log_a, log_b, alpha, v = (float(x) for x in params)
    with np.errstate(all="ignore"):
        beta = alpha + np.exp(v)
        log_x_m = (log_a - log_b) / (beta - alpha)
        big_a = np.exp(log_a + alpha * log_x_m)
        out = dict(zip(MASTER_KEYS, (big_a, alpha, beta, np.exp(log_x_m), 1.0 / (2.0 * big_a),
                                     np.exp(log_a), np.exp(log_b)), strict=True))
    if not all(np.isfinite(x) and x != 0 for k, x in out.items() if k != "alpha"):
        return dict.fromkeys(MASTER_KEYS, math.nan)
    return {k: float(x) for k, x in out.items()}


def _uncentre(p, centre: float, log_p_shift: float = 0.0) -> dict[str, float]:
    """Reported values of an e-model parameter vector (ln x centred on `centre`; Delta_e
    fitted at a reference pressure ln(p_Delta) - log_p_shift, reported at p_Delta)."""
    e_min, log_delta, c, log_a, log_b, alpha, v, gamma = (float(x) for x in p)
    beta = alpha + math.exp(v) if v < 700 else math.inf
    raw = (log_a - alpha * gamma * centre, log_b - beta * gamma * centre, alpha, v)
    delta = math.exp(log_delta)
    with np.errstate(all="ignore"):
        # 1/(e_max - e_min) is linear in ln p with slope C: the same law at p_Delta.
        delta = float(np.float64(delta) / (1.0 + c * delta * log_p_shift))
    out = {"e_min": e_min, "delta_e": delta, "C": c, "gamma": gamma,
           "log_a": raw[0], "log_b": raw[1], "v": v}
    out.update(derived(raw))
    return out


def _uncentre_z(p, centre: float) -> dict[str, float]:
    z_low, z_high, k, log_x0, gamma = (float(x) for x in p)
    # A bootstrap resample that leaves the step's position unbounded drives log x_0 past
    # what a float holds: its x_0 is then inf (an open interval), not an error.
    with np.errstate(over="ignore"):
        x_0 = float(np.exp(np.float64(log_x0 + gamma * centre)))
    return {"Z_low": z_low, "Z_high": z_high, "k": k, "x_0": x_0, "gamma": gamma}


def _percentiles(samples: list[dict[str, float]], keys, level: float):
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    out = {}
    for k in keys:
        v = np.asarray([s[k] for s in samples], np.float64)
        v = v[np.isfinite(v)]
        out[k] = ((float(np.percentile(v, lo)), float(np.percentile(v, hi)))
                  if len(v) else (math.nan, math.nan))
    return out


# --- the fits --------------------------------------------------------------------------
@dataclasses.dataclass
class _Data:
    log_eta: np.ndarray
    log_ratio: np.ndarray     # ln(p/sigma_e) - centre
    log_p: np.ndarray         # ln(p/p_Delta)
    y: np.ndarray
    weights: np.ndarray
    centre: float

    def arrays(self):
        return self.log_eta, self.log_ratio, self.log_p, self.y


_CHUNK = 8       # fits per compiled call: one compilation serves any number of rows
_BUCKET = 64     # points are padded (weight 0) to a multiple of this, for the same reason


def _fit_rows(model, x0, weights, fixed, data: _Data, iterations):
    """Fit each row of (x0, weights); returns (parameters, losses) per row."""
    jnp = _jax().numpy
    rows, n = len(x0), len(data.y)
    pad = -n % _BUCKET
    arrays = [np.concatenate([a, np.full(pad, a[0])]) for a in data.arrays()]
    weights = np.concatenate([weights, np.zeros((rows, pad))], axis=1)
    total = rows + (-rows % _CHUNK)
    x0 = np.concatenate([x0, np.repeat(x0[:1], total - rows, axis=0)])
    weights = np.concatenate([weights, np.repeat(weights[:1], total - rows, axis=0)])
    scale = float(np.var(data.y)) or 1.0
    fitter = _fitter(model, iterations)
    shared = (jnp.asarray(fixed), jnp.asarray(scale, jnp.float64),
              *(jnp.asarray(a, jnp.float64) for a in arrays))
    params, losses = [], []
    for k in range(0, total, _CHUNK):
        p, v = fitter(jnp.asarray(x0[k:k + _CHUNK], jnp.float64),
                      jnp.asarray(weights[k:k + _CHUNK], jnp.float64), *shared)
        params.append(np.asarray(p))
        losses.append(np.asarray(v))
    return np.concatenate(params)[:rows], np.concatenate(losses)[:rows]


def _e_starts(data: _Data, count: int, rng, gamma: float | None) -> np.ndarray:
    """Starts spread over gamma (unless fixed) and the exponents; plateaus from the data."""
    y = data.y
    lo, hi = np.percentile(y, 3), np.percentile(y, 97)
    e_min, delta = lo - 0.02 * (hi - lo), 1.04 * (hi - lo) + 1e-6
    e_r = np.clip((y - e_min) / delta, 0.02, 0.98)
    log_u = np.log(e_r / (1 - e_r))
    gammas = [gamma] if gamma is not None else [0.0, 0.5, 1.0]
    starts = []
    for k in range(count):
        g = gammas[k % len(gammas)]
        lx = _log_x(g, data.log_eta, data.log_ratio)
        slope = max(abs(np.polyfit(lx, log_u, 1)[0]), 0.05)
        alpha = slope * rng.uniform(0.2, 1.0)
        gap = slope * rng.uniform(0.3, 3.0) + 0.1
        centre = rng.uniform(np.percentile(lx, 20), np.percentile(lx, 80))
        order = np.argsort(lx)
        level = np.interp(centre, lx[order], log_u[order])
        log_a = level - math.log(2) - alpha * centre
        log_b = level - math.log(2) - (alpha + gap) * centre
        starts.append([e_min, math.log(delta), 0.0, log_a, log_b, alpha, math.log(gap), g])
    return np.asarray(starts)


def _z_starts(data: _Data) -> np.ndarray:
    y = data.y
    lo, hi = np.percentile(y, 5), np.percentile(y, 95)
    starts = []
    for g in (0.0, 0.5, 1.0):
        lx = _log_x(g, data.log_eta, data.log_ratio)
        for k in (1.0, -1.0):
            starts.append([lo, hi, k, float(np.median(lx)), g])
    return np.asarray(starts)


@dataclasses.dataclass
class _Core:
    """What the two kinds of fit share: the optimum, outliers and bootstrap samples."""
    params: np.ndarray
    loss: float
    residuals: np.ndarray     # y - model, every row given (outliers included)
    outliers: np.ndarray      # bool per row
    z: np.ndarray             # robust z of each row's first-fit residual
    start_spread: float
    boot: np.ndarray          # bootstrap parameter vectors (finite rows)
    weights: np.ndarray


def _fit_core(model, data: _Data, starts: np.ndarray, fixed: np.ndarray, bootstrap: int,
              seed: int, iterations: int, outlier_k: float | None) -> _Core:
    n = len(data.y)
    rng = np.random.default_rng(seed)
    w = np.asarray(data.weights, np.float64)

    def best_of(x0, weights):
        params, losses = _fit_rows(model, x0, np.tile(weights, (len(x0), 1)), fixed, data,
                                   iterations)
        best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
        finite = losses[np.isfinite(losses)]
        # Starts that ended within a whisker of the best are "the same optimum".
        spread = float(np.max(np.abs(finite - losses[best]))) if len(finite) else math.nan
        return params[best], float(losses[best]), spread, params

    optimum, loss, spread, ends = best_of(starts, w)
    f = _MODELS[model]
    predict = lambda p: np.asarray(f(p, *data.arrays()[:3]))  # noqa: E731
    residuals = data.y - predict(optimum)
    outliers, z = np.zeros(n, bool), np.zeros(n)
    if outlier_k is not None:
        outliers, z = robust_outliers(residuals, w, outlier_k)
        if np.any(outliers):
            w = np.where(outliers, 0.0, w)
            # Restart from every start's end point as well as the optimum: leaving a point
            # out can move the best basin.
            optimum, loss, spread, _ = best_of(np.vstack([optimum[None], ends]), w)
            residuals = data.y - predict(optimum)
    kept = w > 0  # resample the runs of the final fit, outliers staying out
    counts = np.zeros((bootstrap, n))
    counts[:, kept] = rng.multinomial(int(np.sum(kept)), np.full(int(np.sum(kept)),
                                                                 1.0 / np.sum(kept)),
                                      size=bootstrap)
    counts *= w
    boot, _ = _fit_rows(model, np.tile(optimum, (bootstrap, 1)), counts, fixed, data,
                        iterations)
    boot = boot[np.all(np.isfinite(boot), axis=1)]
    return _Core(optimum, loss, residuals, outliers, z, spread, boot, w)


@dataclasses.dataclass
class EmaxFit:
    delta_e: float
    C: float
    p_ref_mpa: float
    e_min: float
    loss: float

    def e_max(self, pressure_mpa) -> np.ndarray:
        p = np.asarray(pressure_mpa, np.float64)
        return self.e_min + self.delta_e / (1.0 + self.C * self.delta_e
                                            * np.log(p / self.p_ref_mpa))


@dataclasses.dataclass
class MasterFit:
    """The joint model's optimum: values has e_min, delta_e, C, gamma and the master curve
    (A, alpha, beta, eta_star_m = x_m, s_m, a, b); ci the percentile intervals."""
    params: np.ndarray            # internal (centred) parameter vector at the optimum
    values: dict[str, float]
    ci: dict[str, tuple[float, float]]
    loss: float                   # weighted mean squared residual in e
    r2: float                     # 1 - SS_res / SS_tot in e (weighted)
    residuals: np.ndarray         # e - model, per fitted row (outliers included)
    start_spread: float
    n_points: int                 # runs in the final fit (outliers left out)
    gamma_fixed: bool = False
    samples: list[dict[str, float]] = dataclasses.field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        keys = ("A", "alpha", "beta", "eta_star_m", "s_m")
        out = {k: {"value": self.values[k], "ci_low": self.ci[k][0], "ci_high": self.ci[k][1]}
               for k in keys}
        out.update({"a": self.values["a"], "b": self.values["b"], "r2_e": self.r2,
                    "rms_e": math.sqrt(self.loss), "n_points": self.n_points,
                    "collapse_variable": "x = eta (p/sigma_e)^gamma; eta_star_m is the "
                                         "crossover x_m (eta*_m when gamma = 1/2)"})
        if self.merged:
            law = self.curve()
            out["single_power_law"] = {"exponent": law["alpha"], "amplitude": law["a"]}
        return out

    @property
    def merged(self) -> bool:
        """The two laws merged (beta = alpha to rounding): no crossover exists."""
        return not math.isfinite(self.values["alpha"])

    @property
    def gamma(self) -> float:
        return self.values["gamma"]

    def curve(self) -> dict[str, float]:
        """(a, b, alpha, beta, gamma) of 1/s = a x^alpha + b x^beta, x = eta (p/sigma_e)^gamma,
        to draw or differentiate.  Merged laws give the one law the data support,
        s = 1/(a x^alpha) with b = 0."""
        if not self.merged:
            out = {k: self.values[k] for k in ("a", "b", "alpha", "beta")}
        else:
            alpha = float(self.params[5])
            log_a, log_b = self.values["log_a"], self.values["log_b"]
            out = {"a": math.exp(np.logaddexp(log_a, log_b)), "b": 0.0, "alpha": alpha,
                   "beta": alpha}
        return {**out, "gamma": self.gamma}

    def e_r(self, sigma_c, pressure, sigma_e) -> np.ndarray:
        c = self.curve()
        return master_curve_e_r(c, collapse_variable(sigma_c, pressure, sigma_e, c["gamma"]))


def master_curve_e_r(values: dict[str, float], x_values) -> np.ndarray:
    """e_r of the fitted curve at the collapse variable x: 1 / (1 + s)."""
    x = np.asarray(x_values, np.float64)
    inv_s = values["a"] * x ** values["alpha"] + values["b"] * x ** values["beta"]
    return inv_s / (1.0 + inv_s)


@dataclasses.dataclass
class ZFit:
    """Logistic step of Z+ or Z- in ln x with free gamma."""
    values: dict[str, float]      # Z_low, Z_high, k, x_0, gamma
    ci: dict[str, tuple[float, float]]
    rms: float
    n_points: int
    outliers: list[str]
    #: (smallest, largest) x = eta (p/sigma_e)^gamma of the runs, at the fitted gamma
    x_range: tuple[float, float] = (math.nan, math.nan)

    def not_determined(self) -> str:
        """Why the runs do not pin gamma ("" when they do).  The step's centre x_0 outside
        the runs' x is no step seen in the data: gamma then only trades off with x_0 (a
        smoke campaign fitted gamma = -6.1 with x_0 = 2.8e12).  An interval that does not
        hold its estimate is a ridge of equal fits, not a measurement."""
        x_0, (lo, hi) = self.values["x_0"], self.x_range
        if not (np.isfinite(x_0) and lo <= x_0 <= hi):
            return (f"the step's centre x_0 = {x_0:.3g} lies outside the runs' x range "
                    f"[{lo:.3g}, {hi:.3g}]: the data show no step to collapse")
        g_lo, g_hi = self.ci["gamma"]
        if np.isfinite(g_lo) and np.isfinite(g_hi) and not g_lo <= self.values["gamma"] <= g_hi:
            return "its bootstrap interval excludes the estimate: the runs do not pin it"
        return ""

    def to_json(self) -> dict[str, Any]:
        why = self.not_determined()
        out = {"value": self.values["gamma"], "ci_low": self.ci["gamma"][0],
               "ci_high": self.ci["gamma"][1], "n_points": self.n_points, "rms": self.rms,
               "outliers": self.outliers, "determined": not why}
        if why:
            out["not_determined"] = why
        out["model"] = {k: self.values[k] for k in ("Z_low", "Z_high", "k", "x_0")}
        out["x_range"] = list(self.x_range)
        return out


def _data(sigma_c, pressure, sigma_e, y, weights, p_ref_mpa) -> _Data:
    ratio = np.log(np.asarray(pressure, np.float64) / np.asarray(sigma_e, np.float64))
    centre = float(np.mean(ratio))
    return _Data(np.log(eta(sigma_c, pressure)), ratio - centre,
                 np.log(np.asarray(pressure, np.float64) / p_ref_mpa),
                 np.asarray(y, np.float64), np.asarray(weights, np.float64), centre)


def fit_joint(sigma_c, pressure, sigma_e, void_ratio, weights=None, p_ref_mpa: float = 0.01,
              gamma: float | None = None, starts: int = 12, bootstrap: int = 400,
              level: float = 0.9, seed: int = 0, iterations: int = 400,
              outlier_k: float | None = None) -> tuple[MasterFit, np.ndarray, np.ndarray]:
    """The joint model of e fitted to the given runs.  gamma=None fits the collapse
    exponent; a number fixes it (0.5: the reference's eta* form).  C is fixed to 0 when the runs
    span one pressure (then it is not identifiable).  Returns (fit, outlier flags, robust
    z of the residuals), the last two per run given."""
    n = len(np.asarray(void_ratio))
    if n < 12:
        raise ValueError(f"the joint model has 8 parameters; {n} runs are too few")
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    # Fitted at the runs' geometric-mean pressure and reported at p_ref_mpa, so the fit
    # itself (starts, path, optimum) cannot depend on the choice of p_Delta.
    p_fit = float(np.exp(np.mean(np.log(np.asarray(pressure, np.float64)))))
    shift = math.log(p_ref_mpa / p_fit)
    data = _data(sigma_c, pressure, sigma_e, void_ratio, w, p_fit)
    c_free = len(np.unique(np.round(np.asarray(pressure, np.float64), 12))) > 1
    fixed = np.zeros(len(E_NAMES), bool)
    fixed[E_NAMES.index("C")] = not c_free
    fixed[E_NAMES.index("gamma")] = gamma is not None
    rng = np.random.default_rng(seed)
    core = _fit_core("e", data, _e_starts(data, starts, rng, gamma), fixed,
                     bootstrap, seed, iterations, outlier_k)
    values = _uncentre(core.params, data.centre, shift)
    samples = [_uncentre(p, data.centre, shift) for p in core.boot]
    keys = ("e_min", "delta_e", "C", "gamma") + MASTER_KEYS
    ci = _percentiles(samples, keys, level)
    kept = core.weights > 0
    wk, yk = core.weights[kept], data.y[kept]
    mean = np.sum(wk * yk) / np.sum(wk)
    ss_tot = float(np.sum(wk * (yk - mean) ** 2))
    r2 = 1 - float(np.sum(wk * core.residuals[kept] ** 2)) / ss_tot if ss_tot > 0 else math.nan
    fit = MasterFit(core.params, values, ci, core.loss, r2, core.residuals, core.start_spread,
                    int(np.sum(kept)), gamma is not None, samples)
    return fit, core.outliers, core.z


def fit_z_collapse(sigma_c, pressure, sigma_e, z_values, weights=None, bootstrap: int = 400,
                   level: float = 0.9, seed: int = 0, iterations: int = 400,
                   outlier_k: float | None = None, run_ids=None) -> ZFit:
    """The logistic step of Z+ or Z- in ln x, x = eta (p/sigma_e)^gamma, gamma free."""
    n = len(np.asarray(z_values))
    if n < 8:
        raise ValueError(f"the Z model has 5 parameters; {n} runs are too few")
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    data = _data(sigma_c, pressure, sigma_e, z_values, w, 1.0)
    core = _fit_core("Z", data, _z_starts(data), np.zeros(len(Z_NAMES), bool), bootstrap,
                     seed, iterations, outlier_k)
    samples = [_uncentre_z(p, data.centre) for p in core.boot]
    ids = np.arange(n) if run_ids is None else np.asarray(run_ids)
    values = _uncentre_z(core.params, data.centre)
    x = collapse_variable(sigma_c, pressure, sigma_e, values["gamma"])
    return ZFit(values, _percentiles(samples, ("gamma", "Z_low", "Z_high", "k", "x_0"), level),
                math.sqrt(core.loss), int(np.sum(core.weights > 0)),
                [str(r) for r in ids[core.outliers]],
                (float(np.min(x)), float(np.max(x))))


# --- campaign analysis -----------------------------------------------------------------
DEFORMABLE_RATIO = RIGID_LIMIT  # sigma_c/sigma_e above this leaves the rigid-particle model
OUTLIER_K = 4.0                # robust standard deviations beyond which a run is an outlier
REPLICATE_PRIOR_DOF = 2.0      # degrees of freedom given to the pooled replicate variance
PLATEAU_E_R = 0.1              # runs with fitted e_r below this (above 1 - this) pin a plateau
COLLAPSE_NEIGHBOURS = 6
MEASURES = ("box", "bulk")
_FAMILY_KEYS = {"alpha_n": "damping", "wall_mass_ratio": "wall_mass",
                "initial_void_ratio": "initial_void"}
_PARAM_KEYS = {"sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa", "sigma_e": "sigma_e_mpa",
               "alpha_n": "alpha_n", "wall_mass_ratio": "wall_mass_ratio",
               "initial_void_ratio": "initial_void_ratio", "n_particles": "n_particles"}
_MEASURED = ("void_ratio", "packing_fraction", "Z", "Z_plus", "Z_minus", "beta_plus",
             "beta_minus")
_BULK_EXTRA = ("bulk_width", "bulk_n_particles")


def collapse_metric(x, y, neighbours: int = COLLAPSE_NEIGHBOURS) -> dict[str, float]:
    """How tightly y collapses on one curve of x: each point is predicted by a straight line
    through its `neighbours` nearest points in ln x (itself left out); the metric is the rms
    prediction error over the standard deviation of y.  0 is a perfect collapse; about 1 or
    more means x explains nothing of y's spread.  Non-finite points are left out."""
    x = np.log(np.asarray(x, np.float64))
    y = np.asarray(y, np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = len(x)
    k = min(neighbours, n - 1)
    if n < 4 or np.std(y) == 0:
        return {"value": math.nan, "n": int(n), "neighbours": int(k)}
    errors = []
    for i in range(n):
        others = np.delete(np.arange(n), i)
        near = others[np.argsort(np.abs(x[others] - x[i]), kind="stable")[:k]]
        if np.ptp(x[near]) > 0:
            slope, intercept = np.polyfit(x[near], y[near], 1)
            errors.append(y[i] - (slope * x[i] + intercept))
        else:
            errors.append(y[i] - y[near].mean())
    value = float(np.sqrt(np.mean(np.square(errors))) / np.std(y))
    return {"value": value, "n": int(n), "neighbours": int(k)}


def _reference_values(values) -> float:
    rounded = np.round(np.asarray(values, np.float64), 6)
    uniq, counts = np.unique(rounded, return_counts=True)
    return float(uniq[np.argmax(counts)])


def campaign_table(runs: dict, measure: str = "box") -> dict[str, np.ndarray]:
    """One row per run: parameters, final scalars, eta, eta*, p_crit and the family.

    measure "box" reads the whole-box scalars (void_ratio, Z, ...); "bulk" reads those of
    the box's interior, stored as the same names with a "bulk_" prefix (and bulk_width, the
    wall distance in diameters, and bulk_n_particles).  A finished run without one of them
    is a ValueError naming the attribute."""
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {', '.join(MEASURES)}, got {measure!r}")
    ids = sorted(runs)
    attrs = [runs[r]["attrs"] for r in ids]
    prefix = "bulk_" if measure == "bulk" else ""
    if measure == "bulk":
        done = [a for a in attrs if str(a.get("status", "")) == "done"]
        for key in [prefix + k for k in _MEASURED] + list(_BULK_EXTRA):
            lacking = sum(key not in a for a in done)
            if lacking:
                raise ValueError(f"--measure bulk needs the run attribute {key!r}, which "
                                 f"{lacking} of {len(done)} finished runs lack (the "
                                 "campaign was written without bulk measurements)")
    table: dict[str, np.ndarray] = {"run_id": np.asarray(ids, dtype=object)}
    keys = {**_PARAM_KEYS, **{k: prefix + k for k in _MEASURED}}
    if measure == "bulk":
        keys.update({k: k for k in _BULK_EXTRA})
    for name, key in keys.items():
        table[name] = np.asarray([float(a.get(key, math.nan)) for a in attrs], np.float64)
    table["converged"] = np.asarray([bool(a.get("converged", False)) for a in attrs])
    table["status"] = np.asarray([str(a.get("status", "")) for a in attrs], dtype=object)
    table["eta"] = eta(table["sigma_c"], table["pressure"])
    table["eta_star"] = eta_star(table["sigma_c"], table["pressure"], table["sigma_e"])
    table["p_crit"] = p_crit(table["sigma_c"], table["sigma_e"])
    family = np.full(len(ids), "main", dtype=object)
    if ids:
        differs = {key: ~np.isclose(table[key], _reference_values(table[key]), rtol=1e-6)
                   for key in _FAMILY_KEYS}
        count = sum(d.astype(int) for d in differs.values())
        for key, name in _FAMILY_KEYS.items():
            family[differs[key] & (count == 1)] = name
        family[count > 1] = "other"
    table["family"] = family
    return table


@dataclasses.dataclass
class Analysis:
    table: dict[str, np.ndarray]
    e_min: dict[str, float] | None
    e_max_points: dict[str, np.ndarray] | None
    e_max_fit: EmaxFit | None
    e_max_ci: dict[str, tuple[float, float]]
    master: MasterFit | None
    collapse: dict[str, dict[str, float]]
    notes: list[str]
    settings: dict[str, Any]
    z_fits: dict[str, ZFit | None] = dataclasses.field(default_factory=dict)
    outliers: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    #: "e_min" and/or "e_max" -> why the fit left it outside its physical range: such a
    #: value is not determined by the data, and e_r, phi_r and s (relative to it) are left
    #: undefined.
    undetermined: dict[str, str] = dataclasses.field(default_factory=dict)

    def flag_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for entry in self.table["flags"]:
            for reason in filter(None, entry.split(",")):
                counts[reason] = counts.get(reason, 0) + 1
        return counts

    def to_json(self) -> dict[str, Any]:
        t = self.table
        law = None
        if self.e_max_fit is not None:
            law = {k: {"value": getattr(self.e_max_fit, k), "ci_low": self.e_max_ci[k][0],
                       "ci_high": self.e_max_ci[k][1]} for k in ("delta_e", "C")}
            law["p_ref_mpa"] = self.e_max_fit.p_ref_mpa
            law["determined"] = "e_max" not in self.undetermined
            if not law["determined"]:
                law["not_determined"] = self.undetermined["e_max"]
            law["points"] = {k: [float(v) for v in vals]
                             for k, vals in self.e_max_points.items()}
        gamma = None
        if self.master is not None:
            m = self.master
            gamma = {"value": m.gamma, "ci_low": m.ci["gamma"][0], "ci_high": m.ci["gamma"][1],
                     "fixed": m.gamma_fixed}
        out = {"n_runs": len(t["run_id"]), "n_used": int(np.sum(t["used"])),
               "flag_counts": self.flag_counts(), "settings": self.settings,
               "collapse_exponent": gamma}
        for key in ("Z_plus", "Z_minus"):
            z = self.z_fits.get(key)
            out[f"collapse_exponent_{key}"] = None if z is None else z.to_json()
        e_min = self.e_min
        if e_min is not None:
            e_min = {**e_min, "determined": "e_min" not in self.undetermined}
            if not e_min["determined"]:
                # The fitted number is kept apart, so that no one reads it as a void ratio.
                e_min.update({"fitted": e_min["value"], "value": None,
                              "not_determined": self.undetermined["e_min"]})
        out.update({"e_min": e_min, "e_max_law": law,
                    "master_curve": None if self.master is None else self.master.to_json(),
                    "outliers": self.outliers, "outlier_rule": OUTLIER_RULE,
                    "collapse": self.collapse, "notes": self.notes})
        return out


OUTLIER_RULE = (f"|residual| sqrt(weight) beyond {OUTLIER_K:g} x 1.4826 MAD of those (about "
                f"{OUTLIER_K:g} robust standard deviations) after the first fit; the model is "
                "refitted once without them")


def _point_keys(t, rows) -> list[tuple]:
    """Replicates share every parameter but the seed."""
    cols = ("sigma_c", "pressure", "sigma_e", "alpha_n", "wall_mass_ratio",
            "initial_void_ratio", "n_particles")
    return [tuple(float(f"{t[c][i]:.6g}") for c in cols) for i in np.flatnonzero(rows)]


def analyse(runs: dict, p_ref_mpa: float = 0.01, include_unconverged: bool = False,
            bootstrap: int = 400, level: float = 0.9, seed: int = 0, measure: str = "box",
            gamma: float | None = None) -> Analysis:
    """The reference study's scaling analysis of a campaign (runs as from store.read_runs;
    docs/analysis.md).

    Flagging (a flagged run is kept in the table and the figures, and left out of the
    fits; `flags` says why):
      failed         the run ended with status "failed";
      not_converged  it hit max_steps before its stop rule (unless include_unconverged);
      deformable     sigma_c/sigma_e > 0.05: overlaps beyond 5 % of d, outside the
                     rigid-particle scaling (docs/analysis.md);
      outlier        its residual from the joint model of e is an outlier by OUTLIER_RULE.
    Only the main family (runs at the campaign's reference alpha_n, m_w/m and e_i) enters
    the joint model and the Z collapse exponents; the others enter their own collapses.
    gamma fixes the collapse exponent of e (None: fitted).
    """
    t = campaign_table(runs, measure)
    n = len(t["run_id"])
    notes: list[str] = []
    flags = [[] for _ in range(n)]
    for i in range(n):
        if t["status"][i] != "done":
            flags[i].append("failed")
        elif not t["converged"][i] and not include_unconverged:
            flags[i].append("not_converged")
        if t["sigma_c"][i] / t["sigma_e"][i] > DEFORMABLE_RATIO:
            flags[i].append("deformable")
    base = np.asarray([not f for f in flags]) & (t["family"] == "main")
    rows = base & np.isfinite(t["void_ratio"])
    idx = np.flatnonzero(rows)
    master, outliers, e_min, points, law, law_ci = None, [], None, None, None, {}
    undetermined: dict[str, str] = {}
    for key in ("e_r", "s", "phi_r", "x", "e_fit", "residual_z"):
        t[key] = np.full(n, math.nan)
    if len(idx) >= 12:
        w = replicate_weights(_point_keys(t, rows), t["void_ratio"][rows])
        master, out, z = fit_joint(t["sigma_c"][rows], t["pressure"][rows], t["sigma_e"][rows],
                                   t["void_ratio"][rows], w, p_ref_mpa, gamma,
                                   bootstrap=bootstrap, level=level, seed=seed,
                                   outlier_k=OUTLIER_K)
        t["residual_z"][idx] = z
        for i, zi, r in zip(idx[out], z[out], master.residuals[out], strict=True):
            flags[i].append("outlier")
            outliers.append({"run_id": str(t["run_id"][i]), "z": float(zi),
                             "residual_e": float(r)})
        v = master.values
        law = EmaxFit(v["delta_e"], v["C"], p_ref_mpa, v["e_min"], master.loss)
        law_ci = {k: master.ci[k] for k in ("delta_e", "C")}
        if master.merged:
            notes.append("master curve: the two power laws merged (one law fits these "
                         "data), so the crossover is undefined")
        # A percentile interval need not hold the estimate: when every resample lands on
        # one side, these runs do not pin the parameter (a ridge of equal fits), and the
        # interval alone would read as a confident shift.
        astray = [k for k, (lo, hi) in master.ci.items()
                  if np.isfinite(lo) and np.isfinite(hi) and not lo <= v[k] <= hi]
        if astray:
            notes.append(f"bootstrap: the interval of {', '.join(astray)} excludes the "
                         "estimate; these runs do not determine it")
        if gamma is None and len(np.unique(t["sigma_e"][rows])) < 2:
            notes.append("collapse exponent: the runs span one sigma_e, so gamma only trades "
                         "off with the amplitudes")
    else:
        notes.append(f"joint model: {len(idx)} usable main-family runs; 12 or more are needed")
    if law is not None:
        ci = tuple(master.ci["e_min"])
        undetermined = unphysical_plateaus(law, t["pressure"][rows],
                                           t["initial_void_ratio"][rows],
                                           ci if np.all(np.isfinite(ci)) else None)
        kept = rows & ~np.isin(np.arange(n), idx[out])
        pinned = int(np.sum(kept & (master.e_r(t["sigma_c"], t["pressure"], t["sigma_e"])
                                    < PLATEAU_E_R)))
        if "e_min" not in undetermined and pinned == 0:
            # A value inside its range that no run comes near is the model's extrapolation.
            undetermined["e_min"] = (f"no run lies near the dense plateau (fitted e_r < "
                                     f"{PLATEAU_E_R:g}): the value is the model's "
                                     "extrapolation")
        for name, why in undetermined.items():
            notes.append(f"{name}: not determined by the data ({why}); e_r, phi_r and s, "
                         "which are relative to it, are left undefined")
        e_max = law.e_max(t["pressure"])
        t["x"] = collapse_variable(t["sigma_c"], t["pressure"], t["sigma_e"], master.gamma)
        t["e_fit"] = law.e_min + (e_max - law.e_min) * master.e_r(
            t["sigma_c"], t["pressure"], t["sigma_e"])
    if law is not None and not undetermined:
        t["e_r"] = (t["void_ratio"] - law.e_min) / (e_max - law.e_min)
        phi_lo, phi_hi = 1.0 / (1.0 + e_max), 1.0 / (1.0 + law.e_min)
        t["phi_r"] = (t["packing_fraction"] - phi_lo) / (phi_hi - phi_lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            t["s"] = np.where((t["e_r"] > 0) & (t["e_r"] < 1), (1 - t["e_r"]) / t["e_r"],
                              math.nan)
    if law is not None:
        e_min, points = _plateau_summaries(t, rows & ~np.isin(np.arange(n), idx[out]), master,
                                           law, level)
    t["flags"] = np.asarray([",".join(f) for f in flags], dtype=object)
    t["used"] = np.asarray([not f for f in flags])
    z_fits = _z_fits(t, bootstrap, level, seed, notes)
    settings = {"p_ref_mpa": p_ref_mpa, "include_unconverged": include_unconverged,
                "measure": measure, "gamma_fixed": gamma,
                "deformable_ratio": DEFORMABLE_RATIO, "outlier_k": OUTLIER_K,
                "replicate_prior_dof": REPLICATE_PRIOR_DOF, "plateau_e_r": PLATEAU_E_R,
                "collapse_neighbours": COLLAPSE_NEIGHBOURS, "level": level,
                "bootstrap": bootstrap}
    return Analysis(t, e_min, points, law, law_ci, master, _collapses(t, notes), notes,
                    settings, z_fits, outliers, undetermined)


def unphysical_plateaus(law: EmaxFit, pressures, initial_void_ratios,
                        e_min_ci: tuple[float, float] | None = None) -> dict[str, str]:
    """Which plateaus of the fitted law lie outside their physical range, and why.

    A void ratio is positive, and the loosest state cannot lie below the densest: e_min
    must lie in (0, e_max(p)) at every fitted pressure, and e_max(p) in (max(e_min, 0),
    e_i] (the compaction starts at the initial void ratio e_i, the largest of the runs').
    A fit that puts either outside does so because the runs do not reach that plateau
    (e.g. no run dense enough to pin e_min): the value is then not determined by the
    data, only extrapolated by the model's form.  So is an e_min whose bootstrap interval
    ``e_min_ci`` reaches outside (0, e_max): the runs allow an unphysical value.  A
    non-finite interval bound (too few resamples) is not held against it."""
    e_max = law.e_max(np.unique(np.asarray(pressures, np.float64)))
    top = float(np.nanmax(initial_void_ratios)) if np.size(initial_void_ratios) else math.inf
    out = {}
    lowest = float(np.min(e_max)) if np.all(np.isfinite(e_max)) else math.nan
    if not (law.e_min > 0 and law.e_min < lowest):
        out["e_min"] = (f"the fit puts it at {law.e_min:.4g}, outside (0, e_max) = (0, "
                        f"{lowest:.4g}): no run is dense enough to pin it")
    elif e_min_ci is not None and not (e_min_ci[0] > 0 and e_min_ci[1] < lowest):
        out["e_min"] = (f"its interval [{e_min_ci[0]:.4g}, {e_min_ci[1]:.4g}] reaches "
                        f"outside (0, e_max) = (0, {lowest:.4g}): the runs allow an "
                        "unphysical value")
    if not (np.all(np.isfinite(e_max)) and np.all(e_max > max(law.e_min, 0.0))
            and np.all(e_max <= top)):
        out["e_max"] = (f"the fit puts e_max(p) at {np.min(e_max):.4g} to "
                        f"{np.max(e_max):.4g} over the fitted pressures, outside "
                        f"(max(e_min, 0), e_i = {top:.4g}]")
    return out


def _plateau_summaries(t, rows, master: MasterFit, law: EmaxFit, level: float):
    """e_min with its interval and the runs that pin it (fitted e_r < PLATEAU_E_R); e_max(p)
    at each pressure with its interval and the count of runs near it."""
    e_r_fit = master.e_r(t["sigma_c"], t["pressure"], t["sigma_e"])
    samples = master.samples
    low = rows & (e_r_fit < PLATEAU_E_R)
    boot = np.asarray([s["e_min"] for s in samples])
    e_min = {"value": law.e_min, "error": float(np.std(boot, ddof=1)) if len(boot) > 1
             else math.nan, "ci_low": master.ci["e_min"][0], "ci_high": master.ci["e_min"][1],
             "n": int(np.sum(low)),
             "eta_star_max": float(np.max(t["eta_star"][low])) if np.any(low) else math.nan,
             "spread": float(np.ptp(t["void_ratio"][low])) if np.any(low) else math.nan}
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    cols: dict[str, list[float]] = {k: [] for k in ("pressure", "e_max", "ci_low", "ci_high",
                                                    "n")}
    for p in np.unique(t["pressure"][rows]):
        draws = [EmaxFit(s["delta_e"], s["C"], law.p_ref_mpa, s["e_min"], 0.0).e_max(p)
                 for s in samples]
        draws = np.asarray(draws, np.float64)
        draws = draws[np.isfinite(draws)]
        near = rows & (t["pressure"] == p) & (e_r_fit > 1 - PLATEAU_E_R)
        for key, value in (("pressure", p), ("e_max", float(law.e_max(p))),
                           ("ci_low", np.percentile(draws, lo) if len(draws) else math.nan),
                           ("ci_high", np.percentile(draws, hi) if len(draws) else math.nan),
                           ("n", int(np.sum(near)))):
            cols[key].append(float(value))
    return e_min, {k: np.asarray(v, np.float64) for k, v in cols.items()}


def _z_fits(t, bootstrap: int, level: float, seed: int, notes: list[str]):
    out: dict[str, ZFit | None] = {}
    for key in ("Z_plus", "Z_minus"):
        rows = t["used"] & (t["family"] == "main") & np.isfinite(t[key])
        out[key] = None
        if np.sum(rows) < 12:
            notes.append(f"collapse exponent of {key}: {int(np.sum(rows))} usable runs; 12 or "
                         "more are needed")
            continue
        w = replicate_weights(_point_keys(t, rows), t[key][rows])
        out[key] = fit_z_collapse(t["sigma_c"][rows], t["pressure"][rows], t["sigma_e"][rows],
                                  t[key][rows], w, bootstrap, level, seed,
                                  outlier_k=OUTLIER_K, run_ids=t["run_id"][rows])
    return out


def _collapses(t, notes: list[str]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    main = t["used"] & (t["family"] == "main")
    pairs = [("void_ratio", "eta"), ("void_ratio", "eta_star"), ("e_r", "eta_star"),
             ("Z_plus", "eta"), ("Z_plus", "eta_star"), ("Z_minus", "eta"),
             ("Z_minus", "eta_star"), ("beta_plus", "eta"), ("beta_plus", "eta_star"),
             ("beta_minus", "eta"), ("beta_minus", "eta_star")]
    for y, x in pairs:
        out[f"{y}_vs_{x}"] = collapse_metric(t[x][main], t[y][main])
    # Damping: the damping family with the main runs at its pressure and stiffness.
    damp = t["family"] == "damping"
    if np.any(damp):
        p0, e0 = t["pressure"][damp][0], t["sigma_e"][damp][0]
        # Outliers of the main fit stay (the damping runs are not in it), but a run still
        # compacting at the cap has no final e to collapse.
        unusable = {"failed", "not_converged", "deformable"}
        ok = np.asarray([not (unusable & set(f.split(","))) for f in t["flags"]])
        rows = ((damp | (t["family"] == "main")) & np.isclose(t["pressure"], p0)
                & np.isclose(t["sigma_e"], e0) & ok)
        a, es = t["alpha_n"][rows], t["eta_star"][rows]
        for name, x in (("eta_star", es), ("alpha_n_eta_star", a * es),
                        ("alpha_n^0.25_eta_star", a**0.25 * es),
                        ("alpha_n^-0.25_eta_star", a**-0.25 * es)):
            out[f"damping_void_ratio_vs_{name}"] = collapse_metric(x, t["void_ratio"][rows])
    else:
        notes.append("damping collapse: no runs that differ only in alpha_n")
    return out


# --- slopes d e / d ln sigma_e ------------------------------------------------------------
def master_slope_sigma_e(values: dict[str, float], e_span, x_values) -> np.ndarray:
    """d e / d ln sigma_e implied by the master curve: -gamma (e_max - e_min) d e_r / d ln x
    (x = eta (p/sigma_e)^gamma; gamma from values, 1/2 if absent, i.e. x = eta*), with
    e_r = u/(1 + u), u = a x^alpha + b x^beta."""
    x = np.asarray(x_values, np.float64)
    a, b, alpha, beta = values["a"], values["b"], values["alpha"], values["beta"]
    gamma = values.get("gamma", 0.5)
    u = a * x**alpha + b * x**beta
    de_r = (alpha * a * x**alpha + beta * b * x**beta) / (1.0 + u) ** 2
    return -gamma * np.asarray(e_span, np.float64) * de_r


def sigma_e_slopes(analysis: Analysis) -> dict[str, np.ndarray]:
    """Finite differences of e between neighbouring sigma_e values of the campaign at fixed
    (sigma_c, p) (usable main-family runs, one seed each), placed at the geometric mean of
    the two sigma_e, beside the master curve's slope there where the fit exists."""
    t = analysis.table
    rows = t["used"] & (t["family"] == "main")
    out: dict[str, list] = {k: [] for k in ("sigma_c", "pressure", "sigma_e", "eta_star",
                                            "fd_slope", "master_slope")}
    grid = np.unique(t["sigma_e"][t["family"] == "main"])
    values = None
    if analysis.master is not None and analysis.e_max_fit is not None:
        values = analysis.master.curve()
    for sc, p in sorted({(a, b) for a, b in zip(t["sigma_c"][rows], t["pressure"][rows],
                                                 strict=True)}):
        idx = np.flatnonzero(rows & (t["sigma_c"] == sc) & (t["pressure"] == p))
        idx = idx[np.argsort(t["sigma_e"][idx])]
        for lo, hi in zip(idx, idx[1:], strict=False):
            step = np.searchsorted(grid, t["sigma_e"][hi]) - np.searchsorted(grid, t["sigma_e"][lo])
            if step != 1:
                continue  # not neighbours on the campaign's grid
            sigma_e = math.sqrt(t["sigma_e"][lo] * t["sigma_e"][hi])
            x = float(eta_star(sc, p, sigma_e))
            slope = ((t["void_ratio"][hi] - t["void_ratio"][lo])
                     / math.log(t["sigma_e"][hi] / t["sigma_e"][lo]))
            master = math.nan
            if values is not None:
                span = analysis.e_max_fit.e_max(p) - analysis.e_max_fit.e_min
                xg = float(collapse_variable(sc, p, sigma_e, values["gamma"]))
                master = float(master_slope_sigma_e(values, span, xg))
            for key, value in (("sigma_c", sc), ("pressure", p), ("sigma_e", sigma_e),
                               ("eta_star", x), ("fd_slope", slope), ("master_slope", master)):
                out[key].append(value)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}
