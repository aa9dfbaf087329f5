"""Real MAVLink peers against the plant: MAVSDK (discovery, telemetry, arming through Action),
MAVProxy headless (parameter download, .tlog), and pymavlink reading our processes' .tlogs."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_helpers import Procs, cli, read_metrics

from bridge.mavlink import codec as C
from bridge.mavlink import dialect
from bridge.mavlink.link import free_port
from thex_sitl.sim.task import load_task

pytestmark = pytest.mark.mavlink

BIN = Path(sys.executable).parent


def _poll(fn, ok, timeout_s: float = 10.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while True:
        v = fn()
        if ok(v) or time.monotonic() > deadline:
            return v
        time.sleep(0.05)


@pytest.mark.mavsdk
@pytest.mark.slow
def test_mavsdk_discovers_reads_and_arms_the_plant(procs: Procs) -> None:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    p1, p2 = free_port(), free_port()
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--task", "unconstrained"))
    task = load_task("unconstrained")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{p2}")
        system = sdk.first_autopilot(timeout_s=20.0)
        assert system is not None and system.has_autopilot()
        tel = Telemetry(system)
        # set_rate_* fail without a COMMAND_ACK within 2 s: the plant answers
        tel.set_rate_attitude_quaternion(50.0)
        tel.set_rate_imu(50.0)
        tel.set_rate_position_velocity_ned(50.0)
        # disarmed, the plant holds the task's spawn state: compare in NED / FRD
        q_exp = C.q_wb_to_ned_frd(task.initial_q_WB)
        q = _poll(tel.attitude_quaternion, lambda q: q.timestamp_us > 0 or q.w == q_exp[0])
        assert [q.w, q.x, q.y, q.z] == pytest.approx(list(q_exp), abs=1e-6)
        pv = _poll(tel.position_velocity_ned, lambda pv: not math.isnan(pv.position.north_m))
        got = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
        # as a PX4's: the local frame starts where the estimator initialised, the spawn point
        # (the task's start position, 1 m up) — local (0, 0, 0), not W's (0, 0, -1) NED
        assert got == pytest.approx([0.0, 0.0, 0.0], abs=1e-5)
        imu = _poll(tel.imu, lambda i: i.timestamp_us > 0)
        acc = imu.acceleration_frd
        # hovering level: specific force (0, 0, -g) in FRD
        R = np.asarray(task.initial_q_WB)
        assert abs(R[1]) < 1e-9 and abs(R[2]) < 1e-9  # the spawn attitude is level (yaw only)
        assert [acc.forward_m_s2, acc.right_m_s2, acc.down_m_s2] == pytest.approx([0.0, 0.0, -9.81], abs=0.05)
        assert imu.angular_velocity_frd.down_rad_s == pytest.approx(0.0, abs=1e-6)
        action = Action(system)
        action.arm()  # raises ActionError unless COMMAND_ACK ACCEPTED
        assert _poll(tel.armed, bool) is True
        action.disarm()
        assert _poll(tel.armed, lambda a: not a) is False
    finally:
        sdk.destroy()


@pytest.mark.slow
def test_mavproxy_downloads_parameters_and_records_a_tlog(procs: Procs, tmp_path: Path) -> None:
    from pymavlink import mavutil

    p1, p2 = free_port(), free_port()
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--task", "unconstrained"))
    tlog = tmp_path / "mavproxy.tlog"
    mp = procs.start(
        [
            str(BIN / "mavproxy.py"),
            f"--master=udpin:127.0.0.1:{p2}",
            "--non-interactive",
            "--daemon",
            f"--state-basedir={tmp_path}",
            f"--logfile={tlog}",
            "--default-modules=param",
        ],
        stdin=subprocess.DEVNULL,
    )
    # wait until the tlog holds the whole parameter set (MAVProxy asks PARAM_REQUEST_LIST)
    deadline = time.monotonic() + 30.0
    params: dict[str, float] = {}
    count = None
    while time.monotonic() < deadline and (count is None or len(params) < count):
        time.sleep(0.5)
        if not tlog.exists():
            continue
        log = mavutil.mavlink_connection(str(tlog))
        while (m := log.recv_match(type="PARAM_VALUE")) is not None:
            params[m.param_id] = m.param_value
            count = m.param_count
        log.close()
    mp.terminate()
    mp.wait(timeout=10)
    assert count is not None and len(params) == count, (count, sorted(params))
    assert params["COM_OF_LOSS_T"] == pytest.approx(1.0)
    log = mavutil.mavlink_connection(str(tlog))
    sent_by_mavproxy = set()
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() != 1:
            sent_by_mavproxy.add(m.get_type())
    assert "HEARTBEAT" in sent_by_mavproxy  # the tlog records both directions


@pytest.mark.slow
def test_pymavlink_reads_the_tlogs_our_processes_write(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pymavlink import mavutil

    p1, p2 = free_port(), free_port()
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--exit-after-flight",
            "--task",
            "unconstrained",
            "--tlog",
            str(tmp_path / "plant.tlog"),
        )
    )
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--duration",
            "0.3",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--tlog",
            str(tmp_path / "ctrl.tlog"),
        )
    )
    out, _ = ctrl.communicate(timeout=60)
    assert ctrl.returncode == 0, out
    plant.wait(timeout=10)
    assert read_metrics(tmp_path)["steps"] == 300
    for name in ("plant.tlog", "ctrl.tlog"):
        # pymavlink's stock reader (its default dialect): common messages, monotone stamps
        log = mavutil.mavlink_connection(str(tmp_path / name))
        stamps: list[float] = []
        imu = hb = 0
        while (m := log.recv_match()) is not None:
            stamps.append(m._timestamp)
            imu += m.get_type() == "HIGHRES_IMU"
            hb += m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
        assert imu >= 300 and hb >= 1, name
        assert np.all(np.diff(stamps) >= 0) and abs(stamps[-1] - time.time()) < 120, name
        # the same reader with the thex dialect: every setpoint of the flight, once or resent
        monkeypatch.setattr(mavutil, "mavlink", dialect.load())
        log = mavutil.mavlink_connection(str(tmp_path / name))
        seqs = set()
        while (m := log.recv_match(type="PROPELLER_SPEED_SETPOINT")) is not None:
            if m.seq > 0:
                seqs.add(m.seq)
                assert m.level == 2 and all(300.0 < w < 1500.0 for w in m.omega), name
        monkeypatch.undo()
        assert sorted(seqs) == list(range(1, 301)), name


@pytest.mark.slow
def test_dronekit2_connects_with_wait_ready_and_reads_position_heading_battery(procs: Procs) -> None:
    """dronekit2 (PyPI) ``connect(wait_ready=True)`` waits for the parameters, GPS_RAW_INT,
    HEARTBEAT and ATTITUDE; then its global position, heading and battery come from
    GLOBAL_POSITION_INT, VFR_HUD and SYS_STATUS, as from a PX4 (docs/facts.md §9)."""
    import dronekit

    p1, p2 = free_port(), free_port()
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--task", "unconstrained"))
    t0 = time.monotonic()
    v = dronekit.connect(f"udpin:127.0.0.1:{p2}", wait_ready=True, heartbeat_timeout=30, timeout=60)
    try:
        waited = time.monotonic() - t0
        assert v.gps_0.fix_type == 3 and v.gps_0.satellites_visible >= 6
        assert v.mode.name is not None and v.armed is False
        assert v.parameters["COM_OF_LOSS_T"] == pytest.approx(1.0)
        loc = _poll(lambda: v.location.global_frame, lambda g: g.lat is not None)
        # the spawn point is the local origin, placed at PX4 SITL's home (47.397742, 8.545594)
        assert loc.lat == pytest.approx(47.397742, abs=1e-6)
        assert loc.lon == pytest.approx(8.545594, abs=1e-6)
        rel = _poll(lambda: v.location.global_relative_frame, lambda g: g.alt is not None)
        assert rel.alt == pytest.approx(0.0, abs=0.01)
        task = load_task("unconstrained")
        qw, qx, qy, qz = C.q_wb_to_ned_frd(task.initial_q_WB)
        yaw_deg = math.degrees(math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))
        assert _poll(lambda: v.heading, lambda h: h is not None) == round(yaw_deg) % 360
        bat = _poll(lambda: v.battery, lambda b: b is not None and b.voltage is not None)
        assert bat.voltage == pytest.approx(25.2) and bat.level == 100
        print(f"\ndronekit2 wait_ready took {waited:.1f} s")
    finally:
        v.close()


@pytest.mark.mavsdk
@pytest.mark.slow
def test_mavsdk_telemetry_position_and_battery(procs: Procs) -> None:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import Telemetry

    p1, p2 = free_port(), free_port()
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--task", "unconstrained"))
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{p2}")
        system = sdk.first_autopilot(timeout_s=60.0)
        assert system is not None
        tel = Telemetry(system)
        tel.set_rate_position(10.0)  # GLOBAL_POSITION_INT: the plant acks the interval
        tel.set_rate_battery(2.0)  # BATTERY_STATUS
        pos = _poll(tel.position, lambda p: p.latitude_deg != 0 and not math.isnan(p.latitude_deg))
        assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-6)
        assert pos.longitude_deg == pytest.approx(8.545594, abs=1e-6)
        assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
        assert pos.absolute_altitude_m == pytest.approx(488.0, abs=0.01)
        bat = _poll(tel.battery, lambda b: b.voltage_v > 0)
        assert bat.voltage_v == pytest.approx(25.2, abs=1e-3)
        assert bat.remaining_percent == pytest.approx(100.0)
        gps = _poll(tel.gps_info, lambda g: g.num_satellites > 0)
        assert gps.num_satellites == 12 and gps.fix_type.name == "FIX_3D"
        health = _poll(tel.health, lambda h: h.is_global_position_ok and h.is_home_position_ok)
        assert health.is_global_position_ok and health.is_home_position_ok
    finally:
        sdk.destroy()
