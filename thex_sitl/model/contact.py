"""Contact model of thesis section 8.4: end-effector kinematics, the contact Jacobian, the
contact-stability set K (eqs. 63-67), its linearisation (8.4.4), the parametrization γ (eq. 69,
corrected), its Jacobian Φ (eq. 71) and its inverse, and the FT-sensor <-> contact-frame maps.

Frames and conventions (fixed for the project):

- ν = [v_W; ω_B]: CoM velocity in W, body rate in B; R = R_WB, Ṙ = R hat(ω_B).
- The end-effector tip sits at the constant body point p_ee_B; the wall is static.
- C is the contact frame of the wall (x_C = wall normal pointing *into* the wall), R_WC: C -> W,
  R_CW = R_WCᵀ.
- ``w_con`` (C-frame components [f_x, f_y, f_z, M_x, M_y, M_z], moments about the tip) is the
  wrench the end-effector applies TO the environment. The robot feels −w_con:
  ``M a = w_g + w_c + G_v ω² − J_conᵀ w_con``.
- A contact type selects n_c components (``contact_type.selected``); ``w_sel`` / ``xi`` / the rows
  of J_con are those components, in that order.

End-effector kinematics (the thesis' eqs. 52-56 mix frames; this is the derivation):

    p_ee_W = p_W + R p_ee,   v_ee_W = v_W − R hat(p_ee) ω_B,   ω_ee_W = R ω_B,

    J_full = [[R_CW, −R_CW R hat(p_ee)], [0, R_CW R]]          (6x6, ν -> [v_ee_C; ω_ee_C])
    J̇_full = [[0, −R_CW R hat(ω_B) hat(p_ee)], [0, R_CW R hat(ω_B)]]

J_con / J̇_con are the selected rows. By duality, −J_fullᵀ w_con is the wrench
[force_W; torque_B about the CoM] the robot feels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from thex_sitl.model.environment import ContactParams, ContactType
from thex_sitl.model.so3 import Array, cross3, hat

#: Largest |tanh ξ_k| that :func:`gamma_inverse_checked` returns (keeps atanh finite).
TANH_CLAMP = 1.0 - 1e-6
#: |ξ_k| (k >= 2) reached at the clamp, ≈ 7.25. A controller integrating ξ̇ should keep the tanh
#: arguments within a box of this order: in double precision tanh(±19.1) is exactly ±1, where
#: γ touches the boundary of K and Φ becomes singular.
XI_TANH_MAX = math.atanh(TANH_CLAMP)
#: Default clamp of the normal force above f_min before inversion, N.
EPS_F_N = 1e-3
# Relative radial margin of the friction projection inside the image boundary.
_FRICTION_RADIAL_MARGIN = 1e-9

_SEL_INDEX: dict[ContactType, NDArray[np.intp]] = {
    ct: np.array(ct.selected, dtype=np.intp) for ct in ContactType
}
# Which parts of the wrench a type carries: (friction f_y,f_z; torsion M_x; CoP M_y; CoP M_z).
_PARTS: dict[ContactType, tuple[bool, bool, bool, bool]] = {
    ct: (1 in ct.selected, 3 in ct.selected, 4 in ct.selected, 5 in ct.selected) for ct in ContactType
}


def _type(params: ContactParams, contact_type: ContactType | None) -> ContactType:
    return params.contact_type if contact_type is None else contact_type


# --------------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------------


def ee_pose(p_W: Array, R: Array, p_ee_B: Array) -> tuple[Array, Array]:
    """End-effector tip position in W (m) and orientation R_W,ee = R (the tip is rigid in B)."""
    return p_W + R @ p_ee_B, R


def ee_twist_C(v_W: Array, R: Array, w_B: Array, R_WC: Array, p_ee_B: Array) -> Array:
    """[v_ee_C (m/s); ω_ee_C (rad/s)] = J_full ν: tip velocity and angular velocity in C.

    v_ee_W = v_W + R (ω_B × p_ee_B),  ω_ee_W = R ω_B, both rotated by R_CW = R_WCᵀ.
    """
    out = np.empty(6)
    out[:3] = R_WC.T @ (v_W + R @ cross3(w_B, p_ee_B))
    out[3:] = R_WC.T @ (R @ w_B)
    return out


def ee_jacobian_full(R: Array, R_WC: Array, p_ee_B: Array) -> Array:
    """J_full (6x6) = [[R_CW, −R_CW R hat(p_ee)], [0, R_CW R]]: ν -> C-frame tip twist."""
    R_CB = R_WC.T @ R
    J = np.zeros((6, 6))
    J[:3, :3] = R_WC.T
    J[:3, 3:] = -R_CB @ hat(p_ee_B)
    J[3:, 3:] = R_CB
    return J


def contact_jacobian(R: Array, R_WC: Array, p_ee_B: Array, contact_type: ContactType) -> Array:
    """J_con (n_c x 6): the rows of J_full selected by the contact type.

    The holonomic constraint of the contact is J_con ν = 0 and J_con a + J̇_con ν = 0 (eq. 57).
    """
    if contact_type is ContactType.NORMAL:
        # Row 0 only: [n_Wᵀ, (p_ee × Rᵀ n_W)ᵀ] with n_W = x_C, since −nᵀ R hat(p) = (p × Rᵀ n)ᵀ.
        n_W = R_WC[:, 0]
        J = np.empty((1, 6))
        J[0, :3] = n_W
        J[0, 3:] = cross3(p_ee_B, R.T @ n_W)
        return J
    return ee_jacobian_full(R, R_WC, p_ee_B)[_SEL_INDEX[contact_type]]


def contact_jacobian_dot(
    R: Array, w_B: Array, R_WC: Array, p_ee_B: Array, contact_type: ContactType
) -> Array:
    """J̇_con (n_c x 6): selected rows of [[0, −R_CW R hat(ω) hat(p_ee)], [0, R_CW R hat(ω)]].

    From Ṙ = R hat(ω_B) with a static wall (R_WC constant) and p_ee_B constant.
    """
    if contact_type is ContactType.NORMAL:
        # Row 0: −rᵀ hat(ω) hat(p) = (p × (r × ω))ᵀ with r = Rᵀ x_C.
        Jd1 = np.zeros((1, 6))
        Jd1[0, 3:] = cross3(p_ee_B, cross3(R.T @ R_WC[:, 0], w_B))
        return Jd1
    R_CB_w = R_WC.T @ R @ hat(w_B)
    Jd = np.zeros((6, 6))
    Jd[:3, 3:] = -R_CB_w @ hat(p_ee_B)
    Jd[3:, 3:] = R_CB_w
    return Jd[_SEL_INDEX[contact_type]]


def contact_wrench_to_robot(
    w_sel: Array, R: Array, R_WC: Array, p_ee_B: Array, contact_type: ContactType
) -> Array:
    """−J_conᵀ w_sel: the wrench [force_W (N); torque_B about the CoM (N m)] the robot feels when
    its tip applies w_sel (selected C-frame components, moments about the tip) to the wall.

    force_W = −R_WC f_C,  torque_B = p_ee × (Rᵀ force_W) − Rᵀ R_WC M_C.
    """
    out = np.empty(6)
    if contact_type is ContactType.NORMAL:
        n_W = R_WC[:, 0]
        f_n = float(w_sel[0])
        out[:3] = -f_n * n_W
        out[3:] = -f_n * cross3(p_ee_B, R.T @ n_W)
        return out
    w6 = embed_selected(w_sel, contact_type)
    f_W = R_WC @ w6[:3]
    out[:3] = -f_W
    out[3:] = -cross3(p_ee_B, R.T @ f_W) - R.T @ (R_WC @ w6[3:])
    return out


def select(w6: Array, contact_type: ContactType) -> Array:
    """The components of a 6-vector selected by the contact type (a copy)."""
    return np.asarray(w6, dtype=float)[_SEL_INDEX[contact_type]]


def embed_selected(w_sel: Array, contact_type: ContactType) -> Array:
    """A 6-vector with ``w_sel`` at the selected components and zeros elsewhere."""
    w6 = np.zeros(6)
    w6[_SEL_INDEX[contact_type]] = w_sel
    return w6


# --------------------------------------------------------------------------------------------
# FT sensor <-> contact frame
# --------------------------------------------------------------------------------------------


def ft_to_contact(ft_S: Array, R: Array, R_WC: Array, p_ft_B: Array, R_B_ft: Array, p_ee_B: Array) -> Array:
    """Contact wrench w_C (C frame, moments about the tip) from an FT reading.

    Inputs: ft_S = [f_S (N); m_S (N m)], the wrench applied to the environment, in the sensor
    frame S, moments about the sensor origin; R = R_WB; R_WC; p_ft_B (m) sensor origin and
    R_B_ft (S -> B) sensor orientation; p_ee_B (m) tip. The stick between sensor and tip is rigid
    and massless, so the same wrench passes through both; only the reference point moves:

        f_B = R_B_ft f_S,  m_tip_B = R_B_ft m_S + (p_ft_B − p_ee_B) × f_B,
        w_C = [R_CB f_B; R_CB m_tip_B],  R_CB = R_WCᵀ R.
    """
    R_CB = R_WC.T @ R
    f_B = R_B_ft @ ft_S[:3]
    m_tip_B = R_B_ft @ ft_S[3:] + cross3(p_ft_B - p_ee_B, f_B)
    out = np.empty(6)
    out[:3] = R_CB @ f_B
    out[3:] = R_CB @ m_tip_B
    return out


def contact_to_ft(w_C: Array, R: Array, R_WC: Array, p_ft_B: Array, R_B_ft: Array, p_ee_B: Array) -> Array:
    """Inverse of :func:`ft_to_contact`: the ideal FT reading (sensor frame and origin) of the
    contact wrench w_C (C frame, moments about the tip)."""
    R_BC = R.T @ R_WC
    f_B = R_BC @ w_C[:3]
    m_ft_B = R_BC @ w_C[3:] + cross3(p_ee_B - p_ft_B, f_B)
    out = np.empty(6)
    out[:3] = R_B_ft.T @ f_B
    out[3:] = R_B_ft.T @ m_ft_B
    return out


# --------------------------------------------------------------------------------------------
# Contact-stability set K
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StabilityMargins:
    """Margins of the constraints 63-67, written without division by f_x (positive = inside).

    Unconstrained entries (not in the contact type's subset) are +inf.
    normal_N = f_x − f_min (63); friction_N = μ_s f_x − √(f_y²+f_z²) (64);
    cop_z_N_m = min(M_y − z_min f_x, z_max f_x − M_y) (65);
    cop_y_N_m = min(−M_z − y_min f_x, y_max f_x + M_z) (66); torsion_N_m = μ_x f_x − |M_x| (67).
    For f_x > 0 these are f_x times the margins of the printed ratios; for f_x <= 0 at least one
    of each pair is <= 0, so the test "all margins > 0" equals eqs. 63-67.
    """

    normal_N: float
    friction_N: float = math.inf
    cop_z_N_m: float = math.inf
    cop_y_N_m: float = math.inf
    torsion_N_m: float = math.inf

    @property
    def min(self) -> float:
        """The smallest margin (NaN if any margin is NaN)."""
        vals = (self.normal_N, self.friction_N, self.cop_z_N_m, self.cop_y_N_m, self.torsion_N_m)
        if any(math.isnan(v) for v in vals):
            return math.nan
        return min(vals)


def stability_margins(
    w_C: Array, params: ContactParams, contact_type: ContactType | None = None
) -> StabilityMargins:
    """Margins of the subset of eqs. 63-67 that the contact type enforces, for the full C-frame
    wrench w_C = [f_x, f_y, f_z, M_x, M_y, M_z] (N, N m about the tip).

    Subsets: FULL 63-67, POINT 63-64, NORMAL 63, NORMAL_ORIENTATION 63, 65, 66.
    """
    ct = _type(params, contact_type)
    fx, fy, fz, mx, my, mz = (float(v) for v in w_C)
    # The subset of 63-67 a type enforces is exactly the one its selected components carry.
    fric, tors, cz, cy = _PARTS[ct]
    z_min, z_max = params.z_range_m
    y_min, y_max = params.y_range_m
    return StabilityMargins(
        normal_N=fx - params.f_min_N,
        friction_N=params.mu_s * fx - math.hypot(fy, fz) if fric else math.inf,
        cop_z_N_m=min(my - z_min * fx, z_max * fx - my) if cz else math.inf,
        cop_y_N_m=min(-mz - y_min * fx, y_max * fx + mz) if cy else math.inf,
        torsion_N_m=params.mu_torsion_m * fx - abs(mx) if tors else math.inf,
    )


def in_stability_set(
    w_C: Array,
    params: ContactParams,
    contact_type: ContactType | None = None,
    strict: bool = True,
) -> bool:
    """True if the C-frame wrench w_C (6,) satisfies the contact type's subset of eqs. 63-67.

    ``strict=True`` uses the printed strict inequalities, ``False`` their closure. NaN -> False.
    """
    m = stability_margins(w_C, params, contact_type).min
    if math.isnan(m):
        return False
    return m > 0.0 if strict else m >= 0.0


def linear_stability_constraints(
    params: ContactParams, contact_type: ContactType | None = None
) -> tuple[Array, Array, Array]:
    """(C, lb, ub) with lb <= C w_sel <= ub a linear inner approximation of K (section 8.4.4).

    C has shape (m, n_c) and acts on the selected components w_sel. Rows, in order:

    - f_x >= f_min (63);
    - friction (64), N = params.cone_sides rows: cos θ_k f_y + sin θ_k f_z − μ_s cos(π/N) f_x <= 0
      with θ_k = 2πk/N, a regular N-gon inscribed in the circle of radius μ_s f_x (polygon ⊂ disk);
    - torsion (67): M_x − μ_x f_x <= 0 and M_x + μ_x f_x >= 0;
    - CoP z (65): M_y − z_max f_x <= 0 and M_y − z_min f_x >= 0;
    - CoP y (66): M_z + y_max f_x >= 0 and M_z + y_min f_x <= 0.

    One-sided rows use ±np.inf. The closure of K is approximated (f_x >= f_min is not strict).
    """
    ct = _type(params, contact_type)
    fric, tors, cz, cy = _PARTS[ct]
    n_c = len(ct.selected)
    rows: list[Array] = []
    lbs: list[float] = []
    ubs: list[float] = []

    def row(coeffs: dict[int, float], lb: float, ub: float) -> None:
        r = np.zeros(n_c)
        for comp, c in coeffs.items():
            r[ct.selected.index(comp)] = c
        rows.append(r)
        lbs.append(lb)
        ubs.append(ub)

    inf = math.inf
    row({0: 1.0}, params.f_min_N, inf)
    if fric:
        N = params.cone_sides
        apothem = params.mu_s * math.cos(math.pi / N)
        for k in range(N):
            th = 2.0 * math.pi * k / N
            row({0: -apothem, 1: math.cos(th), 2: math.sin(th)}, -inf, 0.0)
    if tors:
        mu_x = params.mu_torsion_m
        row({0: -mu_x, 3: 1.0}, -inf, 0.0)
        row({0: mu_x, 3: 1.0}, 0.0, inf)
    if cz:
        z_min, z_max = params.z_range_m
        row({0: -z_max, 4: 1.0}, -inf, 0.0)
        row({0: -z_min, 4: 1.0}, 0.0, inf)
    if cy:
        y_min, y_max = params.y_range_m
        row({0: y_max, 5: 1.0}, 0.0, inf)
        row({0: y_min, 5: 1.0}, -inf, 0.0)
    return np.array(rows), np.array(lbs), np.array(ubs)


# --------------------------------------------------------------------------------------------
# Parametrization γ, Φ = ∂γ/∂ξ, γ⁻¹
# --------------------------------------------------------------------------------------------


# The numerics of γ, Φ and γ⁻¹ are compiled (numba): the jerk-level controller calls them every
# period. Inputs are packed by :func:`packed_contact`: ``cp`` = [f_min, μ_s, μ_x, δ_z, δ_z0, δ_y,
# δ_y0] and the part flags (friction, torsion, CoP z, CoP y); the selected components are in the
# order of ``contact_type.selected`` (f_x first), so NORMAL is the case with no parts.
CP_F_MIN, CP_MU_S, CP_MU_X, CP_DZ, CP_DZ0, CP_DY, CP_DY0 = range(7)


@lru_cache(maxsize=64)
def packed_contact(
    params: ContactParams, contact_type: ContactType | None = None
) -> tuple[Array, tuple[bool, bool, bool, bool]]:
    """(cp, parts) of a contact model for the compiled kernels (cached; cp is read-only)."""
    ct = _type(params, contact_type)
    z_min, z_max = params.z_range_m
    y_min, y_max = params.y_range_m
    cp = np.array(
        [
            params.f_min_N,
            params.mu_s,
            params.mu_torsion_m,
            0.5 * (z_max - z_min),
            0.5 * (z_max + z_min),
            0.5 * (y_max - y_min),
            0.5 * (y_max + y_min),
        ]
    )
    cp.flags.writeable = False
    return cp, _PARTS[ct]


@njit(cache=True)
def _sech2(x: float) -> float:
    """sech² x = 1 − tanh² x without cancellation or overflow for large |x|."""
    e = math.exp(-2.0 * abs(x))
    return 4.0 * e / ((1.0 + e) * (1.0 + e))


def gamma_normal(xi_1: float, f_min_N: float) -> float:
    """Scalar γ for the NORMAL type: f_x = e^{ξ₁} + f_min (N)."""
    return math.exp(xi_1) + f_min_N


@njit(cache=True)
def gamma_into(xi: Array, cp: Array, fric: bool, tors: bool, cz: bool, cy: bool, out: Array) -> None:
    """out = γ(ξ) (see :func:`gamma`), compiled."""
    F = math.exp(xi[0]) + cp[CP_F_MIN]
    out[0] = F
    j = 1
    if fric:
        t2, t3 = math.tanh(xi[1]), math.tanh(xi[2])
        muF = cp[CP_MU_S] * F
        out[1] = muF * t2 / math.sqrt(1.0 + t3 * t3)
        out[2] = muF * t3 / math.sqrt(1.0 + t2 * t2)
        j = 3
    if tors:
        out[j] = cp[CP_MU_X] * math.tanh(xi[j]) * F
        j += 1
    if cz:
        out[j] = (cp[CP_DZ] * math.tanh(xi[j]) + cp[CP_DZ0]) * F
        j += 1
    if cy:
        out[j] = (cp[CP_DY] * math.tanh(xi[j]) - cp[CP_DY0]) * F


@njit(cache=True)
def gamma_jacobian_into(xi: Array, cp: Array, fric: bool, tors: bool, cz: bool, cy: bool, Phi: Array) -> None:
    """Phi = ∂γ/∂ξ (see :func:`gamma_jacobian`), compiled; Phi is (n_c, n_c)."""
    Phi[:, :] = 0.0
    E = math.exp(xi[0])
    F = E + cp[CP_F_MIN]
    Phi[0, 0] = E
    j = 1
    if fric:
        t2, t3 = math.tanh(xi[1]), math.tanh(xi[2])
        s2, s3 = _sech2(xi[1]), _sech2(xi[2])
        q2, q3 = math.sqrt(1.0 + t2 * t2), math.sqrt(1.0 + t3 * t3)
        mu = cp[CP_MU_S]
        Phi[1, 0] = mu * t2 * E / q3
        Phi[1, 1] = mu * s2 * F / q3
        Phi[1, 2] = -mu * t2 * F * t3 * s3 / (q3 * q3 * q3)
        Phi[2, 0] = mu * t3 * E / q2
        Phi[2, 1] = -mu * t3 * F * t2 * s2 / (q2 * q2 * q2)
        Phi[2, 2] = mu * s3 * F / q2
        j = 3
    if tors:
        Phi[j, 0] = cp[CP_MU_X] * math.tanh(xi[j]) * E
        Phi[j, j] = cp[CP_MU_X] * _sech2(xi[j]) * F
        j += 1
    if cz:
        Phi[j, 0] = (cp[CP_DZ] * math.tanh(xi[j]) + cp[CP_DZ0]) * E
        Phi[j, j] = cp[CP_DZ] * _sech2(xi[j]) * F
        j += 1
    if cy:
        Phi[j, 0] = (cp[CP_DY] * math.tanh(xi[j]) - cp[CP_DY0]) * E
        Phi[j, j] = cp[CP_DY] * _sech2(xi[j]) * F


def gamma(xi: Array, params: ContactParams, contact_type: ContactType | None = None) -> Array:
    """w_sel = γ(ξ) (eq. 69, corrected), on the selected components; ξ has length n_c.

    With F = e^{ξ₁} + f_min, t_k = tanh ξ_k (ξ_k is the entry mapped to component k; for
    NORMAL_ORIENTATION ξ = [ξ₁, ξ₅, ξ₆] -> [f_x, M_y, M_z]):

        f_x = F
        f_y = μ_s t₂ F / √(1 + t₃²),   f_z = μ_s t₃ F / √(1 + t₂²)      (√(f_y²+f_z²) < μ_s f_x)
        M_x = μ_x t₄ F                                                  (|M_x/f_x| < μ_x, 67)
        M_y = (δ_z t₅ + δ_z0) F,  δ_z = (z_max − z_min)/2, δ_z0 = (z_max + z_min)/2      (65)
        M_z = (δ_y t₆ − δ_y0) F,  δ_y = (y_max − y_min)/2, δ_y0 = (y_max + y_min)/2      (66)

    The thesis' printed rows 4 and 6 (a CoP-type bound on M_x and the torsion bound on M_z) do
    not match the constraints 65-67; these rows do. γ(ξ) ∈ K for every finite ξ in exact
    arithmetic; in double precision tanh saturates to ±1 for |ξ_k| ≳ 19 (see XI_TANH_MAX).
    """
    ct = _type(params, contact_type)
    cp, (fric, tors, cz, cy) = packed_contact(params, ct)
    out = np.empty(len(ct.selected))
    gamma_into(np.asarray(xi, dtype=float), cp, fric, tors, cz, cy, out)
    return out


def gamma_jacobian(xi: Array, params: ContactParams, contact_type: ContactType | None = None) -> Array:
    """Φ(ξ) = ∂γ/∂ξ (n_c x n_c, eq. 71), analytic.

    Structure: column 0 is ∂w/∂ξ₁ = (e^{ξ₁}/F) w (every component is proportional to F,
    dF/dξ₁ = e^{ξ₁}); the friction rows form a 2x2 block in (ξ₂, ξ₃); M_x, M_y, M_z depend only
    on (ξ₁, own ξ). So Φ is block lower-triangular and

        det Φ = e^{ξ₁} · μ_s² F² s₂ s₃ (1 − t₂²t₃²/((1+t₂²)(1+t₃²))) / √((1+t₂²)(1+t₃²))
                · μ_x s₄ F · δ_z s₅ F · δ_y s₆ F      (the factors present for the type),

    s_k = sech² ξ_k: positive for every finite ξ and every contact type (M_z is written as
    (δ_y tanh ξ₆ − δ_y0) F so that ∂M_z/∂ξ₆ > 0; ξ₆ grows as the CoP coordinate −M_z/f_x falls).
    """
    ct = _type(params, contact_type)
    cp, (fric, tors, cz, cy) = packed_contact(params, ct)
    n = len(ct.selected)
    Phi = np.empty((n, n))
    gamma_jacobian_into(np.asarray(xi, dtype=float), cp, fric, tors, cz, cy, Phi)
    return Phi


def gamma_jacobian_det_sign(contact_type: ContactType) -> float:
    """Sign of det Φ for the type (see :func:`gamma_jacobian`): +1 for every type."""
    del contact_type
    return 1.0


@njit(cache=True)
def _friction_image_radius(a: float, b: float) -> float:
    """Radius of the boundary of γ's friction image along the direction of (a, b) ≠ 0.

    The image in (a, b) = (f_y, f_z)/(μ_s f_x) is {a²(1+2b²) < 1, b²(1+2a²) < 1}; with
    m = max(|cos φ|, |sin φ|), n = min(...), the binding condition r²m²(1 + 2r²n²) = 1 gives
    r² = 2 / (m² + √(m⁴ + 8m²n²)) (1 on the axes and the diagonals, ≈ 0.93 in between).
    """
    r = math.hypot(a, b)
    m = max(abs(a), abs(b)) / r
    n = min(abs(a), abs(b)) / r
    m2 = m * m
    return math.sqrt(2.0 / (m2 + math.sqrt(m2 * m2 + 8.0 * m2 * n * n)))


@njit(cache=True)
def _atanh_clamped(t: float) -> tuple[float, bool]:
    if t > TANH_CLAMP:
        return XI_TANH_MAX, True
    if t < -TANH_CLAMP:
        return -XI_TANH_MAX, True
    return math.atanh(t), False


@njit(cache=True)
def _normal_inverse(f_x_N: float, f_min_N: float, eps_f_N: float) -> tuple[float, bool]:
    if not math.isfinite(f_x_N):
        return math.log(eps_f_N), True
    d = f_x_N - f_min_N
    if d < eps_f_N:
        return math.log(eps_f_N), True
    return math.log(d), False


def gamma_inverse_normal_checked(
    f_x_N: float, f_min_N: float, eps_f_N: float = EPS_F_N
) -> tuple[float, bool]:
    """Scalar γ⁻¹ for NORMAL: (ξ₁, projected), ξ₁ = log(max(f_x, f_min + eps_f) − f_min).

    Non-finite f_x maps to log(eps_f) with projected = True.
    """
    x, proj = _normal_inverse(float(f_x_N), float(f_min_N), float(eps_f_N))
    return float(x), bool(proj)


@njit(cache=True)
def gamma_inverse_into(
    w: Array, cp: Array, fric: bool, tors: bool, cz: bool, cy: bool, eps_f_N: float, xi: Array
) -> bool:
    """xi = γ⁻¹(w) after the projection of :func:`gamma_inverse_checked`; returns ``projected``.
    Compiled; ``w`` and ``xi`` have length n_c."""
    n = w.shape[0]
    xi[:] = 0.0
    for k in range(n):
        if not math.isfinite(w[k]):
            xi[0] = math.log(eps_f_N)
            return True
    xi[0], projected = _normal_inverse(w[0], cp[CP_F_MIN], eps_f_N)
    F = cp[CP_F_MIN] + math.exp(xi[0]) if projected else w[0]
    j = 1
    if fric:
        muF = cp[CP_MU_S] * F
        a, b = w[1] / muF, w[2] / muF
        if a != 0.0 or b != 0.0:
            r = math.hypot(a, b)
            r_lim = _friction_image_radius(a, b) * (1.0 - _FRICTION_RADIAL_MARGIN)
            if r > r_lim:
                a, b = a * r_lim / r, b * r_lim / r
                projected = True
        den = 1.0 - a * a * b * b
        xi[1], p2 = _atanh_clamped(a * math.sqrt((1.0 + b * b) / den))
        xi[2], p3 = _atanh_clamped(b * math.sqrt((1.0 + a * a) / den))
        projected = projected or p2 or p3
        j = 3
    if tors:
        xi[j], p = _atanh_clamped(w[j] / (cp[CP_MU_X] * F))
        projected = projected or p
        j += 1
    if cz:
        xi[j], p = _atanh_clamped((w[j] / F - cp[CP_DZ0]) / cp[CP_DZ])
        projected = projected or p
        j += 1
    if cy:
        xi[j], p = _atanh_clamped((w[j] / F + cp[CP_DY0]) / cp[CP_DY])
        projected = projected or p
    return projected


def gamma_inverse_checked(
    w_sel: Array,
    params: ContactParams,
    contact_type: ContactType | None = None,
    eps_f_N: float = EPS_F_N,
) -> tuple[Array, bool]:
    """(ξ, projected): γ⁻¹ of a (measured) selected wrench, after a projection onto γ's image.

    Exact inverse on the image (projected = False there). Otherwise the wrench is first
    projected, in this order, and projected = True:

    1. any non-finite entry: ξ = [log eps_f, 0, ..., 0] (f_x = f_min + eps_f, no friction, no
       torsion, CoP at the centre of the rectangle);
    2. normal force: F = max(f_x, f_min + eps_f), ξ₁ = log(F − f_min) (eps_f_N > 0, N);
    3. friction: (a, b) = (f_y, f_z)/(μ_s F); if outside the image (about 95% of the unit disk),
       scaled radially to (1 − 1e-9) of the image boundary in its direction; then the exact
       solution of t₂ = a√(1+t₃²), t₃ = b√(1+t₂²):
       t₂ = a √((1+b²)/(1−a²b²)),  t₃ = b √((1+a²)/(1−a²b²));
    4. torsion / CoP: t₄ = M_x/(μ_x F), t₅ = (M_y/F − δ_z0)/δ_z, t₆ = (M_z/F + δ_y0)/δ_y;
    5. every t_k is clamped to |t_k| <= TANH_CLAMP = 1 − 1e-6, then ξ_k = atanh t_k.

    The result is always finite, |ξ_k| <= XI_TANH_MAX for k >= 2, and γ(ξ) ∈ K strictly.
    """
    if not eps_f_N > 0.0:
        raise ValueError(f"eps_f_N must be > 0, got {eps_f_N}")
    ct = _type(params, contact_type)
    n = len(ct.selected)
    w = np.array(w_sel, dtype=float).reshape(-1)
    if w.shape[0] != n:
        raise ValueError(f"w_sel must have {n} entries for {ct.name}, got {w.shape[0]}")
    cp, (fric, tors, cz, cy) = packed_contact(params, ct)
    xi = np.empty(n)
    projected = gamma_inverse_into(w, cp, fric, tors, cz, cy, float(eps_f_N), xi)
    return xi, bool(projected)


def gamma_inverse(
    w_sel: Array,
    params: ContactParams,
    contact_type: ContactType | None = None,
    eps_f_N: float = EPS_F_N,
) -> Array:
    """ξ = γ⁻¹(w_sel): exact on the image of γ, projected first otherwise (see
    :func:`gamma_inverse_checked`, which also reports whether a projection happened)."""
    return gamma_inverse_checked(w_sel, params, contact_type, eps_f_N)[0]
