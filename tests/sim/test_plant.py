"""Plant (rigid body + wall contact) and motor models: equilibria, invariants, contact physics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import Array, hat, quat_to_rot, rot_to_quat, rpy_to_rot
from thex_sitl.model.wrench import G_W, hover_omega2, wrench_map
from thex_sitl.sim.motors import FirstOrderMotors, IdealMotors, MotorModel, make_motors
from thex_sitl.sim.plant import Plant

Q_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
F_PUSH = 3.0  # N; about the most a level 20°-tilt hexarotor of 2 kg can push sideways


@pytest.fixture(scope="module")
def params() -> VehicleParams:
    return default_vehicle()


def push_omega2(params: VehicleParams, f_push_N: float) -> Array:
    """ω² whose body wrench balances gravity (level), pushes +f along body x at the tip and
    cancels the moment of the wall's reaction −f x_B applied at the tip."""
    m = params.mass_kg
    f_wall_B = np.array([-f_push_N, 0.0, 0.0])
    tau = -np.cross(params.p_ee_B_m, f_wall_B)
    w = np.concatenate([[f_push_N, 0.0, m * 9.81], tau])
    w2 = np.linalg.solve(wrench_map(params), w)
    assert np.all(w2 > 0.0)
    return w2


def yaw_wall(params: VehicleParams, yaw: float, gap_m: float = 0.0, **kw: float) -> Wall:
    """Wall facing a robot at the origin with yaw ``yaw``, its surface ``gap_m`` beyond the tip."""
    R = rpy_to_rot(np.array([0.0, 0.0, yaw]))
    tip = R @ params.p_ee_B_m
    return Wall(point_W=tip + gap_m * R[:, 0], R_WC=R, **kw)


# ---------------------------------------------------------------------------- free flight


def test_hover_is_an_equilibrium(params: VehicleParams) -> None:
    plant = Plant(params)
    p0 = np.array([1.0, -2.0, 3.0])
    omega = np.sqrt(hover_omega2(params))
    plant.reset(p0, Q_LEVEL, omega_rad_s=omega)
    for _ in range(10_000):  # 10 s
        st = plant.step(omega)
    assert st.t_s == pytest.approx(10.0)
    assert np.max(np.abs(st.p_W - p0)) < 1e-9
    assert np.max(np.abs(st.w_B)) < 1e-9
    a_W, wdot_B = plant.accelerations()
    assert np.max(np.abs(a_W)) < 1e-9 and np.max(np.abs(wdot_B)) < 1e-9


def test_free_fall_follows_the_parabola(params: VehicleParams) -> None:
    plant = Plant(params)
    p0, v0 = np.array([0.0, 0.0, 10.0]), np.array([0.5, -0.2, 1.0])
    plant.reset(p0, Q_LEVEL, v_W=v0)
    for _ in range(1000):
        st = plant.step_omega2(np.zeros(6))
    t = st.t_s
    np.testing.assert_allclose(st.p_W, p0 + v0 * t + 0.5 * G_W * t * t, atol=1e-10)
    np.testing.assert_allclose(st.v_W, v0 + G_W * t, atol=1e-10)
    np.testing.assert_array_equal(st.q_WB, Q_LEVEL)
    np.testing.assert_array_equal(st.omega_rad_s, np.zeros(6))


def test_torque_free_rotation_conserves_momentum_and_energy(params: VehicleParams) -> None:
    I = params.inertia_kg_m2
    plant = Plant(params)
    w0 = np.array([1.0, 0.5, 2.0])  # asymmetric body, all three axes excited
    plant.reset(np.zeros(3), rot_to_quat(rpy_to_rot(np.array([0.3, -0.2, 1.0]))), w_B=w0)

    def invariants() -> tuple[Array, float]:
        st = plant.state
        return quat_to_rot(st.q_WB) @ I @ st.w_B, 0.5 * float(st.w_B @ I @ st.w_B)

    L0, E0 = invariants()
    for _ in range(2000):  # 2 s
        st = plant.step_omega2(np.zeros(6))
        assert abs(np.linalg.norm(st.q_WB) - 1.0) < 1e-14
    L1, E1 = invariants()
    assert np.linalg.norm(st.w_B - w0) > 0.1  # the body rates really did evolve
    assert np.linalg.norm(L1 - L0) / np.linalg.norm(L0) < 1e-8
    assert abs(E1 - E0) / E0 < 1e-8


def test_constant_torque_gives_inverse_inertia_times_torque(params: VehicleParams) -> None:
    m, I = params.mass_kg, params.inertia_kg_m2
    tau = np.array([0.0, 0.0, 0.05])
    w2 = np.linalg.solve(wrench_map(params), np.concatenate([[0.0, 0.0, m * 9.81], tau]))
    plant = Plant(params)
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=np.sqrt(w2))
    _, wdot_B = plant.accelerations()
    alpha = np.linalg.solve(I, tau)
    np.testing.assert_allclose(wdot_B, alpha, rtol=1e-12, atol=1e-12)
    for _ in range(500):
        st = plant.step_omega2(w2)
    t = st.t_s
    np.testing.assert_allclose(st.w_B, alpha * t, rtol=1e-9, atol=1e-15)
    yaw = 2.0 * math.atan2(st.q_WB[3], st.q_WB[0])
    assert yaw == pytest.approx(0.5 * alpha[2] * t * t, rel=1e-9)
    assert np.max(np.abs(st.p_W)) < 1e-9  # thrust stays vertical while yawing


def test_compiled_integrator_is_classic_rk4_of_the_rhs(params: VehicleParams) -> None:
    wall = yaw_wall(params, 0.0, gap_m=-0.005, coulomb_mu=0.3)
    plant = Plant(params, wall=wall, dt_s=1e-3, substeps=2)
    rng = np.random.default_rng(3)
    rhs, h = plant._rhs, 0.5e-3
    for _ in range(5):
        q = np.array([1.0, *(0.02 * rng.normal(size=3))])
        x0 = [
            *(rng.normal(size=3) * 0.0005),
            *rng.normal(size=3),
            *(q / np.linalg.norm(q)),
            *rng.normal(size=3),
        ]
        u = rng.normal(size=6).tolist()
        plant.reset(np.array(x0[:3]), np.array(x0[6:10]), np.array(x0[3:6]), np.array(x0[10:]))
        assert plant.in_contact()  # the contact branch is part of what is compared
        x = list(x0)
        for _ in range(2):
            k1 = rhs(x, u)
            k2 = rhs([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u)
            k3 = rhs([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u)
            k4 = rhs([a + h * b for a, b in zip(x, k3, strict=True)], u)
            x = [
                a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
            ]
            x[6:10] = (np.array(x[6:10]) / np.linalg.norm(x[6:10])).tolist()
        np.testing.assert_allclose(plant._integrator(x0, u, h, 2), x, rtol=1e-13, atol=1e-15)


def test_rejects_bad_construction(params: VehicleParams) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        Plant(params, dt_s=0.0)
    with pytest.raises(ValueError, match="substeps"):
        Plant(params, substeps=0)
    with pytest.raises(ValueError, match="q_WB"):
        Plant(params).reset(np.zeros(3), np.zeros(4))


# ---------------------------------------------------------------------------- contact


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_steady_push_reads_the_pushed_force(params: VehicleParams, yaw: float) -> None:
    """Robot pushes F_PUSH into a wall along its stick, starting 0.1 mm short of the wall: it
    settles at d = f/k and the wrench on the environment is +F_PUSH along x_C, zero moment."""
    wall = yaw_wall(params, yaw, gap_m=1e-4)
    plant = Plant(params, wall=wall)
    q = rot_to_quat(rpy_to_rot(np.array([0.0, 0.0, yaw])))
    w2 = push_omega2(params, F_PUSH)
    plant.reset(np.zeros(3), q, omega_rad_s=np.sqrt(w2))
    assert not plant.in_contact()
    for _ in range(2000):
        plant.step(np.sqrt(w2))
    w = plant.contact_wrench_C()
    assert plant.in_contact()
    assert w[0] == pytest.approx(F_PUSH, abs=1e-6)
    np.testing.assert_allclose(w[1:], 0.0, atol=1e-6)
    assert plant.penetration_m() == pytest.approx(F_PUSH / wall.stiffness_N_m, rel=1e-6)
    a_W, wdot_B = plant.accelerations()
    assert np.max(np.abs(a_W)) < 1e-6 and np.max(np.abs(wdot_B)) < 1e-6


def test_offset_tip_push_needs_and_gets_the_moment_balance(params: VehicleParams) -> None:
    """Tip below the stick axis: the contact moment about the CoM is balanced by the rotor torque
    of push_omega2, so the plant stays at the pushing equilibrium."""
    p_off = replace(params, p_ee_B_m=np.array([0.6, 0.0, -0.05]))
    k = 1.0e4
    wall = yaw_wall(p_off, 0.0, gap_m=-F_PUSH / k, stiffness_N_m=k)  # start at d = f/k
    plant = Plant(p_off, wall=wall)
    w2 = push_omega2(p_off, F_PUSH)
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=np.sqrt(w2))
    _, wdot_B = plant.accelerations()
    assert np.max(np.abs(wdot_B)) < 1e-10
    for _ in range(500):
        st = plant.step(np.sqrt(w2))
    assert np.max(np.abs(st.p_W)) < 1e-9 and np.max(np.abs(st.w_B)) < 1e-9
    assert plant.contact_wrench_C()[0] == pytest.approx(F_PUSH, rel=1e-9)
    # without the balancing torque the same push pitches the body
    w2_bad = push_omega2(params, F_PUSH)  # balances the axial tip only
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=np.sqrt(w2_bad))
    pitch_acc = plant.accelerations()[1][1]  # (−0.05 e_z) × (−F e_x) = +0.05 F e_y
    assert pitch_acc == pytest.approx(F_PUSH * 0.05 / params.inertia_kg_m2[1, 1], rel=1e-6)


def test_contact_wrench_enters_the_equations_of_motion(params: VehicleParams) -> None:
    """m a = m g + R f_B − f_env and I ω̇ + ω × Iω = τ_B + p_ee × Rᵀ(−f_env), at an arbitrary
    sliding, rotating, penetrating state (with Coulomb friction)."""
    wall = Wall(
        point_W=np.array([0.59, 0.0, 0.0]),
        R_WC=rpy_to_rot(np.array([0.1, -0.05, 0.08])),
        coulomb_mu=0.4,
    )
    plant = Plant(params, wall=wall)
    rng = np.random.default_rng(11)
    R = rpy_to_rot(np.array([0.05, 0.03, -0.04]))
    plant.reset(
        np.zeros(3),
        rot_to_quat(R),
        v_W=np.array([0.05, 0.3, -0.2]),
        w_B=np.array([0.2, -0.1, 0.3]),
        omega_rad_s=rng.uniform(300, 450, 6),
    )
    assert plant.in_contact()
    f_env_W = plant.contact_force_W()
    assert f_env_W @ wall.normal_W > 0.0  # pushes the environment inwards
    wb = plant.body_wrench_B
    st = plant.state
    Rq = quat_to_rot(st.q_WB)
    a_W, wdot_B = plant.accelerations()
    m, I = params.mass_kg, params.inertia_kg_m2
    np.testing.assert_allclose(m * a_W, m * G_W + Rq @ wb[:3] - f_env_W, atol=1e-10)
    lhs = I @ wdot_B + np.cross(st.w_B, I @ st.w_B)
    rhs = wb[3:] + hat(params.p_ee_B_m) @ (Rq.T @ -f_env_W)
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)
    np.testing.assert_allclose(plant.contact_wrench_C()[:3], wall.R_WC.T @ f_env_W, atol=1e-12)
    np.testing.assert_array_equal(plant.contact_wrench_C()[3:], np.zeros(3))


@pytest.mark.parametrize("mu", [0.0, 0.4])
def test_friction_opposes_sliding(params: VehicleParams, mu: float) -> None:
    wall = yaw_wall(params, 0.0, gap_m=-1e-3, coulomb_mu=mu)
    plant = Plant(params, wall=wall)
    w2 = push_omega2(params, F_PUSH)
    v0 = 0.2
    plant.reset(np.zeros(3), Q_LEVEL, v_W=np.array([0.0, v0, 0.0]), omega_rad_s=np.sqrt(w2))
    w = plant.contact_wrench_C()
    fn = wall.stiffness_N_m * 1e-3  # 10 N
    # the environment is dragged along +y (the robot feels the opposite)
    expected = wall.viscous_friction_N_s_m * v0 + mu * fn * math.tanh(v0 / 1e-3)
    assert w[1] == pytest.approx(expected, rel=1e-9)
    assert w[0] == pytest.approx(fn, rel=1e-9) and abs(w[2]) < 1e-12
    assert plant.accelerations()[0][1] < 0.0
    for _ in range(200):
        st = plant.step(np.sqrt(w2))
    assert plant.in_contact()
    assert 0.0 < st.v_W[1] < v0  # slowed down, not reversed


def test_contact_is_unilateral(params: VehicleParams) -> None:
    wall = yaw_wall(params, 0.0, gap_m=-1e-3)
    plant = Plant(params, wall=wall)
    # leaving fast: k d + c ḋ = 10 − 150 < 0, the wall must not pull
    plant.reset(np.zeros(3), Q_LEVEL, v_W=np.array([-1.0, 0.0, 0.0]))
    assert plant.in_contact()
    np.testing.assert_array_equal(plant.contact_wrench_C(), np.zeros(6))
    # entering: spring plus damper
    plant.reset(np.zeros(3), Q_LEVEL, v_W=np.array([0.1, 0.0, 0.0]))
    k, c = wall.stiffness_N_m, wall.damping_N_s_m
    assert plant.contact_wrench_C()[0] == pytest.approx(k * 1e-3 + c * 0.1, rel=1e-12)


def test_far_wall_changes_nothing(params: VehicleParams) -> None:
    far = Plant(params, wall=yaw_wall(params, 0.0, gap_m=5.0))
    free = Plant(params)
    omega = np.sqrt(hover_omega2(params)) * np.array([1.01, 0.99, 1.0, 1.02, 1.0, 0.98])
    for plant in (far, free):
        plant.reset(np.zeros(3), Q_LEVEL, v_W=np.array([0.3, 0.0, 0.1]))
    for _ in range(300):
        a, b = far.step(omega), free.step(omega)
        assert not far.in_contact()
    np.testing.assert_array_equal(a.p_W, b.p_W)
    np.testing.assert_array_equal(a.q_WB, b.q_WB)
    np.testing.assert_array_equal(far.contact_wrench_C(), np.zeros(6))


def test_removing_the_wall_releases_the_robot(params: VehicleParams) -> None:
    plant = Plant(params, wall=yaw_wall(params, 0.0, gap_m=-1e-3))
    w2 = push_omega2(params, F_PUSH)
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=np.sqrt(w2))
    assert plant.contact_wrench_C()[0] > 0.0
    plant.set_wall(None)
    assert not plant.in_contact()
    np.testing.assert_array_equal(plant.contact_wrench_C(), np.zeros(6))
    a_W, _ = plant.accelerations()
    assert a_W[0] == pytest.approx(F_PUSH / params.mass_kg, rel=1e-9)  # the push is now unopposed


# ---------------------------------------------------------------------------- motors


def test_make_motors_by_name(params: VehicleParams) -> None:
    assert isinstance(make_motors("ideal", params), IdealMotors)
    assert isinstance(make_motors("first_order", params), FirstOrderMotors)
    assert isinstance(make_motors("ideal", params), MotorModel)
    with pytest.raises(ValueError, match="'ideal', 'first_order'"):
        make_motors("second_order", params)


def test_ideal_motors_clip_and_flag(params: VehicleParams) -> None:
    m = IdealMotors(params)
    lo, hi = params.omega_min_rad_s, params.omega_max_rad_s
    cmd = np.array([0.0, lo, 400.0, hi, 1e4, 300.0])
    out = m.step(cmd, 1e-3)
    np.testing.assert_array_equal(out, [lo, lo, 400.0, hi, hi, 300.0])
    assert m.saturated
    np.testing.assert_array_equal(m.step(np.full(6, 400.0), 1e-3), np.full(6, 400.0))
    assert not m.saturated
    np.testing.assert_array_equal(m.omega_rad_s, np.full(6, 400.0))


def test_first_order_motors_time_constant(params: VehicleParams) -> None:
    m = FirstOrderMotors(params)
    tau, dt = params.motor_time_constant_s, 1e-3
    w0, wc = 372.0, 380.0
    m.reset(np.full(6, w0))
    n = round(tau / dt)
    for _ in range(n):
        out = m.step(np.full(6, wc), dt)
        assert not m.saturated
    np.testing.assert_allclose((out - w0) / (wc - w0), 1.0 - math.exp(-1.0), rtol=1e-9)
    for _ in range(20 * n):
        out = m.step(np.full(6, wc), dt)
    np.testing.assert_allclose(out, wc, rtol=1e-8)


def test_first_order_motors_respect_thrust_rate_and_speed_limits(params: VehicleParams) -> None:
    m = FirstOrderMotors(params)
    dt, cf = 1e-3, params.c_f
    m.reset(np.full(6, 150.0))
    prev = m.omega_rad_s
    rates = []
    for _ in range(1000):
        out = m.step(np.full(6, 1e4), dt)  # above ω_max
        rates.append(cf * (out[0] ** 2 - prev[0] ** 2) / dt)
        prev = out
    assert max(rates) <= params.thrust_rate_max_N_s * (1 + 1e-9)
    assert rates[0] == pytest.approx(params.thrust_rate_max_N_s, rel=1e-9)  # limit was active
    np.testing.assert_allclose(out, params.omega_max_rad_s, rtol=1e-9)
    assert m.saturated  # the command is out of range
    rates = []
    for _ in range(1000):
        out = m.step(np.full(6, params.omega_min_rad_s), dt)
        rates.append(cf * (out[0] ** 2 - prev[0] ** 2) / dt)
        prev = out
    assert min(rates) >= params.thrust_rate_min_N_s * (1 + 1e-9)
    assert rates[0] == pytest.approx(params.thrust_rate_min_N_s, rel=1e-9)
    assert np.all(out >= params.omega_min_rad_s)


def test_plant_uses_its_motor_model(params: VehicleParams) -> None:
    plant = Plant(params, motors=FirstOrderMotors(params))
    w_h = np.sqrt(hover_omega2(params))
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=w_h)
    st = plant.step(w_h + 5.0)
    decay = math.exp(-1e-3 / params.motor_time_constant_s)
    np.testing.assert_allclose(st.omega_rad_s, w_h + 5.0 * (1.0 - decay), rtol=1e-12)
    np.testing.assert_allclose(plant.body_wrench_B, wrench_map(params) @ st.omega_rad_s**2)
