"""The in-process closed loop: task → reference, plant + sensors, controller, log, metrics.

One run is fully described by a :class:`RunSpec`; the same spec and seed give the same numbers
bit for bit (all randomness from one ``numpy.random.Generator`` per run, spawned from the seed).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, QpController, make_controller
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import Array, quat_to_rot
from thex_sitl.sim.metrics import RunMetrics, compute_metrics
from thex_sitl.sim.model_error import perturb_model
from thex_sitl.sim.motors import make_motors
from thex_sitl.sim.plant import Plant
from thex_sitl.sim.sensors import SensorSuite, thesis_noise
from thex_sitl.sim.task import Task, load_task

NOISE_CHOICES = ("none", "ft", "imu")
MODEL_ERROR_CHOICES = ("none", "M", "G")
PLANT_CHOICES = ("native", "jsbsim")


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one simulation."""

    task: str = "push-and-slide"
    level: str = "jerk"
    noise: str = "none"
    model_error: str = "none"
    model_error_max: float = 0.07
    seed: int = 0
    solver: str = "daqp"
    motors: str = "ideal"
    plant: str = "native"
    duration_s: float | None = None  # default: the task's
    controller: dict[str, Any] = field(default_factory=dict)  # ControllerConfig overrides

    def __post_init__(self) -> None:
        for name, value, valid in (("noise", self.noise, NOISE_CHOICES),
                                   ("model_error", self.model_error, MODEL_ERROR_CHOICES),
                                   ("plant", self.plant, PLANT_CHOICES)):
            if value not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}; got {value!r}")


@dataclass
class RunLog:
    """Per-step arrays (N rows). Units and frames are in the names; see ``COLUMNS``."""

    t_s: Array
    p_ref_W: Array
    p_W: Array
    v_W: Array
    rpy_ref: Array
    rpy: Array
    att_err_B: Array
    p_meas_W: Array
    accel_meas_B: Array
    gyro_meas_B: Array
    omega_cmd: Array
    omega_true: Array
    wrench_ref_C: Array
    wrench_true_C: Array
    wrench_meas_C: Array
    wants_contact: Array
    true_contact: Array
    ctrl_contact: Array
    qp_solved: Array
    qp_iterations: Array
    qp_eq_residual: Array
    qp_build_us: Array
    qp_solve_us: Array
    saturated: Array

    @staticmethod
    def allocate(n: int) -> RunLog:
        z3 = lambda: np.zeros((n, 3))  # noqa: E731
        z6 = lambda: np.zeros((n, 6))  # noqa: E731
        zb = lambda: np.zeros(n, dtype=bool)  # noqa: E731
        return RunLog(np.zeros(n), z3(), z3(), z3(), z3(), z3(), z3(), z3(), z3(), z3(), z6(), z6(),
                      z6(), z6(), z6(), zb(), zb(), zb(), zb(), np.zeros(n, dtype=np.int32),
                      np.zeros(n), np.zeros(n), np.zeros(n), zb())


@dataclass
class RunResult:
    spec: RunSpec
    log: RunLog
    metrics: RunMetrics
    statuses: dict[str, int]


def build_plant(spec: RunSpec, params: VehicleParams, task: Task) -> Plant:
    motors = make_motors(spec.motors, params)
    dt = 1.0 / task.control_rate_hz
    if spec.plant == "jsbsim":
        from thex_sitl.sim.jsbsim_plant import JsbsimPlant  # optional backend

        return JsbsimPlant(params, wall=task.wall, motors=motors, dt_s=dt)  # type: ignore[return-value]
    return Plant(params, wall=task.wall, motors=motors, dt_s=dt)


def build_controller(spec: RunSpec, params: VehicleParams, task: Task,
                     rng: np.random.Generator) -> QpController:
    cfg = ControllerConfig(level=spec.level, dt_s=1.0 / task.control_rate_hz, solver=spec.solver)
    if spec.controller:
        from thex_sitl.control.config import config_from_dict

        cfg = config_from_dict(spec.controller, source="controller overrides", level=spec.level,
                               dt_s=cfg.dt_s, solver=spec.solver)
    ctrl_params, ctrl_G = perturb_model(params, spec.model_error, spec.model_error_max, rng)
    model = ControllerModel(ctrl_params, ctrl_G, task.wall, task.contact,
                            contact_on_N=task.contact_on_N, contact_off_N=task.contact_off_N)
    return make_controller(model, cfg)


def run(spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None) -> RunResult:
    """Fly one task in-process and return the log and metrics."""
    params = params or default_vehicle()
    task = task or load_task(spec.task)
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed))
    rng_model, rng_sensors = rng.spawn(2)
    dt = 1.0 / task.control_rate_hz
    duration = spec.duration_s or task.duration_s
    n = round(duration / dt)

    traj = task.reference()
    plant = build_plant(spec, params, task)
    plant.reset(task.initial_position_W, task.initial_q_WB,
                omega_rad_s=np.sqrt(_hover(params, task)))
    sensors = SensorSuite(params, thesis_noise(spec.noise), rng_sensors, dt, wall=task.wall)
    ctrl = build_controller(spec, params, task, rng_model)
    meas = sensors.measure(plant)
    ctrl.reset(meas)
    log = RunLog.allocate(n)
    statuses: dict[str, int] = {}
    sel = list(task.contact.contact_type.selected)

    R_ref = np.zeros((n, 3, 3))
    q_true = np.zeros((n, 4))
    for k in range(n):
        ref = traj.at(k * dt)
        cmd = ctrl.step(meas, ref)
        st = plant.state
        log.t_s[k] = st.t_s
        log.p_ref_W[k] = ref.p_W
        log.p_W[k] = st.p_W
        log.v_W[k] = st.v_W
        R_ref[k] = ref.R_WB_ref
        q_true[k] = st.q_WB
        log.p_meas_W[k] = meas.p_W
        log.accel_meas_B[k] = meas.accel_B
        log.gyro_meas_B[k] = meas.gyro_B
        log.omega_cmd[k] = cmd.omega_rad_s
        log.omega_true[k] = st.omega_rad_s
        log.wrench_ref_C[k] = ref.wrench_C
        log.wrench_true_C[k] = plant.contact_wrench_C()
        log.wrench_meas_C[k] = ctrl.last_contact_wrench_meas_C
        log.wants_contact[k] = ref.contact
        log.true_contact[k] = plant.in_contact()
        log.ctrl_contact[k] = cmd.in_contact
        info = cmd.info
        log.qp_solved[k] = info.ok
        log.qp_iterations[k] = info.iterations
        log.qp_eq_residual[k] = info.eq_residual
        log.qp_build_us[k] = info.build_time_us
        log.qp_solve_us[k] = info.solve_time_us
        log.saturated[k] = cmd.saturated
        statuses[info.status] = statuses.get(info.status, 0) + 1
        plant.step(cmd.omega_rad_s)
        meas = sensors.measure(plant)

    R_true = quats_to_rots(q_true)
    log.att_err_B[:] = vmaps(R_ref, R_true)
    log.rpy_ref[:] = rots_to_rpy(R_ref)
    log.rpy[:] = rots_to_rpy(R_true)
    werr = np.linalg.norm(log.wrench_true_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    metrics = compute_metrics(log.t_s, log.p_ref_W - log.p_W, log.att_err_B, werr, log.wants_contact,
                              log.omega_cmd, log.true_contact, log.qp_build_us + log.qp_solve_us,
                              log.qp_solved, log.saturated)
    return RunResult(spec, log, metrics, statuses)


def _hover(params: VehicleParams, task: Task) -> Array:
    from thex_sitl.model.wrench import hover_omega2

    return hover_omega2(params, quat_to_rot(task.initial_q_WB))


def quats_to_rots(q: Array) -> Array:
    """(N, 4) quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices (vectorised)."""
    w, x, y, z = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def vmaps(R_ref: Array, R: Array) -> Array:
    """Row-wise :func:`thex_sitl.model.so3.vmap` for (N, 3, 3) stacks."""
    E = np.einsum("nji,njk->nik", R, R_ref)  # Rᵀ R_ref
    S = E - np.transpose(E, (0, 2, 1))
    return 0.5 * np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)


def rots_to_rpy(R: Array) -> Array:
    """Row-wise :func:`thex_sitl.model.so3.rot_to_rpy` for (N, 3, 3) stacks."""
    return np.stack([np.arctan2(R[:, 2, 1], R[:, 2, 2]),
                     np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0)),
                     np.arctan2(R[:, 1, 0], R[:, 0, 0])], axis=1)


def with_overrides(spec: RunSpec, **kw: Any) -> RunSpec:
    return replace(spec, **kw)
