"""A lossy UDP relay for tests: ``python tests/bridge/lossy.py --listen H:P --forward H:P [...]``.

Topology: the plant streams to ``--listen`` (its link ``udp:127.0.0.1:PLANT:LISTEN``); the relay
forwards every datagram, unless dropped, to ``--forward`` (the controller's port) from its own
ephemeral socket, and the controller's answers back to the last address the plant sent from.
Drops: each datagram independently with probability ``--loss``; plus bursts that drop every
datagram in both directions for ``--burst-ms``, starting every ``--burst-every-s`` on average
(exponential gaps; the first after ``--burst-start-s``); ``--bursts N`` caps their number.
Seeded (``--seed``) so a run's drop pattern is reproducible. On SIGTERM it writes
``--stats FILE`` (JSON: forwarded/dropped per direction, bursts) and exits.
``--wait-signal``: forward everything until the relay gets SIGUSR1; the drop model (random loss,
and the burst schedule counted from the signal) applies from then on, so a test can let the
pre-flight handshake through untouched and start the faults once the vehicle is armed.
"""

from __future__ import annotations

import argparse
import json
import random
import select
import signal
import socket
import time
from typing import Any


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


def run(args: argparse.Namespace) -> dict[str, Any]:
    rng = random.Random(args.seed)
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the plant
    a.bind(_addr(args.listen))
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the controller
    b.bind(("127.0.0.1", 0))
    fwd = _addr(args.forward)
    plant: Any = None
    st: dict[str, Any] = {
        "up_fwd": 0,
        "up_drop": 0,
        "down_fwd": 0,
        "down_drop": 0,
        "bursts": [],
        "loss": args.loss,
        "burst_ms": args.burst_ms,
        "activated": not args.wait_signal,
    }
    stop = [False]
    go = [not args.wait_signal, False]  # drop model active, activation pending

    def on_term(*_: Any) -> None:
        stop[0] = True

    def on_usr1(*_: Any) -> None:
        if not go[0]:
            go[0] = go[1] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    signal.signal(signal.SIGUSR1, on_usr1)
    t0 = time.monotonic()
    next_burst = t0 + args.burst_start_s if args.burst_ms > 0 and go[0] else float("inf")
    burst_end = -1.0
    while not stop[0]:
        try:
            r, _, _ = select.select([a, b], [], [], 0.05)
        except InterruptedError:
            continue
        now = time.monotonic()
        if go[1]:  # SIGUSR1 arrived: the drop model starts now
            go[1] = False
            t0 = now
            st["activated"] = True
            if args.burst_ms > 0:
                next_burst = now + args.burst_start_s
        if now >= next_burst and len(st["bursts"]) < args.bursts:
            burst_end = now + args.burst_ms * 1e-3
            st["bursts"].append(round(now - t0, 4))
            gap = rng.expovariate(1.0 / args.burst_every_s) if args.burst_every_s > 0 else 1e9
            next_burst = burst_end + gap
        for s in r:
            try:
                data, src = s.recvfrom(65536)
            except OSError:
                continue
            up = s is a  # plant → controller
            if up:
                plant = src
            drop = go[0] and (now < burst_end or rng.random() < args.loss)
            key = "up" if up else "down"
            if drop or (not up and plant is None):
                st[key + "_drop"] += 1
                continue
            st[key + "_fwd"] += 1
            try:
                (b if up else a).sendto(data, fwd if up else plant)
            except OSError:
                pass
    a.close()
    b.close()
    return st


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, help="HOST:PORT the plant streams to")
    p.add_argument("--forward", required=True, help="HOST:PORT of the controller")
    p.add_argument("--loss", type=float, default=0.0, help="random drop probability")
    p.add_argument("--burst-ms", type=float, default=0.0, help="length of a total outage, ms")
    p.add_argument("--burst-every-s", type=float, default=1.0, help="mean gap between bursts")
    p.add_argument("--burst-start-s", type=float, default=0.0, help="first burst after this")
    p.add_argument("--bursts", type=int, default=1_000_000, help="at most this many bursts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--wait-signal", action="store_true", help="drop nothing until SIGUSR1 (the drop model starts then)"
    )
    p.add_argument("--stats", default=None, help="write counts here (JSON) at exit")
    args = p.parse_args(argv)
    st = run(args)
    if args.stats:
        with open(args.stats, "w") as f:
            json.dump(st, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
