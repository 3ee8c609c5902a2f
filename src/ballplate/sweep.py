"""Monte Carlo sweeps: closed-loop runs on plants drawn from distributions of their parameters.

A sweep spec (TOML, :func:`load_spec`) names the runs (controller, moves, duration,
camera in the loop or the fast path, seed, number of samples), distributions over
the parameter file's dotted keys (SI, the keys of :meth:`RigParams.with_values`) and
faults.  Sample ``i`` draws a *truth* from the distributions and runs every move
with the controller, the estimator and the localisation built from the *belief*
(the rig's parameters, what the controller was designed from) on a
:class:`~ballplate.rig.simulated.SimulatedRig` of the truth; its row holds the
draws and the worst figures over the moves.  Sample ``i``'s draws and run seed
depend only on ``(seed, i)`` (``numpy.random.default_rng([seed, i])``), never on
the number of workers or the order they finish in, so every engine gives the same
table.

Spec::

    [sweep]
    controller = "default"        # a registered controller
    moves = "table2"              # or [[start_x, start_y, target_x, target_y], ...] in mm
    duration_s = 8.0
    vision = false                # true: rendered frames and the detector (slower)
    seed = 0
    samples = 200

    [params."camera.latency"]     # s: one of uniform = [lo, hi], normal = [mean, std],
    uniform = [0.02, 0.08]        # choice = [v, ...]
    [params."imperfections.rolling_resistance"]
    uniform = [0.5, 3.0]
    relative = true               # the draw is a factor on the belief's value
    [params."imperfections.motor_gain_error"]
    uniform = [-0.1, 0.1]         # per-axis key: one independent draw per axis
    [params."ball.radius"]
    uniform = [0.8, 1.2]
    relative = true
    told = true                   # the belief (localisation, design) is told the value too
    calibration = "markers"       # with calibration.noise_px: the rig's procedure (below)
    [params."calibration.noise_px"]
    choice = [1.0]                # the clicked calibration: a DLT fit of the true camera
                                  # from points with this pixel noise (std)

    [[faults]]                    # a fault spec string (docs/faults.md), in a sample
    spec = "push:vx=200@3"        # with this probability (default 1)
    probability = 0.5

Row columns (mm, s, %): ``sample``, ``seed`` (the run seed), one column per drawn
key (``key[0]``, ``key[1]`` for per-axis keys), ``faults``, ``final_error_mm``
(largest per-axis error of the true position averaged over the last second, worst
move), ``settling_s`` (2 mm band, worst move; NaN when a move never settles),
``overshoot_pct`` (worst move), ``ball_lost`` (the estimator declared it lost in
some move), ``off_plate``, ``failure`` (the first failing move's one-line reason,
``""`` if none), ``worst_move`` (index of the move with the largest error),
``calibration`` (the localisation camera: ``"markers"``, ``"clicks"``, or ``"clicks
(...)"`` with the reason the marker procedure failed; ``""`` without
``calibration.noise_px``).

With ``calibration.noise_px`` drawn the localisation camera is what a rig's
calibration gives.  ``calibration = "clicks"``: the DLT fit of clicked points
(:func:`noisy_camera`), the paper's procedure.  ``"markers"`` (the default): that
fit is the starting camera of ``ballplate calibrate --rig``
(:func:`ballplate.rig.calibration.calibrate_rig`) run on the sample's true rig: its
plate markers found sub-pixel at a 3 x 3 grid of tilts, their world points from
the encoder tilts (:func:`marker_camera`).
"""

from __future__ import annotations

import csv
import json
import math
import os
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import UserError
from ballplate.model.params import RigParams
from ballplate.registry import sweep_engines


class SweepSpecError(UserError):
    """A bad sweep spec: names the file and the key."""


PSEUDO_KEYS = {"calibration.noise_px": "pixel noise (std) of the clicked calibration's points"}
"""Keys a spec may draw that are not parameters of the plant."""

METRICS = ("final_error_mm", "settling_s", "overshoot_pct")
CALIBRATIONS = ("markers", "clicks")
"""``sweep.calibration``: the rig's marker procedure from the clicked start, or the clicks."""
"""The figures of a row that the plots and the sensitivities read."""

RESULTS_CSV = "results.csv"
SPEC_JSON = "sweep.json"


# ---- the spec ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Distribution:
    """How one dotted key is drawn.

    Attributes
    ----------
    key : str
        Dotted parameter key (``"camera.latency"``) or a :data:`PSEUDO_KEYS` key.
    kind : str
        ``"uniform"`` (``args = (lo, hi)``), ``"normal"`` (``(mean, std)``) or
        ``"choice"`` (``args`` the values).
    args : tuple of float
    relative : bool
        The draw is a factor on the belief's value (per axis for a per-axis key).
    told : bool
        The belief is given the drawn value too (e.g. a ball radius the vision is told).
    axes_args : tuple
        Per axis ``(mean, std, lo, hi)`` of a clipped normal (identified intervals that
        differ per axis, ``ballplate.tune``); empty: ``args`` for every axis.
    clip : tuple of float, optional
        ``(lo, hi)``: draws are clipped to it.
    """

    key: str
    kind: str
    args: tuple[float, ...]
    relative: bool = False
    told: bool = False
    axes_args: tuple[tuple[float, float, float, float], ...] = ()
    clip: tuple[float, float] | None = None

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent draws (one per axis for a per-axis key)."""
        if self.axes_args:
            return np.array([min(max(rng.normal(m, sd), lo), hi)
                             for m, sd, lo, hi in self.axes_args[:n]])
        if self.kind == "uniform":
            v = rng.uniform(self.args[0], self.args[1], n)
        elif self.kind == "normal":
            v = rng.normal(self.args[0], self.args[1], n)
        else:
            v = np.asarray(self.args, float)[rng.integers(0, len(self.args), n)]
        return v if self.clip is None else np.clip(v, *self.clip)


@dataclass(frozen=True)
class FaultDraw:
    """A fault spec string (``ballplate.faults``) included in a sample with ``probability``."""

    spec: str
    probability: float = 1.0


@dataclass(frozen=True)
class SweepSpec:
    """A whole sweep (see the module docstring); moves in m, duration in s."""

    controller: str = "default"
    moves: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = ()
    duration: float = 8.0
    vision: bool = False
    seed: int = 0
    samples: int = 100
    params: tuple[Distribution, ...] = ()
    faults: tuple[FaultDraw, ...] = ()
    source: str = field(default="<spec>", compare=False)
    calibration: str = "markers"

    def to_json(self) -> dict[str, Any]:
        """Plain dict (what a resumed sweep compares with the one it continues)."""
        d = asdict(self)
        d.pop("source")
        return json.loads(json.dumps(d))


def table2_moves() -> tuple[tuple[tuple[float, float], tuple[float, float]], ...]:
    """The paper's Table 2 moves, m (``ballplate.experiments.load_table2``)."""
    from ballplate.experiments import load_table2

    return tuple(((r.start[0] / 1e3, r.start[1] / 1e3), (r.target[0] / 1e3, r.target[1] / 1e3))
                 for r in load_table2())


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def spec_from_dict(data: dict[str, Any], source: str = "<spec>",
                   belief: RigParams | None = None) -> SweepSpec:
    """Check a parsed spec and build it (see the module docstring for the keys).

    Raises
    ------
    SweepSpecError
        One line naming ``source`` and the key: an unknown section or key, a bad
        value, a parameter key the rig does not have, a bad fault spec.

    Examples
    --------
    >>> s = spec_from_dict({"sweep": {"samples": 3, "moves": [[0, 0, 50, 50]]},
    ...                     "params": {"camera.latency": {"uniform": [0.02, 0.08]}}})
    >>> s.samples, s.moves, s.params[0].kind
    (3, (((0.0, 0.0), (0.05, 0.05)),), 'uniform')
    >>> spec_from_dict({"params": {"camera.latncy": {"uniform": [0, 1]}}}, "s.toml")
    Traceback (most recent call last):
    ...
    ballplate.sweep.SweepSpecError: s.toml: params.'camera.latncy': unknown key 'camera.latncy' ...
    """
    from ballplate.control.registry import resolve_name
    from ballplate.errors import FaultSpecError, ParamsError, RegistryError
    from ballplate.faults import parse_fault

    belief = belief or RigParams()
    unknown = set(data) - {"sweep", "params", "faults"}
    if unknown:
        raise SweepSpecError(f"{source}: unknown section '{sorted(unknown)[0]}' "
                             "(known: sweep, params, faults)")
    top = data.get("sweep", {})
    known = {"controller", "moves", "duration_s", "vision", "seed", "samples", "calibration"}
    for k in top:
        if k not in known:
            raise SweepSpecError(f"{source}: unknown key 'sweep.{k}' (known: "
                                 f"{', '.join(sorted(known))})")
    controller = top.get("controller", "default")
    try:
        resolve_name(controller)
    except RegistryError as exc:
        raise SweepSpecError(f"{source}: 'sweep.controller': {exc}") from None
    raw_moves = top.get("moves", "table2")
    if raw_moves == "table2":
        moves = table2_moves()
    else:
        if not (isinstance(raw_moves, list) and raw_moves and all(
                isinstance(m, list) and len(m) == 4 and all(map(_number, m))
                for m in raw_moves)):
            raise SweepSpecError(f"{source}: 'sweep.moves' must be \"table2\" or a list of "
                                 "[start_x, start_y, target_x, target_y] in mm")
        moves = tuple(((m[0] / 1e3, m[1] / 1e3), (m[2] / 1e3, m[3] / 1e3)) for m in raw_moves)
    duration = top.get("duration_s", 8.0)
    if not (_number(duration) and duration > 1.0):
        raise SweepSpecError(f"{source}: 'sweep.duration_s' must be a number > 1 (s)")
    vision = top.get("vision", False)
    if not isinstance(vision, bool):
        raise SweepSpecError(f"{source}: 'sweep.vision' must be true or false")
    calibration = top.get("calibration", "markers")
    if calibration not in CALIBRATIONS:
        raise SweepSpecError(f"{source}: 'sweep.calibration' must be one of "
                             f"{', '.join(map(repr, CALIBRATIONS))}")
    for k, lo in (("seed", 0), ("samples", 1)):
        v = top.get(k, 0 if k == "seed" else 100)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
            raise SweepSpecError(f"{source}: 'sweep.{k}' must be an integer >= {lo}")
    dists = []
    for key, body in data.get("params", {}).items():
        where = f"params.'{key}'"
        if not isinstance(body, dict):
            raise SweepSpecError(f"{source}: {where} must be a table, e.g. uniform = [lo, hi]")
        kinds = [k for k in ("uniform", "normal", "choice") if k in body]
        extra = set(body) - {"uniform", "normal", "choice", "relative", "told"}
        if extra or len(kinds) != 1:
            raise SweepSpecError(f"{source}: {where} needs exactly one of uniform = [lo, hi], "
                                 "normal = [mean, std], choice = [...] (and optionally "
                                 "relative, told)" + (f"; unknown '{sorted(extra)[0]}'"
                                                      if extra else ""))
        kind, args = kinds[0], body[kinds[0]]
        if not (isinstance(args, list) and args and all(map(_number, args))) or (
                kind != "choice" and len(args) != 2) or (kind == "normal" and args[1] < 0):
            raise SweepSpecError(f"{source}: {where}.{kind}: bad value {args!r}")
        flags = {}
        for f in ("relative", "told"):
            flags[f] = body.get(f, False)
            if not isinstance(flags[f], bool):
                raise SweepSpecError(f"{source}: {where}.{f} must be true or false")
        d = Distribution(key, kind, tuple(float(a) for a in args), **flags)
        if key not in PSEUDO_KEYS:
            try:
                _belief_value(belief, key)
            except (KeyError, TypeError):
                try:  # with_values names the key and suggests one
                    belief.with_values({key: 0.0}, source)
                except ParamsError as exc:
                    raise SweepSpecError(
                        f"{source}: {where}: {_strip(str(exc), source)}") from None
                raise SweepSpecError(f"{source}: {where}: not a parameter") from None
            ends = d.args if d.kind != "normal" else d.args[:1]
            for v in ends:  # the range's ends (the values to choose) are accepted
                one = Distribution(key, "choice", (v,), d.relative)
                try:
                    belief.with_values(_values(belief, (one,), np.random.default_rng(0)), source)
                except ParamsError as exc:
                    raise SweepSpecError(
                        f"{source}: {where}: {_strip(str(exc), source)}") from None
        dists.append(d)
    faults = []
    for j, body in enumerate(data.get("faults", [])):
        where = f"faults[{j}]"
        if not isinstance(body, dict) or "spec" not in body or set(body) - {"spec",
                                                                            "probability"}:
            raise SweepSpecError(f"{source}: {where} must be a table with spec (and "
                                 "probability)")
        p = body.get("probability", 1.0)
        if not (_number(p) and 0.0 <= p <= 1.0):
            raise SweepSpecError(f"{source}: {where}.probability must be within 0-1")
        try:
            parse_fault(body["spec"])
        except (FaultSpecError, TypeError) as exc:
            raise SweepSpecError(f"{source}: {where}.spec: {exc}") from None
        faults.append(FaultDraw(body["spec"], float(p)))
    return SweepSpec(controller, moves, float(duration), vision, int(top.get("seed", 0)),
                     int(top.get("samples", 100)), tuple(dists), tuple(faults), source,
                     calibration)


def _strip(msg: str, source: str) -> str:
    return msg[len(source) + 2:] if msg.startswith(source + ": ") else msg


def load_spec(path: str | Path, belief: RigParams | None = None) -> SweepSpec:
    """Read a sweep spec TOML file (:func:`spec_from_dict`).

    Raises
    ------
    SweepSpecError
        Missing file, bad TOML or a bad key (one line naming the file and key).
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise SweepSpecError(f"{p}: cannot read the sweep spec ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepSpecError(f"{p}: bad TOML ({exc})") from None
    return spec_from_dict(data, str(p), belief)


# ---- one sample --------------------------------------------------------------------------------
def _belief_value(belief: RigParams, key: str) -> Any:
    node: Any = belief.to_dict()
    for part in key.split("."):
        node = node[part]
    return node


def _values(belief: RigParams, dists: Iterable[Distribution],
            rng: np.random.Generator) -> dict[str, Any]:
    """The drawn value of every distribution, in spec order (per-axis: a list of two)."""
    out: dict[str, Any] = {}
    for d in dists:
        base = None if d.key in PSEUDO_KEYS else _belief_value(belief, d.key)
        axes = 2 if isinstance(base, list | tuple) else 1
        v = d.draw(rng, axes)
        if d.relative:
            if base is None:
                raise SweepSpecError(f"params.'{d.key}': relative needs a parameter of the rig")
            v = v * np.asarray(base, float)
        out[d.key] = [float(x) for x in v] if axes == 2 else float(v[0])
    return out


def draw_sample(spec: SweepSpec, belief: RigParams, i: int) -> tuple[dict[str, Any], int,
                                                                     tuple[str, ...]]:
    """Sample ``i``'s draws (SI), run seed and faults; a function of ``(spec.seed, i)`` only.

    Examples
    --------
    >>> s = spec_from_dict({"params": {"camera.latency": {"uniform": [0.02, 0.08]}}})
    >>> a = draw_sample(s, RigParams(), 7)
    >>> a == draw_sample(s, RigParams(), 7), 0.02 <= a[0]["camera.latency"] <= 0.08
    (True, True)
    """
    rng = np.random.default_rng([spec.seed, i])
    values = _values(belief, spec.params, rng)
    run_seed = int(rng.integers(0, 2**31 - 1))
    faults = tuple(f.spec for f in spec.faults if rng.uniform() < f.probability)
    return values, run_seed, faults


def noisy_camera(truth: RigParams, noise_px: float, seed: int):
    """A localisation camera: the DLT fit (eq. 7-9) of the true camera from a 5 x 5 grid of
    plate points at heights -20, 0 and +20 mm, their pixels with ``noise_px`` (std) noise."""
    from ballplate.vision.calibrate import dlt
    from ballplate.vision.camera import Camera

    true = Camera.from_params(truth)
    g = np.linspace(-0.12, 0.12, 5)
    X = np.array([(x, y, z) for z in (-0.02, 0.0, 0.02) for x in g for y in g])
    uv = true.project(X) + np.random.default_rng([seed, 17]).normal(0.0, noise_px, (len(X), 2))
    return Camera(dlt(uv, X), truth.camera.width, truth.camera.height)


def marker_camera(truth: RigParams, belief: RigParams, start: Any, seed: int,
                  inner_design: Any = None) -> tuple[Any, str]:
    """The localisation camera ``ballplate calibrate --rig`` gives on a simulated rig of
    ``truth`` started from the camera ``start`` (the clicked calibration).

    :func:`~ballplate.rig.calibration.calibrate_rig` on
    ``SimulatedRig.mismatched(belief, truth)`` (rendered frames, the board's inner loop
    designed from ``belief``, or ``inner_design``): the plate's 9 markers found
    sub-pixel near where ``start`` puts them at a 3 x 3 grid of tilts, their world
    points from the encoder tilts and ``belief``'s plate geometry (eq. 11), the robust
    DLT (or the pinhole model, when it predicts held-out poses better).  Kept on disk
    (``ballplate.cache``), keyed by the inputs and the code.

    Returns
    -------
    camera : Camera
        The calibrated camera, or ``start`` when the procedure failed.
    how : str
        ``"markers"``, or ``"clicks (reason)"`` with the procedure's one-line error.

    Examples
    --------
    >>> p = RigParams()
    >>> cam, how = marker_camera(p, p, noisy_camera(p, 1.0, 2), 2)   # about 2 s, then cached
    >>> how, cam.width
    ('markers', 640)
    """
    from ballplate.cache import cached
    from ballplate.experiments import CALIBRATION_MODULES
    from ballplate.vision.camera import Camera

    def compute() -> dict[str, Any]:
        from ballplate.errors import CalibrationError
        from ballplate.rig.calibration import calibrate_rig
        from ballplate.rig.simulated import SimulatedRig

        rig = SimulatedRig.mismatched(belief, truth, seed=seed, render=True,
                                      inner_design=inner_design)
        try:
            cal = calibrate_rig(rig, rig, belief, start)
        except CalibrationError as exc:
            return {"reason": str(exc)}
        finally:
            rig.close()
        cam = cal.camera
        return {"M": np.asarray(cam.M, float).tolist(),
                "K": None if cal.pinhole is None else np.asarray(cal.pinhole.K).tolist(),
                "dist": None if cal.pinhole is None else np.asarray(cal.pinhole.dist).tolist()}

    entry = cached("sweep-calibration", {"truth": truth, "belief": belief,
                                         "start": np.asarray(start.M, float).tolist(),
                                         "seed": int(seed), "inner": inner_design},
                   compute, modules=(*CALIBRATION_MODULES, "ballplate.sweep"))
    if "reason" in entry:
        return start, f"clicks ({entry['reason']})"
    pin = {} if entry["K"] is None else {"K": np.array(entry["K"]),
                                         "dist": np.array(entry["dist"])}
    return Camera(np.array(entry["M"]), truth.camera.width, truth.camera.height,
                  **pin), "markers"


class CameraLocator:
    """Fast path with a calibration error: the true ball centre projected by the true camera
    and located back with the localisation camera (``locate_ball``) at the measured tilt the
    loop passes in, plus ``sigma`` (m, per axis) of noise as :class:`TruthLocator`."""

    def __init__(self, true_camera, camera, params: RigParams, sigma: float, seed: int):
        self.true_camera, self.camera, self.params = true_camera, camera, params
        self.sigma = float(sigma)
        self.rng = np.random.default_rng(seed)

    def roi(self, predicted_pos, tilt):
        return None

    def locate(self, frame, tilt, predicted_uv=None):
        from ballplate.loop import Sighting
        from ballplate.vision.localize import ball_centre_world, locate_ball

        if frame.truth is None or frame.truth.get("visible", True) is False:
            return Sighting(False, reason="no truth")
        w = ball_centre_world(self.params, np.asarray(frame.truth["tilt"], float),
                              np.asarray(frame.truth["ball_pos"], float))
        uv = self.true_camera.project(w)
        pos = locate_ball(self.camera, uv, np.asarray(tilt, float), self.params,
                          correct_bias=False)
        return Sighting(True, np.asarray(pos, float) + self.rng.normal(0.0, self.sigma, 2))


def run_case(truth: RigParams, belief: RigParams, controller: str, start, target,
             duration: float, seed: int = 0, vision: bool = False, faults: Sequence[str] = (),
             gains: Any = None, camera: Any = None) -> dict[str, Any]:
    """One closed-loop move of a controller designed from ``belief`` on a plant ``truth``.

    The controller, the estimator, the localisation and the board's inner loop are
    built from ``belief`` (with ``gains``, a ``GainOverrides``); the simulated rig is
    ``truth``, its frames stamped with the believed latency
    (:meth:`~ballplate.rig.simulated.SimulatedRig.mismatched`).  ``camera``: the
    localisation camera (default: with vision, the calibration of the simulated
    truth rig; on the fast path, none: the true position plus the estimator's
    assumed noise).

    Returns
    -------
    dict
        ``final_error_mm`` (largest per-axis), ``settling_s`` (NaN: never),
        ``overshoot_pct``, ``ball_lost``, ``off_plate``, ``failure`` ("" if none).

    Examples
    --------
    >>> p = RigParams()
    >>> r = run_case(p.with_values({"camera.latency": 0.05}), p, "pid", (0, 0), (0.05, 0.05), 3.0)
    >>> r["failure"], r["final_error_mm"] < 5.0
    ('', True)
    """
    from ballplate.control.estimate import BallEstimator
    from ballplate.control.reference import Step
    from ballplate.control.registry import GainOverrides, make_controller
    from ballplate.experiments import calibrated_camera, run_failure, step_metrics
    from ballplate.loop import Loop, TruthLocator, VisionLocator
    from ballplate.rig.simulated import SimulatedRig
    from ballplate.vision.camera import Camera

    gains = gains or GainOverrides()
    # frames stamped with the believed latency, as a real camera's are
    rig = SimulatedRig.mismatched(belief, truth, seed=seed, ball_pos=tuple(start),
                                  render=vision, inner_design=gains.inner_design(belief))
    if faults:
        rig.inject_faults(list(faults))
    est = BallEstimator(belief)
    if vision:
        locator: Any = VisionLocator(camera if camera is not None else
                                     calibrated_camera(truth, seed)[0], belief)
    elif camera is not None:
        locator = CameraLocator(Camera.from_params(truth), camera, belief,
                                est.config.meas_sigma, seed + 1)
    else:
        locator = TruthLocator(sigma=est.config.meas_sigma, seed=seed + 1)
    ctl = make_controller(controller, belief, gains)
    loop = Loop(rig, rig, ctl, locator, belief, estimator=est)
    ref = Step(tuple(start), tuple(target), ctl.step_smooth_time)
    try:
        res = loop.run(ref, duration)
    finally:
        rig.level()
        rig.close()
    row = step_metrics(res, start, target, reference=ref)
    reason = run_failure(res, rig.status) or ""
    err = row["error_mm"]
    final = max(err) if all(e is not None and math.isfinite(e) for e in err) else math.inf
    return {"final_error_mm": math.inf if reason else float(final),
            "settling_s": math.nan if row["settling_time_s"] is None else
            float(row["settling_time_s"]),
            "overshoot_pct": float(row["overshoot_pct"]),
            "ball_lost": bool(loop.lost_events > 0 or res.status == "lost"),
            "off_plate": rig.status == "ball_left_plate", "failure": reason}


def run_sample(spec: SweepSpec, belief: RigParams, i: int, gains: Any = None) -> dict[str, Any]:
    """Sample ``i``: draw a truth, run every move, the row (see the module docstring)."""
    values, run_seed, faults = draw_sample(spec, belief, i)
    plant = {k: v for k, v in values.items() if k not in PSEUDO_KEYS}
    truth = belief.with_values(plant, source=f"sweep sample {i}")
    told = {d.key: values[d.key] for d in spec.params if d.told and d.key in plant}
    design = belief.with_values(told, source=f"sweep sample {i}") if told else belief
    camera, how = None, ""
    if "calibration.noise_px" in values:
        camera, how = noisy_camera(truth, values["calibration.noise_px"], run_seed), "clicks"
        if spec.calibration == "markers":
            from ballplate.control.registry import GainOverrides

            camera, how = marker_camera(truth, design, camera, run_seed,
                                        (gains or GainOverrides()).inner_design(design))
    runs = [run_case(truth, design, spec.controller, s, t, spec.duration, seed=run_seed + j,
                     vision=spec.vision, faults=faults, gains=gains, camera=camera)
            for j, (s, t) in enumerate(spec.moves)]
    errs = [r["final_error_mm"] for r in runs]
    settle = [r["settling_s"] for r in runs]
    row: dict[str, Any] = {"sample": i, "seed": run_seed}
    for k, v in values.items():
        if isinstance(v, list):
            row[f"{k}[0]"], row[f"{k}[1]"] = v
        else:
            row[k] = v
    row.update(
        faults=";".join(faults),
        final_error_mm=max(errs),
        settling_s=math.nan if any(math.isnan(s) for s in settle) else max(settle),
        overshoot_pct=max(r["overshoot_pct"] for r in runs),
        ball_lost=any(r["ball_lost"] for r in runs),
        off_plate=any(r["off_plate"] for r in runs),
        failure=next((f"move {j + 1}: {r['failure']}" for j, r in enumerate(runs)
                      if r["failure"]), ""),
        worst_move=int(np.argmax(errs)),
        calibration=how,
    )
    return row


# ---- the table on disk -------------------------------------------------------------------------
def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return str(v)


def _parse(v: str) -> Any:
    if v in ("true", "false"):
        return v == "true"
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """The finished rows of a results CSV, by sample; a torn last line (a crash) is skipped."""
    p = Path(path)
    if not p.exists():
        return []
    with p.open(newline="", encoding="utf-8") as f:
        lines = f.read().splitlines()
    if not lines:
        return []
    header = next(csv.reader([lines[0]]))
    rows = {}
    for rec in csv.reader(lines[1:]):
        if len(rec) != len(header):
            continue
        row = {k: _parse(v) for k, v in zip(header, rec, strict=True)}
        if isinstance(row.get("sample"), int):
            rows[row["sample"]] = row
    return [rows[k] for k in sorted(rows)]


class _Writer:
    """Appends rows to the results CSV as they come, flushed line by line."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        new = not path.exists() or path.stat().st_size == 0
        if not new:  # a torn last line: cut it so the next row starts on its own line
            data = path.read_bytes()
            if not data.endswith(b"\n"):
                path.write_bytes(data[:data.rfind(b"\n") + 1])
        self.f = path.open("a", newline="", encoding="utf-8")
        self.w = csv.writer(self.f, lineterminator="\n")
        self.columns = columns
        if new:
            self.w.writerow(columns)
            self.f.flush()

    def write(self, row: dict[str, Any]) -> None:
        self.w.writerow([_cell(row[c]) for c in self.columns])
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


def columns(spec: SweepSpec, belief: RigParams) -> list[str]:
    """The table's columns, in order."""
    values, _, _ = draw_sample(spec, belief, 0)
    drawn = [c for k, v in values.items()
             for c in ((f"{k}[0]", f"{k}[1]") if isinstance(v, list) else (k,))]
    return ["sample", "seed", *drawn, "faults", *METRICS, "ball_lost", "off_plate", "failure",
            "worst_move", "calibration"]


# ---- engines -----------------------------------------------------------------------------------
engines = sweep_engines
"""Where the samples run (``ballplate.registry.sweep_engines``)."""


@dataclass(frozen=True)
class _Job:
    spec: SweepSpec
    belief: RigParams
    gains: Any = None

    def __call__(self, i: int) -> dict[str, Any]:
        return run_sample(self.spec, self.belief, i, self.gains)


def _run_local(job: Callable[[int], dict], indices: Sequence[int], workers: int):
    """In this process (one worker) or a spawn-safe process pool (``concurrent.futures``)."""
    if workers <= 1:
        for i in indices:
            yield job(i)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(job, i) for i in indices]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _run_dask(job: Callable[[int], dict], indices: Sequence[int], workers: int,
              address: str | None = None):
    """On a dask.distributed cluster: ``address`` (or ``$BALLPLATE_DASK_SCHEDULER``), else a
    LocalCluster of ``workers`` processes started for the sweep."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UserError("--engine dask needs dask.distributed: pip install "
                        "'ballplate[cluster]'") from None
    address = address or os.environ.get("BALLPLATE_DASK_SCHEDULER")
    cluster = None
    if address is None:
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        address = cluster.scheduler_address
    client = Client(address)
    try:
        futures = client.map(job, list(indices), pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


engines.register("local", "ballplate.sweep:_run_local",
                 description="this process, or a local process pool (--workers N)")
engines.register("dask", "ballplate.sweep:_run_dask",
                 description="a dask.distributed cluster ($BALLPLATE_DASK_SCHEDULER, or a "
                             "local one of --workers processes)")


@dataclass
class SweepResult:
    """A finished (or stopped) sweep: its rows by sample, and where they are."""

    rows: list[dict[str, Any]]
    folder: Path
    skipped: int = 0

    def worst(self, metric: str, n: int = 5) -> list[dict[str, Any]]:
        """The ``n`` rows worst by ``metric`` (NaN and inf first: never settled, failed)."""
        def key(r):
            v = r[metric]
            return math.inf if not isinstance(v, int | float) or math.isnan(v) else v
        return sorted(self.rows, key=key, reverse=True)[:n]

    def summary(self) -> dict[str, Any]:
        """Worst and median of each metric, counts of lost balls and failures."""
        out: dict[str, Any] = {"samples": len(self.rows)}
        for m in METRICS:
            v = np.array([r[m] for r in self.rows], float)
            v = np.where(np.isnan(v), np.inf, v)  # never settled counts as the worst
            out[m] = {"worst": float(v.max()) if len(v) else None,
                      "median": float(np.median(v)) if len(v) else None}
        out["ball_lost"] = sum(bool(r["ball_lost"]) for r in self.rows)
        out["failures"] = sum(bool(r["failure"]) for r in self.rows)
        return out


def run_sweep(spec: SweepSpec, folder: str | Path, belief: RigParams | None = None,
              workers: int = 1, engine: str = "local", gains: Any = None,
              progress: Callable[[int], None] | None = None) -> SweepResult:
    """Run (or resume) a sweep into ``folder``: rows appended to ``results.csv`` as they finish.

    A folder that holds part of the same sweep (``sweep.json``: the same spec and
    belief; the number of samples may grow) resumes it: finished samples are not run
    again.

    Raises
    ------
    SweepSpecError
        The folder holds a different sweep.

    Examples
    --------
    >>> import tempfile
    >>> s = spec_from_dict({"sweep": {"samples": 2, "duration_s": 2.0,
    ...                               "moves": [[0, 0, 30, 0]], "controller": "pid"},
    ...                     "params": {"camera.latency": {"uniform": [0.02, 0.05]}}})
    >>> with tempfile.TemporaryDirectory() as d:
    ...     r = run_sweep(s, d)
    ...     again = run_sweep(s, d)          # resumed: nothing left to run
    >>> len(r.rows), again.skipped, again.rows == r.rows
    (2, 2, True)
    """
    belief = belief or RigParams()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    same = {k: v for k, v in spec.to_json().items() if k != "samples"}  # more samples: go on
    meta = {"spec": same, "belief": belief.to_dict(),
            "gains": gains.to_dict() if gains is not None else {}}
    meta = json.loads(json.dumps(meta))
    mpath = folder / SPEC_JSON
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old != meta:
            raise SweepSpecError(f"{folder}: holds another sweep ({SPEC_JSON} differs); "
                                 "choose another --out")
    else:
        mpath.write_text(json.dumps(meta, indent=2) + "\n")
    table = folder / RESULTS_CSV
    done = {r["sample"]: r for r in read_table(table)}
    todo = [i for i in range(spec.samples) if i not in done]
    if progress is not None and done:
        progress(len(done))
    writer = _Writer(table, columns(spec, belief))
    run = engines.load(engine)
    try:
        for row in run(_Job(spec, belief, gains), todo, workers):
            writer.write(row)
            done[row["sample"]] = _reread(row)
            if progress is not None:
                progress(1)
    finally:
        writer.close()
    rows = [done[k] for k in sorted(done)]
    return SweepResult(rows, folder, skipped=spec.samples - len(todo))


def _reread(row: dict[str, Any]) -> dict[str, Any]:
    """A row as it reads back from the CSV (so fresh and resumed tables compare equal)."""
    return {k: _parse(_cell(v)) for k, v in row.items()}


def write_parquet(result: SweepResult) -> Path | None:
    """``results.parquet`` beside the CSV when pyarrow is installed (else None)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    path = result.folder / "results.parquet"
    cols = list(result.rows[0]) if result.rows else []
    pq.write_table(pa.table({c: [r[c] for r in result.rows] for c in cols}), path)
    return path


# ---- plots and sensitivities -------------------------------------------------------------------
def sensitivities(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Spearman rank correlation of every drawn column with every metric (NaN if constant).

    Never-settled runs count as the longest settling time.
    """
    from scipy.stats import spearmanr

    if len(rows) < 3:
        return {}
    skip = {"sample", "seed", "faults", *METRICS, "ball_lost", "off_plate", "failure",
            "worst_move", "calibration"}
    drawn = [c for c in rows[0] if c not in skip]
    out: dict[str, dict[str, float]] = {}
    for c in drawn:
        x = np.array([r[c] for r in rows], float)
        out[c] = {}
        for m in METRICS:
            y = np.array([r[m] for r in rows], float)
            y = np.where(np.isnan(y), np.inf, y)
            y = np.where(np.isinf(y), np.nanmax(np.where(np.isinf(y), np.nan, y)) + 1.0
                         if np.any(np.isfinite(y)) else 0.0, y)
            if np.ptp(x) == 0 or np.ptp(y) == 0:
                out[c][m] = math.nan
            else:
                out[c][m] = float(spearmanr(x, y).statistic)
    return out


def write_plots(result: SweepResult) -> list[Path]:
    """``histograms.png``, ``worst.png`` and ``sensitivity.png`` in the sweep's folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, folder, paths = result.rows, result.folder, []
    if not rows:
        return paths
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.2))
    for ax, m in zip(axes, METRICS, strict=True):
        v = np.array([r[m] for r in rows], float)
        v = v[np.isfinite(v)]
        ax.hist(v, bins=min(30, max(5, len(v) // 4)), color="tab:blue")
        ax.set_xlabel(m)
        ax.set_ylabel("samples")
    fig.suptitle(f"{len(rows)} samples")
    fig.tight_layout()
    paths.append(folder / "histograms.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    worst = result.worst("final_error_mm", 10)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.bar([str(r["sample"]) for r in worst], [min(r["final_error_mm"], 1e3) for r in worst],
           color=["tab:red" if r["failure"] else "tab:blue" for r in worst])
    ax.set_xlabel("sample (red: failed)")
    ax.set_ylabel("final error, mm")
    ax.set_title("worst samples by final error")
    fig.tight_layout()
    paths.append(folder / "worst.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    sens = sensitivities(rows)
    if sens:
        names = list(sens)
        mat = np.array([[sens[n][m] for m in METRICS] for n in names])
        fig, ax = plt.subplots(figsize=(6, 0.45 * len(names) + 1.5))
        im = ax.imshow(mat, cmap="coolwarm", vmin=-1, vmax=1, aspect="auto")
        ax.set_xticks(range(len(METRICS)), METRICS, rotation=20)
        ax.set_yticks(range(len(names)), names)
        for (a, b), v in np.ndenumerate(mat):
            ax.text(b, a, "" if math.isnan(v) else f"{v:.2f}", ha="center", va="center")
        fig.colorbar(im, ax=ax, label="Spearman rank correlation")
        fig.tight_layout()
        paths.append(folder / "sensitivity.png")
        fig.savefig(paths[-1], dpi=90)
        plt.close(fig)
    return paths


__all__ = [
    "METRICS",
    "PSEUDO_KEYS",
    "CameraLocator",
    "Distribution",
    "FaultDraw",
    "SweepResult",
    "SweepSpec",
    "SweepSpecError",
    "draw_sample",
    "engines",
    "load_spec",
    "marker_camera",
    "noisy_camera",
    "read_table",
    "run_case",
    "run_sample",
    "run_sweep",
    "sensitivities",
    "spec_from_dict",
    "write_parquet",
    "write_plots",
]
