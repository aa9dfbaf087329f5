"""``thex-sitl controller --connect URL``: the core's controller flying over MAVLink.

Sequence: wait for the autopilot's HEARTBEAT (it names the stack: PX4, ArduPilot; our plant
follows PX4's conventions); compare its vehicle with the run's (``--vehicle-check``); request the
streams the controller needs at the control rate (and the simulator's SIM_GROUND_TRUTH — a real
autopilot refuses it and the log then holds the estimates); wait for the first complete
measurement; with no ``--rate``, follow the autopilot's IMU rate (a PX4's 250 Hz rebuilds the
controller at the measured rate before the flight); stream hold setpoints, enter the stack's
external-control mode (PX4's offboard, ArduPilot's THEX mode), arm; then one controller step per
new measurement (:func:`thex_sitl.sim.loop.fly` on a :class:`bridge.controller.plant.MavlinkPlant`).
At the end of the task, or on Ctrl-C / SIGTERM: hover setpoints, the stack's safe stop (PX4:
Hold, disarm), files closed, summary printed. A flight ends, with hover setpoints and the results
written, when the autopilot disarms or leaves that mode; the reason (and its last STATUSTEXT) is
printed and the exit code is 3.

``--shadow`` computes and logs commands from live telemetry and sends nothing (no arming).
The controller object is built by the core's ``build_controller`` with the run's seed, exactly
as ``simulate`` builds it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bridge.autopilot import ControllerError
from bridge.cli_options import (
    events_option,
    peer_arg,
    quiet_option,
    signing_key_option,
    zenoh_config_option,
    zenoh_key_option,
)
from bridge.controller.plant import MavlinkPlant
from bridge.controller.report import print_summary
from bridge.loop import ControllerSide
from thex_sitl.cli_fields import Group, option
from thex_sitl.sim.loop import fly, frozen_heap
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.spec import RunSpec
from thex_sitl.warmup import warm_up

__all__ = ["ControllerError", "ControllerNode", "ControllerOptions", "main"]

EXIT_AUTOPILOT_ENDED = 3  # the autopilot disarmed or left offboard before the task's end


def origin_arg(text: str) -> str | tuple[float, ...]:
    """``task``, ``none`` or ``X,Y,Z`` (m, in W)."""
    if text in ("task", "none"):
        return text
    vals = tuple(float(x) for x in text.split(","))
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 comma-separated numbers, got {text!r}")
    return vals


@dataclass
class ControllerOptions:
    """``thex-sitl controller``: the link to the autopilot, the FT input, what is sent, recorded
    and refused (the run itself: RunOptions)."""

    url: str = option(
        "--connect",
        default="udp:127.0.0.1:14540",
        env="connect",
        group=Group.LINK,
        help="udp:HOST:PORT (listen, PX4 streams to it), udpout:, tcp:, /dev/ttyACM0, serial:DEVICE:BAUD",
    )
    ft: str = option("--ft", choices=("mavlink", "zenoh"), default="mavlink", env="ft", group=Group.FT)
    zenoh_config: str | None = zenoh_config_option()
    zenoh_key: str | None = zenoh_key_option()
    # Zenoh FT: "stamp" (the sample of the IMU sample's time, waited for at most ft_wait_s) or
    # "arrival" (the newest sample as it comes: a real sensor stamped on the host's clock)
    ft_sync: str = option(
        "--ft-sync",
        choices=("stamp", "arrival"),
        default="stamp",
        env="ft_sync",
        group=Group.FT,
        help="zenoh FT: 'stamp' pairs each sample with the IMU sample of the same "
        "time (simulation, autopilot-clock stamps); 'arrival' takes the newest "
        "sample as it comes (a real sensor: ft-node --stamp host)",
    )
    ft_wait_s: float = option(
        "--ft-wait",
        type=float,
        default=0.2,
        group=Group.FT,
        help="--ft-sync stamp: wait at most this long (s) for a period's FT sample",
    )
    shadow: bool = option(
        "--shadow",
        action="store_true",
        group=Group.SAFETY,
        help="compute and log commands from live telemetry, send nothing, never arm",
    )
    # Is the autopilot's vehicle ours (PX4: its CA_ROTOR* geometry against vehicle.toml)? "warn"
    # says so in one line and flies, "refuse" stops before anything is armed, "off" does not ask
    vehicle_check: str = option(
        "--vehicle-check",
        choices=("warn", "refuse", "off"),
        default="warn",
        env="vehicle_check",
        group=Group.SAFETY,
        help="compare the autopilot's vehicle (PX4: its CA_ROTOR* geometry) with the "
        "run's vehicle.toml before flying: warn in one line (default), refuse "
        "to fly, or off",
    )
    ros2_state: str | None = option(  # ROS 2 namespace of the state topics (bridge.zenoh.ros2)
        "--ros2-state",
        default=None,
        env="ros2_state",
        metavar="NAMESPACE",
        group=Group.OUTPUT,
        help="publish NAMESPACE/contact_wrench and NAMESPACE/contact_wrench_ref as ROS 2 "
        "topics (geometry_msgs/msg/WrenchStamped over rmw_zenoh, domain 0; "
        "bridge/zenoh/ros2.py) each period",
    )
    ros2_router: str = option(
        "--ros2-router",
        default="tcp/127.0.0.1:7447",
        env="ros2_router",
        metavar="LOCATOR",
        group=Group.OUTPUT,
        help="the Zenoh router of the ROS 2 nodes (rmw_zenoh's default tcp/127.0.0.1:7447)",
    )
    out: str | None = option(
        "--out", default=None, env="out", group=Group.OUTPUT, help="directory for log, metrics, plots"
    )
    plots: bool = option(
        "--no-plots", inverted=True, default=True, group=Group.OUTPUT, help="skip the PNG plots"
    )
    tlog: str | None = option(
        "--tlog", default=None, group=Group.OUTPUT, help="record the link to this .tlog"
    )
    heartbeat_timeout_s: float = option(
        "--heartbeat-timeout",
        type=float,
        default=20.0,
        group=Group.TIMING,
        help="wait at most this long (s) for the autopilot's first HEARTBEAT",
    )
    events: str | None = events_option()  # event log (default: next to the tlog)
    signing_key: str | None = signing_key_option()  # key file (bridge.mavlink.signing.load_key)
    peer: str = option(  # "SYS:COMP", or lock onto the first autopilot HEARTBEAT
        "--peer",
        default="auto",
        type=peer_arg,
        env="peer",
        metavar="SYS:COMP",
        group=Group.LINK,
        help="the autopilot's ids (default auto: the first autopilot HEARTBEAT)",
    )
    resend_timeout_s: float = option(  # lockstep: resend the setpoint after this long without data
        "--resend-timeout",
        type=float,
        default=0.5,
        group=Group.TIMING,
        help="lockstep: resend the last setpoint after this many s without telemetry",
    )
    quiet: bool = quiet_option()
    # PX4 over Zenoh (bridge.px4.zenoh_px4): commands and telemetry as uORB topics
    commands: str = option(
        "--commands",
        choices=("mavlink", "px4-zenoh"),
        default="mavlink",
        env="commands",
        group=Group.PX4,
        help="px4-zenoh: offboard_control_mode{direct_actuator} + actuator_motors "
        "(u = ω/ω_max) over PX4's Zenoh bridge; arming and mode stay on MAVLink",
    )
    telemetry: str = option(
        "--telemetry",
        choices=("mavlink", "px4-zenoh"),
        default="mavlink",
        env="telemetry",
        group=Group.PX4,
        help="px4-zenoh: sensor_combined, vehicle_odometry, vehicle_attitude from PX4's Zenoh bridge",
    )
    px4_locator: str | None = option(
        "--px4-locator",
        default=None,
        env="px4_locator",
        group=Group.PX4,
        help="Zenoh locator this side listens on for PX4 (default udp/127.0.0.1:7447)",
    )
    px4_xcdr1: bool = option(
        "--px4-xcdr1",
        action="store_true",
        group=Group.PX4,
        help="8-byte fields aligned to 8 (later upstream PX4) instead of 4 (2025-07)",
    )
    # the simulator's ground truth on a link of its own (px4-sim --ft-link): the chain's truth
    truth_link: str | None = option(
        "--truth-link",
        default=None,
        env="truth_link",
        metavar="URL",
        group=Group.PX4,
        help="a MAVLink link on which the simulator's SIM_GROUND_TRUTH arrives (px4-sim "
        "--ft-link), e.g. udpin:127.0.0.1:14600: metrics on the truth, beside the estimates",
    )
    # PX4's Zenoh key scheme (bridge.px4.zenoh_keys): auto | plain (2025-07) | rmw (v1.17+) | humble
    px4_keys: str = option(
        "--px4-keys",
        choices=("auto", "plain", "rmw", "humble"),
        default="auto",
        env="px4_keys",
        group=Group.PX4,
        help="PX4's Zenoh key scheme: plain = the CSV topic (PX4 main of 2025-07), rmw = "
        "<domain><topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<hash> (PX4 v1.17+, hashes from its "
        "liveliness tokens or --px4-type-hashes), humble = rmw without hash; auto (default) "
        "takes what PX4 declares",
    )
    px4_type_hashes: str | None = option(  # a PX4 build's type descriptions (rmw without tokens)
        "--px4-type-hashes",
        default=None,
        env="px4_type_hashes",
        metavar="DIR",
        group=Group.PX4,
        help="a PX4 build directory (or its uORB/idl/px4/msg): the type hashes of rmw keys, "
        "for a PX4 that declares no liveliness tokens",
    )
    px4_domain: int | None = option(  # PX4's ZENOH_DOMAIN_ID (default: what PX4 declares, else 0)
        "--px4-domain",
        type=int,
        default=None,
        env="px4_domain",
        metavar="N",
        group=Group.PX4,
        help="PX4's ZENOH_DOMAIN_ID (default: the one PX4 declares, else 0)",
    )
    px4_zenoh: str = option(  # listen: PX4 connects to us; router: both are a router's clients
        "--px4-zenoh",
        choices=("listen", "router"),
        default="listen",
        env="px4_zenoh",
        group=Group.PX4,
        help="listen (default): PX4's zenoh-pico connects to this side on --px4-locator; router: "
        "this side is a client of a Zenoh router there (zenohd or thex-sitl zenoh-router), "
        "which PX4 connects to as well",
    )
    # PX4 over Zenoh: switch to offboard at this time of the autopilot's clock (s), arm 0.1 s and
    # fly 0.2 s later — a lockstep chain then repeats to the last digit (default: when ready)
    arm_at_s: float | None = option(
        "--arm-at",
        type=float,
        default=None,
        metavar="SECONDS",
        group=Group.PX4,
        help="with --commands px4-zenoh: offboard at this time of the autopilot's clock, arming "
        "0.1 s and the flight 0.2 s later (a lockstep chain then repeats exactly)",
    )
    # Where the autopilot's local position is zero, in W: "task" (its start position, where a SITL
    # spawns and a PX4 boots), "none" (W's origin) or an explicit (x, y, z) in metres.
    origin: str | tuple[float, float, float] = option(
        "--origin",
        type=origin_arg,
        default="task",
        metavar="task|none|X,Y,Z",
        group=Group.PX4,
        help="where the autopilot's local position is zero, in the task frame W (default: the "
        "task's start position, where a SITL spawns and a PX4 initialises its EKF)",
    )
    stall_timeout_s: float = 5.0
    max_steps: int | None = None  # shadow: stop after this many samples
    # Telemetry rate to request (Hz); default the control rate. A serial link may not carry
    # the control rate: hil-check's shadow run listens at the rate it measured the link at.
    stream_rate_hz: float | None = None


class ControllerNode:
    """The controller process: the control half (``ControllerSide``, built as ``simulate``
    builds it), the plant it flies (:class:`bridge.controller.plant.MavlinkPlant`, with the
    autopilot that HEARTBEAT names, or PX4 over Zenoh when the options say so) and the loop
    (:func:`thex_sitl.sim.loop.fly`) between them."""

    def __init__(self, spec: RunSpec, opts: ControllerOptions) -> None:
        self.spec = spec
        self.opts = opts
        self.side = ControllerSide(spec)
        autopilot = None
        if opts.commands != "mavlink" or opts.telemetry != "mavlink":
            from bridge.px4.autopilot import Px4Autopilot
            from bridge.px4.zenoh_px4 import Px4Io

            autopilot = Px4Autopilot(Px4Io.for_controller(self.side.params, opts))
        self.plant = MavlinkPlant(self.side, opts, autopilot)
        self.stopped_in_flight = False  # a stop asked for before the flight's last period

    @property
    def dt(self) -> float:
        return float(self.side.dt_s)

    @property
    def stats(self) -> Any:
        return self.plant.stats

    @property
    def ended_by_autopilot(self) -> str | None:
        return self.plant.ended

    @property
    def final_state(self) -> str | None:
        return self.plant.final_state

    def request_stop(self) -> None:
        self.plant.stop_requested = True

    @property
    def stop_requested(self) -> bool:
        return self.plant.stop_requested

    def run(self) -> RunResult:
        try:
            return self._run()
        finally:
            self.plant.close()

    def _run(self) -> RunResult:
        plant = self.plant
        plant.connect()
        self.follow_autopilot_rate()
        if self.opts.shadow:
            k = fly(self.side, plant, self.opts.max_steps or self.side.n)
            plant.flown(k)
            self.stopped_in_flight = plant.stop_requested
            return self._result()
        try:
            k = fly(self.side, plant)
            plant.flown(k)
            # a stop asked for from here on (compose stopping the stack as the plant exits on
            # our disarm) is not an interrupted flight: the flight is over
            self.stopped_in_flight = plant.stop_requested
        finally:
            if plant.flying:  # armed (or asked to stop while arming): stop it safely
                plant.safe_stop()
        return self._result()

    def follow_autopilot_rate(self) -> None:
        """No ``--rate``: an IMU stream at another rate than the task's (a PX4 gives 250 Hz)
        rebuilds the controller at the measured rate, before anything has been flown."""
        if self.spec.control_rate_hz is not None:
            return
        hz = self.plant.telemetry_rate_hz()
        task_hz = self.side.task.control_rate_hz
        if hz is None or abs(hz - task_hz) <= 0.05 * task_hz:
            return
        self.plant.log(f"telemetry at {hz} Hz (task: {task_hz:g} Hz): the control rate follows the autopilot")
        if self.plant.events is not None:
            self.plant.events.write("rate", task_hz=task_hz, telemetry_hz=hz)
        self.spec = dataclasses.replace(self.spec, control_rate_hz=float(hz))
        self.side = ControllerSide(self.spec)
        self.plant.bind(self.side)

    def _result(self) -> RunResult:
        """The flight's result, saying where its "true" columns come from."""
        truth = (
            "simulator's SIM_GROUND_TRUTH"
            if self.plant.stats.truth
            else "none: the log's true columns hold the autopilot's estimates"
        )
        return replace(self.side.result(), truth=truth)


def main(spec: RunSpec, opts: ControllerOptions) -> int:
    if spec.controller.get("wdot_source") == "measured":
        print(
            'thex-sitl controller: wdot_source = "measured" needs an angular-acceleration '
            'sample, which MAVLink and PX4 telemetry do not carry; use "model" or '
            '"differentiated"',
            flush=True,
        )
        return 2
    warm_up()  # load/compile every kernel before a link opens and a clock runs
    from thex_sitl.sim.output import write_outputs

    node = ControllerNode(spec, opts)

    def stop(*_: Any) -> None:
        node.request_stop()

    old = signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        with frozen_heap():  # set-up objects out of the collector's full passes (latency)
            result = node.run()
    except ControllerError as exc:
        print(f"thex-sitl controller: {exc}", flush=True)
        return 1
    finally:
        signal.signal(signal.SIGINT, old)
    # a stop during the flight is an interrupted flight (130); one after its last period
    # (compose stopping the stack as the plant exits on our disarm, or while the results are
    # written) is not: the safe stop and the writing go on, the flight's verdict stands
    stopped_in_flight = node.stopped_in_flight
    m = result.metrics
    print_summary(node.opts, node.plant, result)
    if opts.out is not None:
        ended = (
            "interrupted"
            if stopped_in_flight
            else "autopilot"
            if node.ended_by_autopilot is not None
            else "completed"
        )
        paths = write_outputs(
            result,
            Path(opts.out),
            plots=opts.plots,
            flight={"ended": ended, "interrupted": stopped_in_flight, "reason": node.ended_by_autopilot},
        )
        print(f"  wrote {len(paths)} files to {opts.out}: " + ", ".join(p.name for p in paths), flush=True)
    if stopped_in_flight:
        rc = 130
    elif node.ended_by_autopilot is not None:
        print(f"  flight ended early at step {m.steps}: {node.ended_by_autopilot}", flush=True)
        rc = EXIT_AUTOPILOT_ENDED
    else:
        rc = 0 if m.steps > 0 and math.isfinite(m.rms_x) else 1
    if node.final_state is not None:  # the last line: what the autopilot itself says it does
        print(f"  after the stop: {node.final_state}", flush=True)
    return rc
