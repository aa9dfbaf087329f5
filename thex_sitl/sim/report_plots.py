"""Campaign report, plots: RMS bars per condition, continuity and QP time bars, propeller-speed
traces through contact (one representative run per level, re-run with its campaign seed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.sim.campaign_spec import Campaign, Row
from thex_sitl.sim.report_tables import RowSummary
from thex_sitl.sim.report_thesis import (
    MODEL_TITLE,
    NOISE_TITLE,
    RMS_COLS,
    RMS_HEAD,
    TASK_TITLE,
    THESIS_ROW_ORDER,
    THESIS_TABLES,
)

TIMING_KEYS = ("qp_time_median_us", "qp_time_p99_us")  # wall-clock: differ between repeats


def _variant(r: Row) -> str:
    """Gain set and setup of a row as one name ('default' for both defaults)."""
    return r.gains if r.setup == "default" else f"{r.gains}/{r.setup}"


def _cond_label(c: tuple[str, str, str, str]) -> str:
    """Label of a condition (task, noise, model error, variant)."""
    task, noise, model, variant = c
    parts = [TASK_TITLE[task], NOISE_TITLE[noise] or "–", MODEL_TITLE[model] or "–"]
    return " / ".join(parts) + ("" if variant == "default" else f" [{variant}]")


def _conditions(summaries: list[RowSummary]) -> list[tuple[str, str, str, str]]:
    seen: list[tuple[str, str, str, str]] = []
    order = {k[1:]: i for i, k in enumerate(THESIS_ROW_ORDER)}
    for s in summaries:
        c = (s.row.task, s.row.noise, s.row.model_error, _variant(s.row))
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
    by = {(s.row.level, s.row.task, s.row.noise, s.row.model_error, _variant(s.row)): s for s in summaries}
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
    axes[-1].set_xticklabels([_cond_label(c) for c in conds], rotation=35, ha="right", fontsize=8)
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
    by = {(s.row.level, s.row.task, s.row.noise, s.row.model_error, _variant(s.row)): s for s in summaries}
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
    axes[-1].set_xticklabels([_cond_label(c) for c in conds], rotation=35, ha="right", fontsize=8)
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
        base = [it for it in cands if it.row.deterministic and _variant(it.row) == "default"]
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
