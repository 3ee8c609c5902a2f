"""Gain design from the model: inner plate-angle PID (pole placement) and outer PID
(phase margin with the loop delays), on the linear models of
:mod:`ballplate.model.linear` (:func:`~ballplate.model.linear.servo_model`,
:func:`~ballplate.model.linear.ball_gain`).

Structure (paper, section 4 and Fig. 5): the inner loop runs per axis on the
encoders at ``rates.inner_hz``; the outer loop per axis at the camera rate.  Eq. 4
decouples the axes: x is driven by beta (``+g beta``), y by alpha with the opposite
sign (``-g alpha``).  Outer controllers work on "axis tilts" ``u = (u_x, u_y)``
that accelerate the ball toward +x and +y; :func:`axis_to_tilt` maps them to
``(alpha, beta) = (-u_y, u_x)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ballplate.control.pid import PIDGains
from ballplate.errors import ControlError
from ballplate.model.linear import ball_gain, servo_model
from ballplate.model.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    pass




# ---- axis tilts ---------------------------------------------------------------


def axis_to_tilt(u_x: float, u_y: float) -> np.ndarray:
    """Map axis tilts (u_x: +x acceleration, u_y: +y acceleration) to (alpha, beta), rad.

    Eq. 4: x_dd ~ +g beta, y_dd ~ -g alpha, so beta = u_x and alpha = -u_y.
    """
    return np.array([-u_y, u_x])


def tilt_to_axis(tilt: np.ndarray) -> tuple[float, float]:
    """Inverse of :func:`axis_to_tilt`: (alpha, beta) -> (u_x, u_y)."""
    return float(tilt[1]), -float(tilt[0])


# ---- design (the models: ballplate.model.linear) ------------------------------


@dataclass(frozen=True)
class InnerDesign:
    """Inner (plate-angle) loop design: closed-loop poles and the resulting gains."""

    omega: float
    zeta: float
    alpha: float
    gains: tuple[PIDGains, PIDGains]


@functools.lru_cache(maxsize=16)
def design_inner_pid(
    params: RigParams, bandwidth_hz: float = 8.0, zeta: float = 0.8, alpha: float = 0.3
) -> InnerDesign:
    """Inner PID per axis by pole placement on :func:`servo_model`.

    With the servo ``b / (s (tau s + 1))`` and the PID (filter neglected), the
    closed-loop polynomial is ``tau s^3 + (1 + b kd) s^2 + b kp s + b ki``;
    matching it to ``tau (s + alpha w)(s^2 + 2 zeta w s + w^2)`` gives::

        kd = ((2 zeta + alpha) w tau - 1) / b
        kp = tau (1 + 2 zeta alpha) w^2 / b
        ki = tau alpha w^3 / b

    Defaults: w = 2 pi 8 Hz, ~8x the outer loop's crossover, and at 500 Hz
    ``w T = 0.1``, where the backward-Euler PID behaves like the continuous one;
    a third pole at 0.3 w gives the slow integral action that removes the motor
    dead zone and gravity-load offsets.  Derivative filter T_f = 1 / (10 w).
    Setpoint weight ``b = 1 / (1 + 2 zeta alpha)`` puts the setpoint path's zero
    on the slow pole, so a reference step sees ``w^2 / (s^2 + 2 zeta w s + w^2)``
    (1.5 % overshoot) instead of the ~25 % that b = 1 gives.
    """
    w = 2.0 * math.pi * bandwidth_hz
    gains = []
    for axis in (0, 1):
        s = servo_model(params, axis)
        kd = ((2 * zeta + alpha) * w * s.tau - 1.0) / s.gain
        kp = s.tau * (1 + 2 * zeta * alpha) * w * w / s.gain
        ki = s.tau * alpha * w**3 / s.gain
        if kd < 0:
            kd = 0.0
        gains.append(PIDGains(kp=kp, ki=ki, kd=kd, tf=1.0 / (10.0 * w),
                              b=1.0 / (1.0 + 2.0 * zeta * alpha)))
    return InnerDesign(w, zeta, alpha, (gains[0], gains[1]))


@functools.lru_cache(maxsize=16)
def inner_time_constant(params: RigParams, design: InnerDesign | None = None) -> float:
    """Equivalent first-order time constant of the closed inner loop, s.

    The 63 % rise time of the continuous closed-loop step response (servo
    model + inner PID), on a grid of 4000 points; outer designs use it to
    model the inner loop as ``1 / (tau_i s + 1)``.  The closed loop is formed
    with polynomials and its step response is the exact zero-order-hold
    solution on the grid (matrix exponential), the same grid point as
    python-control's ``step_response`` gives (a test compares them), without
    its import on the start-up path.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> round(inner_time_constant(RigParams()) * 1000, 1)  # ms
    36.8
    """
    design = design or design_inner_pid(params)
    sm = servo_model(params, 0)
    g = design.gains[0]
    num, den = inner_closed_loop(sm.gain, sm.tau, g)
    t = np.linspace(0, 10.0 / design.omega * 10, 4000)
    y = step_response(num, den, t)
    return float(t[np.argmax(y >= 1.0 - math.exp(-1.0))])


def inner_closed_loop(gain: float, tau: float, g: PIDGains) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (descending powers of s) of the closed inner loop.

    Servo ``K / (s (T s + 1))`` under the 2-DOF PID
    ``u = kp (b r - y) + ki/s (r - y) - kd s/(tf s + 1) y`` (eq. 16 with the
    filtered derivative on the measurement): ``y / r = C_r P / (1 + C_y P)``,
    multiplied through by ``s^2 (tf s + 1) (T s + 1)``.
    """
    P = np.polynomial.polynomial
    filt = np.array([1.0, g.tf])  # tf s + 1, ascending powers
    servo_den = np.array([0.0, 1.0, tau])  # s (T s + 1)
    num = gain * P.polymul([g.ki, g.kp * g.b], filt)
    c_y = P.polyadd(P.polyadd(P.polymul([0.0, g.kp], filt), g.ki * filt), [0.0, 0.0, g.kd])
    den = P.polyadd(P.polymul(P.polymul([0.0, 1.0], filt), servo_den), gain * c_y)
    return num[::-1], den[::-1]


def step_response(num: np.ndarray, den: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit-step response of ``num(s) / den(s)`` on the uniform grid ``t`` (from 0), exact.

    Controllable canonical state space, discretised over the grid step with the
    matrix exponential (the input is constant, so the zero-order hold is exact).

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 11)
    >>> y = step_response(np.array([1.0]), np.array([0.2, 1.0]), t)  # 1 / (0.2 s + 1)
    >>> bool(np.allclose(y, 1 - np.exp(-t / 0.2)))
    True
    """
    from scipy.linalg import expm

    num = np.trim_zeros(np.atleast_1d(np.asarray(num, float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, float)), "f")
    num, den = num / den[0], den / den[0]
    n = len(den) - 1
    if len(num) > n + 1:
        raise ValueError("step_response: improper transfer function")
    num = np.concatenate([np.zeros(n + 1 - len(num)), num])
    d = num[0]
    c = (num[1:] - d * den[1:])[::-1]  # C of the canonical form, x1 the lowest state
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -den[1:][::-1]
    B = np.zeros(n)
    B[-1] = 1.0
    dt = float(t[1] - t[0])
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A * dt, B * dt
    E = expm(M)
    Ad, Bd = E[:n, :n], E[:n, n]
    y = np.empty(len(t))
    x = np.zeros(n)
    for k in range(len(t)):
        y[k] = c @ x + d
        x = Ad @ x + Bd
    return y


@dataclass(frozen=True)
class OuterPIDDesign:
    """Outer (ball position) PID design per axis."""

    omega: float
    phase_margin_deg: float
    gains: PIDGains


def loop_delay(params: RigParams) -> float:
    """Total delay the outer loop sees without prediction, s.

    Camera latency + half a frame (zero-order hold of the frame rate) +
    the closed inner loop's equivalent time constant.
    """
    return params.camera.latency + 0.5 * params.camera.period + inner_time_constant(params)


REFERENCE_LATENCY = 0.03
"""Camera latency the outer PID's phase-margin target is set at, s (the parameter file's
default, the rig the 35 degree target was chosen on; :func:`design_outer_pid`)."""

MIN_PHASE_MARGIN_DEG = 15.0
"""Phase margin, deg, that more camera latency than :data:`REFERENCE_LATENCY` may erode the
outer PID's margin down to before its bandwidth is lowered (:func:`design_outer_pid`).
Measured (Table 2, seeds 0-2, fast path): the 30 ms gains at 120 ms of latency, 13 deg in
this model, still reach 0.28 mm (2.4 s, 4.1 %), better than lower-bandwidth gains that keep
21 deg (0.99 mm, 3.2 s)."""


def outer_pid_gains(params: RigParams, omega: float, zeta: float = 0.7, alpha: float = 0.3,
                    filter_n: float = 10.0) -> PIDGains:
    """The outer PID of :func:`design_outer_pid`'s pole placement at bandwidth ``omega``, rad/s.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams()
    >>> d = design_outer_pid(p)
    >>> outer_pid_gains(p, d.omega) == d.gains
    True
    """
    kp, ki, kd, tf = _pid_at(float(omega), ball_gain(params), zeta, alpha, filter_n)
    return PIDGains(kp=float(kp), ki=float(ki), kd=float(kd), tf=float(tf),
                    b=1.0 / (1.0 + 2.0 * zeta * alpha))


def _pid_at(w: float, k: float, zeta: float, alpha: float, filter_n: float):
    kd = (2 * zeta + alpha) * w / k
    kp = (1 + 2 * zeta * alpha) * w * w / k
    ki = alpha * w**3 / k
    return kp, ki, kd, kd / kp / filter_n


def _outer_margin(w: float, k: float, delay: float, zeta: float, alpha: float,
                  filter_n: float) -> float | None:
    kp, ki, kd, tf = _pid_at(w, k, zeta, alpha, filter_n)
    return _phase_margin(lambda s: (kp + ki / s + kd * s / (tf * s + 1)) * k / s**2
                         * np.exp(-s * delay))


def _bandwidth(k: float, delay: float, margin: float, zeta: float, alpha: float,
               filter_n: float) -> float | None:
    """The largest w on the grid whose loop keeps ``margin`` deg of phase with ``delay``:
    the end of the first run of such w from below (past it the margin falls through
    -180 deg and wraps, which is no margin)."""
    best = None
    for w in np.linspace(0.2, 15.0, 297):
        pm = _outer_margin(float(w), k, delay, zeta, alpha, filter_n)
        if pm is not None and pm >= margin:
            best = float(w)
        elif best is not None:
            break
    return best


@functools.lru_cache(maxsize=16)
def design_outer_pid(
    params: RigParams,
    phase_margin_deg: float = 35.0,
    zeta: float = 0.7,
    alpha: float = 0.3,
    filter_n: float = 10.0,
    min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG,
) -> OuterPIDDesign:
    """Outer PID by pole placement on the ball axis ``k / s^2`` (eq. 4, small angle).

    The PID ``kp + ki / s + kd s`` on ``k / s^2`` gives the closed-loop
    polynomial ``s^3 + k kd s^2 + k kp s + k ki``; matching it to
    ``(s + alpha w)(s^2 + 2 zeta w s + w^2)`` gives::

        kd = (2 zeta + alpha) w / k,  kp = (1 + 2 zeta alpha) w^2 / k,  ki = alpha w^3 / k

    The derivative filter is ``tf = (kd / kp) / filter_n`` (the usual N = 10).
    ``w`` is the largest value (searched on a grid) for which the loop
    ``C(jw) k / (jw)^2 exp(-jw L)``, with the filter and the delay L of
    :func:`loop_delay`, keeps the asked phase margin.  The setpoint weight
    ``b = 1 / (1 + 2 zeta alpha)`` puts the setpoint path's zero on the slow
    pole ``-alpha w``, so a setpoint step sees ``w^2 / (s^2 + 2 zeta w s + w^2)``
    (1.5 % overshoot at zeta = 0.8) while load disturbances (friction, level
    offset) still meet the integral action.  Eq. 16 as printed is b = 1, whose
    zeros overshoot by tens of percent: a stated departure.

    Latency: the margin is asked at ``min(latency, REFERENCE_LATENCY)``.  More
    latency than :data:`REFERENCE_LATENCY` keeps that bandwidth while its margin
    with the true delay stays at or above ``min_phase_margin_deg``, and lowers it
    only as far as that floor needs.  Keeping the margin at any latency lowered the
    bandwidth (2.25 -> 1.6 rad/s at 60 ms) and with it the stiffness and the
    integral action that beat static friction: 1.12 mm and 4.6 s on Table 2 at
    60 ms instead of the 0.55 mm and 2.2 s of the 30 ms gains (issue 12).  More
    latency therefore never changes the gains while the floor holds
    (``tests/control/test_tune.py`` runs 30-80 ms).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams()
    >>> d30 = design_outer_pid(p)
    >>> round(d30.omega, 2), round(d30.phase_margin_deg, 1)   # rad/s, deg
    (2.25, 35.2)
    >>> d60 = design_outer_pid(p.with_values({"camera.latency": 0.06}))
    >>> d60.gains == d30.gains, round(d60.phase_margin_deg, 1)   # the margin the delay leaves
    (True, 27.9)
    >>> design_outer_pid(p.with_values({"camera.latency": 0.15})).omega < d30.omega
    True
    """
    k = ball_gain(params)
    delay = loop_delay(params)
    ref = delay - max(0.0, params.camera.latency - REFERENCE_LATENCY)
    w = _bandwidth(k, ref, phase_margin_deg, zeta, alpha, filter_n)
    if w is not None and delay > ref:
        pm = _outer_margin(w, k, delay, zeta, alpha, filter_n)
        if pm is None or pm < min_phase_margin_deg:
            w = _bandwidth(k, delay, min_phase_margin_deg, zeta, alpha, filter_n)
    if w is None:
        raise ControlError("design_outer_pid: no bandwidth meets the phase margin; "
                           "reduce camera latency or the asked margin")
    kp, ki, kd, tf = _pid_at(w, k, zeta, alpha, filter_n)
    pm = _outer_margin(w, k, delay, zeta, alpha, filter_n)
    return OuterPIDDesign(float(w), float(pm if pm is not None else math.nan),
                          PIDGains(kp=float(kp), ki=float(ki), kd=float(kd), tf=float(tf),
                                   b=1.0 / (1.0 + 2.0 * zeta * alpha)))


def _phase_margin(loop) -> float | None:
    """Phase margin (deg) of a loop transfer function given as a callable of s."""
    w = np.logspace(-2, 3, 5000)
    lj = loop(1j * w)
    mag = np.abs(lj)
    idx = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if len(idx) != 1:
        return None
    pm = 180.0 + np.degrees(np.angle(lj[idx[0]]))
    return float((pm + 180.0) % 360.0 - 180.0)


