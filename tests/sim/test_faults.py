"""Fault matrix, in-process rows: each test injects one fault into the closed loop
(thex_sitl.sim.faults through RunSpec.faults) and checks the behaviour and the supervisor's record.
The task starts 3 cm before the wall so contact is made within a second (tests stay short)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from thex_sitl.control.supervisor import FaultFlag
from thex_sitl.model.params import default_vehicle
from thex_sitl.sim.faults import Fault, FaultSchedule
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task, parse_task

WALL_X = 1.6
P = default_vehicle()
EE_X = float(P.p_ee_B_m[0])


def _task(duration_s: float = 3.0) -> Task:
    wp = [
        (0.0, 0.97, 0.0),
        (0.6, 1.02, 0.0),
        (1.2, 1.02, 2.5),
        (3.0, 1.02, 2.5),
        (3.5, 1.02, 0.0),
        (4.5, 0.8, 0.0),
    ]
    doc = {
        "name": "near-wall",
        "duration_s": max(duration_s, 4.5),
        "initial": {"position_W_m": [0.97, 0.0, 1.0], "rpy_deg": [0.0, 0.0, 0.0]},
        "wall": {
            "point_W_m": [WALL_X, 0.0, 0.0],
            "rpy_WC_deg": [0.0, 0.0, 0.0],
            "stiffness_N_m": 1.0e4,
            "damping_N_s_m": 150.0,
            "viscous_friction_N_s_m": 2.0,
            "coulomb_mu": 0.0,
        },
        "contact": {
            "type": "normal",
            "f_min_N": 0.5,
            "mu_s": 0.5,
            "cone_sides": 8,
            "detect_on_N": 1.0,
            "detect_off_N": 0.3,
            "windows_s": [[0.3, 3.5]],
        },
        "waypoint": [
            {"t_s": t, "position_W_m": [x, 0.0, 1.0], "rpy_deg": [0.0, 0.0, 0.0], "force_C_N": [f, 0.0, 0.0]}
            for t, x, f in wp
        ],
    }
    return parse_task(doc)


def _run(faults: tuple = (), duration_s: float = 3.0, level: str = "jerk", **kw: object) -> RunResult:
    return run(
        RunSpec(task="constrained", level=level, duration_s=duration_s, faults=faults, **kw),
        task=_task(duration_s),
    )


def _flags(res: RunResult) -> np.ndarray:
    assert res.supervisor is not None
    return np.array(res.supervisor.flag_log, dtype=np.int64)


def _tip_x(res: RunResult) -> np.ndarray:
    return res.log.p_W[:, 0] + EE_X  # level attitude throughout (checked separately by rpy)


def _finite_and_bounded(res: RunResult) -> None:
    om = res.log.omega_cmd
    assert np.all(np.isfinite(om))
    assert om.min() >= P.omega_min_rad_s - 1e-9 and om.max() <= P.omega_max_rad_s + 1e-9


def _rate_ok(res: RunResult, tol: float = 1.0) -> None:
    w2 = res.log.omega_cmd**2
    d = np.diff(w2, axis=0)
    assert d.min() >= P.omega2_rate_min * 1e-3 - tol
    assert d.max() <= P.omega2_rate_max * 1e-3 + tol


def _events(res: RunResult, fault: str) -> list[tuple[float, str, str]]:
    assert res.supervisor is not None
    return [e for e in res.supervisor.events if e[1] == fault]


@pytest.fixture(scope="module")
def nominal() -> RunResult:
    return _run()


@pytest.mark.slow
def test_nominal_run_makes_contact_and_supervisor_is_transparent(nominal: RunResult) -> None:
    log = nominal.log
    assert log.ctrl_contact[1500:].all()  # contact made and held
    f = log.wrench_true_C[2500:, 0]
    assert abs(f.mean() - 2.5) < 0.3
    sup = nominal.supervisor
    assert sup is not None and sup.rejected == {}
    assert not [e for e in sup.events if e[1] in ("retreat", "pose", "imu", "ft")]
    raw = _run(supervised=False)
    np.testing.assert_array_equal(raw.log.omega_cmd, log.omega_cmd)  # bit for bit


T_F = 2.0  # fault start, s (in steady pushing at 2.5 N)
K_F = 2000


@pytest.mark.slow
def test_ft_loss_in_contact_backs_off_slowly_then_recovers() -> None:
    res = _run(((T_F, 2.5, "drop", {"group": "ft"}),))
    fl, v = _flags(res), res.log.v_W
    k_deg = K_F + 5  # hold 5 periods, then degraded
    assert not (fl[K_F:k_deg] & FaultFlag.RETREAT).any() and (fl[K_F:k_deg] & FaultFlag.FT_HOLD).all()
    assert (fl[k_deg:2500] & FaultFlag.RETREAT).all()
    assert not res.log.ctrl_contact[k_deg + 1 : 2500].any()  # contact mode left
    assert v[K_F:2690, 0].max() < 0.02  # no lunge toward the wall while backing off
    assert -0.2 < v[K_F:2690, 0].min() < -0.05  # backing off at about 0.1 m/s
    assert _tip_x(res)[2690] < WALL_X - 0.03
    ev = [e[2] for e in _events(res, "ft")]
    assert ev == ["hold", "degraded", "ok"]  # 0.5 s: never "safe"; recovery at 2.5 s
    assert [e[2] for e in _events(res, "retreat")] == ["ft_lost", "released"]
    assert res.supervisor is not None and res.supervisor.counters["retreat:ft_lost"] == 1
    _finite_and_bounded(res)
    _rate_ok(res)


@pytest.mark.slow
def test_ft_saturation_in_contact_backs_off() -> None:
    res = _run(((T_F, 2.5, "ft_saturation", {}),))
    assert res.supervisor is not None and res.supervisor.rejected["ft:saturated"] == 500
    fl, v = _flags(res), res.log.v_W
    assert (fl[K_F + 5 : 2500] & FaultFlag.RETREAT).all()
    assert v[K_F:2690, 0].max() < 0.02
    assert _tip_x(res)[2690] < WALL_X - 0.03
    _finite_and_bounded(res)


@pytest.mark.slow
def test_wall_removed_while_pushing_no_runaway() -> None:
    res = _run(((T_F, 10.0, "remove_wall", {}),))
    tip, v = _tip_x(res), res.log.v_W
    assert tip[K_F:].max() < WALL_X + 0.02  # never more than 2 cm past the wall plane
    assert np.abs(v[K_F:]).max() < 0.25
    assert v[2500:, 0].max() <= 0.0 + 1e-3 and tip[-1] < WALL_X - 0.03  # retreated
    assert [e[2] for e in _events(res, "retreat")] == ["contact_lost"]
    # flagged once the controller has stayed out of contact mode for contact_lost_s (50 ms): a
    # noisy FT sample below the off threshold is not a lost wall
    assert (_flags(res)[K_F + 5 + 50 :] & FaultFlag.CONTACT_LOST).all()
    assert not res.log.true_contact[K_F + 1 :].any()
    _finite_and_bounded(res)
    _rate_ok(res)


def test_wall_guard_clamps_reference_without_supervisor_runaway() -> None:
    """Unsupervised, the same fault drives the tip to the reference 2 cm past the wall; the
    supervisor's guard and retreat are what keep it out (control for the test above)."""
    raw = run(
        RunSpec(task="constrained", duration_s=3.0, faults=((T_F, 10.0, "remove_wall"),), supervised=False),
        task=_task(),
    )
    assert _tip_x(raw)[K_F:].max() > WALL_X + 0.01


@pytest.mark.parametrize("group", ["imu", "pose"])
def test_telemetry_timeout_tiers_and_recovery(group: str) -> None:
    res = _run(((T_F, 2.8, "drop", {"group": group}),))
    assert [e[2] for e in _events(res, group)] == ["hold", "degraded", "safe", "ok"]
    ev = {e[2]: e[0] for e in _events(res, group)}
    assert ev["degraded"] == pytest.approx(T_F + 0.005, abs=1.5e-3)
    assert ev["safe"] == pytest.approx(T_F + 0.5, abs=1.5e-3)
    assert ev["ok"] == pytest.approx(2.8, abs=1.5e-3)
    fl = _flags(res)
    hold, deg, safe = (FaultFlag[f"{group.upper()}_{x}"] for x in ("HOLD", "DEGRADED", "SAFE"))
    assert (fl[K_F : K_F + 5] & hold).all() and (fl[K_F + 6 : 2499] & deg).all()
    assert (fl[2501:2799] & safe).all() and not (fl[2801:] & (hold | deg | safe)).any()
    p = res.log.p_W
    assert np.abs(p[K_F:, 1:] - p[K_F, 1:]).max() < 0.03  # no drift beyond 3 cm while blind
    assert np.abs(res.log.v_W[K_F:]).max() < 0.25
    assert _tip_x(res)[K_F:].max() < WALL_X + 0.005
    if group == "pose":  # safe action: descending hover allocation, then recovery
        assert res.statuses["safe_hover"] == 300
        assert res.log.v_W[2790, 2] < 0.0
    else:  # a contact task without IMU is aborted
        assert [e[2] for e in _events(res, "retreat")][:1] == ["imu_lost"]
    _finite_and_bounded(res)
    _rate_ok(res)


def test_ft_timeout_in_free_flight_tiers_no_retreat() -> None:
    res = run(
        RunSpec(
            task="constrained",
            duration_s=1.0,  # contact wanted from 3.8 s only
            faults=((0.05, 0.7, "drop", {"group": "ft"}),),
        )
    )
    assert [e[2] for e in _events(res, "ft")] == ["hold", "degraded", "safe", "ok"]
    assert not _events(res, "retreat")  # not in contact, the task does not want it yet


@pytest.mark.slow
def test_qp_failure_hold_then_hover_allocation_within_limits() -> None:
    res = _run(((T_F, 2.1, "solver_failure", {"status": "max_iter"}),))
    st = res.statuses
    assert st["hold_previous(max_iter)"] == 20 and st["hover_allocation(max_iter)"] == 80
    om = res.log.omega_cmd
    np.testing.assert_array_equal(om[K_F : K_F + 20], np.repeat(om[K_F - 1 : K_F], 20, axis=0))
    fl = _flags(res)
    assert (fl[K_F:2100] & FaultFlag.QP_FALLBACK).all()
    assert not (fl[2101:] & FaultFlag.QP_FALLBACK).any()
    assert [e[2] for e in _events(res, "qp_fallback")] == ["set", "cleared"]
    _finite_and_bounded(res)
    _rate_ok(res)
    assert _tip_x(res)[K_F:].max() < WALL_X + 0.005


def test_qp_over_budget_flagged_and_counted() -> None:
    res = _run(((1.0, 1.05, "solver_slow", {"solve_time_us": 5000.0}),), duration_s=1.2)
    sup = res.supervisor
    assert sup is not None and sup.counters["qp_over_budget"] >= 50
    assert (_flags(res)[1000:1050] & FaultFlag.QP_OVER_BUDGET).all()
    assert res.statuses.get("solved") == 1200  # the late solutions are used (documented)


@pytest.mark.parametrize("factor,saturates", [(1.6, False), (4.0, True)])
def test_overweight_plant_bounded_and_saturation_flagged(factor: float, saturates: bool) -> None:
    res = _run(((0.0, math.inf, "overweight", {"factor": factor}),), duration_s=1.5)
    _finite_and_bounded(res)
    _rate_ok(res)
    sat = res.log.saturated
    fl = _flags(res)
    if saturates:  # cannot hover at 4x: speeds pinned at the maximum, flagged
        assert sat.sum() > 500 and (fl[sat] & FaultFlag.MOTOR_SATURATED).all()
        assert res.log.omega_cmd.max() <= P.omega_max_rad_s
        assert _events(res, "motor_saturated")[0][2] == "set"
    else:  # 1.6x: enough margin; tracks within 5 cm; never at a speed limit (the spin-up from
        # the nominal hover may ride the thrust-rate limit, which is flagged as such)
        assert abs(res.log.p_W[-1, 2] - 1.0) < 0.05
        assert not (res.log.saturation & 1).any()
        assert np.array_equal(sat, res.log.saturation != 0)


@pytest.mark.parametrize(
    "kind,reason",
    [
        ("timestamp_back", "sample:timestamp_back"),
        ("timestamp_repeat", "sample:timestamp_repeat"),
        ("timestamp_jump", "sample:timestamp_jump"),
    ],
)
def test_bad_timestamps_rejected_and_counted(kind: str, reason: str) -> None:
    res = _run(((0.5, 0.503, kind, {}),), duration_s=0.8)
    sup = res.supervisor
    assert sup is not None and sup.rejected == {reason: 3}
    fl = _flags(res)
    assert (fl[500:503] & FaultFlag.SAMPLE_REJECTED).all()
    assert not (fl[503:] & FaultFlag.SAMPLE_REJECTED).any()
    _finite_and_bounded(res)


def test_schedule_from_tuples_and_validation() -> None:
    s = FaultSchedule.of(
        [(0.0, 1.0, "drop", {"group": "ft"}), Fault(0.0, 1.0, "overweight", {"factor": 2.0})]
    )
    assert len(s.faults) == 2 and s.plant_params(P).mass_kg == pytest.approx(2 * P.mass_kg)
    with pytest.raises(ValueError):
        Fault(0.0, 1.0, "drop", {"group": "gps"})
    with pytest.raises(ValueError):
        Fault(1.0, 1.0, "nan", {"field": "p_W"})


@pytest.mark.slow
def test_thesis_ft_noise_is_not_mistaken_for_a_lost_wall() -> None:
    """σ = 3.16 N FT noise on a 2.5 N push often dips below the contact-off threshold for a
    sample or two: the supervisor must not abort the push (it would retreat from the wall)."""
    res = run(RunSpec(task="constrained", level="jerk", noise="ft", seed=11))
    assert res.supervisor is not None
    assert not [e for e in res.supervisor.events if e[1] == "retreat"]
    assert res.metrics.rms_x < 0.02  # stays on the wall (x error = the 2 cm press-through)
