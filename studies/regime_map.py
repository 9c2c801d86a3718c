"""The tables and the figure of docs/regime.md: which lever puts the particles'
aggregation before the walls' arrival, and what each regime does to the reference study's
findings (docs/reproduction.md lists them).

    python studies/regime_map.py table --measure window   # the tables, from data/regime_*.h5
    python studies/regime_map.py anatomy base agitation_p0   # docs/figures/regime_anatomy.png

Every regime is `sweeps/regime_map.toml` with one lever set (`--set`), in its own file,
one seed per file.  Two pinned single-threaded processes, one per core, each work through
a queue of (regime, seed, slice) pieces (QUEUES): the loosest points of every regime
first, then the plateau's fall with p, then the dense point and the stiffness pair, seed 1
before seed 2.

    python studies/regime_map.py run --worker 0 &    # one per core
    python studies/regime_map.py run --worker 1 &
    python studies/regime_map.py run --pieces mass_1e4:2:low agitation_p0:2   # more
    python studies/regime_map.py merge                 # optional: data/regime_<name>.h5
    python studies/regime_map.py table [--measure bulk|window]
    python studies/regime_map.py anatomy base agitation_3p0   # the figure

`run` is resumable (each piece is a campaign store): rerun it after a stop.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jaxcompact.scene import REFERENCE_N

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ROOT / "sweeps" / "regime_map.toml"
P0 = 0.01  # MPa, the lowest applied pressure

#: name -> (lever, value shown, --set overrides); run in this order.
REGIMES: dict[str, tuple[str, str, list[str]]] = {
    "base": ("campaign", "areal (8.9), p_0/57", []),
    "mass_1e4": ("m_w/m", "1e4", ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=1e4"]),
    "agitation_p0": ("p_k", "p_0", [f"kinetic_pressure_mpa={P0}"]),
    "agitation_p0_10": ("p_k", "p_0/10", [f"kinetic_pressure_mpa={P0 / 10}"]),
    "mass_1e3": ("m_w/m", "1e3", ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=1e3"]),
    "agitation_3p0": ("p_k", "3 p_0", [f"kinetic_pressure_mpa={3 * P0}"]),
    "mass_1e5": ("m_w/m", "1e5", ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=1e5"]),
    # finding 6 inside the heavy-wall regime: m_w/m = 1e5 4x either way
    "mass_2.5e4": ("m_w/m", "2.5e4", ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=2.5e4"]),
    "mass_4e5": ("m_w/m", "4e5", ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=4e5"]),
    # finding 6 inside a regime: the wall mass 4x either way (areal rule, 96 -> 384, 24)
    "agitation_3p0_mass_x4": ("p_k, m_w", "3 p_0, areal x 4",
                              [f"kinetic_pressure_mpa={3 * P0}", "wall_mass_ratio=384.0"]),
    "agitation_3p0_mass_div4": ("p_k, m_w", "3 p_0, areal / 4",
                                [f"kinetic_pressure_mpa={3 * P0}", "wall_mass_ratio=24.0"]),
    "agitation_p0_mass_x4": ("p_k, m_w", "p_0, areal x 4",
                             [f"kinetic_pressure_mpa={P0}", "wall_mass_ratio=384.0"]),
    "agitation_p0_mass_div4": ("p_k, m_w", "p_0, areal / 4",
                               [f"kinetic_pressure_mpa={P0}", "wall_mass_ratio=24.0"]),
    # between the two agitation levels that bracket the reference's e_0 at sigma_c = 118
    "agitation_2p0": ("p_k", "2 p_0", [f"kinetic_pressure_mpa={2 * P0}"]),
    "agitation_2p0_mass_x4": ("p_k, m_w", "2 p_0, areal x 4",
                              [f"kinetic_pressure_mpa={2 * P0}", "wall_mass_ratio=384.0"]),
    "agitation_2p0_mass_div4": ("p_k, m_w", "2 p_0, areal / 4",
                                [f"kinetic_pressure_mpa={2 * P0}", "wall_mass_ratio=24.0"]),
    # the same regime at N = 2000, to check the chosen defaults at a second size
    "agitation_p0_n2000": ("p_k, N", "p_0, N = 2000",
                           [f"kinetic_pressure_mpa={P0}", "n_particles=2000"]),
    # the agitation level that puts sigma_c = 118 on e_0 at N = 500, at N = 2000
    "agitation_2p0_n2000": ("p_k, N", "2 p_0, N = 2000",
                            [f"kinetic_pressure_mpa={2 * P0}", "n_particles=2000"]),
    # the heavy-wall regime at N = 2000 with the same wall mass per face area as
    # m_w/m = 1e5 at N = 500 (so the same wall travel time per diameter under p S / m_w)
    "mass_1e5_n2000": ("m_w/m, N", "1e5 per N = 500 face area, N = 2000",
                       ["wall_mass_rule=\"areal\"",
                        f"wall_mass_ratio={1e5 * (REFERENCE_N / 500) ** (2 / 3):.6g}",
                        "n_particles=2000"]),
    # finding 6's other half inside the heavy-wall regime: the initial void ratio
    "mass_1e5_ei2": ("m_w/m, e_i", "1e5, e_i = 2.0",
                     ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=1e5",
                      "initial_void_ratio=2.0"]),
    "mass_1e5_ei2.5": ("m_w/m, e_i", "1e5, e_i = 2.5",
                       ["wall_mass_rule=\"ratio\"", "wall_mass_ratio=1e5",
                        "initial_void_ratio=2.5"]),
    # and inside the agitation regimes (the loosest points; the main grid's e_i family at
    # p_0 has sigma_c = 400 only)
    "agitation_p0_ei2": ("p_k, e_i", "p_0, e_i = 2.0",
                         [f"kinetic_pressure_mpa={P0}", "initial_void_ratio=2.0"]),
    "agitation_p0_ei2.5": ("p_k, e_i", "p_0, e_i = 2.5",
                           [f"kinetic_pressure_mpa={P0}", "initial_void_ratio=2.5"]),
    "agitation_2p0_ei2": ("p_k, e_i", "2 p_0, e_i = 2.0",
                          [f"kinetic_pressure_mpa={2 * P0}", "initial_void_ratio=2.0"]),
    "agitation_2p0_ei2.5": ("p_k, e_i", "2 p_0, e_i = 2.5",
                            [f"kinetic_pressure_mpa={2 * P0}", "initial_void_ratio=2.5"]),
}

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def piece(name: str, seed: int) -> Path:
    return ROOT / "data" / f"regime_{name}_s{seed}.h5"


def merged(name: str) -> Path:
    return ROOT / "data" / f"regime_{name}.h5"


#: slices of the sweep file, so that the decisive points of every regime run first
SLICES = {
    # the loosest points: sigma_c = 118 and 400 at p = 0.01
    "low": ["pressure_mpa=0.01", "sigma_e_mpa=10000.0"],
    # the same two points at the grid's outer sigma_e (the plateau's sigma_e dependence)
    "sigma_e": ["pressure_mpa=0.01", "sigma_e_mpa=2236.0", "sigma_e_mpa=200000.0"],
    "soft": ["sigma_e_mpa=500.0"],  # the stiffness pair's soft end
    "fall": ["sigma_c_mpa=118.0", "pressure_mpa=0.1", "pressure_mpa=1.0"],  # e_max(p)
    "rest": ["sigma_c_mpa=0.02297", "sigma_c_mpa=3.031"],  # dense point, stiffness pair
    "p1": ["sigma_c_mpa=118.0", "pressure_mpa=1.0"],  # the plateau at the highest p
    "dense": ["sigma_c_mpa=0.02297"],
    "all": [],
}

#: the two cores' queues of (regime, seed, slice) pieces, in order: the loosest points of
#: every regime first, then the plateau's fall with p, then the dense point and the pair.
QUEUES = {
    0: [("base", 1, "low"), ("mass_1e5", 1, "low"), ("mass_1e4", 1, "low"),
        ("agitation_p0_10", 1, "low"), ("agitation_p0_n2000", 1, "low"),
        ("agitation_p0_n2000", 1, "p1"), ("agitation_p0_n2000", 1, "dense"),
        ("mass_1e4", 1, "fall"), ("mass_1e5", 1, "fall"),
        ("mass_1e5", 1, "rest"), ("base", 1, "fall"), ("base", 1, "rest"),
        ("mass_1e4", 1, "rest"), ("mass_1e3", 1, "fall"), ("base", 2, "all")],
    1: [("agitation_3p0", 1, "low"), ("agitation_p0", 1, "low"), ("agitation_3p0", 1, "fall"),
        ("agitation_3p0_mass_x4", 1, "low"), ("agitation_3p0_mass_div4", 1, "low"),
        ("agitation_p0", 1, "fall"), ("agitation_p0_mass_x4", 1, "low"),
        ("agitation_p0_mass_div4", 1, "low"), ("agitation_p0", 1, "rest"),
        ("mass_1e3", 1, "low"), ("agitation_3p0", 1, "rest"), ("agitation_p0_10", 1, "fall"),
        ("agitation_p0_10", 1, "rest"), ("mass_1e3", 1, "rest"), ("agitation_p0", 2, "all")],
}


def run(args) -> int:
    env = dict(os.environ, XLA_FLAGS=SINGLE_THREAD)
    if args.pieces:
        pieces = []
        for text in args.pieces:
            name, seed, *part = text.split(":")
            pieces.append((name, int(seed), part[0] if part else "all"))
    else:
        pieces = QUEUES[args.worker]
    cpu = args.worker if args.cpu is None else args.cpu
    for name, seed, part in pieces:
        command = ["jaxcompact", "sweep", str(SWEEP), "--out", str(piece(name, seed)),
                   "--only", f"seed={seed}", "--batch", "1"]
        for item in SLICES[part]:
            command += ["--only", item]
        for item in REGIMES[name][2] + args.set:
            command += ["--set", item]
        if cpu is not None:
            command = ["taskset", "-c", str(cpu)] + command
        print(" ".join(command), flush=True)
        code = subprocess.call(command, env=env)
        if code not in (0, 1):
            return code
    return 0


def merge(args) -> int:
    for name in REGIMES:
        parts = [str(p) for p in sorted(ROOT.glob(f"data/regime_{name}_s*.h5"))]
        if not parts:
            continue
        target = merged(name)
        if target.exists():
            target.unlink()
        subprocess.check_call(["jaxcompact", "merge", str(target), *parts])
    return 0


POINTS = [  # (label, sigma_c, p, sigma_e)
    ("plateau 118 @ 0.01", 118.0, 0.01, 1e4),
    ("plateau 118 @ 0.1", 118.0, 0.1, 1e4),
    ("plateau 118 @ 1", 118.0, 1.0, 1e4),
    ("plateau 400 @ 0.01", 400.0, 0.01, 1e4),
    ("dense", 0.02297, 0.1, 1e4),
    ("soft (3.03, 500)", 3.031, 0.1, 500.0),
    ("stiff (3.03, 2e5)", 3.031, 0.1, 2e5),
    ("118 @ 0.01, 2236", 118.0, 0.01, 2236.0),
    ("118 @ 0.01, 2e5", 118.0, 0.01, 2e5),
    ("400 @ 0.01, 2236", 400.0, 0.01, 2236.0),
    ("400 @ 0.01, 2e5", 400.0, 0.01, 2e5),
]


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(abs(a), abs(b))


def _runs(name: str):
    from jaxcompact.store import read_runs

    path = merged(name)
    files = [path] if path.exists() else sorted(ROOT.glob(f"data/regime_{name}_s*.h5"))
    runs = []
    for f in files:
        for r in read_runs(f).values():
            attrs = r["attrs"]
            if attrs["status"] != "done":
                continue
            if "void_ratio_window_mean" not in attrs:  # runs stored before the attribute
                from jaxcompact.measure import trailing_window

                attrs["void_ratio_window_mean"], attrs["void_ratio_window_spread"] = \
                    trailing_window(r["series"]["step"], r["series"]["void_ratio"],
                                    int(attrs["stationary_window"]))
            runs.append(attrs)
    return runs


def _at(runs, sigma_c, p, sigma_e):
    return [r for r in runs if _close(r["sigma_c_mpa"], sigma_c)
            and _close(r["pressure_mpa"], p) and _close(r["sigma_e_mpa"], sigma_e)]


def _mean(runs, key):
    values = [float(r[key]) for r in runs if math.isfinite(float(r[key]))]
    return float(np.mean(values)) if values else float("nan")


def _cell(runs, key, fmt="{:.3f}") -> str:
    if not runs:
        return "-"
    text = fmt.format(_mean(runs, key))
    capped = sum(not bool(r["converged"]) for r in runs)
    if capped:
        text += f" ({capped} cap)"
    if len(runs) > 1:
        values = [float(r[key]) for r in runs]
        text += f" ±{(max(values) - min(values)) / 2:.3f}" if "e" in fmt or "f" in fmt else ""
    return text


def predicted_ratio(attrs) -> float:
    """The free-flight estimate of the regime: a wall's time to travel one diameter under
    p S / m_w (mean over the six faces of the initial box) over the particles' time to
    cross the mean surface gap, 0.25 d at phi_i = 0.37, at the agitation speed v_k.
    Reduced units (d = m = k_n = 1), so d and rho drop out."""
    n, e_i = attrs["n_particles"], attrs["initial_void_ratio"]
    volume = n * math.pi / 6.0 * (1.0 + e_i)
    side = (volume / 1.6) ** (1.0 / 3.0)  # the 25 : 25 : 40 box
    faces = [1.6 * side**2] * 4 + [side**2] * 2
    m_w = attrs["wall_mass_ratio"]
    if attrs["wall_mass_rule"] == "areal":
        m_w *= (n / REFERENCE_N) ** (2.0 / 3.0)
    p = attrs["pressure_mpa"] / attrs["sigma_e_mpa"]
    t_wall = float(np.mean([math.sqrt(2.0 * m_w / (p * s)) for s in faces]))
    v_k = math.sqrt(attrs["kinetic_pressure_mpa"] / attrs["sigma_e_mpa"]
                    / (6.0 / math.pi / (1.0 + e_i)))
    return t_wall / (0.25 / v_k) if v_k > 0 else float("inf")


def table(args) -> int:
    e_key = {"box": "void_ratio", "bulk": "bulk_void_ratio",
             "window": "void_ratio_window_mean"}[args.measure]
    print(f"void ratio ({args.measure}); mean of the seeds, ± half their range; "
          "'cap': runs stopped by max_steps")
    header = ["regime", "lever"] + [label for label, *_ in POINTS]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    summary = []
    for name, (lever, value, _) in REGIMES.items():
        runs = _runs(name)
        if not runs:
            continue
        cells = [_cell(_at(runs, *pt[1:]), e_key) for pt in POINTS]
        print(f"| {name} | {lever} = {value} | " + " | ".join(cells) + " |")
        e = {label: _mean(_at(runs, *pt), e_key) for label, *pt in POINTS}
        e_min = e["dense"]
        fall = ((e["plateau 118 @ 0.01"] - e["plateau 118 @ 1"])
                / (e["plateau 118 @ 0.01"] - e_min))
        de_r = ((e["soft (3.03, 500)"] - e["stiff (3.03, 2e5)"])
                / (e["plateau 118 @ 0.1"] - e_min))
        ratio = {label: _mean(_at(runs, *pt), "wall_over_aggregation")
                 for label, *pt in POINTS}
        low = _at(runs, *POINTS[0][1:])
        ratio["predicted"] = predicted_ratio(low[0]) if low else float("nan")
        summary.append((name, e["plateau 118 @ 0.01"], e["plateau 400 @ 0.01"], fall, de_r,
                        ratio, len(runs)))
    print()
    print("relative fall = (e(118 @ 0.01) - e(118 @ 1)) / (e(118 @ 0.01) - e_dense); "
          "de_r = (e_soft - e_stiff) / (e(118 @ 0.1) - e_dense); t_w/t_agg: wall "
          "half-approach time over the time to Z = 3 (above 1: particles aggregate first); "
          "free-flight estimate: a wall's time to travel 1 d under p S / m_w over the "
          "particles' time to cross 0.25 d at v_k")
    head = ["regime", "runs", "e 118 @ 0.01", "e 400 @ 0.01", "relative fall", "de_r"]
    head += [f"t_w/t_agg {label}" for label, *_ in POINTS[:4]]
    head += ["free-flight estimate at p = 0.01"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, e118, e400, fall, de_r, ratio, n in summary:
        cells = [name, str(n), f"{e118:.3f}", f"{e400:.3f}", f"{fall:.2f}", f"{de_r:.2f}"]
        cells += [f"{ratio[label]:.2f}" for label, *_ in POINTS[:4]]
        cells += [f"{ratio['predicted']:.2f}"]
        print("| " + " | ".join(cells) + " |")
    return 0


def _series(name: str, sigma_c: float, p: float, seed: int = 1):
    from jaxcompact.store import read_runs

    for path in [merged(name), piece(name, seed)]:
        if not path.exists():
            continue
        for run in read_runs(path).values():
            a = run["attrs"]
            if (a["status"] == "done" and a["seed"] == seed and _close(a["sigma_c_mpa"], sigma_c)
                    and _close(a["pressure_mpa"], p) and _close(a["sigma_e_mpa"], 1e4)):
                return a, run["series"]
    return None, None


def anatomy(args) -> int:
    """e, Z, energies, box lengths and wall contacts against time, for the loosest points
    (sigma_c = 118 and 400 at p = 0.01) in the regimes named."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 8.5), layout="constrained")
    axes = fig.subplots(2, 3)
    styles = ["-", "--", ":", "-."]
    colours = {118.0: "tab:blue", 400.0: "tab:red"}
    for k, name in enumerate(args.regimes):
        for sigma_c, colour in colours.items():
            attrs, series = _series(name, sigma_c, 0.01, args.seed)
            if series is None:
                print(f"no run of {name} at sigma_c = {sigma_c}, p = 0.01, seed {args.seed}")
                continue
            d = attrs["diameter_m"]
            t = series["time"] / attrs["sim_time"] * attrs["steps"]  # in steps
            label = f"{name}, sigma_c = {sigma_c:g}"
            kw = dict(color=colour, ls=styles[k % len(styles)], lw=1.2, label=label)
            axes[0, 0].plot(t, series["void_ratio"], **kw)
            axes[0, 1].plot(t, series["Z"], **kw)
            ke = series["kinetic_energy"] / (attrs["sigma_c_mpa"] * 1e6 * d**3)
            axes[0, 2].semilogy(t, ke, **kw)
            bonded = series["adhesion_energy"] / (attrs["sigma_c_mpa"] * 1e6 * d**3)
            axes[1, 0].plot(t, bonded, **kw)
            walls = series["walls"] / d
            lengths = walls[:, 3:] - walls[:, :3]
            axes[1, 1].plot(t, lengths[:, 0] / lengths[0, 0], **kw)
            axes[1, 1].plot(t, lengths[:, 2] / lengths[0, 2], color=colour, lw=0.6,
                            ls=styles[k % len(styles)])
            axes[1, 2].plot(t, series["n_wall_contacts"], **kw)
            regime = attrs["wall_over_aggregation"]
            from jaxcompact.measure import trailing_window

            window, _ = trailing_window(series["step"], series["void_ratio"],
                                        int(attrs["stationary_window"]))
            print(f"{label}: e = {attrs['void_ratio']:.3f} (window mean {window:.3f}), "
                  f"{attrs['steps']} steps ({attrs['stop_reason']}), t_w/t_agg = {regime:.2f}")
    titles = ["void ratio e", "Z", "kinetic energy / (f_c d)",
              "adhesion energy f_c sum(overlaps) / (f_c d)",
              "box length / initial (x thick, z thin)", "wall contacts"]
    for ax, title in zip(axes.flat, titles, strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_xscale("symlog", linthresh=1000)
    axes[0, 0].axhline(1.72, color="grey", lw=0.6)
    axes[0, 0].legend(fontsize=7)
    out = ROOT / "docs" / "figures" / "regime_anatomy.png"
    fig.savefig(out, dpi=110)
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="run a queue of (regime, seed) pieces (resumable)")
    which = p_run.add_mutually_exclusive_group(required=True)
    which.add_argument("--worker", type=int, choices=sorted(QUEUES),
                       help="run this core's queue, pinned to it")
    which.add_argument("--pieces", nargs="+", metavar="REGIME:SEED[:SLICE]",
                       help=f"run these pieces (regimes: {', '.join(REGIMES)}; slices: "
                            f"{', '.join(SLICES)})")
    p_run.add_argument("--cpu", type=int, help="pin to this core")
    p_run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="a scene key for every piece, after the regime's own (e.g. "
                            "max_steps=1200000 for slow walls; it changes the run ids, so a "
                            "piece resumes only with the same --set)")
    sub.add_parser("merge", help="fold each regime's seed files into data/regime_<name>.h5")
    p_table = sub.add_parser("table", help="print the map")
    p_table.add_argument("--measure", choices=("box", "bulk", "window"), default="box",
                         help="e of the box at the end, of the interior, or the box's mean "
                              "over the last stationary window")
    p_anatomy = sub.add_parser("anatomy", help="docs/figures/regime_anatomy.png: the "
                               "loosest points against time in the regimes named")
    p_anatomy.add_argument("regimes", nargs="+", choices=list(REGIMES))
    p_anatomy.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    return {"run": run, "merge": merge, "table": table,
            "anatomy": anatomy}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
