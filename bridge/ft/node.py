"""``thex-sitl ft-node``: a real FT sensor on the FT topic.

Reads samples from a driver (:mod:`bridge.ft.driver`; first: ATI Net F/T / Axia over RDT) and
publishes each as ``geometry_msgs/WrenchStamped`` CDR on ``rt/thex/ft/wrench``
(:class:`bridge.zenoh.ft.FtPublisher`: the loopback peer by default, ``--zenoh-config`` for a
vehicle network with the deployment ACL files, the same as ``plant --ft zenoh``).

Health, mapped onto the controller's supervisor (which sees only what arrives):

- a record with an error bit in its status word is **not published** (counted ``status_error``):
  the controller's FT group ages through the supervisor's tiers (hold → degraded, with a retreat
  in contact → safe);
- a saturated axis (at its range, or the status word's saturation bit) is published **at its
  full range** (``±range``, the vehicle file's ``[ft_sensor]`` ranges by default): the supervisor
  rejects the sample as ``ft:saturated`` and the group ages the same way;
- lost records (RDT sequence gaps) are counted (``lost``); no sample for ``--stall-timeout``
  is a stall (counted, logged once, the stream is requested again).

Stamps: ``--stamp host`` (default) is the host's realtime clock at reception (the controller
then takes samples as they arrive: ``controller --ft-sync arrival``); ``--stamp sequence`` is the
sensor's sample counter / ``--sequence-rate`` (the emulator inside a lockstep plant, whose
counter runs on the simulation clock; a repeated counter, the frozen sample of a disarmed
simulation, is published again and counted as ``repeats``).

Statistics: a line every ``--report-every`` s and at exit (rate, latency reception → published,
median / p99 µs, lost, errors, saturated, stalls), and ``--stats FILE`` (JSON) at exit.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from bridge.cli_options import quiet_option, zenoh_config_option, zenoh_key_option
from bridge.ft import rdt
from bridge.ft.driver import FtDriver, FtSample, NetFtDriver
from thex_sitl.cli_fields import Group, option, options_from
from thex_sitl.run_options import vehicle_option


@dataclass
class NodeStats:
    published: int = 0
    records: int = 0
    status_error: int = 0
    saturated: int = 0
    lost: int = 0
    repeats: int = 0
    stalls: int = 0
    latency_us: list[float] = field(default_factory=list)
    t_first_ns: int = 0
    t_last_ns: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        lat = sorted(self.latency_us)
        span = (self.t_last_ns - self.t_first_ns) * 1e-9
        return {
            "published": self.published,
            "records": self.records,
            "status_error": self.status_error,
            "saturated": self.saturated,
            "lost": self.lost,
            "repeats": self.repeats,
            "stalls": self.stalls,
            "rate_hz": (self.published - 1) / span if span > 0 else 0.0,
            "latency_median_us": _pct(lat, 50),
            "latency_p99_us": _pct(lat, 99),
            "cpu_fraction": self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0,
        }

    def line(self) -> str:
        s = self.summary()
        return (
            f"{s['published']} published at {s['rate_hz']:.1f} Hz, latency median "
            f"{s['latency_median_us']:.0f} µs p99 {s['latency_p99_us']:.0f} µs; lost "
            f"{s['lost']}, status errors {s['status_error']}, saturated {s['saturated']}, "
            f"stalls {s['stalls']}, CPU {100 * s['cpu_fraction']:.1f} %"
        )


def _pct(sorted_vals: list[float], q: float) -> float:
    if not sorted_vals:
        return float("nan")
    i = min(len(sorted_vals) - 1, max(0, math.ceil(q / 100 * len(sorted_vals)) - 1))
    return sorted_vals[i]


@dataclass
class NodeOptions:
    """How the node stamps, checks and reports the samples (``range_SI``: the vehicle's)."""

    stamp: str = option(
        "--stamp",
        choices=("host", "sequence"),
        default="host",
        group=Group.TIMING,
        help="host: realtime clock at reception; sequence: sensor counter / rate (lockstep simulation)",
    )
    sequence_rate_hz: float = option(
        "--sequence-rate",
        type=float,
        default=7000.0,
        group=Group.TIMING,
        help="Hz of the sensor's sample counter (--stamp sequence; Net F/T 7000)",
    )
    stall_timeout_s: float = option(
        "--stall-timeout",
        type=float,
        default=0.1,
        group=Group.TIMING,
        help="no sample this long (s) counts as a stall",
    )
    duration_s: float | None = option(
        "--duration", type=float, default=None, group=Group.TIMING, help="stop after this many seconds"
    )
    report_every_s: float = option(
        "--report-every", type=float, default=5.0, group=Group.OUTPUT, help="seconds between stats lines"
    )
    quiet: bool = quiet_option()
    range_SI: tuple[float, ...] = (100.0,) * 3 + (10.0,) * 3
    max_latencies: int = 1_000_000


@dataclass
class SensorOptions:
    """Which sensor, its calibration and status bits, the vehicle it sits on and where its
    samples go."""

    sensor: str = option(
        "--sensor",
        metavar="netft:HOST[:PORT]",
        group=Group.FT,
        help="ATI Net F/T / Axia at HOST, RDT UDP port (default 49152)",
    )
    counts_per_force: float | None = option(
        "--counts-per-force",
        type=float,
        default=None,
        group=Group.FT,
        help="calibration counts per force unit (default: read netftapi2.xml)",
    )
    counts_per_torque: float | None = option(
        "--counts-per-torque",
        type=float,
        default=None,
        group=Group.FT,
        help="calibration counts per torque unit (default: read netftapi2.xml)",
    )
    force_units: str = option(
        "--force-units", default="N", group=Group.FT, help="with --counts-per-*: N, lbf, kgf, ..."
    )
    torque_units: str = option(
        "--torque-units", default="N-m", group=Group.FT, help="with --counts-per-*: N-m, N-mm, lbf-in, ..."
    )
    calibration_port: int = option(
        "--calibration-port",
        type=int,
        default=80,
        group=Group.FT,
        help="HTTP port of the sensor's netftapi2.xml (default 80)",
    )
    saturated_bits: int = option(
        "--saturated-bits",
        type=lambda s: int(s, 0),
        default=rdt.STATUS_SATURATED,
        group=Group.FT,
        help=f"status bits that mean 'saturated' (others are errors); default 0x{rdt.STATUS_SATURATED:x}",
    )
    bias_on_start: bool = option(
        "--bias-on-start",
        action="store_true",
        group=Group.FT,
        help="send the sensor's set-bias command before streaming",
    )
    stats: str | None = option(
        "--stats", default=None, metavar="FILE", group=Group.OUTPUT, help="write the final stats as JSON"
    )
    vehicle: str | None = vehicle_option()  # its [ft_sensor] ranges: a saturated axis's value
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()


class FtNode:
    """Driver → checks → publisher (any object with ``publish(t_s, ft)``)."""

    def __init__(self, driver: FtDriver, publisher: Any, opts: NodeOptions) -> None:
        self.driver = driver
        self.pub = publisher
        self.opts = opts
        self.stats = NodeStats()
        self.stop = False
        self.last_seq: int | None = None
        self.stalled = False

    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[ft-node] {text}", flush=True)

    def handle(self, s: FtSample) -> bool:
        """Check, stamp and publish one sample; True if it was published."""
        st = self.stats
        st.records += 1
        st.lost += s.lost_before
        if s.error is not None:
            st.status_error += 1
            return False
        if self.opts.stamp == "sequence":
            if s.sequence == self.last_seq:  # a frozen simulation repeats its sample: published
                st.repeats += 1  # again (a subscriber that joined late gets it; the receiver
            self.last_seq = s.sequence  # drops byte-identical copies)
            t_s = s.sequence / self.opts.sequence_rate_hz
        else:
            t_s = s.t_host_s
        ft: tuple[float, ...] = s.ft_S
        if s.saturated:
            st.saturated += 1
            r = self.opts.range_SI
            ft = tuple(math.copysign(r[i], ft[i]) if i in s.saturated else ft[i] for i in range(6))
        self.pub.publish(t_s, ft)
        t = time.monotonic_ns()
        if len(st.latency_us) < self.opts.max_latencies:
            st.latency_us.append((t - s.t_mono_ns) * 1e-3)
        if st.published == 0:
            st.t_first_ns = t
        st.t_last_ns = t
        st.published += 1
        return True

    def run(self) -> NodeStats:
        o = self.opts
        self.driver.open()
        self.log(f"reading {self.driver.name}, stamps: {o.stamp}")
        wall0, cpu0 = time.monotonic(), time.process_time()
        next_report = wall0 + o.report_every_s
        try:
            while not self.stop:
                now = time.monotonic()
                if o.duration_s is not None and now - wall0 >= o.duration_s:
                    break
                s = self.driver.read(o.stall_timeout_s)
                if s is None:
                    if not self.stalled:
                        self.stalled = True
                        self.stats.stalls += 1
                        self.log(
                            f"no sample for {o.stall_timeout_s:g} s (stall {self.stats.stalls});"
                            " asking for the stream again"
                        )
                    restart = getattr(self.driver, "restart", None)
                    if restart is not None:
                        restart()
                    continue
                if self.stalled:
                    self.stalled = False
                    self.log("samples again")
                self.handle(s)
                if now >= next_report and not o.quiet:
                    next_report = now + o.report_every_s
                    self.stats.wall_s = now - wall0  # the line's CPU share: so far
                    self.stats.cpu_s = time.process_time() - cpu0
                    self.log(self.stats.line())
        finally:
            self.stats.wall_s = time.monotonic() - wall0
            self.stats.cpu_s = time.process_time() - cpu0
            self.driver.close()
        return self.stats


def parse_sensor(text: str) -> tuple[str, str, int]:
    """``netft:HOST[:PORT]`` → (kind, host, port)."""
    kind, _, rest = text.partition(":")
    if kind != "netft" or not rest:
        raise ValueError(f"--sensor {text!r}: netft:HOST[:PORT] (the only driver so far)")
    host, _, port = rest.partition(":")
    try:
        return kind, host, int(port) if port else rdt.RDT_PORT
    except ValueError:
        raise ValueError(f"--sensor {text!r}: PORT must be an integer") from None


def calibration_of(sensor: SensorOptions, host: str) -> rdt.Calibration:
    cpf, cpt = sensor.counts_per_force, sensor.counts_per_torque
    if (cpf is None) != (cpt is None):
        raise ValueError(
            "give both --counts-per-force and --counts-per-torque, or neither (read "
            "from the sensor's netftapi2.xml)"
        )
    if cpf is not None and cpt is not None:
        return rdt.Calibration(cpf, cpt, sensor.force_units, sensor.torque_units)
    return rdt.fetch_calibration(host, sensor.calibration_port)


def ranges_of(sensor: SensorOptions) -> tuple[float, ...]:
    from thex_sitl.model.params import default_vehicle, load_vehicle

    p = load_vehicle(sensor.vehicle) if sensor.vehicle else default_vehicle()
    return (float(p.ft_force_range_N),) * 3 + (float(p.ft_torque_range_N_m),) * 3


def main(ns: argparse.Namespace) -> int:
    from bridge.zenoh.ft import FtPublisher

    sensor = options_from(SensorOptions, ns)
    try:
        _, host, port = parse_sensor(sensor.sensor)
        cal = calibration_of(sensor, host)
        rng = ranges_of(sensor)
    except (ValueError, OSError) as exc:
        print(f"thex-sitl ft-node: error: {exc}", file=sys.stderr)
        return 2
    opts = options_from(NodeOptions, ns, range_SI=rng)
    driver = NetFtDriver(
        host, cal, port, range_SI=rng, saturated_bits=sensor.saturated_bits, bias_on_open=sensor.bias_on_start
    )
    try:
        pub = FtPublisher(sensor.zenoh_config, sensor.zenoh_key)
    except Exception as exc:  # zenoh's errors: a listener port in use, a bad config file
        where = sensor.zenoh_config or "the loopback default (THEX_ZENOH_PORT)"
        print(
            f"thex-sitl ft-node: error: cannot open the Zenoh session with {where}: {exc} "
            "(another FT node or plant on the same port?)",
            file=sys.stderr,
        )
        return 2
    node = FtNode(driver, pub, opts)
    if not opts.quiet:
        print(
            f"thex-sitl ft-node: {driver.name}, calibration {cal.counts_per_force:g} counts/"
            f"{cal.force_units}, {cal.counts_per_torque:g} counts/{cal.torque_units}; publishing "
            f"on {pub.key}",
            flush=True,
        )

    def stop(*_: Any) -> None:
        node.stop = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        st = node.run()
    except OSError as exc:
        print(f"thex-sitl ft-node: error: {exc}", file=sys.stderr)
        return 1
    finally:
        pub.close()
    summary = st.summary()
    summary.update(malformed=driver.malformed, out_of_order=driver.out_of_order)
    print(f"thex-sitl ft-node: {st.line()}; malformed {driver.malformed}", flush=True)
    if sensor.stats:
        with open(sensor.stats, "w") as fh:
            json.dump(summary, fh)
    return 0
