"""Getting the controller into the air: the hold stream's end, offboard and arming (over MAVLink,
or in step with the samples over PX4's Zenoh bridge), and following the autopilot's IMU rate.

Functions of a :class:`bridge.controller_node.ControllerNode` (its phases before ``fly``),
kept apart from the flight loop.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge import codec as C
from bridge.loop import ControllerSide

if TYPE_CHECKING:
    from bridge.controller_node import ControllerNode


class ControllerError(RuntimeError):
    """A flight the controller process cannot start or continue (the message says why)."""


def arm_over_mavlink(node: ControllerNode, stream_hold: Any, meas: Any) -> Any:
    r = node.command(176, 1, 6, 0, keep_streaming=stream_hold)
    if r != 0:
        raise ControllerError(f"offboard mode refused (MAV_RESULT {r})")
    r = node.command(400, 1, keep_streaming=stream_hold)
    if r != 0:
        raise ControllerError(f"arming refused (MAV_RESULT {r}): {node.texts[-1:]}")
    node.armed = True
    # A real-time autopilot's clock ran while it was disarmed: start the flight (and the
    # controller's timestamp checks) from a sample taken after arming. A lockstep simulator
    # sends none (its clock waits for our first setpoint), so the wait is short.
    t_wait = time.monotonic() + 0.3
    while time.monotonic() < t_wait and not node.stop_requested:
        stream_hold()
        if node.ready(C.usec(meas.t_s)):
            node.imu_fresh = False
            meas = node.tel.measurement()
            node.side.reset(meas)
            break
        node.pump(0.002)
    return meas

_ARMING_COMMANDS = ((176, "offboard mode"), (400, "arming"))  # MAV_CMD_DO_SET_MODE, ..._ARM_DISARM
ARM_ATTEMPTS = 5  # in-step sequences tried before a refusal ends the flight
ARM_RETRY_US = 2_000_000  # autopilot time between their starts


def _arming_schedule(t_mode_us: int) -> tuple[list[tuple[int, int, tuple[float, ...]]], int]:
    """Offboard at t_mode, arming 0.1 s later, the flight's first sample 0.2 s later."""
    return [(t_mode_us, 176, (1.0, 6.0, 0.0)), (t_mode_us + 100_000, 400, (1.0,))], t_mode_us + 200_000


def arm_in_step(node: ControllerNode, hold: Any) -> Any:
    """Offboard and arming as vehicle_command over PX4's Zenoh bridge, each sent with the
    setpoint of a fixed sample, and the flight from a fixed sample: in a lockstep chain the
    commander then acts at the same simulated times in every run (a MAVLink command lands at
    whatever time it happens to arrive). With ``arm_at_s`` the schedule is absolute on the
    autopilot's clock: offboard at arm_at_s, arming 0.1 s later, the flight 0.2 s later. A refusal
    starts the sequence again ``ARM_RETRY_US`` later, ``ARM_ATTEMPTS`` times at most."""
    assert node.px4 is not None and node.px4.sink is not None
    t_mode = node.tel.imu_usec
    if node.opts.arm_at_s is not None:
        if t_mode > round(node.opts.arm_at_s * 1e6):
            node.log(f"warning: the autopilot's clock is at {t_mode * 1e-6:.3f} s, past "
                     f"--arm-at {node.opts.arm_at_s:g} s: this run's start is not reproducible")
        t_mode = max(t_mode, round(node.opts.arm_at_s * 1e6))
    node.log(f"offboard at t = {t_mode * 1e-6:.3f} s of the autopilot's clock, arming 0.1 s "
             "and the flight 0.2 s later (over Zenoh, in step with the samples)")
    sched, t_fly = _arming_schedule(t_mode)
    attempts = 1
    answered = -1
    sent: dict[int, tuple[float, tuple[float, ...]]] = {}  # command → (wall time, params)
    # Time-outs on the wall clock count from progress, not from the start: reaching --arm-at can
    # take long (a chain paced to real time, a loaded machine); a stalled clock or commands left
    # unanswered for long end the wait.
    t_progress = time.monotonic()
    t_first_cmd: float | None = None
    while not node.stop_requested:
        t = node.tel.imu_usec
        if t != answered:  # a new sample: answer it (hold), with a command when one is due
            t_progress = time.monotonic()
            refused = [(what, node.acks[cmd]) for cmd, what in _ARMING_COMMANDS
                       if cmd in sent and node.acks.get(cmd, 0) != 0]
            if refused:
                what, result = refused[0]
                if attempts >= ARM_ATTEMPTS:
                    raise ControllerError(f"{what} refused (MAV_RESULT {result}) {attempts} "
                                          f"times: {node.texts[-1:]}")
                # PX4 refuses while a health check fails (an estimator not yet settled): the
                # whole sequence again, at a fixed later sample so a lockstep run stays in step
                sched, t_fly = _arming_schedule(t_mode + attempts * ARM_RETRY_US)
                attempts += 1
                node.log(f"{what} refused (MAV_RESULT {result}): {node.texts[-1:]}; again at "
                         f"t = {sched[0][0] * 1e-6:.3f} s (attempt {attempts} of {ARM_ATTEMPTS})")
                for cmd, _ in _ARMING_COMMANDS:
                    node.acks.pop(cmd, None)
                sent.clear()
                t_first_cmd = None
            if not sched and t >= t_fly:
                if node.acks.get(176) == 0 and node.acks.get(400) == 0:
                    break  # this sample is the flight's first: its command is the flight's
                node.log_once("acks late", "the autopilot's COMMAND_ACK came after the "
                              "flight's start sample: this run's start is not reproducible")
            if (problem := node.px4.key_problem()) is not None:
                raise ControllerError(problem)  # PX4's keys are not ours (zenoh_keys)
            if sched and t >= sched[0][0]:
                missing = node.px4.sink.unsubscribed()
                if missing:
                    raise ControllerError(
                        f"PX4 has not subscribed to {', '.join(missing)} over Zenoh: its "
                        "commands and offboard signal would go nowhere (PX4's zenoh-pico declares "
                        "its subscriptions once, when it connects; lost, e.g. over UDP on a loaded "
                        "machine, they never come back): restart PX4 with this side listening")
                _, cmd, params = sched.pop(0)
                node.acks.pop(cmd, None)
                node.px4.sink.send_command(t, cmd, params, (245, 190), node.target)
                sent[cmd] = (time.monotonic(), tuple(float(x) for x in params))
                t_first_cmd = t_first_cmd or sent[cmd][0]
            node.send_setpoint(None, hold, 0, t)  # after the command: PX4 has it first
            answered = t
        now = time.monotonic()
        for cmd, (t_sent, params) in sent.items():
            if cmd not in node.acks and now - t_sent > 5.0:  # unanswered over Zenoh
                node.log_once(f"fallback {cmd}", f"no COMMAND_ACK for vehicle_command {cmd} "
                              "over Zenoh: sending it over MAVLink (this run's start is not "
                              "reproducible)")
                p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
                node.ep.send(node.d.MAVLink_command_long_message(*node.target, cmd, 0, *p))
                sent[cmd] = (now, params)
        now = time.monotonic()
        if now - t_progress > 10.0:
            raise ControllerError("the autopilot's telemetry stopped for 10 s before arming "
                                  f"(acks {node.acks}, last messages {node.texts[-2:]})")
        if t_first_cmd is not None and now - t_first_cmd > 30.0 and not (
                node.acks.get(176) == 0 and node.acks.get(400) == 0):
            raise ControllerError("no COMMAND_ACK for offboard and arming within 30 s "
                                  f"(acks {node.acks}, last messages {node.texts[-2:]})")
        node.pump(0.001)
    node.armed = True
    node.imu_fresh = False
    meas = node.tel.measurement()
    node.side.reset(meas)
    return meas

def follow_autopilot_rate(node: ControllerNode) -> None:
    """No ``--rate``: an IMU stream at another rate than the task's (a PX4 gives 250 Hz)
    rebuilds the controller at the measured rate, before anything has been flown."""
    if node.spec.control_rate_hz is not None:
        return
    stamps = node.imu_stamps if node.px4 is None or node.px4.source is None else node.px4.imu_stamps
    deadline = time.monotonic() + 1.0
    while len(stamps) < 9 and time.monotonic() < deadline and not node.stop_requested:
        node.pump(0.002)
    steps = np.diff(stamps)
    if len(steps) < 4:
        return
    hz = round(1e6 / float(np.median(steps)))
    task_hz = node.side.task.control_rate_hz
    if abs(hz - task_hz) <= 0.05 * task_hz:
        return
    node.log(f"telemetry at {hz} Hz (task: {task_hz:g} Hz): the control rate follows the "
             "autopilot")
    if node.events is not None:
        node.events.write("rate", task_hz=task_hz, telemetry_hz=hz)
    node.spec = dataclasses.replace(node.spec, control_rate_hz=float(hz))
    node.side = ControllerSide(node.spec)
    node.dt = node.side.dt_s
