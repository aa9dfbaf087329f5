"""The controller process's closing report: the flight's metrics, the link's latency and loss,
where each period's time went (:mod:`bridge.mavlink.perf`), and the Zenoh receivers' counts."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.zenoh import rx as zenoh_rx


@dataclass
class LoopStats:
    latency_us: list[float] = field(default_factory=list)
    imu_times_s: list[float] = field(default_factory=list)
    setpoints_sent: int = 0
    resends: int = 0
    truth: bool = False
    wall_s: float = 0.0
    periods: int = 0  # flown by fly(), for the per-period time split


def print_summary(opts: Any, plant: Any, result: Any) -> None:
    """What a controller run did, for a person (and for benchmarks/sitl_loop.py's parser):
    ``opts`` its ControllerOptions, ``plant`` the :class:`bridge.controller.plant.MavlinkPlant`
    it flew (its stats, link, autopilot, FT ages and Zenoh receivers)."""
    from thex_sitl.sim.metrics import format_summary

    m = result.metrics
    st: LoopStats = plant.stats
    ep = plant.ep
    wall = max(st.wall_s, 1e-9)
    lat = np.array(st.latency_us) if st.latency_us else np.zeros(1)
    mode = "shadow" if opts.shadow else "flight"
    print(
        format_summary(
            m,
            f"  {mode} over {opts.url}: {m.steps} steps, {m.duration_s:.1f} s "
            f"simulated in {wall:.2f} s ({m.duration_s / wall:.1f}x real time)",
        ),
        flush=True,
    )
    if st.truth:  # the RMS above are the truth; what the controller believed, beside them
        from thex_sitl.sim.builders import task_of
        from thex_sitl.sim.metrics import estimate_metrics

        e = estimate_metrics(result.log, task_of(result.spec))
        wr = "-" if e["rms_wrench"] is None else f"{e['rms_wrench']:.4e}"
        print(
            f"  RMS above on the simulator's ground truth; on the controller's estimates: "
            f"x {e['rms_x']:.4e}, y {e['rms_y']:.4e}, z {e['rms_z']:.4e}, wrench {wr}",
            flush=True,
        )
    else:
        print("  RMS above on the autopilot's estimates (no ground truth on this link)", flush=True)
    print(
        f"  link: {st.setpoints_sent} setpoints sent, {st.resends} resends, telemetry->setpoint "
        f"latency median {np.median(lat):.0f} µs, p99 {np.percentile(lat, 99):.0f} µs, "
        f"max {np.max(lat):.0f} µs; "
        f"rx lost {ep.stats.lost}, bad {ep.stats.bad_data}",
        flush=True,
    )
    if st.periods:
        print(f"  controller {ep.split.summary(st.periods)}", flush=True)
    for line in plant.autopilot.summary():
        print(line, flush=True)
    for verdict in result.ft_tare:
        print(f"  FT tare: {verdict}", flush=True)
    if plant.ft_age_us:
        age = np.array(plant.ft_age_us)
        print(
            f"  FT sample age at arrival (host clock): median {np.median(age):.0f} µs, p99 "
            f"{np.percentile(age, 99):.0f} µs",
            flush=True,
        )
    if zsum := zenoh_rx.summary(zenoh_rx.gates_of(plant.zenoh_receivers())):
        print(zsum, flush=True)
