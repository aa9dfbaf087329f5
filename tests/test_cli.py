"""The `thex-sitl` command as a user meets it: outputs, summaries and clear errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from thex_sitl.cli import main


def test_simulate_prints_summary_and_writes_documented_outputs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["simulate", "--task", "constrained", "--level", "jerk", "--duration", "5.0",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for column in ("RMS_x", "RMS_psi", "RMS_wrench", "max |Δω| per step", "QP (build + solve)"):
        assert column in text
    for name in ("log.csv", "metrics.json", "tracking.png", "contact_force.png",
                 "propeller_speeds.png"):
        assert (out / name).stat().st_size > 0
    with (out / "log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 5000
    assert {"t_s", "p_W_x_m", "wrench_true_C_fx_N", "omega_cmd_5_rad_s", "qp_solve_us"} <= set(rows[0])
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["spec"]["task"] == "constrained" and doc["metrics"]["steps"] == 5000
    assert doc["qp_statuses"] == {"solved": 5000}


def test_bad_choice_names_the_valid_ones(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--task", "hover"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown task 'hover'" in err and "push-and-slide" in err
    with pytest.raises(SystemExit):
        main(["simulate", "--level", "snap"])
    assert "'acc', 'jerk'" in capsys.readouterr().err


def test_controller_config_file_is_used_and_checked(tmp_path: Path, capsys) -> None:
    good = tmp_path / "gains.toml"
    good.write_text('[controller]\nholonomic = "equality"\nacc_kp = [64.0, 64.0, 64.0]\n')
    assert main(["simulate", "--task", "constrained", "--level", "acc", "--duration", "0.2",
                 "--config", str(good)]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nacc_kq = 1.0\n")
    assert main(["simulate", "--duration", "0.2", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "unknown controller key 'acc_kq'" in err and "Traceback" not in err
    worse = tmp_path / "worse.toml"
    worse.write_text('[controller]\nholonomic = "glue"\n')
    assert main(["simulate", "--duration", "0.2", "--config", str(worse)]) == 2
    assert "holonomic must be one of a_con" in capsys.readouterr().err


def test_bad_task_file_is_one_line_error_without_traceback(tmp_path: Path) -> None:
    task = tmp_path / "task.toml"
    task.write_text("name = 'x'\nduration_s = -1\n")
    proc = subprocess.run([sys.executable, "-m", "thex_sitl.cli", "simulate", "--task", str(task)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert str(task) in proc.stderr and "Traceback" not in proc.stderr
