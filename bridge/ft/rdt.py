"""ATI Net F/T / Axia "Raw Data Transfer" (RDT) over UDP, and the sensor's calibration.

Request (8 bytes, big-endian): ``uint16 header 0x1234, uint16 command, uint32 sample_count``;
commands ``0x0002`` start real-time streaming and ``0x0003`` start buffered streaming (records
in batches of the RDT buffer size, one datagram per batch), both for ``sample_count`` records
(0: until stopped), ``0x0000`` stop, ``0x0041`` reset the threshold latch, ``0x0042`` set the
software bias (tare in the sensor). Default port 49152.

Record (36 bytes, big-endian): ``uint32 rdt_sequence`` (one per record sent), ``uint32
ft_sequence`` (the sensor's internal sample counter), ``uint32 status``, ``int32 Fx, Fy, Fz, Tx,
Ty, Tz`` in counts; force = counts / counts_per_force, torque = counts / counts_per_torque, in
the calibration's units (``cfgfu`` / ``cfgtu`` of ``netftapi2.xml``, converted here to N and N·m).

Status word: 0 is healthy. ATI documents bit 31 as the summary error bit; which lower bits
mean what differs between Net F/T and Axia firmware, so this module only names the two the
node acts on (:data:`STATUS_ERROR`, :data:`STATUS_SATURATED`: configurable in the node) and
treats any other set bit as an error. Check them against your sensor's manual.
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from xml.sax.saxutils import escape

RDT_PORT = 49152
HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003  # records in batches of the RDT buffer size, one datagram each
CMD_RESET_LATCH = 0x0041  # reset the threshold latch
CMD_SET_BIAS = 0x0042
COMMANDS = {
    CMD_STOP: "stop",
    CMD_START_REALTIME: "start",
    CMD_START_BUFFERED: "start_buffered",
    CMD_RESET_LATCH: "reset_latch",
    CMD_SET_BIAS: "set_bias",
}
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
assert REQUEST.size == 8 and RECORD.size == 36

# Status code bits (ATI Ethernet Axia manual, "Status Code" table; a Net F/T may differ: the
# node's --saturated-bits). Bit 31 is set with any error bit; saturation is an error there too.
STATUS_ERROR = 0x8000_0000  # bit 31: any error
STATUS_FT_OUT_OF_RANGE = 0x4000_0000  # bit 30: force/torque out of range or saturated
STATUS_GAGE_OUT_OF_RANGE = 0x0800_0000  # bit 27: a gage sample out of its range
STATUS_SATURATED = STATUS_FT_OUT_OF_RANGE | STATUS_GAGE_OUT_OF_RANGE
STATUS_INFO = 0x1001_0008  # bits 28 simulated error, 16 monitor latched, 3 busy: not errors
INT32_MAX = 2**31 - 1

# Units of netftapi2.xml's cfgfu / cfgtu (names as ATI writes them, case-insensitive) → SI factor
FORCE_UNITS = {
    "n": 1.0,
    "kn": 1e3,
    "lbf": 4.4482216152605,
    "klbf": 4448.2216152605,
    "kgf": 9.80665,
    "gf": 9.80665e-3,
}
TORQUE_UNITS = {
    "n-m": 1.0,
    "nm": 1.0,
    "n-mm": 1e-3,
    "nmm": 1e-3,
    "kn-m": 1e3,
    "lbf-in": 0.1129848290276167,
    "lbf-ft": 1.3558179483314004,
    "kgf-cm": 0.0980665,
    "gf-cm": 9.80665e-5,
}


class RdtError(ValueError):
    """Bytes that are not an RDT request/record, or a calibration that cannot be used."""


@dataclass(frozen=True)
class RdtRecord:
    """One decoded record: sequences, status word and the six raw counts."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


@dataclass(frozen=True)
class Calibration:
    """Counts per force unit and per torque unit, and the SI factors of those units.

    ``to_SI(counts)`` = ``[F counts / cpf · force_factor; T counts / cpt · torque_factor]``
    (N, N·m). ``force_units`` / ``torque_units``: as the sensor names them.
    """

    counts_per_force: float
    counts_per_torque: float
    force_units: str = "N"
    torque_units: str = "N-m"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and v != float("inf")):
                raise RdtError(f"calibration: {name} must be a finite number > 0, got {v!r}")
        force_factor(self.force_units)
        torque_factor(self.torque_units)

    @property
    def force_factor(self) -> float:
        return force_factor(self.force_units)

    @property
    def torque_factor(self) -> float:
        return torque_factor(self.torque_units)

    def to_SI(self, counts: tuple[int, ...]) -> tuple[float, float, float, float, float, float]:
        """Counts → (fx, fy, fz [N], tx, ty, tz [N·m]). Exactly ``c / cpf`` for N / N·m units."""
        kf, kt = self.force_factor, self.torque_factor
        cpf, cpt = self.counts_per_force, self.counts_per_torque
        f = [c / cpf for c in counts[:3]]
        t = [c / cpt for c in counts[3:6]]
        if kf != 1.0:
            f = [x * kf for x in f]
        if kt != 1.0:
            t = [x * kt for x in t]
        return (f[0], f[1], f[2], t[0], t[1], t[2])

    def to_counts(self, ft_SI: tuple[float, ...] | list[float]) -> tuple[int, ...]:
        """(N, N·m) → counts, rounded to nearest and clipped to int32 (what the sensor sends)."""
        kf, kt = self.force_factor, self.torque_factor
        out = []
        for i, x in enumerate(ft_SI):
            v = float(x) / kf * self.counts_per_force if i < 3 else (float(x) / kt * self.counts_per_torque)
            v = round(v) if v == v else 0
            out.append(max(-INT32_MAX, min(INT32_MAX, int(v))))
        return tuple(out)


def _unit_factor(kind: str, table: dict[str, float], units: str) -> float:
    try:
        return table[units.strip().lower()]
    except KeyError:
        raise RdtError(
            f"calibration: unknown {kind} unit {units!r}; known: " + ", ".join(sorted(table))
        ) from None


def force_factor(units: str) -> float:
    return _unit_factor("force", FORCE_UNITS, units)


def torque_factor(units: str) -> float:
    return _unit_factor("torque", TORQUE_UNITS, units)


def encode_request(command: int, sample_count: int = 0) -> bytes:
    if command not in COMMANDS:
        raise RdtError(f"RDT request: unknown command 0x{command:04x}")
    return REQUEST.pack(HEADER, command, sample_count)


def decode_request(buf: bytes) -> tuple[int, int]:
    """(command, sample_count) of an 8-byte request; :class:`RdtError` naming what is wrong."""
    if len(buf) != REQUEST.size:
        raise RdtError(f"RDT request: {len(buf)} bytes, expected {REQUEST.size}")
    header, command, count = REQUEST.unpack(buf)
    if header != HEADER:
        raise RdtError(f"RDT request: header 0x{header:04x}, expected 0x{HEADER:04x}")
    if command not in COMMANDS:
        raise RdtError(f"RDT request: unknown command 0x{command:04x}")
    return command, count


def encode_record(rdt_sequence: int, ft_sequence: int, status: int, counts: tuple[int, ...]) -> bytes:
    return RECORD.pack(rdt_sequence & 0xFFFF_FFFF, ft_sequence & 0xFFFF_FFFF, status & 0xFFFF_FFFF, *counts)


def decode_record(buf: bytes) -> RdtRecord:
    """One 36-byte record; :class:`RdtError` for any other length."""
    if len(buf) != RECORD.size:
        raise RdtError(f"RDT record: {len(buf)} bytes, expected {RECORD.size}")
    rs, fs, st, *c = RECORD.unpack(buf)
    return RdtRecord(rs, fs, st, (c[0], c[1], c[2], c[3], c[4], c[5]))


def seq_delta(prev: int, cur: int) -> int:
    """Records from ``prev`` to ``cur`` on the uint32 sequence (wraps): 1 = consecutive."""
    return (cur - prev) & 0xFFFF_FFFF


def parse_calibration_xml(text: str | bytes, source: str = "netftapi2.xml") -> Calibration:
    """The calibration of ``netftapi2.xml`` (elements ``cfgcpf``, ``cfgcpt``, ``cfgfu``,
    ``cfgtu``; ``cfgfu``/``cfgtu`` are unit names, or ATI's unit codes 1..6 / 1..6)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RdtError(f"{source}: not XML ({exc})") from None

    def field(tag: str) -> str:
        el = root.find(f".//{tag}")
        if el is None or el.text is None or not el.text.strip():
            raise RdtError(f"{source}: missing element <{tag}>")
        return el.text.strip()

    def number(tag: str) -> float:
        raw = field(tag)
        try:
            return float(raw)
        except ValueError:
            raise RdtError(f"{source}: <{tag}> is {raw!r}, not a number") from None

    fu, tu = field("cfgfu"), field("cfgtu")
    # ATI's numeric codes (Net F/T manual, "Force units" / "Torque units")
    fu = FORCE_UNIT_CODES.get(fu, fu)
    tu = TORQUE_UNIT_CODES.get(tu, tu)
    try:
        return Calibration(number("cfgcpf"), number("cfgcpt"), fu, tu)
    except RdtError as exc:
        raise RdtError(f"{source}: {exc}") from None


# ATI's unit codes of netftapi2.xml's cfgfu / cfgtu (Net F/T manual, "Force units" / "Torque
# units"); the names go in scfgfu / scfgtu
FORCE_UNIT_CODES = {"1": "lbf", "2": "N", "3": "klbf", "4": "kN", "5": "kgf", "6": "gf"}
TORQUE_UNIT_CODES = {"1": "lbf-in", "2": "lbf-ft", "3": "N-m", "4": "N-mm", "5": "kgf-cm", "6": "kN-m"}


def _unit_code(codes: dict[str, str], units: str) -> tuple[str, str]:
    """(code, ATI's name) of ``units`` (case-insensitive; N·m aliases map to N-m)."""
    key = {"nm": "n-m", "nmm": "n-mm"}.get(units.strip().lower(), units.strip().lower())
    for code, name in codes.items():
        if name.lower() == key:
            return code, name
    raise RdtError(f"calibration: units {units!r} have no ATI unit code ({', '.join(codes.values())})")


def exact_number(v: float) -> str:
    """``v`` as text that reads back to the same float (integers without a fraction)."""
    return str(int(v)) if float(v).is_integer() and abs(v) < 2**53 else repr(float(v))


def calibration_xml(
    cal: Calibration,
    product: str = "Net F/T (thex-sitl RDT emulator)",
    rdt_rate_hz: float | None = None,
    rdt_buffer: int = 1,
) -> str:
    """``netftapi2.xml`` in ATI's layout carrying ``cal``: ``cfgfu``/``cfgtu`` the unit codes,
    ``scfgfu``/``scfgtu`` their names, ``cfgcpf``/``cfgcpt`` the counts written exactly,
    ``prodname``, the RDT rate (``comrdtrate``) and buffer size (``comrdtbsiz``)."""
    fcode, fname = _unit_code(FORCE_UNIT_CODES, cal.force_units)
    tcode, tname = _unit_code(TORQUE_UNIT_CODES, cal.torque_units)
    rows = [
        ("prodname", escape(product)),
        ("setserial", "EMU00001"),
        ("cfgcalsel", "0"),
        ("cfgfu", fcode),
        ("cfgtu", tcode),
        ("cfgcpf", exact_number(cal.counts_per_force)),
        ("cfgcpt", exact_number(cal.counts_per_torque)),
        ("scfgfu", fname),
        ("scfgtu", tname),
        ("comrdte", "1"),
        ("comrdtbsiz", str(rdt_buffer)),
    ]
    if rdt_rate_hz is not None:
        rows.append(("comrdtrate", exact_number(rdt_rate_hz)))
    body = "".join(f"<{k}>{v}</{k}>\n" for k, v in rows)
    return f'<?xml version="1.0" encoding="utf-8"?>\n<netft>\n{body}</netft>\n'


def fetch_calibration(host: str, port: int = 80, timeout_s: float = 2.0) -> Calibration:
    """GET ``http://HOST[:PORT]/netftapi2.xml`` and parse it; errors name the URL."""
    import urllib.error
    import urllib.request

    url = f"http://{host}:{port}/netftapi2.xml" if port != 80 else f"http://{host}/netftapi2.xml"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            body = r.read(1 << 20)
    except (urllib.error.URLError, OSError) as exc:
        raise RdtError(
            f"{url}: cannot read the calibration ({exc}); give --counts-per-force "
            "and --counts-per-torque instead"
        ) from None
    return parse_calibration_xml(body, url)
