"""``--cpu``: the value is checked before anything starts, and a node started with it runs on
that CPU only (read back from the kernel while the process is alive)."""

from __future__ import annotations

import os
import subprocess
import time

import pytest
from bridge_helpers import Procs, cli, env

from bridge.cpu import allowed, pin, resolve
from bridge.mavlink.link import free_port


def test_resolve_accepts_numbers_auto_none_and_names_what_is_wrong() -> None:
    cpus = allowed()
    assert cpus == sorted(os.sched_getaffinity(0))
    assert resolve(None) is None and resolve("none") is None and resolve(" ") is None
    assert resolve("auto") == resolve("AUTO") == cpus[-1]
    assert resolve(str(cpus[0])) == cpus[0]
    with pytest.raises(ValueError, match=r"'two' is not a CPU number, 'auto' or 'none'"):
        resolve("two")
    missing = max(cpus) + 1
    with pytest.raises(
        ValueError,
        match=rf"CPU {missing} is not one of this process's CPUs "
        rf"\({', '.join(map(str, cpus))}\)",
    ):
        resolve(str(missing))


def test_pin_sets_the_affinity_of_this_process_only() -> None:
    code = "import os; from bridge.cpu import pin; c = pin('auto'); print(c, sorted(os.sched_getaffinity(0)))"
    out = subprocess.run(
        [*cli()[:1], "-c", code], env=env(), capture_output=True, text=True, check=True
    ).stdout.split(" ", 1)
    cpu = allowed()[-1]
    assert int(out[0]) == cpu and out[1].strip() == f"[{cpu}]"
    before = os.sched_getaffinity(0)
    assert pin("none") is None and os.sched_getaffinity(0) == before


@pytest.mark.slow
@pytest.mark.parametrize("command", ["plant", "controller", "px4-sim", "demo"])
def test_a_bad_cpu_is_refused_before_anything_starts(command: str) -> None:
    bad = str(max(allowed()) + 1)
    r = subprocess.run(cli(command, "--cpu", bad), env=env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"--cpu: CPU {bad} is not one of this process's CPUs" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_plant_started_with_cpu_runs_on_that_cpu(procs: Procs) -> None:
    cpu = allowed()[0]
    p1, p2 = free_port(), free_port()
    plant = procs.start(cli("plant", "--link", f"udp:127.0.0.1:{p1}:{p2}", "--quiet", "--cpu", str(cpu)))
    deadline = time.monotonic() + 60
    while os.sched_getaffinity(plant.pid) != {cpu}:
        assert plant.poll() is None, plant.communicate()[0]
        assert time.monotonic() < deadline, os.sched_getaffinity(plant.pid)
        time.sleep(0.05)
    time.sleep(0.3)  # still there, still pinned, once it is serving its link
    assert plant.poll() is None and os.sched_getaffinity(plant.pid) == {cpu}
