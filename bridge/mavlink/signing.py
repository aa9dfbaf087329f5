"""MAVLink 2 message signing with the signature checked BEFORE the stream timestamp is updated.

Key file (``--signing-key FILE``): either exactly 32 raw bytes, or 64 hexadecimal characters
(surrounding whitespace and a trailing newline allowed). Anything else is refused.

Signature (MAVLink 2, docs/facts.md §7): a 13-byte trailer ``link_id (u8) | timestamp (u48, units of
10 µs since 2015-01-01 00:00 UTC) | sig (6 B)`` with ``sig = SHA-256(key ‖ frame[:-6])[:6]``,
where ``frame[:-6]`` is header, payload, CRC, link id and timestamp.

Why not pymavlink's ``check_signature``: in pymavlink ≤ 2.4.50 it stores the frame's timestamp
for its (link, sysid, compid) stream *before* it compares the signature, so one forged frame with
the peer's ids and timestamp 2⁴⁸−1 makes every later genuine frame "old" (a lock-out). The C
library checks the signature first; :class:`Verifier` does the same: a frame only advances the
stream's timestamp after its signature matched.

Policy (PX4-like): HEARTBEAT (0) and RADIO_STATUS (109) are accepted unsigned; everything else
must carry a valid signature with a timestamp strictly newer than the last one accepted on its
stream; MAVLink 1 frames (which cannot be signed) are refused outright. A new stream is
accepted if its timestamp is at most 60 s behind the local signing clock (as the C library does).
"""

from __future__ import annotations

import hashlib
import hmac
import time
from pathlib import Path
from typing import Any

from thex_sitl.errors import InputError

EPOCH_2015_S = 1420070400  # MAVLink signing epoch, Unix seconds
UNSIGNED_OK = frozenset({0, 109})  # HEARTBEAT, RADIO_STATUS (PX4 accepts them unsigned)
NEW_STREAM_MAX_LAG = 60 * 100_000  # 60 s in 10 µs units
TS_MAX = (1 << 48) - 1
SIG_LEN = 13
IFLAG_SIGNED = 0x01


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret from a key file (32 raw bytes or 64 hex characters)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:  # the user's file (--signing-key): one line, as a bad one is
        raise InputError(f"{path}: cannot read the signing key ({exc.strerror})") from exc
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise InputError(f"{path}: a signing key is 32 raw bytes or 64 hex characters (got {len(data)} bytes)")


def clock_timestamp(now_s: float | None = None) -> int:
    """The signing clock: 10 µs units since 2015-01-01 (48 bits)."""
    t = time.time() if now_s is None else now_s
    return min(TS_MAX, max(0, int((t - EPOCH_2015_S) * 100_000)))


def setup_outgoing(mav: Any, key: bytes, link_id: int = 0) -> None:
    """Sign every frame ``mav`` packs (pymavlink's signer; it adds 1 per frame to the stamp)."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = max(mav.signing.timestamp, clock_timestamp())


def signature_of(key: bytes, frame_without_sig: bytes | bytearray) -> bytes:
    return hashlib.sha256(bytes(key) + bytes(frame_without_sig)).digest()[:6]


def sign_frame(
    key: bytes, frame: bytes | bytearray, timestamp: int, link_id: int = 0, crc_extra: int | None = None
) -> bytes:
    """Sign an unsigned MAVLink 2 frame (for tests and tools: craft a frame with any stamp).

    Sets the signed incompat flag and recomputes the CRC, which covers the header including
    that flag (CRC-16/MCRF4XX over ``frame[1:-2]`` then ``crc_extra``; the message's
    ``crc_extra`` is looked up in the thex dialect unless given)."""
    from pymavlink.generator.mavcrc import x25crc

    buf = bytearray(frame[:-2])
    buf[2] |= IFLAG_SIGNED
    if crc_extra is None:
        from bridge.mavlink import dialect

        msg_id = buf[7] | buf[8] << 8 | buf[9] << 16
        crc_extra = int(dialect.load().mavlink_map[msg_id].crc_extra)
    crc = x25crc(bytes(buf[1:]))
    crc.accumulate(bytes([crc_extra]))
    buf += crc.crc.to_bytes(2, "little")
    buf += bytes([link_id]) + int(timestamp).to_bytes(6, "little")
    return bytes(buf + signature_of(key, buf))


class Verifier:
    """Accept/reject incoming frames; ``check`` returns None (accept) or a reason string.

    Reasons: ``mavlink1``, ``unsigned``, ``bad_signature``, ``replay`` (timestamp not newer than
    the stream's last accepted one), ``stale_stream`` (new stream > 60 s behind our clock)."""

    def __init__(self, key: bytes, unsigned_ok: frozenset[int] = UNSIGNED_OK) -> None:
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.key = bytes(key)
        self.unsigned_ok = unsigned_ok
        self.stream_ts: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray, msg_id: int, src_system: int, src_component: int) -> str | None:
        if not frame or frame[0] != 0xFD:
            return "mavlink1"  # cannot be signed: accepting it would be a downgrade hole
        if not frame[2] & IFLAG_SIGNED:
            return None if msg_id in self.unsigned_ok else "unsigned"
        if len(frame) < 12 + SIG_LEN:
            return "bad_signature"
        # 1. the signature, over everything but its own 6 bytes
        if not hmac.compare_digest(signature_of(self.key, frame[:-6]), bytes(frame[-6:])):
            return "bad_signature"
        # 2. only then the timestamp (a forged frame can no longer move the stream forward)
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, src_system, src_component)
        last = self.stream_ts.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_MAX_LAG < clock_timestamp():
            return "stale_stream"
        self.stream_ts[stream] = ts
        return None
