"""A whole run on a rig: open it, run the loop under the guards, close everything.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ballplate import units
from ballplate.errors import HardwareError
from ballplate.model.params import RigParams
from ballplate.results import RunResult
from ballplate.rig.cameras import OpenCVCamera
from ballplate.rig.pacing import Pacer, StopRun
from ballplate.rig.rigfile import RigConfig
from ballplate.rig.serial_board import SerialBoard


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
        ``"simulator"``, ``"emulator"`` or ``"serial"``.
    """

    source: Any
    actuator: Any
    params: RigParams
    clock: Any
    wait: Any
    emulator: Any = None
    kind: str = "serial"

    def close(self) -> None:
        """Close the devices, once (errors while closing are ignored: we are leaving)."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        for dev in (self.source, self.actuator):
            try:
                dev.close()
            except Exception:  # noqa: BLE001, S110 - closing must not hide the real outcome
                pass
        if self.emulator is not None:
            self.emulator.close()


def open_simulator(params: RigParams, seed: int = 0,
                   ball_pos: tuple[float, float] = (0.0, 0.0),
                   inner_design: Any = None) -> OpenRig:
    """The simulator (``ballplate.loop.SimulatedRig``) as an :class:`OpenRig`.

    ``inner_design``: gains of its inner loop (``ballplate.control.InnerDesign``;
    default designed from ``params``).
    """
    from ballplate.control.design import make_crank_pids
    from ballplate.rig.simulated import SimulatedRig

    inner = make_crank_pids(params, inner_design) if inner_design is not None else None
    rig = SimulatedRig(params, seed=seed, ball_pos=ball_pos, inner=inner)
    return OpenRig(rig, rig, params, clock=lambda: rig.plant.t, wait=None, kind="simulator")


def open_rig(rig: RigConfig, seed: int = 0, params: RigParams | None = None) -> OpenRig:
    """Open the camera and the board a rig file describes.

    Raises
    ------
    RigFileError
        Bad parameter or calibration files named by the rig file.
    BoardError, CameraError
        A device cannot be opened.
    """
    params = params or rig.params()
    emulator = None
    if rig.board.port == "emulator":
        from ballplate.rig.emulator import BoardEmulator

        # the emulated board starts with its designed gains; [controller.inner] reaches
        # it over the wire (GAINS), as it reaches a real board
        emulator = BoardEmulator(params, clock="lockstep", seed=seed,
                                 ball_pos=rig.controller.start).start()
        port, clock, wait = emulator.port, (lambda: emulator.t), emulator.advance
    else:
        port, clock, wait = rig.board.port, time.monotonic, time.sleep
    source: Any = None
    board: SerialBoard | None = None
    try:
        # the camera first: opening a device can take longer than the board's watchdog
        src = rig.camera.source
        if src == "sim":
            from ballplate.rig.emulator import EmulatedCamera

            source = EmulatedCamera(emulator, seed=seed)
        else:
            dev: int | str = int(src) if src.isdigit() else str(rig.base_dir() / src)
            source = OpenCVCamera(dev, fps=rig.camera.fps, latency=rig.camera.latency,
                                  width=rig.camera.width, height=rig.camera.height,
                                  clock=clock, paced=True)
        board = SerialBoard(
            port, baud=rig.board.baud, timeout=rig.board.timeout,
            tilt_max=min(rig.limits.tilt_max, params.limits.tilt_command_max),
            tilt_rate_max=rig.limits.tilt_rate_max, watchdog=rig.board.watchdog,
            sign=rig.axes.sign, offset=rig.axes.offset, clock=clock,
        )
        design = rig.controller.inner_design(params)
        if design is not None:  # only when the rig file gives [controller.inner]
            board.set_inner_gains(design.gains)
    except BaseException:
        if board is not None:
            board.close()
        if source is not None:
            source.close()
        if emulator is not None:
            emulator.close()
        raise
    return OpenRig(source, board, params, clock, wait, emulator,
                   "emulator" if emulator is not None else "serial")


def settle_level(rig: OpenRig, timeout: float = 2.0, tol: float = 2e-3) -> bool | None:
    """Command the plate level and wait (rig clock) until the encoders read level.

    Returns True (level), False (not level in ``timeout``) or None (the
    actuator could not be reached).
    """
    act = rig.actuator
    try:
        if hasattr(act, "settle_level"):
            wait = rig.wait or time.sleep
            return bool(act.settle_level(timeout=timeout, tol=tol, wait=wait))
        act.level()
        # an actuator without settle_level (optional, docs/develop.md) may move only while
        # frames are read (a simulated rig): read them until level for 5 frames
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
        request, or 1, runtime failure; ``level_at_end``: whether the plate was
        seen level at the end, None if that could not be told; ``timing``...).
        With a ``RunRecorder`` the signals are read from its ``log.csv`` (the
        loop's and the timing columns; no rows are kept in memory during the
        run), else they are the loop's rows kept in memory.
        Never raises for device faults: they end the run with status "error".
    """
    import signal

    from ballplate.rig.record import RunRecorder

    budget = rig.params.camera.period * 0.5 if budget is None else budget
    if warn is not None:  # e.g. a board that cannot take [controller.inner]
        for line in getattr(rig.actuator, "warnings", ()):
            warn(line)
    # keep-alive during warm-up on real boards; the lock-step emulator's clock stands still
    pacer = Pacer(rig.source, rig.actuator, clock=rig.clock, timeout=timeout, budget=budget,
                  warn=warn, keepalive=rig.kind == "serial")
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
            loop_result = loop.run(reference, duration, t0, log=log)
            status = loop_result.status
            message = {
                "ok": "run completed",
                "source_ended": "the camera source ended",
                "lost": "run completed with the ball lost",
            }.get(status, status)
            if status == "source_ended" and getattr(rig.source, "status", "ok") != "ok":
                message = "the ball left the plate"
        except StopRun as exc:
            status, message = "stopped", f"stopped by {exc.reason}"
        except KeyboardInterrupt:
            status, message = "stopped", "stopped by SIGINT"
        except HardwareError as exc:
            status, message, code = "error", str(exc), 1
        except Exception as exc:  # noqa: BLE001 - no traceback for the user; the log is kept
            status, message, code = "error", f"internal error: {type(exc).__name__}: {exc}", 1
        pacer.end_warmup()
        run_time = float(rig.clock() - t0)
        level = settle_level(rig) if rig.kind != "replay" else True
        if level is None and getattr(rig.actuator, "level_sent", False):
            message += "; LEVEL sent, the board answered once: its watchdog levels the plate"
        elif level is None:
            message += "; the board is unreachable: its watchdog levels the plate"
        elif not level:
            message += "; the plate did not read level within 2 s"
        summary: dict[str, Any] = {
            "status": status,
            "message": message,
            "exit_code": code,
            "rig": rig.kind,
            "duration_s": run_time,
            "level_at_end": level,
            "timing": pacer.stats(),
            "lost_events": getattr(loop, "lost_events", None),
        }
        link = getattr(rig.actuator, "stats", None)
        if callable(link):
            summary["board"] = link()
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


