"""Scaling analysis (SPEC 6): the e_max(p) law and the two-power-law master curve, fitted
with optax, with bootstrap confidence intervals.

Master curve.  With e_r = (e - e_min)/(e_max - e_min) and s = (1 - e_r)/e_r,

    1/s = a eta*^alpha + b eta*^beta        (a, b > 0, beta > alpha)

which is SPEC's s = 1 / [A x^alpha + (1/s_m - A) x^beta], x = eta*/eta*_m, with
a = A eta*_m^-alpha and b = (1/s_m - A) eta*_m^-beta.  Only (a, b, alpha, beta) are
identifiable; the crossover is pinned where the two power laws contribute equally,
a eta*_m^alpha = b eta*_m^beta, so

    eta*_m = (a/b)^(1/(beta - alpha)),   A = 1/s_m - A = a eta*_m^alpha,   s_m = 1/(2A),

i.e. s(eta*_m) = s_m and A = 1/(2 s_m).  The loss is the mean squared residual of ln s:
s spans decades, and a relative error is what the scatter of a run's e_r produces.  The
parametrisation is unconstrained: ln a, ln b, alpha, and beta = alpha + exp(v) (so the two
laws never swap labels between starts or bootstrap resamples).

e_max law.  1/(e_max - e_min) = 1/Delta_e + C ln(p/p_Delta) is linear in ln p, so a change
of the reference pressure p_Delta only reparametrises the same curve
(Delta_e' = Delta_e / (1 + C Delta_e ln(p_Delta'/p_Delta))); the fit is least squares in
e_max itself, with Delta_e = exp(u) > 0.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def eta(sigma_c, pressure):
    """Cohesion number sigma_c / p."""
    return np.asarray(sigma_c) / np.asarray(pressure)


def eta_star(sigma_c, pressure, sigma_e):
    """Modified cohesion number sigma_c / sqrt(p sigma_e)."""
    return np.asarray(sigma_c) / np.sqrt(np.asarray(pressure) * np.asarray(sigma_e))


def p_crit(sigma_c, sigma_e):
    """Critical pressure sigma_c^2 / sigma_e."""
    return np.asarray(sigma_c) ** 2 / np.asarray(sigma_e)


# --- optimisation ----------------------------------------------------------------------
def _minimise(loss, x0, iterations: int = 300):
    """L-BFGS (optax) from x0 for a fixed number of iterations; jit- and vmap-friendly."""
    jax = _jax()
    import optax

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def body(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(x, updates), state), None

    (x, _), _ = jax.lax.scan(body, (x0, opt.init(x0)), None, length=iterations)
    return x, loss(x)


# --- master curve ----------------------------------------------------------------------
def master_log_s(params, log_eta_star):
    """ln s of the master curve at ln eta*, params = (ln a, ln b, alpha, v)."""
    import jax.numpy as jnp

    log_a, log_b, alpha, v = params[0], params[1], params[2], params[3]
    beta = alpha + jnp.exp(v)
    return -jnp.logaddexp(log_a + alpha * log_eta_star, log_b + beta * log_eta_star)


def derived(params) -> dict[str, float]:
    """The reported quantities from (ln a, ln b, alpha, v)."""
    log_a, log_b, alpha, v = (float(x) for x in params)
    beta = alpha + math.exp(v)
    log_eta_m = (log_a - log_b) / (beta - alpha)
    big_a = math.exp(log_a + alpha * log_eta_m)
    return {"A": big_a, "alpha": alpha, "beta": beta, "eta_star_m": math.exp(log_eta_m),
            "s_m": 1.0 / (2.0 * big_a), "a": math.exp(log_a), "b": math.exp(log_b)}


@functools.cache
def _master_fitter(iterations: int):
    jax = _jax()
    import jax.numpy as jnp

    def fit(x0, log_eta, log_s, weights):
        def loss(p):
            r = log_s - master_log_s(p, log_eta)
            return jnp.sum(weights * r**2) / jnp.sum(weights)

        return _minimise(loss, x0, iterations)

    # Starts x resamples: vmapped over both.
    return jax.jit(jax.vmap(fit, in_axes=(0, None, None, 0)))


def _starts(log_eta, log_s, count: int, rng) -> np.ndarray:
    """Spread starting points: exponents from local slopes, amplitudes from the data."""
    slope = -np.polyfit(log_eta, log_s, 1)[0]
    starts = []
    for _ in range(count):
        alpha = slope * rng.uniform(0.1, 1.0)
        gap = slope * rng.uniform(0.2, 3.0) + 0.1
        centre = rng.uniform(log_eta.min(), log_eta.max())
        level = -np.interp(centre, np.sort(log_eta), log_s[np.argsort(log_eta)])
        log_a = level - math.log(2) - alpha * centre
        log_b = level - math.log(2) - (alpha + gap) * centre
        starts.append([log_a, log_b, alpha, math.log(gap)])
    return np.asarray(starts)


@dataclasses.dataclass
class MasterFit:
    params: np.ndarray            # (ln a, ln b, alpha, v) at the optimum
    values: dict[str, float]      # A, alpha, beta, eta_star_m, s_m, a, b
    ci: dict[str, tuple[float, float]]
    loss: float
    r2: float                     # 1 - SS_res / SS_tot in ln s
    residuals: np.ndarray         # ln s - model, per point
    start_spread: float           # max |loss - best| over the starts that converged
    n_points: int

    def to_json(self) -> dict[str, Any]:
        keys = ("A", "alpha", "beta", "eta_star_m", "s_m")
        out = {k: {"value": self.values[k], "ci_low": self.ci[k][0], "ci_high": self.ci[k][1]}
               for k in keys}
        out.update({"a": self.values["a"], "b": self.values["b"], "r2_log_s": self.r2,
                    "rms_log_s": math.sqrt(self.loss), "n_points": self.n_points})
        return out


def fit_master_curve(eta_star_values, s_values, starts: int = 8, bootstrap: int = 400,
                     level: float = 0.9, seed: int = 0, iterations: int = 300) -> MasterFit:
    """Fit 1/s = a eta*^alpha + b eta*^beta in ln s; percentile bootstrap CIs (resampling
    points with replacement, each resample started from the optimum)."""
    jnp = _jax().numpy
    x = np.log(np.asarray(eta_star_values, np.float64))
    y = np.log(np.asarray(s_values, np.float64))
    if len(x) < 5:
        raise ValueError(f"the master curve has 4 parameters; {len(x)} points are too few")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("eta* and s must be positive and finite (flag runs with e_r "
                         "outside (0, 1) before fitting)")
    rng = np.random.default_rng(seed)
    fitter = _master_fitter(iterations)
    x0 = jnp.asarray(_starts(x, y, starts, rng))
    ones = jnp.ones((starts, len(x)))
    params, losses = fitter(x0, jnp.asarray(x), jnp.asarray(y), ones)
    losses = np.asarray(losses)
    best = int(np.nanargmin(losses))
    optimum = np.asarray(params[best])
    finite = losses[np.isfinite(losses)]
    # Starts that ended within a whisker of the best are "the same optimum".
    spread = float(np.max(np.abs(finite - losses[best]))) if len(finite) else math.nan
    counts = rng.multinomial(len(x), np.full(len(x), 1.0 / len(x)), size=bootstrap)
    boot, _ = fitter(jnp.tile(jnp.asarray(optimum), (bootstrap, 1)), jnp.asarray(x),
                     jnp.asarray(y), jnp.asarray(counts, jnp.float64))
    samples = [derived(p) for p in np.asarray(boot) if np.all(np.isfinite(p))]
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    ci = {k: (float(np.percentile([s[k] for s in samples], lo)),
              float(np.percentile([s[k] for s in samples], hi)))
          for k in samples[0]}
    residuals = y - np.asarray(master_log_s(jnp.asarray(optimum), jnp.asarray(x)))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(residuals**2)) / ss_tot if ss_tot > 0 else math.nan
    return MasterFit(optimum, derived(optimum), ci, float(losses[best]), r2, residuals,
                     spread, len(x))


def master_curve_e_r(values: dict[str, float], eta_star_values) -> np.ndarray:
    """e_r of the fitted curve: 1 / (1 + s)."""
    x = np.asarray(eta_star_values, np.float64)
    inv_s = values["a"] * x ** values["alpha"] + values["b"] * x ** values["beta"]
    return inv_s / (1.0 + inv_s)


# --- e_max law -------------------------------------------------------------------------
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


def fit_e_max(pressure_mpa, e_max_values, e_min: float, p_ref_mpa: float = 0.01,
              iterations: int = 500) -> EmaxFit:
    """Least squares in e_max of e_min + Delta_e / (1 + C Delta_e ln(p/p_ref))."""
    jax = _jax()
    import jax.numpy as jnp

    lp = np.log(np.asarray(pressure_mpa, np.float64) / p_ref_mpa)
    y = np.asarray(e_max_values, np.float64) - e_min
    if np.any(y <= 0):
        raise ValueError("plateau void ratios must exceed e_min")
    # Start from the exact linear fit of 1/(e_max - e_min) against ln(p/p_ref).
    slope, intercept = np.polyfit(lp, 1.0 / y, 1)
    x0 = jnp.asarray([math.log(1.0 / max(intercept, 1e-6)), slope])
    lp_j, y_j = jnp.asarray(lp), jnp.asarray(y)

    def loss(p):
        delta = jnp.exp(p[0])
        return jnp.mean((y_j - delta / (1.0 + p[1] * delta * lp_j)) ** 2)

    params, value = jax.jit(lambda x: _minimise(loss, x, iterations))(x0)
    return EmaxFit(float(jnp.exp(params[0])), float(params[1]), p_ref_mpa, e_min,
                   float(value))
