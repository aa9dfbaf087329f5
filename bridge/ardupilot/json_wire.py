"""ArduPilot's JSON SITL wire format (``libraries/SITL/SIM_JSON.cpp``), both directions, and the
one place that turns our frames into ArduPilot's.

ArduPilot → physics, one UDP datagram per physics frame (to port 9002 by default):
``<HHI16H`` = magic 18458, frame rate (Hz), frame count, 16 PWM (µs); with 32 channels
``<HHI32H``, magic 29569. Physics → ArduPilot, to the datagram's sender: ``"\\n" + JSON + "\\n"``
with compact separators, e.g.::

    {"timestamp":0.001,"imu":{"gyro":[p,q,r],"accel_body":[ax,ay,az]},
     "position":[n,e,d],"quaternion":[w,x,y,z],"velocity":[vn,ve,vd]}

- ``timestamp``: s, physics time; ArduPilot advances its clock by its increase (lockstep).
- ``imu.gyro``: rad/s, body FRD. ``imu.accel_body``: m/s², specific force in body FRD (at rest
  (0, 0, −9.81)).
- ``position``: m, NED from ArduPilot's home. ``velocity``: m/s, NED.
- ``quaternion``: the attitude, NED ← FRD, (w, x, y, z).

Ours: world W is (x, y, z up) with z_W = 0 the floor, body B is FLU (docs of thex_sitl.model).
W → NED and FLU → FRD are both (x, −y, −z) (:mod:`bridge.mavlink.codec`), q_WB → q_NED_FRD is
(w, x, −y, −z); W's origin is ArduPilot's home (its --home altitude is the floor).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.mavlink import codec as C

MAGIC_16 = 18458
MAGIC_32 = 29569
_HEAD = struct.Struct("<HHI")
SERVO_16 = struct.Struct("<HHI16H")
SERVO_32 = struct.Struct("<HHI32H")


class JsonWireError(ValueError):
    """A datagram that is not one of ArduPilot's servo packets, or a state that is not ours."""


@dataclass(frozen=True)
class ServoPacket:
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]  # 16 or 32 channels

    def encode(self) -> bytes:
        if len(self.pwm_us) == 32:
            return SERVO_32.pack(MAGIC_32, self.frame_rate_hz, self.frame_count, *self.pwm_us)
        return SERVO_16.pack(MAGIC_16, self.frame_rate_hz, self.frame_count, *self.pwm_us)


def parse_servo(data: bytes) -> ServoPacket:
    """A servo datagram → ServoPacket; JsonWireError naming what is wrong."""
    if len(data) < _HEAD.size:
        raise JsonWireError(f"servo packet of {len(data)} bytes (want {SERVO_16.size} or {SERVO_32.size})")
    magic = _HEAD.unpack_from(data)[0]
    fmt = {MAGIC_16: SERVO_16, MAGIC_32: SERVO_32}.get(magic)
    if fmt is None:
        raise JsonWireError(
            f"servo packet magic {magic} (want {MAGIC_16} for 16 or {MAGIC_32} for 32 channels)"
        )
    if len(data) != fmt.size:
        raise JsonWireError(f"servo packet with magic {magic} of {len(data)} bytes (want {fmt.size})")
    vals = fmt.unpack(data)
    return ServoPacket(int(vals[1]), int(vals[2]), tuple(int(v) for v in vals[3:]))


@dataclass(frozen=True)
class JsonState:
    """What one reply carries, in ArduPilot's frames and units (module docstring)."""

    timestamp_s: float
    gyro_frd_rad_s: tuple[float, float, float]
    accel_frd_m_s2: tuple[float, float, float]
    position_ned_m: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    velocity_ned_m_s: tuple[float, float, float]

    def encode(self) -> bytes:
        """json.dumps(..., separators=(",", ":")) of the state, formatted directly (floats by
        repr, as json does; 4x faster, it runs every physics frame)."""
        g, a, p, q, v = (
            self.gyro_frd_rad_s,
            self.accel_frd_m_s2,
            self.position_ned_m,
            self.q_ned_frd,
            self.velocity_ned_m_s,
        )
        r = float.__repr__
        return (
            f'\n{{"timestamp":{r(self.timestamp_s)},"imu":{{"gyro":[{r(g[0])},{r(g[1])},{r(g[2])}],'
            f'"accel_body":[{r(a[0])},{r(a[1])},{r(a[2])}]}},"position":[{r(p[0])},{r(p[1])},'
            f'{r(p[2])}],"quaternion":[{r(q[0])},{r(q[1])},{r(q[2])},{r(q[3])}],'
            f'"velocity":[{r(v[0])},{r(v[1])},{r(v[2])}]}}\n'
        ).encode()

    def encode_json(self) -> bytes:
        """The same through :mod:`json` (the reference the fast form is tested against)."""
        d = {
            "timestamp": self.timestamp_s,
            "imu": {"gyro": list(self.gyro_frd_rad_s), "accel_body": list(self.accel_frd_m_s2)},
            "position": list(self.position_ned_m),
            "quaternion": list(self.q_ned_frd),
            "velocity": list(self.velocity_ned_m_s),
        }
        return b"\n" + json.dumps(d, separators=(",", ":")).encode() + b"\n"


def _vec(obj: Any, key: str, n: int) -> tuple[float, ...]:
    v = obj.get(key) if isinstance(obj, dict) else None
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) for x in v)):
        raise JsonWireError(f"JSON state: '{key}' must be a list of {n} numbers, got {v!r}")
    return tuple(float(x) for x in v)


def decode_state(data: bytes) -> JsonState:
    """The last complete JSON line of a reply → JsonState (what ArduPilot reads from it)."""
    lines = [ln for ln in data.split(b"\n") if ln.strip()]
    if not lines:
        raise JsonWireError("JSON state: empty reply")
    try:
        d = json.loads(lines[-1])
    except ValueError as exc:
        raise JsonWireError(f"JSON state: not JSON ({exc})") from exc
    if not isinstance(d, dict) or not isinstance(d.get("timestamp"), (int, float)):
        raise JsonWireError("JSON state: no numeric 'timestamp'")
    imu = d.get("imu")
    # _vec checked each length, which mypy cannot see through tuple[float, ...].
    vecs: list[Any] = [
        _vec(imu, "gyro", 3),
        _vec(imu, "accel_body", 3),
        _vec(d, "position", 3),
        _vec(d, "quaternion", 4),
        _vec(d, "velocity", 3),
    ]
    return JsonState(float(d["timestamp"]), *vecs)


# ---------------------------------------------------------------------- our frames ↔ ArduPilot's
def state_of(t_s: float, gyro_B: Any, accel_B: Any, p_W: Any, q_WB: Any, v_W: Any) -> JsonState:
    """Our body-FLU rates and specific force, W position/velocity and q_WB → ArduPilot's frames."""
    return JsonState(
        float(t_s),
        C.flu_to_frd(gyro_B),
        C.flu_to_frd(accel_B),
        C.w_to_ned(p_W),
        C.q_wb_to_ned_frd(q_WB),
        C.w_to_ned(v_W),
    )


def ours_of(s: JsonState) -> dict[str, np.ndarray]:
    """The inverse of :func:`state_of`: gyro_B, accel_B (FLU), p_W, v_W, q_WB."""
    return {
        "gyro_B": np.array(C.frd_to_flu(s.gyro_frd_rad_s)),
        "accel_B": np.array(C.frd_to_flu(s.accel_frd_m_s2)),
        "p_W": np.array(C.ned_to_w(s.position_ned_m)),
        "v_W": np.array(C.ned_to_w(s.velocity_ned_m_s)),
        "q_WB": np.array(C.q_ned_frd_to_wb(s.q_ned_frd)),
    }


def euler_321_of(q_ned_frd: Any) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad of q NED ← FRD (ZYX), as ArduPilot's ATTITUDE reports them."""
    w, x, y, z = (float(v) for v in q_ned_frd)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw
