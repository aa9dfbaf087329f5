"""Plant backends side by side: µs per control step and multiple of real time, same run.

Usage: ``python benchmarks/plant_backends.py [--steps N] [--dt S]``. Each backend flies the
same open-loop sequence (hover, then pushing on a wall with the first-order motor model) at the
control period ``dt`` (default 1 ms, the core's default substeps); the median of 5 repeats is
printed. Figures only, no pass/fail.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.wrench import gravity_wrench, wrench_map
from thex_sitl.sim.motors import make_motors
from thex_sitl.sim.plant import Plant

Maker = Callable[[], Any]


def _commands(n: int) -> np.ndarray:
    p = default_vehicle()
    G = wrench_map(p)
    out = np.empty((n, 6))
    for k in range(n):
        a = 0.3 * np.array([1.0, 0.2 * np.sin(k * 1e-3), 0.1 * np.cos(k * 2e-3)])
        tau = 0.01 * np.array([np.sin(k * 3e-3), 0.0, np.cos(k * 1e-3)])
        out[k] = np.sqrt(np.linalg.solve(G, -gravity_wrench(p.mass_kg) + np.r_[p.mass_kg * a, tau]))
    return out


def _time(make: Maker, cmds: np.ndarray, repeats: int = 5) -> float:
    per_step = []
    for _ in range(repeats):
        plant = make()
        plant.reset(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        t0 = time.perf_counter()
        for c in cmds:
            plant.step(c)
            plant.contact_wrench_C()
        per_step.append((time.perf_counter() - t0) / len(cmds))
    return statistics.median(per_step)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--dt", type=float, default=1e-3)
    args = ap.parse_args()
    p = default_vehicle()
    wall = Wall(point_W=np.array([0.75, 0.0, 0.0]), R_WC=np.eye(3))
    cmds = _commands(args.steps)
    motors = lambda: make_motors("first_order", p)  # noqa: E731
    rows: list[tuple[str, Maker]] = [
        ("native (RK4, 2 substeps)", lambda: Plant(p, wall=wall, motors=motors(), dt_s=args.dt))
    ]
    try:
        from thex_sitl.sim.jsbsim_plant import JsbsimPlant, import_jsbsim

        import_jsbsim()

        def jsb(sub: int) -> Maker:
            return lambda: JsbsimPlant(p, wall=wall, motors=motors(), dt_s=args.dt, substeps=sub)

        for sub in (1, 2, 4):
            rows.append((f"jsbsim (AB3, {sub} substep{'s' if sub > 1 else ''})", jsb(sub)))
    except ImportError as exc:
        print(f"jsbsim backend skipped: {exc}")
    print(f"{args.steps} steps of {args.dt * 1e3:g} ms, wall contact after ~1 s, median of 5")
    print(f"{'backend':32s} {'us/step':>9s} {'x real time':>12s}")
    for name, make in rows:
        s = _time(make, cmds)
        print(f"{name:32s} {s * 1e6:9.1f} {args.dt / s:12.0f}")


if __name__ == "__main__":
    main()
