"""``px4-sim`` following the controller's commands: the chain plant ⇄ PX4 ⇄ controller in lockstep.

PX4 and ``px4-sim`` alone are in lockstep already (HIL_SENSOR sets PX4's clock; PX4 answers
with HIL_ACTUATOR_CONTROLS). An external controller flying through PX4's Zenoh bridge is a third
party on its own clock: without this, PX4 and the plant run as fast as they can beside it and
the result depends on the CPU (docs/facts.md §11). With it, ``px4-sim`` subscribes to the very topic
the controller commands PX4 with (``actuator_motors``, :data:`SYNC_SELECTOR`) and, for each sample k, holds
the simulation clock until

1. the controller's command for sample k has arrived (``timestamp_sample`` ≥ t_k − dt/2: the
   controller stamps its command with the ``sensor_combined`` time it answers) — or, when PX4's
   sensor pipeline runs one sample behind (its ``vehicle_attitude`` published at t_k is of the
   sample before, :data:`ESTIMATE_SELECTOR`), the command for that sample: PX4 publishes t_k's
   IMU sample only after the next HIL_SENSOR, so no command for t_k can come before we step
   (docs/px4.md "The hang"), and
2. while PX4 is armed, PX4's HIL_ACTUATOR_CONTROLS carries that command (PX4's PWM stage
   quantises u to 1/1000: matched within :data:`MATCH_TOL`), i.e. the command went through PX4.

The plant then steps with PX4's outputs. Every party sees the same sequence of values whatever
the machine's speed. The sync engages with the controller's first command and disengages when
no command (or no matching output) has come for ``timeout_s`` of wall time — a dead or departed
controller — so PX4's failsafe can fly the vehicle in PX4-only lockstep; a later command
engages it again.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

from bridge.px4 import cdr

# the controller's actuator_motors under either generation's key (bridge.px4.zenoh_keys):
# rt/fmu/in/actuator_motors (2025-07), 0/fmu/in/actuator_motors/px4_msgs::…/RIHS01_… (v1.17+)
SYNC_SELECTOR = "*/fmu/in/actuator_motors/**"
ESTIMATE_SELECTOR = "*/fmu/out/vehicle_attitude/**"  # PX4's output, same two schemes
MATCH_TOL = 1.5e-3  # PX4 PWM outputs: integer µs over 1000..2000 → u in steps of 1e-3
N_MOTORS = 6


def controls_match(px4_controls: Any, u_cmd: Any, tol: float = MATCH_TOL) -> bool:
    """PX4's HIL_ACTUATOR_CONTROLS motor outputs equal the commanded u (NaN = off = 0)."""
    for i in range(N_MOTORS):
        u = float(u_cmd[i])
        u = 0.0 if math.isnan(u) else min(1.0, max(0.0, u))
        if abs(float(px4_controls[i]) - u) > tol:
            return False
    return True


def quantised_controls(u_cmd: Any) -> list[float]:
    """The motor outputs PX4 makes of a command: u clipped to [0, 1] on 1 µs of 1000..2000 PWM."""
    out = [0.0] * 16
    for i in range(N_MOTORS):
        u = float(u_cmd[i])
        out[i] = 0.0 if math.isnan(u) else round(min(1.0, max(0.0, u)) * 1000.0) / 1000.0
    return out


class ControllerSync:
    """Latest controller command seen on Zenoh (``actuator_motors``), with a wake-up pipe for
    the simulator's ``select`` loop."""

    def __init__(
        self, locator: str, key: str = SYNC_SELECTOR, xcdr1: bool = False, timeout_s: float = 1.0
    ) -> None:
        from bridge.px4.zenoh_px4 import WakePipe, open_session

        self.layout = cdr.ACTUATOR_MOTORS.with_rule(xcdr1)
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._cmds: deque[tuple[int, tuple[float, ...], float]] = deque(maxlen=64)
        self.att_layout = cdr.VEHICLE_ATTITUDE.with_rule(xcdr1)
        self._behind: deque[tuple[int, int]] = deque(maxlen=64)  # (published, sample) µs, sample < published
        self.rejected = 0
        self.received = 0
        self.engaged = False
        self.disengagements = 0
        self.wake = WakePipe()
        self.rfd = self.wake.rfd
        self.session = open_session(locator, "connect")
        self.sub = self.session.declare_subscriber(key, self._on_sample)
        self.est_sub = self.session.declare_subscriber(ESTIMATE_SELECTOR, self._on_estimate)

    def _on_sample(self, sample: Any) -> None:
        try:
            m = self.layout.decode(bytes(sample.payload.to_bytes()))
            t = int(m["timestamp_sample"])
            u = tuple(float(x) for x in m["control"][:N_MOTORS])
        except (ValueError, TypeError, KeyError) as exc:  # struct.error is a ValueError
            del exc
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            self._cmds.append((t, u, time.monotonic()))
            self.received += 1
        self.wake.notify()

    def _on_estimate(self, sample: Any) -> None:
        try:
            m = self.att_layout.decode(bytes(sample.payload.to_bytes()))
            t_pub, t_sample = int(m["timestamp"]), int(m["timestamp_sample"])
        except (ValueError, TypeError, KeyError):
            return  # not ours to judge: the controller's gates count PX4's bad samples
        if 0 < t_sample < t_pub:
            with self._lock:
                self._behind.append((t_pub, t_sample))
            self.wake.notify()

    def processed_at(self, t_usec: int) -> int:
        """The newest IMU sample PX4 has processed at its clock ``t_usec``: ``t_usec`` itself, or
        the sample of the attitude it published then when its pipeline is behind."""
        with self._lock:
            for t_pub, t_sample in reversed(self._behind):
                if t_pub == t_usec:
                    return t_sample
                if t_pub < t_usec:
                    break
        return t_usec

    def drain_wakeups(self) -> None:
        self.wake.drain()

    def command_for(self, t_usec: int, half_dt_usec: int) -> tuple[tuple[float, ...], float] | None:
        """(u, arrival time) of the newest command for the sample at ``t_usec`` (or for the sample
        PX4 had processed by then, :meth:`processed_at`), else None."""
        t_need = self.processed_at(t_usec)
        with self._lock:
            for t, u, arrived in reversed(self._cmds):
                if t >= t_need - half_dt_usec:
                    return u, arrived
        return None

    def newest_stamp(self) -> int | None:
        """``timestamp_sample`` (µs) of the newest command received, None before any."""
        with self._lock:
            return self._cmds[-1][0] if self._cmds else None

    def last_arrival(self) -> float:
        with self._lock:
            return self._cmds[-1][2] if self._cmds else -math.inf

    def close(self) -> None:
        try:
            self.sub.undeclare()
            self.est_sub.undeclare()
            self.session.close()
        finally:
            self.wake.close()
