"""The compiled hot path (bridge/mavlink/fastcodec.py) against pymavlink, for every message it handles.

- scan: for every hot message, frames pymavlink packs from random fields (hypothesis), signed or
  not, truncated (trailing zero fields: MAVLink 2 trims the payload) or full, with random compat
  flags and random incompat flags: accepted exactly when pymavlink would read them as a known
  frame (unknown incompat bits declined), to pymavlink's header and field values.
- fold: every telemetry message the controller folds (HIGHRES_IMU, ODOMETRY in both velocity
  frames, ESC_STATUS of both index blocks, FT_SAMPLE, SIM_GROUND_TRUTH) leaves the telemetry
  exactly as pymavlink's message does.
- pack_telemetry: the plant's datagram (any subset of the streams, with and without ground truth
  and FT, zero fields that trigger truncation) is byte for byte what the pymavlink messages
  pack to, on an unsigned link and through the signed path.
"""

from __future__ import annotations

import math
import select
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.mavlink import codec as C
from bridge.mavlink import dialect, fastcodec, hotpath
from bridge.mavlink import signing as S
from bridge.mavlink.batch import telemetry_batch
from bridge.mavlink.link import Endpoint, free_port
from thex_sitl.sim.sides import Truth
from thex_sitl.types import Measurement

pytest.importorskip(
    "pymavlink", reason="needs the mavlink extra (pip install -e '.[mavlink]'): no module pymavlink"
)
pytestmark = pytest.mark.mavlink
D = dialect.load()
LAYOUTS = C.hot_layouts(D)
KEY = bytes(range(7, 39))
INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**63 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _cls(name: str) -> Any:
    return D.mavlink_map[LAYOUTS[name].msg_id]


def _field(ftype: str) -> st.SearchStrategy[Any]:
    if ftype == "float":
        return st.floats(width=32, allow_nan=True, allow_infinity=True)
    if ftype == "double":
        return st.floats(allow_nan=False, allow_infinity=False)
    lo, hi = INT_RANGES[ftype]
    return st.one_of(st.sampled_from([lo, hi, 0]), st.integers(lo, hi))


@st.composite
def messages(draw: Any, name: str) -> Any:
    """A pymavlink message of ``name``: random fields, and from a random wire-order field on
    (sometimes) all zero, so that MAVLink 2 trims the payload."""
    cls = _cls(name)
    alens = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    vals = {}
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = alens[fname]
        vals[fname] = draw(st.lists(_field(ftype), min_size=n, max_size=n)) if n else draw(_field(ftype))
    if draw(st.booleans()):
        cut = draw(st.integers(0, len(cls.ordered_fieldnames) - 1))
        for fname in cls.ordered_fieldnames[cut:]:
            vals[fname] = [0] * len(vals[fname]) if isinstance(vals[fname], list) else 0
    return cls(*[vals[f] for f in cls.fieldnames])


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, list | tuple):
        return len(x) == len(y) and all(_same(p, q) for p, q in zip(x, y, strict=True))
    if isinstance(x, float) and math.isnan(x):
        return isinstance(y, float) and math.isnan(y)
    return bool(x == y) and (not isinstance(x, float) or math.copysign(1, x) == math.copysign(1, y))


def _with_flags(frame: bytes, incompat: int, compat: int, crc_extra: int) -> bytes:
    """The frame with other incompat/compat bytes and its CRC recomputed (the header is in it)."""
    b = bytearray(frame)
    b[2] = (b[2] & ~0x01 & 0xFF) | incompat if incompat else b[2]
    b[3] = compat
    sig = S.SIG_LEN if b[2] & 0x01 else 0
    p1 = 10 + b[1]
    crc = hotpath.crc16(bytes([crc_extra]), hotpath.crc16(bytes(b[1:p1])))
    b[p1 : p1 + 2] = crc.to_bytes(2, "little")
    return bytes(b[: p1 + 2 + sig])


# ---------------------------------------------------------------------- scan
def _scan_case(name: str) -> Any:
    @SETTINGS
    @given(
        msg=messages(name),
        signed=st.booleans(),
        compat=st.integers(0, 255),
        incompat=st.sampled_from([0, 0, 0, 2, 4, 0x80, 0xFE]),
        seq=st.integers(0, 255),
    )
    def case(msg: Any, signed: bool, compat: int, incompat: int, seq: int) -> None:
        tx = D.MAVLink(None, 17, 42)
        if signed:
            S.setup_outgoing(tx, KEY, link_id=2)
        tx.seq = seq
        frame = bytes(msg.pack(tx))
        lay = LAYOUTS[name]
        frame = _with_flags(frame, incompat, compat, lay.crc_extra)
        dec = hotpath.Decoder(LAYOUTS.values())
        f, end = dec.take(frame + b"\xfd\x09", 0)  # a partial frame after it is not consumed
        if incompat & ~0x01:  # a flag this version does not know: left to pymavlink
            assert f is None and end == 0
            return
        assert f is not None and end == len(frame)
        assert frame[1] <= lay.size and (
            frame[1] < lay.size or frame[10 + frame[1] - 1] != 0 or lay.size == 1
        )
        (back,) = D.MAVLink(None, 1, 1).parse_buffer(frame)
        assert (f.get_type(), f.get_seq(), f.get_srcSystem(), f.get_srcComponent()) == (
            back.get_type(),
            back.get_seq(),
            back.get_srcSystem(),
            back.get_srcComponent(),
        )
        assert f.get_msgbuf() == frame
        for fname in _cls(name).fieldnames:
            assert _same(getattr(f, fname), getattr(back, fname)), (name, fname)
        frames, end2 = dec.take_all(frame + frame + b"\x00")
        assert len(frames) == 2 and end2 == 2 * len(frame)

    return case


for _name in sorted(C.HOT_WIRE):
    globals()[f"test_scan_equals_pymavlink_{_name.lower()}"] = pytest.mark.slow(_scan_case(_name))


def test_scan_declines_every_corruption_of_a_frame() -> None:
    """One flipped bit anywhere in the header, payload or CRC of an unsigned frame: declined
    (the CRC-16 catches every single-bit error)."""
    tx = D.MAVLink(None, 1, 1)
    dec = hotpath.Decoder(LAYOUTS.values())
    frame = bytes(
        _cls("ODOMETRY")(
            5,
            1,
            12,
            1.0,
            2.0,
            3.0,
            [1, 0, 0, 0],
            0.5,
            0.25,
            0.125,
            0.0,
            0.0,
            0.0,
            [0.0] * 21,
            [0.0] * 21,
            0,
            0,
            100,
        ).pack(tx)
    )
    for i in range(1, len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            f, end = dec.take(bytes(bad))
            if f is not None:  # a longer declared length reaches past the datagram's end: no
                raise AssertionError((i, bit))
            assert end == 0


# ---------------------------------------------------------------------- fold
def _tel_state(t: C.Telemetry) -> tuple[Any, ...]:
    return (
        t.imu_usec,
        t.accel_B,
        t.gyro_B,
        t.odom_usec,
        t.p_W,
        t.v_W,
        t.q_WB,
        t.esc_usec,
        t.omega_rad_s,
        t.ft_usec,
        t.ft_S,
        t.truth_usec,
        None if t.truth is None else sorted(t.truth.items()),
    )


def _fold_case(name: str) -> Any:
    @SETTINGS
    @given(msgs=st.lists(messages(name), min_size=1, max_size=3))
    def case(msgs: list[Any]) -> None:
        tx = D.MAVLink(None, 1, 1)
        dec = hotpath.Decoder(LAYOUTS.values())
        a, b = C.Telemetry(), C.Telemetry()
        for msg in msgs:
            if name == "ODOMETRY" and msg.child_frame_id not in (C.MAV_FRAME_BODY_FRD, 1):
                msg.child_frame_id = C.MAV_FRAME_BODY_FRD  # the two frames a sender uses
            frame = bytes(msg.pack(tx))
            (ref,) = D.MAVLink(None, 1, 1).parse_buffer(frame)
            f, _ = dec.take(frame)
            assert f is not None
            assert a.update(ref) == b.update(f) == name
            assert _same(_tel_state(b), _tel_state(a)), name
        ma, mb = a.measurement(), b.measurement()
        for fld in ("t_s", "p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s"):
            np.testing.assert_array_equal(getattr(mb, fld), getattr(ma, fld), err_msg=fld)

    return case


for _name in ("HIGHRES_IMU", "ODOMETRY", "ESC_STATUS", "FT_SAMPLE", "SIM_GROUND_TRUTH"):
    globals()[f"test_fold_equals_pymavlink_{_name.lower()}"] = pytest.mark.slow(_fold_case(_name))


# ---------------------------------------------------------------------- pack_telemetry
def _vec(n: int, zero_ok: bool = True) -> st.SearchStrategy[np.ndarray]:
    x = st.floats(-1e4, 1e4, allow_nan=False, width=32)
    elems = st.one_of(st.just(0.0), x) if zero_ok else x
    return st.lists(elems, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=float))


@st.composite
def periods(draw: Any) -> tuple[Measurement, int, Any, tuple[Any, ...], Truth | None, Any]:
    q = draw(_vec(4, zero_ok=False))
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-3 else np.array([1.0, 0.0, 0.0, 0.0])
    omega = draw(st.one_of(st.just(np.zeros(6)), _vec(6).map(np.abs)))  # 0: trimmed ESC frames
    ft = draw(st.one_of(st.none(), st.just(np.zeros(6)), _vec(6)))
    m = Measurement(
        t_s=0.0,
        p_W=draw(_vec(3)),
        v_W=draw(_vec(3)),
        q_WB=q,
        gyro_B=draw(_vec(3)),
        accel_B=draw(_vec(3)),
        omega_rad_s=omega,
        ft_S=ft,
    )
    t_us = draw(st.integers(0, 2**52))
    origin = tuple(draw(_vec(3)).tolist())
    names = tuple(n for n in C.ALL_STREAMS if draw(st.booleans()))
    truth = None
    if draw(st.booleans()):
        truth = Truth(0.0, draw(_vec(3)), draw(_vec(3)), q, draw(_vec(6)), draw(_vec(6)), draw(st.booleans()))
    return m, t_us, origin, names, truth, draw(_vec(3))


def _pymavlink_frames(
    tx: Any, m: Measurement, t_us: int, origin: Any, names: Any, truth: Truth | None, w_B: Any
) -> bytes:
    msgs = []
    if truth is not None:
        msgs.append(
            C.truth_message(
                D,
                t_us,
                truth.p_W,
                truth.v_W,
                truth.q_WB,
                w_B,
                truth.omega_rad_s,
                truth.wrench_C,
                truth.in_contact,
            )
        )
    tel = C.telemetry_messages(D, m, t_us, names, origin)
    for n in names:
        one = tel.get(n)
        msgs += one if isinstance(one, list) else ([one] if one is not None else [])
    out = b""
    for msg in msgs:
        out += bytes(msg.pack(tx))
        tx.seq = (tx.seq + 1) % 256  # as Endpoint does after pymavlink's pack
    return out


@pytest.mark.slow
@SETTINGS
@given(period=periods(), seq=st.integers(0, 255), signed=st.booleans())
def test_telemetry_batch_bytes_equal_pymavlink(period: Any, seq: int, signed: bool) -> None:
    m, t_us, origin, names, truth, w_B = period
    ref, ours = D.MAVLink(None, 1, 1), D.MAVLink(None, 1, 1)
    if signed:
        for x in (ref, ours):
            S.setup_outgoing(x, KEY, link_id=1)
        ours.signing.timestamp = ref.signing.timestamp
    ref.seq = ours.seq = seq
    want = _pymavlink_frames(ref, m, t_us, origin, names, truth, w_B)
    batch = telemetry_batch(m, t_us, names, origin, None if truth is None else (truth, w_B))
    enc = hotpath.Encoder(ours)
    frames = enc.batch(batch)
    assert b"".join(frames) == want
    assert ours.seq == ref.seq
    again = D.MAVLink(None, 1, 1)
    again.seq = seq
    got, n = hotpath.Encoder(again).batch_bytes(batch)  # the one-datagram form, unsigned
    assert n == len(frames) and again.seq == ref.seq
    assert signed or got == want
    trimmed = [f for f in frames if f[1] < LAYOUTS[_name_of(f)].size]
    assert all(f[10 + f[1] - 1] != 0 or f[1] == 1 for f in trimmed)


def _name_of(frame: bytes) -> str:
    mid = frame[7] | frame[8] << 8 | frame[9] << 16
    return str(D.mavlink_map[mid].msgname)


def test_batch_takes_lists_and_tuples_without_compiling() -> None:
    """Values that are not float64 arrays (lists, tuples, float32) go through a converted call,
    the same bytes, and no kernel compiles a new signature after warm-up."""
    fastcodec.warm_up()
    sigs = {k: len(getattr(fastcodec, k).signatures) for k in ("pack_telemetry", "scan", "fold")}
    m = Measurement(
        t_s=0.0,
        p_W=[1.0, 2.0, 3.0],
        v_W=(0.5, 0.0, -0.5),
        q_WB=np.array([1, 0, 0, 0], np.float32),
        gyro_B=np.zeros(3),
        accel_B=np.array([0.0, 0.0, 9.81]),
        omega_rad_s=[600.0] * 6,
        ft_S=None,
    )
    a = hotpath.Encoder(D.MAVLink(None, 1, 1)).batch(telemetry_batch(m, 123, C.ALL_STREAMS))
    want = _pymavlink_frames(D.MAVLink(None, 1, 1), m, 123, (0.0, 0.0, 0.0), C.ALL_STREAMS, None, None)
    assert b"".join(a) == want
    assert sigs == {k: len(getattr(fastcodec, k).signatures) for k in sigs}


def test_batch_over_real_udp_to_pymavlink_with_a_tlog(tmp_path: Any) -> None:
    """Endpoint.send_many of a batch: one datagram that a pymavlink-only endpoint reads to the
    same messages; with a tlog every frame is recorded on its own."""
    port = free_port()
    rx = Endpoint(f"udp:127.0.0.1:{port}", 1, 1, hot=False)
    tx = Endpoint(f"udpout:127.0.0.1:{port}", 1, 1)
    try:
        m = Measurement(
            t_s=0.0,
            p_W=np.array([0.1, 0.2, 1.5]),
            v_W=np.zeros(3),
            q_WB=np.array([1.0, 0.0, 0.0, 0.0]),
            gyro_B=np.zeros(3),
            accel_B=np.array([0.0, 0.0, 9.81]),
            omega_rad_s=np.full(6, 650.0),
            ft_S=np.arange(6.0),
        )
        for tlog in (False, True):
            if tlog:
                tx.open_tlog(str(tmp_path / "tx.tlog"))
            tx.send_many([telemetry_batch(m, 1000, C.CONTROL_STREAMS)])
            select.select(rx.fds(), [], [], 2.0)
            got = rx.read(rx.fds()[0])
            assert [g.get_type() for g in got] == [
                "ESC_STATUS",
                "ESC_STATUS",
                "FT_SAMPLE",
                "ODOMETRY",
                "HIGHRES_IMU",
            ]
            assert got[2].force == [0.0, 1.0, 2.0] and got[4].time_usec == 1000
        assert tx.stats.tx_msgs == 10 and rx.stats.lost == 0
        tx.close()
        data = (tmp_path / "tx.tlog").read_bytes()  # records: 8-byte µs stamp, then a frame
        frames, i = [], 0
        while i < len(data):
            n = 10 + data[i + 9] + 2
            frames.append(data[i + 8 : i + 8 + n])
            i += 8 + n
        assert [_name_of(f) for f in frames] == [
            "ESC_STATUS",
            "ESC_STATUS",
            "FT_SAMPLE",
            "ODOMETRY",
            "HIGHRES_IMU",
        ]
    finally:
        tx.close()
        rx.close()


def test_truth_arrays_equal_truth_of() -> None:
    """Telemetry.truth_arrays gives loop.truth_of's arrays without the dict of tuples."""
    from bridge.loop import truth_of

    tel = C.Telemetry()
    tx = D.MAVLink(None, 1, 1)
    frame = bytes(
        C.truth_message(
            D,
            2500,
            (1.0, -2.0, 3.0),
            (0.1, 0.2, -0.3),
            (0.5, 0.5, -0.5, 0.5),
            (0.01, 0.02, 0.03),
            [600.0 + i for i in range(6)],
            [1.0, 0.0, -2.0, 0.1, 0.2, 0.3],
            True,
        ).pack(tx)
    )
    f, _ = hotpath.Decoder(LAYOUTS.values()).take(frame)
    tel.update(f)
    tr = truth_of(tel)
    p, v, q, om, wr, contact = tel.truth_arrays()
    for a, b in ((p, tr.p_W), (v, tr.v_W), (q, tr.q_WB), (om, tr.omega_rad_s), (wr, tr.wrench_C)):
        np.testing.assert_array_equal(a, b)
    assert contact is tr.in_contact is True and tel.truth_usec == 2500
