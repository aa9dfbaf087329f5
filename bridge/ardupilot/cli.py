"""``thex-sitl ardupilot-sim`` (registered from :mod:`bridge.cli`)."""

from __future__ import annotations

import argparse
from typing import Any

# ArduPilot's JSON physics runs at whatever rate our timestamps give it; ArduCopter's main loop
# runs at 400 Hz (SCHED_LOOP_RATE) and its SITL models run at 1200 Hz by default: 1 kHz physics
# keeps several frames per loop and is a multiple of the controllers' 250 Hz
ARDUPILOT_PHYSICS_RATE_HZ = 1000.0


def cmd_ardupilot_sim(args: argparse.Namespace) -> int:
    from bridge.ardupilot.json_sim import ArduPilotSimOptions, main
    from bridge.cli_options import _spec, pin_cpu

    pin_cpu(args)
    opts = ArduPilotSimOptions(
        host=args.host,
        port=args.port,
        hil_noise=args.hil_noise,
        ground_z_m=None if args.ground == "none" else float(args.ground),
        spawn=args.spawn,
        ft=args.ft,
        zenoh_config=args.zenoh_config,
        zenoh_key=args.zenoh_key,
        ft_link=args.ft_link,
        out=args.out,
        real_time=args.real_time,
        idle_timeout_s=args.idle_timeout,
        max_steps=args.max_steps,
        quiet=args.quiet,
    )
    return main(_spec(args), opts)


def add_ardupilot_commands(sub: Any) -> None:
    from bridge.cli_options import _cpu_opt, _env, _run_options, _zenoh_opts
    from bridge.px4.cli import _hil_noise

    p = sub.add_parser(
        "ardupilot-sim",
        help="the simulated hexarotor as ArduPilot's physics (JSON SITL over UDP 9002, lockstep)",
        description="Answers ArduPilot's servo packets (arducopter --model JSON) with the plant's "
        "state, one plant step per frame; frame, parameters and Lua scripts in "
        "sitl_models/ardupilot/ (docs/ardupilot.md).",
    )
    _run_options(p)
    p.set_defaults(rate=ARDUPILOT_PHYSICS_RATE_HZ)
    p.add_argument(
        "--host",
        default=_env("ardupilot_sim_host", "127.0.0.1"),
        help="address to bind (0.0.0.0 for an ArduPilot on another host)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=int(_env("ardupilot_sim_port", 9002)),
        help="UDP port ArduPilot sends its servo packets to (its default 9002)",
    )
    p.add_argument(
        "--ground",
        default=_env("ground", "0"),
        metavar="Z|none",
        help="the floor under the landing gear at z_W = Z m (default 0), or none",
    )
    p.add_argument(
        "--spawn",
        choices=("task", "ground"),
        default=_env("spawn", "task"),
        help="task (default): at the task's start pose, held there until ArduPilot "
        "arms; ground: standing on the floor below it, for ArduPilot's own take-off",
    )
    p.add_argument(
        "--hil-noise",
        type=_hil_noise,
        default=_hil_noise(_env("hil_noise", "px4")),
        metavar="px4|off|A,G,M,B",
        help="white noise on the IMU ArduPilot reads, σ accel m/s², gyro rad/s (px4-sim's; "
        "mag and baro σ go to ArduPilot's SIM_MAG_RND/SIM_BARO_RND in thex.parm)",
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
        help="optional MAVLink link for FT_SAMPLE + SIM_GROUND_TRUTH each step, e.g. "
        "udpout:127.0.0.1:14600 to the controller's --truth-link",
    )
    p.add_argument(
        "--out",
        default=_env("out", None),
        metavar="DIR",
        help="write DIR/truth.csv: the true state, contact wrench and FT sample each step",
    )
    p.add_argument("--real-time", action="store_true", help="answer no faster than the wall clock")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=5.0,
        help="wall seconds without a servo packet, once ArduPilot started, before stopping",
    )
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true")
    _cpu_opt(p)
    p.set_defaults(func=cmd_ardupilot_sim)
