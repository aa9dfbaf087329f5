"""The FT sensor path: RDT protocol and calibration (bad input named), the Net F/T driver and
the ft-node against the RDT emulator over real UDP, and the ft-node's command-line errors."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from bridge_helpers import cli, env

from bridge.ft import rdt
from bridge.ft.driver import NetFtDriver
from bridge.ft.node import FtNode, NodeOptions
from bridge.ft.rdt_emulator import RdtServer, csv_source, parse_fault, simulated_source

CAL = rdt.Calibration(1_000_000, 1_000_000)
RANGE = (100.0,) * 3 + (10.0,) * 3


# ---------------------------------------------------------------------- protocol
def test_request_and_record_round_trip_big_endian() -> None:
    req = rdt.encode_request(rdt.CMD_START_REALTIME, 0)
    assert req == bytes.fromhex("1234000200000000")
    assert rdt.decode_request(req) == (rdt.CMD_START_REALTIME, 0)
    rec = rdt.encode_record(7, 70, 0, (1, -2, 3, -4, 5, -6))
    assert len(rec) == 36 and rec[:4] == b"\x00\x00\x00\x07"
    assert rec[12:16] == b"\x00\x00\x00\x01" and rec[16:20] == b"\xff\xff\xff\xfe"
    r = rdt.decode_record(rec)
    assert (r.rdt_sequence, r.ft_sequence, r.status, r.counts) == (7, 70, 0, (1, -2, 3, -4, 5, -6))
    assert rdt.seq_delta(0xFFFF_FFFF, 1) == 2  # wraps


@pytest.mark.parametrize(
    ("buf", "text"),
    [
        (b"\x12\x34\x00\x02\x00\x00\x00", "7 bytes, expected 8"),
        (bytes.fromhex("4321000200000000"), "header 0x4321"),
        (bytes.fromhex("1234007700000000"), "unknown command 0x0077"),
    ],
)
def test_bad_requests_are_named(buf: bytes, text: str) -> None:
    with pytest.raises(rdt.RdtError, match=text):
        rdt.decode_request(buf)


def test_bad_record_length_is_named() -> None:
    with pytest.raises(rdt.RdtError, match="35 bytes, expected 36"):
        rdt.decode_record(b"\x00" * 35)


def test_counts_convert_with_the_calibration_units() -> None:
    cal = rdt.Calibration(1000.0, 2000.0, "lbf", "N-mm")
    ft = cal.to_SI((1000, 0, -500, 2000, 0, 0))
    assert ft[0] == pytest.approx(4.4482216152605) and ft[2] == pytest.approx(-2.22411080763)
    assert ft[3] == pytest.approx(1e-3)
    assert cal.to_SI(cal.to_counts(ft)) == pytest.approx(ft)
    n = rdt.Calibration(1e6, 1e6)
    assert n.to_SI(n.to_counts([2.5, 0, 0, 0, 0, 0]))[0] == 2.5


def test_calibration_from_xml_and_its_errors() -> None:
    xml = "<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000</cfgcpt><cfgfu>2</cfgfu><cfgtu>N-m</cfgtu></netft>"
    cal = rdt.parse_calibration_xml(xml)
    assert (cal.counts_per_force, cal.counts_per_torque, cal.force_units) == (1e6, 1e3, "N")
    assert rdt.parse_calibration_xml(rdt.calibration_xml(cal)) == cal
    with pytest.raises(rdt.RdtError, match="not XML"):
        rdt.parse_calibration_xml("<netft><cfgcpf>1")
    with pytest.raises(rdt.RdtError, match="missing element <cfgcpt>"):
        rdt.parse_calibration_xml("<netft><cfgcpf>1</cfgcpf><cfgfu>N</cfgfu><cfgtu>N-m</cfgtu></netft>")
    with pytest.raises(rdt.RdtError, match="<cfgcpf> is 'abc', not a number"):
        rdt.parse_calibration_xml(xml.replace("1000000", "abc"))
    with pytest.raises(rdt.RdtError, match="unknown force unit 'furlong'"):
        rdt.parse_calibration_xml(xml.replace("<cfgfu>2", "<cfgfu>furlong"))
    with pytest.raises(rdt.RdtError, match="counts_per_force must be a finite number > 0"):
        rdt.Calibration(0.0, 1.0)


def test_calibration_read_over_http_from_the_emulator() -> None:
    cal = rdt.Calibration(123456.0, 7890.0, "N", "N-mm")
    srv = RdtServer(cal, http_port=0)
    try:
        assert rdt.fetch_calibration("127.0.0.1", srv.http_port) == cal
    finally:
        srv.close()
    with pytest.raises(rdt.RdtError, match="cannot read the calibration"):
        rdt.fetch_calibration("127.0.0.1", srv.http_port, timeout_s=0.5)


def test_emulator_faults_and_sources_parse_or_say_why(tmp_path: Path) -> None:
    assert parse_fault("gap:1:2:3") == parse_fault("gap:1.0:2.0:3")
    assert parse_fault("status:0:1").arg == rdt.STATUS_ERROR
    for bad, text in (
        ("melt:0:1", "KIND one of"),
        ("stall:1:0", "T1 must be > T0"),
        ("saturate:0:1:9", "axis must be 0..5"),
        ("gap:0:1:x", "ARG"),
    ):
        with pytest.raises(ValueError, match=text):
            parse_fault(bad)
    assert simulated_source("constant:1,2,3")(0.5) == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    p = tmp_path / "w.csv"
    p.write_text("t_s,fx_N,fy_N,fz_N,tx_N_m,ty_N_m,tz_N_m\n0,1,0,0,0,0,0\n0.5,2,0,0,0,0,0\n")
    src = csv_source(str(p))
    assert src(0.2)[0] == 1.0 and src(0.7)[0] == 2.0 and src(1.1)[0] == 1.0  # held, looping
    p.write_text("t_s,fx_N\n0,1\n")
    with pytest.raises(ValueError, match="missing column"):
        csv_source(str(p))


# ---------------------------------------------------------------------- driver + node over UDP
class ListPublisher:
    def __init__(self) -> None:
        self.samples: list[tuple[float, tuple[float, ...]]] = []

    def publish(self, t_s: float, ft: tuple[float, ...]) -> None:
        self.samples.append((t_s, tuple(ft)))


def _serve(srv: RdtServer, n: int, dt: float = 1e-3, wrench=(2.5, 0, 0, 0, 0, 0.1)) -> None:
    assert srv.wait_client(5.0)
    for k in range(n):
        srv.serve(k * dt, wrench)
        time.sleep(0.0002)


def test_node_maps_gaps_status_errors_and_saturation() -> None:
    faults = tuple(
        parse_fault(f) for f in ("gap:0.010:0.020:2", "status:0.030:0.035", "saturate:0.040:0.045:1")
    )
    srv = RdtServer(CAL, faults=faults, range_SI=RANGE)
    drv = NetFtDriver("127.0.0.1", CAL, srv.port, range_SI=RANGE)
    pub = ListPublisher()
    node = FtNode(drv, pub, NodeOptions(stamp="sequence", range_SI=RANGE, quiet=True, stall_timeout_s=0.3))
    drv.open()
    t = threading.Thread(target=_serve, args=(srv, 60))
    t.start()
    try:
        while drv.records < 55:  # 60 served, 5 lost in the gap
            s = drv.read(2.0)
            assert s is not None
            node.handle(s)
    finally:
        t.join()
        drv.close()
        srv.close()
    st = node.stats
    assert st.lost == 5 and drv.lost == 5  # every 2nd record of 10 ms
    assert st.status_error == 5
    assert st.saturated == 5
    sat = [ft for ts, ft in pub.samples if 0.040 <= ts < 0.045 - 1e-9]
    assert len(sat) == 5 and all(ft[1] == 100.0 and ft[0] == 2.5 for ft in sat)
    ok = [ft for ts, ft in pub.samples if ts < 0.010]
    assert ok[0] == (2.5, 0.0, 0.0, 0.0, 0.0, 0.1)
    assert [round(ts * 7000) for ts, _ in pub.samples[:3]] == [0, 7, 14]  # sequence stamps
    assert srv.requests["start"] == 1


def test_driver_skips_malformed_datagrams_and_counts_them() -> None:
    srv = RdtServer(CAL)
    drv = NetFtDriver("127.0.0.1", CAL, srv.port)
    drv.open()
    try:
        assert srv.wait_client(5.0)
        (client,) = srv.clients
        srv.sock.sendto(b"\x00" * 20, client)
        srv.serve(0.0, (1.0, 0, 0, 0, 0, 0))
        s = drv.read(2.0)
        assert s is not None and s.ft_S[0] == 1.0 and drv.malformed == 1
        assert drv.read(0.05) is None  # nothing more: a timeout, not an error
    finally:
        drv.close()
        srv.close()


def test_driver_refuses_records_that_go_back_then_follows_a_restarted_sequence() -> None:
    from bridge.ft.driver import RESYNC_AFTER

    drv = NetFtDriver("127.0.0.1", CAL)

    def feed(seq: int) -> object:
        return drv._sample(rdt.RdtRecord(seq, seq, 0, (0,) * 6), 0.0, 0)

    assert feed(100) is not None and feed(103).lost_before == 2  # type: ignore[union-attr]
    assert feed(102) is None and feed(103) is None  # back, repeat
    got = [feed(s) for s in range(1, RESYNC_AFTER + 2)]  # the sensor started over at 1
    assert all(g is None for g in got[: RESYNC_AFTER - 3])
    assert got[RESYNC_AFTER - 3] is not None and got[-1].lost_before == 0  # type: ignore[union-attr]
    assert drv.out_of_order == RESYNC_AFTER and drv.lost == 2
    drv.restart()  # after a stall: the new stream is taken as it comes
    assert feed(7) is not None


def test_set_bias_zeroes_the_current_reading() -> None:
    srv = RdtServer(CAL)
    drv = NetFtDriver("127.0.0.1", CAL, srv.port, bias_on_open=False)
    drv.open()
    try:
        assert srv.wait_client(5.0)
        srv.serve(0.0, (1.5, 0, 0, 0, 0, 0))
        assert drv.read(2.0).ft_S[0] == 1.5
        drv.set_bias()
        time.sleep(0.05)
        srv.serve(0.001, (2.0, 0, 0, 0, 0, 0))
        assert drv.read(2.0).ft_S[0] == pytest.approx(0.5)
    finally:
        drv.close()
        srv.close()


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--sensor", "serial:/dev/ttyUSB0"], "netft:HOST[:PORT]"),
        (["--sensor", "netft:127.0.0.1:1", "--counts-per-force", "1000"], "give both"),
        (
            [
                "--sensor",
                "netft:127.0.0.1:1",
                "--counts-per-force",
                "1",
                "--counts-per-torque",
                "1",
                "--force-units",
                "stone",
            ],
            "unknown force unit 'stone'",
        ),
        (["--sensor", "netft:127.0.0.1:x"], "PORT must be an integer"),
    ],
)
def test_ft_node_input_errors_are_one_line(
    args: list[str], text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from bridge.ft.node import main
    from thex_sitl.cli import build_parser

    assert main(build_parser().parse_args(["ft-node", *args])) == 2
    err = capsys.readouterr().err
    assert err.startswith("thex-sitl ft-node: error:") and text in err and err.count("\n") == 1


@pytest.mark.slow
def test_ft_node_process_refuses_a_zenoh_port_in_use() -> None:
    """A listener already on the port (another FT node): exit 2, one line, no traceback."""
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    e = env()
    e["THEX_ZENOH_PORT"] = str(taken.getsockname()[1])
    try:
        r = subprocess.run(
            cli(
                "ft-node",
                "--sensor",
                "netft:127.0.0.1:1",
                "--counts-per-force",
                "1",
                "--counts-per-torque",
                "1",
            ),
            env=e,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        taken.close()
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cannot open the Zenoh session" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_ft_node_process_publishes_on_zenoh(tmp_path: Path) -> None:
    """RDT emulator (its own process, HTTP calibration) → ft-node process → Zenoh → FtSubscriber."""
    import os

    from bridge.mavlink.link import free_port
    from bridge.zenoh.ft import FtSubscriber

    rport, hport, zport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    e = env()
    e["THEX_ZENOH_PORT"] = str(zport)
    emu = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridge.ft.rdt_emulator",
            "--port",
            str(rport),
            "--http-port",
            str(hport),
            "--source",
            "constant:1.25,0,-2",
            "--counts-per-force",
            "1000",
            "--counts-per-torque",
            "1000",
        ],
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    stats = tmp_path / "stats.json"
    node = subprocess.Popen(
        cli(
            "ft-node",
            "--sensor",
            f"netft:127.0.0.1:{rport}",
            "--calibration-port",
            str(hport),
            "--stats",
            str(stats),
        ),
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    os.environ["THEX_ZENOH_PORT"] = str(zport)
    sub = None
    try:
        sub = FtSubscriber()
        got = []
        deadline = time.monotonic() + 60
        while len(got) < 200 and time.monotonic() < deadline:
            try:
                got.append(sub.queue.get(timeout=1.0))
            except Exception:
                assert node.poll() is None and emu.poll() is None
    finally:
        del os.environ["THEX_ZENOH_PORT"]
        node.terminate()
        out, _ = node.communicate(timeout=20)
        emu.terminate()
        emu.communicate(timeout=10)
        if sub is not None:
            sub.close()
    assert len(got) >= 200, out
    assert got[-1][1] == (1.25, 0.0, -2.0, 0.0, 0.0, 0.0)
    assert "calibration 1000 counts/N" in out and "published at" in out
    s = json.loads(stats.read_text())
    assert s["published"] >= 200 and s["rate_hz"] > 100 and s["latency_median_us"] > 0


def test_status_bits_as_the_axia_manual_gives_them() -> None:
    """Bit 31 comes with every error bit; 30/27 say saturated; 28, 16, 3 are informational."""
    from bridge.ft.driver import NetFtDriver

    drv = NetFtDriver("127.0.0.1", rdt.Calibration(1e6, 1e6))
    seq = iter(range(1, 100))

    def verdict(status: int) -> tuple[bool, bool]:
        n = next(seq)
        s = drv._sample(rdt.decode_record(rdt.encode_record(n, n, status, (0,) * 6)), 0.0, 0)
        assert s is not None
        return s.error is not None, bool(s.saturated)

    assert verdict(0x0000_0000) == (False, False)
    assert verdict(0xC000_0000) == (False, True)  # F/T out of range
    assert verdict(0x8800_0000) == (False, True)  # gage out of range
    assert verdict(0x8000_0001) == (True, False)  # temperature
    assert verdict(0x8000_0000) == (True, False)  # an error no other bit names
    assert verdict(0x0000_0008) == (False, False)  # busy
    assert verdict(0x1001_0000) == (False, False)  # simulated error, monitor latched
