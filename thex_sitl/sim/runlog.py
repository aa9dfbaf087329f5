"""The log of a run: :class:`RunLog` (per-step arrays) and :class:`RunLogWriter`, which fills it
one row per control period with one compiled call and derives the attitude columns at the end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numba.core.errors import NumbaError

from thex_sitl.model.so3 import Array
from thex_sitl.types import SolveInfo


@dataclass
class RunLog:
    """Per-step arrays (N rows). Units and frames are in the names; see ``COLUMNS``."""

    t_s: Array
    p_ref_W: Array
    p_W: Array
    v_W: Array
    rpy_ref: Array
    rpy: Array
    att_err_B: Array
    p_meas_W: Array
    accel_meas_B: Array
    gyro_meas_B: Array
    omega_cmd: Array
    omega_true: Array
    wrench_ref_C: Array
    wrench_true_C: Array
    wrench_meas_C: Array
    wants_contact: Array
    true_contact: Array
    ctrl_contact: Array
    qp_solved: Array
    qp_iterations: Array
    qp_eq_residual: Array
    qp_build_us: Array
    qp_solve_us: Array
    saturated: Array
    saturation: Array  # int8 bits of thex_sitl.types.SAT_SPEED / SAT_RATE / SAT_CONTACT

    @staticmethod
    def allocate(n: int, block: Array | None = None, flags: Array | None = None) -> RunLog:
        """Zeroed log of n rows; the float columns are views of one (n, FLOAT_WIDTH) ``block``
        and the flags of one (n, 5) bool ``flags`` array (allocated if not given), so a row is
        written by one compiled call."""
        block = np.zeros((n, FLOAT_WIDTH)) if block is None else block
        cols = {name: block[:, a:b] if b - a > 1 else block[:, a] for name, (a, b) in _FLOAT_COLS.items()}
        fl = np.zeros((n, len(FLAG_NAMES)), dtype=bool) if flags is None else flags
        cols.update((name, fl[:, i]) for i, name in enumerate(FLAG_NAMES))
        return RunLog(
            **cols, qp_iterations=np.zeros(n, dtype=np.int32), saturation=np.zeros(n, dtype=np.int8)
        )


# Float columns of RunLog in the row block: name -> (first, end) column; computed after the run:
# rpy_ref, rpy, att_err_B (from the logged R_ref and q).
_FLOAT_SIZES = (
    ("t_s", 1),
    ("p_ref_W", 3),
    ("p_W", 3),
    ("v_W", 3),
    ("p_meas_W", 3),
    ("accel_meas_B", 3),
    ("gyro_meas_B", 3),
    ("omega_cmd", 6),
    ("omega_true", 6),
    ("wrench_ref_C", 6),
    ("wrench_true_C", 6),
    ("wrench_meas_C", 6),
    ("qp_eq_residual", 1),
    ("qp_build_us", 1),
    ("qp_solve_us", 1),
    ("rpy_ref", 3),
    ("rpy", 3),
    ("att_err_B", 3),
)
_FLOAT_COLS: dict[str, tuple[int, int]] = {}
_c = 0
for _name, _size in _FLOAT_SIZES:
    _FLOAT_COLS[_name] = (_c, _c + _size)
    _c += _size
FLOAT_WIDTH = _c
FLAG_NAMES = ("wants_contact", "true_contact", "ctrl_contact", "qp_solved", "saturated")


def _f8(x: object) -> Array:
    return np.ascontiguousarray(x, dtype=float)


# The eleven vectors of a log row, in the order of _FLOAT_SIZES (after t_s).
LogVectors = tuple[Any, Any, Any, Any, Any, Any, Any, Any, Any, Any, Any]


def _f8_all(xs: LogVectors) -> LogVectors:
    """The eleven logged vectors of a row as float64 arrays."""
    a = [_f8(x) for x in xs]
    return a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10]


@njit(cache=True)
def _write_row(
    k: int,
    block: Array,
    flags: Array,
    iterations: Array,
    logged: Array,
    R_ref_log: Array,
    q_log: Array,
    t: float,
    p_ref: Array,
    p: Array,
    v: Array,
    p_meas: Array,
    accel: Array,
    gyro: Array,
    omega_cmd: Array,
    omega_true: Array,
    w_ref: Array,
    w_true: Array,
    w_meas: Array,
    eq_res: float,
    build_us: float,
    solve_us: float,
    R_ref: Array,
    q: Array,
    wants: bool,
    true_contact: bool,
    ctrl_contact: bool,
    solved: bool,
    saturated: bool,
    n_iter: int,
) -> None:
    """Row k of the log: the float block in the order of _FLOAT_SIZES, the flag columns in the
    order of FLAG_NAMES, the iteration count, R_ref and q."""
    row = block[k]
    row[0] = t
    i = 1
    for src in (p_ref, p, v, p_meas, accel, gyro):
        for j in range(3):
            row[i + j] = src[j]
        i += 3
    for src in (omega_cmd, omega_true, w_ref, w_true, w_meas):
        for j in range(6):
            row[i + j] = src[j]
        i += 6
    row[i], row[i + 1], row[i + 2] = eq_res, build_us, solve_us
    for a in range(3):
        for b in range(3):
            R_ref_log[k, a, b] = R_ref[a, b]
    for j in range(4):
        q_log[k, j] = q[j]
    f = flags[k]
    f[0], f[1], f[2], f[3], f[4] = wants, true_contact, ctrl_contact, solved, saturated
    iterations[k] = n_iter
    logged[k] = True


class RunLogWriter:
    """The log of an n-period run, written row by row (:meth:`write`); :meth:`finish` returns the
    rows written (a real-time loop may skip periods) with the attitude columns filled in."""

    def __init__(self, n: int) -> None:
        self._block = np.zeros((n, FLOAT_WIDTH))  # the float columns of the log view it
        self._flags = np.zeros((n, len(FLAG_NAMES)), dtype=bool)
        self.log = RunLog.allocate(n, self._block, self._flags)
        self._R_ref = np.zeros((n, 3, 3))
        self._q_true = np.zeros((n, 4))
        self._logged = np.zeros(n, dtype=bool)

    def write(
        self,
        k: int,
        t: Any,
        vecs: LogVectors,
        R: Any,
        q: Any,
        flags: tuple[Any, Any, Any, Any, Any],
        info: SolveInfo,
        saturation: int,
    ) -> None:
        """Row k: time, the eleven vectors (order of _FLOAT_SIZES after t_s), R_ref, the true
        quaternion, the flags (order of FLAG_NAMES), the QP's record and the saturation bits."""
        try:
            self._write(k, t, vecs, R, q, flags, info)
        except (TypeError, NumbaError):  # not float64 arrays (e.g. lists from a test harness)
            b = tuple(bool(f) for f in flags)
            self._write(k, float(t), _f8_all(vecs), _f8(R), _f8(q), (b[0], b[1], b[2], b[3], b[4]), info)
        self.log.saturation[k] = saturation

    def _write(
        self,
        k: int,
        t: float,
        vecs: LogVectors,
        R: Any,
        q: Any,
        flags: tuple[bool, bool, bool, bool, bool],
        info: SolveInfo,
    ) -> None:
        _write_row(
            k,
            self._block,
            self._flags,
            self.log.qp_iterations,
            self._logged,
            self._R_ref,
            self._q_true,
            t,
            *vecs,
            info.eq_residual,
            info.build_time_us,
            info.solve_time_us,
            R,
            q,
            *flags,
            int(info.iterations),
        )

    def finish(self) -> RunLog:
        """The rows logged so far (periods never written left out), with rpy_ref, rpy and
        att_err_B computed from the logged R_ref and true quaternions."""
        rows = self._logged
        if rows.all():
            log, R_ref, q = self.log, self._R_ref, self._q_true
        else:
            log = RunLog(**{k: v[rows] for k, v in vars(self.log).items()})
            R_ref, q = self._R_ref[rows], self._q_true[rows]
        R_true = quats_to_rots(q)
        log.att_err_B[:] = vmaps(R_ref, R_true)
        log.rpy_ref[:] = rots_to_rpy(R_ref)
        log.rpy[:] = rots_to_rpy(R_true)
        return log


def quats_to_rots(q: Array) -> Array:
    """(N, 4) quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices (vectorised)."""
    w, x, y, z = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def vmaps(R_ref: Array, R: Array) -> Array:
    """Row-wise :func:`thex_sitl.model.so3.vmap` for (N, 3, 3) stacks."""
    E = np.einsum("nji,njk->nik", R, R_ref)  # Rᵀ R_ref
    S = E - np.transpose(E, (0, 2, 1))
    return 0.5 * np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)


def rots_to_rpy(R: Array) -> Array:
    """Row-wise :func:`thex_sitl.model.so3.rot_to_rpy` for (N, 3, 3) stacks."""
    return np.stack(
        [
            np.arctan2(R[:, 2, 1], R[:, 2, 2]),
            np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0)),
            np.arctan2(R[:, 1, 0], R[:, 0, 0]),
        ],
        axis=1,
    )
