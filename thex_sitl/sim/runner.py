"""The in-process closed loop: :func:`run` flies a :class:`~thex_sitl.sim.spec.RunSpec`'s task
with its plant, sensors, (supervised) controller and injected faults, and returns the log and
metrics (:class:`~thex_sitl.sim.result.RunResult`).

One run is fully described by its spec; the same spec and seed give the same numbers bit for bit
(all randomness from one ``numpy.random.Generator`` per run, spawned from the seed).
"""

from __future__ import annotations

from thex_sitl.control.supervisor import SafetySupervisor
from thex_sitl.model.params import VehicleParams
from thex_sitl.sim.builders import load_inputs
from thex_sitl.sim.faults import FaultInjector, FaultSchedule
from thex_sitl.sim.loop import fly, frozen_heap
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.sides import ControllerSide, SimSide, Truth
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task
from thex_sitl.types import Command, Measurement


class SimPlant:
    """:class:`SimSide` as :func:`thex_sitl.sim.loop.fly` sees a plant, with the spec's faults
    injected into the measurements (``FaultInjector``) and the ground truth of every period."""

    ended: str | None = None

    def __init__(self, sim: SimSide, injector: FaultInjector | None = None) -> None:
        self.sim = sim
        self.inj = injector

    def reset(self) -> Measurement:
        return self.sim.meas

    def period(
        self, k: int, meas: Measurement
    ) -> tuple[int, Measurement, Truth, float | None, frozenset[str]]:
        missing: frozenset[str] = frozenset()
        if self.inj is not None:
            meas, missing = self.inj.apply(k * self.sim.dt_s, meas)
        return k, meas, self.sim.truth(), None, missing

    def step(self, command: Command, last: bool = False) -> Measurement | None:
        return self.sim.step(command.omega_rad_s)


def run(spec: RunSpec, params: VehicleParams | None = None, task: Task | None = None) -> RunResult:
    """Fly one task in-process and return the log and metrics."""
    params, task = load_inputs(spec, params, task)
    sim = SimSide(spec, params, task)
    ctl = ControllerSide(spec, params, task)
    schedule = FaultSchedule.of(spec.faults)
    inner = ctl.ctrl.controller if isinstance(ctl.ctrl, SafetySupervisor) else ctl.ctrl
    inj = (
        FaultInjector(schedule, sim.plant, inner, (params.ft_force_range_N, params.ft_torque_range_N_m))
        if schedule
        else None
    )
    with frozen_heap():
        fly(ctl, SimPlant(sim, inj))
    return ctl.result()
