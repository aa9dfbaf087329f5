"""The shipped PX4 airframe is current and its CA_ROTORi_* reproduce the core's wrench map."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bridge.px4 import airframe as A
from bridge.px4 import zenoh_px4 as Z
from thex_sitl.model.params import load_vehicle
from thex_sitl.model.wrench import hover_omega2, wrench_map

SHIPPED = A.OUT_DIR


def _params_of(text: str) -> dict[str, float]:
    return {m[1]: float(m[2]) for m in re.finditer(r"^param set-default (\w+) (\S+)$", text, re.M)}


def test_shipped_files_are_current() -> None:
    for name, text in A.generated_files().items():
        assert (SHIPPED / name).read_text() == text, f"{name} is stale: python -m bridge.px4.airframe"


def test_airframe_effectiveness_equals_core_wrench_map() -> None:
    p = load_vehicle(A.VEHICLE_TOML)
    prm = _params_of((SHIPPED / A.AIRFRAME_NAME).read_text())
    assert (prm["CA_AIRFRAME"], prm["CA_ROTOR_COUNT"], prm["MAV_TYPE"]) == (0, 6, 13)
    rotors = [
        {k: prm[f"CA_ROTOR{i}_{k}"] for k in ("PX", "PY", "PZ", "AX", "AY", "AZ", "CT", "KM")}
        for i in range(6)
    ]
    E = A.px4_effectiveness(rotors)  # PX4's formula on the file PX4 reads (6-digit rounding)
    G = wrench_map(p) * p.omega_max_rad_s**2  # per unit u² (ω = u ω_max)
    T = np.diag([1.0, -1.0, -1.0])
    want = np.vstack([T @ G[3:], T @ G[:3]])  # PX4 rows: moment, then thrust, FRD
    assert E == pytest.approx(want, rel=2e-5, abs=2e-5 * np.abs(want).max())
    # hover: u_i = ω_i/ω_max gives thrust (0, 0, −m g) FRD and zero moment
    u2 = hover_omega2(p) / p.omega_max_rad_s**2
    wrench = E @ u2
    assert wrench[3:] == pytest.approx([0.0, 0.0, -p.mass_kg * 9.81], abs=1e-3)
    assert wrench[:3] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    # KM sign: spin +1 (reaction torque along +thrust, i.e. a CW propeller) → KM < 0 in PX4
    assert all((prm[f"CA_ROTOR{i}_KM"] < 0) == (p.spin[i] > 0) for i in range(6))
    assert prm["MPC_THR_HOVER"] == pytest.approx(np.sqrt(u2).mean(), abs=0.006)


@pytest.mark.parametrize(
    ("generation", "key_in", "key_out"),
    [("2025-07", "rt/fmu/in/", "rt/fmu/out/"), ("v1.17", "/fmu/in/", "/fmu/out/")],
)
def test_zenoh_config_files_match_the_bridge_keys(generation: str, key_in: str, key_out: str) -> None:
    """One CSV set per generation of PX4's Zenoh module; every line names uORB instance 0 (a
    v1.17 subscriber line without it publishes on a new instance nothing reads)."""
    d = SHIPPED / f"zenoh-{generation}"
    sub = (d / "sub.csv").read_text().split()
    pub = (d / "pub.csv").read_text().split()
    assert sub == [
        f"{key_in}{t};{t};0"
        for t in (
            "offboard_control_mode",
            "actuator_motors",
            "vehicle_thrust_setpoint",
            "vehicle_command",
            "vehicle_attitude_setpoint",
            "vehicle_rates_setpoint",
        )
    ]
    assert sorted(pub) == sorted(f"{key_out}{t};{t};0" for t in Z.PUB_TOPICS)
    assert (d / "net.txt").read_text().strip() == "client;udp/127.0.0.1:7447"
    # the keys PX4 makes of them are what the controller's telemetry selector receives
    from bridge.px4 import zenoh_keys as K

    for t in Z.PUB_TOPICS:
        key = key_out + t if generation == "2025-07" else K.rmw_key(0, key_out + t, t, "RIHS01_" + "ab" * 32)
        assert K.topic_of_key(key) == t


def test_offboard_loss_failsafe_is_hold_on_both_generations() -> None:
    """COM_OBL_RC_ACT 5 = Hold: Position (0) needs sticks, which a lab at a wall does not fly
    (2025-07 descended blind; v1.17+ turns it into NAV_RCL_ACT, default Return)."""
    prm = _params_of((SHIPPED / A.AIRFRAME_NAME).read_text())
    assert prm["COM_OBL_RC_ACT"] == 5 and prm["NAV_RCL_ACT"] == 1
