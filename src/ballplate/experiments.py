"""The paper's positioning experiments (Table 2, Fig. 6), camera in the loop, and single runs.

``table2(controller)`` runs the three experiments of the paper's Table 2,
(0, 0) -> (50, 50), (40, -20) and (-20, 30) mm, on ``RigParams()`` (the rig
with its imperfections) with rendered camera frames, detection and
localisation in the loop.  Localisation always uses a camera matrix
estimated by calibrating the simulated rig through its backends, as on the
real rig (``ballplate.rig.calibration.calibrate_rig``: the plate's markers at
a 3 x 3 grid of tilts, world points from the encoder tilts, the robust DLT of
paper sec. 2), never the simulator's true camera; ``camera_source`` says
which calibration.

Row metrics (the CLI's JSON contract):

* ``final_mm``: true ball position averaged over the last second of the run;
* ``measured_mm``: the same from the vision pipeline (located positions);
* ``error_mm``: ``|final - target|`` per axis;
* ``settling_time_s``: when the true position enters, and stays within,
  ``settle_band`` (2 mm) of the target; None if it never does.  Read at the
  capture instants, the instant the true position holds at;
* ``overshoot_pct``: the largest excursion past the target along the step
  direction, in percent of the step length;
* ``tracking_rms_mm``, ``tracking_max_mm``: RMS and largest distance to the
  moving reference after the first period, the ball and the reference taken
  at the same instant (the frame's capture); trajectories only, else None
  (None too when the run has nothing after the first period to measure);
* ``tracking_lag_s``: the delay of the ball behind the reference that fits
  best (least mean square distance between the ball at t and the reference at
  t - lag, lags -0.2 to 1.5 s in 5 ms steps; None when the best fit is at
  either end: the path is not a delayed copy of the reference); trajectories only.

Every metric compares values at the same instant (see :func:`step_metrics`).
"""

from __future__ import annotations

import contextlib
import csv
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballplate import units
from ballplate.control.reference import Step, parse_trajectory, trajectory_period
from ballplate.control.registry import make_controller, resolve_name
from ballplate.errors import ExperimentError, RecordWriteError, RegistryError
from ballplate.loop import Loop, TruthLocator, VisionLocator
from ballplate.model.params import RigParams
from ballplate.results import RunResult
from ballplate.rig.simulated import SimulatedRig


def _data_file(name: str) -> Path:
    """A file of the paper's tables: ``ballplate/data`` (installed; in the source tree a
    link to the top-level ``data/``), else the top-level ``data/`` itself."""
    here = Path(__file__).resolve().parent
    for base in (here / "data", here.parents[1] / "data"):
        if (base / name).is_file():
            return base / name
    return here / "data" / name


TABLE2_CSV = _data_file("table2.csv")
SETTLE_BAND = 0.002
"""Settling band around the target, m (the issue's 2 mm)."""



@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's Table 2, mm."""

    group: int
    start: tuple[float, float]
    target: tuple[float, float]
    actual: tuple[float, float]
    error: tuple[float, float]


def load_table2(path: str | Path = TABLE2_CSV) -> list[PaperRow]:
    """Read data/table2.csv (the paper's Table 2 as printed, mm; '#' lines are comments).

    Raises
    ------
    ExperimentError
        Missing file, or a row with a bad value (names the file and row).
    """
    p = Path(path)
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    except OSError as exc:
        raise ExperimentError(f"{p}: cannot read Table 2 ({exc.strerror})") from None
    rows = []
    for i, rec in enumerate(csv.DictReader(lines), start=1):
        try:
            f = {k: float(v) for k, v in rec.items() if k != "group"}
            rows.append(PaperRow(
                int(rec["group"]),
                (f["start_x_mm"], f["start_y_mm"]), (f["target_x_mm"], f["target_y_mm"]),
                (f["actual_x_mm"], f["actual_y_mm"]), (f["error_x_mm"], f["error_y_mm"]),
            ))
        except (KeyError, TypeError, ValueError) as exc:
            raise ExperimentError(f"{p}: data row {i}: bad or missing value ({exc})") from None
    return rows


def calibrated_camera(params: RigParams, seed: int = 0):
    """The camera used for localisation and where it came from.

    Returns
    -------
    camera : ballplate.vision.camera.Camera
    source : str
        ``"rig calibration (9 tilts, seed N, localisation RMS ... mm)"``.
    """
    from ballplate.vision.camera import Camera

    M, rms_mm = _calibration_matrix(params, seed)
    return Camera(M, params.camera.width, params.camera.height), (
        f"rig calibration (9 tilts, seed {seed}, localisation RMS {rms_mm:.3f} mm)")


@functools.lru_cache(maxsize=8)
def _calibration_matrix(params: RigParams, seed: int) -> tuple[np.ndarray, float]:
    """M (m) and localisation RMS (mm, realistic: encoder tilts) of the calibration made on
    a simulated rig of ``params`` through its backends (``calibrate_rig``)."""
    from ballplate.cache import cached

    def compute() -> dict:
        from ballplate.rig.calibration import calibrate_rig, localisation_error  # OpenCV
        from ballplate.vision.camera import Camera

        rig = SimulatedRig(params, seed=seed)
        cal = calibrate_rig(rig, rig, params, Camera.from_params(params))
        rms, _ = localisation_error(cal.camera, params, Camera.from_params(params))
        return {"M": np.asarray(cal.result.M, float).tolist(), "rms_mm": rms}

    # on disk, keyed by the parameters, the seed and the code of every module it runs
    entry = cached("calibration", {"params": params, "seed": int(seed)}, compute,
                   modules=CALIBRATION_MODULES)
    return np.asarray(entry["M"], float), float(entry["rms_mm"])


CALIBRATION_MODULES = (
    "ballplate.vision.calibrate", "ballplate.vision.camera", "ballplate.vision.detect",
    "ballplate.vision.localize", "ballplate.vision.render", "ballplate.vision.targets",
    "ballplate.vision.drift", "ballplate.vision.uncertainty", "ballplate.model.dynamics",
    "ballplate.model.params", "ballplate.model.sim", "ballplate.model.kernels",
    "ballplate.model.plant", "ballplate.rig.calibration", "ballplate.rig.simulated",
    "ballplate.rig.firmware", "ballplate.interfaces",
)
"""Modules whose code the simulated calibration runs (their source is part of its cache key)."""


@dataclass
class RunOutcome:
    """One closed-loop run: the result, its JSON row and what ran."""

    result: RunResult
    row: dict[str, Any]
    start: np.ndarray
    target: np.ndarray
    controller: str
    plant_status: str
    period: float | None = None
    camera_source: str = ""
    faults: list[dict[str, Any]] = field(default_factory=list)


def run_closed_loop(
    params: RigParams,
    controller: str,
    reference,
    start: np.ndarray,
    duration: float,
    seed: int = 0,
    vision: bool = True,
    camera=None,
    recorder=None,
    progress=None,
    faults=(),
    drift: Any = True,
    scene=None,
    detector=None,
    truth: RigParams | None = None,
) -> tuple[RunResult, SimulatedRig]:
    """Run the loop on a fresh :class:`SimulatedRig` and return its result and the rig.

    ``camera``: the camera model for localisation; default the simulated
    calibration's (:func:`calibrated_camera` of ``params`` and ``seed``), never
    the simulator's true camera.  With ``vision=False`` (the fast path) frames
    are not rendered and the position comes from :class:`TruthLocator` (true
    capture-time position plus the estimator's assumed measurement noise).
    ``progress(t, duration)`` is called after every frame with the run time and
    the run length, s.  With a run-folder ``recorder``
    (``ballplate.rig.record.RunRecorder``) the result is read from its ``log.csv``
    and the run keeps no rows in memory.  ``faults`` (``ballplate.faults.FaultSpec``
    s or spec strings) are injected into the rig (``rig.faults.report()`` says what
    became of them).  ``drift``: the camera drift watch (``ballplate.vision.drift``)
    with vision: True for its defaults, a ``DriftConfig``, or False for none.
    ``scene``: what the simulated camera draws (``ballplate.vision.scene.Scene``;
    None: the grey default); ``detector``: the locator's ``BallDetector`` (default
    one from the camera model).  ``truth``: the true plant when it differs from
    ``params``, what the controller, estimator and localisation believe
    (:meth:`SimulatedRig.mismatched`: frames stamped with the believed latency).
    """
    from ballplate.control.estimate import BallEstimator
    from ballplate.rig.record import RunRecorder

    rig = SimulatedRig.mismatched(params, truth, seed=seed, ball_pos=tuple(start),
                                  render=vision, scene=scene)
    if faults:
        rig.inject_faults(faults)
    est = BallEstimator(params)
    if vision:
        if camera is None:
            camera = calibrated_camera(params, seed)[0]
        locator = VisionLocator(camera, params, detector=detector)
    else:
        locator = TruthLocator(sigma=est.config.meas_sigma, seed=seed + 1)
    loop = Loop(rig, rig, make_controller(controller, params), locator, params,
                estimator=est, recorder=recorder, watch=drift_watch(params, drift, vision))
    try:
        result = loop.run(reference, duration, progress=None if progress is None else (
            lambda t: progress(t, duration)),
            log=recorder.path if isinstance(recorder, RunRecorder) else None)
    finally:
        rig.level()
        rig.close()
    return result, rig


LAG_GRID = np.arange(-0.2, 1.5 + 1e-9, 0.005)
"""Lags searched for ``tracking_lag_s``, s (5 ms steps; positive: the ball behind).  A best
fit at either end of the range is no lag at all (the path is not a delayed reference):
``tracking_lag_s`` is then None."""


def _capture_times(c: dict[str, np.ndarray]) -> np.ndarray:
    """The instant the true position ``x_m``/``y_m`` of each row holds at, s.

    Loop logs carry it in ``t_capture_true_s`` (the true capture instant), else in
    ``t_capture_s`` (the camera's stamp: the same unless a simulated rig's truth
    differs from the belief, or a log written before the true one was logged); a
    result without either (a plant rollout, a synthetic result) samples truth at ``t_s``.
    """
    tc = c.get("t_capture_s")
    if tc is None:
        tc = c["t_s"]
    tc = np.where(np.isfinite(tc), tc, c["t_s"])
    true = c.get("t_capture_true_s")
    return tc if true is None else np.where(np.isfinite(true), true, tc)


class _RefAt:
    """The reference position at any instant, from samples kept chunk by chunk.

    With the reference itself (``reference(t)``) the samples are its exact
    values at the rows' capture instants; without it, the logged
    ``x_ref_m``/``y_ref_m`` at ``t_s`` (the instant they hold at).  Other
    instants (the lag search) are interpolated linearly; outside the samples
    the value is NaN.  :meth:`feed` each chunk first; the last :attr:`CARRY`
    samples of the previous chunk are kept for instants just before the chunk.
    """

    CARRY = 64

    def __init__(self, reference: Any = None) -> None:
        self.reference = reference
        self._t = np.zeros(0)
        self._xy = np.zeros((0, 2))
        self.t, self.xy = self._t, self._xy

    def feed(self, c: dict[str, np.ndarray], tc: np.ndarray) -> None:
        if self.reference is not None:
            ts = tc
            new = np.array([self.reference(float(ti)).position for ti in tc]).reshape(-1, 2)
        else:
            ts = c["t_s"]
            new = np.stack([c["x_ref_m"], c["y_ref_m"]], axis=1)
        self.t = np.concatenate([self._t, ts])
        self.xy = np.concatenate([self._xy, new])
        self._t, self._xy = self.t[-self.CARRY:], self.xy[-self.CARRY:]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        known, xy = self.t, self.xy
        if len(known) == 0:
            return np.full((len(t), 2), np.nan)
        out = np.stack([np.interp(t, known, xy[:, i]) for i in range(2)], axis=1)
        out[(t < known[0]) | (t > known[-1])] = np.nan  # no extrapolation
        return out


def drift_watch(params: RigParams, drift: Any = True, vision: bool = True):
    """The camera drift watch of a run (None without vision or with ``drift`` False):
    ``drift`` True for the defaults or a ``ballplate.vision.drift.DriftConfig``."""
    if not vision or drift is False or drift is None:
        return None
    from ballplate.vision.drift import DriftConfig, DriftWatch

    return DriftWatch(params, drift if isinstance(drift, DriftConfig) else None)


def step_metrics(result: RunResult, start, target, settle_band: float = SETTLE_BAND,
                 period: float | None = None, reference: Any = None) -> dict[str, Any]:
    """The JSON row (mm, s, %) of a run, as defined in the module docstring.

    Every figure compares values at the same instant: the true position holds at
    the frame's true capture (``t_capture_true_s``, else ``t_capture_s``;
    ``ballplate.results`` column registry; :func:`_capture_times`),
    so the settling time is read at capture times and the tracking error
    compares it with the reference at that same capture time (``reference(t)``
    when given, else the logged ``x_ref_m``, which holds at delivery ``t_s``,
    interpolated to the capture instant).  Comparing the capture-time truth with
    the delivery-time reference row by row would add the latency's worth of
    path to the error (30 ms on a circle of 50 mm in 8 s is 1.2 mm).

    One pass over the result in chunks (``RunResult.chunks``): a run read from its
    log on disk is never loaded whole.  Every step figure is the same whatever
    the chunking; the tracking sums square errors chunk by chunk (round-off
    only, and a run of up to ``ballplate.results.CHUNK_ROWS`` rows is one chunk).

    Parameters
    ----------
    result : RunResult
    start, target : array_like
        Step start and target (trajectory centre), m.
    settle_band : float
        Settling band around the target, m.
    period : float, optional
        Trajectory period, s; given, the tracking figures are computed (after
        the first period) instead of the step figures.
    reference : callable, optional
        ``reference(t) -> RefPoint`` (t in run time, s), the exact reference.
    """
    target = np.asarray(target, float)
    start = np.asarray(start, float)
    t_end = float(result.tail(1, ["t_s"])["t_s"][-1])
    d = target - start
    length = float(np.linalg.norm(d))
    names = ["t_s", "x_m", "y_m", "x_meas_m", "y_meas_m"]
    names += [n for n in ("t_capture_s", "t_capture_true_s") if n in result]
    if period is not None and reference is None:
        names += ["x_ref_m", "y_ref_m"]
    ref_at = _RefAt(reference)
    last_true, last_meas = [], []
    settle: float | None = 0.0  # time the true position last entered the band
    inside_from_next = False  # the last row seen so far is outside the band
    peak = math.nan  # largest progress along the step direction, m
    sq_sum, sq_n, any_after, err_max = 0.0, 0, False, math.nan
    lag_sq = np.zeros(len(LAG_GRID))
    lag_n = np.zeros(len(LAG_GRID))
    for c in result.chunks(names):
        t = c["t_s"]
        tc = _capture_times(c)
        true = np.stack([c["x_m"], c["y_m"]], axis=1)
        meas = np.stack([c["x_meas_m"], c["y_meas_m"]], axis=1)
        last = t >= t_end - 1.0
        last_true.append(true[last])
        last_meas.append(meas[last])
        if period is None:
            outside = np.nonzero(~(np.linalg.norm(true - target, axis=1) <= settle_band))[0]
            if len(outside):
                inside_from_next = outside[-1] == len(t) - 1
                settle = None if inside_from_next else float(tc[outside[-1] + 1])
            elif inside_from_next:
                inside_from_next, settle = False, float(tc[0])
            if length > 0:
                s = (true - start) @ (d / length)
                if np.any(~np.isnan(s)):
                    peak = float(np.nanmax(s)) if math.isnan(peak) else max(
                        peak, float(np.nanmax(s)))
        else:
            ref_at.feed(c, tc)
            after = tc >= period
            any_after = any_after or bool(np.any(after))
            if not np.any(after):
                continue
            ta, xa = tc[after], true[after]
            err = np.linalg.norm(xa - ref_at(ta), axis=1)
            sq_sum += float(np.nansum(err ** 2))
            sq_n += int(np.count_nonzero(~np.isnan(err)))
            if np.any(np.isfinite(err)):
                m = float(np.nanmax(err))
                err_max = m if math.isnan(err_max) else max(err_max, m)
            for i, lag in enumerate(LAG_GRID):  # the ball at t against the reference at t - lag
                e2 = np.sum((xa - ref_at(ta - lag)) ** 2, axis=1)
                ok = np.isfinite(e2)
                lag_sq[i] += float(np.sum(e2[ok]))
                lag_n[i] += int(np.count_nonzero(ok))
    true_last = np.concatenate(last_true)
    meas_last = np.concatenate(last_meas)
    final = np.nanmean(true_last, axis=0)
    with np.errstate(all="ignore"):
        measured = np.nanmean(meas_last, axis=0) if np.any(np.isfinite(meas_last)) else (
            np.full(2, np.nan))
    row: dict[str, Any] = {
        "start_mm": _mm(start), "target_mm": _mm(target),
        "final_mm": _mm(final), "measured_mm": _mm(measured),
        "error_mm": _mm(np.abs(final - target)),
    }
    if period is None:
        over = max(0.0, peak - length) / length * 100.0 if length > 0 else 0.0
        row.update(settling_time_s=None if settle is None else round(settle, 4),
                   overshoot_pct=round(over, 3), tracking_rms_mm=None, tracking_max_mm=None,
                   tracking_lag_s=None)
    else:
        rms = math.sqrt(sq_sum / sq_n) if any_after and sq_n else math.nan
        lag = None
        if np.any(lag_n > 0):
            with np.errstate(all="ignore"):
                mean_sq = np.where(lag_n > 0, lag_sq / np.maximum(lag_n, 1), np.inf)
            best = int(np.argmin(mean_sq))
            lag = None if best in (0, len(LAG_GRID) - 1) else round(float(LAG_GRID[best]), 4)
        # None, not NaN, when nothing is left to measure (run shorter than one period, or the
        # ball gone): NaN is not JSON, and the CLI's --json output must parse
        row.update(settling_time_s=None, overshoot_pct=0.0,
                   tracking_rms_mm=round(units.m_to_mm(rms), 4) if math.isfinite(rms) else None,
                   tracking_max_mm=(round(units.m_to_mm(err_max), 4)
                                    if math.isfinite(err_max) else None),
                   tracking_lag_s=lag if math.isfinite(rms) else None)
    return row


def _mm(v) -> list[float]:
    return [round(float(units.m_to_mm(float(x))), 4) for x in v]


@dataclass(frozen=True)
class RunPlan:
    """A checked single run: what :func:`simulate` will run (SI)."""

    controller: str
    start: np.ndarray
    target: np.ndarray
    reference: Any
    period: float | None
    duration: float


def check_on_plate(ref: Any, params: RigParams, spec: str) -> None:
    """Check that a trajectory reference stays on the plate.

    Samples one period (after any ramp) of ``ref`` at 720 points and checks each
    coordinate against ``plate.half_width - ball.radius``, the limit
    :func:`plan_run` applies to the start and the target.

    Parameters
    ----------
    ref : Reference
        A periodic reference (``ref(t).position`` in m, ``ref.period`` in s).
    params : RigParams
        The rig (plate half width and ball radius, m).
    spec : str
        The trajectory as the user wrote it, for the message.

    Raises
    ------
    ExperimentError
        One line naming the trajectory, the farthest point it reaches (mm) and the limit.
    """
    period = trajectory_period(ref)
    if period is None:
        return
    hw = params.plate.half_width - params.ball.radius
    t0 = float(getattr(ref, "ramp_time", 0.0))
    pts = np.array([ref(t).position for t in np.linspace(t0, t0 + period, 721)])
    k = int(np.argmax(np.max(np.abs(pts), axis=1)))
    if np.max(np.abs(pts[k])) > hw:
        raise ExperimentError(
            f"trajectory '{spec}' reaches {units.m_to_mm(pts[k]).round(1).tolist()} mm, "
            f"off the plate (each coordinate within +-{units.m_to_mm(hw):.0f} mm); "
            "use a smaller R or move the centre (--target)")


_VIEW_SAMPLES = 721
"""Points per period at which a trajectory is checked (on the plate, in view, reachable)."""

REACH_MARGIN = 0.5
"""Fraction of the tilt limit a trajectory's feedforward may use (the rest is for feedback)."""


def view_margin(params: RigParams, pos, tilt_max: float | None = None) -> np.ndarray:
    """How far the ball's image stays inside the camera's frame, px (negative: outside).

    The ball centre at plate position ``pos`` is projected with the camera of
    ``params`` (``params.camera.matrix``, width, height) with the plate level
    and at every combination of 0 and +-``tilt_max`` on each axis; the ball's
    image radius (the outline ellipse's semi-major axis) must fit between the
    projected centre and each frame edge.

    Parameters
    ----------
    params : RigParams
        The rig (camera, plate, ball).
    pos : array_like
        (..., 2) ball positions, plate frame, m.
    tilt_max : float, optional
        Tilt limit, rad; default ``params.limits.tilt_command_max``.

    Returns
    -------
    numpy.ndarray
        (...) the smallest margin over the tilts, px.

    Examples
    --------
    >>> p = RigParams()
    >>> bool(view_margin(p, (0.0, 0.0)) > 100)   # the plate centre: well inside, px
    True
    >>> bool(view_margin(p, (0.1, -0.1)) < 0)    # a plate corner the eq. 10 camera misses
    True
    """
    from ballplate.vision.camera import Camera
    from ballplate.vision.localize import ball_centre_world

    cam = Camera.from_params(params)
    t = params.limits.tilt_command_max if tilt_max is None else float(tilt_max)
    pos = np.asarray(pos, float)
    rb = float(params.ball.radius)
    worst = np.full(pos.shape[:-1], np.inf)
    for a in (0.0, -t, t):
        for b in (0.0, -t, t):
            tilt = np.broadcast_to(np.array([a, b]), pos.shape)
            c = ball_centre_world(params, tilt, pos)
            uv = cam.project(c)
            # image radius: the semi-major axis of the outline ellipse (dual conic, normalised)
            Cs = cam.sphere_dual_conic(c, rb)
            Cs = Cs / Cs[..., 2:3, 2:3]
            ctr = Cs[..., :2, 2]
            S = ctr[..., :, None] * ctr[..., None, :] - Cs[..., :2, :2]
            r = np.sqrt(np.max(np.abs(np.linalg.eigvalsh(S)), axis=-1))
            m = np.minimum.reduce([uv[..., 0] - r, cam.width - uv[..., 0] - r,
                                   uv[..., 1] - r, cam.height - uv[..., 1] - r])
            worst = np.minimum(worst, np.where(np.isfinite(m), m, -np.inf))
    return worst


def _view_end(params: RigParams, p: np.ndarray, tilt_max: float | None) -> str:
    """Where the camera's view ends on the way from the plate centre to ``p`` (m), as text."""
    if not view_margin(params, np.zeros(2), tilt_max) >= 0:
        return "the view does not hold the plate centre either (check the camera calibration)"
    lo, hi = 0.0, 1.0  # fraction of p: in view at lo, out at hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if view_margin(params, mid * p, tilt_max) >= 0 else (lo, mid)
    return (f"in that direction the view ends at "
            f"{units.m_to_mm(lo * p).round(1).tolist()} mm")


def _tilt_text(params: RigParams, tilt_max: float | None) -> str:
    t = params.limits.tilt_command_max if tilt_max is None else tilt_max
    c = params.camera
    return (f"{c.width}x{c.height} px, plate level and tilted up to +-{units.rad_to_deg(t):.0f} "
            "deg, the whole ball in the frame")


def check_in_view(p, params: RigParams, what: str, tilt_max: float | None = None) -> None:
    """Check that a ball at ``p`` (plate frame, m) stays in the camera's view.

    See :func:`view_margin` for the test (level plate and the tilt limit, the
    ball's image radius inside the frame).

    Raises
    ------
    ExperimentError
        One line naming ``what`` (e.g. ``"--target"``), the point (mm) and where
        the view ends in its direction.
    """
    p = np.asarray(p, float)
    if view_margin(params, p, tilt_max) >= 0:
        return
    raise ExperimentError(
        f"{what} {units.m_to_mm(p).round(1).tolist()} mm is outside the camera's view "
        f"({_tilt_text(params, tilt_max)}); {_view_end(params, p, tilt_max)}")


def check_trajectory(ref: Any, params: RigParams, spec: str,
                     tilt_max: float | None = None) -> None:
    """Check that a trajectory can be run: on the plate, in view and within the tilt limit.

    :func:`check_on_plate`, then one period (721 points) in the camera's view
    (:func:`view_margin`), then its peak acceleration on each axis (e.g.
    ``4 pi^2 R / T^2`` for a circle) against :data:`REACH_MARGIN` of what the
    tilt limit gives, ``ball_gain * tilt_max`` (eq. 4, small angles).

    Parameters
    ----------
    ref : Reference
        A periodic reference (a step is not checked).
    params : RigParams
        The rig.
    spec : str
        The trajectory as the user wrote it, for the message.
    tilt_max : float, optional
        Tilt limit, rad; default ``params.limits.tilt_command_max``.

    Raises
    ------
    ExperimentError
        One line naming the trajectory, what it needs and the limit.

    Examples
    --------
    >>> p = RigParams()
    >>> check_trajectory(parse_trajectory("circle:50,8", (0.0, 0.0)), p, "circle:50,8")
    >>> check_trajectory(parse_trajectory("circle:100,0.5", (0.0, 0.0)), p, "circle:100,0.5")
    Traceback (most recent call last):
    ...
    ballplate.errors.ExperimentError: trajectory 'circle:100,0.5' needs 15.79 m/s^2, more than ...
    """
    from ballplate.model.linear import ball_gain

    period = trajectory_period(ref)
    if period is None:
        return
    check_on_plate(ref, params, spec)
    t0 = float(getattr(ref, "ramp_time", 0.0))
    pts = [ref(t) for t in np.linspace(t0, t0 + period, _VIEW_SAMPLES)]
    pos = np.array([q.position for q in pts])
    margin = view_margin(params, pos, tilt_max)
    if np.any(margin < 0):
        k = int(np.argmin(margin))
        raise ExperimentError(
            f"trajectory '{spec}' reaches {units.m_to_mm(pos[k]).round(1).tolist()} mm, "
            f"outside the camera's view ({_tilt_text(params, tilt_max)}); "
            f"{_view_end(params, pos[k], tilt_max)}; use a smaller R or move the centre "
            "(--target)")
    t = params.limits.tilt_command_max if tilt_max is None else float(tilt_max)
    peak = float(np.max(np.abs([q.acceleration for q in pts])))
    allowed = REACH_MARGIN * ball_gain(params) * t
    if peak > allowed:
        raise ExperimentError(
            f"trajectory '{spec}' needs {peak:.2f} m/s^2, more than the {allowed:.2f} m/s^2 "
            f"the tilt limit allows ({REACH_MARGIN:.0%} of ball_gain {ball_gain(params):.2f} "
            f"m/s^2/rad x {units.rad_to_deg(t):.0f} deg); use a smaller R or a longer T")


def plan_run(
    start: tuple[float, float],
    target: tuple[float, float],
    duration: float | None = None,
    controller: str = "default",
    trajectory: str | None = None,
    params: RigParams | None = None,
    smooth_time: float | None = None,
) -> RunPlan:
    """Check a run's inputs and build its reference (see :func:`simulate` for the arguments).

    The CLI calls it before it creates a run folder, so bad input leaves nothing behind.

    Raises
    ------
    ExperimentError
        For an unknown controller, positions off the plate, a bad trajectory or a
        bad duration; one line naming the field.
    """
    params = params or RigParams()
    try:
        name = resolve_name(controller)
    except RegistryError as exc:
        raise ExperimentError(str(exc)) from None
    start_a = np.asarray(start, float)
    target_a = np.asarray(target, float)
    hw = params.plate.half_width - params.ball.radius
    for label, p in (("start", start_a), ("target", target_a)):
        if p.shape != (2,) or not np.all(np.isfinite(p)) or np.any(np.abs(p) > hw):
            raise ExperimentError(
                f"{label} {units.m_to_mm(p).round(1).tolist()} mm is off the plate "
                f"(each coordinate within +-{units.m_to_mm(hw):.0f} mm)")
    for label, p in (("start", start_a), ("target", target_a)):
        check_in_view(p, params, label)
    period = None
    if trajectory:
        try:
            ref = parse_trajectory(trajectory, tuple(target_a))
        except ValueError as exc:
            raise ExperimentError(str(exc)) from None
        check_trajectory(ref, params, trajectory)
        period = trajectory_period(ref)
        if duration is None:
            duration = 2 * period + 1.0
    else:
        if smooth_time is None:  # the controller's own choice
            smooth_time = make_controller(name, params).step_smooth_time
        ref = Step(tuple(start_a), tuple(target_a), smooth_time=smooth_time)
        if duration is None:
            duration = 8.0
    if not (duration > 1.0 and math.isfinite(duration)):
        raise ExperimentError(f"duration {duration} s: must be more than 1 s")
    return RunPlan(name, start_a, target_a, ref, period, float(duration))


def simulate(
    start: tuple[float, float],
    target: tuple[float, float],
    duration: float | None = None,
    controller: str = "default",
    trajectory: str | None = None,
    seed: int = 0,
    params: RigParams | None = None,
    vision: bool = True,
    camera=None,
    recorder=None,
    smooth_time: float | None = None,
    progress=None,
    faults=(),
    drift: Any = True,
    scene=None,
    detector=None,
    truth: RigParams | None = None,
) -> RunOutcome:
    """One closed-loop run on the simulated rig.

    Parameters
    ----------
    start, target : tuple of float
        Initial ball position and target (or trajectory centre), m.
    duration : float, optional
        Run length, s.  Default: 8 s for a step; two periods plus 1 s for a
        trajectory.
    controller : str
        A registered controller (``ballplate.registry.controllers``): "pid",
        "lqr", "default", ...
    trajectory : str, optional
        ``"circle:R,T"``, ``"figure8:R,T"`` or ``"square:R,T"`` (R in mm, T in s),
        centred on ``target``; the ball starts at ``start``.
    seed : int
        Seeds the plant, the camera noise and the fast-path noise.
    params : RigParams, optional
        Default ``RigParams()``.
    vision : bool
        Render and detect (default) or the fast path.
    camera : ballplate.vision.camera.Camera, optional
        Camera model for localisation; default the simulated calibration's.
    smooth_time : float, optional
        Step smoothing, s; default the controller's own choice
        (``step_smooth_time``: 0 for the paper's PID, a minimum-jerk move for LQR).
    progress : callable, optional
        ``progress(t, duration)`` after every frame with the run time and the run
        length, s (a progress bar).
    faults : sequence of FaultSpec or str, optional
        Faults to inject (``docs/faults.md``); what became of each is in
        ``RunOutcome.faults``.
    drift : bool or DriftConfig
        The camera drift watch (:func:`run_closed_loop`).
    scene, detector
        As for :func:`run_closed_loop`.
    truth : RigParams, optional
        The true plant, when it differs from ``params`` (the belief; the rig file's
        ``[sim.truth]``); the calibration is then made on the true rig, as on a real one.

    Raises
    ------
    ExperimentError
        For positions off the plate, a bad trajectory or a bad duration.
    """
    params = params or RigParams()
    plan = plan_run(start, target, duration, controller, trajectory, params, smooth_time)
    name, start_a, target_a, ref = plan.controller, plan.start, plan.target, plan.reference
    period, duration = plan.period, plan.duration
    source = "given camera" if camera is not None else "fast path (no rendering)"
    if vision and camera is None:
        camera, source = calibrated_camera(truth or params, seed)
    result, rig = run_closed_loop(params, name, ref, start_a, duration, seed=seed,
                                  vision=vision, camera=camera, recorder=recorder,
                                  progress=progress, faults=faults, drift=drift, scene=scene,
                                  detector=detector, truth=truth)
    row = step_metrics(result, start_a, target_a, period=period, reference=ref)
    report = rig.faults.report() if rig.faults is not None else []
    return RunOutcome(result, row, start_a, target_a, name, rig.status, period, source,
                      faults=report)


def run_failure(result: RunResult, plant_status: str = "ok") -> str | None:
    """Why a finished run did not reach its goal, in one line, or None if it did.

    Parameters
    ----------
    result : RunResult
        A loop or session result (``status`` "ok", "lost", "source_ended" or
        "ball_not_found"; its
        ``status`` column holds the estimator's state per frame,
        ``ballplate.loop.STATUS_CODES``).
    plant_status : str
        The simulated plant's (or frame source's) status: ``"ok"`` or why it ended
        (``"ball_left_plate"``).

    Returns
    -------
    str or None
        ``"the ball left the plate at t = 2.34 s"``, ``"the camera source ended at
        t = ... s, before the end of the run"``, the ``ball_not_found`` alarm's message
        (``"the ball was not found in the first 2.00 s (...)"``), ``"the ball was never seen (N
        frames)"``, ``"the ball was lost at t = ... s and not found again"``; None
        when the run ended with the ball tracked.
    """
    from ballplate.loop import STATUS_CODES

    if len(result) == 0:
        return "no frame was processed"
    last = result.tail(1, ["t_s", "status"])
    t_end, code = float(last["t_s"][-1]), int(last["status"][-1])
    if plant_status not in ("ok", None, ""):
        what = "the ball left the plate" if plant_status == "ball_left_plate" else (
            f"the rig stopped ({plant_status})")
        return f"{what} at t = {t_end:.2f} s"
    if result.status == "source_ended":
        return f"the camera source ended at t = {t_end:.2f} s, before the end of the run"
    if result.status == "safe_stop":  # e.g. the drift watch: the camera was knocked
        why = result.meta.get("stop_reason") or result.message or "stopped safely"
        return f"{why} at t = {t_end:.2f} s"
    if result.status == "ball_not_found" or result.meta.get("loop_status") == "ball_not_found":
        said = [a["message"] for a in result.meta.get("alarms", [])
                if a.get("kind") == "ball_not_found"]
        return said[-1] if said else f"the ball was not found (t = {t_end:.2f} s)"
    if code == STATUS_CODES["init"]:
        return (f"the ball was never seen ({len(result)} frames; check that it is on the "
                "plate and in the camera's view)")
    if code == STATUS_CODES["lost"]:
        seen = result.read(["t_s", "status"])
        tracked = np.nonzero(seen["status"] != STATUS_CODES["lost"])[0]
        t_lost = float(seen["t_s"][tracked[-1] + 1]) if len(tracked) else float(seen["t_s"][0])
        return f"the ball was lost at t = {t_lost:.2f} s and not found again"
    return None


@dataclass
class Table2Result:
    """Table 2 reproduced: our rows beside the paper's."""

    controller: str
    rows: list[dict[str, Any]]
    paper: list[PaperRow]
    runs: list[RunOutcome] = field(default_factory=list)
    camera_source: str = ""

    def to_json(self) -> dict[str, Any]:
        """The CLI's JSON object: ``{"controller": str, "rows": [...]}``."""
        return {"controller": self.controller, "rows": self.rows}

    def text(self) -> str:
        """Human-readable table beside the paper's Table 2."""
        lines = [
            f"Table 2 reproduced, controller '{self.controller}' (camera: {self.camera_source})",
            f"{'target mm':>14} | {'paper reached':>16} {'paper err':>12} | "
            f"{'reached':>16} {'err X':>6} {'err Y':>6} {'settle s':>8} {'over %':>6}",
        ]
        for r, p in zip(self.rows, self.paper[: len(self.rows)], strict=True):
            st = "-" if r["settling_time_s"] is None else f"{r['settling_time_s']:.2f}"
            lines.append(
                f"{_pair(r['target_mm'], 0):>14} | {_pair(p.actual, 2):>16} "
                f"{_pair(p.error, 2):>12} | {_pair(r['final_mm'], 2):>16} "
                f"{r['error_mm'][0]:6.2f} {r['error_mm'][1]:6.2f} {st:>8} "
                f"{r['overshoot_pct']:6.1f}")
        return "\n".join(lines)


def _pair(v, nd) -> str:
    return f"({v[0]:.{nd}f},{v[1]:.{nd}f})"


def table2(
    controller: str = "default",
    seed: int = 0,
    params: RigParams | None = None,
    duration: float = 8.0,
    vision: bool = True,
    out_dir: str | Path | None = None,
    progress=None,
    scene=None,
    detector=None,
    truth: RigParams | None = None,
    config: dict[str, Any] | None = None,
) -> Table2Result:
    """Run the paper's three positioning experiments (Table 2) camera in the loop.

    Every controller runs on the same rig and seeds.  With ``out_dir`` each run
    is recorded (``run1``..``run3``) and the Fig. 6-style figure is written.
    ``progress(t, total)`` is called after every frame with the simulated time
    of the runs so far and that of all three (``3 duration``), s.  Ctrl-C
    (``KeyboardInterrupt``) raises :class:`Stopped` with the rows completed
    (their figure written first when ``out_dir`` is given).  ``scene`` and
    ``detector``: as for :func:`run_closed_loop` (with a scene's lens distortion,
    localisation uses the scene's camera, as a calibration that models the lens
    would give).  ``truth``: the true plant when it differs from ``params`` (the
    belief), as for :func:`simulate`; ``config``: each run folder's ``config.toml``.

    Examples
    --------
    The fast path (no rendering) with runs of 2 s, beside the paper's rows:

    >>> res = table2(vision=False, duration=2.0)
    >>> res.controller, res.camera_source   # "default" is the LQR controller
    ('lqr', 'fast path')
    >>> [row["target_mm"] for row in res.rows]   # the paper's three targets, mm
    [[50.0, 50.0], [40.0, -20.0], [-20.0, 30.0]]
    >>> all(max(row["error_mm"]) < 1.0 for row in res.rows)   # final error per axis, mm
    True
    >>> res.paper[0].target, res.paper[0].error   # the paper's first row, mm
    ((50.0, 50.0), (0.79, 0.93))
    >>> print(res.text().splitlines()[2])   # doctest: +ELLIPSIS
           (50,50) |    (49.21,50.93)  (0.79,0.93) | ...
    """
    params = params or RigParams()
    paper = load_table2()
    camera, source = calibrated_camera(truth or params, seed) if vision else (None, "fast path")
    if vision and scene is not None and scene.distortion:
        camera, source = scene.camera(params), "the scene's camera (lens distortion)"
    name = resolve_name(controller)
    for pr in paper:  # every row on the plate and in view before anything runs
        plan_run(units.mm_to_m(np.array(pr.start)), units.mm_to_m(np.array(pr.target)),
                 duration, name, None, params, smooth_time=0.0)
    rows, runs = [], []
    res = Table2Result(name, rows, paper, runs, source)
    try:
        for i, pr in enumerate(paper, start=1):
            recorder = None
            if out_dir is not None:
                recorder = make_recorder(Path(out_dir) / f"run{i}", name=f"table2-{i}",
                                         config=config)
            with closed_on_error(recorder):
                run = simulate(units.mm_to_m(np.array(pr.start)),
                               units.mm_to_m(np.array(pr.target)),
                               duration=duration, controller=name, seed=seed, params=params,
                               vision=vision, camera=camera, recorder=recorder,
                               scene=scene, detector=detector, truth=truth,
                               progress=None if progress is None else (
                                   lambda t, _d, off=(i - 1) * duration: progress(
                                       off + t, len(paper) * duration)))
            if recorder is not None:
                close_recorder(recorder, {"controller": name, "rows": [run.row]})
            rows.append(run.row)
            runs.append(run)
    except KeyboardInterrupt:  # Ctrl-C: the rows completed, and their figure, are kept
        if out_dir is not None and runs:
            _fig6(runs, Path(out_dir) / "fig6.png", name)
        raise Stopped(res) from None
    if out_dir is not None:
        _fig6(runs, Path(out_dir) / "fig6.png", name)
    return res


def _fig6(runs: list[RunOutcome], path: Path, name: str) -> None:
    """Write the Fig. 6-style figure of the Table 2 ``runs`` to ``path``."""
    from ballplate.plots import plot_positioning

    plot_positioning(runs, path, title=f"Table 2 runs, controller '{name}' (cf. paper Fig. 6)")


COMPARE_TRAJECTORIES = ("circle:50,8", "figure8:40,8", "square:40,8")
"""The trajectories of :func:`compare` (R in mm, T in s), centred on the plate."""

COMPARE_METRICS = (
    ("table2_error_mm", "Table 2 worst final error", "mm"),
    ("table2_settling_s", "Table 2 worst settling, 2 mm band", "s"),
    ("table2_overshoot_pct", "Table 2 worst overshoot", "%"),
) + tuple(
    (f"{spec.split(':')[0]}_{what}", f"{spec} tracking {label}", unit)
    for spec in COMPARE_TRAJECTORIES
    for what, label, unit in (("rms_mm", "RMS", "mm"), ("max_mm", "max", "mm"),
                              ("lag_s", "lag", "s"))
)
"""``(key, label, unit)`` of every figure of the comparison table."""


@dataclass
class CompareResult:
    """PID, LQR, MPC (or any registered controllers) on the same seeds and moves.

    Attributes
    ----------
    controllers : list of str
    seeds : list of int
    runs : dict
        ``{controller: [per-seed {metric: value}]}``, the figures of every seed
        (:data:`COMPARE_METRICS`; None where a run had nothing to measure).
    failures : list of str
        One line per run that did not reach its goal (ball lost, left the plate).
    """

    controllers: list[str]
    seeds: list[int]
    runs: dict[str, list[dict[str, Any]]]
    failures: list[str] = field(default_factory=list)

    def median(self, controller: str, key: str) -> float | None:
        """Median over the seeds of one figure (None if no seed has it)."""
        vals = [r[key] for r in self.runs[controller] if r.get(key) is not None]
        return float(np.median(vals)) if vals else None

    def to_json(self) -> dict[str, Any]:
        """``{"controllers", "seeds", "median": {controller: {metric: v}}, "runs", "failures"}``."""
        return {"controllers": self.controllers, "seeds": self.seeds,
                "median": {c: {k: self.median(c, k) for k, _, _ in COMPARE_METRICS}
                           for c in self.controllers},
                "runs": self.runs, "failures": self.failures}

    def text(self) -> str:
        """The comparison table: one row per figure, one column per controller (medians)."""
        w = max(len(label) + len(unit) + 3 for _, label, unit in COMPARE_METRICS)
        cw = [max(10, len(c) + 2) for c in self.controllers]  # column widths
        head = f"{'median over seeds ' + ','.join(map(str, self.seeds)):<{w}}"
        lines = [head + "".join(f"{c:>{n}}" for c, n in zip(self.controllers, cw, strict=True))]
        for key, label, unit in COMPARE_METRICS:
            cells = []
            for c, n in zip(self.controllers, cw, strict=True):
                v = self.median(c, key)
                if v is None:
                    cells.append(f"{'-':>{n}}")
                elif key.endswith("lag_s"):
                    cells.append(f"{units.s_to_ms(v):>{n - 2}.0f}ms")
                else:
                    cells.append(f"{v:>{n}.3f}")
            lines.append(f"{label + ' (' + unit + ')':<{w}}" + "".join(cells))
        return "\n".join(lines)


def compare(
    controllers: list[str] | tuple[str, ...] = ("pid", "lqr", "mpc"),
    seeds: list[int] | tuple[int, ...] = (0,),
    params: RigParams | None = None,
    vision: bool = True,
    out_dir: str | Path | None = None,
    progress=None,
    truth: RigParams | None = None,
) -> CompareResult:
    """Run every controller on the same rig, seeds and moves: Table 2 and the trajectories.

    Each controller runs the paper's Table 2 (:func:`table2`) and the trajectories of
    :data:`COMPARE_TRAJECTORIES` (:func:`simulate`, two periods plus 1 s), camera in
    the loop unless ``vision=False``, on ``params`` (default ``RigParams()``) with
    the same seeds; the figures are time-aligned (:func:`step_metrics`).  With
    ``out_dir`` every run is recorded (``<controller>/seed<k>/...``) and
    ``compare.png`` draws the trajectories' paths and the figures side by side.
    ``progress(done, total)`` after every run.  ``truth``: the true plant when it
    differs from ``params`` (the belief), as for :func:`simulate`.

    Examples
    --------
    >>> res = compare(["pid", "lqr"], seeds=[0], vision=False)   # the fast path
    >>> res.controllers, len(res.runs["lqr"])
    (['pid', 'lqr'], 1)
    >>> res.median("lqr", "circle_rms_mm") < res.median("pid", "circle_rms_mm")   # mm
    True
    """
    params = params or RigParams()
    names = [resolve_name(c) for c in controllers]
    out = Path(out_dir) if out_dir is not None else None
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    failures: list[str] = []
    paths: dict[str, Any] = {}
    total = len(names) * len(seeds) * (1 + len(COMPARE_TRAJECTORIES))
    done = 0
    for name in names:
        for seed in seeds:
            base = None if out is None else out / name / f"seed{seed}"
            t2 = table2(name, seed=seed, params=params, vision=vision, truth=truth,
                        out_dir=None if base is None else base / "table2")
            fig: dict[str, Any] = {
                "table2_error_mm": max(max(r["error_mm"]) for r in t2.rows),
                "table2_settling_s": (None if any(r["settling_time_s"] is None for r in t2.rows)
                                      else max(r["settling_time_s"] for r in t2.rows)),
                "table2_overshoot_pct": max(r["overshoot_pct"] for r in t2.rows),
            }
            for run in t2.runs:
                why = run_failure(run.result, run.plant_status)
                if why is not None:
                    failures.append(f"{name} seed {seed} Table 2 to {_mm(run.target)} mm: {why}")
            done += 1
            if progress is not None:
                progress(done, total)
            for spec in COMPARE_TRAJECTORIES:
                key = spec.split(":")[0]
                rec = None if base is None else make_recorder(base / key, name=key)
                with closed_on_error(rec):
                    run = simulate((0.0, 0.0), (0.0, 0.0), controller=name, trajectory=spec,
                                   seed=seed, params=params, vision=vision, recorder=rec,
                                   truth=truth)
                if rec is not None:
                    close_recorder(rec, {"controller": name, "rows": [run.row]})
                fig[f"{key}_rms_mm"] = run.row["tracking_rms_mm"]
                fig[f"{key}_max_mm"] = run.row["tracking_max_mm"]
                fig[f"{key}_lag_s"] = run.row["tracking_lag_s"]
                why = run_failure(run.result, run.plant_status)
                if why is not None:
                    failures.append(f"{name} seed {seed} {spec}: {why}")
                if seed == seeds[0]:
                    paths[(name, key)] = run.result.xy()
                done += 1
                if progress is not None:
                    progress(done, total)
            runs[name].append(fig)
    res = CompareResult(names, list(seeds), runs, failures)
    if out is not None:
        from ballplate.plots import plot_comparison

        plot_comparison(res, paths, out / "compare.png")
    return res


def make_recorder(out_dir: str | Path, name: str = "run", config: dict[str, Any] | None = None):
    """A run-folder recorder (``ballplate.rig.record.RunRecorder``); ``config``, if given, is
    written to the folder's ``config.toml`` (SI units)."""
    from ballplate.rig.record import RunRecorder

    return RunRecorder(out_dir, name=name, config=config)


class Stopped(KeyboardInterrupt):
    """Ctrl-C (SIGINT) during an experiment; ``partial`` holds what was completed.

    A ``KeyboardInterrupt``, so code that does not know it still sees an interrupt.
    """

    def __init__(self, partial: Any = None) -> None:
        super().__init__("stopped by SIGINT")
        self.partial = partial


STOPPED_SUMMARY = {"status": "stopped", "message": "stopped by SIGINT", "exit_code": 0}


@contextlib.contextmanager
def closed_on_error(recorder):
    """Context: if the body raises, close ``recorder`` (if any) with a summary that says why.

    Ctrl-C (``KeyboardInterrupt``): ``status`` "stopped", ``exit_code`` 0; a
    file that could not be written or another error: ``status`` "error",
    ``exit_code`` 1 and the one-line ``message``.  The run folder then holds
    the log so far and a summary that says it ended early.
    """
    try:
        yield recorder
    except KeyboardInterrupt:
        if recorder is not None:
            recorder.close(dict(STOPPED_SUMMARY))
        raise
    except BaseException as exc:
        if recorder is not None:
            recorder.close({"status": "error", "error": "run aborted",
                            "message": str(exc) or type(exc).__name__, "exit_code": 1})
        raise


def close_recorder(recorder, summary: dict[str, Any]) -> None:
    """Close a run folder and make sure its summary.json holds ``summary`` exactly.

    RunRecorder drops None values when it writes; the JSON contract keeps them
    as null, so the summary is merged back in after closing.
    """
    import json

    from ballplate.rig.record import json_safe

    recorder.close(summary)
    path = getattr(recorder, "path", None)
    if path is None:
        return
    f = Path(path) / "summary.json"
    errors = getattr(recorder, "write_errors", [])
    if errors:  # the disk is full or read-only: the first file that could not be written
        raise RecordWriteError(errors[0])
    merged = json.loads(f.read_text()) if f.exists() else {}
    merged.update(summary)
    try:
        f.write_text(json.dumps(json_safe(merged), indent=2, sort_keys=True,
                                allow_nan=False) + "\n")
    except OSError as exc:
        raise RecordWriteError(f"{f}: cannot write ({exc.strerror or exc})") from None


__all__ = [
    "SETTLE_BAND",
    "STOPPED_SUMMARY",
    "ExperimentError",
    "PaperRow",
    "RunOutcome",
    "RunPlan",
    "Stopped",
    "Table2Result",
    "calibrated_camera",
    "check_in_view",
    "check_on_plate",
    "check_trajectory",
    "load_table2",
    "close_recorder",
    "closed_on_error",
    "make_recorder",
    "plan_run",
    "drift_watch",
    "run_closed_loop",
    "run_failure",
    "simulate",
    "step_metrics",
    "table2",
    "view_margin",
]
