"""ardupilot-sim ⇄ the stand-in ArduPilot ⇄ a pymavlink companion: the Lua command path, its loss
failsafe, and two runs bit for bit (what CI flies in place of the real ArduPilot)."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
pytest.importorskip(
    "pymavlink", reason="needs the mavlink extra (pip install -e '.[mavlink]'): no module pymavlink"
)

from ardupilot_client import MODE_BRAKE, MODE_THEX, Client, first_text, hover_u
from ardupilot_standin import THEX_LOSS_MS

from bridge.ardupilot.params import pwm_of_motor_output
from bridge.plant.truth_log import read_truth

HERE = Path(__file__).resolve().parent
pytestmark = [pytest.mark.slow, pytest.mark.mavlink]


def _port(kind: int) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def _wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float = 90) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        if text in line:
            return
        assert time.monotonic() < deadline, f"no {text!r}"
    raise AssertionError(f"process ended before {text!r}")


def fly(out: Path, engage_ms: int = 3500, stop_ms: int = 5000) -> dict[str, Any]:
    """Boot, stream HIGHRES_IMU/LOCAL_POSITION_NED/ATTITUDE_QUATERNION at 250 Hz, answer every
    IMU sample with hover outputs, mode 30 and arm at ``engage_ms``, stop answering at
    ``stop_ms`` (the loss), read until the failsafe."""
    sim_port, link_port = _port(socket.SOCK_DGRAM), _port(socket.SOCK_STREAM)
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "ardupilot-sim",
            "--task",
            "unconstrained",
            "--port",
            str(sim_port),
            "--ft",
            "none",
            "--out",
            str(out),
            "--idle-timeout",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    _wait_line(sim, "listening on udp")
    ap = subprocess.Popen(
        [
            sys.executable,
            str(HERE / "ardupilot_standin.py"),
            "--sim-port",
            str(sim_port),
            "--link",
            f"tcpin:127.0.0.1:{link_port}",
            "--ekf-ready",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    _wait_line(ap, "waiting for a MAVLink client")
    c = Client(f"tcp:127.0.0.1:{link_port}")
    res: dict[str, Any] = {}
    try:
        hb = c.wait_heartbeat(30)
        res["heartbeat"] = (hb.type, hb.autopilot, hb.custom_mode)
        res["intervals"] = [c.set_interval(i, 4000) for i in (105, 32, 31)]
        u = hover_u()
        stage = 0
        last_cmd_us = 0
        while True:
            m = c.recv(5.0, ("HIGHRES_IMU",))
            assert m is not None, "no HIGHRES_IMU"
            t_ms = int(m.time_usec) // 1000
            if stage == 0 and t_ms >= engage_ms:
                # mode and arming go before the sample's command: they land at this sample
                c.m.mav.command_long_send(c.target, 1, 176, 0, 1, MODE_THEX, 0, 0, 0, 0, 0)
                c.m.mav.command_long_send(c.target, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                stage = 1
            if t_ms >= stop_ms:
                break
            c.actuators(int(m.time_usec), u)
            last_cmd_us = int(m.time_usec)
        res["last_cmd_ms"] = last_cmd_us // 1000
        deadline = time.monotonic() + 30
        while first_text(c.seen, "thex: commands lost") is None or c.seen.t_ms < stop_ms + 1500:
            c.recv(1.0, ())
            assert time.monotonic() < deadline, c.seen.texts
        res["seen"] = c.seen
    finally:
        c.close()
        ap_out, _ = ap.communicate(timeout=60)
        sim_out, _ = sim.communicate(timeout=60)
    res["ap_out"], res["sim_out"] = ap_out, sim_out
    assert ap.returncode == 0 and sim.returncode == 0, (ap_out, sim_out)
    return res


def test_lua_path_takes_setpoints_and_brakes_when_they_stop(tmp_path: Path) -> None:
    r = fly(tmp_path)
    # QUADROTOR (before the frame script's motors), ARDUPILOTMEGA, STABILIZE at boot
    assert r["heartbeat"] == (2, 3, 0)
    assert r["intervals"] == [0, 0, 0]
    seen = r["seen"]
    assert [m for _, m in seen.modes] == [0, MODE_THEX, MODE_BRAKE]
    lost = first_text(seen, "thex: commands lost")
    assert lost is not None
    # on ArduPilot's clock (the script's own stamp): the switch at the first ms tick after
    # THEX_LOSS_MS without a command
    t_switch = int(re.search(r"at (\d+) ms", lost[1]).group(1))  # type: ignore[union-attr]
    assert THEX_LOSS_MS < t_switch - r["last_cmd_ms"] <= THEX_LOSS_MS + 2
    sv = read_truth(tmp_path / "servo.csv")
    want = pwm_of_motor_output(hover_u())
    t = sv["t_s"]
    flying = (t > 3.51) & (t < r["last_cmd_ms"] * 1e-3)
    for i in range(6):  # the setpoints are what ArduPilot sent to the physics
        assert np.all(sv[f"pwm_{i}_us"][flying] == want[i])
    assert np.all(sv["pwm_0_us"][t < 3.5] == 1000)  # disarmed before
    tr = read_truth(tmp_path / "truth.csv")
    assert tr["armed"][(tr["t_s"] > 3.6) & (tr["t_s"] < 5.0)].min() == 1


def test_two_runs_are_the_same_bit_for_bit(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    ra, rb = fly(a), fly(b)
    assert ra["last_cmd_ms"] == rb["last_cmd_ms"]
    t_end = ra["last_cmd_ms"] * 1e-3 + 1.0  # after it the stand-in flies alone until closed
    for name in ("truth.csv", "servo.csv"):
        ta, tb = read_truth(a / name), read_truth(b / name)
        n = int(np.searchsorted(ta["t_s"], t_end))
        assert n > 3000
        for col in ta:
            assert np.array_equal(ta[col][:n], tb[col][:n]), (name, col)
