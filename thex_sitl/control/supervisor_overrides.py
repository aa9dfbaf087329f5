"""What the safety supervisor puts in place of the task's reference or the controller's inputs.

Reference overrides (see :mod:`thex_sitl.control.supervisor`, 4.): the :class:`Retreat` away from
the wall, the blend back to the task (:func:`blend_toward`) and the wall guard's clamp
(:func:`clamp_to_wall`). Predictions of a lost channel group (3.): attitude integrated with the
gyro (:func:`integrate_quat`), the gyro from two attitudes (:func:`gyro_from_quats`), and the
pose-safe hover allocation (:func:`hover_speeds`). Plain float code in a fixed order: the
supervisor's results are reproducible bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from thex_sitl.control.reference import Reference
from thex_sitl.model.so3 import Array, quat_to_rot


class Retreat:
    """A retreat along −n started at t0 from p0 (the attitude reference R of that instant)."""

    __slots__ = ("R", "n", "p0", "reason", "t0")

    def __init__(self, reason: str, t0: float, p0: Array, R: Array, n: Array) -> None:
        self.reason = reason
        self.t0 = t0
        self.p0 = p0.copy()
        self.R = R.copy()
        self.n = n.copy()

    def position(self, t: float, speed_m_s: float, distance_m: float) -> Array:
        """p(t) = p₀ − n·min(v_r (t − t₀), d_r)."""
        s = min(speed_m_s * (t - self.t0), distance_m)
        p: Array = self.p0 - self.n * s
        return p

    def reference(self, ref: Reference, t: float, speed_m_s: float, distance_m: float) -> Reference:
        """The retreat's reference at t: v = −n v_r while moving, the trigger's attitude with
        zero rates, zero wrench, no contact."""
        moving = speed_m_s * (t - self.t0) < distance_m
        z = np.zeros(3)
        return replace(
            ref,
            p_W=self.position(t, speed_m_s, distance_m),
            v_W=-self.n * speed_m_s if moving else z,
            a_W=z,
            j_W=z,
            R_WB_ref=self.R,
            w_B_ref=z,
            wdot_B_ref=z,
            wddot_B_ref=z,
            wrench_C=np.zeros(6),
            wrench_dot_C=np.zeros(6),
            contact=False,
        )


def blend_toward(ref: Reference, e: Array, speed_m_s: float, dt: float) -> tuple[Reference, Array | None]:
    """Task reference plus an offset e shrinking at speed_m_s (|ė| = that speed), and the next
    period's offset (None: blended away, the task's reference as it is)."""
    ne = math.sqrt(float(e @ e))
    step = speed_m_s * dt
    if ne <= step:
        return ref, None
    e_dot = e * (-speed_m_s / ne)
    return replace(ref, p_W=ref.p_W + e, v_W=ref.v_W + e_dot), e * (1.0 - step / ne)


def clamp_to_wall(ref: Reference, n: Array, depth_m: float, guard_m: float) -> Reference:
    """A reference whose tip is depth_m past the wall plane (normal n into the wall) moved back to
    guard_m past it, with the into-wall components of v, a, j removed."""
    out: dict[str, Any] = {"p_W": ref.p_W - n * (depth_m - guard_m)}
    for name in ("v_W", "a_W", "j_W"):
        x = getattr(ref, name)
        xn = float(x @ n)
        out[name] = x - n * xn if xn > 0.0 else x
    return replace(ref, **out)


def hover_speeds(q: Array, G: Array, thrust_N: float, w2_min: float, w2_max: float) -> Array:
    """Rotor speeds of the hover allocation at attitude q: thrust_N up in W, zero torque."""
    R = quat_to_rot(q)
    Gv = G.copy()
    Gv[:3] = R @ G[:3]
    rhs = np.array([0.0, 0.0, thrust_N, 0, 0, 0])
    w2 = np.linalg.solve(Gv, rhs)
    om: Array = np.sqrt(np.clip(w2, w2_min, w2_max))
    return om


def integrate_quat(q: Array, w: Array, dt: float) -> Array:
    """q ⊗ exp(½ w dt) to first order, renormalised."""
    qw, qx, qy, qz = q.tolist()
    hx, hy, hz = (0.5 * dt * float(c) for c in w)
    out = np.array(
        [
            qw - qx * hx - qy * hy - qz * hz,
            qx + qw * hx + qy * hz - qz * hy,
            qy + qw * hy - qx * hz + qz * hx,
            qz + qw * hz + qx * hy - qy * hx,
        ]
    )
    return out / math.sqrt(float(out @ out))


def gyro_from_quats(q0: Array, q1: Array, dt: float) -> Array:
    """Body rate that turns q0 into q1 in dt: 2 vec(q0* ⊗ q1) / dt (sign-consistent)."""
    aw, ax, ay, az = q0.tolist()
    bw, bx, by, bz = q1.tolist()
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - ax * bw - ay * bz + az * by
    y = aw * by + ax * bz - ay * bw - az * bx
    z = aw * bz - ax * by + ay * bx - az * bw
    s = 2.0 / dt if w >= 0 else -2.0 / dt
    return np.array([x * s, y * s, z * s])
