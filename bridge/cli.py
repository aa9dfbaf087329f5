"""Subcommands ``plant``, ``controller``, ``demo``, ``ft-node``, ``hil-check`` of ``thex-sitl``,
and the flight stacks' (``px4-sim``, ``px4-setup``, ``zenoh-router``, ``ardupilot-sim``).

Registered by ``thex_sitl.cli.build_parser`` through :func:`add_commands`. Each command's options
are the fields of its options dataclasses (:mod:`thex_sitl.cli_fields`): ``RunOptions`` (the
run), the node's own (``PlantOptions``, ``ControllerOptions``, ...) and ``CpuOptions``. Most can
also come from the environment (``THEX_<OPTION>``, e.g. ``THEX_CONNECT``, ``THEX_LINK``,
``THEX_CLOCK``), which is how ``docker-compose.yml`` configures the services.
"""

from __future__ import annotations

import argparse
from typing import Any

import bridge  # noqa: F401  (sets MAVLINK20=1 before pymavlink is imported)
from bridge.ardupilot.cli import add_ardupilot_commands
from bridge.cli_options import CpuOptions
from bridge.controller.hilcheck import HilOptions
from bridge.controller.node import ControllerOptions
from bridge.demo import DemoOptions
from bridge.ft.node import NodeOptions, SensorOptions
from bridge.plant.node import PX4_LINKS, PlantOptions
from bridge.px4.cli import add_px4_commands
from thex_sitl.cli_fields import add_options, env_value, options_from
from thex_sitl.errors import UserError
from thex_sitl.run_options import RunOptions


def cmd_plant(args: argparse.Namespace) -> int:
    from bridge.plant.node import main

    opts = options_from(PlantOptions, args)
    if opts.real_time and opts.clock != "lockstep":
        raise UserError("--real-time paces the lockstep clock; --clock realtime runs in real time already")
    if opts.links is None:  # an appending option cannot take THEX_LINK as its default
        opts.links = (env_value("link") or ",".join(PX4_LINKS)).split(",")
    options_from(CpuOptions, args).pin()
    return main(options_from(RunOptions, args).spec(), opts)


def cmd_controller(args: argparse.Namespace) -> int:
    from bridge.controller.node import main

    options_from(CpuOptions, args).pin()
    return main(options_from(RunOptions, args).spec(), options_from(ControllerOptions, args))


def cmd_ft_node(args: argparse.Namespace) -> int:
    from bridge.ft.node import main

    return main(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from bridge.demo import demo

    return demo(options_from(DemoOptions, args))


def cmd_hil_check(args: argparse.Namespace) -> int:
    from bridge.controller.hilcheck import main

    return main(args)


def add_commands(sub: Any) -> None:
    p = sub.add_parser("plant", help="PX4-like autopilot emulator around the simulated hexarotor")
    add_options(p, RunOptions, PlantOptions, CpuOptions)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("controller", help="fly a task over MAVLink with the core's controller")
    add_options(p, RunOptions, ControllerOptions, CpuOptions)
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser("demo", help="plant + controller as two processes over MAVLink loopback")
    add_options(p, DemoOptions, defaults={"cpu": "auto"})  # both processes on one CPU
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "ft-node", help="a real FT sensor (ATI Net F/T / Axia, RDT over UDP) on the Zenoh FT topic"
    )
    add_options(p, SensorOptions, NodeOptions)
    p.set_defaults(func=cmd_ft_node)

    p = sub.add_parser("hil-check", help="check a real autopilot link before flying")
    add_options(p, HilOptions)
    p.set_defaults(func=cmd_hil_check)

    add_px4_commands(sub)
    add_ardupilot_commands(sub)
