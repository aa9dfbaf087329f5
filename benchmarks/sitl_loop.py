"""SITL loop benchmark: plant and controller as two processes over MAVLink on UDP loopback.

Prints, with the machine's load average at the start and the end:
- lockstep at 500 Hz and 1 kHz control: the SITL's multiple of real time (simulated seconds /
  wall seconds of the controller's flight loop), the in-process loop's (``thex_sitl.sim.runner.run``
  in this process after ``warm_up``, measured just before and just after the SITL run, averaged)
  and their ratio; the per-period time split of each process (compute / codec / syscalls /
  waiting / other, mean µs per period, from ``bridge.mavlink.perf`` counters). Flown with both processes
  on one CPU (``--cpu``, as ``demo`` runs them) and, at 1 kHz, once more where the scheduler puts
  them (unpinned);
- the two-process floor: the same two halves (``SimSide``, ``ControllerSide``) in two processes
  exchanging raw float64 arrays, one datagram each way per period, no MAVLink, no bookkeeping —
  what any codec could reach on this machine — on one CPU and on two;
- real time at 500 Hz and 1 kHz over ``--seconds`` (default 60): telemetry-received →
  setpoint-sent latency in the controller (median, p99, max), controller periods per second,
  setpoints lost on the way (sent by the controller − received by the plant) and telemetry
  frames lost (sequence gaps).

- at the end, each ratio against its floor and the target of issue 26: SITL lockstep / two-process
  floor (the floor flown right after its SITL run, on the same CPUs) ≥ 0.8 at 500 Hz and 1 kHz;
  real time at 1 kHz p99 ≤ 0.5 ms with nothing lost. Targets are printed, never asserted.

Usage: ``python benchmarks/sitl_loop.py [--seconds 60] [--lockstep-seconds 10] [--task T]
[--cpu N|auto|none] [--no-unpinned]``; real time is flown as ``--cpu`` says and, at 1 kHz, once unpinned.
The 500 Hz runs use a copy of the task file with ``control_rate_hz = 500``. Figures are noisy
under load: compare the ratios of one run, taken minutes apart at most.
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge.cpu import allowed, resolve  # noqa: E402
from bridge.mavlink.link import free_port  # noqa: E402
from sitl_models import data_path  # noqa: E402
from thex_sitl.sim.runner import run  # noqa: E402
from thex_sitl.sim.spec import RunSpec  # noqa: E402
from thex_sitl.sim.task import TASK_FILES  # noqa: E402
from thex_sitl.warmup import warm_up  # noqa: E402


def task_at_rate(task: str, rate_hz: float, tmp: Path) -> str:
    src = Path(data_path("tasks", TASK_FILES[task])).read_text()
    text, n = re.subn(r"(?m)^control_rate_hz\s*=\s*[\d.]+", f"control_rate_hz = {rate_hz}", src)
    assert n == 1, "control_rate_hz not found in the task file"
    out = tmp / f"{task}_{int(rate_hz)}hz.toml"
    out.write_text(text)
    return str(out)


def fly(task: str, clock: str, seconds: float, cpu: int | None) -> tuple[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(ROOT), env.get("PYTHONPATH", "")] if p)
    p1, p2 = free_port(), free_port()
    cmd = [sys.executable, "-m", "thex_sitl.cli"]
    common = ["--task", task, "--duration", str(seconds), "--cpu", "none" if cpu is None else str(cpu)]
    plant = subprocess.Popen(
        [
            *cmd,
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--clock",
            clock,
            "--exit-after-flight",
            *common,
        ],
        env=env,
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        ctrl = subprocess.run(
            [*cmd, "controller", "--connect", f"udp:127.0.0.1:{p2}", "--no-plots", *common],
            env=env,
            cwd=ROOT,
            text=True,
            capture_output=True,
            timeout=seconds * 20 + 120,
        )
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


SPLIT = r"per-period split \(µs, mean of \d+\): (.*); total ([\d.]+)"


def in_process_x(task: str, seconds: float) -> float:
    t0 = time.perf_counter()
    run(RunSpec(task=task, duration_s=seconds))
    return seconds / (time.perf_counter() - t0)


def lockstep(label: str, task: str, seconds: float, cpu: int | None) -> tuple[float, float]:
    x_before = in_process_x(task, seconds)
    out, pout = fly(task, "lockstep", seconds, cpu)
    x_after = in_process_x(task, seconds)
    x = _num(r"\(([\d.]+)x real time\)", out)
    x_in = 0.5 * (x_before + x_after)
    lat50 = _num(r"latency median (\d+) µs", out)
    where = "one CPU" if cpu is not None else "unpinned"
    print(
        f"  lockstep {label:>6}, {where:>8}: SITL {x:5.1f}x real time, in-process loop {x_in:5.1f}x "
        f"({x_before:.1f}x before, {x_after:.1f}x after): ratio {x / x_in:.2f} "
        f"(telemetry→setpoint median {lat50:.0f} µs)"
    )
    for who, text in (("controller", out), ("plant", pout)):
        m = re.search(SPLIT, text)
        if m is not None:
            print(f"    {who:>10} per period (µs): {m.group(1)}; total {m.group(2)}")
    return x_in, x


def floor_x(task: str, seconds: float, cpus: tuple[int, int]) -> float:
    """The two-process floor's multiple of real time: ``SimSide`` in a forked child and
    ``ControllerSide`` here, pinned to ``cpus`` (child, parent), one UDP datagram of raw float64
    each way per period — the measurement vector up, the speeds down — and nothing else."""
    import dataclasses
    import gc
    import socket

    import numpy as np

    from thex_sitl.sim.builders import load_inputs
    from thex_sitl.sim.sides import ControllerSide, SimSide

    spec = RunSpec(task=task, duration_s=seconds)
    params, tk = load_inputs(spec, None, None)
    up, down = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    up.bind(("127.0.0.1", 0))
    down.bind(("127.0.0.1", 0))
    sim = SimSide(spec, params, tk)
    ctl = ControllerSide(spec, params, tk)
    fields = ("p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s", "ft_S")
    cuts = np.cumsum([0] + [np.size(getattr(sim.meas, f)) for f in fields])
    mask = os.sched_getaffinity(0)
    pid = os.fork()
    if pid == 0:  # the plant half
        try:
            os.sched_setaffinity(0, {cpus[0]})
            gc.freeze()
            for _ in range(ctl.n):
                data = down.recv(4096)
                m = sim.step(np.frombuffer(data, dtype=np.float64).copy())
                up.sendto(np.concatenate([getattr(m, f) for f in fields]).tobytes(), up.getsockname())
        finally:
            os._exit(0)
    os.sched_setaffinity(0, {cpus[1]})
    meas = sim.meas
    ctl.reset(meas)
    gc.freeze()
    t0 = time.perf_counter()
    for k in range(ctl.n):
        cmd = ctl.step(k, meas, None)
        down.sendto(cmd.omega_rad_s.tobytes(), down.getsockname())
        v = np.frombuffer(up.recv(4096), dtype=np.float64)
        meas = dataclasses.replace(
            meas,
            t_s=meas.t_s + sim.dt_s,
            **{f: v[cuts[i] : cuts[i + 1]].copy() for i, f in enumerate(fields)},
        )
    wall = time.perf_counter() - t0
    os.waitpid(pid, 0)
    gc.unfreeze()
    os.sched_setaffinity(0, mask)
    up.close()
    down.close()
    return seconds / wall


def realtime(label: str, task: str, seconds: float, cpu: int | None) -> tuple[float, int]:
    out, pout = fly(task, "realtime", seconds, cpu)
    sent = int(_num(r"(\d+) setpoints sent", out))
    recv = int(_num(r"stopped after \d+ steps, (\d+) setpoints", pout))
    wall = _num(r"simulated in ([\d.]+) s", out)
    ctrl_steps = int(_num(r": (\d+) steps,", out))
    med = _num(r"latency median (\d+) µs", out)
    p99 = _num(r"p99 (\d+) µs", out)
    mx = _num(r"max (\d+) µs", out)
    rx_lost = int(_num(r"rx lost (\d+)", out))
    where = "one CPU" if cpu is not None else "unpinned"
    print(
        f"  real time {label:>6}, {where}, {seconds:.0f} s: telemetry→setpoint median {med:.0f} µs, "
        f"p99 {p99:.0f} µs, max {mx:.0f} µs; {ctrl_steps / wall:.1f} controller periods/s; "
        f"setpoints sent {sent}, received {recv}, lost {sent - recv}; telemetry frames lost "
        f"{rx_lost}"
    )
    m = re.search(SPLIT, out)
    if m is not None:
        print(f"    controller per period (µs): {m.group(1)}; total {m.group(2)}")
    return p99, (sent - recv) + rx_lost


def codec_per_period(n: int = 2000) -> tuple[float, float, float]:
    """µs of codec work per 1 kHz period, in this process (best of 5 batches of ``n``): the plant
    builds and frames its telemetry datagram (truth + control streams, 7 frames), the controller
    parses it into its telemetry and a Measurement, and the setpoint goes back; pymavlink's
    messages, the Python hot path (values tuples, ``struct``, one object per frame) and the
    compiled one (bridge/mavlink/fastcodec.py: one call frames the datagram, one scans it, one folds
    each frame into the telemetry arrays)."""
    from bridge.loop import SimSide, truth_of
    from bridge.mavlink import codec as C
    from bridge.mavlink import dialect, hotpath
    from bridge.mavlink.batch import telemetry_batch

    d = dialect.load()
    sim = SimSide(RunSpec(task="push-and-slide", duration_s=1.0))
    lays = C.hot_layouts(d)
    tx, rx = d.MAVLink(None, 1, 1), d.MAVLink(None, 1, 1)
    enc, dec = hotpath.Encoder(tx), hotpath.Decoder(lays.values())
    omega = sim.meas.omega_rad_s
    names = ("SIM_GROUND_TRUTH", *C.CONTROL_STREAMS)

    def period_pymavlink() -> None:
        tr = sim.truth()
        msgs = [
            C.truth_message(
                d,
                1000,
                tr.p_W,
                tr.v_W,
                tr.q_WB,
                sim.plant.state.w_B,
                tr.omega_rad_s,
                tr.wrench_C,
                tr.in_contact,
            )
        ]
        tel_msgs = C.telemetry_messages(d, sim.meas, 1000, C.CONTROL_STREAMS)
        for name in C.CONTROL_STREAMS:
            m = tel_msgs[name]
            msgs += m if isinstance(m, list) else [m]
        tel = C.Telemetry()
        for m in rx.parse_buffer(b"".join(m.pack(tx) for m in msgs)):
            tel.update(m)
        tel.measurement()
        truth_of(tel)
        sp = C.setpoint_message(d, None, omega, 1, 1000)
        C.omega_from_setpoint(rx.parse_buffer(sp.pack(tx))[0])

    def period_python() -> None:  # the hot path before the compiled codec
        tr = sim.truth()
        items = [
            C.truth_values(
                1000, tr.p_W, tr.v_W, tr.q_WB, sim.plant.state.w_B, tr.omega_rad_s, tr.wrench_C, tr.in_contact
            ),
            *C.telemetry_values(sim.meas, 1000, C.CONTROL_STREAMS),
        ]
        data = b"".join(enc.frame_payload(lays[k], lays[k].struct.pack(*v)) for k, v in items)
        tel = C.Telemetry()
        for f in dec.take_all(data)[0]:
            tel.update_values(f.get_type(), f._values)
        tel.measurement()
        truth_of(tel)
        name, v = C.setpoint_values(None, omega, 1, 1000)
        C.omega_from_setpoint(dec.take(enc.frame(lays[name], v))[0])

    def period_compiled() -> None:
        batch = telemetry_batch(sim.meas, 1000, names, (0.0, 0.0, 0.0), (sim.truth(), sim.plant.state.w_B))
        data, _ = enc.batch_bytes(batch)
        tel = C.Telemetry()
        for f in dec.take_all(data)[0]:
            tel.update(f)
        tel.measurement()
        truth_of(tel)
        name, v = C.setpoint_values(None, omega, 1, 1000)
        C.omega_from_setpoint(dec.take(enc.frame(lays[name], v))[0])

    def best(fn: Any) -> float:
        fn()
        out = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            out.append((time.perf_counter() - t0) / n * 1e6)
        return min(out)

    return best(period_pymavlink), best(period_python), best(period_compiled)


SITL_TARGET = 0.8  # issue 26: the SITL in lockstep at >= 0.8 of the two-process floor
RT_P99_TARGET_US = 500.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="real-time run length, s")
    ap.add_argument("--lockstep-seconds", type=float, default=10.0, help="simulated seconds per lockstep run")
    ap.add_argument("--task", default="push-and-slide", choices=sorted(TASK_FILES))
    ap.add_argument(
        "--no-unpinned", action="store_true", help="skip the unpinned lockstep and real-time runs"
    )
    ap.add_argument(
        "--cpu", default="auto", help="the CPU both SITL processes run on (bridge/cpu.py; default auto)"
    )
    a = ap.parse_args()
    warm_up()  # the in-process loop is timed without loading the kernels, as the SITL's is
    with tempfile.TemporaryDirectory() as tmp:
        t500 = task_at_rate(a.task, 500.0, Path(tmp))
        load = "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
        print(f"SITL loop benchmark, task {a.task}, UDP loopback, {os.cpu_count()} CPUs, {load}")
        pym, hot, fast = codec_per_period()
        print(
            f"  codec work per period, in-process (truth + control telemetry, setpoint): "
            f"pymavlink {pym:.1f} µs, Python hot path {hot:.1f} µs, compiled {fast:.1f} µs"
        )
        cpu = resolve(a.cpu)
        last = allowed()[-1] if cpu is None else cpu  # the floor is always flown pinned
        one, two = (last, last), (min(allowed()), last)
        ratios = []
        for label, task in (("500 Hz", t500), ("1 kHz", a.task)):
            x_in, x = lockstep(label, task, a.lockstep_seconds, cpu)
            f1 = floor_x(task, a.lockstep_seconds, one)
            f2 = floor_x(task, a.lockstep_seconds, two) if two[0] != two[1] else float("nan")
            print(
                f"    two-process floor (no MAVLink): one CPU {f1:5.1f}x real time, ratio "
                f"{f1 / x_in:.2f} of in-process; two CPUs {f2:5.1f}x, ratio {f2 / x_in:.2f}"
            )
            ratios.append((label, x, f1 if cpu is not None else f2))
        if not a.no_unpinned:
            lockstep("1 kHz", a.task, a.lockstep_seconds, None)
        rt = []
        for label, task in (("500 Hz", t500), ("1 kHz", a.task)):
            rt.append((label, *realtime(label, task, a.seconds, cpu)))
        if cpu is not None and not a.no_unpinned:
            realtime("1 kHz", a.task, a.seconds, None)
        print("  against the floors (targets of issue 26; each SITL run and its floor flown back to back):")
        for label, x, f in ratios:
            r = x / f
            print(
                f"    lockstep {label:>6}: SITL {x:5.1f}x / two-process floor {f:5.1f}x = {r:.2f} "
                f"(target >= {SITL_TARGET}: {'met' if r >= SITL_TARGET else 'NOT met'})"
            )
        for label, p99, lost in rt:
            ok = p99 <= RT_P99_TARGET_US and lost == 0
            print(
                f"    real time {label:>6}: p99 {p99:.0f} µs, {lost} lost (target p99 <= "
                f"{RT_P99_TARGET_US:.0f} µs, none lost: {'met' if ok else 'NOT met'})"
            )
    print("  at the end: load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
