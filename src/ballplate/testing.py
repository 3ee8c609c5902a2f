"""Conformance checkers for backends, controllers, estimators and recorders.

In the manner of Gymnasium's ``utils.env_checker.check_env``: each checker
exercises an object through its interface (``ballplate.interfaces``) and raises
:class:`~ballplate.errors.ConformanceError` with a one-line message naming the
rule that failed, e.g.::

    check_frame_source(MyCamera): capture times increase: frame 3 captured at 0.04 s,
    not after frame 2 (0.04 s)

What they verify:

* :func:`check_frame_source`: declared capabilities are known names and come
  with their attributes; frames are :class:`~ballplate.interfaces.Frame` with a
  2-D uint8 image, finite capture times in s that increase, indices that
  increase, delivery at or after capture and less than 1 s later, a pixel
  origin; ``roi`` returns exactly the patch asked for at its origin;
  ``truth`` carries the ball position (m) and tilt (rad), finite and on a
  plausible scale; ``status`` is ``"ok"`` while frames come; ``eof`` is False
  while frames come and, once the source ends, True with ``read() -> None``;
  a second source built the same way (same seed) gives the same frames;
  ``close()`` twice is harmless.
* :func:`check_actuator`: capabilities as above; ``measured_tilt()`` is (2,)
  finite rad; ``command_tilt`` and ``level`` work; ``settle_level`` levels the
  plate within 2 s and says so; ``heartbeat``, ``keepalive``, ``stats`` (JSON),
  ``warnings`` (one-line strings), ``status`` work; the same seed gives the
  same readings; ``close()`` twice is harmless.
* :func:`check_controller`: ``name``, ``step_smooth_time`` >= 0 s; outputs are
  (2,) finite rad within 30 degrees; level at rest on the reference; eq. 4
  signs (ball beyond the reference in +x -> beta < 0, in +y -> alpha > 0);
  finite while coasting; ``reset()`` restores the initial state; a second
  controller built the same way gives the same outputs.
* :func:`check_estimator`: estimates of a ball moving at constant velocity
  converge to it (m, m/s), status ``tracking`` then ``coasting``/``lost`` when
  the ball is unseen, ``tilt_at`` gives back the recorded tilt, ``predict``
  shapes, ``reset()`` gives the same estimates again.
* :func:`check_recorder`: rows are written and read back, ``close(summary)``
  twice is harmless.

Examples
--------
>>> from ballplate.model.params import RigParams
>>> from ballplate.control.registry import make_controller
>>> from ballplate.testing import check_controller
>>> P = RigParams()
>>> check_controller(make_controller("pid", P), P, again=lambda: make_controller("pid", P))
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ballplate.errors import ConformanceError
from ballplate.interfaces import (
    ACTUATOR_CAPABILITIES,
    CAP_EOF,
    CAP_HEARTBEAT,
    CAP_KEEPALIVE,
    CAP_ROI,
    CAP_SETTLE_LEVEL,
    CAP_STATS,
    CAP_STATUS,
    CAP_TRUTH,
    CAP_WARNINGS,
    CAPABILITIES,
    CAPABILITY_PROTOCOLS,
    SOURCE_CAPABILITIES,
    Actuator,
    Controller,
    Estimator,
    Frame,
    FrameSource,
    Recorder,
    capabilities,
)

MAX_TILT = math.radians(30.0)
"""Largest plausible tilt, rad: a value above it is taken for degrees (the rig file's limit)."""
MAX_LATENCY = 1.0
"""Largest plausible capture-to-delivery latency, s: above it is taken for milliseconds."""
MAX_POSITION = 1.0
"""Largest plausible ball coordinate, m: above it is taken for millimetres."""


class _Rules:
    """Names the checker and the object in every failure."""

    def __init__(self, check: str, obj: Any) -> None:
        self.prefix = f"{check}({type(obj).__name__})"

    def fail(self, rule: str, detail: str) -> ConformanceError:
        return ConformanceError(f"{self.prefix}: {rule}: {detail}")

    def require(self, ok: Any, rule: str, detail: str) -> None:
        if not ok:
            raise self.fail(rule, detail)

    @contextlib.contextmanager
    def rule(self, rule: str) -> Iterator[None]:
        """Any exception inside (but a ConformanceError) fails ``rule``."""
        try:
            yield
        except ConformanceError:
            raise
        except Exception as exc:  # noqa: BLE001 - reported as the rule that failed
            text = str(exc).strip().splitlines()
            raise self.fail(rule, f"raised {type(exc).__name__}"
                                  + (f": {text[0]}" if text else "")) from exc


def _pair(rules: _Rules, rule: str, value: Any, limit: float, unit: str) -> np.ndarray:
    with rules.rule(rule):
        arr = np.asarray(value, dtype=float)
    rules.require(arr.shape == (2,), rule, f"expected shape (2,), got {arr.shape}")
    rules.require(np.all(np.isfinite(arr)), rule, f"not finite: {arr.tolist()}")
    rules.require(np.all(np.abs(arr) <= limit), rule,
                  f"{arr.tolist()} beyond {limit:g} {unit}: SI units expected")
    return arr


def _declared(rules: _Rules, obj: Any, role: frozenset[str], role_name: str) -> frozenset[str]:
    rule = "capabilities declared"
    try:
        caps = capabilities(obj)
    except ConformanceError as exc:
        raise rules.fail(rule, str(exc)) from None
    unknown = caps - CAPABILITIES
    rules.require(not unknown, rule, f"unknown names {sorted(unknown)} "
                                     f"(known: {', '.join(sorted(CAPABILITIES))})")
    rules.require(caps & role or not caps, rule,
                  f"none of {sorted(caps)} is a {role_name} capability")
    for cap in sorted(caps):
        proto = CAPABILITY_PROTOCOLS.get(cap)
        rules.require(proto is None or isinstance(obj, proto), "declared capabilities exist",
                      f"declares '{cap}' but has no {proto.__name__ if proto else ''} attributes")
    return caps


def _close_twice(rules: _Rules, obj: Any) -> None:
    for k in (1, 2):
        with rules.rule(f"close() is idempotent (call {k})"):
            obj.close()


# ==== frame sources ==========================================================================
def check_frame_source(source: FrameSource, *, frames: int = 5, max_reads: int | None = None,
                       again: Callable[[], FrameSource] | None = None,
                       drain: int = 10_000) -> None:
    """Check a frame source against :class:`~ballplate.interfaces.FrameSource`.

    Parameters
    ----------
    source : FrameSource
        Freshly opened; it is read and closed.
    frames : int
        Frames to read (fewer if the source ends first; at least one must come).
    max_reads : int, optional
        Reads allowed for them (a read may return None: no frame came);
        default ``20 * frames``.
    again : callable, optional
        Builds a second source the same way (same seed, same file): its frames
        must equal the first's (images, indices, origins, truth).
    drain : int
        With ``eof``: frames read at most to reach the end of the source.

    Raises
    ------
    ConformanceError
        Naming the rule that failed.
    """
    rules = _Rules("check_frame_source", source)
    rules.require(isinstance(source, FrameSource), "FrameSource interface",
                  "needs capabilities, read(roi) and close()")
    caps = _declared(rules, source, SOURCE_CAPABILITIES, "frame source")
    requests = _read_frames(rules, source, caps, frames, max_reads or 20 * frames)
    if again is not None:
        with rules.rule("same seed, same frames (building the second source)"):
            other = again()
        try:
            for k, (roi, first) in enumerate(requests):
                second = None
                for _ in range(max_reads or 20 * frames):
                    with rules.rule("same seed, same frames (read)"):
                        second = other.read(roi)
                    if second is not None:
                        break
                rules.require(second is not None, "same seed, same frames",
                              f"the second source gave no frame {k + 1}")
                _same_frame(rules, k, first, second)
        finally:
            with rules.rule("close() is idempotent"):
                other.close()
    if CAP_EOF in caps:
        _check_eof(rules, source, drain)
    _close_twice(rules, source)


def _read(rules: _Rules, source: Any, roi: Any, caps: frozenset[str],
          max_reads: int) -> Frame | None:
    for _ in range(max_reads):
        with rules.rule("read() returns a Frame or None"):
            frame = source.read(roi)
        if frame is not None:
            return frame
        if CAP_EOF in caps and source.eof:
            return None
        if CAP_STATUS in caps and source.status != "ok":
            return None
    return None


def _read_frames(rules: _Rules, source: Any, caps: frozenset[str], frames: int,
                 max_reads: int) -> list[tuple[Any, Frame]]:
    out: list[tuple[Any, Frame]] = []
    prev: Frame | None = None
    for k in range(frames + (1 if CAP_ROI in caps else 0)):
        roi = None
        if k == frames and prev is not None and prev.image.size:  # the ROI request comes last
            H, W = prev.image.shape
            w, h = max(1, min(32, W // 2)), max(1, min(24, H // 2))
            roi = ((W - w) // 2 + prev.origin[0], (H - h) // 2 + prev.origin[1], w, h)
        elif k == frames:
            break
        frame = _read(rules, source, roi, caps, max_reads)
        if frame is None:
            rules.require(out, "delivers frames", f"no frame in {max_reads} reads")
            break
        _check_frame(rules, frame, prev, caps)
        if CAP_STATUS in caps:
            with rules.rule("status is 'ok' while frames come"):
                st = source.status
            rules.require(st == "ok", "status is 'ok' while frames come", f"got {st!r}")
        if CAP_EOF in caps:
            with rules.rule("eof is False while frames come"):
                eof = source.eof
            rules.require(eof is False or eof is np.False_, "eof is False while frames come",
                          f"got {eof!r}")
        if roi is not None:
            want = (roi[3], roi[2])
            rules.require(frame.image.shape == want and tuple(frame.origin) == roi[:2], "roi",
                          f"asked for {roi} (u0, v0, w, h), got an image of shape "
                          f"{frame.image.shape} at origin {tuple(frame.origin)}")
        out.append((roi, frame))
        prev = frame
    return out


def _check_frame(rules: _Rules, f: Any, prev: Frame | None, caps: frozenset[str]) -> None:
    rules.require(isinstance(f, Frame), "read() returns a Frame or None",
                  f"got {type(f).__name__}")
    img = f.image
    rules.require(isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 2,
                  "image is 2-D uint8 grey",
                  f"got {getattr(img, 'dtype', type(img).__name__)} of shape "
                  f"{getattr(img, 'shape', '?')}")
    rules.require(isinstance(f.index, int | np.integer), "index is an int",
                  f"got {f.index!r}")
    rules.require(isinstance(f.t_capture, float | int | np.floating) and math.isfinite(f.t_capture),
                  "capture time is a finite number of s", f"got {f.t_capture!r}")
    rules.require(len(f.origin) == 2 and all(isinstance(v, int | np.integer) and v >= 0
                                             for v in f.origin),
                  "origin is two pixel offsets >= 0", f"got {f.origin!r}")
    if math.isfinite(f.t_delivery):
        lat = f.t_delivery - f.t_capture
        rules.require(0.0 <= lat < MAX_LATENCY, "delivery after capture, within 1 s",
                      f"frame {f.index}: delivered {lat:g} s after capture (SI: s)")
    if prev is not None:
        rules.require(f.index > prev.index, "indices increase",
                      f"frame {f.index} after frame {prev.index}")
        rules.require(f.t_capture > prev.t_capture, "capture times increase",
                      f"frame {f.index} captured at {f.t_capture:g} s, not after frame "
                      f"{prev.index} ({prev.t_capture:g} s)")
    if CAP_TRUTH in caps:
        rules.require(isinstance(f.truth, dict) and "ball_pos" in f.truth and "tilt" in f.truth,
                      "truth", f"frame {f.index}: declared 'truth' but its truth is "
                               f"{type(f.truth).__name__} without ball_pos and tilt")
        _pair(rules, "truth ball_pos in m", f.truth["ball_pos"], MAX_POSITION, "m")
        _pair(rules, "truth tilt in rad", f.truth["tilt"], MAX_TILT, "rad")


def _same_frame(rules: _Rules, k: int, a: Frame, b: Frame) -> None:
    rule = "same seed, same frames"
    rules.require(a.index == b.index and tuple(a.origin) == tuple(b.origin), rule,
                  f"frame {k + 1}: index/origin {a.index}/{a.origin} vs {b.index}/{b.origin}")
    rules.require(a.image.shape == b.image.shape and np.array_equal(a.image, b.image), rule,
                  f"frame {k + 1}: the images differ")
    ta, tb = a.truth or {}, b.truth or {}
    rules.require(set(ta) == set(tb), rule, f"frame {k + 1}: truth keys differ")
    for key in ta:
        rules.require(np.array_equal(np.asarray(ta[key]), np.asarray(tb[key])), rule,
                      f"frame {k + 1}: truth '{key}' differs")


def _check_eof(rules: _Rules, source: Any, drain: int) -> None:
    for _ in range(drain):
        with rules.rule("eof"):
            source.read()
            ended = source.eof
        rules.require(isinstance(ended, bool | np.bool_), "eof", f"eof is {ended!r}, not a bool")
        if ended:  # set with the last frame or with the first read that found none
            for _ in range(2):
                with rules.rule("eof"):
                    after = source.read()
                rules.require(after is None, "eof", "read() gave a frame after the end")
                rules.require(source.eof, "eof", "eof went back to False")
            return
    # a long source: the end was not reached within `drain` frames, nothing more to check


# ==== actuators ==============================================================================
def check_actuator(actuator: Actuator, *, wait: Callable[[float], Any] | None = None,
                   again: Callable[[], Actuator] | None = None,
                   settle_timeout: float = 2.0, tol: float = 2e-3) -> None:
    """Check an actuator against :class:`~ballplate.interfaces.Actuator`.

    Parameters
    ----------
    actuator : Actuator
        Freshly opened; it is commanded, levelled and closed.
    wait : callable, optional
        ``wait(dt)`` lets ``dt`` s of its rig clock pass (``time.sleep`` by
        default; the emulator's ``advance`` for a lock-step board).
    again : callable, optional
        Builds a second actuator the same way (same seed): the same commands
        must give the same readings.
    settle_timeout, tol : float
        ``settle_level`` must read level within ``tol`` rad in ``settle_timeout`` s.

    Raises
    ------
    ConformanceError
        Naming the rule that failed.
    """
    rules = _Rules("check_actuator", actuator)
    rules.require(isinstance(actuator, Actuator), "Actuator interface",
                  "needs capabilities, command_tilt, measured_tilt, level and close()")
    caps = _declared(rules, actuator, ACTUATOR_CAPABILITIES, "actuator")
    wait = wait or time.sleep
    readings = _exercise_actuator(rules, actuator, caps, wait, settle_timeout, tol)
    if CAP_HEARTBEAT in caps:
        with rules.rule("heartbeat"):
            actuator.heartbeat()
    if CAP_KEEPALIVE in caps:
        with rules.rule("keepalive"), actuator.keepalive():
            pass
    if CAP_STATS in caps:
        with rules.rule("stats() is a JSON-serialisable dict"):
            stats = actuator.stats()
            json.dumps(stats)
        rules.require(isinstance(stats, dict), "stats() is a JSON-serialisable dict",
                      f"got {type(stats).__name__}")
    if CAP_WARNINGS in caps:
        w = actuator.warnings
        rules.require(isinstance(w, list) and all(isinstance(x, str) and "\n" not in x for x in w),
                      "warnings", f"warnings must be a list of one-line strings, got {w!r}")
    if CAP_STATUS in caps:
        rules.require(isinstance(actuator.status, str), "status",
                      f"status is {actuator.status!r}, not a str")
    if again is not None:
        with rules.rule("same seed, same readings (building the second actuator)"):
            other = again()
        try:
            second = _exercise_actuator(rules, other, capabilities(other), wait,
                                        settle_timeout, tol)
        finally:
            with rules.rule("close() is idempotent"):
                other.close()
        rules.require(len(readings) == len(second) and all(
            np.array_equal(a, b) for a, b in zip(readings, second, strict=False)),
            "same seed, same readings",
            f"measured tilts {np.asarray(readings).tolist()} vs {np.asarray(second).tolist()}")
    _close_twice(rules, actuator)


def _exercise_actuator(rules: _Rules, act: Any, caps: frozenset[str], wait: Any,
                       settle_timeout: float, tol: float) -> list[np.ndarray]:
    readings = [_pair(rules, "measured_tilt() is (2,) finite rad", act.measured_tilt(),
                      MAX_TILT, "rad")]
    for cmd in ((0.01, -0.005), (0.0, 0.0), (-0.005, 0.01)):
        with rules.rule("command_tilt accepts (alpha, beta) in rad"):
            out = act.command_tilt(np.array(cmd))
        rules.require(out is None, "command_tilt accepts (alpha, beta) in rad",
                      f"returned {out!r}, expected None")
        readings.append(_pair(rules, "measured_tilt() is (2,) finite rad", act.measured_tilt(),
                              MAX_TILT, "rad"))
    with rules.rule("level()"):
        act.level()
    if CAP_SETTLE_LEVEL in caps:
        with rules.rule("settle_level"):
            ok = act.settle_level(timeout=settle_timeout, tol=tol, wait=wait)
        rules.require(isinstance(ok, bool | np.bool_), "settle_level",
                      f"returned {ok!r}, expected a bool")
        rules.require(ok, "settle_level levels the plate",
                      f"not level within {settle_timeout:g} s")
        tilt = _pair(rules, "measured_tilt() is (2,) finite rad", act.measured_tilt(),
                     MAX_TILT, "rad")
        rules.require(np.max(np.abs(tilt)) < tol, "settle_level levels the plate",
                      f"returned True but reads {tilt.tolist()} rad")
        readings.append(tilt)
    return readings


# ==== controllers ============================================================================
def _estimate(params: Any, pos: Any, vel: Any = (0.0, 0.0), tilt: Any = (0.0, 0.0),
              t: float = 0.0, fresh: bool = True) -> Any:
    from ballplate.control.design import tilt_to_axis
    from ballplate.control.estimate import Estimate
    from ballplate.model.linear import estimator_model

    pos, vel, tilt = (np.asarray(v, float) for v in (pos, vel, tilt))
    u = np.array(tilt_to_axis(tilt))
    return Estimate(t=t, position=pos, velocity=vel, std=np.full(2, 2.5e-4), tilt=tilt,
                    measured=pos.copy() if fresh else np.full(2, np.nan), fresh=fresh,
                    status="tracking" if fresh else "coasting",
                    model_position=pos + estimator_model(params).shift * u,
                    model_velocity=vel)


def _run_controller(rules: _Rules, ctrl: Any, params: Any) -> list[np.ndarray]:
    """A short closed-ish sequence: the ball moves toward a reference, fresh then coasting."""
    from ballplate.control.reference import RefPoint

    dt = params.camera.period
    ref = RefPoint(np.array([0.03, -0.02]), np.zeros(2), np.zeros(2))
    out = []
    tilt = np.zeros(2)
    for k in range(30):
        s = 1.0 - math.exp(-k * dt / 0.5)
        pos = np.array([0.03, -0.02]) * s
        vel = np.array([0.03, -0.02]) * math.exp(-k * dt / 0.5) / 0.5
        fresh = k % 7 != 6  # every seventh frame: no fresh measurement (coasting)
        with rules.rule("update(t, estimate, reference)"):
            u = ctrl.update(k * dt, _estimate(params, pos, vel, tilt, k * dt, fresh), ref)
        tilt = _pair(rules, "output is (alpha, beta), finite, in rad", u, MAX_TILT, "rad")
        rules.require(fresh or np.all(np.isfinite(tilt)), "finite while coasting",
                      f"frame {k}: {tilt.tolist()}")
        out.append(tilt)
    return out


def check_controller(controller: Controller, params: Any, *,
                     again: Callable[[], Controller] | None = None) -> None:
    """Check an outer controller against :class:`~ballplate.interfaces.Controller`.

    Parameters
    ----------
    controller : Controller
    params : RigParams
        The parameters it was built for (camera period, eq. 4 gains).
    again : callable, optional
        Builds a second controller the same way: its outputs must be the same.

    Raises
    ------
    ConformanceError
        Naming the rule that failed.
    """
    from ballplate.control.reference import RefPoint

    rules = _Rules("check_controller", controller)
    rules.require(isinstance(controller, Controller), "Controller interface",
                  "needs name, step_smooth_time, update(t, estimate, reference) and reset()")
    rules.require(isinstance(controller.name, str) and controller.name, "name",
                  f"name is {controller.name!r}, not a non-empty str")
    sst = controller.step_smooth_time
    rules.require(isinstance(sst, float | int) and math.isfinite(sst) and sst >= 0,
                  "step_smooth_time is >= 0 s", f"got {sst!r}")
    with rules.rule("reset()"):
        controller.reset()
    first = _run_controller(rules, controller, params)
    with rules.rule("reset()"):
        controller.reset()
    second = _run_controller(rules, controller, params)
    rules.require(all(np.array_equal(x, y) for x, y in zip(first, second, strict=True)),
                  "reset() restores the initial state",
                  "the same inputs after reset() give other outputs")
    if again is not None:
        with rules.rule("same construction, same outputs (building the second)"):
            other = again()
        third = _run_controller(rules, other, params)
        rules.require(all(np.array_equal(x, y) for x, y in zip(first, third, strict=True)),
                      "same construction, same outputs",
                      "a second controller built the same way gives other outputs")
    zero = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    controller.reset()
    with rules.rule("update(t, estimate, reference)"):
        u = controller.update(0.0, _estimate(params, (0.0, 0.0)), zero)
    rest = _pair(rules, "output is (alpha, beta), finite, in rad", u, MAX_TILT, "rad")
    rules.require(np.max(np.abs(rest)) < 1e-9, "level at rest on the reference",
                  f"ball at rest on the reference gives {rest.tolist()} rad")
    for axis, (pos, want) in enumerate((((0.02, 0.0), "beta < 0"), ((0.0, 0.02), "alpha > 0"))):
        controller.reset()
        with rules.rule("update(t, estimate, reference)"):
            u = controller.update(0.0, _estimate(params, pos), zero)
        a, b = _pair(rules, "output is (alpha, beta), finite, in rad", u, MAX_TILT, "rad")
        ok = (b < 0 and abs(a) < 1e-9) if axis == 0 else (a > 0 and abs(b) < 1e-9)
        rules.require(ok, "eq. 4 signs",
                      f"ball 20 mm beyond the reference in +{'xy'[axis]} must give {want} and "
                      f"nothing on the other axis, got (alpha, beta) = ({a:g}, {b:g}) rad")
    controller.reset()


# ==== estimators =============================================================================
def check_estimator(estimator: Estimator, params: Any) -> None:
    """Check a ball estimator against :class:`~ballplate.interfaces.Estimator`.

    A ball moving at 0.1 m/s along x and -0.05 m/s along y on a level plate,
    seen every camera period with 0.2 mm of seeded noise, for 1 s: the
    estimate must be within 2 mm and 20 mm/s of it; then unseen for 5 s, the
    status must leave ``tracking`` and end ``lost``.

    Raises
    ------
    ConformanceError
        Naming the rule that failed.
    """
    rules = _Rules("check_estimator", estimator)
    rules.require(isinstance(estimator, Estimator), "Estimator interface",
                  "needs reset, record_tilt, tilt_at, update, estimate and predict")
    first = _run_estimator(rules, estimator, params)
    with rules.rule("reset()"):
        estimator.reset()
    second = _run_estimator(rules, estimator, params)
    rules.require(all(np.array_equal(a, b) for a, b in zip(first, second, strict=True)),
                  "reset() restores the initial state",
                  "the same measurements after reset() give other estimates")


def _run_estimator(rules: _Rules, est: Any, params: Any) -> list[np.ndarray]:
    statuses = {"init", "tracking", "coasting", "lost"}
    dt = params.camera.period
    rng = np.random.default_rng(0)
    p0, v = np.array([-0.05, 0.02]), np.array([0.1, -0.05])
    out = []
    n = int(round(1.0 / dt))
    with rules.rule("record_tilt / tilt_at"):
        est.record_tilt(0.0, np.array([0.004, -0.002]))
        back = est.tilt_at(0.0)
    rules.require(np.allclose(back, [0.004, -0.002], atol=1e-12), "tilt_at gives back the "
                  "recorded tilt", f"recorded (0.004, -0.002) rad at t = 0, got {back}")
    for k in range(n + 1):
        t = k * dt
        with rules.rule("record_tilt / update / estimate"):
            est.record_tilt(t, np.zeros(2))
            est.update(t, p0 + v * t + rng.normal(0.0, 2e-4, 2))
            e = est.estimate(t)
        pos = _pair(rules, "estimate position is (2,) finite m", e.position, MAX_POSITION, "m")
        _pair(rules, "estimate velocity is (2,) finite m/s", e.velocity, 10.0, "m/s")
        rules.require(e.status in statuses, "status is known",
                      f"{e.status!r} not in {sorted(statuses)}")
        out.append(pos)
    t_end = n * dt
    truth = p0 + v * t_end
    rules.require(np.max(np.abs(e.position - truth)) < 2e-3, "converges to the ball (m)",
                  f"estimate {e.position.tolist()} m, ball at {truth.tolist()} m")
    rules.require(np.max(np.abs(e.velocity - v)) < 2e-2, "converges to the ball (m/s)",
                  f"velocity {e.velocity.tolist()} m/s, ball at {v.tolist()} m/s")
    rules.require(e.status == "tracking", "status is tracking while seen", f"got {e.status!r}")
    with rules.rule("predict(t)"):
        pred = est.predict(t_end + dt)
    rules.require(len(pred) == 3 and all(np.shape(x) == (2,) for x in pred),
                  "predict(t) gives position, velocity, std (2,) each",
                  f"got shapes {[np.shape(x) for x in pred]}")
    unseen = []
    for k in range(1, int(round(5.0 / dt)) + 1):
        t = t_end + k * dt
        with rules.rule("update with no measurement"):
            est.record_tilt(t, np.zeros(2))
            est.update(t, None)
            e = est.estimate(t)
        _pair(rules, "estimate position is (2,) finite m", e.position, MAX_POSITION * 10, "m")
        unseen.append(e.status)
    rules.require(unseen[0] != "tracking" and unseen[-1] == "lost", "lost when unseen",
                  f"status {unseen[0]!r} after one unseen frame, {unseen[-1]!r} after 5 s")
    return out


# ==== recorders ==============================================================================
def check_recorder(recorder: Recorder, *,
                   load: Callable[[], dict[str, Any]] | None = None) -> None:
    """Check a recorder against :class:`~ballplate.interfaces.Recorder`.

    Writes three rows (finite values and a NaN), closes it with a summary, twice.

    Parameters
    ----------
    recorder : Recorder
    load : callable, optional
        ``load() -> {column: array}`` reads what was written (e.g.
        ``lambda: load_log(rec.path)``): the rows must come back (NaN as NaN).

    Raises
    ------
    ConformanceError
        Naming the rule that failed.
    """
    rules = _Rules("check_recorder", recorder)
    rules.require(isinstance(recorder, Recorder), "Recorder interface",
                  "needs write(row) and close(summary)")
    rows = [{"t_s": 0.02 * k, "x_m": 0.001 * k - 0.0123456789, "found": float(k % 2),
             "x_meas_m": math.nan if k == 1 else 0.01} for k in range(3)]
    for row in rows:
        with rules.rule("write(row)"):
            recorder.write(dict(row))
    for k in (1, 2):
        with rules.rule(f"close(summary) is idempotent (call {k})"):
            recorder.close({"status": "ok"})
    if load is not None:
        with rules.rule("rows read back"):
            back = load()
        for col in rows[0]:
            want = np.array([r[col] for r in rows])
            got = np.asarray(back.get(col, []), float)
            rules.require(got.shape == want.shape and np.allclose(got, want, rtol=1e-12,
                                                                  equal_nan=True),
                          "rows read back", f"column {col}: wrote {want.tolist()}, read "
                                            f"{got.tolist()}")


MISMATCHES = ("hollow", "latency", "motor", "friction", "all")
"""The plants :func:`mismatched_plant` makes, ``"all"`` being every mismatch at once."""


def mismatched_plant(params: Any, kind: str = "all") -> Any:
    """A plant the controller was not designed from: ``params`` with one mismatch (or all).

    ``"hollow"``: a hollow ball (I/(m r^2) = 2/3 instead of 2/5); ``"latency"``: 45 ms
    camera latency instead of 30 ms; ``"motor"``: motor resistance +10 %;
    ``"friction"``: rolling resistance and static friction doubled; ``"all"``: every
    one of them.  The controller, estimator and localisation keep believing ``params``.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> p = RigParams()
    >>> truth = mismatched_plant(p, "latency")
    >>> truth.camera.latency, truth.ball == p.ball   # s
    (0.045, True)
    """
    from dataclasses import replace

    if kind not in MISMATCHES:
        raise ValueError(f"mismatch {kind!r}: one of {', '.join(MISMATCHES)}")
    p = params
    if kind in ("hollow", "all"):
        p = p.replace(ball=replace(p.ball, inertia_ratio=2.0 / 3.0))
    if kind in ("latency", "all"):
        p = p.replace(camera=replace(p.camera, latency=0.045))
    if kind in ("motor", "all"):
        p = p.replace(motor=replace(p.motor, resistance=p.motor.resistance * 1.1))
    if kind in ("friction", "all"):
        im = p.imperfections
        p = p.replace(imperfections=replace(im, rolling_resistance=2 * im.rolling_resistance,
                                            static_tilt=2 * im.static_tilt))
    return p


__all__ = [
    "MISMATCHES",
    "check_actuator",
    "check_controller",
    "check_estimator",
    "check_frame_source",
    "check_recorder",
    "mismatched_plant",
]
