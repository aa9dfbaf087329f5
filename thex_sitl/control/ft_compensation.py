"""FT sensor compensation: tare (bias) in free flight, then the tool's gravity and inertia.

A real sensor reads, besides the contact wrench ``w_con`` (in the sensor frame S, moments about
its origin), its own bias b and the wrench that holds and accelerates the tool beyond it:

    ft_S = w_con_S + b + w_tool_S,

with the tool a point mass m_t at r (body frame, from the CoM; ``VehicleParams.p_tool_B_m``).
In the body frame, with the IMU's specific force f_B = Rᵀ(a_W − g_W) at the CoM, the tool's
specific force is s_B = f_B + ω̇ × r + ω × (ω × r), and

    w_tool_S = [R_SB m_t s_B ;  R_SB ((r − p_S) × m_t s_B)]       (p_S: the sensor origin in B),

the body-frame form of :func:`thex_sitl.sim.sensors.tool_load_S` (tested against it). It needs
no attitude estimate of its own: gravity enters through the accelerometer's specific force
(the attitude is in f_B), which is what the controller has at every period.

Tare: while the task does not want contact, samples fill a window (``window_s``); a full window
taken while the vehicle is steady (speed ≤ ``v_max_m_s``, rotation rate ≤ ``gyro_max_rad_s``,
the specific force within ``accel_tol_m_s2`` of g) gives b = mean(ft_S − w_tool_S); otherwise the
window is rejected with its reason and the next one is tried. If the task wants contact before a
tare succeeded, the bias stays zero and the reason is recorded. ω̇ is the measured one when the
measurement has it, else the backward difference of the gyro.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from thex_sitl.model.allocation import GRAVITY_M_S2
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.types import Measurement


@dataclass(frozen=True)
class ToolModel:
    """The tool beyond the sensor: mass (kg), CoM r_B (m, from the body CoM), sensor origin p_S_B
    (m) and axes R_B_S (sensor → body)."""

    mass_kg: float
    r_B_m: Array
    p_S_B_m: Array
    R_B_S: Array

    @staticmethod
    def of(params: VehicleParams) -> ToolModel:
        return ToolModel(
            float(params.tool_mass_kg),
            np.asarray(params.p_tool_B_m, dtype=float),
            np.asarray(params.p_ft_B_m, dtype=float),
            np.asarray(params.R_B_ft, dtype=float),
        )


def tool_wrench_S(tool: ToolModel, f_B: Array, w_B: Array, wdot_B: Array) -> Array:
    """w_tool_S (6,) [N; N·m] from the specific force f_B (m/s²), rate ω_B (rad/s) and angular
    acceleration ω̇_B (rad/s²), module docstring."""
    if tool.mass_kg == 0.0:
        return np.zeros(6)
    r = tool.r_B_m
    s = np.asarray(f_B, dtype=float) + np.cross(wdot_B, r) + np.cross(w_B, np.cross(w_B, r))
    F_B = tool.mass_kg * s
    R_SB = tool.R_B_S.T
    return np.concatenate([R_SB @ F_B, R_SB @ np.cross(r - tool.p_S_B_m, F_B)])


@dataclass(frozen=True)
class TareConfig:
    window_s: float = 0.2  # s of samples per tare window
    v_max_m_s: float = 0.05  # steady: every |v_W| at most this
    gyro_max_rad_s: float = 0.05  # ... every |ω| at most this
    accel_tol_m_s2: float = 0.5  # ... | |mean f_B| − g | at most this


@dataclass(frozen=True)
class TareResult:
    """A tare window's verdict: the bias (None if rejected) and why."""

    t_s: float
    bias_S: Array | None
    reason: str


def tare(
    ft_S: Array,
    tool_S: Array,
    v_W: Array,
    gyro_B: Array,
    f_B: Array,
    t_s: float,
    cfg: TareConfig = TareConfig(),
) -> TareResult:
    """Bias from a window of N samples ((N, 6) ft and tool wrench, (N, 3) motion), or the reason
    it is refused (the vehicle moved, rotated or accelerated)."""
    v = float(np.max(np.linalg.norm(v_W, axis=1)))
    if v > cfg.v_max_m_s:
        return TareResult(t_s, None, f"not steady: speed up to {v:.3f} m/s > {cfg.v_max_m_s:g} m/s")
    w = float(np.max(np.linalg.norm(gyro_B, axis=1)))
    if w > cfg.gyro_max_rad_s:
        return TareResult(
            t_s, None, f"not steady: rotation rate up to {w:.3f} rad/s > {cfg.gyro_max_rad_s:g} rad/s"
        )
    a = abs(float(np.linalg.norm(np.mean(f_B, axis=0))) - GRAVITY_M_S2)
    if a > cfg.accel_tol_m_s2:
        return TareResult(
            t_s, None, f"not steady: mean specific force off g by {a:.2f} m/s² > {cfg.accel_tol_m_s2:g} m/s²"
        )
    bias = np.mean(np.asarray(ft_S) - np.asarray(tool_S), axis=0)
    return TareResult(
        t_s,
        bias,
        f"tared over {len(ft_S)} samples: bias force [{bias[0]:+.3f}, {bias[1]:+.3f}, {bias[2]:+.3f}] N",
    )


@dataclass
class FtCompensator:
    """Per period: ``apply(meas, wants_contact)`` returns the measurement with
    ft_S − b − w_tool_S (module docstring). ``results``: every tare verdict; ``bias_S`` the
    bias in use (zeros until a tare succeeded)."""

    tool: ToolModel
    dt_s: float
    cfg: TareConfig = field(default_factory=TareConfig)
    bias_S: Array = field(default_factory=lambda: np.zeros(6))
    tared: bool = False
    closed: bool = False  # no more tare attempts (done, or contact wanted first)
    results: list[TareResult] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._n = max(1, round(self.cfg.window_s / self.dt_s))
        self._win: list[tuple[Array, Array, Array, Array, Array]] = []
        self._gyro_prev: Array | None = None

    def _wdot(self, meas: Measurement) -> Array:
        if meas.wdot_B is not None:
            return np.asarray(meas.wdot_B, dtype=float)
        g = np.asarray(meas.gyro_B, dtype=float)
        prev, self._gyro_prev = self._gyro_prev, g.copy()
        return np.zeros(3) if prev is None else (g - prev) / self.dt_s

    def apply(self, meas: Measurement, wants_contact: bool) -> Measurement:
        wd = self._wdot(meas)
        if meas.ft_S is None:
            return meas
        tool = tool_wrench_S(self.tool, meas.accel_B, meas.gyro_B, wd)
        if not self.closed:
            if wants_contact:
                self.closed = True
                last = self.results[-1].reason if self.results else "no complete window"
                self.results.append(
                    TareResult(
                        meas.t_s, None, f"contact wanted before a tare succeeded ({last}): bias left at zero"
                    )
                )
            else:
                self._collect(meas, tool)
        ft = np.asarray(meas.ft_S, dtype=float) - self.bias_S - tool
        return replace(meas, ft_S=ft)

    def _collect(self, meas: Measurement, tool: Array) -> None:
        self._win.append(
            (
                np.asarray(meas.ft_S, dtype=float).copy(),
                tool,
                np.asarray(meas.v_W, dtype=float).copy(),
                np.asarray(meas.gyro_B, dtype=float).copy(),
                np.asarray(meas.accel_B, dtype=float).copy(),
            )
        )
        if len(self._win) < self._n:
            return
        cols = [np.array(c) for c in zip(*self._win, strict=True)]
        self._win = []
        res = tare(cols[0], cols[1], cols[2], cols[3], cols[4], meas.t_s, self.cfg)
        self.results.append(res)
        if res.bias_S is not None:
            self.bias_S = res.bias_S
            self.tared = self.closed = True
