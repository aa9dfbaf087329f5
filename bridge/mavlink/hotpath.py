"""The MAVLink 2 hot path: per-period messages framed and parsed without pymavlink's objects.

Every control period the plant sends ~6 telemetry messages and the controller answers with a
setpoint. pymavlink builds a Python object per message, packs fields one by one and computes the
checksum in Python; here each hot message is one precompiled ``struct`` call plus a compiled CRC,
and parsing yields one small :class:`HotFrame` (header fields and the unpacked payload tuple).
Everything else (commands, parameters, tlog reading) stays with the full pymavlink dialect, and
:class:`bridge.mavlink.link.Endpoint` hands every frame this module does not accept to pymavlink's own
parser, so what is rejected, and why, does not change.

Wire format (MAVLink 2, as pymavlink and the C library write it)::

    0xFD | len | incompat | compat | seq | sysid | compid | msgid (u24 LE) | payload | crc (u16 LE)
    [ | link_id (u8) | timestamp (u48 LE, 10 µs since 2015-01-01) | signature (6 B) ]

- payload: the message's fields in wire order (sorted by type size, extensions last),
  little-endian; the sender strips trailing zero bytes (at least one byte stays), the receiver
  zero-extends a short payload and ignores bytes beyond the fields it knows (a newer dialect's
  extensions).
- crc: CRC-16/MCRF4XX (the "X.25" of the MAVLink docs: poly 0x1021 reflected, init 0xFFFF, no
  final xor) over everything after the magic byte up to the payload's end, then the message's
  CRC_EXTRA byte.
- signature: incompat bit 0 set; the first 6 bytes of SHA-256(key ‖ frame up to and including
  the timestamp); the timestamp increases by at least one per frame on a link
  (:mod:`bridge.mavlink.signing` verifies).

CRC implementation. ``fastcrc`` (a compiled Rust extension, already required by pymavlink ≥ 2.4.4x,
which uses it for the same checksum): 0.22 µs per 60-byte frame here. Without it, the stdlib's
``binascii.crc_hqx`` (CRC-CCITT, the unreflected form of the same polynomial) computes it on
bit-reversed bytes: 0.85 µs. A table-driven loop in Python costs 26 µs (pymavlink's fallback).
"""

from __future__ import annotations

import binascii
import hashlib
import itertools
import struct
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from bridge.mavlink import fastcodec

MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
HEADER_LEN = 10
SIG_LEN = 13
_HEADER = struct.Struct("<BBBBBBBHB")  # magic len incompat compat seq sysid compid msgid_lo16 hi8
_SIG_HEAD = struct.Struct("<BIH")  # link id, timestamp low 32 bits, high 16 bits
_CRC = struct.Struct("<H")

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _crc_binascii(data: Any, initial: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX from binascii's unreflected CRC-CCITT on bit-reversed bytes."""

    def rev16(x: int) -> int:
        return _REV8[x & 0xFF] << 8 | _REV8[x >> 8]

    return rev16(binascii.crc_hqx(bytes(data).translate(_REV8), rev16(initial)))


crc16: Callable[..., int]
try:
    from fastcrc.crc16 import mcrf4xx as crc16
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink
    crc16 = _crc_binascii


class Layout:
    """One hot message: id, CRC_EXTRA, the wire-order ``struct`` and where each field sits in the
    unpacked tuple. Built from the generated pymavlink class, so it always matches the dialect;
    ``wire_fields`` (name, count) in wire order is what the caller's encoder assumes — a dialect
    whose layout differs raises here, at start-up, instead of sending wrong bytes."""

    def __init__(self, msg_class: Any, wire_fields: tuple[tuple[str, int], ...]) -> None:
        self.name: str = msg_class.msgname
        self.msg_id: int = int(msg_class.id)
        self.crc_extra: int = int(msg_class.crc_extra)
        self.crc_extra_b = bytes([self.crc_extra])
        self.struct: struct.Struct = msg_class.unpacker
        self.size = self.struct.size
        have = tuple(zip(msg_class.ordered_fieldnames, msg_class.lengths, strict=True))
        if have != wire_fields:
            raise RuntimeError(
                f"dialect's {self.name} wire layout {have} differs from the hot "
                f"path's {wire_fields} (bridge/mavlink/codec.py HOT_WIRE)"
            )
        self.index: dict[str, int | slice] = {}
        i = 0
        for name, n in wire_fields:
            self.index[name] = i if n == 1 else slice(i, i + n)
            i += n
        self._id_lo, self._id_hi = self.msg_id & 0xFFFF, self.msg_id >> 16

    def field(self, values: tuple[Any, ...], name: str) -> Any:
        """A field of an unpacked payload, as pymavlink gives it (arrays as lists)."""
        ix = self.index[name]
        return list(values[ix]) if isinstance(ix, slice) else values[ix]


class Batch:
    """Several hot frames built by one compiled call (:mod:`bridge.mavlink.fastcodec`), e.g. the
    plant's telemetry of a period (:class:`bridge.mavlink.batch.TelemetryBatch`). ``pack`` writes the
    unsigned frames back to back into ``out`` from offset 0 with sequence numbers from ``seq``,
    frame j ending at ``ends[j]``, and returns their number; ``items`` gives the same frames as
    ``(Layout, wire-order values)`` for :meth:`Encoder.frame` (the signed path)."""

    def pack(self, out: np.ndarray, seq: int, sysid: int, compid: int, ends: np.ndarray) -> int:
        raise NotImplementedError

    def items(self) -> list[tuple[Layout, tuple[Any, ...]]]:
        raise NotImplementedError


class Encoder:
    """Frames for one sender. Shares the sequence counter and the signing state (key, link id,
    timestamp) with the endpoint's pymavlink ``MAVLink`` object, so hot frames and pymavlink
    frames interleave on one link as one stream."""

    def __init__(self, mav: Any) -> None:
        fastcodec.warm_up()
        self.mav = mav
        self._key: bytes | None = None
        self._h0: Any = None
        self.out = np.zeros(8192, np.uint8)  # compiled batches are framed here
        self.ends = np.zeros(64, np.int64)

    def batch(self, b: Batch) -> list[bytes]:
        """The frames of a :class:`Batch`: compiled in one call when the link does not sign,
        else through :meth:`frame`, which signs (the same bytes either way)."""
        mav = self.mav
        if mav.signing.sign_outgoing:
            return [self.frame(lay, v) for lay, v in b.items()]
        n = b.pack(self.out, mav.seq, mav.srcSystem, mav.srcComponent, self.ends)
        mav.seq = (mav.seq + n) & 0xFF
        if n == 0:
            return []
        data = self.out[: self.ends[n - 1]].tobytes()
        if n == 1:
            return [data]
        cuts = [0, *self.ends[:n].tolist()]
        return [data[a:z] for a, z in itertools.pairwise(cuts)]

    def batch_bytes(self, b: Batch) -> tuple[bytes, int]:
        """:meth:`batch` as one ``bytes`` (the datagram) and its number of frames."""
        mav = self.mav
        if mav.signing.sign_outgoing:
            frames = self.batch(b)
            return b"".join(frames), len(frames)
        n = b.pack(self.out, mav.seq, mav.srcSystem, mav.srcComponent, self.ends)
        mav.seq = (mav.seq + n) & 0xFF
        return (self.out[: self.ends[n - 1]].tobytes() if n else b""), n

    def frame(self, lay: Layout, values: Iterable[Any]) -> bytes:
        """One frame of ``lay`` from its flattened wire-order field values. (One frame costs
        about the same framed by a compiled call — numba's dispatch of 8 arguments against two
        fastcrc calls — so single frames stay here; whole datagrams go through :meth:`batch`.)"""
        return self.frame_payload(lay, lay.struct.pack(*values))

    def frame_payload(self, lay: Layout, payload: bytes) -> bytes:
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2: trailing zeros are not sent
        mav = self.mav
        sg = mav.signing
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        signed = bool(sg.sign_outgoing)
        buf = (
            _HEADER.pack(
                MAGIC_V2,
                len(payload),
                IFLAG_SIGNED if signed else 0,
                0,
                seq,
                mav.srcSystem,
                mav.srcComponent,
                lay._id_lo,
                lay._id_hi,
            )
            + payload
        )
        buf += _CRC.pack(crc16(lay.crc_extra_b, crc16(memoryview(buf)[1:])))
        if not signed:
            return buf
        ts = sg.timestamp
        buf += _SIG_HEAD.pack(sg.link_id, ts & 0xFFFFFFFF, ts >> 32)
        sg.timestamp = ts + 1
        key = bytes(sg.secret_key)
        if key != self._key:  # SHA-256 state after the key, copied per frame
            self._key, self._h0 = key, hashlib.sha256(key)
        h = self._h0.copy()
        h.update(buf)
        return buf + h.digest()[:6]


class HotFrame:
    """A parsed hot frame: header fields, the raw frame (for signature checks and tlogs) and the
    payload unpacked in wire order (``_values``, unpacked on first use: the telemetry the
    controller folds in is read straight from the datagram by :func:`bridge.mavlink.fastcodec.fold`,
    through ``_data``/``_off``, the received datagram and the frame's start in it). Quacks like a
    pymavlink message for the link's bookkeeping (``get_type``, ``get_srcSystem``, ...) and for
    field access by name. Its own attributes start with ``_``, as pymavlink's do: no MAVLink
    field name does (a message may have a field ``seq``, as PROPELLER_SPEED_SETPOINT has)."""

    __slots__ = ("_buf", "_comp", "_data", "_layout", "_off", "_seq", "_signed", "_sys", "_vals")

    def __init__(
        self,
        layout: Layout,
        seq: int,
        src_system: int,
        src_component: int,
        buf: bytes,
        values: tuple[Any, ...] | None = None,
        data: Any = None,
        off: int = 0,
    ) -> None:
        self._layout = layout
        self._seq = seq
        self._sys = src_system
        self._comp = src_component
        self._buf = buf
        self._vals = values
        self._signed = False
        if data is None:
            data, off = np.frombuffer(buf, np.uint8), 0
        self._data = data
        self._off = off

    @property
    def _values(self) -> tuple[Any, ...]:
        v = self._vals
        if v is None:
            lay, buf = self._layout, self._buf
            plen = buf[1]
            if plen >= lay.size:  # longer: a newer dialect's extension fields, ignored
                v = lay.struct.unpack_from(buf, HEADER_LEN)
            else:  # MAVLink 2 truncation: zero-extend
                v = lay.struct.unpack(buf[HEADER_LEN : HEADER_LEN + plen] + bytes(lay.size - plen))
            self._vals = v
        return v

    def get_type(self) -> str:
        return self._layout.name

    def get_msgId(self) -> int:
        return self._layout.msg_id

    def get_seq(self) -> int:
        return self._seq

    def get_srcSystem(self) -> int:
        return self._sys

    def get_srcComponent(self) -> int:
        return self._comp

    def get_msgbuf(self) -> bytes:
        return self._buf

    def __getattr__(self, name: str) -> Any:
        # called only for names that are not slots: the message's fields
        try:
            return self._layout.field(self._values, name)
        except KeyError:
            raise AttributeError(f"{self._layout.name} has no field {name!r}") from None

    def __repr__(self) -> str:
        lay = self._layout
        fields = ", ".join(f"{n}={lay.field(self._values, n)!r}" for n in lay.index)
        return f"HotFrame({lay.name} {self._sys}/{self._comp} #{self._seq}: {fields})"


class Decoder:
    """Accepts a complete, well-formed hot frame at the start of a buffer, or declines.

    ``take(data, start)`` returns ``(frame, end)`` for a MAVLink 2 frame of a hot message id whose
    length fits inside ``data``, whose incompat flags are known and whose CRC (with CRC_EXTRA)
    matches; otherwise ``(None, start)``: anything else — a non-hot id, MAVLink 1, junk, a
    truncated or corrupted frame — is left to pymavlink's robust parser, which counts and
    rejects it exactly as before. Signatures are checked by the caller
    (:class:`bridge.mavlink.signing.Verifier`), as for pymavlink's messages. Never raises on any input.
    The checks run compiled, a whole datagram per call (:func:`bridge.mavlink.fastcodec.scan`).
    """

    def __init__(self, layouts: Iterable[Layout]) -> None:
        fastcodec.warm_up()
        self.layouts = {lay.msg_id: lay for lay in layouts}
        self._tables = fastcodec.Tables(self.layouts.values())
        self._meta = np.zeros((64, 3), np.int64)

    def take_all(self, data: bytes) -> tuple[list[HotFrame], int]:
        """The hot frames at the start of ``data``, back to back, and where they end."""
        frames: list[HotFrame] = []
        arr = np.frombuffer(data, np.uint8)
        tabs, meta = self._tables, self._meta
        lays, ids, crcx, scan = tabs.layouts, tabs.ids, tabs.crc_extra, fastcodec.scan
        i = 0
        while True:
            k = scan(arr, i, ids, crcx, meta)
            for slot, s, e in meta[:k].tolist():
                frames.append(
                    HotFrame(lays[slot], data[s + 4], data[s + 5], data[s + 6], data[s:e], None, arr, s)
                )
            if k:
                i = int(meta[k - 1, 2])
            if k < len(meta):
                return frames, i

    def take(
        self, data: bytes, start: int = 0, view: memoryview | None = None
    ) -> tuple[HotFrame | None, int]:
        """One frame at ``data[start:]`` (``view``: unused, kept for callers that pass one)."""
        arr = np.frombuffer(data, np.uint8)
        meta = self._meta[:1]
        if fastcodec.scan(arr, start, self._tables.ids, self._tables.crc_extra, meta) == 0:
            return None, start
        slot, s, e = meta[0].tolist()
        lay = self._tables.layouts[slot]
        return HotFrame(lay, data[s + 4], data[s + 5], data[s + 6], bytes(data[s:e]), None, arr, s), e
