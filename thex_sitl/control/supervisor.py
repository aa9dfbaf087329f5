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
test run in one compiled kernel (:func:`~thex_sitl.control.supervisor_checks.period_kernel`,
numba) that returns a packed code, 0 on the nominal path; step 6 is a second kernel
(:func:`~thex_sitl.control.supervisor_checks.guard_kernel`). Limits and state live in one record
(:data:`~thex_sitl.control.supervisor_checks.SUPERVISOR_DTYPE`, named fields, passed to the
kernels as its float64 view). On the nominal path the controller gets the arriving measurement
unchanged and no array is allocated; a non-zero code takes the Python path that names the
reasons, records the events and builds the held or predicted measurement.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from thex_sitl.control.controllers import QpController
from thex_sitl.control.reference import Reference
from thex_sitl.control.supervisor_checks import (
    CODE_GUARD,
    CODE_OVERRUN,
    CODE_RENORM,
    CODE_WDOT_INVALID,
    DEGRADED,
    FT,
    GATE,
    GATE_ESC,
    GATE_FT,
    GATE_IMU,
    GATE_POSE,
    GATE_WDOT,
    GROUPS,
    HOLD,
    IMU,
    OK,
    OUT_AT_BOUND,
    OUT_CHANGED,
    OUT_NONFINITE,
    REASON_MASK,
    REASONS_ALL,
    SAFE,
    SHIFT_ESC,
    SHIFT_FLAGS,
    SHIFT_FT,
    SHIFT_IMU,
    SHIFT_POSE,
    SHIFT_TIER_CHANGED,
    SHIFT_TIERS,
    STATE_START,
    TIER_CHANGED_ALL,
    TIER_MASK,
    TIERS,
    FaultFlag,
    new_record,
    slot,
)
from thex_sitl.control.supervisor_checks import ESC_REASONS as _ESC_REASONS
from thex_sitl.control.supervisor_checks import FT_REASONS as _FT_REASONS
from thex_sitl.control.supervisor_checks import IMU_REASONS as _IMU_REASONS
from thex_sitl.control.supervisor_checks import POSE_REASONS as _POSE_REASONS
from thex_sitl.control.supervisor_checks import check_groups as _check_groups
from thex_sitl.control.supervisor_checks import guard_kernel as _guard_kernel
from thex_sitl.control.supervisor_checks import period_kernel as _period_kernel
from thex_sitl.control.supervisor_checks import ref_tip_depth as _ref_tip_depth
from thex_sitl.control.supervisor_checks import tip_depth_q as _tip_depth_q  # noqa: F401 (tests)
from thex_sitl.control.supervisor_overrides import (
    Retreat,
    blend_toward,
    clamp_to_wall,
    gyro_from_quats,
    hover_speeds,
    integrate_quat,
)
from thex_sitl.model.so3 import Array, quat_to_rot
from thex_sitl.model.wrench import G_W
from thex_sitl.types import SAT_SPEED, Command, Measurement, SolveInfo

__all__ = ["GROUPS", "TIERS", "FaultFlag", "SafetySupervisor", "SupervisorConfig"]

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
# The reason tables by position in the packed code (group name for ``rejected``).
_REASON_TABLES = (
    (SHIFT_POSE, "pose", _POSE_REASONS),
    (SHIFT_IMU, "imu", _IMU_REASONS),
    (SHIFT_ESC, "esc", _ESC_REASONS),
    (SHIFT_FT, "ft", _FT_REASONS),
)
_GATE_ALL_BUT_FT = GATE_POSE | GATE_IMU | GATE_ESC
_GATE_ALL = _GATE_ALL_BUT_FT | GATE_FT
# Beside the kernel's code (bits 0-41): the inputs were not float64 vectors and were converted.
_CONVERTED = 1 << 62
# The record's flat float64 slots written on the hot path (a field write by name costs more).
_CLOCK = slot("clock")
_B_JERK = slot("jerk")  # the output guard's jerk-level switch (the guard kernel test sets it)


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


_EMPTY = np.zeros(0)
_NO_FT = np.zeros(6)
_NO_WDOT = np.zeros(3)

# The six vectors of a period the kernel checked (p, v, gyro, accel, omega, ft), as given or converted.
_Vectors = tuple[Array, Array, Array, Array, Array, Array]


def _as_vec(x: object, copy: bool = False) -> Array:
    """A float64 1-D C array of x, or an empty one (malformed) when x is not a vector."""
    try:
        a = np.array(x, dtype=float) if copy else np.ascontiguousarray(x, dtype=float)
    except (TypeError, ValueError):
        return _EMPTY
    return a if a.ndim == 1 else _EMPTY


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
        # The record (limits and state, supervisor_checks.SUPERVISOR_DTYPE) and its float64 view
        # (what the kernels take).
        self._rec, self._buf = new_record()
        r = self._rec[0]
        r["p_max2"], r["v_max2"], r["quat_tol"] = cfg.p_max_m**2, cfg.v_max_m_s**2, cfg.quat_tol
        r["gyro_max2"], r["accel_max2"] = cfg.gyro_max_rad_s**2, cfg.accel_max_m_s2**2
        r["esc_hi"] = cfg.esc_factor * self._om_max
        ft_range = np.array([float(p.ft_force_range_N)] * 3 + [float(p.ft_torque_range_N_m)] * 3)
        r["ft_out"], r["ft_sat"] = ft_range * (1.0 + 1e-9), ft_range * (1.0 - cfg.ft_saturation_rel)
        r["dt"], r["hold"], r["safe"] = self.dt_s, cfg.hold_periods, self._safe_periods
        r["overrun"], r["guard"] = cfg.overrun_m, cfg.wall_guard_m
        r["p_ee"] = self._p_ee
        r["om_min"], r["om_max"] = self._om_min, self._om_max
        r["w2_min"], r["w2_max"] = self._w2_min, self._w2_max
        r["rate_lo"], r["rate_hi"] = self._rate_lo, self._rate_hi
        r["rate_lo_tol"], r["rate_hi_tol"] = self._rate_lo - cfg.rate_tol, self._rate_hi + cfg.rate_tol
        r["sat_hi"], r["sat_lo"] = self._om_max * (1 - 1e-4), self._om_min * (1 + 1e-4)
        r["jerk"] = 1.0 if self.level == "jerk" else 0.0
        # Views of the record's state fields (the kernels update them in place); the measurement
        # state (p, v, q, gyro, accel, ft) is handed out as copies only.
        rec = self._rec
        self._omega_sent = rec["sent"][0]  # the output guard writes it
        self._p, self._v, self._q = rec["p"][0], rec["v"][0], rec["q"][0]
        self._gyro, self._accel = rec["gyro"][0], rec["accel"][0]
        self._ft_held, self._q_prev = rec["ft"][0], rec["q_prev"][0]
        self._tier, self._ok_run = rec["tier"][0], rec["ok_run"][0]
        self._wall: Any = None  # the wall whose plane is in the record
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
        return {g: TIERS[int(self._tier[i])] for i, g in enumerate(GROUPS)}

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
        self._buf[STATE_START:] = 0.0
        r = self._rec[0]
        r["t_good"] = math.nan
        r["q_norm"] = 1.0
        self._q[0] = 1.0  # identity attitude until the first good pose
        self._override: Retreat | None = None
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
        code = _check_groups(p, v, q, g, a, om, _NO_FT, self._buf, _GATE_ALL_BUT_FT)
        reasons = [
            r
            for r in (
                _POSE_REASONS[(code >> SHIFT_POSE) & REASON_MASK],
                _IMU_REASONS[(code >> SHIFT_IMU) & REASON_MASK],
                _ESC_REASONS[(code >> SHIFT_ESC) & REASON_MASK],
            )
            if r
        ]
        if not reasons and code & CODE_RENORM:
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

    # -- the period ------------------------------------------------------------------------
    def step(self, meas: Measurement, ref: Reference, missing: Collection[str] = ()) -> Command:
        """One supervised control period (see the module docstring): the sample's timestamp,
        the compiled checks, contact safety, the command, the output guard, the period's flags."""
        try:
            t_in = float(meas.t_s)
        except (TypeError, ValueError):
            t_in = math.nan
        t_last = self._t_last
        if t_last is not None and 1e-9 < t_in - t_last <= self._max_jump:  # the common case
            self._t_jump = None
            self._first = False
            self._t_last = self._t_clock = t_in
            flags = 0
        else:
            flags = self._accept_time(t_in)
        wall = self.controller.model.wall
        if wall is not self._wall:
            self._set_wall(wall)
        code = self._check(meas, ref, not flags, missing)
        if not code:
            # The nominal path: every group good and ok, nothing to predict or override; the
            # controller sees exactly what arrived.
            pose_t = imu_t = ft_t = OK
            meas_c = meas
        else:
            converted = bool(code & _CONVERTED)
            code &= ~_CONVERTED
            meas_c, pose_t, imu_t, ft_t = self._measurement(meas, code, converted, missing)
            if code & REASONS_ALL:
                flags |= _CHANNEL_REJECTED
            flags |= code >> SHIFT_FLAGS
        if code or self._override is not None or self._blend is not None:
            ref_c, f_ref = self._contact_safety(ref, code, imu_t, ft_t, wall)
            flags |= f_ref
        else:  # nothing to trigger, release, blend or clamp
            ref_c = ref
        cmd, f_cmd = self._command(meas_c, ref, ref_c, pose_t, ft_t, wall)
        cmd, f_out = self._guard_output(cmd, pose_t >= SAFE)
        flags |= f_cmd | f_out
        changed = flags ^ self._persist
        if changed:
            self._flag_events(flags, changed)
        self._flags = flags
        self.flag_log.append(flags)
        return cmd

    # -- 1. timestamp ----------------------------------------------------------------------
    def _accept_time(self, t_in: float) -> int:
        """The sample time outside the common case (``step`` handles that: a step forward of at
        most max_time_jump_s): advance the supervisor clock to it when it is accepted (returns 0),
        else by dt (the rejection counted; returns the SAMPLE_REJECTED flag)."""
        t_reason = self._check_time(t_in) if self._t_last is not None else "uninitialised"
        self._first = False
        if t_reason is None:
            self._t_last = self._t_clock = t_in
            return 0
        self._t_clock += self.dt_s
        self._reject("sample:" + t_reason)
        return _SAMPLE_REJECTED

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

    # -- 2.-3. validation and tiers (one kernel call) --------------------------------------
    def _set_wall(self, wall: Any) -> None:
        r = self._rec[0]
        if wall is None:
            r["has_wall"] = 0.0
        else:
            r["wall_point"] = np.asarray(wall.point_W, dtype=float)
            r["wall_normal"] = np.asarray(wall.normal_W, dtype=float)
            r["has_wall"] = 1.0
        self._wall = wall

    def _check(self, meas: Measurement, ref: Reference, accepted: bool, missing: Collection[str]) -> int:
        """Validate the groups that arrived (a group missing, rejected or in a rejected sample
        ages), age all four, check the measured and reference tips: the packed period code, with
        the _CONVERTED bit when the inputs had to be converted (:meth:`_vectors` does it again)."""
        ft_in, wdot_in = meas.ft_S, meas.wdot_B
        gate = 0
        if accepted:
            gate = _GATE_ALL_BUT_FT if ft_in is None else _GATE_ALL
            if wdot_in is not None:
                gate |= GATE_WDOT
            if missing:
                for g in GROUPS:
                    if g in missing:
                        gate &= ~GATE[g]
        buf = self._buf
        buf[_CLOCK] = self._t_clock
        p, v, q, gyro, accel, omega = (
            meas.p_W,
            meas.v_W,
            meas.q_WB,
            meas.gyro_B,
            meas.accel_B,
            meas.omega_rad_s,
        )
        ft = _NO_FT if ft_in is None else ft_in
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
            return code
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
            return code | _CONVERTED

    @staticmethod
    def _vectors(meas: Measurement, converted: bool) -> _Vectors:
        """The vectors the kernel checked: p, v, gyro, accel, omega, ft (zeros when absent)."""
        xs = (meas.p_W, meas.v_W, meas.gyro_B, meas.accel_B, meas.omega_rad_s)
        p, v, gyro, accel, omega = (_as_vec(x) for x in xs) if converted else xs
        ft = _NO_FT if meas.ft_S is None else _as_vec(meas.ft_S) if converted else meas.ft_S
        return p, v, gyro, accel, omega, ft

    def _record_code(self, code: int) -> None:
        """Counters, rejections and tier events of a non-zero period code."""
        if code & CODE_RENORM:
            self._count(self.counters, "quat_renormalised")
        if code & REASONS_ALL:
            for shift, group, names in _REASON_TABLES:
                r = (code >> shift) & REASON_MASK
                if r:
                    self._reject(f"{group}:{names[r]}")
        if code & TIER_CHANGED_ALL:
            for i, g in enumerate(GROUPS):
                if code >> (SHIFT_TIER_CHANGED + i) & 1:
                    self._event(g, TIERS[code >> (SHIFT_TIERS + 2 * i) & TIER_MASK])

    def _measurement(
        self, meas: Measurement, code: int, converted: bool, missing: Collection[str]
    ) -> tuple[Measurement, int, int, int]:
        """Records of the period code; the controller's measurement from good, held or
        predicted values, and the pose (SAFE when IMU is also lost), IMU and FT tiers."""
        p, v, gyro, accel, omega, ft = self._vectors(meas, converted)
        dt = self.dt_s
        if code:
            self._record_code(code)
        pose_t = code >> SHIFT_TIERS & TIER_MASK
        imu_t = code >> (SHIFT_TIERS + 2 * IMU) & TIER_MASK
        ft_t = code >> (SHIFT_TIERS + 2 * FT) & TIER_MASK
        esc_good = not code >> (SHIFT_TIERS + 2 * 3) & TIER_MASK
        pose_good = pose_t == OK
        if pose_t >= DEGRADED and imu_t >= DEGRADED:
            pose_t = SAFE
        # Good groups are in the state already (the kernel copied them).
        if imu_t >= DEGRADED:
            self._accel[:] = (self._G_f @ (self._omega_sent * self._omega_sent)) / self._mass
        if pose_good:
            if imu_t >= DEGRADED and self._rec[0]["q_prev_ok"]:
                self._gyro[:] = gyro_from_quats(self._q_prev, self._q, dt)
        else:
            if pose_t >= DEGRADED and imu_t <= HOLD:  # dead reckoning on the IMU
                self._v[:] = self._v + (quat_to_rot(self._q) @ self._accel + G_W) * dt
            self._p[:] = self._p + self._v * dt
            self._q[:] = integrate_quat(self._q, self._gyro, dt)
        has_ft = self._rec[0]["has_ft"]
        ft_c = ft if ft_t == OK else self._ft_held.copy() if ft_t == HOLD and has_ft else None
        wdot = meas.wdot_B if imu_t == OK else None
        if code & CODE_WDOT_INVALID:
            self._reject("imu:wdot_invalid")
            wdot = None
        if (
            pose_good
            and imu_t == OK
            and esc_good
            and not converted
            and not code & (CODE_WDOT_INVALID | CODE_RENORM)
            and (ft_t == OK or (meas.ft_S is None and ft_c is None and "ft" not in missing))
        ):
            return meas, pose_t, imu_t, ft_t
        # This period's good arrays as they are, the held or predicted state as copies.
        if pose_good:
            p_c, v_c = p, v
        else:
            p_c, v_c = self._p.copy(), self._v.copy()
        gyro_c, accel_c = (gyro, accel) if imu_t == OK else (self._gyro.copy(), self._accel.copy())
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

    # -- 4. contact safety -----------------------------------------------------------------
    def _contact_safety(
        self, ref: Reference, code: int, imu_t: int, ft_t: int, wall: Any
    ) -> tuple[Reference, int]:
        """Retreat triggers and releases, then blend and wall guard: the reference the
        controller gets and the flags they set."""
        ctrl, flags = self.controller, 0
        if wall is not None:
            why = None
            if code:
                if ft_t >= DEGRADED and (ctrl.in_contact or ref.contact):
                    why = "ft_lost"
                elif imu_t >= DEGRADED and (ctrl.in_contact or ref.contact):
                    why = "imu_lost"
                elif code & CODE_OVERRUN:
                    why = "wall_overrun"
            if why is not None and self._override is None:
                self._start_retreat(why, ref, wall.normal_W)
            ov = self._override
            if ov is not None and why is None:
                if ov.reason == "ft_lost" and self._ok_run[FT] >= self._recovery_periods:
                    self._release(ref)
                elif ov.reason == "imu_lost" and self._ok_run[IMU] >= self._recovery_periods:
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
        if wall is not None and (code & CODE_GUARD or ref_c is not ref):
            ref_c, clamped = self._wall_guard(ref_c, wall)
            if clamped:
                flags |= _WALL_GUARD
                self._count(self.counters, "wall_guard")
        return ref_c, flags

    # -- 5. the command --------------------------------------------------------------------
    def _command(
        self, meas_c: Measurement, ref: Reference, ref_c: Reference, pose_t: int, ft_t: int, wall: Any
    ) -> tuple[Command, int]:
        """Safe hover without pose, else the (possibly overridden) controller; the QP's record
        and the contact-lost trigger. Returns the command and the flags set."""
        cfg, ctrl, flags = self.cfg, self.controller, 0
        was_contact = ctrl.in_contact
        if pose_t >= SAFE:
            self._blend = None
            self._pose_safe_seen = True
            return self._safe_hover(), _SAFE_HOVER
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
            and ft_t == OK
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
        return cmd, flags

    # -- 6. output guard and the period's flags --------------------------------------------
    def _guard_output(self, cmd: Command, safe_hover: bool) -> tuple[Command, int]:
        """The guarded command (see the module docstring, 6.) and the flags it sets."""
        flags = 0
        om = cmd.omega_rad_s
        try:
            r = _guard_kernel(om, self._buf)
        except TypeError:  # not a float64 vector
            x = (
                np.asarray(om, dtype=float)
                if isinstance(om, np.ndarray) and om.shape == (6,)
                else np.full(6, math.nan)
            )  # not a speed vector: keep the last command
            r = _guard_kernel(np.ascontiguousarray(x), self._buf)
        saturation = cmd.saturation | (SAT_SPEED if r & OUT_AT_BOUND else 0)
        sat = cmd.saturated or saturation != 0
        if r & (OUT_NONFINITE | OUT_CHANGED):
            # changed: send (and keep the controller's memory equal to) the guarded command
            if r & OUT_NONFINITE:
                self._count(self.counters, "nonfinite_command")
            om = self._omega_sent.copy()
            self._sync_memory(om)
            flags |= _OUTPUT_CLAMPED
            self._count(self.counters, "output_clamped")
            cmd = replace(cmd, omega_rad_s=om, saturated=sat, saturation=saturation)
        else:
            if safe_hover:
                self._sync_memory(om)
            if sat != cmd.saturated or saturation != cmd.saturation:
                cmd = replace(cmd, saturated=sat, saturation=saturation)
        if sat:
            self._count(self.counters, "saturated")
            self._sat_clean = 0
            flags |= _MOTOR_SATURATED
        else:
            self._sat_clean += 1
            if self._persist & _MOTOR_SATURATED and self._sat_clean < self.cfg.saturation_clear_periods:
                flags |= _MOTOR_SATURATED
        return cmd, flags

    def _flag_events(self, flags: int, changed: int) -> None:
        """Events of the flags that changed; the flags persist until they change again."""
        for f, name in _EVENT_FLAGS:
            if changed & f:
                self._event(name, "set" if flags & f else "cleared")
        self._persist = flags

    def _sync_memory(self, om: Array) -> None:
        mem = self.controller.mem
        mem.omega_cmd = om.copy()
        mem.omega2 = om * om

    # -- overrides -------------------------------------------------------------------------
    def _start_retreat(self, reason: str, ref: Reference, n_W: Array) -> None:
        self._override = Retreat(reason, self._t_clock, self._p, ref.R_WB_ref, n_W)
        self._blend = None
        self._count(self.counters, "retreat:" + reason)
        self._event("retreat", reason)

    def _release(self, ref: Reference) -> None:
        ov = self._override
        assert ov is not None
        self._override = None
        cfg = self.cfg  # blend from where the retreat is
        self._blend = ov.position(self._t_clock, cfg.retreat_speed_m_s, cfg.retreat_distance_m) - ref.p_W
        self._event("retreat", "released")

    def _retreat_ref(self, ref: Reference) -> Reference:
        ov = self._override
        assert ov is not None
        return ov.reference(ref, self._t_clock, self.cfg.retreat_speed_m_s, self.cfg.retreat_distance_m)

    def _blend_ref(self, ref: Reference) -> Reference:
        """Task reference plus the blend offset, which shrinks at blend_speed."""
        e = self._blend
        assert e is not None
        ref_b, self._blend = blend_toward(ref, e, self.cfg.blend_speed_m_s, self.dt_s)
        return ref_b

    def _wall_guard(self, ref: Reference, wall: Any) -> tuple[Reference, bool]:
        try:
            d = _ref_tip_depth(ref.p_W, ref.R_WB_ref, self._buf)
        except TypeError:
            d = _ref_tip_depth(_as_vec(ref.p_W), np.ascontiguousarray(ref.R_WB_ref, dtype=float), self._buf)
        if d <= self.cfg.wall_guard_m:
            return ref, False
        return clamp_to_wall(ref, wall.normal_W, d, self.cfg.wall_guard_m), True

    # -- outputs ---------------------------------------------------------------------------
    def _safe_hover(self) -> Command:
        """Hover allocation at the last attitude, thrust = factor · m g, zero torque."""
        thrust = self.cfg.safe_thrust_factor * self._mass * 9.81
        om = hover_speeds(self._q, self._G, thrust, self._w2_min, self._w2_max)
        self._count(self.counters, "safe_hover")
        return Command(self._t_clock, om, self.level, SolveInfo("safe_hover", 0, 0.0, 0.0), False, False)
