"""uORB CDR encodings against byte layouts built independently from PX4's .msg definitions
(offsets of docs/facts.md §10), and the NED/FRD → core-frame decoding of PX4 telemetry."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from bridge.px4 import cdr
from bridge.px4 import payloads as P
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.wrench import hover_omega2


def _buf(size: int, *items: tuple[str, int, object]) -> bytes:
    """Header + a zeroed body with each (struct code, offset, value(s)) written at its offset."""
    b = bytearray(size)
    for code, off, val in items:
        vals = val if isinstance(val, list | tuple) else [val]
        struct.pack_into("<" + code, b, off, *vals)
    return b"\x00\x01\x00\x00" + bytes(b)


@pytest.mark.parametrize("xcdr1", [False, True])
def test_offboard_control_mode_bytes(xcdr1: bool) -> None:
    want = _buf(15, ("Q", 0, 123456789), ("?", 14, True))  # direct_actuator is the 7th bool
    got = P.encode_offboard_mode(123456789, xcdr1)
    assert got == want and len(got) == 4 + 15


@pytest.mark.parametrize("xcdr1", [False, True])
def test_actuator_motors_bytes(xcdr1: bool) -> None:
    u = [0.1 * i for i in range(6)] + [math.nan] * 6
    want = _buf(68, ("Q", 0, 1000), ("Q", 8, 990), ("H", 16, 0), ("12f", 20, u))
    got = P.encode_actuator_motors(1000, 990, u, xcdr1)
    assert got == want and len(got) == 72


def test_layout_offsets_match_reference() -> None:
    odo = cdr.VEHICLE_ODOMETRY
    assert [
        odo.offset(n)
        for n in (
            "pose_frame",
            "position",
            "q",
            "velocity_frame",
            "velocity",
            "angular_velocity",
            "position_variance",
            "orientation_variance",
            "velocity_variance",
            "reset_counter",
            "quality",
        )
    ] == [16, 20, 32, 48, 52, 64, 76, 88, 100, 112, 113]
    sc = cdr.SENSOR_COMBINED
    assert [
        sc.offset(n)
        for n in (
            "gyro_rad",
            "gyro_integral_dt",
            "accelerometer_timestamp_relative",
            "accelerometer_m_s2",
            "accelerometer_integral_dt",
            "gyro_calibration_count",
        )
    ] == [8, 20, 24, 28, 40, 47]
    assert (cdr.OFFBOARD_CONTROL_MODE.size, cdr.ACTUATOR_MOTORS.size, odo.size, sc.size) == (15, 68, 114, 48)


def test_alignment_rule_of_8_byte_fields() -> None:
    # a u64 after a u8: aligned to 4 (PX4 2025-07, XCDR2 style) or to 8 (XCDR1, later upstream)
    lay = cdr.MsgLayout("x", (cdr.Field("a", "uint8"), cdr.Field("b", "uint64")))
    assert lay.offset("b") == 4 and lay.size == 12
    assert lay.with_rule(True).offset("b") == 8 and lay.with_rule(True).size == 16
    assert lay.encode({"a": 1, "b": 2}) == b"\x00\x01\x00\x00\x01\x00\x00\x00" + struct.pack("<Q", 2)
    # the five PX4 messages used here have their u64 fields at 0 and 8: identical either way
    for m in cdr.LAYOUTS.values():
        assert m.with_rule(True).offsets == m.offsets


def test_decode_round_trip_and_errors() -> None:
    vals = {
        "timestamp": 7,
        "gyro_rad": (0.5, -0.25, 1.0),
        "gyro_integral_dt": 4000,
        "accelerometer_timestamp_relative": -3,
        "accelerometer_m_s2": (1.0, 2.0, -9.5),
        "accelerometer_integral_dt": 4000,
        "gyro_calibration_count": 2,
    }
    buf = cdr.SENSOR_COMBINED.encode(vals)
    back = cdr.SENSOR_COMBINED.decode(buf + b"\xff" * 24)  # trailing bytes ignored
    for k, v in vals.items():
        assert back[k] == (tuple(v) if isinstance(v, tuple) else v)
    with pytest.raises(ValueError):
        cdr.SENSOR_COMBINED.decode(b"\x00\x00\x00\x00" + buf[4:])  # big-endian header
    with pytest.raises(ValueError):
        cdr.SENSOR_COMBINED.decode(buf[:20])


def test_odometry_fixture_to_core_frames() -> None:
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # yaw +90° in NED: nose east
    nan3 = [math.nan] * 3
    fix = _buf(
        114,
        ("Q", 0, 5000),
        ("Q", 8, 4990),
        ("B", 16, 1),
        ("3f", 20, [1.0, 2.0, -3.0]),
        ("4f", 32, [c, 0.0, 0.0, s]),
        ("B", 48, 3),
        ("3f", 52, [1.0, 0.0, 0.0]),
        ("3f", 64, [0.1, 0.2, 0.3]),
        ("3f", 76, nan3),
        ("3f", 88, nan3),
        ("3f", 100, nan3),
    )
    o = P.decode_odometry(fix)
    assert o.t_usec == 4990
    assert o.p_W == pytest.approx((1.0, -2.0, 3.0))  # W = north-west-up
    # forward 1 m/s in body FRD with the nose east → east in NED → −y_W
    assert o.v_W == pytest.approx((0.0, -1.0, 0.0), abs=1e-6)
    assert o.q_WB == pytest.approx((c, 0.0, 0.0, -s), abs=1e-7)  # yaw −90° about z_W (up)
    assert o.w_B == pytest.approx((0.1, -0.2, -0.3), abs=1e-7)
    # NED velocity frame: taken as is
    ned = bytearray(fix)
    struct.pack_into("<B", ned, 4 + 48, 1)
    struct.pack_into("<3f", ned, 4 + 52, 0.0, 2.0, 0.5)
    assert P.decode_odometry(bytes(ned)).v_W == pytest.approx((0.0, -2.0, -0.5))
    # our encoder (used by stand-ins) writes the same layout
    enc = P.encode_odometry(4990, o.p_W, o.v_W, o.q_WB, o.w_B, velocity_frame=cdr.VELOCITY_FRAME_BODY_FRD)
    assert P.decode_odometry(enc).v_W == pytest.approx(o.v_W, abs=1e-6)


def test_sensor_combined_fixture_to_core_frames() -> None:
    fix = _buf(
        48,
        ("Q", 0, 8000),
        ("3f", 8, [0.1, 0.2, 0.3]),
        ("I", 20, 4000),
        ("i", 24, 0),
        ("3f", 28, [0.5, -0.5, -9.81]),
        ("I", 40, 4000),
    )
    imu = P.decode_sensor_combined(fix)
    assert imu.t_usec == 8000
    assert imu.gyro_B == pytest.approx((0.1, -0.2, -0.3))
    assert imu.accel_B == pytest.approx((0.5, 0.5, 9.81))  # hover: +g along body z (up)


def test_attitude_fixture() -> None:
    fix = _buf(49, ("Q", 0, 1), ("Q", 8, 2), ("4f", 16, [0.0, 1.0, 0.0, 0.0]))
    att = P.decode_attitude(fix)
    assert att.t_usec == 2 and att.published_usec == 1
    assert att.q_WB == pytest.approx((0.0, 1.0, 0.0, 0.0))  # roll π is the same in both


def test_motor_mapping_is_the_airframe_thrust_model() -> None:
    p = default_vehicle()
    w = np.sqrt(hover_omega2(p))
    u = P.motor_controls([*list(w), 0.0], p.omega_max_rad_s)
    assert len(u) == 12 and all(math.isnan(x) for x in u[6:])
    ct = p.c_f * p.omega_max_rad_s**2
    assert np.array(u[:6]) ** 2 * ct == pytest.approx(p.c_f * w**2, rel=1e-12)  # CT u² = c_f ω²
    assert P.motor_controls([2e3, -5.0] + [1.0] * 4, p.omega_max_rad_s)[:2] == [1.0, 0.0]
    back = P.omega_from_controls(u, p.omega_min_rad_s, p.omega_max_rad_s)
    assert back == pytest.approx(w, rel=1e-12)
    clipped = P.omega_from_controls([0.0, math.nan, 1.5, 0.5, 0.5, 0.5], p.omega_min_rad_s, p.omega_max_rad_s)
    assert clipped[:3] == pytest.approx([p.omega_min_rad_s, p.omega_min_rad_s, p.omega_max_rad_s])
