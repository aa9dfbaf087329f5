"""The safety supervisor's compiled per-period checks and the record they work on.

:class:`~thex_sitl.control.supervisor.SafetySupervisor` (its module docstring describes the
behaviour) keeps its limits and state in one record of :data:`SUPERVISOR_DTYPE`, fields named like
the quantities they hold. Every field is a float64, so the record's memory is also one C-contiguous
float64 array: the kernels take that array (numba's fast dispatch, one argument) and address a
field by its slot, ``buf[F.age + g]`` (:data:`F`: field name -> index in the float64 view,
computed from the dtype; numba folds it into a constant). Passing the structured array itself
(its dispatch) or viewing the buffer as the record inside a kernel (``buf.view(dtype)``) each
cost about 1 µs per call (measured), hence the slots.

:func:`period_kernel` validates every channel group, ages the groups and checks the measured and
the reference tip against the wall, returning one packed code (0 on the nominal path; bit layout
below); :func:`guard_kernel` guards the output. Explicit signatures: C-contiguous writable arrays
match exactly (the fast dispatch); read-only or strided float64 arrays convert to the second
signature; anything else raises TypeError and the caller converts it first. Arithmetic is plain
float code in a fixed order (no fastmath), so results are reproducible bit for bit.
"""

from __future__ import annotations

import math
from collections import namedtuple
from enum import IntFlag
from typing import Any

import numpy as np
from numba import njit, types

from thex_sitl.model.so3 import Array

GROUPS = ("pose", "imu", "ft", "esc")
TIERS = ("ok", "hold", "degraded", "safe")
# Group indices (GROUPS order) and tiers (TIERS order).
POSE, IMU, FT, ESC = 0, 1, 2, 3
OK, HOLD, DEGRADED, SAFE = 0, 1, 2, 3


class FaultFlag(IntFlag):
    """Bits of :attr:`SafetySupervisor.fault_flags` (one period)."""

    NONE = 0
    POSE_HOLD = 1 << 0
    POSE_DEGRADED = 1 << 1
    POSE_SAFE = 1 << 2
    IMU_HOLD = 1 << 3
    IMU_DEGRADED = 1 << 4
    IMU_SAFE = 1 << 5
    FT_HOLD = 1 << 6
    FT_DEGRADED = 1 << 7
    FT_SAFE = 1 << 8
    ESC_STALE = 1 << 9
    SAMPLE_REJECTED = 1 << 10  # the whole sample (timestamp) was rejected this period
    CHANNEL_REJECTED = 1 << 11  # at least one group was rejected this period
    RETREAT = 1 << 12
    CONTACT_LOST = 1 << 13
    WALL_GUARD = 1 << 14  # the reference was clamped by the wall guard
    BLEND = 1 << 15
    SAFE_HOVER = 1 << 16
    QP_FALLBACK = 1 << 17
    QP_OVER_BUDGET = 1 << 18
    MOTOR_SATURATED = 1 << 19
    OUTPUT_CLAMPED = 1 << 20


# The tier flags as the kernel sets them: hold, degraded, safe of group g are bits 3 g + tier − 1
# (pose, imu, ft); esc has one bit for every tier above ok.
_TIER_FLAGS_PER_GROUP = 3
_ESC_STALE = int(FaultFlag.ESC_STALE)

# -- arrival gate: one bit per group that arrived this period (bit = 1 << group index) ----------
GATE_POSE, GATE_IMU, GATE_FT, GATE_ESC = 1 << POSE, 1 << IMU, 1 << FT, 1 << ESC
GATE_WDOT = 1 << 4  # a wdot sample came
GATE = {"pose": GATE_POSE, "imu": GATE_IMU, "ft": GATE_FT, "esc": GATE_ESC}

# -- reason codes per group (index = code), as counted in ``rejected`` ----------------------------
MALFORMED, NONFINITE = 1, 2  # every group
P_OUT_OF_RANGE, V_OUT_OF_RANGE, Q_NORM = 3, 4, 5  # pose
GYRO_OUT_OF_RANGE, ACCEL_OUT_OF_RANGE = 3, 4  # imu
ESC_OUT_OF_RANGE = 3
FT_OUT_OF_RANGE, FT_SATURATED = 3, 4
POSE_REASONS = ("", "malformed", "nonfinite", "p_out_of_range", "v_out_of_range", "q_norm")
IMU_REASONS = ("", "malformed", "nonfinite", "gyro_out_of_range", "accel_out_of_range")
ESC_REASONS = ("", "malformed", "nonfinite", "out_of_range")
FT_REASONS = ("", "malformed", "nonfinite", "out_of_range", "saturated")

# -- the packed code of period_kernel ------------------------------------------------------------
# bits 0-15: the reason codes, 4 bits per group, in this order (not GROUPS'):
REASON_BITS = 4
REASON_MASK = (1 << REASON_BITS) - 1
SHIFT_POSE, SHIFT_IMU, SHIFT_ESC, SHIFT_FT = 0, 4, 8, 12
REASONS_ALL = (1 << 16) - 1  # any group rejected
CODE_WDOT_INVALID = 1 << 16
CODE_RENORM = 1 << 17  # accepted quaternion not unit within 1e-12: renormalise
CODE_OVERRUN = 1 << 18  # measured tip more than overrun_m past the wall plane
CODE_GUARD = 1 << 19  # the task reference's tip more than wall_guard_m past the wall plane
SHIFT_TIER_CHANGED = 20  # + group index: that group's tier changed this period
TIER_CHANGED_ALL = 0xF << SHIFT_TIER_CHANGED
SHIFT_TIERS = 24  # + 2 × group index: the group's tier, 2 bits each
TIER_MASK = 3
SHIFT_FLAGS = 32  # the tier FaultFlag bits (0-9)

# -- guard_kernel's result ---------------------------------------------------------------------
OUT_NONFINITE = 1  # non-finite command: the last one sent is kept
OUT_CHANGED = 2  # the guard changed the command
OUT_AT_BOUND = 4  # a speed at a bound (within 1e-4)

_f8 = np.float64
#: Limits (written once, the wall's plane when the wall changes), then the state (reset).
LIMITS_FIELDS: list[tuple[str, Any] | tuple[str, Any, int]] = [
    ("p_max2", _f8),  # squared limits of |p|, |v|
    ("v_max2", _f8),
    ("quat_tol", _f8),
    ("gyro_max2", _f8),
    ("accel_max2", _f8),
    ("esc_hi", _f8),  # ESC speeds must lie in [0, esc_hi]
    ("ft_out", _f8, 6),  # per FT axis: out of range above,
    ("ft_sat", _f8, 6),  # saturated at or above
    ("dt", _f8),  # control period, s
    ("hold", _f8),  # tier hold up to this age (periods), degraded up to safe
    ("safe", _f8),
    ("overrun", _f8),  # measured tip past the wall plane that triggers a retreat, m
    ("guard", _f8),  # reference tip past the wall plane that the wall guard allows, m
    ("p_ee", _f8, 3),  # tip in B, m
    ("wall_point", _f8, 3),  # the wall's plane, when known
    ("wall_normal", _f8, 3),
    ("has_wall", _f8),  # 0/1
    # output guard
    ("om_min", _f8),
    ("om_max", _f8),
    ("w2_min", _f8),
    ("w2_max", _f8),
    ("rate_lo", _f8),  # d(ω²) limits per period
    ("rate_hi", _f8),
    ("rate_lo_tol", _f8),  # ... with the check's slack
    ("rate_hi_tol", _f8),
    ("sat_hi", _f8),  # a speed at or beyond these is at a bound
    ("sat_lo", _f8),
    ("jerk", _f8),  # 1: jerk level (rate-limit the command)
]
STATE_FIELDS: list[tuple[str, Any] | tuple[str, Any, int]] = [
    ("clock", _f8),  # this period's supervisor clock, s
    ("t_good", _f8, 4),  # per group: clock of its last good sample (NaN: none yet)
    ("q_norm", _f8),  # norm of the accepted quaternion
    ("age", _f8, 4),  # per group: periods since good,
    ("tier", _f8, 4),  # tier,
    ("ok_run", _f8, 4),  # ok periods in a row
    ("sent", _f8, 6),  # the last command sent, rad/s
    # The state the controller's measurement is built from: copies of the last good values
    # (written by the kernel, so an input array reused by its producer cannot change them), or
    # predictions.
    ("p", _f8, 3),
    ("v", _f8, 3),
    ("q", _f8, 4),
    ("gyro", _f8, 3),
    ("accel", _f8, 3),
    ("ft", _f8, 6),
    ("q_prev", _f8, 4),  # the good quaternion of the previous period, when q_prev_ok
    ("q_prev_ok", _f8),  # flags (0/1)
    ("pose_last", _f8),
    ("has_ft", _f8),
]
SUPERVISOR_DTYPE = np.dtype(LIMITS_FIELDS + STATE_FIELDS)
#: float64 slots of the record (its flat view) and where the state starts in it.
N_SLOTS = SUPERVISOR_DTYPE.itemsize // 8
STATE_START = SUPERVISOR_DTYPE.fields["clock"][1] // 8  # type: ignore[index]


def slot(name: str) -> int:
    """Index of a scalar field (or a sub-array's first element) in the flat float64 view."""
    return int(SUPERVISOR_DTYPE.fields[name][1]) // 8  # type: ignore[index]


#: The slot of every field (``F.age + g``: group g's age), a constant inside the kernels.
_Slots = namedtuple("_Slots", SUPERVISOR_DTYPE.names or ())  # type: ignore[misc]
F: Any = _Slots(*(slot(name) for name in SUPERVISOR_DTYPE.names or ()))


def new_record() -> tuple[np.ndarray[Any, np.dtype[np.void]], Array]:
    """A zeroed record (a one-element array of SUPERVISOR_DTYPE) and its flat float64 view."""
    rec = np.zeros(1, dtype=SUPERVISOR_DTYPE)
    return rec, rec.view(np.float64)


_VEC_ANY = types.Array(types.float64, 1, "A", readonly=True)
_MAT_ANY = types.Array(types.float64, 2, "A", readonly=True)
_BUF = types.float64[::1]


@njit(cache=True)
def _sum_squares(x: Array) -> float:
    total = 0.0  # in order, like the Python float loop: inf/NaN propagate
    for i in range(x.shape[0]):
        total += x[i] * x[i]
    return total


@njit(cache=True)
def _depth(p: Array, r0: float, r1: float, r2: float, buf: Array) -> float:
    """Signed penetration of p + r along the wall normal (> 0: inside the wall)."""
    wp, wn = F.wall_point, F.wall_normal
    return (((p[0] + r0) - buf[wp]) * buf[wn] + ((p[1] + r1) - buf[wp + 1]) * buf[wn + 1]) + (
        (p[2] + r2) - buf[wp + 2]
    ) * buf[wn + 2]


@njit(cache=True)
def tip_depth_q(p: Array, q: Array, nq: float, buf: Array) -> float:
    """Penetration of the tip p + R(q/nq) p_ee (rotation by the unit quaternion (w, x, y, z))."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if nq != 1.0:
        w, x, y, z = w / nq, x / nq, y / nq, z / nq
    vx, vy, vz = buf[F.p_ee], buf[F.p_ee + 1], buf[F.p_ee + 2]
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return _depth(
        p, vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx, buf
    )


@njit(cache=True)
def _tip_depth_R(p: Array, R: Array, buf: Array) -> float:
    """Penetration of the tip p + R p_ee."""
    if p.shape[0] != 3 or R.shape[0] != 3 or R.shape[1] != 3:
        raise ValueError("reference p_W and R_WB_ref must have shapes (3,) and (3, 3)")
    e0, e1, e2 = buf[F.p_ee], buf[F.p_ee + 1], buf[F.p_ee + 2]
    return _depth(
        p,
        R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2,
        R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2,
        R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2,
        buf,
    )


@njit(cache=True, inline="always")
def _check_pose(p: Array, v: Array, q: Array, buf: Array) -> int:
    """Reason code of the pose group (0 = good), | CODE_RENORM; the accepted norm in q_norm."""
    if p.shape[0] != 3 or v.shape[0] != 3 or q.shape[0] != 4:
        return MALFORMED
    pp, vv, qq = _sum_squares(p), _sum_squares(v), _sum_squares(q)
    if not (math.isfinite(pp) and math.isfinite(vv) and math.isfinite(qq)):
        return NONFINITE  # huge values overflow to inf: rejected here too
    if pp >= buf[F.p_max2]:
        return P_OUT_OF_RANGE
    if vv >= buf[F.v_max2]:
        return V_OUT_OF_RANGE
    nq = math.sqrt(qq)
    if abs(nq - 1.0) > buf[F.quat_tol]:
        return Q_NORM
    buf[F.q_norm] = nq
    return CODE_RENORM if abs(nq - 1.0) >= 1e-12 else 0


@njit(cache=True, inline="always")
def _check_imu(gyro: Array, accel: Array, buf: Array) -> int:
    if gyro.shape[0] != 3 or accel.shape[0] != 3:
        return MALFORMED
    gg, aa = _sum_squares(gyro), _sum_squares(accel)
    if not (math.isfinite(gg) and math.isfinite(aa)):
        return NONFINITE
    if gg >= buf[F.gyro_max2]:
        return GYRO_OUT_OF_RANGE
    if aa >= buf[F.accel_max2]:
        return ACCEL_OUT_OF_RANGE
    return 0


@njit(cache=True, inline="always")
def _check_esc(omega: Array, buf: Array) -> int:
    if omega.shape[0] != 6:
        return MALFORMED
    lo, hi = math.inf, -math.inf
    for i in range(6):
        x = omega[i]
        if not math.isfinite(x):
            return NONFINITE
        lo, hi = min(lo, x), max(hi, x)
    if lo < 0.0 or hi > buf[F.esc_hi]:
        return ESC_OUT_OF_RANGE
    return 0


@njit(cache=True, inline="always")
def _check_ft(ft: Array, buf: Array) -> int:
    if ft.shape[0] != 6:
        return MALFORMED
    r = 0
    for i in range(6):  # the first non-finite or out-of-range axis decides
        x = ft[i]
        if not math.isfinite(x):
            return NONFINITE
        ax = abs(x)
        if ax > buf[F.ft_out + i]:
            return FT_OUT_OF_RANGE
        if ax >= buf[F.ft_sat + i]:
            r = FT_SATURATED  # saturated, unless a later axis is worse
    return r


@njit(cache=True)
def check_groups(
    p: Array, v: Array, q: Array, gyro: Array, accel: Array, omega: Array, ft: Array, buf: Array, gate: int
) -> int:
    """Reason codes of the gated groups (0 = good), packed 4 bits per group, and CODE_RENORM."""
    code = 0
    if gate & GATE_POSE:
        code |= _check_pose(p, v, q, buf)
    if gate & GATE_IMU:
        code |= _check_imu(gyro, accel, buf) << SHIFT_IMU
    if gate & GATE_ESC:
        code |= _check_esc(omega, buf) << SHIFT_ESC
    if gate & GATE_FT:
        code |= _check_ft(ft, buf) << SHIFT_FT
    return code


@njit(cache=True, inline="always")
def _age_groups(chk: int, gate: int, buf: Array) -> int:
    """Age all four groups by the check's reasons; the tier bits of the packed code."""
    code = 0
    # reasons are packed pose, imu, esc, ft; GROUPS order is pose, imu, ft, esc
    reasons = (
        (chk >> SHIFT_POSE) & REASON_MASK,
        (chk >> SHIFT_IMU) & REASON_MASK,
        (chk >> SHIFT_FT) & REASON_MASK,
        (chk >> SHIFT_ESC) & REASON_MASK,
    )
    t_clock = buf[F.clock]
    hold, safe = buf[F.hold], buf[F.safe]
    for g in range(4):
        if (gate >> g) & 1 and reasons[g] == 0:
            age = 0.0
            buf[F.t_good + g] = t_clock
        else:
            # Periods by the clock, not by steps taken: a loop that falls behind (real time)
            # must not stretch the tiers. (np.rint rounds half to even, like round().)
            t_good = buf[F.t_good + g]
            by_clock = 0.0 if math.isnan(t_good) else np.rint((t_clock - t_good) / buf[F.dt])
            age = max(buf[F.age + g] + 1.0, by_clock)
        buf[F.age + g] = age
        tier = OK if age == 0.0 else HOLD if age <= hold else DEGRADED if age <= safe else SAFE
        if tier != buf[F.tier + g]:
            code |= 1 << (SHIFT_TIER_CHANGED + g)
            buf[F.tier + g] = tier
        buf[F.ok_run + g] = buf[F.ok_run + g] + 1.0 if tier == OK else 0.0
        if tier > OK:
            code |= tier << (SHIFT_TIERS + 2 * g)
            flag = _ESC_STALE if g == ESC else 1 << (_TIER_FLAGS_PER_GROUP * g + tier - 1)
            code |= flag << SHIFT_FLAGS
    return code


@njit(cache=True, inline="always")
def _keep_good(
    p: Array,
    v: Array,
    q: Array,
    gyro: Array,
    accel: Array,
    ft: Array,
    wdot: Array,
    code: int,
    gate: int,
    buf: Array,
) -> int:
    """Copy the good groups' values into the state (renormalised quaternion); CODE_WDOT_INVALID."""
    out = 0
    if buf[F.tier + POSE] == 0.0:
        nq = buf[F.q_norm] if code & CODE_RENORM else 1.0
        ok = buf[F.pose_last] != 0.0
        for i in range(4):
            if ok:
                buf[F.q_prev + i] = buf[F.q + i]
            buf[F.q + i] = q[i] / nq if nq != 1.0 else q[i]
        for i in range(3):
            buf[F.p + i] = p[i]
            buf[F.v + i] = v[i]
        buf[F.q_prev_ok] = 1.0 if ok else 0.0
        buf[F.pose_last] = 1.0
    else:
        buf[F.pose_last] = 0.0
    if buf[F.tier + IMU] == 0.0:
        for i in range(3):
            buf[F.gyro + i] = gyro[i]
            buf[F.accel + i] = accel[i]
        if gate & GATE_WDOT and (wdot.shape[0] != 3 or not math.isfinite(_sum_squares(wdot))):
            out |= CODE_WDOT_INVALID
    if buf[F.tier + FT] == 0.0:
        for i in range(6):
            buf[F.ft + i] = ft[i]
        buf[F.has_ft] = 1.0
    return out


@njit(
    [
        types.int64(*(types.float64[::1],) * 9, types.float64[:, ::1], _BUF, types.int64),
        types.int64(*(_VEC_ANY,) * 9, _MAT_ANY, _BUF, types.int64),
    ],
    cache=True,
)
def period_kernel(
    p: Array,
    v: Array,
    q: Array,
    gyro: Array,
    accel: Array,
    omega: Array,
    ft: Array,
    wdot: Array,
    ref_p: Array,
    ref_R: Array,
    buf: Array,
    gate: int,
) -> int:
    """Validate the gated groups, age all four, check the measured and reference tips.

    gate: bit per group index that arrived this period (GATE_*). The record's ``clock`` is this
    period's supervisor clock. Returns the packed code (CODE_*, SHIFT_*); 0 when all is nominal.
    """
    code = check_groups(p, v, q, gyro, accel, omega, ft, buf, gate)
    code |= _age_groups(code, gate, buf)
    code |= _keep_good(p, v, q, gyro, accel, ft, wdot, code, gate, buf)
    if buf[F.has_wall] != 0.0:
        if buf[F.tier + POSE] == 0.0:
            d = tip_depth_q(p, q, buf[F.q_norm] if code & CODE_RENORM else 1.0, buf)
            if d > buf[F.overrun]:
                code |= CODE_OVERRUN
        if not _tip_depth_R(ref_p, ref_R, buf) <= buf[F.guard]:
            code |= CODE_GUARD
    return code


@njit(
    [types.float64(types.float64[::1], types.float64[:, ::1], _BUF), types.float64(_VEC_ANY, _MAT_ANY, _BUF)],
    cache=True,
)
def ref_tip_depth(p: Array, R: Array, buf: Array) -> float:
    """Penetration of the reference tip p + R p_ee."""
    return _tip_depth_R(p, R, buf)


@njit([types.int64(types.float64[::1], _BUF), types.int64(_VEC_ANY, _BUF)], cache=True)
def guard_kernel(om: Array, buf: Array) -> int:
    """Guard a (6,) command against the last one sent (the record's ``sent``, overwritten with
    the result). Returns OUT_NONFINITE | OUT_CHANGED | OUT_AT_BOUND bits."""
    sent = buf[F.sent : F.sent + 6]
    x = np.empty(6)
    total = 0.0
    for i in range(6):
        total += om[i]
    nonfinite = not math.isfinite(total)
    for i in range(6):
        x[i] = sent[i] if nonfinite else om[i]
    changed = nonfinite
    lo, hi = x.min(), x.max()
    om_min, om_max = buf[F.om_min], buf[F.om_max]
    if lo < om_min or hi > om_max:
        for i in range(6):
            x[i] = min(max(x[i], om_min), om_max)
        changed = True
    if buf[F.jerk] != 0.0:
        d = np.empty(6)
        for i in range(6):
            d[i] = x[i] * x[i] - sent[i] * sent[i]
        if d.min() < buf[F.rate_lo_tol] or d.max() > buf[F.rate_hi_tol]:
            for i in range(6):
                dw = min(max(d[i], buf[F.rate_lo]), buf[F.rate_hi])
                x[i] = math.sqrt(min(max(sent[i] * sent[i] + dw, buf[F.w2_min]), buf[F.w2_max]))
            changed = True
    if changed:
        lo, hi = x.min(), x.max()
    for i in range(6):
        sent[i] = x[i]
    sat = hi >= buf[F.sat_hi] or lo <= buf[F.sat_lo]
    return (
        (OUT_NONFINITE if nonfinite else 0) | (OUT_CHANGED if changed else 0) | (OUT_AT_BOUND if sat else 0)
    )
