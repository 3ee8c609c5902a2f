"""Interfaces between the loop and a rig: frames, frame sources, actuators, recorders,
controllers and estimators, as declared protocols.

Optional features are *declared*, never probed: every frame source and
actuator has ``capabilities``, a frozenset of the names below, and offers
the attribute each name stands for (the ``Supports*`` protocols give their
signatures).  The pacer and the session read the declarations;
:mod:`ballplate.testing` checks that a backend does what it declares.

======================  =========  =================================================
name                    role       what it promises
======================  =========  =================================================
``CAP_ROI``             source     ``read(roi)`` returns just that patch, with its origin
``CAP_WINDOWS``         source     ``read(roi, windows=[...])`` also returns those patches of
                                   the same frame in ``Frame.windows`` (the drift watch)
``CAP_TRUTH``           source     frames carry ``truth`` (simulators: ball_pos, tilt)
``CAP_EOF``             source     ``eof`` turns True when the source has ended (a file)
``CAP_STATUS``          both       ``status``: ``"ok"`` or why it ended
``CAP_HEARTBEAT``       actuator   ``heartbeat()`` feeds the board's watchdog
``CAP_KEEPALIVE``       actuator   ``keepalive()``: a context that feeds it from a thread
``CAP_SETTLE_LEVEL``    actuator   ``settle_level(timeout, tol, wait) -> bool``
``CAP_STATS``           actuator   ``stats() -> dict`` for the run summary (JSON)
``CAP_WARNINGS``        actuator   ``warnings``: list of one-line start-up warnings
``CAP_ALARMS``          both       ``attach_alarms(log)``: the loop's AlarmLog, given once;
                                   ``observe(row)``: every logged row (fault injection)
======================  =========  =================================================

Examples
--------
>>> from ballplate.interfaces import CAP_ROI, FrameSource, SOURCE_CAPABILITIES
>>> CAP_ROI in SOURCE_CAPABILITIES
True
>>> class Still:
...     capabilities = frozenset()
...     def read(self, roi=None): return None
...     def close(self): pass
>>> isinstance(Still(), FrameSource)
True
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint

# ---- capability names ----------------------------------------------------------------------
CAP_ROI = "roi"
CAP_TRUTH = "truth"
CAP_EOF = "eof"
CAP_STATUS = "status"
CAP_HEARTBEAT = "heartbeat"
CAP_KEEPALIVE = "keepalive"
CAP_SETTLE_LEVEL = "settle_level"
CAP_STATS = "stats"
CAP_WARNINGS = "warnings"
CAP_ALARMS = "alarms"
CAP_WINDOWS = "windows"

SOURCE_CAPABILITIES = frozenset({CAP_ROI, CAP_TRUTH, CAP_EOF, CAP_STATUS, CAP_ALARMS,
                                 CAP_WINDOWS})
"""Capabilities a frame source may declare."""
ACTUATOR_CAPABILITIES = frozenset({CAP_HEARTBEAT, CAP_KEEPALIVE, CAP_SETTLE_LEVEL, CAP_STATS,
                                   CAP_STATUS, CAP_WARNINGS, CAP_ALARMS})
"""Capabilities an actuator may declare."""
CAPABILITIES = SOURCE_CAPABILITIES | ACTUATOR_CAPABILITIES
"""Every capability name."""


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
    windows : tuple
        Further patches of the same frame asked for with ``read(roi, windows=...)``
        (:data:`CAP_WINDOWS`): ``((u0, v0), image)`` each; empty otherwise.
    """

    image: np.ndarray
    t_capture: float
    index: int
    origin: tuple[int, int] = (0, 0)
    t_delivery: float = float("nan")
    truth: dict[str, Any] | None = field(default=None)
    windows: tuple = ()


@runtime_checkable
class FrameSource(Protocol):
    """A camera: blocks until the next frame and returns it, or None if none came."""

    capabilities: frozenset[str]
    """Declared optional features (:data:`SOURCE_CAPABILITIES`)."""

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame; ``roi = (u0, v0, w, h)`` asks for that patch only (a hint,
        honoured when :data:`CAP_ROI` is declared)."""
        ...

    def close(self) -> None:
        """Release the device (a second call does nothing)."""
        ...


@runtime_checkable
class Actuator(Protocol):
    """A motor board (or the simulator's inner loop) holding plate-angle references."""

    capabilities: frozenset[str]
    """Declared optional features (:data:`ACTUATOR_CAPABILITIES`)."""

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
        """Release the device (a second call does nothing)."""
        ...


# ---- what each capability offers -----------------------------------------------------------
@runtime_checkable
class SupportsEOF(Protocol):
    """:data:`CAP_EOF`: the source can end (a video file)."""

    @property
    def eof(self) -> bool:
        """True once the source has delivered its last frame."""
        ...


@runtime_checkable
class SupportsStatus(Protocol):
    """:data:`CAP_STATUS`: why a source stopped delivering (or an actuator's plant state)."""

    @property
    def status(self) -> str:
        """``"ok"``, or the reason it ended (``"ball_left_plate"``)."""
        ...


@runtime_checkable
class SupportsHeartbeat(Protocol):
    """:data:`CAP_HEARTBEAT`: the board has a watchdog the host must feed."""

    def heartbeat(self) -> Any:
        """Tell the board the host is alive (no new command)."""
        ...


@runtime_checkable
class SupportsKeepalive(Protocol):
    """:data:`CAP_KEEPALIVE`: feed the watchdog from a thread during a warm-up."""

    def keepalive(self) -> AbstractContextManager[Any]:
        """A context during which heartbeats are sent from a thread."""
        ...


@runtime_checkable
class SupportsSettleLevel(Protocol):
    """:data:`CAP_SETTLE_LEVEL`: level the plate and wait until the encoders read level."""

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3,
                     wait: Callable[[float], Any] | None = None) -> bool:
        """True once level within ``tol`` rad, False if not within ``timeout`` s."""
        ...


@runtime_checkable
class SupportsStats(Protocol):
    """:data:`CAP_STATS`: link statistics for the run summary."""

    def stats(self) -> dict[str, Any]:
        """JSON-serialisable statistics (``level_sent`` among them for a board)."""
        ...


@runtime_checkable
class SupportsWarnings(Protocol):
    """:data:`CAP_WARNINGS`: one-line warnings collected while starting up."""

    warnings: list[str]


@runtime_checkable
class SupportsAlarms(Protocol):
    """:data:`CAP_ALARMS`: a device that raises alarms itself (a fault injector) and sees
    the logged rows (to judge recovery from them)."""

    def attach_alarms(self, alarms: Any) -> None:
        """The loop's ``ballplate.alarms.AlarmLog``, given once before the first frame."""
        ...

    def observe(self, row: dict[str, float]) -> None:
        """One logged row, after it was written."""
        ...


CAPABILITY_PROTOCOLS: dict[str, type] = {
    CAP_ALARMS: SupportsAlarms,
    CAP_EOF: SupportsEOF,
    CAP_STATUS: SupportsStatus,
    CAP_HEARTBEAT: SupportsHeartbeat,
    CAP_KEEPALIVE: SupportsKeepalive,
    CAP_SETTLE_LEVEL: SupportsSettleLevel,
    CAP_STATS: SupportsStats,
    CAP_WARNINGS: SupportsWarnings,
}
"""The protocol of each capability that adds attributes (roi and truth change what
``read`` returns instead)."""


def capabilities(obj: Any) -> frozenset[str]:
    """The capabilities ``obj`` declares.

    Raises
    ------
    ballplate.errors.ConformanceError
        It declares none (no ``capabilities`` attribute), or not as a set of names.
    """
    from ballplate.errors import ConformanceError

    try:
        caps = obj.capabilities
    except AttributeError:
        raise ConformanceError(f"{type(obj).__name__} declares no capabilities: give it "
                               "'capabilities = frozenset()' (or the ones it has; "
                               "ballplate.interfaces)") from None
    if not isinstance(caps, frozenset | set) or not all(isinstance(c, str) for c in caps):
        raise ConformanceError(f"{type(obj).__name__}.capabilities must be a frozenset of "
                               f"names, got {caps!r}")
    return frozenset(caps)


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


@runtime_checkable
class Estimator(Protocol):
    """The ball estimator the loop feeds (``ballplate.control.estimate.BallEstimator``).

    Per frame the loop calls ``record_tilt`` with the encoders, ``tilt_at`` for
    the tilt at capture, ``update`` with the located position (None: not
    seen), ``estimate`` at the time the command acts and ``predict`` for the
    next window.
    """

    def reset(self) -> None:
        """Forget everything: the next measurement initialises the filter."""
        ...

    def record_tilt(self, t: float, tilt: np.ndarray) -> None:
        """Encoder tilt (alpha, beta), rad, at ``t`` s."""
        ...

    def tilt_at(self, t: float) -> np.ndarray:
        """Encoder tilt (alpha, beta) at ``t``, rad."""
        ...

    def update(self, t_capture: float, position: np.ndarray | None) -> bool:
        """A measurement (plate frame, m) captured at ``t_capture``; True if accepted."""
        ...

    def estimate(self, t: float) -> Estimate:
        """The estimate predicted to ``t``."""
        ...

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (2,), velocity (2,) and position std (2,) at ``t``, no update."""
        ...
