"""The controller process through ArduPilot (bridge/ardupilot/autopilot.py), against the command
contract of docs/ardupilot.md: identified by HEARTBEAT, streams by SET_MESSAGE_INTERVAL, mode 30
then arming (retried while pre-arm checks fail), one SET_ACTUATOR_CONTROL_TARGET per period with
the motor outputs u_i, the flight over when ArduPilot leaves mode 30 (its command-loss failsafe
to BRAKE), BRAKE and disarm at the stop. The ArduPilot here is a small MAVLink responder on
loopback (real frames), not ArduPilot: it does what the contract says ArduPilot and the script
do, and records what it got."""

from __future__ import annotations

import math
import re
import threading
import time
from typing import Any

import numpy as np
import pytest

from bridge.ardupilot.autopilot import (
    MODE_BRAKE,
    MODE_THEX,
    ArduPilotAutopilot,
    motor_outputs,
)
from bridge.controller.node import ControllerNode, ControllerOptions
from bridge.mavlink.link import Endpoint, free_port
from thex_sitl.sim.spec import RunSpec


def test_motor_outputs_follow_the_contract() -> None:
    u = motor_outputs([100.0, 200.0, 300.0, math.nan, 50.0, 1e6], 100.0, 300.0)
    assert u == [0.0, 0.5, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0]


class FakeArduPilot:
    """ArduCopter + the THEX script as the contract describes them, at ``hz`` (paced by the
    wall clock, stamped on its own):
    HEARTBEAT (autopilot 3, custom_mode), HIGHRES_IMU (boot µs) with LOCAL_POSITION_NED and
    ATTITUDE_QUATERNION of the same millisecond once their intervals are set, DO_SET_MODE and
    arming (``deny`` refusals first, with a PreArm STATUSTEXT), disarm refused while flying;
    a stream interval under 3 ms DENIED (its 400 Hz loop; it does not answer SCHED_LOOP_RATE);
    after ``brake_after`` commands in mode 30 it switches to BRAKE, as the script's loss
    failsafe does."""

    def __init__(
        self,
        port: int,
        ctl_port: int,
        hz: float = 200.0,
        deny: int = 1,
        brake_after: int = 60,
        url: str | None = None,
    ) -> None:
        self.ep = Endpoint(url or f"udp:127.0.0.1:{port}:{ctl_port}", 1, 1)
        self.hz = hz
        self.deny = deny
        self.brake_after = brake_after
        self.mode = 5  # LOITER
        self.armed = False
        self.intervals: dict[int, float] = {}
        self.intervals_denied: list[float] = []
        self.intervals_asked: list[float] = []
        self.commands: list[tuple[int, list[float], tuple[int, int]]] = []
        self.modes_asked: list[int] = []
        self.disarm_asked = 0
        self.k = 0
        self.stop = False
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def heartbeat(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self.ep.send(self.ep.d.MAVLink_heartbeat_message(13, 3, base, self.mode, 4, 3))

    def ack(self, cmd: int, result: int) -> None:
        self.ep.send(self.ep.d.MAVLink_command_ack_message(cmd, result, 0, 0, 245, 190))

    def run(self) -> None:
        d = self.ep.d
        t_hb = t_imu = 0.0
        while not self.stop:
            now = time.monotonic()
            if now >= t_hb:
                self.heartbeat()
                t_hb = now + 1.0
            if now >= t_imu and 105 in self.intervals:
                self.k += 1  # its clock: 1/hz per sample, whatever the wall clock does
                t_us = 1_000_000 + round(self.k * 1e6 / self.hz)
                ms = t_us // 1000
                out = [
                    d.MAVLink_highres_imu_message(
                        t_us, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0, 0x3F
                    )
                ]
                if 32 in self.intervals:
                    out.append(d.MAVLink_local_position_ned_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                if 31 in self.intervals:
                    out.append(d.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                self.ep.send_many(out)
                t_imu = now + 1.0 / self.hz
            for m in self.ep.poll(0.001):
                self.on_message(m)

    def on_message(self, m: Any) -> None:
        t = m.get_type()
        if t == "SET_ACTUATOR_CONTROL_TARGET":
            self.commands.append(
                (
                    int(m.time_usec),
                    [float(x) for x in m.controls],
                    (int(m.target_system), int(m.target_component)),
                )
            )
            if self.armed and self.mode == MODE_THEX:
                self.brake_after -= 1
                if self.brake_after == 0:
                    self.mode = MODE_BRAKE
                    self.ep.send(self.ep.d.MAVLink_statustext_message(2, b"thex: commands lost, BRAKE"))
                    self.heartbeat()
        elif t == "TIMESYNC" and m.tc1 == 0:
            self.ep.send(self.ep.d.MAVLink_timesync_message(time.monotonic_ns(), m.ts1))
        elif t == "COMMAND_LONG":
            cmd = int(m.command)
            if cmd == 511:
                self.intervals_asked.append(float(m.param2))
                if 0 < m.param2 < 3000:  # under 0.8 of its 400 Hz loop, in whole ms: DENIED
                    self.intervals_denied.append(float(m.param2))
                    self.ep.send(
                        self.ep.d.MAVLink_statustext_message(
                            6,
                            f"Requested rate for message ID {int(m.param1)} too fast. Increase "
                            "SCHED_LOOP_RATE".encode(),
                        )
                    )
                    self.ack(cmd, 2)
                    return
                self.intervals[int(m.param1)] = float(m.param2)
                self.ack(cmd, 0 if int(m.param1) in (105, 32, 31) else 3)
            elif cmd == 176:
                self.modes_asked.append(int(m.param2))
                self.mode = int(m.param2)
                self.ack(cmd, 0)
                self.heartbeat()
            elif cmd == 400 and m.param1 == 1.0:
                if self.deny > 0:
                    self.deny -= 1
                    self.ep.send(self.ep.d.MAVLink_statustext_message(3, b"PreArm: EKF attitude is bad"))
                    self.ack(cmd, 4)
                else:
                    self.armed = True
                    self.ack(cmd, 0)
                    self.heartbeat()
            elif cmd == 512 and int(m.param1) == 148:  # REQUEST_MESSAGE(AUTOPILOT_VERSION)
                self.ack(cmd, 0)
                self.ep.send(
                    self.ep.d.MAVLink_autopilot_version_message(
                        0xFFFF | 8192, 4 << 24 | 7 << 16, 0, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0, 0, 0
                    )
                )
            elif cmd == 400:
                self.disarm_asked += 1
                self.ep.send(self.ep.d.MAVLink_statustext_message(3, b"Disarm: not landed"))
                self.ack(cmd, 4)
                self.heartbeat()
            else:
                self.ack(cmd, 3)

    def close(self) -> None:
        self.stop = True
        self.thread.join(2.0)
        self.ep.close()


@pytest.mark.mavlink
@pytest.mark.slow
def test_a_flight_through_ardupilot_ends_cleanly_when_its_failsafe_takes_over(
    monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    import bridge.ardupilot.autopilot as AP

    monkeypatch.setattr(AP, "ARM_RETRY_US", 200_000)
    ctl_port, ap_port = free_port(), free_port()
    ap = FakeArduPilot(ap_port, ctl_port, hz=200.0, deny=1, brake_after=60)
    spec = RunSpec(task="unconstrained", duration_s=1.0, seed=1)
    node = ControllerNode(
        spec, ControllerOptions(url=f"udp:127.0.0.1:{ctl_port}", quiet=False, heartbeat_timeout_s=5.0)
    )
    try:
        result = node.run()
    finally:
        ap.close()
    out = capsys.readouterr().out
    plant = node.plant
    assert isinstance(plant.autopilot, ArduPilotAutopilot)
    # the control rate followed ArduPilot's IMU stream (200 Hz), the streams were asked for
    assert node.side.task.control_rate_hz == 200.0, out
    assert set(ap.intervals) >= {105, 32, 31}
    # mode 30 before arming, one refusal (PreArm) then armed; BRAKE asked at the stop
    assert ap.modes_asked[0] == MODE_THEX and ap.modes_asked[-1] == MODE_BRAKE
    assert "arming refused" in out and "PreArm: EKF attitude is bad" in out
    assert "armed in THEX Offboard (mode 30), flying" in out
    # the script's failsafe: the flight ended there, the rows flown so far are the result
    assert plant.ended is not None and "left THEX Offboard (mode 17, BRAKE)" in plant.ended
    assert "thex: commands lost" in plant.ended
    n = len(result.log.t_s)
    assert 20 <= n <= 60, n  # one row per command taken in mode 30, up to the 60th
    # every flight command is the contract's: group 0, u in [0, 1] from the commanded ω, to 1/1
    p = node.side.params
    flight = [c for c in ap.commands if c[0] > 0]
    assert flight and all(tgt == (1, 1) for _, _, tgt in flight)
    om = result.log.omega_cmd
    want = motor_outputs(om[-1], p.omega_min_rad_s, p.omega_max_rad_s)
    assert any(np.allclose(u, want, atol=1e-6) for _, u, _ in flight[-5:])
    assert all(0.0 <= x <= 1.0 for _, u, _ in flight for x in u)
    # the stop: ArduPilot's own word, disarm refused in the air: it holds in BRAKE
    assert ap.disarm_asked >= 1
    assert node.final_state is not None and node.final_state.startswith("autopilot ARMED, BRAKE")
    assert "holds position" in node.final_state


@pytest.mark.mavlink
@pytest.mark.slow
@pytest.mark.parametrize(("link", "rate_hz"), [("udp", 100.0), ("pty", 100.0), ("udp", 1000.0)])
def test_hil_check_and_shadow_know_ardupilot(link: str, rate_hz: float) -> None:
    """hil-check on an ArduPilot, over UDP and over a serial pty: its identity and mode by name,
    its pose streams (it has no ODOMETRY) asked for and accepted, and the shadow run through the
    ArduPilot autopilot (no command, no mode change, nothing armed). 1 kHz wanted: asked every
    5 ms (ArduPilot DENIES 1 ms) and judged against 200 Hz."""
    from bridge_helpers import pty_pair

    from bridge.controller.hilcheck import HilOptions, format_table, run_checks

    ctl_port, ap_port = free_port(), free_port()
    stop = None
    if link == "pty":
        dev_ap, dev_check, stop = pty_pair()
        ap = FakeArduPilot(0, 0, hz=100.0, url=f"serial:{dev_ap}:921600")
        url = f"serial:{dev_check}:921600"
    else:
        ap = FakeArduPilot(ap_port, ctl_port, hz=min(rate_hz, 200.0))
        url = f"udp:127.0.0.1:{ctl_port}"
    try:
        checks = run_checks(
            HilOptions(url=url, task="unconstrained", duration_s=1.0, rate_hz=rate_hz, min_rate_fraction=0.3)
        )
    finally:
        ap.close()
        if stop is not None:
            stop.set()
    table = format_table(checks)
    rows = {c.name: c for c in checks}
    assert "ARDUPILOTMEGA, mode 5 (LOITER)" in rows["heartbeat"].measured, table
    assert rows["identity"].ok and rows["identity"].measured.startswith("sw 4.7.0"), table
    for n in ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
        assert "(ack 0)" in rows[f"rate {n}"].measured, table
    assert "rate ODOMETRY" not in rows, table
    shadow = rows["shadow run"]
    steps = re.search(r"(\d+)/(\d+) steps", shadow.measured)
    assert steps is not None and int(steps.group(2)) == min(rate_hz, 200), table
    assert int(steps.group(1)) >= 0.9 * int(steps.group(2)), table
    assert ap.intervals_denied == [], table
    if rate_hz > 200:
        assert set(ap.intervals_asked) == {5000.0, 0.0}, ap.intervals_asked  # 0: restored
        assert (
            "every 5 ms: ArduPilot streams whole ms of its 400 Hz loop" in rows["rate HIGHRES_IMU"].measured
        ), table
    assert "vehicle not checked" in shadow.measured, table
    # read-only: no mode asked, nothing armed, no motor command
    assert ap.modes_asked == [] and not ap.armed and ap.disarm_asked == 0, table
    assert not any(c[0] > 0 for c in ap.commands), table
