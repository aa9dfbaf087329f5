"""The plant as a PX4-class autopilot, probed over UDP by a ground-station client (docs/facts.md §9):
parameter protocol, COMMAND_ACK, SET_MESSAGE_INTERVAL, offboard entry and loss, real-time clock."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest
from bridge_helpers import Procs, cli

from bridge.controller.hilcheck import Probe
from bridge.mavlink.link import free_port
from bridge.plant.px4_conventions import MODE_HOLD, MODE_OFFBOARD, MODE_POSITION

pytestmark = pytest.mark.mavlink

INT32, REAL32 = 6, 9


@pytest.fixture
def gcs(procs: Procs, request: pytest.FixtureRequest) -> Iterator[Probe]:
    extra = getattr(request, "param", [])
    p1, p2 = free_port(), free_port()
    procs.start(
        cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--task", "unconstrained", *extra)
    )
    probe = Probe(f"udp:127.0.0.1:{p2}")
    try:
        assert probe.wait("HEARTBEAT", 20.0) is not None
        yield probe
    finally:
        probe.close()


def _int_bits(x: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", x))[0])


def _params(gcs: Probe) -> dict[str, tuple[float, int, int, int]]:
    gcs.ep.send(gcs.d.MAVLink_param_request_list_message(1, 1))
    got: dict[str, tuple[float, int, int, int]] = {}
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        m = gcs.wait("PARAM_VALUE", 0.5)
        if m is None:
            break
        got[m.param_id] = (m.param_value, m.param_type, m.param_count, m.param_index)
        if len(got) == m.param_count:
            break
    return got


@pytest.mark.slow
def test_parameter_protocol_with_bytewise_integers(gcs: Probe) -> None:
    got = _params(gcs)
    count = next(iter(got.values()))[2]
    assert len(got) == count and sorted(v[3] for v in got.values()) == list(range(count))
    assert got["COM_OF_LOSS_T"][:2] == (pytest.approx(1.0), REAL32)
    # integers travel as their bytes in the float field (PX4 PARAM_ENCODE_BYTEWISE)
    assert got["IMU_INTEG_RATE"][1] == INT32 and got["IMU_INTEG_RATE"][0] == _int_bits(250)
    assert got["MAV_TYPE"][0] == _int_bits(13) and got["MAV_TYPE"][0] != 13.0
    # READ by name and by index
    gcs.ep.send(gcs.d.MAVLink_param_request_read_message(1, 1, b"COM_RC_IN_MODE", -1))
    m = gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_RC_IN_MODE")
    assert m is not None and m.param_value == _int_bits(1)
    idx = got["CA_ROTOR_COUNT"][3]
    gcs.ep.send(gcs.d.MAVLink_param_request_read_message(1, 1, b"", idx))
    m = gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_index == idx)
    assert m is not None and m.param_id == "CA_ROTOR_COUNT" and m.param_value == _int_bits(6)
    # SET an integer (byte-wise) and a float; the echo and a later read carry the new value
    gcs.ep.send(gcs.d.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", _int_bits(4), INT32))
    m = gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert m is not None and m.param_value == _int_bits(4)
    gcs.ep.send(gcs.d.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5, REAL32))
    m = gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert m is not None and m.param_value == pytest.approx(0.5)
    again = _params(gcs)
    assert again["COM_OBL_RC_ACT"][0] == _int_bits(4)
    assert again["COM_OF_LOSS_T"][0] == pytest.approx(0.5)
    # CT published for a PX4 actuator model: CA_ROTORi_CT = c_f ω_max²
    assert again["CA_ROTOR0_CT"][0] > 0.0


@pytest.mark.slow
def test_command_acks(gcs: Probe) -> None:
    gcs.acks.clear()
    gcs.ep.send(gcs.d.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = gcs.wait("COMMAND_ACK", 2.0, lambda m: m.command == 31999)
    assert ack is not None and ack.result == 3  # UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (255, 190)  # addressed to the sender
    assert gcs.command(512, 148) == 0 and gcs.wait("AUTOPILOT_VERSION", 2.0) is not None
    assert gcs.command(512, 242) == 0 and gcs.wait("HOME_POSITION", 2.0) is not None
    assert gcs.command(511, 0, 1000) == 4  # HEARTBEAT is not a stream: FAILED
    assert gcs.command(511, 12345, 1000) == 4  # unknown id: FAILED


def _rate(gcs: Probe, typ: str, window_s: float = 1.5) -> float:
    settle = time.monotonic() + 0.3
    while time.monotonic() < settle:
        gcs.pump(0.01)
    gcs.records.clear()
    gcs.recording = True
    t0 = time.monotonic()
    while time.monotonic() < t0 + window_s:
        gcs.pump(0.01)
    gcs.recording = False
    return len(gcs.records[typ]) / (time.monotonic() - t0)


@pytest.mark.slow
def test_set_message_interval_changes_the_achieved_rate(gcs: Probe) -> None:
    assert _rate(gcs, "LOCAL_POSITION_NED") == pytest.approx(30.0, rel=0.2)  # PX4 default
    assert gcs.command(511, 32, 1e6 / 100.0) == 0
    assert _rate(gcs, "LOCAL_POSITION_NED") == pytest.approx(100.0, rel=0.15)
    assert gcs.command(511, 32, 1e6 / 5.0) == 0
    assert _rate(gcs, "LOCAL_POSITION_NED") == pytest.approx(5.0, rel=0.35)
    assert gcs.command(511, 32, 0) == 0  # 0: back to the default
    assert _rate(gcs, "LOCAL_POSITION_NED") == pytest.approx(30.0, rel=0.2)
    assert gcs.command(511, 32, -1) == 0  # -1: off
    assert _rate(gcs, "LOCAL_POSITION_NED", 1.0) == 0.0
    assert gcs.command(510, 105) == 0  # GET_MESSAGE_INTERVAL
    mi = gcs.wait("MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == 105)
    assert mi is not None and mi.interval_us == 20000


def _hover_omega(gcs: Probe) -> list[float]:
    esc = [gcs.wait("ESC_STATUS", 2.0, lambda m, i=i: m.index == i) for i in (0, 4)]
    assert esc[0] is not None and esc[1] is not None
    rpm = list(esc[0].rpm) + list(esc[1].rpm)[:2]
    return [r * 2.0 * np.pi / 60.0 for r in rpm]


def _stream(gcs: Probe, omega: list[float], seconds: float, seq: int = 0) -> float:
    """Setpoints at ~50 Hz for ``seconds``; returns the time of the last one sent (the pump
    after it can take longer than its 20 ms on a loaded machine)."""
    t_end = time.monotonic() + seconds
    t_sent = time.monotonic()
    while time.monotonic() < t_end:
        gcs.ep.send(gcs.d.MAVLink_propeller_speed_setpoint_message(0, seq, omega, 1, 1, 0, 0))
        t_sent = time.monotonic()
        gcs.pump(0.02)
    return t_sent


def _hb(gcs: Probe, pred: object, timeout_s: float = 3.0) -> object:
    return gcs.wait("HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1 and pred(m))  # type: ignore[operator]


@pytest.mark.slow
def test_offboard_entry_and_setpoint_loss_failsafe(gcs: Probe) -> None:
    omega = _hover_omega(gcs)
    assert gcs.command(400, 1) == 0  # arm in Hold: the internal controller holds position
    hb = _hb(gcs, lambda m: m.base_mode & 128)
    assert hb is not None and hb.custom_mode == MODE_HOLD  # type: ignore[attr-defined]
    # armed, no setpoint stream: PX4 refuses offboard (TEMPORARILY_REJECTED) and says why
    gcs.records.clear()
    gcs.recording = True
    assert gcs.command(176, 1, 6) == 1
    gcs.pump(0.1)
    texts = [m.text for _, m in gcs.records["STATUSTEXT"]]
    assert any("Offboard is currently not available" in t for t in texts), texts
    # > 1 s of setpoints at 50 Hz: accepted, HEARTBEAT says armed Offboard
    _stream(gcs, omega, 1.2)
    assert gcs.command(176, 1, 6) == 0
    hb = _hb(gcs, lambda m: m.custom_mode == MODE_OFFBOARD)
    assert hb is not None and hb.base_mode == 145 and hb.system_status == 4  # type: ignore[attr-defined]
    t_last = _stream(gcs, omega, 0.3)
    # setpoints stop: after COM_OF_LOSS_T (1 s) Position mode, CRITICAL, "Failsafe activated"
    gcs.records.clear()
    fs = gcs.wait("STATUSTEXT", 3.0, lambda m: "Failsafe activated" in m.text)
    t_fs = time.monotonic() - t_last
    assert fs is not None and fs.severity == 2
    # COM_OF_LOSS_T is 1.0 s after the plant's last *received* setpoint; this clock starts at
    # our last send, so a loaded machine can shift it by a scheduler slice either way
    assert 0.8 <= t_fs <= 1.6, t_fs
    hb = _hb(gcs, lambda m: m.custom_mode == MODE_POSITION)
    assert hb is not None and hb.system_status == 5 and hb.base_mode & 128  # type: ignore[attr-defined]
    assert gcs.command(400, 0) == 0
    assert _hb(gcs, lambda m: not m.base_mode & 128) is not None


def _imu_times(gcs: Probe, seconds: float) -> tuple[list[int], float]:
    gcs.records.clear()
    gcs.recording = True
    t0 = time.monotonic()
    while time.monotonic() < t0 + seconds:
        gcs.pump(0.005)
    gcs.recording = False
    return [m.time_usec for _, m in gcs.records["HIGHRES_IMU"]], time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.parametrize("gcs", [["--clock", "realtime"]], indirect=True)
def test_realtime_clock_follows_the_wall_clock_holding_the_last_setpoint(gcs: Probe) -> None:
    omega = _hover_omega(gcs)
    assert gcs.command(511, 105, 4000) == 0  # 250 Hz
    t_frozen, wall_frozen = _imu_times(gcs, 0.5)
    samples = {(m.xacc, m.yacc, m.zacc, m.xgyro) for _, m in gcs.records["HIGHRES_IMU"]}
    # disarmed: the vehicle is frozen at its spawn state, but its sensor clock keeps running
    # (as a real autopilot's), so samples are new in time and identical in value
    assert len(samples) == 1 and len(t_frozen) > 50
    assert np.all(np.diff(t_frozen) > 0)
    assert (t_frozen[-1] - t_frozen[0]) * 1e-6 == pytest.approx(wall_frozen, abs=0.1)
    _stream(gcs, omega, 1.2)
    assert gcs.command(176, 1, 6) == 0 and gcs.command(400, 1) == 0
    # no new setpoints for 0.6 s (< COM_OF_LOSS_T): simulated time still runs with the wall
    # clock, at exactly one IMU interval per sample
    t_us, wall = _imu_times(gcs, 0.6)
    steps = np.diff(t_us)
    assert len(t_us) > 100 and np.all(steps[1:] == 4000)
    assert (t_us[-1] - t_us[0]) * 1e-6 == pytest.approx(wall, rel=0.15, abs=0.02)
    # still in offboard during the window (no failsafe yet: the last setpoint is held)
    assert not any("Failsafe" in m.text for _, m in gcs.records["STATUSTEXT"])
    assert all(m.custom_mode == MODE_OFFBOARD for _, m in gcs.records["HEARTBEAT"])
    gcs.command(400, 0)


@pytest.mark.slow
def test_lockstep_clock_advances_only_on_new_setpoints(gcs: Probe) -> None:
    omega = _hover_omega(gcs)
    assert gcs.command(511, 105, 1000) == 0
    _stream(gcs, omega, 1.2)
    assert gcs.command(176, 1, 6) == 0 and gcs.command(400, 1) == 0
    t0 = gcs.wait("HIGHRES_IMU", 1.0).time_usec
    _stream(gcs, omega, 0.3, seq=0)  # resends of the same seq: time does not move
    t1 = gcs.wait("HIGHRES_IMU", 1.0).time_usec
    assert t1 == t0
    for seq in range(1, 11):  # ten new setpoints: exactly ten control periods (1 ms)
        gcs.ep.send(gcs.d.MAVLink_propeller_speed_setpoint_message(0, seq, omega, 1, 1, 0, 0))
        m = gcs.wait("HIGHRES_IMU", 1.0, lambda m, s=seq: m.time_usec == t0 + 1000 * s)
        assert m is not None, seq
    gcs.command(400, 0)


@pytest.mark.slow
def test_the_streams_a_ground_station_waits_for_at_px4_rates_and_on_request(gcs: Probe) -> None:
    # PX4's onboard-link defaults (docs/facts.md §9), as GET_MESSAGE_INTERVAL reports them
    want_us = {
        1: 200_000,
        24: 125_000,
        33: 20_000,
        147: 2_000_000,
        242: 2_000_000,
        245: 200_000,
        74: 100_000,
        2: 1_000_000,
    }
    for mid, us in want_us.items():
        assert gcs.command(510, mid) == 0, mid
        mi = gcs.wait("MESSAGE_INTERVAL", 2.0, lambda m, mid=mid: m.message_id == mid)
        assert mi is not None and mi.interval_us == us, mid
    for typ in ("SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "VFR_HUD"):
        assert gcs.wait(typ, 3.0) is not None, typ
    gps = gcs.wait("GPS_RAW_INT", 2.0)
    assert gps.fix_type == 3 and gps.lat == 473977420 and gps.lon == 85455940
    assert gcs.wait("EXTENDED_SYS_STATE", 2.0).landed_state == 1  # disarmed: on the ground
    # interval requests are honoured for them: set, read back, off, default again
    assert gcs.command(511, 24, 50_000) == 0
    assert gcs.command(510, 24) == 0
    assert gcs.wait("MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == 24).interval_us == 50_000
    assert gcs.command(511, 147, -1) == 0
    assert gcs.command(510, 147) == 0
    assert gcs.wait("MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == 147).interval_us == -1
    assert gcs.command(512, 147) == 0 and gcs.wait("BATTERY_STATUS", 2.0) is not None  # on request
    assert gcs.command(511, 147, 0) == 0
    assert gcs.command(510, 147) == 0
    assert gcs.wait("MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == 147).interval_us == 2_000_000
