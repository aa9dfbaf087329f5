"""Where a loop's wall time goes: a few ``time.perf_counter_ns`` marks per period, always on.

``split.mark(CATEGORY)`` charges the time since the previous mark to CATEGORY, so the categories
add up to the wall time between the first and the last mark. A mark costs ~0.1 µs (one clock read
and an integer add); the SITL loop places about ten per period, well under 1 % of a period.

Categories: ``compute`` (the controller's step, or the plant's step + sensors), ``codec``
(framing, CRC, signing, parsing, message bookkeeping of the link), ``syscalls`` (sendto,
recvfrom: on loopback a send also wakes the receiver, and when the scheduler runs the woken
process on the sender's CPU the sender's send lasts until it is preempted back), ``waiting``
(blocked in select for the peer) and ``other`` (the node's per-period Python bookkeeping).
"""

from __future__ import annotations

import time

CATEGORIES = ("compute", "codec", "syscalls", "waiting", "other")
_now = time.perf_counter_ns


class PeriodSplit:
    """Nanoseconds per category since :meth:`start` (or creation)."""

    __slots__ = ("ns", "t")

    def __init__(self) -> None:
        self.ns: dict[str, int] = dict.fromkeys(CATEGORIES, 0)
        self.t = _now()

    def start(self) -> None:
        """Forget what was counted (e.g. the set-up before a flight) and count from now."""
        for k in self.ns:
            self.ns[k] = 0
        self.t = _now()

    def mark(self, category: str) -> None:
        now = _now()
        self.ns[category] += now - self.t
        self.t = now

    def snapshot(self) -> dict[str, int]:
        """The counts so far (e.g. at a period's start, to leave out what follows the last)."""
        return dict(self.ns)

    def per_period_us(self, periods: int, ns: dict[str, int] | None = None) -> dict[str, float]:
        n = max(periods, 1)
        return {k: v / n / 1e3 for k, v in (self.ns if ns is None else ns).items()}

    def summary(self, periods: int, ns: dict[str, int] | None = None) -> str:
        """One line: mean µs per period for each category and their total (of ``ns``, a
        :meth:`snapshot`, if given)."""
        us = self.per_period_us(periods, ns)
        parts = ", ".join(f"{k} {v:.1f}" for k, v in us.items())
        return f"per-period split (µs, mean of {periods}): {parts}; total {sum(us.values()):.1f}"
