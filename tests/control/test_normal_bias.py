"""The estimator's errors along the wall normal, learnt from the FT in contact (docs/px4.md,
"The force through PX4"): with the errors EKF2 showed through a real PX4 (position drifting at
−2.3 mm/s, velocity −6 mm/s off, not its rate), the steady force of the constrained task stays
on the reference; without the correction it is several per cent off."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from thex_sitl.sim import sensors
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec
from thex_sitl.types import Measurement

pytestmark = pytest.mark.slow

DRIFT_FROM_S = 4.3  # s, just before the contact of the constrained task
POSITION_OFFSET_M = 0.004  # m, along world x (the wall normal) at DRIFT_FROM_S
POSITION_DRIFT_M_S = -0.0023  # m/s
VELOCITY_ERROR_M_S = -0.006  # m/s


def _with_ekf_like_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    measure = sensors.SensorSuite.measure

    def drifting(self: sensors.SensorSuite, plant: sensors.SensedPlant) -> Measurement:
        m = measure(self, plant)
        late = max(0.0, m.t_s - DRIFT_FROM_S)
        dx = np.array([POSITION_OFFSET_M + POSITION_DRIFT_M_S * late, 0.0, 0.0])
        dv = np.array([VELOCITY_ERROR_M_S if late > 0.0 else 0.0, 0.0, 0.0])
        return replace(m, p_W=m.p_W + dx, v_W=m.v_W + dv)

    monkeypatch.setattr(sensors.SensorSuite, "measure", drifting)


def _steady_force_error(spec: RunSpec) -> float:
    log = run(spec).log
    ref, true = log.wrench_ref_C[:, 0], log.wrench_true_C[:, 0]
    hold = ref >= ref.max() - 1e-9
    assert hold.sum() > 100
    return float(true[hold].mean() / ref.max() - 1.0)


@pytest.mark.parametrize("level", ["acc", "jerk"])
def test_estimate_errors_along_the_normal_do_not_bias_the_force(
    monkeypatch: pytest.MonkeyPatch, level: str
) -> None:
    _with_ekf_like_errors(monkeypatch)
    spec = RunSpec(task="constrained", level=level, control_rate_hz=250.0)
    assert abs(_steady_force_error(spec)) < 0.002
    # the same errors, flown as they are: the force is off by more than 2 %
    raw = replace(spec, controller={"normal_bias_tau_s": 0.0})
    assert abs(_steady_force_error(raw)) > 0.02
