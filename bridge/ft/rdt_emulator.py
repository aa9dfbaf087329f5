"""An ATI Net F/T / Axia RDT server on loopback: ``python -m bridge.ft.rdt_emulator``.

It answers the RDT requests of :mod:`bridge.ft.rdt` as a Net F/T does: start real-time (0x0002)
or buffered (0x0003, ``--rdt-buffer`` records per datagram) streaming to the requesting
address for the request's sample count (0: until stopped), stop (0x0000), reset latch (0x0041),
set bias (0x0042); a request with a bad header, a wrong length or an unknown command is not
answered (counted in ``bad_requests`` by reason, and said once per reason). It sends one 36-byte
record per sample: from a CSV file (columns ``t_s, fx_N, fy_N, fz_N, tx_N_m, ty_N_m, tz_N_m``,
held until the next row), a simulated wrench (``constant:FX,FY,FZ[,TX,TY,TZ]`` or
``sine:AMPLITUDE_N,FREQUENCY_HZ`` along x), or — inside
``thex-sitl plant --ft netft`` — the plant's own FT sample of each control period
(:meth:`RdtServer.serve`, lockstep: exactly one record per period, ``ft_sequence`` =
round(t · internal rate)). It also serves ``/netftapi2.xml`` over HTTP in ATI's layout
(``cfgfu``/``cfgtu`` unit codes, ``scfgfu``/``scfgtu`` names, ``prodname``, counts exact).

Faults on demand (``--fault KIND:T0:T1[:ARG]``, repeatable; t in the sample's time, s):

============ ============== ======================================================================
kind         ARG            effect for T0 ≤ t < T1
============ ============== ======================================================================
``stall``                   no record (the sensor stops: sequences do not advance)
``gap``      N (default 2)  every N-th record is not sent (sequences advance: the receiver sees
                            the gap)
``saturate`` axis 0..5      that axis reads its full range (``--range``) and the status word has
                            :data:`bridge.ft.rdt.STATUS_SATURATED`
``status``   bits (hex)     the status word has these bits (default the error bit 0x80000000)
============ ============== ======================================================================
"""

from __future__ import annotations

import argparse
import csv
import http.server
import math
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bridge.ft import rdt
from thex_sitl.errors import InputError

FAULT_KINDS = ("stall", "gap", "saturate", "status")
INTERNAL_RATE_HZ = 7000.0  # the Net F/T's internal sample rate (ft_sequence counts these)


@dataclass
class _Client:
    left: int | None  # records still to send; None: until stopped
    batch: list[bytes] | None  # buffered streaming's records not yet sent; None: real time


@dataclass(frozen=True)
class EmuFault:
    kind: str
    t0_s: float
    t1_s: float
    arg: int = 0

    def active(self, t_s: float) -> bool:
        """T0 ≤ t < T1, decided half a microsecond early: sample times on a µs grid (k · dt
        rounded) fall on the side their µs stamp says."""
        return self.t0_s - 5e-7 <= t_s < self.t1_s - 5e-7


def parse_fault(text: str) -> EmuFault:
    """``KIND:T0:T1[:ARG]`` (module docstring); ValueError naming what is wrong."""
    parts = text.split(":")
    if len(parts) not in (3, 4) or parts[0] not in FAULT_KINDS:
        raise InputError(f"RDT fault {text!r}: KIND:T0:T1[:ARG] with KIND one of " + ", ".join(FAULT_KINDS))
    try:
        t0, t1 = float(parts[1]), float(parts[2])
    except ValueError:
        raise InputError(f"RDT fault {text!r}: T0 and T1 must be numbers (s)") from None
    if not t1 > t0:
        raise InputError(f"RDT fault {text!r}: T1 must be > T0")
    kind = parts[0]
    default = {"gap": 2, "saturate": 0, "status": rdt.STATUS_ERROR, "stall": 0}[kind]
    try:
        arg = int(parts[3], 0) if len(parts) == 4 else default
    except ValueError:
        raise InputError(f"RDT fault {text!r}: ARG must be an integer") from None
    if kind == "gap" and arg < 1:
        raise InputError(f"RDT fault {text!r}: gap N must be >= 1")
    if kind == "saturate" and not 0 <= arg <= 5:
        raise InputError(f"RDT fault {text!r}: saturate axis must be 0..5")
    return EmuFault(kind, t0, t1, arg)


class RdtServer:
    """The RDT side of a sensor: call :meth:`serve` once per sample (it also answers requests).

    ``range_SI``: the six axes' full ranges (N, N·m), what ``saturate`` reads. Counters:
    ``requests`` by command, ``bad_requests``, ``sent``, ``dropped`` (gap), ``stalled``.
    """

    def __init__(
        self,
        calibration: rdt.Calibration,
        host: str = "127.0.0.1",
        port: int = 0,
        faults: tuple[EmuFault, ...] = (),
        range_SI: tuple[float, ...] = (100.0,) * 3 + (10.0,) * 3,
        internal_rate_hz: float = INTERNAL_RATE_HZ,
        http_port: int | None = None,
        rdt_buffer: int = 8,
        rdt_rate_hz: float | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        if rdt_buffer < 1:
            raise ValueError(f"RDT buffer size {rdt_buffer}: must be >= 1")
        self.cal = calibration
        self.faults = faults
        self.range_SI = tuple(range_SI)
        self.internal_rate_hz = internal_rate_hz
        self.rdt_buffer = rdt_buffer
        self.rdt_rate_hz = rdt_rate_hz
        self.warn = warn
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"RDT emulator: cannot bind udp {host}:{port} ({exc})") from None
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        # per client: records still to send (None: until stopped), and its buffered batch
        # (None: real-time streaming)
        self.clients: dict[tuple[str, int], _Client] = {}
        self.bias_counts: tuple[int, ...] = (0,) * 6
        self.last_raw: tuple[int, ...] = (0,) * 6
        self.rdt_sequence = 0
        self.requests = {name: 0 for name in rdt.COMMANDS.values()}
        self.bad_requests = 0
        self.bad_by_reason: dict[str, int] = {}
        self.sent = 0
        self.dropped = 0
        self.stalled = 0
        self.on_send: Callable[[int, int], None] | None = None  # (rdt_sequence, t_mono_ns)
        self.http: http.server.ThreadingHTTPServer | None = None
        if http_port is not None:
            self._start_http(host, http_port)

    # ------------------------------------------------------------------ requests
    def poll_requests(self) -> None:
        while True:
            try:
                buf, addr = self.sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP errors of a client that went away
                continue
            try:
                cmd, count = rdt.decode_request(buf)
            except rdt.RdtError as exc:  # not answered, as a Net F/T: counted, said once
                reason = (
                    "length"
                    if len(buf) != rdt.REQUEST.size
                    else "header"
                    if "header" in str(exc)
                    else "command"
                )
                self.bad_requests += 1
                self.bad_by_reason[reason] = self.bad_by_reason.get(reason, 0) + 1
                if self.bad_by_reason[reason] == 1 and self.warn is not None:
                    self.warn(f"ignored an RDT request from {addr[0]}:{addr[1]}: {exc}")
                continue
            self.requests[rdt.COMMANDS[cmd]] += 1
            if cmd in (rdt.CMD_START_REALTIME, rdt.CMD_START_BUFFERED):
                self.clients[addr] = _Client(count or None, [] if cmd == rdt.CMD_START_BUFFERED else None)
            elif cmd == rdt.CMD_STOP:
                self.clients.pop(addr, None)
            elif cmd == rdt.CMD_SET_BIAS:
                self.bias_counts = self.last_raw  # the current reading becomes zero

    def wait_client(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.clients and time.monotonic() < deadline:
            self.poll_requests()
            time.sleep(0.005)
        return bool(self.clients)

    # ------------------------------------------------------------------ samples
    def serve(self, t_s: float, ft_SI: tuple[float, ...] | list[float]) -> bool:
        """Send the record of the sample at ``t_s`` (faults applied) to every client; True if
        a record went out."""
        self.poll_requests()
        raw = self.cal.to_counts(ft_SI)
        self.last_raw = raw
        counts = [c - b for c, b in zip(raw, self.bias_counts, strict=True)]
        status = 0
        gap = 0
        for f in self.faults:
            if not f.active(t_s):
                continue
            if f.kind == "stall":
                self.stalled += 1
                return False
            if f.kind == "gap":
                gap = f.arg
            elif f.kind == "saturate":
                counts[f.arg] = self.cal.to_counts(self.range_SI)[f.arg]
                status |= rdt.STATUS_FT_OUT_OF_RANGE | rdt.STATUS_ERROR  # as an Axia: 0xC0000000
            elif f.kind == "status":
                status |= f.arg
        self.rdt_sequence = (self.rdt_sequence + 1) & 0xFFFF_FFFF
        if gap and self.rdt_sequence % gap == 0:
            self.dropped += 1
            return False
        ft_seq = round(t_s * self.internal_rate_hz)
        rec = rdt.encode_record(self.rdt_sequence, ft_seq, status, tuple(counts))
        sent = False
        for addr, c in list(self.clients.items()):
            if c.batch is not None:  # buffered: a datagram per full batch (or the last records)
                c.batch.append(rec)
                last = c.left is not None and c.left <= 1
                if len(c.batch) < self.rdt_buffer and not last:
                    sent = True
                    self._count_down(addr, c)
                    continue
                data = b"".join(c.batch)
                c.batch.clear()
            else:
                data = rec
            try:
                self.sock.sendto(data, addr)
                sent = True
            except BlockingIOError:
                self.dropped += 1
            except OSError:
                self.clients.pop(addr, None)
                continue
            self._count_down(addr, c)
        if sent:
            self.sent += 1
            if self.on_send is not None:
                self.on_send(self.rdt_sequence, time.monotonic_ns())
        return sent

    def _count_down(self, addr: tuple[str, int], c: _Client) -> None:
        """One record more for ``addr``: a client that asked for N stops after its N-th."""
        if c.left is not None:
            c.left -= 1
            if c.left <= 0:
                self.clients.pop(addr, None)

    # ------------------------------------------------------------------ HTTP
    def _start_http(self, host: str, port: int) -> None:
        body = rdt.calibration_xml(
            self.cal, rdt_rate_hz=self.rdt_rate_hz, rdt_buffer=self.rdt_buffer
        ).encode()

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if self.path.split("?")[0] != "/netftapi2.xml":
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *_: object) -> None:
                pass

        try:
            self.http = http.server.ThreadingHTTPServer((host, port), Handler)
        except OSError as exc:
            raise OSError(f"RDT emulator: cannot bind http {host}:{port} ({exc})") from None
        self.http_port = int(self.http.server_address[1])
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def publish(self, t_s: float, ft_SI: tuple[float, ...] | list[float]) -> None:
        """The plant's FT output (as :class:`bridge.zenoh.ft.FtPublisher`'s): one record."""
        self.serve(t_s, ft_SI)

    def close(self) -> None:
        if self.http is not None:
            self.http.shutdown()
            self.http.server_close()
        self.sock.close()


def plant_server(opts: Any, params: Any) -> RdtServer:
    """The emulator inside ``thex-sitl plant --ft netft`` (``opts``: its PlantOptions; the
    ranges are the vehicle's ``[ft_sensor]`` ones)."""
    rng = (float(params.ft_force_range_N),) * 3 + (float(params.ft_torque_range_N_m),) * 3
    server = RdtServer(
        rdt.Calibration(opts.rdt_counts_per_force, opts.rdt_counts_per_torque),
        port=opts.rdt_port,
        faults=tuple(parse_fault(f) for f in opts.rdt_faults),
        range_SI=rng,
        http_port=opts.rdt_http_port,
        warn=lambda t: print(f"[plant] RDT: {t}", file=sys.stderr, flush=True),
    )
    if not opts.quiet:
        print(f"[plant] FT as an ATI Net F/T on udp 127.0.0.1:{server.port} (RDT)", flush=True)
    return server


# ---------------------------------------------------------------------- sources
Source = Callable[[float], tuple[float, ...]]


def csv_source(path: str) -> Source:
    """Sample-and-hold playback of a CSV (header ``t_s, fx_N, ..., tz_N_m``), looping."""
    cols = ("t_s", "fx_N", "fy_N", "fz_N", "tx_N_m", "ty_N_m", "tz_N_m")
    rows: list[tuple[float, ...]] = []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in cols if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (need {', '.join(cols)})")
        for i, row in enumerate(reader, start=2):
            try:
                rows.append(tuple(float(row[c]) for c in cols))
            except ValueError:
                raise ValueError(f"{path}:{i}: not a number in {row}") from None
    if not rows:
        raise ValueError(f"{path}: no samples")
    times = [r[0] for r in rows]
    span = times[-1] - times[0] + (times[1] - times[0] if len(times) > 1 else 1.0)
    import bisect

    def at(t: float) -> tuple[float, ...]:
        tt = times[0] + math.fmod(t, span)
        i = max(0, bisect.bisect_right(times, tt) - 1)
        return rows[i][1:]

    return at


def simulated_source(text: str) -> Source:
    kind, _, rest = text.partition(":")
    if kind == "constant":
        try:
            v = [float(x) for x in rest.split(",")] if rest else [0.0]
        except ValueError:
            raise ValueError(f"source {text!r}: constant:FX,FY,FZ[,TX,TY,TZ] (numbers)") from None
        if len(v) not in (3, 6):
            raise ValueError(f"source {text!r}: constant needs 3 or 6 values")
        w = tuple(v + [0.0] * (6 - len(v)))
        return lambda t: w
    if kind == "sine":
        try:
            amp, hz = (float(x) for x in rest.split(","))
        except ValueError:
            raise ValueError(f"source {text!r}: sine:AMPLITUDE_N,FREQUENCY_HZ (two numbers)") from None
        return lambda t: (amp * math.sin(2 * math.pi * hz * t), 0.0, 0.0, 0.0, 0.0, 0.0)
    raise ValueError(
        f"unknown source {text!r}: csv:FILE, constant:FX,FY,FZ[,TX,TY,TZ], sine:AMPLITUDE_N,FREQUENCY_HZ"
    )


def source_of(text: str) -> Source:
    if text.startswith("csv:"):
        return csv_source(text[4:])
    return simulated_source(text)


def run_paced(
    server: RdtServer,
    source: Source,
    rate_hz: float,
    duration_s: float | None,
    stop: Any = None,
    t_offset_s: float = 0.0,
) -> int:
    """Serve ``source`` at ``rate_hz`` on the monotonic clock for ``duration_s`` (None: until
    ``stop`` — an Event — is set); sample times t_offset_s + k / rate. Returns records sent."""
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    k = 0
    while stop is None or not stop.is_set():
        t = k * period
        if duration_s is not None and t >= duration_s:
            break
        due = t0 + t
        while True:
            left = due - time.monotonic()
            if left <= 0:
                break
            time.sleep(left if left > 0.0015 else 0.0)
        server.serve(t_offset_s + t, source(t_offset_s + t))
        k += 1
    return server.sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bridge.ft.rdt_emulator",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    p.add_argument("--port", type=int, default=rdt.RDT_PORT, help="RDT UDP port (default 49152)")
    p.add_argument(
        "--http-port",
        type=int,
        default=None,
        help="also serve /netftapi2.xml on this TCP port (0: any free port)",
    )
    p.add_argument(
        "--source",
        default="constant:0,0,0",
        help="csv:FILE, constant:FX,FY,FZ[,TX,TY,TZ] (N, N·m) or sine:AMPLITUDE_N,FREQUENCY_HZ (along x)",
    )
    p.add_argument("--rate", type=float, default=1000.0, help="records per second (default 1000)")
    p.add_argument("--duration", type=float, default=None, help="seconds, after the first client")
    p.add_argument("--counts-per-force", type=float, default=1_000_000.0)
    p.add_argument("--counts-per-torque", type=float, default=1_000_000.0)
    p.add_argument(
        "--range",
        default="100,100,100,10,10,10",
        help="full range of the six axes (N, N·m), what 'saturate' reads",
    )
    p.add_argument(
        "--rdt-buffer",
        type=int,
        default=8,
        help="records per datagram in buffered streaming (0x0003; default 8)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:T0:T1[:ARG]",
        help="stall, gap (ARG: every N-th lost), saturate (ARG: axis), status (ARG: bits)",
    )
    a = p.parse_args(argv)
    try:
        faults = tuple(parse_fault(f) for f in a.fault)
        source = source_of(a.source)
        rng = tuple(float(x) for x in a.range.split(","))
        if len(rng) != 6:
            raise ValueError(f"--range: six values, got {a.range!r}")
        server = RdtServer(
            rdt.Calibration(a.counts_per_force, a.counts_per_torque),
            a.host,
            a.port,
            faults,
            rng,
            http_port=a.http_port,
            rdt_buffer=a.rdt_buffer,
            rdt_rate_hz=a.rate,
            warn=lambda t: print(f"rdt_emulator: {t}", file=sys.stderr, flush=True),
        )
    except (ValueError, OSError) as exc:
        print(f"rdt_emulator: error: {exc}", file=sys.stderr)
        return 2

    def interrupted(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends it as Ctrl-C does: with the summary line

    signal.signal(signal.SIGTERM, interrupted)
    http = f", http {server.http_port}" if server.http is not None else ""
    print(
        f"rdt_emulator: RDT on udp {a.host}:{server.port}{http}, source {a.source}, "
        f"{a.rate:g} records/s; waiting for a client",
        flush=True,
    )
    try:
        while not server.wait_client(1.0):
            pass
        run_paced(server, source, a.rate, a.duration)
    except KeyboardInterrupt:
        pass
    finally:
        bad = ", ".join(f"{k} {v}" for k, v in sorted(server.bad_by_reason.items())) or "none"
        print(
            f"rdt_emulator: {server.sent} records sent, {server.dropped} dropped (gap), "
            f"{server.stalled} stalled; requests {server.requests}, ignored: {bad}",
            flush=True,
        )
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
