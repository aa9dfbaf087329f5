"""Tasks as data: the world (wall, contact model), the reference waypoints and the timing of a run.

A task file is TOML with units in the key names (see ``sitl_models/tasks/*.toml``)::

    name = "constrained"
    description = "..."            # optional
    duration_s = 10.0
    control_rate_hz = 1000.0       # optional, default 1000
    vehicle = "my_hex.toml"        # optional: vehicle file, relative to this task file

    [initial]                      # hovering at rest
    position_W_m = [0.0, 0.0, 1.0]
    rpy_deg = [0.0, 0.0, 0.0]      # roll, pitch, yaw; R = Rz Ry Rx

    [wall]                         # optional: no table, no wall (free flight)
    point_W_m = [1.6, 0.0, 0.0]    # a point on the surface
    rpy_WC_deg = [0.0, 0.0, 0.0]   # C frame in W; x_C = normal pointing into the wall
    stiffness_N_m = 1.0e4
    damping_N_s_m = 150.0
    viscous_friction_N_s_m = 5.0
    coulomb_mu = 0.0

    [contact]                      # required with a wall, optional without
    type = "normal"                # full | point | normal | normal_orientation
    f_min_N = 0.5
    mu_s = 0.5
    mu_torsion_m = 0.01            # optional (ContactParams default)
    y_range_m = [-0.01, 0.01]      # optional
    z_range_m = [-0.01, 0.01]      # optional
    cone_sides = 8
    detect_on_N = 1.0              # contact detected when the measured f_x rises above this
    detect_off_N = 0.3             # ... and lost when it falls below this (hysteresis)
    windows_s = [[4.5, 8.5]]       # optional: intervals in which the task wants contact

    [[waypoint]]                   # one table per waypoint, times strictly increasing
    t_s = 0.0
    position_W_m = [0.0, 0.0, 1.0]
    rpy_deg = [0.0, 0.0, 0.0]
    force_C_N = [0.0, 0.0, 0.0]    # optional, default zero: force applied TO the wall, C frame
    torque_C_N_m = [0.0, 0.0, 0.0] # optional, default zero: moment about the tip, C frame
    velocity_W_m_s = [0.0, 0.0, 0.0]  # optional, default zero (rest-to-rest)

Unknown keys are errors (a misspelt optional key would otherwise be silently ignored).
Controller gains do not belong here: the controller has its own configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.control.reference import ReferenceTrajectory
from thex_sitl.errors import InputError
from thex_sitl.model.allocation import (
    THRUST_MARGIN,
    G_v_of,
    margin_box,
    ray_interval,
    static_rhs,
    wrench_map_of,
)
from thex_sitl.model.environment import ContactParams, ContactType, Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, rot_to_quat, rot_to_rpy, rpy_to_rot
from thex_sitl.tomlio import read_toml
from thex_sitl.types import State


class TaskError(InputError):
    """A task name is unknown, or a task file is missing a key or holds a bad value."""


# Shipped task names -> file in sitl_models/tasks.
TASK_FILES: dict[str, str] = {
    "unconstrained": "unconstrained.toml",
    "constrained": "constrained.toml",
    "push-and-slide": "push_and_slide.toml",
    "push_and_slide": "push_and_slide.toml",
}


@dataclass(frozen=True)
class ContactDetection:
    """Hysteresis on the measured normal force f_x^C (N).

    Contact is entered when f_x rises above ``f_on_N`` and left when it falls below ``f_off_N``,
    so sensor noise around one threshold does not toggle the controller's formulation.
    """

    f_on_N: float
    f_off_N: float

    def update(self, in_contact: bool, f_normal_N: float) -> bool:
        """Next contact flag from the previous one and the measured normal force."""
        if in_contact:
            return f_normal_N >= self.f_off_N
        return f_normal_N > self.f_on_N


@dataclass(frozen=True, eq=False)
class Task:
    """One task: world, reference waypoints (N of them), initial hover and timing."""

    name: str
    description: str
    duration_s: float
    wall: Wall | None
    contact: ContactParams
    detection: ContactDetection
    waypoint_t_s: Array  # (N,) s
    waypoint_p_W: Array  # (N, 3) m
    waypoint_rpy_rad: Array  # (N, 3) rad, roll pitch yaw as written in the file
    waypoint_R_WB: Array  # (N, 3, 3)
    waypoint_wrench_C: Array  # (N, 6) [N; N m], applied to the environment
    waypoint_v_W: Array  # (N, 3) m/s (zeros: rest-to-rest)
    contact_windows_s: tuple[tuple[float, float], ...]
    p0_W: Array  # m, initial CoM position (at rest)
    R0_WB: Array  # initial attitude
    control_rate_hz: float = 1000.0
    source: str = "<memory>"
    vehicle_path: str | None = None  # the task's vehicle file (resolved), None: not given

    @property
    def dt_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_rate_hz

    @property
    def n_steps(self) -> int:
        """Number of control steps in the run."""
        return round(self.duration_s * self.control_rate_hz)

    @property
    def initial_position_W(self) -> Array:
        """Initial CoM position, m (alias of ``p0_W``)."""
        return self.p0_W

    @property
    def initial_q_WB(self) -> Array:
        """Initial attitude as a quaternion (w, x, y, z)."""
        return rot_to_quat(self.R0_WB)

    @property
    def contact_on_N(self) -> float:
        return self.detection.f_on_N

    @property
    def contact_off_N(self) -> float:
        return self.detection.f_off_N

    def reference(self) -> ReferenceTrajectory:
        """The quintic reference through this task's waypoints."""
        return ReferenceTrajectory(
            self.waypoint_t_s,
            self.waypoint_p_W,
            self.waypoint_R_WB,
            self.waypoint_wrench_C,
            v_W=self.waypoint_v_W,
            contact_windows_s=self.contact_windows_s,
        )

    def initial_state(self, vehicle: Any) -> State:
        """Hovering at rest at the initial pose: ω² balances gravity at R0 (needs VehicleParams)."""
        from thex_sitl.model.wrench import hover_omega2

        w2 = hover_omega2(vehicle, self.R0_WB)
        if np.any(w2 < 0):
            raise TaskError(f"{self.source}: the vehicle cannot hover at the initial attitude")
        return State(
            t_s=0.0,
            p_W=self.p0_W.copy(),
            v_W=np.zeros(3),
            q_WB=rot_to_quat(self.R0_WB),
            w_B=np.zeros(3),
            omega_rad_s=np.sqrt(w2),
        )


# ---------------------------------------------------------------------------------------------
# Loading and validation


def _type_name(v: object) -> str:
    return type(v).__name__


def _get(table: dict[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise TaskError(f"{where}: missing key '{key}'")
    return table[key]


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise TaskError(
            f"{where}: unknown key(s) {', '.join(repr(k) for k in unknown)}; "
            f"valid keys: {', '.join(sorted(allowed))}"
        )


def _as_number(v: Any, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TaskError(f"{where}: '{key}' must be a number, got {_type_name(v)} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise TaskError(f"{where}: '{key}' must be finite, got {v!r}")
    return x


def _number(
    table: dict[str, Any],
    key: str,
    where: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    default: float | None = None,
) -> float:
    if key not in table and default is not None:
        return default
    x = _as_number(_get(table, key, where), key, where)
    if positive and x <= 0:
        raise TaskError(f"{where}: '{key}' must be > 0, got {x!r}")
    if nonnegative and x < 0:
        raise TaskError(f"{where}: '{key}' must be >= 0, got {x!r}")
    return x


def _vector(table: dict[str, Any], key: str, where: str, n: int, default: Array | None = None) -> Array:
    if key not in table and default is not None:
        return default.copy()
    v = _get(table, key, where)
    if not isinstance(v, list) or len(v) != n:
        raise TaskError(f"{where}: '{key}' must be a list of {n} numbers, got {v!r}")
    return np.array([_as_number(x, f"{key}[{i}]", where) for i, x in enumerate(v)])


def _integer(table: dict[str, Any], key: str, where: str, default: int) -> int:
    if key not in table:
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise TaskError(f"{where}: '{key}' must be an integer, got {_type_name(v)} {v!r}")
    return v


def _string(table: dict[str, Any], key: str, where: str, default: str | None = None) -> str:
    if key not in table and default is not None:
        return default
    v = _get(table, key, where)
    if not isinstance(v, str):
        raise TaskError(f"{where}: '{key}' must be a string, got {_type_name(v)} {v!r}")
    return v


def _table(doc: dict[str, Any], key: str, where: str, required: bool) -> dict[str, Any] | None:
    if key not in doc:
        if required:
            raise TaskError(f"{where}: missing table '[{key}]'")
        return None
    t = doc[key]
    if not isinstance(t, dict):
        raise TaskError(f"{where}: '{key}' must be a table ([{key}]), got {_type_name(t)}")
    return t


def _pair(table: dict[str, Any], key: str, where: str, default: tuple[float, float]) -> tuple[float, float]:
    if key not in table:
        return default
    v = _vector(table, key, where, 2)
    return (float(v[0]), float(v[1]))


_TOP_KEYS = {
    "name",
    "description",
    "duration_s",
    "control_rate_hz",
    "vehicle",
    "initial",
    "wall",
    "contact",
    "waypoint",
}
_INITIAL_KEYS = {"position_W_m", "rpy_deg"}
_WALL_KEYS = {
    "point_W_m",
    "rpy_WC_deg",
    "stiffness_N_m",
    "damping_N_s_m",
    "viscous_friction_N_s_m",
    "coulomb_mu",
}
_CONTACT_KEYS = {
    "type",
    "f_min_N",
    "mu_s",
    "mu_torsion_m",
    "y_range_m",
    "z_range_m",
    "cone_sides",
    "detect_on_N",
    "detect_off_N",
    "windows_s",
}
_WAYPOINT_KEYS = {"t_s", "position_W_m", "rpy_deg", "force_C_N", "torque_C_N_m", "velocity_W_m_s"}


def _parse_wall(t: dict[str, Any], where: str) -> Wall:
    _check_keys(t, _WALL_KEYS, where)
    return Wall(
        point_W=_vector(t, "point_W_m", where, 3),
        R_WC=rpy_to_rot(np.radians(_vector(t, "rpy_WC_deg", where, 3))),
        stiffness_N_m=_number(t, "stiffness_N_m", where, positive=True),
        damping_N_s_m=_number(t, "damping_N_s_m", where, nonnegative=True),
        viscous_friction_N_s_m=_number(t, "viscous_friction_N_s_m", where, nonnegative=True),
        coulomb_mu=_number(t, "coulomb_mu", where, nonnegative=True),
    )


def _parse_contact(
    t: dict[str, Any], where: str
) -> tuple[ContactParams, ContactDetection, tuple[tuple[float, float], ...]]:
    _check_keys(t, _CONTACT_KEYS, where)
    type_name = _string(t, "type", where)
    valid = [c.value for c in ContactType]
    if type_name not in valid:
        raise TaskError(f"{where}: 'type' = {type_name!r} is not a contact type; valid: {', '.join(valid)}")
    base = ContactParams()
    try:
        params = ContactParams(
            contact_type=ContactType(type_name),
            f_min_N=_number(t, "f_min_N", where, nonnegative=True),
            mu_s=_number(t, "mu_s", where, positive=True),
            mu_torsion_m=_number(t, "mu_torsion_m", where, positive=True, default=base.mu_torsion_m),
            y_range_m=_pair(t, "y_range_m", where, base.y_range_m),
            z_range_m=_pair(t, "z_range_m", where, base.z_range_m),
            cone_sides=_integer(t, "cone_sides", where, base.cone_sides),
        )
    except TaskError:
        raise
    except ValueError as exc:  # ContactParams' own range checks
        raise TaskError(f"{where}: {exc}") from exc
    f_on = _number(t, "detect_on_N", where, positive=True)
    f_off = _number(t, "detect_off_N", where, nonnegative=True)
    if not f_off < f_on:
        raise TaskError(
            f"{where}: 'detect_off_N' ({f_off}) must be below 'detect_on_N' ({f_on}) for hysteresis"
        )
    windows: list[tuple[float, float]] = []
    raw = t.get("windows_s", [])
    if not isinstance(raw, list):
        raise TaskError(f"{where}: 'windows_s' must be a list of [begin, end] pairs, got {raw!r}")
    for i, w in enumerate(raw):
        v = _vector({"w": w}, "w", where, 2) if isinstance(w, list) and len(w) == 2 else None
        if v is None or not v[0] < v[1]:
            raise TaskError(f"{where}: 'windows_s[{i}]' must be [begin_s, end_s] with begin < end, got {w!r}")
        a, b = float(v[0]), float(v[1])
        windows.append((a, b))
    return params, ContactDetection(f_on, f_off), tuple(windows)


def parse_task(doc: dict[str, Any], source: str = "<memory>") -> Task:
    """Validate a parsed task document; every error names ``source`` and the offending key."""
    _check_keys(doc, _TOP_KEYS, source)
    name = _string(doc, "name", source)
    description = _string(doc, "description", source, default="")
    duration = _number(doc, "duration_s", source, positive=True)
    rate = _number(doc, "control_rate_hz", source, positive=True, default=1000.0)
    vehicle_path = None
    if "vehicle" in doc:
        vehicle_path = str(Path(source).parent / _string(doc, "vehicle", source))
        if not Path(vehicle_path).is_file():
            raise TaskError(
                f"{source}: 'vehicle' = {doc['vehicle']!r}: no such file "
                f"({vehicle_path}; relative paths start at the task file)"
            )

    w_init = f"{source} [initial]"
    initial = _table(doc, "initial", source, required=True)
    assert initial is not None
    _check_keys(initial, _INITIAL_KEYS, w_init)
    p0 = _vector(initial, "position_W_m", w_init, 3)
    R0 = rpy_to_rot(np.radians(_vector(initial, "rpy_deg", w_init, 3)))

    wall_t = _table(doc, "wall", source, required=False)
    wall = None if wall_t is None else _parse_wall(wall_t, f"{source} [wall]")
    contact_t = _table(doc, "contact", source, required=wall is not None)
    windows: tuple[tuple[float, float], ...]
    if contact_t is None:
        # Free flight: the contact parameters are never used; defaults keep Task total.
        contact, detection, windows = ContactParams(), ContactDetection(1.0, 0.3), ()
    else:
        contact, detection, windows = _parse_contact(contact_t, f"{source} [contact]")

    raw_wps = _get(doc, "waypoint", source)
    if not isinstance(raw_wps, list) or not raw_wps:
        raise TaskError(f"{source}: 'waypoint' must be one or more [[waypoint]] tables")
    t_list: list[float] = []
    p_list: list[Array] = []
    rpy_list: list[Array] = []
    wrench_list: list[Array] = []
    v_list: list[Array] = []
    zero3 = np.zeros(3)
    for i, wp in enumerate(raw_wps):
        where = f"{source} [[waypoint]] #{i}"
        if not isinstance(wp, dict):
            raise TaskError(f"{where}: must be a table, got {_type_name(wp)}")
        _check_keys(wp, _WAYPOINT_KEYS, where)
        t = _number(wp, "t_s", where, nonnegative=True)
        if t_list and not t > t_list[-1]:
            raise TaskError(
                f"{where}: 't_s' = {t} must be greater than the previous waypoint's {t_list[-1]} "
                "(waypoint times must increase strictly)"
            )
        if t > duration:
            raise TaskError(f"{where}: 't_s' = {t} lies after 'duration_s' = {duration}")
        t_list.append(t)
        p_list.append(_vector(wp, "position_W_m", where, 3))
        rpy_list.append(np.radians(_vector(wp, "rpy_deg", where, 3)))
        f = _vector(wp, "force_C_N", where, 3, default=zero3)
        m = _vector(wp, "torque_C_N_m", where, 3, default=zero3)
        if wall is None and (np.any(f != 0) or np.any(m != 0)):
            raise TaskError(f"{where}: a nonzero contact wrench needs a [wall]")
        if f[0] < 0:
            raise TaskError(f"{where}: 'force_C_N'[0] = {f[0]} < 0; a wall can only be pushed (f_x >= 0)")
        wrench_list.append(np.concatenate([f, m]))
        v_list.append(_vector(wp, "velocity_W_m_s", where, 3, default=zero3))
    if wall is None and windows:
        raise TaskError(f"{source} [contact]: 'windows_s' needs a [wall]")

    rpy = np.array(rpy_list)
    R = np.array([rpy_to_rot(r) for r in rpy])
    task = Task(
        name=name,
        description=description,
        duration_s=duration,
        wall=wall,
        contact=contact,
        detection=detection,
        waypoint_t_s=np.array(t_list),
        waypoint_p_W=np.array(p_list),
        waypoint_rpy_rad=rpy,
        waypoint_R_WB=R,
        waypoint_wrench_C=np.array(wrench_list),
        waypoint_v_W=np.array(v_list),
        contact_windows_s=windows,
        p0_W=p0,
        R0_WB=R0,
        control_rate_hz=rate,
        source=source,
        vehicle_path=vehicle_path,
    )
    try:
        task.reference()  # e.g. a > 180° turn between two waypoints
    except ValueError as exc:
        raise TaskError(f"{source}: {exc}") from exc
    return task


def load_task(name_or_path: str | Path) -> Task:
    """A shipped task by name ("unconstrained", "constrained", "push-and-slide") or a TOML file."""
    from sitl_models import data_path

    key = str(name_or_path)
    if isinstance(name_or_path, str) and key in TASK_FILES:
        path = data_path("tasks", TASK_FILES[key])
    else:
        path = Path(name_or_path)
        if path.suffix != ".toml" and not path.exists():
            raise TaskError(
                f"unknown task {key!r}; valid names: {', '.join(TASK_FILES)}, or a path to a .toml task file"
            )
    return parse_task(read_toml(path, "task file", TaskError), source=str(path))


def check_reachable(task: Task, vehicle: VehicleParams, margin: float = THRUST_MARGIN) -> None:
    """Refuse a task the vehicle cannot fly: at every waypoint's reference attitude (and the
    initial one), hovering at rest while applying the waypoint's contact wrench must keep every
    rotor inside [ω_min², ω_max²] shrunk by ``margin`` of its width at each end (the static
    allocation of :mod:`thex_sitl.model.allocation`, exact 1-D LP along the wrench). The error
    names the waypoint, the key, the number and the achievable maximum."""
    G = wrench_map_of(
        vehicle.c_f,
        vehicle.c_tau,
        vehicle.spin,
        vehicle.arm_length_m,
        vehicle.tilt_rad,
        vehicle.first_arm_azimuth_rad,
    )
    lo, hi = margin_box(vehicle.omega_min_rad_s**2, vehicle.omega_max_rad_s**2, margin)
    R_WC = np.eye(3) if task.wall is None else task.wall.R_WC
    pct = f"{100 * margin:g} %"
    who = f"vehicle {vehicle.name!r}"
    zero = np.zeros(6)
    poses = [(f"{task.source} [initial]", task.R0_WB, zero)]
    poses += [
        (f"{task.source} [[waypoint]] #{i}", task.waypoint_R_WB[i], task.waypoint_wrench_C[i])
        for i in range(len(task.waypoint_t_s))
    ]
    for where, R, w in poses:
        Gv = G_v_of(G, R)
        b0 = static_rhs(vehicle.mass_kg, R, vehicle.p_ee_B_m, R_WC, zero)
        rpy = np.round(np.degrees(rot_to_rpy(R)), 3).tolist()
        s_lo, s_hi = ray_interval(Gv, b0, np.zeros(6), lo, hi)
        if not s_lo <= 0.0 <= s_hi:
            raise TaskError(
                f"{where}: 'rpy_deg' = {rpy}: {who} cannot hover at this attitude "
                f"with every rotor inside its speed range less the {pct} thrust margin"
            )
        if not np.any(w != 0):
            continue
        b1 = static_rhs(0.0, R, vehicle.p_ee_B_m, R_WC, w)
        s_lo, s_hi = ray_interval(Gv, b0, b1, lo, hi)
        if s_hi < 1.0:
            f = np.round(w[:3], 4).tolist()
            cap = max(s_hi, 0.0)
            raise TaskError(
                f"{where}: 'force_C_N' = {f} N (torque_C_N_m = {np.round(w[3:], 4).tolist()}) is "
                f"out of reach of {who} at 'rpy_deg' = {rpy}: along this wrench it can push at "
                f"most {cap * float(np.linalg.norm(w[:3])):.3f} N ({100 * cap:.0f} % of the "
                f"reference) with every rotor inside its speed range less the {pct} thrust margin"
            )
