"""Quintic reference: derivatives against finite differences, waypoints, continuity, SO(3)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from thex_sitl.control.reference import (
    Reference,
    ReferenceTrajectory,
    quintic_coeffs,
    rest_to_rest,
)
from thex_sitl.model.so3 import expm_so3, hat, log_so3, rpy_to_rot

H = 1e-5  # s, finite-difference step


def _random_trajectory(seed: int, with_velocity: bool = False) -> ReferenceTrajectory:
    rng = np.random.default_rng(seed)
    n = 5
    times = np.cumsum(np.concatenate([[0.3], rng.uniform(0.7, 2.0, n - 1)]))
    p = rng.uniform(-1.0, 1.0, (n, 3))
    R = np.array([rpy_to_rot(rng.uniform(-0.6, 0.6, 3)) for _ in range(n)])
    w = np.column_stack([rng.uniform(0.0, 15.0, n), rng.uniform(-2.0, 2.0, (n, 5))])
    v = rng.uniform(-0.5, 0.5, (n, 3)) if with_velocity else None
    return ReferenceTrajectory(times, p, R, w, v_W=v)


def _interior_times(ref: ReferenceTrajectory, n_per_segment: int = 7) -> list[float]:
    """Sample times strictly inside segments (finite differences must not straddle a join)."""
    t = ref.times_s
    out: list[float] = []
    for a, b in itertools.pairwise(t):
        out.extend(np.linspace(a, b, n_per_segment + 2)[1:-1].tolist())
    return out


def test_rest_to_rest_boundary_values_and_derivatives() -> None:
    T = 1.7
    assert rest_to_rest(0.0, T) == (0.0, 0.0, 0.0, pytest.approx(60.0 / T**3))
    s1, sd1, sdd1, sddd1 = rest_to_rest(1.0, T)
    assert s1 == pytest.approx(1.0, abs=1e-15)
    assert sd1 == pytest.approx(0.0, abs=1e-15)
    assert sdd1 == pytest.approx(0.0, abs=1e-15)
    assert sddd1 == pytest.approx(60.0 / T**3)
    for tau in np.linspace(0.05, 0.95, 11):
        d = H / T
        lo, hi = rest_to_rest(tau - d, T), rest_to_rest(tau + d, T)
        here = rest_to_rest(tau, T)
        for i in range(3):
            fd = (hi[i] - lo[i]) / (2 * H)
            assert fd == pytest.approx(here[i + 1], rel=1e-6, abs=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_general_quintic_matches_boundary_conditions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p0, v0, a0, pf, vf, af = rng.normal(size=(6, 3))
    T = rng.uniform(0.3, 3.0)
    c = quintic_coeffs(p0, v0, a0, pf, vf, af, T)
    poly = [np.polynomial.Polynomial(c[:, i]) for i in range(3)]

    def ev(k: int, t: float) -> np.ndarray:
        return np.array([p.deriv(k)(t) if k else p(t) for p in poly])

    for k, (start, end) in enumerate([(p0, pf), (v0, vf), (a0, af)]):
        np.testing.assert_allclose(ev(k, 0.0), start, atol=1e-12)
        np.testing.assert_allclose(ev(k, T), end, atol=1e-9)


def test_rest_to_rest_quintic_is_the_general_one_with_zero_boundaries() -> None:
    p0, pf, T = np.array([0.1, -0.4, 2.0]), np.array([1.2, 0.3, 1.0]), 2.5
    z = np.zeros(3)
    c = quintic_coeffs(p0, z, z, pf, z, z, T)
    for tau in (0.1, 0.5, 0.77):
        t = tau * T
        p = sum(c[i] * t**i for i in range(6))
        s = rest_to_rest(tau, T)[0]
        np.testing.assert_allclose(p, p0 + s * (pf - p0), atol=1e-13)


@pytest.mark.parametrize("with_velocity", [False, True])
def test_translational_derivatives_match_finite_differences(with_velocity: bool) -> None:
    ref = _random_trajectory(1, with_velocity)
    for t in _interior_times(ref):
        r, lo, hi = ref.at(t), ref.at(t - H), ref.at(t + H)
        for name, dname in (("p_W", "v_W"), ("v_W", "a_W"), ("a_W", "j_W")):
            fd = (getattr(hi, name) - getattr(lo, name)) / (2 * H)
            np.testing.assert_allclose(fd, getattr(r, dname), rtol=1e-5, atol=1e-5)


def test_rotational_derivatives_match_finite_differences() -> None:
    ref = _random_trajectory(2)
    for t in _interior_times(ref):
        r, lo, hi = ref.at(t), ref.at(t - H), ref.at(t + H)
        # ω from the group: log(R(t−h)ᵀ R(t+h)) / 2h, and Ṙ = R hat(ω) (body-frame convention).
        w_fd = log_so3(lo.R_WB_ref.T @ hi.R_WB_ref) / (2 * H)
        np.testing.assert_allclose(w_fd, r.w_B_ref, rtol=1e-6, atol=1e-7)
        Rdot_fd = (hi.R_WB_ref - lo.R_WB_ref) / (2 * H)
        np.testing.assert_allclose(Rdot_fd, r.R_WB_ref @ hat(r.w_B_ref), atol=1e-6)
        for name, dname in (("w_B_ref", "wdot_B_ref"), ("wdot_B_ref", "wddot_B_ref")):
            fd = (getattr(hi, name) - getattr(lo, name)) / (2 * H)
            np.testing.assert_allclose(fd, getattr(r, dname), rtol=1e-5, atol=1e-5)


def test_wrench_derivative_matches_finite_differences() -> None:
    ref = _random_trajectory(3)
    for t in _interior_times(ref):
        r, lo, hi = ref.at(t), ref.at(t - H), ref.at(t + H)
        fd = (hi.wrench_C - lo.wrench_C) / (2 * H)
        np.testing.assert_allclose(fd, r.wrench_dot_C, rtol=1e-6, atol=1e-6)


def test_waypoints_are_hit_exactly_at_rest() -> None:
    rng = np.random.default_rng(4)
    n = 4
    times = np.array([0.0, 1.0, 2.5, 4.0])
    p = rng.normal(size=(n, 3))
    R = np.array([rpy_to_rot(rng.uniform(-1.0, 1.0, 3)) for _ in range(n)])
    w = rng.uniform(0.0, 10.0, (n, 6))
    ref = ReferenceTrajectory(times, p, R, w)
    for k, t in enumerate(times):
        r = ref.at(float(t))
        np.testing.assert_allclose(r.p_W, p[k], atol=1e-12)
        np.testing.assert_allclose(r.R_WB_ref, R[k], atol=1e-12)
        np.testing.assert_allclose(r.wrench_C, w[k], atol=1e-12)
        for z in (r.v_W, r.a_W, r.w_B_ref, r.wdot_B_ref, r.wrench_dot_C):
            np.testing.assert_allclose(z, 0.0, atol=1e-12)
    # The end of a segment reaches the next waypoint from inside the segment, too.
    r = ref.at(2.5 - 1e-12)
    np.testing.assert_allclose(r.p_W, p[2], atol=1e-9)
    np.testing.assert_allclose(r.R_WB_ref, R[2], atol=1e-9)


def test_waypoint_velocities_are_honoured() -> None:
    times = [0.0, 1.0, 2.0]
    p = [[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [1.0, 0.0, 1.0]]
    v = [[0.0, 0.0, 0.0], [0.6, 0.1, 0.0], [0.0, 0.0, 0.0]]
    ref = ReferenceTrajectory(times, p, [np.eye(3)] * 3, v_W=v)
    for dt in (-1e-9, 0.0, 1e-9):
        r = ref.at(1.0 + dt)
        np.testing.assert_allclose(r.v_W, v[1], atol=1e-7)
        np.testing.assert_allclose(r.a_W, 0.0, atol=1e-6)
    # With the velocity the path differs from the rest-to-rest one.
    rest = ReferenceTrajectory(times, p, [np.eye(3)] * 3)
    assert np.linalg.norm(ref.at(0.5).p_W - rest.at(0.5).p_W) > 1e-3


def test_p_v_a_continuous_and_jerk_jump_is_60_delta_over_T_cubed() -> None:
    ref = _random_trajectory(5)
    t = ref.times_s
    p = np.array([ref.at(float(x)).p_W for x in t])
    eps = 1e-9
    for k in range(1, len(t) - 1):
        before, after = ref.at(t[k] - eps), ref.at(t[k] + eps)
        for name in ("p_W", "v_W", "a_W", "w_B_ref", "wdot_B_ref", "wrench_C"):
            np.testing.assert_allclose(getattr(before, name), getattr(after, name), atol=1e-6)
        np.testing.assert_allclose(before.R_WB_ref, after.R_WB_ref, atol=1e-8)
        # Rest-to-rest: s⃛(0) = s⃛(1) = 60/T³, so each side carries 60 Δp / T³ of its segment.
        T_prev, T_next = t[k] - t[k - 1], t[k + 1] - t[k]
        j_before = 60.0 * (p[k] - p[k - 1]) / T_prev**3
        j_after = 60.0 * (p[k + 1] - p[k]) / T_next**3
        np.testing.assert_allclose(before.j_W, j_before, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(after.j_W, j_after, rtol=1e-6, atol=1e-6)
        assert np.all(np.isfinite(after.j_W - before.j_W))
    # First segment start: the jerk jumps from the hold's 0 to 60 Δp / T³.
    first = ref.at(t[0] + eps)
    np.testing.assert_allclose(ref.at(t[0] - eps).j_W, 0.0)
    np.testing.assert_allclose(first.j_W, 60.0 * (p[1] - p[0]) / (t[1] - t[0]) ** 3, rtol=1e-6)


def test_orientation_stays_orthonormal_and_on_the_geodesic() -> None:
    R0 = rpy_to_rot(np.array([0.3, -0.2, 0.5]))
    phi = np.array([1.0, -2.0, 0.5])
    phi *= 2.5 / np.linalg.norm(phi)  # a large (143°) turn
    R1 = R0 @ expm_so3(phi)
    ref = ReferenceTrajectory([0.0, 2.0], np.zeros((2, 3)), [R0, R1])
    for t in np.linspace(0.0, 2.0, 41):
        R = ref.at(float(t)).R_WB_ref
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        s = rest_to_rest(t / 2.0, 2.0)[0]
        np.testing.assert_allclose(R, R0 @ expm_so3(s * phi), atol=1e-12)


def test_hold_outside_the_waypoints() -> None:
    ref = _random_trajectory(6)
    t = ref.times_s
    for tq, k in ((t[0] - 5.0, 0), (t[-1] + 3.0, -1)):
        r = ref.at(float(tq))
        w = ref.at(float(t[k]))
        np.testing.assert_allclose(r.p_W, w.p_W)
        np.testing.assert_allclose(r.R_WB_ref, w.R_WB_ref)
        np.testing.assert_allclose(r.wrench_C, w.wrench_C)
        for z in (r.v_W, r.a_W, r.j_W, r.w_B_ref, r.wdot_B_ref, r.wddot_B_ref, r.wrench_dot_C):
            np.testing.assert_array_equal(z, 0.0)
    assert ref.duration_s == pytest.approx(t[-1] - t[0])


def test_results_do_not_alias_between_calls() -> None:
    ref = _random_trajectory(7)
    a = ref.at(1.0)
    saved = {
        f.name: np.copy(getattr(a, f.name))
        for f in dataclasses.fields(a)
        if isinstance(getattr(a, f.name), np.ndarray)
    }
    ref.at(2.0)
    ref.at(100.0)
    for k, v in saved.items():
        np.testing.assert_array_equal(getattr(a, k), v)
    assert isinstance(a, Reference)


def test_contact_flag_follows_normal_force_and_windows() -> None:
    times = [0.0, 1.0, 2.0, 3.0]
    w = np.zeros((4, 6))
    w[1:3, 0] = 10.0
    R = [np.eye(3)] * 4
    ref = ReferenceTrajectory(times, np.zeros((4, 3)), R, w)
    assert not ref.at(0.0).contact
    assert ref.at(0.5).contact and ref.at(1.5).contact and ref.at(2.9).contact
    assert not ref.at(3.0).contact and not ref.at(10.0).contact
    ref_w = ReferenceTrajectory(times, np.zeros((4, 3)), R, contact_windows_s=[(0.2, 0.4)])
    assert ref_w.at(0.3).contact and not ref_w.at(0.5).contact


def test_single_waypoint_is_a_constant_reference() -> None:
    R = rpy_to_rot(np.array([0.1, 0.2, 0.3]))
    ref = ReferenceTrajectory([0.0], [[1.0, 2.0, 3.0]], [R])
    r = ref.at(0.7)
    np.testing.assert_allclose(r.p_W, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(r.R_WB_ref, R)
    assert ref.duration_s == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"times_s": [0.0, 1.0, 1.0]}, "increase strictly"),
        ({"times_s": [0.0, 2.0, 1.0]}, "increase strictly"),
        ({"p_W": np.zeros((3, 2))}, "p_W must have shape"),
        ({"p_W": [[0, 0, 0], [0, math.nan, 0], [0, 0, 0]]}, "p_W must be finite"),
        ({"R_WB": [np.eye(3), 2 * np.eye(3), np.eye(3)]}, "not a rotation"),
        ({"R_WB": [np.eye(3), -np.eye(3), np.eye(3)]}, "not a rotation"),
        ({"R_WB": [np.eye(3), rpy_to_rot(np.array([0, 0, 3.14159])), np.eye(3)]}, "180 deg"),
        ({"wrench_C": np.zeros((3, 3))}, "wrench_C must have shape"),
    ],
)
def test_bad_waypoints_are_rejected(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {
        "times_s": [0.0, 1.0, 2.0],
        "p_W": np.zeros((3, 3)),
        "R_WB": [np.eye(3)] * 3,
        "wrench_C": None,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ReferenceTrajectory(**args)  # type: ignore[arg-type]
