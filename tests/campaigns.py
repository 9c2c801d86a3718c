"""Synthetic campaign files with the schema of `jaxcompact sweep`: the Table-1 grid
(11 sigma_c x 5 p x 5 sigma_e), e drawn from a known joint model (e_max(p) law, two-power-law
master curve in x = eta (p/sigma_e)^gamma) plus additive Gaussian noise in e, as the
seed-to-seed scatter of a real campaign is."""

from __future__ import annotations

import math

import numpy as np

SIGMA_C = np.geomspace(2e-3, 4e2, 11)
PRESSURE = np.array([0.01, 0.05, 0.1, 0.5, 1.0])
SIGMA_E = np.geomspace(5e2, 2e5, 5)

# alpha in 0.5-1, beta in 1.5-3, crossover x_m (eta*_m) in 0.01-0.1, C in 0-0.4; the last
# set has gamma = 0 (e depends on eta alone), its crossover in eta.  alpha is pinned only by
# the rise of e below the crossover, e_r(x_m) = 1/(1 + s_m): at s_m = 2 with alpha = 0.9
# that rise is a few times the noise and alpha's scatter between noise draws is about 10 %,
# so these sets keep s_m between 0.5 and 1.
TRUTHS = {
    "a": dict(alpha=0.6, beta=2.0, x_m=0.03, s_m=1.0, C=0.2, delta_e=0.7, e_min=0.6,
              gamma=0.5),
    "b": dict(alpha=0.9, beta=2.8, x_m=0.08, s_m=1.0, C=0.4, delta_e=0.9, e_min=0.5,
              gamma=0.5),
    "c": dict(alpha=0.5, beta=1.6, x_m=0.012, s_m=0.5, C=0.0, delta_e=0.6, e_min=0.7,
              gamma=0.5),
    "eta": dict(alpha=0.7, beta=2.2, x_m=3.0, s_m=1.0, C=0.1, delta_e=0.8, e_min=0.55,
                gamma=0.0),
}


def curve(truth) -> dict[str, float]:
    """(a, b) of 1/s = a x^alpha + b x^beta from the reference's pinned crossover: A = 1/(2 s_m)."""
    big_a = 1 / (2 * truth["s_m"])
    return {"a": big_a * truth["x_m"] ** -truth["alpha"],
            "b": big_a * truth["x_m"] ** -truth["beta"]}


def true_e_r(truth, sigma_c, pressure, sigma_e):
    ab = curve(truth)
    x = sigma_c / pressure * (pressure / sigma_e) ** truth["gamma"]
    u = ab["a"] * x ** truth["alpha"] + ab["b"] * x ** truth["beta"]
    return u / (1 + u)


def true_e(truth, sigma_c, pressure, sigma_e, p_ref=0.01):
    span = truth["delta_e"] / (1 + truth["C"] * truth["delta_e"] * np.log(pressure / p_ref))
    return truth["e_min"] + span * true_e_r(truth, sigma_c, pressure, sigma_e)


def grid(sigma_c=SIGMA_C, pressure=PRESSURE, sigma_e=SIGMA_E):
    sc, p, se = np.meshgrid(sigma_c, pressure, sigma_e, indexing="ij")
    return sc.ravel(), p.ravel(), se.ravel()


def runs_for(truth, rng, noise=0.01, replicas=1, z_gamma=0.0, bulk=False, **axes) -> dict:
    """Runs (as store.read_runs gives them).  Z+ and Z- follow logistic steps in
    ln(eta (p/sigma_e)^z_gamma) with noise 0.05; bulk=True also stores bulk_ attributes
    (the interior: e lower by 0.1)."""
    runs = {}
    for sc, p, se in zip(*grid(**axes), strict=True):
        for seed in range(1, replicas + 1):
            e = float(true_e(truth, sc, p, se) + noise * rng.standard_normal())
            lx = math.log(sc / p * (p / se) ** z_gamma)
            step = 1 / (1 + math.exp(-1.2 * (lx - math.log(0.5))))
            z_minus = 0.3 + 1.6 * step + 0.05 * rng.standard_normal()
            z_plus = 4.3 - 2.0 * step + 0.05 * rng.standard_normal()
            attrs = {"sigma_c_mpa": float(sc), "pressure_mpa": float(p),
                     "sigma_e_mpa": float(se), "alpha_n": 0.248, "wall_mass_ratio": 96.0,
                     "initial_void_ratio": 1.72, "n_particles": 500, "seed": seed,
                     "void_ratio": e, "packing_fraction": 1 / (1 + e), "Z": z_plus + z_minus,
                     "Z_plus": z_plus, "Z_minus": z_minus, "beta_plus": 2.0,
                     "beta_minus": 3.0, "converged": True, "status": "done", "failure": ""}
            if bulk:
                for key in ("void_ratio", "Z", "Z_plus", "Z_minus", "beta_plus",
                            "beta_minus"):
                    attrs[f"bulk_{key}"] = attrs[key] - (0.1 if key == "void_ratio" else 0.0)
                attrs["bulk_packing_fraction"] = 1 / (1 + attrs["bulk_void_ratio"])
                attrs["bulk_width"], attrs["bulk_n_particles"] = 5.0, 120
            runs[f"run-{sc:.4g}-{p:g}-{se:.4g}-{seed}"] = {"attrs": attrs}
    return runs


def write(path, runs) -> None:
    """An HDF5 campaign file with the store's schema (attributes only)."""
    import h5py

    from jaxcompact.store import SCHEMA_VERSION

    with h5py.File(path, "w") as fh:
        fh.attrs["schema_version"] = SCHEMA_VERSION
        group = fh.create_group("runs")
        for rid, run in runs.items():
            g = group.create_group(rid)
            for key, value in run["attrs"].items():
                g.attrs[key] = np.bool_(value) if isinstance(value, bool) else value
