"""Kalman estimation of the ball's position and velocity from late camera measurements.

One linear Kalman filter per axis (the axes are decoupled, eq. 4) on
:func:`ballplate.model.linear.estimator_model`: state ``[s, v]`` (m, m/s),
the shifted position ``s = p + c u`` and its rate, driven by the axis tilt
``u_x = beta``, ``u_y = -alpha`` (eq. 4's signs) as a known input,
``s_dd = k u`` with ``k = g / (1 + I/(m r^2))``, plus white acceleration
noise of spectral density ``accel_psd`` for everything the linear model
leaves out (rolling resistance, static friction, level offset).

The shift (``c = ((1 + k) r + h) / (1 + k)``) handles the (7/5 r + h) term of
eq. 4 exactly: eq. 4 reads ``s_dd = k u``, a double integrator driven by the
tilt alone.  Measurements are shifted by ``c u(t_c)`` on the way in and the
outputs shifted back.  The propagation below is that model's exact
discretisation written out per axis (tested against it).

Timing.  A camera frame is *captured* at ``t_c`` and reaches the program at
``t_c + latency``.  The filter keeps its state at the capture time of the
last accepted measurement, integrating the encoder-measured tilt
(piecewise linear between the samples given to :meth:`BallEstimator.record_tilt`)
exactly between measurement times.  :meth:`BallEstimator.estimate` then
predicts, with the tilts measured since, to the time the command acts (now),
which compensates the camera latency.

Outliers are gated with the Mahalanobis distance of the innovation
(chi-square, 2 degrees of freedom over both axes).  With no accepted
measurement the estimate coasts on the prediction for ``coast_time``; after
that the status is ``"lost"`` and the next measurement re-initialises it.
A ball that really jumped (pushed, knocked) is gated out too: when
``reacquire`` consecutive gated-out measurements lie on one straight path
(within ``reacquire_tol`` of the line through the first and the last), the filter
restarts on that path, with its velocity, instead of coasting on to "lost".
A path that moves as the filter predicts but beside it (the velocity within
``reacquire_vel_tol`` of the prediction) is not a ball that jumped but a camera
that moved: the filter keeps coasting (the drift watch, ``ballplate.vision.drift``,
re-estimates the camera; without it the ball is declared lost).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from ballplate.model.linear import estimator_model
from ballplate.model.params import RigParams


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter settings.

    Attributes
    ----------
    meas_sigma : float
        Standard deviation of a located ball position, per axis, m.
        Assumption: 0.25 mm, about 0.4 px at the eq. 10 camera's 1.7 px/mm
        (sub-pixel centroid of a ~40 px disc under noise sigma 2).
    accel_psd : float
        Spectral density of the white acceleration noise, (m/s^2)^2 / Hz.
        Assumption: 4e-4, i.e. model errors of ~0.02 m/s^2 over 1 s
        (level offset 1.5 mrad -> 0.01 m/s^2, rolling resistance ~0.015 m/s^2).
    gate_chi2 : float
        Mahalanobis gate on the 2-D innovation; 13.8 is the chi-square(2)
        99.9 % point.
    coast_time : float
        How long the estimate runs on prediction alone before ``"lost"``, s.
    init_vel_sigma : float
        Velocity standard deviation at (re)initialisation, m/s.
    reacquire : int
        Consecutive gated-out measurements on one straight path that restart
        the filter on them (0: never).  Assumption: 3 frames (60 ms at 50 fps), short
        against ``coast_time`` and long enough that a stray detection is not a path.
    reacquire_tol : float
        Largest distance of those measurements from the straight line through the
        first and the last, m.  Assumption: 1 mm, four times ``meas_sigma``.
    reacquire_vel_tol : float
        A path whose velocity is within this of the filter's prediction is the camera's
        shift, not the ball's jump: no restart, m/s.  Assumption: 30 mm/s, about 3
        standard deviations of a velocity from 3 measurements 40 ms apart at
        ``meas_sigma``; a push that gets gated out changes the velocity by far more.
    latency_sigma : float
        How far the camera's true latency may be from the one believed, s (1 sigma).
        The gate (not the update) widens along the ball's motion by
        ``(latency_sigma * v)^2``: a frame stamped 30 ms after capture but really
        60 ms old shows a moving ball ``v * 30 ms`` behind the prediction, which is the
        filter's model error, not an outlier to drop (dropping it, then restarting on
        the dropped frames, jerks the plate).  Assumption: 15 ms, a latency taken from
        a datasheet or a guess rather than measured (``ballplate identify`` measures
        it to a few ms).
    """

    meas_sigma: float = 2.5e-4
    accel_psd: float = 4e-4
    gate_chi2: float = 13.8
    coast_time: float = 0.5
    init_vel_sigma: float = 0.2
    reacquire: int = 3
    reacquire_tol: float = 1e-3
    reacquire_vel_tol: float = 0.03
    latency_sigma: float = 0.015


@dataclass
class Estimate:
    """The estimator's answer at one time.

    Attributes
    ----------
    t : float
        Time the estimate refers to, s (rig clock).
    position, velocity : numpy.ndarray
        (2,) plate frame, m and m/s.
    std : numpy.ndarray
        (2,) position standard deviations, m.
    tilt : numpy.ndarray
        (2,) encoder tilt (alpha, beta) at ``t``, rad.
    model_position, model_velocity : numpy.ndarray
        (2,) the filter's own states, the shifted position ``p + c u`` of eq. 4
        and its rate (m, m/s): a double integrator of ``k u`` with no
        right-half-plane zero, which state-feedback designs use.
    measured : numpy.ndarray
        (2,) the latest accepted measurement (capture-time position), m; NaN before any.
    fresh : bool
        True when this frame's measurement was accepted.
    status : str
        ``"init"`` (no measurement yet), ``"tracking"``, ``"coasting"`` or ``"lost"``.
    """

    t: float
    position: np.ndarray
    velocity: np.ndarray
    std: np.ndarray
    tilt: np.ndarray
    measured: np.ndarray
    fresh: bool
    status: str
    model_position: np.ndarray | None = None
    model_velocity: np.ndarray | None = None


class BallEstimator:
    """Two decoupled constant-input Kalman filters (x, y) with latency compensation.

    Parameters
    ----------
    params : RigParams
        For the tilt-to-acceleration gain (eq. 4).
    config : EstimatorConfig, optional
    history : float
        How much tilt history to keep, s.

    Examples
    --------
    A ball rolling at 0.1 m/s along x on the level plate, located in frames
    captured every 20 ms; each frame arrives 30 ms after its capture, and the
    estimate is predicted to then:

    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> est = BallEstimator(RigParams())
    >>> for k in range(11):
    ...     t = 0.02 * k   # capture time, s
    ...     est.record_tilt(t + 0.03, np.zeros(2))   # encoder tilt at delivery, rad
    ...     accepted = est.update(t, np.array([0.1 * t, 0.0]))   # located position, m
    >>> e = est.estimate(0.23)   # the last frame (captured at 0.2 s) arrives at 0.23 s
    >>> e.status, e.position.round(4), e.velocity.round(3)   # m, m/s
    ('tracking', array([0.023, 0.   ]), array([0.1, 0. ]))
    >>> bool(e.std.max() < 5e-4)   # position standard deviation, m
    True
    >>> est.update(0.22, np.array([0.2, 0.0]))   # a 180 mm jump is gated out
    False
    >>> est.estimate(0.25).status, est.estimate(0.9).status   # s: coasting, then lost
    ('coasting', 'lost')
    """

    def __init__(
        self, params: RigParams, config: EstimatorConfig | None = None, history: float = 1.0
    ) -> None:
        self.params = params
        self.config = config or EstimatorConfig()
        model = estimator_model(params)
        self.k = model.gain
        self.c = model.shift
        self.history = float(history)
        self.reset()

    # ---- state --------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: the next measurement initialises the filter."""
        self._tt: list[float] = []
        self._ua: list[tuple[float, float]] = []  # axis tilts (u_x, u_y)
        self.t_meas = -math.inf
        self.t_last_accept = -math.inf
        self.x = np.zeros((2, 2))
        self.P = np.zeros((2, 2, 2))
        self.initialised = False
        self.fresh = False
        self.measured = np.full(2, np.nan)
        self.n_rejected = 0
        self.last_nis = math.nan
        self.n_reacquired = 0
        self._rejected: list[tuple[float, np.ndarray]] = []

    def record_tilt(self, t: float, tilt: np.ndarray) -> None:
        """Add an encoder tilt sample (alpha, beta), rad, taken at time ``t`` (s)."""
        if self._tt and t <= self._tt[-1]:
            self._ua[-1] = (float(tilt[1]), -float(tilt[0]))
            return
        self._tt.append(float(t))
        self._ua.append((float(tilt[1]), -float(tilt[0])))
        if len(self._tt) > 8 and self._tt[0] < t - self.history:
            del self._tt[:4]
            del self._ua[:4]

    def tilt_at(self, t: float) -> np.ndarray:
        """Encoder tilt (alpha, beta) at ``t`` by linear interpolation (held beyond the ends)."""
        ux, uy = self._axis_tilt_at(t)
        return np.array([-uy, ux])

    def _axis_tilt_at(self, t: float) -> tuple[float, float]:
        tt = self._tt
        if not tt:
            return 0.0, 0.0
        i = bisect.bisect_right(tt, t)
        if i == 0:
            return self._ua[0]
        if i == len(tt):
            return self._ua[-1]
        t0, t1 = tt[i - 1], tt[i]
        w = (t - t0) / (t1 - t0)
        a, b = self._ua[i - 1], self._ua[i]
        return a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])

    def _axis_tilt_rate_at(self, t: float) -> tuple[float, float]:
        """Slope of the piecewise-linear axis tilt at ``t`` (end segments extended)."""
        tt = self._tt
        if len(tt) < 2:
            return 0.0, 0.0
        i = min(max(bisect.bisect_left(tt, t), 1), len(tt) - 1)
        t0, t1 = tt[i - 1], tt[i]
        a, b = self._ua[i - 1], self._ua[i]
        return (b[0] - a[0]) / (t1 - t0), (b[1] - a[1]) / (t1 - t0)

    # ---- propagation --------------------------------------------------------
    def _knot_tilt(self, j: int) -> tuple[float, float]:
        """``_axis_tilt_at(self._tt[j])`` without the search (the samples strictly increase):
        the same interpolation at weight ``0 / (t_{j+1} - t_j)``, the same bits."""
        tt, ua = self._tt, self._ua
        if j + 1 == len(tt):
            return ua[j]
        t0 = tt[j]
        w = (t0 - t0) / (tt[j + 1] - t0)
        a, b = ua[j], ua[j + 1]
        return a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])

    def _propagate_mean(self, x: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """Exact integration of p_dd = k u(t) for the piecewise-linear u between samples."""
        if t1 <= t0:
            return x.copy()
        return np.array(self._propagate_mean_list(x.tolist(), t0, t1))

    def _propagate_mean_list(self, x: list, t0: float, t1: float) -> list:
        """:meth:`_propagate_mean` on ``[[p_x, v_x], [p_y, v_y]]`` floats (``t1 > t0``)."""
        tt = self._tt  # sorted: the samples strictly between t0 and t1 are one slice
        (p0, v0), (p1, v1) = x
        k = self.k
        ua0, ub0 = self._axis_tilt_at(t0)
        t_prev = t0
        for j in range(bisect.bisect_right(tt, t0), bisect.bisect_left(tt, t1) + 1):
            t_next = tt[j] if j < len(tt) and tt[j] < t1 else t1
            if t_next == t1:
                ua1, ub1 = self._axis_tilt_at(t1)
            else:
                ua1, ub1 = self._knot_tilt(j)
            dt = t_next - t_prev
            a0, a1 = k * ua0, k * ua1
            p0 += v0 * dt + dt * dt * (a0 / 3.0 + a1 / 6.0)
            v0 += dt * 0.5 * (a0 + a1)
            a0, a1 = k * ub0, k * ub1
            p1 += v1 * dt + dt * dt * (a0 / 3.0 + a1 / 6.0)
            v1 += dt * 0.5 * (a0 + a1)
            ua0, ub0 = ua1, ub1
            t_prev = t_next
            if t_next == t1:
                break
        return [[p0, v0], [p1, v1]]

    def _propagate_cov(self, P: np.ndarray, dt: float) -> np.ndarray:
        """P <- F P F' + Q for the double integrator with white acceleration noise.

        ``F = [[1, dt], [0, 1]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``,
        written out per axis (scalars are much faster than 2x2 numpy products).
        """
        if dt <= 0:
            return P.copy()
        return np.array(self._propagate_cov_list(P.tolist(), dt))

    def _propagate_cov_list(self, P: list, dt: float) -> list:
        """:meth:`_propagate_cov` on nested lists of floats (``dt > 0``)."""
        q = self.config.accel_psd
        q3 = q * dt**3 / 3.0
        q2 = q * dt * dt / 2.0
        q1 = q * dt
        out = []
        for (a, b), (_, c) in P:
            b1 = b + dt * c + q2
            out.append([[a + dt * (2.0 * b + dt * c) + q3, b1], [b1, c + q1]])
        return out

    # ---- measurement --------------------------------------------------------
    def update(self, t_capture: float, position: np.ndarray | None) -> bool:
        """Fuse the position located in the frame captured at ``t_capture`` (None: no ball).

        Returns True when the measurement was accepted (not gated out).
        """
        cfg = self.config
        self.fresh = False
        if position is None:
            return False
        z = np.asarray(position, float)
        zx, zy = z.tolist()
        if not (math.isfinite(zx) and math.isfinite(zy)):
            return False
        # filter state is the shifted position p + c u (see class docstring)
        ux, uy = self._axis_tilt_at(t_capture)
        c = self.c
        zs0, zs1 = zx + c * ux, zy + c * uy
        r = cfg.meas_sigma**2
        if not self.initialised or self.status_at(t_capture) == "lost":
            self.x = np.array([[zs0, 0.0], [zs1, 0.0]])
            p0 = np.diag([r, cfg.init_vel_sigma**2])
            self.P = np.stack([p0, p0])
            self.t_meas = float(t_capture)
            self.initialised = True
            self._rejected.clear()
            self._accept(t_capture, z)
            return True
        # scalar arithmetic on floats, in the order of the 2x2 numpy forms it replaces
        if t_capture > self.t_meas:
            x = self._propagate_mean_list(self.x.tolist(), self.t_meas, t_capture)
        else:
            x = self.x.tolist()
        dt = t_capture - self.t_meas
        P = self._propagate_cov_list(self.P.tolist(), dt) if dt > 0 else self.P.tolist()
        nu0, nu1 = zs0 - x[0][0], zs1 - x[1][0]
        S0, S1 = P[0][0][0] + r, P[1][0][0] + r
        # the gate allows for an error of the believed latency along the motion
        ls = cfg.latency_sigma
        e0, e1 = ls * x[0][1], ls * x[1][1]
        g0, g1 = S0 + e0 * e0, S1 + e1 * e1  # numpy's ** 2 is the square x * x
        nis = 0.0 + nu0 * nu0 / g0 + nu1 * nu1 / g1  # as np.sum over the two axes
        self.last_nis = nis
        self.t_meas = float(t_capture)
        if nis > cfg.gate_chi2:
            self.x, self.P = np.array(x), np.array(P)
            self.n_rejected += 1
            return self._reacquire(float(t_capture), z)
        self._rejected.clear()
        xn, Pn = [], []
        for (xp, xv), ((a, b), (_, cc)), si, nu in zip(x, P, (S0, S1), (nu0, nu1),
                                                       strict=True):
            # gain K = P[:, 0] / S; P+ = (I - K H) P with H = [1, 0], written out
            xn.append([xp + a / si * nu, xv + b / si * nu])
            b1 = b * r / si
            Pn.append([[a * r / si, b1], [b1, cc - b * b / si]])
        self.x = np.array(xn)
        self.P = np.array(Pn)
        self._accept(t_capture, z)
        return True

    def _reacquire(self, t: float, z: np.ndarray) -> bool:
        """A gated-out measurement: restart on the last ``reacquire`` of them if they lie on
        one straight path (True), else keep coasting (False)."""
        cfg = self.config
        rej = self._rejected
        rej.append((t, z))
        n = cfg.reacquire
        if n <= 1 or len(rej) < n:
            return False
        del rej[:-n]
        (t0, z0), (t1, z1) = rej[0], rej[-1]
        if t1 <= t0:
            return False
        v = (z1 - z0) / (t1 - t0)
        if max(float(np.abs(zi - z0 - v * (ti - t0)).max()) for ti, zi in rej) > cfg.reacquire_tol:
            return False
        if float(np.abs(v - self.predict(t1)[1]).max()) < cfg.reacquire_vel_tol:
            return False  # moving as predicted, beside the prediction: the camera moved
        u, ud = self._axis_tilt_at(t1), self._axis_tilt_rate_at(t1)
        zs = z1 + self.c * np.array(u)
        vs = v + self.c * np.array(ud)  # the shifted position's rate
        r = cfg.meas_sigma**2
        self.x = np.array([[zs[0], vs[0]], [zs[1], vs[1]]])
        p0 = np.diag([r, 2.0 * r / (t1 - t0) ** 2])
        self.P = np.stack([p0, p0])
        self.t_meas = t1
        rej.clear()
        self.n_reacquired += 1
        self._accept(t1, z1)
        return True

    def _accept(self, t: float, z: np.ndarray) -> None:
        self.t_last_accept = float(t)
        self.fresh = True
        self.measured = z.copy()

    def status_at(self, t: float) -> str:
        """``"init"``, ``"tracking"``, ``"coasting"`` or ``"lost"`` at time ``t``."""
        if not self.initialised:
            return "init"
        if self.fresh:
            return "tracking"
        if t - self.t_last_accept <= self.config.coast_time:
            return "coasting"
        return "lost"

    # ---- outputs ------------------------------------------------------------
    def _predict_states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        x, P = self._states_at(t)
        return np.array(x), np.array(P)

    def _states_at(self, t: float) -> tuple[list, list]:
        """The filter's mean and covariance predicted to ``t``, as nested lists of floats."""
        x = self.x.tolist()
        if t > self.t_meas:
            x = self._propagate_mean_list(x, self.t_meas, t)
        dt = t - self.t_meas
        P = self.P.tolist()
        if dt > 0:
            P = self._propagate_cov_list(P, dt)
        return x, P

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predicted position (2,), velocity (2,) and position std (2,) at ``t``, no update."""
        if not self.initialised:
            return np.zeros(2), np.zeros(2), np.full(2, np.inf)
        x, P = self._states_at(t)
        return (*self._unshift_list(x, t)[:2],
                np.sqrt(np.array([P[0][0][0], P[1][0][0]])))

    def _unshift(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self._unshift_list(x.tolist(), t)[:2]

    def _unshift_list(self, x: list, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and velocity (unshifted) and the encoder tilt (alpha, beta) at ``t``."""
        ux, uy = self._axis_tilt_at(t)
        dux, duy = self._axis_tilt_rate_at(t)
        c = self.c
        (p0, v0), (p1, v1) = x
        return (np.array([p0 - c * ux, p1 - c * uy]), np.array([v0 - c * dux, v1 - c * duy]),
                np.array([-uy, ux]))

    def estimate(self, t: float) -> Estimate:
        """The estimate predicted to ``t`` (the time the next command acts)."""
        if not self.initialised:
            x, std = [[0.0, 0.0], [0.0, 0.0]], np.full(2, np.inf)
        else:
            x, P = self._states_at(t)
            std = np.sqrt(np.array([P[0][0][0], P[1][0][0]]))
        pos, vel, tilt = self._unshift_list(x, t)
        return Estimate(
            t=float(t), position=pos, velocity=vel, std=std, tilt=tilt,
            measured=self.measured.copy(), fresh=self.fresh, status=self.status_at(t),
            model_position=np.array([x[0][0], x[1][0]]),
            model_velocity=np.array([x[0][1], x[1][1]]),
        )

    def covariance(self) -> np.ndarray:
        """(2, 2, 2) state covariance per axis at the last measurement time."""
        return self.P.copy()


__all__ = ["BallEstimator", "Estimate", "EstimatorConfig"]
