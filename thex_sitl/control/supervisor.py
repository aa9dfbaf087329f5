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
``flag_log`` (one int per step).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, fields, replace
from enum import IntFlag
from typing import Any

import numpy as np

from thex_sitl.control.controllers import QpController
from thex_sitl.control.reference import Reference
from thex_sitl.model.so3 import Array, quat_to_rot
from thex_sitl.model.wrench import G_W
from thex_sitl.types import Command, Measurement, SolveInfo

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
_EVENT_FLAGS = tuple((int(f), str(f.name).lower()) for f in (
    FaultFlag.CONTACT_LOST, FaultFlag.BLEND, FaultFlag.SAFE_HOVER,
    FaultFlag.QP_FALLBACK, FaultFlag.QP_OVER_BUDGET, FaultFlag.MOTOR_SATURATED))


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


class _Group:
    __slots__ = ("age", "name", "t_good", "tier")

    def __init__(self, name: str) -> None:
        self.name = name
        self.age = 0  # control periods since the last good sample
        self.t_good: float | None = None  # supervisor clock of the last good sample, s
        self.tier = 0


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
        self.cfg = cfg or SupervisorConfig()
        p = controller.model.params
        self.dt_s = float(controller.cfg.dt_s)
        self.level = controller.level
        self._om_min, self._om_max = float(p.omega_min_rad_s), float(p.omega_max_rad_s)
        self._w2_min, self._w2_max = self._om_min**2, self._om_max**2
        self._rate_lo = float(p.omega2_rate_min) * self.dt_s
        self._rate_hi = float(p.omega2_rate_max) * self.dt_s
        self._ft_range = [float(p.ft_force_range_N)] * 3 + [float(p.ft_torque_range_N_m)] * 3
        self._G_f = np.asarray(controller.G, dtype=float)[:3]
        self._G = np.asarray(controller.G, dtype=float)
        self._mass = float(p.mass_kg)
        self._p_ee = np.asarray(p.p_ee_B_m, dtype=float)
        self._safe_periods = max(self.cfg.hold_periods + 1, round(self.cfg.safe_after_s / self.dt_s))
        self._recovery_periods = round(self.cfg.recovery_s / self.dt_s)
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
    def in_contact(self) -> bool:
        return self.controller.in_contact

    @property
    def last_contact_wrench_meas_C(self) -> Array:
        return self.controller.last_contact_wrench_meas_C

    # -- state -----------------------------------------------------------------------------
    def _init_state(self) -> None:
        self.groups = {g: _Group(g) for g in GROUPS}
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
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._q_prev_good: Array | None = None
        self._gyro = np.zeros(3)
        self._accel = np.zeros(3)
        self._ft: Array | None = None
        self._omega_sent = np.zeros(6)
        self._override: _Override | None = None
        self._out_of_contact_since: float | None = None  # supervisor clock, s
        self._blend: Array | None = None
        self._ok_run = {g: 0 for g in GROUPS}  # consecutive ok periods
        self._sat_clean = 0
        self._persist = 0
        self._pose_safe_seen = False

    def reset(self, meas: Measurement) -> None:
        """Reset the supervisor and the controller from a measurement that must be valid."""
        self._init_state()
        reasons = [r for r in (self._check_pose(meas), self._check_imu(meas), self._check_esc(meas))
                   if r]
        if reasons or not math.isfinite(meas.t_s):
            raise ValueError(f"cannot initialise from an invalid measurement: {reasons}")
        self._t_last = self._t_clock = float(meas.t_s)
        self.controller.reset(meas)
        self._omega_sent = np.array(self.controller.mem.omega_cmd, dtype=float)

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

    # -- validation (cheap float checks: the loop runs at 1 kHz) ------------------------------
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

    @staticmethod
    def _vec(x: object, n: int) -> Array | None:
        if type(x) is np.ndarray and x.shape == (n,) and x.dtype == np.float64:
            return x  # the common case, without a conversion
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            return None
        return a if a.shape == (n,) else None

    @staticmethod
    def _norm2(x: Array) -> float:
        """‖x‖² in Python floats: inf/NaN propagate without numpy overflow warnings."""
        total = 0.0
        for c in x.tolist():
            total += c * c
        return total

    def _check_pose(self, meas: Measurement) -> str | None:
        cfg = self.cfg
        p, v, q = self._vec(meas.p_W, 3), self._vec(meas.v_W, 3), self._vec(meas.q_WB, 4)
        if p is None or v is None or q is None:
            return "malformed"
        pp, vv, qq = self._norm2(p), self._norm2(v), self._norm2(q)  # huge values -> inf: rejected
        if not (math.isfinite(pp) and math.isfinite(vv) and math.isfinite(qq)):
            return "nonfinite"
        if pp >= cfg.p_max_m**2:
            return "p_out_of_range"
        if vv >= cfg.v_max_m_s**2:
            return "v_out_of_range"
        nq = math.sqrt(qq)
        if abs(nq - 1.0) > cfg.quat_tol:
            return "q_norm"
        self._pose_in = (p, v, q if abs(nq - 1.0) < 1e-12 else q / nq)
        if abs(nq - 1.0) >= 1e-12:
            self._count(self.counters, "quat_renormalised")
        return None

    def _check_imu(self, meas: Measurement) -> str | None:
        g, a = self._vec(meas.gyro_B, 3), self._vec(meas.accel_B, 3)
        if g is None or a is None:
            return "malformed"
        gg, aa = self._norm2(g), self._norm2(a)
        if not (math.isfinite(gg) and math.isfinite(aa)):
            return "nonfinite"
        if gg >= self.cfg.gyro_max_rad_s**2:
            return "gyro_out_of_range"
        if aa >= self.cfg.accel_max_m_s2**2:
            return "accel_out_of_range"
        self._imu_in = (g, a)
        return None

    def _check_esc(self, meas: Measurement) -> str | None:
        om = self._vec(meas.omega_rad_s, 6)
        if om is None:
            return "malformed"
        ol = om.tolist()
        if not all(math.isfinite(x) for x in ol):  # min/max would skip a NaN after the first
            return "nonfinite"
        lo, hi = min(ol), max(ol)
        if lo < 0.0 or hi > self.cfg.esc_factor * self._om_max:
            return "out_of_range"
        return None

    def _check_ft(self, ft: object) -> str | None:
        a = self._vec(ft, 6)
        if a is None:
            return "malformed"
        sat = 1.0 - self.cfg.ft_saturation_rel
        saturated = False
        for x, r in zip(a.tolist(), self._ft_range, strict=True):
            if not math.isfinite(x):
                return "nonfinite"
            ax = abs(x)
            if ax > r * (1.0 + 1e-9):
                return "out_of_range"
            if ax >= r * sat:
                saturated = True
        if saturated:
            return "saturated"
        self._ft_in = a
        return None

    # -- the period ------------------------------------------------------------------------
    def step(self, meas: Measurement, ref: Reference, missing: Collection[str] = ()) -> Command:
        """One supervised control period (see the module docstring)."""
        cfg, dt, ctrl = self.cfg, self.dt_s, self.controller
        flags = 0
        try:
            t_in = float(meas.t_s)
        except (TypeError, ValueError):
            t_in = math.nan
        t_reason = self._check_time(t_in) if self._t_last is not None else "uninitialised"
        self._first = False
        if t_reason is None:
            self._t_last = self._t_clock = t_in
        else:
            self._t_clock += dt
            self._reject("sample:" + t_reason)
            flags |= _SAMPLE_REJECTED
        fresh = t_reason is None

        # Validate each group; a group that is missing, rejected or in a rejected sample ages.
        good: dict[str, bool] = {}
        for g, check in (("pose", self._check_pose), ("imu", self._check_imu),
                         ("esc", self._check_esc)):
            ok = fresh and g not in missing
            if ok:
                reason = check(meas)
                if reason is not None:
                    self._reject(f"{g}:{reason}")
                    flags |= _CHANNEL_REJECTED
                    ok = False
            good[g] = ok
        ft_ok = fresh and "ft" not in missing and meas.ft_S is not None
        if ft_ok:
            reason = self._check_ft(meas.ft_S)
            if reason is not None:
                self._reject(f"ft:{reason}")
                flags |= _CHANNEL_REJECTED
                ft_ok = False
        good["ft"] = ft_ok
        for g in GROUPS:
            grp = self.groups[g]
            if good[g]:
                grp.age, grp.t_good = 0, self._t_clock
            else:
                # Periods by the clock, not by steps taken: a loop that falls behind (real time)
                # must not stretch the tiers.
                by_clock = (round((self._t_clock - grp.t_good) / dt)
                            if grp.t_good is not None else 0)
                grp.age = max(grp.age + 1, by_clock)
            n = grp.age
            tier = 0 if n == 0 else 1 if n <= cfg.hold_periods else 2 if n <= self._safe_periods else 3
            if tier != grp.tier:
                self._event(g, TIERS[tier])
                grp.tier = tier
            self._ok_run[g] = self._ok_run[g] + 1 if tier == 0 else 0
            flags |= _TIER_BITS[g][tier]
        pose_t, imu_t, ft_t = (self.groups[g].tier for g in ("pose", "imu", "ft"))
        if pose_t >= 2 and imu_t >= 2:
            pose_t = 3

        # Build the controller's measurement from good, held or predicted values.
        if imu_t == 0:
            self._gyro, self._accel = self._imu_in
        elif imu_t >= 2:
            self._accel = (self._G_f @ (self._omega_sent * self._omega_sent)) / self._mass
        if pose_t == 0:
            p, v, q = self._pose_in
            if imu_t >= 2 and self._q_prev_good is not None:
                self._gyro = _gyro_from_quats(self._q_prev_good, q, dt)
            self._p, self._v, self._q = p, v, q
            self._q_prev_good = q
        else:
            self._q_prev_good = None
            if pose_t >= 2 and imu_t <= 1:  # dead reckoning on the IMU
                self._v = self._v + (quat_to_rot(self._q) @ self._accel + G_W) * dt
            self._p = self._p + self._v * dt
            self._q = _integrate_quat(self._q, self._gyro, dt)
        if ft_t == 0:
            self._ft = self._ft_in
        ft = self._ft if ft_t <= 1 else None
        if good["esc"]:
            omega_meas = meas.omega_rad_s
        else:
            omega_meas = self._omega_sent
        wdot = meas.wdot_B
        wdot_ok = True
        if wdot is not None and imu_t == 0:
            w = self._vec(wdot, 3)
            if w is None or not math.isfinite(float(w @ w)):
                self._reject("imu:wdot_invalid")
                wdot = None
                wdot_ok = False
        else:
            wdot = None
        all_good = wdot_ok and fresh and good["pose"] and good["imu"] and good["esc"] and (
            ft_ok or (meas.ft_S is None and "ft" not in missing and ft is None))
        if all_good and self._pose_in[2] is meas.q_WB:
            meas_c = meas  # the nominal path: the controller sees exactly what arrived
        else:
            meas_c = Measurement(self._t_clock, self._p, self._v, self._q, self._gyro, self._accel,
                                 np.asarray(omega_meas, dtype=float), ft, wdot)

        # Contact safety: retreat triggers and releases, then blend and wall guard.
        wall = ctrl.model.wall
        if wall is not None:
            why = None
            if ft_t >= 2 and (ctrl.in_contact or ref.contact):
                why = "ft_lost"
            elif imu_t >= 2 and (ctrl.in_contact or ref.contact):
                why = "imu_lost"
            elif pose_t == 0 and wall.penetration_m(self._p + _rotate(self._q, self._p_ee)) > cfg.overrun_m:
                why = "wall_overrun"
            if why is not None and self._override is None:
                self._start_retreat(why, ref, wall.normal_W)
            ov = self._override
            if ov is not None and why is None:
                if ov.reason == "ft_lost" and self._ok_run["ft"] >= self._recovery_periods:
                    self._release(ref)
                elif ov.reason == "imu_lost" and self._ok_run["imu"] >= self._recovery_periods:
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
        if wall is not None:
            ref_c, clamped = self._wall_guard(ref_c, wall)
            if clamped:
                flags |= _WALL_GUARD
                self._count(self.counters, "wall_guard")

        # The command: safe hover without pose, else the (possibly overridden) controller.
        was_contact = ctrl.in_contact
        if pose_t >= 3:
            cmd = self._safe_hover()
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
            self._count(self.counters, "qp:" + info.status)
            if not info.ok:
                flags |= _QP_FALLBACK
            if info.solve_time_us + info.build_time_us > cfg.qp_budget_us:
                flags |= _QP_OVER_BUDGET
                self._count(self.counters, "qp_over_budget")
            wants = (wall is not None and ref_c.contact and ft_t == 0
                     and float(ref.wrench_C[0]) >= ctrl.model.contact_on_N)
            if not wants or ctrl.in_contact:
                self._out_of_contact_since = None
            elif was_contact and self._out_of_contact_since is None:
                self._out_of_contact_since = self._t_clock
            if (wall is not None and self._out_of_contact_since is not None
                    and self._t_clock - self._out_of_contact_since >= cfg.contact_lost_s - 1e-9
                    and self._override is None):
                self._out_of_contact_since = None
                self._start_retreat("contact_lost", ref, wall.normal_W)
        cmd, out_flags = self._guard_output(cmd)
        flags |= out_flags
        self._finish_flags(flags)
        return cmd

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
        return replace(ref, p_W=self._retreat_position(ov),
                       v_W=-ov.n * cfg.retreat_speed_m_s if moving else z, a_W=z, j_W=z,
                       R_WB_ref=ov.R, w_B_ref=z, wdot_B_ref=z, wddot_B_ref=z,
                       wrench_C=np.zeros(6), wrench_dot_C=np.zeros(6), contact=False)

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
        n = wall.normal_W
        d = wall.penetration_m(ref.p_W + ref.R_WB_ref @ self._p_ee)
        if d <= self.cfg.wall_guard_m:
            return ref, False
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
        return Command(self._t_clock, om, self.level, SolveInfo("safe_hover", 0, 0.0, 0.0),
                       False, False)

    def _guard_output(self, cmd: Command) -> tuple[Command, int]:
        flags = 0
        om = cmd.omega_rad_s
        changed = False
        s = float(om.sum()) if isinstance(om, np.ndarray) and om.shape == (6,) else math.nan
        if not math.isfinite(s):
            om = self._omega_sent.copy()
            self._count(self.counters, "nonfinite_command")
            changed = True
        ol = om.tolist()
        lo_v, hi_v = min(ol), max(ol)
        if lo_v < self._om_min or hi_v > self._om_max:
            om = np.clip(om, self._om_min, self._om_max)
            changed = True
        if self.level == "jerk":
            prev2 = self._omega_sent * self._omega_sent
            w2 = om * om
            dl = (w2 - prev2).tolist()
            tol = self.cfg.rate_tol
            if min(dl) < self._rate_lo - tol or max(dl) > self._rate_hi + tol:
                dw = w2 - prev2
                w2 = np.clip(prev2 + np.clip(dw, self._rate_lo, self._rate_hi),
                             self._w2_min, self._w2_max)
                om = np.sqrt(w2)
                changed = True
        if changed or cmd.info.status == "safe_hover":
            mem = self.controller.mem  # keep the controller's memory equal to what was sent
            mem.omega_cmd = om.copy()
            mem.omega2 = om * om
        if changed:
            flags |= _OUTPUT_CLAMPED
            self._count(self.counters, "output_clamped")
        if changed:
            ol = om.tolist()
            lo_v, hi_v = min(ol), max(ol)
        sat = cmd.saturated or hi_v >= self._om_max * (1 - 1e-4) or lo_v <= self._om_min * (1 + 1e-4)
        if sat:
            self._count(self.counters, "saturated")
            self._sat_clean = 0
            flags |= _MOTOR_SATURATED
        else:
            self._sat_clean += 1
            if (self._persist & _MOTOR_SATURATED
                    and self._sat_clean < self.cfg.saturation_clear_periods):
                flags |= _MOTOR_SATURATED
        self._omega_sent = om
        if changed or sat != cmd.saturated:
            cmd = replace(cmd, omega_rad_s=om, saturated=sat)
        return cmd, flags

    def _finish_flags(self, flags: int) -> None:
        changed = (flags ^ self._persist)
        if changed:
            for f, name in _EVENT_FLAGS:
                if changed & f:
                    self._event(name, "set" if flags & f else "cleared")
        self._persist = flags
        self._flags = flags
        self.flag_log.append(flags)


def _integrate_quat(q: Array, w: Array, dt: float) -> Array:
    """q ⊗ exp(½ w dt) to first order, renormalised."""
    qw, qx, qy, qz = q.tolist()
    hx, hy, hz = (0.5 * dt * float(c) for c in w)
    out = np.array([qw - qx * hx - qy * hy - qz * hz, qx + qw * hx + qy * hz - qz * hy,
                    qy + qw * hy - qx * hz + qz * hx, qz + qw * hz + qx * hy - qy * hx])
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


def _rotate(q: Array, v: Array) -> Array:
    """R(q) v for a unit quaternion (w, x, y, z), on floats."""
    w, x, y, z = q.tolist()
    vx, vy, vz = v.tolist()
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array([vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz,
                     vz + w * tz + x * ty - y * tx])
