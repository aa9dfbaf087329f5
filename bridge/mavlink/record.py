"""The flight record: an append-only .tlog of every MAVLink frame and a JSON-lines event log.

``.tlog`` (MAVProxy / MAVExplorer format): per frame an 8-byte big-endian Unix timestamp in µs,
then the raw frame bytes exactly as sent or received (signed frames keep their trailer).

``*.events.jsonl``: one JSON object per line, ``{"t": unix_s, "ev": KIND, ...}``. Kinds:
``start`` (process, links, options), ``reject`` (reason, src [sys, comp], msgid, len, head hex:
every rejected input), ``counters`` (link counters, every 1 s and at exit as ``stats``),
``qp`` (controller: batches of per-step status codes and solve times), ``fault`` (a fault
transition: name, state, sim time), ``mode``, ``arm``, ``supervisor`` (the controller's
supervisor events, when it exposes them).

Both files are opened for appending and flushed to the operating system at least every
``flush_interval_s`` (0.1 s) while the process runs (``tick`` is called from the main loops and
on every write), so a process killed with SIGKILL leaves both readable up to ~0.1 s before its
death. They are also fsync'd every ``fsync_interval_s`` (1.0 s) by a background thread per file
(``os.fsync`` releases the GIL: the control loop never waits on the disk) and at ``close``, so
a power cut loses at most the last ~1.1 s (flush + fsync interval). Cost:
``python benchmarks/record_fsync.py`` (README "Failing safe").
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

FLUSH_INTERVAL_S = 0.1
FSYNC_INTERVAL_S = 1.0  # 0: never fsync (flush only)


def events_path_for(tlog: str | Path) -> Path:
    """``flight.tlog`` → ``flight.events.jsonl`` (next to it)."""
    p = Path(tlog)
    return p.with_name((p.stem if p.suffix == ".tlog" else p.name) + ".events.jsonl")


class _AppendOnlyFile:
    """An append-only file flushed to the OS at most ``flush_interval_s`` after a write, so a
    killed process leaves a record up to its last fraction of a second, and fsync'd every
    ``fsync_interval_s`` by its own daemon thread when something was flushed since the last
    fsync (``fsyncs`` counts them, ``fsync_s`` sums their time)."""

    def __init__(
        self,
        path: str | Path,
        mode: str,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync_interval_s: float = FSYNC_INTERVAL_S,
    ) -> None:
        self.path = Path(path)
        self.f: Any = open(self.path, mode, encoding=None if "b" in mode else "utf-8")
        self.flush_interval_s = flush_interval_s
        self.fsync_interval_s = fsync_interval_s
        self.t_flush = time.monotonic()
        self.fsyncs = 0
        self.fsync_s = 0.0
        self._dirty = False  # flushed to the OS since the last fsync
        self._lock = threading.Lock()  # fsync vs close
        self._stop = threading.Event()
        self._syncer: threading.Thread | None = None
        if fsync_interval_s > 0:
            self._syncer = threading.Thread(
                target=self._sync_loop, daemon=True, name=f"fsync {self.path.name}"
            )
            self._syncer.start()

    def tick(self) -> None:
        now = time.monotonic()
        if now - self.t_flush >= self.flush_interval_s:
            self.f.flush()
            self._dirty = True
            self.t_flush = now

    def sync(self) -> bool:
        """fsync what was flushed since the last fsync; False if there was nothing."""
        with self._lock:
            if self.f.closed or not self._dirty:
                return False
            self._dirty = False
            t0 = time.perf_counter()
            os.fsync(self.f.fileno())
            self.fsync_s += time.perf_counter() - t0
            self.fsyncs += 1
            return True

    def _sync_loop(self) -> None:
        while not self._stop.wait(self.fsync_interval_s):
            try:
                self.sync()
            except OSError:  # a full or vanished disk must not end the process's loop
                pass

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self.f.closed:
                return
            self.f.flush()
            if self.fsync_interval_s > 0:
                try:
                    os.fsync(self.f.fileno())
                    self.fsyncs += 1
                except OSError:
                    pass
            self.f.close()


class Tlog(_AppendOnlyFile):
    def __init__(
        self,
        path: str | Path,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync_interval_s: float = FSYNC_INTERVAL_S,
    ) -> None:
        super().__init__(path, "ab", flush_interval_s, fsync_interval_s)
        self.frames = 0

    def write(self, frame: bytes | bytearray) -> None:
        self.f.write(int(time.time() * 1e6).to_bytes(8, "big") + bytes(frame))
        self.frames += 1
        self.tick()


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)  # JSON has no NaN/Inf: keep the record valid JSON
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if hasattr(v, "item"):  # numpy scalars
        return _clean(v.item())
    return v


class EventLog(_AppendOnlyFile):
    def __init__(
        self,
        path: str | Path,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync_interval_s: float = FSYNC_INTERVAL_S,
    ) -> None:
        super().__init__(path, "a", flush_interval_s, fsync_interval_s)

    def write(self, ev: str, **fields: Any) -> None:
        rec = {"t": round(time.time(), 6), "ev": ev, **fields}
        try:
            line = json.dumps(rec, separators=(",", ":"), allow_nan=False)
        except (TypeError, ValueError):
            line = json.dumps(_clean(rec), separators=(",", ":"), default=str)
        self.f.write(line + "\n")
        self.tick()

    def reject(self, reason: str, data: Any, msg: Any) -> None:
        """A ``reject`` event for an input the link refused (``Endpoint``'s ``on_reject``)."""
        src = [msg.get_srcSystem(), msg.get_srcComponent()] if msg is not None else None
        self.write(
            "reject",
            reason=reason,
            src=src,
            msgid=msg.get_msgId() if msg is not None else None,
            len=len(data),
            head=bytes(data[:16]).hex(),
        )


def event_log_for(events: str | None, tlog: str | None) -> EventLog | None:
    """The process's events log: ``--events FILE``, else next to ``--tlog``, else none."""
    path = events or (str(events_path_for(tlog)) if tlog else None)
    return EventLog(path) if path else None


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """All complete lines of an event log (a torn last line from a kill is skipped)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def read_tlog(path: str | Path) -> list[tuple[int, bytes]]:
    """(µs stamp, frame) pairs of a .tlog, split with the frame lengths (no CRC check)."""
    data = Path(path).read_bytes()
    out = []
    i = 0
    while i + 8 + 3 <= len(data):
        stamp = int.from_bytes(data[i : i + 8], "big")
        j = i + 8
        magic = data[j]
        if magic == 0xFD:
            n = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif magic == 0xFE:
            n = 8 + data[j + 1]
        else:
            break
        if j + n > len(data):
            break  # torn last frame of a killed process
        out.append((stamp, data[j : j + n]))
        i = j + n
    return out
