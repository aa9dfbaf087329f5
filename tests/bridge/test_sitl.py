"""Real processes on loopback: plant + controller over UDP (lockstep equivalence with the
in-process run), TCP, a pty pair, Zenoh FT; the demo command."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from bridge_helpers import Procs, assert_same_flight, cli, pty_pair, read_metrics

from bridge.loop import run_wire
from bridge.mavlink.link import free_port
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec

TIMING = ("qp_time_median_us", "qp_time_p99_us")
# Wire is float32: positions ~1 m carry ~6e-8 m of rounding; we allow 1e-3 relative + 2e-6 abs.
RTOL, ATOL = 1e-3, 2e-6


def _fly(
    procs: Procs,
    tmp: Path,
    plant_link: str,
    connect: str,
    extra: list[str],
    plant_extra: list[str] | None = None,
) -> dict[str, float]:
    plant = procs.start(
        cli("plant", "--link", plant_link, "--exit-after-flight", "--quiet", *extra, *(plant_extra or []))
    )
    ctrl = procs.start(
        cli("controller", "--connect", connect, "--out", str(tmp), "--no-plots", "--quiet", *extra)
    )
    out, _ = ctrl.communicate(timeout=120)
    assert ctrl.returncode == 0, out
    assert "RMS_x" in out
    plant.wait(timeout=10)
    assert plant.returncode == 0
    return read_metrics(tmp)


@pytest.mark.slow
# pinned to one CPU (bridge/cpu.py) or left to the scheduler: the flight is the same
@pytest.mark.mavlink
@pytest.mark.parametrize(("level", "cpu"), [("acc", "none"), ("jerk", "auto")])
def test_lockstep_sitl_equals_in_process(procs: Procs, tmp_path: Path, level: str, cpu: str) -> None:
    dur = "4.5"  # approach + touch: the contact switch is inside the window
    spec = RunSpec(task="push-and-slide", level=level, duration_s=float(dur), seed=3)
    ref = run(spec).metrics.to_dict()
    wire = run_wire(spec, codec=True).metrics.to_dict()
    p1, p2 = free_port(), free_port()
    sitl = _fly(
        procs,
        tmp_path,
        f"udp:127.0.0.1:{p1}:{p2}",
        f"udp:127.0.0.1:{p2}",
        ["--task", "push-and-slide", "--level", level, "--duration", dur, "--seed", "3", "--cpu", cpu],
    )
    # SITL == the float32-codec loop in one process (reference time k·dt vs µs stamps differ by
    # an ulp), i.e. the two processes add nothing but the float32 wire
    assert_same_flight(sitl, wire)
    for k, v in ref.items():
        if k in TIMING:
            continue
        if v is None or isinstance(v, (int, str)):
            assert sitl[k] == v, k
        else:
            assert sitl[k] == pytest.approx(v, rel=RTOL, abs=ATOL), k
    assert ref["contact_events"] >= 1


@pytest.mark.mavlink
@pytest.mark.slow
def test_a_controller_config_file_reaches_the_sitl_flight(procs: Procs, tmp_path: Path) -> None:
    """``--config`` on plant and controller flies the overridden controller (it used to be
    accepted and ignored): the SITL run equals the in-process run with the same overrides and
    differs from the default one."""
    cfg = tmp_path / "gains.toml"
    cfg.write_text('[controller]\nholonomic = "equality"\nacc_kp = [49.0, 49.0, 49.0]\n')
    dur = "3.0"
    spec = RunSpec(
        task="constrained",
        level="acc",
        duration_s=float(dur),
        seed=1,
        controller={"holonomic": "equality", "acc_kp": [49.0, 49.0, 49.0]},
    )
    wire = run_wire(spec, codec=True).metrics.to_dict()
    default = run_wire(
        RunSpec(task="constrained", level="acc", duration_s=float(dur), seed=1), codec=True
    ).metrics.to_dict()
    p1, p2 = free_port(), free_port()
    sitl = _fly(
        procs,
        tmp_path / "out",
        f"udp:127.0.0.1:{p1}:{p2}",
        f"udp:127.0.0.1:{p2}",
        ["--task", "constrained", "--level", "acc", "--duration", dur, "--seed", "1", "--config", str(cfg)],
    )
    assert_same_flight(sitl, wire)
    assert sitl["rms_x"] != pytest.approx(default["rms_x"], rel=1e-3)


@pytest.mark.mavlink
def test_wire_loop_without_codec_is_run_bit_for_bit() -> None:
    spec = RunSpec(task="push-and-slide", level="jerk", duration_s=0.5, noise="imu", seed=5)
    a, b = run(spec), run_wire(spec, codec=False)
    for k, v in a.metrics.to_dict().items():
        if k not in TIMING:
            assert b.metrics.to_dict()[k] == v, k


@pytest.mark.mavlink
@pytest.mark.slow
def test_tcp_transport(procs: Procs, tmp_path: Path) -> None:
    port = free_port(1)
    m = _fly(
        procs,
        tmp_path,
        f"tcpin:127.0.0.1:{port}",
        f"tcp:127.0.0.1:{port}",
        ["--task", "unconstrained", "--duration", "0.5"],
    )
    assert m["steps"] == 500 and m["rms_x"] < 0.05


@pytest.mark.mavlink
@pytest.mark.slow
def test_serial_pty_transport(procs: Procs, tmp_path: Path) -> None:
    dev_plant, dev_ctrl, stop = pty_pair()
    try:
        m = _fly(
            procs,
            tmp_path,
            f"serial:{dev_plant}:921600",
            f"serial:{dev_ctrl}:921600",
            ["--task", "unconstrained", "--duration", "0.3"],
        )
    finally:
        stop.set()
    assert m["steps"] == 300 and m["rms_x"] < 0.05


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_ft_over_zenoh(procs: Procs, tmp_path: Path) -> None:
    zport = str(free_port(1))
    os.environ["THEX_ZENOH_PORT"] = zport
    try:
        p1, p2 = free_port(), free_port()
        args = ["--task", "push-and-slide", "--duration", "4.5", "--ft", "zenoh"]
        m = _fly(procs, tmp_path, f"udp:127.0.0.1:{p1}:{p2}", f"udp:127.0.0.1:{p2}", args)
    finally:
        del os.environ["THEX_ZENOH_PORT"]
    ref = run(RunSpec(task="push-and-slide", duration_s=4.5)).metrics
    # FT only over Zenoh: the contact is detected and the force tracked (the make/break count
    # of a chattering contact is sensitive to float32 rounding, so only its existence is checked)
    assert m["contact_events"] >= 1 and ref.contact_events >= 1
    assert m["rms_wrench"] == pytest.approx(ref.rms_wrench, rel=0.2)
    assert m["rms_x"] == pytest.approx(ref.rms_x, rel=0.2, abs=1e-4)


@pytest.mark.mavlink
@pytest.mark.slow
def test_lockstep_paced_to_real_time_is_the_same_flight_no_faster(procs: Procs, tmp_path: Path) -> None:
    """``plant --real-time``: each period's telemetry waits for its wall time, so 1.5 s of
    flight take at least 1.5 s, and the flight is the unpaced lockstep one."""
    dur = "1.5"
    spec = RunSpec(task="unconstrained", level="jerk", duration_s=float(dur), seed=4)
    wire = run_wire(spec, codec=True).metrics.to_dict()
    p1, p2 = free_port(), free_port()
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--exit-after-flight",
            "--quiet",
            "--real-time",
            "--task",
            "unconstrained",
            "--seed",
            "4",
        )
    )
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--out",
            str(tmp_path),
            "--no-plots",
            "--task",
            "unconstrained",
            "--level",
            "jerk",
            "--duration",
            dur,
            "--seed",
            "4",
        )
    )
    out, _ = ctrl.communicate(timeout=120)
    assert ctrl.returncode == 0, out
    plant.wait(timeout=10)
    m = re.search(r"([\d.]+) s simulated in ([\d.]+) s", out)
    assert m is not None, out
    assert float(m.group(2)) >= 1.5 - 2e-3  # the controller's clock starts a period late
    assert_same_flight(read_metrics(tmp_path), wire)


@pytest.mark.slow
def test_real_time_pacing_is_refused_with_the_real_time_clock() -> None:
    import subprocess

    from bridge_helpers import env

    r = subprocess.run(
        cli("plant", "--clock", "realtime", "--real-time"),
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--real-time paces the lockstep clock" in r.stderr
