"""Subcommands ``plant``, ``controller``, ``demo``, ``hil-check`` of ``thex-sitl``.

Registered by ``thex_sitl.cli.build_parser`` through :func:`add_commands`. Every option can also
come from the environment (``THEX_<OPTION>``, e.g. ``THEX_CONNECT``, ``THEX_LINK``,
``THEX_CLOCK``), which is how ``docker-compose.yml`` configures the services.
"""

from __future__ import annotations

import argparse
from typing import Any

import bridge  # noqa: F401  (sets MAVLINK20=1 before pymavlink is imported)
from bridge.cli_options import _cpu_opt, _env, _run_options, _spec, _zenoh_opts, pin_cpu

PX4_LINKS = ("udp:127.0.0.1:14580:14540", "udp:127.0.0.1:18570:14550")


def cmd_plant(args: argparse.Namespace) -> int:
    from bridge.plant_node import PlantOptions, main
    from thex_sitl.errors import UserError

    if args.real_time and args.clock != "lockstep":
        raise UserError("--real-time paces the lockstep clock; --clock realtime runs in real time already")
    pin_cpu(args)
    links = args.link or _env("link", ",".join(PX4_LINKS)).split(",")
    opts = PlantOptions(
        links=links,
        clock=args.clock,
        ft=args.ft,
        zenoh_config=args.zenoh_config,
        zenoh_key=args.zenoh_key,
        exit_after_flight=args.exit_after_flight,
        real_time=args.real_time,
        tlog=args.tlog,
        quiet=args.quiet,
        signing_key=args.signing_key,
        peers=args.peer,
        events=args.events,
        rdt_port=args.rdt_port,
        rdt_faults=tuple(args.rdt_fault),
        rdt_http_port=args.rdt_http_port,
        rdt_counts=(args.rdt_counts_per_force, args.rdt_counts_per_torque),
    )
    return main(_spec(args), opts)


def cmd_controller(args: argparse.Namespace) -> int:
    from bridge.controller_node import ControllerOptions, main
    from bridge.px4.cli import controller_px4_options

    pin_cpu(args)
    opts = ControllerOptions(
        url=args.connect,
        ft=args.ft,
        shadow=args.shadow,
        out=args.out,
        plots=not args.no_plots,
        zenoh_config=args.zenoh_config,
        zenoh_key=args.zenoh_key,
        tlog=args.tlog,
        heartbeat_timeout_s=args.heartbeat_timeout,
        quiet=args.quiet,
        signing_key=args.signing_key,
        peer=args.peer,
        events=args.events,
        resend_timeout_s=args.resend_timeout,
        ft_wait_s=args.ft_wait,
        ft_sync=args.ft_sync,
        ros2_state=args.ros2_state,
        ros2_router=args.ros2_router,
        vehicle_check=args.vehicle_check,
        **controller_px4_options(args),
    )
    return main(_spec(args), opts)


def cmd_ft_node(args: argparse.Namespace) -> int:
    from bridge.ft.node import main

    return main(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from bridge.demo import demo

    return demo(args)


def cmd_hil_check(args: argparse.Namespace) -> int:
    from bridge.hilcheck import main

    return main(args)


def _vehicle_opt(p: argparse.ArgumentParser, override: bool = True) -> None:
    """--vehicle for the commands that take no other run option (demo, hil-check)."""
    from thex_sitl.cli import _vehicle_arg

    p.add_argument(
        "--vehicle",
        default=_env("vehicle", None),
        metavar="FILE",
        type=_vehicle_arg,
        help="vehicle .toml (default: the task's, else the shipped fiber_thex)",
    )
    if override:
        p.add_argument(
            "--allow-ill-conditioned", action="store_true", help="fly a vehicle whose cond(G) exceeds 100"
        )


def _record_opts(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--events",
        default=_env("events", None),
        help="JSON-lines event log: rejected inputs, faults, counters "
        "(default: next to --tlog, NAME.events.jsonl)",
    )
    p.add_argument(
        "--signing-key",
        default=_env("signing_key", None),
        metavar="FILE",
        help="MAVLink 2 signing key file: 32 raw bytes or 64 hex characters; signs "
        "everything sent, rejects unsigned input except HEARTBEAT/RADIO_STATUS",
    )


def add_commands(sub: Any) -> None:
    from bridge.ardupilot.cli import add_ardupilot_commands
    from bridge.px4.cli import add_controller_px4_args, add_px4_commands

    p = sub.add_parser("plant", help="PX4-like autopilot emulator around the simulated hexarotor")
    _run_options(p)
    p.add_argument(
        "--link",
        action="append",
        default=None,
        help="MAVLink link, repeatable: udp:HOST:PORT[:REMOTE_PORT], tcpin:HOST:PORT, "
        "tcp:HOST:PORT, serial:DEVICE[:BAUD] (default PX4's two UDP links " + ", ".join(PX4_LINKS) + ")",
    )
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=_env("clock", "lockstep"))
    p.add_argument(
        "--real-time",
        action="store_true",
        help="lockstep paced to the wall clock: no faster than real time, still "
        "deterministic (to watch a flight in a GCS, or run beside real time work)",
    )
    p.add_argument(
        "--ft",
        choices=("mavlink", "zenoh", "both", "netft"),
        default=_env("ft", "mavlink"),
        help="where the FT sensor is published (netft: as an emulated ATI Net F/T, "
        "RDT over UDP, for thex-sitl ft-node)",
    )
    _zenoh_opts(p)
    p.add_argument("--rdt-port", type=int, default=49152, help="--ft netft: RDT UDP port")
    p.add_argument(
        "--rdt-http-port",
        type=int,
        default=None,
        help="--ft netft: also serve /netftapi2.xml on this TCP port",
    )
    p.add_argument(
        "--rdt-fault",
        action="append",
        default=[],
        metavar="KIND:T0:T1[:ARG]",
        help="--ft netft: stall, gap, saturate, status at simulation times "
        "(bridge/ft/rdt_emulator.py), repeatable",
    )
    p.add_argument("--rdt-counts-per-force", type=float, default=1_000_000.0)
    p.add_argument("--rdt-counts-per-torque", type=float, default=1_000_000.0)
    p.add_argument(
        "--exit-after-flight",
        action="store_true",
        default=bool(int(_env("exit_after_flight", 0))),
        help="exit when disarmed after having flown",
    )
    p.add_argument("--tlog", default=None, help="record the first link to this .tlog")
    _record_opts(p)
    p.add_argument(
        "--peer",
        action="append",
        default=None,
        metavar="SYS:COMP",
        help="accept MAVLink only from these ids, repeatable (default: anyone)",
    )
    p.add_argument("--quiet", action="store_true")
    _cpu_opt(p)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("controller", help="fly a task over MAVLink with the core's controller")
    _run_options(p)
    p.add_argument(
        "--connect",
        default=_env("connect", "udp:127.0.0.1:14540"),
        help="udp:HOST:PORT (listen, PX4 streams to it), udpout:, tcp:, /dev/ttyACM0, serial:DEVICE:BAUD",
    )
    p.add_argument("--ft", choices=("mavlink", "zenoh"), default=_env("ft", "mavlink"))
    _zenoh_opts(p)
    p.add_argument(
        "--ft-sync",
        choices=("stamp", "arrival"),
        default=_env("ft_sync", "stamp"),
        help="zenoh FT: 'stamp' pairs each sample with the IMU sample of the same "
        "time (simulation, autopilot-clock stamps); 'arrival' takes the newest "
        "sample as it comes (a real sensor: ft-node --stamp host)",
    )
    p.add_argument(
        "--ft-wait",
        type=float,
        default=0.2,
        help="--ft-sync stamp: wait at most this long (s) for a period's FT sample",
    )
    p.add_argument(
        "--shadow",
        action="store_true",
        help="compute and log commands from live telemetry, send nothing, never arm",
    )
    p.add_argument(
        "--vehicle-check",
        choices=("warn", "refuse", "off"),
        default=_env("vehicle_check", "warn"),
        help="compare the autopilot's vehicle (PX4: its CA_ROTOR* geometry) with the "
        "run's vehicle.toml before flying: warn in one line (default), refuse "
        "to fly, or off",
    )
    p.add_argument(
        "--ros2-state",
        default=_env("ros2_state", None),
        metavar="NAMESPACE",
        help="publish NAMESPACE/contact_wrench and NAMESPACE/contact_wrench_ref as ROS 2 "
        "topics (geometry_msgs/msg/WrenchStamped over rmw_zenoh, domain 0; "
        "bridge/ros2.py) each period",
    )
    p.add_argument(
        "--ros2-router",
        default=_env("ros2_router", "tcp/127.0.0.1:7447"),
        metavar="LOCATOR",
        help="the Zenoh router of the ROS 2 nodes (rmw_zenoh's default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--out", default=_env("out", None), help="directory for log, metrics, plots")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--tlog", default=None, help="record the link to this .tlog")
    p.add_argument("--heartbeat-timeout", type=float, default=20.0)
    _record_opts(p)
    p.add_argument(
        "--peer",
        default=_env("peer", "auto"),
        metavar="SYS:COMP",
        help="the autopilot's ids (default auto: the first autopilot HEARTBEAT)",
    )
    p.add_argument(
        "--resend-timeout",
        type=float,
        default=0.5,
        help="lockstep: resend the last setpoint after this many s without telemetry",
    )
    p.add_argument("--quiet", action="store_true")
    _cpu_opt(p)
    add_controller_px4_args(p)
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser("demo", help="plant + controller as two processes over MAVLink loopback")
    p.add_argument("--out", default="out/demo", help="directory for log, metrics, plots")
    p.add_argument("--level", choices=("acc", "jerk"), default="jerk")
    p.add_argument("--task", default="push-and-slide")
    _vehicle_opt(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="TOML with a [controller] table of gain/option overrides (as simulate's)",
    )
    p.add_argument(
        "--ft",
        choices=("mavlink", "netft"),
        default="mavlink",
        help="FT path: MAVLink (default), or netft: the plant serves it as an ATI Net "
        "F/T (RDT emulator), thex-sitl ft-node publishes it on Zenoh",
    )
    _cpu_opt(p, default="auto")
    p.set_defaults(func=cmd_demo)

    from bridge.ft.node import add_arguments as ft_node_arguments

    p = sub.add_parser(
        "ft-node", help="a real FT sensor (ATI Net F/T / Axia, RDT over UDP) on the Zenoh FT topic"
    )
    ft_node_arguments(p)
    _vehicle_opt(p, override=False)
    _zenoh_opts(p)
    p.set_defaults(func=cmd_ft_node)

    p = sub.add_parser("hil-check", help="check a real autopilot link before flying")
    p.add_argument("--connect", required=True, help="DEVICE, serial:DEVICE:BAUD, udp:..., tcp:...")
    p.add_argument("--task", default="push-and-slide")
    _vehicle_opt(p, override=False)
    p.add_argument("--ft", choices=("mavlink", "zenoh"), default="mavlink")
    _zenoh_opts(p)
    p.add_argument("--duration", type=float, default=3.0, help="seconds per measurement")
    p.add_argument("--rate", type=float, default=250.0, help="requested stream rate, Hz")
    p.add_argument(
        "--max-gap",
        type=float,
        default=0.1,
        help="FT stream: longest gap between samples that still passes, s",
    )
    p.add_argument(
        "--min-rate",
        type=float,
        default=0.8,
        help="achieved/requested stream rate that still passes (fraction)",
    )
    p.add_argument(
        "--esc",
        action="store_true",
        help="also require ESC_STATUS at the rate (the controller needs it only with "
        "omega2_source = measured; a PX4 without ESC telemetry has none)",
    )
    p.set_defaults(func=cmd_hil_check)

    add_px4_commands(sub)
    add_ardupilot_commands(sub)
