"""The simulated plant: ball + plate + crank linkages + geared DC motors.

Fixed-step classical RK4 at ``params.rates.physics_hz`` (1 kHz by default), in
numba-compiled kernels (``@njit(cache=True)``): one rollout runs a few thousand
times faster than real time, a batch of rollouts is a plain loop over them.  The
inner loop reads the exact linkage from a polynomial table
(:func:`ballplate.model.dynamics.linkage_table`, 1e-12 accurate); the readings use the
exact linkage itself.

The plate does not feel the ball (the reaction is a few per cent, see
:func:`ballplate.model.dynamics.ball_reaction_ratio`), so each step first integrates
the two motor axes with RK4 and records the plate's tilt, rate and angular
acceleration at the four RK4 stages, then integrates the ball with RK4 on those
stage values.  This is exactly the RK4 step of the coupled system, and it lets
the prescribed-tilt mode (:func:`simulate_tilt`) share the ball integrator.

Discrete events are handled at step boundaries (their timing error is below one
1 ms step): gear backlash contact and separation (inelastic impact that
conserves angular momentum), the mechanical tilt stops (inelastic), the ball's
stick/slip (static friction) and the ball leaving the plate.

Ways to drive it: :class:`Plant` (motor voltages, step by step),
:func:`simulate_voltage` (a voltage function of time), :func:`simulate_tilt`
(a prescribed plate-angle trajectory, ball only) and :class:`BatchPlant`
(many rollouts stepped together).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from ballplate.model import dynamics as dyn
from ballplate.model.dynamics import (
    P_BACKLASH,
    P_CHI0,
    P_CLO0,
    P_COFF0,
    P_COFF1,
    P_D0,
    P_G,
    P_H,
    P_HALF,
    P_JM,
    P_JP,
    P_K,
    P_KB,
    P_KT,
    P_L0,
    P_MU,
    P_OFF0,
    P_QUANT,
    P_R,
    P_RES,
    P_ROD0,
    P_SOFF0,
    P_SOFF1,
    P_STATIC,
    P_TINVH,
    P_TMIN0,
    P_TNCELL,
    P_VDZ,
    P_VLIM,
    ROLL_EPS,
    T_COS,
    T_F1,
    T_F2,
    T_G,
    T_H,
    T_SIN,
    ball_core,
    linkage_core,
    motor_voltage_core,
    poly7,
    table_cell,
)
from ballplate.results import RunResult

if TYPE_CHECKING:
    from ballplate.model.params import RigParams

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

STATUS_OK = 0
STATUS_EDGE = 1
STATUS_LIFTOFF = 2
_STATUS_TEXT = {STATUS_OK: "ok", STATUS_EDGE: "ball_left_plate", STATUS_LIFTOFF: "ball_left_plate"}
_STATUS_DETAIL = {
    STATUS_OK: "",
    STATUS_EDGE: "the ball's centre went past the plate's edge (plate.half_width)",
    STATUS_LIFTOFF: "the plate pulled away faster than gravity: the ball lifted off",
}


# ---- kernels ------------------------------------------------------------------------
# Performance note: helpers inlined into the step loop take scalars and tuples (numba may
# add reference counting to inlined calls with array arguments); the one exception,
# _row (a read of the linkage table), was measured with bench/bench_plant.py to cost
# nothing.  The state and parameter arrays are indexed in the top-level kernels.
_inline = numba.njit(cache=True, error_model="numpy", fastmath=dyn.FASTMATH, inline="always")
_kernel = numba.njit(cache=True, error_model="numpy", fastmath=dyn.FASTMATH)


@_inline
def _row(tab, a, i, r, u, u2, u4):  # pragma: no cover
    """Row ``r`` (``T_*``) of the linkage table of axis ``a``, cell ``i``, at ``u``."""
    return poly7(tab[a, i, r, 0], tab[a, i, r, 1], tab[a, i, r, 2], tab[a, i, r, 3],
                 tab[a, i, r, 4], tab[a, i, r, 5], tab[a, i, r, 6], tab[a, i, r, 7], u, u2, u4)


@_inline
def _acc(g, r, k, h, mu, x, y, vx, vy, w, b):  # pragma: no cover
    return ball_core(g, r, k, h, mu, x, y, vx, vy, w, b[0], b[1], b[2], b[3], b[4], b[5], b[6],
                     b[7])


@_inline
def _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, f, vx, vy, ax, ay, dw,
                b):  # pragma: no cover
    """One inner RK4 stage of the ball: the state ``s0 + f * (vx, vy, ax, ay, dw)``
    and its derivatives on plate stage ``b``; returns ``(vx, vy, ax, ay, spin_dot)``."""
    vxs = vx0 + f * ax
    vys = vy0 + f * ay
    axs, ays, dws, _ = _acc(g, r, k, h, mu, x0 + f * vx, y0 + f * vy, vxs, vys, w0 + f * dw, b)
    return vxs, vys, axs, ays, dws


@_inline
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
    hd = 0.5 * dt
    vx2, vy2, ax2, ay2, dw2 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, hd,
                                          vx0, vy0, ax1, ay1, dw1, b1)
    vx3, vy3, ax3, ay3, dw3 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, hd,
                                          vx2, vy2, ax2, ay2, dw2, b2)
    vx4, vy4, ax4, ay4, dw4 = _ball_stage(g, r, k, h, mu, x0, y0, vx0, vy0, w0, dt,
                                          vx3, vy3, ax3, ay3, dw3, b3)
    h6 = dt / 6.0
    x = x0 + h6 * (vx0 + 2.0 * vx2 + 2.0 * vx3 + vx4)
    y = y0 + h6 * (vy0 + 2.0 * vy2 + 2.0 * vy3 + vy4)
    vx = vx0 + h6 * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4)
    vy = vy0 + h6 * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4)
    w = w0 + h6 * (dw1 + 2.0 * dw2 + 2.0 * dw3 + dw4)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)
            and math.isfinite(w)):
        # cannot happen while the ball is on the plate; never hand out NaN
        return x0, y0, vx0, vy0, w0, stuck, STATUS_LIFTOFF
    status = STATUS_EDGE if (abs(x) > half or abs(y) > half) else STATUS_OK
    return x, y, vx, vy, w, stuck, status


@_inline
def _stage(s0, c0, r0, a0, s1, c1, r1, a1, so0, co0, so1, co1):  # pragma: no cover
    """Axis stage values -> ball stage tuple, with the level offset added to the tilt."""
    return (s0 * co0 + c0 * so0, c0 * co0 - s0 * so0, s1 * co1 + c1 * so1, c1 * co1 - s1 * so1,
            r0, r1, a0, a1)


def _ball_params(p: np.ndarray) -> tuple:
    return (p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], p[P_STATIC], p[P_HALF])


@_kernel
def _plant_steps(p, tab, s, v0, v1, n, dt):  # pragma: no cover
    """``n`` physics steps of one rollout at constant voltages ``v0, v1``; returns ``n``.

    Per step: RK4 of each motor axis (rigid gearbox, or the two sides of the
    backlash apart), the plate's tilt quantities at the four RK4 stages, then
    RK4 of the ball on them (:func:`_ball_rk4`).  Once the ball has left the
    plate (``s[S_STATUS] != 0``) the motors and the plate keep integrating and
    the ball's state stays where it left (the ball is gone; nothing is NaN).
    """
    bp = (p[P_G], p[P_R], p[P_K], p[P_H], p[P_MU], p[P_STATIC], p[P_HALF])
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
                tau = kt * v - kb * wm
                if engaged:
                    ginv = _row(tab, a, i, T_G, u, u2, u4)
                    dwc = (tau - jp * f1 * f2 * wc * wc) * ginv
                    dwm = dwc
                else:
                    ratio = _row(tab, a, i, T_H, u, u2, u4)
                    dwm = tau / jm
                    dwc = -ratio * wc * wc
                c = 4 * a
                st[j, c] = _row(tab, a, i, T_SIN, u, u2, u4)
                st[j, c + 1] = _row(tab, a, i, T_COS, u, u2, u4)
                st[j, c + 2] = f1 * wc
                st[j, c + 3] = f1 * dwc + f2 * wc * wc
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


@_kernel
def _plant_record(p, tab, s, volts, dt, rec):  # pragma: no cover
    """Step through ``volts`` (n, 2), one per physics step; rec[i] = state before step i.

    Returns the steps recorded: ``n``, or fewer when the ball leaves the plate
    (the run ends there, ``rec[i]`` being the state at the exit)."""
    n = volts.shape[0]
    for i in range(n):
        rec[i, :] = s
        if s[S_STATUS] != 0.0:
            return i
        _plant_steps(p, tab, s, volts[i, 0], volts[i, 1], 1, dt)
    rec[n, :] = s
    return n


@_kernel
def _batch_steps(p, tab, states, volts, n, dt):  # pragma: no cover
    for r in range(states.shape[0]):
        _plant_steps(p, tab, states[r], volts[r, 0], volts[r, 1], n, dt)


@_kernel
def _ball_rollout(bp, s, bs_all, dt, rec):  # pragma: no cover
    """Ball-only rollout on prescribed stages ``bs_all`` (n, 4, 8); rec[i] = state before step i."""
    n = bs_all.shape[0]
    for i in range(n):
        rec[i, :] = s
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
            rec[i + 1, :] = s
            return i + 1
    rec[n, :] = s
    return n


@_kernel
def _readings(p, s, out):  # pragma: no cover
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


# ---- helpers -------------------------------------------------------------------------
def _vec2(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    return arr


def _whole_steps(n_steps: Any) -> int:
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 0:
        raise ValueError(
            f"n_steps must be a whole number of physics steps (int >= 0), got {n_steps!r}"
        )
    return int(n_steps)


def steps_for(params: RigParams, duration: float) -> int:
    """Number of physics steps in ``duration`` (s); raises unless it is a whole number.

    Raises
    ------
    ValueError
        When ``duration`` is negative or not a multiple of ``1 / rates.physics_hz``.
    """
    n = duration * params.rates.physics_hz
    if not math.isfinite(n) or n < 0 or abs(n - round(n)) > 1e-6:
        raise ValueError(
            f"duration {duration!r} s is not a whole number of physics steps "
            f"({params.physics_dt:g} s each, rates.physics_hz = {params.rates.physics_hz:g})"
        )
    return int(round(n))


def _initial_state(params: RigParams, p: np.ndarray, rng: np.random.Generator, ball_pos,
                   ball_vel, crank, spin: float) -> np.ndarray:
    s = np.zeros(STATE_LEN)
    s[S_X:S_Y + 1] = _vec2(ball_pos, "ball_pos")
    s[S_VX:S_VY + 1] = _vec2(ball_vel, "ball_vel")
    s[S_SPIN] = float(spin)
    c = _vec2(crank, "crank")
    lo = np.array([p[P_CLO0], p[P_CLO0 + 2]])
    hi = np.array([p[P_CHI0], p[P_CHI0 + 2]])
    if np.any(c < lo) or np.any(c > hi):
        raise ValueError(
            f"crank angles {c.tolist()} rad are past the tilt stops (limits.tilt_max = "
            f"{params.limits.tilt_max:g} rad -> crank {lo.tolist()}..{hi.tolist()} rad)"
        )
    s[S_TC:S_TC + 2] = c
    b = p[dyn.P_BACKLASH]
    if b > 0.0:
        # where in the play the gearbox sits at the start: unknown on a rig, drawn here
        s[S_TM:S_TM + 2] = c + rng.uniform(-0.5 * b, 0.5 * b, size=2)
        s[S_MODE:S_MODE + 2] = 0.0
    else:
        s[S_TM:S_TM + 2] = c
        s[S_MODE:S_MODE + 2] = 1.0
    if abs(s[S_X]) > params.plate.half_width or abs(s[S_Y]) > params.plate.half_width:
        s[S_STATUS] = STATUS_EDGE
    return s


def _tilt_of(params: RigParams, crank: np.ndarray) -> np.ndarray:
    return dyn.tilt_from_crank(params, crank) + np.asarray(params.imperfections.level_offset)


def _measured_of(params: RigParams, crank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    res = params.encoder.resolution
    counts = np.rint(np.asarray(crank) / res).astype(np.int64)
    if params.imperfections.encoder_quantisation:
        return dyn.tilt_from_crank(params, counts * res), counts
    return dyn.tilt_from_crank(params, crank), counts


# ---- Plant --------------------------------------------------------------------------
class Plant:
    """One simulated rig, driven by motor voltages (docs/develop.md, "Plant").

    Parameters
    ----------
    params : RigParams
        The rig; ``params.ideal()`` for the ideal model.
    seed : int
        Seed of the plant's random generator: it draws where in the gear play
        each gearbox starts (backlash on).  Same seed, same run.
    ball_pos, ball_vel : (2,)
        Initial ball position (m) and velocity (m/s), plate frame.
    crank : (2,)
        Initial crank angles, rad (0 = level linkage; the encoders count from here).
    spin : float
        Initial ball spin about the plate normal, rad/s.
    """

    def __init__(self, params: RigParams, seed: int = 0, ball_pos=(0.0, 0.0),
                 ball_vel=(0.0, 0.0), crank=(0.0, 0.0), spin: float = 0.0) -> None:
        self.params = params
        self._p = dyn.packed_params(params)
        self._tab = dyn.linkage_table(params, self._p)
        self._dt = params.physics_dt
        self.reset(ball_pos, ball_vel, crank, seed=seed, spin=spin)

    def reset(self, ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), crank=(0.0, 0.0),
              seed: int | None = None, spin: float = 0.0) -> None:
        """Start again at ``t = 0`` (the seed given, else the constructor's seed)."""
        if seed is not None:
            self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        self._s = _initial_state(self.params, self._p, rng, ball_pos, ball_vel, crank, spin)
        self._steps = 0
        self._read = np.empty(8)
        self._read_at = -1

    def _readout(self) -> np.ndarray:
        if self._read_at != self._steps:
            _readings(self._p, self._s, self._read)
            self._read_at = self._steps
        return self._read

    # -- stepping
    def step(self, voltage, n_steps: int = 1) -> None:
        """Advance ``n_steps`` physics steps holding the motor voltages (zero-order hold).

        Parameters
        ----------
        voltage : (2,)
            Motor voltages (X motor, Y motor), V; saturated at ``motor.voltage_limit``.
        n_steps : int
            Whole physics steps (``1 / rates.physics_hz`` s each).  After the ball
            has left the plate (:attr:`status` ``"ball_left_plate"``) the plate and
            the motors keep integrating (so a controller can still level the
            plate); the ball's readings stay where it left, finite.
        """
        try:
            if len(voltage) != 2:
                raise TypeError
            v0 = float(voltage[0])
            v1 = float(voltage[1])
        except (TypeError, ValueError):
            raise ValueError(f"voltage must be two finite numbers, got {voltage!r}") from None
        if not (math.isfinite(v0) and math.isfinite(v1)):
            raise ValueError(f"voltage must be two finite numbers, got {voltage!r}")
        n = n_steps if type(n_steps) is int and n_steps >= 0 else _whole_steps(n_steps)
        if n == 0:
            return
        self._steps += _plant_steps(self._p, self._tab, self._s, v0, v1, n, self._dt)

    def advance(self, voltage, duration: float) -> None:
        """Advance ``duration`` s (a whole number of physics steps, checked)."""
        self.step(voltage, steps_for(self.params, duration))

    # -- readings
    @property
    def t(self) -> float:
        """Simulated time, s."""
        return self._steps * self._dt

    @property
    def status(self) -> str:
        """``"ok"`` or ``"ball_left_plate"`` (for good: the ball is gone, its readings
        stay at the exit point; the plate and motors go on, see :meth:`step`)."""
        return _STATUS_TEXT[int(self._s[S_STATUS])]

    @property
    def status_detail(self) -> str:
        """Why the ball left the plate, in words (empty while ``"ok"``)."""
        return _STATUS_DETAIL[int(self._s[S_STATUS])]

    @property
    def state(self) -> np.ndarray:
        """Copy of the state vector (layout ``S_*`` of this module)."""
        return self._s.copy()

    def ball_position(self) -> np.ndarray:
        """Ball position (x, y), plate frame, m."""
        return self._s[S_X:S_Y + 1].copy()

    def ball_velocity(self) -> np.ndarray:
        """Ball velocity relative to the plate, plate frame, m/s."""
        return self._s[S_VX:S_VY + 1].copy()

    def ball_spin(self) -> float:
        """Ball spin about the plate normal relative to the plate, rad/s."""
        return float(self._s[S_SPIN])

    def crank_angle(self) -> np.ndarray:
        """True crank (encoder shaft) angles, rad."""
        return self._s[S_TC:S_TC + 2].copy()

    def crank_rate(self) -> np.ndarray:
        """Crank rates, rad/s."""
        return self._s[S_WC:S_WC + 2].copy()

    def motor_angle(self) -> np.ndarray:
        """Gearbox output angle on the motor side of the backlash, rad."""
        return self._s[S_TM:S_TM + 2].copy()

    def tilt(self) -> np.ndarray:
        """True plate tilt (alpha, beta), rad: exact linkage + level offset."""
        return self._readout()[0:2].copy()

    def tilt_rate(self) -> np.ndarray:
        """(alpha_dot, beta_dot), rad/s."""
        return self._readout()[2:4].copy()

    def encoder_counts(self) -> np.ndarray:
        """Encoder counts (int64, (2,)) of the crank shafts, zero at the start crank angle 0."""
        return self._readout()[6:8].astype(np.int64)

    def measured_tilt(self) -> np.ndarray:
        """Tilt (alpha, beta) the encoders see, rad: whole counts (if quantisation is on)
        through the exact linkage, without the level offset (the encoders cannot see it)."""
        return self._readout()[4:6].copy()

    def ball_center_world(self) -> np.ndarray:
        """Ball centre in world coordinates (docs/develop.md), (3,), m (once the ball has
        left the plate: where its exit point is on the plate now)."""
        return dyn.ball_center_world(self.params, self.ball_position(), self.tilt())


# ---- BatchPlant ----------------------------------------------------------------------
class BatchPlant:
    """``n`` independent rollouts of the same rig stepped together (one numba loop).

    Parameters
    ----------
    params : RigParams
    n : int
        Number of rollouts.
    seed : int
        Seed of the batch's generator (initial gear-play positions).
    ball_pos, ball_vel : (2,) or (n, 2)
        Initial ball positions and velocities, m and m/s.
    crank : (2,) or (n, 2)
        Initial crank angles, rad.
    """

    def __init__(self, params: RigParams, n: int, seed: int = 0, ball_pos=(0.0, 0.0),
                 ball_vel=(0.0, 0.0), crank=(0.0, 0.0)) -> None:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n must be a positive whole number of rollouts, got {n!r}")
        self.params = params
        self.n = int(n)
        self._p = dyn.packed_params(params)
        self._tab = dyn.linkage_table(params, self._p)
        self._dt = params.physics_dt
        rng = np.random.default_rng(seed)
        bp = np.broadcast_to(np.asarray(ball_pos, float), (self.n, 2))
        bv = np.broadcast_to(np.asarray(ball_vel, float), (self.n, 2))
        cr = np.broadcast_to(np.asarray(crank, float), (self.n, 2))
        self._s = np.stack([_initial_state(params, self._p, rng, bp[i], bv[i], cr[i], 0.0)
                            for i in range(self.n)])
        self._steps = 0

    def step(self, voltage, n_steps: int = 1) -> None:
        """Advance every rollout ``n_steps`` physics steps at voltages (2,) or (n, 2), V."""
        v = np.ascontiguousarray(np.broadcast_to(np.asarray(voltage, float), (self.n, 2)))
        if not np.all(np.isfinite(v)):
            raise ValueError("voltage must be finite")
        n = _whole_steps(n_steps)
        _batch_steps(self._p, self._tab, self._s, v, n, self._dt)
        self._steps += n

    @property
    def t(self) -> np.ndarray:
        """Simulated time of each rollout, s, (n,) (all equal: a rollout whose ball has
        left the plate keeps stepping its plate and motors, as :class:`Plant` does)."""
        return np.full(self.n, self._steps * self._dt)

    @property
    def status(self) -> list[str]:
        """Status per rollout."""
        return [_STATUS_TEXT[int(c)] for c in self._s[:, S_STATUS]]

    @property
    def state(self) -> np.ndarray:
        """Copy of the states, (n, STATE_LEN)."""
        return self._s.copy()

    def ball_position(self) -> np.ndarray:
        """(n, 2) ball positions, m."""
        return self._s[:, S_X:S_Y + 1].copy()

    def ball_velocity(self) -> np.ndarray:
        """(n, 2) ball velocities, m/s."""
        return self._s[:, S_VX:S_VY + 1].copy()

    def crank_angle(self) -> np.ndarray:
        """(n, 2) crank angles, rad."""
        return self._s[:, S_TC:S_TC + 2].copy()

    def tilt(self) -> np.ndarray:
        """(n, 2) true tilts, rad."""
        return _tilt_of(self.params, self._s[:, S_TC:S_TC + 2])

    def tilt_rate(self) -> np.ndarray:
        """(n, 2) tilt rates, rad/s."""
        return dyn.linkage_slope(self.params, self._s[:, S_TC:S_TC + 2]) * self._s[:, S_WC:S_WC + 2]

    def measured_tilt(self) -> np.ndarray:
        """(n, 2) encoder tilts, rad."""
        return _measured_of(self.params, self._s[:, S_TC:S_TC + 2])[0]


# ---- results ---------------------------------------------------------------------------
def _result_from_states(params: RigParams, rec: np.ndarray, dt: float, status: int,
                        volts: np.ndarray | None) -> RunResult:
    n = rec.shape[0]
    t = np.arange(n) * dt
    crank = rec[:, S_TC:S_TC + 2]
    tilt = _tilt_of(params, crank)
    slope = dyn.linkage_slope(params, crank)
    rate = slope * rec[:, S_WC:S_WC + 2]
    meas = _measured_of(params, crank)[0]
    sig = {
        "x": rec[:, S_X], "y": rec[:, S_Y], "vx": rec[:, S_VX], "vy": rec[:, S_VY],
        "spin": rec[:, S_SPIN], "alpha": tilt[:, 0], "beta": tilt[:, 1],
        "alpha_rate": rate[:, 0], "beta_rate": rate[:, 1],
        "crank0": crank[:, 0], "crank1": crank[:, 1],
        "motor0": rec[:, S_TM], "motor1": rec[:, S_TM + 1],
        "measured_alpha": meas[:, 0], "measured_beta": meas[:, 1],
    }
    if volts is not None:
        v = np.vstack([volts, volts[-1:]])[:n] if len(volts) else np.zeros((n, 2))
        sig["voltage0"] = v[:, 0]
        sig["voltage1"] = v[:, 1]
    sig = {"t": t, **{k: np.array(a) for k, a in sig.items()}}
    return RunResult("plant", sig, status=_STATUS_TEXT[status], message=_STATUS_DETAIL[status],
                     meta={"params": params})


def simulate_voltage(params: RigParams, voltage_fn: Callable[[float], Any], duration: float,
                     ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), crank=(0.0, 0.0),
                     seed: int = 0) -> RunResult:
    """Open-loop run driven by motor voltages ``voltage_fn(t) -> (2,)`` V.

    ``voltage_fn`` is sampled at the start of every physics step and held
    (zero-order hold).  ``duration`` must be a whole number of physics steps.

    Returns
    -------
    RunResult
        Kind ``"plant"``: signals at every physics step from ``t = 0``
        (``ballplate.results.PLANT_COLUMNS``), including ``voltage0/1`` (the
        commanded, unsaturated voltages); ``status``, ``message`` (why it ended)
        and ``meta["params"]``.
    """
    n = steps_for(params, duration)
    dt = params.physics_dt
    volts = np.empty((n, 2))
    for i in range(n):
        volts[i] = _vec2(voltage_fn(i * dt), "voltage_fn(t)")
    plant = Plant(params, seed=seed, ball_pos=ball_pos, ball_vel=ball_vel, crank=crank)
    s = plant._s
    rec = np.empty((n + 1, STATE_LEN))
    done = _plant_record(plant._p, plant._tab, s, volts, dt, rec)
    if s[S_STATUS] != 0:
        rec = rec[: done + 1]
        rec[done] = s
    return _result_from_states(params, rec, dt, int(s[S_STATUS]), volts)


def simulate_tilt(params: RigParams, tilt_fn: Callable[[float], Any], duration: float,
                  ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), spin: float = 0.0) -> RunResult:
    """Ball on a plate that follows a prescribed trajectory (no motors).

    Parameters
    ----------
    tilt_fn : callable
        ``tilt_fn(t) -> (tilt, tilt_rate, tilt_accel)``, each (2,): the true plate
        tilt (alpha, beta) in rad (level offset included by you), rad/s, rad/s^2.
        Sampled at the RK4 stage times.
    duration : float
        s, a whole number of physics steps.

    Returns
    -------
    RunResult
        Kind ``"plant"``: ball signals and the prescribed tilt; the crank and motor
        signals are absent.
    """
    n = steps_for(params, duration)
    dt = params.physics_dt
    p = dyn.packed_params(params)
    times = np.arange(2 * n + 1) * (0.5 * dt)
    vals = np.empty((2 * n + 1, 3, 2))
    for i, t in enumerate(times):
        out = tilt_fn(float(t))
        if len(out) != 3:
            raise ValueError("tilt_fn(t) must return (tilt, tilt_rate, tilt_accel)")
        for j in range(3):
            vals[i, j] = _vec2(out[j], ("tilt", "tilt_rate", "tilt_accel")[j] + " from tilt_fn")
    stage_idx = np.stack([2 * np.arange(n), 2 * np.arange(n) + 1, 2 * np.arange(n) + 1,
                          2 * np.arange(n) + 2], axis=1)
    v = vals[stage_idx]  # (n, 4, 3, 2)
    bs = np.empty((n, 4, 8))
    bs[..., 0] = np.sin(v[..., 0, 0])
    bs[..., 1] = np.cos(v[..., 0, 0])
    bs[..., 2] = np.sin(v[..., 0, 1])
    bs[..., 3] = np.cos(v[..., 0, 1])
    bs[..., 4:6] = v[..., 1, :]
    bs[..., 6:8] = v[..., 2, :]
    s = np.zeros(STATE_LEN)
    s[S_X:S_Y + 1] = _vec2(ball_pos, "ball_pos")
    s[S_VX:S_VY + 1] = _vec2(ball_vel, "ball_vel")
    s[S_SPIN] = float(spin)
    rec = np.empty((n + 1, STATE_LEN))
    done = _ball_rollout(_ball_params(p), s, np.ascontiguousarray(bs), dt, rec)
    rec = rec[: done + 1]
    m = rec.shape[0]
    tv = vals[0:2 * m:2]
    sig = {
        "x": rec[:, S_X], "y": rec[:, S_Y], "vx": rec[:, S_VX], "vy": rec[:, S_VY],
        "spin": rec[:, S_SPIN], "alpha": tv[:, 0, 0], "beta": tv[:, 0, 1],
        "alpha_rate": tv[:, 1, 0], "beta_rate": tv[:, 1, 1],
        "alpha_accel": tv[:, 2, 0], "beta_accel": tv[:, 2, 1],
    }
    sig = {"t": np.arange(m) * dt, **{k: np.array(a) for k, a in sig.items()}}
    st = int(s[S_STATUS])
    return RunResult("plant", sig, status=_STATUS_TEXT[st], message=_STATUS_DETAIL[st],
                     meta={"params": params})


__all__ = [
    "STATE_LEN",
    "BatchPlant",
    "Plant",
    "simulate_tilt",
    "simulate_voltage",
    "steps_for",
]
