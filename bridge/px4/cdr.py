"""uORB messages as PX4's Zenoh bridge puts them on the wire (CDR, little-endian).

Payload = 4-byte encapsulation header ``00 01 00 00`` + the message fields in ``.msg`` order,
little-endian, each field aligned to its own size counted from the first byte after the header,
except that 8-byte fields are aligned to 4 (XCDR2 rule, what PX4 main of 2025-07 emits despite
its XCDR1 header; docs/facts.md §10). ``xcdr1=True`` aligns 8-byte fields to 8 (later upstream
code). No trailing padding. Arrays are fixed-size (no length prefix).

The layouts below are transcribed from PX4's ``msg/*.msg`` (constants omitted). For the five
messages used here every 8-byte field sits at offset 0 or 8, so both alignment rules give the
same bytes; the option matters for other messages.

Encoding/decoding goes through one precompiled :class:`struct.Struct` per (message, rule) with
explicit pad bytes, so a message costs one ``pack``/``unpack_from`` call.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

from bridge.zenoh.rx import DecodeError

HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0

# type name -> (struct code, size in bytes)
_TYPES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "uint8": ("B", 1),
    "int8": ("b", 1),
    "uint16": ("H", 2),
    "int16": ("h", 2),
    "uint32": ("I", 4),
    "int32": ("i", 4),
    "float32": ("f", 4),
    "uint64": ("Q", 8),
    "int64": ("q", 8),
    "float64": ("d", 8),
}


@dataclass(frozen=True)
class Field:
    name: str
    type: str
    count: int = 1  # > 1: fixed-size array


@dataclass(frozen=True)
class MsgLayout:
    """A uORB message: fields in ``.msg`` order; ``offsets``/``size`` after the CDR header."""

    topic: str
    fields: tuple[Field, ...]
    xcdr1: bool = False
    offsets: tuple[int, ...] = field(init=False)
    size: int = field(init=False)
    _struct: struct.Struct = field(init=False, repr=False, compare=False)
    # (name, index or slice into the flat tuple, count) per field: decode and encode in one pass
    _plan: tuple[tuple[str, Any, int], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        fmt = "<"
        off = 0
        offsets = []
        for f in self.fields:
            code, n = _TYPES[f.type]
            align = n if (n < 8 or self.xcdr1) else 4
            pad = (-off) % align
            fmt += "x" * pad
            off += pad
            offsets.append(off)
            fmt += (str(f.count) if f.count > 1 else "") + code
            off += n * f.count
        object.__setattr__(self, "offsets", tuple(offsets))
        object.__setattr__(self, "size", off)
        object.__setattr__(self, "_struct", struct.Struct(fmt))
        assert self._struct.size == off
        plan, i = [], 0
        for f in self.fields:
            plan.append((f.name, slice(i, i + f.count) if f.count > 1 else i, f.count))
            i += f.count
        object.__setattr__(self, "_plan", tuple(plan))

    def with_rule(self, xcdr1: bool) -> MsgLayout:
        return self if xcdr1 == self.xcdr1 else MsgLayout(self.topic, self.fields, xcdr1)

    def offset(self, name: str) -> int:
        for f, o in zip(self.fields, self.offsets, strict=True):
            if f.name == name:
                return o
        raise KeyError(name)

    def encode(self, values: dict[str, Any]) -> bytes:
        """Header + body. Missing fields are zero; arrays are sequences of ``count`` items."""
        flat: list[Any] = []
        get = values.get
        for name, _, count in self._plan:
            v = get(name, 0)
            if count > 1:
                if isinstance(v, int):
                    flat += [0] * count
                    continue
                n0 = len(flat)
                flat += v
                if len(flat) - n0 != count:
                    raise ValueError(f"{self.topic}.{name}: expected {count} values")
            else:
                flat.append(v)
        return HEADER + self._struct.pack(*flat)

    def decode(self, buf: bytes) -> dict[str, Any]:
        """Fields of a payload (header checked; trailing bytes beyond ``size`` are ignored).
        :class:`bridge.zenoh.rx.DecodeError` (a ``ValueError``) names what is wrong."""
        if len(buf) < 4 + self.size:
            raise DecodeError("truncated", f"{self.topic}: payload of {len(buf)} B, need {4 + self.size}")
        if buf[:2] != HEADER[:2]:
            raise DecodeError(
                "bad_encapsulation", f"{self.topic}: not CDR little-endian (header {buf[:4].hex()})"
            )
        flat = self._struct.unpack_from(buf, 4)
        return {name: flat[ix] for name, ix, _ in self._plan}


def _msg(topic: str, *spec: tuple[str, str] | tuple[str, str, int]) -> MsgLayout:
    return MsgLayout(topic, tuple(Field(*s) for s in spec))


OFFBOARD_CONTROL_MODE = _msg(
    "offboard_control_mode",
    ("timestamp", "uint64"),
    ("position", "bool"),
    ("velocity", "bool"),
    ("acceleration", "bool"),
    ("attitude", "bool"),
    ("body_rate", "bool"),
    ("thrust_and_torque", "bool"),
    ("direct_actuator", "bool"),
)

ACTUATOR_MOTORS = _msg(
    "actuator_motors",
    ("timestamp", "uint64"),
    ("timestamp_sample", "uint64"),
    ("reversible_flags", "uint16"),
    ("control", "float32", 12),
)

VEHICLE_ODOMETRY = _msg(
    "vehicle_odometry",
    ("timestamp", "uint64"),
    ("timestamp_sample", "uint64"),
    ("pose_frame", "uint8"),
    ("position", "float32", 3),
    ("q", "float32", 4),
    ("velocity_frame", "uint8"),
    ("velocity", "float32", 3),
    ("angular_velocity", "float32", 3),
    ("position_variance", "float32", 3),
    ("orientation_variance", "float32", 3),
    ("velocity_variance", "float32", 3),
    ("reset_counter", "uint8"),
    ("quality", "int8"),
)

SENSOR_COMBINED = _msg(
    "sensor_combined",
    ("timestamp", "uint64"),
    ("gyro_rad", "float32", 3),
    ("gyro_integral_dt", "uint32"),
    ("accelerometer_timestamp_relative", "int32"),
    ("accelerometer_m_s2", "float32", 3),
    ("accelerometer_integral_dt", "uint32"),
    ("accelerometer_clipping", "uint8"),
    ("gyro_clipping", "uint8"),
    ("accel_calibration_count", "uint8"),
    ("gyro_calibration_count", "uint8"),
)

VEHICLE_ATTITUDE = _msg(
    "vehicle_attitude",
    ("timestamp", "uint64"),
    ("timestamp_sample", "uint64"),
    ("q", "float32", 4),
    ("delta_q_reset", "float32", 4),
    ("quat_reset_counter", "uint8"),
)

# The land detector's "low throttle" input (MulticopterLandDetector: -xyz[2] against a fraction
# of MPC_THR_HOVER); nothing in PX4 publishes it in direct-actuator offboard (docs/facts.md §11).
VEHICLE_THRUST_SETPOINT = _msg(
    "vehicle_thrust_setpoint",
    ("timestamp", "uint64"),
    ("timestamp_sample", "uint64"),
    ("xyz", "float32", 3),
)

# Commands into PX4's commander in step with the setpoints (docs/facts.md §11: a MAVLink command is
# handled at whatever simulated time it happens to arrive; a Zenoh one with its sample).
VEHICLE_COMMAND = _msg(
    "vehicle_command",
    ("timestamp", "uint64"),
    ("param1", "float32"),
    ("param2", "float32"),
    ("param3", "float32"),
    ("param4", "float32"),
    ("param5", "float64"),
    ("param6", "float64"),
    ("param7", "float32"),
    ("command", "uint32"),
    ("target_system", "uint8"),
    ("target_component", "uint8"),
    ("source_system", "uint8"),
    ("source_component", "uint16"),
    ("confirmation", "uint8"),
    ("from_external", "bool"),
)

# What PX4's own attitude and rate controllers start from when a failsafe hands them the
# vehicle: published by us in direct-actuator offboard (nothing of PX4 does then), they hold the
# current attitude and the collective thrust, so PX4 does not take over at zero thrust
# (docs/px4.md, failsafe: PX4 v1.17 dropped 2 m without them). Same layout in both generations.
VEHICLE_ATTITUDE_SETPOINT = _msg(
    "vehicle_attitude_setpoint",
    ("timestamp", "uint64"),
    ("yaw_sp_move_rate", "float32"),
    ("q_d", "float32", 4),
    ("thrust_body", "float32", 3),
)
VEHICLE_RATES_SETPOINT = _msg(
    "vehicle_rates_setpoint",
    ("timestamp", "uint64"),
    ("roll", "float32"),
    ("pitch", "float32"),
    ("yaw", "float32"),
    ("thrust_body", "float32", 3),
    ("reset_integral", "bool"),
)

LAYOUTS = {
    m.topic: m
    for m in (
        OFFBOARD_CONTROL_MODE,
        ACTUATOR_MOTORS,
        VEHICLE_ODOMETRY,
        SENSOR_COMBINED,
        VEHICLE_ATTITUDE,
        VEHICLE_THRUST_SETPOINT,
        VEHICLE_COMMAND,
        VEHICLE_ATTITUDE_SETPOINT,
        VEHICLE_RATES_SETPOINT,
    )
}

# vehicle_odometry frame enums (msg/versioned/VehicleOdometry.msg)
POSE_FRAME_NED, POSE_FRAME_FRD = 1, 2
VELOCITY_FRAME_NED, VELOCITY_FRAME_FRD, VELOCITY_FRAME_BODY_FRD = 1, 2, 3
NUM_CONTROLS = 12
