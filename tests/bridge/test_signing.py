"""Who may command the vehicle: MAVLink 2 signing on both sides (``--signing-key FILE``).

Real processes on UDP loopback and real MAVLink 2 frames. A third party that knows the
controller's ids (245:190) but not the key sends unsigned, wrong-key, MAVLink 1, replayed and
timestamp-poisoning frames at a signed plant; none is answered, none has an effect, each is
counted by reason in the plant's event log; the genuine signed peer keeps full control.
The unit tests show why :class:`bridge.mavlink.signing.Verifier` exists: pymavlink 2.4.50's own
``check_signature`` is locked out by one forged frame with timestamp 2⁴⁸−1.
"""

from __future__ import annotations

import math
import random
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics, wait_event

from bridge.loop import run_wire
from bridge.mavlink import dialect
from bridge.mavlink import signing as S
from bridge.mavlink.link import free_port
from bridge.mavlink.record import read_events
from thex_sitl.sim.spec import RunSpec

pytestmark = pytest.mark.mavlink

CTRL_IDS = (245, 190)
MODE_HOLD = 50593792
ARMED_BIT = 128


def _key(tmp_path: Path, seed: int = 7) -> tuple[bytes, Path]:
    key = bytes(random.Random(seed).getrandbits(8) for _ in range(32))
    path = tmp_path / "signing.key"
    path.write_text(key.hex() + "\n")
    return key, path


class Client:
    """A UDP MAVLink sender/receiver with chosen ids, signing key (or none) and parser."""

    def __init__(self, port: int, key: bytes | None, ids: tuple[int, int] = CTRL_IDS) -> None:
        self.d = dialect.load()
        self.dest = ("127.0.0.1", port)
        self.mav = self.d.MAVLink(None, *ids)
        if key is not None:
            S.setup_outgoing(self.mav, key)
        self.rx = self.d.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.rx_bytes = 0

    def pack(self, msg: Any, mavlink1: bool = False) -> bytes:
        return bytes(msg.pack(self.mav, force_mavlink1=mavlink1))

    def send(self, frame: bytes) -> None:
        self.sock.sendto(frame, self.dest)

    def recv(self, duration_s: float, until: Any = None) -> list[Any]:
        """Messages received within ``duration_s`` (stops early once ``until(msg)``)."""
        out: list[Any] = []
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            self.rx_bytes += len(data)
            for m in self.rx.parse_buffer(data) or []:
                if m.get_msgId() >= 0:
                    out.append(m)
                    if until is not None and until(m):
                        return out
        return out

    def close(self) -> None:
        self.sock.close()


def _cmd(d: Any, command: int, *p: float) -> Any:
    q = [*p, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    return d.MAVLink_command_long_message(1, 1, command, 0, *q)


def _ack(cmd: int) -> Any:
    return lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd


# ---------------------------------------------------------------------- unit: the pymavlink bug
def _forged_and_genuine(key: bytes) -> tuple[bytes, bytes]:
    d = dialect.load()
    plain = d.MAVLink(None, *CTRL_IDS)
    arm = d.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    unsigned = bytes(arm.pack(plain))
    forged = S.sign_frame(bytes(32), unsigned, S.TS_MAX)  # wrong key, timestamp 2⁴⁸−1
    genuine = S.sign_frame(key, unsigned, S.clock_timestamp())
    return forged, genuine


def test_sign_frame_matches_pymavlink_signer() -> None:
    """Our crafting tool signs exactly as pymavlink does (the CRC covers the signed flag)."""
    d = dialect.load()
    key = bytes(range(32))
    msg = d.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    plain = bytes(msg.pack(d.MAVLink(None, *CTRL_IDS)))
    ts = S.clock_timestamp()
    signer = d.MAVLink(None, *CTRL_IDS)
    signer.signing.secret_key = key
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = ts
    assert S.sign_frame(key, plain, ts) == bytes(msg.pack(signer))
    rx = d.MAVLink(None, 1, 1)
    rx.robust_parsing = True
    assert [m.get_type() for m in rx.parse_buffer(S.sign_frame(bytes(32), plain, S.TS_MAX))] == [
        "COMMAND_LONG"
    ]  # a forged frame is well-formed: only the signature is wrong


def test_pymavlink_check_signature_is_locked_out_by_one_poisoned_timestamp() -> None:
    """The bug we guard against (docs/facts.md §7), present in the installed pymavlink."""
    key = bytes(range(32))
    forged, genuine = _forged_and_genuine(key)
    d = dialect.load()
    mav = d.MAVLink(None, 1, 1)
    mav.signing.secret_key = key
    assert mav.check_signature(bytearray(genuine), *CTRL_IDS) is True  # control: it works
    mav = d.MAVLink(None, 1, 1)
    mav.signing.secret_key = key
    assert mav.check_signature(bytearray(forged), *CTRL_IDS) is False
    # the forged frame's timestamp was stored anyway: the genuine peer is now locked out
    assert mav.signing.stream_timestamps[(0, *CTRL_IDS)] == S.TS_MAX
    _, genuine2 = _forged_and_genuine(key)
    assert mav.check_signature(bytearray(genuine2), *CTRL_IDS) is False


def test_verifier_keeps_stream_timestamp_after_a_bad_signature() -> None:
    key = bytes(range(32))
    forged, genuine = _forged_and_genuine(key)
    v = S.Verifier(key)
    assert v.check(forged, 76, *CTRL_IDS) == "bad_signature"
    assert v.stream_ts == {}  # a forged frame moves no stream
    assert v.check(genuine, 76, *CTRL_IDS) is None
    ts = int.from_bytes(genuine[-12:-6], "little")
    assert v.stream_ts == {(0, *CTRL_IDS): ts}
    assert v.check(forged, 76, *CTRL_IDS) == "bad_signature"
    assert v.stream_ts == {(0, *CTRL_IDS): ts}
    assert v.check(genuine, 76, *CTRL_IDS) == "replay"  # the same genuine frame again
    _, later = _forged_and_genuine(key)
    later = S.sign_frame(key, later[: -S.SIG_LEN], ts + 1)
    assert v.check(later, 76, *CTRL_IDS) is None
    # MAVLink 1 is refused whatever it carries; unsigned only HEARTBEAT / RADIO_STATUS
    assert v.check(b"\xfe\x09" + bytes(15), 0, *CTRL_IDS) == "mavlink1"
    unsigned = bytearray(genuine[: -S.SIG_LEN])
    unsigned[2] &= ~S.IFLAG_SIGNED
    assert v.check(bytes(unsigned), 76, *CTRL_IDS) == "unsigned"
    assert v.check(bytes(unsigned), 0, *CTRL_IDS) is None


# ---------------------------------------------------------------------- processes
@pytest.mark.slow
def test_signed_flight_completes(procs: Procs, tmp_path: Path) -> None:
    _, key_file = _key(tmp_path)
    p1, p2 = free_port(), free_port()
    pt, ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--seed",
            "2",
            "--exit-after-flight",
            "--signing-key",
            str(key_file),
            "--peer",
            "245:190",
            "--tlog",
            str(pt),
        )
    )
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--seed",
            "2",
            "--duration",
            "0.5",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--tlog",
            str(ct),
            "--signing-key",
            str(key_file),
        )
    )
    out, _ = ctrl.communicate(timeout=90)
    assert ctrl.returncode == 0, out
    plant.wait(timeout=15)
    ref = run_wire(
        RunSpec(task="unconstrained", level="jerk", duration_s=0.5, seed=2), codec=True
    ).metrics.to_dict()
    got = read_metrics(tmp_path)
    assert got["steps"] == 500
    assert_same_flight(got, ref)
    for path in (pt, ct):
        stats = read_events(path.with_name(path.stem + ".events.jsonl"))[-1]
        assert stats["ev"] == "stats"
        c = stats["links"][0] if "links" in stats else stats
        # every frame received on either side was signed and accepted; nothing rejected
        assert c["rx_msgs"] > 500 and c["signed"] == c["rx_msgs"], (path, c)
        assert c["rejected"] == {}, (path, c)


@pytest.mark.slow
def test_forged_unsigned_replayed_and_poisoning_frames_rejected_genuine_peer_keeps_control(
    procs: Procs, tmp_path: Path
) -> None:
    key, key_file = _key(tmp_path)
    port = free_port()
    ev_path = tmp_path / "plant.events.jsonl"
    # no remote port: the plant streams only to peers it learned from authenticated frames
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{port}",
            "--quiet",
            "--task",
            "unconstrained",
            "--signing-key",
            str(key_file),
            "--peer",
            "245:190",
            "--events",
            str(ev_path),
        )
    )
    assert wait_event(ev_path, "start", 30.0) is not None
    d = dialect.load()
    rogue = Client(port, None)  # the controller's ids, no key
    wrong = Client(port, bytes(32))  # the controller's ids, a wrong key
    genuine = Client(port, key)
    try:
        attacks = [
            _cmd(d, 400, 1),  # ARM
            _cmd(d, 511, 105, 1000),  # SET_MESSAGE_INTERVAL HIGHRES_IMU 1 kHz
            _cmd(d, 176, 1, 6),  # DO_SET_MODE offboard
            d.MAVLink_propeller_speed_setpoint_message(10**6, 1, [600.0] * 6, 1, 1, 2, 0),
        ]
        # 1. the timestamp-poisoning frame first: genuine ids, stamp 2⁴⁸−1, wrong signature
        arm_plain = bytes(_cmd(d, 400, 1).pack(d.MAVLink(None, *CTRL_IDS)))
        rogue.send(S.sign_frame(bytes(32), arm_plain, S.TS_MAX))
        # 2. an unsigned HEARTBEAT (accepted by policy) from the rogue's address
        rogue.send(rogue.pack(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)))
        for m in attacks:
            rogue.send(rogue.pack(m))  # unsigned
            wrong.send(wrong.pack(m))  # signed with a wrong key
        for m in [*attacks[:3], d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)]:
            rogue.send(rogue.pack(m, mavlink1=True))  # MAVLink 1 cannot be signed
        # nobody is answered, and the unsigned HEARTBEAT did not make the rogue a UDP peer
        assert rogue.recv(1.5) == [] and wrong.recv(0.1) == []
        assert rogue.rx_bytes == 0 and wrong.rx_bytes == 0

        # 3. the genuine peer after the poisoning: its signed commands are accepted
        genuine.send(genuine.pack(_cmd(d, 510, 105)))  # GET_MESSAGE_INTERVAL HIGHRES_IMU
        got = genuine.recv(5.0, until=lambda m: m.get_type() == "MESSAGE_INTERVAL")
        acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].command == 510 and acks[0].result == 0
        assert got[-1].get_type() == "MESSAGE_INTERVAL" and got[-1].message_id == 105
        assert got[-1].interval_us == 20000  # default 50 Hz: the rogue's 1 kHz had no effect
        hb = genuine.recv(3.0, until=lambda m: m.get_type() == "HEARTBEAT")[-1]
        assert hb.get_type() == "HEARTBEAT"
        assert not hb.base_mode & ARMED_BIT and hb.custom_mode == MODE_HOLD  # no ARM, no mode

        arm_frame = genuine.pack(_cmd(d, 400, 1))
        genuine.send(arm_frame)
        got = genuine.recv(5.0, until=_ack(400))
        assert got and _ack(400)(got[-1]) and got[-1].result == 0
        hb = genuine.recv(3.0, until=lambda m: m.get_type() == "HEARTBEAT")[-1]
        assert hb.base_mode & ARMED_BIT  # the genuine ARM took effect
        genuine.send(genuine.pack(_cmd(d, 400, 0)))
        got = genuine.recv(5.0, until=_ack(400))
        assert got and _ack(400)(got[-1]) and got[-1].result == 0
        hb = genuine.recv(3.0, until=lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED_BIT)[
            -1
        ]
        assert hb.get_type() == "HEARTBEAT" and not hb.base_mode & ARMED_BIT

        # 4. replay: the captured genuine ARM frame, re-sent (from the genuine peer's address)
        genuine.send(arm_frame)
        got = genuine.recv(1.5)
        assert not any(_ack(400)(m) for m in got)
        hbs = [m for m in got if m.get_type() == "HEARTBEAT"]
        assert hbs and not any(m.base_mode & ARMED_BIT for m in hbs)  # stays disarmed
        assert rogue.recv(0.2) == [] and rogue.rx_bytes == 0
    finally:
        for c in (rogue, wrong, genuine):
            c.close()
    plant.send_signal(signal.SIGTERM)
    plant.wait(timeout=10)

    ev = read_events(ev_path)
    stats = ev[-1]
    assert stats["ev"] == "stats"
    rej = stats["links"][0]["rejected"]
    # 4 unsigned, 4 wrong key + 1 poisoning frame, 4 MAVLink 1, 1 replay: exactly these
    assert rej == {"unsigned": 4, "bad_signature": 5, "mavlink1": 4, "replay": 1}, rej
    assert stats["setpoints"] == 0  # the forged setpoints never reached the simulation
    rejects = [e for e in ev if e["ev"] == "reject"]
    assert len(rejects) == 14
    by_reason: dict[str, set[int]] = {}
    for e in rejects:
        assert e["src"] == list(CTRL_IDS)
        by_reason.setdefault(e["reason"], set()).add(e["msgid"])
    assert by_reason["unsigned"] == {76, 54000} and by_reason["bad_signature"] == {76, 54000}
    assert by_reason["mavlink1"] == {76, 0} and by_reason["replay"] == {76}
    arms = [e for e in ev if e["ev"] == "arm"]
    assert [e["armed"] for e in arms] == [True, False]  # only the genuine ARM / DISARM


@pytest.mark.slow
def test_forged_telemetry_at_the_controller_rejected_flight_unchanged(procs: Procs, tmp_path: Path) -> None:
    """The controller's receiver, signing on, during a signed lockstep flight: a third party
    with the plant's ids (1:1) sends telemetry (HIGHRES_IMU, ODOMETRY, FT_SAMPLE, COMMAND_ACK)
    unsigned, signed with a wrong key and as MAVLink 1, a timestamp-poisoning ODOMETRY first, a
    replayed genuine frame, and unsigned HEARTBEATs (accepted by policy) that claim the
    autopilot left offboard and, from other ids, offer a different autopilot. Nothing reaches
    the controller, each is counted by reason, nothing is answered, the flight is unchanged."""
    _, key_file = _key(tmp_path)
    p1, p2 = free_port(), free_port()
    pt, ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--seed",
            "2",
            "--exit-after-flight",
            "--signing-key",
            str(key_file),
            "--peer",
            "245:190",
            "--tlog",
            str(pt),
        )
    )
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--seed",
            "2",
            "--duration",
            "3.0",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--tlog",
            str(ct),
            "--signing-key",
            str(key_file),
        )
    )
    assert wait_event(pt.with_name("plant.events.jsonl"), "arm", 60.0, armed=True) is not None
    time.sleep(0.2)  # the plant's tlog holds signed telemetry by now (flushed every 0.1 s)
    d = dialect.load()
    from bridge.mavlink.record import read_tlog

    genuine = next(
        f
        for _, f in read_tlog(pt)
        if f[0] == 0xFD
        and f[5] == 1
        and f[6] == 1
        and f[2] & S.IFLAG_SIGNED
        and int.from_bytes(f[7:10], "little") == 105
    )  # a signed HIGHRES_IMU
    rogue = Client(p2, None, ids=(1, 1))
    wrong = Client(p2, bytes(32), ids=(1, 1))
    other = Client(p2, None, ids=(7, 1))
    try:
        odo = d.MAVLink_odometry_message(
            10**9,
            1,
            8,
            5.0,
            5.0,
            -50.0,
            [1.0, 0, 0, 0],
            9.0,
            0,
            0,
            0,
            0,
            0,
            [math.nan] * 21,
            [math.nan] * 21,
            0,
            0,
            0,
        )
        forged = [
            d.MAVLink_highres_imu_message(10**9, 50.0, 0, 0, 3.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
            odo,
            d.MAVLink_ft_sample_message(10**9, [80.0, 0, 0], [0, 0, 0], 0, 1),
            d.MAVLink_command_ack_message(400, 0, 0, 0, 245, 190),
        ]
        plain = bytes(odo.pack(d.MAVLink(None, 1, 1)))
        rogue.send(S.sign_frame(bytes(32), plain, S.TS_MAX))  # poisoning: 2⁴⁸−1, wrong key
        for m in forged:
            rogue.send(rogue.pack(m))  # unsigned
            wrong.send(wrong.pack(m))  # wrong key
        for m in (forged[0], d.MAVLink_heartbeat_message(13, 12, 1 | 16, 3 << 16, 5, 3)):
            rogue.send(rogue.pack(m, mavlink1=True))  # MAVLink 1
        rogue.send(genuine)  # replay of a genuine signed frame
        # accepted unsigned by policy, but no autopilot's word with signing on: "left
        # offboard" (Position, failsafe) from the plant's ids, a new autopilot from 7:1
        for c in (rogue, other):
            c.send(c.pack(d.MAVLink_heartbeat_message(13, 12, 1 | 16 | 128, 3 << 16, 5, 3)))
        assert rogue.recv(0.5) == [] and wrong.recv(0.05) == [] and other.recv(0.05) == []
    finally:
        for c in (rogue, wrong, other):
            c.close()
    out, _ = ctrl.communicate(timeout=120)
    plant.wait(timeout=15)
    assert ctrl.returncode == 0, out
    assert rogue.rx_bytes == 0 and wrong.rx_bytes == 0 and other.rx_bytes == 0
    ev = read_events(ct.with_name("ctrl.events.jsonl"))
    stats = ev[-1]
    assert stats["ev"] == "stats"
    assert stats["rejected"] == {
        "unsigned": 4,
        "bad_signature": 5,
        "mavlink1": 2,
        "replay": 1,
        # the HEARTBEAT from 7:1 after the controller locked onto 1:1
        "foreign_sender": 1,
    }, stats["rejected"]
    assert not any(e["ev"] == "fault" for e in ev)  # no "left_offboard"
    assert [e["peer"] for e in ev if e["ev"] == "peer"] == [[1, 1]]
    ref = run_wire(
        RunSpec(task="unconstrained", level="jerk", duration_s=3.0, seed=2), codec=True
    ).metrics.to_dict()
    got = read_metrics(tmp_path)
    assert got["steps"] == 3000
    assert_same_flight(got, ref)
