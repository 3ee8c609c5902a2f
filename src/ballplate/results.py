"""One result type for every run: a plant rollout, a closed-loop run and a rig session.

A :class:`RunResult` knows its time, its named signals with their units (the
column registry below says, for every column, its unit, what it is and at which
instant its value holds), how the run ended (``status``, ``message``) and its
metadata (``meta``: parameters, seed, controller, lost-ball events, the
session's summary...).  It reads like python-control's ``TimeResponseData``:
``result.t``, ``result["x_m"]``, ``result.to_csv(path)``, ``result.plot(out)``
(drawn by :mod:`ballplate.plots`, which imports matplotlib when called).

Where the signals live (bounded memory for long runs):

* **In memory**, for runs without a run folder (plant rollouts, a loop run
  without a recorder): one contiguous float64 array per column; while a loop
  runs, its rows go into preallocated numpy column chunks
  (:class:`SignalBuffer`, 8 bytes a value, no Python object per row).
* **On disk**, for runs with a run folder: the loop keeps no rows at all (only
  the last one, for its status); the recorder has written and flushed every
  row to ``log.csv`` and the result reads it back when asked
  (:meth:`RunResult.from_run_dir`).  A column read loads that column
  (8 bytes a row); :meth:`RunResult.chunks` streams any columns in chunks of
  :data:`CHUNK_ROWS` rows, :meth:`RunResult.read` can take every k-th row
  (the plots of a long run) and :meth:`RunResult.tail` reads the last rows from
  the end of the file, so what the metrics and the plots hold stays bounded
  however long the run.  The result is a snapshot: it reads the rows that were
  complete when it was made, even if the file grows afterwards.

:class:`RunningStats` keeps count, spread and quantiles of a stream (the
pacer's latency and jitter figures) in bounded memory.

>>> import numpy as np
>>> r = RunResult("plant", {"t": np.array([0.0, 0.5]), "x": np.array([0.01, 0.02])})
>>> r.t.tolist(), r["x"].tolist(), r.unit("x"), r.columns["x"].header
([0.0, 0.5], [0.01, 0.02], 'm', 'x_m')

Only numpy is imported here: the model's rollouts build results without
loading OpenCV, matplotlib or the rig.
"""

from __future__ import annotations

import json
import math
import operator
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import RecordError

LOG_NAME = "log.csv"
"""Per-frame log of a run folder."""
CONFIG_NAME = "config.toml"
"""Resolved configuration of a run folder."""
SUMMARY_NAME = "summary.json"
"""Summary of a run folder, written when the run closes."""

CHUNK_ROWS = 65536
"""Rows per chunk when a result is streamed from disk (about 22 min at 50 frames/s)."""

INSTANTS: dict[str, str] = {
    "sample": "the plant state at the sample time t (plant rollouts: every physics step)",
    "capture": "when the camera exposed the frame: what the frame shows.  The true instant "
               "is t_capture_true_s (simulation); t_capture_s is the camera's timestamp of it "
               "(delivery - the believed latency on a real camera, and on a simulated one "
               "whose truth differs from the belief), which the estimator uses",
    "delivery": "when the frame reached the loop (t_s): the estimate is predicted to it, "
                "the reference and the encoders are read at it",
    "command": "when the command left for the actuator: t_s in the simulator (no processing "
               "time is modelled), t_s + proc_s on a rig",
}
"""The instants a column's value can hold at; each column names one."""


@dataclass(frozen=True)
class Column:
    """One named signal: its unit, the instant its value holds at, and what it is.

    Attributes
    ----------
    name : str
        Signal name (``result[name]``).
    unit : str
        SI unit (``"m"``, ``"rad/s"``; ``"1"`` dimensionless; ``"code"`` an integer code).
    instant : str
        A key of :data:`INSTANTS`.
    description : str
        One line.
    header : str
        Column header in a CSV file; default ``name`` (names that carry their unit).
    """

    name: str
    unit: str
    instant: str
    description: str
    header: str = ""

    def __post_init__(self) -> None:
        if not self.header:
            object.__setattr__(self, "header", self.name)


def _table(*cols: Column) -> dict[str, Column]:
    return {c.name: c for c in cols}


PLANT_COLUMNS: dict[str, Column] = _table(
    Column("t", "s", "sample", "time from the start of the rollout", "t_s"),
    Column("x", "m", "sample", "ball position, plate x", "x_m"),
    Column("y", "m", "sample", "ball position, plate y", "y_m"),
    Column("vx", "m/s", "sample", "ball velocity relative to the plate, x", "vx_m_s"),
    Column("vy", "m/s", "sample", "ball velocity relative to the plate, y", "vy_m_s"),
    Column("spin", "rad/s", "sample", "ball spin about the plate normal, relative to the plate",
           "spin_rad_s"),
    Column("alpha", "rad", "sample", "true plate tilt about world X (paper eq. 1)", "alpha_rad"),
    Column("beta", "rad", "sample", "true plate tilt about world Y (paper eq. 1)", "beta_rad"),
    Column("alpha_rate", "rad/s", "sample", "rate of alpha", "alpha_rate_rad_s"),
    Column("beta_rate", "rad/s", "sample", "rate of beta", "beta_rate_rad_s"),
    Column("alpha_accel", "rad/s^2", "sample", "angular acceleration of alpha (prescribed tilt)",
           "alpha_accel_rad_s2"),
    Column("beta_accel", "rad/s^2", "sample", "angular acceleration of beta (prescribed tilt)",
           "beta_accel_rad_s2"),
    Column("crank0", "rad", "sample", "crank angle (encoder shaft), axis 0 (alpha)", "crank0_rad"),
    Column("crank1", "rad", "sample", "crank angle (encoder shaft), axis 1 (beta)", "crank1_rad"),
    Column("motor0", "rad", "sample", "motor-side gearbox output angle, axis 0", "motor0_rad"),
    Column("motor1", "rad", "sample", "motor-side gearbox output angle, axis 1", "motor1_rad"),
    Column("measured_alpha", "rad", "sample", "alpha as the encoders read it (quantised)",
           "measured_alpha_rad"),
    Column("measured_beta", "rad", "sample", "beta as the encoders read it (quantised)",
           "measured_beta_rad"),
    Column("voltage0", "V", "sample", "commanded motor voltage, axis 0, held from t (ZOH)",
           "voltage0_V"),
    Column("voltage1", "V", "sample", "commanded motor voltage, axis 1, held from t (ZOH)",
           "voltage1_V"),
)
"""Signals of a plant rollout (``ballplate.model.sim``); CSV headers carry the unit."""

LOOP_COLUMNS: dict[str, Column] = _table(
    Column("t_s", "s", "delivery", "run time when the frame reached the loop"),
    Column("t_capture_s", "s", "capture",
           "run time when the frame was captured, as the camera stamps it (the loop's belief)"),
    Column("latency_s", "s", "delivery",
           "t_s - t_capture_s: camera latency of the frame, as the loop sees it (the true one: "
           "t_s - t_capture_true_s)"),
    Column("found", "1", "capture", "1 if the ball was located in the frame, else 0"),
    Column("status", "code", "delivery",
           "estimator status after the frame: 0 init, 1 tracking, 2 coasting, 3 lost"),
    Column("x_m", "m", "capture", "true ball position, plate x (simulation; NaN on a rig)"),
    Column("y_m", "m", "capture", "true ball position, plate y (simulation; NaN on a rig)"),
    Column("x_meas_m", "m", "capture", "located ball position, plate x (NaN if not found)"),
    Column("y_meas_m", "m", "capture", "located ball position, plate y (NaN if not found)"),
    Column("x_est_m", "m", "delivery", "estimated ball position x, predicted to delivery"),
    Column("y_est_m", "m", "delivery", "estimated ball position y, predicted to delivery"),
    Column("x_ref_m", "m", "delivery", "reference position x"),
    Column("y_ref_m", "m", "delivery", "reference position y"),
    Column("alpha_rad", "rad", "delivery", "encoder tilt alpha (estimator's record)"),
    Column("beta_rad", "rad", "delivery", "encoder tilt beta (estimator's record)"),
    Column("alpha_true_rad", "rad", "capture", "true tilt alpha (simulation; NaN on a rig)"),
    Column("beta_true_rad", "rad", "capture", "true tilt beta (simulation; NaN on a rig)"),
    Column("alpha_cmd_rad", "rad", "command", "commanded tilt alpha sent to the actuator"),
    Column("beta_cmd_rad", "rad", "command", "commanded tilt beta sent to the actuator"),
    Column("u_px", "px", "capture", "detected ball centre, full-sensor column (NaN if none)"),
    Column("v_px", "px", "capture", "detected ball centre, full-sensor row (NaN if none)"),
    Column("t_capture_true_s", "s", "capture",
           "true run time of the capture, the instant the truth columns and the image hold at "
           "(simulation; NaN on a rig)"),
)
"""Per-frame columns of the closed loop (``ballplate.loop``), in the log's order.

The truth columns and the detection hold at the frame's capture (its true instant
``t_capture_true_s``; the loop knows it as ``t_capture_s``, equal unless a simulated
rig's truth differs from the belief, docs/develop.md); the estimate,
the reference and the encoder tilt at its delivery (when the command computed
from the frame acts); the command at the command time.  The values are as the
loop computes them: the registry only says which instant each one holds at.
"""

TIMING_COLUMNS: dict[str, Column] = _table(
    Column("frame", "1", "capture", "frame index from the source (gaps: dropped frames)"),
    Column("proc_s", "s", "command", "processing time, frame in to command out (wall clock)"),
    Column("cmd_s", "s", "command", "time of the command round trip to the board (wall clock)"),
    Column("latency_total_s", "s", "command",
           "capture to command acting: camera latency + proc_s + cmd_s"),
    Column("dropped", "1", "delivery", "frames lost between the previous frame and this one"),
    Column("over_budget", "1", "command", "1 if proc_s exceeded the processing budget"),
)
"""Columns a rig session (``ballplate.rig.pacing.Pacer``) adds to each loop row."""

SCHEMAS: dict[str, dict[str, Column]] = {
    "plant": PLANT_COLUMNS,
    "loop": LOOP_COLUMNS,
    "session": {**LOOP_COLUMNS, **TIMING_COLUMNS},
}
"""The column registry: result kind -> column name -> :class:`Column`."""

TIME_COLUMN = {"plant": "t", "loop": "t_s", "session": "t_s"}
"""Name of the time column of each kind."""


def _unknown(name: str) -> Column:
    return Column(name, "", "", "not in the column registry")


# ---- rows into numpy chunks ---------------------------------------------------------------
class SignalBuffer:
    """Rows of a run appended into preallocated numpy column chunks.

    Each chunk is a float64 array ``(chunk_rows, len(names))`` (a row is written in
    one contiguous store); a full chunk is kept and a new one started, so
    appending costs no Python object per row and the memory is 8 bytes per value
    (plus at most one partly filled chunk).

    Parameters
    ----------
    names : sequence of str
        Column names; a row's missing key is stored as NaN, an extra key is ignored.
    chunk_rows : int
        Rows per chunk.

    >>> b = SignalBuffer(("t_s", "x_m"), chunk_rows=2)
    >>> for k in range(3):
    ...     b.append({"t_s": 0.02 * k, "x_m": 0.001 * k})
    >>> len(b), b.arrays()["x_m"].tolist()
    (3, [0.0, 0.001, 0.002])
    """

    def __init__(self, names: Sequence[str], chunk_rows: int = 4096) -> None:
        self.names = tuple(names)
        self.chunk_rows = int(chunk_rows)
        self._full: list[np.ndarray] = []
        self._cur = np.empty((self.chunk_rows, len(self.names)))
        self._i = 0
        self._get = operator.itemgetter(*self.names) if len(self.names) > 1 else (
            lambda row: [row[self.names[0]]])

    def append(self, row: Mapping[str, float]) -> None:
        """Store one row (values converted to float)."""
        if self._i == self.chunk_rows:
            self._full.append(self._cur)
            self._cur = np.empty((self.chunk_rows, len(self.names)))
            self._i = 0
        try:
            values = self._get(row)  # every column there: one C call
        except KeyError:
            values = [row.get(n, math.nan) for n in self.names]
        self._cur[self._i] = values
        self._i += 1

    def extend(self, block: np.ndarray) -> None:
        """Store rows given as one array ``(n, len(names))``, its columns in :attr:`names`'
        order (the same values as :meth:`append` of each row).

        >>> b = SignalBuffer(("t_s", "x_m"), chunk_rows=2)
        >>> b.extend(np.array([[0.0, 1e-3], [0.02, 2e-3], [0.04, 3e-3]]))
        >>> len(b), b.arrays()["t_s"].tolist()
        (3, [0.0, 0.02, 0.04])
        """
        block = np.asarray(block, float)
        k = 0
        while k < len(block):
            if self._i == self.chunk_rows:
                self._full.append(self._cur)
                self._cur = np.empty((self.chunk_rows, len(self.names)))
                self._i = 0
            m = min(len(block) - k, self.chunk_rows - self._i)
            self._cur[self._i:self._i + m] = block[k:k + m]
            self._i += m
            k += m

    def __len__(self) -> int:
        return len(self._full) * self.chunk_rows + self._i

    def arrays(self) -> dict[str, np.ndarray]:
        """One contiguous array per column, the rows in order."""
        rows = np.concatenate([*self._full, self._cur[: self._i]])
        return {n: np.ascontiguousarray(rows[:, j]) for j, n in enumerate(self.names)}


# ---- stores: where a result's signals live ------------------------------------------------
class _MemoryStore:
    """Signals held as arrays."""

    def __init__(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.arrays = {n: np.asarray(a, float) for n, a in arrays.items()}
        sizes = {a.shape for a in self.arrays.values()}
        if len(sizes) > 1 or any(len(s) != 1 for s in sizes):
            raise ValueError(f"signals must be 1-D arrays of one length, got shapes {sizes}")
        self.names = tuple(self.arrays)
        self.rows = next(iter(sizes))[0] if sizes else 0

    def chunks(self, names: Sequence[str], rows: int, every: int) -> Iterator[dict]:
        n = self.rows
        step = rows * every
        for a in range(0, n, step):
            yield {k: self.arrays[k][a : a + step : every] for k in names}

    def tail(self, names: Sequence[str], rows: int) -> dict[str, np.ndarray]:
        return {k: self.arrays[k][max(0, self.rows - rows):] for k in names}


def _floats(cells: list[bytes]) -> np.ndarray:
    """CSV cells to floats; an empty or unreadable cell is NaN."""
    try:
        return np.array(cells, dtype=float)
    except ValueError:
        out = np.empty(len(cells))
        for i, c in enumerate(cells):
            try:
                out[i] = float(c) if c.strip() else math.nan
            except ValueError:
                out[i] = math.nan
        return out


class _LogStore:
    """Signals read from a run log (CSV), streamed, never held whole.

    The rows are those complete when the store was opened: a line still being
    written (no newline yet) is left out, as is a row with the wrong number of
    fields.  ``rename`` maps CSV headers to signal names.
    """

    _BLOCK = 1 << 16  # bytes read at a time from the end of the file

    def __init__(self, path: Path, rename: Mapping[str, str] | None = None) -> None:
        self.path = path
        try:
            with path.open("rb") as fh:
                first = fh.readline()
                size = fh.seek(0, 2)
                self._end = self._last_newline(fh, size) + 1
        except OSError as exc:
            raise RecordError(f"{path}: cannot read the run log ({exc.strerror})") from None
        if not first.endswith(b"\n"):  # empty, or the header itself still being written
            self.header: list[str] = []
            self._start = self._end = 0
        else:
            try:  # a byte-order mark (a log saved by a spreadsheet) is not part of the header
                text = first.decode("utf-8-sig")
            except UnicodeDecodeError:
                raise RecordError(f"{path}: not a text (UTF-8) CSV log") from None
            self.header = text.rstrip("\r\n").split(",")
            self._start = len(first)
        rename = rename or {}
        self.names = tuple(rename.get(h, h) for h in self.header)
        self._col = {n: j for j, n in enumerate(self.names)}
        self._rows: int | None = None

    def _last_newline(self, fh, size: int) -> int:
        pos = size
        while pos > 0:
            start = max(0, pos - self._BLOCK)
            fh.seek(start)
            k = fh.read(pos - start).rfind(b"\n")
            if k >= 0:
                return start + k
            pos = start
        return -1

    def _lines(self) -> Iterator[bytes]:
        """The complete data lines with the right number of fields."""
        if not self.header:
            return
        n_sep = len(self.header) - 1
        with self.path.open("rb") as fh:
            fh.seek(self._start)
            left = self._end - self._start
            for line in fh:
                if left <= 0:
                    break
                left -= len(line)
                if line.count(b",") == n_sep:
                    yield line.rstrip(b"\r\n")

    @property
    def rows(self) -> int:
        if self._rows is None:
            self._rows = sum(1 for _ in self._lines())
        return self._rows

    def chunks(self, names: Sequence[str], rows: int, every: int) -> Iterator[dict]:
        idx = [self._col[k] for k in names]
        if not idx:
            return
        out = {k: np.empty(rows) for k in names}
        cells: list[list[bytes]] = [[] for _ in idx]
        filled = 0
        for i, line in enumerate(self._lines()):
            if i % every:
                continue
            fields = line.split(b",")
            for c, j in zip(cells, idx, strict=True):
                c.append(fields[j])
            # cells become floats 4096 lines at a time: the split lines never pile up
            if len(cells[0]) == min(4096, rows - filled):
                filled = self._flush(cells, names, out, filled)
                if filled == rows:
                    yield out
                    out = {k: np.empty(rows) for k in names}
                    filled = 0
        filled = self._flush(cells, names, out, filled)
        if filled:
            yield {k: v[:filled] for k, v in out.items()}

    @staticmethod
    def _flush(cells, names, out, filled: int) -> int:
        if not cells or not cells[0]:
            return filled
        m = len(cells[0])
        for c, k in zip(cells, names, strict=True):
            out[k][filled : filled + m] = _floats(c)
            c.clear()
        return filled + m

    def tail(self, names: Sequence[str], rows: int) -> dict[str, np.ndarray]:
        idx = [self._col[k] for k in names]
        if not self.header or rows <= 0:
            return {k: np.empty(0) for k in names}
        n_sep = len(self.header) - 1
        with self.path.open("rb") as fh:
            pos, data = self._end, b""
            while pos > self._start and data.count(b"\n") <= rows:
                start = max(self._start, pos - self._BLOCK)
                fh.seek(start)
                data = fh.read(pos - start) + data
                pos = start
        lines = data.split(b"\n")
        if pos > self._start:
            lines = lines[1:]  # a line cut by the block boundary
        good = [ln.rstrip(b"\r") for ln in lines if ln and ln.count(b",") == n_sep][-rows:]
        fields = [ln.split(b",") for ln in good]
        return {k: _floats([f[j] for f in fields]) for k, j in zip(names, idx, strict=True)}


# ---- the result ---------------------------------------------------------------------------
class RunResult:
    """A run's time, named signals (with units), how it ended and its metadata.

    Parameters
    ----------
    kind : str
        ``"plant"`` (a rollout of ``ballplate.model.sim``), ``"loop"`` (a
        closed-loop run) or ``"session"`` (a run on a rig through
        ``ballplate.rig.session.run_session``: the loop's columns plus timing).
        It selects the column table of :data:`SCHEMAS`.
    signals : mapping of str to array_like, optional
        1-D arrays of one length, SI units, normally with the time column of
        the kind (:data:`TIME_COLUMN`; :attr:`t` needs it).
    status : str
        How the run ended: ``"ok"``; a plant: ``"ball_left_plate"``; a loop:
        ``"source_ended"``, ``"lost"``; a session also ``"stopped"``, ``"error"``.
    message : str
        Why it ended, one line.
    meta : dict, optional
        Anything else about the run: ``params``, ``seed``, ``controller``,
        ``lost_events``; for a session the whole ``summary.json`` (``exit_code``,
        ``level_at_end``, ``timing``, ...).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(3) * 0.02
    >>> r = RunResult("loop", {"t_s": t, "x_m": 0.01 * t, "y_m": -0.01 * t}, status="ok")
    >>> r.xy().shape, r.columns["x_m"].instant, len(r)
    ((3, 2), 'capture', 3)
    """

    def __init__(
        self,
        kind: str,
        signals: Mapping[str, Any] | None = None,
        *,
        status: str = "ok",
        message: str = "",
        meta: dict[str, Any] | None = None,
        _store: Any = None,
    ) -> None:
        if kind not in SCHEMAS:
            raise ValueError(f"result kind {kind!r}: expected one of {', '.join(SCHEMAS)}")
        self.kind = kind
        self._store = _store if _store is not None else _MemoryStore(signals or {})
        self.status = status
        self.message = message
        self.meta: dict[str, Any] = dict(meta or {})

    # ---- reading a run folder -------------------------------------------------------------
    @classmethod
    def from_run_dir(
        cls,
        path: str | Path,
        kind: str | None = None,
        *,
        status: str | None = None,
        message: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> RunResult:
        """The result of a run folder (or of a CSV file), read from disk as needed.

        Parameters
        ----------
        path : str or Path
            A run folder (its ``log.csv``, ``summary.json`` and ``config.toml``)
            or a CSV file written by :meth:`to_csv` or a recorder.
        kind : str, optional
            Default from the header: ``"session"`` with the timing columns,
            ``"plant"`` when every header is a plant header and one is not a loop
            column, else ``"loop"``.
        status, message : str, optional
            Default from ``summary.json`` (``"incomplete"`` when the run never
            closed, so has none).
        meta : dict, optional
            Default ``summary.json``, plus ``config`` (``config.toml``) when present.

        Raises
        ------
        RecordError
            No log to read.
        """
        p = Path(path)
        folder = p if p.is_dir() else p.parent if p.name == LOG_NAME else None
        log = p / LOG_NAME if p.is_dir() else p
        head = _LogStore(log)
        if kind is None:
            kind = _infer_kind(head.header)
        elif kind not in SCHEMAS:
            raise ValueError(f"result kind {kind!r}: expected one of {', '.join(SCHEMAS)}")
        rename = {c.header: c.name for c in SCHEMAS[kind].values()}
        store = _LogStore(log, rename) if any(h in rename for h in head.header) else head
        summary: dict[str, Any] = {}
        if meta is None and folder is not None:
            f = folder / SUMMARY_NAME
            if f.exists():  # a byte-order mark (an edited file) is accepted, as in the log
                try:
                    summary = json.loads(f.read_text(encoding="utf-8-sig"))
                except (UnicodeDecodeError, json.JSONDecodeError):
                    raise RecordError(f"{f}: not valid JSON") from None
            c = folder / CONFIG_NAME
            if c.exists():
                import tomllib

                try:
                    cfg = tomllib.loads(c.read_text(encoding="utf-8-sig"))
                except (UnicodeDecodeError, tomllib.TOMLDecodeError):
                    raise RecordError(f"{c}: not valid TOML") from None
                summary = {**summary, "config": cfg}
        closed = meta is not None or folder is None or (folder / SUMMARY_NAME).exists()
        if status is None:
            status = str(summary.get("status", "ok" if closed else "incomplete"))
        if message is None:
            message = str(summary.get("message", ""))
        return cls(kind, status=status, message=message,
                   meta=summary if meta is None else meta, _store=store)

    # ---- signals --------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Signal names, in column order (the time column included)."""
        return self._store.names

    @property
    def columns(self) -> dict[str, Column]:
        """The registry entry of each signal (unit, instant, description, CSV header)."""
        table = SCHEMAS[self.kind]
        return {n: table.get(n) or _unknown(n) for n in self.names}

    def unit(self, name: str) -> str:
        """SI unit of signal ``name``."""
        return self.columns[name].unit

    @property
    def log_path(self) -> Path | None:
        """The log file the signals are read from, or None (held in memory)."""
        return getattr(self._store, "path", None)

    def __len__(self) -> int:
        return self._store.rows

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __getitem__(self, name: str) -> np.ndarray:
        if isinstance(self._store, _MemoryStore):
            try:
                return self._store.arrays[name]
            except KeyError:
                raise KeyError(f"no signal {name!r} (signals: {', '.join(self.names)})") from None
        return self.read([name])[name]

    @property
    def t(self) -> np.ndarray:
        """Sample times, s."""
        return self[TIME_COLUMN[self.kind]]

    @property
    def signals(self) -> dict[str, np.ndarray]:
        """Every signal as an array (a result on disk reads them all: 8 bytes a value)."""
        if isinstance(self._store, _MemoryStore):
            return dict(self._store.arrays)
        return self.read(self.names)

    def _check(self, names: Sequence[str]) -> list[str]:
        names = list(names)
        missing = [n for n in names if n not in self.names]
        if missing:
            raise KeyError(f"no signal {missing[0]!r} (signals: {', '.join(self.names)})")
        return names

    def read(self, names: Sequence[str], every: int = 1) -> dict[str, np.ndarray]:
        """Several signals in one pass, optionally every ``every``-th row only."""
        names = self._check(names)
        every = max(1, int(every))
        if isinstance(self._store, _MemoryStore):
            return {n: self._store.arrays[n][::every] for n in names}
        parts = list(self._store.chunks(names, CHUNK_ROWS, every))  # one pass over the log
        return {n: np.concatenate([p[n] for p in parts]) if parts else np.empty(0)
                for n in names}

    def chunks(self, names: Sequence[str], rows: int | None = None) -> Iterator[dict]:
        """The signals ``names`` in consecutive chunks of at most ``rows`` rows (bounded memory).

        ``rows`` defaults to :data:`CHUNK_ROWS`.  A result in memory with at most
        ``rows`` rows gives one chunk of views.
        """
        rows = CHUNK_ROWS if rows is None else rows
        return self._store.chunks(self._check(names), max(1, int(rows)), 1)

    def tail(self, rows: int, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The last ``rows`` rows of ``names`` (default all), read from the end of a log."""
        return self._store.tail(self._check(self.names if names is None else names), int(rows))

    def xy(self, kind: str = "") -> np.ndarray:
        """(n, 2) ball positions, m: kind ``""`` (true), ``"meas"``, ``"est"`` or ``"ref"``.

        A plant rollout has only the true one (its ``x`` and ``y``).
        """
        if self.kind == "plant":
            if kind:
                raise KeyError(f"a plant rollout has no {kind!r} position")
            names = ["x", "y"]
        else:
            sfx = f"_{kind}" if kind else ""
            names = [f"x{sfx}_m", f"y{sfx}_m"]
        d = self.read(names)
        return np.stack([d[names[0]], d[names[1]]], axis=1)

    # ---- writing and drawing --------------------------------------------------------------
    def to_csv(self, path: str | Path) -> Path:
        """Write every signal as a CSV column (header with the unit, e.g. ``x_m``); SI values.

        Values are written exactly (``repr`` of the float), so :meth:`from_run_dir`
        reads back the same numbers.  Returns the file written.
        """
        p = Path(path)
        cols = self.columns
        names = list(self.names)
        with p.open("w", newline="") as fh:
            fh.write(",".join(cols[n].header for n in names) + "\n")
            for chunk in self.chunks(names):
                arrays = [chunk[n].tolist() for n in names]
                fh.writelines(",".join(map(repr, row)) + "\n"
                              for row in zip(*arrays, strict=True))
        return p

    def plot(self, out: str | Path, max_points: int | None = None) -> list[Path]:
        """Draw the run with :mod:`ballplate.plots` (matplotlib, imported there, when called).

        Parameters
        ----------
        out : str or Path
            A plant rollout: the image file to write.  A loop run or a session:
            the folder for ``path.png``, ``xy_t.png`` and ``tilt_t.png``.
        max_points : int, optional
            At most this many samples per line (every k-th row of a longer run);
            default that of :func:`ballplate.plots.plot_loop_result` (5000) or
            :func:`ballplate.plots.plot_sim_result` (20000).

        Returns
        -------
        list of Path
            The files written.
        """
        from ballplate import plots

        opts = {} if max_points is None else {"max_points": max_points}
        if self.kind == "plant":
            return [plots.plot_sim_result(self, out, **opts)]
        return plots.plot_loop_result(self, out, **opts)

    def __repr__(self) -> str:
        where = f", log {self.log_path}" if self.log_path is not None else ""
        return (f"RunResult({self.kind!r}, {len(self)} rows, {len(self.names)} signals, "
                f"status={self.status!r}{where})")


def _infer_kind(header: Sequence[str]) -> str:
    hs = set(header)
    if "t_capture_s" in hs and hs & set(TIMING_COLUMNS):
        return "session"
    plant = {c.header for c in PLANT_COLUMNS.values()}
    if hs and hs <= plant and not hs <= set(LOOP_COLUMNS):
        return "plant"
    return "loop"


# ---- bounded statistics of a stream ------------------------------------------------------
class RunningStats:
    """Count, spread and quantiles of a stream of values, in bounded memory.

    The first ``exact`` values are kept (a float64 array allocated once), and
    the figures are numpy's (``numpy.percentile``, ``numpy.std``).  Past that they move into a
    histogram of logarithmic bins (bin edges ``gamma**k``, ``gamma = (1 + rel) /
    (1 - rel)``, negative values mirrored, zeros counted apart): every value is
    then known to within ``rel`` of itself, quantiles too, and the memory is
    that of the bins in use (at most ``ln(max/min) / ln(gamma)``, a few
    thousand for times from 1 us to 10 s).  The standard deviation uses
    Welford's running update throughout.  Non-finite values count in ``len``
    and make ``std`` NaN, as ``numpy.std`` would, but are left out of the quantiles.

    Parameters
    ----------
    exact : int
        How many values are kept exactly.
    rel : float
        Relative accuracy of the histogram.

    >>> s = RunningStats(exact=4)
    >>> for v in (0.020, 0.020, 0.060):
    ...     s.add(v)
    >>> round(s.quantile(50), 12), round(s.std(), 12)
    (0.02, 0.018856180832)
    """

    def __init__(self, exact: int = 65536, rel: float = 1e-3) -> None:
        self.exact = int(exact)
        self.rel = float(rel)
        self._log_gamma = math.log((1 + self.rel) / (1 - self.rel))
        self._buf: np.ndarray | None = np.empty(self.exact)  # pages used as they fill
        self._nbuf = 0
        self._pos: dict[int, int] = {}
        self._neg: dict[int, int] = {}
        self._zero = 0
        self.n = 0  # every value
        self.n_finite = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, value: float) -> None:
        """Take one value."""
        v = float(value)
        self.n += 1
        if not math.isfinite(v):
            return
        self.n_finite += 1
        d = v - self._mean
        self._mean += d / self.n_finite
        self._m2 += d * (v - self._mean)
        self.min, self.max = min(self.min, v), max(self.max, v)
        if self._buf is not None and self._nbuf < self.exact:
            self._buf[self._nbuf] = v
            self._nbuf += 1
            return
        if self._buf is not None:
            self._to_bins()
        self._bin(v)

    def __len__(self) -> int:
        return self.n

    def _to_bins(self) -> None:
        buf, self._buf = self._buf, None
        for v in buf[: self._nbuf].tolist():
            self._bin(v)

    def _bin(self, v: float) -> None:
        if v == 0.0:
            self._zero += 1
            return
        d = self._pos if v > 0 else self._neg
        k = math.ceil(math.log(abs(v)) / self._log_gamma)
        d[k] = d.get(k, 0) + 1

    def _value(self, k: int, sign: float) -> float:
        g = math.exp(self._log_gamma)
        return sign * 2.0 * math.exp(k * self._log_gamma) / (g + 1.0)

    def _order_stats(self) -> list[tuple[float, int]]:
        """(representative value, count) of every bin, in increasing order."""
        out = [(self._value(k, -1.0), c) for k, c in sorted(self._neg.items(), reverse=True)]
        if self._zero:
            out.append((0.0, self._zero))
        out += [(self._value(k, 1.0), c) for k, c in sorted(self._pos.items())]
        return out

    def quantile(self, p: float) -> float | None:
        """The ``p``-th percentile of the finite values (None if there are none)."""
        if self.n_finite == 0:
            return None
        if self._buf is not None:
            return float(np.percentile(self._buf[: self._nbuf], p))
        r = p / 100.0 * (self.n_finite - 1)
        lo, hi = math.floor(r), math.ceil(r)
        vals: dict[int, float] = {}
        seen = 0
        for v, c in self._order_stats():
            for i in (lo, hi):
                if i not in vals and i < seen + c:
                    vals[i] = v
            seen += c
            if hi in vals:
                break
        q = vals[lo] + (r - lo) * (vals[hi] - vals[lo])
        return float(min(max(q, self.min), self.max))

    def std(self) -> float | None:
        """Population standard deviation (None with fewer than two values)."""
        if self.n < 2:
            return None
        if self.n_finite < self.n:
            return math.nan
        if self._buf is not None:
            return float(np.std(self._buf[: self._nbuf]))
        return math.sqrt(self._m2 / self.n_finite)


__all__ = [
    "CHUNK_ROWS",
    "CONFIG_NAME",
    "INSTANTS",
    "LOG_NAME",
    "LOOP_COLUMNS",
    "PLANT_COLUMNS",
    "SCHEMAS",
    "SUMMARY_NAME",
    "TIME_COLUMN",
    "TIMING_COLUMNS",
    "Column",
    "RunResult",
    "RunningStats",
    "SignalBuffer",
]
