"""Options shared by the ``thex-sitl`` SITL subcommands (``bridge/cli.py`` and each flight
stack's ``cli.py``): the run spec, the compose file's environment defaults (``THEX_<OPTION>``),
CPU pinning and the FT topic's Zenoh options. A stack's commands import them from here, not
from ``bridge.cli`` (which imports the stacks' commands)."""

from __future__ import annotations

import argparse
import os
from typing import Any


def _env(name: str, default: Any) -> Any:
    return os.environ.get(f"THEX_{name.upper()}", default)


def _spec(args: argparse.Namespace) -> Any:
    from thex_sitl.cli import controller_overrides, run_spec_vehicle
    from thex_sitl.sim.spec import RunSpec

    return RunSpec(
        task=args.task,
        level=args.level,
        noise=args.noise,
        model_error=args.model_error,
        seed=args.seed,
        solver=args.solver,
        motors=args.motors,
        plant=args.plant,
        duration_s=args.duration,
        control_rate_hz=args.rate,
        controller=controller_overrides(args.config),
        **run_spec_vehicle(args),
    )


def _run_options(p: argparse.ArgumentParser) -> None:
    from thex_sitl.cli import _add_run_options

    _add_run_options(p)
    # environment defaults for the compose file
    dur = _env("duration", "")
    p.set_defaults(
        task=_env("task", "push-and-slide"),
        level=_env("level", "jerk"),
        vehicle=_env("vehicle", None),
        seed=int(_env("seed", 0)),
        noise=_env("noise", "none"),
        duration=float(dur) if dur else None,
    )


def _cpu_opt(p: argparse.ArgumentParser, default: str = "none") -> None:
    from bridge.cpu import resolve

    def cpu_arg(text: str) -> str:
        try:
            resolve(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text

    p.add_argument(
        "--cpu",
        default=_env("cpu", default),
        type=cpu_arg,
        metavar="N|auto|none",
        help="pin the process to this CPU; give a lockstep plant and controller the "
        f"same one: they take turns, and a wake-up across CPUs costs more than "
        f"sharing one (bridge/cpu.py; default {default})",
    )


def pin_cpu(args: argparse.Namespace) -> None:
    from bridge.cpu import pin

    pin(args.cpu)


def _zenoh_opts(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--zenoh-config",
        default=_env("zenoh_config", None),
        help="Zenoh JSON5 config (default: loopback-only peer, bridge/zenoh_loopback.json5)",
    )
    p.add_argument(
        "--zenoh-key",
        default=_env("zenoh_key", None),
        help="key expression of the FT topic (default rt/thex/ft/wrench)",
    )
