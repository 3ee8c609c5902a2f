"""Every exception ballplate raises, in one place.

Two families, and the command line maps them to exit codes without knowing
any module:

* :class:`UserError` (a ``ValueError``): bad input the user can fix (a file, a
  row, a key, an option).  The message is one line that names what to fix;
  the CLI prints it and exits with code 2.
* :class:`RuntimeFailure` (a ``RuntimeError``): a device or a run failed at run
  time (port gone, camera stalled); one line, exit code 1.

Protocol decoding errors are neither: the serial link meets garbage as a matter
of course, and :class:`ProtocolError` is handled inside the board backend.

Examples
--------
>>> from ballplate.errors import ParamsError, UserError
>>> issubclass(ParamsError, UserError) and issubclass(ParamsError, ValueError)
True
>>> BoardError("board on /dev/ttyUSB0: port gone").exit_code
1
"""

from __future__ import annotations


class BallplateError(Exception):
    """Base of every ballplate exception.

    Examples
    --------
    One ``except`` catches every ballplate error; ``exit_code`` is the CLI's:

    >>> from ballplate.model.params import RigParams
    >>> try:
    ...     RigParams.from_dict({"ball": {"radius": 0.0}}, source="rig.toml")
    ... except BallplateError as exc:
    ...     print(f"ballplate: {exc} (exit {exc.exit_code})")
    ballplate: rig.toml: 'ball.radius' must be > 0 m, got 0.0 (exit 2)

    The message is always one line: line breaks that came in with the user's
    input (a quoted CSV field, a file name) are shown as ``\\n``:

    >>> str(BallplateError('points.csv: header lacks u, got "a\\nb"'))
    'points.csv: header lacks u, got "a\\\\nb"'
    """

    exit_code = 1

    def __str__(self) -> str:
        text = super().__str__()
        if "\n" in text or "\r" in text:
            text = text.replace("\r\n", "\\n").replace("\n", "\\n").replace("\r", "\\n")
        return text


class UserError(BallplateError, ValueError):
    """Bad input the user can fix; the message names the file, row or key (CLI exit 2).

    Examples
    --------
    >>> from ballplate.control.registry import make_controller
    >>> from ballplate.model.params import RigParams
    >>> try:
    ...     make_controller("pdi", RigParams())
    ... except UserError as exc:   # also a ValueError
    ...     print(type(exc).__name__, exc.exit_code, exc)
    RegistryError 2 unknown controller 'pdi' (known: pid, lqr, mpc, default)
    >>> UserError.exit_code, RuntimeFailure.exit_code, issubclass(UserError, ValueError)
    (2, 1, True)
    """

    exit_code = 2


class RuntimeFailure(BallplateError, RuntimeError):
    """A device or a run failed at run time; one-line message (CLI exit 1)."""

    exit_code = 1


# ---- user errors -------------------------------------------------------------------------
class ParamsError(UserError):
    """An invalid parameter value or parameter file; the message names the key.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> RigParams.from_dict({"ball": {"radus": 0.02}}, source="rig.toml")
    Traceback (most recent call last):
    ...
    ballplate.errors.ParamsError: rig.toml: unknown key 'ball.radus' (did you mean 'ball.radius'?...
    """


class RigFileError(ParamsError):
    """The rig file is invalid; the message names the file and the key."""


class CalibrationError(UserError):
    """Calibration input that cannot be fitted (the message names the file and row)."""


class CameraModelError(UserError):
    """A camera matrix or camera model that cannot be used (singular, behind the camera...)."""


class ControlError(UserError):
    """An unknown controller, or a gain or weight that cannot be used."""


class ExperimentError(UserError):
    """An experiment that cannot be run as asked (target off the plate, bad trajectory...)."""


class RecordError(UserError):
    """A run folder or log file that cannot be read or written as asked."""


class RegistryError(UserError):
    """An unknown or duplicate name in a registry (controllers, cameras, boards)."""


class FaultSpecError(UserError):
    """A fault spec (``--fault``, the rig file's ``faults``) that cannot be injected: the
    message names the spec and what to fix."""


class FrameSizeError(UserError):
    """Camera frames of another size than the rig file's camera (its calibration's): the
    message names the device or file, both sizes and the keys to change."""


# ---- runtime failures --------------------------------------------------------------------
class FrameSourceError(UserError):
    """An image, folder of images or video that cannot be read (``ballplate detect``)."""


class DisplayError(UserError):
    """A window was asked for (a Gymnasium env's ``render_mode="human"``) where none can be
    opened (no display, no GUI toolkit): the message names the fixes."""


class HardwareError(RuntimeFailure):
    """A device failed at run time (port gone, timeouts, garbage); one-line message."""


class BoardError(HardwareError):
    """The motor board failed: the message names the port and what happened."""


class CameraError(HardwareError):
    """The camera failed: the message names the device or file."""


class RecordWriteError(RuntimeFailure):
    """A run-folder file could not be written (disk full, read-only, no permission):
    the message names the file and the operating system's reason."""


class ConformanceError(BallplateError, AssertionError):
    """A backend or controller does not meet its interface (``ballplate.testing``)."""


# ---- neither: handled where it happens ---------------------------------------------------
class ProtocolError(BallplateError, ValueError):
    """A malformed serial frame or payload (bad CRC, length, value)."""


__all__ = [
    "BallplateError",
    "BoardError",
    "CalibrationError",
    "CameraError",
    "CameraModelError",
    "ConformanceError",
    "ControlError",
    "DisplayError",
    "ExperimentError",
    "FaultSpecError",
    "FrameSizeError",
    "HardwareError",
    "ParamsError",
    "ProtocolError",
    "RecordError",
    "RecordWriteError",
    "RegistryError",
    "RigFileError",
    "RuntimeFailure",
    "UserError",
]
