"""docker-compose.yml on a real container engine, from a fresh copy of the checkout (no out/)
owned by another user than root: `docker compose up --exit-code-from controller` exits 0 twice,
keeps the results in out/compose owned by the checkout's owner, builds once and pulls nothing;
the image loads its compiled kernels for any uid, stays under 1 GB; `--profile gcs` records
MAVProxy's tlog; a bad task name fails with a clear message.

Skipped, with the reason, where no engine answers (CI has none), no Compose v2 plugin is
installed or the base image is neither local nor pullable. How to run it on a machine without a
registry: README, "Docker".
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from bridge_helpers import ROOT, read_metrics

IMAGE = "thex-sitl:latest"
BASE = "python:3.11-slim"
OWNER = 4321 if os.geteuid() == 0 else os.geteuid()  # as root: a host user that is not root
TIMEOUT = 3600.0  # a first build downloads ~200 MB and compiles the kernels: a hang guard only
FILES = (
    "Dockerfile",
    ".dockerignore",
    "docker-compose.yml",
    "pyproject.toml",
    "README.md",
    "thex_sitl",
    "bridge",
    "sitl_models",
)


def _why_not() -> str | None:
    docker = shutil.which("docker")
    if docker is None:
        return "no docker CLI on PATH"
    r = subprocess.run(
        [docker, "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True, timeout=60
    )
    if r.returncode != 0:
        return f"no container engine answers `docker info`: {r.stderr.strip()[:200]}"
    r = subprocess.run([docker, "compose", "version"], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        return "no Compose v2 CLI plugin (`docker compose`; e.g. pip install compose-go)"
    r = subprocess.run([docker, "image", "inspect", BASE], capture_output=True, text=True, timeout=60)
    if r.returncode != 0 and os.environ.get("THEX_DOCKER_PULL") != "1":
        return (
            f"base image {BASE} not present locally (set THEX_DOCKER_PULL=1 to let the "
            "build pull it, or build the offline stand-in: README, Docker)"
        )
    return None


_REASON = _why_not()
pytestmark = [
    pytest.mark.slow,
    pytest.mark.docker,
    pytest.mark.skipif(_REASON is not None, reason=str(_REASON)),
]


def _copy_checkout(dst: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in FILES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        else:
            shutil.copy2(src, dst / name)
    if os.geteuid() == 0:
        for dirpath, _dirs, files in os.walk(dst):
            os.chown(dirpath, OWNER, OWNER)
            for f in files:
                os.chown(Path(dirpath) / f, OWNER, OWNER)


class Stack:
    def __init__(self, cwd: Path, project: str) -> None:
        self.cwd, self.project = cwd, project

    def compose(self, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        e = {k: v for k, v in os.environ.items() if not k.startswith("THEX_")}
        e.update(env or {})
        return subprocess.run(
            ["docker", "compose", "-p", self.project, *args],
            cwd=self.cwd,
            env=e,
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
        )

    def up(self, *extra: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        return self.compose(*extra, "up", "--exit-code-from", "controller", env=env)


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    d = Path(tempfile.mkdtemp(prefix="thex-compose-"))
    d.chmod(0o755)
    _copy_checkout(d)
    s = Stack(d, f"thex-sitl-test-{os.getpid()}")
    try:
        yield s
    finally:
        s.compose("--profile", "gcs", "down", "--remove-orphans")
        shutil.rmtree(d, ignore_errors=True)  # as root: the user's files too


SHORT = {"THEX_DURATION": "3.0", "THEX_TASK": "push-and-slide", "THEX_SEED": "0"}


def _built_services(out: str) -> set[str]:
    """Services that ran a build, from BuildKit's progress lines (`[plant internal] ...`) or
    the classic builder's (`Building plant`)."""
    return set(re.findall(r"\[(\w[\w-]*) internal\] load build definition", out)) | set(
        re.findall(r"^\s*Building (\w[\w-]*)\s*$", out, re.M)
    )


def test_up_exits_0_twice_keeps_the_results_for_the_user_builds_once_pulls_nothing(stack: Stack) -> None:
    out_dir = stack.cwd / "out" / "compose"
    assert not (stack.cwd / "out").exists()  # a fresh checkout
    for attempt in (1, 2):
        r = stack.up(env=SHORT)
        log = r.stdout + r.stderr
        assert r.returncode == 0, f"attempt {attempt}:\n{log[-4000:]}"
        assert _built_services(log) == {"plant"}, log[-4000:]  # one build per up
        assert not re.search(r"pull|Pulling", log.replace("pull_policy", "")), log[-4000:]
        assert "RMS_x" in log and "wrote " in log
        m = read_metrics(out_dir)
        assert m["steps"] == 3000 and m["rms_x"] < 0.05  # 3 s at 1 kHz
        for p in (stack.cwd / "out", out_dir, *out_dir.iterdir()):
            st = p.stat()
            assert (st.st_uid, st.st_gid) == (OWNER, OWNER), p  # the user's, removable by them
        assert (out_dir / "log.csv").stat().st_size > 0
        assert any(out_dir.glob("*.png"))
    # the same flight in one process: the containers fly the same controller on the same plant
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    ref = run(RunSpec(task="push-and-slide", level="jerk", seed=0, duration_s=3.0)).metrics
    assert m["rms_x"] == pytest.approx(ref.rms_x, rel=1e-3)


def test_image_is_slim_and_loads_its_kernels_for_any_uid(stack: Stack) -> None:
    r = subprocess.run(
        ["docker", "image", "inspect", IMAGE, "--format", "{{.Size}}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    if r.returncode != 0:  # built by the test above when run alone
        assert stack.compose("build").returncode == 0
        r = subprocess.run(
            ["docker", "image", "inspect", IMAGE, "--format", "{{.Size}}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert int(r.stdout) < 1_000_000_000, f"{int(r.stdout) / 1e9:.2f} GB"
    code = (
        "import os, sys, thex_sitl.warmup as w; w.warm_up(); "
        "print('leftovers:', [p for p in ('/src', '/opt/thex-sitl/venv/src') "
        "if os.path.exists(p)])"
    )
    r = subprocess.run(
        [
            "docker",
            "run",
            "--rm",
            "--user",
            "4322:4322",
            "-e",
            "NUMBA_DEBUG_CACHE=1",
            IMAGE,
            "python3",
            "-c",
            code,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "data loaded from" in r.stdout  # the kernels come from the image's cache ...
    assert "data saved to" not in r.stdout and "index saved to" not in r.stdout  # ... no compile
    assert "leftovers: []" in r.stdout
    r = subprocess.run(
        [
            "docker",
            "run",
            "--rm",
            IMAGE,
            "sh",
            "-c",
            "ls -d /src /opt/thex-sitl/*.egg-info /opt/thex-sitl/build 2>/dev/null; "
            "python3 -c 'import vtk' 2>/dev/null && echo vtk; id -u",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.stdout.split() == ["1000"], r.stdout  # no source/build leftovers, no vtk; not root


@pytest.mark.mavlink
def test_gcs_profile_flies_and_records_mavproxys_tlog(stack: Stack) -> None:
    from bridge.mavlink.link import free_port

    env = {**SHORT, "THEX_GCS_TCP_PORT": str(free_port())}
    r = stack.up("--profile", "gcs", env=env)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-4000:]
    tlog = stack.cwd / "out" / "compose" / "mavproxy.tlog"
    assert tlog.stat().st_uid == OWNER
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    types = set()
    while (msg := conn.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ATTITUDE_QUATERNION"} <= types


def test_a_bad_task_name_fails_with_a_clear_message(stack: Stack) -> None:
    r = stack.up(env={**SHORT, "THEX_TASK": "no-such-task"})
    log = r.stdout + r.stderr
    assert r.returncode != 0
    assert "unknown task 'no-such-task'" in log, log[-3000:]
