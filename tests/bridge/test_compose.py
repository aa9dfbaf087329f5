"""docker-compose.yml and the Dockerfile without a Docker engine: valid against the compose
specification, the packaging properties checked statically (one build, no pull, results owned by
the user, shut-down order, a slim leftover-free image), and the services' commands, as written
(with their environment), flying together as local processes.

The same on a real engine: tests/bridge/test_compose_engine.py."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from bridge_helpers import ROOT, Procs, read_metrics

from bridge.controller.hilcheck import Probe
from bridge.mavlink.link import free_port

COMPOSE = ROOT / "docker-compose.yml"
BIN = Path(sys.executable).parent
_VAR = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's ``${VAR}`` / ``${VAR:-default}`` substitution (all the file uses)."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


def test_compose_file_validates_against_the_compose_spec() -> None:
    exe = shutil.which("check-jsonschema", path=str(BIN)) or shutil.which("check-jsonschema")
    assert exe is not None, "pip install check-jsonschema (test extra)"
    r = subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    doc = yaml.safe_load(COMPOSE.read_text())
    assert {"plant", "controller", "mavproxy"} <= set(doc["services"])
    assert doc["services"]["mavproxy"]["profiles"] == ["gcs"]


def test_schema_check_rejects_a_broken_compose_file(tmp_path: Path) -> None:
    exe = shutil.which("check-jsonschema", path=str(BIN)) or shutil.which("check-jsonschema")
    assert exe is not None
    bad = tmp_path / "docker-compose.yml"
    bad.write_text(COMPOSE.read_text().replace("    command:", "    komand:", 1))
    r = subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode != 0


def _services() -> dict[str, Any]:
    return dict(yaml.safe_load(COMPOSE.read_text())["services"])


def test_one_service_builds_the_image_the_others_reuse_and_nothing_is_pulled() -> None:
    svcs = _services()
    builders = [name for name, svc in svcs.items() if "build" in svc]
    assert builders == ["plant"]  # two `build:` sections with one `image:` build it twice
    image = svcs["plant"]["image"]
    assert all(svc["image"] == image for svc in svcs.values())
    assert svcs["plant"]["pull_policy"] == "build"  # (cached) build, never a registry pull
    assert all(svc["pull_policy"] == "never" for name, svc in svcs.items() if name != "plant")


def test_results_go_to_out_and_belong_to_the_checkouts_owner() -> None:
    svcs = _services()
    env = {"THEX_UID": "", "THEX_GID": ""}
    for name in ("controller", "mavproxy"):
        svc = interpolate(svcs[name], {})
        vols = dict(
            v.rsplit(":", 1)[0].split(":", 1) if v.endswith(":ro") else v.split(":", 1)
            for v in svc["volumes"]
        )
        # ./out (not ./out/compose) is mounted, so the entry point can hand a root-created
        # ./out to the user; the owner reference is this compose file, present in any checkout
        assert vols["./out"] == "/out", name
        ref = svc["environment"]["THEX_OWNER_REF"]
        assert vols["./docker-compose.yml"] == ref, name
        assert svc["environment"]["THEX_OUT"] == "/out/compose", name
        assert {k: svc["environment"][k] for k in env} == env, name  # overridable, empty default
        assert "user" not in svc  # starts as root to hand over ./out, then drops (entrypoint)
    cmd = interpolate(svcs["mavproxy"]["command"], {})
    assert "--logfile=/out/compose/mavproxy.tlog" in cmd
    assert "--state-basedir=/out/compose" in cmd


def test_shut_down_order_lets_the_controller_finish_and_gcs_cannot_end_the_flight() -> None:
    svcs = _services()
    # plain `up` (no abort on a container's exit): the plant exits after the flight, the
    # controller after writing, MAVProxy when the plant's name has gone (THEX_FOLLOW); a
    # MAVProxy that dies is restarted and ends nothing
    plant_env = interpolate(svcs["plant"]["environment"], {})
    assert plant_env["THEX_EXIT_AFTER_FLIGHT"] == "1"
    assert svcs["mavproxy"]["restart"] == "on-failure"
    assert interpolate(svcs["mavproxy"]["environment"], {})["THEX_FOLLOW"] == "plant"
    assert svcs["controller"]["depends_on"] == ["plant"]
    # the lockstep link over loopback in the plant's network namespace (3x the bridge's speed)
    assert svcs["controller"]["network_mode"] == "service:plant"
    assert interpolate(svcs["controller"]["environment"], {})["THEX_CONNECT"] == "udpout:127.0.0.1:14580"
    grace = svcs["controller"]["stop_grace_period"]
    assert grace.endswith("s") and int(grace[:-1]) >= 20  # stopped early: writes what it has


def _stages(text: str) -> list[list[str]]:
    # as Docker reads it: comment lines dropped (also inside a continuation), then joined
    kept = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    lines = [ln for ln in kept.replace("\\\n", " ").splitlines() if ln.strip()]
    stages: list[list[str]] = []
    for ln in lines:
        if ln.startswith("FROM "):
            stages.append([])
        stages[-1].append(ln)
    return stages


def test_dockerfile_runtime_stage_is_slim_compiled_and_leftover_free() -> None:
    text = (ROOT / "Dockerfile").read_text()
    build, runtime = _stages(text)
    assert build[0].endswith(" AS build")
    # no source or wheel in the runtime stage: only the build stage's virtual environment
    copies = [ln for ln in runtime if ln.startswith(("COPY", "ADD"))]
    assert copies == ["COPY --from=build /opt/thex-sitl/venv /opt/thex-sitl/venv"]
    body = "\n".join(runtime)
    assert "NUMBA_CACHE_DIR=/opt/thex-sitl/numba-cache" in body
    assert "w.warm_up()" in body and "chmod 1777" in body  # compiled at build, any uid loads
    assert 'ENTRYPOINT ["python3", "-m", "bridge.entrypoint"]' in runtime
    # MAVProxy without vtk/opencv: --no-deps, then the few modules the headless router needs
    build_body = "\n".join(build)
    assert re.search(r'pip install --no-deps "MAVProxy', build_body)
    assert not re.search(r"pip install (?!--no-deps)[^&]*MAVProxy", build_body)
    ignore = [
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert ignore[0] == "*"  # an allow-list: .venv, out/, .git never enter the build context
    assert {ln[1:] for ln in ignore if ln.startswith("!")} == {
        "pyproject.toml",
        "README.md",
        "thex_sitl",
        "bridge",
        "sitl_models",
    }


def _service_proc(procs: Procs, svc: dict[str, Any], env: dict[str, str]) -> Any:
    cmd = [str(a) for a in svc["command"]]
    exe = BIN / cmd[0]  # the console scripts the image installs, from this environment
    assert exe.exists(), exe
    penv = {**env, **{k: str(v) for k, v in svc.get("environment", {}).items()}}
    p = subprocess.Popen(
        [str(exe), *cmd[1:]],
        env=penv,
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )
    procs.procs.append(p)
    return p


@pytest.mark.mavlink
@pytest.mark.slow
def test_compose_services_fly_together_on_loopback(procs: Procs, tmp_path: Path) -> None:
    gcs_udp, gcs_tcp = free_port(), free_port(1)
    host_env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "MPLBACKEND": "Agg",
    }
    # what a user would put in .env to run the services on one host instead of a compose network
    compose_env = {
        "THEX_BIND": "127.0.0.1",
        "THEX_PLANT_HOST": "127.0.0.1",
        "THEX_API_PORT": str(free_port()),
        "THEX_GCS_PORT": str(free_port()),
        "THEX_GCS_OUT": f"udpout:127.0.0.1:{gcs_udp}",
        "THEX_GCS_TCP_PORT": str(gcs_tcp),
        "THEX_TASK": "unconstrained",
        "THEX_DURATION": "1.0",
        "THEX_SEED": "2",
        "THEX_OUT": str(tmp_path),
    }
    doc = interpolate(yaml.safe_load(COMPOSE.read_text()), compose_env)
    svcs = doc["services"]
    plant = _service_proc(procs, svcs["plant"], host_env)
    mavproxy = _service_proc(procs, svcs["mavproxy"], host_env)
    # a ground station attaches to the router's TCP port and sees the plant
    gcs = None
    deadline = time.monotonic() + 20.0
    while gcs is None:
        try:
            gcs = Probe(f"tcp:127.0.0.1:{gcs_tcp}")
        except OSError:
            assert time.monotonic() < deadline and mavproxy.poll() is None
    try:
        hb = gcs.wait("HEARTBEAT", 20.0, lambda m: m.get_srcSystem() == 1 and m.type == 13)
        assert hb is not None and hb.autopilot == 12
    finally:
        gcs.close()
    one_cpu = {max(os.sched_getaffinity(0))}  # THEX_CPU=auto: plant and controller share it
    assert os.sched_getaffinity(plant.pid) == one_cpu
    assert os.sched_getaffinity(mavproxy.pid) == os.sched_getaffinity(0)  # not pinned
    ctrl = _service_proc(procs, svcs["controller"], host_env)
    deadline = time.monotonic() + 60.0
    while os.sched_getaffinity(ctrl.pid) != one_cpu:  # pinned once its CLI has started
        assert time.monotonic() < deadline and ctrl.poll() is None, ctrl.communicate()[0]
        time.sleep(0.02)
    out, _ = ctrl.communicate(timeout=90)
    assert ctrl.returncode == 0, out
    assert "flight over udpout:127.0.0.1:" in out and "RMS_x" in out
    m = read_metrics(tmp_path)
    assert m["steps"] == 1000 and m["rms_x"] < 0.05  # 1 s at 1 kHz, hovering on its reference
    assert (tmp_path / "log.csv").exists() or any(tmp_path.glob("*.csv"))
    plant.wait(timeout=30)  # THEX_EXIT_AFTER_FLIGHT=1: the plant ends after the flight
    assert plant.returncode == 0
    mavproxy.terminate()
    mavproxy.wait(timeout=10)
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(tmp_path / "mavproxy.tlog"))
    types = set()
    while (msg := tlog.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ATTITUDE_QUATERNION"} <= types


def _read_until(p: Any, marker: str) -> str:
    seen = ""
    while marker not in seen:
        line = p.stdout.readline()
        assert line, f"{marker!r} never came:\n{seen}"
        seen += line
    return seen


@pytest.mark.mavlink
@pytest.mark.slow
def test_sigterm_after_the_flight_is_not_an_error_and_during_it_is_130(procs: Procs, tmp_path: Path) -> None:
    """What compose does to the controller when another container ends first: SIGTERM. While it
    writes its results after the flight: they are written, exit 0. During the flight: what was
    flown is written, exit 130."""
    import signal

    from bridge_helpers import cli

    for case, marker, want in (("after", "flight over", 0), ("during", "flying", 130)):
        p1, p2 = free_port(), free_port()
        out = tmp_path / case
        plant = procs.start(
            cli(
                "plant",
                "--link",
                f"udp:127.0.0.1:{p1}:{p2}",
                "--quiet",
                "--task",
                "unconstrained",
                "--duration",
                "2.0",
            )
        )
        ctrl = procs.start(
            cli(
                "controller",
                "--connect",
                f"udp:127.0.0.1:{p2}",
                "--out",
                str(out),
                "--task",
                "unconstrained",
                "--duration",
                "2.0",
            )
        )
        seen = _read_until(ctrl, marker)
        if case == "during":
            time.sleep(0.3)  # some steps flown (the 2 s flight takes longer than that)
        ctrl.send_signal(signal.SIGTERM)
        rest, _ = ctrl.communicate(timeout=60)
        assert ctrl.returncode == want, seen + rest
        assert "wrote " in rest and (out / "metrics.json").exists() and any(out.glob("*.png"))
        steps = read_metrics(out)["steps"]
        assert steps == 2000 if case == "after" else steps < 2000
        doc = json.loads((out / "metrics.json").read_text())
        assert doc["flight"]["interrupted"] is (case == "during")
        assert doc["flight"]["ended"] == ("completed" if case == "after" else "interrupted")
        # the summary's wall time is the flight's (it was 0.00 s, 6e9x real time, when stopped)
        m = re.search(r"simulated in ([0-9.]+) s \(([0-9.]+)x real time\)", seen + rest)
        assert m is not None and float(m.group(2)) < 1000, seen + rest
        assert steps == 0 or float(m.group(1)) > 0.01, seen + rest
        plant.terminate()
        plant.wait(timeout=15)


@pytest.mark.mavlink
@pytest.mark.slow
def test_sigterm_as_the_plant_exits_on_the_disarm_is_not_an_interrupted_flight(
    procs: Procs, tmp_path: Path
) -> None:
    """`docker compose up --exit-code-from controller`: the plant exits on our disarm
    (THEX_EXIT_AFTER_FLIGHT), compose then stops every container, and the controller gets SIGTERM
    while it waits for the plant's HEARTBEAT after the disarm (on a real engine this was exit
    130 with the whole flight flown). The flight is over: exit 0, not interrupted."""
    import signal

    from bridge_helpers import cli

    p1, p2 = free_port(), free_port()
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--exit-after-flight",
            "--task",
            "unconstrained",
            "--duration",
            "2.0",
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
            "--duration",
            "2.0",
        )
    )
    seen = _read_until(ctrl, "flying")
    plant.wait(timeout=120)
    ctrl.send_signal(signal.SIGTERM)  # what compose's abort-on-exit does, at once
    rest, _ = ctrl.communicate(timeout=60)
    assert ctrl.returncode == 0, seen + rest
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["metrics"]["steps"] == 2000 and doc["flight"]["ended"] == "completed", seen + rest
