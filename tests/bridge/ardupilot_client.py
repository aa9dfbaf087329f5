"""A small pymavlink client for the ArduPilot tests: what a GCS or companion computer does to an
ArduCopter (real or the stand-in): streams by SET_MESSAGE_INTERVAL, mode, arming, take-off, and
the Lua command path's SET_ACTUATOR_CONTROL_TARGET (docs/ardupilot.md)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

MODE_GUIDED, MODE_BRAKE, MODE_THEX = 4, 17, 30


@dataclass
class Seen:
    texts: list[tuple[int, str]] = field(default_factory=list)  # (ArduPilot ms, text)
    modes: list[tuple[int, int]] = field(default_factory=list)  # (ArduPilot ms, custom_mode) changes
    heartbeat: Any = None
    t_ms: int = 0  # newest ArduPilot time seen (ms since its boot)
    counts: dict[str, int] = field(default_factory=dict)
    named: dict[str, float] = field(default_factory=dict)


class Client:
    def __init__(self, url: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.m = mavutil.mavlink_connection(
                    url, source_system=245, source_component=190, dialect="ardupilotmega"
                )
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.seen = Seen()
        self.target = 1

    def note(self, msg: Any) -> None:
        s = self.seen
        t = msg.get_type()
        s.counts[t] = s.counts.get(t, 0) + 1
        if hasattr(msg, "time_boot_ms"):
            s.t_ms = max(s.t_ms, int(msg.time_boot_ms))
        elif t == "HIGHRES_IMU":
            s.t_ms = max(s.t_ms, int(msg.time_usec) // 1000)
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            if s.heartbeat is None or s.heartbeat.custom_mode != msg.custom_mode:
                s.modes.append((s.t_ms, int(msg.custom_mode)))
            s.heartbeat = msg
        elif t == "STATUSTEXT":
            s.texts.append((s.t_ms, msg.text))
        elif t == "NAMED_VALUE_FLOAT":
            s.named[msg.name] = float(msg.value)

    def recv(self, timeout_s: float = 1.0, types: Any = None) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.note(msg)
                if types is None or msg.get_type() in types:
                    return msg
            if time.monotonic() > deadline:
                return None

    def wait_heartbeat(self, timeout_s: float = 60.0) -> Any:
        msg = self.recv(timeout_s, ("HEARTBEAT",))
        assert msg is not None, "no HEARTBEAT"
        self.target = msg.get_srcSystem()
        return msg

    def wait_initialised(self, timeout_s: float = 120.0) -> Any:
        """Until ArduPilot's vehicle code has booted: its HEARTBEAT says MAV_STATE_BOOT (1) while
        it initialises, and the end of its boot sets the initial mode (STABILIZE), undoing a
        mode asked for before (acknowledged ACCEPTED all the same)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hb = self.recv(deadline - time.monotonic(), ("HEARTBEAT",))
            if hb is not None and hb.get_srcComponent() == 1 and int(hb.system_status) > 1:
                return hb
        raise AssertionError("ArduPilot did not finish booting (HEARTBEAT system_status BOOT)")

    def in_mode(self, mode: int, timeout_s: float = 5.0) -> bool:
        """A HEARTBEAT with ``mode`` within timeout_s (an accepted mode is not always the mode)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.seen.heartbeat is not None and int(self.seen.heartbeat.custom_mode) == mode:
                return True
            self.recv(0.2, ())
        return False

    def enter_mode(self, mode: int, settle_s: float = 3.0, timeout_s: float = 60.0) -> int:
        """``mode`` asked for until ArduPilot's HEARTBEATs have shown it for ``settle_s`` (wall);
        returns how often it was asked. Just after its boot ArduPilot acknowledges a mode
        (ACCEPTED, the HEARTBEAT shows it) and then drops back to its initial mode, STABILIZE."""
        deadline = time.monotonic() + timeout_s
        asked = 0
        while time.monotonic() < deadline:
            asked += 1
            if self.set_mode(mode) == 0 and self.in_mode(mode):
                t_end = time.monotonic() + settle_s
                while time.monotonic() < t_end and int(self.seen.heartbeat.custom_mode) == mode:
                    self.recv(0.2, ())
                if int(self.seen.heartbeat.custom_mode) == mode:
                    return asked
            self.pump(0.5)
        raise AssertionError(f"mode {mode} not kept: {self.seen.modes[-5:]} {self.seen.texts[-5:]}")

    def command(self, cmd: int, *params: float, wait_s: float = 10.0) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.target, 1, cmd, 0, *p)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            ack = self.recv(deadline - time.monotonic(), ("COMMAND_ACK",))
            if ack is not None and int(ack.command) == cmd:
                return int(ack.result)
        return None

    def set_interval(self, msgid: int, interval_us: float) -> int | None:
        return self.command(511, msgid, interval_us)

    def set_mode(self, mode: int) -> int | None:
        return self.command(176, 1, mode)

    def arm(self, timeout_s: float = 120.0) -> bool:
        """Arm, retried while ArduPilot's pre-arm checks fail (the EKF settling)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.command(400, 1) == 0:
                return True
            self.recv(1.0, ())
        return False

    def actuators(self, time_usec: int, u: Any) -> None:
        controls = [float(x) for x in u] + [0.0] * (8 - len(u))
        self.m.mav.set_actuator_control_target_send(int(time_usec), 0, self.target, 1, controls)

    def pump(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.recv(deadline - time.monotonic(), ())

    def until_sim(self, t_ms: int, wall_timeout_s: float) -> bool:
        """Read until ArduPilot's clock reaches t_ms."""
        deadline = time.monotonic() + wall_timeout_s
        while self.seen.t_ms < t_ms:
            if time.monotonic() > deadline:
                return False
            self.recv(0.5, ())
        return True

    def close(self) -> None:
        self.m.close()


def hover_u() -> list[float]:
    """The contract's motor outputs u at the core's level hover."""
    import numpy as np

    from bridge.ardupilot.params import motor_output_of_omega
    from thex_sitl.model.params import default_vehicle
    from thex_sitl.model.wrench import hover_omega2

    p = default_vehicle()
    return [float(x) for x in motor_output_of_omega(np.sqrt(hover_omega2(p)), p)]


def first_text(seen: Seen, prefix: str) -> tuple[int, str] | None:
    return next(((t, s) for t, s in seen.texts if s.startswith(prefix)), None)
