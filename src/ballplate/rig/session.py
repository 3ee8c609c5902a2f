"""A whole run on a rig: open it, run the loop under the guards, close everything.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ballplate import units
from ballplate.errors import HardwareError, RecordWriteError, UserError
from ballplate.interfaces import CAP_SETTLE_LEVEL, CAP_STATS, CAP_STATUS, CAP_WARNINGS, capabilities
from ballplate.model.params import RigParams
from ballplate.results import RunResult
from ballplate.rig.backends import BackendContext
from ballplate.rig.pacing import Pacer, StopRun
from ballplate.rig.replay import TiltLog
from ballplate.rig.rigfile import BoardConfig, CameraConfig, ControllerConfig, RigConfig


def _notes(summary: dict[str, Any]) -> str:
    """The recoverable faults a run met, for its one-line message."""
    t = summary.get("timing", {})
    notes = []
    n, d = t.get("frames", 0), t.get("dropped_frames", 0)
    if d:
        notes.append(f"{d} frames dropped, {100.0 * d / max(1, n + d):.0f} %")
    if t.get("over_budget_frames"):
        notes.append(f"{t['over_budget_frames']} frames over the processing budget")
    p99 = t.get("latency_p99_s")
    if p99 is not None and p99 > 0.1:
        notes.append(f"latency p99 {units.s_to_ms(p99):.0f} ms")
    if summary.get("lost_events"):
        notes.append(f"ball lost {summary['lost_events']} time(s)")
    b = summary.get("board", {})
    if b.get("garbage_bytes"):
        notes.append(f"{b['garbage_bytes']} garbage bytes skipped on the serial line")
    if b.get("retries"):
        notes.append(f"{b['retries']} board requests retried")
    return "; ".join(notes)


# ==== a whole run: open the rig, run the loop under the guards, close everything =============
@dataclass
class OpenRig:
    """The devices of an opened rig, ready for :func:`run_session`.

    Attributes
    ----------
    source : FrameSource
    actuator : Actuator
    params : RigParams
        The rig's parameters (camera matrix from the calibration file).
    clock : callable
        Rig clock, s.
    wait : callable
        ``wait(dt)``: let ``dt`` seconds of the rig clock pass.
    emulator : BoardEmulator or None
        The in-process board emulator, when ``board.port = "emulator"``.
    kind : str
        The board backend (``ballplate.registry.boards``): ``"serial"``,
        ``"emulator"``, ``"simulated"``, ``"replay"``, ...
    camera_backend : str
        The camera backend (``ballplate.registry.cameras``).
    realtime : bool
        The rig clock is the wall clock (the board backend's ``realtime``):
        the first frame's warm-up keeps the board's watchdog fed.
    cleanups : list of callable
        Called by :meth:`close` after the devices.
    """

    source: Any
    actuator: Any
    params: RigParams
    clock: Any
    wait: Any
    emulator: Any = None
    kind: str = "serial"
    camera_backend: str = ""
    realtime: bool = False
    cleanups: list[Callable[[], None]] = field(default_factory=list)
    _closed: bool = field(default=False, init=False, repr=False)

    def close(self) -> None:
        """Close the devices, once (errors while closing are ignored: we are leaving)."""
        if self._closed:
            return
        self._closed = True
        for dev in (self.source, self.actuator):
            try:
                dev.close()
            except Exception:  # noqa: BLE001, S110 - closing must not hide the real outcome
                pass
        if self.emulator is not None:
            self.emulator.close()
        for fn in self.cleanups:
            fn()


def open_simulator(params: RigParams, seed: int = 0,
                   ball_pos: tuple[float, float] = (0.0, 0.0),
                   inner_design: Any = None) -> OpenRig:
    """The simulator (camera and board backends ``"simulated"``) as an :class:`OpenRig`.

    ``inner_design``: gains of its inner loop (``ballplate.control.InnerDesign``;
    default designed from ``params``).
    """
    rig = RigConfig(camera=CameraConfig(backend="simulated"),
                    board=BoardConfig(backend="simulated"),
                    controller=ControllerConfig(start=(float(ball_pos[0]), float(ball_pos[1]))))
    return open_rig(rig, seed=seed, params=params, inner_design=inner_design)


def open_rig(rig: RigConfig, seed: int = 0, params: RigParams | None = None, *,
             paced: bool = True, tilts: TiltLog | None = None,
             inner_design: Any = None) -> OpenRig:
    """Open the camera and the board backends a rig file names (``ballplate.registry``).

    The board backend starts first (the emulator, the simulated plant: what the
    camera may need, and the rig clock), then the camera opens (before the
    board's link: opening a device can take longer than the board's watchdog),
    then the board backend connects (``ballplate.rig.backends``).

    Parameters
    ----------
    rig : RigConfig
    seed : int
        Seed of simulated plants and renderers.
    params : RigParams, optional
        What the loop believes; default ``rig.params()``.  A simulated board's plant is
        ``rig.true_params(params)`` when the rig file gives ``[sim.truth]``.
    paced : bool
        A video-file camera delivers at its frame times (False for replay).
    tilts : TiltLog, optional
        Replay: the recorded run's tilt history (:class:`ballplate.rig.replay.TiltLog`).
    inner_design : ballplate.control.InnerDesign, optional
        Inner-loop gains; default the rig file's ``[controller.inner]``, if any.

    Raises
    ------
    RigFileError
        Unknown or incompatible backends; bad parameter or calibration files
        named by the rig file.
    BoardError, CameraError
        A device cannot be opened.

    Examples
    --------
    >>> from ballplate.rig.rigfile import BoardConfig, CameraConfig, RigConfig
    >>> rig = RigConfig(camera=CameraConfig(backend="simulated"),
    ...                 board=BoardConfig(backend="simulated"))
    >>> opened = open_rig(rig, seed=0)
    >>> opened.kind, opened.camera_backend, opened.realtime
    ('simulated', 'simulated', False)
    >>> frame = opened.source.read()
    >>> frame.image.shape, frame.t_delivery - frame.t_capture   # px; latency, s
    ((480, 640), 0.03)
    >>> opened.close()
    >>> open_rig(RigConfig(board=BoardConfig(backend="nope")))
    Traceback (most recent call last):
    ...
    ballplate.errors.RigFileError: <defaults>: 'board.backend': unknown board backend 'nope' ...
    """
    from ballplate.registry import boards, cameras

    camera_name, board_name = rig.backends()
    params = params or rig.params()
    if inner_design is None:
        inner_design = rig.controller.inner_design(params)
    ctx = BackendContext(rig, params, seed=seed, paced=paced, tilts=tilts,
                         inner_design=inner_design,
                         truth=rig.true_params(params) if rig.has_truth else None)
    board = boards.make(board_name)
    source: Any = None
    actuator: Any = None
    try:
        board.start(ctx)
        source = cameras.make(camera_name, ctx)
        actuator = board.connect(ctx, source)
    except BaseException:
        for dev in (actuator, source):
            if dev is not None:
                dev.close()
        if ctx.emulator is not None:
            ctx.emulator.close()
        for fn in ctx.cleanups:
            fn()
        raise
    return OpenRig(source, actuator, params, ctx.clock, ctx.wait, ctx.emulator, board_name,
                   camera_backend=camera_name,
                   realtime=bool(boards.metadata(board_name).get("realtime", False)),
                   cleanups=ctx.cleanups)


def open_replay(rig: RigConfig, video: str, params: RigParams | None = None,
                tilts: TiltLog | None = None) -> OpenRig:
    """A recorded video (camera backend ``video``, unpaced) with the ``replay`` board.

    ``params`` get the video's own frame rate.  Raises CameraError if OpenCV
    cannot decode the file.
    """
    from pathlib import Path

    rig = replace(rig, camera=replace(rig.camera, backend="video",
                                      source=str(Path(video).resolve())),
                  board=replace(rig.board, backend="replay"))
    params = params or rig.params()
    opened = open_rig(rig, params=params, paced=False, tilts=tilts)
    fps = opened.source.fps
    try:  # the video's own rate: any rate the loop can follow
        opened.params = params.replace(camera=replace(params.camera, fps=fps))
    except UserError as exc:
        opened.close()
        raise UserError(f"{video}: a {fps:g} fps video: {exc}") from None
    return opened


def settle_level(rig: OpenRig, timeout: float = 2.0, tol: float = 2e-3) -> bool | None:
    """Command the plate level and wait (rig clock) until the encoders read level.

    Returns True (level), False (not level in ``timeout``) or None (the
    actuator could not be reached).
    """
    act = rig.actuator
    try:
        if CAP_SETTLE_LEVEL in capabilities(act):
            wait = rig.wait or time.sleep
            return bool(act.settle_level(timeout=timeout, tol=tol, wait=wait))
        act.level()
        # an actuator without settle_level (optional, docs/develop.md) may move only while
        # frames are read: read them until level for 5 frames
        t_end = rig.clock() + timeout
        good = 0
        while rig.clock() < t_end and good < 5:
            if rig.source.read() is None:
                break
            good = good + 1 if np.max(np.abs(act.measured_tilt())) < tol else 0
        return good >= 5 or bool(np.max(np.abs(act.measured_tilt())) < tol)
    except HardwareError:
        return None


def run_session(
    rig: OpenRig,
    loop_factory: Any,
    reference: Any,
    duration: float,
    recorder: Any = None,
    *,
    timeout: float = 1.0,
    budget: float | None = None,
    warn: Any = None,
    stop_signals: bool = False,
    progress: Any = None,
    frame_hook: Any = None,
    extra_summary: dict[str, Any] | None = None,
) -> RunResult:
    """Run the loop on an opened rig with pacing, safety and a complete record.

    Parameters
    ----------
    rig : OpenRig
    loop_factory : callable
        ``loop_factory(source, actuator, recorder) -> ballplate.loop.Loop``.
    reference : callable
        ``reference(t) -> RefPoint``, t from the first frame.
    duration : float
        Run length, s of the rig clock (inf: until stopped).
    recorder : RunRecorder, optional
    timeout : float
        Longest wait for camera frames, s.
    budget : float, optional
        Processing budget per frame, s; default half the frame period.
    warn : callable, optional
        ``warn(line)`` for warnings during the run.
    stop_signals : bool
        Install SIGINT and SIGTERM handlers that end the run cleanly
        (level, flush, close, exit 0); restored afterwards.
    progress : callable, optional
        ``progress(t)`` after every frame with the run time, s.
    frame_hook : callable, optional
        ``frame_hook(frame, row)`` after every frame (e.g. the annotated
        video); with a hook the camera delivers full frames (no ROI).
    extra_summary : dict, optional
        More entries for ``summary.json``.

    Returns
    -------
    RunResult
        Kind ``"session"``.  ``status``: ``"ok"`` (ran its duration),
        ``"source_ended"``, ``"lost"`` (ball lost at the end), ``"stopped"``
        (signal) or ``"error"``; ``message``: one line for the user; ``meta``:
        what went into ``summary.json`` (``exit_code`` 0, ok or stopped on
        request, 1, runtime failure, or 2, input found wrong while running, such as
        frames of another size than the rig file's camera; ``level_at_end``: whether the plate was
        seen level at the end, None if that could not be told; ``timing``...).
        With a ``RunRecorder`` the signals are read from its ``log.csv`` (the
        loop's and the timing columns; no rows are kept in memory during the
        run), else they are the loop's rows kept in memory.
        Never raises for device faults: they end the run with status "error".

    Examples
    --------
    A 0.2 s run on the simulated rig, recorded in a temporary folder:

    >>> import tempfile
    >>> from pathlib import Path
    >>> from ballplate import Loop, RunRecorder, Step, VisionLocator, make_controller
    >>> from ballplate.rig.rigfile import BoardConfig, CameraConfig, RigConfig
    >>> from ballplate.vision.camera import Camera
    >>> opened = open_rig(RigConfig(camera=CameraConfig(backend="simulated"),
    ...                             board=BoardConfig(backend="simulated")), seed=0)
    >>> p = opened.params
    >>> ctl = make_controller("default", p)
    >>> def loop(source, actuator, recorder):
    ...     locator = VisionLocator(Camera.from_params(p), p)
    ...     return Loop(source, actuator, ctl, locator, p, recorder=recorder)
    >>> tmp = tempfile.TemporaryDirectory()
    >>> rec = RunRecorder(Path(tmp.name) / "run1", plots=False)
    >>> # a generous processing budget (s per frame): the example may share a busy machine
    >>> r = run_session(opened, loop, Step((0.0, 0.0), (0.0, 0.0)), 0.2, rec, budget=1.0)
    >>> r.kind, r.status, r.message, r.meta["exit_code"], r.meta["level_at_end"]
    ('session', 'ok', 'run completed', 0, True)
    >>> r.meta["timing"]["frames"], r.meta["timing"]["latency_median_s"]   # 50 frames/s; s
    (10, 0.03)
    >>> len(r), sorted(f.name for f in rec.path.iterdir())   # read back from log.csv
    (10, ['log.csv', 'summary.json'])
    >>> tmp.cleanup()
    """
    import signal

    from ballplate.rig.record import RunRecorder

    budget = rig.params.camera.period * 0.5 if budget is None else budget
    act_caps = capabilities(rig.actuator)
    if warn is not None and CAP_WARNINGS in act_caps:  # a board that cannot take the gains
        for line in rig.actuator.warnings:
            warn(line)
    # keep-alive during warm-up on real boards; the lock-step emulator's clock stands still
    pacer = Pacer(rig.source, rig.actuator, clock=rig.clock, timeout=timeout, budget=budget,
                  warn=warn, keepalive=rig.realtime)
    pacer.progress = progress
    if frame_hook is not None:
        pacer.full_frames = True
        pacer.frame_hook = frame_hook
    prec = pacer.recorder(recorder)
    old: dict[int, Any] = {}
    if stop_signals:
        def _on_signal(signum: int, _frame: Any) -> None:
            pacer.stop = signal.Signals(signum).name

        # installed until the end: a second Ctrl-C does not cut the levelling short
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    status, message, code = "ok", "run completed", 0
    loop_result = None
    loop = None
    log = recorder.path if isinstance(recorder, RunRecorder) else None
    t0 = rig.clock()
    try:
        try:
            loop = loop_factory(pacer.source, pacer.actuator, prec)
            # the first detection loads compiled code (~0.25 s): done before the first
            # frame is asked for, so a live camera's frames do not queue up behind it
            warm = getattr(getattr(loop, "locator", None), "warm_up", None)
            if warm is not None:
                warm()
            loop_result = loop.run(reference, duration, t0, log=log)
            status = loop_result.status
            message = {
                "ok": "run completed",
                "source_ended": "the camera source ended",
                "lost": "run completed with the ball lost",
                "ball_not_found": "the ball was not found",
            }.get(status, loop_result.meta.get("stop_reason") or status)
            if (status == "source_ended" and CAP_STATUS in capabilities(rig.source)
                    and rig.source.status != "ok"):
                message = "the ball left the plate"
        except StopRun as exc:
            status, message = "stopped", f"stopped by {exc.reason}"
        except KeyboardInterrupt:
            status, message = "stopped", "stopped by SIGINT"
        except HardwareError as exc:
            status, message, code = "error", str(exc), 1
        except RecordWriteError as exc:  # a log file could not be written: named, exit 1
            status, message, code = "error", str(exc), 1
        except UserError as exc:  # input found wrong once running (a frame size): exit 2
            status, message, code = "error", str(exc), 2
        except Exception as exc:  # noqa: BLE001 - no traceback for the user; the log is kept
            status, message, code = "error", f"internal error: {type(exc).__name__}: {exc}", 1
        pacer.end_warmup()
        run_time = float(rig.clock() - t0)
        level = settle_level(rig)
        link = rig.actuator.stats() if CAP_STATS in act_caps else None
        if level is None and link is not None and link.get("level_sent"):
            message += "; LEVEL sent, the board answered once: its watchdog levels the plate"
        elif level is None:
            message += "; the board is unreachable: its watchdog levels the plate"
        elif not level:
            message += "; the plate did not read level within 2 s"
        elif status == "error":
            message += "; plate levelled"
        summary: dict[str, Any] = {
            "status": status,
            "message": message,
            "exit_code": code,
            "rig": rig.kind,
            "duration_s": run_time,
            "level_at_end": level,
            "timing": pacer.stats(),
            "lost_events": loop.lost_events if loop is not None else None,
            "alarms": loop.alarms.to_json() if loop is not None else [],
            "alarm_count": len(loop.alarms) if loop is not None else 0,
            "backends": {"camera": rig.camera_backend, "board": rig.kind},
        }
        if link is not None:
            summary["board"] = link
        if rig.emulator is not None:
            core = rig.emulator.core
            summary["emulator"] = {
                "watchdog_trips": core.watchdog_trips,
                "final_tilt_rad": core.plant.tilt().tolist(),
                "final_measured_tilt_rad": core.plant.measured_tilt().tolist(),
                "final_reference_rad": core.ref.tolist(),
            }
        if extra_summary:
            summary.update(extra_summary)
        if loop_result is not None:
            summary["loop_status"] = loop_result.status
        notes = _notes(summary)
        if notes:
            message = summary["message"] = f"{message} ({notes})"
        rig.close()  # BYE first: the board need not wait through the plots
        prec.finish(summary)
    finally:
        rig.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if log is not None:
        return RunResult.from_run_dir(log, "session", status=status, message=message,
                                      meta=summary)
    signals = loop.result(status).signals if loop is not None else {}
    return RunResult("session", signals, status=status, message=message, meta=summary)


