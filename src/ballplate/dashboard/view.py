"""The camera view for the dashboard: JPEG frames with their overlay, made off the loop thread.

:class:`ViewEncoder` runs in its own thread while at least one viewer is
connected.  It wakes when the loop has published a frame
(:attr:`ballplate.dashboard.engine.LiveLoop.frame_ready`), so its work falls in the
loop's wait for the next frame; on the frames of a fixed ``fps`` grid of capture
times it takes that frame (:attr:`ballplate.dashboard.engine.LiveLoop.latest`),
makes the JPEG and the overlay geometry of *that* frame (so the drawing matches the
picture) and publishes one message, :attr:`ViewEncoder.view`; then it calls the
listeners (:meth:`ViewEncoder.listen`: the WebSocket handlers, which send then).
A real camera's full frame is encoded with OpenCV (which releases the GIL); the
simulator's frame is rendered from the frame's true state at capture by a renderer
in a child process (:mod:`ballplate.dashboard._render`), so neither the render nor
the encoding competes with the loop.

A message is ``4-byte big-endian length n | n bytes of JSON | JPEG``; the JSON
holds the overlay in sensor pixels (:func:`overlay`) and the capture time on
the wall clock (``capture_wall_ms``) for the camera-to-browser latency.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import subprocess
import threading
from typing import Any

import numpy as np

from ballplate import units

VIEW_FPS = 25.0
"""Most camera-view frames sent a second (the issue asks >= 20)."""

JPEG_QUALITY = 80
"""JPEG quality of the view, 0-100 (assumption: a 640 x 480 grey frame at 80 is ~15 kB,
plenty for a local link and sharp enough to see the ball)."""

TRAIL_S = 2.0
"""How much of the estimate's past the trail shows, s."""

IDLE_WAKE = 0.1
"""Listeners are called this often while the loop publishes no frame, s."""


def pixel_to_plate(camera: Any, params: Any, uv: Any, tilt: Any) -> np.ndarray:
    """Plate point (x, y), m, whose ball centre the camera sees at pixel ``uv`` at ``tilt``.

    The pixel ray meets the plane of ball centres at the tilt (eq. 11-14,
    :func:`ballplate.vision.localize.locate_ball` without the silhouette
    correction: a click marks where the ball's centre should be seen).

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> from ballplate.vision.localize import ball_centre_world
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> tilt = np.radians([1.0, -2.0])
    >>> uv = cam.project(ball_centre_world(p, tilt, np.array([0.04, -0.03])))   # px
    >>> (pixel_to_plate(cam, p, uv, tilt) * 1000).round(6)   # mm
    array([ 40., -30.])
    """
    from ballplate.vision.localize import locate_ball

    return np.asarray(locate_ball(camera, np.asarray(uv, float), np.asarray(tilt, float),
                                  params, correct_bias=False), float)


def project_plate(camera: Any, params: Any, tilt: Any, pts: Any, ball: bool = True) -> np.ndarray:
    """Pixels (N, 2) of plate points (N, 2), m, at ``tilt`` (rad): a ball's centre at each
    point when ``ball``, else the point on the plate surface."""
    from ballplate.vision.localize import ball_centre_world, plate_to_world

    pts = np.asarray(pts, float).reshape(-1, 2)
    tilt = np.asarray(tilt, float)
    if ball:
        W = ball_centre_world(params, tilt, pts)
    else:
        W = plate_to_world(params, tilt, np.column_stack([pts, np.zeros(len(pts))]))
    return camera.project(W)


def overlay(latest: Any, camera: Any, params: Any, trail: np.ndarray | None = None) -> dict:
    """Overlay of one frame in sensor pixels: plate outline and axes, detected ball, estimate,
    reference, target, trail, reference path and the detector's window.

    Parameters
    ----------
    latest : ballplate.dashboard.engine.Latest
    camera : Camera
    params : RigParams
    trail : numpy.ndarray, optional
        (N, 2) past estimates, m.

    Returns
    -------
    dict
        ``{"plate": [[u, v] x 4], "axes": {"o", "x", "y"}, "detected", "estimate",
        "reference", "target": [u, v] or None, "trail", "path": [[u, v], ...] or None,
        "window": [u0, v0, w, h] or None}``, px.
    """
    row = latest.row
    tilt = np.array([row["alpha_rad"], row["beta_rad"]])
    if not np.all(np.isfinite(tilt)):
        tilt = np.zeros(2)
    hw = float(params.plate.half_width)
    corners = np.array([[hw, hw], [-hw, hw], [-hw, -hw], [hw, -hw]])
    axes = np.array([[0.0, 0.0], [0.05, 0.0], [0.0, 0.05]])
    surf = project_plate(camera, params, tilt, np.vstack([corners, axes]), ball=False)

    def one(x, y):
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        return project_plate(camera, params, tilt, [(x, y)])[0].tolist()

    det = (row["u_px"], row["v_px"])
    out = {
        "plate": surf[:4].tolist(),
        "axes": {"o": surf[4].tolist(), "x": surf[5].tolist(), "y": surf[6].tolist()},
        "detected": [float(det[0]), float(det[1])] if all(map(math.isfinite, det)) else None,
        "estimate": one(row["x_est_m"], row["y_est_m"]),
        "reference": one(row["x_ref_m"], row["y_ref_m"]),
        "target": one(*latest.target),
        "trail": None, "path": None,
        "window": list(latest.roi) if latest.roi is not None else None,
    }
    if trail is not None and len(trail):
        good = trail[np.all(np.isfinite(trail), axis=1)]
        if len(good):
            out["trail"] = project_plate(camera, params, tilt, good).round(1).tolist()
    if latest.reference_path is not None:
        out["path"] = project_plate(camera, params, tilt, latest.reference_path).round(1).tolist()
    return out


def pack(meta: dict, jpeg: bytes) -> bytes:
    """One view message: length-prefixed JSON, then the JPEG.

    >>> msg = pack({"seq": 3}, b"JPEG")
    >>> n = struct.unpack(">I", msg[:4])[0]
    >>> json.loads(msg[4:4 + n]), msg[4 + n:]
    ({'seq': 3}, b'JPEG')
    """
    head = json.dumps(meta, allow_nan=False).encode()
    return struct.pack(">I", len(head)) + head + jpeg


class ViewEncoder:
    """Makes the view messages for the connected viewers, in its own thread.

    Parameters
    ----------
    live : ballplate.dashboard.engine.LiveLoop
    fps : float
        Most frames a second (:data:`VIEW_FPS`).
    quality : int
        JPEG quality.
    seed : int
        Seed of the simulator view's renderer noise.

    Attributes
    ----------
    viewers : int
        Viewers connected (the WebSocket handlers count themselves in and out).
    view : tuple of (int, bytes) or None
        ``(number, message)`` of the latest view message.
    """

    def __init__(self, live: Any, fps: float = VIEW_FPS, quality: int = JPEG_QUALITY,
                 seed: int = 1) -> None:
        self.live = live
        self.fps = float(fps)
        self.quality = int(quality)
        self.seed = int(seed)
        self.viewers = 0
        self.view: tuple[int, bytes] | None = None
        self.encoded = 0
        self.error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: Any = None
        self._lock = threading.Lock()
        self._listeners: tuple[Any, ...] = ()

    def start(self) -> None:
        """Start the encoder thread (and, for the simulator, its renderer process)."""
        if self.live.simulated:
            import os
            import pickle
            import sys
            from pathlib import Path

            import ballplate

            env = dict(os.environ)
            here = str(Path(ballplate.__file__).resolve().parents[1])
            env["PYTHONPATH"] = os.pathsep.join(p for p in (here, env.get("PYTHONPATH")) if p)
            self._proc = subprocess.Popen(  # noqa: S603 - our own module, our interpreter
                [sys.executable, "-m", "ballplate.dashboard._render"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, env=env)
            blob = pickle.dumps((self.live.params, self.seed, self.quality))
            self._proc.stdin.write(struct.pack(">I", len(blob)) + blob)
            self._proc.stdin.flush()
        self._thread = threading.Thread(target=self._run, name="ballplate-view", daemon=True)
        self._thread.start()

    def listen(self, callback: Any) -> None:
        """Call ``callback()`` (from the encoder thread; it must be quick and thread-safe)
        after each loop frame, once any view message of that frame is published, and every
        :data:`IDLE_WAKE` s while the loop publishes nothing."""
        with self._lock:
            self._listeners = (*self._listeners, callback)

    def unlisten(self, callback: Any) -> None:
        """Stop calling ``callback``."""
        with self._lock:
            self._listeners = tuple(c for c in self._listeners if c is not callback)

    def _notify(self) -> None:
        for cb in self._listeners:
            try:
                cb()
            except Exception:  # noqa: BLE001, S112 - a closed viewer's callback; others go on
                continue

    def _run(self) -> None:
        if self._proc is not None and self._proc.stdout.read(5) != b"ready":
            self.error = "view renderer failed to start"
            return
        last_seq, last_slot, w0 = -1, None, None
        ready = self.live.frame_ready
        while not self._stop.is_set():
            live = self.live
            if not ready.wait(IDLE_WAKE):
                self._notify()  # the loop has stopped or stalled: the states still go out
                continue
            ready.clear()
            if self.viewers <= 0:
                live.view_wanted = False
                continue
            live.view_wanted = True
            latest = live.latest
            asked = False
            if latest is not None and latest.seq != last_seq:
                # frames on a fixed grid of capture times, fps a second of wall time
                w0 = latest.capture_wall if w0 is None else w0
                slot = math.floor((latest.capture_wall - w0) * self.fps + 0.25)
                asked = (last_slot is None or slot > last_slot) and self._ask(latest)
            # the state messages go out now, at the start of the loop's wait for its next
            # frame (while the renderer child draws this one)
            self._notify()
            if asked and self._finish(latest):
                last_seq, last_slot = latest.seq, slot  # (no image: the next frame tries)
                self._notify()  # the view message goes out

    def _ask(self, latest: Any) -> bool:
        """Start the frame's image: the simulator's renderer child is sent its true state
        (it renders while this thread does the overlay); False when there is no image."""
        if self._proc is None:
            return latest.full is not None
        truth = latest.frame.truth or {}
        if "ball_pos" not in truth:
            return False
        state = np.concatenate([truth["tilt"], truth["ball_pos"], truth["ball_vel"]])
        try:
            self._proc.stdin.write(struct.pack("<6d", *map(float, state)))
            self._proc.stdin.flush()
        except (struct.error, OSError) as exc:
            self.error = f"view renderer failed: {exc}"
            self._stop.set()
            return False
        return True

    def _collect(self, latest: Any) -> bytes | None:
        """The JPEG of the frame :meth:`_ask` started (the child's, or OpenCV's of a real
        camera's full frame, which releases the GIL while it encodes)."""
        if self._proc is not None:
            try:
                n = struct.unpack(">I", self._proc.stdout.read(4))[0]
                return self._proc.stdout.read(n) or None
            except (struct.error, OSError) as exc:
                self.error = f"view renderer failed: {exc}"
                self._stop.set()
                return None
        import cv2

        ok, buf = cv2.imencode(".jpg", latest.full, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        return buf.tobytes() if ok else None

    def _finish(self, latest: Any) -> bool:
        """The overlay, the JPEG, the message published; False when there was no image."""
        try:
            meta = self._meta(latest)
        except Exception as exc:  # noqa: BLE001 - a bad frame is skipped, said once
            meta, self.error = None, f"view: {type(exc).__name__}: {exc}"
        jpeg = self._collect(latest)  # always read: the child's answer must not stay queued
        if jpeg is None:
            return False
        if meta is not None:
            try:
                self.view = (latest.seq, pack(meta, jpeg))
                self.encoded += 1
            except Exception as exc:  # noqa: BLE001 - a bad frame is skipped, said once
                self.error = f"view: {type(exc).__name__}: {exc}"
        return True

    def _jpeg(self, latest: Any) -> bytes | None:
        """The frame's JPEG (:meth:`_ask` then :meth:`_collect`), None without an image."""
        return self._collect(latest) if self._ask(latest) else None

    def _meta(self, latest: Any) -> dict:
        from ballplate.rig.record import json_safe

        live = self.live
        n = int(TRAIL_S * live.params.camera.fps)
        rows = [r for _, r in list(live.rows)[-n::2]]
        trail = np.array([[r["x_est_m"], r["y_est_m"]] for r in rows]) if rows else None
        cam = live.camera
        return json_safe({
            "seq": latest.seq, "t_s": latest.row["t_s"],
            "capture_wall_ms": units.s_to_ms(latest.capture_wall),
            "width": cam.width, "height": cam.height,
            "overlay": overlay(latest, cam, live.params, trail),
        })

    def close(self) -> None:
        """Stop the thread and the renderer process."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._proc is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()  # the renderer ends at the end of its input
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


__all__ = ["JPEG_QUALITY", "VIEW_FPS", "ViewEncoder", "overlay", "pack", "pixel_to_plate",
           "project_plate"]
