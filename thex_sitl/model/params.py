"""Vehicle parameters: loaded from a TOML file into a frozen, validated object.

Every value in the file carries its unit in the key name (``mass_kg``, ``speed_max_rps``);
this module converts to SI with propeller speeds in rad/s, once.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.errors import InputError
from thex_sitl.model.allocation import (
    COND_G_MAX,
    GRAVITY_M_S2,
    THRUST_MARGIN,
    margin_box,
    ray_interval,
    wrench_map_of,
)
from thex_sitl.model.so3 import Array, rpy_to_rot
from thex_sitl.tomlio import read_toml

RPS_TO_RAD_S = 2.0 * math.pi


class ParameterError(InputError):
    """A parameter file is missing a key, or holds a value of the wrong type or range."""


# Four feet of a skid gear 0.40 m square, 0.15 m below the CoM (below the rotor plane and the
# stick): the default when a vehicle file has no [landing_gear]
DEFAULT_FEET_B_M = np.array([[0.2, 0.2, -0.15], [0.2, -0.2, -0.15], [-0.2, 0.2, -0.15], [-0.2, -0.2, -0.15]])


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the hexarotor, SI units, propeller speeds in rad/s.

    Rotor i (0..5) sits at azimuth ψ_i = ψ_0 + i·60°, tilted by s_i·α about its arm with
    s_i = (-1)^i; thrust_i = c_f ω_i², reaction torque_i = spin_i · c_tau · ω_i² along the thrust axis.
    """

    name: str
    mass_kg: float
    inertia_kg_m2: Array  # 3x3, body frame, about the CoM
    arm_length_m: float
    tilt_rad: float
    first_arm_azimuth_rad: float
    c_f: float  # N/(rad/s)^2
    c_tau: float  # N m/(rad/s)^2
    spin: Array  # (6,), ±1
    omega_min_rad_s: float
    omega_max_rad_s: float
    thrust_rate_min_N_s: float
    thrust_rate_max_N_s: float
    motor_time_constant_s: float
    p_ee_B_m: Array  # end-effector tip, body frame
    p_ft_B_m: Array  # FT sensor origin, body frame
    R_B_ft: Array  # FT sensor frame -> body
    ft_force_range_N: float
    ft_torque_range_N_m: float
    # A tool beyond the FT sensor (point mass; its mass is part of mass_kg and the inertia, so
    # it changes only what the sensor reads): mass and centre of mass in the sensor frame S
    tool_mass_kg: float = 0.0
    p_tool_S_m: Array = field(default_factory=lambda: np.zeros(3))
    # landing-gear feet in B (m), (n, 3): what touches a floor (thex_sitl.model.environment.Ground)
    feet_B_m: Array = field(default_factory=lambda: DEFAULT_FEET_B_M.copy())
    source: str = field(default="<memory>", compare=False)

    @property
    def p_tool_B_m(self) -> Array:
        """The tool's centre of mass in the body frame (m)."""
        return np.asarray(self.p_ft_B_m, dtype=float) + np.asarray(self.R_B_ft) @ self.p_tool_S_m

    @property
    def inertia_diag(self) -> Array:
        return np.diag(self.inertia_kg_m2).copy()

    @property
    def M(self) -> Array:
        """6x6 generalised mass matrix diag(m I3, I) (eq. 1)."""
        M = np.zeros((6, 6))
        M[:3, :3] = self.mass_kg * np.eye(3)
        M[3:, 3:] = self.inertia_kg_m2
        return M

    @property
    def omega2_rate_min(self) -> float:
        """Lowest d(ω²)/dt per rotor, (rad/s)²/s, from the thrust-rate limit."""
        return self.thrust_rate_min_N_s / self.c_f

    @property
    def omega2_rate_max(self) -> float:
        """Highest d(ω²)/dt per rotor, (rad/s)²/s, from the thrust-rate limit."""
        return self.thrust_rate_max_N_s / self.c_f

    def scaled(self, mass_factor: float = 1.0, inertia_factors: Array | None = None) -> VehicleParams:
        """A copy with mass and inertia multiplied (used for model errors and overweight plants)."""
        f = np.ones(3) if inertia_factors is None else np.asarray(inertia_factors, dtype=float)
        return replace(
            self,
            mass_kg=self.mass_kg * mass_factor,
            inertia_kg_m2=np.diag(np.diag(self.inertia_kg_m2) * f),
        )


def _get(table: dict[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise ParameterError(f"{where}: missing key '{key}'")
    return table[key]


def _number(
    table: dict[str, Any], key: str, where: str, *, positive: bool = False, nonnegative: bool = False
) -> float:
    v = _get(table, key, where)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ParameterError(f"{where}: '{key}' must be a number, got {type(v).__name__} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ParameterError(f"{where}: '{key}' must be finite, got {v!r}")
    if positive and x <= 0:
        raise ParameterError(f"{where}: '{key}' must be > 0, got {v!r}")
    if nonnegative and x < 0:
        raise ParameterError(f"{where}: '{key}' must be >= 0, got {v!r}")
    return x


def _vector(table: dict[str, Any], key: str, where: str, n: int, *, positive: bool = False) -> Array:
    v = _get(table, key, where)
    if not isinstance(v, list) or len(v) != n:
        raise ParameterError(f"{where}: '{key}' must be a list of {n} numbers, got {v!r}")
    out = []
    for i, x in enumerate(v):
        out.append(_number({f"{key}[{i}]": x}, f"{key}[{i}]", where, positive=positive))
    return np.array(out)


def _section(doc: dict[str, Any], name: str, where: str) -> dict[str, Any]:
    sec = _get(doc, name, where)
    if not isinstance(sec, dict):
        raise ParameterError(f"{where}: '[{name}]' must be a table")
    return sec


# Every key a vehicle file may hold, by section ("" the top level): anything else is refused
# (a misspelt optional key, e.g. ``tool_mas_kg``, would otherwise be silently not modelled)
VEHICLE_KEYS: dict[str, set[str]] = {
    "": {"name", "body", "rotors", "end_effector", "ft_sensor", "landing_gear"},
    "body": {"mass_kg", "inertia_diag_kg_m2"},
    "rotors": {
        "count",
        "arm_length_m",
        "tilt_deg",
        "first_arm_azimuth_deg",
        "thrust_coeff_N_per_rps2",
        "drag_to_thrust_m",
        "spin",
        "speed_min_rps",
        "speed_max_rps",
        "thrust_rate_min_N_s",
        "thrust_rate_max_N_s",
        "motor_time_constant_s",
    },
    "end_effector": {"position_B_m"},
    "ft_sensor": {
        "position_B_m",
        "rpy_B_deg",
        "force_range_N",
        "torque_range_N_m",
        "tool_mass_kg",
        "tool_com_S_m",
    },
    "landing_gear": {"feet_B_m"},
}


def _check_keys(table: dict[str, Any], section: str, source: str) -> None:
    allowed = VEHICLE_KEYS[section]
    unknown = sorted(set(table) - allowed)
    if unknown:
        what = "section(s)" if not section and all(isinstance(table[k], dict) for k in unknown) else "key(s)"
        where = f"{source} [{section}]" if section else source
        near = [difflib.get_close_matches(k, allowed, n=1) for k in unknown]
        hint = "; ".join(
            (f"did you mean {m[0]!r}?" if len(unknown) == 1 else f"{k!r}: did you mean {m[0]!r}?")
            for k, m in zip(unknown, near, strict=True)
            if m
        )
        raise ParameterError(
            f"{where}: unknown {what} {', '.join(repr(k) for k in unknown)}"
            f"{' (' + hint + ')' if hint else ''}; valid: "
            f"{', '.join(sorted(allowed))}"
        )


def parse_vehicle(
    doc: dict[str, Any], source: str = "<memory>", *, allow_ill_conditioned: bool = False
) -> VehicleParams:
    """Validate a parsed vehicle TOML document (keys, fields, then :func:`check_vehicle`);
    errors name ``source`` and the key. Unknown sections and keys are errors."""
    _check_keys(doc, "", source)
    for sec in VEHICLE_KEYS:
        if sec and isinstance(doc.get(sec), dict):
            _check_keys(doc[sec], sec, source)
    body = _section(doc, "body", source)
    rot = _section(doc, "rotors", source)
    ee = _section(doc, "end_effector", source)
    ft = _section(doc, "ft_sensor", source)
    wb, wr, we, wf = (
        f"{source} [body]",
        f"{source} [rotors]",
        f"{source} [end_effector]",
        f"{source} [ft_sensor]",
    )

    count = _get(rot, "count", wr)
    if count != 6 or isinstance(count, bool):
        raise ParameterError(f"{wr}: 'count' must be 6 (hexarotor), got {count!r}")
    spin = _vector(rot, "spin", wr, 6)
    if not np.all(np.abs(spin) == 1.0):
        raise ParameterError(f"{wr}: 'spin' entries must be +1 or -1, got {spin.tolist()}")
    c_f_rps = _number(rot, "thrust_coeff_N_per_rps2", wr, positive=True)
    c_f = c_f_rps / RPS_TO_RAD_S**2
    n_min = _number(rot, "speed_min_rps", wr, positive=True)
    n_max = _number(rot, "speed_max_rps", wr, positive=True)
    if n_max <= n_min:
        raise ParameterError(f"{wr}: 'speed_max_rps' ({n_max}) must exceed 'speed_min_rps' ({n_min})")
    r_min = _number(rot, "thrust_rate_min_N_s", wr)
    r_max = _number(rot, "thrust_rate_max_N_s", wr, positive=True)
    if r_min >= 0:
        raise ParameterError(f"{wr}: 'thrust_rate_min_N_s' must be < 0, got {r_min}")
    tilt = _number(rot, "tilt_deg", wr)
    if not 0.0 <= abs(tilt) < 90.0:
        raise ParameterError(f"{wr}: 'tilt_deg' must lie in (-90, 90), got {tilt}")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ParameterError(f"{source}: 'name' must be a string, got {name!r}")

    params = VehicleParams(
        name=name,
        mass_kg=_number(body, "mass_kg", wb, positive=True),
        inertia_kg_m2=np.diag(_vector(body, "inertia_diag_kg_m2", wb, 3, positive=True)),
        arm_length_m=_number(rot, "arm_length_m", wr, positive=True),
        tilt_rad=math.radians(tilt),
        first_arm_azimuth_rad=math.radians(_number(rot, "first_arm_azimuth_deg", wr)),
        c_f=c_f,
        c_tau=_number(rot, "drag_to_thrust_m", wr, positive=True) * c_f,
        spin=spin,
        omega_min_rad_s=n_min * RPS_TO_RAD_S,
        omega_max_rad_s=n_max * RPS_TO_RAD_S,
        thrust_rate_min_N_s=r_min,
        thrust_rate_max_N_s=r_max,
        motor_time_constant_s=_number(rot, "motor_time_constant_s", wr, positive=True),
        p_ee_B_m=_vector(ee, "position_B_m", we, 3),
        p_ft_B_m=_vector(ft, "position_B_m", wf, 3),
        R_B_ft=rpy_to_rot(np.radians(_vector(ft, "rpy_B_deg", wf, 3))),
        ft_force_range_N=_number(ft, "force_range_N", wf, positive=True),
        ft_torque_range_N_m=_number(ft, "torque_range_N_m", wf, positive=True),
        tool_mass_kg=(_number(ft, "tool_mass_kg", wf, nonnegative=True) if "tool_mass_kg" in ft else 0.0),
        p_tool_S_m=_vector(ft, "tool_com_S_m", wf, 3) if "tool_com_S_m" in ft else np.zeros(3),
        feet_B_m=_feet(doc, source),
        source=source,
    )
    check_vehicle(params, rot, allow_ill_conditioned=allow_ill_conditioned)
    return params


def _feet(doc: dict[str, Any], source: str) -> Array:
    """``[landing_gear] feet_B_m = [[x, y, z], ...]`` (1 to 8 feet, below the CoM), else the
    default skid gear."""
    if "landing_gear" not in doc:
        return DEFAULT_FEET_B_M.copy()
    where = f"{source} [landing_gear]"
    raw = _get(_section(doc, "landing_gear", source), "feet_B_m", where)
    try:
        feet = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}: 'feet_B_m' must be a list of [x, y, z] in m, got {raw!r}") from None
    if feet.ndim != 2 or feet.shape[1] != 3 or not 1 <= len(feet) <= 8 or not np.isfinite(feet).all():
        raise ParameterError(f"{where}: 'feet_B_m' must be 1 to 8 finite [x, y, z] (m), got {raw!r}")
    if (feet[:, 2] >= 0.0).any():
        raise ParameterError(f"{where}: every foot must be below the CoM (z < 0 in B), got {raw!r}")
    return feet


def check_vehicle(
    p: VehicleParams, rotors: dict[str, Any] | None = None, *, allow_ill_conditioned: bool = False
) -> None:
    """Refuse a geometry that cannot fly: G rank-deficient, cond(G) above COND_G_MAX (unless
    ``allow_ill_conditioned``), or a level hover outside the speed box shrunk by THRUST_MARGIN.
    Errors name the file, the key and the number."""
    src = p.source
    wr, wb = f"{src} [rotors]", f"{src} [body]"
    G = wrench_map_of(p.c_f, p.c_tau, p.spin, p.arm_length_m, p.tilt_rad, p.first_arm_azimuth_rad)
    tilt = math.degrees(p.tilt_rad)
    if np.linalg.matrix_rank(G) < 6:
        raise ParameterError(
            f"{wr}: 'tilt_deg' = {tilt:g}: the rotor geometry gives a "
            "rank-deficient wrench map G (the vehicle is under-actuated)"
        )
    cond = float(np.linalg.cond(G))
    if cond > COND_G_MAX and not allow_ill_conditioned:
        # Each rotor's yaw torque ∝ c_τ cos α − L c_f sin α (alternating spin and tilt).
        a0 = math.degrees(math.atan(p.c_tau / (p.arm_length_m * p.c_f)))
        raise ParameterError(
            f"{wr}: 'tilt_deg' = {tilt:g}: cond(G) = {cond:.3g} exceeds {COND_G_MAX:g}, the "
            f"vehicle is nearly under-actuated (the rotors' yaw torque vanishes at a tilt of "
            f"{a0:.3f} deg with this arm length and drag_to_thrust_m); pass "
            "--allow-ill-conditioned to fly it anyway"
        )
    lo, hi = p.omega_min_rad_s**2, p.omega_max_rad_s**2
    mlo, mhi = margin_box(lo, hi)
    lift = np.array([0.0, 0.0, GRAVITY_M_S2, 0.0, 0.0, 0.0])
    w2 = np.linalg.solve(G, p.mass_kg * lift)
    m_lo, m_hi = ray_interval(G, np.zeros(6), lift, mlo, mhi)
    pct = f"{100 * THRUST_MARGIN:g} %"
    if float(w2.max()) > mhi:
        i = int(np.argmax(w2))
        raise ParameterError(
            f"{wb}: 'mass_kg' = {p.mass_kg:g}: the vehicle cannot hover: rotor {i} needs "
            f"{math.sqrt(w2[i]):.1f} rad/s ({math.sqrt(w2[i]) / RPS_TO_RAD_S:.2f} rev/s), above "
            f"speed_max_rps = {p.omega_max_rad_s / RPS_TO_RAD_S:g} less the {pct} thrust margin "
            f"({math.sqrt(mhi) / RPS_TO_RAD_S:.2f} rev/s); with that margin it lifts at most "
            f"{m_hi:.2f} kg"
        )
    if float(w2.min()) < mlo:
        i = int(np.argmin(w2))
        raise ParameterError(
            f"{wb}: 'mass_kg' = {p.mass_kg:g}: the vehicle cannot hover: rotor {i} needs "
            f"{math.sqrt(max(w2[i], 0.0)):.1f} rad/s, below speed_min_rps = "
            f"{p.omega_min_rad_s / RPS_TO_RAD_S:g} plus the {pct} thrust margin "
            f"({math.sqrt(mlo) / RPS_TO_RAD_S:.2f} rev/s); it needs at least {m_lo:.2f} kg"
        )


def cond_G(p: VehicleParams) -> float:
    """Condition number of the wrench map G (the shipped vehicle: 8.1)."""
    G = wrench_map_of(p.c_f, p.c_tau, p.spin, p.arm_length_m, p.tilt_rad, p.first_arm_azimuth_rad)
    return float(np.linalg.cond(G))


def load_vehicle(path: str | Path, *, allow_ill_conditioned: bool = False) -> VehicleParams:
    """Load and validate a vehicle parameter file."""
    return parse_vehicle(
        read_toml(path, "vehicle file", ParameterError),
        source=str(Path(path)),
        allow_ill_conditioned=allow_ill_conditioned,
    )


def default_vehicle() -> VehicleParams:
    """The shipped Fiber-THex parameters (``sitl_models/fiber_thex/vehicle.toml``)."""
    from sitl_models import data_path

    return load_vehicle(data_path("fiber_thex", "vehicle.toml"))
