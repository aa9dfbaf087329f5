"""What the controller writes into its flight record (``bridge.mavlink.record.EventLog``) while it flies:
the QP status and solve time of every step (in batches at most 0.1 s old, so a killed process
loses ~0.1 s of them), the supervisor's events, the Zenoh receivers' rejections, and the link
counters once a second. Rejected frames go in from the link itself (``EventLog.reject``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from bridge.mavlink import codec as C
from bridge.mavlink.record import EventLog
from bridge.zenoh import rx as zenoh_rx

QP_BATCH_MAX = 100  # steps per "qp" event
QP_BATCH_AGE_S = 0.1  # ... or at most this old
COUNTERS_PERIOD_S = 1.0


class FlightRecord:
    """``events`` may be None (no record): every method is then a no-op. ``counters`` gives the
    link's counters, ``supervisor`` the controller's supervisor events so far (a growing list,
    or None), ``receivers`` the Zenoh receivers whose rejections go in too."""

    def __init__(
        self,
        events: EventLog | None,
        counters: Callable[[], dict[str, Any]],
        supervisor: Callable[[], Any],
        receivers: Callable[[], list[Any]],
    ) -> None:
        self.events = events
        self._counters, self._supervisor, self._receivers = counters, supervisor, receivers
        self.qp_batch: list[tuple[int, int, int]] = []  # (step, status code, solve µs)
        self.t_flush = 0.0
        self.t_counters = 0.0
        self.sup_seen = 0

    def step(self, k: int, cmd: Any) -> None:
        if self.events is None:
            return
        info = cmd.info
        self.qp_batch.append((k, C.qp_status_code(info.status), round(info.solve_time_us)))
        if len(self.qp_batch) >= QP_BATCH_MAX or time.monotonic() >= self.t_flush:
            self.flush()

    def due(self, now: float) -> bool:
        return self.events is not None and now >= self.t_flush

    def flush(self) -> None:
        ev = self.events
        if ev is None:
            return
        if self.qp_batch:
            b = self.qp_batch
            ev.write("qp", k0=b[0][0], status=[x[1] for x in b], solve_us=[x[2] for x in b])
            self.qp_batch = []
        sup = self._supervisor()  # SafetySupervisor's (t, fault, state)
        if isinstance(sup, list) and len(sup) > self.sup_seen:
            for item in sup[self.sup_seen :]:
                ev.write("supervisor", event=list(item) if isinstance(item, tuple) else item)
            self.sup_seen = len(sup)
        zenoh_rx.record_receivers(ev, self._receivers())
        now = time.monotonic()
        self.t_flush = now + QP_BATCH_AGE_S
        if now >= self.t_counters:
            ev.write("counters", **self._counters(), **zenoh_rx.counters_field(self._receivers()))
            self.t_counters = now + COUNTERS_PERIOD_S
        ev.tick()

    def close(self, **stats: Any) -> None:
        """Flush, write the final ``stats`` (the link's counters + ``stats``), close."""
        ev = self.events
        if ev is None or ev.f.closed:
            return
        self.flush()
        ev.write("stats", **self._counters(), **stats, **zenoh_rx.counters_field(self._receivers()))
        ev.close()
