"""What ``px4-sim`` puts into HIL_SENSOR / HIL_GPS besides the core's sensor suite: the
atmosphere, the earth's field, the local tangent plane, and the flight-stack noise.

Why noise a flight stack needs. PX4's ``DataValidator`` (``src/modules/sensors/data_validator``)
marks a sensor STALE when its value repeats exactly ``VALUE_EQUAL_COUNT_DEFAULT`` = 100 times in a
row. The core's sensors are noise-free by default and the plant is frozen while disarmed, so a
real PX4 sees gyro, accel, magnetometer and barometer STALE, EKF2 never aligns yaw, and arming
is denied (REFERENCE §11). :class:`HilNoise` adds small white noise to what PX4 reads, from a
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
    from bridge import codec as C

    return C._rotate_inv(q_ned_frd, b_ned_gauss)


@dataclass(frozen=True)
class HilNoise:
    """Standard deviations of the white noise on each HIL_SENSOR field group, per sample.

    The defaults are the smallest round values a real PX4 (main of 2025-07) accepted: every
    sensor healthy, EKF2 aligned, arming and takeoff on our plant (REFERENCE §11). They are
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
        if text == "off":
            return None
        if text == "px4":
            return cls()
        try:
            vals = [float(x) for x in text.split(",")]
        except ValueError:
            vals = []
        if len(vals) != 4:
            raise ValueError(f"HIL noise: 'off', 'px4' or four σ 'ACCEL,GYRO,MAG,BARO'; got {text!r}")
        return cls(*vals)


def hil_noise_rng(seed: int) -> np.random.Generator:
    """The flight-stack noise stream: child 2 of the run's SeedSequence (children 0 and 1 are
    the model-error and sensor streams of :func:`thex_sitl.sim.runner.spawn_rngs`)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
