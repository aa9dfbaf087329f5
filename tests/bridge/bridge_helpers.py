"""Process helpers for the bridge tests (imported by conftest.py and the tests)."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "thex_sitl.cli", *args]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(p for p in [str(ROOT), e.get("PYTHONPATH", "")] if p)
    return e


class Procs:
    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, args: list[str], **kw: object) -> subprocess.Popen[str]:
        p = subprocess.Popen(
            args, env=env(), cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw
        )  # type: ignore[call-overload]
        self.procs.append(p)
        return p

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def read_metrics(out: Path) -> dict[str, float]:
    return json.loads((out / "metrics.json").read_text())["metrics"]


def pty_pair(baud: int | None = None, drop: float = 0.0, seed: int = 0) -> tuple[str, str, threading.Event]:
    """Two linked serial devices (what ``socat pty,raw pty,raw`` makes): bytes written to one
    come out of the other, relayed between the two pty masters by a thread. A pty has no baud
    rate: ``baud`` makes the relay carry at most baud/10 bytes/s each way (8N1), and ``drop``
    loses that fraction of the relayed bytes (seeded) — a degraded serial link."""
    import random

    m1, s1 = pty.openpty()
    m2, s2 = pty.openpty()
    for fd in (s1, s2):
        tty.setraw(fd)
    stop = threading.Event()
    rng = random.Random(seed)
    budget = {m1: 0.0, m2: 0.0}
    t_last = time.monotonic()

    def relay() -> None:
        nonlocal t_last
        try:
            while not stop.is_set():
                r, _, _ = select.select([m1, m2], [], [], 0.05)
                if baud is not None:
                    now = time.monotonic()
                    for k in budget:
                        budget[k] = min(baud / 10 * 0.05, budget[k] + (now - t_last) * baud / 10)
                    t_last = now
                for fd in r:
                    n = 65536 if baud is None else int(budget[fd])
                    if n <= 0:
                        continue
                    try:
                        data = os.read(fd, n)
                    except OSError:
                        continue
                    if baud is not None:
                        budget[fd] -= len(data)
                    if drop > 0:
                        data = bytes(b for b in data if rng.random() >= drop)
                    os.write(m2 if fd == m1 else m1, data)
                if baud is not None:
                    time.sleep(0.001)  # the budget refills; no spinning on unread bytes
        finally:
            for fd in (m1, m2, s1, s2):
                os.close(fd)

    threading.Thread(target=relay, daemon=True).start()
    return os.ttyname(s1), os.ttyname(s2), stop


def wait_event(path: Path, ev: str, timeout_s: float, **match: Any) -> dict[str, Any] | None:
    """The first record of kind ``ev`` (with the given field values) in the events log at
    ``path``, polled until ``timeout_s``; None if it never appears."""
    from bridge.mavlink.record import read_events

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            for e in read_events(path):
                if e["ev"] == ev and all(e.get(k) == v for k, v in match.items()):
                    return e
        time.sleep(0.05)
    return None


TIMING_METRICS = ("qp_time_median_us", "qp_time_p99_us")  # wall-clock, differ run to run


def assert_same_flight(got: dict[str, Any], ref: dict[str, Any], rel: float = 1e-9) -> None:
    """Every metric of ``got`` equals ``ref``'s (numbers to ``rel``; text exactly), timing aside."""
    import pytest

    for k, v in ref.items():
        if k in TIMING_METRICS:
            continue
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            assert got[k] == pytest.approx(v, rel=rel), k
        else:
            assert got[k] == v, k


def wait_listening(port: int, proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Until something accepts TCP connections on 127.0.0.1:``port`` (``proc`` must stay up;
    a px4-sim under test needs ``--keep-listening`` to survive this probe)."""
    import socket

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            assert time.monotonic() < deadline and proc.poll() is None, f"nothing listens on {port}"
            time.sleep(0.1)
