"""A stand-in ArduPilot (ArduCopter SITL with our scripts) for CI: what the real one does to the chain
``ardupilot-sim`` ⇄ ArduPilot ⇄ controller, without ArduPilot. Run as a process::

    python tests/bridge/ardupilot_standin.py --sim-port 9002 --link tcpin:127.0.0.1:5760

What it encodes, each measured on the real ArduPilot (docs/ardupilot.md, "Measured runs"):

- Boot: SITL opens SERIAL0 (TCP 5760) and waits for a MAVLink client before it runs; then one
  servo packet per physics frame to UDP 9002 (``<HHI16H``, magic 18458, frame rate, frame
  count, PWM), its clock taken from the answers' ``timestamp`` (strict lockstep: no answer
  within 1 s → the same frame again). Disarmed and armed at ground idle the 6DoF frame outputs
  ``MOT_PWM_MIN`` on every motor.
- HEARTBEAT at 1 Hz (its clock): type :data:`MAV_TYPE` (2, QUADROTOR, until the frame script has
  run: a controller that connects at boot sees 2), autopilot 3 (ARDUPILOTMEGA), base mode
  CUSTOM_MODE_ENABLED | STABILIZE | GUIDED (| SAFETY_ARMED), custom_mode the mode number
  (0 STABILIZE at boot, 4 GUIDED, 17 BRAKE, 30 THEX Offboard), system status STANDBY/ACTIVE.
- Streams: ArduPilot's SRn_* groups send by default at their SITL rates; each message by
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` (511; −1 off, 0 default) or ``SRn_*`` PARAM_SET (0 = off),
  sent from its main loop (SCHED_LOOP_RATE 400 Hz). The interval is kept in whole ms (µs
  truncated); one below 0.8 loop periods rounded up (< 3 ms at 400 Hz: 2500 µs, a 400 Hz
  stream) is DENIED with STATUSTEXT "Requested rate for message ID N too fast. Increase
  SCHED_LOOP_RATE"; a message id it has no ap_message for is DENIED ("No ap_message for
  mavlink id (N)": ODOMETRY 331, ESC_STATUS 291, FT_SAMPLE, SIM_GROUND_TRUTH). The stand-in sends HEARTBEAT,
  HIGHRES_IMU (105), LOCAL_POSITION_NED (32), ATTITUDE_QUATERNION (31), ATTITUDE (30),
  SYS_STATUS (1) and SYSTEM_TIME (2) on request; one loop's messages carry that loop's time;
  LOCAL_POSITION_NED only once the EKF has a position (:data:`EKF_READY_US`, as pre-arm).
- Modes: disarmed, any mode it has is taken (GUIDED and 30 without a position estimate too);
  armed, those that need a position only with one.
- Pre-arm: arming is refused (COMMAND_ACK FAILED, STATUSTEXT "PreArm: ...") until the EKF has
  aligned and uses GPS, :data:`EKF_READY_US` after boot; modes that arm from a GCS: GUIDED, 30,
  STABILIZE (with zero throttle).
- The Lua command path (``thex_offboard.lua``, docs/ardupilot.md's contract): mode 30 exists
  :data:`SCRIPT_START_US` after boot; SET_ACTUATOR_CONTROL_TARGET (group 0, to us) taken once
  per ms while armed in 30; each written as an override of THEX_OVERRIDE_MS counted in main
  loops; THEX_LOSS_MS without one → BRAKE (17) and STATUSTEXT "thex: commands lost ...".
- Outside the override, armed and spooled up: hover outputs on every motor (the stand-in has
  no flight controller: its BRAKE is a constant hover, not ArduPilot's position hold).

Deterministic (default; ``--no-sync`` off; the real ArduPilot cannot be, its Lua runs in a thread
of its own): once the controller has sent a SET_ACTUATOR_CONTROL_TARGET (it may send them from
the start: outside mode 30 they are dropped), the stand-in holds its next physics frame until the
controller's command for the newest HIGHRES_IMU has arrived, and takes it before that frame (as
a Lua run between the command and the frame would). So what the controller sends with a sample
(a mode change, arming) lands at that sample. 1 s (wall) without the answer: the stand-in flies
on alone until the next command (a departed controller meets the loss failsafe).
"""

from __future__ import annotations

import argparse
import math
import re
import select
import socket
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bridge.ardupilot import json_wire as J
from bridge.ardupilot import params as P
from bridge.mavlink.link import Endpoint

ROOT = Path(__file__).resolve().parents[2]
PARM = ROOT / "sitl_models" / "ardupilot" / "thex.parm"
LUA = ROOT / "sitl_models" / "ardupilot" / "scripts" / "thex_offboard.lua"

MAV_TYPE = 13  # HEXAROTOR; see docs/ardupilot.md (FRAME_CLASS 16 with 6 motors)
MAV_TYPE_BEFORE_SCRIPT = 2  # QUADROTOR: before the frame script has added its motors
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
LOOP_RATE_HZ = 400  # SCHED_LOOP_RATE
EKF_READY_US = 20_000_000  # pre-arm passes (EKF3 aligned on GPS)
SCRIPT_START_US = 3_000_000  # the Lua scripts have run (mode 30 registered)
MODE_STABILIZE, MODE_GUIDED, MODE_LAND, MODE_BRAKE = 0, 4, 9, 17
ARMABLE_MODES = {MODE_STABILIZE, MODE_GUIDED}
RESEND_S = 1.0
# message ids the controller may ask for that the real ArduPilot has no ap_message for
# (GCS_Common.cpp's map): ODOMETRY, ESC_STATUS, FT_SAMPLE, SIM_GROUND_TRUTH
NO_AP_MESSAGE = {331, 291, 54001, 54003}
STREAMS = {
    "HIGHRES_IMU": 105,
    "LOCAL_POSITION_NED": 32,
    "ATTITUDE_QUATERNION": 31,
    "ATTITUDE": 30,
    "SYS_STATUS": 1,
    "SYSTEM_TIME": 2,
}


def lua_constant(name: str) -> int:
    """A constant of thex_offboard.lua (the stand-in takes the script's own values)."""
    text = LUA.read_text()
    m = re.search(rf"^local {name} = (.+?)\s*(--.*)?$", text, re.M)
    assert m, name
    # an integer, or another constant plus one (THEX_OVERRIDE_MS = THEX_LOSS_MS + 100)
    terms = [t.strip() for t in m.group(1).split("+")]
    return sum(int(t) if t.isdigit() else lua_constant(t) for t in terms)


THEX_MODE = lua_constant("THEX_MODE")
THEX_LOSS_MS = lua_constant("THEX_LOSS_MS")
THEX_OVERRIDE_MS = lua_constant("THEX_OVERRIDE_MS")
THEX_FS_MODE = lua_constant("THEX_FS_MODE")


def parm(name: str) -> float:
    m = re.search(rf"^{name}\s+(\S+)", PARM.read_text(), re.M)
    assert m, name
    return float(m.group(1))


class StandInArduPilot:
    def __init__(
        self,
        sim_port: int,
        link: str,
        sysid: int = 1,
        frame_rate_hz: int = 1000,
        sync: bool = True,
        ekf_ready_us: int = EKF_READY_US,
    ) -> None:
        self.sim_addr = ("127.0.0.1", sim_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.api = Endpoint(link, sysid, 1)
        self.d = self.api.d
        self.sysid = sysid
        self.frame_rate_hz = frame_rate_hz
        self.sync = sync
        self.ekf_ready_us = ekf_ready_us
        self.frame = 0
        self.t_us = 0
        self.loop_index = -1
        self.state: J.JsonState | None = None
        self.origin_ned: tuple[float, float, float] | None = None
        self.armed = False
        self.spooled = False
        self.mode = MODE_STABILIZE
        self.intervals_us: dict[int, int] = {}  # message id → interval (SET_MESSAGE_INTERVAL)
        self.next_due_us: dict[int, int] = {}
        self.t_hb_us = -(10**9)
        self.pwm = [P.PWM_MIN_US] * 16
        self.hover_pwm = self.hover_outputs()
        self.override_pwm: list[int] | None = None
        self.override_loops = 0
        self.cmd_queue: list[Any] = []
        self.newest_usec = -1
        self.last_cmd_ms: int | None = None
        self.engaged_ms: int | None = None
        self.failed = False
        self.taken = 0
        self.dropped = 0
        self.last_imu_us: int | None = None  # newest HIGHRES_IMU sent (what the controller answers)
        self.answered_us = -1
        self.sync_timeouts = 0
        self.sync_engaged = False
        self.running = True

    # ------------------------------------------------------------------ outputs
    def hover_outputs(self) -> list[int]:
        """The 6DoF frame at MOT_THST_HOVER on its throttle column: equal thrusts → PWM."""
        e, thr = parm("MOT_THST_EXPO"), parm("MOT_THST_HOVER")
        a = ((e - 1.0) + math.sqrt((1.0 - e) ** 2 + 4.0 * e * thr)) / (2.0 * e)  # inverse curve
        return [int(P.pwm_of_motor_output(a))] * 6

    def outputs(self) -> list[int]:
        if self.override_pwm is not None and self.override_loops > 0:
            return self.override_pwm
        if self.armed and self.spooled:
            return self.hover_pwm
        return [P.PWM_MIN_US] * 6

    # ------------------------------------------------------------------ MAVLink out
    @property
    def ms(self) -> int:
        return self.t_us // 1000

    def text(self, severity: int, s: str) -> None:
        self.api.send(self.d.MAVLink_statustext_message(severity, s.encode()[:50]))

    def heartbeat(self) -> None:
        base = 1 | 16 | 8 | (128 if self.armed else 0)
        status = 4 if self.armed else 3
        # the 6DoF frame has no motors until its script has run: MAV_TYPE_GENERIC, sent as
        # ArduCopter's default QUADROTOR (GCS_MAVLINK_Copter::frame_type)
        mav_type = MAV_TYPE if self.t_us >= SCRIPT_START_US else MAV_TYPE_BEFORE_SCRIPT
        self.api.send(
            self.d.MAVLink_heartbeat_message(
                mav_type, MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status, 3
            )
        )
        self.t_hb_us = self.t_us

    def local_ned(self) -> tuple[float, float, float]:
        assert self.state is not None and self.origin_ned is not None
        return tuple(float(a - b) for a, b in zip(self.state.position_ned_m, self.origin_ned, strict=True))  # type: ignore[return-value]

    def message(self, msgid: int) -> Any:
        s, t, ms, d = self.state, self.t_us, self.ms, self.d
        assert s is not None
        if msgid == 105:
            a, w = s.accel_frd_m_s2, s.gyro_frd_rad_s
            return d.MAVLink_highres_imu_message(t, *a, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0)
        if msgid == 32:
            if self.t_us < self.ekf_ready_us:
                return None  # no position estimate yet: ArduPilot skips the message
            p = self.local_ned()
            return d.MAVLink_local_position_ned_message(ms, *p, *s.velocity_ned_m_s)
        if msgid == 31:
            return d.MAVLink_attitude_quaternion_message(ms, *s.q_ned_frd, *s.gyro_frd_rad_s, [0.0] * 4)
        if msgid == 30:
            return d.MAVLink_attitude_message(ms, *J.euler_321_of(s.q_ned_frd), *s.gyro_frd_rad_s)
        if msgid == 1:
            return d.MAVLink_sys_status_message(0, 0, 0, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        if msgid == 2:
            return d.MAVLink_system_time_message(0, ms)
        return None

    def send_streams(self) -> None:
        out = []
        for msgid, iv in sorted(self.intervals_us.items()):
            if iv <= 0 or self.t_us < self.next_due_us.get(msgid, 0):
                continue
            # due: at the first main loop at or after its time, next one interval later
            self.next_due_us[msgid] = max(self.next_due_us.get(msgid, 0) + iv, self.t_us - iv + 1)
            m = self.message(msgid)
            if m is not None:
                out.append(m)
                if msgid == 105:
                    self.last_imu_us = self.t_us
        if out:
            self.api.send_many(out)

    # ------------------------------------------------------------------ MAVLink in
    def ack(self, cmd: int, result: int) -> None:
        self.api.send(self.d.MAVLink_command_ack_message(cmd, result, 0, 0, 0, 0))

    def on_message(self, m: Any) -> None:
        t = m.get_type()
        if t == "COMMAND_LONG" and int(m.target_system) in (0, self.sysid):
            self.on_command(int(m.command), m)
        elif t == "SET_ACTUATOR_CONTROL_TARGET":
            self.cmd_queue.append(m)
            self.answered_us = max(self.answered_us, int(m.time_usec))
            self.sync_engaged = self.sync
        elif t == "PARAM_SET" and int(m.target_system) in (0, self.sysid):
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
            if re.match(r"SR\d_", name) and float(m.param_value) == 0.0:
                pass  # a stream group off: the stand-in sends nothing by group anyway
            self.api.send(
                self.d.MAVLink_param_value_message(name.encode(), m.param_value, m.param_type, 1, 0)
            )
        elif t == "SET_MODE" and int(m.target_system) in (0, self.sysid):
            self.set_mode(int(m.custom_mode))

    def on_command(self, cmd: int, m: Any) -> None:
        if cmd == 511:  # SET_MESSAGE_INTERVAL(msg id, interval µs: −1 off, 0 default)
            msgid, iv = int(m.param1), int(m.param2)
            if msgid not in STREAMS.values():
                if msgid in NO_AP_MESSAGE:
                    self.text(6, f"No ap_message for mavlink id ({msgid})")
                    self.ack(cmd, 2)  # MAV_RESULT_DENIED, as ArduPilot
                else:
                    self.ack(cmd, 4)  # MAV_RESULT_FAILED: ArduPilot may have it, we do not
                return
            if iv > 0:
                iv_ms = max(1, min(iv // 1000, 60_000))  # ArduPilot keeps whole ms
                period_us = 1_000_000 // LOOP_RATE_HZ
                if iv_ms * 800 < period_us and int(period_us / 800) > iv_ms:
                    self.text(6, f"Requested rate for message ID {msgid} too fast. Increase SCHED_LOOP_RATE")
                    self.ack(cmd, 2)  # MAV_RESULT_DENIED
                    return
                iv = iv_ms * 1000
            iv = -1 if iv < 0 else (250_000 if iv == 0 else iv)
            self.intervals_us[msgid] = iv
            # due on multiples of the interval of its clock (two runs stream the same samples)
            self.next_due_us[msgid] = -(-self.t_us // iv) * iv if iv > 0 else 0
            self.ack(cmd, 0)
        elif cmd == 176:  # DO_SET_MODE(1 custom, mode)
            self.ack(cmd, 0 if self.set_mode(int(m.param2)) else 4)
        elif cmd == 400:  # ARM_DISARM
            if m.param1 == 1.0:
                self.ack(cmd, self.arm())
            else:
                if self.spooled and m.param2 != 21196.0:
                    self.text(3, "Disarm: vehicle in flight")  # not landed: refused
                    self.ack(cmd, 4)
                else:
                    self.armed = self.spooled = False
                    self.ack(cmd, 0)
                    self.heartbeat()
        elif cmd == 22:  # NAV_TAKEOFF in GUIDED: spools up (the stand-in then holds hover outputs)
            ok = self.armed and self.mode in (MODE_GUIDED, THEX_MODE)
            self.spooled = self.spooled or ok
            self.ack(cmd, 0 if ok else 4)
        elif cmd == 512:  # REQUEST_MESSAGE
            msg = self.message(int(m.param1)) if self.state is not None else None
            self.ack(cmd, 0 if msg is not None else 4)
            if msg is not None:
                self.api.send(msg)
        else:
            self.ack(cmd, 3)  # MAV_RESULT_UNSUPPORTED

    def set_mode(self, mode: int) -> bool:
        known = {MODE_STABILIZE, MODE_GUIDED, MODE_LAND, MODE_BRAKE}
        if self.t_us >= SCRIPT_START_US:
            known.add(THEX_MODE)
        needs_position = mode in (MODE_GUIDED, MODE_BRAKE, THEX_MODE, MODE_LAND)
        # disarmed, ArduPilot takes any mode it has (arming checks the mode's needs)
        if mode not in known or (needs_position and self.armed and self.t_us < self.ekf_ready_us):
            self.text(3, f"Mode change to {mode} failed")
            return False
        if mode != self.mode:
            self.mode = mode
            self.heartbeat()
        return True

    def arm(self) -> int:
        if self.t_us < self.ekf_ready_us:
            self.text(3, "PreArm: EKF3 waiting for GPS config data")
            return 4
        if self.mode not in (*ARMABLE_MODES, THEX_MODE):
            self.text(3, "Arm: Mode not armable")
            return 4
        self.armed = True
        self.text(6, "Arming motors")
        self.heartbeat()
        return 0

    # ------------------------------------------------------------------ the Lua script, per ms
    def lua(self) -> None:
        now = self.ms
        active = self.armed and self.mode == THEX_MODE
        if active and self.engaged_ms is None:
            self.engaged_ms, self.failed, self.newest_usec = now, False, -1
            self.text(6, f"thex: offboard engaged at {now} ms")
        elif not active:
            self.engaged_ms = None
        newest = None
        for m in self.cmd_queue:
            if (
                int(m.group_mlx) == 0
                and int(m.target_system) in (0, self.sysid)
                and int(m.time_usec) >= self.newest_usec
            ):
                if newest is not None:
                    self.dropped += 1
                self.newest_usec = int(m.time_usec)
                newest = m
            else:
                self.dropped += 1
        self.cmd_queue.clear()
        if newest is not None:
            if active:
                self.override_pwm = [int(v) for v in P.pwm_of_motor_output(list(newest.controls)[:6])]
                self.override_loops = -(-THEX_OVERRIDE_MS * LOOP_RATE_HZ // 1000)
                self.taken += 1
                self.last_cmd_ms = now
                self.spooled = True  # our controller flies: ArduPilot's spool follows throttle
            else:
                self.dropped += 1
        if active and self.engaged_ms is not None:
            since = now - max(self.engaged_ms, self.last_cmd_ms or self.engaged_ms)
            if since > THEX_LOSS_MS and not self.failed:
                self.failed = True
                self.set_mode(THEX_FS_MODE)
                self.text(4, f"thex: commands lost {since} ms at {now} ms, mode {THEX_FS_MODE}")

    def main_loop(self) -> None:
        if self.override_loops > 0:
            self.override_loops -= 1
            if self.override_loops == 0:
                self.override_pwm = None
        if self.t_us - self.t_hb_us >= 1_000_000:
            self.heartbeat()
        self.send_streams()

    # ------------------------------------------------------------------ physics frames
    def exchange(self) -> None:
        """One physics frame: the servo packet, the answer (resent after 1 s without one)."""
        self.pwm[:6] = self.outputs()
        pkt = J.ServoPacket(self.frame_rate_hz, self.frame, tuple(self.pwm)).encode()
        while True:
            self.sock.sendto(pkt, self.sim_addr)
            r, _, _ = select.select([self.sock], [], [], RESEND_S)
            if r:
                break
            if not self.running:
                return
        data, _ = self.sock.recvfrom(65536)
        self.state = J.decode_state(data)
        self.t_us = round(self.state.timestamp_s * 1e6)
        if self.origin_ned is None:
            self.origin_ned = self.state.position_ned_m  # EKF origin where the vehicle booted
        self.frame += 1

    def pump(self, timeout_s: float) -> None:
        for m in self.api.poll(timeout_s):
            self.on_message(m)

    def wait_for_controller(self) -> None:
        """Sync: hold until the controller answered the newest HIGHRES_IMU, then take it."""
        if not self.sync_engaged or self.last_imu_us is None:
            return
        deadline = time.monotonic() + 1.0
        while self.running and self.answered_us < self.last_imu_us:
            left = deadline - time.monotonic()
            if left <= 0:
                self.sync_timeouts += 1
                self.sync_engaged = False  # on alone until the next command
                return
            self.pump(min(0.05, left))
            if not self.api.connected:
                return
        self.lua()

    def run(self, max_frames: int | None = None) -> int:
        print("[ardupilot stand-in] waiting for a MAVLink client on", self.api.url, flush=True)
        while self.running and not self.api.connected:
            self.pump(0.1)
        print("[ardupilot stand-in] client connected; physics on udp", self.sim_addr, flush=True)
        while self.running and (max_frames is None or self.frame < max_frames):
            self.exchange()
            self.pump(0.0)
            # the Lua script every ms, the main loop every 1/LOOP_RATE_HZ s
            self.lua()
            loop = self.t_us * LOOP_RATE_HZ // 1_000_000
            if loop != self.loop_index:
                self.loop_index = loop
                self.main_loop()
            self.wait_for_controller()
            if not self.api.connected:
                print("[ardupilot stand-in] client gone", flush=True)
                break
        print(
            f"[ardupilot stand-in] stopped at t = {self.t_us * 1e-6:.3f} s: {self.frame} frames, "
            f"{self.taken} commands taken, {self.dropped} dropped, {self.sync_timeouts} sync "
            "time-outs",
            flush=True,
        )
        self.api.close()
        self.sock.close()
        return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--sim-port", type=int, default=9002, help="ardupilot-sim's UDP port")
    ap.add_argument("--link", default="tcpin:127.0.0.1:5760", help="the controller's MAVLink link")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--frame-rate", type=int, default=1000, help="the frame rate field (Hz)")
    ap.add_argument("--no-sync", action="store_true", help="never wait for the controller")
    ap.add_argument(
        "--ekf-ready",
        type=float,
        default=EKF_READY_US * 1e-6,
        help="sim seconds after boot before arming is allowed",
    )
    ap.add_argument("--max-frames", type=int, default=None)
    ns = ap.parse_args(argv)
    node = StandInArduPilot(
        ns.sim_port, ns.link, ns.sysid, ns.frame_rate, not ns.no_sync, round(ns.ekf_ready * 1e6)
    )
    import signal

    def stop(*_: Any) -> None:
        node.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return node.run(ns.max_frames)


if __name__ == "__main__":
    raise SystemExit(main())
