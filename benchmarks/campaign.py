"""Wall time of the thesis campaign (sitl_models/campaigns/thesis_tables.toml) and the 1 → 2
worker speed-up of the local process pool.

Default (a measured fraction): every row of the thesis campaign run ``--runs-per-row`` times
(default 1, the task's full duration) once with 1 worker and once with 2 workers; the full
campaign's wall time is extrapolated from the 2-worker rate in simulated seconds per wall second:

    T_full ≈ T_2 · S_full / S_measured

with S the simulated seconds (the per-step cost differs little between rows; the pool start-up
is included in T_2, so the extrapolation is slightly pessimistic for the full campaign).

``--full``: run the whole campaign (all rows, 25 runs, baselines once) with ``--workers``
(default 2) and print its real wall time. ``--from DIR``: print the wall time recorded by a
campaign already run into DIR (sessions in DIR/campaign.json). Never passes or fails on time.

Run:  python benchmarks/campaign.py [--runs-per-row 1] [--duration-s S] [--full] [--from DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

try:
    import thex_sitl  # noqa: F401
except ImportError:  # running from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl_models import data_path
from thex_sitl.sim.campaign import Campaign, load_campaign, parse_campaign, run_campaign


def _fraction(full: Campaign, runs: int, duration_s: float | None) -> Campaign:
    doc = json.loads(json.dumps(full.doc))
    doc["campaign"]["runs"] = runs
    doc["campaign"]["deterministic_runs"] = min(runs, 1)
    for g in doc["grid"]:
        g.pop("runs", None)
    if duration_s:
        doc["campaign"]["duration_s"] = duration_s
    return parse_campaign(doc, source=full.source + " (fraction)")


def _timed(c: Campaign, workers: int) -> tuple[float, float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = run_campaign(c, Path(tmp) / "out", workers=workers, progress=False, report=False)
        wall = time.perf_counter() - t0
    if out.failed:
        print(f"  warning: {out.failed} runs failed", file=sys.stderr)
    return wall, out.sim_s, out.ran


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--campaign", default=str(data_path("campaigns", "thesis_tables.toml")))
    ap.add_argument("--runs-per-row", type=int, default=1)
    ap.add_argument("--duration-s", type=float, default=None, help="shorten every run (s)")
    ap.add_argument("--full", action="store_true", help="run the whole campaign")
    ap.add_argument("--workers", type=int, default=2, help="workers for --full")
    ap.add_argument(
        "--from",
        dest="from_dir",
        default=None,
        help="report the wall time recorded in an existing campaign directory",
    )
    a = ap.parse_args()
    full = load_campaign(a.campaign)
    items = full.items()
    sim_full = sum(it.sim_duration_s for it in items)
    print(f"thesis campaign: {len(full.rows)} rows, {len(items)} runs, {sim_full:.0f} s simulated")

    if a.from_dir:
        meta = json.loads((Path(a.from_dir) / "campaign.json").read_text())
        for s in meta.get("sessions", []):
            rate = s["sim_s"] / s["wall_s"] if s["wall_s"] else float("nan")
            print(
                f"  recorded session: {s['ran']} runs, {s['executor']} x{s['workers']}, "
                f"{s['wall_s']:.1f} s wall ({rate:.1f}x real time)"
            )
        return 0

    if a.full:
        wall, sim, ran = _timed(full, a.workers)
        print(
            f"  full campaign, {a.workers} workers: {ran} runs, {wall:.1f} s wall "
            f"({wall / 60:.1f} min; {sim / wall:.1f}x real time overall)"
        )
        return 0

    frac = _fraction(full, a.runs_per_row, a.duration_s)
    n = sum(r.runs for r in frac.rows)
    walls = {}
    for w in (1, 2):
        wall, sim, ran = _timed(frac, w)
        walls[w] = (wall, sim)
        print(
            f"  measured fraction, {w} worker(s): {ran} runs, {sim:.0f} s simulated, "
            f"{wall:.1f} s wall ({sim / wall:.1f}x real time overall)"
        )
    speedup = walls[1][0] / walls[2][0]
    est = walls[2][0] * sim_full / walls[2][1]
    print(f"  speed-up 1 -> 2 workers: {speedup:.2f}x")
    print(
        f"  full campaign with 2 workers (extrapolated from {n} runs): {est:.0f} s "
        f"({est / 60:.1f} min); target <= 10 min"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
