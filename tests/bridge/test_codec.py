"""The wire contract: dialect ids, frame conventions, float32 round trips, CDR layout."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.mavlink import codec as C
from bridge.mavlink import dialect
from bridge.zenoh import ft as zenoh_ft
from thex_sitl.model.so3 import quat_to_rot
from thex_sitl.types import Command, Measurement, SolveInfo

pytest.importorskip(
    "pymavlink", reason="needs the mavlink extra (pip install -e '.[mavlink]'): no module pymavlink"
)
pytestmark = pytest.mark.mavlink
D = dialect.load()
T = np.diag([1.0, -1.0, -1.0])


def wire(msg: object) -> object:
    tx, rx = D.MAVLink(None, 1, 1), D.MAVLink(None, 1, 1)
    out = rx.parse_buffer(msg.pack(tx))  # type: ignore[attr-defined]
    assert out is not None and len(out) == 1
    return out[0]


def test_private_ids_and_standard_esc_status() -> None:
    for name in ("PROPELLER_SPEED_SETPOINT", "FT_SAMPLE", "CONTROLLER_STATUS", "SIM_GROUND_TRUTH"):
        assert 54000 <= getattr(D, f"MAVLINK_MSG_ID_{name}") <= 60000
    assert D.MAVLink_esc_status_message.crc_extra == 10  # identical to MAVLink common's ESC_STATUS
    assert D.MAVLINK_MSG_ID_ESC_STATUS == 291


quats = (
    st.lists(st.floats(-1, 1), min_size=4, max_size=4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.array(q) / np.linalg.norm(q))
)


@given(quats)
@settings(max_examples=50, deadline=None)
def test_quaternion_map_is_rotation_conjugation(q: np.ndarray) -> None:
    # R_NED_FRD = T R_WB T with T = diag(1, -1, -1)
    q_ned = np.array(C.q_wb_to_ned_frd(q))
    np.testing.assert_allclose(quat_to_rot(q_ned), T @ quat_to_rot(q) @ T, atol=1e-12)
    np.testing.assert_allclose(C.q_ned_frd_to_wb(q_ned), q)


def test_up_is_minus_down_and_gravity_specific_force() -> None:
    assert C.w_to_ned([1.0, 2.0, 3.0]) == (1.0, -2.0, -3.0)
    # hovering level: FLU specific force +g on z is -g on FRD z (PX4 reports z_acc ≈ -9.81)
    assert C.flu_to_frd([0.0, 0.0, 9.81])[2] == -9.81


def _meas(rng: np.random.Generator) -> Measurement:
    q = rng.normal(size=4)
    return Measurement(
        t_s=1.234,
        p_W=rng.normal(size=3),
        v_W=rng.normal(size=3),
        q_WB=q / np.linalg.norm(q),
        gyro_B=rng.normal(size=3),
        accel_B=rng.normal(size=3) + np.array([0.0, 0.0, 9.81]),
        omega_rad_s=rng.uniform(300, 900, 6),
        ft_S=rng.normal(size=6) * 5,
    )


def test_measurement_round_trip_within_float32() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = _meas(rng)
        tel = C.Telemetry()
        msgs = C.telemetry_messages(D, m, C.usec(m.t_s), C.CONTROL_STREAMS)
        for name in C.CONTROL_STREAMS:
            for one in msgs[name] if isinstance(msgs[name], list) else [msgs[name]]:
                tel.update(wire(one))
        r = tel.measurement()
        assert r.t_s == m.t_s
        for f in ("p_W", "v_W", "q_WB", "gyro_B", "accel_B", "ft_S"):
            np.testing.assert_allclose(getattr(r, f), getattr(m, f), rtol=3e-7, atol=3e-6, err_msg=f)
        # ESC_STATUS is integer rpm: 1 rpm = 0.105 rad/s
        np.testing.assert_allclose(r.omega_rad_s, m.omega_rad_s, atol=0.5 / C.RAD_S_TO_RPM + 1e-9)


def test_setpoint_round_trip_and_flags() -> None:
    om = np.array([400.0, 500.5, 600.25, 700.125, 800.0, 900.0])
    cmd = Command(0.5, om, "jerk", SolveInfo("solved", 3, 0.0, 10.0), in_contact=True)
    msg = wire(C.setpoint_message(D, cmd, om, 7, 500000))
    back = C.command_from_setpoint(msg)
    np.testing.assert_array_equal(back.omega_rad_s, om)  # these are exact in float32
    assert (back.level, back.in_contact, back.saturated, msg.seq) == ("jerk", True, False, 7)
    st_msg = wire(C.status_message(D, cmd, 500000))
    assert (st_msg.qp_status, st_msg.level, st_msg.fault_flags) == (0, 2, 0)


def test_wrench_stamped_cdr_layout() -> None:
    b = zenoh_ft.encode_wrench_stamped(12.5, [1, 2, 3, 4, 5, 6])
    assert b[:4] == b"\x00\x01\x00\x00"
    # header 4 + stamp 8 + len 4 + "thex_ft\0" 8 = 24 (8-aligned) + 48 doubles
    assert len(b) == 4 + 24 + 48
    t, fid, ft = zenoh_ft.decode_wrench_stamped(b)
    assert (t, fid, ft) == (12.5, "thex_ft", (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
