"""The in-process closed loop: task → reference, plant + sensors, controller, log, metrics.

One run is fully described by a :class:`RunSpec`; the same spec and seed give the same numbers
bit for bit (all randomness from one ``numpy.random.Generator`` per run, spawned from the seed).
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numba import njit
from numba.core.errors import NumbaError

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, QpController, make_controller
from thex_sitl.control.ft_compensation import FtCompensator, ToolModel
from thex_sitl.control.reference import Reference
from thex_sitl.control.supervisor import SafetySupervisor, SupervisorConfig
from thex_sitl.model.environment import Ground
from thex_sitl.model.params import VehicleParams, default_vehicle, load_vehicle
from thex_sitl.model.so3 import Array, quat_mul, quat_to_rot, rot_to_quat, rpy_to_rot
from thex_sitl.sim.faults import FaultInjector, FaultSchedule
from thex_sitl.sim.loop import fly
from thex_sitl.sim.metrics import ContactSeries, RunMetrics, compute_metrics, contact_diagnostics
from thex_sitl.sim.model_error import perturb_model
from thex_sitl.sim.motors import make_motors
from thex_sitl.sim.plant import Plant
from thex_sitl.sim.sensors import FtOffset, SensorSuite, thesis_noise
from thex_sitl.sim.task import Task, check_reachable, load_task
from thex_sitl.types import Command, Measurement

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
    control_rate_hz: float | None = None  # default: the task's (e.g. 250 to follow a PX4's IMU)
    # Vehicle file (default: the task file's 'vehicle' key, else the shipped fiber_thex), and
    # whether a cond(G) above thex_sitl.model.allocation.COND_G_MAX is accepted.
    vehicle: str | None = None
    allow_ill_conditioned: bool = False
    controller: dict[str, Any] = field(default_factory=dict)  # ControllerConfig overrides
    # Fault injection (thex_sitl.sim.faults: Fault or (t_start, t_end, kind, params)) and the
    # safety supervisor (thex_sitl.control.supervisor) around the controller, on by default.
    faults: tuple[Any, ...] = ()
    supervised: bool = True
    supervisor: dict[str, Any] = field(default_factory=dict)  # SupervisorConfig overrides
    # FT sensor bias and drift in the plant (N, N·m; 3 or 6 values; thex_sitl.sim.sensors.FtOffset)
    # and the controller's tare + tool compensation (thex_sitl.control.ft_compensation)
    ft_bias_S: tuple[float, ...] = ()
    ft_drift_S_per_s: tuple[float, ...] = ()
    ft_compensation: bool = False
    # The vehicle starts displaced from the task's initial pose by these offsets (position in W,
    # m; roll, pitch, yaw in deg, applied in the body frame), at rest, on the hover allocation of
    # the task's attitude; the reference still starts at the task's pose (an initial error).
    initial_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_offset_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("initial_offset_m", "initial_offset_rpy_deg"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(np.isfinite(v)):
                raise ValueError(f"{name} must be three finite numbers; got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if self.control_rate_hz is not None and not self.control_rate_hz > 0:
            raise ValueError(f"control_rate_hz must be > 0 Hz; got {self.control_rate_hz!r}")
        for name, value, valid in (
            ("noise", self.noise, NOISE_CHOICES),
            ("model_error", self.model_error, MODEL_ERROR_CHOICES),
            ("plant", self.plant, PLANT_CHOICES),
        ):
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
    saturation: Array  # int8 bits of thex_sitl.types.SAT_SPEED / SAT_RATE / SAT_CONTACT

    @staticmethod
    def allocate(n: int, block: Array | None = None, flags: Array | None = None) -> RunLog:
        """Zeroed log of n rows; the float columns are views of one (n, FLOAT_WIDTH) ``block``
        and the flags of one (n, 5) bool ``flags`` array (allocated if not given), so a row is
        written by one compiled call."""
        block = np.zeros((n, FLOAT_WIDTH)) if block is None else block
        cols = {name: block[:, a:b] if b - a > 1 else block[:, a] for name, (a, b) in _FLOAT_COLS.items()}
        fl = np.zeros((n, len(_FLAG_NAMES)), dtype=bool) if flags is None else flags
        cols.update((name, fl[:, i]) for i, name in enumerate(_FLAG_NAMES))
        return RunLog(
            **cols, qp_iterations=np.zeros(n, dtype=np.int32), saturation=np.zeros(n, dtype=np.int8)
        )


# Float columns of RunLog in the row block: name -> (first, end) column; computed after the run:
# rpy_ref, rpy, att_err_B (from the logged R_ref and q).
_FLOAT_SIZES = (
    ("t_s", 1),
    ("p_ref_W", 3),
    ("p_W", 3),
    ("v_W", 3),
    ("p_meas_W", 3),
    ("accel_meas_B", 3),
    ("gyro_meas_B", 3),
    ("omega_cmd", 6),
    ("omega_true", 6),
    ("wrench_ref_C", 6),
    ("wrench_true_C", 6),
    ("wrench_meas_C", 6),
    ("qp_eq_residual", 1),
    ("qp_build_us", 1),
    ("qp_solve_us", 1),
    ("rpy_ref", 3),
    ("rpy", 3),
    ("att_err_B", 3),
)
_FLOAT_COLS: dict[str, tuple[int, int]] = {}
_c = 0
for _name, _size in _FLOAT_SIZES:
    _FLOAT_COLS[_name] = (_c, _c + _size)
    _c += _size
FLOAT_WIDTH = _c
_FLAG_NAMES = ("wants_contact", "true_contact", "ctrl_contact", "qp_solved", "saturated")
del _c, _name, _size


def _f8(x: object) -> Array:
    return np.ascontiguousarray(x, dtype=float)


# The eleven vectors of a log row, in the order of _FLOAT_SIZES (after t_s).
_LogVectors = tuple[Any, Any, Any, Any, Any, Any, Any, Any, Any, Any, Any]


def _f8_all(xs: _LogVectors) -> _LogVectors:
    """The eleven logged vectors of a row as float64 arrays."""
    a = [_f8(x) for x in xs]
    return a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10]


@njit(cache=True)
def _write_row(
    k: int,
    block: Array,
    flags: Array,
    iterations: Array,
    logged: Array,
    R_ref_log: Array,
    q_log: Array,
    t: float,
    p_ref: Array,
    p: Array,
    v: Array,
    p_meas: Array,
    accel: Array,
    gyro: Array,
    omega_cmd: Array,
    omega_true: Array,
    w_ref: Array,
    w_true: Array,
    w_meas: Array,
    eq_res: float,
    build_us: float,
    solve_us: float,
    R_ref: Array,
    q: Array,
    wants: bool,
    true_contact: bool,
    ctrl_contact: bool,
    solved: bool,
    saturated: bool,
    n_iter: int,
) -> None:
    """Row k of the log: the float block in the order of _FLOAT_SIZES, the flag columns in the
    order of _FLAG_NAMES, the iteration count, R_ref and q."""
    row = block[k]
    row[0] = t
    i = 1
    for src in (p_ref, p, v, p_meas, accel, gyro):
        for j in range(3):
            row[i + j] = src[j]
        i += 3
    for src in (omega_cmd, omega_true, w_ref, w_true, w_meas):
        for j in range(6):
            row[i + j] = src[j]
        i += 6
    row[i], row[i + 1], row[i + 2] = eq_res, build_us, solve_us
    for a in range(3):
        for b in range(3):
            R_ref_log[k, a, b] = R_ref[a, b]
    for j in range(4):
        q_log[k, j] = q[j]
    f = flags[k]
    f[0], f[1], f[2], f[3], f[4] = wants, true_contact, ctrl_contact, solved, saturated
    iterations[k] = n_iter
    logged[k] = True


@dataclass
class RunResult:
    spec: RunSpec
    log: RunLog
    metrics: RunMetrics
    statuses: dict[str, int]
    supervisor: SafetySupervisor | None = None  # its counters, events and flag_log
    ft_tare: tuple[str, ...] = ()  # the FT compensation's tare verdicts (spec.ft_compensation)
    # where the log's "true" columns (p_W, rpy, wrench_true_C, ...) come from: the simulator's
    # ground truth, or, on a real vehicle, the controller's own estimates
    truth: str = "simulator"


def estimate_metrics(log: RunLog, task: Task) -> dict[str, float | None]:
    """The RMS on what the controller flew on (its position estimate, its FT reading) beside
    the true ones: the gap is the estimator's share of the error (attitude estimates are not
    logged)."""
    sel = list(task.contact.contact_type.selected)
    werr = np.linalg.norm(log.wrench_meas_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    m = compute_metrics(
        log.t_s,
        log.p_ref_W - log.p_meas_W,
        log.att_err_B,
        werr,
        log.wants_contact,
        log.omega_cmd,
        log.true_contact,
        log.qp_build_us + log.qp_solve_us,
        log.qp_solved,
        log.saturated,
        log.saturation,
    )
    return {"rms_x": m.rms_x, "rms_y": m.rms_y, "rms_z": m.rms_z, "rms_wrench": m.rms_wrench}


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


@dataclass(slots=True)
class Truth:
    """Ground truth logged next to a measurement (never given to the controller)."""

    t_s: float
    p_W: Array
    v_W: Array
    q_WB: Array
    omega_rad_s: Array
    wrench_C: Array
    in_contact: bool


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


class SimSide:
    """The simulated half of the loop: plant + sensors (+ the sensors' random stream).

    ``meas`` is the current measurement; ``step(ω)`` advances one control period and returns
    the next one. The MAVLink plant process and the PX4 simulator wrap this same object."""

    def __init__(self, spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None) -> None:
        self.spec = spec
        self.params, self.task = load_inputs(spec, params, task)
        self.dt_s = 1.0 / self.task.control_rate_hz
        _, rng_sensors = spawn_rngs(spec.seed)
        plant_params = FaultSchedule.of(spec.faults).plant_params(self.params)  # overweight
        self.plant = build_plant(spec, plant_params, self.task)
        p0, q0 = self.task.initial_position_W, self.task.initial_q_WB
        if any(spec.initial_offset_m) or any(spec.initial_offset_rpy_deg):
            p0 = p0 + np.asarray(spec.initial_offset_m)
            dq = rot_to_quat(rpy_to_rot(np.radians(spec.initial_offset_rpy_deg)))
            q0 = quat_mul(q0, dq)
        self.plant.reset(p0, q0, omega_rad_s=np.sqrt(_hover(self.params, self.task)))
        sensing = thesis_noise(spec.noise)
        if spec.controller.get("wdot_source") == "measured":  # the vehicle has that sensor
            sensing = replace(sensing, wdot_enabled=True)
        self.sensors = SensorSuite(
            self.params,
            sensing,
            rng_sensors,
            self.dt_s,
            wall=self.task.wall,
            ft_offset=FtOffset(spec.ft_bias_S, spec.ft_drift_S_per_s),
        )
        self.k = 0
        self.meas: Measurement = self.sensors.measure(self.plant)

    def place(self, spawn: str, ground_z_m: float | None) -> None:
        """Where a simulator process starts the vehicle: ``"task"`` = the task's start pose
        (hovering), ``"ground"`` = standing on the floor at ``ground_z_m`` below that start, on
        its feet at idle speed. A floor is set whenever ``ground_z_m`` is given; one above the
        task's start, or ``"ground"`` without a floor, is refused (ValueError, one line)."""
        if spawn not in ("task", "ground"):
            raise ValueError(f"spawn: 'task' or 'ground', got {spawn!r}")
        if ground_z_m is None:
            if spawn == "ground":
                raise ValueError("--spawn ground needs a ground (--ground Z)")
            return
        self.plant.set_ground(Ground(z_m=float(ground_z_m)))
        p0 = self.task.initial_position_W
        if spawn == "ground":
            self.plant.reset(
                np.array([p0[0], p0[1], self.plant.resting_height_m()]),
                self.task.initial_q_WB,
                omega_rad_s=np.full(6, self.params.omega_min_rad_s),
            )
            self.meas = self.sensors.measure(self.plant)
        elif ground_z_m > p0[2]:
            raise ValueError(f"--ground {ground_z_m:g} m is above the task's start (z = {p0[2]:g} m)")

    def step(self, omega_rad_s: Array) -> Measurement:
        self.plant.step(omega_rad_s)
        self.k += 1
        self.meas = self.sensors.measure(self.plant)
        return self.meas

    def truth(self) -> Truth:
        st = self.plant.state
        return Truth(
            st.t_s,
            st.p_W,
            st.v_W,
            st.q_WB,
            st.omega_rad_s,
            self.plant.contact_wrench_C(),
            self.plant.in_contact(),
        )


class ControllerSide:
    """The control half of the loop: the controller (same object in every loop), the task's
    reference, and the run's log, filled row by row."""

    def __init__(self, spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None) -> None:
        self.spec = spec
        self.params, self.task = load_inputs(spec, params, task)
        self.dt_s = 1.0 / self.task.control_rate_hz
        rng_model, _ = spawn_rngs(spec.seed)
        self.ctrl: QpController | SafetySupervisor = build_controller(spec, self.params, self.task, rng_model)
        if spec.supervised:
            self.ctrl = SafetySupervisor(self.ctrl, SupervisorConfig(**spec.supervisor))
        self.ft_comp = FtCompensator(ToolModel.of(self.params), self.dt_s) if spec.ft_compensation else None
        self.traj = self.task.reference()
        self.n = n_steps(spec, self.task)
        self._block = np.zeros((self.n, FLOAT_WIDTH))  # the float columns of the log view it
        self._flags = np.zeros((self.n, len(_FLAG_NAMES)), dtype=bool)
        self.log = RunLog.allocate(self.n, self._block, self._flags)
        self._R_ref = np.zeros((self.n, 3, 3))
        self._q_true = np.zeros((self.n, 4))
        self.statuses: dict[str, int] = {}
        self.rows = 0
        self._logged = np.zeros(self.n, dtype=bool)  # a real-time loop may skip periods

    def reset(self, meas: Measurement) -> None:
        if self.ft_comp is not None:
            meas = self.ft_comp.apply(meas, wants_contact=False)
        self.ctrl.reset(meas)

    def step(
        self,
        k: int,
        meas: Measurement,
        truth: Truth | None,
        t_ref_s: float | None = None,
        missing: frozenset[str] = frozenset(),
    ) -> Command:
        """Control period k: reference at k·dt (or at ``t_ref_s``), one controller step, log row k.
        ``missing``: channel groups that did not arrive (used by the supervisor)."""
        ref = self.traj.at(k * self.dt_s if t_ref_s is None else t_ref_s)
        if self.ft_comp is not None:  # tare in free flight, tool wrench removed
            meas = self.ft_comp.apply(meas, bool(ref.contact))
        if missing and isinstance(self.ctrl, SafetySupervisor):
            cmd = self.ctrl.step(meas, ref, missing)
        else:
            cmd = self.ctrl.step(meas, ref)
        if k < self.n:
            self.log_row(k, ref, meas, cmd, truth)
        return cmd

    def log_row(self, k: int, ref: Reference, meas: Measurement, cmd: Command, truth: Truth | None) -> None:
        w_meas_C = self.ctrl.last_contact_wrench_meas_C
        if truth is None:  # a real vehicle: log what the controller believes
            truth = Truth(
                meas.t_s,
                meas.p_W,
                meas.v_W,
                meas.q_WB,
                meas.omega_rad_s,
                w_meas_C,
                bool(self.ctrl.in_contact),
            )
        info = cmd.info
        vecs = (
            ref.p_W,
            truth.p_W,
            truth.v_W,
            meas.p_W,
            meas.accel_B,
            meas.gyro_B,
            cmd.omega_rad_s,
            truth.omega_rad_s,
            ref.wrench_C,
            truth.wrench_C,
            w_meas_C,
        )
        R, q, t = ref.R_WB_ref, truth.q_WB, truth.t_s
        flags = (ref.contact, truth.in_contact, cmd.in_contact, info.ok, cmd.saturated)
        try:
            self._write(k, t, vecs, R, q, flags, cmd)
        except (TypeError, NumbaError):  # not float64 arrays (e.g. lists from a test harness)
            b = tuple(bool(f) for f in flags)
            self._write(k, float(t), _f8_all(vecs), _f8(R), _f8(q), (b[0], b[1], b[2], b[3], b[4]), cmd)
        self.log.saturation[k] = cmd.saturation
        self.statuses[info.status] = self.statuses.get(info.status, 0) + 1
        if k >= self.rows:
            self.rows = k + 1

    def _write(
        self,
        k: int,
        t: float,
        vecs: _LogVectors,
        R: Any,
        q: Any,
        flags: tuple[bool, bool, bool, bool, bool],
        cmd: Command,
    ) -> None:
        info = cmd.info
        _write_row(
            k,
            self._block,
            self._flags,
            self.log.qp_iterations,
            self._logged,
            self._R_ref,
            self._q_true,
            t,
            *vecs,
            info.eq_residual,
            info.build_time_us,
            info.solve_time_us,
            R,
            q,
            *flags,
            int(info.iterations),
        )

    def result(self) -> RunResult:
        """RunResult of the rows logged so far: a flight cut short keeps its first rows, periods
        a real-time loop skipped are left out."""
        rows = self._logged
        if rows.all():
            log, R_ref, q = self.log, self._R_ref, self._q_true
        else:
            log = RunLog(**{k: v[rows] for k, v in vars(self.log).items()})
            R_ref, q = self._R_ref[rows], self._q_true[rows]
        R_true = quats_to_rots(q)
        log.att_err_B[:] = vmaps(R_ref, R_true)
        log.rpy_ref[:] = rots_to_rpy(R_ref)
        log.rpy[:] = rots_to_rpy(R_true)
        sup = self.ctrl if isinstance(self.ctrl, SafetySupervisor) else None
        m = replace(
            metrics_of(log, self.task),
            vehicle=self.params.name,
            vehicle_file=vehicle_label(self.spec, self.task),
        )
        tare = tuple(r.reason for r in self.ft_comp.results) if self.ft_comp is not None else ()
        return RunResult(self.spec, log, m, dict(self.statuses), sup, tare)


def metrics_of(log: RunLog, task: Task) -> RunMetrics:
    """The run's metrics from its log (thex_sitl.sim.metrics documents the definitions)."""
    sel = list(task.contact.contact_type.selected)
    werr = np.linalg.norm(log.wrench_true_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    m = compute_metrics(
        log.t_s,
        log.p_ref_W - log.p_W,
        log.att_err_B,
        werr,
        log.wants_contact,
        log.omega_cmd,
        log.true_contact,
        log.qp_build_us + log.qp_solve_us,
        log.qp_solved,
        log.saturated,
        log.saturation,
    )
    if task.wall is None:
        return m
    # Loaded: the normal-force reference at or above the jerk level's default floor (f_min + its
    # margin), where neither level's floor shapes what it pushes.
    floor = task.contact.f_min_N + ControllerConfig().jerk_force_margin_N
    cs = ContactSeries(
        log.wrench_ref_C[:, 0],
        log.wrench_true_C[:, 0],
        log.v_W @ task.wall.R_WC[:, 0],
        log.ctrl_contact,
        floor,
    )
    return replace(m, **contact_diagnostics(log.t_s, werr, log.wants_contact, log.true_contact, cs))


class SimPlant:
    """:class:`SimSide` as :func:`thex_sitl.sim.loop.fly` sees a plant, with the spec's faults
    injected into the measurements (``FaultInjector``) and the ground truth of every period."""

    ended: str | None = None

    def __init__(self, sim: SimSide, injector: FaultInjector | None = None) -> None:
        self.sim = sim
        self.inj = injector

    def reset(self) -> Measurement:
        return self.sim.meas

    def period(
        self, k: int, meas: Measurement
    ) -> tuple[int, Measurement, Truth, float | None, frozenset[str]]:
        missing: frozenset[str] = frozenset()
        if self.inj is not None:
            meas, missing = self.inj.apply(k * self.sim.dt_s, meas)
        return k, meas, self.sim.truth(), None, missing

    def step(self, command: Command, last: bool = False) -> Measurement | None:
        return self.sim.step(command.omega_rad_s)


def run(spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None) -> RunResult:
    """Fly one task in-process and return the log and metrics."""
    params, task = load_inputs(spec, params, task)
    sim = SimSide(spec, params, task)
    ctl = ControllerSide(spec, params, task)
    schedule = FaultSchedule.of(spec.faults)
    inner = ctl.ctrl.controller if isinstance(ctl.ctrl, SafetySupervisor) else ctl.ctrl
    inj = (
        FaultInjector(schedule, sim.plant, inner, (params.ft_force_range_N, params.ft_torque_range_N_m))
        if schedule
        else None
    )
    with frozen_heap():
        fly(ctl, SimPlant(sim, inj))
    return ctl.result()


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep the objects that exist now out of the cyclic garbage collector while the loop runs
    (gc.freeze): its full collections, every few thousand periods, would traverse all of them
    (numba, numpy, the run's set-up) and cost ~6 % of the loop. Unfrozen afterwards, so garbage
    among them is collected as usual and nothing leaks across the runs of a campaign."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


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
    return np.stack(
        [
            np.arctan2(R[:, 2, 1], R[:, 2, 2]),
            np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0)),
            np.arctan2(R[:, 1, 0], R[:, 0, 0]),
        ],
        axis=1,
    )


def with_overrides(spec: RunSpec, **kw: Any) -> RunSpec:
    return replace(spec, **kw)
