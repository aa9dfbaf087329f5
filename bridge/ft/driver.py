"""The FT driver interface, and the ATI Net F/T / Axia driver (UDP RDT).

A driver is anything with ``open()``, ``read(timeout_s) -> FtSample | None`` (None: nothing
arrived within the timeout) and ``close()`` (:class:`FtDriver`). A second sensor (a serial one)
is one file implementing these three methods; :mod:`bridge.ft.node` does the rest (health
counters, stamping, publishing, statistics).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from typing import Protocol

from bridge.ft import rdt

RESYNC_AFTER = 50  # consecutive records behind the last one: the sensor restarted its sequence


@dataclass(frozen=True)
class FtSample:
    """One sensor sample as the driver received it.

    t_host_s: host realtime clock (time.time()) at reception, s; t_mono_ns: monotonic clock at
    reception, ns (latency and rate); sequence: the sensor's own sample counter (Net F/T
    ft_sequence); ft_S: (fx, fy, fz [N], tx, ty, tz [N·m]) in the sensor frame; status: the raw
    status word; error: why the sample is invalid (None: valid); saturated: indices of the axes
    at or beyond their range; lost_before: records lost between the previous one and this one.
    """

    t_host_s: float
    t_mono_ns: int
    sequence: int
    ft_S: tuple[float, float, float, float, float, float]
    status: int = 0
    error: str | None = None
    saturated: tuple[int, ...] = ()
    lost_before: int = 0


class FtDriver(Protocol):
    """What :mod:`bridge.ft.node` needs from a sensor driver."""

    name: str

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> FtSample | None: ...

    def close(self) -> None: ...


class NetFtDriver:
    """ATI Net F/T / Axia over UDP RDT: ``open`` starts real-time streaming (count 0), ``read``
    decodes one record, ``close`` stops the stream.

    ``range_SI``: the six axes' ranges (N, N·m); an axis at or beyond ``range · (1 − 1e-3)``
    reads as saturated, as does a record with a status bit of ``saturated_bits``. Any other set
    error bit makes the sample invalid (``error``); the informational bits
    (:data:`bridge.ft.rdt.STATUS_INFO`: busy, monitor latched, simulated error) do not.
    Malformed datagrams (not 36 bytes) are counted in ``malformed`` and skipped; records that go
    back or repeat on the RDT sequence are counted in ``out_of_order`` and skipped, unless
    ``RESYNC_AFTER`` come in a row (the sensor restarted its sequence: followed from there).
    """

    def __init__(
        self,
        host: str,
        calibration: rdt.Calibration,
        port: int = rdt.RDT_PORT,
        range_SI: tuple[float, ...] | None = None,
        saturated_bits: int = rdt.STATUS_SATURATED,
        bias_on_open: bool = False,
    ) -> None:
        self.name = f"netft:{host}:{port}"
        self.addr = (host, port)
        self.cal = calibration
        self.range_SI = tuple(range_SI) if range_SI is not None else None
        self.saturated_bits = saturated_bits
        self.bias_on_open = bias_on_open
        self.sock: socket.socket | None = None
        self.last_rdt: int | None = None
        self.records = 0
        self.lost = 0
        self.malformed = 0
        self.out_of_order = 0
        self._behind = 0  # consecutive records behind the last one

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            s.connect(self.addr)
            if self.bias_on_open:
                s.send(rdt.encode_request(rdt.CMD_SET_BIAS))
            s.send(rdt.encode_request(rdt.CMD_START_REALTIME, 0))
        except OSError as exc:
            s.close()
            raise OSError(f"{self.name}: cannot start streaming ({exc})") from None
        self.sock = s

    def set_bias(self) -> None:
        """The sensor's own software bias (tare) from its current reading."""
        if self.sock is not None:
            self.sock.send(rdt.encode_request(rdt.CMD_SET_BIAS))

    def restart(self) -> None:
        """Ask for the stream again (after a stall: a sensor that rebooted forgot us); the RDT
        sequence of the new stream may start over, so the next record is taken as it comes."""
        self.last_rdt = None
        if self.sock is not None:
            try:
                self.sock.send(rdt.encode_request(rdt.CMD_START_REALTIME, 0))
            except OSError:
                pass

    def read(self, timeout_s: float) -> FtSample | None:
        s = self.sock
        if s is None:
            raise RuntimeError(f"{self.name}: read before open")
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            s.settimeout(left)
            try:
                buf = s.recv(64)
            except TimeoutError:
                return None
            except ConnectionRefusedError:  # ICMP port unreachable: nothing listens (yet)
                time.sleep(min(left, 0.05))
                continue
            t_mono = time.monotonic_ns()
            t_host = time.time()
            try:
                rec = rdt.decode_record(buf)
            except rdt.RdtError:
                self.malformed += 1
                continue
            sample = self._sample(rec, t_host, t_mono)
            if sample is not None:
                return sample

    def _sample(self, rec: rdt.RdtRecord, t_host: float, t_mono: int) -> FtSample | None:
        lost = 0
        if self.last_rdt is not None:
            d = rdt.seq_delta(self.last_rdt, rec.rdt_sequence)
            if d == 0 or d > 0x8000_0000:
                self.out_of_order += 1
                self._behind += 1
                if self._behind < RESYNC_AFTER:
                    return None
                d = 1  # a stream that restarted its sequence (sensor reset): follow it
            self._behind = 0
            lost = d - 1
        self.last_rdt = rec.rdt_sequence
        self.records += 1
        self.lost += lost
        ft = self.cal.to_SI(rec.counts)
        sat: list[int] = []
        if self.range_SI is not None:
            sat = [i for i in range(6) if abs(ft[i]) >= self.range_SI[i] * (1.0 - 1e-3)]
        if rec.status & self.saturated_bits and not sat:
            sat = list(range(6))  # the sensor says so without naming the axis
        # bit 31 alone (or with the informational bits) is an error the other bits do not name;
        # with a saturation bit it only summarises that
        err_bits = rec.status & ~(self.saturated_bits | rdt.STATUS_INFO | rdt.STATUS_ERROR)
        unnamed = bool(rec.status & rdt.STATUS_ERROR) and not rec.status & self.saturated_bits
        error = f"status 0x{rec.status:08x}" if err_bits or unnamed else None
        return FtSample(t_host, t_mono, rec.ft_sequence, ft, rec.status, error, tuple(sat), lost)

    def close(self) -> None:
        s = self.sock
        self.sock = None
        if s is None:
            return
        try:
            s.send(rdt.encode_request(rdt.CMD_STOP))
        except OSError:
            pass
        s.close()
