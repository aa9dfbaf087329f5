"""The hexarotor plant integrated by JSBSim instead of the core's RK4 (same interface as
:class:`thex_sitl.sim.plant.Plant`).

What JSBSim does: the 6-DoF rigid-body integration (its ``FGPropagate``), with the aircraft and
planet generated from the same :class:`VehicleParams` (:mod:`thex_sitl.sim.jsbsim_model`).
What stays in Python: the motor model (:mod:`thex_sitl.sim.motors`) and the compliant wall
(the core plant's own contact law, :func:`thex_sitl.sim.plant.contact_law`). Each
control period the rotor thrusts c_f ω_i² and drag torques c_τ ω_i² are written to the 12 rotor
``external_reactions`` and the wall force to the ``contact`` one, at the end-effector tip.

Stepping, per internal step h = dt_s / substeps::

    set loads L(x_n)   ->  suspended run (dt = 0): JSBSim re-evaluates ẋ_n = f(x_n, L)
                       ->  run: x_{n+1} from the Adams-Bashforth history [ẋ_n, ẋ_{n-1}, ...]

JSBSim's ``run()`` integrates with the derivative computed at the end of the *previous* run, so
without the suspended run every load would act one step late (a 1 ms actuation delay, and a
wall spring with negative damping k·h). A suspended run does not push the multistep history
(JSBSim skips ``Integrate`` while integration is suspended), so the history stays consistent.

Zero-order hold under a multistep method: Adams-Bashforth (any order) integrates a load that
jumps by Δ as if it had jumped h/2 earlier (a lasting velocity error of +h Δ / (2m)). Writing
the mean of the old and new rotor loads for the first internal step of each control period
cancels it exactly (by linearity: half a jump at step 0 plus half at step 1), so the rotor
command acts over the period it is commanded for, as in the core plant.
Integrators: Adams-Bashforth 3 for rates and translational position, Buss' second-order
quaternion method for attitude; ``run_ic()`` at reset seeds the history with ẋ at the reset
state under the reset loads.

Frames and units (converted here and in :mod:`~thex_sitl.sim.jsbsim_model` only): the planet is
a non-rotating sphere; W (x north, y west, z up, origin on the surface at latitude 0, longitude
0) maps to ECEF as p_ECEF = (R₀ + z, −y, x) ft/0.3048; body FLU = D·FRD with D = diag(1, −1, −1).
"""

from __future__ import annotations

import math
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from thex_sitl.errors import UserError
from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array, quat_to_rot, rot_to_quat
from thex_sitl.sim.jsbsim_model import (
    FT_M,
    LBF_N,
    PLANET_RADIUS_FT,
    SLUG_KG,
    inertia_frd_slug_ft2,
    write_model,
)
from thex_sitl.sim.motors import IdealMotors, MotorModel
from thex_sitl.sim.plant import ContactForce, contact_law, initial_state
from thex_sitl.types import State, as_array

INSTALL_HINT = "pip install 'thex-sitl[jsbsim]'"
R0_M = PLANET_RADIUS_FT * FT_M  # planet radius, m
# JSBSim integrator codes (FGPropagate::eIntegrateType).
_AB3, _BUSS2 = 4, 7


class JsbsimUnavailableError(UserError, ImportError):
    """The optional JSBSim backend was requested but the ``jsbsim`` package is not installed
    (the user's to fix: one line naming the install command)."""


class JsbsimModelError(RuntimeError):
    """JSBSim could not load the generated model, or the loaded model disagrees with the params."""


def import_jsbsim() -> Any:
    """The ``jsbsim`` module, or :class:`JsbsimUnavailableError` naming the fix."""
    try:
        import jsbsim
    except ImportError as exc:
        raise JsbsimUnavailableError(
            f"the JSBSim plant backend needs the optional 'jsbsim' package: {INSTALL_HINT} "
            "(or use the native plant)"
        ) from exc
    return jsbsim


def _local_axes_W(lat: float, lon: float) -> tuple[float, ...]:
    """G = [N E D] columns of the local NED frame at (geocentric lat, lon), in W (row-major).

    With W = (ECEF z, −ECEF y, ECEF x) and JSBSim's Tl2ec, N = (cφ, sφ sλ, −sφ cλ),
    E = (0, −cλ, −sλ), D = (−sφ, cφ sλ, −cφ cλ); G = D_W at φ = λ = 0.
    """
    sp, cp, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return (cp, 0.0, -sp, sp * sl, -cl, cp * sl, -sp * cl, -sl, -cp * cl)


def _collecting_logger(jsbsim: Any) -> Any:
    """A JSBSim logger that keeps warnings and errors (for error messages) and drops the rest."""

    class CollectingLogger(jsbsim.FGLogger):  # type: ignore[misc, unused-ignore]
        def __init__(self) -> None:
            super().__init__()
            self.lines: list[str] = []
            self._level = 0
            self._buf = ""

        def set_level(self, level: Any) -> None:
            self._level, self._buf = int(level), ""

        def file_location(self, filename: str, line: int) -> None:
            self._buf += f"{filename}:{line}: "

        def message(self, message: str) -> None:
            self._buf += message

        def format(self, format: Any) -> None:
            pass

        def flush(self) -> None:
            if self._level >= int(jsbsim.LogLevel.WARN) and self._buf.strip():
                self.lines.append(" ".join(self._buf.split()))
            self._buf = ""

    return CollectingLogger()


class JsbsimPlant:
    """Simulated hexarotor integrated by JSBSim; drop-in for :class:`~thex_sitl.sim.plant.Plant`.

    Inputs: propeller-speed commands (rad/s, (6,)) through the motor model (default
    :class:`~thex_sitl.sim.motors.IdealMotors`). Outputs: :class:`~thex_sitl.types.State`
    (W z-up, body FLU, SI), true accelerations (read back from JSBSim), the true contact wrench.
    ``dt_s`` is the control period (s); JSBSim's step is ``dt_s / substeps``, and the wall force
    is recomputed every internal step (rotor loads are held over the control period).
    ``model_dir``: load an already generated model (e.g. ``sitl_models/jsbsim``) instead of
    generating one for ``params``; it is checked against ``params`` after loading.

    Raises :class:`JsbsimUnavailableError` (an ImportError) without jsbsim and
    :class:`JsbsimModelError` when the model does not load or does not match ``params``.
    """

    def __init__(
        self,
        params: VehicleParams,
        wall: Wall | None = None,
        motors: MotorModel | None = None,
        dt_s: float = 1e-3,
        substeps: int = 2,
        *,
        model_dir: str | Path | None = None,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        jsbsim = import_jsbsim()
        self.params = params
        self.dt_s = float(dt_s)
        self.substeps = substeps
        self._h = self.dt_s / substeps
        self._motors: MotorModel = motors if motors is not None else IdealMotors(params)
        self._thrust_lbf_per_w2 = float(params.c_f) / LBF_N
        self._drag_lbsft_per_w2 = float(params.c_tau) / (LBF_N * FT_M)
        self._pe = tuple(float(v) for v in params.p_ee_B_m)
        self._fdm = self._load(jsbsim, params, model_dir, self._h)
        self._bind_properties()
        self._wall: Wall | None = None
        self._contact_force: ContactForce | None = None
        self._n = (0.0, 0.0, 0.0)
        self._c0 = 0.0
        self.set_wall(wall)
        self._omega = np.zeros(6)
        self._w2: list[float] = [0.0] * 6  # ω² of the current rotor speeds
        self._w2_prev: list[float] = [0.0] * 6  # ω² over the previous control period
        self._w2_written: list[float] | None = None  # ω² whose loads JSBSim holds
        self._t = 0.0
        self._state: State | None = None
        self._q_prev = np.array([1.0, 0.0, 0.0, 0.0])
        # Wall force on the robot last written (N, FLU); None forces the first write (the XML's
        # placeholder direction is a unit force).
        self._contact_B: tuple[float, float, float] | None = None
        self._loads_fresh = False  # JSBSim's ẋ was evaluated with the loads now written
        # Floats of the current state: p_W, v_W, R (row-major), w_B.
        self._p = (0.0, 0.0, 0.0)
        self._v = (0.0, 0.0, 0.0)
        self._R: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # R_WB
        self._w = (0.0, 0.0, 0.0)
        self.reset(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        self._check_loaded_model(params)

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _load(jsbsim: Any, params: VehicleParams, model_dir: str | Path | None, h_s: float) -> Any:
        jsbsim.FGJSBBase().debug_lvl = 0  # no banner on stdout
        log = _collecting_logger(jsbsim)
        previous = jsbsim.get_logger()
        jsbsim.set_logger(log)  # JSBSim's logger is per thread: restored below
        try:
            with tempfile.TemporaryDirectory(prefix="thex_jsbsim_") as tmp:
                root = write_model(params, tmp).root if model_dir is None else Path(model_dir)
                name = params.name
                aircraft = root / "aircraft" / name / f"{name}.xml"
                planet = root / "planet.xml"
                for path in (aircraft, planet):
                    if not path.is_file():
                        raise JsbsimModelError(
                            f"JSBSim model file {path} not found; generate it with "
                            "`python -m thex_sitl.sim.jsbsim_model`"
                        )
                try:
                    fdm = jsbsim.FGFDMExec(str(root))
                    fdm.set_debug_level(0)
                    fdm.disable_output()
                    ok = fdm.load_planet(str(planet), False) and fdm.load_model(name)
                except Exception as exc:  # JSBSim raises its BaseError (a RuntimeError)
                    raise JsbsimModelError(f"JSBSim failed to load {aircraft}: {exc}".strip()) from exc
                if not ok:
                    detail = "; ".join(log.lines) or "no detail from JSBSim"
                    raise JsbsimModelError(f"JSBSim failed to load {aircraft}: {detail}")
        finally:
            jsbsim.set_logger(previous)
        fdm.set_dt(h_s)
        fdm["simulation/gravity-model"] = 0  # GM/r² of the spherical planet, no J2
        for key in ("rate/rotational", "rate/translational", "position/translational"):
            fdm["simulation/integrator/" + key] = _AB3
        fdm["simulation/integrator/position/rotational"] = _BUSS2
        return fdm

    def _check_loaded_model(self, params: VehicleParams) -> None:
        """Mass and inertia as JSBSim sees them (readable only after ``run_ic``) match params."""
        f = self._fdm
        m = f["inertia/mass-slugs"] * SLUG_KG
        with warnings.catch_warnings():  # the binding returns a numpy.matrix
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            J = np.array(np.asarray(f.get_mass_balance().get_J()), dtype=float).reshape(3, 3)
        J_ref = inertia_frd_slug_ft2(params)
        if not (
            math.isclose(m, params.mass_kg, rel_tol=1e-9) and np.allclose(J, J_ref, rtol=1e-9, atol=1e-12)
        ):
            raise JsbsimModelError(
                f"the JSBSim model's mass {m:.6g} kg / inertia {np.diag(J).tolist()} slug ft² "
                f"do not match '{params.name}' ({params.mass_kg} kg); regenerate it with "
                "`python -m thex_sitl.sim.jsbsim_model`"
            )

    def _bind_properties(self) -> None:
        pm = self._fdm.get_property_manager()

        def node(path: str) -> Any:
            n = pm.get_node(path)
            if n is None:
                raise JsbsimModelError(f"JSBSim model has no property '{path}'")
            return n

        er = "external_reactions/"
        self._n_thrust = [node(f"{er}rotor{i}/magnitude") for i in range(6)]
        self._n_drag = [node(f"{er}rotor{i}_drag/magnitude-lbsft") for i in range(6)]
        self._n_contact = [node(f"{er}contact/{a}") for a in "xyz"]
        node(f"{er}contact/magnitude").set_double_value(1.0)  # direction carries the force
        self._n_ecef = [node(f"position/ecef-{a}-ft") for a in "xyz"]
        self._n_vecef = [node(f"velocities/ecef-{a}-fps") for a in "xyz"]
        self._n_pqr = [node(f"velocities/{a}-rad_sec") for a in "pqr"]
        self._n_euler = [node(f"attitude/{a}-rad") for a in ("phi", "theta", "psi")]
        self._n_latlon = [node("position/lat-gc-rad"), node("position/long-gc-rad")]
        self._getters = [
            n.get_double_value
            for n in (*self._n_ecef, *self._n_vecef, *self._n_pqr, *self._n_euler, *self._n_latlon)
        ]
        self._n_acc = [node(f"accelerations/{a}idot-ft_sec2") for a in "uvw"]
        self._n_wdot = [node(f"accelerations/{a}dot-rad_sec2") for a in "pqr"]

    @property
    def wall(self) -> Wall | None:
        return self._wall

    @property
    def motors(self) -> MotorModel:
        return self._motors

    def set_wall(self, wall: Wall | None) -> None:
        """Replace (or remove, with None) the wall; takes effect from the next evaluation."""
        self._wall = wall
        if wall is None:
            self._contact_force = None
            self._n, self._c0 = (0.0, 0.0, 0.0), 0.0
        else:
            self._contact_force = contact_law(self.params, wall)
            n = wall.normal_W
            self._n = (float(n[0]), float(n[1]), float(n[2]))
            self._c0 = float(np.dot(wall.point_W, n))
        self._loads_fresh = False
        self._state = None

    def reset(
        self,
        p_W: Array,
        q_WB: Array,
        v_W: Array | None = None,
        w_B: Array | None = None,
        omega_rad_s: Array | None = None,
        t_s: float = 0.0,
    ) -> None:
        """Set the true state. ``omega_rad_s`` defaults to the level-hover speeds √(hover ω²)."""
        p, q, v, w, omega = initial_state(self.params, p_W, q_WB, v_W, w_B, omega_rad_s)
        self._motors.reset(omega)
        self._omega = np.array(omega, dtype=float)
        R = quat_to_rot(q)

        # Initial conditions in JSBSim's terms: geocentric lat/lon/altitude of the CoM, Euler
        # angles of FRD w.r.t. the local NED there, body FRD velocity and rates.
        xe, ye, ze = R0_M + p[2], -p[1], p[0]
        lon = math.atan2(ye, xe)
        lat = math.atan2(ze, math.hypot(xe, ye))
        alt = math.sqrt(xe * xe + ye * ye + ze * ze) - R0_M
        G = np.array(_local_axes_W(lat, lon)).reshape(3, 3)
        D = np.diag([1.0, -1.0, -1.0])
        R_nb = G.T @ R @ D  # FRD -> local NED
        phi = math.atan2(R_nb[2, 1], R_nb[2, 2])
        theta = -math.asin(max(-1.0, min(1.0, R_nb[2, 0])))
        psi = math.atan2(R_nb[1, 0], R_nb[0, 0])
        uvw = D @ (R.T @ v) / FT_M
        pqr = D @ w
        f = self._fdm
        for key, val in (
            ("ic/lat-gc-rad", lat),
            ("ic/long-gc-rad", lon),
            ("ic/h-sl-ft", alt / FT_M),
            ("ic/phi-rad", phi),
            ("ic/theta-rad", theta),
            ("ic/psi-true-rad", psi),
            ("ic/u-fps", uvw[0]),
            ("ic/v-fps", uvw[1]),
            ("ic/w-fps", uvw[2]),
            ("ic/p-rad_sec", pqr[0]),
            ("ic/q-rad_sec", pqr[1]),
            ("ic/r-rad_sec", pqr[2]),
        ):
            f[key] = float(val)
        # Loads at the reset state before run_ic(), which seeds the multistep history with them.
        self._p = (float(p[0]), float(p[1]), float(p[2]))
        self._v = (float(v[0]), float(v[1]), float(v[2]))
        self._R = tuple(float(x) for x in R.ravel())
        self._w = (float(w[0]), float(w[1]), float(w[2]))
        self._w2 = [wi * wi for wi in self._omega.tolist()]
        self._w2_prev = list(self._w2)
        self._write_rotor_loads(self._w2)
        self._write_contact_load()
        if not f.run_ic():
            raise JsbsimModelError("JSBSim rejected the initial conditions (run_ic failed)")
        self._loads_fresh = True
        self._q_prev = q
        self._read_state()
        self._t = float(t_s)
        self._state = None

    # ------------------------------------------------------------------ loads
    def _write_rotor_loads(self, w2: list[float]) -> None:
        """Write thrusts c_f ω_i² (lbf) and drag torques c_τ ω_i² (lbf ft) for squared speeds."""
        if w2 == self._w2_written:
            return
        kt, kd = self._thrust_lbf_per_w2, self._drag_lbsft_per_w2
        for i in range(6):
            self._n_thrust[i].set_double_value(kt * w2[i])
            self._n_drag[i].set_double_value(kd * w2[i])
        self._w2_written = list(w2)
        self._loads_fresh = False

    def _tip(self) -> tuple[float, float, float, float, float, float]:
        """Tip position p_ee_W and velocity v_ee_W = v + R (ω × p_ee_B) at the current state."""
        R00, R01, R02, R10, R11, R12, R20, R21, R22 = self._R
        pex, pey, pez = self._pe
        px, py, pz = self._p
        vx, vy, vz = self._v
        wx, wy, wz = self._w
        cx, cy, cz = wy * pez - wz * pey, wz * pex - wx * pez, wx * pey - wy * pex
        return (
            px + R00 * pex + R01 * pey + R02 * pez,
            py + R10 * pex + R11 * pey + R12 * pez,
            pz + R20 * pex + R21 * pey + R22 * pez,
            vx + R00 * cx + R01 * cy + R02 * cz,
            vy + R10 * cx + R11 * cy + R12 * cz,
            vz + R20 * cx + R21 * cy + R22 * cz,
        )

    def _contact_force_W(self) -> tuple[float, float, float]:
        """Force of the wall on the robot (N, W) at the current state; zeros off contact."""
        if self._contact_force is None:
            return (0.0, 0.0, 0.0)
        ex, ey, ez, vx, vy, vz = self._tip()
        nx, ny, nz = self._n
        d = ex * nx + ey * ny + ez * nz - self._c0
        if d <= 0.0:
            return (0.0, 0.0, 0.0)
        return self._contact_force(d, vx, vy, vz)

    def _write_contact_load(self) -> bool:
        """Write the wall force at the current state; True if it changed."""
        Fx, Fy, Fz = self._contact_force_W()
        R00, R01, R02, R10, R11, R12, R20, R21, R22 = self._R
        b = (
            R00 * Fx + R10 * Fy + R20 * Fz,  # Rᵀ F, body FLU
            R01 * Fx + R11 * Fy + R21 * Fz,
            R02 * Fx + R12 * Fy + R22 * Fz,
        )
        if b == self._contact_B:
            return False
        self._contact_B = b
        k = 1.0 / LBF_N
        nx, ny, nz = self._n_contact
        nx.set_double_value(b[0] * k)  # FLU -> FRD: (x, −y, −z)
        ny.set_double_value(-b[1] * k)
        nz.set_double_value(-b[2] * k)
        return True

    def _refresh_derivatives(self) -> None:
        """Make JSBSim evaluate ẋ at the current state with the loads now written (dt = 0)."""
        f = self._fdm
        f.suspend_integration()
        f.run()
        f.resume_integration()
        self._loads_fresh = True

    # ------------------------------------------------------------------ stepping
    def step(self, omega_cmd_rad_s: Array) -> State:
        """Apply a propeller-speed command for one control period and return the new state."""
        omega = self._motors.step(omega_cmd_rad_s, self.dt_s)
        self._omega = omega
        self._w2_prev, self._w2 = self._w2, [wi * wi for wi in omega.tolist()]
        self._integrate()
        return self.state

    def step_omega2(self, omega2: Array) -> State:
        """Hold ω² ((rad/s)², (6,), >= 0) for one period, bypassing the motor model (as
        :meth:`thex_sitl.sim.plant.Plant.step_omega2`)."""
        w2 = as_array(omega2, 6, "omega2")
        if np.any(w2 < 0.0) or not np.all(np.isfinite(w2)):
            raise ValueError(f"omega2 must be finite and >= 0, got {w2.tolist()}")
        self._omega = np.sqrt(w2)
        self._motors.reset(self._omega)
        self._w2_prev, self._w2 = self._w2, w2.tolist()
        self._integrate()
        return self.state

    def _integrate(self) -> None:
        f = self._fdm
        wall = self._contact_force is not None
        new, old = self._w2, self._w2_prev
        # First internal step: the mean of the previous and the new rotor loads (see the module
        # docstring: Adams-Bashforth reads a load jump as happening h/2 early; the mean cancels
        # that, so the command acts from the period boundary as in the core's zero-order hold).
        first = new if new == old else [0.5 * (a + b) for a, b in zip(new, old, strict=True)]
        for k in range(self.substeps):
            self._write_rotor_loads(first if k == 0 else new)
            if wall and self._write_contact_load():
                self._loads_fresh = False
            if not self._loads_fresh:
                self._refresh_derivatives()
            if not f.run():
                raise RuntimeError("JSBSim stopped integrating (run() returned False)")
            # ẋ at the new state was evaluated with the same loads: fresh unless the wall
            # force changes, which is checked after the state is read.
            self._loads_fresh = True
            if wall or k == self.substeps - 1:
                self._read_state()
        self._t += self.dt_s
        self._state = None

    def _read_state(self) -> None:
        """Read JSBSim's state into the core's frames and units (the one place that does)."""
        g = self._getters  # bound get_double_value of 14 nodes, in a fixed order
        xe, ye, ze = g[0]() * FT_M, g[1]() * FT_M, g[2]() * FT_M
        vxe, vye, vze = g[3]() * FT_M, g[4]() * FT_M, g[5]() * FT_M
        p, q, r = g[6](), g[7](), g[8]()
        phi, theta, psi = g[9](), g[10](), g[11]()
        lat, lon = g[12](), g[13]()
        self._p = (ze, -ye, xe - R0_M)
        self._v = (vze, -vye, vxe)
        self._w = (p, -q, -r)
        # R_WB = G(lat, lon) · R_NED←FRD(φ, θ, ψ) · D, D = diag(1, −1, −1).
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        A = (
            ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp,
            ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp,
            -st, sf * ct, cf * ct,
        )  # fmt: skip
        G = _local_axes_W(lat, lon)
        R = []
        for i in range(3):
            gi0, gi1, gi2 = G[3 * i], G[3 * i + 1], G[3 * i + 2]
            for j in range(3):
                s = 1.0 if j == 0 else -1.0
                R.append(s * (gi0 * A[j] + gi1 * A[3 + j] + gi2 * A[6 + j]))
        self._R = tuple(R)

    # ------------------------------------------------------------------ outputs
    @property
    def t_s(self) -> float:
        return self._t

    @property
    def state(self) -> State:
        """True state (built lazily, cached until the next step); q_WB keeps its sign continuous."""
        if self._state is None:
            q = rot_to_quat(np.array(self._R).reshape(3, 3))
            if float(q @ self._q_prev) < 0.0:
                q = -q
            self._q_prev = q
            self._state = State(
                self._t, np.array(self._p), np.array(self._v), q, np.array(self._w),
                self._omega.copy(),
            )  # fmt: skip
        return self._state

    def accelerations(self) -> tuple[Array, Array]:
        """True (a_W (m/s²), ω̇_B (rad/s²)) at the current state and rotor speeds, as JSBSim
        evaluates them (inertial acceleration including gravity, body angular acceleration)."""
        self._write_rotor_loads(self._w2)  # the current speeds, not a first-step mean
        if self._write_contact_load() or not self._loads_fresh:
            self._refresh_derivatives()
        ax, ay, az = (n.get_double_value() * FT_M for n in self._n_acc)  # ECI = ECEF here
        pd, qd, rd = (n.get_double_value() for n in self._n_wdot)
        return np.array([az, -ay, ax]), np.array([pd, -qd, -rd])

    def penetration_m(self) -> float:
        """Signed penetration d of the tip into the wall (m, > 0 inside); -inf without a wall."""
        if self._wall is None:
            return -math.inf
        ex, ey, ez = self._tip()[:3]
        nx, ny, nz = self._n
        return ex * nx + ey * ny + ez * nz - self._c0

    def in_contact(self) -> bool:
        """The tip penetrates the wall (d > 0), i.e. the contact model is active."""
        return self.penetration_m() > 0.0

    def contact_force_W(self) -> Array:
        """Force (N, world frame) the end-effector applies TO the environment; zero off contact."""
        return -np.array(self._contact_force_W())

    def contact_wrench_C(self) -> Array:
        """True wrench [f; m] the end-effector applies TO the environment, C-frame components,
        moments about the tip (zero for the point contact); zeros when not in contact."""
        out = np.zeros(6)
        if self._wall is not None:
            out[:3] = self._wall.R_WC.T @ self.contact_force_W()
        return out
