"""System identification on a rig, simulated or real: what the rig really is.

``identify(source, actuator, belief)`` runs an identification experiment
through the :class:`~ballplate.interfaces.FrameSource` and
:class:`~ballplate.interfaces.Actuator` interfaces, inside the closed loop
(:class:`ballplate.loop.Loop`, the same safety limits, ball tracking and
ball-lost handling as any run), and fits the parameters the rig file's
``[model]`` section can adopt.  ``belief`` is what the program believes
(the rig file's parameters); the rig may differ from it in anything.

The experiment, in order (docs/identify.md):

1. **Hold**: the default controller brings the ball to the plate centre.
2. **Inner loop, each axis** (``excite``): with the ball free near the
   centre, tilt steps of +-``step_tilt`` and a chirp (``chirp_f0`` to
   ``chirp_f1`` Hz) on one axis through the board's tilt commands; the
   encoders are sampled at every frame.  The board's inner loop runs known
   gains (``inner_design``), so the data are fitted by replaying the very
   commands on the project's plant model (:class:`ballplate.model.sim.Plant`
   under :class:`ballplate.rig.firmware.Firmware`) with the unknowns free:
   ``motor.inertia`` (hence the servo's time constant, reported per axis as
   the derived ``motor.time_constant``), ``imperfections.motor_gain_error``
   of that axis, ``imperfections.motor_dead_zone`` and
   ``imperfections.backlash`` (output-error least squares,
   :func:`ballplate.model.identify.fit_least_squares`).
3. **Camera latency**: during the same excitation every frame is read whole
   and the plate's nine markers are found
   (:func:`ballplate.vision.targets.find_targets`); their image positions are
   a linear image of the plate tilt at capture, the encoders give the tilt
   at delivery: the delay between the two is the latency, its spread the
   jitter (:func:`ballplate.model.identify.fit_delay`), against the encoder
   readings corrected between them by the fitted inner-loop model
   (:func:`dense_reference`).  Only delivery times are used (a camera's
   capture stamps are not trusted).
4. **Roll tests, each axis**: under closed-loop supervision the ball is held
   at ``-roll_start`` on the axis, the plate is tilted by ``u`` (with a small
   dither, ``roll_dither``, so that its encoder's quantisation averages out) and the ball
   rolls freely across; past ``0.3 roll_start`` the controller catches it and
   holds it there, and the next roll goes back.  Two tilts, both directions.
   The ball's measured positions against the double integral of the
   measured encoder tilt give eq. 4's gain ``g / (1 + I/(m r^2))`` (hence
   ``ball.inertia_ratio``), the level offset of each axis and the rolling
   resistance (:func:`ballplate.model.identify.fit_roll_traces`).

A ball that is lost, leaves the plate or cannot be held stops the
experiment with :class:`IdentifyFailure` (one line).

Examples
--------
>>> from ballplate import RigParams
>>> belief = RigParams()
>>> truth = belief.with_values(DEFAULT_TRUTH, source="DEFAULT_TRUTH")
>>> truth.camera.latency, belief.camera.latency   # s: the rig is not what the file says
(0.045, 0.03)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballplate.errors import RuntimeFailure
from ballplate.model.identify import (
    Estimate,
    LeastSquaresFit,
    fit_delay,
    fit_least_squares,
    fit_quadratic,
    fit_roll_traces,
    frame_period,
    inertia_ratio,
    on_frame_clock,
)

DEFAULT_TRUTH: dict[str, Any] = {
    "camera.latency": 0.045,
    "camera.latency_jitter": 0.002,
    "motor.inertia": 2.6e-3,
    "imperfections.motor_gain_error": [0.06, -0.04],
    "imperfections.level_offset": [2.5e-3, -1.5e-3],
    "imperfections.rolling_resistance": 2.5e-3,
    "ball.inertia_ratio": 0.5,
}
"""The hidden truth of ``ballplate identify`` without ``--rig``: the built-in simulator
differs from the default parameters (the belief) by these (assumption: a demonstration
rig, 15 ms more latency, 2 ms jitter, a heavier motor, 6 % and -4 % amplifier gains, a
level offset, rougher plate, a ball between solid and hollow)."""

ADOPTABLE = ("camera.latency", "camera.latency_jitter", "motor.inertia",
             "imperfections.motor_gain_error", "imperfections.motor_dead_zone",
             "imperfections.backlash", "imperfections.level_offset", "ball.inertia_ratio",
             "imperfections.rolling_resistance", "imperfections.static_tilt")
"""Keys the identification may report that are parameters (``[model]`` can adopt them)."""

DERIVED = {"motor.time_constant": "servo time constant per axis, s: J / k_b of "
                                  "ballplate.model.linear.servo_model (derived from "
                                  "motor.inertia; not a parameter, not adoptable)"}
"""Derived keys the identification reports, and what they are."""


MODEL_ERROR: dict[str, float] = {
    "motor.inertia": 0.011,  # 1.1 % of each axis's inertia (fits' coverage 80 % -> 93 %)
    "imperfections.motor_gain_error": 0.026,  # coverage 62 % -> 93 %
    "imperfections.motor_dead_zone": 0.054,  # V, coverage 50 % -> 95 %
    "imperfections.backlash": 5.7e-4,  # rad, coverage 45 % -> 100 %
    "camera.latency": 0.0,  # s: the fits' intervals held all 20 (mean (e/s)^2 = 0.92)
}
"""Model errors the fits' own intervals leave out, as standard deviations added in
quadrature to their half-widths (inertia relative per axis, gain 1 per axis, dead zone V,
backlash rad, latency s).  Calibrated by ``bench/calibrate_identify.py`` on 20 rigs of
:func:`random_truth` seeds 100-119 (identified with ``model_error={}``; each size the one
that makes the squared errors over the fits' variances plus it average one), and checked on
the other rigs of ``bench/bench_identify.py`` (seeds 0-19): docs/identify.md."""


class IdentifyFailure(RuntimeFailure):
    """The experiment stopped: ball lost, off the plate, not held (one line)."""


@dataclass(frozen=True)
class IdentifyConfig:
    """The experiment's amplitudes and durations (SI).

    Attributes
    ----------
    step_tilt : float
        Tilt steps of the inner-loop test, rad (assumption: 30 mrad: the volts well
        above the dead zone, 2 cm of ball drift).
    step_time : float
        Duration of each step, s.
    chirp_amplitude : float
        Chirp amplitude (a cosine chirp), rad.
    chirp_f0, chirp_f1 : float
        Chirp start and end frequencies, Hz (the end below the 25 Hz of a 50 fps camera).
    chirp_time : float
        Chirp duration, s.
    roll_tilts : tuple of float
        Tilts of the roll tests, rad (each rolled both ways, on each axis).
    roll_start : float
        The rolls go from ``-roll_start`` to ``+roll_start`` on the axis, m.
    roll_settle : float
        Time after the tilt step before the roll is measured, s (the plate settles).
    roll_dither : float
        Amplitude of a sine added to a roll's tilt, rad (assumption: 3 mrad, eight
        encoder counts: a held plate stops within a count of its encoder reading, up to
        half a count off for a whole roll, 0.6 % of a 30 mrad tilt and about 2 % of the
        inertia ratio; a plate that keeps moving crosses the counts and its quantisation
        error averages out: the mean true tilt less the mean reading, worst over 48 holds
        of 12 rigs, 0.14 -> 0.046 mrad, RMS 0.047 -> 0.016 mrad, on the plant alone).
    roll_dither_hz : float
        Its frequency, Hz (assumption: 4.3 Hz, three cycles or more in a roll's window,
        well inside the inner loop's bandwidth, and no small ratio to the 50 fps at
        which the encoders are read: at 4 Hz the readings repeat every 2 cycles and their
        quantisation error averages less, 1.2 % against 0.4 % of the inertia ratio on
        synthetic rolls, tests/model/test_identify_fits.py).
    hold_tol : float
        The ball is held once within this distance of the hold point, m ...
    hold_time : float
        ... for this long, s.
    hold_timeout : float
        A hold not reached within this time stops the experiment, s.
    safe_radius : float
        A ball beyond this distance from the centre during a test is caught and the
        experiment stopped, m (assumption: 110 mm of the 150 mm half plate).
    """

    step_tilt: float = 0.03
    step_time: float = 0.3
    chirp_amplitude: float = 0.025
    chirp_f0: float = 1.5
    chirp_f1: float = 9.0
    chirp_time: float = 2.0
    roll_tilts: tuple[float, ...] = (0.015, 0.03)
    roll_start: float = 0.07
    roll_settle: float = 0.12
    roll_dither: float = 0.003
    roll_dither_hz: float = 4.3
    hold_tol: float = 0.004
    hold_time: float = 0.4
    hold_timeout: float = 8.0
    safe_radius: float = 0.11


@dataclass
class Identification:
    """What :func:`identify` found.

    Attributes
    ----------
    estimates : dict
        Dotted key -> :class:`ballplate.model.identify.Estimate` (SI).
    not_fitted : dict
        Dotted key -> why it was not identified.
    data : dict
        The fitted data and model curves, for plots (``plots.plot_identification``).
    belief : RigParams
        What the program believed.
    """

    estimates: dict[str, Estimate]
    not_fitted: dict[str, str]
    data: dict[str, Any]
    belief: Any

    def to_json(self) -> dict[str, dict]:
        """``{"camera.latency": {"value": ..., "ci95": [lo, hi]}, ...}`` (SI)."""
        return {k: e.to_json() for k, e in sorted(self.estimates.items())}

    def model_values(self) -> dict[str, Any]:
        """The adoptable values (no derived keys), for a rig file's ``[model]``."""
        out: dict[str, Any] = {}
        for k, e in sorted(self.estimates.items()):
            if not e.derived:
                out[k] = list(e.value) if isinstance(e.value, tuple) else float(e.value)
        return out

    def params(self) -> Any:
        """The belief with the identified values adopted."""
        return self.belief.with_values(self.model_values(), source="identification")


def write_model_toml(path: Any, ident: Identification) -> None:
    """Write the ``[model]`` section (dotted keys, SI) a rig file can adopt, as TOML."""
    import tomli_w

    from ballplate.errors import RecordWriteError

    body = {"model": ident.model_values()}
    text = ("# identified by `ballplate identify` (SI units); adopt by copying this\n"
            "# [model] table into the rig file\n" + tomli_w.dumps(body))
    try:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text)
    except OSError as exc:
        raise RecordWriteError(f"{path}: cannot write ({exc.strerror or exc})") from None


# ==== the devices, watched =====================================================================
class _Watched:
    """Source and actuator wrappers: record the encoder samples, the commands and (when
    ``full``) the markers of whole frames, on the rig clock."""

    def __init__(self, source: Any, actuator: Any, clock: Callable[[], float], camera: Any,
                 params: Any) -> None:
        self.source, self.actuator, self.clock = source, actuator, clock
        self.camera, self.params = camera, params
        self.full = False
        self.samples: list[tuple[float, float, float]] = []
        self.commands: list[tuple[float, float, float]] = []
        self.markers: list[tuple[float, np.ndarray]] = []
        self._last_tilt = np.zeros(2)


class _Source:
    def __init__(self, w: _Watched) -> None:
        self.w = w
        # what this wrapper passes on (roi to read, truth in the frames, status)
        self.capabilities = frozenset(w.source.capabilities) & {"roi", "truth", "status"}

    def read(self, roi=None):
        w = self.w
        frame = w.source.read(None if w.full else roi)
        if frame is not None and w.full:
            from ballplate.vision.targets import find_targets

            view = find_targets(frame.image, w.camera, w.params, w._last_tilt)
            w.markers.append((float(frame.t_delivery), view.uv.copy()))
        return frame

    def close(self) -> None:
        self.w.source.close()

    @property
    def status(self) -> str:
        return getattr(self.w.source, "status", "ok")


class _Actuator:
    def __init__(self, w: _Watched) -> None:
        self.w = w
        self.capabilities = frozenset()

    def command_tilt(self, tilt_ref) -> None:
        t = self.w.clock()
        self.w.commands.append((t, float(tilt_ref[0]), float(tilt_ref[1])))
        self.w.actuator.command_tilt(tilt_ref)

    def measured_tilt(self) -> np.ndarray:
        m = np.asarray(self.w.actuator.measured_tilt(), float)
        self.w.samples.append((self.w.clock(), float(m[0]), float(m[1])))
        self.w._last_tilt = m
        return m

    def level(self) -> None:
        self.w.actuator.level()

    def close(self) -> None:
        self.w.actuator.close()


HOLD_MOVE = 1.0
"""Time a hold takes to move its reference from the ball to the hold point, s
(assumption: 1 s, the default controller's smooth step)."""


class _Supervisor:
    """The loop's controller: the real one while holding, a script while testing."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = f"identify({inner.name})"
        self.step_smooth_time = inner.step_smooth_time
        self.script: Callable[[float], np.ndarray] | None = None

    def update(self, t, estimate, reference):
        if self.script is None:
            return self.inner.update(t, estimate, reference)
        out = np.asarray(self.script(t), float)
        if np.any(np.isnan(out)):  # NaN: that axis stays the controller's
            out = np.where(np.isnan(out), self.inner.update(t, estimate, reference), out)
        return out

    def reset(self) -> None:
        self.inner.reset()


# ==== the experiment ==========================================================================
class _Experiment:
    def __init__(self, source, actuator, belief, clock, config, camera, inner_design,
                 progress) -> None:
        from ballplate.control.estimate import BallEstimator
        from ballplate.control.registry import make_controller
        from ballplate.loop import Loop, VisionLocator
        from ballplate.vision.camera import Camera

        self.p, self.cfg = belief, config
        camera = camera if camera is not None else Camera.from_params(belief)
        self.w = _Watched(source, actuator, clock, camera, belief)
        self.sup = _Supervisor(make_controller("default", belief))
        self.loop = Loop(_Source(self.w), _Actuator(self.w), self.sup,
                         VisionLocator(camera, belief), belief, estimator=BallEstimator(belief),
                         not_found_timeout=None)
        self.inner_design = inner_design
        self.hold_point = np.zeros(2)
        self.rows: list[dict] = []
        self.progress = progress
        self.t0 = float(clock())

    def retune(self, params: Any) -> None:
        """A supervisor, estimator and loop designed for ``params`` (the identified
        latency) from the next frame on, with the same devices and limits."""
        from ballplate.control.estimate import BallEstimator
        from ballplate.control.registry import make_controller
        from ballplate.loop import Loop

        old = self.loop
        self.sup = _Supervisor(make_controller("default", params))
        self.loop = Loop(old.source, old.actuator, self.sup, old.locator, self.p,
                         estimator=BallEstimator(params), not_found_timeout=None)
        self.loop.tilt_cmd = old.tilt_cmd.copy()

    def reference(self, t: float):
        return self._ref(t)

    def _ref(self, t: float):
        from ballplate.control.reference import RefPoint

        z = np.zeros(2)
        return RefPoint(self.hold_point.copy(), z, z)

    def frame(self, what: str) -> dict:
        from ballplate.loop import STATUS_CODES

        row = self.loop.step(self.reference, self.t0)
        status = getattr(self.w.source, "status", "ok")
        if row is None:
            why = "the ball left the plate" if status != "ok" else "the camera gave no frame"
            raise IdentifyFailure(f"identify stopped during {what}: {why}")
        if self.loop.stop_reason is not None:
            raise IdentifyFailure(f"identify stopped during {what}: {self.loop.stop_reason}")
        if row["status"] == STATUS_CODES["lost"]:
            self.w.actuator.level()
            raise IdentifyFailure(f"identify stopped during {what}: the ball was lost "
                                  f"at t = {row['t_s']:.2f} s; the plate was levelled")
        self.rows.append(row)
        if self.progress is not None:
            self.progress(what, row["t_s"])
        return row

    def est(self, row: dict) -> np.ndarray:
        return np.array([row["x_est_m"], row["y_est_m"]])

    def hold(self, point, what: str) -> None:
        """Bring the ball to ``point`` under the controller and wait until it stays there."""
        from ballplate.control.reference import Step

        self.sup.script = None
        self.hold_point = np.asarray(point, float)
        if self.rows:  # a smooth move from where the ball is (min-jerk, HOLD_MOVE s)
            r = self.rows[-1]
            here = (float(r["x_est_m"]), float(r["y_est_m"]))
            self._ref = Step(here, tuple(self.hold_point), smooth_time=HOLD_MOVE,
                             t0=r["t_s"])
        cfg = self.cfg
        need = max(1, int(round(cfg.hold_time * self.p.camera.fps)))
        good, n_max = 0, int(round(cfg.hold_timeout * self.p.camera.fps))
        for _ in range(n_max):
            row = self.frame(what)
            near = np.linalg.norm(self.est(row) - self.hold_point) < cfg.hold_tol
            good = good + 1 if (near and row["found"]) else 0
            if good >= need:
                return
        raise IdentifyFailure(f"identify stopped during {what}: the ball was not held within "
                              f"{1e3 * cfg.hold_tol:.0f} mm of ({1e3 * point[0]:.0f}, "
                              f"{1e3 * point[1]:.0f}) mm in {cfg.hold_timeout:.0f} s")

    def level_tilt(self) -> np.ndarray:
        """The mean command of the last hold: the tilt that keeps the ball still, rad."""
        n = max(1, int(round(self.cfg.hold_time * self.p.camera.fps)))
        rows = self.rows[-n:]
        return np.array([np.mean([r["alpha_cmd_rad"] for r in rows]),
                         np.mean([r["beta_cmd_rad"] for r in rows])])

    def scripted(self, script: Callable[[float], np.ndarray], duration: float, what: str,
                 stop: Callable[[dict], bool] | None = None) -> tuple[float, float]:
        """Command ``script(t - start)`` (absolute tilt, rad; NaN leaves an axis to the
        controller) for ``duration`` s or until ``stop(row)``; the loop's limits apply.
        Returns (start, end) rig times (run time)."""
        start = self.rows[-1]["t_s"] if self.rows else 0.0
        self.sup.script = lambda t: script(t - self.t0 - start)
        end = start
        try:
            while end - start < duration:
                row = self.frame(what)
                end = row["t_s"]
                pos = self.est(row)
                if row["found"] and float(np.max(np.abs(pos))) > self.cfg.safe_radius:
                    self.sup.script = None
                    raise IdentifyFailure(
                        f"identify stopped during {what}: the ball reached "
                        f"({1e3 * pos[0]:.0f}, {1e3 * pos[1]:.0f}) mm, beyond the safe "
                        f"{1e3 * self.cfg.safe_radius:.0f} mm; it was caught")
                if stop is not None and stop(row):
                    break
        finally:
            self.sup.script = None
            self.sup.reset()  # its integrators and filters did not see the scripted part
        return start, end


ROLL_END = 0.3
"""A roll ends when the ball passes ``ROLL_END * roll_start`` (30 % of the way to the
far hold point): the rest of the way is the supervisor's to stop the ball."""


def _excitation(cfg: IdentifyConfig, axis: int, base: np.ndarray) -> Callable:
    """``LEAD_IN`` s at ``base``, steps +u, -u, -u, +u (ball velocity back to zero), then a
    linear chirp, on ``axis``; the other axis stays under the controller (NaN)."""
    u, ts = cfg.step_tilt, cfg.step_time
    steps = (u, -u, -u, u)
    t_chirp = len(steps) * ts
    k = (cfg.chirp_f1 - cfg.chirp_f0) / cfg.chirp_time

    def script(t: float) -> np.ndarray:
        out = np.full(2, np.nan)  # the other axis keeps the ball under control
        out[axis] = base[axis]
        t -= LEAD_IN
        if t < 0.0:
            pass
        elif t < t_chirp:
            out[axis] += steps[min(int(t / ts), len(steps) - 1)]
        elif t < t_chirp + cfg.chirp_time:
            tc = t - t_chirp
            # a cosine: the ball's velocity under it averages zero (a sine would push the
            # ball by A K / omega at once and it would drift away)
            out[axis] += cfg.chirp_amplitude * math.cos(
                2 * math.pi * (cfg.chirp_f0 * tc + 0.5 * k * tc * tc))
        return out

    return script


LEAD_IN = 0.4
"""The plate held still before an axis's excitation, s: the board's inner loop settles,
and the fit starts after the first step (the state before it is not known: once a step
has taken up the gear play the model and the rig agree)."""


def excitation_duration(cfg: IdentifyConfig) -> float:
    """Length of one axis's inner-loop excitation, s (lead-in included)."""
    return LEAD_IN + 4 * cfg.step_time + cfg.chirp_time + 0.2


# ==== fits ===================================================================================
def replay_inner(params: Any, design: Any, commands: np.ndarray, times: np.ndarray,
                 preroll: float = 0.4, seed: int = 0) -> np.ndarray:
    """The encoder tilt the plant model would show under ``commands``, at ``times``.

    ``commands`` (n, 3): ``(t, alpha, beta)`` sent to the board, ``times`` (m,):
    when the encoders are read (s, same clock; a reading at a command's time is
    taken before it, as the loop does).  The model (``Plant`` under
    ``Firmware`` with ``design``, the board's gains) first holds the first
    command for ``preroll`` s; ``seed`` places the gears within their play at
    the start (``Plant``).  Returns (m, 2) tilts, rad.
    """
    from ballplate.model.sim import Plant
    from ballplate.rig.firmware import Firmware
    from ballplate.rig.simulated import SimulatedBoard

    plant = Plant(params, seed=seed)
    board = SimulatedBoard(params, plant, Firmware(params, design=design))
    board.tilt(float(commands[0, 1]), float(commands[0, 2]))
    hz = params.rates.physics_hz
    n = params.steps_per_inner
    base = board.tick + n * int(math.ceil(preroll * hz / n))
    board.run_to(base)
    t0 = float(commands[0, 0])

    def to_tick(t: float) -> int:
        return base + n * int(round((t - t0) * hz / n))

    events = sorted([(to_tick(t), 0, i) for i, t in enumerate(times)]
                    + [(to_tick(c[0]), 1, j) for j, c in enumerate(commands)])
    out = np.zeros((len(times), 2))
    fw = board.firmware
    for tick, kind, i in events:
        board.run_to(tick)
        if kind == 0:
            out[i] = fw.measured_tilt
        else:
            board.tilt(float(commands[i, 1]), float(commands[i, 2]))
    return out


_INNER_KEYS = ("motor.inertia", "imperfections.motor_gain_error",
               "imperfections.motor_dead_zone", "imperfections.backlash")


def fit_inner_axis(belief: Any, design: Any, commands: np.ndarray, samples: np.ndarray,
                   axis: int, quantise: bool = False, skip: float = 0.0,
                   bias_check: bool = True) -> dict[str, Any]:
    """Output-error fit of one axis's inner-loop data (:func:`replay_inner`).

    Unknowns: ``motor.inertia``, that axis's ``motor_gain_error``,
    ``motor_dead_zone`` and ``backlash``.  The model's encoders are not
    quantised (a smooth model output for the fit; the data's quantisation is
    noise of 1/sqrt(12) count).  ``bias_check``: the error this model and the fit make
    is measured on a quantised replay of the fitted rig, fitted from the same start
    as the data, the gears started elsewhere in their play; that error (known there)
    widens the intervals (added to the
    half-width, as 1.96 standard deviations, in quadrature).
    Samples in the first ``skip`` s are replayed but not fitted (the rig's state
    before the excitation is not known).

    Returns
    -------
    dict
        ``fit`` (LeastSquaresFit, parameters in the order above, inertia
        relative to the belief's, backlash in mrad), ``model`` (the fitted
        model's tilt on the axis at the sample times), ``t``, ``measured``,
        ``commands``, ``samples``, ``axis`` and ``bias`` (the quantised replay's
        refit less the fit, in the parameters' order; zeros without ``bias_check``).
    """
    from dataclasses import replace

    J0 = belief.motor.inertia
    e0 = list(belief.imperfections.motor_gain_error)
    smooth = belief if quantise else belief.replace(
        imperfections=replace(belief.imperfections, encoder_quantisation=False))
    t_all = samples[:, 0]
    used = t_all >= t_all[0] + skip
    t_s, meas = t_all[used], samples[used, 1 + axis]

    def model(x: np.ndarray) -> np.ndarray:
        e = list(e0)
        e[axis] = float(x[1])
        p = smooth.with_values({"motor.inertia": J0 * float(x[0]),
                                "imperfections.motor_gain_error": e,
                                "imperfections.motor_dead_zone": float(x[2]),
                                "imperfections.backlash": 1e-3 * float(x[3])})
        return replay_inner(p, design, commands, t_all)[used, axis]

    x0 = np.array([1.0, e0[axis], belief.imperfections.motor_dead_zone,
                   1e3 * belief.imperfections.backlash])
    lower, upper = np.array([0.25, -0.5, 0.0, 0.0]), np.array([4.0, 0.5, 2.0, 10.0])
    fit = fit_least_squares(lambda x: model(x) - meas, x0, lower, upper,
                            diff_step=1e-2, max_nfev=40)
    bias = np.zeros(4)
    if bias_check and belief.imperfections.encoder_quantisation:
        # the model's error: replay the fitted rig with quantised encoders (as the data
        # are), fit the smooth model to that from the same start; the difference's size
        # adds to the interval
        e = list(e0)
        e[axis] = float(fit.x[1])
        pq = belief.with_values({"motor.inertia": J0 * float(fit.x[0]),
                                 "imperfections.motor_gain_error": e,
                                 "imperfections.motor_dead_zone": float(fit.x[2]),
                                 "imperfections.backlash": 1e-3 * float(fit.x[3])})
        # the gears start elsewhere in their play (the rig's start is not known either)
        synth = replay_inner(pq, design, commands, t_all, seed=1)[used, axis]
        again = fit_least_squares(lambda x: model(x) - synth, x0, lower, upper,
                                  diff_step=1e-2, max_nfev=40)
        err = again.x - fit.x
        bias = err
        # one replicate's error is not a correction (subtracting it made a rig's time
        # constant worse, 2 % -> 9 %, in bench_identify), only a width
        x = fit.x
        half = np.hypot(0.5 * (fit.ci95[:, 1] - fit.ci95[:, 0]), 1.96 * err)
        fit = LeastSquaresFit(x, np.column_stack([np.maximum(x - half, lower),
                                                  np.minimum(x + half, upper)]),
                              fit.cov, fit.residuals)
    return {"fit": fit, "model": model(fit.x), "t": t_s, "measured": meas, "commands": commands,
            "samples": samples, "axis": axis, "bias": bias}


def fitted_params(belief: Any, axis: int, x: np.ndarray, smooth: bool = True) -> Any:
    """The belief with one axis's inner-loop fit (:func:`fit_inner_axis`'s ``x``) adopted;
    ``smooth``: encoders not quantised."""
    from dataclasses import replace

    e = list(belief.imperfections.motor_gain_error)
    e[axis] = float(x[1])
    p = belief.with_values({"motor.inertia": belief.motor.inertia * float(x[0]),
                            "imperfections.motor_gain_error": e,
                            "imperfections.motor_dead_zone": float(x[2]),
                            "imperfections.backlash": 1e-3 * float(x[3])})
    if smooth:
        p = p.replace(imperfections=replace(p.imperfections, encoder_quantisation=False))
    return p


def dense_reference(belief: Any, design: Any, inner: list[dict], samples: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The plate tilt at every inner-loop tick through the inner-loop excitations, for the
    latency fit: the encoders are read once a frame (50 Hz) and a cubic spline through
    them misses a 9 Hz chirp's shape between readings by up to 0.5 ms of delay.  Within
    each fitted excitation the spline of the readings is corrected by the fitted model's
    own shape between them (:func:`replay_inner` of the fit at every inner tick, where
    the board reads its encoders, less the spline of the same replay at the reading
    times); elsewhere the readings as they are.  A 2 ms tick against a 9 Hz chirp leaves
    a spline error of about 1e-6 of the amplitude.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Times (s, rig clock) and tilts (n, 2), rad.
    """
    from scipy.interpolate import CubicSpline

    step = 1.0 / float(belief.rates.inner_hz)
    t_all, tilt_all = samples[:, 0], samples[:, 1:]
    keep = np.ones(len(t_all), bool)
    parts_t, parts_x = [], []
    for r in inner:
        smp = r["samples"]
        ts = smp[:, 0]
        used = ts >= r["t"][0]
        ts_u = ts[used]
        grid = ts_u[0] + step * np.arange(int((ts_u[-1] - ts_u[0]) / step - 0.5))
        p = fitted_params(belief, r["axis"], r["fit"].x)
        both = replay_inner(p, design, r["commands"], np.concatenate([ts, grid]))
        at_s, dense = both[:len(ts)][used], both[len(ts):]
        corr = dense - CubicSpline(ts_u, at_s, axis=0)(grid)
        parts_t.append(grid)
        parts_x.append(CubicSpline(ts_u, smp[used, 1:], axis=0)(grid) + corr)
        keep &= ~((t_all >= grid[0]) & (t_all <= grid[-1]))
    t_ref = np.concatenate([t_all[keep]] + parts_t)
    x_ref = np.concatenate([tilt_all[keep]] + parts_x)
    order = np.argsort(t_ref, kind="stable")
    return t_ref[order], x_ref[order]


def _widen(value: float, ci: tuple[float, float], sd: float) -> tuple[float, float]:
    """A 95 % interval with a model error of standard deviation ``sd`` added in
    quadrature to each side's half-width."""
    lo, hi = float(ci[0]), float(ci[1])
    m = 1.96 * float(sd)
    return (value - math.hypot(value - lo, m), value + math.hypot(hi - value, m))


def _combine(values: list[float], cis: list[tuple[float, float]]) -> Estimate:
    """Inverse-variance mean of estimates with 95 % intervals (the intervals as +-1.96 sd)."""
    sd = np.array([max((hi - lo) / 3.92, 1e-15) for lo, hi in cis])
    w = 1.0 / sd**2
    v = float(np.sum(w * np.array(values)) / np.sum(w))
    # the spread between the estimates counts too (they estimate one value)
    half = 1.96 * math.sqrt(1.0 / float(np.sum(w)))
    half = max(half, float(np.max(np.abs(np.array(values) - v))))
    return Estimate(v, (v - half, v + half))


def identify(source: Any, actuator: Any, belief: Any, *, clock: Callable[[], float] | None = None,
             config: IdentifyConfig | None = None, camera: Any = None, inner_design: Any = None,
             progress: Callable[[str, float], Any] | None = None,
             model_error: dict[str, float] | None = None) -> Identification:
    """Run the identification experiment on a rig and fit what it measured.

    Parameters
    ----------
    source : FrameSource
    actuator : Actuator
        The rig (``SimulatedRig(truth)`` is both); the ball on the plate.
    belief : RigParams
        What the program believes the rig is (the rig file's parameters).
    clock : callable, optional
        The rig clock, s (default: a simulated rig's plant time).
    config : IdentifyConfig, optional
    camera : ballplate.vision.camera.Camera, optional
        The localisation camera (default ``Camera.from_params(belief)``).
    inner_design : ballplate.control.InnerDesign, optional
        The gains the board's inner loop runs (default
        ``design_inner_pid(belief)``; the rig must run them: ``open_rig(...,
        inner_design=...)`` sends them).
    progress : callable, optional
        ``progress(phase, t)`` after every frame.
    model_error : dict, optional
        Model-error standard deviations added to the fits' intervals (default
        :data:`MODEL_ERROR`; ``{}``: the fits' own intervals, as its calibration needs).

    Returns
    -------
    Identification

    Raises
    ------
    IdentifyFailure
        Ball lost, off the plate, not held, beyond the safe radius (one line).

    Examples
    --------
    See ``tests/test_identify.py`` (a run takes tens of seconds of simulated time).
    """
    from ballplate.control.design import design_inner_pid
    from ballplate.model.linear import servo_model

    cfg = config or IdentifyConfig()
    if clock is None:
        def clock() -> float:
            return source.plant.t
    design = inner_design if inner_design is not None else design_inner_pid(belief)
    ex = _Experiment(source, actuator, belief, clock, cfg, camera, design, progress)
    data: dict[str, Any] = {}
    est: dict[str, Estimate] = {}
    not_fitted: dict[str, str] = {}

    # 1-3: hold at the centre, excite each axis with whole frames for the markers
    ex.hold((0.0, 0.0), "the first hold at the centre")
    inner = []
    for axis in (0, 1):
        base = ex.level_tilt()
        n_s, n_c = len(ex.w.samples), len(ex.w.commands)
        ex.w.full = True
        try:
            ex.scripted(_excitation(cfg, axis, base), excitation_duration(cfg),
                        f"the inner-loop test of the {'alpha beta'.split()[axis]} axis")
        finally:
            ex.w.full = False
        samples = np.array(ex.w.samples[n_s:])
        commands = np.array(ex.w.commands[n_c - 1:] if n_c else ex.w.commands)
        commands[0, 0] = min(commands[0, 0], samples[0, 0])
        inner.append(fit_inner_axis(belief, design, commands, samples, axis,
                                    skip=LEAD_IN + cfg.step_time))
        ex.hold((0.0, 0.0), "a hold at the centre")
    me = MODEL_ERROR if model_error is None else model_error
    J0 = belief.motor.inertia
    Js = [J0 * r["fit"].x[0] for r in inner]
    Jci = [_widen(J, tuple(J0 * r["fit"].ci95[0]), me.get("motor.inertia", 0.0) * J)
           for J, r in zip(Js, inner, strict=True)]
    taus, tau_ci = [], []
    for axis, (J, ci) in enumerate(zip(Js, Jci, strict=True)):
        taus.append(servo_model(belief.with_values({"motor.inertia": J}), axis).tau)
        tau_ci.append(tuple(servo_model(belief.with_values({"motor.inertia": j}), axis).tau
                            for j in ci))
    est["motor.time_constant"] = Estimate(tuple(taus), tuple(tau_ci), derived=True)
    est["motor.inertia"] = _combine(Js, Jci)
    est["imperfections.motor_gain_error"] = Estimate(
        tuple(float(r["fit"].x[1]) for r in inner),
        tuple(_widen(float(r["fit"].x[1]), tuple(float(v) for v in r["fit"].ci95[1]),
                     me.get("imperfections.motor_gain_error", 0.0)) for r in inner))
    dz = _combine([float(r["fit"].x[2]) for r in inner], [tuple(r["fit"].ci95[2]) for r in inner])
    est["imperfections.motor_dead_zone"] = Estimate(dz.value, _widen(
        dz.value, dz.ci95, me.get("imperfections.motor_dead_zone", 0.0)))
    bl = _combine([1e-3 * float(r["fit"].x[3]) for r in inner],
                  [tuple(1e-3 * r["fit"].ci95[3]) for r in inner])
    lo, hi = _widen(bl.value, bl.ci95, me.get("imperfections.backlash", 0.0))
    est["imperfections.backlash"] = Estimate(max(bl.value, 0.0), (max(lo, 0.0), max(hi, 0.0)))
    data["inner"] = inner

    # 3: latency from markers against encoders
    samples = np.array(ex.w.samples)
    t_obs = np.array([m[0] for m in ex.w.markers])
    uv = np.array([m[1] for m in ex.w.markers]).reshape(len(t_obs), -1)
    cols = np.mean(np.isfinite(uv), axis=0) > 0.95
    rows_ok = np.all(np.isfinite(uv[:, cols]), axis=1)
    t_ref, ref = dense_reference(belief, design, inner, samples)
    delay = fit_delay(t_ref, ref, t_obs[rows_ok], uv[rows_ok][:, cols], max_delay=0.25)
    est["camera.latency"] = Estimate(delay.delay.value, _widen(
        delay.delay.value, delay.delay.ci95, me.get("camera.latency", 0.0)))
    est["camera.latency_jitter"] = delay.jitter
    data["delay"] = delay
    data["latency_data"] = {"t_ref": t_ref, "ref": ref, "t_obs": t_obs[rows_ok],
                            "obs": uv[rows_ok][:, cols]}
    latency = delay.delay.value
    ex.retune(belief.with_values({"camera.latency": latency}, source="identified latency"))

    # 4: roll tests under supervision
    rolls = {"tilt": [], "dir": [], "accel": [], "sd": [], "axis": [], "traces": []}
    # the camera's frame clock from every frame so far (its stamps carry the jitter)
    period = frame_period(np.array([r["t_s"] for r in ex.rows]), 1.0 / belief.camera.fps)
    from ballplate.model.linear import ball_gain

    k_ball = ball_gain(belief)
    q_tilt = (float(belief.encoder.resolution * belief.linkage.ratio[0])
              if belief.imperfections.encoder_quantisation else 0.0)
    d = cfg.roll_start
    for axis in (0, 1):  # axis 0: x, driven by beta; axis 1: y, driven by -alpha
        start = np.zeros(2)
        start[axis] = -d
        ex.hold(start, f"the hold before the {'xy'[axis]} rolls")
        for u in cfg.roll_tilts:
            for s in (1.0, -1.0):
                tilt_idx = 1 if axis == 0 else 0
                cmd = np.full(2, np.nan)  # the other axis keeps the ball on its line
                cmd[tilt_idx] = s * u if axis == 0 else -s * u
                t_a, t_b = ex.scripted(
                    _roll_script(cmd, tilt_idx, cfg), 3.0, f"a roll test along {'xy'[axis]}",
                    stop=lambda row, s=s, a=axis: s * row[("x_est_m", "y_est_m")[a]]
                    > ROLL_END * d)
                target = np.zeros(2)
                target[axis] = s * d
                ex.hold(target, f"catching the ball after a roll along {'xy'[axis]}")
                roll = _roll_data(ex, samples_from=ex.w.samples, t_a=t_a, t_b=t_b,
                                  axis=axis, tilt_idx=tilt_idx, latency=latency,
                                  period=period)
                if roll is None:
                    continue
                a, sd = fit_quadratic(roll["t"], roll["pos"])
                # a held tilt is known to a count of the encoder (uniform): K q / sqrt(12)
                sd = math.hypot(sd, k_ball * q_tilt / math.sqrt(12.0))
                rolls["tilt"].append(roll["u"])
                rolls["dir"].append(s)
                rolls["accel"].append(a)
                rolls["sd"].append(sd)
                rolls["axis"].append(axis)
                rolls["traces"].append(roll)
    data["rolls"] = rolls
    if len(rolls["accel"]) >= 5:
        # a roll's tilt is known to a count of the encoder (uniform): q / sqrt(12) per roll;
        # eq. 4's lever of the plate's angular acceleration, r + h / (1 + k), with the
        # fitted k (1.4 mm of the 19 mm lever between solid and hollow: twice is enough)
        traces = [dict(tr, dir=s) for tr, s in zip(rolls["traces"], rolls["dir"], strict=True)]
        k_fit = belief.ball.inertia_ratio
        for _ in range(2):
            arm = belief.ball.radius + belief.plate.surface_offset / (1.0 + k_fit)
            rf = fit_roll_traces(traces, tilt_sd=q_tilt / math.sqrt(12.0), arm=arm)
            k_fit = min(max(belief.g / rf.gain.value - 1.0, 0.0), 1.0)
        data["roll_fit"] = rf
        est["ball.inertia_ratio"] = inertia_ratio(rf.gain, belief.g)
        ox, oy = rf.offsets  # beta's offset drives x, -alpha's drives y
        est["imperfections.level_offset"] = Estimate(
            (-oy.value, ox.value), ((-oy.ci95[1], -oy.ci95[0]), ox.ci95))
        mu = rf.rolling_resistance
        est["imperfections.rolling_resistance"] = Estimate(
            max(mu.value, 0.0), (max(mu.ci95[0], 0.0), max(mu.ci95[1], 0.0)))
    else:
        for k in ("ball.inertia_ratio", "imperfections.level_offset",
                  "imperfections.rolling_resistance"):
            not_fitted[k] = f"only {len(rolls['accel'])} roll tests were usable (5 needed)"
    not_fitted["imperfections.static_tilt"] = (
        "not identified: it needs a breakaway test (slowly rising tilt on a resting ball), "
        "which this experiment does not run")
    ex.hold((0.0, 0.0), "the last hold at the centre")
    actuator.level()
    data["rows"] = ex.rows
    return Identification(est, not_fitted, data, belief)


def _roll_script(cmd: np.ndarray, tilt_idx: int, cfg: IdentifyConfig) -> Callable:
    """A roll's tilt command: ``cmd`` (NaN: that axis stays the controller's) with the
    dither ``roll_dither sin(2 pi roll_dither_hz t)`` on ``tilt_idx`` (t from the roll's
    start, s), so the plate crosses encoder counts all through the roll."""
    w = 2.0 * math.pi * cfg.roll_dither_hz

    def script(t: float) -> np.ndarray:
        out = cmd.copy()
        out[tilt_idx] += cfg.roll_dither * math.sin(w * t)
        return out

    return script


def _roll_data(ex: _Experiment, samples_from, t_a: float, t_b: float, axis: int,
               tilt_idx: int, latency: float, period: float) -> dict | None:
    """One roll's measured positions and mean encoder tilt over its measured window;
    None if too short.  Capture time = delivery - identified latency, put on the
    camera's frame clock of ``period`` s (:func:`~ballplate.model.identify.on_frame_clock`:
    a 2-3 ms jitter on a ball at 0.2 m/s is 0.5 mm of noise: it had widened the inertia
    ratio's interval to 5-8 % on such rigs)."""
    t0 = ex.t0
    w0 = t_a + ex.cfg.roll_settle + latency
    rows = [r for r in ex.rows if w0 <= r["t_s"] - latency and r["t_s"] <= t_b and r["found"]]
    if len(rows) < 10:
        return None
    key = ("x_meas_m", "y_meas_m")[axis]
    t = on_frame_clock(np.array([r["t_s"] - latency for r in rows]), period)
    pos = np.array([r[key] for r in rows])
    smp = np.array(samples_from)
    sign = 1.0 if axis == 0 else -1.0
    sel = (smp[:, 0] - t0 >= t[0]) & (smp[:, 0] - t0 <= t[-1])
    u = float(np.mean(smp[sel, 1 + tilt_idx])) * sign
    # the encoder tilt over the window and a frame either side, for the double integral
    wide = (smp[:, 0] - t0 >= t[0] - 0.05) & (smp[:, 0] - t0 <= t[-1] + 0.05)
    return {"t": t, "pos": pos, "u": u, "axis": axis, "t_tilt": smp[wide, 0] - t0,
            "tilt": sign * smp[wide, 1 + tilt_idx]}


def random_truth(seed: int, belief: Any = None) -> dict[str, Any]:
    """A random hidden truth (dotted keys) around ``belief``, seeded, for studies.

    Latency 20-70 ms, jitter 0-3 ms, motor inertia x0.75-1.35 (time constant about
    x0.8-1.3), amplifier gain error +-10 % per axis, level offset +-3 mrad per axis,
    inertia ratio 0.35-2/3 (solid to hollow), rolling resistance 0.5-4e-3, dead zone
    0.1-0.35 V, backlash 1-3 mrad (static tilt kept above the rolling resistance).

    Examples
    --------
    >>> t = random_truth(3)
    >>> 0.02 <= t["camera.latency"] <= 0.07, random_truth(3) == t
    (True, True)
    """
    from ballplate.model.params import RigParams

    belief = belief or RigParams()
    rng = np.random.default_rng([int(seed), 0x1D])
    mu = float(rng.uniform(0.5e-3, 4e-3))
    return {
        "camera.latency": float(rng.uniform(0.02, 0.07)),
        "camera.latency_jitter": float(rng.uniform(0.0, 0.003)),
        "motor.inertia": float(belief.motor.inertia * rng.uniform(0.75, 1.35)),
        "imperfections.motor_gain_error": [float(v) for v in rng.uniform(-0.1, 0.1, 2)],
        "imperfections.level_offset": [float(v) for v in rng.uniform(-3e-3, 3e-3, 2)],
        "ball.inertia_ratio": float(rng.uniform(0.35, 2.0 / 3.0)),
        "imperfections.rolling_resistance": mu,
        "imperfections.static_tilt": max(belief.imperfections.static_tilt, mu + 5e-4),
        "imperfections.motor_dead_zone": float(rng.uniform(0.1, 0.35)),
        "imperfections.backlash": float(rng.uniform(1e-3, 3e-3)),
    }


def seen_latency(rig: Any, frames: int = 2000) -> float:
    """A simulated rig's true mean capture-to-delivery delay over its first frames, s:
    the camera's latency plus the wait for the board's next inner tick
    (``ballplate.rig.simulated.FrameClock``), which is what the loop sees and what
    :func:`identify` measures."""
    fc = rig.frames
    d = [fc.delivery_tick(k) - fc.capture_tick(k) for k in range(frames)]
    return float(np.mean(d)) * fc.physics_dt


# ==== opening the rig ========================================================================
@dataclass
class Opened:
    """A rig opened for identification: devices, the belief, the clock and the inner gains."""

    source: Any
    actuator: Any
    belief: Any
    clock: Callable[[], float]
    inner_design: Any
    close: Callable[[], None] = field(default=lambda: None)
    what: str = ""


def open_for_identify(rig_path: str | None, seed: int = 0) -> Opened:
    """Open the rig of a rig file as ``ballplate run --rig`` does, or the built-in simulator.

    The board is given the inner gains the fit assumes (``[controller.inner]`` or
    designed from the belief).  Without a rig file, the simulator's hidden truth is
    :data:`DEFAULT_TRUTH` on the default parameters.
    """
    from ballplate.control.design import design_inner_pid

    if rig_path:
        from ballplate.rig.rigfile import load_rig
        from ballplate.rig.session import open_rig

        rig = load_rig(rig_path)
        belief = rig.params()
        design = rig.controller.inner_design(belief) or design_inner_pid(belief)
        opened = open_rig(rig, seed=seed, params=belief, inner_design=design)
        return Opened(opened.source, opened.actuator, belief, opened.clock, design,
                      opened.close, what=f"the rig of {rig_path}")
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    belief = RigParams()
    design = design_inner_pid(belief)
    truth = belief.with_values(DEFAULT_TRUTH, source="ballplate.identify.DEFAULT_TRUTH")
    # frames stamped with the believed latency, as a real camera's are
    sim = SimulatedRig.mismatched(belief, truth, seed=seed, inner_design=design)
    return Opened(sim, sim, belief, lambda: sim.plant.t, design, sim.close,
                  what="the built-in simulator (hidden truth: ballplate.identify.DEFAULT_TRUTH)")


__all__ = [
    "ADOPTABLE",
    "DEFAULT_TRUTH",
    "DERIVED",
    "Identification",
    "IdentifyConfig",
    "IdentifyFailure",
    "MODEL_ERROR",
    "Opened",
    "excitation_duration",
    "dense_reference",
    "fit_inner_axis",
    "fitted_params",
    "identify",
    "open_for_identify",
    "random_truth",
    "replay_inner",
    "seen_latency",
    "write_model_toml",
]
