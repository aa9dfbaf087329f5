"""``thex-sitl hil-check`` against ``thex-sitl plant`` standing in for a flight controller on a
serial port (a pty pair), and its signing detection on signed frames."""

from __future__ import annotations

import re
import time

import pytest
from bridge_helpers import Procs, cli, pty_pair

from bridge.controller.hilcheck import signing_state
from bridge.mavlink import dialect
from bridge.mavlink.link import free_port

pytestmark = pytest.mark.mavlink

CHECKS = (
    "heartbeat",
    "identity",
    "rate HIGHRES_IMU",
    "rate ODOMETRY",
    "rate ESC_STATUS",
    "rate FT_SAMPLE",
    "latency",
    "packet loss",
    "FT stream",
    "signing",
    "shadow run",
)


def _rows(out: str) -> dict[str, tuple[str, str]]:
    rows = {}
    for name in CHECKS:
        m = re.search(rf"^{re.escape(name)}\s+(PASS|FAIL)\s+(.*)$", out, re.M)
        assert m is not None, (name, out)
        rows[name] = (m.group(1), m.group(2))
    return rows


def _hil(procs: Procs, plant_extra: list[str], check_extra: list[str]) -> tuple[int, str]:
    dev_plant, dev_check, stop = pty_pair()
    try:
        # real time: the plant stands in for a real autopilot, whose clock runs while disarmed
        procs.start(
            cli(
                "plant",
                "--link",
                f"serial:{dev_plant}:921600",
                "--quiet",
                "--clock",
                "realtime",
                *plant_extra,
            )
        )
        chk = procs.start(
            cli(
                "hil-check",
                "--connect",
                f"serial:{dev_check}:921600",
                "--duration",
                "1.5",
                "--rate",
                "200",
                # a loaded CI machine can stall a process for 0.1 s: the test
                # checks the FT logic, not this machine's scheduler
                "--max-gap",
                "1.0",
                "--min-rate",
                "0.5",
                *check_extra,
            )
        )
        out, _ = chk.communicate(timeout=60)
    finally:
        stop.set()
    return chk.returncode, out


@pytest.mark.slow
def test_hil_check_passes_on_the_plant_over_a_pty(procs: Procs) -> None:
    rc, out = _hil(procs, [], ["--esc"])
    rows = _rows(out)
    assert rc == 0, out
    assert all(r[0] == "PASS" for r in rows.values()), out
    assert "HEXAROTOR, PX4" in rows["heartbeat"][1] and "disarmed" in rows["heartbeat"][1]
    assert rows["identity"][1].startswith("sw 1.16.0")
    for n in ("HIGHRES_IMU", "ODOMETRY", "ESC_STATUS", "FT_SAMPLE"):
        hz = float(re.search(r"achieved ([\d.]+) Hz", rows[f"rate {n}"][1]).group(1))  # type: ignore[union-attr]
        # 200 Hz requested (default 50 Hz): honoured and not exceeded. The lower bound leaves
        # room for a loaded CI machine that stalls the real-time plant now and then.
        assert 140.0 <= hz <= 215.0, (n, hz)
    assert rows["signing"][1].startswith("unsigned")
    steps = re.search(r"(\d+)/(\d+) steps", rows["shadow run"][1])
    assert steps is not None and int(steps.group(2)) == 300  # 1.5 s at 200 Hz
    assert "hil-check: PASS (11/11 passed)" in out


@pytest.mark.slow
@pytest.mark.zenoh
def test_hil_check_fails_the_missing_ft_stream_only(procs: Procs, monkeypatch: pytest.MonkeyPatch) -> None:
    # FT published on Zenoh only: the autopilot ACKs the FT_SAMPLE rate but never sends it
    monkeypatch.setenv("THEX_ZENOH_PORT", str(free_port(1)))
    rc, out = _hil(procs, ["--ft", "zenoh"], ["--esc"])
    rows = _rows(out)
    assert rc == 1, out
    failed = {n for n, r in rows.items() if r[0] == "FAIL"}
    assert failed == {"rate FT_SAMPLE", "FT stream"}, out
    assert "no FT_SAMPLE samples" in rows["FT stream"][1]
    assert "hil-check: FAIL (9/11 passed; failed: rate FT_SAMPLE, FT stream)" in out


def test_signing_state_reads_the_frame_header() -> None:
    d = dialect.load()
    tx, rx = d.MAVLink(None, 1, 1), d.MAVLink(None, 1, 1)
    tx.signing.secret_key = bytes(range(32))
    tx.signing.sign_outgoing = True
    tx.signing.link_id = 0
    tx.signing.timestamp = 1
    hb = d.MAVLink_heartbeat_message(13, 12, 29, 0, 3, 3)
    signed = rx.parse_buffer(hb.pack(tx))
    tx.signing.sign_outgoing = False
    unsigned = rx.parse_buffer(hb.pack(tx))
    assert signed is not None and unsigned is not None
    # the receiver has no key: the signature is not verified, but the header says signed
    assert signed[0]._header.incompat_flags & 1 == 1 and not signed[0]._signed
    assert unsigned[0]._header.incompat_flags & 1 == 0
    assert signing_state(5, 0) == (True, "signed (5 frames)")
    assert signing_state(0, 5)[0] and signing_state(0, 5)[1].startswith("unsigned")
    assert signing_state(3, 2)[0] is False


def test_a_message_that_precedes_the_ack_in_an_earlier_datagram_is_kept() -> None:
    """A real PX4 over UDP sent AUTOPILOT_VERSION one datagram before the COMMAND_ACK of its
    request: the wait for the ACK must keep it for the wait that follows."""
    import socket

    from bridge.controller.hilcheck import Probe
    from bridge.mavlink import dialect
    from bridge.mavlink.link import free_port

    port = free_port()
    probe = Probe(f"udpin:127.0.0.1:{port}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        d = dialect.load()
        mav = d.MAVLink(None, srcSystem=1, srcComponent=1)
        av = d.MAVLink_autopilot_version_message(4, 0x011000FF, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)
        ack = d.MAVLink_command_ack_message(512, 0, 0, 0, 255, 190)
        import threading

        t_ask = time.monotonic()
        tx.sendto(av.pack(mav), ("127.0.0.1", port))
        late = threading.Timer(0.3, lambda: tx.sendto(ack.pack(mav), ("127.0.0.1", port)))
        late.start()  # the ACK comes while the wait has already pumped AUTOPILOT_VERSION
        assert probe.wait("COMMAND_ACK", 2.0) is not None
        late.join()
        got = probe.wait("AUTOPILOT_VERSION", 0.5, since=t_ask)
        assert got is not None and got.flight_sw_version == 0x011000FF
        assert probe.wait("AUTOPILOT_VERSION", 0.2, since=t_ask) is None  # taken once
        assert probe.wait("COMMAND_ACK", 0.2, since=time.monotonic()) is None  # only to ``since``
    finally:
        tx.close()
        probe.close()
