"""PX4's uORB topics as the controller's values, and back: the payloads of the topics we
exchange with PX4's Zenoh bridge (CDR layouts of :mod:`bridge.px4.cdr`), with the frames
converted (NED/FRD on the wire, W/B-FLU here, :mod:`bridge.mavlink.codec`) and the motor
commands mapped (u = ω/ω_max, the airframe's linear output stage). Pure functions: no session,
no clock. Which values make the sample at t_k is :mod:`bridge.px4.zenoh_px4`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.mavlink import codec as C
from bridge.px4 import cdr
from bridge.zenoh.rx import DecodeError
from thex_sitl.control.supervisor_overrides import integrate_quat

N_MOTORS = 6


def motor_controls(omega_rad_s: Any, omega_max_rad_s: float) -> list[float]:
    """actuator_motors.control[12]: u_i = clip(ω_i/ω_max, 0, 1) for 6 motors, NaN for 6..11."""
    inv = 1.0 / omega_max_rad_s
    u = [min(1.0, max(0.0, float(w) * inv)) for w in omega_rad_s[:N_MOTORS]]
    return u + [math.nan] * (cdr.NUM_CONTROLS - N_MOTORS)


def omega_from_controls(control: Any, omega_min_rad_s: float, omega_max_rad_s: float) -> np.ndarray:
    """ω_i = u_i ω_max clipped to [ω_min, ω_max] (NaN = motor off → the lower limit)."""
    out = np.empty(N_MOTORS)
    for i in range(N_MOTORS):
        u = float(control[i])
        w = 0.0 if math.isnan(u) else u * omega_max_rad_s
        out[i] = min(omega_max_rad_s, max(omega_min_rad_s, w))
    return out


def encode_offboard_mode(t_usec: int, xcdr1: bool = False) -> bytes:
    return cdr.OFFBOARD_CONTROL_MODE.with_rule(xcdr1).encode({"timestamp": t_usec, "direct_actuator": True})


def encode_thrust_setpoint(t_usec: int, control: list[float], xcdr1: bool = False) -> bytes:
    """vehicle_thrust_setpoint: the normalised collective, −mean(u) along body z (FRD)."""
    u = [c for c in control[:N_MOTORS] if not math.isnan(c)]
    collective = sum(u) / N_MOTORS if u else 0.0
    return cdr.VEHICLE_THRUST_SETPOINT.with_rule(xcdr1).encode(
        {"timestamp": t_usec, "timestamp_sample": t_usec, "xyz": (0.0, 0.0, -collective)}
    )


def encode_handover(t_usec: int, control: list[float], q_WB: Any, xcdr1: bool = False) -> tuple[bytes, bytes]:
    """vehicle_attitude_setpoint (q_d = the current attitude, NED/FRD) and vehicle_rates_setpoint
    (zero rates), both with the collective −mean(u) along body z: where PX4's attitude and
    rate controllers start when a failsafe hands them the vehicle (bridge.px4.cdr)."""
    u = [c for c in control[:N_MOTORS] if not math.isnan(c)]
    thrust = (0.0, 0.0, -(sum(u) / N_MOTORS if u else 0.0))
    att = cdr.VEHICLE_ATTITUDE_SETPOINT.with_rule(xcdr1).encode(
        {"timestamp": t_usec, "yaw_sp_move_rate": 0.0, "q_d": C.q_wb_to_ned_frd(q_WB), "thrust_body": thrust}
    )
    rates = cdr.VEHICLE_RATES_SETPOINT.with_rule(xcdr1).encode(
        {
            "timestamp": t_usec,
            "roll": 0.0,
            "pitch": 0.0,
            "yaw": 0.0,
            "thrust_body": thrust,
            "reset_integral": False,
        }
    )
    return att, rates


def encode_vehicle_command(
    t_usec: int,
    command: int,
    params: Any,
    source: tuple[int, int],
    target: tuple[int, int] = (1, 1),
    xcdr1: bool = False,
) -> bytes:
    """vehicle_command as the commander takes it from any source; its ACK goes out as MAVLink
    COMMAND_ACK to ``source`` (PX4 forwards acks to a component it has seen on a link)."""
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    return cdr.VEHICLE_COMMAND.with_rule(xcdr1).encode(
        {
            "timestamp": t_usec,
            "param1": p[0],
            "param2": p[1],
            "param3": p[2],
            "param4": p[3],
            "param5": p[4],
            "param6": p[5],
            "param7": p[6],
            "command": command,
            "target_system": target[0],
            "target_component": target[1],
            "source_system": source[0],
            "source_component": source[1],
            "confirmation": 0,
            "from_external": True,
        }
    )


def encode_actuator_motors(
    t_usec: int, t_sample_usec: int, control: list[float], xcdr1: bool = False
) -> bytes:
    return cdr.ACTUATOR_MOTORS.with_rule(xcdr1).encode(
        {"timestamp": t_usec, "timestamp_sample": t_sample_usec, "reversible_flags": 0, "control": control}
    )


@dataclass(frozen=True)
class OdomSample:
    t_usec: int
    p_W: tuple[float, float, float]
    v_W: tuple[float, float, float]
    q_WB: tuple[float, float, float, float]
    w_B: tuple[float, float, float]


@dataclass(frozen=True)
class ImuSample:
    t_usec: int
    accel_B: tuple[float, float, float]  # m/s², specific force, FLU
    gyro_B: tuple[float, float, float]  # rad/s, FLU


def decode_odometry(buf: bytes, xcdr1: bool = False) -> OdomSample:
    """vehicle_odometry (pose NED, velocity NED or body FRD) → core frames."""
    m = cdr.VEHICLE_ODOMETRY.with_rule(xcdr1).decode(buf)
    if m["pose_frame"] not in (cdr.POSE_FRAME_NED, cdr.POSE_FRAME_FRD):
        raise DecodeError("bad_frame", f"vehicle_odometry: unsupported pose_frame {m['pose_frame']}")
    q_ned = m["q"]
    v = m["velocity"]
    if m["velocity_frame"] == cdr.VELOCITY_FRAME_BODY_FRD:
        v = C._rotate(q_ned, v)
    elif m["velocity_frame"] not in (cdr.VELOCITY_FRAME_NED, cdr.VELOCITY_FRAME_FRD):
        raise DecodeError("bad_frame", f"vehicle_odometry: unsupported velocity_frame {m['velocity_frame']}")
    return OdomSample(
        int(m["timestamp_sample"] or m["timestamp"]),
        C.ned_to_w(m["position"]),
        C.ned_to_w(v),
        C.q_ned_frd_to_wb(q_ned),
        C.frd_to_flu(m["angular_velocity"]),
    )


def decode_sensor_combined(buf: bytes, xcdr1: bool = False) -> ImuSample:
    m = cdr.SENSOR_COMBINED.with_rule(xcdr1).decode(buf)
    return ImuSample(int(m["timestamp"]), C.frd_to_flu(m["accelerometer_m_s2"]), C.frd_to_flu(m["gyro_rad"]))


@dataclass(frozen=True)
class AttitudeSample:
    t_usec: int  # timestamp_sample: the IMU sample EKF2 computed it from
    published_usec: int  # timestamp: PX4's clock when EKF2 published it
    q_WB: tuple[float, float, float, float]


def decode_attitude(buf: bytes, xcdr1: bool = False) -> AttitudeSample:
    m = cdr.VEHICLE_ATTITUDE.with_rule(xcdr1).decode(buf)
    t_pub = int(m["timestamp"])
    return AttitudeSample(int(m["timestamp_sample"] or t_pub), t_pub, C.q_ned_frd_to_wb(m["q"]))


def carry_attitude(att: AttitudeSample, imu: ImuSample) -> tuple[float, ...]:
    """q_WB of ``att`` carried to ``imu``'s time with its body rates (one sample: ~1e-5 rad)."""
    dt = (imu.t_usec - att.t_usec) * 1e-6
    if dt <= 0.0:
        return att.q_WB
    return tuple(integrate_quat(np.asarray(att.q_WB), np.asarray(imu.gyro_B), dt).tolist())


# encoders of PX4's outputs (what a PX4 publishes; used by stand-ins and fixtures)
def encode_odometry(
    t_usec: int,
    p_W: Any,
    v_W: Any,
    q_WB: Any,
    w_B: Any,
    velocity_frame: int = cdr.VELOCITY_FRAME_NED,
    xcdr1: bool = False,
) -> bytes:
    q = C.q_wb_to_ned_frd(q_WB)
    v = C.w_to_ned(v_W)
    if velocity_frame == cdr.VELOCITY_FRAME_BODY_FRD:
        v = C._rotate_inv(q, v)
    nan3 = [math.nan] * 3
    return cdr.VEHICLE_ODOMETRY.with_rule(xcdr1).encode(
        {
            "timestamp": t_usec,
            "timestamp_sample": t_usec,
            "pose_frame": cdr.POSE_FRAME_NED,
            "position": C.w_to_ned(p_W),
            "q": q,
            "velocity_frame": velocity_frame,
            "velocity": v,
            "angular_velocity": C.flu_to_frd(w_B),
            "position_variance": nan3,
            "orientation_variance": nan3,
            "velocity_variance": nan3,
        }
    )


def encode_sensor_combined(
    t_usec: int, accel_B: Any, gyro_B: Any, dt_usec: int = 4000, xcdr1: bool = False
) -> bytes:
    return cdr.SENSOR_COMBINED.with_rule(xcdr1).encode(
        {
            "timestamp": t_usec,
            "gyro_rad": C.flu_to_frd(gyro_B),
            "gyro_integral_dt": dt_usec,
            "accelerometer_timestamp_relative": 0,
            "accelerometer_m_s2": C.flu_to_frd(accel_B),
            "accelerometer_integral_dt": dt_usec,
        }
    )
