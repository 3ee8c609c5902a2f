"""Camera backends: ``cv2.VideoCapture`` on a device index or a video file, a
:class:`~ballplate.interfaces.FrameSource`.  File playback is also the replay backend.

OpenCV is imported when a device is opened, never at import.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import CameraError, FrameSizeError, FrameSourceError
from ballplate.interfaces import CAP_EOF, CAP_ROI, Frame


# ==== the camera ==========================================================================
class OpenCVCamera:
    """``cv2.VideoCapture`` on a device index or a video file (a FrameSource).

    Parameters
    ----------
    source : int or str
        Device index (``0``) or path of a video file.
    fps : float
        Frame rate asked of a device; for files, the file's own rate is used
        unless it reports none.
    latency : float
        Capture-to-delivery latency of the device, s (measured or assumed;
        devices do not report it).  Capture time = delivery time - latency.
    width, height : int, optional
        Frame size asked of a device.
    clock : callable
        Rig clock, s.
    expected_size : (int, int), optional
        Frame size (width, height), px, the calibration is for (the rig file's
        ``camera.width``/``camera.height``): the first frame of another size
        raises :class:`~ballplate.errors.FrameSizeError` naming the source,
        both sizes and ``size_from``.
    size_from : str
        Where ``expected_size`` comes from, for that message (the rig file).
    paced : bool
        For a file: deliver each frame at its time (``index / fps`` after the
        first read, on ``clock``), as a live camera would, with times on the
        rig clock.  False (replay): as fast as it is read, times from the
        frame number.

    Notes
    -----
    Frames come as the device gives them: BGR (H, W, 3) from a colour camera or
    video; grey (H, W) from a grey one, and from a source whose first frame has
    three equal channels, within 4 grey levels of codec noise (a grey video,
    which OpenCV decodes to BGR), so that a grey source keeps its grey frames.
    :attr:`colour` says which.
    At the end of a file :attr:`eof` is True and :meth:`read` returns None.
    Capabilities: ``roi`` (cut out after capture); a file also ``eof``.
    """

    def __init__(
        self,
        source: int | str,
        *,
        fps: float = 50.0,
        latency: float = 0.03,
        width: int | None = None,
        height: int | None = None,
        clock: Any = time.monotonic,
        paced: bool = False,
        expected_size: tuple[int, int] | None = None,
        size_from: str = "the rig file",
    ) -> None:
        import cv2

        self._cv2 = cv2
        try:  # OpenCV's own warnings would spoil our one-line errors
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        except AttributeError:  # pragma: no cover - older OpenCV builds
            pass
        self.source = source
        self.is_file = not isinstance(source, int)
        if self.is_file and not Path(str(source)).exists():
            raise CameraError(f"camera file {source}: no such file")
        self.cap = cv2.VideoCapture(source if not self.is_file else str(source))
        if not self.cap.isOpened():
            kind = "file" if self.is_file else "device"
            raise CameraError(f"camera {kind} {source}: cannot open; check [camera] source")
        if not self.is_file:
            if width:
                self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            if height:
                self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap.set(cv2.CAP_PROP_FPS, fps)
        file_fps = self.cap.get(cv2.CAP_PROP_FPS) if self.is_file else 0.0
        self.fps = float(file_fps) if file_fps and file_fps > 0 else float(fps)
        self.latency = float(latency)
        self.clock = clock
        self.index = 0
        self.eof = False
        self.capabilities = frozenset({CAP_ROI, CAP_EOF} if self.is_file else {CAP_ROI})
        self.paced = bool(paced)
        self._t_start: float | None = None
        self.expected_size = None if expected_size is None else (
            int(expected_size[0]), int(expected_size[1]))
        self.size_from = size_from
        self.colour: bool | None = None  # known at the first frame

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame, uint8 BGR or grey (the ROI is cut out after capture), or None."""
        if self.eof:
            return None
        ok, img = self.cap.read()
        if not ok or img is None:
            if self.is_file:
                self.eof = True
            return None
        t_now = self.clock()
        self.index += 1
        if self.colour is None:  # a grey source (its channels equal but for codec noise)
            if img.ndim == 3:
                c = img.astype(np.int16)
                spread = max(int(np.abs(c[..., 0] - c[..., 1]).max()),
                             int(np.abs(c[..., 0] - c[..., 2]).max()))
            self.colour = img.ndim == 3 and spread > 4
        if img.ndim == 3 and not self.colour:
            img = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2GRAY)
        if self.index == 1 and self.expected_size is not None:
            self._check_size(img.shape[1], img.shape[0])
        if self.is_file and self.paced:
            if self._t_start is None:
                self._t_start = t_now
            due = self._t_start + (self.index - 1) / self.fps + self.latency
            # bounded in wall time: a rig clock that stops (a lock-step emulator)
            # must end the run with a message, not hang it
            wall_deadline = time.monotonic() + max(0.0, due - self.clock()) + 1.0
            while self.clock() < due:
                if time.monotonic() > wall_deadline:
                    raise CameraError(
                        f"camera file {self.source}: the rig clock does not advance; "
                        "pace a video camera with a real-time board (ballplate emulate-board)"
                    )
                time.sleep(min(0.002, max(0.0, due - self.clock())))
            t_delivery = self.clock()
            t_capture = t_delivery - self.latency
        elif self.is_file:
            t_capture = (self.index - 1) / self.fps
            t_delivery = t_capture + self.latency
        else:
            t_delivery = t_now  # the rig clock, as the board's (rate limits, run time)
            t_capture = t_delivery - self.latency
        origin = (0, 0)
        if roi is not None:
            u0, v0, w, h = (int(v) for v in roi)
            H, W = img.shape[:2]
            u0, v0 = max(0, min(u0, W - 1)), max(0, min(v0, H - 1))
            img = np.ascontiguousarray(img[v0 : v0 + h, u0 : u0 + w])
            origin = (u0, v0)
        return Frame(img, t_capture, self.index, origin, t_delivery, None)

    def _check_size(self, width: int, height: int) -> None:
        """Refuse frames of another size than the calibration's (FrameSizeError)."""
        ew, eh = self.expected_size  # type: ignore[misc]
        if (width, height) != (ew, eh):
            kind = "video file" if self.is_file else "camera device"
            raise FrameSizeError(
                f"{kind} {self.source}: frames are {width}x{height} px but {self.size_from} "
                f"says camera.width x camera.height = {ew}x{eh} px; set camera.width = "
                f"{width}, camera.height = {height} and a camera.calibration made at that "
                f"size, or use a source of {ew}x{eh} px"
            )

    @property
    def frame_count(self) -> int | None:
        """Frames in a video file (as its container reports them); None for a device."""
        if not self.is_file:
            return None
        n = self.cap.get(self._cv2.CAP_PROP_FRAME_COUNT)
        return int(n) if n and n > 0 else None

    def close(self) -> None:
        """Release the device or file (a second call does nothing)."""
        self.cap.release()




# ==== frames from files ===================================================================
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
"""File name endings read as images (case-insensitive)."""


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FrameSourceError(f"{path}: cannot read as an image (OpenCV cannot decode it)")
    if img.dtype != np.uint8:
        raise FrameSourceError(f"{path}: {img.dtype} pixels; give 8-bit images")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    return img


def iter_frames(source: str | int, limit: int | None = None):
    """Frames of an image, a folder of images (sorted by name), a video file or a
    camera device (an int, or a string of digits): yields ``(index, image)``, the
    image uint8 BGR or grey as the source gives it.

    Raises
    ------
    FrameSourceError
        A missing path, a folder without images, an image or video that cannot be read.
    CameraError
        A camera device that cannot be opened.
    """
    if isinstance(source, int) or str(source).isdigit():
        cam = OpenCVCamera(int(source))
        try:
            for k in range(limit if limit is not None else 10**9):
                f = cam.read()
                if f is None:
                    break
                yield k, f.image
        finally:
            cam.close()
        return
    path = Path(str(source))
    if not path.exists():
        raise FrameSourceError(f"{path}: no such file or folder")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise FrameSourceError(f"{path}: no images in this folder (looked for "
                                   f"{', '.join(IMAGE_SUFFIXES)})")
        for k, p in enumerate(files[:limit]):
            yield k, _read_image(p)
        return
    if path.suffix.lower() in IMAGE_SUFFIXES:
        yield 0, _read_image(path)
        return
    try:
        cam = OpenCVCamera(str(path))
    except CameraError:
        raise FrameSourceError(f"{path}: cannot open as an image or a video") from None
    try:
        k = 0
        while limit is None or k < limit:
            f = cam.read()
            if f is None:
                break
            yield k, f.image
            k += 1
        if k == 0:
            raise FrameSourceError(f"{path}: no frame could be read (not a video OpenCV "
                                   "can decode?)")
    finally:
        cam.close()
