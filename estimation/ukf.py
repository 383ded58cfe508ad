"""The unscented Kalman filter: filterpy's UKF with a batched process model and robust numerics.

State x [3] = (u, v, r); covariance P [3, 3]. The process model maps all 2n+1 sigma points at once,
``fx(sigmas [S, 3], dt, **args) -> [S, 3]`` (one batched model call per step, not one per sigma
point). A measurement z [3] may hold NaN where a sensor gave nothing: the update uses the present
subset (its rows of R and of the identity measurement map), or is skipped when nothing is there.

``central_mean``: the predicted mean is the central sigma point's image and P the weighted spread of
the images about it (instead of the weighted mean of the images): for a learned model, whose
extrapolation a wide P would average in, the prediction stays where the model knows.

After every predict and update P is symmetrised; a square root that fails is repaired (jitter, then
eigenvalue clipping), and every repair is counted in ``repairs``. A non-finite result restores the
last good (x, P) and counts a repair: the filter never raises on bad numbers and never returns NaN.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman.unscented_transform import unscented_transform

EIG_FLOOR = 1e-12


class RobustSqrt:
    """Upper-triangular square root (what filterpy's sigma points expect) that never fails: the
    Cholesky factor of the symmetrised matrix; on failure, of M + jitter I with jitter growing
    tenfold from 1e-12 x trace; last, of M with its eigenvalues clipped at a floor."""

    def __init__(self) -> None:
        self.repairs = 0

    def __call__(self, M: np.ndarray) -> np.ndarray:
        M = 0.5 * (M + M.T)
        try:
            return scipy.linalg.cholesky(M, lower=False, check_finite=True)
        except (np.linalg.LinAlgError, ValueError):
            pass
        self.repairs += 1
        if np.all(np.isfinite(M)):
            scale = max(float(np.trace(np.abs(M))) / len(M), EIG_FLOOR)
            for p in range(-12, -2):
                try:
                    return scipy.linalg.cholesky(M + (10.0**p) * scale * np.eye(len(M)), lower=False)
                except np.linalg.LinAlgError:
                    continue
        return scipy.linalg.cholesky(clip_eigenvalues(M), lower=False)


def clip_eigenvalues(M: np.ndarray, floor: float = EIG_FLOOR) -> np.ndarray:
    """The nearest symmetric matrix to M [n, n] with eigenvalues >= floor (non-finite entries -> 0)."""
    M = np.nan_to_num(0.5 * (M + M.T), nan=0.0, posinf=0.0, neginf=0.0)
    w, V = np.linalg.eigh(M)
    return (V * np.maximum(w, floor)) @ V.T


class BatchedUKF(UnscentedKalmanFilter):
    """filterpy's UKF whose process step maps every sigma point in one call."""

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        fx = self.fx if fx is None else fx
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = np.asarray(fx(sigmas, dt, **fx_args), dtype=float)


class UKF:
    """(x, P) filter of the velocities with process ``fx`` and diagonal measurement noise.

    fx(sigmas [S, 3], dt, u=command [3]) -> (next sigmas [S, 3], Q [3, 3] or None): the process
    model returns its own process noise for this step (None: the fixed ``Q``).
    R [3, 3]: the measurement covariance of (u, v, r). alpha, beta, kappa: Merwe's scaled sigma points.
    P0 [3, 3]: the covariance before the first reset (None: 0.01 I, Dagon's; the estimators pass their
    vehicle's, ``EstimatorContext.P0``, scaled by its speed envelope).
    """

    def __init__(
        self,
        fx: Callable,
        dt: float,
        R: np.ndarray,
        Q: np.ndarray | None = None,
        x0=(0.0, 0.0, 0.0),
        P0: np.ndarray | None = None,
        alpha: float = 0.5,
        beta: float = 2.0,
        kappa: float = 0.0,
        cross_update: bool = True,
        central_mean: bool = False,
    ) -> None:
        self.sqrt = RobustSqrt()
        points = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa, sqrt_method=self.sqrt)
        self._fx = fx
        self._step_Q: np.ndarray | None = None
        self.kf = BatchedUKF(
            dim_x=3, dim_z=3, dt=dt, hx=lambda s: s, fx=self._process, points=points, sqrt_fn=self.sqrt
        )
        self.dt = float(dt)
        self.R = np.asarray(R, dtype=float)
        self.Q = np.zeros((3, 3)) if Q is None else np.asarray(Q, dtype=float)
        self.kf.x = np.asarray(x0, dtype=float).copy()
        self.kf.P = np.eye(3) * 0.01 if P0 is None else np.asarray(P0, dtype=float).copy()
        self.kf.Q = self.Q.copy()
        self._bad = 0
        self.nis: float = float("nan")  # of the last update (NaN when it had no measurement)
        self.nz = 0  # measurements in the last update
        self.cross_update = bool(cross_update)
        self.central_mean = bool(central_mean)

    @property
    def x(self) -> np.ndarray:
        return self.kf.x

    @property
    def P(self) -> np.ndarray:
        return self.kf.P

    @property
    def repairs(self) -> int:
        return self.sqrt.repairs + self._bad

    def _process(self, sigmas: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        nxt, Q = self._fx(sigmas, dt, u=u)
        self._step_Q = Q
        return nxt

    def _guard(self, x_old: np.ndarray, P_old: np.ndarray) -> None:
        kf = self.kf
        kf.P = 0.5 * (kf.P + kf.P.T)
        if not (np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))):
            self._bad += 1
            kf.x, kf.P = x_old, P_old
        elif np.min(np.linalg.eigvalsh(kf.P)) <= 0:
            self._bad += 1
            kf.P = clip_eigenvalues(kf.P)

    def predict(self, u: np.ndarray) -> None:
        """Propagate (x, P) over dt under the command u [N]."""
        kf = self.kf
        x_old, P_old = kf.x.copy(), kf.P.copy()
        try:
            kf.compute_process_sigmas(self.dt, u=np.asarray(u, dtype=float))
            Q = self.Q if self._step_Q is None else self._step_Q
            if self.central_mean:  # the mean from the central point, the spread about it
                d = kf.sigmas_f - kf.sigmas_f[0]
                kf.x, kf.P = kf.sigmas_f[0].copy(), (kf.Wc[:, None] * d).T @ d + Q
            else:
                kf.x, kf.P = unscented_transform(kf.sigmas_f, kf.Wm, kf.Wc, Q)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            kf.x, kf.P = x_old, P_old
            self._bad += 1
        self._guard(x_old, P_old)
        kf.x_prior, kf.P_prior = kf.x.copy(), kf.P.copy()

    def update(self, z: np.ndarray, R: np.ndarray | None = None) -> None:
        """Correct with z [3] (NaN entries are missing); R [3, 3] overrides the filter's."""
        z = np.asarray(z, dtype=float)
        have = np.isfinite(z)
        self.nz = int(have.sum())
        if not have.any():
            self.nis = float("nan")
            return
        kf = self.kf
        R = self.R if R is None else np.asarray(R, dtype=float)
        idx = np.flatnonzero(have)
        x_old, P_old = kf.x.copy(), kf.P.copy()
        try:
            sig = kf.points_fn.sigma_points(kf.x, kf.P)
            sig_h = sig[:, idx]
            zp, S = unscented_transform(sig_h, kf.Wm, kf.Wc, R[np.ix_(idx, idx)])
            dx = sig - kf.x
            Pxz = (kf.Wc[:, None] * dx).T @ (sig_h - zp)
            y = z[idx] - zp
            Sc = scipy.linalg.cho_factor(0.5 * (S + S.T))
            K = scipy.linalg.cho_solve(Sc, Pxz.T).T
            self.nis = float(y @ scipy.linalg.cho_solve(Sc, y))
            if self.cross_update or have.all():
                kf.x = kf.x + K @ y
                kf.P = kf.P - K @ S @ K.T
            else:  # correct only the measured components (a suboptimal gain: Joseph form)
                K[~have] = 0.0
                H = np.eye(3)[idx]
                IKH = np.eye(3) - K @ H
                kf.x = kf.x + K @ y
                kf.P = IKH @ kf.P @ IKH.T + K @ R[np.ix_(idx, idx)] @ K.T
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            kf.x, kf.P = x_old, P_old
            self.nis = float("nan")
            self._bad += 1
        self._guard(x_old, P_old)
        kf.x_post, kf.P_post = kf.x.copy(), kf.P.copy()

    def step(self, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict under u [N], update with z [3] (NaN: missing) -> (x [3], P [3, 3]) (copies)."""
        self.predict(u)
        self.update(z)
        return self.x.copy(), self.P.copy()
