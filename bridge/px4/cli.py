"""``thex-sitl px4-sim`` and the controller's PX4 flags (registered from :mod:`bridge.cli`)."""

from __future__ import annotations

import argparse
import os
from typing import Any

PX4_IMU_RATE_HZ = 250.0  # a PX4's IMU / rate-loop rate (IMU_INTEG_RATE, docs/facts.md §9, §11)


def _env(name: str, default: Any) -> Any:
    return os.environ.get(f"THEX_{name.upper()}", default)


def _floats(text: str, n: int) -> tuple[float, ...]:
    vals = tuple(float(x) for x in text.split(","))
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


def _model_option(name: str) -> Any:
    """An argparse type: ``bridge.px4.sensor_models.<name>.parse``, its ValueError as a usage error."""

    def parse(text: str) -> Any:
        from bridge.px4 import sensor_models

        try:
            return getattr(sensor_models, name).parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from exc

    return parse


_hil_noise, _mocap = _model_option("HilNoise"), _model_option("MocapModel")


def _origin(text: str) -> Any:
    if text in ("task", "none"):
        return text
    return _floats(text, 3)


def cmd_px4_sim(args: argparse.Namespace) -> int:
    from bridge.cli_options import _spec, pin_cpu
    from bridge.px4.simulator import Px4SimOptions, main

    pin_cpu(args)
    opts = Px4SimOptions(
        host=args.host,
        port=args.port,
        instance=args.instance,
        home=_floats(args.home, 3),  # type: ignore[arg-type]
        mag_ned_gauss=_floats(args.mag_ned, 3),  # type: ignore[arg-type]
        boot_period_s=args.boot_period,
        ft=args.ft,
        zenoh_config=args.zenoh_config,
        zenoh_key=args.zenoh_key,
        ft_link=args.ft_link,
        out=args.out,
        ground_z_m=None if args.ground == "none" else float(args.ground),
        spawn=args.spawn,
        max_steps=args.max_steps,
        hil_noise=args.hil_noise,
        mocap=args.mocap,
        answer_timeout_s=args.answer_timeout,
        sync_locator=args.sync_controller,
        sync_timeout_s=args.sync_timeout,
        xcdr1=args.px4_xcdr1,
        real_time=args.real_time,
        exit_on_disconnect=not args.keep_listening,
        quiet=args.quiet,
    )
    return main(_spec(args), opts)


def cmd_px4_setup(args: argparse.Namespace) -> int:
    from bridge.px4.setup import main

    return main(args.build, args.rootfs, args.generation, args.locator)


def cmd_zenoh_router(args: argparse.Namespace) -> int:
    from bridge.px4.router import main

    return main(args.listen or ["udp/127.0.0.1:7447"], args.quiet)


def add_px4_commands(sub: Any) -> None:
    from bridge.cli_options import _cpu_opt, _run_options, _zenoh_opts

    r = sub.add_parser(
        "zenoh-router",
        help="a Zenoh router that PX4 and the controller (--px4-zenoh router) both connect to",
        description="The topology of PX4's docs and ROS 2's rmw_zenoh: the router outlives both "
        "sides, so the controller can restart against a running PX4 (bridge/px4/router.py).",
    )
    r.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="LOCATOR",
        help="endpoint to listen on (repeatable; default udp/127.0.0.1:7447)",
    )
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_zenoh_router)

    s = sub.add_parser(
        "px4-setup",
        help="put our airframe into a PX4 SITL build and the Zenoh CSVs into its rootfs",
        description="Copies sitl_models/px4/10090_none_thex into BUILD/etc/init.d-posix/airframes/ "
        "(found at boot, no rebuild) and, with --rootfs, the Zenoh CSVs of the build's generation "
        "into ROOTFS/zenoh/; prints PX4's start command with absolute paths.",
    )
    s.add_argument("build", help="build/px4_sitl_zenoh (or its bin/px4)")
    s.add_argument(
        "--rootfs", default=None, metavar="DIR", help="the PX4 instance's working directory (px4 -w DIR)"
    )
    s.add_argument(
        "--generation",
        choices=("2025-07", "v1.17"),
        default=None,
        help="the Zenoh module's generation (default: told from the binary)",
    )
    s.add_argument(
        "--locator", default=None, help="Zenoh locator PX4 connects to (net.txt; default udp/127.0.0.1:7447)"
    )
    s.set_defaults(func=cmd_px4_setup)

    p = sub.add_parser(
        "px4-sim",
        help="the simulated hexarotor as PX4's simulator (simulator_mavlink over TCP 4560, lockstep)",
    )
    _run_options(p)
    # PX4 answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS at its usual 250 Hz IMU rate, not
    # at the tasks' 1 kHz (its rate loop is capped by IMU_GYRO_RATEMAX): --rate is the
    # simulation / HIL_SENSOR rate
    p.set_defaults(rate=PX4_IMU_RATE_HZ)
    p.add_argument(
        "--host",
        default=_env("px4_sim_host", "127.0.0.1"),
        help="address to listen on (0.0.0.0 for a PX4 on another host)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=int(_env("px4_sim_port", 4560)),
        help="base TCP port (PX4 connects to 4560 + instance)",
    )
    p.add_argument("--instance", type=int, default=int(_env("px4_instance", 0)))
    p.add_argument(
        "--home", default="47.397742,8.545594,488.0", help="home lat,lon (deg), alt (m AMSL): the origin of W"
    )
    p.add_argument(
        "--mag-ned",
        default="0.2174,0.0129,0.4304",
        help="earth magnetic field N,E,D in gauss (default: PX4's world magnetic model at the "
        "default home; with another --home give PX4's values there, or EKF2's heading is off by "
        "the declination difference)",
    )
    p.add_argument(
        "--boot-period",
        type=float,
        default=None,
        help="wall seconds between HIL_SENSOR before PX4's first actuator message "
        "(default: one simulation period, i.e. real time)",
    )
    p.add_argument(
        "--ft",
        choices=("zenoh", "none"),
        default=_env("ft", "zenoh"),
        help="publish FT samples on Zenoh (rt/thex/ft/wrench)",
    )
    _zenoh_opts(p)
    p.add_argument(
        "--ft-link",
        default=_env("ft_link", None),
        help="optional MAVLink link for FT_SAMPLE + SIM_GROUND_TRUTH, e.g. "
        "udpout:127.0.0.1:14600 to the controller's --truth-link (the chain's true errors)",
    )
    p.add_argument(
        "--ground",
        default=_env("ground", "0"),
        metavar="Z|none",
        help="the floor under the landing gear at z_W = Z m (default 0: the tasks start 1 m "
        "above it), or none",
    )
    p.add_argument(
        "--spawn",
        choices=("task", "ground"),
        default=_env("spawn", "task"),
        help="task (default): at the task's start pose, held there until PX4 arms (a test "
        "stand; the chain arms in offboard at hover); ground: standing on the floor below it, "
        "for PX4's own take-off",
    )
    p.add_argument(
        "--out",
        default=_env("out", None),
        metavar="DIR",
        help="write DIR/truth.csv: the plant's true state, contact wrench and FT sample each "
        "step, on the simulation clock (= PX4's)",
    )
    p.add_argument(
        "--hil-noise",
        type=_hil_noise,
        default=_hil_noise(_env("hil_noise", "px4")),
        metavar="px4|off|A,G,M,B",
        help="white noise on what PX4 reads, σ accel m/s², gyro rad/s, mag gauss, baro m "
        "(default px4 = 0.02,0.002,0.002,0.1; PX4 flags repeated values STALE and will not arm)",
    )
    p.add_argument(
        "--mocap",
        type=_mocap,
        default=_mocap(_env("mocap", "off")),
        metavar="off|vicon|HZ,POS,ATT[,DELAY]",
        help="motion capture to PX4 as ODOMETRY (EKF2 external vision): rate Hz, σ position m, "
        "σ attitude rad, delay s (vicon = 100,0.0005,0.002,0); PX4 needs the EKF2 parameters "
        "px4-sim prints (docs/px4.md)",
    )
    p.add_argument(
        "--sync-controller",
        nargs="?",
        const="udp/127.0.0.1:7447",
        default=_env("sync_controller", None),
        metavar="LOCATOR",
        help="deterministic chain: hold the clock until the controller's actuator_motors for "
        "each sample has gone through PX4 (Zenoh locator of the controller's PX4 peer, "
        "default udp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--sync-timeout",
        type=float,
        default=1.0,
        help="wall seconds without the controller's command before PX4 flies alone",
    )
    p.add_argument(
        "--answer-timeout",
        type=float,
        default=0.1,
        help="wall seconds before stepping on when PX4 skips a lockstep answer",
    )
    p.add_argument(
        "--px4-xcdr1",
        action="store_true",
        help="8-byte CDR fields aligned to 8 (later upstream PX4) instead of 4",
    )
    p.add_argument(
        "--real-time",
        action="store_true",
        help="pace the lockstep to the wall clock (never faster than real time)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    p.add_argument(
        "--keep-listening",
        action="store_true",
        help="accept a new PX4 connection after a disconnect instead of exiting",
    )
    p.add_argument("--quiet", action="store_true")
    _cpu_opt(p)
    p.set_defaults(func=cmd_px4_sim)


def add_controller_px4_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--commands",
        choices=("mavlink", "px4-zenoh"),
        default=_env("commands", "mavlink"),
        help="px4-zenoh: offboard_control_mode{direct_actuator} + actuator_motors "
        "(u = ω/ω_max) over PX4's Zenoh bridge; arming and mode stay on MAVLink",
    )
    p.add_argument(
        "--telemetry",
        choices=("mavlink", "px4-zenoh"),
        default=_env("telemetry", "mavlink"),
        help="px4-zenoh: sensor_combined, vehicle_odometry, vehicle_attitude from PX4's Zenoh bridge",
    )
    p.add_argument(
        "--px4-locator",
        default=_env("px4_locator", None),
        help="Zenoh locator this side listens on for PX4 (default udp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--px4-xcdr1",
        action="store_true",
        help="8-byte fields aligned to 8 (later upstream PX4) instead of 4 (2025-07)",
    )
    p.add_argument(
        "--truth-link",
        default=_env("truth_link", None),
        metavar="URL",
        help="a MAVLink link on which the simulator's SIM_GROUND_TRUTH arrives (px4-sim "
        "--ft-link), e.g. udpin:127.0.0.1:14600: metrics on the truth, beside the estimates",
    )
    p.add_argument(
        "--px4-keys",
        choices=("auto", "plain", "rmw", "humble"),
        default=_env("px4_keys", "auto"),
        help="PX4's Zenoh key scheme: plain = the CSV topic (PX4 main of 2025-07), rmw = "
        "<domain><topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<hash> (PX4 v1.17+, hashes from its "
        "liveliness tokens or --px4-type-hashes), humble = rmw without hash; auto (default) "
        "takes what PX4 declares",
    )
    p.add_argument(
        "--px4-type-hashes",
        default=_env("px4_type_hashes", None),
        metavar="DIR",
        help="a PX4 build directory (or its uORB/idl/px4/msg): the type hashes of rmw keys, "
        "for a PX4 that declares no liveliness tokens",
    )
    p.add_argument(
        "--px4-domain",
        type=int,
        default=_env("px4_domain", None),
        metavar="N",
        help="PX4's ZENOH_DOMAIN_ID (default: the one PX4 declares, else 0)",
    )
    p.add_argument(
        "--px4-zenoh",
        choices=("listen", "router"),
        default=_env("px4_zenoh", "listen"),
        help="listen (default): PX4's zenoh-pico connects to this side on --px4-locator; router: "
        "this side is a client of a Zenoh router there (zenohd or thex-sitl zenoh-router), "
        "which PX4 connects to as well",
    )
    p.add_argument(
        "--arm-at",
        type=float,
        default=None,
        metavar="SECONDS",
        help="with --commands px4-zenoh: offboard at this time of the autopilot's clock, arming "
        "0.1 s and the flight 0.2 s later (a lockstep chain then repeats exactly)",
    )
    p.add_argument(
        "--origin",
        type=_origin,
        default="task",
        metavar="task|none|X,Y,Z",
        help="where the autopilot's local position is zero, in the task frame W (default: the "
        "task's start position, where a SITL spawns and a PX4 initialises its EKF)",
    )


def controller_px4_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "arm_at_s": args.arm_at,
        "origin": args.origin,
        "commands": args.commands,
        "telemetry": args.telemetry,
        "px4_locator": args.px4_locator,
        "px4_xcdr1": args.px4_xcdr1,
        "px4_keys": args.px4_keys,
        "truth_link": args.truth_link,
        "px4_type_hashes": args.px4_type_hashes,
        "px4_domain": None if args.px4_domain is None else int(args.px4_domain),
        "px4_zenoh": args.px4_zenoh,
    }
