"""Sensors (noise semantics, reproducibility, FT transform, IMU specific force) and the
controller-side model errors."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import Array, log_so3, quat_to_rot, rot_to_quat, rpy_to_rot
from thex_sitl.model.wrench import GRAVITY_M_S2, hover_omega2, wrench_map
from thex_sitl.sim.model_error import perturb_model
from thex_sitl.sim.plant import Plant
from thex_sitl.sim.sensors import NoiseSpec, SensorConfig, SensorSuite, thesis_noise
from thex_sitl.types import Measurement

DT = 1e-3
Q_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
F_PUSH = 3.0  # N


@pytest.fixture(scope="module")
def params() -> VehicleParams:
    return default_vehicle()


def hovering(params: VehicleParams, q: Array = Q_LEVEL) -> Plant:
    plant = Plant(params, dt_s=DT)
    R = quat_to_rot(q)
    plant.reset(
        np.array([0.1, 0.2, 1.0]),
        q,
        v_W=np.array([0.3, -0.1, 0.05]),
        w_B=np.array([0.01, -0.02, 0.03]),
        omega_rad_s=np.sqrt(hover_omega2(params, R)),
    )
    return plant


def pushing(params: VehicleParams, yaw: float = 0.0) -> Plant:
    """Robot at yaw ``yaw`` at the pushing equilibrium: +F_PUSH along body x at the tip into a
    wall whose contact frame is yawed the same way."""
    k = 1.0e4
    R = rpy_to_rot(np.array([0.0, 0.0, yaw]))
    tip_W = R @ params.p_ee_B_m
    wall = Wall(point_W=tip_W - F_PUSH / k * R[:, 0], R_WC=R, stiffness_N_m=k)
    m = params.mass_kg
    tau = -np.cross(params.p_ee_B_m, [-F_PUSH, 0.0, 0.0])
    w2 = np.linalg.solve(wrench_map(params), np.concatenate([[F_PUSH, 0.0, m * 9.81], tau]))
    plant = Plant(params, wall=wall, dt_s=DT)
    plant.reset(np.zeros(3), rot_to_quat(R), omega_rad_s=np.sqrt(w2))
    for _ in range(50):
        plant.step(np.sqrt(w2))
    return plant


def as_vector(m: Measurement) -> Array:
    parts = [m.p_W, m.v_W, m.q_WB, m.gyro_B, m.accel_B, m.omega_rad_s]
    parts += [m.ft_S if m.ft_S is not None else np.zeros(0)]
    parts += [m.wdot_B if m.wdot_B is not None else np.zeros(0)]
    return np.concatenate(parts)


# ---------------------------------------------------------------------------- noise specs


def test_noise_spec_power_follows_simulink_band_limited_white_noise() -> None:
    assert NoiseSpec(power=0.01).std_at(1e-3) == pytest.approx(math.sqrt(10.0))
    assert NoiseSpec(power=0.01).std_at(4e-3) == pytest.approx(math.sqrt(2.5))
    assert NoiseSpec(std=0.2).std_at(1e-3) == 0.2
    assert NoiseSpec().std_at(1e-3) == 0.0
    np.testing.assert_array_equal(NoiseSpec(bias=(1.0, 2.0, 3.0)).bias_vector(3), [1, 2, 3])
    with pytest.raises(ValueError, match="not both"):
        NoiseSpec(power=0.1, std=0.1)
    with pytest.raises(ValueError, match="std"):
        NoiseSpec(std=-1.0)
    with pytest.raises(ValueError, match="entries"):
        NoiseSpec(bias=(1.0, 2.0)).bias_vector(3)


def test_thesis_presets() -> None:
    assert thesis_noise("none") == SensorConfig()
    ft = thesis_noise("ft")
    assert ft.ft_force.power == 0.01 and ft.ft_torque.power == 0.01
    assert ft.accel == NoiseSpec() and ft.gyro == NoiseSpec()
    imu = thesis_noise("imu")
    assert imu.accel.power == 0.001 and imu.wdot.power == 0.001
    assert imu.gyro == NoiseSpec()  # the gyro is part of the attitude estimate (thesis 3.3.4)
    assert imu.ft_force == NoiseSpec() and imu.position == NoiseSpec()
    with pytest.raises(ValueError, match="'none', 'ft', 'imu'"):
        thesis_noise("gps")


@pytest.mark.parametrize(
    ("case", "fields", "power"),
    [
        ("ft", ("ft_force", "ft_torque"), 0.01),
        ("imu", ("accel",), 0.001),
    ],
)
def test_sample_std_matches_power_over_ts(
    params: VehicleParams, case: str, fields: tuple[str, ...], power: float
) -> None:
    plant = hovering(params)
    true = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
    suite = SensorSuite(params, thesis_noise(case), np.random.default_rng(1), DT)
    n = 20_000
    samples: dict[str, list[Array]] = {
        "ft_force": [],
        "ft_torque": [],
        "gyro": [],
        "accel": [],
        "p_W": [],
    }
    for _ in range(n):
        m = suite.measure(plant)
        assert m.ft_S is not None
        samples["ft_force"].append(m.ft_S[:3])
        samples["ft_torque"].append(m.ft_S[3:])
        samples["gyro"].append(m.gyro_B - true.gyro_B)
        samples["accel"].append(m.accel_B - true.accel_B)
        samples["p_W"].append(m.p_W - true.p_W)
    sigma = math.sqrt(power / DT)
    for name in fields:
        e = np.array(samples[name])
        # sample std has relative standard error 1/√(2n) = 0.5 %; allow 3 %
        np.testing.assert_allclose(e.std(axis=0), sigma, rtol=0.03)
        assert np.all(np.abs(e.mean(axis=0)) < 5 * sigma / math.sqrt(n))
        # independent axes
        assert abs(np.asarray(np.corrcoef(e.T))[0, 1]) < 0.05
    np.testing.assert_array_equal(np.array(samples["p_W"]), 0.0)  # untouched channels
    if case == "imu":
        np.testing.assert_array_equal(np.array(samples["gyro"]), 0.0)


def test_attitude_noise_is_a_small_body_rotation_of_the_given_std(params: VehicleParams) -> None:
    q = rot_to_quat(rpy_to_rot(np.array([0.05, -0.03, 0.7])))
    plant = hovering(params, q)
    sigma = 0.01
    suite = SensorSuite(params, SensorConfig(attitude=NoiseSpec(std=sigma)), np.random.default_rng(5), DT)
    R = quat_to_rot(q)
    errs = []
    for _ in range(5000):
        m = suite.measure(plant)
        assert abs(np.linalg.norm(m.q_WB) - 1.0) < 1e-12
        errs.append(log_so3(R.T @ quat_to_rot(m.q_WB)))
    np.testing.assert_allclose(np.array(errs).std(axis=0), sigma, rtol=0.05)


def test_bias_is_a_constant_offset(params: VehicleParams) -> None:
    plant = hovering(params)
    cfg = SensorConfig(gyro=NoiseSpec(bias=0.1), accel=NoiseSpec(bias=(0.0, 0.5, -0.5)))
    suite = SensorSuite(params, cfg, np.random.default_rng(0), DT)
    true = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
    for _ in range(3):
        m = suite.measure(plant)
        np.testing.assert_allclose(m.gyro_B, true.gyro_B + 0.1, rtol=0, atol=1e-15)
        np.testing.assert_allclose(m.accel_B, true.accel_B + np.array([0.0, 0.5, -0.5]), rtol=0, atol=1e-14)


# ---------------------------------------------------------------------------- reproducibility


def run_measurements(params: VehicleParams, seed: int, cfg: SensorConfig) -> Array:
    plant = pushing(params)
    suite = SensorSuite(params, cfg, np.random.default_rng(seed), DT)
    out = []
    for _ in range(20):
        plant.step(plant.state.omega_rad_s)
        out.append(as_vector(suite.measure(plant)))
    return np.array(out)


def test_same_seed_same_measurements_bit_for_bit(params: VehicleParams) -> None:
    cfg = replace(
        thesis_noise("ft"),
        gyro=NoiseSpec(std=0.01),
        position=NoiseSpec(std=1e-3),
        attitude=NoiseSpec(std=1e-3),
        omega=NoiseSpec(std=1.0),
    )
    a = run_measurements(params, 42, cfg)
    b = run_measurements(params, 42, cfg)
    c = run_measurements(params, 43, cfg)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.any(a != c, axis=0)[:3])  # position differs
    assert np.mean(a != c) > 0.5


def test_noise_of_one_channel_does_not_depend_on_the_others(params: VehicleParams) -> None:
    plant = hovering(params)
    imu = SensorSuite(params, thesis_noise("imu"), np.random.default_rng(9), DT)
    both_cfg = replace(thesis_noise("imu"), ft_force=NoiseSpec(power=0.01))
    both = SensorSuite(params, both_cfg, np.random.default_rng(9), DT)
    for _ in range(5):
        a, b = imu.measure(plant), both.measure(plant)
        np.testing.assert_array_equal(a.accel_B, b.accel_B)
        np.testing.assert_array_equal(a.gyro_B, b.gyro_B)
        assert a.ft_S is not None and b.ft_S is not None
        assert np.all(a.ft_S[:3] != b.ft_S[:3])


# ---------------------------------------------------------------------------- true signals


def test_zero_noise_gives_exact_true_values(params: VehicleParams) -> None:
    plant = pushing(params)
    st = plant.state
    suite = SensorSuite(params, SensorConfig(wdot_enabled=True), np.random.default_rng(0), DT)
    m = suite.measure(plant)
    a_W, wdot_B = plant.accelerations()
    R = quat_to_rot(st.q_WB)
    assert m.t_s == st.t_s
    for got, want in (
        (m.p_W, st.p_W),
        (m.v_W, st.v_W),
        (m.q_WB, st.q_WB),
        (m.gyro_B, st.w_B),
        (m.omega_rad_s, st.omega_rad_s),
        (m.wdot_B, wdot_B),
    ):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(m.accel_B, R.T @ (a_W - np.array([0.0, 0.0, -9.81])))
    assert SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(plant).wdot_B is None
    no_ft = SensorSuite(params, SensorConfig(ft_enabled=False), np.random.default_rng(0), DT)
    assert no_ft.measure(plant).ft_S is None


def test_specific_force_is_plus_g_along_body_z_in_hover(params: VehicleParams) -> None:
    for rpy in ((0.0, 0.0, 0.0), (0.15, -0.1, 1.2)):
        R = rpy_to_rot(np.array(rpy))
        plant = hovering(params, rot_to_quat(R))
        m = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
        np.testing.assert_allclose(m.accel_B, R.T @ [0.0, 0.0, GRAVITY_M_S2], atol=1e-9)
    # free fall: an accelerometer reads zero
    plant = hovering(params)
    plant.step_omega2(np.zeros(6))
    m = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
    np.testing.assert_allclose(m.accel_B, 0.0, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 2.0])
def test_ft_reads_the_push_along_sensor_x(params: VehicleParams, yaw: float) -> None:
    plant = pushing(params, yaw)
    assert plant.wall is not None
    for wall in (None, plant.wall):  # from the plant's wall, or given explicitly (as a runner does)
        suite = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT, wall=wall)
        m = suite.measure(plant)
        assert m.ft_S is not None
        assert m.ft_S[0] == pytest.approx(F_PUSH, rel=1e-3)
        np.testing.assert_allclose(m.ft_S[1:], 0.0, atol=1e-6)


def test_ft_frame_and_moment_transfer(params: VehicleParams) -> None:
    """Sensor yawed by +90° about body z and offset from the stick axis: the push along body x
    reads along sensor −y, with the moment (p_tip − p_sensor) × f."""
    p_ft = np.array([0.12, 0.0, 0.03])
    sensor_params = replace(params, p_ft_B_m=p_ft, R_B_ft=rpy_to_rot(np.array([0, 0, math.pi / 2])))
    plant = pushing(params)
    m = SensorSuite(sensor_params, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
    assert m.ft_S is not None
    f_B = np.array([plant.contact_wrench_C()[0], 0.0, 0.0])  # wall normal = body x here
    m_B = np.cross(params.p_ee_B_m - p_ft, f_B)
    assert m_B[1] == pytest.approx(-0.03 * f_B[0])  # tip 3 cm below the sensor origin
    R_ftB = sensor_params.R_B_ft.T
    np.testing.assert_allclose(m.ft_S[:3], R_ftB @ f_B, atol=1e-9)
    np.testing.assert_allclose(m.ft_S[3:], R_ftB @ m_B, atol=1e-9)
    assert m.ft_S[1] == pytest.approx(-f_B[0])


def test_ft_saturates_at_its_range(params: VehicleParams) -> None:
    small = replace(params, ft_force_range_N=1.0)
    plant = pushing(params)
    m = SensorSuite(small, SensorConfig(), np.random.default_rng(0), DT).measure(plant)
    assert m.ft_S is not None and m.ft_S[0] == 1.0


def test_ft_reads_zero_off_contact(params: VehicleParams) -> None:
    m = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT).measure(hovering(params))
    np.testing.assert_array_equal(m.ft_S, np.zeros(6))


# ---------------------------------------------------------------------------- model errors


def test_model_error_none_is_exact(params: VehicleParams) -> None:
    p, G = perturb_model(params, "none")
    assert p is params
    np.testing.assert_array_equal(G, wrench_map(params))


def test_model_error_M_within_bounds_and_reproducible(params: VehicleParams) -> None:
    devs = []
    for seed in range(20):
        p, G = perturb_model(params, "M", 0.07, np.random.default_rng(seed))
        q, _ = perturb_model(params, "M", 0.07, np.random.default_rng(seed))
        assert p.mass_kg == q.mass_kg and np.array_equal(p.inertia_kg_m2, q.inertia_kg_m2)
        f = np.concatenate([[p.mass_kg / params.mass_kg], p.inertia_diag / params.inertia_diag])
        assert np.all(np.abs(f - 1.0) <= 0.07)
        devs.append(np.abs(f - 1.0))
        np.testing.assert_array_equal(G, wrench_map(params))  # G untouched
        np.testing.assert_array_equal(p.p_ee_B_m, params.p_ee_B_m)
    devs_a = np.array(devs)
    assert devs_a.max() > 0.06  # the whole range is used
    assert np.all(devs_a.std(axis=0) > 0.01)  # independent draws per quantity
    p1, _ = perturb_model(params, "M", 0.07, np.random.default_rng(1))
    p2, _ = perturb_model(params, "M", 0.07, np.random.default_rng(2))
    assert p1.mass_kg != p2.mass_kg


def test_model_error_G_within_bounds_and_full_rank(params: VehicleParams) -> None:
    G = wrench_map(params)
    nz = np.abs(G) > 1e-12 * np.abs(G).max()
    ratios = []
    for seed in range(20):
        p, Gc = perturb_model(params, "G", 0.07, np.random.default_rng(seed))
        assert p is params
        r = Gc[nz] / G[nz]
        assert np.all(np.abs(r - 1.0) <= 0.07 + 1e-12)
        assert np.linalg.matrix_rank(Gc) == 6
        ratios.append(r)
        _, Gd = perturb_model(params, "G", 0.07, np.random.default_rng(seed))
        np.testing.assert_array_equal(Gc, Gd)
    assert np.max(np.abs(np.array(ratios) - 1.0)) > 0.068
    assert len(np.unique(np.round(ratios[0], 12))) > 20  # entries perturbed independently


def test_model_error_rejects_bad_input(params: VehicleParams) -> None:
    with pytest.raises(ValueError, match="'none', 'M', 'G'"):
        perturb_model(params, "inertia", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        perturb_model(params, "M")
    with pytest.raises(ValueError, match="max_dev"):
        perturb_model(params, "G", 1.5, np.random.default_rng(0))


# ---------------------------------------------------------------------------- compiled sensor path


class _ProtocolOnly:
    """A plant seen only through the SensedPlant protocol (as other backends are)."""

    def __init__(self, plant: Plant) -> None:
        self._p = plant
        self.wall = plant.wall

    @property
    def state(self):  # type: ignore[no-untyped-def]
        return self._p.state

    def accelerations(self) -> tuple[Array, Array]:
        return self._p.accelerations()

    def contact_wrench_C(self) -> Array:
        return self._p.contact_wrench_C()


NOISY = SensorConfig(
    position=NoiseSpec(std=0.01, bias=0.001),
    velocity=NoiseSpec(std=0.02),
    attitude=NoiseSpec(std=0.01, bias=(0.001, -0.002, 0.0)),
    gyro=NoiseSpec(std=0.01),
    accel=NoiseSpec(power=1e-3),
    omega=NoiseSpec(std=1.0),
    ft_force=NoiseSpec(power=0.01),
    ft_torque=NoiseSpec(power=0.01, bias=0.05),
    wdot=NoiseSpec(std=0.5),
    wdot_enabled=True,
)


def _reference_measurement(params: VehicleParams, plant: Plant, cfg: SensorConfig, z: Array) -> Array:
    """The documented sensor model with numpy, from the block z of 30 standard normals."""
    std = np.concatenate(
        [
            np.full(n, getattr(cfg, c).std_at(DT))
            for c, n in (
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
        ]
    )
    bias = np.concatenate(
        [
            getattr(cfg, c).bias_vector(n)
            for c, n in (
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
        ]
    )
    e = std * z + bias
    st = plant.state
    a_W, wdot_B = plant.accelerations()
    R = quat_to_rot(st.q_WB)
    dq = e[6:9]
    th = np.linalg.norm(dq)
    b = np.concatenate([[math.cos(th / 2)], math.sin(th / 2) * dq / th])
    qa, qv = st.q_WB[0], st.q_WB[1:]
    q = np.concatenate([[qa * b[0] - qv @ b[1:]], qa * b[1:] + b[0] * qv + np.cross(qv, b[1:])])
    w_C = plant.contact_wrench_C()
    assert plant.wall is not None
    f_B = R.T @ plant.wall.R_WC @ w_C[:3]
    R_ft = params.R_B_ft.T
    ft = np.concatenate([R_ft @ f_B, R_ft @ np.cross(params.p_ee_B_m - params.p_ft_B_m, f_B)])
    rng_ft = np.array([params.ft_force_range_N] * 3 + [params.ft_torque_range_N_m] * 3)
    ft = np.clip(ft + e[21:27], -rng_ft, rng_ft)
    return np.concatenate(
        [
            st.p_W + e[0:3],
            st.v_W + e[3:6],
            q / np.linalg.norm(q),
            st.w_B + e[9:12],
            R.T @ (a_W - np.array([0, 0, -GRAVITY_M_S2])) + e[12:15],
            st.omega_rad_s + e[15:21],
            ft,
            wdot_B + e[27:30],
        ]
    )


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_compiled_measure_matches_a_numpy_reference(params: VehicleParams, yaw: float) -> None:
    plant = pushing(params, yaw)
    assert plant.in_contact()
    suite = SensorSuite(params, NOISY, np.random.default_rng(4), DT)
    twin = np.random.default_rng(4)
    for _ in range(20):
        m = suite.measure(plant)
        ref = _reference_measurement(params, plant, NOISY, twin.standard_normal(30))
        np.testing.assert_allclose(as_vector(m), ref, rtol=1e-12, atol=1e-12)
        plant.step(plant.state.omega_rad_s)


def test_one_block_of_30_normals_per_sample(params: VehicleParams) -> None:
    """The stream is consumed exactly as rng.standard_normal(30) per sample, so seeded results
    do not depend on how the sensors draw it."""
    plant = hovering(params)
    rng, twin = np.random.default_rng(9), np.random.default_rng(9)
    suite = SensorSuite(params, NOISY, rng, DT)
    for _ in range(7):
        suite.measure(plant)
        twin.standard_normal(30)
    assert rng.bit_generator.state == twin.bit_generator.state


def test_any_sensed_plant_gives_the_same_measurement(params: VehicleParams) -> None:
    """The Plant fast path (its truth vector) and the SensedPlant protocol agree bit for bit."""
    plant = pushing(params, 0.3)
    a = SensorSuite(params, NOISY, np.random.default_rng(2), DT, wall=plant.wall)
    b = SensorSuite(params, NOISY, np.random.default_rng(2), DT, wall=plant.wall)
    other = _ProtocolOnly(plant)
    for _ in range(10):
        np.testing.assert_array_equal(as_vector(a.measure(plant)), as_vector(b.measure(other)))
        np.testing.assert_array_equal(a.ft_true_S(plant), b.ft_true_S(other))
        plant.step(plant.state.omega_rad_s)


def test_measurement_arrays_are_independent(params: VehicleParams) -> None:
    plant = hovering(params)
    suite = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT)
    m1 = suite.measure(plant)
    kept = as_vector(m1).copy()
    m1.p_W[:] = 5.0
    m2 = suite.measure(plant)
    np.testing.assert_array_equal(as_vector(m2), kept)
    np.testing.assert_array_equal(plant.state.p_W, kept[0:3])


def test_contact_wrench_without_a_known_wall_is_an_error(params: VehicleParams) -> None:
    plant = pushing(params)
    other = _ProtocolOnly(plant)
    other.wall = None
    suite = SensorSuite(params, SensorConfig(), np.random.default_rng(0), DT)
    with pytest.raises(ValueError, match="no wall is known"):
        suite.measure(other)
