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
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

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
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _rotate_inv(q: Any, v: Any) -> tuple[float, float, float]:
    return _rotate((q[0], -q[1], -q[2], -q[3]), v)


def usec(t_s: float) -> int:
    """Seconds → integer µs (rounded, so k·dt maps to exact multiples)."""
    return round(t_s * 1e6)


# ---------------------------------------------------------------- plant side: Measurement → wire
ALL_STREAMS = ("ESC_STATUS", "FT_SAMPLE", "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION",
               "ODOMETRY", "HIGHRES_IMU")
# What the controller needs each period; HIGHRES_IMU last: it completes a period's measurement.
CONTROL_STREAMS = ("ESC_STATUS", "FT_SAMPLE", "ODOMETRY", "HIGHRES_IMU")


def telemetry_messages(d: ModuleType, meas: Measurement, time_usec: int,
                       names: Any = ALL_STREAMS, origin_W: Any = (0.0, 0.0, 0.0)) -> dict[str, Any]:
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
                time_usec, a[0], a[1], a[2], w[0], w[1], w[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0,
                HIGHRES_IMU_FIELDS, 0)
        elif name == "ATTITUDE_QUATERNION":
            out[name] = d.MAVLink_attitude_quaternion_message(
                boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0] * 4)
        elif name == "ODOMETRY":
            p = w_to_ned(p_local_W)
            v_frd = _rotate_inv(q, w_to_ned(meas.v_W))  # child frame body FRD, as PX4
            out[name] = d.MAVLink_odometry_message(
                time_usec, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, p[0], p[1], p[2], list(q),
                v_frd[0], v_frd[1], v_frd[2], w[0], w[1], w[2], _NAN21, _NAN21, 0, 0, 100)
        elif name == "LOCAL_POSITION_NED":
            p = w_to_ned(p_local_W)
            v = w_to_ned(meas.v_W)
            out[name] = d.MAVLink_local_position_ned_message(boot_ms, p[0], p[1], p[2], v[0], v[1],
                                                             v[2])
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
    return [d.MAVLink_esc_status_message(0, time_usec, rpm[0:4], z, z),
            d.MAVLink_esc_status_message(4, time_usec, rpm[4:8], z, z)]


def ft_message(d: ModuleType, ft_S: Any, time_usec: int, simulated: bool = True) -> Any:
    status = FT_VALID | (FT_SIMULATED if simulated else 0)
    return d.MAVLink_ft_sample_message(time_usec, [float(x) for x in ft_S[:3]],
                                       [float(x) for x in ft_S[3:6]], 0, status)


def truth_message(d: ModuleType, time_usec: int, p_W: Any, v_W: Any, q_WB: Any, w_B: Any,
                  omega_rad_s: Any, wrench_C: Any, in_contact: bool) -> Any:
    return d.MAVLink_sim_ground_truth_message(
        time_usec, list(w_to_ned(p_W)), list(w_to_ned(v_W)), list(q_wb_to_ned_frd(q_WB)),
        list(flu_to_frd(w_B)), [float(x) for x in omega_rad_s], [float(x) for x in wrench_C],
        int(bool(in_contact)))


def _euler_frd(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


# ------------------------------------------------------------ controller side: wire → Measurement
@dataclass
class Telemetry:
    """Latest decoded telemetry, core frames and units (mutable accumulator, no I/O)."""

    imu_usec: int = -1
    accel_B: tuple[float, float, float] = (0.0, 0.0, 9.81)
    gyro_B: tuple[float, float, float] = (0.0, 0.0, 0.0)
    odom_usec: int = -1
    p_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    v_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_WB: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    esc_usec: int = -1
    omega_rad_s: list[float] | None = None
    ft_usec: int = -1
    ft_S: tuple[float, ...] | None = None
    truth_usec: int = -1
    truth: dict[str, Any] | None = None
    # The autopilot's local origin in W (positions above are local, as the autopilot sends them):
    # a PX4 starts its local frame where its estimator initialised, not at W's origin.
    origin_W: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def update(self, msg: Any) -> str:
        """Fold one message in; return its type name."""
        t = msg.get_type()
        if t == "HIGHRES_IMU":
            self.imu_usec = int(msg.time_usec)
            self.accel_B = frd_to_flu((msg.xacc, msg.yacc, msg.zacc))
            self.gyro_B = frd_to_flu((msg.xgyro, msg.ygyro, msg.zgyro))
        elif t == "ODOMETRY":
            self.odom_usec, self.p_W, self.v_W, self.q_WB = decode_odometry(msg)
        elif t == "ESC_STATUS":
            if self.omega_rad_s is None:
                self.omega_rad_s = [0.0] * 6
            base = int(msg.index)
            for i, r in enumerate(msg.rpm):
                if base + i < 6:
                    self.omega_rad_s[base + i] = float(r) / RAD_S_TO_RPM
            self.esc_usec = int(msg.time_usec)
        elif t == "FT_SAMPLE":
            self.ft_usec, self.ft_S = decode_ft(msg)
        elif t == "SIM_GROUND_TRUTH":
            self.truth_usec = int(msg.time_usec)
            self.truth = decode_truth(msg)
        return t

    def set_ft(self, time_usec: int, ft_S: tuple[float, ...]) -> None:
        self.ft_usec, self.ft_S = time_usec, ft_S

    def measurement(self, use_ft: bool = True) -> Measurement:
        """The Measurement at the IMU time (the IMU sample completes a control period)."""
        om = self.omega_rad_s if self.omega_rad_s is not None else [0.0] * 6
        return Measurement(
            t_s=self.imu_usec * 1e-6, p_W=np.add(self.p_W, self.origin_W), v_W=np.array(self.v_W),
            q_WB=np.array(self.q_WB), gyro_B=np.array(self.gyro_B),
            accel_B=np.array(self.accel_B), omega_rad_s=np.array(om),
            ft_S=np.array(self.ft_S) if (use_ft and self.ft_S is not None) else None)


def decode_odometry(msg: Any) -> tuple[int, tuple[float, float, float], tuple[float, float, float],
                                       tuple[float, float, float, float]]:
    """ODOMETRY (frame LOCAL_NED; velocity in BODY_FRD or LOCAL_NED) → (µs, p_W, v_W, q_WB)."""
    q_ned = (msg.q[0], msg.q[1], msg.q[2], msg.q[3])
    v = (msg.vx, msg.vy, msg.vz)
    v_ned = _rotate(q_ned, v) if msg.child_frame_id == MAV_FRAME_BODY_FRD else v
    return (int(msg.time_usec), ned_to_w((msg.x, msg.y, msg.z)), ned_to_w(v_ned),
            q_ned_frd_to_wb(q_ned))


def decode_ft(msg: Any) -> tuple[int, tuple[float, ...]]:
    return int(msg.time_usec), (*msg.force, *msg.torque)


def decode_truth(msg: Any) -> dict[str, Any]:
    return {"p_W": ned_to_w(msg.position), "v_W": ned_to_w(msg.velocity),
            "q_WB": q_ned_frd_to_wb(msg.q), "w_B": frd_to_flu(msg.angular_velocity),
            "omega_rad_s": tuple(msg.omega), "wrench_C": tuple(msg.contact_wrench),
            "in_contact": bool(msg.in_contact)}


# ---------------------------------------------------------------- commands
def setpoint_message(d: ModuleType, cmd: Command | None, omega_rad_s: Any, seq: int,
                     time_usec: int, target_system: int = 1, target_component: int = 1) -> Any:
    """PROPELLER_SPEED_SETPOINT from a Command (or from bare speeds with level NONE)."""
    level = LEVELS.get(cmd.level, 0) if cmd is not None else 0
    flags = 0
    if cmd is not None:
        flags = (FLAG_CONTACT if cmd.in_contact else 0) | (FLAG_SATURATED if cmd.saturated else 0)
    return d.MAVLink_propeller_speed_setpoint_message(
        time_usec, seq & 0xFFFFFFFF, [float(x) for x in omega_rad_s], target_system,
        target_component, level, flags)


def omega_from_setpoint(msg: Any) -> Array:
    return np.array(msg.omega, dtype=float)


def command_from_setpoint(msg: Any) -> Command:
    """The Command a setpoint carries (solver report unknown on this side: status "remote")."""
    return Command(msg.time_usec * 1e-6, omega_from_setpoint(msg),
                   LEVEL_NAMES.get(msg.level, "none"),
                   SolveInfo("remote", 0, 0.0, 0.0), bool(msg.flags & FLAG_CONTACT),
                   bool(msg.flags & FLAG_SATURATED))


def qp_status_code(status: str) -> int:
    if status in QP_STATUS:
        return QP_STATUS[status]
    return 4 if status.startswith(("hold_previous", "hover_allocation", "fallback")) else 5


def status_message(d: ModuleType, cmd: Command, time_usec: int, extra_faults: int = 0) -> Any:
    info = cmd.info
    faults = extra_faults | (0 if info.ok else 1) | (2 if cmd.saturated else 0)
    return d.MAVLink_controller_status_message(
        time_usec, float(info.build_time_us + info.solve_time_us), float(info.eq_residual),
        faults, min(int(info.iterations), 65535), qp_status_code(info.status),
        LEVELS.get(cmd.level, 0))
