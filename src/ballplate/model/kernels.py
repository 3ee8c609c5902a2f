"""The numba kernels of the simulator: packed parameters, linkage table, ball, linkage,
motor and the RK4 step of the whole plant.

Physics only, compiled with ``@njit(cache=True)``: :mod:`ballplate.model.sim` drives
them (:class:`~ballplate.model.sim.Plant`, :class:`~ballplate.model.sim.BatchPlant`,
``simulate_*``) and :mod:`ballplate.model.dynamics` wraps the ball and linkage
cores as vectorised pure functions.  The readable statement of the same equations
is :func:`ballplate.model.plant.plant_rhs`; ``tests/model/test_plant.py`` checks
:func:`plant_derivative` and one step of :func:`plant_steps` against it to round-off.

Layout
------
* Parameters: a flat float64 array from :func:`packed_params`, indices ``P_*``, SI units.
* State: a float64 array of ``STATE_LEN`` entries, indices ``S_*``.  The first
  ``N_CONTINUOUS`` are the continuous states that RK4 integrates, in the order of
  :data:`ballplate.model.plant.STATE_NAMES`; the rest are the discrete modes the step
  updates at its boundaries (backlash contact side per axis, static friction, status).
* Linkage table: :func:`linkage_table`, rows ``T_*``.
* Batch: :func:`batch_steps` steps blocks of ``LANES`` rollouts in vectorised loops over
  the rollouts (a structure of arrays per block, :func:`batch_work`).

Example
-------
>>> from ballplate import RigParams
>>> p = packed_params(RigParams())
>>> p.shape == (N_PACKED,), round(float(p[P_G]), 2)
(True, 9.81)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numba.extending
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
P_GAIN0 = 38  # amplifier gain per axis, 1 + imperfections.motor_gain_error
P_GAIN1 = 39
N_PACKED = 40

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


# ---- state vector layout ------------------------------------------------------------
S_X = 0  # ball position, plate frame, m
S_Y = 1
S_VX = 2  # ball velocity relative to the plate, m/s
S_VY = 3
S_SPIN = 4  # ball spin about the plate normal relative to the plate, rad/s
S_TM = 5  # motor-side gearbox output angle, axis 0 at 5, axis 1 at 6 (rad)
S_WM = 7  # its rate, rad/s (7, 8)
S_TC = 9  # crank angle (encoder shaft), rad (9, 10)
S_WC = 11  # crank rate, rad/s (11, 12)
S_MODE = 13  # backlash contact side per axis (13, 14): +1 / -1 in contact, 0 in the gap
S_STUCK = 15  # 1 while static friction holds the ball
S_STATUS = 16  # 0 ok, 1 past the plate edge, 2 lifted off the plate
STATE_LEN = 17
N_CONTINUOUS = 13
"""Continuous states (``S_X`` .. ``S_WC + 1``), the ones
:func:`ballplate.model.plant.plant_rhs` differentiates and RK4 integrates."""

STATUS_OK = 0
STATUS_EDGE = 1
STATUS_LIFTOFF = 2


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

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = packed_params(RigParams())
    >>> round(float(p[P_KT]), 4), round(float(p[P_KB]), 4)  # N m/V, N m s/rad at the crank
    (0.1284, 0.084)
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
    p[P_GAIN0] = 1.0 + imp.motor_gain_error[0]
    p[P_GAIN1] = 1.0 + imp.motor_gain_error[1]
    return p


def linkage_table(params: RigParams, p: np.ndarray | None = None) -> np.ndarray:
    """Piecewise-polynomial table of the exact linkage, for the simulator's inner loop.

    The exact crank-rod solution costs a chain of square roots and divisions
    that dominates an RK4 step; the simulator instead evaluates, per cell of
    ``TABLE_STEP`` rad of crank angle, a degree-``TABLE_DEGREE`` polynomial
    fitted (least squares at 16 Chebyshev points) to the exact functions.  The
    fit error is below 1e-13 over the whole range (tested against
    :func:`linkage_core`), far below anything the model can claim.

    Parameters
    ----------
    params : RigParams
    p : numpy.ndarray, optional
        ``packed_params(params)``, if already at hand.

    Returns
    -------
    numpy.ndarray, (2, ncell, 6, TABLE_DEGREE + 1)
        Per axis and cell, the power-series coefficients in ``u`` in [-1, 1]
        (the cell mapped onto it) of the rows ``T_*``.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> params = RigParams()
    >>> p = packed_params(params)
    >>> tab = linkage_table(params, p)
    >>> tab.shape
    (2, 154, 6, 8)
    >>> round(table_core(p, tab, 0, 0.0)[T_F1], 6)  # phi' at level: d/L
    0.234694
    """
    if p is None:
        p = packed_params(params)
    ncell = int(p[P_TNCELL])
    h = TABLE_STEP
    nodes = np.cos(np.pi * (np.arange(16) + 0.5) / 16)  # Chebyshev points in [-1, 1]
    tab = np.empty((2, ncell, 6, TABLE_DEGREE + 1))
    d, lev, rod = geometry(params)
    for a in range(2):
        centres = p[P_TMIN0 + a] + h * (np.arange(ncell) + 0.5)
        theta = centres[:, None] + 0.5 * h * nodes[None, :]  # (ncell, 16)
        flat = np.zeros((theta.size, 2))
        flat[:, a] = theta.ravel()
        out = np.empty((theta.size, 2, 3))
        linkage_many(d, lev, rod, flat, out)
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
def ball_many(p, x, y, xd, yd, wz, a, b, ad, bd, add, bdd, out):  # pragma: no cover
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
def linkage_many(d, lever, rod, theta, out):  # pragma: no cover
    for i in range(theta.shape[0]):
        for a in range(2):
            r = linkage_core(d[a], lever[a], rod[a], math.sin(theta[i, a]), math.cos(theta[i, a]))
            out[i, a, 0] = math.atan2(r[0], r[1])
            out[i, a, 1] = r[2]
            out[i, a, 2] = r[3]


@_jit
def crank_many(d, lever, rod, phi, out):  # pragma: no cover
    for i in range(phi.shape[0]):
        for a in range(2):
            out[i, a] = crank_core(d[a], lever[a], rod[a], phi[i, a])


def geometry(params: RigParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crank radii, lever arms and rod lengths per axis, m (the linkage kernels' arguments).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> [a.tolist() for a in geometry(RigParams())]
    [[0.023, 0.023], [0.098, 0.098], [0.12, 0.12]]
    """
    lk = params.linkage
    return (np.asarray(lk.crank_radius, float), np.asarray(lk.lever_arm, float),
            np.asarray(lk.rod_length, float))



def _crank_limits_packed(p: np.ndarray, tilt_max: float) -> tuple[tuple, tuple]:
    lo, hi = [], []
    for d, lev, rod in ((p[P_D0], p[P_L0], p[P_ROD0]), (p[P_D1], p[P_L1], p[P_ROD1])):
        lo.append(crank_core(d, lev, rod, -tilt_max))
        hi.append(crank_core(d, lev, rod, tilt_max))
    return tuple(lo), tuple(hi)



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



# ---- kernels ------------------------------------------------------------------------
# Performance note: helpers inlined into the step loop take scalars and tuples (numba may
# add reference counting to inlined calls with array arguments); the one exception,
# _row (a read of the linkage table), was measured with bench/bench_plant.py to cost
# nothing.  The state and parameter arrays are indexed in the top-level kernels.


@_jit_inline
def _row(tab, a, i, r, u, u2, u4):  # pragma: no cover
    """Row ``r`` (``T_*``) of the linkage table of axis ``a``, cell ``i``, at ``u``."""
    return poly7(tab[a, i, r, 0], tab[a, i, r, 1], tab[a, i, r, 2], tab[a, i, r, 3],
                 tab[a, i, r, 4], tab[a, i, r, 5], tab[a, i, r, 6], tab[a, i, r, 7], u, u2, u4)


@_jit_inline
def _acc(g, r, k, h, mu, x, y, vx, vy, w, b):  # pragma: no cover
    return ball_core(g, r, k, h, mu, x, y, vx, vy, w, b[0], b[1], b[2], b[3], b[4], b[5], b[6],
                     b[7])


@_jit_inline
def _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, f, vx, vy, ax, ay, dw,
                b):  # pragma: no cover
    """One inner RK4 stage of the ball: the state ``s0 + f * (vx, vy, ax, ay, dw)``
    and its derivatives on plate stage ``b``; returns ``(vx, vy, ax, ay, spin_dot)``."""
    vxs = vx0 + f * ax
    vys = vy0 + f * ay
    axs, ays, dws, _ = _acc(g, r, k, h, mu, x0 + f * vx, y0 + f * vy, vxs, vys, w0 + f * dw, b)
    return vxs, vys, axs, ays, dws


@_jit_inline
def _ball_rk4_rest(g, r, k, h, mu, x0, y0, vx0, vy0, w0, dt, ax1, ay1, dw1, b1, b2, b3):
    """Stages 2-4 of the ball's RK4 step from the first stage's rates (``ax1``, ``ay1``,
    ``dw1``) at the start ``(x0, y0, vx0, vy0, w0)``, and the combined step: (x, y, vx, vy,
    w)."""
    hd = 0.5 * dt
    vx2, vy2, ax2, ay2, dw2 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, hd,
                                          vx0, vy0, ax1, ay1, dw1, b1)
    vx3, vy3, ax3, ay3, dw3 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, hd,
                                          vx2, vy2, ax2, ay2, dw2, b2)
    vx4, vy4, ax4, ay4, dw4 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, dt,
                                          vx3, vy3, ax3, ay3, dw3, b3)
    h6 = dt / 6.0
    return (x0 + h6 * (vx0 + 2.0 * vx2 + 2.0 * vx3 + vx4),
            y0 + h6 * (vy0 + 2.0 * vy2 + 2.0 * vy3 + vy4),
            vx0 + h6 * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4),
            vy0 + h6 * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4),
            w0 + h6 * (dw1 + 2.0 * dw2 + 2.0 * dw3 + dw4))


@_jit_inline
def _ball_rk4(bp, x0, y0, vx0, vy0, w0, stuck, b0, b1, b2, b3, dt):  # pragma: no cover
    """One RK4 step of the ball on plate stage values ``b0..b3``.

    ``bp = (g, r, k, h, mu, static_tilt, half_width)``; each stage is
    ``(sin a, cos a, sin b, cos b, a_dot, b_dot, a_ddot, b_ddot)`` of the true
    tilt.  Returns ``(x, y, vx, vy, spin, stuck, status)``.
    """
    g, r, k, h, mu, static, half = bp
    ax1, ay1, dw1, nm = _acc(g, r, k, h, mu, x0, y0, vx0, vy0, w0, b0)
    if not nm > 0.0:
        return x0, y0, vx0, vy0, w0, stuck, STATUS_LIFTOFF
    if static > 0.0 or mu > 0.0:
        # static friction: a ball at rest stays at rest while its driving acceleration is
        # below that of a slope of imperfections.static_tilt, or below what rolling
        # resistance can hold
        a_break = max(g * math.sin(static), mu * nm) / (1.0 + k)
        if stuck != 0.0 or vx0 * vx0 + vy0 * vy0 < ROLL_EPS * ROLL_EPS:
            adx, ady, _, _ = _acc(g, r, k, h, mu, x0, y0, 0.0, 0.0, 0.0, b0)
            if adx * adx + ady * ady <= a_break * a_break:
                return x0, y0, 0.0, 0.0, 0.0, 1.0, STATUS_OK
            if stuck != 0.0:
                stuck = 0.0
                vx0 = 0.0
                vy0 = 0.0
                w0 = 0.0
                ax1, ay1, dw1 = adx, ady, 0.0
    x, y, vx, vy, w = _ball_rk4_rest(g, r, k, h, mu, x0, y0, vx0, vy0, w0, dt, ax1, ay1, dw1,
                                     b1, b2, b3)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)
            and math.isfinite(w)):
        # cannot happen while the ball is on the plate; never hand out NaN
        return x0, y0, vx0, vy0, w0, stuck, STATUS_LIFTOFF
    status = STATUS_EDGE if (abs(x) > half or abs(y) > half) else STATUS_OK
    return x, y, vx, vy, w, stuck, status


@_jit_inline
def _stage(s0, c0, r0, a0, s1, c1, r1, a1, so0, co0, so1, co1):  # pragma: no cover
    """Axis stage values -> ball stage tuple, with the level offset added to the tilt."""
    return (s0 * co0 + c0 * so0, c0 * co0 - s0 * so0, s1 * co1 + c1 * so1, c1 * co1 - s1 * so1,
            r0, r1, a0, a1)


def ball_params(p: np.ndarray) -> tuple:
    """The ball's constants for :func:`ball_rollout`, from packed parameters ``p``:
    ``(g, r, k, h, mu, static_tilt, half_width)`` (m/s^2, m, 1, m, 1, rad, m).

    Examples
    --------
    >>> from ballplate import RigParams
    >>> [round(float(v), 4) for v in ball_params(packed_params(RigParams()))]
    [9.81, 0.0127, 0.4, 0.01, 0.0015, 0.002, 0.15]
    """
    return (p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], p[P_STATIC], p[P_HALF])


@_jit_inline
def _axis_stage(tab, a, i, u, u2, u4, f1, f2, v, wm, wc, engaged, kt, kb, jm,
                jp):  # pragma: no cover
    """Accelerations of one motor axis and the plate's stage values, at one RK4 stage.

    ``(i, u, u2, u4)`` is the linkage-table cell of the crank angle, ``f1, f2`` the
    linkage slope and curvature there, ``v`` the effective voltage, ``wm, wc`` the
    motor-side and crank rates.  Engaged (rigid gearbox, section 6 of docs/model.md)::

        (J_eq + J_p phi'^2) theta_dd + J_p phi' phi'' theta_dot^2 = tau

    with ``tau = k_t V - k_b omega_m`` at the motor side, which moves with the crank;
    in the backlash gap the motor side turns under ``tau / J_eq`` and the crank
    coasts with the plate (``J_p phi'^2 theta_dd + J_p phi' phi'' theta_dot^2 = 0``).
    Returns ``(omega_m_dot, omega_c_dot, sin phi, cos phi, phi_dot, phi_ddot)``.
    """
    tau = kt * v - kb * wm
    if engaged:
        ginv = _row(tab, a, i, T_G, u, u2, u4)
        dwc = (tau - jp * f1 * f2 * wc * wc) * ginv
        dwm = dwc
    else:
        ratio = _row(tab, a, i, T_H, u, u2, u4)
        dwm = tau / jm
        dwc = -ratio * wc * wc
    return (dwm, dwc, _row(tab, a, i, T_SIN, u, u2, u4), _row(tab, a, i, T_COS, u, u2, u4),
            f1 * wc, f1 * dwc + f2 * wc * wc)


@_jit
def plant_steps(p, tab, s, v0, v1, n, dt):  # pragma: no cover
    """``n`` physics steps of one rollout at constant voltages ``v0, v1``; returns ``n``.

    Per step: RK4 of each motor axis (rigid gearbox, or the two sides of the
    backlash apart), the plate's tilt quantities at the four RK4 stages, then
    RK4 of the ball on them (:func:`_ball_rk4`).  Once the ball has left the
    plate (``s[S_STATUS] != 0``) the motors and the plate keep integrating and
    the ball's state stays where it left (the ball is gone; nothing is NaN).
    """
    bp = (p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], p[P_STATIC], p[P_HALF])
    v0 = v0 * p[P_GAIN0]  # the amplifier's gain, before its saturation
    v1 = v1 * p[P_GAIN1]
    jm = p[P_JM]
    jp = p[P_JP]
    kt = p[P_KT]
    kb = p[P_KB]
    bl = p[P_BACKLASH]
    vlim = p[P_VLIM]
    vdz = p[P_VDZ]
    invh = p[P_TINVH]
    ncell = int(p[P_TNCELL])
    so0 = p[P_SOFF0]
    co0 = p[P_COFF0]
    so1 = p[P_SOFF1]
    co1 = p[P_COFF1]
    hdt = 0.5 * dt
    h6 = dt / 6.0
    st = np.empty((4, 8))  # per stage: axis 0 (sin, cos, rate, accel), axis 1 (...)
    for _ in range(n):
        for a in range(2):
            v = motor_voltage_core(vlim, vdz, v0 if a == 0 else v1)
            tmin = p[P_TMIN0 + a]
            tm0 = s[S_TM + a]
            wm0 = s[S_WM + a]
            tc0 = s[S_TC + a]
            wc0 = s[S_WC + a]
            # linkage at the start of the step (RK4 stage 1, and the backlash logic)
            i, u, u2, u4 = table_cell(tc0, tmin, invh, ncell)
            f1 = _row(tab, a, i, T_F1, u, u2, u4)
            f2 = _row(tab, a, i, T_F2, u, u2, u4)
            engaged = True
            if bl > 0.0:
                # gear backlash: impact when the play closes, separation when the
                # contact torque would have to pull
                mode = s[S_MODE + a]
                jl = jp * f1 * f1
                if mode == 0.0:
                    gap = tm0 - tc0
                    if gap >= 0.5 * bl or gap <= -0.5 * bl:
                        mode = 1.0 if gap > 0.0 else -1.0
                        w = (jm * wm0 + jl * wc0) / (jm + jl)  # angular momentum conserved
                        wm0 = w
                        wc0 = w
                        tm0 = tc0 + mode * 0.5 * bl
                if mode != 0.0:
                    cent = jp * f1 * f2 * wc0 * wc0
                    contact = jl * (kt * v - kb * wm0 - cent) / (jm + jl) + cent
                    if mode * contact < 0.0:
                        mode = 0.0
                s[S_MODE + a] = mode
                engaged = mode != 0.0
            # RK4 on (theta_m, omega_m, theta_c, omega_c)
            wm = wm0
            tc = tc0
            wc = wc0
            sum_tm = 0.0
            sum_wm = 0.0
            sum_tc = 0.0
            sum_wc = 0.0
            for j in range(4):
                if j > 0:
                    i, u, u2, u4 = table_cell(tc, tmin, invh, ncell)
                    f1 = _row(tab, a, i, T_F1, u, u2, u4)
                    f2 = _row(tab, a, i, T_F2, u, u2, u4)
                dwm, dwc, sphi, cphi, rate, accel = _axis_stage(tab, a, i, u, u2, u4, f1, f2, v,
                                                                wm, wc, engaged, kt, kb, jm, jp)
                c = 4 * a
                st[j, c] = sphi
                st[j, c + 1] = cphi
                st[j, c + 2] = rate
                st[j, c + 3] = accel
                wgt = 1.0 if (j == 0 or j == 3) else 2.0
                sum_tm += wgt * wm
                sum_wm += wgt * dwm
                sum_tc += wgt * wc
                sum_wc += wgt * dwc
                if j < 3:
                    f = hdt if j < 2 else dt
                    tc = tc0 + f * wc
                    wm = wm0 + f * dwm
                    wc = wc0 + f * dwc
            tm = tm0 + h6 * sum_tm
            wm = wm0 + h6 * sum_wm
            tc = tc0 + h6 * sum_tc
            wc = wc0 + h6 * sum_wc
            if engaged:
                wm = wc
                tm = tc + s[S_MODE + a] * 0.5 * bl if bl > 0.0 else tc
            # mechanical tilt stops (inelastic), in crank angle
            lo = p[P_CLO0 + 2 * a]
            hi = p[P_CHI0 + 2 * a]
            if tc > hi or tc < lo:
                tc = hi if tc > hi else lo
                wc = 0.0
                if engaged:
                    tm = tc + s[S_MODE + a] * 0.5 * bl if bl > 0.0 else tc
                    wm = 0.0
            if not engaged and (tm - tc >= 0.5 * bl or tm - tc <= -0.5 * bl):
                # the play closed during the step: impact now, so that no state
                # handed out has the two sides past each other
                mode = 1.0 if tm > tc else -1.0
                i, u, u2, u4 = table_cell(tc, tmin, invh, ncell)
                f1 = _row(tab, a, i, T_F1, u, u2, u4)
                jl = jp * f1 * f1
                w = (jm * wm + jl * wc) / (jm + jl)
                at_stop = (tc >= hi and w > 0.0) or (tc <= lo and w < 0.0)
                wm = 0.0 if at_stop else w
                wc = wm
                tm = tc + mode * 0.5 * bl
                s[S_MODE + a] = mode
            s[S_TM + a] = tm
            s[S_WM + a] = wm
            s[S_TC + a] = tc
            s[S_WC + a] = wc
        if s[S_STATUS] != 0.0:
            continue  # the ball has left the plate: plate and motors only
        # the ball on the plate's RK4 stages (true tilt = linkage tilt + level offset)
        res = _ball_rk4(bp, s[S_X], s[S_Y], s[S_VX], s[S_VY], s[S_SPIN], s[S_STUCK],
                        _stage(st[0, 0], st[0, 1], st[0, 2], st[0, 3], st[0, 4], st[0, 5],
                               st[0, 6], st[0, 7], so0, co0, so1, co1),
                        _stage(st[1, 0], st[1, 1], st[1, 2], st[1, 3], st[1, 4], st[1, 5],
                               st[1, 6], st[1, 7], so0, co0, so1, co1),
                        _stage(st[2, 0], st[2, 1], st[2, 2], st[2, 3], st[2, 4], st[2, 5],
                               st[2, 6], st[2, 7], so0, co0, so1, co1),
                        _stage(st[3, 0], st[3, 1], st[3, 2], st[3, 3], st[3, 4], st[3, 5],
                               st[3, 6], st[3, 7], so0, co0, so1, co1),
                        dt)
        s[S_X], s[S_Y], s[S_VX], s[S_VY], s[S_SPIN], s[S_STUCK], s[S_STATUS] = res
    return n


@_jit
def plant_derivative(p, tab, s, v0, v1, out):  # pragma: no cover
    """The right-hand side that :func:`plant_steps` integrates, at state ``s`` (numba).

    Writes ``d s[:N_CONTINUOUS] / dt`` into ``out`` (``N_CONTINUOUS``,) with the
    voltages ``v0, v1`` (V) and the discrete modes of ``s`` held, from the same
    inlined helpers as the step (linkage table, :func:`_axis_stage`, level offset,
    :func:`ball_core`).  The ball's derivatives are zero while static friction holds
    it or after it has left the plate.  The step's discrete events (backlash impact
    and separation, the stops, break-away) are not part of a derivative.
    """
    bl = p[P_BACKLASH]
    st = np.empty(8)
    for a in range(2):
        v = motor_voltage_core(p[P_VLIM], p[P_VDZ], (v0 if a == 0 else v1) * p[P_GAIN0 + a])
        i, u, u2, u4 = table_cell(s[S_TC + a], p[P_TMIN0 + a], p[P_TINVH], int(p[P_TNCELL]))
        f1 = _row(tab, a, i, T_F1, u, u2, u4)
        f2 = _row(tab, a, i, T_F2, u, u2, u4)
        engaged = not bl > 0.0 or s[S_MODE + a] != 0.0
        dwm, dwc, sphi, cphi, rate, accel = _axis_stage(tab, a, i, u, u2, u4, f1, f2, v,
                                                        s[S_WM + a], s[S_WC + a], engaged,
                                                        p[P_KT], p[P_KB], p[P_JM], p[P_JP])
        out[S_TM + a] = s[S_WM + a]
        out[S_WM + a] = dwm
        out[S_TC + a] = s[S_WC + a]
        out[S_WC + a] = dwc
        st[4 * a] = sphi
        st[4 * a + 1] = cphi
        st[4 * a + 2] = rate
        st[4 * a + 3] = accel
    b = _stage(st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], p[P_SOFF0], p[P_COFF0],
               p[P_SOFF1], p[P_COFF1])
    for k in range(S_TM):
        out[k] = 0.0
    if s[S_STATUS] == 0.0 and s[S_STUCK] == 0.0:
        ax, ay, dw, _ = _acc(p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], s[S_X], s[S_Y], s[S_VX],
                             s[S_VY], s[S_SPIN], b)
        out[S_X] = s[S_VX]
        out[S_Y] = s[S_VY]
        out[S_VX] = ax
        out[S_VY] = ay
        out[S_SPIN] = dw


@_jit_inline
def _put_row(rec, i, s):  # pragma: no cover
    """``rec[i, :] = s`` element by element (an array stored into a slice brings numba's
    shape-mismatch message into the kernel: ~20 s of compiling on a fresh cache, here on
    a 2-core Xeon, for a check that cannot fail)."""
    for k in range(s.shape[0]):
        rec[i, k] = s[k]


@_jit
def plant_record(p, tab, s, volts, dt, rec):  # pragma: no cover
    """Step through ``volts`` (n, 2), one per physics step; rec[i] = state before step i.

    Returns the steps recorded: ``n``, or fewer when the ball leaves the plate
    (the run ends there, ``rec[i]`` being the state at the exit)."""
    n = volts.shape[0]
    for i in range(n):
        _put_row(rec, i, s)
        if s[S_STATUS] != 0.0:
            return i
        plant_steps(p, tab, s, volts[i, 0], volts[i, 1], 1, dt)
    _put_row(rec, n, s)
    return n


# ---- the batch kernel: rollouts in lanes ------------------------------------------------
# The batch steps LANES rollouts at a time with the inner loops over the rollouts: a
# structure of arrays per block in one flat work array (field k of lane l at k * LANES + l,
# every offset a compile-time constant, so the compiler proves the fields apart and
# vectorises), one loop per motor axis and one for the ball, plant_steps' arithmetic with
# its branches as selects (and the static-friction test's acceleration at rest without the
# terms in the zero velocity, _acc_rest: 1.6 % fewer instructions in _lanes_step's machine
# code; its time gain, 0-3 %, was within the noise of a machine at load 11).
# Profile of plant_steps (1000 rollouts, default rig, ~150 ns a
# rollout-step): the two motor axes ~80 % (per RK4 stage five table polynomials behind a
# cell lookup, a chain of dependent loads), the ball ~20 %.  The lanes instead keep the
# table coefficients of each crank's cell in their fields, copied only when the crank
# moves to another cell, and evaluate all four RK4 stages on them; a lane whose stages
# leave that cell is flagged and its step redone by plant_steps itself.  So every lane
# takes plant_steps' step; only the compiler's placement of fused multiply-adds
# (FASTMATH "contract") differs between its vector and scalar code, in the last bits.
# The lanes' sine and cosine rows are those of the true tilt (the level offset's angle sum
# applied to the coefficients when they are copied, not to the values at every stage),
# and g sin(static_tilt) is computed once per block: 4-6 % fewer CPU s a step (1000
# rollouts, interleaved with the previous kernel in one process, one core), the states
# the same to round-off (the test's BATCH_TOL).  The backlash logic is selects also where
# there is no play (no branch on it in the axis loop), and the work array starts on a cache
# line (WORK_ALIGN: 8-10 % by itself).
# Inlined helpers take scalars and tuples (an array argument would bring reference
# counting into the loop, which stops the vectoriser).
LANES = 16
"""Rollouts per block of :func:`batch_steps` (the length of its vectorised loop).

16 (two AVX-512 vectors of float64): a block's work array is then 22 KB, half of L1.  Measured
against 8, 24, 32 and 64 (interleaved in one process, CPU time, 1000 rollouts, ``step(v, 10)``,
2-core test machine at load 1-9): 16 was 5-18 % faster than 32 in 8 of 10 runs (-1 % and -4 %
in the other two), 8, 24 and 64 slower; the block size changes no arithmetic (the 1000 states
after 500 steps: the same as with 32 bit for bit)."""
_F_OLD = STATE_LEN  # a copy of the state at the start of the step, for the redo
_F_V = 2 * STATE_LEN  # effective voltages (2)
_F_RAW = 2 * STATE_LEN + 2  # commanded voltages (2)
_F_FLAG = 2 * STATE_LEN + 4  # 1 when the step must be redone by plant_steps
_F_CELL = 2 * STATE_LEN + 5  # the table cell whose coefficients are at hand, per axis (2)
_ROW = TABLE_DEGREE + 1  # coefficients per row of the table
_CELL = 6 * _ROW  # coefficients per cell
_F_COEF = 2 * STATE_LEN + 7  # those coefficients: axis a, row r, power c at
#                              a * _CELL + r * _ROW + c
_F_STAGE = _F_COEF + 2 * _CELL  # per axis, per RK4 stage: sin phi, cos phi, phi_dot, phi_ddot (32)
_F_NEXT = _F_STAGE + 32  # the table cell of the crank angle now, per axis (2)
_N_FIELDS = _F_NEXT + 2


@_jit_inline
def _coefs(buf, f, j):  # pragma: no cover
    """The eight coefficients of one table row at hand for lane ``j``, from field ``f``."""
    L = LANES
    return (buf[f * L + j], buf[(f + 1) * L + j], buf[(f + 2) * L + j], buf[(f + 3) * L + j],
            buf[(f + 4) * L + j], buf[(f + 5) * L + j], buf[(f + 6) * L + j],
            buf[(f + 7) * L + j])


@_jit_inline
def _pick(c, d, first):  # pragma: no cover
    """``c`` if ``first`` else ``d``, for two rows of eight coefficients."""
    return (c[0] if first else d[0], c[1] if first else d[1], c[2] if first else d[2],
            c[3] if first else d[3], c[4] if first else d[4], c[5] if first else d[5],
            c[6] if first else d[6], c[7] if first else d[7])


@_jit_inline
def _poly(c, u, u2, u4):  # pragma: no cover
    return poly7(c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], u, u2, u4)


@_jit_inline
def _lane_cell(theta, tmin, invh, ncell):  # pragma: no cover
    """:func:`table_cell` with the index as a float (the same cell and ``u``)."""
    x = (theta - tmin) * invh
    i = np.floor(x)  # a float: no conversion to an integer, which would not vectorise
    i = min(max(i, 0.0), ncell - 1.0)
    u = 2.0 * (x - i) - 1.0
    u2 = u * u
    return i, u, u2, u2 * u2


@_jit_inline
def _lane_stage(cf1, cf2, cq, csn, ccs, i0, theta, tmin, invh, ncell, v, wm, wc, engaged,
                kt, kb, ijm, jp):  # pragma: no cover
    """One RK4 stage of one axis on the start cell's coefficients (:func:`_axis_stage`).

    Returns ``(omega_m_dot, omega_c_dot, sin phi, cos phi, phi_dot, phi_ddot, off)``,
    ``off`` True when ``theta`` is not in cell ``i0``; where it is, ``u`` is
    :func:`table_cell`'s."""
    x = (theta - tmin) * invh
    u = 2.0 * (x - i0) - 1.0
    u2 = u * u
    u4 = u2 * u2
    f1 = _poly(cf1, u, u2, u4)
    f2 = _poly(cf2, u, u2, u4)
    q = _poly(cq, u, u2, u4)  # 1/(J_eq + J_p phi'^2) engaged, phi''/phi' in the gap
    tau = kt * v - kb * wm
    if engaged:
        dwc = (tau - jp * f1 * f2 * wc * wc) * q
        dwm = dwc
    else:
        dwm = tau * ijm
        dwc = -q * wc * wc
    return (dwm, dwc, _poly(csn, u, u2, u4), _poly(ccs, u, u2, u4), f1 * wc,
            f1 * dwc + f2 * wc * wc, not (x >= i0 and x < i0 + 1.0))


@_jit_inline
def _lane_axis(csn, ccs, cf1, cf2, cg, chh, tmin, invh, ncell, v, tm0, wm0, tc0, wc0, mode, bl,
               kt, kb, jm, jp, lo, hi, dt):  # pragma: no cover
    """One step of one motor axis, :func:`plant_steps`' arithmetic without its branches.

    Returns ``(tm, wm, tc, wc, mode, off, stage 1 .. 4)``, each stage
    ``(sin phi, cos phi, phi_dot, phi_ddot)``; ``off`` True when the step left the start
    cell (the step is then to be redone)."""
    hdt = 0.5 * dt
    h6 = dt / 6.0
    ijm = 1.0 / jm
    i0, u, u2, u4 = _lane_cell(tc0, tmin, invh, ncell)
    f1 = _poly(cf1, u, u2, u4)
    f2 = _poly(cf2, u, u2, u4)
    # the backlash logic as selects also where there is no play (``has`` False: every
    # select keeps its input), so that the loop has no branch
    has = bl > 0.0
    jl = jp * f1 * f1
    gap = tm0 - tc0
    close = has and mode == 0.0 and (gap >= 0.5 * bl or gap <= -0.5 * bl)
    side = 1.0 if gap > 0.0 else -1.0
    rj = 1.0 / (jm + jl)
    w = (jm * wm0 + jl * wc0) * rj
    mode = side if close else mode
    wm0 = w if close else wm0
    wc0 = w if close else wc0
    tm0 = tc0 + mode * 0.5 * bl if close else tm0
    cent = jp * f1 * f2 * wc0 * wc0
    contact = jl * (kt * v - kb * wm0 - cent) * rj + cent
    mode = 0.0 if (has and mode != 0.0 and mode * contact < 0.0) else mode
    engaged = not has or mode != 0.0
    cq = _pick(cg, chh, engaged)
    d1, e1, s1, c1, r1, a1, o1 = _lane_stage(cf1, cf2, cq, csn, ccs, i0, tc0, tmin, invh,
                                             ncell, v, wm0, wc0, engaged, kt, kb, ijm, jp)
    tc = tc0 + hdt * wc0
    wm = wm0 + hdt * d1
    wc = wc0 + hdt * e1
    d2, e2, s2, c2, r2, a2, o2 = _lane_stage(cf1, cf2, cq, csn, ccs, i0, tc, tmin, invh,
                                             ncell, v, wm, wc, engaged, kt, kb, ijm, jp)
    sum_tm = 0.0 + 1.0 * wm0 + 2.0 * wm
    sum_wm = 0.0 + 1.0 * d1 + 2.0 * d2
    sum_tc = 0.0 + 1.0 * wc0 + 2.0 * wc
    sum_wc = 0.0 + 1.0 * e1 + 2.0 * e2
    tc = tc0 + hdt * wc
    wm = wm0 + hdt * d2
    wc = wc0 + hdt * e2
    d3, e3, s3, c3, r3, a3, o3 = _lane_stage(cf1, cf2, cq, csn, ccs, i0, tc, tmin, invh,
                                             ncell, v, wm, wc, engaged, kt, kb, ijm, jp)
    sum_tm += 2.0 * wm
    sum_wm += 2.0 * d3
    sum_tc += 2.0 * wc
    sum_wc += 2.0 * e3
    tc = tc0 + dt * wc
    wm = wm0 + dt * d3
    wc = wc0 + dt * e3
    d4, e4, s4, c4, r4, a4, o4 = _lane_stage(cf1, cf2, cq, csn, ccs, i0, tc, tmin, invh,
                                             ncell, v, wm, wc, engaged, kt, kb, ijm, jp)
    sum_tm += 1.0 * wm
    sum_wm += 1.0 * d4
    sum_tc += 1.0 * wc
    sum_wc += 1.0 * e4
    tm = tm0 + h6 * sum_tm
    wm = wm0 + h6 * sum_wm
    tc = tc0 + h6 * sum_tc
    wc = wc0 + h6 * sum_wc
    off = o1 or o2 or o3 or o4
    wm = wc if engaged else wm
    # tc + mode * 0.5 * bl is tc where there is no play (bl = 0): no branch on bl
    tm = tc + mode * 0.5 * bl if engaged else tm
    # mechanical tilt stops (inelastic), in crank angle
    stop = tc > hi or tc < lo
    tc = (hi if tc > hi else lo) if stop else tc
    wc = 0.0 if stop else wc
    tm = tc + mode * 0.5 * bl if (stop and engaged) else tm
    wm = 0.0 if (stop and engaged) else wm
    # the play closed during the step: impact now
    impact = not engaged and (tm - tc >= 0.5 * bl or tm - tc <= -0.5 * bl)
    side = 1.0 if tm > tc else -1.0
    i, u, u2, u4 = _lane_cell(tc, tmin, invh, ncell)
    f1 = _poly(cf1, u, u2, u4)
    jl = jp * f1 * f1
    w = (jm * wm + jl * wc) / (jm + jl)
    at_stop = (tc >= hi and w > 0.0) or (tc <= lo and w < 0.0)
    wi = 0.0 if at_stop else w
    off = off or (impact and i != i0)
    wm = wi if impact else wm
    wc = wi if impact else wc
    tm = tc + side * 0.5 * bl if impact else tm
    mode = side if impact else mode
    return (tm, wm, tc, wc, mode, off, (s1, c1, r1, a1), (s2, c2, r2, a2), (s3, c3, r3, a3),
            (s4, c4, r4, a4))


@_jit_inline
def _lane_ball(bp, gsin, inv1k, x0, y0, vx0, vy0, w0, stuck, b0, b1, b2, b3,
               dt):  # pragma: no cover
    """:func:`_ball_rk4` with its early returns as selects; the same results."""
    g, r, k, h, mu, static, half = bp
    ax1, ay1, dw1, nm = _acc(g, r, k, h, mu, x0, y0, vx0, vy0, w0, b0)
    lift = not nm > 0.0
    held = False
    st = stuck
    vxa = vx0
    vya = vy0
    wa = w0
    if static > 0.0 or mu > 0.0:
        a_break = max(gsin, mu * nm) * inv1k
        cand = stuck != 0.0 or vx0 * vx0 + vy0 * vy0 < ROLL_EPS * ROLL_EPS
        adx, ady = _acc_rest(g, r, k, h, x0, y0, b0)
        held = cand and adx * adx + ady * ady <= a_break * a_break
        rel = cand and not held and stuck != 0.0
        st = 0.0 if rel else st
        vxa = 0.0 if rel else vxa
        vya = 0.0 if rel else vya
        wa = 0.0 if rel else wa
        ax1 = adx if rel else ax1
        ay1 = ady if rel else ay1
        dw1 = 0.0 if rel else dw1
    x, y, vx, vy, w = _ball_rk4_rest(g, r, k, h, mu, x0, y0, vxa, vya, wa, dt, ax1, ay1, dw1,
                                     b1, b2, b3)
    bad = not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx)
               and math.isfinite(vy) and math.isfinite(w))
    edge = abs(x) > half or abs(y) > half
    keep = lift or held or bad  # the position stays
    x = x0 if keep else x
    y = y0 if keep else y
    vx = vx0 if lift else (0.0 if held else (vxa if bad else vx))
    vy = vy0 if lift else (0.0 if held else (vya if bad else vy))
    w = w0 if lift else (0.0 if held else (wa if bad else w))
    st = stuck if lift else (1.0 if held else st)
    status = (STATUS_LIFTOFF if (lift or (bad and not held)) else
              (STATUS_EDGE if (edge and not held) else STATUS_OK))
    return x, y, vx, vy, w, st, float(status)


@_jit_inline
def _acc_rest(g, r, k, h, x, y, b):  # pragma: no cover
    """:func:`ball_core`'s acceleration of a ball at rest on the plate (zero velocity and
    spin: the Coriolis, gyroscopic and rolling-resistance terms vanish), on plate stage
    ``b``; returns ``(x_dd, y_dd)``, m/s^2.  The same values as ``ball_core`` with zeros
    (its terms in them add exact zeros) to round-off of the compiler's fused multiply-adds,
    with half its arithmetic: the batch lanes' static-friction test."""
    sa, ca, sb, cb, ad, bd, add, bdd = b
    qz = r + h
    # plate angular velocity and acceleration (as in ball_core)
    ox = ad
    oy = bd * ca
    oz = -bd * sa
    dox = add
    doy = bdd * ca - bd * ad * sa
    doz = -bdd * sa - bd * ad * ca
    # Euler Omega_dot x q and centripetal Omega x (Omega x q), q = (x, y, qz)
    eux = doy * qz - doz * y
    euy = doz * x - dox * qz
    ux = oy * qz - oz * y
    uy = oz * x - ox * qz
    uz = ox * y - oy * x
    cex = oy * uz - oz * uy
    cey = oz * ux - ox * uz
    inv = 1.0 / (1.0 + k)
    return ((g * sb - (eux + cex) - k * r * doy) * inv,
            (-g * cb * sa - (euy + cey) + k * r * dox) * inv)


@numba.extending.intrinsic
def _wide_vectors(typingctx):  # pragma: no cover
    """Let LLVM vectorise the calling function with the widest registers (AVX-512).

    On CPUs with AVX-512 LLVM prefers 256-bit vectors unless a function says otherwise
    (``"prefer-vector-width"``, the attribute of clang's ``-mprefer-vector-width``);
    llvmlite has no name for that attribute, so it is added to the function's set as
    written in the IR.  Where that fails the function keeps the default width."""
    def codegen(context, builder, signature, args):
        try:
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        except (AttributeError, TypeError):
            pass
        return context.get_dummy_value()
    return numba.core.types.none(), codegen


@_jit_inline
def _axis_lanes(buf, a, tmin, invh, ncell, bl, kt, kb, jm, jp, lo, hi, dt):  # pragma: no cover
    """One step of motor axis ``a`` in every lane; its RK4 stages to the fields ``_F_STAGE``."""
    L = LANES
    f = _F_COEF + a * _CELL
    g = _F_STAGE + 16 * a
    for j in range(L):
        tm, wm, tc, wc, mode, off, q1, q2, q3, q4 = _lane_axis(
            _coefs(buf, f, j), _coefs(buf, f + _ROW, j), _coefs(buf, f + 2 * _ROW, j),
            _coefs(buf, f + 3 * _ROW, j), _coefs(buf, f + 4 * _ROW, j),
            _coefs(buf, f + 5 * _ROW, j), tmin, invh, ncell, buf[(_F_V + a) * L + j],
            buf[(S_TM + a) * L + j], buf[(S_WM + a) * L + j], buf[(S_TC + a) * L + j],
            buf[(S_WC + a) * L + j], buf[(S_MODE + a) * L + j], bl, kt, kb, jm, jp, lo, hi, dt)
        buf[(S_TM + a) * L + j] = tm
        buf[(S_WM + a) * L + j] = wm
        buf[(S_TC + a) * L + j] = tc
        buf[(S_WC + a) * L + j] = wc
        buf[(S_MODE + a) * L + j] = mode
        buf[(_F_NEXT + a) * L + j] = _lane_cell(tc, tmin, invh, ncell)[0]
        if a == 0:
            buf[_F_FLAG * L + j] = 1.0 if off else 0.0
        else:
            buf[_F_FLAG * L + j] = 1.0 if (off or buf[_F_FLAG * L + j] != 0.0) else 0.0
        for k, q in ((0, q1), (4, q2), (8, q3), (12, q4)):
            buf[(g + k) * L + j] = q[0]
            buf[(g + k + 1) * L + j] = q[1]
            buf[(g + k + 2) * L + j] = q[2]
            buf[(g + k + 3) * L + j] = q[3]


@_jit_inline
def _stage_at(buf, k, j):  # pragma: no cover
    """Ball stage tuple of RK4 stage ``k`` of lane ``j`` from the fields ``_F_STAGE`` (the
    true tilt's sine and cosine: the level offset is in the coefficients at hand)."""
    L = LANES
    g = _F_STAGE + 4 * k
    h = g + 16
    return (buf[g * L + j], buf[(g + 1) * L + j], buf[h * L + j], buf[(h + 1) * L + j],
            buf[(g + 2) * L + j], buf[(h + 2) * L + j], buf[(g + 3) * L + j],
            buf[(h + 3) * L + j])


@_jit
def _lanes_step(p, buf, dt, gsin):  # pragma: no cover
    """One physics step of the ``LANES`` rollouts in ``buf`` (three vectorised loops);
    ``gsin`` is ``g sin(static_tilt)``, m/s^2 (:func:`_ball_rk4`'s, computed once per
    block by the caller: a call of ``sin`` per step was 2 % of the step)."""
    _wide_vectors()
    bp = (p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], p[P_STATIC], p[P_HALF])
    inv1k = p[P_INV1K]
    bl = p[P_BACKLASH]
    invh = p[P_TINVH]
    ncell = p[P_TNCELL]
    _axis_lanes(buf, 0, p[P_TMIN0], invh, ncell, bl, p[P_KT], p[P_KB], p[P_JM], p[P_JP],
                p[P_CLO0], p[P_CHI0], dt)
    _axis_lanes(buf, 1, p[P_TMIN1], invh, ncell, bl, p[P_KT], p[P_KB], p[P_JM], p[P_JP],
                p[P_CLO1], p[P_CHI1], dt)
    L = LANES
    for j in range(L):
        x, y, vx, vy, w, stuck, status = _lane_ball(
            bp, gsin, inv1k, buf[S_X * L + j], buf[S_Y * L + j], buf[S_VX * L + j],
            buf[S_VY * L + j], buf[S_SPIN * L + j], buf[S_STUCK * L + j],
            _stage_at(buf, 0, j), _stage_at(buf, 1, j), _stage_at(buf, 2, j),
            _stage_at(buf, 3, j), dt)
        on = buf[S_STATUS * L + j] == 0.0
        buf[S_X * L + j] = x if on else buf[S_X * L + j]
        buf[S_Y * L + j] = y if on else buf[S_Y * L + j]
        buf[S_VX * L + j] = vx if on else buf[S_VX * L + j]
        buf[S_VY * L + j] = vy if on else buf[S_VY * L + j]
        buf[S_SPIN * L + j] = w if on else buf[S_SPIN * L + j]
        buf[S_STUCK * L + j] = stuck if on else buf[S_STUCK * L + j]
        buf[S_STATUS * L + j] = status if on else buf[S_STATUS * L + j]


@_jit
def _lanes_block(p, tab, tf, states, volts, n, dt, r0, buf):  # pragma: no cover
    """``n`` steps of the rollouts ``r0 .. r0 + LANES - 1`` (fewer at the end).

    ``buf`` is the block's work array (``(_N_FIELDS * LANES,)``); it keeps the table
    coefficients of each lane's cells from call to call (a cell of -1 holds none)."""
    L = LANES
    m = min(L, states.shape[0] - r0)
    for j in range(L):
        r = r0 + (j if j < m else 0)  # spare lanes step a copy of the first rollout
        for k in range(STATE_LEN):
            buf[k * L + j] = states[r, k]
        for a in range(2):
            raw = volts[r, a]
            buf[(_F_RAW + a) * L + j] = raw
            buf[(_F_V + a) * L + j] = motor_voltage_core(p[P_VLIM], p[P_VDZ],
                                                         raw * p[P_GAIN0 + a])
        for a in range(2):
            buf[(_F_NEXT + a) * L + j] = _lane_cell(states[r, S_TC + a], p[P_TMIN0 + a],
                                                    p[P_TINVH], p[P_TNCELL])[0]
    s = np.empty(STATE_LEN)
    invh = p[P_TINVH]
    ncell = p[P_TNCELL]
    gsin = p[P_G] * math.sin(p[P_STATIC])
    for _ in range(n):
        for k in range(STATE_LEN * L):
            buf[_F_OLD * L + k] = buf[k]
        # the coefficients of each crank's cell, where it moved to another
        for a in range(2):
            for j in range(L):
                i = buf[(_F_NEXT + a) * L + j]
                if i != buf[(_F_CELL + a) * L + j]:
                    buf[(_F_CELL + a) * L + j] = i
                    b = (a * int(ncell) + int(i)) * _CELL
                    f = (_F_COEF + a * _CELL) * L + j
                    for c in range(_CELL):
                        buf[f + c * L] = tf[b + c]
                    # the sine and cosine rows of the true tilt (linkage tilt + level
                    # offset): the angle sum on the coefficients, once per cell change
                    so = p[P_SOFF0 + 2 * a]
                    co = p[P_COFF0 + 2 * a]
                    for c in range(_ROW):
                        sn = tf[b + T_SIN * _ROW + c]
                        cs = tf[b + T_COS * _ROW + c]
                        buf[f + (T_SIN * _ROW + c) * L] = sn * co + cs * so
                        buf[f + (T_COS * _ROW + c) * L] = cs * co - sn * so
        _lanes_step(p, buf, dt, gsin)
        for j in range(L):
            if buf[_F_FLAG * L + j] != 0.0:
                for k in range(STATE_LEN):
                    s[k] = buf[(_F_OLD + k) * L + j]
                plant_steps(p, tab, s, buf[_F_RAW * L + j], buf[(_F_RAW + 1) * L + j], 1, dt)
                for k in range(STATE_LEN):
                    buf[k * L + j] = s[k]
                for a in range(2):
                    buf[(_F_NEXT + a) * L + j] = _lane_cell(s[S_TC + a], p[P_TMIN0 + a], invh,
                                                            ncell)[0]
    for j in range(m):
        for k in range(STATE_LEN):
            states[r0 + j, k] = buf[k * L + j]


WORK_ALIGN = 64
"""Byte alignment of :func:`batch_work`'s array: a cache line, the size of an AVX-512 vector.

Every field of a block is then a whole number of vectors on cache-line boundaries.  numpy's
own large arrays start 16 bytes into a page (glibc's ``mmap`` chunks), so every vector load
of the lanes crossed two cache lines: the aligned work array was 8-10 % faster (1000
rollouts, CPU time, the same kernel interleaved with offsets 0, 16 and 32 bytes)."""


def batch_work(n: int) -> np.ndarray:
    """A work array for :func:`batch_steps` of ``n`` rollouts: ``(blocks, _N_FIELDS * LANES)``,
    its first element on a :data:`WORK_ALIGN` boundary.

    It holds no state of the rollouts, only the blocks' scratch fields and the linkage
    coefficients they last used (for one table: give each table its own work array).

    Examples
    --------
    >>> w = batch_work(100)
    >>> w.shape[0] == -(-100 // LANES), w.ctypes.data % WORK_ALIGN
    (True, 0)
    """
    shape = (-(-n // LANES), _N_FIELDS * LANES)
    size = shape[0] * shape[1]
    pad = WORK_ALIGN // 8
    raw = np.empty(size + pad)
    start = (-raw.ctypes.data % WORK_ALIGN) // 8  # float64 start 8-byte aligned
    work = raw[start:start + size].reshape(shape)
    work[...] = -1.0
    return work


@_jit
def batch_steps(p, tab, states, volts, n, dt, work):  # pragma: no cover
    """``n`` steps of every rollout (rows of ``states``) at its voltages ``volts[r]``.

    The same steps as :func:`plant_steps` on each row (to round-off: see the note above
    :data:`LANES`), ``LANES`` rollouts at a time in vectorised loops; ``work`` from
    :func:`batch_work` for this table and this many rollouts."""
    tf = tab.ravel()
    for b in range(work.shape[0]):
        _lanes_block(p, tab, tf, states, volts, n, dt, b * LANES, work[b])


@numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH, parallel=True)
def batch_steps_parallel(p, tab, states, volts, n, dt, work):  # pragma: no cover
    """:func:`batch_steps` with the blocks of rollouts shared among numba's threads
    (``prange``).

    Each block is stepped by exactly the same code as in :func:`batch_steps`, so the
    result is the same bit for bit, whatever the thread count (``NUMBA_NUM_THREADS``)."""
    tf = tab.ravel()
    for b in numba.prange(work.shape[0]):
        _lanes_block(p, tab, tf, states, volts, n, dt, b * LANES, work[b])


R_BALL = 0
"""Index in :func:`step_read`'s output of the ball's (x, y), m, then (vx, vy) at 2, m/s."""
R_READINGS = 4
"""Index in :func:`step_read`'s output where :func:`readings`' eight values start."""
N_READ = 12
"""Length of :func:`step_read`'s output."""


@_jit
def step_read(p, tab, s, v0, v1, n, dt, out):  # pragma: no cover
    """:func:`plant_steps`, then the readings a controller needs, in one call (numba).

    ``out`` (``N_READ``,): ball position and velocity (``R_BALL``: x, y, vx, vy), then
    :func:`readings` (``R_READINGS``: tilt, tilt rate, encoder tilt, encoder counts)."""
    plant_steps(p, tab, s, v0, v1, n, dt)
    out[0] = s[S_X]
    out[1] = s[S_Y]
    out[2] = s[S_VX]
    out[3] = s[S_VY]
    readings(p, s, out[R_READINGS:])


@_jit
def ball_rollout(bp, s, bs_all, dt, rec):  # pragma: no cover
    """Ball-only rollout on prescribed stages ``bs_all`` (n, 4, 8); rec[i] = state before step i."""
    n = bs_all.shape[0]
    for i in range(n):
        _put_row(rec, i, s)
        q = bs_all
        res = _ball_rk4(bp, s[S_X], s[S_Y], s[S_VX], s[S_VY], s[S_SPIN], s[S_STUCK],
                        (q[i, 0, 0], q[i, 0, 1], q[i, 0, 2], q[i, 0, 3], q[i, 0, 4], q[i, 0, 5],
                         q[i, 0, 6], q[i, 0, 7]),
                        (q[i, 1, 0], q[i, 1, 1], q[i, 1, 2], q[i, 1, 3], q[i, 1, 4], q[i, 1, 5],
                         q[i, 1, 6], q[i, 1, 7]),
                        (q[i, 2, 0], q[i, 2, 1], q[i, 2, 2], q[i, 2, 3], q[i, 2, 4], q[i, 2, 5],
                         q[i, 2, 6], q[i, 2, 7]),
                        (q[i, 3, 0], q[i, 3, 1], q[i, 3, 2], q[i, 3, 3], q[i, 3, 4], q[i, 3, 5],
                         q[i, 3, 6], q[i, 3, 7]),
                        dt)
        s[S_X], s[S_Y], s[S_VX], s[S_VY], s[S_SPIN], s[S_STUCK], s[S_STATUS] = res
        if s[S_STATUS] != 0.0:
            _put_row(rec, i + 1, s)
            return i + 1
    _put_row(rec, n, s)
    return n


@_jit
def readings(p, s, out):  # pragma: no cover
    """Plant readings from the state through the exact linkage, into ``out`` (8,):
    true tilt (2), tilt rate (2), encoder tilt (2), encoder counts (2)."""
    res = p[P_RES]
    for a in range(2):
        d, lev, rod = p[P_D0 + a], p[P_L0 + a], p[P_ROD0 + a]
        tc = s[S_TC + a]
        sphi, cphi, f1, _ = linkage_core(d, lev, rod, math.sin(tc), math.cos(tc))
        out[a] = math.atan2(sphi, cphi) + p[P_OFF0 + a]
        out[2 + a] = f1 * s[S_WC + a]
        counts = np.rint(tc / res)
        out[6 + a] = counts
        th = counts * res if p[P_QUANT] != 0.0 else tc
        sm, cm, _, _ = linkage_core(d, lev, rod, math.sin(th), math.cos(th))
        out[4 + a] = math.atan2(sm, cm)


__all__ = [
    "FASTMATH",
    "N_CONTINUOUS",
    "N_PACKED",
    "N_READ",
    "R_BALL",
    "R_READINGS",
    "ROLL_EPS",
    "STATE_LEN",
    "TABLE_DEGREE",
    "TABLE_MARGIN",
    "TABLE_STEP",
    "ball_core",
    "ball_many",
    "ball_params",
    "ball_rollout",
    "batch_steps",
    "batch_steps_parallel",
    "batch_work",
    "crank_core",
    "crank_many",
    "geometry",
    "linkage_core",
    "linkage_many",
    "linkage_table",
    "motor_voltage_core",
    "packed_params",
    "plant_derivative",
    "plant_record",
    "plant_steps",
    "poly7",
    "readings",
    "step_read",
    "table_cell",
    "table_core",
]
