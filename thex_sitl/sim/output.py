"""Files a run leaves behind: ``log.csv`` (one row per control step), ``metrics.json``, plots.

Column names carry frame and unit: ``p_W_x_m`` is the true CoM position along world x in
metres; ``wrench_true_C_fx_N`` is the true force the end-effector applies to the wall along the
wall normal; ``omega_cmd_3_rad_s`` the commanded speed of rotor 3.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.builders import task_of
from thex_sitl.sim.metrics import estimate_metrics
from thex_sitl.sim.result import RunResult

_AX = ("x", "y", "z")
_RPY = ("roll", "pitch", "yaw")
_W = ("fx_N", "fy_N", "fz_N", "mx_N_m", "my_N_m", "mz_N_m")


def log_columns() -> list[tuple[str, str]]:
    """(column name, RunLog attribute[index]) pairs, in file order."""
    cols: list[tuple[str, str]] = [("t_s", "t_s")]
    for attr, names in (
        ("p_ref_W", [f"p_ref_W_{a}_m" for a in _AX]),
        ("p_W", [f"p_W_{a}_m" for a in _AX]),
        ("v_W", [f"v_W_{a}_m_s" for a in _AX]),
        ("rpy_ref", [f"{a}_ref_rad" for a in _RPY]),
        ("rpy", [f"{a}_rad" for a in _RPY]),
        ("att_err_B", [f"att_err_B_{a}_rad" for a in _AX]),
        ("p_meas_W", [f"p_meas_W_{a}_m" for a in _AX]),
        ("accel_meas_B", [f"accel_meas_B_{a}_m_s2" for a in _AX]),
        ("gyro_meas_B", [f"gyro_meas_B_{a}_rad_s" for a in _AX]),
        ("omega_cmd", [f"omega_cmd_{i}_rad_s" for i in range(6)]),
        ("omega_true", [f"omega_true_{i}_rad_s" for i in range(6)]),
        ("wrench_ref_C", [f"wrench_ref_C_{w}" for w in _W]),
        ("wrench_true_C", [f"wrench_true_C_{w}" for w in _W]),
        ("wrench_meas_C", [f"wrench_meas_C_{w}" for w in _W]),
    ):
        cols += [(name, f"{attr}[{i}]") for i, name in enumerate(names)]
    for attr in (
        "wants_contact",
        "true_contact",
        "ctrl_contact",
        "qp_solved",
        "qp_iterations",
        "qp_eq_residual",
        "qp_build_us",
        "qp_solve_us",
        "saturated",
        "saturation",
    ):
        cols.append((attr, attr))
    return cols


def write_log_csv(result: RunResult, path: Path) -> None:
    log = result.log
    blocks = []
    header = []
    for name, src in log_columns():
        header.append(name)
        if "[" in src:
            attr, idx = src[:-1].split("[")
            blocks.append(getattr(log, attr)[:, int(idx)])
        else:
            blocks.append(getattr(log, src).astype(float))
    data = np.column_stack(blocks)
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt="%.9g")


def write_metrics_json(result: RunResult, path: Path, flight: dict[str, Any] | None = None) -> None:
    """``flight``: how a process-level flight ended (``ended``: completed / interrupted /
    autopilot, ``interrupted``, ``reason``), when the caller knows."""
    spec = result.spec
    doc: dict[str, Any] = {
        "spec": {k: getattr(spec, k) for k in spec.__dataclass_fields__},
        # the "true" columns and metrics: simulator ground truth, or estimates on a real vehicle
        "truth": result.truth,
        "metrics": result.metrics.to_dict(),
        "metrics_estimate": estimate_metrics(result.log, task_of(spec)),
        "qp_statuses": result.statuses,
    }
    if flight is not None:
        doc["flight"] = flight
    path.write_text(json.dumps(doc, indent=2, default=str) + "\n")


def write_outputs(
    result: RunResult, out_dir: Path, plots: bool = True, flight: dict[str, Any] | None = None
) -> list[Path]:
    """Write log, metrics and (optionally) plots to ``out_dir``; return the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "log.csv", out_dir / "metrics.json"]
    write_log_csv(result, paths[0])
    write_metrics_json(result, paths[1], flight)
    if plots:
        from thex_sitl.sim.plots import plot_run

        paths += plot_run(result, out_dir)
    return paths
