"""Cost of fsync'ing the flight record (``bridge/mavlink/record.py``): a controller-like load, per
1 kHz step 2 MAVLink frames into the .tlog (~60 B each) and every 100 steps a ``qp`` batch
into the events log, with fsync off (flush every 0.1 s only) and on (every 1.0 s and every
0.1 s, background thread). Prints per-step write cost (median / p99 / max µs), the mean cost
ratio on/off, and the fsync calls' own time. Run on the disk the records go to (``--dir``):
a tmpfs makes fsync free.

    python benchmarks/record_fsync.py [--steps 20000] [--dir out/bench_fsync]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from bridge.mavlink.record import EventLog, Tlog


def run(d: Path, steps: int, fsync_s: float, paced: bool) -> dict[str, float]:
    d.mkdir(parents=True, exist_ok=True)
    tl, ev = (
        Tlog(d / "f.tlog", fsync_interval_s=fsync_s),
        EventLog(d / "f.events.jsonl", fsync_interval_s=fsync_s),
    )
    frame = b"\xfd" + bytes(59)
    batch = {"k0": 0, "status": [0] * 100, "solve_us": [15] * 100}
    cost = np.empty(steps)
    t_next = time.perf_counter()
    for k in range(steps):
        t0 = time.perf_counter()
        tl.write(frame)
        tl.write(frame)
        if k % 100 == 99:
            ev.write("qp", **batch)
        ev.tick()
        cost[k] = time.perf_counter() - t0
        if paced:  # 1 kHz, as the control loop: the syncer runs while the loop sleeps
            t_next += 1e-3
            while time.perf_counter() < t_next:
                pass
    tl.close()
    ev.close()
    us = cost * 1e6
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
        "fsyncs": tl.fsyncs + ev.fsyncs,
        "fsync_ms_each": 1e3 * (tl.fsync_s + ev.fsync_s) / max(1, tl.fsyncs + ev.fsyncs - 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--dir", default="out/bench_fsync")
    ap.add_argument("--unpaced", action="store_true", help="write as fast as possible")
    a = ap.parse_args()
    root = Path(a.dir)
    res = {}
    for name, fs in (("off", 0.0), ("1.0s", 1.0), ("0.1s", 0.1)):
        res[name] = run(root / name, a.steps, fs, not a.unpaced)
        r = res[name]
        print(
            f"fsync {name:>4}: per step median {r['median_us']:.1f} µs, p99 {r['p99_us']:.1f}, "
            f"max {r['max_us']:.0f}, mean {r['mean_us']:.2f}; {r['fsyncs']} fsyncs, "
            f"{r['fsync_ms_each']:.2f} ms each"
        )
    base = res["off"]["mean_us"]
    for name in ("1.0s", "0.1s"):
        r, o = res[name], res["off"]
        print(
            f"cost ratio fsync {name} / off: median {r['median_us'] / o['median_us']:.3f}, "
            f"mean {r['mean_us'] / base:.3f}, p99 {r['p99_us'] / o['p99_us']:.3f}"
        )
    print(json.dumps(res))
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
