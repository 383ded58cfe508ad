"""Calibrating the plant on a log: constrained least squares on the accelerations, then held-out checks.

The fit minimises sum_k ||(nu_dot_model(nu_k, n_k) - nu_dot_k) / std(nu_dot)||^2 over the training
rows with scipy's bounded trust-region least squares, in a parametrisation that keeps every iterate
physical: M = L L^T with L lower-triangular and L_00 = sqrt(m11) fixed (M SPD; the overall force scale
is not identifiable from velocities and thruster speeds alone, so the surge mass fixes it), damping
coefficients and thrust coefficients bounded below by 0 (D >= 0, g monotone). The start comes from
the equation-error problem M nu_dot + ... = tau, which is linear in the parameters.

Parameter vector theta [23 + 6N] for N thrusters (41 for Dagon's three), its slices from
:func:`layout`: log L11, log L22, L10, L20, L21 | d_lin [3] | d_quad [3] | alpha [N] | arm [N] |
k [N, 4] (fwd lin, fwd quad, rev lin, rev quad) | tau_bias [3] | lift [3, 3]. N is the data's
X.shape[1] - 3, or the parameter vector's (len - 23) / 6.

A log of thruster commands (rather than actual speeds): :func:`lagged_speeds` runs them through the
plant's own thruster dynamics (lag, rate limit) at each RK4 sub-step, :func:`fit_lag` searches a
shared lag and rate limit, and :func:`fit` with a :class:`Window` matches each row's central-difference
acceleration with the model's mean over the same two periods; :func:`accel_per_command` is the
identifiable figure the tests check (M^-1 B times each map's mean slope).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from ..metrics import r2_per_output
from .equations import Plant
from .params import MAX_THRUSTERS, ParamError, PlantParams, ThrusterParams

SURGE_MASS = 82.5  # kg: Dagon's 75 kg rigid body plus 10% surge added mass (fixes the force scale)


def layout(n: int) -> dict[str, slice]:
    """The slices of theta for N thrusters."""
    a = 11 + n
    return {
        "chol": slice(0, 5),
        "d_lin": slice(5, 8),
        "d_quad": slice(8, 11),
        "alpha": slice(11, a),
        "arm": slice(a, a + n),
        "k": slice(a + n, a + 5 * n),
        "bias": slice(a + 5 * n, a + 5 * n + 3),
        "lift": slice(a + 5 * n + 3, a + 5 * n + 12),
    }


def n_theta(n: int) -> int:
    return 23 + 6 * n


def n_of_theta(theta: np.ndarray) -> int:
    size = len(theta)
    if size < 29 or (size - 23) % 6:
        raise ValueError(f"a parameter vector has 23 + 6N entries, got {size}")
    return (size - 23) // 6


N_THETA = n_theta(3)  # Dagon's


def lower_bounds(n: int = 3) -> np.ndarray:
    s = layout(n)
    lo = np.full(n_theta(n), -np.inf)
    lo[s["d_lin"]] = 0.0
    lo[s["d_quad"]] = 0.0
    lo[s["k"]] = 0.0
    return lo


def params_from_theta(
    theta: np.ndarray,
    template: ThrusterParams | PlantParams | None = None,
    m11: float = SURGE_MASS,
    n_limits: np.ndarray | None = None,
    dt: float = 0.252,
    lift: bool = True,
    bias: bool = True,
) -> PlantParams:
    """The plant of parameter vector theta. ``template``: a thruster whose lag ``tau`` every thruster
    takes, or a vehicle whose thrusters give each its ``tau`` and ``rate_limit`` (neither is
    identifiable from a log of actual speeds); ``n_limits`` [N, 2] the speed limits."""
    th = np.asarray(theta, dtype=float)
    n = n_of_theta(th)
    s = layout(n)
    c = th[s["chol"]]
    L = np.zeros((3, 3))
    L[0, 0] = np.sqrt(m11)
    L[1, 1], L[2, 2] = np.exp(c[0]), np.exp(c[1])
    L[1, 0], L[2, 0], L[2, 1] = c[2], c[3], c[4]
    M = L @ L.T
    k = th[s["k"]].reshape(n, 4)
    lim = np.array([[-12.2, 13.2]] * n) if n_limits is None else n_limits
    if isinstance(template, PlantParams):
        lag = [(t.tau, t.rate_limit) for t in template.thrusters]
        names = [t.name for t in template.thrusters]
    else:
        lag = [(0.1 if template is None else template.tau, None)] * n
        names = [""] * n
    alpha, arm = th[s["alpha"]], th[s["arm"]]
    thrusters = tuple(
        ThrusterParams(
            alpha=float(alpha[j]),
            arm=float(arm[j]),
            name=names[j],
            position=(
                kept_position(template.thrusters[j].position, float(alpha[j]), float(arm[j]))
                if isinstance(template, PlantParams)
                else None
            ),
            k_fwd_lin=float(k[j, 0]),
            k_fwd_quad=float(k[j, 1]),
            k_rev_lin=float(k[j, 2]),
            k_rev_quad=float(k[j, 3]),
            n_min=float(lim[j, 0]),
            n_max=float(lim[j, 1]),
            tau=lag[j][0],
            rate_limit=lag[j][1],
        )
        for j in range(n)
    )
    return PlantParams(
        M=M,
        d_lin=th[s["d_lin"]],
        d_quad=th[s["d_quad"]],
        lift=canonical_lift(th[s["lift"]].reshape(3, 3)) if lift else np.zeros((3, 3)),
        thrusters=thrusters,
        tau_bias=th[s["bias"]] if bias else np.zeros(3),
        dt=dt,
        substeps=template.substeps if isinstance(template, PlantParams) else 4,
    )


POSITION_TOL = 0.02  # m: a file's position is kept where the fitted line of action passes this close (or 10%)


def kept_position(position, alpha: float, arm: float) -> tuple[float, float] | None:
    """A vehicle file's thruster ``position`` [x, y] after a fit of its direction alpha and arm: the
    point of the fitted line of action nearest to it (forces cannot place a thruster along its own
    line), where that line passes within POSITION_TOL or 10% of |position| of it; else None (the
    fitted arm is then written instead: see :func:`position_offset`)."""
    if position is None:
        return None
    d = position_offset(position, alpha, arm)
    if abs(d) > max(POSITION_TOL, 0.1 * float(np.hypot(*position))):
        return None
    nx, ny = np.sin(alpha), -np.cos(alpha)  # the line's normal: arm = x sin(alpha) - y cos(alpha)
    return (float(position[0] - d * nx), float(position[1] - d * ny))


def position_offset(position, alpha: float, arm: float) -> float:
    """How far [m] the line of action of direction alpha and moment arm ``arm`` passes from ``position``."""
    return float(position[0] * np.sin(alpha) - position[1] * np.cos(alpha) - arm)


LIFT_NULL = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]) / np.sqrt(3.0)


def canonical_lift(lift: np.ndarray) -> np.ndarray:
    """The lift matrix with its null direction removed: lift = c * LIFT_NULL makes (s1, s2, s3) =
    c (r, -v, u), whose skew matrix has nu in its kernel, so L(nu) nu = 0 for every nu. Removing that
    component changes no force and makes the calibrated numbers unique."""
    lift = np.asarray(lift, dtype=float)
    return lift - np.sum(lift * LIFT_NULL) * LIFT_NULL


def theta_from_params(p: PlantParams) -> np.ndarray:
    n = p.n_thrusters
    s = layout(n)
    L = np.linalg.cholesky(p.M)
    th = np.zeros(n_theta(n))
    th[s["chol"]] = [np.log(L[1, 1]), np.log(L[2, 2]), L[1, 0], L[2, 0], L[2, 1]]
    th[s["d_lin"]], th[s["d_quad"]] = p.d_lin, p.d_quad
    th[s["alpha"]] = [t.alpha for t in p.thrusters]
    th[s["arm"]] = [t.arm for t in p.thrusters]
    th[s["k"]] = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in p.thrusters]).ravel()
    th[s["bias"]] = p.tau_bias
    th[s["lift"]] = p.lift.ravel()
    return th


def accel_theta(theta: np.ndarray, X: np.ndarray, m11: float = SURGE_MASS) -> np.ndarray:
    """nu_dot [T, 3] of the plant with parameter vector theta at rows X [T, 3 + N] = (nu, n)."""
    p = params_from_theta(_clip_to_bounds(theta), m11=m11)
    return Plant(p).accel(X[:, :3], X[:, 3:])


SIMPSON = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)  # the weights of nu[k-1], nu[k], nu[k+1] over a row's window


@dataclass
class Window:
    """What the central-difference acceleration of each row, (nu[k+1] - nu[k-1]) / 2 dt, averages over:
    the neighbouring velocities nu_prev, nu_next [R, 3] (the row's own at a record's ends; the forces of
    the velocities enter by Simpson's rule) and the thrust features feats [R, N, 4] (n, n|n| forward, n,
    n|n| reverse: the terms of the thrust map, linear in its coefficients) averaged over the 2 m
    sub-step speeds of periods k - 1 and k, exactly as the plant held them. The model's acceleration
    over the window is then M^-1 (B mean g(n) + mean f(nu)) (:func:`accel_window`): a log of commands
    moves the speeds inside a period, and comparing the central difference with the acceleration at
    the row's instant gave a 5-7% error in the fitted thrust per command on the test's BlueROV2 log."""

    nu_prev: np.ndarray
    nu_next: np.ndarray
    feats: np.ndarray

    def take(self, rows: np.ndarray) -> Window:
        return Window(self.nu_prev[rows], self.nu_next[rows], self.feats[rows])


def thrust_features(n: np.ndarray) -> np.ndarray:
    """[..., N, 4] the terms of the thrust map at speeds n [..., N]: g = features @ (k_fwd_lin,
    k_fwd_quad, k_rev_lin, k_rev_quad)."""
    pos = n >= 0
    q = n * np.abs(n)
    return np.stack([np.where(pos, n, 0.0), np.where(pos, q, 0.0), np.where(pos, 0.0, n), np.where(pos, 0.0, q)], -1)


def make_window(nu: np.ndarray, sub: np.ndarray, starts: np.ndarray | None = None) -> Window:
    """The :class:`Window` of every row of a log: velocities nu [T, 3], sub-step speeds sub [T, m, N]
    (:func:`lagged_speeds`); ``starts`` the rows where the record restarts (its segments)."""
    T = len(nu)
    first = np.zeros(T, dtype=bool)
    first[0] = True
    if starts is not None:
        first[np.asarray(starts, dtype=int)] = True
    last = np.roll(first, -1)
    last[-1] = True
    per = thrust_features(sub).mean(axis=1)  # [T, N, 4] the mean over each period
    feats = per.copy()
    feats[1:] = 0.5 * (per[1:] + per[:-1])
    feats[first] = per[first]
    prev = np.concatenate([nu[:1], nu[:-1]])
    nxt = np.concatenate([nu[1:], nu[-1:]])
    prev[first] = nu[first]
    nxt[last] = nu[last]
    return Window(prev, nxt, feats)


def accel_window(params: PlantParams, nu: np.ndarray, window: Window) -> np.ndarray:
    """[R, 3] the model's mean acceleration over each row's window (:class:`Window`), rows nu [R, 3]."""
    plant = Plant(params)
    f = sum(w * plant.forces(x) for w, x in zip(SIMPSON, (window.nu_prev, nu, window.nu_next)))
    k = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in params.thrusters])
    g = np.einsum("rjc,jc->rj", window.feats, k)
    return (g @ params.B.T + f + params.tau_bias) @ np.linalg.inv(params.M).T


def _clip_to_bounds(theta):
    return np.maximum(theta, lower_bounds(n_of_theta(theta)))


# -- the linear start -------------------------------------------------------------------------------
def equation_error_start(
    X: np.ndarray, Y: np.ndarray, m11: float = SURGE_MASS, window: Window | None = None
) -> np.ndarray:
    """theta from the linear problem M nu_dot + C(M) nu + D nu - L nu - B g(n) - bias = 0, projected
    onto the physical set (M SPD, D >= 0, per-thruster direction and monotone map); X [T, 3 + N].
    ``window``: each term is its mean over the rows' central-difference windows (:class:`Window`)."""
    return _equation_error(X, Y, m11, window)[0]


def equation_error_residual(
    X: np.ndarray, Y: np.ndarray, m11: float = SURGE_MASS, window: Window | None = None
) -> float:
    """The RMS residual of the (unconstrained) linear equation-error fit, per row and axis, in units of
    m11 times each axis's acceleration std: the score the lag search compares (the rows' accelerations
    and states are the same for every candidate lag, only the speeds change)."""
    return _equation_error(X, Y, m11, window)[1]


def _equation_error(X: np.ndarray, Y: np.ndarray, m11: float, window: Window | None = None) -> tuple[np.ndarray, float]:
    A, b = _ee_system(X, Y, m11) if window is None else _ee_window(X, Y, m11, window)
    return _ee_solve(A, b, X.shape[1] - 3, Y, m11)


def _ee_window(X: np.ndarray, Y: np.ndarray, m11: float, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """The equation-error system with each term its mean over the rows' windows: Simpson on the
    velocities, exact on the thrust features."""
    A: np.ndarray = np.zeros(0)
    b: np.ndarray = np.zeros(0)
    for i, (w, nu) in enumerate(zip(SIMPSON, (window.nu_prev, X[:, :3], window.nu_next))):
        Ai, bi = _ee_system(np.concatenate([nu, X[:, 3:]], 1), Y, m11, window.feats)
        A, b = (w * Ai, w * bi) if i == 0 else (A + w * Ai, b + w * bi)
    return A, b


def _ee_thrust_columns(A: np.ndarray, feats: np.ndarray) -> np.ndarray:
    """A copy of the system A [R, 3, P] with its thrust columns (the last 12 N) from feats [R, N, 4]."""
    A = A.copy()
    F = feats.reshape(len(feats), -1)  # [R, 4N], thruster-major as the columns
    base = A.shape[-1] - 3 * F.shape[1]
    for i in range(3):
        A[:, i, base + i :: 3] = -F
    return A


def _ee_system(X: np.ndarray, Y: np.ndarray, m11: float, feats_bar: np.ndarray | None = None):
    nu, n = X[:, :3], X[:, 3:]
    nth = n.shape[1]
    u, v, r = nu.T
    N = len(X)
    a = np.abs(nu)
    pos, neg = n >= 0, n < 0
    # unknown vector: M entries (m12, m13, m22, m23, m33) | d_lin | d_quad | lift [9] | bias [3] | w [N thr, 4, 3]
    cols = []
    ud, vd, rd = Y.T
    z = np.zeros(N)
    # M nu_dot + C(M) nu, with a1 = m11 u + m12 v + m13 r, a2 = m12 u + m22 v + m23 r;
    # C nu = (-a2 r, a1 r, a2 u - a1 v)
    cols.append(np.stack([vd - u * r, ud + v * r, -v * v + u * u], 1))  # m12
    cols.append(np.stack([rd, z + r * r, ud - r * v], 1))  # m13
    cols.append(np.stack([z - v * r, vd, v * u], 1))  # m22
    cols.append(np.stack([z - r * r, rd, vd + r * u], 1))  # m23
    cols.append(np.stack([z, z, rd], 1))  # m33
    for i in range(3):
        e = np.zeros((N, 3))
        e[:, i] = nu[:, i]
        cols.append(e)  # d_lin
    for i in range(3):
        e = np.zeros((N, 3))
        e[:, i] = a[:, i] * nu[:, i]
        cols.append(e)  # d_quad
    for row in range(3):  # -L nu: s_row = lift[row] . nu
        for c in range(3):
            s = nu[:, c]
            if row == 0:
                e = np.stack([s * v, -s * u, z], 1)
            elif row == 1:
                e = np.stack([s * r, z, -s * u], 1)
            else:
                e = np.stack([z, s * r, -s * v], 1)
            cols.append(-e)
    for i in range(3):
        e = np.zeros((N, 3))
        e[:, i] = -1.0
        cols.append(e)  # bias
    feats = []
    for j in range(nth if feats_bar is None else 0):
        nj = n[:, j]
        feats += [
            np.where(pos[:, j], nj, 0),
            np.where(pos[:, j], nj * np.abs(nj), 0),
            np.where(neg[:, j], nj, 0),
            np.where(neg[:, j], nj * np.abs(nj), 0),
        ]
    if feats_bar is not None:
        feats = [feats_bar[:, j, c] for j in range(nth) for c in range(4)]
    for f in feats:
        for i in range(3):
            e = np.zeros((N, 3))
            e[:, i] = -f
            cols.append(e)
    A = np.stack(cols, -1)  # [N, 3, P]
    b = -np.stack([m11 * ud, m11 * u * r, -m11 * u * v], 1)  # the m11 terms, moved to the right
    return A, b


def _ee_solve(A: np.ndarray, b: np.ndarray, nth: int, Y: np.ndarray, m11: float) -> tuple[np.ndarray, float]:
    scale = np.maximum(Y.std(0), 1e-9) * m11
    A2 = (A / scale[None, :, None]).reshape(-1, A.shape[-1])
    b2 = (b / scale[None, :]).reshape(-1)
    sol, *_ = np.linalg.lstsq(A2, b2, rcond=None)
    rms = float(np.sqrt(np.mean((A2 @ sol - b2) ** 2)))
    m12, m13, m22, m23, m33 = sol[:5]
    M = np.array([[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]])
    w, V = np.linalg.eigh(M)
    M = (V * np.maximum(w, 0.05 * m11)) @ V.T
    M[0, 0] = m11
    if np.linalg.eigvalsh(M).min() <= 0:
        M = np.diag([m11, max(m22, 0.1 * m11), max(m33, 0.01 * m11)])
    d_lin = np.maximum(sol[5:8], 0.0)
    d_quad = np.maximum(sol[8:11], 0.0)
    lift = sol[11:20].reshape(3, 3)
    bias = sol[20:23]
    W = sol[23:].reshape(nth, 4, 3)  # thruster, coefficient, axis
    sl = layout(nth)
    theta = np.zeros(n_theta(nth))
    L = np.linalg.cholesky(M)
    theta[sl["chol"]] = [np.log(L[1, 1]), np.log(L[2, 2]), L[1, 0], L[2, 0], L[2, 1]]
    theta[sl["d_lin"]], theta[sl["d_quad"]] = d_lin, d_quad
    alphas, arms, ks_all = theta[sl["alpha"]], theta[sl["arm"]], theta[sl["k"]].reshape(nth, 4)
    for j in range(nth):
        typical = np.array([8.0, 64.0, 8.0, 64.0])
        planar = (W[j, :, :2] * typical[:, None]).sum(0)
        alpha = float(np.arctan2(planar[1], planar[0]))
        d = np.array([np.cos(alpha), np.sin(alpha)])
        ks = np.maximum(W[j, :, :2] @ d, 0.0)
        norm = np.linalg.norm(planar) / typical.sum()
        arm = float((W[j, :, 2] * typical).sum() / max(np.linalg.norm(planar), 1e-12))
        alphas[j], arms[j] = alpha, arm
        ks_all[j] = ks if ks.sum() > 0 else norm
    theta[sl["alpha"]], theta[sl["arm"]], theta[sl["k"]] = alphas, arms, ks_all.ravel()
    theta[sl["bias"]] = bias
    theta[sl["lift"]] = lift.ravel()
    return theta, rms


# -- the nonlinear fit ------------------------------------------------------------------------------
@dataclass
class Fit:
    params: PlantParams
    theta: np.ndarray
    cost: float
    nfev: int


def fit(
    X: np.ndarray,
    Y: np.ndarray,
    m11: float = SURGE_MASS,
    dt: float = 0.252,
    n_limits: np.ndarray | None = None,
    max_nfev: int = 200,
    lift: bool = True,
    bias: bool = False,
    theta0: np.ndarray | None = None,
    template: PlantParams | None = None,
    window: Window | None = None,
) -> Fit:
    """Least-squares calibration on rows X [T, 3 + N], Y [T, 3]; ``lift``/``bias`` False pin those to 0.
    ``template``: the vehicle whose thrusters' lag and rate limit the result keeps (see
    :func:`params_from_theta`); ``theta0``: the start (default: the equation-error solution);
    ``window``: the rows' :class:`Window` (a log of commands): the model's mean acceleration over each
    row's central-difference window is fitted instead of its acceleration at the row."""
    n = X.shape[1] - 3
    s = layout(n)
    scale = np.maximum(Y.std(0), 1e-12)
    free = np.ones(n_theta(n), dtype=bool)
    if not lift:
        free[s["lift"]] = False
    if not bias:
        free[s["bias"]] = False
    th0 = equation_error_start(X, Y, m11, window) if theta0 is None else np.asarray(theta0, dtype=float).copy()
    if len(th0) != n_theta(n):
        raise ValueError(f"theta0: {len(th0)} entries, the data's {n} thrusters need {n_theta(n)}")
    th0[~free] = 0.0
    lo = lower_bounds(n)
    th0 = np.maximum(th0, lo + 1e-9 * np.isfinite(lo))

    def full(x):
        t = th0.copy()
        t[free] = x
        return t

    def residual(x):
        if window is None:
            return ((accel_theta(full(x), X, m11) - Y) / scale).ravel()
        try:
            p = params_from_theta(_clip_to_bounds(full(x)), m11=m11)
        except ParamError:  # a trial step far outside (M numerically indefinite): refused by its cost
            return np.full(Y.size, 1e3)
        return ((accel_window(p, X[:, :3], window) - Y) / scale).ravel()

    sol = least_squares(
        residual,
        th0[free],
        bounds=(lo[free], np.full(free.sum(), np.inf)),
        method="trf",
        x_scale="jac",
        max_nfev=max_nfev,
    )
    theta = full(sol.x)
    return Fit(
        params=params_from_theta(theta, template, m11=m11, n_limits=n_limits, dt=dt, lift=lift, bias=bias),
        theta=theta,
        cost=float(sol.cost),
        nfev=int(sol.nfev),
    )


# -- checks on held-out data --------------------------------------------------------------------------
def onestep_r2(params: PlantParams, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """R^2 [3] of the model's accelerations at the recorded (nu, n) rows."""
    return r2_per_output(Plant(params).accel(X[:, :3], X[:, 3:]), Y)


def free_run(params: PlantParams, nu0: np.ndarray, n_seq: np.ndarray, substeps: bool = False) -> np.ndarray:
    """Velocities [T, 3] simulated from nu0 [3] under the recorded speeds n_seq [T, N] (row k's speed
    held over the step from k to k + 1; no thruster lag: the log records actual speeds). A batch of
    runs: nu0 [S, 3], n_seq [T, S, N] -> [T, S, 3]. A run that diverges is NaN from there on.
    ``substeps``: n_seq [T, m, N] (batch [T, S, m, N]) holds the speed of each of the params' m RK4
    sub-steps of each period, as :func:`lagged_speeds` gives them from a log of commands (the
    plant's own step: the thrusters' update, then an RK4 sub-step with that speed held)."""
    plant = Plant(params.with_(thrusters=tuple(replace(t, tau=0.0, rate_limit=None) for t in params.thrusters)))
    single = np.ndim(nu0) == 1
    nu = np.atleast_2d(np.asarray(nu0, dtype=float)).copy()
    seq = np.asarray(n_seq, dtype=float)
    if not substeps:  # one speed held over the whole period: the same for every sub-step
        seq = np.repeat(seq[:, None], plant.substeps, axis=1)
    elif not single:  # [T, S, m, N] -> [T, m, S, N]
        seq = np.swapaxes(seq, 1, 2)
    seq = seq[:, :, None] if single else seq
    if seq.shape[1] != plant.substeps:
        raise ValueError(f"n_seq: {seq.shape[1]} sub-steps per period, the plant has {plant.substeps}")
    out = np.full((len(seq),) + nu.shape, np.nan)
    out[0] = nu
    alive = np.ones(len(nu), dtype=bool)
    h = plant.dt / plant.substeps
    for k in range(len(seq) - 1):
        for j in range(plant.substeps):
            nu, _ = plant.rk4(nu, seq[k, j], h)
        bad = ~np.all(np.isfinite(nu), axis=1) | (np.abs(nu).max(axis=1) > 1e3)
        alive &= ~bad
        nu[~alive] = 0.0
        out[k + 1][alive] = nu[alive]
        if not alive.any():
            break
    return out[:, 0] if single else out


# -- a log of commands: the thrusters' lag and rate limit ---------------------------------------------
def lagged_speeds(
    vehicle: PlantParams,
    cmds: np.ndarray,
    dt: float,
    lags: list[tuple[float, float | None]] | None = None,
    starts: np.ndarray | None = None,
) -> np.ndarray:
    """The actual thruster speeds during each of the vehicle's m RK4 sub-steps of each period [T, m, N]
    under the recorded commands cmds [T, N] (row k's command held over the step from k to k + 1), by
    the plant's own thruster dynamics (:meth:`Plant.thruster_update`: a first-order lag ``tau`` toward
    the saturated command, then the rate limit, then saturation) at the log's period ``dt``.

    ``lags``: candidate (tau, rate_limit) pairs, each shared by every thruster -> [C, T, m, N], all
    candidates in one pass (as one plant of C N thrusters); None: the vehicle's own per-thruster tau
    and rate_limit -> [T, m, N]. ``starts``: the rows where the record (re)starts (row 0 and each log
    segment's first row), where the speed is taken at its command (the vehicle's thrusters settled)."""
    cmds = np.asarray(cmds, dtype=float)
    T, N = cmds.shape
    m = int(vehicle.substeps)
    h = dt / m
    begin = np.zeros(T, dtype=bool)
    begin[0] = True
    if starts is not None:
        begin[np.asarray(starts, dtype=int)] = True
    cands = [None] if lags is None else list(lags)
    per = max(1, MAX_THRUSTERS // N)
    out = np.empty((len(cands), T, m, N))
    for c0 in range(0, len(cands), per):
        chunk = cands[c0 : c0 + per]
        ths = tuple(
            t if lag is None else replace(t, tau=float(lag[0]), rate_limit=lag[1])
            for lag in chunk
            for t in vehicle.thrusters
        )
        plant = Plant(vehicle.with_(thrusters=ths, dt=dt))
        tiled = np.tile(cmds, (1, len(chunk)))
        lo, hi = plant.n_min, plant.n_max
        n = np.zeros((1, tiled.shape[1]))
        buf = np.empty((T, m, tiled.shape[1]))
        for k in range(T):
            cmd = tiled[k : k + 1]
            if begin[k]:
                n = np.clip(cmd, lo, hi)
            for j in range(m):
                n = plant.thruster_update(n, cmd, h)
                buf[k, j] = n[0]
        out[c0 : c0 + len(chunk)] = buf.reshape(T, m, len(chunk), N).transpose(2, 0, 1, 3)
    return out[0] if lags is None else out


def row_speeds(sub: np.ndarray, starts: np.ndarray | None = None) -> np.ndarray:
    """The speed [..., T, N] that row k's acceleration sees, from sub-step speeds sub [..., T, m, N]:
    the mean over the periods k - 1 and k (a log's acceleration is the central difference of its
    velocities, (nu[k+1] - nu[k-1]) / 2 dt, the mean acceleration over those two periods); at row 0
    and at ``starts`` the period k alone."""
    per = sub.mean(axis=-2)
    out = per.copy()
    out[..., 1:, :] = 0.5 * (per[..., 1:, :] + per[..., :-1, :])
    first = np.zeros(per.shape[-2], dtype=bool)
    first[0] = True
    if starts is not None:
        first[np.asarray(starts, dtype=int)] = True
    out[..., first, :] = per[..., first, :]
    return out


@dataclass
class LagFit:
    """The lag search: tau [s] and rate_limit [command units/s] (None: none), each shared by every
    thruster; ``score`` the equation-error RMS (:func:`equation_error_residual`) at them,
    ``score_no_rate`` the best without a rate limit, ``score_lag_free`` at tau = 0 and no rate limit
    (the commands taken as speeds), ``rate_gain`` the share the rate limit took off the score."""

    tau: float
    rate_limit: float | None
    score: float
    score_no_rate: float
    score_lag_free: float
    rate_gain: float
    evaluated: int


RATE_MIN_GAIN = 0.02  # a rate limit is fitted only where it lowers the equation-error RMS by 2% or more


def fit_lag(
    vehicle: PlantParams,
    cmds: np.ndarray,
    nu_all: np.ndarray,
    Y: np.ndarray,
    rows: np.ndarray,
    dt: float,
    m11: float = SURGE_MASS,
    starts: np.ndarray | None = None,
    tau_max: float = 2.0,
) -> LagFit:
    """One tau and one rate limit shared by the thrusters, fitted on a log of commands cmds [T, N]:
    for each candidate the speeds that its lag gives (:func:`lagged_speeds`) enter the linear
    equation-error fit over the rows' windows (:class:`Window`) at the fitting rows ``rows`` (the log's
    velocities nu_all [T, 3], the rows' accelerations Y [len(rows), 3]), and the candidate of the
    smallest residual wins. A grid (tau: 0 and 9 values from 0.02 s to ``tau_max``, geometric; rate:
    none and 7 values from 0.25 to 16 times the thrusters' mean range per second, geometric), then,
    with and without a rate limit, three rounds of a 3 x 3 grid around the best, each twice as fine. The rate
    limit is kept only where it lowers the residual by RATE_MIN_GAIN or more against the best tau
    without one (the data shows it: commands that jump faster than the thrusters follow)."""
    span = float(np.mean(vehicle.n_max - vehicle.n_min))
    N = cmds.shape[1]
    # the velocity terms are the same for every candidate: built once, the thrust columns per candidate
    w0 = make_window(nu_all, np.zeros((len(nu_all), int(vehicle.substeps), N)), starts).take(rows)
    A0, b0 = _ee_window(np.concatenate([nu_all[rows], np.zeros((len(rows), N))], 1), Y, m11, w0)
    scores: dict[tuple[float, float | None], float] = {}

    def score(cands: list[tuple[float, float | None]]) -> None:
        new = [c for c in dict.fromkeys(cands) if c not in scores]
        if not new:
            return
        subs = lagged_speeds(vehicle, cmds, dt, new, starts)
        for c, sub in zip(new, subs):
            feats = make_window(nu_all, sub, starts).feats[rows]
            scores[c] = _ee_solve(_ee_thrust_columns(A0, feats), b0, N, Y, m11)[1]

    coarse = np.geomspace(0.02, tau_max, 9)
    taus = [0.0, *coarse.tolist()]
    rates: list[float | None] = [None, *(span * np.geomspace(0.25, 16.0, 7)).tolist()]
    score([(t, r) for t in taus for r in rates])

    def refine(best: tuple[float, float | None], with_rate: bool) -> tuple[float, float | None]:
        step = coarse[1] / coarse[0]
        for _ in range(3):
            step = np.sqrt(step)
            t0, r0 = best
            ts = [t0 * step**i for i in (-1, 0, 1)] if t0 > 0 else [0.0, 0.005]
            rs = [r0 * step**i for i in (-1, 0, 1)] if (with_rate and r0 is not None) else [r0]
            score([(t, r) for t in ts for r in rs if t <= tau_max])
            best = min((c for c in scores if (c[1] is None) != with_rate), key=scores.__getitem__)
        return best

    best_free = refine(min((c for c in scores if c[1] is None), key=scores.__getitem__), False)
    rated = [c for c in scores if c[1] is not None]
    best_rate = refine(min(rated, key=scores.__getitem__), True)
    gain = 1.0 - scores[best_rate] / scores[best_free]
    chosen = best_rate if gain >= RATE_MIN_GAIN else best_free
    return LagFit(
        tau=float(chosen[0]),
        rate_limit=None if chosen[1] is None else float(chosen[1]),
        score=scores[chosen],
        score_no_rate=scores[best_free],
        score_lag_free=scores[(0.0, None)],
        rate_gain=float(gain),
        evaluated=len(scores),
    )


def with_lag(vehicle: PlantParams, tau: float, rate_limit: float | None) -> PlantParams:
    """The vehicle with one tau and rate limit on every thruster."""
    return vehicle.with_thrusters(tau=float(tau), rate_limit=rate_limit)


def accel_per_command(params: PlantParams) -> np.ndarray:
    """[3, N] the acceleration per unit command of each thruster (column j): M^-1 b_j s_j, with b_j
    the thruster's column of B and s_j its thrust map's mean slope over its range,
    (g(n_max) - g(n_min)) / (n_max - n_min) [N per command unit]. Unlike M, B or the map alone
    (the force scale is not identifiable from velocities and speeds), this is what a log fixes."""
    plant = Plant(params)
    g = plant.gains(np.stack([params.n_max, params.n_min]))
    slope = (g[0] - g[1]) / (params.n_max - params.n_min)
    return np.linalg.solve(params.M, params.B) * slope[None, :]
