"""thex-sitl: acceleration- and jerk-level QP control of a tilted hexarotor in contact, in-process
and over MAVLink."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from thex_sitl.cli_fields import Group, add_options, option, options_from
from thex_sitl.errors import InputError, UserError
from thex_sitl.run_options import RunOptions, describe_vehicle

# The optional extras' modules (pyproject.toml [project.optional-dependencies]) and their extra
OPTIONAL_MODULES = {
    "pymavlink": "mavlink",
    "serial": "mavlink",
    "zenoh": "zenoh",
    "mavsdk": "mavsdk",
    "jsbsim": "jsbsim",
    "dask": "dask",
    "distributed": "dask",
}


@dataclass
class SimulateOptions(RunOptions):
    """``thex-sitl simulate``: a run, and where its results go."""

    out: str | None = option(
        "--out", default=None, group=Group.OUTPUT, help="directory for log.csv, metrics.json and plots"
    )
    plots: bool = option(
        "--no-plots", inverted=True, default=True, group=Group.OUTPUT, help="skip the PNG plots"
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    from thex_sitl.sim.builders import load_inputs, vehicle_label
    from thex_sitl.sim.metrics import format_summary
    from thex_sitl.sim.output import write_outputs
    from thex_sitl.sim.runner import run

    opts = options_from(SimulateOptions, args)
    spec = opts.spec()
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
    if opts.out is not None:
        paths = write_outputs(result, Path(opts.out), plots=opts.plots)
        print(f"  wrote {len(paths)} files to {opts.out}: " + ", ".join(p.name for p in paths))
    return 0


@dataclass
class CampaignOptions:
    """``thex-sitl campaign``: which campaign file, where its results go, how it runs."""

    file: str = option(help="campaign .toml (e.g. sitl_models/campaigns/thesis_tables.toml)")
    out: str = option(
        "--out",
        group=Group.OUTPUT,
        help="result directory (runs.jsonl, tables.md, ...); rerun the same command to resume",
    )
    workers: int | None = option(
        "--workers",
        type=int,
        default=None,
        group=Group.PROCESS,
        help="worker processes (default: all cores; dask: LocalCluster size)",
    )
    executor: str = option(
        "--executor",
        choices=("local", "dask"),
        default="local",
        group=Group.PROCESS,
        help="local process pool, or a dask.distributed cluster",
    )
    scheduler: str | None = option(
        "--scheduler",
        default=None,
        group=Group.PROCESS,
        help="dask scheduler address (default: start a LocalCluster on loopback)",
    )
    retry_failed: bool = option(
        "--retry-failed", action="store_true", group=Group.PROCESS, help="rerun runs recorded as failed"
    )
    report_only: bool = option(
        "--report-only",
        action="store_true",
        group=Group.OUTPUT,
        help="only (re)write the report from the runs already recorded",
    )
    plots: bool = option(
        "--no-plots", inverted=True, default=True, group=Group.OUTPUT, help="skip the PNG plots"
    )
    progress: bool = option(
        "--no-progress", inverted=True, default=True, group=Group.OUTPUT, help="no progress bar"
    )


def cmd_campaign(args: argparse.Namespace) -> int:
    from thex_sitl.sim.campaign import ResultStore, load_campaign, run_campaign
    from thex_sitl.sim.report import write_report

    opts = options_from(CampaignOptions, args)
    campaign = load_campaign(opts.file)
    n = sum(r.runs for r in campaign.rows)
    if opts.report_only:
        store = ResultStore(opts.out, campaign)
        store.open()
        paths = write_report(campaign, store, plots=opts.plots)
        print(f"thex-sitl campaign: wrote {', '.join(p.name for p in paths)} to {opts.out}")
        return 0
    print(
        f"thex-sitl campaign {campaign.name}: {len(campaign.rows)} rows, {n} runs, "
        f"hash {campaign.hash[:12]} -> {opts.out}"
    )
    out = run_campaign(
        campaign,
        opts.out,
        workers=opts.workers,
        executor=opts.executor,
        scheduler=opts.scheduler,
        retry_failed=opts.retry_failed,
        progress=opts.progress,
        plots=opts.plots,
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
    print(f"  report: {Path(opts.out) / 'tables.md'}")
    return 1 if out.failed else 0


def build_parser() -> argparse.ArgumentParser:
    from bridge.cli import add_commands  # the SITL subcommands: plant, controller, demo, ...

    parser = argparse.ArgumentParser(prog="thex-sitl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("simulate", help="fly a task in-process and report the thesis' metrics")
    add_options(p, SimulateOptions, use_env=False)  # THEX_* configure the services, not this
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser(
        "campaign", help="run a campaign file (many runs; resumable) and report the thesis' tables"
    )
    add_options(p, CampaignOptions)
    p.set_defaults(func=cmd_campaign)
    add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except InputError as exc:  # a file or value of the user's: the message names it
        print(f"thex-sitl: error: {exc}", file=sys.stderr)
        return 2
    except UserError as exc:
        print(f"thex-sitl: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:  # not a path of the user's: a bug or the machine's, traceback
            raise
        print(f"thex-sitl: error: {exc.strerror}: {exc.filename}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        # an optional extra not installed is the user's to fix; any other import failing is a bug
        extra = OPTIONAL_MODULES.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        print(f"thex-sitl: {exc} (pip install 'thex-sitl[{extra}]')", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("thex-sitl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
