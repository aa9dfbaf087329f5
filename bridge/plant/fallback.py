"""The plant's own flight controller for the modes that are not offboard (Hold, Position, Land).

When armed outside offboard (before a controller takes over, after an offboard-loss failsafe,
landing) the autopilot emulator flies the vehicle itself, as PX4 would with its position
controller: a PD hold of a position and yaw with exact allocation through the wrench map.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bridge.loop import SimSide
from thex_sitl.model.so3 import quat_to_rot
from thex_sitl.model.wrench import wrench_map


class FallbackController:
    """PD position/attitude hold with exact allocation ω² = G⁻¹[Rᵀ f_W; τ_B] (fully actuated).

    Gains: position ω_n = 2 rad/s, ζ = 1; attitude k_R = 36, k_ω = 12 (s⁻², s⁻¹)."""

    def __init__(self, sim: SimSide) -> None:
        p = sim.params
        self.m = p.mass_kg
        self.J = np.asarray(p.inertia_kg_m2, dtype=float)
        self.Ginv = np.linalg.inv(wrench_map(p))
        self.w2_min, self.w2_max = p.omega_min_rad_s**2, p.omega_max_rad_s**2
        self.p_hold = np.zeros(3)
        self.yaw = 0.0
        self.descend_m_s = 0.0

    def hold_here(self, p_W: Any, q_WB: Any, descend_m_s: float = 0.0) -> None:
        self.p_hold = np.array(p_W, dtype=float)
        R = quat_to_rot(np.asarray(q_WB, dtype=float))
        self.yaw = math.atan2(R[1, 0], R[0, 0])
        self.descend_m_s = descend_m_s

    def omega(self, meas: Any, dt: float) -> np.ndarray:
        self.p_hold[2] -= self.descend_m_s * dt
        R = quat_to_rot(meas.q_WB)
        a = 4.0 * (self.p_hold - meas.p_W) - 4.0 * meas.v_W
        f_W = self.m * (a + np.array([0.0, 0.0, 9.81]))
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        Rd = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        E = Rd.T @ R - R.T @ Rd
        e_R = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
        w = meas.gyro_B
        tau = self.J @ (-36.0 * e_R - 12.0 * w) + np.cross(w, self.J @ w)
        w2 = self.Ginv @ np.concatenate([R.T @ f_W, tau])
        return np.sqrt(np.clip(w2, self.w2_min, self.w2_max))
