"""What a tool and a bias on the FT sensor do to the push, compensated and not (docs/ft.md).

Push-and-slide to the end of its 2.5 N hold (7 s), both levels, in-process: the ideal sensor;
a 0.2 kg tool 0.2 m beyond the sensor (the shipped vehicle's commented-out tool) with a 1 N bias
on each force axis, compensated (``--ft-compensation``: tare in free flight, the tool's gravity
and inertia removed); the same uncompensated. Prints the steady push (true normal force, mean over
6.5–7.0 s) and its error, and the wrench RMS.

    python benchmarks/ft_tool.py [--mass 0.2] [--bias 1.0] [--drift 0.0]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from sitl_models import data_path
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mass", type=float, default=0.2, help="tool mass, kg")
    ap.add_argument("--bias", type=float, default=1.0, help="bias on fx, fy, fz, N")
    ap.add_argument("--drift", type=float, default=0.0, help="drift on fx, fy, fz, N/s")
    a = ap.parse_args()
    text = Path(data_path("fiber_thex", "vehicle.toml")).read_text()
    text = text.replace("# tool_mass_kg = 0.2", f"tool_mass_kg = {a.mass}")
    text = text.replace("# tool_com_S_m", "tool_com_S_m")
    with tempfile.TemporaryDirectory() as d:
        veh = str(Path(d) / "tool_vehicle.toml")
        Path(veh).write_text(text)
        off = {"ft_bias_S": (a.bias,) * 3, "ft_drift_S_per_s": (a.drift,) * 3}
        print(
            f"push-and-slide to 7 s; tool {a.mass:g} kg at 0.2 m beyond the sensor, bias "
            f"{a.bias:g} N and drift {a.drift:g} N/s on each force axis"
        )
        print("  level  sensor                 steady push [N]  error [N]   RMS wrench [N]")
        for level in ("acc", "jerk"):
            for name, kw in (
                ("ideal", {}),
                ("tool+bias compensated", {"vehicle": veh, "ft_compensation": True, **off}),
                ("tool+bias raw", {"vehicle": veh, **off}),
            ):
                r = run(RunSpec(task="push-and-slide", level=level, duration_s=7.0, **kw))
                sel = (r.log.t_s > 6.5) & (r.log.t_s < 7.0)
                f = float(r.log.wrench_true_C[sel, 0].mean())
                print(f"  {level:5}  {name:22} {f:15.4f}  {abs(f - 2.5):9.4f}  {r.metrics.rms_wrench:14.4f}")


if __name__ == "__main__":
    main()
