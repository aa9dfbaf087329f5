"""Telemetry timeouts across real processes: a stream stops mid-flight, the controller's
supervisor walks its timeout tiers for that group and recovers when the stream returns.

Real-time clock (a lockstep simulator would simply wait for the missing sample). A third party
on a second plant link turns ODOMETRY off and on with MAV_CMD_SET_MESSAGE_INTERVAL, as a
misconfigured ground station could (1.5 s of wall time).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from bridge_helpers import Procs, cli

from bridge.controller.hilcheck import Probe
from bridge.mavlink.link import free_port
from bridge.mavlink.record import events_path_for, read_events

pytestmark = pytest.mark.mavlink

ODOMETRY = 331


def _supervisor_events(path: Path) -> list[tuple[float, str, str]]:
    return [tuple(e["event"]) for e in read_events(path) if e["ev"] == "supervisor"]  # type: ignore[misc]


@pytest.mark.slow
def test_pose_stream_lost_in_flight_walks_the_tiers_and_recovers(procs: Procs, tmp_path: Path) -> None:
    p1, p2, p3, p4 = (free_port() for _ in range(4))
    pt, ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
    procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--link",
            f"udp:127.0.0.1:{p3}:{p4}",
            "--clock",
            "realtime",
            "--quiet",
            "--task",
            "unconstrained",
            "--exit-after-flight",
            "--tlog",
            str(pt),
        )
    )
    ctrl = procs.start(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--duration",
            "5.0",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--tlog",
            str(ct),
        )
    )
    gcs = Probe(f"udp:127.0.0.1:{p4}")
    try:
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline:
            gcs.pump(0.05)
            if events_path_for(pt).exists() and any(
                e["ev"] == "arm" and e.get("armed") for e in read_events(events_path_for(pt))
            ):
                break
        else:
            pytest.fail("the plant was never armed")
        time.sleep(0.5)
        assert gcs.command(511, ODOMETRY, -1) == 0  # pose stream off ...
        t_off = time.monotonic()
        while time.monotonic() < t_off + 1.5:  # > 0.5 s of simulated time even if the plant lags
            gcs.pump(0.01)
        assert gcs.command(511, ODOMETRY, 1000) == 0  # ... and back at 1 kHz after 1.5 s
        out, _ = ctrl.communicate(timeout=60)
    finally:
        gcs.close()
    assert ctrl.returncode == 0, out
    events = _supervisor_events(events_path_for(ct))
    pose = [state for _, group, state in events if group == "pose"]
    # hold (predict) for 5 periods — skipped when the real-time loop falls more than 5 periods
    # behind in one step — then degraded, the safe action 0.5 s after the last pose, and back
    first = [x for x in pose if x != "hold"][:3]
    assert first == ["degraded", "safe", "ok"], [e for e in events if e[1] != "qp_over_budget"]
    assert pose[0] in ("hold", "degraded")
    t = {}
    for t_, group, state in events:
        if group == "pose":
            t.setdefault(state, t_)
    start = t.get("hold", t["degraded"])
    # by the measurement clock: safe 0.5 s after the stream stopped, ok once it is back (1.5 s of
    # wall time, longer in simulated time when a loaded machine makes the real-time plant lag)
    # (the first event can come late when the loop lags, so only an upper bound here; the exact
    # tier times are asserted in-process in tests/sim/test_faults.py)
    assert 0.0 < t["safe"] - start <= 0.6
    assert t["ok"] > t["safe"]
