"""The two halves of the core's closed loop across processes, and the codec'd single-process loop.

The halves live in the core (:class:`thex_sitl.sim.runner.SimSide`: plant + sensors + the
sensors' random stream, owned by the plant process; :class:`~thex_sitl.sim.runner.ControllerSide`:
the controller + its model-error stream + the run's log, owned by the controller process), so a
SITL run computes what ``simulate`` computes. :func:`run_wire` runs both halves in one process,
passing every measurement, ground-truth sample and command through the MAVLink codec (float32):
that is exactly what a lockstep SITL computes, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from thex_sitl.model.params import VehicleParams
from thex_sitl.sim.builders import load_inputs, n_steps, spawn_rngs
from thex_sitl.sim.loop import fly
from thex_sitl.sim.metrics import metrics_of
from thex_sitl.sim.result import RunResult
from thex_sitl.sim.sides import ControllerSide, SimSide, Truth
from thex_sitl.sim.spec import RunSpec
from thex_sitl.sim.task import Task
from thex_sitl.types import Command, Measurement

__all__ = [
    "ControllerSide",
    "SimSide",
    "Truth",
    "fly",
    "metrics_of",
    "n_steps",
    "run_wire",
    "spawn_rngs",
    "truth_of",
]


def run_wire(
    spec: RunSpec,
    codec: bool = True,
    params: VehicleParams | None = None,
    task: Task | None = None,
    ft_wire: Callable[[Any], tuple[float, ...]] | None = None,
) -> RunResult:
    """Both halves in one process; with ``codec`` every value crosses the MAVLink codec (float32,
    packed and parsed), which is what a lockstep SITL computes. ``ft_wire``: the FT samples
    take this path instead of FT_SAMPLE (float64 as on Zenoh; e.g. an RDT round trip, what
    ``plant --ft netft`` → ``ft-node`` → ``controller --ft zenoh`` computes)."""
    from bridge.mavlink import codec as C
    from bridge.mavlink import dialect

    params, task = load_inputs(spec, params, task)
    sim = SimSide(spec, params, task)
    ctl = ControllerSide(spec, params, task)
    d = dialect.load()
    tx = d.MAVLink(None, 1, 1)
    rx = d.MAVLink(None, 1, 1)
    x0, y0, z0 = (float(x) for x in sim.plant.state.p_W)
    tel = C.Telemetry(origin_W=(x0, y0, z0))  # positions local to the spawn point, as PX4's

    def wire(msg: Any) -> Any:
        return rx.parse_buffer(msg.pack(tx))[0]

    def sample() -> tuple[Measurement, Truth]:
        tr = sim.truth()
        if not codec:
            return sim.meas, tr
        t_us = C.usec(sim.meas.t_s)
        tel.update(
            wire(
                C.truth_message(
                    d,
                    t_us,
                    tr.p_W,
                    tr.v_W,
                    tr.q_WB,
                    sim.plant.state.w_B,
                    tr.omega_rad_s,
                    tr.wrench_C,
                    tr.in_contact,
                )
            )
        )
        msgs = C.telemetry_messages(d, sim.meas, t_us, C.CONTROL_STREAMS, tel.origin_W)
        for name in C.CONTROL_STREAMS:
            m = msgs.get(name)
            for one in m if isinstance(m, list) else ([m] if m is not None else []):
                tel.update(wire(one))
        if ft_wire is not None and sim.meas.ft_S is not None:
            tel.set_ft(t_us, ft_wire(sim.meas.ft_S))
        return tel.measurement(), truth_of(tel)

    class WirePlant:
        """The simulated half behind the codec, as :func:`fly` sees a plant."""

        ended: str | None = None
        truth: Truth | None = None
        seq = 0  # the setpoint's: k + 1 of the period stepped
        t_usec = 0  # ... and the time of the measurement it was computed from

        def reset(self) -> Measurement:
            meas, self.truth = sample()
            return meas

        def period(
            self, k: int, meas: Measurement
        ) -> tuple[int, Measurement, Truth | None, float | None, frozenset[str]]:
            self.seq, self.t_usec = k + 1, C.usec(meas.t_s)
            return k, meas, self.truth, None, frozenset()

        def step(self, command: Command, last: bool = False) -> Measurement | None:
            omega = command.omega_rad_s
            if codec:
                omega = C.omega_from_setpoint(
                    wire(C.setpoint_message(d, command, omega, self.seq, self.t_usec))
                )
            sim.step(omega)
            meas, self.truth = sample()
            return meas

    plant = WirePlant()
    fly(ctl, plant)
    return ctl.result()


def truth_of(tel: Any) -> Truth:
    t = tel.truth
    return Truth(
        tel.truth_usec * 1e-6,
        np.array(t["p_W"]),
        np.array(t["v_W"]),
        np.array(t["q_WB"]),
        np.array(t["omega_rad_s"]),
        np.array(t["wrench_C"]),
        bool(t["in_contact"]),
    )
