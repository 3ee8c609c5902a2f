"""Replay: an actuator that plays back a recorded tilt log, for detection and
localisation on a recorded video.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ballplate.errors import RecordError
from ballplate.interfaces import CAP_SETTLE_LEVEL

TILT_LOG_COLUMNS = ("t_s", "t_capture_s", "alpha_rad", "beta_rad")
"""Columns a tilt log needs: delivery time, capture time and the encoder tilt."""


@dataclass(frozen=True)
class TiltLog:
    """The recorded run's tilt history, one entry per log row (= per video frame).

    Attributes
    ----------
    t_capture : numpy.ndarray
        Capture time of each row's frame, s (``t_capture_s``).
    t_delivery : numpy.ndarray
        Delivery time of each row, s (``t_s``): when the encoder tilt was read.
    tilt : numpy.ndarray
        Encoder tilt (alpha, beta) read at delivery, rad, shape (n, 2).
    """

    t_capture: np.ndarray
    t_delivery: np.ndarray
    tilt: np.ndarray

    def __len__(self) -> int:
        return len(self.t_capture)

    @classmethod
    def from_log(cls, log: Any, name: str = "tilt log") -> TiltLog:
        """Read a loop log (:class:`ballplate.results.RunResult`); ``name`` for errors.

        Raises RecordError (exit 2, one line naming the missing columns) if
        the log lacks any of :data:`TILT_LOG_COLUMNS`.
        """
        missing = [c for c in TILT_LOG_COLUMNS if c not in log]
        if missing:
            raise RecordError(f"{name}: a tilt log needs columns {', '.join(TILT_LOG_COLUMNS)}"
                              f" (missing: {', '.join(missing)}); give the log.csv of the "
                              "recorded run")
        c = log.read(list(TILT_LOG_COLUMNS))
        return cls(np.asarray(c["t_capture_s"], float), np.asarray(c["t_s"], float),
                   np.column_stack([np.asarray(c["alpha_rad"], float),
                                    np.asarray(c["beta_rad"], float)]))

    def encoder_at(self, t: float) -> np.ndarray:
        """Encoder tilt at log time ``t``, s: linear in the delivery times, held beyond.

        NaN readings are skipped; level (0) if an axis has none.
        """
        out = np.zeros(2)
        for i in range(2):
            ok = np.isfinite(self.t_delivery) & np.isfinite(self.tilt[:, i])
            if ok.any():
                order = np.argsort(self.t_delivery[ok], kind="stable")
                out[i] = np.interp(t, self.t_delivery[ok][order], self.tilt[ok, i][order])
        return out


class ReplayActuator:
    """The actuator of a replay: logs nothing, moves nothing; tilts from a recorded log.

    Parameters
    ----------
    camera : OpenCVCamera
        The video being replayed (its frame counter picks the tilt row).
    tilts : TiltLog, optional
        The recorded run's tilt history (row k = video frame k); level if None.

    The loop reads :meth:`measured_tilt` when a frame is delivered and
    interpolates those readings at the frame's capture time, as on the rig.  So
    for video frame k, delivered one camera latency L after its capture, the
    reading is the recorded encoder tilt at log time ``t_capture_s[k] + L``
    (interpolated in ``t_s``, the time the log's encoder tilt was read): the
    loop's interpolation at capture then yields the tilt at the log's
    ``t_capture_s[k]``, whatever the rig file's latency and with dropped frames.

    Capabilities: ``settle_level`` (there is no plate to level: it returns True).
    """

    capabilities = frozenset({CAP_SETTLE_LEVEL})

    def __init__(self, camera: Any, tilts: TiltLog | None = None) -> None:
        self.camera = camera
        self.tilts = tilts
        self.last_command = np.zeros(2)

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Keep the command (it is logged by the loop, not sent)."""
        self.last_command = np.asarray(tilt_ref, float)

    def measured_tilt(self) -> np.ndarray:
        """Encoder tilt at the current frame's delivery (level without a log), rad."""
        if self.tilts is None or not len(self.tilts):
            return np.zeros(2)
        k = min(max(self.camera.index - 1, 0), len(self.tilts) - 1)
        t_cap = self.tilts.t_capture[k]
        if not math.isfinite(t_cap):
            return np.zeros(2)
        return self.tilts.encoder_at(t_cap + float(getattr(self.camera, "latency", 0.0)))

    def level(self) -> None:
        """Nothing to level."""
        self.last_command = np.zeros(2)

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3, wait: Any = None) -> bool:
        """Nothing to level (the recorded plate is not ours to move): True."""
        self.level()
        return True

    def close(self) -> None:
        """Nothing to release."""


