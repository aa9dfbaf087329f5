"""Bad payloads at every Zenoh receiver: the FT subscriber and PX4's sensor_combined /
vehicle_odometry / vehicle_attitude (:mod:`bridge.zenoh.rx` gates).

Burst tests: a real Zenoh session on loopback TCP, ≥ 10⁵ fuzzed payloads per key interleaved
with the genuine stream (ten per genuine sample, ~10× a 1 kHz sensor's rate and above the flood
threshold), all from one session with ``CongestionControl.BLOCK`` so nothing is dropped and
each genuine sample reaches the receiver before the payloads derived from it. Every fuzzed
payload must be refused: mutations never touch a timestamp (so a mutated sample is at best a
stale copy), timestamps are rewritten only into the past, the far future or below zero, and
replays are of older samples. Checks: every payload counted (``received`` = genuine + fuzzed,
``accepted`` = genuine, ``sum(rejected)`` = fuzzed, a detail per rejection), the genuine samples
arrive in order and unchanged, no decoder exception, the receiver still runs. In-flight tests
(smaller interleaved sets): the FT stream of a lockstep SITL flight (processes), and a PX4
stand-in closed loop; both equal to the undisturbed flight.
"""

from __future__ import annotations

import math
import os
import queue
import random
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics, wait_event

from bridge.mavlink.link import free_port
from bridge.mavlink.record import events_path_for, read_events
from bridge.px4 import cdr
from bridge.px4 import payloads as P
from bridge.px4 import zenoh_px4 as Z
from bridge.zenoh import ft as zenoh_ft
from bridge.zenoh import rx as zenoh_rx

N_FUZZ = 100_000  # per key (burst tests)
PER_GENUINE = 10  # fuzzed payloads after each genuine sample


# ---------------------------------------------------------------------- the fuzzer
@dataclass(frozen=True)
class Layout:
    """Where a payload of one key keeps its timestamps and its float values."""

    stamp_spans: tuple[tuple[int, int], ...]  # byte ranges never mutated
    set_stamp: Callable[[bytearray, int], None]  # rewrite every timestamp (µs)
    floats: tuple[int, ...]  # byte offsets of value fields
    float_fmt: str  # "<d" or "<f"
    header_strict: bool  # the options bytes 2..3 are checked too
    frame_id: bool = False  # a WrenchStamped (frame_id length at byte 12)


def _ft_set_stamp(b: bytearray, t_us: int) -> None:
    sec, us = divmod(t_us, 1_000_000)
    struct.pack_into("<iI", b, 4, sec, us * 1000)


FT = Layout(((4, 12),), _ft_set_stamp, tuple(range(-48, 0, 8)), "<d", True, True)


def _px4(topic: str, fields: tuple[str, ...]) -> Layout:
    lay = cdr.LAYOUTS[topic]
    stamps = [n for n in ("timestamp", "timestamp_sample") if any(f.name == n for f in lay.fields)]
    spans = tuple((4 + lay.offset(n), 4 + lay.offset(n) + 8) for n in stamps)

    def set_stamp(b: bytearray, t_us: int) -> None:
        for a, _ in spans:
            struct.pack_into("<Q", b, a, t_us)

    floats = []
    for name in fields:
        f = next(f for f in lay.fields if f.name == name)
        floats += [4 + lay.offset(name) + 4 * i for i in range(f.count)]
    return Layout(spans, set_stamp, tuple(floats), "<f", False)


PX4_LAYOUTS = {
    "sensor_combined": _px4("sensor_combined", ("gyro_rad", "accelerometer_m_s2")),
    "vehicle_odometry": _px4("vehicle_odometry", ("position", "q", "velocity", "angular_velocity")),
    "vehicle_attitude": _px4("vehicle_attitude", ("q",)),
}


class Fuzzer:
    """Payloads a receiver that has seen the genuine samples given to ``genuine`` must refuse."""

    KINDS = (
        "flip",
        "truncate",
        "extend",
        "header",
        "nonfinite",
        "past",
        "future",
        "negative",
        "replay",
        "random",
        "random_header",
        "oversized",
        "frame_id_len",
        "frame_id_name",
    )

    def __init__(self, layout: Layout, seed: int) -> None:
        self.lay = layout
        self.rng = random.Random(seed)
        self.history: list[tuple[bytes, int]] = []  # distinct genuine samples (payload, µs)
        self.kinds: dict[str, int] = {}

    def genuine(self, payload: bytes, t_us: int) -> None:
        if not self.history or self.history[-1][1] != t_us:
            self.history.append((payload, t_us))
            del self.history[:-50]

    def one(self) -> bytes:
        r, lay = self.rng, self.lay
        kinds = self.KINDS if lay.frame_id else (*self.KINDS[:-3], "oversized")
        kind = r.choice(kinds)
        if kind == "replay" and len(self.history) < 2:
            kind = "flip"
        if kind in ("past", "negative") and self.history[-1][1] == 0:
            kind = "truncate"  # nothing is older than a first sample at t = 0
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        orig, t_new = self.history[-1 if kind != "replay" else r.randrange(len(self.history) - 1)]
        if kind not in ("replay", "random", "random_header", "oversized"):
            orig = r.choice(self.history)[0]
        b = bytearray(orig)
        if kind == "flip":  # 1-3 bytes anywhere but in a timestamp
            keep = [i for i in range(len(b)) if not any(a <= i < e for a, e in lay.stamp_spans)]
            while b == orig:
                for _ in range(r.randint(1, 3)):
                    b[r.choice(keep)] ^= r.randint(1, 255)
        elif kind == "truncate":
            b = b[: r.randrange(len(b))]
        elif kind == "extend":
            b += bytes(r.getrandbits(8) for _ in range(r.randint(1, 300)))
        elif kind == "header":
            i = r.randrange(4 if lay.header_strict else 2)
            b[i] ^= r.randint(1, 255)
        elif kind == "nonfinite":
            v = r.choice((math.nan, math.inf, -math.inf, 1e30, -1e30))
            struct.pack_into(lay.float_fmt, b, r.choice(lay.floats) % len(b), v)
        elif kind in ("past", "future", "negative"):
            t = self.history[-1][1]
            if kind == "past":
                t -= r.randint(1, t)
            elif kind == "future":
                t += r.randint(1_000_001, 10**11)
            else:
                t = -r.randint(1_000_000, 10**9)
            if t < 0 and not lay.frame_id:
                t = 0  # an unsigned stamp cannot be negative: 0 is in the past
            lay.set_stamp(b, t)
        elif kind == "random":
            b = bytearray(r.getrandbits(8) for _ in range(r.randint(0, 400)))
        elif kind == "random_header":
            b = bytearray(b"\x00\x01\x00\x00" + bytes(r.getrandbits(8) for _ in range(r.randint(0, 400))))
        elif kind == "oversized":
            b = bytearray(orig) + bytes(r.randint(300, 20_000))
        elif kind == "frame_id_len":
            struct.pack_into("<I", b, 12, r.choice((0, r.randint(257, 2**32 - 1))))
        elif kind == "frame_id_name":
            name = r.choice(("thex_fu", "base_lnk", "ft_sensor"))
            b = bytearray(zenoh_ft.encode_wrench_stamped(t_new * 1e-6, [0.0] * 6, name))
        return bytes(b)


# ---------------------------------------------------------------------- unit: the gates
def test_time_gate_back_repeat_jump_and_resync() -> None:
    now = [0.0]
    g = zenoh_rx.TimeGate(clock=lambda: now[0])
    assert g.check(1000) is None
    assert g.check(1000) == "timestamp_repeat" and g.check(999) == "timestamp_back"
    assert g.check(1000 + 1_000_001) == "timestamp_jump" and g.check(-1) == "bad_timestamp"
    assert g.check(2000) is None and g.last_us == 2000
    # one forged far-future sample accepted first does not lock the genuine stream out: after
    # 20 consistent refused samples spanning 20 ms the gate follows the genuine timeline
    g = zenoh_rx.TimeGate(clock=lambda: now[0])
    assert g.check(10**12) is None
    for k in range(19):
        now[0] += 0.0011
        assert g.check(5000 + k * 1000) == "timestamp_back"
    now[0] += 0.0011  # 20 samples over 20.9 ms
    assert g.check(5000 + 19 * 1000) is None and g.resyncs == 1
    assert g.check(5000 + 20 * 1000) is None
    # forged samples interleaved with a live genuine stream never move it, however many
    g = zenoh_rx.TimeGate(clock=lambda: now[0])
    for k in range(200):
        now[0] += 0.001
        assert g.check(10**6 + k * 1000) is None  # genuine, 1 kHz
        for j in range(30):  # a consistent forged timeline 10 s ahead, 30 per genuine sample
            assert g.check(11 * 10**6 + (k * 30 + j) * 10) == "timestamp_jump"
    assert g.resyncs == 0


def _ft(t_s: float, ft: Any = (1.0, 2.0, 3.0, 0.1, 0.2, 0.3), fid: str = "thex_ft") -> bytes:
    return zenoh_ft.encode_wrench_stamped(t_s, ft, fid)


BAD_FT = {
    "issue_17_five_bytes": (b"\x00\x01\x00\x00\xff", "truncated"),
    "empty": (b"", "truncated"),
    "big_endian": (b"\x00\x00" + _ft(1.0)[2:], "bad_encapsulation"),
    "options_set": (b"\x00\x01\x00\x01" + _ft(1.0)[4:], "bad_encapsulation"),
    "absurd_frame_id_len": (_ft(1.0)[:12] + struct.pack("<I", 2**31) + _ft(1.0)[16:], "bad_frame_id"),
    "frame_id_len_past_end": (_ft(1.0)[:12] + struct.pack("<I", 200) + _ft(1.0)[16:], "truncated"),
    "frame_id_not_nul": (_ft(1.0).replace(b"thex_ft\x00", b"thex_ftX"), "bad_frame_id"),
    "frame_id_not_utf8": (_ft(1.0).replace(b"thex_ft", b"thex_\xff\xfe"), "bad_frame_id"),
    "other_frame": (_ft(1.0, fid="base_lnk"), "wrong_frame_id"),
    "trailing_bytes": (_ft(1.0) + b"\x00" * 8, "bad_length"),
    "oversized": (_ft(1.0) + bytes(10_000), "oversized"),
    "nan": (_ft(1.0, (math.nan, 0, 0, 0, 0, 0)), "non_finite"),
    "inf": (_ft(1.0, (0, 0, 0, 0, 0, -math.inf)), "non_finite"),
    "huge": (_ft(1.0, (1e9, 0, 0, 0, 0, 0)), "out_of_range"),
    "nanosec_overflow": (_ft(1.0)[:8] + struct.pack("<I", 2_000_000_000) + _ft(1.0)[12:], "bad_timestamp"),
}


@pytest.mark.parametrize("case", list(BAD_FT))
def test_ft_gate_refuses_each_malformed_payload_by_reason(case: str) -> None:
    payload, reason = BAD_FT[case]
    g = zenoh_ft.ft_gate()
    assert g.feed(_ft(0.5)) is not None
    assert g.feed(payload) is None
    assert g.counters()["rejected"] == {reason: 1}
    assert g.feed(_ft(0.501)) is not None and g.out.qsize() == 2
    assert [r["reason"] for r in g.take_rejects()] == [reason]


def test_ft_gate_stale_future_and_duplicate() -> None:
    g = zenoh_ft.ft_gate()
    assert g.feed(_ft(10.0)) is not None
    assert g.feed(_ft(10.0)) is None and g.duplicates == 1  # the same bytes: a lockstep repeat
    for p in (_ft(10.0, (9, 9, 9, 9, 9, 9)), _ft(9.0), _ft(1e6), _ft(-3.0)):
        assert g.feed(p) is None
    assert g.counters()["rejected"] == {
        "timestamp_repeat": 1,
        "timestamp_back": 1,
        "timestamp_jump": 1,
        "bad_timestamp": 1,
    }


def test_px4_gates_refuse_nan_bad_quaternion_and_frames() -> None:
    imu, odo, att = Z.px4_gates()
    assert imu.feed(P.encode_sensor_combined(1000, (0, 0, 9.81), (0, 0, 0))) is not None
    assert imu.feed(P.encode_sensor_combined(2000, (0, 0, math.nan), (0, 0, 0))) is None
    assert imu.feed(P.encode_sensor_combined(3000, (0, 0, 9.81), (1e6, 0, 0))) is None
    ok = P.encode_odometry(1000, (1, 2, 3), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0))
    assert odo.feed(ok) is not None
    assert odo.feed(P.encode_odometry(2000, (1, 2, 3), (0, 0, 0), (0, 0, 0, 0), (0, 0, 0))) is None
    bad_frame = bytearray(P.encode_odometry(3000, (1, 2, 3), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0)))
    bad_frame[4 + cdr.VEHICLE_ODOMETRY.offset("pose_frame")] = 9
    assert odo.feed(bytes(bad_frame)) is None
    assert odo.feed(ok[:30]) is None and odo.feed(ok + bytes(300)) is None
    q = cdr.VEHICLE_ATTITUDE.encode({"timestamp": 5, "timestamp_sample": 5, "q": (2, 0, 0, 0)})
    assert att.feed(q) is None
    assert imu.counters()["rejected"] == {"non_finite": 1, "out_of_range": 1}
    assert odo.counters()["rejected"] == {"bad_quaternion": 1, "bad_frame": 1, "truncated": 1, "oversized": 1}
    assert att.counters()["rejected"] == {"bad_quaternion": 1}


# ---------------------------------------------------------------------- sessions
def _tcp() -> str:
    return f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"


def _ft_pair(tmp_path: Path) -> tuple[Any, zenoh_ft.FtSubscriber, int]:
    """A listening session standing in for the FT node, and the real FtSubscriber."""
    port = free_port(socket.SOCK_STREAM)
    os.environ["THEX_ZENOH_PORT"] = str(port)
    try:
        node = zenoh_ft.FtPublisher()
        sub = zenoh_ft.FtSubscriber(warn=lambda text: None)
    finally:
        del os.environ["THEX_ZENOH_PORT"]
    return node, sub, port


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _settled(count: Callable[[], int], quiet_s: float = 0.3, timeout_s: float = 5.0) -> int:
    """``count()`` once it has not changed for ``quiet_s``."""
    last, t_change = count(), time.monotonic()
    deadline = t_change + timeout_s
    while time.monotonic() - t_change < quiet_s and time.monotonic() < deadline:
        time.sleep(0.01)
        now = count()
        if now != last:
            last, t_change = now, time.monotonic()
    return last


def _until_delivered(
    pub: Any, sub_queue: queue.Queue[Any], payload: Callable[[int], bytes], timeout_s: float = 10.0
) -> int:
    """Publish genuine samples until one arrives (the subscription has propagated); how many."""
    k = 0
    deadline = time.monotonic() + timeout_s
    while sub_queue.empty():
        assert time.monotonic() < deadline, "no sample ever arrived"
        pub.put(payload(k))
        k += 1
        time.sleep(0.02)
    return k


@pytest.mark.zenoh
def test_issue_17_five_byte_payload_then_valid_samples_all_arrive(tmp_path: Path) -> None:
    node, sub, _ = _ft_pair(tmp_path)
    try:
        got: list[Any] = []
        n0 = _until_delivered(node.pub, sub.queue, lambda k: _ft(1.0 + k * 1e-3))
        # the stragglers of the warm-up: those sent before the subscription had propagated may
        # arrive or not (seen once: not all did); count from where the gate settles
        _wait(lambda: sub.gate.received == n0, 5.0)
        n0 = _settled(lambda: sub.gate.received)
        while not sub.queue.empty():
            got.append(sub.queue.get_nowait())
        node.pub.put(b"\x00\x01\x00\x00\xff")  # the payload of the issue
        want = [(round((2.0 + k * 1e-3) * 1e6), (float(k),) * 6) for k in range(50)]
        for t_us, ft in want:
            node.publish(t_us * 1e-6, ft)
        assert _wait(lambda: sub.gate.received == n0 + 51, 10.0)
        while not sub.queue.empty():
            got.append(sub.queue.get_nowait())
        assert got[-50:] == want  # every valid sample after the bad one, in order
        assert sub.gate.counters()["rejected"] == {"truncated": 1}
        assert sub.thread.is_alive()
    finally:
        node.close()
        sub.close()


def _burst(
    pub_genuine: Any,
    pub_fuzz: Any,
    fuzzer: Fuzzer,
    genuine: Callable[[int], tuple[bytes, int]],
    k0: int,
    n_fuzz: int,
    gates: list[zenoh_rx.SampleGate],
) -> tuple[int, int, int, float]:
    """Genuine sample k, then PER_GENUINE fuzzed payloads, until n_fuzz; (genuine, fuzz,
    rejection details taken from the gates meanwhile, s)."""
    sent_g = sent_f = 0
    details = 0
    t0 = time.perf_counter()
    k = k0
    while sent_f < n_fuzz:
        payload, t_us = genuine(k)
        pub_genuine.put(payload)
        fuzzer.genuine(payload, t_us)
        sent_g += 1
        k += 1
        for _ in range(PER_GENUINE):
            pub_fuzz.put(fuzzer.one())
        sent_f += PER_GENUINE
        if sent_g % 500 == 0:
            details += sum(len(g.take_rejects()) for g in gates)
    return sent_g, sent_f, details, time.perf_counter() - t0


def _check_counts(gate: zenoh_rx.SampleGate, n_genuine: int, n_fuzz: int, n_details: int) -> None:
    """Every payload counted: the genuine ones accepted, each fuzzed one refused (with its
    detail in the record), no decoder exception, the burst seen as a flood, no resync."""
    c = gate.counters()
    assert c["accepted"] == n_genuine and c["duplicates"] == 0, c
    assert sum(c["rejected"].values()) == n_fuzz, c
    assert not any(r.startswith(("decode_error", "gate_error")) for r in c["rejected"]), c
    assert c["received"] == c["accepted"] + sum(c["rejected"].values())
    assert n_details + c["details_dropped"] == n_fuzz
    assert c["floods"] >= 1 and c["resyncs"] == 0, c


@pytest.mark.zenoh
@pytest.mark.slow
def test_fuzz_ft_subscriber_burst(tmp_path: Path) -> None:
    import zenoh

    node, sub, _ = _ft_pair(tmp_path)
    try:
        fast = node.session.declare_publisher(
            zenoh_ft.DEFAULT_KEY, congestion_control=zenoh.CongestionControl.BLOCK
        )
        n0 = _until_delivered(fast, sub.queue, lambda k: _ft((1_000_000 + 1000 * k) * 1e-6))
        assert _wait(lambda: sub.gate.received == n0, 5.0)
        base = sub.gate.counters()
        assert base["rejected"] == {} and base["accepted"] == n0
        while not sub.queue.empty():
            sub.queue.get_nowait()
        fz = Fuzzer(FT, seed=17)
        rng = np.random.default_rng(3)
        values = [tuple(float(x) for x in rng.normal(0, 5, 6)) for _ in range(1000)]

        def genuine(k: int) -> tuple[bytes, int]:  # the warm-up's timeline, continued
            t_us = 1_000_000 + 1000 * k
            return _ft(t_us * 1e-6, values[k % 1000]), t_us

        n_g, n_f, details, dt = _burst(fast, fast, fz, genuine, n0, N_FUZZ, [sub.gate])
        assert _wait(lambda: sub.gate.received == n0 + n_g + n_f, 60.0), sub.gate.counters()
        got = []
        while not sub.queue.empty():
            got.append(sub.queue.get_nowait())
        assert got == [(1_000_000 + 1000 * k, values[k % 1000]) for k in range(n0, n0 + n_g)]
        _check_counts(sub.gate, n0 + n_g, n_f, details + len(sub.gate.take_rejects()))
        c = sub.gate.counters()
        assert set(c["rejected"]) >= {
            "truncated",
            "bad_length",
            "bad_encapsulation",
            "bad_frame_id",
            "wrong_frame_id",
            "oversized",
            "non_finite",
            "out_of_range",
            "timestamp_back",
            "timestamp_repeat",
            "timestamp_jump",
            "bad_timestamp",
        }, c
        assert sub.thread.is_alive()
        t_next = 1_000_000 + 1000 * (n0 + n_g)
        node.publish(t_next * 1e-6, (1.0,) * 6)  # and the receiver still works
        assert sub.queue.get(timeout=5.0) == (t_next, (1.0,) * 6)
        # the fuzzer's samples carry no source info: a second publisher, warned once
        assert "unidentified" in sub.publishers() and len(sub.take_warnings()) == 1
        print(
            f"\nFT burst: {n_f} fuzzed + {n_g} genuine in {dt:.1f} s "
            f"({(n_f + n_g) / dt:.0f}/s); rejected {dict(sorted(c['rejected'].items()))}"
        )
    finally:
        node.close()
        sub.close()


def _px4_genuine(topic: str, t_us: int, k: int) -> bytes:
    a = 0.01 * (k % 100)
    if topic == "sensor_combined":
        return P.encode_sensor_combined(t_us, (a, -a, 9.81), (0.1 * a, 0.0, -0.2 * a))
    q = (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))
    if topic == "vehicle_odometry":
        return P.encode_odometry(t_us, (1.0, 2.0 + a, 3.0), (a, 0.0, -a), q, (0.0, a, 0.0))
    return cdr.VEHICLE_ATTITUDE.encode({"timestamp": t_us, "timestamp_sample": t_us, "q": C_q_ned(q)})


def C_q_ned(q_WB: Any) -> Any:
    from bridge.mavlink import codec as C

    return C.q_wb_to_ned_frd(q_WB)


def _px4_source(loc: str) -> tuple[Any, Any, Z.Px4TelemetrySource]:
    ctrl = Z.open_session(loc, "listen")
    px4 = Z.open_session(loc, "connect")  # PX4's zenoh-pico is the client
    return ctrl, px4, Z.Px4TelemetrySource(ctrl)


@pytest.mark.zenoh
@pytest.mark.slow
def test_fuzz_px4_telemetry_source_burst() -> None:
    import zenoh

    ctrl, px4, src = _px4_source(_tcp())
    try:
        pubs = {
            t: px4.declare_publisher(Z.KEY_OUT + t, congestion_control=zenoh.CongestionControl.BLOCK)
            for t in Z.PUB_TOPICS
        }
        gates = {g.key.rsplit("/", 1)[-1]: g for g in src.gates}
        n0 = 0
        deadline = time.monotonic() + 10.0
        while not all(g.accepted for g in gates.values()):  # the subscriptions have propagated
            assert time.monotonic() < deadline
            for t, p in pubs.items():
                p.put(_px4_genuine(t, 1_000_000 + 1000 * n0, n0))
            n0 += 1
            time.sleep(0.02)
        # the first few may precede a route (one wildcard subscriber now: it appears at once for
        # all topics, so the count lost before it differs per run): settle, then count from here
        assert _wait(lambda: all(g.received >= 1 for g in gates.values()), 5.0)
        time.sleep(0.5)
        n_rx0 = {t: g.received for t, g in gates.items()}
        n_ok0 = {t: g.accepted for t, g in gates.items()}
        while not src.queue.empty():
            src.queue.get_nowait()
        figures = {}
        for t, p in pubs.items():
            fz = Fuzzer(PX4_LAYOUTS[t], seed=Z.PUB_TOPICS.index(t) + 30)
            n_g, n_f, details, dt = _burst(
                p,
                p,
                fz,
                lambda k, t=t: (_px4_genuine(t, 1_000_000 + 1000 * k, k), 1_000_000 + 1000 * k),
                n0,
                N_FUZZ,
                src.gates,
            )
            g = gates[t]
            assert _wait(lambda g=g, n=n_rx0[t] + n_g + n_f: g.received == n, 60.0), g.counters()
            _check_counts(g, n_ok0[t] + n_g, n_f, details + len(g.take_rejects()))
            figures[t] = (n_f, round((n_f + n_g) / dt), dict(sorted(g.counters()["rejected"].items())))
        # the genuine samples, decoded as the controller sees them, in order per topic
        got: dict[str, list[Any]] = {t: [] for t in Z.PUB_TOPICS}
        while not src.queue.empty():
            kind, s = src.queue.get_nowait()
            got[kind].append(s)
        for t in Z.PUB_TOPICS:
            dec = {
                "sensor_combined": P.decode_sensor_combined,
                "vehicle_odometry": P.decode_odometry,
                "vehicle_attitude": P.decode_attitude,
            }[t]
            want = [dec(_px4_genuine(t, 1_000_000 + 1000 * k, k)) for k in range(n0, n0 + len(got[t]))]
            assert len(got[t]) == N_FUZZ // PER_GENUINE and got[t] == want, t
        assert set(figures["vehicle_odometry"][2]) >= {
            "truncated",
            "bad_encapsulation",
            "oversized",
            "non_finite",
            "bad_frame",
            "timestamp_back",
            "timestamp_jump",
            "bad_quaternion",
        }
        print(f"\nPX4 bursts (fuzzed, payloads/s, rejected): {figures}")
    finally:
        src.close()
        ctrl.close()
        px4.close()


# ---------------------------------------------------------------------- during a flight
FLIGHT = ["--task", "push-and-slide", "--level", "jerk", "--duration", "4.5", "--seed", "3", "--ft", "zenoh"]
FUZZ_RATE_HZ = 4000.0  # 4 payloads per simulated 1 kHz FT sample, above the flood threshold


def _ft_flight(procs: Procs, tmp: Path, fuzz: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """A lockstep FT-over-Zenoh flight (plant + controller); with ``fuzz``, a third session (a
    client of the plant's listener, as any local process could be) publishes mutated copies of
    the genuine samples it receives, random and stale payloads, paced, from arming until 4.0 s
    of simulated time."""
    import zenoh

    tmp.mkdir(exist_ok=True)
    zport = free_port(socket.SOCK_STREAM)
    os.environ["THEX_ZENOH_PORT"] = str(zport)
    try:
        p1, p2 = free_port(), free_port()
        pt, ct = tmp / "plant.tlog", tmp / "ctrl.tlog"
        plant = procs.start(
            cli(
                "plant",
                "--link",
                f"udp:127.0.0.1:{p1}:{p2}",
                "--quiet",
                "--exit-after-flight",
                "--tlog",
                str(pt),
                *FLIGHT,
            )
        )
        ctrl = procs.start(
            cli(
                "controller",
                "--connect",
                f"udp:127.0.0.1:{p2}",
                "--quiet",
                "--out",
                str(tmp),
                "--no-plots",
                "--tlog",
                str(ct),
                *FLIGHT,
            )
        )
    finally:
        del os.environ["THEX_ZENOH_PORT"]
    info: dict[str, Any] = {"sent": 0}
    if fuzz:
        assert wait_event(events_path_for(pt), "arm", 60.0, armed=True) is not None
        cfg = zenoh.Config.from_json5(zenoh_ft.LOOPBACK_CONFIG.read_text())
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{zport}"]')
        s = zenoh.open(cfg)
        seen: queue.Queue[bytes] = queue.Queue()
        sub = s.declare_subscriber(
            zenoh_ft.DEFAULT_KEY,  # the genuine samples, not its own
            lambda x: seen.put(bytes(x.payload.to_bytes())),
            allowed_origin=zenoh.Locality.REMOTE,
        )
        pub = s.declare_publisher(zenoh_ft.DEFAULT_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        fz = Fuzzer(FT, seed=5)
        t0 = time.monotonic()
        try:
            while ctrl.poll() is None and time.monotonic() - t0 < 60.0:
                while not seen.empty():
                    b = seen.get_nowait()
                    fz.genuine(b, round(zenoh_ft.decode_wrench_stamped(b)[0] * 1e6))
                if fz.history and fz.history[-1][1] >= 4_000_000:
                    break
                if fz.history:
                    pub.put(fz.one())
                    info["sent"] += 1
                lag = t0 + info["sent"] / FUZZ_RATE_HZ - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        finally:
            sub.undeclare()
            s.close()
        info["kinds"] = fz.kinds
    out, _ = ctrl.communicate(timeout=180)
    plant.communicate(timeout=15)
    assert ctrl.returncode == 0 and plant.returncode == 0, out
    assert "Traceback" not in out
    info["out"] = out
    return read_metrics(tmp), {"events": read_events(events_path_for(ct)), **info}


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_fuzz_ft_subscriber_during_a_flight(procs: Procs, tmp_path: Path) -> None:
    ref, ref_rec = _ft_flight(procs, tmp_path / "ref", fuzz=False)
    got, rec = _ft_flight(procs, tmp_path / "fuzz", fuzz=True)
    assert rec["sent"] >= 5000, rec["sent"]
    assert_same_flight(got, ref)  # the fuzzed flight is the undisturbed one
    assert ref["contact_events"] >= 1  # FT matters in this flight: it is in contact
    key = zenoh_ft.DEFAULT_KEY
    for r, n_fuzz in ((ref_rec, 0), (rec, rec["sent"])):
        ev = r["events"]
        c = ev[-1]["zenoh"][key]
        assert ev[-1]["ev"] == "stats"
        # every fuzzed payload reached the controller and was refused, each with its record
        assert sum(c["rejected"].values()) == n_fuzz, c
        assert not any(x.startswith(("decode_error", "gate_error")) for x in c["rejected"]), c
        assert c["received"] == c["accepted"] + c["duplicates"] + n_fuzz
        rejects = [e for e in ev if e["ev"] == "reject" and e.get("source") == "zenoh"]
        assert len(rejects) + c["details_dropped"] == n_fuzz
        warnings = [e for e in ev if e["ev"] == "warning" and e.get("key") == key]
        assert len(warnings) == (1 if n_fuzz else 0)  # the fuzzer is a second publisher
    # one genuine sample per step reached the controller in both flights (a sample more or less
    # before the subscription propagated or after the flight is not the fuzz's doing)
    for r in (ref_rec, rec):
        assert r["events"][-1]["zenoh"][key]["accepted"] >= 4500
    assert "zenoh rt/thex/ft/wrench:" in rec["out"]  # the run summary's line
    print(
        f"\nFT in flight: {rec['sent']} fuzzed; controller "
        f"{dict(sorted(rec['events'][-1]['zenoh'][key]['rejected'].items()))}"
    )


def _standin_flight(fuzz_per_sample: int) -> tuple[Any, dict[str, Any]]:
    """The stand-in PX4 closed loop of ``test_px4_zenoh`` (lockstep, 0.3 s at 1 kHz, loopback
    TCP), with ``fuzz_per_sample`` fuzzed payloads on each PX4 topic after each genuine one,
    from the stand-in's own session (so they arrive after the sample they derive from)."""
    import zenoh

    from bridge.loop import ControllerSide, SimSide
    from bridge.mavlink import codec as C
    from thex_sitl.sim.spec import RunSpec

    spec = RunSpec(task="unconstrained", duration_s=0.3, seed=1)
    loc = _tcp()
    side = ControllerSide(spec)
    p = side.params
    io = Z.Px4Io(p.omega_max_rad_s, np.zeros(6), True, True, loc)
    px4 = Z.open_session(loc, "connect")
    sim = SimSide(spec)
    fz = {t: Fuzzer(PX4_LAYOUTS[t], seed=40 + i) for i, t in enumerate(Z.PUB_TOPICS)}
    sent = 0
    try:
        assert io.source is not None
        io.omega_last = list(sim.plant.state.omega_rad_s)
        cmds: queue.Queue[bytes] = queue.Queue()
        px4.declare_subscriber("rt/fmu/in/actuator_motors", lambda s: cmds.put(bytes(s.payload.to_bytes())))
        block = zenoh.CongestionControl.BLOCK
        pubs = {t: px4.declare_publisher(Z.KEY_OUT + t, congestion_control=block) for t in Z.PUB_TOPICS}
        time.sleep(0.5)

        def publish() -> None:
            nonlocal sent
            m, st = sim.meas, sim.plant.state
            t = C.usec(m.t_s)
            genuine = {
                "vehicle_odometry": P.encode_odometry(t, m.p_W, m.v_W, m.q_WB, st.w_B),
                "vehicle_attitude": cdr.VEHICLE_ATTITUDE.encode(
                    {"timestamp": t, "timestamp_sample": t, "q": C.q_wb_to_ned_frd(m.q_WB)}
                ),
                "sensor_combined": P.encode_sensor_combined(t, m.accel_B, m.gyro_B, 1000),
            }
            for topic in ("vehicle_odometry", "vehicle_attitude"):
                pubs[topic].put(genuine[topic])
                fz[topic].genuine(genuine[topic], t)
            deadline = time.monotonic() + 5  # odometry + attitude in before the IMU sample
            while io.source.queue.qsize() < 2:
                assert time.monotonic() < deadline, "odometry lost"
                time.sleep(0.0001)
            for topic in ("vehicle_odometry", "vehicle_attitude"):
                for _ in range(fuzz_per_sample):
                    pubs[topic].put(fz[topic].one())
            fz["sensor_combined"].genuine(genuine["sensor_combined"], t)
            pubs["sensor_combined"].put(genuine["sensor_combined"])
            for _ in range(fuzz_per_sample):
                pubs["sensor_combined"].put(fz["sensor_combined"].one())
            sent += 3 * fuzz_per_sample

        tel = C.Telemetry()

        def sample(after: int) -> Any:
            deadline = time.monotonic() + 5
            while not (io.pump(tel) and tel.imu_usec > after):
                assert time.monotonic() < deadline, "telemetry lost"
                time.sleep(0.0001)
            return tel.measurement(use_ft=False)

        publish()
        meas = sample(-1)
        side.reset(meas)
        for k in range(side.n):
            cmd = side.step(k, meas, None)
            io.send(cmd.omega_rad_s, C.usec(meas.t_s))
            m = cdr.ACTUATOR_MOTORS.decode(cmds.get(timeout=5))
            sim.step(P.omega_from_controls(m["control"], p.omega_min_rad_s, p.omega_max_rad_s))
            publish()
            meas = sample(C.usec(meas.t_s))
        gates = io.source.gates
        n_all = (side.n + 1) * (1 + fuzz_per_sample)
        assert _wait(lambda: all(g.received == n_all for g in gates), 30.0), [g.counters() for g in gates]
        counters = {g.key: g.counters() for g in gates}
        res = side.result()
    finally:
        io.close()
        px4.close()
    return res, {"sent": sent, "counters": counters}


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_fuzz_px4_telemetry_during_a_standin_flight() -> None:
    ref, ref_c = _standin_flight(0)
    got, c = _standin_flight(12)
    assert c["sent"] >= 10_000
    # the fuzzed flight is the undisturbed one, to the bit (the same samples reached the loop)
    for name in ("t_s", "p_W", "rpy", "p_meas_W", "gyro_meas_B", "accel_meas_B", "omega_cmd"):
        assert np.array_equal(getattr(got.log, name), getattr(ref.log, name)), name
    for key, cnt in c["counters"].items():
        assert cnt["accepted"] == ref_c["counters"][key]["accepted"] == 301, cnt
        assert sum(cnt["rejected"].values()) == 301 * 12, cnt  # every fuzzed payload refused
        assert not any(x.startswith(("decode_error", "gate_error")) for x in cnt["rejected"])
        assert ref_c["counters"][key]["rejected"] == {}
    print(f"\nPX4 stand-in flight: {c['sent']} fuzzed; {c['counters']}")
