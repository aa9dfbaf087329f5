"""The controller's commands into a real PX4, and its telemetry out of it, over PX4's Zenoh bridge.

PX4 side (docs/facts.md §10; shipped in ``sitl_models/px4/``): ``zenoh/sub.csv`` maps
``rt/fmu/in/offboard_control_mode`` and ``rt/fmu/in/actuator_motors`` into uORB,
``zenoh/pub.csv`` maps ``vehicle_odometry``, ``sensor_combined``, ``vehicle_attitude`` to
``rt/fmu/out/<topic>``, ``zenoh/net.txt`` is ``client;udp/127.0.0.1:7447``. PX4's zenoh-pico
is a *client* that connects once and does not reconnect, so this side opens a peer session that
*listens* on the locator (start it before PX4).

The payloads themselves (encoders, decoders, the motor mapping) are
:mod:`bridge.px4.payloads`; this module holds the sessions, the endpoints and the sample rule.

Commands. Each propeller-speed command ω (rad/s) becomes ``offboard_control_mode`` with
``direct_actuator = true`` and ``actuator_motors`` with ``control[i] = clip(ω_i / ω_max, 0, 1)``
for the six motors and NaN (motor off / unused) for 6..11. This is the airframe's thrust model:
PX4 ``CA_ROTORi_CT = c_f ω_max²`` and thrust = CT u² = c_f ω² with u = ω/ω_max (and the
airframe keeps ``THR_MDL_FAC = 0`` so PX4's output stage passes u unchanged).

Each command also goes out as ``vehicle_thrust_setpoint`` (xyz = (0, 0, −mean u), PX4's
normalised collective thrust with THR_MDL_FAC 0; hover ≈ MPC_THR_HOVER): PX4's land detector
reads "low throttle" from that topic, which nothing in PX4 publishes in direct-actuator offboard,
and without it PX4 declares the flying vehicle landed and disarms it (docs/facts.md §11).

Telemetry (frames via :mod:`bridge.mavlink.codec`: NED→W and FRD→FLU are (x, −y, −z), q_NED_FRD ↔ q_WB
flips the y and z components): ``sensor_combined`` → accel_B (specific force), gyro_B;
``vehicle_odometry`` → p_W (local to PX4's EKF origin; the controller adds its origin), v_W (NED
or body-FRD velocity frame), q_WB, ω_B; ``vehicle_attitude`` → q_WB. PX4's topics are not
synchronous; which values form the sample at t_k is fixed so that a lockstep chain is
deterministic (PX4 publishes, per IMU sample, ``sensor_combined`` then EKF2's attitude then —
every other sample — odometry, and its Zenoh module forwards in pub.csv order):

- ``sensor_combined`` at t_k opens the sample; it completes with ``vehicle_attitude`` of the
  same t_k, or with the attitude EKF2 published at t_k for the sample before (EKF2 one sample
  behind, docs/px4.md "The hang"), carried forward to t_k with the gyro; else after
  :data:`ATTITUDE_WAIT_S` with the newest older attitude;
- the odometry is the newest with ``timestamp_sample`` < t_k (EKF2 published it before
  t_k's sensors existed, so it has arrived; one of t_k itself may or may not have), its
  position and velocity carried forward to t_k with the IMU's acceleration
  (:func:`propagate_odometry`);
- odometry older than :data:`ODOM_MAX_AGE_US` is reported as such (the supervisor's pose
  timeout), not held as fresh.

PX4 publishes no propeller speeds on these topics: the measurement carries the last commanded
speeds (hover speeds before the first command).
"""

from __future__ import annotations

import functools
import math
import os
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.mavlink import codec as C
from bridge.px4 import cdr
from bridge.px4.payloads import (
    AttitudeSample,
    ImuSample,
    OdomSample,
    carry_attitude,
    decode_attitude,
    decode_odometry,
    decode_sensor_combined,
    encode_actuator_motors,
    encode_handover,
    encode_offboard_mode,
    encode_thrust_setpoint,
    encode_vehicle_command,
    motor_controls,
)
from bridge.px4.zenoh_keys import (
    TELEMETRY_SELECTOR,
    KeyDiscovery,
    Px4Keys,
    ZenohKeyError,
    hashes_from_build,
    topic_of_key,
)
from bridge.zenoh.ros2 import RmwAttachment
from bridge.zenoh.rx import Check, SampleGate
from thex_sitl.model.allocation import GRAVITY_M_S2
from thex_sitl.model.so3 import quat_to_rot

DEFAULT_LOCATOR = "udp/127.0.0.1:7447"
KEY_IN = "rt/fmu/in/"  # Zenoh → PX4 (sub.csv), 2025-07 CSVs; v1.17+: bridge.px4.zenoh_keys
KEY_OUT = "rt/fmu/out/"  # PX4 → Zenoh (pub.csv)
SUB_TOPICS = ("offboard_control_mode", "actuator_motors", "vehicle_thrust_setpoint", "vehicle_command")
# Published where PX4 subscribes to them (sub.csv ships them): what PX4's attitude and rate
# controllers start from when a failsafe hands them the vehicle (bridge.px4.cdr)
HANDOVER_TOPICS = ("vehicle_attitude_setpoint", "vehicle_rates_setpoint")
HANDOVER_EVERY = 25  # commands: 10 Hz at PX4's 250 Hz
# Wall time a sample waits for EKF2's attitude of the same time stamp (it follows sensor_combined
# within a millisecond; a lockstep chain waits on the controller anyway, a loaded machine is slow)
ATTITUDE_WAIT_S = 0.05
ODOM_MAX_AGE_US = 25_000  # EKF2's odometry comes every 2-3 IMU samples (~125 Hz)
PUB_TOPICS = ("vehicle_odometry", "sensor_combined", "vehicle_attitude")
CLIENT_CONNECT_TIMEOUT_MS = 10_000  # a client's wait for its router (zenoh's default: none)


# ---------------------------------------------------------------- sessions
def session_config(locator: str = DEFAULT_LOCATOR, role: str = "listen") -> Any:
    """A loopback-style config, no scouting: ``listen`` a peer PX4's zenoh-pico connects to;
    ``connect`` a peer that connects to one; ``client`` a client of a Zenoh router (zenohd or
    ``thex-sitl zenoh-router``), the topology PX4's docs and ROS 2's rmw_zenoh use."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"' if role == "client" else '"peer"')
    cfg.insert_json5("listen/endpoints" if role == "listen" else "connect/endpoints", f'["{locator}"]')
    if role == "client":  # a router started beside us may take seconds to listen (loaded machine):
        cfg.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))  # retried, not refused
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # PX4's zenoh-pico keeps its link alive on PX4's clock, which in a lockstep SITL can run far
    # slower than the wall clock (the chain waits on its slowest party): a generous lease keeps
    # the session from being dropped as dead (seen once: PX4 "Publisher error -100" from then on)
    cfg.insert_json5("transport/link/tx/lease", "60000")
    return cfg


def open_session(locator: str = DEFAULT_LOCATOR, role: str = "listen") -> Any:
    import zenoh

    _zenoh_log()
    return zenoh.open(session_config(locator, role))


@functools.cache
def _zenoh_log() -> None:
    """Zenoh's own log on stderr, errors by default, more with ``RUST_LOG`` (e.g.
    ``RUST_LOG=zenoh_transport=trace`` names every sample its transmission queue drops)."""
    import zenoh

    zenoh.init_log_from_env_or("error")


def _zenoh_remote() -> Any:
    import zenoh

    return zenoh.Locality.REMOTE


def _zenoh_block() -> Any:
    import zenoh

    return zenoh.CongestionControl.BLOCK


class WakePipe:
    """A pipe a receiving thread writes a byte to, so a ``select`` loop wakes on its samples
    instead of sleeping through them (no busy waiting)."""

    def __init__(self) -> None:
        self.rfd, self._wfd = os.pipe()
        os.set_blocking(self.rfd, False)
        os.set_blocking(self._wfd, False)

    def notify(self) -> None:
        try:
            os.write(self._wfd, b"\x01")
        except (BlockingIOError, OSError):
            pass  # full of wake-ups already, or closed at shutdown

    def drain(self) -> None:
        try:
            while os.read(self.rfd, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for fd in (self.rfd, self._wfd):
            try:
                os.close(fd)
            except OSError:
                pass


# ---------------------------------------------------------------- controller-side endpoints
Vec3 = tuple[float, float, float]


def propagate_odometry(odom: OdomSample, t_usec: int, accel_B: Any, q_WB: Any) -> tuple[Vec3, Vec3]:
    """Position and velocity of ``odom`` carried forward to the IMU sample's time ``t_usec``.

    EKF2 publishes odometry every other IMU sample and the sample rule takes the newest older
    than t_k, 4–8 ms old at 250 Hz: at the task's sliding speed a lag of a millimetre, which
    the in-process controller (exact state at t_k) does not have. Constant acceleration over
    the gap, from the IMU's specific force at t_k: a_W = R_WB f_B + g_W."""
    dt = (t_usec - odom.t_usec) * 1e-6
    a_W = quat_to_rot(np.asarray(q_WB, dtype=float)) @ np.asarray(accel_B, dtype=float)
    a_W[2] -= GRAVITY_M_S2
    p, v = np.asarray(odom.p_W), np.asarray(odom.v_W)
    p1, v1 = p + v * dt + 0.5 * a_W * dt * dt, v + a_W * dt
    return (float(p1[0]), float(p1[1]), float(p1[2])), (float(v1[0]), float(v1[1]), float(v1[2]))


class Px4MotorSink:
    """Publishes offboard_control_mode{direct_actuator} + actuator_motors per command, on the
    keys PX4 subscribes to (:class:`bridge.px4.zenoh_keys.KeyDiscovery`: either generation's
    scheme; rmw keys carry rmw_zenoh's attachment, as a ROS 2 node's samples do)."""

    def __init__(
        self,
        session: Any,
        omega_max_rad_s: float,
        keys: KeyDiscovery | Px4Keys | None = None,
        xcdr1: bool = False,
    ) -> None:
        keys = Px4Keys.plain(SUB_TOPICS) if keys is None else keys  # 2025-07's shipped keys
        self.session = session
        self.omega_max = float(omega_max_rad_s)
        self.xcdr1 = xcdr1
        self.discovery = keys if isinstance(keys, KeyDiscovery) else None
        self.keys: Px4Keys | None = keys if isinstance(keys, Px4Keys) else None
        self.pubs: dict[str, Any] = {}
        self.attach: dict[str, RmwAttachment] = {}
        self.sent = 0
        if self.keys is not None:
            self._declare(self.keys)

    def _declare(self, keys: Px4Keys) -> None:
        self.keys = keys
        for topic in (*SUB_TOPICS, *HANDOVER_TOPICS):
            if topic not in keys.inputs:
                continue  # a handover topic PX4 does not subscribe to
            # remote only: PX4 is the audience, and "matching" (unsubscribed) must not count this
            # session's own wildcard subscriber (the key discovery's). Blocking, not dropping:
            # zenoh's default (drop a sample that finds its transmission queue full) left PX4's
            # face of this session dropping every later sample for good on a loaded machine
            # (docs/px4.md "PX4 deaf to our samples"); a blocking sample waits for the queue,
            # which drains at once over UDP.
            self.pubs[topic] = self.session.declare_publisher(
                keys.inputs[topic], allowed_destination=_zenoh_remote(), congestion_control=_zenoh_block()
            )
            if keys.scheme != "plain":
                self.attach[topic] = RmwAttachment(os.urandom(16))

    def ready(self) -> bool:
        """The keys are known (for ``auto``: PX4 has shown its scheme) and declared."""
        if self.keys is None and self.discovery is not None:
            keys = self.discovery.resolve()
            if keys is not None:
                self._declare(keys)
        return self.keys is not None

    def _put(self, topic: str, payload: bytes) -> None:
        if not self.pubs and not self.ready():
            problem = self.discovery.problem(math.inf) if self.discovery is not None else None
            raise ZenohKeyError(
                problem
                or "PX4's Zenoh keys are not known yet: nothing of PX4 "
                "seen on Zenoh (give --px4-keys plain or rmw to choose)"
            )
        att = self.attach.get(topic)
        self.pubs[topic].put(payload, attachment=att.next() if att is not None else None)

    def unsubscribed(self) -> list[str]:
        """Our topics that only PX4 subscribes to and no subscriber has been declared for: PX4's
        zenoh-pico declares its subscriptions once, at connect, and over UDP a lost declaration
        is never repeated, so nothing published there will ever reach PX4."""
        if not self.ready():
            return ["offboard_control_mode", "vehicle_command"]
        return [
            str(self.pubs[t].key_expr)
            for t in ("offboard_control_mode", "vehicle_command")
            if not self.pubs[t].matching_status.matching
        ]

    def send_command(
        self, t_usec: int, command: int, params: Any, source: tuple[int, int], target: tuple[int, int]
    ) -> None:
        """A vehicle_command, ahead of the setpoint of the same sample (one Zenoh session keeps
        the order): PX4 has it in uORB before it answers that sample."""
        self._put(
            "vehicle_command", encode_vehicle_command(t_usec, command, params, source, target, self.xcdr1)
        )

    def send(self, omega_rad_s: Any, t_usec: int, q_WB: Any = None) -> list[float]:
        u = motor_controls(omega_rad_s, self.omega_max)
        self._put("offboard_control_mode", encode_offboard_mode(t_usec, self.xcdr1))  # the offboard signal
        self._put("vehicle_thrust_setpoint", encode_thrust_setpoint(t_usec, u, self.xcdr1))  # land detector's
        # a failsafe's start: the latest is all PX4 reads, so 10 Hz (zenoh-pico over UDP lost
        # its session's samples with two more topics at the full rate: Publisher error -73)
        if q_WB is not None and "vehicle_rates_setpoint" in self.pubs and self.sent % HANDOVER_EVERY == 0:
            att, rates = encode_handover(t_usec, u, q_WB, self.xcdr1)
            self._put("vehicle_attitude_setpoint", att)
            self._put("vehicle_rates_setpoint", rates)
        self._put("actuator_motors", encode_actuator_motors(t_usec, t_usec, u, self.xcdr1))  # last: the
        self.sent += 1  # sync of px4-sim keys on it
        return u

    def close(self) -> None:
        for pub in self.pubs.values():
            pub.undeclare()


class Px4TelemetrySource:
    """Subscribes to PX4's output topics; decoded samples land in ``queue`` as (kind, sample).

    Every payload goes through its topic's :class:`bridge.zenoh.rx.SampleGate` (``gates``,
    :func:`px4_gates`) in zenoh's callback: refused samples are counted by reason and never
    queued; nothing a payload holds can raise out of the callback."""

    def __init__(
        self, session: Any, xcdr1: bool = False, on_key: Callable[[str], None] | None = None
    ) -> None:
        self.queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.wake = WakePipe()  # the control loop's select wakes on each sample
        self.gates = px4_gates(xcdr1, self.queue)
        by_topic = {g.key.rsplit("/", 1)[-1]: g for g in self.gates}
        # One subscriber for all of PX4's topics: its callbacks run in arrival order, which is
        # PX4's publication order (one subscriber per topic would race on zenoh's threads, and
        # the sample rule of Px4Io — odometry older than t_k has arrived — would not hold).
        # Its selector matches both generations' keys (bridge.px4.zenoh_keys).
        self.subs = [
            session.declare_subscriber(TELEMETRY_SELECTOR, self._handler(by_topic, self.wake, on_key))
        ]

    @property
    def errors(self) -> int:
        """Refused payloads, all topics."""
        return sum(sum(g.counters()["rejected"].values()) for g in self.gates)

    @staticmethod
    def _handler(
        by_topic: dict[str, SampleGate], wake: WakePipe, on_key: Callable[[str], None] | None
    ) -> Any:
        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            if on_key is not None:
                on_key(key)  # the key scheme is PX4's from its first sample on
            topic = topic_of_key(key)
            gate = by_topic.get(topic) if topic is not None else None
            if gate is not None:  # PX4 topics we do not decode (pub.csv may list more) pass by
                gate.feed(sample.payload)  # never raises
                wake.notify()

        return on_sample

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.wake.close()


# absolute gates on PX4's samples (docs/facts.md §10 units): far beyond any flight, short of absurd
IMU_LIMIT = 2000.0  # m/s² and rad/s (≈ 200 g, 115 000 °/s)
ODOM_LIMIT = 1e5  # m, m/s, rad/s


def _stamp_us(s: Any) -> int:
    return int(s.t_usec)


def px4_gates(xcdr1: bool = False, out: queue.Queue[tuple[str, Any]] | None = None) -> list[SampleGate]:
    """One gate per PX4 topic: sensor_combined, vehicle_odometry, vehicle_attitude. Payloads
    may be longer than the layout (newer PX4 messages add fields) by up to 256 B."""
    q: queue.Queue[tuple[str, Any]] = out if out is not None else queue.Queue()

    def gate(topic: str, dec: Any, check: Check) -> SampleGate:
        size = cdr.LAYOUTS[topic].size
        return SampleGate(
            KEY_OUT + topic, lambda b: dec(b, xcdr1), check, 4 + size + 256, q, wrap=lambda s: (topic, s)
        )

    return [
        gate(
            "sensor_combined",
            decode_sensor_combined,
            Check(_stamp_us, lambda s: (*s.accel_B, *s.gyro_B), IMU_LIMIT),
        ),
        gate(
            "vehicle_odometry",
            decode_odometry,
            Check(_stamp_us, lambda s: (*s.p_W, *s.v_W, *s.q_WB, *s.w_B), ODOM_LIMIT, lambda s: (s.q_WB,)),
        ),
        gate(
            "vehicle_attitude",
            decode_attitude,
            Check(_stamp_us, lambda s: s.q_WB, 2.0, lambda s: (s.q_WB,)),
        ),
    ]


@dataclass(frozen=True, slots=True)
class Px4Period:
    """One control period from PX4's topics: its ``sensor_combined`` sample, the odometry before
    it carried forward to its time (``(odom_usec, p_W, v_W, q_WB)`` or None), the attitude of its
    time (or the latest before it) and the speeds taken as measured (the last command's)."""

    imu: ImuSample
    pose: tuple[int, Any, Any, Any] | None
    q_att_WB: Any
    omega_rad_s: list[float]

    def q_WB(self) -> Any:
        if self.q_att_WB is not None:
            return self.q_att_WB
        return self.pose[3] if self.pose is not None else None

    def fold_into(self, tel: C.Telemetry) -> None:
        """Write this period into ``tel`` (called by the telemetry's one writer, the link)."""
        imu = self.imu
        tel.imu_usec, tel.accel_B, tel.gyro_B = imu.t_usec, imu.accel_B, imu.gyro_B
        if self.pose is not None:
            tel.odom_usec, tel.p_W, tel.v_W, tel.q_WB = self.pose
        if self.q_att_WB is not None:
            tel.q_WB = self.q_att_WB
        tel.omega_rad_s = list(self.omega_rad_s)
        tel.esc_usec = tel.imu_usec


class Px4Io:
    """What ``controller --commands px4-zenoh`` / ``--telemetry px4-zenoh`` plugs in.

    ``send`` returns True when commands go to PX4 over Zenoh (the MAVLink setpoint is then not
    sent); ``ignores`` drops MAVLink telemetry that PX4's Zenoh topics replace; ``pump`` folds
    queued Zenoh samples into a :class:`bridge.mavlink.codec.Telemetry` and returns True when a new
    ``sensor_combined`` sample completed a period.
    """

    MAVLINK_REPLACED = frozenset({"HIGHRES_IMU", "ODOMETRY", "ESC_STATUS"})

    def __init__(
        self,
        omega_max_rad_s: float,
        omega_hover_rad_s: Any,
        commands: bool,
        telemetry: bool,
        locator: str = DEFAULT_LOCATOR,
        xcdr1: bool = False,
        session: Any = None,
        keys: str = "auto",
        type_hashes: dict[str, str] | None = None,
        domain: int | None = None,
        role: str = "listen",
    ) -> None:
        self.own_session = session is None
        self.session = open_session(locator, role) if session is None else session
        self.discovery = KeyDiscovery(
            self.session, keys, SUB_TOPICS, type_hashes, domain, optional=HANDOVER_TOPICS
        )
        self.sink = (
            Px4MotorSink(self.session, omega_max_rad_s, self.discovery, xcdr1=xcdr1) if commands else None
        )
        self.source = (
            Px4TelemetrySource(self.session, xcdr1=xcdr1, on_key=self.discovery.note_telemetry)
            if telemetry
            else None
        )
        self.omega_last = [float(w) for w in omega_hover_rad_s]
        self.pending: ImuSample | None = None  # sensor_combined waiting for its attitude
        self.t_pending = 0.0
        self.odoms: deque[OdomSample] = deque(maxlen=8)
        self.attitudes: deque[AttitudeSample] = deque(maxlen=8)
        self.superseded = 0
        self.attitude_late = 0
        self.attitude_behind = 0  # completed by EKF2's attitude of the sample before (carried)
        self.imu_stamps: list[int] = []
        self.q_last: Any = None  # the latest attitude PX4 reported (the handover's q_d)
        self._t_key_check = 0.0

    @classmethod
    def for_controller(cls, params: Any, opts: Any) -> Px4Io:
        from thex_sitl.model.wrench import hover_omega2

        hashes = hashes_from_build(opts.px4_type_hashes) if opts.px4_type_hashes else None
        return cls(
            float(params.omega_max_rad_s),
            np.sqrt(hover_omega2(params)),
            opts.commands == "px4-zenoh",
            opts.telemetry == "px4-zenoh",
            opts.px4_locator or DEFAULT_LOCATOR,
            opts.px4_xcdr1,
            keys=opts.px4_keys,
            type_hashes=hashes,
            domain=opts.px4_domain,
            role="client" if opts.px4_zenoh == "router" else "listen",
        )

    def key_problem(self) -> str | None:
        """One line when PX4 is on Zenoh and its keys and ours do not meet (zenoh_keys); looked
        at 5 times a second at most (called from the control loop's waits: asked at 1 kHz, its
        lock beside zenoh's callbacks kept our samples from PX4 in a chain test)."""
        now = time.monotonic()
        if now < self._t_key_check:
            return None
        self._t_key_check = now + 0.2
        return self.discovery.problem(now)

    def send(self, omega_rad_s: Any, t_usec: int) -> bool:
        self.omega_last = [float(w) for w in omega_rad_s]
        if self.sink is None:
            return False
        self.sink.send(omega_rad_s, t_usec, self.q_last)
        return True

    def ignores(self, msg: Any) -> bool:
        return self.source is not None and msg.get_type() in self.MAVLINK_REPLACED

    def wake_fds(self) -> tuple[int, ...]:
        return (self.source.wake.rfd,) if self.source is not None else ()

    def pump(self, tel: C.Telemetry) -> bool:
        """Fold queued samples in; True when the sample at some t_k completed (module doc)."""
        period = self.take()
        if period is None:
            return False
        period.fold_into(tel)
        return True

    def take(self) -> Px4Period | None:
        """The period whose ``sensor_combined`` sample completed, if one did (module doc): the
        controller's link folds it into the telemetry it assembles (``Px4Period.fold_into``)."""
        if self.source is None:
            return None
        self.source.wake.drain()
        while True:
            try:
                kind, s = self.source.queue.get_nowait()
            except queue.Empty:
                break
            if kind == "sensor_combined":
                if len(self.imu_stamps) < 9:
                    self.imu_stamps.append(s.t_usec)  # every sample: PX4's IMU rate
                if self.pending is not None:
                    self.superseded += 1  # real time: a newer IMU sample before this one completed
                self.pending, self.t_pending = s, time.perf_counter()
            elif kind == "vehicle_odometry":
                self.odoms.append(s)
            else:
                self.attitudes.append(s)
        imu = self.pending
        if imu is None:
            return None
        q_att = self._attitude_for(imu)
        if q_att is None and time.perf_counter() - self.t_pending < ATTITUDE_WAIT_S:
            return None
        self.pending = None
        if q_att is None:
            self.attitude_late += 1
            older = next((a for a in reversed(self.attitudes) if a.t_usec < imu.t_usec), None)
            q_att = older.q_WB if older is not None else None
        odom = next((o for o in reversed(self.odoms) if o.t_usec < imu.t_usec), None)
        pose = None
        if odom is not None:
            p_W, v_W = propagate_odometry(
                odom, imu.t_usec, imu.accel_B, q_att if q_att is not None else odom.q_WB
            )
            # held with this sample while recent; an odometry stream that stopped shows its age
            odom_usec = imu.t_usec if imu.t_usec - odom.t_usec <= ODOM_MAX_AGE_US else odom.t_usec
            pose = (odom_usec, p_W, v_W, odom.q_WB)
        period = Px4Period(imu, pose, q_att, list(self.omega_last))
        # the attitude the telemetry holds after this period (a period without one keeps the
        # previous, initially Telemetry's identity)
        q = period.q_WB()
        self.q_last = q if q is not None else (self.q_last if self.q_last is not None else C.Telemetry().q_WB)
        return period  # the FT sample keeps its own time: the controller waits for t_k's

    def _attitude_for(self, imu: ImuSample) -> tuple[float, ...] | None:
        """EKF2's attitude of ``imu``'s time: the one of the same sample, else the one it published
        at that time for the sample before, carried forward with the gyro. In a lockstep chain an
        EKF2 one sample behind (real v1.17 at boot on a loaded machine) publishes the same
        sample's attitude only after the next HIL_SENSOR, which waits for our answer: waiting
        for it cost every sample ATTITUDE_WAIT_S and stalled the chain (docs/px4.md)."""
        exact = next((a for a in reversed(self.attitudes) if a.t_usec == imu.t_usec), None)
        if exact is not None:
            return exact.q_WB
        behind = next(
            (
                a
                for a in reversed(self.attitudes)
                if a.published_usec >= imu.t_usec > a.t_usec >= imu.t_usec - ODOM_MAX_AGE_US
            ),
            None,
        )
        if behind is None:
            return None
        self.attitude_behind += 1
        return carry_attitude(behind, imu)

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()
        if self.source is not None:
            self.source.close()
        self.discovery.close()
        if self.own_session:
            self.session.close()
