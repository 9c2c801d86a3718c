"""The peer reference scene (identical to the LAMMPS/LIGGGHTS inputs) and a LAMMPS runner.

d = 1, m = 1, k_n = 1e5 (LJ units in LAMMPS); simple-cubic sites with +-1e-3 jitter, random
sites removed to reach N; six fixed walls on the box faces; velocities uniform in +-0.2;
k_t = 1.5 k_n, mu = 0.4, eta_n = 110.9, no tangential damping, dt = 3.6e-4, skin 0.1,
constant adhesion f_c = 10 while overlapping.  The generator reproduces the peers' script
(same Python RNG and order), so both codes start from the same numbers.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
import random
import sys
import tempfile
import time

import numpy as np

KN = 1.0e5
ETA_N = 110.9
DT = 3.6e-4
FC = 10.0
SIZES = {2000: (10, 10, 20), 17657: (22, 22, 37)}


def peer_packing(n: int, seed: int = 12345):
    nx, ny, nz = SIZES[n]
    rng = random.Random(seed)
    sites = [(i, j, k) for i in range(nx) for j in range(ny) for k in range(nz)]
    rng.shuffle(sites)
    sites = sorted(sites[:n])
    pos, vel = [], []
    for site in sites:
        pos.append(tuple((c + 0.5) + rng.uniform(-1e-3, 1e-3) for c in site))
        vel.append(tuple(rng.uniform(-0.2, 0.2) for _ in range(3)))
    return np.array(pos), np.array(vel), np.array([nx, ny, nz], float)


def reduced_configuration(n: int) -> dict:
    """The scene in jaxcompact's reduced units (k_n = 1: time scaled by sqrt(k_n))."""
    pos, vel, box = peer_packing(n)
    return {"positions": pos, "velocities": vel / math.sqrt(KN), "spins": np.zeros_like(pos),
            "box": box}


def scene_keys(n: int, dtype: str) -> dict:
    """Scene keys equal to the peers' physics (damping written with the particle mass)."""
    sigma_e = 1.0e4  # MPa; any value: only ratios enter
    return dict(
        n_particles=n, sigma_e_mpa=sigma_e, sigma_c_mpa=FC / KN * sigma_e, friction=0.4,
        alpha_n=ETA_N / (2.0 * math.sqrt(KN)), kt_over_kn=1.5, walls="fixed", stop_ratio=0.0,
        max_steps=10**9, dt_factor=DT * math.sqrt(KN) / (math.pi / math.sqrt(2.0)),
        skin=0.1, dtype=dtype, wall_adhesion=False,
        # The peers' scheme: damping with the particle mass as written above, at the
        # half-step velocity (nve/sphere).
        pair_damping_mass="particle", damping_velocity="half_step",
    )


LAMMPS_INPUT = """
units lj
atom_style sphere
atom_modify map array
boundary f f f
newton off
comm_modify vel yes
read_data {data}
neighbor 0.1 bin
neigh_modify delay 0 every 1 check yes
pair_style hybrid/overlay gran/hooke/history 1e5 1.5e5 221.8 0.0 0.4 0 table linear 2001
pair_coeff * * gran/hooke/history
pair_coeff * * table {table} ADH 1.0
fix wx all wall/gran hooke/history 1e5 1.5e5 221.8 0.0 0.4 0 xplane 0.0 {lx}
fix wy all wall/gran hooke/history 1e5 1.5e5 221.8 0.0 0.4 0 yplane 0.0 {ly}
fix wz all wall/gran hooke/history 1e5 1.5e5 221.8 0.0 0.4 0 zplane 0.0 {lz}
fix integ all nve/sphere
timestep 3.6e-4
thermo 1000
"""


def _write_lammps_files(directory: str, n: int):
    pos, vel, box = peer_packing(n)
    data = os.path.join(directory, "pack.data")
    with open(data, "w") as fh:
        fh.write(f"peer packing N={n}\n\n{n} atoms\n1 atom types\n\n")
        for axis, length in zip("xyz", box, strict=True):
            fh.write(f"0 {length:.6f} {axis}lo {axis}hi\n")
        fh.write("\nAtoms\n\n")
        for k, p in enumerate(pos):
            fh.write(f"{k + 1} 1 1.0 {6 / math.pi:.10f} {p[0]:.10f} {p[1]:.10f} {p[2]:.10f}\n")
        fh.write("\nVelocities\n\n")
        for k, v in enumerate(vel):
            fh.write(f"{k + 1} {v[0]:.8f} {v[1]:.8f} {v[2]:.8f} 0 0 0\n")
    table = os.path.join(directory, "adhesion.table")
    with open(table, "w") as fh:
        fh.write("# constant adhesion fc=10 for r<d\n\nADH\nN 2001 R 0.9 1\n\n")
        for k, r in enumerate(np.linspace(0.9, 1.0, 2001)):
            fh.write(f"{k + 1} {r:.10f} {-FC * (1.0 - r):.10e} {-FC:.10e}\n")
    return data, table, box


def lammps_available() -> bool:
    lib = glob.glob(os.path.join(sys.prefix, "lib", "libmpi.so.12"))
    if lib:  # the pip wheel's MPI is not on the loader path: load it first
        ctypes.CDLL(lib[0], mode=ctypes.RTLD_GLOBAL)
    try:
        import lammps  # noqa: F401
    except ImportError:
        return False
    return True


def run_lammps(n: int, steps: int, omp: bool = True) -> float:
    """Loop time (s) of LAMMPS gran/hooke/history(+/omp, 1 thread) on the peer scene."""
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    import lammps

    with tempfile.TemporaryDirectory() as tmp:
        data, table, box = _write_lammps_files(tmp, n)
        args = ["-log", "none", "-screen", "none"]
        if omp:
            args += ["-sf", "omp", "-pk", "omp", "1"]
        lmp = lammps.lammps(cmdargs=args)
        lmp.commands_string(LAMMPS_INPUT.format(data=data, table=table, lx=box[0], ly=box[1],
                                                lz=box[2]))
        lmp.command("run 100")  # set-up, neighbour build, warm caches
        started = time.perf_counter()
        lmp.command(f"run {steps}")
        elapsed = time.perf_counter() - started
        lmp.close()
    return elapsed
