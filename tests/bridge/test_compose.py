"""docker-compose.yml without a Docker engine: valid against the compose specification, and its
services' commands, as written (with their environment), fly together as local processes."""

from __future__ import annotations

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

from bridge.hilcheck import Probe
from bridge.link import free_port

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
    r = subprocess.run([exe, "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = yaml.safe_load(COMPOSE.read_text())
    assert {"plant", "controller", "mavproxy"} <= set(doc["services"])
    assert doc["services"]["mavproxy"]["profiles"] == ["gcs"]


def test_schema_check_rejects_a_broken_compose_file(tmp_path: Path) -> None:
    exe = shutil.which("check-jsonschema", path=str(BIN)) or shutil.which("check-jsonschema")
    assert exe is not None
    bad = tmp_path / "docker-compose.yml"
    bad.write_text(COMPOSE.read_text().replace("    command:", "    komand:", 1))
    r = subprocess.run([exe, "--builtin-schema", "vendor.compose-spec", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


def _service_proc(procs: Procs, svc: dict[str, Any], env: dict[str, str]) -> Any:
    cmd = [str(a) for a in svc["command"]]
    exe = BIN / cmd[0]  # the console scripts the image installs, from this environment
    assert exe.exists(), exe
    penv = {**env, **{k: str(v) for k, v in svc.get("environment", {}).items()}}
    p = subprocess.Popen([str(exe), *cmd[1:]], env=penv, cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         stdin=subprocess.DEVNULL)
    procs.procs.append(p)
    return p


@pytest.mark.slow
def test_compose_services_fly_together_on_loopback(procs: Procs, tmp_path: Path) -> None:
    gcs_udp, gcs_tcp = free_port(), free_port(1)
    host_env = {**os.environ,
                "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                "MPLBACKEND": "Agg"}
    # what a user would put in .env to run the services on one host instead of a compose network
    compose_env = {"THEX_BIND": "127.0.0.1", "THEX_PLANT_HOST": "127.0.0.1",
                   "THEX_API_PORT": str(free_port()), "THEX_GCS_PORT": str(free_port()),
                   "THEX_GCS_OUT": f"udpout:127.0.0.1:{gcs_udp}",
                   "THEX_GCS_TCP_PORT": str(gcs_tcp), "THEX_TASK": "unconstrained",
                   "THEX_DURATION": "1.0", "THEX_SEED": "2", "THEX_OUT": str(tmp_path)}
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
    ctrl = _service_proc(procs, svcs["controller"], host_env)
    out, _ = ctrl.communicate(timeout=90)
    assert ctrl.returncode == 0, out
    assert "flight over udpout:127.0.0.1:" in out and "RMS_x" in out
    m = read_metrics(tmp_path)
    assert m["steps"] == 1000 and m["rms_x"] < 0.05  # 1 s at 1 kHz, hovering on its reference
    assert (tmp_path / "log.csv").exists() or any(tmp_path.glob("*.csv"))
    plant.wait(timeout=15)  # THEX_EXIT_AFTER_FLIGHT=1: the plant ends with the flight
    assert plant.returncode == 0
    mavproxy.terminate()
    mavproxy.wait(timeout=10)
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(tmp_path / "mavproxy.tlog"))
    types = set()
    while (msg := tlog.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ATTITUDE_QUATERNION"} <= types
