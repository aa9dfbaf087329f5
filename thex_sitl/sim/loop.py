"""The closed loop, once: :func:`fly` steps a controller on a plant, whatever the plant is.

The same function flies the in-process simulation (:class:`thex_sitl.sim.runner.SimPlant`), the
codec'd single-process loop (``bridge.loop.run_wire``), the MAVLink SITL, PX4, ArduPilot and the
controller's ``--shadow`` mode (``bridge.controller.plant``: a plant that sends nothing). The
controller is the same object in every loop; only the plant changes.

A plant, as the loop sees it (:class:`LoopPlant`):

- ``reset() -> Measurement``: the flight's first measurement (a link: after its hand-shake,
  mode and arming); the controller is reset from it.
- ``period(k, meas) -> (k, meas, truth, t_ref_s, missing) | None``: what control period ``k``
  steps on. A plant may move ``k`` on (a real-time autopilot skipped periods), change the
  measurement (injected faults), give the ground truth when it has one (else None: the log
  holds the estimates), the reference's time (None: ``k·dt``) and the channel groups that did
  not arrive. None: the flight is over (a stop was asked for, the autopilot ended it).
- ``step(command, last) -> Measurement | None``: fly the command for one period and return the
  next measurement (send, wait, resend, stall); ``last``: the flight's last command (send it, do
  not wait). None: the flight is over before its end (the plant's ``ended`` says why).
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol

from thex_sitl.types import Command, Measurement


class LoopController(Protocol):
    """The control half (``thex_sitl.sim.sides.ControllerSide``): controller, reference, log."""

    n: int

    def reset(self, meas: Measurement) -> None: ...

    def step(
        self,
        k: int,
        meas: Measurement,
        truth: Any,
        t_ref_s: float | None = None,
        missing: frozenset[str] = frozenset(),
    ) -> Command: ...


class LoopPlant(Protocol):
    """What :func:`fly` asks of a plant (module docstring)."""

    ended: str | None

    def reset(self) -> Measurement: ...

    def period(
        self, k: int, meas: Measurement
    ) -> tuple[int, Measurement, Any, float | None, frozenset[str]] | None: ...

    def step(self, command: Command, last: bool = False) -> Measurement | None: ...


def fly(controller: LoopController, plant: LoopPlant, steps: int | None = None) -> int:
    """Reset ``controller`` from the plant's first measurement, then one controller step per
    period until ``steps`` periods (default the controller's ``n``) are flown or the plant ends
    the flight. Returns the number of periods flown (the index past the last one stepped)."""
    n = controller.n if steps is None else min(steps, controller.n)
    meas = plant.reset()
    controller.reset(meas)
    k = 0
    while k < n:
        here = plant.period(k, meas)
        if here is None:
            break
        k, meas, truth, t_ref_s, missing = here
        if k >= n:
            break
        cmd = controller.step(k, meas, truth, t_ref_s=t_ref_s, missing=missing)
        k += 1
        nxt = plant.step(cmd, last=k >= n)
        if nxt is None:
            break
        meas = nxt
    return k


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep the objects that exist now out of the cyclic garbage collector while the loop runs
    (gc.freeze): its full collections, every few thousand periods, would traverse all of them
    (numba, numpy, the run's set-up) and cost ~6 % of the loop. Unfrozen afterwards, so garbage
    among them is collected as usual and nothing leaks across the runs of a campaign."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
