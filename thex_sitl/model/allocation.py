"""Rotor geometry, the wrench map G from plain numbers, and what the speed box lets a vehicle do.

Depends on numpy only (no parameter object), so the parameter loader (``params``) can check a
vehicle with it and ``wrench`` can build on it without an import cycle.

Static allocation: hovering at rest at attitude R while applying the wrench w_con (C frame,
moments about the tip) to the environment needs

    G_v(R) ω² = −w_g + J_fullᵀ w_con          (eq. 1 with a = 0, ω = 0),

one ω² since G_v is 6 x 6 and invertible. Along a ray w_con = s·u the required ω² is affine in s,
so the largest s that keeps every rotor inside a shrunken speed box is a 1-D linear program
solved exactly (:func:`ray_interval`).
"""

from __future__ import annotations

import math

import numpy as np

from thex_sitl.model.so3 import Array

#: Share of the thrust range [c_f ω_min², c_f ω_max²] kept free at *each* end for control when a
#: vehicle or a task is checked before a flight (hover, force references).
THRUST_MARGIN = 0.05
#: cond(G) above this is refused unless explicitly overridden (a 0.5° tilt, cond 162, flies
#: push-and-slide 91 % saturated; the shipped vehicle has 8.1).
COND_G_MAX = 100.0
GRAVITY_M_S2 = 9.81  # m/s², g_W = (0, 0, −g), z up


def _rz(t: float) -> Array:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(t: float) -> Array:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotor_layout(arm_length_m: float, tilt_rad: float, first_arm_azimuth_rad: float) -> tuple[Array, Array]:
    """(positions (6,3) m, unit thrust axes (6,3)) in the body frame: rotor i at azimuth
    ψ_0 + i·60°, tilted by (−1)^i α about its arm."""
    pos = np.zeros((6, 3))
    axes = np.zeros((6, 3))
    for i in range(6):
        psi = first_arm_azimuth_rad + i * math.pi / 3.0
        s_i = 1.0 if i % 2 == 0 else -1.0
        axes[i] = _rz(psi) @ _rx(s_i * tilt_rad) @ np.array([0.0, 0.0, 1.0])
        pos[i] = arm_length_m * (_rz(psi) @ np.array([1.0, 0.0, 0.0]))
    return pos, axes


def wrench_map_of(
    c_f: float, c_tau: float, spin: Array, arm_length_m: float, tilt_rad: float, first_arm_azimuth_rad: float
) -> Array:
    """G (6x6): body wrench [f_B; τ_B] = G ω² (eq. 47); c_f N/(rad/s)², c_tau N m/(rad/s)²."""
    pos, axes = rotor_layout(arm_length_m, tilt_rad, first_arm_azimuth_rad)
    G = np.zeros((6, 6))
    for i in range(6):
        G[:3, i] = c_f * axes[i]
        G[3:, i] = c_f * np.cross(pos[i], axes[i]) + spin[i] * c_tau * axes[i]
    return G


def margin_box(omega2_min: float, omega2_max: float, margin: float = THRUST_MARGIN) -> tuple[float, float]:
    """[ω_min², ω_max²] shrunk by ``margin`` of its width at each end."""
    w = omega2_max - omega2_min
    return omega2_min + margin * w, omega2_max - margin * w


def static_rhs(
    mass_kg: float, R_WB: Array, p_ee_B: Array, R_WC: Array, w_con_C: Array, g: float = GRAVITY_M_S2
) -> Array:
    """Right-hand side [f_W; τ_B] of G_v ω² for hovering at rest at R_WB while applying w_con_C
    (C frame, moments about the tip) to the environment: [m g e_z; 0] + J_fullᵀ w_con."""
    R_CW = R_WC.T
    R_CB = R_CW @ R_WB
    px = np.array([[0.0, -p_ee_B[2], p_ee_B[1]], [p_ee_B[2], 0.0, -p_ee_B[0]], [-p_ee_B[1], p_ee_B[0], 0.0]])
    J = np.zeros((6, 6))
    J[:3, :3] = R_CW
    J[:3, 3:] = -R_CB @ px
    J[3:, 3:] = R_CB
    return np.array([0.0, 0.0, mass_kg * g, 0.0, 0.0, 0.0]) + J.T @ np.asarray(w_con_C, dtype=float)


def G_v_of(G: Array, R_WB: Array) -> Array:
    """blkdiag(R, I) G (eq. 48)."""
    out = np.array(G, dtype=float)
    out[:3] = R_WB @ G[:3]
    return out


def ray_interval(Gv: Array, b0: Array, b1: Array, lo: float, hi: float) -> tuple[float, float]:
    """[s_min, s_max] of the s for which ω² = G_v⁻¹ (b0 + s b1) lies in [lo, hi] for every rotor
    (empty: s_min > s_max)."""
    a = np.linalg.solve(Gv, b0)
    c = np.linalg.solve(Gv, b1)
    s_lo, s_hi = -math.inf, math.inf
    for ai, ci in zip(a, c, strict=True):
        if abs(ci) < 1e-15 * max(1.0, abs(ai)):
            if not lo <= ai <= hi:
                return math.inf, -math.inf
            continue
        t1, t2 = (lo - ai) / ci, (hi - ai) / ci
        s_lo, s_hi = max(s_lo, min(t1, t2)), min(s_hi, max(t1, t2))
    return s_lo, s_hi
