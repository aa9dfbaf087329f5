"""The controller process's plant: an autopilot over a link, as :func:`thex_sitl.sim.loop.fly`
sees a plant.

:class:`MavlinkPlant` owns the link and is the one writer of the telemetry it assembles
(:class:`bridge.mavlink.codec.Telemetry`): MAVLink messages, the simulator's ground truth on its own link,
FT samples over Zenoh and the autopilot's own telemetry source (PX4's Zenoh topics) all go in
here. ``reset()`` waits for the autopilot, asks for its streams, streams hold setpoints and has
the autopilot (:mod:`bridge.autopilot`) arm and enter the mode that flies our
setpoints; ``step(command)`` sends the period's setpoint and waits for the next sample,
resending it when the link lost it and raising after a stall; ``ended`` says why the autopilot
ended a flight (it disarmed, or left that mode). With ``shadow`` it is a plant that sends
nothing to the motors: commands are computed from live telemetry and logged (their
CONTROLLER_STATUS says shadow), and nothing is armed.

What a real PX4 taught (docs/facts.md §9–11), each handled here:

- No ESC_STATUS without ESC telemetry: measured speeds are only required with
  ``omega2_source = measured``; otherwise, when none arrive, the speeds are the last command's.
- Positions are local to where the autopilot's estimator initialised: ``origin`` (default the
  task's start position, where the SITL spawns the vehicle and PX4 boots) maps them into W.
- The hold stream before arming answers each new sample (a lockstep chain advances only as the
  controller answers), for the autopilot's ``hold_stream_s`` of the telemetry's clock.
"""

from __future__ import annotations

import time
from collections import deque
from queue import Empty
from types import SimpleNamespace
from typing import Any

import numpy as np

from bridge.autopilot import ARMED_BIT, Autopilot, ControllerError
from bridge.controller.record import FlightRecord
from bridge.controller.report import LoopStats
from bridge.loop import Truth, truth_of
from bridge.mavlink import codec as C
from bridge.mavlink.link import Endpoint
from bridge.mavlink.record import EventLog, event_log_for
from bridge.mavlink.signing import load_key
from thex_sitl.model.wrench import hover_omega2
from thex_sitl.types import Command, Measurement

NEEDED = ("ODOMETRY", "HIGHRES_IMU", "ESC_STATUS")  # ESC_STATUS: requested, required only if used
ESC_GRACE_S = 0.5  # wait this long for a first ESC_STATUS before using commanded speeds
MSG_IDS = {
    "HIGHRES_IMU": 105,
    "ODOMETRY": 331,
    "ESC_STATUS": 291,
    "FT_SAMPLE": 54001,
    "SIM_GROUND_TRUTH": 54003,
}


def identify(hb: Any, given: Autopilot | None, params: Any) -> Autopilot:
    """The autopilot that sent HEARTBEAT ``hb`` (``given`` when options fixed it: PX4 over
    Zenoh): ArduPilot by MAV_AUTOPILOT_ARDUPILOTMEGA, else PX4's conventions (PX4 itself, and
    the plant and stand-ins that emulate it)."""
    if given is not None:
        return given
    from bridge.ardupilot.autopilot import ArduPilotAutopilot

    if ArduPilotAutopilot.accepts(hb):
        return ArduPilotAutopilot(
            params.omega_min_rad_s, params.omega_max_rad_s, np.sqrt(hover_omega2(params))
        )
    from bridge.px4.autopilot import Px4Autopilot

    return Px4Autopilot()


def hold_speeds(side: Any, meas: Measurement) -> Any:
    """The speeds the controller starts from (its ``reset``): the measured, in its bounds."""
    ctrl = getattr(side.ctrl, "controller", side.ctrl)  # a supervisor's inner controller
    p = ctrl.model.params
    return np.clip(np.asarray(meas.omega_rad_s, dtype=float), p.omega_min_rad_s, p.omega_max_rad_s)


class MavlinkPlant:
    """An autopilot over MAVLink (+ its Zenoh parts), as the loop sees a plant (module doc).

    ``side`` is the control half (:class:`thex_sitl.sim.runner.ControllerSide`) the loop steps:
    the plant takes the vehicle, the control period and the hover speeds from it (``bind``)."""

    def __init__(self, side: Any, opts: Any, autopilot: Autopilot | None = None) -> None:
        self.opts = opts
        self.bind(side)
        self.needs_esc = side.spec.controller.get("omega2_source") == "measured"  # else: command's
        self.events: EventLog | None = event_log_for(opts.events, opts.tlog)
        key = load_key(opts.signing_key) if opts.signing_key else None
        peers = None
        if opts.peer != "auto":
            sysid, _, comp = opts.peer.partition(":")
            peers = {(int(sysid), int(comp or 1))}
        self.given = autopilot
        if autopilot is None:
            from bridge.px4.autopilot import Px4Autopilot

            autopilot = Px4Autopilot()  # until a HEARTBEAT says which (identify)
        self.autopilot: Autopilot = autopilot
        self.identified = self.given is not None
        self.record = FlightRecord(
            self.events,
            lambda: self.ep.stats.counters(),
            lambda: getattr(self.side.ctrl, "events", None),
            self.zenoh_receivers,
        )
        # PX4's API-link client ids
        self.ep = Endpoint(
            opts.url,
            245,
            190,
            signing_key=key,
            peers=peers,
            on_reject=self.events.reject if self.events is not None else None,
        )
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
        self.ended: str | None = None  # why the autopilot ended the flight (None: it did not)
        self._end: tuple[str, int] | None = None  # (that text, STATUSTEXTs before it)
        self.logged: set[str] = set()
        self.odom_period_us = 0  # the ODOMETRY stream's last period on the autopilot's clock
        self.target = (1, 1)
        self.stop_requested = False
        self.stats = LoopStats()
        self.armed = False
        self.t_hb = 0.0
        self.t_status = 0.0
        self.imu_arrival = 0.0
        self.imu_fresh = False
        self.t_period_wait = 0.0
        self.acks: dict[int, int] = {}
        self.texts: list[str] = []
        self.param_values: dict[str, tuple[float, int]] = {}  # PARAM_VALUE: (value, type)
        self.autopilot_hb: Any = None
        self.seen_external = False  # a HEARTBEAT has reported the external-control mode
        self.left_external = False  # ... and a later one did not: stop flying
        self.stopping = False  # safe_stop leaves that mode itself: not a fault
        self.final_state: str | None = None  # the autopilot's state after safe_stop
        self.flying = False  # armed in the external-control mode: a stop must be safe
        self.answering = True  # until reset's hold stream: Autopilot.answers_every_sample
        self.vehicle_check: tuple[bool | None, str] | None = None  # (same vehicle?, text)
        self.ft_age_us: list[float] = []  # --ft-sync arrival: host-clock age of each FT sample
        self.zsub: Any = None
        if opts.ft == "zenoh":
            from bridge.zenoh import ft as zenoh_ft

            self.zsub = zenoh_ft.FtSubscriber(opts.zenoh_config, opts.zenoh_key)
        self.ros2: Any = None
        if opts.ros2_state:
            from bridge.controller.ros2 import StatePublisher

            self.ros2 = StatePublisher(opts.ros2_state, opts.ros2_router)
        # the period being flown (fly's k), its measurement's time and the flight's start time
        self.k = 0
        self.t_meas_us = 0
        self.t0_us = 0
        self.t0_s = 0.0
        self.meas_t_s = 0.0
        self.truth_now: Truth | None = None
        # the truth link's recent samples: a simulator that runs on ahead of our telemetry (a
        # real-time autopilot's: ArduPilot's physics runs on while its telemetry comes) has
        # sent newer ones by the time an IMU sample arrives; the sample's own is taken from here
        self.truth_hist: deque[tuple[int, Any]] = deque(maxlen=256)
        # --ft-sync stamp: the FT samples by stamp, for a sensor faster than the IMU stream
        # (ardupilot-sim publishes one per physics frame, 1 kHz, ArduPilot streams 200 Hz)
        self.ft_hist: deque[tuple[int, Any]] = deque(maxlen=64)
        self.wall0 = 0.0

    def bind(self, side: Any) -> None:
        """The control half the loop steps (again, when it was rebuilt at another rate)."""
        self.side = side
        self.dt = side.dt_s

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

    def log_once(self, key: str, text: str) -> None:
        if key not in self.logged:
            self.logged.add(key)
            self.log(text)

    def zenoh_receivers(self) -> list[Any]:
        """The Zenoh receivers (FT, PX4 telemetry) whose rejections go into the record."""
        return [self.zsub, *self.autopilot.receivers()]

    def clock_us(self) -> int:
        return self.tel.imu_usec

    # ------------------------------------------------------------------ I/O
    def pump(self, timeout_s: float) -> None:
        now = time.monotonic()
        if self.record.due(now):
            self.record.flush()
        if now >= self.t_hb:  # companion-computer heartbeat, 1 Hz
            self.ep.send(self.d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            self.t_hb = now + 1.0
        ap = self.autopilot
        if ap.busy():  # a sample waits for its last part
            timeout_s = min(timeout_s, 0.0005)
        wake = (*ap.wake_fds(), *(self.truth_ep.fds() if self.truth_ep is not None else ()))
        for msg in self.ep.poll(timeout_s, wake):
            if ap.ignores(msg):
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
                self.on_heartbeat(msg)
                ap = self.autopilot
            elif t == "COMMAND_ACK":
                if self.acks.get(msg.command) != 0:  # an ACCEPTED stays until the next request:
                    self.acks[msg.command] = msg.result  # a resent duplicate's refusal is not news
            elif t == "PARAM_VALUE":
                pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                self.param_values[pid.rstrip("\x00")] = (float(msg.param_value), int(msg.param_type))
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
                else:
                    self.ft_hist.append((t_us, ft))
                self.tel.set_ft(t_us, ft)
        period = ap.take()
        if period is not None:
            period.fold_into(self.tel)
            self.on_imu_sample()
            if self.answering and ap.answers_every_sample and not self.opts.shadow:
                self.send_setpoint(
                    None, np.sqrt(hover_omega2(self.side.params)), 0, self.tel.imu_usec
                )  # before the hold stream (reset)

    def on_heartbeat(self, msg: Any) -> None:
        # With signing on, an unsigned HEARTBEAT (accepted by PX4's policy) is no
        # autopilot's word: it must neither pick the peer nor report a mode change
        if not (
            msg.autopilot != 8
            and msg.get_srcComponent() == 1
            and (self.ep.verifier is None or getattr(msg, "_signed", False))
        ):
            return
        if not self.identified:
            self.autopilot = identify(msg, self.given, self.side.params)
            self.identified = True
        ap = self.autopilot
        self.autopilot_hb = msg
        if ap.in_external_mode(msg):
            self.seen_external = True
        elif self.seen_external and not self.left_external and not self.stopping:
            # the autopilot left the mode (failsafe, pilot, GCS): it no longer takes our
            # setpoints, so the flight is over
            self.left_external = True
            self.end_by_autopilot(
                "left_offboard", ap.left_external_text(msg), custom_mode=int(msg.custom_mode)
            )
        if self.armed and not self.stopping and not msg.base_mode & ARMED_BIT and not self.left_external:
            self.left_external = True  # disarmed: no setpoint of ours is flown now
            self.end_by_autopilot("disarmed", "autopilot disarmed")
        self.target = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.ep.peers is None:  # --peer auto: from now on only this autopilot
            self.ep.peers = {self.target}
            if self.events is not None:
                self.events.write("peer", peer=list(self.target))

    def pump_truth(self) -> None:
        """The simulator's ground truth (and FT, with --ft mavlink) from --truth-link."""
        assert self.truth_ep is not None
        for msg in self.truth_ep.poll(0.0):
            t = msg.get_type()
            if t == "SIM_GROUND_TRUTH" or (t == "FT_SAMPLE" and self.opts.ft == "mavlink"):
                self.tel.update(msg)
                if t == "SIM_GROUND_TRUTH":
                    self.truth_hist.append((self.tel.truth_usec, self.tel.truth))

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
        if (
            not self.esc_seen
            and not self.needs_esc
            and tel.omega_rad_s is None
            and self.imu_arrival - self.t_first_imu > ESC_GRACE_S
        ):
            self.esc_from_command = True
            self.log(
                "no ESC_STATUS from the autopilot: measured speeds are the commanded ones "
                "(omega2_source = measured would need ESC telemetry)"
            )
        if self.esc_from_command:
            tel.omega_rad_s = list(
                self.omega_last if self.omega_last is not None else np.sqrt(hover_omega2(self.side.params))
            )
            tel.esc_usec = tel.imu_usec

    def end_by_autopilot(self, fault: str, text: str, **fields: Any) -> None:
        last = f" (last message: {self.texts[-1]!r})" if self.texts else ""
        self.ended = text + last
        self._end = (text, len(self.texts))
        self.log(f"{text}{last}: stopping")
        if self.events is not None:
            self.events.write("fault", fault=fault, state="stop", text=self.texts[-1:], **fields)

    def command(
        self, cmd: int, *params: float, retries: int = 3, timeout_s: float = 1.0, keep_streaming: Any = None
    ) -> int | None:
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

    def send_command_long(self, cmd: int, params: tuple[float, ...]) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.ep.send(self.d.MAVLink_command_long_message(*self.target, cmd, 0, *p))

    def send_mavlink(self, values: list[Any]) -> None:
        self.ep.send_many(values)

    def send_setpoint(self, cmd: Any, omega: Any, seq: int, t_usec: int, also: tuple[Any, ...] = ()) -> None:
        """The setpoint, and the messages ``also`` (hot-path values) in the same datagram."""
        self.omega_last = [float(w) for w in omega]
        self.autopilot.send(self, cmd, omega, seq, t_usec, also)
        self.stats.setpoints_sent += 1

    def read_params(
        self, names: list[str], timeout_s: float = 0.5, retries: int = 2
    ) -> dict[str, tuple[float, int]]:
        """The autopilot's parameters ``names`` (PARAM_REQUEST_READ, the unanswered asked again
        up to ``retries`` times, each round waiting at most ``timeout_s``): name → (value as
        sent, MAV_PARAM_TYPE); those never answered are left out."""
        for name in names:
            self.param_values.pop(name, None)
        for _ in range(retries):
            missing = [n for n in names if n not in self.param_values]
            if not missing:
                break
            self.ep.send_many(
                [self.d.MAVLink_param_request_read_message(*self.target, n.encode(), -1) for n in missing]
            )
            deadline = time.monotonic() + timeout_s
            while (
                time.monotonic() < deadline
                and not self.stop_requested
                and any(n not in self.param_values for n in missing)
            ):
                self.pump(0.02)
        return {n: self.param_values[n] for n in names if n in self.param_values}

    def check_vehicle(self) -> None:
        """Is the autopilot flying the vehicle we control (``opts.vehicle_check``: warn,
        refuse, off)? One line either way; with ``refuse`` a different vehicle ends the run."""
        mode = getattr(self.opts, "vehicle_check", "warn")
        if mode == "off":
            return
        from thex_sitl.sim.builders import vehicle_label

        label = vehicle_label(self.side.spec, self.side.task)
        same, text = self.autopilot.check_vehicle(self, self.side.params, label)
        self.vehicle_check = (same, text)
        if self.events is not None:
            self.events.write("vehicle", same=same, text=text)
        if same is False:
            if mode == "refuse":
                raise ControllerError(f"{text} (--vehicle-check warn flies anyway)")
            print(f"[controller] warning: {text} (--vehicle-check refuse stops here)", flush=True)
        else:
            self.log(text)

    def next_heartbeat(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) for the autopilot's next HEARTBEAT."""
        hb_before = self.autopilot_hb
        deadline = time.monotonic() + timeout_s
        while self.autopilot_hb is hb_before and time.monotonic() < deadline:
            self.pump(0.05)

    # ------------------------------------------------------------------ phases
    def wait_heartbeat(self) -> None:
        text = "link " + self.ep.describe()
        if "NOT loopback" in text:
            print(f"[controller] warning: {text}", flush=True)
        self.log(text)
        if self.events is not None:
            self.events.write(
                "start",
                process="controller",
                link=self.ep.describe(),
                peer=self.opts.peer,
                signing=self.opts.signing_key is not None,
            )
        deadline = time.monotonic() + self.opts.heartbeat_timeout_s
        while self.autopilot_hb is None:
            if time.monotonic() > deadline or self.stop_requested:
                raise ControllerError(
                    f"no autopilot heartbeat on {self.opts.url} within {self.opts.heartbeat_timeout_s:.0f} s"
                )
            self.pump(0.1)
        hb = self.autopilot_hb
        self.log(
            f"autopilot {self.target[0]}/{self.target[1]}: type {hb.type}, autopilot "
            f"{hb.autopilot}, custom_mode {hb.custom_mode}"
        )

    def request_streams(self) -> None:
        rate = self.opts.stream_rate_hz
        interval = round(self.dt * 1e6) if rate is None else round(1e6 / rate)
        names = list(NEEDED) + (["FT_SAMPLE"] if self.opts.ft == "mavlink" else [])
        for name in self.autopilot.streams(names):
            r = self.command(511, MSG_IDS[name], interval)
            if r != 0 and (name != "ESC_STATUS" or self.needs_esc):
                self.log(f"warning: rate request for {name} answered {r}")
        self.autopilot.configure_streams(self, interval)
        if self.truth_ep is not None:  # the simulator streams it there unasked
            deadline = time.monotonic() + 2.0
            while self.tel.truth is None and time.monotonic() < deadline:
                self.pump(0.05)
            self.stats.truth = self.tel.truth is not None
            self.log(
                "ground truth: "
                + (
                    f"simulator's SIM_GROUND_TRUTH on {self.opts.truth_link}"
                    if self.stats.truth
                    else f"none on {self.opts.truth_link} within 2 s (logging estimates)"
                )
            )
            return
        r = self.command(511, MSG_IDS["SIM_GROUND_TRUTH"], interval, retries=1, timeout_s=0.5)
        self.stats.truth = r == 0
        self.log(
            "ground truth: "
            + ("simulator's SIM_GROUND_TRUTH" if self.stats.truth else "not available (logging estimates)")
        )

    def connect(self) -> None:
        """The autopilot's HEARTBEAT, its streams, and a first complete sample."""
        self.wait_heartbeat()
        self.check_vehicle()
        self.request_streams()
        self.imu_stamps.clear()  # the rate to follow is the requested streams', not the default
        opts = self.opts
        ft_wait = opts.ft_wait_s if opts.ft == "zenoh" and opts.ft_sync == "stamp" else 0
        wait_s = self.autopilot.first_sample_s
        if not self.wait_sample(-1, wait_s + ft_wait):  # the FT node may come up later
            need = self.autopilot.sample_parts + (
                " + ESC_STATUS (omega2_source = measured)" if self.needs_esc else ""
            )
            raise ControllerError(f"no complete telemetry sample ({need}) within {wait_s:g} s")

    def telemetry_rate_hz(self) -> int | None:
        """The autopilot's IMU rate from its first samples (None: too few within 1 s)."""
        stamps = self.autopilot.imu_stamps()
        if stamps is None:
            stamps = self.imu_stamps
        deadline = time.monotonic() + 1.0
        while len(stamps) < 9 and time.monotonic() < deadline and not self.stop_requested:
            self.pump(0.002)
        steps = np.diff(stamps)
        if len(steps) < 4:
            return None
        return round(1e6 / float(np.median(steps)))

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
        if tel.odom_usec != tel.imu_usec and tel.odom_usec >= in_step and odom_full_rate and not late:
            return False
        if self.stats.truth and tel.truth_usec < tel.imu_usec and tel.truth_usec >= in_step and not late:
            return False  # (a newer truth than the sample: its own is in truth_hist or lost)
        if self.opts.ft == "zenoh" and self.opts.ft_sync == "stamp" and tel.ft_usec != tel.imu_usec:
            own = _at_stamp(self.ft_hist, tel.imu_usec)
            if own is None:  # not here yet (or lost): wait for it, as long as --ft-wait
                return time.perf_counter() - self.imu_arrival > self.opts.ft_wait_s
            tel.set_ft(tel.imu_usec, own)  # the sample's own, newer ones came in before it
        return True

    def wait_sample(self, strict_after: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.ready(strict_after):
            if self.stop_requested or time.monotonic() > deadline:
                return False
            if (problem := self.autopilot.problem()) is not None:
                raise ControllerError(problem)
            self.pump(0.0005 if self.imu_fresh else 0.05)
        self.imu_fresh = False
        return True

    def fresh_sample(self, strict_after: int) -> Measurement | None:
        """The measurement of a complete sample newer than ``strict_after`` µs, if one is here."""
        if not self.ready(strict_after):
            return None
        return self.take_sample()

    def take_sample(self) -> Measurement:
        """The current sample's measurement (it is no longer fresh)."""
        self.imu_fresh = False
        return self.tel.measurement()

    def stale_groups(self) -> frozenset[str]:
        """Channel groups whose latest sample is older than this period's IMU sample (a stream
        that stopped or fell behind): the supervisor's timeout tiers act on them instead of
        taking a repeated old value for fresh."""
        tel = self.tel
        t_old = tel.imu_usec - round(1.5 * self.dt * 1e6)
        missing = []
        if tel.odom_usec < min(t_old, tel.imu_usec - self.autopilot.odom_max_age_us):
            missing.append("pose")
        if tel.esc_usec < t_old:
            missing.append("esc")
        if tel.ft_usec < t_old:
            missing.append("ft")
        return frozenset(missing)

    def truth(self) -> Truth | None:
        tel = self.tel
        if self.stats.truth and tel.truth is not None:
            if tel.truth_usec != tel.imu_usec:  # the sample's own, if the link ran on past it
                own = _at_stamp(self.truth_hist, tel.imu_usec)
                if own is not None:
                    return truth_of(SimpleNamespace(truth=own, truth_usec=tel.imu_usec))
            return truth_of(tel)
        return None

    # ------------------------------------------------------------------ the loop's plant
    def reset(self) -> Measurement:
        """The flight's first measurement: in shadow the connected sample; otherwise after
        the hold stream, the autopilot's mode and arming (:meth:`Autopilot.arm`)."""
        meas = self.tel.measurement()
        if self.opts.shadow:
            self.t0_s = meas.t_s
            self.wall0 = time.perf_counter()
            return meas
        ap = self.autopilot
        self.answering = False  # the hold stream answers from here on
        hold = hold_speeds(self.side, meas)
        t_hold = [0.0, -1.0]  # next wall time, last sample answered

        def stream_hold() -> None:
            """Hold setpoints (seq 0: never advances our lockstep plant), one per new sample —
            a lockstep chain through PX4 advances only as we answer — and at 50 Hz otherwise."""
            now = time.monotonic()
            if now >= t_hold[0] or self.tel.imu_usec != t_hold[1]:
                self.send_setpoint(None, hold, 0, max(self.tel.imu_usec, 0))
                t_hold[0], t_hold[1] = now + 0.02, self.tel.imu_usec

        # hold_stream_s on the telemetry's clock (the autopilot's); on the wall clock when that
        # clock stands still (our lockstep plant waits for a flight setpoint)
        wall0, t0_us = time.monotonic(), self.tel.imu_usec
        while not self.stop_requested:
            stream_hold()
            self.pump(0.001)
            if (problem := ap.problem()) is not None:
                raise ControllerError(problem)  # e.g. PX4's keys are not ours: say so, not later
            ran_s, walled_s = (self.tel.imu_usec - t0_us) * 1e-6, time.monotonic() - wall0
            if ran_s >= ap.hold_stream_s or (walled_s >= ap.hold_stream_s and ran_s < 0.1) or walled_s > 10:
                break
        meas = ap.arm(self, hold, stream_hold, meas)
        self.flying = True
        self.log(f"armed in {ap.external_mode}, flying")
        self.t0_us = C.usec(meas.t_s)
        self.truth_now = self.truth()
        self.wall0 = time.perf_counter()
        self.ep.split.start()
        return meas

    def period(
        self, k: int, meas: Measurement
    ) -> tuple[int, Measurement, Truth | None, float | None, frozenset[str]] | None:
        if self.stop_requested or self.left_external:
            return None
        self.meas_t_s = meas.t_s
        if self.opts.shadow:
            self.k = k
            return k, meas, self.truth(), max(0.0, meas.t_s - self.t0_s), frozenset()
        self.t_meas_us = C.usec(meas.t_s)
        if k > 0 and self.tel.imu_usec - self.t0_us > round(k * self.dt * 1e6) + 1:
            k = round((self.tel.imu_usec - self.t0_us) * 1e-6 / self.dt)  # real time: skipped
            if k >= self.side.n:
                self.k = k
                return None
        self.k = k
        self.ep.split.mark("other")
        return (k, meas, self.truth_now, (self.t_meas_us - self.t0_us) * 1e-6, self.stale_groups())

    def step(self, command: Command, last: bool = False) -> Measurement | None:
        if self.opts.shadow:
            return self._shadow_step(command, last)
        st, k = self.stats, self.k
        self.ep.split.mark("compute")
        now = time.monotonic()
        status: tuple[Any, ...] = ()
        if now >= self.t_status:  # 10 Hz, in the setpoint's datagram
            status = (C.status_values(command, self.t_meas_us),)
            self.t_status = now + 0.1
        self.send_setpoint(command, command.omega_rad_s, k + 1, self.t_meas_us, status)
        self.record.step(k, command)
        if self.ros2 is not None:  # this period's logged row: measured and reference wrench
            t_s = self.meas_t_s
            self.ros2.publish("contact_wrench", t_s, self.side.log.wrench_meas_C[k])
            self.ros2.publish("contact_wrench_ref", t_s, self.side.log.wrench_ref_C[k])
        if k > 0:
            st.latency_us.append((time.perf_counter() - self.imu_arrival) * 1e6)
        st.imu_times_s.append(self.meas_t_s)
        self.k = k + 1
        if last:
            return None
        waited = 0.0
        wait_s = self.opts.resend_timeout_s
        while not self.wait_sample(self.t_meas_us, wait_s):
            if self.stop_requested:
                return None
            waited += wait_s
            if waited >= self.opts.stall_timeout_s:
                raise ControllerError(f"telemetry stalled for {waited:.1f} s at step {k + 1}")
            # lockstep: the setpoint or its telemetry was lost; resend (same seq = no step)
            self.send_setpoint(command, command.omega_rad_s, k + 1, self.t_meas_us)
            st.resends += 1
        meas = self.tel.measurement(use_ft=True)
        self.truth_now = self.truth()
        self.ep.split.mark("codec")
        return meas

    def _shadow_step(self, command: Command, last: bool) -> Measurement | None:
        t_s = self.meas_t_s
        self.stats.latency_us.append((time.perf_counter() - self.imu_arrival) * 1e6)
        self.stats.imu_times_s.append(t_s)
        self.ep.send(C.status_message(self.d, command, C.usec(t_s), extra_faults=16))
        self.k += 1
        if last or not self.wait_sample(-1, self.opts.stall_timeout_s):
            return None
        return self.tel.measurement()

    def flown(self, k: int) -> None:
        """The loop ended after ``k`` periods: its wall time and periods into the stats."""
        self.stats.wall_s = time.perf_counter() - self.wall0
        if not self.opts.shadow:
            self.ep.split.mark("other")
            self.stats.periods = max(k, self.k)

    def safe_stop(self) -> None:
        """Hover setpoints, then the autopilot's safe stop (:meth:`Autopilot.safe_stop`), then
        what the autopilot says it did: ``final_state`` comes from its own HEARTBEAT, not from
        what was asked."""
        self.stopping = True
        try:
            meas = self.tel.measurement()
            R = np.asarray(_rot(meas.q_WB))
            hover = np.sqrt(self.side.ctrl._hover_omega2(R, np.zeros(3)))
            self.log(self.autopilot.safe_stop(self, hover, C.usec(meas.t_s)))
        except OSError as exc:
            self.log(f"safe stop incomplete: {exc}")
        self.final_state = self.autopilot_state()
        if self._end is not None:  # the autopilot's own word on why, when it came after the mode
            text, n = self._end
            said = [t for t in self.texts[n:] if self.autopilot.explains(t)]
            if said:
                self.ended = f"{text} ({said[0]!r})"

    def autopilot_state(self) -> str:
        """The autopilot's own word on its state: its latest HEARTBEAT."""
        hb = self.autopilot_hb
        if hb is None:
            return "unknown (no HEARTBEAT)"
        armed = bool(hb.base_mode & ARMED_BIT)
        mode = self.autopilot.mode_name(int(hb.custom_mode))
        hint = self.autopilot.state_hint(armed, mode)
        return f"autopilot {'ARMED' if armed else 'disarmed'}, {mode}{hint}"

    def close(self) -> None:
        self.record.close(
            resends=self.stats.resends,
            setpoints_sent=self.stats.setpoints_sent,
            supervisor_rejected=dict(getattr(self.side.ctrl, "rejected", {})),
        )
        self.ep.close()
        if self.truth_ep is not None:
            self.truth_ep.close()
        if self.zsub is not None:
            self.zsub.close()
        if self.ros2 is not None:
            self.ros2.close()
        self.autopilot.close()
        if self.given is not None and self.given is not self.autopilot:
            self.given.close()


def _rot(q: Any) -> Any:
    from thex_sitl.model.so3 import quat_to_rot

    return quat_to_rot(np.asarray(q, dtype=float))


def _at_stamp(hist: deque[tuple[int, Any]], t_usec: int) -> Any:
    """The newest entry of ``hist`` (stamp, value) stamped ``t_usec``, None if none is."""
    return next((v for t, v in reversed(hist) if t == t_usec), None)
