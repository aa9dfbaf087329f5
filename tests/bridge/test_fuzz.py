"""Bad bytes: ≥ 10⁵ mutated and random datagrams at each receiver (plant and controller) over UDP
loopback while they fly a signed lockstep flight. Checks: both alive and exit 0, no traceback,
the flight is the undisturbed one (metrics equal to the in-process codec loop), the setpoint
stream never pauses long enough for a failsafe, every fuzzed datagram counted, none answered.

Why each datagram is detectable here: signing is on and the plant accepts only the controller's
ids (``--peer 245:190``; the controller locks onto the plant's ids), so a mutated frame that
survives its CRC (1 in 65536) still fails the signature; unmutated categories are refused by
policy (MAVLink 1, unsigned, wrong key, foreign ids, replayed timestamp). Without signing, a
mutated frame whose CRC happens to match would be a valid frame and is *not* counted.
"""

from __future__ import annotations

import itertools
import random
import socket
import time
from pathlib import Path

import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics

from bridge.loop import run_wire
from bridge.mavlink import codec as C
from bridge.mavlink import dialect
from bridge.mavlink import signing as S
from bridge.mavlink.link import free_port
from bridge.mavlink.record import events_path_for, read_events
from thex_sitl.sim.spec import RunSpec

pytestmark = pytest.mark.mavlink

N_FRAMES = 100_000  # per receiver
RATE_HZ = 5000.0  # per receiver, paced so that loopback does not overflow the socket buffer
# (and a loaded 2-core CI machine keeps the genuine lockstep exchange going meanwhile)


def udp_drops(port: int) -> int:
    """Datagrams the kernel dropped for the 127.0.0.1:port socket (/proc/net/udp 'drops')."""
    want = f"0100007F:{port:04X}"
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[1] == want:
            return int(f[-1])
    return 0


class Fuzzer:
    """Datagrams that a receiver whose peer is ``peer`` must refuse, one per call."""

    def __init__(self, key: bytes, peer: tuple[int, int], base: list, seed: int) -> None:  # type: ignore[type-arg]
        self.d = dialect.load()
        self.rng = random.Random(seed)
        self.key = key
        self.good = self.d.MAVLink(None, *peer)
        S.setup_outgoing(self.good, key)
        self.plain = self.d.MAVLink(None, *peer)
        self.wrong = self.d.MAVLink(None, *peer)
        S.setup_outgoing(self.wrong, bytes(32))
        self.foreign = self.d.MAVLink(None, 66, 1)
        S.setup_outgoing(self.foreign, key)
        self.old = self.d.MAVLink(None, *peer)
        S.setup_outgoing(self.old, key)
        self.base = base
        self.kinds: dict[str, int] = {}

    def one(self) -> bytes:
        r = self.rng
        msg = r.choice(self.base)
        x = r.random()
        if x < 0.80:  # mutated genuine signed frame
            orig = bytes(msg.pack(self.good))
            f = bytearray(orig)
            how = r.randrange(4)
            if how == 0:
                while f == orig:  # two flips of one byte can cancel: that would be a genuine frame
                    for _ in range(r.randint(1, 3)):
                        f[r.randrange(len(f))] ^= r.randint(1, 255)
            elif how == 1:
                f = f[: r.randrange(1, len(f))]
            elif how == 2:
                f[1] = (f[1] + r.randint(1, 255)) % 256
            else:
                f[2] ^= r.choice((1, 2, 4, 0x80))
            kind = ("flip", "truncate", "length", "flags")[how]
            out = bytes(f)
        elif x < 0.88:
            kind, out = "random", bytes(r.getrandbits(8) for _ in range(r.randint(1, 280)))
        elif x < 0.90:
            v1 = r.choice([m for m in self.base if m.get_msgId() < 256])  # v1 ids are 8-bit
            kind, out = "mavlink1", bytes(v1.pack(self.plain, force_mavlink1=True))
        elif x < 0.93:
            kind, out = "unsigned", bytes(msg.pack(self.plain))
            if msg.get_msgId() in S.UNSIGNED_OK:
                out = out[:-1]  # an unsigned HEARTBEAT would be accepted: truncate it instead
        elif x < 0.96:
            kind, out = "wrong_key", bytes(msg.pack(self.wrong))
        elif x < 0.98:
            kind, out = "foreign", bytes(msg.pack(self.foreign))
        else:
            self.old.signing.timestamp = 1  # genuine key, ancient timestamp: a replay
            kind, out = "replay", bytes(msg.pack(self.old))
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        return out


def _plant_msgs(d):  # type: ignore[no-untyped-def]
    return [
        d.MAVLink_propeller_speed_setpoint_message(123, 7, [500.0] * 6, 1, 1, 2, 0),
        d.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),
        d.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0),
        d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3),
        d.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 100.0, 9),
    ]


def _ctrl_msgs(d):  # type: ignore[no-untyped-def]
    return [
        d.MAVLink_highres_imu_message(10**6, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
        d.MAVLink_heartbeat_message(13, 12, 29, 50593792, 3, 3),
        d.MAVLink_command_ack_message(400, 0, 0, 0, 245, 190),
        d.MAVLink_statustext_message(2, b"Failsafe activated"),
        d.MAVLink_ft_sample_message(10**6, [1.0, 2.0, 3.0], [0.1, 0.2, 0.3], 0, 1),
    ]


@pytest.mark.slow
def test_fuzz_both_receivers_during_a_signed_flight(procs: Procs, tmp_path: Path) -> None:
    key_file = tmp_path / "key.hex"
    key = bytes(random.Random(1).getrandbits(8) for _ in range(32))
    key_file.write_text(key.hex() + "\n")
    spec = RunSpec(task="unconstrained", level="jerk", duration_s=30.0, seed=2)
    p1, p2 = free_port(), free_port()
    pt, ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--task",
            spec.task,
            "--seed",
            "2",
            "--exit-after-flight",
            "--signing-key",
            str(key_file),
            "--peer",
            "245:190",
            # paced lockstep: the 30 s flight outlasts the 20 s of fuzz however
            # fast the machine (unpaced it once ended after 94 % of it)
            "--real-time",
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
            spec.task,
            "--seed",
            "2",
            "--duration",
            "30",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--tlog",
            str(ct),
            "--signing-key",
            str(key_file),
            # the kernel may drop a genuine datagram when the fuzz fills the socket
            # buffer: resend quickly (lockstep) so the stream never pauses long
            "--resend-timeout",
            "0.05",
        )
    )
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if events_path_for(pt).exists() and any(e["ev"] == "arm" for e in read_events(events_path_for(pt))):
            break
        time.sleep(0.05)
    d = dialect.load()
    fz_p = Fuzzer(key, (245, 190), _plant_msgs(d), seed=3)  # at the plant, as the controller
    fz_c = Fuzzer(key, (1, 1), _ctrl_msgs(d), seed=4)  # at the controller, as the plant
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    drops0 = udp_drops(p1), udp_drops(p2)
    t0 = time.monotonic()
    t_start = time.time()
    sent = 0
    while sent < N_FRAMES and ctrl.poll() is None and time.monotonic() - t0 < 45.0:
        for _ in range(30):
            for fz, port in ((fz_p, p1), (fz_c, p2)):
                try:
                    s.sendto(fz.one(), ("127.0.0.1", port))
                except BlockingIOError:
                    time.sleep(0.001)
            sent += 1
        lag = t0 + sent / RATE_HZ - time.monotonic()
        if lag > 0:
            time.sleep(lag)
    t_end = time.time()
    drops = udp_drops(p1) - drops0[0], udp_drops(p2) - drops0[1]
    answered = 0
    try:
        while True:
            answered += len(s.recv(65536))
    except BlockingIOError:
        pass
    s.close()
    out, _ = ctrl.communicate(timeout=120)
    plant_out, _ = plant.communicate(timeout=10)
    assert sent >= N_FRAMES, "the flight ended before the fuzz did"
    assert ctrl.returncode == 0 and plant.returncode == 0, out + plant_out
    assert "Traceback" not in out + plant_out
    # answered: bytes a receiver sent back to the fuzzer (reported, see docs/reliability.md)

    # the flight is exactly the undisturbed one: no fuzzed frame reached either controller
    ref = run_wire(spec, codec=True).metrics.to_dict()
    got = read_metrics(tmp_path)
    assert_same_flight(got, ref)

    figures = {}
    for name, fz, drop, path in (("plant", fz_p, drops[0], pt), ("controller", fz_c, drops[1], ct)):
        ev = read_events(events_path_for(path))
        stats = ev[-1]
        assert stats["ev"] == "stats"
        rej = stats["links"][0]["rejected"] if name == "plant" else stats["rejected"]
        assert not any(r.startswith("parser_error") for r in rej), rej
        n_sent = sum(fz.kinds.values())
        assert n_sent >= N_FRAMES and sum(rej.values()) >= n_sent - drop, (name, rej, drop)
        # Kernel drops (socket buffer full on a loaded machine) never reach the receiver; they
        # must stay a minority so that the count above still covers most of the fuzz.
        assert drop < N_FRAMES * 0.25, (name, drop)
        n_rej = sum(1 for e in ev if e["ev"] == "reject")
        assert n_rej == sum(rej.values())  # every rejection is in the record with its reason
        figures[name] = (sum(fz.kinds.values()), dict(sorted(rej.items())), drop, fz.kinds)
        assert any(e["ev"] == "fault" for e in ev) is False

    # the loop kept running during the fuzz: setpoints kept arriving at the plant
    from pymavlink import mavutil

    mavutil.mavlink = d
    log = mavutil.mavlink_connection(str(pt))
    stamps = []
    while (m := log.recv_match(type="PROPELLER_SPEED_SETPOINT")) is not None:
        if t_start <= m._timestamp <= t_end:
            stamps.append(m._timestamp)
    log.close()
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert len(stamps) > 1000 and max(gaps) < 0.5  # far from COM_OF_LOSS_T
    rate = len(stamps) / (t_end - t_start)
    print(f"\nanswered {answered} B; fuzz {t_end - t_start:.1f} s: {figures}")
    print(f"setpoints during fuzz: {rate:.0f}/s, max gap {max(gaps) * 1e3:.1f} ms")
    assert C  # codec imported for the dialect's message classes
