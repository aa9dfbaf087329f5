"""Plant (rigid body + wall contact) and motor models: equilibria, invariants, contact physics."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import Array, hat, quat_to_rot, rot_to_quat, rpy_to_rot
from thex_sitl.model.wrench import G_W, hover_omega2, wrench_map
from thex_sitl.sim import plant_kernels as pk
from thex_sitl.sim.motors import FirstOrderMotors, IdealMotors, MotorModel, make_motors
from thex_sitl.sim.plant import Plant, contact_law, dynamics_constants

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
    h = 0.5e-3
    consts = dynamics_constants(params, wall, h)

    def rhs(x: list[float], u: Array) -> list[float]:
        out = np.empty(13)
        pk.rhs(np.array(x), u, consts, out)
        return out.tolist()

    for _ in range(5):
        q = np.array([1.0, *(0.02 * rng.normal(size=3))])
        x0 = [
            *(rng.normal(size=3) * 0.0005),
            *rng.normal(size=3),
            *(q / np.linalg.norm(q)),
            *rng.normal(size=3),
        ]
        u = rng.normal(size=6)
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
        xk = np.array(x0)
        pk.integrate(xk, u, consts, 2)
        np.testing.assert_allclose(xk, x, rtol=1e-13, atol=1e-15)


def _rhs_reference(params: VehicleParams, wall: Wall | None, x: Array, u: Array) -> Array:
    """ẋ from the equations in the plant's docstring, with numpy (independent of the kernel)."""
    p, v, q, w = x[0:3], x[3:6], x[6:10], x[10:13]
    R = quat_to_rot(q / np.linalg.norm(q))
    m, I, p_ee = params.mass_kg, params.inertia_kg_m2, params.p_ee_B_m
    f, tau = R @ u[:3], u[3:].copy()
    if wall is not None:
        n = wall.normal_W
        d = (p + R @ p_ee - wall.point_W) @ n
        if d > 0.0:
            v_ee = v + R @ np.cross(w, p_ee)
            fn = max(0.0, wall.stiffness_N_m * d + wall.damping_N_s_m * (v_ee @ n))
            vt = v_ee - (v_ee @ n) * n
            F = -fn * n - wall.viscous_friction_N_s_m * vt
            st = np.linalg.norm(vt)
            if wall.coulomb_mu > 0.0 and st > 1e-12:
                F -= wall.coulomb_mu * fn * math.tanh(st / 1e-3) * vt / st
            f = f + F
            tau = tau + np.cross(p_ee, R.T @ F)
    qw, qv = q[0], q[1:]
    dq = 0.5 * np.concatenate([[-qv @ w], qw * w + np.cross(qv, w)])
    wdot = np.linalg.solve(I, tau - np.cross(w, I @ w))
    return np.concatenate([v, f / m + G_W, dq, wdot])


@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_rhs_kernel_matches_a_numpy_reference(params: VehicleParams, mu: float) -> None:
    wall = yaw_wall(params, 0.1, gap_m=-0.002, coulomb_mu=mu)
    rng = np.random.default_rng(5)
    for w in (wall, None):
        consts = dynamics_constants(params, w, 1e-3)
        for _ in range(20):
            q = rng.normal(size=4)
            x = np.concatenate(
                [rng.normal(size=3) * 1e-3, rng.normal(size=3), q / np.linalg.norm(q), rng.normal(size=3)]
            )
            x[6:10] = rot_to_quat(rpy_to_rot(np.array([0.0, 0.0, 0.1]) + 0.02 * rng.normal(size=3)))
            u = rng.normal(size=6) * np.array([3, 3, 20, 0.1, 0.1, 0.1])
            out = np.empty(13)
            pk.rhs(x, u, consts, out)
            np.testing.assert_allclose(out, _rhs_reference(params, w, x, u), rtol=1e-10, atol=1e-10)


def test_contact_law_matches_the_integrated_force(params: VehicleParams) -> None:
    """contact_law (used by the JSBSim backend) is the force in the plant's dynamics."""
    wall = yaw_wall(params, 0.0, gap_m=-1e-3, coulomb_mu=0.4)
    plant = Plant(params, wall=wall)
    plant.reset(np.zeros(3), Q_LEVEL, v_W=np.array([0.1, 0.2, -0.1]), w_B=np.array([0.1, 0, 0.2]))
    st = plant.state
    R = quat_to_rot(st.q_WB)
    v_ee = st.v_W + R @ np.cross(st.w_B, params.p_ee_B_m)
    F = contact_law(params, wall)(plant.penetration_m(), *v_ee.tolist())
    np.testing.assert_allclose(-np.array(F), plant.contact_force_W(), rtol=1e-12, atol=1e-14)


def test_outputs_are_independent_of_later_steps(params: VehicleParams) -> None:
    """State and accelerations handed out stay as they were when the plant moves on, and writing
    to a returned state does not change the plant."""
    plant = Plant(params, wall=yaw_wall(params, 0.0, gap_m=-1e-3))
    omega = np.sqrt(push_omega2(params, F_PUSH)) * 1.01
    plant.reset(np.zeros(3), Q_LEVEL, omega_rad_s=omega)
    st, (a, _), w = plant.state, plant.accelerations(), plant.contact_wrench_C()
    copies = [st.p_W.copy(), st.q_WB.copy(), a.copy(), w.copy()]
    st.p_W[:] = 99.0
    assert plant.penetration_m() == pytest.approx(1e-3, rel=1e-9)
    plant.step(omega)
    assert not np.array_equal(plant.state.q_WB, copies[1]) or plant.state.t_s > 0.0
    np.testing.assert_array_equal(st.q_WB, copies[1])
    np.testing.assert_array_equal(a, copies[2])
    np.testing.assert_array_equal(w, copies[3])
    assert np.all(plant.state.p_W < 1.0)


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
    # atol: the kernel sums G ω² in index order, BLAS may round the ~0 entries differently
    np.testing.assert_allclose(
        plant.body_wrench_B, wrench_map(params) @ st.omega_rad_s**2, rtol=1e-12, atol=1e-12
    )


def _first_order_reference(
    params: VehicleParams, w: list[float], cmd: list[float], dt: float
) -> tuple[list[float], bool]:
    """The first-order motor step of the FirstOrderMotors docstring, plain Python."""
    lo, hi = params.omega_min_rad_s, params.omega_max_rad_s
    decay = math.exp(-dt / params.motor_time_constant_s)
    dmin, dmax = params.omega2_rate_min * dt, params.omega2_rate_max * dt
    out, sat = [], False
    for wi, c in zip(w, cmd, strict=True):
        if c < lo or c > hi or c != c:
            c, sat = (hi if c > hi else lo), True
        wn = c + (wi - c) * decay
        if wn * wn - wi * wi > dmax:
            wn, sat = math.sqrt(wi * wi + dmax), True
        elif wn * wn - wi * wi < dmin:
            wn, sat = math.sqrt(max(wi * wi + dmin, 0.0)), True
        out.append(wn)
    return out, sat


def test_motor_kernels_match_a_python_reference(params: VehicleParams) -> None:
    rng = np.random.default_rng(8)
    m, ideal = FirstOrderMotors(params), IdealMotors(params)
    lo, hi = params.omega_min_rad_s, params.omega_max_rad_s
    w = rng.uniform(lo, hi, 6).tolist()
    m.reset(np.array(w))
    for k in range(300):
        cmd = rng.uniform(0.5 * lo, 1.2 * hi, 6)
        if k % 7 == 0:
            cmd[k % 6] = math.nan
        w, sat = _first_order_reference(params, w, cmd.tolist(), 1e-3)
        np.testing.assert_array_equal(m.step(cmd, 1e-3), w)
        assert m.saturated == sat
        out = ideal.step(cmd.tolist(), 1e-3)  # lists are accepted too
        ref = np.where(np.isnan(cmd), lo, np.clip(cmd, lo, hi))
        np.testing.assert_array_equal(out, ref)
        assert ideal.saturated == bool(np.any((cmd < lo) | (cmd > hi) | np.isnan(cmd)))
    with pytest.raises(ValueError, match="6 entries"):
        m.step(np.zeros(5), 1e-3)
    with pytest.raises(ValueError, match="6 entries"):
        ideal.step([1.0] * 7, 1e-3)


def test_shared_or_subclassed_motor_models_still_step_through_their_own_step(params: VehicleParams) -> None:
    """A motor object already driven by another plant, or a subclass, is stepped by its own
    ``step`` (not fused into the plant kernel) and gives the same speeds."""

    class Slower(FirstOrderMotors):
        def step(self, omega_cmd: Array, dt_s: float) -> Array:
            return super().step(omega_cmd, 0.5 * dt_s)

    w_h = np.sqrt(hover_omega2(params))
    shared = FirstOrderMotors(params)
    a, b = Plant(params, motors=shared), Plant(params, motors=shared)
    ref = Plant(params, motors=FirstOrderMotors(params))
    slow, slow_ref = Plant(params, motors=Slower(params)), FirstOrderMotors(params)
    for p in (a, ref, slow):
        p.reset(np.zeros(3), Q_LEVEL, omega_rad_s=w_h)
    slow_ref.reset(w_h)
    for k in range(50):
        cmd = w_h + (20.0 if k % 10 < 5 else -20.0)
        np.testing.assert_array_equal(a.step(cmd).omega_rad_s, ref.step(cmd).omega_rad_s)
        assert a.motors.saturated == ref.motors.saturated
        np.testing.assert_array_equal(slow.step(cmd).omega_rad_s, slow_ref.step(cmd, 0.5e-3))
    b.reset(np.zeros(3), Q_LEVEL, omega_rad_s=w_h)  # b steps the shared model via its step()
    np.testing.assert_array_equal(b.step(w_h).omega_rad_s, shared.omega_rad_s)


def test_on_the_ground_the_feet_carry_the_weight(params: VehicleParams) -> None:
    """Dropped from 0.3 m with the rotors at idle, the vehicle lands level, comes to rest at the
    resting height (the feet's static sink included) and the floor's force equals the weight
    minus the idle thrust; it never sinks below the floor by more than the impact's few mm."""
    from thex_sitl.model.environment import Ground

    plant = Plant(params, dt_s=0.004)
    plant.set_ground(Ground())
    plant.reset(np.array([0.0, 0.0, 0.3 + plant.resting_height_m()]), np.array([1.0, 0, 0, 0]))
    idle = np.full(6, params.omega_min_rad_s)
    zs = [plant.step(idle).p_W[2] for _ in range(750)]
    st = plant.state
    thrust = float((wrench_map(params) @ (idle * idle))[2])
    z_rest = plant.resting_height_m() + thrust / (Ground().stiffness_N_m * 4)  # idle lifts a bit
    assert st.p_W[2] == pytest.approx(z_rest, abs=2e-5)
    assert np.abs(st.v_W).max() < 1e-4 and np.abs(st.w_B).max() < 1e-3
    assert np.abs(st.p_W[:2]).max() < 1e-3  # no sliding off
    assert min(zs) > plant.resting_height_m() - 0.01
    a_W, _ = plant.accelerations()
    assert a_W == pytest.approx(np.zeros(3), abs=1e-3)  # at rest: floor + thrust = weight


def test_landing_gear_in_the_vehicle_file_is_checked(tmp_path: Path) -> None:
    from sitl_models import data_path
    from thex_sitl.model.params import DEFAULT_FEET_B_M, ParameterError, load_vehicle

    text = open(data_path("fiber_thex", "vehicle.toml")).read()
    assert np.array_equal(load_vehicle(data_path("fiber_thex", "vehicle.toml")).feet_B_m, DEFAULT_FEET_B_M)
    ok = tmp_path / "ok.toml"
    ok.write_text(
        text + "\n[landing_gear]\nfeet_B_m = [[0.1, 0.0, -0.2], [-0.1, 0.1, -0.2], [-0.1, -0.1, -0.2]]\n"
    )
    assert load_vehicle(ok).feet_B_m.shape == (3, 3)
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\n[landing_gear]\nfeet_B_m = [[0.1, 0.0, 0.2]]\n")
    with pytest.raises(ParameterError, match=r"\[landing_gear\]: every foot must be below"):
        load_vehicle(bad)
