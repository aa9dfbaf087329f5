"""The full chain ``px4-sim`` ⇄ PX4 ⇄ controller, three real processes on loopback, with the
stand-in PX4 of ``px4_standin.py`` (what a real PX4 did to this chain, docs/facts.md §11) in PX4's
place. ``tests/bridge/test_real_px4.py`` runs the same against a real PX4 SITL binary."""

from __future__ import annotations

import math
import os
import socket
import sys
from pathlib import Path
from typing import Any

import pytest
from bridge_helpers import Procs, cli, read_metrics, wait_listening

from bridge.mavlink.link import free_port

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh]

STANDIN = Path(__file__).with_name("px4_standin.py")


def start_chain(
    procs: Procs,
    out: Path,
    *,
    task: str = "constrained",
    duration: float = 5.0,
    level: str = "jerk",
    seed: int = 0,
    sync: bool = True,
    extra: tuple[str, ...] = (),
    standin: tuple[str, ...] = (),
    generation: str = "2025-07",
    router: bool = False,
    sim_quiet: bool = True,
) -> dict[str, Any]:
    sim_port = free_port(socket.SOCK_STREAM)
    api_port, api_bind = free_port(), free_port()
    zport = free_port()
    loc = f"udp/127.0.0.1:{zport}"
    ft_port = free_port(socket.SOCK_STREAM)
    common = ("--task", task, "--level", level, "--seed", str(seed), "--duration", str(duration))
    os.environ["THEX_ZENOH_PORT"] = str(ft_port)  # the FT topic's port (restored by the test)
    out.mkdir(parents=True, exist_ok=True)
    if router:  # PX4's documented topology: PX4 and the controller both clients of a router
        procs.start(cli("zenoh-router", "--listen", loc))
        extra = (*extra, "--px4-zenoh", "router")
    ctl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{api_port}",
            "--commands",
            "px4-zenoh",
            "--telemetry",
            "px4-zenoh",
            "--ft",
            "zenoh",
            "--px4-locator",
            loc,
            "--out",
            str(out),
            "--no-plots",
            "--events",
            str(out / "events.jsonl"),
            *common,
            *extra,
        )
    )
    sim_args = [
        "px4-sim",
        "--port",
        str(sim_port),
        *(["--quiet"] if sim_quiet else []),
        "--keep-listening",
        *common,
    ]
    if sync:
        sim_args += ["--sync-controller", loc]
    sim = procs.start(cli(*sim_args))
    wait_listening(sim_port, sim)
    px4 = procs.start(
        [
            sys.executable,
            str(STANDIN),
            "--sim-port",
            str(sim_port),
            "--api-bind",
            str(api_bind),
            "--api-port",
            str(api_port),
            "--zenoh",
            loc,
            "--seconds",
            "120",
            "--generation",
            generation,
            *standin,
        ]
    )
    return {"controller": ctl, "sim": sim, "px4": px4, "locator": loc, "api_port": api_port}


def fly(procs: Procs, out: Path, **kw: Any) -> tuple[int, str, dict[str, float]]:
    chain = start_chain(procs, out, **kw)
    try:
        text, _ = chain["controller"].communicate(timeout=240)
    finally:
        procs.kill_all()
    code = chain["controller"].returncode
    (out / "controller.txt").write_text(text)
    metrics = read_metrics(out) if (out / "metrics.json").exists() else {}
    return code, text, metrics


@pytest.mark.slow
@pytest.mark.parametrize("generation", ["2025-07", "v1.17"])
def test_chain_is_deterministic_and_flies_on_px4s_terms(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, generation: str
) -> None:
    """Both generations of PX4's Zenoh module (plain keys; rmw keys learnt from PX4's tokens)."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")  # start_chain sets it; restored afterwards
    runs = []
    for i in range(2):
        code, text, m = fly(procs, tmp_path / f"run{i}", extra=("--arm-at", "30"), generation=generation)
        assert code == 0, text
        runs.append((text, m))
    text, m = runs[0]
    assert "telemetry at 250 Hz" in text  # the control rate followed PX4's IMU
    assert "Disarmed by landing" not in text and "flight ended early" not in text
    assert m["steps"] == 1250  # 5 s at 250 Hz: every sample answered, none lost
    # PX4's local origin mapped to the task frame: no climb to "z = 0 → 1 m"
    assert m["rms_z"] < 5e-3 and m["rms_y"] < 5e-3
    # no more saturation than the in-process run at the same rate (the stand-in's estimates are
    # the plant's state; the thrust-rate bound at the wall is the same in both)
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    ref = run(RunSpec(task="constrained", level="jerk", duration_s=5.0, control_rate_hz=250.0))
    assert m["saturated_steps"] <= ref.metrics.saturated_steps + 5, (m, ref.metrics.saturated_steps)

    # the same seed gives the same flight: every metric and every logged value to the last bit
    # (the QP's wall-clock solve times aside)
    def physics(metrics: dict[str, float]) -> dict[str, float]:
        return {k: v for k, v in metrics.items() if not k.startswith("qp_time")}

    assert physics(runs[1][1]) == physics(runs[0][1])
    logs = [_log_without_timing(tmp_path / f"run{i}" / "log.csv") for i in range(2)]
    assert logs[0] == logs[1]


@pytest.mark.slow
def test_chain_through_a_zenoh_router(procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """PX4 (v1.17 stand-in) and the controller both connect to ``thex-sitl zenoh-router``; the
    flight is the same as with PX4 connected to the controller's own listening peer."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    code, text, m = fly(
        procs, tmp_path, duration=2.0, extra=("--arm-at", "30"), generation="v1.17", router=True
    )
    assert code == 0, text
    assert m["steps"] == 500 and m["rms_z"] < 5e-3, text
    assert text.rstrip().splitlines()[-1].strip() == (
        "after the stop: autopilot ARMED, Hold: it holds position; land it from the ground "
        "station (or let it land)"
    ), text  # PX4 refuses a disarm in the air: the honest last line


def _log_without_timing(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("qp_")]
    return [[r[i] for i in keep] for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("denials", [1, 5])
def test_arming_refused_is_tried_again_in_step(
    procs: Procs, tmp_path: Path, denials: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """PX4 refused arming once in a real run ("Resolve system health failures first"): the
    controller starts the in-step sequence again 2 s later, 5 times at most, then says why."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    code, text, m = fly(
        procs, tmp_path, duration=1.0, extra=("--arm-at", "30"), standin=("--deny-arming", str(denials))
    )
    if denials < 5:
        assert code == 0, text
        assert "arming refused (MAV_RESULT 1)" in text and "again at t = 32.000 s" in text, text
        assert m["steps"] == 250  # the whole flight, from the later start
    else:
        assert code != 0 and not m, text
        assert "arming refused (MAV_RESULT 1) 5 times" in text, text
        assert "Resolve system health failures" in text, text  # PX4's STATUSTEXT, quoted


@pytest.mark.slow
def test_px4_without_its_zenoh_subscriptions_is_named_before_arming(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real PX4 once lost its subscriptions' declarations (zenoh-pico over UDP sends them once):
    offboard, arming and setpoints all went nowhere. The controller says so before arming."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    code, text, m = fly(
        procs, tmp_path, duration=1.0, extra=("--arm-at", "5"), standin=("--lost-subscriptions",)
    )
    assert code != 0 and not m, text
    assert "PX4 has not subscribed to rt/fmu/in/offboard_control_mode, rt/fmu/in/vehicle_command" in text
    assert "restart PX4" in text


@pytest.mark.slow
def test_px4_deaf_to_our_zenoh_samples_is_named_before_arming(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real PX4 v1.17 on a loaded machine declared its subscriptions but took none of our
    samples. The controller's Zenoh probe (a disarm, before the arming sequence) goes
    unanswered three times; the flight ends before arming and the last line says why."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    code, text, m = fly(procs, tmp_path, duration=1.0, extra=("--arm-at", "5"), standin=("--deaf",))
    assert code != 0 and not m, text
    assert "sent again (probe 2 of 3)" in text and "sent again (probe 3 of 3)" in text, text
    last = text.rstrip().splitlines()[-1]
    assert "PX4 answered none of our commands over Zenoh (3 probes from t = " in last, text
    assert "restart PX4" in last, text
    assert "arming" not in last, text  # it ended before the arming sequence


@pytest.mark.slow
def test_a_lost_probe_is_sent_again_and_the_chain_flies(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A probe lost (the first), the next one answered: the flight is the flight."""
    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    code, text, m = fly(
        procs, tmp_path, duration=1.0, extra=("--arm-at", "5"), standin=("--deaf-commands", "1")
    )
    assert code == 0 and m, text
    assert "sent again (probe 2 of 3)" in text and "PX4 answered our Zenoh probe 2 of 3" in text, text
    assert "not reproducible" not in text, text  # probed well before offboard at 5 s


@pytest.mark.slow
def test_px4_sensors_a_sample_behind_keep_the_chain_in_step(procs: Procs, tmp_path: Path) -> None:
    """The hang, from a capture of the Zenoh link of a real PX4 (2025-07, loaded machine): PX4's
    sensor pipeline one sample behind, so it sends t's sensor_combined (and EKF2's attitude of t,
    stamped t + 4 ms) only after the HIL_SENSOR of t + 4 ms, which px4-sim held for our answer to
    t + 4 ms: one sample per 1 s time-out, then px4-sim's stuck stop. px4-sim now takes the
    command for the sample PX4 has processed when its attitude says it is a sample behind; the
    chain flies every sample, one sample late, the flight the one without the lag within that."""
    runs = {}
    for behind in (False, True):
        out = tmp_path / f"behind{int(behind)}"
        chain = start_chain(
            procs,
            out,
            duration=1.0,
            extra=("--arm-at", "5"),
            standin=("--sensors-behind",) if behind else (),
            sim_quiet=False,
        )
        try:
            text, _ = chain["controller"].communicate(timeout=240)
        finally:
            procs.kill_all()
        sim_text = chain["sim"].communicate(timeout=30)[0]
        assert chain["controller"].returncode == 0, text + sim_text
        runs[behind] = (text, read_metrics(out), sim_text)
    text, m, sim_text = runs[True]
    # no hold but the one at the end, when the controller stops answering
    assert "chain stuck" not in sim_text and sim_text.count("held 1 s") <= 1, sim_text
    behind_steps = int(sim_text.split(" on the command of the sample before")[0].rsplit(" ", 1)[-1])
    assert behind_steps >= 1200, sim_text  # from the first command to the end of the flight
    assert " 0 on the command of the sample before" in runs[False][2], runs[False][2]
    assert m["steps"] == 250
    ref = runs[False][1]
    for k in ("rms_x", "rms_y", "rms_z"):  # one sample (4 ms) more latency: the same flight
        assert m[k] == pytest.approx(ref[k], rel=0.25, abs=2e-6), (k, m, ref)


@pytest.mark.slow
def test_a_chain_that_stops_advancing_stops_by_itself(procs: Procs, tmp_path: Path) -> None:
    """A controller that keeps publishing but never answers the sample px4-sim holds for it
    (the hang seen with a real PX4: one sample per 1 s time-out, for ever) ends the run: px4-sim
    says what each side last did, writes its ground truth, and exits 4."""
    import threading

    from bridge.px4 import payloads as P
    from bridge.px4 import zenoh_px4 as Z

    sim_port = free_port(socket.SOCK_STREAM)
    api_port, api_bind, zport = free_port(), free_port(), free_port()
    loc = f"udp/127.0.0.1:{zport}"
    ctrl = Z.open_session(loc, "listen")  # where the controller would listen
    stop = threading.Event()

    def stale_commands() -> None:  # always for t = 1 ms: never the held sample's
        pub = ctrl.declare_publisher("rt/fmu/in/actuator_motors")
        while not stop.is_set():
            pub.put(P.encode_actuator_motors(1000, 1000, [0.5] * 6 + [math.nan] * 6))
            stop.wait(0.2)

    t = threading.Thread(target=stale_commands, daemon=True)
    try:
        sim = procs.start(
            cli(
                "px4-sim",
                "--port",
                str(sim_port),
                "--keep-listening",
                "--task",
                "unconstrained",
                "--sync-controller",
                loc,
                "--sync-timeout",
                "0.5",
                "--out",
                str(tmp_path),
            )
        )
        wait_listening(sim_port, sim)
        procs.start(
            [
                sys.executable,
                str(STANDIN),
                "--sim-port",
                str(sim_port),
                "--api-bind",
                str(api_bind),
                "--api-port",
                str(api_port),
                "--zenoh",
                loc,
                "--seconds",
                "60",
            ]
        )
        t.start()
        out, _ = sim.communicate(timeout=60)
    finally:
        stop.set()
        procs.kill_all()
        ctrl.close()
    assert sim.returncode == 4, out
    assert "chain stuck: 5 holds in a row" in out and "newest command is for t = 0.001 s" in out, out
    assert (tmp_path / "truth.csv").stat().st_size > 0


@pytest.mark.slow
def test_controller_state_as_ros2_topics(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--ros2-state /thex``: each period's measured contact wrench and its reference as
    geometry_msgs/msg/WrenchStamped on rmw_zenoh keys, what a ROS 2 node subscribing to
    /thex/contact_wrench_ref would take (rosbags decodes it), with the graph's tokens."""
    rosbags = pytest.importorskip("rosbags", reason="the test extra's rosbags is not installed")
    del rosbags
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    from bridge.px4 import zenoh_px4 as Z
    from bridge.zenoh import ros2

    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    port = free_port(socket.SOCK_STREAM)
    router = f"tcp/127.0.0.1:{port}"  # the ROS 2 nodes' zenohd
    wait_listening(port, procs.start(cli("zenoh-router", "--listen", router)))
    node = zenoh.open(Z.session_config(router, "client"))  # a ROS 2 node, a client of it
    chain = start_chain(
        procs,
        tmp_path,
        task="push-and-slide",
        duration=5.0,
        extra=("--arm-at", "30", "--ros2-state", "/thex", "--ros2-router", router),
        generation="v1.17",
    )
    got: list[bytes] = []
    key = ros2.topic_key(
        0, "/thex/contact_wrench_ref", "geometry_msgs/msg/WrenchStamped", ros2.WRENCH_STAMPED_HASH
    )
    sub = node.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    try:
        text, _ = chain["controller"].communicate(timeout=240)
        graph = [
            str(r.ok.key_expr) for r in node.liveliness().get("@ros2_lv/**", timeout=2) if r.ok is not None
        ]
    finally:
        sub.undeclare()
        node.close()
        procs.kill_all()
    assert chain["controller"].returncode == 0, text
    assert len(got) >= 1000, len(got)  # 5 s at PX4's 250 Hz (late joiners miss the first)
    ts = get_typestore(Stores.ROS2_JAZZY)
    refs = [ts.deserialize_cdr(b, "geometry_msgs/msg/WrenchStamped") for b in got]
    assert refs[-1].header.frame_id == "thex_contact"
    rows = (tmp_path / "log.csv").read_text().splitlines()
    col = rows[0].split(",").index("wrench_ref_C_fx_N")
    logged = max(float(r.split(",")[col]) for r in rows[1:])
    assert logged > 0.3  # the push has begun within these 5 s
    assert max(m.wrench.force.x for m in refs) == pytest.approx(logged, rel=1e-6)
    del graph  # the publisher's tokens are gone once the controller exited


@pytest.mark.slow
def test_a_wrong_key_scheme_is_named_in_one_line(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--px4-keys plain`` against a v1.17 PX4: the controller stops within seconds of PX4's
    arrival with one line naming the keys PX4 declared (as it did against the real v1.17)."""
    import time

    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    t0 = time.monotonic()
    code, text, _ = fly(
        procs, tmp_path, duration=1.0, extra=("--arm-at", "30", "--px4-keys", "plain"), generation="v1.17"
    )
    assert code == 1, text
    line = text.rstrip().splitlines()[-1]
    assert line.startswith(
        "thex-sitl controller: PX4 is on Zenoh but its keys do not match --px4-keys plain"
    ), text
    assert "PX4 declared 0/fmu/in/actuator_motors/px4_msgs::msg::dds_::ActuatorMotors_/RIHS01_" in line
    assert time.monotonic() - t0 < 60  # not the 10 s telemetry or 30 s arming time-outs later
