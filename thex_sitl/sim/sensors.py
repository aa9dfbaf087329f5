"""Sensors of the simulated vehicle: true signals from the plant plus noise, bias and saturation.

Noise semantics. A :class:`NoiseSpec` gives either a standard deviation ``std`` (per sample) or a
Simulink-style ``power``: the "Noise power" of Simulink's Band-Limited White Noise block, i.e. the
height of the power spectral density (unit² · s). That block draws independent Gaussian samples
of variance ``power / Ts`` at its sample time Ts, so

    σ = √(power / Ts),

with Ts the sensor suite's noise sample time (default: the control period ``dt_s``). At
Ts = 1 ms the thesis' FT power 0.01 gives σ ≈ 3.16 N (N m on the torque axes) and its IMU power
0.001 gives σ = 1 m/s² (accelerometer) and 1 rad/s (gyro): halving Ts multiplies σ by √2.

Randomness comes only from the ``numpy.random.Generator`` passed in. Every
:meth:`SensorSuite.measure` draws one fixed-size block of standard normals (all channels, even
noiseless ones), so the noise of one channel does not depend on which other channels are noisy
(common random numbers across noise configurations), and the same seed reproduces a run bit
for bit.

Channels (sizes): position 3, velocity 3, attitude 3 (small-angle rotation vector, body frame:
q_meas = q ⊗ exp(δθ)), gyro 3, accelerometer 3, propeller speeds 6, FT force 3, FT torque 3,
angular acceleration 3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from thex_sitl.model.allocation import GRAVITY_M_S2
from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, hat
from thex_sitl.sim import plant_kernels as pk
from thex_sitl.sim import sensor_kernels as sk
from thex_sitl.sim.plant import Plant
from thex_sitl.types import Measurement, State

# Layout of the per-sample standard-normal block: (channel, size), in draw order.
_CHANNELS: tuple[tuple[str, int], ...] = (
    ("position", 3),
    ("velocity", 3),
    ("attitude", 3),
    ("gyro", 3),
    ("accel", 3),
    ("omega", 6),
    ("ft_force", 3),
    ("ft_torque", 3),
    ("wdot", 3),
)
_N_NOISE = sum(n for _, n in _CHANNELS)
assert _N_NOISE == 30  # measure() uses the fixed offsets of this layout


@dataclass(frozen=True)
class NoiseSpec:
    """Additive Gaussian noise of one channel: give ``power`` (Simulink) or ``std``, not both.

    power: PSD height of Simulink's Band-Limited White Noise (unit² · s); σ = √(power / Ts).
    std:   per-sample standard deviation (channel units).
    bias:  constant offset (channel units), a scalar for every axis or one value per axis.
    """

    power: float | None = None
    std: float | None = None
    bias: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.power is not None and self.std is not None:
            raise ValueError("NoiseSpec: give either power or std, not both")
        for name in ("power", "std"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"NoiseSpec: {name} must be finite and >= 0, got {v!r}")
        if self.bias is not None and not isinstance(self.bias, int | float):
            object.__setattr__(self, "bias", tuple(float(b) for b in self.bias))

    def std_at(self, sample_time_s: float) -> float:
        """Per-sample standard deviation at sample time Ts (s)."""
        if not sample_time_s > 0.0:
            raise ValueError(f"sample_time_s must be > 0, got {sample_time_s}")
        if self.power is not None:
            return math.sqrt(self.power / sample_time_s)
        return 0.0 if self.std is None else float(self.std)

    def bias_vector(self, n: int) -> Array:
        """The bias as an (n,) array (zeros if none)."""
        if self.bias is None:
            return np.zeros(n)
        if isinstance(self.bias, int | float):
            return np.full(n, float(self.bias))
        b = np.asarray(self.bias, dtype=float)
        if b.shape != (n,):
            raise ValueError(f"NoiseSpec: bias must be a scalar or have {n} entries, got {b.shape}")
        return b


NO_NOISE = NoiseSpec()


class SensedPlant(Protocol):
    """What the sensors read from a plant (:class:`~thex_sitl.sim.plant.Plant` or a backend)."""

    @property
    def state(self) -> State: ...

    def accelerations(self) -> tuple[Array, Array]: ...

    def contact_wrench_C(self) -> Array: ...


@dataclass(frozen=True)
class SensorConfig:
    """Noise of every channel (default: none) and which optional samples exist.

    ft_enabled: an FT sample is produced (else ``Measurement.ft_S`` is None).
    wdot_enabled: an angular-acceleration sample is produced (else ``Measurement.wdot_B`` is None).
    """

    position: NoiseSpec = field(default=NO_NOISE)  # m
    velocity: NoiseSpec = field(default=NO_NOISE)  # m/s
    attitude: NoiseSpec = field(default=NO_NOISE)  # rad, small-angle rotation about body axes
    gyro: NoiseSpec = field(default=NO_NOISE)  # rad/s
    accel: NoiseSpec = field(default=NO_NOISE)  # m/s², specific force
    omega: NoiseSpec = field(default=NO_NOISE)  # rad/s, propeller speeds
    ft_force: NoiseSpec = field(default=NO_NOISE)  # N
    ft_torque: NoiseSpec = field(default=NO_NOISE)  # N m
    wdot: NoiseSpec = field(default=NO_NOISE)  # rad/s²
    ft_enabled: bool = True
    wdot_enabled: bool = False


THESIS_NOISE_POWER_FT = 0.01  # Simulink noise power on the six FT channels (thesis, section 5)
THESIS_NOISE_POWER_IMU = 0.001  # Simulink noise power on the IMU accelerations (thesis, section 5)


def thesis_noise(name: str) -> SensorConfig:
    """The thesis' noise cases (section 5), Simulink "power" semantics (variance = power / Ts).

    ``"none"``; ``"ft"``: power 0.01 on the three FT force and three FT torque channels;
    ``"imu"``: power 0.001 on the three accelerometer channels and on the angular-acceleration
    channel (the latter only matters when that sample is enabled and used). The gyro stays
    exact: in the thesis, "IMU information is not included at the acceleration level" (3.3.4)
    although that level feeds back ω, so its IMU signals are the accelerations a_meas and ω̇_meas
    that only the jerk level consumes (3.3.3). Position, velocity, attitude, gyro and propeller
    speeds stay exact in all three cases.
    """
    if name == "none":
        return SensorConfig()
    if name == "ft":
        ft = NoiseSpec(power=THESIS_NOISE_POWER_FT)
        return SensorConfig(ft_force=ft, ft_torque=ft)
    if name == "imu":
        imu = NoiseSpec(power=THESIS_NOISE_POWER_IMU)
        return SensorConfig(accel=imu, wdot=imu)
    raise ValueError(f"unknown thesis noise case {name!r}; choose one of 'none', 'ft', 'imu'")


@dataclass(frozen=True)
class FtOffset:
    """Bias and drift of the FT sensor: it reads ``+ bias_S + drift_S_per_s · t`` (N, N·m, per
    axis fx fy fz tx ty tz; t the simulation time, s). Empty tuples: none."""

    bias_S: tuple[float, ...] = ()
    drift_S_per_s: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("bias_S", "drift_S_per_s"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) not in (0, 3, 6) or not all(math.isfinite(x) for x in v):
                raise ValueError(f"FtOffset.{name}: 3 (force) or 6 finite values, got {v!r}")
            object.__setattr__(self, name, v + (0.0,) * (6 - len(v)) if v else ())

    def __bool__(self) -> bool:
        return any(self.bias_S) or any(self.drift_S_per_s)

    def at(self, t_s: float) -> Array:
        out = np.zeros(6)
        if self.bias_S:
            out += self.bias_S
        if self.drift_S_per_s:
            out += np.asarray(self.drift_S_per_s) * t_s
        return out


def tool_load_S(params: VehicleParams, R_WB: Array, w_B: Array, a_W: Array, wdot_B: Array) -> Array:
    """What the FT sensor reads from the tool beyond it (6,) [N; N·m], sensor frame and origin.

    World-frame Newton for the tool (point mass m_t at r = ``p_tool_B_m`` from the CoM): its
    acceleration a_t = a_W + R (ω̇ × r + ω × (ω × r)); the sensor carries F_W = m_t (a_t − g_W)
    (in the convention of ``ft_S``: the wrench passed on outward, so at hover it reads +m_t g up);
    f_S = R_SB Rᵀ F_W, m_S = R_SB ((r − p_ft_B) × Rᵀ F_W).
    """
    m = float(params.tool_mass_kg)
    if m == 0.0:
        return np.zeros(6)
    r = params.p_tool_B_m
    w, wd = np.asarray(w_B, dtype=float), np.asarray(wdot_B, dtype=float)
    a_t = np.asarray(a_W, dtype=float) + R_WB @ (np.cross(wd, r) + np.cross(w, np.cross(w, r)))
    F_B = R_WB.T @ (m * (a_t - np.array([0.0, 0.0, -GRAVITY_M_S2])))
    R_SB = np.asarray(params.R_B_ft, dtype=float).T
    M_B = np.cross(r - np.asarray(params.p_ft_B_m, dtype=float), F_B)
    return np.concatenate([R_SB @ F_B, R_SB @ M_B])


def _rot(q: Array) -> Array:
    """R_WB of a unit quaternion."""
    R = np.empty((3, 3))
    sk.rot_into(np.ascontiguousarray(q, dtype=float), R)
    return R


class SensorSuite:
    """Samples a :class:`~thex_sitl.sim.plant.Plant` into a :class:`~thex_sitl.types.Measurement`.

    Signals (true value, then + noise + bias):

    - motion capture: p_W, v_W, q_WB (attitude noise as a body-frame small rotation);
    - IMU: gyro_B = ω_B, accel_B = Rᵀ (a_W − g_W) (specific force; +g along body z at hover);
    - ESC telemetry: propeller speeds;
    - FT sensor (origin ``params.p_ft_B_m``, axes ``params.R_B_ft``): the wrench the end-effector
      applies to the environment, read from ``plant.contact_wrench_C()`` (C frame, moments about
      the tip) and the wall's R_WC: with f_B = Rᵀ R_WC f_C and m_tip_B = Rᵀ R_WC m_C,
      f_S = R_B_ftᵀ f_B and m_S = R_B_ftᵀ (m_tip_B + (p_ee_B − p_ft_B) × f_B). The stick is
      massless (no inertial load). Each axis saturates at ±``ft_force_range_N`` /
      ±``ft_torque_range_N_m`` after the noise;
    - optional ω̇_B (true angular acceleration), off by default.

    :meth:`measure` is one compiled kernel (:func:`thex_sitl.sim.sensor_kernels.sense`) on the
    plant's truth vector (read directly from a :class:`~thex_sitl.sim.plant.Plant`, assembled
    from the :class:`SensedPlant` protocol otherwise); the fields of a Measurement are views of
    one fresh buffer.
    """

    def __init__(
        self,
        params: VehicleParams,
        config: SensorConfig,
        rng: np.random.Generator,
        dt_s: float,
        sample_time_s: float | None = None,
        wall: Wall | None = None,
        ft_offset: FtOffset | None = None,
    ) -> None:
        """``sample_time_s``: Ts of the noise (default ``dt_s``). ``wall``: whose contact frame
        the plant's wrench is expressed in; default: the plant's own ``wall`` attribute.
        ``ft_offset``: the FT sensor's bias and drift. A tool (``params.tool_mass_kg`` > 0) and an
        offset are added to the FT sample after the kernel, then clipped to the range again;
        without them the sample is the kernel's, bit for bit."""
        self._ft_offset = ft_offset if ft_offset else None
        self._ft_extra = params.tool_mass_kg > 0.0 or self._ft_offset is not None
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.params = params
        self.config = config
        self.dt_s = float(dt_s)
        self.sample_time_s = self.dt_s if sample_time_s is None else float(sample_time_s)
        self._rng = rng
        self._wall = wall
        std = []
        bias = []
        for name, n in _CHANNELS:
            spec: NoiseSpec = getattr(config, name)
            std.append(np.full(n, spec.std_at(self.sample_time_s)))
            bias.append(spec.bias_vector(n))
        self._std = np.concatenate(std)
        self._bias = np.concatenate(bias)
        self._attitude_noisy = bool(np.any(self._std[6:9] != 0.0) or np.any(self._bias[6:9] != 0.0))
        self._R_ft_B = np.asarray(params.R_B_ft, dtype=float).T.copy()  # body -> sensor
        # (p_ee − p_ft)^ in sensor axes: m_S = R_ft_B (r × f_B)
        r = np.asarray(params.p_ee_B_m, dtype=float) - np.asarray(params.p_ft_B_m, dtype=float)
        self._M_ft = self._R_ft_B @ hat(r)
        self._ft_range = np.array([params.ft_force_range_N] * 3 + [params.ft_torque_range_N_m] * 3)
        c = np.zeros(sk.N_SENSOR)
        c[sk.S_STD : sk.S_STD + 30] = self._std
        c[sk.S_BIAS : sk.S_BIAS + 30] = self._bias
        c[sk.S_R_FT_B : sk.S_R_FT_B + 9] = self._R_ft_B.ravel()
        c[sk.S_M_FT : sk.S_M_FT + 9] = self._M_ft.ravel()
        c[sk.S_FT_RANGE : sk.S_FT_RANGE + 6] = self._ft_range
        c[sk.S_ATT_NOISY] = float(self._attitude_noisy)
        c[sk.S_FT] = float(config.ft_enabled)
        self._consts = c
        self._consts_wall: object = False  # the wall whose R_WC is in _consts (False: none yet)
        self._z = c[sk.S_Z : sk.S_Z + _N_NOISE]  # the standard-normal block, drawn in place
        self._truth = np.empty(pk.N_TRUTH)  # truth vector of plants other than Plant

    def _use_wall(self, plant: SensedPlant) -> None:
        """Put the R_WC of the wall the contact wrench is expressed in into the constants."""
        wall = self._wall if self._wall is not None else getattr(plant, "wall", None)
        if wall is self._consts_wall:
            return
        c = self._consts
        c[sk.S_HAS_WALL] = 0.0 if wall is None else 1.0
        if wall is not None:
            c[sk.S_R_WC : sk.S_R_WC + 9] = np.asarray(wall.R_WC, dtype=float).ravel()
        self._consts_wall = wall

    def _truth_of(self, plant: SensedPlant) -> tuple[float, Array]:
        """(t_s, truth vector in the plant_kernels T_* layout) of any plant."""
        if isinstance(plant, Plant):
            return plant._t, plant._truth  # read only here (same package; saves a view)
        st = plant.state
        a_W, wdot_B = plant.accelerations()
        tv = self._truth
        tv[0:3], tv[3:6], tv[6:10], tv[10:13] = st.p_W, st.v_W, st.q_WB, st.w_B
        tv[pk.T_OMEGA : pk.T_OMEGA + 6] = st.omega_rad_s
        tv[pk.T_ACC : pk.T_ACC + 3] = a_W
        tv[pk.T_WDOT : pk.T_WDOT + 3] = wdot_B
        tv[pk.T_WC : pk.T_WC + 6] = plant.contact_wrench_C()
        return st.t_s, tv

    def ft_true_S(self, plant: SensedPlant, R_WB: Array | None = None) -> Array:
        """Noise-free, unsaturated FT wrench (6,) [N; N m] in the sensor frame and origin."""
        w_C = np.ascontiguousarray(plant.contact_wrench_C(), dtype=float)
        self._use_wall(plant)
        R = _rot(plant.state.q_WB) if R_WB is None else np.asarray(R_WB, dtype=float)
        out = np.empty(6)
        if sk.ft_true(R, w_C, self._consts, out) != 0:
            raise ValueError("SensorSuite: the plant reports a contact wrench but no wall is known")
        return out

    def measure(self, plant: SensedPlant) -> Measurement:
        """One sample of every channel at the plant's current state."""
        t_s, truth = self._truth_of(plant)
        self._use_wall(plant)
        self._rng.standard_normal(out=self._z)
        b = np.empty(sk.N_MEAS)
        if sk.sense(truth, self._consts, b) != 0:
            raise ValueError("SensorSuite: the plant reports a contact wrench but no wall is known")
        cfg = self.config
        if self._ft_extra and cfg.ft_enabled:
            ft = b[22:28]
            R = _rot(truth[6:10])
            ft += tool_load_S(
                self.params, R, truth[10:13], truth[pk.T_ACC : pk.T_ACC + 3], truth[pk.T_WDOT : pk.T_WDOT + 3]
            )
            if self._ft_offset is not None:
                ft += self._ft_offset.at(t_s)
            np.clip(ft, -self._ft_range, self._ft_range, out=ft)
        return Measurement(
            t_s=t_s,
            p_W=b[0:3],
            v_W=b[3:6],
            q_WB=b[6:10],
            gyro_B=b[10:13],
            accel_B=b[13:16],
            omega_rad_s=b[16:22],
            ft_S=b[22:28] if cfg.ft_enabled else None,
            wdot_B=b[28:31] if cfg.wdot_enabled else None,
        )
