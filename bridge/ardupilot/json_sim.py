"""``thex-sitl ardupilot-sim``: the core plant as ArduPilot's physics over its JSON SITL interface.

ArduPilot (``arducopter --model JSON``) sends one servo packet per physics frame to UDP 9002 and
waits for the state before it simulates on (strict lockstep: its clock only advances by our
``timestamp``; wire format and frames in :mod:`bridge.ardupilot.json_wire`). This process:

- binds UDP ``--host:--port`` (default 127.0.0.1:9002) and answers each servo packet to its
  sender: a new frame count → one plant step of dt = 1/``--rate`` with the motor PWMs as
  propeller speeds (:func:`bridge.ardupilot.params.omega_of_pwm`), then the state at the new
  time; a repeated frame count (ArduPilot resends after 1 s without an answer) → the same state
  again, no step;
- the state is the core sensor suite's measurement (same noise models and seed as ``simulate``
  and ``px4-sim``) plus px4-sim's flight-stack noise on gyro and accelerometer (:class:`HilNoise`,
  the same stream); ArduPilot makes its barometer, magnetometer and GPS from the position and
  attitude itself, their noise set in ``thex.parm`` to px4-sim's σ (``SIM_BARO_RND``,
  ``SIM_MAG_RND``); attitude is the true one (px4-sim's too);
- armed is told from the PWM (ArduPilot outputs ``MOT_PWM_MIN`` or 0 disarmed, at least
  ``MOT_SPIN_ARM`` above it armed): ``--spawn task`` holds the vehicle at the task's start pose
  (a test stand, time running) until the first armed packet, ``--spawn ground`` stands it on the
  floor under physics from boot (ArduPilot's own take-off);
- ``--out DIR`` writes ``truth.csv`` (every step, on the simulation clock = ArduPilot's) and
  ``servo.csv`` (the PWMs of every frame: what ArduPilot output, e.g. through the Lua script);
  ``--ft-link`` sends SIM_GROUND_TRUTH + FT_SAMPLE per step (the controller's truth link), FT on
  Zenoh as px4-sim;
- stops after ``--max-steps``, on SIGINT/SIGTERM, or ``--idle-timeout`` wall seconds without a
  packet once ArduPilot has started (it exited), with the truth written.
"""

from __future__ import annotations

import dataclasses
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.ardupilot import json_wire as J
from bridge.ardupilot.params import PWM_MAX_US, PWM_MIN_US
from bridge.cli_options import (
    ground_option,
    hil_noise_option,
    quiet_option,
    simulator_ft_option,
    spawn_option,
    zenoh_config_option,
    zenoh_key_option,
)
from bridge.mavlink import codec as C
from bridge.mavlink.link import Endpoint
from bridge.plant.truth_log import TruthLog
from bridge.px4.sensor_models import HilNoise, hil_noise_rng
from thex_sitl.cli_fields import Group, option
from thex_sitl.errors import InputError
from thex_sitl.model.params import VehicleParams
from thex_sitl.sim.builders import task_of
from thex_sitl.sim.loop import frozen_heap
from thex_sitl.sim.sides import SimSide
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task
from thex_sitl.warmup import warm_up


@dataclass
class ArduPilotSimOptions:
    """``thex-sitl ardupilot-sim``: where ArduPilot's servo packets arrive, the world and IMU
    noise, the FT output, pacing and time-outs (the run itself: RunOptions)."""

    host: str = option(
        "--host",
        default="127.0.0.1",
        env="ardupilot_sim_host",
        group=Group.SIMULATOR,
        help="address to bind (0.0.0.0 for an ArduPilot on another host)",
    )
    port: int = option(
        "--port",
        type=int,
        default=9002,
        env="ardupilot_sim_port",
        group=Group.SIMULATOR,
        help="UDP port ArduPilot sends its servo packets to (its default 9002)",
    )
    ground_z_m: float | None = ground_option(
        "the floor under the landing gear at z_W = Z m (default 0), or none"
    )
    spawn: str = spawn_option(  # task | ground (px4-sim's meaning)
        "task (default): at the task's start pose, held there until ArduPilot "
        "arms; ground: standing on the floor below it, for ArduPilot's own take-off"
    )
    hil_noise: HilNoise | None = hil_noise_option(
        "white noise on the IMU ArduPilot reads, σ accel m/s², gyro rad/s (px4-sim's; "
        "mag and baro σ go to ArduPilot's SIM_MAG_RND/SIM_BARO_RND in thex.parm)"
    )
    ft: str = simulator_ft_option()  # zenoh | none
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()
    ft_link: str | None = option(
        "--ft-link",
        default=None,
        env="ft_link",
        group=Group.FT,
        help="optional MAVLink link for FT_SAMPLE + SIM_GROUND_TRUTH each step, e.g. "
        "udpout:127.0.0.1:14600 to the controller's --truth-link",
    )
    out: str | None = option(
        "--out",
        default=None,
        env="out",
        metavar="DIR",
        group=Group.OUTPUT,
        help="write DIR/truth.csv: the true state, contact wrench and FT sample each step",
    )
    real_time: bool = option(  # not faster than the wall clock (ArduPilot at --speedup 1 is not either)
        "--real-time", action="store_true", group=Group.TIMING, help="answer no faster than the wall clock"
    )
    idle_timeout_s: float = option(
        "--idle-timeout",
        type=float,
        default=5.0,
        group=Group.TIMING,
        help="wall seconds without a servo packet, once ArduPilot started, before stopping",
    )
    max_steps: int | None = option(
        "--max-steps", type=int, default=None, group=Group.TIMING, help="stop after this many steps"
    )
    quiet: bool = quiet_option()
    rate_hz: float | None = None  # physics rate (1/dt); default: the spec's / task's


@dataclass
class SimStats:
    packets: int = 0
    steps: int = 0
    resends: int = 0
    bad_packets: int = 0
    armed: bool = False
    released: bool = False
    frame_rate_hz: int = 0
    last_error: str = ""


SERVO_COLUMNS = ["t_s", "frame", *[f"pwm_{i}_us" for i in range(6)]]


class ServoLog:
    """servo.csv: per new frame, the simulation time it arrived at, ArduPilot's frame count and
    the six motor PWMs (what ArduPilot, or the Lua command path, output), written at the end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = np.empty((1 << 14, len(SERVO_COLUMNS)))
        self.n = 0

    def add(self, t_s: float, frame: int, pwm: Any) -> None:
        if self.n == len(self.rows):
            self.rows = np.concatenate([self.rows, np.empty_like(self.rows)])
        r = self.rows[self.n]
        r[0], r[1], r[2:8] = t_s, frame, pwm
        self.n += 1

    def write(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(
            self.path,
            self.rows[: self.n],
            delimiter=",",
            header=",".join(SERVO_COLUMNS),
            comments="",
            fmt="%.9g",
        )
        return self.path


class ArduPilotSim:
    def __init__(
        self,
        spec: RunSpec,
        opts: ArduPilotSimOptions,
        params: VehicleParams | None = None,
        task: Task | None = None,
    ) -> None:
        self.opts = opts
        task = task or task_of(spec)
        if opts.rate_hz is not None:
            task = dataclasses.replace(task, control_rate_hz=float(opts.rate_hz))
        self.sim = SimSide(spec, params, task)
        try:
            self.sim.place(opts.spawn, opts.ground_z_m)
        except ValueError as exc:  # the options' spawn and ground refused (SimSide.place says why)
            raise InputError(str(exc)) from exc
        p = self.sim.params
        self.omega_lo = float(p.omega_min_rad_s)
        self.omega_span = float(p.omega_max_rad_s) - self.omega_lo
        self.dt = self.sim.dt_s
        self.dt_us = C.usec(self.dt)
        self.k = 0
        self.stats = SimStats(released=opts.spawn == "ground")
        self.hil_rng = hil_noise_rng(spec.seed) if opts.hil_noise is not None else None
        self.last_frame: int | None = None
        self.reply = self.state_bytes()
        self.running = True
        self.t_wall0: float | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((opts.host, opts.port))
        except OSError as exc:
            self.sock.close()
            raise OSError(
                f"ardupilot-sim: cannot bind UDP {opts.host}:{opts.port} ({exc.strerror}); "
                "is another simulator running? pick another --port and give ArduPilot "
                "--sim-port-out (or --model JSON:HOST) to match"
            ) from exc
        self.zpub: Any = None
        if opts.ft == "zenoh":
            from bridge.zenoh import ft as zenoh_ft

            self.zpub = zenoh_ft.FtPublisher(opts.zenoh_config, opts.zenoh_key)
        self.ft_ep = Endpoint(opts.ft_link, 1, 1) if opts.ft_link else None
        self.truth_log = TruthLog(Path(opts.out) / "truth.csv") if opts.out else None
        self.servo_log = ServoLog(Path(opts.out) / "servo.csv") if opts.out else None
        self.log(
            f"physics {1.0 / self.dt:g} Hz (dt {self.dt * 1e3:g} ms), spawn {opts.spawn}"
            + (
                f", IMU noise σ accel {opts.hil_noise.accel_m_s2:g} m/s², gyro "
                f"{opts.hil_noise.gyro_rad_s:g} rad/s"
                if opts.hil_noise
                else ", noise-free IMU"
            )
        )

    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[ardupilot-sim] {text}", flush=True)

    @property
    def t_s(self) -> float:
        return self.k * self.dt_us * 1e-6

    @property
    def wire_timestamp_s(self) -> float:
        """The JSON ``timestamp``: k·dt plus k ps. ArduPilot advances its clock by
        ``time_now_us += deltat * 1e6`` (SIM_JSON.cpp, a uint64 += double: truncated), and the
        difference of two k·dt doubles is as often just below dt as above: without the bias
        its clock lost 1 µs every 14 frames or so at 1 kHz (measured: 1.6 ms behind ours at
        8 s, 8.4 ms at 50 s), so its stamps never met our truth's. 1 ps a frame puts each
        increment just above dt_us: its clock is k·dt_us, ours, exactly."""
        return (self.k * self.dt_us + self.k * 1e-6) * 1e-6

    def omega_of(self, pwm: Any) -> np.ndarray:
        """:func:`bridge.ardupilot.params.omega_of_pwm` for six PWMs, without numpy's overhead."""
        lo, span, width = self.omega_lo, self.omega_span, float(PWM_MAX_US - PWM_MIN_US)
        return np.array([lo + span * min(1.0, max(0.0, (x - PWM_MIN_US) / width)) for x in pwm])

    # ------------------------------------------------------------------ state out
    def state_bytes(self) -> bytes:
        meas = self.sim.meas
        st = self.sim.plant.state
        a = np.asarray(meas.accel_B, dtype=float)
        w = np.asarray(meas.gyro_B, dtype=float)
        noise, rng = self.opts.hil_noise, self.hil_rng
        if noise is not None and rng is not None:  # FRD noise = FLU noise mirrored: same law
            a = a + noise.accel_m_s2 * rng.standard_normal(3)
            w = w + noise.gyro_rad_s * rng.standard_normal(3)
        return J.state_of(self.wire_timestamp_s, w, a, meas.p_W, st.q_WB, meas.v_W).encode()

    def record(self) -> None:
        meas = self.sim.meas
        if self.zpub is not None and meas.ft_S is not None:
            self.zpub.publish(self.t_s, meas.ft_S)
        if self.truth_log is None and self.ft_ep is None:
            return
        tr = self.sim.truth()
        t_us = self.k * self.dt_us
        if self.truth_log is not None:
            self.truth_log.add(self.t_s, tr, self.sim.plant.state.w_B, self.stats.armed, meas.ft_S)
        if self.ft_ep is not None:
            msgs: list[Any] = [
                C.truth_values(
                    t_us,
                    tr.p_W,
                    tr.v_W,
                    tr.q_WB,
                    self.sim.plant.state.w_B,
                    tr.omega_rad_s,
                    tr.wrench_C,
                    tr.in_contact,
                )
            ]
            if meas.ft_S is not None:
                msgs.append(("FT_SAMPLE", C.ft_values(meas.ft_S, t_us)))
            self.ft_ep.send_many(msgs)

    # ------------------------------------------------------------------ stepping
    def on_packet(self, data: bytes) -> bytes | None:
        """One datagram → the reply (None: not a servo packet, counted)."""
        st = self.stats
        try:
            pkt = J.parse_servo(data)
        except J.JsonWireError as exc:
            st.bad_packets += 1
            if st.bad_packets in (1, 10, 100, 1000):
                self.log(f"ignored: {exc} ({st.bad_packets} so far)")
            return None
        st.packets += 1
        if st.packets == 1:
            self.log(f"ArduPilot connected: frame rate {pkt.frame_rate_hz} Hz, {len(pkt.pwm_us)} channels")
        st.frame_rate_hz = pkt.frame_rate_hz
        if pkt.frame_count == self.last_frame:
            st.resends += 1  # ArduPilot lost our answer: the same state again
            return self.reply
        self.last_frame = pkt.frame_count
        pwm = pkt.pwm_us[:6]
        if self.servo_log is not None:
            self.servo_log.add(self.t_s, pkt.frame_count, pwm)
        armed = max(pwm) > PWM_MIN_US
        if armed != st.armed:
            self.log(f"t = {self.t_s:.3f} s: {'armed' if armed else 'disarmed'} (PWM {list(pwm)})")
        st.armed = armed
        if armed and not st.released:
            st.released = True
            self.log(f"t = {self.t_s:.3f} s: released from the stand")
        self.advance(pwm)
        self.reply = self.state_bytes()
        self.record()
        if self.opts.max_steps is not None and self.k >= self.opts.max_steps:
            self.running = False
        return self.reply

    def advance(self, pwm: Any) -> None:
        """One period: physics with ω(PWM) once released; on the stand the plant is re-sampled
        in place while time runs."""
        if self.stats.released:
            self.sim.step(self.omega_of(pwm))
            self.stats.steps += 1
        else:
            self.sim.meas = self.sim.sensors.measure(self.sim.plant)
        self.k += 1

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        self.log(f"listening on udp {self.opts.host}:{self.opts.port} for ArduPilot's servo packets")
        t_last = time.monotonic()
        while self.running:
            try:
                r, _, _ = select.select([self.sock], [], [], 0.05)
            except InterruptedError:
                continue
            now = time.monotonic()
            if not r:
                if self.stats.packets and now - t_last > self.opts.idle_timeout_s:
                    self.log(f"no packet for {self.opts.idle_timeout_s:g} s: ArduPilot is gone")
                    break
                continue
            t_last = now
            data, addr = self.sock.recvfrom(4096)
            reply = self.on_packet(data)
            if reply is None:
                continue
            if self.opts.real_time:
                if self.t_wall0 is None:
                    self.t_wall0 = now - self.t_s
                wait = self.t_wall0 + self.t_s - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            self.sock.sendto(reply, addr)
        self.close()
        return 0

    def close(self) -> None:
        st = self.stats
        self.log(
            f"stopped at t = {self.t_s:.3f} s: {st.packets} servo packets ({st.resends} "
            f"resent by ArduPilot, {st.bad_packets} not servo packets), {st.steps} plant steps"
        )
        self.sock.close()
        if self.truth_log is not None:
            self.log(f"wrote {self.truth_log.write()} ({self.truth_log.n} steps of ground truth)")
        if self.servo_log is not None:
            self.log(f"wrote {self.servo_log.write()} (the motor PWMs of {self.servo_log.n} frames)")
        if self.ft_ep is not None:
            self.ft_ep.close()
        if self.zpub is not None:
            self.zpub.close()
            self.zpub = None


def main(spec: RunSpec, opts: ArduPilotSimOptions) -> int:
    warm_up()
    try:
        node = ArduPilotSim(spec, opts)
    except OSError as exc:
        print(str(exc), file=sys.stderr)
        return 2

    def stop(*_: Any) -> None:
        node.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        with frozen_heap():
            return node.run()
    finally:
        sys.stdout.flush()
