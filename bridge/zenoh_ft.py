"""FT samples over Zenoh as CDR-encoded ``geometry_msgs/msg/WrenchStamped`` (ROS 2 convention).

Key expression: ``rt/thex/ft/wrench`` (``rt/`` prefix as ROS 2 bridges use). Encoding: CDR
little-endian, 4-byte encapsulation header ``00 01 00 00``, then
``int32 stamp.sec, uint32 stamp.nanosec, string frame_id (uint32 length incl. NUL, bytes, NUL,
padded to 8), float64 force.x/y/z, torque.x/y/z``. ``frame_id`` is ``"thex_ft"`` (sensor
frame S); the stamp is the autopilot/simulation time of the sample.

Sessions default to a loopback-only peer configuration (``zenoh_loopback.json5``: no
multicast or gossip scouting, listen and connect on 127.0.0.1). Receiving goes through Zenoh's
FIFO channel drained by a thread into a ``queue.Queue`` (the control loop never spins on a
callback holding the GIL; REFERENCE §8).
"""

from __future__ import annotations

import os
import queue
import struct
import threading
from pathlib import Path
from typing import Any

DEFAULT_KEY = "rt/thex/ft/wrench"
DEFAULT_PORT = 7447
LOOPBACK_CONFIG = Path(__file__).with_name("zenoh_loopback.json5")
FRAME_ID = "thex_ft"


def encode_wrench_stamped(t_s: float, ft: Any, frame_id: str = FRAME_ID) -> bytes:
    sec = int(t_s // 1)
    nsec = round((t_s - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    fid = frame_id.encode() + b"\x00"
    body = struct.pack("<iII", sec, nsec, len(fid)) + fid
    body += b"\x00" * ((-len(body)) % 8)  # float64 alignment (offsets after the header)
    body += struct.pack("<6d", *(float(x) for x in ft))
    return b"\x00\x01\x00\x00" + body


def decode_wrench_stamped(buf: bytes) -> tuple[float, str, tuple[float, ...]]:
    if buf[:2] != b"\x00\x01":
        raise ValueError("not CDR little-endian")
    b = buf[4:]
    sec, nsec, n = struct.unpack_from("<iII", b, 0)
    fid = b[12:12 + n].rstrip(b"\x00").decode()
    off = 12 + n
    off += (-off) % 8
    return sec + nsec * 1e-9, fid, struct.unpack_from("<6d", b, off)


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
    def __init__(self, config: str | None = None, key: str | None = None) -> None:
        import zenoh

        self.session = zenoh.open(make_config(config, "listen"))
        self.pub = self.session.declare_publisher(key or DEFAULT_KEY)

    def publish(self, t_s: float, ft: Any) -> None:
        self.pub.put(encode_wrench_stamped(t_s, ft))

    def close(self) -> None:
        self.pub.undeclare()
        self.session.close()


class FtSubscriber:
    """``queue`` receives (time_usec, (fx, fy, fz, mx, my, mz)) tuples."""

    def __init__(self, config: str | None = None, key: str | None = None) -> None:
        import zenoh

        self.queue: queue.Queue[tuple[int, tuple[float, ...]]] = queue.Queue()
        self.session = zenoh.open(make_config(config, "connect"))
        self.sub = self.session.declare_subscriber(key or DEFAULT_KEY,
                                                   zenoh.handlers.FifoChannel(4096))
        self._stop = False
        self.thread = threading.Thread(target=self._drain, daemon=True)
        self.thread.start()

    def _drain(self) -> None:
        while not self._stop:
            try:
                sample = self.sub.recv()
            except Exception:  # channel closed on shutdown
                return
            t_s, _, ft = decode_wrench_stamped(bytes(sample.payload.to_bytes()))
            self.queue.put((round(t_s * 1e6), ft))

    def close(self) -> None:
        self._stop = True
        self.session.close()  # ends the channel: the blocked recv() returns/raises
        self.thread.join(timeout=2.0)
