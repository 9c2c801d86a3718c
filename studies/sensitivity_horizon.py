"""The tables of docs/sensitivity.md, "How far a pathwise derivative means something" and
"The horizon, step law against resolved contact timing": forward-mode AD of the void ratio
with respect to ln sigma_e against central finite differences of real runs, as a function
of the horizon.

    python studies/sensitivity_horizon.py --n 200 --steps 10000 --every 100
    python studies/sensitivity_horizon.py [--n 200] [--steps 10000] [--every 100]
        [--h 1e-2 1e-3 1e-4 1e-5] [--set KEY=VALUE ...]

--set changes a scene key of every scene (a TOML literal), e.g. the contact timing:
--set contact_timing='"resolved"' --set damping_velocity='"implicit"'.

For each scene, one jvp gives d e(k) / d ln sigma_e after every step k; central differences
come from the time series of pairs of ordinary runs (max_steps = steps, stop_ratio = 0) at
sigma_e * exp(+-h), h = 1e-2 ... 1e-5, float64.  Prints, per horizon, the AD value, the FD
values, their relative disagreement, and the contact count Z of the unperturbed run.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from jaxcompact.scene import Scene

SCENES = [  # (sigma_c, p, sigma_e) in MPa: centre, cohesionless stiff, strongly cohesive
    (1.0, 0.1, 1.0e4),
    (0.002, 1.0, 500.0),
    (100.0, 1.0, 1.0e4),
]
STEPS_H = (1e-2, 1e-3, 1e-4, 1e-5)


def series(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from jaxcompact.simulation import Compaction

    result = Compaction(scene).run()
    return result.series["step"], result.series["void_ratio"], result.series["Z"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--h", type=float, nargs="+", default=list(STEPS_H))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    from jaxcompact.scene import parse_overrides

    overrides = parse_overrides(args.set)
    import jax
    import jax.numpy as jnp

    from jaxcompact.sensitivity import Differentiable

    horizons = [k for k in (100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000)
                if k <= args.steps and k % args.every == 0]
    for sigma_c, p, sigma_e in SCENES:
        scene = Scene.from_dict({
            "n_particles": args.n, "sigma_c_mpa": sigma_c, "pressure_mpa": p,
            "sigma_e_mpa": sigma_e, "seed": args.seed, "stop_ratio": 0.0,
            "max_steps": args.steps, "series_every": args.every, "dtype": "float64",
            **overrides})
        model = Differentiable(scene, args.steps)
        dtype = model.compaction.dtype

        def trajectory(x, model=model, dtype=dtype):
            scales = jnp.zeros(3, dtype).at[2].set(x)
            return model.final(scales, trajectory=True)[4]

        x0 = jnp.zeros((), dtype)
        _, tangent = jax.jit(lambda x, f=trajectory: jax.jvp(f, (x,), (jnp.ones_like(x),)))(x0)
        tangent = np.asarray(tangent)
        steps, e0, z0 = series(scene)
        fd = {}
        for h in args.h:
            _, plus, _ = series(scene.replace(sigma_e_mpa=sigma_e * math.exp(h)))
            _, minus, _ = series(scene.replace(sigma_e_mpa=sigma_e * math.exp(-h)))
            fd[h] = (plus - minus) / (2 * h)
        print(f"\nsigma_c = {sigma_c:g}, p = {p:g}, sigma_e = {sigma_e:g} MPa, N = {args.n}, "
              f"seed {args.seed}{', ' + ', '.join(args.set) if args.set else ''}: "
              "d e / d ln sigma_e")
        print("| steps | Z | e | AD (jvp) | " + " | ".join(f"FD h={h:g}" for h in args.h)
              + " | max rel. diff |")
        print("|---:|---:|---:|---:|" + "---:|" * len(args.h) + "---:|")
        for k in horizons:
            i = int(np.searchsorted(steps, k))
            ad = tangent[k - 1]
            values = [fd[h][i] for h in args.h]
            worst = max(abs(v - ad) for v in values) / max(abs(ad), 1e-300)
            print(f"| {k} | {z0[i]:.2f} | {e0[i]:.5f} | {ad:.6e} | "
                  + " | ".join(f"{v:.6e}" for v in values) + f" | {worst:.1e} |", flush=True)


if __name__ == "__main__":
    main()
