"""QP solver backends behind one small interface.

Every backend solves a :class:`~thex_sitl.control.qp.QpProblem` (pass it *scaled*, see
:func:`~thex_sitl.control.qp.scale_problem`) and returns ``(u, info)``:

- ``u`` is the solution in the problem's own (scaled) variables, or None when the backend has
  nothing usable (infeasible, numerical failure);
- ``info`` is a :class:`~thex_sitl.types.SolveInfo` whose status is a name (``STATUSES``),
  whose ``eq_residual`` = ‖A_eq u − b_eq‖_∞ is computed here on the returned ``u`` (inf when
  ``u`` is None), and whose ``solve_time_us`` is measured with ``time.perf_counter_ns`` around
  the backend's own update + solve call (not the Python packing around it).

A backend never raises on an infeasible or failed problem. A "solved" answer from the backend is
also checked here: if the equality residual exceeds ``feas_tol`` · (1 + ‖b_eq‖_∞) — and, with
``full_check``, if the box or row violation exceeds ``feas_tol`` · (1 + size of the constrained
quantity) — the status is downgraded to "inaccurate" (the solution is still returned).

``full_check`` defaults to on for OSQP (ADMM: feasible only to its tolerance, and known to
report "solved" wrongly on badly scaled data) and off for the active-set backends, whose
"optimal" already means every constraint holds to their primal tolerance; it costs ~3 µs.

Workspaces are kept per problem shape (n, m, p), so switching between free flight
(12 variables) and contact (13..18) keeps each one warm.

Backends do not call :meth:`QpProblem.validate` (it costs more than a DAQP solve): validate
where problems are built, in tests or when debugging. Crossed bounds (lb > ub) are reported as
"infeasible", never raised.

Backends:

- :class:`DaqpSolver` (default): DAQP dual active-set, persistent ``daqp.Model`` updated in
  place (warm-started from the previous active set), ``eps_prox = 0`` because H is PD.
- :class:`OsqpSolver`: OSQP 1.x ADMM, persistent workspace with a fixed dense sparsity pattern
  per shape, warm starting, ``eps_abs`` 1e-8, ``eps_rel`` 0 and polishing.
- :class:`QuadprogSolver`: Goldfarb-Idnani dual method, stateless; the reference.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any, Protocol

import numpy as np
from numba import njit

from thex_sitl.control.qp import QpProblem
from thex_sitl.model.so3 import Array
from thex_sitl.types import SolveInfo

SOLVED = "solved"
STATUSES = (
    SOLVED,
    "inaccurate",  # the backend finished but the solution misses feas_tol (or said so itself)
    "infeasible",
    "unbounded",
    "max_iter",
    "time_limit",
    "nonconvex",
    "numerical_error",
)

_MAX_WORKSPACES = 8  # distinct problem shapes kept warm per backend


class QpSolver(Protocol):
    """What a controller needs from a QP backend."""

    name: str

    def solve(self, problem: QpProblem) -> tuple[Array | None, SolveInfo]:
        """Solve ``problem``; never raises on infeasible or failed problems."""
        ...


def _vmax(v: Array) -> float:
    """max of a non-empty short vector (Python floats beat numpy reductions at n < 30)."""
    return max(v.tolist())


@njit(cache=True)
def _residual_inf(A: Array, u: Array, b: Array) -> float:
    """‖A u − b‖_∞, NaN if u is not finite (compiled: called after every solve)."""
    for x in u:
        if not math.isfinite(x):
            return math.nan
    r = 0.0
    for i in range(A.shape[0]):
        s = 0.0
        for j in range(A.shape[1]):
            s += A[i, j] * u[j]
        r = max(r, abs(s - b[i]))
    return r


@njit(cache=True)
def _copy_if_changed(H: Array, H_loaded: Array) -> bool:
    """H_loaded = H; True if it differed (NaN in H_loaded: always)."""
    same = True
    for i in range(H.shape[0]):
        for j in range(H.shape[1]):
            if H[i, j] != H_loaded[i, j]:
                same = False
                H_loaded[i, j] = H[i, j]
    return not same


@njit(cache=True)
def _daqp_pack(
    lb_u: Array,
    ub_u: Array,
    b_eq: Array,
    lb_A: Array,
    ub_A: Array,
    A_eq: Array,
    A_in: Array,
    bl: Array,
    bu: Array,
    A: Array,
) -> None:
    """DAQP's layout: simple bounds, then the rows [A_eq; A_in] with their bounds."""
    n, m, p = lb_u.shape[0], b_eq.shape[0], lb_A.shape[0]
    for i in range(n):
        bl[i], bu[i] = lb_u[i], ub_u[i]
    for i in range(m):
        bl[n + i] = bu[n + i] = b_eq[i]
    if p:
        for i in range(p):
            bl[n + m + i], bu[n + m + i] = lb_A[i], ub_A[i]
        for i in range(m):
            for j in range(n):
                A[i, j] = A_eq[i, j]
        for i in range(p):
            for j in range(n):
                A[m + i, j] = A_in[i, j]


@njit(cache=True)
def _within_tol_kernel(
    b_eq: Array,
    lb_u: Array,
    ub_u: Array,
    A_in: Array,
    lb_A: Array,
    ub_A: Array,
    u: Array,
    eq: float,
    feas_tol: float,
    full: bool,
) -> bool:
    """Residuals within feas_tol · (1 + size of the constrained quantity)? Always the equality
    residual ``eq``; with ``full`` also the box and the general rows."""
    if b_eq.shape[0]:
        bmax = 0.0
        for x in b_eq:
            bmax = max(bmax, abs(x))
        if eq > feas_tol * (1.0 + bmax):
            return False
    if not full:
        return True
    viol, umax = -math.inf, 0.0
    for i in range(u.shape[0]):
        viol = max(viol, lb_u[i] - u[i], u[i] - ub_u[i])
        umax = max(umax, abs(u[i]))
    if viol > feas_tol * (1.0 + umax):
        return False
    if lb_A.shape[0]:
        viol, amax = -math.inf, 0.0
        for r in range(lb_A.shape[0]):
            s = 0.0
            for j in range(u.shape[0]):
                s += A_in[r, j] * u[j]
            viol = max(viol, lb_A[r] - s, s - ub_A[r])
            amax = max(amax, abs(s))
        if viol > feas_tol * (1.0 + amax):
            return False
    return True


def _finish(
    problem: QpProblem,
    u: Array | None,
    status: str,
    iterations: int,
    t_ns: int,
    feas_tol: float,
    full_check: bool,
) -> tuple[Array | None, SolveInfo]:
    """Common tail: residuals, downgrade of bad "solved" answers, SolveInfo."""
    if u is None:
        return None, SolveInfo(status, iterations, math.inf, t_ns * 1e-3)
    eq = float(_residual_inf(problem.A_eq, u, problem.b_eq))
    if math.isnan(eq):
        return None, SolveInfo(
            "numerical_error" if status == SOLVED else status, iterations, math.inf, t_ns * 1e-3
        )
    if status == SOLVED and not _within_tol_kernel(
        problem.b_eq,
        problem.lb_u,
        problem.ub_u,
        problem.A_in,
        problem.lb_A,
        problem.ub_A,
        u,
        eq,
        feas_tol,
        full_check,
    ):
        status = "inaccurate"
    return u, SolveInfo(status, iterations, eq, t_ns * 1e-3)


def _failed(status: str, t_ns: int = 0) -> tuple[None, SolveInfo]:
    return None, SolveInfo(status, 0, math.inf, t_ns * 1e-3)


# ============================================================================ DAQP

# DAQP exit flags (daqp/include/constants.h) -> status names.
_DAQP_STATUS = {
    1: SOLVED,
    2: "inaccurate",  # soft-optimal: only with soft constraints, which are never set here
    -1: "infeasible",
    -2: "numerical_error",  # cycling
    -3: "unbounded",
    -4: "max_iter",
    -5: "nonconvex",
    -6: "numerical_error",  # overdetermined initial working set
    -7: "time_limit",
    -8: "numerical_error",  # unsupported
}
_DAQP_EQ = 5  # sense flag: equality row (active and immutable)


class _DaqpWorkspace:
    """One ``daqp.Model`` for one problem shape, with its preallocated bound vectors."""

    def __init__(self, n: int, m: int, p: int, settings: dict[str, Any]) -> None:
        import daqp

        self.model = daqp.Model()
        self.model.settings = settings
        self.n, self.m, self.p = n, m, p
        # Simple bounds first (n entries), then the rows of A = [A_eq; A_in].
        self.bu = np.empty(n + m + p)
        self.bl = np.empty(n + m + p)
        self.A = np.empty((m + p, n))
        self.sense = np.zeros(n + m + p, dtype=np.int32)
        self.sense[n : n + m] = _DAQP_EQ
        self.H_loaded = np.full((n, n), np.nan)  # the Hessian DAQP has factorised
        self.ready = False  # setup() done and the last solve left a usable active set

    def load(self, pr: QpProblem) -> None:
        if (
            pr.lb_u.shape[0] != self.n
            or pr.b_eq.shape[0] != self.m
            or pr.lb_A.shape[0] != self.p
            or pr.A_eq.shape != (self.m, self.n)
            or pr.A_in.shape != (self.p, self.n)
        ):
            raise ValueError("problem shapes do not match the workspace")
        _daqp_pack(pr.lb_u, pr.ub_u, pr.b_eq, pr.lb_A, pr.ub_A, pr.A_eq, pr.A_in, self.bl, self.bu, self.A)

    def rows(self, pr: QpProblem) -> Array:
        # Without inequality rows A_eq is passed as is (no copy).
        return self.A if self.p else np.ascontiguousarray(pr.A_eq)


class DaqpSolver:
    """DAQP with a persistent, warm-started workspace per problem shape (the default backend).

    Equalities are rows with sense "equality", the box goes in DAQP's simple bounds, general
    inequalities are two-sided rows. Each call updates the model in place and starts from the
    previous active set; after a failure the next solve (and one immediate retry) starts cold.

    Inputs: ``primal_tol`` (DAQP's primal feasibility tolerance, problem units), ``iter_limit``,
    ``feas_tol``, ``full_check`` (the post-check, see the module docstring).
    """

    name = "daqp"

    def __init__(
        self,
        primal_tol: float = 1e-9,
        iter_limit: int = 1000,
        feas_tol: float = 1e-6,
        full_check: bool = False,
    ) -> None:
        self.settings: dict[str, Any] = {
            "eps_prox": 0.0,  # H is PD: the proximal iterations only cost accuracy
            "primal_tol": primal_tol,
            "iter_limit": iter_limit,
        }
        self.feas_tol = feas_tol
        self.full_check = full_check
        self._ws: OrderedDict[tuple[int, int, int], _DaqpWorkspace] = OrderedDict()
        # id -> (problem, its checked workspace); holding the problem keeps its id unique.
        self._checked: dict[int, tuple[QpProblem, _DaqpWorkspace]] = {}

    def _workspace(self, key: tuple[int, int, int]) -> _DaqpWorkspace:
        ws = self._ws.get(key)
        if ws is None:
            self._checked.clear()  # a workspace may be evicted below
            ws = _DaqpWorkspace(*key, settings=self.settings)
            self._ws[key] = ws
            if len(self._ws) > _MAX_WORKSPACES:
                self._ws.popitem(last=False)
        return ws

    def solve(self, problem: QpProblem) -> tuple[Array | None, SolveInfo]:
        known = self._checked.get(id(problem))
        if known is not None and known[0] is problem:
            # A problem object seen before (a controller re-fills the same arrays every period):
            # its shapes were checked then and cannot have changed (frozen, arrays not resized).
            ws = known[1]
            _daqp_pack(
                problem.lb_u,
                problem.ub_u,
                problem.b_eq,
                problem.lb_A,
                problem.ub_A,
                problem.A_eq,
                problem.A_in,
                ws.bl,
                ws.bu,
                ws.A,
            )
        else:
            ws = self._workspace(problem.shape_key)
            try:
                ws.load(problem)
            except ValueError:
                return _failed("numerical_error")  # shapes inconsistent with shape_key
            if len(self._checked) >= _MAX_WORKSPACES:
                self._checked.clear()
            self._checked[id(problem)] = (problem, ws)
        A = ws.rows(problem)
        H, c = problem.H, problem.c
        t0 = time.perf_counter_ns()
        flag, x, iters = self._run(ws, H, c, A, cold=not ws.ready)
        if flag < 0 and ws.ready:
            # A stale active set (e.g. after a jump in the data) can fail where a cold start
            # succeeds: retry once from scratch before reporting.
            flag, x, iters = self._run(ws, H, c, A, cold=True)
        t_ns = time.perf_counter_ns() - t0
        ws.ready = flag > 0
        status = _DAQP_STATUS.get(flag, "numerical_error")
        u = x if flag > 0 else None  # DAQP returns a fresh array per solve
        return _finish(problem, u, status, iters, t_ns, self.feas_tol, self.full_check)

    @staticmethod
    def _run(ws: _DaqpWorkspace, H: Array, c: Array, A: Array, cold: bool) -> tuple[int, Any, int]:
        try:
            if cold:
                # Full setup: fresh factorisation and the equality-only working set.
                ws.H_loaded[:] = np.nan
                ws.model.setup(H, c, A, ws.bu, ws.bl, ws.sense)
                _copy_if_changed(H, ws.H_loaded)
            elif _copy_if_changed(H, ws.H_loaded):
                # sense omitted: DAQP keeps the previous active set (warm start).
                ws.model.update(H=H, f=c, A=A, bupper=ws.bu, blower=ws.bl)
            else:  # same Hessian (the usual case): skip its refactorisation
                ws.model.update(f=c, A=A, bupper=ws.bu, blower=ws.bl)
            x, _fval, flag, info = ws.model.solve()
        except (ValueError, TypeError, ArithmeticError, RuntimeError):
            return -2, None, 0
        return int(flag), x, int(info["iterations"])


# ============================================================================ OSQP

_OSQP_STATUS = {
    "OSQP_SOLVED": SOLVED,
    "OSQP_SOLVED_INACCURATE": "inaccurate",
    "OSQP_PRIMAL_INFEASIBLE": "infeasible",
    "OSQP_PRIMAL_INFEASIBLE_INACCURATE": "infeasible",
    "OSQP_DUAL_INFEASIBLE": "unbounded",
    "OSQP_DUAL_INFEASIBLE_INACCURATE": "unbounded",
    "OSQP_MAX_ITER_REACHED": "max_iter",
    "OSQP_TIME_LIMIT_REACHED": "time_limit",
    "OSQP_NON_CVX": "nonconvex",
}


class _OsqpWorkspace:
    """OSQP solver for one shape, with a fixed dense pattern so ``update`` always applies.

    Constraint matrix [A_eq; A_in; I] (rows m + p + n): column j stores the m + p dense
    entries then the identity entry, so the CSC data is a (n, m + p + 1) array raveled.
    P is the dense upper triangle of H in CSC order.
    """

    def __init__(self, n: int, m: int, p: int) -> None:
        self.n, self.m, self.p = n, m, p
        k = m + p
        # CSC order of the upper triangle: column j holds rows 0..j.
        rows_l, cols_l = np.tril_indices(n)
        self.P_rows, self.P_cols = cols_l, rows_l  # (row, col) of the upper entries, CSC order
        self.P_indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
        self.A_data = np.empty((n, k + 1))
        self.A_data[:, k] = 1.0
        self.A_indices = np.empty((n, k + 1), dtype=np.int64)
        self.A_indices[:, :k] = np.arange(k)
        self.A_indices[:, k] = k + np.arange(n)
        self.A_indptr = np.arange(n + 1) * (k + 1)
        self.l = np.empty(k + n)
        self.u = np.empty(k + n)
        self.solver: Any = None
        self.inf = 1e30

    def load(self, pr: QpProblem) -> tuple[Array, Array]:
        m, k = self.m, self.m + self.p
        self.A_data[:, :m] = pr.A_eq.T
        self.A_data[:, m:k] = pr.A_in.T
        l, u = self.l, self.u
        l[:m] = pr.b_eq
        u[:m] = pr.b_eq
        l[m:k] = pr.lb_A
        u[m:k] = pr.ub_A
        l[k:] = pr.lb_u
        u[k:] = pr.ub_u
        np.clip(l, -self.inf, self.inf, out=l)
        np.clip(u, -self.inf, self.inf, out=u)
        return pr.H[self.P_rows, self.P_cols], self.A_data.ravel()


class OsqpSolver:
    """OSQP 1.x with a persistent workspace per shape: ``setup`` once, then ``update``.

    Settings (all overridable through ``**settings``): eps_abs 1e-8, eps_rel 0, polishing with
    polish_refine_iter 10, warm_starting, max_iter 20000, verbose off. Statuses are mapped by
    the name of OSQP's ``SolverStatus`` enum (the integer codes changed between 0.6 and 1.x).
    """

    name = "osqp"

    def __init__(self, feas_tol: float = 1e-6, full_check: bool = True, **settings: Any) -> None:
        import osqp

        self._osqp = osqp
        self.settings: dict[str, Any] = {
            "eps_abs": 1e-8,
            "eps_rel": 0.0,
            "polishing": True,
            "polish_refine_iter": 10,
            "warm_starting": True,
            "max_iter": 20000,
            "verbose": False,
        }
        self.settings.update(settings)
        self.feas_tol = feas_tol
        self.full_check = full_check
        self._status_names = {int(s.value): s.name for s in osqp.SolverStatus}
        self._ws: OrderedDict[tuple[int, int, int], _OsqpWorkspace] = OrderedDict()

    def solve(self, problem: QpProblem) -> tuple[Array | None, SolveInfo]:
        from scipy import sparse

        key = problem.shape_key
        ws = self._ws.get(key)
        if ws is None:
            ws = _OsqpWorkspace(*key)
            ws.inf = float(self._osqp.constant("OSQP_INFTY"))
            self._ws[key] = ws
            if len(self._ws) > _MAX_WORKSPACES:
                self._ws.popitem(last=False)
        try:
            Px, Ax = ws.load(problem)
        except ValueError:
            return _failed("numerical_error")
        # OSQP rejects l > u at setup/update: that is a (trivially) infeasible problem.
        if _vmax(ws.l - ws.u) > 0.0:
            return _failed("infeasible")
        n = ws.n
        t0 = time.perf_counter_ns()
        try:
            if ws.solver is None:
                P = sparse.csc_matrix((Px, ws.P_rows.astype(np.int64), ws.P_indptr), shape=(n, n))
                A = sparse.csc_matrix(
                    (Ax.copy(), ws.A_indices.ravel(), ws.A_indptr), shape=(ws.l.shape[0], n)
                )
                solver = self._osqp.OSQP()
                solver.setup(P, problem.c, A, ws.l, ws.u, **self.settings)
                ws.solver = solver
            else:
                ws.solver.update(q=problem.c, l=ws.l, u=ws.u, Px=Px, Ax=Ax)
            res = ws.solver.solve(raise_error=False)
        except (ValueError, TypeError, ArithmeticError, RuntimeError, self._osqp.OSQPException):
            ws.solver = None  # rebuild on the next call
            return _failed("numerical_error", time.perf_counter_ns() - t0)
        t_ns = time.perf_counter_ns() - t0
        name = self._status_names.get(int(res.info.status_val), "")
        status = _OSQP_STATUS.get(name, "numerical_error")
        usable = status in (SOLVED, "inaccurate", "max_iter", "time_limit")
        u = np.array(res.x) if usable and res.x is not None else None
        return _finish(problem, u, status, int(res.info.iter), t_ns, self.feas_tol, self.full_check)


# ============================================================================ quadprog


class QuadprogSolver:
    """quadprog (Goldfarb-Idnani), stateless reference backend.

    quadprog solves min ½xᵀGx − aᵀx s.t. Cᵀx >= b with the first ``meq`` columns equalities, so
    a = −c and C = [A_eqᵀ, (fixed rows), A_inᵀ, −A_inᵀ, I, −I] keeping only finite bounds.
    Rows or variables with equal lower and upper bounds become equalities (two opposite
    inequalities would make the active set degenerate).
    """

    name = "quadprog"

    def __init__(self, feas_tol: float = 1e-6, full_check: bool = False) -> None:
        import quadprog

        self._solve_qp = quadprog.solve_qp
        self.feas_tol = feas_tol
        self.full_check = full_check

    def solve(self, problem: QpProblem) -> tuple[Array | None, SolveInfo]:
        pr = problem
        n = pr.n
        lb, ub, lA, uA = pr.lb_u, pr.ub_u, pr.lb_A, pr.ub_A
        if (pr.n_in and _vmax(lA - uA) > 0.0) or _vmax(lb - ub) > 0.0:
            return _failed("infeasible")
        eye = np.eye(n)
        fix_u = lb == ub
        fix_A = lA == uA
        lo_u = np.isfinite(lb) & ~fix_u
        hi_u = np.isfinite(ub) & ~fix_u
        lo_A = np.isfinite(lA) & ~fix_A
        hi_A = np.isfinite(uA) & ~fix_A
        C = np.vstack(
            [
                pr.A_eq,
                pr.A_in[fix_A],
                eye[fix_u],
                pr.A_in[lo_A],
                -pr.A_in[hi_A],
                eye[lo_u],
                -eye[hi_u],
            ]
        ).T
        b = np.concatenate([pr.b_eq, lA[fix_A], lb[fix_u], lA[lo_A], -uA[hi_A], lb[lo_u], -ub[hi_u]])
        meq = pr.n_eq + int(fix_A.sum()) + int(fix_u.sum())
        t0 = time.perf_counter_ns()
        try:
            x, _f, _xu, iters, _lam, _act = self._solve_qp(pr.H, -pr.c, C, b, meq)
        except ValueError as exc:
            t_ns = time.perf_counter_ns() - t0
            msg = str(exc)
            status = "infeasible" if "inconsistent" in msg else "numerical_error"
            return _failed(status, t_ns)
        t_ns = time.perf_counter_ns() - t0
        return _finish(pr, np.asarray(x), SOLVED, int(iters[0]), t_ns, self.feas_tol, self.full_check)


# ============================================================================ factory

_BACKENDS: dict[str, type] = {
    "daqp": DaqpSolver,
    "osqp": OsqpSolver,
    "quadprog": QuadprogSolver,
}
SOLVER_NAMES = tuple(_BACKENDS)
DEFAULT_SOLVER = "daqp"


def make_solver(name: str = DEFAULT_SOLVER) -> QpSolver:
    """A fresh backend by name: "daqp" (default, fastest accurate), "osqp" or "quadprog"."""
    cls = _BACKENDS.get(name)
    if cls is None:
        raise ValueError(f"unknown QP solver {name!r}; choose one of: {', '.join(SOLVER_NAMES)}")
    solver: QpSolver = cls()
    return solver
