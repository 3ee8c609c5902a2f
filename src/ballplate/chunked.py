"""The loop's compiled chunk: many frames of the fast path in one compiled call.

On the fast path (``SimulatedRig(render=False)`` with :class:`~ballplate.loop.TruthLocator`
and the LQR's fused frame, :mod:`ballplate.control.fused`) a frame's arithmetic costs a
few microseconds; the Python around each compiled call costs several times that.
:func:`_chunk_nb` runs up to ``n`` whole frames of :meth:`Loop.step
<ballplate.loop.Loop.step>` in one call: per frame the board's inner periods to the
frame's delivery (:func:`ballplate.rig.board_kernel.board_run`, its captures
snapshot), the encoder tilt recorded (``BallEstimator.record_tilt``), the truth
locator's position (the capture's ball plus the locator's own noise draws, in order),
the estimator's update and prediction and the law (:func:`ballplate.control.fused._frame_nb`),
the loop's watch and rate limit, the command reaching the firmware (``Firmware.tilt``)
and the frame's log row, the same operations in the same order on the same arrays, so
the run is the same bit for bit (``tests/test_chunked.py`` compares every column with
the frame-by-frame path).

Anything that needs Python ends the chunk *before* the frame it happens in: the kernel
copies every state it steps at the start of each frame and, when the frame would raise
an alarm (``latency``, ``motor``, ``camera_latency``), lose the ball, have the ball
leave the plate, gate a measurement out or restart the filter, meet a gap in the
frames, or give a non-finite command, it restores them and returns the frames done;
the loop then runs that frame on its general path (:meth:`Loop.step
<ballplate.loop.Loop.step>`) and tries a chunk again after it.  A chunk also ends at
the run's duration and after ``n`` frames, where the loop checks for Ctrl-C.

The protocol (a part without it, or returning None, keeps the loop on its general path):

* the frame source and actuator, one object: ``chunk_board()``, the
  :class:`~ballplate.rig.simulated.SimulatedBoard` when the rig can run compiled
  chunks now (:meth:`SimulatedRig.chunk_board <ballplate.rig.simulated.SimulatedRig.chunk_board>`:
  no rendering, no faults, a closed-loop firmware the board kernel covers; a latency
  jitter's delivery times are drawn ahead, in frame order; commands delayed on their way
  to the board queue in the kernel as in ``SimulatedBoard.pending``);
* the locator: ``chunk_noise(n)``, the ``2 n`` noise values of its next ``n``
  sightings (m, x and y interleaved), and ``chunk_taken(n)`` after ``n`` sightings were
  made from them (:meth:`TruthLocator.chunk_noise <ballplate.loop.TruthLocator.chunk_noise>`);
* the estimator and the controller: :class:`~ballplate.control.fused.FusedFrame`'s
  interface (``fused_filter``, ``kernel_updated``; ``fused_law``) and the estimator's
  tilt history in arrays (``history_arrays(room)``, ``history_synced(h0, hn)``);
* the reference: any ``reference(t)``; sampled ahead at the chunk's delivery times
  (:func:`ballplate.control.reference.sample_ahead`).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np

from ballplate.control.fused import _frame_nb
from ballplate.loop import _clip as _clip_py
from ballplate.model.kernels import S_STATUS
from ballplate.rig.board_kernel import S_READ, W_TGT, W_TILT, board_run

# No fast-math: every operation is Python's, in Python's order.
_jit = numba.njit(cache=True, error_model="numpy")

# ---- integer state (iv) ----------------------------------------------------------------
I_TICK = 0  # the board's physics tick
I_CAP = 1  # captures taken in this chunk (frames nf0 .. nf0 + I_CAP - 1)
I_FWT = 2  # the firmware's tick count
I_HEARD = 3  # the firmware's tick when the host was last heard
I_H0 = 4  # the estimator's live tilt samples [h0, hn)
I_HN = 5
I_SEL = 6  # the latency hypothesis in use
I_NSW = 7  # latency switches
I_LIMITED = 8  # 1 when the firmware clamped the last command
I_PH = 9  # commands on their way to the board (SimulatedBoard.pending): the first's slot
I_PN = 10  # and how many
I_DELAY = 11  # the command delay, physics ticks (SimulatedBoard.command_delay_ticks)
IV_LEN = 12

# ---- float state (fv) ------------------------------------------------------------------
F_TMEAS = 0  # the estimator's t_meas, t_last_accept, _t_stamp, last_nis
F_TLAST = 1
F_TSTAMP = 2
F_NIS = 3
F_CMD = 4  # the loop's last command (alpha, beta), rad: 4, 5
F_TPREV = 6  # the loop's time of the last frame (_t_last), s
F_MOVED = 7  # since when the estimator's latency differs from the reported (NaN: None)
F_OFF = 8  # since when an axis is off its command (NaN: None)
F_ZX = 9  # the last position measured (x, y), m: 9, 10
F_TRUN = 11  # the loop's t_run
FV_LEN = 12

# ---- constants (cv) --------------------------------------------------------------------
C_T0 = 0  # run start, s
C_DUR = 1  # run length, s
C_PDT = 2  # physics step, s
C_BEL = 3  # believed latency the frames are stamped with (NaN: the true capture), s
C_HIST = 4  # the estimator's tilt history, s
C_LAT = 5  # the rig file's camera latency (the estimator's belief), s
C_REP = 6  # the latency last reported, s
C_LSTEP = 7  # LATENCY_ALARM_STEP, LATENCY_ALARM_HOLD
C_LHOLD = 8
C_LATE = 9  # capture-to-now beyond this: late
C_RLAT = 10  # when the latency alarm was last raised (-inf: never), s
C_REARM = 11
C_FTOL = 12  # FOLLOW_TOL, FOLLOW_TIME
C_FTIME = 13
C_RMOT = 14  # when the motor alarm was last raised, s
C_GAP = 15  # RESUME_GAP
C_RAMPU = 16  # ramp until, s
C_RATE = 17  # tilt_rate_max, rad/s
C_RRATE = 18  # RAMP_RATE
C_CMAX = 19  # tilt_command_max, rad
C_FWMAX = 20  # the firmware's tilt_max (float32), rad
CV_LEN = 21

N_COLS = 22  # ballplate.results.LOOP_COLUMNS

# why a chunk ended
END_FRAMES = 0  # n frames done
END_DURATION = 1  # the run's duration reached (the last row's t_s >= duration)
END_PYTHON = 2  # the next frame needs the general path


@_jit
def _f32(x):  # pragma: no cover - compiled
    """``ballplate.rig.firmware.f32``: rounded to the nearest float32 (a C cast)."""
    return np.float64(np.float32(x))


@numba.njit(cache=True, error_model="numpy", inline="always")
def _copy_into(dst, src):  # pragma: no cover - compiled
    """``dst[...] = src`` for two contiguous arrays of one shape, element by element (an
    array stored into a slice brings numba's shape-mismatch message into the kernel: ~20 s
    of compiling on a fresh cache, here on a 2-core Xeon, for a check that cannot fail)."""
    d = dst.reshape(dst.size)
    f = src.reshape(src.size)
    for k in range(f.shape[0]):
        d[k] = f[k]


@_jit
def _chunk_nb(p, tab, s, w, cfg, pdue, pab, caps, ncaps, dlv, snaps, tr, ntr, k0,
              htt, hua, off, x, P, xb, score, kc,
              K, st, ldt, lk, lc, llim, lrate, lband, lrest, ldwell,
              refs, noise, iv, fv, cv, rows, n):  # pragma: no cover - compiled
    """Up to ``n`` frames from frame ``k0``; returns ``(frames done, END_*)``.

    ``p, tab, s``: the plant; ``w, cfg``: the firmware's state and the board's
    configuration (``board_kernel``); ``pdue, pab``: a ring of the commands on their way
    to the board (due tick; alpha, beta, rad; ``iv[I_PH]``, ``iv[I_PN]``); ``caps``:
    capture ticks of the frames from the board's next capture on (the first ``ncaps``),
    ``snaps`` rows for them; ``dlv``:
    delivery ticks of frames ``k0 ..``; ``tr`` ``(m, 5)``: each frame's truth from
    ``k0`` on (ball x, y, tilt alpha, beta, capture time), the first ``ntr`` captured
    before the chunk; the estimator's arrays and the law's (``fused``); ``refs`` ``(n,
    6)``: the reference's position, velocity, acceleration at each frame's delivery;
    ``noise``: the locator's, from its index; ``iv``, ``fv``: the integer and float state
    (``I_*``, ``F_*``), ``cv`` the constants (``C_*``); ``rows`` ``(n, 22)``: the log rows.
    Every array is stepped in place up to the last frame done (none of a frame that ended
    the chunk).
    """
    spi = int(cfg[16])  # board_kernel.G_SPI
    pdt = cv[C_PDT]
    bel = cv[C_BEL]
    t0 = cv[C_T0]
    nb = off.shape[0]
    out = np.empty(12)
    bs, bw, bx, bP = s.copy(), w.copy(), x.copy(), P.copy()
    bxb, bsc, bst = xb.copy(), score.copy(), st.copy()
    biv, bfv, bdue, bab = iv.copy(), fv.copy(), pdue.copy(), pab.copy()
    for j in range(n):
        _copy_into(bs, s)
        _copy_into(bw, w)
        _copy_into(bx, x)
        _copy_into(bP, P)
        _copy_into(bxb, xb)
        _copy_into(bsc, score)
        _copy_into(bst, st)
        _copy_into(biv, iv)
        _copy_into(bfv, fv)
        _copy_into(bdue, pdue)
        _copy_into(bab, pab)
        if not _frame(p, tab, s, w, cfg, pdue, pab, caps, ncaps, dlv[j], snaps, tr, ntr, j,
                      htt, hua, off, x, P, xb, score, kc, K, st, ldt, lk, lc, llim, lrate,
                      lband, lrest, ldwell, refs[j], noise[2 * j], noise[2 * j + 1], iv, fv,
                      cv, rows[j], spi, pdt, bel, t0, nb, out):
            _copy_into(s, bs)
            _copy_into(w, bw)
            _copy_into(x, bx)
            _copy_into(P, bP)
            _copy_into(xb, bxb)
            _copy_into(score, bsc)
            _copy_into(st, bst)
            _copy_into(iv, biv)
            _copy_into(fv, bfv)
            _copy_into(pdue, bdue)
            _copy_into(pab, bab)
            return j, END_PYTHON
        if rows[j, 0] >= cv[C_DUR]:
            return j + 1, END_DURATION
    return n, END_FRAMES


@_jit
def _frame(p, tab, s, w, cfg, pdue, pab, caps, ncaps, d_tick, snaps, tr, ntr, jf,
           htt, hua, off, x, P, xb, score, kc, K, st, ldt, lk, lc, llim, lrate, lband, lrest,
           ldwell, ref, nx, ny, iv, fv, cv, row, spi, pdt, bel, t0, nb,
           out):  # pragma: no cover - compiled
    """One frame (``jf``: its index from ``k0``) of :meth:`Loop.step` on the fast path; False
    when it needs the general path (the caller restores the state)."""
    # ---- SimulatedRig.read: the board to the frame's delivery (SimulatedBoard.run_to); a
    # frame delivered at the tick of the one before (a jittered latency) runs no period
    tick = iv[I_TICK]
    npend = pdue.shape[0]
    while d_tick > tick:
        while iv[I_PN] > 0 and pdue[iv[I_PH]] <= tick:  # SimulatedBoard._deliver_due
            h = iv[I_PH]
            if not _fw_tilt(w, iv, cv, pab[h, 0], pab[h, 1]):
                return False
            iv[I_PH] = (h + 1) % npend
            iv[I_PN] -= 1
        limit = d_tick
        if iv[I_PN] > 0 and pdue[iv[I_PH]] < limit:  # SimulatedBoard.fast_periods
            limit = pdue[iv[I_PH]]
        nper = -((tick - limit) // spi)
        ci = iv[I_CAP]
        last = tick + nper * spi
        m = 0
        while ci + m < ncaps and caps[ci + m] <= last:
            m += 1
        if ci + m == ncaps:  # the capture after them unknown: let Python go on
            return False
        done, taken = board_run(p, tab, s, w, cfg, tick, nper, caps[ci:], m, snaps[ci:],
                                True)
        if s[S_STATUS] != 0.0 or done != nper:  # the ball left the plate
            return False
        for i in range(ci, ci + taken):
            f = ntr + i
            tr[f, 0] = snaps[i, 0]
            tr[f, 1] = snaps[i, 1]
            tr[f, 2] = snaps[i, S_READ]
            tr[f, 3] = snaps[i, S_READ + 1]
            tr[f, 4] = caps[i] * pdt
        iv[I_CAP] = ci + taken
        iv[I_TICK] = tick = tick + done * spi
        iv[I_FWT] += done
    if jf >= ntr + iv[I_CAP]:  # not captured (cannot happen with a latency >= 0)
        return False
    t_del = tick * pdt
    t_cap_true = tr[jf, 4]
    t_cap = t_del - bel if bel == bel else t_cap_true  # the camera's stamp
    t_now = t_del
    ma = _f32(w[W_TILT])  # Firmware.measured_tilt: float32
    mb = _f32(w[W_TILT + 1])
    # ---- BallEstimator.record_tilt(t_now, measured)
    h0, hn = iv[I_H0], iv[I_HN]
    if hn == htt.shape[0] or (hn > h0 and t_now <= htt[hn - 1]):
        return False
    htt[hn] = t_now
    hua[hn, 0] = mb
    hua[hn, 1] = -ma
    hn += 1
    if hn - h0 > 8 and htt[h0] < t_now - cv[C_HIST]:
        h0 += 4
    iv[I_H0], iv[I_HN] = h0, hn
    fv[F_TRUN] = t_run = t_now - t0
    # ---- TruthLocator.locate
    bx, by = tr[jf, 0], tr[jf, 1]
    zx, zy = bx + nx, by + ny
    if not (math.isfinite(zx) and math.isfinite(zy)):
        return False
    # ---- the fused frame (FusedFrame.frame), after _command's dt check
    dt = t_now - fv[F_TPREV]
    if dt > cv[C_GAP]:
        return False
    code, t_c, nis, sel, status, ux, uy = _frame_nb(
        htt[h0:hn], hua[h0:hn], off, x, P, xb, score, kc, fv[F_TMEAS], fv[F_TLAST], True,
        iv[I_SEL], fv[F_TSTAMP], t_cap, zx, zy, True, t_now, out, K, st, ldt, lk, lc, llim,
        lrate, lband, lrest, ldwell, False, ref[0:2], ref[2:4], ref[4:6])
    if code != 0 or status != 1:  # gated out, (re)initialised, lost: Python
        return False
    # BallEstimator.kernel_updated
    fv[F_NIS] = nis
    fv[F_TMEAS] = t_c
    if nb > 1:
        fv[F_TSTAMP] = t_cap
    if sel != iv[I_SEL]:
        iv[I_SEL] = sel
        iv[I_NSW] += 1
        fv[F_TMEAS] = t_cap - off[sel]
    fv[F_TLAST] = t_c
    fv[F_ZX] = zx
    fv[F_ZX + 1] = zy
    # ---- the loop's camera-latency alarm
    lat = cv[C_LAT] + off[sel]
    moved = fv[F_MOVED]
    if abs(lat - cv[C_REP]) < cv[C_LSTEP]:
        fv[F_MOVED] = math.nan
    elif moved != moved:
        fv[F_MOVED] = t_now
    elif t_now - moved >= cv[C_LHOLD]:
        return False
    # ---- Loop._watch
    if t_now - t_cap > cv[C_LATE] and t_run - cv[C_RLAT] >= cv[C_REARM]:
        return False
    ca, cb = fv[F_CMD], fv[F_CMD + 1]
    off_a = abs(ma - ca)
    off_b = abs(mb - cb)
    offm = off_b if off_b > off_a else off_a
    since = fv[F_OFF]
    if offm <= cv[C_FTOL]:
        fv[F_OFF] = math.nan
    elif since != since:
        fv[F_OFF] = t_run
    elif (t_run - since >= cv[C_FTIME] and since > cv[C_RMOT]
          and t_run - cv[C_RMOT] >= cv[C_REARM]):
        return False
    # ---- Loop._command and _limit
    fv[F_TPREV] = t_now
    step = (cv[C_RATE] if t_now >= cv[C_RAMPU] else cv[C_RRATE]) * dt
    mx = cv[C_CMAX]
    a = _clip(-uy, ca, step, mx)
    b = _clip(ux, cb, step, mx)
    # ---- SimulatedRig.command_tilt -> SimulatedBoard.tilt: now or command_delay later
    if iv[I_DELAY] <= 0:
        if not _fw_tilt(w, iv, cv, a, b):
            return False
    else:
        if iv[I_PN] == npend:
            return False
        h = (iv[I_PH] + iv[I_PN]) % npend
        pdue[h] = tick + iv[I_DELAY]
        pab[h, 0] = a
        pab[h, 1] = b
        iv[I_PN] += 1
    fv[F_CMD], fv[F_CMD + 1] = a, b
    # ---- Loop._row
    row[0] = t_run
    row[1] = t_cap - t0
    row[2] = t_now - t_cap
    row[3] = 1.0
    row[4] = 1.0
    row[5], row[6] = bx, by
    row[7], row[8] = zx, zy
    row[9], row[10] = out[0], out[1]
    row[11], row[12] = ref[0], ref[1]
    row[13], row[14] = out[6], out[7]
    row[15], row[16] = tr[jf, 2], tr[jf, 3]
    row[17], row[18] = a, b
    row[19] = math.nan
    row[20] = math.nan
    row[21] = t_cap_true - t0
    return True


@_jit
def _fw_tilt(w, iv, cv, alpha, beta):  # pragma: no cover - compiled
    """``Firmware.tilt(alpha, beta)`` (closed loop, no watchdog latched) on the kernel's
    state; False for NaN or inf (Python raises there)."""
    iv[I_HEARD] = iv[I_FWT]
    fa, fb = _f32(alpha), _f32(beta)
    if not (math.isfinite(fa) and math.isfinite(fb)):
        return False
    lim = cv[C_FWMAX]
    ta = -lim if -lim > fa else fa
    ta = lim if lim < ta else ta
    tb = -lim if -lim > fb else fb
    tb = lim if lim < tb else tb
    w[W_TGT] = ta
    w[W_TGT + 1] = tb
    iv[I_LIMITED] = 1 if (ta != fa or tb != fb) else 0
    return True


_clip = _jit(_clip_py)  # ballplate.loop._clip compiled: the same float, NaN and ties included


class ChunkRun:
    """Many frames of a :class:`~ballplate.loop.Loop` in one compiled call (module docstring).

    Build it with :meth:`offer` (None unless every part offers the protocol); each
    :meth:`run` checks the loop's state first (:meth:`ready`) and runs frames until the run's
    duration, :attr:`MAX_FRAMES` or a frame that needs the general path.

    Examples
    --------
    >>> from ballplate import RigParams, SimulatedRig, Step, make_controller
    >>> from ballplate.loop import Loop, TruthLocator
    >>> p = RigParams()
    >>> rig = SimulatedRig(p, seed=0, ball_pos=(0.05, 0.0), render=False)
    >>> loop = Loop(rig, rig, make_controller("default", p), TruthLocator(seed=1), p)
    >>> ChunkRun.offer(loop) is not None   # the fast path's parts all offer it
    True
    >>> r = loop.run(Step((0.05, 0.0), (0.0, 0.0)), duration=2.0)   # s
    >>> loop.chunk_frames, len(r)   # frames run in chunks, rows logged
    (99, 100)
    """

    MAX_FRAMES = 250
    """Frames in one chunk at most (5 s at 50 fps): the loop checks for Ctrl-C between
    chunks."""

    def __init__(self, loop, fused) -> None:
        self.loop = loop
        self.fused = fused

    @classmethod
    def offer(cls, loop) -> ChunkRun | None:
        """A chunk runner for ``loop``, or None when a part lacks the protocol (module
        docstring) or the loop has parts that need Python every frame (a watch, a
        controller with preview, devices that observe the rows, a loop whose per-frame
        methods are overridden)."""
        from ballplate.control.fused import _offers
        from ballplate.loop import Loop

        fused = loop._fused
        src = loop.source
        if (fused is None or loop.watch is not None or loop._preview or loop._observers
                or src is not loop.actuator
                or any(getattr(type(loop), name) is not getattr(Loop, name)
                       for name in _OWN["loop"])):
            return None
        if not (_offers(src, "chunk_board", ("read", "command_tilt", "measured_tilt"))
                and _offers(loop.locator, "chunk_noise", ("locate", "chunk_taken"))):
            return None
        board = getattr(src, "board", None)
        parts = {"loop": loop, "rig": src, "board": board,
                 "firmware": getattr(board, "firmware", None), "locator": loop.locator,
                 "estimator": loop.estimator, "controller": loop.controller, "fused": fused}
        if not all(_own(parts[part], names) for part, names in _OWN.items()):
            return None  # a method replaced (a wrapper, a patch): called frame by frame
        return cls(loop, fused)

    def ready(self):
        """The board, when the loop is where a chunk may start (tracking, no stop asked,
        every part able now), else None."""
        loop = self.loop
        est, fused = loop.estimator, self.fused
        if not (loop.fused and loop.chunked and loop.stop_reason is None and loop._ever_found
                and not loop._was_lost and loop._t_last is not None
                and fused.estimator is est and fused.controller is loop.controller
                and est.initialised):
            return None
        board = loop.source.chunk_board()
        if (board is None or loop._last_index != loop.source._next - 1
                or est.fused_filter() is None or loop.controller.fused_law() is None):
            return None
        return board

    def run(self, reference, t0: float, duration: float):
        """Frames from the rig's next one until the end of the run, :attr:`MAX_FRAMES` or
        a frame that needs the general path; returns ``(rows, end)``: the frames' log
        rows ``(n, len(LOOP_COLUMNS))`` (n may be 0) and why it ended (``END_*``)."""
        from ballplate import loop as lp
        from ballplate.control.reference import sample_ahead
        from ballplate.rig.board_kernel import SNAP_LEN

        board = self.ready()
        if board is None:
            return None, END_PYTHON
        loop, rig, est = self.loop, self.loop.source, self.loop.estimator
        fw, frames, plant = board.firmware, board.frames, board.plant
        k0, nf0 = rig._next, board._next_frame
        ntr = nf0 - k0
        if ntr < 0:
            return None, END_PYTHON
        n = self.MAX_FRAMES
        ahead = frames.ticks_ahead(k0, n)
        if ahead is None:
            return None, END_PYTHON
        pdt = board.physics_dt
        ts = ahead[1] * pdt - t0  # each frame's t_s (Frame.t_delivery - t0)
        past = np.flatnonzero(ts >= duration)
        if len(past):
            n = int(past[0]) + 1
        ts, dlv = ts[:n], ahead[1][:n]
        late = frames.latency_ticks + 3.0 * frames.jitter_ticks + 1.0  # the latest delivery
        extra = int(math.ceil(late * frames.fps / frames.physics_hz)) + 3
        caps = frames.ticks_ahead(nf0, max(1, n - ntr) + extra)[0]
        if int(caps[0]) != board._next_capture:
            return None, END_PYTHON
        tr = np.empty((ntr + len(caps), 5))
        for i in range(ntr):
            snap = board.capture(k0 + i)
            if snap is None:
                return None, END_PYTHON
            _, t_cap, truth = snap
            tr[i, 0:2] = truth["ball_pos"]
            tr[i, 2:4] = truth["tilt"]
            tr[i, 4] = t_cap
        snaps = np.empty((len(caps), SNAP_LEN))
        refs = sample_ahead(reference, ts)
        noise = loop.locator.chunk_noise(n)
        htt, hua, h0, hn = est.history_arrays(n + 1)
        filt = est.fused_filter()
        off, x, P, xb, score, kc = filt[2:8]
        law = loop.controller.fused_law()
        iv = np.array([board.tick, 0, fw.ticks, fw._last_heard, h0, hn, est._sel,
                       est.n_latency_switches, int(fw.limited), 0, len(board.pending),
                       board.command_delay_ticks], np.int64)
        size = max(8, 2 * (len(board.pending) + 2 + int(
            board.command_delay_ticks * frames.fps / frames.physics_hz)))
        pdue, pab = np.zeros(size, np.int64), np.zeros((size, 2))
        for i, (due, a, b) in enumerate(board.pending):
            pdue[i], pab[i, 0], pab[i, 1] = due, a, b
        ca, cb = loop.tilt_cmd.tolist()
        mx, my = est.measured.tolist()
        fv = np.array([est.t_meas, est.t_last_accept, est._t_stamp, est.last_nis, ca, cb,
                       loop._t_last, _nan(loop._latency_moved), _nan(loop._off_since), mx, my,
                       loop.t_run])
        bel = rig.believed_latency
        lim = loop.params.limits
        cv = np.array([
            t0, duration, pdt, math.nan if bel is None else bel, est.history,
            est.params.camera.latency, loop._latency_reported, lp.LATENCY_ALARM_STEP,
            lp.LATENCY_ALARM_HOLD, loop._late, loop._raised.get("latency", -math.inf),
            lp.REARM_TIME, lp.FOLLOW_TOL, lp.FOLLOW_TIME, loop._raised.get("motor", -math.inf),
            lp.RESUME_GAP, loop._ramp_until, lim.tilt_rate_max, lp.RAMP_RATE,
            lim.tilt_command_max, fw.tilt_max])
        rows = np.empty((n, N_COLS))
        w = board._pack_firmware()
        w[W_TILT:W_TILT + 2] = fw.measured_tilt  # the reading's tilt a STATE reports now
        done, end = _chunk_nb(
            plant._p, plant._tab, plant._s, w, board._cfg, pdue, pab, caps, len(caps), dlv,
            snaps, tr,
            ntr, k0, htt, hua, off, x, P, xb, score, kc, *law, refs, noise, iv, fv, cv, rows,
            n)
        if done == 0:
            return rows[:0], end
        # ---- the state back into the Python objects, as the general path leaves it
        start = board.tick
        board.tick = int(iv[I_TICK])
        plant._steps += board.tick - start
        fw.ticks = int(iv[I_FWT])
        board._unpack_firmware()
        fw._target = [float(w[W_TGT]), float(w[W_TGT + 1])]
        fw.limited = bool(iv[I_LIMITED])
        fw._last_heard = int(iv[I_HEARD])
        board.pending.clear()
        for i in range(int(iv[I_PN])):
            h = (int(iv[I_PH]) + i) % size
            board.pending.append((int(pdue[h]), float(pab[h, 0]), float(pab[h, 1])))
        taken = int(iv[I_CAP])
        board._keep_captures(snaps, caps[:taken].tolist(), taken)
        board._next_capture = int(caps[taken])
        rig._next = k0 + done
        (t_meas, t_last, t_stamp, nis, ca, cb, t_prev, moved, off_since, mx, my,
         t_run) = fv.tolist()
        est.history_synced(int(iv[I_H0]), int(iv[I_HN]))
        est.t_meas, est.t_last_accept, est._t_stamp, est.last_nis = t_meas, t_last, t_stamp, nis
        est._sel, est.n_latency_switches = int(iv[I_SEL]), int(iv[I_NSW])
        est.fresh = True
        est.measured = np.array((mx, my))
        est._rejected.clear()
        loop.locator.chunk_taken(done)
        loop.tilt_cmd = np.array((ca, cb))
        loop._t_last, loop.t_run = t_prev, t_run
        loop._latency_moved = None if math.isnan(moved) else moved
        loop._off_since = None if math.isnan(off_since) else off_since
        loop._last_index = k0 + done - 1
        return rows[:done], end


_OWN = {
    "loop": ("step", "_command", "_limit", "_watch", "_row", "_check_sighting", "alarm",
             "_next_window", "_take_rows"),
    "rig": ("read", "command_tilt", "measured_tilt", "level", "chunk_board"),
    "board": ("run_to", "step", "tilt", "level", "_deliver_due", "fast_periods",
              "_run_compiled", "capture", "_pack_firmware", "_unpack_firmware",
              "_keep_captures", "_kernel_config"),
    "firmware": ("tilt", "tick", "sense", "level"),
    "locator": ("locate", "chunk_noise", "chunk_taken"),
    "estimator": ("update", "estimate", "record_tilt", "kernel_updated", "fused_filter",
                  "history_arrays", "history_synced"),
    "controller": ("update", "reset", "fused_law"),
    "fused": ("frame",),
}
"""The methods a chunk stands for, per part: each must be the package's own (defined in
its source, under its name, not set on the object), or the loop runs frame by frame and
calls them."""

_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep


def _own(obj, names) -> bool:
    """Every method ``names`` of ``obj`` is a function of this package's source under its
    own name, looked up on its class (not a wrapper or a patch from elsewhere)."""
    if obj is None:
        return False
    inst = getattr(obj, "__dict__", {})
    for name in names:
        if name in inst:
            return False
        f = getattr(type(obj), name, None)
        f = getattr(f, "__func__", f)
        code = getattr(f, "__code__", None)
        if (code is None or code.co_name != name
                or not os.path.abspath(code.co_filename).startswith(_PACKAGE)):
            return False
    return True


def _nan(v) -> float:
    return math.nan if v is None else float(v)


__all__ = ["END_DURATION", "END_FRAMES", "END_PYTHON", "ChunkRun"]
