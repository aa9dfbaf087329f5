"""FT compensation physics: static equilibria at several attitudes, a finite-difference check of
the inertial term, the round trip plant model → compensation = contact wrench, the tare's
verdicts, and the closed loop with a 0.2 kg tool and a 1 N bias (compensated vs not)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from thex_sitl.control.ft_compensation import (
    FtCompensator,
    TareConfig,
    ToolModel,
    tare,
    tool_wrench_S,
)
from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import expm_so3, quat_to_rot, rot_to_quat, rpy_to_rot
from thex_sitl.model.wrench import GRAVITY_M_S2, hover_omega2
from thex_sitl.sim.plant import Plant
from thex_sitl.sim.sensors import FtOffset, SensorConfig, SensorSuite, tool_load_S

G_W = np.array([0.0, 0.0, -GRAVITY_M_S2])
M_TOOL = 0.2  # kg
P_TOOL_S = np.array([0.20, 0.03, -0.02])  # m, beyond the sensor along the stick


@pytest.fixture(scope="module")
def tooled() -> VehicleParams:
    p = default_vehicle()
    return replace(
        p, tool_mass_kg=M_TOOL, p_tool_S_m=P_TOOL_S, R_B_ft=rpy_to_rot(np.radians([10.0, -5.0, 30.0]))
    )


def test_level_hover_reads_the_tool_weight_and_its_moment() -> None:
    """Level, at rest, sensor axes = body axes, tool 0.2 m beyond the sensor along x: the sensor
    carries +m g up and the moment r × F = −0.2 m · m g about y (by hand)."""
    p = replace(default_vehicle(), tool_mass_kg=M_TOOL, p_tool_S_m=np.array([0.2, 0.0, 0.0]))
    w = tool_load_S(p, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3))
    mg = M_TOOL * GRAVITY_M_S2
    np.testing.assert_allclose(w, [0, 0, mg, 0, -0.2 * mg, 0], atol=1e-12)


@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (20, 0, 0), (0, -30, 45), (60, 40, -120), (180, 0, 0)])
def test_static_equilibrium_at_any_attitude(tooled: VehicleParams, rpy_deg: tuple) -> None:
    """At rest the sensor holds the tool's weight: the force is −m g_W seen in S, its norm m g,
    the moment (r − p_S) × F; the compensation (from the accelerometer's specific force alone)
    predicts exactly that."""
    R = rpy_to_rot(np.radians(rpy_deg))
    plant_side = tool_load_S(tooled, R, np.zeros(3), np.zeros(3), np.zeros(3))
    R_SB = tooled.R_B_ft.T
    F_S = R_SB @ R.T @ (-M_TOOL * G_W)
    np.testing.assert_allclose(plant_side[:3], F_S, atol=1e-12)
    assert np.linalg.norm(plant_side[:3]) == pytest.approx(M_TOOL * GRAVITY_M_S2)
    lever_S = P_TOOL_S  # (r − p_S) in sensor axes is the tool's CoM in S
    np.testing.assert_allclose(plant_side[3:], np.cross(lever_S, F_S), atol=1e-12)
    f_B = R.T @ (np.zeros(3) - G_W)  # what the IMU reads at rest
    comp = tool_wrench_S(ToolModel.of(tooled), f_B, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(comp, plant_side, atol=1e-12)


def test_inertial_term_matches_finite_differences(tooled: VehicleParams) -> None:
    """A tumbling, accelerating body: the tool's world acceleration by central differences of
    its position p(t) + R(t) r gives F_W = m (a − g); the compensation's body-frame form (specific
    force at the CoM, ω, ω̇) must give the same force and moment in S."""
    r = tooled.p_tool_B_m

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        p = np.array([0.3 * t**2, -0.2 * math.sin(2 * t), 0.1 * t**3])
        R = expm_so3(np.array([1.3 * t + 0.4 * t**2, -0.7 * t, 0.5 * math.sin(3 * t)]))
        return p, R

    t, h = 0.37, 1e-4
    tool_pos = [pose(t + k * h)[0] + pose(t + k * h)[1] @ r for k in (-1, 0, 1)]
    a_tool = (tool_pos[2] - 2 * tool_pos[1] + tool_pos[0]) / h**2
    p0, R0 = pose(t)
    a_com = (pose(t + h)[0] - 2 * p0 + pose(t - h)[0]) / h**2

    def omega_B(tt: float) -> np.ndarray:  # body rate from R(t)ᵀ Ṙ(t)
        Rd = (pose(tt + 1e-6)[1] - pose(tt - 1e-6)[1]) / 2e-6
        S = pose(tt)[1].T @ Rd
        return np.array([S[2, 1], S[0, 2], S[1, 0]])

    w = omega_B(t)
    wdot = (omega_B(t + h) - omega_B(t - h)) / (2 * h)
    F_B = R0.T @ (M_TOOL * (a_tool - G_W))
    R_SB = tooled.R_B_ft.T
    expect = np.concatenate([R_SB @ F_B, R_SB @ np.cross(r - tooled.p_ft_B_m, F_B)])
    comp = tool_wrench_S(ToolModel.of(tooled), R0.T @ (a_com - G_W), w, wdot)
    np.testing.assert_allclose(comp, expect, rtol=1e-5, atol=1e-5)
    # the rotational terms (ω̇ × r, ω × ω × r) matter here: without them the check fails
    still = tool_wrench_S(ToolModel.of(tooled), R0.T @ (a_com - G_W), np.zeros(3), np.zeros(3))
    assert np.max(np.abs(comp - still)) > 100 * 1e-5
    # and the plant's world-frame formulation agrees
    plant_side = tool_load_S(tooled, R0, w, a_com, wdot)
    np.testing.assert_allclose(plant_side, comp, rtol=1e-10, atol=1e-10)


def test_round_trip_plant_model_then_compensation_is_the_contact_wrench(tooled: VehicleParams) -> None:
    """A plant pushing on a tilted wall while rotating: the sensor with tool, bias and drift,
    compensated with the true bias (ω̇ measured), equals the sensor without them."""
    wall = Wall(
        point_W=np.array([0.594, 0.0, 0.0]),
        R_WC=rpy_to_rot(np.radians([0.0, 5.0, 10.0])),
        stiffness_N_m=1e3,
        damping_N_s_m=50.0,
        viscous_friction_N_s_m=2.0,
    )
    cfg = SensorConfig(wdot_enabled=True)
    off = FtOffset((1.0, -0.5, 0.3, 0.02, 0.0, -0.01), (0.01, 0.0, 0.0, 0.0, 0.0, 0.0))
    plain = replace(tooled, tool_mass_kg=0.0)
    res = []
    for params, offset in ((tooled, off), (plain, None)):
        plant = Plant(params, wall=wall)
        q = rot_to_quat(rpy_to_rot(np.radians([3.0, -2.0, 4.0])))
        w2 = hover_omega2(params, quat_to_rot(q)) * 1.02
        plant.reset(
            np.zeros(3),
            q,
            v_W=np.array([0.05, 0.0, 0.0]),
            w_B=np.array([0.2, -0.1, 0.3]),
            omega_rad_s=np.sqrt(w2),
        )
        for _ in range(30):
            plant.step(np.sqrt(w2))
        res.append(SensorSuite(params, cfg, np.random.default_rng(0), 1e-3, ft_offset=offset).measure(plant))
    m_tool, m_plain = res
    assert plant.in_contact() and abs(m_plain.ft_S[0]) > 0.5
    comp = FtCompensator(ToolModel.of(tooled), 1e-3)
    comp.bias_S = off.at(m_tool.t_s)
    got = comp.apply(m_tool, wants_contact=True)
    np.testing.assert_allclose(got.ft_S, m_plain.ft_S, atol=1e-9)
    assert np.max(np.abs(m_tool.ft_S - m_plain.ft_S)) > 1.0  # the uncompensated reading is off


def test_tare_gives_the_bias_when_steady_and_refuses_motion(tooled: VehicleParams) -> None:
    n = 200
    rng = np.random.default_rng(1)
    tool = ToolModel.of(tooled)
    f_B = np.tile([0.0, 0.0, GRAVITY_M_S2], (n, 1))
    tw = np.array([tool_wrench_S(tool, f, np.zeros(3), np.zeros(3)) for f in f_B])
    bias = np.array([1.0, -0.4, 0.2, 0.01, 0.0, 0.0])
    ft = tw + bias + rng.normal(0.0, 0.05, (n, 6))
    still = tare(ft, tw, np.zeros((n, 3)), np.zeros((n, 3)), f_B, 0.2)
    assert still.bias_S is not None and "tared over 200 samples" in still.reason
    np.testing.assert_allclose(still.bias_S, bias, atol=0.02)
    v = np.zeros((n, 3))
    v[50, 0] = 0.2
    moving = tare(ft, tw, v, np.zeros((n, 3)), f_B, 0.2)
    assert moving.bias_S is None and "speed up to 0.200 m/s" in moving.reason
    g = np.zeros((n, 3))
    g[10, 2] = 0.3
    assert "rotation rate" in tare(ft, tw, np.zeros((n, 3)), g, f_B, 0.2).reason
    assert "specific force" in tare(ft, tw, np.zeros((n, 3)), np.zeros((n, 3)), f_B * 1.2, 0.2).reason


def _meas(t: float, ft: np.ndarray, v: float = 0.0):  # a level hover sample
    from thex_sitl.types import Measurement

    return Measurement(
        t,
        np.zeros(3),
        np.array([v, 0, 0]),
        np.array([1.0, 0, 0, 0]),
        np.zeros(3),
        np.array([0.0, 0.0, GRAVITY_M_S2]),
        np.zeros(6),
        ft,
    )


def test_compensator_retries_windows_and_reports_a_tare_never_done(tooled: VehicleParams) -> None:
    tool = ToolModel.of(tooled)
    tw = tool_wrench_S(tool, np.array([0.0, 0.0, GRAVITY_M_S2]), np.zeros(3), np.zeros(3))
    bias = np.array([1.0, 0, 0, 0, 0, 0])
    c = FtCompensator(tool, 0.01, TareConfig(window_s=0.1))
    for k in range(10):  # moving: refused
        c.apply(_meas(k * 0.01, tw + bias, v=0.3), False)
    assert not c.tared and "not steady" in c.results[-1].reason
    for k in range(10, 20):  # steady: tared
        out = c.apply(_meas(k * 0.01, tw + bias), False)
    assert c.tared and np.allclose(c.bias_S, bias)
    np.testing.assert_allclose(out.ft_S, 0.0, atol=1e-12)
    late = FtCompensator(tool, 0.01, TareConfig(window_s=0.1))
    late.apply(_meas(0.0, tw + bias, v=0.3), False)
    late.apply(_meas(0.01, tw + bias), True)
    assert late.closed and not late.tared
    assert "contact wanted before a tare succeeded" in late.results[-1].reason
    np.testing.assert_allclose(late.bias_S, 0.0)


def test_no_tool_no_offset_leaves_the_sensor_bit_for_bit() -> None:
    """Default vehicle (no tool), no offset: the sample is the kernel's (the existing results)."""
    p = default_vehicle()
    assert p.tool_mass_kg == 0.0 and not FtOffset()
    plant = Plant(p)
    plant.reset(np.zeros(3), np.array([1.0, 0, 0, 0]))
    a = SensorSuite(p, SensorConfig(), np.random.default_rng(3), 1e-3).measure(plant)
    b = SensorSuite(
        p, SensorConfig(), np.random.default_rng(3), 1e-3, ft_offset=FtOffset((0.0,) * 6)
    ).measure(plant)
    assert a.ft_S.tobytes() == b.ft_S.tobytes()
