"""The live loop behind the dashboard: the closed loop in its own thread, a snapshot for the web.

The loop thread owns the rig, the :class:`ballplate.loop.Loop` and everything
it touches.  Per frame it applies the commands queued since the last frame
(target, trajectory, gains, level / stop / start, record), runs
``Loop.step``, appends the row to a ring buffer and publishes the frame it
read as :attr:`LiveLoop.latest`, sets :attr:`LiveLoop.frame_ready`; the simulator
is then paced to real time (times ``speed``).  The web side waits on that event
and does its work (the view, the state messages) right after a frame, while the
loop thread waits for the next one, so the two seldom run at once (they share the
interpreter's lock).  The web side only reads (:meth:`LiveLoop.state`,
:meth:`LiveLoop.rows_since`, :attr:`LiveLoop.latest`) and posts commands
(:meth:`LiveLoop.post`): nothing it does can delay a frame, and nothing it sends
reaches the loop's objects except through the queue, between frames.

Gain and controller changes are bumpless (:class:`ControlSwitch`): a PID table
change on the running PID carries its state and calls
:meth:`ballplate.control.pid.PID.set_gains` (its integrator absorbs the change of
the P and D terms, Astrom & Hagglund sec. 3.5); any other change (another
controller, new LQR weights, a restart after levelling) makes the new
controller the active one with its state carried where it is of the same kind
(the LQR's integrators) or started from the current command (a PID's output,
an LQR's rate limit), and adds the difference between the last command and the
new controller's first output, decaying with :data:`BUMPLESS_TAU`.

Examples
--------
The simulator, unpaced, stepped by hand (no thread): set a target, run 3 s.

>>> from ballplate.model.params import RigParams
>>> from ballplate.rig.session import open_simulator
>>> live = LiveLoop(open_simulator(RigParams(), seed=0), paced=False)
>>> done = live.post("target", target_m=(0.03, -0.02))   # m; applied at the next frame
>>> for _ in range(150):   # 150 frames at 50 frames/s
...     _ = live.step_once()
>>> done.result(0)["target_mm"]
[30.0, -20.0]
>>> s = live.state()
>>> s["status"], [round(v) for v in s["target_mm"]], [round(v) for v in s["ball_mm"]]
('tracking', [30, -20], [30, -20])
>>> live.close()
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ballplate import units
from ballplate.errors import UserError

BUMPLESS_TAU = 0.5
"""Time constant of the decaying offset that makes a controller change bumpless, s
(assumption: about the closed loop's settling time constant, so the handover is
slower than a frame and faster than a step response)."""

LATENCY_BUDGET = 0.1
"""Capture-to-command latency above which the ``latency`` alarm is raised, s (the
issue's 100 ms budget for the live view; the default rig has 30 ms)."""

HISTORY_S = 30.0
"""How much of the past the ring buffer of rows keeps, s of run time."""

SWITCH_INTERVAL = 0.0005
"""The interpreter's thread switch interval while a live loop runs, s
(``sys.setswitchinterval``; Python's default is 0.005).  When the loop thread
releases the interpreter's lock inside a frame (OpenCV's detector calls, a
serial write) and a web thread takes it, the loop waits until that thread
blocks or has run this long: 5 ms by default, which made frames late by
several ms with viewers connected (bench/bench_dashboard.py)."""

LEVEL_TAU = 0.3
"""Time constant of the levelling in ``level`` and ``stop`` modes, s (as the loop's
levelling when the ball is lost, ``Loop.level_tau``)."""


class DashboardError(UserError):
    """A dashboard request that cannot be carried out: said in one line (HTTP 4xx)."""


# ==== the references the dashboard runs ========================================================
@dataclass(frozen=True)
class LeadIn:
    """A trajectory entered smoothly: minimum-jerk move to its start, then the trajectory.

    ``reference(t)`` for ``t < lead`` is a :class:`~ballplate.control.reference.Step`
    from ``start`` (m) to ``trajectory(0)``; after that ``trajectory(t - lead)``.
    """

    start: tuple[float, float]
    trajectory: Any
    lead: float = 1.0

    def __call__(self, t: float):
        from ballplate.control.reference import Step

        if t < self.lead:
            p0 = tuple(float(v) for v in self.trajectory(0.0).position)
            return Step(self.start, p0, smooth_time=self.lead)(t)
        return self.trajectory(t - self.lead)


def make_trajectory(kind: str, size_m: float, period_s: float,
                    center: tuple[float, float]) -> Any:
    """A closed trajectory that starts at rest at its start point (``circle``, ``figure8``,
    ``square``; ``size_m`` the radius or half-side, m; one lap per ``period_s``, s).

    Circles and figure-8s grow from their centre over half a period (their
    ``ramp_time``); a square starts at rest at a corner.

    >>> ref = make_trajectory("circle", 0.05, 8.0, (0.0, 0.0))
    >>> [round(float(v), 3) for v in ref(0.0).position]   # starts at the centre, m
    [0.0, 0.0]
    >>> round(float(np.hypot(*ref(6.0).position)), 3)   # full radius after the ramp, m
    0.05
    """
    from ballplate.control.reference import Circle, Figure8, Square

    if kind == "circle":
        return Circle(tuple(center), size_m, period_s, ramp_time=period_s / 2)
    if kind == "figure8":
        return Figure8(tuple(center), size_m, period_s, ramp_time=period_s / 2)
    if kind == "square":
        return Square(tuple(center), size_m, period_s)
    raise DashboardError(f"trajectory kind {kind!r}: use circle, figure8 or square")


class _Hold:
    """A reference that stays at one point (m)."""

    def __init__(self, p) -> None:
        from ballplate.control.reference import Step

        self._step = Step(tuple(p), tuple(p))

    def __call__(self, t: float):
        return self._step(t)


# ==== bumpless controller changes ==============================================================
class ControlSwitch:
    """The loop's controller: the active one, bumpless changes, and the ``level`` mode.

    Parameters
    ----------
    controller : Controller
        The first controller.
    current : callable
        ``current() -> (2,)`` the last tilt command the loop sent, rad.
    tau : float
        Decay of the handover offset, s (:data:`BUMPLESS_TAU`).

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate.control.estimate import BallEstimator
    >>> from ballplate.control.reference import Step
    >>> from ballplate.control.registry import make_controller
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams()
    >>> est = BallEstimator(p)
    >>> _ = est.update(0.0, np.array([0.02, 0.0]))
    >>> e, ref = est.estimate(0.03), Step((0.0, 0.0), (0.0, 0.0))(0.03)
    >>> cmd = np.zeros(2)
    >>> sw = ControlSwitch(make_controller("pid", p), lambda: cmd)
    >>> cmd = sw.update(0.03, e, ref)
    >>> sw.swap(make_controller("lqr", p), 0.03)   # another controller: a decaying offset
    'offset'
    >>> bool(np.allclose(sw.update(0.03, e, ref), cmd))   # the same command at the handover
    True
    """

    def __init__(self, controller: Any, current: Any, tau: float = BUMPLESS_TAU) -> None:
        self.active = controller
        self.current = current
        self.tau = float(tau)
        self.mode = "run"
        self._offset: np.ndarray | None = None
        self._t_switch = 0.0
        self._pending = False
        self._t_last: float | None = None

    @property
    def name(self) -> str:
        return str(getattr(self.active, "name", type(self.active).__name__))

    @property
    def step_smooth_time(self) -> float:
        return float(getattr(self.active, "step_smooth_time", 0.0))

    def reset(self) -> None:
        """The loop lost the ball (or found it again): a fresh start, no handover offset."""
        self.active.reset()
        self._offset = None
        self._pending = False

    def swap(self, new: Any, t: float | None = None) -> str:
        """Make ``new`` the active controller, bumplessly; returns how (``"set_gains"`` or
        ``"offset"``)."""
        old = self.active
        if type(new) is type(old) and hasattr(old, "pids") and hasattr(new, "gains"):
            for pid, g in zip(old.pids, new.gains, strict=True):
                pid.set_gains(g)  # the integrator absorbs the change (no bump)
            old.gains = new.gains
            return "set_gains"
        if type(new) is type(old) and hasattr(old, "z") and hasattr(new, "z"):
            new.z, new.u = list(old.z), list(old.u)  # LQR: carry the integrators
            if hasattr(old, "held") and hasattr(new, "held"):
                new.held = list(old.held)  # and the rest low-pass's dwell
        else:  # another controller starts from the current command (its rate limit too)
            from ballplate.control.design import tilt_to_axis

            ux, uy = (float(v) for v in tilt_to_axis(np.asarray(self.current(), float)))
            if hasattr(new, "pids"):
                for pid, u in zip(new.pids, (ux, uy), strict=True):
                    pid.reset(u=u)
            elif hasattr(new, "u"):
                new.u = [ux, uy]
        self.active = new
        self._pending = True
        return "offset"

    def start(self) -> None:
        """Leave ``level`` mode: the controller starts afresh from the current command."""
        if self.mode != "run":
            self.active.reset()
            self.mode = "run"
            self._pending = True

    def level(self) -> None:
        """Stop controlling: the command decays to level (time constant :data:`LEVEL_TAU`)."""
        self.mode = "level"
        self._offset = None
        self._pending = False

    def update(self, t: float, estimate: Any, reference: Any) -> np.ndarray:
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        last = np.asarray(self.current(), float)
        if self.mode != "run":
            return last * math.exp(-dt / LEVEL_TAU)
        u = np.asarray(self.active.update(t, estimate, reference), float)
        if self._pending:
            self._offset, self._t_switch, self._pending = last - u, t, False
        if self._offset is not None:
            k = math.exp(-(t - self._t_switch) / self.tau)
            if k < 1e-4:
                self._offset = None
            else:
                u = u + self._offset * k
        return u


# ==== the live loop ============================================================================
@dataclass
class Latest:
    """What the loop last read, for the view (never mutated once published).

    Attributes
    ----------
    row : dict
        The frame's logged row (``ballplate.loop.LOOP_COLUMNS``).
    frame : Frame
        The frame as the loop saw it (maybe only the detector's window).
    full : numpy.ndarray or None
        The full sensor image when one was read for the view (real cameras).
    roi : tuple or None
        The detector's window asked for this frame, ``(u0, v0, w, h)``, px.
    seq : int
        Frame counter of the live loop.
    capture_wall : float
        Wall-clock time (``time.time()``) of the capture, s.
    """

    row: dict[str, float]
    frame: Any
    full: np.ndarray | None
    roi: tuple[int, int, int, int] | None
    seq: int
    capture_wall: float
    reference_path: np.ndarray | None = None
    target: tuple[float, float] = (0.0, 0.0)


class _Tap:
    """The loop's frame source: the paced source, with full frames for the view when asked.

    When :attr:`want_full` is set and the loop asks for a window, the whole
    sensor is read once and the loop gets the same window cut from it (a
    camera's window is that crop), so a viewer sees the whole image.
    """

    def __init__(self, inner: Any, full_ok: bool) -> None:
        self.inner = inner
        self.capabilities = getattr(inner, "capabilities", frozenset())
        self.full_ok = full_ok
        self.want_full = False
        self.full: np.ndarray | None = None
        self.roi = None

    def read(self, roi=None):
        self.roi = roi
        self.full = None
        if roi is not None and self.want_full and self.full_ok:
            frame = self.inner.read(None)
            if frame is None:
                return None
            self.want_full = False
            self.full = frame.image
            u0, v0, w, h = (int(v) for v in roi)
            return replace(frame, image=frame.image[v0:v0 + h, u0:u0 + w], origin=(u0, v0))
        frame = self.inner.read(roi)
        if frame is not None and roi is None:
            self.full = frame.image
        return frame

    def close(self) -> None:
        self.inner.close()


@dataclass
class _Command:
    kind: str
    args: dict[str, Any]
    future: Future = field(default_factory=Future)


class LiveLoop:
    """The closed loop on an opened rig, run from a thread, steered through a queue.

    Parameters
    ----------
    opened : ballplate.rig.session.OpenRig
        The rig (``open_simulator`` or ``open_rig``); closed by :meth:`close`.
    controller : str
        A registered controller name.
    gains : GainOverrides, optional
        Gain overrides (the rig file's).
    paced : bool
        Pace a simulated rig to the wall clock (a live rig is paced by its camera).
    speed : float
        Simulated seconds per wall second when paced.
    ball_lost : float
        The estimator's coast time before the ball is declared lost, s.
    out_root : str
        Parent folder of the run folders the record toggle writes.
    config : dict, optional
        Resolved configuration written to each recorded run's ``config.toml``.

    Attributes
    ----------
    loop : ballplate.loop.Loop
    camera : ballplate.vision.camera.Camera
        The calibrated camera (pixel <-> plate).
    latest : Latest or None
        What the loop read last.
    frame_ready : threading.Event
        Set by the loop thread once a frame is published (and when the loop ends);
        the view encoder waits on it and clears it.
    """

    def __init__(self, opened: Any, controller: str = "default", gains: Any = None, *,
                 paced: bool = True, speed: float = 1.0, ball_lost: float = 0.5,
                 out_root: str = "runs", config: dict[str, Any] | None = None,
                 latency_budget: float = LATENCY_BUDGET) -> None:
        from ballplate.control.estimate import BallEstimator, EstimatorConfig
        from ballplate.control.registry import GainOverrides, make_controller, resolve_name
        from ballplate.interfaces import CAP_ROI, CAP_STATS, capabilities
        from ballplate.loop import Loop, VisionLocator
        from ballplate.rig.pacing import Pacer
        from ballplate.vision.camera import Camera

        if not (math.isfinite(speed) and speed > 0):
            raise DashboardError(f"--speed must be a positive number, got {speed}")
        self.opened = opened
        self.params = p = opened.params
        self.camera = Camera.from_params(p)
        self.gains = gains if gains is not None else GainOverrides()
        self.controller_name = resolve_name(controller)
        self.paced, self.speed = bool(paced), float(speed)
        self.out_root, self.config = out_root, dict(config or {})
        self.latency_budget = float(latency_budget)
        unwrapped = opened.source
        self.simulated = getattr(unwrapped, "renderer", None) is not None
        self.pacer = Pacer(opened.source, opened.actuator, clock=opened.clock, timeout=2.0,
                           budget=p.camera.period * 0.5, keepalive=opened.realtime)
        self.tap = _Tap(self.pacer.source, full_ok=CAP_ROI in capabilities(unwrapped)
                        and not self.simulated)
        self._stats_of = opened.actuator if CAP_STATS in capabilities(opened.actuator) else None
        self.locator = VisionLocator(self.camera, p)
        self.locator.warm_up()
        ctl = make_controller(self.controller_name, p, self.gains)
        self.switch = ControlSwitch(ctl, lambda: self.loop.tilt_cmd)
        est = BallEstimator(p, EstimatorConfig(coast_time=ball_lost))
        self.loop = Loop(self.tap, self.pacer.actuator, self.switch, self.locator, p,
                         estimator=est)
        start = (0.0, 0.0)  # hold the plate centre until a target is set
        self._ref: Any = _Hold(start)
        self._ref_t0 = 0.0
        self.target: tuple[float, float] = start
        self.trajectory: dict[str, Any] | None = None
        self.reference_path: np.ndarray | None = None
        self.mode = "running"
        self.recorder: Any = None
        self.recording: str | None = None  # the run folder being written
        self.gain_changes: list[dict[str, Any]] = []
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        n = int(HISTORY_S * p.camera.fps) + 1
        self.rows: deque[tuple[int, dict[str, float]]] = deque(maxlen=n)
        self.step_times: deque[float] = deque(maxlen=int(10 * p.camera.fps))  # wall, s
        self.step_cpu: deque[float] = deque(maxlen=int(10 * p.camera.fps))  # thread CPU, s
        self.frame_walls: deque[float] = deque(maxlen=int(2 * p.camera.fps))
        self.latest: Latest | None = None
        self.seq = 0
        self.t0: float | None = None
        self._wall0: float | None = None
        self._late = False
        self.status = "starting"  # starting, live, ended, error
        self.message = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.view_wanted = False  # a viewer waits for a new full image
        self.frame_ready = threading.Event()  # set after each frame is published
        self._switch0: float | None = None  # the switch interval before start()
        self._closing: list[threading.Thread] = []  # recordings being written
        self._log_gains("start")

    # ---- the web side: commands and reads ------------------------------------------------------
    def post(self, kind: str, **args: Any) -> Future:
        """Queue a command for the next frame; the future gets its result (or its error)."""
        cmd = _Command(kind, args)
        if self.status in ("ended", "error"):
            cmd.future.set_exception(DashboardError(f"the loop has stopped: {self.message}"))
        else:
            self._commands.put(cmd)
        return cmd.future

    def rows_since(self, seq: int) -> list[tuple[int, dict[str, float]]]:
        """The rows after frame ``seq`` still in the ring buffer, oldest first."""
        rows = list(self.rows)  # one copy under the GIL: consistent
        if not rows or rows[-1][0] <= seq:
            return []
        first = rows[0][0]
        return rows[max(0, seq + 1 - first):]

    def state(self) -> dict[str, Any]:
        """The dashboard's ``GET /api/state``: ball, target, tilt, status, fps, alarms ... (mm,
        degrees, ms at this edge; see docs/dashboard.md)."""
        latest = self.latest
        row = latest.row if latest is not None else None
        inv = {v: k for k, v in _status_codes().items()}

        def mm(x, y):
            return [units.m_to_mm(row[x]), units.m_to_mm(row[y])] if row else None

        steps = sorted(self.step_times)
        walls = list(self.frame_walls)
        fps = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 2 and (
            walls[-1] > walls[0]) else 0.0
        lat = sorted(r["latency_s"] for _, r in list(self.rows)[-50:])
        alarms = self.loop.alarms.alarms
        t = self.pacer.stats()
        out = {
            "loop": self.status, "message": self.message, "mode": self.mode,
            "t_s": row["t_s"] if row else None, "frames": self.seq,
            "status": inv.get(int(row["status"]), "init") if row else "init",
            "ball_mm": mm("x_est_m", "y_est_m"),
            "measured_mm": mm("x_meas_m", "y_meas_m"),
            "true_mm": mm("x_m", "y_m") if self.simulated else None,
            "reference_mm": mm("x_ref_m", "y_ref_m"),
            "target_mm": [units.m_to_mm(v) for v in self.target],
            "tilt_deg": [math.degrees(row["alpha_rad"]), math.degrees(row["beta_rad"])]
            if row else None,
            "tilt_cmd_deg": [math.degrees(row["alpha_cmd_rad"]),
                             math.degrees(row["beta_cmd_rad"])] if row else None,
            "fps": fps,
            "latency_ms": units.s_to_ms(lat[len(lat) // 2]) if lat else None,
            "loop_ms_p50": units.s_to_ms(steps[len(steps) // 2]) if steps else None,
            "loop_ms_p99": units.s_to_ms(steps[min(len(steps) - 1, int(0.99 * len(steps)))])
            if steps else None,
            "dropped_frames": t["dropped_frames"],
            "controller": self.controller_name,
            "trajectory": self.trajectory,
            "recording": self.recording,
            "alarm_count": len(alarms),
            "alarms": [a.to_json() for a in alarms[-20:]],
            "board": self._board(),
            "simulated": self.simulated,
            "speed": self.speed if self.simulated and self.paced else None,
        }
        return out

    def _board(self) -> dict[str, Any]:
        b: dict[str, Any] = {"backend": self.opened.kind}
        if self._stats_of is not None:
            try:
                b.update(self._stats_of.stats())
            except Exception as exc:  # noqa: BLE001 - the status panel reports it
                b["error"] = str(exc)
        return b

    def gain_info(self) -> dict[str, Any]:
        """The controllers, the running one, and the current value of each of its gains (SI)."""
        from ballplate.control.registry import controller_names, controller_tables

        tables = []
        for t in controller_tables(self.controller_name):
            values = self.gains.values(t, self.params)
            tables.append({"name": t.name, "title": t.title, "axes": t.axes,
                           "keys": [{"name": k.name, "unit": k.unit,
                                     "description": k.description,
                                     "value": list(values[k.name]) if t.per_axis
                                     else values[k.name]} for k in t.keys]})
        return {"controller": self.controller_name,
                "controllers": controller_names(aliases=False), "tables": tables}

    # ---- the loop thread -----------------------------------------------------------------------
    def start(self) -> None:
        """Run the loop in its own thread until :meth:`close` (the interpreter's switch
        interval set to :data:`SWITCH_INTERVAL` meanwhile; :meth:`close` restores it)."""
        import sys

        if self._switch0 is None:
            self._switch0 = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch0, SWITCH_INTERVAL))
        self._thread = threading.Thread(target=self._run, name="ballplate-loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.step_once() is None:
                    break
        except Exception as exc:  # noqa: BLE001 - shown on the page; the web side stays up
            from ballplate.rig.pacing import StopRun

            self.status = "ended" if isinstance(exc, StopRun) else "error"
            self.message = f"{type(exc).__name__}: {exc}"
        self._fail_pending()
        self.frame_ready.set()  # the web side sees the end at once

    def step_once(self) -> dict[str, float] | None:
        """Apply the queued commands, run one frame, publish it, pace; returns its row.

        The frame's wall time from the commands to the publishing (no pacing wait) goes
        into :attr:`step_times` (the status panel's loop time), the loop thread's CPU
        time for it into :attr:`step_cpu`.
        """
        t_start, c_start = time.perf_counter(), time.thread_time()
        self._apply_commands()
        if self.t0 is None:  # run time 0: the rig clock now, and the wall clock with it
            self.t0, self._wall0 = float(self.opened.clock()), time.time()
        row = self.loop.step(self._reference, self.t0)
        if row is None:
            self.status = "ended"
            self.message = self._ended_reason()
            return None
        frame = self.pacer.last_frame
        self.status = "live"
        if self.recorder is not None:
            self._record(row)
        self.seq += 1
        self.rows.append((self.seq, row))
        now = time.time()
        self.frame_walls.append(now)
        self.tap.want_full = self.view_wanted
        self.latest = Latest(row, frame, self.tap.full, self.tap.roi, self.seq,
                             self._capture_wall(frame, now), self.reference_path, self.target)
        self._check_latency(row)
        self.step_times.append(time.perf_counter() - t_start)
        self.step_cpu.append(time.thread_time() - c_start)
        self.frame_ready.set()  # the web side's turn: the loop now waits for its next frame
        if self.paced and self.simulated:
            due = self._wall0 + (row["t_s"] + self.params.camera.period) / self.speed
            delay = due - time.time()
            if delay > 0:
                self._stop.wait(delay)
        return row

    def _capture_wall(self, frame: Any, now: float) -> float:
        if self.simulated and self.paced:
            return self._wall0 + (frame.t_capture - self.t0) / self.speed
        return now - (self.opened.clock() - frame.t_capture)

    def _reference(self, t: float):
        return self._ref(t - self._ref_t0)

    def _now(self) -> float:
        return self.loop.t_run

    def _ended_reason(self) -> str:
        from ballplate.interfaces import CAP_STATUS, capabilities

        src = self.opened.source
        if CAP_STATUS in capabilities(src) and src.status != "ok":
            return "the ball left the plate"
        return "the camera source ended"

    def _check_latency(self, row: dict[str, float]) -> None:
        lat = row["latency_s"]
        if lat > self.latency_budget and not self._late:
            self._late = True
            self.loop.alarm("latency", f"capture-to-command latency {units.s_to_ms(lat):.0f} "
                            f"ms, beyond the {units.s_to_ms(self.latency_budget):.0f} ms budget")
        elif lat <= 0.8 * self.latency_budget:
            self._late = False

    def _fail_pending(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            cmd.future.set_exception(DashboardError(f"the loop has stopped: {self.message}"))

    # ---- commands, applied between frames ------------------------------------------------------
    def _apply_commands(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                result = getattr(self, f"_do_{cmd.kind}")(**cmd.args)
            except Exception as exc:  # noqa: BLE001 - the request gets it, the loop goes on
                cmd.future.set_exception(exc)
            else:
                cmd.future.set_result(result)

    def _ref_now(self) -> tuple[float, float]:
        if self.latest is None:
            return self.target
        r = self.latest.row
        return (r["x_ref_m"], r["y_ref_m"])

    def _do_target(self, target_m: tuple[float, float]) -> dict[str, Any]:
        from ballplate.control.reference import Step

        target = _point(target_m, "target_m")  # checked before anything changes
        self._ref = Step(self._ref_now(), target, smooth_time=self.switch.step_smooth_time)
        self._ref_t0 = self._now()
        self.target = target
        self.trajectory, self.reference_path = None, None
        return {"target_mm": [units.m_to_mm(v) for v in self.target], "t_s": self._now()}

    def _do_trajectory(self, reference: Any, spec: dict[str, Any] | None,
                       path: np.ndarray | None) -> dict[str, Any]:
        if reference is None:  # stop the trajectory: hold where the reference is
            return self._do_target(self._ref_now())
        _point(reference(0.0).position, "trajectory")  # a reference that works, or an error
        self._ref = LeadIn(self._ref_now(), reference)
        self._ref_t0 = self._now()
        self.trajectory, self.reference_path = spec, path
        return {"trajectory": spec, "t_s": self._now()}

    def _do_gains(self, controller: str, gains: Any, built: Any) -> dict[str, Any]:
        if not (callable(getattr(built, "update", None)) and callable(getattr(built, "reset",
                                                                                None))):
            raise DashboardError(f"{built!r} is not a controller (update and reset)")
        how = self.switch.swap(built, self._now())
        self.controller_name, self.gains = controller, gains
        self._log_gains("change")
        return {"controller": controller, "bumpless": how, "t_s": self._now()}

    def _do_level(self) -> dict[str, Any]:
        self.switch.level()
        self.mode = "level"
        return {"mode": self.mode, "t_s": self._now()}

    def _do_stop(self) -> dict[str, Any]:
        self.switch.level()
        self.mode = "stopped"
        folder = self._stop_recording()
        return {"mode": self.mode, "t_s": self._now(), "recorded": folder}

    def _do_start(self) -> dict[str, Any]:
        from ballplate.control.reference import Step

        self.switch.start()
        if self.mode != "running" and self.latest is not None:
            # resume from where the ball is: no jump of the reference
            r = self.latest.row
            here = (r["x_est_m"], r["y_est_m"])
            self._ref = Step(here, self.target, smooth_time=self.switch.step_smooth_time)
            self._ref_t0 = self._now()
            self.trajectory, self.reference_path = None, None
        self.mode = "running"
        return {"mode": self.mode, "t_s": self._now()}

    def _do_record(self, on: bool, name: str = "dashboard") -> dict[str, Any]:
        if on and self.recorder is None:
            from ballplate.rig.record import RunRecorder

            cfg = {**self.config, "run": {"controller": self.controller_name,
                                          "gains": self.gains.to_dict(), "source": "dashboard"},
                   "params": self.params.to_dict()}
            rec = RunRecorder(None, name=name, root=self.out_root, config=cfg,
                              fps=self.params.camera.fps)
            self.recorder = self.pacer.recorder(rec)
            self._rec_inner = rec
            self._rec_alarms0 = len(self.loop.alarms)
            self._rec_rows = 0
            self.loop.alarms.sink = rec.write_alarm
            self._rec_gains0 = len(self.gain_changes)
            self._log_gains("record")
            self.recording = str(rec.path)
            return {"recording": self.recording}
        if not on:
            return {"recorded": self._stop_recording()}
        return {"recording": str(self._rec_inner.path)}

    def _record(self, row: dict[str, float]) -> None:
        from ballplate.errors import RecordWriteError

        try:
            self.recorder.write(row)
            self._rec_rows += 1
        except RecordWriteError as exc:
            self.loop.alarms.sink = None
            self.recorder, self.recording, self.message = None, None, str(exc)

    def _stop_recording(self) -> str | None:
        if self.recorder is None:
            return None
        rec = self._rec_inner
        self.loop.alarms.sink = None
        changes = self.gain_changes[self._rec_gains0:]
        summary = {"status": "ok", "message": "recorded from the dashboard", "exit_code": 0,
                   "rig": self.opened.kind, "timing": self.pacer.stats(),
                   "controller": self.controller_name, "gain_changes": changes,
                   "lost_events": self.loop.lost_events}
        self.recorder, self.recording = None, None
        # the summary and the plots are written off the loop thread (plotting takes seconds,
        # a frame must not wait for it); close() and join_recordings() wait for them
        th = threading.Thread(target=rec.close, args=(summary,), name="ballplate-record-close",
                              daemon=True)
        th.start()
        self._closing.append(th)
        return str(rec.path)

    def join_recordings(self, timeout: float | None = None) -> bool:
        """Wait until the recordings stopped so far are written (summary, plots); True if
        they all are."""
        for th in list(self._closing):
            th.join(timeout)
        self._closing = [th for th in self._closing if th.is_alive()]
        return not self._closing

    def _log_gains(self, why: str) -> None:
        """Every gain change (and the gains at the start of a recording), for the run folder."""
        item = {"t_s": self.loop.t_run if hasattr(self, "loop") else 0.0, "event": why,
                "controller": self.controller_name, "gains": self.gains.to_dict()}
        self.gain_changes.append(item)
        if self.recorder is not None:
            self._write_gains_file(self._rec_inner.path, [item])

    @staticmethod
    def _write_gains_file(folder: Any, items: list[dict[str, Any]]) -> None:
        import json
        from pathlib import Path

        with open(Path(folder) / "gains.jsonl", "a") as fh:
            for it in items:
                fh.write(json.dumps(it) + "\n")

    # ---- shutting down -------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the thread, close any recording, level the plate and close the rig."""
        import sys

        from ballplate.rig.session import settle_level

        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._switch0 is not None:
            sys.setswitchinterval(self._switch0)
            self._switch0 = None
        self._fail_pending()
        if self.recorder is not None:
            self._stop_recording()
        self.join_recordings(30.0)
        try:
            self.pacer.end_warmup()
            settle_level(self.opened)
        finally:
            self.opened.close()


def _point(p: Any, what: str) -> tuple[float, float]:
    """``p`` as two finite floats (m), or a DashboardError naming ``what``."""
    try:
        x, y = (float(v) for v in p)
    except (TypeError, ValueError):
        raise DashboardError(f"{what}: expected two numbers (m), got {p!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise DashboardError(f"{what}: expected two finite numbers (m), got {p!r}")
    return (x, y)


def _status_codes() -> dict[str, int]:
    from ballplate.loop import STATUS_CODES

    return STATUS_CODES


__all__ = ["BUMPLESS_TAU", "SWITCH_INTERVAL", "ControlSwitch", "DashboardError", "LeadIn",
           "LiveLoop", "make_trajectory"]
