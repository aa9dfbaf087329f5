"""``thex-sitl hil-check --connect DEVICE``: is this autopilot link fit to carry the controller?

Read-only on the vehicle: nothing is armed, no mode is changed, no setpoint is sent. Checks, in
order (each PASS or FAIL; the exit status is 0 when all pass, 1 otherwise):

- ``heartbeat``: a HEARTBEAT from component 1 within 5 s; identity (sys/comp id, MAV_TYPE,
  MAV_AUTOPILOT, custom mode) and its rate over the measurement window (≥ 0.5 Hz).
- ``identity``: AUTOPILOT_VERSION answered to MAV_CMD_REQUEST_MESSAGE(148) (falls back to
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES), with the MAVLink 2 capability bit.
- ``rate <MSG>``: for every stream the controller needs (HIGHRES_IMU, ODOMETRY, and FT_SAMPLE
  unless FT comes over Zenoh) MAV_CMD_SET_MESSAGE_INTERVAL is ACCEPTED and the achieved rate —
  on the autopilot's clock, from the messages' time stamps — is ≥ 80 % of the requested one
  (ODOMETRY: ≥ 45 %, a PX4's EKF2 publishes it every other IMU sample). ArduPilot keeps
  intervals in whole ms of its ``SCHED_LOOP_RATE`` loop (DENIED under 3 ms at 400 Hz): asked,
  as the controller asks it, for the shortest interval it streams steadily (5 ms at 400 Hz,
  ``bridge/ardupilot/autopilot.py``) and judged against that rate. ESC_STATUS only with
  ``--esc``: the controller needs it only with ``omega2_source = measured``, and a PX4 without
  ESC telemetry has none.
- ``latency``: TIMESYNC round trips at 20 Hz; ≥ 90 % answered and p95 RTT ≤ 20 ms.
- ``packet loss``: sequence gaps of the autopilot's frames ≤ 5 % (a healthy PX4 SITL showed ~2 % over
  loopback UDP, gaps of its own sender) and no undecodable bytes.
- ``FT stream``: FT samples (MAVLink FT_SAMPLE or the Zenoh topic) arrive, are finite, flagged
  valid and not saturated, with no gap longer than 10 nominal periods (at least 100 ms).
- ``signing``: whether the autopilot's frames carry a MAVLink 2 signature (read from the frame
  header; verifying it needs the key). PASS when consistent (all signed or none); a mix means
  a downgrade window (docs/facts.md §7).
- ``shadow run``: the core's controller (``controller --shadow``) on live telemetry for the
  window: ≥ 90 % of the expected steps, every QP solved, commands finite and within the motor
  bounds, p99 solve time below one control period; and the autopilot's vehicle is not another
  than the run's vehicle.toml (PX4: its CA_ROTOR* parameters; "not checked" when it has none).
  PX4 and ArduPilot are told apart by HEARTBEAT: ArduPilot's pose streams are
  LOCAL_POSITION_NED and ATTITUDE_QUATERNION (it has no ODOMETRY output).

Requested rates are set back to the autopilot's defaults (interval 0) at the end.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import bridge  # noqa: F401  (MAVLINK20=1)
from bridge.cli_options import zenoh_config_option, zenoh_key_option
from bridge.mavlink.link import Endpoint
from thex_sitl.cli_fields import Group, option, options_from
from thex_sitl.run_options import task_option, vehicle_option

STREAM_IDS = {
    "HIGHRES_IMU": 105,
    "ODOMETRY": 331,
    "ESC_STATUS": 291,
    "FT_SAMPLE": 54001,
    "LOCAL_POSITION_NED": 32,
    "ATTITUDE_QUATERNION": 31,
}
# the pose streams the controller reads from each stack: PX4's ODOMETRY; ArduPilot has none and
# sends position and attitude apart (bridge/ardupilot/autopilot.py)
POSE_STREAMS = {"PX4": ["ODOMETRY"], "ArduPilot": ["LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"]}
MAV_TYPES = {1: "FIXED_WING", 2: "QUADROTOR", 13: "HEXAROTOR", 14: "OCTOROTOR"}
MAV_AUTOPILOTS = {3: "ARDUPILOTMEGA", 12: "PX4", 0: "GENERIC"}
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
RATE_FRACTION_MIN = 0.8  # a healthy PX4 at 921600 baud (-m minimal -r 92000): IMU 89 % of 250 Hz
LOSS_MAX = 0.05  # a healthy real PX4 over loopback UDP: ~2 % sequence gaps (its own send drops)
RTT_P95_MAX_MS = 20.0
GCS_SYSID, GCS_COMPID = 255, 190  # a ground station's ids (PX4's GCS link client)


# Share of the requested rate a stream can reach on a healthy PX4: its ODOMETRY follows EKF2's
# filter updates, every other IMU sample (~124 Hz when 250 Hz is asked; docs/facts.md §11).
STREAM_RATE_SHARE = {"ODOMETRY": 0.5}


def stream_rate(msgs: list[Any], window_s: float) -> tuple[float, float]:
    """(rate in Hz, the autopilot's clock speed against the wall clock over the window).

    A lockstep SITL running faster than real time is judged on its own clock (the messages'
    ``time_usec`` span); a link that cannot carry the streams on the wall clock."""
    stamps = sorted(_stamp_us(m) for m in msgs if _stamp_us(m))
    if len(stamps) < 2:
        return len(msgs) / window_s, 1.0
    span_s = (stamps[-1] - stamps[0]) * 1e-6
    # the longer of the two: a link that falls behind delivers old samples in bursts (its stamps
    # span less than the window), a simulation faster than real time spans more
    return (len(stamps) - 1) / max(span_s, window_s), span_s / window_s


def _stamp_us(m: Any) -> int:
    """A message's time on the autopilot's clock, µs (``time_usec``, else ``time_boot_ms``)."""
    t = getattr(m, "time_usec", None)
    if t is None:
        t = getattr(m, "time_boot_ms", 0) * 1000
    return int(t)


def stack_of(hb: Any) -> str:
    """The flight stack a HEARTBEAT names: "ArduPilot" (MAV_AUTOPILOT_ARDUPILOTMEGA), else "PX4"
    (PX4, and the plant and stand-ins that follow its conventions)."""
    return "ArduPilot" if int(hb.autopilot) == 3 else "PX4"


def mode_text(hb: Any) -> str:
    """The HEARTBEAT's custom mode by its stack's name for it."""
    if stack_of(hb) == "ArduPilot":
        from bridge.ardupilot.autopilot import MODE_NAMES as AP_MODES

        name = AP_MODES.get(int(hb.custom_mode))
    else:
        from bridge.px4.autopilot import MODE_NAMES as PX4_MODES

        name = PX4_MODES.get(int(hb.custom_mode))
    return f"mode {hb.custom_mode}" + (f" ({name})" if name else "")


PENDING_MAX = 2000  # messages a wait keeps for the next (IMU at 250 Hz: several seconds)


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    measured: str
    required: str


class Probe:
    """A ground-station-like MAVLink client: sends a 1 Hz heartbeat, records what arrives."""

    def __init__(self, url: str, sysid: int = GCS_SYSID, compid: int = GCS_COMPID) -> None:
        self.ep = Endpoint(url, sysid, compid)
        self.d = self.ep.d
        self.target = (1, 1)
        self.t_hb = 0.0
        self.recording = False
        self.records: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.acks: dict[int, int] = {}
        self.params: dict[str, tuple[float, int]] = {}  # PARAM_VALUE: name → (value, type)
        self.frames_signed = 0
        self.frames_unsigned = 0
        self.autopilot_hb: Any = None
        # (arrival time, message) of the newest PENDING_MAX, for ``wait`` to look back on
        self._seen: deque[tuple[float, Any]] = deque(maxlen=PENDING_MAX)

    def pump(self, timeout_s: float = 0.0) -> list[Any]:
        """The messages that arrived (within ``timeout_s``), each seen once by the caller."""
        now = time.monotonic()
        if now >= self.t_hb:
            self.ep.send(self.d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # GCS, INVALID
            self.t_hb = now + 1.0
        msgs = self.ep.poll(timeout_s)
        t = time.monotonic()
        for m in msgs:
            self._seen.append((t, m))
            typ = m.get_type()
            if typ == "HEARTBEAT" and m.autopilot != 8 and m.get_srcComponent() == 1:
                if self.autopilot_hb is None:
                    self.target = (m.get_srcSystem(), m.get_srcComponent())
                self.autopilot_hb = m
            elif typ == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif typ == "PARAM_VALUE":
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                self.params[pid.rstrip("\x00")] = (float(m.param_value), int(m.param_type))
            if self.recording:
                self.records[typ].append((t, m))
                if (m.get_srcSystem(), m.get_srcComponent()) == self.target:
                    hdr = getattr(m, "_header", None)
                    if hdr is not None and hdr.incompat_flags & 1:
                        self.frames_signed += 1
                    else:
                        self.frames_unsigned += 1
        return msgs

    def wait(self, typ: str, timeout_s: float, pred: Any = None, since: float | None = None) -> Any:
        """The first ``typ`` message (satisfying ``pred``) within ``timeout_s``, else None: one
        that has arrived already (at or after ``since``, monotonic s; default: any of the newest
        PENDING_MAX) and no wait has returned, or the first to arrive. Looking back matters: a
        PX4 sends AUTOPILOT_VERSION just before the COMMAND_ACK of its request, often in an
        earlier datagram, so it arrives during the wait for that ACK (dropping it failed the
        identity check)."""
        t_from = -math.inf if since is None else since
        deadline = time.monotonic() + timeout_s

        def take() -> Any:
            for i, (t, m) in enumerate(self._seen):
                if t >= t_from and m.get_type() == typ and (pred is None or pred(m)):
                    del self._seen[i]
                    return m
            return None

        m = take()
        while m is None and time.monotonic() < deadline:
            if self.pump(max(0.0, min(0.05, deadline - time.monotonic()))):
                m = take()
        return m

    def command(self, cmd: int, *params: float, timeout_s: float = 1.0, retries: int = 3) -> int | None:
        """COMMAND_LONG with retries (confirmation counts up); the MAV_RESULT or None."""
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        for attempt in range(retries):
            self.acks.pop(cmd, None)
            t_sent = time.monotonic()  # an older ACK of this command answers an earlier request
            self.ep.send(self.d.MAVLink_command_long_message(*self.target, cmd, attempt, *p))
            ack = self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd, since=t_sent)
            if ack is not None:
                return int(ack.result)
        return None

    def read_params(
        self, names: list[str], timeout_s: float = 0.5, retries: int = 2
    ) -> dict[str, tuple[float, int]]:
        """The autopilot's parameters ``names`` (PARAM_REQUEST_READ, read-only; asked again up to
        ``retries`` times): name → (value, MAV_PARAM_TYPE); the unanswered left out."""
        for n in names:
            self.params.pop(n, None)
        for _ in range(retries):
            missing = [n for n in names if n not in self.params]
            if not missing:
                break
            for n in missing:
                self.ep.send(self.d.MAVLink_param_request_read_message(*self.target, n.encode(), -1))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and any(n not in self.params for n in missing):
                self.pump(0.02)
        return {n: self.params[n] for n in names if n in self.params}

    def close(self) -> None:
        self.ep.close()


@dataclass
class HilOptions:
    """``thex-sitl hil-check``: which link, what the vehicle flies, and what passes."""

    url: str = option("--connect", group=Group.LINK, help="DEVICE, serial:DEVICE:BAUD, udp:..., tcp:...")
    task: str = task_option(help="the task of the shadow run (default push-and-slide)")
    vehicle: str | None = vehicle_option()  # vehicle .toml (None: the task's, else the shipped one)
    ft: str = option("--ft", choices=("mavlink", "zenoh"), default="mavlink", group=Group.FT)
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()
    duration_s: float = option(
        "--duration", type=float, default=3.0, group=Group.TIMING, help="seconds per measurement"
    )
    rate_hz: float = option(
        "--rate", type=float, default=250.0, group=Group.LINK, help="requested stream rate, Hz"
    )
    max_gap_s: float = option(  # FT stream: longest silence that still counts as healthy
        "--max-gap",
        type=float,
        default=0.1,
        group=Group.FT,
        help="FT stream: longest gap between samples that still passes, s",
    )
    min_rate_fraction: float = option(  # achieved / requested stream rate that passes
        "--min-rate",
        type=float,
        default=RATE_FRACTION_MIN,
        group=Group.LINK,
        help="achieved/requested stream rate that still passes (fraction)",
    )
    esc: bool = option(  # require ESC_STATUS (omega2_source = measured)
        "--esc",
        action="store_true",
        group=Group.LINK,
        help="also require ESC_STATUS at the rate (the controller needs it only with "
        "omega2_source = measured; a PX4 without ESC telemetry has none)",
    )
    heartbeat_timeout_s: float = 5.0
    results: dict[str, Any] = field(default_factory=dict)


def _fmt_version(v: int) -> str:
    return f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"


def signing_state(signed: int, unsigned: int) -> tuple[bool, str]:
    """(consistent, text) from counts of signed / unsigned frames of the autopilot."""
    if signed and unsigned:
        return False, f"MIXED: {signed} signed, {unsigned} unsigned frames"
    if signed:
        return True, f"signed ({signed} frames)"
    return True, f"unsigned ({unsigned} frames; link open to any sender)"


def run_checks(opts: HilOptions) -> list[Check]:
    checks: list[Check] = []
    probe = Probe(opts.url)
    try:
        hb = probe.wait(
            "HEARTBEAT", opts.heartbeat_timeout_s, lambda m: m.autopilot != 8 and m.get_srcComponent() == 1
        )
        if hb is None:
            checks.append(
                Check(
                    "heartbeat",
                    False,
                    f"none on {opts.url}",
                    f"HEARTBEAT of comp 1 within {opts.heartbeat_timeout_s:.0f} s",
                )
            )
            return checks
        sysid, compid = probe.target
        ident = (
            f"sys {sysid} comp {compid}, {MAV_TYPES.get(hb.type, hb.type)}, "
            f"{MAV_AUTOPILOTS.get(hb.autopilot, hb.autopilot)}, {mode_text(hb)}, "
            f"{'armed' if hb.base_mode & 128 else 'disarmed'}"
        )

        # identity
        # asked up to three times: on a busy serial link a PX4 acknowledges the request and
        # then drops the message when its send buffer is full (seen at 921600 baud)
        av, r = None, None
        for _ in range(3):
            t_ask = time.monotonic()
            r = probe.command(512, 148, timeout_s=1.0)
            av = probe.wait("AUTOPILOT_VERSION", 1.0, since=t_ask)
            if av is not None:
                break
        if av is None:
            t_ask = time.monotonic()
            probe.command(520, 1, timeout_s=1.0)
            av = probe.wait("AUTOPILOT_VERSION", 1.0, since=t_ask)
        if av is None:
            checks.append(
                Check(
                    "identity",
                    False,
                    f"no AUTOPILOT_VERSION (ack {r})",
                    "AUTOPILOT_VERSION on request, MAVLink 2",
                )
            )
        else:
            mav2 = bool(av.capabilities & MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            checks.append(
                Check(
                    "identity",
                    mav2,
                    f"sw {_fmt_version(av.flight_sw_version)}, caps "
                    f"0x{av.capabilities:x}{'' if mav2 else ' (no MAVLINK2)'}",
                    "AUTOPILOT_VERSION on request, MAVLink 2",
                )
            )

        # stream rates
        # only what the controller needs: a 921600 baud link carries IMU at 250 Hz and EKF2's
        # odometry, not ESC_STATUS on top (docs/facts.md §6 link budget)
        streams = ["HIGHRES_IMU", *POSE_STREAMS[stack_of(hb)]] + (["ESC_STATUS"] if opts.esc else [])
        if opts.ft == "mavlink":
            streams.append("FT_SAMPLE")
        interval_us, rate_hz, interval_txt = stream_request(probe, hb, opts.rate_hz)
        acks = {n: probe.command(511, STREAM_IDS[n], interval_us) for n in streams}
        zsub: Any = None
        if opts.ft == "zenoh":
            from bridge.zenoh import ft as zenoh_ft

            zsub = zenoh_ft.FtSubscriber(opts.zenoh_config, opts.zenoh_key)
        t_settle = time.monotonic() + 0.3
        while time.monotonic() < t_settle:
            probe.pump(0.01)
        if zsub is not None:
            while not zsub.queue.empty():
                zsub.queue.get_nowait()

        # measurement window: count arrivals, ping TIMESYNC at 20 Hz
        st = probe.ep.stats
        rx0, lost0, bad0 = st.rx_msgs, st.lost, st.bad_data
        probe.recording = True
        pings: dict[int, float] = {}
        rtts_ms: list[float] = []
        t0 = time.monotonic()
        t_end = t0 + opts.duration_s
        t_ping = t0
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if now >= t_ping:
                ts1 = time.monotonic_ns()
                pings[ts1] = now
                probe.ep.send(probe.d.MAVLink_timesync_message(0, ts1))
                t_ping = now + 0.05
            for m in probe.pump(min(0.01, max(0.0, t_end - now))):
                if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 in pings:
                    rtts_ms.append((time.monotonic() - pings.pop(m.ts1)) * 1e3)
        window = time.monotonic() - t0
        probe.recording = False
        # late TIMESYNC answers still count as answered (their RTT is what it is)
        t_late = time.monotonic() + 0.1
        while pings and time.monotonic() < t_late:
            for m in probe.pump(0.01):
                if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 in pings:
                    rtts_ms.append((time.monotonic() - pings.pop(m.ts1)) * 1e3)
        rec = probe.records
        n_hb = sum(1 for _, m in rec["HEARTBEAT"] if m.get_srcComponent() == compid)
        hb_hz = n_hb / window
        checks.insert(
            0, Check("heartbeat", hb_hz >= 0.5, f"{ident}; {hb_hz:.1f} Hz", "comp 1 HEARTBEAT, ≥ 0.5 Hz")
        )
        for n in streams:
            msgs = [m for _, m in rec[n] if n != "ESC_STATUS" or m.index == 0]  # ESC: 2 per sample
            hz, clock = stream_rate(msgs, window)
            need = opts.min_rate_fraction * STREAM_RATE_SHARE.get(n, 1.0)
            ok = acks[n] == 0 and hz >= need * rate_hz
            clock_txt = f", autopilot clock {clock:.2f}x wall" if abs(clock - 1.0) > 0.05 else ""
            checks.append(
                Check(
                    f"rate {n}",
                    ok,
                    f"requested {rate_hz:.0f} Hz{interval_txt} (ack {acks[n]}), "
                    f"achieved {hz:.1f} Hz ({100 * hz / rate_hz:.0f} %){clock_txt}",
                    f"ACCEPTED, ≥ {100 * need:.0f} % of requested",
                )
            )

        n_pings = len(rtts_ms) + len(pings)
        if rtts_ms:
            a = np.array(rtts_ms)
            p50, p95 = float(np.median(a)), float(np.percentile(a, 95))
            ok = len(rtts_ms) >= 0.9 * n_pings and p95 <= RTT_P95_MAX_MS
            checks.append(
                Check(
                    "latency",
                    ok,
                    f"TIMESYNC RTT median {p50:.2f} ms, p95 {p95:.2f} ms, {len(rtts_ms)}/{n_pings} answered",
                    f"≥ 90 % answered, p95 ≤ {RTT_P95_MAX_MS:.0f} ms",
                )
            )
        else:
            checks.append(Check("latency", False, f"0/{n_pings} TIMESYNC answered", "TIMESYNC answered"))

        rx, lost, bad = st.rx_msgs - rx0, st.lost - lost0, st.bad_data - bad0
        frac = lost / max(1, rx + lost)
        checks.append(
            Check(
                "packet loss",
                frac <= LOSS_MAX and bad == 0,
                f"{lost} lost of {rx + lost} ({100 * frac:.2f} %), {bad} bad",
                f"≤ {100 * LOSS_MAX:.0f} % sequence gaps, no bad data",
            )
        )

        checks.append(_ft_check(opts, rec["FT_SAMPLE"], zsub, window))
        if zsub is not None:
            zsub.close()

        ok, text = signing_state(probe.frames_signed, probe.frames_unsigned)
        checks.append(Check("signing", ok, text, "all frames signed or none"))
    finally:
        probe.close()

    checks.append(_shadow_check(opts, rate_hz))
    _restore_rates(opts.url, streams)
    return checks


def stream_request(probe: Probe, hb: Any, rate_hz: float) -> tuple[int, float, str]:
    """(interval to ask for, µs; the rate that gives, Hz; how it was chosen, for the table) for
    streams wanted at ``rate_hz``. A PX4 takes the interval as asked. ArduPilot keeps whole ms
    and sends from its SCHED_LOOP_RATE loop (DENIED under 0.8 loop periods, irregular when not a
    whole number of them): asked as the controller asks it
    (:func:`bridge.ardupilot.autopilot.streamable_interval_us`, 5 ms at 400 Hz) and judged
    against what that interval gives."""
    interval_us = round(1e6 / rate_hz)
    if stack_of(hb) != "ArduPilot":
        return interval_us, rate_hz, ""
    from bridge.ardupilot.autopilot import streamable_interval_us

    asked, loop_hz = streamable_interval_us(probe.read_params, interval_us)
    if asked == interval_us:
        return asked, rate_hz, ""
    return (
        asked,
        1e6 / asked,
        (
            f" (every {asked * 1e-3:g} ms: ArduPilot streams whole ms of its "
            f"{loop_hz} Hz loop; {rate_hz:.0f} Hz wanted)"
        ),
    )


def _ft_check(opts: HilOptions, samples: list[tuple[float, Any]], zsub: Any, window: float) -> Check:
    req = f"finite, valid, unsaturated, no stale gap, ≥ {100 * opts.min_rate_fraction:.0f} % rate"
    times: list[float] = []
    vals: list[tuple[float, ...]] = []
    valid = True
    if zsub is not None:
        from queue import Empty

        while True:
            try:
                _, ft = zsub.queue.get_nowait()
            except Empty:
                break
            vals.append(tuple(ft))
        src = "Zenoh"
        hz_req = None  # the publisher's rate is not ours to set
    else:
        for t, m in samples:
            times.append(t)
            vals.append((*m.force, *m.torque))
            valid = valid and bool(m.status & 1) and not (m.status & 2)
        src = "FT_SAMPLE"
        hz_req = opts.rate_hz
    if not vals:
        return Check("FT stream", False, f"no {src} samples", req)
    finite = bool(np.all(np.isfinite(np.array(vals))))
    hz = len(vals) / window
    gap = max(np.diff(times)) if len(times) > 1 else 0.0
    gap_max = max(10.0 / opts.rate_hz, opts.max_gap_s)  # stale: longer than a scheduler hiccup
    ok = finite and valid and gap <= gap_max and (hz_req is None or hz >= opts.min_rate_fraction * hz_req)
    return Check(
        "FT stream",
        ok,
        f"{src} {hz:.1f} Hz, max gap {1e3 * gap:.1f} ms, "
        f"{'finite' if finite else 'NON-FINITE'}, {'valid' if valid else 'INVALID'}",
        req,
    )


def _shadow_check(opts: HilOptions, stream_hz: float) -> Check:
    """The shadow run for ``opts.duration_s`` at ``stream_hz`` (the rate the streams were asked
    at, at most the control rate)."""
    from bridge.controller.node import ControllerError, ControllerNode, ControllerOptions
    from thex_sitl.sim.spec import RunSpec

    spec = RunSpec(task=opts.task, vehicle=opts.vehicle)
    req = "≥ 90 % steps, all QP solved, ω finite in bounds, p99 solve < dt, not another vehicle"
    try:
        node = ControllerNode(
            spec,
            ControllerOptions(
                url=opts.url,
                ft=opts.ft,
                shadow=True,
                plots=False,
                zenoh_config=opts.zenoh_config,
                zenoh_key=opts.zenoh_key,
                heartbeat_timeout_s=opts.heartbeat_timeout_s,
                stall_timeout_s=2.0,
                quiet=True,
                max_steps=1,
            ),
        )
        rate = min(stream_hz, 1.0 / node.dt)
        expected = int(opts.duration_s * rate)
        node.opts.max_steps = expected
        node.opts.stream_rate_hz = rate  # what the rate checks showed the link carries
        with np.errstate(divide="ignore", invalid="ignore"):  # frozen sim: dt = 0 in metrics
            result = node.run()
    except (ControllerError, OSError) as exc:
        return Check("shadow run", False, f"failed: {exc}", req)
    log = result.log
    steps = len(log.t_s)
    p = node.side.params
    om = log.omega_cmd
    finite = bool(np.all(np.isfinite(om)))
    in_bounds = finite and bool(np.all((om >= p.omega_min_rad_s - 1e-6) & (om <= p.omega_max_rad_s + 1e-6)))
    solved = bool(np.all(log.qp_solved))
    t_us = log.qp_build_us + log.qp_solve_us
    p99 = float(np.percentile(t_us, 99)) if steps else math.inf
    lat = np.array(node.stats.latency_us) if node.stats.latency_us else np.zeros(1)
    # the vehicle the autopilot flies (PX4: its CA_ROTOR* geometry) against the run's
    same, vehicle_txt = node.plant.vehicle_check or (None, "vehicle not checked")
    ok = steps >= 0.9 * expected and solved and in_bounds and p99 < node.dt * 1e6 and same is not False
    others = {k: v for k, v in result.statuses.items() if k != "solved"}
    other_txt = f" ({', '.join(f'{v} {k}' for k, v in sorted(others.items()))})" if others else ""
    return Check(
        "shadow run",
        ok,
        f"{steps}/{expected} steps, solved {int(np.sum(log.qp_solved))}{other_txt}, ω "
        f"{'in bounds' if in_bounds else 'OUT OF BOUNDS'}, QP p99 {p99:.0f} µs, "
        f"telemetry→command median {np.median(lat):.0f} µs; {vehicle_txt}",
        req,
    )


def _restore_rates(url: str, streams: list[str]) -> None:
    try:
        probe = Probe(url)
    except OSError:
        return
    try:
        if probe.wait("HEARTBEAT", 2.0, lambda m: m.get_srcComponent() == 1) is not None:
            for n in [*streams, "SIM_GROUND_TRUTH"]:
                probe.command(511, STREAM_IDS.get(n, 54003), 0, timeout_s=0.3, retries=1)
    finally:
        probe.close()


def format_table(checks: list[Check]) -> str:
    w = max(len(c.name) for c in checks)
    wm = max(len(c.measured) for c in checks)
    lines = [
        f"{'check':<{w}}  result  {'measured':<{wm}}  requirement",
        f"{'-' * w}  ------  {'-' * wm}  -----------",
    ]
    for c in checks:
        lines.append(f"{c.name:<{w}}  {'PASS' if c.ok else 'FAIL':<6}  {c.measured:<{wm}}  {c.required}")
    failed = [c.name for c in checks if not c.ok]
    lines.append(
        f"hil-check: {'PASS' if not failed else 'FAIL'} ({len(checks) - len(failed)}/"
        f"{len(checks)} passed{'; failed: ' + ', '.join(failed) if failed else ''})"
    )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from thex_sitl.warmup import warm_up

    warm_up()  # load/compile every kernel before a link opens and a clock runs
    opts = options_from(HilOptions, args)
    print(
        f"thex-sitl hil-check on {opts.url}: {opts.duration_s:.1f} s per measurement, "
        f"streams requested at {opts.rate_hz:.0f} Hz",
        flush=True,
    )
    checks = run_checks(opts)
    print(format_table(checks), flush=True)
    return 0 if checks and all(c.ok for c in checks) else 1
