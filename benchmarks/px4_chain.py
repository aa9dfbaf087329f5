"""Speed of the chain controller ⇄ PX4 (Zenoh bridge) ⇄ px4-sim, against its floor and in-process.

    python benchmarks/px4_chain.py                      # the stand-in PX4 (tests/bridge)
    THEX_PX4_BIN=.../bin/px4 python benchmarks/px4_chain.py --task push-and-slide

Prints, measured in one run on the same machine:

- the in-process loop at the same rate (multiple of real time);
- px4-sim + PX4 alone (no controller process: PX4 answers each sample on its own, lockstep):
  the chain's floor, what PX4 and the simulator cost by themselves;
- the lockstep chain (multiple of real time; ratio to the floor, target ≥ 0.5, and to the
  in-process loop);
- for both, where each simulation sample's wall time goes: CPU time per sample of each process
  (from /proc, over the lockstep window), the Python (main) thread apart from the other threads
  (Zenoh's runtime, in the controller and in px4-sim), and the rest of the wall time, when no
  process of the chain ran (waiting: wake-ups, the machine's other load);
- the chain paced to real time (px4-sim --real-time): telemetry→command latency through Zenoh,
  median and p99, as the controller measures it (sensor_combined arrival → actuator_motors sent).

Figures, never pass/fail. The machine may be shared: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "bridge"))

LOCATOR = "udp/127.0.0.1:7447"
CHAIN_TARGET = 0.5  # issue 26: the chain in lockstep at >= 0.5 of px4-sim + PX4 alone
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "thex_sitl.cli", *args]


def threads_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of a process's threads: ``main`` (the thread whose id is the
    process's: Python's interpreter thread) and ``threads`` (all others)."""
    out = {"main": 0.0, "threads": 0.0}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2 :].split()
        cpu = (int(f[11]) + int(f[12])) * TICK_S
        out["main" if int(tid) == pid else "threads"] += cpu
    return out


class CpuSampler:
    """CPU of named processes sampled every 50 ms in a thread; :meth:`between` interpolates."""

    def __init__(self) -> None:
        self.pids: dict[str, int] = {}
        self.samples: list[tuple[float, dict[str, dict[str, float]]]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def add(self, name: str, pid: int) -> None:
        self.pids[name] = pid

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            self.samples.append((now, {n: threads_cpu_s(p) for n, p in list(self.pids.items())}))
            self._stop.wait(0.05)

    def at(self, t: float) -> dict[str, dict[str, float]]:
        """The last sample at or before ``t`` (a process absent then counts from 0)."""
        best: dict[str, dict[str, float]] = {}
        for ts, s in self.samples:
            if ts > t:
                break
            best = s
        return best

    def between(self, t0: float, t1: float) -> dict[str, dict[str, float]]:
        a, b = self.at(t0), self.at(t1)
        return {n: {k: b[n][k] - a.get(n, {}).get(k, 0.0) for k in b[n]} for n in b}

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def split_line(cpu: dict[str, dict[str, float]], wall_s: float, samples: int) -> str:
    """µs per sample: each process (Python main thread + other threads), and the rest."""
    parts = []
    busy = 0.0
    for name, c in cpu.items():
        busy += c["main"] + c["threads"]
        parts.append(
            f"{name} {1e6 * (c['main'] + c['threads']) / samples:.0f} "
            f"({1e6 * c['main'] / samples:.0f} main + {1e6 * c['threads'] / samples:.0f}"
            " other threads)"
        )
    rest = 1e6 * (wall_s - busy) / samples
    return (
        f"per sample (µs of CPU): {', '.join(parts)}; wall {1e6 * wall_s / samples:.0f}, of "
        f"which no chain process running {rest:.0f}"
    )


def start_px4(workdir: Path, procs: list[subprocess.Popen[Any]], sampler: CpuSampler) -> Any:
    """The real PX4 (THEX_PX4_BIN) or the stand-in, connected to the px4-sim already listening."""
    if os.environ.get("THEX_PX4_BIN"):
        from real_px4 import Px4Instance

        px4 = Px4Instance(workdir, zenoh_locator=LOCATOR)
        sampler.add("PX4", px4.proc.pid)
        return px4
    p = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "bridge" / "px4_standin.py"), "--zenoh", LOCATOR],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    procs.append(p)
    sampler.add("PX4 stand-in", p.pid)
    return None


def stop_all(procs: list[subprocess.Popen[Any]], px4: Any) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    if px4 is not None:
        px4.stop()


def alone(task: str, level: str, seconds: float, workdir: Path) -> tuple[float, str]:
    """px4-sim + PX4 without a controller, lockstep for ``seconds`` of wall time: (multiple of
    real time over the lockstep window, the split line)."""
    sampler = CpuSampler()
    procs: list[subprocess.Popen[str]] = []
    px4 = None
    try:
        sim = subprocess.Popen(
            cli("px4-sim", "--keep-listening", "--task", task, "--level", level, "--duration", "100000"),
            cwd=ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        procs.append(sim)
        sampler.add("px4-sim", sim.pid)
        from bridge_helpers import wait_listening

        wait_listening(4560, sim)
        px4 = start_px4(workdir, procs, sampler)
        assert sim.stdout is not None
        t0 = t_sim0 = rate = None
        text = ""
        for line in sim.stdout:
            text += line
            if (m := re.search(r"simulation rate ([\d.]+) Hz", line)) is not None:
                rate = float(m.group(1))
            if (m := re.search(r"lockstep with PX4 from t = ([\d.]+) s", line)) is not None:
                t0, t_sim0 = time.monotonic(), float(m.group(1))
                threading.Timer(seconds, lambda: sim.send_signal(signal.SIGTERM)).start()
            if (m := re.search(r"stopped at t = ([\d.]+) s", line)) is not None:
                t1 = time.monotonic()
                if t0 is None or t_sim0 is None or rate is None:
                    break
                sim_s = float(m.group(1)) - t_sim0
                x = sim_s / (t1 - t0)
                return x, split_line(sampler.between(t0, t1), t1 - t0, round(sim_s * rate))
        raise SystemExit(f"px4-sim + PX4 alone never ran in lockstep:\n{text}")
    finally:
        sampler.stop()
        stop_all(procs, px4)


def chain(
    task: str, level: str, duration: float, arm_at: float, real_time: bool, workdir: Path
) -> tuple[str, str]:
    """One chain flight: the controller's summary text and the per-sample split line."""
    common = ["--task", task, "--level", level, "--duration", str(duration)]
    procs: list[subprocess.Popen[str]] = []
    px4 = None
    sampler = CpuSampler()
    try:
        ctl = subprocess.Popen(
            cli(
                "controller",
                "--connect",
                "udp:127.0.0.1:14540",
                "--commands",
                "px4-zenoh",
                "--telemetry",
                "px4-zenoh",
                "--ft",
                "zenoh",
                "--arm-at",
                str(arm_at),
                "--no-plots",
                *common,
            ),
            cwd=ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        procs.append(ctl)
        sampler.add("controller", ctl.pid)
        assert ctl.stdout is not None
        head = ""
        while not head.endswith("\n") or "[controller] link" not in head:  # its Zenoh peer is
            line = ctl.stdout.readline()  # up before PX4, whose zenoh-pico does not reconnect
            if not line:
                break
            head += line
        sim_args = ["px4-sim", "--keep-listening", "--quiet", "--sync-controller", *common]
        procs.append(
            subprocess.Popen(
                cli(*sim_args + (["--real-time"] if real_time else [])),
                cwd=ROOT,
                text=True,
                stdout=subprocess.DEVNULL,
            )
        )
        sampler.add("px4-sim", procs[-1].pid)
        from bridge_helpers import wait_listening

        wait_listening(4560, procs[-1])
        px4 = start_px4(workdir, procs, sampler)
        t_fly = None
        out = ""
        for line in ctl.stdout:
            out += line
            if "armed in offboard, flying" in line:
                t_fly = time.monotonic()
        ctl.wait()
        text = head + out
        m = re.search(r": (\d+) steps, ([\d.]+) s simulated in ([\d.]+) s", text)
        split = ""
        if m is not None and t_fly is not None:
            steps, wall = int(m.group(1)), float(m.group(3))
            split = split_line(sampler.between(t_fly, t_fly + wall), wall, max(steps, 1))
        return text, split
    finally:
        sampler.stop()
        stop_all(procs, px4)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="push-and-slide")
    ap.add_argument("--level", default="jerk")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--arm-at", type=float, default=40.0)
    ap.add_argument(
        "--alone-seconds", type=float, default=8.0, help="wall seconds of px4-sim + PX4 alone in lockstep"
    )
    ap.add_argument("--no-real-time", action="store_true", help="skip the paced chain")
    a = ap.parse_args()
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec
    from thex_sitl.warmup import warm_up

    warm_up()
    spec = RunSpec(task=a.task, level=a.level, duration_s=a.duration, control_rate_hz=250.0)
    t0 = time.perf_counter()
    run(spec)
    inproc = a.duration / (time.perf_counter() - t0)
    who = "real PX4 (THEX_PX4_BIN)" if os.environ.get("THEX_PX4_BIN") else "stand-in PX4"
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(
        f"{a.task}, {a.level} level, {a.duration:g} s at 250 Hz, {who}, {os.cpu_count()} CPUs, "
        f"load average {load}"
    )
    print(f"  in-process loop          {inproc:7.1f}x real time")
    tmp = Path(tempfile.mkdtemp(prefix="px4_chain_"))
    try:
        x_alone, split_alone = alone(a.task, a.level, a.alone_seconds, tmp / "alone")
        print(f"  px4-sim + PX4 alone      {x_alone:7.1f}x real time (lockstep, no controller)")
        print(f"    {split_alone}")
        x_chain = None
        for real_time in (False, True):
            if real_time and a.no_real_time:
                continue
            text, split = chain(a.task, a.level, a.duration, a.arm_at, real_time, tmp / str(real_time))
            speed = re.search(r"simulated in [\d.]+ s \(([\d.]+)x real time\)", text)
            lat = re.search(r"latency median (\d+) µs, p99 (\d+) µs", text)
            if speed is None or lat is None:
                print(f"  chain failed:\n{text}")
                return 1
            x = float(speed.group(1))
            if not real_time:
                x_chain = x
                print(
                    f"  chain, lockstep          {x:7.1f}x real time ({x / x_alone:.2f} of "
                    f"px4-sim + PX4 alone, {x / inproc:.2f} of in-process); telemetry->command "
                    f"median {lat.group(1)} µs, p99 {lat.group(2)} µs"
                )
            else:
                print(
                    f"  chain, paced to real time{x:7.1f}x real time; telemetry->command median "
                    f"{lat.group(1)} µs, p99 {lat.group(2)} µs"
                )
            if split:
                print(f"    {split}")
        if x_chain is not None:
            r = x_chain / x_alone
            print(
                f"  against the floor (target of issue 26): chain {x_chain:.1f}x / px4-sim + PX4 "
                f"alone {x_alone:.1f}x = {r:.2f} (target >= {CHAIN_TARGET}: "
                f"{'met' if r >= CHAIN_TARGET else 'NOT met'})"
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("  at the end: load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
