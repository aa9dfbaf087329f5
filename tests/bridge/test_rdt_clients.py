"""The RDT emulator (``python -m bridge.ft.rdt_emulator``) read by third-party clients from PyPI:
``pynetft`` (ATI's netftapi2.xml layout, calibration, RDT streaming) and ``NetFT`` (RDT with a
sample count: its one-sample read); buffered streaming, stop, bad requests, ``--help``."""

from __future__ import annotations

import itertools
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
from bridge_helpers import env

from bridge.ft import rdt
from bridge.ft.rdt_emulator import simulated_source
from bridge.mavlink.link import free_port

CPF, CPT = 1234567.0, 7654321.0  # counts per N, per N·m: not representable in 6 digits
WRENCH = (1.5, -2.25, 10.0, 0.125, -0.3, 0.07)


@pytest.fixture
def emulator() -> Iterator[tuple[int, int, subprocess.Popen[str]]]:
    rport, hport = free_port(), free_port(socket.SOCK_STREAM)
    src = "constant:" + ",".join(repr(x) for x in WRENCH)
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridge.ft.rdt_emulator",
            "--port",
            str(rport),
            "--http-port",
            str(hport),
            "--source",
            src,
            "--rate",
            "500",
            "--counts-per-force",
            repr(CPF),
            "--counts-per-torque",
            repr(CPT),
            "--rdt-buffer",
            "8",
        ],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert p.stdout is not None
    line = p.stdout.readline()
    assert "waiting for a client" in line, line
    try:
        yield rport, hport, p
    finally:
        if p.poll() is None:
            p.terminate()
        p.communicate(timeout=10)


def _counts() -> tuple[int, ...]:
    return rdt.Calibration(CPF, CPT).to_counts(WRENCH)


@pytest.mark.slow
def test_pynetft_reads_the_calibration_and_values_exactly(
    emulator: tuple[int, int, subprocess.Popen[str]],
) -> None:
    from pynetft import Client, Config, ForceUnit, TorqueUnit

    rport, hport, _ = emulator
    with Client(
        Config(
            sensor_host="127.0.0.1",
            rdt_port=rport,
            http_port=hport,
            configuration_timeout=5.0,
            configuration_connect_timeout=5.0,
            receive_timeout=1.0,
        )
    ) as c:
        assert c.wait_for_first_sample(20.0), c.health().last_error
        s = c.latest_sample()
        h = c.health()
    assert s is not None
    cfg = h.sensor_configuration
    assert cfg is not None and "Net F/T" in cfg.product_name
    cal = cfg.calibration
    assert (cal.counts_per_force_unit, cal.counts_per_torque_unit) == (CPF, CPT)  # exact
    assert (cal.force_unit, cal.torque_unit) == (ForceUnit.NEWTON, TorqueUnit.NEWTON_METER)
    counts = _counts()
    assert s.raw_wrench == counts
    assert s.force == tuple(c / CPF for c in counts[:3])
    assert s.torque == tuple(c / CPT for c in counts[3:])
    assert s.wrench == pytest.approx(WRENCH, abs=1e-6)  # the rounding to counts only


def _netft(port: int):  # type: ignore[no-untyped-def]
    from NetFT import Sensor

    s = Sensor("127.0.0.1")  # NetFT connects to port 49152: point its socket at ours
    s.port = port
    s.sock.connect(("127.0.0.1", port))
    s.sock.settimeout(5.0)
    return s


def _silent(sock: socket.socket, seconds: float = 0.3) -> bool:
    sock.settimeout(seconds)
    try:
        sock.recv(1024)
        return False
    except TimeoutError:
        return True


@pytest.mark.slow
def test_netft_one_sample_and_n_samples_honour_the_sample_count(
    emulator: tuple[int, int, subprocess.Popen[str]],
) -> None:
    rport, _, _ = emulator
    s = _netft(rport)
    assert s.getMeasurement() == list(_counts())  # NetFT gives raw counts
    assert _silent(s.sock)  # one asked, one sent
    s.sock.settimeout(5.0)
    s.getMeasurements(5)
    for _ in range(5):
        assert s.receive() == list(_counts())
    assert _silent(s.sock)
    s.sock.settimeout(5.0)
    s.startStreaming(handler=False)  # count 0: until stopped
    for _ in range(20):
        s.receive()
    s.send(0)  # stop
    time.sleep(0.2)
    while not _silent(s.sock, 0.1):
        pass  # those already in flight
    assert _silent(s.sock, 0.5)
    s.sock.close()


@pytest.mark.slow
def test_buffered_streaming_bad_requests_and_the_summary(
    emulator: tuple[int, int, subprocess.Popen[str]],
) -> None:
    rport, _, p = emulator
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", rport))
    sock.settimeout(5.0)
    sock.send(struct.pack(">HHI", 0x1234, 0x0003, 20))  # buffered, 20 records, 8 a datagram
    sizes = [len(sock.recv(4096)) // 36 for _ in range(3)]
    assert sizes == [8, 8, 4] and _silent(sock)
    seqs = []
    sock.settimeout(5.0)
    sock.send(struct.pack(">HHI", 0x1234, 0x0003, 16))
    for _ in range(2):
        buf = sock.recv(4096)
        seqs += [rdt.decode_record(buf[i : i + 36]).rdt_sequence for i in range(0, len(buf), 36)]
    assert [b - a for a, b in itertools.pairwise(seqs)] == [1] * 15
    # a bad header, an unknown command, a short request: not answered, said once each
    for bad in (
        struct.pack(">HHI", 0x4321, 0x0002, 0),
        struct.pack(">HHI", 0x1234, 0x0077, 0),
        b"\x12\x34\x00",
    ):
        sock.send(bad)
        assert _silent(sock)
    sock.close()
    p.terminate()
    out, _ = p.communicate(timeout=10)
    assert "header 0x4321" in out and "unknown command 0x0077" in out and "3 bytes" in out, out
    assert "ignored: command 1, header 1, length 1" in out, out
    assert "'start_buffered': 2" in out, out


@pytest.mark.slow
def test_help_describes_the_sources_the_parser_takes() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "bridge.ft.rdt_emulator", "--help"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "sine:AMPLITUDE_N,FREQUENCY_HZ" in out and "sine:AMPLITUDE_N:FREQUENCY_HZ" not in out
    assert simulated_source("sine:2,5")(0.05)[0] == pytest.approx(2.0, abs=1e-9)


def test_netftapi2_xml_is_atis_layout_with_exact_counts() -> None:
    xml = rdt.calibration_xml(rdt.Calibration(CPF, 1e6 / 3, "N", "N-mm"), rdt_rate_hz=7000.0)
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    got = {el.tag: el.text for el in root}
    assert (got["cfgfu"], got["cfgtu"], got["scfgfu"], got["scfgtu"]) == ("2", "4", "N", "N-mm")
    assert got["cfgcpf"] == "1234567" and float(got["cfgcpt"]) == 1e6 / 3  # read back exactly
    assert got["prodname"] and got["comrdtrate"] == "7000"
    assert rdt.parse_calibration_xml(xml) == rdt.Calibration(CPF, 1e6 / 3, "N", "N-mm")
