"""``thex-sitl ardupilot-sim`` (registered from :mod:`bridge.cli`)."""

from __future__ import annotations

import argparse
from typing import Any

from bridge.ardupilot.json_sim import ArduPilotSimOptions
from bridge.cli_options import CpuOptions
from thex_sitl.cli_fields import add_options, options_from
from thex_sitl.run_options import RunOptions

# ArduPilot's JSON physics runs at whatever rate our timestamps give it; ArduCopter's main loop
# runs at 400 Hz (SCHED_LOOP_RATE) and its SITL models run at 1200 Hz by default: 1 kHz physics
# keeps several frames per loop and is a multiple of the controllers' 250 Hz
ARDUPILOT_PHYSICS_RATE_HZ = 1000.0


def cmd_ardupilot_sim(args: argparse.Namespace) -> int:
    from bridge.ardupilot.json_sim import main

    options_from(CpuOptions, args).pin()
    return main(options_from(RunOptions, args).spec(), options_from(ArduPilotSimOptions, args))


def add_ardupilot_commands(sub: Any) -> None:
    p = sub.add_parser(
        "ardupilot-sim",
        help="the simulated hexarotor as ArduPilot's physics (JSON SITL over UDP 9002, lockstep)",
        description="Answers ArduPilot's servo packets (arducopter --model JSON) with the plant's "
        "state, one plant step per frame; frame, parameters and Lua scripts in "
        "sitl_models/ardupilot/ (docs/ardupilot.md).",
    )
    add_options(p, RunOptions, ArduPilotSimOptions, CpuOptions, defaults={"rate": ARDUPILOT_PHYSICS_RATE_HZ})
    p.set_defaults(func=cmd_ardupilot_sim)
