"""Options that several SITL subcommands share, declared once as dataclass fields
(:mod:`thex_sitl.cli_fields`): the FT topic's Zenoh options, the MAVLink record options,
``--quiet`` and the process's CPU pinning (:class:`CpuOptions`).

The nodes' options dataclasses (``PlantOptions``, ``ControllerOptions``, ``Px4SimOptions``, ...)
declare their fields with these; this module imports none of them, nor any CLI module."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from thex_sitl.cli_fields import Group, option


def zenoh_config_option() -> Any:
    return option(
        "--zenoh-config",
        default=None,
        env="zenoh_config",
        group=Group.FT,
        help="Zenoh JSON5 config (default: loopback-only peer, bridge/zenoh/zenoh_loopback.json5)",
    )


def zenoh_key_option() -> Any:
    return option(
        "--zenoh-key",
        default=None,
        env="zenoh_key",
        group=Group.FT,
        help="key expression of the FT topic (default rt/thex/ft/wrench)",
    )


def events_option() -> Any:
    return option(
        "--events",
        default=None,
        env="events",
        group=Group.OUTPUT,
        help="JSON-lines event log: rejected inputs, faults, counters "
        "(default: next to --tlog, NAME.events.jsonl)",
    )


def signing_key_option() -> Any:
    return option(
        "--signing-key",
        default=None,
        env="signing_key",
        metavar="FILE",
        group=Group.LINK,
        help="MAVLink 2 signing key file: 32 raw bytes or 64 hex characters; signs "
        "everything sent, rejects unsigned input except HEARTBEAT/RADIO_STATUS",
    )


def quiet_option() -> Any:
    return option("--quiet", action="store_true", group=Group.OUTPUT, help="print less")


def cpu_arg(text: str) -> str:
    """``N``, ``auto`` or ``none``, checked against this machine's CPUs (bridge/cpu.py)."""
    from bridge.cpu import resolve

    try:
        resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


@dataclass
class CpuOptions:
    """Where the process runs (``add_options(p, CpuOptions, defaults={"cpu": "auto"})`` for
    ``demo``, which pins both of its processes to one CPU)."""

    cpu: str = option(
        "--cpu",
        default="none",
        env="cpu",
        type=cpu_arg,
        metavar="N|auto|none",
        group=Group.PROCESS,
        help="pin the process to this CPU; give a lockstep plant and controller the "
        "same one: they take turns, and a wake-up across CPUs costs more than "
        "sharing one (bridge/cpu.py; default %(default)s)",
    )

    def pin(self) -> None:
        from bridge.cpu import pin

        pin(self.cpu)


def peer_arg(text: str) -> str:
    """A MAVLink peer's ids, ``SYS[:COMP]`` (``auto``: the controller's first autopilot)."""
    sysid, _, comp = text.partition(":")
    if text != "auto" and not (sysid.isdigit() and (comp.isdigit() or not comp)):
        raise argparse.ArgumentTypeError(f"SYS:COMP (two integers), got {text!r}")
    return text


def floats_arg(n: int) -> Any:
    """An argparse type: ``n`` comma-separated numbers, as a tuple."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(x) for x in text.split(","))
        except ValueError:
            vals = ()
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return vals

    parse.__name__ = f"floats{n}"
    return parse


def ground_arg(text: str) -> float | None:
    """``Z`` (m, the floor's z_W) or ``none`` (no floor)."""
    if text == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a height in m or none, got {text!r}") from None


def model_arg(name: str) -> Any:
    """An argparse type: ``bridge.px4.sensor_models.<name>.parse``, its ValueError a usage error."""

    def parse(text: str) -> Any:
        from bridge.px4 import sensor_models

        try:
            return getattr(sensor_models, name).parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from exc

    parse.__name__ = name
    return parse


hil_noise_arg, mocap_arg = model_arg("HilNoise"), model_arg("MocapModel")


def hil_noise_option(help: str) -> Any:
    from bridge.px4.sensor_models import HilNoise

    return option(
        "--hil-noise",
        type=hil_noise_arg,
        default_factory=HilNoise,
        env="hil_noise",
        metavar="px4|off|A,G,M,B",
        group=Group.SIMULATOR,
        help=help,
    )


def ground_option(help: str) -> Any:
    return option(
        "--ground",
        type=ground_arg,
        default=0.0,
        env="ground",
        metavar="Z|none",
        group=Group.SIMULATOR,
        help=help,
    )


def spawn_option(help: str) -> Any:
    return option(
        "--spawn", choices=("task", "ground"), default="task", env="spawn", group=Group.SIMULATOR, help=help
    )


def simulator_ft_option() -> Any:
    return option(
        "--ft",
        choices=("zenoh", "none"),
        default="zenoh",
        env="ft",
        group=Group.FT,
        help="publish FT samples on Zenoh (rt/thex/ft/wrench)",
    )
