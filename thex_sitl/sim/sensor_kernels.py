"""Compiled (numba) kernels of the sensor suite: true signals of one sample from the plant's
truth vector (:data:`thex_sitl.sim.plant_kernels.T_*` layout), the noise and bias of every
channel, the FT sensor's frame and range. Written as :mod:`thex_sitl.sim.plant_kernels` is
(scalar code in a fixed expression order, no fastmath, error_model="numpy"): IEEE-identical to
the plain float code it replaced.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from thex_sitl.model.so3 import Array
from thex_sitl.sim.plant_kernels import GZ_W, T_ACC, T_OMEGA, T_WC, T_WDOT

# sensor constants (float64 array), offsets
S_STD = 0  # per-channel σ of the 30-entry noise block
S_BIAS = 30  # per-channel bias (30)
S_R_FT_B = 60  # R_B_ftᵀ (body -> sensor), 9 row-major
S_M_FT = 69  # R_B_ftᵀ (p_ee − p_ft)^, 9 row-major
S_FT_RANGE = 78  # ±range per FT axis (6)
S_R_WC = 84  # R_WC of the wall the contact wrench is expressed in, 9 row-major
S_HAS_WALL = 93  # 1.0 if that wall is known
S_ATT_NOISY = 94  # 1.0 if the attitude channel has noise or bias
S_FT = 95  # 1.0 if an FT sample is produced
S_Z = 96  # the block of 30 standard normals of the current sample (drawn in place)
N_SENSOR = 126

# measurement buffer: p 0:3, v 3:6, q 6:10, gyro 10:13, accel 13:16, ω 16:22, ft 22:28, ω̇ 28:31
N_MEAS = 31


@njit(cache=True, error_model="numpy")
def _ft_true(R: tuple[float, ...], w: Array, o: int, s: Array, out: Array) -> int:
    """out[0:6] = noise-free FT wrench in the sensor frame from the contact wrench w[o:o+6] (C),
    R = R_WB row-major; returns 0, or -1 if the wrench is non-zero and no wall is known."""
    for i in range(6):
        out[i] = 0.0
    nz = False
    for i in range(6):
        if w[o + i] != 0.0:
            nz = True
    if not nz:
        return 0
    if s[S_HAS_WALL] == 0.0:
        return -1
    W = S_R_WC
    # A = Rᵀ R_WC (C -> B)
    A = (
        R[0] * s[W] + R[3] * s[W + 3] + R[6] * s[W + 6],
        R[0] * s[W + 1] + R[3] * s[W + 4] + R[6] * s[W + 7],
        R[0] * s[W + 2] + R[3] * s[W + 5] + R[6] * s[W + 8],
        R[1] * s[W] + R[4] * s[W + 3] + R[7] * s[W + 6],
        R[1] * s[W + 1] + R[4] * s[W + 4] + R[7] * s[W + 7],
        R[1] * s[W + 2] + R[4] * s[W + 5] + R[7] * s[W + 8],
        R[2] * s[W] + R[5] * s[W + 3] + R[8] * s[W + 6],
        R[2] * s[W + 1] + R[5] * s[W + 4] + R[8] * s[W + 7],
        R[2] * s[W + 2] + R[5] * s[W + 5] + R[8] * s[W + 8],
    )
    fB0 = A[0] * w[o] + A[1] * w[o + 1] + A[2] * w[o + 2]
    fB1 = A[3] * w[o] + A[4] * w[o + 1] + A[5] * w[o + 2]
    fB2 = A[6] * w[o] + A[7] * w[o + 1] + A[8] * w[o + 2]
    mB0 = A[0] * w[o + 3] + A[1] * w[o + 4] + A[2] * w[o + 5]
    mB1 = A[3] * w[o + 3] + A[4] * w[o + 4] + A[5] * w[o + 5]
    mB2 = A[6] * w[o + 3] + A[7] * w[o + 4] + A[8] * w[o + 5]
    F, M = S_R_FT_B, S_M_FT
    for i in range(3):
        out[i] = s[F + 3 * i] * fB0 + s[F + 3 * i + 1] * fB1 + s[F + 3 * i + 2] * fB2
        out[3 + i] = (s[M + 3 * i] * fB0 + s[M + 3 * i + 1] * fB1 + s[M + 3 * i + 2] * fB2) + (
            s[F + 3 * i] * mB0 + s[F + 3 * i + 1] * mB1 + s[F + 3 * i + 2] * mB2
        )
    return 0


@njit(cache=True, error_model="numpy")
def _rot(qw: float, qx: float, qy: float, qz: float) -> tuple[float, ...]:
    """R_WB (row-major) of a unit quaternion."""
    return (
        1.0 - 2.0 * (qy * qy + qz * qz),
        2.0 * (qx * qy - qw * qz),
        2.0 * (qx * qz + qw * qy),
        2.0 * (qx * qy + qw * qz),
        1.0 - 2.0 * (qx * qx + qz * qz),
        2.0 * (qy * qz - qw * qx),
        2.0 * (qx * qz - qw * qy),
        2.0 * (qy * qz + qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    )


@njit(cache=True, error_model="numpy")
def rot_into(q: Array, out: Array) -> None:
    """out (3, 3) = R_WB(q), q unit (w, x, y, z)."""
    R = _rot(q[0], q[1], q[2], q[3])
    for i in range(3):
        for j in range(3):
            out[i, j] = R[3 * i + j]


@njit(cache=True, error_model="numpy")
def ft_true(R_WB: Array, w_C: Array, s: Array, out: Array) -> int:
    """out (6,) = noise-free, unsaturated FT wrench from the contact wrench w_C (see _ft_true)."""
    R = (
        R_WB[0, 0],
        R_WB[0, 1],
        R_WB[0, 2],
        R_WB[1, 0],
        R_WB[1, 1],
        R_WB[1, 2],
        R_WB[2, 0],
        R_WB[2, 1],
        R_WB[2, 2],
    )
    return _ft_true(R, w_C, 0, s, out)


@njit(cache=True, error_model="numpy")
def sense(truth: Array, s: Array, out: Array) -> int:
    """One sample into out (N_MEAS) from a truth vector (T_* layout) and the block of 30 standard
    normals z = s[S_Z:S_Z + 30]: e = σ z + bias added per channel, attitude as q ⊗ exp(δθ), FT
    clipped to its range after the noise. Returns 0, or -1 if a contact wrench is reported but
    no wall is known."""
    e = np.empty(30)
    for i in range(30):
        e[i] = s[S_STD + i] * s[S_Z + i] + s[S_BIAS + i]
    qw, qx, qy, qz = truth[6], truth[7], truth[8], truth[9]
    R = _rot(qw, qx, qy, qz)
    for i in range(3):
        out[i] = truth[i] + e[i]
        out[3 + i] = truth[3 + i] + e[3 + i]
        out[10 + i] = truth[10 + i] + e[9 + i]
        out[28 + i] = truth[T_WDOT + i] + e[27 + i]
    for i in range(6):
        out[16 + i] = truth[T_OMEGA + i] + e[15 + i]
    # accel_B = Rᵀ (a_W − g_W): specific force
    ax = truth[T_ACC] - 0.0
    ay = truth[T_ACC + 1] - 0.0
    az = truth[T_ACC + 2] - GZ_W
    for i in range(3):
        out[13 + i] = (R[i] * ax + R[3 + i] * ay + R[6 + i] * az) + e[12 + i]
    out[6], out[7], out[8], out[9] = qw, qx, qy, qz
    if s[S_ATT_NOISY] != 0.0:
        tx, ty, tz = e[6], e[7], e[8]
        th = math.sqrt(tx * tx + ty * ty + tz * tz)
        if th != 0.0:
            cb, sb = math.cos(0.5 * th), math.sin(0.5 * th) / th
            bw, bx, by, bz = cb, sb * tx, sb * ty, sb * tz
            ow = qw * bw - qx * bx - qy * by - qz * bz
            ox = qw * bx + qx * bw + qy * bz - qz * by
            oy = qw * by - qx * bz + qy * bw + qz * bx
            oz = qw * bz + qx * by - qy * bx + qz * bw
            nrm = math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
            out[6], out[7], out[8], out[9] = ow / nrm, ox / nrm, oy / nrm, oz / nrm
    status = 0
    if s[S_FT] != 0.0:
        status = _ft_true(R, truth, T_WC, s, out[22:28])
        for i in range(6):
            v = out[22 + i] + e[21 + i]
            r = s[S_FT_RANGE + i]
            if v < -r:
                v = -r
            elif v > r:
                v = r
            out[22 + i] = v
    return status
