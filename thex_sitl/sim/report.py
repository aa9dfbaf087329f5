"""Campaign report: the thesis' Tables 1 and 2 with our figures beside the thesis' own, CSV, plots.

How a row's runs are combined: :mod:`thex_sitl.sim.report_tables`; the plots:
:mod:`thex_sitl.sim.report_plots`; the thesis' own figures: :mod:`thex_sitl.sim.report_thesis`.
"""

from __future__ import annotations

import json
from pathlib import Path

from thex_sitl.sim.campaign_spec import Campaign
from thex_sitl.sim.campaign_store import ResultStore
from thex_sitl.sim.report_plots import TIMING_KEYS, plot_bars, plot_continuity, plot_traces
from thex_sitl.sim.report_tables import (
    RowSummary,
    aggregate,
    columns_table,
    combine_rms,
    markdown_tables,
    write_csv,
)
from thex_sitl.sim.report_thesis import RMS_COLS, THESIS_ROW_ORDER, THESIS_TABLES

__all__ = [
    "RMS_COLS",
    "THESIS_ROW_ORDER",
    "THESIS_TABLES",
    "TIMING_KEYS",
    "RowSummary",
    "aggregate",
    "combine_rms",
    "markdown_tables",
    "write_csv",
    "write_report",
]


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
        columns_table(campaign, records),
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
