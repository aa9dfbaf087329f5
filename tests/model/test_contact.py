"""Tests of the contact model (thesis 8.4): Jacobians against finite differences of a trajectory,
wrench duality, the stability set and its linearisation, γ / Φ / γ⁻¹ and the FT transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thex_sitl.model.contact import (
    EPS_F_N,
    TANH_CLAMP,
    XI_TANH_MAX,
    StabilityMargins,
    contact_jacobian,
    contact_jacobian_dot,
    contact_to_ft,
    contact_wrench_to_robot,
    ee_jacobian_full,
    ee_pose,
    ee_twist_C,
    embed_selected,
    ft_to_contact,
    gamma,
    gamma_inverse,
    gamma_inverse_checked,
    gamma_inverse_normal_checked,
    gamma_jacobian,
    gamma_jacobian_det_sign,
    gamma_normal,
    in_stability_set,
    linear_stability_constraints,
    select,
    stability_margins,
)
from thex_sitl.model.environment import ContactParams, ContactType
from thex_sitl.model.so3 import expm_so3, log_so3, rpy_to_rot

TYPES = list(ContactType)
# Asymmetric rectangle and nonzero f_min so that offsets and signs are exercised.
PARAMS = ContactParams(
    f_min_N=0.5, mu_s=0.4, mu_torsion_m=0.02, y_range_m=(-0.01, 0.03), z_range_m=(-0.02, 0.005)
)
FAST = settings(max_examples=150, deadline=None)


def _rand_rot(rng: np.random.Generator) -> np.ndarray:
    return expm_so3(rng.normal(size=3) * 1.5)


# ---------------------------------------------------------------------------------------------
# Kinematics
# ---------------------------------------------------------------------------------------------


def _trajectory(seed: int, dt: float = 1e-4, T: float = 0.15):
    """A smooth random trajectory: R integrated from Ṙ = R hat(ω_B) with midpoint steps."""
    rng = np.random.default_rng(seed)
    a_w, f_w, ph_w = rng.normal(size=3) * 2.0, rng.uniform(2, 8, 3), rng.uniform(0, 6, 3)
    a_v, f_v, ph_v = rng.normal(size=3), rng.uniform(1, 5, 3), rng.uniform(0, 6, 3)

    def w_B(t: float) -> np.ndarray:
        return a_w * np.sin(f_w * t + ph_w) + 0.3

    def v_W(t: float) -> np.ndarray:
        return a_v * np.sin(f_v * t + ph_v)

    def p_W(t: float) -> np.ndarray:
        return -a_v / f_v * np.cos(f_v * t + ph_v)

    n = round(T / dt)
    ts = np.arange(n + 1) * dt
    Rs = np.empty((n + 1, 3, 3))
    Rs[0] = _rand_rot(rng)
    for k in range(n):
        Rs[k + 1] = Rs[k] @ expm_so3(w_B(ts[k] + 0.5 * dt) * dt)
    R_WC = _rand_rot(rng)
    p_ee = rng.normal(size=3) * 0.5
    return ts, Rs, w_B, v_W, p_W, R_WC, p_ee, dt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_matches_finite_differences_of_tip_motion(seed: int) -> None:
    ts, Rs, w_B, v_W, p_W, R_WC, p_ee, dt = _trajectory(seed)
    R_CW = R_WC.T
    p_C = np.array([R_CW @ ee_pose(p_W(t), R, p_ee)[0] for t, R in zip(ts, Rs, strict=True)])
    for k in range(50, len(ts) - 1, 150):
        nu = np.concatenate([v_W(ts[k]), w_B(ts[k])])
        v_fd = (p_C[k + 1] - p_C[k - 1]) / (2 * dt)
        # Angular velocity of the tip frame, in C: d/dt R_CB = hat(ω_C) R_CB.
        RCB_p, RCB_m = R_CW @ Rs[k + 1], R_CW @ Rs[k - 1]
        w_fd = log_so3(RCB_p @ RCB_m.T) / (2 * dt)
        twist_fd = np.concatenate([v_fd, w_fd])
        J = ee_jacobian_full(Rs[k], R_WC, p_ee)
        np.testing.assert_allclose(J @ nu, twist_fd, atol=1e-6)
        np.testing.assert_allclose(ee_twist_C(v_W(ts[k]), Rs[k], w_B(ts[k]), R_WC, p_ee), J @ nu, atol=1e-12)
        for ct in TYPES:
            Jc = contact_jacobian(Rs[k], R_WC, p_ee, ct)
            assert Jc.shape == (len(ct.selected), 6)
            np.testing.assert_allclose(Jc @ nu, twist_fd[list(ct.selected)], atol=1e-6)


@pytest.mark.parametrize("seed", [3, 4])
def test_jacobian_dot_matches_finite_difference_of_jacobian(seed: int) -> None:
    ts, Rs, w_B, _, _, R_WC, p_ee, dt = _trajectory(seed)
    for k in range(50, len(ts) - 1, 200):
        for ct in TYPES:
            Jp = contact_jacobian(Rs[k + 1], R_WC, p_ee, ct)
            Jm = contact_jacobian(Rs[k - 1], R_WC, p_ee, ct)
            Jd = contact_jacobian_dot(Rs[k], w_B(ts[k]), R_WC, p_ee, ct)
            assert np.abs(Jd).max() > 1e-2  # non-trivial along this trajectory
            np.testing.assert_allclose(Jd, (Jp - Jm) / (2 * dt), atol=1e-6)


def test_tip_acceleration_is_J_a_plus_Jdot_nu() -> None:
    # d/dt (J ν) = J a + J̇ ν, checked on the same trajectory with a finite-difference a.
    ts, Rs, w_B, v_W, _, R_WC, p_ee, dt = _trajectory(5)
    k = 700
    nu = lambda i: np.concatenate([v_W(ts[i]), w_B(ts[i])])  # noqa: E731
    a = (nu(k + 1) - nu(k - 1)) / (2 * dt)
    J = lambda i: contact_jacobian(Rs[i], R_WC, p_ee, ContactType.FULL)  # noqa: E731
    lhs = (J(k + 1) @ nu(k + 1) - J(k - 1) @ nu(k - 1)) / (2 * dt)
    rhs = J(k) @ a + contact_jacobian_dot(Rs[k], w_B(ts[k]), R_WC, p_ee, ContactType.FULL) @ nu(k)
    np.testing.assert_allclose(lhs, rhs, atol=1e-5)


@pytest.mark.parametrize("seed", range(5))
def test_wrench_duality_equals_force_applied_at_tip(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    R, R_WC, p_ee = _rand_rot(rng), _rand_rot(rng), rng.normal(size=3)
    w = rng.normal(size=6) * np.array([10, 3, 3, 0.5, 0.5, 0.5])
    # Independent derivation: the robot feels force −R_WC f_C at the tip and moment −R_WC M_C;
    # about the CoM in body axes that is r × F_B + M_B with r = p_ee_B.
    F_W = -R_WC @ w[:3]
    tau_B = np.cross(p_ee, R.T @ F_W) + R.T @ (-R_WC @ w[3:])
    expected = np.concatenate([F_W, tau_B])
    np.testing.assert_allclose(-ee_jacobian_full(R, R_WC, p_ee).T @ w, expected, atol=1e-12)
    for ct in TYPES:
        w_sel = select(w, ct)
        got = contact_wrench_to_robot(w_sel, R, R_WC, p_ee, ct)
        np.testing.assert_allclose(got, -contact_jacobian(R, R_WC, p_ee, ct).T @ w_sel, atol=1e-12)
        np.testing.assert_allclose(
            got,
            -ee_jacobian_full(R, R_WC, p_ee).T @ embed_selected(w_sel, ct),
            atol=1e-12,
        )
    # Power: the wrench on the robot does work −w·(J ν) (what the tip gives the environment).
    nu = rng.normal(size=6)
    J = ee_jacobian_full(R, R_WC, p_ee)
    assert math.isclose(expected @ nu, -(w @ (J @ nu)), rel_tol=1e-12, abs_tol=1e-12)


def test_normal_jacobian_hand_case() -> None:
    # Level hover, wall normal along world +x, stick along body +x: pitching up (ω_y > 0) moves a
    # tip 0.6 m ahead *down* and not along the normal; yawing left (ω_z > 0) moves it along +y.
    R, R_WC, p_ee = np.eye(3), np.eye(3), np.array([0.6, 0.0, 0.0])
    np.testing.assert_allclose(
        contact_jacobian(R, R_WC, p_ee, ContactType.NORMAL), [[1, 0, 0, 0, 0, 0]], atol=1e-15
    )
    twist = ee_twist_C(np.zeros(3), R, np.array([0.0, 1.0, 0.0]), R_WC, p_ee)
    np.testing.assert_allclose(twist, [0, 0, -0.6, 0, 1, 0], atol=1e-15)
    # Stick tilted 30° up (pitch −30°): pitch rate now moves the tip along the normal too.
    R = rpy_to_rot(np.array([0.0, -math.pi / 6, 0.0]))
    J = contact_jacobian(R, R_WC, p_ee, ContactType.NORMAL)
    assert math.isclose(J[0, 4], 0.6 * math.sin(math.pi / 6), abs_tol=1e-12)


# ---------------------------------------------------------------------------------------------
# Stability set
# ---------------------------------------------------------------------------------------------


def test_stability_set_hand_cases() -> None:
    p = PARAMS
    ok = np.array([10.0, 1.0, -1.0, 0.05, -0.05, -0.1])
    assert all(in_stability_set(ok, p, ct) for ct in TYPES)
    # Each violation leaves exactly the types that check that constraint.
    cases = {
        "normal": (ok * [0.04, 1, 1, 1, 1, 1], set(TYPES)),
        "friction": (ok + np.array([0, 3.9, 0, 0, 0, 0]), {ContactType.FULL, ContactType.POINT}),
        "torsion": (ok + np.array([0, 0, 0, 0.2, 0, 0]), {ContactType.FULL}),
        "cop_z": (
            ok + np.array([0, 0, 0, 0, 0.11, 0]),
            {ContactType.FULL, ContactType.NORMAL_ORIENTATION},
        ),
        "cop_y": (
            ok + np.array([0, 0, 0, 0, 0, -0.25]),
            {ContactType.FULL, ContactType.NORMAL_ORIENTATION},
        ),
    }
    for name, (w, failing) in cases.items():
        for ct in TYPES:
            assert in_stability_set(w, p, ct) is (ct not in failing), (name, ct)
    # Strictness on the boundary, and NaN.
    edge = np.array([p.f_min_N, 0, 0, 0, 0, 0])
    assert not in_stability_set(edge, p, ContactType.NORMAL)
    assert in_stability_set(edge, p, ContactType.NORMAL, strict=False)
    assert not in_stability_set(np.full(6, np.nan), p, ContactType.FULL, strict=False)
    # CoP ratio convention: M_y/f_x = z_c, −M_z/f_x = y_c.
    m = stability_margins(np.array([10.0, 0, 0, 0, 0.03, -0.2]), p, ContactType.FULL)
    assert isinstance(m, StabilityMargins)
    assert math.isclose(m.cop_z_N_m, min(0.03 + 0.2, 0.05 - 0.03))
    assert math.isclose(m.cop_y_N_m, min(0.2 + 0.1, 0.3 - 0.2))
    assert m.min == min(m.normal_N, m.friction_N, m.torsion_N_m, m.cop_z_N_m, m.cop_y_N_m)
    assert stability_margins(ok, p, ContactType.NORMAL).friction_N == math.inf


def test_negative_normal_force_never_stable_even_with_zero_f_min() -> None:
    p = ContactParams(f_min_N=0.0)
    for fx in (-1.0, 0.0):
        w = np.array([fx, 0.0, 0.0, 0.0, 0.0, 0.0])
        assert not any(in_stability_set(w, p, ct) for ct in TYPES)


def _sample_wrenches(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """Wrenches around the boundary of K (spread > 1 goes beyond it)."""
    p = PARAMS
    fx = rng.uniform(p.f_min_N * 0.8, 40.0, n)
    ang = rng.uniform(0, 2 * math.pi, n)
    rad = p.mu_s * fx * rng.uniform(0.85, spread, n)
    z_c = rng.uniform(-0.03, 0.015, n)
    y_c = rng.uniform(-0.02, 0.04, n)
    return np.column_stack(
        [
            fx,
            rad * np.cos(ang),
            rad * np.sin(ang),
            p.mu_torsion_m * fx * rng.uniform(-spread, spread, n),
            z_c * fx,
            -y_c * fx,
        ]
    )


@pytest.mark.parametrize("ct", TYPES)
def test_linear_constraints_are_inside_K(ct: ContactType) -> None:
    rng = np.random.default_rng(7)
    C, lb, ub = linear_stability_constraints(PARAMS, ct)
    n_fric = PARAMS.cone_sides if 1 in ct.selected else 0
    assert C.shape == (
        1 + n_fric + 2 * (len(ct.selected) - 1 - (2 if n_fric else 0)),
        len(ct.selected),
    )
    W = _sample_wrenches(rng, 20000, 1.1)
    accepted = 0
    for w in W:
        y = C @ select(w, ct)
        if np.all(y >= lb) and np.all(y <= ub):
            accepted += 1
            assert in_stability_set(w, PARAMS, ct, strict=False), w
    assert accepted > 500


def test_circumscribed_polygon_would_fail() -> None:
    # The vertex of the inscribed polygon lies on the circle; a point slightly outside the circle
    # at a vertex angle must violate some polygon row (shows the inscribed construction).
    N = PARAMS.cone_sides
    C, _, ub = linear_stability_constraints(PARAMS, ContactType.POINT)
    fx = 10.0
    for k in range(N):
        th = 2 * math.pi * k / N + math.pi / N  # vertex direction
        for scale, inside in ((0.999, True), (1.001, False)):
            r = scale * PARAMS.mu_s * fx
            y = C @ np.array([fx, r * math.cos(th), r * math.sin(th)])
            assert bool(np.all(y[1:] <= ub[1:])) is inside


def test_well_inside_K_satisfies_fine_polygon() -> None:
    rng = np.random.default_rng(8)
    fine = ContactParams(**{**PARAMS.__dict__, "cone_sides": 32})
    coarse = ContactParams(**{**PARAMS.__dict__, "cone_sides": 4})
    margin = 0.01  # cos(π/32) = 0.9952 > 1 − margin
    Cf, lbf, ubf = linear_stability_constraints(fine, ContactType.FULL)
    Cc, lbc, ubc = linear_stability_constraints(coarse, ContactType.FULL)
    n_in, coarse_fail = 0, 0
    for w in _sample_wrenches(rng, 5000, 1.0):
        m = stability_margins(w, PARAMS, ContactType.FULL)
        fx = w[0]
        deep = (
            m.friction_N > margin * PARAMS.mu_s * fx
            and m.normal_N > 0
            and m.torsion_N_m > 0
            and m.cop_z_N_m > 0
            and m.cop_y_N_m > 0
        )
        if deep:
            n_in += 1
            y = Cf @ w
            assert np.all(y >= lbf - 1e-12) and np.all(y <= ubf + 1e-12)
            yc = Cc @ w
            coarse_fail += not (np.all(yc >= lbc) and np.all(yc <= ubc))
    assert n_in > 300
    assert coarse_fail > 0  # the square misses part of the disk: the test can tell


# ---------------------------------------------------------------------------------------------
# Parametrization
# ---------------------------------------------------------------------------------------------


def _xi(ct: ContactType, lo1: float, hi1: float, lo: float, hi: float):
    n = len(ct.selected)
    return st.tuples(st.floats(lo1, hi1), *[st.floats(lo, hi) for _ in range(n - 1)]).map(np.array)


@st.composite
def _type_and_xi(draw, lo1: float, hi1: float, lo: float, hi: float):
    ct = draw(st.sampled_from(TYPES))
    return ct, draw(_xi(ct, lo1, hi1, lo, hi))


@FAST
@given(_type_and_xi(-20.0, 8.0, -15.0, 15.0))
def test_gamma_lies_strictly_in_K(case) -> None:
    ct, xi = case
    w = gamma(xi, PARAMS, ct)
    assert w.shape == (len(ct.selected),)
    assert in_stability_set(embed_selected(w, ct), PARAMS, ct, strict=True), (ct, xi, w)


def test_gamma_extremes_reach_but_do_not_cross_the_bounds() -> None:
    p, ct = PARAMS, ContactType.FULL
    w = gamma(np.array([2.0, 12.0, 0.0, 12.0, 12.0, 12.0]), p, ct)
    F = w[0]
    assert math.isclose(w[1] / (p.mu_s * F), 1.0, rel_tol=1e-9) and w[1] < p.mu_s * F
    assert math.isclose(w[3] / F, p.mu_torsion_m, rel_tol=1e-9)
    assert math.isclose(w[4] / F, p.z_range_m[1], rel_tol=1e-9)  # M_y/f_x -> z_max
    assert math.isclose(-w[5] / F, p.y_range_m[0], rel_tol=1e-9)  # −M_z/f_x -> y_min
    # Zero ξ (k >= 2): no friction, no torsion, CoP at the rectangle's centre.
    w0 = gamma(np.zeros(6), p, ct)
    np.testing.assert_allclose(w0, [1.5, 0, 0, 0, 1.5 * -0.0075, -1.5 * 0.01], atol=1e-15)
    assert gamma_normal(0.3, p.f_min_N) == gamma(np.array([0.3]), p, ContactType.NORMAL)[0]


@FAST
@given(_type_and_xi(-5.0, 5.0, -6.0, 6.0))
def test_phi_matches_finite_differences_and_is_invertible(case) -> None:
    ct, xi = case
    Phi = gamma_jacobian(xi, PARAMS, ct)
    n = len(xi)
    fd = np.empty((n, n))
    for k in range(n):
        h = 1e-5
        e = np.zeros(n)
        e[k] = h
        fd[:, k] = (gamma(xi + e, PARAMS, ct) - gamma(xi - e, PARAMS, ct)) / (2 * h)
    scale = np.abs(Phi).max(axis=0)  # per column
    assert np.all(np.abs(Phi - fd) <= 1e-6 * scale + 1e-12), (Phi, fd)
    # Block lower-triangular: row 0 depends on ξ₁ only; the moment rows on (ξ₁, own ξ) only.
    assert np.all(Phi[0, 1:] == 0.0)
    first_moment = 3 if 1 in ct.selected else 1
    for r in range(first_moment, n):
        mask = np.ones(n, dtype=bool)
        mask[[0, r]] = False
        assert np.all(Phi[r, mask] == 0.0)
    det = float(np.linalg.det(Phi))
    assert det > 0.0 and gamma_jacobian_det_sign(ct) == 1.0


@FAST
@given(_type_and_xi(-5.0, 5.0, -5.0, 5.0))
def test_gamma_inverse_of_gamma_is_identity(case) -> None:
    ct, xi = case
    back, projected = gamma_inverse_checked(gamma(xi, PARAMS, ct), PARAMS, ct)
    assert not projected
    np.testing.assert_allclose(back, xi, rtol=1e-7, atol=1e-7)


@st.composite
def _image_wrench(draw):
    """A selected wrench on γ's image, drawn in wrench space (not through γ)."""
    ct = draw(st.sampled_from(TYPES))
    p = PARAMS
    fx = draw(st.floats(p.f_min_N + 2 * EPS_F_N, 200.0))
    w = [fx]
    if 1 in ct.selected:
        while True:
            a = draw(st.floats(-0.999, 0.999))
            b = draw(st.floats(-0.999, 0.999))
            # inside the image {a²(1+2b²) < 1, b²(1+2a²) < 1}, with a margin
            if a * a * (1 + 2 * b * b) < 0.998 and b * b * (1 + 2 * a * a) < 0.998:
                break
        w += [a * p.mu_s * fx, b * p.mu_s * fx]
    u = lambda: draw(st.floats(-0.999, 0.999))  # noqa: E731
    if 3 in ct.selected:
        w.append(p.mu_torsion_m * u() * fx)
    if 4 in ct.selected:
        w.append((-0.0075 + 0.0125 * u()) * fx)
    if 5 in ct.selected:
        w.append(-(0.01 + 0.02 * u()) * fx)
    return ct, np.array(w)


@FAST
@given(_image_wrench())
def test_gamma_of_gamma_inverse_is_identity_on_image(case) -> None:
    ct, w = case
    xi, projected = gamma_inverse_checked(w, PARAMS, ct)
    assert not projected
    np.testing.assert_allclose(gamma(xi, PARAMS, ct), w, rtol=1e-9, atol=1e-12)


def test_friction_image_touches_disk_on_axes_and_diagonals_only() -> None:
    # Just inside the unit circle on an axis / a diagonal is in the image; at 22.5° it is not.
    ct, p = ContactType.POINT, PARAMS
    fx = 10.0
    for ang, in_image in ((0.0, True), (math.pi / 4, True), (math.pi / 8, False)):
        r = 0.9999 * p.mu_s * fx
        _, projected = gamma_inverse_checked(np.array([fx, r * math.cos(ang), r * math.sin(ang)]), p, ct)
        assert projected is (not in_image), ang


def _outside_cases():
    p = PARAMS
    F = 10.0
    return [
        (ContactType.NORMAL, np.array([-3.0])),
        (ContactType.NORMAL, np.array([p.f_min_N])),
        (ContactType.NORMAL, np.array([np.nan])),
        (ContactType.NORMAL, np.array([np.inf])),
        (ContactType.POINT, np.array([-2.0, 1.0, -4.0])),
        (ContactType.POINT, np.array([F, 3.0 * p.mu_s * F, 0.5 * p.mu_s * F])),
        (ContactType.POINT, np.array([F, p.mu_s * F, 0.0])),  # on the circle
        (
            ContactType.POINT,
            np.array(
                [
                    F,
                    0.975 * p.mu_s * F * math.cos(math.pi / 8),
                    0.975 * p.mu_s * F * math.sin(math.pi / 8),
                ]
            ),
        ),  # disk \ image
        (ContactType.FULL, np.array([F, 0, 0, 5.0, 0, 0])),
        (ContactType.FULL, np.array([F, 0, 0, 0, 0.5, -1.0])),
        (ContactType.FULL, np.array([F, 0, 0, 0, F * p.z_range_m[1], 0])),  # CoP at the bound
        (ContactType.FULL, np.array([F, 1.0, np.nan, 0, 0, 0])),
        (ContactType.NORMAL_ORIENTATION, np.array([F, -0.5, 1.0])),
        (ContactType.NORMAL_ORIENTATION, np.array([0.0, 0.0, 0.0])),
    ]


@pytest.mark.parametrize(("ct", "w"), _outside_cases())
def test_projection_gives_finite_xi_in_K(ct: ContactType, w: np.ndarray) -> None:
    xi, projected = gamma_inverse_checked(w, PARAMS, ct)
    assert projected
    assert np.all(np.isfinite(xi))
    assert np.all(np.abs(xi[1:]) <= XI_TANH_MAX)
    assert xi[0] >= math.log(EPS_F_N) - 1e-12
    assert in_stability_set(embed_selected(gamma(xi, PARAMS, ct), ct), PARAMS, ct)
    np.testing.assert_array_equal(gamma_inverse(w, PARAMS, ct), xi)


@FAST
@given(
    st.sampled_from(TYPES),
    st.lists(
        st.one_of(st.floats(-1e4, 1e4), st.just(math.nan), st.just(-math.inf)),
        min_size=6,
        max_size=6,
    ),
)
def test_projection_of_arbitrary_wrench_is_finite_and_in_K(ct: ContactType, w6) -> None:
    w = select(np.array(w6), ct)
    xi, projected = gamma_inverse_checked(w, PARAMS, ct)
    assert np.all(np.isfinite(xi))
    assert in_stability_set(embed_selected(gamma(xi, PARAMS, ct), ct), PARAMS, ct)
    if not projected:
        np.testing.assert_allclose(gamma(xi, PARAMS, ct), w, rtol=1e-8, atol=1e-9)


def test_projection_details() -> None:
    p, F = PARAMS, 10.0
    # Negative normal force -> f_min + eps_f.
    xi = gamma_inverse(np.array([-3.0]), p, ContactType.NORMAL)
    assert math.isclose(gamma(xi, p, ContactType.NORMAL)[0], p.f_min_N + EPS_F_N)
    assert gamma_inverse_normal_checked(-3.0, p.f_min_N) == (math.log(EPS_F_N), True)
    eps = 0.05
    xi = gamma_inverse(np.array([-3.0]), p, ContactType.NORMAL, eps_f_N=eps)
    assert math.isclose(gamma(xi, p, ContactType.NORMAL)[0], p.f_min_N + eps)
    with pytest.raises(ValueError, match="eps_f_N"):
        gamma_inverse(np.array([1.0]), p, ContactType.NORMAL, eps_f_N=0.0)
    # Friction beyond μ: radial projection keeps the direction and ends at the image boundary.
    ang = 0.4
    w = np.array([F, 2 * p.mu_s * F * math.cos(ang), 2 * p.mu_s * F * math.sin(ang)])
    g = gamma(gamma_inverse(w, p, ContactType.POINT), p, ContactType.POINT)
    assert math.isclose(math.atan2(g[2], g[1]), ang, abs_tol=1e-5)
    assert 0.9 * p.mu_s * F < math.hypot(g[1], g[2]) < p.mu_s * F
    # CoP beyond z_max -> at (just inside) z_max; NaN -> centre of the rectangle, no friction.
    g = gamma(gamma_inverse(np.array([F, 0, 0, 0, 1.0, 0]), p, ContactType.FULL), p, ContactType.FULL)
    assert math.isclose(g[4] / g[0], p.z_range_m[1], rel_tol=1e-5)
    xi, projected = gamma_inverse_checked(np.full(6, np.nan), p, ContactType.FULL)
    assert projected
    np.testing.assert_array_equal(xi, [math.log(EPS_F_N), 0, 0, 0, 0, 0])
    g = gamma(xi, p, ContactType.FULL)
    assert math.isclose(g[0], p.f_min_N + EPS_F_N) and g[1] == g[2] == g[3] == 0.0
    assert TANH_CLAMP < 1.0 and math.isclose(math.tanh(XI_TANH_MAX), TANH_CLAMP)


def test_gamma_inverse_rejects_wrong_length() -> None:
    with pytest.raises(ValueError, match="FULL"):
        gamma_inverse(np.ones(3), PARAMS, ContactType.FULL)


def test_default_contact_type_comes_from_params() -> None:
    p = ContactParams(contact_type=ContactType.POINT)
    xi = np.array([0.1, 0.2, -0.3])
    np.testing.assert_array_equal(gamma(xi, p), gamma(xi, p, ContactType.POINT))
    C, _, _ = linear_stability_constraints(p)
    assert C.shape[1] == 3


# ---------------------------------------------------------------------------------------------
# FT sensor
# ---------------------------------------------------------------------------------------------


def test_ft_moment_transfer_hand_case() -> None:
    # Level body facing a wall along world +x; sensor at the stick root (0.12 m), tip at 0.6 m.
    # The tip pushes 10 N into the wall and drags 2 N along +z: about the sensor that is a
    # moment (p_ee − p_ft) × f = (0.48, 0, 0) × (10, 0, 2) = (0, −0.96, 0) N m.
    R, R_WC = np.eye(3), np.eye(3)
    p_ft, p_ee = np.array([0.12, 0, 0]), np.array([0.6, 0, 0])
    ft = np.array([10.0, 0, 2.0, 0, -0.96, 0])
    np.testing.assert_allclose(
        ft_to_contact(ft, R, R_WC, p_ft, np.eye(3), p_ee), [10, 0, 2, 0, 0, 0], atol=1e-12
    )
    # Sensor mounted upside down (rolled 180° about x): y and z axes flip.
    R_B_ft = rpy_to_rot(np.array([math.pi, 0, 0]))
    ft_flipped = np.array([10.0, 0, -2.0, 0, 0.96, 0])
    np.testing.assert_allclose(
        ft_to_contact(ft_flipped, R, R_WC, p_ft, R_B_ft, p_ee), [10, 0, 2, 0, 0, 0], atol=1e-12
    )
    # Robot yawed 90° left facing a wall whose normal is world +y; C: x_C = +y_W, y_C = −x_W,
    # z_C = +z_W. The sensor sees the same body-frame reading as before.
    R = rpy_to_rot(np.array([0, 0, math.pi / 2]))
    R_WC = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(
        ft_to_contact(ft, R, R_WC, p_ft, np.eye(3), p_ee), [10, 0, 2, 0, 0, 0], atol=1e-12
    )


@pytest.mark.parametrize("seed", range(4))
def test_ft_round_trip_and_consistency_with_robot_wrench(seed: int) -> None:
    rng = np.random.default_rng(50 + seed)
    R, R_WC, R_B_ft = _rand_rot(rng), _rand_rot(rng), _rand_rot(rng)
    p_ft, p_ee = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.6
    ft = rng.normal(size=6) * 5
    w_C = ft_to_contact(ft, R, R_WC, p_ft, R_B_ft, p_ee)
    np.testing.assert_allclose(contact_to_ft(w_C, R, R_WC, p_ft, R_B_ft, p_ee), ft, atol=1e-12)
    # The wrench the robot feels about its CoM is the same whether computed from the tip wrench
    # (−J_fullᵀ w_C) or directly from the sensor reading (force −f at the sensor origin).
    f_B, m_B = R_B_ft @ ft[:3], R_B_ft @ ft[3:]
    direct = np.concatenate([-R @ f_B, -np.cross(p_ft, f_B) - m_B])
    np.testing.assert_allclose(
        contact_wrench_to_robot(w_C, R, R_WC, p_ee, ContactType.FULL), direct, atol=1e-12
    )
