"""Camera calibration on a rig, simulated or real, through its backends (issue 10).

:func:`calibrate_rig` drives the procedure with the rig's own frame source and
actuator (``ballplate.interfaces``), the same ones a run uses:

1. for each pose of a tilt grid (default 3 x 3 over +-9 deg, the paper's three
   tilts and more) the plate is commanded to the tilt and held until the
   encoders read it steady;
2. a few whole frames are captured; in each the plate's 9 markers are found at
   sub-pixel accuracy (:func:`ballplate.vision.targets.find_targets`) near
   where the starting camera puts them, and the marker centres are averaged;
3. each marker's world point is computed from the *encoder* tilt (eq. 11), as
   every later localisation will be: the rig's errors (whole encoder counts,
   backlash, the level offset the encoders cannot see, detection noise) are
   in the data, not hidden;
4. the robust DLT (:func:`ballplate.vision.calibrate.calibrate`, eq. 7-9) fits
   M, and its covariance gives the 1-sigma localisation map
   (:mod:`ballplate.vision.uncertainty`);
5. with 6 poses or more a full pinhole model with lens distortion
   (:mod:`ballplate.vision.pinhole`, ``cv2.calibrateCamera``) is fitted too,
   and the model that predicts held-out poses better is kept.

On the simulator the ball is taken off the plate first
(``SimulatedRig.remove_ball``); on a real rig the user does it.

:func:`check_calibration` verifies a stored calibration on the current camera:
markers found at a few tilts, residuals against where the calibration puts
them, and the millimetres on the plate they imply.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballplate.errors import CalibrationError

__all__ = ["CalibrationCheck", "RigCalibration", "calibrate_rig", "check_calibration",
           "encoder_tilt", "localisation_error", "tilt_grid"]

POSE_TILT = math.radians(9.0)
"""Largest tilt of the default pose grid, rad (assumption: inside the 10 deg command limit
with room for the inner loop's overshoot)."""
MODEL_CHOICE_POSES = 6
"""Poses from which the full pinhole model with distortion is also fitted and the two
models are compared by leave-one-pose-out error (assumption: with fewer, each held-out fit
has too few poses to pin the 9 + 6 parameters of K, distortion and pose)."""
SETTLE_TOL = 1.0e-3
"""rad: the encoders must read within this of the pose, and move less than a tenth of it
between frames, for :data:`SETTLE_FRAMES` frames for the plate to count as settled
(assumption: 0.06 deg, a few counts)."""
SETTLE_FRAMES = 5
"""Frames the plate must hold a pose, in the tolerance band, to count as settled."""
HUNT_WAIT = 1.0
"""s at a pose after which a plate that hunts about it also counts as settled: in the band
for :data:`SETTLE_FRAMES` frames with a net change of at most a quarter of
:data:`SETTLE_TOL` over them.  An inner loop with a motor dead zone and backlash can hold
a pose in a limit cycle of one or two encoder counts (0.29 mrad of plate tilt each on the
default rig; seen on ``random_truth(5)``), which never passes the frame-to-frame test.
A still plate is the better pose, so it is waited for first (assumption: 1 s is about
three times the inner loop's settling at a 9 deg step)."""


def tilt_grid(n: int = 3, tilt_max: float = POSE_TILT) -> np.ndarray:
    """Poses (n^2, 2), rad: an ``n x n`` grid of (alpha, beta) over +-``tilt_max``, level first.

    Examples
    --------
    >>> np.degrees(tilt_grid(3)).round(1)[:3]
    array([[ 0.,  0.],
           [-9., -9.],
           [-9.,  0.]])
    """
    t = np.linspace(-tilt_max, tilt_max, n)
    g = np.stack(np.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
    level = np.all(np.abs(g) < 1e-12, axis=1)
    return np.vstack([g[level], g[~level]]) if level.any() else g


def encoder_tilt(params, tilt: np.ndarray) -> np.ndarray:
    """What the encoders read, rad, when the plate is truly at ``tilt`` (..., 2): the level
    offset removed (they cannot see it) and whole counts (with quantisation on)."""
    from ballplate.model.dynamics import crank_from_tilt, tilt_from_crank

    imp = params.imperfections
    crank = crank_from_tilt(params, np.asarray(tilt, float) - np.asarray(imp.level_offset))
    if imp.encoder_quantisation:
        r = params.encoder.resolution
        crank = np.round(crank / r) * r
    return tilt_from_crank(params, crank)


@dataclass
class RigCalibration:
    """Result of :func:`calibrate_rig`.

    Attributes
    ----------
    result : ballplate.vision.calibrate.CalibrationResult
        The robust DLT fit (M in m, per-row residuals, significance, sigma).
    points : ballplate.vision.calibrate.PointSet
        The marker observations fitted: pixels, world points (m), labels ``"x+ @3"``.
    tilts : numpy.ndarray
        (k, 2) encoder tilt at each pose, rad.
    frames : int
        Frames averaged per pose.
    uncertainty : ballplate.vision.uncertainty.UncertaintyMap
        1-sigma localisation error over the plate from the DLT fit's covariance.
    cov : numpy.ndarray
        (11, 11) covariance of M's free entries (m34 = 1, acting on m).
    choice : ballplate.vision.pinhole.ModelChoice or None
        Held-out error of the DLT and of the full pinhole model with distortion
        (leave one pose out; with 6 poses or more), and the one chosen.
    pinhole : ballplate.vision.pinhole.PinholeFit or None
        The full model fitted on every kept row, when it was chosen.
    """

    result: Any
    points: Any
    tilts: np.ndarray
    frames: int
    uncertainty: Any
    cov: np.ndarray
    meta: dict = field(default_factory=dict)
    choice: Any = None
    pinhole: Any = None

    @property
    def model(self) -> str:
        """``"dlt"`` or ``"pinhole"`` (with lens distortion): the model chosen."""
        return "pinhole" if self.pinhole is not None else "dlt"

    @property
    def camera(self):
        """The calibrated :class:`ballplate.vision.camera.Camera` (the model chosen)."""
        from ballplate.vision.camera import Camera

        if self.pinhole is not None:
            return self.pinhole.camera
        return Camera(self.result.M, *self.meta.get("size", (640, 480)))

    def to_dict(self) -> dict:
        """The fit's dict (M in mm, residuals, significance, sigma) plus the procedure, the
        model chosen (``"model"``, ``"held_out_px"``; ``"K"`` and ``"dist"`` for the
        pinhole model, whose ``"M"`` then is ``K [R | t]`` in mm) and the uncertainty
        (``"uncertainty": {"rms_mm", "worst_mm", ...}``)."""
        from ballplate import units

        d = self.result.to_dict()
        d.update(labels=list(self.result.labels), threshold_px=self.result.threshold_px,
                 poses=len(self.tilts), frames_per_pose=self.frames,
                 tilts_deg=np.degrees(self.tilts).tolist(),
                 uncertainty=self.uncertainty.to_dict(), model=self.model,
                 held_out_px=None if self.choice is None else self.choice.held_out_px)
        if self.pinhole is not None:
            d.update(M=units.projection_m_to_mm(self.pinhole.camera.M).tolist(),
                     K=self.pinhole.K.tolist(), dist=self.pinhole.dist.tolist())
        return d


def _settle(source, actuator, tilt: np.ndarray, timeout: float, small_roi) -> Any:
    """Command ``tilt`` every frame until the encoders hold it; the last frame read."""
    frame, t0, prev, still, held = None, None, None, 0, []
    while True:
        actuator.command_tilt(tilt)  # every frame: it also keeps a board's watchdog fed
        frame = source.read(small_roi)
        if frame is None:
            raise CalibrationError("calibration: the camera stopped sending frames")
        t0 = frame.t_capture if t0 is None else t0
        m = np.asarray(actuator.measured_tilt(), float)
        inside = np.abs(m - tilt).max() <= SETTLE_TOL
        moving = prev is not None and np.abs(m - prev).max() > SETTLE_TOL / 10
        still = still + 1 if inside and not moving else 0
        held = held[1 - SETTLE_FRAMES:] + [m] if inside else []
        prev = m
        if still >= SETTLE_FRAMES:
            return frame
        if (frame.t_capture - t0 > HUNT_WAIT and len(held) == SETTLE_FRAMES
                and np.abs(held[-1] - held[0]).max() <= SETTLE_TOL / 4):
            return frame
        if frame.t_capture - t0 > timeout:
            raise CalibrationError(
                f"calibration: the plate did not settle at tilt "
                f"{np.degrees(tilt).round(2).tolist()} deg within {timeout:.1f} s (encoders "
                f"read {np.degrees(m).round(2).tolist()} deg); check the board and the axes")


def calibrate_rig(source, actuator, params, camera, *, tilts: np.ndarray | None = None,
                  frames: int = 4, settle_timeout: float = 3.0, robust: bool = True,
                  threshold_px: float | None = None,
                  progress: Callable[[int, int], None] | None = None) -> RigCalibration:
    """Calibrate the camera of a rig through its frame source and actuator.

    Parameters
    ----------
    source : FrameSource
        Whole frames on ``read(None)``; a source with ``remove_ball`` (the
        simulator) has its ball taken off the plate first.
    actuator : Actuator
        ``command_tilt``, ``measured_tilt`` (the encoders), ``level``.
    params : RigParams
        Plate geometry (eq. 11), the sensor size.
    camera : Camera
        Where to look for the markers: a rough camera (the rig file's stored
        calibration, or eq. 10), within ~20 px.
    tilts : array_like, optional
        (k, 2) poses, rad (default :func:`tilt_grid`: 3 x 3 over +-9 deg).
    frames : int
        Frames averaged per pose.
    settle_timeout : float
        Longest wait for the plate at a pose, s of rig time.
    robust, threshold_px
        Passed to :func:`ballplate.vision.calibrate.calibrate`.
    progress : callable, optional
        ``progress(pose, n_poses)`` after each pose.

    Raises
    ------
    CalibrationError
        The plate does not settle, frames stop, fewer than 6 markers in all,
        or the fit fails (one line).

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.rig.simulated import SimulatedRig
    >>> p = RigParams()
    >>> rig = SimulatedRig(p, seed=0)
    >>> cal = calibrate_rig(rig, rig, p, rig.camera)   # 9 poses, 4 frames each
    >>> len(cal.tilts), int(cal.result.inliers.sum()) >= 75, cal.result.rms_px < 0.1   # px
    (9, True, True)
    >>> bool(cal.uncertainty.worst_mm < 0.05)   # 1-sigma localisation error, mm
    True
    """
    from ballplate.interfaces import CAP_ROI, capabilities
    from ballplate.vision.calibrate import PointSet, calibrate
    from ballplate.vision.drift import marker_world
    from ballplate.vision.render import MARKER_LABELS
    from ballplate.vision.targets import find_targets
    from ballplate.vision.uncertainty import dlt_covariance, uncertainty_map

    poses = tilt_grid() if tilts is None else np.asarray(tilts, float).reshape(-1, 2)
    remove = getattr(source, "remove_ball", None)
    if callable(remove):
        remove()
    small = (0, 0, 8, 8) if CAP_ROI in capabilities(source) else None
    uv_all, XYZ_all, labels, enc, pose_of = [], [], [], [], []
    try:
        for k, tilt in enumerate(poses):
            _settle(source, actuator, tilt, settle_timeout, small)
            seen, tilts_read = [], []
            for _ in range(int(frames)):
                actuator.command_tilt(tilt)
                frame = source.read(None)
                if frame is None:
                    raise CalibrationError("calibration: the camera stopped sending frames")
                m = np.asarray(actuator.measured_tilt(), float)
                seen.append(find_targets(frame.image, camera, params, m).uv)
                tilts_read.append(m)
            m = np.mean(tilts_read, axis=0)
            S = np.array(seen)  # (frames, 9, 2); a marker counts when found in every frame
            ok = np.all(np.isfinite(S), axis=(0, 2))
            uv = np.where(ok[:, None], S.mean(axis=0) if ok.any() else np.nan, np.nan)
            W = marker_world(params, m)
            for i in range(len(W)):
                if np.all(np.isfinite(uv[i])):
                    uv_all.append(uv[i])
                    XYZ_all.append(W[i])
                    labels.append(f"{MARKER_LABELS[i]} @{k + 1}")
                    pose_of.append(k)
            enc.append(m)
            if progress is not None:
                progress(k + 1, len(poses))
    finally:
        actuator.level()
    if len(uv_all) < 6:
        raise CalibrationError(f"calibration: {len(uv_all)} markers found over {len(poses)} "
                               "poses; check the camera and the starting calibration")
    uv_a, XYZ_a = np.array(uv_all), np.array(XYZ_all)
    res = calibrate(uv_a, XYZ_a, robust=robust, threshold_px=threshold_px, labels=labels,
                    source="the rig's markers")
    inl = res.inliers
    # the noise of the averaged pixels, with the encoder counts' share, as the fit saw it
    cov = dlt_covariance(res.M, XYZ_a[inl], res.sigma_px)
    size = (int(params.camera.width), int(params.camera.height))
    umap = uncertainty_map(res.M, cov, params, width=size[0], height=size[1])
    choice = fit = None
    if len(poses) >= MODEL_CHOICE_POSES:  # enough poses: the full model, by held-out error
        from ballplate.vision.calibrate import dlt
        from ballplate.vision.camera import Camera
        from ballplate.vision.pinhole import choose_model, fit_pinhole

        pose_a = np.array(pose_of)
        choice = choose_model(uv_a[inl], XYZ_a[inl], pose_a[inl], dlt)
        if choice.chosen == "pinhole":
            fit = fit_pinhole(uv_a[inl], XYZ_a[inl], Camera(res.M, *size))
    return RigCalibration(res, PointSet(uv_a, XYZ_a, labels, source="the rig's markers"),
                          np.array(enc), int(frames), umap, cov, {"size": size}, choice, fit)


def localisation_error(camera, params, true_camera, n_pos: int = 7, n_tilt: int = 5,
                       tilt_max: float = math.radians(10.0), extent: float = 0.12):
    """Localisation error (RMS, max, mm) of ``camera`` on a rig whose real camera is
    ``true_camera``: balls on an ``n_pos^2`` grid over +-``extent`` at ``n_tilt^2`` true tilts
    up to +-``tilt_max``, imaged exactly by the true camera, located with ``camera`` at the
    tilt the encoders read (:func:`encoder_tilt`).  Balls outside the image are skipped."""
    from ballplate.vision.calibrate import evaluation_grid
    from ballplate.vision.localize import ball_centre_world, locate_ball

    pos, tilt = evaluation_grid(n_pos, n_tilt, tilt_max, extent)
    B = ball_centre_world(params, tilt, pos)
    e = true_camera.sphere_image_centre(B, float(params.ball.radius))
    inside = (e[:, 0] >= 0) & (e[:, 0] <= true_camera.width - 1) & (e[:, 1] >= 0) & (
        e[:, 1] <= true_camera.height - 1)
    loc = locate_ball(camera, e[inside], encoder_tilt(params, tilt[inside]), params)
    err = np.linalg.norm(loc - pos[inside], axis=1) * 1e3
    return float(np.sqrt(np.mean(err**2))), float(err.max())


@dataclass
class CalibrationCheck:
    """Result of :func:`check_calibration`: per-marker residuals and what they imply."""

    residuals_px: np.ndarray
    labels: list
    rms_px: float
    max_px: float
    rms_mm: float
    max_mm: float
    found: int
    expected: int

    def to_dict(self) -> dict:
        return {"residuals_px": [float(r) for r in self.residuals_px], "labels": self.labels,
                "rms_px": self.rms_px, "max_px": self.max_px, "rms_mm": self.rms_mm,
                "max_mm": self.max_mm, "found": self.found, "expected": self.expected}


def check_calibration(source, actuator, params, camera, *, tilts: np.ndarray | None = None,
                      frames: int = 2, search_px: float = 40.0,
                      settle_timeout: float = 3.0) -> CalibrationCheck:
    """Verify ``camera`` (a stored calibration) on the rig's current camera.

    At each pose (default: level and the four +-9 deg corners) the markers are
    found near where ``camera`` puts them (within ``search_px``) and their
    distances from there are the residuals, px; a residual converts to mm on
    the plate by the local scale of ``camera`` (mm per px at the plate centre).
    """
    from ballplate.interfaces import CAP_ROI, capabilities
    from ballplate.vision.render import MARKER_LABELS
    from ballplate.vision.targets import find_targets

    poses = (tilt_grid()[[0, 1, 3, 5, 7]] if tilts is None
             else np.asarray(tilts, float).reshape(-1, 2))
    remove = getattr(source, "remove_ball", None)
    if callable(remove):
        remove()
    small = (0, 0, 8, 8) if CAP_ROI in capabilities(source) else None
    res, labels = [], []
    try:
        for k, tilt in enumerate(poses):
            _settle(source, actuator, tilt, settle_timeout, small)
            for _ in range(int(frames)):
                actuator.command_tilt(tilt)
                frame = source.read(None)
                if frame is None:
                    raise CalibrationError("calibration check: the camera stopped sending "
                                           "frames")
                view = find_targets(frame.image, camera, params,
                                    np.asarray(actuator.measured_tilt(), float),
                                    search_px=search_px)
                d = np.hypot(*(view.uv - view.expected).T)
                res += d.tolist()
                labels += [f"{MARKER_LABELS[i]} @{k + 1}" for i in range(len(d))]
    finally:
        actuator.level()
    r = np.array(res)
    ok = np.isfinite(r)
    uv = camera.project(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]))
    mm_per_px = 10.0 / float(np.linalg.norm(uv[1] - uv[0]))
    rms = float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else math.inf
    mx = float(r[ok].max()) if ok.any() else math.inf
    return CalibrationCheck(r, labels, rms, mx, rms * mm_per_px, mx * mm_per_px,
                            int(ok.sum()), len(r))
