"""``thex-sitl px4-sim``, ``px4-setup`` and ``zenoh-router`` (registered from :mod:`bridge.cli`)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from bridge.cli_options import CpuOptions, quiet_option
from bridge.px4.simulator import Px4SimOptions
from thex_sitl.cli_fields import Group, add_options, option, options_from
from thex_sitl.run_options import RunOptions

PX4_IMU_RATE_HZ = 250.0  # a PX4's IMU / rate-loop rate (IMU_INTEG_RATE, docs/facts.md §9, §11)


@dataclass
class ZenohRouterOptions:
    listen: list[str] | None = option(  # None: udp/127.0.0.1:7447 (argparse appends to a list default)
        "--listen",
        action="append",
        default=None,
        metavar="LOCATOR",
        group=Group.LINK,
        help="endpoint to listen on (repeatable; default udp/127.0.0.1:7447)",
    )
    quiet: bool = quiet_option()


@dataclass
class Px4SetupOptions:
    build: str = option(help="build/px4_sitl_zenoh (or its bin/px4)")
    rootfs: str | None = option(
        "--rootfs",
        default=None,
        metavar="DIR",
        group=Group.PX4,
        help="the PX4 instance's working directory (px4 -w DIR)",
    )
    generation: str | None = option(
        "--generation",
        choices=("2025-07", "v1.17"),
        default=None,
        group=Group.PX4,
        help="the Zenoh module's generation (default: told from the binary)",
    )
    locator: str | None = option(
        "--locator",
        default=None,
        group=Group.PX4,
        help="Zenoh locator PX4 connects to (net.txt; default udp/127.0.0.1:7447)",
    )


def cmd_px4_sim(args: argparse.Namespace) -> int:
    from bridge.px4.simulator import main

    options_from(CpuOptions, args).pin()
    return main(options_from(RunOptions, args).spec(), options_from(Px4SimOptions, args))


def cmd_px4_setup(args: argparse.Namespace) -> int:
    from bridge.px4.setup import main

    o = options_from(Px4SetupOptions, args)
    return main(o.build, o.rootfs, o.generation, o.locator)


def cmd_zenoh_router(args: argparse.Namespace) -> int:
    from bridge.px4.router import main

    o = options_from(ZenohRouterOptions, args)
    return main(o.listen or ["udp/127.0.0.1:7447"], o.quiet)


def add_px4_commands(sub: Any) -> None:
    r = sub.add_parser(
        "zenoh-router",
        help="a Zenoh router that PX4 and the controller (--px4-zenoh router) both connect to",
        description="The topology of PX4's docs and ROS 2's rmw_zenoh: the router outlives both "
        "sides, so the controller can restart against a running PX4 (bridge/px4/router.py).",
    )
    add_options(r, ZenohRouterOptions)
    r.set_defaults(func=cmd_zenoh_router)

    s = sub.add_parser(
        "px4-setup",
        help="put our airframe into a PX4 SITL build and the Zenoh CSVs into its rootfs",
        description="Copies sitl_models/px4/10090_none_thex into BUILD/etc/init.d-posix/airframes/ "
        "(found at boot, no rebuild) and, with --rootfs, the Zenoh CSVs of the build's generation "
        "into ROOTFS/zenoh/; prints PX4's start command with absolute paths.",
    )
    add_options(s, Px4SetupOptions)
    s.set_defaults(func=cmd_px4_setup)

    p = sub.add_parser(
        "px4-sim",
        help="the simulated hexarotor as PX4's simulator (simulator_mavlink over TCP 4560, lockstep)",
    )
    # PX4 answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS at its usual 250 Hz IMU rate, not
    # at the tasks' 1 kHz (its rate loop is capped by IMU_GYRO_RATEMAX): --rate is the
    # simulation / HIL_SENSOR rate
    add_options(p, RunOptions, Px4SimOptions, CpuOptions, defaults={"rate": PX4_IMU_RATE_HZ})
    p.set_defaults(func=cmd_px4_sim)
