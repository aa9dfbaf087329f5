"""Reference trajectories: quintic interpolation through position, orientation and wrench waypoints.

The thesis (4.2) defines a mission as position, orientation and force waypoints joined by quintic
polynomials. Between waypoints k and k+1 (times t_k < t_{k+1}, duration T, τ = (t − t_k)/T):

* **Position** (W frame). Each axis is the general quintic of docs/facts.md §4 from
  (p_k, v_k, a_k = 0) to (p_{k+1}, v_{k+1}, a_{k+1} = 0); with no waypoint velocities given
  (v = 0) it is the rest-to-rest profile p = p_k + s(τ) Δp.
* **Orientation** (SO(3)). R(t) = R_k exp(s(τ) φ^) with φ = log(R_kᵀ R_{k+1}), the shortest
  rotation (|φ| < π). The axis is constant within a segment, so the desired body rates (in the
  desired body frame) are exactly ω_d = ṡ φ, ω̇_d = s̈ φ, ω̈_d = s⃛ φ.
* **Wrench** (C frame, [f_x, f_y, f_z, M_x, M_y, M_z], N and N m, applied *to* the environment):
  w = w_k + s(τ) Δw on each component.

with the rest-to-rest quintic s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and, in time,

    ṡ = 30 τ²(1 − τ)² / T,   s̈ = 60 τ(1 − τ)(1 − 2τ) / T²,   s⃛ = 60 (1 − 6τ + 6τ²) / T³.

Position, velocity and acceleration are continuous everywhere (so are R, ω, ω̇ and w, ẇ).
The jerk is not: s⃛(0) = s⃛(1) = 60/T³, so at the start of a rest-to-rest segment the reference
jerk jumps from 0 to 60 Δ/T³ and at its end back by the same amount (or to the next segment's
value). A jerk-level controller therefore sees a finite step in its feed-forward there, while
its propeller speeds stay continuous. Before the first and after the last waypoint the reference
holds that waypoint with zero derivatives.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from thex_sitl.model.so3 import Array, hat, log_so3

# Largest rotation allowed between consecutive orientation waypoints: near π the logarithm (and so
# the direction of the interpolated rotation) is ambiguous. Split bigger turns into waypoints.
MAX_SEGMENT_ROTATION_RAD = math.pi - 1e-3


@dataclass(slots=True)
class Reference:
    """Desired motion and contact wrench at one instant.

    A value (see thex_sitl.types: never assign to a field of a reference you were given).
    Rates ``w_B_ref``, ``wdot_B_ref``, ``wddot_B_ref`` are in the *desired* body frame
    (Ṙ_ref = R_ref hat(w_B_ref)). ``contact`` says the task wants the end-effector on the wall.
    """

    t_s: float
    p_W: Array  # m, CoM position
    v_W: Array  # m/s
    a_W: Array  # m/s²
    j_W: Array  # m/s³
    R_WB_ref: Array  # 3x3, desired body -> world
    w_B_ref: Array  # rad/s
    wdot_B_ref: Array  # rad/s²
    wddot_B_ref: Array  # rad/s³
    wrench_C: Array  # (6,) [N; N m], applied to the environment, C frame, about the tip
    wrench_dot_C: Array  # (6,) [N/s; N m/s]
    contact: bool


def rest_to_rest(tau: float, T: float) -> tuple[float, float, float, float]:
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and its first three time derivatives for a segment of length T.

    Inputs: τ ∈ [0, 1] (not clamped), T > 0 in s. Outputs: (s, ṡ [1/s], s̈ [1/s²], s⃛ [1/s³]).
    """
    t2 = tau * tau
    u = 1.0 - tau
    s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    sd = 30.0 * t2 * u * u / T
    sdd = 60.0 * tau * u * (1.0 - 2.0 * tau) / (T * T)
    sddd = 60.0 * (1.0 + tau * (-6.0 + 6.0 * tau)) / (T * T * T)
    return s, sd, sdd, sddd


def quintic_coeffs(p0: Array, v0: Array, a0: Array, pf: Array, vf: Array, af: Array, T: float) -> Array:
    """Coefficients c_0..c_5 (rows) of p(t) = Σ c_i t^i, t ∈ [0, T], matching p, ṗ, p̈ at both ends.

    docs/facts.md §4: c₀ = p₀, c₁ = v₀, c₂ = a₀/2,
    c₃ = [20Δp − (8v_f + 12v₀)T − (3a₀ − a_f)T²] / (2T³),
    c₄ = [−30Δp + (14v_f + 16v₀)T + (3a₀ − 2a_f)T²] / (2T⁴),
    c₅ = [12Δp − 6(v₀ + v_f)T + (a_f − a₀)T²] / (2T⁵).
    (A ``− (a_f − a₀)T²`` in c₅, as our reference notes once had it, is a sign typo the boundary
    test catches.)
    Inputs are arrays of one shape (d,) (any unit u, u/s, u/s²); the output has shape (6, d).
    """
    p0, v0, a0, pf, vf, af = (np.asarray(x, dtype=float) for x in (p0, v0, a0, pf, vf, af))
    dp = pf - p0
    c = np.empty((6, *p0.shape))
    c[0] = p0
    c[1] = v0
    c[2] = 0.5 * a0
    c[3] = (20.0 * dp - (8.0 * vf + 12.0 * v0) * T - (3.0 * a0 - af) * T**2) / (2.0 * T**3)
    c[4] = (-30.0 * dp + (14.0 * vf + 16.0 * v0) * T + (3.0 * a0 - 2.0 * af) * T**2) / (2.0 * T**4)
    c[5] = (12.0 * dp - 6.0 * (v0 + vf) * T + (af - a0) * T**2) / (2.0 * T**5)
    return c


class ReferenceTrajectory:
    """Quintic reference through waypoints; :meth:`at` evaluates it (once per control step).

    Inputs (N ≥ 1 waypoints):
      times_s (N,) strictly increasing, s; p_W (N, 3) m; R_WB (N, 3, 3) rotation matrices;
      wrench_C (N, 6) [N; N m] or None (zero); v_W (N, 3) m/s optional waypoint velocities for
      the position (accelerations at waypoints stay zero; default rest-to-rest);
      contact_windows_s: (t_begin, t_end) intervals in which ``contact`` is True regardless of
      the force reference (otherwise ``contact`` is f_x reference > 0).
    """

    def __init__(
        self,
        times_s: Sequence[float] | Array,
        p_W: Sequence[Sequence[float]] | Array,
        R_WB: Sequence[Array] | Array,
        wrench_C: Sequence[Sequence[float]] | Array | None = None,
        *,
        v_W: Sequence[Sequence[float]] | Array | None = None,
        contact_windows_s: Sequence[tuple[float, float]] = (),
    ) -> None:
        t = np.asarray(times_s, dtype=float).reshape(-1)
        n = t.size
        if n < 1:
            raise ValueError("a reference needs at least one waypoint")
        p = _checked(p_W, (n, 3), "p_W")
        R = _checked(R_WB, (n, 3, 3), "R_WB")
        w = np.zeros((n, 6)) if wrench_C is None else _checked(wrench_C, (n, 6), "wrench_C")
        v = np.zeros((n, 3)) if v_W is None else _checked(v_W, (n, 3), "v_W")
        if not np.all(np.isfinite(t)):
            raise ValueError("times_s must be finite")
        if n > 1 and not np.all(np.diff(t) > 0):
            k = int(np.argmin(np.diff(t) > 0))
            raise ValueError(
                f"waypoint times must increase strictly; times_s[{k}] = {t[k]} is followed by "
                f"times_s[{k + 1}] = {t[k + 1]}"
            )
        for k in range(n):
            err = float(np.max(np.abs(R[k].T @ R[k] - np.eye(3))))
            if err > 1e-6 or np.linalg.det(R[k]) < 0:
                raise ValueError(f"R_WB[{k}] is not a rotation matrix (|RᵀR − I| = {err:.2e})")
        windows: list[tuple[float, float]] = []
        for i, win in enumerate(contact_windows_s):
            a, b = (float(x) for x in win)
            if not (math.isfinite(a) and math.isfinite(b) and a < b):
                raise ValueError(f"contact_windows_s[{i}] must be (begin, end) with begin < end")
            windows.append((a, b))

        self._t = t
        self._times: list[float] = t.tolist()
        self._windows = tuple(windows)
        # Everything .at() returns is linear in u = [1, dt, dt², dt³, dt⁴, dt⁵, sin sθ, 1 − cos sθ]
        # (dt = t − t_k): polynomials for p, v, a, j, ω = ṡφ, ω̇, ω̈, w, ẇ and Rodrigues for
        # R = R_k (I + sin(sθ) K + (1 − cos(sθ)) K²), K = hat(φ/θ). So each segment stores one
        # (8, 42) matrix and one call costs one small product.
        self._T: list[float] = []
        self._theta: list[float] = []
        self._M: list[Array] = []
        zero3 = np.zeros(3)
        for k in range(n - 1):
            T = float(t[k + 1] - t[k])
            phi = log_so3(R[k].T @ R[k + 1])
            th = float(np.linalg.norm(phi))
            if th > MAX_SEGMENT_ROTATION_RAD:
                raise ValueError(
                    f"orientation waypoints {k} and {k + 1} differ by {math.degrees(th):.1f} deg; "
                    "keep each segment below 180 deg (add an intermediate waypoint)"
                )
            K = hat(phi / th) if th > 0 else np.zeros((3, 3))
            sigma = np.array([0.0, 0.0, 0.0, 10.0 / T**3, -15.0 / T**4, 6.0 / T**5])  # s(dt)
            c_p = quintic_coeffs(p[k], v[k], zero3, p[k + 1], v[k + 1], zero3, T)
            c_s = np.outer(sigma, phi)  # s(dt) φ
            c_w = np.outer(sigma, w[k + 1] - w[k])
            c_w[0] += w[k]
            M = np.zeros((8, _NCOL))
            M[:6, _P] = c_p
            M[:6, _V] = _deriv(c_p, 1)
            M[:6, _A] = _deriv(c_p, 2)
            M[:6, _J] = _deriv(c_p, 3)
            M[:6, _W] = _deriv(c_s, 1)
            M[:6, _WD] = _deriv(c_s, 2)
            M[:6, _WDD] = _deriv(c_s, 3)
            M[:6, _F] = c_w
            M[:6, _FD] = _deriv(c_w, 1)
            M[0, _R] = R[k].ravel()
            M[6, _R] = (R[k] @ K).ravel()
            M[7, _R] = (R[k] @ K @ K).ravel()
            self._T.append(T)
            self._theta.append(th)
            self._M.append(M)
        # Stacked copies for the compiled evaluation (_evaluate).
        self._T_arr = np.array(self._T)
        self._theta_arr = np.array(self._theta)
        self._M_arr = np.array(self._M) if self._M else np.zeros((1, 8, _NCOL))
        self._hold_rows: list[Array] = []
        for k in (0, n - 1):
            h = np.zeros(_NCOL)
            h[_P] = p[k]
            h[_F] = w[k]
            h[_R] = R[k].ravel()
            self._hold_rows.append(h)
        self._hold_arr = np.array(self._hold_rows)

    @property
    def times_s(self) -> Array:
        """Waypoint times, s (a copy)."""
        return self._t.copy()

    @property
    def t_start_s(self) -> float:
        return self._times[0]

    @property
    def t_end_s(self) -> float:
        return self._times[-1]

    @property
    def duration_s(self) -> float:
        """Time from the first to the last waypoint, s."""
        return self._times[-1] - self._times[0]

    def _in_window(self, t_s: float) -> bool:
        return any(a <= t_s <= b for a, b in self._windows)

    def at(self, t_s: float) -> Reference:
        """The reference at time t_s (s). Cost: one compiled (8,) @ (8, 42) product.

        The returned arrays are views of one fresh buffer: later calls never alter them.
        """
        t_s = float(t_s)
        y = np.empty(_NCOL)
        _evaluate(t_s, self._t, self._T_arr, self._theta_arr, self._M_arr, self._hold_arr, y)
        f_x = float(y[_F.start])
        return Reference(
            t_s=t_s,
            p_W=y[_P],
            v_W=y[_V],
            a_W=y[_A],
            j_W=y[_J],
            R_WB_ref=y[_R].reshape(3, 3),
            w_B_ref=y[_W],
            wdot_B_ref=y[_WD],
            wddot_B_ref=y[_WDD],
            wrench_C=y[_F],
            wrench_dot_C=y[_FD],
            contact=f_x > 0.0 or (bool(self._windows) and self._in_window(t_s)),
        )


# Column layout of the per-segment matrix (and of the buffer .at() slices into).
_P, _V, _A, _J = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
_W, _WD, _WDD = slice(12, 15), slice(15, 18), slice(18, 21)
_F, _FD = slice(21, 27), slice(27, 33)
_R = slice(33, 42)
_NCOL = 42


@njit(cache=True)
def _evaluate(t: float, times: Array, T: Array, theta: Array, M: Array, hold: Array, y: Array) -> None:
    """y = the reference row at t: the held first/last waypoint outside [t_0, t_N], else
    u(t) M_k on segment k with u = [1, dt, dt², dt³, dt⁴, dt⁵, sin sθ, 1 − cos sθ]."""
    if t <= times[0]:
        y[:] = hold[0]
        return
    if t >= times[-1]:
        y[:] = hold[1]
        return
    k = np.searchsorted(times, t, side="right") - 1
    dt = t - times[k]
    tau = dt / T[k]
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ang = s * theta[k]
    dt2 = dt * dt
    dt3 = dt2 * dt
    u = (1.0, dt, dt2, dt3, dt3 * dt, dt3 * dt2, math.sin(ang), 1.0 - math.cos(ang))
    Mk = M[k]
    for j in range(y.shape[0]):
        acc = 0.0
        for i in range(8):
            acc += u[i] * Mk[i, j]
        y[j] = acc


def _deriv(c: Array, d: int) -> Array:
    """Coefficients (rows, ascending powers) of the d-th derivative of Σ c_i t^i, same shape."""
    out = np.zeros_like(c)
    for i in range(c.shape[0] - d):
        out[i] = c[i + d] * (math.factorial(i + d) / math.factorial(i))
    return out


def _checked(x: object, shape: tuple[int, ...], name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a.copy()
