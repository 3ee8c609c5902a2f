"""The rig file (TOML, ``docs/rig.md``): :func:`load_rig` reads it into a
:class:`RigConfig` with one-line errors naming the key; :func:`rig_template` is the
commented template ``ballplate rig init`` writes.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballplate import units
from ballplate.control.registry import GainOverrides, gain_tables
from ballplate.errors import ControlError, RegistryError, RigFileError
from ballplate.model.params import ParamsError, RigParams


# ==== the rig file ============================================================================
@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: where frames come from.

    Attributes
    ----------
    backend : str
        A registered camera backend (``ballplate.registry.cameras``: ``opencv``,
        ``video``, ``emulated``, ``simulated``, ...), or ``"auto"``: picked from
        ``source`` (``ballplate.rig.backends.resolve_backends``).
    source : str
        ``"0"``, ``"1"`` ... a device index; a video file path; or ``"sim"``:
        the simulated camera of the board backend (``board.port = "emulator"``).
    fps : float
        Frame rate, frames/s.
    latency : float
        Capture-to-delivery latency, s (file: ``latency_ms``).
    width, height : int
        Image size, px.
    calibration : str
        File with the projection matrix (JSON with ``"M"``, mm, m34 = 1, as
        ``ballplate calibrate --json`` writes); empty: the parameters' matrix.
    timeout : float
        Longest wait for frames before the run stops, s (``timeout_ms``).
    """

    source: str = "sim"
    backend: str = "auto"
    fps: float = 50.0
    latency: float = 0.030
    width: int = 640
    height: int = 480
    calibration: str = ""
    timeout: float = 1.0


@dataclass(frozen=True)
class BoardConfig:
    """``[board]``: the motor board.

    Attributes
    ----------
    port : str
        Serial device, or ``"emulator"`` for the built-in board emulator.
    backend : str
        A registered board backend (``ballplate.registry.boards``: ``serial``,
        ``emulator``, ``simulated``, ``replay``, ...), or ``"auto"``: picked
        from ``port``.
    baud : int
        Baud rate.
    timeout : float
        Reply timeout, s (``timeout_ms``).
    watchdog : float
        Board watchdog asked for, s (``watchdog_ms``).
    """

    port: str = "emulator"
    backend: str = "auto"
    baud: int = 115200
    timeout: float = 0.05
    watchdog: float = 0.3


@dataclass(frozen=True)
class AxesConfig:
    """``[axes]``: how the rig's motors map to the paper's tilt convention.

    Attributes
    ----------
    sign : tuple of float
        +1 or -1 per axis (alpha, beta).
    offset : tuple of float
        Encoder reading when the plate is level, per axis, rad (``offset_deg``).
    """

    sign: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SafetyConfig:
    """``[limits]``: software limits and ball-loss handling.

    Attributes
    ----------
    tilt_max : float
        Largest plate-angle reference, rad (``tilt_deg``).
    tilt_rate_max : float
        Largest reference rate, rad/s (``tilt_rate_deg_s``).
    ball_lost : float
        Ball unseen this long: level the plate, reset the integrators, s
        (``ball_lost_ms``).
    budget : float
        Processing budget per frame as a fraction of the frame period: a frame
        over it is counted and warned about.
    """

    tilt_max: float = math.radians(10.0)
    tilt_rate_max: float = 3.0
    ball_lost: float = 0.5
    budget: float = 0.5


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: which controller and where it goes.

    Attributes
    ----------
    name : str
        A registered controller (``ballplate.registry.controllers``): ``"default"``,
        ``"pid"`` (the paper's cascade PID), ``"lqr"``, ...
    target : tuple of float
        Ball target on the plate, m (``target_mm``).
    start : tuple of float
        Where the (simulated) ball starts, m (``start_mm``).
    trajectory : str
        Optional trajectory ``circle:R,T`` etc. (mm, s), centred on the target.
    duration : float
        Run length, s (0: until stopped).
    params : str
        Optional RigParams TOML (the model the controller is designed on and,
        with the emulator, the simulated rig); empty: the defaults.
    gains : ballplate.control.GainOverrides
        Overrides of the model-derived gains, from the subtables
        ``[controller.<table>]`` the controllers declare (``pid``, ``lqr``, ...)
        and the inner loop's ``[controller.inner]`` (SI; ``gain_tables()``).
    """

    name: str = "default"
    target: tuple[float, float] = (0.05, 0.05)
    start: tuple[float, float] = (0.0, 0.0)
    trajectory: str = ""
    duration: float = 10.0
    params: str = ""
    gains: GainOverrides = field(default_factory=GainOverrides)

    def make_controller(self, params: RigParams, name: str | None = None) -> Any:
        """The outer controller (``name`` or this section's), with the gain overrides."""
        from ballplate.control.registry import make_controller

        return make_controller(name or self.name, params, self.gains)

    def inner_design(self, params: RigParams) -> Any:
        """The inner-loop design with the ``[controller.inner]`` overrides (None: none)."""
        return self.gains.inner_design(params) if "inner" in self.gains else None


@dataclass(frozen=True)
class RigConfig:
    """A whole rig file, resolved, SI units.

    Attributes
    ----------
    name : str
        Rig name (used in run-folder names).
    camera, board, axes, limits, controller
        The sections.
    source : str
        Where it was read from.
    """

    name: str = "rig"
    camera: CameraConfig = field(default_factory=CameraConfig)
    board: BoardConfig = field(default_factory=BoardConfig)
    axes: AxesConfig = field(default_factory=AxesConfig)
    limits: SafetyConfig = field(default_factory=SafetyConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (SI units), for the run's ``config.toml``."""
        d = asdict(self)
        d["controller"]["gains"] = self.controller.gains.to_dict()
        return d

    def backends(self) -> tuple[str, str]:
        """The camera and board backends it names, checked (RigFileError if not)."""
        from ballplate.rig.backends import resolve_backends

        return resolve_backends(self)

    def base_dir(self) -> Path:
        """Folder the rig file's relative paths are taken from."""
        return Path(self.source).parent if self.source != "<defaults>" else Path(".")

    def params(self) -> RigParams:
        """RigParams of the rig: the ``controller.params`` file, then camera overrides."""
        from dataclasses import replace

        base = RigParams()
        if self.controller.params:
            base = RigParams.load_toml(self.base_dir() / self.controller.params)
        cam = replace(base.camera, fps=self.camera.fps, latency=self.camera.latency,
                      width=self.camera.width, height=self.camera.height)
        if self.camera.calibration:
            cam = replace(cam, projection=load_calibration(
                self.base_dir() / self.camera.calibration))
        try:
            return base.replace(camera=cam)
        except ParamsError as exc:
            raise RigFileError(f"{self.source}: {exc}") from None


def _ms_to_s(v: float) -> float:
    """Milliseconds (rig file) to seconds."""
    return units.ms_to_s(float(v))


# key in file -> (field, converter to SI, kind)
_SCHEMA: dict[str, dict[str, tuple[str, Any, str]]] = {
    "camera": {
        "backend": ("backend", None, "str"),
        "source": ("source", None, "str_or_int"),
        "fps": ("fps", float, "pos"),
        "latency_ms": ("latency", _ms_to_s, "nonneg"),
        "width": ("width", int, "posint"),
        "height": ("height", int, "posint"),
        "calibration": ("calibration", None, "str"),
        "timeout_ms": ("timeout", _ms_to_s, "pos"),
    },
    "board": {
        "backend": ("backend", None, "str"),
        "port": ("port", None, "str"),
        "baud": ("baud", int, "posint"),
        "timeout_ms": ("timeout", _ms_to_s, "pos"),
        "watchdog_ms": ("watchdog", _ms_to_s, "pos"),
    },
    "axes": {
        "sign": ("sign", None, "signs"),
        "offset_deg": ("offset", units.deg_to_rad, "pair"),
    },
    "limits": {
        "tilt_deg": ("tilt_max", units.deg_to_rad, "pos"),
        "tilt_rate_deg_s": ("tilt_rate_max", units.deg_to_rad, "pos"),
        "ball_lost_ms": ("ball_lost", _ms_to_s, "pos"),
        "budget": ("budget", float, "pos"),
    },
    "controller": {
        "name": ("name", None, "str"),
        "target_mm": ("target", units.mm_to_m, "pair"),
        "start_mm": ("start", units.mm_to_m, "pair"),
        "trajectory": ("trajectory", None, "str"),
        "duration_s": ("duration", float, "nonneg"),
        "params": ("params", None, "str"),
    },
}
_SECTIONS = {"camera": CameraConfig, "board": BoardConfig, "axes": AxesConfig,
             "limits": SafetyConfig, "controller": ControllerConfig}


def _check_value(src: str, key: str, kind: str, value: Any) -> Any:
    def bad(what: str) -> RigFileError:
        return RigFileError(f"{src}: '{key}' must be {what}, got {value!r}")

    if kind == "str":
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if kind == "str_or_int":
        if isinstance(value, bool) or not isinstance(value, str | int):
            raise bad("a device index or a file path")
        return str(value)
    if kind in ("pos", "nonneg"):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad("a number")
        if not math.isfinite(value) or value < 0 or (kind == "pos" and value == 0):
            raise bad("a positive number" if kind == "pos" else "zero or more")
        return float(value)
    if kind == "posint":
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise bad("a positive whole number")
        return value
    if kind == "pair":
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           and math.isfinite(v) for v in value)):
            raise bad("a list of two numbers")
        return [float(v) for v in value]
    if kind == "signs":
        if not isinstance(value, list) or len(value) != 2 or any(
            v not in (1, -1) or isinstance(v, bool) for v in value
        ):
            raise bad("a list of two signs, e.g. [1, -1]")
        return (float(value[0]), float(value[1]))
    raise AssertionError(kind)  # pragma: no cover


def rig_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed rig file.

    Raises
    ------
    RigFileError
        Unknown section or key, wrong type or value; the message names the
        file and the key (``section.key``).
    """
    kwargs: dict[str, Any] = {"source": source}
    for sec, body in data.items():
        if sec == "name":
            if not isinstance(body, str):
                raise RigFileError(f"{source}: 'name' must be a string, got {body!r}")
            kwargs["name"] = body
            continue
        if sec not in _SCHEMA:
            known = ", ".join(["name", *_SCHEMA])
            what = "section" if isinstance(body, dict) else "top-level key"
            raise RigFileError(f"{source}: unknown {what} '{sec}' (known: {known})")
        if not isinstance(body, dict):
            raise RigFileError(f"{source}: '{sec}' must be a table [{sec}]")
        schema = _SCHEMA[sec]
        fields_: dict[str, Any] = {}
        if sec == "controller":  # the registered gain tables [controller.<table>]
            tables = {k: body[k] for k in body if isinstance(body[k], dict)}
            body = {k: v for k, v in body.items() if k not in tables}
            try:
                fields_["gains"] = GainOverrides.from_dict(tables, source)
            except ControlError as exc:
                raise RigFileError(str(exc)) from None
        for key, value in body.items():
            full = f"{sec}.{key}"
            if key not in schema:
                extra = "".join(f", [controller.{t.name}]" for t in gain_tables()) if (
                    sec == "controller") else ""
                raise RigFileError(
                    f"{source}: unknown key '{full}' (known: {', '.join(schema)}{extra})"
                )
            name, conv, kind = schema[key]
            v = _check_value(source, full, kind, value)
            if conv is not None:
                v = conv(v)
                if isinstance(v, np.ndarray):
                    v = tuple(float(x) for x in v)
                elif isinstance(v, np.generic):
                    v = v.item()
            if kind == "pair" and not isinstance(v, tuple):
                v = tuple(v)
            fields_[name] = v
        kwargs[sec] = _SECTIONS[sec](**fields_)
    rig = RigConfig(**kwargs)
    from ballplate.registry import controllers

    try:
        controllers.spec(rig.controller.name)
    except RegistryError as exc:
        raise RigFileError(f"{source}: 'controller.name': {exc}") from None
    rig.backends()  # registered, and the camera and the board work together
    if rig.limits.tilt_max > math.radians(30.0):
        raise RigFileError(f"{source}: 'limits.tilt_deg' = "
                           f"{units.rad_to_deg(rig.limits.tilt_max):g} is beyond 30 degrees")
    return rig


def load_rig(path: str | Path) -> RigConfig:
    """Read a rig file (TOML).

    Raises
    ------
    RigFileError
        Missing or unreadable file, bad TOML, unknown keys or bad values: one
        line naming the file and the key.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read the rig file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"{p}: not valid TOML ({exc})") from None
    return rig_from_dict(data, source=str(p))


def load_calibration(path: str | Path) -> tuple[tuple[float, ...], ...]:
    """Projection matrix from a calibration JSON (key ``"M"``, 3x4, mm, m34 = 1), in metres.

    Raises
    ------
    RigFileError
        Missing file, bad JSON, no ``M`` or not 3x4 finite numbers.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read the calibration file ({exc.strerror}); "
                           "check 'camera.calibration'") from None
    except json.JSONDecodeError as exc:
        raise RigFileError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    M = data.get("M") if isinstance(data, dict) else None
    try:
        arr = np.array(M, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (3, 4) or not np.all(np.isfinite(arr)):
        raise RigFileError(f"{p}: 'M' must be a 3x4 matrix of numbers (mm, m34 = 1)")
    arr = units.projection_mm_to_m(arr / arr[2, 3])
    return tuple(tuple(float(v) for v in row) for row in arr)


def rig_template(params: RigParams | None = None) -> str:
    """The commented rig-file template that ``ballplate rig init`` writes.

    The backend choices and the gain tables come from the registries
    (``ballplate.registry``, :func:`ballplate.control.registry.gain_tables`):
    the gain tables show, commented out, the gains derived from ``params``
    (default ``RigParams()``), so a user sees what an override replaces.
    """
    from ballplate.registry import boards, cameras, controllers

    text = _TEMPLATE
    for marker, reg in (("@CAMERA_BACKENDS@", cameras), ("@BOARD_BACKENDS@", boards),
                        ("@CONTROLLERS@", controllers)):
        text = text.replace(marker, "\n".join(f"#   {n}: {reg.spec(n).description}"
                                               for n in reg.names()))
    return text + _gains_template(params or RigParams())


def _gains_template(params: RigParams) -> str:
    """Every registered gain table ``[controller.<table>]``, its keys commented out."""
    import textwrap

    from ballplate.registry import controllers

    def fmt(v: Any) -> str:
        return f"[{v[0]:.6g}, {v[1]:.6g}]" if isinstance(v, tuple) else f"{v:.6g}"

    lines = [
        "",
        "# Gain overrides (optional).  Every gain is derived from the model (docs/control.md);",
        "# a key given here replaces that one value, the others keep theirs.  Gains are in SI",
        "# (m, rad, s, V), unlike the rest of this file.  The values shown are the ones derived",
        "# from the default parameters.  Tables of a controller that does not run are ignored.",
    ]
    for table in gain_tables():
        users = [n for n in controllers.names() if controllers.resolve(n) == table.owner]
        who = (" (name = " + " or ".join(f'"{n}"' for n in users) + ")") if users else ""
        head = table.title + who + ("; " + "; ".join(table.notes) if table.notes else "")
        defaults = table.default_values(params)
        lines += ["", f"[controller.{table.name}]"]
        lines += textwrap.wrap(head, 92, initial_indent="# ", subsequent_indent="# ")
        for k in table.keys:
            what = f"{k.unit}, {k.description}" if k.description else k.unit
            lines.append(f"# {k.name} = {fmt(defaults[k.name])}   # {what}")
    return "\n".join(lines) + "\n"


_TEMPLATE = '''\
# ballplate rig file (TOML).  Units for people: mm, degrees, ms; converted to SI on load.
# Run it with:  ballplate run --rig THIS_FILE
# Every key is optional; the value shown is the default.
name = "rig"

[camera]
# "0", "1", ... a camera device index; a video file path; or "sim": the simulated camera
# looking at the emulated board's plant (needs board.port = "emulator").
source = "sim"
# "auto" picks the backend from source ("sim": emulated, "0": opencv, a path: video);
# or one of:
@CAMERA_BACKENDS@
backend = "auto"
fps = 50.0
# capture (mid-exposure) to delivery latency: measure it (see docs/rig.md); typical USB: 30 ms
latency_ms = 30.0
width = 640
height = 480
# calibration JSON with "M" (3x4, mm, m34 = 1), as `ballplate calibrate --json` prints;
# "" uses the paper's eq. 10 camera.  Relative paths are taken from this file's folder.
calibration = ""
# stop (plate levelled) when no frame arrives for this long
timeout_ms = 1000.0

[board]
# serial device (/dev/ttyUSB0, COM3) or "emulator" (built-in board emulator on a pty)
port = "emulator"
# "auto" picks the backend from port ("emulator": emulator, else serial); or one of:
@BOARD_BACKENDS@
backend = "auto"
baud = 115200
# reply timeout; the board levels the plate by itself when the host is silent for watchdog_ms
timeout_ms = 50.0
watchdog_ms = 300.0

[axes]
# +1 or -1 per axis (alpha about X, beta about Y; paper eq. 4: beta > 0 rolls the ball to +x,
# alpha > 0 rolls it to -y).  Flip a sign if the ball runs away from the target on that axis.
sign = [1, 1]
# encoder reading with the plate level (use a spirit level), degrees
offset_deg = [0.0, 0.0]

[limits]
# software limits, also declared to the board (it applies the smaller of its own and these)
tilt_deg = 10.0
tilt_rate_deg_s = 171.9
# ball unseen this long: level the plate smoothly, reset the integrators, resume when found
ball_lost_ms = 500.0
# warn when a frame's processing takes more than this fraction of the frame period
budget = 0.5

[controller]
# a registered controller:
@CONTROLLERS@
name = "default"
target_mm = [50.0, 50.0]
# where the simulated ball starts (emulator only)
start_mm = [0.0, 0.0]
# optional: "circle:R,T", "figure8:R,T", "square:R,T" (mm, s) centred on target_mm
trajectory = ""
# run length in s; 0 runs until Ctrl-C
duration_s = 10.0
# optional RigParams TOML (model for the controller design; the simulated rig); "" = defaults
params = ""
'''



