"""The QP as a value: data, residuals, validation and variable scaling.

Problem (every backend in :mod:`thex_sitl.control.solvers` solves exactly this)::

    minimise    ½ uᵀ H u + cᵀ u
    subject to  A_eq u = b_eq                 (m rows, may be 0)
                lb_u <= u <= ub_u             (box, entries may be ±inf)
                lb_A <= A_in u <= ub_A        (p rows, may be 0; one side may be ±inf)

with H (n x n) symmetric positive definite.

Scaling. The controllers' variables mix accelerations (m/s², rad/s², O(1..10)) with squared
propeller speeds ω² ((rad/s)², O(1e5)) or their rates. In those units the KKT matrix has a
condition number near 1e11, and first-order solvers (OSQP, Clarabel) then report "solved" with
wrong answers. :func:`scale_problem` substitutes u = D ũ, D = diag(d) (d > 0), giving

    H̃ = D H D,   c̃ = D c,   Ã_eq = A_eq D,   Ã_in = A_in D,   l̃b_u = lb_u / d,   ũb_u = ub_u / d,

with b_eq, lb_A, ub_A unchanged. With d = 1 for the acceleration/jerk block and
d = ω²_hover for the ω² (or d(ω²)/dt) block every block is O(1). Solve in ũ, then
u = :func:`unscale` (ũ, d) = d ⊙ ũ. The problem remembers the cumulative ``variable_scale``
so that ``problem.unscale(ũ)`` needs no extra bookkeeping.

Row normalisation (:func:`normalise_rows`) divides each constraint row and its bounds by the
row's largest absolute entry. It changes neither the feasible set nor the solution, only the
units in which the residuals are measured (then: per unit row ∞-norm).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from thex_sitl.model.so3 import Array


def _max_abs(v: Array) -> float:
    """‖v‖_∞ of a short vector, 0 for an empty one (cheaper than np.max(np.abs(v)) at n < 30)."""
    if v.shape[0] == 0:
        return 0.0
    return float(max(-float(v.min()), float(v.max())))


@dataclass(frozen=True)
class QpProblem:
    """min ½ uᵀHu + cᵀu  s.t.  A_eq u = b_eq,  lb_u <= u <= ub_u,  lb_A <= A_in u <= ub_A.

    Shapes: H (n, n), c (n,), A_eq (m, n), b_eq (m,), lb_u/ub_u (n,), A_in (p, n), lb_A/ub_A (p,).
    ``variable_scale`` (n,) is the d of u_physical = d ⊙ u for a problem produced by
    :func:`scale_problem` (None: the problem is in its physical units, d = 1).
    Arrays are not copied: do not mutate them after construction.
    """

    H: Array
    c: Array
    A_eq: Array
    b_eq: Array
    lb_u: Array
    ub_u: Array
    A_in: Array
    lb_A: Array
    ub_A: Array
    variable_scale: Array | None = None

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.c.shape[0])

    @property
    def n_eq(self) -> int:
        """Number of equality rows m."""
        return int(self.b_eq.shape[0])

    @property
    def n_in(self) -> int:
        """Number of general inequality rows p."""
        return int(self.lb_A.shape[0])

    @property
    def shape_key(self) -> tuple[int, int, int]:
        """(n, m, p): backends keep one workspace per key."""
        return (len(self.c), len(self.b_eq), len(self.lb_A))

    @classmethod
    def from_arrays(
        cls,
        H: Array,
        c: Array,
        A_eq: Array | None = None,
        b_eq: Array | None = None,
        lb_u: Array | None = None,
        ub_u: Array | None = None,
        A_in: Array | None = None,
        lb_A: Array | None = None,
        ub_A: Array | None = None,
    ) -> QpProblem:
        """Convenience constructor: missing parts become empty blocks or infinite bounds."""
        H = np.asarray(H, dtype=float)
        c = np.asarray(c, dtype=float)
        n = c.shape[0]
        A_eq_ = np.zeros((0, n)) if A_eq is None else np.asarray(A_eq, dtype=float)
        b_eq_ = np.zeros(A_eq_.shape[0]) if b_eq is None else np.asarray(b_eq, dtype=float)
        lb = np.full(n, -np.inf) if lb_u is None else np.asarray(lb_u, dtype=float)
        ub = np.full(n, np.inf) if ub_u is None else np.asarray(ub_u, dtype=float)
        A_in_ = np.zeros((0, n)) if A_in is None else np.asarray(A_in, dtype=float)
        p = A_in_.shape[0]
        lA = np.full(p, -np.inf) if lb_A is None else np.asarray(lb_A, dtype=float)
        uA = np.full(p, np.inf) if ub_A is None else np.asarray(ub_A, dtype=float)
        return cls(H, c, A_eq_, b_eq_, lb, ub, A_in_, lA, uA)

    # ------------------------------------------------------------------ residuals

    def eq_residual(self, u: Array) -> float:
        """‖A_eq u − b_eq‖_∞ (0 with no equality rows), in this problem's units."""
        if self.b_eq.shape[0] == 0:
            return 0.0
        return _max_abs(self.A_eq @ u - self.b_eq)

    def bound_violation(self, u: Array) -> float:
        """max(0, lb_u − u, u − ub_u) over the box, ∞-norm."""
        if self.lb_u.shape[0] == 0:
            return 0.0
        return max(0.0, float(np.maximum(self.lb_u - u, u - self.ub_u).max()))

    def ineq_violation(self, u: Array) -> float:
        """max(0, lb_A − A_in u, A_in u − ub_A), ∞-norm (0 with no rows)."""
        if self.lb_A.shape[0] == 0:
            return 0.0
        Au = self.A_in @ u
        return max(0.0, float(np.maximum(self.lb_A - Au, Au - self.ub_A).max()))

    def max_violation(self, u: Array) -> float:
        """Largest of the three residuals above."""
        return max(self.eq_residual(u), self.bound_violation(u), self.ineq_violation(u))

    def cost(self, u: Array) -> float:
        """½ uᵀHu + cᵀu."""
        return float(0.5 * u @ (self.H @ u) + self.c @ u)

    def unscale(self, u_tilde: Array) -> Array:
        """Physical variables d ⊙ ũ from a solution of this (possibly scaled) problem."""
        if self.variable_scale is None:
            return np.array(u_tilde, dtype=float)
        return self.variable_scale * u_tilde

    # ------------------------------------------------------------------ validation

    def validate(self) -> None:
        """Raise ValueError naming the first bad field: shape, NaN/inf in data, lb > ub.

        Bounds may be ±inf (not NaN); H must be symmetric (to 1e-9 relative) and
        Cholesky-factorisable (positive definite).
        """
        c = np.asarray(self.c)
        if c.ndim != 1:
            raise ValueError(f"QpProblem.c must be a vector, got shape {c.shape}")
        n = c.shape[0]
        m = np.asarray(self.b_eq).shape[0] if np.asarray(self.b_eq).ndim == 1 else -1
        p = np.asarray(self.lb_A).shape[0] if np.asarray(self.lb_A).ndim == 1 else -1
        expected = {
            "H": (n, n),
            "A_eq": (m, n),
            "b_eq": (m,),
            "lb_u": (n,),
            "ub_u": (n,),
            "A_in": (p, n),
            "lb_A": (p,),
            "ub_A": (p,),
        }
        if m < 0:
            raise ValueError(f"QpProblem.b_eq must be a vector, got shape {np.shape(self.b_eq)}")
        if p < 0:
            raise ValueError(f"QpProblem.lb_A must be a vector, got shape {np.shape(self.lb_A)}")
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"QpProblem.{name} must have shape {shape}, got {got}")
        if self.variable_scale is not None:
            d = np.asarray(self.variable_scale)
            if d.shape != (n,):
                raise ValueError(f"QpProblem.variable_scale must have shape ({n},), got {d.shape}")
            if not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise ValueError("QpProblem.variable_scale must be finite and > 0")
        for name in ("H", "c", "A_eq", "b_eq", "A_in"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"QpProblem.{name} contains NaN or inf")
        for name in ("lb_u", "ub_u", "lb_A", "ub_A"):
            if np.any(np.isnan(getattr(self, name))):
                raise ValueError(f"QpProblem.{name} contains NaN")
        if np.any(self.lb_u == np.inf) or np.any(self.ub_u == -np.inf):
            raise ValueError("QpProblem.lb_u/ub_u: a bound of +inf below or -inf above")
        if np.any(self.lb_A == np.inf) or np.any(self.ub_A == -np.inf):
            raise ValueError("QpProblem.lb_A/ub_A: a bound of +inf below or -inf above")
        bad = np.flatnonzero(self.lb_u > self.ub_u)
        if bad.size:
            raise ValueError(f"QpProblem.lb_u > ub_u at index {bad.tolist()}")
        bad = np.flatnonzero(self.lb_A > self.ub_A)
        if bad.size:
            raise ValueError(f"QpProblem.lb_A > ub_A at row {bad.tolist()}")
        H = np.asarray(self.H)
        asym = float(np.max(np.abs(H - H.T))) if n else 0.0
        if asym > 1e-9 * max(1.0, float(np.max(np.abs(H))) if n else 1.0):
            raise ValueError(f"QpProblem.H is not symmetric (max |H - Hᵀ| = {asym:.3g})")
        try:
            np.linalg.cholesky(H)
        except np.linalg.LinAlgError as exc:
            raise ValueError("QpProblem.H is not positive definite") from exc


# ---------------------------------------------------------------------- scaling helpers


def scale_problem(problem: QpProblem, d: Array) -> QpProblem:
    """The problem in ũ with u = D ũ, D = diag(d), d > 0 (see module docstring).

    H̃ = D H D, c̃ = D c, Ã = A D, box bounds / d; b_eq, lb_A, ub_A unchanged. The result's
    ``variable_scale`` is the cumulative scale (problem.variable_scale ⊙ d), so
    ``result.unscale(ũ)`` returns the physical u even after repeated scaling.
    """
    d = np.asarray(d, dtype=float)
    prev = problem.variable_scale
    return QpProblem(
        H=problem.H * d[:, None] * d[None, :],
        c=problem.c * d,
        A_eq=problem.A_eq * d,
        b_eq=problem.b_eq,
        lb_u=problem.lb_u / d,
        ub_u=problem.ub_u / d,
        A_in=problem.A_in * d,
        lb_A=problem.lb_A,
        ub_A=problem.ub_A,
        variable_scale=d.copy() if prev is None else prev * d,
    )


def unscale(u_tilde: Array, d: Array) -> Array:
    """u = d ⊙ ũ: the physical variables from a solution of ``scale_problem(problem, d)``."""
    return np.asarray(d, dtype=float) * u_tilde


def normalise_rows(problem: QpProblem) -> QpProblem:
    """Divide each A_eq / A_in row (and its b_eq / lb_A / ub_A entries) by its ∞-norm.

    The feasible set and the minimiser are unchanged; residuals are then measured per unit
    row ∞-norm. All-zero rows are left as they are.
    """

    def row_scale(A: Array) -> Array:
        s = np.max(np.abs(A), axis=1) if A.shape[0] else np.zeros(0)
        s[s == 0.0] = 1.0
        return s

    se = row_scale(problem.A_eq)
    si = row_scale(problem.A_in)
    return replace(
        problem,
        A_eq=problem.A_eq / se[:, None],
        b_eq=problem.b_eq / se,
        A_in=problem.A_in / si[:, None],
        lb_A=problem.lb_A / si,
        ub_A=problem.ub_A / si,
    )
