"""PX4's Zenoh keys of both generations (bridge.px4.zenoh_keys): the formats as a real PX4 v1.17
build declares them (docs/px4.md, "Zenoh keys"), discovery from liveliness tokens on a real
Zenoh session, and a wrong scheme named in one line with PX4's keys."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

pytest.importorskip("zenoh", reason="needs the zenoh extra (pip install -e '.[zenoh]'): no module zenoh")

from bridge.mavlink.link import free_port
from bridge.px4 import zenoh_keys as K
from bridge.px4 import zenoh_px4 as Z
from bridge.zenoh import ros2

pytestmark = pytest.mark.zenoh

# As a stock PX4 main of 2026-03 (02e73e3b) declared them (docs/px4.md): hash cut for the test,
# the format is what matters
HASH = "RIHS01_78573ab1" + "0" * 56
TOKEN = (
    "@ros2_lv/0/1f2e3d4c5b6a79880000000000000000/0/11/MS/%/%/px4_000102030405060708090a0b"
    "0c0d0e0f/%fmu%in%actuator_motors/px4_msgs::msg::dds_::ActuatorMotors_/" + HASH + "/::,7:,:,:,,"
)


def test_rmw_key_and_token_formats() -> None:
    assert K.type_name("vehicle_thrust_setpoint") == "VehicleThrustSetpoint"
    key = K.rmw_key(0, "/fmu/in/actuator_motors", "actuator_motors", HASH)
    assert key == "0/fmu/in/actuator_motors/px4_msgs::msg::dds_::ActuatorMotors_/" + HASH
    tok = K.parse_token(TOKEN)
    assert tok is not None and tok.entity == "MS" and tok.topic == "actuator_motors"
    assert tok.data_key == key
    # the domain is glued on: a 2025-07 CSV topic "rt/…" under v1.17 gives "0rt/…"
    assert K.rmw_key(0, "rt/fmu/in/x", "x", HASH).startswith("0rt/fmu/in/x/")
    assert K.parse_token("@ros2_lv/0/zid/0/0/NN/%/%/px4_guid") is None  # the node's token


def test_telemetry_keys_of_both_generations() -> None:
    assert K.topic_of_key("rt/fmu/out/sensor_combined") == "sensor_combined"
    rmw = K.rmw_key(0, "/fmu/out/sensor_combined", "sensor_combined", HASH)
    assert K.topic_of_key(rmw) == "sensor_combined" and K.scheme_of_key(rmw) == "rmw"
    humble = K.rmw_key(3, "/fmu/out/vehicle_odometry", "vehicle_odometry", K.HUMBLE_HASH)
    assert K.topic_of_key(humble) == "vehicle_odometry" and K.scheme_of_key(humble) == "humble"
    assert (
        K.topic_of_key("0rt/fmu/out/vehicle_attitude/px4_msgs::msg::dds_::VehicleAttitude_/" + HASH)
        == "vehicle_attitude"
    )
    assert K.topic_of_key("rt/fmu/in/actuator_motors") is None
    assert K.topic_of_key("px4/sensor_combined") is None


def test_rmw_attachment_round_trip() -> None:
    att = ros2.RmwAttachment(bytes(range(16)))
    a, b = att.next(), att.next()
    assert len(a) == 33  # what PX4 v1.17 attaches to each sample
    seq, t_ns, gid = ros2.decode_attachment(b)
    assert seq == 2 and gid == bytes(range(16)) and abs(t_ns - time.time_ns()) < 5e9


def test_hashes_from_a_build_s_type_descriptions(tmp_path: Path) -> None:
    msg = tmp_path / "build" / "uORB" / "idl" / "px4" / "msg"
    msg.mkdir(parents=True)
    (msg / "ActuatorMotors.json").write_text(
        json.dumps({"type_hashes": [{"type_name": "px4_msgs/msg/ActuatorMotors", "hash_string": HASH}]})
    )
    (msg / "Broken.json").write_text("{")
    assert K.hashes_from_build(tmp_path / "build") == {"ActuatorMotors": HASH}
    assert K.hashes_from_build(msg) == {"ActuatorMotors": HASH}
    with pytest.raises(K.ZenohKeyError, match=r"no <Type>\.json"):
        K.hashes_from_build(tmp_path)
    keys = K.Px4Keys.from_hashes(("actuator_motors",), {"ActuatorMotors": HASH})
    assert keys.inputs["actuator_motors"] == K.rmw_key(0, "/fmu/in/actuator_motors", "actuator_motors", HASH)
    with pytest.raises(K.ZenohKeyError, match="VehicleCommand"):
        K.Px4Keys.from_hashes(("vehicle_command",), {"ActuatorMotors": HASH})


def _sessions() -> tuple[object, object]:
    loc = f"udp/127.0.0.1:{free_port()}"
    return Z.open_session(loc, "listen"), Z.open_session(loc, "connect")


def _fake_px4(px4: object, generation: str) -> list[object]:
    """A PX4 of ``generation`` on a session: its tokens and one telemetry sample."""
    held: list[object] = []
    if generation == "v1.17":
        for t in Z.SUB_TOPICS:
            key = K.rmw_key(0, "/fmu/in/" + t, t, HASH)
            held.append(px4.declare_subscriber(key, lambda s: None))  # type: ignore[attr-defined]
            tok = (
                f"@ros2_lv/0/{'ab' * 16}/0/11/MS/%/%/px4_{'cd' * 16}/%fmu%in%{t}/"
                f"{K.MSG_PREFIX}{K.type_name(t)}_/{HASH}/::,7:,:,:,,"
            )
            held.append(px4.liveliness().declare_token(tok))  # type: ignore[attr-defined]
        out = K.rmw_key(0, "/fmu/out/sensor_combined", "sensor_combined", HASH)
    else:
        out = "rt/fmu/out/sensor_combined"
    time.sleep(0.3)
    px4.put(out, b"\x00\x01\x00\x00")  # type: ignore[attr-defined]
    return held


@pytest.mark.parametrize(("generation", "scheme"), [("v1.17", "rmw"), ("2025-07", "plain")])
def test_auto_learns_either_generation(generation: str, scheme: str) -> None:
    ctrl, px4 = _sessions()
    try:
        disc = K.KeyDiscovery(ctrl, "auto", Z.SUB_TOPICS)
        held = _fake_px4(px4, generation)
        deadline = time.monotonic() + 5
        while disc.resolve() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        keys = disc.resolve()
        assert keys is not None and keys.scheme == scheme
        want = (
            K.rmw_key(0, "/fmu/in/actuator_motors", "actuator_motors", HASH)
            if scheme == "rmw"
            else "rt/fmu/in/actuator_motors"
        )
        assert keys.inputs["actuator_motors"] == want
        assert disc.problem(time.monotonic() + 10) is None and disc.settled
        del held
        disc.close()
    finally:
        ctrl.close()  # type: ignore[attr-defined]
        px4.close()  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("generation", "forced", "named"),
    [
        ("v1.17", "plain", "0/fmu/in/actuator_motors/px4_msgs::msg::dds_::"),
        ("2025-07", "rmw", "rt/fmu/out/sensor_combined"),
    ],
)
def test_a_wrong_scheme_is_named_with_px4_s_keys(generation: str, forced: str, named: str) -> None:
    ctrl, px4 = _sessions()
    try:
        disc = K.KeyDiscovery(ctrl, forced, Z.SUB_TOPICS)
        held = _fake_px4(px4, generation)
        time.sleep(0.3)
        assert disc.problem() is None  # PX4 just arrived: not yet
        msg = disc.problem(time.monotonic() + K.MISMATCH_AFTER_S)
        assert msg is not None and "\n" not in msg, msg
        assert f"--px4-keys {forced}" in msg and named in msg, msg
        del held
        disc.close()
    finally:
        ctrl.close()  # type: ignore[attr-defined]
        px4.close()  # type: ignore[attr-defined]


def test_bad_scheme_is_refused() -> None:
    with pytest.raises(K.ZenohKeyError, match="--px4-keys"):
        K.KeyDiscovery(None, "ros3", Z.SUB_TOPICS)


def test_sink_puts_rmw_attachments_on_rmw_keys() -> None:
    ctrl, px4 = _sessions()
    try:
        keys = K.Px4Keys.from_hashes(Z.SUB_TOPICS, {K.type_name(t): HASH for t in Z.SUB_TOPICS})
        got: list[tuple[str, bytes | None]] = []
        sub = px4.declare_subscriber(  # type: ignore[attr-defined]
            "0/fmu/in/**",
            lambda s: got.append(
                (str(s.key_expr), None if s.attachment is None else s.attachment.to_bytes())
            ),
        )
        time.sleep(0.3)
        sink = Z.Px4MotorSink(ctrl, 700.0, keys)
        time.sleep(0.3)
        sink.send([350.0] * 6, 4000)
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert {k for k, _ in got} == {
            keys.inputs[t] for t in ("offboard_control_mode", "vehicle_thrust_setpoint", "actuator_motors")
        }
        for _, att in got:
            assert att is not None and ros2.decode_attachment(att)[0] == 1
        sink.close()
        sub.undeclare()
    finally:
        ctrl.close()  # type: ignore[attr-defined]
        px4.close()  # type: ignore[attr-defined]


@pytest.mark.px4
@pytest.mark.skipif(not os.environ.get("THEX_PX4_BIN"), reason="no PX4 build: set THEX_PX4_BIN")
def test_hashes_of_the_real_build_are_read() -> None:
    build = Path(os.environ["THEX_PX4_BIN"]).parent.parent
    if not (build / "uORB" / "idl").is_dir():
        pytest.skip("a PX4 without type descriptions (main of 2025-07): plain keys")
    h = K.hashes_from_build(build)
    assert all(K.type_name(t) in h for t in Z.SUB_TOPICS + Z.PUB_TOPICS)
