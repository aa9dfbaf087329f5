"""What physically happened, as a simulator beside an autopilot saw it: ``truth.csv``.

One row per simulation step, on the simulation clock (which a lockstep PX4 takes as its own):
the plant's true CoM position and velocity in W (m, m/s; z up), attitude q_WB (w, x, y, z),
body rates in B (rad/s, FLU), true propeller speeds (rad/s), the true contact wrench in C
(what the end-effector applies to the wall; N, N·m), whether the tip touches, whether the
autopilot had the vehicle armed, and the FT sample the sensor model produced (S frame). An
autopilot's estimate is not the result: this file is (docs/px4.md, "Truth beside the estimate").
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

_AX = ("x", "y", "z")
_W = ("fx_N", "fy_N", "fz_N", "mx_N_m", "my_N_m", "mz_N_m")
COLUMNS = (
    ["t_s"]
    + [f"p_W_{a}_m" for a in _AX]
    + [f"v_W_{a}_m_s" for a in _AX]
    + [f"q_WB_{c}" for c in "wxyz"]
    + [f"w_B_{a}_rad_s" for a in _AX]
    + [f"omega_true_{i}_rad_s" for i in range(6)]
    + [f"wrench_true_C_{w}" for w in _W]
    + ["in_contact", "armed"]
    + [f"ft_S_{w}" for w in _W]
)
WIDTH = len(COLUMNS)


class TruthLog:
    """Rows in a growing float64 block, written once at :meth:`write` (no I/O per step)."""

    def __init__(self, path: str | Path, capacity: int = 1 << 14) -> None:
        self.path = Path(path)
        self.rows = np.empty((capacity, WIDTH))
        self.n = 0

    def add(self, t_s: float, truth: Any, w_B: Any, armed: bool, ft_S: Any) -> None:
        if self.n == len(self.rows):
            self.rows = np.concatenate([self.rows, np.empty_like(self.rows)])
        r = self.rows[self.n]
        r[0] = t_s
        r[1:4], r[4:7], r[7:11], r[11:14] = truth.p_W, truth.v_W, truth.q_WB, w_B
        r[14:20], r[20:26] = truth.omega_rad_s, truth.wrench_C
        r[26], r[27] = float(truth.in_contact), float(armed)
        r[28:34] = ft_S if ft_S is not None else np.nan
        self.n += 1

    def write(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(
            self.path, self.rows[: self.n], delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.9g"
        )
        return self.path


def read_truth(path: str | Path) -> dict[str, np.ndarray]:
    """truth.csv as columns by name."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    head = Path(path).read_text().split("\n", 1)[0].split(",")
    return {name: data[:, i] for i, name in enumerate(head)}
