"""FT samples over the real path: plant (lockstep, its FT served as an ATI Net F/T over RDT) →
ft-node (real UDP) → Zenoh → controller, as three processes on loopback.

Exactness: the plant sends exactly one RDT record per control period, stamped by the sensor's
sample counter (ft_sequence = t · 7 kHz) which the ft-node turns back into the period's time
(``--stamp sequence``); the controller pairs each IMU sample with the FT sample of the same
time (``--ft-sync stamp``, waiting as long as it takes). So the SITL computes what
:func:`bridge.loop.run_wire` computes with the FT samples taken through the same RDT round trip
(counts = round(f · cpf), f = counts / cpf) — the float32 MAVLink path for everything else. A
coarse calibration (1000 counts/N) makes that round trip visible in the metrics, so the test
cannot pass with FT samples that took any other path.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics

from bridge.ft import rdt
from bridge.loop import run_wire
from bridge.mavlink.link import free_port
from bridge.mavlink.record import read_events
from thex_sitl.sim.spec import RunSpec

pytestmark = [pytest.mark.mavlink, pytest.mark.zenoh]

CPF = 1000.0  # counts per N and per N·m: 1 mN resolution


def fly_netft(
    procs: Procs,
    tmp: Path,
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    plant_extra: list[str] = (),
    ctrl_extra: list[str] = (),
) -> tuple[dict, dict, list]:
    """(metrics, ft-node stats, controller events) of one flight."""
    monkeypatch.setenv("THEX_ZENOH_PORT", str(free_port(socket.SOCK_STREAM)))
    p1, p2, rport = free_port(), free_port(), free_port()
    cal = ["--rdt-counts-per-force", str(CPF), "--rdt-counts-per-torque", str(CPF)]
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--exit-after-flight",
            "--quiet",
            "--ft",
            "netft",
            "--rdt-port",
            str(rport),
            *cal,
            *args,
            *plant_extra,
        )
    )
    stats = tmp / "ft_node.json"
    node = procs.start(
        cli(
            "ft-node",
            "--sensor",
            f"netft:127.0.0.1:{rport}",
            "--counts-per-force",
            str(CPF),
            "--counts-per-torque",
            str(CPF),
            "--stamp",
            "sequence",
            "--stats",
            str(stats),
            "--quiet",
        )
    )
    events = tmp / "ctrl.events.jsonl"
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--ft",
            "zenoh",
            "--out",
            str(tmp),
            "--no-plots",
            "--quiet",
            "--events",
            str(events),
            *args,
            *ctrl_extra,
        )
    )
    out, _ = ctrl.communicate(timeout=300)
    assert ctrl.returncode == 0, out
    plant.wait(timeout=20)
    node.terminate()
    node_out, _ = node.communicate(timeout=20)
    assert node.returncode == 0, node_out
    return read_metrics(tmp), json.loads(stats.read_text()), read_events(events)


def rdt_round_trip(ft: object) -> tuple[float, ...]:
    cal = rdt.Calibration(CPF, CPF)
    return cal.to_SI(cal.to_counts(ft))  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.parametrize(("task", "level"), [("constrained", "acc"), ("push-and-slide", "jerk")])
def test_flight_over_rdt_ft_node_zenoh_equals_the_in_process_run(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, task: str, level: str
) -> None:
    dur = 4.5  # approach and contact (made at ~4.0 s)
    args = ["--task", task, "--level", level, "--duration", str(dur), "--seed", "3"]
    got, node, _ = fly_netft(procs, tmp_path, monkeypatch, args, ctrl_extra=["--ft-wait", "60"])
    spec = RunSpec(task=task, level=level, duration_s=dur, seed=3)
    ref_run = run_wire(spec, codec=True, ft_wire=rdt_round_trip)
    ref = ref_run.metrics.to_dict()
    assert_same_flight(got, ref)
    assert ref["contact_events"] >= 1 and ref["rms_wrench"] > 0.1
    # the wrench the controller measured, period by period (log.csv, 9 digits), is the RDT
    # round trip's; the float64 FT path gives other values (up to half a count, 0.5 mN)
    cols = [f"wrench_meas_C_{a}" for a in ("fx_N", "fy_N", "fz_N", "mx_N_m", "my_N_m", "mz_N_m")]
    log = np.genfromtxt(tmp_path / "log.csv", delimiter=",", names=True)
    sitl_w = np.column_stack([log[c] for c in cols])
    np.testing.assert_allclose(sitl_w, ref_run.log.wrench_meas_C, rtol=1e-8, atol=1e-12)
    unq = run_wire(spec, codec=True, ft_wire=lambda ft: tuple(map(float, ft))).log.wrench_meas_C
    assert np.max(np.abs(sitl_w - unq)) > 1e-4
    assert np.count_nonzero(np.abs(sitl_w[:, 0]) > 0.4) > 100  # pushing (0.5 N asked) for > 0.1 s
    # every period's sample went through the ft-node: nothing lost or refused
    assert node["published"] >= round(dur * 1000) and node["lost"] == 0
    assert node["status_error"] == 0 and node["saturated"] == 0


def _tier_events(events: list[dict]) -> list[tuple[float, str, str]]:
    return [tuple(e["event"]) for e in events if e["ev"] == "supervisor"]  # type: ignore[misc]


@pytest.mark.slow
def test_faults_at_the_rdt_emulator_give_the_supervisors_behaviour(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One push-and-slide flight with faults injected at the sensor (simulation times):

    - status error bits, 1.00–1.03 s (free flight): the node drops those records; FT ages to
      ``degraded`` (no retreat: the task does not want contact), ``ok`` again after;
    - saturation of fx, 1.50–1.53 s: published at the full range, the supervisor rejects them as
      ``ft:saturated``, FT ``degraded``;
    - stall, 2.00–2.04 s: nothing arrives, FT ``hold`` → ``degraded``; the node counts a stall;
    - in contact, every 2nd record lost, 4.05–4.11 s: the previous sample stands in for a lost
      one (one period old is still fresh: no tier change, no retreat);
    - in contact, stall 4.25–4.29 s: FT ``degraded`` → retreat ``ft_lost``.
    """
    faults = [
        "status:1.0:1.03",
        "saturate:1.5:1.53:0",
        "stall:2.0:2.04",
        "gap:4.05:4.11:2",
        "stall:4.25:4.29",
    ]
    args = ["--task", "push-and-slide", "--level", "jerk", "--duration", "4.32"]
    plant_extra = [x for f in faults for x in ("--rdt-fault", f)]
    # a missing sample costs the controller --ft-wait of wall time per period
    m, node, events = fly_netft(procs, tmp_path, monkeypatch, args, plant_extra, ["--ft-wait", "0.03"])
    tiers = _tier_events(events)

    def seen(t0: float, t1: float, fault: str, state: str) -> list[float]:
        # event times are µs stamps · 1e-6 (1.56 s is 1.5599999999999998)
        return [t for t, f, s in tiers if f == fault and s == state and t0 - 1e-6 <= t < t1 - 1e-6]

    assert node["status_error"] == 30
    assert node["saturated"] == 30
    assert 29 <= node["lost"] <= 31 and node["stalls"] >= 2
    assert seen(1.0, 1.03, "ft", "degraded") and seen(1.03, 1.2, "ft", "ok")
    assert seen(1.5, 1.53, "ft", "degraded") and seen(1.53, 1.7, "ft", "ok")
    stats = [e for e in events if e["ev"] == "stats"][-1]
    assert stats["supervisor_rejected"].get("ft:saturated", 0) >= 25
    assert seen(2.0, 2.04, "ft", "degraded") and seen(2.04, 2.2, "ft", "ok")
    assert not seen(0.0, 3.8, "retreat", "ft_lost")  # free flight: no contact to leave
    assert not seen(4.05, 4.25, "retreat", "ft_lost")  # isolated losses are held over
    assert seen(4.25, 4.29, "retreat", "ft_lost")
    assert m["contact_events"] >= 1


@pytest.mark.slow
def test_real_sensor_mode_host_stamps_taken_as_they_arrive(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sensor on its own clock (the emulator paced at 1 kHz, ft-node ``--stamp host``), a
    real-time plant, the controller ``--ft-sync arrival``: the samples are used as they come
    (the FT group stays fresh, no period waits for them), their age is reported."""
    import subprocess
    import sys

    monkeypatch.setenv("THEX_ZENOH_PORT", str(free_port(socket.SOCK_STREAM)))
    p1, p2, rport = free_port(), free_port(), free_port()
    procs.start(
        [sys.executable, "-m", "bridge.ft.rdt_emulator", "--port", str(rport), "--source", "constant:0.2,0,0"]
    )
    procs.start(
        cli(
            "ft-node",
            "--sensor",
            f"netft:127.0.0.1:{rport}",
            "--counts-per-force",
            "1000000",
            "--counts-per-torque",
            "1000000",
            "--quiet",
        )
    )
    args = ["--task", "unconstrained", "--duration", "1.0"]
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--exit-after-flight",
            "--quiet",
            "--clock",
            "realtime",
            *args,
        )
    )
    events = tmp_path / "ctrl.events.jsonl"
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--ft",
            "zenoh",
            "--ft-sync",
            "arrival",
            "--out",
            str(tmp_path),
            "--no-plots",
            "--quiet",
            "--events",
            str(events),
            *args,
        )
    )
    out, _ = ctrl.communicate(timeout=120)
    assert ctrl.returncode == 0, out
    try:
        plant.wait(timeout=20)
    except subprocess.TimeoutExpired:
        pass
    assert "FT sample age at arrival (host clock): median" in out
    stats = [e for e in read_events(events) if e["ev"] == "stats"][-1]
    z = stats["zenoh"]["rt/thex/ft/wrench"]
    # 1 s of real time at 1 kHz: how many samples arrive depends on the machine's load (488 of
    # 1000 on a loaded 2-core machine); the test is that they are taken, not how fast
    assert z["accepted"] > 100 and not z["rejected"]
    assert read_metrics(tmp_path)["steps"] > 100
