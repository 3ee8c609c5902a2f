"""The full plant as a pure right-hand side with named states, inputs and outputs.

Ball (eq. 2-3, re-derived) + crank linkage (eq. 1, exact) + geared DC motors, in
the form python-control uses for nonlinear systems, ``updfcn(t, x, u, params)``:
:func:`plant_rhs` gives ``dx/dt`` for the states :data:`STATE_NAMES` and the
motor voltages :data:`INPUT_NAMES`; :func:`plant_output` gives the readings
:data:`OUTPUT_NAMES`; :func:`as_iosys` wraps both as a
``control.NonlinearIOSystem`` to simulate or linearise with python-control.
:func:`ball_rhs` is the ball alone on a plate whose motion is given (the
prescribed-tilt mode of :func:`ballplate.model.sim.simulate_tilt`).

This is the statement of the model; the simulator's numba kernels
(:mod:`ballplate.model.kernels`) compute the same right-hand side with a
polynomial table of the linkage and are tested against this module to round-off
(``tests/model/test_plant.py``).  The equations are those of
:mod:`ballplate.model.dynamics` and docs/model.md, sections 3, 5 and 6; this
module assembles them, calling the pure functions of ``dynamics``.

Discrete modes
--------------
The continuous state is what RK4 integrates, in the kernel's order
(``kernels.S_X`` ... ``kernels.S_WC + 1``).  Three discrete modes, which the
simulator switches at step boundaries, are not states here but a
:class:`Modes` argument held fixed during a derivative evaluation:

* ``contact``: per axis, the side of the gear play in contact, +1 / -1 (the
  gearbox is rigid: the motor side moves with the crank), or 0 in the gap (the
  motor side and the crank move apart).  With ``imperfections.backlash == 0``
  the gearbox is always rigid and ``contact`` is ignored.
* ``stuck``: static friction holds the ball (its derivatives are zero).
* ``on_plate``: False once the ball has left the plate (its derivatives are zero;
  the plate and the motors go on).

The events between modes (backlash impact and separation, the tilt stops,
stick and break-away, the plate edge, lift-off) are the simulator's
(:class:`ballplate.model.sim.Plant`); a python-control simulation of
:func:`as_iosys` holds the modes it is given.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ballplate.model import dynamics as dyn
from ballplate.model.kernels import N_CONTINUOUS, S_MODE, S_STATUS, S_STUCK

if TYPE_CHECKING:
    import control

    from ballplate.model.params import RigParams

STATE_NAMES: tuple[str, ...] = (
    "x", "y", "vx", "vy", "spin",
    "motor0", "motor1", "motor_rate0", "motor_rate1",
    "crank0", "crank1", "crank_rate0", "crank_rate1",
)
"""Continuous states of :func:`plant_rhs`, in the order of the simulator's state vector.

Ball position ``x, y`` (m) and velocity ``vx, vy`` (m/s) relative to the plate,
plate frame; ``spin`` the ball's angular velocity about the plate normal relative
to the plate (rad/s); per motor axis (0 = X motor, tilt alpha; 1 = Y motor, tilt
beta) the gearbox output angle on the motor side of the backlash and its rate
(rad, rad/s), and the crank (encoder shaft) angle and its rate (rad, rad/s)."""

STATE_UNITS: tuple[str, ...] = (
    "m", "m", "m/s", "m/s", "rad/s",
    "rad", "rad", "rad/s", "rad/s",
    "rad", "rad", "rad/s", "rad/s",
)
"""Unit of each entry of :data:`STATE_NAMES`."""

INPUT_NAMES: tuple[str, ...] = ("voltage0", "voltage1")
"""Inputs of :func:`plant_rhs`: the commanded motor voltages (X motor, Y motor), V
(saturated at ``motor.voltage_limit``, then reduced by the motor dead zone)."""

OUTPUT_NAMES: tuple[str, ...] = ("alpha", "beta", "measured_alpha", "measured_beta", "x", "y")
"""Outputs of :func:`plant_output`: the true plate tilt (rad, exact linkage + level
offset), the tilt the encoders see (rad, through whole counts when
``imperfections.encoder_quantisation``, without the level offset) and the ball
position (m, plate frame)."""

BALL_STATE_NAMES: tuple[str, ...] = STATE_NAMES[:5]
"""States of :func:`ball_rhs`: ``x, y`` (m), ``vx, vy`` (m/s), ``spin`` (rad/s)."""

TILT_INPUT_NAMES: tuple[str, ...] = (
    "alpha", "beta", "alpha_rate", "beta_rate", "alpha_accel", "beta_accel",
)
"""Inputs of :func:`ball_rhs`: the plate's true tilt (rad), its rate (rad/s) and its
angular acceleration (rad/s^2), ``R = Ry(beta) Rx(alpha)`` (eq. 11)."""

_BALL = slice(0, 5)
_MOTOR = slice(5, 7)
_MOTOR_RATE = slice(7, 9)
_CRANK = slice(9, 11)
_CRANK_RATE = slice(11, 13)


class Modes(NamedTuple):
    """The discrete modes :func:`plant_rhs` holds (module docstring, "Discrete modes").

    Attributes
    ----------
    contact : tuple of float
        Backlash contact side per axis: +1 or -1 in contact (rigid gearbox), 0 in
        the gap.  Ignored when ``imperfections.backlash`` is 0.
    stuck : bool
        Static friction holds the ball at rest.
    on_plate : bool
        The ball is on the plate (False after it has left: its state is frozen).

    Examples
    --------
    >>> Modes()
    Modes(contact=(1.0, 1.0), stuck=False, on_plate=True)
    >>> Modes(contact=(0.0, 1.0)).contact
    (0.0, 1.0)
    """

    contact: tuple[float, float] = (1.0, 1.0)
    stuck: bool = False
    on_plate: bool = True


def modes_of(state: np.ndarray) -> Modes:
    """The discrete modes stored in a simulator state vector (``kernels.STATE_LEN``,).

    Parameters
    ----------
    state : array_like, (17,)
        A state as :attr:`ballplate.model.sim.Plant.state` returns it.

    Returns
    -------
    Modes

    Examples
    --------
    >>> from ballplate import RigParams
    >>> from ballplate.model.sim import Plant
    >>> modes_of(Plant(RigParams().ideal()).state)
    Modes(contact=(1.0, 1.0), stuck=False, on_plate=True)
    """
    s = np.asarray(state, float)
    return Modes((float(s[S_MODE]), float(s[S_MODE + 1])), bool(s[S_STUCK] != 0.0),
                 bool(s[S_STATUS] == 0.0))


def _check(name: str, arr: np.ndarray, n: int) -> None:
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(f"{name} must have a last dimension of {n}, got shape {arr.shape}")


def ball_rhs(t: float, x: np.ndarray, u: np.ndarray, params: RigParams,
             modes: Modes | None = None) -> np.ndarray:
    """Right-hand side of the ball on a plate whose motion is given (eq. 2-3, re-derived).

    Parameters
    ----------
    t : float
        Time, s (the system is autonomous: not used).
    x : array_like, (..., 5)
        Ball state :data:`BALL_STATE_NAMES` (m, m/s, rad/s).
    u : array_like, (..., 6)
        Plate motion :data:`TILT_INPUT_NAMES` (rad, rad/s, rad/s^2), true tilt.
    params : RigParams
        The rig; its rolling resistance is included (``params.ideal()`` for none).
    modes : Modes, optional
        Only ``stuck`` and ``on_plate`` matter here; default: rolling, on the plate.

    Returns
    -------
    numpy.ndarray, (..., 5)
        ``(vx, vy, x_ddot, y_ddot, spin_dot)``: m/s, m/s^2, rad/s^2 (zeros while
        stuck or off the plate).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams().ideal()
    >>> dx = ball_rhs(0.0, [0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0, 0.0, 0.0], p)
    >>> round(float(dx[2]), 6)  # g sin(beta) / (1 + 2/5): the incline
    0.07007
    """
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    _check("ball state x", x, 5)
    _check("plate motion u", u, 6)
    modes = Modes() if modes is None else modes
    out = np.zeros(np.broadcast_shapes(x.shape[:-1], u.shape[:-1]) + (5,))
    if modes.stuck or not modes.on_plate:
        return out
    pos, vel, spin = x[..., 0:2], x[..., 2:4], x[..., 4]
    tilt, rate, accel = u[..., 0:2], u[..., 2:4], u[..., 4:6]
    out[..., 0:2] = vel
    out[..., 2:4] = dyn.ball_acceleration(params, pos, vel, tilt, rate, accel, spin)
    out[..., 4] = dyn.spin_acceleration(params, pos, vel, tilt, rate, accel, spin)
    return out


def plant_rhs(t: float, x: np.ndarray, u: np.ndarray, params: RigParams,
              modes: Modes | None = None) -> np.ndarray:
    """Right-hand side of the full plant: ball, exact linkage, motors and gearboxes.

    Per axis ``a`` (docs/model.md, section 6), with ``phi(theta)`` the exact
    linkage (eq. 1 at small angles), ``tau = eta_g eta_m K_g k_t (V - K_g k_m
    omega_m) / R_m - B_eq omega_m`` the gearbox output torque
    (:func:`ballplate.model.dynamics.motor_torque`: saturation and dead zone
    included) and the gearbox rigid (``contact != 0`` or no backlash)::

        (J_eq + J_p phi'^2) theta_dd + J_p phi' phi'' theta_dot^2 = tau,   omega_m_dot = theta_dd

    or, in the backlash gap, ``omega_m_dot = tau / J_eq`` and the crank coasting
    with the plate, ``theta_dd = -(phi'' / phi') theta_dot^2``.  The true tilt
    ``phi(theta) + level_offset``, its rate ``phi' theta_dot`` and its
    acceleration ``phi' theta_dd + phi'' theta_dot^2`` drive the ball
    (:func:`ball_rhs`); the plate does not feel the ball (docs/model.md, section 9).

    Parameters
    ----------
    t : float
        Time, s (not used: the plant is autonomous).
    x : array_like, (..., 13)
        State :data:`STATE_NAMES` (units :data:`STATE_UNITS`).
    u : array_like, (..., 2)
        Motor voltages :data:`INPUT_NAMES`, V.
    params : RigParams
        The rig, imperfections included (``params.ideal()`` for none).
    modes : Modes, optional
        Discrete modes (default :class:`Modes`: gearbox in contact, ball rolling
        on the plate).

    Returns
    -------
    numpy.ndarray, (..., 13)
        ``dx/dt`` in the units of :data:`STATE_UNITS` per second.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams
    >>> p = RigParams().ideal()
    >>> dx = plant_rhs(0.0, np.zeros(13), [3.0, 0.0], p)
    >>> float(dx[STATE_NAMES.index("crank_rate0")].round(2))  # 3 V from rest, rad/s^2
    149.15
    """
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    _check("state x", x, N_CONTINUOUS)
    _check("input u", u, 2)
    modes = Modes() if modes is None else modes
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    x = np.broadcast_to(x, shape + (N_CONTINUOUS,))
    wm, theta, wc = x[..., _MOTOR_RATE], x[..., _CRANK], x[..., _CRANK_RATE]
    phi = dyn.tilt_from_crank(params, theta)
    f1 = dyn.linkage_slope(params, theta)
    f2 = dyn.linkage_curvature(params, theta)
    tau = dyn.motor_torque(params, u, wm)
    jm, jp = params.motor.inertia, params.plate.inertia
    rigid = np.asarray(modes.contact, float) != 0.0
    if params.imperfections.backlash <= 0.0:
        rigid = np.ones(2, bool)
    dwc_rigid = (tau - jp * f1 * f2 * wc * wc) / (jm + jp * f1 * f1)
    dwc = np.where(rigid, dwc_rigid, -(f2 / f1) * wc * wc)
    dwm = np.where(rigid, dwc_rigid, tau / jm)
    motion = np.concatenate([phi + np.asarray(params.imperfections.level_offset), f1 * wc,
                             f1 * dwc + f2 * wc * wc], axis=-1)
    out = np.empty(shape + (N_CONTINUOUS,))
    out[..., _BALL] = ball_rhs(t, x[..., _BALL], motion, params, modes)
    out[..., _MOTOR] = wm
    out[..., _MOTOR_RATE] = dwm
    out[..., _CRANK] = wc
    out[..., _CRANK_RATE] = dwc
    return out


def plant_output(t: float, x: np.ndarray, u: np.ndarray, params: RigParams) -> np.ndarray:
    """Readings of the plant: true tilt, encoder tilt and ball position.

    The same readings as :meth:`ballplate.model.sim.Plant.tilt`,
    :meth:`~ballplate.model.sim.Plant.measured_tilt` and
    :meth:`~ballplate.model.sim.Plant.ball_position`.

    Parameters
    ----------
    t : float
        Time, s (not used).
    x : array_like, (..., 13)
        State :data:`STATE_NAMES`.
    u : array_like, (..., 2)
        Motor voltages, V (not used: there is no feedthrough).
    params : RigParams

    Returns
    -------
    numpy.ndarray, (..., 6)
        :data:`OUTPUT_NAMES`: ``alpha, beta`` (rad, exact linkage + level offset),
        ``measured_alpha, measured_beta`` (rad: the exact linkage at the encoder
        reading, whole counts if ``imperfections.encoder_quantisation``; the
        encoders cannot see the level offset), ``x, y`` (m).

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams
    >>> x = np.zeros(13)
    >>> x[0], x[9] = 0.05, 0.01  # ball at x = 5 cm, crank 0 at 10 mrad
    >>> plant_output(0.0, x, [0.0, 0.0], RigParams().ideal()).round(5)
    array([0.00235, 0.     , 0.00235, 0.     , 0.05   , 0.     ])
    """
    x = np.asarray(x, float)
    _check("state x", x, N_CONTINUOUS)
    theta = x[..., _CRANK]
    res = params.encoder.resolution
    seen = np.rint(theta / res) * res if params.imperfections.encoder_quantisation else theta
    return np.concatenate([
        dyn.tilt_from_crank(params, theta) + np.asarray(params.imperfections.level_offset),
        dyn.tilt_from_crank(params, seen),
        x[..., 0:2],
    ], axis=-1)


def as_iosys(params: RigParams, modes: Modes | None = None,
             name: str | None = None) -> control.NonlinearIOSystem:
    """The plant as a python-control ``NonlinearIOSystem`` (continuous time).

    States :data:`STATE_NAMES`, inputs :data:`INPUT_NAMES`, outputs
    :data:`OUTPUT_NAMES`; the system's ``params`` dict may carry ``"modes"``
    (a :class:`Modes`, default ``modes``), held fixed while python-control
    integrates: the simulator's discrete events are not in it (use
    :class:`ballplate.model.sim.Plant` for those).

    Parameters
    ----------
    params : RigParams
        The rig.
    modes : Modes, optional
        Default discrete modes (gearbox in contact, ball rolling on the plate).
    name : str, optional
        The system's name in python-control (default: python-control's generic name).

    Returns
    -------
    control.NonlinearIOSystem

    Examples
    --------
    >>> import numpy as np
    >>> import control as ct
    >>> from ballplate import RigParams
    >>> sys = as_iosys(RigParams().ideal())
    >>> sys.nstates, sys.ninputs, sys.noutputs
    (13, 2, 6)
    >>> lin = ct.linearize(sys, np.zeros(13), np.zeros(2))
    >>> round(float(lin.A[2, 10]), 3)  # x_dd per rad of crank 1: 5/7 g d/L
    1.645
    """
    import control as ct

    default = Modes() if modes is None else modes

    def updfcn(t, x, u, p):
        return plant_rhs(t, x, u, params, p.get("modes", default))

    def outfcn(t, x, u, p):
        return plant_output(t, x, u, params)

    return ct.NonlinearIOSystem(updfcn, outfcn, states=list(STATE_NAMES),
                                inputs=list(INPUT_NAMES), outputs=list(OUTPUT_NAMES),
                                params={"modes": default}, name=name)


__all__ = [
    "BALL_STATE_NAMES",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "STATE_NAMES",
    "STATE_UNITS",
    "TILT_INPUT_NAMES",
    "Modes",
    "as_iosys",
    "ball_rhs",
    "modes_of",
    "plant_output",
    "plant_rhs",
]
