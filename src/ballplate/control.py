"""Controllers: the paper's cascade PID (eq. 16, Fig. 5) and LQR with integral action.

Structure (paper, section 4 and Fig. 5):

* **inner loop**, per axis, on the encoders at ``rates.inner_hz``: a PID from
  plate-angle reference to motor volts (:func:`design_inner_pid`);
* **outer loop**, per axis, at the camera rate: ball position -> plate-angle
  reference.  Eq. 4 decouples the axes: x is driven by beta (``+g beta``),
  y by alpha with the opposite sign (``-g alpha``).  Outer controllers work
  on "axis tilts" ``u = (u_x, u_y)`` that accelerate the ball toward +x and +y;
  :func:`axis_to_tilt` maps them to ``(alpha, beta) = (-u_y, u_x)``.

Every outer controller has one call order::

    tilt_ref = controller.update(t, estimate, reference)

with ``estimate`` a :class:`ballplate.estimate.Estimate` and ``reference`` a
:class:`ballplate.reference.RefPoint`; the registry :func:`make_controller`
builds one by name ("pid", "lqr", "default").

PID form.  The printed eq. 15 is garbled (integral limits "from 1 to 0" and
"T_d / dt de(t)"); we implement the parallel form of eq. 16,
``G(s) = K_p (1 + 1/(T_i s) + T_d s)``, i.e. ``k_i = K_p / T_i``,
``k_d = K_p T_d``, with three departures that every practical PID makes
(Astrom & Hagglund, *Advanced PID Control*, 2006, ch. 3): the derivative acts
on the measurement (no kick on setpoint steps) through a first-order filter
``k_d s / (1 + T_f s)``; the proportional term acts on ``b r - y`` (setpoint
weight ``b``); and back-calculation anti-windup with output and rate limits.

Gains are derived from the model (pole placement), not hand-picked; see
:func:`design_inner_pid`, :func:`design_outer_pid` and docs/control.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ballplate.dynamics import tilt_accel_gain, tilt_gain
from ballplate.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.estimate import Estimate
    from ballplate.reference import RefPoint


class ControlError(ValueError):
    """Bad controller name or design input; the message says what to fix."""


# ---- models used for design ---------------------------------------------------


def ball_gain(params: RigParams) -> float:
    """Small-angle ball acceleration per rad of tilt, m/s^2/rad: ``g / (1 + I/(m r^2))``.

    Eq. 4 with the (7/5 r_b + h) tilt-acceleration term neglected (it is
    ~2 cm times the tilt acceleration, a small high-frequency correction).
    For the solid ball (I = 2/5 m r^2) this is 5 g / 7
    (``ballplate.dynamics.tilt_gain``).
    """
    return tilt_gain(params)


def axis_to_tilt(u_x: float, u_y: float) -> np.ndarray:
    """Map axis tilts (u_x: +x acceleration, u_y: +y acceleration) to (alpha, beta), rad.

    Eq. 4: x_dd ~ +g beta, y_dd ~ -g alpha, so beta = u_x and alpha = -u_y.
    """
    return np.array([-u_y, u_x])


def tilt_to_axis(tilt: np.ndarray) -> tuple[float, float]:
    """Inverse of :func:`axis_to_tilt`: (alpha, beta) -> (u_x, u_y)."""
    return float(tilt[1]), -float(tilt[0])


@dataclass(frozen=True)
class ServoModel:
    """Plate-angle servo of one axis: tilt(s) / V(s) = gain / (s (tau s + 1)).

    Attributes
    ----------
    gain : float
        Steady tilt rate per volt, rad/s/V.
    tau : float
        Mechanical time constant, s.
    """

    gain: float
    tau: float


def servo_model(params: RigParams, axis: int = 0) -> ServoModel:
    """Linear DC-motor + gearbox + linkage model from volts to plate tilt (one axis).

    Quasi-static armature current (inductance neglected, L/R = 0.07 ms):
    ``J theta_dd = eta_g eta_m K_g k_t (V - K_g k_m theta_d) / R - B theta_d``
    on the crank angle theta, with J the output-shaft inertia plus the plate
    inertia reflected through the linkage (``J_p (d/L)^2``, eq. 1), and
    ``tilt = (d/L) theta`` (eq. 1).  Backlash, dead zone and gravity load are
    left out of the design model (the integral action covers them).

    Parameters
    ----------
    params : RigParams
    axis : int
        0 = X motor (alpha), 1 = Y motor (beta).
    """
    m = params.motor
    ratio = float(params.linkage.ratio[axis])
    eta = m.gear_efficiency * m.motor_efficiency
    k_torque = eta * m.gear_ratio * m.torque_constant / m.resistance  # N m / V
    b_total = m.viscous_friction + k_torque * m.gear_ratio * m.back_emf_constant  # N m s/rad
    j_total = m.inertia + params.plate.inertia * ratio**2
    return ServoModel(gain=ratio * k_torque / b_total, tau=j_total / b_total)


# ---- discrete PID -------------------------------------------------------------


@dataclass(frozen=True)
class PIDGains:
    """Gains of the parallel PID (eq. 16): ``u = kp (b r - y) + ki int(e) - kd D_f(y)``.

    Attributes
    ----------
    kp : float
        Proportional gain K_p (output units per input unit).
    ki : float
        Integral gain K_p / T_i (per s).
    kd : float
        Derivative gain K_p T_d (s).
    tf : float
        Derivative filter time constant T_f, s: ``kd s / (1 + tf s)``.
    b : float
        Setpoint weight on the proportional term (1 = eq. 16 as printed).
    """

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    tf: float = 0.0
    b: float = 1.0

    @classmethod
    def from_paper(cls, Kp: float, Ti: float, Td: float, tf: float = 0.0) -> PIDGains:
        """From eq. 16's K_p, T_i (s), T_d (s): ki = Kp / Ti, kd = Kp Td."""
        return cls(kp=Kp, ki=Kp / Ti if math.isfinite(Ti) and Ti > 0 else 0.0, kd=Kp * Td, tf=tf)


class PID:
    """Discrete PID, one channel, scalar floats (fast in a Python loop).

    Backward-Euler discretisation (Astrom & Hagglund 2006, sec. 3.6)::

        P = kp (b r - y)
        D = tf/(tf+dt) D - kd/(tf+dt) (y - y_prev)     # filtered, on measurement
        v = P + I + D + u_ff
        u = clip(v) to [u_min, u_max] and to +-rate_max*dt around the last u
        I += ki dt (r - y) + dt/tt (u - v)            # back-calculation

    With ``antiwindup="conditional"`` the integrator instead freezes while the
    output saturates in the direction the error pushes.  The first sample after
    :meth:`reset` starts bumplessly: the integrator is set as if the setpoint
    had been at the measurement (so ``b < 1`` gives no jump away from the origin).

    Parameters
    ----------
    gains : PIDGains
    dt : float
        Sample period, s.
    u_min, u_max : float
        Output limits (output units).
    rate_max : float
        Output rate limit, output units per s (inf: none).
    tt : float or None
        Back-calculation tracking time constant, s; default ``sqrt(Ti Td)``
        (or ``Ti`` without derivative), the rule of Astrom & Hagglund.
    antiwindup : {"back_calculation", "conditional"}
    """

    def __init__(
        self,
        gains: PIDGains,
        dt: float,
        u_min: float = -math.inf,
        u_max: float = math.inf,
        rate_max: float = math.inf,
        tt: float | None = None,
        antiwindup: str = "back_calculation",
    ) -> None:
        if dt <= 0:
            raise ControlError(f"PID: dt must be positive, got {dt}")
        if antiwindup not in ("back_calculation", "conditional"):
            raise ControlError(f"PID: antiwindup must be back_calculation or conditional, "
                               f"got {antiwindup!r}")
        if u_min >= u_max:
            raise ControlError(f"PID: u_min {u_min} must be below u_max {u_max}")
        self.dt = float(dt)
        self.u_min = float(u_min)
        self.u_max = float(u_max)
        self.rate_max = float(rate_max)
        self.antiwindup = antiwindup
        self._tt_user = tt
        self.gains = gains
        self._set_derived()
        self.reset()

    def _set_derived(self) -> None:
        g = self.gains
        if self._tt_user is not None:
            self.tt = float(self._tt_user)
        elif g.ki > 0 and g.kd > 0 and g.kp > 0:
            self.tt = math.sqrt((g.kp / g.ki) * (g.kd / g.kp))
        elif g.ki > 0 and g.kp > 0:
            self.tt = g.kp / g.ki
        else:
            self.tt = math.inf

    def reset(self, u: float = 0.0, y: float | None = None) -> None:
        """Clear the integrator and filter; the next output continues bumplessly from ``u``.

        ``y`` is the previous measurement, if known (for the derivative's first difference).
        """
        self.integral = 0.0
        self.dterm = 0.0
        self.u = float(u)
        self._y_prev = y
        self._r_prev = None
        self._fresh = True

    def set_gains(self, gains: PIDGains) -> None:
        """Change gains without a bump: the integrator absorbs the jump (Astrom & Hagglund 3.5)."""
        if self._y_prev is not None and self._r_prev is not None:
            r, y, old_g = self._r_prev, self._y_prev, self.gains
            new_d = self.dterm * (gains.kd / old_g.kd) if old_g.kd else 0.0
            before = old_g.kp * (old_g.b * r - y) + self.dterm
            after = gains.kp * (gains.b * r - y) + new_d
            self.integral += before - after
            self.dterm = new_d
        self.gains = gains
        self._set_derived()

    def update(self, r: float, y: float, u_ff: float = 0.0) -> float:
        """One sample: setpoint ``r``, measurement ``y``, feedforward ``u_ff``; returns u."""
        g = self.gains
        dt = self.dt
        if self._fresh:
            # bumpless start: as if the setpoint had been at the measurement, the output
            # continues from self.u (with b != 1, kp (b r - y) is not zero at r = y)
            if self._y_prev is None:
                self._y_prev = y
            self.integral = self.u - g.kp * (g.b - 1.0) * y
            self._fresh = False
        e = r - y
        p = g.kp * (g.b * r - y)
        if g.kd != 0.0:
            den = g.tf + dt
            self.dterm = (g.tf / den) * self.dterm - (g.kd / den) * (y - self._y_prev)
        v = p + self.integral + self.dterm + u_ff
        u = v
        if math.isfinite(self.rate_max):
            du = self.rate_max * dt
            u = min(max(u, self.u - du), self.u + du)
        u = min(max(u, self.u_min), self.u_max)
        if self.antiwindup == "back_calculation":
            self.integral += g.ki * dt * e
            if math.isfinite(self.tt):
                self.integral += (dt / self.tt) * (u - v)
        else:  # conditional integration: freeze while saturated and e pushes further
            if not ((u < v and e > 0) or (u > v and e < 0)):
                self.integral += g.ki * dt * e
        self.u = u
        self._y_prev = y
        self._r_prev = r
        return u


# ---- design -------------------------------------------------------------------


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


def make_inner_pids(params: RigParams, design: InnerDesign | None = None) -> list[PID]:
    """Two inner PIDs (alpha, beta) on the plate angle, at ``params.inner_dt``, volt-limited.

    Input: tilt reference and encoder-measured tilt, rad; output: motor volts.
    """
    design = design or design_inner_pid(params)
    vmax = params.motor.voltage_limit
    return [PID(g, params.inner_dt, -vmax, vmax) for g in design.gains]


def make_crank_pids(params: RigParams, design: InnerDesign | None = None) -> list[PID]:
    """The same inner loops acting on the crank (encoder shaft) angle, as a motor board does.

    Eq. 1: tilt = (d/L) theta, so the gains on the crank angle are the plate-angle
    gains times d/L; the reference is the crank angle of the tilt reference
    (``ballplate.dynamics.crank_from_tilt``, the exact linkage).
    """
    from dataclasses import replace

    design = design or design_inner_pid(params)
    crank = tuple(replace(g, kp=g.kp * r, ki=g.ki * r, kd=g.kd * r)
                  for g, r in zip(design.gains, params.linkage.ratio, strict=True))
    return make_inner_pids(params, replace(design, gains=crank))


@functools.lru_cache(maxsize=16)
def inner_time_constant(params: RigParams, design: InnerDesign | None = None) -> float:
    """Equivalent first-order time constant of the closed inner loop, s.

    The 63 % rise time of the continuous closed-loop step response (servo
    model + inner PID), computed with python-control; outer designs use it to
    model the inner loop as ``1 / (tau_i s + 1)``.
    """
    import control as ct

    design = design or design_inner_pid(params)
    sm = servo_model(params, 0)
    g = design.gains[0]
    s = ct.tf("s")
    plant = sm.gain / (s * (sm.tau * s + 1))
    # 2-DOF PID: u = kp (b r - y) + ki/s (r - y) - kd s/(tf s+1) y
    c_y = g.kp + g.ki / s + g.kd * s / (g.tf * s + 1)
    c_r = g.kp * g.b + g.ki / s
    closed = ct.minreal(c_r * plant / (1 + c_y * plant), verbose=False)
    t = np.linspace(0, 10.0 / design.omega * 10, 4000)
    resp = ct.step_response(closed, t)
    y = np.asarray(resp.outputs).ravel()
    return float(t[np.argmax(y >= 1.0 - math.exp(-1.0))])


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


@functools.lru_cache(maxsize=16)
def design_outer_pid(
    params: RigParams,
    phase_margin_deg: float = 35.0,
    zeta: float = 0.7,
    alpha: float = 0.3,
    filter_n: float = 10.0,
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
    """
    k = ball_gain(params)
    delay = loop_delay(params)
    best = None
    for w in np.linspace(0.2, 15.0, 297):
        kd = (2 * zeta + alpha) * w / k
        kp = (1 + 2 * zeta * alpha) * w * w / k
        ki = alpha * w**3 / k
        tf = kd / kp / filter_n
        pm = _phase_margin(lambda s, kp=kp, ki=ki, kd=kd, tf=tf: (
            (kp + ki / s + kd * s / (tf * s + 1)) * k / s**2 * np.exp(-s * delay)))
        if pm is not None and pm >= phase_margin_deg:
            best = (w, pm, kp, ki, kd, tf)
    if best is None:
        raise ControlError("design_outer_pid: no bandwidth meets the phase margin; "
                           "reduce camera latency or the asked margin")
    w, pm, kp, ki, kd, tf = best
    return OuterPIDDesign(float(w), float(pm),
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


# ---- outer controllers ---------------------------------------------------------


class Controller(Protocol):
    """An outer controller: ``update(t, estimate, reference) -> tilt_ref (alpha, beta)``."""

    name: str
    step_smooth_time: float

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        """Plate-angle reference (alpha, beta), rad."""
        ...

    def reset(self) -> None:
        """Clear integrators and filters (ball lost, new run)."""
        ...


class CascadePID:
    """The paper's outer loop: one PID per axis from the camera position to a plate angle.

    Eq. 16 per axis, gains from :func:`design_outer_pid`; x drives beta and y
    drives alpha with eq. 4's sign (:func:`axis_to_tilt`).  Like the paper it
    acts on the measured position (the latest located ball position); when a
    frame gives no measurement it uses the estimator's prediction.  No
    feedforward (the paper's step reference is raw: ``step_smooth_time = 0``).

    Parameters
    ----------
    params : RigParams
    design : OuterPIDDesign, optional
        Default: :func:`design_outer_pid`.
    gains : tuple of PIDGains, optional
        Per-axis gains (x, y) replacing the design's (rig-file overrides,
        :class:`GainOverrides`); default the design's on both axes.
    """

    name = "pid"
    step_smooth_time = 0.0

    def __init__(self, params: RigParams, design: OuterPIDDesign | None = None,
                 gains: tuple[PIDGains, PIDGains] | None = None) -> None:
        self.params = params
        self.design = design or design_outer_pid(params)
        self.gains = gains if gains is not None else (self.design.gains, self.design.gains)
        lim = params.limits.tilt_command_max
        dt = params.camera.period
        self.pids = [
            PID(g, dt, -lim, lim, rate_max=params.limits.tilt_rate_max) for g in self.gains
        ]

    def reset(self) -> None:
        for p in self.pids:
            p.reset()

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        y = estimate.measured if estimate.fresh else estimate.position
        r = reference.position
        ux = self.pids[0].update(float(r[0]), float(y[0]))
        uy = self.pids[1].update(float(r[1]), float(y[1]))
        return axis_to_tilt(ux, uy)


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


def axis_design_model(params: RigParams, dt: float, tau_inner: float) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """Discrete (ZOH at ``dt``) per-axis model for the LQR, state [e_p, e_v, theta, z].

    Continuous model: ``p_dd = k theta`` (eq. 4, small angle, the
    (7/5 r + h) term neglected), the closed inner loop as a first-order lag
    ``theta_d = (u - theta) / tau_inner`` from the tilt reference u, and
    ``z_d = p`` the integral of the position error.  Discretised exactly with
    ``scipy.signal.cont2discrete``.
    """
    from scipy.signal import cont2discrete

    k = ball_gain(params)
    Ac = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, k, 0.0],
        [0.0, 0.0, -1.0 / tau_inner, 0.0],
        [1.0, 0.0, 0.0, 0.0],
    ])
    Bc = np.array([[0.0], [0.0], [1.0 / tau_inner], [0.0]])
    Ad, Bd, *_ = cont2discrete((Ac, Bc, np.eye(4), np.zeros((4, 1))), dt, method="zoh")
    return Ad, Bd


@functools.lru_cache(maxsize=16)
def design_lqr(params: RigParams, weights: LQRWeights | None = None) -> LQRDesign:
    """Per-axis discrete LQR (python-control ``dlqr``) on :func:`axis_design_model`.

    Weights by Bryson's rule, ``Q = diag(1/s_i^2)``, ``R = 1/s_u^2`` with the
    scales in :class:`LQRWeights`.
    """
    import control as ct

    w = weights or LQRWeights()
    dt = params.camera.period
    tau_i = inner_time_constant(params)
    A, B = axis_design_model(params, dt, tau_i)
    Q = np.diag([1 / w.pos**2, 1 / w.vel**2, 1 / w.tilt**2, 1 / w.integral**2])
    R = np.array([[1 / w.input**2]])
    K, P, _ = ct.dlqr(A, B, Q, R)
    return LQRDesign(A, B, Q, R, np.asarray(K), np.asarray(P), dt, tau_i)


class LQRController:
    """LQR with integral action and acceleration feedforward, per axis.

    ``u = u_ff - K [s - s_r, v - v_r, theta - u_ff, z]`` with
    ``u_ff = a_r / k`` (the tilt that gives the reference's acceleration,
    eq. 4) and ``z`` the integral of ``p - p_r`` (frozen while the output
    saturates: conditional anti-windup).  ``s = p + c theta`` is the shifted
    position of eq. 4 (``s_dd = k theta`` exactly, see ``ballplate.estimate``),
    ``s_r = p_r + c u_ff``; feeding back s rather than p keeps eq. 4's
    right-half-plane zero at ``sqrt(k / c)`` ~ 19 rad/s out of the loop.
    The state comes from the Kalman
    estimate predicted to the time the command acts (latency compensated);
    theta is the encoder-measured tilt.  Steps are smoothed (minimum jerk over
    ``step_smooth_time``) so feedforward can do most of the work.
    """

    name = "lqr"
    step_smooth_time = 1.0

    def __init__(self, params: RigParams, design: LQRDesign | None = None) -> None:
        self.params = params
        self.design = design or design_lqr(params)
        self.K = self.design.K.ravel().copy()
        self.k = ball_gain(params)
        self.c = tilt_accel_gain(params)
        self.lim = params.limits.tilt_command_max
        self.rate = params.limits.tilt_rate_max * params.camera.period
        self.reset()

    def reset(self) -> None:
        self.z = [0.0, 0.0]
        self.u = [0.0, 0.0]

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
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
            if u == v or (u < v) == (ep > 0):  # conditional integration
                self.z[i] += dt * ep
            self.u[i] = u
            out[i] = u
        return axis_to_tilt(out[0], out[1])


CONTROLLERS = {"pid": CascadePID, "lqr": LQRController}
DEFAULT_CONTROLLER = "lqr"
"""The best controller we have (LQR + Kalman latency compensation + feedforward)."""


# ---- gain overrides (rig file [controller.pid], [controller.inner], [controller.lqr]) --------

PID_GAIN_KEYS = ("kp", "ki", "kd", "tf", "b")
"""Keys of a PID gain table: :class:`PIDGains` fields (SI)."""
LQR_WEIGHT_KEYS = ("pos", "vel", "tilt", "integral", "input")
"""Keys of the LQR weight table: :class:`LQRWeights` fields (SI)."""
GAIN_TABLES = {"pid": PID_GAIN_KEYS, "inner": PID_GAIN_KEYS, "lqr": LQR_WEIGHT_KEYS}
"""Override tables and their keys: outer PID per axis (x, y), inner PID per axis
(alpha, beta), LQR Bryson scales."""


@dataclass(frozen=True)
class GainOverrides:
    """Gains that replace the model-derived ones (SI); what is not given keeps its design value.

    Attributes
    ----------
    pid : tuple of (str, (float, float))
        Outer PID of the cascade (controller "pid", eq. 16), per axis (x, y):
        ``kp`` rad/m, ``ki`` rad/(m s), ``kd`` rad s/m, ``tf`` s, ``b`` (-).
    inner : tuple of (str, (float, float))
        Inner plate-angle PID per axis (alpha, beta), on the plate angle:
        ``kp`` V/rad, ``ki`` V/(rad s), ``kd`` V s/rad, ``tf`` s, ``b`` (-).
        Used by the simulator and sent to the board (emulated or real) with the
        GAINS message of protocol revision 1.1; a board without that capability
        keeps its firmware's gains and the host warns (docs/protocol.md).
    lqr : tuple of (str, float)
        Bryson scales of :class:`LQRWeights` (controller "lqr", the default):
        ``pos`` m, ``vel`` m/s, ``tilt`` rad, ``integral`` m s, ``input`` rad.

    Tuples of pairs (not dicts) keep it frozen and hashable.
    """

    pid: tuple[tuple[str, tuple[float, float]], ...] = ()
    inner: tuple[tuple[str, tuple[float, float]], ...] = ()
    lqr: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_dict(cls, data: dict, source: str = "<gains>",
                  prefix: str = "controller.") -> GainOverrides:
        """Check and build from ``{"pid": {...}, "inner": {...}, "lqr": {...}}`` (SI).

        A PID value is a number (both axes) or a list of two; an LQR value a number.

        Raises
        ------
        ControlError
            One line naming ``source`` and the key (``controller.pid.kq``) for an
            unknown table or key, or a value that is not a finite number (kp, ki,
            kd, tf, b >= 0; LQR scales > 0).
        """
        out: dict[str, tuple] = {}
        for table, body in data.items():
            if table not in GAIN_TABLES:
                raise ControlError(f"{source}: unknown gain table '{prefix}{table}' "
                                   f"(known: {', '.join(GAIN_TABLES)})")
            if not isinstance(body, dict):
                raise ControlError(f"{source}: '{prefix}{table}' must be a table "
                                   f"[{prefix}{table}]")
            items = []
            for key, value in body.items():
                full = f"{prefix}{table}.{key}"
                if key not in GAIN_TABLES[table]:
                    raise ControlError(f"{source}: unknown key '{full}' "
                                       f"(known: {', '.join(GAIN_TABLES[table])})")
                items.append((key, _gain_value(source, full, value, per_axis=table != "lqr")))
            out[table] = tuple(items)
        return cls(**out)

    def to_dict(self) -> dict[str, dict]:
        """Plain nested dict (lists for the per-axis pairs), for config.toml."""
        return {name: {k: list(v) if isinstance(v, tuple) else v for k, v in getattr(self, name)}
                for name in GAIN_TABLES if getattr(self, name)}

    def outer_pid(self, params: RigParams) -> tuple[PIDGains, PIDGains]:
        """Outer PID gains per axis (x, y): :func:`design_outer_pid`'s, overridden."""
        return _override_pair((design_outer_pid(params).gains,) * 2, self.pid)

    def inner_design(self, params: RigParams) -> InnerDesign:
        """:func:`design_inner_pid`'s design with the inner gains overridden."""
        d = design_inner_pid(params)
        return InnerDesign(d.omega, d.zeta, d.alpha, _override_pair(d.gains, self.inner))

    def lqr_weights(self) -> LQRWeights:
        """:class:`LQRWeights` with the given scales replaced."""
        return LQRWeights(**dict(self.lqr))


def _gain_value(source: str, key: str, value, per_axis: bool):
    def number(v) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

    if per_axis:
        vals = [value, value] if number(value) else value
        if not (isinstance(vals, list) and len(vals) == 2 and all(number(v) for v in vals)
                and min(vals) >= 0):
            raise ControlError(f"{source}: '{key}' must be a number >= 0 or a list of two "
                               f"(one per axis), got {value!r}")
        return (float(vals[0]), float(vals[1]))
    if not (number(value) and value > 0):
        raise ControlError(f"{source}: '{key}' must be a positive number, got {value!r}")
    return float(value)


def _override_pair(base: tuple[PIDGains, PIDGains],
                   items: tuple[tuple[str, tuple[float, float]], ...]) -> tuple[PIDGains,
                                                                             PIDGains]:
    from dataclasses import replace

    if not items:
        return base[0], base[1]
    return (replace(base[0], **{k: v[0] for k, v in items}),
            replace(base[1], **{k: v[1] for k, v in items}))


def controller_names() -> list[str]:
    """Names accepted by :func:`make_controller`."""
    return ["default", *CONTROLLERS]


def make_controller(name: str, params: RigParams,
                    gains: GainOverrides | None = None) -> Controller:
    """Build an outer controller by name: "pid" (paper), "lqr", or "default".

    Parameters
    ----------
    name : str
    params : RigParams
        The model every gain is derived from.
    gains : GainOverrides, optional
        Replace some of the derived gains (the rig file's ``[controller.pid]``,
        ``[controller.lqr]``); the tables of other controllers are ignored.

    Raises
    ------
    ControlError
        For an unknown name, listing the known ones.
    """
    key = DEFAULT_CONTROLLER if name == "default" else name
    if key not in CONTROLLERS:
        raise ControlError(f"unknown controller '{name}' (known: {', '.join(controller_names())})")
    if gains is None:
        return CONTROLLERS[key](params)
    if key == "pid":
        return CascadePID(params, gains=gains.outer_pid(params))
    if key == "lqr":
        return LQRController(params, design_lqr(params, gains.lqr_weights()))
    return CONTROLLERS[key](params)  # pragma: no cover - a controller without overrides


def resolve_name(name: str) -> str:
    """The registry key a name stands for ("default" -> the default controller)."""
    return DEFAULT_CONTROLLER if name == "default" else name


__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLER",
    "CascadePID",
    "ControlError",
    "Controller",
    "GAIN_TABLES",
    "GainOverrides",
    "InnerDesign",
    "LQRController",
    "LQRDesign",
    "LQRWeights",
    "OuterPIDDesign",
    "PID",
    "PIDGains",
    "ServoModel",
    "axis_design_model",
    "axis_to_tilt",
    "ball_gain",
    "controller_names",
    "design_inner_pid",
    "design_lqr",
    "design_outer_pid",
    "inner_time_constant",
    "loop_delay",
    "make_controller",
    "make_crank_pids",
    "make_inner_pids",
    "resolve_name",
    "servo_model",
    "tilt_to_axis",
]
