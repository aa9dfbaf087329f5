"""``thex-sitl demo``: the plant and the controller as two processes over MAVLink on loopback.

Free loopback UDP ports are picked at start; the plant runs the lockstep clock and exits after
the flight; the controller prints the summary and writes log, metrics and plots to ``--out``.
Both processes are killed on any exit path.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass

from bridge.cli_options import CpuOptions
from bridge.mavlink.link import free_port
from thex_sitl.cli_fields import Group, option
from thex_sitl.run_options import (
    allow_ill_conditioned_option,
    config_option,
    duration_option,
    level_option,
    seed_option,
    task_option,
    vehicle_option,
)
from thex_sitl.sim.spec import Level


@dataclass
class DemoOptions(CpuOptions):
    """``thex-sitl demo``: what the pair flies and where its results go (and, CpuOptions, the
    CPU both processes share)."""

    out: str = option(
        "--out", default="out/demo", group=Group.OUTPUT, help="directory for log, metrics, plots"
    )
    level: Level = level_option(help="controller level")
    task: str = task_option(help="a shipped task or a task .toml file (default push-and-slide)")
    vehicle: str | None = vehicle_option()
    allow_ill_conditioned: bool = allow_ill_conditioned_option()
    seed: int = seed_option(help="seed of the run's random generator")
    duration: float | None = duration_option(help="seconds (default: the task's)")
    plots: bool = option(
        "--no-plots", inverted=True, default=True, group=Group.OUTPUT, help="skip the PNG plots"
    )
    config: str | None = config_option(
        help="TOML with a [controller] table of gain/option overrides (as simulate's)"
    )
    ft: str = option(
        "--ft",
        choices=("mavlink", "netft"),
        default="mavlink",
        group=Group.FT,
        help="FT path: MAVLink (default), or netft: the plant serves it as an ATI Net "
        "F/T (RDT emulator), thex-sitl ft-node publishes it on Zenoh",
    )


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "thex_sitl.cli", *args]


def spawn_pair(
    plant_args: list[str], ctrl_args: list[str], env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[bytes], list[str]]:
    """Start a lockstep plant on free UDP ports; return it and the controller's --connect args."""
    p_plant, p_ctrl = free_port(), free_port()
    plant = subprocess.Popen(
        _cmd(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p_plant}:{p_ctrl}",
            "--exit-after-flight",
            "--quiet",
            *plant_args,
        ),
        env=env,
    )
    return plant, [*ctrl_args, "--connect", f"udp:127.0.0.1:{p_ctrl}"]


def demo(opts: DemoOptions) -> int:
    from bridge.cpu import resolve

    common = ["--task", opts.task, "--level", opts.level, "--seed", str(opts.seed)]
    cpu = resolve(opts.cpu)  # both halves on one CPU: they take turns (bridge/cpu.py)
    if cpu is not None:
        common += ["--cpu", str(cpu)]
    if opts.duration is not None:
        common += ["--duration", str(opts.duration)]
    if opts.vehicle is not None:
        common += ["--vehicle", os.path.abspath(opts.vehicle)]
    if opts.allow_ill_conditioned:
        common += ["--allow-ill-conditioned"]
    if opts.config is not None:
        from thex_sitl.run_options import controller_overrides

        controller_overrides(opts.config)  # a bad file stops here, once, naming the key
        common += ["--config", os.path.abspath(opts.config)]
    # Vehicle and task checked here, once, before any process starts (each process would
    # refuse them again, both printing the same error after the other had started)
    from thex_sitl.sim.builders import load_inputs
    from thex_sitl.sim.spec import RunSpec

    load_inputs(
        RunSpec(
            task=opts.task,
            level=opts.level,
            seed=opts.seed,
            vehicle=os.path.abspath(opts.vehicle) if opts.vehicle else None,
            allow_ill_conditioned=bool(opts.allow_ill_conditioned),
        )
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [os.getcwd(), env.get("PYTHONPATH", "")] if p)
    print(
        f"thex-sitl demo: {opts.task} at the {opts.level} level, plant and controller as two "
        "processes over MAVLink (UDP loopback, lockstep"
        + (f", both on CPU {cpu})" if cpu is not None else ")"),
        flush=True,
    )
    from thex_sitl.warmup import warm_up

    # Compile the kernels once here (about 15 s on a new machine), so the two processes load
    # them from the cache instead of both compiling at start-up.
    warm_s = warm_up()
    if warm_s > 5.0:
        print(
            f"thex-sitl demo: compiled the numba kernels in {warm_s:.0f} s (cached for later runs)",
            flush=True,
        )
    t0 = time.perf_counter()
    plant_args, ctrl_extra = list(common), []
    node = None
    if opts.ft == "netft":  # plant → RDT (emulated ATI Net F/T) → ft-node → Zenoh → controller
        import socket

        rport = free_port()
        env["THEX_ZENOH_PORT"] = str(free_port(socket.SOCK_STREAM))
        plant_args += ["--ft", "netft", "--rdt-port", str(rport)]
        ctrl_extra = ["--ft", "zenoh", "--ft-wait", "30"]
        print(
            f"thex-sitl demo: FT as an emulated ATI Net F/T (RDT, udp {rport}) -> ft-node -> "
            f"Zenoh (tcp {env['THEX_ZENOH_PORT']}) -> controller",
            flush=True,
        )
    plant, ctrl_args = spawn_pair(plant_args, common, env)
    ctrl = None
    try:
        if opts.ft == "netft":
            node = subprocess.Popen(
                _cmd(
                    "ft-node",
                    "--sensor",
                    f"netft:127.0.0.1:{rport}",
                    "--counts-per-force",
                    "1000000",
                    "--counts-per-torque",
                    "1000000",
                    "--stamp",
                    "sequence",
                    "--quiet",
                ),
                env=env,
            )
        out = ["--out", opts.out] + ([] if opts.plots else ["--no-plots"])
        ctrl = subprocess.Popen(_cmd("controller", *ctrl_args, *ctrl_extra, *out), env=env)
        rc = ctrl.wait()
        try:
            plant.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        if node is not None:  # its closing stats line (rate, latency, health) before ours
            node.terminate()
            try:
                node.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        print(f"thex-sitl demo: done in {time.perf_counter() - t0:.1f} s (controller exit {rc})", flush=True)
        return rc
    finally:
        for p in (ctrl, plant, node):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    p.kill()
