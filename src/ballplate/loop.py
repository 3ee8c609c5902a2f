"""The closed loop: camera frames -> detector -> localisation -> estimator ->
outer controller -> plate-angle references -> inner loop -> plant (paper Fig. 5).

The loop sees a rig only through two small interfaces, so the same loop object
drives the simulator and a real rig:

* a :class:`FrameSource` delivers camera frames (optionally only a region of
  interest, as a camera's ROI readout does);
* an :class:`Actuator` (a motor board, or the simulator's inner loop) takes
  plate-angle references and reports the encoder-measured tilt.

A :class:`Recorder` receives one row per frame as the run goes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class Frame:
    """One camera frame.

    Attributes
    ----------
    image : numpy.ndarray
        uint8 grey image (H, W): the full sensor, or the region of interest
        that was asked for.
    t_capture : float
        Capture time (middle of the exposure) on the rig's clock, s.
    index : int
        Frame counter from the source (gaps mean dropped frames).
    origin : tuple of int
        Pixel offset (u0, v0) of ``image`` in the full sensor.
    t_delivery : float
        Time the frame reached the program, rig clock, s.
    truth : dict or None
        Simulator only: true signals at capture (``ball_pos``, ``tilt``, ...).
    """

    image: np.ndarray
    t_capture: float
    index: int
    origin: tuple[int, int] = (0, 0)
    t_delivery: float = float("nan")
    truth: dict[str, Any] | None = field(default=None)


@runtime_checkable
class FrameSource(Protocol):
    """A camera: blocks until the next frame and returns it, or None if none came."""

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame; ``roi = (u0, v0, w, h)`` asks for that patch only (a hint)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@runtime_checkable
class Actuator(Protocol):
    """A motor board (or the simulator's inner loop) holding plate-angle references."""

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Set the plate-angle reference (alpha, beta), rad."""
        ...

    def measured_tilt(self) -> np.ndarray:
        """Latest encoder-measured tilt (alpha, beta), rad."""
        ...

    def level(self) -> None:
        """Bring the plate level (reference zero)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@runtime_checkable
class Recorder(Protocol):
    """Receives one row per frame, written as the run goes (a crash loses at most one)."""

    def write(self, row: dict[str, float]) -> None:
        """Append one frame's row (SI values, keys are column names)."""
        ...

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Flush and close; write the summary if given."""
        ...


# ---- below: the loop itself, locators and the simulated rig (helper H3) -------------------

LOOP_COLUMNS = (
    "t_s", "t_capture_s", "latency_s", "found", "status",
    "x_m", "y_m", "x_meas_m", "y_meas_m", "x_est_m", "y_est_m", "x_ref_m", "y_ref_m",
    "alpha_rad", "beta_rad", "alpha_true_rad", "beta_true_rad", "alpha_cmd_rad", "beta_cmd_rad",
    "u_px", "v_px",
)
"""Columns of the per-frame log (SI units in the names)."""

STATUS_CODES = {"init": 0, "tracking": 1, "coasting": 2, "lost": 3}
"""Estimator status as a number in the log's ``status`` column."""


@dataclass
class Sighting:
    """What a locator found in one frame."""

    found: bool
    position: np.ndarray | None = None  # (2,) plate frame, m
    uv: tuple[float, float] = (float("nan"), float("nan"))
    reason: str = ""


class VisionLocator:
    """Detector + localisation: frame -> ball position on the plate (paper sec. 3).

    Parameters
    ----------
    camera : ballplate.camera.Camera
        The camera model used for localisation (e.g. the calibrated one).
    params : RigParams
    detector : optional
        A ``ballplate.detect.BallDetector``; default one built for ``camera``.
    window : int, optional
        Side of the ROI asked from the camera, px; default the detector's
        window plus 8 px for the prediction error.
    """

    def __init__(self, camera, params, detector=None, window: int | None = None) -> None:
        from ballplate.detect import BallDetector  # OpenCV stays out of the pure modules

        self.camera = camera
        self.params = params
        self.detector = detector if detector is not None else BallDetector(camera, params)
        self.window = int(window) if window is not None else int(self.detector.window) + 8
        self._sensor = (camera.height, camera.width)

    def roi(self, predicted_pos: np.ndarray | None, tilt: np.ndarray):
        """Window ``(u0, v0, w, h)`` around the predicted ball, or None for the full frame."""
        if predicted_pos is None:
            return None
        from ballplate.localize import ball_centre_world

        uv = self.camera.project(ball_centre_world(self.params, tilt, predicted_pos))
        w = self.window
        u0 = int(round(float(uv[0]) - w / 2))
        v0 = int(round(float(uv[1]) - w / 2))
        u0 = min(max(u0, 0), self.camera.width - w)
        v0 = min(max(v0, 0), self.camera.height - w)
        return (u0, v0, w, w)

    def locate(self, frame: Frame, tilt: np.ndarray, predicted_uv=None) -> Sighting:
        """Detect the ball in ``frame`` and locate it with the plate tilt at capture."""
        from ballplate.localize import locate_ball

        det = self.detector.detect(frame.image, predicted_uv=predicted_uv, origin=frame.origin,
                                   sensor_shape=self._sensor)
        if not det.found:
            return Sighting(False, reason=det.reason)
        # two fixed-point iterations of the silhouette-bias correction leave < 1e-6 px
        # (each shrinks the error ~1e3 times, see locate_ball)
        pos = locate_ball(self.camera, np.array([det.u, det.v]), tilt, self.params, iterations=2)
        return Sighting(True, np.asarray(pos, float), (float(det.u), float(det.v)))


class TruthLocator:
    """Fast path for tests: the true capture-time position plus Gaussian noise.

    It reads ``frame.truth["ball_pos"]`` (simulator frames only) and adds
    seeded noise of ``sigma`` per axis, m; no image is rendered or searched.
    """

    def __init__(self, sigma: float = 2.5e-4, seed: int = 0) -> None:
        self.sigma = float(sigma)
        self.rng = np.random.default_rng(seed)

    def roi(self, predicted_pos, tilt):
        return None

    def locate(self, frame: Frame, tilt: np.ndarray, predicted_uv=None) -> Sighting:
        if frame.truth is None or frame.truth.get("visible", True) is False:
            return Sighting(False, reason="no truth")
        pos = np.asarray(frame.truth["ball_pos"], float) + self.rng.normal(0.0, self.sigma, 2)
        return Sighting(True, pos)


@dataclass
class LoopResult:
    """Per-frame signals of a run (arrays over frames) and how it ended.

    Attributes
    ----------
    signals : dict of str to numpy.ndarray
        One array per :data:`LOOP_COLUMNS` name (SI units; NaN where unknown).
    status : str
        ``"ok"`` (ran its duration), ``"source_ended"`` (no more frames; for
        the simulator the ball left the plate) or ``"lost"`` (ball lost at
        the end of the run).
    lost_events : int
        How many times the ball was declared lost.
    """

    signals: dict[str, np.ndarray]
    status: str
    lost_events: int = 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    @property
    def t(self) -> np.ndarray:
        return self.signals["t_s"]

    def xy(self, kind: str = "") -> np.ndarray:
        """(n, 2) positions: kind "" (true), "meas", "est" or "ref"."""
        sfx = f"_{kind}" if kind else ""
        return np.stack([self.signals[f"x{sfx}_m"], self.signals[f"y{sfx}_m"]], axis=1)


class Loop:
    """The closed loop of Fig. 5, the same few lines for the simulator and a real rig.

    Per frame: read (only the detector's window when tracking; the whole frame
    after a miss) -> detect and
    locate with the encoder tilt at capture -> estimator update -> outer
    controller at the time the command acts -> safety limits (tilt and tilt
    rate) -> ``actuator.command_tilt`` -> ``recorder.write(row)``.

    Ball lost (estimator status ``"lost"``): the plate is levelled smoothly
    (the reference decays with time constant ``level_tau`` under the rate
    limit), the controller's integrators are reset, and control resumes when
    the ball is found again.

    Parameters
    ----------
    source : FrameSource
    actuator : Actuator
    controller : ballplate.control.Controller
    locator : VisionLocator or TruthLocator (anything with ``roi`` and ``locate``)
    params : RigParams
        Camera period and latency (used when a frame has no delivery time) and limits.
    estimator : ballplate.estimate.BallEstimator, optional
    recorder : Recorder, optional
    level_tau : float
        Time constant of the levelling when the ball is lost, s.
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
    ) -> None:
        from ballplate.estimate import BallEstimator

        self.source, self.actuator, self.controller = source, actuator, controller
        self.locator, self.params, self.recorder = locator, params, recorder
        self.estimator = estimator if estimator is not None else BallEstimator(params)
        self.level_tau = float(level_tau)
        self.tilt_cmd = np.zeros(2)
        self._t_last: float | None = None
        self._roi = None
        self._predicted_uv = None
        self._was_lost = False
        self.lost_events = 0

    def _limit(self, tilt: np.ndarray, dt: float) -> np.ndarray:
        lim = self.params.limits
        step = lim.tilt_rate_max * dt
        tilt = np.clip(tilt, self.tilt_cmd - step, self.tilt_cmd + step)
        return np.clip(tilt, -lim.tilt_command_max, lim.tilt_command_max)

    def step(self, reference, t0: float = 0.0) -> dict[str, float] | None:
        """Run one frame; returns the logged row, or None when the source has no frame."""
        frame = self.source.read(self._roi)
        if frame is None:
            return None
        est = self.estimator
        t_now = frame.t_delivery if math.isfinite(frame.t_delivery) else (
            frame.t_capture + self.params.camera.latency)
        est.record_tilt(t_now, self.actuator.measured_tilt())
        tilt_c = est.tilt_at(frame.t_capture)
        seen = self.locator.locate(frame, tilt_c, self._predicted_uv)
        accepted = est.update(frame.t_capture, seen.position if seen.found else None)
        e = est.estimate(t_now)  # predicted to the time the command acts
        ref = reference(t_now - t0)
        self.tilt_cmd = self._command(e, ref, t_now)
        self.actuator.command_tilt(self.tilt_cmd)
        self._next_window(accepted and e.status == "tracking", frame, tilt_c)
        row = self._row(frame, seen, e, ref, t_now, t0)
        if self.recorder is not None:
            self.recorder.write(row)
        return row

    def _command(self, e, ref, t_now: float) -> np.ndarray:
        """Controller output (or smooth levelling when the ball is lost), limited."""
        dt = self.params.camera.period if self._t_last is None else t_now - self._t_last
        self._t_last = t_now
        if e.status in ("tracking", "coasting"):
            if self._was_lost:
                self.controller.reset()
                self._was_lost = False
            cmd = self.controller.update(t_now, e, ref)
        else:  # lost (or never seen): level smoothly, forget the integrators
            if not self._was_lost:
                self.lost_events += e.status == "lost"
                self.controller.reset()
                self._was_lost = True
            cmd = self.tilt_cmd * math.exp(-dt / self.level_tau)
        return self._limit(np.asarray(cmd, float), dt)

    def _next_window(self, tracking: bool, frame: Frame, tilt: np.ndarray) -> None:
        """Where to look next: a window around the prediction while tracking, else everywhere."""
        if tracking:
            pos_next = self.estimator.predict(frame.t_capture + self.params.camera.period)[0]
            self._roi = self.locator.roi(pos_next, tilt)
            self._predicted_uv = None if self._roi is None else (
                self._roi[0] + self._roi[2] / 2, self._roi[1] + self._roi[3] / 2)
        else:
            self._roi = None
            self._predicted_uv = None

    def _row(self, frame: Frame, seen: Sighting, e, ref, t_now: float, t0: float) -> dict:
        truth = frame.truth or {}
        bp = truth.get("ball_pos", (math.nan, math.nan))
        tt = truth.get("tilt", (math.nan, math.nan))
        mp = seen.position if seen.found else (math.nan, math.nan)
        return {
            "t_s": t_now - t0, "t_capture_s": frame.t_capture - t0,
            "latency_s": t_now - frame.t_capture, "found": int(seen.found),
            "status": STATUS_CODES[e.status],
            "x_m": float(bp[0]), "y_m": float(bp[1]),
            "x_meas_m": float(mp[0]), "y_meas_m": float(mp[1]),
            "x_est_m": float(e.position[0]), "y_est_m": float(e.position[1]),
            "x_ref_m": float(ref.position[0]), "y_ref_m": float(ref.position[1]),
            "alpha_rad": float(e.tilt[0]), "beta_rad": float(e.tilt[1]),
            "alpha_true_rad": float(tt[0]), "beta_true_rad": float(tt[1]),
            "alpha_cmd_rad": float(self.tilt_cmd[0]), "beta_cmd_rad": float(self.tilt_cmd[1]),
            "u_px": seen.uv[0], "v_px": seen.uv[1],
        }

    def run(self, reference, duration: float, t0: float = 0.0, progress=None) -> LoopResult:
        """Run frames until ``duration`` (s of rig time after ``t0``) or the source ends.

        ``progress(t)``, if given, is called after every frame with its time ``t_s`` (s).
        """
        rows: list[dict[str, float]] = []
        status = "ok"
        while True:
            row = self.step(reference, t0)
            if row is None:
                status = "source_ended"
                break
            rows.append(row)
            if progress is not None:
                progress(row["t_s"])
            if row["t_s"] >= duration:
                break
        if status == "ok" and rows and rows[-1]["status"] == STATUS_CODES["lost"]:
            status = "lost"
        signals = {c: np.array([r[c] for r in rows], float) for c in LOOP_COLUMNS}
        return LoopResult(signals, status, self.lost_events)


class SimulatedRig:
    """The simulated rig: a :class:`FrameSource` and an :class:`Actuator` on one plant.

    ``read()`` advances the plant (``ballplate.sim.Plant``) by one camera
    period, running the inner plate-angle PID per axis on the encoders at
    ``rates.inner_hz`` (ZOH volts over ``steps_per_inner`` physics steps), and
    returns the frame *captured* ``camera.latency`` earlier (the inner loop
    acts on the crank angle read by the encoders, a motor board's view; see
    :func:`ballplate.control.make_crank_pids`; its reference slews toward the
    commanded one at ``limits.tilt_rate_max``): the plant state is
    snapshot at every capture time (frame k at ``k / fps``) and rendered at
    delivery (``k / fps + latency``), only the ROI when one is asked.  The
    latency is rounded to whole inner-loop periods.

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
    inner : list of ballplate.control.PID, optional
        Inner PIDs (alpha, beta); default :func:`ballplate.control.make_inner_pids`.
    """

    def __init__(
        self,
        params,
        seed: int = 0,
        ball_pos: tuple[float, float] = (0.0, 0.0),
        ball_vel: tuple[float, float] = (0.0, 0.0),
        render: bool = True,
        inner=None,
    ) -> None:
        from ballplate.control import make_crank_pids
        from ballplate.sim import Plant

        self.params = params
        self.plant = Plant(params, seed=seed, ball_pos=ball_pos, ball_vel=ball_vel)
        self.inner = inner if inner is not None else make_crank_pids(params)
        self._res = params.encoder.resolution
        self._quantise = bool(params.imperfections.encoder_quantisation)
        self._crank_ref = [0.0, 0.0]
        self._ref_now = [0.0, 0.0]
        self._slew = [params.limits.tilt_rate_max / r * params.inner_dt
                      for r in params.linkage.ratio]
        self.renderer = None
        if render:
            from ballplate.camera import Camera
            from ballplate.render import Renderer

            self.camera = Camera.from_params(params)
            self.renderer = Renderer(self.camera, params, seed=seed)
        self.tilt_ref = [0.0, 0.0]
        self._n_inner = params.steps_per_inner
        self._inner_dt = params.inner_dt
        self._frame_inner = params.inner_per_frame
        self._lat_inner = int(round(params.camera.latency / params.inner_dt))
        self._k_inner = 0  # inner-loop ticks done
        self._next_frame = 0
        self._captures: list[tuple[int, float, dict[str, Any]]] = []
        self._closed = False
        self._snapshot_due()

    # -- Actuator --
    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        from ballplate.dynamics import crank_from_tilt

        self.tilt_ref = [float(tilt_ref[0]), float(tilt_ref[1])]
        c = crank_from_tilt(self.params, np.asarray(self.tilt_ref))
        self._crank_ref = [float(c[0]), float(c[1])]

    def measured_tilt(self) -> np.ndarray:
        return self.plant.measured_tilt()

    def level(self) -> None:
        self.tilt_ref = [0.0, 0.0]
        self._crank_ref = [0.0, 0.0]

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
        ``ballplate.hardware.SerialBoard.settle_level``.
        """
        self.level()
        need = max(1, int(round(hold / self._inner_dt)))
        good = 0
        for _ in range(int(round(timeout / self._inner_dt))):
            self._inner_tick()
            good = good + 1 if float(np.max(np.abs(self.measured_tilt()))) < tol else 0
            if good >= need:
                return True
        return False

    # -- internals --
    def _snapshot_due(self) -> None:
        while self._next_frame * self._frame_inner == self._k_inner:
            pl = self.plant
            self._captures.append((self._next_frame, self._k_inner * self._inner_dt, {
                "ball_pos": pl.ball_position(), "ball_vel": pl.ball_velocity(),
                "tilt": pl.tilt(),
            }))
            self._next_frame += 1

    def encoder_crank(self) -> tuple[float, float]:
        """Crank angles as the encoders read them (whole counts when quantisation is on), rad.

        The same reading as ``Plant.encoder_counts() * resolution``, done on the
        crank angle directly because it runs 500 times per simulated second.
        """
        c = self.plant.crank_angle()
        if self._quantise:
            r = self._res
            return round(c[0] / r) * r, round(c[1] / r) * r
        return float(c[0]), float(c[1])

    def _inner_tick(self) -> None:
        pl = self.plant
        ca, cb = self.encoder_crank()
        # the board slews its reference toward the commanded one at the crank rate
        # equivalent of limits.tilt_rate_max (no steps into the servo at frame times)
        r = self._ref_now
        step = self._slew
        for i in (0, 1):
            d = self._crank_ref[i] - r[i]
            r[i] += min(max(d, -step[i]), step[i])
        pa, pb = self.inner
        pl.step((pa.update(r[0], ca), pb.update(r[1], cb)), self._n_inner)
        self._k_inner += 1
        self._snapshot_due()

    # -- FrameSource --
    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Advance to the next frame's delivery and return it (None once the ball left)."""
        if self._closed or self.plant.status != "ok":
            return None
        while not self._captures:
            self._inner_tick()
        k, t_cap, truth = self._captures[0]
        due = k * self._frame_inner + self._lat_inner
        while self._k_inner < due:
            self._inner_tick()
            if self.plant.status != "ok":
                return None
        self._captures.pop(0)
        if self.renderer is None:
            image = np.zeros((0, 0), np.uint8)
            origin = (0, 0)
        else:
            image = self.renderer.render(truth["tilt"], truth["ball_pos"],
                                         ball_vel=truth["ball_vel"], roi=roi)
            origin = (0, 0) if roi is None else (int(roi[0]), int(roi[1]))
        return Frame(image=image, t_capture=t_cap, index=k, origin=origin,
                     t_delivery=self._k_inner * self._inner_dt, truth=truth)
