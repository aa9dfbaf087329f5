"""Feedback laws: desired acceleration a* (eq. 15), desired jerk j* (eq. 42), and their
contact-consistent replacements along the wall normal (eqs. 26, 43).

Errors point from the measurement towards the reference. Rotational references are expressed
in the current body frame through R_e = Rᵀ R_ref (so ω_ref^B = R_e ω_d, likewise ω̇, ω̈; the
transport terms of R_e are neglected — they vanish when tracking is exact).
"""

from __future__ import annotations

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.reference import Reference
from thex_sitl.model.so3 import Array, skew_part


def desired_acceleration(cfg: ControllerConfig, ref: Reference, p_W: Array, v_W: Array, R: Array,
                         w_B: Array) -> Array:
    """a* = [a_ref + K_v(v_ref − v) + K_p(p_ref − p);  ω̇_ref + K_ω(ω_ref − ω) + K_R vmap(R_ref, R)]."""
    R_e = R.T @ ref.R_WB_ref
    out = np.empty(6)
    out[:3] = ref.a_W + cfg.acc_kv * (ref.v_W - v_W) + cfg.acc_kp * (ref.p_W - p_W)
    out[3:] = (R_e @ ref.wdot_B_ref + cfg.acc_kw * (R_e @ ref.w_B_ref - w_B)
               + cfg.acc_kR * skew_part(R_e))  # skew_part(Rᵀ R_ref) = vmap(R_ref, R)
    return out


def desired_jerk(cfg: ControllerConfig, ref: Reference, p_W: Array, v_W: Array, a_W: Array, R: Array,
                 w_B: Array, wdot_B: Array) -> Array:
    """j* of eq. 42 (the missing '+' signs restored)."""
    R_e = R.T @ ref.R_WB_ref
    out = np.empty(6)
    out[:3] = (ref.j_W + cfg.jerk_ka * (ref.a_W - a_W) + cfg.jerk_kv * (ref.v_W - v_W)
               + cfg.jerk_kp * (ref.p_W - p_W))
    out[3:] = (R_e @ ref.wddot_B_ref + cfg.jerk_kwdot * (R_e @ ref.wdot_B_ref - wdot_B)
               + cfg.jerk_kw * (R_e @ ref.w_B_ref - w_B) + cfg.jerk_kR * skew_part(R_e))
    return out


def constrain_normal(des: Array, n_W: Array, lever_row: Array, normal_target: float) -> Array:
    """Replace the translational component of a desired a* (or j*) along the wall normal.

    ``lever_row`` is the rotational part of the end-effector's normal row of J_con
    (−nᵀ R p̃_ee), so the end-effector's normal acceleration is n·a_t + lever_row·a_r.
    The returned vector gives the end-effector exactly ``normal_target`` along n (eqs. 26, 43,
    generalised to an arbitrary wall and a lever arm).
    """
    out = des.copy()
    t = des[:3]
    along = normal_target - float(lever_row @ des[3:])
    out[:3] = t - n_W * float(n_W @ t) + n_W * along
    return out
