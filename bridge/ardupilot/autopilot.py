"""ArduPilot (ArduCopter) as the controller process's autopilot
(:class:`bridge.autopilot.Autopilot`).

The command path is docs/ardupilot.md's contract with the Lua script on ArduPilot
(``sitl_models/ardupilot/scripts/thex_offboard.lua``): one ``SET_ACTUATOR_CONTROL_TARGET`` (139)
per period, group 0, ``controls[i]`` = u_i = (ω_i − ω_min)/(ω_max − ω_min) ∈ [0, 1] of rotor i
(NaN and below 0 → 0, above 1 → 1), ``time_usec`` the ArduPilot time of the measurement it
answers; the script writes the motors only while ArduPilot is armed in its custom mode 30
("THEX Offboard"), and on 500 ms of ArduPilot's clock without a command switches to BRAKE
(17). Here: identified by HEARTBEAT (MAV_AUTOPILOT_ARDUPILOTMEGA), mode 30 asked for with
``MAV_CMD_DO_SET_MODE(1, 30)`` and armed with ``MAV_CMD_COMPONENT_ARM_DISARM`` (retried while
its pre-arm checks fail, as an EKF settles), the flight over when it leaves mode 30 (its
failsafe, a pilot, a GCS) or disarms, and the safe stop BRAKE (hold position) then disarm (in
the air ArduPilot refuses: it stays in BRAKE, which is the safe state).

Telemetry: ArduPilot has no ODOMETRY output; a period is its HIGHRES_IMU sample (``time_usec``,
ArduPilot's boot-time µs: in lockstep the physics frame's time, which ``ardupilot-sim``'s truth
carries too) with the LOCAL_POSITION_NED and ATTITUDE_QUATERNION of that time
(``time_boot_ms``: the same millisecond), all asked for with ``SET_MESSAGE_INTERVAL``
(ArduPilot's SRn_* stream-group parameters are left alone: a PARAM_SET is stored on the
vehicle, and ``hil-check`` promises to change nothing). ArduPilot sends them from its main loop
(``SCHED_LOOP_RATE``, 400 Hz) in whole milliseconds (GCS_Common.cpp ``set_message_interval``):
an interval below 0.8 of its loop period rounded up (3 ms at 400 Hz) is DENIED ("Requested rate
... too fast. Increase SCHED_LOOP_RATE"), and one that is not a whole number of loop periods
comes irregularly (measured at 400 Hz: 3 ms asked gives 2/3/5 ms steps, 4 ms 2–6 ms; 5 ms a
steady 200 Hz). So the control period asked for is rounded up to the shortest interval that is
both whole ms and whole loop periods (5 ms at 400 Hz), and the control rate follows it.
LOCAL_POSITION_NED only comes once its EKF has a position (EKF3 fusing GPS: about 20–40 s
after boot), so the first complete sample is waited for :data:`FIRST_SAMPLE_S`. The propeller
speeds it does not report (no ESC telemetry in SITL) are the last command's.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bridge.autopilot import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    ControllerError,
    Link,
    MavlinkOnly,
    arming_start_us,
    result_name,
)
from bridge.mavlink import codec as C
from thex_sitl.types import Command, Measurement

MODE_THEX = 30  # the Lua script's custom mode "THEX Offboard" (docs/ardupilot.md)
MODE_BRAKE = 17
MODE_NAMES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
    28: "TURTLE",
    MODE_THEX: "THEX Offboard",
}
STREAMS = {"HIGHRES_IMU": 105, "LOCAL_POSITION_NED": 32, "ATTITUDE_QUATERNION": 31}
# the parameters that say which vehicle ArduPilot flies (docs/ardupilot.md), and their tolerance
VEHICLE_PARAMS = (
    "FRAME_CLASS",
    "MOT_PWM_MIN",
    "MOT_PWM_MAX",
    "MOT_THST_EXPO",
    *(f"SERVO{i}_FUNCTION" for i in range(1, 7)),
)
VEHICLE_PARAM_TOL = {"MOT_THST_EXPO": 0.002}  # written with 3 decimals
LOOP_RATE_HZ = 400  # ArduCopter's SCHED_LOOP_RATE default (thex.parm leaves it)
FIRST_SAMPLE_S = 120.0  # wall s for the first complete sample: LOCAL_POSITION_NED needs the EKF
POSE_WAIT_S = 0.05  # an IMU sample waits this long (wall) for its millisecond's pose
POSE_MAX_AGE_US = 25_000  # a pose older than this behind the IMU sample is stale
ARM_ATTEMPTS = 30  # mode-and-arming sequences tried (pre-arm fails until the EKF has aligned)
ARM_RETRY_US = 2_000_000  # ArduPilot time between their starts
COMMAND_RESEND_S = 3.0  # a command unanswered this long (wall) is sent again
_ARMING_COMMANDS = (
    (MAV_CMD_DO_SET_MODE, "mode 30 (THEX Offboard)"),
    (MAV_CMD_COMPONENT_ARM_DISARM, "arming"),
)


def _arming_schedule(t_mode_us: int) -> tuple[list[tuple[int, int, tuple[float, ...]]], int]:
    """Mode 30 at t_mode, arming 0.1 s later, the flight's first sample 0.2 s later."""
    return (
        [
            (t_mode_us, MAV_CMD_DO_SET_MODE, (1.0, float(MODE_THEX))),
            (t_mode_us + 100_000, MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)),
        ],
        t_mode_us + 200_000,
    )


def stream_interval_us(interval_us: int, loop_hz: int = LOOP_RATE_HZ) -> int:
    """The shortest interval ArduPilot streams steadily that is not shorter than
    ``interval_us``: whole ms (it keeps ms) and whole periods of its ``loop_hz`` main loop (it
    sends from that loop), so a multiple of their least common multiple (5 ms at 400 Hz)."""
    period_us = round(1e6 / loop_hz)
    step = period_us * 1000 // math.gcd(period_us, 1000)
    return max(1, -(-int(interval_us) // step)) * step


def streamable_interval_us(
    read_params: Callable[..., dict[str, tuple[float, int]]], interval_us: int
) -> tuple[int, int]:
    """(the interval to ask ArduPilot for instead of ``interval_us``, its loop rate in Hz): its
    ``SCHED_LOOP_RATE`` read with ``read_params(names, timeout_s=, retries=)`` (a link's
    PARAM_REQUEST_READ; :data:`LOOP_RATE_HZ` when unanswered), then :func:`stream_interval_us`.
    The controller and ``hil-check`` both ask this way."""
    got = read_params(["SCHED_LOOP_RATE"], timeout_s=0.3, retries=1)
    loop_hz = int(got["SCHED_LOOP_RATE"][0]) if got.get("SCHED_LOOP_RATE") else LOOP_RATE_HZ
    return stream_interval_us(interval_us, loop_hz), loop_hz


def motor_outputs(omega_rad_s: Any, omega_min_rad_s: float, omega_max_rad_s: float) -> list[float]:
    """The contract's u_i = (ω_i − ω_min)/(ω_max − ω_min), NaN and below 0 → 0, above 1 → 1,
    padded with zeros to the message's 8 controls."""
    span = omega_max_rad_s - omega_min_rad_s
    u = []
    for w in omega_rad_s:
        x = (float(w) - omega_min_rad_s) / span
        u.append(0.0 if math.isnan(x) or x < 0.0 else min(x, 1.0))
    return (u + [0.0] * 8)[:8]


@dataclass(frozen=True, slots=True)
class ArduPilotPeriod:
    """One control period from ArduPilot's streams (module doc); ``pose`` is
    ``(t_usec, p_NED, v_NED)`` of its LOCAL_POSITION_NED, ``att`` ``(t_usec, q_NED_FRD)``."""

    t_usec: int
    accel_FRD: tuple[float, float, float]
    gyro_FRD: tuple[float, float, float]
    pose: tuple[int, Any, Any] | None
    att: tuple[int, Any] | None
    omega_rad_s: list[float]

    def fold_into(self, tel: C.Telemetry) -> None:
        """Write this period into ``tel`` (called by the telemetry's one writer, the link)."""
        tel.imu_usec = self.t_usec
        tel.accel_B, tel.gyro_B = C.frd_to_flu(self.accel_FRD), C.frd_to_flu(self.gyro_FRD)
        if self.pose is not None:
            t_pose, p, v = self.pose
            # a pose of the IMU sample's millisecond is this sample's; an older one shows its age
            tel.odom_usec = self.t_usec if self.t_usec - t_pose < POSE_MAX_AGE_US else t_pose
            tel.p_W, tel.v_W = C.ned_to_w(p), C.ned_to_w(v)
        if self.att is not None:
            tel.q_WB = C.q_ned_frd_to_wb(self.att[1])
        tel.omega_rad_s = list(self.omega_rad_s)
        tel.esc_usec = tel.imu_usec


class ArduPilotAutopilot(MavlinkOnly):
    """ArduCopter with the THEX Lua script (module doc). ``omega_min_rad_s``/``omega_max_rad_s``
    are the vehicle's, the contract's span of a motor output."""

    name = "ArduPilot"
    external_mode = "THEX Offboard (mode 30)"
    hold_stream_s = 0.0  # no setpoint stream is asked for before the mode (PX4 wants 1 s)
    # every IMU sample answered from the first (hold setpoints, dropped by the script outside
    # mode 30): a lockstep ArduPilot chain then advances only as we answer, from its start
    answers_every_sample = True
    odom_max_age_us = POSE_MAX_AGE_US
    first_sample_s = FIRST_SAMPLE_S
    sample_parts = "HIGHRES_IMU + LOCAL_POSITION_NED + ATTITUDE_QUATERNION"

    def __init__(self, omega_min_rad_s: float, omega_max_rad_s: float, omega_hover_rad_s: Any = None) -> None:
        self.omega_min, self.omega_max = float(omega_min_rad_s), float(omega_max_rad_s)
        # the speeds taken as measured until a command is sent: hover (as PX4's Zenoh path)
        self.omega_last: list[float] = (
            [float(w) for w in omega_hover_rad_s] if omega_hover_rad_s is not None else [self.omega_min] * 6
        )
        self.pending: tuple[int, Any, Any, float] | None = None  # HIGHRES_IMU waiting for pose
        self.poses: deque[tuple[int, Any, Any]] = deque(maxlen=8)
        self.atts: deque[tuple[int, Any]] = deque(maxlen=8)
        self.stamps: list[int] = []
        self.pose_late = 0  # periods taken without their millisecond's pose
        self.commands_taken: float | None = None  # the script's THX_CMDS count

    @staticmethod
    def accepts(hb: Any) -> bool:
        return int(hb.autopilot) == MAV_AUTOPILOT_ARDUPILOTMEGA

    def mode_name(self, custom_mode: int) -> str:
        return MODE_NAMES.get(int(custom_mode), f"mode {custom_mode}")

    def in_external_mode(self, hb: Any) -> bool:
        return int(hb.custom_mode) == MODE_THEX

    def left_external_text(self, hb: Any) -> str:
        return f"autopilot left THEX Offboard (mode {hb.custom_mode}, {self.mode_name(int(hb.custom_mode))})"

    def streams(self, names: list[str]) -> list[str]:
        return []  # ours (ODOMETRY, ESC_STATUS, FT_SAMPLE) it has not: configure_streams asks

    def configure_streams(self, link: Link, interval_us: int) -> None:
        asked, loop_hz = streamable_interval_us(link.read_params, interval_us)
        if asked != interval_us:
            link.log(
                f"ArduPilot streams in whole ms of its {loop_hz} Hz loop: HIGHRES_IMU, "
                f"LOCAL_POSITION_NED, ATTITUDE_QUATERNION asked every {asked * 1e-3:g} ms "
                f"({1e6 / asked:g} Hz; the control period is {interval_us * 1e-3:g} ms)"
            )
        for name, msg_id in STREAMS.items():
            r = link.command(511, msg_id, asked)
            if r != 0:
                link.log(
                    f"warning: rate request for {name} answered {result_name(r)}"
                    + (f" ({link.texts[-1]!r})" if link.texts else "")
                )
        self.stamps.clear()  # the rate to follow is the requested streams'

    # ------------------------------------------------------------------ telemetry
    def ignores(self, msg: Any) -> bool:
        """ArduPilot's period messages are assembled here (:meth:`take`), not by the codec."""
        t = msg.get_type()
        if t == "HIGHRES_IMU":
            if len(self.stamps) < 9:
                self.stamps.append(int(msg.time_usec))
            self.pending = (
                int(msg.time_usec),
                (msg.xacc, msg.yacc, msg.zacc),
                (msg.xgyro, msg.ygyro, msg.zgyro),
                time.perf_counter(),
            )
            return True
        if t == "LOCAL_POSITION_NED":
            self.poses.append((int(msg.time_boot_ms) * 1000, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)))
            return True
        if t == "ATTITUDE_QUATERNION":
            self.atts.append((int(msg.time_boot_ms) * 1000, (msg.q1, msg.q2, msg.q3, msg.q4)))
            return True
        if t == "NAMED_VALUE_FLOAT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
            if name.rstrip("\x00") == "THX_CMDS":
                self.commands_taken = float(msg.value)
            return True
        return False

    def busy(self) -> bool:
        return self.pending is not None

    def take(self) -> ArduPilotPeriod | None:
        imu = self.pending
        if imu is None:
            return None
        t_us, acc, gyr, t_arrival = imu
        ms = t_us - t_us % 1000  # its millisecond, the stamp of its pose and attitude

        def of_time(samples: deque[Any]) -> Any:
            return next((s for s in reversed(samples) if s[0] == ms), None)

        pose, att = of_time(self.poses), of_time(self.atts)
        if (pose is None or att is None) and time.perf_counter() - t_arrival < POSE_WAIT_S:
            return None
        self.pending = None
        if pose is None or att is None:
            self.pose_late += 1
            pose = pose or next((s for s in reversed(self.poses) if s[0] <= t_us), None)
            att = att or next((s for s in reversed(self.atts) if s[0] <= t_us), None)
        return ArduPilotPeriod(t_us, acc, gyr, pose, att, list(self.omega_last))

    def imu_stamps(self) -> list[int] | None:
        return self.stamps

    def summary(self) -> list[str]:
        taken = "" if self.commands_taken is None else f"; the script took {self.commands_taken:.0f} commands"
        return [
            f"  ArduPilot telemetry: {self.pose_late} IMU samples without their "
            f"millisecond's pose (waited {1e3 * POSE_WAIT_S:g} ms){taken}"
        ]

    # ------------------------------------------------------------------ setpoints
    def send(
        self, link: Link, cmd: Command | None, omega: Any, seq: int, t_usec: int, also: tuple[Any, ...]
    ) -> None:
        self.omega_last = [float(w) for w in omega]
        u = motor_outputs(omega, self.omega_min, self.omega_max)
        msg = link.d.MAVLink_set_actuator_control_target_message(t_usec, 0, *link.target, u)
        link.send_mavlink([msg, *also])

    # ------------------------------------------------------------------ arming
    def arm(self, link: Link, hold: Any, stream_hold: Callable[[], None], meas: Measurement) -> Measurement:
        """Mode 30, then arming 0.1 s later, then the flight from 0.2 s later, each at a fixed
        sample of ArduPilot's clock and sent before that sample's hold setpoint: a lockstep
        chain then takes them at the same simulated time in every run. With ``--arm-at`` the
        schedule starts at that time of ArduPilot's clock, else at the current sample. A refusal
        (mode 30 before the script registered it, arming before the pre-arm checks pass) starts
        the sequence again ``ARM_RETRY_US`` later, ``ARM_ATTEMPTS`` times at most."""
        t_mode = arming_start_us(link, "ArduPilot's clock")
        link.log(
            f"mode 30 at t = {t_mode * 1e-6:.3f} s of ArduPilot's clock, arming 0.1 s and "
            "the flight 0.2 s later (in step with its samples)"
        )
        sched, t_fly = _arming_schedule(t_mode)
        acks = link.acks
        attempts, answered = 1, -1
        sent: dict[int, tuple[float, tuple[float, ...]]] = {}  # command → (wall time, params)
        t_progress = time.monotonic()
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
                    said = [x for x in link.texts if "PreArm" in x or "rm" in x or "ode" in x]
                    if attempts >= ARM_ATTEMPTS:
                        raise ControllerError(
                            f"{what} refused ({result_name(result)}) {attempts} "
                            f"times: {(said or link.texts)[-1:]}"
                        )
                    sched, t_fly = _arming_schedule(t_mode + attempts * ARM_RETRY_US)
                    attempts += 1
                    link.log(
                        f"{what} refused ({result_name(result)}): {said[-1:]}; again at "
                        f"t = {sched[0][0] * 1e-6:.3f} s (attempt {attempts} of "
                        f"{ARM_ATTEMPTS})"
                    )
                    for cmd, _ in _ARMING_COMMANDS:
                        acks.pop(cmd, None)
                    sent.clear()
                if not sched and t >= t_fly:
                    if acks.get(MAV_CMD_DO_SET_MODE) == 0 and acks.get(MAV_CMD_COMPONENT_ARM_DISARM) == 0:
                        break  # this sample is the flight's first
                    link.log_once(
                        "acks late",
                        "ArduPilot's COMMAND_ACK came after the flight's "
                        "start sample: this run's start is not reproducible",
                    )
                if sched and t >= sched[0][0]:
                    _, cmd, params = sched.pop(0)
                    acks.pop(cmd, None)
                    link.send_command_long(cmd, params)
                    sent[cmd] = (time.monotonic(), params)
                link.send_setpoint(None, hold, 0, t)  # after the command: it lands at this sample
                answered = t
            now = time.monotonic()
            for cmd, (t_sent, params) in sent.items():
                if cmd not in acks and now - t_sent > COMMAND_RESEND_S:  # lost on the link
                    link.log_once(
                        f"resend {cmd}",
                        f"no COMMAND_ACK for command {cmd}: sent again "
                        "(this run's start is not reproducible)",
                    )
                    link.send_command_long(cmd, params)
                    sent[cmd] = (now, params)
            if now - t_progress > 10.0:
                raise ControllerError(
                    "ArduPilot's telemetry stopped for 10 s before arming "
                    f"(acks {acks}, last messages {link.texts[-2:]})"
                )
            link.pump(0.001)
        link.armed = True
        return link.take_sample()

    # ------------------------------------------------------------------ stop
    def safe_stop(self, link: Link, hover: Any, t_usec: int) -> str:
        """Hover setpoints, BRAKE (ArduPilot's controllers hold position), disarm (refused in
        the air: BRAKE is then the state it stays in)."""
        for _ in range(3):
            link.send_setpoint(None, hover, 0, t_usec)
        n_texts = len(link.texts)
        brake = link.command(MAV_CMD_DO_SET_MODE, 1, MODE_BRAKE, retries=4, timeout_s=0.5)
        disarm = link.command(MAV_CMD_COMPONENT_ARM_DISARM, 0, retries=4, timeout_s=0.5)
        link.armed = disarm != 0
        link.next_heartbeat(1.5)
        said = [t for t in link.texts[n_texts:] if "isarm" in t or "BRAKE" in t.upper()]
        return f"stop: hover setpoints sent; BRAKE {result_name(brake)}, disarm {result_name(disarm)}" + (
            f" ({said[-1]!r})" if said else ""
        )

    def check_vehicle(self, link: Link, p: Any, label: str) -> tuple[bool | None, str]:
        """(same vehicle?, one line) from ArduPilot's frame and motor parameters against those
        ``bridge/ardupilot/params.py`` generates for vehicle ``p`` (the 6DoF mixer itself lives
        in the frame script, which MAVLink does not show). One short round: a lockstep chain
        runs on while we ask."""
        from bridge.ardupilot.params import parameters

        want = {n: float(v) for n, v, _ in parameters(p) if n in VEHICLE_PARAMS}
        got = link.read_params(list(want), timeout_s=0.3, retries=1)
        if not got:
            return None, "vehicle not checked: ArduPilot did not answer " + ", ".join(want)
        diffs = [
            f"{n} {v:g} (ours {want[n]:g})"
            for n, (v, _) in got.items()
            if abs(v - want[n]) > VEHICLE_PARAM_TOL.get(n, 0.0) + 1e-6
        ]
        if diffs:
            more = f" and {len(diffs) - 2} more" if len(diffs) > 2 else ""
            return False, (
                f"the autopilot's vehicle is not {label}: {'; '.join(diffs[:2])}{more} "
                "(ArduPilot's frame and motor parameters, bridge/ardupilot/params.py)"
            )
        missing = [n for n in want if n not in got]
        tail = f" ({len(missing)} of them unanswered)" if missing else ""
        return True, (
            f"vehicle: ArduPilot's frame and motor parameters are {label}'s{tail} "
            "(its 6DoF mixer is the frame script's)"
        )

    def explains(self, text: str) -> bool:
        return text.startswith("thex: commands lost")  # the script's failsafe, after its mode

    def state_hint(self, armed: bool, mode: str) -> str:
        return (
            ": it holds position; land it from the ground station (LAND) or let it land"
            if armed and mode == "BRAKE"
            else ""
        )
