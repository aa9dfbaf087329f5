"""FT samples over Zenoh as CDR-encoded ``geometry_msgs/msg/WrenchStamped`` (ROS 2 convention).

Key expression: ``rt/thex/ft/wrench`` (``rt/`` prefix as ROS 2 bridges use). Encoding: CDR
little-endian, 4-byte encapsulation header ``00 01 00 00``, then
``int32 stamp.sec, uint32 stamp.nanosec, string frame_id (uint32 length incl. NUL, bytes, NUL,
padded to 8), float64 force.x/y/z, torque.x/y/z``. ``frame_id`` is ``"thex_ft"`` (sensor
frame S); the stamp is the autopilot/simulation time of the sample.

Sessions default to a loopback-only peer configuration (``zenoh_loopback.json5``: no
multicast or gossip scouting, listen and connect on 127.0.0.1). Receiving goes through Zenoh's
FIFO channel drained by a thread into a ``queue.Queue`` (the control loop never spins on a
callback holding the GIL; docs/facts.md §8). Every payload is judged by :func:`ft_gate`
(:mod:`bridge.zenoh.rx`: malformed, oversized, non-finite, stale or far-future samples are
refused and counted by reason; the drain thread survives any payload).
"""

from __future__ import annotations

import os
import queue
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bridge.zenoh.rx import Check, DecodeError, SampleGate
from thex_sitl.errors import InputError

DEFAULT_KEY = "rt/thex/ft/wrench"
DEFAULT_PORT = 7447
LOOPBACK_CONFIG = Path(__file__).with_name("zenoh_loopback.json5")
FRAME_ID = "thex_ft"
HEADER = b"\x00\x01\x00\x00"  # CDR little-endian, options 0
MAX_FRAME_ID = 256  # bytes incl. NUL: a longer frame_id is malformed, not a frame name
MAX_PAYLOAD = 4 + 16 + MAX_FRAME_ID + 8 + 48  # the largest well-formed sample
FT_LIMIT = 1e4  # N, N·m: an absolute gate (the supervisor judges saturation)
PUBLISHER_TOKEN = "publisher"  # liveliness token KEY/publisher/<zid> of each FtPublisher
ROS2_PREFIX = "ros2:"  # a key "ros2:/TOPIC[@DOMAIN]" is that ROS 2 topic over rmw_zenoh
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"


def ros2_topic(key: str | None) -> tuple[int, str] | None:
    """``ros2:/thex/ft/wrench`` (domain 0) or ``ros2:/thex/ft/wrench@3`` → (domain, topic);
    None for a plain Zenoh key."""
    if key is None or not key.startswith(ROS2_PREFIX):
        return None
    topic, _, dom = key[len(ROS2_PREFIX) :].partition("@")
    try:
        domain = int(dom) if dom else 0
    except ValueError:
        raise InputError(f"--zenoh-key {key!r}: the ROS 2 domain after '@' must be an integer") from None
    if not 0 <= domain <= 232:
        raise InputError(f"--zenoh-key {key!r}: ROS 2 domain ids are 0..232")
    return domain, topic


def encode_wrench_stamped(t_s: float, ft: Any, frame_id: str = FRAME_ID) -> bytes:
    sec = int(t_s // 1)
    nsec = round((t_s - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    fid = frame_id.encode() + b"\x00"
    body = struct.pack("<iII", sec, nsec, len(fid)) + fid
    body += b"\x00" * ((-len(body)) % 8)  # float64 alignment (offsets after the header)
    body += struct.pack("<6d", *(float(x) for x in ft))
    return HEADER + body


def decode_wrench_stamped(buf: bytes) -> tuple[float, str, tuple[float, ...]]:
    """(t_s, frame_id, (fx, fy, fz, mx, my, mz)); :class:`bridge.zenoh.rx.DecodeError` for
    anything that is not exactly one well-formed little-endian ``WrenchStamped``."""
    if len(buf) < 16:
        raise DecodeError("truncated", f"WrenchStamped: {len(buf)} B, need at least 16")
    if buf[:4] != HEADER:
        raise DecodeError("bad_encapsulation", f"not CDR little-endian (header {buf[:4].hex()})")
    sec, nsec, n = struct.unpack_from("<iII", buf, 4)
    if not 1 <= n <= MAX_FRAME_ID:
        raise DecodeError("bad_frame_id", f"frame_id length {n} (1..{MAX_FRAME_ID})")
    if len(buf) < 16 + n:
        raise DecodeError("truncated", f"frame_id of {n} B beyond the {len(buf)} B payload")
    raw = buf[16 : 16 + n]
    if raw[-1] != 0:
        raise DecodeError("bad_frame_id", "frame_id not NUL-terminated")
    try:
        fid = raw[:-1].decode()
    except UnicodeDecodeError:
        raise DecodeError("bad_frame_id", "frame_id not UTF-8") from None
    off = 12 + n
    off += (-off) % 8
    need = 4 + off + 48
    if len(buf) != need:
        raise DecodeError(
            "truncated" if len(buf) < need else "bad_length",
            f"WrenchStamped with a {n} B frame_id is {need} B, got {len(buf)}",
        )
    if nsec >= 1_000_000_000:
        raise DecodeError("bad_timestamp", f"stamp.nanosec {nsec}")
    return sec + nsec * 1e-9, fid, struct.unpack_from("<6d", buf, 4 + off)


def make_config(path: str | None, role: str) -> Any:
    """Load ``path`` or the loopback config; ``role`` "listen" (publisher side) or "connect"."""
    import zenoh

    if path:
        return zenoh.Config.from_file(path)
    port = int(os.environ.get("THEX_ZENOH_PORT", DEFAULT_PORT))
    ep = f'["tcp/127.0.0.1:{port}"]'
    key = "listen" if role == "listen" else "connect"
    cfg = zenoh.Config.from_json5(LOOPBACK_CONFIG.read_text())
    cfg.insert_json5(f"{key}/endpoints", ep)
    return cfg


class FtPublisher:
    """Publishes samples on ``key``, each carrying this publisher's source info, and announces
    itself with a liveliness token ``KEY/publisher/<zid>`` (what :class:`FtSubscriber` counts)."""

    def __init__(self, config: str | None = None, key: str | None = None) -> None:
        import zenoh

        from bridge.zenoh import ros2
        from bridge.zenoh.ros2 import RmwAttachment

        self._zenoh = zenoh
        ros = ros2_topic(key)
        self.key = key or DEFAULT_KEY
        self.session = zenoh.open(make_config(config, "listen"))
        self.graph_token: Any = None
        self.attachment: RmwAttachment | None = None
        if ros is not None:  # a ROS 2 publisher: rmw_zenoh's key, attachment and graph token
            domain, topic = ros
            h = ros2.WRENCH_STAMPED_HASH
            self.key = ros2.topic_key(domain, topic, WRENCH_STAMPED, h)
            self.attachment = RmwAttachment(os.urandom(16))
            self.graph_token = self.session.liveliness().declare_token(
                ros2.liveliness_token(
                    domain, str(self.session.zid()), "MP", "thex_ft", topic, WRENCH_STAMPED, h
                )
            )
        self.pub = self.session.declare_publisher(self.key)
        self.token = self.session.liveliness().declare_token(
            f"{self.key}/{PUBLISHER_TOKEN}/{self.session.zid()}"
        )
        self._id = self.pub.id
        self.sn = 0

    def publish(self, t_s: float, ft: Any) -> None:
        self.sn += 1
        att = self.attachment.next() if self.attachment is not None else None
        self.pub.put(
            encode_wrench_stamped(t_s, ft),
            source_info=self._zenoh.SourceInfo(self._id, self.sn),
            attachment=att,
        )

    def close(self) -> None:
        self.token.undeclare()
        if self.graph_token is not None:
            self.graph_token.undeclare()
        self.pub.undeclare()
        self.session.close()


def ft_gate(key: str = DEFAULT_KEY, frame_id: str | None = FRAME_ID) -> SampleGate:
    """The validation of :class:`FtSubscriber` (``bridge.zenoh.rx``): accepted samples are
    ``(time_usec, (fx, fy, fz, mx, my, mz))`` with ``frame_id`` as given (None: any)."""

    def decode(buf: bytes) -> tuple[int, tuple[float, ...]]:
        t_s, fid, ft = decode_wrench_stamped(buf)
        if frame_id is not None and fid != frame_id:
            raise DecodeError("wrong_frame_id", f"frame_id {fid[:40]!r}, expected {frame_id!r}")
        return round(t_s * 1e6), ft

    return SampleGate(key, decode, Check(lambda s: s[0], lambda s: s[1], FT_LIMIT), MAX_PAYLOAD)


class FtSubscriber:
    """``queue`` receives (time_usec, (fx, fy, fz, mx, my, mz)) tuples that passed
    :func:`ft_gate` (``gate``: counters and rejection details by reason).

    Publishers: every sample's source (its publisher's Zenoh id, ``unidentified`` without
    source info) and every announced :class:`FtPublisher` token are tracked; when the key has
    more than one, a warning goes to stderr and to ``take_warnings()`` (the events log), once
    per new publisher. Zenoh tells a subscriber nothing about a silent publisher, and a
    malicious one can forge its source info: this catches a second FT node or a stray process,
    not an attacker; the deployment ACL (``zenoh_deployment.json5``) keeps other users off.
    """

    def __init__(
        self,
        config: str | None = None,
        key: str | None = None,
        frame_id: str | None = FRAME_ID,
        warn: Any = None,
    ) -> None:
        import zenoh

        from bridge.zenoh import ros2

        ros = ros2_topic(key)
        self.key = key or DEFAULT_KEY
        if ros is not None:  # any ROS 2 node's WrenchStamped: Jazzy's hash or Humble's, any frame
            self.key = ros2.topic_key(ros[0], ros[1], WRENCH_STAMPED, None)
            frame_id = None
        self.gate = ft_gate(self.key, frame_id)
        self.queue: queue.Queue[tuple[int, tuple[float, ...]]] = self.gate.out
        self.announced: set[str] = set()
        self.sources: set[str] = set()
        self.warned: set[str] = set()
        self.recv_errors = 0
        self._warnings: list[str] = []
        self._lock = threading.Lock()
        self._warn = warn if warn is not None else _stderr
        self.session = zenoh.open(make_config(config, "connect"))
        self.sub = self.session.declare_subscriber(self.key, zenoh.handlers.FifoChannel(4096))
        self._put_kind = zenoh.SampleKind.PUT
        self.tokens = self.session.liveliness().declare_subscriber(
            f"{self.key}/{PUBLISHER_TOKEN}/*", self._on_token, history=True
        )
        self.graph_token: Any = None
        if ros is not None:  # the ROS 2 graph sees our subscription
            self.graph_token = self.session.liveliness().declare_token(
                ros2.liveliness_token(
                    ros[0],
                    str(self.session.zid()),
                    "MS",
                    "thex_controller",
                    ros[1],
                    WRENCH_STAMPED,
                    ros2.WRENCH_STAMPED_HASH,
                )
            )
        self._stop = False
        self.thread = threading.Thread(target=self._drain, daemon=True)
        self.thread.start()

    # ------------------------------------------------------------------ publishers
    def publishers(self) -> list[str]:
        """Who publishes on the key, as far as this subscriber can tell (sorted)."""
        with self._lock:
            return sorted(self.announced | self.sources)

    def _on_token(self, sample: Any) -> None:
        try:
            zid = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                if sample.kind == self._put_kind:
                    self.announced.add(zid)
                else:
                    self.announced.discard(zid)
                    self.sources.discard(zid)
                    self.warned.discard(zid)
            self._check_publishers()
        except Exception:  # a malformed token must not end zenoh's callback
            self.recv_errors += 1

    def _note_source(self, sample: Any) -> None:
        si = sample.source_info
        src = str(si.source_id.zid) if si is not None else "unidentified"
        if src in self.sources:
            return
        with self._lock:
            self.sources.add(src)
        self._check_publishers()

    def _check_publishers(self) -> None:
        with self._lock:
            pubs = self.announced | self.sources
            new = pubs - self.warned if len(pubs) > 1 else set()
            if not new:
                return
            self.warned |= pubs
            text = (
                f"{len(pubs)} publishers on {self.key}: {', '.join(sorted(pubs))}; only one "
                "FT node should publish (close the key with the deployment ACL, "
                "bridge/zenoh/zenoh_deployment.json5)"
            )
            self._warnings.append(text)
        self._warn(text)

    def take_warnings(self) -> list[str]:
        with self._lock:
            out, self._warnings = self._warnings, []
        return out

    # ------------------------------------------------------------------ receiving
    def _drain(self) -> None:
        while not self._stop:
            try:
                sample = self.sub.recv()
            except Exception:  # channel closed on shutdown (or the session went away)
                if self._stop or self.session.is_closed():
                    return
                self.recv_errors += 1
                time.sleep(0.01)
                continue
            try:
                self._note_source(sample)
            except Exception:  # the sample is still judged below
                self.recv_errors += 1
            self.gate.feed(sample.payload)  # never raises

    def close(self) -> None:
        self._stop = True
        try:
            self.tokens.undeclare()
        except Exception:  # closing anyway
            pass
        self.session.close()  # ends the channel: the blocked recv() returns/raises
        self.thread.join(timeout=2.0)


def _stderr(text: str) -> None:
    print(f"[zenoh-ft] warning: {text}", file=sys.stderr, flush=True)
