"""ROS 2 on the same wire (bridge/zenoh/ros2.py, bridge/zenoh/ft.py "ros2:" keys): type hashes against
rosbags (an independent implementation of REP 2011 and CDR) and a PX4 build's own, the FT sample
as geometry_msgs/msg/WrenchStamped from and to a ROS 2-style publisher over rmw_zenoh keys.
No ROS 2 installation is reachable here: the node is played by a Zenoh session that does what
rmw_zenoh does (key, attachment, liveliness token), with rosbags for the CDR."""

from __future__ import annotations

import json
import os
import queue
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.zenoh import ros2

rosbags = pytest.importorskip("rosbags", reason="the test extra's rosbags is not installed")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)
TYPES = (
    "builtin_interfaces/msg/Time",
    "std_msgs/msg/Header",
    "geometry_msgs/msg/Vector3",
    "geometry_msgs/msg/Wrench",
    "geometry_msgs/msg/WrenchStamped",
)


@pytest.mark.parametrize("name", TYPES)
def test_type_hashes_equal_rosbags(name: str) -> None:
    assert ros2.rihs01(ros2.description(name)) == TS.hash_rihs01(name)


def test_type_hashes_published_by_ros2() -> None:
    # as ROS 2 itself lists them (rmw_zenoh's design document, rosidl's generated files)
    assert ros2.rihs01(ros2.description("std_msgs/msg/Header")) == (
        "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"
    )
    assert ros2.rihs01(ros2.description("builtin_interfaces/msg/Time")) == (
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"
    )


@pytest.mark.px4
@pytest.mark.skipif(not os.environ.get("THEX_PX4_BIN"), reason="no PX4 build: set THEX_PX4_BIN")
def test_rihs01_reproduces_every_hash_of_a_px4_build() -> None:
    msg = Path(os.environ["THEX_PX4_BIN"]).parent.parent / "uORB" / "idl" / "px4" / "msg"
    files = sorted(msg.glob("*.json"))
    if not files:
        pytest.skip("a PX4 without type descriptions (main of 2025-07)")
    for f in files:
        d = json.loads(f.read_text())
        assert ros2.rihs01(d["type_description_msg"]) == d["type_hashes"][0]["hash_string"], f.name


def _wrench_stamped(sec: int, nsec: int, frame: str, ft: list[float]) -> object:
    T = TS.types
    return T["geometry_msgs/msg/WrenchStamped"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
        ),
        wrench=T["geometry_msgs/msg/Wrench"](
            force=T["geometry_msgs/msg/Vector3"](*ft[:3]), torque=T["geometry_msgs/msg/Vector3"](*ft[3:])
        ),
    )


@pytest.mark.parametrize("frame", ["thex_ft", "ft_sensor_link", "s"])
def test_our_cdr_is_rosbags_cdr(frame: str) -> None:
    from bridge.zenoh import ft as Z

    ft = [2.5, -0.25, 0.125, 0.01, -0.02, 0.03]
    ours = Z.encode_wrench_stamped(12.25, ft, frame)
    theirs = bytes(
        TS.serialize_cdr(
            _wrench_stamped(12, 250_000_000, frame, ft), "geometry_msgs/msg/WrenchStamped", little_endian=True
        )
    )
    assert ours == theirs
    t, fid, got = Z.decode_wrench_stamped(theirs)
    assert (t, fid, list(got)) == (12.25, frame, ft)


def test_topic_keys_and_tokens() -> None:
    h = ros2.WRENCH_STAMPED_HASH
    assert ros2.topic_key(0, "/thex/ft/wrench", "geometry_msgs/msg/WrenchStamped", h) == (
        "0/thex/ft/wrench/geometry_msgs::msg::dds_::WrenchStamped_/" + h
    )
    assert ros2.topic_key(3, "/a", "geometry_msgs/msg/WrenchStamped", None).endswith("WrenchStamped_/*")
    tok = ros2.liveliness_token(
        0, "ab" * 16, "MS", "thex_controller", "/thex/ft/wrench", "geometry_msgs/msg/WrenchStamped", h
    )
    assert tok.startswith("@ros2_lv/0/" + "ab" * 16 + "/0/1/MS/%/%/thex_controller/%thex%ft%wrench/")
    with pytest.raises(ValueError, match="ROS 2 topic"):
        ros2.topic_key(0, "//", "geometry_msgs/msg/WrenchStamped", h)


@pytest.mark.zenoh
@pytest.mark.parametrize("type_hash", [ros2.WRENCH_STAMPED_HASH, ros2.HUMBLE_HASH])
def test_ft_from_a_ros2_node_over_rmw_zenoh(type_hash: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A ROS 2 node (Jazzy or Humble rmw_zenoh) publishing WrenchStamped on /thex/ft/wrench: the
    controller's FT subscriber takes it, stamp and values, and shows in the ROS 2 graph."""
    import zenoh

    from bridge.mavlink.link import free_port
    from bridge.zenoh import ft as Z

    monkeypatch.setenv("THEX_ZENOH_PORT", str(free_port()))
    node = zenoh.open(Z.make_config(None, "listen"))  # the node first: the subscriber connects
    sub = Z.FtSubscriber(key="ros2:/thex/ft/wrench")
    try:
        key = ros2.topic_key(0, "/thex/ft/wrench", "geometry_msgs/msg/WrenchStamped", type_hash)
        pub = node.declare_publisher(key)
        time.sleep(0.5)
        ft = [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]
        payload = bytes(
            TS.serialize_cdr(
                _wrench_stamped(4, 2_000_000, "ft_sensor_link", ft),
                "geometry_msgs/msg/WrenchStamped",
                little_endian=True,
            )
        )
        attachment = struct.pack("<qqB16s", 1, time.time_ns(), 16, bytes(16))  # rmw_zenoh's
        pub.put(payload, attachment=attachment)
        try:
            t_us, got = sub.queue.get(timeout=5)
        except queue.Empty:
            raise AssertionError(sub.gate.counters()) from None
        assert t_us == 4_002_000 and list(got) == ft
        graph = [
            str(r.ok.key_expr) for r in node.liveliness().get("@ros2_lv/**", timeout=2) if r.ok is not None
        ]
        assert any(
            "/MS/%/%/thex_controller/%thex%ft%wrench/geometry_msgs::msg::dds_::"
            "WrenchStamped_/" + ros2.WRENCH_STAMPED_HASH in k
            for k in graph
        ), graph
    finally:
        sub.close()
        node.close()


@pytest.mark.zenoh
def test_ft_publisher_as_a_ros2_publisher(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--zenoh-key ros2:/thex/ft/wrench`` on px4-sim / ft-node: what a ROS 2 node subscribing
    to the topic receives (the Jazzy key, rosbags decodes the CDR, the rmw attachment)."""
    import zenoh

    from bridge.mavlink.link import free_port
    from bridge.zenoh import ft as Z

    monkeypatch.setenv("THEX_ZENOH_PORT", str(free_port()))
    pub = Z.FtPublisher(key="ros2:/thex/ft/wrench")
    node = zenoh.open(Z.make_config(None, "connect"))
    got: queue.Queue[tuple[str, bytes, bytes | None]] = queue.Queue()
    try:
        key = ros2.topic_key(
            0, "/thex/ft/wrench", "geometry_msgs/msg/WrenchStamped", ros2.WRENCH_STAMPED_HASH
        )
        s = node.declare_subscriber(
            key,
            lambda x: got.put(
                (str(x.key_expr), x.payload.to_bytes(), x.attachment.to_bytes() if x.attachment else None)
            ),
        )
        time.sleep(0.5)
        pub.publish(7.5, np.array([2.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
        k, payload, att = got.get(timeout=5)
        msg = TS.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped")
        assert k == key and msg.header.stamp.sec == 7 and msg.header.stamp.nanosec == 500_000_000
        assert msg.wrench.force.x == 2.5 and msg.header.frame_id == "thex_ft"
        assert att is not None and len(att) == 33 and att[16] == 16
        s.undeclare()
    finally:
        pub.close()
        node.close()
