"""Safety supervisor: input validation, telemetry-timeout tiers, contact safety, output guard.

:class:`SafetySupervisor` wraps any :class:`~thex_sitl.control.controllers.QpController` with the
same ``reset(meas)`` / ``step(meas, ref) -> Command`` interface, so every loop (in-process runner,
MAVLink controller process) runs the same checks. Per control period (dt = ``cfg.dt_s``):

1. **Timestamp**: a sample whose ``t_s`` is not finite, goes back, repeats, or jumps forward by
   more than ``max_time_jump_s`` is rejected whole (counted ``sample:timestamp_*``). A forward jump
   is accepted (``timestamp`` ``resync`` event) once ``resync_samples`` consecutive samples
   continue from it (a short burst of future stamps cannot lock the genuine stream out).
2. **Validation** of each channel group before anything reaches the QP: *pose* (p_W, v_W, q_WB),
   *imu* (gyro_B, accel_B; a bad ``wdot_B`` is only dropped), *ft* (ft_S; ``None`` = no sample),
   *esc* (omega_rad_s). NaN/Inf, |p| ≥ p_max, |v| ≥ v_max, | |q| − 1 | > quat_tol (smaller errors
   are renormalised), |gyro| ≥ gyro_max, |accel| ≥ accel_max, ω ∉ [0, esc_factor·ω_max], an FT axis
   beyond the sensor range (``out_of_range``) or at it (``saturated``, the sensor clips there)
   reject that group only, counted as ``group:reason``. A caller that knows a group did not
   arrive this period passes it in ``missing`` (not a rejection, only ageing).
3. **Timeout tiers** per group, by the age n (periods since its last good sample):
   ``ok`` (n = 0), ``hold`` (n ≤ hold_periods), ``degraded`` (n ≤ safe_after_s / dt), ``safe``.

   ====== ================================= ================================ =====================
   group  hold                              degraded                         safe
   ====== ================================= ================================ =====================
   pose   constant-velocity prediction,     IMU dead reckoning (v += (R f +  no QP: hover
          attitude integrated with the gyro g) dt), attitude from the gyro     allocation at the
                                                                             last attitude × thrust
                                                                             factor (descending),
                                                                             rate-limited
   imu    last good gyro / accel            gyro from the pose's quaternion  as degraded
                                            difference, accel from the model
                                            f_B = G_f ω²_cmd / m; a contact
                                            task is aborted (retreat)
   ft     last good sample                  no FT (controller leaves contact as degraded
                                            mode); retreat if in contact
   esc    last command                      last command                     last command
   ====== ================================= ================================ =====================

   Pose *and* IMU both ≥ degraded is treated as pose ``safe``. Recovery: a group is ``ok`` again
   with its first good sample; the reference is then blended back (below).
4. **Contact safety** (needs the controller model's wall, normal n into the wall):

   - *retreat*: FT ≥ degraded while in contact or while the task wants contact (FT loss or
     saturation), IMU ≥ degraded while in contact or wanting it (the jerk level
     cannot regulate a force on a model-based acceleration), contact lost while pushing (controller was in
     contact mode, the task pushes with f_ref ≥ contact_on_N, and the measured force fell below the
     off threshold: e.g. the wall is gone), or the measured tip more than ``overrun_m`` past the
     known wall plane: the reference becomes p(t) = p₀ − n·min(v_r (t − t₀), d_r) with
     v = −n v_r while moving (v_r = ``retreat_speed_m_s`` ≤ 0.1 m/s), the attitude reference of the
     trigger instant with zero rates, zero wrench, ``contact=False``. Released when the cause is
     gone (FT/IMU ok for ``recovery_s``; for contact loss / overrun when the task stops wanting
     contact);
   - *blend*: after a release (and after pose recovery) the reference is the task's plus an offset
     that shrinks at ``blend_speed_m_s`` (velocity reference adjusted to match), so the vehicle
     never lunges back to the task reference; contact and wrench stay the task's, so a
     re-approach to the wall happens at the blend speed;
   - *wall guard*: a reference whose tip (p_ref + R_ref p_ee) is more than ``wall_guard_m`` past the
     wall plane is clamped onto that plane offset, with the into-wall components of v, a, j removed.
5. **QP**: the controller's own fallback handles failures (previous command for
   ``hold_last_command_periods``, then a hover allocation, rate-limited at the jerk level); the
   supervisor counts the statuses and flags ``qp_fallback``. A solve whose build + solve time
   exceeds ``qp_budget_us`` is flagged and counted (``qp_over_budget``) but its result is used:
   late is still newer than the previous command (documented choice; the MAVLink loop's deadline
   handling is the bridge's).
6. **Output guard** on every command: non-finite → previous command; clipped to
   [ω_min, ω_max]; at the jerk level each d(ω²) is clamped to the rotor-rate limits relative to the
   previous command (beyond ``rate_tol`` of slack); the controller's memory is re-synchronised when
   the guard changed anything. ``saturated`` is set when a speed is at a bound (within 1e-4) and
   counted; the ``motor_saturated`` flag clears after ``saturation_clear_periods`` clean periods.

Records: ``rejected`` (``group:reason`` → count), ``counters`` (statuses, fallbacks, clamps),
``fault_flags`` (:class:`FaultFlag` bitfield of the current period), ``events``
[(t_s, fault, state)] for every flag or tier transition (capped at ``max_events``), and
``flag_log`` (one int per step); ``tiers`` gives each group's current tier.

Implementation (the loop runs at 1 kHz): steps 2-3, the overrun check of 4 and the wall guard's
test run in one compiled kernel (:func:`_period_kernel`, numba) that returns a packed code, 0 on
the nominal path; step 6 is a second kernel (:func:`_guard_kernel`). Limits and state live in one
float64 buffer. On the nominal path the controller gets the arriving measurement unchanged and no
array is allocated; a non-zero code takes the Python path that names the reasons, records the
events and builds the held or predicted measurement.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, fields, replace
from enum import IntFlag
from typing import Any

import numpy as np
from numba import njit, types

from thex_sitl.control.controllers import QpController
from thex_sitl.control.reference import Reference
from thex_sitl.model.so3 import Array, quat_to_rot
from thex_sitl.model.wrench import G_W
from thex_sitl.types import SAT_SPEED, Command, Measurement, SolveInfo

GROUPS = ("pose", "imu", "ft", "esc")
TIERS = ("ok", "hold", "degraded", "safe")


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


# FaultFlag values as plain ints: enum arithmetic costs microseconds per operation.
_SAMPLE_REJECTED = int(FaultFlag.SAMPLE_REJECTED)
_CHANNEL_REJECTED = int(FaultFlag.CHANNEL_REJECTED)
_RETREAT = int(FaultFlag.RETREAT)
_CONTACT_LOST = int(FaultFlag.CONTACT_LOST)
_BLEND = int(FaultFlag.BLEND)
_WALL_GUARD = int(FaultFlag.WALL_GUARD)
_SAFE_HOVER = int(FaultFlag.SAFE_HOVER)
_QP_FALLBACK = int(FaultFlag.QP_FALLBACK)
_QP_OVER_BUDGET = int(FaultFlag.QP_OVER_BUDGET)
_OUTPUT_CLAMPED = int(FaultFlag.OUTPUT_CLAMPED)
_MOTOR_SATURATED = int(FaultFlag.MOTOR_SATURATED)
_TIER_BITS: dict[str, tuple[int, int, int, int]] = {
    "pose": (0, int(FaultFlag.POSE_HOLD), int(FaultFlag.POSE_DEGRADED), int(FaultFlag.POSE_SAFE)),
    "imu": (0, int(FaultFlag.IMU_HOLD), int(FaultFlag.IMU_DEGRADED), int(FaultFlag.IMU_SAFE)),
    "ft": (0, int(FaultFlag.FT_HOLD), int(FaultFlag.FT_DEGRADED), int(FaultFlag.FT_SAFE)),
    "esc": (0, int(FaultFlag.ESC_STALE), int(FaultFlag.ESC_STALE), int(FaultFlag.ESC_STALE)),
}
# Flags whose transitions are events (tiers are logged as tier events instead).
_EVENT_FLAGS = tuple(
    (int(f), str(f.name).lower())
    for f in (
        FaultFlag.CONTACT_LOST,
        FaultFlag.BLEND,
        FaultFlag.SAFE_HOVER,
        FaultFlag.QP_FALLBACK,
        FaultFlag.QP_OVER_BUDGET,
        FaultFlag.MOTOR_SATURATED,
    )
)


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits and timings of the supervisor (SI units)."""

    p_max_m: float = 1.0e3  # |p_W| must be below
    v_max_m_s: float = 50.0  # |v_W| must be below
    quat_tol: float = 1.0e-3  # | |q| − 1 | above: rejected; below: renormalised
    gyro_max_rad_s: float = 35.0
    accel_max_m_s2: float = 160.0
    esc_factor: float = 1.2  # ESC speeds must lie in [0, esc_factor · ω_max]
    ft_saturation_rel: float = 1.0e-3  # |axis| ≥ range (1 − this): saturated
    max_time_jump_s: float = 0.5  # a forward jump larger than this is implausible
    resync_samples: int = 20  # ... unless this many consecutive samples continue from it
    hold_periods: int = 5  # tier "hold" lasts this many periods
    safe_after_s: float = 0.5  # tier "safe" after this long without a good sample
    safe_thrust_factor: float = 0.97  # pose-safe hover: thrust = factor · m g (slow descent)
    retreat_speed_m_s: float = 0.1  # back-off speed along −n
    retreat_distance_m: float = 0.15
    blend_speed_m_s: float = 0.1  # rate at which an override offset is blended away
    recovery_s: float = 0.2  # a lost FT / IMU must be ok this long before a retreat is released
    # The controller must stay out of contact mode this long (while the task wants contact) before
    # it counts as contact lost: a noisy FT sample below the off threshold is not a lost wall.
    contact_lost_s: float = 0.05
    wall_guard_m: float = 0.03  # reference tip at most this far past the wall plane
    overrun_m: float = 0.04  # measured tip this far past the wall plane triggers a retreat
    qp_budget_us: float = 1000.0  # build + solve time budget
    rate_tol: float = 1.0  # (rad/s)², slack of the output rate-limit check
    saturation_clear_periods: int = 50
    max_events: int = 10000

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"SupervisorConfig.{f.name} must be finite and >= 0, got {v!r}")
        if self.retreat_speed_m_s > 0.1 + 1e-12:
            raise ValueError("retreat_speed_m_s must be <= 0.1 m/s (no lunge)")


# -- compiled per-period checks ------------------------------------------------------------------
# One kernel validates every channel group, ages the groups and checks the measured and the
# reference tip against the wall, returning one packed int (0 on the nominal path); a second one
# guards the output. Limits and state live in one float64 buffer (see _B_*): few arguments, cheap
# dispatch. Explicit signatures: C-contiguous writable arrays match exactly (the fast dispatch);
# read-only or strided float64 arrays convert to the second signature; anything else raises
# TypeError and the caller converts it first. Arithmetic is the float code it replaced, in the same
# order (no fastmath), so results are bit-identical.

# Reason codes per group (index = code), as counted in ``rejected``.
_POSE_REASONS = ("", "malformed", "nonfinite", "p_out_of_range", "v_out_of_range", "q_norm")
_IMU_REASONS = ("", "malformed", "nonfinite", "gyro_out_of_range", "accel_out_of_range")
_ESC_REASONS = ("", "malformed", "nonfinite", "out_of_range")
_FT_REASONS = ("", "malformed", "nonfinite", "out_of_range", "saturated")
# Packed code of _period_kernel: reasons in bits 0-15 (4 bits each: pose, imu, esc, ft), then:
_R_WDOT_INVALID = 1 << 16
_R_RENORM = 1 << 17  # accepted quaternion not unit within 1e-12: renormalise
_R_OVERRUN = 1 << 18  # measured tip more than overrun_m past the wall plane
_R_GUARD = 1 << 19  # the task reference's tip more than wall_guard_m past the wall plane
_R_TIER_CHANGED = 20  # + group index (GROUPS order)
_R_TIERS = 24  # + 2 x group index, 2 bits each
_R_FLAGS = 32  # the tier FaultFlag bits (0-9)
_GATE = {"pose": 1, "imu": 2, "ft": 4, "esc": 8}  # bit per group index; 16: a wdot sample came

# The buffer: constants first (written once), then the state.
_B_PP, _B_VV, _B_QTOL, _B_GG, _B_AA, _B_ESC_HI = 0, 1, 2, 3, 4, 5  # squared norms, limits
_B_FT_OUT, _B_FT_SAT = 6, 12  # per FT axis: out of range above, saturated at or above
_B_DT, _B_HOLD, _B_SAFE, _B_OVERRUN, _B_GUARD = 18, 19, 20, 21, 22
_B_PEE, _B_WALL_P, _B_WALL_N, _B_HAS_WALL = 23, 26, 29, 32  # the wall's plane, when known
(
    _B_OM_MIN,
    _B_OM_MAX,
    _B_W2_MIN,
    _B_W2_MAX,
    _B_RATE_LO,
    _B_RATE_HI,
    _B_RATE_LO_TOL,
    _B_RATE_HI_TOL,
    _B_SAT_HI,
    _B_SAT_LO,
    _B_JERK,
) = range(33, 44)  # output guard
_B_STATE = 44
_B_CLOCK = 44  # this period's supervisor clock, s
_B_T_GOOD = 45  # + group: clock of its last good sample (NaN: none yet)
_B_QNORM = 49  # norm of the accepted quaternion
_B_AGE, _B_TIER, _B_OK_RUN = 50, 54, 58  # + group: periods since good, tier, ok periods in a row
_B_SENT = 62  # the last command sent, rad/s (6)
# The state the controller's measurement is built from: copies of the last good values (written
# by the kernel, so an input array reused by its producer cannot change them), or predictions.
_B_P, _B_V, _B_Q, _B_GYRO, _B_ACCEL, _B_FT = 68, 71, 74, 78, 81, 84
_B_Q_PREV = 90  # the good quaternion of the previous period, when _B_Q_PREV_OK
_B_Q_PREV_OK, _B_POSE_LAST, _B_HAS_FT = 94, 95, 96  # flags (0/1)
_B_N = 97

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
    return (
        ((p[0] + r0) - buf[_B_WALL_P]) * buf[_B_WALL_N]
        + ((p[1] + r1) - buf[_B_WALL_P + 1]) * buf[_B_WALL_N + 1]
    ) + ((p[2] + r2) - buf[_B_WALL_P + 2]) * buf[_B_WALL_N + 2]


@njit(cache=True)
def _tip_depth_q(p: Array, q: Array, nq: float, buf: Array) -> float:
    """Penetration of the tip p + R(q/nq) p_ee (rotation by the unit quaternion (w, x, y, z))."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if nq != 1.0:
        w, x, y, z = w / nq, x / nq, y / nq, z / nq
    vx, vy, vz = buf[_B_PEE], buf[_B_PEE + 1], buf[_B_PEE + 2]
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return _depth(
        p, vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx, buf
    )


@njit(cache=True)
def _tip_depth_R(p: Array, R: Array, buf: Array) -> float:
    """Penetration of the tip p + R p_ee."""
    if p.shape[0] != 3 or R.shape[0] != 3 or R.shape[1] != 3:
        raise ValueError("reference p_W and R_WB_ref must have shapes (3,) and (3, 3)")
    e0, e1, e2 = buf[_B_PEE], buf[_B_PEE + 1], buf[_B_PEE + 2]
    return _depth(
        p,
        R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2,
        R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2,
        R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2,
        buf,
    )


@njit(cache=True)
def _check_groups(
    p: Array, v: Array, q: Array, gyro: Array, accel: Array, omega: Array, ft: Array, buf: Array, gate: int
) -> int:
    """Reason codes of the gated groups (0 = good), packed 4 bits per group, and _R_RENORM."""
    code = 0
    if gate & 1:
        r = 0
        if p.shape[0] != 3 or v.shape[0] != 3 or q.shape[0] != 4:
            r = 1
        else:
            pp, vv, qq = _sum_squares(p), _sum_squares(v), _sum_squares(q)
            if not (math.isfinite(pp) and math.isfinite(vv) and math.isfinite(qq)):
                r = 2  # huge values overflow to inf: rejected here too
            elif pp >= buf[_B_PP]:
                r = 3
            elif vv >= buf[_B_VV]:
                r = 4
            else:
                nq = math.sqrt(qq)
                if abs(nq - 1.0) > buf[_B_QTOL]:
                    r = 5
                else:
                    buf[_B_QNORM] = nq
                    if abs(nq - 1.0) >= 1e-12:
                        code |= _R_RENORM
        code |= r
    if gate & 2:
        r = 0
        if gyro.shape[0] != 3 or accel.shape[0] != 3:
            r = 1
        else:
            gg, aa = _sum_squares(gyro), _sum_squares(accel)
            if not (math.isfinite(gg) and math.isfinite(aa)):
                r = 2
            elif gg >= buf[_B_GG]:
                r = 3
            elif aa >= buf[_B_AA]:
                r = 4
        code |= r << 4
    if gate & 8:
        r = 0
        if omega.shape[0] != 6:
            r = 1
        else:
            lo, hi = math.inf, -math.inf
            for i in range(6):
                x = omega[i]
                if not math.isfinite(x):
                    r = 2
                    break
                lo, hi = min(lo, x), max(hi, x)
            if r == 0 and (lo < 0.0 or hi > buf[_B_ESC_HI]):
                r = 3
        code |= r << 8
    if gate & 4:
        r = 0
        if ft.shape[0] != 6:
            r = 1
        else:
            for i in range(6):  # the first non-finite or out-of-range axis decides
                x = ft[i]
                if not math.isfinite(x):
                    r = 2
                    break
                ax = abs(x)
                if ax > buf[_B_FT_OUT + i]:
                    r = 3
                    break
                if ax >= buf[_B_FT_SAT + i]:
                    r = 4  # saturated, unless a later axis is worse
        code |= r << 12
    return code


@njit(
    [
        types.int64(*(types.float64[::1],) * 9, types.float64[:, ::1], _BUF, types.int64),
        types.int64(*(_VEC_ANY,) * 9, _MAT_ANY, _BUF, types.int64),
    ],
    cache=True,
)
def _period_kernel(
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

    gate: bit per group index that arrived this period (_GATE). buf[_B_CLOCK] is this period's
    supervisor clock. Returns the packed code (_R_*); 0 when everything is nominal.
    """
    chk = _check_groups(p, v, q, gyro, accel, omega, ft, buf, gate)
    code = chk
    # reasons are packed pose, imu, esc, ft; GROUPS order is pose, imu, ft, esc
    reasons = (chk & 0xF, (chk >> 4) & 0xF, (chk >> 12) & 0xF, (chk >> 8) & 0xF)
    t_clock = buf[_B_CLOCK]
    hold, safe = buf[_B_HOLD], buf[_B_SAFE]
    for g in range(4):
        if (gate >> g) & 1 and reasons[g] == 0:
            age = 0.0
            buf[_B_T_GOOD + g] = t_clock
        else:
            # Periods by the clock, not by steps taken: a loop that falls behind (real time)
            # must not stretch the tiers. (np.rint rounds half to even, like round().)
            t_good = buf[_B_T_GOOD + g]
            by_clock = 0.0 if math.isnan(t_good) else np.rint((t_clock - t_good) / buf[_B_DT])
            age = max(buf[_B_AGE + g] + 1.0, by_clock)
        buf[_B_AGE + g] = age
        tier = 0 if age == 0.0 else 1 if age <= hold else 2 if age <= safe else 3
        if tier != buf[_B_TIER + g]:
            code |= 1 << (_R_TIER_CHANGED + g)
            buf[_B_TIER + g] = tier
        buf[_B_OK_RUN + g] = buf[_B_OK_RUN + g] + 1.0 if tier == 0 else 0.0
        if tier > 0:
            code |= tier << (_R_TIERS + 2 * g)
            # FaultFlag: hold, degraded, safe bits per group; esc has the one ESC_STALE bit
            code |= (1 << 9 if g == 3 else 1 << (3 * g + tier - 1)) << _R_FLAGS
    if buf[_B_TIER] == 0.0:  # keep copies of the good values (renormalised quaternion)
        nq = buf[_B_QNORM] if code & _R_RENORM else 1.0
        ok = buf[_B_POSE_LAST] != 0.0
        for i in range(4):
            if ok:
                buf[_B_Q_PREV + i] = buf[_B_Q + i]
            buf[_B_Q + i] = q[i] / nq if nq != 1.0 else q[i]
        for i in range(3):
            buf[_B_P + i] = p[i]
            buf[_B_V + i] = v[i]
        buf[_B_Q_PREV_OK] = 1.0 if ok else 0.0
        buf[_B_POSE_LAST] = 1.0
    else:
        buf[_B_POSE_LAST] = 0.0
    if buf[_B_TIER + 1] == 0.0:
        for i in range(3):
            buf[_B_GYRO + i] = gyro[i]
            buf[_B_ACCEL + i] = accel[i]
        if gate & 16 and (wdot.shape[0] != 3 or not math.isfinite(_sum_squares(wdot))):
            code |= _R_WDOT_INVALID
    if buf[_B_TIER + 2] == 0.0:
        for i in range(6):
            buf[_B_FT + i] = ft[i]
        buf[_B_HAS_FT] = 1.0
    if buf[_B_HAS_WALL] != 0.0:
        if buf[_B_TIER] == 0.0:
            d = _tip_depth_q(p, q, buf[_B_QNORM] if code & _R_RENORM else 1.0, buf)
            if d > buf[_B_OVERRUN]:
                code |= _R_OVERRUN
        if not _tip_depth_R(ref_p, ref_R, buf) <= buf[_B_GUARD]:
            code |= _R_GUARD
    return code


@njit(
    [types.float64(types.float64[::1], types.float64[:, ::1], _BUF), types.float64(_VEC_ANY, _MAT_ANY, _BUF)],
    cache=True,
)
def _ref_tip_depth(p: Array, R: Array, buf: Array) -> float:
    """Penetration of the reference tip p + R p_ee."""
    return _tip_depth_R(p, R, buf)


@njit([types.int64(types.float64[::1], _BUF), types.int64(_VEC_ANY, _BUF)], cache=True)
def _guard_kernel(om: Array, buf: Array) -> int:
    """Guard a (6,) command against the last one sent, buf[_B_SENT:], overwritten with the result.

    Returns bit 0: non-finite (last command kept), bit 1: changed, bit 2: a speed at a bound.
    """
    sent = buf[_B_SENT : _B_SENT + 6]
    x = np.empty(6)
    s = 0.0
    for i in range(6):
        s += om[i]
    nonfinite = not math.isfinite(s)
    for i in range(6):
        x[i] = sent[i] if nonfinite else om[i]
    changed = nonfinite
    lo, hi = x.min(), x.max()
    om_min, om_max = buf[_B_OM_MIN], buf[_B_OM_MAX]
    if lo < om_min or hi > om_max:
        for i in range(6):
            x[i] = min(max(x[i], om_min), om_max)
        changed = True
    if buf[_B_JERK] != 0.0:
        d = np.empty(6)
        for i in range(6):
            d[i] = x[i] * x[i] - sent[i] * sent[i]
        if d.min() < buf[_B_RATE_LO_TOL] or d.max() > buf[_B_RATE_HI_TOL]:
            for i in range(6):
                dw = min(max(d[i], buf[_B_RATE_LO]), buf[_B_RATE_HI])
                x[i] = math.sqrt(min(max(sent[i] * sent[i] + dw, buf[_B_W2_MIN]), buf[_B_W2_MAX]))
            changed = True
    if changed:
        lo, hi = x.min(), x.max()
    for i in range(6):
        sent[i] = x[i]
    sat = hi >= buf[_B_SAT_HI] or lo <= buf[_B_SAT_LO]
    return int(nonfinite) | int(changed) << 1 | int(sat) << 2


_EMPTY = np.zeros(0)
_NO_FT = np.zeros(6)
_NO_WDOT = np.zeros(3)
_NO_R = np.eye(3)


def _as_vec(x: object, copy: bool = False) -> Array:
    """A float64 1-D C array of x, or an empty one (malformed) when x is not a vector."""
    try:
        a = np.array(x, dtype=float) if copy else np.ascontiguousarray(x, dtype=float)
    except (TypeError, ValueError):
        return _EMPTY
    return a if a.ndim == 1 else _EMPTY


class _Override:
    """A reference override (retreat) started at t0 from p0."""

    __slots__ = ("R", "n", "p0", "reason", "t0")

    def __init__(self, reason: str, t0: float, p0: Array, R: Array, n: Array) -> None:
        self.reason = reason
        self.t0 = t0
        self.p0 = p0.copy()
        self.R = R.copy()
        self.n = n.copy()


class SafetySupervisor:
    """Wraps a controller: validated inputs, timeout tiers, contact safety, bounded outputs.

    ``step(meas, ref, missing=())``: ``missing`` names groups (of :data:`GROUPS`) that did not
    arrive this period. Attributes of the wrapped controller are reachable through this object.
    """

    def __init__(self, controller: QpController, cfg: SupervisorConfig | None = None) -> None:
        self.controller = controller
        self.cfg = cfg = cfg or SupervisorConfig()
        p = controller.model.params
        self.dt_s = float(controller.cfg.dt_s)
        self.level = controller.level
        self._om_min, self._om_max = float(p.omega_min_rad_s), float(p.omega_max_rad_s)
        self._w2_min, self._w2_max = self._om_min**2, self._om_max**2
        self._rate_lo = float(p.omega2_rate_min) * self.dt_s
        self._rate_hi = float(p.omega2_rate_max) * self.dt_s
        self._G_f = np.asarray(controller.G, dtype=float)[:3]
        self._G = np.asarray(controller.G, dtype=float)
        self._mass = float(p.mass_kg)
        self._p_ee = np.asarray(p.p_ee_B_m, dtype=float)
        self._safe_periods = max(cfg.hold_periods + 1, round(cfg.safe_after_s / self.dt_s))
        self._recovery_periods = round(cfg.recovery_s / self.dt_s)
        self._max_jump = float(cfg.max_time_jump_s)
        self._qp_keys: dict[str, str] = {}  # status -> "qp:" + status
        b = self._buf = np.zeros(_B_N)
        b[_B_PP], b[_B_VV], b[_B_QTOL] = cfg.p_max_m**2, cfg.v_max_m_s**2, cfg.quat_tol
        b[_B_GG], b[_B_AA] = cfg.gyro_max_rad_s**2, cfg.accel_max_m_s2**2
        b[_B_ESC_HI] = cfg.esc_factor * self._om_max
        ft_range = [float(p.ft_force_range_N)] * 3 + [float(p.ft_torque_range_N_m)] * 3
        sat = 1.0 - cfg.ft_saturation_rel
        for i, r in enumerate(ft_range):
            b[_B_FT_OUT + i], b[_B_FT_SAT + i] = r * (1.0 + 1e-9), r * sat
        b[_B_DT], b[_B_HOLD], b[_B_SAFE] = self.dt_s, cfg.hold_periods, self._safe_periods
        b[_B_OVERRUN], b[_B_GUARD] = cfg.overrun_m, cfg.wall_guard_m
        b[_B_PEE : _B_PEE + 3] = self._p_ee
        b[_B_OM_MIN], b[_B_OM_MAX] = self._om_min, self._om_max
        b[_B_W2_MIN], b[_B_W2_MAX] = self._w2_min, self._w2_max
        b[_B_RATE_LO], b[_B_RATE_HI] = self._rate_lo, self._rate_hi
        b[_B_RATE_LO_TOL], b[_B_RATE_HI_TOL] = self._rate_lo - cfg.rate_tol, self._rate_hi + cfg.rate_tol
        b[_B_SAT_HI], b[_B_SAT_LO] = self._om_max * (1 - 1e-4), self._om_min * (1 + 1e-4)
        b[_B_JERK] = 1.0 if self.level == "jerk" else 0.0
        self._omega_sent = b[_B_SENT : _B_SENT + 6]  # a view: the output guard updates it in place
        # Views of the measurement state (see _B_P): hand out copies only.
        self._p, self._v, self._q = b[_B_P : _B_P + 3], b[_B_V : _B_V + 3], b[_B_Q : _B_Q + 4]
        self._gyro, self._accel = b[_B_GYRO : _B_GYRO + 3], b[_B_ACCEL : _B_ACCEL + 3]
        self._ft_held = b[_B_FT : _B_FT + 6]
        self._wall: Any = None  # the wall whose plane is in the buffer
        self._init_state()

    # -- delegation ------------------------------------------------------------------------
    def __getattr__(self, name: str) -> Any:  # only called for names not found here
        if name == "controller":
            raise AttributeError(name)
        return getattr(self.controller, name)

    @property
    def fault_flags(self) -> FaultFlag:
        """Flags of the last period."""
        return FaultFlag(self._flags)

    @property
    def tiers(self) -> dict[str, str]:
        """The current tier of each group."""
        return {g: TIERS[int(self._buf[_B_TIER + i])] for i, g in enumerate(GROUPS)}

    @property
    def in_contact(self) -> bool:
        return self.controller.in_contact

    @property
    def last_contact_wrench_meas_C(self) -> Array:
        return self.controller.last_contact_wrench_meas_C

    # -- state -----------------------------------------------------------------------------
    def _init_state(self) -> None:
        self.rejected: dict[str, int] = {}
        self.counters: dict[str, int] = {}
        self.events: list[tuple[float, str, str]] = []
        self.events_dropped = 0
        self._flags = 0
        self.flag_log: list[int] = []
        self._t_last: float | None = None
        self._t_clock = 0.0
        self._t_jump: float | None = None
        self._first = True
        self._jump_count = 0
        b = self._buf
        b[_B_STATE:] = 0.0
        b[_B_T_GOOD : _B_T_GOOD + 4] = math.nan
        b[_B_QNORM] = 1.0
        b[_B_Q] = 1.0  # identity attitude until the first good pose
        self._override: _Override | None = None
        self._out_of_contact_since: float | None = None  # supervisor clock, s
        self._blend: Array | None = None
        self._sat_clean = 0
        self._persist = 0
        self._pose_safe_seen = False

    def reset(self, meas: Measurement) -> None:
        """Reset the supervisor and the controller from a measurement that must be valid."""
        self._init_state()
        p, v, q, g, a, om = (
            _as_vec(x, copy=True)
            for x in (meas.p_W, meas.v_W, meas.q_WB, meas.gyro_B, meas.accel_B, meas.omega_rad_s)
        )
        code = _check_groups(p, v, q, g, a, om, _NO_FT, self._buf, 1 | 2 | 8)
        reasons = [
            r
            for r in (
                _POSE_REASONS[code & 0xF],
                _IMU_REASONS[(code >> 4) & 0xF],
                _ESC_REASONS[(code >> 8) & 0xF],
            )
            if r
        ]
        if not reasons and code & _R_RENORM:
            self._count(self.counters, "quat_renormalised")
        if reasons or not math.isfinite(meas.t_s):
            raise ValueError(f"cannot initialise from an invalid measurement: {reasons}")
        self._t_last = self._t_clock = float(meas.t_s)
        self.controller.reset(meas)
        self._omega_sent[:] = np.asarray(self.controller.mem.omega_cmd, dtype=float)

    # -- records ---------------------------------------------------------------------------
    def _count(self, table: dict[str, int], key: str) -> None:
        table[key] = table.get(key, 0) + 1

    def _event(self, fault: str, state: str) -> None:
        if len(self.events) < self.cfg.max_events:
            self.events.append((self._t_clock, fault, state))
        else:
            self.events_dropped += 1

    def _reject(self, key: str) -> None:
        self._count(self.rejected, key)

    # -- validation ------------------------------------------------------------------------
    def _check_time(self, t: float) -> str | None:
        if not math.isfinite(t):
            return "timestamp_nonfinite"
        assert self._t_last is not None
        d = t - self._t_last
        if d < -1e-9:
            return "timestamp_back"
        if d <= 1e-9 and not self._first:  # the first step may reuse the reset sample
            return "timestamp_repeat"
        if d > self.cfg.max_time_jump_s:
            # Accept a forward jump only once resync_samples consecutive samples continue from
            # it, so a short burst of future timestamps cannot lock out the genuine stream.
            cand = self._t_jump
            if cand is not None and 0.0 < t - cand <= self.cfg.max_time_jump_s:
                self._jump_count += 1
                if self._jump_count >= self.cfg.resync_samples:
                    self._t_jump = None
                    self._event("timestamp", "resync")
                    return None
            else:
                self._jump_count = 1
            self._t_jump = t
            return "timestamp_jump"
        self._t_jump = None
        return None

    def _set_wall(self, wall: Any) -> None:
        b = self._buf
        if wall is None:
            b[_B_HAS_WALL] = 0.0
        else:
            b[_B_WALL_P : _B_WALL_P + 3] = np.asarray(wall.point_W, dtype=float)
            b[_B_WALL_N : _B_WALL_N + 3] = np.asarray(wall.normal_W, dtype=float)
            b[_B_HAS_WALL] = 1.0
        self._wall = wall

    def _record_code(self, code: int) -> None:
        """Counters, rejections and tier events of a non-zero period code."""
        if code & _R_RENORM:
            self._count(self.counters, "quat_renormalised")
        if code & 0xFFFF:
            for shift, group, names in (
                (0, "pose", _POSE_REASONS),
                (4, "imu", _IMU_REASONS),
                (8, "esc", _ESC_REASONS),
                (12, "ft", _FT_REASONS),
            ):
                r = (code >> shift) & 0xF
                if r:
                    self._reject(f"{group}:{names[r]}")
        if code >> _R_TIER_CHANGED & 0xF:
            for i, g in enumerate(GROUPS):
                if code >> (_R_TIER_CHANGED + i) & 1:
                    self._event(g, TIERS[code >> (_R_TIERS + 2 * i) & 3])

    def _measurement(
        self,
        meas: Measurement,
        code: int,
        converted: bool,
        missing: Collection[str],
        p: Array,
        v: Array,
        gyro: Array,
        accel: Array,
        omega: Array,
        ft: Array,
    ) -> tuple[Measurement, int, int, int]:
        """Records of the period code; the controller's measurement from good, held or
        predicted values, and the pose (3 = safe when IMU is also lost), IMU and FT tiers."""
        dt, buf = self.dt_s, self._buf
        if code:
            self._record_code(code)
        pose_t = code >> _R_TIERS & 3
        imu_t = code >> (_R_TIERS + 2) & 3
        ft_t = code >> (_R_TIERS + 4) & 3
        pose_good = pose_t == 0
        if pose_t >= 2 and imu_t >= 2:
            pose_t = 3
        # Good groups are in the state already (the kernel copied them).
        if imu_t >= 2:
            self._accel[:] = (self._G_f @ (self._omega_sent * self._omega_sent)) / self._mass
        if pose_good:
            if imu_t >= 2 and buf[_B_Q_PREV_OK]:
                self._gyro[:] = _gyro_from_quats(buf[_B_Q_PREV : _B_Q_PREV + 4], self._q, dt)
        else:
            if pose_t >= 2 and imu_t <= 1:  # dead reckoning on the IMU
                self._v[:] = self._v + (quat_to_rot(self._q) @ self._accel + G_W) * dt
            self._p[:] = self._p + self._v * dt
            self._q[:] = _integrate_quat(self._q, self._gyro, dt)
        ft_c = ft if ft_t == 0 else self._ft_held.copy() if ft_t == 1 and buf[_B_HAS_FT] else None
        wdot = meas.wdot_B if imu_t == 0 else None
        if code & _R_WDOT_INVALID:
            self._reject("imu:wdot_invalid")
            wdot = None
        esc_good = not code >> (_R_TIERS + 6) & 3
        if (
            pose_good
            and imu_t == 0
            and esc_good
            and not converted
            and not code & (_R_WDOT_INVALID | _R_RENORM)
            and (ft_t == 0 or (meas.ft_S is None and ft_c is None and "ft" not in missing))
        ):
            return meas, pose_t, imu_t, ft_t
        # This period's good arrays as they are, the held or predicted state as copies.
        if pose_good:
            p_c, v_c = p, v
        else:
            p_c, v_c = self._p.copy(), self._v.copy()
        gyro_c, accel_c = (gyro, accel) if imu_t == 0 else (self._gyro.copy(), self._accel.copy())
        return (
            Measurement(
                self._t_clock,
                p_c,
                v_c,
                self._q.copy(),
                gyro_c,
                accel_c,
                omega if esc_good else self._omega_sent.copy(),
                ft_c,
                wdot,
            ),
            pose_t,
            imu_t,
            ft_t,
        )

    # -- the period ------------------------------------------------------------------------
    def step(self, meas: Measurement, ref: Reference, missing: Collection[str] = ()) -> Command:
        """One supervised control period (see the module docstring)."""
        cfg, dt, ctrl, buf = self.cfg, self.dt_s, self.controller, self._buf
        flags = 0
        try:
            t_in = float(meas.t_s)
        except (TypeError, ValueError):
            t_in = math.nan
        t_last = self._t_last
        if t_last is not None and 1e-9 < t_in - t_last <= self._max_jump:  # the common case
            t_reason = None
            self._t_jump = None
        else:
            t_reason = self._check_time(t_in) if t_last is not None else "uninitialised"
        self._first = False
        if t_reason is None:
            self._t_last = self._t_clock = t_in
        else:
            self._t_clock += dt
            self._reject("sample:" + t_reason)
            flags |= _SAMPLE_REJECTED

        # One kernel call: validate the groups that arrived (a group missing, rejected or in a
        # rejected sample ages), age all four, check the measured and reference tips.
        ft_in, wdot_in = meas.ft_S, meas.wdot_B
        gate = 0
        if t_reason is None:
            gate = 11 if ft_in is None else 15  # pose | imu | esc (| ft)
            if wdot_in is not None:
                gate |= 16
            if missing:
                for g in GROUPS:
                    if g in missing:
                        gate &= ~_GATE[g]
        wall = ctrl.model.wall
        if wall is not self._wall:
            self._set_wall(wall)
        buf[_B_CLOCK] = self._t_clock
        p, v, q, gyro, accel, omega = (
            meas.p_W,
            meas.v_W,
            meas.q_WB,
            meas.gyro_B,
            meas.accel_B,
            meas.omega_rad_s,
        )
        ft = _NO_FT if ft_in is None else ft_in
        converted = False
        try:
            code = _period_kernel(
                p,
                v,
                q,
                gyro,
                accel,
                omega,
                ft,
                _NO_WDOT if wdot_in is None else wdot_in,
                ref.p_W,
                ref.R_WB_ref,
                buf,
                gate,
            )
        except TypeError:  # not float64 vectors: convert (an empty array = malformed)
            p, v, q, gyro, accel, omega = (_as_vec(x) for x in (p, v, q, gyro, accel, omega))
            ft = _NO_FT if ft_in is None else _as_vec(ft_in)
            code = _period_kernel(
                p,
                v,
                q,
                gyro,
                accel,
                omega,
                ft,
                _NO_WDOT if wdot_in is None else _as_vec(wdot_in),
                _as_vec(ref.p_W),
                np.ascontiguousarray(ref.R_WB_ref, dtype=float),
                buf,
                gate,
            )
            converted = True
        if not code and not converted:
            # The nominal path: every group good and ok, nothing to predict or override; the
            # controller sees exactly what arrived.
            pose_t = imu_t = ft_t = 0
            meas_c = meas
        else:
            meas_c, pose_t, imu_t, ft_t = self._measurement(
                meas, code, converted, missing, p, v, gyro, accel, omega, ft
            )
            if code & 0xFFFF:
                flags |= _CHANNEL_REJECTED
            flags |= code >> _R_FLAGS

        # Contact safety: retreat triggers and releases, then blend and wall guard.
        if wall is not None:
            why = None
            if code:
                if ft_t >= 2 and (ctrl.in_contact or ref.contact):
                    why = "ft_lost"
                elif imu_t >= 2 and (ctrl.in_contact or ref.contact):
                    why = "imu_lost"
                elif code & _R_OVERRUN:
                    why = "wall_overrun"
            if why is not None and self._override is None:
                self._start_retreat(why, ref, wall.normal_W)
            ov = self._override
            if ov is not None and why is None:
                if ov.reason == "ft_lost" and buf[_B_OK_RUN + 2] >= self._recovery_periods:
                    self._release(ref)
                elif ov.reason == "imu_lost" and buf[_B_OK_RUN + 1] >= self._recovery_periods:
                    self._release(ref)
                elif ov.reason in ("contact_lost", "wall_overrun") and not ref.contact:
                    self._release(ref)
        ref_c = ref
        if self._override is not None:
            ref_c = self._retreat_ref(ref)
            flags |= _RETREAT
            if self._override.reason == "contact_lost":
                flags |= _CONTACT_LOST
        elif self._blend is not None:
            ref_c = self._blend_ref(ref)
            flags |= _BLEND
        if wall is not None and (code & _R_GUARD or ref_c is not ref):
            ref_c, clamped = self._wall_guard(ref_c, wall)
            if clamped:
                flags |= _WALL_GUARD
                self._count(self.counters, "wall_guard")

        # The command: safe hover without pose, else the (possibly overridden) controller.
        was_contact = ctrl.in_contact
        if pose_t >= 3:
            cmd = self._safe_hover()
            status = "safe_hover"
            flags |= _SAFE_HOVER
            self._blend = None
            self._pose_safe_seen = True
        else:
            if self._pose_safe_seen:  # recovered: blend back from here
                self._pose_safe_seen = False
                self._blend = self._p - ref.p_W
                ref_c = self._blend_ref(ref)
            cmd = ctrl.step(meas_c, ref_c)
            info = cmd.info
            status = info.status
            key = self._qp_keys.get(status)
            if key is None:
                key = self._qp_keys[status] = "qp:" + status
            counters = self.counters
            counters[key] = counters.get(key, 0) + 1
            if not info.ok:
                flags |= _QP_FALLBACK
            if info.solve_time_us + info.build_time_us > cfg.qp_budget_us:
                flags |= _QP_OVER_BUDGET
                self._count(counters, "qp_over_budget")
            wants = (
                wall is not None
                and ref_c.contact
                and ft_t == 0
                and float(ref.wrench_C[0]) >= ctrl.model.contact_on_N
            )
            if not wants or ctrl.in_contact:
                self._out_of_contact_since = None
            elif was_contact and self._out_of_contact_since is None:
                self._out_of_contact_since = self._t_clock
            if (
                wall is not None
                and self._out_of_contact_since is not None
                and self._t_clock - self._out_of_contact_since >= cfg.contact_lost_s - 1e-9
                and self._override is None
            ):
                self._out_of_contact_since = None
                self._start_retreat("contact_lost", ref, wall.normal_W)

        # Output guard (see the module docstring, 6.) and the period's flags.
        om = cmd.omega_rad_s
        try:
            r = _guard_kernel(om, buf)
        except TypeError:  # not a float64 vector
            x = (
                np.asarray(om, dtype=float)
                if isinstance(om, np.ndarray) and om.shape == (6,)
                else np.full(6, math.nan)
            )  # not a speed vector: keep the last command
            r = _guard_kernel(np.ascontiguousarray(x), buf)
        saturation = cmd.saturation | (SAT_SPEED if r & 4 else 0)
        sat = cmd.saturated or saturation != 0
        if r & 3:  # changed: send (and keep the controller's memory equal to) the guarded command
            if r & 1:
                self._count(self.counters, "nonfinite_command")
            om = self._omega_sent.copy()
            self._sync_memory(om)
            flags |= _OUTPUT_CLAMPED
            self._count(self.counters, "output_clamped")
            cmd = replace(cmd, omega_rad_s=om, saturated=sat, saturation=saturation)
        else:
            if status == "safe_hover":
                self._sync_memory(om)
            if sat != cmd.saturated or saturation != cmd.saturation:
                cmd = replace(cmd, saturated=sat, saturation=saturation)
        if sat:
            self._count(self.counters, "saturated")
            self._sat_clean = 0
            flags |= _MOTOR_SATURATED
        else:
            self._sat_clean += 1
            if self._persist & _MOTOR_SATURATED and self._sat_clean < cfg.saturation_clear_periods:
                flags |= _MOTOR_SATURATED
        changed = flags ^ self._persist
        if changed:
            for f, name in _EVENT_FLAGS:
                if changed & f:
                    self._event(name, "set" if flags & f else "cleared")
            self._persist = flags
        self._flags = flags
        self.flag_log.append(flags)
        return cmd

    def _sync_memory(self, om: Array) -> None:
        mem = self.controller.mem
        mem.omega_cmd = om.copy()
        mem.omega2 = om * om

    # -- overrides -------------------------------------------------------------------------
    def _start_retreat(self, reason: str, ref: Reference, n_W: Array) -> None:
        self._override = _Override(reason, self._t_clock, self._p, ref.R_WB_ref, n_W)
        self._blend = None
        self._count(self.counters, "retreat:" + reason)
        self._event("retreat", reason)

    def _release(self, ref: Reference) -> None:
        ov = self._override
        assert ov is not None
        self._override = None
        self._blend = self._retreat_position(ov) - ref.p_W  # blend from where the retreat is
        self._event("retreat", "released")

    def _retreat_position(self, ov: _Override) -> Array:
        s = min(self.cfg.retreat_speed_m_s * (self._t_clock - ov.t0), self.cfg.retreat_distance_m)
        p: Array = ov.p0 - ov.n * s
        return p

    def _retreat_ref(self, ref: Reference) -> Reference:
        ov = self._override
        assert ov is not None
        cfg = self.cfg
        moving = cfg.retreat_speed_m_s * (self._t_clock - ov.t0) < cfg.retreat_distance_m
        z = np.zeros(3)
        return replace(
            ref,
            p_W=self._retreat_position(ov),
            v_W=-ov.n * cfg.retreat_speed_m_s if moving else z,
            a_W=z,
            j_W=z,
            R_WB_ref=ov.R,
            w_B_ref=z,
            wdot_B_ref=z,
            wddot_B_ref=z,
            wrench_C=np.zeros(6),
            wrench_dot_C=np.zeros(6),
            contact=False,
        )

    def _blend_ref(self, ref: Reference) -> Reference:
        """Task reference plus an offset e shrinking at blend_speed (|ė| = blend speed)."""
        e = self._blend
        assert e is not None
        ne = math.sqrt(float(e @ e))
        step = self.cfg.blend_speed_m_s * self.dt_s
        if ne <= step:
            self._blend = None
            return ref
        e_dot = e * (-self.cfg.blend_speed_m_s / ne)
        self._blend = e * (1.0 - step / ne)
        return replace(ref, p_W=ref.p_W + e, v_W=ref.v_W + e_dot)

    def _wall_guard(self, ref: Reference, wall: Any) -> tuple[Reference, bool]:
        try:
            d = _ref_tip_depth(ref.p_W, ref.R_WB_ref, self._buf)
        except TypeError:
            d = _ref_tip_depth(_as_vec(ref.p_W), np.ascontiguousarray(ref.R_WB_ref, dtype=float), self._buf)
        if d <= self.cfg.wall_guard_m:
            return ref, False
        n = wall.normal_W
        out = {"p_W": ref.p_W - n * (d - self.cfg.wall_guard_m)}
        for name in ("v_W", "a_W", "j_W"):
            x = getattr(ref, name)
            xn = float(x @ n)
            out[name] = x - n * xn if xn > 0.0 else x
        return replace(ref, **out), True

    # -- outputs ---------------------------------------------------------------------------
    def _safe_hover(self) -> Command:
        """Hover allocation at the last attitude, thrust = factor · m g, zero torque."""
        R = quat_to_rot(self._q)
        Gv = self._G.copy()
        Gv[:3] = R @ self._G[:3]
        rhs = np.array([0.0, 0.0, self.cfg.safe_thrust_factor * self._mass * 9.81, 0, 0, 0])
        w2 = np.linalg.solve(Gv, rhs)
        om = np.sqrt(np.clip(w2, self._w2_min, self._w2_max))
        self._count(self.counters, "safe_hover")
        return Command(self._t_clock, om, self.level, SolveInfo("safe_hover", 0, 0.0, 0.0), False, False)


def _integrate_quat(q: Array, w: Array, dt: float) -> Array:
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


def _gyro_from_quats(q0: Array, q1: Array, dt: float) -> Array:
    """Body rate that turns q0 into q1 in dt: 2 vec(q0* ⊗ q1) / dt (sign-consistent)."""
    aw, ax, ay, az = q0.tolist()
    bw, bx, by, bz = q1.tolist()
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - ax * bw - ay * bz + az * by
    y = aw * by + ax * bz - ay * bw - az * bx
    z = aw * bz - ax * by + ay * bx - az * bw
    s = 2.0 / dt if w >= 0 else -2.0 / dt
    return np.array([x * s, y * s, z * s])
