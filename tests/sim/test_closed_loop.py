"""Closed-loop behaviour of both controllers on the three thesis tasks (in-process plant).

Tolerances are what the shipped gains reach with ideal actuators and no noise (README,
"Closed-loop results"); they are loose enough to survive small numerical changes and tight
enough to catch a broken controller (a sign error diverges by metres).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import expm_so3, rot_to_quat
from thex_sitl.model.wrench import wrench_map
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.runlog import quats_to_rots
from thex_sitl.sim.runner import run
from thex_sitl.sim.sides import SimSide
from thex_sitl.sim.spec import RunSpec

pytestmark = pytest.mark.slow

_CACHE: dict[tuple[str, str], RunResult] = {}


def _run(task: str, level: str) -> RunResult:
    key = (task, level)
    if key not in _CACHE:
        _CACHE[key] = run(RunSpec(task=task, level=level))
    return _CACHE[key]


@pytest.mark.parametrize("level", ["acc", "jerk"])
def test_unconstrained_tracks_position_and_attitude(level: str) -> None:
    m = _run("unconstrained", level).metrics
    assert max(m.rms_x, m.rms_y, m.rms_z) < 1e-4  # m
    assert max(m.rms_phi, m.rms_theta, m.rms_psi) < 1e-4  # rad
    assert m.rms_wrench is None and m.contact_events == 0
    assert m.solver_failures == 0


@pytest.mark.parametrize("level", ["acc", "jerk"])
@pytest.mark.parametrize("task", ["constrained", "push-and-slide"])
def test_contact_tasks_converge_and_track_force(task: str, level: str) -> None:
    res = _run(task, level)
    m, log = res.metrics, res.log
    assert m.solver_failures == 0
    # x carries the 2 cm press-through offset of the approach reference while in contact.
    assert m.rms_x < 0.03
    assert max(m.rms_y, m.rms_z) < 3e-3
    assert max(m.rms_phi, m.rms_theta) < 1e-3
    # Yaw: sliding friction at the tip (unknown to the "normal" contact model) twists the vehicle.
    assert m.rms_psi < 1e-2
    assert m.rms_wrench is not None and m.rms_wrench < 1.2  # N, includes the impact transient
    # Contact is made and, at the end, broken; the controller used its constrained formulation.
    assert log.true_contact.any() and not log.true_contact[-1]
    assert log.ctrl_contact.any()
    # Steady pushing: true and measured normal force equal the reference (2.5 N).
    hold = (log.wrench_ref_C[:, 0] > 2.5 - 1e-9) & log.ctrl_contact
    assert hold.sum() > 500
    f_true = log.wrench_true_C[hold, 0]
    f_meas = log.wrench_meas_C[hold, 0]
    np.testing.assert_allclose(f_true, 2.5, atol=0.05)
    np.testing.assert_allclose(f_meas, f_true, atol=1e-9)  # no noise: FT reads the truth
    # ... and the rotors' thrust balances it: the actuation force along the wall normal equals
    # the push (the wall pushes back with the same force), vertical thrust carries the weight.
    params = default_vehicle()
    G = wrench_map(params)
    R = quats_to_rots(np.array([rot_to_quat(expm_so3(np.zeros(3)))]))[0]  # level (tracked)
    thrust_W = (R @ G[:3] @ (log.omega_true[hold] ** 2).T).T
    np.testing.assert_allclose(thrust_W[:, 0], f_true, atol=0.05)
    np.testing.assert_allclose(thrust_W[:, 2], params.mass_kg * 9.81, rtol=1e-3)


def test_push_and_slide_slides_along_the_wall_while_pushing() -> None:
    log = _run("push-and-slide", "jerk").log
    sliding = (log.p_ref_W[:, 1] > 0.05) & (log.p_ref_W[:, 1] < 0.45) & log.ctrl_contact
    assert sliding.sum() > 1000
    assert np.all(log.true_contact[sliding])  # never loses contact while sliding
    assert np.abs(log.p_W[sliding, 1] - log.p_ref_W[sliding, 1]).max() < 5e-3
    assert np.abs(log.wrench_true_C[sliding, 0] - log.wrench_ref_C[sliding, 0]).max() < 0.2


@pytest.mark.parametrize("task", ["constrained", "push-and-slide"])
def test_jerk_level_is_continuous_through_contact_and_acc_level_is_not(task: str) -> None:
    """Thesis claim 5, same scenario for both levels: around contact making and breaking the
    jerk level's command changes by at most a rotor-rate-limited step, the acceleration level's
    jumps by an order of magnitude more."""
    acc, jerk = _run(task, "acc").metrics, _run(task, "jerk").metrics
    assert acc.contact_events >= 2 and jerk.contact_events >= 2
    assert acc.contact_max_domega_rad_s is not None and jerk.contact_max_domega_rad_s is not None
    # Rotor-rate limit per 1 ms step at hover speed: dF/dt 25 N/s -> dω = 25/(2 c_f ω) dt ≈ 1.3 rad/s.
    assert jerk.max_domega_rad_s < 5.0
    assert acc.contact_max_domega_rad_s > 20 * jerk.contact_max_domega_rad_s


def test_same_seed_same_run_bit_for_bit_with_noise() -> None:
    spec = RunSpec(task="constrained", level="jerk", noise="ft", model_error="M", seed=7, duration_s=5.0)
    a, b = run(spec), run(spec)
    np.testing.assert_array_equal(a.log.omega_cmd, b.log.omega_cmd)
    c = run(RunSpec(task="constrained", level="jerk", noise="ft", model_error="M", seed=8, duration_s=5.0))
    assert not np.array_equal(a.log.omega_cmd, c.log.omega_cmd)


@pytest.mark.parametrize("solver", ["osqp", "quadprog"])
def test_other_solvers_fly_the_same_run(solver: str) -> None:
    base = run(RunSpec(task="constrained", level="jerk", duration_s=6.0))
    other = run(RunSpec(task="constrained", level="jerk", duration_s=6.0, solver=solver))
    assert other.metrics.solver_failures == 0
    np.testing.assert_allclose(other.log.p_W, base.log.p_W, atol=1e-6)
    np.testing.assert_allclose(other.log.wrench_true_C, base.log.wrench_true_C, atol=1e-4)


def test_first_order_motors_still_fly_the_task() -> None:
    m = run(RunSpec(task="push-and-slide", level="jerk", motors="first_order")).metrics
    assert m.solver_failures == 0
    assert max(m.rms_y, m.rms_z) < 0.01 and m.rms_wrench is not None and m.rms_wrench < 1.5


@pytest.mark.parametrize("holonomic", ["a_con", "equality", "inequality", "task"])
def test_every_holonomic_option_of_the_acceleration_level_makes_stable_contact(holonomic: str) -> None:
    """Thesis 3.2.4's four ways to handle J_con a = −J̇_con ν all push 2.5 N."""
    res = run(RunSpec(task="constrained", level="acc", duration_s=7.4, controller={"holonomic": holonomic}))
    log = res.log
    hold = (log.wrench_ref_C[:, 0] > 2.5 - 1e-9) & log.ctrl_contact
    assert res.metrics.solver_failures == 0 and hold.sum() > 500
    np.testing.assert_allclose(log.wrench_true_C[hold, 0], 2.5, atol=0.1)


@pytest.mark.parametrize(
    ("option", "value"),
    [("omega2_source", "measured"), ("wdot_source", "differentiated"), ("wdot_source", "measured")],
)
def test_jerk_level_feedback_sources_all_fly_the_contact_task(option: str, value: str) -> None:
    res = run(RunSpec(task="constrained", level="jerk", duration_s=7.4, controller={option: value}))
    log = res.log
    hold = (log.wrench_ref_C[:, 0] > 2.5 - 1e-9) & log.ctrl_contact
    assert res.metrics.solver_failures == 0 and hold.sum() > 500
    np.testing.assert_allclose(log.wrench_true_C[hold, 0], 2.5, atol=0.1)
    assert res.metrics.max_domega_rad_s < 5.0


def test_measured_angular_acceleration_is_the_one_the_jerk_level_uses() -> None:
    """``wdot_source = "measured"`` gives the simulated vehicle an angular-acceleration sensor
    and the controller uses it: with a wrong allocation model (G error) the model's ω̇ (eq. 1
    inverted with G̃) biases the attitude, the measured one does not (measured: φ RMS 1.8e-2 vs
    5.8e-5 rad). Before, the sample did not exist and "measured" silently flew on the model."""
    spec = RunSpec(task="unconstrained", level="jerk", duration_s=5.0, model_error="G", seed=2)
    assert SimSide(spec).meas.wdot_B is None
    measured = replace(spec, controller={"wdot_source": "measured"})
    assert SimSide(measured).meas.wdot_B is not None
    model = run(spec).metrics
    meas = run(measured).metrics
    assert meas.rms_phi < 0.05 * model.rms_phi and meas.rms_theta < 0.05 * model.rms_theta


def test_ignoring_the_holonomic_constraint_mistracks_the_force() -> None:
    """Thesis 3.2.4: without it the QP's a* (towards the press-through reference) violates the
    contact and the controller pushes harder than asked (measured: 3.8 N for 2.5 N)."""
    log = run(RunSpec(task="constrained", level="acc", duration_s=7.4, controller={"holonomic": "none"})).log
    hold = (log.wrench_ref_C[:, 0] > 2.5 - 1e-9) & log.ctrl_contact
    assert np.abs(log.wrench_true_C[hold, 0] - 2.5).mean() > 0.5


def test_run_leaves_the_garbage_collector_as_it_found_it() -> None:
    """The loop freezes the heap for speed; afterwards nothing stays frozen (a campaign worker
    runs hundreds of runs: frozen garbage would never be freed)."""
    import gc

    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    assert gc.get_freeze_count() == 0
    run(RunSpec(task="constrained", level="jerk", duration_s=0.05))
    assert gc.get_freeze_count() == 0


def _steady(log) -> np.ndarray:
    """True normal force in the 0.2 s holds before the slide starts (t = 7 s) and ends (12 s)."""
    t = log.t_s
    sel = ((t > 6.8) & (t < 7.0)) | ((t > 11.8) & (t < 12.0))
    return log.wrench_true_C[sel, 0]


@pytest.mark.parametrize("level", ["acc", "jerk"])
def test_steady_push_has_no_force_bias(level: str) -> None:
    """The normal target is the deflection f_ref/k̂ that carries the force: the steady push
    equals the 2.5 N reference to 0.005 N; the thesis-literal target (tip back to the undeformed
    surface, normal_target = "surface") leaves the documented bias of 0.02-0.04 N."""
    f = _steady(_run("push-and-slide", level).log)
    assert f.size > 300
    np.testing.assert_allclose(f, 2.5, atol=0.005)
    thesis = run(
        RunSpec(task="push-and-slide", level=level, duration_s=7.0, controller={"normal_target": "surface"})
    )
    f_th = _steady(thesis.log)
    assert f_th.size > 150
    assert 0.02 < 2.5 - float(f_th.mean()) < 0.04


def test_saturation_flags_name_the_bound_that_was_hit() -> None:
    """Jerk level, push-and-slide: a step is flagged rate-saturated exactly when a rotor's
    commanded d(ω²)/dt (from the logged commands) sits on the hardware thrust-rate limit; the
    counts reach the metrics."""
    res = _run("push-and-slide", "jerk")
    log, m = res.log, res.metrics
    p = default_vehicle()
    w2 = log.omega_cmd**2
    rate = np.diff(w2, axis=0) / 1e-3
    on_hi = np.abs(rate - p.omega2_rate_max) <= 1e-4 * p.omega2_rate_max
    on_lo = np.abs(rate - p.omega2_rate_min) <= 1e-4 * abs(p.omega2_rate_min)
    at_limit = (on_hi | on_lo).any(axis=1)
    flagged = (log.saturation[1:] & 2) != 0
    assert at_limit.sum() > 100
    np.testing.assert_array_equal(flagged, at_limit)
    assert m.saturated_rate_steps == int(np.count_nonzero(log.saturation & 2)) > 100
    assert m.saturated_steps == int(np.count_nonzero(log.saturation))
    assert np.array_equal(log.saturated, log.saturation != 0)
    # the acceleration level has no rate bound
    assert _run("push-and-slide", "acc").metrics.saturated_rate_steps == 0
