"""PX4 as the controller process's autopilot (:class:`bridge.autopilot.Autopilot`):
offboard, arming (over MAVLink, or in step with the samples over PX4's Zenoh bridge), Hold and
disarm at the stop, PX4's mode numbers and the ages of its samples.

Also the autopilot of our own MAVLink plant (``thex-sitl plant``), which emulates PX4's MAVLink
conventions (``bridge/plant/px4_conventions.py``). What a real PX4 taught is in docs/facts.md §9–11 and
docs/px4.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from bridge.autopilot import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    ControllerError,
    Link,
    arming_start_us,
    result_name,
)
from bridge.mavlink import codec as C
from bridge.px4.zenoh_px4 import ATTITUDE_WAIT_S, ODOM_MAX_AGE_US, Px4Io
from thex_sitl.types import Command, Measurement

HOLD_STREAM_S = 1.2  # PX4: > 1 s of setpoints before it accepts offboard
OFFBOARD_MODE = 6 << 16  # HEARTBEAT custom_mode of PX4's OFFBOARD main mode
MODE_NAMES = {
    6 << 16: "Offboard",
    4 << 16 | 3 << 24: "Hold",
    3 << 16: "Position",
    2 << 16: "Altitude",
    4 << 16 | 5 << 24: "Return",
    4 << 16 | 6 << 24: "Land",
    1 << 16: "Manual",
    7 << 16: "Stabilized",
}
_ARMING_COMMANDS = ((176, "offboard mode"), (400, "arming"))  # MAV_CMD_DO_SET_MODE, ..._ARM_DISARM
ARM_ATTEMPTS = 5  # in-step sequences tried before a refusal ends the flight
ARM_RETRY_US = 2_000_000  # autopilot time between their starts
PROBE_LEAD_US = 3_000_000  # the Zenoh probe's sample: this long before offboard (autopilot clock)
PROBE_WAIT_US = 500_000  # an unanswered probe is sent again after this (autopilot clock)
PROBE_ATTEMPTS = 3


def _refusal_reason(link: Link, fell_back: bool) -> str:
    """What explains a refused offboard/arming: PX4's last STATUSTEXT, and when our Zenoh
    commands went unanswered, that PX4 gets nothing we publish on Zenoh — neither the commands
    nor the offboard signal it arms on (measured on v1.17 under load: "Arming denied: Resolve
    system health failures first", failsafe_flags.offboard_control_signal_lost)."""
    said = repr(link.texts[-1]) if link.texts else "no STATUSTEXT from PX4"
    if not fell_back:
        return said
    return (
        f"{said}; PX4 answered none of our commands over Zenoh, so it gets none of our "
        "Zenoh samples either (its offboard signal is lost): PX4's zenoh-pico declared its "
        "subscriptions to this session once and they did not take; restart PX4 with this "
        "side listening"
    )


def _require_subscribed(io: Px4Io) -> None:
    assert io.sink is not None
    missing = io.sink.unsubscribed()
    if missing:
        raise ControllerError(
            f"PX4 has not subscribed to {', '.join(missing)} over Zenoh: its "
            "commands and offboard signal would go nowhere (PX4's zenoh-pico "
            "declares its subscriptions once, when it connects; lost, e.g. over "
            "UDP on a loaded machine, they never come back): restart PX4 with "
            "this side listening"
        )


class ZenohProbe:
    """Does PX4 hear what we publish on Zenoh? Before the arming sequence, a disarm
    (MAV_CMD_COMPONENT_ARM_DISARM 0: accepted, and nothing happens while disarmed) goes as a
    vehicle_command over Zenoh; PX4 answers it with a COMMAND_ACK over MAVLink. Unanswered
    within ``PROBE_WAIT_US`` of PX4's clock it is sent again, ``PROBE_ATTEMPTS`` times at
    most; then the flight ends before arming, saying why (instead of five refused armings:
    a PX4 that takes none of our samples never gets the offboard signal it arms on)."""

    def __init__(self, due_us: int) -> None:
        self.due_us = due_us
        self.first_us = -1  # the first probe's sample
        self.sent_us: int | None = None
        self.attempts = 0
        self.done = False

    def step(self, link: Link, io: Px4Io, t_us: int) -> None:
        """At each new sample ``t_us`` until :attr:`done`."""
        assert io.sink is not None
        if self.sent_us is None:
            if t_us >= self.due_us:
                _require_subscribed(io)
                link.acks.pop(MAV_CMD_COMPONENT_ARM_DISARM, None)
                io.sink.send_command(t_us, MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), (245, 190), link.target)
                self.first_us = t_us if self.first_us < 0 else self.first_us
                self.sent_us = t_us
                self.attempts += 1
            return
        if link.acks.pop(MAV_CMD_COMPONENT_ARM_DISARM, None) is not None:
            self.done = True
            if self.attempts > 1:
                link.log(f"PX4 answered our Zenoh probe {self.attempts} of {PROBE_ATTEMPTS}")
            return
        if t_us - self.sent_us < PROBE_WAIT_US:
            return
        if self.attempts >= PROBE_ATTEMPTS:
            raise ControllerError(
                f"PX4 answered none of our commands over Zenoh ({self.attempts} probes from "
                f"t = {self.first_us * 1e-6:.3f} s of its clock): it gets none of our Zenoh "
                "samples either; restart PX4 with this side listening"
            )
        link.log(
            f"PX4 did not answer our Zenoh probe of t = {self.sent_us * 1e-6:.3f} s within "
            f"{PROBE_WAIT_US * 1e-6:g} s of its clock: sent again (probe {self.attempts + 1} "
            f"of {PROBE_ATTEMPTS})"
        )
        self.sent_us, self.due_us = None, t_us


def _arming_schedule(t_mode_us: int) -> tuple[list[tuple[int, int, tuple[float, ...]]], int]:
    """Offboard at t_mode, arming 0.1 s later, the flight's first sample 0.2 s later."""
    return [(t_mode_us, 176, (1.0, 6.0, 0.0)), (t_mode_us + 100_000, 400, (1.0,))], t_mode_us + 200_000


class Px4Autopilot:
    """PX4 (or the plant emulating it); ``io``: PX4's Zenoh bridge for commands and/or telemetry
    (``--commands/--telemetry px4-zenoh``), None for MAVLink only."""

    name = "PX4"
    external_mode = "offboard"
    hold_stream_s = HOLD_STREAM_S
    odom_max_age_us = ODOM_MAX_AGE_US  # PX4's odometry follows EKF2, every other IMU sample
    answers_every_sample = False  # hold setpoints only from the hold stream on (reset)
    first_sample_s = 10.0
    sample_parts = "ODOMETRY + HIGHRES_IMU"

    def __init__(self, io: Px4Io | None = None) -> None:
        self.io = io

    @staticmethod
    def accepts(hb: Any) -> bool:
        return int(hb.autopilot) == 12  # MAV_AUTOPILOT_PX4

    def mode_name(self, custom_mode: int) -> str:
        return MODE_NAMES.get(int(custom_mode), f"custom_mode {custom_mode}")

    def in_external_mode(self, hb: Any) -> bool:
        return int(hb.custom_mode) == OFFBOARD_MODE

    def left_external_text(self, hb: Any) -> str:
        return f"autopilot left offboard (custom_mode {hb.custom_mode})"

    def streams(self, names: list[str]) -> list[str]:
        if self.io is not None and self.io.source is not None:  # PX4's Zenoh topics replace them
            return [n for n in names if n not in self.io.MAVLINK_REPLACED]
        return names

    def configure_streams(self, link: Link, interval_us: int) -> None:
        return None

    # ------------------------------------------------------------------ setpoints
    def send(
        self, link: Link, cmd: Command | None, omega: Any, seq: int, t_usec: int, also: tuple[Any, ...]
    ) -> None:
        if self.io is not None and self.io.send(omega, t_usec):
            if also:
                link.send_mavlink(list(also))
            return
        link.send_mavlink([C.setpoint_values(cmd, omega, seq, t_usec, *link.target), *also])

    # ------------------------------------------------------------------ arming
    def arm(self, link: Link, hold: Any, stream_hold: Callable[[], None], meas: Measurement) -> Measurement:
        if self.io is not None and self.io.sink is not None:
            return self._arm_in_step(link, hold)
        return self._arm_over_mavlink(link, stream_hold, meas)

    def _arm_over_mavlink(
        self, link: Link, stream_hold: Callable[[], None], meas: Measurement
    ) -> Measurement:
        r = link.command(176, 1, 6, 0, keep_streaming=stream_hold)
        if r != 0:
            raise ControllerError(f"offboard mode refused (MAV_RESULT {r})")
        r = link.command(400, 1, keep_streaming=stream_hold)
        if r != 0:
            raise ControllerError(f"arming refused (MAV_RESULT {r}): {link.texts[-1:]}")
        link.armed = True
        # A real-time autopilot's clock ran while it was disarmed: start the flight (and the
        # controller's timestamp checks) from a sample taken after arming. A lockstep simulator
        # sends none (its clock waits for our first setpoint), so the wait is short.
        t_wait = time.monotonic() + 0.3
        while time.monotonic() < t_wait and not link.stop_requested:
            stream_hold()
            fresh = link.fresh_sample(C.usec(meas.t_s))
            if fresh is not None:
                return fresh
            link.pump(0.002)
        return meas

    def _arm_in_step(self, link: Link, hold: Any) -> Measurement:
        """Offboard and arming as vehicle_command over PX4's Zenoh bridge, each sent with the
        setpoint of a fixed sample, and the flight from a fixed sample: in a lockstep chain the
        commander then acts at the same simulated times in every run (a MAVLink command lands
        at whatever time it happens to arrive). With ``arm_at_s`` the schedule is absolute on
        the autopilot's clock: offboard at arm_at_s, arming 0.1 s later, the flight 0.2 s later.
        A refusal starts the sequence again ``ARM_RETRY_US`` later, ``ARM_ATTEMPTS`` times at
        most."""
        io = self.io
        assert io is not None and io.sink is not None
        t_mode = arming_start_us(link, "the autopilot's clock")
        link.log(
            f"offboard at t = {t_mode * 1e-6:.3f} s of the autopilot's clock, arming 0.1 s "
            "and the flight 0.2 s later (over Zenoh, in step with the samples)"
        )
        sched, t_fly = _arming_schedule(t_mode)
        probe = ZenohProbe(t_mode - PROBE_LEAD_US)
        attempts = 1
        answered = -1
        acks = link.acks
        sent: dict[int, tuple[float, tuple[float, ...]]] = {}  # command → (wall time, params)
        # Time-outs on the wall clock count from progress, not from the start: reaching --arm-at
        # can take long (a chain paced to real time, a loaded machine); a stalled clock or
        # commands left unanswered for long end the wait.
        t_progress = time.monotonic()
        t_first_cmd: float | None = None
        fell_back = False  # a command went over MAVLink: PX4 did not answer it over Zenoh
        while not link.stop_requested:
            t = link.clock_us()
            if t != answered:  # a new sample: answer it (hold), with a command when one is due
                t_progress = time.monotonic()
                refused = [
                    (what, acks[cmd])
                    for cmd, what in _ARMING_COMMANDS
                    if cmd in sent and acks.get(cmd, 0) != 0
                ]
                if refused:
                    what, result = refused[0]
                    if attempts >= ARM_ATTEMPTS:
                        raise ControllerError(
                            f"{what} refused (MAV_RESULT {result}) {attempts} "
                            f"times: {_refusal_reason(link, fell_back)}"
                        )
                    # PX4 refuses while a health check fails (an estimator not yet settled): the
                    # whole sequence again, at a fixed later sample so a lockstep run stays in step
                    sched, t_fly = _arming_schedule(t_mode + attempts * ARM_RETRY_US)
                    attempts += 1
                    link.log(
                        f"{what} refused (MAV_RESULT {result}): "
                        f"{_refusal_reason(link, fell_back)}; again at "
                        f"t = {sched[0][0] * 1e-6:.3f} s (attempt {attempts} of "
                        f"{ARM_ATTEMPTS})"
                    )
                    for cmd, _ in _ARMING_COMMANDS:
                        acks.pop(cmd, None)
                    sent.clear()
                    t_first_cmd = None
                if not sched and t >= t_fly:
                    if acks.get(176) == 0 and acks.get(400) == 0:
                        break  # this sample is the flight's first: its command is the flight's
                    link.log_once(
                        "acks late",
                        "the autopilot's COMMAND_ACK came after the "
                        "flight's start sample: this run's start is not reproducible",
                    )
                if (problem := io.key_problem()) is not None:
                    raise ControllerError(problem)  # PX4's keys are not ours (zenoh_keys)
                if not probe.done:
                    probe.step(link, io, t)
                    if probe.done and t >= sched[0][0]:  # probed late: the sequence from the next sample
                        t_mode = t + 1
                        sched, t_fly = _arming_schedule(t_mode)
                        link.log(
                            f"offboard moved to t = {t_mode * 1e-6:.3f} s, after the Zenoh probe "
                            "(this run's start is not reproducible)"
                        )
                elif sched and t >= sched[0][0]:
                    _require_subscribed(io)
                    _, cmd, params = sched.pop(0)
                    acks.pop(cmd, None)
                    io.sink.send_command(t, cmd, params, (245, 190), link.target)
                    sent[cmd] = (time.monotonic(), tuple(float(x) for x in params))
                    t_first_cmd = t_first_cmd or sent[cmd][0]
                link.send_setpoint(None, hold, 0, t)  # after the command: PX4 has it first
                answered = t
            now = time.monotonic()
            for cmd, (t_sent, params) in sent.items():
                if cmd not in acks and now - t_sent > 5.0:  # unanswered over Zenoh
                    link.log_once(
                        f"fallback {cmd}",
                        f"no COMMAND_ACK for vehicle_command {cmd} "
                        "over Zenoh: sending it over MAVLink (this run's start is not "
                        "reproducible)",
                    )
                    link.send_command_long(cmd, params)
                    sent[cmd] = (now, params)
                    fell_back = True
            now = time.monotonic()
            if now - t_progress > 10.0:
                raise ControllerError(
                    "the autopilot's telemetry stopped for 10 s before arming "
                    f"(acks {acks}, last messages {link.texts[-2:]})"
                )
            if (
                t_first_cmd is not None
                and now - t_first_cmd > 30.0
                and not (acks.get(176) == 0 and acks.get(400) == 0)
            ):
                raise ControllerError(
                    "no COMMAND_ACK for offboard and arming within 30 s "
                    f"(acks {acks}, last messages {link.texts[-2:]})"
                )
            link.pump(0.001)
        link.armed = True
        return link.take_sample()

    # ------------------------------------------------------------------ stop
    def safe_stop(self, link: Link, hover: Any, t_usec: int) -> str:
        """Hover setpoints, Hold mode, disarm (each step bounded in time): a PX4 in the air
        refuses to disarm ("Disarming denied: not landed") and holds position in Hold, which is
        the safe state. Returns the stop's log line."""
        for _ in range(3):
            link.send_setpoint(None, hover, 0, t_usec)
        # 4 tries each: on a link losing 20 % of its datagrams 2 tries left the disarm
        # unheard in ~4 % of flights (the autopilot then waits for its offboard failsafe)
        n_texts = len(link.texts)
        hold = link.command(MAV_CMD_DO_SET_MODE, 1, 4, 3, retries=4, timeout_s=0.5)  # Hold
        disarm = link.command(MAV_CMD_COMPONENT_ARM_DISARM, 0, retries=4, timeout_s=0.5)
        link.armed = disarm != 0
        link.next_heartbeat(1.5)  # the autopilot's next HEARTBEAT says what it did
        said = [t for t in link.texts[n_texts:] if "isarm" in t or "Hold" in t]
        return f"stop: hover setpoints sent; Hold {result_name(hold)}, disarm {result_name(disarm)}" + (
            f" ({said[-1]!r})" if said else ""
        )

    def check_vehicle(self, link: Link, p: Any, label: str) -> tuple[bool | None, str]:
        return check_px4_vehicle(link, p, label)

    def state_hint(self, armed: bool, mode: str) -> str:
        return (
            ": it holds position; land it from the ground station (or let it land)"
            if armed and mode == "Hold"
            else ""
        )

    def explains(self, text: str) -> bool:
        return False  # PX4 says why before its mode changes: the text at the end is its word

    def problem(self) -> str | None:
        """PX4's Zenoh keys and ours do not meet (checked at most 5 times a second)."""
        return self.io.key_problem() if self.io is not None else None

    # ------------------------------------------------------------------ PX4's Zenoh telemetry
    def ignores(self, msg: Any) -> bool:
        return self.io is not None and self.io.ignores(msg)

    def wake_fds(self) -> tuple[int, ...]:
        return self.io.wake_fds() if self.io is not None else ()

    def busy(self) -> bool:
        return self.io is not None and self.io.pending is not None  # waiting for its attitude

    def take(self) -> Any:
        return self.io.take() if self.io is not None else None

    def imu_stamps(self) -> list[int] | None:
        return self.io.imu_stamps if self.io is not None and self.io.source is not None else None

    def receivers(self) -> list[Any]:
        return [getattr(self.io, "source", None)]

    def summary(self) -> list[str]:
        io = self.io
        if io is None or io.source is None:
            return []
        return [
            f"  PX4 Zenoh telemetry: {io.superseded} IMU samples superseded before they "
            f"completed, {io.attitude_late} without their attitude (waited "
            f"{1e3 * ATTITUDE_WAIT_S:g} ms), {io.attitude_behind} with EKF2's attitude of the sample "
            "before (carried forward)"
        ]

    def close(self) -> None:
        if self.io is not None:
            self.io.close()


# ---------------------------------------------------------------------- the vehicle it flies
GEOMETRY_KEYS = ("PX", "PY", "PZ", "AX", "AY", "AZ", "KM")
POSITION_TOL_M = 2e-3  # PX, PY, PZ: metres (PX4 stores float32; the airframe rounds to 1 µm)
AXIS_TOL = 0.01  # AX, AY, AZ: components of the unit thrust axis (~0.6°)
KM_TOL = 0.02  # KM: relative (and 1e-5 m absolute)


def geometry_params() -> list[str]:
    """The PX4 parameters that say which vehicle it flies (control allocation, docs/px4.md)."""
    return ["CA_ROTOR_COUNT"] + [f"CA_ROTOR{i}_{k}" for i in range(6) for k in GEOMETRY_KEYS]


def geometry_differences(values: dict[str, float], p: Any) -> list[str]:
    """Where PX4's control allocation (``values``: parameter → value) is not vehicle ``p``'s
    (``bridge.px4.airframe.rotor_params``), one text per difference, e.g.
    ``CA_ROTOR2_PX 0.2 (ours 0.25)``; [] when it is this vehicle."""
    from bridge.px4.airframe import rotor_params

    ours = rotor_params(p)
    out = []
    n = values.get("CA_ROTOR_COUNT")
    if n is not None and int(n) != len(ours):
        out.append(f"CA_ROTOR_COUNT {int(n)} (ours {len(ours)})")
    for i, r in enumerate(ours):
        theirs = {k: values.get(f"CA_ROTOR{i}_{k}") for k in GEOMETRY_KEYS}
        ax = [a for a in (theirs["AX"], theirs["AY"], theirs["AZ"]) if a is not None]
        norm = math.sqrt(sum(a * a for a in ax)) if len(ax) == 3 else 0.0
        for k in GEOMETRY_KEYS:
            v = theirs[k]
            if v is None:
                continue
            if k.startswith("P"):
                bad = abs(v - r[k]) > POSITION_TOL_M
            elif k.startswith("A"):
                bad = len(ax) == 3 and (norm == 0.0 or abs(v / norm - r[k]) > AXIS_TOL)
            else:
                bad = abs(v - r[k]) > max(1e-5, KM_TOL * abs(r[k]))
            if bad:
                out.append(f"CA_ROTOR{i}_{k} {v:.4g} (ours {r[k]:.4g})")
    return out


def check_px4_vehicle(link: Any, p: Any, label: str) -> tuple[bool | None, str]:
    """(same vehicle?, one line) from PX4's control-allocation parameters read over ``link``
    (``read_params``); None when they cannot be read (not a PX4 that has them)."""
    names = geometry_params()
    from bridge.plant.px4_conventions import decode_param  # PX4's byte-wise integers

    def read(which: list[str], retries: int = 2) -> dict[str, float]:
        got = link.read_params(which, timeout_s=0.5, retries=retries)
        return {n: decode_param(v, t) for n, (v, t) in got.items()}

    count = read(names[:1])
    if "CA_ROTOR_COUNT" not in count:
        return None, "vehicle not checked: the autopilot did not answer CA_ROTOR_COUNT"
    first = read(names[1:2], retries=1)  # an autopilot without the geometry: one wait, not 42
    values = {**count, **first, **(read(names[2:]) if first else {})}
    missing = [n for n in names if n not in values]
    diffs = geometry_differences(values, p)
    if diffs:
        more = f" and {len(diffs) - 2} more" if len(diffs) > 2 else ""
        return False, (
            f"the autopilot's vehicle is not {label}: {'; '.join(diffs[:2])}{more} "
            "(PX4's CA_ROTOR* parameters)"
        )
    if len(missing) == len(names) - 1:
        return None, (
            "vehicle not checked: the autopilot has no CA_ROTORn_PX..KM parameters "
            f"(CA_ROTOR_COUNT {int(values['CA_ROTOR_COUNT'])})"
        )
    tail = f" ({len(missing)} of them unanswered)" if missing else ""
    return True, f"vehicle: PX4's control allocation is {label}'s{tail}"
