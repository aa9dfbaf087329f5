"""MAVLink endpoints over UDP, TCP and serial devices (non-blocking, select-driven, no threads).

Connection strings (the same for ``thex-sitl plant --link`` and ``controller --connect``):

- ``udp:HOST:PORT[:REMOTE_PORT]`` / ``udpin:HOST:PORT``: bind HOST:PORT and answer every peer
  that sends to it (PX4 and MAVSDK ``udp://`` semantics); with REMOTE_PORT also stream to
  HOST:REMOTE_PORT before any peer is known (how PX4 streams to 14540/14550 unasked).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port.
- ``tcpin:HOST:PORT``: listen and accept clients; ``tcp:HOST:PORT``: connect (retried).
- ``serial:DEVICE[:BAUD]`` or a bare ``/dev/...`` path: a serial device (pty in tests), raw mode.

Frames are parsed with the dialect's own ``MAVLink`` class with robust parsing (junk becomes a
counted bad-data event, never a stall). Sequence gaps per (sysid, compid) are counted as lost.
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

from bridge import dialect

_BAUDS = {b: getattr(termios, f"B{b}") for b in (9600, 19200, 38400, 57600, 115200, 230400,
                                                 460800, 500000, 921600, 1000000, 1500000,
                                                 2000000, 3000000) if hasattr(termios, f"B{b}")}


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


def parse_url(url: str) -> tuple[str, list[str]]:
    if url.startswith("/dev/") or url.startswith("COM"):
        return "serial", [url]
    kind, _, rest = url.partition(":")
    if kind in ("udp", "udpin", "udpout", "tcp", "tcpin", "serial"):
        return kind, rest.split(":") if kind != "serial" else rest.rsplit(":", 1)
    raise ValueError(f"unknown connection string {url!r} (udp:, udpout:, tcp:, tcpin:, serial:)")


class _Channel:
    """One byte stream or datagram socket with its own parser state."""

    def __init__(self, mav: Any, fd: int, kind: str, sock: socket.socket | None = None,
                 addr: Any = None) -> None:
        self.mav = mav
        self.fd = fd
        self.kind = kind
        self.sock = sock
        self.addr = addr


class Endpoint:
    """A MAVLink endpoint: ``send(msg)``, ``poll(timeout) -> [msg]``, ``fds()``, ``close()``."""

    def __init__(self, url: str, src_system: int = 1, src_component: int = 1,
                 connect_timeout_s: float = 10.0) -> None:
        self.d: ModuleType = dialect.load()
        self.url = url
        self.src_system = src_system
        self.src_component = src_component
        self.stats = LinkStats()
        self.kind, args = parse_url(url)
        self._peers: list[Any] = []  # UDP destinations
        self._chans: dict[int, _Channel] = {}
        self._listen: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._tx = self._new_mav()  # one sequence counter per endpoint (PX4: per link)
        self.tlog: Any = None
        if self.kind in ("udp", "udpin"):
            host, port = args[0] or "127.0.0.1", int(args[1])
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, port))
            s.setblocking(False)
            self._udp = s
            if len(args) > 2 and args[2]:
                self._peers.append((host, int(args[2])))
            self._add(_Channel(self._new_mav(), s.fileno(), "udp", s))
        elif self.kind == "udpout":
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1" if args[0] in ("127.0.0.1", "localhost") else "", 0))
            s.setblocking(False)
            self._udp = s
            self._peers.append((args[0], int(args[1])))
            self._add(_Channel(self._new_mav(), s.fileno(), "udp", s))
        elif self.kind == "tcpin":
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((args[0] or "127.0.0.1", int(args[1])))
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

    def send(self, msg: Any) -> None:
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        self.send_bytes(buf)
        self.stats.tx_msgs += 1
        if self.tlog is not None:
            self._tlog_write(buf)

    def send_many(self, msgs: list[Any]) -> None:
        """Pack several messages into one write (one datagram on UDP)."""
        bufs = []
        for msg in msgs:
            bufs.append(msg.pack(self._tx))
            self._tx.seq = (self._tx.seq + 1) % 256
            if self.tlog is not None:
                self._tlog_write(bufs[-1])
        self.stats.tx_msgs += len(bufs)
        self.send_bytes(b"".join(bufs))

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
    def poll(self, timeout_s: float = 0.0) -> list[Any]:
        """Messages that arrive within ``timeout_s`` (returns as soon as something arrived)."""
        fds = self.fds()
        if not fds:
            time.sleep(timeout_s)
            return []
        r, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        out: list[Any] = []
        for fd in r:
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
        for _ in range(64):  # drain what is queued, bounded
            try:
                if ch.kind == "udp":
                    assert ch.sock is not None
                    data, addr = ch.sock.recvfrom(65536)
                    if addr not in self._peers:
                        self._peers.append(addr)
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
            self.stats.rx_bytes += len(data)
            msgs = ch.mav.parse_buffer(data)
            if msgs:
                for m in msgs:
                    if m.get_type() == "BAD_DATA":
                        self.stats.bad_data += 1
                        continue
                    self._count(m)
                    out.append(m)
                    if self.tlog is not None:
                        self._tlog_write(m.get_msgbuf())
            if ch.kind == "udp" and len(out) > 256:
                break
        return out

    def _count(self, m: Any) -> None:
        st = self.stats
        st.rx_msgs += 1
        if getattr(m, "_signed", False):
            st.signed += 1
        key = (m.get_srcSystem(), m.get_srcComponent())
        seq = m.get_seq()
        last = st.last_seq.get(key)
        if last is not None:
            st.lost += (seq - last - 1) % 256
        st.last_seq[key] = seq

    # ------------------------------------------------------------------ telemetry log
    def open_tlog(self, path: str) -> None:
        """Record every frame sent and received, in MAVProxy's .tlog format (µs stamp + frame)."""
        self.tlog = open(path, "wb")

    def _tlog_write(self, data: bytes) -> None:
        stamp = int(time.time() * 1e6)
        self.tlog.write(stamp.to_bytes(8, "big") + bytes(data))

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
