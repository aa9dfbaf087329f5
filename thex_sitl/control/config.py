"""Controller configuration: gains, weights and the formulation options of thesis 3.2.4 / 3.3.

Gains are per-axis 3-vectors (translation in W, rotation in B). Defaults place the closed-loop
poles of the error dynamics at −10 rad/s (translation) and −12 rad/s (rotation):
acceleration level s² + K_v s + K_p, jerk level s³ + K_a s² + K_v s + K_p.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.model.so3 import Array

LEVELS = ("acc", "jerk")
HOLONOMIC_OPTIONS = ("a_con", "equality", "inequality", "task", "none")
NORMAL_TARGETS = ("deflection", "surface")
OMEGA2_SOURCES = ("command", "measured")
WDOT_SOURCES = ("model", "measured", "differentiated")
CONTACT_ENTRIES = ("detect", "window")


def _v(x: float) -> Array:
    return np.full(3, float(x))


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the model and the world."""

    level: str = "jerk"
    dt_s: float = 1e-3
    solver: str = "daqp"
    # Acceleration-level PD (eq. 15): poles at -10 (translation), -12 (rotation).
    acc_kp: Array = field(default_factory=lambda: _v(100.0))
    acc_kv: Array = field(default_factory=lambda: _v(20.0))
    acc_kR: Array = field(default_factory=lambda: _v(144.0))
    acc_kw: Array = field(default_factory=lambda: _v(24.0))
    # Jerk-level PD+ (eq. 42): (s + 10)³ translation, (s + 12)³ rotation.
    jerk_kp: Array = field(default_factory=lambda: _v(1000.0))
    jerk_kv: Array = field(default_factory=lambda: _v(300.0))
    jerk_ka: Array = field(default_factory=lambda: _v(30.0))
    jerk_kR: Array = field(default_factory=lambda: _v(1728.0))
    jerk_kw: Array = field(default_factory=lambda: _v(432.0))
    jerk_kwdot: Array = field(default_factory=lambda: _v(36.0))
    # Task weights (eqs. 9, 17, 38) and a small regulariser that keeps the Hessian positive definite.
    w_motion: Array = field(default_factory=lambda: np.ones(6))
    w_wrench: float = 1.0
    w_regularization: float = 1e-6
    # Contact-wrench feedback: acc level w* = w_ref + k (w_ref − w_meas); jerk level
    # ξ̇* = ξ̇_ref + k (ξ_ref − ξ_meas) (eqs. 16 and 41 with their sign typos corrected).
    acc_k_contact: float = 0.5
    jerk_k_contact: float = 20.0
    # Jerk level: the normal-force reference is floored at f_min + this margin before γ⁻¹ (Φ ~ e^ξ
    # vanishes as f → f_min, so a reference at f_min would ask for unbounded ξ̇), and |ξ̇| is boxed.
    jerk_force_margin_N: float = 0.5
    jerk_xi_dot_max: float = 50.0
    # Normal motion in contact (a_con / j_con, eqs. 26, 43): "deflection" drives the tip to the
    # wall deflection d_ref = f_ref / k̂ that carries the force reference on the controller's
    # wall model (k̂ its stiffness_N_m), so the motion and force tasks agree in steady state;
    # "surface" is the thesis' law (d_ref = 0: it pulls the tip back to the undeformed surface and
    # leaves a steady force bias of about K_p f_ref / (k K_p + ...) — 0.03 N at 2.5 N, k = 1e4).
    normal_target: str = "deflection"
    # In contact, the tip's penetration from the position estimate is corrected by the FT's
    # (f_n / k̂, the wall model's compliance): a slow complementary filter (time constant in s;
    # 0 = off) takes out a bias of the estimate along the normal. Without it every millimetre
    # of estimate error along the normal moves the steady force by ≈ 0.1 N at k̂ = 1e4 N/m
    # (docs/px4.md, "The force through PX4": EKF2's position error made it −15 %).
    normal_bias_tau_s: float = 0.1
    # Holonomic constraint handling at the acceleration level (3.2.4). "a_con" enforces the
    # normal row of J_con only (point/full contacts leave the tangential and rotational rows to
    # the motion task); "equality"/"inequality"/"task" use every row of J_con. The jerk level
    # always uses the normal j_con replacement (eq. 43) and ignores this option.
    holonomic: str = "a_con"
    holonomic_delta: float = 0.05  # m/s², half-width for "inequality"
    w_constraint: float = 100.0  # weight for "task"
    # Jerk level: where ω² comes from, and how the angular acceleration is obtained (3.3.3).
    omega2_source: str = "command"
    wdot_source: str = "model"
    wdot_filter_hz: float = 50.0  # for "differentiated"
    # First-order low-pass on the IMU (gyro, accelerometer) and FT samples before they are used,
    # both levels alike; 0 passes them through unfiltered (the thesis describes no filter).
    imu_filter_hz: float = 0.0
    ft_filter_hz: float = 0.0
    # When the constrained formulation starts: "detect" (the thesis': the measured normal force
    # rises above the task's detect_on_N while the task wants contact, and stays above
    # detect_off_N) or "window" (whenever the task wants contact, whatever the FT sensor says:
    # the approach ends on the contact-consistent normal law, not on the free-flight reference
    # behind the wall; see docs/results.md, difference 4).
    contact_entry: str = "detect"
    # Fault handling: previous command for this many failed solves, then a hover allocation.
    hold_last_command_periods: int = 20

    def __post_init__(self) -> None:
        _choice("level", self.level, LEVELS)
        _choice("holonomic", self.holonomic, HOLONOMIC_OPTIONS)
        _choice("normal_target", self.normal_target, NORMAL_TARGETS)
        _choice("omega2_source", self.omega2_source, OMEGA2_SOURCES)
        _choice("wdot_source", self.wdot_source, WDOT_SOURCES)
        _choice("contact_entry", self.contact_entry, CONTACT_ENTRIES)
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                object.__setattr__(self, f.name, np.asarray(v, dtype=float))
                if not np.all(np.isfinite(v)):
                    raise ValueError(f"{f.name} must be finite, got {v}")

    def with_level(self, level: str) -> ControllerConfig:
        return replace(self, level=level)


def _choice(name: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ValueError(f"{name} must be one of {', '.join(valid)}; got {value!r}")


def config_from_dict(doc: dict[str, Any], source: str = "<memory>", **overrides: Any) -> ControllerConfig:
    """Build a config from a TOML-like table; unknown keys are an error naming the source."""
    valid = {f.name: f for f in fields(ControllerConfig)}
    kwargs: dict[str, Any] = {}
    for k, v in {**doc, **overrides}.items():
        if k not in valid:
            raise ValueError(f"{source}: unknown controller key '{k}' (valid: {', '.join(valid)})")
        if isinstance(v, list):
            v = np.asarray(v, dtype=float)
            if v.shape == (1,):
                v = np.full(3, v[0])
        elif isinstance(getattr(ControllerConfig(), k), np.ndarray) and isinstance(v, int | float):
            v = np.full(len(getattr(ControllerConfig(), k)), float(v))
        kwargs[k] = v
    return ControllerConfig(**kwargs)


def load_config(path: str | Path, **overrides: Any) -> ControllerConfig:
    p = Path(path)
    with p.open("rb") as fh:
        doc = tomllib.load(fh)
    return config_from_dict(doc.get("controller", doc), source=str(p), **overrides)
