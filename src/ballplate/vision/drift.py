"""Camera drift watch: the plate's markers checked against the calibration while a run goes.

Every few frames (:attr:`DriftConfig.every`) the loop reads a whole frame and
:class:`DriftWatch` looks for the 9 plate markers (paper Table 1) near where
the localisation camera puts them at the encoder tilt of that frame (eq. 11).
The median distance between where they are and where they should be is the
drift, px.  Beyond :attr:`DriftConfig.threshold_px` on
:attr:`DriftConfig.confirm` checks in a row the watch raises the alarm
``camera_moved`` through the loop's alarm log (the run folder's
``alarms.jsonl`` and ``summary.json``), then either

* re-estimates the camera pose from the markers (:func:`correct_pose`:
  ``cv2.solvePnP`` with the calibrated intrinsics held), hands the loop's
  locator the corrected camera and raises ``camera_corrected``
  (``auto_correct``, the default, for drifts up to ``stop_px``), or
* stops the run safely (:meth:`ballplate.loop.Loop.stop`: the plate is
  levelled, the run ends with status ``"safe_stop"`` and the reason) when the
  drift is beyond ``stop_px``, the markers are not found, or the corrected
  pose does not explain them.

Without ``auto_correct`` a drift below ``stop_px`` is only reported.

Image work with OpenCV, on top of the geometry (:mod:`ballplate.vision.camera`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ballplate.config import POSITIVE, Bounds, param
from ballplate.model.dynamics import plate_to_world
from ballplate.vision.camera import Camera

__all__ = ["WINDOW_MARGIN_PX", "DriftConfig", "DriftWatch", "correct_pose", "marker_world"]

WINDOW_MARGIN_PX = 8
"""How much wider than a marker's search square :meth:`DriftWatch.windows` asks for, px.
Assumption: the window is placed from the latest encoder tilt, up to one frame and the
latency before the capture; at the 3 rad/s slew limit that is 0.12 rad, which moves the
eq. 10 camera's markers by 3.5 px (1.7 px per 0.06 rad, measured); 8 px covers it twice."""


@dataclass(frozen=True)
class DriftConfig:
    """How the drift watch checks the plate markers."""

    every: int = param(5, unit="frames", bounds=Bounds(1),
                       doc="frames between checks (a whole frame is read for each)",
                       source="assumption: 0.1 s at 50 frames/s, so a knock is seen within "
                       "the issue's 1 s even after `confirm` checks")
    threshold_px: float = param(
        3.0, unit="px", bounds=POSITIVE,
        doc="median marker drift that counts as the camera having moved",
        source="assumption: the detected marker centres scatter by ~0.05 px and the encoder's "
        "whole counts move them by < 0.5 px; 3 px (~1.8 mm on the plate) is far above both "
        "and an eighth of a 1 deg knock (25 px)")
    stop_px: float = param(
        60.0, unit="px", bounds=POSITIVE,
        doc="drift beyond which the run stops (plate levelled) instead of correcting",
        source="assumption: ~35 mm on the plate, a 2.4 deg knock: a camera knocked that far "
        "is not trusted to a re-estimated pose (nor the plate to stay in view)")
    search_px: float = param(
        40.0, unit="px", bounds=POSITIVE,
        doc="half side of the square each marker is looked for in, around where the camera "
        "puts it",
        source="assumption: below half the 100 px between neighbouring markers, above a "
        "1.5 deg knock")
    min_markers: int = param(5, unit="1", bounds=Bounds(4, 9),
                             doc="markers needed for a check (the ball may hide some)",
                             source="assumption: PnP needs 4; one spare against an outlier")
    confirm: int = param(2, unit="1", bounds=Bounds(1),
                         doc="checks in a row beyond the threshold before the alarm",
                         source="assumption: one glitched frame is not a knock")
    auto_correct: bool = param(True, unit="1", doc="re-estimate the camera pose (PnP) and go "
                               "on after a move below stop_px")


def marker_world(params, tilt: np.ndarray) -> np.ndarray:
    """World positions (9, 3), m, of the plate markers' centres at a tilt (eq. 11)."""
    from ballplate.vision.render import MARKERS_PLATE

    p = np.column_stack([MARKERS_PLATE, np.zeros(len(MARKERS_PLATE))])
    return plate_to_world(params, np.asarray(tilt, float), p)


_PLATE_MARKERS: list[np.ndarray] = []  # render.MARKERS_PLATE, imported on first use


def _markers_seen(params, cam: Camera, tilt) -> tuple[np.ndarray, np.ndarray]:
    """(world (9, 3) m, pixels (9, 2) px) of the markers at a tilt: :func:`marker_world`
    and ``cam.project`` of it, in one compiled call for a pinhole camera."""
    if not _PLATE_MARKERS:
        from ballplate.vision.render import MARKERS_PLATE

        _PLATE_MARKERS.append(MARKERS_PLATE)
    a, b = np.asarray(tilt, float).reshape(2).tolist()
    if cam.dist is not None:
        W = marker_world(params, np.array((a, b)))
        return W, cam.project(W)
    return _marker_pixels(cam.M, _PLATE_MARKERS[0], a, b, float(params.plate.surface_offset))


@numba.njit(cache=True)
def _marker_pixels(M, mk, a, b, h):  # pragma: no cover - compiled
    """World points ``R (x, y, h) - (0, 0, h)`` (eq. 11) of plate markers ``mk`` (n, 2)
    and their pixels under ``M`` (eq. 6)."""
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    n = mk.shape[0]
    W = np.empty((n, 3))
    uv = np.empty((n, 2))
    for k in range(n):
        x, y = mk[k, 0], mk[k, 1]
        w0 = cb * x + sb * sa * y + sb * ca * h
        w1 = ca * y - sa * h
        w2 = -sb * x + cb * sa * y + cb * ca * h - h
        W[k, 0], W[k, 1], W[k, 2] = w0, w1, w2
        p2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2 + M[2, 3]
        uv[k, 0] = (M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2 + M[0, 3]) / p2
        uv[k, 1] = (M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2 + M[1, 3]) / p2
    return W, uv


@numba.njit(cache=True)
def _squares(uv, s, w, h):  # pragma: no cover - compiled
    """Squares ``(x0, y0, x1, y1)`` (n, 4) px of half-side ``s`` around pixels ``uv`` (n, 2)
    rounded half to even (Python's ``round``, numpy's), clipped to the ``w`` x ``h``
    sensor: the search squares of :func:`~ballplate.vision.detect.detect_markers`.  A
    pixel that is not finite (or beyond 1e9 px) gives an empty square (zeros)."""
    n = uv.shape[0]
    out = np.zeros((n, 4), np.int64)
    for k in range(n):
        eu, ev = uv[k, 0], uv[k, 1]
        if not (abs(eu) <= 1e9 and abs(ev) <= 1e9):
            continue
        cu, cv = int(np.rint(eu)), int(np.rint(ev))
        out[k, 0], out[k, 1] = max(cu - s, 0), max(cv - s, 0)
        out[k, 2], out[k, 3] = min(cu + s + 1, w), min(cv + s + 1, h)
    return out


@numba.njit(cache=True)
def _outside_windows(sq, rects):  # pragma: no cover - compiled
    """For each non-empty square ``(x0, y0, x1, y1)`` of ``sq`` (n, 4), whether no single
    rectangle of ``rects`` (m, 4, the same layout) holds it; the k-th rectangle is tried
    first (the window asked for the k-th marker)."""
    n, m = sq.shape[0], rects.shape[0]
    out = np.zeros(n, np.bool_)
    for k in range(n):
        x0, y0, x1, y1 = sq[k, 0], sq[k, 1], sq[k, 2], sq[k, 3]
        if x1 <= x0 or y1 <= y0:
            continue
        inside = False
        for i in range(-1, m):
            r = k if i < 0 else i
            if r >= m:
                continue
            if rects[r, 0] <= x0 and rects[r, 1] <= y0 and x1 <= rects[r, 2] and y1 <= rects[r, 3]:
                inside = True
                break
        out[k] = not inside
    return out


@numba.njit(cache=True)
def _search_plan(uv, s, w, h, rects):  # pragma: no cover - compiled
    """What :meth:`DriftWatch._from_windows` needs, in one call: the search squares of
    the pixels ``uv`` (:func:`_squares`, half-side ``s``, ``w`` x ``h`` sensor), the
    windows ``rects`` ((m, 4): u0, v0, width, height px) as ``(x0, y0, x1, y1)``, how
    many squares no single window holds (:func:`_outside_windows`: which, in ``out``),
    and the non-empty squares as boxes ``(x0, y0, width, height)`` px, in order."""
    sq = _squares(uv, s, w, h)
    m = rects.shape[0]
    r = np.empty((m, 4), np.int64)
    for i in range(m):
        r[i, 0], r[i, 1] = rects[i, 0], rects[i, 1]
        r[i, 2], r[i, 3] = rects[i, 0] + rects[i, 2], rects[i, 1] + rects[i, 3]
    out = _outside_windows(sq, r)
    n_out = 0
    for k in range(out.shape[0]):
        n_out += out[k]
    boxes = np.empty((sq.shape[0], 4), np.int64)
    n = 0
    for k in range(sq.shape[0]):
        if sq[k, 2] > sq[k, 0] and sq[k, 3] > sq[k, 1]:
            boxes[n, 0], boxes[n, 1] = sq[k, 0], sq[k, 1]
            boxes[n, 2], boxes[n, 3] = sq[k, 2] - sq[k, 0], sq[k, 3] - sq[k, 1]
            n += 1
    return sq, r, out, n_out, boxes[:n]


@numba.njit(cache=True)
def _hide_near(exp, bu, bv, reach):  # pragma: no cover - compiled
    """A copy of the pixels ``exp`` (n, 2) with NaN rows for those closer than ``reach``
    px to ``(bu, bv)`` (``math.hypot``: numpy's ``hypot``, the C library's)."""
    out = exp.copy()
    for k in range(exp.shape[0]):
        if math.hypot(exp[k, 0] - bu, exp[k, 1] - bv) < reach:
            out[k, 0] = np.nan
            out[k, 1] = np.nan
    return out


@numba.njit(cache=True)
def _drop_near(found, bu, bv, reach):  # pragma: no cover - compiled
    """NaN, in place, the rows of ``found`` (n, 2) px closer than ``reach`` px to
    ``(bu, bv)``."""
    for k in range(found.shape[0]):
        if math.hypot(found[k, 0] - bu, found[k, 1] - bv) < reach:
            found[k, 0] = np.nan
            found[k, 1] = np.nan


@numba.njit(cache=True)
def _drifts(found, exp):  # pragma: no cover - compiled
    """The distances, px, of the rows of ``found`` (n, 2) with both coordinates finite
    from those of ``exp``, in row order (``math.hypot`` of the differences)."""
    d = np.empty(found.shape[0])
    n = 0
    for k in range(found.shape[0]):
        fu, fv = found[k, 0], found[k, 1]
        if math.isfinite(fu) and math.isfinite(fv):
            d[n] = math.hypot(fu - exp[k, 0], fv - exp[k, 1])
            n += 1
    return d[:n]


def correct_pose(camera: Camera, world: np.ndarray, uv: np.ndarray) -> Camera:
    """The camera re-posed to image ``world`` (n >= 4, m) at ``uv`` (px), intrinsics held.

    ``camera`` is split into ``K [R | t]`` (:meth:`Camera.decompose`); a
    mirrored camera (``det R = -1``, as the paper's eq. 10) is written as a
    proper rotation of the mirrored world ``D X``, ``D = diag(1, 1, -1)``.  The
    pixels are normalised by ``K^-1`` (so any skew is exact) and
    ``cv2.solvePnP`` (iterative, from the old pose) finds the new rotation and
    translation.

    Examples
    --------
    >>> import math
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.model.dynamics import plate_rotation
    >>> cam = Camera.from_params(RigParams())
    >>> knocked = cam.moved(plate_rotation([0.0, math.radians(1.0)]))
    >>> W = marker_world(RigParams(), [0.0, 0.0])
    >>> fixed = correct_pose(cam, W, knocked.project(W))
    >>> float(np.abs(fixed.project(W) - knocked.project(W)).max()) < 1e-3   # px
    True
    """
    import cv2

    d = camera.decompose()
    D = np.eye(3) if d.proper else np.diag([1.0, 1.0, -1.0])
    R0 = d.R @ D
    W = np.asarray(world, float) @ D.T
    uv = camera.undistort(np.asarray(uv, float))  # identity without lens distortion
    x = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(d.K).T
    xn = np.ascontiguousarray(x[:, :2] / x[:, 2:3]).reshape(-1, 1, 2)
    rvec0, _ = cv2.Rodrigues(R0)
    ok, rvec, tvec = cv2.solvePnP(np.ascontiguousarray(W).reshape(-1, 1, 3), xn, np.eye(3),
                                  None, rvec0.copy(), d.t.reshape(3, 1).copy(),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ValueError("solvePnP found no pose")
    R = cv2.Rodrigues(rvec)[0] @ D
    M = d.K @ np.column_stack([R, tvec.reshape(3)])
    return Camera(M, camera.width, camera.height, K=camera.K, dist=camera.dist)


class DriftWatch:
    """Watches the plate markers during a run (see the module docstring).

    The loop calls :meth:`due` before it reads a frame (a whole frame when
    due) and :meth:`check` after it located the ball in it.

    Parameters
    ----------
    params : RigParams
        Plate geometry (eq. 11), ball radius.
    config : DriftConfig, optional

    Attributes
    ----------
    state : str
        ``"ok"``, ``"moved"`` (reported, not corrected) or ``"stopped"``.
    drift_px : float
        The last check's median marker drift, px (NaN before the first).
    corrections : list of dict
        One per re-estimated pose: ``t_s``, ``drift_px``, ``residual_px``.

    Examples
    --------
    >>> import math
    >>> from ballplate import RigParams, SimulatedRig
    >>> from ballplate.loop import Loop, VisionLocator
    >>> from ballplate.control.reference import Step
    >>> from ballplate.control.registry import make_controller
    >>> p = RigParams()
    >>> rig = SimulatedRig(p, seed=0)
    >>> loop = Loop(rig, rig, make_controller("default", p), VisionLocator(rig.camera, p), p,
    ...             watch=DriftWatch(p))
    >>> _ = loop.run(Step((0, 0), (0, 0)), duration=0.3)
    >>> rig.move_camera(pitch=math.radians(1.0))   # knocked
    >>> r = loop.run(Step((0, 0), (0, 0)), duration=0.6)
    >>> loop.alarms.kinds(), loop.watch.state
    (['camera_moved', 'camera_corrected'], 'ok')
    """

    def __init__(self, params, config: DriftConfig | None = None) -> None:
        self.params = params
        self.config = config or DriftConfig()
        self.state = "ok"
        self.drift_px = math.nan
        self.corrections: list[dict] = []
        self._strikes = 0
        self._frames = 0
        self._mm_per_px: float | None = None
        self._canvas: np.ndarray | None = None  # the sensor the windows are pasted on

    def due(self) -> bool:
        """Whether the frame about to be read is checked (counts the frames)."""
        k = self._frames
        self._frames += 1
        return self.state != "stopped" and k % int(self.config.every) == 0

    def _scale(self, cam: Camera) -> float:
        """mm on the level plate per px at its centre (for messages)."""
        if self._mm_per_px is None:
            uv = cam.project(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]))
            self._mm_per_px = 10.0 / float(np.linalg.norm(uv[1] - uv[0]))
        return self._mm_per_px

    def measure(self, cam: Camera, image: np.ndarray, tilt: np.ndarray,
                ball_uv=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Markers found near where ``cam`` puts them: ``(world (9, 3) m, expected (9, 2)
        px, found (9, 2) px with NaN rows for markers not found or near the ball)``."""
        W, exp = _markers_seen(self.params, cam, tilt)
        return self._measure(cam, image, W, exp, ball_uv)

    def _measure(self, cam: Camera, image: np.ndarray, W: np.ndarray, exp: np.ndarray,
                 ball_uv=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`measure` with the markers' world points ``W`` and pixels ``exp`` at hand."""
        from ballplate.vision.detect import detect_markers

        search = self.config.search_px
        bu, bv = (math.nan, math.nan) if ball_uv is None else np.asarray(
            ball_uv, float).reshape(2).tolist()
        if math.isfinite(bu) and math.isfinite(bv):
            # a marker under or beside the ball is hidden or pulled: not used (one expected
            # near the ball is not searched for: its row is NaN, as one found near it)
            r_px = float(self.params.ball.radius) * 1e3 / self._scale(cam) + 12.0
            exp_c = np.ascontiguousarray(exp, float)
            found = detect_markers(image, _hide_near(exp_c, bu, bv, r_px + search / 2),
                                   search_radius=search)
            _drop_near(found, bu, bv, r_px)
        else:
            found = detect_markers(image, exp, search_radius=search)
        return W, exp, found

    def windows(self, cam: Camera, tilt: np.ndarray) -> list[tuple[int, int, int, int]]:
        """The patches of a frame a check reads, ``(u0, v0, w, h)`` px, for a frame source
        that renders windows (``CAP_WINDOWS``): each marker's search square around where
        ``cam`` puts it at ``tilt`` (rad, a guess of the capture's: the latest encoder
        tilt), widened by :data:`WINDOW_MARGIN_PX` for the tilt's change until the capture.
        :meth:`check` uses them only where they hold the squares it searches."""
        h, w = cam.shape[:2]
        s = int(math.ceil(self.config.search_px)) + WINDOW_MARGIN_PX
        sq = _squares(_markers_seen(self.params, cam, tilt)[1], s, w, h)
        return [(x0, y0, x1 - x0, y1 - y0) for x0, y0, x1, y1 in sq.tolist()
                if x1 > x0 and y1 > y0]

    def _from_windows(self, cam: Camera, frame, tilt: np.ndarray,
                      expected: np.ndarray | None = None) -> np.ndarray | None:
        """The frame's windows pasted on a sensor-sized canvas, or None unless they hold every
        square :func:`~ballplate.vision.detect.detect_markers` searches (the same squares
        of the same frame: the same result as on the whole frame).  ``expected``: the
        markers' pixels at ``tilt`` when already at hand.  The canvas is the watch's own,
        kept from check to check: outside the windows it holds earlier frames' pixels,
        which no search square reads.

        Windows drawn on demand (``frame.windows.paint`` and ``.rects``, a simulated
        frame's :class:`~ballplate.rig.simulated.FramePatches`): the same test on the
        windows asked for, then only the search squares are drawn and pasted (the same
        pixels where the search reads)."""
        h, w = cam.shape[:2]
        paint = getattr(frame.windows, "paint", None)
        if paint is not None:
            rects = np.array(frame.windows.rects, np.int64).reshape(-1, 4)
        else:
            rects = np.array([(u0, v0, patch.shape[1], patch.shape[0])
                              for (u0, v0), patch in frame.windows], np.int64).reshape(-1, 4)
        if expected is None:
            expected = _markers_seen(self.params, cam, tilt)[1]
        sq, rects, out, n_out, boxes = _search_plan(
            np.ascontiguousarray(expected, float), int(math.ceil(self.config.search_px)), w,
            h, rects)
        if n_out:  # squares no single window holds: the windows' union may
            have = np.zeros((h, w), bool)
            for a, b, c, d in rects.tolist():
                have[b:d, a:c] = True
            for x0, y0, x1, y1 in sq[out].tolist():
                if not have[y0:y1, x0:x1].all():
                    return None
        img = self._canvas
        if img is None or img.shape != (h, w):
            img = self._canvas = np.zeros((h, w), np.uint8)
        if paint is not None:  # only the squares searched (boxes: x0, y0, width, height)
            into = getattr(paint, "into", None)
            if into is not None:  # drawn in place on the canvas (the renderer's painter)
                return into(img, boxes, True)  # squares inside the sensor
            todo = [tuple(b) for b in boxes.tolist()]
            for (u0, v0, pw, ph), patch in zip(todo, paint(todo), strict=True):
                img[v0:v0 + ph, u0:u0 + pw] = patch
            return img
        for (u0, v0), patch in frame.windows:
            ph, pw = patch.shape[:2]
            img[v0:v0 + ph, u0:u0 + pw] = patch
        return img

    def check(self, loop, frame, tilt: np.ndarray, ball_uv=None) -> None:
        """Check one whole frame (or its marker windows, ``frame.windows``); alarms,
        corrections and stops go through ``loop``."""
        cam = loop.locator.camera
        img = np.asarray(frame.image)
        W, exp = _markers_seen(self.params, cam, tilt)
        if frame.windows and img.ndim == 2:
            img = self._from_windows(cam, frame, tilt, exp)
            if img is None:
                return  # the tilt moved more than the margin: no check on this frame
        elif img.shape != cam.shape or tuple(frame.origin) != (0, 0):
            return  # not a whole frame (a camera that cannot give one is not watched)
        cfg = self.config
        W, exp, found = self._measure(cam, img, W, exp, ball_uv)
        d = _drifts(found, np.ascontiguousarray(exp, float)).tolist()
        n_ok = len(d)
        # the median (numpy's: the middle one, or the mean of the middle two)
        d.sort()
        m = n_ok // 2
        self.drift_px = ((d[m] if n_ok % 2 else (d[m - 1] + d[m]) / 2.0)
                         if n_ok >= cfg.min_markers else math.inf)
        if self.drift_px < cfg.threshold_px:
            self._strikes = 0
            return
        self._strikes += 1
        if self._strikes < cfg.confirm:
            return
        beyond = n_ok < cfg.min_markers or self.drift_px > cfg.stop_px
        if self.state == "moved" and not beyond:
            return  # reported already, not corrected (auto_correct off)
        mm = self.drift_px * self._scale(cam)
        what = (f"plate markers {self.drift_px:.1f} px (~{mm:.1f} mm on the plate) from where "
                "the calibration puts them" if n_ok >= cfg.min_markers else
                f"only {n_ok} of 9 plate markers within {cfg.search_px:.0f} px of where the "
                "calibration puts them")
        loop.alarm("camera_moved", f"{what}: the camera moved")
        if beyond:
            limit = f", beyond the {cfg.stop_px:.0f} px limit" if n_ok >= cfg.min_markers else ""
            self._stop(loop, f"the camera moved ({what}{limit}); plate levelled, run stopped")
            return
        if not cfg.auto_correct:
            self.state = "moved"
            return
        ok = np.all(np.isfinite(found), axis=1)
        try:
            new = correct_pose(cam, W[ok], found[ok])
        except ValueError:
            new = None
        res = math.inf if new is None else float(np.median(np.hypot(
            *(new.project(W[ok]) - found[ok]).T)))
        if not res < cfg.threshold_px / 2:
            self._stop(loop, f"the camera moved ({what}) and its pose could not be "
                       f"re-estimated (residual {res:.1f} px); plate levelled, run stopped")
            return
        loop.locator.camera = new
        self.corrections.append({"t_s": loop.t_run, "drift_px": self.drift_px,
                                 "residual_px": res})
        loop.alarm("camera_corrected", f"camera pose re-estimated from {n_ok} plate markers "
                   f"(PnP): drift {self.drift_px:.1f} px, residual {res:.2f} px; run goes on")
        self._strikes = 0
        self.state = "ok"

    def _stop(self, loop, reason: str) -> None:
        self.state = "stopped"
        loop.stop(reason)
