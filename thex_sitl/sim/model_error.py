"""Controller-side model errors (thesis section 5: "maximum deviation of 7%").

The plant always uses the true parameters; the controller gets a perturbed copy. One random draw
per call, reproducible from the ``numpy.random.Generator`` passed in.

- ``"none"``: the exact model.
- ``"M"``: mass and each principal inertia multiplied by independent factors U[1 − δ, 1 + δ]
  (the generalised mass matrix M = diag(m I₃, I) is perturbed; G is the true one).
- ``"G"``: every entry of the wrench map G multiplied by an independent factor U[1 − δ, 1 + δ]
  (mass and inertia are the true ones). The perturbed G must stay invertible for the
  controllers' allocation, so a draw whose condition number exceeds ``MAX_G_CONDITION`` is
  redrawn (with δ = 0.07 and the shipped geometry, cond(G) ≈ 8, this essentially never happens).
"""

from __future__ import annotations

import numpy as np

from thex_sitl.model.params import VehicleParams
from thex_sitl.model.so3 import Array
from thex_sitl.model.wrench import wrench_map

MODEL_ERROR_KINDS = ("none", "M", "G")
MAX_G_CONDITION = 1.0e8  # redraw a perturbed G beyond this (numerically rank-deficient)
_MAX_REDRAWS = 100


def perturb_model(
    params: VehicleParams,
    kind: str,
    max_dev: float = 0.07,
    rng: np.random.Generator | None = None,
) -> tuple[VehicleParams, Array]:
    """(params for the controller, G (6x6) for the controller) under model error ``kind``.

    max_dev: δ, the largest relative deviation of each perturbed quantity, 0 <= δ < 1.
    rng: required for "M" and "G" (not used by "none").
    """
    if kind not in MODEL_ERROR_KINDS:
        choices = ", ".join(repr(k) for k in MODEL_ERROR_KINDS)
        raise ValueError(f"unknown model error kind {kind!r}; choose one of {choices}")
    if not 0.0 <= max_dev < 1.0:
        raise ValueError(f"max_dev must lie in [0, 1), got {max_dev}")
    G = wrench_map(params)
    if kind == "none":
        return params, G
    if rng is None:
        raise ValueError(f"model error {kind!r} needs a numpy.random.Generator (rng=...)")
    lo, hi = 1.0 - max_dev, 1.0 + max_dev
    if kind == "M":
        f = rng.uniform(lo, hi, size=4)
        return params.scaled(mass_factor=float(f[0]), inertia_factors=f[1:]), G
    for _ in range(_MAX_REDRAWS):
        G_ctrl = G * rng.uniform(lo, hi, size=G.shape)
        if np.linalg.cond(G_ctrl) < MAX_G_CONDITION:
            return params, G_ctrl
    raise ValueError(  # only reachable for a nearly singular true G with a large max_dev
        f"could not draw a full-rank perturbed G in {_MAX_REDRAWS} tries (max_dev={max_dev})"
    )
