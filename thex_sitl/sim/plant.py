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
over it; the quaternion is renormalised after every internal step. The right-hand side works on
plain Python floats, which is several times faster than numpy for 13 states.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from thex_sitl.model.environment import Wall
from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import GRAVITY_M_S2, hover_omega2, wrench_map
from thex_sitl.sim.motors import IdealMotors, MotorModel
from thex_sitl.types import State, as_array

COULOMB_SMOOTHING_M_S = 1.0e-3  # v_ε of the tanh regularisation of Coulomb friction

Rhs = Callable[[Sequence[float], Sequence[float]], tuple[float, ...]]
Integrator = Callable[[Sequence[float], Sequence[float], float, int], list[float]]
ContactForce = Callable[[float, float, float, float], tuple[float, float, float]]


_STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz")

# The right-hand side, written once as straight-line float code. Inputs: the state names above
# and the held body wrench (fbx, fby, fbz, tbx, tby, tbz); outputs d<state>@ (``@`` is replaced
# by a stage suffix). Constants (minv, gz, I.., J.., pe., n., c0, k_, c_, cv_, mu_, ...) come
# from the namespace the code is compiled in. R is built from q/|q| so RK4 stage states with a
# slightly non-unit q still see a proper rotation. The #WALL block is dropped without a wall.
_RHS_BODY = """
s_ = 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
xx_, yy_, zz_ = qx * qx, qy * qy, qz * qz
xy_, xz_, yz_ = qx * qy, qx * qz, qy * qz
wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
R00 = 1.0 - s_ * (yy_ + zz_)
R01 = s_ * (xy_ - wz_)
R02 = s_ * (xz_ + wy_)
R10 = s_ * (xy_ + wz_)
R11 = 1.0 - s_ * (xx_ + zz_)
R12 = s_ * (yz_ - wx_)
R20 = s_ * (xz_ - wy_)
R21 = s_ * (yz_ + wx_)
R22 = 1.0 - s_ * (xx_ + yy_)
dvx@ = (R00 * fbx + R01 * fby + R02 * fbz) * minv
dvy@ = (R10 * fbx + R11 * fby + R12 * fbz) * minv
dvz@ = (R20 * fbx + R21 * fby + R22 * fbz) * minv + gz
tx_, ty_, tz_ = tbx, tby, tbz
#WALL d_ = ((px + R00 * pex + R01 * pey + R02 * pez) * nx
#WALL       + (py + R10 * pex + R11 * pey + R12 * pez) * ny
#WALL       + (pz + R20 * pex + R21 * pey + R22 * pez) * nz - c0)
#WALL if d_ > 0.0:
#WALL     cx_ = wy * pez - wz * pey
#WALL     cy_ = wz * pex - wx * pez
#WALL     cz_ = wx * pey - wy * pex
#WALL     vex_ = vx + R00 * cx_ + R01 * cy_ + R02 * cz_
#WALL     vey_ = vy + R10 * cx_ + R11 * cy_ + R12 * cz_
#WALL     vez_ = vz + R20 * cx_ + R21 * cy_ + R22 * cz_
#WALL     #CONTACT
#WALL     dvx@ += Fx_ * minv
#WALL     dvy@ += Fy_ * minv
#WALL     dvz@ += Fz_ * minv
#WALL     bx_ = R00 * Fx_ + R10 * Fy_ + R20 * Fz_
#WALL     by_ = R01 * Fx_ + R11 * Fy_ + R21 * Fz_
#WALL     bz_ = R02 * Fx_ + R12 * Fy_ + R22 * Fz_
#WALL     tx_ += pey * bz_ - pez * by_
#WALL     ty_ += pez * bx_ - pex * bz_
#WALL     tz_ += pex * by_ - pey * bx_
Lx_ = I00 * wx + I01 * wy + I02 * wz
Ly_ = I10 * wx + I11 * wy + I12 * wz
Lz_ = I20 * wx + I21 * wy + I22 * wz
hx_ = tx_ - (wy * Lz_ - wz * Ly_)
hy_ = ty_ - (wz * Lx_ - wx * Lz_)
hz_ = tz_ - (wx * Ly_ - wy * Lx_)
dwx@ = J00 * hx_ + J01 * hy_ + J02 * hz_
dwy@ = J10 * hx_ + J11 * hy_ + J12 * hz_
dwz@ = J20 * hx_ + J21 * hy_ + J22 * hz_
dqw@ = -0.5 * (qx * wx + qy * wy + qz * wz)
dqx@ = 0.5 * (qw * wx + qy * wz - qz * wy)
dqy@ = 0.5 * (qw * wy - qx * wz + qz * wx)
dqz@ = 0.5 * (qw * wz + qx * wy - qy * wx)
dpx@, dpy@, dpz@ = vx, vy, vz
"""


# The contact law: force (Fx_, Fy_, Fz_) of the wall on the robot (world, N) from the penetration
# d_ > 0 and the tip velocity (vex_, vey_, vez_). Lines marked #MU (Coulomb friction) are dropped
# when mu_ = 0. The same text is inlined in the RHS and compiled as ``contact_force``.
_CONTACT_LAW = """
dd_ = vex_ * nx + vey_ * ny + vez_ * nz
fn_ = k_ * d_ + c_ * dd_
if fn_ < 0.0:
    fn_ = 0.0
tvx_ = vex_ - dd_ * nx
tvy_ = vey_ - dd_ * ny
tvz_ = vez_ - dd_ * nz
Fx_ = -fn_ * nx - cv_ * tvx_
Fy_ = -fn_ * ny - cv_ * tvy_
Fz_ = -fn_ * nz - cv_ * tvz_
#MU s_t = sqrt(tvx_ * tvx_ + tvy_ * tvy_ + tvz_ * tvz_)
#MU g_t = mu_ * fn_ * tanh(s_t * inv_eps) / s_t if s_t > 1e-12 else mu_ * fn_ * inv_eps
#MU Fx_ -= g_t * tvx_
#MU Fy_ -= g_t * tvy_
#MU Fz_ -= g_t * tvz_
"""


def _law(coulomb: bool, indent: str) -> list[str]:
    out = []
    for line in _CONTACT_LAW.strip().splitlines():
        if line.startswith("#MU "):
            if not coulomb:
                continue
            line = line[len("#MU ") :]
        out.append(indent + line)
    return out


def _body(has_wall: bool, coulomb: bool, suffix: str, indent: str) -> list[str]:
    lines = []
    for line in _RHS_BODY.strip().splitlines():
        if line.startswith("#WALL "):
            if not has_wall:
                continue
            line = line[len("#WALL ") :]
        if line.strip() == "#CONTACT":
            lines += _law(coulomb, indent + line[: len(line) - len(line.lstrip())])
            continue
        lines.append(indent + line.replace("@", suffix))
    return lines


def _compile_dynamics(
    params: VehicleParams, wall: Wall | None
) -> tuple[Rhs, Integrator, ContactForce | None]:
    """Compile rhs(x, u) -> ẋ, integrate(x, u, h, n) -> x after n RK4 steps of h, and (with a
    wall) contact_force(d, v_ee) -> force on the robot.

    All are generated from :data:`_RHS_BODY` and :data:`_CONTACT_LAW`, so the derivative used by
    ``accelerations`` and the contact force reported are the ones that are integrated. The
    integrator keeps all 13 states and 4 stages in local floats (no lists or calls per stage),
    about twice as fast as an RK4 loop around ``rhs``.
    """
    I = np.asarray(params.inertia_kg_m2, dtype=float)
    J = np.linalg.inv(I)
    ns: dict[str, object] = {"minv": 1.0 / float(params.mass_kg), "gz": -GRAVITY_M_S2}
    for i in range(3):
        for j in range(3):
            ns[f"I{i}{j}"] = float(I[i, j])
            ns[f"J{i}{j}"] = float(J[i, j])
    ns.update(zip(("pex", "pey", "pez"), (float(v) for v in params.p_ee_B_m), strict=True))
    has_wall = wall is not None
    if wall is not None:
        ns.update(zip(("nx", "ny", "nz"), (float(v) for v in wall.normal_W), strict=True))
        ns["c0"] = float(np.dot(wall.point_W, wall.normal_W))
        ns["k_"] = float(wall.stiffness_N_m)
        ns["c_"] = float(wall.damping_N_s_m)
        ns["cv_"] = float(wall.viscous_friction_N_s_m)
        ns["mu_"] = float(wall.coulomb_mu)
        ns["inv_eps"] = 1.0 / COULOMB_SMOOTHING_M_S
    coulomb = wall is not None and wall.coulomb_mu > 0.0
    ns["sqrt"] = math.sqrt
    ns["tanh"] = math.tanh
    names = _STATE_NAMES
    unpack_x = ", ".join(names) + " = x"
    unpack_u = "fbx, fby, fbz, tbx, tby, tbz = u"

    src = ["def rhs(x, u):", "    " + unpack_x, "    " + unpack_u]
    src += _body(has_wall, coulomb, "", "    ")
    src.append("    return (" + ", ".join(f"d{n}" for n in names) + ")")

    src += ["def integrate(x, u, h, n):", "    " + unpack_u, "    hh = 0.5 * h", "    h6 = h / 6.0"]
    src.append("    " + ", ".join(f"{n}0" for n in names) + " = x")
    src.append("    for _ in range(n):")
    for stage, (prev, c) in enumerate(((None, ""), ("1", "hh"), ("2", "hh"), ("3", "h")), 1):
        # stage state: x0 + c k_prev (stage 1: x0 itself)
        if prev is None:
            rhs_state = ", ".join(f"{n}0" for n in names)
        else:
            rhs_state = ", ".join(f"{n}0 + {c} * d{n}{prev}" for n in names)
        src.append("        " + ", ".join(names) + " = " + rhs_state)
        src += _body(has_wall, coulomb, str(stage), "        ")
    for n in names:
        src.append(f"        {n}0 += h6 * (d{n}1 + 2.0 * (d{n}2 + d{n}3) + d{n}4)")
    src.append("        r_ = 1.0 / sqrt(qw0 * qw0 + qx0 * qx0 + qy0 * qy0 + qz0 * qz0)")
    src.append("        qw0 *= r_; qx0 *= r_; qy0 *= r_; qz0 *= r_")
    src.append("    return [" + ", ".join(f"{n}0" for n in names) + "]")
    if has_wall:
        src.append("def contact_force(d_, vex_, vey_, vez_):")
        src += _law(coulomb, "    ")
        src.append("    return Fx_, Fy_, Fz_")
    exec(compile("\n".join(src), "<thex_sitl.sim.plant dynamics>", "exec"), ns)
    return ns["rhs"], ns["integrate"], ns.get("contact_force")  # type: ignore[return-value]


def contact_law(params: VehicleParams, wall: Wall) -> ContactForce:
    """The wall's force on the robot, contact_force(d, v_ee) -> (Fx, Fy, Fz) in W (N), compiled
    from the same source as the integrated dynamics (other backends use it too)."""
    force = _compile_dynamics(params, wall)[2]
    assert force is not None  # compiled whenever there is a wall
    return force


def initial_state(params: VehicleParams, p_W: Array, q_WB: Array, v_W: Array | None,
                  w_B: Array | None, omega_rad_s: Array | None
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
        self._G = wrench_map(params)
        self._motors: MotorModel = motors if motors is not None else IdealMotors(params)
        self._pe = [float(v) for v in params.p_ee_B_m]
        self._wall: Wall | None = None
        self._rhs: Rhs
        self._integrator: Integrator
        self._contact_force: ContactForce | None
        self._wall_plane = (1.0, 0.0, 0.0, 0.0)  # (n, point·n) of the wall, floats
        self._R_CW = np.eye(3)
        self._state: State | None = None
        self._acc: tuple[Array, Array] | None = None
        self._contact_cache: tuple[float, tuple[float, float, float]] | None = None
        self._x: list[float] = [0.0] * 13
        self._u: tuple[float, ...] = (0.0,) * 6
        self._omega = np.zeros(6)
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

    def _invalidate(self) -> None:
        """Forget everything derived from the state (after a step, reset or wall change)."""
        self._state = None
        self._acc = None
        self._contact_cache = None

    def set_wall(self, wall: Wall | None) -> None:
        """Replace (or remove, with None) the wall; takes effect from the next evaluation."""
        self._wall = wall
        self._rhs, self._integrator, self._contact_force = _compile_dynamics(self.params, wall)
        if wall is not None:
            nx, ny, nz = (float(v) for v in wall.normal_W)
            self._wall_plane = (nx, ny, nz, float(np.dot(wall.point_W, wall.normal_W)))
            self._R_CW = np.asarray(wall.R_WC, dtype=float).T.copy()
        self._invalidate()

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
        self._u = tuple((self._G @ (self._omega * self._omega)).tolist())
        self._x = [*p.tolist(), *v.tolist(), *q.tolist(), *w.tolist()]
        self._t = float(t_s)
        self._invalidate()

    # ------------------------------------------------------------------ stepping
    def step(self, omega_cmd_rad_s: Array) -> State:
        """Apply a propeller-speed command for one control period and return the new state."""
        omega = self._motors.step(omega_cmd_rad_s, self.dt_s)
        self._omega = omega
        self._u = tuple((self._G @ (omega * omega)).tolist())
        self._integrate()
        return self.state

    def step_omega2(self, omega2: Array) -> State:
        """Hold the given squared speeds ω² ((rad/s)², (6,), >= 0) for one period, bypassing the
        motor model and its limits (test and oracle hook, e.g. ω² = 0 for free fall). The motor
        model is reset to √ω² so a following :meth:`step` starts from there."""
        w2 = as_array(omega2, 6, "omega2")
        if np.any(w2 < 0.0) or not np.all(np.isfinite(w2)):
            raise ValueError(f"omega2 must be finite and >= 0, got {w2.tolist()}")
        self._omega = np.sqrt(w2)
        self._motors.reset(self._omega)
        self._u = tuple((self._G @ w2).tolist())
        self._integrate()
        return self.state

    def _integrate(self) -> None:
        self._x = self._integrator(self._x, self._u, self._h, self.substeps)
        self._t += self.dt_s
        self._invalidate()

    # ------------------------------------------------------------------ outputs
    @property
    def t_s(self) -> float:
        return self._t

    @property
    def state(self) -> State:
        """True state (built lazily, cached until the next step)."""
        if self._state is None:
            x = np.array(self._x)  # one fresh buffer; the fields are views of it
            self._state = State(self._t, x[0:3], x[3:6], x[6:10], x[10:13], self._omega.copy())
        return self._state

    @property
    def body_wrench_B(self) -> Array:
        """Actuation wrench [f_B; τ_B] = G ω² of the current rotor speeds (N, N m)."""
        return np.array(self._u)

    def accelerations(self) -> tuple[Array, Array]:
        """True (a_W (m/s²), ω̇_B (rad/s²)) at the current state and current rotor speeds.

        Cached until the next step; the arrays are read-only."""
        if self._acc is None:
            k = self._rhs(self._x, self._u)
            a_W, wdot_B = np.array(k[3:6]), np.array(k[10:13])
            a_W.flags.writeable = False
            wdot_B.flags.writeable = False
            self._acc = (a_W, wdot_B)
        return self._acc

    def _contact(self) -> tuple[float, tuple[float, float, float]]:
        """(penetration d (m), force of the wall on the robot (N, world)), cached per state.

        Same kinematics and formula as the integrated right-hand side, on floats."""
        if self._contact_cache is None:
            wall_f = self._contact_force
            if wall_f is None:
                self._contact_cache = (-math.inf, (0.0, 0.0, 0.0))
                return self._contact_cache
            px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = self._x
            pex, pey, pez = self._pe
            nx, ny, nz, c0 = self._wall_plane
            R00 = 1.0 - 2.0 * (qy * qy + qz * qz)
            R01 = 2.0 * (qx * qy - qw * qz)
            R02 = 2.0 * (qx * qz + qw * qy)
            R10 = 2.0 * (qx * qy + qw * qz)
            R11 = 1.0 - 2.0 * (qx * qx + qz * qz)
            R12 = 2.0 * (qy * qz - qw * qx)
            R20 = 2.0 * (qx * qz - qw * qy)
            R21 = 2.0 * (qy * qz + qw * qx)
            R22 = 1.0 - 2.0 * (qx * qx + qy * qy)
            d = (
                (px + R00 * pex + R01 * pey + R02 * pez) * nx
                + (py + R10 * pex + R11 * pey + R12 * pez) * ny
                + (pz + R20 * pex + R21 * pey + R22 * pez) * nz
                - c0
            )
            F = (0.0, 0.0, 0.0)
            if d > 0.0:
                cx, cy, cz = wy * pez - wz * pey, wz * pex - wx * pez, wx * pey - wy * pex
                F = wall_f(
                    d,
                    vx + R00 * cx + R01 * cy + R02 * cz,
                    vy + R10 * cx + R11 * cy + R12 * cz,
                    vz + R20 * cx + R21 * cy + R22 * cz,
                )
            self._contact_cache = (d, F)
        return self._contact_cache

    def penetration_m(self) -> float:
        """Signed penetration d of the tip into the wall (m, > 0 inside); -inf without a wall."""
        return self._contact()[0]

    def in_contact(self) -> bool:
        """The tip penetrates the wall (d > 0), i.e. the contact model is active."""
        return self._contact()[0] > 0.0

    def contact_force_W(self) -> Array:
        """Force (N, world frame) the end-effector applies TO the environment; zero off contact."""
        fx, fy, fz = self._contact()[1]
        return np.array([-fx, -fy, -fz])

    def contact_wrench_C(self) -> Array:
        """True wrench [f; m] the end-effector applies TO the environment, C-frame components,
        moments about the tip (zero for the point contact); zeros when not in contact."""
        out = np.zeros(6)
        if self._wall is not None:
            out[:3] = self._R_CW @ self.contact_force_W()
        return out
