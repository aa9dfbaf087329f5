"""Wrench map and the wrenches of the equations of motion (thesis eqs. 1, 2, 44-49).

Coordinates: generalised velocity ν = [v_W; ω_B] (translation in the inertial frame W, z up;
rotation in the body frame B). Wrenches are [force in W; torque in B] to match.
Gravity g_W = [0, 0, -9.81] m/s², so w_g = [-m g; 0] with the thesis' g = [0, 0, 9.81].
"""

from __future__ import annotations

import numpy as np

from thex_sitl.model.allocation import GRAVITY_M_S2, rotor_layout, wrench_map_of
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, hat

G_W = np.array([0.0, 0.0, -GRAVITY_M_S2])  # gravitational acceleration, inertial frame (z up)


def rotor_geometry(p: VehicleParams) -> tuple[Array, Array]:
    """(positions (6,3), unit thrust axes (6,3)) of the rotors in the body frame."""
    return rotor_layout(p.arm_length_m, p.tilt_rad, p.first_arm_azimuth_rad)


def wrench_map(p: VehicleParams) -> Array:
    """G (6x6): body-frame wrench [f_B; τ_B] = G ω² (eq. 47)."""
    return wrench_map_of(p.c_f, p.c_tau, p.spin, p.arm_length_m, p.tilt_rad, p.first_arm_azimuth_rad)


def G_v(G: Array, R: Array) -> Array:
    """G_v = blkdiag(R, I) G (eq. 48): actuation wrench in [W force; B torque]."""
    out = G.copy()
    out[:3] = R @ G[:3]
    return out


def G_v_dot(G: Array, R: Array, w_B: Array) -> Array:
    """Ġ_v = [[R ω̃, 0], [0, 0]] G (eq. 49, corrected), with Ṙ = R ω̃."""
    out = np.zeros_like(G)
    out[:3] = R @ hat(w_B) @ G[:3]
    return out


def gravity_wrench(mass_kg: float) -> Array:
    """w_g = [m g_W; 0] = [-m g; 0] (eq. 44); its time derivative is zero."""
    return np.concatenate([mass_kg * G_W, np.zeros(3)])


def coriolis_wrench(inertia: Array, w_B: Array) -> Array:
    """w_c = [0; -ω × I ω] (eq. 45)."""
    return np.concatenate([np.zeros(3), -np.cross(w_B, inertia @ w_B)])


def coriolis_wrench_dot(inertia: Array, w_B: Array, wdot_B: Array) -> Array:
    """ẇ_c = [0; -ω̇ × Iω - ω × Iω̇] (eq. 46)."""
    return np.concatenate([np.zeros(3), -np.cross(wdot_B, inertia @ w_B) - np.cross(w_B, inertia @ wdot_B)])


def hover_omega2(p: VehicleParams, R: Array | None = None) -> Array:
    """ω² (6,) that balances gravity with zero torque at attitude R (default level)."""
    R = np.eye(3) if R is None else R
    G = wrench_map(p)
    rhs = -gravity_wrench(p.mass_kg)
    return np.asarray(np.linalg.solve(G_v(G, R), rhs), dtype=np.float64)
