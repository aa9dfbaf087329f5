"""``thex-sitl controller --connect URL``: the core's controller flying over MAVLink.

Sequence: wait for the autopilot's HEARTBEAT; request the streams it needs at the control rate
(ODOMETRY, HIGHRES_IMU, ESC_STATUS, FT_SAMPLE unless FT comes over Zenoh, and the simulator's
SIM_GROUND_TRUTH — a real autopilot refuses it and the log then holds the estimates); wait
for the first complete measurement and ``reset`` the controller; stream hold setpoints
(PX4 wants > 1 s of stream), switch to offboard, arm; then one controller step per new
measurement (a HIGHRES_IMU sample completes a period). At the end of the task, or on Ctrl-C /
SIGTERM: hover setpoints, mode Hold, disarm, files closed, summary printed.

What a real PX4 taught (docs/facts.md §9–11), each handled here:

- No ESC_STATUS without ESC telemetry: measured speeds are only required with
  ``omega2_source = measured``; otherwise, when none arrive, the speeds are the last command's.
- Positions are local to where the autopilot's estimator initialised: ``origin`` (default the
  task's start position, where the SITL spawns the vehicle and PX4 boots) maps them into W.
- The control rate follows the autopilot: with no ``--rate``, an IMU stream at another rate than
  the task's (a PX4's 250 Hz) rebuilds the controller at the measured rate before the flight.
- The hold stream before arming answers each new sample (a lockstep chain advances only as the
  controller answers), for 1.2 s of the telemetry's clock (PX4 wants > 1 s of setpoints).
- A flight ends, with hover setpoints and the results written, when the autopilot disarms or
  leaves offboard; the reason (and its last STATUSTEXT) is printed and the exit code is 3.

``--shadow`` computes and logs commands from live telemetry and sends nothing (no arming).
The controller object is built by the core's ``build_controller`` with the run's seed, exactly
as ``simulate`` builds it.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, replace
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np

from bridge import codec as C
from bridge import controller_arming as arming
from bridge.controller_arming import ControllerError
from bridge.controller_record import FlightRecord
from bridge.controller_report import LoopStats, print_summary
from bridge.link import Endpoint
from bridge.loop import ControllerSide, Truth, truth_of
from bridge.px4.zenoh_px4 import ODOM_MAX_AGE_US
from bridge.record import EventLog, event_log_for
from bridge.signing import load_key
from thex_sitl.model.wrench import hover_omega2
from thex_sitl.sim.runner import RunResult, RunSpec, frozen_heap
from thex_sitl.warmup import warm_up

NEEDED = ("ODOMETRY", "HIGHRES_IMU", "ESC_STATUS")  # ESC_STATUS: requested, required only if used
ESC_GRACE_S = 0.5  # wait this long for a first ESC_STATUS before using commanded speeds
HOLD_STREAM_S = 1.2  # PX4: > 1 s of setpoints before it accepts offboard
EXIT_AUTOPILOT_ENDED = 3  # the autopilot disarmed or left offboard before the task's end
ARMED_BIT = 128  # HEARTBEAT base_mode
PX4_OFFBOARD_MODE = 6 << 16  # HEARTBEAT custom_mode of PX4's OFFBOARD main mode
PX4_MODE_NAMES = {6 << 16: "Offboard", 4 << 16 | 3 << 24: "Hold", 3 << 16: "Position",
                  2 << 16: "Altitude", 4 << 16 | 5 << 24: "Return", 4 << 16 | 6 << 24: "Land",
                  1 << 16: "Manual", 7 << 16: "Stabilized"}
_MAV_RESULTS = {0: "accepted", 1: "temporarily rejected", 2: "DENIED", 3: "unsupported",
                4: "FAILED", 5: "in progress", None: "unanswered"}


def _result(r: int | None) -> str:
    return _MAV_RESULTS.get(r, f"MAV_RESULT {r}")

MSG_IDS = {"HIGHRES_IMU": 105, "ODOMETRY": 331, "ESC_STATUS": 291, "FT_SAMPLE": 54001,
           "SIM_GROUND_TRUTH": 54003}


@dataclass
class ControllerOptions:
    url: str
    ft: str = "mavlink"
    shadow: bool = False
    out: str | None = None
    plots: bool = True
    zenoh_config: str | None = None
    zenoh_key: str | None = None
    heartbeat_timeout_s: float = 20.0
    stall_timeout_s: float = 5.0
    tlog: str | None = None
    quiet: bool = False
    max_steps: int | None = None  # shadow: stop after this many samples
    commands: str = "mavlink"  # or "px4-zenoh" (bridge.px4.zenoh_px4)
    telemetry: str = "mavlink"  # or "px4-zenoh"
    px4_locator: str | None = None
    px4_xcdr1: bool = False
    # PX4's Zenoh key scheme (bridge.px4.zenoh_keys): auto | plain (2025-07) | rmw (v1.17+) | humble
    px4_keys: str = "auto"
    px4_type_hashes: str | None = None  # a PX4 build's type descriptions (rmw without tokens)
    px4_domain: int | None = None  # PX4's ZENOH_DOMAIN_ID (default: what PX4 declares, else 0)
    px4_zenoh: str = "listen"  # listen: PX4 connects to us; router: both are a router's clients
    # the simulator's ground truth on a link of its own (px4-sim --ft-link): the chain's truth
    truth_link: str | None = None
    ros2_state: str | None = None  # ROS 2 namespace of the state topics (bridge.ros2)
    ros2_router: str = "tcp/127.0.0.1:7447"
    signing_key: str | None = None  # key file (bridge.signing.load_key)
    peer: str = "auto"  # "SYS:COMP", or lock onto the first autopilot HEARTBEAT
    events: str | None = None  # event log (default: next to the tlog)
    resend_timeout_s: float = 0.5  # lockstep: resend the setpoint after this long without data
    # Telemetry rate to request (Hz); default the control rate. A serial link may not carry
    # the control rate: hil-check's shadow run listens at the rate it measured the link at.
    stream_rate_hz: float | None = None
    # Where the autopilot's local position is zero, in W: "task" (its start position, where a SITL
    # spawns and a PX4 boots), "none" (W's origin) or an explicit (x, y, z) in metres.
    origin: str | tuple[float, float, float] = "task"
    # PX4 over Zenoh: switch to offboard at this time of the autopilot's clock (s), arm 0.1 s and
    # fly 0.2 s later — a lockstep chain then repeats to the last digit (default: when ready)
    arm_at_s: float | None = None
    # Zenoh FT: "stamp" (the sample of the IMU sample's time, waited for at most ft_wait_s) or
    # "arrival" (the newest sample as it comes: a real sensor stamped on the host's clock)
    ft_sync: str = "stamp"
    ft_wait_s: float = 0.2


class ControllerNode:
    def __init__(self, spec: RunSpec, opts: ControllerOptions) -> None:
        self.spec = spec
        self.opts = opts
        self.side = ControllerSide(spec)
        self.dt = self.side.dt_s
        self.needs_esc = spec.controller.get("omega2_source") == "measured"  # else: the command's
        self.events: EventLog | None = event_log_for(opts.events, opts.tlog)
        key = load_key(opts.signing_key) if opts.signing_key else None
        peers = None
        if opts.peer != "auto":
            sysid, _, comp = opts.peer.partition(":")
            peers = {(int(sysid), int(comp or 1))}
        # PX4's API-link client ids
        self.record = FlightRecord(self.events, lambda: self.ep.stats.counters(),
                                   lambda: getattr(self.side.ctrl, "events", None),
                                   self.zenoh_receivers)
        self.ep = Endpoint(opts.url, 245, 190, signing_key=key, peers=peers,
                           on_reject=self.events.reject if self.events is not None else None)
        if opts.tlog:
            self.ep.open_tlog(opts.tlog)
        # SIM_GROUND_TRUTH (and FT_SAMPLE) from a simulator beside the autopilot: a PX4 has none
        self.truth_ep = Endpoint(opts.truth_link, 245, 191) if opts.truth_link else None
        self.d = self.ep.d
        self.tel = C.Telemetry(origin_W=self._origin_W(opts.origin))
        self.esc_seen = False
        self.esc_from_command = False  # no ESC telemetry: the measured speeds are the command's
        self.omega_last: list[float] | None = None
        self.t_first_imu = -1.0
        self.imu_stamps: list[int] = []  # the first IMU timestamps: the autopilot's rate
        self.ended_by_autopilot: str | None = None
        self.logged: set[str] = set()
        self.odom_period_us = 0  # the ODOMETRY stream's last period on the autopilot's clock
        self.target = (1, 1)
        self.stop_requested = False
        self.stats = LoopStats()
        self.armed = False
        self.t_hb = 0.0
        self.t_status = 0.0
        self.last_imu_seen = -1
        self.imu_arrival = 0.0
        self.imu_fresh = False
        self.t_period_wait = 0.0
        self.acks: dict[int, int] = {}
        self.texts: list[str] = []
        self.autopilot_hb: Any = None
        self.seen_offboard = False  # a HEARTBEAT has reported OFFBOARD
        self.left_offboard = False  # ... and a later one did not: stop flying
        self.stopping = False  # safe_stop leaves offboard itself: not a fault
        self.final_state: str | None = None  # the autopilot's state after safe_stop
        self.zsub: Any = None
        self.ft_age_us: list[float] = []  # --ft-sync arrival: host-clock age of each FT sample
        if opts.ft == "zenoh":
            from bridge import zenoh_ft

            self.zsub = zenoh_ft.FtSubscriber(opts.zenoh_config, opts.zenoh_key)
        self.ros2: Any = None
        if opts.ros2_state:
            from bridge.ros2 import StatePublisher

            self.ros2 = StatePublisher(opts.ros2_state, opts.ros2_router)
        self.px4: Any = None
        if opts.commands != "mavlink" or opts.telemetry != "mavlink":
            from bridge.px4.zenoh_px4 import Px4Io

            self.px4 = Px4Io.for_controller(self.side.params, opts)

    def _origin_W(self, origin: str | tuple[float, float, float]) -> tuple[float, float, float]:
        if origin == "task":
            return tuple(float(x) for x in self.side.task.initial_position_W)  # type: ignore[return-value]
        if origin == "none":
            return (0.0, 0.0, 0.0)
        if isinstance(origin, str) or len(origin) != 3:
            raise ControllerError(f"origin: 'task', 'none' or x,y,z metres; got {origin!r}")
        return (float(origin[0]), float(origin[1]), float(origin[2]))

    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[controller] {text}", flush=True)

    def zenoh_receivers(self) -> list[Any]:
        """The Zenoh receivers (FT, PX4 telemetry) whose rejections go into the record."""
        return [self.zsub, getattr(self.px4, "source", None)]

    # ------------------------------------------------------------------ I/O
    def pump(self, timeout_s: float) -> None:
        now = time.monotonic()
        if self.record.due(now):
            self.record.flush()
        if now >= self.t_hb:  # companion-computer heartbeat, 1 Hz
            self.ep.send(self.d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            self.t_hb = now + 1.0
        if self.px4 is not None and self.px4.pending is not None:  # waiting for its attitude
            timeout_s = min(timeout_s, 0.0005)
        wake = (*(self.px4.wake_fds() if self.px4 is not None else ()),
                *(self.truth_ep.fds() if self.truth_ep is not None else ()))
        for msg in self.ep.poll(timeout_s, wake):
            if self.px4 is not None and self.px4.ignores(msg):
                continue
            odom_before = self.tel.odom_usec
            t = self.tel.update(msg)
            if t == "ODOMETRY" and odom_before >= 0 and self.tel.odom_usec > odom_before:
                self.odom_period_us = self.tel.odom_usec - odom_before
            elif t == "HIGHRES_IMU":
                self.on_imu_sample()
            elif t == "ESC_STATUS":
                self.esc_seen = True
                self.esc_from_command = False
            elif t == "HEARTBEAT":
                # With signing on, an unsigned HEARTBEAT (accepted by PX4's policy) is no
                # autopilot's word: it must neither pick the peer nor report a mode change
                if (msg.autopilot != 8 and msg.get_srcComponent() == 1
                        and (self.ep.verifier is None or getattr(msg, "_signed", False))):
                    self.autopilot_hb = msg
                    if msg.custom_mode == PX4_OFFBOARD_MODE:
                        self.seen_offboard = True
                    elif self.seen_offboard and not self.left_offboard and not self.stopping:
                        # the autopilot left offboard (failsafe, pilot, GCS): it no longer
                        # takes our setpoints, so the flight is over
                        self.left_offboard = True
                        self.end_by_autopilot("left_offboard", f"autopilot left offboard "
                                              f"(custom_mode {msg.custom_mode})",
                                              custom_mode=int(msg.custom_mode))
                    if (self.armed and not self.stopping and not msg.base_mode & ARMED_BIT
                            and not self.left_offboard):
                        self.left_offboard = True  # disarmed: no setpoint of ours is flown now
                        self.end_by_autopilot("disarmed", "autopilot disarmed")
                    self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                    if self.ep.peers is None:  # --peer auto: from now on only this autopilot
                        self.ep.peers = {self.target}
                        if self.events is not None:
                            self.events.write("peer", peer=list(self.target))
            elif t == "COMMAND_ACK":
                if self.acks.get(msg.command) != 0:  # an ACCEPTED stays until the next request:
                    self.acks[msg.command] = msg.result  # a resent duplicate's refusal is not news
            elif t == "STATUSTEXT":
                txt = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self.texts.append(txt.rstrip("\x00"))
        if self.truth_ep is not None:
            self.pump_truth()
        self.ep.split.mark("codec")  # folding the messages into the telemetry
        if self.zsub is not None:
            while True:
                try:
                    t_us, ft = self.zsub.queue.get_nowait()
                except Empty:
                    break
                if self.opts.ft_sync == "arrival":  # fresh as long as samples keep coming
                    self.ft_age_us.append(time.time() * 1e6 - t_us)
                    t_us = max(self.tel.imu_usec, 0)
                self.tel.set_ft(t_us, ft)
        if self.px4 is not None and self.px4.pump(self.tel):
            self.on_imu_sample()

    def pump_truth(self) -> None:
        """The simulator's ground truth (and FT, with --ft mavlink) from --truth-link."""
        assert self.truth_ep is not None
        for msg in self.truth_ep.poll(0.0):
            t = msg.get_type()
            if t == "SIM_GROUND_TRUTH" or (t == "FT_SAMPLE" and self.opts.ft == "mavlink"):
                self.tel.update(msg)

    def on_imu_sample(self) -> None:
        """A new IMU sample (it completes a period): note its arrival and, without ESC telemetry,
        take the last command's speeds as its measured speeds."""
        tel = self.tel
        self.imu_arrival = time.perf_counter()
        if not self.imu_fresh:  # the first sample of this period: its wait starts now
            self.t_period_wait = self.imu_arrival
        self.imu_fresh = True
        if self.t_first_imu < 0:
            self.t_first_imu = self.imu_arrival
        if len(self.imu_stamps) < 9 and (not self.imu_stamps or tel.imu_usec > self.imu_stamps[-1]):
            self.imu_stamps.append(tel.imu_usec)
        if (not self.esc_seen and not self.needs_esc and tel.omega_rad_s is None
                and self.imu_arrival - self.t_first_imu > ESC_GRACE_S):
            self.esc_from_command = True
            self.log("no ESC_STATUS from the autopilot: measured speeds are the commanded ones "
                     "(omega2_source = measured would need ESC telemetry)")
        if self.esc_from_command:
            tel.omega_rad_s = list(self.omega_last if self.omega_last is not None else
                                   np.sqrt(hover_omega2(self.side.params)))
            tel.esc_usec = tel.imu_usec

    def end_by_autopilot(self, fault: str, text: str, **fields: Any) -> None:
        last = f" (last message: {self.texts[-1]!r})" if self.texts else ""
        self.ended_by_autopilot = text + last
        self.log(f"{text}{last}: stopping")
        if self.events is not None:
            self.events.write("fault", fault=fault, state="stop", text=self.texts[-1:], **fields)

    def command(self, cmd: int, *params: float, retries: int = 3, timeout_s: float = 1.0,
                keep_streaming: Any = None) -> int | None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        for attempt in range(retries):
            self.acks.pop(cmd, None)
            self.ep.send(self.d.MAVLink_command_long_message(*self.target, cmd, attempt, *p))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.pump(0.02)
                if keep_streaming is not None:
                    keep_streaming()
                if cmd in self.acks:
                    return self.acks[cmd]
        return None

    def send_setpoint(self, cmd: Any, omega: Any, seq: int, t_usec: int,
                      also: tuple[Any, ...] = ()) -> None:
        """The setpoint, and the messages ``also`` (hot-path values) in the same datagram."""
        self.omega_last = [float(w) for w in omega]
        if self.px4 is not None and self.px4.send(omega, t_usec):
            self.stats.setpoints_sent += 1
            if also:
                self.ep.send_many(list(also))
            return
        self.ep.send_many([C.setpoint_values(cmd, omega, seq, t_usec, *self.target), *also])
        self.stats.setpoints_sent += 1

    # ------------------------------------------------------------------ phases
    def wait_heartbeat(self) -> None:
        text = "link " + self.ep.describe()
        if "NOT loopback" in text:
            print(f"[controller] warning: {text}", flush=True)
        self.log(text)
        if self.events is not None:
            self.events.write("start", process="controller", link=self.ep.describe(),
                              peer=self.opts.peer, signing=self.opts.signing_key is not None)
        deadline = time.monotonic() + self.opts.heartbeat_timeout_s
        while self.autopilot_hb is None:
            if time.monotonic() > deadline or self.stop_requested:
                raise ControllerError(f"no autopilot heartbeat on {self.opts.url} within "
                                      f"{self.opts.heartbeat_timeout_s:.0f} s")
            self.pump(0.1)
        hb = self.autopilot_hb
        self.log(f"autopilot {self.target[0]}/{self.target[1]}: type {hb.type}, autopilot "
                 f"{hb.autopilot}, custom_mode {hb.custom_mode}")

    def request_streams(self) -> None:
        rate = self.opts.stream_rate_hz
        interval = round(self.dt * 1e6) if rate is None else round(1e6 / rate)
        names = list(NEEDED) + (["FT_SAMPLE"] if self.opts.ft == "mavlink" else [])
        if self.px4 is not None and self.px4.source is not None:  # PX4's Zenoh topics replace them
            names = [n for n in names if n not in self.px4.MAVLINK_REPLACED]
        for name in names:
            r = self.command(511, MSG_IDS[name], interval)
            if r != 0 and (name != "ESC_STATUS" or self.needs_esc):
                self.log(f"warning: rate request for {name} answered {r}")
        if self.truth_ep is not None:  # the simulator streams it there unasked
            deadline = time.monotonic() + 2.0
            while self.tel.truth is None and time.monotonic() < deadline:
                self.pump(0.05)
            self.stats.truth = self.tel.truth is not None
            self.log("ground truth: " + (f"simulator's SIM_GROUND_TRUTH on {self.opts.truth_link}"
                                         if self.stats.truth else f"none on {self.opts.truth_link}"
                                         " within 2 s (logging estimates)"))
            return
        r = self.command(511, MSG_IDS["SIM_GROUND_TRUTH"], interval, retries=1, timeout_s=0.5)
        self.stats.truth = r == 0
        self.log("ground truth: " + ("simulator's SIM_GROUND_TRUTH" if self.stats.truth else
                                     "not available (logging estimates)"))

    def ready(self, strict_after: int) -> bool:
        """A complete sample: fresh IMU newer than ``strict_after`` µs with matching odometry."""
        tel = self.tel
        if not self.imu_fresh or tel.imu_usec <= strict_after:
            return False
        if tel.odom_usec < 0 or tel.omega_rad_s is None:
            return False
        # bounded from the period's first IMU sample: a stream whose stamps are not the IMU's
        # (a real-time autopilot's) never matches, and newer IMU samples must not extend the wait
        late = time.perf_counter() - self.t_period_wait > 2.0 * self.dt
        # Wait for this sample's odometry (and truth) only while that stream is in step: one
        # that stopped would otherwise hold every period back by 2 dt, and with a new IMU sample
        # each dt restarting the clock the loop would stall until the stream came back. A
        # stream that stopped is reported as missing by stale_groups instead.
        # (A PX4's ODOMETRY comes every other IMU sample: never wait for one of each sample.)
        in_step = tel.imu_usec - round(1.5 * self.dt * 1e6)
        odom_full_rate = self.odom_period_us <= round(1.5 * self.dt * 1e6)
        if (tel.odom_usec != tel.imu_usec and tel.odom_usec >= in_step and odom_full_rate
                and not late):
            return False
        if (self.stats.truth and tel.truth_usec != tel.imu_usec and tel.truth_usec >= in_step
                and not late):
            return False
        if self.opts.ft == "zenoh" and self.opts.ft_sync == "stamp" and tel.ft_usec != tel.imu_usec:
            return time.perf_counter() - self.imu_arrival > self.opts.ft_wait_s
        return True

    def wait_sample(self, strict_after: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.ready(strict_after):
            if self.stop_requested or time.monotonic() > deadline:
                return False
            if self.px4 is not None and (problem := self.px4.key_problem()) is not None:
                raise ControllerError(problem)
            self.pump(0.0005 if self.imu_fresh else 0.05)
        self.imu_fresh = False
        return True

    def stale_groups(self) -> frozenset[str]:
        """Channel groups whose latest sample is older than this period's IMU sample (a stream
        that stopped or fell behind): the supervisor's timeout tiers act on them instead of
        taking a repeated old value for fresh."""
        tel = self.tel
        t_old = tel.imu_usec - round(1.5 * self.dt * 1e6)
        missing = []
        # a PX4's odometry follows EKF2, every other IMU sample: older than one of its periods
        if tel.odom_usec < min(t_old, tel.imu_usec - ODOM_MAX_AGE_US):
            missing.append("pose")
        if tel.esc_usec < t_old:
            missing.append("esc")
        if tel.ft_usec < t_old:
            missing.append("ft")
        return frozenset(missing)

    def truth(self) -> Truth | None:
        if self.stats.truth and self.tel.truth is not None:
            return truth_of(self.tel)
        return None

    # ------------------------------------------------------------------ main
    def run(self) -> RunResult:
        try:
            return self._run()
        finally:
            self.close()

    def _run(self) -> RunResult:
        self.wait_heartbeat()
        self.request_streams()
        self.imu_stamps.clear()  # the rate to follow is the requested streams', not the default
        ft_wait = self.opts.ft_wait_s if self.opts.ft == "zenoh" and self.opts.ft_sync == "stamp" else 0
        if not self.wait_sample(-1, 10.0 + ft_wait):  # the FT node may come up later
            need = "ODOMETRY + HIGHRES_IMU" + (" + ESC_STATUS (omega2_source = measured)"
                                               if self.needs_esc else "")
            raise ControllerError(f"no complete telemetry sample ({need}) within 10 s")
        arming.follow_autopilot_rate(self)
        side = self.side
        meas = self.tel.measurement()
        side.reset(meas)
        if self.opts.shadow:
            return self.shadow(meas)
        hold = side.ctrl.mem.omega_cmd.copy()
        t_hold = [0.0, -1.0]  # next wall time, last sample answered

        def stream_hold() -> None:
            """Hold setpoints (seq 0: never advances our lockstep plant), one per new sample —
            a lockstep chain through PX4 advances only as we answer — and at 50 Hz otherwise."""
            now = time.monotonic()
            if now >= t_hold[0] or self.tel.imu_usec != t_hold[1]:
                self.send_setpoint(None, hold, 0, max(self.tel.imu_usec, 0))
                t_hold[0], t_hold[1] = now + 0.02, self.tel.imu_usec

        # HOLD_STREAM_S on the telemetry's clock (the autopilot's); on the wall clock when that
        # clock stands still (our lockstep plant waits for a flight setpoint)
        wall0, t0_us = time.monotonic(), self.tel.imu_usec
        while not self.stop_requested:
            stream_hold()
            self.pump(0.001)
            if self.px4 is not None and (problem := self.px4.key_problem()) is not None:
                raise ControllerError(problem)  # PX4's keys are not ours: say so, not later
            ran_s, walled_s = (self.tel.imu_usec - t0_us) * 1e-6, time.monotonic() - wall0
            if ran_s >= HOLD_STREAM_S or (walled_s >= HOLD_STREAM_S and ran_s < 0.1) or walled_s > 10:
                break
        if self.px4 is not None and self.px4.sink is not None:
            meas = arming.arm_in_step(self, hold)
        else:
            meas = arming.arm_over_mavlink(self, stream_hold, meas)
        self.log("armed in offboard, flying")
        try:
            self.fly(meas)
        finally:
            self.safe_stop()
        return self._result()

    def _result(self) -> RunResult:
        """The flight's result, saying where its "true" columns come from."""
        truth = ("simulator's SIM_GROUND_TRUTH" if self.stats.truth
                 else "none: the log's true columns hold the autopilot's estimates")
        return replace(self.side.result(), truth=truth)

    def log_once(self, key: str, text: str) -> None:
        if key not in self.logged:
            self.logged.add(key)
            self.log(text)

    def fly(self, meas: Any) -> None:
        side, st = self.side, self.stats
        t0_us = C.usec(meas.t_s)
        truth = self.truth()
        wall0 = time.perf_counter()
        split = self.ep.split
        split.start()
        k = 0
        last_us = t0_us
        while k < side.n and not self.stop_requested and not self.left_offboard:
            t_meas_us = C.usec(meas.t_s)
            split.mark("other")
            cmd = side.step(k, meas, truth, t_ref_s=(t_meas_us - t0_us) * 1e-6,
                            missing=self.stale_groups())
            split.mark("compute")
            now = time.monotonic()
            status: tuple[Any, ...] = ()
            if now >= self.t_status:  # 10 Hz, in the setpoint's datagram
                status = (C.status_values(cmd, t_meas_us),)
                self.t_status = now + 0.1
            self.send_setpoint(cmd, cmd.omega_rad_s, k + 1, t_meas_us, status)
            self.record.step(k, cmd)
            if self.ros2 is not None:  # this period's logged row: measured and reference wrench
                self.ros2.publish("contact_wrench", meas.t_s, side.log.wrench_meas_C[k])
                self.ros2.publish("contact_wrench_ref", meas.t_s, side.log.wrench_ref_C[k])
            if k > 0:
                st.latency_us.append((time.perf_counter() - self.imu_arrival) * 1e6)
            st.imu_times_s.append(meas.t_s)
            k += 1
            if k >= side.n:
                break
            last_us = t_meas_us
            waited = 0.0
            wait_s = self.opts.resend_timeout_s
            while not self.wait_sample(last_us, wait_s):
                if self.stop_requested:
                    st.wall_s, st.periods = time.perf_counter() - wall0, k  # interrupted
                    return
                waited += wait_s
                if waited >= self.opts.stall_timeout_s:
                    raise ControllerError(f"telemetry stalled for {waited:.1f} s at step {k}")
                # lockstep: the setpoint or its telemetry was lost; resend (same seq = no step)
                self.send_setpoint(cmd, cmd.omega_rad_s, k, t_meas_us)
                st.resends += 1
            meas = self.tel.measurement(use_ft=True)
            truth = self.truth()
            split.mark("codec")
            if self.tel.imu_usec - t0_us > round(k * self.dt * 1e6) + 1:
                k = round((self.tel.imu_usec - t0_us) * 1e-6 / self.dt)  # real time: skipped
        st.wall_s = time.perf_counter() - wall0
        split.mark("other")
        st.periods = k

    def shadow(self, meas: Any) -> RunResult:
        side = self.side
        t0 = meas.t_s
        k = 0
        limit = self.opts.max_steps or side.n
        wall0 = time.perf_counter()
        while k < min(limit, side.n) and not self.stop_requested:
            cmd = side.step(k, meas, self.truth(), t_ref_s=max(0.0, meas.t_s - t0))
            self.stats.latency_us.append((time.perf_counter() - self.imu_arrival) * 1e6)
            self.stats.imu_times_s.append(meas.t_s)
            self.ep.send(C.status_message(self.d, cmd, C.usec(meas.t_s), extra_faults=16))
            k += 1
            if not self.wait_sample(-1, self.opts.stall_timeout_s):
                break
            meas = self.tel.measurement()
        self.stats.wall_s = time.perf_counter() - wall0
        return self._result()

    def safe_stop(self) -> None:
        """Hover setpoints, Hold mode, disarm (each step bounded in time), then what the
        autopilot says it did: a PX4 in the air refuses to disarm ("Disarming denied: not
        landed") and holds position in Hold, which is the safe state; ``final_state`` is taken
        from its own HEARTBEAT, not from what was asked."""
        self.stopping = True
        try:
            meas = self.tel.measurement()
            R = np.asarray(_rot(meas.q_WB))
            hover = np.sqrt(self.side.ctrl._hover_omega2(R, np.zeros(3)))
            for _ in range(3):
                self.send_setpoint(None, hover, 0, C.usec(meas.t_s))
            # 4 tries each: on a link losing 20 % of its datagrams 2 tries left the disarm
            # unheard in ~4 % of flights (the autopilot then waits for its offboard failsafe)
            n_texts = len(self.texts)
            hold = self.command(176, 1, 4, 3, retries=4, timeout_s=0.5)  # Hold
            disarm = self.command(400, 0, retries=4, timeout_s=0.5)
            self.armed = disarm != 0
            hb_before = self.autopilot_hb
            deadline = time.monotonic() + 1.5  # the autopilot's next HEARTBEAT says what it did
            while self.autopilot_hb is hb_before and time.monotonic() < deadline:
                self.pump(0.05)
            said = [t for t in self.texts[n_texts:] if "isarm" in t or "Hold" in t]
            self.log(f"stop: hover setpoints sent; Hold {_result(hold)}, disarm {_result(disarm)}"
                     + (f" ({said[-1]!r})" if said else ""))
        except OSError as exc:
            self.log(f"safe stop incomplete: {exc}")
        self.final_state = self.autopilot_state()

    def autopilot_state(self) -> str:
        """The autopilot's own word on its state: its latest HEARTBEAT."""
        hb = self.autopilot_hb
        if hb is None:
            return "unknown (no HEARTBEAT)"
        armed = "ARMED" if hb.base_mode & ARMED_BIT else "disarmed"
        mode = PX4_MODE_NAMES.get(int(hb.custom_mode), f"custom_mode {hb.custom_mode}")
        hint = (": it holds position; land it from the ground station (or let it land)"
                if armed == "ARMED" and mode == "Hold" else "")
        return f"autopilot {armed}, {mode}{hint}"

    def close(self) -> None:
        self.record.close(resends=self.stats.resends, setpoints_sent=self.stats.setpoints_sent,
                          supervisor_rejected=dict(getattr(self.side.ctrl, "rejected", {})))
        self.ep.close()
        if self.truth_ep is not None:
            self.truth_ep.close()
        if self.zsub is not None:
            self.zsub.close()
        if self.ros2 is not None:
            self.ros2.close()
        if self.px4 is not None:
            self.px4.close()


def _rot(q: Any) -> Any:
    from thex_sitl.model.so3 import quat_to_rot

    return quat_to_rot(np.asarray(q, dtype=float))


def main(spec: RunSpec, opts: ControllerOptions) -> int:
    if spec.controller.get("wdot_source") == "measured":
        print('thex-sitl controller: wdot_source = "measured" needs an angular-acceleration '
              "sample, which MAVLink and PX4 telemetry do not carry; use \"model\" or "
              '"differentiated"', flush=True)
        return 2
    warm_up()  # load/compile every kernel before a link opens and a clock runs
    from thex_sitl.sim.output import write_outputs

    node = ControllerNode(spec, opts)

    def stop(*_: Any) -> None:
        node.stop_requested = True

    old = signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        with frozen_heap():  # set-up objects out of the collector's full passes (latency)
            result = node.run()
    except ControllerError as exc:
        print(f"thex-sitl controller: {exc}", flush=True)
        return 1
    finally:
        signal.signal(signal.SIGINT, old)
    # a stop during the flight is an interrupted flight (130); one after it (compose stopping the
    # stack while the results are written) is not: writing goes on, the flight's verdict stands
    stopped_in_flight = node.stop_requested
    m = result.metrics
    print_summary(node, result)
    if opts.out is not None:
        ended = ("interrupted" if stopped_in_flight else "autopilot" if
                 node.ended_by_autopilot is not None else "completed")
        paths = write_outputs(result, Path(opts.out), plots=opts.plots,
                              flight={"ended": ended, "interrupted": stopped_in_flight,
                                      "reason": node.ended_by_autopilot})
        print(f"  wrote {len(paths)} files to {opts.out}: " + ", ".join(p.name for p in paths),
              flush=True)
    if stopped_in_flight:
        rc = 130
    elif node.ended_by_autopilot is not None:
        print(f"  flight ended early at step {m.steps}: {node.ended_by_autopilot}", flush=True)
        rc = EXIT_AUTOPILOT_ENDED
    else:
        rc = 0 if m.steps > 0 and math.isfinite(m.rms_x) else 1
    if node.final_state is not None:  # the last line: what the autopilot itself says it does
        print(f"  after the stop: {node.final_state}", flush=True)
    return rc
