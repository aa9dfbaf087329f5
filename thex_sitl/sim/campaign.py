"""Campaigns: run every run of a campaign file (thex_sitl.sim.campaign_spec) not yet recorded
in its result store (thex_sitl.sim.campaign_store), locally, inline or on dask, then write the
report (thex_sitl.sim.report).

Nothing is lost: the coordinating process appends one JSON line per finished run to
``DIR/runs.jsonl`` (flushed and fsync'ed) as soon as the run finishes; a rerun of the same
command skips every run already recorded. A run that raises is recorded with its traceback
(status ``"error"``) and does not stop the others; ``retry_failed`` reruns those.

The names of the campaign file and the store are re-exported here (``load_campaign``,
``Campaign``, ``ResultStore``, ...), so ``thex_sitl.sim.campaign`` stays the one import of the
campaign machinery; no module of thex_sitl.sim imports it (no cycle with the report).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import socket
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from thex_sitl.sim.campaign_spec import (
    CORE_NOISE_POWER,
    DEFAULT_RUNNER,
    LEVEL_CHOICES,
    TASK_CHOICES,
    Campaign,
    CampaignError,
    Row,
    RunItem,
    campaign_hash,
    load_campaign,
    parse_campaign,
    spawn_seed,
)
from thex_sitl.sim.campaign_store import FORMAT_VERSION, META_FILE, RUNS_FILE, ResultStore
from thex_sitl.sim.report import write_report
from thex_sitl.sim.spec import RunSpec

__all__ = [
    "CORE_NOISE_POWER",
    "DEFAULT_RUNNER",
    "EXECUTOR_CHOICES",
    "FORMAT_VERSION",
    "LEVEL_CHOICES",
    "META_FILE",
    "RUNS_FILE",
    "TASK_CHOICES",
    "Campaign",
    "CampaignError",
    "CampaignOutcome",
    "ResultStore",
    "Row",
    "RunItem",
    "campaign_hash",
    "default_workers",
    "execute_run",
    "load_campaign",
    "parse_campaign",
    "payload_of",
    "resolve_runner",
    "run_campaign",
    "spawn_seed",
]

EXECUTOR_CHOICES = ("local", "dask", "inline")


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
