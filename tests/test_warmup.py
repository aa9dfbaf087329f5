"""After warm_up, nothing is compiled in flight: a real-time loop never stalls on numba."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import thex_sitl
from thex_sitl import warmup
from thex_sitl.sim.faults import FAULT_KINDS, Fault
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec

# One fault of each kind (the parameters each needs), active for 5 ms.
_PARAMS = {
    "drop": {"group": "imu"},
    "nan": {"field": "accel_B"},
    "inf": {"field": "ft_S"},
    "out_of_range": {"field": "p_W", "value": 1.0e3},
    "overweight": {"factor": 1.1},
    "solver_slow": {"solve_time_us": 5000.0},
}


def test_kernel_modules_are_all_listed() -> None:
    from numba.core.registry import CPUDispatcher

    found = set()
    for info in pkgutil.walk_packages(thex_sitl.__path__, "thex_sitl."):
        mod = importlib.import_module(info.name)
        if any(isinstance(v, CPUDispatcher) and v.__module__ == info.name for v in vars(mod).values()):
            found.add(info.name)
    assert found == set(warmup.KERNEL_MODULES)


@pytest.mark.slow
def test_no_kernel_compiles_in_flight_after_warm_up() -> None:
    warmup.warm_up()
    before = warmup.compiled_signatures()
    for kind in FAULT_KINDS:
        faults = (Fault(0.004, 0.009, kind, _PARAMS.get(kind, {})),)
        for level in ("acc", "jerk"):
            run(RunSpec(task="constrained", level=level, noise="ft", duration_s=0.012, faults=faults))
    for level in ("acc", "jerk"):  # through contact making (t ≈ 4 s) and on the wall
        r = run(RunSpec(task="push-and-slide", level=level, noise="imu", duration_s=4.5))
        assert r.log.ctrl_contact.any()
    after = warmup.compiled_signatures()
    grew = {k: (before[k], after[k]) for k in after if after[k] != before[k]}
    assert not grew, f"compiled in flight after warm_up: {grew}"
