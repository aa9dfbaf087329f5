"""The two halves of a closed loop: :class:`SimSide` (plant + sensors) and
:class:`ControllerSide` (controller, reference, log), with :class:`Truth`, the ground truth logged
next to a measurement. Every loop (in-process, MAVLink, PX4, ArduPilot) steps these same objects.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from thex_sitl.control.controllers import QpController
from thex_sitl.control.ft_compensation import FtCompensator, ToolModel
from thex_sitl.control.reference import Reference
from thex_sitl.control.supervisor import SafetySupervisor, SupervisorConfig
from thex_sitl.model.environment import Ground
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, quat_mul, rot_to_quat, rpy_to_rot
from thex_sitl.sim.builders import (
    build_controller,
    build_plant,
    load_inputs,
    n_steps,
    spawn_rngs,
    start_hover,
    vehicle_label,
)
from thex_sitl.sim.faults import FaultSchedule
from thex_sitl.sim.metrics import metrics_of
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.runlog import RunLogWriter
from thex_sitl.sim.sensors import FtOffset, SensorSuite, thesis_noise
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task
from thex_sitl.types import Command, Measurement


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
        self.plant.reset(p0, q0, omega_rad_s=np.sqrt(start_hover(self.params, self.task)))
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
        self._writer = RunLogWriter(self.n)  # a real-time loop may skip periods
        self.log = self._writer.log
        self.statuses: dict[str, int] = {}
        self.rows = 0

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
        self._writer.write(k, t, vecs, R, q, flags, info, cmd.saturation)
        self.statuses[info.status] = self.statuses.get(info.status, 0) + 1
        if k >= self.rows:
            self.rows = k + 1

    def result(self) -> RunResult:
        """RunResult of the rows logged so far: a flight cut short keeps its first rows, periods
        a real-time loop skipped are left out."""
        log = self._writer.finish()
        sup = self.ctrl if isinstance(self.ctrl, SafetySupervisor) else None
        m = replace(
            metrics_of(log, self.task),
            vehicle=self.params.name,
            vehicle_file=vehicle_label(self.spec, self.task),
        )
        tare = tuple(r.reason for r in self.ft_comp.results) if self.ft_comp is not None else ()
        return RunResult(self.spec, log, m, dict(self.statuses), sup, tare)
