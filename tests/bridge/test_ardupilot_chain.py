"""The full chain controller ⇄ ArduPilot ⇄ our plant: ``thex-sitl controller`` (its ArduPilot
autopilot, bridge/ardupilot/autopilot.py) over MAVLink/TCP to the stand-in ArduPilot
(tests/bridge/ardupilot_standin.py, what the real one and the THEX Lua script do) whose physics is
``thex-sitl ardupilot-sim`` (JSON, lockstep), the simulator's ground truth and FT on the
controller's truth link. Two runs are the same bit for bit; ArduPilot's command-loss failsafe
(BRAKE, on its clock) ends a flight whose commands stop, with the results written.

Against a real ArduPilot SITL (THEX_ARDUPILOT_BIN) see test_ardupilot_real.py."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from bridge_helpers import Procs, cli, read_metrics

from bridge.mavlink.link import free_port

HERE = Path(__file__).resolve().parent
STANDIN = HERE / "ardupilot_standin.py"
pytestmark = [pytest.mark.slow, pytest.mark.mavlink]


def _wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float = 90) -> list[str]:
    assert proc.stdout is not None
    seen = []
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        seen.append(line)
        if text in line:
            return seen
        assert time.monotonic() < deadline, f"no {text!r}: {''.join(seen)}"
    raise AssertionError(f"process ended before {text!r}: {''.join(seen)}")


def fly(
    procs: Procs,
    out: Path,
    *,
    task: str = "unconstrained",
    duration: float = 1.0,
    arm_at: float = 6.0,
    extra: tuple[str, ...] = (),
    standin: tuple[str, ...] = (),
) -> tuple[int, str, dict[str, Any]]:
    sim_port, link_port = free_port(), free_port(socket.SOCK_STREAM)
    truth_port = free_port()
    out.mkdir(parents=True, exist_ok=True)
    common = ("--task", task, "--level", "jerk", "--seed", "0", "--duration", str(duration))
    sim = procs.start(
        cli(
            "ardupilot-sim",
            "--task",
            task,
            "--port",
            str(sim_port),
            "--ft",
            "none",
            "--ft-link",
            f"udpout:127.0.0.1:{truth_port}",
            "--idle-timeout",
            "2",
            "--out",
            str(out / "sim"),
        )
    )
    _wait_line(sim, "listening on udp")
    ap = procs.start(
        [
            sys.executable,
            str(STANDIN),
            "--sim-port",
            str(sim_port),
            "--link",
            f"tcpin:127.0.0.1:{link_port}",
            "--ekf-ready",
            "3",
            *standin,
        ]
    )
    _wait_line(ap, "waiting for a MAVLink client")
    ctl = procs.start(
        cli(
            "controller",
            "--connect",
            f"tcp:127.0.0.1:{link_port}",
            "--truth-link",
            f"udpin:127.0.0.1:{truth_port}",
            "--arm-at",
            str(arm_at),
            "--out",
            str(out),
            "--no-plots",
            "--events",
            str(out / "events.jsonl"),
            *common,
            *extra,
        )
    )
    try:
        text, _ = ctl.communicate(timeout=300)
    finally:
        procs.kill_all()
    (out / "controller.txt").write_text(text)
    metrics = read_metrics(out) if (out / "metrics.json").exists() else {}
    return ctl.returncode, text, metrics


def _log_without_timing(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("qp_")]
    return [[r[i] for i in keep] for r in rows]


def _physics(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if not k.startswith("qp_time")}


def test_the_chain_through_ardupilot_flies_and_repeats_bit_for_bit(procs: Procs, tmp_path: Path) -> None:
    runs = []
    for i in range(2):
        code, text, m = fly(procs, tmp_path / f"run{i}")
        assert code == 0, text
        runs.append((text, m))
    text, m = runs[0]
    # QUADROTOR: ArduCopter's type until the 6DoF frame script has added its six motors
    assert "autopilot 1/1: type 2, autopilot 3" in text, text
    # the control rate followed ArduPilot's steady stream: whole ms and whole 400 Hz loops (5 ms;
    # the task's 1 ms would be DENIED, "too fast")
    assert "asked every 5 ms (200 Hz" in text, text
    assert "telemetry at 200 Hz" in text, text
    assert "armed in THEX Offboard (mode 30), flying" in text, text
    assert "simulator's SIM_GROUND_TRUTH on" in text, text  # the truth link carries the truth
    assert m["steps"] == 200, m  # 1 s at 200 Hz: every sample answered, none lost
    assert m["rms_x"] < 0.05, m
    assert "after the stop: autopilot ARMED, BRAKE" in text, text
    # the same seed gives the same flight: every metric and every logged value to the last bit
    # (the QP's wall-clock solve times aside)
    assert _physics(runs[0][1]) == _physics(runs[1][1])
    logs = [_log_without_timing(tmp_path / f"run{i}" / "log.csv") for i in range(2)]
    assert logs[0] == logs[1]


def test_ardupilots_failsafe_ends_the_flight_with_the_results_written(procs: Procs, tmp_path: Path) -> None:
    """The controller stops answering (SIGSTOP) in flight: the stand-in's script switches to
    BRAKE after THEX_LOSS_MS of ArduPilot's clock without a command; when the controller runs
    again it sees ArduPilot left mode 30, stops, writes its results and exits 3."""
    import os
    import signal

    sim_port, link_port, truth_port = free_port(), free_port(socket.SOCK_STREAM), free_port()
    out = tmp_path
    common = ("--task", "unconstrained", "--level", "jerk", "--seed", "0", "--duration", "20")
    sim = procs.start(
        cli(
            "ardupilot-sim",
            "--task",
            "unconstrained",
            "--port",
            str(sim_port),
            "--ft",
            "none",
            "--ft-link",
            f"udpout:127.0.0.1:{truth_port}",
            "--idle-timeout",
            "5",
        )
    )
    _wait_line(sim, "listening on udp")
    ap = procs.start(
        [
            sys.executable,
            str(STANDIN),
            "--sim-port",
            str(sim_port),
            "--link",
            f"tcpin:127.0.0.1:{link_port}",
            "--ekf-ready",
            "3",
        ]
    )
    _wait_line(ap, "waiting for a MAVLink client")
    ctl = procs.start(
        cli(
            "controller",
            "--connect",
            f"tcp:127.0.0.1:{link_port}",
            "--truth-link",
            f"udpin:127.0.0.1:{truth_port}",
            "--arm-at",
            "4",
            "--out",
            str(out),
            "--no-plots",
            *common,
        )
    )
    try:
        before = _wait_line(ctl, "armed in THEX Offboard (mode 30), flying", timeout_s=120)
        time.sleep(0.5)
        os.kill(ctl.pid, signal.SIGSTOP)
        time.sleep(3.0)  # the stand-in waits 1 s (wall) for us, then flies on alone: the loss
        os.kill(ctl.pid, signal.SIGCONT)
        rest, _ = ctl.communicate(timeout=120)
    finally:
        procs.kill_all()
    text = "".join(before) + rest
    assert ctl.returncode == 3, text
    assert "autopilot left THEX Offboard (mode 17, BRAKE)" in text, text
    assert "thex: commands lost" in text, text
    assert "flight ended early at step" in text, text
    m = read_metrics(out)
    assert 0 < m["steps"] < 20 * 200, m  # the rows flown before the failsafe, written
    assert "after the stop: autopilot ARMED, BRAKE" in text, text


@pytest.mark.ardupilot
@pytest.mark.skipif(
    not os.environ.get("THEX_ARDUPILOT_BIN"),
    reason="needs a real ArduPilot SITL: set THEX_ARDUPILOT_BIN to its arducopter binary (docs/ardupilot.md)",
)
@pytest.mark.parametrize("task", ["push-and-slide", "constrained", "unconstrained"])
@pytest.mark.parametrize("level", ["jerk", "acc"])
def test_the_chain_through_a_real_ardupilot(procs: Procs, tmp_path: Path, task: str, level: str) -> None:
    """controller ⇄ real ArduCopter (thex.parm, the THEX scripts) ⇄ ardupilot-sim: the
    controller arms ArduPilot in mode 30 once its pre-arm checks pass and flies the task on
    ArduPilot's clock (ArduPilot's ports are fixed: run in a private network namespace).
    --arm-at 50: its LOCAL_POSITION_NED, and so the controller's first sample, came at 40 s.
    Every task at both levels; the issue's bar (RMS x, ψ and wrench within 2× of the
    in-process run at the same rate) on push-and-slide at the jerk level, the steady true
    force within 2 % of the reference on the contact tasks."""
    from real_ardupilot import ArduPilotInstance

    truth_port = free_port()
    sim = procs.start(
        cli(
            "ardupilot-sim",
            "--task",
            task,
            "--ft",
            "none",
            "--ft-link",
            f"udpout:127.0.0.1:{truth_port}",
            "--idle-timeout",
            "5",
            "--out",
            str(tmp_path / "sim"),
        )
    )
    _wait_line(sim, "listening on udp")
    ap = ArduPilotInstance(tmp_path / "ardupilot", speedup=1.0)
    try:
        ctl = procs.start(
            cli(
                "controller",
                "--connect",
                "tcp:127.0.0.1:5760",
                "--truth-link",
                f"udpin:127.0.0.1:{truth_port}",
                "--arm-at",
                "50",
                "--heartbeat-timeout",
                "60",
                "--task",
                task,
                "--level",
                level,
                "--duration",
                "10",
                "--out",
                str(tmp_path),
                "--no-plots",
            )
        )
        text, _ = ctl.communicate(timeout=600)
    finally:
        ap.stop()
        procs.kill_all()
    (tmp_path / "controller.txt").write_text(text)
    assert ctl.returncode == 0, text + ap.log_text()[-3000:]
    assert "armed in THEX Offboard (mode 30), flying" in text, text
    m = read_metrics(tmp_path)
    hz = re.search(r"telemetry at (\d+) Hz", text)
    rate_hz = int(hz.group(1)) if hz else 1000  # push-and-slide's own rate when not followed
    assert m["steps"] >= 0.95 * 10 * rate_hz, m
    print(text)
    # the bar: RMS x, psi and wrench within 2x of the in-process run at the same rate
    ref_out = tmp_path / "in_process"
    subprocess.run(
        cli(
            "simulate",
            "--task",
            task,
            "--level",
            level,
            "--seed",
            "0",
            "--rate",
            str(rate_hz),
            "--duration",
            "10",
            "--no-plots",
            "--out",
            str(ref_out),
        ),
        check=True,
        capture_output=True,
        timeout=300,
    )
    ref = read_metrics(ref_out)
    keys = ("rms_x", "rms_y", "rms_z", "rms_psi") + (("rms_wrench",) if task != "unconstrained" else ())
    ratios = {k: m[k] / ref[k] for k in keys}
    print(f"{task} {level}: chain / in-process at {rate_hz} Hz: {ratios}; metrics {m}")
    if task == "push-and-slide" and level == "jerk":
        assert all(ratios[k] <= 2.0 for k in ("rms_x", "rms_psi", "rms_wrench")), (ratios, m, ref)
    if task != "unconstrained":  # pushing with the chosen force, on the simulator's truth
        assert abs(m["force_bias_steady_N"]) <= 0.02 * 2.5, (m, ref)  # both push 2.5 N
