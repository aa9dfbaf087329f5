"""The MAVLink 2 hot path (bridge/mavlink/hotpath.py) against pymavlink, byte for byte and value for value.

- Encoder: for every hot message, random field values (every field type, NaN/±inf floats,
  integer extremes), unsigned and signed, with and without trailing zero fields (MAVLink 2
  truncation): our frame == pymavlink's frame.
- Decoder: pymavlink-encoded frames (signed, unsigned, truncated) decode to pymavlink's values;
  the telemetry the controller builds from hot frames equals the one from pymavlink messages.
- Fuzz: garbage, truncated frames, flipped bits, bad CRCs, wrong keys, replays and mixed
  datagrams at two real UDP endpoints, one with the hot path and one with pymavlink only: both
  accept the same frames and reject the same ones for the same reasons, nothing raises.
"""

from __future__ import annotations

import math
import random
import select
import socket
from typing import Any

import numpy as np
import pytest

from bridge.mavlink import codec as C
from bridge.mavlink import dialect, hotpath
from bridge.mavlink import signing as S
from bridge.mavlink.link import Endpoint, free_port
from thex_sitl.types import Measurement

pytest.importorskip(
    "pymavlink", reason="needs the mavlink extra (pip install -e '.[mavlink]'): no module pymavlink"
)
pytestmark = pytest.mark.mavlink
D = dialect.load()
LAYOUTS = C.hot_layouts(D)
KEY = bytes(range(1, 33))
INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _cls(name: str) -> Any:
    return D.mavlink_map[LAYOUTS[name].msg_id]


def _value(rng: random.Random, ftype: str) -> Any:
    if ftype == "float":
        x = rng.random()
        if x < 0.05:
            return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0])
        return float(np.float32(rng.uniform(-1, 1) * 10.0 ** rng.randint(-6, 6)))
    if ftype == "double":
        return rng.uniform(-1e6, 1e6)
    lo, hi = INT_RANGES[ftype]
    return rng.choice([lo, hi, rng.randint(lo, hi)])


def random_message(name: str, rng: random.Random, zero_tail: bool) -> tuple[Any, tuple[Any, ...]]:
    """A pymavlink message of ``name`` with random fields and the same values flattened in wire
    order (from pymavlink's own metadata, independent of codec.HOT_WIRE). ``zero_tail``: the
    wire-order fields from a random one on are zero, so the payload has trailing zeros."""
    cls = _cls(name)
    alens = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # wire order
    xml = {}
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # XML order
        alen = alens[fname]
        xml[fname] = [_value(rng, ftype) for _ in range(alen)] if alen else _value(rng, ftype)
    if zero_tail:
        cut = rng.randrange(1, len(cls.ordered_fieldnames))
        for fname in cls.ordered_fieldnames[cut:]:
            xml[fname] = [0] * len(xml[fname]) if isinstance(xml[fname], list) else 0
    msg = cls(*[xml[f] for f in cls.fieldnames])
    flat: list[Any] = []
    for fname in cls.ordered_fieldnames:
        v = xml[fname]
        flat += v if isinstance(v, list) else [v]
    return msg, tuple(flat)


def _signed_pair(signed: bool, ids: tuple[int, int] = (7, 42)) -> tuple[Any, Any]:
    a, b = D.MAVLink(None, *ids), D.MAVLink(None, *ids)
    if signed:
        for m in (a, b):
            S.setup_outgoing(m, KEY, link_id=3)
        b.signing.timestamp = a.signing.timestamp
    return a, b


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, list | tuple):
        return len(x) == len(y) and all(_same(p, q) for p, q in zip(x, y, strict=True))
    if isinstance(x, float) and math.isnan(x):
        return isinstance(y, float) and math.isnan(y)
    return bool(x == y)


# ---------------------------------------------------------------------- encoder
@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("name", sorted(C.HOT_WIRE))
def test_encoder_bytes_equal_pymavlink(name: str, signed: bool) -> None:
    rng = random.Random(f"{name}{signed}")
    ref, ours = _signed_pair(signed)
    enc = hotpath.Encoder(ours)
    truncated = 0
    for i in range(300):
        msg, flat = random_message(name, rng, zero_tail=i % 2 == 1)
        want = bytes(msg.pack(ref))
        ref.seq = (ref.seq + 1) % 256  # as Endpoint does after pymavlink's pack
        got = enc.frame(LAYOUTS[name], flat)
        assert got == want, (name, i, got.hex(), want.hex())
        truncated += want[1] < LAYOUTS[name].size
    assert ours.seq == ref.seq and ours.signing.timestamp == ref.signing.timestamp
    assert truncated >= 100  # the zero-tail half exercised MAVLink 2 payload truncation


def test_all_zero_payload_keeps_one_byte() -> None:
    ref, ours = _signed_pair(False)
    cls = _cls("CONTROLLER_STATUS")
    want = bytes(cls(0, 0.0, 0.0, 0, 0, 0, 0).pack(ref))
    got = hotpath.Encoder(ours).frame(LAYOUTS["CONTROLLER_STATUS"], (0,) * 7)
    assert got == want and got[1] == 1


def test_hot_values_equal_the_pymavlink_builders() -> None:
    """codec.telemetry_values / truth / setpoint / status pack exactly what the pymavlink-message
    builders do (the same numbers: frames, units, rounding), so a SITL run stays bit-identical."""
    rng = np.random.default_rng(4)
    ref, ours = _signed_pair(True)
    enc = hotpath.Encoder(ours)

    def check(msg: Any, item: tuple[str, tuple[Any, ...]]) -> None:
        want = bytes(msg.pack(ref))
        ref.seq = (ref.seq + 1) % 256
        assert enc.frame(LAYOUTS[item[0]], item[1]) == want, item[0]

    for _ in range(50):
        m = _meas(rng)
        t_us = int(rng.integers(0, 2**40))
        origin = tuple(rng.normal(size=3))
        msgs = C.telemetry_messages(D, m, t_us, C.ALL_STREAMS, origin)
        flat = [x for n in C.ALL_STREAMS for x in (msgs[n] if isinstance(msgs[n], list) else [msgs[n]])]
        items = C.telemetry_values(m, t_us, C.ALL_STREAMS, origin)
        assert [i[0] for i in items] == [x.get_type() for x in flat]
        for msg, item in zip(flat, items, strict=True):
            check(msg, item)
        args = (t_us, m.p_W, m.v_W, m.q_WB, m.gyro_B, m.omega_rad_s, rng.normal(size=6), True)
        check(C.truth_message(D, *args), C.truth_values(*args))
        from thex_sitl.types import Command, SolveInfo

        cmd = Command(
            m.t_s,
            m.omega_rad_s,
            "jerk",
            SolveInfo("max_iter", 7, 1e-9, 12.5, 3.25),
            in_contact=True,
            saturated=True,
        )
        check(
            C.setpoint_message(D, cmd, m.omega_rad_s, 77, t_us, 1, 1),
            C.setpoint_values(cmd, m.omega_rad_s, 77, t_us, 1, 1),
        )
        check(
            C.setpoint_message(D, None, m.omega_rad_s, 0, t_us),
            C.setpoint_values(None, m.omega_rad_s, 0, t_us),
        )
        check(C.status_message(D, cmd, t_us, 16), C.status_values(cmd, t_us, 16))


def _meas(rng: np.random.Generator) -> Measurement:
    q = rng.normal(size=4)
    return Measurement(
        t_s=float(rng.uniform(0, 100)),
        p_W=rng.normal(size=3),
        v_W=rng.normal(size=3),
        q_WB=q / np.linalg.norm(q),
        gyro_B=rng.normal(size=3),
        accel_B=rng.normal(size=3),
        omega_rad_s=rng.uniform(300, 900, 6),
        ft_S=rng.normal(size=6) * 5,
    )


def test_layout_refuses_a_dialect_that_differs() -> None:
    wrong = (*C.HOT_WIRE["FT_SAMPLE"][:-2], ("status", 1), ("frame", 1))
    with pytest.raises(RuntimeError, match="FT_SAMPLE wire layout"):
        hotpath.Layout(_cls("FT_SAMPLE"), wrong)


def test_crc_fallback_equals_fastcrc() -> None:
    rng = random.Random(2)
    for _ in range(200):
        a = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        b = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 10)))
        assert hotpath._crc_binascii(a) == hotpath.crc16(a)
        assert hotpath._crc_binascii(b, hotpath._crc_binascii(a)) == hotpath.crc16(a + b)


# ---------------------------------------------------------------------- decoder
@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("name", sorted(C.HOT_WIRE))
def test_decoder_reads_pymavlink_frames(name: str, signed: bool) -> None:
    rng = random.Random(f"dec{name}{signed}")
    tx, _ = _signed_pair(signed)
    rx = D.MAVLink(None, 1, 1)
    dec = hotpath.Decoder(LAYOUTS.values())
    cls = _cls(name)
    for i in range(300):
        msg, _ = random_message(name, rng, zero_tail=i % 2 == 1)
        tx.seq = i % 256
        frame = bytes(msg.pack(tx))
        f, end = dec.take(frame + b"\xfd\x01", 0)  # a following partial frame is not consumed
        assert f is not None and end == len(frame)
        (back,) = rx.parse_buffer(frame)
        assert (f.get_type(), f.get_msgId(), f.get_seq(), f.get_srcSystem(), f.get_srcComponent()) == (
            back.get_type(),
            back.get_msgId(),
            back.get_seq(),
            back.get_srcSystem(),
            back.get_srcComponent(),
        )
        assert f.get_msgbuf() == frame
        for fname in cls.fieldnames:
            assert _same(getattr(f, fname), getattr(back, fname)), (name, fname)


def test_decoder_ignores_unknown_extension_bytes_and_zero_extends() -> None:
    tx = D.MAVLink(None, 1, 1)
    dec = hotpath.Decoder(LAYOUTS.values())
    lay = LAYOUTS["FT_SAMPLE"]
    enc = hotpath.Encoder(tx)
    full = lay.struct.pack(5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0, 5)
    longer = enc.frame_payload(lay, full + b"\x07\x08")  # a newer dialect's extension fields
    f, _ = dec.take(longer)
    assert f is not None and f.status == 5 and f.force == [1.0, 2.0, 3.0]
    short = enc.frame(lay, (5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0))  # truncated to 12 bytes
    assert short[1] == 12
    f, _ = dec.take(short)
    assert f is not None and f.force == [1.0, 0.0, 0.0] and f.status == 0 and f.frame == 0


def test_telemetry_from_hot_frames_equals_pymavlink_path() -> None:
    rng = np.random.default_rng(9)
    tx = D.MAVLink(None, 1, 1)
    rx = D.MAVLink(None, 1, 1)
    enc = hotpath.Encoder(tx)
    dec = hotpath.Decoder(LAYOUTS.values())
    for _ in range(30):
        m = _meas(rng)
        t_us = C.usec(m.t_s)
        a, b = C.Telemetry(), C.Telemetry()
        msgs = C.telemetry_messages(D, m, t_us, C.CONTROL_STREAMS)
        for n in C.CONTROL_STREAMS:
            for one in msgs[n] if isinstance(msgs[n], list) else [msgs[n]]:
                a.update(rx.parse_buffer(one.pack(tx))[0])
        data = b"".join(enc.frame(LAYOUTS[n], v) for n, v in C.telemetry_values(m, t_us))
        truth = C.truth_values(t_us, m.p_W, m.v_W, m.q_WB, m.gyro_B, m.omega_rad_s, m.ft_S, False)
        a.update(
            rx.parse_buffer(
                C.truth_message(D, t_us, m.p_W, m.v_W, m.q_WB, m.gyro_B, m.omega_rad_s, m.ft_S, False).pack(
                    tx
                )
            )[0]
        )
        frames, end = dec.take_all(data + enc.frame(LAYOUTS[truth[0]], truth[1]))
        assert len(frames) == 9 and end == len(data) + len(frames[-1].get_msgbuf())
        for f in frames:
            assert b.update(f) == f.get_type()
        ma, mb = a.measurement(), b.measurement()
        for field in ("t_s", "p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s", "ft_S"):
            np.testing.assert_array_equal(getattr(mb, field), getattr(ma, field), err_msg=field)
        assert b.truth == a.truth and (b.imu_usec, b.odom_usec, b.esc_usec, b.ft_usec) == (
            a.imu_usec,
            a.odom_usec,
            a.esc_usec,
            a.ft_usec,
        )


# ---------------------------------------------------------------------- fuzz
class _Receiver:
    """A real UDP endpoint (signed) read one datagram at a time (loopback delivers on send)."""

    def __init__(self, hot: bool) -> None:
        self.port = free_port()
        self.ep = Endpoint(f"udp:127.0.0.1:{self.port}", 1, 1, signing_key=KEY, hot=hot)
        self.fd = self.ep.fds()[0]
        self.got: list[tuple[str, bytes]] = []

    def read(self) -> None:
        select.select([self.fd], [], [], 2.0)  # loopback has delivered it by now; never hangs
        for m in self.ep.read(self.fd):
            self.got.append((m.get_type(), bytes(m.get_msgbuf())))


def _fuzz_datagrams(rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    good = D.MAVLink(None, 245, 190)
    S.setup_outgoing(good, KEY)
    wrong = D.MAVLink(None, 245, 190)
    S.setup_outgoing(wrong, bytes(32))
    plain = D.MAVLink(None, 245, 190)
    names = sorted(C.HOT_WIRE)
    out: list[tuple[str, bytes]] = []
    for _ in range(n):
        name = rng.choice(names)
        msg, _ = random_message(name, rng, zero_tail=rng.random() < 0.3)
        frame = bytearray(msg.pack(good))
        good.seq = (good.seq + 1) % 256
        x = rng.random()
        if x < 0.15:
            kind, data = "genuine", bytes(frame)
        elif x < 0.35:
            orig = bytes(frame)
            while frame == orig:  # two flips of one byte can cancel: that would be genuine
                for _ in range(rng.randint(1, 3)):
                    frame[rng.randrange(len(frame))] ^= rng.randint(1, 255)
            kind, data = "flip", bytes(frame)
        elif x < 0.45:
            kind, data = "truncate", bytes(frame[: rng.randrange(1, len(frame))])
        elif x < 0.55:
            frame[-8] ^= 0x10  # inside the signature: CRC fine, signature wrong
            kind, data = "bad_signature", bytes(frame)
        elif x < 0.62:
            frame[HEADER] ^= 0x01 if len(frame) > HEADER else 0
            kind, data = "bad_crc", bytes(frame)
        elif x < 0.70:
            kind, data = "wrong_key", bytes(msg.pack(wrong))
        elif x < 0.76:
            kind, data = "unsigned", bytes(msg.pack(plain))
        elif x < 0.82:
            kind, data = "replay", out[rng.randrange(len(out))][1] if out else bytes(frame)
        elif x < 0.90:
            kind, data = "random", bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
        else:  # several frames in one datagram, some corrupted, junk between them
            parts = []
            for _ in range(rng.randint(2, 5)):
                m2, _ = random_message(rng.choice(names), rng, zero_tail=False)
                f2 = bytearray(m2.pack(good))
                good.seq = (good.seq + 1) % 256
                if rng.random() < 0.3:
                    f2[rng.randrange(len(f2))] ^= 0x40
                parts.append(bytes(f2) + (b"\x00\xfd" if rng.random() < 0.2 else b""))
            kind, data = "mixed", b"".join(parts)
        out.append((kind, data))
    return out


HEADER = 12  # a payload byte of every hot frame (header is 10 bytes)


@pytest.mark.slow
def test_fuzz_hot_and_pymavlink_receivers_agree_and_count_every_bad_datagram() -> None:
    rng = random.Random(11)
    grams = _fuzz_datagrams(rng, 6000)
    hot, ref = _Receiver(True), _Receiver(False)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        bad = 0
        for kind, data in grams:
            for r in (hot, ref):
                before = sum(r.ep.stats.rejected.values())
                n_got = len(r.got)
                s.sendto(data, ("127.0.0.1", r.port))
                r.read()
                if r is hot and kind not in ("genuine", "mixed"):
                    # a corrupted frame is rejected unless a flip hit the CRC's 1-in-65536 and
                    # the signature (never, with a 48-bit signature): every one is counted
                    assert len(r.got) == n_got, (kind, data.hex())
                    assert sum(r.ep.stats.rejected.values()) > before, (kind, data.hex())
                    bad += 1
        assert hot.got == ref.got  # the same frames accepted, in the same order
        assert hot.ep.stats.rejected == ref.ep.stats.rejected  # the same reasons, the same counts
        assert not any(k.startswith("parser_error") for k in hot.ep.stats.rejected)
        assert (hot.ep.stats.rx_msgs, hot.ep.stats.signed, hot.ep.stats.lost) == (
            ref.ep.stats.rx_msgs,
            ref.ep.stats.signed,
            ref.ep.stats.lost,
        )
        kinds = {k for k, _ in grams}
        assert (
            bad > 4000
            and {
                "flip",
                "truncate",
                "bad_signature",
                "bad_crc",
                "wrong_key",
                "unsigned",
                "replay",
                "random",
                "mixed",
            }
            <= kinds
        )
        rej = hot.ep.stats.rejected
        for reason in ("bad_crc", "bad_length", "bad_signature", "unsigned", "replay", "bad_prefix"):
            assert rej.get(reason, 0) > 0, (reason, rej)
        assert len(hot.got) > 800  # genuine frames, also those inside mixed datagrams
    finally:
        s.close()
        hot.ep.close()
        ref.ep.close()


def test_decoder_never_raises_on_random_bytes() -> None:
    """Random bytes behind a plausible hot header: the decoder declines them (no exception) unless
    the CRC happens to match, and then pymavlink reads the same frame to the same values."""
    rng = random.Random(5)
    dec = hotpath.Decoder(LAYOUTS.values())
    rx = D.MAVLink(None, 1, 1)
    ids = [lay.msg_id for lay in LAYOUTS.values()]
    accepted = 0
    for _ in range(20000):
        data = bytearray(rng.getrandbits(8) for _ in range(rng.randint(0, 120)))
        if len(data) >= 10 and rng.random() < 0.7:  # a plausible header of a hot id
            data[0], data[2] = 0xFD, rng.choice([0, 0, 1, 2])
            data[7:10] = rng.choice(ids).to_bytes(3, "little")
        f, end = dec.take(bytes(data), 0)
        if f is None:
            assert end == 0
            continue
        accepted += 1  # a matching CRC: about 1 in 65536
        (back,) = rx.parse_buffer(bytes(data[:end]))
        assert back.get_type() == f.get_type()
        assert all(_same(getattr(f, n), getattr(back, n)) for n in f._layout.index)
    assert accepted <= 3
