"""Campaign files: many closed-loop runs (tasks × levels × noise × model error × gains × seeds).

A campaign file (TOML, see ``sitl_models/campaigns/thesis_tables.toml``) describes *rows*
(one combination of level, task, noise, model error, gain set and setup) and how many runs each row
gets. Every run has a stable identity ``run_id = "<level>/<task>/<noise>/<model>/<gains>/<i>"``
and its own seed, spawned from the campaign seed with ``numpy.random.SeedSequence``:

    seed(run) = SeedSequence(entropy=campaign_seed, spawn_key=words(identity)).generate_state(2)

where ``words`` are four 32-bit words of the SHA-256 of the identity text. The seed therefore
depends only on the campaign seed and the run's identity, never on the worker count, the
executor or the order in which runs finish. With ``common_random_numbers = true`` (the default)
the identity used for the seed leaves out the level and the gain set, so the acceleration- and
jerk-level twins of a run see the same model-error draw and the same noise sequence (a paired
comparison of the two levels); with ``false`` every run gets a distinct seed.

Setups (``[setup.<name>]``, grid key ``setups``) change the run rather than the controller:
control rate, motor model, model-error size, vehicle file, initial offset of the vehicle from
the reference. A row of a non-default setup has the key ``<level>/<task>/<noise>/<model>/<gains>/
<setup>``; rows of the default setup keep the five-part key (and so their run ids and seeds).
With common random numbers the seed also leaves out the setup: every setup of a row sees the
same draws (e.g. the same uniform factors scaled to another ``model_error_max``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, cast

import numpy as np

from thex_sitl.control.solvers import DEFAULT_SOLVER, SOLVER_NAMES
from thex_sitl.errors import InputError
from thex_sitl.sim.spec import (
    MODEL_ERROR_CHOICES,
    NOISE_CHOICES,
    PLANT_CHOICES,
    Level,
    ModelError,
    Motors,
    Noise,
    PlantBackend,
    RunSpec,
    Solver,
)
from thex_sitl.tomlio import read_toml

LEVEL_CHOICES = ("acc", "jerk")
TASK_CHOICES = ("unconstrained", "constrained", "push-and-slide")
DEFAULT_RUNNER = "thex_sitl.sim.runner:run"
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
_GRID_KEYS = {"levels", "tasks", "noise", "model_error", "gains", "setups", "runs"}
_TOP_KEYS = {"campaign", "noise_power", "gains", "setup", "grid", "report"}
_REPORT_KEYS = {"trace_task", "columns"}
# [setup.<name>]: RunSpec fields a setup may set (the others come from [campaign]).
SETUP_KEYS = (
    "control_rate_hz",
    "motors",
    "model_error_max",
    "vehicle",
    "initial_offset_m",
    "initial_offset_rpy_deg",
)
MOTOR_CHOICES = ("ideal", "first_order")


class CampaignError(InputError):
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
    setup: str = "default"

    @property
    def key(self) -> str:
        base = f"{self.level}/{self.task}/{self.noise}/{self.model_error}/{self.gains}"
        return base if self.setup == "default" else f"{base}/{self.setup}"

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
    setups: dict[str, dict[str, Any]]  # name -> RunSpec overrides (SETUP_KEYS), "default": {}
    common_random_numbers: bool
    model_error_max: float
    solver: str
    motors: str
    plant: str
    duration_s: float | None
    runner: str
    trace_task: str | None
    columns: tuple[str, ...]  # [report] columns: RunMetrics fields of the extra table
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
            setup = self.setups[row.setup]
            for i in range(row.runs):
                # the parser checked every choice (casts: the file's strings as RunSpec's Literals)
                spec = RunSpec(
                    task=row.task,
                    level=cast(Level, row.level),
                    noise=cast(Noise, row.noise),
                    model_error=cast(ModelError, row.model_error),
                    model_error_max=setup.get("model_error_max", self.model_error_max),
                    seed=self.run_seed(row, i),
                    solver=cast(Solver, self.solver),
                    motors=cast(Motors, setup.get("motors", self.motors)),
                    plant=cast(PlantBackend, self.plant),
                    duration_s=self.duration_s,
                    controller=dict(self.gains[row.gains]),
                    vehicle=setup.get("vehicle", self.vehicle),
                    **{
                        k: setup[k]
                        for k in ("control_rate_hz", "initial_offset_m", "initial_offset_rpy_deg")
                        if k in setup
                    },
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


def _vehicle(v: Any, source: str, where: str) -> str | None:
    """A vehicle file named relative to the campaign file, checked to exist."""
    if v is None:
        return None
    if not isinstance(v, str):
        raise CampaignError(f"{where}: expected a file name, got {v!r}")
    path = str(Path(source).parent / v)
    if not Path(path).is_file():
        raise CampaignError(f"{where}: no such file {path} (relative paths start at the campaign file)")
    return path


def _no_dotted_name(table: dict[str, Any], where: str) -> None:
    """A sub-table inside [gains.<name>] / [setup.<name>] means a '.' in the name."""
    for k, v in table.items():
        if isinstance(v, dict):
            raise CampaignError(
                f"{where}.{k}: a table inside a named set; a name may not contain "
                "'.' (TOML reads [gains.a.b] as table b inside a): write a_b"
            )


def _vec3(v: Any, where: str) -> tuple[float, float, float]:
    if (
        not isinstance(v, list)
        or len(v) != 3
        or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    ):
        raise CampaignError(f"{where}: expected three finite numbers, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


def parse_setups(doc: Any, source: str) -> dict[str, dict[str, Any]]:
    """The [setup.<name>] tables: validated RunSpec overrides (SETUP_KEYS)."""
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise CampaignError(f"{source} [setup]: expected tables [setup.<name>] of run settings")
    out: dict[str, dict[str, Any]] = {"default": {}}
    for name, table in doc.items():
        where = f"{source} [setup.{name}]"
        if "/" in name:
            raise CampaignError(f"{where}: a setup name may not contain '/'")
        if name == "default":
            raise CampaignError(f"{where}: 'default' is the campaign's own setup; pick another name")
        _no_dotted_name(table, where)
        _unknown(table, set(SETUP_KEYS), where)
        st: dict[str, Any] = {}
        for k, v in table.items():
            if k == "control_rate_hz":
                if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                    raise CampaignError(f"{where}.control_rate_hz: expected Hz > 0, got {v!r}")
                st[k] = float(v)
            elif k == "motors":
                st[k] = _strs(v, f"{where}.motors", MOTOR_CHOICES)[0]
            elif k == "model_error_max":
                if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v < 1.0:
                    raise CampaignError(f"{where}.model_error_max: expected 0 <= value < 1, got {v!r}")
                st[k] = float(v)
            elif k == "vehicle":
                st[k] = _vehicle(v, source, f"{where}.vehicle")
            else:
                st[k] = _vec3(v, f"{where}.{k}")
        out[name] = st
    return out


def _check_inputs(
    vehicle: str | None, setups: dict[str, dict[str, Any]], rows: dict[str, tuple[Row, int]], source: str
) -> None:
    """Every vehicle file the runs would fly and every task, validated before the first run
    (a bad file fails here in one line, not in every run)."""
    from thex_sitl.model.params import ParameterError, load_vehicle
    from thex_sitl.sim.task import TaskError, load_task

    for name, st in [("campaign", {"vehicle": vehicle}), *setups.items()]:
        path = st.get("vehicle")
        if path is None:
            continue
        where = f"{source} [campaign].vehicle" if name == "campaign" else f"{source} [setup.{name}].vehicle"
        try:
            load_vehicle(path)
        except ParameterError as exc:
            raise CampaignError(f"{where}: {exc}") from None
    for task in sorted({r.task for r, _ in rows.values()}):
        try:
            load_task(task)
        except TaskError as exc:
            raise CampaignError(f"{source}: task {task!r}: {exc}") from None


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
    solver = _strs(c.get("solver", DEFAULT_SOLVER), f"{source} [campaign].solver", SOLVER_NAMES)[0]
    motors = _strs(c.get("motors", "ideal"), f"{source} [campaign].motors", MOTOR_CHOICES)[0]
    plant = _strs(c.get("plant", "native"), f"{source} [campaign].plant", PLANT_CHOICES)[0]
    vehicle = _vehicle(c.get("vehicle"), source, f"{source} [campaign].vehicle")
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
        _no_dotted_name(table, f"{source} [gains.{name}]")
        for level in LEVEL_CHOICES:  # unknown keys / bad values now, not in a worker later
            try:
                config_from_dict(table, source=f"{source} [gains.{name}]", level=level)
            except (ValueError, TypeError) as exc:
                raise CampaignError(str(exc)) from exc
        gains[name] = dict(table)
    setups = parse_setups(doc.get("setup", {}), source)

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
        written = _strs(g["tasks"], f"{where}.tasks")
        tasks = [t.replace("_", "-") for t in written]  # push_and_slide: push-and-slide
        for t, t_written in zip(tasks, written, strict=True):
            if t not in TASK_CHOICES:
                kind = (
                    "task files are not taken in a campaign, only the shipped tasks: "
                    if t_written.endswith(".toml")
                    else ""
                )
                raise CampaignError(
                    f"{where}.tasks: unknown task {t_written!r} ({kind}valid: {', '.join(TASK_CHOICES)})"
                )
        noises = _strs(g.get("noise", "none"), f"{where}.noise", NOISE_CHOICES)
        models = _strs(g.get("model_error", "none"), f"{where}.model_error", MODEL_ERROR_CHOICES)
        gsets = _strs(g.get("gains", "default"), f"{where}.gains", gains)
        ssets = _strs(g.get("setups", "default"), f"{where}.setups", setups)
        g_runs = _int(g.get("runs", runs), f"{where}.runs", 1)
        for level, task, noise, model, gs, st in itertools.product(
            levels, tasks, noises, models, gsets, ssets
        ):
            n = g_runs
            if det_runs is not None and noise == "none" and model == "none":
                n = det_runs
            row = Row(level, task, noise, model, gs, n, st)
            if row.key in rows and rows[row.key][0].runs != n:
                raise CampaignError(
                    f"{where}: row {row.key} also in grid #{rows[row.key][1]} "
                    f"with a different number of runs ({rows[row.key][0].runs} vs {n})"
                )
            rows.setdefault(row.key, (row, gi))

    used = {r.setup for r, _ in rows.values()}
    unused = sorted(set(setups) - used - {"default"})
    if unused:
        what = ", ".join(
            f"[setup.{n}]" + (f" (vehicle {setups[n]['vehicle']})" if "vehicle" in setups[n] else "")
            for n in unused
        )
        raise CampaignError(f"{source}: {what} is defined but no [[grid]] lists it in 'setups'")
    _check_inputs(vehicle, setups, rows, source)

    report = doc.get("report", {})
    if not isinstance(report, dict):
        raise CampaignError(f"{source} [report]: expected a table")
    _unknown(report, _REPORT_KEYS, f"{source} [report]")
    trace_task = report.get("trace_task")
    if trace_task is not None:
        trace_task = _strs(trace_task, f"{source} [report].trace_task", TASK_CHOICES)[0]
    columns: tuple[str, ...] = ()
    if "columns" in report:
        from thex_sitl.sim.metrics import RunMetrics

        valid = [f.name for f in fields(RunMetrics) if f.name not in ("vehicle", "vehicle_file")]
        columns = tuple(_strs(report["columns"], f"{source} [report].columns", valid))

    return Campaign(
        name=str(c.get("name", Path(source).stem)),
        description=str(c.get("description", "")),
        seed=seed,
        rows=tuple(r for r, _ in rows.values()),
        gains=gains,
        setups=setups,
        common_random_numbers=crn,
        model_error_max=float(mem),
        solver=solver,
        motors=motors,
        plant=plant,
        duration_s=None if dur is None else float(dur),
        runner=runner,
        trace_task=trace_task,
        columns=columns,
        vehicle=vehicle,
        hash=campaign_hash(doc),
        source=source,
        doc=doc,
    )
