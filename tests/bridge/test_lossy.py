"""Packet loss and outages between controller and plant through ``tests/bridge/lossy.py`` (UDP loopback).

Topology: plant ``udp:127.0.0.1:P1:R`` → relay ``--listen 127.0.0.1:R --forward 127.0.0.1:P2``
→ controller ``udp:127.0.0.1:P2``. The relay starts dropping when the plant has armed
(``--wait-signal`` + SIGUSR1), so the pre-flight handshake is not what is tested. Lockstep clock:
a lost setpoint or a lost telemetry datagram costs a resend after ``--resend-timeout`` (same
``seq``: no extra step), so the flight itself is unchanged and only the wall time grows; a
total outage longer than COM_OF_LOSS_T makes the plant take its offboard-loss failsafe.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics, wait_event

from bridge.loop import run_wire
from bridge.mavlink import dialect
from bridge.mavlink.link import free_port
from bridge.mavlink.record import events_path_for, read_events, read_tlog
from thex_sitl.sim.spec import RunSpec

pytestmark = pytest.mark.mavlink

MODE_POSITION = 3 << 16
RESEND_S = "0.02"
LOSSY = Path(__file__).with_name("lossy.py")  # the relay: test tooling, run as a script
_REF: dict[float, dict[str, Any]] = {}


def _reference(duration_s: float) -> dict[str, Any]:
    """The lossless flight (the in-process codec loop, as the fuzz test uses)."""
    if duration_s not in _REF:
        spec = RunSpec(task="unconstrained", level="jerk", duration_s=duration_s, seed=2)
        _REF[duration_s] = run_wire(spec, codec=True).metrics.to_dict()
    return _REF[duration_s]


class Flight:
    def __init__(
        self,
        procs: Procs,
        tmp_path: Path,
        relay_args: list[str],
        duration_s: float,
        plant_extra: tuple[str, ...] = (),
    ) -> None:
        p1, p2, r = free_port(), free_port(), free_port()
        self.tmp = tmp_path
        self.relay_stats = tmp_path / "relay.json"
        self.pt, self.ct = tmp_path / "plant.tlog", tmp_path / "ctrl.tlog"
        self.relay = procs.start(
            [
                sys.executable,
                str(LOSSY),
                "--listen",
                f"127.0.0.1:{r}",
                "--forward",
                f"127.0.0.1:{p2}",
                "--seed",
                "5",
                "--wait-signal",
                "--stats",
                str(self.relay_stats),
                *relay_args,
            ]
        )
        self.plant = procs.start(
            cli(
                "plant",
                "--link",
                f"udp:127.0.0.1:{p1}:{r}",
                "--quiet",
                "--task",
                "unconstrained",
                "--seed",
                "2",
                "--exit-after-flight",
                "--tlog",
                str(self.pt),
                *plant_extra,
            )
        )
        self.ctrl = procs.start(
            cli(
                "controller",
                "--connect",
                f"udp:127.0.0.1:{p2}",
                "--quiet",
                "--task",
                "unconstrained",
                "--seed",
                "2",
                "--duration",
                str(duration_s),
                "--no-plots",
                "--out",
                str(tmp_path),
                "--tlog",
                str(self.ct),
                "--resend-timeout",
                RESEND_S,
            )
        )
        self.armed = wait_event(events_path_for(self.pt), "arm", 40.0, armed=True)
        assert self.armed is not None, "the plant never armed"
        self.relay.send_signal(signal.SIGUSR1)  # the faults start now

    def finish(self, timeout_s: float = 60.0) -> tuple[str, dict[str, Any]]:
        try:
            out, _ = self.ctrl.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.ctrl.kill()
            out, _ = self.ctrl.communicate()
            raise AssertionError("controller did not finish: " + out) from None
        self.relay.send_signal(signal.SIGTERM)
        self.relay.wait(timeout=10)
        return out, json.loads(self.relay_stats.read_text())

    def ctrl_stats(self) -> dict[str, Any]:
        stats = read_events(events_path_for(self.ct))[-1]
        assert stats["ev"] == "stats"
        return stats


# (relay options, flight duration s, minimal resends per step)
CASES = {
    "loss_1pct": (["--loss", "0.01"], 1.0, 0.0),
    "loss_5pct": (["--loss", "0.05"], 1.0, 0.02),
    "loss_20pct": (["--loss", "0.20"], 0.5, 0.15),
    "bursts_50ms": (["--burst-ms", "50", "--burst-every-s", "0.2"], 1.0, 0.0),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_lockstep_flight_through_lossy_link_is_unchanged(procs: Procs, tmp_path: Path, case: str) -> None:
    relay_args, duration_s, min_resends_per_step = CASES[case]
    fl = Flight(procs, tmp_path, relay_args, duration_s)
    out, relay = fl.finish()
    assert fl.ctrl.returncode == 0, out
    fl.plant.wait(timeout=15)
    assert relay["activated"]
    dropped = relay["up_drop"] + relay["down_drop"]
    total = dropped + relay["up_fwd"] + relay["down_fwd"]
    assert dropped > 0 and total > 2000  # the fault was really injected
    if relay_args[0] == "--loss":
        loss = float(relay_args[1])
        # drops happen only after arming (the pre-flight traffic is forwarded untouched); a step
        # costs at least one datagram each way
        steps_ = round(duration_s * 1000)
        assert dropped / total < 1.6 * loss and dropped > 0.5 * loss * 2 * steps_, relay
    else:
        assert len(relay["bursts"]) >= 1

    got = read_metrics(tmp_path)
    steps = round(duration_s * 1000)
    assert got["steps"] == steps
    assert_same_flight(got, _reference(duration_s))  # exactly the lossless flight
    st = fl.ctrl_stats()
    assert st["resends"] >= max(1, min_resends_per_step * steps), st["resends"]
    pev = read_events(events_path_for(fl.pt))
    assert not [e for e in pev if e["ev"] == "fault"]  # no failsafe at these loss levels
    # every setpoint seq 1..N reached the plant, in order (resends repeat a seq)
    d = dialect.load()
    rx = d.MAVLink(None, 0, 0)
    seqs = []
    for _, frame in read_tlog(fl.pt):
        for m in rx.parse_buffer(frame) or []:
            if m.get_type() == "PROPELLER_SPEED_SETPOINT" and m.seq > 0:
                if not seqs or m.seq != seqs[-1]:
                    seqs.append(m.seq)
    # every setpoint arrives in order; the very last may be lost for good at high loss (the
    # flight is over: nothing waits for its telemetry, so it is never resent)
    assert seqs[: steps - 1] == list(range(1, steps))
    print(
        f"\n{case}: relay {relay['up_drop']}+{relay['down_drop']} dropped of {total}, "
        f"bursts {len(relay['bursts'])}, controller resends {st['resends']}"
    )


@pytest.mark.slow
def test_total_outage_longer_than_com_of_loss_t_triggers_offboard_failsafe(
    procs: Procs, tmp_path: Path
) -> None:
    # one 1.5 s total outage (both directions), starting 0.4 s after the plant armed
    fl = Flight(procs, tmp_path, ["--burst-ms", "1500", "--bursts", "1", "--burst-start-s", "0.4"], 2.0)
    ppath = events_path_for(fl.pt)
    fs = wait_event(ppath, "fault", 10.0)
    assert fs is not None and fs["fault"] == "offboard_loss" and fs["state"] == "failsafe"
    assert 1.0 <= fs["since_last_setpoint_s"] < 1.5
    assert fs["action"] == 0  # COM_OBL_RC_ACT default: Position
    assert wait_event(ppath, "mode", 5.0, mode="Position") is not None
    time.sleep(0.3)  # let the tlog flush the heartbeats that follow
    out, relay = fl.finish(timeout_s=60.0)
    assert len(relay["bursts"]) == 1
    ev = read_events(ppath)
    mode = next(e for e in ev if e["ev"] == "mode" and e["mode"] == "Position")
    assert mode["t"] >= fs["t"]
    # the plant's HEARTBEAT reports Position (custom_mode 3 << 16) and failsafe state from then
    d = dialect.load()
    rx = d.MAVLink(None, 0, 0)
    hbs = []
    for stamp, frame in read_tlog(fl.pt):
        for m in rx.parse_buffer(frame) or []:
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                hbs.append((stamp * 1e-6, m))
    after = [m for t, m in hbs if t >= fs["t"] - 1e-3]
    before = [m for t, m in hbs if t < fs["t"] - 0.05 and m.base_mode & 128]
    assert before and all(m.custom_mode == 6 << 16 for m in before)  # armed in offboard
    assert after and after[0].custom_mode == MODE_POSITION and after[0].system_status == 5
    # the controller notices the autopilot left offboard and stops instead of flying on
    cev = read_events(events_path_for(fl.ct))
    left = [e for e in cev if e["ev"] == "fault" and e.get("fault") == "left_offboard"]
    assert left and left[0]["custom_mode"] == MODE_POSITION
    assert fl.ctrl.returncode == 3  # results written; the autopilot ended the flight: exit 3
    assert "flight ended early" in out and "left offboard" in out
    print(
        f"\noutage: failsafe {fs['since_last_setpoint_s']} s after the last setpoint; "
        f"controller rc {fl.ctrl.returncode}: {out.strip().splitlines()[-2:]}"
    )


@pytest.mark.slow
def test_realtime_clock_lost_setpoints_hold_the_last_one_then_failsafe(procs: Procs, tmp_path: Path) -> None:
    """Real-time plant clock: a 1.5 s total outage 0.4 s after arming. While no setpoint
    arrives the plant keeps flying (its clock runs) on the last setpoint it received, for
    COM_OF_LOSS_T (1 s), then takes the offboard-loss failsafe (Position)."""
    fl = Flight(
        procs,
        tmp_path,
        ["--burst-ms", "1500", "--bursts", "1", "--burst-start-s", "0.4"],
        3.0,
        plant_extra=("--clock", "realtime"),
    )
    ppath = events_path_for(fl.pt)
    fs = wait_event(ppath, "fault", 15.0)
    assert fs is not None and fs["fault"] == "offboard_loss" and fs["state"] == "failsafe"
    assert 1.0 <= fs["since_last_setpoint_s"] < 1.5
    assert wait_event(ppath, "mode", 5.0, mode="Position") is not None
    time.sleep(0.3)  # let the tlog flush
    fl.finish(timeout_s=60.0)
    d = dialect.load()
    rx = d.MAVLink(None, 0, 0)
    setpoints, esc, imu = [], [], []
    for stamp, frame in read_tlog(fl.pt):
        for m in rx.parse_buffer(frame) or []:
            t = stamp * 1e-6
            if m.get_type() == "PROPELLER_SPEED_SETPOINT" and m.seq > 0:
                setpoints.append((t, list(m.omega)))
            elif m.get_type() == "ESC_STATUS" and m.index == 0:
                esc.append((t, list(m.rpm)))
            elif m.get_type() == "HIGHRES_IMU":
                imu.append((t, m.time_usec))
    t_fs = fs["t"]
    t_last, omega_last = max((s for s in setpoints if s[0] < t_fs), key=lambda s: s[0])
    assert t_fs - t_last >= 1.0  # the outage: no setpoint in the last second before the failsafe
    hold = [rpm for t, rpm in esc if t_last + 0.05 <= t <= t_fs - 0.01]
    want = [round(w * 60.0 / (2.0 * math.pi)) for w in omega_last[:4]]
    # the plant flew the whole hold on the last setpoint (ideal motors: speed = command)
    assert len(hold) > 100 and all(rpm == want for rpm in hold), (want, hold[:3])
    # ... with its clock running: about 1 s of simulated time passed during the hold
    sim = [u for t, u in imu if t_last <= t <= t_fs]
    assert (sim[-1] - sim[0]) * 1e-6 > 0.8
    print(
        f"\nrealtime hold: {len(hold)} ESC samples at the last setpoint over "
        f"{t_fs - t_last:.2f} s, {(sim[-1] - sim[0]) * 1e-6:.2f} s simulated, then failsafe"
    )


def test_messages_of_another_dialect_are_rejected_but_not_counted_as_lost() -> None:
    """A real PX4 sends messages our dialect lacks (EVENT 410, ESC_INFO 290, ...) on the same
    sequence: before this, each one showed as a lost message (1-3 thousand per flight)."""
    import socket
    import struct

    from bridge.mavlink.link import Endpoint

    port = free_port()
    ep = Endpoint(f"udpin:127.0.0.1:{port}", 255, 190)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = dialect.load().MAVLink(None, srcSystem=1, srcComponent=1)  # type: ignore[attr-defined]

        def unknown_frame(seq: int) -> bytes:  # a well-formed MAVLink 2 frame, msgid 60 000
            payload = b"\x01\x02\x03"
            header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, seq, 1, 1)
            return header + (60000).to_bytes(3, "little") + payload + b"\x00\x00"

        for seq in range(250, 256 + 6):  # across the wrap of the 8-bit sequence
            if seq % 2:
                tx.sendto(unknown_frame(seq % 256), ("127.0.0.1", port))
            else:
                mav.seq = seq % 256
                tx.sendto(mav.heartbeat_encode(13, 12, 0, 0, 0).pack(mav), ("127.0.0.1", port))
        got: list[object] = []
        deadline = time.monotonic() + 5.0
        while len(got) < 6 and time.monotonic() < deadline:
            got += ep.poll(0.1)
        assert len(got) == 6
        assert ep.stats.rejected == {"unknown_msg": 6}
        assert ep.stats.lost == 0
        tx.sendto(unknown_frame(10), ("127.0.0.1", port))  # 256+6 .. 265 missing: 4 lost
        while ep.stats.rejected["unknown_msg"] < 7 and time.monotonic() < deadline:
            ep.poll(0.1)
        assert ep.stats.lost == 4
    finally:
        tx.close()
        ep.close()
