"""What every Zenoh receiver does with a payload before the controller may see it.

Anything that can open a session on the key can publish there (with the loopback default and no
ACL: any local process), so a receiver must survive any payload and say what it refused.
:class:`SampleGate` is shared by :class:`bridge.zenoh.ft.FtSubscriber` and
:class:`bridge.px4.zenoh_px4.Px4TelemetrySource` (one gate per key). ``feed(payload)`` never
raises; in order it:

1. counts the payload (``received``) and refuses one longer than ``max_bytes`` (``oversized``)
   before copying or decoding it;
2. drops a byte-identical copy of the last accepted payload (``duplicates``, not a rejection: a
   lockstep simulator repeats its frozen sample while disarmed, and the copy changes nothing);
3. decodes it: a :class:`DecodeError` gives its own reason (``truncated``, ``bad_length``,
   ``bad_encapsulation``, ``bad_frame_id``, ``wrong_frame_id``, ``bad_frame``), any other
   exception ``decode_error:<Type>``;
4. checks the values it carries: NaN/Inf → ``non_finite``; beyond the gate's absolute limit
   → ``out_of_range``; a quaternion whose norm is off by more than 0.1 → ``bad_quaternion``
   (the supervisor renormalises the small errors);
5. checks its timestamp against the last accepted one (:class:`TimeGate`): ``timestamp_back``,
   ``timestamp_repeat``, ``timestamp_jump`` (more than ``max_jump_us`` ahead: far in the future),
   ``bad_timestamp`` (negative);
6. hands the accepted sample on (bounded queue: when the consumer stops draining, the oldest
   queued sample is dropped and counted as ``overflow``).

Every rejection is counted by reason (``counters()``) and kept, with the payload's length and
first 16 bytes, for the process's events log (``take_rejects()``, drained by the main thread:
the log is written from one thread only; details beyond ``MAX_PENDING`` between two drains are
counted as ``details_dropped``, the counts stay exact). So ``received == accepted + duplicates +
sum(rejected)`` at any quiet moment. A flood (more than ``flood_hz`` payloads in one second) is
not refused for its rate — its samples are judged one by one, the genuine ones must keep
arriving — but each flooded second is counted and reported (``floods``).

Timestamps: a source clock that jumps for good (a PX4 reboot, a stream back after an outage
longer than ``max_jump_us``) is followed after ``resync_after`` consecutive mutually consistent
refused samples spanning ``resync_min_s`` of local time with no accepted sample in between
(``resyncs``, 20 ms at 1 kHz); so one forged far-future sample cannot lock the genuine stream
out, while forged samples interleaved with a live genuine stream (one accepted sample resets
the count) never move the gate, however fast they come. What no receiver can refuse is a
well-formed, plausible sample slightly newer than the genuine stream (Zenoh payloads are not
authenticated): the deployment ACL files are what keep other publishers off the key
(``bridge/README.md``).
"""

from __future__ import annotations

import collections
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

MAX_PENDING = 8192  # rejection details kept between two drains of the events log
FLOOD_HZ = 5000.0  # payloads per second on one key counted as a flood (5× a 1 kHz sensor)
MAX_JUMP_US = 1_000_000  # a sample more than 1 s ahead of the last accepted one is refused
RESYNC_AFTER = 20  # consistent refused samples that move the gate to a new timeline ...
RESYNC_MIN_S = 0.02  # ... spanning at least this long on the local clock, none accepted
QUEUE_MAX = 65536  # accepted samples waiting for the consumer (≈ 65 s at 1 kHz)


class DecodeError(ValueError):
    """A payload that is not a well-formed sample; ``reason`` is the counter name."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass(frozen=True)
class Check:
    """How to judge a decoded sample: its time (µs), its values, its quaternions."""

    stamp_us: Callable[[Any], int]
    values: Callable[[Any], Iterable[float]]  # every float the sample carries
    limit: float  # |value| above this is refused (units of the sample's fields)
    quaternions: Callable[[Any], Iterable[Iterable[float]]] = lambda s: ()


class TimeGate:
    """Strictly increasing sample times, at most ``max_jump_us`` ahead, with resync (above)."""

    def __init__(
        self,
        max_jump_us: int = MAX_JUMP_US,
        resync_after: int = RESYNC_AFTER,
        resync_min_s: float = RESYNC_MIN_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_jump_us = max_jump_us
        self.resync_after = resync_after
        self.resync_min_s = resync_min_s
        self.clock = clock
        self.last_us: int | None = None
        self._cand_us: int | None = None
        self._cand_n = 0
        self._cand_t0 = 0.0
        self.resyncs = 0

    def check(self, t_us: int) -> str | None:
        """None: accept (and advance); else the reason for refusing ``t_us``."""
        if t_us < 0:
            return "bad_timestamp"
        last = self.last_us
        if last is None or last < t_us <= last + self.max_jump_us:
            self.last_us = t_us
            self._cand_us, self._cand_n = None, 0
            return None
        reason = "timestamp_repeat" if t_us == last else "timestamp_back" if t_us < last else "timestamp_jump"
        c = self._cand_us
        if c is not None and c < t_us <= c + self.max_jump_us:
            self._cand_n += 1
        else:
            self._cand_n, self._cand_t0 = 1, self.clock()
        self._cand_us = t_us
        if self._cand_n >= self.resync_after and self.clock() - self._cand_t0 >= self.resync_min_s:
            self.last_us = t_us
            self._cand_us, self._cand_n = None, 0
            self.resyncs += 1
            return None
        return reason


class SampleGate:
    """Count, validate and forward the payloads of one Zenoh key (module docstring).

    ``decode(payload) -> sample``; accepted samples go to ``out`` as ``wrap(sample)``.
    """

    def __init__(
        self,
        key: str,
        decode: Callable[[bytes], Any],
        check: Check,
        max_bytes: int,
        out: queue.Queue[Any] | None = None,
        wrap: Callable[[Any], Any] = lambda s: s,
        flood_hz: float = FLOOD_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.key = key
        self.decode = decode
        self.check = check
        self.max_bytes = max_bytes
        self.out: queue.Queue[Any] = out if out is not None else queue.Queue(QUEUE_MAX)
        self.wrap = wrap
        self.flood_hz = flood_hz
        self.clock = clock
        self.time = TimeGate(clock=clock)
        self.received = 0
        self.accepted = 0
        self.duplicates = 0
        self.rejected: dict[str, int] = {}
        self.floods = 0
        self.details_dropped = 0
        self._last_payload: bytes | None = None
        self._pending: collections.deque[dict[str, Any]] = collections.deque()
        self._lock = threading.Lock()
        self._win_t = -math.inf
        self._win_n = 0

    # ------------------------------------------------------------------ the receive path
    def feed(self, payload: Any) -> Any:
        """Judge one payload (bytes, or a zenoh ``ZBytes``); the accepted sample or None."""
        try:
            return self._feed(payload)
        except Exception as exc:  # a defect here must not end the receiver either
            self._reject(f"gate_error:{type(exc).__name__}", b"", 0)
            return None

    def _feed(self, payload: Any) -> Any:
        self.received += 1
        now = self.clock()
        if now - self._win_t >= 1.0:
            self._win_t, self._win_n = now, 0
        self._win_n += 1
        if self._win_n == int(self.flood_hz) + 1:
            self.floods += 1
        n = len(payload)
        if n > self.max_bytes:
            self._reject("oversized", b"", n)
            return None
        buf = payload if isinstance(payload, bytes) else bytes(payload.to_bytes())
        if buf == self._last_payload:
            self.duplicates += 1
            return None
        try:
            sample = self.decode(buf)
        except DecodeError as exc:
            self._reject(exc.reason, buf, n)
            return None
        except Exception as exc:  # whatever a decoder raises is a bad payload
            self._reject(f"decode_error:{type(exc).__name__}", buf, n)
            return None
        why = self._judge(sample)
        if why is not None:
            self._reject(why, buf, n)
            return None
        self._last_payload = buf
        self.accepted += 1
        item = self.wrap(sample)
        try:
            self.out.put_nowait(item)
        except queue.Full:
            try:
                self.out.get_nowait()
            except queue.Empty:
                pass
            self._count("overflow")
            self.out.put_nowait(item)
        return sample

    def _judge(self, sample: Any) -> str | None:
        c = self.check
        lim = c.limit
        for v in c.values(sample):
            if not math.isfinite(v):
                return "non_finite"
            if abs(v) > lim:
                return "out_of_range"
        for q in c.quaternions(sample):
            if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 0.1:
                return "bad_quaternion"
        return self.time.check(int(c.stamp_us(sample)))

    def _count(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _reject(self, reason: str, buf: bytes, n: int) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            if len(self._pending) < MAX_PENDING:
                self._pending.append({"reason": reason, "len": n, "head": buf[:16].hex()})
            else:
                self.details_dropped += 1

    # ------------------------------------------------------------------ the record
    def take_rejects(self) -> list[dict[str, Any]]:
        """The rejection details since the last call (for ``reject`` events)."""
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
        return out

    def counters(self) -> dict[str, Any]:
        with self._lock:
            rej = dict(self.rejected)
        return {
            "received": self.received,
            "accepted": self.accepted,
            "duplicates": self.duplicates,
            "rejected": rej,
            "resyncs": self.time.resyncs,
            "floods": self.floods,
            "details_dropped": self.details_dropped,
        }


def record(events: Any, gates: Iterable[SampleGate]) -> None:
    """Write the gates' pending rejections to an :class:`bridge.mavlink.record.EventLog` as ``reject``
    events (``source`` "zenoh", ``key``, ``reason``, ``len``, ``head``), as the MAVLink links'."""
    if events is None:
        return
    for g in gates:
        for r in g.take_rejects():
            events.write("reject", source="zenoh", key=g.key, **r)


def summary(gates: Iterable[SampleGate]) -> str:
    """One line per key for a process's closing summary (empty when there is no gate)."""
    lines = []
    for g in gates:
        c = g.counters()
        rej = ", ".join(f"{k} {v}" for k, v in sorted(c["rejected"].items())) or "none"
        lines.append(
            f"  zenoh {g.key}: {c['received']} received, {c['accepted']} accepted, "
            f"{c['duplicates']} duplicates, rejected: {rej}"
            + (f"; {c['floods']} flooded seconds" if c["floods"] else "")
            + (f"; {c['resyncs']} resyncs" if c["resyncs"] else "")
        )
    return "\n".join(lines)


def gates_of(receivers: Iterable[Any]) -> list[SampleGate]:
    """The gates of some Zenoh receivers (``.gate`` or ``.gates``; None entries skipped)."""
    out: list[SampleGate] = []
    for r in receivers:
        if r is None:
            continue
        g = getattr(r, "gate", None)
        if isinstance(g, SampleGate):
            out.append(g)
        out += [x for x in getattr(r, "gates", ()) if isinstance(x, SampleGate)]
    return out


def record_receivers(events: Any, receivers: Iterable[Any]) -> None:
    """:func:`record` for the receivers' gates, plus their pending warnings (``warning``
    events: ``take_warnings()`` of :class:`bridge.zenoh.ft.FtSubscriber`)."""
    if events is None:
        return
    receivers = [r for r in receivers if r is not None]
    record(events, gates_of(receivers))
    for r in receivers:
        take = getattr(r, "take_warnings", None)
        for text in take() if take is not None else ():
            events.write("warning", source="zenoh", key=getattr(r, "key", None), text=text)


def counters_field(receivers: Iterable[Any]) -> dict[str, Any]:
    """``{"zenoh": {key: counters}}`` for a ``counters``/``stats`` event ({} without gates)."""
    gates = gates_of(receivers)
    return {"zenoh": {g.key: g.counters() for g in gates}} if gates else {}
