"""The "true world": 6-DoF rigid-body hexarotor with rotor models and a compliant planar wall.

Equations of motion (W inertial z-up, B body FLU at the CoM, ν = [v_W; ω_B]):

    ṗ_W = v_W
    m v̇_W = m g_W + R f_B(ω²) + f_con_W
    q̇_WB = ½ q_WB ⊗ (0, ω_B)
    I ω̇_B = τ_B(ω²) − ω_B × I ω_B + τ_con_B

with [f_B; τ_B] = G ω² (:func:`thex_sitl.model.wrench.wrench_map`), R = R_WB(q_WB).

Contact (thesis 4.2: stiff spring, viscous friction; optional Coulomb friction). The end-effector
tip is p_ee_W = p_W + R p_ee_B with velocity v_ee = v_W + R (ω_B × p_ee_B). With the wall normal
n = R_WC[:, 0] (into the wall) the penetration is d = (p_ee_W − point_W)·n. While d > 0:

    f_n = −max(0, k d + c ḋ) n                         (unilateral: never pulls)
    f_t = −c_v v_t − μ |f_n| tanh(|v_t| / v_ε) v_t / |v_t|,   v_t = v_ee − (v_ee·n) n
    f_con_W = f_n + f_t,  τ_con_B = p_ee_B × (Rᵀ f_con_W)

(f_con is the force the wall exerts *on the robot*). The contact wrench reported by
:meth:`Plant.contact_wrench_C` is its opposite, the wrench the end-effector applies *to the
environment*, in C-frame components with moments about the tip (zero for this point contact):
in steady pushing its x component is +k d > 0.

Integration: classic RK4 with ``substeps`` fixed internal steps per control period ``dt_s``
(default 1 ms / 2 = 0.5 ms, which resolves the default wall, √(k/m) ≈ 71 rad/s, with margin);
rotor speeds come from the motor model once per control period and are held (zero-order hold)
over it; the quaternion is renormalised after every internal step. The dynamics are compiled
numba kernels (:mod:`thex_sitl.sim.plant_kernels`): one kernel call per period integrates and
evaluates every output (accelerations, contact wrench) at the new state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numpy as np

from thex_sitl.model.environment import Ground, Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import GRAVITY_M_S2, hover_omega2, wrench_map
from thex_sitl.sim import plant_kernels as pk
from thex_sitl.sim.motors import FirstOrderMotors, IdealMotors, MotorModel, command_array
from thex_sitl.types import State, as_array

COULOMB_SMOOTHING_M_S = pk.COULOMB_SMOOTHING_M_S  # v_ε of the tanh regularisation of Coulomb friction

ContactForce = Callable[[float, float, float, float], tuple[float, float, float]]


def dynamics_constants(
    params: VehicleParams, wall: Wall | None, h_s: float = 0.0, ground: Ground | None = None
) -> Array:
    """The constants array of the compiled dynamics (:mod:`thex_sitl.sim.plant_kernels`) for a
    vehicle, a wall and a ground (or None) and the RK4 step ``h_s``."""
    return pk.plant_constants(
        params.inertia_kg_m2,
        params.mass_kg,
        GRAVITY_M_S2,
        params.p_ee_B_m,
        wrench_map(params),
        h_s,
        wall,
        ground,
        params.feet_B_m,
    )


def contact_law(params: VehicleParams, wall: Wall) -> ContactForce:
    """The wall's force on the robot, contact_force(d, v_ee) -> (Fx, Fy, Fz) in W (N), the same
    compiled law as in the integrated dynamics (other backends use it too)."""
    consts = dynamics_constants(params, wall)
    kernel = pk.contact_force

    def contact_force(d: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
        return kernel(d, vx, vy, vz, consts)

    return contact_force


def initial_state(
    params: VehicleParams,
    p_W: Array,
    q_WB: Array,
    v_W: Array | None,
    w_B: Array | None,
    omega_rad_s: Array | None,
) -> tuple[Array, Array, Array, Array, Array]:
    """Checked (p, unit q, v, w, ω) for ``reset``: v and w default to rest, ω to the level-hover
    speeds √(hover ω²). Shared by every plant backend."""
    p = as_array(p_W, 3, "p_W")
    q = as_array(q_WB, 4, "q_WB")
    nq = float(np.linalg.norm(q))
    if not (math.isfinite(nq) and nq > 0.0):
        raise ValueError(f"q_WB must be a non-zero quaternion, got {q.tolist()}")
    v = np.zeros(3) if v_W is None else as_array(v_W, 3, "v_W")
    w = np.zeros(3) if w_B is None else as_array(w_B, 3, "w_B")
    if omega_rad_s is None:
        omega = np.sqrt(np.maximum(hover_omega2(params), 0.0))
    else:
        omega = as_array(omega_rad_s, 6, "omega_rad_s")
    return p, q / nq, v, w, omega


class Plant:
    """Simulated hexarotor (true state), advanced one control period per :meth:`step`.

    Inputs: propeller-speed commands (rad/s, (6,)), passed through the motor model (default
    :class:`~thex_sitl.sim.motors.IdealMotors`). Outputs: :class:`~thex_sitl.types.State`, true
    accelerations, and the true contact wrench. ``dt_s`` is the control period (s); the RK4 step
    is ``dt_s / substeps``.
    """

    def __init__(
        self,
        params: VehicleParams,
        wall: Wall | None = None,
        motors: MotorModel | None = None,
        dt_s: float = 1e-3,
        substeps: int = 2,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.params = params
        self.dt_s = float(dt_s)
        self.substeps = substeps
        self._h = self.dt_s / substeps
        self._motors: MotorModel = motors if motors is not None else IdealMotors(params)
        # the built-in motor models step inside the plant's kernel (one call per period)
        # constants, work array (x, u, ω) and a built-in motor model's storage, in one array
        self._store = np.zeros(pk.P_MOTOR_M + pk.N_MOTOR)
        self._consts = self._store[: pk.N_CONSTS]
        self._work = self._store[pk.P_WORK : pk.P_WORK + pk.N_WORK]
        self._work[6] = 1.0  # unit quaternion until reset
        # the built-in motor models step inside the plant's kernel (one call per period)
        self._fused: IdealMotors | FirstOrderMotors | None = None
        mot = cast(IdealMotors | FirstOrderMotors, self._motors)
        if (
            type(mot) in (IdealMotors, FirstOrderMotors)
            and mot.adopt_storage(  # not subclasses
                self._store[pk.P_MOTOR_W : pk.P_MOTOR_W + 6],
                self._store[pk.P_MOTOR_M : pk.P_MOTOR_M + pk.N_MOTOR],
            )
        ):
            self._fused = mot
        self._wall: Wall | None = None
        self._ground: Ground | None = None
        self._consts[:] = dynamics_constants(params, None, self._h)
        # truth vector of the current state (pk.T_* layout): a fresh buffer per state, never
        # written after it is published, so the arrays handed out can be views of it
        self._truth = np.zeros(pk.N_TRUTH)
        self._state: State | None = None
        self._acc: tuple[Array, Array] | None = None
        self._t = 0.0
        self.set_wall(wall)
        self.reset(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

    # ------------------------------------------------------------------ setup
    @property
    def wall(self) -> Wall | None:
        return self._wall

    @property
    def motors(self) -> MotorModel:
        return self._motors

    def _update(self, w_in: Array, mode: int, nsub: int) -> None:
        """One kernel call: new held wrench (per ``mode``), ``nsub`` RK4 steps, fresh truth."""
        truth = np.empty(pk.N_TRUTH)
        pk.advance(self._store, w_in, mode, nsub, truth)
        self._truth = truth
        self._state = None
        self._acc = None

    def set_wall(self, wall: Wall | None) -> None:
        """Replace (or remove, with None) the wall; takes effect from the next evaluation."""
        self._wall = wall
        self._consts[:] = dynamics_constants(self.params, wall, self._h, self._ground)
        self._update(self._work, pk.U_KEEP, 0)

    @property
    def ground(self) -> Ground | None:
        return self._ground

    def set_ground(self, ground: Ground | None) -> None:
        """Put a floor under the landing gear (or remove it, with None)."""
        self._ground = ground
        self._consts[:] = dynamics_constants(self.params, self._wall, self._h, ground)
        self._update(self._work, pk.U_KEEP, 0)

    def resting_height_m(self) -> float:
        """CoM height at which the level vehicle's lowest foot stands on the ground (its static
        sink under the weight included)."""
        g = self._ground
        assert g is not None, "no ground"
        feet = self.params.feet_B_m
        low = feet[:, 2] <= feet[:, 2].min() + 1e-9
        sink = self.params.mass_kg * GRAVITY_M_S2 / (g.stiffness_N_m * int(low.sum()))
        return float(g.z_m - feet[:, 2].min() - sink)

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
        self._work[0:3] = p
        self._work[3:6] = v
        self._work[6:10] = q
        self._work[10:13] = w
        self._t = float(t_s)
        self._update(np.array(omega, dtype=float), pk.U_FROM_OMEGA, 0)

    # ------------------------------------------------------------------ stepping
    def step(self, omega_cmd_rad_s: Array) -> State:
        """Apply a propeller-speed command for one control period and return the new state."""
        fused = self._fused
        if fused is not None:
            fused.prepare(self.dt_s)
            cmd = command_array(omega_cmd_rad_s)
            truth = np.empty(pk.N_TRUTH)
            fused._saturated = pk.advance_motors(self._store, cmd, fused.KERNEL, self.substeps, truth)
            self._truth = truth
            self._state = None
            self._acc = None
        else:
            self._update(self._motors.step(omega_cmd_rad_s, self.dt_s), pk.U_FROM_OMEGA, self.substeps)
        self._t += self.dt_s
        return self.state

    def step_omega2(self, omega2: Array) -> State:
        """Hold the given squared speeds ω² ((rad/s)², (6,), >= 0) for one period, bypassing the
        motor model and its limits (test and oracle hook, e.g. ω² = 0 for free fall). The motor
        model is reset to √ω² so a following :meth:`step` starts from there."""
        w2 = as_array(omega2, 6, "omega2")
        if np.any(w2 < 0.0) or not np.all(np.isfinite(w2)):
            raise ValueError(f"omega2 must be finite and >= 0, got {w2.tolist()}")
        self._motors.reset(np.sqrt(w2))
        self._t += self.dt_s
        self._update(np.ascontiguousarray(w2), pk.U_FROM_OMEGA2, self.substeps)
        return self.state

    # ------------------------------------------------------------------ outputs
    @property
    def t_s(self) -> float:
        return self._t

    @property
    def state(self) -> State:
        """True state (built lazily, cached until the next step)."""
        if self._state is None:
            b = self._truth  # views of the truth's state copy: the caller may write to them
            o = pk.T_STATE
            self._state = State(
                self._t,
                b[o : o + 3],
                b[o + 3 : o + 6],
                b[o + 6 : o + 10],
                b[o + 10 : o + 13],
                b[o + 13 : o + 19],
            )
        return self._state

    def truth_vector(self) -> Array:
        """The current truth vector (read-only view; :mod:`thex_sitl.sim.plant_kernels` T_*
        layout: state, ω, accelerations, penetration, contact force and wrench, body wrench)."""
        v = self._truth[:]
        v.flags.writeable = False
        return v

    @property
    def body_wrench_B(self) -> Array:
        """Actuation wrench [f_B; τ_B] = G ω² of the current rotor speeds (N, N m)."""
        return self._truth[pk.T_U : pk.T_U + 6].copy()

    def accelerations(self) -> tuple[Array, Array]:
        """True (a_W (m/s²), ω̇_B (rad/s²)) at the current state and current rotor speeds.

        Cached until the next step; the arrays are read-only."""
        if self._acc is None:
            a_W = self._truth[pk.T_ACC : pk.T_ACC + 3]
            wdot_B = self._truth[pk.T_WDOT : pk.T_WDOT + 3]
            a_W.flags.writeable = False
            wdot_B.flags.writeable = False
            self._acc = (a_W, wdot_B)
        return self._acc

    def penetration_m(self) -> float:
        """Signed penetration d of the tip into the wall (m, > 0 inside); -inf without a wall."""
        return float(self._truth[pk.T_DEPTH])

    def in_contact(self) -> bool:
        """The tip penetrates the wall (d > 0), i.e. the contact model is active."""
        return bool(self._truth[pk.T_DEPTH] > 0.0)

    def contact_force_W(self) -> Array:
        """Force (N, world frame) the end-effector applies TO the environment; zero off contact."""
        return -self._truth[pk.T_F : pk.T_F + 3]

    def contact_wrench_C(self) -> Array:
        """True wrench [f; m] the end-effector applies TO the environment, C-frame components,
        moments about the tip (zero for the point contact); zeros when not in contact."""
        return self._truth[pk.T_WC : pk.T_WC + 6].copy()
