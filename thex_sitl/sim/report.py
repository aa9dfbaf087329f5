"""Campaign report: the thesis' Tables 1 and 2 with our figures beside the thesis' own, CSV, plots.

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
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.campaign import Campaign, ResultStore, Row

RMS_COLS = ("rms_x", "rms_y", "rms_z", "rms_phi", "rms_theta", "rms_psi", "rms_wrench")
RMS_HEAD = ("RMS_x", "RMS_y", "RMS_z", "RMS_φ", "RMS_θ", "RMS_ψ", "RMS_wrench")
TIMING_KEYS = ("qp_time_median_us", "qp_time_p99_us")  # wall-clock: differ between repeats
LEVEL_TITLE = {"acc": "Table 1 — acceleration level", "jerk": "Table 2 — jerk level"}
TASK_TITLE = {
    "unconstrained": "Unconstrained",
    "constrained": "Constrained",
    "push-and-slide": "Push-and-slide",
}
NOISE_TITLE = {"none": "", "ft": "FT", "imu": "IMU"}
MODEL_TITLE = {"none": "", "M": "M", "G": "G"}

_: float | None = None
# The thesis' section 5 (Tables 1 and 2), verbatim: (level, task, noise, model) -> RMS_x, RMS_y,
# RMS_z (m), RMS_φ, RMS_θ, RMS_ψ (rad), RMS_wrench (N); None where the thesis has no entry.
THESIS_TABLES: dict[tuple[str, str, str, str], tuple[float | None, ...]] = {
    ("acc", "unconstrained", "none", "none"): (
        7.6160e-05,
        7.7074e-05,
        7.9361e-05,
        1.4281e-06,
        1.4281e-06,
        1.4281e-06,
        _,
    ),
    ("acc", "unconstrained", "none", "M"): (
        3.4465e-04,
        3.5089e-04,
        0.0390,
        3.5083e-06,
        2.9975e-06,
        2.4185e-06,
        _,
    ),
    ("acc", "unconstrained", "none", "G"): (0.0021, 0.0023, 0.0092, 0.0220, 0.0278, 0.0058, _),
    ("acc", "constrained", "none", "none"): (
        0.0721,
        1.2981e-04,
        6.9846e-05,
        6.1939e-09,
        1.1782e-07,
        2.2882e-07,
        0.4820,
    ),
    ("acc", "constrained", "ft", "none"): (
        0.0721,
        0.0721,
        0.0721,
        1.0186e-07,
        4.8758e-06,
        3.4030e-06,
        0.9773,
    ),
    ("acc", "constrained", "none", "M"): (
        0.0721,
        9.0662e-05,
        0.0383,
        2.5929e-08,
        3.6809e-05,
        2.0635e-07,
        0.5086,
    ),
    ("acc", "constrained", "none", "G"): (0.0721, 0.0048, 0.0089, 0.0234, 0.0301, 0.0058, 0.5153),
    ("acc", "push-and-slide", "none", "none"): (
        0.0822,
        0.0015,
        5.4404e-04,
        1.4074e-07,
        1.4100e-06,
        3.7469e-04,
        0.6484,
    ),
    ("acc", "push-and-slide", "ft", "none"): (
        0.0822,
        0.0019,
        0.0025,
        3.1741e-07,
        7.7199e-06,
        3.8939e-04,
        1.2351,
    ),
    ("acc", "push-and-slide", "none", "M"): (
        0.0822,
        0.0014,
        0.0378,
        3.9899e-07,
        4.6644e-05,
        3.7784e-04,
        0.7129,
    ),
    ("acc", "push-and-slide", "none", "G"): (0.0822, 0.0077, 0.0090, 0.0241, 0.0315, 0.0058, 0.7978),
    ("jerk", "unconstrained", "none", "none"): (
        0.0097,
        0.0097,
        0.0097,
        3.5943e-04,
        3.5943e-04,
        3.5943e-04,
        _,
    ),
    ("jerk", "unconstrained", "imu", "none"): (0.0102, 0.0115, 0.0117, 0.0017, 0.0016, 0.0016, _),
    ("jerk", "unconstrained", "none", "M"): (0.0097, 0.0097, 0.0103, 3.5943e-04, 3.5943e-04, 3.5943e-04, _),
    ("jerk", "unconstrained", "none", "G"): (0.0098, 0.0098, 0.0100, 0.0081, 0.0082, 0.0021, _),
    ("jerk", "constrained", "none", "none"): (
        0.0721,
        2.3970e-15,
        0.0027,
        1.8334e-15,
        3.5860e-10,
        6.9624e-16,
        0.4244,
    ),
    ("jerk", "constrained", "ft", "none"): (
        0.0721,
        6.2053e-04,
        0.0027,
        6.9051e-10,
        2.0350e-06,
        3.4139e-06,
        0.5346,
    ),
    ("jerk", "constrained", "imu", "none"): (0.0721, 0.0048, 0.0059, 0.0016, 0.0013, 0.0016, 0.4974),
    ("jerk", "constrained", "none", "M"): (
        0.0721,
        2.5201e-15,
        0.0035,
        1.6267e-15,
        4.8870e-10,
        7.1695e-16,
        0.4315,
    ),
    ("jerk", "constrained", "none", "G"): (0.0721, 5.9002e-04, 0.0028, 0.0103, 0.0104, 0.0026, 0.4267),
    ("jerk", "push-and-slide", "none", "none"): (
        0.0822,
        0.0048,
        0.0033,
        3.3051e-07,
        1.1002e-05,
        5.4574e-04,
        0.7320,
    ),
    ("jerk", "push-and-slide", "ft", "none"): (
        0.0822,
        0.0050,
        0.0033,
        5.1955e-07,
        1.3260e-05,
        6.5297e-04,
        0.7872,
    ),
    ("jerk", "push-and-slide", "imu", "none"): (0.0823, 0.0053, 0.0066, 0.0013, 0.0012, 0.0017, 0.8086),
    ("jerk", "push-and-slide", "none", "M"): (
        0.0822,
        0.0046,
        0.0043,
        1.1999e-07,
        1.0256e-05,
        5.5056e-04,
        0.7715,
    ),
    ("jerk", "push-and-slide", "none", "G"): (0.0822, 0.0051, 0.0035, 0.0119, 0.0120, 0.0031, 0.7315),
}
THESIS_ROW_ORDER = list(THESIS_TABLES)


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
                (sum(int(m.get("saturated_speed_steps", 0)) for m in ok),
                 sum(int(m.get("saturated_rate_steps", 0)) for m in ok),
                 sum(int(m.get("saturated_contact_steps", 0)) for m in ok)),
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
        if (br.level, br.task, br.gains, br.noise, br.model_error) == (
            r.level,
            r.task,
            r.gains,
            "none",
            "none",
        ):
            return b
    return None


def markdown_tables(campaign: Campaign, summaries: list[RowSummary]) -> str:
    lines: list[str] = []
    gain_sets = sorted({s.row.gains for s in summaries})
    for level in ("acc", "jerk"):
        for gs in gain_sets:
            rows = _order([s for s in summaries if s.row.level == level and s.row.gains == gs])
            if not rows:
                continue
            title = LEVEL_TITLE[level] + ("" if gs == "default" else f", gains '{gs}'")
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
                    lines.append("| | | | thesis | " + " | ".join(_f(v) for v in th)
                                 + " | | | | | | 25 |")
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
            f"{MODEL_TITLE[r.model_error]} | " + " | ".join(cells) + " |"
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


def write_report(
    campaign: Campaign, store: ResultStore, plots: bool = True, traces: bool = True
) -> list[Path]:
    """tables.md, tables.csv, runs.csv and (plots) bars_rms.png, bars_continuity.png,
    propeller_traces.png in the store's directory."""
    out_dir = store.dir
    records = store.records()
    ids = {it.run_id for it in campaign.items()}
    records = {k: v for k, v in records.items() if k in ids}
    summaries = aggregate(campaign, records)
    paths = write_csv(summaries, records, out_dir)
    trace_note = ""
    if plots:
        paths.append(plot_bars(summaries, out_dir / "bars_rms.png"))
        paths.append(plot_continuity(summaries, out_dir / "bars_continuity.png"))
        if traces:
            p, trace_note = plot_traces(campaign, records, out_dir / "propeller_traces.png")
            if p is not None:
                paths.append(p)
    n_fail = sum(s.n_failed for s in summaries)
    n_ok = sum(s.n_ok for s in summaries)
    sessions = store.sessions()
    wall = sum(float(s.get("wall_s", 0.0)) for s in sessions)
    text = [
        f"# Campaign `{campaign.name}`",
        "",
        campaign.description,
        "",
        f"- campaign file: `{Path(campaign.source).name}` (hash `{campaign.hash[:12]}`), "
        f"seed {campaign.seed}, common random numbers across levels/gains: "
        f"{'yes' if campaign.common_random_numbers else 'no'}",
        f"- runs: {n_ok} finished, {n_fail} failed, of {len(ids)}; "
        f"{len(sessions)} session(s), {wall:.0f} s wall time in total "
        f"({', '.join(str(s.get('executor')) + '×' + str(s.get('workers')) for s in sessions)})",
        f"- model error ±{100 * campaign.model_error_max:.0f} %, solver {campaign.solver}, "
        f"{campaign.motors} motors, {campaign.plant} plant"
        + (f", duration override {campaign.duration_s} s" if campaign.duration_s else ""),
        "- rows without noise and model error are deterministic; their run count is in the `runs` column",
        "",
        "Combination over the runs of a row: RMS over all samples of all runs, "
        "`sqrt(mean_i RMS_i²)` (equal-length runs). max |Δω| = largest change of a commanded "
        "propeller speed between two control steps, maximum over the runs (overall / within "
        "±50 ms of contact make/break). QP time: build + solve, median of the runs' medians / "
        "median of their 99th percentiles. Thesis rows: section 5, Tables 1-2 (25 runs each).",
        "",
        markdown_tables(campaign, summaries),
    ]
    if n_fail:
        text += ["### Failed runs", ""]
        for s in summaries:
            for e in s.errors:
                text.append(f"- {s.row.key}: {e}")
        text.append("")
    if plots:
        text += [
            "### Plots",
            "",
            "- `bars_rms.png`: RMS per condition, both levels, ours "
            "(solid) and the thesis' (hatched), log scale",
            "- `bars_continuity.png`: max |Δω| per step (overall, around contact) and QP time per condition",
            f"- `propeller_traces.png`: {trace_note}",
            "",
        ]
    p_md = out_dir / "tables.md"
    p_md.write_text("\n".join(text))
    (out_dir / "summary.json").write_text(
        json.dumps(
            {"runs": len(ids), "ok": n_ok, "failed": n_fail, "wall_s": wall, "sessions": sessions},
            indent=2,
            default=str,
        )
    )
    return [p_md, *paths]


# --------------------------------------------------------------------------- plots


def _cond_label(r: Row) -> str:
    parts = [TASK_TITLE[r.task]]
    parts.append(NOISE_TITLE[r.noise] or "–")
    parts.append(MODEL_TITLE[r.model_error] or "–")
    return " / ".join(parts) + ("" if r.gains == "default" else f" [{r.gains}]")


def _conditions(summaries: list[RowSummary]) -> list[tuple[str, str, str, str]]:
    seen: list[tuple[str, str, str, str]] = []
    order = {k[1:]: i for i, k in enumerate(THESIS_ROW_ORDER)}
    for s in summaries:
        c = (s.row.task, s.row.noise, s.row.model_error, s.row.gains)
        if c not in seen:
            seen.append(c)
    return sorted(seen, key=lambda c: (order.get(c[:3], len(order)), c[3]))


BAR_FLOOR = 1e-10


def plot_bars(summaries: list[RowSummary], path: Path) -> Path:
    """One panel per RMS column; per condition the acc and jerk bars, ours and the thesis'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = _conditions(summaries)
    by = {(s.row.level, s.row.task, s.row.noise, s.row.model_error, s.row.gains): s for s in summaries}
    fig, axes = plt.subplots(len(RMS_COLS), 1, figsize=(max(8.0, 0.7 * len(conds) + 2), 17), sharex=True)
    x = np.arange(len(conds))
    width = 0.2
    colors = {"acc": "tab:blue", "jerk": "tab:orange"}
    units = ["m", "m", "m", "rad", "rad", "rad", "N"]
    for ci, (col, ax) in enumerate(zip(RMS_COLS, axes, strict=True)):
        for li, level in enumerate(("acc", "jerk")):
            ours, theirs = [], []
            for c in conds:
                s = by.get((level, *c))
                ours.append(np.nan if s is None or s.rms[col] is None else s.rms[col])
                th = THESIS_TABLES.get((level, *c[:3])) if s is not None else None
                theirs.append(np.nan if th is None or th[ci] is None else th[ci])
            off = (li - 0.5) * 2 * width
            ax.bar(x + off - width / 2, ours, width, color=colors[level], label=f"{level} (ours)")
            ax.bar(
                x + off + width / 2,
                theirs,
                width,
                color="white",
                edgecolor=colors[level],
                hatch="///",
                label=f"{level} (thesis)",
            )
        ax.set_yscale("log")
        lo, hi = ax.get_ylim()
        if lo < BAR_FLOOR < hi:  # numerically-zero figures would squash the useful decades
            ax.set_ylim(bottom=BAR_FLOOR)
        ax.set_ylabel(f"{RMS_HEAD[ci]} [{units[ci]}]")
        ax.grid(axis="y", which="major", color="0.85", lw=0.6)
        ax.set_axisbelow(True)
    axes[0].legend(ncol=4, fontsize=8, loc="lower left", bbox_to_anchor=(0, 1.02))
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(
        [_cond_label(Row("acc", *c[:3], c[3], 1)) for c in conds], rotation=35, ha="right", fontsize=8
    )
    fig.suptitle(
        f"RMS errors per condition (task / noise / model error); log scale, axes cut at {BAR_FLOOR:g}",
        y=0.995,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_continuity(summaries: list[RowSummary], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = _conditions(summaries)
    by = {(s.row.level, s.row.task, s.row.noise, s.row.model_error, s.row.gains): s for s in summaries}
    panels = [
        ("max_domega_rad_s", "max |Δω| per step [rad/s]"),
        ("contact_max_domega_rad_s", "max |Δω| per step,\n±50 ms of contact [rad/s]"),
        ("qp_median_us", "QP time median [µs]"),
        ("qp_p99_us", "QP time p99 [µs]"),
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(8.0, 0.6 * len(conds) + 2), 11), sharex=True)
    x = np.arange(len(conds))
    w = 0.38
    for (attr, label), ax in zip(panels, axes, strict=True):
        for li, (level, color) in enumerate((("acc", "tab:blue"), ("jerk", "tab:orange"))):
            vals = []
            for c in conds:
                s = by.get((level, *c))
                v = None if s is None else getattr(s, attr)
                vals.append(np.nan if v is None else v)
            ax.bar(x + (li - 0.5) * w, vals, w, color=color, label=level)
        ax.set_ylabel(label, fontsize=9)
        if attr.endswith("domega_rad_s"):
            ax.set_yscale("log")
        ax.grid(axis="y", color="0.85", lw=0.6)
        ax.set_axisbelow(True)
    axes[0].legend(fontsize=8)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(
        [_cond_label(Row("acc", *c[:3], c[3], 1)) for c in conds], rotation=35, ha="right", fontsize=8
    )
    fig.suptitle("Propeller-speed continuity and QP time per condition")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _trace_items(campaign: Campaign) -> list[Any]:
    """One representative run per level: the baseline of the trace task (first contact task)."""
    tasks = (
        [campaign.trace_task]
        if campaign.trace_task
        else [
            t
            for t in ("constrained", "push-and-slide", "unconstrained")
            if any(r.task == t for r in campaign.rows)
        ]
    )
    if not tasks:
        return []
    task = tasks[0]
    items = campaign.items()
    out = []
    for level in ("acc", "jerk"):
        cands = [it for it in items if it.row.level == level and it.row.task == task]
        if not cands:
            continue
        base = [it for it in cands if it.row.deterministic and it.row.gains == "default"]
        out.append((base or cands)[0])
    return out


def plot_traces(
    campaign: Campaign, records: dict[str, dict[str, Any]], path: Path
) -> tuple[Path | None, str]:
    """Re-run one representative run per level (same seed) and plot the commanded propeller
    speeds around the first contact making and the last contact breaking."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from thex_sitl.sim.runner import run

    items = _trace_items(campaign)
    if not items:
        return None, "no runs to trace"
    results = []
    checks = []
    for it in items:
        res = run(it.spec)
        results.append((it, res))
        rec = records.get(it.run_id)
        if rec is not None and rec.get("status") == "ok":
            same = all(
                _same(res.metrics.to_dict()[k], rec["metrics"][k])
                for k in rec["metrics"]
                if k not in TIMING_KEYS
            )
            checks.append(f"{it.run_id}: {'identical to' if same else 'DIFFERS from'} the campaign's record")
    half = 0.3
    fig, axes = plt.subplots(2 * len(results), 2, figsize=(12, 3.2 * 2 * len(results)), squeeze=False)
    for li, (it, res) in enumerate(results):
        log = res.log
        t = log.t_s
        ev = np.flatnonzero(np.diff(log.true_contact.astype(np.int8)) != 0) + 1
        makes = [e for e in ev if log.true_contact[e]]
        breaks = [e for e in ev if not log.true_contact[e]]
        windows = []
        if makes:
            windows.append(("contact made", t[makes[0]]))
        if breaks:
            windows.append(("contact broken", t[breaks[-1]]))
        if not windows:
            windows = [("whole run (no contact event)", None)]
        d = np.abs(np.diff(log.omega_cmd, axis=0)).max(axis=1)
        for wi in range(2):
            ax_w, ax_d = axes[2 * li, wi], axes[2 * li + 1, wi]
            if wi >= len(windows):
                ax_w.set_visible(False)
                ax_d.set_visible(False)
                continue
            name, tc = windows[wi]
            m = np.ones(len(t), dtype=bool) if tc is None else np.abs(t - tc) <= half
            for i in range(6):
                ax_w.plot(t[m], log.omega_cmd[m, i], lw=1.0, label=f"rotor {i}")
            md = m[1:]
            ax_d.semilogy(t[1:][md], np.maximum(d[md], 1e-6), lw=0.9, color="k")
            for ax in (ax_w, ax_d):
                if tc is not None:
                    ax.axvline(tc, color="r", lw=0.8, ls="--")
                for e in ev:
                    if m[e]:
                        ax.axvspan(t[e], t[e], color="r")
            ax_w.set_title(f"{it.row.level} level, {TASK_TITLE[it.row.task]}: {name}", fontsize=10)
            ax_w.set_ylabel("commanded ω [rad/s]")
            ax_d.set_ylabel("max |Δω| per step [rad/s]")
            ax_d.set_xlabel("t [s]")
        axes[2 * li, 0].legend(ncol=3, fontsize=7)
    fig.suptitle("Propeller speeds through contact (red dashed: true contact made / broken)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    note = (
        "commanded propeller speeds ±0.3 s around contact making and breaking, one run per "
        "level re-run with its campaign seed (" + "; ".join(checks or [it.run_id for it in items]) + ")"
    )
    return path, note


def _same(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return bool(a == b)
