"""Campaigns: many closed-loop runs (tasks × levels × noise × model error × gains × seeds).

A campaign file (TOML, see ``sitl_models/campaigns/thesis_tables.toml``) describes *rows*
(one combination of level, task, noise, model error and gain set) and how many runs each row
gets. Every run has a stable identity ``run_id = "<level>/<task>/<noise>/<model>/<gains>/<i>"``
and its own seed, spawned from the campaign seed with ``numpy.random.SeedSequence``:

    seed(run) = SeedSequence(entropy=campaign_seed, spawn_key=words(identity)).generate_state(2)

where ``words`` are four 32-bit words of the SHA-256 of the identity text. The seed therefore
depends only on the campaign seed and the run's identity, never on the worker count, the
executor or the order in which runs finish. With ``common_random_numbers = true`` (the default)
the identity used for the seed leaves out the level and the gain set, so the acceleration- and
jerk-level twins of a run see the same model-error draw and the same noise sequence (a paired
comparison of the two levels); with ``false`` every run gets a distinct seed.

Nothing is lost: the coordinating process appends one JSON line per finished run to
``DIR/runs.jsonl`` (flushed and fsync'ed) as soon as the run finishes; a rerun of the same
command skips every run already recorded. ``DIR/campaign.json`` holds the hash of the parsed
campaign file; a directory started with a different campaign is refused. A run that raises is
recorded with its traceback (status ``"error"``) and does not stop the others; ``retry_failed``
reruns those.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import math
import os
import signal
import socket
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.runner import MODEL_ERROR_CHOICES, NOISE_CHOICES, PLANT_CHOICES, RunSpec
from thex_sitl.tomlio import read_toml

FORMAT_VERSION = 1
LEVEL_CHOICES = ("acc", "jerk")
TASK_CHOICES = ("unconstrained", "constrained", "push-and-slide")
EXECUTOR_CHOICES = ("local", "dask", "inline")
DEFAULT_RUNNER = "thex_sitl.sim.runner:run"
RUNS_FILE = "runs.jsonl"
META_FILE = "campaign.json"
# The noise powers the core's thex_sitl.sim.sensors.thesis_noise implements (thesis section 5).
CORE_NOISE_POWER = {"ft": 0.01, "imu": 0.001}

_CAMPAIGN_KEYS = {
    "name",
    "description",
    "seed",
    "runs",
    "deterministic_runs",
    "common_random_numbers",
    "model_error_max",
    "solver",
    "motors",
    "plant",
    "duration_s",
    "runner",
    "vehicle",
}
_GRID_KEYS = {"levels", "tasks", "noise", "model_error", "gains", "runs"}
_TOP_KEYS = {"campaign", "noise_power", "gains", "grid", "report"}
_REPORT_KEYS = {"trace_task"}


class CampaignError(ValueError):
    """A campaign file or output directory the user has to fix (printed without traceback)."""


@dataclass(frozen=True)
class Row:
    """One combination of settings; ``runs`` simulations with different seeds."""

    level: str
    task: str
    noise: str
    model_error: str
    gains: str
    runs: int

    @property
    def key(self) -> str:
        return f"{self.level}/{self.task}/{self.noise}/{self.model_error}/{self.gains}"

    @property
    def deterministic(self) -> bool:
        """No random input: no sensor noise and no model-error draw (all runs identical)."""
        return self.noise == "none" and self.model_error == "none"


@dataclass(frozen=True)
class RunItem:
    """One simulation of a campaign."""

    run_id: str
    row: Row
    index: int
    spec: RunSpec
    sim_duration_s: float  # simulated seconds (for ETA, scheduling and benchmarks)


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    seed: int
    rows: tuple[Row, ...]
    gains: dict[str, dict[str, Any]]
    common_random_numbers: bool
    model_error_max: float
    solver: str
    motors: str
    plant: str
    duration_s: float | None
    runner: str
    trace_task: str | None
    vehicle: str | None  # vehicle file (resolved against the campaign file), None: the tasks'

    hash: str  # SHA-256 of the canonical JSON of the parsed file
    source: str
    doc: dict[str, Any] = field(repr=False, default_factory=dict)

    def items(self) -> list[RunItem]:
        """Every run, in file order (rows) then index."""
        from thex_sitl.sim.task import load_task

        durations: dict[str, float] = {}
        out = []
        for row in self.rows:
            if row.task not in durations:
                durations[row.task] = load_task(row.task).duration_s
            sim_s = self.duration_s or durations[row.task]
            for i in range(row.runs):
                spec = RunSpec(
                    task=row.task,
                    level=row.level,
                    noise=row.noise,
                    model_error=row.model_error,
                    model_error_max=self.model_error_max,
                    seed=self.run_seed(row, i),
                    solver=self.solver,
                    motors=self.motors,
                    plant=self.plant,
                    duration_s=self.duration_s,
                    controller=dict(self.gains[row.gains]),
                    vehicle=self.vehicle,
                )
                out.append(RunItem(f"{row.key}/{i:03d}", row, i, spec, sim_s))
        return out

    def run_seed(self, row: Row, index: int) -> int:
        if self.common_random_numbers:
            identity = f"{row.task}/{row.noise}/{row.model_error}/{index}"
        else:
            identity = f"{row.key}/{index}"
        return spawn_seed(self.seed, identity)


def spawn_seed(campaign_seed: int, identity: str) -> int:
    """A 64-bit run seed from the campaign seed and the run's identity text (order-free)."""
    digest = hashlib.sha256(identity.encode()).digest()
    words = tuple(int.from_bytes(digest[4 * k : 4 * k + 4], "little") for k in range(4))
    ss = np.random.SeedSequence(entropy=campaign_seed, spawn_key=words)
    return int.from_bytes(ss.generate_state(2, np.uint32).tobytes(), "little")


# --------------------------------------------------------------------------- campaign files


def load_campaign(path: str | Path) -> Campaign:
    return parse_campaign(read_toml(path, "campaign file", CampaignError), source=str(Path(path)))


def campaign_hash(doc: dict[str, Any]) -> str:
    """Hash of the parsed document: comments and layout do not count, values and keys do."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _strs(v: Any, where: str, valid: Iterable[str] | None = None) -> list[str]:
    items = [v] if isinstance(v, str) else v
    if not isinstance(items, list) or not items or not all(isinstance(s, str) for s in items):
        raise CampaignError(f"{where}: expected a string or a non-empty list of strings, got {v!r}")
    if valid is not None:
        valid = tuple(valid)
        for s in items:
            if s not in valid:
                raise CampaignError(f"{where}: unknown value {s!r} (valid: {', '.join(valid)})")
    return items


def _int(v: Any, where: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise CampaignError(f"{where}: expected an integer >= {lo}, got {v!r}")
    return v


def _unknown(table: dict[str, Any], valid: set[str], where: str) -> None:
    extra = sorted(set(table) - valid)
    if extra:
        raise CampaignError(
            f"{where}: unknown key(s) {', '.join(map(repr, extra))} (valid: {', '.join(sorted(valid))})"
        )


def parse_campaign(doc: dict[str, Any], source: str = "<memory>") -> Campaign:
    """Validate a parsed campaign file; every problem names the file and the key."""
    from thex_sitl.control.config import config_from_dict

    _unknown(doc, _TOP_KEYS, source)
    c = doc.get("campaign")
    if not isinstance(c, dict):
        raise CampaignError(f"{source}: missing [campaign] table (with at least 'seed')")
    _unknown(c, _CAMPAIGN_KEYS, f"{source} [campaign]")
    if "seed" not in c:
        raise CampaignError(f"{source} [campaign]: missing 'seed' (the campaign seed, an integer)")
    seed = _int(c["seed"], f"{source} [campaign].seed", 0)
    runs = _int(c.get("runs", 1), f"{source} [campaign].runs", 1)
    det_runs = c.get("deterministic_runs")
    if det_runs is not None:
        det_runs = _int(det_runs, f"{source} [campaign].deterministic_runs", 1)
    mem = c.get("model_error_max", 0.07)
    if not isinstance(mem, int | float) or not 0.0 <= mem < 1.0:
        raise CampaignError(f"{source} [campaign].model_error_max: expected 0 <= value < 1, got {mem!r}")
    dur = c.get("duration_s")
    if dur is not None and (not isinstance(dur, int | float) or not dur > 0):
        raise CampaignError(f"{source} [campaign].duration_s: expected seconds > 0, got {dur!r}")
    solver = _strs(c.get("solver", "daqp"), f"{source} [campaign].solver", ("daqp", "osqp", "quadprog"))[0]
    motors = _strs(c.get("motors", "ideal"), f"{source} [campaign].motors", ("ideal", "first_order"))[0]
    plant = _strs(c.get("plant", "native"), f"{source} [campaign].plant", PLANT_CHOICES)[0]
    vehicle = c.get("vehicle")
    if vehicle is not None:
        if not isinstance(vehicle, str):
            raise CampaignError(f"{source} [campaign].vehicle: expected a file name, got {vehicle!r}")
        vehicle = str(Path(source).parent / vehicle)
        if not Path(vehicle).is_file():
            raise CampaignError(f"{source} [campaign].vehicle: no such file {vehicle} "
                                "(relative paths start at the campaign file)")
    runner = c.get("runner", DEFAULT_RUNNER)
    if not isinstance(runner, str) or ":" not in runner:
        raise CampaignError(f"{source} [campaign].runner: expected 'module:function', got {runner!r}")
    crn = c.get("common_random_numbers", True)
    if not isinstance(crn, bool):
        raise CampaignError(f"{source} [campaign].common_random_numbers: expected true/false")

    powers = doc.get("noise_power", {})
    if not isinstance(powers, dict):
        raise CampaignError(f"{source} [noise_power]: expected a table")
    _unknown(powers, set(CORE_NOISE_POWER), f"{source} [noise_power]")
    for k, v in powers.items():
        if not isinstance(v, int | float) or not math.isclose(v, CORE_NOISE_POWER[k]):
            raise CampaignError(
                f"{source} [noise_power].{k} = {v!r}: the simulator implements the thesis' "
                f"noise power {CORE_NOISE_POWER[k]} only (thex_sitl.sim.sensors.thesis_noise)"
            )

    gains_doc = doc.get("gains", {})
    if not isinstance(gains_doc, dict) or not all(isinstance(v, dict) for v in gains_doc.values()):
        raise CampaignError(f"{source} [gains]: expected tables [gains.<name>] of controller overrides")
    gains: dict[str, dict[str, Any]] = {"default": {}}
    for name, table in gains_doc.items():
        if "/" in name:
            raise CampaignError(f"{source} [gains.{name}]: a gain-set name may not contain '/'")
        for level in LEVEL_CHOICES:  # unknown keys / bad values now, not in a worker later
            try:
                config_from_dict(table, source=f"{source} [gains.{name}]", level=level)
            except (ValueError, TypeError) as exc:
                raise CampaignError(str(exc)) from exc
        gains[name] = dict(table)

    grids = doc.get("grid")
    if not isinstance(grids, list) or not grids:
        raise CampaignError(f"{source}: no [[grid]] tables: nothing to run")
    rows: dict[str, tuple[Row, int]] = {}
    for gi, g in enumerate(grids, 1):
        where = f"{source} [[grid]] #{gi}"
        if not isinstance(g, dict):
            raise CampaignError(f"{where}: expected a table")
        _unknown(g, _GRID_KEYS, where)
        for k in ("levels", "tasks"):
            if k not in g:
                raise CampaignError(f"{where}: missing '{k}'")
        levels = _strs(g["levels"], f"{where}.levels", LEVEL_CHOICES)
        tasks = [t.replace("_", "-") for t in _strs(g["tasks"], f"{where}.tasks")]
        for t in tasks:
            if t not in TASK_CHOICES:
                raise CampaignError(f"{where}.tasks: unknown task {t!r} (valid: {', '.join(TASK_CHOICES)})")
        noises = _strs(g.get("noise", "none"), f"{where}.noise", NOISE_CHOICES)
        models = _strs(g.get("model_error", "none"), f"{where}.model_error", MODEL_ERROR_CHOICES)
        gsets = _strs(g.get("gains", "default"), f"{where}.gains", gains)
        g_runs = _int(g.get("runs", runs), f"{where}.runs", 1)
        for level in levels:
            for task in tasks:
                for noise in noises:
                    for model in models:
                        for gs in gsets:
                            n = g_runs
                            if det_runs is not None and noise == "none" and model == "none":
                                n = det_runs
                            row = Row(level, task, noise, model, gs, n)
                            if row.key in rows and rows[row.key][0].runs != n:
                                raise CampaignError(
                                    f"{where}: row {row.key} also in grid #{rows[row.key][1]} "
                                    f"with a different number of runs ({rows[row.key][0].runs} "
                                    f"vs {n})"
                                )
                            rows.setdefault(row.key, (row, gi))

    report = doc.get("report", {})
    if not isinstance(report, dict):
        raise CampaignError(f"{source} [report]: expected a table")
    _unknown(report, _REPORT_KEYS, f"{source} [report]")
    trace_task = report.get("trace_task")
    if trace_task is not None:
        trace_task = _strs(trace_task, f"{source} [report].trace_task", TASK_CHOICES)[0]

    return Campaign(
        name=str(c.get("name", Path(source).stem)),
        description=str(c.get("description", "")),
        seed=seed,
        rows=tuple(r for r, _ in rows.values()),
        gains=gains,
        common_random_numbers=crn,
        model_error_max=float(mem),
        solver=solver,
        motors=motors,
        plant=plant,
        duration_s=None if dur is None else float(dur),
        runner=runner,
        trace_task=trace_task,
        vehicle=vehicle,
        hash=campaign_hash(doc),
        source=source,
        doc=doc,
    )


# --------------------------------------------------------------------------- one run (worker)


def resolve_runner(path: str) -> Callable[..., Any]:
    module, _, name = path.partition(":")
    fn = getattr(importlib.import_module(module), name)
    if not callable(fn):
        raise TypeError(f"runner {path!r} is not callable")
    return fn


def execute_run(payload: dict[str, Any]) -> dict[str, Any]:
    """Run one simulation and return its record (never raises for a failing simulation).

    ``payload``: {"run_id", "row", "index", "spec": asdict(RunSpec), "runner", "campaign_hash"}.
    Runs in a worker process (local pool or dask worker); everything in and out is plain data.
    """
    rec: dict[str, Any] = {k: payload[k] for k in ("run_id", "row", "index")}
    rec["seed"] = payload["spec"]["seed"]
    rec["campaign_hash"] = payload["campaign_hash"]
    rec["host"] = socket.gethostname()
    rec["pid"] = os.getpid()
    rec["started_unix"] = time.time()
    t0 = time.perf_counter()
    try:
        result = resolve_runner(payload["runner"])(RunSpec(**payload["spec"]))
        rec.update(
            status="ok",
            metrics=result.metrics.to_dict(),
            statuses=dict(result.statuses),
            error=None,
            traceback=None,
        )
    except Exception as exc:  # a failing run is data, not a reason to stop the campaign
        rec.update(
            status="error",
            metrics=None,
            statuses=None,
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(),
        )
    rec["wall_s"] = time.perf_counter() - t0
    rec["finished_unix"] = time.time()
    return rec


def payload_of(item: RunItem, campaign: Campaign) -> dict[str, Any]:
    return {
        "run_id": item.run_id,
        "row": item.row.key,
        "index": item.index,
        "spec": asdict(item.spec),
        "runner": campaign.runner,
        "campaign_hash": campaign.hash,
    }


# --------------------------------------------------------------------------- result store


class ResultStore:
    """``DIR/campaign.json`` (identity of the campaign) and ``DIR/runs.jsonl`` (one line a run)."""

    def __init__(self, out_dir: str | Path, campaign: Campaign) -> None:
        self.dir = Path(out_dir)
        self.campaign = campaign
        self.runs_path = self.dir / RUNS_FILE
        self.meta_path = self.dir / META_FILE

    def open(self) -> None:
        """Create the directory, or check that it belongs to this campaign."""
        if self.dir.exists() and not self.dir.is_dir():
            raise CampaignError(f"{self.dir}: exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        if self.meta_path.exists():
            meta = json.loads(self.meta_path.read_text())
            if meta.get("hash") != self.campaign.hash:
                raise CampaignError(
                    f"{self.dir} holds results of a different campaign: it was started from "
                    f"{meta.get('source')!r} with hash {str(meta.get('hash'))[:12]}, but "
                    f"{self.campaign.source} now has hash {self.campaign.hash[:12]} (the file "
                    "was edited, or this is another campaign). Restore the file, or use a new "
                    "--out directory."
                )
        elif self.runs_path.exists():
            raise CampaignError(
                f"{self.dir}: has {RUNS_FILE} but no {META_FILE}; refusing to "
                "mix results of an unknown campaign"
            )
        else:
            meta = {
                "format": FORMAT_VERSION,
                "name": self.campaign.name,
                "source": self.campaign.source,
                "hash": self.campaign.hash,
                "created_unix": time.time(),
                "campaign": self.campaign.doc,
                "sessions": [],
            }
            _write_atomic(self.meta_path, json.dumps(meta, indent=2, default=str))
        # A run killed while its line was being written leaves a partial last line: end it so
        # the next record starts on its own line (the partial one is ignored when loading).
        if self.runs_path.exists() and self.runs_path.stat().st_size:
            with self.runs_path.open("rb+") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":
                    fh.write(b"\n")

    def records(self) -> dict[str, dict[str, Any]]:
        """The latest record of every run id (unparseable lines, e.g. a torn write, skipped)."""
        out: dict[str, dict[str, Any]] = {}
        if not self.runs_path.exists():
            return out
        with self.runs_path.open() as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(rec, dict) and "run_id" in rec:
                    out[rec["run_id"]] = rec
        return out

    def append(self, rec: dict[str, Any]) -> None:
        line = json.dumps(rec, default=_json_default) + "\n"
        with self.runs_path.open("a") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def add_session(self, session: dict[str, Any]) -> None:
        meta = json.loads(self.meta_path.read_text())
        meta.setdefault("sessions", []).append(session)
        _write_atomic(self.meta_path, json.dumps(meta, indent=2, default=str))

    def sessions(self) -> list[dict[str, Any]]:
        return list(json.loads(self.meta_path.read_text()).get("sessions", []))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- executors


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _ignore_sigint() -> None:
    # Ctrl-C goes to the whole process group: only the coordinator handles it (and stops the
    # pool), so a worker never reports a KeyboardInterrupt as a failed run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _inline(payloads: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for p in payloads:
        yield execute_run(p)


def _local(payloads: list[dict[str, Any]], workers: int) -> Iterator[dict[str, Any]]:
    """Process pool (spawned workers). A worker that dies (OOM, signal) breaks the pool: the
    runs still in flight are not recorded, the pool is rebuilt and they are submitted again."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    todo = {p["run_id"]: p for p in payloads}
    breaks = 0
    while todo:
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_ignore_sigint
        )
        try:
            futs = {pool.submit(execute_run, p): rid for rid, p in todo.items()}
            pending = set(futs)
            broken = False
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    try:
                        rec = f.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    todo.pop(futs[f], None)
                    yield rec
            if broken:
                breaks += 1
                if breaks > 3:
                    raise CampaignError(
                        f"the worker pool broke {breaks} times (a worker process died); "
                        f"{len(todo)} runs unfinished; rerun the same command to resume"
                    )
                print(
                    f"thex-sitl campaign: a worker died; restarting the pool ({len(todo)} runs left)",
                    file=sys.stderr,
                )
        finally:
            _stop_pool(pool)


def _stop_pool(pool: Any) -> None:
    procs = list(getattr(pool, "_processes", {}).values())  # private, but no public terminate
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            if p.is_alive():
                p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=5)


def _dask(payloads: list[dict[str, Any]], workers: int, scheduler: str | None) -> Iterator[dict[str, Any]]:
    """Submit to a dask.distributed scheduler (or a loopback LocalCluster of ``workers``
    single-threaded worker processes). A run whose worker died beyond dask's retries
    (KilledWorker) is recorded as failed."""
    try:
        import logging

        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise CampaignError("--executor dask needs dask.distributed: pip install 'thex-sitl[dask]'") from exc
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    session = uuid.uuid4().hex[:8]
    futs: dict[Any, dict[str, Any]] = {}
    try:
        futs = {
            client.submit(execute_run, p, key=f"thex-{session}-{p['run_id']}", pure=False): p
            for p in payloads
        }
        for f in as_completed(list(futs)):
            try:
                yield f.result()
            except Exception as exc:  # KilledWorker, lost scheduler, ...
                p = futs[f]
                yield {
                    "run_id": p["run_id"],
                    "row": p["row"],
                    "index": p["index"],
                    "seed": p["spec"]["seed"],
                    "campaign_hash": p["campaign_hash"],
                    "status": "error",
                    "metrics": None,
                    "statuses": None,
                    "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(),
                    "host": None,
                    "pid": None,
                    "started_unix": None,
                    "finished_unix": time.time(),
                    "wall_s": None,
                }
    finally:
        with contextlib.suppress(Exception):
            client.cancel(list(futs))
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------- campaign


@dataclass(frozen=True)
class CampaignOutcome:
    total: int  # runs in the campaign
    done_before: int  # runs already recorded when this session started
    ran: int  # runs finished in this session
    failed: int  # runs recorded as failed (all sessions)
    wall_s: float  # wall time of this session's runs
    sim_s: float  # simulated seconds of this session's runs
    interrupted: bool
    out_dir: Path


def run_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    report: bool = True,
    plots: bool = True,
) -> CampaignOutcome:
    """Run every run of ``campaign`` not yet recorded in ``out_dir``, then write the report.

    On KeyboardInterrupt the workers are stopped, the finished runs stay recorded and the
    outcome says ``interrupted`` (rerun to resume).
    """
    if executor not in EXECUTOR_CHOICES:
        raise CampaignError(f"executor must be one of {', '.join(EXECUTOR_CHOICES)}")
    if scheduler and executor != "dask":
        raise CampaignError("--scheduler needs --executor dask")
    workers = workers or default_workers()
    if workers < 1:
        raise CampaignError(f"--workers must be >= 1, got {workers}")
    store = ResultStore(out_dir, campaign)
    store.open()
    items = campaign.items()
    records = store.records()
    skip = {
        rid
        for rid, r in records.items()
        if r.get("status") == "ok" or (r.get("status") == "error" and not retry_failed)
    }
    todo = [it for it in items if it.run_id not in skip]
    # Longest runs first: a better finish on few workers (LPT); results do not depend on order.
    todo.sort(key=lambda it: -it.sim_duration_s)
    payloads = [payload_of(it, campaign) for it in todo]
    sim_of = {it.run_id: it.sim_duration_s for it in todo}
    ids = {it.run_id for it in items}
    failed = sum(1 for rid, r in records.items() if rid in ids and r.get("status") == "error" and rid in skip)

    bar = _progress(len(items), len(items) - len(todo), failed, campaign.name, progress)
    t0 = time.perf_counter()
    started = time.time()
    ran = 0
    sim_s = 0.0
    interrupted = False
    if executor == "inline":
        stream: Iterator[dict[str, Any]] = _inline(payloads)
    elif executor == "local":
        stream = _local(payloads, workers)
    else:
        stream = _dask(payloads, workers, scheduler)
    try:
        for rec in stream:
            store.append(rec)
            ran += 1
            sim_s += sim_of.get(rec["run_id"], 0.0)
            if rec["status"] != "ok":
                failed += 1
                bar.write(f"run {rec['run_id']} failed: {rec['error']}")
            bar.update(failed)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        with contextlib.suppress(Exception):
            stream.close()  # type: ignore[attr-defined]
        bar.close()
    wall = time.perf_counter() - t0
    store.add_session(
        {
            "started_unix": started,
            "wall_s": wall,
            "ran": ran,
            "sim_s": sim_s,
            "executor": executor,
            "workers": workers,
            "scheduler": scheduler,
            "interrupted": interrupted,
            "python": sys.version.split()[0],
        }
    )
    outcome = CampaignOutcome(
        len(items), len(items) - len(todo), ran, failed, wall, sim_s, interrupted, Path(out_dir)
    )
    if report and not interrupted:
        from thex_sitl.sim.report import write_report

        write_report(campaign, store, plots=plots)
    return outcome


class _Bar:
    """tqdm when available and wanted; a line per 5 % otherwise."""

    def __init__(self, total: int, initial: int, failed: int, name: str, enabled: bool) -> None:
        self.total, self.n, self.enabled = total, initial, enabled
        self._tqdm = None
        self._t0 = time.perf_counter()
        self._n0 = initial
        self._last = -1
        if enabled:
            try:
                from tqdm import tqdm

                self._tqdm = tqdm(
                    total=total,
                    initial=initial,
                    unit="run",
                    desc=name,
                    dynamic_ncols=True,
                    smoothing=0.05,
                    file=sys.stderr,
                )
                self._tqdm.set_postfix(failed=failed)
            except ImportError:
                pass

    def update(self, failed: int) -> None:
        self.n += 1
        if self._tqdm is not None:
            self._tqdm.set_postfix(failed=failed, refresh=False)
            self._tqdm.update(1)
        elif self.enabled:
            pct = int(100 * self.n / max(1, self.total)) // 5
            if pct != self._last:
                self._last = pct
                el = time.perf_counter() - self._t0
                rate = (self.n - self._n0) / el if el > 0 else 0.0
                eta = (self.total - self.n) / rate if rate > 0 else float("nan")
                print(f"{self.n}/{self.total} runs, {failed} failed, ETA {eta:.0f} s", file=sys.stderr)

    def write(self, msg: str) -> None:
        if self._tqdm is not None:
            self._tqdm.write(msg, file=sys.stderr)
        elif self.enabled:
            print(msg, file=sys.stderr)

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()


def _progress(total: int, initial: int, failed: int, name: str, enabled: bool) -> _Bar:
    return _Bar(total, initial, failed, name, enabled)
