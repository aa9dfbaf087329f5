"""ROS 2 on the same wire: rmw_zenoh key expressions, type hashes and liveliness tokens.

With rmw_zenoh (ROS 2 Jazzy and later; docs/facts.md §12) a topic ``/ns/name`` of type
``pkg/msg/T`` travels on the Zenoh key ``<domain>/ns/name/pkg::msg::dds_::T_/RIHS01_<hash>``
as CDR, each sample with a 33-byte attachment (:class:`RmwAttachment`),
and every publisher and subscriber declares a liveliness token under ``@ros2_lv/`` that the ROS 2
graph (``ros2 topic list``) is built from. Humble's rmw_zenoh writes ``TypeHashNotSupported``
in place of the hash.

The type hash is REP 2011's RIHS01: the SHA-256 of the type description (the type and every
type it refers to, fields without default values) as compact JSON. :func:`rihs01` computes it;
it reproduces every hash of a PX4 v1.17 build's type descriptions (242 of 242) and those of
ROS 2's standard messages (tests). The descriptions of the few standard types used here are
written out below from their .msg definitions.
"""

from __future__ import annotations

import copy
import hashlib
import json
import struct
import time
from typing import Any

from thex_sitl.errors import InputError

HUMBLE_HASH = "TypeHashNotSupported"  # the type-hash chunk of a Humble-era key
ROUTER_DEFAULT = "tcp/127.0.0.1:7447"  # where rmw_zenoh's nodes find their router
# type_description_interfaces/msg/FieldType ids (REP 2011)
NESTED, INT32, UINT32, DOUBLE, STRING = 1, 6, 7, 11, 17


def _field(name: str, type_id: int, nested: str = "") -> dict[str, Any]:
    return {
        "name": name,
        "type": {"type_id": type_id, "capacity": 0, "string_capacity": 0, "nested_type_name": nested},
        "default_value": "",
    }


def _type(name: str, fields: list[dict[str, Any]]) -> dict[str, Any]:
    return {"type_name": name, "fields": fields}


TIME = _type("builtin_interfaces/msg/Time", [_field("sec", INT32), _field("nanosec", UINT32)])
HEADER = _type(
    "std_msgs/msg/Header",
    [_field("stamp", NESTED, "builtin_interfaces/msg/Time"), _field("frame_id", STRING)],
)
VECTOR3 = _type("geometry_msgs/msg/Vector3", [_field(a, DOUBLE) for a in "xyz"])
WRENCH = _type(
    "geometry_msgs/msg/Wrench",
    [
        _field("force", NESTED, "geometry_msgs/msg/Vector3"),
        _field("torque", NESTED, "geometry_msgs/msg/Vector3"),
    ],
)
WRENCH_STAMPED = _type(
    "geometry_msgs/msg/WrenchStamped",
    [_field("header", NESTED, "std_msgs/msg/Header"), _field("wrench", NESTED, "geometry_msgs/msg/Wrench")],
)
_ALL = {t["type_name"]: t for t in (TIME, HEADER, VECTOR3, WRENCH, WRENCH_STAMPED)}


def description(type_name: str) -> dict[str, Any]:
    """The type description message of ``type_name`` with its referenced types (sorted by
    name, each once), as rosidl generates it."""
    main = _ALL[type_name]
    seen: dict[str, dict[str, Any]] = {}
    todo = [f["type"]["nested_type_name"] for f in main["fields"]]
    while todo:
        n = todo.pop()
        if n and n not in seen:
            seen[n] = _ALL[n]
            todo += [f["type"]["nested_type_name"] for f in _ALL[n]["fields"]]
    return {"type_description": main, "referenced_type_descriptions": [seen[n] for n in sorted(seen)]}


def rihs01(type_description_msg: dict[str, Any]) -> str:
    """REP 2011 type hash of a type description (``{"type_description": …,
    "referenced_type_descriptions": […]}``): ``RIHS01_`` + SHA-256 of its JSON without the
    fields' default values, with rosidl's separators and key order."""
    d = copy.deepcopy(type_description_msg)
    for t in [d["type_description"], *d["referenced_type_descriptions"]]:
        for f in t["fields"]:
            f.pop("default_value", None)
    text = json.dumps(
        d, ensure_ascii=True, allow_nan=False, indent=None, separators=(", ", ": "), sort_keys=False
    )
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def dds_type(type_name: str) -> str:
    """``geometry_msgs/msg/WrenchStamped`` → ``geometry_msgs::msg::dds_::WrenchStamped_``."""
    pkg, kind, name = type_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, type_name: str, type_hash: str | None) -> str:
    """rmw_zenoh's data key of a topic (``type_hash`` None: any hash, a subscription's
    wildcard that takes Jazzy's RIHS01 and Humble's ``TypeHashNotSupported`` alike)."""
    name = topic.strip("/")
    if not name or "//" in name:
        raise InputError(f"ROS 2 topic: a name like /thex/ft/wrench, got {topic!r}")
    return f"{domain}/{name}/{dds_type(type_name)}/{type_hash or '*'}"


def liveliness_token(
    domain: int,
    zid: str,
    entity: str,
    node: str,
    topic: str,
    type_name: str,
    type_hash: str,
    qos: str = "::,10:,:,:,,",
) -> str:
    """The ``@ros2_lv`` token of a publisher (``MP``) or subscriber (``MS``) of ``node`` (no
    namespace) on ``topic``: the ROS 2 graph sees it (rmw_zenoh's design, entity id 0)."""
    if entity not in ("MP", "MS"):
        raise ValueError(f"entity: MP or MS, got {entity!r}")
    mangled = "%" + topic.strip("/").replace("/", "%")
    return (
        f"@ros2_lv/{domain}/{zid}/0/1/{entity}/%/%/{node}/{mangled}/{dds_type(type_name)}/{type_hash}/{qos}"
    )


class RmwAttachment:
    """rmw_zenoh's per-sample attachment (33 B: i64 sequence number, i64 source time in ns,
    u8 GID length 16, 16-byte GID), as ROS 2 nodes and PX4 v1.17+ send it."""

    def __init__(self, gid: bytes) -> None:
        assert len(gid) == 16
        self.gid = gid
        self.seq = 0

    def next(self) -> bytes:
        self.seq += 1
        return struct.pack("<qqB16s", self.seq, time.time_ns(), 16, self.gid)


def decode_attachment(buf: bytes) -> tuple[int, int, bytes]:
    if len(buf) != 33 or buf[16] != 16:
        raise ValueError(f"not an rmw attachment ({len(buf)} B)")
    seq, t_ns, _, gid = struct.unpack("<qqB16s", buf)
    return seq, t_ns, gid


WRENCH_STAMPED_HASH = rihs01(description("geometry_msgs/msg/WrenchStamped"))
__all__ = [
    "HUMBLE_HASH",
    "WRENCH_STAMPED_HASH",
    "RmwAttachment",
    "dds_type",
    "decode_attachment",
    "description",
    "liveliness_token",
    "rihs01",
    "topic_key",
]
