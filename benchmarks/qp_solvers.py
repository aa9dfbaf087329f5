"""Time the QP backends on ~1000 slowly varying problems of the controllers' shape.

Problem: the contact acceleration-level QP, u = [a (6); ω² (6); ξ̇ (6)] (18 variables),
6 equalities [M, −G_v, −J_conᵀΦ] u = w_g + w_c, box bounds on ω² and ξ̇, plus a few general
two-sided contact rows; built in physical units from the shipped vehicle, scaled with
d = ω²_hover on the rotor block (as the controllers do), attitude and demand drifting slowly so
that warm starts matter and some bounds switch on and off along the run.

Prints, per backend and problem set: median and p99 µs of the backend call (SolveInfo
.solve_time_us) and of the whole ``solve()`` (packing, post-check), max equality residual,
max deviation from quadprog (physical units, per-block relative), and the statuses seen.
Never passes or fails on time.

Run:  python benchmarks/qp_solvers.py [--steps 1000] [--rows 4]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

try:
    import thex_sitl  # noqa: F401
except ImportError:  # running from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from thex_sitl.control.qp import QpProblem, scale_problem
from thex_sitl.control.solvers import SOLVER_NAMES, make_solver
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import Array, hat, quat_to_rot
from thex_sitl.model.wrench import G_v, coriolis_wrench, gravity_wrench, hover_omega2, wrench_map


def make_problems(steps: int, k: int, n_rows: int, seed: int = 0) -> list[QpProblem]:
    """``steps`` scaled problems at 1 kHz along a slow manoeuvre (attitude, demand drift)."""
    p = default_vehicle()
    G = wrench_map(p)
    w2_hover = float(hover_omega2(p)[0])
    rng = np.random.default_rng(seed)
    n = 12 + k
    Phi = np.tril(0.3 * rng.standard_normal((6, 6)), -1) + np.diag(1.0 + rng.random(6))
    A_rows = rng.standard_normal((n_rows, n))
    A_rows[:, 6:12] /= w2_hover
    W_a = np.diag([10.0, 10.0, 10.0, 5.0, 5.0, 5.0])
    lam = 1e-2 / w2_hover**2
    d = np.ones(n)
    d[6:12] = w2_hover
    out = []
    w2_prev = np.full(6, w2_hover)
    for i in range(steps):
        t = 1e-3 * i
        ax = np.array([0.06 * math.sin(3 * t), 0.05 * math.cos(2 * t), 0.3 * t + 0.05])
        th = float(np.linalg.norm(ax))
        R = quat_to_rot(np.concatenate([[math.cos(th / 2)], math.sin(th / 2) * ax / th]))
        w_B = np.array([0.2 * math.sin(t), -0.1, 0.3 * math.cos(t)])
        J = np.zeros((6, 6))
        J[:3, :3] = np.eye(3)
        J[:3, 3:] = -R @ hat(p.p_ee_B_m)
        J[3:, 3:] = R
        A_eq = np.hstack([p.M, -G_v(G, R), -(J.T @ Phi)[:, :k]])
        b_eq = gravity_wrench(p.mass_kg) + coriolis_wrench(p.inertia_kg_m2, w_B)
        # Demand: a climb and a yaw that grow until rotors saturate, then relax.
        s = math.sin(math.pi * t)
        a_star = np.array([0.5 * math.sin(5 * t), 0.3 * math.cos(4 * t), 20 * s, 0.0, 0.2, 30 * s])
        H = np.zeros((n, n))
        H[:6, :6] = W_a
        H[6:12, 6:12] = lam * np.eye(6)
        H[12:, 12:] = 0.1 * np.eye(k)
        c = np.zeros(n)
        c[:6] = -W_a @ a_star
        c[6:12] = -lam * w2_prev
        lb = np.full(n, -np.inf)
        ub = np.full(n, np.inf)
        lb[6:12], ub[6:12] = p.omega_min_rad_s**2, p.omega_max_rad_s**2
        lb[12:], ub[12:] = -10.0, 10.0
        lA = np.full(n_rows, -2.0)
        uA = np.full(n_rows, 2.0)
        if n_rows:
            lA[0] = -np.inf
        raw = QpProblem(H, c, A_eq, b_eq, lb, ub, A_rows, lA, uA)
        out.append(scale_problem(raw, d))
    return out


def run(problems: list[QpProblem], names: tuple[str, ...]) -> list[tuple[str, ...]]:
    ref_solver = make_solver("quadprog")
    refs: list[Array | None] = [ref_solver.solve(pr)[0] for pr in problems]
    rows: list[tuple[str, ...]] = []
    for name in names:
        solver = make_solver(name)
        for pr in problems[:20]:  # warm-up: imports, first setup, caches
            solver.solve(pr)
        solver = make_solver(name)
        t_call, t_total, eq, dev = [], [], [], []
        statuses: Counter[str] = Counter()
        for pr, ref in zip(problems, refs, strict=True):
            t0 = time.perf_counter_ns()
            u, info = solver.solve(pr)
            t_total.append((time.perf_counter_ns() - t0) * 1e-3)
            t_call.append(info.solve_time_us)
            statuses[info.status] += 1
            if u is not None:
                eq.append(info.eq_residual)
            if u is not None and ref is not None:
                up, rp = pr.unscale(u), pr.unscale(ref)
                dev.append(
                    max(
                        float(np.max(np.abs(up[sl] - rp[sl])) / max(1.0, np.max(np.abs(rp[sl]))))
                        for sl in (slice(0, 6), slice(6, 12), slice(12, None))
                        if rp[sl].size
                    )
                )
        rows.append(
            (
                name,
                f"{np.median(t_call):.1f}",
                f"{np.percentile(t_call, 99):.1f}",
                f"{np.median(t_total):.1f}",
                f"{np.percentile(t_total, 99):.1f}",
                f"{max(eq):.1e}" if eq else "-",
                f"{max(dev):.1e}" if dev else "-",
                ", ".join(f"{k} {v}" for k, v in statuses.most_common()),
            )
        )
    return rows


def print_table(title: str, rows: list[tuple[str, ...]]) -> None:
    head = (
        "backend",
        "call med µs",
        "call p99 µs",
        "total med µs",
        "total p99 µs",
        "max eq res",
        "max rel dev",
        "statuses",
    )
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    print(f"\n{title}")
    print("  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000, help="problems per set (default 1000)")
    ap.add_argument("--rows", type=int, default=4, help="general contact rows (default 4)")
    args = ap.parse_args()
    print(f"building {args.steps} problems per set ...", flush=True)
    sets = {
        f"contact: 18 variables, 6 equalities, box, {args.rows} general rows": make_problems(
            args.steps, 6, args.rows
        ),
        "contact: 18 variables, 6 equalities, box only": make_problems(args.steps, 6, 0),
        "free flight: 12 variables, 6 equalities, box on ω²": make_problems(args.steps, 0, 0),
    }
    for title, problems in sets.items():
        n_active = sum(
            1
            for pr in problems[:: max(1, len(problems) // 50)]
            if (u := make_solver("quadprog").solve(pr)[0]) is not None
            and bool(np.any(np.isclose(u, pr.lb_u) | np.isclose(u, pr.ub_u)))
        )
        print_table(
            f"{title} ({len(problems)} steps; bounds active in {n_active}/50 sampled)",
            run(problems, SOLVER_NAMES),
        )
    print(
        "\ncall = the backend's own update+solve (SolveInfo.solve_time_us); total = the whole"
        " solve() incl. packing and the residual post-check; rel dev = vs quadprog, physical"
        " units, per block."
    )


if __name__ == "__main__":
    main()
