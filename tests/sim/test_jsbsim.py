"""JSBSim plant backend: generated model, units and frames, errors, and cross-validation against
the core RK4 plant (open loop and closed loop).

Tolerances (stated once, used below; measured values in brackets, 1 kHz, substeps = 2):

- state round trip through JSBSim's initial conditions: 1e-9 [1e-15 .. 1e-9 m];
- accelerations at the same state: 2e-5 m/s² [3e-6: the spherical planet's gravity at 1 m
  altitude is 9.81 (1 − 2h/R)] and 1e-9 rad/s² [1e-15];
- open loop, 3.5 s of hover, a step, a rotation and a push on the wall: position 1 mm
  [0.14 mm; 0.008 mm before the impact], attitude 2 mrad [0.3 mrad; 1e-8 rad before it],
  velocity 2 cm/s [6 mm/s, set by the impact and bounces; 0.07 mm/s before it], contact onset
  ±2 steps [0], contact impulse 3 % [0.02 %], final force 0.02 N [4e-4 N];
- hover at the analytic speeds: < 1 mm in 10 s [0.15 mm, the same gravity gradient];
- closed loop (all tasks, both levels; marked slow, ~80 s): RMS tracking errors within
  5 % + 0.1 mm / 0.1 mrad, wrench RMS within 5 % + 0.05 N [position and attitude RMS within 1 %
  wherever they exceed 1e-6, wrench RMS within 1 %].
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams, default_vehicle
from thex_sitl.model.so3 import expm_so3, quat_to_rot, rot_to_quat
from thex_sitl.model.wrench import gravity_wrench, hover_omega2, wrench_map
from thex_sitl.sim.jsbsim_model import aircraft_xml, planet_xml, shipped_model_dir, write_model
from thex_sitl.sim.jsbsim_plant import (
    INSTALL_HINT,
    JsbsimModelError,
    JsbsimPlant,
    JsbsimUnavailableError,
)
from thex_sitl.sim.motors import FirstOrderMotors
from thex_sitl.sim.plant import Plant

P = default_vehicle()
DT = 1e-3


def _omega_for(
    params: VehicleParams,
    a_W: tuple[float, float, float] = (0.0, 0.0, 0.0),
    tau_B: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Speeds giving acceleration a_W and body torque tau_B at level attitude (open-loop input)."""
    rhs = -gravity_wrench(params.mass_kg) + np.r_[params.mass_kg * np.asarray(a_W), tau_B]
    return np.sqrt(np.linalg.solve(wrench_map(params), rhs))


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


# ---------------------------------------------------------------------- model files and errors
def test_shipped_jsbsim_model_is_up_to_date() -> None:
    """sitl_models/jsbsim is exactly what vehicle.toml generates (regenerate if this fails:
    `python -m thex_sitl.sim.jsbsim_model`)."""
    root = shipped_model_dir()
    aircraft = root / "aircraft" / P.name / f"{P.name}.xml"
    assert aircraft.read_text() == aircraft_xml(P)
    assert (root / "planet.xml").read_text() == planet_xml()
    assert "GENERATED" in aircraft.read_text()


@pytest.mark.jsbsim
def test_generated_model_follows_params(tmp_path: Path) -> None:
    heavy = P.scaled(1.3, np.array([1.1, 1.2, 0.9]))
    assert aircraft_xml(heavy) != aircraft_xml(P)
    plant = JsbsimPlant(heavy)  # loads and checks mass and inertia against `heavy`
    assert plant.params.mass_kg == pytest.approx(2.6)
    files = write_model(P, tmp_path)
    assert files.aircraft_xml.is_file() and files.planet_xml.is_file()


def test_missing_jsbsim_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "jsbsim", None)  # makes `import jsbsim` raise ImportError
    with pytest.raises(JsbsimUnavailableError, match=r"pip install 'thex-sitl\[jsbsim\]'") as e:
        JsbsimPlant(P)
    assert isinstance(e.value, ImportError)
    assert INSTALL_HINT == "pip install 'thex-sitl[jsbsim]'"


@pytest.mark.jsbsim
def test_malformed_model_gives_clear_error(tmp_path: Path) -> None:
    files = write_model(P, tmp_path)
    files.aircraft_xml.write_text("<fdm_config name='x'><mass_balance><ixx>")
    with pytest.raises(JsbsimModelError, match=r"failed to load .*fiber_thex\.xml"):
        JsbsimPlant(P, model_dir=tmp_path)


@pytest.mark.jsbsim
def test_missing_model_file_gives_clear_error(tmp_path: Path) -> None:
    with pytest.raises(JsbsimModelError, match="not found; generate it"):
        JsbsimPlant(P, model_dir=tmp_path)


@pytest.mark.jsbsim
def test_model_that_disagrees_with_params_is_rejected() -> None:
    with pytest.raises(JsbsimModelError, match="do not match"):
        JsbsimPlant(P.scaled(1.1), model_dir=shipped_model_dir())


# ---------------------------------------------------------------------- units and frames
@pytest.mark.jsbsim
def test_state_round_trip_through_jsbsim_initial_conditions() -> None:
    plant = JsbsimPlant(P, model_dir=shipped_model_dir())
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = rng.uniform(-2.0, 2.0, 3) + np.array([0.0, 0.0, 2.0])
        q = rot_to_quat(expm_so3(rng.uniform(-1.2, 1.2, 3)))
        v, w = rng.uniform(-1.0, 1.0, 3), rng.uniform(-2.0, 2.0, 3)
        plant.reset(p, q, v_W=v, w_B=w, t_s=1.5)
        s = plant.state
        np.testing.assert_allclose(s.p_W, p, atol=1e-9)
        np.testing.assert_allclose(s.v_W, v, atol=1e-9)
        np.testing.assert_allclose(quat_to_rot(s.q_WB), quat_to_rot(q), atol=1e-9)
        np.testing.assert_allclose(s.w_B, w, atol=1e-12)
        assert s.t_s == 1.5


@pytest.mark.jsbsim
@pytest.mark.parametrize("in_wall", [False, True])
def test_accelerations_equal_the_core_model_at_the_same_state(in_wall: bool) -> None:
    """JSBSim's own ẋ (read back) equals the core EoM: mass, inertia, rotor geometry, drag
    torques, the contact force at the tip and every frame/unit conversion in one check."""
    wall = Wall(point_W=np.array([0.35, 0.0, 0.0]), R_WC=expm_so3(np.array([0.0, 0.1, 0.2])), coulomb_mu=0.3)
    jsb, core = JsbsimPlant(P, wall=wall), Plant(P, wall=wall)
    rng = np.random.default_rng(7)
    for _ in range(4):
        q = rot_to_quat(expm_so3(rng.uniform(-0.3, 0.3, 3)))
        p = np.array([0.0, 0.0, 1.0]) if in_wall else np.array([-2.0, 0.5, 1.0])
        kw: dict[str, Any] = dict(
            v_W=rng.uniform(-0.5, 0.5, 3),
            w_B=rng.uniform(-1.0, 1.0, 3),
            omega_rad_s=rng.uniform(P.omega_min_rad_s, P.omega_max_rad_s, 6),
        )
        for plant in (jsb, core):
            plant.reset(p, q, **kw)
        assert jsb.in_contact() == core.in_contact() == in_wall
        np.testing.assert_allclose(jsb.contact_wrench_C(), core.contact_wrench_C(), atol=1e-12)
        (a_j, wd_j), (a_c, wd_c) = jsb.accelerations(), core.accelerations()
        assert np.linalg.norm(a_c - np.array([0.0, 0.0, -9.81])) > 0.5  # a real load
        np.testing.assert_allclose(a_j, a_c, atol=2e-5)
        np.testing.assert_allclose(wd_j, wd_c, atol=1e-9)


@pytest.mark.jsbsim
def test_free_fall_is_gravity() -> None:
    plant = JsbsimPlant(P)
    plant.reset(np.array([0.0, 0.0, 5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    for _ in range(500):
        s = plant.step_omega2(np.zeros(6))
    # atol: |g| on the sphere at 5 m is 9.81 (1 - 1.6e-6)
    np.testing.assert_allclose(s.p_W, [0.0, 0.0, 5.0 - 0.5 * 9.81 * 0.25], atol=1e-5)
    np.testing.assert_allclose(s.v_W, [0.0, 0.0, -9.81 * 0.5], atol=1e-5)


@pytest.mark.jsbsim
def test_loads_act_in_the_period_they_are_commanded() -> None:
    """No actuation delay or advance: JSBSim integrates with the previous run's derivative unless
    the plant re-evaluates it (a one-period delay), and Adams-Bashforth alone would apply a load
    jump h/2 early. After the multistep history has passed the jump (3 internal steps) the
    velocity change is exactly that of the new thrust held since the period boundary."""
    cmd = _omega_for(P, a_W=(0.0, 0.0, 2.0))
    jsb, core = JsbsimPlant(P), Plant(P)
    for plant in (jsb, core):
        plant.reset(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    for k in range(1, 5):
        vj, vc = jsb.step(cmd).v_W[2], core.step(cmd).v_W[2]
        assert vc == pytest.approx(2.0 * DT * k, rel=1e-9)
        # first period: AB3 start-up transient ≤ 11 % of Δv (a delay or advance would be 50-100 %)
        assert vj == pytest.approx(vc, rel=0.11 if k == 1 else 1e-9)


@pytest.mark.jsbsim
def test_motor_model_runs_in_python() -> None:
    motors_j, motors_c = FirstOrderMotors(P), FirstOrderMotors(P)
    jsb = JsbsimPlant(P, motors=motors_j)
    core = Plant(P, motors=motors_c)
    cmd = _omega_for(P, a_W=(0.5, 0.0, 1.0))
    for plant in (jsb, core):
        plant.reset(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        for _ in range(50):
            plant.step(cmd)
    np.testing.assert_allclose(jsb.state.omega_rad_s, core.state.omega_rad_s, rtol=1e-12)
    assert not np.allclose(jsb.state.omega_rad_s, cmd)  # the lag is still settling
    np.testing.assert_allclose(jsb.state.p_W, core.state.p_W, atol=1e-6)


@pytest.mark.jsbsim
def test_hover_drifts_less_than_a_millimetre_in_ten_seconds() -> None:
    plant = JsbsimPlant(P)
    p0 = np.array([0.0, 0.0, 1.0])
    plant.reset(p0, np.array([1.0, 0.0, 0.0, 0.0]))
    omega = np.sqrt(hover_omega2(P))
    for _ in range(10_000):
        s = plant.step(omega)
    assert s.t_s == pytest.approx(10.0)
    assert np.linalg.norm(s.p_W - p0) < 1e-3
    assert _angle(quat_to_rot(s.q_WB), np.eye(3)) < 1e-9


@pytest.mark.jsbsim
def test_set_wall_none_removes_contact() -> None:
    wall = Wall(point_W=np.array([0.5, 0.0, 0.0]), R_WC=np.eye(3))
    plant = JsbsimPlant(P, wall=wall)
    plant.reset(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    assert plant.in_contact() and plant.contact_wrench_C()[0] > 0.0
    plant.set_wall(None)
    assert not plant.in_contact()
    assert plant.contact_wrench_C().tolist() == [0.0] * 6
    a, _ = plant.accelerations()
    assert abs(a[0]) < 1e-5  # the wall's push is gone from JSBSim too


# ---------------------------------------------------------------------- cross-validation
OPEN_LOOP = [  # (duration s, a_W m/s², tau_B N m) turned into speeds at level attitude
    (0.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # hover
    (0.5, (0.4, 0.0, 0.2), (0.0, 0.0, 0.0)),  # a step in speed, towards the wall
    (0.5, (0.0, 0.0, -0.2), (0.004, 0.006, 0.03)),  # a rotation
    (0.5, (-0.3, 0.0, 0.0), (-0.004, -0.006, -0.03)),  # slow down
    (1.5, (0.4, 0.0, 0.0), (0.0, 0.0, 0.0)),  # reach and push on the wall
]
WALL = Wall(point_W=np.array([0.84, 0.0, 0.0]), R_WC=np.eye(3))


def _open_loop(plant: Plant | JsbsimPlant) -> np.ndarray:
    plant.reset(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    rows = []
    for T, a, tau in OPEN_LOOP:
        omega = _omega_for(P, a, tau)
        for _ in range(round(T / DT)):
            s = plant.step(omega)
            rows.append(np.r_[s.p_W, s.v_W, quat_to_rot(s.q_WB).ravel(), plant.contact_wrench_C()])
    return np.array(rows)


@pytest.mark.jsbsim
def test_open_loop_trajectories_agree_with_the_core_plant() -> None:
    a = _open_loop(Plant(P, wall=WALL))
    b = _open_loop(JsbsimPlant(P, wall=WALL))
    touching_a, touching_b = a[:, 15] > 0.0, b[:, 15] > 0.0
    assert touching_a.sum() > 900  # the sequence really pushes on the wall for ~1 s
    rot = max(
        _angle(ra.reshape(3, 3), rb.reshape(3, 3)) for ra, rb in zip(a[:, 6:15], b[:, 6:15], strict=True)
    )
    assert rot > 0.0 and _angle(a[-1, 6:15].reshape(3, 3), np.eye(3)) > 0.1  # it did rotate
    assert np.abs(a[:, 0:3] - b[:, 0:3]).max() < 1e-3
    assert np.abs(a[:, 3:6] - b[:, 3:6]).max() < 2e-2
    assert rot < 2e-3
    assert abs(int(np.argmax(touching_a)) - int(np.argmax(touching_b))) <= 2
    impulse_a, impulse_b = a[:, 15].sum() * DT, b[:, 15].sum() * DT
    assert impulse_b == pytest.approx(impulse_a, rel=0.03)
    np.testing.assert_allclose(b[-1, 15:], a[-1, 15:], atol=0.02)


CLOSED_LOOP = [(t, lv) for t in ("unconstrained", "constrained", "push-and-slide") for lv in ("acc", "jerk")]


@pytest.mark.jsbsim
@pytest.mark.slow
@pytest.mark.parametrize(("task", "level"), CLOSED_LOOP)
def test_closed_loop_metrics_agree_between_backends(task: str, level: str) -> None:
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    native = run(RunSpec(task=task, level=level, plant="native")).metrics
    jsb = run(RunSpec(task=task, level=level, plant="jsbsim")).metrics
    for name, abs_tol in (
        ("rms_x", 1e-4),
        ("rms_y", 1e-4),
        ("rms_z", 1e-4),
        ("rms_phi", 1e-4),
        ("rms_theta", 1e-4),
        ("rms_psi", 1e-4),
        ("rms_wrench", 0.05),
    ):
        x, y = getattr(native, name), getattr(jsb, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert abs(x - y) <= 0.05 * max(abs(x), abs(y)) + abs_tol, (name, x, y)
    assert jsb.solver_failures == native.solver_failures
    assert jsb.steps == native.steps
