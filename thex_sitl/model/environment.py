"""The planar environment: wall pose and contact-model parameters, and the contact types.

The contact frame C has its x axis along the wall normal pointing *into* the wall; y_C and z_C
span the surface. The wall surface is the plane through ``point_W`` with normal x_C; the
end-effector penetrates when (p_ee − point_W)·x_C > 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from thex_sitl.model.so3 import Array


class ContactType(Enum):
    """Contact types of the thesis' selector s (section 8.4), with the components of the
    contact wrench [f_x, f_y, f_z, M_x, M_y, M_z] (C frame) they constrain."""

    FULL = "full"  # s = [1 1 1 1 1 1]: eqs. 63-67
    POINT = "point"  # s = [1 1 1 0 0 0]: eqs. 63, 64
    NORMAL = "normal"  # s = [1 0 0 0 0 0]: eq. 63 (the thesis' experiments)
    NORMAL_ORIENTATION = "normal_orientation"  # s = [1 0 0 0 1 1]: eqs. 63, 65, 66

    @property
    def selected(self) -> tuple[int, ...]:
        """Indices of the constrained components of the 6-D end-effector twist / wrench."""
        return _SELECTED[self]

    @property
    def selector(self) -> Array:
        """The thesis' s vector (0/1, length 6)."""
        s = np.zeros(6)
        s[list(self.selected)] = 1.0
        return s


_SELECTED: dict[ContactType, tuple[int, ...]] = {
    ContactType.FULL: (0, 1, 2, 3, 4, 5),
    ContactType.POINT: (0, 1, 2),
    ContactType.NORMAL: (0,),
    ContactType.NORMAL_ORIENTATION: (0, 4, 5),
}


@dataclass(frozen=True)
class ContactParams:
    """Contact-stability set K (eqs. 63-67) and its approximations."""

    contact_type: ContactType = ContactType.NORMAL
    f_min_N: float = 0.5  # f_x > f_min >= 0 (63)
    mu_s: float = 0.5  # static friction (64)
    mu_torsion_m: float = 0.01  # |M_x / f_x| < mu_x (67), metres
    y_range_m: tuple[float, float] = (-0.01, 0.01)  # y_c^min < -M_z/f_x < y_c^max (66)
    z_range_m: tuple[float, float] = (-0.01, 0.01)  # z_c^min < M_y/f_x < z_c^max (65)
    cone_sides: int = 8  # regular polygon inscribed in the friction circle (8.4.4)

    def __post_init__(self) -> None:
        if self.f_min_N < 0:
            raise ValueError(f"f_min_N must be >= 0, got {self.f_min_N}")
        if self.mu_s <= 0 or self.mu_torsion_m <= 0:
            raise ValueError("mu_s and mu_torsion_m must be > 0")
        for name, (lo, hi) in (("y_range_m", self.y_range_m), ("z_range_m", self.z_range_m)):
            if not lo < hi:
                raise ValueError(f"{name} must be (min, max) with min < max, got {(lo, hi)}")
        if self.cone_sides < 3:
            raise ValueError(f"cone_sides must be >= 3, got {self.cone_sides}")


@dataclass(frozen=True)
class Ground:
    """The floor z_W = ``z_m`` (W z up) under the vehicle's landing-gear feet: each foot below
    it gets a normal force k·d + c·ḋ (≥ 0) and tangential viscous + Coulomb friction, so the
    vehicle rests on it disarmed, idles on it armed and lands on it (issue 27; docs/px4.md)."""

    z_m: float = 0.0
    stiffness_N_m: float = 2.0e4  # per foot: 2 kg on 4 feet sink 0.25 mm
    damping_N_s_m: float = 150.0  # per foot, while penetrating (ζ ≈ 0.75 on 4 feet)
    viscous_friction_N_s_m: float = 20.0  # per foot, tangential
    coulomb_mu: float = 0.8  # rubber feet on a floor


@dataclass(frozen=True)
class Wall:
    """A rigid planar wall and the plant's compliant contact model of it (thesis 4.2)."""

    point_W: Array  # m, a point on the surface
    R_WC: Array  # contact frame -> world; column 0 is the normal into the wall
    stiffness_N_m: float = 1.0e4  # normal spring
    damping_N_s_m: float = 150.0  # normal damper (acts only while penetrating)
    viscous_friction_N_s_m: float = 5.0  # tangential viscous friction
    coulomb_mu: float = 0.0  # optional Coulomb friction (0 = off, as in the thesis)

    @property
    def normal_W(self) -> Array:
        return self.R_WC[:, 0]

    def penetration_m(self, p_ee_W: Array) -> float:
        """Signed penetration of a point along the normal (> 0: inside the wall)."""
        return float((p_ee_W - self.point_W) @ self.R_WC[:, 0])
