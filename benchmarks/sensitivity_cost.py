"""Time and memory of d e / d ln sigma_e in forward and reverse mode, relative to a forward
run of the same fixed horizon.

    python benchmarks/sensitivity_cost.py [--sizes 200 2000] [--horizons 1000 10000 100000]
        [--max-particle-steps 3e8]

Each row compiles the forward run and the derivative ahead of time (compile time shown
apart) and times one execution of each.  Memory is XLA's plan for the compiled program
(arguments + outputs + temporaries), which on a CPU is what the process allocates for it.
Points with N x horizon above --max-particle-steps are skipped (say so in the table).
"""

from __future__ import annotations

import argparse

from jaxcompact.scene import Scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    parser.add_argument("--horizons", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--max-particle-steps", type=float, default=3e8)
    args = parser.parse_args()
    from jaxcompact.sensitivity import sensitivity

    print("| N | steps | mode | forward s | derivative s | cost vs forward | memory MB "
          "(forward) | compile s | d e / d ln sigma_e |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for n in args.sizes:
        for steps in args.horizons:
            if n * steps > args.max_particle_steps:
                print(f"| {n} | {steps} | - | skipped: {n * steps:.1e} particle-steps > "
                      f"{args.max_particle_steps:.1e} | | | | | |", flush=True)
                continue
            scene = Scene.from_dict({"n_particles": n, "sigma_c_mpa": 1.0,
                                     "pressure_mpa": 0.1, "sigma_e_mpa": 1.0e4, "seed": 1,
                                     "stop_ratio": 0.0, "max_steps": steps})
            for mode in ("forward", "reverse"):
                r = sensitivity(scene, ["sigma_e"], steps, mode)
                print(f"| {n} | {steps} | {mode} | {r.forward_s:.2f} | {r.derivative_s:.2f} | "
                      f"{r.derivative_s / r.forward_s:.2f} | {r.peak_memory_mb:.1f} "
                      f"({r.forward_memory_mb:.1f}) | {r.compile_s:.0f} | "
                      f"{r.derivatives['void_ratio']['sigma_e']:.4e} |", flush=True)


if __name__ == "__main__":
    main()
