"""Scene: the physical description of one compaction, its validation, and reduced units.

Everything physical (MPa, metres, kg/m^3) lives here and in the writers; inside the
simulator lengths are in particle diameters d, masses in particle masses m and forces in
k_n d, so that float32 stays conditioned across the whole parameter grid.  The one
conversion between the two worlds is :meth:`Scene.reduced`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

#: Initial kinetic pressure of the reference study as it states it: 1/57 of its lowest
#: pressure p_0 = 0.01 MPa (its other reading, v_k = 1e-3 m/s, is 9e-10 MPa).
REFERENCE_KINETIC_PRESSURE_MPA = 0.01 / 57.0
#: The default: p_k = p_0, the agitation at which the particles aggregate before the walls
#: arrive at the lowest pressure, the regime the reference describes (docs/regime.md).
DEFAULT_KINETIC_PRESSURE_MPA = 0.01
#: sigma_c / sigma_e above which the equilibrium overlap f_c/k_n exceeds 5 % of d.
RIGID_LIMIT = 0.05
#: sigma_c / sigma_e from which a scene is refused before its first step: an equilibrium
#: overlap f_c/k_n of half a diameter or more rests a bonded pair with each centre inside
#: the other sphere, where a law of pair overlaps between rigid spheres means nothing.
#: Measured at N = 500 (docs/physics.md, "Scenes the model refuses"): at 0.8 the packing
#: collapses to e = 0.84 within 300 steps and a particle then outruns the widest skin;
#: at 0.24 it collapses to e = 0.60, Z = 8.8, and the run goes on to its stop rules.
MODEL_LIMIT = 0.5
#: Largest alpha_n x dt_factor measured stable in a packing with the damping evaluated at
#: the predicted (or implicit) velocity.  The explicit damping has a step bound of its own,
#: set by the sum of a particle's contact dampers, not by one contact: at N = 500 the
#: damping family ran normally at 0.5 x 0.1 = 0.05 and at 0.75 x 0.05 = 0.0375, but at
#: 0.75 x 0.1 = 0.075 its runs kept KE/E_el near 1 to the cap and at high adhesion blew
#: their boxes out (docs/reproduction.md, finding 7).
DAMPING_STEP_LIMIT = 0.05
#: Particle count of the reference study (Soft Matter 20 (2024) 5296), whose walls weigh 96 m.
REFERENCE_N = 17657


# --- the reference study's dimensionless groups: numbers or numpy arrays alike --------
def eta(sigma_c, pressure):
    """Cohesion number sigma_c / p."""
    return sigma_c / pressure


def eta_star(sigma_c, pressure, sigma_e):
    """Modified cohesion number sigma_c / sqrt(p sigma_e)."""
    return sigma_c / (pressure * sigma_e) ** 0.5


def p_crit(sigma_c, sigma_e):
    """Critical pressure sigma_c^2 / sigma_e."""
    return sigma_c**2 / sigma_e


class SceneError(ValueError):
    """A scene value is invalid; ``key`` names the offending key."""

    def __init__(self, key: str, message: str):
        super().__init__(f"scene key '{key}': {message}")
        self.key = key
        self.message = message


class InputError(ValueError):
    """Bad input that is not a scene key: a file, a command-line option, a sweep-file table.
    ``source`` names it as the user wrote it ("--out", "scene file s.toml")."""

    def __init__(self, source: str, message: str):
        super().__init__(f"{source}: {message}")
        self.source = source
        self.message = message


def suggest(name: str, known) -> str:
    """' (did you mean 'x'?)' for the nearest of ``known``, or '' when none is near."""
    near = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    if not near:
        # A missing unit suffix is the common slip (sigma_c for sigma_c_mpa), and too short
        # a name for difflib's ratio to reach the cutoff.
        near = [k for k in known if k.startswith(name) and len(name) >= 3][:1]
    return f" (did you mean '{near[0]}'?)" if near else ""


def unknown_key(key: str, where: str = "") -> SceneError:
    """The error for a key that is not a scene key, naming the nearest one if any."""
    hint = suggest(key, KEYS) or " ('jaxcompact run --help' lists the scene keys)"
    return SceneError(key, f"unknown key{where}{hint}")


def alpha_from_restitution(restitution: float) -> float:
    """Damping ratio alpha_n for a nominal restitution coefficient eps_n of the linear
    damped spring (docs/physics.md)."""
    log_e = math.log(restitution)
    return -log_e / math.sqrt(log_e**2 + math.pi**2)


def restitution_from_alpha(alpha_n: float) -> float:
    """Inverse of :func:`alpha_from_restitution` (restitution of a cohesionless wall impact)."""
    if alpha_n >= 1.0:
        return 0.0
    return math.exp(-math.pi * alpha_n / math.sqrt(1.0 - alpha_n**2))


# key: (type, default, description).  The defaults are the reference study's where it has one.
KEYS: dict[str, tuple[type | tuple[type, ...], Any, str]] = {
    "n_particles": (int, 500, "number of spheres N (>= 1)"),
    "sigma_c_mpa": ((int, float), 1.0, "cohesive stress sigma_c = f_c/d^2 [MPa] (>= 0)"),
    "pressure_mpa": ((int, float), 0.1, "applied wall pressure p [MPa] (> 0)"),
    "sigma_e_mpa": ((int, float), 1.0e4, "elastic stress sigma_e = k_n/d [MPa] (> 0)"),
    "friction": ((int, float), 0.4, "Coulomb friction coefficient mu (>= 0)"),
    "alpha_n": ((int, float), None,
                "normal damping ratio alpha_n in [0, 1); default from restitution"),
    "restitution": ((int, float), None,
                    "nominal restitution eps_n in (0, 1]; default sqrt(0.2)"),
    "kt_over_kn": ((int, float), 1.5, "tangential / normal stiffness k_t/k_n (> 0)"),
    "wall_mass_ratio": ((int, float), 96.0, "wall mass / particle mass m_w/m (> 0); with "
                        "wall_mass_rule = \"areal\" the ratio at the reference N = 17657"),
    "wall_mass_rule": (str, "areal", '"ratio" (every wall weighs wall_mass_ratio m) or '
                       '"areal" (the reference\'s wall mass per unit face area: '
                       "wall_mass_ratio m (N/17657)^(2/3))"),
    "initial_void_ratio": ((int, float), 1.72, "initial void ratio e_i in [1.2, 20]"),
    "kinetic_pressure_mpa": (
        (int, float),
        DEFAULT_KINETIC_PRESSURE_MPA,
        "initial kinetic pressure p_k = rho phi_i v_k^2 [MPa] (>= 0); default p_0 = 0.01, "
        "the regime map's choice (the reference states p_0/57)",
    ),
    "initial_speed_m_s": ((int, float), None,
                          "initial speed v_k [m/s] (>= 0), instead of kinetic_pressure_mpa"),
    "wall_adhesion": (bool, False, "whether particle-wall contacts carry the adhesion f_c"),
    "wall_friction": ((int, float), 0.0,
                      "Coulomb friction of particle-wall contacts (>= 0)"),
    "pair_damping_mass": (str, "reduced", '"reduced" (pair damping with m_i m_j/(m_i + m_j), '
                          'as the reference\'s code) or "particle" (with the particle mass m)'),
    "damping_velocity": (str, "predicted", '"predicted" (damping at the end-of-step velocity '
                         'predicted from the last forces: second order), "half_step" (at the '
                         "half-step velocity, as LAMMPS nve/sphere: first order) or "
                         '"implicit" (the prediction corrected for the change of the '
                         "contact's own force over the step, solved implicitly)"),
    "normal_clamp": (bool, False, "whether the elastic plus viscous normal force is clamped "
                     "at zero before the adhesion, f_n = max(f_e + f_v, 0) - f_c (the "
                     "reference code's law: the damping never pulls)"),
    "contact_timing": (str, "step", '"step" (a contact\'s forces switch on and off at step '
                       'ends) or "resolved" (onset and release resolved inside the step: the '
                       "forces act for the part of the step the contact exists)"),
    "diameter_m": ((int, float), 1.0e-4, "particle diameter d [m] (> 0)"),
    "density_kg_m3": ((int, float), 2500.0, "particle density rho [kg/m^3] (> 0)"),
    "walls": (str, "pressure", '"pressure" (walls pushed by p S) or "fixed" (walls never move)'),
    "initial_state": (str, "", "HDF5 file with positions, velocities, optional spins, attr "
                      "box_m; or a run file of one run, which the run then continues"),
    "seed": (int, 0, "random seed of the packing and the velocity directions (>= 0)"),
    "dt_factor": ((int, float), 0.1,
                  "time step as a fraction of the binary contact time, (0, 0.2]"),
    "stop_ratio": ((int, float), 2.0e-7, "stop when KE/E_el falls below this (0: run max_steps)"),
    "stop_counts_rotation": (bool, True, "whether KE in the stop test includes spin energy"),
    "stop_rule": (str, "stationary", '"energy" (the KE/E_el test alone) or "stationary" (also '
                  "stop once e and Z stay within stationary_tol over stationary_window "
                  "steps); stop_ratio = 0 disables both"),
    "stationary_window": (int, 10000, "steps over which e and Z must be stationary (>= 1)"),
    "stationary_tol": ((int, float), 1.0e-3,
                       "relative range of e and Z allowed over the window, (0, 0.1]"),
    "max_steps": (int, 500_000, "step cap (>= 1)"),
    "dtype": (str, "float64", '"float64", "float32", or "mixed" (float64 state, positions and '
              "overlaps; the pair contact law after the overlap in float32)"),
    "skin": ((int, float), 0.2, "neighbour-list skin in diameters, (0, 2]"),
    "series_every": (int, 1000, "steps between time-series samples (>= 1)"),
}


#: Keys that are another way of giving a stored key, converted on validation.
_ALTERNATIVES = ("restitution", "initial_speed_m_s")


def kinetic_pressure(speed_m_s: float, density_kg_m3: float, void_ratio: float) -> float:
    """Kinetic pressure p_k = rho phi_i v_k^2 [MPa] of particles all moving at v_k, the
    reference's measure of the initial agitation (docs/regime.md)."""
    return density_kg_m3 * speed_m_s**2 / (1.0 + void_ratio) * 1e-6


def _check_type(key: str, value: Any) -> Any:
    kind = KEYS[key][0]
    if kind is bool:
        if not isinstance(value, bool):
            raise SceneError(key, f"must be true or false, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, kind):
        names = {int: "an integer", str: "a string"}.get(kind, "a number")  # type: ignore[arg-type]
        raise SceneError(key, f"must be {names}, got {value!r}")
    if kind == (int, float):
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(key, f"must be finite, got {value!r}")
    return value


def _require(key: str, ok: bool, allowed: str, value: Any) -> None:
    if not ok:
        raise SceneError(key, f"must be {allowed}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Scene:
    """One compaction in physical units.  Build with :func:`load_scene` or :meth:`from_dict`."""

    n_particles: int
    sigma_c_mpa: float
    pressure_mpa: float
    sigma_e_mpa: float
    friction: float
    alpha_n: float
    kt_over_kn: float
    wall_mass_ratio: float
    wall_mass_rule: str
    initial_void_ratio: float
    kinetic_pressure_mpa: float
    wall_adhesion: bool
    wall_friction: float
    pair_damping_mass: str
    damping_velocity: str
    normal_clamp: bool
    contact_timing: str
    diameter_m: float
    density_kg_m3: float
    walls: str
    initial_state: str
    seed: int
    dt_factor: float
    stop_ratio: float
    stop_counts_rotation: bool
    stop_rule: str
    stationary_window: int
    stationary_tol: float
    max_steps: int
    dtype: str
    skin: float
    series_every: int

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Scene:
        """Validate ``values`` (scene keys, physical units) and fill in defaults."""
        unknown = sorted(set(values) - set(KEYS))
        if unknown:
            raise unknown_key(unknown[0])
        checked = {k: _check_type(k, v) for k, v in values.items()}
        if "alpha_n" in checked and "restitution" in checked:
            raise SceneError("alpha_n", "give alpha_n or restitution, not both")
        if "restitution" in checked:
            eps = checked.pop("restitution")
            _require("restitution", 0.0 < eps <= 1.0, "in (0, 1]", eps)
            checked["alpha_n"] = alpha_from_restitution(eps)
        checked.setdefault("alpha_n", alpha_from_restitution(math.sqrt(0.2)))
        if "initial_speed_m_s" in checked and "kinetic_pressure_mpa" in checked:
            raise SceneError("initial_speed_m_s",
                             "give initial_speed_m_s or kinetic_pressure_mpa, not both")
        merged = {k: d for k, (_, d, _) in KEYS.items() if k not in _ALTERNATIVES}
        merged.update(checked)
        c = merged
        if "initial_speed_m_s" in c:
            speed = c.pop("initial_speed_m_s")
            _require("initial_speed_m_s", speed >= 0, ">= 0", speed)
            c["kinetic_pressure_mpa"] = kinetic_pressure(speed, c["density_kg_m3"],
                                                         c["initial_void_ratio"])
        _require("n_particles", c["n_particles"] >= 1, ">= 1", c["n_particles"])
        _require("sigma_c_mpa", c["sigma_c_mpa"] >= 0, ">= 0", c["sigma_c_mpa"])
        _require("pressure_mpa", c["pressure_mpa"] > 0, "> 0", c["pressure_mpa"])
        _require("sigma_e_mpa", c["sigma_e_mpa"] > 0, "> 0", c["sigma_e_mpa"])
        _require("friction", c["friction"] >= 0, ">= 0", c["friction"])
        _require("alpha_n", 0.0 <= c["alpha_n"] < 1.0, "in [0, 1)", c["alpha_n"])
        _require("kt_over_kn", c["kt_over_kn"] > 0, "> 0", c["kt_over_kn"])
        _require("wall_mass_ratio", c["wall_mass_ratio"] > 0, "> 0", c["wall_mass_ratio"])
        _require("wall_mass_rule", c["wall_mass_rule"] in ("ratio", "areal"),
                 '"ratio" or "areal"', c["wall_mass_rule"])
        _require("wall_friction", c["wall_friction"] >= 0, ">= 0", c["wall_friction"])
        _require("pair_damping_mass", c["pair_damping_mass"] in ("reduced", "particle"),
                 '"reduced" or "particle"', c["pair_damping_mass"])
        _require("damping_velocity",
                 c["damping_velocity"] in ("predicted", "half_step", "implicit"),
                 '"predicted", "half_step" or "implicit"', c["damping_velocity"])
        _require("contact_timing", c["contact_timing"] in ("step", "resolved"),
                 '"step" or "resolved"', c["contact_timing"])
        _require(
            "initial_void_ratio",
            1.2 <= c["initial_void_ratio"] <= 20.0,
            "in [1.2, 20] (denser random packings cannot be generated)",
            c["initial_void_ratio"],
        )
        _require("kinetic_pressure_mpa", c["kinetic_pressure_mpa"] >= 0, ">= 0",
                 c["kinetic_pressure_mpa"])
        _require("diameter_m", c["diameter_m"] > 0, "> 0", c["diameter_m"])
        _require("density_kg_m3", c["density_kg_m3"] > 0, "> 0", c["density_kg_m3"])
        _require("walls", c["walls"] in ("pressure", "fixed"), '"pressure" or "fixed"', c["walls"])
        if c["initial_state"]:
            _require("initial_state", Path(c["initial_state"]).is_file(), "an existing HDF5 file",
                     c["initial_state"])
        _require("seed", c["seed"] >= 0, ">= 0", c["seed"])
        _require("dt_factor", 0.0 < c["dt_factor"] <= 0.2, "in (0, 0.2]", c["dt_factor"])
        _require("stop_ratio", 0.0 <= c["stop_ratio"] < 1.0, "in [0, 1)", c["stop_ratio"])
        _require("stop_rule", c["stop_rule"] in ("energy", "stationary"),
                 '"energy" or "stationary"', c["stop_rule"])
        _require("stationary_window", c["stationary_window"] >= 1, ">= 1",
                 c["stationary_window"])
        _require("stationary_tol", 0.0 < c["stationary_tol"] <= 0.1, "in (0, 0.1]",
                 c["stationary_tol"])
        _require("max_steps", c["max_steps"] >= 1, ">= 1", c["max_steps"])
        _require("dtype", c["dtype"] in ("float32", "float64", "mixed"),
                 '"float32", "float64" or "mixed"', c["dtype"])
        _require("skin", 0.0 < c["skin"] <= 2.0, "in (0, 2]", c["skin"])
        _require("series_every", c["series_every"] >= 1, ">= 1", c["series_every"])
        return cls(**c)

    def replace(self, **changes: Any) -> Scene:
        values = self.to_dict()
        values.update(changes)
        return Scene.from_dict(values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # --- the reference study's dimensionless groups ----------------------------------------
    @property
    def eta(self) -> float:
        return eta(self.sigma_c_mpa, self.pressure_mpa)

    @property
    def eta_star(self) -> float:
        return eta_star(self.sigma_c_mpa, self.pressure_mpa, self.sigma_e_mpa)

    @property
    def p_crit_mpa(self) -> float:
        return p_crit(self.sigma_c_mpa, self.sigma_e_mpa)

    @property
    def wall_mass(self) -> float:
        """Mass of each wall in particle masses, after ``wall_mass_rule``.

        "areal" keeps the reference's wall mass per unit face area: its faces are the
        reference box's scaled by (N/N_ref)^(2/3) at the same e_i and aspect."""
        if self.wall_mass_rule == "areal":
            return self.wall_mass_ratio * (self.n_particles / REFERENCE_N) ** (2.0 / 3.0)
        return self.wall_mass_ratio

    @property
    def initial_speed_m_s(self) -> float:
        """v_k of the kinetic pressure (the other reading of the initial agitation)."""
        return math.sqrt(self.kinetic_pressure_mpa * 1e6 * (1.0 + self.initial_void_ratio)
                         / self.density_kg_m3)

    @property
    def overlap_ratio(self) -> float:
        """Equilibrium overlap f_c/k_n in diameters (= sigma_c / sigma_e)."""
        return self.sigma_c_mpa / self.sigma_e_mpa

    def refusal(self) -> str:
        """Why the model cannot run this scene at all ("" when it can)."""
        if self.overlap_ratio < MODEL_LIMIT:
            return ""
        return (f"sigma_c/sigma_e = {self.overlap_ratio:.3g}: the equilibrium overlap f_c/k_n "
                f"is {self.overlap_ratio:.3g} d, at least half a diameter, so a bonded pair "
                "would rest with each centre inside the other sphere; the contact law of "
                "rigid spheres with small overlaps holds only far below that (warned above "
                f"sigma_c/sigma_e = {RIGID_LIMIT})")

    def warnings(self) -> list[str]:
        out = []
        if self.overlap_ratio > RIGID_LIMIT:
            out.append(
                f"sigma_c/sigma_e = {self.overlap_ratio:.3g} > {RIGID_LIMIT}: the equilibrium "
                f"overlap f_c/k_n is {100 * self.overlap_ratio:.3g}% of d, outside the "
                "rigid-particle model's range of validity"
            )
        if (self.damping_velocity != "half_step"
                and self.alpha_n * self.dt_factor > DAMPING_STEP_LIMIT):
            out.append(
                f"alpha_n x dt_factor = {self.alpha_n * self.dt_factor:.3g} > "
                f"{DAMPING_STEP_LIMIT}: the {self.damping_velocity} damping may be unstable "
                "in a packing (measured at 0.075: KE/E_el near 1 to the cap, boxes blown "
                f"out); lower dt_factor to {DAMPING_STEP_LIMIT / self.alpha_n:.3g} or below"
            )
        if self.dtype == "float32" and self.pressure_mpa / self.sigma_e_mpa < 1e-3:
            out.append(
                "float32 with p/sigma_e < 1e-3: contact overlaps approach the float32 "
                "resolution of positions and the energy stop test may never be met; "
                "use dtype = \"float64\""
            )
        return out

    # --- units -----------------------------------------------------------------------------
    @property
    def mass_kg(self) -> float:
        return self.density_kg_m3 * math.pi * self.diameter_m**3 / 6.0

    @property
    def kn_n_per_m(self) -> float:
        return self.sigma_e_mpa * 1e6 * self.diameter_m

    @property
    def time_unit_s(self) -> float:
        """sqrt(m/k_n): the reduced time unit."""
        return math.sqrt(self.mass_kg / self.kn_n_per_m)

    @property
    def velocity_unit_m_s(self) -> float:
        return self.diameter_m / self.time_unit_s

    @property
    def force_unit_n(self) -> float:
        return self.kn_n_per_m * self.diameter_m

    def reduced(self) -> dict[str, float]:
        """Scalar parameters in reduced units (d = 1, m = 1, k_n = 1)."""
        phi_i = 1.0 / (1.0 + self.initial_void_ratio)
        rho_reduced = 6.0 / math.pi
        p_k = self.kinetic_pressure_mpa / self.sigma_e_mpa
        return {
            "fc": self.sigma_c_mpa / self.sigma_e_mpa,
            "pressure": self.pressure_mpa / self.sigma_e_mpa,
            "alpha_n": self.alpha_n,
            "kt": self.kt_over_kn,
            "mu": self.friction,
            "mu_wall": self.wall_friction,
            # Pair damping 2 alpha_n sqrt(k_n m_eff): m_eff = m/2 for two equal spheres.
            "pair_damping": math.sqrt(0.5) if self.pair_damping_mass == "reduced" else 1.0,
            "wall_mass": self.wall_mass,
            "dt": self.dt_factor * contact_time(),
            "speed": math.sqrt(p_k / (rho_reduced * phi_i)),
        }


def contact_time() -> float:
    """Undamped binary contact time pi sqrt(m_eff/k_n) of two particles, reduced units.

    The undamped value (m_eff = m/2) bounds the stiffest oscillation of one contact.  It
    does not bound the damping's own step limit in a packing, where a particle's dampers add
    up: see DAMPING_STEP_LIMIT.
    """
    return math.pi / math.sqrt(2.0)


def parse_value(text: str) -> Any:
    """A ``--set key=value`` value: a TOML literal (1e4, true, "x"), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_pairs(pairs: list[str], option: str) -> list[tuple[str, Any]]:
    """``key=value`` arguments of ``option`` (``--set``, ``--only``), values parsed as by
    :func:`parse_value`; one without ``=`` is an InputError naming the option."""
    out = []
    for pair in pairs:
        if "=" not in pair:
            raise InputError(option, f"takes key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out.append((key.strip(), parse_value(value.strip())))
    return out


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """Scene keys from ``--set key=value`` arguments."""
    return dict(parse_pairs(pairs, "--set"))


def read_toml(path: str | Path, what: str) -> tuple[str, dict[str, Any]]:
    """The text and the tables of a TOML file; a missing, non-file or broken one is an
    InputError naming ``what`` (e.g. "scene file") and the path."""
    source = f"{what} {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
        return text, tomllib.loads(text)
    except FileNotFoundError:
        raise InputError(source, "does not exist") from None
    except IsADirectoryError:
        raise InputError(source, "is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(source, f"not valid TOML: {err}") from None


def load_scene(path: str | Path | None, overrides: dict[str, Any] | None = None) -> Scene:
    """Read a scene TOML file (keys at top level or under ``[scene]``) and validate it."""
    values: dict[str, Any] = {}
    if path is not None:
        _, data = read_toml(path, "scene file")
        values = dict(data.get("scene", data))
        if "scene" in data and len(data) > 1:
            extra = sorted(set(data) - {"scene"})
            if not isinstance(data[extra[0]], dict):
                raise InputError(f"scene file {path}", f"key '{extra[0]}' is outside [scene] "
                                 "(put every key under [scene], or none)")
            raise InputError(f"scene file {path}", f"unknown table [{extra[0]}] (only [scene] "
                             "is allowed)")
    values.update(overrides or {})
    return Scene.from_dict(values)


def _number(value: float) -> str:
    """2e-7 rather than 2e-07 or 1.9999999999999998e-07."""
    text = f"{value:.4g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}e{int(exponent)}"
    return text


def default_text(key: str) -> str:
    """A key's default as help text shows it: short numbers, and the rule where the default
    is derived rather than a number of its own."""
    default = KEYS[key][1]
    if key == "alpha_n":
        return f"{_number(alpha_from_restitution(math.sqrt(0.2)))}, from restitution sqrt(0.2)"
    if key == "restitution":
        return f"sqrt(0.2) = {_number(math.sqrt(0.2))}"
    if key == "kinetic_pressure_mpa" and default == REFERENCE_KINETIC_PRESSURE_MPA:
        return f"0.01/57 = {_number(default)}"
    if key == "kinetic_pressure_mpa" and default == DEFAULT_KINETIC_PRESSURE_MPA:
        return f"p_0 = {_number(default)}"
    if default is None:
        return "unset"
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, float):
        return _number(default)
    if isinstance(default, str):
        return f'"{default}"'
    return repr(default)


#: Keys whose help shows :func:`default_text` in place of the description's own wording.
_RENDERED_DEFAULTS = ("alpha_n", "restitution", "kinetic_pressure_mpa")


def key_help(key: str) -> str:
    """A key's description with its default.  A description that words its own default
    ("...; default: friction") keeps it, unless the default has a rendering of its own."""
    desc = KEYS[key][2]
    head, sep, _ = desc.partition("; default")
    if sep and key not in _RENDERED_DEFAULTS:
        return desc
    return f"{head} (default {default_text(key)})"
