"""``thex-sitl plant``: a PX4-class autopilot emulator flying the core's simulated hexarotor.

To anything speaking MAVLink it looks like PX4 (docs/facts.md §6, §9): HEARTBEAT (type 13
HEXAROTOR, autopilot 12 PX4, PX4 custom-mode encoding), telemetry streams whose rates
MAV_CMD_SET_MESSAGE_INTERVAL changes, COMMAND_ACK for every COMMAND_LONG/INT, AUTOPILOT_VERSION
and HOME_POSITION on request, a small parameter set, arm/disarm, offboard entry only with a
setpoint stream, and the offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT).

Clocks. ``lockstep``: while armed in offboard, simulation time advances one control period per
*new* PROPELLER_SPEED_SETPOINT (a resend with the same ``seq`` only repeats the telemetry);
deterministic and as fast as the loop allows (``--real-time``: no faster than the wall clock,
each period's telemetry held until its time; still deterministic). ``realtime``: while armed the
simulation advances with the wall clock at the control rate, holding the last setpoint. In both
clocks the vehicle is frozen while disarmed (it is spawned hovering, as the task defines), and
when armed outside offboard (Hold, Position after a failsafe, Land) an internal PD fallback
controller flies it in real time. Failsafe timing uses the wall clock in both clocks (a dead
controller stops lockstep).
"""

from __future__ import annotations

import math
import select
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.cli_options import (
    events_option,
    peer_arg,
    quiet_option,
    signing_key_option,
    zenoh_config_option,
    zenoh_key_option,
)
from bridge.loop import SimSide
from bridge.mavlink import codec as C
from bridge.mavlink import dialect
from bridge.mavlink.batch import telemetry_batch
from bridge.mavlink.link import Endpoint
from bridge.mavlink.perf import PeriodSplit
from bridge.mavlink.record import EventLog, event_log_for
from bridge.mavlink.signing import load_key
from bridge.plant.fallback import FallbackController
from bridge.plant.px4_conventions import (
    BASE_BITS,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMP_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MODE_HOLD,
    MODE_LAND,
    MODE_NAMES,
    MODE_OFFBOARD,
    MODE_POSITION,
    decode_param,
    default_params,
    encode_param,
    param_allowed,
)
from thex_sitl.cli_fields import Group, option
from thex_sitl.sim.loop import frozen_heap
from thex_sitl.sim.spec import RunSpec
from thex_sitl.warmup import warm_up

STREAM_IDS = {
    105: "HIGHRES_IMU",
    31: "ATTITUDE_QUATERNION",
    30: "ATTITUDE",
    331: "ODOMETRY",
    32: "LOCAL_POSITION_NED",
    291: "ESC_STATUS",
    54001: "FT_SAMPLE",
    54003: "SIM_GROUND_TRUTH",
    242: "HOME_POSITION",
    1: "SYS_STATUS",
    24: "GPS_RAW_INT",
    33: "GLOBAL_POSITION_INT",
    147: "BATTERY_STATUS",
    245: "EXTENDED_SYS_STATE",
    74: "VFR_HUD",
    2: "SYSTEM_TIME",
}
STREAM_NUMS = {v: k for k, v in STREAM_IDS.items()}
# PX4's default rates on its onboard link (docs/facts.md §9), Hz
DEFAULT_RATES_HZ = {
    "HIGHRES_IMU": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE": 50.0,
    "ODOMETRY": 30.0,
    "LOCAL_POSITION_NED": 30.0,
    "ESC_STATUS": 10.0,
    "FT_SAMPLE": 50.0,
    "SIM_GROUND_TRUTH": 0.0,
    "HOME_POSITION": 0.5,
    "SYS_STATUS": 5.0,
    "GPS_RAW_INT": 8.0,
    "GLOBAL_POSITION_INT": 50.0,
    "BATTERY_STATUS": 0.5,
    "EXTENDED_SYS_STATE": 5.0,
    "VFR_HUD": 10.0,
    "SYSTEM_TIME": 1.0,
}
# the streams a ground station waits for, built here (not on the controller's hot path)
STATUS_STREAMS = (
    "SYS_STATUS",
    "GPS_RAW_INT",
    "GLOBAL_POSITION_INT",
    "BATTERY_STATUS",
    "EXTENDED_SYS_STATE",
    "VFR_HUD",
    "SYSTEM_TIME",
)
BURST_ORDER = ("SIM_GROUND_TRUTH", "HOME_POSITION", *C.ALL_STREAMS, *STATUS_STREAMS)
# The local origin's geodetic position: PX4 SITL's default home (Zurich), so that global
# positions and GPS fixes are plausible to a ground station (docs/facts.md §9)
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M = 6_371_000.0
# The battery is not modelled: a full 6S pack at its nominal voltage, reported as such
BATTERY_CELLS, BATTERY_CELL_V = 6, 4.2
IDLE_RATE_CAP_HZ = 1000.0  # disarmed, PX4 streams at the requested rates too (docs/facts.md §9)
OFFBOARD_STREAM_MIN_S = 1.0  # PX4: a setpoint stream for > 1 s before offboard
OFFBOARD_STREAM_GAP_S = 0.5  # and at >= 2 Hz
REFUSAL_TEXTS_PER_S = 10  # STATUSTEXTs about refused inputs, at most (the record has them all)


def px4_round(x: float) -> int | None:
    """PX4's ``lroundf`` of an integer-valued command parameter (half away from zero); None for
    NaN, inf, or beyond int32 (C leaves those undefined: here they are refused)."""
    if not math.isfinite(x) or abs(x) >= 2**31:
        return None
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def px4_uint8(x: float) -> int | None:
    """PX4's ``(uint8_t)`` cast of a mode parameter (truncation); None for NaN, inf or a value
    outside [0, 256) (undefined in C: refused here)."""
    if not math.isfinite(x) or not -1.0 < x < 256.0:
        return None
    return int(x)


# the links of a PX4 SITL: its API link (offboard) and its GCS link, as PX4 opens them
PX4_LINKS = ("udp:127.0.0.1:14580:14540", "udp:127.0.0.1:18570:14550")


@dataclass
class PlantOptions:
    """``thex-sitl plant``: the PX4-like autopilot emulator's links, clock, FT output, records."""

    # None: THEX_LINK (comma-separated) on the command line, else PX4_LINKS (an appending
    # option cannot take a list default: argparse would append to it)
    links: list[str] | None = option(
        "--link",
        action="append",
        default=None,
        group=Group.LINK,
        help="MAVLink link, repeatable: udp:HOST:PORT[:REMOTE_PORT], tcpin:HOST:PORT, "
        "tcp:HOST:PORT, serial:DEVICE[:BAUD] (default PX4's two UDP links " + ", ".join(PX4_LINKS) + ")",
    )
    clock: str = option(
        "--clock", choices=("lockstep", "realtime"), default="lockstep", env="clock", group=Group.TIMING
    )
    real_time: bool = option(  # lockstep, paced: a period's telemetry no earlier than its wall time
        "--real-time",
        action="store_true",
        group=Group.TIMING,
        help="lockstep paced to the wall clock: no faster than real time, still "
        "deterministic (to watch a flight in a GCS, or run beside real time work)",
    )
    ft: str = option(  # netft: an RDT emulator (bridge.ft.rdt_emulator)
        "--ft",
        choices=("mavlink", "zenoh", "both", "netft"),
        default="mavlink",
        env="ft",
        group=Group.FT,
        help="where the FT sensor is published (netft: as an emulated ATI Net F/T, "
        "RDT over UDP, for thex-sitl ft-node)",
    )
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()
    # --ft netft: the emulated sensor's RDT port, HTTP calibration page, faults, calibration
    rdt_port: int = option(
        "--rdt-port", type=int, default=49152, group=Group.FT, help="--ft netft: RDT UDP port"
    )
    rdt_http_port: int | None = option(
        "--rdt-http-port",
        type=int,
        default=None,
        group=Group.FT,
        help="--ft netft: also serve /netftapi2.xml on this TCP port",
    )
    rdt_faults: list[str] = option(
        "--rdt-fault",
        action="append",
        default_factory=list,
        metavar="KIND:T0:T1[:ARG]",
        group=Group.FT,
        help="--ft netft: stall, gap, saturate, status at simulation times "
        "(bridge/ft/rdt_emulator.py), repeatable",
    )
    rdt_counts_per_force: float = option(
        "--rdt-counts-per-force",
        type=float,
        default=1_000_000.0,
        group=Group.FT,
        help="--ft netft: counts per N",
    )
    rdt_counts_per_torque: float = option(
        "--rdt-counts-per-torque",
        type=float,
        default=1_000_000.0,
        group=Group.FT,
        help="--ft netft: counts per N·m",
    )
    exit_after_flight: bool = option(
        "--exit-after-flight",
        action="store_true",
        env="exit_after_flight",
        group=Group.TIMING,
        help="exit when disarmed after having flown",
    )
    tlog: str | None = option(
        "--tlog", default=None, group=Group.OUTPUT, help="record the first link to this .tlog"
    )
    events: str | None = events_option()  # event log (default: next to the tlog)
    signing_key: str | None = signing_key_option()  # key file (bridge.mavlink.signing.load_key)
    peers: list[str] | None = option(  # "SYS:COMP" accepted senders (None: anyone, as PX4)
        "--peer",
        action="append",
        type=peer_arg,
        default=None,
        metavar="SYS:COMP",
        group=Group.LINK,
        help="accept MAVLink only from these ids, repeatable (default: anyone)",
    )
    quiet: bool = quiet_option()
    sysid: int = 1


def parse_peer(text: str) -> tuple[int, int]:
    sysid, _, comp = text.partition(":")
    return int(sysid), int(comp or 0)


class PlantNode:
    def __init__(self, spec: RunSpec, opts: PlantOptions) -> None:
        self.spec = spec
        self.opts = opts
        self.sim = SimSide(spec)
        # PX4's local frame starts where its EKF initialised: the spawn position (docs/facts.md §11)
        self.origin_W = tuple(float(x) for x in self.sim.plant.state.p_W)
        self.d = dialect.load()
        self.dt = self.sim.dt_s
        self.events: EventLog | None = event_log_for(opts.events, opts.tlog)
        key = load_key(opts.signing_key) if opts.signing_key else None
        peers = {parse_peer(x) for x in opts.peers} if opts.peers else None
        reject = self.events.reject if self.events is not None else None  # into the record
        self.eps: list[Endpoint] = [
            Endpoint(u, opts.sysid, 1, signing_key=key, peers=peers, on_reject=reject)
            for u in opts.links or PX4_LINKS
        ]
        if opts.tlog:
            self.eps[0].open_tlog(opts.tlog)
        self.split = PeriodSplit()  # one for the process, shared by its links
        self.split_done = self.split.snapshot()  # up to the start of the latest step
        for ep in self.eps:
            ep.split = self.split
        self.t_counters = 0.0
        self.rejected_setpoints = 0
        self.refusals = 0  # well-formed inputs refused for their values (commands, parameters)
        self.refusal_texts, self.t_refusal_texts, self.refusal_texts_dropped = 0, -math.inf, 0
        p = self.sim.params
        self.params = default_params(float(p.omega_max_rad_s), float(getattr(p, "c_f", 0.0) or 0.0))
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        self.next_due: dict[str, float] = {}
        self.armed = False
        self.frozen_us = 0  # µs of wall time spent disarmed (telemetry clock offset)
        self._frozen_since: float | None = None
        self._frozen_base = 0
        self.mode = MODE_HOLD
        self.failsafe = False
        self.flown = False
        self.omega_hold = np.array(self.sim.plant.state.omega_rad_s, dtype=float)
        self.last_sp_wall = -math.inf
        self.stream_start_wall = -math.inf
        self.last_seq: int | None = None
        self.setpoints = 0
        self.steps = 0
        self.steps_at_arm = 0
        self.fallback = FallbackController(self.sim)
        self.omega_accept_max = 1.5 * float(self.sim.params.omega_max_rad_s)  # rad/s, setpoints
        self.t_next_step = 0.0
        self.t_flight0 = 0.0  # --real-time: wall time of the flight's first step
        self.telemetry_due: float | None = None  # --real-time: the paced telemetry's send time
        self.t_next_hb = 0.0
        self.t_next_idle: dict[str, float] = {}
        self.home = np.array(self.sim.task.initial_position_W, dtype=float)
        self.running = True
        self.zpub: Any = None
        if opts.ft in ("zenoh", "both"):
            from bridge.zenoh import ft as zenoh_ft

            self.zpub = zenoh_ft.FtPublisher(opts.zenoh_config, opts.zenoh_key)
        elif opts.ft == "netft":  # FT goes out as RDT records, one per period (ft-node reads it)
            from bridge.ft.rdt_emulator import plant_server

            self.zpub = plant_server(opts, self.sim.params)

    # ------------------------------------------------------------------ helpers
    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[plant] {text}", flush=True)

    def event(self, ev: str, **fields: Any) -> None:
        if self.events is not None:
            self.events.write(ev, t_sim_s=round(self.sim.meas.t_s, 6), **fields)

    def counters(self) -> dict[str, Any]:
        return {
            "links": [ep.stats.counters() for ep in self.eps],
            "steps": self.steps,
            "setpoints": self.setpoints,
            "rejected_setpoints": self.rejected_setpoints,
            "refusals": self.refusals,
            "refusal_texts_dropped": self.refusal_texts_dropped,
        }

    def t_usec(self) -> int:
        """Telemetry time. ``realtime``: simulation time plus the wall time spent disarmed
        (frozen), so the sensor clock keeps running while the vehicle sits still, as a real
        autopilot's does. ``lockstep``: simulation time only (PX4's lockstep clock is the
        simulator's, and stands still with it)."""
        return C.usec(self.sim.meas.t_s) + self.frozen_us

    def track_frozen_clock(self, now: float) -> None:
        if self.opts.clock != "realtime":
            return
        if not self.armed:
            if self._frozen_since is None:
                self._frozen_since, self._frozen_base = now, self.frozen_us
            self.frozen_us = self._frozen_base + round((now - self._frozen_since) * 1e6)
        else:
            self._frozen_since = None

    def send_all(self, msgs: list[Any], ep: Endpoint | None = None) -> None:
        for e in [ep] if ep is not None else self.eps:
            e.send_many(msgs)

    def statustext(self, severity: int, text: str) -> None:
        self.send_all([self.d.MAVLink_statustext_message(severity, text.encode())])
        self.log(text)

    def heartbeat(self) -> Any:
        base = BASE_BITS.get(self.mode, 1) | (128 if self.armed else 0)
        status = 5 if self.failsafe else (4 if self.armed else 3)
        return self.d.MAVLink_heartbeat_message(13, 12, base, self.mode, status, 3)

    @property
    def sim_running_lockstep(self) -> bool:
        return self.opts.clock == "lockstep" and self.armed and self.mode == MODE_OFFBOARD

    def offboard_signal(self, now: float) -> bool:
        return (
            now - self.last_sp_wall < self.param("COM_OF_LOSS_T")
            and now - self.stream_start_wall >= OFFBOARD_STREAM_MIN_S
        )

    def param(self, name: str) -> float:
        return float(self.params[name][0])

    # ------------------------------------------------------------------ telemetry
    def stream_msgs(self, names: list[str]) -> list[Any]:
        """The messages of ``names`` for :meth:`Endpoint.send_many`: HOME_POSITION (if named),
        then SIM_GROUND_TRUTH and the telemetry in the order of ``names`` as one compiled batch
        (:func:`bridge.mavlink.batch.telemetry_batch`: the same frames as the hot-path values), then the
        STATUS_STREAMS named, as single frames (slow rates: not worth compiling)."""
        t = self.t_usec()
        out: list[Any] = [self.home_msg()] if "HOME_POSITION" in names else []
        truth = None
        if "SIM_GROUND_TRUTH" in names:
            truth = (self.sim.truth(), self.sim.plant.state.w_B)
        out.append(telemetry_batch(self.sim.meas, t, names, self.origin_W, truth))
        out += [self.status_msg(n, t) for n in names if n in STATUS_STREAMS]
        return out

    def geodetic(self) -> tuple[int, int, int, int]:
        """(lat degE7, lon degE7, alt mm AMSL, relative alt mm) of the vehicle: its local NED
        position about the origin, placed at HOME_LAT/LON/ALT (flat earth, fine at metres)."""
        n, e, dn = C.w_to_ned(np.subtract(self.sim.meas.p_W, self.origin_W))
        lat = HOME_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return round(lat * 1e7), round(lon * 1e7), round((HOME_ALT_M - dn) * 1e3), round(-dn * 1e3)

    def status_msg(self, name: str, t_usec: int) -> Any:
        """One of STATUS_STREAMS (what PX4 streams and ground stations wait for) from the
        current sample; the battery is a constant full pack (not modelled)."""
        d = self.d
        m = self.sim.meas
        boot_ms = (t_usec // 1000) & 0xFFFFFFFF
        v_ned = C.w_to_ned(m.v_W)
        qw, qx, qy, qz = C.q_wb_to_ned_frd(m.q_WB)
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        hdg_cdeg = round(math.degrees(yaw) % 360.0 * 100) % 36000
        volt_mv = round(BATTERY_CELLS * BATTERY_CELL_V * 1000)
        if name == "SYS_STATUS":
            # MAV_SYS_STATUS_SENSOR: gyro, accel, mag, baro, GPS, rate control, attitude
            # control, motor outputs, AHRS, battery, pre-arm check: present, enabled, healthy
            sensors = (
                0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x8000 | 0x200000 | 0x2000000 | 0x10000000
            )
            return d.MAVLink_sys_status_message(
                sensors, sensors, sensors, 0, volt_mv, -1, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        if name == "GPS_RAW_INT":
            lat, lon, alt, _ = self.geodetic()
            vel = round(math.hypot(v_ned[0], v_ned[1]) * 100)
            cog = round(math.degrees(math.atan2(v_ned[1], v_ned[0])) % 360.0 * 100) % 36000
            return d.MAVLink_gps_raw_int_message(
                t_usec, 3, lat, lon, alt, 80, 120, vel, cog, 12, alt + 47_000, 500, 800, 200, 0, 0
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt, rel = self.geodetic()
            vx, vy, vz = (max(-32768, min(32767, round(v * 100))) for v in v_ned)
            return d.MAVLink_global_position_int_message(boot_ms, lat, lon, alt, rel, vx, vy, vz, hdg_cdeg)
        if name == "BATTERY_STATUS":
            cells = [round(BATTERY_CELL_V * 1000)] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
            return d.MAVLink_battery_status_message(
                0, 1, 3, 32767, cells, -1, -1, -1, 100, 0, 1, [0, 0, 0, 0], 0, 0
            )
        if name == "EXTENDED_SYS_STATE":  # MAV_LANDED_STATE: on the ground until armed
            return d.MAVLink_extended_sys_state_message(0, 2 if self.armed else 1)
        if name == "VFR_HUD":
            gs = math.hypot(v_ned[0], v_ned[1])
            thr = round(100 * float(np.mean(m.omega_rad_s)) / float(self.sim.params.omega_max_rad_s))
            return d.MAVLink_vfr_hud_message(
                gs,
                gs,
                round(hdg_cdeg / 100) % 360,
                max(0, min(100, thr)),
                HOME_ALT_M - C.w_to_ned(np.subtract(m.p_W, self.origin_W))[2],
                -v_ned[2],
            )
        return d.MAVLink_system_time_message(time.time_ns() // 1000, boot_ms)

    def home_msg(self) -> Any:
        x, y, z = C.w_to_ned(np.subtract(self.home, self.origin_W))  # local, as PX4's
        return self.d.MAVLink_home_position_message(
            round(HOME_LAT_DEG * 1e7),
            round(HOME_LON_DEG * 1e7),
            round(HOME_ALT_M * 1e3),
            x,
            y,
            z,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self.t_usec(),
        )

    def after_step(self) -> None:
        """Send the streams due at the new simulation time; publish FT on Zenoh."""
        t = self.sim.meas.t_s
        due = []
        for n in BURST_ORDER:
            hz = self.rates_hz.get(n, 0.0)
            if hz <= 0.0:
                continue
            nd = self.next_due.get(n, 0.0)
            if t + 1e-9 >= nd:
                due.append(n)
                iv = 1.0 / hz
                nd += iv
                self.next_due[n] = nd if nd > t - iv else t + iv
        if self.zpub is not None and self.sim.meas.ft_S is not None:
            self.zpub.publish(self.t_usec() * 1e-6, self.sim.meas.ft_S)
        if self.opts.ft in ("zenoh", "netft") and "FT_SAMPLE" in due:
            due.remove("FT_SAMPLE")
        if due:
            msgs = self.stream_msgs(due)
            self.split.mark("codec")
            self.send_all(msgs)

    def idle_streams(self, now: float) -> None:
        """Frozen simulation: repeat the current sample at the requested rates (≤ 1/dt)."""
        due = []
        for n in BURST_ORDER:
            hz = min(self.rates_hz.get(n, 0.0), IDLE_RATE_CAP_HZ)
            if hz <= 0.0:
                continue
            nd = self.t_next_idle.get(n, 0.0)
            if now >= nd:
                due.append(n)
                nd += 1.0 / hz  # fixed schedule: wake-up jitter must not lower the rate
                self.t_next_idle[n] = nd if nd > now else now + 1.0 / hz
        if self.opts.ft in ("zenoh", "netft") and "FT_SAMPLE" in due:
            due.remove("FT_SAMPLE")
            if self.zpub is not None and self.sim.meas.ft_S is not None:
                self.zpub.publish(self.t_usec() * 1e-6, self.sim.meas.ft_S)
        if due:
            self.send_all(self.stream_msgs(due))

    # ------------------------------------------------------------------ stepping
    def step(self, omega: Any) -> None:
        if self.steps == self.steps_at_arm:  # the flight's first period: count from here
            self.split.start()
            self.t_flight0 = time.monotonic()
        self.split.mark("other")
        # the periods before this one, complete: what follows the flight's last step (waiting
        # for a controller that is writing its results) is no period's
        self.split_done = self.split.snapshot()
        self.sim.step(np.asarray(omega, dtype=float))
        self.split.mark("compute")
        self.steps += 1
        self.flown = True
        if self.opts.real_time and self.sim_running_lockstep:
            due = self.t_flight0 + (self.steps - self.steps_at_arm) * self.dt
            if time.monotonic() < due:  # the run loop sends it on time (the same values)
                self.telemetry_due = due
                return
        self.after_step()

    # ------------------------------------------------------------------ messages
    def handle(self, msg: Any, ep: Endpoint, now: float) -> None:
        t = msg.get_type()
        if t == "PROPELLER_SPEED_SETPOINT":
            if msg.target_system not in (0, self.opts.sysid):
                return
            seq = msg.seq
            omega_max = self.omega_accept_max
            speeds = msg.omega  # plain floats: NaN fails both comparisons, so it is refused too
            if not all(0.0 <= w <= omega_max for w in speeds):
                # refused before it counts: it is no offboard signal and no sequence number
                self.rejected_setpoints += 1
                self.event(
                    "reject",
                    reason="setpoint_out_of_range",
                    seq=int(seq),
                    src=[msg.get_srcSystem(), msg.get_srcComponent()],
                )
                return  # a finite but absurd setpoint is refused, not clamped
            if now - self.last_sp_wall > OFFBOARD_STREAM_GAP_S:
                self.stream_start_wall = now
            self.last_sp_wall = now
            self.setpoints += 1
            new = seq != self.last_seq
            self.last_seq = seq
            omega = np.array(speeds, dtype=float)
            self.omega_hold = omega
            if self.sim_running_lockstep:
                if new:
                    self.step(omega)
                else:  # a resend: the telemetry may have been lost, repeat it
                    self.send_all(
                        self.stream_msgs([n for n in BURST_ORDER if self.rates_hz.get(n, 0) > 0]), ep
                    )
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self.command(msg, ep, now)
        elif t == "PARAM_REQUEST_LIST":
            names = list(self.params)
            ep.send_many([self.param_value(n, i, len(names)) for i, n in enumerate(names)])
        elif t == "PARAM_REQUEST_READ":
            names = list(self.params)
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            pid = pid.rstrip("\x00")
            if 0 <= msg.param_index < len(names):
                pid = names[msg.param_index]
            if pid in self.params:
                ep.send(self.param_value(pid, names.index(pid), len(names)))
        elif t == "PARAM_SET":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            pid = pid.rstrip("\x00")
            if msg.target_system not in (0, self.opts.sysid):
                return
            if pid in self.params:
                ptype = self.params[pid][1]
                value = decode_param(msg.param_value, ptype)
                names = list(self.params)
                if param_allowed(pid, value):
                    self.params[pid] = (value, ptype)
                else:  # refused: the current value goes back (the GCS sees it did not change)
                    self.refused(
                        msg, "param_out_of_range", f"{pid}: {value!r} out of range", param=pid, value=value
                    )
                    ep.send(self.param_value(pid, names.index(pid), len(names)))
                    return
                self.send_all([self.param_value(pid, names.index(pid), len(names))])
            else:
                self.event(
                    "reject",
                    reason="param_unknown",
                    param=pid[:16],
                    src=[msg.get_srcSystem(), msg.get_srcComponent()],
                )
        elif t == "SET_MODE":  # PX4 turns it into DO_SET_MODE (base mode, main, sub) and acks 176
            if msg.target_system not in (0, self.opts.sysid):
                return
            cm = int(msg.custom_mode)
            self.set_mode_command(
                msg, ep, now, float(msg.base_mode), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF)
            )
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                ep.send(self.d.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def param_value(self, name: str, index: int, count: int) -> Any:
        v, ptype = self.params[name]
        return self.d.MAVLink_param_value_message(name.encode(), encode_param(v, ptype), ptype, count, index)

    def ack(self, msg: Any, ep: Endpoint, result: int, command: int | None = None) -> None:
        ep.send(
            self.d.MAVLink_command_ack_message(
                msg.command if command is None else command,
                result,
                0,
                0,
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
        )

    def refused(self, msg: Any, reason: str, text: str, **fields: Any) -> None:
        """A well-formed input refused for its values: into the record (a ``reject`` event),
        and as a STATUSTEXT (WARNING) at most ``REFUSAL_TEXTS_PER_S`` a second, as PX4's log
        queue drops what a flood would add (the rest are counted, ``refusal_texts_dropped``)."""
        self.refusals += 1
        self.event(
            "reject",
            reason=reason,
            src=[msg.get_srcSystem(), msg.get_srcComponent()],
            msgid=msg.get_msgId(),
            **fields,
        )
        now = time.monotonic()
        if now - self.t_refusal_texts >= 1.0:
            self.t_refusal_texts, self.refusal_texts = now, 0
        if self.refusal_texts < REFUSAL_TEXTS_PER_S:
            self.refusal_texts += 1
            self.statustext(4, text[:50])
        else:
            self.refusal_texts_dropped += 1

    def command(self, msg: Any, ep: Endpoint, now: float) -> None:
        """COMMAND_LONG / COMMAND_INT, answered as PX4 answers them (docs/facts.md §9): every
        parameter is checked for finiteness and range before it is used; a refusal is acked
        (DENIED for a supported command with invalid parameters, UNSUPPORTED where PX4 says so,
        FAILED for an interval request PX4 cannot serve), noted in the record and said in a
        STATUSTEXT; nothing a ground station sends ends the process."""
        if msg.target_system not in (0, self.opts.sysid):
            return
        c = msg.command
        p1, p2 = float(msg.param1), float(msg.param2)
        params = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]

        def refuse(result: int, text: str) -> None:
            self.ack(msg, ep, result)
            self.refused(msg, "command_refused", text, command=int(c), result=result, params=params)

        d = self.d
        if c == 400:  # MAV_CMD_COMPONENT_ARM_DISARM: PX4 rounds param1 (lroundf): 1 arm, 0 disarm
            action = px4_round(p1)
            if action not in (0, 1):
                refuse(MAV_RESULT_UNSUPPORTED, f"Unsupported ARM_DISARM param: {p1:.3f}")
                return
            if action == 1:
                if self.mode == MODE_OFFBOARD and not self.offboard_signal(now):
                    self.ack(msg, ep, MAV_RESULT_DENIED)
                    self.statustext(4, "Arming denied: no offboard signal")
                    return
                if not self.armed:
                    self.event("arm", armed=True)
                    self.armed = True
                    self.steps_at_arm = self.steps
                    self.failsafe = False
                    self.t_next_step = now + self.dt
                    m = self.sim.meas
                    self.fallback.hold_here(m.p_W, m.q_WB)
                self.ack(msg, ep, MAV_RESULT_ACCEPTED)
                self.statustext(6, "Armed by external command")
            else:
                was = self.armed
                self.armed = False
                if was:
                    self.event("arm", armed=False)
                self.ack(msg, ep, MAV_RESULT_ACCEPTED)
                if was:
                    self.statustext(6, "Disarmed by external command")
                    if self.opts.exit_after_flight and self.flown:
                        self.running = False
            self.send_all([self.heartbeat()])
        elif c == 176:  # MAV_CMD_DO_SET_MODE: param1 base mode, param2 main mode, param3 sub mode
            self.set_mode_command(msg, ep, now, p1, p2, float(msg.param3))
        elif c == 511:  # MAV_CMD_SET_MESSAGE_INTERVAL: param1 id, param2 µs (-1 off, 0 default)
            mid = px4_round(p1)
            name = STREAM_IDS.get(mid) if mid is not None else None
            if name is None:  # PX4: FAILED for an id it cannot stream (HEARTBEAT, unknown, NaN)
                refuse(MAV_RESULT_FAILED, f"Message interval: no stream {p1:g}")
                return
            if not math.isfinite(p2) or (p2 < 0 and p2 != -1.0):
                refuse(MAV_RESULT_DENIED, f"Message interval: bad interval {p2:g} us")
                return
            if p2 < 0:
                self.rates_hz[name] = 0.0
            elif p2 == 0:
                self.rates_hz[name] = DEFAULT_RATES_HZ[name]
            else:
                self.rates_hz[name] = min(1e6 / p2, 1.0 / self.dt)  # capped by the sim loop
            self.next_due.pop(name, None)
            self.t_next_idle.pop(name, None)
            self.ack(msg, ep, MAV_RESULT_ACCEPTED)
        elif c == 510:  # MAV_CMD_GET_MESSAGE_INTERVAL
            mid = px4_round(p1)
            name = STREAM_IDS.get(mid) if mid is not None else None
            if mid is None or name is None:
                refuse(MAV_RESULT_FAILED, f"Message interval: no stream {p1:g}")
                return
            hz = self.rates_hz[name]
            self.ack(msg, ep, MAV_RESULT_ACCEPTED)
            ep.send(d.MAVLink_message_interval_message(mid, round(1e6 / hz) if hz > 0 else -1))
        elif c in (512, 520, 410):  # REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME
            mid = px4_round(p1) if c == 512 else (148 if c == 520 else 242)
            if mid == 148:
                self.ack(msg, ep, MAV_RESULT_ACCEPTED)
                ep.send(self.autopilot_version())
            elif mid is not None and (mid in STREAM_IDS or mid == 0):
                self.ack(msg, ep, MAV_RESULT_ACCEPTED)
                ep.send_many([self.heartbeat()] if mid == 0 else self.stream_msgs([STREAM_IDS[mid]]))
            else:
                refuse(MAV_RESULT_FAILED, f"Request message: no message {p1:g}")
        else:
            self.ack(msg, ep, MAV_RESULT_UNSUPPORTED)
            self.event(
                "reject",
                reason="command_unsupported",
                command=int(c),
                src=[msg.get_srcSystem(), msg.get_srcComponent()],
            )

    def set_mode_command(
        self, msg: Any, ep: Endpoint, now: float, base: float, main_f: float, sub_f: float
    ) -> None:
        """DO_SET_MODE (or a SET_MODE message) with the custom-mode bit, PX4's main/sub modes."""
        params = [base, main_f, sub_f]

        def refuse(result: int, text: str) -> None:
            self.ack(msg, ep, result, 176)
            self.refused(msg, "mode_refused", text, command=176, result=result, params=params)

        fields = [px4_uint8(x) for x in params]
        if any(f is None for f in fields):
            refuse(MAV_RESULT_DENIED, f"Set mode: invalid {base:g} {main_f:g} {sub_f:g}")
            return
        b, main, sub = fields
        assert b is not None and main is not None and sub is not None
        if not b & 1:  # no custom mode: PX4's base-mode switching is not emulated
            refuse(MAV_RESULT_UNSUPPORTED, f"Set mode: base mode {b} unsupported")
            return
        mode = {(6, 0): MODE_OFFBOARD, (3, 0): MODE_POSITION, (4, 3): MODE_HOLD, (4, 6): MODE_LAND}.get(
            (main, sub if main == 4 else 0)
        )
        if mode is None:
            refuse(MAV_RESULT_UNSUPPORTED, f"Set mode: mode {main}.{sub} unsupported")
            return
        if mode == MODE_OFFBOARD and self.armed and not self.offboard_signal(now):
            self.ack(msg, ep, MAV_RESULT_TEMP_REJECTED, 176)
            self.statustext(4, "Switching to Offboard is currently not available")
            return
        self.set_mode(mode)
        self.ack(msg, ep, MAV_RESULT_ACCEPTED, 176)

    def autopilot_version(self) -> Any:
        d = self.d
        caps = (
            d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | d.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        )
        ver = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release
        return d.MAVLink_autopilot_version_message(
            caps, ver, ver, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x7E5C, [0] * 18
        )

    def set_mode(self, mode: int) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        m = self.sim.meas
        self.fallback.hold_here(m.p_W, m.q_WB, self.param("MPC_LAND_SPEED") if mode == MODE_LAND else 0.0)
        self.t_next_step = time.monotonic() + self.dt
        self.send_all([self.heartbeat()])
        self.log(f"mode {MODE_NAMES.get(mode, mode)}")
        self.event("mode", mode=MODE_NAMES.get(mode, str(mode)), custom_mode=mode)

    # ------------------------------------------------------------------ main loop
    def check_failsafe(self, now: float) -> None:
        if not (self.armed and self.mode == MODE_OFFBOARD):
            return
        if now - self.last_sp_wall <= self.param("COM_OF_LOSS_T"):
            return
        action = int(self.param("COM_OBL_RC_ACT"))
        self.event(
            "fault",
            fault="offboard_loss",
            state="failsafe",
            since_last_setpoint_s=round(now - self.last_sp_wall, 4),
            action=action,
        )
        self.failsafe = True
        self.statustext(2, "Failsafe activated")
        if action == 7:
            self.armed = False
            self.set_mode(MODE_HOLD)
        elif action == 4:
            self.set_mode(MODE_LAND)
        else:
            self.set_mode(MODE_POSITION)

    def free_run(self, now: float) -> None:
        """Real-time stepping: offboard holds the last setpoint, other modes fly the fallback."""
        if not self.armed:
            return
        if self.opts.clock == "lockstep" and self.mode == MODE_OFFBOARD:
            return
        if now - self.t_next_step > 0.2:  # fell far behind (suspended): resync, don't burst
            self.t_next_step = now
        n = 0
        while now >= self.t_next_step and n < 50:
            if self.mode == MODE_OFFBOARD:
                omega = self.omega_hold
            else:
                omega = self.fallback.omega(self.sim.meas, self.dt)
                if self.mode == MODE_LAND and self.sim.meas.p_W[2] <= 0.05:
                    self.armed = False
                    self.statustext(6, "Landing detected")
                    self.set_mode(MODE_HOLD)
                    return
            self.step(omega)
            self.t_next_step += self.dt
            n += 1

    def run(self) -> int:
        self.log(
            f"task {self.spec.task}, {self.opts.clock} clock, seed {self.spec.seed}, "
            f"noise {self.spec.noise}, links {', '.join(self.opts.links or PX4_LINKS)}"
        )
        for ep in self.eps:
            text = "link " + ep.describe()
            if "NOT loopback" in text:
                print(f"[plant] warning: {text}", file=sys.stderr, flush=True)
            self.log(text)
        self.event(
            "start",
            process="plant",
            links=[ep.describe() for ep in self.eps],
            clock=self.opts.clock,
            peers=self.opts.peers,
            signing=self.opts.signing_key is not None,
        )
        fd_map: dict[int, Endpoint] = {}
        while self.running:
            now = time.monotonic()
            if self.events is not None:
                if now >= self.t_counters:
                    self.events.write("counters", **self.counters())
                    self.t_counters = now + 1.0
                self.events.tick()
            for ep in self.eps:
                if ep.tlog is not None:
                    ep.tlog.tick()
            if now >= self.t_next_hb:
                self.send_all([self.heartbeat()])
                self.t_next_hb = now + 1.0
            if self.telemetry_due is not None and now >= self.telemetry_due:
                self.telemetry_due = None
                self.after_step()
            self.track_frozen_clock(now)
            self.check_failsafe(now)
            self.free_run(now)
            if not self.armed or (
                self.opts.clock == "lockstep" and self.mode == MODE_OFFBOARD and now - self.last_sp_wall > 0.1
            ):
                self.idle_streams(now)
            # wait for input until the next deadline
            deadline = self.t_next_hb
            if self.armed and not self.sim_running_lockstep:
                deadline = min(deadline, self.t_next_step)
            elif not self.armed or now - self.last_sp_wall > 0.1:
                deadline = min(deadline, now + 0.02, *self.t_next_idle.values())
            else:
                deadline = min(deadline, now + 0.05)
            if self.telemetry_due is not None:
                deadline = min(deadline, self.telemetry_due)
            fd_map.clear()
            for ep in self.eps:
                for fd in ep.fds():
                    fd_map[fd] = ep
            timeout = max(0.0, deadline - time.monotonic())
            self.split.mark("other")
            try:
                r, _, _ = select.select(list(fd_map), [], [], timeout)
            except InterruptedError:
                continue
            finally:
                self.split.mark("waiting")
            for fd in r:
                ep = fd_map[fd]
                for msg in ep.read(fd):
                    self.handle(msg, ep, time.monotonic())
        self.close()
        return 0

    def close(self) -> None:
        if self.events is not None and not self.events.f.closed:
            self.events.write("stats", **self.counters())
            self.events.close()
        for ep in self.eps:
            ep.close()
        if self.zpub is not None:
            self.zpub.close()
        self.log(f"stopped after {self.steps} steps, {self.setpoints} setpoints")
        if self.steps > self.steps_at_arm + 1:
            self.log(
                f"plant {self.split.summary(self.steps - self.steps_at_arm - 1, self.split_done)}"
                " (the last flight)"
            )


def main(spec: RunSpec, opts: PlantOptions) -> int:
    warm_up()  # load/compile every kernel before a link opens and a clock runs
    node = PlantNode(spec, opts)

    def stop(*_: Any) -> None:
        node.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        with frozen_heap():  # set-up objects out of the collector's full passes (latency)
            return node.run()
    except KeyboardInterrupt:
        node.close()
        return 0
    finally:
        sys.stdout.flush()
