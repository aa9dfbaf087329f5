"""``thex-sitl px4-sim``: the core plant speaking PX4's simulator protocol (simulator_mavlink).

Protocol (PX4 ``src/modules/simulation/simulator_mavlink``; docs/facts.md §6). This process listens
on TCP 4560 + instance; PX4 connects, sends HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL(115,
5000 µs) (HIL_STATE_QUATERNION every 5 ms). After PX4's first message the simulator streams:

- HIL_SENSOR (107), id 0, every step: accel (m/s², body FRD specific force) and gyro (rad/s,
  FRD) always (``fields_updated`` 0x7 | 0x38); magnetometer (gauss, FRD: a constant field
  B_NED rotated into the body, Bᴮ = R_NED_FRDᵀ B_NED) every ``mag_period`` steps (0x1C0);
  barometer every ``baro_period`` steps (0x1A00 = abs_pressure 0x200 | pressure_alt 0x800 |
  temperature 0x1000): ISA troposphere at h = home_alt + z_W,
  p = 1013.25 (1 − 2.25577e-5 h)^5.25588 hPa, T = 15 − 0.0065 h °C, pressure_alt = h.
- HIL_GPS (113) every ``gps_period`` steps: fix 3, lat/lon (degE7) from the home and a local
  tangent plane (lat = lat₀ + x_N/R, lon = lon₀ + y_E/(R cos lat₀), R = 6378137 m), alt mm AMSL,
  vn/ve/vd and ground speed cm/s, cog cdeg, eph/epv cm, 10 satellites.
- HIL_STATE_QUATERNION (115) as ground truth at the interval PX4 asked for (off until asked):
  q FRD→NED, rates FRD, lat/lon/alt, NED velocity cm/s, body specific force in mG.

Everything comes from the core plant and sensor suite of the run (same noise models and seed
as ``simulate``); frames through :mod:`bridge.mavlink.codec` (W→NED and FLU→FRD are (x, −y, −z)).

Actuators. PX4 answers with HIL_ACTUATOR_CONTROLS (93): controls[0..5] = motor outputs
u ∈ [0, 1], ``mode`` bit 128 armed, ``flags`` bit 0 lockstep. Propeller speed command
ω_i = clip(u_i ω_max, ω_min, ω_max), consistent with the airframe's CA_ROTORi_CT = c_f ω_max²
(thrust = CT u² = c_f ω²). Disarmed, the plant is frozen at its spawn state (there is no ground
model) while time still advances.

Clock. Simulation time = k·dt, k the step count, sent as HIL_SENSOR.time_usec (PX4 sets its
clock from it). Until PX4's first HIL_ACTUATOR_CONTROLS (boot), HIL_SENSOR is sent every
``boot_period_s`` of wall time (plant frozen). Lockstep (flags bit 0): exactly one plant step
(+dt) per HIL_ACTUATOR_CONTROLS, and the next HIL_SENSOR only once PX4 has answered the latest
one (its answer's time_usec, PX4's clock, is not older than that sensor). Without the lockstep
flag the simulation runs on the wall clock holding the last controls.

FT. The wall and the FT sensor stay ours: each FT sample goes out over Zenoh
(``rt/thex/ft/wrench``, :mod:`bridge.zenoh.ft`) and, with ``ft_link``, as FT_SAMPLE (plus
SIM_GROUND_TRUTH) on a separate MAVLink link.
"""

from __future__ import annotations

import dataclasses
import math
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.cli_options import (
    floats_arg,
    ground_option,
    hil_noise_option,
    mocap_arg,
    quiet_option,
    simulator_ft_option,
    spawn_option,
    zenoh_config_option,
    zenoh_key_option,
)
from bridge.loop import SimSide
from bridge.mavlink import codec as C
from bridge.mavlink.link import Endpoint
from bridge.plant.truth_log import TruthLog
from bridge.px4.sensor_models import (
    EARTH_RADIUS_M,
    HilNoise,
    MocapModel,
    geodetic,
    hil_noise_rng,
    isa_pressure_hpa,
    isa_temperature_c,
    mag_body_frd,
    mocap_rng,
    perturb_quaternion,
)
from bridge.px4.sync import ControllerSync, controls_match, quantised_controls
from thex_sitl.cli_fields import Group, option
from thex_sitl.errors import InputError
from thex_sitl.model.params import VehicleParams
from thex_sitl.sim.builders import task_of
from thex_sitl.sim.loop import frozen_heap
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task
from thex_sitl.warmup import warm_up

__all__ = [
    "EARTH_RADIUS_M",
    "HilNoise",
    "Px4SimOptions",
    "Px4Simulator",
    "geodetic",
    "isa_pressure_hpa",
    "isa_temperature_c",
    "mag_body_frd",
]

ACCEL_BITS, GYRO_BITS, MAG_BITS, BARO_BITS = 0x7, 0x38, 0x1C0, 0x1A00
MSG_HIL_STATE_QUATERNION = 115
G0 = 9.80665
LOCKSTEP_FLAG = 1
# Sync: how long PX4's answer may differ from the controller's command before it is flown as it
# is (PX4 ramps its outputs for 0.5 s after arming; its answer to a command comes in < 1 ms).
MATCH_GRACE_S = 0.02
# The chain is stuck when the sync was held this many times in a row with fewer than
# STUCK_PROGRESS_STEPS controller-commanded steps between two holds (a departed controller
# holds once and never re-engages; a dead-locked one re-engages and holds again each time)
STUCK_HOLDS = 5
STUCK_PROGRESS_STEPS = 3
ARMED_FLAG = 128


@dataclass
class Px4SimOptions:
    """``thex-sitl px4-sim``: where PX4 connects, the world it flies in, the sensors it reads,
    the lockstep's pacing and time-outs (the run itself: RunOptions)."""

    host: str = option(
        "--host",
        default="127.0.0.1",
        env="px4_sim_host",
        group=Group.SIMULATOR,
        help="address to listen on (0.0.0.0 for a PX4 on another host)",
    )
    port: int = option(  # + instance
        "--port",
        type=int,
        default=4560,
        env="px4_sim_port",
        group=Group.SIMULATOR,
        help="base TCP port (PX4 connects to 4560 + instance)",
    )
    instance: int = option("--instance", type=int, default=0, env="px4_instance", group=Group.SIMULATOR)
    home: tuple[float, float, float] = option(  # PX4's default home
        "--home",
        type=floats_arg(3),
        default=(47.397742, 8.545594, 488.0),
        group=Group.SIMULATOR,
        help="home lat,lon (deg), alt (m AMSL): the origin of W",
    )
    # The field PX4 itself expects at the default home (its world magnetic model tables, the
    # same in PX4 main of 2025-07 and 2026-03): |B| 0.4824 G, inclination 63.16°, declination
    # 3.41° E. EKF2 turns the measured field into a heading with that declination, so a field
    # of another declination is a heading error of the difference: 2.91° (the value used
    # before) flew PX4 with a true yaw 4–8 mrad off (docs/px4.md)
    mag_ned_gauss: tuple[float, float, float] = option(
        "--mag-ned",
        type=floats_arg(3),
        default=(0.2174, 0.0129, 0.4304),
        group=Group.SIMULATOR,
        help="earth magnetic field N,E,D in gauss (default: PX4's world magnetic model at the "
        "default home; with another --home give PX4's values there, or EKF2's heading is off by "
        "the declination difference)",
    )
    boot_period_s: float | None = option(  # wall period of HIL_SENSOR before lockstep; default dt
        "--boot-period",
        type=float,
        default=None,
        group=Group.TIMING,
        help="wall seconds between HIL_SENSOR before PX4's first actuator message "
        "(default: one simulation period, i.e. real time)",
    )
    ft: str = simulator_ft_option()  # zenoh | none
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()
    ft_link: str | None = option(  # MAVLink link for FT_SAMPLE + SIM_GROUND_TRUTH
        "--ft-link",
        default=None,
        env="ft_link",
        group=Group.FT,
        help="optional MAVLink link for FT_SAMPLE + SIM_GROUND_TRUTH, e.g. "
        "udpout:127.0.0.1:14600 to the controller's --truth-link (the chain's true errors)",
    )
    # the floor under the landing gear, z_W in m (None: no floor); and where the vehicle starts:
    # "task" = the task's start pose, held there (a test stand) until PX4 arms; "ground" =
    # standing on the floor below it, under physics from boot (PX4's own take-off)
    ground_z_m: float | None = ground_option(
        "the floor under the landing gear at z_W = Z m (default 0: the tasks start 1 m above it), or none"
    )
    spawn: str = spawn_option(
        "task (default): at the task's start pose, held there until PX4 arms (a test "
        "stand; the chain arms in offboard at hover); ground: standing on the floor below it, "
        "for PX4's own take-off"
    )
    out: str | None = option(  # directory for truth.csv (bridge.plant.truth_log)
        "--out",
        default=None,
        env="out",
        metavar="DIR",
        group=Group.OUTPUT,
        help="write DIR/truth.csv: the plant's true state, contact wrench and FT sample each "
        "step, on the simulation clock (= PX4's)",
    )
    hil_noise: HilNoise | None = hil_noise_option(  # None: noise-free HIL_SENSOR
        "white noise on what PX4 reads, σ accel m/s², gyro rad/s, mag gauss, baro m "
        "(default px4 = 0.02,0.002,0.002,0.1; PX4 flags repeated values STALE and will not arm)"
    )
    mocap: MocapModel | None = option(  # motion capture as ODOMETRY (EKF2 external vision)
        "--mocap",
        type=mocap_arg,
        default=None,
        env="mocap",
        metavar="off|vicon|HZ,POS,ATT[,DELAY]",
        group=Group.SIMULATOR,
        help="motion capture to PX4 as ODOMETRY (EKF2 external vision): rate Hz, σ position m, "
        "σ attitude rad, delay s (vicon = 100,0.0005,0.002,0); PX4 needs the EKF2 parameters "
        "px4-sim prints (docs/px4.md)",
    )
    sync_locator: str | None = option(  # follow the controller's actuator_motors (bridge.px4.sync)
        "--sync-controller",
        nargs="?",
        const="udp/127.0.0.1:7447",
        default=None,
        env="sync_controller",
        metavar="LOCATOR",
        group=Group.TIMING,
        help="deterministic chain: hold the clock until the controller's actuator_motors for "
        "each sample has gone through PX4 (Zenoh locator of the controller's PX4 peer, "
        "default udp/127.0.0.1:7447)",
    )
    sync_timeout_s: float = option(
        "--sync-timeout",
        type=float,
        default=1.0,
        group=Group.TIMING,
        help="wall seconds without the controller's command before PX4 flies alone",
    )
    # Lockstep: PX4 skipped its answer to a sample (it does above its rate-loop rate): step on
    # with its last outputs after this long instead of waiting forever.
    answer_timeout_s: float = option(
        "--answer-timeout",
        type=float,
        default=0.1,
        group=Group.TIMING,
        help="wall seconds before stepping on when PX4 skips a lockstep answer",
    )
    xcdr1: bool = option(
        "--px4-xcdr1",
        action="store_true",
        group=Group.PX4,
        help="8-byte CDR fields aligned to 8 (later upstream PX4) instead of 4",
    )
    # Lockstep no faster than real time (a GCS, hil-check or a human sees real rates); the
    # chain still waits for whoever is slower
    real_time: bool = option(
        "--real-time",
        action="store_true",
        group=Group.TIMING,
        help="pace the lockstep to the wall clock (never faster than real time)",
    )
    max_steps: int | None = option(
        "--max-steps", type=int, default=None, group=Group.TIMING, help="stop after this many steps"
    )
    exit_on_disconnect: bool = option(
        "--keep-listening",
        inverted=True,
        default=True,
        group=Group.TIMING,
        help="accept a new PX4 connection after a disconnect instead of exiting",
    )
    quiet: bool = quiet_option()
    mag_rate_hz: float = 100.0
    baro_rate_hz: float = 50.0
    gps_rate_hz: float = 10.0
    rate_hz: float | None = None  # simulation (HIL_SENSOR) rate; default: the spec's / task's


@dataclass
class SimStats:
    sensors_sent: int = 0
    actuators_received: int = 0
    steps: int = 0
    boot_sensors: int = 0
    lockstep: bool | None = None
    armed: bool = False
    skipped_answers: int = 0  # lockstep samples PX4 did not answer within answer_timeout_s
    sync_steps: int = 0  # steps taken on the controller's command (ControllerSync)
    outputs_not_command: int = 0  # ... of which PX4's outputs were not the command (ramp, failsafe)
    lagging_answers: int = 0  # ... of which PX4's answer carried the previous command
    behind_steps: int = 0  # ... on the command of the sample before: PX4's sensors a sample behind


class Px4Simulator:
    def __init__(
        self,
        spec: RunSpec,
        opts: Px4SimOptions,
        params: VehicleParams | None = None,
        task: Task | None = None,
    ) -> None:
        self.opts = opts
        task = task or task_of(spec)
        if opts.rate_hz is not None:
            task = dataclasses.replace(task, control_rate_hz=float(opts.rate_hz))
        self.log(
            f"simulation rate {task.control_rate_hz:g} Hz"
            + (
                f", HIL sensor noise σ {opts.hil_noise}"
                if opts.hil_noise
                else ", noise-free HIL_SENSOR (PX4 will flag its sensors STALE)"
            )
        )
        self.sim = SimSide(spec, params, task)
        try:
            self.sim.place(opts.spawn, opts.ground_z_m)
        except ValueError as exc:  # the options' spawn and ground refused (SimSide.place says why)
            raise InputError(str(exc)) from exc
        self.free_when_disarmed = opts.spawn == "ground"
        p = self.sim.params
        self.omega_min, self.omega_max = float(p.omega_min_rad_s), float(p.omega_max_rad_s)
        self.dt = self.sim.dt_s
        self.dt_us = C.usec(self.dt)
        self.k = 0  # simulation time = k dt
        self.ep = Endpoint(f"tcpin:{opts.host}:{opts.port + opts.instance}", 1, 1)
        self.d = self.ep.d
        self.periods = {
            name: max(1, round(1.0 / (hz * self.dt)))
            for name, hz in (
                ("mag", opts.mag_rate_hz),
                ("baro", opts.baro_rate_hz),
                ("gps", opts.gps_rate_hz),
                ("mocap", opts.mocap.rate_hz if opts.mocap else 1.0),
            )
        }
        self.state_period: int | None = None  # HIL_STATE_QUATERNION, steps (set by PX4)
        self.boot_period_s = self.dt if opts.boot_period_s is None else opts.boot_period_s
        self.stats = SimStats()
        self.started = False
        self.last_sent_us = -1
        self.controls: list[float] = [0.0] * 16
        self.running = True
        self.hil_rng = hil_noise_rng(spec.seed) if opts.hil_noise is not None else None
        self.mocap_rng = mocap_rng(spec.seed) if opts.mocap is not None else None
        # true poses (t µs, p NED, q NED←FRD) of the last delay_s: the mocap sends the oldest
        self.mocap_poses: deque[tuple[int, tuple[float, ...], tuple[float, ...]]] = deque(
            maxlen=2 + round(opts.mocap.delay_s / self.dt) if opts.mocap else 1
        )
        if opts.mocap is not None:
            self.log(
                f"motion capture {opts.mocap}: PX4 must fuse it, e.g. with "
                + " ".join(f"PX4_PARAM_{k}={v}" for k, v in opts.mocap.ekf2_params().items())
            )
        self.answer: tuple[list[float], bool] | None = None  # PX4's answer to the latest sample
        self.t_sensor_sent = 0.0  # wall time the latest sample went out
        self.t_disengaged = -math.inf
        self.cmd_prev: tuple[float, ...] | None = None  # the command the last sync step flew
        self.send_due = False  # real-time pacing: the next sample waits for its wall time
        self.sync_steps_at_hold = 0
        self.stuck_holds = 0
        self.stuck = False
        self.t_wall0 = 0.0
        self.sync = (
            ControllerSync(opts.sync_locator, xcdr1=opts.xcdr1, timeout_s=opts.sync_timeout_s)
            if opts.sync_locator
            else None
        )
        self.zpub: Any = None
        if opts.ft == "zenoh":
            from bridge.zenoh import ft as zenoh_ft

            self.zpub = zenoh_ft.FtPublisher(opts.zenoh_config, opts.zenoh_key)
        self.ft_ep = Endpoint(opts.ft_link, 1, 1) if opts.ft_link else None
        self.truth_log = TruthLog(Path(opts.out) / "truth.csv") if opts.out else None

    # ------------------------------------------------------------------ helpers
    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[px4-sim] {text}", flush=True)

    @property
    def t_usec(self) -> int:
        return self.k * self.dt_us

    def omega_of(self, controls: Any) -> np.ndarray:
        """ω = clip(u ω_max, ω_min, ω_max) for motors 0..5 (NaN = off → ω_min)."""
        from bridge.px4.payloads import omega_from_controls

        return omega_from_controls(controls, self.omega_min, self.omega_max)

    # ------------------------------------------------------------------ messages
    def sensor_messages(self) -> list[Any]:
        """HIL_SENSOR (+ HIL_GPS, HIL_STATE_QUATERNION when due) at the current time."""
        meas, k, t = self.sim.meas, self.k, self.t_usec
        st = self.sim.plant.state
        noise, rng = self.opts.hil_noise, self.hil_rng
        a = C.flu_to_frd(meas.accel_B)
        w = C.flu_to_frd(meas.gyro_B)
        if noise is not None and rng is not None:
            a = tuple(a + noise.accel_m_s2 * rng.standard_normal(3))
            w = tuple(w + noise.gyro_rad_s * rng.standard_normal(3))
        q_true = C.q_wb_to_ned_frd(st.q_WB)
        fields = ACCEL_BITS | GYRO_BITS
        mag: tuple[float, ...] = (0.0, 0.0, 0.0)
        if k % self.periods["mag"] == 0:
            fields |= MAG_BITS
            mag = mag_body_frd(q_true, self.opts.mag_ned_gauss)
            if noise is not None and rng is not None:
                mag = tuple(mag + noise.mag_gauss * rng.standard_normal(3))
        p_ned = C.w_to_ned(meas.p_W)
        lat, lon, alt = geodetic(self.opts.home, p_ned)
        press, p_alt, temp = 0.0, 0.0, 0.0
        if k % self.periods["baro"] == 0:
            fields |= BARO_BITS
            h = alt + (noise.baro_alt_m * rng.standard_normal() if noise and rng else 0.0)
            press, p_alt, temp = isa_pressure_hpa(h), h, isa_temperature_c(alt)
        # hot path (bridge/mavlink/hotpath.py): (name, wire-order values), framed without pymavlink
        out: list[Any] = [
            (
                "HIL_SENSOR",
                (
                    t,
                    a[0],
                    a[1],
                    a[2],
                    w[0],
                    w[1],
                    w[2],
                    mag[0],
                    mag[1],
                    mag[2],
                    press,
                    0.0,
                    p_alt,
                    temp,
                    fields,
                    0,
                ),
            )
        ]
        if k % self.periods["gps"] == 0:
            vn, ve, vd = C.w_to_ned(meas.v_W)
            cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000
            out.append(
                (
                    "HIL_GPS",
                    (  # fix 3 (3D), eph/epv 0.30/0.40 m, 10 satellites, id 0
                        t,
                        round(lat * 1e7),
                        round(lon * 1e7),
                        round(alt * 1e3),
                        30,
                        40,
                        round(math.hypot(vn, ve) * 100),
                        round(vn * 100),
                        round(ve * 100),
                        round(vd * 100),
                        cog,
                        3,
                        10,
                        0,
                        0,
                    ),
                )
            )
        if self.state_period is not None and k % self.state_period == 0:
            out.append(self.state_message(t))
        if self.opts.mocap is not None:
            self.mocap_poses.append((t, tuple(C.w_to_ned(st.p_W)), tuple(q_true)))
            if k % self.periods["mocap"] == 0:
                out.append(self.mocap_message(t))  # after HIL_SENSOR: PX4's clock is at t
        return out

    def mocap_message(self, t: int) -> Any:
        """ODOMETRY of the pose ``delay_s`` before ``t`` (the oldest held), with its noise."""
        mocap, rng = self.opts.mocap, self.mocap_rng
        assert mocap is not None and rng is not None
        t_pose = t - round(mocap.delay_s * 1e6)
        _, p, q = next((e for e in reversed(self.mocap_poses) if e[0] <= t_pose), self.mocap_poses[0])
        p_noisy = np.asarray(p) + mocap.pos_m * rng.standard_normal(3)
        q_noisy = perturb_quaternion(q, mocap.att_rad * rng.standard_normal(3))
        cov = [0.0] * 21  # upper triangle of the 6×6 pose covariance, row-major: diagonal at
        for i in (0, 6, 11):  # 0, 6, 11 (x, y, z) and 15, 18, 20 (roll, pitch, yaw)
            cov[i] = mocap.pos_m**2
        for i in (15, 18, 20):
            cov[i] = mocap.att_rad**2
        nan = math.nan  # no velocity or rates from the mocap: unknown
        return (
            "ODOMETRY",
            (
                t,
                *(float(x) for x in p_noisy),
                *(float(x) for x in q_noisy),
                *(nan,) * 6,
                *cov,
                *(nan,) * 21,
                1,
                12,
                0,
                2,
                100,
            ),
        )  # MAV_FRAME_LOCAL_NED, child MAV_FRAME_BODY_FRD,
        # reset counter 0, MAV_ESTIMATOR_TYPE_VISION, quality 100 %

    def state_message(self, t: int) -> Any:
        st = self.sim.plant.state
        q = C.q_wb_to_ned_frd(st.q_WB)
        w = C.flu_to_frd(st.w_B)
        lat, lon, alt = geodetic(self.opts.home, C.w_to_ned(st.p_W))
        v = C.w_to_ned(st.v_W)
        a_W, _ = self.sim.plant.accelerations()
        R = _rot(st.q_WB)
        f_B = C.flu_to_frd(R.T @ (np.asarray(a_W) - np.array([0.0, 0.0, -9.81])))
        i16 = lambda x: max(-32768, min(32767, round(x)))  # noqa: E731
        return (
            "HIL_STATE_QUATERNION",
            (
                t,
                *q,
                w[0],
                w[1],
                w[2],
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1e3),
                i16(v[0] * 100),
                i16(v[1] * 100),
                i16(v[2] * 100),
                0,
                0,
                i16(f_B[0] / G0 * 1000),
                i16(f_B[1] / G0 * 1000),
                i16(f_B[2] / G0 * 1000),
            ),
        )

    def send_sensors(self) -> None:
        self.ep.send_many(self.sensor_messages())
        self.t_sensor_sent = time.monotonic()
        self.last_sent_us = self.t_usec
        self.stats.sensors_sent += 1
        meas = self.sim.meas
        if self.zpub is not None and meas.ft_S is not None:
            self.zpub.publish(self.t_usec * 1e-6, meas.ft_S)
        if self.truth_log is None and self.ft_ep is None:
            return
        tr = self.sim.truth()  # once per step, for the record and the truth link alike
        if self.truth_log is not None:
            self.truth_log.add(self.t_usec * 1e-6, tr, self.sim.plant.state.w_B, self.stats.armed, meas.ft_S)
        if self.ft_ep is not None:
            msgs: list[Any] = [
                C.truth_values(
                    self.t_usec,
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
                msgs.append(("FT_SAMPLE", C.ft_values(meas.ft_S, self.t_usec)))
            self.ft_ep.send_many(msgs)

    # ------------------------------------------------------------------ stepping
    def advance(self, armed: bool, controls: Any) -> None:
        """One period: the plant steps with ω(u) when armed; disarmed it is frozen (re-sampled)
        on its stand, or, spawned on the ground, steps with the rotors at their lowest speed
        (their thrust, 1.5 N in all, is far below the weight: the vehicle rests on the floor)."""
        if armed:
            self.sim.step(self.omega_of(controls))
            self.stats.steps += 1
        elif self.free_when_disarmed:
            self.sim.step(np.full(6, self.omega_min))
            self.stats.steps += 1
        else:
            self.sim.meas = self.sim.sensors.measure(self.sim.plant)
        self.k += 1

    def handle(self, msg: Any) -> None:
        t = msg.get_type()
        if not self.started and t in ("HEARTBEAT", "COMMAND_LONG"):
            self.started = True
            self.log(
                f"PX4 connected (first message {t}); streaming HIL_SENSOR at "
                f"{1.0 / self.dt:.0f} Hz simulation rate"
            )
        if t == "COMMAND_LONG" and int(msg.command) == 511:
            if int(msg.param1) == MSG_HIL_STATE_QUATERNION:
                iv = float(msg.param2)
                self.state_period = None if iv < 0 else max(1, round(iv * 1e-6 / self.dt))
        elif t == "HIL_ACTUATOR_CONTROLS":
            self.on_actuators(msg)

    def on_actuators(self, msg: Any) -> None:
        st = self.stats
        st.actuators_received += 1
        self.controls = list(msg.controls)
        st.armed = bool(int(msg.mode) & ARMED_FLAG)
        lockstep = bool(int(msg.flags) & LOCKSTEP_FLAG)
        if st.lockstep is None:
            st.lockstep = lockstep
            self.log(
                (
                    f"lockstep with PX4 from t = {self.t_usec * 1e-6:.3f} s"
                    + (", paced to real time" if self.opts.real_time else "")
                )
                if lockstep
                else "PX4 without lockstep: wall clock"
            )
            self.t_next = time.monotonic() + self.dt
            self.t_wall0 = time.monotonic() - self.k * self.dt
        if not st.lockstep:
            return  # wall-clock mode: the loop steps with the latest controls
        if int(msg.time_usec) >= self.last_sent_us:  # an answer to our latest sample
            self.answer = (self.controls, st.armed)
        self.try_step()

    def try_step(self) -> None:
        """Lockstep: one plant step and the next sample, once the current sample is answered
        (and, with the controller sync engaged, once the controller's command for it has gone
        through PX4)."""
        if self.answer is None:
            return
        controls, armed = self.answer
        sync = self.sync
        if sync is not None and sync.engaged:
            cmd = sync.command_for(self.last_sent_us, self.dt_us // 2)
            if cmd is None:
                return
            if armed:
                if controls_match(controls, cmd[0]):
                    controls = quantised_controls(cmd[0])  # PX4 passed it on (PWM µs)
                elif self.cmd_prev is not None and controls_match(controls, self.cmd_prev):
                    # PX4's answer lags one sample: its lockstep lets one HIL_ACTUATOR_CONTROLS
                    # out per step, and one it sent before this command arrived took it; PX4
                    # passes the command on next step. Fly it as PX4 outputs it, so that the run
                    # does not depend on which of the two answers came first.
                    controls = quantised_controls(cmd[0])
                    self.stats.lagging_answers += 1
                elif time.monotonic() - cmd[1] < MATCH_GRACE_S:
                    return  # its answer to this command is on the way
                else:  # PX4 chose other outputs for it (its arming ramp, a failsafe): fly those
                    self.stats.outputs_not_command += 1
            self.cmd_prev = cmd[0]
            self.stats.sync_steps += 1
            if sync.processed_at(self.last_sent_us) != self.last_sent_us:
                self.stats.behind_steps += 1  # PX4's sensors a sample behind (sync.py, rule 1)
        self.step_and_send(armed, controls)

    def step_and_send(self, armed: bool, controls: Any) -> None:
        self.answer = None
        self.advance(armed, controls)
        if self.opts.real_time and time.monotonic() < self.wall_due():
            self.send_due = True  # the run loop sends it on time (real-time pacing)
        else:
            self.send_sensors()
        if self.opts.max_steps is not None and self.k >= self.opts.max_steps:
            self.running = False

    def wall_due(self) -> float:
        """Real-time pacing: the wall time the current sample is due (lockstep, not faster)."""
        return self.t_wall0 + self.k * self.dt

    def check_sync(self, now: float) -> None:
        """Engage the controller sync on a fresh command; give up on a silent controller."""
        sync = self.sync
        if sync is None:
            return
        if not sync.engaged:
            if sync.last_arrival() > self.t_disengaged:
                sync.engaged = True
                self.log("controller's commands seen on Zenoh: holding the clock for them")
            return
        if now - self.t_sensor_sent > sync.timeout_s:
            sync.engaged = False
            sync.disengagements += 1
            self.t_disengaged = now
            cmd = sync.command_for(self.last_sent_us, self.dt_us // 2)
            if cmd is None:
                why = "no controller command for it"
            elif self.answer is None:
                why = "PX4 did not answer it"
            else:
                du = max(abs(float(a) - float(b)) for a, b in zip(self.answer[0][:6], cmd[0], strict=True))
                why = (
                    f"PX4's outputs {[round(float(x), 3) for x in self.answer[0][:6]]} are not the "
                    f"command (max |Δu| {du:.3f}, armed {self.answer[1]})"
                )
            self.log(
                f"sample t = {self.t_usec * 1e-6:.3f} s held {sync.timeout_s:g} s: {why}; PX4 lockstep alone"
            )
            # A controller that is there (its commands re-engage the sync) but never answers
            # the sample it is held for: the chain no longer advances. Stop with what each
            # side last did, rather than creep one sample per time-out for ever.
            progress = self.stats.sync_steps - self.sync_steps_at_hold
            self.sync_steps_at_hold = self.stats.sync_steps
            self.stuck_holds = self.stuck_holds + 1 if progress < STUCK_PROGRESS_STEPS else 0
            if self.stuck_holds >= STUCK_HOLDS:
                self.log(
                    f"chain stuck: {self.stuck_holds} holds in a row with fewer than "
                    f"{STUCK_PROGRESS_STEPS} steps between them; the controller's newest "
                    f"command is for t = {(sync.newest_stamp() or 0) * 1e-6:.3f} s, PX4's "
                    f"last answer {'armed' if self.stats.armed else 'disarmed'}, "
                    f"{sync.received} commands received; stopping"
                )
                self.stuck = True
                self.running = False

    def check_answer(self, now: float) -> None:
        """Lockstep: PX4 skipped its answer to the latest sample → step on with its last outputs."""
        if self.stats.lockstep is not True or self.answer is not None:
            return
        since = self.t_sensor_sent
        sync = self.sync
        if sync is not None and sync.engaged:
            cmd = sync.command_for(self.last_sent_us, self.dt_us // 2)
            if cmd is None:
                return  # waiting for the controller, not for PX4 (check_sync bounds it)
            since = max(since, cmd[1])
        if now - since > self.opts.answer_timeout_s:
            st = self.stats
            st.skipped_answers += 1
            if st.skipped_answers in (1, 10, 100, 1000):
                self.log(
                    f"PX4 did not answer sample t = {self.t_usec * 1e-6:.3f} s within "
                    f"{self.opts.answer_timeout_s:g} s ({st.skipped_answers} so far): "
                    "stepping on with its last outputs"
                )
            self.step_and_send(st.armed, self.controls)

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        self.log(
            f"listening on tcp {self.opts.host}:{self.opts.port + self.opts.instance} "
            f"(dt {self.dt * 1e3:g} ms)"
        )
        self.t_next = 0.0
        was_connected = False
        while self.running:
            now = time.monotonic()
            st = self.stats
            if self.started and st.lockstep is None and now >= self.t_next:
                if st.boot_sensors > 0:
                    self.advance(False, self.controls)  # boot: time runs, plant frozen
                self.send_sensors()
                st.boot_sensors += 1
                self.t_next = now + self.boot_period_s
            elif st.lockstep is False and now >= self.t_next:
                self.advance(st.armed, self.controls)
                self.send_sensors()
                self.t_next = max(self.t_next + self.dt, now - 0.2)
            elif st.lockstep:
                if self.send_due and now >= self.wall_due():
                    self.send_due = False
                    self.send_sensors()
                self.check_sync(now)
                self.check_answer(now)
                self.try_step()
            timeout = 0.05 if st.lockstep is not True else 0.005  # lockstep: the timeouts' tick
            if self.send_due:
                timeout = max(0.0, min(timeout, self.wall_due() - time.monotonic()))
            if self.started and st.lockstep is not True:
                timeout = max(0.0, min(timeout, self.t_next - time.monotonic()))
            fds = self.ep.fds()
            sync_fd = self.sync.rfd if self.sync is not None else None
            try:
                r, _, _ = select.select(fds if sync_fd is None else [*fds, sync_fd], [], [], timeout)
            except InterruptedError:
                continue
            for fd in r:
                if fd == sync_fd and self.sync is not None:
                    self.sync.drain_wakeups()
                    self.check_sync(time.monotonic())
                    self.try_step()
                    continue
                for msg in self.ep.read(fd):
                    self.handle(msg)
                    if not self.running:
                        break
            connected = self.ep.connected
            if was_connected and not connected:
                self.log("PX4 disconnected")
                if self.opts.exit_on_disconnect:
                    break
                self.started = False
                self.stats.lockstep = None
            was_connected = connected
        self.close()
        return 4 if self.stuck else 0

    def close(self) -> None:
        st = self.stats
        self.log(
            f"stopped at t = {self.t_usec * 1e-6:.3f} s: {st.sensors_sent} HIL_SENSOR, "
            f"{st.actuators_received} HIL_ACTUATOR_CONTROLS, {st.steps} plant steps, "
            f"{st.skipped_answers} samples PX4 did not answer"
            + (
                f", {st.sync_steps} steps on the controller's command ({st.lagging_answers} with "
                f"PX4's answer a step late, {st.outputs_not_command} with PX4's outputs other than "
                f"the command, {st.behind_steps} on the command of the sample before: PX4's sensors a "
                f"sample behind), {self.sync.disengagements} controller time-outs"
                if self.sync is not None
                else ""
            )
        )
        self.ep.close()
        if self.truth_log is not None:
            self.log(f"wrote {self.truth_log.write()} ({self.truth_log.n} steps of ground truth)")
        if self.sync is not None:
            self.sync.close()
        if self.ft_ep is not None:
            self.ft_ep.close()
        if self.zpub is not None:
            self.zpub.close()
            self.zpub = None


def _rot(q: Any) -> np.ndarray:
    from thex_sitl.model.so3 import quat_to_rot

    return quat_to_rot(np.asarray(q, dtype=float))


def main(spec: RunSpec, opts: Px4SimOptions) -> int:
    warm_up()  # load/compile every kernel before a link opens and a clock runs
    node = Px4Simulator(spec, opts)

    def stop(*_: Any) -> None:
        node.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        with frozen_heap():  # set-up objects out of the collector's full passes (latency)
            return node.run()
    finally:
        sys.stdout.flush()
