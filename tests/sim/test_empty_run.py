"""A flight stopped before its first control step (the controller process got SIGTERM right
after arming, as compose does when another container ends first) still gets its metrics and
its files, instead of a traceback that loses them."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from thex_sitl.sim.metrics import format_summary
from thex_sitl.sim.output import write_outputs
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec


@pytest.mark.slow
def test_a_run_without_steps_has_metrics_and_writes_its_files(tmp_path: Path) -> None:
    result = run(RunSpec(task="unconstrained", duration_s=0.0005))  # shorter than one period
    m = result.metrics
    assert m.steps == 0 and m.duration_s == 0.0
    assert math.isnan(m.rms_x) and math.isnan(m.qp_time_p99_us)
    assert "RMS_x" in format_summary(m, "empty")
    paths = write_outputs(result, tmp_path, plots=True)
    assert {p.name for p in paths} >= {"log.csv", "metrics.json"}
    assert json.loads((tmp_path / "metrics.json").read_text())["metrics"]["steps"] == 0
