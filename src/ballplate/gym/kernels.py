"""The numba kernel of the learning environments: N rigs, one control period each, in one call.

One control period of one rig is what the closed loop does between two camera
frames: the board's inner loop (:class:`ballplate.rig.firmware.Firmware`: clamp,
slew, crank reference through the exact linkage of eq. 1, per-axis PID on the
encoders at ``rates.inner_hz``) drives the plant (:func:`ballplate.model.kernels.plant_steps`,
the one plant integrator, unchanged) for ``inner_per_control`` inner periods,
then the estimator's view of the ball is formed and the reward is computed.
``tests/gym/test_kernels.py`` checks the inner loop here against ``Firmware``
driving ``Plant`` (the Python path of the simulated rig).

Per-rig arrays (first axis = rig): packed parameters ``p`` (rows of
:func:`ballplate.model.kernels.packed_params`), plant states ``s``, firmware
states ``fw`` (indices ``F_*``), the history of ball states at the inner rate
``hist`` (a ring of ``HIST_LEN`` inner periods, for the camera latency), the
per-rig observation model ``obsm`` (indices ``O_*``), the pre-drawn noise
``noise`` (rig, step, 4), the task ``task`` (indices ``K_*``) and the step
counter ``k``.  Shared: the linkage table ``tab``, the inner gains ``gains``
(per axis ``kp, ki, kd, tf, b, tt`` on the crank angle) and the configuration
``cfg`` (indices ``C_*``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ballplate.model.kernels import (
    FASTMATH,
    P_D0,
    P_L0,
    P_QUANT,
    P_RES,
    P_ROD0,
    S_STATUS,
    S_TC,
    S_VX,
    S_VY,
    S_X,
    S_Y,
    crank_core,
    linkage_core,
    plant_steps,
)

_jit = numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH)

# ---- firmware state (one row per rig) ---------------------------------------------------
F_REF = 0  # slewed plate-angle reference (alpha, beta), rad: 0, 1
F_TGT = 2  # clamped host reference, rad: 2, 3
F_CREF = 4  # crank reference, rad: 4, 5
F_INT = 6  # PID integrators, V: 6, 7
F_DTERM = 8  # PID filtered derivative terms, V: 8, 9
F_U = 10  # last PID outputs, V: 10, 11
F_YPREV = 12  # previous encoder reading, rad: 12, 13
F_FRESH = 14  # 1 until the first PID sample after a reset
FW_LEN = 15

# ---- per-rig observation model ------------------------------------------------------------
O_LAT = 0  # camera latency, whole inner periods
O_BIAS = 1  # calibration bias of the located position (x, y), m: 1, 2
O_SCALE = 3  # calibration scale error of the located position, 1 (1 = none)
O_HEAD = 4  # ring index of the newest history entry
O_INT = 5  # integral of the observed position error (x, y), m s: 5, 6
OBSM_LEN = 7

HIST_LEN = 64
"""History ring length, inner periods (128 ms at 500 Hz): the longest camera latency."""

# ---- task (one row per rig): target(t) = c + r (cos(w t + phi), sin(w t + phi)) ----------
K_CX = 0
K_CY = 1
K_R = 2
K_W = 3
K_PHI = 4
TASK_LEN = 5

# ---- shared configuration -----------------------------------------------------------------
C_TILT_SCALE = 0  # rad per unit action (tilt actions)
C_TILT_MAX = 1  # the board's clamp, rad
C_SLEW = 2  # the board's reference slew per inner period, rad
C_VLIM = 3  # motor voltage limit, V (voltage actions)
C_SPI = 4  # physics steps per inner period
C_IPC = 5  # inner periods per control period
C_DT = 6  # physics step, s
C_INNER_DT = 7  # inner period, s
C_VOLTAGE = 8  # 1: actions are motor voltages, 0: plate-angle references
C_POS_SCALE = 9  # observation scale of positions, m
C_VEL_SCALE = 10  # observation scale of velocities, m/s
C_OBS_CLIP = 11  # observations are clipped to +- this
C_R_FAR = 12  # reward: distance scale of the linear term, m
C_R_NEAR = 13  # reward: distance scale of the precision term, m
C_R_RATE = 14  # reward: weight of the squared action change
C_HORIZON = 15  # steps of pre-drawn noise (the noise index wraps after it)
C_INT_SCALE = 16  # observation scale of the error integral, m s
C_INT_MAX = 17  # the error integral is clipped to +- this, m s
CFG_LEN = 18

OBS_LEN = 12
"""Observation: error (2), velocity error (2), encoder tilt (2), target (2), target velocity
(2), error integral (2) (:data:`ballplate.control.policy.OBS_NAMES`)."""


@_jit
def target_at(task, t):  # pragma: no cover - compiled
    """Target position and velocity of one rig's task at ``t`` s: (x, y, vx, vy), m and m/s."""
    r = task[K_R]
    if r == 0.0:
        return task[K_CX], task[K_CY], 0.0, 0.0
    w = task[K_W]
    a = w * t + task[K_PHI]
    c = math.cos(a)
    s = math.sin(a)
    return task[K_CX] + r * c, task[K_CY] + r * s, -r * w * s, r * w * c


@_jit
def encoder_reading(p, s, a):  # pragma: no cover - compiled
    """Crank angle of axis ``a`` as the encoder reads it, rad (whole counts when quantising)."""
    tc = s[S_TC + a]
    if p[P_QUANT] != 0.0:
        res = p[P_RES]
        return np.rint(tc / res) * res
    return tc


@_jit
def inner_tick(p, fw, gains, cfg, c0, c1):  # pragma: no cover - compiled
    """One inner period of the board firmware on encoder readings ``c0, c1``; volts (V).

    The same steps as :meth:`ballplate.rig.firmware.Firmware.tick` in closed-loop mode:
    slew the reference towards the target, the crank reference through the exact
    inverse linkage (eq. 1), then the per-axis PID of :class:`ballplate.control.pid.PID`
    (backward Euler, derivative on the measurement, back-calculation anti-windup,
    bumpless first sample) on the crank angle.
    """
    step = cfg[C_SLEW]
    moved = False
    for a in range(2):
        d = fw[F_TGT + a] - fw[F_REF + a]
        if d != 0.0:
            fw[F_REF + a] += min(max(d, -step), step)
            moved = True
    if moved:
        for a in range(2):
            fw[F_CREF + a] = crank_core(p[P_D0 + a], p[P_L0 + a], p[P_ROD0 + a], fw[F_REF + a])
    vlim = cfg[C_VLIM]
    dt = cfg[C_INNER_DT]
    fresh = fw[F_FRESH] != 0.0
    fw[F_FRESH] = 0.0
    v0 = 0.0
    v1 = 0.0
    for a in range(2):
        y = c0 if a == 0 else c1
        r = fw[F_CREF + a]
        kp = gains[a, 0]
        ki = gains[a, 1]
        kd = gains[a, 2]
        tf = gains[a, 3]
        b = gains[a, 4]
        tt = gains[a, 5]
        if fresh:
            fw[F_YPREV + a] = y
            fw[F_INT + a] = fw[F_U + a] - kp * (b - 1.0) * y
        e = r - y
        pterm = kp * (b * r - y)
        if kd != 0.0:
            den = tf + dt
            fw[F_DTERM + a] = (tf / den) * fw[F_DTERM + a] - (kd / den) * (y - fw[F_YPREV + a])
        v = pterm + fw[F_INT + a] + fw[F_DTERM + a]
        u = min(max(v, -vlim), vlim)
        fw[F_INT + a] += ki * dt * e
        if math.isfinite(tt):
            fw[F_INT + a] += (dt / tt) * (u - v)
        fw[F_U + a] = u
        fw[F_YPREV + a] = y
        if a == 0:
            v0 = u
        else:
            v1 = u
    return v0, v1


@_jit
def _record(s, hist, obsm):  # pragma: no cover - compiled
    h = (int(obsm[O_HEAD]) + 1) % HIST_LEN
    obsm[O_HEAD] = h
    hist[h, 0] = s[S_X]
    hist[h, 1] = s[S_Y]
    hist[h, 2] = s[S_VX]
    hist[h, 3] = s[S_VY]


@_jit
def observe(p, s, hist, obsm, noise, task, k, cfg, integrate, out):  # pragma: no cover
    """The estimator's view of one rig after ``k`` control steps, normalised, into ``out``.

    The ball state captured one camera latency ago (the history ring), located with
    the rig's calibration error, plus the step's pre-drawn noise, and predicted over
    the latency at constant velocity (as the loop's estimator predicts to the time
    its command acts); the encoders' tilt (whole counts through the exact linkage,
    no level offset: what the encoders can see); the task's target and its velocity;
    the integral of the observed error (advanced by one control period when
    ``integrate``, clipped, as :class:`ballplate.control.policy.PolicyController` does).
    """
    lat = int(obsm[O_LAT])
    j = (int(obsm[O_HEAD]) - lat) % HIST_LEN
    lat_s = lat * cfg[C_INNER_DT]
    n = noise[int(k) % int(cfg[C_HORIZON])]
    sc = obsm[O_SCALE]
    vx = hist[j, 2] * sc + n[2]
    vy = hist[j, 3] * sc + n[3]
    x = hist[j, 0] * sc + obsm[O_BIAS] + n[0] + vx * lat_s
    y = hist[j, 1] * sc + obsm[O_BIAS + 1] + n[1] + vy * lat_s
    t = k * cfg[C_IPC] * cfg[C_INNER_DT]
    tx, ty, tvx, tvy = target_at(task, t)
    ps = cfg[C_POS_SCALE]
    vs = cfg[C_VEL_SCALE]
    out[0] = (x - tx) / ps
    out[1] = (y - ty) / ps
    out[2] = (vx - tvx) / vs
    out[3] = (vy - tvy) / vs
    for a in range(2):
        th = encoder_reading(p, s, a)
        sm, cm, _, _ = linkage_core(p[P_D0 + a], p[P_L0 + a], p[P_ROD0 + a], math.sin(th),
                                    math.cos(th))
        out[4 + a] = math.atan2(sm, cm) / cfg[C_TILT_SCALE]
    out[6] = tx / ps
    out[7] = ty / ps
    out[8] = tvx / vs
    out[9] = tvy / vs
    imax = cfg[C_INT_MAX]
    for a in range(2):
        if integrate:
            e = (x - tx) if a == 0 else (y - ty)
            v = obsm[O_INT + a] + e * cfg[C_IPC] * cfg[C_INNER_DT]
            obsm[O_INT + a] = min(max(v, -imax), imax)
        out[10 + a] = obsm[O_INT + a] / cfg[C_INT_SCALE]
    lim = cfg[C_OBS_CLIP]
    for i in range(OBS_LEN):
        out[i] = min(max(out[i], -lim), lim)


@_jit
def reward_of(s, task, t, a0, a1, prev0, prev1, cfg):  # pragma: no cover - compiled
    """Reward of one step from the true ball position at its end (see docs/gym.md)."""
    tx, ty, _, _ = target_at(task, t)
    dx = s[S_X] - tx
    dy = s[S_Y] - ty
    d = math.sqrt(dx * dx + dy * dy)
    far = min(d / cfg[C_R_FAR], 1.0)
    near = 1.0 - math.exp(-d / cfg[C_R_NEAR])
    da0 = a0 - prev0
    da1 = a1 - prev1
    return 1.0 - 0.5 * far - 0.5 * near - cfg[C_R_RATE] * (da0 * da0 + da1 * da1)


@_jit
def control_step(p, tab, s, fw, gains, cfg, hist, obsm, a0, a1):  # pragma: no cover
    """One control period of one rig under action ``(a0, a1)`` in [-1, 1] (clipped)."""
    a0 = min(max(a0, -1.0), 1.0)
    a1 = min(max(a1, -1.0), 1.0)
    voltage = cfg[C_VOLTAGE] != 0.0
    if not voltage:
        lim = cfg[C_TILT_MAX]
        sc = cfg[C_TILT_SCALE]
        fw[F_TGT] = min(max(a0 * sc, -lim), lim)
        fw[F_TGT + 1] = min(max(a1 * sc, -lim), lim)
    spi = int(cfg[C_SPI])
    dt = cfg[C_DT]
    for _ in range(int(cfg[C_IPC])):
        if voltage:
            v0 = a0 * cfg[C_VLIM]
            v1 = a1 * cfg[C_VLIM]
        else:
            v0, v1 = inner_tick(p, fw, gains, cfg, encoder_reading(p, s, 0),
                                encoder_reading(p, s, 1))
        plant_steps(p, tab, s, v0, v1, spi, dt)
        _record(s, hist, obsm)


@_jit
def batch_step(p, tab, s, fw, gains, cfg, hist, obsm, noise, task, k, prev, actions, active,
               obs, rew, term):  # pragma: no cover - compiled
    """One control period of every active rig: step, count, observe, reward, terminate."""
    ctrl_dt = cfg[C_IPC] * cfg[C_INNER_DT]
    for i in range(s.shape[0]):
        if not active[i]:
            continue
        a0 = min(max(actions[i, 0], -1.0), 1.0)
        a1 = min(max(actions[i, 1], -1.0), 1.0)
        control_step(p[i], tab, s[i], fw[i], gains, cfg, hist[i], obsm[i], a0, a1)
        k[i] += 1
        observe(p[i], s[i], hist[i], obsm[i], noise[i], task[i], k[i], cfg, True, obs[i])
        lost = s[i, S_STATUS] != 0.0
        term[i] = lost
        rew[i] = 0.0 if lost else reward_of(s[i], task[i], k[i] * ctrl_dt, a0, a1, prev[i, 0],
                                            prev[i, 1], cfg)
        prev[i, 0] = a0
        prev[i, 1] = a1


@_jit
def fill_history(s, hist, obsm):  # pragma: no cover - compiled
    """Fill one rig's history ring with its present ball state (a rig at rest before t = 0)."""
    for j in range(HIST_LEN):
        hist[j, 0] = s[S_X]
        hist[j, 1] = s[S_Y]
        hist[j, 2] = s[S_VX]
        hist[j, 3] = s[S_VY]
    obsm[O_HEAD] = 0.0
    obsm[O_INT] = 0.0
    obsm[O_INT + 1] = 0.0


__all__ = [
    "CFG_LEN",
    "FW_LEN",
    "HIST_LEN",
    "OBSM_LEN",
    "OBS_LEN",
    "TASK_LEN",
    "batch_step",
    "control_step",
    "fill_history",
    "inner_tick",
    "observe",
    "reward_of",
    "target_at",
]
