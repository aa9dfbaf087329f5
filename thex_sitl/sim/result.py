"""The outcome of one run: :class:`RunResult` (spec, log, metrics, the supervisor's record)."""

from __future__ import annotations

from dataclasses import dataclass

from thex_sitl.control.supervisor import SafetySupervisor
from thex_sitl.sim.metrics import RunMetrics
from thex_sitl.sim.runlog import RunLog
from thex_sitl.sim.spec import RunSpec


@dataclass
class RunResult:
    spec: RunSpec
    log: RunLog
    metrics: RunMetrics
    statuses: dict[str, int]
    supervisor: SafetySupervisor | None = None  # its counters, events and flag_log
    ft_tare: tuple[str, ...] = ()  # the FT compensation's tare verdicts (spec.ft_compensation)
    # where the log's "true" columns (p_W, rpy, wrench_true_C, ...) come from: the simulator's
    # ground truth, or, on a real vehicle, the controller's own estimates
    truth: str = "simulator"
