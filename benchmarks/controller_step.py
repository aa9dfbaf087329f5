"""Timing of one full control step (QP built + solved) per level, solver and contact state,
and of whole closed-loop runs as a multiple of real time. Prints figures; never asserts.

    python benchmarks/controller_step.py [--steps 15000] [--solvers daqp,osqp,quadprog] [--repeat 3]

Method: fly the push-and-slide task in-process, replay the recorded measurements and references
through a fresh controller and time each ``step`` with perf_counter_ns (so every solver sees the
same inputs); free-flight and in-contact steps are reported separately.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from thex_sitl.model.params import default_vehicle
from thex_sitl.sim.builders import build_controller, build_plant
from thex_sitl.sim.builders import start_hover as _hover
from thex_sitl.sim.runner import run
from thex_sitl.sim.sensors import SensorSuite, thesis_noise
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import load_task


def record(task_name: str, level: str, steps: int) -> tuple[list, list, object]:
    params, task = default_vehicle(), load_task(task_name)
    spec = RunSpec(task=task_name, level=level)
    rng = np.random.default_rng(0)
    plant = build_plant(spec, params, task)
    plant.reset(task.initial_position_W, task.initial_q_WB, omega_rad_s=np.sqrt(_hover(params, task)))
    sensors = SensorSuite(params, thesis_noise("none"), rng, task.dt_s, wall=task.wall)
    ctrl = build_controller(spec, params, task, rng)
    traj = task.reference()
    meas = sensors.measure(plant)
    ctrl.reset(meas)
    ms, refs = [], []
    for k in range(min(steps, task.n_steps)):
        ref = traj.at(k * task.dt_s)
        ms.append(meas)
        refs.append(ref)
        cmd = ctrl.step(meas, ref)
        plant.step(cmd.omega_rad_s)
        meas = sensors.measure(plant)
    return ms, refs, (spec, params, task)


def time_steps(level: str, solver: str, ms: list, refs: list, ctx: tuple) -> dict[str, np.ndarray]:
    spec, params, task = ctx
    spec = RunSpec(task=spec.task, level=level, solver=solver)
    ctrl = build_controller(spec, params, task, np.random.default_rng(0))
    ctrl.reset(ms[0])
    free, contact = [], []
    for meas, ref in zip(ms, refs, strict=True):
        t0 = time.perf_counter_ns()
        cmd = ctrl.step(meas, ref)
        dt = (time.perf_counter_ns() - t0) / 1e3
        (contact if cmd.in_contact else free).append(dt)
    return {"free": np.array(free), "contact": np.array(contact)}


def breakdown(n: int = 5000) -> dict[str, tuple[float, float]]:
    """Median/p99 µs of each part of a period, timed on the same state (repeated calls)."""
    from thex_sitl.sim.sides import ControllerSide, SimSide

    spec = RunSpec(task="push-and-slide", level="jerk")
    sim, ctl = SimSide(spec), ControllerSide(spec)
    ctl.reset(sim.meas)
    meas = sim.meas
    for k in range(6000):
        cmd = ctl.step(k, meas, sim.truth())
        meas = sim.step(cmd.omega_rad_s)
    ref = ctl.traj.at(6.0)
    inner = ctl.ctrl.controller
    truth = sim.truth()
    omega = cmd.omega_rad_s.copy()  # held: the plant drifts a little over the timed calls
    fresh = iter([replace(meas, t_s=meas.t_s + (i + 1) * 1e-3) for i in range(n)])
    parts = {
        "plant step (motors + RK4)": lambda: sim.plant.step(omega),
        "sensors (measure)": lambda: sim.sensors.measure(sim.plant),
        "truth for the log": sim.truth,
        "reference (traj.at)": lambda: ctl.traj.at(6.0),
        "controller step (build + solve)": lambda: inner.step(meas, ref),
        # fresh timestamps: a repeated one is rejected as stale (not the nominal path)
        "supervisor + controller step": lambda: ctl.ctrl.step(next(fresh), ref),
        "log row": lambda: ctl.log_row(100, ref, meas, cmd, truth),
    }
    out = {}
    for name, fn in parts.items():
        ts = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter_ns()
            fn()
            ts[i] = (time.perf_counter_ns() - t0) / 1e3
        out[name] = (float(np.median(ts)), float(np.percentile(ts, 99)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15000, help="control steps recorded (max: task)")
    ap.add_argument("--solvers", default="daqp,osqp,quadprog")
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop runs per task and level")
    args = ap.parse_args()

    print("One control step (measurement in -> command out, QP built + solved), push-and-slide")
    print(f"{'level':6} {'solver':9} {'phase':8} {'n':>6} {'median µs':>10} {'p99 µs':>9}")
    for level in ("acc", "jerk"):
        ms, refs, ctx = record("push-and-slide", level, args.steps)
        for solver in args.solvers.split(","):
            res = time_steps(level, solver, ms, refs, ctx)
            for phase, x in res.items():
                if x.size:
                    print(
                        f"{level:6} {solver:9} {phase:8} {x.size:6d} {np.median(x):10.1f} "
                        f"{np.percentile(x, 99):9.1f}"
                    )

    print("\nWhere one closed-loop period goes (push-and-slide, jerk, daqp, in contact at t = 6 s):")
    for name, us in breakdown().items():
        print(f"  {name:34s} median {us[0]:6.1f} µs   p99 {us[1]:6.1f} µs")

    print("\nClosed loop in-process (plant + sensors + supervisor + controller + log), daqp, 1 kHz;")
    print(f"median of {args.repeat} runs (best in brackets)")
    print(f"{'task':15} {'level':6} {'sim s':>6} {'wall s':>7} {'x real time':>12}")
    for task in ("unconstrained", "constrained", "push-and-slide"):
        for level in ("acc", "jerk"):
            walls = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                r = run(RunSpec(task=task, level=level))
                walls.append(time.perf_counter() - t0)
            sim, wall = r.metrics.duration_s, float(np.median(walls))
            print(f"{task:15} {level:6} {sim:6.1f} {wall:7.2f} {sim / wall:12.1f} ({sim / min(walls):.1f})")


if __name__ == "__main__":
    main()
