"""Campaigns: seeds, local vs dask, kill + resume, failures, edited and bad campaign files."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from thex_sitl.sim.campaign import (
    CampaignError,
    ResultStore,
    load_campaign,
    parse_campaign,
    run_campaign,
    spawn_seed,
)
from thex_sitl.sim.report import TIMING_KEYS, combine_rms

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

SMALL = """
[campaign]
name = "small"
seed = 11
runs = 2
duration_s = 0.25
{extra}

[[grid]]
levels = ["acc", "jerk"]
tasks = ["constrained"]
noise = ["none", "ft"]
model_error = ["none"]

[[grid]]
levels = ["acc", "jerk"]
tasks = ["constrained"]
noise = ["none"]
model_error = ["G"]
"""


def counting_run(spec: Any) -> Any:
    """Runner hook: log every invocation (to count recomputations), optionally slow down."""
    from thex_sitl.sim.runner import run

    with open(os.environ["THEX_CAMPAIGN_COUNTER"], "a") as fh:
        fh.write(f"{spec.level} {spec.seed}\n")
    time.sleep(float(os.environ.get("THEX_CAMPAIGN_SLEEP", "0")))
    return run(spec)


def failing_run(spec: Any) -> Any:
    """Runner hook: every acceleration-level run with an error in G raises."""
    from thex_sitl.sim.runner import run

    if spec.level == "acc" and spec.model_error == "G":
        raise RuntimeError("injected failure")
    return run(spec)


def _write(tmp: Path, extra: str = "", name: str = "c.toml") -> Path:
    p = tmp / name
    p.write_text(SMALL.format(extra=extra))
    return p


def _metrics(out: Path) -> dict[str, dict[str, Any]]:
    recs: dict[str, dict[str, Any]] = {}
    for line in (out / "runs.jsonl").read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        recs[r["run_id"]] = r
    return {
        k: {m: v for m, v in (r["metrics"] or {}).items() if m not in TIMING_KEYS} for k, r in recs.items()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """The small campaign run uninterrupted in-process."""
    tmp = tmp_path_factory.mktemp("ref")
    c = load_campaign(_write(tmp))
    out = run_campaign(c, tmp / "out", executor="inline", progress=False, report=False)
    assert out.ran == 12 and out.failed == 0
    return _metrics(tmp / "out")


def test_seeds_depend_on_identity_only(tmp_path: Path) -> None:
    c = load_campaign(_write(tmp_path))
    items = c.items()
    seeds = {it.run_id: it.spec.seed for it in items}
    # Reordering the grids (and so the runs) changes no seed.
    doc = parse_campaign(
        {
            "campaign": {"seed": 11, "runs": 2, "duration_s": 0.25},
            "grid": [
                {"levels": ["jerk", "acc"], "tasks": "constrained", "model_error": "G"},
                {"levels": ["jerk", "acc"], "tasks": "constrained", "noise": ["ft", "none"]},
            ],
        }
    )
    assert {it.run_id: it.spec.seed for it in doc.items()} == seeds
    # Common random numbers: the acc and jerk twins share a seed, everything else differs.
    for it in items:
        twin = it.run_id.replace("acc/", "jerk/", 1)
        assert seeds[twin] == seeds[it.run_id]
    assert len({seeds[k] for k in seeds if k.startswith("acc/")}) == 6
    other = parse_campaign({**c.doc, "campaign": {**c.doc["campaign"], "seed": 12}})
    assert not set(seeds.values()) & {it.spec.seed for it in other.items()}
    indep = parse_campaign({**c.doc, "campaign": {**c.doc["campaign"], "common_random_numbers": False}})
    assert len({it.spec.seed for it in indep.items()}) == 12
    assert spawn_seed(11, "x") == spawn_seed(11, "x") != spawn_seed(11, "y")


def test_combined_rms_is_rms_over_all_samples() -> None:
    rng = np.random.default_rng(0)
    runs = [rng.normal(size=500) * s for s in (1.0, 2.0, 0.5)]
    per_run = [float(np.sqrt(np.mean(r * r))) for r in runs]
    allv = np.concatenate(runs)
    assert math.isclose(combine_rms(per_run), float(np.sqrt(np.mean(allv * allv))))


@pytest.mark.slow
@pytest.mark.dask
def test_local_pool_and_dask_give_identical_metrics(
    tmp_path: Path, reference: dict[str, dict[str, Any]]
) -> None:
    c = load_campaign(_write(tmp_path))
    local = run_campaign(c, tmp_path / "local", workers=2, executor="local", progress=False, report=False)
    import logging

    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    ) as cluster:
        dask = run_campaign(
            c,
            tmp_path / "dask",
            executor="dask",
            scheduler=cluster.scheduler_address,
            progress=False,
            report=False,
        )
        n_workers = len(cluster.scheduler_info["workers"])
    assert n_workers == 2
    assert local.ran == dask.ran == 12
    ml, md = _metrics(tmp_path / "local"), _metrics(tmp_path / "dask")
    assert ml == md == reference
    # The runs really are different: noise and model error change the figures.
    assert ml["acc/constrained/none/G/default/000"] != ml["acc/constrained/none/G/default/001"]
    assert ml["acc/constrained/none/G/default/000"] != ml["acc/constrained/none/none/default/000"]
    pids = {json.loads(x)["pid"] for x in (tmp_path / "dask/runs.jsonl").read_text().split("\n") if x}
    assert os.getpid() not in pids


@pytest.mark.slow
def test_killed_campaign_resumes_without_recomputing(
    tmp_path: Path, reference: dict[str, dict[str, Any]]
) -> None:
    counter = tmp_path / "counter.txt"
    cfile = _write(tmp_path, 'runner = "test_campaign:counting_run"')
    out = tmp_path / "out"
    env = {
        **os.environ,
        "THEX_CAMPAIGN_COUNTER": str(counter),
        "THEX_CAMPAIGN_SLEEP": "0.15",
        "PYTHONPATH": os.pathsep.join([str(HERE), str(REPO)]),
    }
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "campaign",
            str(cfile),
            "--out",
            str(out),
            "--workers",
            "2",
            "--no-progress",
            "--no-plots",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        runs = out / "runs.jsonl"
        while time.monotonic() < deadline:
            if runs.exists() and len(runs.read_text().splitlines()) >= 4:
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)  # the coordinator and its workers, mid-campaign
    finally:
        proc.wait(timeout=10)
    before = {json.loads(x)["run_id"]: x for x in runs.read_text().splitlines()}
    assert 4 <= len(before) < 12
    n_calls_before = len(counter.read_text().splitlines())

    os.environ["THEX_CAMPAIGN_COUNTER"] = str(counter)
    try:
        res = run_campaign(load_campaign(cfile), out, workers=2, progress=False, report=False)
    finally:
        del os.environ["THEX_CAMPAIGN_COUNTER"]
    assert res.done_before == len(before) and res.ran == 12 - len(before)
    lines = runs.read_text().splitlines()
    assert lines[: len(before)] == list(before.values())  # finished records untouched
    assert len({json.loads(x)["run_id"] for x in lines}) == len(lines) == 12
    # No finished run ran again: the resume invoked the runner exactly for the missing ones.
    calls_after = counter.read_text().splitlines()[n_calls_before:]
    done_keys = {f"{rid.split('/')[0]} {json.loads(x)['seed']}" for rid, x in before.items()}
    assert len(calls_after) == 12 - len(before)
    assert not done_keys & set(calls_after)
    assert _metrics(out) == reference


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_resumes(tmp_path: Path, reference: dict[str, dict[str, Any]]) -> None:
    cfile = _write(tmp_path, 'runner = "test_campaign:counting_run"')
    out = tmp_path / "out"
    env = {
        **os.environ,
        "THEX_CAMPAIGN_COUNTER": str(tmp_path / "n.txt"),
        "THEX_CAMPAIGN_SLEEP": "0.15",
        "PYTHONPATH": os.pathsep.join([str(HERE), str(REPO)]),
    }
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thex_sitl.cli",
            "campaign",
            str(cfile),
            "--out",
            str(out),
            "--workers",
            "2",
            "--no-progress",
            "--no-plots",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
        # a test run started in the background (SIGINT ignored, as a shell does for its
        # background jobs) would pass that on, and Python then never raises KeyboardInterrupt
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if (out / "runs.jsonl").exists() and len((out / "runs.jsonl").read_text().splitlines()) >= 2:
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert b"rerun the same command to resume" in err
    assert b"Traceback" not in err
    n_before = len(_metrics(out))
    assert 2 <= n_before < 12
    # No worker outlives the coordinator (orphaned zombies take a moment to be reaped).
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)
    os.environ["THEX_CAMPAIGN_COUNTER"] = str(tmp_path / "n.txt")
    try:
        res = run_campaign(load_campaign(cfile), out, executor="inline", progress=False, report=False)
    finally:
        del os.environ["THEX_CAMPAIGN_COUNTER"]
    assert res.done_before == n_before and res.ran == 12 - n_before
    assert _metrics(out) == reference


@pytest.mark.slow
def test_failing_run_recorded_others_complete(tmp_path: Path, reference: dict[str, dict[str, Any]]) -> None:
    sys.path.insert(0, str(HERE))  # the spawned workers import the hook from this module
    try:
        cfile = _write(tmp_path, 'runner = "test_campaign:failing_run"')
        res = run_campaign(
            load_campaign(cfile), tmp_path / "o", workers=2, progress=False, report=True, plots=False
        )
    finally:
        sys.path.remove(str(HERE))
    recs = {
        json.loads(x)["run_id"]: json.loads(x) for x in (tmp_path / "o/runs.jsonl").read_text().splitlines()
    }
    bad = {k for k, r in recs.items() if r["status"] == "error"}
    assert bad == {"acc/constrained/none/G/default/000", "acc/constrained/none/G/default/001"}
    assert res.failed == 2 and len(recs) == 12
    for k in bad:
        assert "RuntimeError: injected failure" in recs[k]["traceback"]
        assert "failing_run" in recs[k]["traceback"]
    good = {k: v for k, v in _metrics(tmp_path / "o").items() if k not in bad}
    assert good == {k: v for k, v in reference.items() if k not in bad}
    md = (tmp_path / "o/tables.md").read_text()
    assert "injected failure" in md and "| 2 (2) |" in md
    # A rerun does not repeat recorded failures unless asked.
    again = run_campaign(
        load_campaign(cfile), tmp_path / "o", executor="inline", progress=False, report=False
    )
    assert again.ran == 0


@pytest.mark.slow
def test_report_has_thesis_layout_and_numbers(tmp_path: Path) -> None:
    c = load_campaign(_write(tmp_path))
    run_campaign(c, tmp_path / "o", executor="inline", progress=False, report=True, plots=True)
    md = (tmp_path / "o/tables.md").read_text()
    assert "Table 1 — acceleration level" in md and "Table 2 — jerk level" in md
    assert "| Constrained | FT |  | ours |" in md
    assert "| | | | thesis | 7.210e-02 | 7.210e-02 | 7.210e-02 | 1.019e-07" in md  # Table 1
    assert "4.267e-01" in md  # Table 2, constrained / G, RMS_wrench
    for f in ("tables.csv", "runs.csv", "bars_rms.png", "bars_continuity.png", "propeller_traces.png"):
        assert (tmp_path / "o" / f).stat().st_size > 0
    assert "identical to the campaign's record" in md  # the trace re-run reproduces its run
    rows = (tmp_path / "o/tables.csv").read_text().splitlines()
    assert len(rows) == 1 + 6


@pytest.mark.slow
def test_edited_campaign_is_detected(tmp_path: Path) -> None:
    cfile = _write(tmp_path)
    run_campaign(load_campaign(cfile), tmp_path / "o", executor="inline", progress=False, report=False)
    cfile.write_text(cfile.read_text().replace("seed = 11", "seed = 12"))
    with pytest.raises(CampaignError, match=r"different campaign.*edited"):
        run_campaign(load_campaign(cfile), tmp_path / "o", executor="inline", progress=False)
    # Comments do not change the hash.
    cfile.write_text("# a comment\n" + SMALL.format(extra=""))
    assert (
        run_campaign(
            load_campaign(cfile), tmp_path / "o", executor="inline", progress=False, report=False
        ).ran
        == 0
    )


@pytest.mark.slow
def test_torn_last_line_is_ignored_and_rerun(tmp_path: Path) -> None:
    cfile = _write(tmp_path)
    out = tmp_path / "o"
    run_campaign(load_campaign(cfile), out, executor="inline", progress=False, report=False)
    lines = (out / "runs.jsonl").read_text().splitlines()
    (out / "runs.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:40])  # torn write
    res = run_campaign(load_campaign(cfile), out, executor="inline", progress=False, report=False)
    assert res.ran == 1
    assert len(ResultStore(out, load_campaign(cfile)).records()) == 12


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[campaign]\nruns = 2\n[[grid]]\nlevels='acc'\ntasks='constrained'\n", "missing 'seed'"),
        ("[campaign]\nseed = 1\n", "no \\[\\[grid\\]\\]"),
        ("[campaign]\nseed = 1\n[[grid]]\nlevels='acc'\ntasks='wall'\n", "unknown task 'wall'"),
        (
            "[campaign]\nseed = 1\n[[grid]]\nlevels='acc'\ntasks='constrained'\nnoise='gps'\n",
            "noise: unknown value 'gps'",
        ),
        (
            "[campaign]\nseed = 1\nrun = 3\n[[grid]]\nlevels='acc'\ntasks='constrained'\n",
            "unknown key\\(s\\) 'run'",
        ),
        (
            "[campaign]\nseed = 1\n[noise_power]\nft = 0.02\n[[grid]]\nlevels='acc'\ntasks='constrained'\n",
            "thesis' noise power 0.01 only",
        ),
        (
            "[campaign]\nseed = 1\n[gains.hi]\nacc_kpp = 3\n[[grid]]\nlevels='acc'\n"
            "tasks='constrained'\ngains='hi'\n",
            "unknown controller key 'acc_kpp'",
        ),
        (
            "[campaign]\nseed = 1\n[[grid]]\nlevels='acc'\ntasks='constrained'\ngains='hi'\n",
            "gains: unknown value 'hi'",
        ),
        (
            "[campaign]\nseed = 1\nruns = 0\n[[grid]]\nlevels='acc'\ntasks='constrained'\n",
            "runs: expected an integer >= 1",
        ),
        ("[campaign\nseed = 1\n", "not valid TOML"),
    ],
)
def test_bad_campaign_files_give_clear_errors(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(CampaignError, match=match):
        load_campaign(p)


def test_cli_reports_bad_file_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from thex_sitl.cli import main

    p = tmp_path / "bad.toml"
    p.write_text("[campaign]\nseed = 1\n[[grid]]\nlevels='acc'\ntasks='wall'\n")
    assert main(["campaign", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("thex-sitl: error:") and "unknown task 'wall'" in err
    assert "\n" not in err
    assert main(["campaign", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2


def test_shipped_campaigns_parse_to_the_thesis_grid() -> None:
    from sitl_models import data_path

    c = load_campaign(data_path("campaigns", "thesis_tables.toml"))
    acc = [r for r in c.rows if r.level == "acc"]
    jerk = [r for r in c.rows if r.level == "jerk"]
    assert len(acc) == 11 and len(jerk) == 14
    from thex_sitl.sim.report import THESIS_TABLES

    assert {(r.level, r.task, r.noise, r.model_error) for r in c.rows} == set(THESIS_TABLES)
    assert all(r.runs == (1 if r.deterministic else 25) for r in c.rows)
    assert c.model_error_max == 0.07
    smoke = load_campaign(data_path("campaigns", "smoke.toml"))
    assert sum(r.runs for r in smoke.rows) == 12


def test_campaign_vehicle_key_is_resolved_and_reaches_every_run(tmp_path: Path) -> None:
    from sitl_models import data_path
    from thex_sitl.sim.campaign import execute_run, payload_of

    (tmp_path / "vehicles").mkdir()
    text = data_path("fiber_thex", "vehicle.toml").read_text()
    (tmp_path / "vehicles" / "mine.toml").write_text(text.replace('name = "fiber_thex"', 'name = "mine"'))
    doc = {
        "campaign": {"seed": 1, "runs": 1, "duration_s": 0.05, "vehicle": "vehicles/mine.toml"},
        "grid": [{"levels": "acc", "tasks": "constrained"}],
    }
    c = parse_campaign(doc, source=str(tmp_path / "c.toml"))
    (item,) = c.items()
    assert item.spec.vehicle == str(tmp_path / "vehicles" / "mine.toml")
    rec = execute_run(payload_of(item, c))
    assert rec["status"] == "ok" and rec["metrics"]["vehicle"] == "mine"
    assert rec["metrics"]["vehicle_file"] == item.spec.vehicle
    doc["campaign"]["vehicle"] = "nope.toml"
    with pytest.raises(CampaignError, match=r"c.toml \[campaign\].vehicle: no such file"):
        parse_campaign(doc, source=str(tmp_path / "c.toml"))


def test_every_vehicle_task_and_setup_is_checked_before_the_first_run(tmp_path: Path) -> None:
    from sitl_models import data_path

    text = data_path("fiber_thex", "vehicle.toml").read_text()
    (tmp_path / "bad.toml").write_text(text.replace("mass_kg = 2.0", "mass_kg = 2.0\nmas_kg = 2"))
    (tmp_path / "ok.toml").write_text(text)
    src = str(tmp_path / "c.toml")
    base = {"campaign": {"seed": 1, "runs": 1}, "grid": [{"levels": "acc", "tasks": "constrained"}]}
    doc = {**base, "campaign": {**base["campaign"], "vehicle": "bad.toml"}}
    with pytest.raises(
        CampaignError,
        match=r"c.toml \[campaign\].vehicle: .*bad.toml \[body\]: "
        r"unknown key\(s\) 'mas_kg'",
    ):
        parse_campaign(doc, source=src)
    doc = {
        **base,
        "setup": {"heavy": {"vehicle": "bad.toml"}},
        "grid": [{"levels": "acc", "tasks": "constrained", "setups": ["default", "heavy"]}],
    }
    with pytest.raises(CampaignError, match=r"\[setup.heavy\].vehicle: .*unknown key\(s\) 'mas_kg'"):
        parse_campaign(doc, source=src)
    # a setup no grid row uses (its vehicle would silently never fly)
    doc = {**base, "setup": {"spare": {"vehicle": "ok.toml"}}}
    with pytest.raises(
        CampaignError,
        match=r"\[setup.spare\] \(vehicle .*ok.toml\) is defined "
        r"but no \[\[grid\]\] lists it",
    ):
        parse_campaign(doc, source=src)
    # a task file in the list is named as written (it was 't-push3p8.toml')
    doc = {**base, "grid": [{"levels": "acc", "tasks": "t_push3p8.toml"}]}
    with pytest.raises(
        CampaignError,
        match=r"unknown task 't_push3p8.toml' \(task files are not "
        r"taken",
    ):
        parse_campaign(doc, source=src)
