"""What the plant emulates of a PX4 autopilot's MAVLink conventions (docs/facts.md §9): the
custom_mode encoding of its modes, the base_mode bits that go with them, MAV_RESULT codes, a
small real parameter set and PX4's byte-wise parameter encoding."""

from __future__ import annotations

import math
import struct

# PX4 modes: custom_mode = main << 16 | sub << 24
MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD = 3, 4, 6
SUB_LOITER, SUB_LAND = 3, 6
MODE_HOLD = MAIN_AUTO << 16 | SUB_LOITER << 24  # 50593792
MODE_POSITION = MAIN_POSCTL << 16  # 196608
MODE_OFFBOARD = MAIN_OFFBOARD << 16  # 393216
MODE_LAND = MAIN_AUTO << 16 | SUB_LAND << 24
MODE_NAMES = {MODE_HOLD: "Hold", MODE_POSITION: "Position", MODE_OFFBOARD: "Offboard", MODE_LAND: "Land"}
# base_mode bits: 1 custom, 4 auto, 8 guided, 16 stabilize, 64 manual input, 128 armed
BASE_BITS = {
    MODE_HOLD: 1 | 4 | 8 | 16,
    MODE_LAND: 1 | 4 | 8 | 16,
    MODE_POSITION: 1 | 16 | 64,
    MODE_OFFBOARD: 1 | 16,
}
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMP_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 3, 4

INT32, REAL32 = 6, 9  # MAV_PARAM_TYPE


def default_params(omega_max: float, c_f: float) -> dict[str, tuple[float, int]]:
    p: dict[str, tuple[float, int]] = {
        "COM_OF_LOSS_T": (1.0, REAL32),
        "COM_OBL_RC_ACT": (0, INT32),
        "COM_RC_IN_MODE": (1, INT32),
        "IMU_INTEG_RATE": (250, INT32),
        "MAV_SYS_ID": (1, INT32),
        "MAV_COMP_ID": (1, INT32),
        "MAV_TYPE": (13, INT32),
        "CA_AIRFRAME": (0, INT32),
        "CA_ROTOR_COUNT": (6, INT32),
        "MPC_XY_P": (1.0, REAL32),
        "MPC_Z_P": (1.0, REAL32),
        "MPC_LAND_SPEED": (0.7, REAL32),
        "SYS_HITL": (0, INT32),
        "THEX_OMEGA_MAX": (omega_max, REAL32),
    }
    for i in range(6):  # PX4 actuator model: thrust = CT u², u = ω/ω_max  ⇒  CT = c_f ω_max²
        p[f"CA_ROTOR{i}_CT"] = (c_f * omega_max**2, REAL32)
    return p


# What a PARAM_SET may write: PX4's min/max or enum values where PX4 has them (COM_OF_LOSS_T
# 0-60 s, COM_OBL_RC_ACT 0-7, IMU_INTEG_RATE's four rates, ids 1-250, ...), sanity bounds for the
# rest; anything else (NaN, inf, out of range) is refused, the current value echoed
# (docs/facts.md §9). (low, high) inclusive, or the set of allowed values.
PARAM_LIMITS: dict[str, tuple[float, float] | frozenset[int]] = {
    "COM_OF_LOSS_T": (0.0, 60.0),
    "COM_OBL_RC_ACT": frozenset(range(8)),
    "COM_RC_IN_MODE": frozenset(range(5)),
    "IMU_INTEG_RATE": frozenset((100, 200, 250, 400)),
    "MAV_SYS_ID": (1, 250),
    "MAV_COMP_ID": (1, 250),
    "MAV_TYPE": (0, 46),
    "CA_AIRFRAME": (0, 20),
    "CA_ROTOR_COUNT": (0, 12),
    "MPC_XY_P": (0.0, 2.0),
    "MPC_Z_P": (0.0, 1.5),
    "MPC_LAND_SPEED": (0.1, 5.0),
    "SYS_HITL": (-1, 2),
    "THEX_OMEGA_MAX": (1.0, 1e4),
    **{f"CA_ROTOR{i}_CT": (0.0, 100.0) for i in range(6)},
}


def param_allowed(name: str, value: float) -> bool:
    """Whether ``value`` (decoded) is finite and inside ``PARAM_LIMITS[name]``."""
    if not math.isfinite(value):
        return False
    lim = PARAM_LIMITS.get(name)
    if lim is None:
        return True
    if isinstance(lim, frozenset):
        return value in lim
    return lim[0] <= value <= lim[1]


def encode_param(value: float, ptype: int) -> float:
    """PX4 byte-wise encoding: integers travel as their bytes in the float field."""
    if ptype == INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_param(value: float, ptype: int) -> float:
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)
