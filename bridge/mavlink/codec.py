"""Pure functions between the core's types and MAVLink messages: the ONLY code that knows NED/FRD.

Frames. The core uses W inertial z-up and B body FLU. On the wire everything is MAVLink's local
NED and body FRD. The project fixes the mapping as a rotation by π about x (so W is
"north-west-up" with x_W = north):

    W → NED:   x_N = x_W,  y_E = −y_W,  z_D = −z_W          T = diag(1, −1, −1)
    B (FLU) → FRD:  x_F = x_B,  y_R = −y_B,  z_D = −z_B      (the same T)

Hence R_NED_FRD = T R_WB T and, for quaternions (w, x, y, z), q_NED_FRD = (w, x, −y, −z)
(conjugating by a π-rotation about x flips the y and z components of the vector part). Vectors
in W or B map with T; the map is its own inverse. Wire units: m, m/s, rad, rad/s, m/s², N, N m
as float32; times in µs (uint64); ESC_STATUS carries rpm (int32) as MAVLink defines it.

The FT sample and the contact wrench are not re-framed: they are in the sensor frame S and the
contact frame C defined by the vehicle and task files (both processes load the same files).
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import numpy as np

from bridge.mavlink import fastcodec as F
from bridge.mavlink.hotpath import HotFrame, Layout
from thex_sitl.model.so3 import Array
from thex_sitl.types import Command, Measurement, SolveInfo

RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)
HIGHRES_IMU_FIELDS = 0x3F  # accel xyz 0x7 | gyro xyz 0x38
LEVELS = {"acc": 1, "jerk": 2}
LEVEL_NAMES = {1: "acc", 2: "jerk", 0: "none"}
QP_STATUS = {"solved": 0, "infeasible": 1, "max_iter": 2, "numerical_error": 3}
FLAG_CONTACT = 1
FLAG_SATURATED = 2
FT_VALID, FT_SATURATED, FT_SIMULATED = 1, 2, 4
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12


# ---------------------------------------------------------------- frames (W/B <-> NED/FRD)
def w_to_ned(v: Any) -> tuple[float, float, float]:
    """A vector in W (or B, FLU) to NED (or FRD): (x, −y, −z). Its own inverse."""
    return (float(v[0]), -float(v[1]), -float(v[2]))


ned_to_w = w_to_ned
flu_to_frd = w_to_ned
frd_to_flu = w_to_ned


def q_wb_to_ned_frd(q: Any) -> tuple[float, float, float, float]:
    """q_WB (w, x, y, z) → q_NED_FRD (w, x, −y, −z). Its own inverse."""
    return (float(q[0]), float(q[1]), -float(q[2]), -float(q[3]))


q_ned_frd_to_wb = q_wb_to_ned_frd


def _rotate(q: Any, v: Any) -> tuple[float, float, float]:
    """R(q) v for a unit quaternion (w, x, y, z), in plain floats."""
    w, x, y, z = (float(a) for a in q)
    vx, vy, vz = (float(a) for a in v)
    # t = 2 q_v × v ; v' = v + w t + q_v × t
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def _rotate_inv(q: Any, v: Any) -> tuple[float, float, float]:
    return _rotate((q[0], -q[1], -q[2], -q[3]), v)


def usec(t_s: float) -> int:
    """Seconds → integer µs (rounded, so k·dt maps to exact multiples)."""
    return round(t_s * 1e6)


# ---------------------------------------------------------------- plant side: Measurement → wire
ALL_STREAMS = (
    "ESC_STATUS",
    "FT_SAMPLE",
    "LOCAL_POSITION_NED",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "ODOMETRY",
    "HIGHRES_IMU",
)
# What the controller needs each period; HIGHRES_IMU last: it completes a period's measurement.
CONTROL_STREAMS = ("ESC_STATUS", "FT_SAMPLE", "ODOMETRY", "HIGHRES_IMU")


def telemetry_messages(
    d: ModuleType,
    meas: Measurement,
    time_usec: int,
    names: Any = ALL_STREAMS,
    origin_W: Any = (0.0, 0.0, 0.0),
) -> dict[str, Any]:
    """The telemetry messages of one measurement, keyed by MAVLink message name (only ``names``).

    Positions are local, as PX4's: relative to ``origin_W``, where the estimator initialised (a
    PX4 boots its EKF where the vehicle stands). ESC_STATUS is a list of two messages (index 0:
    rotors 0-3, index 4: rotors 4-5). FT_SAMPLE is present only when ``meas.ft_S`` is not None.
    """
    p_local_W = np.asarray(meas.p_W, dtype=float) - np.asarray(origin_W, dtype=float)
    q = q_wb_to_ned_frd(meas.q_WB)
    w = flu_to_frd(meas.gyro_B)
    boot_ms = (time_usec // 1000) & 0xFFFFFFFF
    out: dict[str, Any] = {}
    for name in names:
        if name == "HIGHRES_IMU":
            a = flu_to_frd(meas.accel_B)
            out[name] = d.MAVLink_highres_imu_message(
                time_usec,
                a[0],
                a[1],
                a[2],
                w[0],
                w[1],
                w[2],
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                25.0,
                HIGHRES_IMU_FIELDS,
                0,
            )
        elif name == "ATTITUDE_QUATERNION":
            out[name] = d.MAVLink_attitude_quaternion_message(
                boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0] * 4
            )
        elif name == "ODOMETRY":
            p = w_to_ned(p_local_W)
            v_frd = _rotate_inv(q, w_to_ned(meas.v_W))  # child frame body FRD, as PX4
            out[name] = d.MAVLink_odometry_message(
                time_usec,
                MAV_FRAME_LOCAL_NED,
                MAV_FRAME_BODY_FRD,
                p[0],
                p[1],
                p[2],
                list(q),
                v_frd[0],
                v_frd[1],
                v_frd[2],
                w[0],
                w[1],
                w[2],
                _NAN21,
                _NAN21,
                0,
                0,
                100,
            )
        elif name == "LOCAL_POSITION_NED":
            p = w_to_ned(p_local_W)
            v = w_to_ned(meas.v_W)
            out[name] = d.MAVLink_local_position_ned_message(boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        elif name == "ATTITUDE":
            out[name] = d.MAVLink_attitude_message(boot_ms, *_euler_frd(q), w[0], w[1], w[2])
        elif name == "ESC_STATUS":
            out[name] = esc_messages(d, meas.omega_rad_s, time_usec)
        elif name == "FT_SAMPLE" and meas.ft_S is not None:
            out[name] = ft_message(d, meas.ft_S, time_usec)
    return out


_NAN21 = [math.nan] * 21


def esc_messages(d: ModuleType, omega_rad_s: Any, time_usec: int) -> list[Any]:
    rpm = [round(float(o) * RAD_S_TO_RPM) for o in omega_rad_s] + [0, 0]
    z = [0.0] * 4
    return [
        d.MAVLink_esc_status_message(0, time_usec, rpm[0:4], z, z),
        d.MAVLink_esc_status_message(4, time_usec, rpm[4:8], z, z),
    ]


def ft_message(d: ModuleType, ft_S: Any, time_usec: int, simulated: bool = True) -> Any:
    status = FT_VALID | (FT_SIMULATED if simulated else 0)
    return d.MAVLink_ft_sample_message(
        time_usec, [float(x) for x in ft_S[:3]], [float(x) for x in ft_S[3:6]], 0, status
    )


def truth_message(
    d: ModuleType,
    time_usec: int,
    p_W: Any,
    v_W: Any,
    q_WB: Any,
    w_B: Any,
    omega_rad_s: Any,
    wrench_C: Any,
    in_contact: bool,
) -> Any:
    return d.MAVLink_sim_ground_truth_message(
        time_usec,
        list(w_to_ned(p_W)),
        list(w_to_ned(v_W)),
        list(q_wb_to_ned_frd(q_WB)),
        list(flu_to_frd(w_B)),
        [float(x) for x in omega_rad_s],
        [float(x) for x in wrench_C],
        int(bool(in_contact)),
    )


def _euler_frd(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


# ---------------------------------------------------------------- hot path: wire-order values
# The per-period messages, (field, count) in MAVLink 2 wire order (fields sorted by type size,
# extensions last). bridge.mavlink.hotpath.Layout checks each against the generated dialect at start-up;
# the encoders below and Telemetry's decoder index their flat tuples through HOT_INDEX.
HOT_WIRE: dict[str, tuple[tuple[str, int], ...]] = {
    "HIGHRES_IMU": (
        ("time_usec", 1),
        ("xacc", 1),
        ("yacc", 1),
        ("zacc", 1),
        ("xgyro", 1),
        ("ygyro", 1),
        ("zgyro", 1),
        ("xmag", 1),
        ("ymag", 1),
        ("zmag", 1),
        ("abs_pressure", 1),
        ("diff_pressure", 1),
        ("pressure_alt", 1),
        ("temperature", 1),
        ("fields_updated", 1),
        ("id", 1),
    ),
    "ODOMETRY": (
        ("time_usec", 1),
        ("x", 1),
        ("y", 1),
        ("z", 1),
        ("q", 4),
        ("vx", 1),
        ("vy", 1),
        ("vz", 1),
        ("rollspeed", 1),
        ("pitchspeed", 1),
        ("yawspeed", 1),
        ("pose_covariance", 21),
        ("velocity_covariance", 21),
        ("frame_id", 1),
        ("child_frame_id", 1),
        ("reset_counter", 1),
        ("estimator_type", 1),
        ("quality", 1),
    ),
    "ESC_STATUS": (("time_usec", 1), ("rpm", 4), ("voltage", 4), ("current", 4), ("index", 1)),
    "FT_SAMPLE": (("time_usec", 1), ("force", 3), ("torque", 3), ("frame", 1), ("status", 1)),
    "SIM_GROUND_TRUTH": (
        ("time_usec", 1),
        ("position", 3),
        ("velocity", 3),
        ("q", 4),
        ("angular_velocity", 3),
        ("omega", 6),
        ("contact_wrench", 6),
        ("in_contact", 1),
    ),
    "ATTITUDE": (
        ("time_boot_ms", 1),
        ("roll", 1),
        ("pitch", 1),
        ("yaw", 1),
        ("rollspeed", 1),
        ("pitchspeed", 1),
        ("yawspeed", 1),
    ),
    "ATTITUDE_QUATERNION": (
        ("time_boot_ms", 1),
        ("q1", 1),
        ("q2", 1),
        ("q3", 1),
        ("q4", 1),
        ("rollspeed", 1),
        ("pitchspeed", 1),
        ("yawspeed", 1),
        ("repr_offset_q", 4),
    ),
    "LOCAL_POSITION_NED": (
        ("time_boot_ms", 1),
        ("x", 1),
        ("y", 1),
        ("z", 1),
        ("vx", 1),
        ("vy", 1),
        ("vz", 1),
    ),
    "PROPELLER_SPEED_SETPOINT": (
        ("time_usec", 1),
        ("seq", 1),
        ("omega", 6),
        ("target_system", 1),
        ("target_component", 1),
        ("level", 1),
        ("flags", 1),
    ),
    "CONTROLLER_STATUS": (
        ("time_usec", 1),
        ("solve_time_us", 1),
        ("eq_residual", 1),
        ("fault_flags", 1),
        ("iterations", 1),
        ("qp_status", 1),
        ("level", 1),
    ),
    # px4-sim ⇄ PX4's simulator_mavlink, every simulation step (bridge/px4/simulator.py)
    "HIL_SENSOR": (
        ("time_usec", 1),
        ("xacc", 1),
        ("yacc", 1),
        ("zacc", 1),
        ("xgyro", 1),
        ("ygyro", 1),
        ("zgyro", 1),
        ("xmag", 1),
        ("ymag", 1),
        ("zmag", 1),
        ("abs_pressure", 1),
        ("diff_pressure", 1),
        ("pressure_alt", 1),
        ("temperature", 1),
        ("fields_updated", 1),
        ("id", 1),
    ),
    "HIL_GPS": (
        ("time_usec", 1),
        ("lat", 1),
        ("lon", 1),
        ("alt", 1),
        ("eph", 1),
        ("epv", 1),
        ("vel", 1),
        ("vn", 1),
        ("ve", 1),
        ("vd", 1),
        ("cog", 1),
        ("fix_type", 1),
        ("satellites_visible", 1),
        ("id", 1),
        ("yaw", 1),
    ),
    "HIL_STATE_QUATERNION": (
        ("time_usec", 1),
        ("attitude_quaternion", 4),
        ("rollspeed", 1),
        ("pitchspeed", 1),
        ("yawspeed", 1),
        ("lat", 1),
        ("lon", 1),
        ("alt", 1),
        ("vx", 1),
        ("vy", 1),
        ("vz", 1),
        ("ind_airspeed", 1),
        ("true_airspeed", 1),
        ("xacc", 1),
        ("yacc", 1),
        ("zacc", 1),
    ),
    "HIL_ACTUATOR_CONTROLS": (("time_usec", 1), ("flags", 1), ("controls", 16), ("mode", 1)),
}


def _hot_index(fields: tuple[tuple[str, int], ...]) -> dict[str, int]:
    """Field name → position of its first value in the flat wire-order tuple."""
    out, i = {}, 0
    for name, n in fields:
        out[name] = i
        i += n
    return out


HOT_INDEX = {name: _hot_index(f) for name, f in HOT_WIRE.items()}
_Z4 = (0.0, 0.0, 0.0, 0.0)


_LAYOUTS: dict[int, dict[str, Layout]] = {}


def hot_layouts(d: ModuleType) -> dict[str, Layout]:
    """The hot messages' layouts in dialect ``d`` (checked against HOT_WIRE; cached)."""
    lays = _LAYOUTS.get(id(d))
    if lays is None:
        lays = {n: Layout(d.mavlink_map[getattr(d, f"MAVLINK_MSG_ID_{n}")], f) for n, f in HOT_WIRE.items()}
        _LAYOUTS[id(d)] = lays
    return lays


def telemetry_values(
    meas: Measurement, time_usec: int, names: Any = ALL_STREAMS, origin_W: Any = (0.0, 0.0, 0.0)
) -> list[tuple[str, tuple[Any, ...]]]:
    """:func:`telemetry_messages` for the hot path: ``(name, flat wire-order values)`` in the
    order of ``names`` (ESC_STATUS as two items), the same numbers pymavlink would pack.
    (Plain floats via ``tolist``: indexing numpy arrays element by element costs more than
    the framing.)"""
    px, py, pz = _floats(meas.p_W)
    ox, oy, oz = origin_W
    p_ned = (px - ox, -(py - oy), -(pz - oz))  # local, as PX4's
    qw, qx, qy, qz = _floats(meas.q_WB)
    q = (qw, qx, -qy, -qz)
    gx, gy, gz = _floats(meas.gyro_B)
    w = (gx, -gy, -gz)
    boot_ms = (time_usec // 1000) & 0xFFFFFFFF
    out: list[tuple[str, tuple[Any, ...]]] = []
    for name in names:
        if name == "HIGHRES_IMU":
            ax, ay, az = _floats(meas.accel_B)
            out.append(
                (
                    name,
                    (time_usec, ax, -ay, -az, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0, HIGHRES_IMU_FIELDS, 0),
                )
            )
        elif name == "ATTITUDE_QUATERNION":
            out.append((name, (boot_ms, *q, *w, *_Z4)))
        elif name == "ODOMETRY":
            v_frd = _rotate_inv(q, w_to_ned(_floats(meas.v_W)))  # child frame body FRD, as PX4
            out.append(
                (
                    name,
                    (
                        time_usec,
                        *p_ned,
                        *q,
                        *v_frd,
                        *w,
                        *_NAN21,
                        *_NAN21,
                        MAV_FRAME_LOCAL_NED,
                        MAV_FRAME_BODY_FRD,
                        0,
                        0,
                        100,
                    ),
                )
            )
        elif name == "LOCAL_POSITION_NED":
            out.append((name, (boot_ms, *p_ned, *w_to_ned(_floats(meas.v_W)))))
        elif name == "ATTITUDE":
            out.append((name, (boot_ms, *_euler_frd(q), *w)))
        elif name == "ESC_STATUS":
            rpm = [round(x * RAD_S_TO_RPM) for x in _floats(meas.omega_rad_s)] + [0, 0]
            out.append((name, (time_usec, *rpm[0:4], *_Z4, *_Z4, 0)))
            out.append((name, (time_usec, *rpm[4:8], *_Z4, *_Z4, 4)))
        elif name == "FT_SAMPLE" and meas.ft_S is not None:
            out.append((name, ft_values(meas.ft_S, time_usec)))
    return out


def _floats(a: Any) -> list[float]:
    """A vector as plain Python floats (numpy's tolist; lists and tuples pass through float)."""
    return a.tolist() if isinstance(a, np.ndarray) else [float(x) for x in a]


def ft_values(ft_S: Any, time_usec: int, simulated: bool = True) -> tuple[Any, ...]:
    status = FT_VALID | (FT_SIMULATED if simulated else 0)
    return (time_usec, *_floats(ft_S)[:6], 0, status)


def truth_values(
    time_usec: int, p_W: Any, v_W: Any, q_WB: Any, w_B: Any, omega_rad_s: Any, wrench_C: Any, in_contact: bool
) -> tuple[str, tuple[Any, ...]]:
    """:func:`truth_message` for the hot path."""
    px, py, pz = _floats(p_W)
    vx, vy, vz = _floats(v_W)
    qw, qx, qy, qz = _floats(q_WB)
    wx, wy, wz = _floats(w_B)
    return (
        "SIM_GROUND_TRUTH",
        (
            time_usec,
            px,
            -py,
            -pz,
            vx,
            -vy,
            -vz,
            qw,
            qx,
            -qy,
            -qz,
            wx,
            -wy,
            -wz,
            *_floats(omega_rad_s),
            *_floats(wrench_C),
            int(bool(in_contact)),
        ),
    )


def setpoint_values(
    cmd: Command | None,
    omega_rad_s: Any,
    seq: int,
    time_usec: int,
    target_system: int = 1,
    target_component: int = 1,
) -> tuple[str, tuple[Any, ...]]:
    """:func:`setpoint_message` for the hot path."""
    level = LEVELS.get(cmd.level, 0) if cmd is not None else 0
    flags = 0
    if cmd is not None:
        flags = (FLAG_CONTACT if cmd.in_contact else 0) | (FLAG_SATURATED if cmd.saturated else 0)
    return (
        "PROPELLER_SPEED_SETPOINT",
        (time_usec, seq & 0xFFFFFFFF, *_floats(omega_rad_s), target_system, target_component, level, flags),
    )


def status_values(cmd: Command, time_usec: int, extra_faults: int = 0) -> tuple[str, tuple[Any, ...]]:
    """:func:`status_message` for the hot path."""
    info = cmd.info
    faults = extra_faults | (0 if info.ok else 1) | (2 if cmd.saturated else 0)
    return (
        "CONTROLLER_STATUS",
        (
            time_usec,
            float(info.build_time_us + info.solve_time_us),
            float(info.eq_residual),
            faults,
            min(int(info.iterations), 65535),
            qp_status_code(info.status),
            LEVELS.get(cmd.level, 0),
        ),
    )


# ------------------------------------------------------------ controller side: wire → Measurement
_FOLD = {
    "HIGHRES_IMU": F.K_IMU,
    "ODOMETRY": F.K_ODOM,
    "ESC_STATUS": F.K_ESC,
    "FT_SAMPLE": F.K_FT,
    "SIM_GROUND_TRUTH": F.K_TRUTH,
}


class Telemetry:
    """Latest decoded telemetry, core frames and units (mutable accumulator, no I/O).

    The values live in two arrays (``_f`` float64, ``_i`` int64 times and flags; layout in
    :mod:`bridge.mavlink.fastcodec`) that hot frames are folded into by a compiled kernel, straight from
    the received datagram; the attributes (``imu_usec``, ``p_W``, ``omega_rad_s``, ``truth``, ...)
    read and write the same arrays. ``omega_rad_s``, ``ft_S`` and ``truth`` are None until a
    sample of theirs arrived (or was set)."""

    def __init__(self, origin_W: Any = (0.0, 0.0, 0.0)) -> None:
        self._f = np.zeros(F.NF)
        self._i = np.zeros(F.NI, np.int64)
        self._i[[F.I_IMU, F.I_ODOM, F.I_ESC, F.I_FT, F.I_TRUTH]] = -1
        self._f[F.F_ACCEL + 2] = 9.81
        self._f[F.F_Q] = 1.0
        self._truth: dict[str, Any] | None = None  # the dict of the current truth (cached)
        # The autopilot's local origin in W (positions are local, as the autopilot sends them):
        # a PX4 starts its local frame where its estimator initialised, not at W's origin.
        self.origin_W = origin_W

    # --- attributes over the arrays (the types the dataclass fields had)
    @property
    def origin_W(self) -> tuple[float, float, float]:
        return self._origin_t

    @origin_W.setter
    def origin_W(self, v: Any) -> None:
        self._origin_t = (float(v[0]), float(v[1]), float(v[2]))
        self._origin = np.array(self._origin_t)

    @property
    def imu_usec(self) -> int:
        return int(self._i[F.I_IMU])

    @imu_usec.setter
    def imu_usec(self, v: int) -> None:
        self._i[F.I_IMU] = v

    @property
    def odom_usec(self) -> int:
        return int(self._i[F.I_ODOM])

    @odom_usec.setter
    def odom_usec(self, v: int) -> None:
        self._i[F.I_ODOM] = v

    @property
    def esc_usec(self) -> int:
        return int(self._i[F.I_ESC])

    @esc_usec.setter
    def esc_usec(self, v: int) -> None:
        self._i[F.I_ESC] = v

    @property
    def ft_usec(self) -> int:
        return int(self._i[F.I_FT])

    @ft_usec.setter
    def ft_usec(self, v: int) -> None:
        self._i[F.I_FT] = v

    @property
    def truth_usec(self) -> int:
        return int(self._i[F.I_TRUTH])

    @truth_usec.setter
    def truth_usec(self, v: int) -> None:
        self._i[F.I_TRUTH] = v

    @property
    def accel_B(self) -> tuple[float, float, float]:
        return tuple(self._f[F.F_ACCEL : F.F_ACCEL + 3].tolist())

    @accel_B.setter
    def accel_B(self, v: tuple[float, float, float]) -> None:
        self._f[F.F_ACCEL : F.F_ACCEL + 3] = v

    @property
    def gyro_B(self) -> tuple[float, float, float]:
        return tuple(self._f[F.F_GYRO : F.F_GYRO + 3].tolist())

    @gyro_B.setter
    def gyro_B(self, v: tuple[float, float, float]) -> None:
        self._f[F.F_GYRO : F.F_GYRO + 3] = v

    @property
    def p_W(self) -> tuple[float, float, float]:
        return tuple(self._f[F.F_P : F.F_P + 3].tolist())

    @p_W.setter
    def p_W(self, v: tuple[float, float, float]) -> None:
        self._f[F.F_P : F.F_P + 3] = v

    @property
    def v_W(self) -> tuple[float, float, float]:
        return tuple(self._f[F.F_V : F.F_V + 3].tolist())

    @v_W.setter
    def v_W(self, v: tuple[float, float, float]) -> None:
        self._f[F.F_V : F.F_V + 3] = v

    @property
    def q_WB(self) -> tuple[float, float, float, float]:
        return tuple(self._f[F.F_Q : F.F_Q + 4].tolist())

    @q_WB.setter
    def q_WB(self, v: tuple[float, float, float, float]) -> None:
        self._f[F.F_Q : F.F_Q + 4] = v

    @property
    def omega_rad_s(self) -> list[float] | None:
        return self._f[F.F_OMEGA : F.F_OMEGA + 6].tolist() if self._i[F.I_HAS_ESC] else None

    @omega_rad_s.setter
    def omega_rad_s(self, v: Any) -> None:
        self._i[F.I_HAS_ESC] = v is not None
        if v is not None:
            self._f[F.F_OMEGA : F.F_OMEGA + 6] = v

    @property
    def ft_S(self) -> tuple[float, ...] | None:
        return tuple(self._f[F.F_FT : F.F_FT + 6].tolist()) if self._i[F.I_HAS_FT] else None

    @ft_S.setter
    def ft_S(self, v: Any) -> None:
        self._i[F.I_HAS_FT] = v is not None
        if v is not None:
            self._f[F.F_FT : F.F_FT + 6] = v

    @property
    def truth(self) -> dict[str, Any] | None:
        if not self._i[F.I_HAS_TRUTH]:
            return None
        if self._truth is None:
            v = self._f.tolist()
            self._truth = {
                "p_W": tuple(v[F.F_TP : F.F_TP + 3]),
                "v_W": tuple(v[F.F_TV : F.F_TV + 3]),
                "q_WB": tuple(v[F.F_TQ : F.F_TQ + 4]),
                "w_B": tuple(v[F.F_TW : F.F_TW + 3]),
                "omega_rad_s": tuple(v[F.F_TOMEGA : F.F_TOMEGA + 6]),
                "wrench_C": tuple(v[F.F_TWRENCH : F.F_TWRENCH + 6]),
                "in_contact": bool(v[F.F_TCONTACT]),
            }
        return self._truth

    @truth.setter
    def truth(self, t: dict[str, Any] | None) -> None:
        self._truth = None
        self._i[F.I_HAS_TRUTH] = t is not None
        if t is not None:
            f = self._f
            f[F.F_TP : F.F_TP + 3] = t["p_W"]
            f[F.F_TV : F.F_TV + 3] = t["v_W"]
            f[F.F_TQ : F.F_TQ + 4] = t["q_WB"]
            f[F.F_TW : F.F_TW + 3] = t["w_B"]
            f[F.F_TOMEGA : F.F_TOMEGA + 6] = t["omega_rad_s"]
            f[F.F_TWRENCH : F.F_TWRENCH + 6] = t["wrench_C"]
            f[F.F_TCONTACT] = 1.0 if t["in_contact"] else 0.0

    def truth_arrays(self) -> tuple[Array, Array, Array, Array, Array, bool]:
        """The latest ground truth as fresh arrays: p_W, v_W, q_WB, ω (rad/s), contact wrench,
        in contact (a sample of it must have arrived)."""
        f = self._f
        return (
            f[F.F_TP : F.F_TP + 3].copy(),
            f[F.F_TV : F.F_TV + 3].copy(),
            f[F.F_TQ : F.F_TQ + 4].copy(),
            f[F.F_TOMEGA : F.F_TOMEGA + 6].copy(),
            f[F.F_TWRENCH : F.F_TWRENCH + 6].copy(),
            bool(f[F.F_TCONTACT]),
        )

    def update(self, msg: Any) -> str:
        """Fold one message in; return its type name."""
        if type(msg) is HotFrame:
            name = msg._layout.name
            kind = _FOLD.get(name)
            if kind is not None:
                F.fold(self._f, self._i, msg._data, msg._off, kind)
                if kind == F.K_TRUTH:
                    self._truth = None
            return name
        t = msg.get_type()
        if t == "HIGHRES_IMU":
            self.imu_usec = int(msg.time_usec)
            self.accel_B = frd_to_flu((msg.xacc, msg.yacc, msg.zacc))
            self.gyro_B = frd_to_flu((msg.xgyro, msg.ygyro, msg.zgyro))
        elif t == "ODOMETRY":
            self.odom_usec, self.p_W, self.v_W, self.q_WB = decode_odometry(msg)
        elif t == "ESC_STATUS":
            self._esc(int(msg.index), msg.rpm, int(msg.time_usec))
        elif t == "FT_SAMPLE":
            self.ft_usec, self.ft_S = decode_ft(msg)
        elif t == "SIM_GROUND_TRUTH":
            self.truth_usec = int(msg.time_usec)
            self.truth = decode_truth(msg)
        return t

    def _esc(self, base: int, rpm: Any, time_usec: int) -> None:
        om = self.omega_rad_s
        if om is None:
            om = [0.0] * 6
        for i, r in enumerate(rpm):
            if base + i < 6:
                om[base + i] = float(r) / RAD_S_TO_RPM
        self.omega_rad_s = om
        self.esc_usec = time_usec

    def update_values(self, t: str, v: tuple[Any, ...]) -> str:
        """:meth:`update` from a hot frame's flat wire-order values (the same numbers)."""
        if t == "HIGHRES_IMU":
            self.imu_usec = int(v[0])
            self.accel_B = frd_to_flu(v[1:4])
            self.gyro_B = frd_to_flu(v[4:7])
        elif t == "ODOMETRY":
            q_ned = v[4:8]
            vel = v[8:11]
            if v[_ODO_CHILD] == MAV_FRAME_BODY_FRD:
                vel = _rotate(q_ned, vel)
            self.odom_usec, self.p_W = int(v[0]), ned_to_w(v[1:4])
            self.v_W, self.q_WB = ned_to_w(vel), q_ned_frd_to_wb(q_ned)
        elif t == "ESC_STATUS":
            self._esc(int(v[_ESC_INDEX]), v[1:5], int(v[0]))
        elif t == "FT_SAMPLE":
            self.ft_usec, self.ft_S = int(v[0]), tuple(v[1:7])
        elif t == "SIM_GROUND_TRUTH":
            self.truth_usec = int(v[0])
            self.truth = {
                "p_W": ned_to_w(v[1:4]),
                "v_W": ned_to_w(v[4:7]),
                "q_WB": q_ned_frd_to_wb(v[7:11]),
                "w_B": frd_to_flu(v[11:14]),
                "omega_rad_s": tuple(v[14:20]),
                "wrench_C": tuple(v[20:26]),
                "in_contact": bool(v[26]),
            }
        return t

    def set_ft(self, time_usec: int, ft_S: tuple[float, ...]) -> None:
        self.ft_usec, self.ft_S = time_usec, ft_S

    def measurement(self, use_ft: bool = True) -> Measurement:
        """The Measurement at the IMU time (the IMU sample completes a control period). Its
        arrays are disjoint views of one copy of the telemetry (one allocation, not eight)."""
        f, i = self._f[: F.F_TP].copy(), self._i
        return Measurement(
            t_s=int(i[F.I_IMU]) * 1e-6,
            p_W=f[F.F_P : F.F_P + 3] + self._origin,
            v_W=f[F.F_V : F.F_V + 3],
            q_WB=f[F.F_Q : F.F_Q + 4],
            gyro_B=f[F.F_GYRO : F.F_GYRO + 3],
            accel_B=f[F.F_ACCEL : F.F_ACCEL + 3],
            omega_rad_s=f[F.F_OMEGA : F.F_OMEGA + 6] if i[F.I_HAS_ESC] else np.zeros(6),
            ft_S=f[F.F_FT : F.F_FT + 6] if (use_ft and i[F.I_HAS_FT]) else None,
        )


_ODO_CHILD = HOT_INDEX["ODOMETRY"]["child_frame_id"]
_ESC_INDEX = HOT_INDEX["ESC_STATUS"]["index"]
assert HOT_INDEX["SIM_GROUND_TRUTH"]["in_contact"] == 26 and HOT_INDEX["ODOMETRY"]["vx"] == 8


def decode_odometry(
    msg: Any,
) -> tuple[int, tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float]]:
    """ODOMETRY (frame LOCAL_NED; velocity in BODY_FRD or LOCAL_NED) → (µs, p_W, v_W, q_WB)."""
    q_ned = (msg.q[0], msg.q[1], msg.q[2], msg.q[3])
    v = (msg.vx, msg.vy, msg.vz)
    v_ned = _rotate(q_ned, v) if msg.child_frame_id == MAV_FRAME_BODY_FRD else v
    return (int(msg.time_usec), ned_to_w((msg.x, msg.y, msg.z)), ned_to_w(v_ned), q_ned_frd_to_wb(q_ned))


def decode_ft(msg: Any) -> tuple[int, tuple[float, ...]]:
    return int(msg.time_usec), (*msg.force, *msg.torque)


def decode_truth(msg: Any) -> dict[str, Any]:
    return {
        "p_W": ned_to_w(msg.position),
        "v_W": ned_to_w(msg.velocity),
        "q_WB": q_ned_frd_to_wb(msg.q),
        "w_B": frd_to_flu(msg.angular_velocity),
        "omega_rad_s": tuple(msg.omega),
        "wrench_C": tuple(msg.contact_wrench),
        "in_contact": bool(msg.in_contact),
    }


# ---------------------------------------------------------------- commands
def setpoint_message(
    d: ModuleType,
    cmd: Command | None,
    omega_rad_s: Any,
    seq: int,
    time_usec: int,
    target_system: int = 1,
    target_component: int = 1,
) -> Any:
    """PROPELLER_SPEED_SETPOINT from a Command (or from bare speeds with level NONE)."""
    level = LEVELS.get(cmd.level, 0) if cmd is not None else 0
    flags = 0
    if cmd is not None:
        flags = (FLAG_CONTACT if cmd.in_contact else 0) | (FLAG_SATURATED if cmd.saturated else 0)
    return d.MAVLink_propeller_speed_setpoint_message(
        time_usec,
        seq & 0xFFFFFFFF,
        [float(x) for x in omega_rad_s],
        target_system,
        target_component,
        level,
        flags,
    )


def omega_from_setpoint(msg: Any) -> Array:
    return np.array(msg.omega, dtype=float)


def command_from_setpoint(msg: Any) -> Command:
    """The Command a setpoint carries (solver report unknown on this side: status "remote")."""
    return Command(
        msg.time_usec * 1e-6,
        omega_from_setpoint(msg),
        LEVEL_NAMES.get(msg.level, "none"),
        SolveInfo("remote", 0, 0.0, 0.0),
        bool(msg.flags & FLAG_CONTACT),
        bool(msg.flags & FLAG_SATURATED),
    )


def qp_status_code(status: str) -> int:
    if status in QP_STATUS:
        return QP_STATUS[status]
    return 4 if status.startswith(("hold_previous", "hover_allocation", "fallback")) else 5


def status_message(d: ModuleType, cmd: Command, time_usec: int, extra_faults: int = 0) -> Any:
    info = cmd.info
    faults = extra_faults | (0 if info.ok else 1) | (2 if cmd.saturated else 0)
    return d.MAVLink_controller_status_message(
        time_usec,
        float(info.build_time_us + info.solve_time_us),
        float(info.eq_residual),
        faults,
        min(int(info.iterations), 65535),
        qp_status_code(info.status),
        LEVELS.get(cmd.level, 0),
    )
