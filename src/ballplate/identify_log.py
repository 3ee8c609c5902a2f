"""Identification from an existing run's log: what a closed-loop run's ``log.csv`` allows.

``fit_run_log(run_dir)`` reads a run folder written by ``ballplate simulate``,
``experiment`` or ``run`` (``log.csv``, ``config.toml``) and fits what the log supports,
in the format of ``ballplate identify`` (:class:`ballplate.identify.Identification`:
dotted keys, 95 % intervals, the rest listed as not identified and why).

What the log holds, and at which instant (``ballplate.results.LOOP_COLUMNS``):

* ``x_meas_m``, ``y_meas_m``: the located ball, at **capture** (the true capture
  instant; the log's ``t_capture_s`` is the camera's stamp, delivery less the
  *believed* latency, so it is not used);
* ``alpha_rad``, ``beta_rad``: the encoder tilt, at **delivery** ``t_s``;
* ``alpha_cmd_rad``, ``beta_cmd_rad``: the commanded tilt, at **command** time;
* ``x_m``, ``alpha_true_rad``, ``t_capture_true_s`` ...: the simulator's truth (NaN on a
  rig), never used here;
* ``config.toml``'s ``[params]``: what the run believed (geometry, g), the belief the
  result is relative to (its ``true_params``, written by a simulator with a hidden truth,
  is never read).

The fit: the ball's located positions during the run's *moving segments* (each axis,
speed above ``min_speed``, one direction of motion and a heading that stays within
``max_heading``) against eq. 4 integrated twice over the encoder tilt
(:func:`ballplate.model.identify.fit_roll_traces`: the ball's gain ``K = g / (1 + I/(m
r^2))``, the level offset of each axis and the rolling resistance ``mu``, which acts
against the direction of motion: its share on an axis is the heading's component).  In a
closed-loop run the plate turns fast, so the plate's angular acceleration, which pushes
the ball by ``-(r + h + k r) / (1 + k) * u''`` (the Euler and rolling terms of eq. 2-3),
is kept: integrated twice it is ``-K (r + h + k r) / g * u(t)`` (plus a line, which each
segment's start position and speed absorb), added back to the positions with the current
``K`` and ``k = g / K - 1`` and iterated.  The capture instant is unknown (the log's stamps
are the belief's): positions are taken at ``t_s - L`` and ``L`` is fitted by the
residual profile over a 1 ms grid refined by a parabola (the delay between the ball's
response and the tilt, as ``ballplate.identify`` measures it: the camera's latency plus
the wait for the board's tick).  Every interval is widened by the change of its value
across ``L``'s interval and by a calibrated model error (:data:`LOG_MODEL_ERROR`).

Examples
--------
>>> from ballplate.identify_log import LogFitConfig
>>> LogFitConfig().min_speed   # m/s: slower frames are not a moving segment
0.03
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import UserError
from ballplate.model.identify import Estimate, ar1_inflation, fit_roll_traces, inertia_ratio

REQUIRED = ("t_s", "found", "x_meas_m", "y_meas_m", "alpha_rad", "beta_rad")
"""Log columns the fit needs: delivery time, detection, the located ball (capture), the
encoder tilt (delivery)."""

LOG_MODEL_ERROR: dict[str, float] = {
    "ball.inertia_ratio": 0.027,  # the fits' own intervals: mean (e/s)^2 = 8.5
    "imperfections.level_offset": 3.8e-4,  # rad, mean (e/s)^2 = 3.1
    "imperfections.rolling_resistance": 2.1e-3,  # mean (e/s)^2 = 5.5
    "camera.latency": 2.9e-3,  # s, mean (e/s)^2 = 2.3
}
"""Model errors (standard deviations, SI) added in quadrature to the run-log fit's
half-widths.  Calibrated by ``bench/bench_identify_log.py calibrate`` on the closed-loop
square runs of 12 rigs of ``ballplate.identify.random_truth`` seeds 100-111 (each size
the one that makes the squared errors over the fits' variances plus it average one) and
checked on seeds 0-11 (docs/identify.md)."""


class RunLogError(UserError):
    """A run folder whose log cannot be fitted: the message names the file or column."""


@dataclass(frozen=True)
class LogFitConfig:
    """Settings of :func:`fit_run_log` (SI).

    Attributes
    ----------
    min_speed : float
        A moving segment's ball speed along the axis, at least, m/s (assumption: 30 mm/s,
        far above the ~1 mm/s of a frame's location noise and above static friction).
    min_frames : int
        Frames of a moving segment, at least (0.3 s at 50 frames/s).
    max_heading : float
        How far the heading's component on the axis may move from the segment's mean (1):
        the rolling resistance's share of the axis is taken constant over a segment.
    min_duration : float
        Shortest run fitted, s.
    max_latency : float
        Largest delay tried, s.
    iterations : int
        Passes of the plate-acceleration term (``K`` from the previous pass).
    """

    min_speed: float = 0.03
    min_frames: int = 15
    max_heading: float = 0.1
    min_duration: float = 2.0
    max_latency: float = 0.15
    iterations: int = 3


def read_run(run_dir: str | Path) -> tuple[dict[str, np.ndarray], Any]:
    """The log's columns (SI) and the run's belief (``config.toml``'s ``[params]``).

    Raises
    ------
    RunLogError
        Not a run folder, no ``[params]``, a column missing (one line naming the file).
    """
    from ballplate.model.params import RigParams
    from ballplate.results import CONFIG_NAME, LOG_NAME, RunResult

    p = Path(run_dir)
    log = p / LOG_NAME
    if not p.is_dir() or not log.is_file():
        raise RunLogError(f"{p}: not a run folder (no {LOG_NAME}); give a folder written by "
                          "`ballplate simulate`, `experiment` or `run`")
    res = RunResult.from_run_dir(p)
    missing = [c for c in REQUIRED if c not in res.names]
    if missing:
        raise RunLogError(f"{log}: no column {missing[0]!r} (the fit needs "
                          f"{', '.join(REQUIRED)})")
    cfg = res.meta.get("config", {})
    if "params" not in cfg:
        raise RunLogError(f"{p / CONFIG_NAME}: no [params] table (the run's parameters, "
                          "which the fit is relative to)")
    belief = RigParams.from_dict(cfg["params"], source=str(p / CONFIG_NAME))
    data = res.read(REQUIRED)
    if len(data["t_s"]) < 2:
        raise RunLogError(f"{log}: {len(data['t_s'])} rows; the run is too short to fit")
    return data, belief


def moving_segments(t: np.ndarray, x: np.ndarray, y: np.ndarray, found: np.ndarray,
                    cfg: LogFitConfig) -> list[tuple[int, int, int, float]]:
    """The moving segments of each axis: ``(axis, first, last + 1, heading)`` rows of
    frames where the ball moves along the axis faster than ``min_speed``, one way, its
    heading's component on the axis within ``max_heading`` of the segment's mean.

    Examples
    --------
    >>> t = np.arange(0.0, 2.0, 0.02)
    >>> x = 0.05 * np.sin(np.pi * t)   # out, back, and out again along x
    >>> segs = moving_segments(t, x, 0 * t, np.ones_like(t), LogFitConfig())
    >>> [(a, round(h)) for a, _, _, h in segs]
    [(0, 1), (0, -1), (0, 1)]
    """
    ok = found > 0.5
    vx, vy = np.gradient(x, t), np.gradient(y, t)
    speed = np.hypot(vx, vy)
    out = []
    for axis, v in enumerate((vx, vy)):
        head = v / np.maximum(speed, 1e-12)
        moving = ok & np.isfinite(v) & (np.abs(v) > cfg.min_speed)
        i, n = 0, len(t)
        while i < n:
            if not moving[i]:
                i += 1
                continue
            j, total = i, head[i]
            while (j + 1 < n and moving[j + 1] and np.sign(v[j + 1]) == np.sign(v[i])
                   and abs(head[j + 1] - total / (j - i + 1)) < cfg.max_heading):
                j += 1
                total += head[j]
            if j - i + 1 >= cfg.min_frames:
                out.append((axis, i, j + 1, float(total / (j - i + 1))))
            i = j + 1
    return out


def _fit_at(data: dict, belief: Any, segs: list, latency: float, cfg: LogFitConfig,
            with_dir: bool) -> Any:
    """:func:`fit_roll_traces` of the segments with positions at ``t_s - latency`` and the
    plate-acceleration term (iterated), or None if a segment's capture times leave the log."""
    g = belief.g
    r = belief.ball.radius
    qz = r + belief.plate.surface_offset
    t = data["t_s"]
    tc = t - latency
    tilts = (data["beta_rad"], -data["alpha_rad"])  # x is driven by beta, y by -alpha
    K = g / (1.0 + belief.ball.inertia_ratio)
    fit = None
    for _ in range(cfg.iterations):
        k = g / K - 1.0
        push = K * (qz + k * r) / g  # m per rad: the plate's acceleration, integrated twice
        traces = []
        for axis, a, b, head in segs:
            u = tilts[axis]
            # the encoder readings over the segment's capture times and a frame either side
            lo = max(int(np.searchsorted(t, tc[a] - 0.05)) - 1, 0)
            hi = min(b + 3, len(t))
            if tc[a] < t[lo]:
                return None
            pos = data[("x_meas_m", "y_meas_m")[axis]][a:b]
            traces.append({"t": tc[a:b], "pos": pos, "t_tilt": t[lo:hi], "tilt": u[lo:hi],
                           "axis": axis, "dir": head if with_dir else 0.0})
        fit = fit_roll_traces(traces, arm=push)
        K = fit.gain.value
        if not (K > 0.0 and math.isfinite(K)):
            return None
    return fit


def _profile(data, belief, segs, cfg, with_dir) -> tuple[float, float, np.ndarray, np.ndarray]:
    """The delay ``L`` minimising the fit's residual sum of squares (1 ms grid, parabola),
    its standard deviation from the profile's curvature; the grid and the profile."""
    step = 1e-3
    grid = np.arange(0.0, cfg.max_latency + step / 2, step)
    rss = np.full(len(grid), np.inf)
    for i, L in enumerate(grid):
        f = _fit_at(data, belief, segs, float(L), cfg, with_dir)
        if f is not None:
            rss[i] = float(f.residuals @ f.residuals)
    i = int(np.argmin(rss))
    if not np.isfinite(rss[i]) or i in (0, len(grid) - 1) or not np.all(
            np.isfinite(rss[i - 1:i + 2])):
        return math.nan, math.inf, grid, rss
    y0, y1, y2 = rss[i - 1], rss[i], rss[i + 1]
    den = y0 - 2 * y1 + y2
    L = float(grid[i] + step * np.clip(0.5 * (y0 - y2) / den, -1.0, 1.0)) if den > 0 else \
        float(grid[i])
    f = _fit_at(data, belief, segs, L, cfg, with_dir)
    n = f.residuals.size
    n_par = 2 + sum(1 for a in (0, 1) if any(s[0] == a for s in segs)) + 2 * len(segs) + 1
    s2 = float(f.residuals @ f.residuals) / max(n - n_par, 1)
    curv = den / step**2
    sd = math.sqrt(2.0 * s2 * ar1_inflation(f.residuals) / curv) if curv > 0 else math.inf
    return L, sd, grid, rss


def _widen(e: Estimate, lo_alt: float, hi_alt: float, sd: float) -> Estimate:
    """``e`` with half the spread between its values at the delay's interval ends and a
    model error ``sd`` added in quadrature to each half-width."""
    v = float(e.value)
    extra = math.hypot(0.5 * abs(hi_alt - lo_alt), 1.96 * sd)
    return Estimate(v, (v - math.hypot(v - e.ci95[0], extra),
                        v + math.hypot(e.ci95[1] - v, extra)))


def fit_run_log(run_dir: str | Path, config: LogFitConfig | None = None,
                model_error: dict[str, float] | None = None) -> Any:
    """Fit what a closed-loop run's log allows (see the module docstring).

    Parameters
    ----------
    run_dir : str or Path
        A run folder (``log.csv``, ``config.toml`` with ``[params]``).
    config : LogFitConfig, optional
    model_error : dict, optional
        Model-error standard deviations (default :data:`LOG_MODEL_ERROR`; ``{}``: the
        fit's own intervals, as their calibration needs).

    Returns
    -------
    ballplate.identify.Identification
        ``camera.latency``; when the ball moved both ways along an axis
        ``ball.inertia_ratio``, and when also along both axes
        ``imperfections.level_offset`` and ``imperfections.rolling_resistance``; the rest
        in ``not_fitted`` with the reason.

    Raises
    ------
    RunLogError
        Not a run folder, a column missing, too short a run, no motion to fit.

    Examples
    --------
    >>> fit_run_log("no/such/run")
    Traceback (most recent call last):
    ...
    ballplate.identify_log.RunLogError: no/such/run: not a run folder (no log.csv); ...

    A run to fit: ``ballplate simulate --target 0,0 --trajectory square:50,4 --out r``,
    then ``fit_run_log("r").to_json()`` (``tests/test_identify_log.py``).
    """
    from ballplate.identify import ADOPTABLE, Identification

    cfg = config or LogFitConfig()
    me = LOG_MODEL_ERROR if model_error is None else model_error
    data, belief = read_run(run_dir)
    log = Path(run_dir) / "log.csv"
    t = data["t_s"]
    if t[-1] - t[0] < cfg.min_duration:
        raise RunLogError(f"{log}: the run lasts {t[-1] - t[0]:.2f} s; at least "
                          f"{cfg.min_duration:.0f} s of closed loop are needed")
    segs = [s for s in moving_segments(t, data["x_meas_m"], data["y_meas_m"], data["found"],
                                       cfg)
            if t[s[1]] - cfg.max_latency - 0.05 >= t[0]]  # the tilt before it is logged
    if not segs:
        raise RunLogError(f"{log}: the ball never moved: no {cfg.min_frames} frames in a row "
                          f"faster than {1e3 * cfg.min_speed:.0f} mm/s (x_meas_m, y_meas_m); "
                          "fit a run with a move or a trajectory")
    both = [a for a in (0, 1) if {np.sign(s[3]) for s in segs if s[0] == a} == {-1.0, 1.0}]
    with_dir = bool(both)
    L, sd_L, grid, rss = _profile(data, belief, segs, cfg, with_dir)
    if not math.isfinite(L) or not math.isfinite(sd_L):
        raise RunLogError(f"{log}: the ball's motion does not fix the delay between the "
                          "tilt (alpha_rad, beta_rad) and the located ball; fit a longer run")
    sd_L = math.hypot(sd_L, me.get("camera.latency", 0.0))
    fits = [_fit_at(data, belief, segs, L + d, cfg, with_dir) for d in (0.0, -1.96 * sd_L,
                                                                         1.96 * sd_L)]
    if any(f is None for f in fits):
        raise RunLogError(f"{log}: the delay's interval leaves the log; fit a longer run")
    f0, fl, fh = fits
    est: dict[str, Estimate] = {"camera.latency": Estimate(L, (L - 1.96 * sd_L,
                                                               L + 1.96 * sd_L))}
    k0 = inertia_ratio(f0.gain, belief.g)
    kw = _widen(k0, inertia_ratio(fl.gain, belief.g).value,
                inertia_ratio(fh.gain, belief.g).value, me.get("ball.inertia_ratio", 0.0))
    not_fitted: dict[str, str] = {}
    if not with_dir:
        not_fitted["ball.inertia_ratio"] = (
            "not identified: the ball moved one way only along each axis (a single move); "
            "on such runs the ratio came out 9-18 % high, outside its interval "
            "(docs/identify.md), so it is fitted from runs where the ball goes both ways")
    elif kw.ci95[0] > 2.0 / 3.0:
        not_fitted["ball.inertia_ratio"] = (
            f"not identified: the fit's interval [{kw.ci95[0]:.3f}, {kw.ci95[1]:.3f}] lies "
            "above 2/3, the largest a ball can have: eq. 4 does not fit this run")
    else:  # a ball's I / (m r^2) lies in (0, 2/3] (a thin shell's 2/3): the file's bounds

        def clip(v: float) -> float:
            return min(max(float(v), 1e-6), 2.0 / 3.0)

        est["ball.inertia_ratio"] = Estimate(clip(kw.value), (clip(kw.ci95[0]),
                                                              clip(kw.ci95[1])))
    axes = sorted({s[0] for s in segs})
    if with_dir and axes == [0, 1]:
        mu = _widen(f0.rolling_resistance, fl.rolling_resistance.value,
                    fh.rolling_resistance.value, me.get("imperfections.rolling_resistance",
                                                        0.0))
        est["imperfections.rolling_resistance"] = Estimate(
            max(mu.value, 0.0), (max(mu.ci95[0], 0.0), max(mu.ci95[1], 0.0)))
        m_o = me.get("imperfections.level_offset", 0.0)
        ox, oy = (_widen(f0.offsets[i], fl.offsets[i].value, fh.offsets[i].value, m_o)
                  for i in (0, 1))  # beta's offset drives x, -alpha's drives y
        est["imperfections.level_offset"] = Estimate(
            (-oy.value, ox.value), ((-oy.ci95[1], -oy.ci95[0]), ox.ci95))
    else:
        why = ("not identified: the ball moved one way only along each axis (a single move), "
               "so the level offset and the rolling resistance push it alike; at rest it "
               "holds at any slope within the static tilt, so rest gives the offset only to "
               "+- imperfections.static_tilt") if not with_dir else (
               "not identified: the ball moved along one axis only")
        not_fitted["imperfections.level_offset"] = why
        not_fitted["imperfections.rolling_resistance"] = why
    reasons = {
        "camera.latency_jitter": "not identified: a frame's delay is not seen apart from the "
        "located ball's noise in a closed-loop log (identify's plate markers measure it)",
        "imperfections.static_tilt": "not identified: it needs a breakaway test (a slowly "
        "rising tilt on a resting ball)",
    }
    for key in ("motor.inertia", "imperfections.motor_gain_error",
                "imperfections.motor_dead_zone", "imperfections.backlash"):
        reasons[key] = ("not identified: a closed-loop run's commands are small and smooth, "
                        "so the motor's gain, dead zone and backlash trade off; identify's "
                        "replay fit on such a log missed the truth (docs/identify.md)")
    for key in ADOPTABLE:
        if key not in est and key not in not_fitted:
            not_fitted[key] = reasons.get(key, "not identified from a run log")
    data_out = {"segments": segs, "latency_grid": grid, "latency_rss": rss, "roll_fit": f0,
                "run_dir": str(run_dir)}
    return Identification(est, not_fitted, data_out, belief)


__all__ = [
    "LOG_MODEL_ERROR",
    "LogFitConfig",
    "REQUIRED",
    "RunLogError",
    "fit_run_log",
    "moving_segments",
    "read_run",
]
