"""In-process fault injection for the closed loop (:func:`thex_sitl.sim.runner.run`).

A :class:`FaultSchedule` is a tuple of :class:`Fault` (t_start_s, t_end_s, kind, params), active
for t_start ≤ t < t_end (t = k·dt of the control period). :class:`FaultInjector` applies it each
period between the sensors and the controller, and to the plant and the QP solver:

=================== ========================================= ======================================
kind                params                                    effect
=================== ========================================= ======================================
``drop``            group: pose | imu | ft | esc              the group does not arrive: named in
                                                              ``missing``, its fields repeat the
                                                              last delivered values (ft: None)
``nan`` / ``inf``   field (Measurement name), index (opt.)    that field (or one entry) is NaN/+Inf
``out_of_range``    field, value, index (opt.)                that field (or one entry) = value
``timestamp_back``  by_s (default 5 dt)                       t_s − by_s
``timestamp_repeat``                                          t_s of the previous sample
``timestamp_jump``  by_s (default 10 s)                       t_s + by_s
``ft_saturation``   axis (default 0)                          that FT axis reads +range (clipped)
``remove_wall``                                               plant.set_wall(None) at t_start,
                                                              restored at t_end if finite
``solver_failure``  status (default "infeasible")             the QP solver returns no solution
``solver_slow``     solve_time_us                             the solver reports this solve time
``overweight``      factor                                    the plant's mass (and inertia) ×
                                                              factor for the whole run
=================== ========================================= ======================================
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from thex_sitl.control.qp import QpProblem
from thex_sitl.control.solvers import QpSolver
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.types import Measurement, SolveInfo

FAULT_KINDS = (
    "drop",
    "nan",
    "inf",
    "out_of_range",
    "timestamp_back",
    "timestamp_repeat",
    "timestamp_jump",
    "ft_saturation",
    "remove_wall",
    "solver_failure",
    "solver_slow",
    "overweight",
)
GROUP_FIELDS = {
    "pose": ("p_W", "v_W", "q_WB"),
    "imu": ("gyro_B", "accel_B"),
    "ft": ("ft_S",),
    "esc": ("omega_rad_s",),
}
MEAS_FIELDS = ("p_W", "v_W", "q_WB", "gyro_B", "accel_B", "omega_rad_s", "ft_S", "wdot_B")


@dataclass(frozen=True)
class Fault:
    """One fault, active for t_start_s ≤ t < t_end_s (s)."""

    t_start_s: float
    t_end_s: float
    kind: str
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}; got {self.kind!r}")
        if not self.t_end_s > self.t_start_s:
            raise ValueError(f"fault {self.kind}: t_end_s must be > t_start_s")
        if self.kind == "drop" and self.params.get("group") not in GROUP_FIELDS:
            raise ValueError(f"drop: params['group'] must be one of {', '.join(GROUP_FIELDS)}")
        if self.kind in ("nan", "inf", "out_of_range") and self.params.get("field") not in MEAS_FIELDS:
            raise ValueError(f"{self.kind}: params['field'] must be one of {', '.join(MEAS_FIELDS)}")
        if self.kind == "overweight" and not float(self.params.get("factor", 0.0)) > 0.0:
            raise ValueError("overweight: params['factor'] must be > 0")

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_end_s


FaultLike = Fault | tuple[float, float, str, dict[str, Any]] | tuple[float, float, str]


@dataclass(frozen=True)
class FaultSchedule:
    """An ordered set of faults."""

    faults: tuple[Fault, ...] = ()

    @staticmethod
    def of(items: Iterable[FaultLike] | FaultSchedule) -> FaultSchedule:
        """From Fault objects or (t_start, t_end, kind[, params]) tuples."""
        if isinstance(items, FaultSchedule):
            return items
        out = []
        for it in items:
            if isinstance(it, Fault):
                out.append(it)
            else:
                t0, t1, kind, *rest = it
                out.append(Fault(float(t0), float(t1), str(kind), dict(rest[0]) if rest else {}))
        return FaultSchedule(tuple(out))

    def __bool__(self) -> bool:
        return bool(self.faults)

    def of_kind(self, kind: str) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.kind == kind)

    def plant_params(self, params: VehicleParams) -> VehicleParams:
        """The plant's parameters with every ``overweight`` factor applied (mass and inertia)."""
        factor = math.prod(float(f.params["factor"]) for f in self.of_kind("overweight"))
        if factor == 1.0:
            return params
        return params.scaled(factor, np.full(3, factor))


class FaultySolver:
    """Wraps a QP solver; fails or reports a long solve while the injector says so."""

    def __init__(self, inner: QpSolver) -> None:
        self.inner = inner
        self.name = f"faulty({inner.name})"
        self.fail_status: str | None = None
        self.slow_us: float | None = None
        self.injected = 0

    def solve(self, problem: QpProblem) -> tuple[Array | None, SolveInfo]:
        if self.fail_status is not None:
            self.injected += 1
            return None, SolveInfo(self.fail_status, 0, math.inf, 0.0)
        u, info = self.inner.solve(problem)
        if self.slow_us is not None:
            self.injected += 1
            info = replace(info, solve_time_us=self.slow_us)
        return u, info


class FaultInjector:
    """Applies a schedule each period: ``apply(t, meas) -> (meas, missing)``.

    ``plant``: anything with ``wall`` and ``set_wall`` (for ``remove_wall``); ``controller``: the
    QP controller whose ``solver`` is wrapped (for ``solver_*``). Counts what it injected in
    ``injected`` (kind → periods) so a test can check the supervisor saw every injection.
    """

    def __init__(
        self,
        schedule: FaultSchedule,
        plant: Any = None,
        controller: Any = None,
        ft_range: tuple[float, float] = (100.0, 10.0),
    ) -> None:
        self.schedule = schedule
        self.plant = plant
        self._wall = getattr(plant, "wall", None)
        self._wall_removed = False
        self.solver: FaultySolver | None = None
        if controller is not None and (schedule.of_kind("solver_failure") or schedule.of_kind("solver_slow")):
            self.solver = FaultySolver(controller.solver)
            controller.solver = self.solver
        self._ft_range = ft_range
        self._last: Measurement | None = None  # last delivered measurement
        self.injected: dict[str, int] = {}

    def _count(self, kind: str) -> None:
        self.injected[kind] = self.injected.get(kind, 0) + 1

    def apply(self, t_s: float, meas: Measurement) -> tuple[Measurement, frozenset[str]]:
        missing: set[str] = set()
        changes: dict[str, Any] = {}
        wall_off = False
        fail: str | None = None
        slow: float | None = None
        for f in self.schedule.faults:
            if not f.active(t_s):
                continue
            k, prm = f.kind, f.params
            if k == "overweight":
                continue
            self._count(k)
            if k == "drop":
                g = prm["group"]
                missing.add(g)
                for name in GROUP_FIELDS[g]:
                    prev = None if self._last is None else getattr(self._last, name)
                    changes[name] = None if g == "ft" else (prev if prev is not None else getattr(meas, name))
            elif k in ("nan", "inf", "out_of_range"):
                name = prm["field"]
                x = changes.get(name, getattr(meas, name))
                x = np.zeros(6 if name == "ft_S" else 3) if x is None else np.array(x, dtype=float)
                v = math.nan if k == "nan" else math.inf if k == "inf" else float(prm["value"])
                if "index" in prm:
                    x[int(prm["index"])] = v
                else:
                    x[:] = v
                changes[name] = x
            elif k == "timestamp_back":
                changes["t_s"] = meas.t_s - float(prm.get("by_s", 0.005))
            elif k == "timestamp_repeat":
                changes["t_s"] = meas.t_s if self._last is None else self._last.t_s
            elif k == "timestamp_jump":
                changes["t_s"] = meas.t_s + float(prm.get("by_s", 10.0))
            elif k == "ft_saturation":
                x = changes.get("ft_S", meas.ft_S)
                x = np.zeros(6) if x is None else np.array(x, dtype=float)
                ax = int(prm.get("axis", 0))
                x[ax] = self._ft_range[0] if ax < 3 else self._ft_range[1]
                changes["ft_S"] = x
            elif k == "remove_wall":
                wall_off = True
            elif k == "solver_failure":
                fail = str(prm.get("status", "infeasible"))
            elif k == "solver_slow":
                slow = float(prm["solve_time_us"])
        if self.plant is not None and wall_off != self._wall_removed and self._wall is not None:
            self.plant.set_wall(None if wall_off else self._wall)
            self._wall_removed = wall_off
        if self.solver is not None:
            self.solver.fail_status = fail
            self.solver.slow_us = slow
        out = replace(meas, **changes) if changes else meas
        self._last = out
        return out, frozenset(missing)
