"""The jerk level's contact-consistent normal jerk (eq. 43) includes 2 J̇_n a + J̈_n ν.

The tip's normal coordinate s(t) = n·(p(t) + R(t) p_ee) has third derivative
J_n j + 2 J̇_n a + J̈_n ν; checked against finite differences of s(t) in fast rotation.
"""

from __future__ import annotations

import numpy as np

from thex_sitl.control import kernels
from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, make_controller
from thex_sitl.model.environment import ContactParams, Wall
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import expm_so3, hat, rpy_to_rot

U1 = np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52])
U2 = np.array([0.9, 0.1, -0.42]) / np.linalg.norm([0.9, 0.1, -0.42])


def _angles(t: float) -> tuple[float, float, float, float]:
    """θ1, θ̇1, θ2, θ̇2: rates of several rad/s, changing fast."""
    th1 = 6.0 * t + 20.0 * t**2 + 30.0 * t**3
    th2 = -4.0 * t + 15.0 * np.sin(3.0 * t)
    return th1, 6.0 + 40.0 * t + 90.0 * t**2, th2, -4.0 + 45.0 * np.cos(3.0 * t)


def _R(t: float) -> np.ndarray:
    th1, _, th2, _ = _angles(t)
    return expm_so3(U1 * th1) @ expm_so3(U2 * th2)


def _w(t: float) -> np.ndarray:
    """Body rate of R = exp(u1 θ1) exp(u2 θ2): Bᵀ u1 θ̇1 + u2 θ̇2."""
    _, d1, th2, d2 = _angles(t)
    return expm_so3(U2 * th2).T @ U1 * d1 + U2 * d2


def test_normal_jerk_terms_match_finite_differences_in_fast_rotation() -> None:
    p = default_vehicle()
    wall = Wall(
        point_W=np.array([1.6, 0.0, 0.0]),
        R_WC=rpy_to_rot(np.radians([10.0, -20.0, 35.0])),
        stiffness_N_m=1e4,
        damping_N_s_m=150.0,
        viscous_friction_N_s_m=2.0,
        coulomb_mu=0.0,
    )
    ctrl = make_controller(ControllerModel.nominal(p, wall, ContactParams()), ControllerConfig())
    K = ctrl._K
    n = wall.R_WC[:, 0]
    s = lambda t: float(n @ _R(t) @ p.p_ee_B_m)  # noqa: E731  (translation: constant row)
    t0 = 0.37
    h = 2e-4
    s3 = (s(t0 + 2 * h) - 2 * s(t0 + h) + 2 * s(t0 - h) - s(t0 - 2 * h)) / (2 * h**3)
    e = 1e-5
    w = _w(t0)
    wd = (_w(t0 + e) - _w(t0 - e)) / (2 * e)
    wdd = (_w(t0 + e) - 2 * w + _w(t0 - e)) / e**2
    assert np.linalg.norm(w) > 5.0  # fast
    b = _R(t0).T @ n
    J_j = -b @ np.cross(p.p_ee_B_m, wdd)  # J_n j with j = [0; ω̈]
    bias = kernels.normal_jerk_bias(_R(t0), w, wd, K)
    assert abs(bias) > 10.0  # the terms matter here
    assert abs(J_j + bias - s3) < 1e-5 * max(1.0, abs(s3))
    # hat(ω) sanity of the construction: Rᵀ Ṙ = hat(ω)
    Rd = (_R(t0 + e) - _R(t0 - e)) / (2 * e)
    np.testing.assert_allclose(_R(t0).T @ Rd, hat(w), atol=1e-6)
