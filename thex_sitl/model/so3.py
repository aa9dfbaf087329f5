"""Rotations: hat/vee, quaternions (w, x, y, z; Hamilton; q_WB rotates body vectors into world),
rotation matrices, and the attitude error used by the feedback laws.

Notation: ``R`` is R_WB (body -> world), ``w_B`` a body angular rate, ``Rdot = R @ hat(w_B)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def hat(v: Array) -> Array:
    """Skew-symmetric matrix with ``hat(a) @ b == cross(a, b)`` (thesis eq. 50)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def vee(S: Array) -> Array:
    """Inverse of :func:`hat` for the skew part of ``S``."""
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) * 0.5


def quat_to_rot(q: Array) -> Array:
    """R_WB from a unit quaternion q_WB = (w, x, y, z)."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    return np.array(
        (
            (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)),
            (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)),
            (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)),
        )
    )


def rot_to_quat(R: Array) -> Array:
    """Unit quaternion (w, x, y, z), w >= 0, from a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product a ⊗ b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_derivative(q: Array, w_B: Array) -> Array:
    """dq/dt for body rates: q̇ = ½ q ⊗ (0, w_B)."""
    return 0.5 * quat_mul(q, np.array([0.0, w_B[0], w_B[1], w_B[2]]))


def expm_so3(phi: Array) -> Array:
    """Rotation matrix exp(hat(phi)) (Rodrigues)."""
    th = float(np.linalg.norm(phi))
    K = hat(phi)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * K @ K


def log_so3(R: Array) -> Array:
    """Rotation vector phi with exp(hat(phi)) = R, |phi| <= pi."""
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    th = math.acos(c)
    if th < 1e-8:
        return 0.5 * vee(R - R.T)
    if th > math.pi - 1e-6:
        # Near pi: axis from the symmetric part.
        A = 0.5 * (R + np.eye(3))
        axis = A[:, int(np.argmax(np.diag(A)))]
        axis = axis / np.linalg.norm(axis)
        return th * axis
    return th / (2 * math.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def rpy_to_rot(rpy: Array) -> Array:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (ZYX Tait-Bryan, radians)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rot_to_rpy(R: Array) -> Array:
    """(roll, pitch, yaw) in radians of R = Rz Ry Rx."""
    return np.array(
        [
            math.atan2(R[2, 1], R[2, 2]),
            math.asin(max(-1.0, min(1.0, -R[2, 0]))),
            math.atan2(R[1, 0], R[0, 0]),
        ]
    )


def vmap(R_ref: Array, R_meas: Array) -> Array:
    """Attitude error of eqs. 15/42, in the body frame, pointing from R_meas towards R_ref.

    ``vmap(R_ref, R) = ½ (Rᵀ R_ref − R_refᵀ R)^∨ = −e_R`` with e_R of Lee, Leok & McClamroch (2010).
    For small errors it equals log(Rᵀ R_ref)^∨, so ``+K_R vmap`` is a restoring feedback.
    """
    return skew_part(R_meas.T @ R_ref)


def skew_part(E: Array) -> Array:
    """½ (E − Eᵀ)^∨; ``vmap(R_ref, R) == skew_part(Rᵀ R_ref)``."""
    return np.array((E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1])) * 0.5


def cross3(a: Array, b: Array) -> Array:
    """a × b for 3-vectors; np.cross costs ~10 µs on tiny arrays, this ~1 µs (hot paths)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))
