"""Dynamics of the ball and plate: the ball, the crank linkage and the motors.

Pure functions, SI units, vectorised over leading dimensions; no I/O.  The ball
and the linkage are evaluated by the scalar cores of :mod:`ballplate.model.kernels`
(the same code the simulator runs).  :mod:`ballplate.model.plant` assembles these
functions into the plant's right-hand side, :mod:`ballplate.model.linear`
linearises it (eq. 4 and the design models).  The derivation, the assumptions
and where this departs from the printed paper are in ``docs/model.md``; the
short version follows.

Ball (paper eq. 2-4, re-derived)
--------------------------------
Frames and signs follow ``docs/develop.md``: the plate rotation is
``R = Ry(beta) @ Rx(alpha)`` (paper eq. 11), the rotation centre is a distance
``h`` below the surface, and the ball centre has plate coordinates
``(x, y, r)``, i.e. ``q = (x, y, r + h)`` from the rotation centre.  In plate
components the plate's angular velocity is
``Omega = (alpha_dot, beta_dot cos(alpha), -beta_dot sin(alpha))``.

Assumptions: rigid solid (or hollow) sphere of inertia ``I = k m r^2``
(``k = ball.inertia_ratio``), rolling without slipping at one contact point,
no torque at the contact (no spin friction, so the ball's spin about the plate
normal is free and is a state of its own, ``spin`` = component along the plate
normal of the ball's angular velocity relative to the plate), the plate's
rotation is prescribed (the ball's reaction on the plate is neglected, see
:func:`ball_reaction_ratio`).  Newton's law in the rotating plate frame (with
Coriolis ``2 Omega x v``, Euler ``Omega_dot x q`` and centripetal
``Omega x (Omega x q)`` terms), Euler's law for the ball and the rolling
constraint ``(x_dot, y_dot) = r (w_y, -w_x)`` give, with ``w`` the ball's angular
velocity relative to the plate, ``c`` the transport and Coriolis acceleration
and ``g_p = R^T (0, 0, -g)`` gravity in plate components::

    (1 + k) x_dd = g_px - c_x - k r (Omega_dot_y + (Omega x w)_y)
    (1 + k) y_dd = g_py - c_y + k r (Omega_dot_x + (Omega x w)_x)
    spin_dot     = -Omega_dot_z - (Omega x w)_z

The ``k r Omega_dot`` terms are the ball-spin terms driven by the plate's
angular acceleration (the ``I_b (x_dd / r_b + beta_dd)`` term of eq. 2).  At
small angles this is eq. 4: ``(1 + k) x_dd + ((1 + k) r + h) beta_dd = g beta``
and ``(1 + k) y_dd - ((1 + k) r + h) alpha_dd = -g alpha`` (``k = 2/5`` gives the
7/5 factors; :func:`ballplate.model.linear.linear_model`).

Departures from the printed eq. 2-3 (details in docs/model.md, section 4): the
gravity terms follow eq. 11's ``R = Ry(beta) Rx(alpha)``, giving ``g sin(beta)``
and ``-g cos(beta) sin(alpha)``; the print's ``g sin(beta) cos(alpha)`` and
``g sin(alpha)`` belong to the other order ``Rx(alpha) Ry(beta)``.  The print's
garbled terms (e.g. ``+ x_dot_b`` where ``x_ddot_b`` is needed, eq. 3 missing
``m r_b y_ddot_b``) are not repaired term by term: the whole model is derived
afresh and checked against an independent Lagrangian (tests/model/test_dynamics.py).

Linkage (paper eq. 1) and motors
--------------------------------
Each axis is a planar four-bar: crank of radius ``d`` on the gearbox output,
rod of length ``l``, plate lever ``L``.  With crank and plate level the rod is
vertical.  The exact tilt ``phi(theta)`` tends to eq. 1, ``phi = (d / L) theta``,
for small angles.  The motor is the Quanser SRV02 model with quasi-static
current (its electrical time constant ``L_m / R_m = 0.07 ms`` is 14 times
shorter than the 1 ms physics step)::

    (J_eq + J_p phi'^2) theta_dd + J_p phi' phi'' theta_dot^2
        = eta_g eta_m K_g k_t (V - K_g k_m theta_dot) / R_m - B_eq theta_dot
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ballplate.model.kernels import (
    P_CHI0,
    P_CHI1,
    P_CLO0,
    P_CLO1,
    P_JM,
    P_JP,
    P_KB,
    P_KT,
    P_VDZ,
    P_VLIM,
    ball_many,
    crank_many,
    geometry,
    linkage_many,
    packed_params,
)

if TYPE_CHECKING:
    from ballplate.model.params import RigParams


# ---- ball ----------------------------------------------------------------------
def _ball_eval(params, pos, vel, tilt, tilt_rate, tilt_accel, spin) -> tuple[np.ndarray, tuple]:
    pos = np.asarray(pos, float)
    vel = np.asarray(vel, float)
    tilt = np.asarray(tilt, float)
    tilt_rate = np.asarray(tilt_rate, float)
    tilt_accel = np.asarray(tilt_accel, float)
    spin = np.asarray(spin, float)
    for name, arr in (("pos", pos), ("vel", vel), ("tilt", tilt), ("tilt_rate", tilt_rate),
                      ("tilt_accel", tilt_accel)):
        if arr.ndim == 0 or arr.shape[-1] != 2:
            raise ValueError(f"{name} must have a last dimension of 2, got shape {arr.shape}")
    shape = np.broadcast_shapes(pos.shape[:-1], vel.shape[:-1], tilt.shape[:-1],
                                tilt_rate.shape[:-1], tilt_accel.shape[:-1], spin.shape)

    def flat(a, last):
        return np.ascontiguousarray(np.broadcast_to(a, shape + last).reshape((-1,) + last))

    P, V, T, TR, TA = (flat(a, (2,)) for a in (pos, vel, tilt, tilt_rate, tilt_accel))
    W = flat(spin, ())
    out = np.empty((P.shape[0], 4))
    ball_many(packed_params(params), P[:, 0], P[:, 1], V[:, 0], V[:, 1], W, T[:, 0], T[:, 1],
               TR[:, 0], TR[:, 1], TA[:, 0], TA[:, 1], out)
    return out, shape


def ball_acceleration(
    params: RigParams,
    pos: np.ndarray,
    vel: np.ndarray,
    tilt: np.ndarray,
    tilt_rate: np.ndarray,
    tilt_accel: np.ndarray,
    spin: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Acceleration of the rolling ball in the plate frame (paper eq. 2-3, re-derived).

    Full nonlinear coupled model (gravity, Coriolis, centripetal and Euler terms
    of the rotating plate, the ball-spin term driven by the plate's angular
    acceleration, the surface offset ``h`` and the ball radius).  Rolling
    resistance ``params.imperfections.rolling_resistance`` is included (zero
    switches it off; use ``params.ideal()`` for the ideal model); static
    friction is a state of the simulator, not of this function.

    Parameters
    ----------
    params : RigParams
        The rig (ball radius and inertia ratio, plate surface offset, g).
    pos : array_like, (..., 2)
        Ball position (x, y) in the plate frame, m.
    vel : array_like, (..., 2)
        Ball velocity relative to the plate, plate frame, m/s.
    tilt : array_like, (..., 2)
        True plate tilt (alpha, beta), rad (``R = Ry(beta) Rx(alpha)``, eq. 11).
    tilt_rate : array_like, (..., 2)
        (alpha_dot, beta_dot), rad/s.
    tilt_accel : array_like, (..., 2)
        (alpha_ddot, beta_ddot), rad/s^2.
    spin : float or array_like, (...)
        Ball angular velocity about the plate normal, relative to the plate,
        rad/s (0 for a ball that was put down without spin).

    Returns
    -------
    numpy.ndarray, (..., 2)
        (x_ddot, y_ddot) in the plate frame, m/s^2.  Small-angle limit: eq. 4.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams().ideal()
    >>> ball_acceleration(p, [0, 0], [0, 0], [0.0, 0.01], [0, 0], [0, 0]).round(5).tolist()
    [0.07007, 0.0]
    """
    out, shape = _ball_eval(params, pos, vel, tilt, tilt_rate, tilt_accel, spin)
    return out[:, :2].reshape(shape + (2,))


def spin_acceleration(
    params: RigParams,
    pos: np.ndarray,
    vel: np.ndarray,
    tilt: np.ndarray,
    tilt_rate: np.ndarray,
    tilt_accel: np.ndarray,
    spin: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Rate of change of the ball's spin about the plate normal, rad/s^2.

    Same arguments as :func:`ball_acceleration`.  The spin is driven by the
    plate's rotation (``-Omega_dot_z - (Omega x w)_z``); it is zero for a level
    or a fixed plate.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams().ideal()
    >>> round(float(spin_acceleration(p, [0.05, 0], [0.1, 0], [0, 0], [1.0, 0.5], [0, 0])), 3)
    -7.374
    """
    out, shape = _ball_eval(params, pos, vel, tilt, tilt_rate, tilt_accel, spin)
    return out[:, 2].reshape(shape)


def normal_force(
    params: RigParams,
    pos: np.ndarray,
    vel: np.ndarray,
    tilt: np.ndarray,
    tilt_rate: np.ndarray,
    tilt_accel: np.ndarray,
) -> np.ndarray:
    """Contact normal force of the plate on the ball, N (<= 0 means the ball lifts off).

    Same arguments as :func:`ball_acceleration` (without ``spin``, which does
    not enter).  ``m (g cos(alpha) cos(beta) + c_z)`` with ``c_z`` the normal
    component of the transport and Coriolis acceleration.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams().ideal()
    >>> round(float(normal_force(p, [0, 0], [0, 0], [0, 0], [0, 0], [0, 0])), 4)  # m g, N
    0.6612
    """
    out, shape = _ball_eval(params, pos, vel, tilt, tilt_rate, tilt_accel, 0.0)
    return params.ball.mass * out[:, 3].reshape(shape)


# ---- linkage (eq. 1) --------------------------------------------------------------
def _linkage_eval(params: RigParams, theta) -> np.ndarray:
    theta = np.asarray(theta, float)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"crank angles must have a last dimension of 2, got {theta.shape}")
    flat = np.ascontiguousarray(theta.reshape(-1, 2))
    out = np.empty((flat.shape[0], 2, 3))
    linkage_many(*geometry(params), flat, out)
    return out.reshape(theta.shape + (3,))


def linkage_ratio(params: RigParams) -> np.ndarray:
    """Small-angle linkage ratio of eq. 1, ``d / L`` per axis (rad of tilt per rad of crank).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> linkage_ratio(RigParams()).round(4).tolist()  # 23 mm / 98 mm
    [0.2347, 0.2347]
    """
    return params.linkage.ratio


def tilt_from_crank(params: RigParams, theta: np.ndarray) -> np.ndarray:
    """Plate tilt from the crank angles through the exact crank-rod linkage.

    Parameters
    ----------
    params : RigParams
    theta : array_like, (..., 2)
        Crank (gearbox output) angles of the X and Y motors, rad.

    Returns
    -------
    numpy.ndarray, (..., 2)
        Linkage tilt (alpha, beta), rad, without the level offset.  Tends to
        eq. 1, ``(d / L) theta``, for small angles.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> tilt_from_crank(RigParams(), [0.1, -0.1]).round(5).tolist()
    [0.02343, -0.02343]
    """
    return _linkage_eval(params, theta)[..., 0]


def linkage_slope(params: RigParams, theta: np.ndarray) -> np.ndarray:
    """``d tilt / d theta`` of the exact linkage at crank angles ``theta`` (..., 2), rad/rad.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> linkage_slope(RigParams(), [0.0, 0.5]).round(4).tolist()  # d/L at level
    [0.2347, 0.2056]
    """
    return _linkage_eval(params, theta)[..., 1]


def linkage_curvature(params: RigParams, theta: np.ndarray) -> np.ndarray:
    """``d^2 tilt / d theta^2`` of the exact linkage at ``theta`` (..., 2), rad/rad^2.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> linkage_curvature(RigParams(), [0.0, 0.5]).round(4).tolist()
    [0.0, -0.1183]
    """
    return _linkage_eval(params, theta)[..., 2]


def crank_from_tilt(params: RigParams, tilt: np.ndarray) -> np.ndarray:
    """Crank angles that give linkage tilt ``tilt`` (..., 2), rad (inverse of
    :func:`tilt_from_crank`, the branch through zero).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams()
    >>> crank_from_tilt(p, tilt_from_crank(p, [0.1, -0.1])).round(12).tolist()
    [0.1, -0.1]
    """
    tilt = np.asarray(tilt, float)
    if tilt.ndim == 0 or tilt.shape[-1] != 2:
        raise ValueError(f"tilt must have a last dimension of 2, got {tilt.shape}")
    flat = np.ascontiguousarray(tilt.reshape(-1, 2))
    out = np.empty_like(flat)
    crank_many(*geometry(params), flat, out)
    return out.reshape(tilt.shape)


def crank_limits(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """Crank angles (lower, upper), each (2,), rad, at the mechanical stops ``+/- limits.tilt_max``.

    The exact linkage is not odd, so the two stops are not symmetric in crank angle.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> lo, hi = crank_limits(RigParams())
    >>> lo.round(3).tolist(), hi.round(3).tolist()
    ([-1.054, -1.054], [1.141, 1.141])
    """
    p = packed_params(params)
    return np.array([p[P_CLO0], p[P_CLO1]]), np.array([p[P_CHI0], p[P_CHI1]])


# ---- motor -----------------------------------------------------------------------
def motor_torque(params: RigParams, voltage: np.ndarray, crank_rate: np.ndarray) -> np.ndarray:
    """Torque at the gearbox output (crank) shaft, N m.

    ``eta_g eta_m K_g k_t (V - K_g k_m omega) / R_m - B_eq omega`` (Quanser SRV02
    model, quasi-static current), with ``V`` the commanded voltage times the
    amplifier's gain ``1 + imperfections.motor_gain_error``, saturated at
    ``motor.voltage_limit`` and reduced by the motor dead zone.

    Parameters
    ----------
    voltage : array_like
        Commanded motor voltage, V: per axis ``(..., 2)`` (X motor, Y motor),
        each scaled by its amplifier's gain; a scalar is one motor at gain 1.
    crank_rate : array_like
        Output shaft speed, rad/s.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> round(float(motor_torque(RigParams().ideal(), 3.0, 0.0)), 4)  # stall torque at 3 V
    0.3852
    >>> float(motor_torque(RigParams(), 0.1, 0.0))  # inside the default 0.2 V dead zone
    0.0
    """
    p = packed_params(params)
    v = np.asarray(voltage, float)
    if v.ndim and v.shape[-1] == 2:  # per axis: each amplifier's gain, before saturation
        v = v * (1.0 + np.asarray(params.imperfections.motor_gain_error))
    v = np.clip(v, -p[P_VLIM], p[P_VLIM])
    dz = p[P_VDZ]
    v = np.sign(v) * np.maximum(np.abs(v) - dz, 0.0)
    return p[P_KT] * v - p[P_KB] * np.asarray(crank_rate, float)


def ball_reaction_ratio(params: RigParams) -> dict[str, float]:
    """How large the ball's reaction on the plate is, relative to the actuator.

    Returns
    -------
    dict
        ``torque``: the ball's weight at the plate edge, reflected to the crank
        through the linkage, over the motor's stall torque at the voltage
        limit.  ``inertia``: the ball's inertia about a tilt axis at the plate
        edge, reflected to the crank, over the crank-side inertia
        ``J_eq + J_p (d/L)^2``.  Both are a few per cent for the default rig,
        so the reaction is neglected (docs/model.md).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> {k: round(float(v), 3) for k, v in ball_reaction_ratio(RigParams()).items()}
    {'torque': 0.018, 'inertia': 0.033}
    """
    p = packed_params(params)
    m, r = params.ball.mass, params.ball.radius
    a = params.plate.half_width
    n = float(np.max(params.linkage.ratio))
    weight_torque = m * params.g * a * n
    stall = p[P_KT] * p[P_VLIM]
    j_ball = m * (a * a + (r + params.plate.surface_offset) ** 2) + params.ball.inertia
    j_crank = p[P_JM] + p[P_JP] * n * n
    return {"torque": weight_torque / stall, "inertia": j_ball * n * n / j_crank}


# ---- geometry helpers (eq. 11) ----------------------------------------------------
def plate_rotation(tilt: np.ndarray) -> np.ndarray:
    """Plate rotation matrix of eq. 11, ``R = Ry(beta) @ Rx(alpha)``, (..., 3, 3).

    Examples
    --------
    >>> plate_rotation([0.0, 0.1]).round(4).tolist()[0]  # first row: cb, sb sa, sb ca
    [0.995, 0.0, 0.0998]
    """
    tilt = np.asarray(tilt, float)
    if tilt.shape == (2,):
        # one tilt (the per-frame case: renderer, localisation): scalar maths, no stacking
        a, b = float(tilt[0]), float(tilt[1])
        sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
        return np.array([[cb, sb * sa, sb * ca], [0.0, ca, -sa], [-sb, cb * sa, cb * ca]])
    a, b = tilt[..., 0], tilt[..., 1]
    sa, ca, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
    z = np.zeros_like(a)
    return np.stack(
        [
            np.stack([cb, sb * sa, sb * ca], -1),
            np.stack([z, ca, -sa], -1),
            np.stack([-sb, cb * sa, cb * ca], -1),
        ],
        -2,
    )


def plate_to_world(params: RigParams, tilt: np.ndarray, p_plate: np.ndarray) -> np.ndarray:
    """World coordinates (..., 3), m, of plate points (..., 3), m, at a tilt (..., 2), rad.

    ``W = R (p + (0, 0, h)) - (0, 0, h)`` with eq. 11's R (docs/develop.md): the
    rotation centre is ``h = plate.surface_offset`` below the level plate's surface.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> plate_to_world(RigParams(), [0.0, 0.1], [0.1, 0.0, 0.0]).round(5).tolist()
    [0.1005, 0.0, -0.01003]
    """
    hz = np.array([0.0, 0.0, float(params.plate.surface_offset)])
    p = np.asarray(p_plate, dtype=float)
    return np.einsum("...ij,...j->...i", plate_rotation(tilt), p + hz) - hz


def world_to_plate(params: RigParams, tilt: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Plate coordinates (..., 3), m, of world points (..., 3), m: inverse of
    :func:`plate_to_world`.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p, tilt = RigParams(), [0.05, -0.02]
    >>> w = plate_to_world(p, tilt, [0.03, 0.04, 0.0])
    >>> bool(np.allclose(world_to_plate(p, tilt, w), [0.03, 0.04, 0.0], rtol=0, atol=1e-15))
    True
    """
    hz = np.array([0.0, 0.0, float(params.plate.surface_offset)])
    return np.einsum("...ji,...j->...i", plate_rotation(tilt), np.asarray(W, float) + hz) - hz


def ball_center_world(params: RigParams, pos: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """World coordinates of the ball centre, (..., 3), m.

    The ball centre has plate coordinates ``(x, y, r)``, so it is at
    ``W = R (x, y, r + h) - (0, 0, h)`` (:func:`plate_to_world`).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> ball_center_world(RigParams(), [0.02, 0.0], [0.0, 0.0]).round(4).tolist()  # (x, y, r)
    [0.02, 0.0, 0.0127]
    """
    pos = np.asarray(pos, float)
    shape = np.broadcast_shapes(pos.shape[:-1], np.shape(tilt)[:-1])
    q = np.empty(shape + (3,))
    q[..., :2] = pos
    q[..., 2] = params.ball.radius
    return plate_to_world(params, tilt, q)


__all__ = [
    "ball_acceleration",
    "ball_center_world",
    "ball_reaction_ratio",
    "crank_from_tilt",
    "crank_limits",
    "linkage_curvature",
    "linkage_ratio",
    "linkage_slope",
    "motor_torque",
    "normal_force",
    "plate_rotation",
    "plate_to_world",
    "spin_acceleration",
    "tilt_from_crank",
    "world_to_plate",
]
