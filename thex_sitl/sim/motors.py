"""Motor (propeller-speed) models of the plant: what the rotors actually do with a speed command.

Two models, selectable by name with :func:`make_motors`:

- ``"ideal"``: ω = clip(ω_cmd, ω_min, ω_max), instantly (the thesis' results used ideal actuators).
- ``"first_order"``: τ ω̇ = ω_cmd − ω with speed limits and the vehicle's thrust-rate limits.

Both flag ``saturated`` when a speed or rate limit was active on the last step. Speeds are in
rad/s, per rotor, shape (6,). The per-step update is a compiled kernel
(:mod:`thex_sitl.sim.plant_kernels`).
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.sim import plant_kernels as pk
from thex_sitl.types import as_array


@runtime_checkable
class MotorModel(Protocol):
    """Maps propeller-speed commands to actual speeds, one control period at a time."""

    def reset(self, omega0: Array) -> None:
        """Set the actual speeds (rad/s, (6,), finite and >= 0; not clipped)."""
        ...

    def step(self, omega_cmd: Array, dt_s: float) -> Array:
        """Advance ``dt_s`` seconds under the command (rad/s, (6,)); return the final speeds."""
        ...

    @property
    def omega_rad_s(self) -> Array:
        """Current actual speeds (rad/s, (6,)); a copy."""
        ...

    @property
    def saturated(self) -> bool:
        """A speed or rate limit was active on the last step."""
        ...


def _check_speeds(omega: object, name: str) -> Array:
    w = as_array(omega, 6, name)
    if not np.all(np.isfinite(w)) or np.any(w < 0.0):
        raise ValueError(f"{name} must be finite and >= 0 rad/s, got {w.tolist()}")
    return w.copy()


_F64 = np.dtype(np.float64)


def command_array(omega_cmd: Array) -> Array:
    """The command as a float64 (6,) array for the kernels (no copy if it already is one)."""
    if type(omega_cmd) is not np.ndarray or omega_cmd.dtype is not _F64:
        omega_cmd = np.asarray(omega_cmd, dtype=float)
    if omega_cmd.shape != (6,):
        n = omega_cmd.shape[0] if omega_cmd.ndim else 0
        raise ValueError(f"omega_cmd must have 6 entries, got {n}")
    return omega_cmd


class _KernelMotors:
    """Common part of the built-in models: speeds and constants in float64 arrays that a compiled
    kernel updates (:mod:`thex_sitl.sim.plant_kernels`)."""

    KERNEL: int  # which kernel steps the model (plant_kernels.MOTOR_*)

    def __init__(self, params: VehicleParams) -> None:
        self._lo = float(params.omega_min_rad_s)
        self._hi = float(params.omega_max_rad_s)
        self._m = np.zeros(pk.N_MOTOR)
        self._m[pk.M_LO], self._m[pk.M_HI] = self._lo, self._hi
        self._omega = np.full(6, self._lo)
        self._saturated = False
        self._adopted = False

    def reset(self, omega0: Array) -> None:
        self._omega[:] = _check_speeds(omega0, "omega0")  # in place: the storage may be adopted
        self._saturated = False

    def adopt_storage(self, omega: Array, consts: Array) -> bool:
        """Keep the speeds and kernel constants in the given (6,) and (N_MOTOR,) arrays (a
        plant's store, so its kernel steps this model in the same call: :attr:`KERNEL` says which
        model, ``prepare`` must precede each such step, and the plant sets ``saturated``).
        False, and nothing changes, if another plant already holds this model's storage."""
        if self._adopted:
            return False
        omega[:] = self._omega
        consts[:] = self._m
        self._omega, self._m, self._adopted = omega, consts, True
        return True

    def prepare(self, dt_s: float) -> None:
        """Set the per-step constants for steps of ``dt_s`` (none by default)."""

    @property
    def omega_rad_s(self) -> Array:
        return self._omega.copy()

    @property
    def saturated(self) -> bool:
        return self._saturated


class IdealMotors(_KernelMotors):
    """ω = clip(ω_cmd, ω_min, ω_max), reached instantly (no dynamics)."""

    KERNEL = pk.MOTOR_IDEAL

    def step(self, omega_cmd: Array, dt_s: float) -> Array:
        self._saturated = pk.ideal_motors(self._omega, command_array(omega_cmd), self._m)
        return self._omega.copy()


class FirstOrderMotors(_KernelMotors):
    """First-order lag τ ω̇ = ω_cmd − ω with speed and thrust-rate limits.

    Per step of length Δt, for each rotor:

    1. the command is clipped to [ω_min, ω_max];
    2. exact discretisation of the lag: ω⁺ = ω_c + (ω − ω_c) e^{−Δt/τ};
    3. rate limit from the thrust-rate limits Ḟ ∈ [Ḟ_min, Ḟ_max] (N/s, per rotor). With
       F = c_f ω², ω̇ = Ḟ / (2 c_f ω); integrated over the step this is
       ω⁺² − ω² ∈ [Ḟ_min, Ḟ_max] Δt / c_f, which is what is enforced (exact in thrust,
       and well defined at ω = 0);

    The lag moves ω towards the clipped command and the rate limit only slows it, so a rotor that
    starts inside [ω_min, ω_max] stays inside; one reset outside (e.g. at rest) returns at the
    rate limit rather than jumping.
    """

    KERNEL = pk.MOTOR_FIRST_ORDER

    def __init__(self, params: VehicleParams, time_constant_s: float | None = None) -> None:
        tau = params.motor_time_constant_s if time_constant_s is None else time_constant_s
        if not (math.isfinite(tau) and tau > 0.0):
            raise ValueError(f"time_constant_s must be > 0, got {tau}")
        super().__init__(params)
        self.time_constant_s = float(tau)
        self._dw2_min_per_s = float(params.omega2_rate_min)  # (rad/s)²/s, < 0
        self._dw2_max_per_s = float(params.omega2_rate_max)  # (rad/s)²/s, > 0
        self._dt = -1.0  # step length the per-step constants in _m are for

    def prepare(self, dt_s: float) -> None:
        """Per-step constants for steps of dt_s (recomputed only when dt_s changes)."""
        if dt_s != self._dt:
            if not dt_s > 0.0:
                raise ValueError(f"dt_s must be > 0, got {dt_s}")
            self._m[pk.M_DECAY] = math.exp(-dt_s / self.time_constant_s)
            self._m[pk.M_DW2_MIN] = self._dw2_min_per_s * dt_s
            self._m[pk.M_DW2_MAX] = self._dw2_max_per_s * dt_s
            self._dt = dt_s

    def step(self, omega_cmd: Array, dt_s: float) -> Array:
        self.prepare(dt_s)
        self._saturated = pk.first_order_motors(self._omega, command_array(omega_cmd), self._m)
        return self._omega.copy()


MOTOR_MODELS: dict[str, type[IdealMotors] | type[FirstOrderMotors]] = {
    "ideal": IdealMotors,
    "first_order": FirstOrderMotors,
}


def make_motors(name: str, params: VehicleParams) -> MotorModel:
    """Motor model by name: ``"ideal"`` or ``"first_order"``."""
    try:
        cls = MOTOR_MODELS[name]
    except KeyError:
        choices = ", ".join(repr(k) for k in MOTOR_MODELS)
        raise ValueError(f"unknown motor model {name!r}; choose one of {choices}") from None
    return cls(params)
