"""Compiled (numba) per-period numerics of the two QP controllers.

:mod:`thex_sitl.control.controllers` owns configuration, memory, solver calls and fallbacks;
these kernels (with the two levels' QP fills, :mod:`thex_sitl.control.qp_build`, built on them)
turn one measurement and one reference into the QP data, in place, without temporary arrays (a
control period has a budget of tens of µs; a numpy call on a 3-vector costs about 1 µs, a
compiled statement nanoseconds). The equations are those documented in the
controllers' docstrings and in thesis 3.2/3.3 (with the corrections of the README):

- acceleration level, variables [a (6); ω²/s₂ (6); w_con/s_f (n_c)], eq. 11/14, bounds 12,
- jerk level, variables [j (6); d(ω²)/dt / s₂ (6); ξ̇ (n_c)], eqs. 29/37, bounds 33-34.

Feedback laws: desired acceleration a* (eq. 15) and jerk j* (eq. 42, its missing '+' signs
restored), replaced along the wall normal by the contact-consistent value (eqs. 26, 43,
generalised to any wall and lever arm). Errors point from the measurement towards the
reference; rotational references enter in the current body frame through R_e = Rᵀ R_ref
(ω_ref^B = R_e ω_d, likewise ω̇, ω̈; the transport terms of R_e vanish when tracking is exact),
and the attitude error is skew_part(R_e) = vmap(R_ref, R).

Everything the controller knows about the vehicle and its configuration is packed once into a
record of :data:`MODEL_DTYPE` (fields named like the quantities they hold), so a kernel call
passes one argument for it. Frames: W world z-up, B body FLU, C contact (x into the wall);
R = R_WB; w_con is applied by the end-effector to the environment.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import GRAVITY_M_S2

#: A one-element array of MODEL_DTYPE (what the controller packs once).
ModelRecord = np.ndarray[Any, np.dtype[np.void]]

GRAVITY_Z = -GRAVITY_M_S2  # m/s², g_W = (0, 0, GRAVITY_Z)

# Options as small integers (the names are those of ControllerConfig).
HOLONOMIC = {"a_con": 0, "equality": 1, "inequality": 2, "task": 3, "none": 4}
OMEGA2_SOURCE = {"command": 0, "measured": 1}
WDOT_SOURCE = {"model": 0, "measured": 1, "differentiated": 2}
CONTACT_ENTRY = {"detect": 0, "window": 1}

_f8 = np.float64
MODEL_DTYPE = np.dtype(
    [
        # vehicle (controller's belief)
        ("G", _f8, (6, 6)),  # wrench map [f_B; τ_B] = G ω²
        ("inertia", _f8, (3, 3)),  # kg m²
        ("inertia_inv", _f8, (3, 3)),
        ("p_ee", _f8, 3),  # end-effector tip in B, m
        ("ft_to_tip", _f8, (6, 6)),  # FT sample -> [force; moment about the tip], body axes
        ("mass", _f8),  # kg
        # wall and contact model
        ("has_wall", np.bool_),
        ("R_WC", _f8, (3, 3)),
        ("R_CW", _f8, (3, 3)),
        ("wall_point", _f8, 3),  # m
        ("wall_compliance", _f8),  # 1/k̂, m/N: normal target d_ref = f_ref/k̂ (0: thesis' surface)
        ("contact_on_N", _f8),  # hysteresis of the constrained formulation, N
        ("contact_off_N", _f8),
        ("contact_entry", np.int64),  # CONTACT_ENTRY: 0 measured force above contact_on_N, 1 window
        ("cp", _f8, 7),  # thex_sitl.model.contact.packed_contact
        ("fric", np.bool_),
        ("tors", np.bool_),
        ("cz", np.bool_),
        ("cy", np.bool_),
        ("n_c", np.int64),
        ("sel", np.int64, 6),  # selected components (first n_c entries)
        ("f_min", _f8),  # N
        # limits and scaling
        ("omega2_min", _f8),  # (rad/s)²
        ("omega2_max", _f8),
        ("rate_lo", _f8, 6),  # hardware d(ω²)/dt limits, (rad/s)²/s
        ("rate_hi", _f8, 6),
        ("s2", _f8),  # ω² scale of the QP variables
        ("sf", _f8),  # force scale (acceleration level)
        ("dt", _f8),  # control period, s
        # feedback gains (per axis; the level's own set) and weights
        ("kp", _f8, 3),
        ("kv", _f8, 3),
        ("ka", _f8, 3),  # jerk level only
        ("kR", _f8, 3),
        ("kw", _f8, 3),
        ("kwdot", _f8, 3),  # jerk level only
        ("w_motion", _f8, 6),
        ("w_wrench", _f8),
        ("w_reg", _f8),
        ("k_contact", _f8),
        ("force_margin", _f8),  # jerk level: floor of the normal-force reference above f_min, N
        ("eps_f", _f8),  # γ⁻¹ clamp, N
        ("holonomic", np.int64),
        ("holonomic_delta", _f8),
        ("w_constraint", _f8),
        ("omega2_source", np.int64),
        ("wdot_source", np.int64),
        ("wdot_alpha", _f8),  # first-order filter gain of the differentiated ω̇
    ],
    align=True,
)


# ------------------------------------------------------------------------------ small algebra


@njit(cache=True)
def _quat_to_rot(q: Array, R: Array) -> None:
    w, x, y, z = q[0], q[1], q[2], q[3]
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    R[0, 0] = 1 - 2 * (yy + zz)
    R[0, 1] = 2 * (xy - wz)
    R[0, 2] = 2 * (xz + wy)
    R[1, 0] = 2 * (xy + wz)
    R[1, 1] = 1 - 2 * (xx + zz)
    R[1, 2] = 2 * (yz - wx)
    R[2, 0] = 2 * (xz - wy)
    R[2, 1] = 2 * (yz + wx)
    R[2, 2] = 1 - 2 * (xx + yy)


@njit(cache=True)
def mv3(A: Array, x: Array, out: Array) -> None:
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit(cache=True)
def _mtv3(A: Array, x: Array, out: Array) -> None:
    """out = Aᵀ x."""
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]


@njit(cache=True)
def cross(a: Array, b: Array, out: Array) -> None:
    a0, a1, a2, b0, b1, b2 = a[0], a[1], a[2], b[0], b[1], b[2]
    out[0] = a1 * b2 - a2 * b1
    out[1] = a2 * b0 - a0 * b2
    out[2] = a0 * b1 - a1 * b0


@njit(cache=True)
def _mm3(A: Array, B: Array, out: Array) -> None:
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True)
def mtm3(A: Array, B: Array, out: Array) -> None:
    """out = Aᵀ B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True)
def solve_small(A: Array, b: Array, x: Array) -> bool:
    """x = A⁻¹ b for a small dense A (Gaussian elimination, partial pivoting); False if singular.
    A and b are not modified."""
    n = b.shape[0]
    M = np.empty((n, n + 1))
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j]
        M[i, n] = b[i]
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if M[piv, col] == 0.0 or not math.isfinite(M[piv, col]):
            return False
        if piv != col:
            for j in range(col, n + 1):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        for r in range(col + 1, n):
            f = M[r, col] / M[col, col]
            for j in range(col, n + 1):
                M[r, j] -= f * M[col, j]
    for i in range(n - 1, -1, -1):
        s = M[i, n]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    return True


@njit(cache=True)
def contact_jacobians(R: Array, w_B: Array, K: ModelRecord, J: Array, Jd: Array) -> None:
    """J_con and J̇_con (n_c x 6, the selected rows of J_full, J̇_full; see
    :mod:`thex_sitl.model.contact`):

        J_full = [[R_CW, −R_CB hat(p_ee)], [0, R_CB]],
        J̇_full = [[0, −R_CB hat(ω) hat(p_ee)], [0, R_CB hat(ω)]],   R_CB = R_CW R.
    """
    k = K[0]
    R_CB = np.empty((3, 3))
    _mm3(k.R_CW, R, R_CB)
    p = k.p_ee
    for r in range(k.n_c):
        comp = k.sel[r]
        i = comp % 3
        # row i of R_CB (and of R_CB hat(ω))
        b0, b1, b2 = R_CB[i, 0], R_CB[i, 1], R_CB[i, 2]
        c0 = b1 * w_B[2] - b2 * w_B[1]  # (R_CB hat(ω))[i] = (Rcb_i × ... ) row: b × ω
        c1 = b2 * w_B[0] - b0 * w_B[2]
        c2 = b0 * w_B[1] - b1 * w_B[0]
        if comp < 3:
            for j in range(3):
                J[r, j] = k.R_CW[i, j]
                Jd[r, j] = 0.0
            # −b hat(p) = (p × b)ᵀ... as a row: −(b × p)? b hat(p) = (bᵀ hat(p)) = (p × b)ᵀ·(−1)
            J[r, 3] = -(b1 * p[2] - b2 * p[1])
            J[r, 4] = -(b2 * p[0] - b0 * p[2])
            J[r, 5] = -(b0 * p[1] - b1 * p[0])
            Jd[r, 3] = -(c1 * p[2] - c2 * p[1])
            Jd[r, 4] = -(c2 * p[0] - c0 * p[2])
            Jd[r, 5] = -(c0 * p[1] - c1 * p[0])
        else:
            for j in range(3):
                J[r, j] = 0.0
                Jd[r, j] = 0.0
            J[r, 3], J[r, 4], J[r, 5] = b0, b1, b2
            Jd[r, 3], Jd[r, 4], Jd[r, 5] = c0, c1, c2


# ------------------------------------------------------------------------------ shared prelude


@njit(cache=True)
def measure_contact(
    q: Array,
    ft: Array,
    has_ft: bool,
    ref_contact: bool,
    in_contact: bool,
    K: ModelRecord,
    R: Array,
    w_meas_C: Array,
) -> bool:
    """R = R_WB(q); w_meas_C = measured wrench applied to the environment (C frame, moments about
    the tip; zero without a wall, without an FT sample or for an all-zero sample); returns the
    new contact mode (enter above contact_on_N, leave below contact_off_N, only while the
    reference wants contact; with contact_entry "window" whenever the reference wants contact,
    whatever the measured force)."""
    k = K[0]
    _quat_to_rot(q, R)
    for i in range(6):
        w_meas_C[i] = 0.0
    nonzero = False
    if has_ft:
        for i in range(6):
            if ft[i] != 0.0:
                nonzero = True
    if k.has_wall and nonzero:
        T = k.ft_to_tip
        wB = np.empty(6)
        for i in range(6):
            s = 0.0
            for j in range(6):
                s += T[i, j] * ft[j]
            wB[i] = s
        R_CB = np.empty((3, 3))
        _mm3(k.R_CW, R, R_CB)
        for i in range(3):
            w_meas_C[i] = R_CB[i, 0] * wB[0] + R_CB[i, 1] * wB[1] + R_CB[i, 2] * wB[2]
            w_meas_C[3 + i] = R_CB[i, 0] * wB[3] + R_CB[i, 1] * wB[4] + R_CB[i, 2] * wB[5]
    if not k.has_wall:
        return False
    if k.contact_entry == 1:
        return ref_contact
    if not in_contact:
        return ref_contact and w_meas_C[0] > k.contact_on_N
    return ref_contact and w_meas_C[0] > k.contact_off_N


@njit(cache=True)
def penetration(p: Array, R: Array, k: Any) -> float:
    """Signed penetration of the tip along the wall normal (> 0 inside), m."""
    d = 0.0
    for i in range(3):
        tip = p[i] + R[i, 0] * k.p_ee[0] + R[i, 1] * k.p_ee[1] + R[i, 2] * k.p_ee[2]
        d += (tip - k.wall_point[i]) * k.R_WC[i, 0]
    return d


@njit(cache=True)
def constrain_normal(des: Array, n_W: Array, lever: Array, target: float) -> None:
    """In place: replace the translational part of a desired a* (or j*) along the wall normal so
    the tip gets exactly ``target`` along n_W (eqs. 26, 43). ``lever`` is the rotational part of
    the tip's normal row of J_con (−nᵀ R hat(p_ee)): the tip's normal acceleration is
    n·a_t + lever·a_r."""
    along = target - (lever[0] * des[3] + lever[1] * des[4] + lever[2] * des[5])
    nt = n_W[0] * des[0] + n_W[1] * des[1] + n_W[2] * des[2]
    for i in range(3):
        des[i] = des[i] - n_W[i] * nt + n_W[i] * along


@njit(cache=True)
def _rotational_feedback(
    R: Array,
    R_r: Array,
    w_r: Array,
    wd_r: Array,
    wdd_r: Array,
    w_B: Array,
    wdot: Array,
    kR: Array,
    kw: Array,
    kwdot: Array,
    jerk: bool,
    out: Array,
) -> None:
    """Rotational part of a* (eq. 15) or j* (eq. 42), with R_e = Rᵀ R_ref."""
    Re = np.empty((3, 3))
    mtm3(R, R_r, Re)
    a = np.empty(3)
    b = np.empty(3)
    c = np.empty(3)
    mv3(Re, w_r, a)
    mv3(Re, wd_r, b)
    e0 = (Re[2, 1] - Re[1, 2]) * 0.5
    e1 = (Re[0, 2] - Re[2, 0]) * 0.5
    e2 = (Re[1, 0] - Re[0, 1]) * 0.5
    if jerk:
        mv3(Re, wdd_r, c)
        out[3] = c[0] + kwdot[0] * (b[0] - wdot[0]) + kw[0] * (a[0] - w_B[0]) + kR[0] * e0
        out[4] = c[1] + kwdot[1] * (b[1] - wdot[1]) + kw[1] * (a[1] - w_B[1]) + kR[1] * e1
        out[5] = c[2] + kwdot[2] * (b[2] - wdot[2]) + kw[2] * (a[2] - w_B[2]) + kR[2] * e2
    else:
        out[3] = b[0] + kw[0] * (a[0] - w_B[0]) + kR[0] * e0
        out[4] = b[1] + kw[1] * (a[1] - w_B[1]) + kR[1] * e1
        out[5] = b[2] + kw[2] * (a[2] - w_B[2]) + kR[2] * e2


@njit(cache=True)
def desired_acceleration_into(
    K: ModelRecord,
    R: Array,
    p: Array,
    v: Array,
    w_B: Array,
    p_r: Array,
    v_r: Array,
    a_r: Array,
    R_r: Array,
    w_r: Array,
    wd_r: Array,
    out: Array,
) -> None:
    """a* = [a_ref + K_v(v_ref − v) + K_p(p_ref − p);  R_e ω̇_ref + K_ω(R_e ω_ref − ω) + K_R vmap]
    (eq. 15)."""
    k = K[0]
    for i in range(3):
        out[i] = a_r[i] + k.kv[i] * (v_r[i] - v[i]) + k.kp[i] * (p_r[i] - p[i])
    _rotational_feedback(R, R_r, w_r, wd_r, wd_r, w_B, w_B, k.kR, k.kw, k.kw, False, out)


@njit(cache=True)
def desired_jerk_into(
    K: ModelRecord,
    R: Array,
    p: Array,
    v: Array,
    a_W: Array,
    w_B: Array,
    wdot: Array,
    p_r: Array,
    v_r: Array,
    a_r: Array,
    j_r: Array,
    R_r: Array,
    w_r: Array,
    wd_r: Array,
    wdd_r: Array,
    out: Array,
) -> None:
    """j* = [j_ref + K_a(a_ref − a) + K_v(v_ref − v) + K_p(p_ref − p);
    R_e ω̈_ref + K_ω̇(R_e ω̇_ref − ω̇) + K_ω(R_e ω_ref − ω) + K_R vmap]  (eq. 42)."""
    k = K[0]
    for i in range(3):
        out[i] = j_r[i] + k.ka[i] * (a_r[i] - a_W[i]) + k.kv[i] * (v_r[i] - v[i]) + k.kp[i] * (p_r[i] - p[i])
    _rotational_feedback(R, R_r, w_r, wd_r, wdd_r, w_B, wdot, k.kR, k.kw, k.kwdot, True, out)


# ------------------------------------------------------------------------------ jerk level


@njit(cache=True)
def normal_jerk_bias(R: Array, w_B: Array, wdot: Array, K: ModelRecord) -> float:
    """2 J̇_n a + J̈_n ν of the tip's normal row: its normal jerk is J_n j + 2 J̇_n a + J̈_n ν.

    With b = Rᵀ n (n the wall normal in W) and the tip's normal speed n·v − b·(p_ee × ω):
    ḃ = b × ω, b̈ = ḃ × ω + b × ω̇, so the terms are −2 ḃ·(p_ee × ω̇) − b̈·(p_ee × ω)
    (translation contributes nothing: its row is constant)."""
    k = K[0]
    b = np.empty(3)
    n = k.R_WC[:, 0].copy()
    _mtv3(R, n, b)
    bd = np.empty(3)
    cross(b, w_B, bd)
    t1 = np.empty(3)
    t2 = np.empty(3)
    cross(bd, w_B, t1)
    cross(b, wdot, t2)
    pw = np.empty(3)
    pwd = np.empty(3)
    cross(k.p_ee, w_B, pw)
    cross(k.p_ee, wdot, pwd)
    out = 0.0
    for i in range(3):
        out -= 2.0 * bd[i] * pwd[i] + (t1[i] + t2[i]) * pw[i]
    return out


# ------------------------------------------------------------------------------ command


@njit(cache=True)
def bound_command(
    u: Array, base: Array, scale: float, dt: float, K: ModelRecord, omega2_out: Array, omega_out: Array
) -> int:
    """ω² = base + (scale · u[6:12]) · dt from a solved QP, then :func:`clip_command`.

    Acceleration level: base = 0, dt = 1 (u holds ω²/s₂); jerk level: base = ω² of the period,
    u holds d(ω²)/dt / s₂. Returns −1 if ω² is not finite (nothing written), else as
    :func:`clip_command`."""
    w2 = np.empty(6)
    for i in range(6):
        w2[i] = base[i] + u[6 + i] * scale * dt
    return clip_command(w2, K, omega2_out, omega_out)


@njit(cache=True)
def clip_command(w2: Array, K: ModelRecord, omega2_out: Array, omega_out: Array) -> int:
    """omega2_out = ω² clipped to the speed range, omega_out = √ of it. Returns −1 if ω² is not
    finite (nothing written), 1 if a rotor is at (or was clipped to) a speed limit (the QP's
    bounds put ω² exactly on it), else 0."""
    k = K[0]
    lo, hi = k.omega2_min, k.omega2_max
    for i in range(6):
        if not math.isfinite(w2[i]):
            return -1
    saturated = 0
    for i in range(6):
        x = w2[i]
        if x <= lo * (1 + 1e-6) or x >= hi * (1 - 1e-6):
            saturated = 1
        x = min(max(x, lo), hi)
        omega2_out[i] = x
        omega_out[i] = math.sqrt(x)
    return saturated


@njit(cache=True)
def active_faces(
    u: Array,
    lb: Array,
    ub: Array,
    A_in: Array,
    lb_A: Array,
    ub_A: Array,
    n_stab: int,
    n_c: int,
    jerk: bool,
    f_ref_n: float,
    K: ModelRecord,
) -> int:
    """Bits of the bounds a solved QP sits on (thex_sitl.types.SAT_RATE, SAT_CONTACT): at the
    jerk level a rotor's d(ω²)/dt on a bound that is the hardware thrust-rate limit (not the
    speed-range bound of eqs. 33-34, which :func:`clip_command` reports as a speed limit), or a
    ξ̇ on its bound; at the acceleration level one of the ``n_stab`` rows of the linearised
    stability set K on a face, except its first row f_x ≥ f_min while the normal-force
    reference ``f_ref_n`` itself lies at or below f_min (the floor is then what the task asks).
    Tolerance 1e-6 of the (scaled, O(1)) bound."""
    k = K[0]
    out = 0
    if jerk:
        for i in range(6):
            x = u[6 + i]
            hw_hi = k.rate_hi[i] / k.s2
            hw_lo = k.rate_lo[i] / k.s2
            tol_hi = 1e-6 * max(1.0, abs(hw_hi))
            tol_lo = 1e-6 * max(1.0, abs(hw_lo))
            if abs(ub[6 + i] - hw_hi) <= tol_hi and x >= ub[6 + i] - tol_hi:
                out |= 2
            if abs(lb[6 + i] - hw_lo) <= tol_lo and x <= lb[6 + i] + tol_lo:
                out |= 2
        for r in range(n_c):
            x = u[12 + r]
            if x >= ub[12 + r] - 1e-6 * max(1.0, abs(ub[12 + r])):
                out |= 4
            if x <= lb[12 + r] + 1e-6 * max(1.0, abs(lb[12 + r])):
                out |= 4
    else:
        n = u.shape[0]
        for r in range(n_stab):
            if r == 0 and f_ref_n <= k.f_min:
                continue
            s = 0.0
            for j in range(n):
                s += A_in[r, j] * u[j]
            if math.isfinite(ub_A[r]) and s >= ub_A[r] - 1e-6 * max(1.0, abs(ub_A[r])):
                out |= 4
            if math.isfinite(lb_A[r]) and s <= lb_A[r] + 1e-6 * max(1.0, abs(lb_A[r])):
                out |= 4
    return out
