"""``thex-sitl controller --connect URL``: the core's controller flying over MAVLink.

Sequence: wait for the autopilot's HEARTBEAT (it names the stack: PX4, ArduPilot; our plant
follows PX4's conventions); compare its vehicle with the run's (``--vehicle-check``); request the
streams the controller needs at the control rate (and the simulator's SIM_GROUND_TRUTH — a real
autopilot refuses it and the log then holds the estimates); wait for the first complete
measurement; with no ``--rate``, follow the autopilot's IMU rate (a PX4's 250 Hz rebuilds the
controller at the measured rate before the flight); stream hold setpoints, enter the stack's
external-control mode (PX4's offboard, ArduPilot's THEX mode), arm; then one controller step per
new measurement (:func:`thex_sitl.sim.loop.fly` on a :class:`bridge.controller_plant.MavlinkPlant`).
At the end of the task, or on Ctrl-C / SIGTERM: hover setpoints, the stack's safe stop (PX4:
Hold, disarm), files closed, summary printed. A flight ends, with hover setpoints and the results
written, when the autopilot disarms or leaves that mode; the reason (and its last STATUSTEXT) is
printed and the exit code is 3.

``--shadow`` computes and logs commands from live telemetry and sends nothing (no arming).
The controller object is built by the core's ``build_controller`` with the run's seed, exactly
as ``simulate`` builds it.
"""

from __future__ import annotations

import dataclasses
import math
import signal
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bridge.controller_autopilot import ControllerError
from bridge.controller_plant import MavlinkPlant
from bridge.controller_report import print_summary
from bridge.loop import ControllerSide
from thex_sitl.sim.loop import fly, frozen_heap
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.spec import RunSpec
from thex_sitl.warmup import warm_up

__all__ = ["ControllerError", "ControllerNode", "ControllerOptions", "main"]

EXIT_AUTOPILOT_ENDED = 3  # the autopilot disarmed or left offboard before the task's end


@dataclass
class ControllerOptions:
    url: str
    ft: str = "mavlink"
    shadow: bool = False
    out: str | None = None
    plots: bool = True
    zenoh_config: str | None = None
    zenoh_key: str | None = None
    heartbeat_timeout_s: float = 20.0
    stall_timeout_s: float = 5.0
    tlog: str | None = None
    quiet: bool = False
    max_steps: int | None = None  # shadow: stop after this many samples
    commands: str = "mavlink"  # or "px4-zenoh" (bridge.px4.zenoh_px4)
    telemetry: str = "mavlink"  # or "px4-zenoh"
    px4_locator: str | None = None
    px4_xcdr1: bool = False
    # PX4's Zenoh key scheme (bridge.px4.zenoh_keys): auto | plain (2025-07) | rmw (v1.17+) | humble
    px4_keys: str = "auto"
    px4_type_hashes: str | None = None  # a PX4 build's type descriptions (rmw without tokens)
    px4_domain: int | None = None  # PX4's ZENOH_DOMAIN_ID (default: what PX4 declares, else 0)
    px4_zenoh: str = "listen"  # listen: PX4 connects to us; router: both are a router's clients
    # the simulator's ground truth on a link of its own (px4-sim --ft-link): the chain's truth
    truth_link: str | None = None
    ros2_state: str | None = None  # ROS 2 namespace of the state topics (bridge.ros2)
    ros2_router: str = "tcp/127.0.0.1:7447"
    signing_key: str | None = None  # key file (bridge.signing.load_key)
    peer: str = "auto"  # "SYS:COMP", or lock onto the first autopilot HEARTBEAT
    events: str | None = None  # event log (default: next to the tlog)
    resend_timeout_s: float = 0.5  # lockstep: resend the setpoint after this long without data
    # Telemetry rate to request (Hz); default the control rate. A serial link may not carry
    # the control rate: hil-check's shadow run listens at the rate it measured the link at.
    stream_rate_hz: float | None = None
    # Where the autopilot's local position is zero, in W: "task" (its start position, where a SITL
    # spawns and a PX4 boots), "none" (W's origin) or an explicit (x, y, z) in metres.
    origin: str | tuple[float, float, float] = "task"
    # PX4 over Zenoh: switch to offboard at this time of the autopilot's clock (s), arm 0.1 s and
    # fly 0.2 s later — a lockstep chain then repeats to the last digit (default: when ready)
    arm_at_s: float | None = None
    # Zenoh FT: "stamp" (the sample of the IMU sample's time, waited for at most ft_wait_s) or
    # "arrival" (the newest sample as it comes: a real sensor stamped on the host's clock)
    ft_sync: str = "stamp"
    ft_wait_s: float = 0.2
    # Is the autopilot's vehicle ours (PX4: its CA_ROTOR* geometry against vehicle.toml)? "warn"
    # says so in one line and flies, "refuse" stops before anything is armed, "off" does not ask
    vehicle_check: str = "warn"


class ControllerNode:
    """The controller process: the control half (``ControllerSide``, built as ``simulate``
    builds it), the plant it flies (:class:`bridge.controller_plant.MavlinkPlant`, with the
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
