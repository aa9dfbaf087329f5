"""A stand-in PX4 for CI: what a real PX4 SITL (main of 2025-07, docs/facts.md §9–11) does to the
chain ``px4-sim`` ⇄ PX4 ⇄ controller, without PX4. Run as a process::

    python tests/bridge/px4_standin.py --sim-port 4560 --api-port 14540 --zenoh udp/127.0.0.1:7447

Each behaviour below was measured on the real PX4 and each one broke the chain once:

- simulator_mavlink: PX4 is the TCP client of the simulator; HEARTBEAT, then
  SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION); HIL_SENSOR.time_usec sets the clock; answers are
  HIL_ACTUATOR_CONTROLS with the lockstep flag, u in [0, 1] quantised to 1/1000 (PWM µs). PX4
  answers a sample only when its rate loop runs (≤ 400 Hz, IMU_GYRO_RATEMAX) — or, in
  direct-actuator offboard, when a new ``actuator_motors`` arrives.
- Sensors: a value repeated exactly 100 times (DataValidator) makes that sensor STALE; any stale
  sensor denies arming ("Arming denied: Resolve system health failures first").
- Estimator: the local frame's origin is where the vehicle was when the estimator started;
  per IMU sample the Zenoh bridge forwards ``sensor_combined``, then ``vehicle_attitude``, then
  every other sample ``vehicle_odometry`` (EKF2's filter rate), in that order.
  A real PX4 under load sometimes has its sensor pipeline one sample behind (``--sensors-behind``):
  at t it publishes the sample before's ``sensor_combined``, and EKF2's attitude of it stamped
  ``timestamp`` t, ``timestamp_sample`` t − 4 ms (docs/px4.md "The hang").
- Commander: commands over MAVLink or as ``vehicle_command`` over Zenoh (taken at the next
  sample, acknowledged by MAVLink COMMAND_ACK); arming by MAV_CMD_COMPONENT_ARM_DISARM (denied
  while a sensor is stale); offboard by DO_SET_MODE(1, 6) only with
  an ``offboard_control_mode`` stream of > 1 s (sim time) when armed; offboard loss for
  COM_OF_LOSS_T = 1 s → Position mode ("Failsafe activated"); the land detector declares
  "landed" after 1.5 s without a ``vehicle_thrust_setpoint`` above 0.3 of hover and disarms
  2 s later (COM_DISARM_LAND): "Disarmed by landing"; a disarm command while not landed is
  refused (TEMPORARILY_REJECTED, "Disarming denied: not landed").
- MAVLink API link (binds one port, streams to the controller's): HEARTBEAT 1 Hz (sim time),
  COMMAND_ACK, STATUSTEXT; no ESC_STATUS (SITL has no ESC telemetry).

- Zenoh keys, per generation of PX4's Zenoh module (``--generation``, docs/facts.md §10,
  §12): 2025-07 takes the CSV topic as the key; v1.17+ publishes and
  subscribes ``<domain><topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<hash>`` with a 33-byte rmw
  attachment on each sample, and declares a liveliness token per topic. The stand-in's hashes are
  its own (not PX4's): the controller must learn them from the tokens. A v1.17 sub.csv line
  without an instance publishes on a new uORB instance, which nothing of PX4 reads: what comes
  on it is dropped (counted).
- Failsafe on offboard loss: COM_OBL_RC_ACT of the airframe (5 = Hold); on v1.17 a Position,
  Altitude or Stabilized action without RC is replaced by NAV_RCL_ACT (1 Hold, 2 Return, 3 Land);
  on 2025-07 Position without RC cannot run ("Matching flight task was not able to run").

Not modelled: PX4's own flight controllers (armed outside offboard it holds hover outputs),
its EKF (estimates are the simulator's ground truth from HIL_STATE_QUATERNION). Parameters:
PARAM_REQUEST_READ is answered from the airframe's ``param set-default`` lines (``--airframe``).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import queue
import re
import select
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bridge.mavlink import codec as C
from bridge.mavlink.link import Endpoint
from bridge.plant.px4_conventions import INT32, REAL32, encode_param
from bridge.px4 import cdr
from bridge.px4 import payloads as P
from bridge.px4 import zenoh_keys as K
from bridge.px4 import zenoh_px4 as Z
from bridge.px4.sensor_models import EARTH_RADIUS_M
from bridge.zenoh import ros2

ROOT = Path(__file__).resolve().parents[2]
AIRFRAME = ROOT / "sitl_models" / "px4" / "10090_none_thex"

STALE_COUNT = 100
RATE_LOOP_MAX_HZ = 400.0
COM_OF_LOSS_T_US = 1_000_000
OFFBOARD_STREAM_MIN_US = 1_000_000
LAND_DETECT_US = 1_500_000
COM_DISARM_LAND_US = 2_000_000
MPC_THR_HOVER = 0.54
LOW_THROTTLE = 0.12 + (MPC_THR_HOVER - 0.12) * 0.3  # MPC_THR_MIN + 0.3 of the hover range
MODE_HOLD, MODE_POSITION, MODE_OFFBOARD = 50593792, 196608, 393216
MODE_RETURN, MODE_LAND = 4 << 16 | 5 << 24, 4 << 16 | 6 << 24
# COM_OBL_RC_ACT → mode (0 Position, 3 Return, 4 Land, 5 Hold); NAV_RCL_ACT → mode
OBL_MODES = {0: MODE_POSITION, 1: MODE_POSITION, 2: MODE_POSITION, 3: MODE_RETURN, 4: MODE_LAND, 5: MODE_HOLD}
RCL_MODES = {1: MODE_HOLD, 2: MODE_RETURN, 3: MODE_LAND}


def airframe_param(name: str, default: float) -> float:
    m = re.search(rf"^param set-default {name} (\S+)$", AIRFRAME.read_text(), re.M)
    return float(m.group(1)) if m else default


def airframe_params(text: str) -> dict[str, tuple[float, int]]:
    """name → (value, MAV_PARAM_TYPE) of an airframe's ``param set-default`` lines (INT32 when
    the value is written as an integer)."""
    out = {}
    for name, value in re.findall(r"^param set-default (\S+) (\S+)$", text, re.M):
        is_int = re.fullmatch(r"-?\d+", value) is not None
        out[name] = (float(value), INT32 if is_int else REAL32)
    return out


def read_csv(path: Path) -> list[tuple[str, str, int]]:
    """PX4's zenoh CSV lines ``topic;type[;instance]`` (instance −1 when left out, as v1.17)."""
    out = []
    for line in path.read_text().splitlines():
        f = line.strip().split(";")
        if len(f) >= 2:
            out.append((f[0], f[1], int(f[2]) if len(f) > 2 else -1))
    return out


class Keys:
    """The keys a PX4 of ``generation`` makes of its CSV lines (module doc)."""

    def __init__(self, generation: str, domain: int = 0) -> None:
        self.generation, self.domain = generation, domain

    def hash(self, topic: str) -> str:
        return "RIHS01_" + hashlib.sha256(f"stand-in {K.type_name(topic)}".encode()).hexdigest()

    def key(self, csv_topic: str, topic: str) -> str:
        if self.generation == "2025-07":
            return csv_topic
        return K.rmw_key(self.domain, csv_topic, topic, self.hash(topic))

    def token(self, zid: str, entity: str, csv_topic: str, topic: str) -> str:
        return (
            f"@ros2_lv/{self.domain}/{zid}/0/11/{entity}/%/%/px4_{zid}/"
            f"{csv_topic.replace('/', '%')}/{K.MSG_PREFIX}{K.type_name(topic)}_/"
            f"{self.hash(topic)}/::,7:,:,:,,"
        )


class StandInPx4:
    def __init__(
        self,
        sim_port: int,
        api_bind: int,
        api_port: int,
        locator: str,
        xcdr1: bool = False,
        deny_arming: int = 0,
        lost_subscriptions: bool = False,
        generation: str = "2025-07",
        csv_dir: Path | None = None,
        airframe: Path = AIRFRAME,
        deaf: bool = False,
        deaf_commands: int = 0,
        sensors_behind: bool = False,
    ) -> None:
        self.params = airframe_params(airframe.read_text())  # what PARAM_REQUEST_READ answers
        self.deny_arming = deny_arming  # refuse this many arming requests (a health check failing)
        # deaf: subscriptions and tokens declared, yet none of our samples arrive (a real PX4 v1.17
        # under load: no vehicle_command over Zenoh, offboard_control_signal_lost, arming denied)
        self.deaf = deaf
        # deaf_commands: deaf until this many vehicle_commands were lost (a probe lost, the next
        # one answered)
        self.deaf_commands = deaf_commands
        # sensors_behind: PX4's sensors and EKF2 one IMU sample behind (real PX4s of both
        # generations on a loaded machine: a capture of the Zenoh link showed sensor_combined of t
        # and EKF2's attitude of t sent after HIL_SENSOR of t + 4 ms)
        self.sensors_behind = sensors_behind
        self.prev_sample: tuple[Any, Any, int] | None = None  # (imu, state, t) not yet published
        self.published_us = -1  # the newest sample whose sensor_combined went out
        self.sim = Endpoint(f"tcp:127.0.0.1:{sim_port}", 1, 1)
        self.api = Endpoint(f"udp:127.0.0.1:{api_bind}:{api_port}", 1, 1)
        self.d = self.sim.d
        self.xcdr1 = xcdr1
        self.zq: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.rfd, self.wfd = os.pipe()
        os.set_blocking(self.rfd, False)
        self.session = Z.open_session(locator, "client")  # PX4's zenoh-pico is a client
        self.generation = generation
        self.keys = Keys(generation)
        csv_dir = csv_dir or ROOT / "sitl_models" / "px4" / f"zenoh-{generation}"
        zid = str(self.session.zid())[:32].rjust(32, "0")
        self.tokens = []
        self.pubs = {}
        self.attach: dict[str, ros2.RmwAttachment] = {}
        for csv_topic, topic, _ in read_csv(csv_dir / "pub.csv"):
            self.pubs[topic] = self.session.declare_publisher(self.keys.key(csv_topic, topic))
            if generation != "2025-07":
                self.attach[topic] = ros2.RmwAttachment(os.urandom(16))
                self.tokens.append(
                    self.session.liveliness().declare_token(self.keys.token(zid, "MP", csv_topic, topic))
                )
        # lost_subscriptions: what a real PX4 did once over UDP, its zenoh-pico's declarations
        # (sent once, at connect) lost: nothing the controller publishes reaches it
        self.subs = []
        self.new_instance: set[str] = set()  # v1.17 lines without ";0": a new uORB instance
        self.dropped_new_instance = 0
        by_key: dict[str, str] = {}
        for csv_topic, topic, instance in read_csv(csv_dir / "sub.csv"):
            if lost_subscriptions:
                continue
            if generation != "2025-07" and instance < 0:
                self.new_instance.add(topic)
            key = self.keys.key(csv_topic, topic)
            by_key[key] = topic
            # zenoh-pico declares each subscription; the samples come through one session in
            # the order they were published (one subscriber here keeps that order)
            self.subs.append(self.session.declare_subscriber(key, lambda _s: None))
            if generation != "2025-07":
                self.tokens.append(
                    self.session.liveliness().declare_token(self.keys.token(zid, "MS", csv_topic, topic))
                )
        if by_key:
            self.subs.append(self.session.declare_subscriber("**", self._zenoh_cb(by_key)))
        self.obl_action = int(airframe_param("COM_OBL_RC_ACT", 0))
        self.rcl_action = int(airframe_param("NAV_RCL_ACT", 2))
        self.t_us = 0
        self.last_sensor_us = -1
        self.last_answer_us = -(10**9)
        self.repeats: dict[str, tuple[Any, int]] = {}
        self.stale: set[str] = set()
        self.origin_ned: tuple[float, float, float] | None = None
        self.state: Any = None
        self.imu: Any = None
        self.armed = False
        self.mode = MODE_HOLD
        self.offboard_first_us = -1
        self.offboard_last_us = -(10**12)
        self.motors: list[float] = [0.0] * 16
        self.thrust_us = -(10**12)
        self.low_since_us: int | None = None
        self.landed_us: int | None = None
        self.t_hb_us = -(10**9)
        self.connected = False
        self.commands: list[dict[str, Any]] = []  # vehicle_command from Zenoh
        self.ctrl_last_us = -1  # newest sample the controller's offboard signal was sent for

    # ------------------------------------------------------------------ Zenoh
    def _zenoh_cb(self, by_key: dict[str, str]) -> Any:
        def cb(sample: Any) -> None:
            topic = by_key.get(str(sample.key_expr))
            if topic is None or self.deaf:
                return  # not a subscribed input (our own outputs, other parties), or deaf
            if self.deaf_commands > 0:
                if topic == "vehicle_command":
                    self.deaf_commands -= 1
                return
            self.zq.put((topic, bytes(sample.payload.to_bytes())))
            try:
                os.write(self.wfd, b"\x01")
            except BlockingIOError:
                pass

        return cb

    def on_zenoh(self, topic: str, buf: bytes) -> None:
        if topic in self.new_instance:
            self.dropped_new_instance += 1  # on uORB instance 1: nothing reads it
            return
        m = cdr.LAYOUTS[topic].with_rule(self.xcdr1).decode(buf)
        if topic == "offboard_control_mode":
            self.ctrl_last_us = max(self.ctrl_last_us, int(m["timestamp"]))
            if self.t_us - self.offboard_last_us > COM_OF_LOSS_T_US:
                self.offboard_first_us = self.t_us  # a new stream
            self.offboard_last_us = self.t_us  # PX4 stamps it on reception
        elif topic == "vehicle_thrust_setpoint":
            if -m["xyz"][2] > LOW_THROTTLE:
                self.thrust_us = self.t_us
        elif topic == "vehicle_command":
            self.commands.append(m)  # the commander takes it on its next cycle (sim time)
        elif topic == "actuator_motors" and self.armed and self.mode == MODE_OFFBOARD:
            u = [0.0 if math.isnan(x) else min(1.0, max(0.0, x)) for x in m["control"][:6]]
            self.motors = [round(x * 1000) / 1000 for x in u] + [0.0] * 10
            self.answer()  # the output driver runs on each new actuator_motors

    # ------------------------------------------------------------------ simulator link
    def answer(self) -> None:
        controls = self.motors if self.armed else [0.0] * 16
        self.sim.send(
            self.d.MAVLink_hil_actuator_controls_message(
                self.t_us, controls, 1 | (128 if self.armed else 0), 1
            )
        )
        self.last_answer_us = self.t_us

    def check_stale(self, name: str, value: Any) -> None:
        last, n = self.repeats.get(name, (None, 0))
        n = n + 1 if value == last else 1
        self.repeats[name] = (value, n)
        if n >= STALE_COUNT and name not in self.stale:
            self.stale.add(name)
            self.text(3, f"{name} stale")

    def drain_zenoh(self) -> None:
        try:
            os.read(self.rfd, 4096)
        except BlockingIOError:
            pass
        while not self.zq.empty():
            self.on_zenoh(*self.zq.get_nowait())

    def await_controller(self, prev_us: int, timeout_s: float = 0.2) -> None:
        """Before the sample after ``prev_us``: what the controller sent for ``prev_us``. A real
        PX4 has the vehicle_command and setpoint of a sample in uORB before it answers the next
        (it arrives over Zenoh first); here two sockets race, and a command taken a sample late
        made two runs of the chain differ. Only while the controller streams (a dead one
        times out)."""
        deadline = time.monotonic() + timeout_s
        while 0 <= self.ctrl_last_us < prev_us and time.monotonic() < deadline:
            select.select([self.rfd], [], [], max(0.0, deadline - time.monotonic()))
            self.drain_zenoh()

    def on_sim(self, m: Any) -> None:
        t = m.get_type()
        if t == "HIL_SENSOR":
            self.await_controller(self.published_us)
            self.t_us = int(m.time_usec)
            self.last_sensor_us = self.t_us
            self.imu = m
            self.check_stale("accel", (m.xacc, m.yacc, m.zacc))
            self.check_stale("gyro", (m.xgyro, m.ygyro, m.zgyro))
            if m.fields_updated & 0x1C0:
                self.check_stale("mag", (m.xmag, m.ymag, m.zmag))
            if m.fields_updated & 0x1A00:
                self.check_stale("baro", m.abs_pressure)
            self.commander()
            flying_itself = not (self.armed and self.mode == MODE_OFFBOARD)
            if flying_itself and self.t_us - self.last_answer_us >= 1e6 / RATE_LOOP_MAX_HZ - 1:
                self.answer()  # the rate loop and allocator ran on this sample
        elif t == "HIL_STATE_QUATERNION":
            lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
            if self.origin_ned is None:
                self.origin_ned = (lat, lon, alt)  # the estimator starts where the vehicle stands
            self.state = m
            if int(m.time_usec) == self.last_sensor_us and self.imu is not None:
                self.publish_estimates()

    def local_ned(self, m: Any) -> tuple[float, float, float]:
        assert self.origin_ned is not None
        lat0, lon0, alt0 = self.origin_ned
        n = math.radians(m.lat * 1e-7 - lat0) * EARTH_RADIUS_M
        e = math.radians(m.lon * 1e-7 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return n, e, -(m.alt * 1e-3 - alt0)

    def publish_estimates(self) -> None:
        t_pub, x = self.t_us, self.xcdr1
        imu, st, t = self.imu, self.state, self.t_us
        if self.sensors_behind:  # this sample's values go out at the next one
            prev, self.prev_sample = self.prev_sample, (imu, st, t)
            if prev is None:
                return
            imu, st, t = prev
        accel = C.frd_to_flu((imu.xacc, imu.yacc, imu.zacc))
        gyro = C.frd_to_flu((imu.xgyro, imu.ygyro, imu.zgyro))
        self.put("sensor_combined", P.encode_sensor_combined(t, accel, gyro, 4000, x))
        self.published_us = t
        q_wb = C.q_ned_frd_to_wb(tuple(st.attitude_quaternion))
        self.put(
            "vehicle_attitude",
            cdr.VEHICLE_ATTITUDE.with_rule(x).encode(
                {
                    "timestamp": t_pub,
                    "timestamp_sample": t,
                    "q": tuple(st.attitude_quaternion),
                    "delta_q_reset": (0.0, 0.0, 0.0, 0.0),
                }
            ),
        )
        if (t // 4000) % 2 == 0:  # EKF2's filter updates every other 250 Hz sample (sim time)
            p_w = C.ned_to_w(self.local_ned(st))
            v_w = C.ned_to_w((st.vx * 0.01, st.vy * 0.01, st.vz * 0.01))
            w_b = C.frd_to_flu((st.rollspeed, st.pitchspeed, st.yawspeed))
            self.put("vehicle_odometry", P.encode_odometry(t, p_w, v_w, q_wb, w_b, xcdr1=x))

    def put(self, topic: str, payload: bytes) -> None:
        att = self.attach.get(topic)
        self.pubs[topic].put(payload, attachment=att.next() if att is not None else None)

    # ------------------------------------------------------------------ commander
    def text(self, severity: int, s: str) -> None:
        self.api.send(self.d.MAVLink_statustext_message(severity, s.encode()[:50]))

    def offboard_signal(self) -> bool:
        return (
            self.t_us - self.offboard_last_us <= COM_OF_LOSS_T_US
            and self.offboard_last_us - self.offboard_first_us >= OFFBOARD_STREAM_MIN_US
        )

    def commander(self) -> None:
        for c in self.commands:
            self.on_command(
                int(c["command"]),
                c["param1"],
                c["param2"],
                c["param3"],
                int(c["source_system"]),
                int(c["source_component"]),
            )
        self.commands.clear()
        if self.t_us - self.t_hb_us >= 1_000_000:
            self.heartbeat()
        if not self.armed:
            return
        if self.mode == MODE_OFFBOARD and not self.offboard_signal():
            self.mode = self.failsafe_mode()
            self.text(2, "Failsafe activated")
            self.heartbeat()
        low = self.t_us - self.thrust_us > 100_000
        vz = abs(self.state.vz * 0.01) if self.state is not None else 0.0
        if low and vz < 0.5:
            self.low_since_us = self.t_us if self.low_since_us is None else self.low_since_us
        else:
            self.low_since_us = self.landed_us = None
        if self.low_since_us is not None and self.t_us - self.low_since_us >= LAND_DETECT_US:
            self.landed_us = self.low_since_us + LAND_DETECT_US
            if self.t_us - self.landed_us >= COM_DISARM_LAND_US:
                self.armed = False
                self.text(6, "Disarmed by landing")
                self.heartbeat()

    def failsafe_mode(self) -> int:
        """Offboard loss without RC (module doc): COM_OBL_RC_ACT, on v1.17 with NAV_RCL_ACT in
        place of a manual-mode action."""
        mode = OBL_MODES.get(self.obl_action, MODE_POSITION)
        if self.generation != "2025-07" and self.obl_action in (0, 1, 2):
            mode = RCL_MODES.get(self.rcl_action, MODE_HOLD)
        elif mode == MODE_POSITION:
            self.text(3, "Matching flight task was not able to run, Nav state: 2, Task: 1")
        return mode

    def heartbeat(self) -> None:
        base = 1 | 16 | (128 if self.armed else 0)
        status = 4 if self.armed else 3
        self.api.send(self.d.MAVLink_heartbeat_message(13, 12, base, self.mode, status, 3))
        self.t_hb_us = self.t_us

    def on_api(self, m: Any) -> None:
        if m.get_type() == "COMMAND_LONG":
            self.on_command(
                int(m.command), m.param1, m.param2, m.param3, m.get_srcSystem(), m.get_srcComponent()
            )
        elif m.get_type() == "PARAM_REQUEST_READ":
            self.on_param_read(m)

    def on_param_read(self, m: Any) -> None:
        """The airframe's ``param set-default`` values (the parameters PX4 boots with), integers
        byte-wise in the float field as PX4 sends them; unknown names go unanswered."""
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        pid = pid.rstrip("\x00")
        names = list(self.params)
        if pid not in self.params:
            return
        value, ptype = self.params[pid]
        self.api.send(
            self.d.MAVLink_param_value_message(
                pid.encode(), encode_param(value, ptype), ptype, len(names), names.index(pid)
            )
        )

    def on_command(
        self, cmd: int, param1: float, param2: float, param3: float, src_sys: int, src_comp: int
    ) -> None:
        result = 0
        if cmd == 400:
            if param1 == 1.0:
                if self.stale or self.deny_arming > 0:
                    self.deny_arming -= 1
                    result = 1
                    self.text(3, "Arming denied: Resolve system health failures first")
                elif self.mode == MODE_OFFBOARD and not self.offboard_signal():
                    result = 1  # failsafe_flags.offboard_control_signal_lost: a health failure
                    self.text(3, "Arming denied: Resolve system health failures first")
                else:
                    self.armed = True
                    self.low_since_us = None
                    self.text(6, "Armed by external command")
            elif self.armed and self.landed_us is None:
                result = 1  # PX4's commander: TRANSITION_DENIED → TEMPORARILY_REJECTED
                self.text(2, "Disarming denied: not landed")
            else:
                self.armed = False
        elif cmd == 176:
            mode = int(param2) << 16 | (int(param3) << 24 if int(param2) == 4 else 0)
            if mode == MODE_OFFBOARD and self.armed and not self.offboard_signal():
                result = 1  # "Switching to Offboard is currently not available"
            else:
                self.mode = mode
        elif cmd == 511:
            result = 0 if int(param1) in (105, 331, 31, 32, 30) else 4
        else:
            result = 3
        self.api.send(self.d.MAVLink_command_ack_message(cmd, result, 0, 0, src_sys, src_comp))
        self.heartbeat()

    # ------------------------------------------------------------------ loop
    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if not self.connected and self.sim.connected:
                self.connected = True
                self.sim.send(self.d.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))
                self.sim.send(self.d.MAVLink_command_long_message(0, 0, 511, 0, 115, 4000, 0, 0, 0, 0, 0))
            fds = [*self.sim.fds(), *self.api.fds(), self.rfd]
            r, _, _ = select.select(fds, [], [], 0.05)
            for fd in r:
                if fd == self.rfd:
                    self.drain_zenoh()
                elif fd in self.sim.fds():
                    for m in self.sim.read(fd):
                        self.on_sim(m)
                else:
                    for m in self.api.read(fd):
                        self.on_api(m)
            if self.connected and not self.sim.connected:
                break  # the simulator went away

    def close(self) -> None:
        if self.dropped_new_instance:
            print(
                f"stand-in: {self.dropped_new_instance} samples on a new uORB instance "
                "(sub.csv lines without ';0'): nothing read them",
                flush=True,
            )
        for s in self.subs:
            s.undeclare()
        for tok in self.tokens:
            tok.undeclare()
        self.session.close()
        self.sim.close()
        self.api.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-port", type=int, default=4560)
    ap.add_argument("--api-bind", type=int, default=14580)
    ap.add_argument("--api-port", type=int, default=14540)
    ap.add_argument("--zenoh", default=Z.DEFAULT_LOCATOR)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument(
        "--deny-arming",
        type=int,
        default=0,
        metavar="N",
        help="refuse the first N arming requests, as a real PX4 did once on a loaded "
        "machine: 'Arming denied: Resolve system health failures first'",
    )
    ap.add_argument(
        "--lost-subscriptions",
        action="store_true",
        help="declare no Zenoh subscriptions, as a real PX4 whose declarations were lost over UDP",
    )
    ap.add_argument(
        "--deaf",
        action="store_true",
        help="declare the Zenoh subscriptions but take none of the samples, as a "
        "real PX4 v1.17 did under load (arming denied: no offboard signal)",
    )
    ap.add_argument(
        "--deaf-commands",
        type=int,
        default=0,
        help="take none of the samples until this many vehicle_commands were lost",
    )
    ap.add_argument(
        "--sensors-behind",
        action="store_true",
        help="publish each sample's sensor_combined and EKF2 attitude after the next HIL_SENSOR "
        "(attitude timestamp t, timestamp_sample t - 4 ms), as real PX4s did on a loaded machine",
    )
    ap.add_argument(
        "--generation",
        choices=("2025-07", "v1.17"),
        default="2025-07",
        help="the Zenoh module's generation: keys, tokens, attachments, instances",
    )
    ap.add_argument(
        "--csv-dir",
        type=Path,
        default=None,
        help="pub.csv/sub.csv to use (default: sitl_models/px4/zenoh-<generation>)",
    )
    ap.add_argument(
        "--airframe",
        type=Path,
        default=AIRFRAME,
        help="the airframe whose parameters PARAM_REQUEST_READ answers (default: "
        "sitl_models/px4's, generated from the shipped vehicle.toml)",
    )
    a = ap.parse_args()
    px4 = StandInPx4(
        a.sim_port,
        a.api_bind,
        a.api_port,
        a.zenoh,
        deny_arming=a.deny_arming,
        lost_subscriptions=a.lost_subscriptions,
        generation=a.generation,
        csv_dir=a.csv_dir,
        airframe=a.airframe,
        deaf=a.deaf,
        deaf_commands=a.deaf_commands,
        sensors_behind=a.sensors_behind,
    )
    try:
        px4.run(a.seconds)
    finally:
        px4.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
