"""Run folders: every run, simulated or real, leaves a complete record.

``RunRecorder`` implements the loop's :class:`~ballplate.loop.Recorder`
interface and writes, in ``runs/<timestamp>-<name>/`` (or a folder given)::

    config.toml     the resolved configuration, written when the run starts
    log.csv         one row per frame, written and flushed as the run goes
    alarms.jsonl    one alarm a line (``ballplate.alarms``), flushed as raised
    summary.json    run summary (given by the caller, plus counts from the log)
    path.png, xy_t.png, tilt_t.png   plots drawn at close (ballplate.plots)
    video.avi       optional annotated camera view (detection and target drawn)

The CSV is flushed after every row, one ``write`` per line (the file is opened
unbuffered: each row goes to the operating system in one call), so a crash or a
SIGKILL loses at most the frame being written (:func:`load_log` drops a
truncated last line).  A row is ``repr`` of each Python float and int (the
shortest text that reads back to the same value), ``nan`` for NaN, 0/1 for a
bool, empty for a missing key.  Values are SI; column names carry their unit
(``x_m``, ``alpha_rad``, ``latency_s``).

Only the video writer needs OpenCV and only the plots need matplotlib; both
are imported when used.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import RecordError, RecordWriteError
from ballplate.results import CONFIG_NAME, LOG_NAME, SUMMARY_NAME, RunResult

VIDEO_NAME = "video.avi"
ALARMS_NAME = "alarms.jsonl"
PLOT_NAMES = ("path.png", "xy_t.png", "tilt_t.png")  # ballplate.plots.plot_run's files



def run_dir_name(name: str, now: _dt.datetime | None = None) -> str:
    """``<YYYYmmdd-HHMMSS>-<name>`` with the name reduced to ``[A-Za-z0-9_.-]``."""
    now = now or _dt.datetime.now()
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "run"
    return f"{now:%Y%m%d-%H%M%S}-{clean}"


def _plain(value: Any) -> Any:
    """TOML-ready copy: tuples to lists, numpy to Python, None dropped, paths to str."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


_REPR_TYPES = frozenset({float, int})
"""Types whose ``repr`` is what :func:`_fmt` writes (``nan``, ``inf`` included)."""


def _fmt(v: Any) -> str:
    if type(v) is float:  # the common case first (a row is mostly Python floats)
        return repr(v) if v == v else "nan"
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        return "nan" if math.isnan(f) else repr(f)
    return str(v)


class RunRecorder:
    """Writes a run folder as the run goes (implements ``loop.Recorder``).

    Parameters
    ----------
    out_dir : str or Path, optional
        The folder to write; created if missing (it may exist but must not
        hold a ``log.csv``).  Default: a new ``<root>/<timestamp>-<name>``.
    name : str
        Run name used in the default folder name.
    root : str or Path
        Parent of the default folder, ``runs``.
    config : dict, optional
        The resolved configuration, written to ``config.toml`` at once.
    video : bool
        Write an annotated ``video.avi`` from :meth:`write_frame` calls.
    fps : float
        Frame rate written into the video file, frames/s.
    plots : bool
        Draw the plots at :meth:`close`.

    Raises
    ------
    RecordError
        The folder cannot be created or already holds a run.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from ballplate.results import RunResult
    >>> tmp = tempfile.TemporaryDirectory()
    >>> out = Path(tmp.name) / "run1"
    >>> with RunRecorder(out, plots=False) as rec:
    ...     rec.write({"t_s": 0.0, "x_m": 0.05})
    ...     rec.write({"t_s": 0.02, "x_m": 0.049})
    >>> print((out / "log.csv").read_text(), end="")   # s, m
    t_s,x_m
    0.0,0.05
    0.02,0.049
    >>> RunResult.from_run_dir(out)["x_m"]   # the log read back, m
    array([0.05 , 0.049])
    >>> sorted(f.name for f in out.iterdir())
    ['log.csv', 'summary.json']
    >>> RunRecorder(out)
    Traceback (most recent call last):
    ...
    ballplate.errors.RecordError: ...run1: already holds a run (log.csv); choose another --out
    >>> tmp.cleanup()
    """

    def __init__(
        self,
        out_dir: str | Path | None = None,
        *,
        name: str = "run",
        root: str | Path = "runs",
        config: dict[str, Any] | None = None,
        video: bool = False,
        fps: float = 50.0,
        plots: bool = True,
    ) -> None:
        if out_dir is None:
            base = Path(root) / run_dir_name(name)
            out = base
            k = 2
            while out.exists():
                out = base.with_name(f"{base.name}-{k}")
                k += 1
        else:
            out = Path(out_dir)
        if (out / LOG_NAME).exists():
            raise RecordError(f"{out}: already holds a run ({LOG_NAME}); choose another --out")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordError(f"{out}: cannot create the run folder ({exc.strerror})") from None
        self.path = out
        self.columns: list[str] | None = None
        self._column_set: frozenset[str] = frozenset()  # set(columns), fixed by the first row
        self.rows = 0
        self.dropped_keys: set[str] = set()
        self.video = video
        self.fps = float(fps)
        self.plots = plots
        self._writer = None
        self._closed = False
        self.write_errors: list[str] = []  # "<file>: cannot write (<reason>)", in order
        self.plots_missing: list[str] = []  # plot files that could not be written
        self.alarms: list[dict[str, Any]] = []  # the first SUMMARY_LIMIT, for the summary
        self.alarm_count = 0
        self.facts: dict[str, Any] = {}  # measured during the run, into the summary
        self._alarm_file = None
        # unbuffered binary: each row is one os-level write (no text or buffer layer to
        # flush), so a row written is a row the operating system holds
        self._file = open(out / LOG_NAME, "wb", buffering=0)  # noqa: SIM115
        self._header: tuple[str, ...] = ()  # tuple(columns), for the same-keys check
        if config is not None:
            self.write_config(config)

    # ---- configuration ---------------------------------------------------------
    def write_config(self, config: dict[str, Any]) -> None:
        """Write the resolved configuration to ``config.toml`` (SI units)."""
        import tomli_w

        text = "# ballplate run configuration, resolved (SI units: m, rad, s, V).\n"
        text += tomli_w.dumps(_plain(config))
        try:
            (self.path / CONFIG_NAME).write_text(text)
        except OSError as exc:  # disk full, read-only: one line naming the file
            raise self._write_failed(CONFIG_NAME, exc) from None

    # ---- rows --------------------------------------------------------------------
    def write(self, row: dict[str, float]) -> None:
        """Append one frame's row and flush it to the operating system.

        The first row fixes the columns; a key a later row brings is dropped
        (and listed in the summary under ``dropped_columns``), a missing key is
        written empty.
        """
        if self._closed:
            raise RecordError(f"{self.path}: recorder already closed")
        if self.columns is None:
            self.columns = list(row)
            self._header = tuple(self.columns)
            self._column_set = frozenset(self.columns)
            self._put(",".join(self.columns) + "\n")
        if tuple(row) == self._header:  # the same keys in the same order (a loop's rows)
            values = row.values()
        else:
            extra = row.keys() - self._column_set
            if extra:
                self.dropped_keys |= extra
            values = list(map(row.get, self.columns))
        # Python floats and ints (a loop row): their repr is _fmt's text, in one pass
        self._put(",".join(map(repr if set(map(type, values)) <= _REPR_TYPES else _fmt,
                               values)) + "\n")
        self.rows += 1

    def _put(self, line: str) -> None:
        """Write ``line`` to ``log.csv`` in one call (looping on a short write)."""
        data = line.encode()
        try:
            n = self._file.write(data)
            while n is not None and n < len(data):  # a short write (rare): the rest
                data = data[n:]
                n = self._file.write(data)
        except OSError as exc:  # disk full, read-only, no permission: end the run, named
            raise self._write_failed(LOG_NAME, exc) from None

    def write_alarm(self, alarm: Any) -> None:
        """Append one alarm (``ballplate.alarms.Alarm``) to ``alarms.jsonl`` and flush it.

        The first ``ballplate.alarms.SUMMARY_LIMIT`` also go into ``summary.json``.
        """
        from ballplate.alarms import SUMMARY_LIMIT

        item = json_safe(alarm.to_json())
        self.alarm_count += 1
        if len(self.alarms) < SUMMARY_LIMIT:
            self.alarms.append(item)
        try:
            if self._alarm_file is None:
                self._alarm_file = open(self.path / ALARMS_NAME, "a")  # noqa: SIM115
            self._alarm_file.write(json.dumps(item, allow_nan=False) + "\n")
            self._alarm_file.flush()
        except OSError as exc:
            raise self._write_failed(ALARMS_NAME, exc) from None

    def _write_failed(self, name: str, exc: OSError) -> RecordWriteError:
        """Note that ``name`` could not be written and return the error to raise."""
        line = f"{self.path / name}: cannot write ({exc.strerror or exc})"
        if line not in self.write_errors:
            self.write_errors.append(line)
        return RecordWriteError(line)

    def write_frame(
        self,
        image: np.ndarray,
        origin: tuple[int, int] = (0, 0),
        detection_uv: tuple[float, float] | None = None,
        target_uv: tuple[float, float] | None = None,
        size: tuple[int, int] | None = None,
        text: str = "",
    ) -> None:
        """Add one annotated frame to ``video.avi`` (no-op unless ``video=True``).

        Parameters
        ----------
        image : numpy.ndarray
            uint8 grey or BGR image, the full sensor or a patch at ``origin``.
        origin : tuple of int
            Pixel offset (u0, v0) of a patch in the full sensor.
        detection_uv, target_uv : tuple of float, optional
            Detected ball centre and target, full-sensor px (green circle, red cross).
        size : tuple of int, optional
            Full sensor (width, height); a patch is pasted on a black frame of it.
        text : str
            Caption written in the top-left corner.
        """
        if not self.video:
            return
        import cv2

        h, w = image.shape[:2]
        W, H = size if size is not None else (w + origin[0], h + origin[1])
        canvas = np.zeros((H, W, *image.shape[2:]), np.uint8)
        u0, v0 = origin
        canvas[v0 : v0 + h, u0 : u0 + w] = image[: H - v0, : W - u0]
        bgr = canvas if canvas.ndim == 3 else cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
        if detection_uv is not None and all(math.isfinite(c) for c in detection_uv):
            c = (int(round(detection_uv[0])), int(round(detection_uv[1])))
            cv2.circle(bgr, c, 12, (0, 255, 0), 1, cv2.LINE_AA)
        if target_uv is not None and all(math.isfinite(c) for c in target_uv):
            c = (int(round(target_uv[0])), int(round(target_uv[1])))
            cv2.drawMarker(bgr, c, (0, 0, 255), cv2.MARKER_CROSS, 14, 1, cv2.LINE_AA)
        if text:
            cv2.putText(bgr, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
        if self._writer is None:
            fourcc = cv2.VideoWriter_fourcc(*"MJPG")
            self._writer = cv2.VideoWriter(str(self.path / VIDEO_NAME), fourcc, self.fps, (W, H))
        self._writer.write(bgr)

    # ---- the end -------------------------------------------------------------------
    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Flush and close the log; write ``summary.json`` and the plots.

        Safe to call twice (the second call does nothing).  A plot that
        fails is reported in ``summary.json`` under ``plot_error`` and
        ``plots_missing`` (also kept in ``self.plots_missing``); it never
        loses the log or the summary.  A file that cannot be written (disk
        full...) never raises here: it is listed in ``self.write_errors``
        and everything else is still written.
        """
        if self._closed:
            return
        self._closed = True
        for step in (self._file.flush, self._file.close):
            try:
                step()
            except OSError as exc:
                self._write_failed(LOG_NAME, exc)
                with contextlib.suppress(OSError):
                    self._file.close()
        if self._writer is not None:
            self._writer.release()
        if self._alarm_file is not None:
            with contextlib.suppress(OSError):
                self._alarm_file.close()
        out = dict(summary or {})
        out.setdefault("frames_logged", self.rows)
        out.setdefault("alarms", self.alarms)
        out.setdefault("alarm_count", self.alarm_count)
        for key, value in self.facts.items():
            out.setdefault(key, value)
        if self.dropped_keys:
            out["dropped_columns"] = sorted(self.dropped_keys)
        self._write_summary(out)
        if self.plots and self.rows:
            try:
                from ballplate.plots import plot_run

                plot_run(self.path)
            except Exception as exc:  # noqa: BLE001 - plots must never lose a run
                reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
                out["plot_error"] = f"{type(exc).__name__}: {reason}"
                self.plots_missing = [n for n in PLOT_NAMES if not (self.path / n).exists()]
                out["plots_missing"] = self.plots_missing
                self._write_summary(out)

    def _write_summary(self, summary: dict[str, Any]) -> None:
        text = json.dumps(json_safe(summary), indent=2, sort_keys=True) + "\n"
        try:
            (self.path / SUMMARY_NAME).write_text(text)
        except OSError as exc:
            self._write_failed(SUMMARY_NAME, exc)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON allows: NaN and infinities become null, numpy values plain.

    Keys whose value is None stay (as null), unlike the TOML form.

    Examples
    --------
    >>> import json, math
    >>> json.dumps(json_safe({"x_mm": [1.0, math.nan], "t": math.inf, "rms": None}),
    ...            allow_nan=False)
    '{"x_mm": [1.0, null], "t": null, "rms": null}'
    """
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def load_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a run's ``log.csv`` (a run folder or the file) into float columns, by header.

    Empty cells read as NaN; a truncated last line (a run killed while
    writing) is dropped; an empty file (no frame ever came) gives ``{}``.
    The file is streamed (``ballplate.results``), never read whole; the
    columns themselves take 8 bytes a value.  For a run's result with units,
    metadata and chunked reading use ``RunResult.from_run_dir``.

    Raises
    ------
    RecordError
        No such file.
    """
    p = Path(path)
    res = RunResult.from_run_dir(p / LOG_NAME if p.is_dir() else p, "loop", meta={})
    return res.signals


def load_summary(path: str | Path) -> dict[str, Any]:
    """Read a run folder's ``summary.json`` (empty dict if the run never closed)."""
    p = Path(path) / SUMMARY_NAME
    if not p.exists():
        return {}
    return json.loads(p.read_text())


__all__ = [
    "ALARMS_NAME",
    "CONFIG_NAME",
    "LOG_NAME",
    "SUMMARY_NAME",
    "VIDEO_NAME",
    "RecordError",
    "RunRecorder",
    "load_log",
    "load_summary",
    "run_dir_name",
]
