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

Latency.  The capture time a frame carries is its delivery minus the latency the rig
file believes (a real camera's timestamps are no better); a wrong belief makes the
filter fuse each position at the wrong time.  A bank of filters over latency
hypotheses (the belief plus offsets of ``latency_step`` up to ``latency_span`` either
side) runs beside the filter on the same measurements: they share the covariance (the
same frame intervals and updates) and fuse with a fraction ``latency_gain`` of its gain
(so each keeps its timing error in its innovations longer), their means differ by where
each puts the frames in time.  Each scores its normalised innovations with a fading memory
(``latency_memory``), which is minus twice its log-likelihood up to a constant; when one
beats the hypothesis in use by ``latency_switch`` the filter adopts it (its mean and its
offset).  The innovations tell latencies apart while the ball accelerates under a known
tilt (the response follows the encoder-measured tilt by the true latency); at rest or
in steady motion the scores stay equal and the choice stays.  :meth:`BallEstimator.capture_time`
turns a frame's stamp into the capture time of the latency in use.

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

import numba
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
        Spectral density of the white acceleration noise of a rolling ball,
        (m/s^2)^2 / Hz.  Assumption: 4e-4, i.e. model errors of ~0.02 m/s^2 over 1 s
        (level offset 1.5 mrad -> 0.01 m/s^2, rolling resistance ~0.015 m/s^2).
    accel_psd_rest : float
        The same for a ball at rest, (m/s^2)^2 / Hz: the density used is
        ``accel_psd_rest + (accel_psd - accel_psd_rest) * min(1, |v| / rest_speed)``
        per axis, ``v`` the filter's velocity.  Rolling resistance and an error of the
        ball's gain act only while it rolls; at rest what is left is steady (level
        offset, static friction), the controller's integral's job.  Default 4e-4, the
        same as rolling (a constant density).  At 4e-4 the velocity estimate of a ball
        at rest carries ~5 mm/s of noise, which the LQR turns into +-10 mrad of plate
        jitter that walks the ball +-0.5 mm about its target; 3e-5 halves the final
        error on the worst plants of issue 12's mismatch ranges but costs the nominal
        Table 2 (default controller 0.081 -> 0.100 mm, the MPC 0.105 mm over its
        0.1 mm), so it is not the default (docs/robust.md); the LQR low-passes its
        command at rest instead (``LQRController.rest_smooth_time``).
    rest_speed : float
        Speed from which the full ``accel_psd`` applies, m/s.  Assumption: 20 mm/s,
        four times the velocity noise at rest and half a Table 2 circle's speed.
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
    latency_span : float
        How far either side of the believed latency the hypothesis bank searches, s
        (0: no bank, the believed latency throughout).  Assumption: 50 ms, issue 12's
        mismatch range (20-80 ms) around a belief within it; hypotheses below zero
        latency are left out.
    latency_step : float
        Spacing of the latency hypotheses, s.  Assumption: 5 ms, a quarter of a frame at
        50 fps: at most 2.5 ms off, against the 15 ms of ``latency_sigma``.
    latency_memory : float
        Time constant of the hypotheses' fading memory, s.  Assumption: 20 s, several
        moves: the latency of a camera does not change faster.
    latency_switch : float
        How much lower (sum of squared normalised innovations, i.e. twice the
        log-likelihood ratio) another hypothesis must score than the one in use to
        be adopted.  With the filter's own gain (``latency_gain`` 1) the innovations are
        white and 6 is a likelihood ratio of 20 (hysteresis: noise alone does not make
        the estimate hop between neighbours).  At a fraction of the gain each
        hypothesis's innovations are correlated from frame to frame, the scores are no
        longer log-likelihoods and noise and the start of a move move them further:
        assumption: 50, measured (the filter's own model with weak excitation, 40 runs of
        3 s believing the true latency: at ``latency_gain`` 0.25, 7 runs switched away
        from it at 20, 4 at 30, 1 at 50; the nominal rig's MPC on the circle, camera in
        the loop: the kick into the circle gives 35 ms a lead of 32 over the true 30 ms,
        and at 35 ms its tracking RMS is 0.29 mm against 0.12 mm; on issue 12's 22 worst
        plants 30 and 50 both met every target: docs/robust.md, "A latency bank that
        converges").
    latency_gain : float
        Fraction of the filter's Kalman gain with which each hypothesis fuses a
        measurement (1: the filter's own gain).  With the filter's gain every hypothesis
        follows the measurements within a frame or two, so its innovations keep little of
        its timing error and the scores lean on the model's other errors (rolling
        resistance, the ball's gain): believed 57 ms, true 20 ms, solid ball, friction at
        the top of issue 12's ranges, the bank went to 47 ms only after 1.6 s and to 37 ms
        after 3.6 s, and the default controller overshot 5.3 %.  A quarter of the gain
        leaves each hypothesis's timing error in its innovations for several frames: the
        same plant's bank reaches 12-22 ms within 0.6-0.7 s of the first two moves (with
        ``latency_switch`` 50; the third move's only at 3.4 s, overshoot 4.1 %; with a
        switch at 6 or 30 all three within 0.7 s, 1.1 %).  Assumption: 0.25, measured on
        issue 12's worst mismatched plants (docs/robust.md, "A latency bank that
        converges"): 0.1-0.15 hopped between hypotheses 10 ms apart, 0.35 and 0.5
        converged slower.
    """

    meas_sigma: float = 2.5e-4
    accel_psd: float = 4e-4
    accel_psd_rest: float = 4e-4
    rest_speed: float = 0.02
    gate_chi2: float = 13.8
    coast_time: float = 0.5
    init_vel_sigma: float = 0.2
    reacquire: int = 3
    reacquire_tol: float = 1e-3
    reacquire_vel_tol: float = 0.03
    latency_sigma: float = 0.015
    latency_span: float = 0.05
    latency_step: float = 0.005
    latency_memory: float = 20.0
    latency_switch: float = 50.0
    latency_gain: float = 0.25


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

    compiled = True
    """Run :meth:`update`, :meth:`estimate` and :meth:`predict` as one compiled call each
    on the arrays the estimator owns (the same bits as the Python methods, which stay the
    reference: False forces them; a (re)initialisation and a restart on a gated-out path
    always run in Python)."""

    @property
    def x(self) -> np.ndarray:
        """(2, 2) the filter's mean per axis, ``[s, v]`` (m, m/s), at :attr:`t_meas`."""
        return self._x

    @x.setter
    def x(self, value) -> None:
        self._x = np.array(value, dtype=np.float64, order="C")  # owned: updated in place

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - the covariance's usual name
        """(2, 2, 2) the filter's covariance per axis at :attr:`t_meas`."""
        return self._P

    @P.setter
    def P(self, value) -> None:  # noqa: N802
        self._P = np.array(value, dtype=np.float64, order="C")

    # ---- state --------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: the next measurement initialises the filter."""
        self._tt: list[float] = []
        self._ua: list[tuple[float, float]] = []  # axis tilts (u_x, u_y)
        # the same samples in arrays for the compiled per-frame path: [_h0, _hn) is live
        self._htt = np.zeros(64)
        self._hua = np.zeros((64, 2))
        self._h0 = self._hn = 0
        self._hv = (self._htt[0:0], self._hua[0:0])  # views of the live samples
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
        self._reset_bank()
        cfg = self.config
        self._kc = np.array([
            self.c, self.k, cfg.meas_sigma**2, cfg.gate_chi2, cfg.latency_sigma,
            cfg.coast_time, cfg.accel_psd_rest, cfg.accel_psd, cfg.rest_speed,
            math.exp(-self.params.camera.period / cfg.latency_memory), cfg.latency_switch,
            cfg.latency_gain])

    def _reset_bank(self) -> None:
        cfg = self.config
        lat = self.params.camera.latency
        n = int(round(cfg.latency_span / cfg.latency_step)) if cfg.latency_span > 0 else 0
        d = np.arange(-n, n + 1) * cfg.latency_step if n else np.zeros(1)
        d = d[lat + d >= -1e-12]  # no hypothesis of a negative latency
        self._offsets = d  # hypothesis latency minus the believed one, s
        self._sel = int(np.argmin(np.abs(d)))  # the belief's hypothesis
        self._xb = np.zeros((len(d), 2, 2))  # each hypothesis's mean, at its own time
        self._score = np.zeros(len(d))
        self._t_stamp = -math.inf  # stamp of the last measurement (filter time + offset)
        self.n_latency_switches = 0

    @property
    def latency_offset(self) -> float:
        """The latency in use minus the believed one, s (0 until the bank chooses another)."""
        return float(self._offsets[self._sel])

    @property
    def latency(self) -> float:
        """The camera latency the filter uses: the belief plus :attr:`latency_offset`, s."""
        return self.params.camera.latency + self.latency_offset

    def capture_time(self, t_stamp: float) -> float:
        """The capture time of a frame stamped ``t_stamp`` (delivery minus the believed
        latency), at the latency in use, s."""
        return float(t_stamp) - self.latency_offset

    def latency_scores(self) -> tuple[np.ndarray, np.ndarray]:
        """The hypotheses' latencies (s) and scores (fading sums of squared normalised
        innovations: lower is likelier)."""
        return self.params.camera.latency + self._offsets, self._score.copy()

    def record_tilt(self, t: float, tilt: np.ndarray) -> None:
        """Add an encoder tilt sample (alpha, beta), rad, taken at time ``t`` (s)."""
        a, b = float(tilt[1]), -float(tilt[0])
        n = self._hn
        if self._tt and t <= self._tt[-1]:
            self._ua[-1] = (a, b)
            self._hua[n - 1, 0] = a
            self._hua[n - 1, 1] = b
            self._hv = (self._htt[self._h0:n], self._hua[self._h0:n])  # (a copy's too)
            return
        if n == len(self._htt):  # full: move the live samples to the front, or grow
            h0 = self._h0
            if h0 < n // 2:
                self._htt = np.concatenate([self._htt, self._htt])
                self._hua = np.concatenate([self._hua, self._hua])
            self._htt[:n - h0] = self._htt[h0:n].copy()
            self._hua[:n - h0] = self._hua[h0:n].copy()
            self._h0, n = 0, n - h0
        self._tt.append(float(t))
        self._ua.append((a, b))
        self._htt[n] = t
        self._hua[n, 0] = a
        self._hua[n, 1] = b
        self._hn = n + 1
        if len(self._tt) > 8 and self._tt[0] < t - self.history:
            del self._tt[:4]
            del self._ua[:4]
            self._h0 += 4
        self._hv = (self._htt[self._h0:self._hn], self._hua[self._h0:self._hn])

    def history_arrays(self, room: int) -> tuple[np.ndarray, np.ndarray, int, int]:
        """The tilt samples' arrays with room for ``room`` more after the live ones:
        ``(tt, ua, h0, hn)``, the live samples ``tt[h0:hn]`` (s) and ``ua[h0:hn]`` (axis
        tilts, rad).  A caller that appends to them in place (the compiled chunk,
        ``ballplate.chunked``: :meth:`record_tilt`'s steps) hands back the new bounds with
        :meth:`history_synced`."""
        h0, n = self._h0, self._hn
        if len(self._htt) - n < room:  # the live samples to the front of larger arrays
            size = max(len(self._htt), 2 * (n - h0 + room))
            htt, hua = np.zeros(size), np.zeros((size, 2))
            htt[:n - h0] = self._htt[h0:n]
            hua[:n - h0] = self._hua[h0:n]
            self._htt, self._hua, self._h0, self._hn = htt, hua, 0, n - h0
            self._hv = (htt[0:n - h0], hua[0:n - h0])
        return self._htt, self._hua, self._h0, self._hn

    def history_synced(self, h0: int, hn: int) -> None:
        """The live samples are ``[h0, hn)`` of :meth:`history_arrays`' arrays now."""
        self._h0, self._hn = h0, hn
        tt, ua = self._htt[h0:hn], self._hua[h0:hn]
        self._hv = (tt, ua)
        self._tt = tt.tolist()
        self._ua = [(a, b) for a, b in ua.tolist()]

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
        written out per axis (scalars are much faster than 2x2 numpy products);
        ``q`` per axis from the filter's speed at the start (``accel_psd_rest`` at
        rest to ``accel_psd`` from ``rest_speed`` on).
        """
        if dt <= 0:
            return P.copy()
        return np.array(self._propagate_cov_list(P.tolist(), dt))

    def _propagate_cov_list(self, P: list, dt: float) -> list:
        """:meth:`_propagate_cov` on nested lists of floats (``dt > 0``)."""
        cfg = self.config
        out = []
        for i, ((a, b), (_, c)) in enumerate(P):
            q = cfg.accel_psd_rest + (cfg.accel_psd - cfg.accel_psd_rest) * min(
                1.0, abs(float(self.x[i, 1])) / cfg.rest_speed)
            b1 = b + dt * c + q * dt * dt / 2.0
            out.append([[a + dt * (2.0 * b + dt * c) + q * dt**3 / 3.0, b1], [b1, c + q * dt]])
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
        t_stamp = float(t_capture)
        tt, ua = self._hv
        if self.compiled and len(tt):  # one compiled call but for a (re)initialisation
            code, t_cap, nis, sel = _update_nb(
                tt, ua, self._offsets, self.x, self.P, self._xb,
                self._score, self._kc, t_stamp, zx, zy, self.t_meas, self.t_last_accept,
                self.initialised, self._sel, self._t_stamp)
            if code != 2:
                return self.kernel_updated(code, t_cap, nis, sel, t_stamp, z)
        t_capture = self.capture_time(t_stamp)  # at the latency in use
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
            self._bank_restart(t_stamp, z, np.zeros(2))
            self._accept(t_capture, z)
            return True
        # scalar arithmetic on floats, in the order of the 2x2 numpy forms it replaces
        if t_capture > self.t_meas:
            x = self._propagate_mean_list(self.x.tolist(), self.t_meas, t_capture)
        else:
            x = self.x.tolist()
        dt = t_capture - self.t_meas
        P = self._propagate_cov_list(self.P.tolist(), dt) if dt > 0 else self.P.tolist()
        xb = self._bank_propagate(t_stamp)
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
            self._xb = xb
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
        self._bank_update(xb, z, (S0, S1), P, t_stamp)
        self._accept(t_capture, z)
        return True

    def kernel_updated(self, code: int, t_cap: float, nis: float, sel: int, t_stamp: float,
                       z: np.ndarray) -> bool:
        """The bookkeeping of :meth:`update` after :func:`_update_nb` returned ``(code,
        t_cap, nis, sel)`` for the position ``z`` (m) stamped ``t_stamp`` (s), code 0
        (accepted) or 1 (gated out: a restart on a straight path is tried); whether the
        measurement was taken (``ballplate.control.fused`` calls it too)."""
        self.last_nis = nis
        self.t_meas = t_cap
        if len(self._offsets) > 1:
            self._t_stamp = t_stamp
        if code == 1:
            self.n_rejected += 1
            return self._reacquire(t_cap, z)
        self._rejected.clear()
        if sel != self._sel:
            self._sel = sel
            self.n_latency_switches += 1
            self.t_meas = self.capture_time(t_stamp)
        self._accept(t_cap, z)
        return True

    def fused_filter(self) -> tuple | None:
        """The compiled interface of ``ballplate.control.fused`` (one compiled call a frame
        for :meth:`update`, :meth:`estimate` and a controller's law): the arrays the
        filter owns and its scalars, ``(tt, ua, offsets, x, P, xb, score, kc, t_meas,
        t_last_accept, initialised, sel, t_stamp)``, updated in place by
        :func:`_update_nb`; None when :attr:`compiled` is off or no tilt is recorded yet
        (the Python methods then)."""
        tt, ua = self._hv
        if not (self.compiled and len(tt)):
            return None
        return (tt, ua, self._offsets, self._x, self._P, self._xb, self._score, self._kc,
                self.t_meas, self.t_last_accept, self.initialised, self._sel, self._t_stamp)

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
        self._bank_restart(t1 + self.latency_offset, z1, v)
        rej.clear()
        self.n_reacquired += 1
        self._accept(t1, z1)
        return True

    # ---- the latency bank ---------------------------------------------------
    def _bank_times(self, t_stamp: float) -> np.ndarray:
        """Each hypothesis's capture time of a frame stamped ``t_stamp``, s."""
        return t_stamp - self._offsets

    def _bank_restart(self, t_stamp: float, z: np.ndarray, v: np.ndarray) -> None:
        """(Re)start every hypothesis on position ``z`` and velocity ``v`` (m, m/s)."""
        self._t_stamp = float(t_stamp)
        if len(self._offsets) == 1:
            return
        tb = self._bank_times(t_stamp)
        u, ud = self._tilt_and_rate(tb)
        self._xb[:, :, 0] = z[None, :] + self.c * u
        self._xb[:, :, 1] = v[None, :] + self.c * ud

    def _bank_propagate(self, t_stamp: float) -> np.ndarray:
        """The hypotheses' means propagated to the frame stamped ``t_stamp`` (the filter's
        exact tilt integration, one compiled pass over the hypotheses; the same result as
        :meth:`_bank_propagate_reference` to round-off)."""
        if len(self._offsets) == 1:
            return self._xb
        x = self._xb.copy()
        if self._tt:
            _bank_propagate_nb(np.array(self._tt), np.array(self._ua), self._offsets,
                               float(self._t_stamp), float(t_stamp), x, float(self.k))
        else:
            x[:, :, 0] += x[:, :, 1] * (float(t_stamp) - self._t_stamp)
        self._t_stamp = float(t_stamp)
        return x

    def _bank_propagate_reference(self, t_stamp: float) -> np.ndarray:
        """:meth:`_bank_propagate` in numpy, from the tilt's integrals (the reference its
        test compares with); does not advance the bank's time."""
        t0 = self._bank_times(self._t_stamp)
        t1 = self._bank_times(t_stamp)
        i1a, i2a = self._tilt_integrals(t0)
        i1b, i2b = self._tilt_integrals(t1)
        dt = (t1 - t0)[:, None]
        x = self._xb.copy()
        v = x[:, :, 1]
        x[:, :, 0] += v * dt + self.k * (i2b - i2a - i1a * dt)
        x[:, :, 1] += self.k * (i1b - i1a)
        return x

    def _bank_update(self, xb: np.ndarray, z: np.ndarray, S: np.ndarray, P: np.ndarray,
                     t_stamp: float) -> None:
        """Fuse ``z`` into every hypothesis (``latency_gain`` times the filter's gain), score
        the innovations, and
        adopt another hypothesis when it wins by ``latency_switch``."""
        if len(self._offsets) == 1:
            return
        cfg = self.config
        (S0, S1), ((a0, _), (b0, _)), ((a1, _), (b1, _)) = S, P[0], P[1]
        fade = math.exp(-self.params.camera.period / cfg.latency_memory)
        # the same gain for every hypothesis: latency_gain times K = P[:, 0] / S per axis
        g = cfg.latency_gain
        best = _bank_update_nb(np.array(self._tt) if self._tt else np.zeros(1),
                               np.array(self._ua) if self._ua else np.zeros((1, 2)),
                               self._offsets, float(t_stamp), xb, float(z[0]), float(z[1]),
                               float(self.c), S0, S1, a0 / S0 * g, b0 / S0 * g, a1 / S1 * g,
                               b1 / S1 * g, fade, self._score)
        self._xb = xb
        if best != self._sel and self._score[self._sel] - self._score[best] > cfg.latency_switch:
            self._sel = best
            self.n_latency_switches += 1
            self.x = xb[best].copy()
            self.t_meas = self.capture_time(t_stamp)

    def _tilt_and_rate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis tilts (n, 2) and their slopes at times ``t`` (n,), as
        :meth:`_axis_tilt_at` and :meth:`_axis_tilt_rate_at`."""
        n = len(t)
        if not self._tt:
            return np.zeros((n, 2)), np.zeros((n, 2))
        tt = np.asarray(self._tt)
        ua = np.asarray(self._ua)
        u = np.stack([np.interp(t, tt, ua[:, 0]), np.interp(t, tt, ua[:, 1])], axis=1)
        if len(tt) < 2:
            return u, np.zeros((n, 2))
        j = np.clip(np.searchsorted(tt, t, side="left"), 1, len(tt) - 1)
        ud = (ua[j] - ua[j - 1]) / (tt[j] - tt[j - 1])[:, None]
        return u, ud

    def _tilt_integrals(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First and second integrals (n, 2) of the piecewise-linear axis tilt (held beyond
        the samples) from the first sample to each time of ``t`` (n,), rad s and rad s^2."""
        n = len(t)
        if not self._tt:
            return np.zeros((n, 2)), np.zeros((n, 2))
        tt = np.asarray(self._tt)
        ua = np.asarray(self._ua)
        h = np.diff(tt)[:, None]
        slope = np.zeros_like(ua)
        slope[:-1] = np.diff(ua, axis=0) / h
        i1 = np.zeros_like(ua)
        i2 = np.zeros_like(ua)
        i1[1:] = np.cumsum(h * 0.5 * (ua[:-1] + ua[1:]), axis=0)
        i2[1:] = np.cumsum(i1[:-1] * h + h * h * (ua[:-1] / 3.0 + ua[1:] / 6.0), axis=0)
        j = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)
        tau = (t - tt[j])[:, None]
        sl = np.where((t < tt[0])[:, None], 0.0, slope[j])
        u0 = ua[j]
        f1 = i1[j] + u0 * tau + sl * tau**2 / 2.0
        f2 = i2[j] + i1[j] * tau + u0 * tau**2 / 2.0 + sl * tau**3 / 6.0
        return f1, f2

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
        tt, ua = self._hv
        if self.compiled and len(tt):
            out = np.empty(12)
            _predict_nb(tt, ua, self.x, self.P, self._kc, float(t), self.t_meas, out)
            return out[0:2], out[2:4], out[4:6]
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
        tt, ua = self._hv
        if self.compiled and self.initialised and len(tt):
            out = np.empty(12)
            _predict_nb(tt, ua, self.x, self.P, self._kc, float(t), self.t_meas, out)
            return Estimate(
                t=float(t), position=out[0:2], velocity=out[2:4], std=out[4:6],
                tilt=out[6:8], measured=self.measured.copy(), fresh=self.fresh,
                status=self.status_at(t), model_position=out[8:10],
                model_velocity=out[10:12])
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


# ---- the latency bank's compiled passes -------------------------------------------------
@numba.njit(cache=True)
def _tilt_at_nb(tt, ua, t, a):  # pragma: no cover - compiled
    """Axis ``a``'s tilt at ``t``: linear between the samples, held beyond (np.interp)."""
    n = tt.shape[0]
    if t <= tt[0]:
        return ua[0, a]
    if t >= tt[n - 1]:
        return ua[n - 1, a]
    j = np.searchsorted(tt, t, side="right")  # tt[j-1] <= t < tt[j]
    w = (t - tt[j - 1]) / (tt[j] - tt[j - 1])
    return ua[j - 1, a] + w * (ua[j, a] - ua[j - 1, a])


@numba.njit(cache=True)
def _bank_propagate_nb(tt, ua, off, t_prev, t_stamp, xb, k):  # pragma: no cover - compiled
    """Every hypothesis ``h``'s mean ``xb[h]`` from its capture time ``t_prev - off[h]`` to
    ``t_stamp - off[h]``: p_dd = k u(t) integrated exactly over the piecewise-linear tilt
    (segment by segment at the samples, held beyond them), in place."""
    n = tt.shape[0]
    for h in range(off.shape[0]):
        t0 = t_prev - off[h]
        t1 = t_stamp - off[h]
        if not t1 > t0:
            continue
        j = np.searchsorted(tt, t0, side="right")  # the first sample after t0
        ta = t0
        u0 = _tilt_at_nb(tt, ua, t0, 0)
        u1 = _tilt_at_nb(tt, ua, t0, 1)
        p0, v0, p1, v1 = xb[h, 0, 0], xb[h, 0, 1], xb[h, 1, 0], xb[h, 1, 1]
        while True:
            if j < n and tt[j] < t1:
                tb = tt[j]
                w0, w1 = ua[j, 0], ua[j, 1]
            else:
                tb = t1
                w0 = _tilt_at_nb(tt, ua, t1, 0)
                w1 = _tilt_at_nb(tt, ua, t1, 1)
            dt = tb - ta
            p0 += v0 * dt + k * dt * dt * (u0 / 3.0 + w0 / 6.0)
            v0 += k * dt * 0.5 * (u0 + w0)
            p1 += v1 * dt + k * dt * dt * (u1 / 3.0 + w1 / 6.0)
            v1 += k * dt * 0.5 * (u1 + w1)
            if tb == t1:
                break
            ta, u0, u1 = tb, w0, w1
            j += 1
        xb[h, 0, 0], xb[h, 0, 1], xb[h, 1, 0], xb[h, 1, 1] = p0, v0, p1, v1


@numba.njit(cache=True)
def _bank_update_nb(tt, ua, off, t_stamp, xb, z0, z1, c, S0, S1, k0p, k0v, k1p, k1v, fade,
                    score):  # pragma: no cover - compiled
    """Fuse the position (z0, z1) into every hypothesis's mean ``xb`` (the gains ``k..``),
    fade and add its squared normalised innovation to ``score``, in place; the index of the
    lowest score."""
    best = 0
    for h in range(off.shape[0]):
        t = t_stamp - off[h]
        nu0 = z0 + c * _tilt_at_nb(tt, ua, t, 0) - xb[h, 0, 0]
        nu1 = z1 + c * _tilt_at_nb(tt, ua, t, 1) - xb[h, 1, 0]
        score[h] = fade * score[h] + (nu0 * nu0 / S0 + nu1 * nu1 / S1)
        xb[h, 0, 0] += k0p * nu0
        xb[h, 0, 1] += k0v * nu0
        xb[h, 1, 0] += k1p * nu1
        xb[h, 1, 1] += k1v * nu1
        if score[h] < score[best]:
            best = h
    return best


# ---- the filter's compiled per-frame path (BallEstimator.compiled) ---------------------
# The same arithmetic as the Python methods it stands for, in their order, without
# fast-math (so the same bits): _axis_tilt_at, _axis_tilt_rate_at, _knot_tilt,
# _propagate_mean_list, _propagate_cov_list, update, _states_at and _unshift_list.
# Every function needs at least one tilt sample (``tt``, ``ua``: the live history).
_KC_LEN = 12  # BallEstimator._kc: c, k, r, gate, latency_sigma, coast, psd_rest, psd,
#               rest_speed, fade, latency_switch, latency_gain


@numba.njit(cache=True)
def _rate_at_nb(tt, ua, t, a):  # pragma: no cover - compiled
    """Axis ``a``'s tilt slope at ``t`` (:meth:`BallEstimator._axis_tilt_rate_at`)."""
    n = tt.shape[0]
    if n < 2:
        return 0.0
    i = min(max(np.searchsorted(tt, t, side="left"), 1), n - 1)
    return (ua[i, a] - ua[i - 1, a]) / (tt[i] - tt[i - 1])


@numba.njit(cache=True)
def _knot_nb(tt, ua, j, a):  # pragma: no cover - compiled
    """:meth:`BallEstimator._knot_tilt` of axis ``a``."""
    if j + 1 == tt.shape[0]:
        return ua[j, a]
    t0 = tt[j]
    w = (t0 - t0) / (tt[j + 1] - t0)
    return ua[j, a] + w * (ua[j + 1, a] - ua[j, a])


@numba.njit(cache=True)
def _mean_nb(tt, ua, k, p0, v0, p1, v1, t0, t1):  # pragma: no cover - compiled
    """:meth:`BallEstimator._propagate_mean_list` (``t1 > t0``)."""
    n = tt.shape[0]
    ua0 = _tilt_at_nb(tt, ua, t0, 0)
    ub0 = _tilt_at_nb(tt, ua, t0, 1)
    t_prev = t0
    j = np.searchsorted(tt, t0, side="right")
    j_end = np.searchsorted(tt, t1, side="left")
    while j <= j_end:
        t_next = tt[j] if j < n and tt[j] < t1 else t1
        if t_next == t1:
            ua1 = _tilt_at_nb(tt, ua, t1, 0)
            ub1 = _tilt_at_nb(tt, ua, t1, 1)
        else:
            ua1 = _knot_nb(tt, ua, j, 0)
            ub1 = _knot_nb(tt, ua, j, 1)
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
        j += 1
    return p0, v0, p1, v1


@numba.njit(cache=True)
def _psd_nb(kc, v):  # pragma: no cover - compiled
    """The acceleration noise density at filter velocity ``v`` (_propagate_cov_list)."""
    return kc[6] + (kc[7] - kc[6]) * min(1.0, abs(v) / kc[8])


@numba.njit(cache=True)
def _update_nb(tt, ua, off, x, P, xb, score, kc, t_stamp, zx, zy, t_meas, t_last,
               initialised, sel, t_bank):  # pragma: no cover - compiled
    """One measurement (:meth:`BallEstimator.update` after its checks), in place on the
    filter's ``x``, ``P`` and the bank's ``xb``, ``score``.  Returns ``(code, t_capture,
    nis, sel)``: code 0 accepted (``sel`` the hypothesis in use after it), 1 gated out
    (``x``, ``P``, ``xb`` propagated), 2 the filter (re)initialises (nothing changed: the
    caller does it)."""
    c, r = kc[0], kc[2]
    t_cap = t_stamp - off[sel]
    if not initialised or not t_cap - t_last <= kc[5]:
        return 2, t_cap, math.nan, sel
    ux = _tilt_at_nb(tt, ua, t_cap, 0)
    uy = _tilt_at_nb(tt, ua, t_cap, 1)
    zs0, zs1 = zx + c * ux, zy + c * uy
    p0, v0, p1, v1 = x[0, 0], x[0, 1], x[1, 0], x[1, 1]
    if t_cap > t_meas:
        p0, v0, p1, v1 = _mean_nb(tt, ua, kc[1], p0, v0, p1, v1, t_meas, t_cap)
    dt = t_cap - t_meas
    if dt > 0:
        for i in range(2):
            q = _psd_nb(kc, x[i, 1])
            a, b, cc = P[i, 0, 0], P[i, 0, 1], P[i, 1, 1]
            b1 = b + dt * cc + q * dt * dt / 2.0
            P[i, 0, 0] = a + dt * (2.0 * b + dt * cc) + q * math.pow(dt, 3.0) / 3.0
            P[i, 0, 1] = b1
            P[i, 1, 0] = b1
            P[i, 1, 1] = cc + q * dt
    nb = off.shape[0]
    if nb > 1:
        _bank_propagate_nb(tt, ua, off, t_bank, t_stamp, xb, kc[1])
    nu0, nu1 = zs0 - p0, zs1 - p1
    S0, S1 = P[0, 0, 0] + r, P[1, 0, 0] + r
    ls = kc[4]
    e0, e1 = ls * v0, ls * v1
    g0, g1 = S0 + e0 * e0, S1 + e1 * e1
    nis = 0.0 + nu0 * nu0 / g0 + nu1 * nu1 / g1
    x[0, 0], x[0, 1], x[1, 0], x[1, 1] = p0, v0, p1, v1
    if nis > kc[3]:
        return 1, t_cap, nis, sel
    best = sel
    if nb > 1:  # the same gain for every hypothesis (latency_gain times the prior P's)
        g = kc[11]
        best = _bank_update_nb(tt, ua, off, t_stamp, xb, zx, zy, c, S0, S1,
                               P[0, 0, 0] / S0 * g, P[0, 1, 0] / S0 * g, P[1, 0, 0] / S1 * g,
                               P[1, 1, 0] / S1 * g, kc[9], score)
    for i in range(2):
        si = S0 if i == 0 else S1
        nu = nu0 if i == 0 else nu1
        a, b, cc = P[i, 0, 0], P[i, 0, 1], P[i, 1, 1]
        x[i, 0] = x[i, 0] + a / si * nu
        x[i, 1] = x[i, 1] + b / si * nu
        b1 = b * r / si
        P[i, 0, 0] = a * r / si
        P[i, 0, 1] = b1
        P[i, 1, 0] = b1
        P[i, 1, 1] = cc - b * b / si
    if best != sel and score[sel] - score[best] > kc[10]:
        for i in range(x.shape[0]):  # element by element: see kernels._put_row
            for j in range(x.shape[1]):
                x[i, j] = xb[best, i, j]
        return 0, t_cap, nis, best
    return 0, t_cap, nis, sel


@numba.njit(cache=True)
def _predict_nb(tt, ua, x, P, kc, t, t_meas, out):  # pragma: no cover - compiled
    """:meth:`BallEstimator._states_at` and ``_unshift_list`` at ``t`` into ``out`` (12,):
    position, velocity, position std, encoder tilt (alpha, beta), the filter's own
    position and velocity, each (x, y)."""
    c = kc[0]
    p0, v0, p1, v1 = x[0, 0], x[0, 1], x[1, 0], x[1, 1]
    if t > t_meas:
        p0, v0, p1, v1 = _mean_nb(tt, ua, kc[1], p0, v0, p1, v1, t_meas, t)
    dt = t - t_meas
    for i in range(2):
        a = P[i, 0, 0]
        if dt > 0:
            q = _psd_nb(kc, x[i, 1])
            a = a + dt * (2.0 * P[i, 0, 1] + dt * P[i, 1, 1]) + q * math.pow(dt, 3.0) / 3.0
        out[4 + i] = math.sqrt(a)
    ux = _tilt_at_nb(tt, ua, t, 0)
    uy = _tilt_at_nb(tt, ua, t, 1)
    dux = _rate_at_nb(tt, ua, t, 0)
    duy = _rate_at_nb(tt, ua, t, 1)
    out[0], out[1] = p0 - c * ux, p1 - c * uy
    out[2], out[3] = v0 - c * dux, v1 - c * duy
    out[6], out[7] = -uy, ux
    out[8], out[9], out[10], out[11] = p0, p1, v0, v1
