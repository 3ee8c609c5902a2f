"""The rig file (TOML, ``docs/rig.md``): :func:`load_rig` reads it into a
:class:`RigConfig` with one-line errors naming the key; :func:`dump_rig` writes one back;
:func:`rig_template` is the commented template ``ballplate rig init`` writes.

Every key is declared once, with its unit (mm, ms and degrees in the file, SI in
:class:`RigConfig`), bounds and description, in the fields' metadata; the reader,
the writer and the template all come from there (:mod:`ballplate.config`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from ballplate import config, units
from ballplate.config import (
    NONNEGATIVE,
    POSITIVE,
    Bounds,
    comment_lines,
    documented,
    param,
    section,
    tables,
    toml_value,
)
from ballplate.control.registry import GainOverrides
from ballplate.errors import RigFileError
from ballplate.model.params import ParamsError, RigParams


# ==== the rig file ============================================================================
@documented
@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: where frames come from."""

    source: str = param(
        "sim", accept_int=True,
        doc='"0", "1", ... a camera device index; a video file path; or "sim": the simulated '
        'camera looking at the emulated board\'s plant (needs board.port = "emulator")')
    backend: str = param(
        "auto", choices=lambda: _backend_choices("cameras"),
        explain=lambda: _backend_lines("cameras"),
        doc='a registered camera backend (ballplate.registry.cameras), or "auto": picked from '
        'source ("sim": the simulated camera of the board backend, "0": opencv, a path: video)')
    fps: float = param(50.0, unit="frames/s", bounds=POSITIVE,
                       doc="frame rate asked of the device")
    latency: float = param(
        0.030, unit="s", file_unit="ms", key="latency_ms", bounds=NONNEGATIVE,
        doc="capture (mid-exposure) to delivery latency: measure it (see docs/rig.md); "
        "typical USB: 30 ms")
    width: int = param(640, unit="px", bounds=Bounds(1), doc="image width")
    height: int = param(480, unit="px", bounds=Bounds(1), doc="image height")
    calibration: str = param(
        "", doc='calibration JSON with "M" (3x4, mm, m34 = 1), as `ballplate calibrate --json` '
        'prints; "" uses the paper\'s eq. 10 camera.  Relative paths are taken from this '
        "file's folder")
    timeout: float = param(1.0, unit="s", file_unit="ms", key="timeout_ms", bounds=POSITIVE,
                           doc="stop (plate levelled) when no frame arrives for this long")


@documented
@dataclass(frozen=True)
class BoardConfig:
    """``[board]``: the motor board."""

    port: str = param(
        "emulator",
        doc='serial device (/dev/ttyUSB0, COM3) or "emulator" (built-in board emulator on a pty)')
    backend: str = param(
        "auto", choices=lambda: _backend_choices("boards"),
        explain=lambda: _backend_lines("boards"),
        doc='a registered board backend (ballplate.registry.boards), or "auto": picked from '
        'port ("emulator": emulator, else serial)')
    baud: int = param(115200, unit="baud", bounds=Bounds(1), doc="serial baud rate")
    timeout: float = param(0.05, unit="s", file_unit="ms", key="timeout_ms", bounds=POSITIVE,
                           doc="reply timeout (then 2 retries)")
    watchdog: float = param(
        0.3, unit="s", file_unit="ms", key="watchdog_ms", bounds=POSITIVE,
        doc="watchdog asked of the board: it levels the plate by itself when the host is "
        "silent this long")


@documented
@dataclass(frozen=True)
class AxesConfig:
    """``[axes]``: how the rig's motors map to the paper's tilt convention."""

    sign: tuple[float, float] = param(
        (1.0, 1.0), unit="1", choices=(1.0, -1.0), axes=("alpha", "beta"),
        doc="+1 or -1 per axis (alpha about X, beta about Y; paper eq. 4: beta > 0 rolls the "
        "ball to +x, alpha > 0 rolls it to -y).  Flip a sign if the ball runs away from the "
        "target on that axis")
    offset: tuple[float, float] = param(
        (0.0, 0.0), unit="rad", file_unit="deg", key="offset_deg", axes=("alpha", "beta"),
        doc="encoder reading with the plate level (use a spirit level)")


@documented
@dataclass(frozen=True)
class SafetyConfig:
    """``[limits]``: software limits and ball-loss handling."""

    tilt_max: float = param(
        math.radians(10.0), unit="rad", file_unit="deg", key="tilt_deg",
        bounds=Bounds(0.0, math.radians(30.0), lo_open=True),
        doc="largest plate-angle reference (also capped by the parameters' "
        "limits.tilt_command_max)")
    tilt_rate_max: float = param(3.0, unit="rad/s", file_unit="deg/s", key="tilt_rate_deg_s",
                                 bounds=POSITIVE,
                                 doc="largest plate-angle reference rate (default: 3 rad/s)")
    ball_lost: float = param(
        0.5, unit="s", file_unit="ms", key="ball_lost_ms", bounds=POSITIVE,
        doc="ball unseen this long: level the plate smoothly, reset the integrators, resume "
        "when found")
    budget: float = param(
        0.5, unit="1", bounds=POSITIVE,
        doc="warn when a frame's processing takes more than this fraction of the frame period")
    ball_not_found: float = param(
        2.0, unit="s", file_unit="ms", key="ball_not_found_ms", bounds=POSITIVE,
        doc="the ball not found once this long after the start: the run fails "
        "(status ball_not_found, exit 1)")


@documented
@dataclass(frozen=True)
class DetectorConfig:
    """``[detector]``: the ball's colour and size model (``ballplate vision setup`` writes it)."""

    polarity: str = param("any", choices=("any", "bright"),
                          doc='"any": a ball of any colour, lighter or darker than the plate; '
                          '"bright": only a ball brighter than the plate (grey frames)')
    ball_lab: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), unit="1", bounds=Bounds(0.0, 255.0),
        doc="the ball's mean colour, OpenCV 8-bit Lab (L, a, b); [0, 0, 0]: none, the "
        "detector takes the ball's colour from each frame")
    tolerance: float = param(40.0, unit="1", bounds=POSITIVE,
                             doc="largest Lab distance of a blob's colour from ball_lab")
    radius_scale: float = param(
        1.0, unit="1", bounds=POSITIVE,
        doc="measured image radius over the camera model's for the configured ball; scales "
        "the size gate (localisation keeps the configured ball radius)")
    radius_px: float = param(0.0, unit="px", bounds=NONNEGATIVE,
                             doc="median measured image radius (information; 0: not measured)")

    def model(self) -> Any:
        """The :class:`ballplate.vision.ballmodel.BallModel` of this section."""
        from ballplate.vision.ballmodel import BallModel

        lab = None if self.ball_lab == (0.0, 0.0, 0.0) else self.ball_lab
        return BallModel(lab=lab, tolerance=self.tolerance, radius_scale=self.radius_scale,
                         radius_px=self.radius_px or math.nan)

    def make(self, camera: Any, params: RigParams) -> Any:
        """The :class:`ballplate.vision.detect.BallDetector` of this section."""
        from ballplate.vision.detect import BallDetector

        return BallDetector(camera, params, model=self.model(), polarity=self.polarity)


def _scene_fields() -> dict[str, Any]:
    from ballplate.vision.scene import Scene

    return {f.name: getattr(Scene(), f.name) for f in fields(Scene)}


@documented
@dataclass(frozen=True)
class SceneConfig:
    """``[scene]``: what the simulated camera draws (ballplate.vision.scene.Scene)."""

    enabled: bool = param(False, doc="draw this scene; false: the grey default renderer")
    colour: bool = param(True, doc="BGR frames (false: grey)")
    ball_bgr: tuple[float, float, float] = param((240.0, 240.0, 240.0), unit="1",
                                                 bounds=Bounds(0.0, 255.0),
                                                 doc="ball colour (B, G, R) at its brightest")
    plate_bgr: tuple[float, float, float] = param((80.0, 80.0, 80.0), unit="1",
                                                  bounds=Bounds(0.0, 255.0), doc="plate colour")
    floor_bgr: tuple[float, float, float] = param((40.0, 40.0, 40.0), unit="1",
                                                  bounds=Bounds(0.0, 255.0),
                                                  doc="table colour outside the plate")
    light_pos: tuple[float, float, float] = param(
        (0.3, -0.2, 1.0), unit="m", file_unit="mm", key="light_pos_mm",
        doc="point light, world frame")
    shadow: float = param(0.0, unit="1", bounds=Bounds(0.0, 1.0),
                          doc="share of the diffuse light the ball's shadow takes (0: none)")
    specular: float = param(0.0, unit="grey levels", bounds=NONNEGATIVE,
                            doc="peak of the ball's highlight (0: none)")
    uneven: float = param(0.0, unit="1", bounds=Bounds(0.0, 1.0, hi_open=True),
                          doc="illumination drop at the image corners (0: even)")
    flicker: float = param(0.0, unit="1", bounds=Bounds(0.0, 1.0, hi_open=True),
                           doc="brightness change during a run, 1 + flicker sin(2 pi t / 2 s)")
    distortion: tuple[float, float, float, float, float] = param(
        (0.0, 0.0, 0.0, 0.0, 0.0), unit="1",
        doc="lens distortion (k1, k2, p1, p2, k3) of the simulated camera")
    markers: bool = param(True, doc="draw the calibration markers")
    distractor: bool = param(False, doc="draw a disc of another colour on the plate")
    distractor_xy: tuple[float, float] = param((-0.06, 0.03), unit="m", file_unit="mm",
                                               key="distractor_mm", axes=("x", "y"),
                                               doc="its centre, plate frame")
    distractor_bgr: tuple[float, float, float] = param((200.0, 90.0, 30.0), unit="1",
                                                       bounds=Bounds(0.0, 255.0),
                                                       doc="its colour")
    motion_blur: bool = param(True, doc="blur the ball over the exposure")
    noise_sigma: float = param(-1.0, unit="grey levels",
                               doc="sensor noise; < 0: the parameters' camera.noise_sigma")

    def scene(self) -> Any:
        """The :class:`ballplate.vision.scene.Scene`, or None when not enabled."""
        if not self.enabled:
            return None
        from ballplate.vision.scene import Scene

        kw = {k: getattr(self, k) for k in _scene_fields() if hasattr(self, k)}
        kw["distractor_xy"] = self.distractor_xy if self.distractor else None
        kw["noise_sigma"] = None if self.noise_sigma < 0 else self.noise_sigma
        kw["distortion"] = () if not any(self.distortion) else self.distortion
        return Scene(**kw)


_NO_M = ((0.0, 0.0, 0.0, 0.0),) * 3


@documented
@dataclass(frozen=True)
class CalibrationConfig:
    """``[calibration]``: the camera calibration ``ballplate calibrate --rig`` stored."""

    M_mm: tuple[tuple[float, ...], ...] = param(
        _NO_M, unit="homogeneous, mm to px",
        doc="3x4 projection matrix (acting on mm, m34 = 1; kept as written, converted to "
        "metres where used) fitted by `ballplate calibrate --rig`; all zeros: none stored "
        "(then camera.calibration, else eq. 10)")
    model: str = param("dlt", choices=("dlt", "pinhole"),
                       doc='"dlt": M alone (the linear DLT, eq. 7-9); "pinhole": M = K [R | t] '
                       "with the lens distortion below (chosen by held-out error)")
    K_px: tuple[tuple[float, ...], ...] = param(
        ((0.0, 0.0, 0.0),) * 3, unit="px", doc="intrinsics of the pinhole model (model = "
        '"pinhole" only)')
    dist: tuple[float, float, float, float, float] = param(
        (0.0, 0.0, 0.0, 0.0, 0.0), unit="1",
        doc='OpenCV lens distortion (k1, k2, p1, p2, k3) of the pinhole model (model = "pinhole"'
        " only)")
    sigma_px: float = param(0.0, unit="px", bounds=NONNEGATIVE,
                            doc="pixel noise per axis the fit estimated from its markers")
    rms_px: float = param(0.0, unit="px", bounds=NONNEGATIVE,
                          doc="RMS residual of the markers kept")
    poses: int = param(0, unit="1", bounds=Bounds(0), doc="plate tilts the markers were seen at")
    markers: int = param(0, unit="1", bounds=Bounds(0), doc="marker observations kept")
    uncertainty_rms: float = param(
        0.0, unit="m", file_unit="mm", key="uncertainty_rms_mm", bounds=NONNEGATIVE,
        doc="1-sigma localisation error the calibration implies, RMS over the plate "
        "(+-120 mm, tilts up to 10 deg)")
    uncertainty_worst: float = param(
        0.0, unit="m", file_unit="mm", key="uncertainty_worst_mm", bounds=NONNEGATIVE,
        doc="the same, worst point and tilt")
    accuracy: float = param(
        1.0e-3, unit="m", file_unit="mm", key="accuracy_mm", bounds=POSITIVE,
        doc="the rig's accuracy target: `calibrate --rig` warns when 3 x the worst 1-sigma "
        "localisation error exceeds it",
        source="the paper's Table 2 errors, within 1 mm")

    @property
    def stored(self) -> bool:
        """Whether a calibration is stored (M not all zeros)."""
        return any(v != 0.0 for row in self.M_mm for v in row)

    @property
    def matrix(self) -> np.ndarray:
        """The stored M acting on metres (m34 = 1), (3, 4)."""
        M = np.array(self.M_mm, dtype=float)
        return units.projection_mm_to_m(M / M[2, 3])

    def camera(self, width: int, height: int) -> Any:
        """The stored calibration as a :class:`ballplate.vision.camera.Camera` (with K and
        the distortion for the pinhole model)."""
        from ballplate.vision.camera import Camera

        if self.model == "pinhole":
            return Camera(self.matrix, width, height, K=np.array(self.K_px, float),
                          dist=np.array(self.dist, float))
        return Camera(self.matrix, width, height)


class _ControllerChoices(tuple):
    """The registered names, and the parameterised families (``policy:PATH``): a name
    ``prefix:VALUE`` of a family is in it for any non-empty VALUE."""

    def __contains__(self, value: object) -> bool:
        if tuple.__contains__(self, value):
            return True
        if not isinstance(value, str):
            return False
        return any(":" in f and value.startswith(f.split(":", 1)[0] + ":")
                   and len(value) > len(f.split(":", 1)[0]) + 1 for f in self)


def _controller_names() -> tuple[str, ...]:
    """The registered controller names and families (``controller.name`` choices)."""
    from ballplate.control.registry import controller_names
    from ballplate.registry import controllers

    return _ControllerChoices((*controller_names(), *controllers.families()))


def _backend_lines(kind: str) -> list[str]:
    """``name: description`` of every registered backend of ``kind``, for the template."""
    from ballplate import registry
    from ballplate.rig.backends import backend_choices

    return backend_choices(getattr(registry, kind))


def _controller_lines() -> list[str]:
    """``name: description`` of every registered controller, for the template."""
    from ballplate.registry import controllers

    return [f"{n}: {controllers.spec(n).description}" for n in controllers.names()]


def _backend_choices(kind: str) -> list[str]:
    """``"auto"`` and the registered backends of ``kind`` (``"cameras"`` or ``"boards"``)."""
    from ballplate import registry

    return ["auto", *getattr(registry, kind).names()]


_GAINS_PREAMBLE = (
    "Gain overrides (optional).  Every gain is derived from the model (docs/control.md); a key "
    "given here replaces that one value, the others keep theirs.  Gains are in SI (m, rad, s, "
    "V), unlike the rest of this file.  The values shown commented out are the ones derived "
    "from the default parameters.  Tables of a controller that does not run are ignored."
)


class _GainTablesCodec:
    """The registered gain tables ``[controller.<table>]`` <-> GainOverrides."""

    def names(self) -> tuple[str, ...]:
        from ballplate.control.registry import gain_tables

        return tuple(table.name for table in gain_tables())

    def read(self, tables: dict[str, Any], source: str, prefix: str) -> GainOverrides:
        return GainOverrides.from_dict(tables, source, prefix=prefix)

    def to_dict(self, value: GainOverrides) -> dict[str, dict[str, Any]]:
        return value.to_dict()

    def emit(self, value: GainOverrides, prefix: str, comments: bool,
             context: Mapping[str, Any]) -> list[str]:
        given = value.to_dict()
        if not comments:
            return [ln for name, body in given.items()
                    for ln in ["", f"[{prefix}.{name}]",
                               *(f"{k} = {toml_value(v)}" for k, v in body.items())]]

        def shown(v: Any) -> str:
            return f"[{v[0]:.6g}, {v[1]:.6g}]" if isinstance(v, tuple) else f"{v:.6g}"

        from ballplate.control.registry import gain_tables
        from ballplate.registry import controllers

        params = context.get("params") or RigParams()
        lines = ["", *comment_lines(_GAINS_PREAMBLE)]
        for table in gain_tables():  # every registered controller's tables, then the inner loop's
            body = given.get(table.name, {})
            users = [n for n in controllers.names() if controllers.resolve(n) == table.owner]
            who = (" (name = " + " or ".join(f'"{n}"' for n in users) + ")") if users else ""
            doc = table.title + who + ("; " + "; ".join(table.notes) if table.notes else "")
            derived = table.default_values(params)
            what = {k.name: f"{k.unit}, {k.description}" if k.description else k.unit
                    for k in table.keys}
            lines += [f"[{prefix}.{table.name}]", *comment_lines(doc)]
            lines += [f"{key} = {toml_value(v)}   # {what[key]}" for key, v in body.items()]
            lines += [f"# {k.name} = {shown(derived[k.name])}   # {what[k.name]}"
                      for k in table.keys if k.name not in body]
            lines.append("")
        return lines[:-1]


@documented
@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: which controller and where it goes."""

    name: str = param("default", choices=_controller_names, explain=_controller_lines,
                      doc='"default" (the best available), "pid" (the paper\'s cascade PID, '
                      'eq. 16), "lqr", ...: a registered controller')
    target: tuple[float, float] = param((0.05, 0.05), unit="m", file_unit="mm", key="target_mm",
                                        axes=("x", "y"), doc="ball target on the plate")
    start: tuple[float, float] = param((0.0, 0.0), unit="m", file_unit="mm", key="start_mm",
                                       axes=("x", "y"),
                                       doc="where the simulated ball starts (emulator only)")
    trajectory: str = param("", doc='optional: "circle:R,T", "figure8:R,T", "square:R,T" '
                            "(mm, s) centred on target_mm")
    duration: float = param(10.0, unit="s", key="duration_s", bounds=NONNEGATIVE,
                            doc="run length; 0 runs until Ctrl-C")
    params: str = param("", doc="optional RigParams TOML (model for the controller design; "
                        'the simulated rig); "" = defaults.  Relative to this file\'s folder')
    gains: GainOverrides = tables(
        _GainTablesCodec(), factory=GainOverrides,
        doc="overrides of the model-derived gains, from the subtables [controller.<table>] "
        "that the registered controllers declare and the inner loop's [controller.inner] (SI)")

    def make_controller(self, params: RigParams, name: str | None = None) -> Any:
        """The outer controller (``name`` or this section's), with the gain overrides."""
        from ballplate.control.registry import make_controller

        return make_controller(name or self.name, params, self.gains)

    def inner_design(self, params: RigParams) -> Any:
        """The inner-loop design with the ``[controller.inner]`` overrides (None: none)."""
        return self.gains.inner_design(params) if "inner" in self.gains else None


def _flat(values: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``(dotted key, value)`` of a nested or dotted mapping; ``{"value": v, ...}`` (as
    ``ballplate identify --json`` prints) counts as ``v``."""
    out: list[tuple[str, Any]] = []
    for key, value in values.items():
        if isinstance(value, Mapping) and "value" in value:
            value = value["value"]
        if isinstance(value, Mapping):
            out.extend(_flat(value, f"{prefix}{key}."))
        else:
            out.append((f"{prefix}{key}", value))
    return out


def _frozen(v: Any) -> Any:
    """Lists (and arrays) as tuples, numpy scalars as Python numbers: hashable, comparable."""
    if isinstance(v, list | tuple | np.ndarray):
        return tuple(_frozen(x) for x in v)
    return v.item() if isinstance(v, np.generic) else v


def _plain(v: Any) -> Any:
    """Tuples as lists: the parameter reader's per-axis values."""
    return [_plain(x) for x in v] if isinstance(v, tuple) else v


def _apply(params: RigParams, values: Mapping[str, Any], source: str, prefix: str) -> RigParams:
    """``params`` with ``values`` (dotted keys, SI) set; errors name ``prefix + key``."""
    data = params.to_dict()
    for key, value in _flat(values):
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            nxt = node.get(part)
            node[part] = nxt = nxt if isinstance(nxt, dict) else {}
            node = nxt
        node[leaf] = _plain(_frozen(value))
    return config.from_dict(RigParams, data, source, error=RigFileError, prefix=prefix)


def _param_values(table: Any, source: str, name: str) -> tuple[tuple[str, Any], ...]:
    """A ``[model]`` or ``[sim.truth]`` table checked against the parameters' declarations
    (one-line RigFileError naming ``name.KEY``), as sorted ``(dotted key, value)`` pairs."""
    if not isinstance(table, Mapping):
        raise RigFileError(f"{source}: '{name}' must be a table [{name}], got {table!r}")
    pairs = _flat(table)
    _apply(RigParams(), dict(pairs), source, name + ".")
    return tuple(sorted((k, _frozen(v)) for k, v in dict(pairs).items()))


@dataclass(frozen=True)
class ParamTables:
    """``[model]`` and ``[sim.truth]``: parameters by the parameter file's dotted keys (SI).

    Attributes
    ----------
    model : tuple of (str, value)
        What the controller, estimator and localisation believe, applied last in
        :meth:`RigConfig.params` (over ``controller.params`` and ``[camera]``).
    truth : tuple of (str, value)
        The true plant of a simulated rig (:meth:`RigConfig.true_params`), over the
        belief; what the loop is not told.

    Sorted ``(dotted key, value)`` pairs (per-axis values as tuples): frozen, hashable.
    """

    model: tuple[tuple[str, Any], ...] = ()
    truth: tuple[tuple[str, Any], ...] = ()

    def values(self, which: str) -> dict[str, Any]:
        """``{dotted key: value}`` of ``"model"`` or ``"truth"`` (per-axis values as lists)."""
        return {k: _plain(v) for k, v in getattr(self, which)}


_PARAM_TABLES_NOTE = (
    "[model]: what the controller, estimator and localisation believe, by the parameter "
    "file's dotted keys in SI (docs/model.md), applied last over controller.params and "
    "[camera]; `ballplate identify` writes it.  [sim.truth]: the true plant of a simulated "
    'rig (board backend "simulated" or "emulator"), the same keys over the belief, which '
    "the loop is not told.  e.g. camera.latency = 0.060, ball.inertia_ratio = 0.6667, "
    "imperfections.motor_gain_error = [0.05, -0.05]"
)


class _ParamTablesCodec:
    """The top-level tables ``[model]`` and ``[sim.truth]`` <-> :class:`ParamTables`."""

    closed = True  # only these two: any other table is an unknown section

    def names(self) -> tuple[str, ...]:
        return ("model", "sim")

    def read(self, tables: dict[str, Any], source: str, prefix: str) -> ParamTables:
        sim = tables.get("sim", {})
        for key, value in sim.items():
            if key != "truth":
                what = "table" if isinstance(value, Mapping) else "key"
                close = "did you mean 'sim.truth'? " if key.startswith("tr") else ""
                raise RigFileError(f"{source}: unknown {what} 'sim.{key}' ({close}known: "
                                   "[sim.truth])")
        return ParamTables(model=_param_values(tables.get("model", {}), source, "model"),
                           truth=_param_values(sim.get("truth", {}), source, "sim.truth"))

    def to_dict(self, value: ParamTables) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        if value.model:
            out["model"] = value.values("model")
        if value.truth:
            out["sim"] = {"truth": value.values("truth")}
        return out

    def emit(self, value: ParamTables, prefix: str, comments: bool,
             context: Mapping[str, Any]) -> list[str]:
        lines = ["", *comment_lines(_PARAM_TABLES_NOTE)] if comments else []
        for header, pairs in (("model", value.model), ("sim.truth", value.truth)):
            if pairs:
                lines += ["", f"[{header}]", *(f"{k} = {toml_value(_plain(v))}"
                                               for k, v in pairs)]
        return lines


@documented
@dataclass(frozen=True)
class RigConfig:
    """A whole rig file, resolved, SI units (:func:`load_rig`; the file is in mm, ms, deg)."""

    name: str = param("rig", doc="rig name, used in run-folder names")
    faults: str = param(
        "", doc='faults to inject into a simulated rig (board backend "simulated"; garbage '
        'also on "emulator"), separated by ";": KIND[:K=V,...]@T[+D] (T, D in s), e.g. '
        '"push:vx=200@5; drop@8+1" (docs/faults.md)')
    camera: CameraConfig = section(CameraConfig, doc="where frames come from")
    board: BoardConfig = section(BoardConfig, doc="the motor board")
    axes: AxesConfig = section(AxesConfig,
                               doc="how the rig's motors map to the paper's tilt convention")
    limits: SafetyConfig = section(
        SafetyConfig,
        doc="software limits, also declared to the board (it applies the smaller of its own "
        "and these)")
    controller: ControllerConfig = section(
        ControllerConfig, doc="which controller, where the ball goes, and gain overrides")
    calibration: CalibrationConfig = section(
        CalibrationConfig, doc="the camera calibration stored by `ballplate calibrate --rig`")
    detector: DetectorConfig = section(DetectorConfig, doc="the ball's colour and size model")
    scene: SceneConfig = section(SceneConfig, doc="what the simulated camera draws")
    param_tables: ParamTables = tables(
        _ParamTablesCodec(), factory=ParamTables,
        doc="the tables [model] (what the loop believes) and [sim.truth] (the true plant of "
        "a simulated rig), by the parameter file's dotted keys (SI)")
    source: str = param("<defaults>", in_file=False, doc="where it was read from")

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (SI units), for the run's ``config.toml``: ``model`` and
        ``sim.truth`` as ``{dotted key: value}``."""
        d = asdict(self)
        d["controller"]["gains"] = self.controller.gains.to_dict()
        del d["param_tables"]
        d["model"] = self.param_tables.values("model")
        d["sim"] = {"truth": self.param_tables.values("truth")}
        return d

    @property
    def has_truth(self) -> bool:
        """Whether ``[sim.truth]`` gives a plant apart from the belief."""
        return bool(self.param_tables.truth)

    def backends(self) -> tuple[str, str]:
        """The camera and board backends it names, checked (RigFileError if not)."""
        from ballplate.rig.backends import resolve_backends

        return resolve_backends(self)

    def simulated_camera(self) -> bool:
        """Whether the camera backend renders the parameters' camera (the simulator's
        truth), rather than a device or a video file."""
        from ballplate.registry import cameras

        return cameras.metadata(self.backends()[0]).get("source") is None

    def base_dir(self) -> Path:
        """Folder the rig file's relative paths are taken from."""
        return Path(self.source).parent if self.source != "<defaults>" else Path(".")

    def params(self) -> RigParams:
        """What the controller, estimator and localisation believe: the ``controller.params``
        file, then the ``[camera]`` overrides and the stored calibration, then ``[model]``.

        Examples
        --------
        >>> rig = rig_from_dict({"camera": {"latency_ms": 30}, "model": {"camera.latency": 0.042}})
        >>> rig.params().camera.latency   # s: [model] comes last
        0.042
        """
        base = RigParams()
        if self.controller.params:
            base = RigParams.load_toml(self.base_dir() / self.controller.params)
        cam = replace(base.camera, fps=self.camera.fps, latency=self.camera.latency,
                      width=self.camera.width, height=self.camera.height)
        if self.camera.calibration:
            cam = replace(cam, projection=load_calibration(
                self.base_dir() / self.camera.calibration))
        if self.calibration.stored and not self.simulated_camera():
            cam = replace(cam, projection=tuple(map(tuple, self.calibration.matrix.tolist())))
        try:
            believed = base.replace(camera=cam)
        except ParamsError as exc:
            raise RigFileError(f"{self.source}: {exc}") from None
        if self.param_tables.model:
            believed = _apply(believed, self.param_tables.values("model"), self.source, "model.")
        return believed

    def true_params(self, params: RigParams | None = None) -> RigParams:
        """The true plant of a simulated rig: ``params`` (default :meth:`params`, the belief)
        with ``[sim.truth]`` over it; the belief itself without ``[sim.truth]``.

        Examples
        --------
        >>> rig = rig_from_dict({"board": {"backend": "simulated"},
        ...                      "camera": {"backend": "simulated"},
        ...                      "sim": {"truth": {"camera": {"latency": 0.06}}}})
        >>> rig.params().camera.latency, rig.true_params().camera.latency   # s
        (0.03, 0.06)
        """
        believed = self.params() if params is None else params
        if not self.param_tables.truth:
            return believed
        return _apply(believed, self.param_tables.values("truth"), self.source, "sim.truth.")


def rig_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed rig file (file keys and units: mm, ms, deg).

    Raises
    ------
    RigFileError
        Unknown section or key (with a suggestion), wrong type, value out of
        bounds or not finite; the message names the file and the key
        (``section.key``).  Also a simulated camera without the emulated board.
    """
    rig = replace(config.from_dict(RigConfig, data, source, error=RigFileError), source=source)
    return _check_rig(rig)


def load_rig(path: str | Path) -> RigConfig:
    r"""Read a rig file (TOML, UTF-8; a byte-order mark is accepted, an empty file is the defaults).

    Raises
    ------
    RigFileError
        Missing or unreadable file, bad TOML, unknown keys or bad values: one
        line naming the file and the key.

    Examples
    --------
    A rig file in millimetres is read in metres; every key left out keeps its default:

    >>> import tempfile
    >>> from pathlib import Path
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = Path(tmp.name) / "lab.toml"
    >>> _ = path.write_text('[controller]\nname = "pid"\ntarget_mm = [40, -20]\n')
    >>> rig = load_rig(path)
    >>> rig.controller.name, rig.controller.target, rig.camera.latency   # m; s
    ('pid', (0.04, -0.02), 0.03)
    >>> _ = path.write_text("[controller]\ntarget = [40, -20]\n")
    >>> load_rig(path)
    Traceback (most recent call last):
    ...
    ballplate.errors.RigFileError: ...lab.toml: unknown key 'controller.target' (did you mean ...
    >>> tmp.cleanup()
    """
    rig = config.load(RigConfig, path, error=RigFileError, what="the rig file")
    return _check_rig(replace(rig, source=str(Path(path))))


def _check_rig(rig: RigConfig) -> RigConfig:
    """Checks across sections: the camera and the board backends work together; the
    fault specs parse."""
    from ballplate.errors import FaultSpecError
    from ballplate.faults import parse_faults

    _, board = rig.backends()
    if rig.has_truth:
        from ballplate.registry import boards

        if not boards.metadata(board).get("plant", False):
            raise RigFileError(f"{rig.source}: [sim.truth] gives the true plant of a simulated "
                               f"rig, but board backend '{board}' drives a real one: put what "
                               "you know of it in [model], or remove [sim.truth]")
    if rig.faults:
        try:
            parse_faults(rig.faults)
        except FaultSpecError as exc:
            raise RigFileError(f"{rig.source}: 'faults': {exc}") from None
    return rig


_HEADER = """\
ballplate rig file (TOML).  Units for people: mm, degrees, ms; converted to SI on load.
Run it with:  ballplate run --rig THIS_FILE"""


def dump_rig(rig: RigConfig, params: RigParams | None = None, *, comments: bool = True) -> str:
    """A rig file (TOML text) of ``rig``: ``rig_from_dict(tomllib.loads(dump_rig(r))) == r``.

    With ``comments`` every key comes under its description, unit and bounds
    (and its default, where it differs), and the gain tables show, commented
    out, the gains derived from ``params`` (default ``RigParams()``).
    """
    return config.dumps(rig, header=_HEADER, comments=comments,
                        context={"params": params or RigParams()})


def save_rig(rig: RigConfig, path: str | Path, params: RigParams | None = None) -> None:
    """Write :func:`dump_rig` of ``rig`` to ``path``."""
    Path(path).write_text(dump_rig(rig, params), encoding="utf-8")


def _replace_table(path: str | Path, root: str, block: str, what: str) -> RigConfig:
    """Write ``block`` (TOML text) in place of the table ``[root]`` and its subtables
    ``[root.*]`` of the rig file at ``path``, at its end; the rest of the file, comments
    included, is kept.  Returns the rig file read back (RigFileError naming ``what``
    when it cannot be read or written)."""
    import re

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read ({exc.strerror})") from None
    header = re.compile(r"^\s*\[\s*([A-Za-z_][\w.\-]*)\s*\]\s*(#.*)?$")  # [table] only
    kept, skipping = [], False
    for ln in text.splitlines():
        m = header.match(ln)
        if m is not None:
            skipping = m.group(1).split(".")[0] == root
        if not skipping:
            kept.append(ln)
    out = "\n".join(kept).rstrip() + "\n\n" + block.rstrip() + "\n"
    try:
        p.write_text(out, encoding="utf-8")
    except OSError as exc:
        raise RigFileError(f"{p}: cannot write {what} ({exc.strerror})") from None
    return load_rig(p)


def save_calibration(path: str | Path, calibration: CalibrationConfig) -> RigConfig:
    """Write ``calibration`` as the ``[calibration]`` section of the rig file at ``path``,
    replacing the one there (the rest of the file, comments included, is kept); returns
    the rig file read back.

    Raises
    ------
    RigFileError
        The file cannot be read or written, or does not read back.
    """
    full = dump_rig(replace(RigConfig(), calibration=calibration)).splitlines()
    start = full.index("[calibration]")
    end = next((i for i in range(start + 1, len(full)) if full[i].startswith("[")
                and not full[i].startswith("[calibration")), len(full))
    return _replace_table(path, "calibration", "\n".join(full[start:end]), "the calibration")


def save_model(path: str | Path, values: Mapping[str, Any]) -> RigConfig:
    r"""Write ``values`` as the ``[model]`` table of the rig file at ``path`` (what the
    controller, estimator and localisation believe), replacing the one there; the rest
    of the file, comments included, is kept.  Returns the rig file read back.

    ``values``: the parameter file's dotted keys (SI), or nested; per-axis values as
    pairs; an entry ``{"value": v, "ci95": [lo, hi]}`` (``ballplate identify --json``)
    counts as ``v``.

    Raises
    ------
    RigFileError
        A key or value the parameters do not accept (``model.KEY`` named, nothing
        written), or the file cannot be read or written.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = Path(tmp.name) / "lab.toml"
    >>> _ = path.write_text('name = "lab"   # my rig\n[model]\ncamera.latency = 0.03\n')
    >>> rig = save_model(path, {"camera.latency": {"value": 0.042, "ci95": [0.04, 0.044]},
    ...                         "imperfections.motor_gain_error": [0.05, -0.05]})
    >>> rig.params().camera.latency, rig.params().imperfections.motor_gain_error
    (0.042, (0.05, -0.05))
    >>> print(path.read_text())
    name = "lab"   # my rig
    <BLANKLINE>
    [model]
    camera.latency = 0.042
    imperfections.motor_gain_error = [0.05, -0.05]
    <BLANKLINE>
    >>> tmp.cleanup()
    """
    pairs = _param_values(values, str(path), "model")
    block = "\n".join(["[model]", *(f"{k} = {toml_value(_plain(v))}" for k, v in pairs)])
    return _replace_table(path, "model", block, "the model")


def rig_template(params: RigParams | None = None) -> str:
    """The commented rig-file template that ``ballplate rig init`` writes.

    Generated from the fields' metadata (:mod:`ballplate.config`): every key
    with its default, under a comment with its description, unit and bounds.
    Its gain tables show, commented out, the gains derived from ``params``
    (default ``RigParams()``), so a user sees what an override replaces.
    """
    return config.dumps(RigConfig(), comments=True, context={"params": params or RigParams()},
                        header=_HEADER + "\nEvery key is optional; the value shown is the "
                        "default.")


def load_calibration(path: str | Path) -> tuple[tuple[float, ...], ...]:
    """Projection matrix from a calibration JSON (key ``"M"``, 3x4, mm, m34 = 1), in metres.

    Raises
    ------
    RigFileError
        Missing file, bad JSON, no ``M`` or not 3x4 finite numbers, all zeros,
        m34 = 0 or a singular left 3x3 block; the message names the file.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read the calibration file ({exc.strerror}); "
                           "check 'camera.calibration'") from None
    except json.JSONDecodeError as exc:
        raise RigFileError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except UnicodeDecodeError as exc:
        raise RigFileError(f"{p}: not UTF-8 text (byte {exc.start}); check "
                           "'camera.calibration'") from None
    except ValueError:  # a name with a NUL character
        raise RigFileError(f"{str(p)!r}: not a file name (it contains a NUL character); "
                           "check 'camera.calibration'") from None
    except RecursionError:
        raise RigFileError(f"{p}: not valid JSON (nested too deeply)") from None
    M = data.get("M") if isinstance(data, dict) else None
    try:
        arr = np.array(M, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an int beyond a float
        arr = np.zeros(0)
    if arr.shape != (3, 4) or not np.all(np.isfinite(arr)):
        raise RigFileError(f"{p}: 'M' must be a 3x4 matrix of numbers (mm, m34 = 1)")
    scale = np.abs(arr).max()
    if not scale > 0:
        raise RigFileError(f"{p}: 'M' is all zeros, not a camera; write it with "
                           "`ballplate calibrate POINTS.csv --json`")
    if not abs(arr[2, 3]) > 1e-12 * scale:
        raise RigFileError(f"{p}: 'M' has m34 = {arr[2, 3]:g} (the world origin in the "
                           "camera's focal plane); M must be scaled to m34 = 1")
    with np.errstate(over="ignore", invalid="ignore"):
        A = arr[:, :3] / arr[2, 3]
        singular = not abs(np.linalg.det(A)) >= 1e-15 * np.abs(A).max() ** 3
        arr = units.projection_mm_to_m(arr / arr[2, 3])
    if not np.all(np.isfinite(arr)):
        raise RigFileError(f"{p}: 'M' is too large to use once scaled to m34 = 1 and to metres")
    if singular:
        raise RigFileError(f"{p}: 'M' is singular (its left 3x3 block has rank < 3), not a "
                           "camera; write it with `ballplate calibrate POINTS.csv --json`")
    return tuple(tuple(float(v) for v in row) for row in arr)
