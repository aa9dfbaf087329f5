"""The closed loop with a 0.2 kg tool beyond the FT sensor and a 1 N bias on each force axis:
compensated (tare in free flight + the tool's gravity and inertia removed) it pushes as the
ideal sensor does; uncompensated it is clearly off (the figures in docs/ft.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl_models import data_path
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec

BIAS = (1.0, 1.0, 1.0)  # N, on fx, fy, fz of the sensor
F_REF = 2.5  # N, push-and-slide's hold from 6 s to 7 s


def tool_vehicle(tmp: Path, mass_kg: float = 0.2) -> str:
    """The shipped vehicle with its commented-out tool enabled (0.2 kg, 0.2 m beyond the sensor)."""
    text = Path(data_path("fiber_thex", "vehicle.toml")).read_text()
    text = text.replace("# tool_mass_kg = 0.2", f"tool_mass_kg = {mass_kg}")
    text = text.replace("# tool_com_S_m", "tool_com_S_m")
    path = tmp / "tool_vehicle.toml"
    path.write_text(text)
    return str(path)


def steady_push_N(log) -> float:
    """Mean true normal force over the last 0.5 s of the 2.5 N hold before the slide."""
    sel = (log.t_s > 6.5) & (log.t_s < 7.0)
    return float(log.wrench_true_C[sel, 0].mean())


@pytest.mark.slow
@pytest.mark.parametrize("level", ["acc", "jerk"])
def test_tool_and_bias_compensated_push_like_the_ideal_sensor(tmp_path: Path, level: str) -> None:
    veh = tool_vehicle(tmp_path)
    base = RunSpec(task="push-and-slide", level=level, duration_s=7.0)
    ideal = run(base)
    comp = run(
        RunSpec(
            task="push-and-slide",
            level=level,
            duration_s=7.0,
            vehicle=veh,
            ft_bias_S=BIAS,
            ft_compensation=True,
        )
    )
    raw = run(RunSpec(task="push-and-slide", level=level, duration_s=7.0, vehicle=veh, ft_bias_S=BIAS))
    e_ideal = abs(steady_push_N(ideal.log) - F_REF)
    e_comp = abs(steady_push_N(comp.log) - F_REF)
    e_raw = abs(steady_push_N(raw.log) - F_REF)
    assert e_ideal < 0.005
    assert e_comp <= e_ideal + 0.1 * 0.05  # within 10 % of the 0.05 N steady-push tolerance
    assert comp.metrics.rms_wrench == pytest.approx(ideal.metrics.rms_wrench, rel=0.10)
    assert comp.metrics.contact_events >= 1
    assert comp.ft_tare and comp.ft_tare[0].startswith("tared over 200 samples")
    # uncompensated: the bias and the tool's weight are read as contact force
    assert e_raw > 0.25 and e_raw > 50 * max(e_comp, 1e-4)
    # the measured wrench the controller used differed from the truth by about the bias
    sel = (raw.log.t_s > 6.5) & (raw.log.t_s < 7.0)
    off = raw.log.wrench_meas_C[sel, 0] - raw.log.wrench_true_C[sel, 0]
    assert float(np.mean(off)) == pytest.approx(BIAS[0], abs=0.15)
