"""Speed of the chain controller ⇄ PX4 (Zenoh bridge) ⇄ px4-sim, against the in-process loop.

    python benchmarks/px4_chain.py                      # the stand-in PX4 (tests/bridge)
    THEX_PX4_BIN=.../bin/px4 python benchmarks/px4_chain.py --task push-and-slide

Prints, measured in one run: the in-process loop at the same rate (multiple of real time); the
lockstep chain (multiple of real time and ratio to the in-process loop); the chain paced to real
time (px4-sim --real-time): telemetry→command latency through Zenoh, median and p99, as the
controller measures it (sensor_combined arrival → actuator_motors sent). Figures, never pass/fail.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "bridge"))

LOCATOR = "udp/127.0.0.1:7447"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "thex_sitl.cli", *args]


def chain(task: str, level: str, duration: float, arm_at: float, real_time: bool,
          workdir: Path) -> str:
    """One chain flight; the controller's summary text."""
    common = ["--task", task, "--level", level, "--duration", str(duration)]
    procs: list[subprocess.Popen[str]] = []
    px4 = None
    try:
        ctl = subprocess.Popen(cli("controller", "--connect", "udp:127.0.0.1:14540", "--commands",
                                   "px4-zenoh", "--telemetry", "px4-zenoh", "--ft", "zenoh",
                                   "--arm-at", str(arm_at), "--no-plots", *common),
                               cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        procs.append(ctl)
        assert ctl.stdout is not None
        head = ""
        while not head.endswith("\n") or "[controller] link" not in head:  # its Zenoh peer is
            line = ctl.stdout.readline()  # up before PX4, whose zenoh-pico does not reconnect
            if not line:
                break
            head += line
        sim_args = ["px4-sim", "--keep-listening", "--quiet", "--sync-controller", *common]
        procs.append(subprocess.Popen(cli(*sim_args + (["--real-time"] if real_time else [])),
                                      cwd=ROOT, text=True, stdout=subprocess.DEVNULL))
        from bridge_helpers import wait_listening

        wait_listening(4560, procs[-1])
        if os.environ.get("THEX_PX4_BIN"):
            from real_px4 import Px4Instance

            px4 = Px4Instance(workdir, zenoh_locator=LOCATOR)
        else:
            procs.append(subprocess.Popen([sys.executable, str(ROOT / "tests" / "bridge" / "px4_standin.py"),
                                           "--zenoh", LOCATOR], cwd=ROOT, stdout=subprocess.DEVNULL))
        out, _ = ctl.communicate(timeout=900)
        return head + out
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
        if px4 is not None:
            px4.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="push-and-slide")
    ap.add_argument("--level", default="jerk")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--arm-at", type=float, default=40.0)
    a = ap.parse_args()
    from thex_sitl.sim.runner import RunSpec, run
    from thex_sitl.warmup import warm_up

    warm_up()
    spec = RunSpec(task=a.task, level=a.level, duration_s=a.duration, control_rate_hz=250.0)
    t0 = time.perf_counter()
    run(spec)
    inproc = a.duration / (time.perf_counter() - t0)
    who = "real PX4 (THEX_PX4_BIN)" if os.environ.get("THEX_PX4_BIN") else "stand-in PX4"
    print(f"{a.task}, {a.level} level, {a.duration:g} s at 250 Hz, {who}")
    print(f"  in-process loop          {inproc:7.1f}x real time")
    tmp = Path(tempfile.mkdtemp(prefix="px4_chain_"))
    try:
        for real_time in (False, True):
            text = chain(a.task, a.level, a.duration, a.arm_at, real_time, tmp / str(real_time))
            speed = re.search(r"simulated in [\d.]+ s \(([\d.]+)x real time\)", text)
            lat = re.search(r"latency median (\d+) µs, p99 (\d+) µs", text)
            if speed is None or lat is None:
                print(f"  chain failed:\n{text}")
                return 1
            x = float(speed.group(1))
            label = "chain, paced to real time" if real_time else "chain, lockstep          "
            print(f"  {label}{x:7.1f}x real time ({x / inproc:.2f} of in-process); "
                  f"telemetry->command median {lat.group(1)} µs, p99 {lat.group(2)} µs")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
