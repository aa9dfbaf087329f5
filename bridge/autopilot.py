"""The controller process's autopilot boundary: what differs between flight stacks.

:class:`bridge.controller.plant.MavlinkPlant` is the link (MAVLink endpoint, telemetry, waits,
resends, stalls); an :class:`Autopilot` is what one stack wants on it: how it names itself in
its HEARTBEAT, how it is armed and put into the mode that flies our setpoints (PX4's offboard,
ArduPilot's scripting-driven mode), how our setpoints reach it, how it is stopped safely, and the
rates and sample ages to expect. PX4's lives in ``bridge/px4/autopilot.py``, ArduPilot's in
``bridge/ardupilot/autopilot.py``; ``bridge/README.md`` ("Adding an autopilot") says what a
third one needs. An autopilot talks to the link only through :class:`Link`.

At the top of ``bridge/``, not in ``bridge/controller/``: the stacks' folders implement it and the
controller picks among them, so a stack imports the interface without importing the controller
that imports the stack.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from thex_sitl.types import Command, Measurement

ARMED_BIT = 128  # HEARTBEAT base_mode: MAV_MODE_FLAG_SAFETY_ARMED
MAV_AUTOPILOT_GENERIC, MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_INVALID = 0, 3, 8
MAV_AUTOPILOT_PX4 = 12
MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM = 176, 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MAV_RESULTS = {
    0: "accepted",
    1: "temporarily rejected",
    2: "DENIED",
    3: "unsupported",
    4: "FAILED",
    5: "in progress",
    None: "unanswered",
}


class ControllerError(RuntimeError):
    """A flight the controller process cannot start or continue (the message says why)."""


def result_name(r: int | None) -> str:
    """A COMMAND_ACK's MAV_RESULT for a person (None: no answer)."""
    return _MAV_RESULTS.get(r, f"MAV_RESULT {r}")


class Link(Protocol):
    """What an autopilot may use of the link (:class:`bridge.controller.plant.MavlinkPlant`)."""

    acks: dict[int, int]  # MAV_CMD → its latest COMMAND_ACK result
    texts: list[str]  # the autopilot's STATUSTEXTs
    target: tuple[int, int]  # the autopilot's (system, component)
    d: Any  # the MAVLink dialect module (messages to build)
    stop_requested: bool
    armed: bool  # the autopilot said it armed (a HEARTBEAT without the bit then ends the flight)
    opts: Any  # ControllerOptions

    def log(self, text: str) -> None: ...

    def log_once(self, key: str, text: str) -> None: ...

    def pump(self, timeout_s: float) -> None: ...

    def clock_us(self) -> int: ...  # the latest IMU sample's time, the autopilot's clock

    def command(
        self,
        cmd: int,
        *params: float,
        retries: int = 3,
        timeout_s: float = 1.0,
        keep_streaming: Callable[[], None] | None = None,
    ) -> int | None: ...

    def send_command_long(self, cmd: int, params: tuple[float, ...]) -> None: ...

    def send_setpoint(
        self, cmd: Command | None, omega: Any, seq: int, t_usec: int, also: tuple[Any, ...] = ()
    ) -> None: ...

    def send_mavlink(self, values: list[Any]) -> None: ...  # hot-path values, one datagram

    def fresh_sample(self, strict_after: int) -> Measurement | None: ...

    def take_sample(self) -> Measurement: ...

    def next_heartbeat(self, timeout_s: float) -> None: ...

    def read_params(
        self, names: list[str], timeout_s: float = 0.5, retries: int = 2
    ) -> dict[str, tuple[float, int]]: ...  # → (value, type)


def arming_start_us(link: Link, clock: str) -> int:
    """When an in-step arming sequence starts on the autopilot's clock: ``--arm-at`` if given
    (said, when that time has already passed: the run's start is then not reproducible), else
    the current sample. ``clock`` names that clock in the warning."""
    t_us = link.clock_us()
    arm_at_s = link.opts.arm_at_s
    if arm_at_s is None:
        return t_us
    if t_us > round(arm_at_s * 1e6):
        link.log(
            f"warning: {clock} is at {t_us * 1e-6:.3f} s, past --arm-at {arm_at_s:g} s: "
            "this run's start is not reproducible"
        )
    return max(t_us, round(arm_at_s * 1e6))


class Autopilot(Protocol):
    """One flight stack as the controller process sees it (module docstring)."""

    name: str  # "PX4", "ArduPilot"
    external_mode: str  # what its mode that flies our setpoints is called ("offboard")
    hold_stream_s: float  # hold setpoints streamed before that mode is asked for
    odom_max_age_us: int  # a pose sample older than this (behind the IMU's) is stale
    answers_every_sample: bool  # hold setpoints to every IMU sample from the first, not shadow
    first_sample_s: float  # wall s to wait for the first complete sample
    sample_parts: str  # what a complete sample is made of (for the message when none came)

    def mode_name(self, custom_mode: int) -> str: ...

    def in_external_mode(self, hb: Any) -> bool: ...

    def left_external_text(self, hb: Any) -> str: ...  # "autopilot left offboard (...)"

    def streams(self, names: list[str]) -> list[str]: ...  # the MAVLink streams to ask for

    def configure_streams(self, link: Link, interval_us: int) -> None: ...  # stack-specific extras

    def send(
        self, link: Link, cmd: Command | None, omega: Any, seq: int, t_usec: int, also: tuple[Any, ...]
    ) -> None: ...

    def arm(
        self, link: Link, hold: Any, stream_hold: Callable[[], None], meas: Measurement
    ) -> Measurement: ...

    def safe_stop(self, link: Link, hover: Any, t_usec: int) -> str: ...  # the stop's log line

    def state_hint(self, armed: bool, mode: str) -> str: ...

    # (same vehicle?, one line; None: cannot tell) against the run's vehicle (``label``)
    def check_vehicle(self, link: Link, p: Any, label: str) -> tuple[bool | None, str]: ...

    def explains(self, text: str) -> bool: ...  # a STATUSTEXT that says why it ended a flight

    def problem(self) -> str | None: ...  # a reason the flight cannot go on (checked in waits)

    # a telemetry source beside MAVLink (PX4's Zenoh topics); inert for a MAVLink-only stack
    def ignores(self, msg: Any) -> bool: ...

    def wake_fds(self) -> tuple[int, ...]: ...

    def busy(self) -> bool: ...  # a sample waits for its last part: poll fast

    def take(self) -> Any: ...  # the next completed period from that source, or None

    def imu_stamps(self) -> list[int] | None: ...  # that source's first IMU stamps

    def receivers(self) -> list[Any]: ...  # its Zenoh receivers (their rejections are recorded)

    def summary(self) -> list[str]: ...  # lines for the closing report

    def close(self) -> None: ...


class MavlinkOnly:
    """The parts of :class:`Autopilot` a stack without a second telemetry source shares."""

    def ignores(self, msg: Any) -> bool:
        return False

    def wake_fds(self) -> tuple[int, ...]:
        return ()

    def busy(self) -> bool:
        return False

    def take(self) -> Any:
        return None

    def imu_stamps(self) -> list[int] | None:
        return None

    def problem(self) -> str | None:
        return None

    def explains(self, text: str) -> bool:
        return False

    def check_vehicle(self, link: Link, p: Any, label: str) -> tuple[bool | None, str]:
        return None, "vehicle not checked: this autopilot has no check"

    def configure_streams(self, link: Link, interval_us: int) -> None:
        return None

    def receivers(self) -> list[Any]:
        return []

    def summary(self) -> list[str]:
        return []

    def close(self) -> None:
        return None
