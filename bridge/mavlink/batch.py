"""The plant's telemetry datagram of a period, framed by one compiled call.

:func:`telemetry_batch` is the compiled form of :func:`bridge.mavlink.codec.truth_values` +
:func:`bridge.mavlink.codec.telemetry_values` (the same frames, bit for bit): the measurement's
arrays go to :func:`bridge.mavlink.fastcodec.pack_telemetry`, which converts, trims, frames and
checksums every stream due in one call, for :meth:`bridge.mavlink.link.Endpoint.send_many` (one
item, one datagram). A signing link takes :meth:`TelemetryBatch.items`, the ``struct`` path.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bridge.mavlink import fastcodec as F
from bridge.mavlink.codec import ALL_STREAMS, hot_layouts, telemetry_values, truth_values
from bridge.mavlink.hotpath import Batch, Layout
from thex_sitl.types import Measurement

_STREAM_KIND = {
    "SIM_GROUND_TRUTH": F.S_TRUTH,
    "HIGHRES_IMU": F.S_IMU,
    "ODOMETRY": F.S_ODOM,
    "ESC_STATUS": F.S_ESC,
    "FT_SAMPLE": F.S_FT,
    "LOCAL_POSITION_NED": F.S_LPOS,
    "ATTITUDE": F.S_ATT,
    "ATTITUDE_QUATERNION": F.S_ATTQ,
}


class _BatchTables:
    """The hot layouts of the thex dialect as the compiled batch kernel reads them."""

    _one: _BatchTables | None = None

    def __init__(self) -> None:
        from bridge.mavlink import dialect

        self.layouts = hot_layouts(dialect.load())
        self.tab = np.zeros((3, len(_STREAM_KIND)), np.int64)  # id, CRC_EXTRA, size per kind
        for name, kind in _STREAM_KIND.items():
            lay = self.layouts[name]
            self.tab[:, kind] = (lay.msg_id, lay.crc_extra, lay.size)
        self.streams: dict[tuple[Any, ...], np.ndarray] = {}

    @classmethod
    def get(cls) -> _BatchTables:
        if cls._one is None:
            cls._one = _BatchTables()
        return cls._one


_Z6 = np.zeros(6)


class TelemetryBatch(Batch):
    """One period's telemetry datagram, framed by one compiled call (:func:`bridge.mavlink.fastcodec.
    pack_telemetry`): SIM_GROUND_TRUTH first when ``truth`` is given, then the streams of
    ``names`` (:data:`ALL_STREAMS` members, in that order; other names are left out). The same
    frames as :func:`truth_values` + :func:`telemetry_values` through
    :class:`bridge.mavlink.hotpath.Encoder` (:meth:`items`, the path a signing link takes).
    ``truth``: ``(Truth, w_B)``, the plant's ground truth and body rates."""

    __slots__ = ("meas", "names", "origin_W", "t_us", "truth")

    def __init__(
        self,
        meas: Measurement,
        time_usec: int,
        names: Any = ALL_STREAMS,
        origin_W: Any = (0.0, 0.0, 0.0),
        truth: tuple[Any, Any] | None = None,
    ) -> None:
        self.meas, self.t_us, self.origin_W, self.truth = meas, time_usec, origin_W, truth
        self.names = names

    def items(self) -> list[tuple[Layout, tuple[Any, ...]]]:
        lays = _BatchTables.get().layouts
        out: list[tuple[str, tuple[Any, ...]]] = []
        if self.truth is not None:
            tr, w_B = self.truth
            out.append(
                truth_values(
                    self.t_us, tr.p_W, tr.v_W, tr.q_WB, w_B, tr.omega_rad_s, tr.wrench_C, tr.in_contact
                )
            )
        out += telemetry_values(self.meas, self.t_us, self.names, self.origin_W)
        return [(lays[n], v) for n, v in out]

    def pack(self, out: np.ndarray, seq: int, sysid: int, compid: int, ends: np.ndarray) -> int:
        tb = _BatchTables.get()
        truth = self.truth
        key = (truth is not None, *self.names)
        streams = tb.streams.get(key)
        if streams is None:
            kinds = ([F.S_TRUTH] if truth is not None else []) + [
                _STREAM_KIND[n] for n in self.names if n in ALL_STREAMS
            ]
            streams = tb.streams[key] = np.array(kinds, np.int64)
        m = self.meas
        flags = 0 if m.ft_S is None else 1
        if truth is not None:
            tr, w_B = truth
            flags |= 2 if tr.in_contact else 0
            targs = (tr.p_W, tr.v_W, tr.q_WB, w_B, tr.omega_rad_s, tr.wrench_C)
        else:
            targs = (m.p_W, m.v_W, m.q_WB, m.gyro_B, _Z6, _Z6)  # unused
        org = self.origin_W
        if type(org) is not np.ndarray:
            org = self.origin_W = _f8(org)
        args = (
            out,
            streams,
            tb.tab,
            self.t_us,
            m.p_W,
            org,
            m.v_W,
            m.q_WB,
            m.gyro_B,
            m.accel_B,
            m.omega_rad_s,
            _Z6 if m.ft_S is None else m.ft_S,
            *targs,
            flags,
            seq,
            sysid,
            compid,
            ends,
        )
        kernel: Any = F.pack_telemetry
        try:
            return int(kernel(*args))
        except TypeError:  # not all float64 arrays (lists, tuples, other dtypes): convert
            return int(
                kernel(
                    *[
                        _f8(a) if isinstance(a, list | tuple | np.ndarray) and i not in (0, 1, 2, 22) else a
                        for i, a in enumerate(args)
                    ]
                )
            )


def _f8(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def telemetry_batch(
    meas: Measurement,
    time_usec: int,
    names: Any = ALL_STREAMS,
    origin_W: Any = (0.0, 0.0, 0.0),
    truth: tuple[Any, Any] | None = None,
) -> TelemetryBatch:
    """The compiled form of ``[truth_values(...)] + telemetry_values(...)`` for
    :meth:`bridge.mavlink.link.Endpoint.send_many` (one item, one compiled call, one datagram)."""
    return TelemetryBatch(meas, time_usec, names, origin_W, truth)
