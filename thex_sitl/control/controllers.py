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
from dataclasses import dataclass

import numpy as np

from thex_sitl.model import contact as contact_terms
from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.feedback import constrain_normal, desired_acceleration, desired_jerk
from thex_sitl.control.qp import QpProblem
from thex_sitl.control.reference import Reference
from thex_sitl.control.solvers import QpSolver, make_solver
from thex_sitl.model.environment import ContactParams, Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, hat, quat_to_rot
from thex_sitl.model.wrench import G_W, wrench_map
from thex_sitl.types import Command, Measurement, SolveInfo

FORCE_SCALE_N = 10.0
EMPTY = np.zeros((0,))


@dataclass(frozen=True)
class ControllerModel:
    """What the controller believes about the vehicle and the world (may differ from the plant)."""

    params: VehicleParams
    G: Array  # 6x6 wrench map used by the controller
    wall: Wall | None = None
    contact: ContactParams = ContactParams()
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


class QpController:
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

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, meas: Measurement) -> None:
        self.mem = _Memory()
        om = np.clip(np.asarray(meas.omega_rad_s, dtype=float), self.model.params.omega_min_rad_s,
                     self.model.params.omega_max_rad_s)
        self.mem.omega_cmd = om.copy()
        self.mem.omega2 = om * om
        self.solver = make_solver(self.cfg.solver) if self.solver is None else self.solver

    @property
    def in_contact(self) -> bool:
        return self.mem.in_contact

    # -- helpers ---------------------------------------------------------------------------
    def _measured_contact_wrench(self, meas: Measurement, R: Array) -> Array:
        """Measured wrench applied to the environment, C frame, moments about the tip."""
        if meas.ft_S is None or self.model.wall is None:
            return np.zeros(6)
        p = self.model.params
        return contact_terms.ft_to_contact(meas.ft_S, R, self.model.wall.R_WC, p.p_ft_B_m, p.R_B_ft,
                                           p.p_ee_B_m)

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
        rhs[3:] += np.cross(w_B, self.inertia @ w_B)
        return np.clip(np.linalg.solve(Gv, rhs), self.omega2_min, self.omega2_max)

    def _finish(self, t_s: float, omega2: Array | None, info: SolveInfo, R: Array, w_B: Array,
                rate_limited: bool) -> Command:
        """Turn a solved ω² into a bounded command, or apply the documented fallback."""
        mem = self.mem
        if omega2 is None or not np.all(np.isfinite(omega2)):
            mem.failures += 1
            if mem.failures <= self.cfg.hold_last_command_periods:
                status = f"hold_previous({info.status})"
                omega2 = mem.omega_cmd * mem.omega_cmd
            else:
                status = f"hover_allocation({info.status})"
                target = self._hover_omega2(R, w_B)
                if rate_limited:  # move towards hover within the rotor-rate limits
                    dt = self.cfg.dt_s
                    lo = mem.omega2 + self.model.params.omega2_rate_min * dt
                    hi = mem.omega2 + self.model.params.omega2_rate_max * dt
                    target = np.minimum(np.maximum(target, lo), hi)
                omega2 = target
            info = SolveInfo(status, info.iterations, info.eq_residual, info.solve_time_us,
                             info.build_time_us)
        else:
            mem.failures = 0
        clipped = np.clip(omega2, self.omega2_min, self.omega2_max)
        saturated = bool(np.any(np.abs(clipped - omega2) > 1e-9 * self.omega2_scale))
        omega = np.sqrt(clipped)
        mem.omega2 = clipped
        mem.omega_cmd = omega
        return Command(t_s, omega, self.level, info, mem.in_contact, saturated)

    def _solve(self, problem: QpProblem, scale: Array) -> tuple[Array | None, SolveInfo]:
        u, info = self.solver.solve(problem)
        if u is None:
            return None, info
        return u * scale, info

    def step(self, meas: Measurement, ref: Reference) -> Command:  # pragma: no cover - abstract
        raise NotImplementedError


class AccelerationController(QpController):
    """Thesis 3.2: variables [a (6); ω² (6); w_con (n_c)], eq. 11/14, bounds 12, K linearised."""

    level = "acc"

    def step(self, meas: Measurement, ref: Reference) -> Command:
        t0 = time.perf_counter_ns()
        cfg, mdl = self.cfg, self.model
        R = quat_to_rot(meas.q_WB)
        w_B = meas.gyro_B
        w_meas_C = self._measured_contact_wrench(meas, R)
        self._update_contact_mode(ref, float(w_meas_C[0]))
        contact = self.mem.in_contact
        n_c = self.n_c if contact else 0
        n = 12 + n_c
        s2, sf = self.omega2_scale, FORCE_SCALE_N

        a_star = desired_acceleration(cfg, ref, meas.p_W, meas.v_W, R, w_B)
        H = np.zeros((n, n))
        c = np.zeros(n)
        A_eq = np.zeros((6, n))
        A_eq[:, :6] = self.M
        A_eq[:3, 6:12] = -(R @ self.G[:3]) * s2
        A_eq[3:, 6:12] = -self.G[3:] * s2
        b_eq = self.w_g.copy()
        b_eq[3:] -= np.cross(w_B, self.inertia @ w_B)
        lb = np.full(n, -np.inf)
        ub = np.full(n, np.inf)
        lb[6:12] = self.omega2_min / s2
        ub[6:12] = self.omega2_max / s2
        rows: list[Array] = []
        lo_rows: list[float] = []
        hi_rows: list[float] = []
        reg = cfg.w_regularization
        H[6:12, 6:12] = reg * np.eye(6)
        c[6:12] = -reg * self.mem.omega2 / s2

        if contact:
            assert mdl.wall is not None
            ct = mdl.contact.contact_type
            p_ee = mdl.params.p_ee_B_m
            J = contact_terms.contact_jacobian(R, mdl.wall.R_WC, p_ee, ct)
            Jd = contact_terms.contact_jacobian_dot(R, w_B, mdl.wall.R_WC, p_ee, ct)
            nu = np.concatenate([meas.v_W, w_B])
            bias = Jd @ nu
            A_eq[:, 12:] = J.T * sf
            # Contact-stability set K, linearised (8.4.4).
            C, clo, chi = contact_terms.linear_stability_constraints(mdl.contact, ct)
            for k in range(C.shape[0]):
                row = np.zeros(n)
                row[12:] = C[k] * sf
                rows.append(row)
                lo_rows.append(clo[k])
                hi_rows.append(chi[k])
            # Wrench task (17-19) with FT feedback.
            w_ref = ref.wrench_C[self.sel]
            w_star = w_ref + cfg.acc_k_contact * (w_ref - w_meas_C[self.sel])
            H[12:, 12:] += cfg.w_wrench * sf * sf * np.eye(n_c)
            c[12:] += -cfg.w_wrench * sf * w_star
            # Holonomic constraint J_con a = −J̇_con ν (3.2.4).
            if cfg.holonomic == "a_con":
                n_W = mdl.wall.normal_W
                d = mdl.wall.penetration_m(meas.p_W + R @ p_ee)
                vn = float(J[0] @ nu)
                target = -cfg.acc_kv[0] * vn - cfg.acc_kp[0] * d - float(bias[0])
                a_star = constrain_normal(a_star, n_W, J[0, 3:], target)
            elif cfg.holonomic in ("equality", "inequality"):
                delta = 0.0 if cfg.holonomic == "equality" else cfg.holonomic_delta
                for k in range(n_c):
                    row = np.zeros(n)
                    row[:6] = J[k]
                    rows.append(row)
                    lo_rows.append(-bias[k] - delta)
                    hi_rows.append(-bias[k] + delta)
            elif cfg.holonomic == "task":
                H[:6, :6] += cfg.w_constraint * J.T @ J
                c[:6] += cfg.w_constraint * J.T @ bias

        W = cfg.w_motion
        H[:6, :6] += np.diag(W)
        c[:6] += -W * a_star
        A_in = np.array(rows) if rows else np.zeros((0, n))
        problem = QpProblem(H=H, c=c, A_eq=A_eq, b_eq=b_eq, lb_u=lb, ub_u=ub, A_in=A_in,
                            lb_A=np.array(lo_rows), ub_A=np.array(hi_rows))
        build_us = (time.perf_counter_ns() - t0) / 1e3
        scale = np.concatenate([np.ones(6), np.full(6, s2), np.full(n_c, sf)])
        u, info = self._solve(problem, scale)
        info = SolveInfo(info.status, info.iterations, info.eq_residual, info.solve_time_us, build_us)
        omega2 = None if u is None or not info.ok else u[6:12]
        return self._finish(meas.t_s, omega2, info, R, w_B, rate_limited=False)


class JerkController(QpController):
    """Thesis 3.3: variables [j (6); d(ω²)/dt (6); ξ̇ (n_c)], eqs. 29/37, bounds 33-34 and the
    hardware thrust-rate limits (tightest of both), wrench task on ξ̇ (38-41)."""

    level = "jerk"

    def _angular_acceleration(self, meas: Measurement, R: Array, w_meas_C: Array,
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
        # "model": invert eq. 1 with the measured rates, rotor speeds and contact wrench.
        w = meas.gyro_B
        tau = self.G[3:] @ omega2 - np.cross(w, self.inertia @ w)
        if self.mem.in_contact and self.model.wall is not None:
            f_B = R.T @ (self.model.wall.R_WC @ w_meas_C[:3])
            m_B = R.T @ (self.model.wall.R_WC @ w_meas_C[3:])
            tau = tau - np.cross(self.model.params.p_ee_B_m, f_B) - m_B
        return self.inertia_inv @ tau

    def step(self, meas: Measurement, ref: Reference) -> Command:
        t0 = time.perf_counter_ns()
        cfg, mdl, mem = self.cfg, self.model, self.mem
        dt = cfg.dt_s
        R = quat_to_rot(meas.q_WB)
        w_B = meas.gyro_B
        w_meas_C = self._measured_contact_wrench(meas, R)
        self._update_contact_mode(ref, float(w_meas_C[0]))
        contact = mem.in_contact
        n_c = self.n_c if contact else 0
        n = 12 + n_c
        s2 = self.omega2_scale

        if cfg.omega2_source == "measured":
            om = np.asarray(meas.omega_rad_s, dtype=float)
            omega2 = om * om
        else:
            omega2 = mem.omega2
        a_W = R @ meas.accel_B + G_W
        wdot = self._angular_acceleration(meas, R, w_meas_C, omega2)
        j_star = desired_jerk(cfg, ref, meas.p_W, meas.v_W, a_W, R, w_B, wdot)

        RG = R @ self.G[:3]
        A_eq = np.zeros((6, n))
        A_eq[:, :6] = self.M
        A_eq[:3, 6:12] = -RG * s2
        A_eq[3:, 6:12] = -self.G[3:] * s2
        # RHS: ẇ_c + Ġ_v ω² − J̇_conᵀ w_con (eq. 37 with our sign of w_con).
        b_eq = np.zeros(6)
        b_eq[:3] = R @ (hat(w_B) @ (self.G[:3] @ omega2))
        b_eq[3:] = -np.cross(wdot, self.inertia @ w_B) - np.cross(w_B, self.inertia @ wdot)
        # Rotor-rate bounds: hardware thrust-rate limits and eqs. 33-34, tightest of both.
        p = mdl.params
        lb = np.full(n, -np.inf)
        ub = np.full(n, np.inf)
        lb[6:12] = np.maximum(p.omega2_rate_min, (self.omega2_min - omega2) / dt) / s2
        ub[6:12] = np.minimum(p.omega2_rate_max, (self.omega2_max - omega2) / dt) / s2
        lb[6:12] = np.minimum(lb[6:12], ub[6:12])  # ω² outside its range: keep feasible
        H = np.zeros((n, n))
        c = np.zeros(n)
        H[6:12, 6:12] = cfg.w_regularization * np.eye(6)

        if contact:
            assert mdl.wall is not None
            ct = mdl.contact.contact_type
            p_ee = p.p_ee_B_m
            J = contact_terms.contact_jacobian(R, mdl.wall.R_WC, p_ee, ct)
            Jd = contact_terms.contact_jacobian_dot(R, w_B, mdl.wall.R_WC, p_ee, ct)
            xi, _ = contact_terms.gamma_inverse_checked(w_meas_C[self.sel], mdl.contact, ct)
            w_con = contact_terms.gamma(xi, mdl.contact, ct)
            Phi = contact_terms.gamma_jacobian(xi, mdl.contact, ct)
            A_eq[:, 12:] = J.T @ Phi
            b_eq -= Jd.T @ w_con
            # Wrench task on ξ̇ (38-41) with feed-forward of the reference's rate.
            w_ref = ref.wrench_C[self.sel]
            w_ref_dot = ref.wrench_dot_C[self.sel]
            floor = mdl.contact.f_min_N + cfg.jerk_force_margin_N
            if w_ref[0] < floor:  # below the floor the reference is constant: no feed-forward
                w_ref = w_ref.copy()
                w_ref[0] = floor
                w_ref_dot = np.zeros(n_c)
            xi_ref, _ = contact_terms.gamma_inverse_checked(w_ref, mdl.contact, ct)
            Phi_ref = contact_terms.gamma_jacobian(xi_ref, mdl.contact, ct)
            xi_dot_ref = np.linalg.solve(Phi_ref, w_ref_dot)
            xi_dot_star = xi_dot_ref + cfg.jerk_k_contact * (xi_ref - xi)
            lb[12:] = -cfg.jerk_xi_dot_max
            ub[12:] = cfg.jerk_xi_dot_max
            H[12:, 12:] = cfg.w_wrench * np.eye(n_c)
            c[12:] = -cfg.w_wrench * xi_dot_star
            # Contact-consistent jerk along the normal (eq. 43, generalised).
            nu = np.concatenate([meas.v_W, w_B])
            d = mdl.wall.penetration_m(meas.p_W + R @ p_ee)
            vn = float(J[0] @ nu)
            an = float(J[0] @ np.concatenate([a_W, wdot]) + Jd[0] @ nu)
            target = -cfg.jerk_ka[0] * an - cfg.jerk_kv[0] * vn - cfg.jerk_kp[0] * d
            j_star = constrain_normal(j_star, mdl.wall.normal_W, J[0, 3:], target)

        W = cfg.w_motion
        H[:6, :6] += np.diag(W)
        c[:6] = -W * j_star
        problem = QpProblem(H=H, c=c, A_eq=A_eq, b_eq=b_eq, lb_u=lb, ub_u=ub,
                            A_in=np.zeros((0, n)), lb_A=EMPTY, ub_A=EMPTY)
        build_us = (time.perf_counter_ns() - t0) / 1e3
        scale = np.concatenate([np.ones(6), np.full(6, s2), np.ones(n_c)])
        u, info = self._solve(problem, scale)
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
