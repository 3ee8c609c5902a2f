"""Fits of system identification, pure maths (numpy and scipy only).

The experiments that produce the data (``ballplate.identify``) drive a rig;
these functions turn the data into parameter estimates with 95 % intervals:

* :func:`fit_delay`: the delay between a reference signal sampled at known
  times (the encoder tilt) and observations of a linear image of it (the
  plate markers' image positions), with sub-sample resolution, and the
  spread of that delay from observation to observation (jitter);
* :func:`fit_quadratic`: position against time under constant
  acceleration, ``x = x0 + v0 t + a t^2 / 2``;
* :func:`fit_rolls`: roll tests ``a = K (u + o - mu s)`` (eq. 4's tilt gain
  ``K = g / (1 + I/(m r^2))``, a level offset ``o``, rolling resistance ``mu``
  against the direction ``s`` of motion);
* :func:`fit_least_squares`: a nonlinear output-error fit with covariance,
  for grey-box models given as a callback.

Intervals come from the fit's covariance, inflated for serially correlated
residuals (:func:`ar1_inflation`) and taken with Student's t.

Examples
--------
>>> import numpy as np
>>> t = np.linspace(0.0, 1.0, 51)
>>> a, sd = fit_quadratic(t, 0.01 + 0.02 * t + 0.5 * 0.35 * t**2)
>>> round(a, 6), sd < 1e-9   # m/s^2
(0.35, True)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats
from scipy.interpolate import CubicSpline


@dataclass(frozen=True)
class Estimate:
    """One identified value with its 95 % interval (SI units of the parameter).

    Attributes
    ----------
    value : float or tuple of float
        The estimate; per-axis parameters are ``(axis 0, axis 1)``.
    ci95 : tuple
        ``(lo, hi)``, or per axis ``((lo0, hi0), (lo1, hi1))``.
    derived : bool
        Computed from other estimates and not a parameter of the file (not adoptable).

    Examples
    --------
    >>> Estimate(0.03, (0.029, 0.031)).to_json()
    {'value': 0.03, 'ci95': [0.029, 0.031]}
    >>> Estimate((0.1, 0.2), ((0.0, 0.2), (0.1, 0.3))).to_json()["ci95"]
    [[0.0, 0.2], [0.1, 0.3]]
    """

    value: float | tuple[float, float]
    ci95: tuple
    derived: bool = False

    def to_json(self) -> dict:
        """``{"value": ..., "ci95": [...]}`` with plain floats and lists."""
        if isinstance(self.value, tuple):
            return {"value": [float(v) for v in self.value],
                    "ci95": [[float(lo), float(hi)] for lo, hi in self.ci95]}
        return {"value": float(self.value), "ci95": [float(self.ci95[0]), float(self.ci95[1])]}

    def covers(self, truth) -> bool:
        """Whether the interval holds ``truth`` (every axis for a per-axis value)."""
        if isinstance(self.value, tuple):
            return all(lo <= float(t) <= hi for (lo, hi), t in zip(self.ci95, truth, strict=True))
        return self.ci95[0] <= float(truth) <= self.ci95[1]


def t95(dof: int) -> float:
    """Two-sided 95 % Student-t factor for ``dof`` degrees of freedom (1.96 for many)."""
    return float(stats.t.ppf(0.975, max(int(dof), 1)))


def ar1_inflation(residuals: np.ndarray) -> float:
    """Variance factor ``(1 + rho) / (1 - rho)`` for residuals with lag-1 correlation ``rho``.

    Least-squares covariances assume independent residuals; a model error
    that spans several samples makes them correlated and the plain covariance
    too small.  For an AR(1) error the variance of a mean grows by this
    factor (``rho`` clipped to [0, 0.95]).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> round(ar1_inflation(rng.standard_normal(10000)), 1)   # white: no inflation
    1.0
    >>> e = np.zeros(10000)
    >>> for k in range(1, 10000): e[k] = 0.8 * e[k - 1] + rng.standard_normal()
    >>> round(ar1_inflation(e))   # (1 + 0.8) / (1 - 0.8) = 9
    9
    """
    r = np.asarray(residuals, float).ravel()
    r = r[np.isfinite(r)] - np.nanmean(r)
    if r.size < 3 or not np.any(r):
        return 1.0
    rho = float(np.dot(r[1:], r[:-1]) / np.dot(r, r))
    rho = min(max(rho, 0.0), 0.95)
    return (1.0 + rho) / (1.0 - rho)


def hac_covariance(J: np.ndarray, r: np.ndarray, lags: int = 5) -> np.ndarray:
    """Sandwich covariance of least-squares parameters, robust to residuals whose size
    varies and that are correlated over ``lags`` samples (Newey-West, Bartlett weights).

    ``J`` (n, p) is d residual / d parameter, ``r`` (n,) the residuals; the result is
    ``(J^T J)^-1 S (J^T J)^-1`` with ``S = sum_l w_l sum_k (J_k r_k)(J_{k-l} r_{k-l})^T``.
    With independent residuals of one size it is the usual ``s^2 (J^T J)^-1``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> J = np.ones((4000, 1)); r = rng.standard_normal(4000)
    >>> round(float(hac_covariance(J, r, lags=0)[0, 0]) * 4000, 1)   # s^2 / n, s = 1
    1.0
    """
    J = np.asarray(J, float).reshape(len(r), -1)
    sc = J * np.asarray(r, float)[:, None]
    S = sc.T @ sc
    for lag in range(1, int(lags) + 1):
        w = 1.0 - lag / (lags + 1.0)
        c = sc[lag:].T @ sc[:-lag]
        S += w * (c + c.T)
    inv = np.linalg.pinv(J.T @ J)
    return inv @ S @ inv


# ---- constant acceleration ------------------------------------------------------------------
def fit_quadratic(t: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """Acceleration of ``x(t) = x0 + v0 t + a t^2 / 2`` by least squares, and its std.

    Parameters
    ----------
    t : numpy.ndarray
        Times, s (at least 4).
    x : numpy.ndarray
        Positions, m.

    Returns
    -------
    (float, float)
        ``a`` (m/s^2) and its standard deviation from the residuals (m/s^2).
    """
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    if t.size < 4:
        raise ValueError("fit_quadratic needs at least 4 samples")
    tc = t - t.mean()
    A = np.column_stack([np.ones_like(tc), tc, 0.5 * tc**2])
    coef, *_ = np.linalg.lstsq(A, x, rcond=None)
    r = x - A @ coef
    dof = max(t.size - 3, 1)
    s2 = float(r @ r) / dof * ar1_inflation(r)
    cov = s2 * np.linalg.inv(A.T @ A)
    return float(coef[2]), float(math.sqrt(max(cov[2, 2], 0.0)))


# ---- roll tests -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RollFit:
    """Result of :func:`fit_rolls`.

    Attributes
    ----------
    gain : Estimate
        ``K``, ball acceleration per rad of tilt, m/s^2/rad.
    offsets : tuple of Estimate
        Level offset per roll axis (the tilt that drives each axis), rad.
    rolling_resistance : Estimate
        ``mu`` (1): resisting force over the normal force.
    residuals : numpy.ndarray
        Acceleration residuals per roll, m/s^2.
    """

    gain: Estimate
    offsets: tuple[Estimate, ...]
    rolling_resistance: Estimate
    residuals: np.ndarray


def fit_rolls(tilt: np.ndarray, direction: np.ndarray, accel: np.ndarray,
              accel_sd: np.ndarray, axis: np.ndarray) -> RollFit:
    """Ball gain, level offsets and rolling resistance from roll tests.

    Each roll ``j`` holds the plate at the measured axis tilt ``u_j`` (encoder,
    rad) and measures the ball's acceleration ``a_j`` along that axis while it
    rolls in direction ``s_j = +-1``.  The small-angle eq. 4 with the level
    offset ``o`` of the roll's axis (true tilt = encoder + offset) and rolling
    resistance ``mu`` (force ``mu N`` against the motion, acceleration
    ``mu g / (1 + k)``) is::

        a_j = K (u_j + o_axis - mu s_j),   K = g / (1 + I / (m r^2))

    linear in ``(K, K o_0, K o_1, K mu)``: weighted least squares, then the
    ratios, with intervals from the covariance (delta method) and Student's t.

    Parameters
    ----------
    tilt, direction, accel, accel_sd : numpy.ndarray
        Per roll: axis tilt (rad), direction (+-1), acceleration (m/s^2) and its
        standard deviation (m/s^2).
    axis : numpy.ndarray
        Per roll: which offset (0 or 1) applies.

    Examples
    --------
    >>> u = np.array([0.015, -0.015, 0.03, -0.03] * 2)
    >>> s = np.sign(u); ax = np.repeat([0, 1], 4)
    >>> o = np.where(ax == 0, 1e-3, -2e-3)
    >>> a = 7.0 * (u + o - 1.5e-3 * s)
    >>> fit = fit_rolls(u, s, a, np.full(8, 1e-4), ax)
    >>> round(fit.gain.value, 6), round(fit.offsets[1].value, 6)
    (7.0, -0.002)
    >>> round(fit.rolling_resistance.value, 6)
    0.0015
    """
    u = np.asarray(tilt, float)
    s = np.asarray(direction, float)
    a = np.asarray(accel, float)
    sd = np.maximum(np.asarray(accel_sd, float), 1e-9)
    ax = np.asarray(axis, int)
    A = np.column_stack([u, (ax == 0).astype(float), (ax == 1).astype(float), -s])
    keep = [0] + [1 + i for i in (0, 1) if np.any(ax == i)] + [3]
    A = A[:, keep]
    w = 1.0 / sd
    Aw, aw = A * w[:, None], a * w
    coef, *_ = np.linalg.lstsq(Aw, aw, rcond=None)
    r = aw - Aw @ coef
    dof = len(a) - len(coef)
    chi2 = float(r @ r) / dof if dof > 0 else 1.0
    cov = np.linalg.inv(Aw.T @ Aw) * max(chi2, 1.0)
    tf = t95(dof) if dof > 0 else 1.96
    K = float(coef[0])

    def ratio(i: int) -> Estimate:  # coef[i] / K by the delta method
        v = float(coef[i]) / K
        g = np.zeros(len(coef))
        g[0], g[i] = -float(coef[i]) / K**2, 1.0 / K
        half = tf * math.sqrt(max(float(g @ cov @ g), 0.0))
        return Estimate(v, (v - half, v + half))

    half_k = tf * math.sqrt(max(cov[0, 0], 0.0))
    offsets = tuple(ratio(1 + j) for j in range(len(keep) - 2))
    return RollFit(Estimate(K, (K - half_k, K + half_k)), offsets, ratio(len(keep) - 1),
                   a - A @ coef)


def double_integral(t_u: np.ndarray, u: np.ndarray, t: np.ndarray, step: float = 1e-3
                    ) -> np.ndarray:
    """``U(t) = int_t0^t int_t0^tau u(s) ds dtau`` at times ``t`` (``t0 = t[0]``), ``u``
    sampled at ``t_u`` and interpolated linearly (trapezoids on a ``step`` grid).

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 11)
    >>> round(float(double_integral(t, np.full(11, 2.0), t)[-1]), 9)   # 2 t^2 / 2 at 1 s
    1.0
    """
    from scipy.integrate import cumulative_trapezoid

    t = np.asarray(t, float)
    n = max(int(math.ceil((t[-1] - t[0]) / step)), 1)
    grid = np.linspace(t[0], t[-1], n + 1)
    ug = np.interp(grid, np.asarray(t_u, float), np.asarray(u, float))
    v = cumulative_trapezoid(ug, grid, initial=0.0)
    x = cumulative_trapezoid(v, grid, initial=0.0)
    return np.interp(t, grid, x)


def fit_roll_traces(traces: list[dict], lags: int = 5, tilt_sd: float = 0.0,
                    arm: float = 0.0) -> RollFit:
    """Ball gain, level offsets and rolling resistance from whole roll trajectories.

    Each roll ``j`` (a dict) gives the ball's located positions ``pos`` (m) at
    capture times ``t`` (s), the encoder tilt of the roll's axis ``tilt`` (rad,
    signed so that positive tilt accelerates the ball towards +``pos``) at times
    ``t_tilt`` (s, same clock), its ``axis`` (0 or 1) and direction ``dir``
    (+-1).  Eq. 4, small angles, with the level offset ``o`` and rolling
    resistance ``mu`` (as :func:`fit_rolls`), integrated twice from the
    window's start ``t_j0``::

        pos_j(t) = x_j + v_j (t - t_j0) + K U_j(t) + K (o_axis - mu s_j) (t - t_j0)^2 / 2

    with ``U_j`` the double integral of the measured tilt
    (:func:`double_integral`): a plate that still moves during the roll (the
    inner loop settling, its limit cycle on the encoder counts, the supervisor
    on the other axis, a dither the experiment adds) is followed as measured
    instead of taken as its mean.  Eq. 4 also has the plate's angular
    acceleration, ``(1 + k) x'' + ((1 + k) r + h) u'' = g u``: integrated twice it
    is ``-arm (u(t) - u(t_j0) - u'(t_j0) (t - t_j0))`` with the lever
    ``arm = r + h / (1 + k)`` (m, known from the ball and the plate), so
    ``pos_j + arm u(t)`` is fitted (the rest goes into ``x_j``, ``v_j``).
    Linear in ``(K, K o_0, K o_1, K mu)`` and each roll's ``(x_j, v_j)``:
    least squares; covariance the larger (per parameter) of the residual
    variance inflated for serial correlation (:func:`ar1_inflation`) and the
    sandwich :func:`hac_covariance` (``lags`` samples), plus the effect of an error
    of each roll's tilt that stays through the roll (standard deviation ``tilt_sd``,
    rad: a tilt known to an encoder count), propagated exactly through the least
    squares; ratios by the delta method.

    ``arm`` : the lever of the plate's angular acceleration in eq. 4, m (0: left
    out); the tilt at the positions' times is interpolated linearly.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> traces = []
    >>> for j, (u, ax) in enumerate([(0.015, 0), (-0.015, 0), (0.03, 1), (-0.03, 1),
    ...                              (0.02, 0), (-0.02, 1)]):
    ...     t = np.arange(0.0, 1.0, 0.02); s = np.sign(u); o = (1e-3, -2e-3)[ax]
    ...     pos = -0.07 * s + 0.5 * 7.0 * (u + o - 1.5e-3 * s) * t**2
    ...     traces.append({"t": t, "pos": pos + 1e-5 * rng.standard_normal(t.size),
    ...                    "t_tilt": t, "tilt": np.full(t.size, u), "axis": ax, "dir": s})
    >>> fit = fit_roll_traces(traces)
    >>> round(fit.gain.value, 2), round(1e3 * fit.offsets[1].value, 2)
    (7.0, -2.0)
    """
    n_r = len(traces)
    axes = np.array([int(tr["axis"]) for tr in traces])
    have = [i for i in (0, 1) if np.any(axes == i)]
    n_g = 2 + len(have)
    cols, ys, blocks = [], [], []
    for j, tr in enumerate(traces):
        t = np.asarray(tr["t"], float)
        tau = t - t[0]
        U = double_integral(tr["t_tilt"], tr["tilt"], t)
        A = np.zeros((t.size, n_g + 2 * n_r))
        A[:, 0] = U
        A[:, 1 + have.index(int(tr["axis"]))] = 0.5 * tau**2
        A[:, n_g - 1] = -float(tr["dir"]) * 0.5 * tau**2
        A[:, n_g + 2 * j] = 1.0
        A[:, n_g + 2 * j + 1] = tau
        cols.append(A)
        pos = np.asarray(tr["pos"], float)
        if arm:  # eq. 4's ((1 + k) r + h) u'' term, integrated twice (its known part)
            pos = pos + arm * np.interp(t, np.asarray(tr["t_tilt"], float),
                                        np.asarray(tr["tilt"], float))
        ys.append(pos)
        blocks.append(t.size)
    A = np.vstack(cols)
    y = np.concatenate(ys)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ coef
    dof = max(y.size - coef.size, 1)
    infl = max(ar1_inflation(b) for b in np.split(r, np.cumsum(blocks)[:-1]))
    cov = float(r @ r) / dof * infl * np.linalg.pinv(A.T @ A)
    hac = hac_covariance(A, r, lags=lags)
    if tilt_sd > 0.0:  # coef moves by pinv(A) C delta for per-roll tilt errors delta
        C = 0.5 * A[:, n_g + 1::2] ** 2  # each roll's (t - t_j0)^2 / 2, zero elsewhere
        B = np.linalg.pinv(A) @ C * (float(coef[0]) * tilt_sd)
        cov = cov + B @ B.T
        hac = hac + B @ B.T
    tf = t95(dof)
    K = float(coef[0])

    def sd(g: np.ndarray) -> float:  # the larger of the two covariances' variances
        return math.sqrt(max(float(g @ cov @ g), float(g @ hac @ g), 0.0))

    def ratio(i: int) -> Estimate:  # coef[i] / K by the delta method
        v = float(coef[i]) / K
        g = np.zeros(len(coef))
        g[0], g[i] = -float(coef[i]) / K**2, 1.0 / K
        half = tf * sd(g)
        return Estimate(v, (v - half, v + half))

    e0 = np.zeros(len(coef))
    e0[0] = 1.0
    half_k = tf * sd(e0)
    return RollFit(Estimate(K, (K - half_k, K + half_k)),
                   tuple(ratio(1 + j) for j in range(len(have))), ratio(n_g - 1), r)


def frame_period(t: np.ndarray, nominal: float) -> float:
    """The period of a camera's frame clock from the stamps ``t`` (s) of its frames in
    order, stamped with a jitter well under half a period: each frame's number counted
    from the gaps (a gap of about two periods is a frame not delivered) and a line
    through the stamps against the numbers, s.  ``nominal`` (s) if the line leaves a
    stamp half a period off (a miscount) or there are fewer than 10 frames.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> t = 0.0199995 * np.arange(3000) + 0.002 * rng.standard_normal(3000)
    >>> round(frame_period(t, 0.02) * 1e3, 5)   # ms: 0.5 us below 20 ms (to 0.03 us)
    19.99947
    """
    t = np.asarray(t, float)
    if t.size < 10:
        return float(nominal)
    n = np.concatenate([[0.0], np.cumsum(np.round(np.diff(t) / nominal))])
    A = np.column_stack([np.ones_like(n), n])
    coef, *_ = np.linalg.lstsq(A, t, rcond=None)
    if np.max(np.abs(t - A @ coef)) > 0.5 * nominal:
        return float(nominal)
    return float(coef[1])


def on_frame_clock(t: np.ndarray, period: float) -> np.ndarray:
    """Capture times on the camera's frame clock for stamps ``t`` (s) that carry a
    jitter: a camera exposes its frames at a steady rate (``period``, s) and only the
    delivery jitters, so each frame's number is rounded from the stamps (against their
    median, robust to a stamp far off) and the times are ``c + period n`` with ``c`` the
    mean of ``t - period n``: the jitter leaves them, their mean stays.

    Examples
    --------
    >>> t = 0.02 * np.arange(6) + np.array([1.0, -2.0, 0.5, 3.0, -1.5, -1.0]) * 1e-3
    >>> (on_frame_clock(t, 0.02) * 1e3).round(3).tolist()   # ms
    [0.0, 20.0, 40.0, 60.0, 80.0, 100.0]
    """
    t = np.asarray(t, float)
    c = float(t[0])
    for _ in range(3):
        n = np.round((t - c) / period)
        c = float(np.median(t - period * n))
    n = np.round((t - c) / period)
    return float(np.mean(t - period * n)) + period * n


def inertia_ratio(gain: Estimate, g: float) -> Estimate:
    """``I / (m r^2) = g / K - 1`` from the ball gain (eq. 4), interval mapped through it.

    Examples
    --------
    >>> k = inertia_ratio(Estimate(7.0, (6.9, 7.1)), 9.8)
    >>> round(k.value, 3), [round(v, 3) for v in k.ci95]
    (0.4, [0.38, 0.42])
    """
    lo, hi = gain.ci95
    return Estimate(g / gain.value - 1.0, (g / hi - 1.0, g / lo - 1.0))


# ---- delay ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class DelayFit:
    """Result of :func:`fit_delay`.

    Attributes
    ----------
    delay : Estimate
        Mean delay, s.
    jitter : Estimate
        Standard deviation of the delay from observation to observation, s.
    grid : numpy.ndarray
        Delays tried, s.
    rss : numpy.ndarray
        Residual sum of squares at each, the profile the delay minimises.
    per_sample : numpy.ndarray
        Each observation's own delay estimate, s (NaN where the signal barely moved).
    """

    delay: Estimate
    jitter: Estimate
    grid: np.ndarray
    rss: np.ndarray
    per_sample: np.ndarray


def _design(spline: CubicSpline, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones(len(t)), spline(t)])


def fit_delay(t_ref: np.ndarray, ref: np.ndarray, t_obs: np.ndarray, obs: np.ndarray,
              max_delay: float = 0.2, step: float = 1e-3, weigh_jitter: bool = True
              ) -> DelayFit:
    """Delay ``L`` such that ``obs_k = c + G ref(t_obs_k - L) + noise``, and its jitter.

    ``ref`` (n, m) is sampled at ``t_ref`` (s) and interpolated by a cubic
    spline; ``obs`` (N, q) are observations stamped ``t_obs`` (s) at their
    arrival, a linear image (unknown ``c``, ``G``) of the reference at their
    capture, ``L`` earlier.  For each ``L`` on a grid (``step``) the linear
    part is solved by least squares (variable projection); the profile of the
    residual sum of squares is minimised and refined by a parabola through its
    three lowest points, so ``L`` is resolved far below the sampling period.
    The interval is from the profile's curvature (``var L = 2 s^2 / RSS''``),
    inflated for correlated residuals, or from the sandwich on each observation's
    score (:func:`hac_covariance`: jitter makes the residuals largest where the
    signal moves fastest) where that is wider.

    Jitter: with the fit's ``G``, each observation's own delay is the shift
    ``d_k`` along ``g_k = G ref'(t_k - L)`` that best explains its residual;
    the variance of ``d_k`` less the part the observation noise explains
    (``s^2 / |g_k|^2``, ``s^2`` from the residual left across ``g_k``) is the
    jitter's variance.  Its interval is from a bootstrap over observations.

    With jitter (and ``weigh_jitter``), the delay is then refined by weighting each
    observation by the inverse of its variance along ``g_k``, ``s^2 + |g_k|^2 jitter^2``
    (:func:`_jitter_weighted`): the plain fit's ``|g_k|^2`` weights make its estimate
    the mean delay of the few fastest frames, a quarter of them in identify's chirps.

    Examples
    --------
    >>> t = np.arange(0.0, 4.0, 0.02)
    >>> ref = np.sin(2 * np.pi * 2.0 * t)[:, None]
    >>> obs = np.column_stack([2 + 3 * np.sin(2 * np.pi * 2.0 * (t - 0.0437)),
    ...                        -1 * np.sin(2 * np.pi * 2.0 * (t - 0.0437))])
    >>> fit = fit_delay(t, ref, t, obs)
    >>> round(fit.delay.value * 1e3, 1)   # ms
    43.7
    """
    t_ref = np.asarray(t_ref, float)
    ref = np.asarray(ref, float).reshape(len(t_ref), -1)
    t_obs = np.asarray(t_obs, float)
    obs = np.asarray(obs, float).reshape(len(t_obs), -1)
    spline = CubicSpline(t_ref, ref, axis=0)
    deriv = spline.derivative()
    keep = (t_obs - max_delay >= t_ref[0]) & (t_obs <= t_ref[-1])
    t_obs, obs = t_obs[keep], obs[keep]
    if len(t_obs) < 10:
        raise ValueError("fit_delay: fewer than 10 observations overlap the reference")
    grid = np.arange(0.0, max_delay + step / 2, step)

    def rss_at(L: float) -> tuple[float, np.ndarray, np.ndarray]:
        A = _design(spline, t_obs - L)
        coef, *_ = np.linalg.lstsq(A, obs, rcond=None)
        r = obs - A @ coef
        return float(np.sum(r * r)), coef, r

    rss = np.array([rss_at(L)[0] for L in grid])
    i = int(np.clip(np.argmin(rss), 1, len(grid) - 2))
    y0, y1, y2 = rss[i - 1], rss[i], rss[i + 1]
    curv = (y0 - 2 * y1 + y2) / step**2
    shift = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) if y0 - 2 * y1 + y2 > 0 else 0.0
    L = float(grid[i] + step * np.clip(shift, -1.0, 1.0))
    total, coef, r = rss_at(L)
    n_par = coef.size + 1
    dof = max(obs.size - n_par, 1)
    s2 = total / dof
    infl = ar1_inflation(r[:, int(np.argmax(np.abs(coef[1:]).sum(axis=0)))]) if r.ndim == 2 else 1.0
    sd_L = math.sqrt(max(2.0 * s2 * infl / curv, 0.0)) if curv > 0 else math.inf
    G = coef[1:]  # (m, q)
    gk = -(deriv(t_obs - L) @ G)  # d obs / d delay, (N, q)
    # robust to jitter (residuals largest where the plate moves fast) and to correlation
    # from frame to frame: the sandwich on each frame's score g_k . r_k
    score = np.sum(gk * r, axis=1)
    info = float(np.sum(gk * gk))
    hac = float(hac_covariance(np.ones((len(score), 1)), score, lags=5)[0, 0]) * len(score)**2
    sd_L = max(sd_L, math.sqrt(max(hac, 0.0)) / info) if info > 0 else sd_L

    # per-observation delays along the local direction of motion
    g2 = np.sum(gk * gk, axis=1)
    dk = np.sum(gk * r, axis=1) / np.where(g2 > 0, g2, np.inf)
    across = r - dk[:, None] * gk
    q = obs.shape[1]
    s2_noise = float(np.sum(across * across)) / max(across.size - len(t_obs) - coef.size, 1)
    s2_noise *= q / max(q - 1, 1)
    strong = g2 > np.quantile(g2, 0.5)
    per = np.where(strong, dk, np.nan)

    def jitter_of(idx: np.ndarray) -> float:
        d = dk[idx]
        var = float(np.var(d)) - float(np.mean(s2_noise / g2[idx]))
        return math.sqrt(max(var, 0.0))

    idx = np.flatnonzero(strong)
    jit = jitter_of(idx)
    rng = np.random.default_rng(0)
    boots = [jitter_of(rng.choice(idx, len(idx))) for _ in range(200)]
    lo, hi = np.quantile(boots, [0.025, 0.975])
    # a jitter below the tick resolution of the data is not told apart from none
    jitter = Estimate(jit, (max(0.0, min(float(lo), jit) - step / 2),
                            max(float(hi), jit) + step / 2))
    if weigh_jitter and jit > 0.0:
        L, sd_L = _jitter_weighted(rss_at, deriv, t_obs, L, sd_L, s2_noise, jit**2)
    half = 1.96 * sd_L
    delay = Estimate(L, (L - half, L + half))
    return DelayFit(delay, jitter, grid, rss, per)


def _jitter_weighted(rss_at: Callable, deriv: Callable, t_obs: np.ndarray, L: float,
                     sd_L: float, s2_noise: float, s2_jitter: float, steps: int = 3
                     ) -> tuple[float, float]:
    """The delay refined for jitter: weighted Gauss-Newton steps from ``L`` (s).

    An observation's residual along its direction of motion ``g_k`` has the variance
    ``s2_noise + |g_k|^2 s2_jitter`` (the marker noise and the frame's own delay), so
    the plain least squares, which weighs each observation's delay by ``|g_k|^2``,
    leans on the few fastest frames: with jitter its estimate is the mean delay of
    about a quarter of the frames.  Weighting each by the inverse of that variance
    (generalised least squares along ``g_k``; the linear part stays the plain fit's)
    averages the delays of every frame that moves well.  Returns the delay and its
    standard deviation: the sandwich on the weighted scores (:func:`hac_covariance`),
    or the weights' own ``1 / sqrt(sum w |g|^2)`` where that is larger (s)."""
    for _ in range(steps):
        _, coef, r = rss_at(L)
        gk = -(deriv(t_obs - L) @ coef[1:])
        g2 = np.sum(gk * gk, axis=1)
        w = 1.0 / (s2_noise + s2_jitter * g2)
        info = float(np.sum(w * g2))
        if info <= 0.0:
            return L, sd_L
        L = L + float(np.sum(w * np.sum(gk * r, axis=1))) / info
    _, coef, r = rss_at(L)
    gk = -(deriv(t_obs - L) @ coef[1:])
    g2 = np.sum(gk * gk, axis=1)
    w = 1.0 / (s2_noise + s2_jitter * g2)
    info = float(np.sum(w * g2))
    score = w * np.sum(gk * r, axis=1)
    hac = float(hac_covariance(np.ones((len(score), 1)), score, lags=5)[0, 0]) * len(score)**2
    return L, max(math.sqrt(max(hac, 0.0)) / info, 1.0 / math.sqrt(info))


# ---- output-error fits ----------------------------------------------------------------------
@dataclass(frozen=True)
class LeastSquaresFit:
    """Result of :func:`fit_least_squares`.

    Attributes
    ----------
    x : numpy.ndarray
        Fitted parameters.
    ci95 : numpy.ndarray
        (n, 2) intervals.
    cov : numpy.ndarray
        (n, n) covariance (inflated for correlated residuals).
    residuals : numpy.ndarray
        At the fit.
    """

    x: np.ndarray
    ci95: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray


def fit_least_squares(residuals: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                      lower: np.ndarray, upper: np.ndarray, diff_step: float = 1e-3,
                      max_nfev: int = 60) -> LeastSquaresFit:
    """Nonlinear least squares (``scipy.optimize.least_squares``, trust region) with intervals.

    ``residuals(x)`` returns model minus data; the covariance is
    ``s^2 (J^T J)^-1`` at the fit, ``s^2`` the residual variance times
    :func:`ar1_inflation` of the residuals, or the sandwich :func:`hac_covariance`
    where that is larger (per parameter); the interval Student's t of it, clipped to
    the bounds.

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 200)
    >>> data = 2.0 * (1 - np.exp(-t / 0.1)) + 0.001 * np.random.default_rng(1).standard_normal(200)
    >>> fit = fit_least_squares(lambda x: x[0] * (1 - np.exp(-t / x[1])) - data,
    ...                         np.array([1.0, 0.3]), np.array([0.0, 0.01]), np.array([10.0, 1.0]))
    >>> [round(float(v), 2) for v in fit.x], bool(fit.ci95[1, 0] < 0.1 < fit.ci95[1, 1])
    ([2.0, 0.1], True)
    """
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    x0 = np.clip(np.asarray(x0, float), lower, upper)
    res = optimize.least_squares(residuals, x0, bounds=(lower, upper), diff_step=diff_step,
                                 x_scale="jac", max_nfev=max_nfev)
    r = res.fun
    J = res.jac
    dof = max(r.size - x0.size, 1)
    s2 = float(r @ r) / dof * ar1_inflation(r)
    cov = s2 * np.linalg.pinv(J.T @ J)
    var = np.maximum(np.diag(cov), np.diag(hac_covariance(J, r, lags=10)))
    half = t95(dof) * np.sqrt(np.maximum(var, 0.0))
    ci = np.column_stack([np.maximum(res.x - half, lower), np.minimum(res.x + half, upper)])
    return LeastSquaresFit(res.x, ci, cov, r)


__all__ = [
    "DelayFit",
    "Estimate",
    "LeastSquaresFit",
    "RollFit",
    "ar1_inflation",
    "double_integral",
    "fit_delay",
    "fit_least_squares",
    "fit_quadratic",
    "fit_roll_traces",
    "fit_rolls",
    "frame_period",
    "hac_covariance",
    "inertia_ratio",
    "on_frame_clock",
    "t95",
]
