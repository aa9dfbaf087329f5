"""Controller-level checks that need no closed loop."""

from __future__ import annotations

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, make_controller
from thex_sitl.model import contact
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import expm_so3, rot_to_quat
from thex_sitl.sim.task import load_task
from thex_sitl.types import Measurement


def test_measured_contact_wrench_equals_the_contact_models_ft_transform() -> None:
    params, task = default_vehicle(), load_task("constrained")
    ctrl = make_controller(ControllerModel.nominal(params, task.wall, task.contact), ControllerConfig())
    rng = np.random.default_rng(4)
    for _ in range(20):
        R = expm_so3(0.3 * rng.normal(size=3))
        ft = rng.normal(size=6) * 5
        meas = Measurement(
            0.0, np.zeros(3), np.zeros(3), rot_to_quat(R), np.zeros(3), np.zeros(3), np.zeros(6), ft
        )
        expected = contact.ft_to_contact(
            ft, R, task.wall.R_WC, params.p_ft_B_m, params.R_B_ft, params.p_ee_B_m
        )
        np.testing.assert_allclose(ctrl.measured_contact_wrench(meas), expected, atol=1e-12)


# --- compiled kernels against the numpy model functions (which are checked against finite
# differences in tests/model) -------------------------------------------------------------------


def test_kernel_contact_jacobians_equal_the_contact_model_for_every_type() -> None:
    from thex_sitl.control import kernels
    from thex_sitl.model.environment import ContactParams, ContactType

    params, task = default_vehicle(), load_task("constrained")
    rng = np.random.default_rng(7)
    for ct in ContactType:
        cparams = ContactParams(contact_type=ct)
        ctrl = make_controller(ControllerModel.nominal(params, task.wall, cparams), ControllerConfig())
        n_c = len(ct.selected)
        for _ in range(10):
            R = expm_so3(0.5 * rng.normal(size=3))
            w = rng.normal(size=3)
            J, Jd = np.empty((n_c, 6)), np.empty((n_c, 6))
            kernels.contact_jacobians(R, w, ctrl._K, J, Jd)
            np.testing.assert_allclose(
                J, contact.contact_jacobian(R, task.wall.R_WC, params.p_ee_B_m, ct), atol=1e-14
            )
            np.testing.assert_allclose(
                Jd, contact.contact_jacobian_dot(R, w, task.wall.R_WC, params.p_ee_B_m, ct), atol=1e-14
            )


def test_kernel_small_solver_matches_numpy_and_reports_singular() -> None:
    from thex_sitl.control import kernels

    rng = np.random.default_rng(3)
    for n in range(1, 7):
        A = rng.normal(size=(n, n)) + n * np.eye(n)
        b = rng.normal(size=n)
        x = np.empty(n)
        assert kernels.solve_small(A, b, x)
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-12, atol=1e-12)
    assert not kernels.solve_small(np.zeros((3, 3)), np.ones(3), np.empty(3))


def test_jerk_qp_rows_are_the_plants_jerk_equation_at_rest_in_hover() -> None:
    """At hover (ω = 0, level, no contact) eq. 37 reads M j = G_v d(ω²)/dt: the QP rows built
    by the kernel must be exactly [M, −R G s₂] with a zero right-hand side, and the rotor-rate
    box must be the hardware thrust-rate limits (the speed range is far away)."""
    from thex_sitl.model.wrench import hover_omega2

    params = default_vehicle()
    ctrl = make_controller(ControllerModel.nominal(params), ControllerConfig(level="jerk"))
    w2 = hover_omega2(params)
    om = np.sqrt(w2)
    meas = Measurement(
        0.0,
        np.zeros(3),
        np.zeros(3),
        np.array([1.0, 0, 0, 0]),
        np.zeros(3),
        np.array([0.0, 0.0, 9.81]),
        om,
        None,
    )
    ctrl.reset(meas)
    ref = load_task("unconstrained").reference().at(0.0)
    ctrl.step(meas, ref)
    ws = ctrl._free
    s2 = ctrl.omega2_scale
    np.testing.assert_allclose(ws.A_eq[:, :6], params.M, atol=1e-12)
    np.testing.assert_allclose(ws.A_eq[:, 6:12], -ctrl.G * s2, atol=1e-9)
    np.testing.assert_allclose(ws.b_eq, 0.0, atol=1e-12)
    np.testing.assert_allclose(ws.ub[6:12] * s2, params.omega2_rate_max, rtol=1e-12)
    np.testing.assert_allclose(ws.lb[6:12] * s2, params.omega2_rate_min, rtol=1e-12)
