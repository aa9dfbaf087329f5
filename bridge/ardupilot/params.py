"""ArduPilot parameter file and 6DoF frame script for the tilted hexarotor, generated from ``vehicle.toml``.

``python -m bridge.ardupilot.params [--vehicle FILE] [--out DIR]`` writes into
``sitl_models/ardupilot/``: ``thex.parm`` (ArduCopter parameters, loaded after ArduPilot's
``copter.parm`` defaults) and ``scripts/thex_6dof.lua`` (the frame: ArduPilot's
``FRAME_CLASS 16`` "6DoF Scripting" mixer). A test checks the shipped copies are current.

**PWM ↔ propeller speed** (the one map; ``ardupilot-sim`` and the Lua command script use it):
ω = ω_min + (ω_max − ω_min)·a with the motor output a = (PWM − 1000)/1000 ∈ [0, 1]
(``MOT_PWM_MIN`` 1000, ``MOT_PWM_MAX`` 2000 µs, ``MOT_SPIN_MIN`` = ``MOT_SPIN_ARM`` = 0,
``MOT_SPIN_MAX`` 1): PWM 1000 is the rotors' idle ω_min, 2000 their ω_max. The thrust is then
T/T_max = (r + (1 − r) a)² with r = ω_min/ω_max and T_max = c_f ω_max²; ArduPilot models
T/T_max = (1 − e) a + e a² (``MOT_THST_EXPO`` e), fitted here by least squares on a ∈ [0, 1]
(the remaining error is the idle thrust r², 2 % of T_max for the shipped vehicle).

**Frame.** A tilted hexarotor is no standard ArduPilot hexa (its thrust axes are not parallel);
the "6DoF Scripting" frame takes per motor six factors (roll, pitch, yaw, throttle, forward,
right) from a Lua script. ArduPilot sums them: motor thrust (1 = T_max) t = F·in, in = (roll,
pitch, yaw, throttle, forward, right) demanded by its attitude and position controllers
(``libraries/AP_Motors/AP_MotorsMatrix_6DoF_Scripting.cpp``). With A the rotors' wrench per N of
thrust in ArduPilot's axes (rows: roll, pitch, yaw moment in body FRD, N m; up, forward, right
force, N; from the core's wrench map G, A = S G / c_f), the factors are F = A⁻¹ D: each input
moves the vehicle along its own axis only (A F = D diagonal). D scales each input like
ArduPilot's standard frames: the throttle column is 1 on every rotor (equal thrusts lift without
a moment on this symmetric frame), forward and right give per unit the same force as throttle
(ArduPilot multiplies them by the throttle, as a copter's lean would), roll/pitch/yaw reach
±0.5 on their largest rotor (``AP_MotorsMatrix::normalise_rpy_factors``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bridge.px4.sensor_models import HilNoise
from thex_sitl.model.params import VehicleParams, load_vehicle
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import wrench_map

ROOT = Path(__file__).resolve().parents[2]
VEHICLE_TOML = ROOT / "sitl_models" / "fiber_thex" / "vehicle.toml"
OUT_DIR = ROOT / "sitl_models" / "ardupilot"
PARM_NAME = "thex.parm"
FRAME_SCRIPT_NAME = "scripts/thex_6dof.lua"

PWM_MIN_US = 1000
PWM_MAX_US = 2000
FRAME_CLASS_6DOF_SCRIPTING = 16
MODE_THEX = 30  # the custom mode of thex_offboard.lua (ArduCopter reserves 30 for offboard)
MIXER_INPUTS = ("roll", "pitch", "yaw", "throttle", "forward", "right")
RPY_MAX_FACTOR = 0.5
# body FLU (ours) → ArduPilot's [roll, pitch, yaw moment (FRD); up, forward, right force] from
# our [f_B; τ_B]: FRD = diag(1, −1, −1) FLU, so M_FRD = (Mx, −My, −Mz), up = Fz, fwd = Fx, right = −Fy
S_FLU_TO_AP = np.zeros((6, 6))
S_FLU_TO_AP[0, 3], S_FLU_TO_AP[1, 4], S_FLU_TO_AP[2, 5] = 1.0, -1.0, -1.0
S_FLU_TO_AP[3, 2], S_FLU_TO_AP[4, 0], S_FLU_TO_AP[5, 1] = 1.0, 1.0, -1.0
# Rate loops: ArduPilot's rate PID output is the mixer input (roll, pitch, yaw), so the loop gain
# is P·K with K = D/I the angular acceleration per unit input (rad/s² per 1): P = ω_c/K for a
# crossover ω_c (ArduPilot's default roll P 0.135 is ω_c ≈ 17 rad/s on our roll axis). I and D
# keep ArduPilot's default ratios to P (roll/pitch I = P, D = P·0.0036/0.135; yaw I = P/10).
RATE_CROSSOVER_RAD_S = {"RLL": 20.0, "PIT": 20.0, "YAW": 5.0}
ACCEL_MAX_DEFAULT_CDSS = {"R": 110000.0, "P": 110000.0, "Y": 27000.0}  # ArduPilot's defaults
# rand_float() in ArduPilot's SITL is uniform on [−1, 1]: amplitude = √3 σ
UNIFORM_AMPLITUDE_PER_SIGMA = math.sqrt(3.0)


# ---------------------------------------------------------------------- PWM ↔ ω
def omega_of_pwm(pwm_us: Any, p: VehicleParams) -> Array:
    """ω (rad/s) of motor PWMs (µs): ω_min + (ω_max − ω_min)(PWM − 1000)/1000, clipped."""
    a = np.clip((np.asarray(pwm_us, dtype=float) - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US), 0.0, 1.0)
    return np.asarray(p.omega_min_rad_s + (p.omega_max_rad_s - p.omega_min_rad_s) * a)


def motor_output_of_omega(omega_rad_s: Any, p: VehicleParams) -> Array:
    """The command contract's u = (ω − ω_min)/(ω_max − ω_min) ∈ [0, 1] (docs/ardupilot.md)."""
    u = (np.asarray(omega_rad_s, dtype=float) - p.omega_min_rad_s) / (p.omega_max_rad_s - p.omega_min_rad_s)
    return np.asarray(np.clip(np.nan_to_num(u, nan=0.0), 0.0, 1.0))


def pwm_of_motor_output(u: Any) -> Array:
    """PWM (µs, integer) of motor outputs u ∈ [0, 1]: what thex_offboard.lua writes."""
    a = np.clip(np.nan_to_num(np.asarray(u, dtype=float), nan=0.0), 0.0, 1.0)
    return np.floor(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * a + 0.5).astype(int)


def thrust_expo(p: VehicleParams) -> float:
    """``MOT_THST_EXPO``: least-squares e of (1 − e)a + e a² ≈ (r + (1 − r)a)² on a ∈ [0, 1]."""
    r = p.omega_min_rad_s / p.omega_max_rad_s
    a = np.linspace(0.0, 1.0, 1001)
    true = (r + (1.0 - r) * a) ** 2
    basis = a * a - a  # model − a = e (a² − a)
    return float(np.dot(basis, true - a) / np.dot(basis, basis))


# ---------------------------------------------------------------------- the 6DoF mixer
def wrench_per_thrust_ap(p: VehicleParams) -> Array:
    """A (6x6): ArduPilot-axes wrench [roll, pitch, yaw N m; up, forward, right N] per N of
    each rotor's thrust (= S G / c_f)."""
    return np.asarray(S_FLU_TO_AP @ wrench_map(p) / p.c_f)


def mixer_factors(p: VehicleParams) -> Array:
    """F (6 motors x 6 inputs, :data:`MIXER_INPUTS`) = A⁻¹ D (module docstring)."""
    A = wrench_per_thrust_ap(p)
    Ainv = np.linalg.inv(A)
    F = np.zeros((6, 6))
    up = Ainv[:, 3]
    d_up = 1.0 / float(np.max(np.abs(up)))  # throttle column: 1 on the largest (all, here)
    F[:, 3] = up * d_up
    for j in (4, 5):  # forward/right: per unit the force of unit throttle
        F[:, j] = Ainv[:, j] * d_up
    for j in (0, 1, 2):
        F[:, j] = Ainv[:, j] * (RPY_MAX_FACTOR / float(np.max(np.abs(Ainv[:, j]))))
    return F


def mixer_gains(p: VehicleParams) -> Array:
    """D (6,): the ArduPilot-axes wrench (N m, N) per unit of each input at full motor
    thrust T_max: T_max A F = diag(D)."""
    return np.asarray(np.diag(wrench_per_thrust_ap(p) @ mixer_factors(p)) * max_thrust_N(p))


def max_thrust_N(p: VehicleParams) -> float:
    return float(p.c_f * p.omega_max_rad_s**2)


def hover_throttle(p: VehicleParams) -> float:
    """ArduPilot's throttle (thrust per rotor / T_max on the throttle column) at level hover."""
    F = mixer_factors(p)
    up_per_throttle = float(wrench_per_thrust_ap(p)[3] @ F[:, 3]) * max_thrust_N(p)
    return p.mass_kg * 9.81 / up_per_throttle


def rate_gains(p: VehicleParams) -> list[tuple[str, float, str]]:
    """ATC_RAT_*_P/I/D and ATC_ACCEL_*_MAX from the axes' authority (constants above): the
    acceleration limits at most half of what the mixer gives at hover before a rotor idles."""
    D = mixer_gains(p)
    inertia = np.diag(p.inertia_kg_m2)  # FRD axes have the same principal moments
    thr = hover_throttle(p)
    out: list[tuple[str, float, str]] = []
    for j, (axis, acc) in enumerate((("RLL", "R"), ("PIT", "P"), ("YAW", "Y"))):
        k = float(D[j] / inertia[j])  # rad/s² per unit input
        P = RATE_CROSSOVER_RAD_S[axis] / k
        I = P if axis != "YAW" else P / 10.0
        Dg = P * 0.0036 / 0.135 if axis != "YAW" else 0.0
        why = f"{k:.1f} rad/s^2 per unit input: crossover {RATE_CROSSOVER_RAD_S[axis]:g} rad/s"
        out += [
            (f"ATC_RAT_{axis}_P", round(P, 4), why),
            (f"ATC_RAT_{axis}_I", round(I, 4), "ArduPilot's I/P"),
            (f"ATC_RAT_{axis}_D", round(Dg, 5), "ArduPilot's D/P"),
        ]
        # the input at which a rotor reaches idle (or full) from hover
        room = min(thr, 1.0 - thr) / float(np.max(np.abs(mixer_factors(p)[:, j])))
        acc_max = min(ACCEL_MAX_DEFAULT_CDSS[acc], round(math.degrees(0.5 * room * k) * 100, -2))
        out.append((f"ATC_ACCEL_{acc}_MAX", acc_max, "cdeg/s^2: half the authority at hover"))
    return out


# ---------------------------------------------------------------------- files
def parameters(p: VehicleParams, noise: HilNoise | None = None) -> list[tuple[str, float, str]]:
    """(name, value, why) in the order written."""
    noise = noise or HilNoise()
    u = UNIFORM_AMPLITUDE_PER_SIGMA
    return [
        ("FRAME_CLASS", FRAME_CLASS_6DOF_SCRIPTING, "6DoF Scripting: the mixer of scripts/thex_6dof.lua"),
        ("FRAME_TYPE", 0, "unused by FRAME_CLASS 16"),
        ("SCR_ENABLE", 1, "Lua: the frame script and thex_offboard.lua"),
        ("SCR_HEAP_SIZE", 300000, "bytes, room for both scripts"),
        *[(f"SERVO{i + 1}_FUNCTION", 33 + i, f"Motor{i + 1} = our rotor {i}") for i in range(6)],
        ("MOT_PWM_TYPE", 0, "normal PWM"),
        ("MOT_PWM_MIN", PWM_MIN_US, "us: rotor idle speed omega_min"),
        ("MOT_PWM_MAX", PWM_MAX_US, "us: omega_max"),
        ("MOT_SPIN_ARM", 0.0, "PWM_MIN is already the rotors' idle (6DoF frames idle at 0 anyway)"),
        ("MOT_SPIN_MIN", 0.0, "as MOT_SPIN_ARM"),
        ("MOT_SPIN_MAX", 1.0, "PWM_MAX = omega_max"),
        ("MOT_THST_EXPO", round(thrust_expo(p), 3), "fit of thrust (r + (1-r) a)^2, r = omega_min/omega_max"),
        ("MOT_THST_HOVER", round(hover_throttle(p), 3), "level hover on the throttle column"),
        ("MOT_BAT_VOLT_MAX", 0, "no voltage compensation (the plant has no battery)"),
        ("ANGLE_MAX", 1500, "cdeg: the lean ArduPilot asks for becomes lateral thrust (6DoF)"),
        *rate_gains(p),
        ("SIM_ACC1_RND", 0, "ardupilot-sim adds its own accel noise (same as px4-sim)"),
        ("SIM_GYR1_RND", 0, "ardupilot-sim adds its own gyro noise"),
        (
            "SIM_DRIFT_SPEED",
            0,
            "no SITL gyro drift on top of ours (default 0.05 deg/s per minute "
            "on p, q, r: 0.86 deg of EKF yaw error at 55 s)",
        ),
        (
            "SIM_BARO_RND",
            round(noise.baro_alt_m * u, 4),
            f"m, uniform: sigma {noise.baro_alt_m:g} m as px4-sim",
        ),
        (
            "SIM_MAG_RND",
            round(noise.mag_gauss * 1e3 * u, 4),
            f"mGauss, uniform: sigma {noise.mag_gauss:g} G as px4-sim",
        ),
    ]


def _fmt(x: float) -> str:
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def render_parm(p: VehicleParams, source: str) -> str:
    rows = parameters(p)
    w = max(len(n) for n, _, _ in rows)
    lines = [
        "# ArduCopter parameters for the tilted hexarotor, generated by",
        f"# `python -m bridge.ardupilot.params` from {source}; do not edit. Load after ArduPilot's",
        "# defaults: arducopter --model JSON --defaults <ArduPilot>/Tools/autotest/default_params/",
        "# copter.parm,thex.parm with scripts/ (thex_6dof.lua, thex_offboard.lua) in ArduPilot's",
        "# working directory (docs/ardupilot.md).",
    ]
    lines += [f"{n.ljust(w)} {_fmt(float(v))}  # {why}" for n, v, why in rows]
    return "\n".join(lines) + "\n"


def render_frame_script(p: VehicleParams, source: str) -> str:
    F = mixer_factors(p)
    lines = [
        "-- 6DoF Scripting frame (FRAME_CLASS 16) for the tilted hexarotor, generated by",
        f"-- `python -m bridge.ardupilot.params` from {source}; do not edit.",
        "-- Motor i (0-based) = our rotor i = SERVO(i+1). Factors per motor: roll, pitch, yaw,",
        "-- throttle, forward, right = columns of A^-1 D (bridge/ardupilot/params.py): each",
        "-- input moves the vehicle along its own axis only. Rotors cannot reverse.",
        "",
    ]
    for i in range(6):
        f = ", ".join(f"{x + 0.0: .6f}".replace("-0.000000", " 0.000000") for x in F[i])
        lines.append(f"Motors_6DoF:add_motor({i}, {f}, false, {i + 1})")
    lines += [
        "",
        "assert(Motors_6DoF:init(6), 'thex_6dof: unable to set up 6 motors')",
        f"motors:set_frame_string('thex tilted hexarotor {_fmt(math.degrees(p.tilt_rad))} deg')",
        "",
    ]
    return "\n".join(lines)


def parse_frame_script(text: str) -> Array:
    """The factors (6 x 6) a frame script gives ArduPilot (for tests and checks)."""
    import re

    F = np.full((6, 6), np.nan)
    for m in re.finditer(r"add_motor\((\d+),([^)]*)\)", text):
        vals = [v.strip() for v in m[2].split(",")]
        F[int(m[1])] = [float(v) for v in vals[:6]]
    return F


def generated_files(vehicle: Path = VEHICLE_TOML) -> dict[str, str]:
    p = load_vehicle(vehicle)
    try:
        source = str(Path(vehicle).resolve().relative_to(ROOT))
    except ValueError:
        source = Path(vehicle).name
    return {PARM_NAME: render_parm(p, source), FRAME_SCRIPT_NAME: render_frame_script(p, source)}


def main(argv: list[str] | None = None) -> int:
    """``python -m bridge.ardupilot.params [--vehicle FILE] [--out DIR]``."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m bridge.ardupilot.params",
        description="ArduPilot parameter file and 6DoF frame script from a vehicle.toml",
    )
    ap.add_argument("--vehicle", default=None, help="vehicle .toml (default: the shipped one)")
    ap.add_argument("--out", default=None, help=f"output directory (default {OUT_DIR.relative_to(ROOT)})")
    ns = ap.parse_args(sys.argv[1:] if argv is None else argv)
    vehicle = Path(ns.vehicle or VEHICLE_TOML)
    out = Path(ns.out or OUT_DIR)
    try:
        files = generated_files(vehicle)
    except ValueError as exc:  # ParameterError: names the file, the key and the number
        print(f"ardupilot params: error: {exc}", file=sys.stderr)
        return 2
    for name, text in files.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
        print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
