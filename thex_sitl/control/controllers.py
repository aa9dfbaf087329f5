"""The acceleration-level (thesis 3.2) and jerk-level (thesis 3.3) QP controllers.

Both are the same kind of object: ``reset(measurement)`` then ``step(measurement, reference)
-> Command`` once per control period. They never see where measurements come from (in-process
plant, MAVLink, a real autopilot) — that is the point of the design.

Sign convention (``thex_sitl.types``): w_con is applied by the end-effector to the environment,
so the robot's equation of motion is  M a = w_g + w_c + G_v ω² − J_conᵀ w_con.
The QP variables are scaled (ω² and d(ω²)/dt by the nominal hover ω², forces by 10 N) so the
KKT system is well conditioned (REFERENCE §5); problems are built already scaled.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.feedback import constrain_normal, desired_acceleration, desired_jerk
from thex_sitl.control.qp import QpProblem
from thex_sitl.control.reference import Reference
from thex_sitl.control.solvers import QpSolver, make_solver
from thex_sitl.model import contact as contact_terms
from thex_sitl.model.environment import ContactParams, Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, cross3, hat, quat_to_rot
from thex_sitl.model.wrench import G_W, wrench_map
from thex_sitl.types import Command, Measurement, SolveInfo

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
    def nominal(params: VehicleParams, wall: Wall | None = None,
                contact: ContactParams | None = None) -> ControllerModel:
        return ControllerModel(params, wrench_map(params), wall, contact or ContactParams())


class _Memory:
    """The controller's state between periods (explicit, small, resettable)."""

    def __init__(self) -> None:
        self.omega2 = np.zeros(6)  # last commanded ω², (rad/s)²
        self.omega_cmd = np.zeros(6)  # last command, rad/s
        self.in_contact = False
        self.failures = 0
        self.gyro_prev: Array | None = None
        self.wdot_filtered = np.zeros(3)
        self.filtered: dict[str, Array] = {}  # low-pass states of the pre-filter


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
        self.w_g = np.array([0.0, 0.0, -p.mass_kg * 9.81, 0.0, 0.0, 0.0])
        hover = np.linalg.solve(self.G, np.array([0.0, 0.0, p.mass_kg * 9.81, 0, 0, 0]))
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
        self._R_CW = model.wall.R_WC.T.copy() if model.wall is not None else np.eye(3)

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, meas: Measurement) -> None:
        self.mem = _Memory()
        om = np.clip(np.asarray(meas.omega_rad_s, dtype=float), self.model.params.omega_min_rad_s,
                     self.model.params.omega_max_rad_s)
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
        for name, hz in (("gyro_B", cfg.imu_filter_hz), ("accel_B", cfg.imu_filter_hz),
                         ("ft_S", cfg.ft_filter_hz)):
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

    # -- helpers ---------------------------------------------------------------------------
    def _measured_contact_wrench(self, meas: Measurement, R: Array) -> Array:
        """Measured wrench applied to the environment, C frame, moments about the tip."""
        if meas.ft_S is None or self.model.wall is None or not meas.ft_S.any():
            w = np.zeros(6)
        else:
            # contact_terms.ft_to_contact, with its constant sensor-to-tip part precomputed.
            w_B = self._ft_to_tip_B @ meas.ft_S
            R_CB = self._R_CW @ R
            w = np.concatenate((R_CB @ w_B[:3], R_CB @ w_B[3:]))
        self.last_contact_wrench_meas_C = w
        return w

    def _update_contact_mode(self, ref: Reference, f_n_meas: float) -> None:
        if self.model.wall is None:
            self.mem.in_contact = False
            return
        if not self.mem.in_contact:
            self.mem.in_contact = ref.contact and f_n_meas > self.model.contact_on_N
        else:
            self.mem.in_contact = ref.contact and f_n_meas > self.model.contact_off_N

    def _hover_omega2(self, R: Array, w_B: Array) -> Array:
        Gv = self.G.copy()
        Gv[:3] = R @ self.G[:3]
        rhs = -self.w_g.copy()
        rhs[3:] += cross3(w_B, self.inertia @ w_B)
        return np.clip(np.linalg.solve(Gv, rhs), self.omega2_min, self.omega2_max)

    def _finish(self, t_s: float, omega2: Array | None, info: SolveInfo, R: Array, w_B: Array,
                rate_limited: bool) -> Command:
        """Turn a solved ω² into a bounded command, or apply the documented fallback."""
        mem = self.mem
        if omega2 is None or not math.isfinite(float(omega2.sum())):  # sum: NaN/inf if any is
            mem.failures += 1
            if mem.failures <= self.cfg.hold_last_command_periods:
                status = f"hold_previous({info.status})"
                omega2 = mem.omega_cmd * mem.omega_cmd
            else:
                status = f"hover_allocation({info.status})"
                target = self._hover_omega2(R, w_B)
                if rate_limited:  # move towards hover within the rotor-rate limits
                    dt = self.cfg.dt_s
                    target = np.clip(target, mem.omega2 + self.model.params.omega2_rate_min * dt,
                                     mem.omega2 + self.model.params.omega2_rate_max * dt)
                omega2 = target
            info = SolveInfo(status, info.iterations, info.eq_residual, info.solve_time_us,
                             info.build_time_us)
        else:
            mem.failures = 0
        lo, hi = float(omega2.min()), float(omega2.max())
        clipped = (np.clip(omega2, self.omega2_min, self.omega2_max)
                   if lo < self.omega2_min or hi > self.omega2_max else omega2)
        # Saturated: a rotor at (or clipped to) a speed limit; the QP's bounds put ω² exactly on it.
        saturated = lo <= self.omega2_min * (1 + 1e-6) or hi >= self.omega2_max * (1 - 1e-6)
        omega = np.sqrt(clipped)
        mem.omega2 = clipped
        mem.omega_cmd = omega
        return Command(t_s, omega, self.level, info, mem.in_contact, saturated)

    def _solve(self, problem: QpProblem, scale: Array) -> tuple[Array | None, SolveInfo]:
        u, info = self.solver.solve(problem)
        if u is None:
            return None, info
        return u * scale, info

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
        self.c = np.zeros(n)
        self.A_eq = np.zeros((6, n))
        self.A_eq[:, :6] = ctrl.M
        self.A_eq[3:, 6:12] = -ctrl.G[3:] * ctrl.omega2_scale
        self.b_eq = np.zeros(6)
        self.lb = np.full(n, -np.inf)
        self.ub = np.full(n, np.inf)
        self.A_in = np.zeros((n_in, n))
        self.lb_A = np.full(n_in, -np.inf)
        self.ub_A = np.full(n_in, np.inf)
        self.scale = scale
        self.problem = QpProblem(H=self.H, c=self.c, A_eq=self.A_eq, b_eq=self.b_eq, lb_u=self.lb,
                                 ub_u=self.ub, A_in=self.A_in, lb_A=self.lb_A, ub_A=self.ub_A)


class AccelerationController(QpController):
    """Thesis 3.2: variables [a (6); ω² (6); w_con (n_c)], eq. 11/14, bounds 12, K linearised."""

    level = "acc"

    def __init__(self, model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None):
        super().__init__(model, cfg, solver)
        s2, sf = self.omega2_scale, FORCE_SCALE_N
        reg = cfg.w_regularization
        W = cfg.w_motion
        self._free = _Workspace(self, 0, 0, np.concatenate([W, np.full(6, reg)]),
                                np.concatenate([np.ones(6), np.full(6, s2)]))
        self._free.lb[6:12] = self.omega2_min / s2
        self._free.ub[6:12] = self.omega2_max / s2
        self._contact: _Workspace | None = None
        if model.wall is not None:
            ct = model.contact.contact_type
            C, clo, chi = contact_terms.linear_stability_constraints(model.contact, ct)
            n_c = self.n_c
            n_hol = n_c if cfg.holonomic in ("equality", "inequality") else 0
            w_H = np.concatenate([W, np.full(6, reg), np.full(n_c, cfg.w_wrench * sf * sf)])
            ws = _Workspace(self, n_c, C.shape[0] + n_hol, w_H,
                            np.concatenate([np.ones(6), np.full(6, s2), np.full(n_c, sf)]))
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
        cfg, mdl = self.cfg, self.model
        meas = self._prefilter(meas)
        R = quat_to_rot(meas.q_WB)
        w_B = meas.gyro_B
        w_meas_C = self._measured_contact_wrench(meas, R)
        self._update_contact_mode(ref, float(w_meas_C[0]))
        contact = self.mem.in_contact and self._contact is not None
        ws = self._contact if contact and self._contact is not None else self._free
        s2, sf = self.omega2_scale, FORCE_SCALE_N

        a_star = desired_acceleration(cfg, ref, meas.p_W, meas.v_W, R, w_B)
        ws.A_eq[:3, 6:12] = (R @ self.G[:3]) * -s2
        ws.b_eq[:] = self.w_g
        ws.b_eq[3:] -= cross3(w_B, self.inertia @ w_B)
        ws.c[6:12] = self.mem.omega2 * (-cfg.w_regularization / s2)

        if contact:
            assert mdl.wall is not None
            ct = mdl.contact.contact_type
            p_ee = mdl.params.p_ee_B_m
            J = contact_terms.contact_jacobian(R, mdl.wall.R_WC, p_ee, ct)
            Jd = contact_terms.contact_jacobian_dot(R, w_B, mdl.wall.R_WC, p_ee, ct)
            nu = np.concatenate([meas.v_W, w_B])
            bias = Jd @ nu
            ws.A_eq[:, 12:] = J.T * sf
            # Wrench task (17-19) with FT feedback.
            w_ref = ref.wrench_C[self.sel]
            w_star = w_ref + cfg.acc_k_contact * (w_ref - w_meas_C[self.sel])
            ws.c[12:] = w_star * (-cfg.w_wrench * sf)
            # Holonomic constraint J_con a = −J̇_con ν (3.2.4).
            if cfg.holonomic == "a_con":
                d = mdl.wall.penetration_m(meas.p_W + R @ p_ee)
                target = -cfg.acc_kv[0] * float(J[0] @ nu) - cfg.acc_kp[0] * d - float(bias[0])
                a_star = constrain_normal(a_star, mdl.wall.normal_W, J[0, 3:], target)
            elif cfg.holonomic in ("equality", "inequality"):
                delta = 0.0 if cfg.holonomic == "equality" else cfg.holonomic_delta
                k0 = self._n_stab
                ws.A_in[k0:, :6] = J
                ws.lb_A[k0:] = -bias - delta
                ws.ub_A[k0:] = -bias + delta
            elif cfg.holonomic == "task":
                ws.H[:6, :6] = self._H_base[:6, :6] + cfg.w_constraint * (J.T @ J)
                ws.c[:6] = cfg.w_constraint * (J.T @ bias)

        if cfg.holonomic == "task" and contact:
            ws.c[:6] -= cfg.w_motion * a_star
        else:
            ws.c[:6] = cfg.w_motion * -a_star
        build_us = (time.perf_counter_ns() - t0) / 1e3
        u, info = self._solve(ws.problem, ws.scale)
        info = SolveInfo(info.status, info.iterations, info.eq_residual, info.solve_time_us, build_us)
        omega2 = None if u is None or not info.ok else u[6:12]
        return self._finish(meas.t_s, omega2, info, R, w_B, rate_limited=False)


class JerkController(QpController):
    """Thesis 3.3: variables [j (6); d(ω²)/dt (6); ξ̇ (n_c)], eqs. 29/37, bounds 33-34 and the
    hardware thrust-rate limits (tightest of both), wrench task on ξ̇ (38-41)."""

    level = "jerk"

    def __init__(self, model: ControllerModel, cfg: ControllerConfig, solver: QpSolver | None = None):
        super().__init__(model, cfg, solver)
        s2 = self.omega2_scale
        reg = cfg.w_regularization
        W = cfg.w_motion
        self._free = _Workspace(self, 0, 0, np.concatenate([W, np.full(6, reg)]),
                                np.concatenate([np.ones(6), np.full(6, s2)]))
        self._contact: _Workspace | None = None
        if model.wall is not None:
            n_c = self.n_c
            ws = _Workspace(self, n_c, 0, np.concatenate([W, np.full(6, reg), np.full(n_c, cfg.w_wrench)]),
                            np.concatenate([np.ones(6), np.full(6, s2), np.ones(n_c)]))
            ws.lb[12:] = -cfg.jerk_xi_dot_max
            ws.ub[12:] = cfg.jerk_xi_dot_max
            self._contact = ws
        p = model.params
        self._rate_lo = p.omega2_rate_min
        self._rate_hi = p.omega2_rate_max

    def _angular_acceleration(self, meas: Measurement, R: Array, w_con_C: Array | None,
                              omega2: Array) -> Array:
        cfg = self.cfg
        if cfg.wdot_source == "measured" and meas.wdot_B is not None:
            return np.asarray(meas.wdot_B, dtype=float)
        if cfg.wdot_source == "differentiated":
            mem = self.mem
            if mem.gyro_prev is not None:
                raw = (meas.gyro_B - mem.gyro_prev) / cfg.dt_s
                alpha = 1.0 - math.exp(-2 * math.pi * cfg.wdot_filter_hz * cfg.dt_s)
                mem.wdot_filtered = mem.wdot_filtered + alpha * (raw - mem.wdot_filtered)
            mem.gyro_prev = np.array(meas.gyro_B, dtype=float)
            return mem.wdot_filtered
        # "model": invert eq. 1 with the measured rates, rotor speeds and the contact wrench as
        # the contact model knows it (the selected components, projected into K: w_con_C).
        w = meas.gyro_B
        tau = self.G[3:] @ omega2 - cross3(w, self.inertia @ w)
        if w_con_C is not None and self.model.wall is not None:
            A = R.T @ self.model.wall.R_WC
            tau = tau - cross3(self.model.params.p_ee_B_m, A @ w_con_C[:3]) - A @ w_con_C[3:]
        wdot: Array = self.inertia_inv @ tau
        return wdot

    def step(self, meas: Measurement, ref: Reference) -> Command:
        t0 = time.perf_counter_ns()
        cfg, mdl, mem = self.cfg, self.model, self.mem
        dt = cfg.dt_s
        meas = self._prefilter(meas)
        R = quat_to_rot(meas.q_WB)
        w_B = meas.gyro_B
        w_meas_C = self._measured_contact_wrench(meas, R)
        self._update_contact_mode(ref, float(w_meas_C[0]))
        contact = mem.in_contact and self._contact is not None
        ws = self._contact if contact and self._contact is not None else self._free
        s2 = self.omega2_scale

        if cfg.omega2_source == "measured":
            om = np.asarray(meas.omega_rad_s, dtype=float)
            omega2 = om * om
        else:
            omega2 = mem.omega2
        a_W = R @ meas.accel_B + G_W
        xi = w_con = w_con_C = None
        if contact:
            ct = mdl.contact.contact_type
            # ξ_meas = γ⁻¹(w_meas) (eq. 41), projected into the image of γ when outside it.
            xi, _ = contact_terms.gamma_inverse_checked(w_meas_C[self.sel], mdl.contact, ct)
            w_con = contact_terms.gamma(xi, mdl.contact, ct)
            w_con_C = np.zeros(6)
            w_con_C[self.sel] = w_con
        wdot = self._angular_acceleration(meas, R, w_con_C, omega2)
        j_star = desired_jerk(cfg, ref, meas.p_W, meas.v_W, a_W, R, w_B, wdot)

        RG = R @ self.G[:3]
        ws.A_eq[:3, 6:12] = RG * -s2
        # RHS: ẇ_c + Ġ_v ω² − J̇_conᵀ w_con (eq. 37 with our sign of w_con).
        Iw = self.inertia @ w_B
        ws.b_eq[:3] = R @ cross3(w_B, self.G[:3] @ omega2)
        ws.b_eq[3:] = -cross3(wdot, Iw) - cross3(w_B, self.inertia @ wdot)
        # Rotor-rate bounds: hardware thrust-rate limits and eqs. 33-34, tightest of both.
        lo = np.maximum((self.omega2_min - omega2) / dt, self._rate_lo)
        hi = np.minimum((self.omega2_max - omega2) / dt, self._rate_hi)
        ws.ub[6:12] = hi / s2
        ws.lb[6:12] = np.minimum(lo, hi) / s2  # ω² outside its range: keep feasible

        if contact:
            assert mdl.wall is not None and xi is not None and w_con is not None
            ct = mdl.contact.contact_type
            p_ee = mdl.params.p_ee_B_m
            J = contact_terms.contact_jacobian(R, mdl.wall.R_WC, p_ee, ct)
            Jd = contact_terms.contact_jacobian_dot(R, w_B, mdl.wall.R_WC, p_ee, ct)
            Phi = contact_terms.gamma_jacobian(xi, mdl.contact, ct)
            ws.A_eq[:, 12:] = J.T @ Phi
            ws.b_eq -= Jd.T @ w_con
            # Wrench task on ξ̇ (38-41) with feed-forward of the reference's rate.
            w_ref = ref.wrench_C[self.sel]
            w_ref_dot = ref.wrench_dot_C[self.sel]
            floor = mdl.contact.f_min_N + cfg.jerk_force_margin_N
            if w_ref[0] < floor:  # below the floor the reference is constant: no feed-forward
                w_ref = w_ref.copy()
                w_ref[0] = floor
                w_ref_dot = np.zeros(self.n_c)
            xi_ref, _ = contact_terms.gamma_inverse_checked(w_ref, mdl.contact, ct)
            Phi_ref = contact_terms.gamma_jacobian(xi_ref, mdl.contact, ct)
            if self.n_c == 1:
                xi_dot_ref = w_ref_dot / Phi_ref[0, 0]
            else:
                xi_dot_ref = np.linalg.solve(Phi_ref, w_ref_dot)
            xi_dot_star = xi_dot_ref + cfg.jerk_k_contact * (xi_ref - xi)
            ws.c[12:] = xi_dot_star * -cfg.w_wrench
            # Contact-consistent jerk along the normal (eq. 43, generalised).
            nu = np.concatenate([meas.v_W, w_B])
            d = mdl.wall.penetration_m(meas.p_W + R @ p_ee)
            vn = float(J[0] @ nu)
            an = float(J[0, :3] @ a_W + J[0, 3:] @ wdot + Jd[0] @ nu)
            target = -cfg.jerk_ka[0] * an - cfg.jerk_kv[0] * vn - cfg.jerk_kp[0] * d
            j_star = constrain_normal(j_star, mdl.wall.normal_W, J[0, 3:], target)

        ws.c[:6] = cfg.w_motion * -j_star
        build_us = (time.perf_counter_ns() - t0) / 1e3
        u, info = self._solve(ws.problem, ws.scale)
        info = SolveInfo(info.status, info.iterations, info.eq_residual, info.solve_time_us, build_us)
        new_omega2 = None
        if u is not None and info.ok:
            new_omega2 = omega2 + u[6:12] * dt
        return self._finish(meas.t_s, new_omega2, info, R, w_B, rate_limited=True)


def make_controller(model: ControllerModel, cfg: ControllerConfig,
                    solver: QpSolver | None = None) -> QpController:
    """The controller of ``cfg.level``."""
    if cfg.level == "acc":
        return AccelerationController(model, cfg, solver)
    return JerkController(model, cfg, solver)
