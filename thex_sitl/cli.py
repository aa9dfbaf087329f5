"""thex-sitl: acceleration- and jerk-level QP control of a tilted hexarotor in contact, in-process
and over MAVLink."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from thex_sitl.errors import UserError

TASK_CHOICES = ("unconstrained", "constrained", "push-and-slide")


def _task_arg(value: str) -> str:
    if value in TASK_CHOICES or value.replace("_", "-") in TASK_CHOICES:
        return value.replace("_", "-")
    if value.endswith(".toml"):
        if not Path(value).is_file():
            raise argparse.ArgumentTypeError(f"task file not found: {value}")
        return value
    raise argparse.ArgumentTypeError(
        f"unknown task {value!r}; choose one of {', '.join(TASK_CHOICES)} or give a .toml file"
    )


def _rate_arg(text: str) -> float:
    try:
        hz = float(text)
    except ValueError:
        hz = float("nan")
    if not hz > 0 or hz == float("inf"):
        raise argparse.ArgumentTypeError(f"a control rate in Hz > 0, got {text!r}")
    return hz


def _vehicle_arg(value: str) -> str:
    if not Path(value).is_file():
        raise argparse.ArgumentTypeError(f"vehicle file not found: {value}")
    return value


def _ft_vector_arg(text: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) not in (3, 6) or not all(abs(x) < float("inf") for x in v):
        raise argparse.ArgumentTypeError(f"3 or 6 comma-separated numbers (N[, N·m]), got {text!r}")
    return v


def run_spec_vehicle(args: argparse.Namespace) -> dict[str, Any]:
    """The RunSpec fields of ``--vehicle`` / ``--allow-ill-conditioned`` and of the FT sensor's
    bias, drift and compensation (every command that builds a model passes these through)."""
    return {
        "vehicle": getattr(args, "vehicle", None),
        "allow_ill_conditioned": bool(getattr(args, "allow_ill_conditioned", False)),
        "ft_bias_S": tuple(getattr(args, "ft_bias", ()) or ()),
        "ft_drift_S_per_s": tuple(getattr(args, "ft_drift", ()) or ()),
        "ft_compensation": bool(getattr(args, "ft_compensation", False)),
    }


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


def _add_run_options(p: argparse.ArgumentParser) -> None:
    from thex_sitl.sim.spec import MODEL_ERROR_CHOICES, NOISE_CHOICES, PLANT_CHOICES

    p.add_argument(
        "--task",
        type=_task_arg,
        default="push-and-slide",
        help=f"{', '.join(TASK_CHOICES)}, or a task .toml file (default push-and-slide)",
    )
    p.add_argument("--level", choices=("acc", "jerk"), default="jerk", help="controller level")
    p.add_argument(
        "--noise",
        choices=NOISE_CHOICES,
        default="none",
        help="thesis noise condition: FT power 0.01 or IMU power 0.001",
    )
    p.add_argument(
        "--model-error",
        choices=MODEL_ERROR_CHOICES,
        default="none",
        help="controller-side error on M or G (up to ±7%%, one draw per seed)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the run's random generator")
    p.add_argument("--solver", choices=("daqp", "osqp", "quadprog"), default="daqp")
    p.add_argument(
        "--motors",
        choices=("ideal", "first_order"),
        default="ideal",
        help="plant motor model (the thesis used ideal actuators)",
    )
    p.add_argument("--plant", choices=PLANT_CHOICES, default="native", help="plant backend")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the task's)")
    p.add_argument(
        "--rate",
        type=_rate_arg,
        default=None,
        metavar="HZ",
        help="control rate (default: the task's; 250 is a PX4's IMU rate)",
    )

    p.add_argument(
        "--ft-bias",
        type=_ft_vector_arg,
        default=(),
        metavar="FX,FY,FZ[,TX,TY,TZ]",
        help="FT sensor bias in the plant (N, N·m; sensor frame)",
    )
    p.add_argument(
        "--ft-drift",
        type=_ft_vector_arg,
        default=(),
        metavar="FX,FY,FZ[,TX,TY,TZ]",
        help="FT sensor drift in the plant (N/s, N·m/s)",
    )
    p.add_argument(
        "--ft-compensation",
        action="store_true",
        help="controller: tare the FT bias in free flight, remove the tool's gravity "
        "and inertia (vehicle [ft_sensor] tool_mass_kg, tool_com_S_m)",
    )
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="FILE",
        type=_vehicle_arg,
        help="vehicle .toml (default: the task file's 'vehicle' key, else the shipped "
        "sitl_models/fiber_thex/vehicle.toml)",
    )
    p.add_argument(
        "--allow-ill-conditioned",
        action="store_true",
        help="fly a vehicle whose cond(G) exceeds 100 (refused otherwise; printed)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="controller TOML ([controller] table: gains, weights, holonomic, ...; "
        "keys as thex_sitl.control.config.ControllerConfig)",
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
    config_from_dict(table, source=path)  # raises naming the file and the bad key
    return table


def cmd_simulate(args: argparse.Namespace) -> int:
    from thex_sitl.sim.builders import load_inputs, vehicle_label
    from thex_sitl.sim.metrics import format_summary
    from thex_sitl.sim.output import write_outputs
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    spec = RunSpec(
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
    params, task = load_inputs(spec)  # refuses, in one line, a vehicle or task that cannot fly
    print(
        f"thex-sitl simulate: task {spec.task}, {spec.level} level, noise {spec.noise}, "
        f"model error {spec.model_error}, seed {spec.seed}, solver {spec.solver}, "
        f"{spec.plant} plant, {spec.motors} motors"
        + (f", control rate {spec.control_rate_hz:g} Hz" if spec.control_rate_hz else "")
    )
    print(describe_vehicle(params, vehicle_label(spec, task), spec.allow_ill_conditioned))
    t0 = time.perf_counter()
    result = run(spec, params, task)
    wall = time.perf_counter() - t0
    m = result.metrics
    print(
        format_summary(
            m,
            f"  {m.steps} steps, {m.duration_s:.1f} s simulated in {wall:.2f} s "
            f"({m.duration_s / wall:.1f}x real time)",
        )
    )
    for verdict in result.ft_tare:
        print(f"  FT tare: {verdict}")
    if args.out is not None:
        paths = write_outputs(result, Path(args.out), plots=not args.no_plots)
        print(f"  wrote {len(paths)} files to {args.out}: " + ", ".join(p.name for p in paths))
    return 0


def _add_campaign_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "campaign", help="run a campaign file (many runs; resumable) and report the thesis' tables"
    )
    p.add_argument("file", help="campaign .toml (e.g. sitl_models/campaigns/thesis_tables.toml)")
    p.add_argument(
        "--out",
        required=True,
        help="result directory (runs.jsonl, tables.md, ...); rerun the same command to resume",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: all cores; dask: LocalCluster size)",
    )
    p.add_argument(
        "--executor",
        choices=("local", "dask"),
        default="local",
        help="local process pool, or a dask.distributed cluster",
    )
    p.add_argument(
        "--scheduler", default=None, help="dask scheduler address (default: start a LocalCluster on loopback)"
    )
    p.add_argument("--retry-failed", action="store_true", help="rerun runs recorded as failed")
    p.add_argument(
        "--report-only", action="store_true", help="only (re)write the report from the runs already recorded"
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args: argparse.Namespace) -> int:
    from thex_sitl.sim.campaign import ResultStore, load_campaign, run_campaign
    from thex_sitl.sim.report import write_report

    campaign = load_campaign(args.file)
    n = sum(r.runs for r in campaign.rows)
    if args.report_only:
        store = ResultStore(args.out, campaign)
        store.open()
        paths = write_report(campaign, store, plots=not args.no_plots)
        print(f"thex-sitl campaign: wrote {', '.join(p.name for p in paths)} to {args.out}")
        return 0
    print(
        f"thex-sitl campaign {campaign.name}: {len(campaign.rows)} rows, {n} runs, "
        f"hash {campaign.hash[:12]} -> {args.out}"
    )
    out = run_campaign(
        campaign,
        args.out,
        workers=args.workers,
        executor=args.executor,
        scheduler=args.scheduler,
        retry_failed=args.retry_failed,
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    rate = out.sim_s / out.wall_s if out.wall_s > 0 else float("nan")
    print(
        f"  {out.ran} runs this session ({out.done_before} already done), {out.failed} failed, "
        f"{out.wall_s:.1f} s wall, {out.sim_s:.0f} s simulated ({rate:.1f}x real time overall)"
    )
    if out.interrupted:
        print(
            "thex-sitl campaign: interrupted; finished runs are saved, rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    print(f"  report: {Path(args.out) / 'tables.md'}")
    return 1 if out.failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="thex-sitl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("simulate", help="fly a task in-process and report the thesis' metrics")
    _add_run_options(p)
    p.add_argument("--out", default=None, help="directory for log.csv, metrics.json and plots")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=cmd_simulate)
    _add_campaign_command(sub)
    from bridge.cli import add_commands  # the SITL subcommands: plant, controller, demo, ...

    add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except UserError as exc:
        print(f"thex-sitl: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        # Optional extras (jsbsim, pymavlink, zenoh, dask) say which package to install.
        print(f"thex-sitl: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as exc:
        # Parameter/task file problems carry the file and key in the message.
        print(f"thex-sitl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("thex-sitl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
