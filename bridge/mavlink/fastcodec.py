"""The per-period MAVLink 2 frames compiled with numba: framing, CRC and fields in one call.

:mod:`bridge.mavlink.hotpath` frames and parses the per-period messages with one ``struct`` call per
message, but every frame still costs a dozen Python operations (header, trimming, two CRC calls,
slices, a tuple of values); at 1 kHz the plant's telemetry and the controller's decoding of it
took as long as the controller's own step (issue 26). Here the same wire format (documented in
:mod:`bridge.mavlink.hotpath`) is written and read by compiled kernels over preallocated ``uint8``
buffers:

- :func:`scan` validates the hot frames at the start of a datagram (magic, known incompat
  flags, hot id, length within the datagram, CRC-16/MCRF4XX with CRC_EXTRA) in one call and
  returns where each starts and ends — exactly the frames :class:`bridge.mavlink.hotpath.Decoder`
  accepts, in the same order (the decoder uses it);
- :func:`fold` reads one telemetry frame straight into :class:`bridge.mavlink.codec.Telemetry`'s arrays,
  NED/FRD → W/FLU included, zero-extending a truncated payload (MAVLink 2 trailing-zero
  trimming), with the same floating-point operations, in the same order, as the Python decoder;
- :func:`pack_telemetry` builds the plant's whole telemetry datagram (SIM_GROUND_TRUTH and the
  control streams) from the measurement's arrays: values, wire layout, trailing-zero trimming,
  header, sequence numbers and CRC, the same bytes as :func:`bridge.mavlink.codec.telemetry_values`
  framed by :class:`bridge.mavlink.hotpath.Encoder`;
- :func:`finish` frames a payload packed in place (``struct.pack_into``: the setpoint, the
  HIL messages), :func:`pack_frame` one given as an array.

Signed frames are left to :class:`bridge.mavlink.hotpath.Encoder` (SHA-256 stays with hashlib): the
callers take that path whenever the link signs. Integers travel as int64 here; the float64
values that reach :func:`pack_telemetry` are exact in float32 or get rounded to it as
``struct.pack("f")`` rounds (to nearest, ties to even).

Every kernel is compiled ahead of use (``cache=True``, loaded by :func:`warm_up`), never on a
running clock.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
from numba import njit

MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
HEADER_LEN = 10
SIG_LEN = 13

# struct codes of the wire fields → (kernel type code, size)
_CODES = {
    "B": (0, 1),
    "b": (1, 1),
    "H": (2, 2),
    "h": (3, 2),
    "I": (4, 4),
    "i": (5, 4),
    "Q": (6, 8),
    "q": (7, 8),
    "f": (8, 4),
    "d": (9, 8),
}
T_U8, T_I8, T_U16, T_I16, T_U32, T_I32, T_U64, T_I64, T_F32, T_F64 = range(10)


def field_table(fmt: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(type codes, byte offsets, size) of a little-endian ``struct`` format without padding,
    one entry per value (arrays expanded), in wire order."""
    if not fmt.startswith("<"):
        raise ValueError(f"not a little-endian struct format: {fmt!r}")
    codes, offs = [], []
    off, count = 0, ""
    for ch in fmt[1:]:
        if ch.isdigit():
            count += ch
            continue
        if ch not in _CODES:
            raise ValueError(f"struct code {ch!r} of {fmt!r} has no compiled form")
        code, size = _CODES[ch]
        for _ in range(int(count or 1)):
            codes.append(code)
            offs.append(off)
            off += size
        count = ""
    if struct.calcsize(fmt) != off:
        raise ValueError(f"{fmt!r} has padding")
    return np.array(codes, np.int64), np.array(offs, np.int64), off


class Tables:
    """The hot messages' ids, CRC_EXTRA bytes and sizes as arrays, in a fixed slot order."""

    def __init__(self, layouts: Any) -> None:
        lays = list(layouts)
        self.layouts = lays
        self.slot = {lay.name: i for i, lay in enumerate(lays)}
        self.ids = np.array([lay.msg_id for lay in lays], np.int64)
        self.crc_extra = np.array([lay.crc_extra for lay in lays], np.int64)
        self.sizes = np.array([lay.size for lay in lays], np.int64)


# ---------------------------------------------------------------- primitives
@njit(cache=True)
def crc_x25(buf: np.ndarray, start: Any, end: Any, crc: int) -> Any:
    """CRC-16/MCRF4XX (MAVLink's "X.25": poly 0x1021 reflected, no final xor) of buf[start:end]
    continued from ``crc`` (0xFFFF to start), as the MAVLink C library's crc_accumulate."""
    for i in range(start, end):
        tmp = (buf[i] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def _put_int(buf: np.ndarray, o: Any, n: int, v: Any) -> None:
    u = np.uint64(np.int64(v))
    for i in range(n):
        buf[o + i] = np.uint8((u >> np.uint64(8 * i)) & np.uint64(0xFF))


@njit(cache=True)
def _put_f32(buf: np.ndarray, o: int, x: float) -> None:
    _put_int(buf, o, 4, np.int64(np.float32(x).view(np.uint32)))


@njit(cache=True)
def _get_uint(buf: np.ndarray, p0: Any, plen: Any, o: int, n: int) -> Any:
    """Unsigned little-endian integer of n bytes at payload offset o (zero past plen)."""
    u = np.uint64(0)
    for i in range(n):
        if o + i < plen:
            u |= np.uint64(buf[p0 + o + i]) << np.uint64(8 * i)
    return u


@njit(cache=True)
def _get_f32(buf: np.ndarray, p0: Any, plen: Any, o: int) -> Any:
    return np.float64(np.uint32(_get_uint(buf, p0, plen, o, 4)).view(np.float32))


@njit(cache=True)
def _get_i64(buf: np.ndarray, p0: Any, plen: Any, o: int, n: int, signed: bool) -> Any:
    u = _get_uint(buf, p0, plen, o, n)
    if signed and n < 8 and u >> np.uint64(8 * n - 1):
        return np.int64(u) - (np.int64(1) << np.int64(8 * n))
    return np.int64(u)


@njit(cache=True)
def finish(
    out: np.ndarray, pos: Any, size: Any, msg_id: Any, crc_extra: Any, seq: Any, sysid: Any, compid: Any
) -> Any:
    """Header and CRC around the payload already written at out[pos+10 : pos+10+size]; trailing
    zero bytes trimmed (one stays). Returns the frame's end."""
    plen = size
    while plen > 1 and out[pos + HEADER_LEN + plen - 1] == 0:
        plen -= 1
    out[pos] = MAGIC_V2
    out[pos + 1] = plen
    out[pos + 2] = 0
    out[pos + 3] = 0
    out[pos + 4] = seq & 0xFF
    out[pos + 5] = sysid & 0xFF
    out[pos + 6] = compid & 0xFF
    out[pos + 7] = msg_id & 0xFF
    out[pos + 8] = (msg_id >> 8) & 0xFF
    out[pos + 9] = (msg_id >> 16) & 0xFF
    p1 = pos + HEADER_LEN + plen
    crc = crc_x25(out, pos + 1, p1, 0xFFFF)
    tmp = (crc_extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    out[p1] = crc & 0xFF
    out[p1 + 1] = crc >> 8
    return p1 + 2


@njit(cache=True)
def pack_frame(
    out: np.ndarray,
    pos: int,
    payload: np.ndarray,
    msg_id: int,
    crc_extra: int,
    seq: int,
    sysid: int,
    compid: int,
) -> int:
    """One unsigned frame of an already packed payload at out[pos:]; returns its end."""
    n = payload.shape[0]
    for i in range(n):
        out[pos + HEADER_LEN + i] = payload[i]
    return finish(out, pos, n, msg_id, crc_extra, seq, sysid, compid)


# ---------------------------------------------------------------- receiving
@njit(cache=True)
def scan(data: np.ndarray, start: Any, ids: np.ndarray, crc_extra: np.ndarray, meta: np.ndarray) -> int:
    """The hot frames back to back at data[start:]: for frame j, meta[j] = (slot, start, end);
    returns how many (at most len(meta)). Stops at the first byte that does not start a
    complete, CRC-valid MAVLink 2 frame of a hot id with known incompat flags — the frames
    :meth:`bridge.mavlink.hotpath.Decoder.take` accepts."""
    n = data.shape[0]
    k = 0
    s = start
    while k < meta.shape[0]:
        if n - s < HEADER_LEN + 2 or data[s] != MAGIC_V2:
            break
        plen = np.int64(data[s + 1])
        incompat = data[s + 2]
        if incompat & ~IFLAG_SIGNED & 0xFF:
            break
        mid = np.int64(data[s + 7]) | np.int64(data[s + 8]) << 8 | np.int64(data[s + 9]) << 16
        slot = -1
        for j in range(ids.shape[0]):
            if ids[j] == mid:
                slot = j
                break
        if slot < 0:
            break
        p1 = s + HEADER_LEN + plen
        end = p1 + 2 + (SIG_LEN if incompat else 0)
        if end > n:
            break
        crc = crc_x25(data, s + 1, p1, 0xFFFF)
        tmp = (crc_extra[slot] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
        if crc != (np.int64(data[p1]) | np.int64(data[p1 + 1]) << 8):
            break
        meta[k, 0] = slot
        meta[k, 1] = s
        meta[k, 2] = end
        k += 1
        s = end
    return k


# Telemetry arrays (bridge.mavlink.codec.Telemetry): float64 values in core frames and units, int64 times
F_ACCEL, F_GYRO, F_P, F_V, F_Q, F_OMEGA, F_FT = 0, 3, 6, 9, 12, 16, 22
F_TP, F_TV, F_TQ, F_TW, F_TOMEGA, F_TWRENCH, F_TCONTACT = 28, 31, 34, 38, 41, 47, 53
NF = 54
I_IMU, I_ODOM, I_ESC, I_FT, I_TRUTH, I_HAS_ESC, I_HAS_FT, I_HAS_TRUTH = range(8)
NI = 8
# fold kinds
K_IMU, K_ODOM, K_ESC, K_FT, K_TRUTH = 1, 2, 3, 4, 5
MAV_FRAME_BODY_FRD = 12
RAD_S_TO_RPM = 60.0 / (2.0 * np.pi)


@njit(cache=True)
def _f32s(buf: np.ndarray, p0: Any, plen: Any, o: int, dst: np.ndarray, at: int, n: int, flip: bool) -> None:
    """n float32 at payload offset o → dst[at:at+n]; ``flip``: (x, −y, −z) (NED/FRD ↔ W/FLU)."""
    for i in range(n):
        x = _get_f32(buf, p0, plen, o + 4 * i)
        dst[at + i] = -x if (flip and i > 0) else x


@njit(cache=True)
def fold(tf: np.ndarray, ti: np.ndarray, buf: np.ndarray, s: int, kind: int) -> None:
    """One telemetry frame (starting at buf[s], already validated) into the Telemetry arrays.
    The offsets are those of bridge.mavlink.codec.HOT_WIRE (checked against the dialect at start-up)."""
    p0 = s + HEADER_LEN
    plen = np.int64(buf[s + 1])
    if kind == K_IMU:  # HIGHRES_IMU: time_usec u64, xacc.. f32
        ti[I_IMU] = _get_i64(buf, p0, plen, 0, 8, False)
        _f32s(buf, p0, plen, 8, tf, F_ACCEL, 3, True)
        _f32s(buf, p0, plen, 20, tf, F_GYRO, 3, True)
    elif kind == K_ODOM:  # ODOMETRY: t u64, x y z, q[4], vx vy vz, rates, cov.. frame, child
        ti[I_ODOM] = _get_i64(buf, p0, plen, 0, 8, False)
        _f32s(buf, p0, plen, 8, tf, F_P, 3, True)
        w = _get_f32(buf, p0, plen, 20)
        x = _get_f32(buf, p0, plen, 24)
        y = _get_f32(buf, p0, plen, 28)
        z = _get_f32(buf, p0, plen, 32)
        vx = _get_f32(buf, p0, plen, 36)
        vy = _get_f32(buf, p0, plen, 40)
        vz = _get_f32(buf, p0, plen, 44)
        if _get_uint(buf, p0, plen, 229, 1) == MAV_FRAME_BODY_FRD:  # child_frame_id
            # bridge.mavlink.codec._rotate, the same operations in the same order
            tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
            vx, vy, vz = (
                vx + w * tx + (y * tz - z * ty),
                vy + w * ty + (z * tx - x * tz),
                vz + w * tz + (x * ty - y * tx),
            )
        tf[F_V] = vx
        tf[F_V + 1] = -vy
        tf[F_V + 2] = -vz
        tf[F_Q] = w
        tf[F_Q + 1] = x
        tf[F_Q + 2] = -y
        tf[F_Q + 3] = -z
    elif kind == K_ESC:  # ESC_STATUS: t u64, rpm i32[4], voltage f32[4], current f32[4], index
        base = np.int64(_get_uint(buf, p0, plen, 56, 1))
        if ti[I_HAS_ESC] == 0:
            for i in range(6):
                tf[F_OMEGA + i] = 0.0
            ti[I_HAS_ESC] = 1
        for i in range(4):
            if base + i < 6:
                tf[F_OMEGA + base + i] = float(_get_i64(buf, p0, plen, 8 + 4 * i, 4, True)) / RAD_S_TO_RPM
        ti[I_ESC] = _get_i64(buf, p0, plen, 0, 8, False)
    elif kind == K_FT:  # FT_SAMPLE: t u64, force f32[3], torque f32[3]
        ti[I_FT] = _get_i64(buf, p0, plen, 0, 8, False)
        _f32s(buf, p0, plen, 8, tf, F_FT, 6, False)
        ti[I_HAS_FT] = 1
    elif kind == K_TRUTH:  # SIM_GROUND_TRUTH: t, position, velocity, q, angular_velocity, ...
        ti[I_TRUTH] = _get_i64(buf, p0, plen, 0, 8, False)
        _f32s(buf, p0, plen, 8, tf, F_TP, 3, True)
        _f32s(buf, p0, plen, 20, tf, F_TV, 3, True)
        _f32s(buf, p0, plen, 32, tf, F_TQ, 4, False)
        tf[F_TQ + 2] = -tf[F_TQ + 2]
        tf[F_TQ + 3] = -tf[F_TQ + 3]
        _f32s(buf, p0, plen, 48, tf, F_TW, 3, True)
        _f32s(buf, p0, plen, 60, tf, F_TOMEGA, 6, False)
        _f32s(buf, p0, plen, 84, tf, F_TWRENCH, 6, False)
        tf[F_TCONTACT] = 1.0 if _get_uint(buf, p0, plen, 108, 1) != 0 else 0.0
        ti[I_HAS_TRUTH] = 1


# ---------------------------------------------------------------- sending: the plant's telemetry
# stream kinds of pack_telemetry, in the order given
S_TRUTH, S_IMU, S_ODOM, S_ESC, S_FT, S_LPOS, S_ATT, S_ATTQ = range(8)


@njit(cache=True)
def _payload_zero(out: np.ndarray, pos: int, size: int) -> int:
    p0 = pos + HEADER_LEN
    for i in range(size):
        out[p0 + i] = 0
    return p0


@njit(cache=True)
def pack_telemetry(
    out: np.ndarray,
    streams: np.ndarray,
    tab: np.ndarray,
    t_us: int,
    p_W: np.ndarray,
    origin_W: np.ndarray,
    v_W: np.ndarray,
    q_WB: np.ndarray,
    gyro_B: np.ndarray,
    accel_B: np.ndarray,
    omega: np.ndarray,
    ft_S: np.ndarray,
    tp_W: np.ndarray,
    tv_W: np.ndarray,
    tq_WB: np.ndarray,
    tw_B: np.ndarray,
    tomega: np.ndarray,
    twrench_C: np.ndarray,
    flags: int,
    seq: int,
    sysid: int,
    compid: int,
    ends: np.ndarray,
) -> int:
    """The frames of ``streams`` (S_* kinds) back to back from out[0]; frame j ends at ends[j].
    Returns the number of frames. ``tab`` rows: message id, CRC_EXTRA, payload size of each
    stream kind (columns S_*). ``flags``: bit 0 an FT sample is given, bit 1 in contact. The
    ``t*`` arrays: SIM_GROUND_TRUTH's fields in core frames (p, v, q, w, ω, contact wrench).
    The same numbers as bridge.mavlink.codec.telemetry_values / truth_values."""
    has_ft = flags & 1 != 0
    pos = 0
    k = 0
    px = p_W[0] - origin_W[0]
    py = -(p_W[1] - origin_W[1])
    pz = -(p_W[2] - origin_W[2])
    qw, qx, qy, qz = q_WB[0], q_WB[1], -q_WB[2], -q_WB[3]
    wx, wy, wz = gyro_B[0], -gyro_B[1], -gyro_B[2]
    boot_ms = (t_us // 1000) & 0xFFFFFFFF
    for s in streams:
        if s == S_FT and not has_ft:
            continue
        nesc = 2 if s == S_ESC else 1
        for e in range(nesc):
            size = tab[2, s]
            p0 = _payload_zero(out, pos, size)
            if s == S_TRUTH:
                _put_int(out, p0, 8, t_us)
                for i in range(3):
                    sg = 1.0 if i == 0 else -1.0  # (x, −y, −z): W → NED, FLU → FRD
                    _put_f32(out, p0 + 8 + 4 * i, sg * tp_W[i])
                    _put_f32(out, p0 + 20 + 4 * i, sg * tv_W[i])
                    _put_f32(out, p0 + 48 + 4 * i, sg * tw_B[i])
                for i in range(4):
                    _put_f32(out, p0 + 32 + 4 * i, -tq_WB[i] if i >= 2 else tq_WB[i])
                for i in range(6):
                    _put_f32(out, p0 + 60 + 4 * i, tomega[i])
                    _put_f32(out, p0 + 84 + 4 * i, twrench_C[i])
                out[p0 + 108] = 1 if flags & 2 else 0
            elif s == S_IMU:
                _put_int(out, p0, 8, t_us)
                _put_f32(out, p0 + 8, accel_B[0])
                _put_f32(out, p0 + 12, -accel_B[1])
                _put_f32(out, p0 + 16, -accel_B[2])
                _put_f32(out, p0 + 20, wx)
                _put_f32(out, p0 + 24, wy)
                _put_f32(out, p0 + 28, wz)
                _put_f32(out, p0 + 56, 25.0)  # temperature
                _put_int(out, p0 + 60, 2, 0x3F)  # fields_updated: accel | gyro
            elif s == S_ODOM:
                _put_int(out, p0, 8, t_us)
                _put_f32(out, p0 + 8, px)
                _put_f32(out, p0 + 12, py)
                _put_f32(out, p0 + 16, pz)
                _put_f32(out, p0 + 20, qw)
                _put_f32(out, p0 + 24, qx)
                _put_f32(out, p0 + 28, qy)
                _put_f32(out, p0 + 32, qz)
                # bridge.mavlink.codec._rotate_inv(q, w_to_ned(v_W)): the same operations, same order
                vx, vy, vz = v_W[0], -v_W[1], -v_W[2]
                w, x, y, z = qw, -qx, -qy, -qz
                tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
                _put_f32(out, p0 + 36, vx + w * tx + (y * tz - z * ty))
                _put_f32(out, p0 + 40, vy + w * ty + (z * tx - x * tz))
                _put_f32(out, p0 + 44, vz + w * tz + (x * ty - y * tx))
                _put_f32(out, p0 + 48, wx)
                _put_f32(out, p0 + 52, wy)
                _put_f32(out, p0 + 56, wz)
                for i in range(42):  # pose and velocity covariance: unknown
                    _put_f32(out, p0 + 60 + 4 * i, np.nan)
                out[p0 + 228] = 1  # frame_id MAV_FRAME_LOCAL_NED
                out[p0 + 229] = 12  # child_frame_id MAV_FRAME_BODY_FRD
                out[p0 + 232] = 100  # quality
            elif s == S_ESC:
                _put_int(out, p0, 8, t_us)
                for i in range(4):
                    r: Any = 0
                    if 4 * e + i < 6:
                        r = int(np.rint(omega[4 * e + i] * RAD_S_TO_RPM))
                    _put_int(out, p0 + 8 + 4 * i, 4, r)
                out[p0 + 56] = 4 * e  # index
            elif s == S_FT:
                _put_int(out, p0, 8, t_us)
                for i in range(6):
                    _put_f32(out, p0 + 8 + 4 * i, ft_S[i])
                out[p0 + 33] = 5  # status: valid | simulated (frame 0 at 32)
            elif s == S_LPOS:
                _put_int(out, p0, 4, boot_ms)
                _put_f32(out, p0 + 4, px)
                _put_f32(out, p0 + 8, py)
                _put_f32(out, p0 + 12, pz)
                _put_f32(out, p0 + 16, v_W[0])
                _put_f32(out, p0 + 20, -v_W[1])
                _put_f32(out, p0 + 24, -v_W[2])
            elif s == S_ATT:  # bridge.mavlink.codec._euler_frd
                _put_int(out, p0, 4, boot_ms)
                roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
                sp = 2 * (qw * qy - qz * qx)
                pitch = math.asin(max(-1.0, min(1.0, sp)))
                yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
                _put_f32(out, p0 + 4, roll)
                _put_f32(out, p0 + 8, pitch)
                _put_f32(out, p0 + 12, yaw)
                _put_f32(out, p0 + 16, wx)
                _put_f32(out, p0 + 20, wy)
                _put_f32(out, p0 + 24, wz)
            elif s == S_ATTQ:
                _put_int(out, p0, 4, boot_ms)
                _put_f32(out, p0 + 4, qw)
                _put_f32(out, p0 + 8, qx)
                _put_f32(out, p0 + 12, qy)
                _put_f32(out, p0 + 16, qz)
                _put_f32(out, p0 + 20, wx)
                _put_f32(out, p0 + 24, wy)
                _put_f32(out, p0 + 28, wz)
            pos = finish(out, pos, size, tab[0, s], tab[1, s], seq + k, sysid, compid)
            ends[k] = pos
            k += 1
    return k


_warm = False


def warm_up() -> None:
    """Load (or compile once) every kernel of this module with the argument types it is called
    with, so that none compiles on a running clock (the link's encoder and decoder call it
    before a link opens; later calls return at once)."""
    global _warm
    if _warm:
        return
    i8 = np.zeros(64, np.int64)
    buf = np.zeros(512, np.uint8)
    f8 = np.zeros(NF)
    ids = np.array([105], np.int64)
    crcx = np.array([93], np.int64)
    meta = np.zeros((4, 3), np.int64)
    ro = np.frombuffer(bytes(512), np.uint8)  # received datagrams are read-only arrays
    ti = np.zeros(NI, np.int64)
    for b in (buf, ro):
        crc_x25(b, 0, 4, 0xFFFF)
        pack_frame(buf, 0, b[:4], 105, 93, 0, 1, 1)
        scan(b, 0, ids, crcx, meta)
        for kind in (K_IMU, K_ODOM, K_ESC, K_FT, K_TRUTH):
            fold(f8, ti, b, 0, kind)
    z3, z4, z6 = np.zeros(3), np.zeros(4), np.zeros(6)
    pack_telemetry(
        buf,
        np.zeros(0, np.int64),
        np.zeros((3, 8), np.int64),
        0,
        z3,
        z3,
        z3,
        z4,
        z3,
        z3,
        z6,
        z6,
        z3,
        z3,
        z4,
        z3,
        z6,
        z6,
        0,
        0,
        1,
        1,
        i8,
    )
    finish(buf, 0, 4, 105, 93, 0, 1, 1)
    for k in (crc_x25, finish, pack_frame, scan, fold, pack_telemetry):
        k.disable_compile()  # a call with other types raises TypeError, never compiles
    _warm = True
