"""The simulated board's inner loop compiled: every inner period between two frames in one call.

:func:`board_run` is :meth:`ballplate.rig.simulated.SimulatedBoard.step` repeated
``n`` times, in numba: per inner period the firmware's closed-loop tick
(:meth:`ballplate.rig.firmware.Firmware.tick`: slew of the reference towards the
clamped target, crank reference through the exact inverse linkage of eq. 1
(:func:`ballplate.model.kernels.crank_core`, the function
``dynamics.crank_from_tilt`` calls), per-axis PID of :class:`ballplate.control.pid.PID`
on the encoder reading, voltage limit), then the plant's physics steps under
those volts (:func:`ballplate.model.kernels.plant_steps`, the one plant
integrator, with its dead zone, backlash, motor gain error and stops), split at
the camera's capture ticks where the plant state is copied out, then the
encoder reading (whole counts when quantising, as ``SimulatedBoard.encoder_reading``).
At each capture the plant's readings of the state copied out (true and encoder tilt:
:func:`ballplate.model.kernels.readings`) are written beside it, and after the last
period the firmware's encoder tilt of its reading (what a STATE reports: the operations
of :func:`ballplate.model.kernels.linkage_many`, the call ``Firmware.measured_tilt``
makes, around the same :func:`~ballplate.model.kernels.linkage_core`), so no further
compiled call is made per frame.

It is the same run as the Python path, bit for bit: the firmware arithmetic is
compiled *without* fast-math (Python's float operations, in Python's order;
the plant kernels are the same compiled functions the Python path calls), and
``tests/rig/test_board_kernel.py`` compares the two over imperfections, command
delays, faults and frame rates.  The Python path stays the reference and runs
whatever the kernel does not cover (motor mode, a watchdog trip, a fault that
changes the voltages, a PID with a rate limit or conditional anti-windup): the
board asks :meth:`SimulatedBoard.fast_periods` how many inner periods the
kernel may run from now and steps the rest in Python.

State: the firmware's state travels in one float64 array (indices ``W_*``),
packed from :class:`~ballplate.rig.firmware.Firmware` before the call and
written back after it (a dozen floats per frame); the plant's state is the
plant's own array, stepped in place; the configuration ``cfg`` (indices
``G_*``) is built once per board.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ballplate.model.kernels import (
    P_D0,
    P_L0,
    P_QUANT,
    P_RES,
    P_ROD0,
    S_STATUS,
    S_TC,
    STATE_LEN,
    crank_core,
    linkage_core,
    plant_steps,
    readings,
)

# No fast-math: the firmware's arithmetic must be Python's, operation for operation.
_jit = numba.njit(cache=True, error_model="numpy")

# ---- firmware state (packed from Firmware and its two PIDs, written back after the call) ----
W_REF = 0  # slewed plate-angle reference (alpha, beta), rad: 0, 1
W_TGT = 2  # clamped host reference, rad: 2, 3
W_CREF = 4  # crank reference, rad: 4, 5
W_INT = 6  # PID integrators, V: 6, 7
W_DTERM = 8  # PID filtered derivative terms, V: 8, 9
W_U = 10  # last PID outputs, V: 10, 11
W_YPREV = 12  # previous measurement of each PID, rad (NaN: none yet): 12, 13
W_FRESH = 14  # 1 until each PID's first sample after a reset: 14, 15
W_READ = 16  # encoder reading the next tick acts on (crank angles), rad: 16, 17
W_TILT = 18  # encoder tilt of that reading, (alpha, beta), rad, written: 18, 19
W_VOLT = 20  # the last tick's motor volts (X, Y motor), V, written: 20, 21
FW_LEN = 22

N_READINGS = 8  # readings() per snapshot: true tilt, tilt rate, encoder tilt, counts
SNAP_LEN = STATE_LEN + N_READINGS  # a snapshot row: the plant state, then its readings
S_READ = STATE_LEN  # where a snapshot's readings start

# ---- configuration (one board) ----------------------------------------------------------
G_GAINS = 0  # per axis kp, ki, kd, tf, b, tt on the crank angle: 0..5 (axis 0), 6..11 (axis 1)
G_STEP = 12  # reference slew per inner period, rad
G_UMIN = 13  # PID output limits, V
G_UMAX = 14
G_DT = 15  # inner period, s
G_SPI = 16  # physics steps per inner period
G_PHYS_DT = 17  # physics step, s
G_GEO = 18  # the firmware's linkage: crank radii 18, 19; lever arms 20, 21; rods 22, 23, m
CFG_LEN = 24


@_jit
def _pid(cfg, w, a, r, y):  # pragma: no cover - compiled
    """One sample of axis ``a``'s PID (``PID.update(r, y)``, back-calculation, no rate limit)."""
    g = G_GAINS + 6 * a
    kp = cfg[g]
    ki = cfg[g + 1]
    kd = cfg[g + 2]
    tf = cfg[g + 3]
    b = cfg[g + 4]
    tt = cfg[g + 5]
    dt = cfg[G_DT]
    if w[W_FRESH + a] != 0.0:
        if math.isnan(w[W_YPREV + a]):
            w[W_YPREV + a] = y
        w[W_INT + a] = w[W_U + a] - kp * (b - 1.0) * y
        w[W_FRESH + a] = 0.0
    e = r - y
    p = kp * (b * r - y)
    if kd != 0.0:
        den = tf + dt
        w[W_DTERM + a] = (tf / den) * w[W_DTERM + a] - (kd / den) * (y - w[W_YPREV + a])
    v = p + w[W_INT + a] + w[W_DTERM + a] + 0.0
    u = min(max(v, cfg[G_UMIN]), cfg[G_UMAX])
    w[W_INT + a] += ki * dt * e
    if math.isfinite(tt):
        w[W_INT + a] += (dt / tt) * (u - v)
    w[W_U + a] = u
    w[W_YPREV + a] = y
    return u


@_jit
def firmware_tick(p, cfg, w):  # pragma: no cover - compiled
    """One closed-loop firmware tick on the reading in ``w``; the motor volts (V).

    ``Firmware.tick`` without the watchdog and motor mode (the caller keeps those
    to the Python path).
    """
    step = cfg[G_STEP]
    moved = False
    for a in range(2):
        d = w[W_TGT + a] - w[W_REF + a]
        if d != 0.0:
            w[W_REF + a] += min(max(d, -step), step)
            moved = True
    if moved:
        for a in range(2):
            w[W_CREF + a] = crank_core(p[P_D0 + a], p[P_L0 + a], p[P_ROD0 + a], w[W_REF + a])
    v0 = _pid(cfg, w, 0, w[W_CREF], w[W_READ])
    v1 = _pid(cfg, w, 1, w[W_CREF + 1], w[W_READ + 1])
    return v0, v1


@_jit
def _read_encoders(p, s, w):  # pragma: no cover - compiled
    for a in range(2):
        tc = s[S_TC + a]
        if p[P_QUANT] != 0.0:
            res = p[P_RES]
            w[W_READ + a] = np.rint(tc / res) * res
        else:
            w[W_READ + a] = tc


@_jit
def board_run(p, tab, s, w, cfg, tick, n, caps, ncap, snaps, stop_on_exit):  # pragma: no cover
    """``n`` inner periods of the board from physics tick ``tick``; returns (periods, captures).

    Parameters
    ----------
    p, tab, s : numpy.ndarray
        The plant's packed parameters, linkage table and state (stepped in place).
    w : numpy.ndarray, (FW_LEN,)
        The firmware's state (in place); written besides: ``w[W_TILT:W_TILT + 2]``, the
        encoder tilt of the last reading, rad (float64: the firmware rounds it), and
        ``w[W_VOLT:W_VOLT + 2]``, the last tick's motor volts, V.
    cfg : numpy.ndarray, (CFG_LEN,)
        The board's configuration.
    tick : int
        Physics tick at the start.
    n : int
        Inner periods to run.
    caps : numpy.ndarray of int64
        Capture ticks to snapshot (the first ``ncap``), increasing, each after ``tick``;
        the state at
        ``caps[i]`` is copied into ``snaps[i, :STATE_LEN]`` and its readings
        (:func:`~ballplate.model.kernels.readings`) into ``snaps[i, S_READ:]``.
    ncap : int
        How many of ``caps`` to take.
    stop_on_exit : bool
        Stop after the inner period in which the ball left the plate.

    Returns
    -------
    (int, int)
        Inner periods run and captures taken.
    """
    spi = int(cfg[G_SPI])
    dt = cfg[G_PHYS_DT]
    ci = 0
    done = 0
    for _ in range(n):
        v0, v1 = firmware_tick(p, cfg, w)
        w[W_VOLT] = v0
        w[W_VOLT + 1] = v1
        end = tick + spi
        while ci < ncap and caps[ci] <= end:
            k = caps[ci] - tick
            if k > 0:
                plant_steps(p, tab, s, v0, v1, k, dt)
                tick += k
            for j in range(STATE_LEN):
                snaps[ci, j] = s[j]
            readings(p, s, snaps[ci, S_READ:])
            ci += 1
        if end > tick:
            plant_steps(p, tab, s, v0, v1, end - tick, dt)
            tick = end
        _read_encoders(p, s, w)
        done += 1
        if stop_on_exit and s[S_STATUS] != 0.0:
            break
    for a in range(2):  # linkage_many's operations on the one reading, no arrays made
        th = w[W_READ + a]
        r = linkage_core(cfg[G_GEO + a], cfg[G_GEO + 2 + a], cfg[G_GEO + 4 + a], math.sin(th),
                         math.cos(th))
        w[W_TILT + a] = math.atan2(r[0], r[1])
    return done, ci


__all__ = ["CFG_LEN", "FW_LEN", "SNAP_LEN", "board_run", "firmware_tick"]
