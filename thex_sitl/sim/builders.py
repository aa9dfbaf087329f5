"""The inputs of a run and the objects it flies, from its :class:`~thex_sitl.sim.spec.RunSpec`:
vehicle and task (checked against each other), random streams, plant, controller, length.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, QpController, make_controller
from thex_sitl.model.params import VehicleParams, default_vehicle, load_vehicle
from thex_sitl.model.so3 import Array, quat_to_rot
from thex_sitl.sim.model_error import perturb_model
from thex_sitl.sim.motors import make_motors
from thex_sitl.sim.plant import Plant
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task, check_reachable, load_task


def build_plant(spec: RunSpec, params: VehicleParams, task: Task) -> Plant:
    motors = make_motors(spec.motors, params)
    dt = 1.0 / task.control_rate_hz
    if spec.plant == "jsbsim":
        from thex_sitl.sim.jsbsim_plant import JsbsimPlant  # optional backend

        return JsbsimPlant(params, wall=task.wall, motors=motors, dt_s=dt)  # type: ignore[return-value]
    return Plant(params, wall=task.wall, motors=motors, dt_s=dt)


def build_controller(
    spec: RunSpec, params: VehicleParams, task: Task, rng: np.random.Generator
) -> QpController:
    cfg = ControllerConfig(level=spec.level, dt_s=1.0 / task.control_rate_hz, solver=spec.solver)
    if spec.controller:
        from thex_sitl.control.config import config_from_dict

        cfg = config_from_dict(
            spec.controller,
            source="controller overrides",
            level=spec.level,
            dt_s=cfg.dt_s,
            solver=spec.solver,
        )
    ctrl_params, ctrl_G = perturb_model(params, spec.model_error, spec.model_error_max, rng)
    model = ControllerModel(
        ctrl_params,
        ctrl_G,
        task.wall,
        task.contact,
        contact_on_N=task.contact_on_N,
        contact_off_N=task.contact_off_N,
    )
    return make_controller(model, cfg)


def task_of(spec: RunSpec) -> Task:
    """The run's task: its file, with the spec's control rate when one is given."""
    task = load_task(spec.task)
    if spec.control_rate_hz is not None:
        task = replace(task, control_rate_hz=float(spec.control_rate_hz))
    return task


def spawn_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(rng_model, rng_sensors) of a run: the controller's model-error draw and the sensors'
    noise come from independent streams of one SeedSequence, so splitting the loop across two
    processes (SITL) draws exactly the same numbers as the in-process run."""
    rng_model, rng_sensors = np.random.default_rng(np.random.SeedSequence(seed)).spawn(2)
    return rng_model, rng_sensors


def load_inputs(
    spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None
) -> tuple[VehicleParams, Task]:
    """(vehicle, task) of a run: those given, else loaded from the spec (vehicle: ``spec.vehicle``,
    else the task file's ``vehicle`` key, else the shipped one), checked against each other
    before anything flies (:func:`thex_sitl.sim.task.check_reachable`; the vehicle's own checks
    run when it is loaded). Raises ParameterError / TaskError (ValueError) naming file and key."""
    task = task or task_of(spec)
    if params is None:
        path = spec.vehicle or task.vehicle_path
        params = (
            default_vehicle()
            if path is None
            else load_vehicle(path, allow_ill_conditioned=spec.allow_ill_conditioned)
        )
    check_reachable(task, params)
    return params, task


def vehicle_label(spec: RunSpec, task: Task) -> str:
    """The vehicle file of a run as the user named it (no machine path for the shipped one)."""
    return spec.vehicle or task.vehicle_path or "shipped sitl_models/fiber_thex/vehicle.toml"


def n_steps(spec: RunSpec, task: Task) -> int:
    """Control periods of a run."""
    return round((spec.duration_s or task.duration_s) * task.control_rate_hz)


def start_hover(params: VehicleParams, task: Task) -> Array:
    """ω² of the hover allocation at the task's initial attitude (the plant starts on it)."""
    from thex_sitl.model.wrench import hover_omega2

    return hover_omega2(params, quat_to_rot(task.initial_q_WB))
