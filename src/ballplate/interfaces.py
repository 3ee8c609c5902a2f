"""Interfaces between the loop and a rig: frames, frame sources, actuators, recorders.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint



@dataclass
class Frame:
    """One camera frame.

    Attributes
    ----------
    image : numpy.ndarray
        uint8 grey image (H, W): the full sensor, or the region of interest
        that was asked for.
    t_capture : float
        Capture time (middle of the exposure) on the rig's clock, s.
    index : int
        Frame counter from the source (gaps mean dropped frames).
    origin : tuple of int
        Pixel offset (u0, v0) of ``image`` in the full sensor.
    t_delivery : float
        Time the frame reached the program, rig clock, s.
    truth : dict or None
        Simulator only: true signals at capture (``ball_pos``, ``tilt``, ...).
    """

    image: np.ndarray
    t_capture: float
    index: int
    origin: tuple[int, int] = (0, 0)
    t_delivery: float = float("nan")
    truth: dict[str, Any] | None = field(default=None)


@runtime_checkable
class FrameSource(Protocol):
    """A camera: blocks until the next frame and returns it, or None if none came."""

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame; ``roi = (u0, v0, w, h)`` asks for that patch only (a hint)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@runtime_checkable
class Actuator(Protocol):
    """A motor board (or the simulator's inner loop) holding plate-angle references."""

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Set the plate-angle reference (alpha, beta), rad."""
        ...

    def measured_tilt(self) -> np.ndarray:
        """Latest encoder-measured tilt (alpha, beta), rad."""
        ...

    def level(self) -> None:
        """Bring the plate level (reference zero)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


@runtime_checkable
class Recorder(Protocol):
    """Receives one row per frame, written as the run goes (a crash loses at most one)."""

    def write(self, row: dict[str, float]) -> None:
        """Append one frame's row (SI values, keys are column names)."""
        ...

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Flush and close; write the summary if given."""
        ...




@runtime_checkable
class Controller(Protocol):
    """An outer controller: ``update(t, estimate, reference) -> tilt_ref (alpha, beta)``."""

    name: str
    step_smooth_time: float

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        """Plate-angle reference (alpha, beta), rad."""
        ...

    def reset(self) -> None:
        """Clear integrators and filters (ball lost, new run)."""
        ...


