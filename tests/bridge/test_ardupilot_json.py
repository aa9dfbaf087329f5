"""ArduPilot's JSON SITL wire (bridge.ardupilot.json_wire) and ardupilot-sim as a real process."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.ardupilot import json_wire as J
from bridge.plant.truth_log import read_truth
from thex_sitl.model.so3 import quat_to_rot, rot_to_quat, rpy_to_rot


def ardupilot_parse(json_text: str) -> dict[str, list[float]]:
    """SIM_JSON.cpp's parser, transcribed: strstr for the section, then for the key, skip
    len(key)+2 characters, sscanf "[%f, %f, %f]" (a blank in a scanf format matches any, also
    no, white space) or strtod."""
    table = [
        ("", "timestamp", 1),
        ("imu", "gyro", 3),
        ("imu", "accel_body", 3),
        ("", "position", 3),
        ("", "quaternion", 4),
        ("", "velocity", 3),
    ]
    out: dict[str, list[float]] = {}
    for section, key, n in table:
        i = json_text.find(section)
        assert i >= 0, section
        i += len(section) + 1
        j = json_text.find(key, i)
        assert j >= 0, key
        rest = json_text[j + len(key) + 2 :]
        if n == 1:
            num = ""
            for ch in rest:
                if ch not in "0123456789+-.eE":
                    break
                num += ch
            out[key] = [float(num)]
        else:
            assert rest[0] == "["
            vals = rest[1 : rest.index("]")].split(",")
            assert len(vals) == n
            out[key] = [float(v) for v in vals]
    return out


def test_servo_packets_round_trip_and_bad_ones_are_named() -> None:
    pkt = J.ServoPacket(1000, 42, tuple(range(1000, 1016)))
    data = pkt.encode()
    assert len(data) == 40 and data[:2] == (18458).to_bytes(2, "little")
    assert J.parse_servo(data) == pkt
    p32 = J.ServoPacket(400, 7, tuple(range(1100, 1132)))
    assert J.parse_servo(p32.encode()) == p32
    with pytest.raises(J.JsonWireError, match="magic 1 "):
        J.parse_servo(b"\x01\x00" + data[2:])
    with pytest.raises(J.JsonWireError, match="of 39 bytes"):
        J.parse_servo(data[:-1])
    with pytest.raises(J.JsonWireError, match="of 3 bytes"):
        J.parse_servo(b"abc")


def test_state_is_compact_json_that_ardupilots_parser_reads_exactly() -> None:
    s = J.JsonState(
        1.25,
        (0.1, -0.2, 0.3),
        (0.01, 0.02, -9.81),
        (1.5, -2.25, -1.0),
        (0.9, 0.1, -0.3, 0.2),
        (0.5, 0.0, -0.125),
    )
    data = s.encode()
    assert data.startswith(b"\n{") and data.endswith(b"}\n")
    assert b": " not in data and b", " not in data
    got = ardupilot_parse(data.decode())
    assert got["timestamp"] == [1.25]
    assert got["gyro"] == list(s.gyro_frd_rad_s) and got["accel_body"] == list(s.accel_frd_m_s2)
    assert got["position"] == list(s.position_ned_m) and got["quaternion"] == list(s.q_ned_frd)
    assert got["velocity"] == list(s.velocity_ned_m_s)
    assert J.decode_state(data) == s
    rng = np.random.default_rng(1)
    for _ in range(50):  # the fast formatting is json's, byte for byte
        v = rng.standard_normal(17) * 10.0 ** rng.integers(-12, 6, 17)
        st = J.JsonState(
            float(abs(v[0])), tuple(v[1:4]), tuple(v[4:7]), tuple(v[7:10]), tuple(v[10:14]), tuple(v[14:17])
        )  # type: ignore[arg-type]
        assert st.encode() == st.encode_json()
    with pytest.raises(J.JsonWireError, match="'position' must be a list of 3"):
        J.decode_state(
            b'\n{"timestamp":1,"imu":{"gyro":[0,0,0],"accel_body":[0,0,0]},'
            b'"position":[1,2],"quaternion":[1,0,0,0],"velocity":[0,0,0]}\n'
        )


def test_frames_round_trip_and_mean_what_ardupilot_expects() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        vals = {k: rng.standard_normal(3) for k in ("gyro_B", "accel_B", "p_W", "v_W")}
        s = J.state_of(0.5, vals["gyro_B"], vals["accel_B"], vals["p_W"], q, vals["v_W"])
        back = J.ours_of(J.decode_state(s.encode()))  # through the wire, exactly
        for k, v in vals.items():
            assert np.array_equal(back[k], v), k
        assert np.array_equal(back["q_WB"], q)
    # at rest, level, 1 m up: specific force up in FLU is (0, 0, −9.81) in FRD; NED down = −1
    s = J.state_of(0.0, np.zeros(3), [0, 0, 9.81], [0, 0, 1.0], [1, 0, 0, 0], [0, 0, 0])
    assert s.accel_frd_m_s2 == (0.0, -0.0, -9.81) and s.position_ned_m[2] == -1.0
    # nose turned 30° to the left (about z up): NED yaw −30°; nose up 10°: pitch +10°;
    # right side down: roll +
    R = rpy_to_rot(np.radians([5.0, -10.0, 30.0]))  # our roll, pitch (about y left), yaw
    z3 = np.zeros(3)
    roll, pitch, yaw = J.euler_321_of(J.state_of(0, z3, z3, z3, rot_to_quat(R), z3).q_ned_frd)
    assert math.degrees(yaw) == pytest.approx(-30.0)
    assert math.degrees(pitch) == pytest.approx(10.0)
    assert math.degrees(roll) == pytest.approx(5.0)
    assert quat_to_rot(rot_to_quat(R)) == pytest.approx(R)


# ---------------------------------------------------------------------- ardupilot-sim, a process
def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return int(port)


def _start_sim(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], int]:
    port = _free_udp_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "ardupilot-sim",
            "--task",
            "unconstrained",
            "--port",
            str(port),
            "--ft",
            "none",
            "--out",
            str(tmp_path),
            "--idle-timeout",
            "2",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 60
    assert proc.stdout is not None
    for line in proc.stdout:
        if "listening on udp" in line:
            break
        assert time.monotonic() < deadline, "ardupilot-sim did not start"
    return proc, port


def _exchange(sock: socket.socket, port: int, frame: int, pwm: list[int]) -> J.JsonState:
    sock.sendto(J.ServoPacket(1000, frame, tuple(pwm) + (0,) * (16 - len(pwm))).encode(), ("127.0.0.1", port))
    data, _ = sock.recvfrom(4096)
    return J.decode_state(data)


@pytest.mark.slow
def test_ardupilot_sim_answers_in_lockstep_on_a_stand_then_flies(tmp_path: Path) -> None:
    from bridge.ardupilot.params import motor_output_of_omega, pwm_of_motor_output
    from thex_sitl.model.params import default_vehicle
    from thex_sitl.model.wrench import hover_omega2

    proc, port = _start_sim(tmp_path)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(10)
    try:
        sock.sendto(b"not a servo packet", ("127.0.0.1", port))  # ignored, no answer
        s1 = _exchange(sock, port, 0, [1000] * 6)
        assert s1.timestamp_s == pytest.approx(0.001)
        s1b = _exchange(sock, port, 0, [1000] * 6)  # ArduPilot's resend: same state, no step
        assert s1b == s1
        for k in range(1, 200):  # disarmed on the stand: time runs, the vehicle stays
            s = _exchange(sock, port, k, [1000] * 6)
        assert s.timestamp_s == pytest.approx(0.2)
        assert s.position_ned_m == pytest.approx(s1.position_ned_m, abs=1e-12)
        assert s.position_ned_m[2] == pytest.approx(-1.0)  # the task's start, 1 m up
        p = default_vehicle()
        hover = pwm_of_motor_output(motor_output_of_omega(np.sqrt(hover_omega2(p)), p)).tolist()
        for k in range(200, 700):  # released at hover PWM: holds to the PWM step's thrust error
            s = _exchange(sock, port, k, hover)
        assert s.timestamp_s == pytest.approx(0.7)
        assert np.abs(np.asarray(s.velocity_ned_m_s)).max() < 0.05
        assert s.accel_frd_m_s2[2] == pytest.approx(-9.81, abs=0.2)
        for k in range(700, 1000):  # idle: it falls
            s = _exchange(sock, port, k, [1000] * 6)
        assert s.velocity_ned_m_s[2] > 1.0
    finally:
        sock.close()
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "ArduPilot connected: frame rate 1000 Hz, 16 channels" in out
    assert "1 not servo packets" in out and "1001 servo packets (1 resent by ArduPilot" in out
    tr = read_truth(tmp_path / "truth.csv")
    assert len(tr["t_s"]) == 1000
    assert tr["armed"][:200].max() == 0 and tr["armed"][200:700].min() == 1
    assert tr["p_W_z_m"][:200] == pytest.approx(np.full(200, 1.0))
    sv = read_truth(tmp_path / "servo.csv")  # same CSV shape: columns by name
    assert sv["frame"].tolist() == list(range(1000))
    assert sv["pwm_0_us"][200:700] == pytest.approx(np.full(500, hover[0]))
    assert sv["t_s"][1] == pytest.approx(0.001)


def test_the_simulators_pwm_map_is_the_parameter_files() -> None:
    from bridge.ardupilot.json_sim import ArduPilotSim
    from bridge.ardupilot.params import omega_of_pwm
    from thex_sitl.model.params import default_vehicle

    p = default_vehicle()
    sim = ArduPilotSim.__new__(ArduPilotSim)  # only the map's constants
    sim.omega_lo, sim.omega_span = p.omega_min_rad_s, p.omega_max_rad_s - p.omega_min_rad_s
    pwm = [0, 999, 1000, 1001, 1500, 1999, 2000, 2400]
    assert sim.omega_of(pwm) == pytest.approx(omega_of_pwm(pwm, p), rel=1e-15)


@pytest.mark.slow
def test_ardupilot_sim_refuses_a_port_in_use(tmp_path: Path) -> None:
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    port = blocker.getsockname()[1]
    try:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "thex_sitl.cli",
                "ardupilot-sim",
                "--task",
                "unconstrained",
                "--port",
                str(port),
                "--ft",
                "none",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        blocker.close()
    assert r.returncode == 2
    assert f"cannot bind UDP 127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr
