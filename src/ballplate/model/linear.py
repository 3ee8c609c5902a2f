"""One linearisation of the plant, and every linear model derived from it.

:func:`linearize` is the Jacobian of :func:`ballplate.model.plant.plant_rhs` at
the level equilibrium (plate level, ball at rest, crank angles zero, gearboxes in
contact, no voltage), in closed form.  It is the chain of three blocks:

* motor and gearbox, per axis (docs/model.md, section 6):
  ``J theta_dd = k_t V - k_b theta_dot`` with ``J = J_eq + J_p (d/L)^2``,
  ``k_t = eta_g eta_m K_g k_t / R_m`` (N m/V), ``k_b = B_eq + k_t K_g k_m`` (N m s/rad);
* linkage, eq. 1: ``tilt = (d/L) theta``;
* ball, eq. 4: ``x_dd = k beta - c beta_dd``, ``y_dd = -k alpha + c alpha_dd`` with
  ``k = g / (1 + I/(m r^2))`` and ``c = ((1 + k) r + h) / (1 + k)``, ``k = I/(m r^2)``.

``tests/model/test_linear.py`` checks the assembled ``A, B`` against a
finite-difference Jacobian of ``plant_rhs`` and python-control's ``linearize``
of :func:`ballplate.model.plant.as_iosys`.  The imperfections are not in it (the
dead zone, backlash, static friction and encoder counts are not differentiable
at the equilibrium; rolling resistance and the level offset are left to the
integral actions of the controllers): it is the linearisation of
``params.ideal()``.

Every linear model the package uses reads its coefficients from it:

* :func:`linear_model`, :func:`axis_model`: eq. 4 with the plate's angular
  accelerations as inputs, and :func:`ball_gain`;
* :func:`servo_model`: plate angle from motor voltage, for the inner PID design;
* :func:`estimator_model`: one axis of eq. 4 in the shifted position
  ``s = p + c u``, a double integrator of the axis tilt, for the Kalman filter;
* :func:`axis_design_model`: that double integrator with the closed inner loop
  and an integrator, discretised, for the LQR.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ballplate.model.plant import INPUT_NAMES, STATE_NAMES

if TYPE_CHECKING:
    from ballplate.model.params import RigParams

_I = {name: i for i, name in enumerate(STATE_NAMES)}


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PlantLinearization:
    """The plant linearised at the level equilibrium: its blocks and the assembled model.

    Attributes
    ----------
    tilt_gain : float
        Ball acceleration per radian of tilt, ``g / (1 + I/(m r^2))``, m/s^2/rad (eq. 4;
        5/7 g for the solid ball).
    tilt_accel_gain : float
        Ball acceleration per rad/s^2 of plate angular acceleration,
        ``((1 + k) r + h) / (1 + k)``, m (eq. 4's ``(7/5 r_b + h) / (7/5)``).
    linkage_ratio : tuple of float
        ``d / L`` per axis, rad of tilt per rad of crank (eq. 1).
    inertia : tuple of float
        ``J_eq + J_p (d/L)^2`` per axis, kg m^2: the crank-side inertia at level.
    torque_gain : float
        ``eta_g eta_m K_g k_t / R_m``, N m/V: stall torque per volt at the crank.
    damping : float
        ``B_eq + eta_g eta_m K_g^2 k_t k_m / R_m``, N m s/rad: viscous and back-emf damping.
    A : numpy.ndarray, (13, 13)
        ``d plant_rhs / dx`` over :data:`ballplate.model.plant.STATE_NAMES` (read-only).
    B : numpy.ndarray, (13, 2)
        ``d plant_rhs / du`` over :data:`ballplate.model.plant.INPUT_NAMES` (read-only).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> lin = linearize(RigParams())
    >>> i, j = lin.states.index("vx"), lin.states.index("crank1")
    >>> round(float(lin.A[i, j]), 3)  # x_dd per rad of crank 1: 5/7 g d/L (eq. 4 and eq. 1)
    1.645
    """

    tilt_gain: float
    tilt_accel_gain: float
    linkage_ratio: tuple[float, float]
    inertia: tuple[float, float]
    torque_gain: float
    damping: float
    A: np.ndarray
    B: np.ndarray
    states = STATE_NAMES
    inputs = INPUT_NAMES

    def ss(self) -> tuple[np.ndarray, np.ndarray]:
        """Writable copies ``(A, B)`` of the full model.

        Examples
        --------
        >>> from ballplate import RigParams
        >>> A, B = linearize(RigParams()).ss()
        >>> A.shape, B.shape
        ((13, 13), (13, 2))
        """
        return self.A.copy(), self.B.copy()


@functools.lru_cache(maxsize=16)
def linearize(params: RigParams) -> PlantLinearization:
    """The Jacobian of :func:`~ballplate.model.plant.plant_rhs` at the level equilibrium.

    Closed form, from the three blocks of the module docstring; the ball's
    block holds at any ball position on the level plate (the terms that depend
    on the position are second order).  The motor side of each gearbox moves
    with its crank, so ``d(crank_rate)/dt`` depends on ``motor_rate`` (the
    back-emf acts at the motor side), as in ``plant_rhs``.

    Parameters
    ----------
    params : RigParams
        The rig; its imperfections are ignored (module docstring).

    Returns
    -------
    PlantLinearization
        Cached per ``params``; its arrays are read-only.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> lin = linearize(RigParams())
    >>> round(lin.tilt_gain, 3), round(lin.tilt_accel_gain * 1e3, 1)  # m/s^2/rad, mm
    (7.007, 19.8)
    >>> round(lin.damping / lin.inertia[0], 1)  # 1 / mechanical time constant, 1/s
    32.5
    """
    m = params.motor
    k = params.ball.inertia_ratio
    tilt_gain = params.g / (1.0 + k)
    tilt_accel_gain = ((1.0 + k) * params.ball.radius + params.plate.surface_offset) / (1.0 + k)
    ratio = tuple(float(r) for r in params.linkage.ratio)
    eta = m.gear_efficiency * m.motor_efficiency
    torque_gain = eta * m.gear_ratio * m.torque_constant / m.resistance
    damping = m.viscous_friction + torque_gain * m.gear_ratio * m.back_emf_constant
    inertia = tuple(m.inertia + params.plate.inertia * r**2 for r in ratio)

    A = np.zeros((13, 13))
    B = np.zeros((13, 2))
    A[_I["x"], _I["vx"]] = A[_I["y"], _I["vy"]] = 1.0
    for a in (0, 1):
        tm, wm, tc, wc = (_I[f"{n}{a}"] for n in ("motor", "motor_rate", "crank", "crank_rate"))
        A[tm, wm] = A[tc, wc] = 1.0
        A[wm, wm] = A[wc, wm] = -damping / inertia[a]
        B[wm, a] = B[wc, a] = torque_gain / inertia[a]
    # ball (eq. 4): (x_dd, y_dd) = G tilt + H tilt_dd, tilt = N theta (eq. 1), and the
    # tilt acceleration N theta_dd is N times the crank-rate rows
    G = np.array([[0.0, tilt_gain], [-tilt_gain, 0.0]])
    H = np.array([[0.0, -tilt_accel_gain], [tilt_accel_gain, 0.0]])
    N = np.diag(ratio)
    crank = [_I["crank0"], _I["crank1"]]
    crank_rate = [_I["crank_rate0"], _I["crank_rate1"]]
    acc = [_I["vx"], _I["vy"]]
    A[acc, :] = H @ N @ A[crank_rate, :]
    A[np.ix_(acc, crank)] += G @ N
    B[acc, :] = H @ N @ B[crank_rate, :]
    return PlantLinearization(tilt_gain, tilt_accel_gain, ratio, inertia, torque_gain, damping,
                              _frozen(A), _frozen(B))


# ---- eq. 4 -----------------------------------------------------------------------------
def ball_gain(params: RigParams) -> float:
    """Small-angle ball acceleration per rad of tilt, m/s^2/rad: ``g / (1 + I/(m r^2))``.

    Eq. 4's tilt coefficient (:attr:`PlantLinearization.tilt_gain`): 5 g / 7 for the
    solid ball.  The outer designs use it with eq. 4's ``(7/5 r_b + h)``
    tilt-acceleration term neglected (about 2 cm times the tilt acceleration, a
    small high-frequency correction) or, exactly, in the shifted position of
    :func:`estimator_model`.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> round(ball_gain(RigParams()), 4)
    7.0071
    """
    return linearize(params).tilt_gain


def linear_model(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4 as a state-space model with the plate's angular accelerations as input.

    State ``[x, x_dot, y, y_dot, alpha, alpha_dot, beta, beta_dot]`` (m, m/s, rad,
    rad/s), input ``[alpha_ddot, beta_ddot]`` (rad/s^2), so that eq. 4's
    ``(7/5 r_b + h)`` term appears in ``B``::

        7/5 x_dd + (7/5 r_b + h) beta_dd = g beta,   7/5 y_dd - (7/5 r_b + h) alpha_dd = -g alpha

    The ball block of :func:`linearize` (the Jacobian of
    :func:`ballplate.model.plant.ball_rhs` at rest, tested) with each tilt a
    double integrator of its acceleration.

    Parameters
    ----------
    params : RigParams

    Returns
    -------
    A : numpy.ndarray, (8, 8)
    B : numpy.ndarray, (8, 2)

    Examples
    --------
    >>> from ballplate import RigParams
    >>> A, B = linear_model(RigParams())
    >>> round(float(A[1, 6]), 3), round(float(B[1, 1]), 4)  # x_dd per beta, per beta_dd
    (7.007, -0.0198)
    """
    lin = linearize(params)
    kg = lin.tilt_gain
    ka = lin.tilt_accel_gain
    A = np.zeros((8, 8))
    B = np.zeros((8, 2))
    A[0, 1] = A[2, 3] = A[4, 5] = A[6, 7] = 1.0
    A[1, 6] = kg  # x_dd = g/(1+k) beta ...
    B[1, 1] = -ka  # ... - ((1+k) r + h)/(1+k) beta_dd
    A[3, 4] = -kg  # y_dd = -g/(1+k) alpha ...
    B[3, 0] = ka  # ... + ((1+k) r + h)/(1+k) alpha_dd
    B[5, 0] = 1.0
    B[7, 1] = 1.0
    return A, B


def axis_model(params: RigParams, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """One decoupled axis of eq. 4 (a block of :func:`linear_model`).

    Parameters
    ----------
    params : RigParams
    axis : {"x", "y"}
        ``"x"``: state ``[x, x_dot, beta, beta_dot]``, input ``beta_ddot``;
        ``"y"``: state ``[y, y_dot, alpha, alpha_dot]``, input ``alpha_ddot``
        (with eq. 4's sign: alpha > 0 accelerates the ball toward -y).

    Returns
    -------
    A : numpy.ndarray, (4, 4)
    B : numpy.ndarray, (4, 1)

    Examples
    --------
    >>> from ballplate import RigParams
    >>> A, B = axis_model(RigParams(), "y")
    >>> round(float(A[1, 2]), 3)  # y_dd per rad of alpha (eq. 4's sign)
    -7.007
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    A8, B8 = linear_model(params)
    idx, inp = ([0, 1, 6, 7], 1) if axis == "x" else ([2, 3, 4, 5], 0)
    return A8[np.ix_(idx, idx)], B8[np.ix_(idx, [inp])]


# ---- the inner loop's plant ----------------------------------------------------------
@dataclass(frozen=True)
class ServoModel:
    """Plate-angle servo of one axis: tilt(s) / V(s) = gain / (s (tau s + 1)).

    Attributes
    ----------
    gain : float
        Steady tilt rate per volt, rad/s/V.
    tau : float
        Mechanical time constant, s.

    Examples
    --------
    >>> import control as ct
    >>> m = ServoModel(gain=0.36, tau=0.031)
    >>> s = ct.tf("s")
    >>> g = m.gain / (s * (m.tau * s + 1))  # tilt(s) / V(s)
    >>> [round(float(abs(p)), 1) for p in sorted(ct.poles(g), key=abs)]
    [0.0, 32.3]
    """

    gain: float
    tau: float

    def ss(self) -> tuple[np.ndarray, np.ndarray]:
        """State space ``(A, B)``: state ``[tilt, tilt_rate]`` (rad, rad/s), input V.

        Examples
        --------
        >>> A, B = ServoModel(gain=0.36, tau=0.031).ss()
        >>> round(float(-A[1, 1]), 1), round(float(B[1, 0]), 2)
        (32.3, 11.61)
        """
        A = np.array([[0.0, 1.0], [0.0, -1.0 / self.tau]])
        B = np.array([[0.0], [self.gain / self.tau]])
        return A, B


def servo_model(params: RigParams, axis: int = 0) -> ServoModel:
    """Linear DC-motor + gearbox + linkage model from volts to plate tilt (one axis).

    The motor block of :func:`linearize` (quasi-static armature current,
    inductance neglected, L/R = 0.07 ms): ``J theta_dd = k_t V - k_b theta_dot`` on
    the crank angle, ``J`` the output-shaft inertia plus the plate inertia
    reflected through the linkage (``J_p (d/L)^2``, eq. 1), and ``tilt = (d/L)
    theta`` (eq. 1): ``gain = (d/L) k_t / k_b``, ``tau = J / k_b``.  Backlash,
    dead zone and gravity load are left out of the design model (the integral
    action covers them).

    Parameters
    ----------
    params : RigParams
    axis : int
        0 = X motor (alpha), 1 = Y motor (beta).

    Returns
    -------
    ServoModel

    Examples
    --------
    >>> from ballplate import RigParams
    >>> s = servo_model(RigParams())
    >>> round(s.gain, 3), round(s.tau * 1e3, 1)  # rad/s/V, ms
    (0.359, 30.7)
    """
    lin = linearize(params)
    ratio = lin.linkage_ratio[axis]
    return ServoModel(gain=ratio * lin.torque_gain / lin.damping,
                      tau=lin.inertia[axis] / lin.damping)


# ---- the outer loop's plant ----------------------------------------------------------
@dataclass(frozen=True)
class EstimatorModel:
    """One axis of eq. 4 in the shifted position ``s = p + c u``: ``s_dd = k u``.

    ``u`` is the axis tilt (``u_x = beta``, ``u_y = -alpha``, eq. 4's signs) and
    ``p`` the ball position on that axis; with the shift, eq. 4's
    ``(7/5 r_b + h)`` term needs no differentiated tilt, and the model is a
    double integrator.

    Attributes
    ----------
    gain : float
        ``k``, m/s^2/rad (:attr:`PlantLinearization.tilt_gain`).
    shift : float
        ``c``, m (:attr:`PlantLinearization.tilt_accel_gain`).
    A : numpy.ndarray, (2, 2)
        State ``[s, s_dot]`` (m, m/s).
    B : numpy.ndarray, (2, 1)
        Input ``u``, rad.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> m = estimator_model(RigParams())
    >>> (m.A @ [0.0, 0.1] + m.B[:, 0] * 0.01).round(4).tolist()  # (s_dot, s_dd) at 10 mrad
    [0.1, 0.0701]
    """

    gain: float
    shift: float
    A: np.ndarray
    B: np.ndarray


def estimator_model(params: RigParams) -> EstimatorModel:
    """The Kalman filter's model: one axis of eq. 4 as a double integrator of the tilt.

    From :func:`axis_model` (``"x"``: ``x_dd = k beta - c beta_dd``): the shifted
    position ``s = x + c beta`` obeys ``s_dd = k beta`` exactly; the ``"y"`` axis
    is the same in the axis tilt ``u_y = -alpha``.

    Parameters
    ----------
    params : RigParams

    Returns
    -------
    EstimatorModel

    Examples
    --------
    >>> from ballplate import RigParams
    >>> m = estimator_model(RigParams())
    >>> round(m.gain, 3), round(m.shift * 1e3, 1), m.A.tolist()
    (7.007, 19.8, [[0.0, 1.0], [0.0, 0.0]])
    """
    A4, B4 = axis_model(params, "x")
    k = float(A4[1, 2])
    c = -float(B4[1, 0])
    return EstimatorModel(gain=k, shift=c, A=A4[0:2, 0:2].copy(), B=np.array([[0.0], [k]]))


def axis_design_model(params: RigParams, dt: float, tau_inner: float) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """Discrete (ZOH at ``dt``) per-axis model for the LQR, state [e_s, e_v, theta, z].

    Continuous model: :func:`estimator_model`'s ``s_dd = k theta`` (eq. 4 in the
    shifted position, exact; the LQR feeds back the shifted position), the
    closed inner loop as a first-order lag ``theta_d = (u - theta) / tau_inner``
    from the tilt reference u, and ``z_d = s`` the integral of the position
    error.  Discretised exactly (zero-order hold): the upper rows of
    ``expm(dt [[Ac, Bc], [0, 0]])``, what ``scipy.signal.cont2discrete(...,
    method="zoh")`` computes (scipy.linalg only: scipy.signal takes ~1 s to import).

    Parameters
    ----------
    params : RigParams
    dt : float
        Sample period (the camera's), s.
    tau_inner : float
        Equivalent time constant of the closed inner loop, s.

    Returns
    -------
    A : numpy.ndarray, (4, 4)
    B : numpy.ndarray, (4, 1)

    Examples
    --------
    >>> from ballplate import RigParams
    >>> A, B = axis_design_model(RigParams(), 0.02, 0.05)
    >>> round(float(A[2, 2]), 4), round(float(B[2, 0]), 4)  # exp(-dt/tau), 1 - exp(-dt/tau)
    (0.6703, 0.3297)
    """
    from scipy.linalg import expm

    m = estimator_model(params)
    Ac = np.zeros((4, 4))
    Ac[0:2, 0:2] = m.A
    Ac[0:2, 2:3] = m.B
    Ac[2, 2] = -1.0 / tau_inner
    Ac[3, 0] = 1.0
    Bc = np.array([[0.0], [0.0], [1.0 / tau_inner], [0.0]])
    em = np.vstack((np.hstack((Ac, Bc)), np.zeros((1, 5))))
    ms = expm(dt * em)[:4, :]
    return ms[:, :4], ms[:, 4:]


__all__ = [
    "EstimatorModel",
    "PlantLinearization",
    "ServoModel",
    "axis_design_model",
    "axis_model",
    "ball_gain",
    "estimator_model",
    "linear_model",
    "linearize",
    "servo_model",
]
