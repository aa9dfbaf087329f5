"""The acceleration-level (thesis 3.2) and jerk-level (thesis 3.3) QP controllers.

Both are the same kind of object: ``reset(measurement)`` then ``step(measurement, reference)
-> Command`` once per control period. They never see where measurements come from (in-process
plant, MAVLink, a real autopilot) — that is the point of the design.

Sign convention (``thex_sitl.types``): w_con is applied by the end-effector to the environment,
so the robot's equation of motion is  M a = w_g + w_c + G_v ω² − J_conᵀ w_con.
The QP variables are scaled (ω² and d(ω²)/dt by the nominal hover ω², forces by 10 N) so the
KKT system is well conditioned (docs/facts.md §5); problems are built already scaled.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from thex_sitl.control import kernels, qp_build
from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.qp import QpProblem
from thex_sitl.control.reference import Reference
from thex_sitl.control.solvers import QpSolver, make_solver
from thex_sitl.model import contact as contact_terms
from thex_sitl.model.environment import ContactParams, Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, cross3, hat
from thex_sitl.model.wrench import GRAVITY_M_S2, wrench_map
from thex_sitl.types import SAT_SPEED, Command, Measurement, SolveInfo

FORCE_SCALE_N = 10.0


@dataclass(frozen=True)
class ControllerModel:
    """What the controller believes about the vehicle and the world (may differ from the plant)."""

    params: VehicleParams
    G: Array  # 6x6 wrench map used by the controller
    wall: Wall | None = None
    contact: ContactParams = field(default_factory=ContactParams)
    contact_on_N: float = 1.0  # enter the constrained formulation above this measured normal force
    contact_off_N: float = 0.3  # leave it below this (hysteresis)

    @staticmethod
    def nominal(
        params: VehicleParams, wall: Wall | None = None, contact: ContactParams | None = None
    ) -> ControllerModel:
        return ControllerModel(params, wrench_map(params), wall, contact or ContactParams())


class _Memory:
    """The controller's state between periods (explicit, small, resettable)."""

    def __init__(self) -> None:
        self.omega2 = np.zeros(6)  # last commanded ω², (rad/s)²
        self.omega_cmd = np.zeros(6)  # last command, rad/s
        self.in_contact = False
        self.failures = 0
        # state of the "differentiated" ω̇ source (qp_build.WDOT_*): previous gyro, filtered ω̇
        self.wdot_state = np.zeros(qp_build.WDOT_STATE_SIZE)
        self.filtered: dict[str, Array] = {}  # low-pass states of the pre-filter
        self.normal_bias_m = 0.0  # position estimate − FT-implied position, along the normal
        self.normal_bias_rate_m_s = 0.0  # the drift rate of normal_bias_m (alpha-beta filter)
        self.normal_vbias_m_s = 0.0  # velocity estimate − FT-implied velocity, along the normal
        self.normal_d_ft_m = math.nan  # last FT-implied deflection (nan: none yet in this contact)


class QpController(ABC):
    """Common machinery: kinematics of the measurement, contact switching, fallbacks."""

    level = "base"

    def __init__(self, model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None):
        self.model = model
        self.cfg = cfg
        self.solver = solver or make_solver(cfg.solver)
        p = model.params
        self.M = p.M
        self.inertia = p.inertia_kg_m2
        self.inertia_inv = np.linalg.inv(p.inertia_kg_m2)
        self.G = np.asarray(model.G, dtype=float)
        self.omega2_min = p.omega_min_rad_s**2
        self.omega2_max = p.omega_max_rad_s**2
        self.w_g = np.array([0.0, 0.0, -p.mass_kg * GRAVITY_M_S2, 0.0, 0.0, 0.0])
        hover = np.linalg.solve(self.G, np.array([0.0, 0.0, p.mass_kg * GRAVITY_M_S2, 0, 0, 0]))
        self.omega2_scale = float(np.mean(np.abs(hover)))
        self.sel = list(model.contact.contact_type.selected)
        self.n_c = len(self.sel)
        self.mem = _Memory()
        self.last_contact_wrench_meas_C = np.zeros(6)  # for logs: what the last step measured
        # FT sample (sensor frame and origin) -> [force; moment about the tip] in body axes.
        T = np.zeros((6, 6))
        T[:3, :3] = T[3:, 3:] = p.R_B_ft
        T[3:, :3] = hat(p.p_ft_B_m - p.p_ee_B_m) @ p.R_B_ft
        self._ft_to_tip_B = T
        self._K = self._pack_model()
        self._R = np.empty((3, 3))  # R_WB of the current period (filled by the kernels)
        self._w_B = np.zeros(3)  # gyro of the current period
        self._zeros6 = np.zeros(6)

    def _pack_model(self) -> kernels.ModelRecord:
        """Everything the kernels need, as one record of kernels.MODEL_DTYPE (built once)."""
        mdl, cfg, p = self.model, self.cfg, self.model.params
        K = np.zeros(1, dtype=kernels.MODEL_DTYPE)
        k = K[0]
        k["G"], k["inertia"], k["inertia_inv"] = self.G, self.inertia, self.inertia_inv
        k["p_ee"], k["ft_to_tip"], k["mass"] = p.p_ee_B_m, self._ft_to_tip_B, p.mass_kg
        k["has_wall"] = mdl.wall is not None
        if mdl.wall is not None:
            k["R_WC"], k["R_CW"] = mdl.wall.R_WC, mdl.wall.R_WC.T
            k["wall_point"] = mdl.wall.point_W
            if cfg.normal_target == "deflection":
                k["wall_compliance"] = 1.0 / mdl.wall.stiffness_N_m
        k["contact_on_N"], k["contact_off_N"] = mdl.contact_on_N, mdl.contact_off_N
        k["contact_entry"] = kernels.CONTACT_ENTRY[cfg.contact_entry]
        cp, (fric, tors, cz, cy) = contact_terms.packed_contact(mdl.contact)
        k["cp"], k["fric"], k["tors"], k["cz"], k["cy"] = cp, fric, tors, cz, cy
        k["n_c"] = self.n_c
        k["sel"][: self.n_c] = self.sel
        k["f_min"], k["eps_f"] = mdl.contact.f_min_N, contact_terms.EPS_F_N
        k["omega2_min"], k["omega2_max"] = self.omega2_min, self.omega2_max
        k["rate_lo"], k["rate_hi"] = p.omega2_rate_min, p.omega2_rate_max
        k["s2"], k["sf"], k["dt"] = self.omega2_scale, FORCE_SCALE_N, cfg.dt_s
        if self.level == "acc":
            k["kp"], k["kv"], k["kR"], k["kw"] = cfg.acc_kp, cfg.acc_kv, cfg.acc_kR, cfg.acc_kw
            k["k_contact"] = cfg.acc_k_contact
        else:
            k["kp"], k["kv"], k["ka"] = cfg.jerk_kp, cfg.jerk_kv, cfg.jerk_ka
            k["kR"], k["kw"], k["kwdot"] = cfg.jerk_kR, cfg.jerk_kw, cfg.jerk_kwdot
            k["k_contact"] = cfg.jerk_k_contact
        k["w_motion"], k["w_wrench"], k["w_reg"] = cfg.w_motion, cfg.w_wrench, cfg.w_regularization
        k["force_margin"] = cfg.jerk_force_margin_N
        k["holonomic"] = kernels.HOLONOMIC[cfg.holonomic]
        k["holonomic_delta"], k["w_constraint"] = cfg.holonomic_delta, cfg.w_constraint
        k["omega2_source"] = kernels.OMEGA2_SOURCE[cfg.omega2_source]
        k["wdot_source"] = kernels.WDOT_SOURCE[cfg.wdot_source]
        k["wdot_alpha"] = 1.0 - math.exp(-2 * math.pi * cfg.wdot_filter_hz * cfg.dt_s)
        return K

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, meas: Measurement) -> None:
        self.mem = _Memory()
        om = np.clip(
            np.asarray(meas.omega_rad_s, dtype=float),
            self.model.params.omega_min_rad_s,
            self.model.params.omega_max_rad_s,
        )
        self.mem.omega_cmd = om.copy()
        self.mem.omega2 = om * om
        self.solver = make_solver(self.cfg.solver) if self.solver is None else self.solver

    def _prefilter(self, meas: Measurement) -> Measurement:
        """First-order low-pass of gyro, accelerometer and FT (cfg.*_filter_hz; 0 = off)."""
        cfg = self.cfg
        if cfg.imu_filter_hz <= 0.0 and cfg.ft_filter_hz <= 0.0:
            return meas
        st = self.mem.filtered
        changes: dict[str, Any] = {}
        for name, hz in (
            ("gyro_B", cfg.imu_filter_hz),
            ("accel_B", cfg.imu_filter_hz),
            ("ft_S", cfg.ft_filter_hz),
        ):
            x = getattr(meas, name)
            if hz <= 0.0 or x is None:
                continue
            prev = st.get(name)
            if prev is None:
                y = np.array(x, dtype=float)
            else:
                y = prev + (1.0 - math.exp(-2.0 * math.pi * hz * cfg.dt_s)) * (x - prev)
            if math.isfinite(float(y.sum())):  # a NaN sample must not poison the filter state
                st[name] = y
            changes[name] = y
        return replace(meas, **changes)

    @property
    def in_contact(self) -> bool:
        return self.mem.in_contact

    def _normal_corrected(self, meas: Measurement, contact: bool) -> tuple[Array, Array]:
        """The position and velocity to fly on: in contact, the estimate less its errors along
        the wall normal, learnt from the FT (cfg.normal_bias_tau_s). The wall gives the tip's
        normal position twice: geometrically from the estimate (d = n·(p + R p_ee − p_wall))
        and elastically from the force (d = f_n / k̂, the FT being the accurate one); their
        difference, filtered, is the estimate's position error along n (a fading-memory
        alpha-beta filter, which follows a drifting error without lag: a first-order one lagged
        EKF2's drift of ~2 mm/s by 0.2 mm, +1.2 % of force). The tip's normal
        velocity likewise: n·(v + R(ω × p_ee)) from the estimate, ḋ from the FT; their
        difference, low-passed, is the velocity error. The two are learnt apart because an
        estimator's velocity error is not the rate of its position error (EKF2 through PX4:
        position drifting at −2 mm/s while the velocity was −3 to −7 mm/s off, each mm/s worth
        m·k_v ≈ 0.06 N of steady force at the acceleration level; docs/px4.md). Out of contact
        the estimate is flown as it is."""
        mem, cfg, wall = self.mem, self.cfg, self.model.wall
        tau = cfg.normal_bias_tau_s
        if (
            not contact
            or tau <= 0.0
            or wall is None
            or meas.ft_S is None
            or cfg.normal_target != "deflection"
        ):
            mem.normal_bias_m = mem.normal_bias_rate_m_s = mem.normal_vbias_m_s = 0.0
            mem.normal_d_ft_m = math.nan
            return meas.p_W, meas.v_W
        n = wall.R_WC[:, 0]
        p_ee = self.model.params.p_ee_B_m
        tip = meas.p_W + self._R @ p_ee
        d_geom = float(n @ (tip - wall.point_W))
        d_ft = float(self.last_contact_wrench_meas_C[0]) / wall.stiffness_N_m
        if not (math.isfinite(d_geom) and math.isfinite(d_ft)):
            return meas.p_W - mem.normal_bias_m * n, meas.v_W - mem.normal_vbias_m_s * n
        theta = math.exp(-cfg.dt_s / tau)
        alpha = 1.0 - theta
        if math.isfinite(mem.normal_d_ft_m):
            mem.normal_bias_m += mem.normal_bias_rate_m_s * cfg.dt_s
            r = (d_geom - d_ft) - mem.normal_bias_m
            mem.normal_bias_m += (1.0 - theta * theta) * r
            mem.normal_bias_rate_m_s += (1.0 - theta) ** 2 / cfg.dt_s * r
        else:  # the first sample of a contact
            mem.normal_bias_m += alpha * ((d_geom - d_ft) - mem.normal_bias_m)
        if math.isfinite(mem.normal_d_ft_m):  # a velocity needs two samples of this contact
            v_tip_geom = float(n @ (meas.v_W + self._R @ np.cross(self._w_B, p_ee)))
            v_tip_ft = (d_ft - mem.normal_d_ft_m) / cfg.dt_s
            mem.normal_vbias_m_s += alpha * ((v_tip_geom - v_tip_ft) - mem.normal_vbias_m_s)
        mem.normal_d_ft_m = d_ft
        return meas.p_W - mem.normal_bias_m * n, meas.v_W - mem.normal_vbias_m_s * n

    # -- helpers ---------------------------------------------------------------------------
    def _begin(self, meas: Measurement, ref: Reference) -> bool:
        """R of the period, the measured contact wrench (``last_contact_wrench_meas_C``) and the
        contact mode; returns whether the constrained formulation is used."""
        ft = meas.ft_S
        w = np.empty(6)
        mem = self.mem
        mem.in_contact = kernels.measure_contact(
            meas.q_WB,
            self._zeros6 if ft is None else ft,
            ft is not None,
            ref.contact,
            mem.in_contact,
            self._K,
            self._R,
            w,
        )
        self.last_contact_wrench_meas_C = w
        return mem.in_contact

    def measured_contact_wrench(self, meas: Measurement) -> Array:
        """Measured wrench applied to the environment, C frame, moments about the tip (zero
        without a wall or an FT sample): the FT sample through the sensor-to-tip transform."""
        w = np.empty(6)
        ft = meas.ft_S
        kernels.measure_contact(
            meas.q_WB,
            self._zeros6 if ft is None else ft,
            ft is not None,
            False,
            False,
            self._K,
            np.empty((3, 3)),
            w,
        )
        return w

    def _hover_omega2(self, R: Array, w_B: Array) -> Array:
        Gv = self.G.copy()
        Gv[:3] = R @ self.G[:3]
        rhs = -self.w_g.copy()
        rhs[3:] += cross3(w_B, self.inertia @ w_B)
        return np.clip(np.linalg.solve(Gv, rhs), self.omega2_min, self.omega2_max)

    def _finish(
        self,
        t_s: float,
        u: Array | None,
        info: SolveInfo,
        base: Array,
        dt: float,
        rate_limited: bool,
        faces: int = 0,
    ) -> Command:
        """Turn a solved QP (ω² = base + s₂ u[6:12] dt) into a bounded command, or apply the
        documented fallback: the previous command for ``hold_last_command_periods`` failed
        periods, then the hover allocation (rate-limited at the jerk level)."""
        mem = self.mem
        omega = np.empty(6)
        omega2 = np.empty(6)
        flag = -1
        if u is not None and info.ok:
            flag = kernels.bound_command(u, base, self.omega2_scale, dt, self._K, omega2, omega)
        if flag < 0:
            faces = 0
            mem.failures += 1
            if mem.failures <= self.cfg.hold_last_command_periods:
                status = f"hold_previous({info.status})"
                target = mem.omega_cmd * mem.omega_cmd
            else:
                status = f"hover_allocation({info.status})"
                target = self._hover_omega2(self._R, self._w_B)
                if rate_limited:  # move towards hover within the rotor-rate limits
                    dt_s = self.cfg.dt_s
                    target = np.clip(
                        target,
                        mem.omega2 + self.model.params.omega2_rate_min * dt_s,
                        mem.omega2 + self.model.params.omega2_rate_max * dt_s,
                    )
            info = SolveInfo(
                status, info.iterations, info.eq_residual, info.solve_time_us, info.build_time_us
            )
            flag = kernels.clip_command(np.asarray(target, dtype=float), self._K, omega2, omega)
            if flag < 0:  # no finite fallback either (non-finite attitude): keep the last command
                omega, omega2, flag = mem.omega_cmd.copy(), mem.omega2.copy(), 0
        else:
            mem.failures = 0
        mem.omega2 = omega2
        mem.omega_cmd = omega
        sat = (SAT_SPEED if flag == 1 else 0) | faces
        return Command(t_s, omega, self.level, info, mem.in_contact, sat != 0, sat)

    def _solve(self, problem: QpProblem, build_us: float) -> tuple[Array | None, SolveInfo]:
        """Solve (u in the problem's scaled variables) and attach the build time."""
        u, info = self.solver.solve(problem)
        return u, SolveInfo(info.status, info.iterations, info.eq_residual, info.solve_time_us, build_us)

    @abstractmethod
    def step(self, meas: Measurement, ref: Reference) -> Command:
        """One control period: measurement in, bounded propeller-speed command out."""


class _Workspace:
    """Preallocated QP arrays for one (level, contact) shape; constant blocks filled once."""

    def __init__(self, ctrl: QpController, n_c: int, n_in: int, w_H: Array, scale: Array):
        n = 12 + n_c
        self.n = n
        self.H = np.zeros((n, n))
        self.H[np.diag_indices(n)] = w_H
        self.qp = np.zeros(qp_build.qp_size(n))  # what the builders fill: c, A_eq, b_eq, lb, ub
        self.c, self.A_eq, self.b_eq, self.lb, self.ub = qp_build.qp_views(self.qp)
        self.A_eq[:, :6] = ctrl.M
        self.A_eq[3:, 6:12] = -ctrl.G[3:] * ctrl.omega2_scale
        self.lb[:] = -np.inf
        self.ub[:] = np.inf
        self.A_in = np.zeros((n_in, n))
        self.lb_A = np.full(n_in, -np.inf)
        self.ub_A = np.full(n_in, np.inf)
        self.scale = scale
        self.problem = QpProblem(
            H=self.H,
            c=self.c,
            A_eq=self.A_eq,
            b_eq=self.b_eq,
            lb_u=self.lb,
            ub_u=self.ub,
            A_in=self.A_in,
            lb_A=self.lb_A,
            ub_A=self.ub_A,
        )


class AccelerationController(QpController):
    """Thesis 3.2: variables [a (6); ω² (6); w_con (n_c)], eq. 11/14, bounds 12, K linearised."""

    level = "acc"

    def __init__(self, model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None):
        super().__init__(model, cfg, solver)
        s2, sf = self.omega2_scale, FORCE_SCALE_N
        reg = cfg.w_regularization
        W = cfg.w_motion
        self._free = _Workspace(
            self, 0, 0, np.concatenate([W, np.full(6, reg)]), np.concatenate([np.ones(6), np.full(6, s2)])
        )
        self._free.lb[6:12] = self.omega2_min / s2
        self._free.ub[6:12] = self.omega2_max / s2
        self._contact: _Workspace | None = None
        self._n_stab = 0
        self._H_base = self._free.H.copy()
        if model.wall is not None:
            ct = model.contact.contact_type
            C, clo, chi = contact_terms.linear_stability_constraints(model.contact, ct)
            n_c = self.n_c
            n_hol = n_c if cfg.holonomic in ("equality", "inequality") else 0
            w_H = np.concatenate([W, np.full(6, reg), np.full(n_c, cfg.w_wrench * sf * sf)])
            ws = _Workspace(
                self,
                n_c,
                C.shape[0] + n_hol,
                w_H,
                np.concatenate([np.ones(6), np.full(6, s2), np.full(n_c, sf)]),
            )
            ws.lb[6:12] = self.omega2_min / s2
            ws.ub[6:12] = self.omega2_max / s2
            ws.A_in[: C.shape[0], 12:] = C * sf
            ws.lb_A[: C.shape[0]] = clo
            ws.ub_A[: C.shape[0]] = chi
            self._n_stab = C.shape[0]
            self._H_base = ws.H.copy()
            self._contact = ws

    def step(self, meas: Measurement, ref: Reference) -> Command:
        t0 = time.perf_counter_ns()
        meas = self._prefilter(meas)
        self._w_B = meas.gyro_B
        contact = self._begin(meas, ref) and self._contact is not None
        ws = self._contact if contact and self._contact is not None else self._free
        p_W, v_W = self._normal_corrected(meas, contact)
        qp_build.acc_build(
            self._K,
            self._R,
            self.last_contact_wrench_meas_C,
            contact,
            qp_build.acc_measurement(p_W, v_W, meas.gyro_B, self.mem.omega2),
            qp_build.acc_reference(ref),
            ws.H,
            self._H_base,
            self._n_stab,
            ws.qp,
            ws.A_in,
            ws.lb_A,
            ws.ub_A,
        )
        u, info = self._solve(ws.problem, (time.perf_counter_ns() - t0) / 1e3)
        faces = 0
        if u is not None and info.ok:
            faces = kernels.active_faces(
                u,
                ws.lb,
                ws.ub,
                ws.A_in,
                ws.lb_A,
                ws.ub_A,
                self._n_stab if contact else 0,
                0,
                False,
                float(ref.wrench_C[0]),
                self._K,
            )
        return self._finish(meas.t_s, u, info, self._zeros6, 1.0, rate_limited=False, faces=faces)


class JerkController(QpController):
    """Thesis 3.3: variables [j (6); d(ω²)/dt (6); ξ̇ (n_c)], eqs. 29/37, bounds 33-34 and the
    hardware thrust-rate limits (tightest of both), wrench task on ξ̇ (38-41)."""

    level = "jerk"

    def __init__(self, model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None):
        super().__init__(model, cfg, solver)
        s2 = self.omega2_scale
        reg = cfg.w_regularization
        W = cfg.w_motion
        self._free = _Workspace(
            self, 0, 0, np.concatenate([W, np.full(6, reg)]), np.concatenate([np.ones(6), np.full(6, s2)])
        )
        self._contact: _Workspace | None = None
        if model.wall is not None:
            n_c = self.n_c
            ws = _Workspace(
                self,
                n_c,
                0,
                np.concatenate([W, np.full(6, reg), np.full(n_c, cfg.w_wrench)]),
                np.concatenate([np.ones(6), np.full(6, s2), np.ones(n_c)]),
            )
            ws.lb[12:] = -cfg.jerk_xi_dot_max
            ws.ub[12:] = cfg.jerk_xi_dot_max
            self._contact = ws
        self._omega2_measured = cfg.omega2_source == "measured"
        self._differentiated = cfg.wdot_source == "differentiated"

    def step(self, meas: Measurement, ref: Reference) -> Command:
        t0 = time.perf_counter_ns()
        mem = self.mem
        meas = self._prefilter(meas)
        self._w_B = meas.gyro_B
        contact = self._begin(meas, ref) and self._contact is not None
        ws = self._contact if contact and self._contact is not None else self._free
        if self._omega2_measured:
            om = meas.omega_rad_s
            omega2 = om * om
        else:
            omega2 = mem.omega2
        wdot = meas.wdot_B
        p_W, v_W = self._normal_corrected(meas, contact)
        qp_build.jerk_build(
            self._K,
            self._R,
            self.last_contact_wrench_meas_C,
            contact,
            qp_build.jerk_measurement(
                p_W, v_W, meas.gyro_B, meas.accel_B, omega2, self._zeros6 if wdot is None else wdot
            ),
            wdot is not None,
            mem.wdot_state,
            qp_build.jerk_reference(ref),
            ws.qp,
        )
        mem.wdot_state[qp_build.WDOT_HAS_GYRO_PREV] = self._differentiated
        u, info = self._solve(ws.problem, (time.perf_counter_ns() - t0) / 1e3)
        faces = 0
        if u is not None and info.ok:
            faces = kernels.active_faces(
                u, ws.lb, ws.ub, ws.A_in, ws.lb_A, ws.ub_A, 0, self.n_c if contact else 0, True, 0.0, self._K
            )
        return self._finish(meas.t_s, u, info, omega2, self.cfg.dt_s, rate_limited=True, faces=faces)


def make_controller(
    model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None
) -> QpController:
    """The controller of ``cfg.level``."""
    if cfg.level == "acc":
        return AccelerationController(model, cfg, solver)
    return JerkController(model, cfg, solver)
