"""The two controllers' QP fills (compiled, in place): :func:`jerk_build` (thesis 3.3, eq. 37
and the wrench task 38-41 in contact) and :func:`acc_build` (thesis 3.2, eq. 11/14).

They use the shared numerics of :mod:`thex_sitl.control.kernels` (the model record
:data:`~thex_sitl.control.kernels.MODEL_DTYPE`, small algebra, the contact measurement and the
feedback laws); the equations and conventions are documented there.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from thex_sitl.control.kernels import (
    GRAVITY_Z,
    ModelRecord,
    constrain_normal,
    contact_jacobians,
    cross,
    desired_acceleration_into,
    desired_jerk_into,
    mtm3,
    mv3,
    normal_jerk_bias,
    penetration,
    solve_small,
)
from thex_sitl.control.reference import Reference
from thex_sitl.model.contact import gamma_into, gamma_inverse_into, gamma_jacobian_into
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import GRAVITY_M_S2

# ------------------------------------------------------------------------------ records
# The QP data a builder fills, as one float64 record per workspace (n variables): c (n), A_eq
# (6, n), b_eq (6), lb (n), ub (n), in this order. One argument for five (numba's dispatch costs
# ~0.1 µs per array argument; a tuple or a structured record costs more).
QP_EQ_ROWS = 6


def qp_size(n: int) -> int:
    """Length of the QP data record of a problem with n variables."""
    return (2 + QP_EQ_ROWS) * n + QP_EQ_ROWS + n


def qp_views(qp: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(c, A_eq, b_eq, lb, ub): views of a QP data record (Python side)."""
    n = (qp.shape[0] - QP_EQ_ROWS) // (QP_EQ_ROWS + 3)
    e = (QP_EQ_ROWS + 1) * n
    return (
        qp[:n],
        qp[n:e].reshape(QP_EQ_ROWS, n),
        qp[e : e + QP_EQ_ROWS],
        qp[e + 6 : e + 6 + n],
        qp[e + 6 + n :],
    )


@njit(cache=True, inline="always")
def _qp_views(qp: Array) -> tuple[Array, Array, Array, Array, Array]:
    """(c, A_eq, b_eq, lb, ub): views of a QP data record (no copy)."""
    n = (qp.shape[0] - QP_EQ_ROWS) // (QP_EQ_ROWS + 3)
    e = (QP_EQ_ROWS + 1) * n
    return (
        qp[:n],
        qp[n:e].reshape((QP_EQ_ROWS, n)),
        qp[e : e + QP_EQ_ROWS],
        qp[e + 6 : e + 6 + n],
        qp[e + 6 + n :],
    )


# The state of the "differentiated" ω̇ source, one float64 record: the previous gyro (3), the
# filtered ω̇ (3), whether the previous gyro is valid (0/1).
WDOT_GYRO_PREV, WDOT_FILTERED, WDOT_HAS_GYRO_PREV, WDOT_STATE_SIZE = 0, 3, 6, 7


# ------------------------------------------------------------------------------ jerk level


# The per-period inputs of a build, as tuples of arrays in a fixed order (made by the functions
# below, unpacked at the top of each build): one argument each instead of ten (a tuple costs
# ~0.04 µs per array more than separate arguments in numba's dispatch; ~0.4 µs a period).
JerkMeasurement = tuple[Array, Array, Array, Array, Array, Array]
JerkReference = tuple[Array, Array, Array, Array, Array, Array, Array, Array, Array, Array]
AccMeasurement = tuple[Array, Array, Array, Array]
AccReference = tuple[Array, Array, Array, Array, Array, Array, Array]


def jerk_measurement(
    p_W: Array, v_W: Array, gyro_B: Array, accel_B: Array, omega2: Array, wdot_B: Array
) -> JerkMeasurement:
    """(p, v, ω_B, specific force, ω² the period starts from, measured ω̇ or zeros)."""
    return (p_W, v_W, gyro_B, accel_B, omega2, wdot_B)


def jerk_reference(ref: Reference) -> JerkReference:
    """The reference's p, v, a, j, R, ω, ω̇, ω̈, wrench, wrench rate."""
    return (
        ref.p_W,
        ref.v_W,
        ref.a_W,
        ref.j_W,
        ref.R_WB_ref,
        ref.w_B_ref,
        ref.wdot_B_ref,
        ref.wddot_B_ref,
        ref.wrench_C,
        ref.wrench_dot_C,
    )


def acc_measurement(p_W: Array, v_W: Array, gyro_B: Array, omega2: Array) -> AccMeasurement:
    """(p, v, ω_B, ω² the period starts from)."""
    return (p_W, v_W, gyro_B, omega2)


def acc_reference(ref: Reference) -> AccReference:
    """The reference's p, v, a, R, ω, ω̇, wrench."""
    return (ref.p_W, ref.v_W, ref.a_W, ref.R_WB_ref, ref.w_B_ref, ref.wdot_B_ref, ref.wrench_C)


@njit(cache=True)
def jerk_build(
    K: ModelRecord,
    R: Array,
    w_meas_C: Array,
    contact: bool,
    meas: JerkMeasurement,
    has_wdot: bool,
    wdot_state: Array,
    ref: JerkReference,
    qp: Array,
) -> None:
    """Fill the jerk-level QP (eq. 37 and the wrench task 38-41 in contact) in place.

    ``meas`` and ``ref`` as :func:`jerk_measurement` and :func:`jerk_reference` make them (ω² is
    the one the period starts from: last command or measured; ``has_wdot``: the measured ω̇ is
    valid); ``wdot_state`` is the state of the "differentiated" ω̇ source (WDOT_*, updated in
    place); ``qp`` the QP data record filled (c, A_eq, b_eq, lb, ub: :func:`qp_views`).
    """
    p, v, w_B, accel, omega2, wdot_meas = meas
    p_r, v_r, a_r, j_r, R_r, w_r, wd_r, wdd_r, f_r, fd_r = ref
    k = K[0]
    c, A_eq, b_eq, lb, ub = _qp_views(qp)
    gyro_prev = wdot_state[WDOT_GYRO_PREV : WDOT_GYRO_PREV + 3]
    wdot_filtered = wdot_state[WDOT_FILTERED : WDOT_FILTERED + 3]
    has_gyro_prev = wdot_state[WDOT_HAS_GYRO_PREV] != 0.0
    dt, s2 = k.dt, k.s2
    n_c = k.n_c
    a_W = np.empty(3)
    mv3(R, accel, a_W)
    a_W[2] += GRAVITY_Z

    xi = np.zeros(6)
    w_con = np.zeros(6)  # selected components, n_c used
    w_con_C = np.zeros(6)
    if contact:
        # ξ_meas = γ⁻¹(w_meas) (eq. 41), projected into the image of γ when outside it.
        w_sel = np.empty(n_c)
        for r in range(n_c):
            w_sel[r] = w_meas_C[k.sel[r]]
        gamma_inverse_into(w_sel, k.cp, k.fric, k.tors, k.cz, k.cy, k.eps_f, xi[:n_c])
        gamma_into(xi[:n_c], k.cp, k.fric, k.tors, k.cz, k.cy, w_con[:n_c])
        for r in range(n_c):
            w_con_C[k.sel[r]] = w_con[r]

    # Angular acceleration (3.3.3).
    wdot = np.empty(3)
    Iw = np.empty(3)
    mv3(k.inertia, w_B, Iw)
    if k.wdot_source == 1 and has_wdot:
        for i in range(3):
            wdot[i] = wdot_meas[i]
    elif k.wdot_source == 2:
        if has_gyro_prev:
            for i in range(3):
                raw = (w_B[i] - gyro_prev[i]) / dt
                wdot_filtered[i] = wdot_filtered[i] + k.wdot_alpha * (raw - wdot_filtered[i])
        for i in range(3):
            gyro_prev[i] = w_B[i]
            wdot[i] = wdot_filtered[i]
    else:
        # "model": invert eq. 1 with the measured rates, ω² and the contact wrench as the
        # contact model knows it (selected components, projected into K).
        tau = np.empty(3)
        wxIw = np.empty(3)
        cross(w_B, Iw, wxIw)
        for i in range(3):
            s = 0.0
            for j in range(6):
                s += k.G[3 + i, j] * omega2[j]
            tau[i] = s - wxIw[i]
        if contact and k.has_wall:
            A = np.empty((3, 3))
            mtm3(R, k.R_WC, A)
            fB = np.empty(3)
            mB = np.empty(3)
            mv3(A, w_con_C[:3], fB)
            mv3(A, w_con_C[3:], mB)
            pxf = np.empty(3)
            cross(k.p_ee, fB, pxf)
            for i in range(3):
                tau[i] = tau[i] - pxf[i] - mB[i]
        mv3(k.inertia_inv, tau, wdot)

    j_star = np.empty(6)
    desired_jerk_into(K, R, p, v, a_W, w_B, wdot, p_r, v_r, a_r, j_r, R_r, w_r, wd_r, wdd_r, j_star)

    # Equality rows: M j − G_v d(ω²)/dt [+ J_conᵀ Φ ξ̇] = Ġ_v ω² + ẇ_c − J̇_conᵀ w_con (eq. 37).
    f_B = np.empty(3)
    for i in range(3):
        s = 0.0
        for j in range(6):
            s += k.G[i, j] * omega2[j]
        f_B[i] = s
    for i in range(3):
        for j in range(6):
            A_eq[i, 6 + j] = (R[i, 0] * k.G[0, j] + R[i, 1] * k.G[1, j] + R[i, 2] * k.G[2, j]) * -s2
    wxf = np.empty(3)
    cross(w_B, f_B, wxf)
    mv3(R, wxf, b_eq[:3])
    Iwd = np.empty(3)
    mv3(k.inertia, wdot, Iwd)
    t1 = np.empty(3)
    t2 = np.empty(3)
    cross(wdot, Iw, t1)
    cross(w_B, Iwd, t2)
    for i in range(3):
        b_eq[3 + i] = -t1[i] - t2[i]

    # Rotor-rate bounds: hardware thrust-rate limits and eqs. 33-34, tightest of both; with ω²
    # outside its range the lower bound never exceeds the upper (stay feasible).
    for i in range(6):
        lo = max((k.omega2_min - omega2[i]) / dt, k.rate_lo[i])
        hi = min((k.omega2_max - omega2[i]) / dt, k.rate_hi[i])
        ub[6 + i] = hi / s2
        lb[6 + i] = min(lo, hi) / s2

    if contact:
        J = np.empty((n_c, 6))
        Jd = np.empty((n_c, 6))
        contact_jacobians(R, w_B, K, J, Jd)
        Phi = np.empty((n_c, n_c))
        gamma_jacobian_into(xi[:n_c], k.cp, k.fric, k.tors, k.cz, k.cy, Phi)
        for i in range(6):
            for m in range(n_c):
                s = 0.0
                for r in range(n_c):
                    s += J[r, i] * Phi[r, m]
                A_eq[i, 12 + m] = s
            s = 0.0
            for r in range(n_c):
                s += Jd[r, i] * w_con[r]
            b_eq[i] -= s
        # Wrench task on ξ̇ (38-41) with feed-forward of the reference's rate; below the floor
        # the reference is held constant (no feed-forward).
        w_ref = np.empty(n_c)
        w_ref_dot = np.empty(n_c)
        for r in range(n_c):
            w_ref[r] = f_r[k.sel[r]]
            w_ref_dot[r] = fd_r[k.sel[r]]
        floor = k.f_min + k.force_margin
        if w_ref[0] < floor:
            w_ref[0] = floor
            for r in range(n_c):
                w_ref_dot[r] = 0.0
        xi_ref = np.empty(n_c)
        gamma_inverse_into(w_ref, k.cp, k.fric, k.tors, k.cz, k.cy, k.eps_f, xi_ref)
        Phi_ref = np.empty((n_c, n_c))
        gamma_jacobian_into(xi_ref, k.cp, k.fric, k.tors, k.cz, k.cy, Phi_ref)
        xi_dot_ref = np.empty(n_c)
        if n_c == 1:
            xi_dot_ref[0] = w_ref_dot[0] / Phi_ref[0, 0]
        else:
            solve_small(Phi_ref, w_ref_dot, xi_dot_ref)  # det Φ > 0 everywhere
        for r in range(n_c):
            c[12 + r] = (xi_dot_ref[r] + k.k_contact * (xi_ref[r] - xi[r])) * -k.w_wrench
        # Contact-consistent jerk along the normal (eq. 43, generalised).
        nu = np.empty(6)
        for i in range(3):
            nu[i] = v[i]
            nu[3 + i] = w_B[i]
        d = penetration(p, R, k)
        vn = 0.0
        jdn = 0.0
        for i in range(6):
            vn += J[0, i] * nu[i]
            jdn += Jd[0, i] * nu[i]
        an = (
            J[0, 0] * a_W[0]
            + J[0, 1] * a_W[1]
            + J[0, 2] * a_W[2]
            + (J[0, 3] * wdot[0] + J[0, 4] * wdot[1] + J[0, 5] * wdot[2])
            + jdn
        )
        # Deflection that carries the (floored) force reference, and its rate.
        d_ref = w_ref[0] * k.wall_compliance
        vn_ref = w_ref_dot[0] * k.wall_compliance
        target = (
            -k.ka[0] * an
            - k.kv[0] * (vn - vn_ref)
            - k.kp[0] * (d - d_ref)
            - normal_jerk_bias(R, w_B, wdot, K)
        )
        constrain_normal(j_star, k.R_WC[:, 0], J[0, 3:], target)

    for i in range(6):
        c[i] = k.w_motion[i] * -j_star[i]


# ------------------------------------------------------------------------------ acc level


@njit(cache=True)
def acc_build(
    K: ModelRecord,
    R: Array,
    w_meas_C: Array,
    contact: bool,
    meas: AccMeasurement,
    ref: AccReference,
    H: Array,
    H_base: Array,
    n_stab: int,
    qp: Array,
    A_in: Array,
    lb_A: Array,
    ub_A: Array,
) -> None:
    """Fill the acceleration-level QP (eq. 11/14; in contact the wrench task 17-19, the
    linearised K rows (constant, filled once) and the holonomic option of 3.2.4) in place.

    ``meas`` and ``ref`` as :func:`acc_measurement` and :func:`acc_reference` make them."""
    p, v, w_B, omega2 = meas
    p_r, v_r, a_r, R_r, w_r, wd_r, f_r = ref
    k = K[0]
    c, A_eq, b_eq, _, _ = _qp_views(qp)
    s2, sf = k.s2, k.sf
    n_c = k.n_c
    a_star = np.empty(6)
    desired_acceleration_into(K, R, p, v, w_B, p_r, v_r, a_r, R_r, w_r, wd_r, a_star)
    for i in range(3):
        for j in range(6):
            A_eq[i, 6 + j] = (R[i, 0] * k.G[0, j] + R[i, 1] * k.G[1, j] + R[i, 2] * k.G[2, j]) * -s2
    # RHS: w_g + w_c  (the Coriolis wrench −ω × Iω).
    Iw = np.empty(3)
    mv3(k.inertia, w_B, Iw)
    wxIw = np.empty(3)
    cross(w_B, Iw, wxIw)
    b_eq[0] = 0.0
    b_eq[1] = 0.0
    b_eq[2] = -k.mass * GRAVITY_M_S2
    for i in range(3):
        b_eq[3 + i] = -wxIw[i]
    for j in range(6):
        c[6 + j] = omega2[j] * (-k.w_reg / s2)

    task = False
    if contact:
        J = np.empty((n_c, 6))
        Jd = np.empty((n_c, 6))
        contact_jacobians(R, w_B, K, J, Jd)
        nu = np.empty(6)
        for i in range(3):
            nu[i] = v[i]
            nu[3 + i] = w_B[i]
        bias = np.empty(n_c)
        for r in range(n_c):
            s = 0.0
            for i in range(6):
                s += Jd[r, i] * nu[i]
            bias[r] = s
        for i in range(6):
            for r in range(n_c):
                A_eq[i, 12 + r] = J[r, i] * sf
        # Wrench task (17-19) with FT feedback.
        for r in range(n_c):
            w_ref = f_r[k.sel[r]]
            w_star = w_ref + k.k_contact * (w_ref - w_meas_C[k.sel[r]])
            c[12 + r] = w_star * (-k.w_wrench * sf)
        # Holonomic constraint J_con a = −J̇_con ν (3.2.4).
        if k.holonomic == 0:  # a_con: replace a* along the normal
            d = penetration(p, R, k)
            vn = 0.0
            for i in range(6):
                vn += J[0, i] * nu[i]
            d_ref = max(f_r[0], k.f_min) * k.wall_compliance  # deflection carrying f_ref
            target = -k.kv[0] * vn - k.kp[0] * (d - d_ref) - bias[0]
            constrain_normal(a_star, k.R_WC[:, 0], J[0, 3:], target)
        elif k.holonomic == 1 or k.holonomic == 2:  # equality / inequality rows
            delta = 0.0 if k.holonomic == 1 else k.holonomic_delta
            for r in range(n_c):
                for i in range(6):
                    A_in[n_stab + r, i] = J[r, i]
                lb_A[n_stab + r] = -bias[r] - delta
                ub_A[n_stab + r] = -bias[r] + delta
        elif k.holonomic == 3:  # weighted task
            task = True
            for i in range(6):
                for j in range(6):
                    s = 0.0
                    for r in range(n_c):
                        s += J[r, i] * J[r, j]
                    H[i, j] = H_base[i, j] + k.w_constraint * s
                s = 0.0
                for r in range(n_c):
                    s += J[r, i] * bias[r]
                c[i] = k.w_constraint * s - k.w_motion[i] * a_star[i]
    if not task:
        for i in range(6):
            c[i] = k.w_motion[i] * -a_star[i]
