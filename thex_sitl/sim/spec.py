"""What one simulation is: :class:`RunSpec` (task, level, noise, model error, seed, ...).

The same spec and seed give the same numbers bit for bit (:func:`thex_sitl.sim.runner.run`). The
string-valued options are :data:`typing.Literal` types (the values the CLI accepts), with their
choices as tuples for argparse and the campaign files.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal, get_args

import numpy as np

Level = Literal["acc", "jerk"]
Noise = Literal["none", "ft", "imu"]
ModelError = Literal["none", "M", "G"]
PlantBackend = Literal["native", "jsbsim"]
Solver = Literal["daqp", "osqp", "quadprog"]
Motors = Literal["ideal", "first_order"]

NOISE_CHOICES: tuple[str, ...] = get_args(Noise)
MODEL_ERROR_CHOICES: tuple[str, ...] = get_args(ModelError)
PLANT_CHOICES: tuple[str, ...] = get_args(PlantBackend)


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one simulation."""

    task: str = "push-and-slide"
    level: Level = "jerk"
    noise: Noise = "none"
    model_error: ModelError = "none"
    model_error_max: float = 0.07
    seed: int = 0
    solver: Solver = "daqp"
    motors: Motors = "ideal"
    plant: PlantBackend = "native"
    duration_s: float | None = None  # default: the task's
    control_rate_hz: float | None = None  # default: the task's (e.g. 250 to follow a PX4's IMU)
    # Vehicle file (default: the task file's 'vehicle' key, else the shipped fiber_thex), and
    # whether a cond(G) above thex_sitl.model.allocation.COND_G_MAX is accepted.
    vehicle: str | None = None
    allow_ill_conditioned: bool = False
    controller: dict[str, Any] = field(default_factory=dict)  # ControllerConfig overrides
    # Fault injection (thex_sitl.sim.faults: Fault or (t_start, t_end, kind, params)) and the
    # safety supervisor (thex_sitl.control.supervisor) around the controller, on by default.
    faults: tuple[Any, ...] = ()
    supervised: bool = True
    supervisor: dict[str, Any] = field(default_factory=dict)  # SupervisorConfig overrides
    # FT sensor bias and drift in the plant (N, N·m; 3 or 6 values; thex_sitl.sim.sensors.FtOffset)
    # and the controller's tare + tool compensation (thex_sitl.control.ft_compensation)
    ft_bias_S: tuple[float, ...] = ()
    ft_drift_S_per_s: tuple[float, ...] = ()
    ft_compensation: bool = False
    # The vehicle starts displaced from the task's initial pose by these offsets (position in W,
    # m; roll, pitch, yaw in deg, applied in the body frame), at rest, on the hover allocation of
    # the task's attitude; the reference still starts at the task's pose (an initial error).
    initial_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_offset_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("initial_offset_m", "initial_offset_rpy_deg"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(np.isfinite(v)):
                raise ValueError(f"{name} must be three finite numbers; got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if self.control_rate_hz is not None and not self.control_rate_hz > 0:
            raise ValueError(f"control_rate_hz must be > 0 Hz; got {self.control_rate_hz!r}")
        for name, value, valid in (
            ("noise", self.noise, NOISE_CHOICES),
            ("model_error", self.model_error, MODEL_ERROR_CHOICES),
            ("plant", self.plant, PLANT_CHOICES),
        ):
            if value not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}; got {value!r}")


def with_overrides(spec: RunSpec, **kw: Any) -> RunSpec:
    return replace(spec, **kw)
