"""Replay: an actuator that plays back a recorded tilt log, for detection and
localisation on a recorded video.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ballplate.interfaces import CAP_SETTLE_LEVEL


class ReplayActuator:
    """The actuator of a replay: logs nothing, moves nothing; tilts from a recorded log.

    Parameters
    ----------
    camera : OpenCVCamera
        The video being replayed (its frame counter picks the tilt row).
    tilts : list of (alpha, beta), optional
        Encoder tilt per frame, rad (from the recorded run's log); level if None.

    Capabilities: ``settle_level`` (there is no plate to level: it returns True).
    """

    capabilities = frozenset({CAP_SETTLE_LEVEL})

    def __init__(self, camera: Any, tilts: list[tuple[float, float]] | None = None) -> None:
        self.camera = camera
        self.tilts = tilts
        self.last_command = np.zeros(2)

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Keep the command (it is logged by the loop, not sent)."""
        self.last_command = np.asarray(tilt_ref, float)

    def measured_tilt(self) -> np.ndarray:
        """The recorded tilt of the current frame (level without a log), rad."""
        if not self.tilts:
            return np.zeros(2)
        k = min(max(self.camera.index - 1, 0), len(self.tilts) - 1)
        a, b = self.tilts[k]
        return np.array([a if math.isfinite(a) else 0.0, b if math.isfinite(b) else 0.0])

    def level(self) -> None:
        """Nothing to level."""
        self.last_command = np.zeros(2)

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3, wait: Any = None) -> bool:
        """Nothing to level (the recorded plate is not ours to move): True."""
        self.level()
        return True

    def close(self) -> None:
        """Nothing to release."""


