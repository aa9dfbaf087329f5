"""The `thex-sitl` command as a user meets it: outputs, summaries and clear errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from thex_sitl.cli import main


@pytest.mark.slow
def test_simulate_prints_summary_and_writes_documented_outputs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert (
        main(["simulate", "--task", "constrained", "--level", "jerk", "--duration", "5.0", "--out", str(out)])
        == 0
    )
    text = capsys.readouterr().out
    for column in ("RMS_x", "RMS_psi", "RMS_wrench", "max |Δω| per step", "QP (build + solve)"):
        assert column in text
    for name in ("log.csv", "metrics.json", "tracking.png", "contact_force.png", "propeller_speeds.png"):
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
    assert (
        main(
            [
                "simulate",
                "--task",
                "constrained",
                "--level",
                "acc",
                "--duration",
                "0.2",
                "--config",
                str(good),
            ]
        )
        == 0
    )
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nacc_kq = 1.0\n")
    assert main(["simulate", "--duration", "0.2", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "unknown controller key 'acc_kq'" in err and "Traceback" not in err
    worse = tmp_path / "worse.toml"
    worse.write_text('[controller]\nholonomic = "glue"\n')
    assert main(["simulate", "--duration", "0.2", "--config", str(worse)]) == 2
    assert "holonomic must be one of a_con" in capsys.readouterr().err


@pytest.mark.slow
def test_bad_task_file_is_one_line_error_without_traceback(tmp_path: Path) -> None:
    task = tmp_path / "task.toml"
    task.write_text("name = 'x'\nduration_s = -1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "thex_sitl.cli", "simulate", "--task", str(task)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert str(task) in proc.stderr and "Traceback" not in proc.stderr


def _edited(src: Path, dst: Path, old: str, new: str, count: int = 1) -> Path:
    text = src.read_text()
    assert text.count(old) >= count, old
    dst.write_text(text.replace(old, new))
    return dst


@pytest.mark.slow
@pytest.mark.parametrize(
    ("what", "needle"),
    [
        ("heavy", "'mass_kg' = 7: the vehicle cannot hover"),
        ("tilt", "'tilt_deg' = 2.8: cond(G) = 7.95e+03 exceeds 100"),
        ("push", "'force_C_N' = [3.8, 0.0, 0.0] N"),
    ],
)
def test_simulate_refuses_what_cannot_fly_in_one_line(tmp_path: Path, what: str, needle: str) -> None:
    """A 7 kg vehicle, a 2.8° tilt and a 3.8 N push each stop before the flight with one line
    (exit status 2, no traceback) naming the file, the key and the number."""
    from sitl_models import data_path

    vehicle = data_path("fiber_thex", "vehicle.toml")
    task = data_path("tasks", "push_and_slide.toml")
    if what == "heavy":
        args = ["--vehicle", str(_edited(vehicle, tmp_path / "v.toml", "mass_kg = 2.0 ", "mass_kg = 7.0 "))]
    elif what == "tilt":
        args = [
            "--vehicle",
            str(_edited(vehicle, tmp_path / "v.toml", "tilt_deg = 20.0 ", "tilt_deg = 2.8 ")),
        ]
    else:
        args = [
            "--task",
            str(
                _edited(
                    task, tmp_path / "t.toml", "force_C_N = [2.5, 0.0, 0.0]", "force_C_N = [3.8, 0.0, 0.0]", 4
                )
            ),
        ]
    proc = subprocess.run(
        [sys.executable, "-m", "thex_sitl.cli", "simulate", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert needle in lines[0] and str(tmp_path) in lines[0]
    if what == "push":
        assert "push at most 3.128 N" in lines[0] and "[[waypoint]] #4" in lines[0]
    assert "steps" not in proc.stdout  # nothing flew


def test_task_vehicle_key_is_resolved_against_the_task_file(tmp_path: Path, capsys) -> None:
    from sitl_models import data_path

    vehicle = _edited(
        data_path("fiber_thex", "vehicle.toml"),
        tmp_path / "my_hex.toml",
        'name = "fiber_thex"',
        'name = "my_hex"',
    )
    (tmp_path / "tasks").mkdir()
    task = _edited(
        data_path("tasks", "constrained.toml"),
        tmp_path / "tasks" / "c.toml",
        'name = "constrained"',
        'name = "constrained"\nvehicle = "../my_hex.toml"',
    )
    out = tmp_path / "run"
    assert main(["simulate", "--task", str(task), "--duration", "0.3", "--no-plots", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"vehicle my_hex ({tmp_path / 'tasks' / '..' / 'my_hex.toml'})" in text
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["metrics"]["vehicle"] == "my_hex"
    assert vehicle.name in doc["metrics"]["vehicle_file"]
    # --vehicle wins over the task's key
    assert (
        main(
            [
                "simulate",
                "--task",
                str(task),
                "--duration",
                "0.2",
                "--vehicle",
                str(data_path("fiber_thex", "vehicle.toml")),
            ]
        )
        == 0
    )
    assert "vehicle fiber_thex" in capsys.readouterr().out


def test_controller_refuses_a_measured_angular_acceleration_it_cannot_receive(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "wdot.toml"
    cfg.write_text('[controller]\nwdot_source = "measured"\n')
    assert main(["controller", "--connect", "udp:127.0.0.1:9", "--config", str(cfg)]) == 2
    out = capsys.readouterr().out
    assert 'wdot_source = "measured" needs an angular-acceleration sample' in out
    assert '"model" or "differentiated"' in out


def test_demo_checks_its_controller_config_before_starting_anything(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nacc_kq = 1.0\n")
    assert main(["demo", "--config", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "unknown controller key 'acc_kq'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_demo_checks_its_vehicle_before_starting_anything(tmp_path: Path, capsys, monkeypatch) -> None:
    import subprocess

    from sitl_models import data_path

    started: list[object] = []
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: started.append(a))
    bad = tmp_path / "v.toml"
    bad.write_text(
        data_path("fiber_thex", "vehicle.toml")
        .read_text()
        .replace("torque_range_N_m = 10.0", "torque_range_N_m = 10.0\ntool_mas_kg = 0.2")
    )
    assert main(["demo", "--vehicle", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("unknown key(s) 'tool_mas_kg'") == 1 and "\n" not in err
    assert started == [] and not (tmp_path / "out").exists()


def test_an_output_path_that_cannot_be_written_is_one_line(tmp_path: Path, capsys) -> None:
    """A path of the user's that the system refuses (here an output directory under a file) is
    one line naming the path, not a traceback."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code = main(["simulate", "--task", "unconstrained", "--duration", "0.05", "--out", str(blocker / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert err.startswith("thex-sitl: error: ") and str(blocker) in err, err
