"""SafetySupervisor unit checks: every bad field is rejected before the QP (spy on the wrapped
controller), quaternion renormalisation, timestamp checks, and a property test over random
measurements, faults and forced solver failures: no NaN, speeds within limits, rate limits."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from thex_sitl.control.supervisor import FaultFlag, SafetySupervisor, SupervisorConfig
from thex_sitl.sim.faults import FaultySolver
from thex_sitl.sim.runner import ControllerSide, RunSpec, SimSide
from thex_sitl.types import Measurement

SPEC = RunSpec(task="constrained", level="jerk", duration_s=1.0)
FIELDS = ("p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s", "ft_S")
GROUP = {"p_W": "pose", "v_W": "pose", "q_WB": "pose", "gyro_B": "imu", "accel_B": "imu",
         "omega_rad_s": "esc", "ft_S": "ft"}


def _loop(level: str = "jerk") -> tuple[SimSide, ControllerSide, list[Measurement]]:
    spec = replace(SPEC, level=level)
    sim, ctl = SimSide(spec), ControllerSide(spec)
    ctl.reset(sim.meas)
    seen: list[Measurement] = []
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    inner = sup.controller
    real = inner.step

    def spy(meas: Measurement, ref: Any) -> Any:
        seen.append(meas)
        return real(meas, ref)

    inner.step = spy  # type: ignore[method-assign]
    return sim, ctl, seen


def _all_finite_and_sane(m: Measurement) -> bool:
    arrs = [m.p_W, m.v_W, m.q_WB, m.gyro_B, m.accel_B, m.omega_rad_s]
    if m.ft_S is not None:
        arrs.append(m.ft_S)
    ok = all(np.all(np.isfinite(a)) for a in arrs)
    return ok and abs(float(np.linalg.norm(m.q_WB)) - 1.0) < 1e-9 and float(np.abs(m.p_W).max()) < 1e3


BAD = [("nan", math.nan), ("inf", math.inf), ("-inf", -math.inf), ("huge", 1e6)]


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("name,value", BAD)
def test_bad_value_in_any_field_never_reaches_the_qp(field: str, name: str, value: float) -> None:
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    for k in range(12):
        if 3 <= k < 6:
            x = np.array(getattr(meas, field), dtype=float)
            x[0] = value
            meas = replace(meas, **{field: x})
        cmd = ctl.step(k, meas, sim.truth())
        assert np.all(np.isfinite(cmd.omega_rad_s))
        meas = sim.step(cmd.omega_rad_s)
    assert len(seen) == 12 and all(_all_finite_and_sane(m) for m in seen)
    g = GROUP[field]
    assert sum(v for k, v in sup.rejected.items() if k.startswith(g + ":")) == 3
    assert sum(sup.rejected.values()) == 3  # only that group
    assert any(e == (pytest.approx(0.003), g, "hold") for e in sup.events)


def test_small_quaternion_error_renormalised_large_rejected() -> None:
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    for k, scale in enumerate([1.0, 1.0005, 1.0, 1.01, 1.0]):
        m = replace(meas, q_WB=meas.q_WB * scale)
        cmd = ctl.step(k, m, None)
        meas = sim.step(cmd.omega_rad_s)
    assert sup.counters["quat_renormalised"] == 1 and sup.rejected == {"pose:q_norm": 1}
    assert all(abs(np.linalg.norm(m.q_WB) - 1.0) < 1e-12 for m in seen)


def test_forward_jump_resyncs_only_after_consistent_samples() -> None:
    sim, ctl, _ = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    for k in range(40):  # the source clock jumps by +5 s for good at k = 5
        m = replace(meas, t_s=meas.t_s + (5.0 if k >= 5 else 0.0))
        cmd = ctl.step(k, m, None)
        meas = sim.step(cmd.omega_rad_s)
    n = SupervisorConfig().resync_samples
    assert sup.rejected == {"sample:timestamp_jump": n - 1}
    assert [e[2] for e in sup.events if e[1] == "timestamp"] == ["resync"]
    assert not sup.fault_flags & FaultFlag.SAMPLE_REJECTED


def test_reset_refuses_invalid_measurement() -> None:
    sim, ctl, _ = _loop()
    with pytest.raises(ValueError):
        ctl.ctrl.reset(replace(sim.meas, p_W=np.array([math.nan, 0.0, 0.0])))


def test_config_rejects_fast_retreat() -> None:
    with pytest.raises(ValueError):
        SupervisorConfig(retreat_speed_m_s=0.5)


_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.floats(-5.0, 5.0), st.sampled_from([0.0, 1e300, -1e300]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from((*FIELDS, "t_s", "drop", "solver", "none")),
                          st.integers(0, 5), _value, st.sampled_from(["pose", "imu", "ft", "esc"])),
                min_size=60, max_size=60),
       st.sampled_from(["jerk", "acc"]))
def test_property_no_nan_within_limits_and_rate_limits(events: list[tuple[str, int, float, str]],
                                                         level: str) -> None:
    sim, ctl, _ = _loop(level)
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    inner = sup.controller
    solver = FaultySolver(inner.solver)
    inner.solver = solver
    p = sim.params
    w2_prev = sup.controller.mem.omega_cmd**2
    meas = sim.meas
    for k, (what, idx, value, group) in enumerate(events):
        m, missing = meas, frozenset()
        solver.fail_status = "infeasible" if what == "solver" else None
        if what in FIELDS:
            x = np.array(getattr(meas, what) if getattr(meas, what) is not None else np.zeros(6))
            x[idx % len(x)] = value
            m = replace(meas, **{what: x})
        elif what == "t_s":
            m = replace(meas, t_s=value)
        elif what == "drop":
            missing = frozenset([group])
        cmd = ctl.step(k, m, None, missing=missing)
        om = cmd.omega_rad_s
        assert np.all(np.isfinite(om))
        assert om.min() >= p.omega_min_rad_s - 1e-9 and om.max() <= p.omega_max_rad_s + 1e-9
        w2 = om * om
        if level == "jerk":
            d = w2 - w2_prev
            assert d.min() >= p.omega2_rate_min * sup.dt_s - 1.0
            assert d.max() <= p.omega2_rate_max * sup.dt_s + 1.0
        w2_prev = w2
        meas = sim.step(om)


@pytest.mark.parametrize("idx", range(6))
def test_nan_in_any_esc_entry_rejected(idx: int) -> None:
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    for k in range(4):
        m = meas
        if k == 2:
            x = np.array(meas.omega_rad_s, dtype=float)
            x[idx] = math.nan
            m = replace(meas, omega_rad_s=x)
        cmd = ctl.step(k, m, None)
        meas = sim.step(cmd.omega_rad_s)
    assert sup.rejected == {"esc:nonfinite": 1}
    assert all(np.all(np.isfinite(m.omega_rad_s)) for m in seen)


def test_invalid_wdot_is_dropped_not_passed_on() -> None:
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = replace(sim.meas, wdot_B=np.zeros(3))
    for k in range(4):
        m = replace(meas, wdot_B=np.array([0.0, math.nan, 0.0]) if k == 2 else np.zeros(3))
        cmd = ctl.step(k, m, None)
        meas = sim.step(cmd.omega_rad_s)
    assert sup.rejected == {"imu:wdot_invalid": 1}
    assert seen[2].wdot_B is None and seen[1].wdot_B is not None and seen[3].wdot_B is not None
    assert sup.fault_flags == FaultFlag.NONE
