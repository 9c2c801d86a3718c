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
    """L-BFGS (optax) from x0 for a fixed number of iterations; jit- and vmap-friendly.
    Returns the best finite point met: once an exactly determined fit (two plateaus, two
    parameters) reaches zero loss, later L-BFGS iterates (vanishing gradients in the
    curvature pairs) can wander off to nonsense: Delta_e = 1e-10, C = -5.6 on a real
    campaign."""
    jax = _jax()
    import jax.numpy as jnp
    import optax

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def body(carry, _):
        x, state, best_x, best_v = carry
        value, grad = value_and_grad(x, state=state)
        better = jnp.isfinite(value) & (value < best_v)
        best_x, best_v = jnp.where(better, x, best_x), jnp.where(better, value, best_v)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(x, updates), state, best_x, best_v), None

    start = (x0, opt.init(x0), x0, jnp.asarray(jnp.inf, x0.dtype))
    (x, _, best_x, best_v), _ = jax.lax.scan(body, start, None, length=iterations)
    last = loss(x)
    better = jnp.isfinite(last) & (last < best_v)
    return jnp.where(better, x, best_x), jnp.where(better, last, best_v)


def _each(fit, rows, *shared):
    """fit(*row, *shared) for every row, one after another (lax.map), not vmapped: under
    vmap the line search's while_loop runs until every lane is done, and on some batches
    (seen on 100 e_max bootstrap draws of a real campaign) that point never came, while
    each fit alone ends in milliseconds."""
    return _jax().lax.map(lambda row: fit(*row, *shared), rows)


# --- master curve ----------------------------------------------------------------------
def master_log_s(params, log_eta_star):
    """ln s of the master curve at ln eta*, params = (ln a, ln b, alpha, v)."""
    import jax.numpy as jnp

    log_a, log_b, alpha, v = params[0], params[1], params[2], params[3]
    beta = alpha + jnp.exp(v)
    return -jnp.logaddexp(log_a + alpha * log_eta_star, log_b + beta * log_eta_star)


def derived(params) -> dict[str, float]:
    """The reported quantities from (ln a, ln b, alpha, v); all NaN when the two laws have
    merged (beta = alpha to rounding, a degenerate fit): then no crossover exists."""
    log_a, log_b, alpha, v = (float(x) for x in params)
    keys = ("A", "alpha", "beta", "eta_star_m", "s_m", "a", "b")
    with np.errstate(all="ignore"):
        beta = alpha + np.exp(v)
        log_eta_m = (log_a - log_b) / (beta - alpha)
        big_a = np.exp(log_a + alpha * log_eta_m)
        out = dict(zip(keys, (big_a, alpha, beta, np.exp(log_eta_m), 1.0 / (2.0 * big_a),
                              np.exp(log_a), np.exp(log_b)), strict=True))
    if not all(np.isfinite(x) and x != 0 for k, x in out.items() if k != "alpha"):
        return dict.fromkeys(keys, math.nan)
    return {k: float(x) for k, x in out.items()}


@functools.cache
def _master_fitter(iterations: int):
    jax = _jax()
    import jax.numpy as jnp

    def fit(x0, log_eta, log_s, weights):
        def loss(p):
            r = log_s - master_log_s(p, log_eta)
            return jnp.sum(weights * r**2) / jnp.sum(weights)

        return _minimise(loss, x0, iterations)

    # One fit per (start or resample, weights) row.
    return jax.jit(lambda x0, log_eta, log_s, weights: _each(
        lambda x, w, le, ls: fit(x, le, ls, w), (x0, weights), log_eta, log_s))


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
        if self.merged:
            law = self.curve()
            out["single_power_law"] = {"exponent": law["alpha"], "amplitude": law["a"]}
        return out

    @property
    def merged(self) -> bool:
        """The two laws merged (beta = alpha to rounding): no crossover exists."""
        return not math.isfinite(self.values["alpha"])

    def curve(self) -> dict[str, float]:
        """(a, b, alpha, beta) of 1/s = a eta*^alpha + b eta*^beta to draw or differentiate.
        Merged laws give the one law the data support, s = 1/(a eta*^alpha) with b = 0."""
        if not self.merged:
            return {k: self.values[k] for k in ("a", "b", "alpha", "beta")}
        log_a, log_b, alpha = (float(x) for x in self.params[:3])
        return {"a": math.exp(np.logaddexp(log_a, log_b)), "b": 0.0, "alpha": alpha,
                "beta": alpha}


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
    samples = [d for d in (derived(p) for p in np.asarray(boot) if np.all(np.isfinite(p)))
               if all(math.isfinite(v) for v in d.values())]
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    keys = ("A", "alpha", "beta", "eta_star_m", "s_m", "a", "b")
    ci = {k: (float(np.percentile([s[k] for s in samples], lo)),
              float(np.percentile([s[k] for s in samples], hi)))
          if samples else (math.nan, math.nan) for k in keys}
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


@functools.cache
def _e_max_fitter(iterations: int):
    jax = _jax()
    import jax.numpy as jnp

    def fit(x0, lp, y):
        def loss(p):
            delta = jnp.exp(p[0])
            return jnp.mean((y - delta / (1.0 + p[1] * delta * lp)) ** 2)

        return _minimise(loss, x0, iterations)

    # One compilation per number of pressures; the second fits each bootstrap draw.
    return jax.jit(fit), jax.jit(lambda x0, lp, y: _each(
        lambda x, yy, lpp: fit(x, lpp, yy), (x0, y), lp))


def _e_max_start(lp, y) -> list[float]:
    # The exact linear fit of 1/(e_max - e_min) against ln(p/p_ref).
    slope, intercept = np.polyfit(lp, 1.0 / y, 1)
    return [math.log(1.0 / max(intercept, 1e-6)), slope]


def fit_e_max(pressure_mpa, e_max_values, e_min: float, p_ref_mpa: float = 0.01,
              iterations: int = 500) -> EmaxFit:
    """Least squares in e_max of e_min + Delta_e / (1 + C Delta_e ln(p/p_ref))."""
    jnp = _jax().numpy
    lp = np.log(np.asarray(pressure_mpa, np.float64) / p_ref_mpa)
    y = np.asarray(e_max_values, np.float64) - e_min
    if np.any(y <= 0):
        raise ValueError("plateau void ratios must exceed e_min")
    params, value = _e_max_fitter(iterations)[0](jnp.asarray(_e_max_start(lp, y)),
                                                 jnp.asarray(lp), jnp.asarray(y))
    return EmaxFit(float(jnp.exp(params[0])), float(params[1]), p_ref_mpa, e_min,
                   float(value))


# --- campaign analysis -----------------------------------------------------------------
DEFORMABLE_RATIO = 0.05        # sigma_c/sigma_e above this leaves the rigid-particle model
PLATEAU_MIN_ETA = 1.0          # e_max candidates: cohesion at least the applied pressure
PLATEAU_TOL = 0.05             # ... whose e stays within this of the plateau mean
E_MIN_DECADES = 1.0            # e_min: runs within this many decades of the lowest eta*
COLLAPSE_NEIGHBOURS = 6
_FAMILY_KEYS = {"alpha_n": "damping", "wall_mass_ratio": "wall_mass",
                "initial_void_ratio": "initial_void"}
_TABLE_KEYS = {"sigma_c": "sigma_c_mpa", "pressure": "pressure_mpa", "sigma_e": "sigma_e_mpa",
               "alpha_n": "alpha_n", "wall_mass_ratio": "wall_mass_ratio",
               "initial_void_ratio": "initial_void_ratio", "n_particles": "n_particles",
               "void_ratio": "void_ratio", "packing_fraction": "packing_fraction", "Z": "Z",
               "Z_plus": "Z_plus", "Z_minus": "Z_minus", "beta_plus": "beta_plus",
               "beta_minus": "beta_minus"}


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


def campaign_table(runs: dict) -> dict[str, np.ndarray]:
    """One row per run: parameters, final scalars, eta, eta*, p_crit and the family."""
    ids = sorted(runs)
    attrs = [runs[r]["attrs"] for r in ids]
    table: dict[str, np.ndarray] = {"run_id": np.asarray(ids, dtype=object)}
    for name, key in _TABLE_KEYS.items():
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

    def to_json(self) -> dict[str, Any]:
        t = self.table
        flags = [f for f in t["flags"] if f]
        counts: dict[str, int] = {}
        for entry in flags:
            for reason in entry.split(","):
                counts[reason] = counts.get(reason, 0) + 1
        law = None
        if self.e_max_fit is not None:
            law = {k: {"value": getattr(self.e_max_fit, k), "ci_low": self.e_max_ci[k][0],
                       "ci_high": self.e_max_ci[k][1]} for k in ("delta_e", "C")}
            law["p_ref_mpa"] = self.e_max_fit.p_ref_mpa
            law["points"] = {k: [float(v) for v in vals]
                             for k, vals in self.e_max_points.items()}
        return {"n_runs": len(t["run_id"]), "n_used": int(np.sum(t["used"])),
                "flag_counts": counts, "settings": self.settings, "e_min": self.e_min,
                "e_max_law": law,
                "master_curve": None if self.master is None else self.master.to_json(),
                "collapse": self.collapse, "notes": self.notes}


def _e_min(t, used, decades: float, level: float):
    main = used & (t["family"] == "main")
    if not np.any(main):
        return None
    cut = np.min(t["eta_star"][main]) * 10**decades
    pick = main & (t["eta_star"] <= cut)
    e = t["void_ratio"][pick]
    error = float(np.std(e, ddof=1) / math.sqrt(len(e))) if len(e) > 1 else math.nan
    z = _normal_quantile(0.5 + level / 2)
    value = float(np.mean(e))
    return {"value": value, "error": error, "ci_low": value - z * error,
            "ci_high": value + z * error, "n": int(len(e)), "eta_star_max": float(cut),
            "spread": float(np.ptp(e))}


def _normal_quantile(q: float) -> float:
    from statistics import NormalDist

    return NormalDist().inv_cdf(q)


def _plateaus(t, used, min_eta: float, tol: float):
    """Per pressure: grow the plateau from the highest eta* down while e stays within tol
    of the running mean (at least two runs)."""
    rows = []
    for p in np.unique(t["pressure"][used & (t["family"] == "main")]):
        cand = np.flatnonzero(used & (t["family"] == "main") & (t["pressure"] == p)
                              & (t["eta"] >= min_eta))
        cand = cand[np.argsort(-t["eta_star"][cand])]
        chosen: list[int] = []
        for i in cand:
            if chosen and abs(t["void_ratio"][i] - np.mean(t["void_ratio"][chosen])) > tol:
                break
            chosen.append(int(i))
        if len(chosen) >= 2:
            e = t["void_ratio"][chosen]
            rows.append((p, e.mean(), np.std(e, ddof=1) / math.sqrt(len(e)), len(e)))
    if not rows:
        return None
    cols = np.asarray(rows, np.float64).T
    return {"pressure": cols[0], "e_max": cols[1], "error": cols[2], "n": cols[3]}


def analyse(runs: dict, p_ref_mpa: float = 0.01, include_unconverged: bool = False,
            bootstrap: int = 400, level: float = 0.9, seed: int = 0) -> Analysis:
    """The SPEC 6 analysis of a campaign (runs as from store.read_runs).

    Flagging (a flagged run is kept in the table and the figures, and left out of the
    fits; `flags` says why):
      failed         the run ended with status "failed";
      not_converged  it hit max_steps before its stop rule (unless include_unconverged);
      deformable     sigma_c/sigma_e > 0.05: overlaps beyond 5 % of d, outside the
                     rigid-particle scaling (SPEC 4);
      e_r_outside    e_r not inside (0, 1), so s is undefined (master-curve fit only).
    Only the main family (runs at the campaign's reference alpha_n, m_w/m and e_i) enters
    e_min, e_max and the master curve; the others enter their own collapses.
    """
    t = campaign_table(runs)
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
    base_used = np.asarray([not f for f in flags])
    e_min = _e_min(t, base_used, E_MIN_DECADES, level)
    if e_min is None:
        notes.append("e_min: no usable main-family run")
    plateaus = _plateaus(t, base_used, PLATEAU_MIN_ETA, PLATEAU_TOL)
    fit, fit_ci = None, {}
    if e_min is not None and plateaus is not None and len(plateaus["pressure"]) >= 2:
        fit = fit_e_max(plateaus["pressure"], plateaus["e_max"], e_min["value"], p_ref_mpa)
        fit_ci = _e_max_ci(plateaus, e_min["value"], p_ref_mpa, bootstrap, level, seed)
    else:
        notes.append(f"e_max law: needs plateau runs (eta >= {PLATEAU_MIN_ETA:g}, e within "
                     f"{PLATEAU_TOL:g}) at two or more pressures")
    e_r = np.full(n, math.nan)
    if fit is not None:
        e_max = fit.e_max(t["pressure"])
        e_r = (t["void_ratio"] - e_min["value"]) / (e_max - e_min["value"])
        phi_lo, phi_hi = 1.0 / (1.0 + e_max), 1.0 / (1.0 + e_min["value"])
        t["phi_r"] = (t["packing_fraction"] - phi_lo) / (phi_hi - phi_lo)
    else:
        t["phi_r"] = np.full(n, math.nan)
    t["e_r"] = e_r
    with np.errstate(divide="ignore", invalid="ignore"):
        t["s"] = np.where((e_r > 0) & (e_r < 1), (1 - e_r) / e_r, math.nan)
    for i in range(n):
        if fit is not None and not (0 < e_r[i] < 1) and t["family"][i] == "main":
            flags[i].append("e_r_outside")
    t["flags"] = np.asarray([",".join(f) for f in flags], dtype=object)
    t["used"] = np.asarray([not f for f in flags])
    master = None
    fit_rows = t["used"] & (t["family"] == "main") & np.isfinite(t["s"])
    if np.sum(fit_rows) >= 5:
        master = fit_master_curve(t["eta_star"][fit_rows], t["s"][fit_rows],
                                  bootstrap=bootstrap, level=level, seed=seed)
        if not math.isfinite(master.values["eta_star_m"]):
            notes.append("master curve: the two power laws merged (one law fits these "
                         "data), so the crossover is undefined")
    elif fit is not None:
        notes.append(f"master curve: {int(np.sum(fit_rows))} usable runs with e_r in (0, 1); "
                     "5 or more are needed")
    settings = {"p_ref_mpa": p_ref_mpa, "include_unconverged": include_unconverged,
                "deformable_ratio": DEFORMABLE_RATIO, "plateau_min_eta": PLATEAU_MIN_ETA,
                "plateau_tol": PLATEAU_TOL, "e_min_decades": E_MIN_DECADES,
                "collapse_neighbours": COLLAPSE_NEIGHBOURS, "level": level,
                "bootstrap": bootstrap}
    return Analysis(t, e_min, plateaus, fit, fit_ci, master, _collapses(t, notes), notes,
                    settings)


def _e_max_ci(plateaus, e_min: float, p_ref_mpa: float, bootstrap: int, level: float,
              seed: int, iterations: int = 500) -> dict[str, tuple[float, float]]:
    """Parametric bootstrap: each plateau value redrawn from its standard error."""
    jnp = _jax().numpy
    rng = np.random.default_rng(seed)
    err = np.nan_to_num(plateaus["error"])
    lp = np.log(plateaus["pressure"] / p_ref_mpa)
    draws = plateaus["e_max"] + err * rng.standard_normal((bootstrap, len(err))) - e_min
    draws = draws[np.all(draws > 0, axis=1)]
    if not len(draws):
        return {"delta_e": (math.nan, math.nan), "C": (math.nan, math.nan)}
    x0 = np.asarray([_e_max_start(lp, d) for d in draws])
    params, _ = _e_max_fitter(iterations)[1](jnp.asarray(x0), jnp.asarray(lp),
                                             jnp.asarray(draws))
    params = np.asarray(params)
    samples = {"delta_e": np.exp(params[:, 0]), "C": params[:, 1]}
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    return {k: (float(np.percentile(v, lo)), float(np.percentile(v, hi)))
            for k, v in samples.items()}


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
        ok = np.asarray([not ({"failed", "deformable"} & set(f.split(","))) for f in t["flags"]])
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
def master_slope_sigma_e(values: dict[str, float], e_span, eta_star_values) -> np.ndarray:
    """d e / d ln sigma_e implied by the master curve: -1/2 (e_max - e_min) d e_r / d ln eta*
    (eta* ~ sigma_e^-1/2), with e_r = u/(1 + u), u = a eta*^alpha + b eta*^beta."""
    x = np.asarray(eta_star_values, np.float64)
    a, b, alpha, beta = values["a"], values["b"], values["alpha"], values["beta"]
    u = a * x**alpha + b * x**beta
    de_r = (alpha * a * x**alpha + beta * b * x**beta) / (1.0 + u) ** 2
    return -0.5 * np.asarray(e_span, np.float64) * de_r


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
                master = float(master_slope_sigma_e(values, span, x))
            for key, value in (("sigma_c", sc), ("pressure", p), ("sigma_e", sigma_e),
                               ("eta_star", x), ("fd_slope", slope), ("master_slope", master)):
                out[key].append(value)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}
