"""Real-time pacing and safety around the loop: frame timing, deadlines, heartbeats.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ballplate import units
from ballplate.errors import CameraError
from ballplate.interfaces import (
    CAP_ALARMS,
    CAP_EOF,
    CAP_HEARTBEAT,
    CAP_KEEPALIVE,
    CAP_ROI,
    CAP_STATUS,
    CAP_TRUTH,
    Frame,
    capabilities,
)
from ballplate.results import RunningStats


# ==== real-time pacing and safety around the loop =========================================
class StopRun(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised inside the loop to end a run: a signal, the end of a video, the duration."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class FrameTiming:
    """Timing of one frame (wall clock from ``time.perf_counter``, rig clock for t_*).

    Attributes
    ----------
    index : int
        Frame index from the source.
    t_capture, t_delivery : float
        Rig-clock capture and delivery times, s.
    read_end : float
        Wall time when the frame reached the loop, s.
    cmd_start, cmd_end : float
        Wall time of the command to the actuator, s (NaN when none was sent).
    dropped : int
        Frames lost between this one and the previous one (index gap).
    """

    index: int
    t_capture: float
    t_delivery: float
    read_end: float
    cmd_start: float = math.nan
    cmd_end: float = math.nan
    dropped: int = 0


class Pacer:
    """Wraps a frame source and an actuator for the loop; measures and guards every frame.

    The loop is paced by the camera: :meth:`read` blocks until a frame comes.
    Per frame it records the capture and delivery times, the processing time
    (frame in -> command out) and the command time (round trip to the board),
    the latency (capture -> command acting) and dropped frames (index gaps).
    A frame whose processing exceeds ``budget`` seconds is counted and reported
    through ``warn`` (except the first frame of a run, which pays for
    first-call set-up in OpenCV and numba).  When no frame comes, it keeps the board's watchdog fed
    (heartbeats) and gives up after ``timeout`` s of the rig clock
    (:class:`CameraError`).  Setting :attr:`stop` (a signal handler does)
    ends the run at the next frame (:class:`StopRun`).

    The wrapped objects keep the loop's interfaces: :attr:`source` is a
    FrameSource, :attr:`actuator` an Actuator, :meth:`recorder` wraps a
    Recorder so each row gets the timing columns.  The wrappers offer only
    what they declare (no attribute is forwarded silently); the wrapped
    object is their ``unwrapped``, and ``get_wrapper_attr(name)`` reads one
    of its attributes explicitly.

    Optional features are read from the declared capabilities
    (``ballplate.interfaces``), never probed: a source's ``eof`` and
    ``status`` end the run, an actuator's ``heartbeat`` is called while
    waiting for frames and its ``keepalive`` during the first frame.

    Parameters
    ----------
    source : FrameSource
    actuator : Actuator
    clock : callable
        Rig clock, s.
    timeout : float
        Longest wait for frames, s (rig clock).
    budget : float
        Processing budget per frame, s.
    warn : callable, optional
        ``warn(message)`` for budget overruns and recoverable faults (rate limited).
    duration : float
        Stop after this much rig time from the first frame, s (inf: never).
    keepalive : bool
        Keep the board's watchdog fed from a thread until the first command
        (``actuator.keepalive()``, when it declares ``keepalive``): the first
        frame's warm-up may outlast the watchdog.  Only meaningful on a wall clock.

    Raises
    ------
    ballplate.errors.ConformanceError
        The source or the actuator declares no ``capabilities``.
    """

    def __init__(
        self,
        source: Any,
        actuator: Any,
        *,
        clock: Any = time.monotonic,
        timeout: float = 1.0,
        budget: float = 0.01,
        warn: Any = None,
        duration: float = math.inf,
        keepalive: bool = True,
    ) -> None:
        self._source = source
        self._actuator = actuator
        self._source_caps = capabilities(source)
        self._actuator_caps = capabilities(actuator)
        self.clock = clock
        self.timeout = float(timeout)
        self.budget = float(budget)
        self.warn = warn or (lambda msg: None)
        self.duration = float(duration)
        self.stop: str | None = None
        self.current: FrameTiming | None = None
        self.frames = 0
        self.dropped = 0
        self.over_budget = 0
        self.camera_waits = 0
        self.t_first: float | None = None
        self._last_index: int | None = None
        self._last_warn = -math.inf
        self._last_wait_clock = math.nan
        self._keepalive: Any = None
        self._use_keepalive = bool(keepalive) and CAP_KEEPALIVE in self._actuator_caps
        # per-frame figures as bounded running statistics: a run of any length keeps
        # the same memory (exact figures for the first 65536 frames, 0.1 % after)
        self.proc = RunningStats()
        self.cmd = RunningStats()
        self.latency = RunningStats()
        self.intervals = RunningStats()
        self._last_delivery: float | None = None
        self.full_frames = False
        self.progress: Any = None
        self.frame_hook: Any = None
        self.last_frame: Frame | None = None
        self.source = _PacedSource(self)
        self.actuator = _PacedActuator(self)

    def _warn(self, msg: str) -> None:
        now = time.monotonic()
        if now - self._last_warn > 1.0:  # at most one warning a second
            self._last_warn = now
            self.warn(msg)

    def read(self, roi: Any = None) -> Frame | None:
        """The next frame (see the class docstring); None when the source has ended."""
        if self.stop:
            raise StopRun(self.stop)
        if self.frames == 0 and self._keepalive is None and self._use_keepalive:
            # the camera's first frame and its processing (loading compiled code, first
            # OpenCV calls) may outlast the board's watchdog: keep it fed until the
            # first command goes out
            self._keepalive = self._actuator.keepalive()
            self._keepalive.__enter__()
        waited_from = wall_from = None
        while True:
            frame = self._source.read(roi)
            if frame is not None:
                break
            if self._source_ended():
                return None  # the source has ended (end of the video; ball off the plate)
            if self.stop:
                raise StopRun(self.stop)
            now, wall = self.clock(), time.monotonic()
            if waited_from is None:
                waited_from, wall_from = now, wall
            elif now == self._last_wait_clock:
                time.sleep(0.001)  # a source that fails at once: do not spin
            self._last_wait_clock = now
            self.camera_waits += 1
            if CAP_HEARTBEAT in self._actuator_caps:
                self._actuator.heartbeat()  # keep the board's watchdog fed while we wait
            # rig clock, or the wall clock for a source that fails without time passing
            if max(now - waited_from, wall - wall_from) >= self.timeout:
                raise CameraError(f"camera delivers no frames (none for {self.timeout:g} s)")
        read_end = time.perf_counter()
        dropped = 0
        if self._last_index is not None and frame.index > self._last_index + 1:
            dropped = frame.index - self._last_index - 1
        self._last_index = frame.index
        self.dropped += dropped
        if dropped:
            self._warn(f"frame {frame.index}: {dropped} frame(s) dropped before it")
        if self._last_delivery is not None:
            self.intervals.add(frame.t_delivery - self._last_delivery)
        self._last_delivery = frame.t_delivery
        if self.t_first is None:
            self.t_first = frame.t_capture
        elif frame.t_capture - self.t_first > self.duration + 1e-9:
            raise StopRun("duration reached")
        self.current = FrameTiming(frame.index, frame.t_capture, frame.t_delivery, read_end,
                                   dropped=dropped)
        self.frames += 1
        self.last_frame = frame
        return frame

    def _source_ended(self) -> bool:
        caps, src = self._source_caps, self._source
        return bool((CAP_EOF in caps and src.eof) or (CAP_STATUS in caps and src.status != "ok"))

    def end_warmup(self) -> None:
        """Stop the first frame's keep-alive heartbeats (after its command, or at the end)."""
        if self._keepalive is not None:
            ka, self._keepalive = self._keepalive, None
            ka.__exit__(None, None, None)

    def timing_columns(self) -> dict[str, float]:
        """Timing columns for the current frame's row (and the running statistics)."""
        c = self.current
        if c is None:
            return {}
        now = time.perf_counter()
        sent = math.isfinite(c.cmd_start)
        proc = (c.cmd_start if sent else now) - c.read_end
        cmd = (c.cmd_end - c.cmd_start) if sent else 0.0
        cam = c.t_delivery - c.t_capture if math.isfinite(c.t_delivery) else math.nan
        latency = cam + proc + cmd
        over = proc > self.budget and self.frames > 1  # frame 1 warms up caches and JITs
        self.proc.add(proc)
        self.cmd.add(cmd)
        self.latency.add(latency)
        if over:
            self.over_budget += 1
            self._warn(f"frame {c.index}: processing {units.s_to_ms(proc):.1f} ms "
                       "exceeds the budget "
                       f"of {units.s_to_ms(self.budget):.1f} ms")
        return {
            "frame": float(c.index),
            "proc_s": proc,
            "cmd_s": cmd,
            "latency_total_s": latency,
            "dropped": float(c.dropped),
            "over_budget": float(over),
        }

    def recorder(self, inner: Any) -> _PacedRecorder:
        """Wrap a Recorder (or None) so each row gets the timing columns."""
        return _PacedRecorder(self, inner)

    def stats(self) -> dict[str, Any]:
        """Latency, jitter and dropped-frame statistics of the run so far (SI).

        Percentiles of the finite values (``ballplate.results.RunningStats``: exact
        for the first 65536 frames, within 0.1 % after), None when there are none.
        """

        def q(values: RunningStats, p: float) -> float | None:
            return values.quantile(p)

        jitter = self.intervals.std()
        return {
            "frames": self.frames,
            "dropped_frames": self.dropped,
            "over_budget_frames": self.over_budget,
            "budget_s": self.budget,
            "camera_waits": self.camera_waits,
            "proc_median_s": q(self.proc, 50),
            "proc_p99_s": q(self.proc, 99),
            "cmd_median_s": q(self.cmd, 50),
            "latency_median_s": q(self.latency, 50),
            "latency_p99_s": q(self.latency, 99),
            "frame_interval_median_s": q(self.intervals, 50),
            "frame_jitter_s": jitter,
        }


class _PacedSource:
    """The loop's frame source: the pacer's :meth:`Pacer.read`.

    Declares the wrapped source's ``truth`` and ``alarms`` (passed through), and its
    ``roi`` unless the pacer asks for full frames; the end of the source (``eof``,
    ``status``) is the pacer's business and shows as ``read() -> None``.
    """

    def __init__(self, pacer: Pacer) -> None:
        self._p = pacer

    @property
    def capabilities(self) -> frozenset[str]:
        keep = {CAP_TRUTH, CAP_ALARMS} if self._p.full_frames else {CAP_TRUTH, CAP_ROI,
                                                                    CAP_ALARMS}
        return self._p._source_caps & keep

    def attach_alarms(self, alarms: Any) -> None:
        self._p._source.attach_alarms(alarms)

    def observe(self, row: dict[str, float]) -> None:
        self._p._source.observe(row)

    @property
    def unwrapped(self) -> Any:
        """The wrapped frame source."""
        return self._p._source

    def get_wrapper_attr(self, name: str) -> Any:
        """Attribute ``name`` of this wrapper, else of the wrapped source (asked explicitly)."""
        return _wrapper_attr(self, name)

    def read(self, roi: Any = None) -> Frame | None:
        if self._p.full_frames:
            roi = None
        return self._p.read(roi)

    def close(self) -> None:
        self._p._source.close()


def _wrapper_attr(wrapper: Any, name: str) -> Any:
    try:
        return object.__getattribute__(wrapper, name)
    except AttributeError:
        return getattr(wrapper.unwrapped, name)


class _PacedActuator:
    """The loop's actuator: times every command; declares no optional features."""

    capabilities: frozenset[str] = frozenset()

    def __init__(self, pacer: Pacer) -> None:
        self._p = pacer

    @property
    def unwrapped(self) -> Any:
        """The wrapped actuator."""
        return self._p._actuator

    def get_wrapper_attr(self, name: str) -> Any:
        """Attribute ``name`` of this wrapper, else of the wrapped actuator (asked explicitly)."""
        return _wrapper_attr(self, name)

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        c = self._p.current
        t0 = time.perf_counter()
        try:
            self._p._actuator.command_tilt(tilt_ref)
        finally:
            self._p.end_warmup()
        if c is not None:
            if not math.isfinite(c.cmd_start):
                c.cmd_start = t0
            c.cmd_end = time.perf_counter()

    def measured_tilt(self) -> np.ndarray:
        return self._p._actuator.measured_tilt()

    def level(self) -> None:
        self._p._actuator.level()

    def close(self) -> None:
        self._p._actuator.close()


class _PacedRecorder:
    def __init__(self, pacer: Pacer, inner: Any) -> None:
        self._p = pacer
        self.inner = inner
        self.rows = 0

    def write(self, row: dict[str, float]) -> None:
        row = dict(row)
        row.update(self._p.timing_columns())
        self.rows += 1
        if self._p.frame_hook is not None and self._p.last_frame is not None:
            self._p.frame_hook(self._p.last_frame, row)
        if self._p.progress is not None:
            self._p.progress(row.get("t_s", math.nan))
        if self.inner is not None:
            self.inner.write(row)

    def write_alarm(self, alarm: Any) -> None:
        """Pass an alarm to the wrapped recorder (its ``alarms.jsonl``), if it keeps them."""
        sink = getattr(self.inner, "write_alarm", None)
        if sink is not None:
            sink(alarm)

    def close(self, summary: dict[str, Any] | None = None) -> None:
        # The loop may close its recorder when it ends; the run's own summary
        # (status, timing, link statistics) is added by :meth:`finish`.
        self.loop_summary = dict(summary or {})

    loop_summary: dict[str, Any] = {}  # noqa: RUF012 - replaced per instance in close()

    def finish(self, summary: dict[str, Any]) -> None:
        """Really close the wrapped recorder, with the loop's and the run's summaries."""
        if self.inner is not None:
            self.inner.close({**self.loop_summary, **summary})


