"""What ``px4-sim`` puts into HIL_SENSOR / HIL_GPS besides the core's sensor suite: the
atmosphere, the earth's field, the local tangent plane, and the flight-stack noise.

Why noise a flight stack needs. PX4's ``DataValidator`` (``src/modules/sensors/data_validator``)
marks a sensor STALE when its value repeats exactly ``VALUE_EQUAL_COUNT_DEFAULT`` = 100 times in a
row. The core's sensors are noise-free by default and the plant is frozen while disarmed, so a
real PX4 sees gyro, accel, magnetometer and barometer STALE, EKF2 never aligns yaw, and arming
is denied (docs/facts.md §11). :class:`HilNoise` adds small white noise to what PX4 reads, from a
stream of its own (the run's ``SeedSequence``, third child), so the thesis' noise conditions —
drawn from the sensors' stream — and the FT samples are exactly those of ``simulate``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

EARTH_RADIUS_M = 6378137.0
STALE_REPEAT_COUNT = 100  # PX4 DataValidator VALUE_EQUAL_COUNT_DEFAULT


def isa_pressure_hpa(alt_m: float) -> float:
    """ISA troposphere static pressure (hPa) at geometric altitude ``alt_m`` (AMSL)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def isa_temperature_c(alt_m: float) -> float:
    return 15.0 - 0.0065 * alt_m


def geodetic(home: tuple[float, float, float], ned: Any) -> tuple[float, float, float]:
    """(lat°, lon°, alt m AMSL) of a local NED offset from home (local tangent plane)."""
    lat0, lon0, alt0 = home
    dlat = math.degrees(float(ned[0]) / EARTH_RADIUS_M)
    dlon = math.degrees(float(ned[1]) / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat0 + dlat, lon0 + dlon, alt0 - float(ned[2])


def mag_body_frd(q_ned_frd: Any, b_ned_gauss: Any) -> tuple[float, float, float]:
    """Body-FRD field (gauss): Bᴮ = R_NED_FRDᵀ B_NED."""
    from bridge.mavlink import codec as C

    return C._rotate_inv(q_ned_frd, b_ned_gauss)


def _preset_or_numbers(text: str, preset: str, counts: tuple[int, ...], usage: str) -> Any:
    """None for ``off``, () for ``preset`` (the class's defaults), else the comma-separated
    numbers (as many as one of ``counts``); ValueError with ``usage`` otherwise."""
    if text == "off":
        return None
    if text == preset:
        return ()
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in counts:
        raise ValueError(f"{usage}; got {text!r}")
    return vals


@dataclass(frozen=True)
class HilNoise:
    """Standard deviations of the white noise on each HIL_SENSOR field group, per sample.

    The defaults are the smallest round values a real PX4 (main of 2025-07) accepted: every
    sensor healthy, EKF2 aligned, arming and takeoff on our plant (docs/facts.md §11). They are
    well below PX4's own SIH/Gazebo noise and below the thesis' IMU condition."""

    accel_m_s2: float = 0.02
    gyro_rad_s: float = 0.002
    mag_gauss: float = 0.002
    baro_alt_m: float = 0.1

    def __post_init__(self) -> None:
        for name in ("accel_m_s2", "gyro_rad_s", "mag_gauss", "baro_alt_m"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"HilNoise.{name} must be a finite standard deviation >= 0; got {v!r}")

    @classmethod
    def parse(cls, text: str) -> HilNoise | None:
        """``off``, ``px4`` (the defaults) or ``ACCEL,GYRO,MAG,BARO`` (m/s², rad/s, gauss, m)."""
        vals = _preset_or_numbers(
            text, "px4", (4,), "HIL noise: 'off', 'px4' or four σ 'ACCEL,GYRO,MAG,BARO'"
        )
        return vals if vals is None else cls(*vals)


def hil_noise_rng(seed: int) -> np.random.Generator:
    """The flight-stack noise stream: child 2 of the run's SeedSequence (children 0 and 1 are
    the model-error and sensor streams of :func:`thex_sitl.sim.runner.spawn_rngs`)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))


@dataclass(frozen=True)
class MocapModel:
    """A motion-capture system (Vicon/OptiTrack class) streaming the body's pose to PX4.

    Labs that fly aerial manipulators at a wall fly indoors on motion capture, fused by EKF2 as
    external vision; GPS and a barometer set a centimetre floor under PX4's estimate that the
    thesis' controllers (which see the exact state) never meet. ``px4-sim --mocap`` sends the
    true pose of ``delay_s`` ago, with white noise (position σ ``pos_m`` per axis, attitude a
    body-frame rotation of σ ``att_rad`` per axis), as ODOMETRY (331, estimator VISION, local
    NED / body FRD, pose covariance σ²) every ``1/rate_hz`` s; simulator_mavlink publishes it as
    ``vehicle_visual_odometry``. PX4 must be told to fuse it: :data:`MOCAP_EKF2_PARAMS`."""

    rate_hz: float = 100.0
    pos_m: float = 0.0005
    att_rad: float = 0.002
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0.0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"MocapModel.rate_hz must be > 0; got {self.rate_hz!r}")
        for name in ("pos_m", "att_rad", "delay_s"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"MocapModel.{name} must be finite and >= 0; got {v!r}")

    @classmethod
    def parse(cls, text: str) -> MocapModel | None:
        """``off``, ``vicon`` (the defaults) or ``RATE,POS,ATT[,DELAY]`` (Hz, m, rad, s)."""
        vals = _preset_or_numbers(
            text, "vicon", (3, 4), "mocap: 'off', 'vicon' or 'RATE,POS,ATT[,DELAY]' (Hz, m, rad, s)"
        )
        return vals if vals is None else cls(*vals)

    def ekf2_params(self) -> dict[str, str]:
        """PX4 parameters that make EKF2 fly on this motion capture (set them at boot, e.g. as
        ``PX4_PARAM_<NAME>=<value>`` in PX4's environment; several need a reboot)."""
        return {**MOCAP_EKF2_PARAMS, "EKF2_EV_DELAY": f"{self.delay_s * 1e3:g}"}


# EKF2 on external vision alone: horizontal + vertical position and yaw from it (EV_CTRL bits 0,
# 1, 3), height reference vision, GNSS, barometer and magnetometer not fused, the noise floors at
# their minimum (EKF2 takes the larger of the message's variance and these).
MOCAP_EKF2_PARAMS: dict[str, str] = {
    "EKF2_EV_CTRL": "11",
    "EKF2_HGT_REF": "3",
    "EKF2_GPS_CTRL": "0",
    "EKF2_BARO_CTRL": "0",
    "EKF2_MAG_TYPE": "5",
    "EKF2_EV_NOISE_MD": "0",
    "EKF2_EVP_NOISE": "0.01",
    "EKF2_EVA_NOISE": "0.05",
}


def mocap_rng(seed: int) -> np.random.Generator:
    """The motion-capture noise stream: child 3 of the run's SeedSequence (see hil_noise_rng)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(3,)))


def perturb_quaternion(q_wxyz: Any, dtheta_rad: Any) -> tuple[float, float, float, float]:
    """q ⊗ exp(δθ/2): ``q_wxyz`` rotated by the body-frame rotation vector ``dtheta_rad``."""
    dth = np.asarray(dtheta_rad, dtype=float)
    angle = float(np.linalg.norm(dth))
    if angle == 0.0:
        return tuple(float(x) for x in q_wxyz)  # type: ignore[return-value]
    axis = dth / angle
    dw, (dx, dy, dz) = math.cos(angle / 2), axis * math.sin(angle / 2)
    w, x, y, z = (float(v) for v in q_wxyz)
    return (
        w * dw - x * dx - y * dy - z * dz,
        w * dx + x * dw + y * dz - z * dy,
        w * dy - x * dz + y * dw + z * dx,
        w * dz + x * dy - y * dx + z * dw,
    )
