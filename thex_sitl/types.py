"""Values that cross module boundaries: true state, measurements, commands, solver reports.

Frames: W inertial, z up (gravity -z), B body FLU at the CoM, C contact frame of the wall
(x_C is the wall normal pointing *into* the wall), S the FT sensor frame.
Contact wrench sign (used everywhere): ``w_con`` is the wrench the end-effector applies *to the
environment*; the robot feels its opposite. In steady pushing f_x^C = +f_ref > 0 and the FT
sensor (aligned with the stick) reads a positive force along its x axis.

The per-period values (State, Measurement, SolveInfo, Command, and Reference in
thex_sitl.control.reference) are values: build a new one (``dataclasses.replace``), never assign
to a field of one that was handed to you. They are slotted but not ``frozen`` dataclasses on
purpose: a frozen one costs about 1 µs more to build, and the closed loop builds several per
1 ms period on a budget of 40 µs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from thex_sitl.model.so3 import Array


@dataclass(slots=True)
class State:
    """True rigid-body and rotor state of the plant."""

    t_s: float
    p_W: Array  # m, CoM position
    v_W: Array  # m/s, CoM velocity
    q_WB: Array  # unit quaternion (w, x, y, z), body -> world
    w_B: Array  # rad/s, body angular rate
    omega_rad_s: Array  # (6,) rad/s, actual propeller speeds


@dataclass(slots=True)
class Measurement:
    """What the controller receives in one control period (any field may be noisy or stale).

    ``ft_S`` is None when no FT sample is available; ``wdot_B`` is None unless a sensor (or the
    simulator, as an oracle) provides angular acceleration.
    """

    t_s: float
    p_W: Array  # m, motion capture / odometry
    v_W: Array  # m/s
    q_WB: Array  # (w, x, y, z)
    gyro_B: Array  # rad/s, IMU angular rate
    accel_B: Array  # m/s², IMU specific force f = Rᵀ(a - g_W)
    omega_rad_s: Array  # (6,) rad/s, measured propeller speeds (ESC telemetry)
    ft_S: Array | None  # (6,) [N; N m] wrench applied to the environment, sensor frame & origin
    wdot_B: Array | None = None  # rad/s², angular acceleration if measured


@dataclass(slots=True)
class SolveInfo:
    """Report of one QP solve."""

    status: str  # "solved", "infeasible", "max_iter", "numerical_error", "fallback", ...
    iterations: int
    eq_residual: float  # ‖A_eq u − b_eq‖_∞ in the problem's own (scaled) units
    solve_time_us: float
    build_time_us: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "solved"


@dataclass(slots=True)
class Command:
    """Propeller-speed setpoint produced by a controller."""

    t_s: float
    omega_rad_s: Array  # (6,) rad/s, within the vehicle's limits
    level: str  # "acc" or "jerk"
    info: SolveInfo
    in_contact: bool = False  # the controller used its constrained formulation
    saturated: bool = False  # a bound was active: saturation != 0
    saturation: int = 0  # which bounds: SAT_SPEED | SAT_RATE | SAT_CONTACT bits


#: Bits of Command.saturation: a rotor at a speed limit (ω_min, ω_max); a rotor's d(ω²)/dt at
#: the hardware thrust-rate limit (jerk level); a face of the contact-stability set active
#: (acceleration level: a row of the linearised K; jerk level: a ξ̇ bound).
SAT_SPEED, SAT_RATE, SAT_CONTACT = 1, 2, 4


def as_array(x: object, n: int, name: str) -> Array:
    """Float array of shape (n,), with a clear error otherwise."""
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    return a
