"""Issue 16's experiment machinery: campaign setups and report columns, the contact diagnostics,
initial offsets, the contact_entry option. Fast: one short closed-loop run at most per test."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, make_controller
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import quat_to_rot, rpy_to_rot
from thex_sitl.sim.campaign import CampaignError, load_campaign, parse_campaign
from thex_sitl.sim.metrics import TRANSIENT_S, ContactSeries, contact_diagnostics
from thex_sitl.sim.report_tables import columns_table, combine_column
from thex_sitl.sim.runner import run
from thex_sitl.sim.sides import SimSide
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import load_task

REPO = Path(__file__).resolve().parents[2]
CAMPAIGNS = REPO / "sitl_models" / "campaigns"

BASE = """
[campaign]
seed = 5
runs = 3
model_error_max = 0.07
{campaign}

{tables}

[[grid]]
levels = ["acc", "jerk"]
tasks = ["constrained"]
model_error = ["none", "M"]
{grid}
"""


def _parse(campaign: str = "", tables: str = "", grid: str = "", source: str | None = None) -> Any:
    doc = tomllib.loads(BASE.format(campaign=campaign, tables=tables, grid=grid))
    return parse_campaign(doc, source=source or str(CAMPAIGNS / "x.toml"))


# --------------------------------------------------------------------------- setups


def test_setups_override_the_run_and_keep_default_rows_and_seeds() -> None:
    plain = _parse()
    c = _parse(
        tables="""
[setup.fast]
control_rate_hz = 500
motors = "first_order"
model_error_max = 0.21
initial_offset_m = [0.01, 0, -0.02]
initial_offset_rpy_deg = [1, 2, 3]
vehicle = "vehicles/fiber_thex_fast_rotors.toml"
""",
        grid='setups = ["default", "fast"]',
    )
    # the default setup's rows, run ids and seeds are those of a file without setups
    plain_items = {it.run_id: it.spec.seed for it in plain.items()}
    items = {it.run_id: it for it in c.items()}
    for rid, seed in plain_items.items():
        assert items[rid].spec.seed == seed
        assert len(rid.split("/")) == 6
    fast = [it for it in c.items() if it.row.setup == "fast"]
    assert len(fast) == len(plain_items)
    for it in fast:
        assert it.run_id.split("/")[5] == "fast"
        twin = items[it.run_id.replace("/fast/", "/")]
        assert it.spec.seed == twin.spec.seed  # common random numbers across setups
        s = it.spec
        assert (s.control_rate_hz, s.motors, s.model_error_max) == (500.0, "first_order", 0.21)
        assert s.initial_offset_m == (0.01, 0.0, -0.02)
        assert s.initial_offset_rpy_deg == (1.0, 2.0, 3.0)
        assert s.vehicle is not None and Path(s.vehicle).is_file()
    assert all(
        it.spec.control_rate_hz is None and it.spec.vehicle is None
        for it in c.items()
        if it.row.setup == "default"
    )


@pytest.mark.parametrize(
    "table, msg",
    [
        ("[setup.a]\nrate = 3", "unknown key(s) 'rate'"),
        ("[setup.a]\ncontrol_rate_hz = 0", "control_rate_hz: expected Hz > 0"),
        ("[setup.a]\nmotors = 'fast'", "unknown value 'fast'"),
        ("[setup.a]\nmodel_error_max = 1.5", "model_error_max: expected 0 <= value < 1"),
        ("[setup.a]\ninitial_offset_m = [0, 1]", "initial_offset_m: expected three finite numbers"),
        ("[setup.a]\ninitial_offset_rpy_deg = [0, 'x', 1]", "expected three finite numbers"),
        ("[setup.a]\nvehicle = 'nope.toml'", "vehicle: no such file"),
        ("[setup.default]\nmotors = 'ideal'", "'default' is the campaign's own setup"),
        ("[setup.a.b]\nmotors = 'ideal'", "a name may not contain '.'"),
        ("[gains.a.b]\nacc_kR = 1.0", "a name may not contain '.'"),
    ],
)
def test_bad_setups_are_refused_naming_the_table_and_key(table: str, msg: str) -> None:
    with pytest.raises(CampaignError, match=r"x\.toml") as ei:
        _parse(tables=table, grid='setups = ["default"]')
    assert msg in str(ei.value)


def test_a_grid_naming_an_unknown_setup_is_refused() -> None:
    with pytest.raises(CampaignError, match=r"setups: unknown value 'nope'"):
        _parse(grid='setups = ["nope"]')


def test_report_columns_are_checked_against_the_metrics() -> None:
    c = _parse(tables='[report]\ncolumns = ["rms_wrench", "impact_speed_m_s"]')
    assert c.columns == ("rms_wrench", "impact_speed_m_s")
    with pytest.raises(CampaignError, match=r"columns: unknown value 'rms_w'"):
        _parse(tables='[report]\ncolumns = ["rms_w"]')


def test_columns_table_combines_each_column_by_its_kind() -> None:
    c = _parse(tables='[report]\ncolumns = ["rms_z", "peak_normal_force_N", "impact_speed_m_s"]')
    records = {}
    for it in c.items():
        k = it.index + 1.0
        records[it.run_id] = {
            "run_id": it.run_id,
            "status": "ok",
            "metrics": {"rms_z": k, "peak_normal_force_N": k, "impact_speed_m_s": k},
        }
    text = columns_table(c, records)
    rms = np.sqrt((1 + 4 + 9) / 3)
    line = f"| acc | Constrained | – | M | default | default | 3 | {rms:.3e} | 3.000e+00 | 2.000e+00 |"
    assert line in text
    assert combine_column("max_domega_rad_s", [1.0, 5.0]) == 5.0
    assert _parse().columns == () and columns_table(_parse(), records) == ""


def test_shipped_experiment_campaigns_parse_and_stay_small() -> None:
    for f in sorted(CAMPAIGNS.glob("why_*.toml")):
        c = load_campaign(f)
        sim_s = sum(it.sim_duration_s for it in c.items())
        assert c.columns, f.name
        assert sim_s < 2000, f"{f.name}: {sim_s} s simulated"  # a few minutes on 2 workers


# --------------------------------------------------------------------------- diagnostics


def test_contact_diagnostics_split_the_wrench_error_on_synthetic_series() -> None:
    dt = 1e-3
    t = np.arange(0, 3.0, dt)
    wants = t >= 0.5
    touch = t >= 1.0
    err = np.where(touch & (t < 1.0 + TRANSIENT_S), 2.0, np.where(wants, 0.5, 0.0))
    f_ref = np.where(t >= 2.0, 2.5, 0.0)
    f_true = np.where(touch, f_ref + 0.1, 0.0)
    v_n = np.where(t < 1.0, 0.07, 0.0)
    ctrl = ((t >= 0.9) & (t < 0.95)) | (touch & ~((t >= 2.5) & (t < 2.52)))
    d = contact_diagnostics(t, err, wants, touch, ContactSeries(f_ref, f_true, v_n, ctrl, 1.0))
    assert d["rms_wrench_transient"] == pytest.approx(2.0)
    assert d["rms_wrench_rest"] == pytest.approx(0.5)
    assert d["rms_wrench_loaded"] == pytest.approx(0.5)
    assert d["force_bias_loaded_N"] == pytest.approx(0.1)
    assert d["force_bias_steady_N"] == pytest.approx(0.1)  # the step itself left out
    assert d["impact_speed_m_s"] == pytest.approx(0.0)  # first contact sample: v already 0
    assert d["early_contact_mode_steps"] == 50
    assert d["dropped_contact_mode_steps"] == 20
    assert d["peak_normal_force_N"] == pytest.approx(2.6)
    none = contact_diagnostics(
        t, err, np.zeros_like(wants), touch, ContactSeries(f_ref, f_true, v_n, ctrl, 1.0)
    )
    assert none == {}


# --------------------------------------------------------------------------- offsets, option


def test_initial_offsets_displace_the_vehicle_not_the_reference() -> None:
    task = load_task("unconstrained")
    sim = SimSide(
        RunSpec(
            task="unconstrained", initial_offset_m=(0.01, -0.02, 0.03), initial_offset_rpy_deg=(1.0, 2.0, 3.0)
        )
    )
    st = sim.plant.state
    np.testing.assert_allclose(st.p_W, task.initial_position_W + np.array([0.01, -0.02, 0.03]), atol=1e-12)
    R0 = quat_to_rot(task.initial_q_WB)
    np.testing.assert_allclose(quat_to_rot(st.q_WB), R0 @ rpy_to_rot(np.radians([1.0, 2.0, 3.0])), atol=1e-12)
    np.testing.assert_allclose(st.v_W, 0.0)
    with pytest.raises(ValueError, match="initial_offset_m must be three finite numbers"):
        RunSpec(initial_offset_m=(0.0, float("nan"), 0.0))


def test_an_equal_offset_on_every_axis_gives_equal_rms_on_every_axis() -> None:
    """Thesis-signature check (difference 5): decoupled axes with equal gains decay an equal
    initial offset equally, so RMS_x = RMS_y = RMS_z (hover start: the reference rests 1 s)."""
    m = run(
        RunSpec(task="unconstrained", level="acc", duration_s=0.8, initial_offset_m=(0.01, 0.01, 0.01))
    ).metrics
    xyz = np.array([m.rms_x, m.rms_y, m.rms_z])
    assert np.ptp(xyz) < 0.02 * xyz.max()
    # (s + 10)², 0.8 s: RMS = δ √(∫ e² / T) with ∫ e² = δ² 5/(4·10) (1 − tiny tail)
    assert xyz.max() == pytest.approx(0.01 * np.sqrt(5 / 40 / 0.8), rel=0.03)


def test_contact_entry_window_follows_the_reference_not_the_force() -> None:
    from thex_sitl.control import kernels

    params, task = default_vehicle(), load_task("constrained")
    with pytest.raises(ValueError, match="contact_entry must be one of detect, window"):
        ControllerConfig(contact_entry="early")
    q = np.array([1.0, 0, 0, 0])
    ft_big, ft_zero = np.array([5.0, 0, 0, 0, 0, 0]), np.zeros(6)
    R, w = np.empty((3, 3)), np.empty(6)
    for entry, expect in (("detect", (False, True, False)), ("window", (True, True, False))):
        ctrl = make_controller(
            ControllerModel.nominal(params, task.wall, task.contact), ControllerConfig(contact_entry=entry)
        )
        got = (
            kernels.measure_contact(q, ft_zero, True, True, False, ctrl._K, R, w),
            kernels.measure_contact(q, ft_big, True, True, False, ctrl._K, R, w),
            kernels.measure_contact(q, ft_big, True, False, True, ctrl._K, R, w),
        )
        assert got == expect, entry
