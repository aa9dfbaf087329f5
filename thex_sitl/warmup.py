"""Load (on a new machine: compile) every numba kernel before a loop with a clock starts.

numba compiles a kernel on its first call and caches the machine code beside the source
(``__pycache__``); a later process loads it from there in milliseconds. A kernel first called
in flight would stall that control period by the compile time (seconds on a new machine) — a
lost wall, a failed QP or a NaN sample must not be the moment a fallback path is compiled. So the
processes that keep a clock (the plant and controller nodes, the PX4 simulator) call
:func:`warm_up` before their loop starts, and the test session calls it once before it spawns
them. tests/test_warmup.py checks that after it a flight through every fault kind compiles
nothing.
"""

from __future__ import annotations

import importlib
import time

from numba.core.registry import CPUDispatcher

# Every module that defines kernels (tests/test_warmup.py checks none is missing).
KERNEL_MODULES = (
    "thex_sitl.model.contact",
    "thex_sitl.control.kernels",
    "thex_sitl.control.qp_build",
    "thex_sitl.control.solvers",
    "thex_sitl.control.reference",
    "thex_sitl.control.supervisor_checks",
    "thex_sitl.sim.plant_kernels",
    "thex_sitl.sim.sensor_kernels",
    "thex_sitl.sim.runlog",
)

_done = False


def warm_up() -> float:
    """Run every kernel once with the argument types of flight; returns the seconds spent
    (about 1 s with a warm cache; once per process, later calls return 0)."""
    global _done
    if _done:
        return 0.0
    t0 = time.perf_counter()
    from thex_sitl.sim.faults import Fault
    from thex_sitl.sim.runner import run
    from thex_sitl.sim.spec import RunSpec

    # Nominal paths of both levels, in and out of contact, with noise (the sensors' noisy path)
    # and first-order motors; then the supervisor's fault paths (rejected samples, held and
    # predicted measurements, the output guard) and the controllers' fallbacks.
    faults = (
        Fault(0.002, 0.004, "nan", {"field": "gyro_B"}),
        Fault(0.004, 0.006, "out_of_range", {"field": "omega_rad_s", "value": 1.0e4}),
        Fault(0.006, 0.008, "drop", {"group": "pose"}),
        Fault(0.008, 0.010, "solver_failure"),
    )
    for level in ("acc", "jerk"):
        run(
            RunSpec(
                task="constrained",
                level=level,
                noise="imu",
                motors="first_order",
                duration_s=0.012,
                faults=faults,
            )
        )
        run(RunSpec(task="push-and-slide", level=level, noise="ft", duration_s=0.003, supervised=False))
    _warm_leftovers()
    _done = True
    return time.perf_counter() - t0


def _warm_leftovers() -> None:
    """Kernels no short flight reaches (contact-only and API-level entry points)."""
    import numpy as np

    from thex_sitl.model import contact
    from thex_sitl.model.environment import ContactParams, ContactType
    from thex_sitl.model.params import default_vehicle
    from thex_sitl.sim import plant_kernels as pk
    from thex_sitl.sim.plant import Plant, contact_law
    from thex_sitl.sim.task import load_task

    task = load_task("constrained")
    assert task.wall is not None  # the constrained task has one
    for ct in ContactType:
        cp = ContactParams(contact_type=ct)
        xi = np.zeros(len(ct.selected))
        contact.gamma_inverse_checked(contact.gamma(xi, cp), cp)
        contact.gamma_jacobian(xi, cp)
    contact.gamma_inverse_normal_checked(1.0, 0.5)
    params = default_vehicle()
    contact_law(params, task.wall)(1e-3, 0.0, 0.0, 0.0)
    plant = Plant(params, wall=task.wall)
    plant.step_omega2(np.full(6, 1.0e5))
    x, u = np.zeros(13), np.zeros(6)
    x[6] = 1.0
    consts = plant._consts  # the raw kernels' constants (same module family)
    pk.rhs(x, u, consts, np.empty(13))
    pk.integrate(x.copy(), u, consts, 1)


def kernels() -> dict[str, CPUDispatcher]:
    """Every numba kernel of the package, by qualified name."""
    out: dict[str, CPUDispatcher] = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                out[f"{name}.{attr}"] = obj
    return out


def compiled_signatures() -> dict[str, int]:
    """Number of compiled (or cache-loaded) signatures of every kernel in this process. Kernels
    only called from other kernels are compiled into their callers and may show 0."""
    return {name: len(k.signatures) for name, k in kernels().items()}
