"""LQR with integral action and acceleration feedforward, per axis.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from ballplate.control.design import axis_to_tilt, inner_time_constant, tilt_to_axis
from ballplate.model.linear import axis_design_model, estimator_model
from ballplate.model.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint




@dataclass(frozen=True)
class LQRWeights:
    """Bryson's-rule scales for the LQR (largest acceptable value of each signal).

    Attributes
    ----------
    pos : float
        Position error, m.
    vel : float
        Velocity error, m/s.
    tilt : float
        Axis tilt deviation from the feedforward, rad.
    integral : float
        Integrated position error, m s.
    input : float
        Tilt reference deviation, rad.
    """

    pos: float = 0.004
    vel: float = 0.04
    tilt: float = 0.1
    integral: float = 0.004
    input: float = 0.03


@dataclass(frozen=True)
class LQRDesign:
    """Discrete per-axis LQR with integral action at the camera period."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    P: np.ndarray
    dt: float
    tau_inner: float


@functools.lru_cache(maxsize=16)
def design_lqr(params: RigParams, weights: LQRWeights | None = None) -> LQRDesign:
    """Per-axis discrete LQR on :func:`ballplate.model.linear.axis_design_model`.

    Weights by Bryson's rule, ``Q = diag(1/s_i^2)``, ``R = 1/s_u^2`` with the
    scales in :class:`LQRWeights`.  The Riccati equation is solved by SciPy's
    ``solve_discrete_are`` and ``K = (B'PB + R)^-1 B'PA``, the same steps and
    results as python-control's ``dlqr`` (a test compares them), without
    python-control's import (about 1 s, it loads matplotlib) on the start-up path.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> d = design_lqr(RigParams())
    >>> d.K.shape, bool(abs(np.linalg.eigvals(d.A - d.B @ d.K)).max() < 1)
    ((1, 4), True)
    """
    w = weights or LQRWeights()
    dt = params.camera.period
    tau_i = inner_time_constant(params)
    A, B = axis_design_model(params, dt, tau_i)
    Q = np.diag([1 / w.pos**2, 1 / w.vel**2, 1 / w.tilt**2, 1 / w.integral**2])
    R = np.array([[1 / w.input**2]])
    K, P = dlqr(A, B, Q, R)
    return LQRDesign(A, B, Q, R, K, P, dt, tau_i)


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR gain and Riccati solution: ``u = -K x`` minimises ``sum x'Qx + u'Ru``.

    Returns
    -------
    K : numpy.ndarray, (m, n)
    P : numpy.ndarray, (n, n)
        Stabilising solution of the discrete algebraic Riccati equation.
    """
    from scipy.linalg import solve, solve_discrete_are

    S = np.zeros((A.shape[0], B.shape[1]))
    P = solve_discrete_are(A, B, Q, R, s=S)
    K = solve(B.T @ P @ B + R, B.T @ P @ A + S.T)
    return np.asarray(K), np.asarray(P)


class LQRController:
    """LQR with integral action and acceleration feedforward, per axis.

    ``u = u_ff - K [s - s_r, v - v_r, theta - u_ff, z]`` with
    ``u_ff = a_r / k`` (the tilt that gives the reference's acceleration,
    eq. 4) and ``z`` the integral of ``p - p_r`` (frozen while the output
    saturates, and while the reference moves and the error is outside
    ``integral_band``: conditional anti-windup and integral separation).
    ``s = p + c theta`` is the shifted position of eq. 4 (``s_dd = k theta``
    exactly, see ``ballplate.control.estimate``), ``s_r = p_r + c u_ff``; feeding
    back s rather than p keeps eq. 4's right-half-plane zero at ``sqrt(k / c)``
    ~ 19 rad/s out of the loop.  The state comes from the Kalman estimate
    predicted to the time the command acts (latency compensated, at the latency
    the estimator measures: ``ballplate.control.estimate``, "Latency");
    theta is the encoder-measured tilt.  Steps are smoothed (minimum jerk over
    ``step_smooth_time``, the ``[controller.lqr]`` table's ``step_time``) so feedforward
    can do most of the work.  While an axis's reference is at rest and the ball has been
    near it for ``rest_dwell``, its command is low-passed (``rest_smooth_time``): the
    plate stops jittering with the estimate's noise and the ball stops walking.
    """

    name = "lqr"
    step_smooth_time = 1.0
    integral_band = 0.002
    """Position error (m) beyond which the integral rests while the reference moves.
    Assumption: 2 mm, the settling band: a ball lagging a moving reference (a ball
    gain lower than believed) is the feedforward's error, which the integral would
    carry past the target as overshoot; offsets of friction and level (under 1 mm
    at these gains) are integrated, and any offset once the reference is at rest."""
    rest_smooth_time = 0.07
    """Time constant (s) of the first-order low-pass on an axis's command while its
    reference is at rest (zero velocity and acceleration); 0: none.  The estimate of a
    ball at rest carries the located position's noise (0.25 mm assumed, ~5 mm/s on the
    velocity), which the LQR law turns into +-10 mrad of plate jitter frame to frame;
    the jitter's tilt and its angular acceleration (eq. 4's ``c beta_dd``) break the
    ball's static friction and walk it about the target.  The low-pass keeps what the
    position and the integral ask for (their changes are slow at rest) and drops the
    frame-to-frame noise.  Assumption: 70 ms, measured on the fast path (0.25 mm
    noise) on the believed plant and on issue 12's worst mismatched plants
    (docs/robust.md): 0.03 s left the walk, 0.1 s let the ball stall longer.  Only near
    the target: within ``integral_band`` of the reference, so a ball pushed or
    overshooting gets the law at once (a push of 300 mm/s rolled the ball off the plate
    behind the low-pass; a gate on the velocity error too, at 20 mm/s, toggled with the
    velocity's noise and slowed the settling: 3.6 s on a plant of the sweep)."""
    rest_dwell = 1.0
    """Time (s) an axis's error must have stayed within ``integral_band`` of a reference at
    rest before the rest low-pass (``rest_smooth_time``) acts; 0: at once, on the first
    frame near the target.  The low-pass lags the loop (70 ms at the ~11 rad/s of its
    oscillation: ~38 deg); engaged as the ball arrives it turned the arrival's first
    crossing into a poorly damped oscillation about the band's size, which left and
    re-entered the band (issue 12's sweep, camera in the loop: solid balls at 20-35 ms
    believed 57 ms settled in 1.58-1.94 s instead of 1.06-1.08 s, and overshot up to 5.9 %
    instead of 4.4 %).  Assumption: 1 s, measured on those plants and on Table 2 (0.3, 0.5
    and 1 s all settle them in 1.08 s; 0.3 s left 5.3 % of overshoot; on Table 2 seed 0,
    0.5 s ended 0.14 mm off against 0.09 mm at 0 and 1 s): the arrival and its first
    crossings are over by then, while the walk the low-pass stops matters over the last
    seconds of a move (docs/robust.md, "The rest low-pass waits")."""

    def __init__(self, params: RigParams, design: LQRDesign | None = None) -> None:
        self.params = params
        self.design = design or design_lqr(params)
        self.K = self.design.K.ravel().copy()
        model = estimator_model(params)  # the design model's double integrator
        self.k = model.gain
        self.c = model.shift
        self.lim = params.limits.tilt_command_max
        self.rate = params.limits.tilt_rate_max * params.camera.period
        self.reset()

    compiled = True
    """Run :meth:`update` as one compiled call (:func:`_lqr_step_nb`, the same bits);
    False: the Python reference."""

    def reset(self) -> None:
        # the integrals z (x, y), m s; the last outputs u, rad; the time within the band at
        # rest (x, y), s
        self._st = np.zeros(6)

    @property
    def z(self) -> list[float]:
        """Integrated position error per axis (x, y), m s."""
        return self._st[0:2].tolist()

    @z.setter
    def z(self, value) -> None:
        self._st[0:2] = value

    @property
    def u(self) -> list[float]:
        """The last axis tilt commands (u_x, u_y), rad."""
        return self._st[2:4].tolist()

    @u.setter
    def u(self, value) -> None:
        self._st[2:4] = value

    @property
    def held(self) -> list[float]:
        """How long each axis (x, y) has been near its target at rest, s (``rest_dwell``)."""
        return self._st[4:6].tolist()

    @held.setter
    def held(self, value) -> None:
        self._st[4:6] = value

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        if self.compiled:
            sp = estimate.model_position if estimate.model_position is not None else (
                estimate.position)
            sv = estimate.model_velocity if estimate.model_velocity is not None else (
                estimate.velocity)
            ux, uy = _lqr_step_nb(
                self.K, self._st, self.design.dt, self.k, self.c, self.lim, self.rate,
                self.integral_band, self.rest_smooth_time, self.rest_dwell, _seq(sp), _seq(sv),
                _seq(estimate.tilt), _seq(reference.position), _seq(reference.velocity),
                _seq(reference.acceleration))
            return axis_to_tilt(ux, uy)
        return self._update_python(estimate, reference)

    def fused_law(self) -> tuple | None:
        """The compiled interface of ``ballplate.control.fused``: ``(K, st, dt, k, c, lim,
        rate, band, rest, dwell)``, the arguments :func:`_lqr_step_nb` takes before the
        estimate and the reference (``st``, the state :meth:`update` steps, in place; zeroed
        in place it is :meth:`reset`); None when :attr:`compiled` is off (then
        :meth:`update`)."""
        if not self.compiled:
            return None
        return (self.K, self._st, self.design.dt, self.k, self.c, self.lim, self.rate,
                self.integral_band, self.rest_smooth_time, self.rest_dwell)

    def _update_python(self, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        """:meth:`update` in Python, the reference of the compiled step."""
        z, uu = self.z, self.u
        held = self._st[4:6].tolist()
        K = self.K
        dt = self.design.dt
        th = tilt_to_axis(estimate.tilt)
        out = [0.0, 0.0]
        sp = estimate.model_position if estimate.model_position is not None else (
            estimate.position)
        sv = estimate.model_velocity if estimate.model_velocity is not None else (
            estimate.velocity)
        for i in (0, 1):
            uff = float(reference.acceleration[i]) / self.k
            # the design model's position is the shifted p + c u of eq. 4 (see estimate.py)
            ep = float(sp[i] - reference.position[i] - self.c * uff)
            ev = float(sv[i] - reference.velocity[i])
            v = uff - (K[0] * ep + K[1] * ev + K[2] * (th[i] - uff) + K[3] * self.z[i])
            u = min(max(v, self.u[i] - self.rate), self.u[i] + self.rate)
            u = min(max(u, -self.lim), self.lim)
            # conditional integration: not while the output saturates against the error,
            # nor while the reference moves with the error outside integral_band
            still = float(reference.velocity[i]) == 0.0
            if (u == v or (u < v) == (ep > 0)) and (still or abs(ep) < self.integral_band):
                z[i] += dt * ep
            near = still and float(reference.acceleration[i]) == 0.0 and (
                abs(ep) < self.integral_band)
            # how long the ball has been near a target at rest, this frame included
            held[i] = held[i] + dt if near else 0.0
            if self.rest_smooth_time > 0.0 and near and held[i] >= self.rest_dwell:
                # at rest near the target for rest_dwell: the law's frame-to-frame noise
                # low-passed
                u = uu[i] + dt / (self.rest_smooth_time + dt) * (u - uu[i])
            uu[i] = u
            out[i] = u
        self.z, self.u = z, uu
        self._st[4:6] = held
        return axis_to_tilt(out[0], out[1])


def _seq(v):
    """``v`` itself when it is a float array (what the estimator and the references give),
    else its two values as a tuple of floats (one compiled signature for any sequence)."""
    if type(v) is np.ndarray and v.dtype == np.float64:
        return v
    return float(v[0]), float(v[1])


@numba.njit(cache=True)
def _lqr_axis_nb(K, st, i, dt, k, c, lim, rate, band, rest, dwell, sp, sv, th, rp, rv, ra
                 ):  # pragma: no cover - compiled
    """Axis ``i`` of :meth:`LQRController._update_python`, in its order (the same bits):
    ``st`` holds the integrals, the last outputs and the times near the target at rest,
    updated in place."""
    uff = ra / k
    ep = sp - rp - c * uff
    ev = sv - rv
    v = uff - (K[0] * ep + K[1] * ev + K[2] * (th - uff) + K[3] * st[i])
    u_prev = st[2 + i]
    lo, hi = u_prev - rate, u_prev + rate
    u = lo if lo > v else v  # Python's max(v, lo), then min(., hi)
    u = hi if hi < u else u
    u = -lim if -lim > u else u
    u = lim if lim < u else u
    still = rv == 0.0
    if (u == v or (u < v) == (ep > 0)) and (still or abs(ep) < band):
        st[i] += dt * ep
    near = still and ra == 0.0 and abs(ep) < band
    st[4 + i] = st[4 + i] + dt if near else 0.0
    if rest > 0.0 and near and st[4 + i] >= dwell:
        u = u_prev + dt / (rest + dt) * (u - u_prev)
    st[2 + i] = u
    return u


@numba.njit(cache=True)
def _lqr_step_nb(K, st, dt, k, c, lim, rate, band, rest, dwell, sp, sv, tilt, rp, rv, ra
                 ):  # pragma: no cover - compiled
    """Both axes of :meth:`LQRController.update` on the estimate's (shifted) position and
    velocity, its tilt (alpha, beta) and the reference's position, velocity and
    acceleration (pairs): the axis tilts (u_x, u_y), rad."""
    ux = _lqr_axis_nb(K, st, 0, dt, k, c, lim, rate, band, rest, dwell, sp[0], sv[0], tilt[1],
                      rp[0], rv[0], ra[0])
    uy = _lqr_axis_nb(K, st, 1, dt, k, c, lim, rate, band, rest, dwell, sp[1], sv[1], -tilt[0],
                      rp[1], rv[1], ra[1])
    return ux, uy


