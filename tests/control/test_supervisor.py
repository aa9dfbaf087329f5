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
from thex_sitl.sim.sides import ControllerSide, SimSide
from thex_sitl.sim.spec import RunSpec
from thex_sitl.types import Measurement

SPEC = RunSpec(task="constrained", level="jerk", duration_s=1.0)
FIELDS = ("p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s", "ft_S")
GROUP = {
    "p_W": "pose",
    "v_W": "pose",
    "q_WB": "pose",
    "gyro_B": "imu",
    "accel_B": "imu",
    "omega_rad_s": "esc",
    "ft_S": "ft",
}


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


_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(-5.0, 5.0),
    st.sampled_from([0.0, 1e300, -1e300]),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from((*FIELDS, "t_s", "drop", "solver", "none")),
            st.integers(0, 5),
            _value,
            st.sampled_from(["pose", "imu", "ft", "esc"]),
        ),
        min_size=60,
        max_size=60,
    ),
    st.sampled_from(["jerk", "acc"]),
)
@pytest.mark.slow
def test_property_no_nan_within_limits_and_rate_limits(
    events: list[tuple[str, int, float, str]], level: str
) -> None:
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


# -- the compiled kernels against straightforward numpy references ------------------------------


def _sup() -> SafetySupervisor:
    _, ctl, _ = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    return sup


def _reference_reasons(
    sup: SafetySupervisor,
    p: np.ndarray,
    v: np.ndarray,
    q: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    om: np.ndarray,
    ft: np.ndarray,
) -> tuple[str, str, str, str]:
    cfg, par = sup.cfg, sup.controller.model.params
    with np.errstate(over="ignore", invalid="ignore"):

        def norm2(x: np.ndarray) -> float:
            return float(np.sum(x * x))

        pose = (
            "nonfinite"
            if not all(math.isfinite(norm2(x)) for x in (p, v, q))
            else "p_out_of_range"
            if norm2(p) >= cfg.p_max_m**2
            else "v_out_of_range"
            if norm2(v) >= cfg.v_max_m_s**2
            else "q_norm"
            if abs(math.sqrt(norm2(q)) - 1.0) > cfg.quat_tol
            else ""
        )
        imu = (
            "nonfinite"
            if not (math.isfinite(norm2(gyro)) and math.isfinite(norm2(accel)))
            else "gyro_out_of_range"
            if norm2(gyro) >= cfg.gyro_max_rad_s**2
            else "accel_out_of_range"
            if norm2(accel) >= cfg.accel_max_m_s2**2
            else ""
        )
        esc = (
            "nonfinite"
            if not np.all(np.isfinite(om))
            else "out_of_range"
            if om.min() < 0 or om.max() > cfg.esc_factor * par.omega_max_rad_s
            else ""
        )
        rng = np.array([par.ft_force_range_N] * 3 + [par.ft_torque_range_N_m] * 3)
        ftr = ""
        for x, r in zip(ft, rng, strict=True):
            if not math.isfinite(x):
                ftr = "nonfinite"
                break
            if abs(x) > r * (1 + 1e-9):
                ftr = "out_of_range"
                break
            if abs(x) >= r * (1 - cfg.ft_saturation_rel):
                ftr = "saturated"
    return pose, imu, esc, ftr


@pytest.mark.slow
def test_validation_kernel_matches_a_numpy_reference() -> None:
    from thex_sitl.control import supervisor as S

    sup = _sup()
    par = sup.controller.model.params
    rng = np.random.default_rng(3)
    specials = [math.nan, math.inf, -math.inf, 1e300, 1e200, -1e155]
    scale = {
        "p": 1.2e3,
        "v": 60.0,
        "q": 1.0,
        "g": 40.0,
        "a": 180.0,
        "om": 1.3 * par.omega_max_rad_s,
        "ft": 1.1 * par.ft_force_range_N,
    }
    n_bad = 0
    for _ in range(3000):
        x = {
            k: rng.uniform(-1, 1, n) * s / math.sqrt(n)
            for (k, s), n in zip(scale.items(), (3, 3, 4, 3, 3, 6, 6), strict=True)
        }
        x["q"] = x["q"] / np.linalg.norm(x["q"]) * (1 + rng.choice([0, 1e-13, 5e-4, 2e-3]))
        x["om"] = np.abs(x["om"]) * rng.choice([1.0, -1.0], 6, p=[0.97, 0.03])
        x["ft"][3:] *= par.ft_torque_range_N_m / par.ft_force_range_N
        if rng.random() < 0.3:
            k = str(rng.choice(list(x)))
            x[k][rng.integers(len(x[k]))] = rng.choice(specials)
        if rng.random() < 0.1:  # at the FT range: saturated
            i = int(rng.integers(6))
            x["ft"][i] = par.ft_force_range_N if i < 3 else par.ft_torque_range_N_m
        code = S._check_groups(
            x["p"], x["v"], x["q"], x["g"], x["a"], x["om"], x["ft"], sup._buf, 1 | 2 | 4 | 8
        )
        got = (
            S._POSE_REASONS[code & 0xF],
            S._IMU_REASONS[code >> 4 & 0xF],
            S._ESC_REASONS[code >> 8 & 0xF],
            S._FT_REASONS[code >> 12 & 0xF],
        )
        want = _reference_reasons(sup, x["p"], x["v"], x["q"], x["g"], x["a"], x["om"], x["ft"])
        assert got == want, (x, got, want)
        n_bad += any(got)
    assert 500 < n_bad < 2900  # both outcomes well covered


def test_tip_depth_kernels_match_numpy() -> None:
    from scipy.spatial.transform import Rotation

    from thex_sitl.control import supervisor as S
    from thex_sitl.model.so3 import quat_to_rot

    sup = _sup()
    wall = sup.controller.model.wall
    assert wall is not None
    sup._set_wall(wall)
    p_ee = np.asarray(sup.controller.model.params.p_ee_B_m, dtype=float)
    rng = np.random.default_rng(4)
    for _ in range(200):
        p = rng.uniform(-2, 2, 3)
        q = Rotation.random(random_state=rng).as_quat()[[3, 0, 1, 2]]
        R = np.ascontiguousarray(quat_to_rot(q))
        want = float((p + R @ p_ee - wall.point_W) @ wall.normal_W)
        assert S._ref_tip_depth(p, R, sup._buf) == pytest.approx(want, rel=1e-12, abs=1e-14)
        assert S._tip_depth_q(p, q, 1.0, sup._buf) == pytest.approx(want, rel=1e-12, abs=1e-14)
        assert S._tip_depth_q(p, 1.0004 * q, 1.0004, sup._buf) == pytest.approx(want, rel=1e-12, abs=1e-14)


@pytest.mark.parametrize("level", ["jerk", "acc"])
def test_output_guard_kernel_matches_numpy(level: str) -> None:
    from thex_sitl.control import supervisor as S

    sup = _sup()
    sup._buf[S._B_JERK] = 1.0 if level == "jerk" else 0.0
    par = sup.controller.model.params
    lo, hi = par.omega_min_rad_s, par.omega_max_rad_s
    r_lo, r_hi = par.omega2_rate_min * sup.dt_s, par.omega2_rate_max * sup.dt_s
    rng = np.random.default_rng(5)
    for _ in range(2000):
        prev = rng.uniform(lo, hi, 6)
        om = prev + rng.normal(0.0, rng.choice([1.0, 30.0, 300.0]), 6)
        if rng.random() < 0.1:
            om[rng.integers(6)] = rng.choice([math.nan, math.inf, 1e308])
        sup._omega_sent[:] = prev
        r = S._guard_kernel(om, sup._buf)
        # reference: the numpy formulation of the module docstring, 6.
        with np.errstate(over="ignore", invalid="ignore"):
            bad = not math.isfinite(float(om.sum()))
        x = prev.copy() if bad else om.copy()
        x = np.clip(x, lo, hi)
        if level == "jerk":
            d = x * x - prev * prev
            if d.min() < r_lo - sup.cfg.rate_tol or d.max() > r_hi + sup.cfg.rate_tol:
                x = np.sqrt(np.clip(prev * prev + np.clip(d, r_lo, r_hi), lo**2, hi**2))
        changed = bad or not np.array_equal(x, om)
        assert bool(r & 1) == bad and bool(r & 2) == changed
        np.testing.assert_array_equal(sup._omega_sent, x)
        assert bool(r & 4) == (x.max() >= hi * (1 - 1e-4) or x.min() <= lo * (1 + 1e-4))


def test_non_float64_and_read_only_inputs_are_converted_not_rejected() -> None:
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    for k in range(6):
        m = meas
        if k == 2:  # lists and int arrays: converted
            m = replace(meas, p_W=meas.p_W.tolist(), omega_rad_s=np.round(meas.omega_rad_s).astype(int))
        elif k == 3:  # read-only and strided float64 arrays: used as they are
            q = meas.q_WB.copy()
            q.flags.writeable = False
            m = replace(meas, q_WB=q, gyro_B=np.repeat(meas.gyro_B, 2)[::2])
        elif k == 4:  # wrong shapes: malformed
            m = replace(meas, v_W=np.zeros((3, 1)), ft_S=np.zeros(5))
        cmd = ctl.step(k, m, sim.truth())  # the log takes the truth, not m
        assert np.all(np.isfinite(cmd.omega_rad_s))
        meas = sim.step(cmd.omega_rad_s)
    assert sup.rejected == {"pose:malformed": 1, "ft:malformed": 1}
    assert all(_all_finite_and_sane(m) for m in seen)
    assert isinstance(seen[2].p_W, np.ndarray) and seen[2].omega_rad_s.dtype == np.float64
    assert seen[3].q_WB is not None and seen[3].q_WB.flags.writeable is False
    assert sup.tiers == {"pose": "ok", "imu": "ok", "ft": "ok", "esc": "ok"}


def test_held_values_are_copies_when_the_producer_reuses_its_arrays() -> None:
    """A sensor that writes each sample into the same arrays must not change what the
    supervisor holds from the last good sample."""
    sim, ctl, seen = _loop()
    sup = ctl.ctrl
    assert isinstance(sup, SafetySupervisor)
    meas = sim.meas
    p, ft = np.array(meas.p_W), np.array(meas.ft_S)
    good_p, good_ft = p.copy(), ft.copy()
    for k in range(4):
        m = replace(meas, p_W=p, ft_S=ft)
        missing = frozenset()
        if k == 3:  # the next sample is garbage, written in place, and flagged missing
            p[:] = math.nan
            ft[:] = math.nan
            missing = frozenset(["pose", "ft"])
        cmd = ctl.step(k, m, sim.truth(), missing=missing)
        if k < 2:
            p[:] = meas.p_W  # reuse, with good values
            ft[:] = meas.ft_S
            good_p, good_ft = p.copy(), ft.copy()
        meas = sim.step(cmd.omega_rad_s)
    assert sup.tiers["pose"] == "hold" and sup.tiers["ft"] == "hold"
    assert np.all(np.isfinite(seen[3].p_W)) and np.all(np.isfinite(seen[3].ft_S))
    np.testing.assert_array_equal(seen[3].ft_S, good_ft)
    assert np.abs(seen[3].p_W - good_p).max() < 1e-2  # predicted from the held pose
