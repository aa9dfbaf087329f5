"""Compiled (numba) kernels of the simulated side: rigid-body dynamics, wall and floor contact,
RK4 and the motor models (the sensor suite's kernels: :mod:`thex_sitl.sim.sensor_kernels`).

One kernel serves every vehicle and wall: constants come in a float64 array (:data:`C_*`
offsets, built by :func:`plant_constants`), wall presence and Coulomb friction are runtime
branches. The arithmetic is written as scalar code in the same expression order as the plain
Python float code it replaced, without fastmath (no FMA contraction), so it is IEEE-identical to
that code; error_model="numpy" drops Python's zero-division checks (IEEE results instead; the
dynamics never divide by zero on valid states). Small matrix-vector products are explicit sums
in index order (machine independent; numpy's BLAS products may differ from them in the last
bit).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from thex_sitl.model.environment import Ground, Wall
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import GRAVITY_M_S2

COULOMB_SMOOTHING_M_S = 1.0e-3  # v_ε of the tanh regularisation of Coulomb friction
# the floor's v_ε: stiff enough to hold a landed vehicle, soft enough for RK4 at a PX4's 250 Hz
# (4 feet × μ f_n / v_ε over 2 kg, times h = 2 ms, stays well inside RK4's stability)
GROUND_SMOOTHING_M_S = 5.0e-2
GZ_W = -GRAVITY_M_S2  # g_W = (0, 0, GZ_W)

# ---- plant constants (float64 array), offsets
C_MINV = 0  # 1 / m
C_GZ = 1  # gravity along z_W (m/s², negative)
C_I = 2  # inertia, 9 entries row-major
C_J = 11  # inverse inertia, 9 entries row-major
C_PE = 20  # p_ee_B (3)
C_N = 23  # wall normal n_W (3)
C_C0 = 26  # point_W · n
C_K = 27  # wall stiffness (N/m)
C_C = 28  # wall normal damping (N s/m)
C_CV = 29  # viscous friction (N s/m)
C_MU = 30  # Coulomb coefficient (0: none)
C_INV_EPS = 31  # 1 / v_ε
C_HAS_WALL = 32  # 1.0 with a wall, else 0.0
C_H = 33  # RK4 step (s)
C_G = 34  # wrench map G, 36 entries row-major
C_R_CW = 70  # R_CW = R_WCᵀ, 9 entries row-major
C_HAS_GROUND = 79  # 1.0 with a floor, else 0.0
C_ZG = 80  # floor height z_W (m)
C_GK = 81  # per-foot stiffness (N/m)
C_GC = 82  # per-foot normal damping (N s/m)
C_GCV = 83  # per-foot tangential viscous friction (N s/m)
C_GMU = 84  # per-foot Coulomb coefficient
C_NFEET = 85  # number of feet
C_FEET = 86  # feet in B, up to MAX_FEET × 3
MAX_FEET = 8
N_CONSTS = C_FEET + 3 * MAX_FEET

# ---- the plant's work array: state x (13: p, v, q, w), held body wrench u = G ω² (6), ω (6)
W_U = 13
W_OMEGA = 19
N_WORK = 25

# ---- the plant's store: one array so a kernel call passes few arguments (each costs dispatch
# time): constants, work array, and the speeds and constants of a built-in motor model
P_WORK = N_CONSTS
P_MOTOR_W = P_WORK + N_WORK
P_MOTOR_M = P_MOTOR_W + 6

# ---- truth vector (one fresh buffer per state; the plant's outputs are views of it)
T_X = 0  # p_W 0:3, v_W 3:6, q_WB 6:10, w_B 10:13
T_OMEGA = 13  # actual rotor speeds (6)
T_ACC = 19  # a_W (3)
T_WDOT = 22  # ω̇_B (3)
T_DEPTH = 25  # penetration d (m), -inf without a wall
T_F = 26  # force of the wall on the robot, W (3)
T_WC = 29  # wrench applied to the environment, C frame (6)
T_U = 35  # body wrench [f_B; τ_B] (6)
T_STATE = 41  # a copy of x and ω (19) for the State handed out (its owner may write to it)
N_TRUTH = 60

# advance() modes: where the held body wrench comes from
U_FROM_OMEGA = 0  # u = G (ω ⊙ ω), ω given
U_FROM_OMEGA2 = 1  # u = G ω², ω² given (ω = √ω²)
U_KEEP = 2  # keep u and ω (e.g. after a wall change)


def plant_constants(
    inertia: Array,
    mass_kg: float,
    gravity_m_s2: float,
    p_ee_B: Array,
    G: Array,
    h_s: float,
    wall: Wall | None,
    ground: Ground | None = None,
    feet_B: Array | None = None,
) -> Array:
    """The constants array of :func:`advance` (``wall``, ``ground``: or None; ``feet_B`` the
    landing gear's feet, (n, 3) m in B, with a ground)."""
    c = np.zeros(N_CONSTS)
    inertia = np.asarray(inertia, dtype=float)
    c[C_MINV] = 1.0 / float(mass_kg)
    c[C_GZ] = -gravity_m_s2
    c[C_I : C_I + 9] = inertia.ravel()
    c[C_J : C_J + 9] = np.linalg.inv(inertia).ravel()
    c[C_PE : C_PE + 3] = np.asarray(p_ee_B, dtype=float)
    c[C_H] = h_s
    c[C_G : C_G + 36] = np.asarray(G, dtype=float).ravel()
    c[C_R_CW : C_R_CW + 9] = np.eye(3).ravel()
    if wall is not None:
        n = np.asarray(wall.normal_W, dtype=float)
        c[C_N : C_N + 3] = n
        c[C_C0] = float(np.dot(wall.point_W, wall.normal_W))
        c[C_K] = float(wall.stiffness_N_m)
        c[C_C] = float(wall.damping_N_s_m)
        c[C_CV] = float(wall.viscous_friction_N_s_m)
        c[C_MU] = float(wall.coulomb_mu)
        c[C_INV_EPS] = 1.0 / COULOMB_SMOOTHING_M_S
        c[C_HAS_WALL] = 1.0
        c[C_R_CW : C_R_CW + 9] = np.asarray(wall.R_WC, dtype=float).T.ravel()
    if ground is not None:
        feet = np.asarray(feet_B, dtype=float).reshape(-1, 3)
        if not 1 <= len(feet) <= MAX_FEET:
            raise ValueError(f"a ground needs 1 to {MAX_FEET} feet, got {len(feet)}")
        c[C_HAS_GROUND] = 1.0
        c[C_ZG], c[C_GK], c[C_GC] = ground.z_m, ground.stiffness_N_m, ground.damping_N_s_m
        c[C_GCV], c[C_GMU] = ground.viscous_friction_N_s_m, ground.coulomb_mu
        c[C_NFEET] = len(feet)
        c[C_FEET : C_FEET + feet.size] = feet.ravel()
    return c


# ------------------------------------------------------------------------------- dynamics


@njit(cache=True, error_model="numpy")
def contact_force(d_: float, vex_: float, vey_: float, vez_: float, c: Array) -> tuple[float, float, float]:
    """Force of the wall on the robot (W, N) at penetration d_ > 0 and tip velocity v_ee."""
    nx, ny, nz = c[C_N], c[C_N + 1], c[C_N + 2]
    dd_ = vex_ * nx + vey_ * ny + vez_ * nz
    fn_ = c[C_K] * d_ + c[C_C] * dd_
    if fn_ < 0.0:
        fn_ = 0.0
    tvx_ = vex_ - dd_ * nx
    tvy_ = vey_ - dd_ * ny
    tvz_ = vez_ - dd_ * nz
    cv_ = c[C_CV]
    Fx_ = -fn_ * nx - cv_ * tvx_
    Fy_ = -fn_ * ny - cv_ * tvy_
    Fz_ = -fn_ * nz - cv_ * tvz_
    mu_ = c[C_MU]
    if mu_ > 0.0:
        inv_eps = c[C_INV_EPS]
        s_t = math.sqrt(tvx_ * tvx_ + tvy_ * tvy_ + tvz_ * tvz_)
        if s_t > 1e-12:
            g_t = mu_ * fn_ * math.tanh(s_t * inv_eps) / s_t
        else:
            g_t = mu_ * fn_ * inv_eps
        Fx_ -= g_t * tvx_
        Fy_ -= g_t * tvy_
        Fz_ -= g_t * tvz_
    return Fx_, Fy_, Fz_


@njit(cache=True, error_model="numpy")
def _ground_wrench(
    pz: float,
    vx: float,
    vy: float,
    vz: float,
    wx: float,
    wy: float,
    wz: float,
    R00: float,
    R01: float,
    R02: float,
    R10: float,
    R11: float,
    R12: float,
    R20: float,
    R21: float,
    R22: float,
    c: Array,
) -> tuple[float, ...]:
    """The floor's force on the robot (W, N) and its moment about the CoM (B, N m), summed over
    the feet below z_ground: normal k d + c ḋ (≥ 0, d the foot's depth), tangential viscous and
    tanh-smoothed Coulomb friction on the foot's horizontal velocity."""
    Fx = Fy = Fz = 0.0
    tx = ty = tz = 0.0
    for i in range(int(c[C_NFEET])):
        rx, ry, rz = c[C_FEET + 3 * i], c[C_FEET + 3 * i + 1], c[C_FEET + 3 * i + 2]
        d_ = c[C_ZG] - (pz + R20 * rx + R21 * ry + R22 * rz)
        if d_ <= 0.0:
            continue
        cx_ = wy * rz - wz * ry
        cy_ = wz * rx - wx * rz
        cz_ = wx * ry - wy * rx
        vfx = vx + R00 * cx_ + R01 * cy_ + R02 * cz_
        vfy = vy + R10 * cx_ + R11 * cy_ + R12 * cz_
        vfz = vz + R20 * cx_ + R21 * cy_ + R22 * cz_
        fn_ = c[C_GK] * d_ - c[C_GC] * vfz
        if fn_ < 0.0:
            fn_ = 0.0
        fx_ = -c[C_GCV] * vfx
        fy_ = -c[C_GCV] * vfy
        mu_ = c[C_GMU]
        if mu_ > 0.0:
            s_t = math.sqrt(vfx * vfx + vfy * vfy)
            if s_t > 1e-12:
                g_t = mu_ * fn_ * math.tanh(s_t / GROUND_SMOOTHING_M_S) / s_t
            else:
                g_t = mu_ * fn_ / GROUND_SMOOTHING_M_S
            fx_ -= g_t * vfx
            fy_ -= g_t * vfy
        Fx += fx_
        Fy += fy_
        Fz += fn_
        bx_ = R00 * fx_ + R10 * fy_ + R20 * fn_
        by_ = R01 * fx_ + R11 * fy_ + R21 * fn_
        bz_ = R02 * fx_ + R12 * fy_ + R22 * fn_
        tx += ry * bz_ - rz * by_
        ty += rz * bx_ - rx * bz_
        tz += rx * by_ - ry * bx_
    return Fx, Fy, Fz, tx, ty, tz


@njit(cache=True, error_model="numpy")
def _rhs(
    px: float,
    py: float,
    pz: float,
    vx: float,
    vy: float,
    vz: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    wx: float,
    wy: float,
    wz: float,
    fbx: float,
    fby: float,
    fbz: float,
    tbx: float,
    tby: float,
    tbz: float,
    c: Array,
) -> tuple[float, ...]:
    """ẋ of the 13 states under the held body wrench. R is built from q/|q| so RK4 stage states
    with a slightly non-unit q still see a proper rotation."""
    minv = c[C_MINV]
    s_ = 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
    xx_, yy_, zz_ = qx * qx, qy * qy, qz * qz
    xy_, xz_, yz_ = qx * qy, qx * qz, qy * qz
    wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
    R00 = 1.0 - s_ * (yy_ + zz_)
    R01 = s_ * (xy_ - wz_)
    R02 = s_ * (xz_ + wy_)
    R10 = s_ * (xy_ + wz_)
    R11 = 1.0 - s_ * (xx_ + zz_)
    R12 = s_ * (yz_ - wx_)
    R20 = s_ * (xz_ - wy_)
    R21 = s_ * (yz_ + wx_)
    R22 = 1.0 - s_ * (xx_ + yy_)
    dvx = (R00 * fbx + R01 * fby + R02 * fbz) * minv
    dvy = (R10 * fbx + R11 * fby + R12 * fbz) * minv
    dvz = (R20 * fbx + R21 * fby + R22 * fbz) * minv + c[C_GZ]
    tx_, ty_, tz_ = tbx, tby, tbz
    if c[C_HAS_WALL] != 0.0:
        pex, pey, pez = c[C_PE], c[C_PE + 1], c[C_PE + 2]
        d_ = (
            (px + R00 * pex + R01 * pey + R02 * pez) * c[C_N]
            + (py + R10 * pex + R11 * pey + R12 * pez) * c[C_N + 1]
            + (pz + R20 * pex + R21 * pey + R22 * pez) * c[C_N + 2]
            - c[C_C0]
        )
        if d_ > 0.0:
            cx_ = wy * pez - wz * pey
            cy_ = wz * pex - wx * pez
            cz_ = wx * pey - wy * pex
            vex_ = vx + R00 * cx_ + R01 * cy_ + R02 * cz_
            vey_ = vy + R10 * cx_ + R11 * cy_ + R12 * cz_
            vez_ = vz + R20 * cx_ + R21 * cy_ + R22 * cz_
            Fx_, Fy_, Fz_ = contact_force(d_, vex_, vey_, vez_, c)
            dvx += Fx_ * minv
            dvy += Fy_ * minv
            dvz += Fz_ * minv
            bx_ = R00 * Fx_ + R10 * Fy_ + R20 * Fz_
            by_ = R01 * Fx_ + R11 * Fy_ + R21 * Fz_
            bz_ = R02 * Fx_ + R12 * Fy_ + R22 * Fz_
            tx_ += pey * bz_ - pez * by_
            ty_ += pez * bx_ - pex * bz_
            tz_ += pex * by_ - pey * bx_
    if c[C_HAS_GROUND] != 0.0:
        Gx_, Gy_, Gz_, gx_, gy_, gz_ = _ground_wrench(
            pz, vx, vy, vz, wx, wy, wz, R00, R01, R02, R10, R11, R12, R20, R21, R22, c
        )
        dvx += Gx_ * minv
        dvy += Gy_ * minv
        dvz += Gz_ * minv
        tx_ += gx_
        ty_ += gy_
        tz_ += gz_
    I = C_I
    Lx_ = c[I] * wx + c[I + 1] * wy + c[I + 2] * wz
    Ly_ = c[I + 3] * wx + c[I + 4] * wy + c[I + 5] * wz
    Lz_ = c[I + 6] * wx + c[I + 7] * wy + c[I + 8] * wz
    hx_ = tx_ - (wy * Lz_ - wz * Ly_)
    hy_ = ty_ - (wz * Lx_ - wx * Lz_)
    hz_ = tz_ - (wx * Ly_ - wy * Lx_)
    J = C_J
    dwx = c[J] * hx_ + c[J + 1] * hy_ + c[J + 2] * hz_
    dwy = c[J + 3] * hx_ + c[J + 4] * hy_ + c[J + 5] * hz_
    dwz = c[J + 6] * hx_ + c[J + 7] * hy_ + c[J + 8] * hz_
    dqw = -0.5 * (qx * wx + qy * wy + qz * wz)
    dqx = 0.5 * (qw * wx + qy * wz - qz * wy)
    dqy = 0.5 * (qw * wy - qx * wz + qz * wx)
    dqz = 0.5 * (qw * wz + qx * wy - qy * wx)
    return (vx, vy, vz, dvx, dvy, dvz, dqw, dqx, dqy, dqz, dwx, dwy, dwz)


@njit(cache=True, error_model="numpy")
def rhs(x: Array, u: Array, c: Array, out: Array) -> None:
    """out[:13] = ẋ(x, u) (x: 13 states, u: body wrench [f_B; τ_B])."""
    k = _rhs(
        x[0],
        x[1],
        x[2],
        x[3],
        x[4],
        x[5],
        x[6],
        x[7],
        x[8],
        x[9],
        x[10],
        x[11],
        x[12],
        u[0],
        u[1],
        u[2],
        u[3],
        u[4],
        u[5],
        c,
    )
    for i in range(13):
        out[i] = k[i]


@njit(cache=True, error_model="numpy")
def integrate(x: Array, u: Array, c: Array, n: int) -> None:
    """n classic RK4 steps of c[C_H] on x (13 states, in place) under the held wrench u; the
    quaternion is renormalised after every step."""
    h = c[C_H]
    hh = 0.5 * h
    h6 = h / 6.0
    f0, f1, f2, f3, f4, f5 = u[0], u[1], u[2], u[3], u[4], u[5]
    x0 = (x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9], x[10], x[11], x[12])
    for _ in range(n):
        k1 = _rhs(
            x0[0],
            x0[1],
            x0[2],
            x0[3],
            x0[4],
            x0[5],
            x0[6],
            x0[7],
            x0[8],
            x0[9],
            x0[10],
            x0[11],
            x0[12],
            f0,
            f1,
            f2,
            f3,
            f4,
            f5,
            c,
        )
        k2 = _rhs(
            x0[0] + hh * k1[0],
            x0[1] + hh * k1[1],
            x0[2] + hh * k1[2],
            x0[3] + hh * k1[3],
            x0[4] + hh * k1[4],
            x0[5] + hh * k1[5],
            x0[6] + hh * k1[6],
            x0[7] + hh * k1[7],
            x0[8] + hh * k1[8],
            x0[9] + hh * k1[9],
            x0[10] + hh * k1[10],
            x0[11] + hh * k1[11],
            x0[12] + hh * k1[12],
            f0,
            f1,
            f2,
            f3,
            f4,
            f5,
            c,
        )
        k3 = _rhs(
            x0[0] + hh * k2[0],
            x0[1] + hh * k2[1],
            x0[2] + hh * k2[2],
            x0[3] + hh * k2[3],
            x0[4] + hh * k2[4],
            x0[5] + hh * k2[5],
            x0[6] + hh * k2[6],
            x0[7] + hh * k2[7],
            x0[8] + hh * k2[8],
            x0[9] + hh * k2[9],
            x0[10] + hh * k2[10],
            x0[11] + hh * k2[11],
            x0[12] + hh * k2[12],
            f0,
            f1,
            f2,
            f3,
            f4,
            f5,
            c,
        )
        k4 = _rhs(
            x0[0] + h * k3[0],
            x0[1] + h * k3[1],
            x0[2] + h * k3[2],
            x0[3] + h * k3[3],
            x0[4] + h * k3[4],
            x0[5] + h * k3[5],
            x0[6] + h * k3[6],
            x0[7] + h * k3[7],
            x0[8] + h * k3[8],
            x0[9] + h * k3[9],
            x0[10] + h * k3[10],
            x0[11] + h * k3[11],
            x0[12] + h * k3[12],
            f0,
            f1,
            f2,
            f3,
            f4,
            f5,
            c,
        )
        y = (
            x0[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
            x0[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
            x0[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
            x0[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
            x0[4] + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
            x0[5] + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
            x0[6] + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6]),
            x0[7] + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7]),
            x0[8] + h6 * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8]),
            x0[9] + h6 * (k1[9] + 2.0 * (k2[9] + k3[9]) + k4[9]),
            x0[10] + h6 * (k1[10] + 2.0 * (k2[10] + k3[10]) + k4[10]),
            x0[11] + h6 * (k1[11] + 2.0 * (k2[11] + k3[11]) + k4[11]),
            x0[12] + h6 * (k1[12] + 2.0 * (k2[12] + k3[12]) + k4[12]),
        )
        r_ = 1.0 / math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
        x0 = (
            y[0],
            y[1],
            y[2],
            y[3],
            y[4],
            y[5],
            y[6] * r_,
            y[7] * r_,
            y[8] * r_,
            y[9] * r_,
            y[10],
            y[11],
            y[12],
        )
    for i in range(13):
        x[i] = x0[i]


@njit(cache=True, error_model="numpy")
def _contact_at(x: Array, c: Array) -> tuple[float, float, float, float]:
    """(penetration d, force of the wall on the robot (W)) at the state x (unit q)."""
    if c[C_HAS_WALL] == 0.0:
        return -math.inf, 0.0, 0.0, 0.0
    px, py, pz, vx, vy, vz = x[0], x[1], x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, wx, wy, wz = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    pex, pey, pez = c[C_PE], c[C_PE + 1], c[C_PE + 2]
    R00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    R01 = 2.0 * (qx * qy - qw * qz)
    R02 = 2.0 * (qx * qz + qw * qy)
    R10 = 2.0 * (qx * qy + qw * qz)
    R11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    R12 = 2.0 * (qy * qz - qw * qx)
    R20 = 2.0 * (qx * qz - qw * qy)
    R21 = 2.0 * (qy * qz + qw * qx)
    R22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    d = (
        (px + R00 * pex + R01 * pey + R02 * pez) * c[C_N]
        + (py + R10 * pex + R11 * pey + R12 * pez) * c[C_N + 1]
        + (pz + R20 * pex + R21 * pey + R22 * pez) * c[C_N + 2]
        - c[C_C0]
    )
    if not d > 0.0:
        return d, 0.0, 0.0, 0.0
    cx, cy, cz = wy * pez - wz * pey, wz * pex - wx * pez, wx * pey - wy * pex
    Fx, Fy, Fz = contact_force(
        d,
        vx + R00 * cx + R01 * cy + R02 * cz,
        vy + R10 * cx + R11 * cy + R12 * cz,
        vz + R20 * cx + R21 * cy + R22 * cz,
        c,
    )
    return d, Fx, Fy, Fz


@njit(cache=True, error_model="numpy")
def _advance(work: Array, w_in: Array, mode: int, nsub: int, c: Array, truth: Array) -> None:
    """Set the held wrench (``mode``: U_FROM_OMEGA, U_FROM_OMEGA2 or U_KEEP, from ``w_in``), run
    ``nsub`` RK4 steps on work[:13], then fill ``truth`` (N_TRUTH) at the new state: x, ω,
    accelerations, penetration, contact force and wrench, body wrench."""
    if mode != U_KEEP:
        for i in range(6):
            if mode == U_FROM_OMEGA:
                work[W_OMEGA + i] = w_in[i]
            else:
                work[W_OMEGA + i] = math.sqrt(w_in[i])
        for i in range(6):
            s = 0.0
            for j in range(6):
                wj = w_in[j] * w_in[j] if mode == U_FROM_OMEGA else w_in[j]
                if j == 0:
                    s = c[C_G + 6 * i] * wj
                else:
                    s = s + c[C_G + 6 * i + j] * wj
            work[W_U + i] = s
    if nsub > 0:
        integrate(work[:13], work[W_U : W_U + 6], c, nsub)
    for i in range(13):
        truth[T_X + i] = work[i]
        truth[T_STATE + i] = work[i]
    for i in range(6):
        truth[T_OMEGA + i] = work[W_OMEGA + i]
        truth[T_STATE + 13 + i] = work[W_OMEGA + i]
        truth[T_U + i] = work[W_U + i]
    k = _rhs(
        work[0],
        work[1],
        work[2],
        work[3],
        work[4],
        work[5],
        work[6],
        work[7],
        work[8],
        work[9],
        work[10],
        work[11],
        work[12],
        work[W_U],
        work[W_U + 1],
        work[W_U + 2],
        work[W_U + 3],
        work[W_U + 4],
        work[W_U + 5],
        c,
    )
    for i in range(3):
        truth[T_ACC + i] = k[3 + i]
        truth[T_WDOT + i] = k[10 + i]
    d, Fx, Fy, Fz = _contact_at(work, c)
    truth[T_DEPTH] = d
    truth[T_F] = Fx
    truth[T_F + 1] = Fy
    truth[T_F + 2] = Fz
    for i in range(6):
        truth[T_WC + i] = 0.0
    if d > 0.0:
        ex, ey, ez = -Fx, -Fy, -Fz  # applied to the environment
        R = C_R_CW
        truth[T_WC] = c[R] * ex + c[R + 1] * ey + c[R + 2] * ez
        truth[T_WC + 1] = c[R + 3] * ex + c[R + 4] * ey + c[R + 5] * ez
        truth[T_WC + 2] = c[R + 6] * ex + c[R + 7] * ey + c[R + 8] * ez


# ------------------------------------------------------------------------------- motors

# motor constants (float64 array): speed limits, and per step length: e^{−Δt/τ}, ω² rate bounds
M_LO = 0
M_HI = 1
M_DECAY = 2  # first order only
M_DW2_MIN = 3  # (rad/s)² per step, < 0
M_DW2_MAX = 4  # (rad/s)² per step, > 0
N_MOTOR = 5
MOTOR_IDEAL = 0
MOTOR_FIRST_ORDER = 1


@njit(cache=True, error_model="numpy")
def _clipped(c: float, lo: float, hi: float) -> tuple[float, bool]:
    """The command within [lo, hi] (NaN: lo, holding the idle speed rather than propagating
    NaN) and whether a limit was active."""
    if c < lo:
        return lo, True
    if c > hi:
        return hi, True
    if c != c:
        return lo, True
    return c, False


@njit(cache=True, error_model="numpy")
def ideal_motors(omega: Array, cmd: Array, m: Array) -> bool:
    """omega[:] = clip(cmd, lo, hi) (NaN: lo); True if a limit was active."""
    lo, hi = m[M_LO], m[M_HI]
    sat = False
    for i in range(6):
        c, s = _clipped(cmd[i], lo, hi)
        sat = sat or s
        omega[i] = c
    return sat


@njit(cache=True, error_model="numpy")
def first_order_motors(omega: Array, cmd: Array, m: Array) -> bool:
    """One step of the rate-limited first-order lag on omega (in place); True if a speed or
    rate limit was active."""
    lo, hi, decay = m[M_LO], m[M_HI], m[M_DECAY]
    dmin, dmax = m[M_DW2_MIN], m[M_DW2_MAX]
    sat = False
    for i in range(6):
        c, s = _clipped(cmd[i], lo, hi)
        sat = sat or s
        wi = omega[i]
        wn = c + (wi - c) * decay
        w2 = wi * wi
        d2 = wn * wn - w2
        if d2 > dmax:
            wn, sat = math.sqrt(w2 + dmax), True
        elif d2 < dmin:
            v = w2 + dmin
            if 0.0 > v:
                v = 0.0
            wn, sat = math.sqrt(v), True
        omega[i] = wn
    return sat


@njit(cache=True, error_model="numpy")
def advance(store: Array, w_in: Array, mode: int, nsub: int, truth: Array) -> None:
    """:func:`_advance` on a plant store (P_* layout)."""
    _advance(store[P_WORK : P_WORK + N_WORK], w_in, mode, nsub, store[:N_CONSTS], truth)


@njit(cache=True, error_model="numpy")
def advance_motors(store: Array, cmd: Array, kind: int, nsub: int, truth: Array) -> bool:
    """Step the store's motor model (``kind``: MOTOR_IDEAL or MOTOR_FIRST_ORDER) under ``cmd``,
    then :func:`advance` with the new speeds, in one call; returns the motors' saturation flag."""
    omega = store[P_MOTOR_W : P_MOTOR_W + 6]
    m = store[P_MOTOR_M : P_MOTOR_M + N_MOTOR]
    if kind == MOTOR_IDEAL:
        sat = ideal_motors(omega, cmd, m)
    else:
        sat = first_order_motors(omega, cmd, m)
    _advance(store[P_WORK : P_WORK + N_WORK], omega, U_FROM_OMEGA, nsub, store[:N_CONSTS], truth)
    return sat
