"""The closed loop: camera frames -> detector -> localisation -> estimator ->
outer controller -> plate-angle references -> inner loop -> plant (paper Fig. 5).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballplate import results, units
from ballplate.alarms import AlarmLog
from ballplate.interfaces import (
    CAP_ALARMS,
    CAP_WINDOWS,
    Actuator,
    Frame,
    FrameSource,
    Recorder,
)
from ballplate.results import RunResult, SignalBuffer

LOOP_COLUMNS = tuple(results.LOOP_COLUMNS)
"""Columns of the per-frame log, in order (SI units in the names; unit, meaning and the
instant each value holds at: ``ballplate.results.LOOP_COLUMNS``)."""

STATUS_CODES = {"init": 0, "tracking": 1, "coasting": 2, "lost": 3}
"""Estimator status as a number in the log's ``status`` column."""

FOLLOW_TOL = 0.02
"""A plate axis farther than this from its command, rad (1.1 deg), for :data:`FOLLOW_TIME`
raises a ``motor`` alarm (assumption: nominal steps exceed it for a few frames, while the
rate-limited reference runs ahead of the inner loop, never for 0.3 s)."""
FOLLOW_TIME = 0.3
"""How long an axis must stay off its command for a ``motor`` alarm, s (assumption: about
three settling times of the inner loop)."""
RESUME_GAP = 0.25
"""After this long without a frame, s, the loop restarts the controller (its integrators and
filters would take the whole gap as one step) and rate-limits the next command as over one
frame period (assumption: 12 periods at 50 fps, beyond any jitter, within the estimator's
0.5 s coast time)."""
RAMP_TIME = 0.3
"""For this long after the ball is found again or the frames resume after a gap, s, the
rate limit is :data:`RAMP_RATE` (assumption: about two settling times of the outer loop)."""
RAMP_RATE = 0.5
"""There the command may change at most this fast, rad/s, not ``limits.tilt_rate_max``:
the controller restarts on a fresh estimate whose velocity is still settling, and a
full-rate swing of the plate there can throw the ball off (seen in the soak,
``bench/soak.py``).  Assumption: twice the fastest command change of a nominal run."""
REARM_TIME = 1.0
"""An alarm of the loop's watch (latency, frames_dropped, motor) is raised again only after
this long, s, so a burst of late or missing frames is one alarm."""


_NAN2 = (math.nan, math.nan)


_NDARRAY, _F64 = np.ndarray, np.dtype(np.float64)


def _pair(v) -> tuple[float, float]:
    """``(float, float)`` of a length-2 array, list or tuple (one C call for an array)."""
    if type(v) is _NDARRAY and v.dtype == _F64:  # tolist gives Python floats already
        a, b = v.tolist()
        return a, b
    if isinstance(v, np.ndarray):
        a, b = v.tolist()
        return float(a), float(b)
    return float(v[0]), float(v[1])


def _clip(x: float, last: float, step: float, m: float) -> float:
    """``min(max(min(max(x, last - step), last + step), -m), m)``, the same float (NaN and
    ties included: ``max(u, v)`` is ``v if v > u else u``, ``min(u, v)`` ``v if v < u else
    u``) without four builtin calls: ``x`` within ``step`` of ``last``, then within +-m."""
    lo = last - step
    x = lo if lo > x else x
    hi = last + step
    x = hi if hi < x else x
    lo = -m
    x = lo if lo > x else x
    return m if m < x else x


def _mm_text(pos) -> str:
    """``"(x, y) mm"`` of a plate position in m, for messages."""
    return f"({units.m_to_mm(float(pos[0])):.1f}, {units.m_to_mm(float(pos[1])):.1f}) mm"


@dataclass
class Sighting:
    """What a locator found in one frame."""

    found: bool
    position: np.ndarray | None = None  # (2,) plate frame, m
    uv: tuple[float, float] = (float("nan"), float("nan"))
    reason: str = ""
    size_ratio: float = float("nan")  # measured / configured image radius (Detection)


LATENCY_ALARM_STEP = 0.01
"""A change of the estimator's camera latency (s) from the last one reported (at first the
rig file's) that raises a ``camera_latency`` alarm.  Assumption: two of the latency bank's
5 ms steps; a change of one step is within its resolution and happens on a plant whose
latency is the believed one."""

LATENCY_ALARM_HOLD = 1.0
"""How long (s) the estimator's latency must stay :data:`LATENCY_ALARM_STEP` or more from
the last one reported before the alarm.  Assumption: 1 s; in the first frames of a run the
latency bank may hop a few steps and come back (measured: to 10 ms and back on a plant
whose latency was the believed 30 ms)."""


class VisionLocator:
    """Detector + localisation: frame -> ball position on the plate (paper sec. 3).

    Parameters
    ----------
    camera : ballplate.vision.camera.Camera
        The camera model used for localisation (e.g. the calibrated one).
    params : RigParams
    detector : optional
        A ``ballplate.vision.detect.BallDetector``; default one built for ``camera``.
    window : int, optional
        Side of the ROI asked from the camera, px; default the detector's
        window plus 8 px for the prediction error.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams, SimulatedRig
    >>> p = RigParams()
    >>> rig = SimulatedRig(p, seed=0, ball_pos=(0.05, -0.03))   # ball at (50, -30) mm
    >>> locator = VisionLocator(rig.camera, p)
    >>> frame = rig.read()   # full 640 x 480 frame
    >>> tilt = rig.measured_tilt()   # encoder tilt, rad
    >>> seen = locator.locate(frame, tilt)
    >>> seen.found, bool(np.abs(seen.position - frame.truth["ball_pos"]).max() < 2e-4)  # m
    (True, True)

    While tracking, only a window around the predicted ball is read:

    >>> roi = locator.roi(seen.position, tilt)   # (u0, v0, w, h), px
    >>> roi[2:], rig.read(roi).image.shape
    ((72, 72), (72, 72))
    """

    def __init__(self, camera, params, detector=None, window: int | None = None) -> None:
        from ballplate.vision import localize  # pure maths: imported once, not per frame
        from ballplate.vision.detect import BallDetector  # OpenCV stays out of the pure modules

        self._localize = localize
        self.camera = camera
        self.params = params
        self.detector = detector if detector is not None else BallDetector(camera, params)
        self.window = int(window) if window is not None else int(self.detector.window) + 8
        self._sensor = (camera.height, camera.width)

    def warm_up(self) -> None:
        """Run the detector once on a synthetic ball (see ``BallDetector.warm_up``)."""
        warm = getattr(self.detector, "warm_up", None)
        if warm is not None:
            warm()

    def roi(self, predicted_pos: np.ndarray | None, tilt: np.ndarray):
        """Window ``(u0, v0, w, h)`` around the predicted ball, or None for the full frame."""
        if predicted_pos is None:
            return None
        u, v = self._localize.ball_centre_pixel(self.camera, self.params, tilt, predicted_pos)
        w = self.window
        u0 = int(round(u - w / 2))
        v0 = int(round(v - w / 2))
        u0 = min(max(u0, 0), self.camera.width - w)
        v0 = min(max(v0, 0), self.camera.height - w)
        return (u0, v0, w, w)

    def locate(self, frame: Frame, tilt: np.ndarray, predicted_uv=None) -> Sighting:
        """Detect the ball in ``frame`` and locate it with the plate tilt at capture."""
        det = self.detector.detect(frame.image, predicted_uv=predicted_uv, origin=frame.origin,
                                   sensor_shape=self._sensor)
        if not det.found:
            return Sighting(False, reason=det.reason)
        if 2 * det.radius_px + 14 > self.window:  # a ball larger than configured
            self.window = int(2 * math.ceil(1.15 * det.radius_px) + 14)
        uv = np.array([det.u, det.v])  # locate_ball removes a lens distortion itself
        # two fixed-point iterations of the silhouette-bias correction leave < 1e-6 px
        # (each shrinks the error ~1e3 times, see locate_ball)
        pos = self._localize.locate_ball(self.camera, uv, tilt, self.params, iterations=2)
        return Sighting(True, np.asarray(pos, float), (float(det.u), float(det.v)),
                        size_ratio=float(det.size_ratio))


class TruthLocator:
    """Fast path for tests: the true capture-time position plus Gaussian noise.

    It reads ``frame.truth["ball_pos"]`` (simulator frames only) and adds
    seeded noise of ``sigma`` per axis, m; no image is rendered or searched.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams, SimulatedRig
    >>> rig = SimulatedRig(RigParams(), ball_pos=(0.05, -0.03), render=False)
    >>> frame = rig.read()
    >>> frame.image.shape, frame.truth["ball_pos"]   # no image; the true position, m
    ((0, 0), array([ 0.05, -0.03]))
    >>> seen = TruthLocator(sigma=2.5e-4, seed=0).locate(frame, np.zeros(2))
    >>> seen.found, bool(np.abs(seen.position - frame.truth["ball_pos"]).max() < 1e-3)  # m
    (True, True)
    >>> again = TruthLocator(sigma=2.5e-4, seed=0).locate(frame, np.zeros(2))
    >>> bool(np.array_equal(again.position, seen.position))   # same seed, same noise
    True
    """

    geometric = False
    """It uses no camera geometry: it ignores the tilt it is passed and asks for no window
    (:meth:`roi` is None), so the loop neither interpolates the tilt at capture for it nor
    predicts where the ball will be next (a locator without this attribute is taken to
    use both)."""

    NOISE_BLOCK = 256
    """Sightings whose noise is drawn in one call (the same values as one draw of 2 per
    sighting: ``Generator.normal`` draws element by element, in order)."""

    def __init__(self, sigma: float = 2.5e-4, seed: int = 0) -> None:
        self.sigma = float(sigma)
        self.rng = np.random.default_rng(seed)
        self._noise: list[float] = []  # drawn ahead, x and y interleaved, m
        self._next = 0

    def roi(self, predicted_pos, tilt):
        return None

    def chunk_noise(self, n: int) -> np.ndarray:
        """The noise of the next ``n`` sightings (``2 n`` values, m, x and y interleaved),
        drawn ahead in the same blocks :meth:`locate` draws (the compiled chunk's protocol,
        :mod:`ballplate.chunked`); nothing is taken until :meth:`chunk_taken`.

        >>> a, b = TruthLocator(seed=0), TruthLocator(seed=0)
        >>> ahead = a.chunk_noise(300)   # beyond one block
        >>> frame = Frame(np.zeros((0, 0)), 0.0, 0, truth={"ball_pos": np.zeros(2)})
        >>> seen = [b.locate(frame, None).position for _ in range(300)]
        >>> bool(np.array_equal(ahead, np.concatenate(seen)))
        True
        """
        j, need = self._next, 2 * int(n)
        if j:  # the values taken are dropped (the list stays short)
            self._noise, self._next, j = self._noise[j:], 0, 0
        while len(self._noise) < need:
            self._noise += self.rng.normal(0.0, self.sigma, 2 * self.NOISE_BLOCK).tolist()
        return np.array(self._noise[:need])

    def chunk_taken(self, n: int) -> None:
        """``n`` sightings were made from :meth:`chunk_noise`'s values."""
        self._next += 2 * int(n)

    def locate(self, frame: Frame, tilt: np.ndarray | None, predicted_uv=None) -> Sighting:
        truth = frame.truth
        if truth is None or truth.get("visible", True) is False:
            return Sighting(False, reason="no truth")
        j = self._next
        if j == len(self._noise):
            self._noise = self.rng.normal(0.0, self.sigma, 2 * self.NOISE_BLOCK).tolist()
            j = 0
        self._next = j + 2
        x, y = _pair(truth["ball_pos"])
        return Sighting(True, np.array((x + self._noise[j], y + self._noise[j + 1])))



class _DeferredInterrupt:
    """Ctrl-C during :meth:`Loop.run` taken at the next frame boundary.

    Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT
    arrives: inside a compiled (numba) call it surfaces as a ``SystemError``, and
    between writing a log row and counting it the summary disagrees with the log.
    While a loop runs with Python's default SIGINT handler in place, the handler
    only notes the request; :meth:`checkpoint` raises ``KeyboardInterrupt`` after a
    whole frame (row written and counted).  A second Ctrl-C before that raises at
    once, as usual.  Other handlers (a rig session's, which stops the pacer
    itself) are left alone.
    """

    def __init__(self) -> None:
        self.pending = False

    def _on_sigint(self, signum, frame) -> None:
        if self.pending:  # asked twice: now
            raise KeyboardInterrupt
        self.pending = True

    @contextlib.contextmanager
    def installed(self):
        if (threading.current_thread() is not threading.main_thread()
                or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
            yield self
            return
        self.pending = False
        signal.signal(signal.SIGINT, self._on_sigint)
        try:
            yield self
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        self.checkpoint()  # a Ctrl-C during the last frame is not lost

    def checkpoint(self) -> None:
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt

class Loop:
    """The closed loop of Fig. 5, the same few lines for the simulator and a real rig.

    Per frame: read (only the detector's window when tracking; the whole frame
    after a miss) -> detect and
    locate with the encoder tilt at capture -> estimator update -> outer
    controller at the time the command acts -> safety limits (tilt and tilt
    rate) -> ``actuator.command_tilt`` -> ``recorder.write(row)``.  A locator with
    ``geometric = False`` (:class:`TruthLocator`) is passed no tilt (None) and no
    window is predicted for it.  On the fast path (a simulated rig without rendering,
    :class:`TruthLocator`, the LQR's fused frame) :meth:`run` runs the frames many at a
    time in one compiled call, the same run bit for bit (:mod:`ballplate.chunked`,
    :attr:`chunked`; ``chunk_frames``: how many of the last run's frames it ran).

    Ball lost (estimator status ``"lost"``): the plate is levelled smoothly
    (the reference decays with time constant ``level_tau`` under the rate
    limit), the controller's integrators are reset, and control resumes when
    the ball is found again.  After a gap in the frames longer than
    :data:`RESUME_GAP` the controller restarts too; after either, the command's
    rate limit is :data:`RAMP_RATE` for :data:`RAMP_TIME`.  The loop raises
    alarms for what it sees (``_watch``): ``latency``, ``frames_dropped``, ``motor``.

    Parameters
    ----------
    source : FrameSource
    actuator : Actuator
    controller : ballplate.control.Controller
    locator : VisionLocator or TruthLocator (anything with ``roi`` and ``locate``)
    params : RigParams
        Camera period and latency (used when a frame has no delivery time) and limits.
    estimator : ballplate.control.estimate.BallEstimator, optional
    recorder : Recorder, optional
    level_tau : float
        Time constant of the levelling when the ball is lost, s.
    alarms : ballplate.alarms.AlarmLog, optional
        Where the run's alarms go; default a new one that forwards each alarm to
        ``recorder.write_alarm`` when the recorder has it (a run folder's
        ``alarms.jsonl``).  The loop raises ``ball_lost``, ``ball_found``,
        ``ball_not_found`` and ``ball_size``.
    watch : optional
        A frame watcher such as ``ballplate.vision.drift.DriftWatch``: before
        each read ``watch.due()`` says whether to read the whole frame, and
        after the ball is located ``watch.check(loop, frame, tilt, ball_uv)``
        looks at it (it may raise alarms, swap ``locator.camera`` or call
        :meth:`stop`).  From a source with ``CAP_WINDOWS`` and a ball window, a
        watch with ``windows(camera, tilt)`` gets those patches of the frame
        (``frame.windows``) beside the ball's window instead of the whole frame.
    not_found_timeout : float or None
        The ball not found once within this long from the start of the run, s:
        the run ends with status ``"ball_not_found"`` (alarm ``ball_not_found``,
        its one-line message saying why the detector found nothing).  None: never.

    Examples
    --------
    The default controller brings the ball from (50, 0) mm to the centre of the
    simulated rig, on the fast path (no rendering; :class:`TruthLocator`):

    >>> from ballplate import RigParams, SimulatedRig, Step, make_controller
    >>> p = RigParams()
    >>> rig = SimulatedRig(p, seed=0, ball_pos=(0.05, 0.0), render=False)
    >>> ctl = make_controller("default", p)
    >>> loop = Loop(rig, rig, ctl, TruthLocator(seed=1), p)
    >>> move = Step((0.05, 0.0), (0.0, 0.0), smooth_time=ctl.step_smooth_time)
    >>> r = loop.run(move, duration=3.0)   # s
    >>> r.kind, r.status, len(r)   # one row per frame, 50 frames/s
    ('loop', 'ok', 150)
    >>> float(r["latency_s"][0]), r.unit("latency_s")   # capture to command
    (0.03, 's')
    >>> bool(abs(r["x_m"][-1]) < 2e-3 and abs(r["y_m"][-1]) < 2e-3)   # within 2 mm, m
    True
    """

    def __init__(
        self,
        source: FrameSource,
        actuator: Actuator,
        controller,
        locator,
        params,
        estimator=None,
        recorder: Recorder | None = None,
        level_tau: float = 0.3,
        alarms: AlarmLog | None = None,
        watch=None,
        not_found_timeout: float | None = 2.0,
    ) -> None:
        from ballplate.control.estimate import BallEstimator

        self.source, self.actuator, self.controller = source, actuator, controller
        self.locator, self.params, self.recorder = locator, params, recorder
        self.estimator = estimator if estimator is not None else BallEstimator(params)
        self.level_tau = float(level_tau)
        # a controller with preview (MPC) is given the whole reference before each update
        self._preview = bool(getattr(controller, "wants_preview", False))
        if alarms is None:
            alarms = AlarmLog(sink=getattr(recorder, "write_alarm", None))
        self.alarms = alarms
        self.watch = watch
        # a source that renders windows: a watched frame is the ball's window and the
        # watch's (DriftWatch.windows), not the whole frame
        self._windows = (watch is not None and hasattr(watch, "windows")
                         and CAP_WINDOWS in getattr(source, "capabilities", ()))
        self.stop_reason: str | None = None
        self.not_found_timeout = None if not_found_timeout is None else float(not_found_timeout)
        self._ever_found = False
        self._last_reason = ""
        self._size_warned = False
        self.t_run = 0.0  # run time of the last frame (its t_s), s
        self.tilt_cmd = np.zeros(2)
        self._t_last: float | None = None
        self._ramp_until = -math.inf
        self._roi = None
        self._predicted_uv = None
        # a locator without geometry (TruthLocator): no capture tilt, no window to predict
        self._geometric = bool(getattr(locator, "geometric", True))
        cam = params.camera
        self._latency, self._period = float(cam.latency), float(cam.period)
        self._late = self._latency + self._period  # beyond this capture-to-now: late
        self._was_lost = False
        self.lost_events = 0
        self._latency_reported = float(params.camera.latency)  # the last latency reported, s
        self._latency_moved: float | None = None  # since when the latency differs from it, s
        self.rows = 0
        self.chunk_frames = 0  # of the last run's frames, those run in compiled chunks
        self._buffer: SignalBuffer | None = None
        self._last_row: dict[str, float] | None = None
        self._last_index: int | None = None
        self._off_since: float | None = None
        self._raised: dict[str, float] = {}
        # devices that raise alarms themselves (fault injection) get the log and every row
        self._observers = [d for d in {id(d): d for d in (source, actuator)}.values()
                           if CAP_ALARMS in getattr(d, "capabilities", ())]
        for d in self._observers:
            d.attach_alarms(self.alarms)
        from ballplate.control.fused import FusedFrame

        # one compiled call a frame when the estimator and the controller offer it
        self._fused = (FusedFrame.offer(self.estimator, controller)
                       if self.fused and not self._preview else None)

    chunked = True
    """Run the fast path's frames many at a time in one compiled call when every part
    offers it (:mod:`ballplate.chunked`; the same run bit for bit); False (on the class or
    a loop, at any frame): frame by frame (:meth:`step`)."""

    fused = True
    """Run the estimator's update and prediction and the controller's law as one compiled
    call a frame when both offer it (:mod:`ballplate.control.fused`; the same run bit for
    bit); False (on the class or a loop, at any frame): the general path, one call each."""

    def _limit(self, tilt: np.ndarray, dt: float, t_now: float) -> np.ndarray:
        lim = self.params.limits
        step = (lim.tilt_rate_max if t_now >= self._ramp_until else RAMP_RATE) * dt
        m = lim.tilt_command_max
        (a, b), (ca, cb) = tilt.tolist(), self.tilt_cmd.tolist()  # scalars: no temporaries
        return np.array((_clip(a, ca, step, m), _clip(b, cb, step, m)))

    def step(self, reference, t0: float = 0.0) -> dict[str, float] | None:
        """Run one frame; returns the logged row, or None when the source has no frame."""
        watched = self.watch is not None and self.watch.due()
        if watched and self._windows and self._roi is not None:
            # where the watch looks, from the latest encoder tilt (held past the last sample)
            wins = self.watch.windows(self.locator.camera, self.estimator.tilt_at(math.inf))
            frame = self.source.read(self._roi, windows=wins)
        else:
            frame = self.source.read(None if watched else self._roi)
        if frame is None:
            return None
        est = self.estimator
        t_cap, t_del = frame.t_capture, frame.t_delivery
        delivered = math.isfinite(t_del)
        t_now = t_del if delivered else t_cap + self._latency
        measured = self.actuator.measured_tilt()
        est.record_tilt(t_now, measured)
        # the tilt at the frame's capture, at the latency the estimator uses (it may
        # have measured one other than the believed latency the stamp is made with)
        tilt_c = (est.tilt_at(est.capture_time(t_cap)) if self._geometric or watched
                  else None)
        seen = self.locator.locate(frame, tilt_c, self._predicted_uv)
        self.t_run = t_now - t0
        found = seen.found
        if watched:
            self.watch.check(self, frame, tilt_c, seen.uv if found else None)
        self._check_sighting(seen, t_del - t0 if delivered else None)
        fused, cmd = self._fused, None
        if (fused is not None and fused.estimator is est and fused.controller is self.controller
                and self.fused):
            # one compiled call: update, estimate and the controller's law (the reference
            # is asked first; the resets _command would make before the law, made in it)
            ref = reference(t_now - t0)
            dt = self.params.camera.period if self._t_last is None else t_now - self._t_last
            accepted, e, cmd = fused.frame(t_cap, seen.position if found else None, t_now,
                                           ref, dt > RESUME_GAP or self._was_lost)
        else:
            accepted, e = est.update(t_cap, seen.position if found else None), None
        lat = getattr(est, "latency", None)
        if lat is None or abs(lat - self._latency_reported) < LATENCY_ALARM_STEP:
            self._latency_moved = None
        elif self._latency_moved is None:
            self._latency_moved = t_now
        elif t_now - self._latency_moved >= LATENCY_ALARM_HOLD:
            self._latency_reported, self._latency_moved = float(lat), None
            self.alarm("camera_latency",
                       f"the ball's motion fits a camera latency of {units.s_to_ms(lat):.0f} "
                       f"ms (rig file: {units.s_to_ms(self.params.camera.latency):.0f} ms); "
                       f"the estimator uses it now (measure it: ballplate identify)")
        if e is None:
            e = est.estimate(t_now)  # predicted to the time the command acts
            ref = reference(t_now - t0)
        if self._preview:
            self.controller.set_preview(reference, t0)
        self._watch(frame, t_now - t_cap, measured)
        self.tilt_cmd = self._command(e, ref, t_now, cmd)
        if self.stop_reason is None:
            self.actuator.command_tilt(self.tilt_cmd)
        else:  # a safe stop: the plate goes level, nothing else is commanded
            self.tilt_cmd = np.zeros(2)
            self.actuator.level()
        if self._geometric:
            self._next_window(accepted and e.status == "tracking", frame, tilt_c)
        row = self._row(frame, seen, e, ref, t_now, t0)
        if self.recorder is not None:
            self.recorder.write(row)
        for d in self._observers:
            d.observe(row)
        return row

    def _watch(self, frame: Frame, latency: float, measured: np.ndarray) -> None:
        """Alarms from what the loop itself sees: a late frame (``latency``: capture to
        now beyond the camera's latency plus one period), missing frames (a gap in the
        frame indices) and a plate axis that does not follow its command (``motor``:
        beyond :data:`FOLLOW_TOL` for :data:`FOLLOW_TIME`)."""
        t = self.t_run
        if latency > self._late and self._rearmed("latency", t):
            self.alarm("latency", f"frame {frame.index} arrived {units.s_to_ms(latency):.0f} "
                       f"ms after capture (nominal {units.s_to_ms(self._latency):.0f} ms)")
        index = frame.index
        last, self._last_index = self._last_index, index
        if last is not None and index > last + 1 and self._rearmed("frames_dropped", t):
            self.alarm("frames_dropped", f"{index - last - 1} frame(s) missing before "
                       f"frame {index}")
        m0, m1 = _pair(measured)
        c0, c1 = _pair(self.tilt_cmd)
        off_a = abs(m0 - c0)
        off_b = abs(m1 - c1)
        off = max(off_a, off_b)
        if off <= FOLLOW_TOL:
            self._off_since = None
        elif self._off_since is None:
            self._off_since = t
        elif (t - self._off_since >= FOLLOW_TIME and self._off_since > self._raised.get(
                "motor", -math.inf) and self._rearmed("motor", t)):
            axis = "alpha" if off_a >= off_b else "beta"
            self.alarm("motor", f"the plate's {axis} axis is {units.rad_to_deg(off):.1f} deg "
                       f"off its command for {t - self._off_since:.1f} s")

    def _rearmed(self, kind: str, t: float) -> bool:
        """True (and noted) unless the watch raised ``kind`` within :data:`REARM_TIME`."""
        if t - self._raised.get(kind, -math.inf) < REARM_TIME:
            return False
        self._raised[kind] = t
        return True

    def _command(self, e, ref, t_now: float, fused=None) -> np.ndarray:
        """Controller output (or smooth levelling when the ball is lost), limited.

        ``fused``: the controller's output already computed this frame, its resets
        included (:class:`ballplate.control.fused.FusedFrame`), or None."""
        dt = self.params.camera.period if self._t_last is None else t_now - self._t_last
        self._t_last = t_now
        if dt > RESUME_GAP:  # frames stopped for a while: start the controller afresh
            if fused is None:
                self.controller.reset()
            dt = self.params.camera.period
            self._ramp_until = t_now + RAMP_TIME
        if e.status in ("tracking", "coasting"):
            if self._was_lost:
                if fused is None:
                    self.controller.reset()
                self._was_lost = False
                if self.lost_events:  # found again (not the first sighting)
                    self._ramp_until = t_now + RAMP_TIME
                    self.alarm("ball_found", f"ball seen again at {_mm_text(e.position)}")
            cmd = self.controller.update(t_now, e, ref) if fused is None else fused
        else:  # lost (or never seen): level smoothly, forget the integrators
            if not self._was_lost:
                self.lost_events += e.status == "lost"
                if e.status == "lost":
                    self.alarm("ball_lost", f"ball lost near {_mm_text(e.position)}; "
                               "levelling the plate")
                self.controller.reset()
                self._was_lost = True
            cmd = self.tilt_cmd * math.exp(-dt / self.level_tau)
        return self._limit(np.asarray(cmd, float), dt, t_now)

    def stop(self, reason: str) -> None:
        """Stop safely after this frame: the plate is levelled and :meth:`run` returns with
        status ``"safe_stop"`` and ``meta["stop_reason"] = reason`` (one line)."""
        if self.stop_reason is None:
            self.stop_reason = str(reason)
        self.actuator.level()

    def _check_sighting(self, seen: Sighting, t_s: float | None) -> None:
        """Remember whether the ball was ever found (and why not); warn once about a
        ball whose image size disagrees with the rig file (alarm ``ball_size``)."""
        if not seen.found:
            self._last_reason = seen.reason
            return
        self._ever_found = True
        if self._size_warned:  # warned once: the ratio is not looked at again
            return
        ratio = getattr(seen, "size_ratio", math.nan)
        if math.isfinite(ratio) and abs(ratio - 1) > 0.15:
            self._size_warned = True
            self.alarm("ball_size", f"the ball looks {100 * (ratio - 1):+.0f} % "
                       "the size the rig file gives (ball radius and camera); it is tracked "
                       "anyway, with the configured radius: check the ball or run "
                       "`ballplate vision setup`", t_s=t_s)

    def alarm(self, kind: str, message: str, t_s: float | None = None):
        """Raise an alarm at run time ``t_s`` (default: the current frame's ``t_s``), s."""
        return self.alarms.raise_alarm(self.t_run if t_s is None else t_s, kind, message)

    def _next_window(self, tracking: bool, frame: Frame, tilt: np.ndarray) -> None:
        """Where to look next: a window around the prediction while tracking, else everywhere."""
        if tracking:
            est = self.estimator
            pos_next = est.predict(est.capture_time(frame.t_capture + self.params.camera.period))[0]
            self._roi = self.locator.roi(pos_next, tilt)
            self._predicted_uv = None if self._roi is None else (
                self._roi[0] + self._roi[2] / 2, self._roi[1] + self._roi[3] / 2)
        else:
            self._roi = None
            self._predicted_uv = None

    def _row(self, frame: Frame, seen: Sighting, e, ref, t_now: float, t0: float) -> dict:
        t_cap, truth = frame.t_capture, frame.truth
        if truth is None:
            bx = by = ta = tb = t_true = math.nan
        else:
            bx, by = _pair(truth.get("ball_pos", _NAN2))
            ta, tb = _pair(truth.get("tilt", _NAN2))
            t_true = float(truth.get("t_capture", t_cap)) - t0
        found = seen.found
        mx, my = _pair(seen.position) if found else _NAN2
        ex, ey = _pair(e.position)
        ea, eb = _pair(e.tilt)
        rx, ry = _pair(ref.position)
        ca, cb = _pair(self.tilt_cmd)
        u, v = seen.uv
        return {
            "t_s": t_now - t0, "t_capture_s": t_cap - t0,
            "latency_s": t_now - t_cap, "found": int(found),
            "status": STATUS_CODES[e.status],
            "x_m": bx, "y_m": by,
            "x_meas_m": mx, "y_meas_m": my,
            "x_est_m": ex, "y_est_m": ey,
            "x_ref_m": rx, "y_ref_m": ry,
            "alpha_rad": ea, "beta_rad": eb,
            "alpha_true_rad": ta, "beta_true_rad": tb,
            "alpha_cmd_rad": ca, "beta_cmd_rad": cb,
            "u_px": u, "v_px": v,
            "t_capture_true_s": t_true,
        }

    def run(self, reference, duration: float, t0: float = 0.0, progress=None,
            log: str | Path | None = None) -> RunResult:
        """Run frames until ``duration`` (s of rig time after ``t0``) or the source ends.

        Parameters
        ----------
        reference : callable
            ``reference(t) -> RefPoint``, t in s from ``t0``.
        duration : float
            Run length, s.
        t0 : float
            Rig time the run starts from, s.
        progress : callable, optional
            ``progress(t)`` after every frame with its time ``t_s`` (s); for frames run
            in a compiled chunk (:attr:`chunked`) after the chunk, in order (a
            :meth:`stop` asked there ends the run at the chunk's end).
        log : str or Path, optional
            The run folder (or ``log.csv``) where this loop's recorder writes
            and flushes every row.  Given, the loop keeps no rows in memory (its
            memory stays bounded however long it runs) and the result reads its
            signals from that log.  Without it the rows are kept in memory, in
            numpy chunks (8 bytes a value).

        Returns
        -------
        RunResult
            Kind ``"loop"`` (``"session"`` when the log also has a rig session's
            timing columns); ``status`` ``"ok"`` (ran its duration),
            ``"source_ended"`` (no more frames; for the simulator the ball left
            the plate), ``"lost"`` (ball lost at the end of the run) or
            ``"safe_stop"`` (:meth:`stop`: ``meta["stop_reason"]``);
            ``"ball_not_found"`` (never found within ``not_found_timeout``);
            ``meta["lost_events"]``, how many times the ball was declared lost.

        Raises
        ------
        KeyboardInterrupt
            Ctrl-C, at the frame boundary after it (the frame under way is
            finished and logged first, or the compiled chunk under way, at most
            ``ChunkRun.MAX_FRAMES`` frames; a second Ctrl-C raises at once).
        """
        with _DeferredInterrupt().installed() as interrupt:
            return self._run(reference, duration, t0, progress, log, interrupt)

    def _run(self, reference, duration, t0, progress, log, interrupt) -> RunResult:
        self._buffer = None if log is not None else SignalBuffer(LOOP_COLUMNS)
        self._last_row = None
        self.rows = 0
        self.chunk_frames = 0
        status = "ok"
        from ballplate.chunked import END_DURATION, END_FRAMES, ChunkRun

        chunk = ChunkRun.offer(self) if self.chunked else None
        wait = misses = 0  # frames to run one by one before the next chunk is tried
        while True:
            interrupt.checkpoint()  # a Ctrl-C of the last frame, now that it is logged
            if chunk is not None and wait <= 0:
                block, end = chunk.run(reference, t0, duration)
                if block is not None and len(block):
                    misses = 0
                    self._take_rows(block, progress)
                    if self.stop_reason is not None:  # asked from progress: now
                        status = "safe_stop"
                        break
                    if end == END_DURATION:
                        break
                    if end == END_FRAMES:
                        continue
                    wait = 1  # the frame that ended the chunk, one by one
                else:  # none could run: back off (a lost ball, a gap...)
                    misses = min(2 * misses + 1, 31)
                    wait = misses
            wait -= 1
            row = self.step(reference, t0)
            if row is None:
                status = "source_ended"
                break
            if self._buffer is not None:
                self._buffer.append(row)
            self._last_row = row
            self.rows += 1
            if progress is not None:
                progress(row["t_s"])
            if self.stop_reason is not None:
                status = "safe_stop"
                break
            if row["t_s"] >= duration:
                break
            if (self.not_found_timeout is not None and not self._ever_found
                    and row["t_s"] >= self.not_found_timeout):
                why = f": {self._last_reason}" if self._last_reason else ""
                self.alarm("ball_not_found", f"the ball was not found in the first "
                           f"{row['t_s']:.2f} s ({self.rows} frames; check that it is on the "
                           f"plate and in the camera's view){why}")
                status = "ball_not_found"
                break
        last = self._last_row
        if status == "ok" and last is not None and last["status"] == STATUS_CODES["lost"]:
            status = "lost"
        facts = getattr(self.recorder, "facts", None)
        if facts is not None and hasattr(self.estimator, "latency"):
            # the camera latency the estimator ended with, ms (summary.json)
            facts["camera_latency_ms"] = round(units.s_to_ms(self.estimator.latency), 1)
        return self.result(status, log)

    def _take_rows(self, block: np.ndarray, progress) -> None:
        """The rows of a compiled chunk (:mod:`ballplate.chunked`), as :meth:`_run` takes
        :meth:`step`'s: buffered or written, counted, shown to ``progress``."""
        keys = LOOP_COLUMNS
        rec = self.recorder
        n = 0
        try:
            if rec is None:
                n = len(block)
            else:  # row by row: a write that fails (disk full) leaves the rows before it
                for values in block.tolist():
                    row = dict(zip(keys, values, strict=True))
                    row["found"], row["status"] = int(values[3]), int(values[4])
                    rec.write(row)
                    n += 1
        finally:
            if n:
                if self._buffer is not None:
                    self._buffer.extend(block[:n])
                last = block[n - 1].tolist()
                self._last_row = row = dict(zip(keys, last, strict=True))
                row["found"], row["status"] = int(last[3]), int(last[4])
                self.rows += n
                self.chunk_frames += n
        if progress is not None:
            for t in block[:, 0].tolist():
                progress(t)

    def result(self, status: str, log: str | Path | None = None) -> RunResult:
        """The rows of the current (or last) :meth:`run` so far as a result.

        ``log``: as in :meth:`run` (the result is read from it); without it, the
        rows this loop kept in memory.
        """
        meta = {"lost_events": self.lost_events, "alarms": self.alarms.to_json(),
                "alarm_count": len(self.alarms)}
        if hasattr(self.estimator, "latency"):  # the latency in use at the end, s
            meta["camera_latency_s"] = float(self.estimator.latency)
        if self.stop_reason is not None:
            meta["stop_reason"] = self.stop_reason
        if log is not None:
            return RunResult.from_run_dir(log, status=status, meta=meta)
        signals = self._buffer.arrays() if self._buffer is not None else {}
        return RunResult("loop", signals, status=status, meta=meta)
