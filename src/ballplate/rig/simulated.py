"""The simulated rig: a frame source and an actuator on one simulated plant.

Three pieces, shared with the board emulator (:mod:`ballplate.rig.emulator`):

* :class:`FrameClock`: the camera's schedule on the physics clock, at any
  frame rate (25, 29.97, 30, 50, 60 fps ...), asynchronous to the inner loop;
* :class:`SimulatedBoard`: the board firmware (:class:`ballplate.rig.firmware.Firmware`)
  driving a :class:`ballplate.model.sim.Plant`, one inner period per
  :meth:`~SimulatedBoard.step`, with plant snapshots at the camera's capture ticks;
* :class:`SimulatedRig`: both, with the renderer, as a FrameSource and an Actuator.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from ballplate.interfaces import (
    CAP_ALARMS,
    CAP_ROI,
    CAP_SETTLE_LEVEL,
    CAP_STATUS,
    CAP_TRUTH,
    CAP_WINDOWS,
    Frame,
)

_NO_OPTIONS: dict[str, Any] = {}
_NO_IMAGE = np.zeros((0, 0), np.uint8)  # the fast path's frames share it (it holds nothing)


class FramePatches(Sequence):
    """A simulated frame's ``windows``: the patches asked for, drawn when first looked at.

    It reads as the tuple ``((u0, v0), image)`` per window that ``Frame.windows``
    holds (the first look draws them all).  A reader that needs only parts of them
    (:meth:`ballplate.vision.drift.DriftWatch.check`: the squares it searches, a third
    fewer pixels than the windows) takes :attr:`rects`, the windows asked for, and
    :meth:`paint`, which draws any patches of the same frame (the same pixels as those
    crops of the whole frame, :meth:`ballplate.vision.render.Renderer.painter`).

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> rig = SimulatedRig(RigParams(), seed=0)
    >>> frame = rig.read((300, 200, 64, 64), windows=[(0, 0, 40, 30), (600, 400, 40, 80)])
    >>> frame.windows.rects   # (u0, v0, w, h), px; nothing drawn yet
    ((0, 0, 40, 30), (600, 400, 40, 80))
    >>> [(origin, patch.shape) for origin, patch in frame.windows]   # drawn now
    [((0, 0), (30, 40)), ((600, 400), (80, 40))]
    >>> part, = frame.windows.paint([(610, 420, 8, 8)])   # a part of one, the same pixels
    >>> bool((part == frame.windows[1][1][20:28, 10:18]).all())
    True
    """

    def __init__(self, rects: Any, paint: Any) -> None:
        self.rects = tuple(tuple(int(v) for v in r) for r in rects)
        self.paint = paint
        self._items: tuple | None = None

    def _drawn(self) -> tuple:
        if self._items is None:
            self._items = tuple(((r[0], r[1]), patch)
                                for r, patch in zip(self.rects, self.paint(self.rects),
                                                    strict=True))
        return self._items

    def __len__(self) -> int:
        return len(self.rects)

    def __getitem__(self, k: Any) -> Any:
        return self._drawn()[k]

    def __iter__(self) -> Any:
        return iter(self._drawn())


class FrameClock:
    """When the camera captures frame ``k`` and when the loop can see it, in physics ticks.

    Capture: frame ``k`` is exposed at ``t0 + k / fps`` (mid-exposure); the
    snapshot is the plant state at the physics tick *nearest* that time (a
    tick is ``1 / rates.physics_hz``, 1 ms by default), not an interpolation:
    every snapshot is a state the plant really passed through, and the
    frame's ``t_capture`` is that tick's time, the true instant it shows.
    Capture times therefore sit within half a physics tick of the nominal
    ``k / fps`` (0.5 ms at 1 kHz); frame intervals vary by a tick when the
    rate does not divide ``physics_hz`` (30 fps: 33 or 34 ms).

    Delivery: the frame reaches the program ``camera.latency`` after its
    capture; in simulation the loop runs between inner-loop ticks (its
    command acts at the board's next tick), so a frame is seen at the first
    inner tick at or after ``t_capture + latency`` (rounded *up*: never
    earlier than the camera can deliver it).  The delay the loop really sees
    is therefore ``latency`` plus 0 to one inner period (2 ms at 500 Hz);
    it is not hidden: ``t_delivery - t_capture`` is the frame's true
    latency, the loop logs it per frame (``latency_s``) and the estimator
    predicts over it exactly.  With the default 50 fps, 30 ms, 500 Hz and
    1 kHz every capture and delivery falls on a tick and nothing is rounded.

    Jitter: with ``camera.latency_jitter`` (s) above zero, frame ``k``'s latency
    is ``latency + jitter * z_k``, ``z_k`` standard normal truncated at +-3 and
    drawn in frame order from ``seed`` (same seed, same schedule), never below
    zero; a frame is never delivered before the frame before it (a camera
    queue is first in, first out).

    Parameters
    ----------
    params : RigParams
        ``camera.fps``, ``camera.latency``, ``camera.latency_jitter``,
        ``rates.physics_hz`` and the inner rate.
    start_tick : int
        Physics tick of frame 0's capture; it must be an inner-loop tick.
    seed : int
        Seeds the latency jitter.

    Examples
    --------
    >>> from dataclasses import replace
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams()
    >>> p = p.replace(camera=replace(p.camera, fps=30.0))
    >>> clock = FrameClock(p)
    >>> [clock.capture_tick(k) for k in range(4)]
    [0, 33, 67, 100]
    >>> [clock.delivery_tick(k) for k in range(4)]
    [30, 64, 98, 130]
    """

    def __init__(self, params: Any, start_tick: int = 0, seed: int = 0) -> None:
        self.start = int(start_tick)
        self.fps = float(params.camera.fps)
        self.physics_hz = float(params.rates.physics_hz)
        self.physics_dt = params.physics_dt
        self.steps_per_inner = int(params.steps_per_inner)
        lat = float(params.camera.latency) * self.physics_hz
        # a latency that is a whole number of ticks up to round-off is that number
        self.latency_ticks: float = float(round(lat)) if abs(lat - round(lat)) < 1e-6 else lat
        self.delay: Any = None
        """Fault hook: ``delay(capture_tick) -> extra physics ticks`` (a latency spike), or None."""
        self.jitter_ticks = float(params.camera.latency_jitter) * self.physics_hz
        self._z: list[float] = []  # the jitter's draws, frame by frame
        self._rng = (np.random.default_rng([int(seed), 0x6A17]) if self.jitter_ticks > 0.0
                     else None)  # a stream of its own, apart from the plant's and the noise's
        # frames before k whose jittered delivery may come after frame k's
        self._overlap = (int(math.ceil(6.0 * self.jitter_ticks * self.fps / self.physics_hz)) + 1
                         if self._rng is not None else 0)

    def capture_tick(self, k: int) -> int:
        """Physics tick nearest frame ``k``'s exposure time ``t0 + k / fps``."""
        return self.start + int(math.floor(k * self.physics_hz / self.fps + 0.5))

    def delivery_tick(self, k: int) -> int:
        """First inner-loop tick at or after frame ``k``'s capture plus the latency."""
        if self._rng is None:
            return self._own_delivery(k)
        return max(self._own_delivery(j) for j in range(max(0, k - self._overlap), k + 1))

    def _own_delivery(self, k: int) -> int:
        """Frame ``k``'s delivery tick from its own latency (jitter and fault delay included)."""
        n = self.steps_per_inner
        c = self.capture_tick(k)
        lat = self.latency_ticks
        if self._rng is not None:
            lat = max(0.0, lat + self.jitter_ticks * self._draw(k))
        arrive = c - self.start + lat
        if self.delay is not None:
            arrive += self.delay(c)
        return self.start + n * int(math.ceil(arrive / n))

    def _draw(self, k: int) -> float:
        """Frame ``k``'s standard-normal jitter draw, truncated at +-3 (drawn in frame order)."""
        z = self._z
        while len(z) <= k:
            z.append(min(3.0, max(-3.0, float(self._rng.standard_normal()))))
        return z[k]

    def ticks_ahead(self, k0: int, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Capture and delivery ticks of frames ``k0 .. k0 + n - 1`` (int64 arrays), the
        values of :meth:`capture_tick` and :meth:`delivery_tick` (the same float
        operations, element-wise; with a latency jitter, :meth:`delivery_tick` of each:
        its draws are made in frame order, once); None with a fault delay (its hook runs
        frame by frame).

        >>> from ballplate.model.params import RigParams
        >>> clock = FrameClock(RigParams())
        >>> cap, dlv = clock.ticks_ahead(2, 3)
        >>> cap.tolist(), dlv.tolist(), [clock.delivery_tick(k) for k in (2, 3, 4)]
        ([40, 60, 80], [70, 90, 110], [70, 90, 110])
        """
        if self.delay is not None:
            return None
        k = np.arange(int(k0), int(k0) + int(n), dtype=np.int64)
        cap = self.start + np.floor(k * self.physics_hz / self.fps + 0.5).astype(np.int64)
        if self._rng is not None:
            return cap, np.array([self.delivery_tick(j) for j in k.tolist()], np.int64)
        m = self.steps_per_inner
        arrive = (cap - self.start) + self.latency_ticks  # int + float, as in _own_delivery
        return cap, self.start + m * np.ceil(arrive / m).astype(np.int64)

    def newest(self, tick: int) -> int:
        """Index of the newest frame delivered by ``tick`` (-1 if none yet)."""
        k = int(math.floor((tick - self.start - self.latency_ticks) * self.fps
                           / self.physics_hz))
        k = max(k, -1)
        while k >= 0 and self.delivery_tick(k) > tick:
            k -= 1
        while self.delivery_tick(k + 1) <= tick:
            k += 1
        return k

    def time(self, tick: int) -> float:
        """Time of a physics tick, s (as ``Plant.t``)."""
        return tick * self.physics_dt


class SimulatedBoard:
    """The board firmware driving a simulated plant; snapshots for a camera.

    One :meth:`step` is one inner period: the encoders are read (whole counts
    times the resolution when ``imperfections.encoder_quantisation`` is on,
    the crank angle otherwise), :meth:`Firmware.tick` turns the reading into
    motor voltages, and the plant integrates ``steps_per_inner`` physics
    steps with them held (zero-order hold).  When a camera is attached
    (:meth:`attach_camera`), the plant is snapshot at every capture tick of
    its :class:`FrameClock`, also between inner ticks (the ZOH step is split
    there; ``Plant.step`` in pieces is the same integration).

    Parameters
    ----------
    params : RigParams
    plant : ballplate.model.sim.Plant
    firmware : ballplate.rig.firmware.Firmware
    """

    def __init__(self, params: Any, plant: Any, firmware: Any, seed: int = 0) -> None:
        self.params = params
        self.seed = int(seed)
        self.plant = plant
        self.firmware = firmware
        self.physics_dt = params.physics_dt
        self.steps_per_inner = int(params.steps_per_inner)
        self.tick = int(round(plant.t / self.physics_dt))  # physics ticks
        self._res = params.encoder.resolution
        self._quantise = bool(params.imperfections.encoder_quantisation)
        self.frames: FrameClock | None = None
        self.captures: deque[tuple[int, float, dict[str, Any]]] = deque()
        self._next_frame = 0
        self._next_capture = -1
        self._reading = self.encoder_reading()
        firmware.sense(self._reading)
        self.faults: Any = None
        """Fault hook (``ballplate.rig.faults.FaultInjector``): ``on_step(board, volts) -> volts``
        at every inner tick, or None."""
        n = self.steps_per_inner
        self.command_delay_ticks = n * int(math.ceil(
            round(params.imperfections.command_delay * params.rates.physics_hz, 6) / n))
        """``imperfections.command_delay`` in physics ticks, rounded up to inner ticks."""
        self.pending: deque[tuple[int, float, float]] = deque()
        """Tilt commands on their way to the board: ``(tick due, alpha, beta)``."""
        from ballplate.rig import board_kernel

        self._bk = board_kernel  # looked up once, not per call
        self._w = np.zeros(board_kernel.FW_LEN)  # the kernel's firmware state (W_*)
        self._caps = np.zeros(4, np.int64)  # capture ticks one kernel call snapshots
        # their plant states and readings (board_kernel.SNAP_LEN)
        self._snaps = np.zeros((4, board_kernel.SNAP_LEN))
        self._cfg: Any = None
        self._cfg_key: Any = None

    def tilt(self, alpha: float, beta: float) -> None:
        """A tilt reference (rad) sent now; it reaches the firmware ``command_delay`` later."""
        if self.command_delay_ticks <= 0:
            self.firmware.tilt(alpha, beta)
        else:
            self.pending.append((self.tick + self.command_delay_ticks, alpha, beta))

    def level(self) -> None:
        """LEVEL sent now: it overtakes nothing; commands still on their way are dropped."""
        self.pending.clear()
        self.firmware.level()

    @property
    def t(self) -> float:
        """Board and plant time, s (physics ticks times the physics step)."""
        return self.tick * self.physics_dt

    def encoder_reading(self) -> tuple[float, float]:
        """Crank angles as the encoders read them now, rad.

        The same reading as ``Plant.encoder_counts() * resolution`` (whole
        counts), done on the crank angle directly because it runs at the inner rate.
        """
        c0, c1 = self.plant.crank_angle().tolist()  # Python floats: cheap arithmetic
        if self._quantise:
            r = self._res
            return round(c0 / r) * r, round(c1 / r) * r
        return c0, c1

    def attach_camera(self, history: float = 0.5) -> FrameClock:
        """Start a camera now: frame 0 is captured at this tick; returns its clock.

        ``history``: how much of the past captures to keep beyond the
        latency, s (a reader that falls behind takes the newest).  One camera per board: attaching
        again restarts the schedule.
        """
        self.frames = FrameClock(self.params, self.tick, seed=self.seed)
        keep = int(math.ceil((history + self.params.camera.latency) * self.frames.fps)) + 2
        self.captures = deque(maxlen=keep)
        self._next_frame = 0
        self._next_capture = self.frames.capture_tick(0)
        self._snapshot_due()
        return self.frames

    def capture(self, k: int) -> tuple[int, float, dict[str, Any]] | None:
        """Frame ``k``'s snapshot ``(k, t_capture, truth)``, or None if not (or no longer) kept."""
        for snap in reversed(self.captures):
            if snap[0] == k:
                return snap
            if snap[0] < k:
                break
        return None

    def step(self) -> None:
        """One inner period: firmware tick on the encoders, then the plant under its volts."""
        self._deliver_due()
        volts = self.firmware.tick(self._reading)
        if self.faults is not None:
            volts = self.faults.on_step(self, volts)
        plant = self.plant
        end = self.tick + self.steps_per_inner
        while self.frames is not None and self._next_capture <= end:
            n = self._next_capture - self.tick
            if n > 0:
                plant.step(volts, n)
                self.tick += n
            self._snapshot_due()
        if end > self.tick:
            plant.step(volts, end - self.tick)
            self.tick = end
        self._reading = self.encoder_reading()
        self.firmware.sense(self._reading)

    def run_to(self, tick: int, stop_on_exit: bool = False) -> None:
        """Step until the board's tick reaches ``tick`` (whole inner periods).

        The inner periods :meth:`fast_periods` allows run in one compiled call
        (:func:`ballplate.rig.board_kernel.board_run`, the same run bit for bit);
        the others in Python (:meth:`step`).  ``stop_on_exit``: stop after the inner
        period in which the ball left the plate.
        """
        while self.tick < tick:
            if stop_on_exit and self.plant.status != "ok":
                return
            self._deliver_due()
            n = self.fast_periods(tick)
            if n > 0:
                self._run_compiled(n, stop_on_exit)
            else:
                self.step()

    compiled = True
    """Run :meth:`run_to`'s quiet inner periods in the compiled kernel (False: always
    :meth:`step`, the Python reference)."""

    def fast_periods(self, tick: int) -> int:
        """How many inner periods from now the compiled kernel may run towards ``tick``.

        Zero while a feature it does not cover is on: motor mode, an armed watchdog
        about to trip, a fault that changes the voltages (or one that begins or ends
        in the next period), a PID with a rate limit or conditional anti-windup.
        Otherwise every period up to ``tick`` that starts before the next command
        arrives, the next fault event and the watchdog's deadline.
        """
        if not self.compiled:
            return 0
        fw = self.firmware
        if fw.motor_mode or self._kernel_config() is None:
            return 0
        n_per = self.steps_per_inner
        now = self.tick
        limit = tick
        if self.pending:
            limit = min(limit, self.pending[0][0])
        if self.faults is not None:
            limit = min(limit, self.faults.quiet_until(now))
        n = -((now - limit) // n_per)  # periods starting before `limit`
        if fw.armed and not fw.watchdog_tripped:
            n = min(n, fw._last_heard + math.floor(fw._watchdog_ticks) - fw.ticks + 1)
        return max(0, n)

    def _deliver_due(self) -> None:
        """Commands whose delay ran out reach the firmware now."""
        pending = self.pending
        while pending and pending[0][0] <= self.tick:
            _, a, b = pending.popleft()
            self.firmware.tilt(a, b)

    def _kernel_config(self) -> Any:
        """The kernel's configuration array for the firmware as it is, or None if the
        kernel cannot run it (a PID with a rate limit or conditional anti-windup)."""
        fw = self.firmware
        pa, pb = fw.pids
        key = self._cfg_key
        if (key is not None and key[0] is pa and key[1] is pb and key[2] is pa.gains
                and key[3] is pb.gains and key[4] == fw._step):
            return self._cfg
        from ballplate.rig import board_kernel as bk

        for pid in (pa, pb):
            if (pid.antiwindup != "back_calculation" or math.isfinite(pid.rate_max)
                    or pid.dt != fw.inner_dt):
                return None
        cfg = np.zeros(bk.CFG_LEN)
        for a, pid in enumerate((pa, pb)):
            g = pid.gains
            cfg[bk.G_GAINS + 6 * a:bk.G_GAINS + 6 * a + 6] = (g.kp, g.ki, g.kd, g.tf, g.b,
                                                                pid.tt)
        cfg[bk.G_STEP] = fw._step
        cfg[bk.G_UMIN] = pa.u_min
        cfg[bk.G_UMAX] = pa.u_max
        if (pb.u_min, pb.u_max) != (pa.u_min, pa.u_max):
            return None
        cfg[bk.G_DT] = fw.inner_dt
        cfg[bk.G_SPI] = self.steps_per_inner
        cfg[bk.G_PHYS_DT] = self.physics_dt
        from ballplate.model.kernels import geometry

        cfg[bk.G_GEO:bk.G_GEO + 6] = np.concatenate(geometry(fw.params))  # the firmware's own
        self._cfg = cfg
        self._cfg_key = (pa, pb, pa.gains, pb.gains, fw._step)
        return cfg

    def _run_compiled(self, n: int, stop_on_exit: bool) -> None:
        """``n`` inner periods in :func:`~ballplate.rig.board_kernel.board_run`: the
        firmware's state packed into its array and written back, captures snapshot."""
        bk = self._bk
        plant = self.plant
        w = self._pack_firmware()
        caps = self._caps
        nc = 0
        ticks = []  # the capture ticks asked for, as Python ints
        after = -1  # the capture tick after the last one asked for
        if self.frames is not None:
            last = self.tick + n * self.steps_per_inner
            k, c = self._next_frame, self._next_capture
            while c <= last:
                if nc == len(caps):
                    caps = self._caps = np.concatenate([caps, caps])
                caps[nc] = c
                ticks.append(c)
                nc += 1
                k += 1
                c = self.frames.capture_tick(k)
            after = c
        if len(self._snaps) < nc:
            self._snaps = np.empty((len(caps), self._snaps.shape[1]))
        snaps = self._snaps
        start = self.tick
        done, taken = bk.board_run(plant._p, plant._tab, plant._s, w, self._cfg, start, n,
                                   caps, nc, snaps, stop_on_exit)
        self.tick = start + done * self.steps_per_inner
        plant._steps += self.tick - start
        self.firmware.ticks += done
        self._unpack_firmware()
        if taken:
            self._keep_captures(snaps, ticks, taken)
            self._next_capture = after if taken == nc else self.frames.capture_tick(
                self._next_frame)

    def _keep_captures(self, snaps: np.ndarray, ticks: Sequence[int], taken: int) -> None:
        """The kernel's first ``taken`` snapshots (at ``ticks``, Python ints) kept as the
        frames from :attr:`_next_frame` on (it moves past them)."""
        bk = self._bk
        tilt, enc = bk.S_READ, bk.S_READ + 4  # the plant's readings of each state
        append, dt, k = self.captures.append, self.physics_dt, self._next_frame
        skip = max(0, taken - (self.captures.maxlen or taken))  # older ones would fall out
        for j in range(skip, taken):
            row = snaps[j].copy()  # one copy: the state and its readings
            append((k + j, ticks[j] * dt, {
                "ball_pos": row[0:2], "ball_vel": row[2:4],
                "tilt": row[tilt:tilt + 2], "measured_tilt": row[enc:enc + 2]}))
        self._next_frame = k + taken

    def _pack_firmware(self) -> np.ndarray:
        """The firmware's state (and the reading it acts on next) packed into the kernel's
        array (``board_kernel.W_*``)."""
        bk = self._bk
        fw = self.firmware
        pa, pb = fw.pids
        w = self._w
        w[0:bk.W_READ + 2] = (
            *fw._ref, *fw._target, *fw._crank_ref, pa.integral, pb.integral,
            pa.dterm, pb.dterm, pa.u, pb.u,
            math.nan if pa._y_prev is None else pa._y_prev,
            math.nan if pb._y_prev is None else pb._y_prev,
            1.0 if pa._fresh else 0.0, 1.0 if pb._fresh else 0.0, *self._reading)
        return w

    def _unpack_firmware(self) -> None:
        """The kernel's array written back into the firmware after one or more inner
        periods ran in it (its reading sensed, with the kernel's linkage of it)."""
        fw = self.firmware
        pa, pb = fw.pids
        (r0, r1, _, _, c0, c1, i0, i1, d0, d1, u0, u1, y0, y1, _, _,
         e0, e1, m0, m1, v0, v1) = self._w.tolist()
        fw._ref = [r0, r1]
        fw._crank_ref = [c0, c1]
        for pid, i, d, u, y, c in ((pa, i0, d0, u0, y0, c0), (pb, i1, d1, u1, y1, c1)):
            pid.integral, pid.dterm, pid.u, pid._y_prev, pid._r_prev = i, d, u, y, c
            pid._fresh = False
        fw.volts = (v0, v1)
        self._reading = (e0, e1)
        fw.sense(self._reading, tilt=(m0, m1))  # the kernel's linkage of that reading

    def _snapshot_due(self) -> None:
        """Snapshot every frame whose capture tick is now."""
        while self.frames is not None and self._next_capture == self.tick:
            p = self.plant  # its readings are fresh arrays: no copies needed
            self.captures.append((self._next_frame, self.t, {
                "ball_pos": p.ball_position(), "ball_vel": p.ball_velocity(),
                "tilt": p.tilt(), "measured_tilt": p.measured_tilt(),
            }))
            self._next_frame += 1
            self._next_capture = self.frames.capture_tick(self._next_frame)


class SimulatedRig:
    """The simulated rig: a :class:`FrameSource` and an :class:`Actuator` on one plant.

    The board is :class:`ballplate.rig.firmware.Firmware` on the plant
    (:class:`SimulatedBoard`), exactly as behind the emulator's
    pseudo-terminal, called directly: :meth:`command_tilt` is its TILT,
    :meth:`level` its LEVEL, :meth:`measured_tilt` the reading a STATE
    reports (float32).  The board is never armed (no HELLO), so its watchdog
    stays off.  ``read()`` steps the board to the next frame's delivery and
    returns that frame, rendered (only the ROI when one is asked) from the
    plant as snapshot at its capture; the schedule is :class:`FrameClock`'s
    (any frame rate; capture at the nearest physics tick to ``k / fps``,
    delivery at the first inner tick at or after capture + latency).

    Parameters
    ----------
    params : RigParams
        The rig, with its imperfections and camera noise.
    seed : int
        Seeds the plant and the renderer's noise.
    ball_pos, ball_vel : tuple of float
        Initial ball state, plate frame, m and m/s.
    render : bool
        False for the fast path: frames carry no image, only ``truth``
        (use with :class:`TruthLocator`).
    inner_design : ballplate.control.InnerDesign, optional
        Gains of the board's inner loop (default
        :func:`ballplate.control.design_inner_pid`).
    scene : ballplate.vision.scene.Scene, optional
        What the camera draws (colour, light, lens distortion...); None: the grey
        default renderer.
    believed_latency : float, optional
        The latency the loop believes, s.  Given, frames are stamped as a real
        camera's: ``t_capture = t_delivery - believed_latency``, the true capture
        instant and latency kept in ``frame.truth["t_capture"]`` and
        ``["latency"]``.  None (default): ``t_capture`` is the true instant.
        :meth:`mismatched` sets it.

    Capabilities (``ballplate.interfaces``): ``truth``, ``status``,
    ``settle_level``, ``roi`` and ``windows`` when it renders, and ``alarms`` once faults are
    injected (:meth:`inject_faults`, ``docs/faults.md``).

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> rig = SimulatedRig(RigParams(), seed=0, ball_pos=(0.05, -0.03))
    >>> frame = rig.read()   # frame 0: captured at 0 s, delivered 30 ms later
    >>> frame.image.shape, frame.t_capture, frame.t_delivery   # px, s, s
    ((480, 640), 0.0, 0.03)
    >>> rig.command_tilt((0.0, 0.02))   # plate-angle reference (alpha, beta), rad
    >>> frames = [rig.read() for _ in range(10)]   # 10 more frames at 50 frames/s
    >>> frames[-1].t_capture, rig.measured_tilt().round(3)   # s; the inner loop follows, rad
    (0.2, array([0.  , 0.02]))
    >>> bool(frames[-1].truth["ball_pos"][0] > 0.05)   # beta > 0 rolls the ball to +x (eq. 4)
    True
    >>> rig.settle_level(), rig.status
    (True, 'ok')
    """

    def __init__(
        self,
        params,
        seed: int = 0,
        ball_pos: tuple[float, float] = (0.0, 0.0),
        ball_vel: tuple[float, float] = (0.0, 0.0),
        render: bool = True,
        inner_design: Any = None,
        scene: Any = None,
        believed_latency: float | None = None,
    ) -> None:
        from ballplate.model.sim import Plant
        from ballplate.rig.firmware import Firmware

        self.params = params
        self.seed = int(seed)
        self.plant = Plant(params, seed=seed, ball_pos=ball_pos, ball_vel=ball_vel)
        self.firmware = Firmware(params, design=inner_design)
        self.board = SimulatedBoard(params, self.plant, self.firmware, seed=seed)
        self.frames = self.board.attach_camera()
        # roi only when frames are rendered (the fast path's frames have no image)
        self.capabilities = frozenset({CAP_TRUTH, CAP_STATUS, CAP_SETTLE_LEVEL}
                                      | ({CAP_ROI, CAP_WINDOWS} if render else set()))
        self.renderer = None
        if render:
            from ballplate.vision.camera import Camera
            from ballplate.vision.render import Renderer

            # a scene (ballplate.vision.scene.Scene) draws colour, light, lens distortion
            self.camera = scene.camera(params) if scene is not None else Camera.from_params(params)
            self.renderer = Renderer(self.camera, params, seed=seed, scene=scene)
        self._next = 0
        self._closed = False
        self.faults: Any = None  # the fault injector (inject_faults), or None
        self.ball_on_plate = True
        self.believed_latency = None if believed_latency is None else float(believed_latency)

    @classmethod
    def mismatched(cls, belief: Any, truth: Any, **kwargs: Any) -> SimulatedRig:
        """A rig whose plant is ``truth`` while the loop believes ``belief`` (RigParams).

        The plant, the motors and the camera that draws are the truth; the board's
        inner loop is designed from ``belief`` (unless ``inner_design`` is given) and
        frames are stamped with the believed latency (``believed_latency``).  With
        ``truth`` None or equal to ``belief``: ``SimulatedRig(belief, **kwargs)``.

        Examples
        --------
        >>> from ballplate.model.params import RigParams
        >>> belief = RigParams()
        >>> rig = SimulatedRig.mismatched(belief, belief.with_values({"camera.latency": 0.06}))
        >>> frame = rig.read()
        >>> frame.t_delivery, frame.t_capture, frame.truth["t_capture"]   # s
        (0.06, 0.03, 0.0)
        """
        if truth is None or truth == belief:
            return cls(belief, **kwargs)
        if kwargs.get("inner_design") is None:
            from ballplate.control.design import design_inner_pid

            kwargs["inner_design"] = design_inner_pid(belief)
        return cls(truth, believed_latency=belief.camera.latency, **kwargs)

    # -- faults --
    def inject_faults(self, specs: Any, seed: int | None = None) -> Any:
        """Inject faults (``ballplate.faults.FaultSpec``, or spec strings) into this rig.

        Returns the :class:`ballplate.rig.faults.FaultInjector`; the rig then
        declares ``alarms`` (the loop hands it its AlarmLog and every row).
        ``seed`` (default the rig's) seeds random drops and garbage.
        """
        from ballplate.rig.faults import FaultInjector

        injector = FaultInjector(self, specs, seed=self.seed if seed is None else seed)
        self.capabilities = self.capabilities | {CAP_ALARMS}
        return injector

    def attach_alarms(self, alarms: Any) -> None:
        """The loop's AlarmLog: the fault injector raises its alarms there."""
        if self.faults is not None:
            self.faults.attach_alarms(alarms)

    def observe(self, row: dict[str, float]) -> None:
        """Every logged row (the injector judges recovery from them)."""
        if self.faults is not None:
            self.faults.observe(row)

    def remove_ball(self) -> None:
        """Take the ball off the plate (camera calibration): frames show the plate and its
        markers only, and keep coming whatever the simulated ball does."""
        self.ball_on_plate = False

    def move_camera(self, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0,
                    shift=(0.0, 0.0, 0.0)) -> None:
        """Knock the simulated camera: turn it about its own centre, then shift it.

        Moves the TRUE camera, the one the renderer draws with
        (``self.camera``); a camera calibrated earlier and used for
        localisation is not touched (that is what a knock does).  The axes
        are the world's, through the camera centre: ``roll`` about X,
        ``pitch`` about Y, ``yaw`` about Z (vertical, near this overhead
        camera's optical axis), rad, turned as ``Rz(yaw) Ry(pitch) Rx(roll)``
        (right-handed: positive turns counter-clockwise seen from the axis'
        positive end); ``shift`` (x, y, z), m, world frame.  Moves compose
        (each acts on the camera as it is).  A 1 deg pitch moves the image of
        the plate by about 25 px (14 mm on the plate).

        Examples
        --------
        >>> import math
        >>> from ballplate.model.params import RigParams
        >>> rig = SimulatedRig(RigParams())
        >>> before = rig.camera.project([0.0, 0.0, 0.0])
        >>> rig.move_camera(pitch=math.radians(1.0))
        >>> float(np.linalg.norm(rig.camera.project([0.0, 0.0, 0.0]) - before)).__round__(1)  # px
        24.9
        """
        from ballplate.model.dynamics import plate_rotation

        if self.renderer is None:
            raise RuntimeError("the fast path (render=False) has no camera to move")
        rx = plate_rotation(np.array([float(roll), 0.0]))   # Rx(roll) (eq. 11's factor)
        ry = plate_rotation(np.array([0.0, float(pitch)]))  # Ry(pitch)
        c, s = math.cos(float(yaw)), math.sin(float(yaw))
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.camera = self.camera.moved(rz @ ry @ rx, shift)
        self.renderer.set_camera(self.camera)

    def chunk_board(self) -> SimulatedBoard | None:
        """The board, when the loop may run compiled chunks of frames on it now
        (``ballplate.chunked``): no rendering, no faults, the firmware in closed loop,
        unarmed, with PIDs the board kernel covers, the ball on the plate; else None."""
        b, fw = self.board, self.firmware
        if (self.renderer is not None or self.faults is not None or b.faults is not None
                or self._closed or not self.ball_on_plate or self.plant.status != "ok"
                or not b.compiled
                or b.frames is not self.frames or self.frames.delay is not None
                or fw.motor_mode or fw.armed
                or fw.watchdog_tripped or b._kernel_config() is None):
            return None
        return b

    # -- Actuator --
    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        if self.faults is not None:  # the link may lose or garble the command
            tilt_ref = self.faults.command(tilt_ref)
            if tilt_ref is None:
                return
        a, b = (tilt_ref.tolist() if isinstance(tilt_ref, np.ndarray) and tilt_ref.shape == (2,)
                else (tilt_ref[0], tilt_ref[1]))
        self.board.tilt(float(a), float(b))

    def measured_tilt(self) -> np.ndarray:
        if self.faults is not None:  # a lost reply leaves the last one the host had
            return self.faults.reply(self.firmware.measured_tilt)
        return self.firmware.measured_tilt

    def level(self) -> None:
        if self.faults is not None and self.faults.command(np.zeros(2)) is None:
            return
        self.board.level()

    def close(self) -> None:
        self._closed = True

    @property
    def status(self) -> str:
        """The plant's status: ``"ok"`` or ``"ball_left_plate"``."""
        return self.plant.status

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3, wait=None,
                     hold: float = 0.1) -> bool:
        """Level the plate and run the inner loop (no frames) until the encoders read level.

        Also after the ball has left the plate, when :meth:`read` gives no more
        frames: the plant keeps integrating the plate and the motors.  Returns
        True once every encoder tilt has stayed within ``tol`` (rad) for
        ``hold`` s, within ``timeout`` s of plant time.  ``wait`` is ignored
        (the plant's clock is the simulation's own); it keeps the signature of
        ``ballplate.rig.serial_board.SerialBoard.settle_level``.
        """
        self.level()
        inner_dt = self.params.inner_dt
        need = max(1, int(round(hold / inner_dt)))
        good = 0
        for _ in range(int(round(timeout / inner_dt))):
            self.board.step()
            good = good + 1 if float(np.max(np.abs(self.measured_tilt()))) < tol else 0
            if good >= need:
                return True
        return False

    # -- FrameSource --
    def read(self, roi: tuple[int, int, int, int] | None = None,
             windows: Any = None) -> Frame | None:
        """Advance to the next frame's delivery and return it (None once the ball left).

        ``roi`` ``(u0, v0, w, h)``: render only that patch.  ``windows``: further
        patches of the same frame, in ``frame.windows`` (with a ``roi`` only: without
        one the whole frame is rendered, which holds them all), a :class:`FramePatches`
        (drawn when looked at).
        """
        if self._closed or (self.ball_on_plate and self.plant.status != "ok"):
            return None
        board, k, faults = self.board, self._next, self.faults
        if faults is not None:  # frames that never arrive
            k = faults.next_frame(k)
        board.run_to(self.frames.delivery_tick(k), stop_on_exit=self.ball_on_plate)
        if self.ball_on_plate and self.plant.status != "ok":
            return None
        _, t_cap, truth = board.capture(k)
        self._next = k + 1
        if faults is not None:  # what the scene shows (an occluded ball is not visible)
            truth = faults.frame_truth(t_cap, truth)
        wins: tuple = ()
        if self.renderer is None:
            image = _NO_IMAGE
            origin = (0, 0)
        else:
            opts = _NO_OPTIONS if faults is None else faults.frame_options(t_cap, truth)
            ball = truth["ball_pos"] if self.ball_on_plate else None
            if windows and roi is not None:  # one frame's patches, one noise draw
                # the windows drawn when looked at, or only the parts a reader needs
                paint = self.renderer.painter(truth["tilt"], ball, ball_vel=truth["ball_vel"],
                                              t=t_cap, **opts)
                image, = paint([roi])
                wins = FramePatches(windows, paint)
            else:
                image = self.renderer.render(truth["tilt"], ball, ball_vel=truth["ball_vel"],
                                             roi=roi, t=t_cap, **opts)
            origin = (0, 0) if roi is None else (int(roi[0]), int(roi[1]))
        t_seen = t_cap
        if self.believed_latency is not None:  # stamped as a real camera: delivery - latency
            truth = {**truth, "t_capture": t_cap, "latency": board.t - t_cap}
            t_seen = board.t - self.believed_latency
        # positional (image, t_capture, index, origin, t_delivery, truth, windows): half
        # the cost of keywords
        return Frame(image, t_seen, k, origin, board.t, truth, wins)
