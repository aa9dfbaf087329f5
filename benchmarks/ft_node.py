"""Latency and CPU of ``thex-sitl ft-node``: RDT record sent → WrenchStamped sample received on
Zenoh, at 1 kHz and 7 kHz record rates. Three processes on loopback, as on a vehicle: an RDT
sender (the emulator's :class:`bridge.ft.rdt_emulator.RdtServer`, paced on the monotonic clock,
noting each record's send time), the ft-node (``--stamp sequence``: each sample's stamp names
its record) and this process (a Zenoh subscriber noting each sample's arrival in its callback).
CLOCK_MONOTONIC is one clock for every process of the machine, so arrival − send is the
latency sensor → node → controller's Zenoh session (what the controller adds on top is its
queue drain, < 1 period). CPU use of the node: its utime + stime (``/proc/PID/stat``) over the
streaming window / that window's wall time.

    python benchmarks/ft_node.py [--seconds 5] [--rates 1000,7000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def sender(port_q: mp.Queue, rate_hz: float, seconds: float, out_q: mp.Queue, go: object) -> None:
    sys.path.insert(0, str(ROOT))
    from bridge.ft import rdt
    from bridge.ft.rdt_emulator import RdtServer, run_paced

    srv = RdtServer(rdt.Calibration(1e6, 1e6), internal_rate_hz=rate_hz)
    sent: dict[int, int] = {}
    srv.on_send = lambda seq, t_ns: sent.__setitem__(seq, t_ns)
    port_q.put(srv.port)
    if not srv.wait_client(60.0):
        out_q.put({})
        return
    source = lambda t: (2.5, 0.0, 0.0, 0.0, 0.0, 0.01)  # noqa: E731
    run_paced(srv, source, rate_hz, None, stop=go)  # warm-up: until the subscriber hears it
    time.sleep(0.2)
    sent.clear()
    srv.internal_rate_hz = rate_hz
    t_off = srv.rdt_sequence / rate_hz  # continue the stamps where the warm-up stopped
    run_paced(srv, lambda t: source(t), rate_hz, seconds, t_offset_s=t_off)
    srv.close()
    out_q.put(sent)


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def bench(rate_hz: float, seconds: float) -> dict[str, float]:
    import zenoh

    from bridge.mavlink.link import free_port
    from bridge.zenoh.ft import decode_wrench_stamped, make_config

    zport = free_port(socket.SOCK_STREAM)
    env = dict(
        os.environ,
        THEX_ZENOH_PORT=str(zport),
        PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p),
    )
    os.environ["THEX_ZENOH_PORT"] = str(zport)
    ctx = mp.get_context("spawn")
    port_q, out_q = ctx.Queue(), ctx.Queue()
    go = ctx.Event()
    snd = ctx.Process(target=sender, args=(port_q, rate_hz, seconds, out_q, go))
    snd.start()
    rport = port_q.get(timeout=60)
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "ft-node",
            "--sensor",
            f"netft:127.0.0.1:{rport}",
            "--counts-per-force",
            "1000000",
            "--counts-per-torque",
            "1000000",
            "--stamp",
            "sequence",
            "--sequence-rate",
            str(rate_hz),
            "--quiet",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    arrivals: dict[int, int] = {}

    def on_sample(s: object) -> None:
        t = time.monotonic_ns()
        t_s, _, _ = decode_wrench_stamped(bytes(s.payload.to_bytes()))  # type: ignore[attr-defined]
        arrivals[round(t_s * rate_hz)] = t

    session = zenoh.open(make_config(None, "connect"))
    sub = session.declare_subscriber("rt/thex/ft/wrench", on_sample)
    while not arrivals and snd.is_alive():  # the chain carries samples end to end
        time.sleep(0.01)
    go.set()
    time.sleep(0.2)
    c0, w0 = cpu_s(node.pid), time.monotonic()
    sent = out_q.get(timeout=seconds + 120)
    c1, w1 = cpu_s(node.pid), time.monotonic()
    time.sleep(0.2)
    sub.undeclare()
    session.close()
    node.terminate()
    out, _ = node.communicate(timeout=20)
    snd.join(timeout=10)
    # record with rdt_sequence s carries ft_sequence s - 1 (stamp (s - 1) / rate)
    lat = np.array([(arrivals[s - 1] - t) * 1e-3 for s, t in sent.items() if s - 1 in arrivals])
    return {
        "rate_hz": rate_hz,
        "sent": len(sent),
        "received": len(lat),
        "median_us": float(np.median(lat)),
        "p99_us": float(np.percentile(lat, 99)),
        "max_us": float(lat.max()),
        "node_cpu": (c1 - c0) / (w1 - w0),
        "node_line": out.strip(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rates", default="1000,7000")
    a = ap.parse_args()
    print(
        f"ft-node: RDT record sent -> Zenoh sample received, {a.seconds:g} s per rate, "
        f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    for r in (float(x) for x in a.rates.split(",")):
        b = bench(r, a.seconds)
        print(
            f"  {b['rate_hz']:6.0f} Hz: {b['received']}/{b['sent']} samples, latency median "
            f"{b['median_us']:.0f} µs, p99 {b['p99_us']:.0f} µs, max {b['max_us']:.0f} µs; "
            f"node CPU {100 * b['node_cpu']:.1f} % of one core"
        )
        print(f"          {b['node_line'].splitlines()[-1] if b['node_line'] else ''}")


if __name__ == "__main__":
    main()
