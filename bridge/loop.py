"""The two halves of the core's closed loop (``thex_sitl.sim.runner.run``), split across processes.

``run()`` draws ``rng = default_rng(SeedSequence(seed)); rng_model, rng_sensors = rng.spawn(2)``.
:class:`SimSide` (the plant process) owns plant + sensors + ``rng_sensors``;
:class:`ControllerSide` (the controller process) owns the controller + ``rng_model`` and fills
the same :class:`~thex_sitl.sim.runner.RunLog` row by row, so its :class:`RunResult` has the
same metrics, summary and output files as ``simulate``. :func:`run_wire` runs both halves in
one process, optionally passing every measurement, ground-truth sample and command through the
MAVLink codec (float32): that is exactly what a lockstep SITL computes, bit for bit.

(The metric/log bookkeeping of ``run()`` is replicated in :meth:`ControllerSide.log_row` and
:func:`metrics_of`; ``tests/bridge`` checks the replica against ``run()`` bit for bit.)
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import numpy as np

from thex_sitl.control.controllers import QpController
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import Array, quat_to_rot, rot_to_rpy, vmap
from thex_sitl.model.wrench import hover_omega2
from thex_sitl.sim.metrics import RunMetrics, compute_metrics
from thex_sitl.sim.runner import RunLog, RunResult, RunSpec, build_controller, build_plant
from thex_sitl.sim.sensors import SensorSuite, thesis_noise
from thex_sitl.sim.task import Task, load_task
from thex_sitl.types import Command, Measurement


@dataclass(frozen=True)
class Truth:
    """Ground truth logged next to a measurement (never given to the controller)."""

    t_s: float
    p_W: Array
    v_W: Array
    q_WB: Array
    omega_rad_s: Array
    wrench_C: Array
    in_contact: bool


def rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(rng_model, rng_sensors) exactly as ``run()`` spawns them."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    a, b = rng.spawn(2)
    return a, b


def n_steps(spec: RunSpec, task: Task) -> int:
    dt = 1.0 / task.control_rate_hz
    return round((spec.duration_s or task.duration_s) / dt)


class SimSide:
    """Plant + sensors of one run; ``meas`` is the current sample, ``step(ω)`` advances one
    period."""

    def __init__(self, spec: RunSpec, params: VehicleParams | None = None,
                 task: Task | None = None) -> None:
        self.spec = spec
        self.params = params or default_vehicle()
        self.task = task or load_task(spec.task)
        self.dt_s = 1.0 / self.task.control_rate_hz
        _, rng_sensors = rngs(spec.seed)
        self.plant = build_plant(spec, self.params, self.task)
        self.plant.reset(self.task.initial_position_W, self.task.initial_q_WB,
                         omega_rad_s=np.sqrt(hover_omega2(self.params,
                                                          quat_to_rot(self.task.initial_q_WB))))
        kw: dict[str, Any] = {}
        if "wall" in inspect.signature(SensorSuite).parameters:
            kw["wall"] = self.task.wall
        self.sensors = SensorSuite(self.params, thesis_noise(spec.noise), rng_sensors, self.dt_s,
                                   **kw)
        self.k = 0
        self.meas: Measurement = self.sensors.measure(self.plant)

    def step(self, omega_rad_s: Array) -> Measurement:
        self.plant.step(omega_rad_s)
        self.k += 1
        self.meas = self.sensors.measure(self.plant)
        return self.meas

    def truth(self) -> Truth:
        st = self.plant.state
        return Truth(st.t_s, st.p_W, st.v_W, st.q_WB, st.omega_rad_s,
                     self.plant.contact_wrench_C(), self.plant.in_contact())


class ControllerSide:
    """The controller of one run (same object as ``simulate``) plus the run's log."""

    def __init__(self, spec: RunSpec, params: VehicleParams | None = None,
                 task: Task | None = None) -> None:
        self.spec = spec
        self.params = params or default_vehicle()
        self.task = task or load_task(spec.task)
        self.dt_s = 1.0 / self.task.control_rate_hz
        rng_model, _ = rngs(spec.seed)
        self.ctrl: QpController = build_controller(spec, self.params, self.task, rng_model)
        self.traj = self.task.reference()
        self.n = n_steps(spec, self.task)
        self.log = RunLog.allocate(self.n)
        self.statuses: dict[str, int] = {}
        self.rows = 0

    def reset(self, meas: Measurement) -> None:
        self.ctrl.reset(meas)

    def step(self, k: int, meas: Measurement, truth: Truth | None,
             t_ref_s: float | None = None) -> Command:
        """Control period k: reference at k·dt (or at ``t_ref_s``), one controller step, log
        row k."""
        ref = self.traj.at(k * self.dt_s if t_ref_s is None else t_ref_s)
        cmd = self.ctrl.step(meas, ref)
        if k < self.n:
            self.log_row(k, ref, meas, cmd, truth)
        return cmd

    def log_row(self, k: int, ref: Any, meas: Measurement, cmd: Command,
                truth: Truth | None) -> None:
        log = self.log
        if truth is None:  # a real vehicle: log what the controller believes
            truth = Truth(meas.t_s, meas.p_W, meas.v_W, meas.q_WB, meas.omega_rad_s,
                          self._meas_wrench(meas), bool(self.ctrl.in_contact))
        R = quat_to_rot(np.asarray(truth.q_WB, dtype=float))
        log.t_s[k] = truth.t_s
        log.p_ref_W[k] = ref.p_W
        log.p_W[k] = truth.p_W
        log.v_W[k] = truth.v_W
        log.att_err_B[k] = vmap(ref.R_WB_ref, R)
        log.rpy_ref[k] = rot_to_rpy(ref.R_WB_ref)
        log.rpy[k] = rot_to_rpy(R)
        log.p_meas_W[k] = meas.p_W
        log.accel_meas_B[k] = meas.accel_B
        log.gyro_meas_B[k] = meas.gyro_B
        log.omega_cmd[k] = cmd.omega_rad_s
        log.omega_true[k] = truth.omega_rad_s
        log.wrench_ref_C[k] = ref.wrench_C
        log.wrench_true_C[k] = truth.wrench_C
        if self.task.wall is not None and meas.ft_S is not None:
            log.wrench_meas_C[k] = self._meas_wrench(meas)
        log.wants_contact[k] = ref.contact
        log.true_contact[k] = truth.in_contact
        log.ctrl_contact[k] = cmd.in_contact
        info = cmd.info
        log.qp_solved[k] = info.ok
        log.qp_iterations[k] = info.iterations
        log.qp_eq_residual[k] = info.eq_residual
        log.qp_build_us[k] = info.build_time_us
        log.qp_solve_us[k] = info.solve_time_us
        log.saturated[k] = cmd.saturated
        self.statuses[info.status] = self.statuses.get(info.status, 0) + 1
        self.rows = max(self.rows, k + 1)

    def _meas_wrench(self, meas: Measurement) -> Array:
        return self.ctrl._measured_contact_wrench(meas, quat_to_rot(meas.q_WB))

    def result(self) -> RunResult:
        """RunResult of the rows logged so far (a flight cut short keeps its first rows)."""
        log = self.log
        if self.rows < self.n:
            log = RunLog(**{k: v[: self.rows] for k, v in vars(self.log).items()})
        return RunResult(self.spec, log, metrics_of(log, self.task), dict(self.statuses))


def metrics_of(log: RunLog, task: Task) -> RunMetrics:
    """The metrics ``run()`` computes from its log (same formula, same inputs)."""
    sel = list(task.contact.contact_type.selected)
    werr = np.linalg.norm(log.wrench_true_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    return compute_metrics(log.t_s, log.p_ref_W - log.p_W, log.att_err_B, werr, log.wants_contact,
                           log.omega_cmd, log.true_contact, log.qp_build_us + log.qp_solve_us,
                           log.qp_solved, log.saturated)


def run_wire(spec: RunSpec, codec: bool = True, params: VehicleParams | None = None,
             task: Task | None = None) -> RunResult:
    """Both halves in one process; with ``codec`` every value crosses the MAVLink codec (float32,
    packed and parsed), which is what a lockstep SITL computes."""
    from bridge import codec as C
    from bridge import dialect

    params = params or default_vehicle()
    task = task or load_task(spec.task)
    sim = SimSide(spec, params, task)
    ctl = ControllerSide(spec, params, task)
    d = dialect.load()
    tx = d.MAVLink(None, 1, 1)
    rx = d.MAVLink(None, 1, 1)
    tel = C.Telemetry()

    def wire(msg: Any) -> Any:
        return rx.parse_buffer(msg.pack(tx))[0]

    def sample() -> tuple[Measurement, Truth]:
        tr = sim.truth()
        if not codec:
            return sim.meas, tr
        t_us = C.usec(sim.meas.t_s)
        tel.update(wire(C.truth_message(d, t_us, tr.p_W, tr.v_W, tr.q_WB, sim.plant.state.w_B,
                                        tr.omega_rad_s, tr.wrench_C, tr.in_contact)))
        msgs = C.telemetry_messages(d, sim.meas, t_us, C.CONTROL_STREAMS)
        for name in C.CONTROL_STREAMS:
            m = msgs.get(name)
            for one in m if isinstance(m, list) else ([m] if m is not None else []):
                tel.update(wire(one))
        return tel.measurement(), truth_of(tel)

    meas, tr = sample()
    ctl.reset(meas)
    for k in range(ctl.n):
        cmd = ctl.step(k, meas, tr)
        omega = cmd.omega_rad_s
        if codec:
            omega = C.omega_from_setpoint(wire(C.setpoint_message(d, cmd, omega, k + 1,
                                                                   C.usec(meas.t_s))))
        sim.step(omega)
        meas, tr = sample()
    return ctl.result()


def truth_of(tel: Any) -> Truth:
    t = tel.truth
    return Truth(tel.truth_usec * 1e-6, np.array(t["p_W"]), np.array(t["v_W"]), np.array(t["q_WB"]),
                 np.array(t["omega_rad_s"]), np.array(t["wrench_C"]), bool(t["in_contact"]))
