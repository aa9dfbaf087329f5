"""Print the README's "Closed-loop results" table (no noise, no model error, ideal motors).

    python benchmarks/readme_table.py

Runs the three shipped tasks at both levels with ``thex_sitl.sim.runner.run`` (≈ 1 min) and
prints the Markdown rows to paste under the README's table header. Figures, never pass/fail.
"""

from __future__ import annotations

from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec


def _g(x: float | None, fmt: str = ".1e") -> str:
    return "–" if x is None else format(x, fmt)


def main() -> None:
    print(
        "| task | level | RMS x, y, z [m] | RMS φ, θ, ψ [rad] | RMS wrench [N] "
        "| max \\|Δω\\| near contact [rad/s/step] | saturated steps: speed, rate, K |"
    )
    print("|---|---|---|---|---|---|---|")
    for task in ("unconstrained", "constrained", "push-and-slide"):
        for level in ("acc", "jerk"):
            m = run(RunSpec(task=task, level=level)).metrics
            near = m.contact_max_domega_rad_s
            print(
                f"| {task} | {level} | {_g(m.rms_x)}, {_g(m.rms_y)}, {_g(m.rms_z)} "
                f"| {_g(m.rms_phi)}, {_g(m.rms_theta)}, {_g(m.rms_psi)} "
                f"| {_g(m.rms_wrench, '.2f')} | {_g(near, '.3g')} "
                f"| {m.saturated_speed_steps}, {m.saturated_rate_steps}, "
                f"{m.saturated_contact_steps} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
