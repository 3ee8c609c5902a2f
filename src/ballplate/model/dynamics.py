"""Dynamics of the ball and plate: the ball, the crank linkage and the motors.

Pure functions, SI units, vectorised over leading dimensions; no I/O.  The
derivation, the assumptions and where this departs from the printed paper are in
``docs/model.md``; the short version follows.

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
7/5 factors).

Departures from the printed eq. 2-3 (details in docs/model.md, section 4): the
gravity terms follow eq. 11's ``R = Ry(beta) Rx(alpha)``, giving ``g sin(beta)``
and ``-g cos(beta) sin(alpha)``; the print's ``g sin(beta) cos(alpha)`` and
``g sin(alpha)`` belong to the other order ``Rx(alpha) Ry(beta)``.  The print's
garbled terms (e.g. ``+ x_dot_b`` where ``x_ddot_b`` is needed, eq. 3 missing
``m r_b y_ddot_b``) are not repaired term by term: the whole model is derived
afresh and checked against an independent Lagrangian (tests/test_dynamics.py).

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

import numba
import numpy as np

if TYPE_CHECKING:
    from ballplate.model.params import RigParams

# fastmath without the no-NaN/no-Inf and approximate-function flags: the NaN guards stay
# and the transcendental functions stay exact.
FASTMATH = {"nsz", "arcp", "contract", "reassoc"}
_jit = numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
# Helpers inlined into the kernels take scalars and tuples only: numba's inlining of
# functions with array arguments adds atomic reference counting on every call.
_jit_inline = numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")

# ---- packed parameters (a flat float64 array for the numba kernels) ----------
P_G = 0
P_R = 1
P_K = 2
P_H = 3
P_MU = 4
P_STATIC = 5
P_HALF = 6
P_D0 = 7
P_D1 = 8
P_L0 = 9
P_L1 = 10
P_ROD0 = 11
P_ROD1 = 12
P_JM = 13
P_JP = 14
P_KT = 15
P_KB = 16
P_VLIM = 17
P_VDZ = 18
P_BACKLASH = 19
P_OFF0 = 20
P_OFF1 = 21
P_SOFF0 = 22
P_COFF0 = 23
P_SOFF1 = 24
P_COFF1 = 25
P_CLO0 = 26
P_CHI0 = 27
P_CLO1 = 28
P_CHI1 = 29
P_RES = 30
P_QUANT = 31
P_INVR = 32
P_INV1K = 33
P_TMIN0 = 34
P_TMIN1 = 35
P_TINVH = 36
P_TNCELL = 37
N_PACKED = 38

TABLE_STEP = 1.0 / 64.0
"""Crank-angle cell width of the simulator's linkage table, rad (see :func:`linkage_table`)."""
TABLE_DEGREE = 7
"""Polynomial degree per cell of the linkage table (fixed: :func:`table_core` is unrolled)."""
TABLE_MARGIN = 0.1
"""Crank-angle margin of the table beyond the tilt stops, rad (RK4 stages may peek past them)."""
T_SIN, T_COS, T_F1, T_F2, T_G, T_H = range(6)
"""Rows of the linkage table: sin(phi), cos(phi), phi', phi'', 1/(J_eq + J_p phi'^2), phi''/phi'."""

ROLL_EPS = 1.0e-4
"""Speed below which rolling resistance is taken proportional to speed, m/s.

Rolling resistance is a Coulomb-like force ``mu N`` against the direction of
rolling; below 0.1 mm/s it is regularised to ``mu N v / ROLL_EPS`` so that the
equations stay smooth (a ball that slow is caught by the static-friction logic
of the simulator)."""


def packed_params(params: RigParams) -> np.ndarray:
    """Flatten the parameters the kernels need into a float64 array.

    Parameters
    ----------
    params : RigParams
        The rig.

    Returns
    -------
    numpy.ndarray
        ``(N_PACKED,)`` array, indices ``P_*`` of this module, SI units.
    """
    b, pl, lk = params.ball, params.plate, params.linkage
    mo, imp = params.motor, params.imperfections
    p = np.zeros(N_PACKED)
    p[P_G] = params.g
    p[P_R] = b.radius
    p[P_K] = b.inertia_ratio
    p[P_H] = pl.surface_offset
    p[P_MU] = imp.rolling_resistance
    p[P_STATIC] = imp.static_tilt
    p[P_HALF] = pl.half_width
    p[P_D0], p[P_D1] = lk.crank_radius
    p[P_L0], p[P_L1] = lk.lever_arm
    p[P_ROD0], p[P_ROD1] = lk.rod_length
    p[P_JM] = mo.inertia
    p[P_JP] = pl.inertia
    eff = mo.gear_efficiency * mo.motor_efficiency * mo.gear_ratio * mo.torque_constant
    p[P_KT] = eff / mo.resistance
    p[P_KB] = eff * mo.gear_ratio * mo.back_emf_constant / mo.resistance + mo.viscous_friction
    p[P_VLIM] = mo.voltage_limit
    p[P_VDZ] = imp.motor_dead_zone
    p[P_BACKLASH] = imp.backlash
    p[P_OFF0], p[P_OFF1] = imp.level_offset
    p[P_SOFF0], p[P_COFF0] = math.sin(imp.level_offset[0]), math.cos(imp.level_offset[0])
    p[P_SOFF1], p[P_COFF1] = math.sin(imp.level_offset[1]), math.cos(imp.level_offset[1])
    lo, hi = _crank_limits_packed(p, params.limits.tilt_max)
    p[P_CLO0], p[P_CLO1] = lo
    p[P_CHI0], p[P_CHI1] = hi
    p[P_RES] = params.encoder.resolution
    p[P_QUANT] = 1.0 if imp.encoder_quantisation else 0.0
    p[P_INVR] = 1.0 / b.radius
    p[P_INV1K] = 1.0 / (1.0 + b.inertia_ratio)
    p[P_TMIN0] = p[P_CLO0] - TABLE_MARGIN
    p[P_TMIN1] = p[P_CLO1] - TABLE_MARGIN
    p[P_TINVH] = 1.0 / TABLE_STEP
    span = max(p[P_CHI0] - p[P_CLO0], p[P_CHI1] - p[P_CLO1]) + 2.0 * TABLE_MARGIN
    p[P_TNCELL] = math.ceil(span / TABLE_STEP)
    return p


def linkage_table(params: RigParams, p: np.ndarray | None = None) -> np.ndarray:
    """Piecewise-polynomial table of the exact linkage, for the simulator's inner loop.

    The exact crank-rod solution costs a chain of square roots and divisions
    that dominates an RK4 step; the simulator instead evaluates, per cell of
    ``TABLE_STEP`` rad of crank angle, a degree-``TABLE_DEGREE`` polynomial
    fitted (least squares at 16 Chebyshev points) to the exact functions.  The
    fit error is below 1e-13 over the whole range (tested against
    :func:`linkage_core`), far below anything the model can claim.

    Returns
    -------
    numpy.ndarray, (2, ncell, 6, TABLE_DEGREE + 1)
        Per axis and cell, the power-series coefficients in ``u`` in [-1, 1]
        (the cell mapped onto it) of the rows ``T_*``.
    """
    if p is None:
        p = packed_params(params)
    ncell = int(p[P_TNCELL])
    h = TABLE_STEP
    nodes = np.cos(np.pi * (np.arange(16) + 0.5) / 16)  # Chebyshev points in [-1, 1]
    tab = np.empty((2, ncell, 6, TABLE_DEGREE + 1))
    d, lev, rod = _geom(params)
    for a in range(2):
        centres = p[P_TMIN0 + a] + h * (np.arange(ncell) + 0.5)
        theta = centres[:, None] + 0.5 * h * nodes[None, :]  # (ncell, 16)
        flat = np.zeros((theta.size, 2))
        flat[:, a] = theta.ravel()
        out = np.empty((theta.size, 2, 3))
        _linkage_many(d, lev, rod, flat, out)
        phi, f1, f2 = (out[:, a, i].reshape(theta.shape) for i in range(3))
        rows = np.stack([np.sin(phi), np.cos(phi), f1, f2,
                         1.0 / (p[P_JM] + p[P_JP] * f1 * f1), f2 / f1], axis=1)  # (ncell, 6, 16)
        y = rows.transpose(2, 0, 1).reshape(16, -1)
        coef = np.polynomial.polynomial.polyfit(nodes, y, TABLE_DEGREE)  # (deg+1, ncell*6)
        tab[a] = coef.reshape(TABLE_DEGREE + 1, ncell, 6).transpose(1, 2, 0)
    return tab


@_jit_inline
def poly7(c0, c1, c2, c3, c4, c5, c6, c7, u, u2, u4):  # pragma: no cover
    """Degree-7 polynomial by Estrin's scheme (a short dependency chain), numba."""
    return ((c0 + c1 * u) + u2 * (c2 + c3 * u)) + u4 * ((c4 + c5 * u) + u2 * (c6 + c7 * u))


@_jit_inline
def table_cell(theta, tmin, invh, ncell):  # pragma: no cover
    """Cell index and local coordinate ``u`` in [-1, 1] (with u^2, u^4) of the linkage table."""
    x = (theta - tmin) * invh
    i = int(math.floor(x))
    if i < 0:
        i = 0
    elif i > ncell - 1:
        i = ncell - 1
    u = 2.0 * (x - i) - 1.0
    u2 = u * u
    return i, u, u2, u2 * u2


@_jit
def table_core(p, tab, a, theta):  # pragma: no cover
    """Evaluate the linkage table of axis ``a`` at crank angle ``theta`` (numba).

    Returns ``(sin phi, cos phi, phi', phi'', 1/(J_eq + J_p phi'^2), phi''/phi')``.
    """
    i, u, u2, u4 = table_cell(theta, p[P_TMIN0 + a], p[P_TINVH], int(p[P_TNCELL]))
    out = np.empty(6)
    for r in range(6):
        out[r] = poly7(tab[a, i, r, 0], tab[a, i, r, 1], tab[a, i, r, 2], tab[a, i, r, 3],
                       tab[a, i, r, 4], tab[a, i, r, 5], tab[a, i, r, 6], tab[a, i, r, 7],
                       u, u2, u4)
    return out[0], out[1], out[2], out[3], out[4], out[5]


# ---- ball ----------------------------------------------------------------------
@_jit_inline
def ball_core(g, r, k, h, mu, x, y, xd, yd, wz, sa, ca, sb, cb, ad, bd, add, bdd):
    """Scalar ball model (numba); see the module docstring for the equations.

    Parameters are ``g, r, k = I/(m r^2), h, mu`` (rolling resistance, 0 = off),
    the ball state, ``sin/cos`` of the true tilt and the tilt rates and
    accelerations.  Returns ``(x_dd, y_dd, spin_dot, n_over_m)``: plate-frame
    acceleration (m/s^2), spin acceleration (rad/s^2) and normal force over ball
    mass (m/s^2).
    """
    ir = 1.0 / r
    qz = r + h
    # plate angular velocity and acceleration, plate components (R = Ry(beta) Rx(alpha))
    ox = ad
    oy = bd * ca
    oz = -bd * sa
    dox = add
    doy = bdd * ca - bd * ad * sa
    doz = -bdd * sa - bd * ad * ca
    # ball angular velocity relative to the plate: rolling constraint + free spin
    wx = -yd * ir
    wy = xd * ir
    # Coriolis 2 Omega x v (v = (xd, yd, 0))
    cox = -2.0 * oz * yd
    coy = 2.0 * oz * xd
    coz = 2.0 * (ox * yd - oy * xd)
    # Euler Omega_dot x q, q = (x, y, qz)
    eux = doy * qz - doz * y
    euy = doz * x - dox * qz
    euz = dox * y - doy * x
    # centripetal Omega x (Omega x q)
    ux = oy * qz - oz * y
    uy = oz * x - ox * qz
    uz = ox * y - oy * x
    cex = oy * uz - oz * uy
    cey = oz * ux - ox * uz
    cez = ox * uy - oy * ux
    cx = cox + eux + cex
    cy = coy + euy + cey
    cz = coz + euz + cez
    # gyroscopic Omega x w
    gwx = oy * wz - oz * wy
    gwy = oz * wx - ox * wz
    gwz = ox * wy - oy * wx
    # gravity in plate components: R^T (0, 0, -g) with eq. 11's R (the printed eq. 2-3
    # have g sin(beta) cos(alpha) and g sin(alpha): the other rotation order)
    gx = g * sb
    gy = -g * cb * sa
    gz = -g * cb * ca
    inv = 1.0 / (1.0 + k)
    xdd = (gx - cx - k * r * (doy + gwy)) * inv
    ydd = (gy - cy + k * r * (dox + gwx)) * inv
    wzd = -doz - gwz
    nm = cz - gz
    if mu > 0.0:
        speed = math.sqrt(xd * xd + yd * yd)
        f = mu * max(nm, 0.0) * inv / max(speed, ROLL_EPS)
        xdd -= f * xd
        ydd -= f * yd
    return xdd, ydd, wzd, nm


@_jit
def _ball_many(p, x, y, xd, yd, wz, a, b, ad, bd, add, bdd, out):  # pragma: no cover
    g, rb, k, h, mu = p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU]
    for i in range(x.shape[0]):
        r = ball_core(
            g, rb, k, h, mu, x[i], y[i], xd[i], yd[i], wz[i], math.sin(a[i]), math.cos(a[i]),
            math.sin(b[i]), math.cos(b[i]), ad[i], bd[i], add[i], bdd[i],
        )
        out[i, 0] = r[0]
        out[i, 1] = r[1]
        out[i, 2] = r[2]
        out[i, 3] = r[3]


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
    _ball_many(packed_params(params), P[:, 0], P[:, 1], V[:, 0], V[:, 1], W, T[:, 0], T[:, 1],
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
    """
    out, shape = _ball_eval(params, pos, vel, tilt, tilt_rate, tilt_accel, 0.0)
    return params.ball.mass * out[:, 3].reshape(shape)


def tilt_gain(params: RigParams) -> float:
    """Ball acceleration per radian of tilt at small angles, ``g / (1 + k)``, m/s^2/rad.

    Eq. 4: ``x_dd = tilt_gain * beta - tilt_accel_gain * beta_dd`` and
    ``y_dd = -tilt_gain * alpha + tilt_accel_gain * alpha_dd``.  5/7 g for a solid ball.
    """
    return params.g / (1.0 + params.ball.inertia_ratio)


def tilt_accel_gain(params: RigParams) -> float:
    """Ball acceleration per rad/s^2 of plate angular acceleration (eq. 4), m.

    ``((1 + k) r + h) / (1 + k)``: eq. 4's ``(7/5 r_b + h) / (7/5)`` for a solid ball.
    """
    k = params.ball.inertia_ratio
    return ((1.0 + k) * params.ball.radius + params.plate.surface_offset) / (1.0 + k)


def linear_model(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4 as a state-space model with the plate's angular accelerations as input.

    State ``[x, x_dot, y, y_dot, alpha, alpha_dot, beta, beta_dot]`` (m, m/s, rad,
    rad/s), input ``[alpha_ddot, beta_ddot]`` (rad/s^2), so that eq. 4's
    ``(7/5 r_b + h)`` term appears in ``B``.  It is the Jacobian of
    :func:`ball_acceleration` at rest (tested).

    Returns
    -------
    A : numpy.ndarray, (8, 8)
    B : numpy.ndarray, (8, 2)
    """
    kg = tilt_gain(params)
    ka = tilt_accel_gain(params)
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
    """One decoupled axis of eq. 4.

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
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    sign = 1.0 if axis == "x" else -1.0
    A = np.zeros((4, 4))
    B = np.zeros((4, 1))
    A[0, 1] = A[2, 3] = 1.0
    A[1, 2] = sign * tilt_gain(params)
    B[1, 0] = -sign * tilt_accel_gain(params)
    B[3, 0] = 1.0
    return A, B


# ---- linkage (eq. 1) --------------------------------------------------------------
@_jit
def linkage_core(d, lever, rod, st, ct):  # pragma: no cover
    """Exact crank-rod geometry of one axis (numba).

    Plate pivot at the origin, lever point ``P = L (cos phi, sin phi)``, crank
    shaft at ``(L - d, -l)``, crank pin ``C = (L - d + d cos theta, -l + d sin theta)``,
    rod ``|P - C| = l``; at ``theta = 0`` the crank and plate are level and the
    rod vertical.  Takes ``sin theta, cos theta``; returns
    ``(sin phi, cos phi, dphi/dtheta, d2phi/dtheta2)``.
    """
    cx = lever - d + d * ct
    cy = -rod + d * st
    rho2 = cx * cx + cy * cy
    rho = math.sqrt(rho2)
    cg = (lever * lever + rho2 - rod * rod) / (2.0 * lever * rho)
    cg = min(1.0, max(-1.0, cg))
    sg = math.sqrt(1.0 - cg * cg)
    cpsi = cx / rho
    spsi = cy / rho
    cphi = cpsi * cg - spsi * sg  # phi = psi + gamma
    sphi = spsi * cg + cpsi * sg
    ex = lever * cphi - cx  # e = P - C
    ey = lever * sphi - cy
    c1x = -d * st  # C'
    c1y = d * ct
    p1x = -lever * sphi  # dP/dphi
    p1y = lever * cphi
    num = ex * c1x + ey * c1y
    den = ex * p1x + ey * p1y
    f1 = num / den
    # derivative of num and den along theta
    dex = p1x * f1 - c1x
    dey = p1y * f1 - c1y
    dnum = dex * c1x + dey * c1y + ex * (-d * ct) + ey * (-d * st)
    dden = dex * p1x + dey * p1y + (ex * (-lever * cphi) + ey * (-lever * sphi)) * f1
    f2 = (dnum * den - num * dden) / (den * den)
    return sphi, cphi, f1, f2


@_jit
def crank_core(d, lever, rod, phi):  # pragma: no cover
    """Inverse of :func:`linkage_core`: crank angle for tilt ``phi``, rad (numba)."""
    dx = lever * math.cos(phi) - (lever - d)
    dy = lever * math.sin(phi) + rod
    dd = math.sqrt(dx * dx + dy * dy)
    k2 = (dx * dx + dy * dy + d * d - rod * rod) / (2.0 * d * dd)
    k2 = min(1.0, max(-1.0, k2))
    return math.atan2(dy, dx) - math.acos(k2)


@_jit
def _linkage_many(d, lever, rod, theta, out):  # pragma: no cover
    for i in range(theta.shape[0]):
        for a in range(2):
            r = linkage_core(d[a], lever[a], rod[a], math.sin(theta[i, a]), math.cos(theta[i, a]))
            out[i, a, 0] = math.atan2(r[0], r[1])
            out[i, a, 1] = r[2]
            out[i, a, 2] = r[3]


@_jit
def _crank_many(d, lever, rod, phi, out):  # pragma: no cover
    for i in range(phi.shape[0]):
        for a in range(2):
            out[i, a] = crank_core(d[a], lever[a], rod[a], phi[i, a])


def _geom(params: RigParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lk = params.linkage
    return (np.asarray(lk.crank_radius, float), np.asarray(lk.lever_arm, float),
            np.asarray(lk.rod_length, float))


def _linkage_eval(params: RigParams, theta) -> np.ndarray:
    theta = np.asarray(theta, float)
    if theta.ndim == 0 or theta.shape[-1] != 2:
        raise ValueError(f"crank angles must have a last dimension of 2, got {theta.shape}")
    flat = np.ascontiguousarray(theta.reshape(-1, 2))
    out = np.empty((flat.shape[0], 2, 3))
    _linkage_many(*_geom(params), flat, out)
    return out.reshape(theta.shape + (3,))


def linkage_ratio(params: RigParams) -> np.ndarray:
    """Small-angle linkage ratio of eq. 1, ``d / L`` per axis (rad of tilt per rad of crank)."""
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
    """
    return _linkage_eval(params, theta)[..., 0]


def linkage_slope(params: RigParams, theta: np.ndarray) -> np.ndarray:
    """``d tilt / d theta`` of the exact linkage at crank angles ``theta`` (..., 2), rad/rad."""
    return _linkage_eval(params, theta)[..., 1]


def linkage_curvature(params: RigParams, theta: np.ndarray) -> np.ndarray:
    """``d^2 tilt / d theta^2`` of the exact linkage at ``theta`` (..., 2), rad/rad^2."""
    return _linkage_eval(params, theta)[..., 2]


def crank_from_tilt(params: RigParams, tilt: np.ndarray) -> np.ndarray:
    """Crank angles that give linkage tilt ``tilt`` (..., 2), rad (inverse of
    :func:`tilt_from_crank`, the branch through zero)."""
    tilt = np.asarray(tilt, float)
    if tilt.ndim == 0 or tilt.shape[-1] != 2:
        raise ValueError(f"tilt must have a last dimension of 2, got {tilt.shape}")
    flat = np.ascontiguousarray(tilt.reshape(-1, 2))
    out = np.empty_like(flat)
    _crank_many(*_geom(params), flat, out)
    return out.reshape(tilt.shape)


def _crank_limits_packed(p: np.ndarray, tilt_max: float) -> tuple[tuple, tuple]:
    lo, hi = [], []
    for d, lev, rod in ((p[P_D0], p[P_L0], p[P_ROD0]), (p[P_D1], p[P_L1], p[P_ROD1])):
        lo.append(crank_core(d, lev, rod, -tilt_max))
        hi.append(crank_core(d, lev, rod, tilt_max))
    return tuple(lo), tuple(hi)


def crank_limits(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """Crank angles (lower, upper), each (2,), rad, at the mechanical stops ``+/- limits.tilt_max``.

    The exact linkage is not odd, so the two stops are not symmetric in crank angle.
    """
    p = packed_params(params)
    return np.array([p[P_CLO0], p[P_CLO1]]), np.array([p[P_CHI0], p[P_CHI1]])


# ---- motor -----------------------------------------------------------------------
@_jit_inline
def motor_voltage_core(vl, dz, v):  # pragma: no cover
    """Effective motor voltage: saturation at ``vl``, then the dead zone ``dz`` (numba)."""
    v = min(vl, max(-vl, v))
    if dz > 0.0:
        if v > dz:
            v -= dz
        elif v < -dz:
            v += dz
        else:
            v = 0.0
    return v


def motor_torque(params: RigParams, voltage: np.ndarray, crank_rate: np.ndarray) -> np.ndarray:
    """Torque at the gearbox output (crank) shaft, N m.

    ``eta_g eta_m K_g k_t (V - K_g k_m omega) / R_m - B_eq omega`` (Quanser SRV02
    model, quasi-static current), with ``V`` saturated at ``motor.voltage_limit``
    and reduced by the motor dead zone.

    Parameters
    ----------
    voltage : array_like
        Commanded motor voltage, V.
    crank_rate : array_like
        Output shaft speed, rad/s.
    """
    p = packed_params(params)
    v = np.clip(np.asarray(voltage, float), -p[P_VLIM], p[P_VLIM])
    dz = p[P_VDZ]
    v = np.sign(v) * np.maximum(np.abs(v) - dz, 0.0)
    return p[P_KT] * v - p[P_KB] * np.asarray(crank_rate, float)


def actuator_model(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """Linear model of one tilt axis driven by its motor voltage, at level.

    State ``[tilt, tilt_rate]`` (rad, rad/s), input motor voltage (V); rigid
    gearbox, no dead zone or saturation, exact linkage linearised at level
    (slope ``d / L``).  For inner-loop design.  Axis 0 (the linkages are equal
    by default; use ``params.linkage`` per axis otherwise).

    Returns
    -------
    A : numpy.ndarray, (2, 2)
    B : numpy.ndarray, (2, 1)
    """
    p = packed_params(params)
    n = params.linkage.ratio[0]
    j = p[P_JM] + p[P_JP] * n * n
    A = np.array([[0.0, 1.0], [0.0, -p[P_KB] / j]])
    B = np.array([[0.0], [n * p[P_KT] / j]])
    return A, B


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
    """Plate rotation matrix of eq. 11, ``R = Ry(beta) @ Rx(alpha)``, (..., 3, 3)."""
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
    """
    hz = np.array([0.0, 0.0, float(params.plate.surface_offset)])
    p = np.asarray(p_plate, dtype=float)
    return np.einsum("...ij,...j->...i", plate_rotation(tilt), p + hz) - hz


def world_to_plate(params: RigParams, tilt: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Plate coordinates (..., 3), m, of world points (..., 3), m: inverse of
    :func:`plate_to_world`."""
    hz = np.array([0.0, 0.0, float(params.plate.surface_offset)])
    return np.einsum("...ji,...j->...i", plate_rotation(tilt), np.asarray(W, float) + hz) - hz


def ball_center_world(params: RigParams, pos: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """World coordinates of the ball centre, (..., 3), m.

    The ball centre has plate coordinates ``(x, y, r)``, so it is at
    ``W = R (x, y, r + h) - (0, 0, h)`` (:func:`plate_to_world`).
    """
    pos = np.asarray(pos, float)
    shape = np.broadcast_shapes(pos.shape[:-1], np.shape(tilt)[:-1])
    q = np.empty(shape + (3,))
    q[..., :2] = pos
    q[..., 2] = params.ball.radius
    return plate_to_world(params, tilt, q)


__all__ = [
    "actuator_model",
    "axis_model",
    "ball_acceleration",
    "ball_center_world",
    "ball_reaction_ratio",
    "crank_from_tilt",
    "crank_limits",
    "linear_model",
    "linkage_curvature",
    "linkage_ratio",
    "linkage_slope",
    "linkage_table",
    "motor_torque",
    "normal_force",
    "packed_params",
    "plate_rotation",
    "plate_to_world",
    "spin_acceleration",
    "tilt_accel_gain",
    "tilt_from_crank",
    "tilt_gain",
    "world_to_plate",
]
