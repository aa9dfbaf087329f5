"""The options of a run (task, level, noise, seed, solver, vehicle, ...), declared once for every
command that flies one: ``simulate`` and the bridge's ``plant``, ``controller``, ``px4-sim``,
``ardupilot-sim`` (``demo``, ``hil-check`` and ``ft-node`` take some of them).

:class:`RunOptions` is the command line's side of :class:`thex_sitl.sim.spec.RunSpec`
(:meth:`RunOptions.spec`); the ``*_option`` functions are the fields other commands reuse."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from thex_sitl.cli_fields import Group, option
from thex_sitl.control.solvers import DEFAULT_SOLVER, SOLVER_NAMES
from thex_sitl.errors import InputError, UserError
from thex_sitl.sim.campaign_spec import LEVEL_CHOICES, TASK_CHOICES
from thex_sitl.sim.spec import (
    MODEL_ERROR_CHOICES,
    NOISE_CHOICES,
    PLANT_CHOICES,
    Level,
    ModelError,
    Motors,
    Noise,
    PlantBackend,
    RunSpec,
    Solver,
)


def task_arg(value: str) -> str:
    """A shipped task's name (``push_and_slide`` too) or an existing task ``.toml`` file."""
    if value in TASK_CHOICES or value.replace("_", "-") in TASK_CHOICES:
        return value.replace("_", "-")
    if value.endswith(".toml"):
        if not Path(value).is_file():
            raise argparse.ArgumentTypeError(f"task file not found: {value}")
        return value
    raise argparse.ArgumentTypeError(
        f"unknown task {value!r}; choose one of {', '.join(TASK_CHOICES)} or give a .toml file"
    )


def rate_arg(text: str) -> float:
    """A control rate in Hz: finite and > 0."""
    try:
        hz = float(text)
    except ValueError:
        hz = float("nan")
    if not hz > 0 or hz == float("inf"):
        raise argparse.ArgumentTypeError(f"a control rate in Hz > 0, got {text!r}")
    return hz


def vehicle_arg(value: str) -> str:
    if not Path(value).is_file():
        raise argparse.ArgumentTypeError(f"vehicle file not found: {value}")
    return value


def ft_vector_arg(text: str) -> tuple[float, ...]:
    """3 (force) or 6 (force, torque) finite comma-separated numbers."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) not in (3, 6) or not all(abs(x) < float("inf") for x in v):
        raise argparse.ArgumentTypeError(f"3 or 6 comma-separated numbers (N[, N·m]), got {text!r}")
    return v


# The fields that commands other than the full run's reuse (demo, hil-check, ft-node): their own
# help where they mean less than a run's (a plain task name, no override), the same flags.


def task_option(**kw: Any) -> Any:
    kw.setdefault("help", f"{', '.join(TASK_CHOICES)}, or a task .toml file (default push-and-slide)")
    return option("--task", default="push-and-slide", group=Group.TASK, **kw)


def level_option(**kw: Any) -> Any:
    return option("--level", choices=LEVEL_CHOICES, default="jerk", group=Group.TASK, **kw)


def seed_option(**kw: Any) -> Any:
    return option("--seed", type=int, default=0, group=Group.TASK, **kw)


def duration_option(**kw: Any) -> Any:
    return option("--duration", type=float, default=None, group=Group.TASK, **kw)


def vehicle_option(help: str = "vehicle .toml (default: the task's, else the shipped fiber_thex)") -> Any:
    return option(
        "--vehicle",
        default=None,
        metavar="FILE",
        type=vehicle_arg,
        env="vehicle",
        group=Group.VEHICLE,
        help=help,
    )


def allow_ill_conditioned_option(help: str = "fly a vehicle whose cond(G) exceeds 100") -> Any:
    return option("--allow-ill-conditioned", action="store_true", group=Group.VEHICLE, help=help)


def config_option(help: str) -> Any:
    return option("--config", default=None, metavar="FILE", group=Group.CONTROLLER, help=help)


@dataclass
class RunOptions:
    """What a run flies: the command line's side of RunSpec (:meth:`spec`)."""

    task: str = task_option(type=task_arg, env="task")
    level: Level = level_option(help="controller level", env="level")
    noise: Noise = option(
        "--noise",
        choices=NOISE_CHOICES,
        default="none",
        env="noise",
        group=Group.TASK,
        help="thesis noise condition: FT power 0.01 or IMU power 0.001",
    )
    model_error: ModelError = option(
        "--model-error",
        choices=MODEL_ERROR_CHOICES,
        default="none",
        group=Group.TASK,
        help="controller-side error on M or G (up to ±7%%, one draw per seed)",
    )
    seed: int = seed_option(help="seed of the run's random generator", env="seed")
    solver: Solver = option(
        "--solver", choices=SOLVER_NAMES, default=DEFAULT_SOLVER, group=Group.CONTROLLER, help="QP solver"
    )
    motors: Motors = option(
        "--motors",
        choices=("ideal", "first_order"),
        default="ideal",
        group=Group.VEHICLE,
        help="plant motor model (the thesis used ideal actuators)",
    )
    plant: PlantBackend = option(
        "--plant", choices=PLANT_CHOICES, default="native", group=Group.VEHICLE, help="plant backend"
    )
    duration: float | None = duration_option(help="seconds (default: the task's)", env="duration")
    rate: float | None = option(
        "--rate",
        type=rate_arg,
        default=None,
        metavar="HZ",
        group=Group.TASK,
        help="control rate (default: the task's; 250 is a PX4's IMU rate)",
    )
    ft_bias: tuple[float, ...] = option(
        "--ft-bias",
        type=ft_vector_arg,
        default=(),
        metavar="FX,FY,FZ[,TX,TY,TZ]",
        group=Group.VEHICLE,
        help="FT sensor bias in the plant (N, N·m; sensor frame)",
    )
    ft_drift: tuple[float, ...] = option(
        "--ft-drift",
        type=ft_vector_arg,
        default=(),
        metavar="FX,FY,FZ[,TX,TY,TZ]",
        group=Group.VEHICLE,
        help="FT sensor drift in the plant (N/s, N·m/s)",
    )
    ft_compensation: bool = option(
        "--ft-compensation",
        action="store_true",
        group=Group.CONTROLLER,
        help="controller: tare the FT bias in free flight, remove the tool's gravity "
        "and inertia (vehicle [ft_sensor] tool_mass_kg, tool_com_S_m)",
    )
    vehicle: str | None = vehicle_option(
        help="vehicle .toml (default: the task file's 'vehicle' key, else the shipped "
        "sitl_models/fiber_thex/vehicle.toml)"
    )
    allow_ill_conditioned: bool = allow_ill_conditioned_option(
        help="fly a vehicle whose cond(G) exceeds 100 (refused otherwise; printed)"
    )
    config: str | None = config_option(
        help="controller TOML ([controller] table: gains, weights, holonomic, ...; "
        "keys as thex_sitl.control.config.ControllerConfig)"
    )

    def spec(self) -> RunSpec:
        """The run this flies (the controller file read and checked: a bad key stops here)."""
        return RunSpec(
            task=self.task,
            level=self.level,
            noise=self.noise,
            model_error=self.model_error,
            seed=self.seed,
            solver=self.solver,
            motors=self.motors,
            plant=self.plant,
            duration_s=self.duration,
            control_rate_hz=self.rate,
            controller=controller_overrides(self.config),
            vehicle=self.vehicle,
            allow_ill_conditioned=self.allow_ill_conditioned,
            ft_bias_S=tuple(self.ft_bias),
            ft_drift_S_per_s=tuple(self.ft_drift),
            ft_compensation=self.ft_compensation,
        )


def controller_overrides(path: str | None) -> dict[str, object]:
    """The [controller] table of a TOML file, validated against ControllerConfig."""
    if path is None:
        return {}
    import tomllib

    from thex_sitl.control.config import config_from_dict

    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise UserError(f"controller config not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from exc
    table = doc.get("controller", doc)
    if not isinstance(table, dict):
        raise UserError(f"{path}: [controller] must be a table")
    try:
        config_from_dict(table, source=path)
    except ValueError as exc:  # the user's file: the message names the file and the bad key
        raise InputError(str(exc)) from exc
    return table


def describe_vehicle(params: object, label: str, allow_ill_conditioned: bool) -> str:
    """One line: which vehicle flies, its mass, cond(G) and hover speed (and the override)."""
    from thex_sitl.model.allocation import COND_G_MAX
    from thex_sitl.model.params import VehicleParams, cond_G
    from thex_sitl.model.wrench import hover_omega2

    assert isinstance(params, VehicleParams)
    cond = cond_G(params)
    hover = float(hover_omega2(params).max()) ** 0.5
    line = (
        f"  vehicle {params.name} ({label}): {params.mass_kg:g} kg, cond(G) {cond:.3g}, "
        f"hover {hover:.1f} rad/s of {params.omega_min_rad_s:.1f}..{params.omega_max_rad_s:.1f}"
    )
    if cond > COND_G_MAX and allow_ill_conditioned:
        line += (
            f"\n  WARNING: cond(G) = {cond:.3g} exceeds {COND_G_MAX:g}; flown only because of "
            "--allow-ill-conditioned"
        )
    return line
