"""Predictions for issue 16's experiments, set beside what the campaigns measured.

    python benchmarks/why_differ.py g-prediction sitl_models/campaigns/why_g_orientation.toml DIR
    python benchmarks/why_differ.py offset-prediction sitl_models/campaigns/why_free_flight.toml DIR

DIR is the campaign's ``--out`` directory (its ``runs.jsonl``). Prints Markdown tables (the ones
in docs/results.md, "Why our figures differ"). Figures, never pass/fail.

g-prediction: the steady orientation bias a G error leaves (docs/results.md, difference 1). For
every run of a row with model error G, the controller's G̃ is redrawn from the run's seed exactly
as the run drew it (thex_sitl.sim.runner.spawn_rngs, thex_sitl.sim.model_error.perturb_model);
at the true hover ω² (level) the controller believes a torque Δτ = (G̃ − G)_τ ω² and an angular
acceleration ω̇_est = I⁻¹ Δτ, which leaves the bias

    acceleration level:            e = ω̇_est / K_R
    jerk level, ω̇ source "model":  e = (K_ω̇ / K_R) ω̇_est
    jerk level, ω̇ measured or differentiated from the gyro: e = 0.

The row's predicted RMS per axis is sqrt(mean over runs of e²), next to the measured RMS_φ,θ,ψ.

offset-prediction: an initial position offset δ on an axis decays through the translational
closed loop (s + p)² (acceleration level) or (s + p)³ (jerk level), p = √K_p or ∛K_p; its RMS
over a run of T seconds is δ √(c / (p T)) with c = ∫₀^∞ e(u)² du of the unit response
(5/4 and 33/16), equal on every axis. Printed next to the measured RMS of the offset rows.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.control.config import ControllerConfig, config_from_dict
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.wrench import hover_omega2, wrench_map
from thex_sitl.sim.builders import spawn_rngs
from thex_sitl.sim.campaign import Campaign, load_campaign
from thex_sitl.sim.model_error import perturb_model


def _records(out_dir: str) -> dict[str, dict[str, Any]]:
    recs: dict[str, dict[str, Any]] = {}
    with (Path(out_dir) / "runs.jsonl").open() as fh:
        for line in fh:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            recs[r["run_id"]] = r
    return recs


def _rms(xs: list[float]) -> float:
    return math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else float("nan")


def _cfg(campaign: Campaign, gains: str, level: str) -> ControllerConfig:
    return config_from_dict(campaign.gains[gains], level=level)


def g_prediction(campaign: Campaign, out_dir: str) -> None:
    recs = _records(out_dir)
    params = default_vehicle()
    G = wrench_map(params)
    w2 = hover_omega2(params)
    inertia_inv = np.linalg.inv(params.inertia_kg_m2)
    print(
        "| level | task | gains | runs | predicted RMS φ, θ, ψ [rad] | measured RMS φ, θ, ψ [rad] "
        "| measured / predicted (φ) |"
    )
    print("|---|---|---|---:|---|---|---:|")
    items = campaign.items()
    for row in campaign.rows:
        if row.model_error != "G":
            continue
        cfg = _cfg(campaign, row.gains, row.level)
        pred: list[np.ndarray] = []
        meas: list[np.ndarray] = []
        for it in items:
            if it.row.key != row.key:
                continue
            rng_model, _ = spawn_rngs(it.spec.seed)
            _, G_ctrl = perturb_model(params, "G", it.spec.model_error_max, rng_model)
            wdot_est = inertia_inv @ ((G_ctrl - G)[3:] @ w2)
            if row.level == "acc":
                e = wdot_est / cfg.acc_kR
            elif cfg.wdot_source == "model":
                e = cfg.jerk_kwdot / cfg.jerk_kR * wdot_est
            else:
                e = np.zeros(3)
            pred.append(e)
            rec = recs.get(it.run_id)
            if rec is not None and rec.get("status") == "ok":
                m = rec["metrics"]
                meas.append(np.array([m["rms_phi"], m["rms_theta"], m["rms_psi"]]))
        p = [_rms([float(e[i]) for e in pred]) for i in range(3)]
        q = [_rms([float(e[i]) for e in meas]) for i in range(3)]
        ratio = f"{q[0] / p[0]:.2f}" if p[0] > 0 else "– (no bias predicted)"
        print(
            f"| {row.level} | {row.task} | {row.gains} | {len(meas)} | "
            + ", ".join(f"{v:.2e}" for v in p)
            + " | "
            + ", ".join(f"{v:.2e}" for v in q)
            + f" | {ratio} |"
        )


def _decay_integral(order: int) -> float:
    """∫₀^∞ e(u)² du of the unit initial-offset response of (s + 1)^order (u = p t)."""
    u = np.linspace(0.0, 60.0, 600_001)
    poly = sum(u**k / math.factorial(k) for k in range(order))
    e = poly * np.exp(-u)
    return float(np.sum(e * e) * (u[1] - u[0]))


def offset_prediction(campaign: Campaign, out_dir: str) -> None:
    recs = _records(out_dir)
    c_acc, c_jerk = _decay_integral(2), _decay_integral(3)
    print(f"(c = {c_acc:.4f} for (s+p)², {c_jerk:.4f} for (s+p)³)")
    print(
        "| level | setup | offset [m] | predicted RMS per axis [m] | measured RMS x, y, z [m] "
        "| spread of x, y, z |"
    )
    print("|---|---|---:|---:|---|---:|")
    for row in campaign.rows:
        st = campaign.setups[row.setup]
        if "initial_offset_m" not in st:
            continue
        delta = float(st["initial_offset_m"][0])
        cfg = _cfg(campaign, row.gains, row.level)
        if row.level == "acc":
            p, c = math.sqrt(float(cfg.acc_kp[0])), c_acc
        else:
            p, c = float(cfg.jerk_kp[0]) ** (1 / 3), c_jerk
        it = next(i for i in campaign.items() if i.row.key == row.key)
        pred = delta * math.sqrt(c / (p * it.sim_duration_s))
        rec = recs.get(it.run_id)
        if rec is None or rec.get("status") != "ok":
            continue
        m = rec["metrics"]
        xyz = [m["rms_x"], m["rms_y"], m["rms_z"]]
        spread = (max(xyz) - min(xyz)) / max(xyz)
        print(
            f"| {row.level} | {row.setup} | {delta:g} | {pred:.3e} | "
            + ", ".join(f"{v:.3e}" for v in xyz)
            + f" | {100 * spread:.1f} % |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("g-prediction", "offset-prediction"))
    ap.add_argument("campaign", help="the campaign file the results came from")
    ap.add_argument("out", help="the campaign's --out directory")
    a = ap.parse_args()
    campaign = load_campaign(a.campaign)
    if a.what == "g-prediction":
        g_prediction(campaign, a.out)
    else:
        offset_prediction(campaign, a.out)


if __name__ == "__main__":
    main()
