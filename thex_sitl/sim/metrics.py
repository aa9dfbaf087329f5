"""Metrics of a closed-loop run: the thesis' RMS columns plus propeller-speed continuity and QP time.

Definitions (documented in the README):
- RMS_x, RMS_y, RMS_z: RMS over the whole run of p_ref − p (m, inertial frame).
- RMS_φ, RMS_θ, RMS_ψ: RMS of the components of the attitude error vmap(R_ref, R) (rad, body frame).
- RMS_wrench: RMS over the samples where the task wants contact of ‖w_sel − w_ref,sel‖ (N / N m),
  with w the *true* contact wrench (C frame) and sel the contact type's components.
- max_domega: max over the run of max_i |ω_i(k) − ω_i(k−1)| of the commands (rad/s per step);
  max_omega_dot = max_domega / dt (rad/s²); the same restricted to ±window around each instant at
  which true contact is made or broken (``contact_*``).
- Contact diagnostics (issue 16, docs/results.md "Why our figures differ"), computed alongside and
  never entering the thesis' columns: the wrench RMS split into the first ``TRANSIENT_S`` after
  the first true contact (``rms_wrench_transient``) and the other wanted-contact samples
  (``rms_wrench_rest``); the wrench RMS over the samples whose normal-force reference is at least
  ``loaded_floor_N`` (``rms_wrench_loaded``) and the mean normal-force error there
  (``force_bias_loaded_N``, true − reference), and the same over the loaded samples where the
  reference is steady (``force_bias_steady_N``: no change from the previous sample; what "pushes
  with the chosen force" means, ramps left out); the CoM's speed along the wall normal at the first
  true contact (``impact_speed_m_s``), the largest true normal force (``peak_normal_force_N``) and
  the steps flown in the constrained formulation before the first true contact
  (``early_contact_mode_steps``) and the steps in true contact, while the task wants it, flown
  in the free-flight formulation (``dropped_contact_mode_steps``: the measured force fell below
  the detection hysteresis).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.model.so3 import Array
from thex_sitl.sim.runlog import RunLog
from thex_sitl.sim.task import Task
from thex_sitl.types import SAT_CONTACT, SAT_RATE, SAT_SPEED

CONTACT_WINDOW_S = 0.05
#: The contact transient of the diagnostics: this long after the first true contact.
TRANSIENT_S = 0.5
#: A run with more saturated steps than this share says so in its summary.
SATURATION_WARN_SHARE = 0.05


@dataclass(frozen=True)
class RunMetrics:
    rms_x: float
    rms_y: float
    rms_z: float
    rms_phi: float
    rms_theta: float
    rms_psi: float
    rms_wrench: float | None
    max_domega_rad_s: float
    max_omega_dot_rad_s2: float
    contact_events: int
    contact_max_domega_rad_s: float | None
    qp_time_median_us: float
    qp_time_p99_us: float
    solver_failures: int
    saturated_steps: int
    duration_s: float
    steps: int
    saturated_speed_steps: int = 0  # a rotor at ω_min or ω_max
    saturated_rate_steps: int = 0  # a rotor's d(ω²)/dt at the thrust-rate limit (jerk level)
    saturated_contact_steps: int = 0  # a face of the contact-stability set (K rows / ξ̇ bound)
    vehicle: str = ""  # VehicleParams.name
    vehicle_file: str = ""  # the vehicle file as named by the user (thex_sitl.sim.builders.vehicle_label)
    # Contact diagnostics (module docstring); None without contact or without such samples.
    rms_wrench_transient: float | None = None
    rms_wrench_rest: float | None = None
    rms_wrench_loaded: float | None = None
    force_bias_loaded_N: float | None = None
    force_bias_steady_N: float | None = None
    impact_speed_m_s: float | None = None
    peak_normal_force_N: float | None = None
    early_contact_mode_steps: int = 0
    dropped_contact_mode_steps: int = 0

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def _rms(x: Array) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def compute_metrics(
    t_s: Array,
    p_err: Array,
    att_err: Array,
    wrench_err_norm: Array,
    wants_contact: Array,
    omega_cmd: Array,
    true_contact: Array,
    qp_us: Array,
    solved: Array,
    saturated: Array,
    saturation: Array | None = None,
) -> RunMetrics:
    """All arrays are per control step (length N); p_err and att_err are (N, 3); ``saturation``
    holds the bits of thex_sitl.types.SAT_* per step."""
    bits = np.zeros(len(t_s), dtype=np.int64) if saturation is None else saturation.astype(np.int64)
    steps = np.diff(t_s)
    dt = float(np.median(steps)) if steps.size and np.median(steps) > 0 else 1.0  # control period
    d_om = np.abs(np.diff(omega_cmd, axis=0)).max(axis=1) if len(t_s) > 1 else np.zeros(1)
    events = np.flatnonzero(np.diff(true_contact.astype(np.int8)) != 0) + 1
    contact_max = None
    if events.size:
        half = max(1, round(CONTACT_WINDOW_S / dt))
        mask = np.zeros(len(d_om), dtype=bool)
        for e in events:
            mask[max(0, e - 1 - half) : e - 1 + half] = True
        contact_max = float(d_om[mask].max())
    wants = np.asarray(wants_contact, dtype=bool)
    rms_w = _rms(wrench_err_norm[wants]) if np.any(wants) else None
    return RunMetrics(
        rms_x=_rms(p_err[:, 0]),
        rms_y=_rms(p_err[:, 1]),
        rms_z=_rms(p_err[:, 2]),
        rms_phi=_rms(att_err[:, 0]),
        rms_theta=_rms(att_err[:, 1]),
        rms_psi=_rms(att_err[:, 2]),
        rms_wrench=rms_w,
        max_domega_rad_s=float(d_om.max()),
        max_omega_dot_rad_s2=float(d_om.max() / dt),
        contact_events=int(events.size),
        contact_max_domega_rad_s=contact_max,
        qp_time_median_us=float(np.median(qp_us)) if qp_us.size else float("nan"),
        qp_time_p99_us=float(np.percentile(qp_us, 99)) if qp_us.size else float("nan"),
        solver_failures=int(np.count_nonzero(np.logical_not(solved))),
        saturated_steps=int(np.count_nonzero(saturated)),
        saturated_speed_steps=int(np.count_nonzero(bits & SAT_SPEED)),
        saturated_rate_steps=int(np.count_nonzero(bits & SAT_RATE)),
        saturated_contact_steps=int(np.count_nonzero(bits & SAT_CONTACT)),
        duration_s=float(t_s[-1] - t_s[0] + dt) if len(t_s) else 0.0,  # a flight stopped
        # before its first step (SIGTERM right after arming) still gets its metrics
        steps=len(t_s),
    )


@dataclass(frozen=True)
class ContactSeries:
    """Per-step series the contact diagnostics need (length N)."""

    f_ref_n: Array  # normal-force reference, N
    f_true_n: Array  # true normal force, N
    v_n: Array  # CoM velocity along the wall normal, m/s
    ctrl_contact: Array  # the controller used its constrained formulation
    loaded_floor_N: float  # samples with f_ref_n at or above this are "loaded"


def contact_diagnostics(
    t_s: Array, wrench_err_norm: Array, wants_contact: Array, true_contact: Array, cs: ContactSeries
) -> dict[str, Any]:
    """The contact-diagnostic fields of :class:`RunMetrics` (module docstring)."""
    out: dict[str, Any] = {}
    wants: Any = np.asarray(wants_contact, dtype=bool)
    if not np.any(wants):
        return out
    touched = np.flatnonzero(true_contact)
    if touched.size:
        k0 = int(touched[0])
        trans = wants & (t_s >= t_s[k0]) & (t_s < t_s[k0] + TRANSIENT_S)
        rest = wants & ~trans
        out["rms_wrench_transient"] = _rms(wrench_err_norm[trans]) if trans.any() else None
        out["rms_wrench_rest"] = _rms(wrench_err_norm[rest]) if rest.any() else None
        out["impact_speed_m_s"] = float(cs.v_n[k0])
        out["early_contact_mode_steps"] = int(np.count_nonzero(cs.ctrl_contact[:k0]))
        touching = np.logical_and(wants, np.asarray(true_contact, dtype=bool))
        out["dropped_contact_mode_steps"] = int(
            np.count_nonzero(np.logical_and(touching, np.logical_not(cs.ctrl_contact)))
        )
    else:  # never touched: everything the task wanted is "rest"
        out["rms_wrench_rest"] = _rms(wrench_err_norm[wants])
        out["early_contact_mode_steps"] = int(np.count_nonzero(cs.ctrl_contact))
    loaded = wants & (cs.f_ref_n >= cs.loaded_floor_N)
    if loaded.any():
        out["rms_wrench_loaded"] = _rms(wrench_err_norm[loaded])
        out["force_bias_loaded_N"] = float(np.mean(cs.f_true_n[loaded] - cs.f_ref_n[loaded]))
        steady = loaded & (np.abs(np.diff(cs.f_ref_n, prepend=np.nan)) <= 1e-9)
        if steady.any():
            out["force_bias_steady_N"] = float(np.mean(cs.f_true_n[steady] - cs.f_ref_n[steady]))
    out["peak_normal_force_N"] = float(np.max(cs.f_true_n))
    return out


def format_summary(m: RunMetrics, title: str) -> str:
    """One screen of text: the thesis' columns, continuity, QP time."""

    def f(x: float | None) -> str:
        return "      -   " if x is None else f"{x:10.4e}"

    lines = [
        title,
        *([f"  vehicle {m.vehicle} ({m.vehicle_file})"] if m.vehicle else []),
        "  RMS_x      RMS_y      RMS_z      RMS_phi    RMS_theta  RMS_psi    RMS_wrench",
        "  "
        + " ".join(
            f(v) for v in (m.rms_x, m.rms_y, m.rms_z, m.rms_phi, m.rms_theta, m.rms_psi, m.rms_wrench)
        ),
        f"  propeller speeds: max |Δω| per step {m.max_domega_rad_s:.3f} rad/s "
        f"(max |ω̇| {m.max_omega_dot_rad_s2:.0f} rad/s²)",
        f"  around {m.contact_events} contact make/break events: max |Δω| per step "
        + ("-" if m.contact_max_domega_rad_s is None else f"{m.contact_max_domega_rad_s:.3f} rad/s"),
        f"  QP (build + solve): median {m.qp_time_median_us:.1f} µs, p99 {m.qp_time_p99_us:.1f} µs; "
        f"solver failures {m.solver_failures}",
        f"  saturated steps {m.saturated_steps} (speed {m.saturated_speed_steps}, rate "
        f"{m.saturated_rate_steps}, contact-stability set {m.saturated_contact_steps})",
    ]
    share = m.saturated_steps / m.steps if m.steps else 0.0
    if share > SATURATION_WARN_SHARE:
        lines.append(
            f"  WARNING: {100 * share:.1f} % of the steps saturated (more than "
            f"{100 * SATURATION_WARN_SHARE:g} %): the task asks for more than the vehicle "
            "or the contact can give; the figures above are limited by the bounds"
        )
    return "\n".join(lines)


def estimate_metrics(log: RunLog, task: Task) -> dict[str, float | None]:
    """The RMS on what the controller flew on (its position estimate, its FT reading) beside
    the true ones: the gap is the estimator's share of the error (attitude estimates are not
    logged)."""
    sel = list(task.contact.contact_type.selected)
    werr = np.linalg.norm(log.wrench_meas_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    m = compute_metrics(
        log.t_s,
        log.p_ref_W - log.p_meas_W,
        log.att_err_B,
        werr,
        log.wants_contact,
        log.omega_cmd,
        log.true_contact,
        log.qp_build_us + log.qp_solve_us,
        log.qp_solved,
        log.saturated,
        log.saturation,
    )
    return {"rms_x": m.rms_x, "rms_y": m.rms_y, "rms_z": m.rms_z, "rms_wrench": m.rms_wrench}


def metrics_of(log: RunLog, task: Task) -> RunMetrics:
    """The run's metrics from its log (thex_sitl.sim.metrics documents the definitions)."""
    sel = list(task.contact.contact_type.selected)
    werr = np.linalg.norm(log.wrench_true_C[:, sel] - log.wrench_ref_C[:, sel], axis=1)
    m = compute_metrics(
        log.t_s,
        log.p_ref_W - log.p_W,
        log.att_err_B,
        werr,
        log.wants_contact,
        log.omega_cmd,
        log.true_contact,
        log.qp_build_us + log.qp_solve_us,
        log.qp_solved,
        log.saturated,
        log.saturation,
    )
    if task.wall is None:
        return m
    # Loaded: the normal-force reference at or above the jerk level's default floor (f_min + its
    # margin), where neither level's floor shapes what it pushes.
    floor = task.contact.f_min_N + ControllerConfig().jerk_force_margin_N
    cs = ContactSeries(
        log.wrench_ref_C[:, 0],
        log.wrench_true_C[:, 0],
        log.v_W @ task.wall.R_WC[:, 0],
        log.ctrl_contact,
        floor,
    )
    return replace(m, **contact_diagnostics(log.t_s, werr, log.wants_contact, log.true_contact, cs))
