"""QP value, scaling and the three solver backends on problems shaped like the controllers'.

Free flight (n = 12): u = [a (6); ω² (6)], A_eq = [M, −G_v], b_eq = w_g + w_c, box on ω².
Contact (n = 12 + k, k = 1..6): u = [a; ω²; ξ̇ (k)], A_eq = [M, −G_v, −J_conᵀΦ], plus a few
general two-sided rows. Problems are built in physical units with the real vehicle model, then
scaled with d = ω²_hover on the rotor block, as the controllers do.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from thex_sitl.control.qp import QpProblem, normalise_rows, scale_problem, unscale
from thex_sitl.control.solvers import (
    SOLVER_NAMES,
    DaqpSolver,
    OsqpSolver,
    QuadprogSolver,
    make_solver,
)
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import hat, quat_to_rot
from thex_sitl.model.wrench import G_v, coriolis_wrench, gravity_wrench, hover_omega2, wrench_map

P = default_vehicle()
G = wrench_map(P)
W2_HOVER = float(hover_omega2(P)[0])  # (rad/s)², ≈ 1.39e5
W2_MIN = P.omega_min_rad_s**2
W2_MAX = P.omega_max_rad_s**2
ALL = ("daqp", "osqp", "quadprog")


def _rotation(t: float) -> np.ndarray:
    """A slowly varying attitude (roll/pitch/yaw of a few degrees)."""
    ax = np.array([0.06 * math.sin(t), 0.05 * math.cos(0.7 * t), 0.1 * math.sin(0.3 * t) + 0.05])
    th = float(np.linalg.norm(ax))
    q = np.concatenate([[math.cos(th / 2)], math.sin(th / 2) * ax / th])
    return quat_to_rot(q)


def _scale_vector(n: int) -> np.ndarray:
    d = np.ones(n)
    d[6:12] = W2_HOVER
    return d


def controller_problem(
    rng: np.random.Generator,
    k: int = 0,
    a_star: np.ndarray | None = None,
    t: float = 0.0,
    n_in: int = 0,
) -> QpProblem:
    """Physical-units problem of the acceleration-level controller (k contact variables)."""
    n = 12 + k
    R = _rotation(t)
    w_B = np.array([0.2 * math.sin(t), -0.1, 0.3 * math.cos(t)])
    # J_con = [[I, −R p̃_ee], [0, R]] (end-effector twist), Φ lower triangular, positive diagonal.
    J = np.zeros((6, 6))
    J[:3, :3] = np.eye(3)
    J[:3, 3:] = -R @ hat(P.p_ee_B_m)
    J[3:, 3:] = R
    Phi = np.tril(0.3 * rng.standard_normal((6, 6)), -1) + np.diag(1.0 + rng.random(6))
    A_eq = np.hstack([P.M, -G_v(G, R), -(J.T @ Phi)[:, :k]])
    b_eq = gravity_wrench(P.mass_kg) + coriolis_wrench(P.inertia_kg_m2, w_B)
    if a_star is None:
        a_star = 2.0 * rng.standard_normal(6)
    w2_prev = W2_HOVER * (1.0 + 0.1 * rng.standard_normal(6))
    W_a = np.diag([10.0, 10.0, 10.0, 5.0, 5.0, 5.0])
    lam = 1e-2 / W2_HOVER**2  # O(1e-2) once scaled
    H = np.zeros((n, n))
    H[:6, :6] = W_a
    H[6:12, 6:12] = lam * np.eye(6)
    H[12:, 12:] = 0.1 * np.eye(k)
    c = np.zeros(n)
    c[:6] = -W_a @ a_star
    c[6:12] = -lam * w2_prev
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    lb[6:12], ub[6:12] = W2_MIN, W2_MAX
    lb[12:], ub[12:] = -10.0, 10.0  # |ξ̇| <= 10
    prob = QpProblem.from_arrays(H, c, A_eq, b_eq, lb, ub)
    if n_in:
        prob = _add_active_rows(prob, rng, n_in)
    return prob


def _add_active_rows(prob: QpProblem, rng: np.random.Generator, n_in: int) -> QpProblem:
    """Append n_in general rows; the first two cut off the current optimum (so they bind)."""
    u0, info = QuadprogSolver().solve(prob)
    assert info.ok and u0 is not None
    n = prob.n
    A_in = rng.standard_normal((n_in, n))
    A_in[:, 6:12] /= W2_HOVER  # rows in physical units: O(1) per unit of ω²/ω²_hover
    Au = A_in @ u0
    lb = Au - 1.0 - rng.random(n_in)
    ub = Au + 1.0 + rng.random(n_in)
    ub[0] = Au[0] - 0.5  # binding from above
    lb[1] = Au[1] + 0.3  # binding from below
    lb[0] = -np.inf  # one-sided rows
    if n_in > 2:
        ub[2] = np.inf
    return dataclasses.replace(prob, A_in=A_in, lb_A=lb, ub_A=ub)


def scaled(prob: QpProblem) -> QpProblem:
    return scale_problem(prob, _scale_vector(prob.n))


def assert_close_blockwise(u: np.ndarray, ref: np.ndarray, rtol: float = 1e-6) -> None:
    """Physical solutions agree per block (a, ω², ξ̇), relative to each block's size."""
    for sl in (slice(0, 6), slice(6, 12), slice(12, None)):
        if ref[sl].size == 0:
            continue
        scale = max(1.0, float(np.max(np.abs(ref[sl]))))
        err = float(np.max(np.abs(u[sl] - ref[sl])))
        assert err <= rtol * scale, f"block {sl}: |Δ| = {err:.3g} > {rtol * scale:.3g}"


def solve_all(prob: QpProblem, solvers: dict | None = None) -> dict[str, np.ndarray]:
    solvers = solvers or {name: make_solver(name) for name in ALL}
    out = {}
    for name, s in solvers.items():
        u, info = s.solve(prob)
        assert info.status == "solved", (name, info)
        assert u is not None and u.shape == (prob.n,)
        # the same residual, up to the summation order of A_eq u (a few ulps of its terms)
        assert info.eq_residual == pytest.approx(prob.eq_residual(u), abs=1e-13)
        assert info.eq_residual < 1e-6, (name, info)
        assert prob.bound_violation(u) < 1e-7, name
        assert prob.ineq_violation(u) < 1e-7, name
        assert info.solve_time_us > 0.0 and info.iterations >= 0
        out[name] = prob.unscale(u)
    return out


# ------------------------------------------------------------------ the problem value


def test_validate_accepts_controller_problem_and_names_bad_fields() -> None:
    prob = scaled(controller_problem(np.random.default_rng(0), k=3, n_in=3))
    prob.validate()
    cases = {
        "A_eq": dataclasses.replace(prob, A_eq=prob.A_eq[:, :-1]),
        "lb_u": dataclasses.replace(prob, lb_u=prob.lb_u[:-1]),
        "H": dataclasses.replace(prob, H=np.where(np.eye(prob.n) > 0, np.nan, prob.H)),
        "b_eq": dataclasses.replace(prob, b_eq=np.full(prob.n_eq, np.inf)),
        "ub_A": dataclasses.replace(prob, ub_A=prob.ub_A[:1]),
    }
    for field, bad in cases.items():
        with pytest.raises(ValueError, match=field):
            bad.validate()
    lb = prob.lb_u.copy()
    lb[7] = prob.ub_u[7] + 1.0
    with pytest.raises(ValueError, match=r"lb_u > ub_u at index \[7\]"):
        dataclasses.replace(prob, lb_u=lb).validate()
    lA = prob.lb_A.copy()
    lA[1] = prob.ub_A[1] + 1.0
    with pytest.raises(ValueError, match=r"lb_A > ub_A at row \[1\]"):
        dataclasses.replace(prob, lb_A=lA).validate()
    H = prob.H.copy()
    H[0, 0] = -1.0
    with pytest.raises(ValueError, match="positive definite"):
        dataclasses.replace(prob, H=H).validate()


def test_scaling_preserves_cost_residuals_and_round_trips() -> None:
    rng = np.random.default_rng(1)
    raw = controller_problem(rng, k=4, n_in=3)
    d = _scale_vector(raw.n)
    sp = scale_problem(raw, d)
    for _ in range(5):
        ut = rng.standard_normal(raw.n)
        u = unscale(ut, d)
        assert sp.cost(ut) == pytest.approx(raw.cost(u), rel=1e-12, abs=1e-9)
        assert np.allclose(sp.A_eq @ ut - sp.b_eq, raw.A_eq @ u - raw.b_eq, rtol=1e-12)
        assert np.allclose(sp.A_in @ ut, raw.A_in @ u, rtol=1e-12)
        assert sp.bound_violation(ut) == pytest.approx(
            float(np.max(np.maximum(raw.lb_u - u, u - raw.ub_u) / d).clip(0.0)), rel=1e-12
        )
    # Every block is O(1) after scaling; the raw H spans 1e12.
    assert np.max(sp.H) / np.min(np.diag(sp.H)) < 1e4
    assert np.max(np.diag(raw.H)) / np.min(np.diag(raw.H)) > 1e10
    assert 1e-2 < np.max(np.abs(sp.A_eq[:, 6:12])) < 10.0
    # Repeated scaling composes; unscale recovers the physical variables.
    sp2 = scale_problem(sp, np.full(raw.n, 2.0))
    assert sp2.variable_scale is not None
    assert np.allclose(sp2.variable_scale, 2.0 * d)
    ut = rng.standard_normal(raw.n)
    assert np.allclose(sp2.unscale(ut), 2.0 * d * ut)
    # The scaled problem's solution is the raw one (quadprog copes with the raw problem).
    u_raw, info_raw = QuadprogSolver().solve(raw)
    u_s, info_s = QuadprogSolver().solve(sp)
    assert info_raw.ok and info_s.ok and u_raw is not None and u_s is not None
    assert_close_blockwise(sp.unscale(u_s), u_raw, rtol=1e-8)


def test_normalise_rows_keeps_the_solution() -> None:
    prob = scaled(controller_problem(np.random.default_rng(2), k=6, n_in=4))
    nr = normalise_rows(prob)
    assert np.allclose(np.max(np.abs(nr.A_eq), axis=1), 1.0)
    assert np.allclose(np.max(np.abs(nr.A_in), axis=1), 1.0)
    u1, _ = QuadprogSolver().solve(prob)
    u2, i2 = DaqpSolver().solve(nr)
    assert i2.ok and u1 is not None and u2 is not None
    assert np.max(np.abs(u1 - u2)) < 1e-9


# ------------------------------------------------------------------ backends agree


@pytest.mark.parametrize("name", ALL)
def test_equality_only_matches_closed_form_kkt(name: str) -> None:
    """Without inequalities the minimiser solves [[H, Aᵀ], [A, 0]] [u; λ] = [−c; b]."""
    prob = scaled(controller_problem(np.random.default_rng(3), k=2))
    prob = dataclasses.replace(prob, lb_u=np.full(prob.n, -np.inf), ub_u=np.full(prob.n, np.inf))
    n, m = prob.n, prob.n_eq
    K = np.block([[prob.H, prob.A_eq.T], [prob.A_eq, np.zeros((m, m))]])
    u_kkt = np.linalg.solve(K, np.concatenate([-prob.c, prob.b_eq]))[:n]
    u, info = make_solver(name).solve(prob)
    assert info.ok and u is not None
    assert np.max(np.abs(u - u_kkt)) < 1e-8 * (1.0 + np.max(np.abs(u_kkt)))
    assert info.eq_residual < 1e-10


def test_free_flight_bounds_inactive_all_agree() -> None:
    solvers = {name: make_solver(name) for name in ALL}
    for seed in range(5):
        rng = np.random.default_rng(10 + seed)
        raw = controller_problem(rng, a_star=0.5 * rng.standard_normal(6))
        prob = scaled(raw)
        out = solve_all(prob, solvers)
        ref = out["quadprog"]
        # Inactive: every ω² strictly inside its box, so this is the equality-only optimum.
        assert np.all(ref[6:12] > W2_MIN * 1.01) and np.all(ref[6:12] < W2_MAX * 0.99)
        for name in ("daqp", "osqp"):
            assert_close_blockwise(out[name], ref)


def test_free_flight_bounds_active_all_agree() -> None:
    """A climb and a yaw demand beyond the rotors' reach: some ω² sit on a bound."""
    solvers = {name: make_solver(name) for name in ALL}
    for a_star in ([0.0, 0.0, 30.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 60.0]):
        prob = scaled(controller_problem(np.random.default_rng(4), a_star=np.array(a_star)))
        out = solve_all(prob, solvers)
        ref = out["quadprog"]
        on_bound = np.isclose(ref[6:12], W2_MIN, rtol=1e-9) | np.isclose(ref[6:12], W2_MAX, rtol=1e-9)
        assert on_bound.any(), ref[6:12]
        # The demanded acceleration is not met: the box binds.
        assert np.max(np.abs(ref[:6] - np.array(a_star))) > 1.0
        for name in ("daqp", "osqp"):
            assert_close_blockwise(out[name], ref)


@pytest.mark.parametrize("k", [1, 3, 6])
def test_contact_with_general_rows_all_agree(k: int) -> None:
    solvers = {name: make_solver(name) for name in ALL}
    for seed in range(3):
        rng = np.random.default_rng(100 * k + seed)
        prob = scaled(controller_problem(rng, k=k, n_in=3))
        out = solve_all(prob, solvers)
        ref = out["quadprog"]
        # The rows were built to cut off the row-free optimum: at least one binds.
        Au = prob.A_in @ (ref / prob.variable_scale)
        gap = np.minimum(np.abs(Au - prob.lb_A), np.abs(Au - prob.ub_A))
        assert np.min(gap) < 1e-8, gap
        for name in ("daqp", "osqp"):
            assert_close_blockwise(out[name], ref)


def test_fixed_variables_and_equality_rows_given_as_bounds() -> None:
    """lb == ub on a variable or a row is an equality in disguise: every backend handles it."""
    prob = scaled(controller_problem(np.random.default_rng(5), k=2, n_in=3))
    lb, ub = prob.lb_u.copy(), prob.ub_u.copy()
    lb[13] = ub[13] = 0.25  # ξ̇_2 fixed
    lA, uA = prob.lb_A.copy(), prob.ub_A.copy()
    lA[2] = uA[2] = 0.1  # row 2 as an equality
    prob = dataclasses.replace(prob, lb_u=lb, ub_u=ub, lb_A=lA, ub_A=uA)
    out = solve_all(prob)
    assert out["quadprog"][13] == pytest.approx(0.25, abs=1e-12)
    for name in ("daqp", "osqp"):
        assert_close_blockwise(out[name], out["quadprog"])


@pytest.mark.parametrize("name", ALL)
def test_solve_does_not_modify_the_problem(name: str) -> None:
    prob = scaled(controller_problem(np.random.default_rng(6), k=3, n_in=3))
    copies = {f.name: np.copy(getattr(prob, f.name)) for f in dataclasses.fields(prob)}
    make_solver(name).solve(prob)
    for field, before in copies.items():
        assert np.array_equal(getattr(prob, field), before), field


# ------------------------------------------------------------------ failures


def _infeasible_problems() -> dict[str, QpProblem]:
    base = scaled(controller_problem(np.random.default_rng(7)))
    # Motors capped at 10 % of hover thrust while |a| <= 0.1: gravity cannot be balanced.
    lb, ub = base.lb_u.copy(), base.ub_u.copy()
    lb[:6], ub[:6] = -0.1, 0.1
    ub[6:12] = 0.1
    weak = dataclasses.replace(base, lb_u=lb, ub_u=ub)
    # The same equality row twice with different right-hand sides.
    twice = dataclasses.replace(
        base,
        A_eq=np.vstack([base.A_eq, base.A_eq[2]]),
        b_eq=np.concatenate([base.b_eq, [base.b_eq[2] + 1.0]]),
    )
    # Two general rows that exclude each other: r·u >= 1 and r·u <= −1.
    r = base.A_eq[2:3]
    rows = dataclasses.replace(
        base,
        A_in=np.vstack([r, r]),
        lb_A=np.array([1.0, -np.inf]),
        ub_A=np.array([np.inf, -1.0]),
    )
    # Contradictory box (lb > ub): validate() rejects it, a solver must not raise on it.
    lb2 = base.lb_u.copy()
    lb2[8] = base.ub_u[8] + 1.0
    crossed = dataclasses.replace(base, lb_u=lb2)
    return {"weak_motors": weak, "dependent_eq": twice, "exclusive_rows": rows, "crossed": crossed}


@pytest.mark.parametrize("name", ALL)
def test_infeasible_problems_report_failure_without_raising(name: str) -> None:
    solver = make_solver(name)
    good = scaled(controller_problem(np.random.default_rng(8)))
    u_good, info = solver.solve(good)
    assert info.ok and u_good is not None
    for label, bad in _infeasible_problems().items():
        u, info = solver.solve(bad)
        assert info.status != "solved", (label, info)
        assert not info.ok
        if u is None:
            assert math.isinf(info.eq_residual)
        # The same solver instance recovers on the next feasible problem.
        u2, info2 = solver.solve(good)
        assert info2.ok, (label, info2)
        assert u2 is not None and np.max(np.abs(u2 - u_good)) < 1e-7


def test_a_loose_solve_is_not_reported_as_solved() -> None:
    """The post-check downgrades a backend's "solved" that misses feas_tol."""
    prob = scaled(controller_problem(np.random.default_rng(9), k=2, n_in=2))
    loose = OsqpSolver(feas_tol=1e-13, eps_abs=1e-3, polishing=False, warm_starting=False)
    u, info = loose.solve(prob)
    assert u is not None
    assert prob.max_violation(u) > 1e-13 * (1.0 + np.max(np.abs(u)))
    assert info.status == "inaccurate"
    u, info = DaqpSolver(feas_tol=1e-6).solve(prob)
    assert info.status == "solved"


# ------------------------------------------------------------------ warm starts


def test_warm_started_sequences_stay_correct_across_shape_changes() -> None:
    """200 steps of a slowly varying problem, switching free flight <-> contact mid-way."""
    solvers = {name: make_solver(name) for name in ALL}
    rng_seed = 11
    for step in range(200):
        t = 1e-3 * step
        k = 0 if (step // 50) % 2 == 0 else 6  # 12 variables, then 18, then 12, then 18
        rng = np.random.default_rng(rng_seed)  # same random data, slowly varying attitude
        a_star = np.array([0.5 * math.sin(5 * t), 0.0, 2.0 + 25.0 * t, 0.0, 0.3, 40.0 * t])
        prob = scaled(controller_problem(rng, k=k, a_star=a_star, t=t, n_in=2 if k else 0))
        out = solve_all(prob, solvers)
        for name in ("daqp", "osqp"):
            assert_close_blockwise(out[name], out["quadprog"])


def test_daqp_warm_start_needs_fewer_iterations_than_cold() -> None:
    warm = DaqpSolver()
    warm_iters, cold_iters = [], []
    for step in range(60):
        rng = np.random.default_rng(12)
        a_star = np.array([0.0, 0.0, 25.0, 0.0, 0.0, 30.0 + 0.1 * step])  # several bounds active
        prob = scaled(controller_problem(rng, k=4, a_star=a_star, t=1e-3 * step, n_in=3))
        u_w, i_w = warm.solve(prob)
        u_c, i_c = DaqpSolver().solve(prob)
        assert i_w.ok and i_c.ok and u_w is not None and u_c is not None
        assert np.max(np.abs(u_w - u_c)) < 1e-9
        if step:
            warm_iters.append(i_w.iterations)
            cold_iters.append(i_c.iterations)
    assert np.mean(warm_iters) < 0.5 * np.mean(cold_iters)


# ------------------------------------------------------------------ factory


def test_make_solver_names_and_errors() -> None:
    assert set(SOLVER_NAMES) == set(ALL)
    for name in ALL:
        s = make_solver(name)
        assert s.name == name
    assert make_solver().name == "daqp"
    with pytest.raises(ValueError, match="daqp, osqp, quadprog") as exc:
        make_solver("gurobi")
    assert "gurobi" in str(exc.value)
