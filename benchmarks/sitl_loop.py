"""SITL loop benchmark: plant and controller as two processes over MAVLink on UDP loopback.

Prints
- lockstep throughput as a multiple of real time at 500 Hz and 1 kHz control
  (simulated seconds / wall seconds of the controller's flight loop);
- real-time clock at 500 Hz: telemetry-received → setpoint-sent latency (median, p99) measured
  in the controller, achieved telemetry and setpoint rates, and setpoints lost on the way
  (sent by the controller − received by the plant) over ``--seconds`` (default 60).

Usage: ``python benchmarks/sitl_loop.py [--seconds 60] [--lockstep-seconds 5] [--task T]``.
The 500 Hz runs use a copy of the task file with ``control_rate_hz = 500``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge.link import free_port  # noqa: E402
from sitl_models import data_path  # noqa: E402
from thex_sitl.sim.runner import RunSpec, run  # noqa: E402
from thex_sitl.sim.task import TASK_FILES  # noqa: E402


def task_at_rate(task: str, rate_hz: float, tmp: Path) -> str:
    src = Path(data_path("tasks", TASK_FILES[task])).read_text()
    text, n = re.subn(r"(?m)^control_rate_hz\s*=\s*[\d.]+", f"control_rate_hz = {rate_hz}", src)
    assert n == 1, "control_rate_hz not found in the task file"
    out = tmp / f"{task}_{int(rate_hz)}hz.toml"
    out.write_text(text)
    return str(out)


def fly(task: str, clock: str, seconds: float) -> tuple[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(ROOT), env.get("PYTHONPATH", "")] if p)
    p1, p2 = free_port(), free_port()
    cmd = [sys.executable, "-m", "thex_sitl.cli"]
    common = ["--task", task, "--duration", str(seconds)]
    plant = subprocess.Popen([*cmd, "plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--clock",
                              clock, "--exit-after-flight", *common], env=env, cwd=ROOT,
                             text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        ctrl = subprocess.run([*cmd, "controller", "--connect", f"udp:127.0.0.1:{p2}",
                               "--no-plots", *common], env=env, cwd=ROOT, text=True,
                              capture_output=True, timeout=seconds * 20 + 120)
        pout, _ = plant.communicate(timeout=20)
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.wait()
    if ctrl.returncode != 0:
        raise SystemExit(f"controller failed:\n{ctrl.stdout}\n{ctrl.stderr}")
    return ctrl.stdout, pout


def _num(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    if m is None:
        raise SystemExit(f"pattern {pattern!r} not in output:\n{text}")
    return float(m.group(1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="real-time run length, s")
    ap.add_argument("--lockstep-seconds", type=float, default=5.0,
                    help="simulated seconds per lockstep run")
    ap.add_argument("--task", default="push-and-slide", choices=sorted(TASK_FILES))
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t500 = task_at_rate(a.task, 500.0, Path(tmp))
        print(f"SITL loop benchmark, task {a.task}, UDP loopback, {os.cpu_count()} CPUs")
        for label, task in (("500 Hz", t500), ("1 kHz", a.task)):
            out, _ = fly(task, "lockstep", a.lockstep_seconds)
            x = _num(r"\(([\d.]+)x real time\)", out)
            lat50 = _num(r"latency median (\d+) µs", out)
            t0 = time.perf_counter()
            run(RunSpec(task=task, duration_s=a.lockstep_seconds))
            x_in = a.lockstep_seconds / (time.perf_counter() - t0)
            print(f"  lockstep {label:>6}: {x:5.1f}x real time over {a.lockstep_seconds:.0f} s "
                  f"simulated (telemetry→setpoint median {lat50:.0f} µs; the in-process "
                  f"`simulate` loop: {x_in:.1f}x)")
        out, pout = fly(t500, "realtime", a.seconds)
    sent = int(_num(r"(\d+) setpoints sent", out))
    recv = int(_num(r"stopped after \d+ steps, (\d+) setpoints", pout))
    steps = int(_num(r"stopped after (\d+) steps", pout))
    wall = _num(r"simulated in ([\d.]+) s", out)
    ctrl_steps = int(_num(r": (\d+) steps,", out))
    med = _num(r"latency median (\d+) µs", out)
    p99 = _num(r"p99 (\d+) µs", out)
    rx_lost = int(_num(r"rx lost (\d+)", out))
    print(f"  real time 500 Hz, {a.seconds:.0f} s: telemetry→setpoint latency median {med:.0f} µs, "
          f"p99 {p99:.0f} µs")
    print(f"    plant steps {steps} ({steps / wall:.1f} Hz over the {wall:.1f} s flight), "
          f"controller periods {ctrl_steps} ({ctrl_steps / wall:.1f} Hz)")
    print(f"    setpoints sent {sent}, received by the plant {recv}, lost {sent - recv}; "
          f"telemetry frames lost (sequence gaps) {rx_lost}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
