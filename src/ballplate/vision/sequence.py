"""The detector on a sequence of frames, as the loop runs it, with timing and error
statistics (``ballplate detect``).

:func:`detect_frames` finds the ball in the first frame (full-frame search) and
then in a window around the last detection, back to the full frame after a miss,
as :class:`ballplate.loop.VisionLocator` does while tracking; every call is timed.
:func:`load_truth` reads a ``index,u,v`` CSV of true centres and
:func:`error_stats` compares.

Coordinates are full-image OpenCV pixels: the centre of pixel row i, column j is
at u = j, v = i.

Examples
--------
>>> import numpy as np, cv2
>>> from ballplate.vision.detect import BallDetector
>>> frames = []
>>> for k in range(3):   # a dark ball moving right on a light plate
...     img = np.full((120, 160), 200, np.uint8)
...     _ = cv2.circle(img, (60 + 5 * k, 50), 12, 40, -1, cv2.LINE_AA)
...     frames.append(img)
>>> rep = detect_frames(enumerate(frames), BallDetector(radius_range_px=(6, 60)))
>>> rep.found_pct, [round(f["u"]) for f in rep.frames]
(100.0, [60, 65, 70])
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import UserError

__all__ = ["DetectReport", "detect_frames", "error_stats", "load_truth"]


@dataclass
class DetectReport:
    """What :func:`detect_frames` found.

    Attributes
    ----------
    frames : list of dict
        ``{"index", "found", "u", "v", "radius_px", "reason"}`` per frame (u, v,
        radius in px; NaN when not found).
    times_s : list of float
        Time of each detection call, s.
    """

    frames: list[dict[str, Any]] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)

    @property
    def found_pct(self) -> float:
        """Share of frames with the ball found, %."""
        n = len(self.frames)
        return 100.0 * sum(f["found"] for f in self.frames) / n if n else 0.0

    @property
    def median_ms(self) -> float:
        """Median detection time per frame, ms."""
        return float(np.median(self.times_s)) * 1e3 if self.times_s else math.nan

    def to_json(self) -> dict[str, Any]:
        """``{"frames": [...], "found_pct", "median_ms"}`` (NaN as None)."""
        def clean(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {"frames": [{k: clean(v) for k, v in f.items()} for f in self.frames],
                "found_pct": round(self.found_pct, 3), "median_ms": clean(
                    round(self.median_ms, 4) if math.isfinite(self.median_ms) else math.nan)}


def detect_frames(frames, detector, track: bool = True) -> DetectReport:
    """Run ``detector`` on ``frames`` (an iterable of ``(index, image)``).

    With ``track`` the search is a window around the last detection while the
    ball is found (a full-frame search after a miss), as in the loop.
    """
    rep = DetectReport()
    last = None
    for index, img in frames:
        t0 = time.perf_counter()
        det = detector.detect(img, predicted_uv=last) if last is not None else None
        if det is None or not det.found:
            det = detector.detect(img)
        rep.times_s.append(time.perf_counter() - t0)
        last = (det.u, det.v) if (det.found and track) else None
        rep.frames.append({"index": int(index), "found": bool(det.found), "u": float(det.u),
                           "v": float(det.v), "radius_px": float(det.radius_px),
                           "reason": det.reason})
    return rep


def load_truth(path: str | Path) -> dict[int, tuple[float, float]]:
    """True centres ``{index: (u, v)}``, px, from a CSV with columns ``index,u,v``.

    Raises
    ------
    UserError
        Missing file, missing columns, a row that is not numbers (file and row named).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise UserError(f"{p}: cannot read the truth file ({exc.strerror})") from None
    rows = csv.DictReader(text.splitlines())
    need = {"index", "u", "v"}
    if rows.fieldnames is None or not need <= {c.strip() for c in rows.fieldnames}:
        raise UserError(f"{p}: needs the columns index,u,v (got "
                        f"{','.join(rows.fieldnames or []) or 'nothing'})")
    out: dict[int, tuple[float, float]] = {}
    for line, row in enumerate(rows, start=2):
        row = {k.strip(): v for k, v in row.items() if k is not None}
        try:
            k, u, v = int(row["index"]), float(row["u"]), float(row["v"])
        except (TypeError, ValueError):
            raise UserError(f"{p}: row {line}: index,u,v must be numbers, got "
                            f"{row.get('index')},{row.get('u')},{row.get('v')}") from None
        if not (math.isfinite(u) and math.isfinite(v)):
            raise UserError(f"{p}: row {line}: u, v must be finite")
        out[k] = (u, v)
    return out


def error_stats(report: DetectReport, truth: dict[int, tuple[float, float]]) -> dict[str, Any]:
    """Centre error against ``truth`` over the frames found that have a true centre:
    ``{"n", "missed", "rms_px", "median_px", "max_px", "bias_px"}`` (px)."""
    err, missed = [], 0
    for f in report.frames:
        if f["index"] not in truth:
            continue
        if not f["found"]:
            missed += 1
            continue
        err.append((f["u"] - truth[f["index"]][0], f["v"] - truth[f["index"]][1]))
    if not err:
        return {"n": 0, "missed": missed, "rms_px": None, "median_px": None, "max_px": None,
                "bias_px": None}
    e = np.asarray(err)
    d = np.hypot(e[:, 0], e[:, 1])
    return {"n": len(e), "missed": missed, "rms_px": round(float(np.sqrt(np.mean(d**2))), 4),
            "median_px": round(float(np.median(d)), 4), "max_px": round(float(d.max()), 4),
            "bias_px": [round(float(b), 4) for b in e.mean(axis=0)]}
