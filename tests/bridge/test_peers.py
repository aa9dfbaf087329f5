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

from bridge import codec as C
from bridge import dialect
from bridge.link import free_port
from thex_sitl.sim.task import load_task

BIN = Path(sys.executable).parent


def _poll(fn, ok, timeout_s: float = 10.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while True:
        v = fn()
        if ok(v) or time.monotonic() > deadline:
            return v
        time.sleep(0.05)


@pytest.mark.slow
def test_mavsdk_discovers_reads_and_arms_the_plant(procs: Procs) -> None:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    p1, p2 = free_port(), free_port()
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet",
                    "--task", "unconstrained"))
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
        assert [acc.forward_m_s2, acc.right_m_s2, acc.down_m_s2] == pytest.approx(
            [0.0, 0.0, -9.81], abs=0.05)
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
    procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet",
                    "--task", "unconstrained"))
    tlog = tmp_path / "mavproxy.tlog"
    mp = procs.start([str(BIN / "mavproxy.py"), f"--master=udpin:127.0.0.1:{p2}",
                      "--non-interactive", "--daemon", f"--state-basedir={tmp_path}",
                      f"--logfile={tlog}", "--default-modules=param"],
                     stdin=subprocess.DEVNULL)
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
def test_pymavlink_reads_the_tlogs_our_processes_write(procs: Procs, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from pymavlink import mavutil

    p1, p2 = free_port(), free_port()
    plant = procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet",
                            "--exit-after-flight", "--task", "unconstrained",
                            "--tlog", str(tmp_path / "plant.tlog")))
    ctrl = procs.start(cli("controller", "--connect", f"udp:127.0.0.1:{p2}", "--quiet",
                           "--task", "unconstrained", "--duration", "0.3", "--no-plots",
                           "--out", str(tmp_path), "--tlog", str(tmp_path / "ctrl.tlog")))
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
