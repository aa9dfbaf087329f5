"""Well-formed but hostile MAVLink frames (hypothesis strategies) for the semantic fuzz of the
plant (as a ground station on its GCS link) and of the controller (on its autopilot link).

Every frame parses and passes the link (valid CRC, MAVLink 2); what is hostile is its values:
NaN, ±inf, extremes of float32, negative, out of enum, unknown ids. Each plant frame is built
so that a PX4 would refuse it (none is a valid arm, disarm, mode change, rate change or
parameter write: those would change the flight legitimately), so the plant must refuse every
one with one ``reject`` record and the flight must stay the undisturbed one. Controller frames
are either from the autopilot's own ids but of kinds the controller does not act on in flight
(acks of other commands, STATUSTEXT, a HEARTBEAT of MAV_AUTOPILOT_INVALID, telemetry it does
not use) or telemetry it uses from another system's ids (refused by its peer lock).
"""

from __future__ import annotations

import math
import struct
from typing import Any

from hypothesis import strategies as st

from bridge.plant.node import STREAM_IDS
from bridge.plant.px4_conventions import PARAM_LIMITS, default_params

NAN, INF = math.nan, math.inf
F32_MAX = 3.4028234663852886e38
SPECIALS = [NAN, INF, -INF, F32_MAX, -F32_MAX, 1e30, -1e30, -1e9, 1e9, 2.0**31, -(2.0**31) - 512]
HANDLED_COMMANDS = {400, 176, 511, 510, 512, 520, 410}
GCS = (255, 190)
PLANT = (1, 1)


def f32(x: float) -> float:
    """x as the wire carries it (float32), so the check sees the value the frame holds."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0]) if math.isfinite(x) else x


def _floats(**kw: Any) -> st.SearchStrategy[float]:
    return st.floats(width=32, allow_nan=False, allow_infinity=False, **kw)


special = st.sampled_from(SPECIALS)
any_float = st.one_of(special, st.floats(width=32))
# ARM_DISARM: PX4 rounds param1; only 0 and 1 are actions. Outside (-0.5, 1.5) or not finite.
bad_arm = st.one_of(special, _floats(min_value=1.5), _floats(max_value=-0.5))
# a mode field PX4 casts to uint8: not finite or outside (-1, 256)
bad_u8 = st.one_of(special, _floats(min_value=256.0), _floats(max_value=-1.0))
streams = set(STREAM_IDS) | {0, 148}
bad_msg_id = st.one_of(
    special, _floats(max_value=-0.75), st.integers(1, 2**24).filter(lambda i: i not in streams).map(float)
)
# an interval: not finite, or negative other than -1
bad_interval = st.one_of(st.sampled_from([NAN, INF, -INF, -F32_MAX]), _floats(max_value=-1.5))
unknown_main = st.sampled_from([0, 1, 2, 5, *range(7, 256)])
unknown_auto_sub = st.integers(0, 255).filter(lambda s: s not in (3, 6))


@st.composite
def bad_mode(draw: Any) -> tuple[float, float, float]:
    """(base, main, sub) of a DO_SET_MODE a PX4 refuses or this plant does not emulate."""
    kind = draw(st.integers(0, 4))
    base = float(draw(st.integers(0, 127)) * 2 + 1)  # custom-mode bit set
    if kind == 0:
        return draw(bad_u8), draw(any_float), draw(any_float)
    if kind == 1:
        return base, draw(bad_u8), draw(any_float)
    if kind == 2:
        return base, 4.0, draw(st.one_of(bad_u8, unknown_auto_sub.map(float)))
    if kind == 3:
        return base, float(draw(unknown_main)), draw(_floats(min_value=0.0, max_value=255.0))
    return float(draw(st.integers(0, 127)) * 2), draw(any_float), draw(any_float)  # no custom bit


def _cmd(d: Any, as_int: bool, command: int, p: list[float]) -> Any:
    p = [*p, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    if as_int:
        x = int(p[4]) if math.isfinite(p[4]) and abs(p[4]) < 2**31 else 0
        y = int(p[5]) if math.isfinite(p[5]) and abs(p[5]) < 2**31 else 0
        return d.MAVLink_command_int_message(*PLANT, 0, command, 0, 0, *p[:4], x, y, p[6])
    return d.MAVLink_command_long_message(*PLANT, command, 0, *p)


def _int_bits(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


@st.composite
def bad_param_set(draw: Any, d: Any) -> Any:
    kinds = default_params(1000.0, 1e-5)
    name = draw(st.sampled_from(sorted(PARAM_LIMITS)))
    ptype = kinds[name][1]
    lim = PARAM_LIMITS[name]
    if draw(st.integers(0, 9)) == 0:  # a name the plant does not have
        unknown = draw(st.text("ABCDEFGHIJKLMNOPQRSTUVWXYZ_0123456789", min_size=1, max_size=16))
        if unknown not in kinds:
            return d.MAVLink_param_set_message(*PLANT, unknown.encode(), draw(any_float), 9)
    if ptype == 6:  # INT32, byte-wise: an integer outside the allowed set / range
        if isinstance(lim, frozenset):
            i = draw(st.integers(-(2**31), 2**31 - 1).filter(lambda v: v not in lim))
        else:
            i = draw(
                st.one_of(st.integers(-(2**31), int(lim[0]) - 1), st.integers(int(lim[1]) + 1, 2**31 - 1))
            )
        return d.MAVLink_param_set_message(*PLANT, name.encode(), _int_bits(i), ptype)
    assert not isinstance(lim, frozenset)
    lo, hi = lim
    v = draw(
        st.one_of(
            st.sampled_from([NAN, INF, -INF]),
            _floats(max_value=f32(lo)).filter(lambda x: f32(x) < lo),
            _floats(min_value=f32(hi)).filter(lambda x: f32(x) > hi),
        )
    )
    return d.MAVLink_param_set_message(*PLANT, name.encode(), v, ptype)


@st.composite
def plant_frame(draw: Any, d: Any) -> tuple[str, Any]:
    """(kind, message) that the plant must refuse; each kind is one handled message id (or
    command) with hostile fields."""
    as_int = draw(st.booleans())
    kind = draw(
        st.sampled_from(
            [
                "arm",
                "mode",
                "set_interval",
                "get_interval",
                "request",
                "unknown_command",
                "param_set",
                "set_mode_msg",
                "setpoint",
            ]
        )
    )
    if kind == "arm":
        return kind, _cmd(d, as_int, 400, [draw(bad_arm), *draw(st.lists(any_float, min_size=6, max_size=6))])
    if kind == "mode":
        return kind, _cmd(d, as_int, 176, list(draw(bad_mode())))
    if kind == "set_interval":
        if draw(st.booleans()):
            return kind, _cmd(d, as_int, 511, [draw(bad_msg_id), draw(any_float)])
        mid = float(draw(st.sampled_from(sorted(STREAM_IDS))))
        return kind, _cmd(d, as_int, 511, [mid, draw(bad_interval)])
    if kind == "get_interval":
        return kind, _cmd(d, as_int, 510, [draw(bad_msg_id)])
    if kind == "request":
        return kind, _cmd(d, as_int, 512, [draw(bad_msg_id), *draw(st.lists(any_float, max_size=6))])
    if kind == "unknown_command":
        c = draw(st.integers(0, 65535).filter(lambda c: c not in HANDLED_COMMANDS))
        return kind, _cmd(d, as_int, c, draw(st.lists(any_float, min_size=7, max_size=7)))
    if kind == "param_set":
        return kind, draw(bad_param_set(d))
    if kind == "set_mode_msg":
        base, main, sub = draw(bad_mode())
        if not all(math.isfinite(x) and 0 <= x < 256 for x in (base, main, sub)):
            base = float(draw(st.integers(0, 127)) * 2)  # no custom bit: refused
            main = sub = float(draw(st.integers(0, 255)))
        cm = int(main) << 16 | int(sub) << 24 | draw(st.integers(0, 0xFFFF))
        return kind, d.MAVLink_set_mode_message(1, int(base), cm)
    omega = draw(
        st.lists(st.one_of(special, _floats(min_value=0.0, max_value=2000.0)), min_size=6, max_size=6)
    )
    if all(math.isfinite(w) and 0.0 <= w <= 2000.0 for w in omega):
        omega[draw(st.integers(0, 5))] = draw(st.sampled_from([NAN, INF, -INF, -1.0, 1e9]))
    return kind, d.MAVLink_propeller_speed_setpoint_message(
        draw(st.integers(0, 2**64 - 1)),
        draw(st.integers(0, 2**32 - 1)),
        omega,
        draw(st.sampled_from([0, 1])),
        draw(st.integers(0, 255)),
        draw(st.integers(0, 255)),
        draw(st.integers(0, 255)),
    )


@st.composite
def controller_frame(draw: Any, d: Any) -> tuple[tuple[int, int], str, Any]:
    """(sender ids, kind, message) for the controller's autopilot link."""
    kind = draw(
        st.sampled_from(
            [
                "ack",
                "statustext",
                "heartbeat_invalid",
                "attitude",
                "local_position",
                "foreign_imu",
                "foreign_odometry",
                "foreign_heartbeat",
                "foreign_ft",
            ]
        )
    )
    f = lambda n: draw(st.lists(any_float, min_size=n, max_size=n))  # noqa: E731
    u = lambda bits: draw(st.integers(0, 2**bits - 1))  # noqa: E731
    if kind == "ack":  # of a command the controller is not waiting for
        c = draw(st.integers(0, 65535).filter(lambda c: c not in (176, 400)))
        return (
            PLANT,
            kind,
            d.MAVLink_command_ack_message(c, u(8), u(8), draw(st.integers(-(2**31), 2**31 - 1)), u(8), u(8)),
        )
    if kind == "statustext":
        return PLANT, kind, d.MAVLink_statustext_message(u(8), draw(st.binary(max_size=50)))
    if kind == "heartbeat_invalid":  # MAV_AUTOPILOT_INVALID: not an autopilot's word
        return PLANT, kind, d.MAVLink_heartbeat_message(u(8), 8, u(8), u(32), u(8), u(8))
    if kind == "attitude":
        return PLANT, kind, d.MAVLink_attitude_quaternion_message(u(32), *f(7), f(4))
    if kind == "local_position":
        return PLANT, kind, d.MAVLink_local_position_ned_message(u(32), *f(6))
    if kind == "foreign_imu":
        return GCS, kind, d.MAVLink_highres_imu_message(u(64), *f(13), u(16), u(8))
    if kind == "foreign_odometry":
        return (
            GCS,
            kind,
            d.MAVLink_odometry_message(
                u(64), u(8), u(8), *f(3), f(4), *f(6), f(21), f(21), u(8), u(8), draw(st.integers(-128, 127))
            ),
        )
    if kind == "foreign_heartbeat":
        return GCS, kind, d.MAVLink_heartbeat_message(13, 12, u(8), u(32), u(8), 3)
    return GCS, kind, d.MAVLink_ft_sample_message(u(64), f(3), f(3), u(8), u(8))
