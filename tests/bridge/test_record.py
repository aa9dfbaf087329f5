"""The flight record survives SIGKILL: both processes' .tlog (read with pymavlink) and event log
run up to the kill; killing the controller makes the plant take its offboard-loss failsafe
within COM_OF_LOSS_T, and the plant's record shows it."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from bridge_helpers import Procs, cli, wait_event

from bridge.mavlink import dialect
from bridge.mavlink.link import free_port
from bridge.mavlink.record import EventLog, Tlog, events_path_for, read_events, read_tlog


def test_records_are_flushed_on_a_bounded_interval(tmp_path: Path) -> None:
    tl, ev = Tlog(tmp_path / "a.tlog"), EventLog(tmp_path / "a.events.jsonl")
    tl.write(b"\xfd\x00\x00\x00\x00\x01\x01\x00\x00\x00\x00\x00")
    ev.write("x", n=1)
    time.sleep(0.12)
    tl.write(b"\xfd\x00\x00\x00\x01\x01\x01\x00\x00\x00\x00\x00")
    ev.write("y", v=float("nan"))  # NaN stays valid JSON
    # another reader sees both without close: the second write crossed the flush interval
    assert len(read_tlog(tmp_path / "a.tlog")) == 2
    assert [e["ev"] for e in read_events(tmp_path / "a.events.jsonl")] == ["x", "y"]
    tl.close()
    ev.close()
    assert events_path_for("d/flight.tlog") == Path("d/flight.events.jsonl")


@pytest.mark.mavlink
@pytest.mark.slow
def test_sigkill_leaves_readable_records_and_controller_loss_triggers_failsafe(
    procs: Procs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pymavlink import mavutil

    p1, p2 = free_port(), free_port()
    pt, ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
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
            "60",
            "--no-plots",
            "--tlog",
            str(ct),
        )
    )
    assert wait_event(events_path_for(pt), "arm", 30.0) is not None
    time.sleep(1.5)  # flying
    ctrl.send_signal(signal.SIGKILL)
    t_kill_ctrl = time.time()
    ctrl.wait(timeout=5)
    fs = wait_event(events_path_for(pt), "fault", 5.0)  # the plant outlives its controller
    time.sleep(0.3)
    plant.send_signal(signal.SIGKILL)
    t_kill_plant = time.time()
    plant.wait(timeout=5)

    # offboard-loss failsafe after COM_OF_LOSS_T = 1 s without setpoints, on the wall clock
    assert fs is not None and fs["fault"] == "offboard_loss" and fs["state"] == "failsafe"
    assert 1.0 <= fs["since_last_setpoint_s"] < 1.3
    assert 0.9 <= fs["t"] - t_kill_ctrl < 1.5  # the last setpoint left just before the kill
    pev = read_events(events_path_for(pt))
    assert any(e["ev"] == "mode" and e["mode"] == "Position" and e["t"] >= fs["t"] for e in pev)

    monkeypatch.setattr(mavutil, "mavlink", dialect.load())
    for path, t_kill in ((ct, t_kill_ctrl), (pt, t_kill_plant)):
        log = mavutil.mavlink_connection(str(path))
        n, last, seqs = 0, 0.0, []
        while (m := log.recv_match()) is not None:
            n += 1
            last = m._timestamp
            if m.get_type() == "PROPELLER_SPEED_SETPOINT" and m.seq > 0:
                seqs.append(m.seq)
        log.close()
        assert n > 1000, path
        assert t_kill - 0.5 < last <= t_kill + 0.05, (path, t_kill - last)
        # every setpoint of the flight is in both records, in order (lockstep: no gaps)
        assert seqs and sorted(set(seqs)) == list(range(1, max(seqs) + 1)), path
        ev = read_events(events_path_for(path))
        assert ev[0]["ev"] == "start" and t_kill - 0.5 < ev[-1]["t"] <= t_kill + 0.05, path
    cev = read_events(events_path_for(ct))
    qp = [e for e in cev if e["ev"] == "qp"]
    steps = sum(len(e["status"]) for e in qp)
    # every step's QP status and solve time up to ~0.2 s before the kill
    assert qp[0]["k0"] == 0 and steps == qp[-1]["k0"] + len(qp[-1]["status"])
    assert steps >= max(seqs) - 300 and all(s == 0 for e in qp for s in e["status"])
    assert all(0 < t < 1e5 for e in qp for t in e["solve_us"])
    assert json.dumps(cev)  # valid JSON throughout


def test_records_are_fsynced_at_the_stated_interval_and_at_close(tmp_path: Path, monkeypatch: Any) -> None:
    """Each record file has a syncer thread: what was flushed is fsync'd within
    ``fsync_interval_s``; nothing flushed, no fsync; ``close`` flushes and fsyncs."""
    import os

    from bridge.mavlink import record

    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr(record.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    ev = record.EventLog(tmp_path / "a.events.jsonl", flush_interval_s=0.0, fsync_interval_s=3600)
    assert ev.sync() is False and synced == []  # nothing flushed yet: nothing to sync
    ev.write("x", v=1)  # flush interval 0: flushed at once
    assert ev.sync() is True and synced == [ev.f.fileno()] and ev.fsyncs == 1
    assert ev.sync() is False  # nothing new
    ev.write("x", v=2)
    fd = ev.f.fileno()
    ev.close()  # the last line reaches the disk at close
    assert synced == [fd, fd] and record.read_events(ev.path)[-1]["v"] == 2
    # the background thread does it by itself at the interval
    tl = record.Tlog(tmp_path / "b.tlog", flush_interval_s=0.0, fsync_interval_s=0.02)
    tl.write(b"\xfd" + bytes(20))
    deadline = time.monotonic() + 10.0
    while tl.fsyncs == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert tl.fsyncs >= 1 and tl._syncer is not None and tl._syncer.is_alive()
    tl.close()
    assert not tl._syncer.is_alive() or tl._stop.is_set()
    assert record.FSYNC_INTERVAL_S == 1.0  # the interval the docs state
