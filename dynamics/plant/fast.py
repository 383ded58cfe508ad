"""The plant's control periods for a batch of sequences in one compiled call (``_plant.c``): what the
planners that plan on a plant (the oracles, the nominal-model rows) roll out every step.

:func:`periods` computes, for K sequences of H commands under the conditions of each period, the
velocities after every period, as :meth:`Plant.period` applied H times (tests/test_plant.py checks
them equal to 1e-10). Where the C library cannot be built, :class:`dynamics.native.NativeUnavailable`
is raised and the caller keeps its numpy or torch path.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from .. import native
from .equations import Conditions, Plant

_SOURCE = Path(__file__).with_name("_plant.c")
_p, _i64, _f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


class PeriodArgs(ctypes.Structure):
    """``auv_periods`` of _plant.c (field for field)."""

    _fields_ = [
        ("K", _i64),
        ("H", _i64),
        ("N", _i64),
        ("substeps", _i64),
        ("h", _f64),
        *((name, _p) for name in ("W", "MinvT", "BT", "k", "dz", "eff", "stuck", "extra", "current")),
        *((name, _p) for name in ("lo", "hi", "alpha", "rate", "nu0", "n0", "psi0")),
        ("shared_start", _i64),
        *((name, _p) for name in ("U", "drift", "nu_out", "n_out", "psi_out")),
    ]


def library() -> ctypes.CDLL:
    lib = native.library(_SOURCE, "auv_plant_version", 2, ("-ffp-contract=off",))
    lib.auv_plant_periods.argtypes = [ctypes.POINTER(PeriodArgs)]
    return lib


def available() -> bool:
    try:
        library()
        return True
    except native.NativeUnavailable:
        return False


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def periods(
    plant: Plant, nu0, n0, psi0, U: np.ndarray, conds: list[Conditions], drift=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K sequences of H periods: U [K, H, N] commands, conds [H] each period's conditions, from the
    starts nu0 [3] or [K, 3], n0 [N] or [K, N], psi0 scalar or [K]; ``drift`` [3] added to the
    velocities after each period. Returns (velocities [K, H + 1, 3] from the start, speeds [K, N]
    and headings [K] after the last period), float64."""
    lib = library()
    U = _c(U)
    K, H, N = U.shape
    if len(conds) != H:
        raise ValueError(f"plant periods: {H} periods need {H} conditions, got {len(conds)}")
    nu0, n0, psi0 = _c(nu0), _c(n0), _c(psi0)
    shared = nu0.ndim == 1
    if shared:
        nu0, n0, psi0 = nu0.reshape(1, 3), n0.reshape(1, N), psi0.reshape(1)
    elif nu0.shape != (K, 3) or n0.shape != (K, N) or psi0.shape != (K,):
        raise ValueError("plant periods: starts [K, 3], [K, N], [K] expected")
    W, Mi, eff, stuck, extra, cur = (np.empty(s) for s in ((H, 15, 3), (H, 3, 3), (H, N), (H, N), (H, 3), (H, 2)))
    stuck_b = np.zeros((H, N), dtype=np.uint8)
    for t, cond in enumerate(conds):
        Q, D1, D2, MinvT, _ = plant.folded(cond, np.zeros(1))
        W[t] = np.concatenate([Q, D1, D2], 0)
        Mi[t] = MinvT
        eff[t] = cond.efficiency
        stuck_b[t] = np.asarray(cond.stuck, dtype=bool)
        extra[t] = plant.params.tau_bias + cond.tau_extra
        cur[t] = cond.current
    del stuck
    c = plant._np
    h = plant.dt / plant.substeps
    consts = [
        _c(x) for x in (c["B"].T, c["k"], c["dz"], plant.n_min, plant.n_max, plant._lag_alpha(h), plant.rate_limit * h)
    ]
    drift_a = None if drift is None else _c(np.asarray(drift, dtype=float).reshape(3))
    nu_out, n_out, psi_out = np.empty((K, H + 1, 3)), np.empty((K, N)), np.empty(K)
    keep = [U, nu0, n0, psi0, W, Mi, eff, stuck_b, extra, cur, *consts, drift_a, nu_out, n_out, psi_out]
    ptr = lambda a: None if a is None else a.ctypes.data  # noqa: E731
    bt, k, dz, lo, hi, alpha, rate = consts
    args = PeriodArgs(
        K, H, N, plant.substeps, h,
        *(ptr(x) for x in (W, Mi, bt, k, dz, eff, stuck_b, extra, cur, lo, hi, alpha, rate)),
        *(ptr(x) for x in (nu0, n0, psi0)), int(shared), *(ptr(x) for x in (U, drift_a, nu_out, n_out, psi_out)),
    )  # fmt: skip
    rc = lib.auv_plant_periods(ctypes.byref(args))
    del keep
    if rc != 0:
        raise RuntimeError(f"plant periods failed (code {rc})")
    return nu_out, n_out, psi_out
