"""The ``render_mode="human"`` window: frames shown in a matplotlib figure at a fixed rate.

:class:`FrameViewer` draws RGB frames into one figure (``imshow``, then only the image data
is replaced) and paces them: a frame is shown no sooner than ``1 / fps`` s after the last.
matplotlib picks the window toolkit (``MPLBACKEND``, ``matplotlib.use``, or the first GUI
toolkit that works, Tk with the standard library):

* an interactive backend (TkAgg, QtAgg, GTK...): a window; the wait between frames runs the
  toolkit's event loop, so the window stays responsive; closing it stops the drawing;
* a non-interactive backend named by ``MPLBACKEND`` (``MPLBACKEND=Agg``, as in CI and the
  tests): the frames are drawn off-screen into the figure, paced the same way;
* otherwise (no display: matplotlib fell back to Agg by itself, or the toolkit cannot
  start) :class:`~ballplate.errors.DisplayError`, one line naming the fixes.

OpenCV's window functions (``cv2.imshow``) are not an option: opencv-python-headless is built
without them.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ballplate.errors import DisplayError


def _has_display() -> bool:
    """Whether a window can be opened at all: macOS and Windows always, else an X or
    Wayland display in the environment."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _backend() -> tuple[str, bool]:
    """matplotlib's backend (resolving the automatic choice) and whether it is interactive."""
    import matplotlib

    try:
        name = matplotlib.get_backend().lower()
    except Exception as exc:  # MPLBACKEND names a toolkit that cannot start
        raise DisplayError(_no_window(f"matplotlib cannot load its backend ({exc})")) from None
    try:  # matplotlib >= 3.9
        from matplotlib.backends import BackendFilter, backend_registry

        gui = backend_registry.list_builtin(BackendFilter.INTERACTIVE)
    except ImportError:
        from matplotlib import rcsetup

        gui = [b.lower() for b in rcsetup.interactive_bk]
    return name, name in gui


def _no_window(why: str) -> str:
    return (f"render_mode='human' cannot open a window: {why}; use render_mode='rgb_array', "
            f"run under a display (e.g. xvfb-run), or set MPLBACKEND=Agg to draw off-screen")


class FrameViewer:
    """Show RGB frames in a matplotlib figure, at most ``fps`` frames per second.

    Parameters
    ----------
    fps : float
        Frames per second (the environment's ``metadata["render_fps"]``), > 0.
    title : str
        The window's title.
    clock, sleep : callable, optional
        Monotonic clock (s) and the wait used off-screen (default :func:`time.monotonic`,
        :func:`time.sleep`); a window waits in its toolkit's event loop instead.

    Raises
    ------
    DisplayError
        No window can be opened and ``MPLBACKEND`` does not ask for off-screen drawing.

    Examples
    --------
    >>> import numpy as np
    >>> if os.environ.get("MPLBACKEND", "").lower() == "agg":  # off-screen, as in CI
    ...     viewer = FrameViewer(fps=50.0)
    ...     viewer.show(np.zeros((48, 64, 3), np.uint8), "t = 0.00 s")
    ...     viewer.close()
    """

    def __init__(self, fps: float, title: str = "ballplate", *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        name, interactive = _backend()
        if not interactive:
            asked = os.environ.get("MPLBACKEND", "").strip().lower()
            if asked != name:
                why = ("no display (DISPLAY and WAYLAND_DISPLAY are unset)" if not _has_display()
                       else "no GUI toolkit for matplotlib (install tkinter or PyQt)")
                raise DisplayError(_no_window(f"{why}; matplotlib uses {name!r}"))
        self.fps = float(fps)
        self.title = title
        self.backend = name
        self.windowed = interactive
        self.closed = False
        self.frames = 0
        self._clock, self._sleep = clock, sleep
        self._next_s: float | None = None
        self._fig: Any = None
        self._image: Any = None
        self._text: Any = None
        self._buf: np.ndarray | None = None

    @property
    def figure(self) -> Any:
        """The matplotlib figure (None until the first frame)."""
        return self._fig

    def _open(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        h, w = frame.shape[:2]
        try:
            # a figure of its own (a title as the figure's number would be shared by two
            # viewers of the same name)
            fig = plt.figure(figsize=(w / 100.0, h / 100.0), dpi=100)
            if fig.canvas.manager is not None:
                fig.canvas.manager.set_window_title(self.title)
            # figimage: the frame's pixels 1:1 on the canvas, not in axes; RGBA uint8 is the
            # image format matplotlib draws without converting (about half the time of RGB)
            self._image = fig.figimage(self._rgba(frame), origin="upper", resize=True)
            self._text = fig.text(0.01, 0.99, "", color="yellow", fontsize=9, va="top",
                                  family="monospace")
            fig.canvas.mpl_connect("close_event", self._on_close)
            if self.windowed:
                fig.show()
        except DisplayError:
            raise
        except Exception as exc:  # the toolkit failed to open its window
            raise DisplayError(_no_window(f"{self.backend} failed ({exc})".replace("\n", " ")))\
                from None
        self._fig = fig

    def _rgba(self, frame: np.ndarray) -> np.ndarray:
        h, w = frame.shape[:2]
        if self._buf is None or self._buf.shape[:2] != (h, w):
            self._buf = np.full((h, w, 4), 255, np.uint8)
        self._buf[:, :, :3] = frame
        return self._buf

    def _on_close(self, _event: Any) -> None:
        self.closed = True

    def show(self, frame: np.ndarray, text: str = "") -> None:
        """Draw ``frame`` ((h, w, 3) uint8) with ``text`` in its corner, after waiting for
        the frame's slot (``1 / fps`` s after the last one).  Nothing once the window is
        closed."""
        if self.closed:
            return
        if self._fig is None:
            self._open(frame)
        else:
            self._image.set_data(self._rgba(frame))
        self._text.set_text(text)
        now = self._clock()
        wait = 0.0 if self._next_s is None else max(0.0, self._next_s - now)
        canvas = self._fig.canvas
        if self.windowed:
            canvas.draw_idle()
            if wait > 0.0:
                canvas.start_event_loop(wait)  # draws and keeps the window responsive
            else:
                canvas.flush_events()
        else:
            if wait > 0.0:
                self._sleep(wait)
            canvas.draw()
        self._next_s = now + wait + 1.0 / self.fps
        self.frames += 1

    def pixels(self) -> np.ndarray:
        """The figure as drawn, (h, w, 3) uint8 (an empty array before the first frame)."""
        if self._fig is None:
            return np.zeros((0, 0, 3), np.uint8)
        return np.asarray(self._fig.canvas.buffer_rgba())[:, :, :3].copy()

    def close(self) -> None:
        """Close the figure (and its window)."""
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None
        self.closed = True


__all__ = ["FrameViewer"]
