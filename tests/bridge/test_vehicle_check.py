"""The controller says up front when the autopilot flies another vehicle than the run's
vehicle.toml (PX4: its CA_ROTOR* control-allocation parameters, read with PARAM_REQUEST_READ):
a warning in one line, or with ``--vehicle-check refuse`` no flight. Against a MAVLink
autopilot on loopback that answers from a PX4 airframe (real frames, PX4's byte-wise integers)
and against the stand-in PX4's parameters."""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import pytest
from bridge_helpers import ROOT
from px4_standin import airframe_params

from bridge.controller.node import ControllerError, ControllerNode, ControllerOptions
from bridge.mavlink.link import Endpoint, free_port
from bridge.plant.px4_conventions import encode_param
from bridge.px4.airframe import render_airframe, rotor_params
from bridge.px4.autopilot import geometry_differences, geometry_params
from thex_sitl.model.params import load_vehicle
from thex_sitl.sim.spec import RunSpec

VEHICLE = ROOT / "sitl_models" / "fiber_thex" / "vehicle.toml"


def other_vehicle() -> Any:
    p = load_vehicle(VEHICLE)
    return dataclasses.replace(p, arm_length_m=p.arm_length_m * 1.2, tilt_rad=p.tilt_rad * 0.5)


def test_the_shipped_airframe_is_the_shipped_vehicle_and_another_is_named() -> None:
    p = load_vehicle(VEHICLE)
    shipped = airframe_params((ROOT / "sitl_models" / "px4" / "10090_none_thex").read_text())
    values = {k: v for k, (v, _) in shipped.items()}
    assert set(geometry_params()) <= set(values)
    assert geometry_differences(values, p) == []
    other = {k: v for k, (v, _) in airframe_params(render_airframe(other_vehicle(), "x")).items()}
    diffs = geometry_differences(other, p)
    # every rotor's position and (for a changed tilt) thrust axis differ; KM does not
    assert any(d.startswith("CA_ROTOR0_PX ") for d in diffs)
    assert any(d.startswith("CA_ROTOR3_AZ ") or d.startswith("CA_ROTOR3_AX ") for d in diffs)
    assert not any("_KM" in d for d in diffs)
    # a rotor's axis is compared as a direction (PX4 normalises it)
    scaled = dict(values)
    for i in range(6):
        for k in ("AX", "AY", "AZ"):
            scaled[f"CA_ROTOR{i}_{k}"] *= 2.0
    assert geometry_differences(scaled, p) == []
    # and the count
    assert geometry_differences({**values, "CA_ROTOR_COUNT": 4}, p) == ["CA_ROTOR_COUNT 4 (ours 6)"]
    assert rotor_params(p)[0]["PX"] == pytest.approx(values["CA_ROTOR0_PX"], abs=1e-6)


class FakePx4:
    """A MAVLink autopilot on loopback (HEARTBEAT as PX4, PARAM_REQUEST_READ answered from
    ``params``); ``asked`` counts the requests."""

    def __init__(
        self, port: int, ctl_port: int, params: dict[str, tuple[float, int]], autopilot: int = 12
    ) -> None:
        self.ep = Endpoint(f"udp:127.0.0.1:{port}:{ctl_port}", 1, 1)
        self.autopilot = autopilot
        self.params = params
        self.asked = 0
        self.stop = False
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        d = self.ep.d
        t_hb = 0.0
        names = list(self.params)
        while not self.stop:
            now = time.monotonic()
            if now >= t_hb:
                self.ep.send(d.MAVLink_heartbeat_message(13, self.autopilot, 1 | 16, 50593792, 3, 3))
                t_hb = now + 0.2
            for m in self.ep.poll(0.02):
                if m.get_type() != "PARAM_REQUEST_READ":
                    continue
                self.asked += 1
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                pid = pid.rstrip("\x00")
                if pid in self.params:
                    v, t = self.params[pid]
                    self.ep.send(
                        d.MAVLink_param_value_message(
                            pid.encode(), encode_param(v, t), t, len(names), names.index(pid)
                        )
                    )

    def close(self) -> None:
        self.stop = True
        self.thread.join(2.0)
        self.ep.close()


def _check(
    params: dict[str, tuple[float, int]], mode: str, capsys: Any, autopilot: int = 12
) -> tuple[Any, str]:
    ctl_port, ap_port = free_port(), free_port()
    px4 = FakePx4(ap_port, ctl_port, params, autopilot)
    node = ControllerNode(
        RunSpec(task="unconstrained", vehicle=str(VEHICLE)),
        ControllerOptions(
            url=f"udp:127.0.0.1:{ctl_port}",
            shadow=True,
            quiet=False,
            vehicle_check=mode,
            heartbeat_timeout_s=5.0,
        ),
    )
    try:
        node.plant.wait_heartbeat()
        try:
            node.plant.check_vehicle()
            err = None
        except ControllerError as exc:
            err = exc
        return (err if err is not None else node.plant.vehicle_check), capsys.readouterr().out
    finally:
        node.plant.close()
        px4.close()


@pytest.mark.mavlink
def test_a_px4_flying_another_vehicle_is_named_in_one_line(capsys: Any) -> None:
    other = airframe_params(render_airframe(other_vehicle(), "x"))
    same, out = _check(other, "warn", capsys)
    assert same[0] is False
    lines = [x for x in out.splitlines() if "warning" in x]
    assert len(lines) == 1
    assert "the autopilot's vehicle is not" in lines[0] and "CA_ROTOR0_PX" in lines[0]
    assert "vehicle.toml" in lines[0] and "--vehicle-check refuse" in lines[0]
    # refuse: the run ends there, with the same reason
    err, _ = _check(other, "refuse", capsys)
    assert isinstance(err, ControllerError) and "is not" in str(err) and "CA_ROTOR0_PX" in str(err)


@pytest.mark.slow
@pytest.mark.mavlink
def test_the_same_vehicle_passes_and_an_autopilot_without_the_parameters_is_said(capsys: Any) -> None:
    shipped = airframe_params((ROOT / "sitl_models" / "px4" / "10090_none_thex").read_text())
    same, out = _check(shipped, "refuse", capsys)
    assert same == (True, same[1]) and "control allocation is" in same[1]
    assert "warning" not in out
    # our MAVLink plant's parameter set: a rotor count, no geometry: not checked, not refused
    same, out = _check({"CA_ROTOR_COUNT": (6, 6)}, "refuse", capsys)
    assert same[0] is None and "no CA_ROTORn_PX..KM" in same[1]
    same, _ = _check({}, "refuse", capsys)
    assert same[0] is None and "did not answer CA_ROTOR_COUNT" in same[1]


@pytest.mark.mavlink
def test_off_asks_nothing(capsys: Any) -> None:
    ctl_port, ap_port = free_port(), free_port()
    px4 = FakePx4(ap_port, ctl_port, {})
    node = ControllerNode(
        RunSpec(task="unconstrained"),
        ControllerOptions(url=f"udp:127.0.0.1:{ctl_port}", shadow=True, quiet=True, vehicle_check="off"),
    )
    try:
        node.plant.wait_heartbeat()
        node.plant.check_vehicle()
        time.sleep(0.2)
        assert px4.asked == 0 and node.plant.vehicle_check is None
    finally:
        node.plant.close()
        px4.close()


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_the_stand_in_px4_with_another_airframe_is_refused_before_arming(
    procs: Any, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The chain px4-sim ⇄ stand-in PX4 ⇄ controller, the stand-in booted with the airframe of
    another vehicle: ``--vehicle-check refuse`` ends the run before anything is armed, naming
    the parameter (the shipped airframe passes: the chain tests of test_px4_chain.py fly it)."""
    from test_px4_chain import start_chain

    monkeypatch.setenv("THEX_ZENOH_PORT", "0")
    airframe = tmp_path / "other_airframe"
    airframe.write_text(render_airframe(other_vehicle(), "x"))
    chain = start_chain(
        procs,
        tmp_path / "other",
        task="unconstrained",
        duration=0.5,
        extra=("--vehicle-check", "refuse", "--arm-at", "30"),
        standin=("--airframe", str(airframe)),
    )
    try:
        text, _ = chain["controller"].communicate(timeout=120)
    finally:
        procs.kill_all()
    assert chain["controller"].returncode == 1, text
    assert "the autopilot's vehicle is not" in text and "CA_ROTOR0_PX" in text, text
    assert "armed in offboard" not in text, text


@pytest.mark.mavlink
def test_ardupilots_frame_and_motor_parameters_are_compared(capsys: Any) -> None:
    """ArduPilot (HEARTBEAT autopilot 3; parameters as floats): FRAME_CLASS, MOT_PWM_MIN/MAX,
    MOT_THST_EXPO and SERVOn_FUNCTION against bridge/ardupilot/params.py's for the vehicle."""
    from bridge.ardupilot.params import parameters

    ours = {n: (float(v), 9) for n, v, _ in parameters(load_vehicle(VEHICLE))}
    same, _ = _check(ours, "refuse", capsys, autopilot=3)
    assert same[0] is True and "frame and motor parameters are" in same[1], same
    other = {**ours, "MOT_THST_EXPO": (0.5, 9), "FRAME_CLASS": (2.0, 9)}
    same, out = _check(other, "warn", capsys, autopilot=3)
    assert same[0] is False and "FRAME_CLASS 2 (ours 16)" in same[1], same
    assert "MOT_THST_EXPO 0.5" in same[1] and "warning: the autopilot's vehicle is not" in out
    same, _ = _check({}, "refuse", capsys, autopilot=3)
    assert same[0] is None and "did not answer" in same[1]
