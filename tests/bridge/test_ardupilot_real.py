"""Against a real ArduPilot SITL (``THEX_ARDUPILOT_BIN``, see ``real_ardupilot.py``); skipped without one.

ArduCopter flies our plant (``ardupilot-sim``) with its own controllers on the generated 6DoF frame:
it arms on the floor, takes off and holds (measured on the plant's truth); then the Lua command
path takes our setpoints (they reach the physics as PWM) and, when they stop, ArduPilot's own
failsafe takes over (measured on ArduPilot's clock). Run in a private network namespace
(ArduPilot's ports are fixed: TCP 5760, UDP 9002)::

    THEX_ARDUPILOT_BIN=<ArduPilot>/build/sitl/bin/arducopter \\
        /path/to/netns.sh .venv/bin/python -m pytest -s tests/bridge/test_ardupilot_real.py
"""

from __future__ import annotations

import json
import math
import re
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

from ardupilot_client import MODE_BRAKE, MODE_GUIDED, MODE_THEX, Client, first_text, hover_u
from real_ardupilot import ARDUPILOT_ENV, ArduPilotInstance, ardupilot_binary

from bridge.ardupilot.params import pwm_of_motor_output
from bridge.plant.truth_log import read_truth

pytestmark = [
    pytest.mark.slow,
    pytest.mark.ardupilot,
    pytest.mark.mavlink,
    pytest.mark.skipif(
        ardupilot_binary() is None,
        reason=f"needs a real ArduPilot SITL: set {ARDUPILOT_ENV} to its arducopter "
        "binary (docs/ardupilot.md)",
    ),
]

TAKEOFF_M = 1.5
HOLD_S = 20.0
OFFBOARD_S = 1.5
AFTER_LOSS_S = 10.0
SPEEDUP = 4.0


def _tilt_deg(q: np.ndarray) -> np.ndarray:
    """Angle between body z and world z of q_WB rows (w, x, y, z)."""
    x, y = q[:, 1], q[:, 2]
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))


def test_ardupilot_takes_off_holds_and_takes_our_setpoints(tmp_path: Path) -> None:
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "ardupilot-sim",
            "--task",
            "unconstrained",
            "--spawn",
            "ground",
            "--ft",
            "none",
            "--out",
            str(tmp_path),
            "--idle-timeout",
            "3",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert sim.stdout is not None
    for line in sim.stdout:
        if "listening on udp" in line:
            break
    ap = ArduPilotInstance(tmp_path / "ardupilot", speedup=SPEEDUP)
    c: Client | None = None
    report: dict[str, object] = {}
    try:
        c = Client("tcp:127.0.0.1:5760", timeout_s=60)
        hb = c.wait_heartbeat(60)
        report["heartbeat"] = {
            "type": hb.type,
            "autopilot": hb.autopilot,
            "base_mode": hb.base_mode,
            "custom_mode": hb.custom_mode,
        }
        assert hb.autopilot == 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
        for msgid, iv in ((30, 100_000), (32, 100_000), (2, 1_000_000)):
            assert c.set_interval(msgid, iv) == 0
        # Disarmed, ArduPilot takes any mode (GUIDED without a position estimate too: arming is
        # what waits for the EKF); just after its boot it acknowledges one and drops back to
        # its initial mode (STABILIZE), where a take-off is refused (FAILED): asked for until
        # its HEARTBEATs keep it
        c.wait_initialised(120)
        report["guided_asked"] = c.enter_mode(MODE_GUIDED)
        report["guided_at_ms"] = c.seen.t_ms
        assert c.arm(180), c.seen.texts[-10:]
        assert c.in_mode(MODE_GUIDED), c.seen.heartbeat
        report["armed_at_ms"] = c.seen.t_ms
        assert c.command(22, 0, 0, 0, 0, 0, 0, TAKEOFF_M) == 0  # NAV_TAKEOFF
        t_takeoff_ms = c.seen.t_ms
        assert c.until_sim(t_takeoff_ms + int((8 + HOLD_S) * 1000), 600), c.seen.texts[-10:]
        t_hold_end_ms = c.seen.t_ms

        # the Lua command path: mode 30, our hover outputs for every IMU sample
        assert c.set_interval(105, 4000) == 0
        assert c.set_mode(MODE_THEX) == 0, c.seen.texts[-10:]
        u = hover_u()
        t_first_cmd_us = last_cmd_us = None
        while True:
            m = c.recv(5.0, ("HIGHRES_IMU",))
            assert m is not None
            t_us = int(m.time_usec)
            t_first_cmd_us = t_first_cmd_us or t_us
            if t_us - t_first_cmd_us >= OFFBOARD_S * 1e6:
                break
            c.actuators(t_us, u)
            last_cmd_us = t_us
        assert last_cmd_us is not None
        deadline = time.monotonic() + 60
        while first_text(c.seen, "thex: commands lost") is None:
            assert time.monotonic() < deadline, c.seen.texts[-10:]
            c.recv(1.0, ())
        assert c.until_sim(int(last_cmd_us / 1000 + AFTER_LOSS_S * 1000), 300)
        seen = c.seen
    finally:
        if c is not None:
            c.close()
        ap.stop()
        out, _ = sim.communicate(timeout=60)
    assert sim.returncode == 0, out

    # ---- take-off and hold, on the plant's truth
    tr = read_truth(tmp_path / "truth.csv")
    t, z = tr["t_s"], tr["p_W_z_m"]
    xy = np.stack([tr["p_W_x_m"], tr["p_W_y_m"]], axis=1)
    q = np.stack([tr[f"q_WB_{c_}"] for c_ in "wxyz"], axis=1)
    z0 = float(z[0])
    hold = (t > t_takeoff_ms * 1e-3 + 8) & (t < t_hold_end_ms * 1e-3)
    assert hold.sum() > 1000
    height = z[hold] - z0
    report["hold"] = {
        "window_s": [float(t[hold][0]), float(t[hold][-1])],
        "height_mean_m": float(height.mean()),
        "height_rms_dev_m": float(height.std()),
        "xy_rms_dev_m": float(np.sqrt(((xy[hold] - xy[hold].mean(0)) ** 2).sum(1).mean())),
        "xy_from_start_m": float(np.linalg.norm(xy[hold].mean(0) - xy[0])),
        "tilt_rms_deg": float(np.sqrt((_tilt_deg(q[hold]) ** 2).mean())),
        "tilt_max_deg": float(_tilt_deg(q[hold]).max()),
        "lowest_z_m": float(z.min()),
    }
    h = report["hold"]
    assert isinstance(h, dict)
    assert abs(h["height_mean_m"] - TAKEOFF_M) < 0.3
    assert h["height_rms_dev_m"] < 0.1 and h["xy_rms_dev_m"] < 0.3 and h["tilt_max_deg"] < 10

    # ---- our setpoints reached the physics as PWM
    sv = read_truth(tmp_path / "servo.csv")
    want = pwm_of_motor_output(u)
    ours = np.all(np.stack([sv[f"pwm_{i}_us"] for i in range(6)], axis=1) == want, axis=1)
    window = (sv["t_s"] > t_first_cmd_us * 1e-6 + 0.05) & (sv["t_s"] < last_cmd_us * 1e-6)
    report["offboard"] = {
        "frames": int(window.sum()),
        "frames_with_our_pwm": int(ours[window].sum()),
        "first_frame_with_our_pwm_s": float(sv["t_s"][ours][0]),
        "first_command_s": t_first_cmd_us * 1e-6,
    }
    assert ours[window].mean() > 0.95

    # ---- the failsafe, on ArduPilot's clock
    lost = first_text(seen, "thex: commands lost")
    assert lost is not None
    t_lost_ms = int(re.search(r"at (\d+) ms", lost[1]).group(1))  # type: ignore[union-attr]
    after = sv["t_s"] > t_lost_ms * 1e-3
    t_not_ours = float(sv["t_s"][after & ~ours][0])  # the overrides lapsed: ArduPilot's outputs
    report["failsafe"] = {
        "last_command_ms": last_cmd_us / 1000,
        "switch_ms": t_lost_ms,
        "delay_ms": t_lost_ms - last_cmd_us / 1000,
        "pwm_not_ours_from_s": t_not_ours,
        "modes": [m for _, m in seen.modes],
        "mode_changes_ms": seen.modes,
    }
    assert MODE_BRAKE in [m for _, m in seen.modes]
    assert 500 < t_lost_ms - last_cmd_us / 1000 <= 1000  # ArduPilot's timeout + 0.5 s
    late = t > t_lost_ms * 1e-3 + 1.0
    report["after_loss"] = {
        "height_drop_m": float(z[t > t_lost_ms * 1e-3][0] - z[late].min()),
        "xy_drift_m": float(np.linalg.norm(xy[late] - xy[late][0], axis=1).max()),
    }
    print(json.dumps(report, indent=1))
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))
    a = report["after_loss"]
    assert isinstance(a, dict)
    assert a["height_drop_m"] < 0.5 and a["xy_drift_m"] < 1.0
    assert math.isfinite(float(a["xy_drift_m"]))


def test_hil_check_and_shadow_over_udp_and_a_serial_pty(procs: Any, tmp_path: Path) -> None:
    """``hil-check`` over UDP (SERIAL0 as a UDP client) and over a serial pty (SERIAL2 on a pty,
    921600 baud), then ``controller --shadow`` over UDP: all pass against a real ArduPilot.
    ArduPilot streams in whole ms of its 400 Hz loop (1 ms DENIED): both ask every 5 ms and are
    judged at 200 Hz. Read-only: ArduPilot stays disarmed in its initial mode."""
    from bridge_helpers import cli, pty_pair, read_metrics

    from bridge.mavlink.link import free_port

    udp = free_port()
    sim = procs.start(
        cli(
            "ardupilot-sim",
            "--task",
            "unconstrained",
            "--spawn",
            "ground",
            "--idle-timeout",
            "5",
            "--out",
            str(tmp_path / "sim"),
        )
    )
    assert sim.stdout is not None
    for line in sim.stdout:
        if "listening on udp" in line:
            break
    dev_ap, dev_check, stop = pty_pair()
    ap = ArduPilotInstance(
        tmp_path / "ardupilot",
        speedup=1.0,
        extra_params={"SERIAL2_PROTOCOL": 2, "SERIAL2_BAUD": 921},
        serials={0: f"udpclient:127.0.0.1:{udp}", 2: f"uart:{dev_ap}:921600"},
    )
    url = f"udp:127.0.0.1:{udp}"
    report: dict[str, Any] = {}
    try:
        # the pose stream comes once ArduPilot's EKF has a position (about 40 s after boot)
        c = Client(url, timeout_s=60)
        try:
            c.wait_heartbeat(120)
            t0 = time.monotonic()
            assert c.set_interval(32, 200_000) == 0
            assert c.recv(150, ("LOCAL_POSITION_NED",)) is not None, ap.log_text()[-2000:]
            report["position_after_s"] = time.monotonic() - t0
        finally:
            c.close()
        for name, connect, extra in (
            ("udp", url, ()),
            ("pty", f"serial:{dev_check}:921600", ("--rate", "1000")),
        ):
            chk = procs.start(
                cli("hil-check", "--connect", connect, "--ft", "zenoh", "--task", "unconstrained", *extra)
            )
            out, _ = chk.communicate(timeout=300)
            print(out)
            report[name] = (chk.returncode, out)
        sh = procs.start(
            cli(
                "controller",
                "--connect",
                url,
                "--shadow",
                "--ft",
                "zenoh",
                "--task",
                "unconstrained",
                "--duration",
                "3",
                "--out",
                str(tmp_path / "shadow"),
                "--no-plots",
            )
        )
        text, _ = sh.communicate(timeout=300)
        print(text)
    finally:
        ap.stop()
        stop.set()
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))
    # every hil-check row is judged (all of them, then the shadow run) before one fails the test
    for name in ("udp", "pty"):
        code, out = report[name]
        assert "ARDUPILOTMEGA" in out and "rate ODOMETRY" not in out, out
        for n in ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
            row = re.search(rf"^rate {n}\s+PASS\s+requested 200 Hz \(every 5 ms.*\(ack 0\)", out, re.M)
            assert row is not None, out
        for check in ("latency", "packet loss", "FT stream", "signing", "identity", "heartbeat"):
            assert re.search(rf"^{check}\s+PASS", out, re.M), out
    assert sh.returncode == 0, text
    assert "telemetry at 200 Hz" in text, text
    assert read_metrics(tmp_path / "shadow")["steps"] >= 0.95 * 3 * 200, text
    for name in ("udp", "pty"):
        code, out = report[name]
        assert re.search(r"^shadow run\s+PASS.*vehicle: ArduPilot's frame", out, re.M), out
        assert code == 0, out
