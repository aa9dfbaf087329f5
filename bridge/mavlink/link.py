"""MAVLink endpoints over UDP, TCP and serial devices (non-blocking, select-driven, no threads).

Connection strings (the same for ``thex-sitl plant --link`` and ``controller --connect``):

- ``udp:HOST:PORT[:REMOTE_PORT]`` / ``udpin:HOST:PORT``: bind HOST:PORT and answer every peer
  that sends to it (PX4 and MAVSDK ``udp://`` semantics); with REMOTE_PORT also stream to
  HOST:REMOTE_PORT before any peer is known (how PX4 streams to 14540/14550 unasked).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port.
- ``tcpin:HOST:PORT``: listen and accept clients; ``tcp:HOST:PORT``: connect (retried).
- ``serial:DEVICE[:BAUD]`` or a bare ``/dev/...`` path: a serial device (pty in tests), raw mode.

Frames are parsed with the dialect's own ``MAVLink`` class with robust parsing (junk becomes a
counted bad-data event, never a stall), except the per-period messages, which
:mod:`bridge.mavlink.hotpath` frames and parses (complete, CRC-valid frames only; whatever it declines
goes to pymavlink's parser). Sequence gaps per (sysid, compid) are counted as lost.

Receive pipeline (``read``), every rejection counted in ``stats.rejected[reason]`` and passed to
``on_reject`` (the flight record): ``bad_prefix`` (a run of bytes that is not a frame start),
``bad_crc`` (complete frame, CRC with CRC_EXTRA wrong), ``bad_length`` (a datagram ends inside a
frame: declared length longer than the bytes; a payload longer than the message is a newer
version's extension fields and is accepted, as MAVLink 2 requires), ``bad_flags``
(unknown incompat flags), ``bad_decode``, ``unknown_msg`` (id not in the dialect: its CRC cannot
be checked), ``foreign_sender`` (sysid/compid not in ``peers``), and with signing
``mavlink1``, ``unsigned``, ``bad_signature``, ``replay``, ``stale_stream``
(:mod:`bridge.mavlink.signing`). After a bad frame the parser rescans from the byte after its start
(a corrupted length cannot swallow the next genuine frame); a UDP datagram is parsed on its
own (a truncated frame never joins the next datagram). Nothing received can raise.
A UDP peer address is learned only from a datagram that held an accepted frame.
"""

from __future__ import annotations

import os
import select
import socket
import termios
import time
import tty
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from bridge.mavlink import codec, dialect, hotpath
from bridge.mavlink import signing as S
from bridge.mavlink.perf import PeriodSplit
from bridge.mavlink.record import Tlog
from thex_sitl.errors import InputError

_BAUDS = {
    b: getattr(termios, f"B{b}")
    for b in (
        9600,
        19200,
        38400,
        57600,
        115200,
        230400,
        460800,
        500000,
        921600,
        1000000,
        1500000,
        2000000,
        3000000,
    )
    if hasattr(termios, f"B{b}")
}


@dataclass
class LinkStats:
    rx_msgs: int = 0
    tx_msgs: int = 0
    rx_bytes: int = 0
    tx_bytes: int = 0
    bad_data: int = 0
    lost: int = 0
    signed: int = 0
    last_seq: dict[tuple[int, int], int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> count

    def counters(self) -> dict[str, Any]:
        return {
            "rx_msgs": self.rx_msgs,
            "tx_msgs": self.tx_msgs,
            "rx_bytes": self.rx_bytes,
            "tx_bytes": self.tx_bytes,
            "bad_data": self.bad_data,
            "lost": self.lost,
            "signed": self.signed,
            "rejected": dict(self.rejected),
        }


FRAME_REASONS = (
    "bad_crc",
    "bad_length",
    "bad_flags",
    "bad_decode",
    "unknown_msg",
    "foreign_sender",
    "mavlink1",
    "unsigned",
    "bad_signature",
    "replay",
    "stale_stream",
)


def classify(reason: str) -> str:
    """pymavlink's BAD_DATA reason text → a counter name."""
    r = reason.lower()
    if r.startswith("bad prefix") or "prefix" in r:
        return "bad_prefix"
    if "crc" in r:
        return "bad_crc"
    if "length" in r:
        return "bad_length"
    if "incompat" in r:
        return "bad_flags"
    if "signature" in r:
        return "bad_signature"
    return "bad_decode"


def _reset_parser(mav: Any) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = 8  # HEADER_LEN_V1 + 2, pymavlink's idle state


def _at_v2_magic(mav: Any) -> bool:
    """pymavlink's buffer holds more bytes and the next is a MAVLink 2 start: worth handing back
    to the hot path. (Junk stays with pymavlink, which reports it byte by byte; copying the rest
    of the buffer out for every junk byte would make bad input quadratic.)"""
    return mav.buf_len() > 0 and mav.buf[mav.buf_index] == hotpath.MAGIC_V2


def is_loopback(host: str) -> bool:
    try:
        return socket.gethostbyname(host or "127.0.0.1").startswith("127.")
    except OSError:
        return False


def parse_url(url: str) -> tuple[str, list[str]]:
    if url.startswith("/dev/") or url.startswith("COM"):
        return "serial", [url]
    kind, _, rest = url.partition(":")
    if kind in ("udp", "udpin", "udpout", "tcp", "tcpin", "serial"):
        return kind, rest.split(":") if kind != "serial" else rest.rsplit(":", 1)
    raise InputError(f"unknown connection string {url!r} (udp:, udpout:, tcp:, tcpin:, serial:)")


class _Channel:
    """One byte stream or datagram socket with its own parser state."""

    def __init__(
        self, mav: Any, fd: int, kind: str, sock: socket.socket | None = None, addr: Any = None
    ) -> None:
        self.mav = mav
        self.fd = fd
        self.kind = kind
        self.sock = sock
        self.addr = addr


class Endpoint:
    """A MAVLink endpoint: ``send(msg)``, ``poll(timeout) -> [msg]``, ``fds()``, ``close()``."""

    def __init__(
        self,
        url: str,
        src_system: int = 1,
        src_component: int = 1,
        connect_timeout_s: float = 10.0,
        signing_key: bytes | None = None,
        peers: set[tuple[int, int]] | None = None,
        on_reject: Any = None,
        hot: bool = True,
    ) -> None:
        """``signing_key``: sign every frame sent, verify every frame received
        (:class:`bridge.mavlink.signing.Verifier`); ``peers``: accept only these (sysid, compid)
        (None: anyone); ``on_reject(reason, frame_bytes, msg_or_None)``: called per rejection;
        ``hot``: parse the per-period messages with :mod:`bridge.mavlink.hotpath` (False: pymavlink only)."""
        self.d: ModuleType = dialect.load()
        self.layouts = codec.hot_layouts(self.d)
        self._hot_rx = hotpath.Decoder(self.layouts.values()) if hot else None
        self.url = url
        self.src_system = src_system
        self.src_component = src_component
        self.stats = LinkStats()
        self.peers = peers
        self.on_reject = on_reject
        self.verifier = S.Verifier(signing_key) if signing_key is not None else None
        self.kind, args = parse_url(url)
        self.bind_host: str | None = None
        self._peers: list[Any] = []  # UDP destinations
        self._chans: dict[int, _Channel] = {}
        self._listen: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._tx = self._new_mav()  # one sequence counter per endpoint (PX4: per link)
        if signing_key is not None:
            S.setup_outgoing(self._tx, signing_key)
        self._hot_tx = hotpath.Encoder(self._tx)  # shares _tx's sequence and signing state
        self.split = PeriodSplit()  # where the time goes (bridge.mavlink.perf); a node may share one
        self.tlog: Tlog | None = None
        if self.kind in ("udp", "udpin"):
            host, port = args[0] or "127.0.0.1", int(args[1])
            self.bind_host = host
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, port))
            s.setblocking(False)
            self._udp = s
            if len(args) > 2 and args[2]:
                self._peers.append((host, int(args[2])))
            self._add(_Channel(self._new_mav(), s.fileno(), "udp", s))
        elif self.kind == "udpout":
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.bind_host = "127.0.0.1" if is_loopback(args[0]) else "0.0.0.0"
            s.bind((self.bind_host, 0))
            s.setblocking(False)
            self._udp = s
            self._peers.append((args[0], int(args[1])))
            self._add(_Channel(self._new_mav(), s.fileno(), "udp", s))
        elif self.kind == "tcpin":
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.bind_host = args[0] or "127.0.0.1"
            s.bind((self.bind_host, int(args[1])))
            s.listen(4)
            s.setblocking(False)
            self._listen = s
        elif self.kind == "tcp":
            deadline = time.monotonic() + connect_timeout_s
            while True:
                try:
                    s = socket.create_connection((args[0], int(args[1])), timeout=1.0)
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.setblocking(False)
            self.bind_host = s.getsockname()[0]
            self._add(_Channel(self._new_mav(), s.fileno(), "tcp", s))
        else:  # serial
            dev = args[0]
            baud = int(args[1]) if len(args) > 1 and args[1] else 921600
            fd = os.open(dev, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            if baud in _BAUDS:
                attrs[4] = attrs[5] = _BAUDS[baud]
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
            self._add(_Channel(self._new_mav(), fd, "serial"))

    def describe(self) -> str:
        """Where this endpoint is reachable from, for the start-up banner."""
        if self.bind_host is None:
            return f"{self.url} (serial device)"
        if is_loopback(self.bind_host):
            where = "loopback only"
        else:
            where = f"NOT loopback: bound to {self.bind_host}, reachable from the network"
        sig = "signed" if self.verifier is not None else "unsigned"
        return f"{self.url} ({where}; {sig})"

    # ------------------------------------------------------------------ plumbing
    def _new_mav(self) -> Any:
        m = self.d.MAVLink(None, self.src_system, self.src_component)
        m.robust_parsing = True
        return m

    def _add(self, ch: _Channel) -> None:
        self._chans[ch.fd] = ch

    def fds(self) -> list[int]:
        out = list(self._chans)
        if self._listen is not None:
            out.append(self._listen.fileno())
        return out

    @property
    def connected(self) -> bool:
        return bool(self._chans) and (self.kind not in ("udp", "udpin") or bool(self._peers))

    # ------------------------------------------------------------------ sending
    def pack(self, msg: Any) -> bytes:
        return bytes(msg.pack(self._tx))

    def _sync_sign_clock(self) -> None:
        # pymavlink adds 1 per signed frame and never looks at the clock again: keep the stamp at
        # least at wall-clock time, so a restarted or second signer never trails our stream
        sg = self._tx.signing
        if sg.sign_outgoing:
            sg.timestamp = max(sg.timestamp, S.clock_timestamp())

    def send(self, msg: Any) -> None:
        self.send_many([msg])

    def send_many(self, msgs: list[Any]) -> None:
        """Pack several messages into one write (one datagram on UDP). Each item is a pymavlink
        message or, for the hot path, ``(name, flat wire-order values)`` of a hot message
        (:data:`bridge.mavlink.codec.HOT_WIRE`, e.g. from :func:`bridge.mavlink.codec.telemetry_values`), or a
        :class:`bridge.mavlink.hotpath.Batch` of them framed by one compiled call (e.g.
        :func:`bridge.mavlink.batch.telemetry_batch`)."""
        split = self.split
        split.mark("other")
        self._sync_sign_clock()
        tlog = self.tlog
        if tlog is None and len(msgs) == 1 and isinstance(msgs[0], hotpath.Batch):
            data, n = self._hot_tx.batch_bytes(msgs[0])  # the plant's period: one call
            self.stats.tx_msgs += n
            split.mark("codec")
            self.send_bytes(data)
            split.mark("syscalls")
            return
        bufs: list[bytes] = []
        lays, enc = self.layouts, self._hot_tx
        for msg in msgs:
            n0 = len(bufs)
            if type(msg) is tuple:
                bufs.append(enc.frame(lays[msg[0]], msg[1]))  # advances _tx.seq itself
            elif isinstance(msg, hotpath.Batch):
                bufs += enc.batch(msg)
            else:
                bufs.append(msg.pack(self._tx))
                self._tx.seq = (self._tx.seq + 1) % 256
            if tlog is not None:
                for b in bufs[n0:]:
                    tlog.write(b)
        self.stats.tx_msgs += len(bufs)
        data = b"".join(bufs)
        split.mark("codec")
        self.send_bytes(data)
        split.mark("syscalls")

    def send_bytes(self, buf: bytes) -> None:
        self.stats.tx_bytes += len(buf)
        for ch in list(self._chans.values()):
            try:
                if ch.kind == "udp":
                    assert self._udp is not None
                    for peer in self._peers:
                        self._udp.sendto(buf, peer)
                elif ch.kind == "tcp":
                    assert ch.sock is not None
                    ch.sock.sendall(buf)
                else:
                    _write_all(ch.fd, buf)
            except (BlockingIOError, ConnectionRefusedError):
                pass  # UDP peer gone or buffer full: a lossy link, as on real radios
            except OSError:
                if ch.kind == "tcp":
                    self._drop(ch)

    def _drop(self, ch: _Channel) -> None:
        self._chans.pop(ch.fd, None)
        if ch.sock is not None:
            ch.sock.close()

    # ------------------------------------------------------------------ receiving
    def poll(self, timeout_s: float = 0.0, wake_fds: tuple[int, ...] = ()) -> list[Any]:
        """Messages that arrive within ``timeout_s`` (returns as soon as something arrived, or
        as soon as one of ``wake_fds`` — another source's wake-up pipe — became readable; the
        caller drains those)."""
        fds = self.fds()
        if not fds and not wake_fds:
            time.sleep(timeout_s)
            return []
        self.split.mark("other")
        r, _, _ = select.select([*fds, *wake_fds], [], [], max(0.0, timeout_s))
        self.split.mark("waiting")
        out: list[Any] = []
        for fd in r:
            if fd not in wake_fds:
                out += self.read(fd)
        return out

    def read(self, fd: int) -> list[Any]:
        if self._listen is not None and fd == self._listen.fileno():
            try:
                s, addr = self._listen.accept()
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.setblocking(False)
                self._add(_Channel(self._new_mav(), s.fileno(), "tcp", s, addr))
            except BlockingIOError:
                pass
            return []
        ch = self._chans.get(fd)
        if ch is None:
            return []
        out: list[Any] = []
        split = self.split
        split.mark("other")
        for _ in range(64):  # drain what is queued, bounded
            try:
                if ch.kind == "udp":
                    assert ch.sock is not None
                    data, addr = ch.sock.recvfrom(65536)
                elif ch.kind == "tcp":
                    assert ch.sock is not None
                    data = ch.sock.recv(65536)
                    if not data:
                        self._drop(ch)
                        break
                else:
                    data = os.read(fd, 65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                if ch.kind != "udp":
                    self._drop(ch)
                break
            split.mark("syscalls")
            self.stats.rx_bytes += len(data)
            n0 = len(out)
            try:
                self._ingest(ch, data, out)
            except Exception as exc:  # never let received bytes kill the loop
                self._reject(f"parser_error:{type(exc).__name__}", data, None)
                _reset_parser(ch.mav)
            # Learn a UDP peer only from a datagram with an accepted frame, and with signing on
            # only from an authenticated one (HEARTBEAT may pass unsigned, PX4-like).
            if (
                ch.kind == "udp"
                and addr not in self._peers
                and any(self.verifier is None or getattr(m, "_signed", False) for m in out[n0:])
            ):
                self._peers.append(addr)
            split.mark("codec")
            if ch.kind == "udp" and len(out) > 256:
                break
        split.mark("syscalls")  # the last recvfrom, which found nothing
        if self.tlog is not None:
            self.tlog.tick()
        return out

    def _ingest(self, ch: _Channel, data: bytes, out: list[Any]) -> None:
        mav = ch.mav
        pending: bytes = data
        hot = self._hot_rx
        while True:
            if hot is not None and pending and mav.buf_len() == 0:
                # hot frames first (bridge.mavlink.hotpath); the first byte it declines, and everything
                # after it, goes to pymavlink's parser, which accepts or rejects it as it always did
                frames, i = hot.take_all(pending)
                if frames:
                    self._accept_hot(frames, out)
                    pending = pending[i:]
                if not pending:
                    break
            m = mav.parse_char(pending)
            pending = b""
            if m is None:
                break
            if m.get_msgId() == -1:  # BAD_DATA
                self.stats.bad_data += 1
                reason = classify(str(m.reason))
                self._reject(reason, m.data, None)
                if reason != "bad_prefix" and len(m.data) > 1:
                    # rescan from the byte after the bad frame's start marker
                    pending = bytes(m.data[1:]) + bytes(mav.buf[mav.buf_index :])
                    _reset_parser(mav)
                elif hot is not None and _at_v2_magic(mav):
                    pending = bytes(mav.buf[mav.buf_index :])  # back to the hot path
                    _reset_parser(mav)
                continue
            if hot is not None and _at_v2_magic(mav):
                pending = bytes(mav.buf[mav.buf_index :])  # the frames after it: hot path first
                _reset_parser(mav)
            self._accept(m, out)
        if ch.kind == "udp" and mav.buf_len() > 0:
            self._reject("bad_length", bytes(mav.buf[mav.buf_index :]), None)  # truncated
            _reset_parser(mav)

    def _accept(self, m: Any, out: list[Any]) -> None:
        why = self._check(m)
        if why is not None:
            if why == "unknown_msg":  # a message of another dialect still uses a sequence
                self._track_unknown_seq(m.get_msgbuf())  # number: else counted as lost
            self._reject(why, m.get_msgbuf(), m)
            return
        self._count(m)
        out.append(m)
        if self.tlog is not None:
            self.tlog.write(m.get_msgbuf())

    def _accept_hot(self, frames: list[hotpath.HotFrame], out: list[Any]) -> None:
        """:meth:`_accept` for hot frames, the same checks and counts inlined (per period)."""
        peers, verifier, st, tlog = self.peers, self.verifier, self.stats, self.tlog
        last_seq = st.last_seq
        for f in frames:
            src = (f._sys, f._comp)
            buf = f._buf
            if peers is not None and src not in peers:
                self._reject("foreign_sender", buf, f)
                continue
            if verifier is not None:
                why = verifier.check(buf, f._layout.msg_id, src[0], src[1])
                if why is not None:
                    self._reject(why, buf, f)
                    continue
            if buf[2] & S.IFLAG_SIGNED:
                f._signed = True
                st.signed += 1
            st.rx_msgs += 1
            last = last_seq.get(src)
            if last is not None:
                st.lost += (f._seq - last - 1) % 256
            last_seq[src] = f._seq
            out.append(f)
            if tlog is not None:
                tlog.write(buf)

    def _check(self, m: Any) -> str | None:
        if m.get_type().startswith("UNKNOWN"):
            return "unknown_msg"
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.peers is not None and src not in self.peers:
            return "foreign_sender"
        buf = m.get_msgbuf()
        if self.verifier is not None:
            r = self.verifier.check(buf, m.get_msgId(), src[0], src[1])
            if r is not None:
                return r
            if buf[2] & S.IFLAG_SIGNED:
                m._signed = True
        elif buf[0] == 0xFD and buf[2] & S.IFLAG_SIGNED:
            m._signed = True
        # A payload longer than this dialect's message, with a good CRC, is the same message with
        # extension fields our dialect does not know (MAVLink 2: ignore them). A real PX4 answers
        # TIMESYNC so, with target fields that pymavlink 2.4.50's TIMESYNC lacks.
        return None

    def _reject(self, reason: str, data: Any, m: Any) -> None:
        rej = self.stats.rejected
        rej[reason] = rej.get(reason, 0) + 1
        if self.on_reject is not None:
            self.on_reject(reason, data, m)

    def _count(self, m: Any) -> None:
        st = self.stats
        st.rx_msgs += 1
        if getattr(m, "_signed", False):
            st.signed += 1
        self._track_seq(m)

    def _track_unknown_seq(self, buf: bytes) -> None:
        """pymavlink leaves an unknown message's header unset: read it from the frame."""
        if len(buf) >= 7 and buf[0] == 0xFD:
            self._track_seq_of((buf[5], buf[6]), buf[4])
        elif len(buf) >= 5 and buf[0] == 0xFE:
            self._track_seq_of((buf[3], buf[4]), buf[2])

    def _track_seq(self, m: Any) -> None:
        self._track_seq_of((m.get_srcSystem(), m.get_srcComponent()), m.get_seq())

    def _track_seq_of(self, key: tuple[int, int], seq: int) -> None:
        st = self.stats
        last = st.last_seq.get(key)
        if last is not None:
            st.lost += (seq - last - 1) % 256
        st.last_seq[key] = seq

    # ------------------------------------------------------------------ telemetry log
    def open_tlog(self, path: str) -> None:
        """Record every frame sent and received, in MAVProxy's .tlog format (µs stamp + frame),
        append-only, flushed at least every 0.1 s (:class:`bridge.mavlink.record.Tlog`)."""
        self.tlog = Tlog(path)

    def close(self) -> None:
        for ch in list(self._chans.values()):
            if ch.sock is not None:
                ch.sock.close()
            elif ch.kind == "serial":
                os.close(ch.fd)
        self._chans.clear()
        if self._listen is not None:
            self._listen.close()
            self._listen = None
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None


def _write_all(fd: int, buf: bytes) -> None:
    view = memoryview(buf)
    deadline = time.monotonic() + 0.5
    while view:
        try:
            n = os.write(fd, view)
            view = view[n:]
        except BlockingIOError:
            if time.monotonic() > deadline:
                return  # a full serial buffer drops frames (counted as loss by the peer)
            select.select([], [fd], [], 0.01)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A currently free loopback port (bind to 0, read, release)."""
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port
