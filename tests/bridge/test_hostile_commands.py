"""Well-formed but hostile input from real peers (docs/reliability.md "Hostile commands"): the
plant answers a ground station's commands, parameter writes and setpoints with NaN, inf,
negative or out-of-enum values as a PX4 does (DENIED / UNSUPPORTED / FAILED + STATUSTEXT, the
current value echoed for a parameter), never exits, and notes every refusal in its record; a
property-based semantic fuzz (hypothesis) of both receivers during a lockstep SITL flight leaves
the flight equal to the undisturbed one. The long run (≥ 10⁴ frames per receiver) is
``python benchmarks/semantic_fuzz.py``."""

from __future__ import annotations

import math
import socket
import struct
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from bridge_helpers import Procs, assert_same_flight, cli, read_metrics, wait_event
from hostile_frames import GCS, PLANT, controller_frame, plant_frame
from hypothesis import HealthCheck, Phase, given, settings

from bridge.controller.hilcheck import Probe
from bridge.loop import run_wire
from bridge.mavlink import dialect
from bridge.mavlink.link import free_port
from bridge.mavlink.record import read_events
from thex_sitl.sim.spec import RunSpec

pytestmark = pytest.mark.mavlink

NAN, INF = math.nan, math.inf


@pytest.fixture
def gcs(procs: Procs, tmp_path: Path) -> Iterator[tuple[Probe, Path]]:
    p1, p2 = free_port(), free_port()
    events = tmp_path / "plant.events.jsonl"
    procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--quiet",
            "--task",
            "unconstrained",
            "--events",
            str(events),
        )
    )
    probe = Probe(f"udp:127.0.0.1:{p2}")
    try:
        assert probe.wait("HEARTBEAT", 30.0) is not None
        yield probe, events
    finally:
        probe.close()


def _param(g: Probe, name: bytes, value: float, ptype: int = 9) -> float:
    g.ep.send(g.d.MAVLink_param_set_message(1, 1, name, value, ptype))
    m = g.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == name.decode())
    assert m is not None, name
    return float(m.param_value)


@pytest.mark.slow
def test_hostile_commands_are_answered_as_px4_and_never_end_the_plant(
    procs: Procs, gcs: tuple[Probe, Path]
) -> None:
    g, events = gcs
    plant = procs.procs[0]
    g.records.clear()
    g.recording = True
    cases = [  # (command, params, MAV_RESULT): the packets and their neighbours
        ((400, NAN), 3),
        ((400, INF), 3),
        ((400, 2), 3),
        ((400, -1), 3),
        ((176, 1, NAN, 0), 2),
        ((176, 1, 6, NAN), 2),
        ((176, INF, 6, 0), 2),
        ((176, 1, 300, 0), 2),
        ((176, 1, 1, 0), 3),
        ((176, 0, 6, 0), 3),  # manual; no custom bit
        ((511, NAN, 1000), 4),
        ((511, 105, NAN), 2),
        ((511, 105, -7), 2),
        ((511, 1e30, 0), 4),
        ((510, INF), 4),
        ((510, -INF), 4),
        ((512, NAN), 4),
    ]
    for (cmd, *params), want in cases:
        assert g.command(cmd, *params) == want, (cmd, params)
    assert plant.poll() is None
    texts = [m.text for _, m in g.records["STATUSTEXT"]]  # the first 10 a second (a flood's are
    assert any(t.startswith("Unsupported ARM_DISARM param: nan") for t in texts), texts  # dropped)
    # NaN is no disarm and no arm: the vehicle is still disarmed, in Hold
    hb = g.wait("HEARTBEAT", 2.0, lambda m: m.get_srcComponent() == 1)
    assert hb is not None and not hb.base_mode & 128
    # parameters: NaN, negative, inf refused, the current value echoed; a valid one is taken
    for bad in (NAN, -5.0, INF, 61.0):
        assert _param(g, b"COM_OF_LOSS_T", bad) == 1.0
    assert _param(g, b"COM_OF_LOSS_T", 2.5) == 2.5
    bits = float(struct.unpack("<f", struct.pack("<i", 9))[0])  # COM_OBL_RC_ACT 9: no such action
    assert _param(g, b"COM_OBL_RC_ACT", bits, 6) == float(struct.unpack("<f", struct.pack("<i", 0))[0])
    # the SET_MODE message is DO_SET_MODE to a PX4: acked as command 176
    g.ep.send(g.d.MAVLink_set_mode_message(1, 1, 99 << 16))
    ack = g.wait("COMMAND_ACK", 2.0, lambda m: m.command == 176)
    assert ack is not None and ack.result == 3
    assert plant.poll() is None
    # every refusal is in the flight record with its sender and reason
    assert wait_event(events, "reject", 5.0, reason="param_out_of_range") is not None
    time.sleep(0.3)
    rej = [e for e in read_events(events) if e["ev"] == "reject"]
    reasons = Counter(e["reason"] for e in rej)
    n_modes = sum(1 for (cmd, *_), _ in cases if cmd == 176)
    assert reasons["command_refused"] == len(cases) - n_modes
    assert reasons["mode_refused"] == n_modes + 1  # and the SET_MODE message
    assert reasons["param_out_of_range"] == 5
    assert all(e["src"] == [255, 190] for e in rej)


def _send(sock: socket.socket, port: int, mav: object, msg: object) -> None:
    sock.sendto(bytes(msg.pack(mav)), ("127.0.0.1", port))  # type: ignore[attr-defined]


N_EXAMPLES = 600  # per receiver, a few seconds each; benchmarks/semantic_fuzz.py runs ≥ 10⁴


@pytest.mark.slow
def test_semantic_fuzz_of_both_receivers_during_a_flight(procs: Procs, tmp_path: Path) -> None:
    spec = RunSpec(task="unconstrained", level="jerk", duration_s=15.0, seed=2)
    p1, p2, p3, p4 = (free_port() for _ in range(4))
    pt = tmp_path / "plant.tlog"
    plant = procs.start(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--link",
            f"udp:127.0.0.1:{p3}:{p4}",
            "--quiet",
            "--task",
            spec.task,
            "--seed",
            "2",
            "--exit-after-flight",
            "--real-time",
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
            spec.task,
            "--seed",
            "2",
            "--duration",
            "15",
            "--no-plots",
            "--out",
            str(tmp_path),
        )
    )
    ev_path = tmp_path / "plant.events.jsonl"
    assert wait_event(ev_path, "arm", 90.0, armed=True) is not None
    d = dialect.load()
    as_gcs = d.MAVLink(None, *GCS)
    as_plant = d.MAVLink(None, *PLANT)
    as_foreign = d.MAVLink(None, *GCS)
    to_plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_plant.bind(("127.0.0.1", p4))  # where the plant's GCS link streams
    to_plant.setblocking(False)
    to_ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_ctrl.bind(("127.0.0.1", 0))
    to_ctrl.setblocking(False)
    sent: Counter[str] = Counter()

    def drain() -> None:
        for s in (to_plant, to_ctrl):
            try:
                while True:
                    s.recv(65536)
            except BlockingIOError:
                pass

    common = settings(
        max_examples=N_EXAMPLES,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )

    @common
    @given(frame=plant_frame(d))
    def fuzz_plant(frame: tuple[str, object]) -> None:
        kind, msg = frame
        _send(to_plant, p3, as_gcs, msg)
        sent["plant " + kind] += 1
        drain()
        time.sleep(0.002)
        assert plant.poll() is None

    @common
    @given(frame=controller_frame(d))
    def fuzz_controller(frame: tuple[tuple[int, int], str, object]) -> None:
        ids, kind, msg = frame
        _send(to_ctrl, p2, as_plant if ids == PLANT else as_foreign, msg)
        sent["controller " + kind] += 1
        drain()
        time.sleep(0.002)
        assert ctrl.poll() is None

    fuzz_plant()
    fuzz_controller()
    out, _ = ctrl.communicate(timeout=180)
    plant_out, _ = plant.communicate(timeout=20)
    to_plant.close()
    to_ctrl.close()
    assert ctrl.returncode == 0 and plant.returncode == 0, out + plant_out
    assert "Traceback" not in out + plant_out
    # the flight is the undisturbed one
    assert_same_flight(read_metrics(tmp_path), run_wire(spec, codec=True).metrics.to_dict())
    # every hostile frame the plant received from the GCS is refused, with a record each
    ev = read_events(ev_path)
    stats = ev[-1]
    assert stats["ev"] == "stats"
    gcs_link = stats["links"][1]
    from_gcs = [e for e in ev if e["ev"] == "reject" and e.get("src") == [255, 190]]
    n_plant = sum(v for k, v in sent.items() if k.startswith("plant "))
    assert n_plant == N_EXAMPLES
    assert len(from_gcs) == gcs_link["rx_msgs"] and gcs_link["rx_msgs"] >= 0.9 * n_plant
    assert not any(e["ev"] == "fault" for e in ev)
    print(
        f"\nsent {dict(sorted(sent.items()))}; plant refusals "
        f"{dict(Counter(e['reason'] for e in from_gcs))}; links {stats['links']}"
    )
