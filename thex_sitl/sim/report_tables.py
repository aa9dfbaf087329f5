"""Campaign report, tables: each row's runs combined, the thesis' Tables 1 and 2 with our figures
beside the thesis' own, the selected-metrics table of ``[report] columns``, CSV.

Combining the runs of a row (e.g. 25): each run stores its RMS over its own samples; the row's
figure is the RMS over all samples of all runs,

    RMS_row = sqrt( Σ_i n_i RMS_i² / Σ_i n_i ) = sqrt( mean_i RMS_i² )

(the runs of a row share task, duration and reference, so every n_i is the same). Continuity and
timing columns: max |Δω| per step is the maximum over the row's runs (overall, and within
±``CONTACT_WINDOW_S`` of every contact make/break event); the QP time is the median of the runs'
medians and the median of their 99th percentiles (build + solve, µs, on the campaign's machine
with all workers busy; a single run's p99 is at the mercy of the OS scheduler, hence the median).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.campaign_spec import Campaign, Row
from thex_sitl.sim.report_thesis import (
    LEVEL_TITLE,
    MODEL_TITLE,
    NOISE_TITLE,
    RMS_COLS,
    RMS_HEAD,
    TASK_TITLE,
    THESIS_ROW_ORDER,
    THESIS_TABLES,
)


@dataclass(frozen=True)
class RowSummary:
    row: Row
    n_ok: int
    n_failed: int
    rms: dict[str, float | None]  # combined over the row's runs
    rms_min: dict[str, float | None]  # smallest per-run RMS
    rms_max: dict[str, float | None]  # largest per-run RMS
    max_domega_rad_s: float | None
    contact_max_domega_rad_s: float | None
    qp_median_us: float | None
    qp_p99_us: float | None
    solver_failures: int
    saturated_steps: int
    errors: tuple[str, ...]
    saturated_by: tuple[int, int, int] = (0, 0, 0)  # steps at a speed / rate / K-face bound
    steps: int = 0

    @property
    def thesis_key(self) -> tuple[str, str, str, str]:
        r = self.row
        return (r.level, r.task, r.noise, r.model_error)

    @property
    def thesis(self) -> tuple[float | None, ...] | None:
        return THESIS_TABLES.get(self.thesis_key)


def combine_rms(values: list[float]) -> float:
    """RMS over all samples of equally long runs from the runs' RMS values."""
    return math.sqrt(sum(v * v for v in values) / len(values))


def aggregate(campaign: Campaign, records: dict[str, dict[str, Any]]) -> list[RowSummary]:
    by_row: dict[str, list[dict[str, Any]]] = {r.key: [] for r in campaign.rows}
    for item in campaign.items():
        rec = records.get(item.run_id)
        if rec is not None:
            by_row[item.row.key].append(rec)
    out = []
    for row in campaign.rows:
        recs = by_row[row.key]
        ok = [r["metrics"] for r in recs if r.get("status") == "ok"]
        errs = tuple(r.get("error") or "?" for r in recs if r.get("status") != "ok")
        rms: dict[str, float | None] = {}
        lo: dict[str, float | None] = {}
        hi: dict[str, float | None] = {}
        for c in RMS_COLS:
            vals = [float(m[c]) for m in ok if m.get(c) is not None]
            rms[c] = combine_rms(vals) if vals else None
            lo[c] = min(vals) if vals else None
            hi[c] = max(vals) if vals else None

        def mx(key: str, ms: list[dict[str, Any]] = ok) -> float | None:
            vals = [float(m[key]) for m in ms if m.get(key) is not None]
            return max(vals) if vals else None

        med = [float(m["qp_time_median_us"]) for m in ok]
        p99 = [float(m["qp_time_p99_us"]) for m in ok]
        out.append(
            RowSummary(
                row,
                len(ok),
                len(errs),
                rms,
                lo,
                hi,
                mx("max_domega_rad_s"),
                mx("contact_max_domega_rad_s"),
                float(np.median(med)) if med else None,
                float(np.median(p99)) if p99 else None,
                sum(int(m["solver_failures"]) for m in ok),
                sum(int(m["saturated_steps"]) for m in ok),
                errs,
                (
                    sum(int(m.get("saturated_speed_steps", 0)) for m in ok),
                    sum(int(m.get("saturated_rate_steps", 0)) for m in ok),
                    sum(int(m.get("saturated_contact_steps", 0)) for m in ok),
                ),
                sum(int(m["steps"]) for m in ok),
            )
        )
    return out


def _order(summaries: list[RowSummary]) -> list[RowSummary]:
    """The thesis' row order first, other rows after in file order."""
    rank = {k: i for i, k in enumerate(THESIS_ROW_ORDER)}
    return sorted(summaries, key=lambda s: (rank.get(s.thesis_key, len(rank)),))


def _f(v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.3e}"


def _g(v: float | None, fmt: str = ".3f") -> str:
    return "–" if v is None else format(v, fmt)


def _baseline(summaries: list[RowSummary], s: RowSummary) -> RowSummary | None:
    r = s.row
    for b in summaries:
        br = b.row
        if (br.level, br.task, br.gains, br.setup, br.noise, br.model_error) == (
            r.level,
            r.task,
            r.gains,
            r.setup,
            "none",
            "none",
        ):
            return b
    return None


def markdown_tables(campaign: Campaign, summaries: list[RowSummary]) -> str:
    lines: list[str] = []
    variants = sorted({(s.row.gains, s.row.setup) for s in summaries})
    for level in ("acc", "jerk"):
        for gs, st in variants:
            rows = _order(
                [s for s in summaries if s.row.level == level and (s.row.gains, s.row.setup) == (gs, st)]
            )
            if not rows:
                continue
            title = (
                LEVEL_TITLE[level]
                + ("" if gs == "default" else f", gains '{gs}'")
                + ("" if st == "default" else f", setup '{st}'")
            )
            lines += [
                f"### {title}",
                "",
                "| Task | Noise | Model | | "
                + " | ".join(RMS_HEAD)
                + " | max \\|Δω\\| [rad/s] | at contact [rad/s] | QP median [µs] "
                "| QP p99 [µs] | saturated: speed, rate, K [% steps] | runs (failed) |",
                "|---|---|---|---|" + "---:|" * (len(RMS_HEAD) + 6),
            ]
            for s in rows:
                r = s.row
                head = f"| {TASK_TITLE[r.task]} | {NOISE_TITLE[r.noise]} | {MODEL_TITLE[r.model_error]}"
                lines.append(
                    f"{head} | ours | "
                    + " | ".join(_f(s.rms[c]) for c in RMS_COLS)
                    + f" | {_g(s.max_domega_rad_s)} | {_g(s.contact_max_domega_rad_s)} "
                    f"| {_g(s.qp_median_us, '.0f')} | {_g(s.qp_p99_us, '.0f')} "
                    f"| {_sat(s)} | {s.n_ok + s.n_failed} ({s.n_failed}) |"
                )
                th = s.thesis
                if th is not None:
                    lines.append("| | | | thesis | " + " | ".join(_f(v) for v in th) + " | | | | | | 25 |")
            lines.append("")
    # Degradation relative to each task's baseline: what the thesis' conclusions are about.
    lines += [
        "### Relative to the task's baseline (no noise, no model error)",
        "",
        "Each cell: our ratio RMS_row / RMS_baseline, the thesis' ratio in brackets; – where "
        f"the baseline is numerically zero (< {RATIO_FLOOR:g}) or absent.",
        "",
        "| Level | Task | Noise | Model | " + " | ".join(RMS_HEAD) + " |",
        "|---|---|---|---|" + "---:|" * len(RMS_HEAD),
    ]
    for s in _order(summaries):
        b = _baseline(summaries, s)
        if b is None or b is s:
            continue
        tb = THESIS_TABLES.get((s.row.level, s.row.task, "none", "none"))
        cells = []
        for i, c in enumerate(RMS_COLS):
            ours = _ratio(s.rms[c], b.rms[c])
            th = s.thesis
            theirs = _ratio(th[i], tb[i]) if th is not None and tb is not None else None
            cells.append(f"{_g(ours, '.2f')} ({_g(theirs, '.2f')})")
        r = s.row
        lines.append(
            f"| {r.level} | {TASK_TITLE[r.task]} | {NOISE_TITLE[r.noise]} | "
            f"{MODEL_TITLE[r.model_error]}{variant_note(r)} | " + " | ".join(cells) + " |"
        )
    lines.append("")
    return "\n".join(lines)


def variant_note(r: Row) -> str:
    """'' for the default gains and setup, else ' [gains, setup]'."""
    parts = [p for p, d in ((r.gains, "default"), (r.setup, "default")) if p != d]
    return f" [{', '.join(parts)}]" if parts else ""


def combine_column(name: str, values: list[float]) -> float:
    """A metric combined over a row's runs: RMS columns (``rms_*``) as :func:`combine_rms`,
    maxima (``max_*``, ``peak_*``, ``contact_max_*``) as the largest, anything else the mean."""
    if name.startswith("rms_"):
        return combine_rms(values)
    if name.startswith(("max_", "peak_", "contact_max_")):
        return max(values)
    return float(np.mean(values))


def columns_table(campaign: Campaign, records: dict[str, dict[str, Any]]) -> str:
    """The ``[report] columns`` table: one line per row (file order), each column combined over
    the row's finished runs (:func:`combine_column`); '' without columns."""
    cols = campaign.columns
    if not cols:
        return ""
    by_row: dict[str, list[dict[str, Any]]] = {r.key: [] for r in campaign.rows}
    for item in campaign.items():
        rec = records.get(item.run_id)
        if rec is not None and rec.get("status") == "ok":
            by_row[item.row.key].append(rec["metrics"])
    lines = [
        "### Selected metrics per row (`[report] columns`)",
        "",
        "rms_* combined as the RMS over all samples of the row's runs, max_*/peak_* the largest, "
        "others the mean over the runs.",
        "",
        "| Level | Task | Noise | Model | Gains | Setup | runs | " + " | ".join(cols) + " |",
        "|---|---|---|---|---|---|---:|" + "---:|" * len(cols),
    ]
    for row in campaign.rows:
        ms = by_row[row.key]
        cells = []
        for c in cols:
            vals = [float(m[c]) for m in ms if m.get(c) is not None]
            cells.append(_f(combine_column(c, vals)) if vals else "–")
        lines.append(
            f"| {row.level} | {TASK_TITLE[row.task]} | {NOISE_TITLE[row.noise] or '–'} | "
            f"{MODEL_TITLE[row.model_error] or '–'} | {row.gains} | {row.setup} | "
            f"{len(ms)} | " + " | ".join(cells) + " |"
        )
    lines.append("")
    return "\n".join(lines)


def _sat(s: RowSummary) -> str:
    """Shares of the row's steps at a speed, rate and contact-stability bound, in %."""
    if not s.steps:
        return "–"
    return ", ".join(f"{100 * n / s.steps:.2g}" for n in s.saturated_by)


RATIO_FLOOR = 1e-9  # a baseline below this is numerically zero: no meaningful ratio


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not b > RATIO_FLOOR:
        return None
    return a / b


def write_csv(summaries: list[RowSummary], records: dict[str, dict[str, Any]], out_dir: Path) -> list[Path]:
    p_rows = out_dir / "tables.csv"
    with p_rows.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "level",
                "task",
                "noise",
                "model_error",
                "gains",
                "setup",
                "runs_ok",
                "runs_failed",
                *RMS_COLS,
                *(f"{c}_min" for c in RMS_COLS),
                *(f"{c}_max" for c in RMS_COLS),
                "max_domega_rad_s",
                "contact_max_domega_rad_s",
                "qp_median_us",
                "qp_p99_us",
                "solver_failures",
                "saturated_steps",
                "saturated_speed_steps",
                "saturated_rate_steps",
                "saturated_contact_steps",
                *(f"thesis_{c}" for c in RMS_COLS),
            ]
        )
        for s in _order(summaries):
            r = s.row
            th = s.thesis or (None,) * len(RMS_COLS)
            w.writerow(
                [
                    r.level,
                    r.task,
                    r.noise,
                    r.model_error,
                    r.gains,
                    r.setup,
                    s.n_ok,
                    s.n_failed,
                    *(_c(s.rms[c]) for c in RMS_COLS),
                    *(_c(s.rms_min[c]) for c in RMS_COLS),
                    *(_c(s.rms_max[c]) for c in RMS_COLS),
                    _c(s.max_domega_rad_s),
                    _c(s.contact_max_domega_rad_s),
                    _c(s.qp_median_us),
                    _c(s.qp_p99_us),
                    s.solver_failures,
                    s.saturated_steps,
                    *s.saturated_by,
                    *(_c(v) for v in th),
                ]
            )
    p_runs = out_dir / "runs.csv"
    keys: list[str] = []
    for rec in records.values():
        for k in rec.get("metrics") or {}:
            if k not in keys:
                keys.append(k)
    with p_runs.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run_id", "row", "index", "seed", "status", "wall_s", *keys, "error"])
        for rid in sorted(records):
            rec = records[rid]
            m = rec.get("metrics") or {}
            w.writerow(
                [
                    rid,
                    rec.get("row"),
                    rec.get("index"),
                    rec.get("seed"),
                    rec.get("status"),
                    _c(rec.get("wall_s")),
                    *(_c(m.get(k)) for k in keys),
                    rec.get("error") or "",
                ]
            )
    return [p_rows, p_runs]


def _c(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6e}"
    return v
