"""Ball and marker detection in grey camera frames (OpenCV).

:class:`BallDetector` finds the bright ball:

* **window mode** (``predicted_uv`` given): only a small window around the
  prediction is examined -- an Otsu threshold, the largest outline
  (``cv2.findContours``), size and shape checks, then a sub-pixel centre from
  soft-thresholded intensity moments (edge pixels weigh by their coverage, so
  the centre is that of the anti-aliased silhouette, i.e. of the ellipse);
* **full-frame mode**: a 4x sub-sampled copy of the frame is thresholded
  half-way between its mean and its maximum, blobs are found with
  ``cv2.connectedComponentsWithStats`` and the best-sized candidates are
  refined in window mode at full resolution.

When the outline is not a clean ellipse -- the ball is partly occluded or cut by
the image border -- the centre comes from a robust fit to the outline instead,
and ``Detection.partial`` is set: a RANSAC circle on the outline pixels that are
not on the sensor's edge picks the ball's arc (rejecting the occluder's edge),
sub-pixel edge points are then found along its normals, and a least-squares
circle is fitted to them in coordinates where the outline ellipse expected at
that place in the image is a circle (when the detector knows the camera: near
the image border the outline is ~5 % elongated, which would move a plain
circle's centre by up to 1 px).  Blobs of the wrong size or shape are
rejected.  Nothing raises on a bad frame: ``Detection.found`` is False and
``Detection.reason`` says why.

Colour frames (and grey frames of a ball of either polarity) are turned into a
ball map of the window first; a ball whose shaded rim is darker than the plate
(a white ball on a light-grey plate) is then found by fitting the image of a
Lambert-shaded sphere to the window (:func:`_shaded_disc`), since the part
brighter than the plate is smaller than the ball and off its centre.  Once found so,
the tracked windows of such a ball take a fast path (:func:`_fast_track`): edge
points on rays from the prediction, a circle through them, then the same model
fitted on the rim band only; the full window path answers whenever that fit is poor.

The measured centre is the centre of the silhouette, not the image of the ball
centre: :func:`ballplate.vision.localize.locate_ball` corrects that bias.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import cv2
import numba
import numpy as np

__all__ = ["BallDetector", "Detection", "detect_markers", "expected_radius_range"]


@dataclass(frozen=True)
class Detection:
    """Result of one ball detection.

    Attributes
    ----------
    found : bool
        A ball-like blob was found.
    u, v : float
        Sub-pixel centre of the silhouette in full-sensor pixels (pixel centres
        at integers); NaN when not found.
    radius_px : float
        Area-equivalent radius of the silhouette, px (NaN when not found).
    reason : str
        Why nothing was found ("" when found).
    partial : bool
        The centre comes from a robust outline fit (ball occluded or cut by the
        image border); expect a few tenths of a pixel of error.
    size_ratio : float
        Measured radius over the radius the camera model and the configured
        ball give at that place in the image (NaN when the detector knows no
        camera).  Outside ``BallDetector.size_tolerance`` of 1 the ball's size
        disagrees with the rig file: :attr:`size_mismatch`.
    """

    found: bool
    u: float = math.nan
    v: float = math.nan
    radius_px: float = math.nan
    reason: str = ""
    partial: bool = False
    size_ratio: float = math.nan

    @property
    def uv(self) -> np.ndarray:
        """(u, v) as an array, px."""
        return np.array([self.u, self.v])

    @property
    def size_mismatch(self) -> bool:
        """Found, but more than 15 % larger or smaller than the configured ball."""
        return self.found and math.isfinite(self.size_ratio) and abs(self.size_ratio - 1) > 0.15


def _not_found(reason: str) -> Detection:
    return Detection(False, reason=reason)


_DETECTION_NEW = object.__new__


def _found(u: float, v: float, radius_px: float, partial: bool, size_ratio: float) -> Detection:
    """``Detection(True, u, v, radius_px, "", partial, size_ratio)`` without the frozen
    dataclass's ``__init__`` (one ``object.__setattr__`` per field): the tracked
    window's result, made once a frame."""
    d = _DETECTION_NEW(Detection)
    d.__dict__.update(found=True, u=u, v=v, radius_px=radius_px, reason="", partial=partial,
                      size_ratio=size_ratio)
    return d


def expected_radius_range(camera, params, margin: float = 0.2, n: int = 5) -> tuple[float, float]:
    """Range of the ball's image radius, px, over the plate and the tilt range.

    The outline ellipse's semi-axes are computed exactly
    (:meth:`Camera.sphere_ellipse`) on an ``n x n`` grid of positions over the
    plate and at the corners of the tilt range ``limits.tilt_max``; the range is
    widened by ``margin`` (relative) on both sides.
    """
    from ballplate.vision.localize import ball_centre_world

    hw = float(params.plate.half_width)
    tm = float(params.limits.tilt_max)
    g = np.linspace(-hw, hw, n)
    pos = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    tilts = np.array([[0, 0], [tm, tm], [tm, -tm], [-tm, tm], [-tm, -tm]], float)
    rb = float(params.ball.radius)
    radii = []
    for t in tilts:
        for c in ball_centre_world(params, t, pos):
            _, a, b, _ = camera.sphere_ellipse(c, rb)
            radii += [a, b]
    return (min(radii) * (1 - margin), max(radii) * (1 + margin))


_GRIDS: dict = {}
"""The sensor grids of :meth:`BallDetector._grid` by camera model (:func:`_grid_key`): they
take 40-75 ms to compute and every new detector of the same camera needs the same ones.
The detectors only read them."""
_GRIDS_MAX = 64


def _grid_key(camera, ball_radius: float) -> tuple:
    """What the sensor grids depend on: the camera's projection matrix, sensor size,
    intrinsics and distortion (every input of ``ray`` and ``sphere_dual_conic``), and
    the ball's radius, m.  Taken from the values, so a camera changed in place (or a
    new camera with the same numbers) finds the grids of its values."""
    def b(a):
        return None if a is None else np.asarray(a, float).tobytes()
    return (b(camera.M), int(camera.width), int(camera.height), b(camera.K), b(camera.dist),
            float(ball_radius))


class BallDetector:
    """Finds the ball in a grey frame (full frame, or a window around a prediction).

    Parameters
    ----------
    camera : Camera, optional
        With ``params``, sets the expected radius range
        (:func:`expected_radius_range`).
    params : RigParams, optional
        Rig parameters (ball radius, plate size, tilt range).
    radius_range_px : (float, float), optional
        Explicit range of accepted silhouette radii, px (overrides camera/params).
    window : int, optional
        Side of the search window around a prediction, px.  Default:
        ``2 r_max + 12`` (rounded up to even).
    min_contrast : float
        Least ball-minus-background contrast, grey levels.
    max_roundness : float
        Largest spread (std) of the outline's normalised elliptical radius
        accepted for a clean ellipse (0 for a perfect one, ~0.1 for a square).
    min_inlier_fraction : float
        For partial (occluded or cut) outlines: least fraction of outline
        points on the fitted circle.
    soft_level : float
        Sub-pixel weights saturate at ``soft_level`` of the ball-to-background
        contrast (see :meth:`_soft_centre`).
    track_fast : bool
        Tracked windows of a ball whose shaded rim is darker than the plate (a white
        ball on a light-grey plate) take the fast path (:meth:`_fast_window`) once
        the full window path has found such a ball; False: always the full path.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> from ballplate.vision.localize import ball_centre_world
    >>> from ballplate.vision.render import Renderer
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> img = Renderer(cam, p, seed=0).render((0.0, 0.0), (0.05, -0.03))  # ball at (50, -30) mm
    >>> det = BallDetector(cam, p)
    >>> d = det.detect(img)
    >>> d.found, round(d.radius_px)   # px
    (True, 22)
    >>> centre = ball_centre_world(p, np.zeros(2), np.array([0.05, -0.03]))   # world, m
    >>> true_uv = cam.sphere_image_centre(centre, p.ball.radius)   # silhouette centre, px
    >>> bool(np.abs(d.uv - true_uv).max() < 0.1)   # sub-pixel, px
    True
    >>> det.detect(img, predicted_uv=(350.0, 370.0)).found   # a window around a prediction
    True
    >>> det.detect(np.zeros((480, 640), np.uint8)).reason   # never raises for a bad frame
    'no bright blob (contrast 0 < 50)'
    """

    def __init__(
        self,
        camera=None,
        params=None,
        *,
        radius_range_px: tuple[float, float] | None = None,
        window: int | None = None,
        min_contrast: float = 25.0,
        max_roundness: float = 0.05,
        min_inlier_fraction: float = 0.5,
        soft_level: float = 0.3,
        model=None,
        polarity: str = "any",
        track_fast: bool = True,
    ) -> None:
        from ballplate.vision.ballmodel import BallModel

        self.model = model if model is not None else BallModel()
        scale = float(self.model.radius_scale)
        from_camera = radius_range_px is None
        if from_camera:
            if camera is None or params is None:
                raise ValueError("give camera and params, or radius_range_px")
            radius_range_px = expected_radius_range(camera, params)
            radius_range_px = (radius_range_px[0] * scale, radius_range_px[1] * scale)
        rmin, rmax = (float(r) for r in radius_range_px)
        if not 0 < rmin < rmax:
            raise ValueError(f"radius_range_px must be 0 < min < max, got {radius_range_px}")
        if polarity not in ("bright", "any"):
            raise ValueError(f"polarity must be 'bright' or 'any', got {polarity!r}")
        self.polarity = polarity
        self.rmin, self.rmax = rmin, rmax
        # accepted sizes: from the camera model, a ball up to ~40 % smaller or larger than
        # configured is found (and flagged, Detection.size_ratio); an explicit range is strict
        self.amin, self.amax = (rmin * 0.7, rmax * 1.4) if from_camera else (rmin, rmax)
        self._radius_scale = scale
        # default window: the largest nominal ball (range without its margin) plus ~5 px
        self.window = int(window) if window is not None else int(2 * math.ceil(rmax / 1.2 + 5))
        self.min_contrast = float(min_contrast)
        self.max_roundness = float(max_roundness)
        self.min_inlier_fraction = float(min_inlier_fraction)
        self.soft_level = float(soft_level)
        self._kernel = np.ones((3, 3), np.uint8)
        self._camera = camera if (camera is not None and params is not None) else None
        self._rb = float(params.ball.radius) if params is not None else 0.0
        self._radius_grid = None
        self._whiten_grid = None
        self._fit_args = None
        # the compiled window path's limits (_track_window), rebuilt when a gate changes
        self._track_key: tuple = ()
        self._track_prm = self._track_limits()
        # the tracked shaded-rim ball's fast path (_fast_track): its prior (the shaded
        # disc last fitted after the full window path found such a ball) and scratch
        self.track_fast = bool(track_fast)
        self._prior = None
        self._prior_sig = 0.0
        self._declined = 0  # windows in a row the fast path declined
        self._shaded_hit = False
        self._hit = np.zeros(1, np.bool_)
        rows = int(2 * math.pi * (self.amax + 3) * (_PRIOR_IN + _PRIOR_OUT + 3)
                   + (self.amax + 2) ** 2 + 64)
        self._band_rows = (np.empty((rows, 8)), np.empty(rows))

    def _track_limits(self) -> np.ndarray:
        """:func:`_track_window`'s limits from the detector's gates as they are now (a gate
        set after the detector was made is taken up at the next window)."""
        key = (self.min_contrast, self.amin, self.amax, self.max_roundness,
               self.min_inlier_fraction)
        if key != self._track_key:
            self._track_key = key
            self._track_prm = np.array([self.min_contrast**2, self.min_contrast, self.amin,
                                        self.amax, self.max_roundness * 0.6,
                                        self.min_inlier_fraction])
        return self._track_prm

    def _expected_shape(self, uv) -> np.ndarray | None:
        """Shape matrix S of the ball's outline ellipse ``(x-c)^T S^-1 (x-c) = 1``, px^2,
        for a ball seen at pixel ``uv`` on the level plate (the shape depends on the
        viewing ray; tilts change it by a few per cent of its size only)."""
        cam = self._camera
        C, d = cam.ray(np.asarray(uv, float))
        if abs(d[2]) < 1e-9:
            return None
        s = (self._rb - C[2]) / d[2]
        if s <= 0:
            return None
        Cs = cam.sphere_dual_conic(C + s * d, self._rb)
        Cs = Cs / Cs[2, 2]
        c = Cs[:2, 2]
        S = np.outer(c, c) - Cs[:2, :2]
        if np.linalg.det(S) <= 0 or S[0, 0] <= 0:
            return None
        return S

    # ---- public ------------------------------------------------------------
    def warm_up(self) -> Detection:
        """Detect a synthetic ball once, so that the first real frame is not slow.

        The first detection loads the compiled (numba) kernels and runs OpenCV's
        first calls: about 0.25 s.  A run calls this before it asks the camera
        for its first frame, so a live camera's frames are not left waiting.
        Returns the synthetic frame's detection.
        """
        import cv2

        r = 0.5 * (self.rmin + self.rmax)
        side = int(2 * math.ceil(r) + 24)
        img = np.full((side, side), 40, np.uint8)
        cv2.circle(img, (side // 2, side // 2), int(round(r)), 220, -1, cv2.LINE_AA)
        # the colour and either-polarity paths have kernels of their own
        bgr = np.full((side, side, 3), (185, 185, 185), np.uint8)
        cv2.circle(bgr, (side // 2, side // 2), int(round(r)), (40, 120, 235), -1, cv2.LINE_AA)
        self.detect(bgr, sensor_shape=(side, side))
        self.detect(bgr, predicted_uv=(side / 2, side / 2), sensor_shape=(side, side))
        self.detect(255 - img, sensor_shape=(side, side))
        # the tracked shaded-rim ball's kernels, on colour and grey frames (whatever
        # they answer here)
        A, y = self._band_rows
        grid, wg, gu_last, gv_last, scale = self._fit_grids()
        for px in (bgr, img[:, :, None]):
            th, _, sig = _fast_prior(px, side / 2, side / 2, r, np.eye(2), A, y)
            _fast_track(px, side / 2, side / 2, 0.0, 0.0, th, max(sig, 1.0), grid, wg,
                        gu_last, gv_last, scale, self.amin, self.amax, A, y)
        # the grey window's general path (a window the compiled call does not settle)
        self._blob(np.ascontiguousarray(img), 0, 0, 0, 0, (0, 0, side, side))
        return self.detect(img, sensor_shape=(side, side))

    def detect(
        self,
        image: np.ndarray,
        predicted_uv=None,
        window: int | None = None,
        origin=(0, 0),
        sensor_shape: tuple[int, int] | None = None,
    ) -> Detection:
        """Detect the ball.

        Parameters
        ----------
        image : numpy.ndarray
            uint8 grey image (H, W): the full frame or an ROI patch of it.
        predicted_uv : array_like, optional
            Predicted centre, full-sensor px: search only a window around it.
        window : int, optional
            Window side, px (default ``self.window``).
        origin : (int, int)
            Full-sensor pixel offset (u0, v0) of ``image``.
        sensor_shape : (int, int), optional
            (height, width) of the full sensor, so that a blob cut by the edge
            of an ROI patch is told from one cut by the sensor's edge.  Default:
            the camera's size when the detector was given one, else the image's
            own edges are taken for the sensor's.

        Returns
        -------
        Detection
            Never raises for a bad frame; ``found`` False and a ``reason``.
        """
        img = np.asarray(image)
        colour = img.ndim == 3 and img.shape[2] == 3
        if img.dtype != np.uint8 or not (img.ndim == 2 or colour):
            return _not_found("expected a 2-D uint8 image or a (H, W, 3) uint8 BGR one, got "
                              f"{img.dtype} {img.shape}")
        ou, ov = int(origin[0]), int(origin[1])
        H, W = img.shape[:2]
        if sensor_shape is None and self._camera is not None:
            sensor = (0, 0, self._camera.width, self._camera.height)
        elif sensor_shape is None:
            sensor = (ou, ov, ou + W, ov + H)
        else:
            sensor = (0, 0, int(sensor_shape[1]), int(sensor_shape[0]))
        if predicted_uv is not None:
            pu, pv = float(predicted_uv[0]) - ou, float(predicted_uv[1]) - ov
            if not (math.isfinite(pu) and math.isfinite(pv)):
                return _not_found("predicted position is not finite")
            if self._prior is not None:
                fast = self._fast_window(img, pu, pv, ou, ov)
                if fast is not None:
                    return fast
            win = int(window) if window is not None else self.window
            self._shaded_hit = False
            det = self._window_recentred(img, pu, pv, win, ou, ov, sensor, colour)
            if not det.found and not colour and self.polarity == "any":
                other = self._window_recentred(img, pu, pv, win, ou, ov, sensor, True)
                det = other if other.found else det
            self._set_prior(img, det, ou, ov)
            return det if det.found else _not_found(det.reason)
        if colour:
            return self._full_mapped(img, ou, ov, sensor)
        det = self._full(img, ou, ov, sensor)
        if not det.found and self.polarity == "any":  # a dark ball, a ball of any grey
            other = self._full_mapped(img, ou, ov, sensor)
            det = other if other.found else det
        return det

    # ---- the tracked shaded-rim ball ------------------------------------------
    def _fast_window(self, img, pu, pv, ou, ov) -> Detection | None:
        """A tracked window of a ball whose shaded rim is darker than the plate, the
        fast way: no ball map, Otsu or outline; edge points on rays from the prediction
        (pu, pv) (px of ``img``, its origin ou, ov) with the levels of the last prior
        fit, a circle through them, then the shaded disc fitted on the rim band
        (:func:`_fast_track`, one compiled call).  None when the fit is poor (a ray
        leaves the image, too few edges, outliers, a radius off the expected one, the
        rim no longer darker than the plate...): the full window path decides, and its
        answer sets or clears the prior (:meth:`_set_prior`)."""
        if not self.track_fast:
            return None
        px = img if img.ndim == 3 else img[:, :, None]
        grid, wg, gu_last, gv_last, scale = self._fit_grids()
        A, y = self._band_rows
        st, u, v, rr, ratio = _fast_track(px, pu, pv, float(ou), float(ov), self._prior,
                                          self._prior_sig, grid, wg, gu_last, gv_last,
                                          scale, self.amin, self.amax, A, y)
        if st != 0:
            self._declined += 1
            return None
        self._declined = 0
        return _found(u, v, rr, False, ratio)

    def _set_prior(self, img, det: Detection, ou, ov) -> None:
        """After the full window path: when it found the ball by the shaded-disc fit
        (its rim darker than the plate), the fast path's prior -- the shaded disc
        fitted again to the frame's channel sums about that answer
        (:func:`_fast_prior`); kept as it was when there is one and the fast path
        declined fewer than 3 windows in a row (a distractor or a marker passing by
        does not cost a new prior each window) -- else none (the next tracked window
        takes the full path again)."""
        if not (det.found and self._shaded_hit and self.track_fast):
            self._prior, self._declined = None, 0
            return
        if self._prior is not None and self._declined < 3:
            return
        self._prior, self._declined = None, 0
        px = img if img.ndim == 3 else img[:, :, None]
        A, y = self._band_rows
        Wh = self._whitener((det.u, det.v))
        th, ok, sig = _fast_prior(px, det.u - ou, det.v - ov, det.radius_px, Wh, A, y)
        if ok and th[4] < th[3] - max(sig, 3.0) and self.amin <= th[2] <= self.amax:
            th[0] += ou  # its centre in full px (the next frame's origin may differ)
            th[1] += ov
            self._prior, self._prior_sig = th, float(sig)

    # ---- full frame ----------------------------------------------------------
    def _full(self, img, ou, ov, sensor) -> Detection:
        s = 4
        H, W = img.shape
        if H < 2 * s or W < 2 * s:
            return _not_found("image too small")
        # 4x smaller, bilinear (averages 2x2 at this ratio: noise / 2)
        small = cv2.resize(img, (W // s, H // s), interpolation=cv2.INTER_LINEAR)
        mean = cv2.mean(small)[0]
        _, mx, _, _ = cv2.minMaxLoc(small)
        if mx - mean < 2 * self.min_contrast:
            return _not_found(
                f"no bright blob (contrast {mx - mean:.0f} < {2 * self.min_contrast:.0f})"
            )
        _, binary = cv2.threshold(small, 0.5 * (mx + mean), 255, cv2.THRESH_BINARY)
        n, _, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n <= 1:
            return _not_found("no bright blob")
        areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
        # expected area in the sub-sampled image, at the geometric mean radius
        r0 = math.sqrt(self.rmin * self.rmax) / s
        score = np.abs(np.log(np.maximum(areas, 0.5) / (math.pi * r0 * r0)))
        order = np.argsort(score)[:3]
        best = None
        for k in order:
            if score[k] > 2.5:  # more than ~12x off in area: not the ball
                break
            cu = cents[k + 1, 0] * (W / (W // s)) + 1.5
            cv = cents[k + 1, 1] * (H / (H // s)) + 1.5
            det = self._window_recentred(img, cu, cv, self.window, ou, ov, sensor)
            if det.found:
                return det
            best = best or _not_found(det.reason)
        return self._search_failed(best, areas, s)

    # ---- window ------------------------------------------------------------------
    def _window_recentred(self, img, pu, pv, win, ou, ov, sensor, mapped=False) -> Detection:
        """:meth:`_window` at (pu, pv); if the blob is cut by the window's edge (the
        guess was off), once more centred on what was seen; if it is still cut (a
        ball larger than configured), once more in a window for the largest
        accepted ball."""
        det = self._window(img, pu, pv, win, ou, ov, sensor, mapped)
        if not det.found and det.reason.startswith("blob cut by the window"):
            det = self._window(img, det.u - ou, det.v - ov, win, ou, ov, sensor, mapped)
            big = int(2 * math.ceil(self.amax) + 12)
            if not det.found and det.reason.startswith("blob cut by the window") and big > win:
                det = self._window(img, det.u - ou, det.v - ov, big, ou, ov, sensor, mapped)
        return det

    def _window(self, img, pu, pv, win, ou, ov, sensor, mapped=False) -> Detection:
        H, W = img.shape[:2]
        half = win // 2
        x0 = int(round(pu)) - half
        y0 = int(round(pv)) - half
        x1, y1 = x0 + win, y0 + win
        x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1c - x0c < 4 or y1c - y0c < 4:
            return _not_found("predicted position is outside the image")
        patch = img[y0c:y1c, x0c:x1c]
        if mapped:  # colour (or a grey ball of either polarity): the window's ball map
            return self._mapped(patch, x0c, y0c, ou, ov, sensor)
        if not patch.flags.c_contiguous:
            patch = np.ascontiguousarray(patch)
        if patch.ndim == 2:  # the usual tracked grey window: one compiled call
            grid, _, gu_last, gv_last, scale = self._fit_grids()
            st, u, v, rr, ratio = _track_grey(
                patch, float(ou + x0c), float(ov + y0c), grid, gu_last, gv_last, scale,
                self.min_contrast, self.amin, self.amax, self.max_roundness, self.soft_level)
            if st == 0:
                return _found(u, v, rr, False, ratio)
        return self._blob(patch, x0c, y0c, ou, ov, sensor)

    def _mapped(self, patch, x0, y0, ou, ov, sensor) -> Detection:
        """The ball in a window, colour or grey, of either polarity, from its ball map.

        The ball map is a bright-on-dark image of the ball (uint8), gated by the
        ball-to-plate colour distance (grey levels).  The plate's colour is the median
        of the window's border, the ball's the median of the window's centre (where the
        prediction puts it; else the mean of the pixels farthest from the plate's
        colour).  The map is
        ``100 + 100 p``, p the projection of each pixel's BGR colour on the
        plate-to-ball direction (0 at the plate, 1 at the ball): linear in a pixel's
        coverage, so the anti-aliased edge keeps its sub-pixel information, whatever
        the ball's colour or polarity.  (A rim darker than the plate, a light ball's
        shading on a light plate, maps below 100 and does not weigh: its centre is
        biased away from that side.)

        The usual cases -- one round outline off the window's edge, of an accepted
        size, with enough edge points, then the shaded-disc test (and fit); an outline
        off the window's edge that is not round (a marker touching the ball), fitted
        with a circle; an outline cut only by the sensor's edge; an outline cut by the
        window's edge (not found, at its centroid, to be looked at again) -- are one
        compiled call (:func:`_track_window`: the map, Otsu, the outline
        ``cv2.findContours`` gives, the fits) and give :meth:`_blob`'s answer on the
        map bit for bit; every other case is :meth:`_blob` on the map."""
        h, w = patch.shape[:2]
        bm = np.empty((h, w), np.uint8)
        grid, wg, gu_last, gv_last, scale = self._fit_grids()
        gx0, gy0 = ou + x0, ov + y0
        # a contiguous copy of the window: the compiled map reads it 2.5x faster than
        # the frame in place
        px = np.ascontiguousarray(patch if patch.ndim == 3 else patch[:, :, None])
        st, u, v, rr, ratio, partial, contrast, level, nfg, sfg = _track_window(
            px, bm, float(gx0), float(gy0), sensor, grid, wg, gu_last, gv_last, scale,
            self._track_limits(), _ransac_table(), self._hit)
        if st == 0:
            if self._hit[0]:
                self._hit[0] = False
                self._shaded_hit = True
            return _found(u, v, rr, partial, ratio)
        if st == 2:  # _blob's answer for an outline cut by the window: look again there
            return Detection(False, u=u, v=v, reason="blob cut by the window edge")
        # the map is 100 at the plate's colour: _blob's contrast gates, as cv2.mean has it
        pre = None
        if (contrast >= self.min_contrast and nfg > 0
                and sfg * (1.0 / nfg) - 100.0 >= self.min_contrast):
            _, binary = cv2.threshold(bm, level, 255, cv2.THRESH_BINARY)  # Otsu's image
            contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            pre = (binary, contours, nfg)  # what the general path would compute again
            if contours:
                cnt = max(contours, key=cv2.contourArea) if len(contours) > 1 else contours[0]
                ok, cu, cv, rr, r_exp = _clean_fit(
                    bm, cnt, float(gx0), float(gy0), grid, wg, gu_last, gv_last,
                    self.amin, self.amax, self.max_roundness * 0.6)
                if ok == 0:
                    ratio = (rr / (r_exp * scale) if (scale > 0 and math.isfinite(r_exp))
                             else math.nan)
                    fit = Detection(True, u=cu + gx0, v=cv + gy0, radius_px=float(rr),
                                    size_ratio=ratio)
                    return self._shaded(fit, bm, gx0, gy0)
        return self._blob(bm, x0, y0, ou, ov, sensor, contrast=contrast, pre=pre)

    # ---- colour, either polarity ---------------------------------------------------
    def _lab(self, patch: np.ndarray) -> np.ndarray:
        """CIE Lab (OpenCV's 8-bit scaling) of a BGR patch; a grey patch as one channel."""
        if patch.ndim == 3:
            return cv2.cvtColor(patch, cv2.COLOR_BGR2Lab)
        return patch[:, :, None]

    def _model_lab(self, nch: int) -> np.ndarray:
        lab = self.model.lab
        return np.asarray(lab, float) if (lab is not None and nch == 3) else _NO_COLOUR

    def _full_mapped(self, img, ou, ov, sensor) -> Detection:
        """Full-frame search by colour distance to the plate (8x sub-sampled when the
        smallest accepted ball keeps a radius of 1 px or more there, else 4x; then
        :meth:`_window` on the ball map at full resolution)."""
        s = 8 if self.amin >= 8.0 else 4
        H, W = img.shape[:2]
        if H < 2 * s or W < 2 * s:
            return _not_found("image too small")
        px = img if img.ndim == 3 else img[:, :, None]
        if W % s == 0 and H % s == 0:  # cv2.resize's bytes, reading only what it needs
            small = np.empty((H // s, W // s, px.shape[2]), np.uint8)
            _subsample(px, s, small)
        else:
            small = cv2.resize(img, (W // s, H // s), interpolation=cv2.INTER_LINEAR)
        lab = self._lab(small) if small.ndim == 2 or small.shape[2] == 3 else small
        ball = self._model_lab(lab.shape[2])
        # distance to the plate's colour, its binary image, its blobs and their colours:
        # one call, cv2.threshold / connectedComponentsWithStats / mean's numbers
        dmax, areas, cents, cols = _colour_blobs(
            lab, ball, ball is not _NO_COLOUR, (1.5 * self.model.tolerance) ** 2,
            math.floor(self.min_contrast))
        if dmax < self.min_contrast:
            return _not_found(f"no blob of another colour than the plate (colour contrast "
                              f"{dmax:.0f} < {self.min_contrast:.0f})")
        if len(areas) == 0:
            return _not_found("no blob of another colour than the plate")
        r0 = math.sqrt(self.rmin * self.rmax) / s
        score = np.abs(np.log(np.maximum(areas, 0.5) / (math.pi * r0 * r0)))
        order = np.argsort(score)[:5]
        best = None
        for k in order:
            if score[k] > 2.5:
                break
            if ball is not _NO_COLOUR:  # a blob of another colour than the model's: not it
                off = float(np.linalg.norm((cols[k, :3] - ball) * _LAB_WEIGHT))
                if off > self.model.tolerance:
                    best = best or _not_found(
                        f"no blob of the ball's colour (nearest {off:.0f} "
                        f"Lab units off, tolerance {self.model.tolerance:.0f})")
                    continue
            cu = cents[k, 0] * (W / (W // s)) + 0.5 * (s - 1)
            cv = cents[k, 1] * (H / (H // s)) + 0.5 * (s - 1)
            r_c = math.sqrt(areas[k] / math.pi) * s
            win = max(self.window, int(2 * math.ceil(1.2 * r_c) + 12))
            det = self._window_recentred(img, cu, cv, win, ou, ov, sensor, True)
            if det.found:
                return det
            best = best or _not_found(det.reason)
        return self._search_failed(best, areas, s)

    def _search_failed(self, best: Detection | None, areas: np.ndarray, s: int) -> Detection:
        """The full-frame search found no ball: why, from the first candidate window's
        reason, or (no candidate of the ball's size) the largest blob's radius."""
        if best is None:
            big = float(np.sqrt(areas.max() / math.pi) * s)
            return _not_found(
                f"no blob of the ball's size (largest radius ~{big:.1f} px, "
                f"expected {self.rmin:.1f}-{self.rmax:.1f} px)"
            )
        return _not_found(f"no ball in the frame ({best.reason})")

    def _blob(self, patch, x0, y0, ou, ov, sensor, contrast=None, pre=None) -> Detection:
        """The ball in a bright-on-dark ``patch`` (grey, or a colour map with
        ``contrast``, the ball-to-plate colour distance, given).  ``pre``: the Otsu
        binary image, its external contours and its pixel count when the caller has
        them (:meth:`_mapped`: the same as computed here)."""
        if pre is None:
            T, binary = cv2.threshold(patch, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            nfg = -1
        else:
            binary, contours, nfg = pre
        if not contours:
            return _not_found("no bright blob in the window")
        cnt = max(contours, key=cv2.contourArea) if len(contours) > 1 else contours[0]
        if nfg < 0:
            nfg = cv2.countNonZero(binary)
        h, w = patch.shape
        fg = cv2.mean(patch, binary)[0]
        core = contrast is not None
        if core:  # the map is 100 at the plate's colour (the window border's median)
            bg = 100.0
        else:
            total = cv2.mean(patch)[0]
            bg = (total * (h * w) - fg * nfg) / max(h * w - nfg, 1)
        if core and contrast < self.min_contrast:
            return _not_found(f"no ball-coloured blob (colour contrast {contrast:.0f} < "
                              f"{self.min_contrast:.0f})")
        if fg - bg < self.min_contrast:
            return _not_found(f"no bright blob (contrast {fg - bg:.0f} < {self.min_contrast:.0f})")
        gx0, gy0 = ou + x0, ov + y0
        m = cv2.moments(cnt)
        area = m["m00"]
        bl, bt, bw, bh = cv2.boundingRect(cnt)
        sensor_edge = None
        if bl <= 0 or bt <= 0 or bl + bw >= w or bt + bh >= h:
            # the outline touches the window: where that is the sensor's edge, the ball
            # is cut by the image border; elsewhere the window was misplaced.
            pts = cnt[:, 0, :]
            at_l, at_t = pts[:, 0] <= 0, pts[:, 1] <= 0
            at_r, at_b = pts[:, 0] >= w - 1, pts[:, 1] >= h - 1
            sensor_edge = (
                (at_l & (gx0 <= sensor[0]))
                | (at_t & (gy0 <= sensor[1]))
                | (at_r & (gx0 + w >= sensor[2]))
                | (at_b & (gy0 + h >= sensor[3]))
            )
            if np.any((at_l | at_t | at_r | at_b) & ~sensor_edge):
                if area > 0:
                    cu, cv = m["m10"] / area + gx0, m["m01"] / area + gy0
                else:
                    cu, cv = pts[:, 0].mean() + gx0, pts[:, 1].mean() + gy0
                if bw >= w - 1 and bh >= h - 1:
                    return _not_found("bright region larger than the window (not a ball)")
                return Detection(False, u=cu, v=cv, reason="blob cut by the window edge")
            if not np.any(sensor_edge):
                sensor_edge = None
        if sensor_edge is None:
            if area < 3:
                return _not_found("no blob of the ball's size (tiny blob)")
            cx, cy = m["m10"] / area, m["m01"] / area
            # equivalent ellipse of the outline polygon: S = 4 * covariance
            cxx, cyy, cxy = m["mu20"] / area, m["mu02"] / area, m["mu11"] / area
            det = cxx * cyy - cxy * cxy
            if det <= 0:
                return _not_found("blob is degenerate (a line)")
            r_eq = 2.0 * det**0.25 + 0.5  # the outline runs ~0.5 px inside the edge
            spread = _ellipse_spread(cnt, cx, cy, cxx, cyy, cxy)
            if spread <= (self.max_roundness * 0.6 if core else self.max_roundness):
                if not self.amin <= r_eq <= self.amax:
                    return _not_found(
                        f"blob radius {r_eq:.1f} px outside the expected "
                        f"{self.amin:.1f}-{self.amax:.1f} px"
                    )
                if core:
                    # a ball map: the outline fit on sub-pixel edge points, each between
                    # its own inner and outer levels, is unbiased by a darker plate on one
                    # side (a shadow) and by the ball's shading (bench: 2-6x less error
                    # than the soft moments on the map)
                    fit = self._edge_fit(cnt, gx0, gy0, patch)
                    if fit is not None:
                        return self._shaded(fit, patch, gx0, gy0)
                return self._sized(self._soft_centre(patch, binary, bg, fg, gx0, gy0, cnt,
                                                     core))
            if r_eq > self.amax:
                return _not_found(
                    f"blob radius {r_eq:.1f} px outside the expected "
                    f"{self.amin:.1f}-{self.amax:.1f} px"
                )
            pts = cnt[:, 0, :].astype(float)
            usable = np.ones(len(pts), bool)
        else:
            pts = cnt[:, 0, :].astype(float)
            usable = ~sensor_edge
        if core:
            return self._partial(pts, usable, gx0, gy0, patch)
        return self._partial_grey(pts, usable, gx0, gy0, patch)

    def _grid(self):
        """The expected outline's shape matrix and area-equivalent radius on a 33 x 25
        grid over the sensor (:meth:`_expected_shape`), computed on first use; with
        them, in ``self._whiten_grid``, the radius grid as (25, 33, 1) and the
        area-preserving whitener ``S^-1/2`` on the same grid (for the compiled fits).

        Kept per camera model in the process (``_GRIDS``) and on disk
        (:func:`ballplate.cache.cached`, keyed by the camera's values, the ball's
        radius and this module's and the camera's code; the same values read back, bit
        for bit): computing them costs ~0.06-0.25 s, at the start of every run."""
        if self._radius_grid is None:
            key = _grid_key(self._camera, self._rb)
            cached = _GRIDS.get(key)
            if cached is not None:
                self._radius_grid, self._whiten_grid = cached
                return self._radius_grid
            from ballplate.cache import cached as disk_cached

            cam = self._camera
            gu, gv = np.linspace(0, cam.width - 1, 33), np.linspace(0, cam.height - 1, 25)

            def compute() -> dict:
                grid = np.full((25, 33), np.nan)
                shapes = np.full((25, 33, 2, 2), np.nan)
                whiten = np.full((25, 33, 2, 2), np.nan)
                for i, v in enumerate(gv):
                    for j, u in enumerate(gu):
                        S = self._expected_shape((u, v))
                        if S is not None:
                            grid[i, j] = float(np.linalg.det(S)) ** 0.25
                            shapes[i, j] = S
                            w, V = np.linalg.eigh(S)
                            Wh = V @ np.diag(1.0 / np.sqrt(w)) @ V.T  # S^-1/2
                            whiten[i, j] = Wh / math.sqrt(abs(np.linalg.det(Wh)))
                return {"grid": grid.tolist(), "shapes": shapes.tolist(),
                        "whiten": whiten.tolist()}

            entry = disk_cached(
                "sensor_grids", {"M": cam.M, "width": int(cam.width), "height": int(cam.height),
                                 "K": cam.K, "dist": cam.dist, "ball_radius": self._rb},
                compute, modules=("ballplate.vision.detect", "ballplate.vision.camera"))
            grid = np.array(entry["grid"], float).reshape(25, 33)
            shapes = np.array(entry["shapes"], float).reshape(25, 33, 2, 2)
            whiten = np.array(entry["whiten"], float).reshape(25, 33, 2, 2)
            self._radius_grid = (gu, gv, grid, shapes)
            self._whiten_grid = (np.ascontiguousarray(grid[:, :, None]), whiten)
            if len(_GRIDS) >= _GRIDS_MAX:
                _GRIDS.pop(next(iter(_GRIDS)))  # the oldest camera model first
            _GRIDS[key] = (self._radius_grid, self._whiten_grid)
        return self._radius_grid

    def _sized(self, det: Detection) -> Detection:
        """``det`` with its size ratio to the ball the camera model expects there
        (the area-equivalent radius of the expected outline ellipse, interpolated in
        a 33 x 25 grid over the sensor computed on first use)."""
        if not det.found or self._camera is None:
            return det
        gu, gv, grid, _ = self._grid()
        x = min(max(det.u / gu[-1] * 32, 0.0), 32.0)
        y = min(max(det.v / gv[-1] * 24, 0.0), 24.0)
        j, i = min(int(x), 31), min(int(y), 23)
        fx, fy = x - j, y - i
        r_exp = ((1 - fy) * ((1 - fx) * grid[i, j] + fx * grid[i, j + 1])
                 + fy * ((1 - fx) * grid[i + 1, j] + fx * grid[i + 1, j + 1]))
        if not math.isfinite(r_exp):
            return det
        return replace(det, size_ratio=float(det.radius_px / (r_exp * self._radius_scale)))

    def _edge_fit(self, cnt, gx0, gy0, patch) -> Detection | None:
        """Centre of a clean outline (``cnt``, a contour of ``cv2.findContours``, patch px)
        from sub-pixel edge points: a robust least-squares circle in coordinates where
        the outline ellipse the camera model expects there is a circle
        (:func:`_edge_fit_nb`, one compiled call).  None when too few edge points are
        found or the radius is out of range."""
        grid, wg, gu_last, gv_last, scale = self._fit_grids()
        cu, cv, rr, ne, r_exp = _edge_fit_nb(patch, cnt, float(gx0), float(gy0), grid, wg,
                                             gu_last, gv_last)
        if ne < 12 or not self.amin <= rr <= self.amax:
            return None
        ratio = rr / (r_exp * scale) if (scale > 0 and math.isfinite(r_exp)) else math.nan
        return Detection(True, u=cu + gx0, v=cv + gy0, radius_px=float(rr), size_ratio=ratio)

    def _fit_grids(self) -> tuple:
        """The compiled outline fits' view of the sensor grids: (radius grid, whitener
        grid, last grid u, last grid v, radius scale); empty grids and scale 0 when
        the detector knows no camera."""
        if self._fit_args is None:
            if self._camera is not None:
                gu, gv, _, _ = self._grid()
                grid, wg = self._whiten_grid
                self._fit_args = (grid, wg, float(gu[-1]), float(gv[-1]), self._radius_scale)
            else:
                self._fit_args = (_NO_GRID, _NO_WHITEN, 1.0, 1.0, 0.0)
        return self._fit_args

    def _whitener(self, uv) -> np.ndarray:
        """Area-preserving ``S^-1/2`` of the outline ellipse expected at ``uv`` (full px),
        interpolated in the sensor grid: it maps that ellipse to a circle (identity when
        the camera is unknown)."""
        if self._camera is not None:
            gu, gv, _, _ = self._grid()
            w = _grid_at(self._whiten_grid[1], float(gu[-1]), float(gv[-1]),
                         float(uv[0]), float(uv[1]))
            if np.all(np.isfinite(w)):
                return w.reshape(2, 2)
        return np.eye(2)

    def _shaded(self, fit: Detection, patch, gx0, gy0) -> Detection:
        """``fit`` (the outline of the part of a ball map brighter than the plate), or,
        when the ball's shaded rim is darker than the plate (a white ball on a light-grey
        plate: the rim reads as plate or shadow and the bright part is smaller than the
        ball and off its centre), the disc of a Lambert-shaded sphere fitted to the
        window (:func:`_shaded_disc`).

        A cheap test first: the outline found is more than 5 % smaller than the camera
        model expects (the ball's bright part only), or, with no camera, the least 3x3
        mean of the map in a ring just outside it is below the plate by more than 3
        sigmas of its noise (a dark rim, a shadow or a marker).  The model is then
        fitted and used only when its ambient shading (the rim's brightness) is darker
        than the plate: for a shadow or a marker the fitted ball is the outline already
        found."""
        cx, cy, r = fit.u - gx0, fit.v - gy0, fit.radius_px
        if math.isfinite(fit.size_ratio):  # the camera is known: the size tells
            if fit.size_ratio >= 0.95:
                return fit
            sigma = 0.0
        else:
            dip, sigma = _rim_dip(patch, cx, cy, r - 0.5, r + 4.0)
            if dip > -max(sigma, 3.0):
                return fit
        Wh = self._whitener((fit.u, fit.v))
        # the fit starts from the radius the camera model expects there (the bright
        # part's outline is smaller than the ball); with no camera, 1 px beyond it;
        # its centre that far from the bright part's, away from the light
        r0 = r / fit.size_ratio if math.isfinite(fit.size_ratio) else r + 1.0
        sx, sy = _lit_start(patch, cx, cy, r0, r)
        th, ok = _shaded_disc(patch, sx, sy, r0, Wh, 3.0)
        u, v, rr, bg, amb = th[0], th[1], th[2], th[3], th[4]
        if (not ok or amb > bg - max(sigma, 3.0) or not self.amin <= rr <= self.amax
                or math.hypot(u - cx, v - cy) > 0.5 * r):
            return fit
        self._shaded_hit = True
        return self._sized(Detection(True, u=u + gx0, v=v + gy0, radius_px=float(rr)))

    def _soft_centre(self, patch, binary, bg, fg, gx0, gy0, cnt=None, core=False) -> Detection:
        # Edge pixels weigh by their (anti-aliased) coverage, w = clip((I - bg) / d, 0, 1),
        # inside a 2-px ring around the Otsu blob (so far-away background noise does
        # not weigh in).  d well below the limb's contrast makes w saturate inside
        # the ball whatever its shading; the shading still tilts the weights of the
        # edge pixels a little (bench: ~0.03 px bias).
        d = self.soft_level * (fg - bg)
        if core:
            # a colour map may have holes inside the ball (a highlight, a shading that
            # passes through the plate's colour): the outline's inside weighs 1
            filled = np.zeros_like(binary)
            cv2.drawContours(filled, [cnt], -1, 255, -1)
            mask = cv2.dilate(filled, self._kernel, iterations=2)
            inner = cv2.erode(filled, self._kernel, iterations=2)
            a, su, sv = _soft_moments_core(patch, mask, inner, bg, 1.0 / d, 0.0, 0.0, -1.0)
            # something of the ball's colour touching it (a marker of a grey between the
            # ball's and the plate's) is cut off by a disc 2 px beyond the ball's radius
            for _ in range(2):
                if a <= 0:
                    break
                rd = math.sqrt(a / math.pi) + 2.0
                a, su, sv = _soft_moments_core(patch, mask, inner, bg, 1.0 / d, su / a, sv / a,
                                               rd * rd)
        else:
            mask = cv2.dilate(binary, self._kernel, iterations=2)
            a, su, sv = _soft_moments(patch, mask, bg, 1.0 / d)
        if a <= 0:
            return _not_found("no bright blob in the window")
        return Detection(True, u=su / a + gx0, v=sv / a + gy0, radius_px=math.sqrt(a / math.pi))

    def _partial_grey(self, pts, usable, gx0, gy0, patch) -> Detection:
        """The grey path's robust circle fit to the outline points off the sensor edge,
        refined on sub-pixel edge points (:func:`_subpixel_edges`): issue 3's numerics,
        kept bit for bit (:meth:`_partial` is its compiled counterpart for ball maps)."""
        P = pts[usable]
        n = len(P)
        if n < 12:
            return _not_found("blob outline too short for a fit")
        rng = np.random.default_rng(0)  # fixed: the same frame gives the same answer
        trials = 64
        idx = rng.integers(0, n, size=(trials, 3))
        c, r = _circle3(P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]])
        ok = np.isfinite(r) & (r >= self.amin - 0.5) & (r <= self.amax)
        if not np.any(ok):
            return _not_found("blob is not round (no circle of the ball's size fits its outline)")
        c, r = c[ok], r[ok]
        resid = np.abs(np.linalg.norm(P[None, :, :] - c[:, None, :], axis=2) - r[:, None])
        counts = (resid < 1.0).sum(axis=1)
        k = int(np.argmax(counts))
        inl = resid[k] < 1.0
        # refine: algebraic (Kasa) least squares on the inliers, twice
        for _ in range(2):
            if inl.sum() < 6:
                break
            cc, rr = _kasa(P[inl])
            inl = np.abs(np.linalg.norm(P - cc, axis=1) - rr) < 1.0
        frac = inl.sum() / n  # of the outline off the sensor edge
        if inl.sum() < 6 or frac < self.min_inlier_fraction:
            return _not_found(
                f"blob is not round (only {100 * frac:.0f} % of its outline on a circle)"
            )
        cc, rr = _kasa(P[inl])
        rr += 0.5  # outline pixel centres lie ~0.5 px inside the edge
        E = _subpixel_edges(patch, P[inl], cc, rr)
        if len(E) >= 12:
            keep = np.ones(len(E), bool)
            for _ in range(3):
                c2, r2 = _kasa(E[keep])
                d = np.abs(np.linalg.norm(E - c2, axis=1) - r2)
                new = d < max(0.5, 3.0 * float(np.median(d[keep])) * 1.4826)
                if new.sum() < 12 or np.array_equal(new, keep):
                    break
                keep = new
            cc, rr = _kasa(E[keep])
            # Near the image border the outline is measurably elliptical (a/b up to
            # ~1.05, the major axis pointing away from the principal point), which
            # moves a circle's centre by up to ~1 px on a partial arc.  With the camera
            # known, the expected shape there is known: fit a circle in coordinates
            # where that ellipse is a circle.
            if self._camera is not None:
                for _ in range(2):
                    S = self._expected_shape(cc + (gx0, gy0))
                    if S is None:
                        break
                    w, V = np.linalg.eigh(S)
                    Wh = V @ np.diag(1.0 / np.sqrt(w)) @ V.T  # S^-1/2
                    cw, _ = _kasa((E[keep] - cc) @ Wh.T)
                    cc = cc + np.linalg.solve(Wh, cw)
        if not self.amin <= rr <= self.amax:
            return _not_found(
                f"blob radius {rr:.1f} px outside the expected {self.amin:.1f}-{self.amax:.1f} px"
            )
        return self._sized(Detection(True, u=cc[0] + gx0, v=cc[1] + gy0, radius_px=float(rr),
                                     partial=True))

    def _partial(self, pts, usable, gx0, gy0, patch) -> Detection:
        """Robust circle fit to the outline points off the sensor edge
        (:func:`_ransac_circle`), refined on sub-pixel edge points along its normals in
        coordinates where the outline ellipse the camera model expects there is a
        circle (:func:`_edge_circle`): near the image border the outline is
        measurably elliptical (a/b up to ~1.05, the major axis pointing away from the
        principal point), which would move a plain circle's centre by up to ~1 px on
        a partial arc."""
        P = pts[usable]
        n = len(P)
        if n < 12:
            return _not_found("blob outline too short for a fit")
        status, cx, cy, rr, frac, inl = _ransac_circle(P, _ransac_idx(n), self.amin, self.amax)
        if status == 1:
            return _not_found("blob is not round (no circle of the ball's size fits its outline)")
        if status == 2 or frac < self.min_inlier_fraction:
            return _not_found(
                f"blob is not round (only {100 * frac:.0f} % of its outline on a circle)"
            )
        rr += 0.5  # outline pixel centres lie ~0.5 px inside the edge
        Wh = self._whitener((cx + gx0, cy + gy0))
        u, v, r2, ne = _edge_circle(patch, P[inl], cx, cy, rr, Wh)
        if ne >= 12:
            cx, cy, rr = u, v, r2
        if not self.amin <= rr <= self.amax:
            return _not_found(
                f"blob radius {rr:.1f} px outside the expected {self.amin:.1f}-{self.amax:.1f} px"
            )
        return self._sized(Detection(True, u=cx + gx0, v=cy + gy0, radius_px=float(rr),
                                     partial=True))


@numba.njit(cache=True, nogil=True, inline="always")
def _within_1px(dx, dy, r):  # pragma: no cover - compiled
    """``abs(math.hypot(dx, dy) - r) < 1.0``, exactly: from ``dx^2 + dy^2`` against
    the squared bounds with a 1e-9 relative margin, hypot (a libm call) only within the
    margin of either bound (or for r below ~1)."""
    d2 = dx * dx + dy * dy
    a, b = r - 1.0, r + 1.0
    if a > 1e-3:
        if d2 > (a * (1.0 + 1e-9)) ** 2 and d2 < (b * (1.0 - 1e-9)) ** 2:
            return True
        if d2 < (a * (1.0 - 1e-9)) ** 2 or d2 > (b * (1.0 + 1e-9)) ** 2:
            return False
    return abs(math.hypot(dx, dy) - r) < 1.0


@numba.njit(cache=True)
def _ransac_circle(P, idx, amin, amax):  # pragma: no cover - compiled
    """RANSAC circle on outline points P (n, 2): the circle through each point triple
    of ``idx`` with a radius in ``[amin - 0.5, amax]`` that has the most points within
    1 px (:func:`_within_1px`), refined twice by least squares (Kasa) on its inliers.
    Returns (status, cx, cy, r, inlier fraction, inlier mask); status 0 ok, 1 no circle
    of the ball's size, 2 fewer than 6 inliers."""
    n = P.shape[0]
    x = P[:, 0].copy()
    y = P[:, 1].copy()
    inl = np.zeros(n, np.bool_)
    best, bx, by, br = -1, 0.0, 0.0, 0.0
    for t in range(idx.shape[0]):
        ax, ay = x[idx[t, 0]], y[idx[t, 0]]
        qx, qy = x[idx[t, 1]], y[idx[t, 1]]
        cx_, cy_ = x[idx[t, 2]], y[idx[t, 2]]
        d = 2.0 * (ax * (qy - cy_) + qx * (cy_ - ay) + cx_ * (ay - qy))
        if abs(d) < 1e-9:
            continue
        a2, b2, c2 = ax * ax + ay * ay, qx * qx + qy * qy, cx_ * cx_ + cy_ * cy_
        ux = (a2 * (qy - cy_) + b2 * (cy_ - ay) + c2 * (ay - qy)) / d
        uy = (a2 * (cx_ - qx) + b2 * (ax - cx_) + c2 * (qx - ax)) / d
        r = math.hypot(ax - ux, ay - uy)
        if not (r >= amin - 0.5 and r <= amax):
            continue
        cnt = 0
        for k in range(n):
            if _within_1px(x[k] - ux, y[k] - uy, r):
                cnt += 1
        if cnt > best:
            best, bx, by, br = cnt, ux, uy, r
    if best < 0:
        return 1, 0.0, 0.0, 0.0, 0.0, inl
    for k in range(n):
        inl[k] = _within_1px(x[k] - bx, y[k] - by, br)
    for _ in range(2):
        if inl.sum() < 6:
            break
        c0, c1, rr = _kasa_nb(x, y, inl)
        if rr < 0:
            break
        for k in range(n):
            inl[k] = _within_1px(x[k] - c0, y[k] - c1, rr)
    m = inl.sum()
    frac = m / n
    if m < 6:
        return 2, 0.0, 0.0, 0.0, frac, inl
    c0, c1, rr = _kasa_nb(x, y, inl)
    if rr < 0:
        return 2, 0.0, 0.0, 0.0, frac, inl
    return 0, c0, c1, rr, frac, inl


@functools.lru_cache(maxsize=512)
def _ransac_idx(n: int) -> np.ndarray:
    """The 64 RANSAC point triples for an outline of ``n`` points, drawn from
    ``default_rng(0)`` (fixed: the same frame gives the same answer)."""
    return np.random.default_rng(0).integers(0, n, size=(64, 3))


@numba.njit(cache=True)
def _ellipse_spread(cnt, cx, cy, cxx, cyy, cxy):  # pragma: no cover - compiled
    """Std of the normalised elliptical radius ``sqrt(d^T S^-1 d)`` of outline points
    (S = 4 * covariance of the region): 0 on a perfect ellipse, ~0.1 on a square."""
    n = cnt.shape[0]
    k = 0.25 / (cxx * cyy - cxy * cxy)
    s1 = 0.0
    s2 = 0.0
    for i in range(n):
        dx = cnt[i, 0, 0] - cx
        dy = cnt[i, 0, 1] - cy
        r = math.sqrt((cyy * dx * dx - 2.0 * cxy * dx * dy + cxx * dy * dy) * k)
        s1 += r
        s2 += r * r
    m = s1 / n
    return math.sqrt(max(s2 / n - m * m, 0.0))


@numba.njit(cache=True)
def _soft_moments(patch, mask, bg, inv_d):  # pragma: no cover - compiled
    """Zeroth and first moments of ``w = clip((I - bg) inv_d, 0, 1)`` where mask != 0."""
    h, w = patch.shape
    a = 0.0
    su = 0.0
    sv = 0.0
    for i in range(h):
        for j in range(w):
            if mask[i, j] != 0:
                x = (patch[i, j] - bg) * inv_d
                if x > 0.0:
                    if x > 1.0:
                        x = 1.0
                    a += x
                    su += x * j
                    sv += x * i
    return a, su, sv


@numba.njit(cache=True)
def _soft_moments_core(patch, mask, inner, bg, inv_d, cx, cy, r2):  # pragma: no cover
    """:func:`_soft_moments`, with weight 1 wherever ``inner`` != 0 (inside the outline:
    a highlight or a shading that crosses the plate's colour leaves no hole), only
    within ``sqrt(r2)`` of (cx, cy) when ``r2`` > 0."""
    h, w = patch.shape
    a = 0.0
    su = 0.0
    sv = 0.0
    for i in range(h):
        for j in range(w):
            if mask[i, j] != 0 and (r2 <= 0.0 or (j - cx) ** 2 + (i - cy) ** 2 <= r2):
                if inner[i, j] != 0:
                    x = 1.0
                else:
                    x = (patch[i, j] - bg) * inv_d
                    if x > 1.0:
                        x = 1.0
                if x > 0.0:
                    a += x
                    su += x * j
                    sv += x * i
    return a, su, sv


@numba.njit(cache=True)
def _rim_dip(patch, cx, cy, r0, r1):  # pragma: no cover - compiled
    """Least 3x3 mean of ``patch - 100`` over the ring ``r0 <= |x - c| <= r1`` (a ball
    map: 100 is the plate) and the plate's noise, 1.4826 times the median absolute
    difference of the window's border from 100."""
    h, w = patch.shape
    n = 2 * (h + w) - 4
    buf = np.empty(n)
    k = 0
    for j in range(w):
        buf[k] = abs(patch[0, j] - 100.0)
        buf[k + 1] = abs(patch[h - 1, j] - 100.0)
        k += 2
    for i in range(1, h - 1):
        buf[k] = abs(patch[i, 0] - 100.0)
        buf[k + 1] = abs(patch[i, w - 1] - 100.0)
        k += 2
    sigma = 1.4826 * np.median(buf)
    lo = 1e9
    for i in range(max(int(cy - r1), 1), min(int(cy + r1) + 2, h - 1)):
        for j in range(max(int(cx - r1), 1), min(int(cx + r1) + 2, w - 1)):
            d2 = (j - cx) ** 2 + (i - cy) ** 2
            if d2 < r0 * r0 or d2 > r1 * r1:
                continue
            s = 0.0
            for a in range(-1, 2):
                for b in range(-1, 2):
                    s += patch[i + a, j + b]
            lo = min(lo, s / 9.0 - 100.0)
    return lo, sigma


@numba.njit(cache=True, nogil=True, inline="always")
def _dist_vs(d2, dx, dy, t):  # pragma: no cover - compiled
    """The sign (-1, 0, 1) of ``math.hypot(dx, dy) - t``, exactly, from ``d2 = dx^2 +
    dy^2``: hypot (a libm call) only within 1e-9 of ``t``."""
    if t > 0.0:
        lo, hi = t * (1.0 - 1e-9), t * (1.0 + 1e-9)
        if d2 < lo * lo:
            return -1
        if d2 > hi * hi:
            return 1
    rho = math.hypot(dx, dy)
    return -1 if rho < t else (1 if rho > t else 0)


@numba.njit(cache=True, nogil=True)
def _lit_start(patch, cx, cy, r, r_lit):  # pragma: no cover - compiled
    """The shaded-disc fit's start: the centre of a ball of radius ``r`` whose lit part
    (the part brighter than the plate, its outline a circle of radius ``r_lit`` about
    (cx, cy), patch px) is the ball's side toward the light.  The lit part touches the
    ball's outline there, so the ball's centre lies ``r - r_lit`` from the lit part's
    on the far side from the light; the light's side is the direction of the
    brightness moment ``sum (I - mean I) (x - c)`` over the lit part's inside (1.5 px
    within its outline).  Returns (cx, cy) unchanged when the moment is zero."""
    h, w = patch.shape
    lim2 = (r_lit - 1.5) ** 2
    n, s, sx, sy, mx, my = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(max(int(cy - r_lit), 0), min(int(cy + r_lit) + 2, h)):
        for j in range(max(int(cx - r_lit), 0), min(int(cx + r_lit) + 2, w)):
            dx, dy = j - cx, i - cy
            if dx * dx + dy * dy < lim2:
                p = float(patch[i, j])
                n += 1.0
                s += p
                sx += dx
                sy += dy
                mx += p * dx
                my += p * dy
    if n == 0.0:
        return cx, cy
    mean = s / n
    mx -= mean * sx  # sum (I - mean) dx
    my -= mean * sy
    norm = math.hypot(mx, my)
    if not norm > 0.0:
        return cx, cy
    k = max(r - r_lit, 0.0) / norm
    return cx - k * mx, cy - k * my


# the shaded-disc fit's convergence: a step of the geometry on the rim band under this,
# px (the step is taken: Gauss-Newton's next one is far smaller; 0.01 took ~0.6 pass
# more a window for 0.0005 px of centre RMS on white on grey)
_SHADED_TOL = 0.03
# the stride-2 stage ends at a step of the geometry under this, px: the rim band (its
# inner edge _SHADED_BAND px inside the radius) then still holds the edge's ramp
# (bench: from the lit-part start one stride-2 pass, not ~2, for the same centres)
_SHADED_SWITCH = 0.5
# the rim band's depth inside the radius, px: the edge's ramp (rho in r +- 0.5) and the
# limb's shading next to it (r - 3 cost ~10 % more a pass for 0.0003 px of RMS)
_SHADED_BAND = 2.0


@numba.njit(cache=True, nogil=True, inline="always")
def _shaded_step(JTJ, JTr, h33, g3, h44, g4):  # pragma: no cover - compiled
    """The shaded disc's Gauss-Newton step from its normal equations ``JTJ`` (8, 8),
    ``JTr`` (8,) (changed in place): the plate's and the unlit inside's diagonal terms
    added (``h33``, ``g3``; ``h44``, ``g4``), a 1e-6 relative damping, the solve, the
    geometry's step capped at 1 px.  Returns ``(step, big)``, ``big`` the largest of the
    centre's and radius's steps before the cap, px; shared by :func:`_shaded_disc` and
    the rim band's :func:`_band_fit`."""
    JTJ[3, 3] += h33
    JTr[3] += g3
    JTJ[4, 4] += h44
    JTr[4] += g4
    for a in range(8):
        JTJ[a, a] += 1e-6 * (1.0 + JTJ[a, a])
    step = np.linalg.solve(JTJ, JTr)
    big = max(abs(step[0]), abs(step[1]), abs(step[2]))
    if big > 1.0:  # at most 1 px per step in the geometry
        step *= 1.0 / big
    return step, big


@numba.njit(cache=True, nogil=True, inline="always")
def _shaded_at(al, qx, qy, rho, r, inv_r, inv_r2, gx, gy, gz,
               amb):  # pragma: no cover - compiled
    """The shaded sphere's model at a pixel on the ball's side of the edge (``al`` > 0,
    the ball's share of the pixel before its cap at 1): ``(al, ramp, ux, uy, nx, ny, nz,
    act, s)``, the share capped and its ramp (1 on the edge's pixel, else 0), the unit
    radial ``u``, the sphere's normal ``n`` (on the limb beyond ``r``: ``u``, ``nz`` 0),
    whether the light reaches it and the ball's brightness there ``amb + act (g . n)``;
    shared by :func:`_shaded_disc` and the rim band's :func:`_band_fit`."""
    ramp = 1.0
    if al >= 1.0:
        al, ramp = 1.0, 0.0
    inv_rho = 1.0 / rho if rho > 0.0 else 0.0
    ux, uy = qx * inv_rho, qy * inv_rho
    if rho < r:
        nx, ny = qx * inv_r, qy * inv_r
        nz = math.sqrt(max(1.0 - rho * rho * inv_r2, 0.0))
    else:
        nx, ny, nz = ux, uy, 0.0
    lam = gx * nx + gy * ny + gz * nz
    act = 1.0 if lam >= 0.0 else 0.0
    s = amb + act * lam
    return al, ramp, ux, uy, nx, ny, nz, act, s


@numba.njit(cache=True, nogil=True, inline="always")
def _shaded_row(A, y, m, w00, w01, w10, w11, ux, uy, qx, qy, rho, r, inv_r, inv_r2, z,
                sqw, s, bg, ramp, al, act, nx, ny, nz, gx, gy, gz,
                res):  # pragma: no cover - compiled
    """Row ``m`` of the shaded disc's Gauss-Newton system (``A`` (., 8), ``y``): the
    residual ``res`` and its derivatives by the centre, the radius and the five shading
    levels, weighted by ``(1 - z^2) sqrt(sw)`` (``sqw``); shared by :func:`_shaded_disc`
    and the rim band's :func:`_band_fit`.  ``d rho / d c = -Wh^T u``."""
    drx = -(w00 * ux + w10 * uy)
    dry = -(w01 * ux + w11 * uy)
    dlx, dly, dlr = 0.0, 0.0, 0.0
    if act > 0.0 and rho < r:
        inz = 1.0 / max(nz, 0.15)  # the limb's infinite slope, capped
        k = gz * rho * inv_r2 * inz
        dlx = -(gx * w00 + gy * w10) * inv_r - k * drx
        dly = -(gx * w01 + gy * w11) * inv_r - k * dry
        dlr = -(gx * qx + gy * qy) * inv_r2 + k * rho * inv_r
    q = (1.0 - z * z) * sqw  # sqrt(wt)
    A[m, 0] = q * (-(s - bg) * ramp * drx + al * dlx)
    A[m, 1] = q * (-(s - bg) * ramp * dry + al * dly)
    A[m, 2] = q * ((s - bg) * ramp + al * dlr)
    A[m, 3] = q * (1.0 - al)
    A[m, 4] = q * al
    A[m, 5] = q * (al * act * nx)
    A[m, 6] = q * (al * act * ny)
    A[m, 7] = q * (al * act * nz)
    y[m] = q * res


@numba.njit(cache=True)
def _shaded_disc(patch, cx, cy, r, Wh, reach):  # pragma: no cover - compiled
    """Fit of a Lambert-shaded sphere's image on a flat plate to the pixels of
    ``patch`` within ``r + reach`` of the centre (Gauss-Newton, Tukey-weighted so
    that a marker or a highlight does not weigh).

    The model at pixel x, with ``q = Wh (x - c)`` (the expected outline ellipse made
    a circle) and ``rho = |q|``: ``I = bg + alpha (s - bg)``, alpha the edge
    coverage ``clip(r + 0.5 - rho, 0, 1)`` (as the renderer's anti-aliasing), s the
    shading ``amb + max(0, g . n)`` of the sphere's normal
    ``n = (q / r, sqrt(1 - rho^2 / r^2))`` (orthographic: the ball subtends a few
    degrees), g the light's direction times its diffuse strength.  Returns
    ``(theta, converged)``, theta = (cx, cy, r, bg, amb, gx, gy, gz), patch px.

    Every 4th pixel (stride 2, weight 4) until the geometry moves by less than
    ``_SHADED_SWITCH`` (0.5 px) a pass, then every pixel of the rim band
    ``rho >= r - _SHADED_BAND`` (``r - 2``; the edge's ramp,
    the limb's shading next to it and the plate beyond, where the model's derivatives
    with respect to the centre are large) and, for the shading, the band's inside on
    the stride-2 grid only (weight 4; each row's inside columns are stepped over
    without evaluating them), until it moves by less than ``_SHADED_TOL`` (0.03 px).
    The starting plate and ambient levels are the means of the stride-2 grid's pixels
    beyond ``r + 1.5`` (within ``r + reach``) and within ``r - 1.5``.  The
    robust scale is 1.2533 times the mean absolute residual below 3 scales of the
    pass (a Gaussian's sigma), summed in the pass.

    The normal equations are summed by BLAS: each pixel whose Jacobian row has more
    than one non-zero entry stores that row and its residual, scaled by the square
    root of its weight, and ``A^T A``, ``A^T y`` are two matrix products a pass; the
    plate's pixels (only bg's entry, 1) and an unlit inside's (only amb's) are
    summed in scalars.
    """
    h, w = patch.shape
    th = np.zeros(8)
    th[0], th[1], th[2] = cx, cy, r
    i0 = max(int(cy - r - reach - 2), 0)
    i1 = min(int(cy + r + reach + 3), h)
    j0 = max(int(cx - r - reach - 2), 0)
    j1 = min(int(cx + r + reach + 3), w)
    sb, nb, si, ni = 0.0, 0.0, 0.0, 0.0
    # the starting levels from the box's stride-2 grid (the box holds every pixel
    # within r + reach): the fit moves them
    for i in range(i0, i1, 2):
        for j in range(j0, j1, 2):
            # rho = hypot(j - cx, i - cy), compared exactly without computing it
            dx, dy = j - cx, i - cy
            d2 = dx * dx + dy * dy
            if (_dist_vs(d2, dx, dy, r + 1.5) > 0
                    and _dist_vs(d2, dx, dy, r + reach) < 0):
                sb += patch[i, j]
                nb += 1.0
            elif _dist_vs(d2, dx, dy, r - 1.5) < 0:
                si += patch[i, j]
                ni += 1.0
    th[3] = sb / max(nb, 1.0)
    th[4] = si / max(ni, 1.0)
    JTJ = np.zeros((8, 8))
    JTr = np.zeros(8)
    A = np.empty(((i1 - i0) * (j1 - j0), 8))  # sqrt(weight) x the Jacobian's rows
    y = np.empty((i1 - i0) * (j1 - j0))  # sqrt(weight) x their residuals
    # |Wh d| <= s_hi |d|, s_hi the whitener's larger singular value: the band's hole
    t_ = Wh[0, 0] ** 2 + Wh[0, 1] ** 2 + Wh[1, 0] ** 2 + Wh[1, 1] ** 2
    dw = abs(Wh[0, 0] * Wh[1, 1] - Wh[0, 1] * Wh[1, 0])
    s_hi = math.sqrt(0.5 * (t_ + math.sqrt(max(t_ * t_ - 4.0 * dw * dw, 0.0))))
    sig = 1e9
    converged = False
    stride = 2  # every 4th pixel (weight 4) until the geometry settles, then the rim band
    for it in range(30):
        h33, g3, h44, g4 = 0.0, 0.0, 0.0, 0.0  # the plate's and an unlit inside's sums
        m = 0
        cx, cy, r, bg, amb, gx, gy, gz = th[0], th[1], th[2], th[3], th[4], th[5], th[6], th[7]
        n = 0
        sabs, nabs = 0.0, 0  # the absolute residuals below 3 scales: the next scale
        lim_abs = 3.0 * sig
        r_in = r - _SHADED_BAND if stride == 1 else -1.0  # the rim band's inner radius
        hole = (r_in / s_hi) ** 2 if r_in > 0.0 else -1.0
        # per pass: the divisions as reciprocals, the whitener as scalars
        w00, w01, w10, w11 = Wh[0, 0], Wh[0, 1], Wh[1, 0], Wh[1, 1]
        inv_r = 1.0 / r
        inv_r2 = inv_r * inv_r
        inv_c = 1.0 / (4.685 * sig)
        sw1 = float(stride * stride)
        sqw1 = float(stride)
        r_out = r + reach
        r_edge = r + 0.5
        for i in range(i0, i1, stride):
            dy = i - cy
            ha, hb = j1, j1  # the columns certainly within r_in of the centre
            e_in = hole - dy * dy
            if e_in > 0.0:
                sq = math.sqrt(e_in)
                ha, hb = int(math.floor(cx - sq)) + 1, int(math.ceil(cx + sq))
            even = ((i - i0) & 1) == 0
            j = j0
            while j < j1:
                jc = j
                j += stride
                if ha <= jc < hb:  # inside the band: every 4th pixel, or none this row
                    if not even:
                        j = hb
                        continue
                    if (jc - j0) & 1:
                        continue
                    j = min(jc + 2, hb)
                dx = jc - cx
                qx = w00 * dx + w01 * dy
                qy = w10 * dx + w11 * dy
                rho = math.sqrt(qx * qx + qy * qy)
                if rho >= r_out:
                    continue
                sw, sqw = sw1, sqw1
                if rho < r_in:  # inside the band: the stride-2 grid's pixels, weight 4
                    if not even or (jc - j0) & 1:
                        continue
                    sw, sqw = 4.0, 2.0
                al = r_edge - rho
                if al <= 0.0:  # off the ball: the plate, only bg's Jacobian entry (1)
                    res = patch[i, jc] - bg
                    if abs(res) < lim_abs:
                        sabs += abs(res)
                        nabs += 1
                    n += 1
                    z = res * inv_c
                    if z * z < 1.0:
                        wt = (1.0 - z * z) ** 2 * sw
                        g3 += wt * res
                        h33 += wt
                    continue
                al, ramp, ux, uy, nx, ny, nz, act, s = _shaded_at(
                    al, qx, qy, rho, r, inv_r, inv_r2, gx, gy, gz, amb)
                res = patch[i, jc] - (bg + al * (s - bg))
                if abs(res) < lim_abs:
                    sabs += abs(res)
                    nabs += 1
                n += 1
                z = res * inv_c
                if z * z >= 1.0:
                    continue
                wt = (1.0 - z * z) ** 2 * sw
                if ramp == 0.0 and act == 0.0:  # inside, unlit: only amb's entry (1)
                    g4 += wt * res
                    h44 += wt
                    continue
                # alpha's ramp moves with the edge
                _shaded_row(A, y, m, w00, w01, w10, w11, ux, uy, qx, qy, rho, r, inv_r,
                            inv_r2, z, sqw, s, bg, ramp, al, act, nx, ny, nz, gx, gy, gz,
                            res)
                m += 1
        if n < 30:
            return th, False
        if m > 0:
            Am = A[:m]
            JTJ[:, :] = np.dot(Am.T, Am)
            JTr[:] = np.dot(Am.T, y[:m])
        else:
            JTJ[:, :] = 0.0
            JTr[:] = 0.0
        step, big = _shaded_step(JTJ, JTr, h33, g3, h44, g4)
        th += step
        if stride == 2 and big < _SHADED_SWITCH:
            stride = 1
        elif it > 0 and big < _SHADED_TOL:
            converged = True
            break
        sig = max(1.2533 * sabs / max(nabs, 1), 0.5)  # the next pass's scale
    return th, converged


# ---- the tracked shaded-rim ball: edges on rays, then the shaded disc on its rim -----
# rays of the fast path's coarse edge search (every 11.25 degrees)
_FAST_RAYS = 32
# how far either side of the expected radius the rays search, px: the prediction may
# be a few px off (the bench's guesses: up to 3 px a coordinate)
_FAST_REACH = 7.0
# the fast path's rim band: from this far inside the radius, px (the edge's ramp, rho
# in r +- 0.5, and the limb's shading next to it; on 60-100 white on grey windows 1.25
# gave a centre RMS of 0.054 px, the prior's band -- 2 in, 1.5 out, stride 3 -- 0.045
# for ~1.45x the pixels, 1 px 0.058) ...
_FAST_IN = 1.25
# ... to this far outside, px (the plate next to the ball: only bg's entry)
_FAST_OUT = 1.0
# and the disc inside the band on a grid of this stride (weight stride^2): the
# shading's levels, whose geometry derivatives are small there (3: RMS -0.006 px for
# ~15 % more pixels; 6: twice the RMS)
_FAST_INNER = 4
# the fast path's stop: a step of the geometry under this, px (the step is taken;
# 0.15 px: ~0.5 pass fewer, centre RMS 0.058 -> 0.116 px), within this many passes
# (from the rays' circle 2-6, 3.2 on average)
_FAST_TOL = 0.1
_FAST_PASSES = 8
# its least edge contrast on a ray, levels per channel of the channel sum (the last
# fit's limb against its plate): a ray whose limb is about as bright as the plate has
# no edge to find (20 for a BGR frame: 3 noise sigmas of a 3-channel sum at sigma 4)
_FAST_STEP = 20.0 / 3.0
# a dark limb's edge on a ray: where the profile is this fraction of the way from the
# plate to the limb (its ring is ~1 px wide, the lit inside next to it: the dip on a
# bilinear profile is shallower than the limb)
_FAST_DARK = 0.35
# the fit is poor (the full window path decides) when more of its pixels than this
# fraction have zero Tukey weight (a distractor, a marker, glare, an occluder; on
# clean white on grey windows up to ~7 %) ...
_FAST_OUTLIERS = 0.12
# ... or its radius is off the expected one by more than this fraction
_FAST_RADIUS = 0.1
# the prior's fit (after the full window path found such a ball, from its answer): a
# wider band (2 px in, 1.5 out, the inside on a stride-3 grid), to 0.03 px, for the
# shading the fast path starts from and its rays' levels
_PRIOR_IN, _PRIOR_OUT, _PRIOR_INNER = 2.0, 1.5, 3


@numba.njit(cache=True, nogil=True, inline="always")
def _grey_sum(img, i, j):  # pragma: no cover - compiled
    """Sum of the channels of ``img[i, j]`` (H, W, C)."""
    s = 0.0
    for ch in range(img.shape[2]):
        s += img[i, j, ch]
    return s


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear_sum(img, x, y):  # pragma: no cover - compiled
    """Bilinear sample of the channel sum of ``img`` (H, W, C) at (x, y), px; NaN
    outside."""
    j, i = int(math.floor(x)), int(math.floor(y))
    if j < 0 or i < 0 or j + 1 >= img.shape[1] or i + 1 >= img.shape[0]:
        return np.nan
    fx, fy = x - j, y - i
    return ((1.0 - fy) * ((1.0 - fx) * _grey_sum(img, i, j) + fx * _grey_sum(img, i, j + 1))
            + fy * ((1.0 - fx) * _grey_sum(img, i + 1, j) + fx * _grey_sum(img, i + 1, j + 1)))


@numba.njit(cache=True, nogil=True)
def _ray_edges(img, pu, pv, th, nray, reach, ex, ey):  # pragma: no cover - compiled
    """Edge points of a shaded ball like ``th`` (the last fit: cx, cy, r, bg, amb, gx,
    gy, gz, channel sums) on ``nray`` rays from (pu, pv), px of ``img`` (H, W, C).

    The ray's limb (``amb + max(0, g . u)``, u the ray's direction, nz = 0) is brighter
    or darker than the plate by ``step``; rays with ``|step| < C _FAST_STEP`` (C the
    channels) are skipped.  Along each other ray the channel sum is sampled
    bilinearly every 1 px
    from ``r + reach`` inward: the plate's level is the mean of the 3 outermost
    samples, and the edge is where the profile first crosses half-way from it to the
    limb with the next sample in off the plate by as much too, either way (not a noise
    spike; a dark limb's ring may be 1 px wide, the lit inside next to it); there the crossing
    is found again on samples 0.5 px apart (the last one going in, linear
    interpolation).  Returns the number of edge points written to (ex, ey), -1 when a
    sample falls outside the image."""
    H, W = img.shape[0], img.shape[1]
    r, bg, amb, gx, gy = th[2], th[3], th[4], th[5], th[6]
    min_step = _FAST_STEP * img.shape[2]
    t_lo = max(r - reach, 1.0)
    t_hi = r + reach
    ne = 0
    for k in range(nray):
        a = 2.0 * math.pi * k / nray
        c, s = math.cos(a), math.sin(a)
        step = amb + max(0.0, gx * c + gy * s) - bg
        if abs(step) < min_step:
            continue
        # the ray's ends inside the image: every sample between is
        for t in (t_lo, t_hi):
            x, y = pu + t * c, pv + t * s
            if x < 0.0 or y < 0.0 or x > W - 2.0 or y > H - 2.0:
                return -1
        ob = 0.0
        for m in range(3):
            t = t_hi - m
            ob += _bilinear_sum(img, pu + t * c, pv + t * s)
        ob /= 3.0
        # a dark limb is a ring ~1 px wide (the lit inside next to it), its dip on the
        # bilinear profile shallower than the limb: a third of the way for it
        f = 0.5 if step > 0.0 else _FAST_DARK
        level = ob + f * step
        half = f * abs(step)
        sg = 1.0 if step > 0.0 else -1.0
        t = t_hi - 3.0
        cur = _bilinear_sum(img, pu + t * c, pv + t * s)
        while t - 1.0 >= t_lo:
            nxt = _bilinear_sum(img, pu + (t - 1.0) * c, pv + (t - 1.0) * s)
            # beyond the level at t, and off the plate (either way: a dark limb's ring
            # may be 1 px wide, the lit inside next to it) at t - 1: crossed between
            # t + 1 and t
            if (cur - level) * sg > 0.0 and abs(nxt - ob) > half:
                te = t + 0.5
                b0 = _bilinear_sum(img, pu + (t + 1.0) * c, pv + (t + 1.0) * s)
                for q in range(1, 4):
                    tq = t + 1.0 - 0.5 * q
                    b1 = _bilinear_sum(img, pu + tq * c, pv + tq * s)
                    if (b0 - level) * sg <= 0.0 < (b1 - level) * sg:
                        te = tq + 0.5 - 0.5 * (b0 - level) / (b0 - b1)
                    b0 = b1
                ex[ne], ey[ne] = pu + te * c, pv + te * s
                ne += 1
                break
            t -= 1.0
            cur = nxt
    return ne

@numba.njit(cache=True, nogil=True)
def _ray_centre(ex, ey, ne, pu, pv, r):  # pragma: no cover - compiled
    """Robust centre of a circle of radius ``r`` through the edge points (ex, ey)[:ne],
    from (pu, pv): Gauss-Newton on the distances ``|p - c| - r``, plain for 3 passes,
    then 3 more Tukey-weighted (1.5 px).  Returns (cx, cy, points within 1 px)."""
    cx, cy = pu, pv
    for it in range(6):
        a00, a01, a11, b0, b1 = 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(ne):
            dx, dy = ex[k] - cx, ey[k] - cy
            d = math.sqrt(dx * dx + dy * dy)
            if d <= 0.0:
                continue
            ux, uy = dx / d, dy / d
            res = d - r
            wt = 1.0
            if it >= 3:
                z = res / 1.5
                if z * z >= 1.0:
                    continue
                wt = (1.0 - z * z) ** 2
            # d res / d c = -u
            a00 += wt * ux * ux
            a01 += wt * ux * uy
            a11 += wt * uy * uy
            b0 += wt * ux * res
            b1 += wt * uy * res
        det = a00 * a11 - a01 * a01
        if not det > 1e-9:
            return cx, cy, 0
        cx += (a11 * b0 - a01 * b1) / det
        cy += (a00 * b1 - a01 * b0) / det
    m = 0
    for k in range(ne):
        if abs(math.sqrt((ex[k] - cx) ** 2 + (ey[k] - cy) ** 2) - r) < 1.0:
            m += 1
    return cx, cy, m

@numba.njit(cache=True, nogil=True)
def _band_fit(img, th, Wh, band_in, band_out, inner, maxit, tol, sig, A, y):  # pragma: no cover
    """:func:`_shaded_disc`'s model fitted to the channel sums of ``img`` (H, W, C), px,
    from ``th`` = (cx, cy, r, bg, amb, gx, gy, gz) (updated in place): every pixel of
    the rim band ``r - band_in <= rho <= r + band_out`` about the current estimate
    (rho = |Wh (x - c)|) and the disc inside it on an ``inner`` grid (weight
    ``inner^2``).  Gauss-Newton, Tukey-weighted from the robust scale ``sig``
    (channel-sum levels) on, the geometry's step capped at 1 px, until it is under
    ``tol`` (the step taken) or after ``maxit`` passes.  Returns (converged, passes,
    pixels, pixels of zero weight, the last robust scale) of the last pass; the scale
    is 1.2533 times the mean absolute residual below 3 scales."""
    H, W = img.shape[0], img.shape[1]
    w00, w01, w10, w11 = Wh[0, 0], Wh[0, 1], Wh[1, 0], Wh[1, 1]
    t_ = w00 * w00 + w01 * w01 + w10 * w10 + w11 * w11
    dw = abs(w00 * w11 - w01 * w10)
    root = math.sqrt(max(t_ * t_ - 4.0 * dw * dw, 0.0))
    s_hi = math.sqrt(0.5 * (t_ + root))  # |Wh d| <= s_hi |d|
    s_lo = math.sqrt(max(0.5 * (t_ - root), 1e-12))  # |Wh d| >= s_lo |d|
    cap = A.shape[0]
    sw_in = float(inner * inner)
    sq_in = float(inner)
    converged = False
    n, nzero, it = 0, 0, 0
    for it in range(maxit):
        cx, cy, r, bg, amb, gx, gy, gz = th[0], th[1], th[2], th[3], th[4], th[5], th[6], th[7]
        if not r > 2.0 or not sig > 0.0:  # no ball of this size (or a degenerate scale)
            return False, it + 1, n, nzero, sig
        ro, ri = r + band_out, r - band_in
        Ro = ro / s_lo  # the band's outer and inner radii in image px, bounding
        Ri = ri / s_hi
        i0, i1 = max(int(math.floor(cy - Ro)), 0), min(int(math.ceil(cy + Ro)) + 1, H)
        inv_r = 1.0 / r
        inv_r2 = inv_r * inv_r
        inv_c = 1.0 / (4.685 * sig)
        lim_abs = 3.0 * sig
        r_edge = r + 0.5
        sabs, nabs = 0.0, 0
        h33, g3, h44, g4 = 0.0, 0.0, 0.0, 0.0
        m, n, nzero = 0, 0, 0
        for i in range(i0, i1):
            dy = i - cy
            e_out = Ro * Ro - dy * dy
            if e_out < 0.0:
                continue
            so = math.sqrt(e_out)
            ja, jb = max(int(math.ceil(cx - so)), 0), min(int(math.floor(cx + so)) + 1, W)
            ha, hb = jb, jb  # the columns certainly inside the band's hole
            e_in = Ri * Ri - dy * dy
            if ri > 0.0 and e_in > 0.0:
                sq = math.sqrt(e_in)
                ha, hb = int(math.floor(cx - sq)) + 1, int(math.ceil(cx + sq))
            on_grid = (i % inner) == 0
            j = ja
            while j < jb:
                jc = j
                j += 1
                if ha <= jc < hb:  # the hole: its grid's pixels only
                    if not on_grid:
                        j = hb
                        continue
                    if jc % inner:
                        j = jc + (inner - jc % inner)
                        continue
                    j = min(jc + inner, hb)
                dx = jc - cx
                qx = w00 * dx + w01 * dy
                qy = w10 * dx + w11 * dy
                rho = math.sqrt(qx * qx + qy * qy)
                if rho > ro:
                    continue
                sw, sqw = 1.0, 1.0
                if rho < ri:
                    if not on_grid or jc % inner:
                        continue
                    sw, sqw = sw_in, sq_in
                val = _grey_sum(img, i, jc)
                n += 1
                al = r_edge - rho
                if al <= 0.0:  # off the ball: the plate, only bg's Jacobian entry (1)
                    res = val - bg
                    if abs(res) < lim_abs:
                        sabs += abs(res)
                        nabs += 1
                    z = res * inv_c
                    if z * z >= 1.0:
                        nzero += 1
                        continue
                    wt = (1.0 - z * z) ** 2 * sw
                    g3 += wt * res
                    h33 += wt
                    continue
                al, ramp, ux, uy, nx, ny, nz, act, s = _shaded_at(
                    al, qx, qy, rho, r, inv_r, inv_r2, gx, gy, gz, amb)
                res = val - (bg + al * (s - bg))
                if abs(res) < lim_abs:
                    sabs += abs(res)
                    nabs += 1
                z = res * inv_c
                if z * z >= 1.0:
                    nzero += 1
                    continue
                wt = (1.0 - z * z) ** 2 * sw
                if ramp == 0.0 and act == 0.0:  # inside, unlit: only amb's entry (1)
                    g4 += wt * res
                    h44 += wt
                    continue
                if m >= cap:  # more rows than the scratch holds: not a ball of this size
                    return False, it + 1, n, nzero, sig
                _shaded_row(A, y, m, w00, w01, w10, w11, ux, uy, qx, qy, rho, r, inv_r,
                            inv_r2, z, sqw, s, bg, ramp, al, act, nx, ny, nz, gx, gy, gz,
                            res)
                m += 1
        if n < 30 or m < 8:
            return False, it + 1, n, nzero, sig
        JTJ = np.dot(A[:m].T, A[:m])
        JTr = np.dot(A[:m].T, y[:m])
        step, big = _shaded_step(JTJ, JTr, h33, g3, h44, g4)
        th += step
        sig = max(1.2533 * sabs / max(nabs, 1), 0.5)
        if it > 0 and big < tol:
            converged = True
            break
    return converged, it + 1, n, nzero, sig



@numba.njit(cache=True, nogil=True)
def _fast_prior(img, cx, cy, r, Wh, A, y):  # pragma: no cover - compiled
    """The fast path's prior: the shaded disc fitted to the channel sums of ``img``
    (H, W, C) about a ball found at (cx, cy), radius r (px of ``img``), on the band
    ``_PRIOR_IN`` / ``_PRIOR_OUT`` / ``_PRIOR_INNER``, from the plate's and the
    inside's mean levels (the stride-3 pixels 1-3 px beyond r and within r - 2) and no
    diffuse light, to 0.03 px.  Returns (theta, converged, robust scale)."""
    H, W = img.shape[0], img.shape[1]
    th = np.zeros(8)
    th[0], th[1], th[2] = cx, cy, r
    sb, nb, si, ni = 0.0, 0.0, 0.0, 0.0
    for i in range(max(int(cy - r - 4), 0), min(int(cy + r + 5), H), 3):
        for j in range(max(int(cx - r - 4), 0), min(int(cx + r + 5), W), 3):
            d = math.sqrt((j - cx) ** 2 + (i - cy) ** 2)
            if r + 1.0 < d < r + 3.0:
                sb += _grey_sum(img, i, j)
                nb += 1.0
            elif d < r - 2.0:
                si += _grey_sum(img, i, j)
                ni += 1.0
    if nb == 0.0 or ni == 0.0:
        return th, False, 0.0
    th[3], th[4] = sb / nb, si / ni
    conv, _, _, _, sig = _band_fit(img, th, Wh, _PRIOR_IN, _PRIOR_OUT, _PRIOR_INNER, 30, 0.03,
                                   1e9, A, y)
    return th, conv, sig


@numba.njit(cache=True, nogil=True)
def _fast_track(img, pu, pv, ou, ov, prior, psig, rgrid, wgrid, gu_last, gv_last, scale,
                amin, amax, A, y):  # pragma: no cover - compiled
    """The tracked window of a ball whose shaded rim is darker than the plate, in one
    call: edge points on ``_FAST_RAYS`` rays from the prediction (pu, pv), px of ``img``
    (H, W, C) (:func:`_ray_edges`, with the levels of ``prior``, the last prior fit, its
    centre in full px, and its radius scaled to the one the camera model expects at the
    prediction), the
    centre of a circle of that radius through them (:func:`_ray_centre`), then the
    shaded disc fitted on the rim band from there (:func:`_band_fit`, ``_FAST_IN`` /
    ``_FAST_OUT`` / ``_FAST_INNER``, to ``_FAST_TOL``), its whitener and size ratio
    from the sensor grids at full px (``img``'s origin ou, ov).

    Returns (status, u, v, r, size ratio), u, v full px.  Status 0: found; otherwise
    the full window path decides: 1 a ray leaves the image, 2 fewer than 6 edges, 3
    fewer than 6 (or half of the edges) within 1 px of the circle, 4 the fit did not
    converge, 5 more than ``_FAST_OUTLIERS`` of its pixels rejected, 6 its radius
    more than ``_FAST_RADIUS`` off the expected one or outside (amin, amax), 7 its rim
    not darker than its plate (by a robust sigma, as ``BallDetector._shaded``) or its
    robust scale more than
    twice the prior's (+3), 8 its centre more than 1.5 px from the rays' circle."""
    nan = np.nan
    th = prior.copy()
    r = prior[2]
    if scale > 0.0:  # the radius the camera expects here, relative to the prior's place
        r_here = _grid_at(rgrid, gu_last, gv_last, pu + ou, pv + ov)[0]
        r_there = _grid_at(rgrid, gu_last, gv_last, prior[0], prior[1])[0]
        if math.isfinite(r_here) and math.isfinite(r_there) and r_there > 0.0:
            r = prior[2] * r_here / r_there
    th[2] = r
    ex = np.empty(_FAST_RAYS)
    ey = np.empty(_FAST_RAYS)
    ne = _ray_edges(img, pu, pv, th, _FAST_RAYS, _FAST_REACH, ex, ey)
    if ne < 0:
        return 1, nan, nan, nan, nan
    if ne < 6:
        return 2, nan, nan, nan, nan
    cx, cy, m = _ray_centre(ex, ey, ne, pu, pv, r)
    if m < 6 or m < 0.5 * ne:
        return 3, nan, nan, nan, nan
    th[0], th[1] = cx, cy
    Wh = _whitener_nb(wgrid, gu_last, gv_last, cx + ou, cy + ov)
    conv, _, n, nzero, sig = _band_fit(img, th, Wh, _FAST_IN, _FAST_OUT, _FAST_INNER,
                                       _FAST_PASSES, _FAST_TOL, psig, A, y)
    if not conv:
        return 4, nan, nan, nan, nan
    if nzero > _FAST_OUTLIERS * n:
        return 5, nan, nan, nan, nan
    rr = th[2]
    if abs(rr - r) > _FAST_RADIUS * r or not amin <= rr <= amax:
        return 6, nan, nan, nan, nan
    if th[4] > th[3] - max(sig, 3.0) or sig > 2.0 * psig + 3.0:
        return 7, nan, nan, nan, nan
    if (th[0] - cx) ** 2 + (th[1] - cy) ** 2 > 1.5 * 1.5:
        return 8, nan, nan, nan, nan
    u, v = th[0] + ou, th[1] + ov
    return 0, u, v, rr, _sized_nb(u, v, rr, rgrid, gu_last, gv_last, scale)

@numba.njit(cache=True, nogil=True)
def _grid_at(grid, gu_last, gv_last, u, v):  # pragma: no cover - compiled
    """Bilinear interpolation of the 33 x 25 sensor grid ``grid`` (25, 33, ...) at
    pixel (u, v), flattened to 1-D."""
    x = min(max(u / gu_last * 32.0, 0.0), 32.0)
    y = min(max(v / gv_last * 24.0, 0.0), 24.0)
    j, i = min(int(x), 31), min(int(y), 23)
    fx, fy = x - j, y - i
    a = grid[i, j].ravel()
    b = grid[i, j + 1].ravel()
    c = grid[i + 1, j].ravel()
    d = grid[i + 1, j + 1].ravel()
    out = np.empty(a.size)
    for k in range(a.size):
        out[k] = (1 - fy) * ((1 - fx) * a[k] + fx * b[k]) + fy * ((1 - fx) * c[k] + fx * d[k])
    return out


_EDGE_POINTS = 48  # least number of sub-pixel edge points a clean outline's fit samples


@numba.njit(cache=True)
def _edge_fit_nb(patch, cnt, gx0, gy0, rgrid, wgrid, gu_last, gv_last):  # pragma: no cover
    """``BallDetector._edge_fit`` in one call: a Kasa circle through the contour
    points ``cnt`` (n, 1, 2), the whitener expected there (interpolated in
    ``wgrid``; the identity when it is empty or undefined), :func:`_edge_circle`, and
    the expected radius there (``rgrid``; NaN when empty).  Returns
    (cx, cy, r, number of edge points, expected radius), patch px."""
    n = cnt.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    for k in range(n):
        x[k] = cnt[k, 0, 0]
        y[k] = cnt[k, 0, 1]
    # the edge points along the normals at every step-th outline point: at least
    # _EDGE_POINTS of them (the profiles are most of the fit's time)
    step = max(1, n // _EDGE_POINTS)
    P = np.empty(((n + step - 1) // step, 2))
    for k in range(P.shape[0]):  # element by element: see kernels._put_row
        P[k, 0] = x[k * step]
        P[k, 1] = y[k * step]
    c0, c1, r0 = _kasa_nb(x, y, np.ones(n, np.bool_))
    Wh = np.eye(2)
    if wgrid.shape[0] > 1:
        wv = _grid_at(wgrid, gu_last, gv_last, c0 + gx0, c1 + gy0)
        if np.all(np.isfinite(wv)):
            Wh[0, 0], Wh[0, 1], Wh[1, 0], Wh[1, 1] = wv[0], wv[1], wv[2], wv[3]
    u, v, rr, ne = _edge_circle(patch, P, c0, c1, r0 + 0.5, Wh)
    r_exp = np.nan
    if rgrid.shape[0] > 1:
        r_exp = _grid_at(rgrid, gu_last, gv_last, u + gx0, v + gy0)[0]
    return u, v, rr, ne, r_exp


_FLT_EPSILON = 1.1920928955078125e-07  # C's FLT_EPSILON, as OpenCV's Otsu and moments use it


@numba.njit(cache=True, nogil=True)
def _otsu(hist, total):  # pragma: no cover - compiled
    """Otsu's threshold of a 256-bin histogram of ``total`` pixels: OpenCV's
    ``THRESH_OTSU`` for 8-bit images, the same arithmetic in the same order (so the
    same level)."""
    scale = 1.0 / total
    mu = 0.0
    for i in range(256):
        mu += i * float(hist[i])
    mu *= scale
    mu1, q1, max_sigma, max_val = 0.0, 0.0, 0.0, 0
    # below the first occupied bin q1 = 0 and above the last q2 ~ 0: both are skipped
    # by the test below, so only the occupied range is run through
    first, last = 0, 255
    while first < 255 and hist[first] == 0:
        first += 1
    while last > first and hist[last] == 0:
        last -= 1
    for i in range(first, last + 1):
        p_i = hist[i] * scale
        mu1 *= q1
        q1 += p_i
        q2 = 1.0 - q1
        if min(q1, q2) < _FLT_EPSILON or max(q1, q2) > 1.0 - _FLT_EPSILON:
            continue
        mu1 = (mu1 + i * p_i) / q1
        mu2 = (mu - q1 * mu1) / q2
        sigma = q1 * q2 * (mu1 - mu2) * (mu1 - mu2)
        if sigma > max_sigma:
            max_sigma, max_val = sigma, i
    return max_val


@numba.njit(cache=True, nogil=True)
def _hist_otsu(img):  # pragma: no cover - compiled
    """The 256-bin histogram of the uint8 image ``img`` (h, w) and its Otsu level
    (:func:`_otsu`: the binary image is ``img > level``)."""
    h, w = img.shape
    hist = np.zeros(256, np.int64)
    for i in range(h):
        for j in range(w):
            hist[img[i, j]] += 1
    return hist, _otsu(hist, h * w)


@numba.njit(cache=True, nogil=True)
def _ball_map_otsu(px, out, min_d2):  # pragma: no cover - compiled
    """:func:`_ball_map` of the window ``px`` into ``out``, then its histogram's Otsu
    level (``cv2.threshold(..., THRESH_OTSU)``'s: the binary image is ``out > level``).
    Returns (colour contrast, level, pixels above it, their sum)."""
    contrast = _ball_map(px, out, min_d2)
    hist, level = _hist_otsu(out)
    nfg, sfg = 0, 0
    for k in range(level + 1, 256):
        nfg += hist[k]
        sfg += k * hist[k]
    return contrast, level, nfg, sfg


@numba.njit(cache=True, nogil=True)
def _contour_moments(cnt):  # pragma: no cover - compiled
    """Polygon moments of a contour (n, 1, 2) of integer points, as ``cv2.moments``
    computes them (Green's theorem, the same arithmetic in the same order, so the same
    bits): (m00, m10, m01, mu20, mu11, mu02), px powers; all 0 for a zero area."""
    n = cnt.shape[0]
    a00, a10, a01, a20, a11, a02 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    xi_1, yi_1 = float(cnt[n - 1, 0, 0]), float(cnt[n - 1, 0, 1])
    for k in range(n):
        xi, yi = float(cnt[k, 0, 0]), float(cnt[k, 0, 1])
        xi2, yi2 = xi * xi, yi * yi
        dxy = xi_1 * yi - xi * yi_1
        xii_1, yii_1 = xi_1 + xi, yi_1 + yi
        a00 += dxy
        a10 += dxy * xii_1
        a01 += dxy * yii_1
        a20 += dxy * (xi_1 * xii_1 + xi2)
        a11 += dxy * (xi_1 * (yii_1 + yi_1) + xi * (yii_1 + yi))
        a02 += dxy * (yi_1 * yii_1 + yi2)
        xi_1, yi_1 = xi, yi
    if abs(a00) <= _FLT_EPSILON:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    sg = 1.0 if a00 > 0 else -1.0
    m00, m10, m01 = a00 * (sg * 0.5), a10 * (sg / 6.0), a01 * (sg / 6.0)
    m20, m11, m02 = a20 * (sg / 12.0), a11 * (sg / 24.0), a02 * (sg / 12.0)
    inv = 1.0 / m00
    mcx, mcy = m10 * inv, m01 * inv
    mu20, mu11, mu02 = m20 - m10 * mcx, m11 - m10 * mcy, m02 - m01 * mcy
    return m00, m10, m01, mu20, mu11, mu02


@numba.njit(cache=True, nogil=True)
def _clean_fit(patch, cnt, gx0, gy0, rgrid, wgrid, gu_last, gv_last, amin, amax,
               max_spread):  # pragma: no cover - compiled
    """``BallDetector._blob``'s clean-outline path on a ball map in one call: the
    outline ``cnt`` (n, 1, 2) off the window's edge, its polygon moments (OpenCV's
    ``cv2.moments`` of a contour, the same arithmetic), a round outline
    (:func:`_ellipse_spread` at most ``max_spread``) of an accepted size, then
    :func:`_edge_fit_nb` on ``patch`` (the map).  Returns (status, cx, cy, r, expected
    radius), patch px: status 0 when all of it holds; 2 when the outline is not round
    (spread above ``max_spread``) and not larger than ``amax`` (``_blob`` then fits a
    circle to its outline: :func:`_partial_nb`); 1 in every other case (the caller
    takes the general path)."""
    h, w = patch.shape
    n = cnt.shape[0]
    xmin, xmax, ymin, ymax = cnt[0, 0, 0], cnt[0, 0, 0], cnt[0, 0, 1], cnt[0, 0, 1]
    for k in range(n):
        xmin, xmax = min(xmin, cnt[k, 0, 0]), max(xmax, cnt[k, 0, 0])
        ymin, ymax = min(ymin, cnt[k, 0, 1]), max(ymax, cnt[k, 0, 1])
    if xmin <= 0 or ymin <= 0 or xmax + 1 >= w or ymax + 1 >= h:
        return 1, 0.0, 0.0, 0.0, 0.0
    m00, m10, m01, mu20, mu11, mu02 = _contour_moments(cnt)
    area = m00
    if area < 3:
        return 1, 0.0, 0.0, 0.0, 0.0
    cx, cy = m10 / area, m01 / area
    cxx, cyy, cxy = mu20 / area, mu02 / area, mu11 / area
    det = cxx * cyy - cxy * cxy
    if det <= 0:
        return 1, 0.0, 0.0, 0.0, 0.0
    r_eq = 2.0 * det**0.25 + 0.5
    if not _ellipse_spread(cnt, cx, cy, cxx, cyy, cxy) <= max_spread:
        # not round (a marker or another blob touching the ball): _blob's partial fit
        return (1 if r_eq > amax else 2), 0.0, 0.0, 0.0, 0.0
    if not amin <= r_eq <= amax:
        return 1, 0.0, 0.0, 0.0, 0.0
    u, v, rr, ne, r_exp = _edge_fit_nb(patch, cnt, gx0, gy0, rgrid, wgrid, gu_last, gv_last)
    if ne < 12 or not amin <= rr <= amax:
        return 1, 0.0, 0.0, 0.0, 0.0
    return 0, u, v, rr, r_exp


_NO_GRID = np.full((1, 1, 1), np.nan)
_NO_WHITEN = np.full((1, 1, 2, 2), np.nan)
_NO_COLOUR = np.zeros(3)
_LAB_WEIGHT = np.array([0.5, 1.0, 1.0])  # colour distance to the model: lightness counts half

# OpenCV's chain-code directions (x right, y down): 0 east, then counter-clockwise on screen
_D8X = (1, 1, 0, -1, -1, -1, 0, 1)
_D8Y = (0, -1, -1, -1, 0, 1, 1, 1)
_RANSAC_ROWS = 512  # outlines of up to 511 points take the compiled partial fit


@numba.njit(cache=True, nogil=True)
def _trace_outer(pb, pw, y0, x0, out):  # pragma: no cover - compiled
    """The outer border of the 8-connected blob whose first pixel in raster order is
    (x0, y0), into ``out`` (m, 1, 2) as (x, y): Suzuki and Abe's border following as
    ``cv2.findContours(..., CHAIN_APPROX_NONE)`` runs it (the same points in the same
    order).  ``pb``: the binary image (non-zero: foreground) with a background border of
    1 px, flattened, rows of ``pw`` pixels.  Returns the number of points, -1 when
    ``out`` is too short."""
    dl = np.empty(16, np.int64)  # the eight neighbours' offsets in pb, twice
    for s in range(8):
        dl[s] = _D8Y[s] * pw + _D8X[s]
        dl[s + 8] = dl[s]
    i0 = (y0 + 1) * pw + x0 + 1
    s_end = 4
    s = 4
    while True:  # the first neighbour, turning clockwise from the west
        s = (s - 1) & 7
        if pb[i0 + dl[s]] != 0 or s == s_end:
            break
    if s == s_end:  # a single pixel
        out[0, 0, 0], out[0, 0, 1] = x0, y0
        return 1
    i1 = i0 + dl[s]
    i3 = i0
    x, y = x0, y0
    n = 0
    while True:
        i4 = i3
        while s < 15:  # the next border pixel, turning counter-clockwise
            s += 1
            i4 = i3 + dl[s]
            if pb[i4] != 0:
                break
        s &= 7
        if n >= out.shape[0]:
            return -1
        out[n, 0, 0], out[n, 0, 1] = x, y
        n += 1
        x += _D8X[s]
        y += _D8Y[s]
        if i4 == i0 and i3 == i1:
            return n
        i3 = i4
        s = (s + 4) & 7


@numba.njit(cache=True, nogil=True)
def _union(parent, a, b):  # pragma: no cover - compiled
    ra, rb = _find_root(parent, a), _find_root(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@numba.njit(cache=True, nogil=True)
def _largest_outline(img, level):  # pragma: no cover - compiled
    """The outline of the binary image ``img > level`` that ``cv2.findContours(binary,
    RETR_EXTERNAL, CHAIN_APPROX_NONE)`` then
    ``max(..., key=cv2.contourArea)`` gives, when that choice is certain: the
    8-connected blobs (one pass over the runs of each row, union-find), the largest by
    pixel count traced from its first pixel (:func:`_trace_outer`), kept when its
    outline's area is larger than every other blob's bounding box of pixel centres (a
    bound on any outline's area; a blob inside another's hole, which RETR_EXTERNAL
    skips, fails it).  Returns (outline (n, 1, 2) int32, n); n = 0 when there is no
    blob or the choice is not certain."""
    h, w = img.shape
    cap = h * ((w + 1) // 2) + 2  # runs are separated by background
    parent = np.empty(cap, np.int32)
    count = np.empty(cap, np.int32)
    left = np.empty(cap, np.int32)
    right = np.empty(cap, np.int32)
    top = np.empty(cap, np.int32)
    bottom = np.empty(cap, np.int32)
    first_x = np.empty(cap, np.int32)
    prev = np.zeros(w, np.int32)  # the labels of the row above
    cur = np.zeros(w, np.int32)
    pw = w + 2
    pb = np.zeros((h + 2) * pw, np.uint8)  # binary with a border of background
    n = 0
    for i in range(h):
        j = 0
        while j < w:
            if img[i, j] <= level:
                cur[j] = 0
                j += 1
                continue
            j0 = j
            while j < w and img[i, j] > level:
                pb[(i + 1) * pw + j + 1] = 1
                j += 1
            j1 = j - 1  # the run j0..j1 touches the row above at j0 - 1 .. j1 + 1
            m = 0
            for jj in range(max(j0 - 1, 0), min(j1 + 2, w)):
                q = prev[jj]
                if q != 0 and q != m:
                    if m == 0:
                        m = q
                    else:
                        _union(parent, m, q)
            if m == 0:  # a new blob; its first pixel in raster order
                n += 1
                m = n
                parent[m] = m
                count[m] = 0
                left[m], right[m], top[m], bottom[m] = j0, j1, i, i
                first_x[m] = j0
            for jj in range(j0, j1 + 1):
                cur[jj] = m
            count[m] += j1 - j0 + 1
            left[m] = min(left[m], j0)
            right[m] = max(right[m], j1)
            bottom[m] = i
        prev, cur = cur, prev
    empty = np.zeros((0, 1, 2), np.int32)
    if n == 0:
        return empty, 0
    # roots are the smallest labels: one pass in order resolves every label, and a
    # root, the first label its blob got, was made at the blob's first pixel
    for lb in range(1, n + 1):
        r = parent[parent[lb]]
        parent[lb] = r
        if r != lb:
            count[r] += count[lb]
            left[r] = min(left[r], left[lb])
            right[r] = max(right[r], right[lb])
            top[r] = min(top[r], top[lb])
            bottom[r] = max(bottom[r], bottom[lb])
    best = 0
    for lb in range(1, n + 1):
        if parent[lb] == lb and (best == 0 or count[lb] > count[best]):
            best = lb
    cnt = np.empty((4 * count[best] + 4, 1, 2), np.int32)
    m = _trace_outer(pb, pw, top[best], first_x[best], cnt)
    if m < 0:
        return empty, 0
    a2 = 0
    xp, yp = cnt[m - 1, 0, 0], cnt[m - 1, 0, 1]
    for k in range(m):  # twice the polygon's area (cv2.contourArea's shoelace)
        x, y = cnt[k, 0, 0], cnt[k, 0, 1]
        a2 += xp * y - yp * x
        xp, yp = x, y
    a2 = abs(a2)
    for lb in range(1, n + 1):
        if parent[lb] == lb and lb != best:
            if 2 * (right[lb] - left[lb]) * (bottom[lb] - top[lb]) >= a2:
                return empty, 0
    return cnt[:m], m


@numba.njit(cache=True, nogil=True)
def _sized_nb(u, v, r, rgrid, gu_last, gv_last, scale):  # pragma: no cover - compiled
    """``BallDetector._sized``'s size ratio of a ball of radius r at full px (u, v);
    NaN with no camera (``scale`` 0) or outside the grid."""
    if scale <= 0:
        return np.nan
    r_exp = _grid_at(rgrid, gu_last, gv_last, u, v)[0]
    if not math.isfinite(r_exp):
        return np.nan
    return r / (r_exp * scale)


@numba.njit(cache=True, nogil=True)
def _whitener_nb(wgrid, gu_last, gv_last, u, v):  # pragma: no cover - compiled
    """``BallDetector._whitener`` at full px (u, v): the identity with no camera."""
    Wh = np.eye(2)
    if wgrid.shape[0] > 1:
        wv = _grid_at(wgrid, gu_last, gv_last, u, v)
        if np.all(np.isfinite(wv)):
            Wh[0, 0], Wh[0, 1], Wh[1, 0], Wh[1, 1] = wv[0], wv[1], wv[2], wv[3]
    return Wh


@numba.njit(cache=True, nogil=True)
def _dilate2(patch, level, out):  # pragma: no cover - compiled
    """``cv2.dilate(patch > level, np.ones((3, 3)), iterations=2)`` as 0/1 into ``out``
    (h, w): a pixel is set where a pixel above ``level`` lies within 2 px in x and y (two
    3 x 3 dilations are one 5 x 5, and OpenCV's default border adds nothing).  Each row's
    pixels above the level within 2 columns are counted (a row padded by 2 empty pixels
    each side), and those counts summed over the 5 rows about each output row (a ring of
    5 rows' counts)."""
    h, w = patch.shape
    pad = np.zeros(w + 4, np.int32)
    ring = np.zeros((5, w), np.int32)
    col = np.zeros(w, np.int32)  # the counts of the rows within 2 of the output row
    for i in range(-2, h):
        k = i + 2  # the row that comes within reach
        if k < h:
            for j in range(w):
                pad[j + 2] = 1 if patch[k, j] > level else 0
            r = ring[k % 5]
            for j in range(w):
                r[j] = pad[j] + pad[j + 1] + pad[j + 2] + pad[j + 3] + pad[j + 4]
                col[j] += r[j]
        if i >= 0:
            for j in range(w):
                out[i, j] = 1 if col[j] > 0 else 0
            if i >= 2:  # row i - 2 leaves the reach of the next output row
                r = ring[(i - 2) % 5]
                for j in range(w):
                    col[j] -= r[j]
    return out


@numba.njit(cache=True, nogil=True)
def _track_grey(patch, gx0, gy0, rgrid, gu_last, gv_last, scale, min_contrast, amin, amax,
                max_round, soft_level):  # pragma: no cover - compiled
    """``BallDetector._blob`` on a grey window ``patch`` (h, w) in one call, for the case
    it settles in nearly every tracked frame: Otsu's binary image (:func:`_otsu`), its
    single certain largest outline (:func:`_largest_outline`, ``cv2.findContours``'s),
    off the window's edge, round, of an accepted size, then the soft moments of
    ``BallDetector._soft_centre`` on the binary image dilated twice (:func:`_dilate2`)
    and ``_sized``'s ratio -- the same arithmetic in the same order, so the same bits.
    The gates are the detector's ``min_contrast``, ``amin``, ``amax``, ``max_roundness``
    and ``soft_level``, read at each call.  Returns (status, u,
    v, radius, size ratio), full px: status 0 found; 1 for every other case (no blob,
    too little contrast, an outline cut by the window or not round, a size out of range,
    an uncertain largest blob), which the general path (``_blob``) answers."""
    nan = np.nan
    h, w = patch.shape
    hist, level = _hist_otsu(patch)
    nfg, sfg, sall = 0, 0, 0
    for k in range(256):
        sall += k * hist[k]
        if k > level:
            nfg += hist[k]
            sfg += k * hist[k]
    if nfg == 0:
        return 1, nan, nan, nan, nan
    # cv2.mean's values (the sum times the reciprocal of the count), then _blob's
    # plate level from them
    fg = sfg * (1.0 / nfg)
    total = sall * (1.0 / (h * w))
    bg = (total * (h * w) - fg * nfg) / max(h * w - nfg, 1)
    if fg - bg < min_contrast:
        return 1, nan, nan, nan, nan
    cnt, n = _largest_outline(patch, level)
    if n == 0:
        return 1, nan, nan, nan, nan
    xmin, xmax, ymin, ymax = cnt[0, 0, 0], cnt[0, 0, 0], cnt[0, 0, 1], cnt[0, 0, 1]
    for k in range(n):
        xmin, xmax = min(xmin, cnt[k, 0, 0]), max(xmax, cnt[k, 0, 0])
        ymin, ymax = min(ymin, cnt[k, 0, 1]), max(ymax, cnt[k, 0, 1])
    if xmin <= 0 or ymin <= 0 or xmax + 1 >= w or ymax + 1 >= h:
        return 1, nan, nan, nan, nan  # cut by the window (or the sensor): _blob decides
    m00, m10, m01, mu20, mu11, mu02 = _contour_moments(cnt)
    area = m00
    if area < 3:
        return 1, nan, nan, nan, nan
    cx, cy = m10 / area, m01 / area
    cxx, cyy, cxy = mu20 / area, mu02 / area, mu11 / area
    det = cxx * cyy - cxy * cxy
    if det <= 0:
        return 1, nan, nan, nan, nan
    r_eq = 2.0 * det**0.25 + 0.5
    if not _ellipse_spread(cnt, cx, cy, cxx, cyy, cxy) <= max_round:
        return 1, nan, nan, nan, nan  # not round: _blob's circle fit to the outline
    if not amin <= r_eq <= amax:
        return 1, nan, nan, nan, nan
    mask = _dilate2(patch, level, np.empty((h, w), np.uint8))
    d = soft_level * (fg - bg)
    a, su, sv = _soft_moments(patch, mask, bg, 1.0 / d)
    if a <= 0:
        return 1, nan, nan, nan, nan
    u, v = su / a + gx0, sv / a + gy0
    r = math.sqrt(a / math.pi)
    return 0, u, v, r, _sized_nb(u, v, r, rgrid, gu_last, gv_last, scale)


@numba.njit(cache=True, nogil=True)
def _track_window(px, bm, gx0, gy0, sensor, rgrid, wgrid, gu_last, gv_last,
                  scale, prm, ransac, hit):  # pragma: no cover - compiled
    """``BallDetector._mapped`` on the window ``px`` (h, w, c) in one call, for the
    cases it settles: the ball map into ``bm`` and its Otsu level
    (:func:`_ball_map_otsu`), the outline ``cv2.findContours`` would give of the binary
    image ``bm > level`` (:func:`_largest_outline`), then either the clean
    outline's fit (:func:`_clean_fit`) with the shaded-disc test and fit of
    ``BallDetector._shaded``, or, for an outline cut only by the sensor's edge
    (``sensor``: x0, y0, x1, y1, px), the compiled partial fit of
    ``BallDetector._partial`` (RANSAC triples ``ransac[n]`` for n outline points).
    ``prm``: min_d2, min_contrast, amin, amax, max_spread, min_inlier_fraction.
    Returns (status, u, v, radius, size ratio, partial, contrast, Otsu level, pixels
    above it, their sum): status 0 found (u, v full px); 2 when the outline is cut by
    the window's edge, not the sensor's (``_blob``'s "blob cut by the window edge",
    u, v the outline's centroid, full px); 1 for every other case, which the general
    path takes on ``bm``.  An outline off the window's edge that is not round but not
    too large (a marker touching the ball) takes ``_blob``'s circle fit to all its
    points (:func:`_partial_nb`).  ``hit[0]`` is set when the answer is the shaded
    disc's (its rim darker than the plate)."""
    min_d2, min_contrast, amin, amax, max_spread, min_frac = (prm[0], prm[1], prm[2], prm[3],
                                                             prm[4], prm[5])
    nan = np.nan
    h, w = bm.shape
    contrast, level, nfg, sfg = _ball_map_otsu(px, bm, min_d2)
    if not (contrast >= min_contrast and nfg > 0 and sfg * (1.0 / nfg) - 100.0 >= min_contrast):
        return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
    cnt, n = _largest_outline(bm, level)
    if n == 0:
        return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
    xmin, xmax, ymin, ymax = cnt[0, 0, 0], cnt[0, 0, 0], cnt[0, 0, 1], cnt[0, 0, 1]
    for k in range(n):
        xmin, xmax = min(xmin, cnt[k, 0, 0]), max(xmax, cnt[k, 0, 0])
        ymin, ymax = min(ymin, cnt[k, 0, 1]), max(ymax, cnt[k, 0, 1])
    if xmin > 0 and ymin > 0 and xmax + 1 < w and ymax + 1 < h:  # a clean outline
        ok, cu, cv, rr, r_exp = _clean_fit(bm, cnt, gx0, gy0, rgrid, wgrid, gu_last,
                                           gv_last, amin, amax, max_spread)
        if ok == 2:  # not round: the circle fit to the whole outline (_blob's _partial)
            st, fu, fv, rr = _partial_nb(bm, cnt, np.ones(n, np.bool_), n, gx0, gy0, wgrid,
                                         gu_last, gv_last, amin, amax, min_frac, ransac)
            if st != 0:
                return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
            return (0, fu, fv, rr, _sized_nb(fu, fv, rr, rgrid, gu_last, gv_last, scale),
                    True, contrast, level, nfg, sfg)
        if ok != 0:
            return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
        ratio = rr / (r_exp * scale) if (scale > 0 and math.isfinite(r_exp)) else nan
        fu, fv = cu + gx0, cv + gy0
        # BallDetector._shaded: is the rim darker than the plate?
        cx, cy, r = fu - gx0, fv - gy0, rr
        if math.isfinite(ratio):
            if ratio >= 0.95:
                return 0, fu, fv, rr, ratio, False, contrast, level, nfg, sfg
            sigma = 0.0
        else:
            dip, sigma = _rim_dip(bm, cx, cy, r - 0.5, r + 4.0)
            if dip > -max(sigma, 3.0):
                return 0, fu, fv, rr, ratio, False, contrast, level, nfg, sfg
        Wh = _whitener_nb(wgrid, gu_last, gv_last, fu, fv)
        r0 = r / ratio if math.isfinite(ratio) else r + 1.0
        sx, sy = _lit_start(bm, cx, cy, r0, r)
        th, conv = _shaded_disc(bm, sx, sy, r0, Wh, 3.0)
        u, v, r2, bg, amb = th[0], th[1], th[2], th[3], th[4]
        if (not conv or amb > bg - max(sigma, 3.0) or not amin <= r2 <= amax
                or math.hypot(u - cx, v - cy) > 0.5 * r):
            return 0, fu, fv, rr, ratio, False, contrast, level, nfg, sfg
        fu, fv = u + gx0, v + gy0
        hit[0] = True
        return (0, fu, fv, r2, _sized_nb(fu, fv, r2, rgrid, gu_last, gv_last, scale), False,
                contrast, level, nfg, sfg)
    # the outline touches the window: the fit of its points off the sensor's edge where
    # only that edge cuts it; elsewhere the window was misplaced (_blob: "blob cut by
    # the window edge", status 2, the outline's centroid, to be looked at again there)
    usable = np.ones(n, np.bool_)
    m = 0
    for k in range(n):
        x, y = cnt[k, 0, 0], cnt[k, 0, 1]
        at_l, at_t, at_r, at_b = x <= 0, y <= 0, x >= w - 1, y >= h - 1
        edge = ((at_l and gx0 <= sensor[0]) or (at_t and gy0 <= sensor[1])
                or (at_r and gx0 + w >= sensor[2]) or (at_b and gy0 + h >= sensor[3]))
        if (at_l or at_t or at_r or at_b) and not edge:
            a00, a10, a01 = _contour_moments(cnt)[:3]
            if a00 <= 0 or (xmax - xmin + 1 >= w - 1 and ymax - ymin + 1 >= h - 1):
                return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
            return 2, a10 / a00 + gx0, a01 / a00 + gy0, nan, nan, False, contrast, level, \
                nfg, sfg
        usable[k] = not edge
        m += not edge
    st, fu, fv, rr = _partial_nb(bm, cnt, usable, m, gx0, gy0, wgrid, gu_last, gv_last,
                                 amin, amax, min_frac, ransac)
    if st != 0:
        return 1, nan, nan, nan, nan, False, contrast, level, nfg, sfg
    return (0, fu, fv, rr, _sized_nb(fu, fv, rr, rgrid, gu_last, gv_last, scale), True,
            contrast, level, nfg, sfg)


@numba.njit(cache=True, nogil=True)
def _partial_nb(bm, cnt, usable, m, gx0, gy0, wgrid, gu_last, gv_last, amin, amax, min_frac,
                ransac):  # pragma: no cover - compiled
    """``BallDetector._partial`` in one call on the ``m`` outline points ``cnt[usable]``:
    the RANSAC circle (triples ``ransac[m]``), refined on sub-pixel edge points of the
    map ``bm`` in whitened coordinates.  Returns (status, u, v, r), full px: status 0
    found, 1 when ``_partial`` would not find it (or ``m`` is beyond the table)."""
    nan = np.nan
    if m < 12 or m >= ransac.shape[0]:
        return 1, nan, nan, nan
    P = np.empty((m, 2))
    k2 = 0
    for k in range(cnt.shape[0]):
        if usable[k]:
            P[k2, 0], P[k2, 1] = cnt[k, 0, 0], cnt[k, 0, 1]
            k2 += 1
    status, cx, cy, rr, frac, inl = _ransac_circle(P, ransac[m], amin, amax)
    if status != 0 or frac < min_frac:
        return 1, nan, nan, nan
    rr += 0.5  # outline pixel centres lie ~0.5 px inside the edge
    Wh = _whitener_nb(wgrid, gu_last, gv_last, cx + gx0, cy + gy0)
    u, v, r2, ne = _edge_circle(bm, P[inl], cx, cy, rr, Wh)
    if ne >= 12:
        cx, cy, rr = u, v, r2
    if not amin <= rr <= amax:
        return 1, nan, nan, nan
    return 0, cx + gx0, cy + gy0, rr


@functools.lru_cache(maxsize=1)
def _ransac_table() -> np.ndarray:
    """:func:`_ransac_idx` for every outline length below ``_RANSAC_ROWS`` (row n), for
    the compiled window path; built once (~10 ms)."""
    tab = np.zeros((_RANSAC_ROWS, 64, 3), np.int64)
    for n in range(12, _RANSAC_ROWS):
        tab[n] = _ransac_idx(n)
    return tab


@numba.njit(cache=True, nogil=True)
def _median_counts(counts, n):  # pragma: no cover - compiled
    """The median of ``n`` whole grey levels from their 256-bin ``counts`` (np.median's
    value: the mean of the two middle ones for even ``n``)."""
    lo_rank = (n - 1) // 2
    hi_rank = n // 2
    c = 0
    lo = -1
    for b in range(256):
        c += counts[b]
        if lo < 0 and c > lo_rank:
            lo = b
        if c > hi_rank:
            return 0.5 * (lo + b)
    return np.nan


@numba.njit(cache=True)
def _median_small(buf, n):  # pragma: no cover - compiled
    """``np.median(buf[:n])``, by counting when the values are whole grey levels 0-255 (an
    image's), exactly the same value (the mean of the two middle ones for even ``n``)."""
    counts = np.zeros(256, np.int64)
    for i in range(n):
        v = buf[i]
        iv = int(v)
        if iv != v or iv < 0 or iv > 255:
            return np.median(buf[:n])
        counts[iv] += 1
    return _median_counts(counts, n)


@numba.njit(cache=True, nogil=True)
def _border_median(px):  # pragma: no cover - compiled
    """Per-channel median of the outermost ring of pixels of the uint8 window ``px``
    (h, w, c), counted over the 256 grey levels."""
    h, w, nch = px.shape
    bg = np.empty(nch)
    counts = np.zeros(256, np.int64)
    for ch in range(nch):
        counts[:] = 0
        for j in range(w):
            counts[px[0, j, ch]] += 1
            counts[px[h - 1, j, ch]] += 1
        for i in range(1, h - 1):
            counts[px[i, 0, ch]] += 1
            counts[px[i, w - 1, ch]] += 1
        bg[ch] = _median_counts(counts, 2 * (h + w) - 4)
    return bg


@numba.njit(cache=True)
def _ball_map(px, out, min_d2):  # pragma: no cover - compiled
    """``out = clip(100 + 100 (x - bg) . d / |d|^2)``, d = ball - bg (see
    ``BallDetector._mapped``); returns |d|."""
    h, w, nch = px.shape
    bg = _border_median(px)
    col = np.empty(nch)
    rc = max(min(h, w) // 8, 1)
    ci, cj = h // 2, w // 2
    counts = np.zeros(256, np.int64)
    dc = 0.0
    for ch in range(nch):
        counts[:] = 0
        k = 0
        for i in range(max(ci - rc, 0), min(ci + rc + 1, h)):
            for j in range(max(cj - rc, 0), min(cj + rc + 1, w)):
                counts[px[i, j, ch]] += 1
                k += 1
        col[ch] = _median_counts(counts, k)
        dc += (col[ch] - bg[ch]) ** 2
    if dc < min_d2:  # the centre looks like the plate: the pixels farthest from it
        d2max = 0.0
        for i in range(h):
            for j in range(w):
                d2 = 0.0
                for ch in range(nch):
                    e = px[i, j, ch] - bg[ch]
                    d2 += e * e
                d2max = max(d2max, d2)
        cnt = 0
        for ch in range(nch):
            col[ch] = 0.0
        for i in range(h):
            for j in range(w):
                d2 = 0.0
                for ch in range(nch):
                    e = px[i, j, ch] - bg[ch]
                    d2 += e * e
                if d2 >= 0.25 * d2max:
                    cnt += 1
                    for ch in range(nch):
                        col[ch] += px[i, j, ch]
        for ch in range(nch):
            col[ch] /= max(cnt, 1)
    # chromatic ball and plate: x - bg = alpha (s ball - bg), solved per pixel for
    # (a, b) = (alpha s, alpha) by least squares; alpha is the ball's coverage whatever its
    # shading s, and a pixel with s out of [0.5, 1.6] or off that plane (a dark marker, a
    # shadow, another colour) is not the ball
    n00, n01, n11 = 0.0, 0.0, 0.0
    for ch in range(nch):
        n00 += col[ch] * col[ch]
        n01 -= col[ch] * bg[ch]
        n11 += bg[ch] * bg[ch]
    det = n00 * n11 - n01 * n01
    dd = 0.0
    for ch in range(nch):
        dd += (col[ch] - bg[ch]) ** 2
    if dd < 1.0:
        out[:, :] = 100
        return 0.0
    if nch == 3 and det > 0.03 * n00 * n11:
        i00, i01, i11 = n11 / det, -n01 / det, n00 / det
        # the colours as scalars (the loop then keeps them in registers); the same
        # arithmetic, channel by channel in order, as the general loop below
        b0, b1, b2 = bg[0], bg[1], bg[2]
        c0, c1, c2 = col[0], col[1], col[2]
        for i in range(h):
            for j in range(w):
                e0 = px[i, j, 0] - b0
                e1 = px[i, j, 1] - b1
                e3 = px[i, j, 2] - b2
                r0 = 0.0 + c0 * e0
                r0 += c1 * e1
                r0 += c2 * e3
                r1 = 0.0 - b0 * e0
                r1 -= b1 * e1
                r1 -= b2 * e3
                e2 = 0.0 + e0 * e0
                e2 += e1 * e1
                e2 += e3 * e3
                a = i00 * r0 + i01 * r1
                b = i01 * r0 + i11 * r1
                x = b
                if b > 0.15:
                    f0 = px[i, j, 0] - b0 - a * c0 + b * b0
                    f1 = px[i, j, 1] - b1 - a * c1 + b * b1
                    f2 = px[i, j, 2] - b2 - a * c2 + b * b2
                    res2 = 0.0 + f0 * f0
                    res2 += f1 * f1
                    res2 += f2 * f2
                    sh = a / b
                    if sh < 0.5 or sh > 1.6 or res2 > 400.0 + 0.02 * e2:
                        x = 0.0
                x = math.floor(100.0 + 100.0 * x + 0.5)
                out[i, j] = np.uint8(min(max(x, 0.0), 255.0))
        return math.sqrt(dd)
    for ch in range(nch):
        col[ch] -= bg[ch]
    k = 100.0 / dd
    if nch == 3:  # the general loop below with the colours as scalars (the same order)
        b0, b1, b2 = bg[0], bg[1], bg[2]
        c0, c1, c2 = col[0], col[1], col[2]
        for i in range(h):
            for j in range(w):
                x = 0.0 + (px[i, j, 0] - b0) * c0
                x += (px[i, j, 1] - b1) * c1
                x += (px[i, j, 2] - b2) * c2
                x = math.floor(100.0 + x * k + 0.5)
                out[i, j] = np.uint8(min(max(x, 0.0), 255.0))
        return math.sqrt(dd)
    for i in range(h):
        for j in range(w):
            x = 0.0
            for ch in range(nch):
                x += (px[i, j, ch] - bg[ch]) * col[ch]
            x = math.floor(100.0 + x * k + 0.5)
            out[i, j] = np.uint8(min(max(x, 0.0), 255.0))
    return math.sqrt(dd)


@numba.njit(cache=True)
def _distance_map(lab, ball, has_model, out, tol2):  # pragma: no cover - compiled
    """Lab distance of every pixel to the plate's colour (the median of a 1-in-16
    subsample of the frame), clipped to 255; returns the largest.  With a ball
    colour, only pixels within ``sqrt(tol2)`` of it count (the others are 0), the
    lightness difference counting half."""
    h, w, nch = lab.shape
    m = ((h + 3) // 4) * ((w + 3) // 4)
    bg = np.empty(nch)
    buf = np.empty(m)
    for ch in range(nch):
        k = 0
        for i in range(0, h, 4):
            for j in range(0, w, 4):
                buf[k] = lab[i, j, ch]
                k += 1
        bg[ch] = _median_small(buf, k)
    dmax = 0.0
    for i in range(h):
        for j in range(w):
            d2 = 0.0
            for ch in range(nch):
                e = lab[i, j, ch] - bg[ch]
                d2 += e * e
            d = math.sqrt(d2)
            if has_model:
                # lightness counts half: it follows the light (flicker, uneven light),
                # chroma follows the ball
                e = 0.5 * (lab[i, j, 0] - ball[0])
                b2 = e * e
                for ch in range(1, nch):
                    e = lab[i, j, ch] - ball[ch]
                    b2 += e * e
                if b2 > tol2:  # not of the ball's colour: not a candidate
                    d = 0.0
            d = min(d, 255.0)
            dmax = max(dmax, d)
            out[i, j] = np.uint8(d)
    return dmax



@numba.njit(cache=True, nogil=True)
def _subsample(px, s, out):  # pragma: no cover - compiled
    """``cv2.resize(px, (W // s, H // s), interpolation=cv2.INTER_LINEAR)`` for an
    even integer factor ``s`` that divides both sides, into ``out`` (H // s, W // s,
    c): at that ratio each output pixel is the rounded mean of the 2 x 2 source pixels
    around ``(s i + s/2 - 1/2, s j + s/2 - 1/2)``, OpenCV's fixed-point weights 1/2
    exactly (the same bytes).  Reads only those pixels of the frame."""
    h, w, nch = out.shape
    o = s // 2 - 1
    for i in range(h):
        r0 = s * i + o
        for j in range(w):
            c0 = s * j + o
            for ch in range(nch):
                a = (np.int32(px[r0, c0, ch]) + np.int32(px[r0, c0 + 1, ch])
                     + np.int32(px[r0 + 1, c0, ch]) + np.int32(px[r0 + 1, c0 + 1, ch]))
                out[i, j, ch] = np.uint8((a + 2) >> 2)


@numba.njit(cache=True, nogil=True)
def _find_root(parent, x):  # pragma: no cover - compiled
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@numba.njit(cache=True, nogil=True)
def _label8(img, level, labels, parent):  # pragma: no cover - compiled
    """First pass of the 8-connected components of ``img > level``: provisional labels
    into ``labels`` (zeros in, same shape) and their union-find ``parent`` (h * w + 1;
    the smaller label is the root), in raster order; returns how many were used."""
    h, w = img.shape
    n = 0
    for i in range(h):
        for j in range(w):
            if img[i, j] <= level:
                continue
            m = 0
            for di, dj in ((0, -1), (-1, -1), (-1, 0), (-1, 1)):
                a, b = i + di, j + dj
                if a < 0 or b < 0 or b >= w or labels[a, b] == 0:
                    continue
                r = _find_root(parent, labels[a, b])
                if m == 0:
                    m = r
                elif r != m:  # the smaller label is the root
                    if r < m:
                        parent[m] = r
                        m = r
                    else:
                        parent[r] = m
            if m == 0:
                n += 1
                parent[n] = n
                m = n
            labels[i, j] = m
    return n


@numba.njit(cache=True)
def _colour_blobs(lab, ball, has_model, tol2, level):  # pragma: no cover - compiled
    """The full-frame colour search on the sub-sampled Lab image in one call:
    :func:`_distance_map`, its pixels above ``level`` (``cv2.threshold(...,
    THRESH_BINARY)`` at the whole level ``level``), their 8-connected components (as
    ``cv2.connectedComponentsWithStats`` labels them: in the raster order of the
    first 2 x 2 block of the image each touches, OpenCV's block-based labelling),
    and each component's area, centroid (px) and mean Lab colour (``cv2.mean`` with
    the component as mask: the sum times 1 / area).  Returns (largest distance,
    areas (n,), centroids (n, 2), mean colours (n, nch)), components without the
    background."""
    h, w, nch = lab.shape
    dist = np.empty((h, w), np.uint8)
    dmax = _distance_map(lab, ball, has_model, dist, tol2)
    labels = np.zeros((h, w), np.int64)
    parent = np.empty(h * w + 1, np.int64)
    nl = _label8(dist, level, labels, parent)
    area = np.zeros(nl + 1, np.int64)
    sx = np.zeros(nl + 1, np.int64)
    sy = np.zeros(nl + 1, np.int64)
    sc = np.zeros((nl + 1, nch), np.int64)
    key = np.full(nl + 1, h * w, np.int64)
    bw = (w + 1) // 2
    for i in range(h):
        for j in range(w):
            if labels[i, j] == 0:
                continue
            r = _find_root(parent, labels[i, j])
            area[r] += 1
            sx[r] += j
            sy[r] += i
            for ch in range(nch):
                sc[r, ch] += lab[i, j, ch]
            key[r] = min(key[r], (i // 2) * bw + j // 2)
    roots = np.empty(nl, np.int64)
    n = 0
    for lb in range(1, nl + 1):
        if parent[lb] == lb:
            roots[n] = lb
            n += 1
    roots = roots[:n][np.argsort(key[roots[:n]])]
    areas = np.empty(n)
    cents = np.empty((n, 2))
    cols = np.empty((n, nch))
    for k in range(n):
        r = roots[k]
        a = float(area[r])
        areas[k] = a
        cents[k, 0] = sx[r] / a
        cents[k, 1] = sy[r] / a
        inv = 1.0 / a
        for ch in range(nch):
            cols[k, ch] = sc[r, ch] * inv
    return dmax, areas, cents, cols


def _subpixel_edges(patch, P, c, r, half: float = 2.5, step: float = 0.25) -> np.ndarray:
    """Sub-pixel outline points: along the normal of the circle (c, r) at each outline
    pixel P, the crossing of the level half-way between the ball just inside
    (``-half`` px) and the background just outside (``+half`` px), by bilinear
    sampling.  Profiles that leave the patch are dropped."""
    d = P - c
    nrm = d / np.linalg.norm(d, axis=1, keepdims=True)
    t = np.arange(-half, half + step / 2, step)
    q = c + r * nrm
    X = (q[:, None, 0] + t[None, :] * nrm[:, None, 0]).astype(np.float32)
    Y = (q[:, None, 1] + t[None, :] * nrm[:, None, 1]).astype(np.float32)
    h, w = patch.shape
    ok = (X.min(axis=1) >= 0) & (Y.min(axis=1) >= 0) & (X.max(axis=1) <= w - 1) & (
        Y.max(axis=1) <= h - 1
    )
    if not np.any(ok):
        return np.zeros((0, 2))
    prof = cv2.remap(patch, X[ok], Y[ok], cv2.INTER_LINEAR).astype(float)
    inner = prof[:, :3].mean(axis=1)
    outer = prof[:, -3:].mean(axis=1)
    level = 0.5 * (inner + outer)
    good = inner - outer > 10.0
    below = prof < level[:, None]
    # first sample below the level, scanning outward; interpolate with the one before
    k = np.argmax(below, axis=1)
    good &= (k > 0) & below[np.arange(len(k)), k]
    idx = np.arange(len(k))
    k = np.where(good, k, 1)
    a, b = prof[idx, k - 1], prof[idx, k]
    frac = np.where(a != b, (a - level) / np.where(a != b, a - b, 1.0), 0.5)
    te = t[k - 1] + frac * step
    qq = q[ok] + te[:, None] * nrm[ok]
    return qq[good]


def _circle3(a, b, c):
    """Circles through point triples (n, 2) each: centres (n, 2), radii (n,)."""
    ax, ay = a[:, 0], a[:, 1]
    bx, by = b[:, 0], b[:, 1]
    cx, cy = c[:, 0], c[:, 1]
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    with np.errstate(divide="ignore", invalid="ignore"):
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
        r = np.hypot(ax - ux, ay - uy)
    r[~np.isfinite(d) | (np.abs(d) < 1e-9)] = np.nan
    return np.stack([ux, uy], axis=1), r


@numba.njit(cache=True)
def _kasa_nb(x, y, keep):  # pragma: no cover - compiled
    """Kasa circle of the points (x, y) where keep: (cx, cy, r); r = -1 if singular."""
    n = sx = sy = sxx = syy = sxy = sxz = syz = sz = 0.0
    for k in range(len(x)):
        if keep[k]:
            a, b = x[k], y[k]
            z = a * a + b * b
            n += 1.0
            sx += a
            sy += b
            sxx += a * a
            syy += b * b
            sxy += a * b
            sxz += a * z
            syz += b * z
            sz += z
    # [[4sxx 4sxy 2sx] [4sxy 4syy 2sy] [2sx 2sy n]] (cx, cy, c) = (2sxz, 2syz, sz)
    a00, a01, a02, a11, a12, a22 = 4 * sxx, 4 * sxy, 2 * sx, 4 * syy, 2 * sy, n
    b0, b1, b2 = 2 * sxz, 2 * syz, sz
    det = (a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02)
           + a02 * (a01 * a12 - a11 * a02))
    if abs(det) < 1e-12:
        return 0.0, 0.0, -1.0
    cx = (b0 * (a11 * a22 - a12 * a12) - a01 * (b1 * a22 - a12 * b2)
          + a02 * (b1 * a12 - a11 * b2)) / det
    cy = (a00 * (b1 * a22 - b2 * a12) - b0 * (a01 * a22 - a12 * a02)
          + a02 * (a01 * b2 - b1 * a02)) / det
    c = (a00 * (a11 * b2 - a12 * b1) - a01 * (a01 * b2 - b1 * a02)
         + b0 * (a01 * a12 - a11 * a02)) / det
    return cx, cy, math.sqrt(max(c + cx * cx + cy * cy, 0.0))


@numba.njit(cache=True, inline="always")
def _profile_at(patch, cx, cy, r, nx, ny, s, w, h):  # pragma: no cover - compiled
    """Bilinear sample ``s`` (0-20) of :func:`_edge_circle`'s profile: at ``r - 2.5 +
    0.25 s`` along the unit normal (nx, ny) from (cx, cy)."""
    t = -2.5 + 0.25 * s
    X, Y = cx + (r + t) * nx, cy + (r + t) * ny
    j0, i0 = min(int(X), w - 2), min(int(Y), h - 2)
    fx, fy = X - j0, Y - i0
    return ((1 - fy) * ((1 - fx) * patch[i0, j0] + fx * patch[i0, j0 + 1])
            + fy * ((1 - fx) * patch[i0 + 1, j0] + fx * patch[i0 + 1, j0 + 1]))


@numba.njit(cache=True)
def _edge_circle(patch, P, cx, cy, r, Wh):  # pragma: no cover - compiled
    """Sub-pixel edge points along the normals of the circle (cx, cy, r) at the outline
    points P (the level half-way between 2.5 px inside and outside, bilinear), a
    robust circle through them (3 rounds dropping points beyond 3 robust sigmas), then
    the circle in coordinates ``Wh (x - c)`` (the expected outline ellipse made a
    circle; Wh area-preserving).  Returns (cx, cy, r, number of edge points)."""
    h, w = patch.shape
    m = P.shape[0]
    ex = np.empty(m)
    ey = np.empty(m)
    prof = np.empty(21)
    ne = 0
    for k in range(m):
        dx, dy = P[k, 0] - cx, P[k, 1] - cy
        dn = math.sqrt(dx * dx + dy * dy)
        if dn <= 0.0:
            continue
        nx, ny = dx / dn, dy / dn
        # the profile is a straight segment: inside the patch when both its ends are
        ok = True
        for s in (0, 20):
            t = -2.5 + 0.25 * s
            X, Y = cx + (r + t) * nx, cy + (r + t) * ny
            if X < 0.0 or Y < 0.0 or X > w - 1 or Y > h - 1:
                ok = False
        if not ok:
            continue
        # samples read as needed: the three at either end, then outward to the crossing
        for s in (0, 1, 2, 18, 19, 20):
            prof[s] = _profile_at(patch, cx, cy, r, nx, ny, s, w, h)
        inner = (prof[0] + prof[1] + prof[2]) / 3.0
        outer = (prof[18] + prof[19] + prof[20]) / 3.0
        if inner - outer <= 10.0:
            continue
        level = 0.5 * (inner + outer)
        for s in range(1, 21):
            if 2 < s < 18:
                prof[s] = _profile_at(patch, cx, cy, r, nx, ny, s, w, h)
            if prof[s] < level:
                a, b = prof[s - 1], prof[s]
                frac = (a - level) / (a - b) if a != b else 0.5
                te = -2.5 + 0.25 * (s - 1) + frac * 0.25
                ex[ne] = cx + (r + te) * nx
                ey[ne] = cy + (r + te) * ny
                ne += 1
                break
    ex, ey = ex[:ne], ey[:ne]
    if ne < 12:
        return cx, cy, r, ne
    keep = np.ones(ne, np.bool_)
    d = np.empty(ne)
    c0, c1, rr = _kasa_nb(ex, ey, keep)
    for _ in range(3):
        for k in range(ne):
            d[k] = abs(math.sqrt((ex[k] - c0) ** 2 + (ey[k] - c1) ** 2) - rr)
        thr = max(0.5, 3.0 * np.median(d[keep]) * 1.4826)
        new = d < thr
        if new.sum() < 12 or np.all(new == keep):
            break
        keep = new
        c0, c1, rr = _kasa_nb(ex, ey, keep)
    # the circle in whitened coordinates q = Wh (x - c); back: x = c + Wh^-1 q
    qx = Wh[0, 0] * (ex - c0) + Wh[0, 1] * (ey - c1)
    qy = Wh[1, 0] * (ex - c0) + Wh[1, 1] * (ey - c1)
    q0, q1, _ = _kasa_nb(qx, qy, keep)
    det = Wh[0, 0] * Wh[1, 1] - Wh[0, 1] * Wh[1, 0]
    u = c0 + (Wh[1, 1] * q0 - Wh[0, 1] * q1) / det
    v = c1 + (-Wh[1, 0] * q0 + Wh[0, 0] * q1) / det
    return u, v, rr, ne


def _kasa(P):
    """Least-squares circle (Kasa): centre (2,), radius."""
    A = np.column_stack([2 * P, np.ones(len(P))])
    b = (P * P).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c, float(math.sqrt(max(sol[2] + c @ c, 0.0)))


def detect_markers(
    image: np.ndarray,
    expected_uv: np.ndarray,
    search_radius: float = 20.0,
    radius_range_px: tuple[float, float] = (3.0, 20.0),
    min_contrast: float = 20.0,
) -> np.ndarray:
    """Sub-pixel centres of dark marker dots near their expected positions.

    In each search square (one compiled pass, :func:`_markers_nb`): an Otsu
    threshold of the inverted patch (OpenCV's ``THRESH_OTSU`` arithmetic), its
    8-connected components, the one of a dot's size nearest the expected
    position (not cut by the square), then the centre of the soft-thresholded
    intensity (weights ``(p - bg) / (0.6 (fg - bg))`` clipped to [0, 1], in
    float32, over the dot and a 2 px ring); ``fg`` and ``bg`` are the mean
    levels of the dot and of the square outside that ring.

    Parameters
    ----------
    image : numpy.ndarray
        uint8 grey calibration frame (full sensor).
    expected_uv : array_like
        (n, 2) expected centres, px (e.g. from a nominal camera): each marker is
        searched in a square of half-side ``search_radius`` around it.
    search_radius : float
        Half-side of the search square, px.
    radius_range_px : (float, float)
        Accepted radius of a dot, px.
    min_contrast : float
        Least plate-minus-dot contrast, grey levels.

    Returns
    -------
    numpy.ndarray
        (n, 2) centres, px; rows of NaN for markers not found.

    Examples
    --------
    >>> import cv2
    >>> img = np.full((120, 160), 200, np.uint8)
    >>> _ = cv2.circle(img, (60, 50), 8, 30, -1, cv2.LINE_AA)   # a dark dot at (60, 50) px
    >>> detect_markers(img, [[63.0, 47.0], [140.0, 100.0]]).round(2)   # the 2nd: no dot
    array([[60., 50.],
           [nan, nan]])
    """
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"detect_markers needs a 2-D uint8 image, got {img.dtype} "
                         f"{img.shape}")
    exp = np.ascontiguousarray(np.asarray(expected_uv, dtype=float).reshape(-1, 2))
    return _markers_nb(img, exp, int(math.ceil(search_radius)), float(radius_range_px[0]),
                       float(radius_range_px[1]), float(min_contrast))


@numba.njit(cache=True, nogil=True)
def _markers_nb(img, exp, s, rmin, rmax, min_contrast):  # pragma: no cover - compiled
    """:func:`detect_markers` over every search square in one call: ``(n, 2)`` centres,
    px, NaN rows for markers not found.

    The square of a finite expected pixel ``e`` is ``[c - s, c + s] ^ 2`` (``c`` its
    rounding half to even, Python's ``round``) clipped to the image, searched when 5 px
    or more each way.  Its dark pixels (``255 - p`` above the Otsu level) are taken as
    runs along the rows; runs that touch (8-connected) are joined by union-find and the
    components numbered in the raster order of their first pixel, each with its integer
    area, coordinate sums and box: the same components, numbering and sums as a
    pixel-by-pixel labelling (OpenCV's ``connectedComponentsWithStats``), without a
    label image.  The moments are summed in raster order over the dot and its ring."""
    H, W = img.shape
    n = exp.shape[0]
    out = np.full((n, 2), np.nan)
    side = 2 * s + 1
    if side < 5:
        return out  # every square under 5 px a side
    hist = np.zeros(256, np.int64)
    hist4 = np.zeros((4, 256), np.int64)  # 4 interleaved histograms: no store-load stalls
    rs = np.empty(side * (side // 2 + 1), np.int64)  # each run: row, first x, last x
    r0 = np.empty_like(rs)
    r1 = np.empty_like(rs)
    parent = np.empty_like(rs)
    comp = np.empty_like(rs)  # each run's component (1-based, raster order)
    row_first = np.empty(side + 1, np.int64)  # the runs of row y: row_first[y]..[y + 1]
    mask = np.zeros((side, side), np.bool_)
    # each component's area, coordinate sums and box (at most one per run), set per square
    nmax = rs.size + 1
    area, sx, sy = np.empty(nmax, np.int64), np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    left, top = np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    right, bottom = np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    for i in range(n):
        eu, ev = exp[i, 0], exp[i, 1]
        if not (abs(eu) <= 1e9 and abs(ev) <= 1e9):  # not finite, or no square in view
            continue
        cu, cv = int(np.rint(eu)), int(np.rint(ev))
        x0, y0 = max(cu - s, 0), max(cv - s, 0)
        x1, y1 = min(cu + s + 1, W), min(cv + s + 1, H)
        h, w = y1 - y0, x1 - x0
        if w < 5 or h < 5:
            continue
        sub = img[y0:y1, x0:x1]
        # the histogram of the inverted patch, q = 255 - p
        hist4[:] = 0
        for y in range(h):
            prow = img[y0 + y]
            x = x0
            while x + 4 <= x1:
                hist4[0, prow[x]] += 1
                hist4[1, prow[x + 1]] += 1
                hist4[2, prow[x + 2]] += 1
                hist4[3, prow[x + 3]] += 1
                x += 4
            while x < x1:
                hist4[0, prow[x]] += 1
                x += 1
        for q in range(256):
            p = 255 - q
            hist[q] = hist4[0, p] + hist4[1, p] + hist4[2, p] + hist4[3, p]
        t = _otsu(hist, h * w)
        lim = 255 - t  # 255 - p > t: p < lim
        lim8 = np.uint8(lim)
        # runs of dark pixels row by row, joined with the touching runs of the row above
        nr = 0
        for y in range(h):
            row_first[y] = nr
            full = img[y0 + y]
            dark = np.int32(0)
            for x in range(x0, x1):  # a vectorised count first (unsigned: no wrap test)
                dark += np.int32(full[np.uintp(x)] < lim8)
            if dark == 0:  # most rows hold no dark pixel
                continue
            prow = sub[y]
            x = 0
            while x < w:
                if prow[x] >= lim:
                    x += 1
                    continue
                xa = x
                while x < w and prow[x] < lim:
                    x += 1
                rs[nr], r0[nr], r1[nr] = y, xa, x - 1
                parent[nr] = nr
                if y > 0:
                    for k in range(row_first[y - 1], row_first[y]):
                        if r0[k] <= x and r1[k] >= xa - 1:  # 8-connected: overlap +- 1 px
                            a, b = _find_root(parent, k), _find_root(parent, nr)
                            if a < b:
                                parent[b] = a
                            elif b < a:
                                parent[a] = b
                nr += 1
        row_first[h] = nr
        if nr == 0:
            continue
        # components numbered in raster order of their first run (their first pixel)
        nc = 0
        for k in range(nr):
            rt = _find_root(parent, k)
            if rt == k:
                nc += 1
                comp[k] = nc
            else:
                comp[k] = comp[rt]
        for c in range(nc + 1):
            area[c], sx[c], sy[c] = 0, 0, 0
            left[c], top[c], right[c], bottom[c] = w, h, -1, -1
        for k in range(nr):
            c, y, xa, xb = comp[k], rs[k], r0[k], r1[k]
            m = xb - xa + 1
            area[c] += m
            sx[c] += (xa + xb) * m // 2
            sy[c] += y * m
            left[c] = min(left[c], xa)
            right[c] = max(right[c], xb)
            top[c] = min(top[c], y)
            bottom[c] = max(bottom[c], y)
        # the component nearest to the expected position, of a dot's size
        kbest, dbest = 0, np.inf
        for k in range(1, nc + 1):
            rr = math.sqrt(area[k] / math.pi)
            if not (rr >= rmin and rr <= rmax):
                continue
            d = math.hypot(sx[k] / area[k] + x0 - eu, sy[k] / area[k] + y0 - ev)
            if d < dbest:
                kbest, dbest = k, d
        if kbest == 0:
            continue
        k = kbest
        if left[k] == 0 or top[k] == 0 or right[k] + 1 >= w or bottom[k] + 1 >= h:
            continue  # cut by the search square: not a whole dot
        # the dot, and the dot with a 2 px ring (3x3 dilation twice: Chebyshev <= 2)
        ya, yb = max(top[k] - 2, 0), min(bottom[k] + 3, h)
        xa_, xb_ = max(left[k] - 2, 0), min(right[k] + 3, w)
        for y in range(ya, yb):
            for x in range(xa_, xb_):
                mask[y, x] = False
        fg_sum = 0
        for r in range(row_first[top[k]], row_first[bottom[k] + 1]):
            if comp[r] != k:
                continue
            y = rs[r]
            for x in range(r0[r], r1[r] + 1):
                fg_sum += 255 - sub[y, x]
            lo, hi = max(r0[r] - 2, 0), min(r1[r] + 3, w)
            for yy in range(max(y - 2, 0), min(y + 3, h)):
                for x in range(lo, hi):
                    mask[yy, x] = True
        fg_n = area[k]
        # the square outside the ring: all of it (the histogram) less the ring's pixels
        bg_sum, bg_n = 0, h * w
        for q in range(256):
            bg_sum += q * hist[q]
        for y in range(ya, yb):
            for x in range(xa_, xb_):
                if mask[y, x]:
                    bg_sum -= 255 - sub[y, x]
                    bg_n -= 1
        # cv2.mean's arithmetic: the sum times the reciprocal of the count
        fg = float(fg_sum) * (1.0 / fg_n)
        bg = float(bg_sum) * (1.0 / bg_n) if bg_n > 0 else 0.0
        if fg - bg < min_contrast:
            continue
        bg32 = np.float32(bg)
        den32 = np.float32(0.6 * (fg - bg))
        one32, zero32 = np.float32(1.0), np.float32(0.0)
        m00, m10, m01 = 0.0, 0.0, 0.0
        for y in range(ya, yb):
            for x in range(xa_, xb_):
                if not mask[y, x]:
                    continue
                wt = (np.float32(255 - sub[y, x]) - bg32) / den32
                wt = min(max(wt, zero32), one32)
                m00 += wt
                m10 += x * float(wt)
                m01 += y * float(wt)
        if m00 > 0:
            out[i, 0] = m10 / m00 + x0
            out[i, 1] = m01 / m00 + y0
    return out
