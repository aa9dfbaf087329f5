"""The shipped ArduPilot parameter file and 6DoF frame script are current, and the frame's factors
reproduce the core's wrench map the way ArduPilot's mixer applies them."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from bridge.ardupilot import params as P
from thex_sitl.model.params import load_vehicle
from thex_sitl.model.wrench import hover_omega2, wrench_map

VEHICLE = load_vehicle(P.VEHICLE_TOML)


def _parm(text: str) -> dict[str, float]:
    return {m[1]: float(m[2]) for m in re.finditer(r"^(\w+)\s+(\S+)", text, re.M)}


def test_shipped_files_are_current() -> None:
    for name, text in P.generated_files().items():
        assert (P.OUT_DIR / name).read_text() == text, f"{name} is stale: python -m bridge.ardupilot.params"


def _ardupilot_wrench_flu(F: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """What our plant does with ArduPilot's mixer output: motor thrust t = F·in (1 = T_max, as
    AP_MotorsMatrix_6DoF_Scripting sums it), ω² = t T_max / c_f, wrench [f_B; τ_B] = G ω²."""
    p = VEHICLE
    t = F @ inputs
    omega2 = t * P.max_thrust_N(p) / p.c_f
    return wrench_map(p) @ omega2


@pytest.mark.parametrize("j", range(6))
def test_each_mixer_input_moves_the_vehicle_along_its_own_axis_only(j: int) -> None:
    F = P.parse_frame_script((P.OUT_DIR / P.FRAME_SCRIPT_NAME).read_text())  # as ArduPilot reads it
    inputs = np.zeros(6)
    inputs[j] = 0.1
    w = _ardupilot_wrench_flu(F, inputs)
    f, tau = w[:3], w[3:]
    # ArduPilot's axes in ours (body FLU): roll +x, pitch −y, yaw −z moments; up +z, forward +x,
    # right −y forces
    want = np.zeros(6)
    axis = [(3, 1.0), (4, -1.0), (5, -1.0), (2, 1.0), (0, 1.0), (1, -1.0)][j]
    gain = P.mixer_gains(VEHICLE)[j] * 0.1
    want[axis[0]] = axis[1] * gain
    assert gain > 0
    assert np.concatenate([f, tau]) == pytest.approx(want, abs=1e-5 * abs(gain))


def test_the_factors_are_scaled_like_ardupilots_frames() -> None:
    F = P.mixer_factors(VEHICLE)
    assert F[:, 3] == pytest.approx(np.ones(6))  # equal thrusts lift without a moment
    for j in (0, 1, 2):
        assert np.max(np.abs(F[:, j])) == pytest.approx(0.5)
    D = P.mixer_gains(VEHICLE)
    assert D[4] == pytest.approx(D[3]) and D[5] == pytest.approx(D[3])  # forward/right like a lean


def test_hover_throttle_lifts_the_weight_on_the_throttle_column() -> None:
    p = VEHICLE
    prm = _parm((P.OUT_DIR / P.PARM_NAME).read_text())
    F = P.mixer_factors(p)
    w = _ardupilot_wrench_flu(F, np.array([0, 0, 0, prm["MOT_THST_HOVER"], 0, 0]))
    assert w[2] == pytest.approx(p.mass_kg * 9.81, rel=2e-3)
    assert w[[0, 1, 3, 4, 5]] == pytest.approx(np.zeros(5), abs=1e-9)
    # the same as the core's own hover solution: equal ω² on every rotor
    assert hover_omega2(p) == pytest.approx(np.full(6, hover_omega2(p).mean()), rel=1e-9)
    assert prm["FRAME_CLASS"] == 16 and prm["SCR_ENABLE"] == 1
    assert [prm[f"SERVO{i + 1}_FUNCTION"] for i in range(6)] == [33, 34, 35, 36, 37, 38]


def test_pwm_map_round_trips_to_one_pwm_step() -> None:
    p = VEHICLE
    omega = np.linspace(p.omega_min_rad_s, p.omega_max_rad_s, 57)
    back = P.omega_of_pwm(P.pwm_of_motor_output(P.motor_output_of_omega(omega, p)), p)
    step = (p.omega_max_rad_s - p.omega_min_rad_s) / (P.PWM_MAX_US - P.PWM_MIN_US)
    assert np.max(np.abs(back - omega)) <= 0.5 * step + 1e-9
    assert P.omega_of_pwm([1000, 2000, 0, 2500], p) == pytest.approx(
        [p.omega_min_rad_s, p.omega_max_rad_s, p.omega_min_rad_s, p.omega_max_rad_s]
    )
    assert P.pwm_of_motor_output([math.nan, -0.2, 0.5, 1.7]).tolist() == [1000, 1000, 1500, 2000]


def test_thrust_expo_fits_the_plant_within_its_idle_thrust() -> None:
    p = VEHICLE
    e = P.thrust_expo(p)
    r = p.omega_min_rad_s / p.omega_max_rad_s
    a = np.linspace(0, 1, 101)
    true = (r + (1 - r) * a) ** 2
    model = (1 - e) * a + e * a * a
    assert 0.0 < e < 1.0
    assert np.max(np.abs(true - model)) <= r * r + 1e-3


def test_params_cli_writes_both_files(tmp_path: Path) -> None:
    assert P.main(["--out", str(tmp_path)]) == 0
    assert (tmp_path / P.PARM_NAME).read_text() == (P.OUT_DIR / P.PARM_NAME).read_text()
    assert (tmp_path / P.FRAME_SCRIPT_NAME).exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    assert P.main(["--vehicle", str(bad), "--out", str(tmp_path)]) == 2


def test_rate_gains_give_the_chosen_crossover_on_the_plant() -> None:
    """P·K = ω_c with K the plant's angular acceleration per unit of ArduPilot's roll/pitch/yaw
    input, pushed through the shipped frame script and the core's wrench map."""
    p = VEHICLE
    prm = _parm((P.OUT_DIR / P.PARM_NAME).read_text())
    F = P.parse_frame_script((P.OUT_DIR / P.FRAME_SCRIPT_NAME).read_text())
    inertia = np.diag(p.inertia_kg_m2)
    for j, axis in enumerate(("RLL", "PIT", "YAW")):
        inputs = np.zeros(6)
        inputs[j] = 1.0
        tau = _ardupilot_wrench_flu(F, inputs)[3:]
        k = float(np.linalg.norm(tau) / inertia[j])
        assert prm[f"ATC_RAT_{axis}_P"] * k == pytest.approx(P.RATE_CROSSOVER_RAD_S[axis], rel=1e-3)
    assert prm["ATC_ACCEL_P_MAX"] < P.ACCEL_MAX_DEFAULT_CDSS["P"]  # the long stick's pitch
