"""Robust tuning: gains chosen over what the rig might really be, with their margins.

``tune`` designs the paper's PID and the default controller (LQR) for a rig whose
parameters are known to within intervals: the identified values with their 95 %
intervals (``ballplate identify --json``: ``{"camera.latency": {"value": v, "ci95":
[lo, hi]}, ...}``, per-axis values as two-element lists), or, without them,
:data:`DEFAULT_UNCERTAINTY` (issue 12's mismatch ranges).  The belief is the rig's
parameters with the identified values; ``samples`` plants are drawn from the
intervals (a normal of standard deviation half-interval / 1.96 per key and axis,
clipped to the interval; the default ranges as in a sweep spec, ``ballplate.sweep``).

Each controller has a few tuning knobs, searched on a small grid around its design:

* PID: the bandwidth ``w`` of the pole placement (x 0.85, 1, 1.15 of
  :func:`~ballplate.control.design.design_outer_pid`'s) and the integral pole ratio
  ``alpha`` (0.3, 0.45, 0.6);
* LQR: the position and integral Bryson scales (x 1, 1.4 and x 0.7, 1, 1.4; a fast-path
  tune x 0.7, 1, 1.4 for both), the tilt
  command's (``input``, x 1, 2: a stiffer loop, less overshoot on a slow ball and a
  late camera, at the price of more noise in the command) and the step's minimum-jerk
  time (``step_time``, x 1, 1.1, 1.2; a fast-path tune x 1, 1.1: less overshoot on a
  slow ball, a slower arrival).

Every candidate runs the same sampled plants (common random numbers: sample ``i``'s
plant and seed depend only on ``(seed, i)``), and ``corners`` plants at corners of
the uncertainty's box (:func:`corner_specs`, a balanced design), on the three Table 2
moves, fast path or (``vision``) with the camera in the loop, and is scored by its worst sample: the
largest of ``error / E``, ``settling / S`` and ``overshoot / O`` (issue 12's targets:
PID E = 1 mm, S = 3 s, O = 10 %; LQR E = 0.3 mm, S = 1.5 s, O = 5 %; a failed or
never-settled move scores infinity).  The lowest score wins; the design's own gains
are one of the candidates, so tuning never scores worse than not tuning on the samples
it ran.

Margins (:func:`pid_margins`, :func:`lqr_margins`, python-control's ``margin``): the
gain margin, the phase margin and the delay margin ``PM / w_c`` (the extra delay the
loop tolerates before it is unstable, s) of the loop broken at the plant input.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import UserError
from ballplate.model.params import RigParams
from ballplate.sweep import Distribution, SweepSpec, spec_from_dict


class IdentifiedError(UserError):
    """A bad ``identify --json`` file: names the file and the key."""


DEFAULT_UNCERTAINTY: dict[str, dict[str, Any]] = {
    "camera.latency": {"uniform": [0.02, 0.08]},
    "imperfections.rolling_resistance": {"uniform": [0.5, 3.0], "relative": True},
    "imperfections.static_tilt": {"uniform": [0.5, 3.0], "relative": True},
    "ball.inertia_ratio": {"choice": [0.4, 0.6666666]},
    "imperfections.motor_gain_error": {"uniform": [-0.1, 0.1]},
    "calibration.noise_px": {"choice": [1.0]},
}
"""What ``tune`` assumes without ``--identified`` (sweep-spec ``[params]`` form): latency
20-80 ms, friction (rolling resistance and static tilt) x0.5-3, a solid or a hollow ball,
motor gain +-10 % per axis, 1 px calibration noise (issue 12's mismatch sweep)."""

TARGETS = {"pid": (1.0, 3.0, 10.0), "lqr": (0.3, 1.5, 5.0)}
"""Score normalisers per controller: final error (mm), settling (s), overshoot (%)."""

PID_GRID = {"omega": (0.85, 1.0, 1.15), "alpha": (0.3, 0.45, 0.6)}
LQR_GRID = {"pos": (1.0, 1.4), "integral": (0.7, 1.0, 1.4), "input": (1.0, 2.0),
            "step_time": (1.0, 1.1, 1.2)}
"""Factors on :class:`~ballplate.control.lqr.LQRWeights`' scales and on the step's
minimum-jerk time (``step_time``, the ``[controller.lqr]`` key; 1 s by design).  ``input``
x2 (a cheaper tilt command, a stiffer loop) takes the overshoot of a hollow ball at 70-80 ms
(believed 0.49 and 57 ms) from 8.6 to 5.6 % with the camera in the loop; on the fast
path's 0.25 mm noise it costs 0.84 mm (docs/robust.md).  ``step_time`` x1.1 asks a ball
slower or later than believed for 17 % less acceleration: on the 24 worst plants of the
camera-in-the-loop sweep (with the rest low-pass's dwell) the worst overshoot fell from
5.5 to 4.1 %, the settling of the quickest plants rising from 1.08 to at most 1.28 s
(docs/robust.md, "The rest low-pass waits").  ``step_time`` x1.2 (assumption: the late
hollow balls, 68-80 ms believed 57, are the tail of every 200-plant set with the 1.1 s
step, 4.0-5.2 % of overshoot, and 16 tune plants cannot tell 1.1 from 1.2 s without it
in the grid): on the 24 worst plants of the seed 2 sweep it took the worst overshoot from
5.23 to 3.82 % (with the integral x0.7 the tune then chooses), the worst settling from 1.24
to 1.32 s (docs/robust.md, "The late hollow tail"); on the full sweeps the late hollow
balls fell to at most 3.2-3.7 % on seeds 0-2 and the early solid balls (20-32 ms) became
the tail with that integral (seed 1: 5.3 %, a miss; integral x1.4 with the 1.2 s step,
scored 0.007 worse on the 16 plants, kept them at 1.5-4.0 %).  ``pos`` x0.7 is left out
of this grid (a camera-in-the-loop tune's): with ``input`` x2 and the 1.1 s step it won on 16 plants
(score 0.94) and failed on 22 of the 200 (solid balls at 20-31 ms: the stiffer loop
swings under the rest low-pass, settling in up to 4.6 s, 6.6 % overshoot), where
``pos`` x1 with the same other knobs met every target on those plants."""
LQR_GRID_FAST = {**LQR_GRID, "pos": (0.7, 1.0, 1.4), "input": (1.0,), "step_time": (1.0, 1.1)}
"""The LQR grid a fast-path tune searches by default: without ``input`` x2 (and without
``step_time`` x1.2, which was measured only with the camera in the loop).  Chosen on 16
fast-path plants it failed on 200 (27.6 % overshoot, a plant that never settles,
docs/robust.md): the fast path's assumed noise, 50x the simulated camera's, is not a
basis for a stiffer loop.  Tune with ``vision`` to search it."""


# ---- the uncertainty ---------------------------------------------------------------------------
def load_identified(path: str | Path, belief: RigParams) -> tuple[RigParams, tuple]:
    """The belief with the identified values and their intervals as distributions.

    Raises
    ------
    IdentifiedError
        Missing file, bad JSON, an entry without ``value``/``ci95``, a value outside
        its interval, or a key the parameter file does not have.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise IdentifiedError(f"{p}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise IdentifiedError(f"{p}: bad JSON ({exc.msg}, line {exc.lineno})") from None
    return identified_uncertainty(data, belief, str(p))


def identified_uncertainty(data: Any, belief: RigParams, source: str = "<identified>"
                           ) -> tuple[RigParams, tuple[Distribution, ...]]:
    """:func:`load_identified` of parsed JSON.

    Examples
    --------
    >>> b, d = identified_uncertainty({"camera.latency": {"value": 0.05, "ci95": [0.046, 0.054]}},
    ...                               RigParams())
    >>> b.camera.latency, d[0].kind, round(d[0].args[1], 4)   # s; a normal of std 2 ms
    (0.05, 'normal', 0.002)

    Derived keys of ``ballplate identify --json`` (``motor.time_constant``) are skipped:
    their parameter (``motor.inertia``) is in the file beside them.
    """
    from ballplate.errors import ParamsError
    from ballplate.identify import DERIVED

    if not isinstance(data, dict) or not data:
        raise IdentifiedError(f"{source}: expected an object keyed by dotted parameter keys")
    values, dists = {}, []
    for key, entry in data.items():
        if key in DERIVED:  # reported beside its parameter (motor.time_constant: motor.inertia)
            continue
        if not (isinstance(entry, dict) and "value" in entry and "ci95" in entry):
            raise IdentifiedError(f"{source}: '{key}' needs {{\"value\": ..., \"ci95\": "
                                  "[lo, hi]}")
        v, ci = entry["value"], entry["ci95"]
        per_axis = isinstance(v, list)
        vs = v if per_axis else [v]
        cis = ci if per_axis else [ci]
        ok = (len(vs) in (1, 2) and len(cis) == len(vs) and all(
            isinstance(c, list) and len(c) == 2 and all(isinstance(x, int | float) for x in c)
            and isinstance(x0, int | float) and c[0] <= x0 <= c[1]
            for x0, c in zip(vs, cis, strict=True)))
        if not ok:
            raise IdentifiedError(f"{source}: '{key}': value must lie in ci95 = [lo, hi] "
                                  "(per axis: lists of two)")
        values[key] = [float(x) for x in vs] if per_axis else float(v)
        sd = tuple((float(c[1]) - float(c[0])) / (2 * 1.96) for c in cis)
        axes = tuple((float(x), s, float(c[0]), float(c[1]))
                     for x, s, c in zip(vs, sd, cis, strict=True))
        dists.append(Distribution(key, "normal", (float(vs[0]), sd[0]),
                                  axes_args=axes if per_axis else (),
                                  clip=(float(cis[0][0]), float(cis[0][1]))))
    try:
        new = belief.with_values(values, source=source)
    except ParamsError as exc:
        raise IdentifiedError(str(exc)) from None
    return new, tuple(dists)


def uncertainty_spec(dists: Sequence[Distribution] | None, belief: RigParams,
                     samples: int, seed: int, controller: str, duration: float = 8.0,
                     vision: bool = False) -> SweepSpec:
    """The sweep spec of ``samples`` plants from ``dists`` (None: :data:`DEFAULT_UNCERTAINTY`),
    the three Table 2 moves, fast path (``vision``: the camera in the loop)."""
    base = spec_from_dict({"sweep": {"controller": controller, "moves": "table2",
                                     "duration_s": duration, "samples": samples,
                                     "seed": seed, "vision": bool(vision)},
                           "params": DEFAULT_UNCERTAINTY if dists is None else {}},
                          "tune", belief)
    return base if dists is None else replace(base, params=tuple(dists))


def ends(d: Distribution) -> tuple[float, float]:
    """The ends of one key's range: a uniform's bounds, a choice's smallest and largest value,
    a normal's clip (without one, mean +- 1.96 std); per axis, the widest over the axes.

    Examples
    --------
    >>> ends(Distribution("ball.inertia_ratio", "choice", (0.4, 0.6666666, 0.5)))
    (0.4, 0.6666666)
    >>> ends(Distribution("camera.latency", "normal", (0.05, 0.002), clip=(0.046, 0.054)))
    (0.046, 0.054)
    """
    if d.axes_args:
        return (min(a[2] for a in d.axes_args), max(a[3] for a in d.axes_args))
    if d.clip is not None:
        return (float(d.clip[0]), float(d.clip[1]))
    if d.kind == "normal":
        return (d.args[0] - 1.96 * d.args[1], d.args[0] + 1.96 * d.args[1])
    return (float(min(d.args)), float(max(d.args)))


def _axes(d: Distribution) -> int:
    """How many values the key takes (2 for a per-axis parameter such as the motors')."""
    from ballplate.sweep import PSEUDO_KEYS

    if d.axes_args:
        return len(d.axes_args)
    if d.key in PSEUDO_KEYS:
        return 1
    node: Any = RigParams().to_dict()
    for part in d.key.split("."):
        node = node[part]
    return 2 if isinstance(node, list | tuple) else 1


def corner_design(columns: int, corners: int, seed: int) -> np.ndarray:
    """Which end (0: low, 1: high) each of ``columns`` factors takes on each of ``corners``
    plants: a balanced two-level design, ``corners x columns`` of 0/1.

    Every column has its low and its high end equally often (one more of one end when
    ``corners`` is odd).  When ``corners`` is a power of two larger than ``columns`` the
    columns are distinct columns of the Sylvester Hadamard matrix (``scipy.linalg.
    hadamard``) other than the first: a two-level orthogonal array of strength 2, so every
    pair of factors also takes each of its four end combinations on ``corners / 4`` plants
    (e.g. the earliest camera with the solid ball, and the latest with the hollow one).
    Otherwise each column is a balanced sequence shuffled on its own.  Which Hadamard
    columns, their signs and the shuffles come from ``seed``.

    Examples
    --------
    >>> d = corner_design(5, 8, 0)
    >>> d.shape, d.sum(axis=0).tolist()                 # every column: 4 low, 4 high
    ((8, 5), [4, 4, 4, 4, 4])
    >>> int((d[:, 0] & d[:, 1]).sum())                  # both high together on 8 / 4 plants
    2
    >>> corner_design(3, 5, 0).sum(axis=0).tolist() in ([2, 2, 2], [2, 2, 3], [2, 3, 2],
    ...     [3, 2, 2], [2, 3, 3], [3, 2, 3], [3, 3, 2], [3, 3, 3])
    True
    """
    from scipy.linalg import hadamard

    rng = np.random.default_rng(seed)
    n, m = int(corners), int(columns)
    if n >= 2 and n & (n - 1) == 0 and m <= n - 1:
        cols = rng.choice(np.arange(1, n), size=m, replace=False)
        signs = rng.choice((-1, 1), size=m)
        return (hadamard(n)[:, cols] * signs > 0).astype(int)
    out = np.empty((n, m), int)
    for j in range(m):
        out[:, j] = rng.permutation((np.arange(n) + rng.integers(0, 2)) % 2)
    return out


def corner_specs(spec: SweepSpec, corners: int) -> tuple[SweepSpec, ...]:
    """``corners`` plants at corners of the uncertainty box, one single-plant spec each:
    every key (and axis) at one end of its range (:func:`ends`), the ends chosen by a
    balanced design (:func:`corner_design`, seed ``spec.seed + 1``; corner ``i``'s run seed
    from ``spec.seed + 1 + i``): each key's and axis's low and high ends on half the
    plants each and, with 4, 8, 16... corners (more than the keys' axes), every pair of
    keys at each of its four end combinations equally often.

    The worst plants of a sweep are at the box's corners (the latest loop with the
    slowest ball, the stickiest plate; the earliest loop with the quickest ball): a few
    random samples rarely reach them, and coin flips per key leave some end combinations
    out of a small set (assumption: a balanced design represents the tail of a 200-plant
    sweep better than the same number of coin-flip corners, docs/robust.md, "Balanced
    corners").

    Examples
    --------
    >>> s = uncertainty_spec(None, RigParams(), 4, 0, "lqr")
    >>> c = corner_specs(s, 4)
    >>> len(c), c[0].samples, [x.seed for x in c], c[0].params[0].kind
    (4, 1, [1, 2, 3, 4], 'choice')
    >>> sorted(x.params[0].args[0] for x in c)   # latency, s: each end on two plants
    [0.02, 0.02, 0.08, 0.08]
    """
    cols = [(k, a) for k, d in enumerate(spec.params) for a in range(_axes(d))
            if ends(d)[0] != ends(d)[1]]
    design = corner_design(len(cols), corners, spec.seed + 1)
    out = []
    for i in range(int(corners)):
        params = []
        for k, d in enumerate(spec.params):
            e = ends(d)
            v = [e[int(design[i, cols.index((k, a))])] if (k, a) in cols else e[0]
                 for a in range(_axes(d))]
            if len(v) == 1:
                params.append(Distribution(d.key, "choice", (v[0],), d.relative, d.told))
            else:  # per axis: a normal of no spread at each axis's end
                params.append(Distribution(d.key, "normal", (v[0], 0.0), d.relative, d.told,
                                           axes_args=tuple((x, 0.0, x, x) for x in v)))
        out.append(replace(spec, params=tuple(params), samples=1, seed=spec.seed + 1 + i))
    return tuple(out)


# ---- candidates and scores ---------------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    """Gains to try: the controller, its knob values, the rig-file overrides they give."""

    controller: str
    knobs: tuple[tuple[str, float], ...]
    gains: Any

    def label(self) -> str:
        return ", ".join(f"{k} x{v:g}" if k != "alpha" else f"alpha {v:g}"
                         for k, v in self.knobs)


def pid_candidates(belief: RigParams, grid: dict[str, Sequence[float]] | None = None
                   ) -> list[Candidate]:
    """The PID's bandwidth x integral-ratio grid (the design's own gains first)."""
    from ballplate.control.design import design_outer_pid, outer_pid_gains
    from ballplate.control.registry import PID_TABLE, GainOverrides

    grid = grid or PID_GRID
    w0 = design_outer_pid(belief).omega
    out = []
    for a in grid["alpha"]:
        for f in grid["omega"]:
            g = outer_pid_gains(belief, w0 * f, alpha=a)
            gains = GainOverrides.from_dict(
                {"pid": {k: float(getattr(g, k)) for k in PID_TABLE.key_names}})
            out.append(Candidate("pid", (("omega", float(f)), ("alpha", float(a))), gains))
    out.sort(key=lambda c: c.knobs != (("omega", 1.0), ("alpha", 0.3)))
    return out


def lqr_candidates(belief: RigParams, grid: dict[str, Sequence[float]] | None = None
                   ) -> list[Candidate]:
    """The grid of factors on the LQR's Bryson scales (:class:`~ballplate.control.lqr.
    LQRWeights`; the keys of ``grid``, default :data:`LQR_GRID`: position x integral x
    input), the default weights first.

    Examples
    --------
    >>> c = lqr_candidates(RigParams(), {"pos": (1.0, 0.7), "input": (1.0, 2.0)})
    >>> [x.label() for x in c]
    ['pos x1, input x1', 'pos x1, input x2', 'pos x0.7, input x1', 'pos x0.7, input x2']
    """
    import itertools

    from ballplate.control.registry import LQR_TABLE, GainOverrides

    grid = grid or LQR_GRID
    w = LQR_TABLE.default_values(belief)  # the Bryson scales and the step time
    out = []
    for fs in itertools.product(*grid.values()):
        knobs = tuple((k, float(f)) for k, f in zip(grid, fs, strict=True))
        g = {**w, **{k: w[k] * f for k, f in knobs}}
        out.append(Candidate("lqr", knobs, GainOverrides.from_dict({"lqr": g})))
    out.sort(key=lambda c: any(f != 1.0 for _, f in c.knobs))
    return out


def score(rows: Sequence[dict[str, Any]], controller: str) -> float:
    """Worst sample's largest normalised figure (see the module docstring); lower is better.

    Examples
    --------
    >>> score([{"final_error_mm": 0.15, "settling_s": 0.9, "overshoot_pct": 1.0,
    ...         "failure": ""}], "lqr")
    0.6
    >>> score([{"final_error_mm": 0.1, "settling_s": float("nan"), "overshoot_pct": 0.0,
    ...         "failure": ""}], "lqr")
    inf
    """
    e, s, o = TARGETS[controller]
    worst = 0.0
    for r in rows:
        figs = (r["final_error_mm"] / e, r["settling_s"] / s, r["overshoot_pct"] / o)
        if r["failure"] or any(not math.isfinite(x) for x in figs):
            return math.inf
        worst = max(worst, *figs)
    return round(worst, 6)


# ---- margins -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Margins:
    """Stability margins of a loop broken at the plant input.

    Attributes
    ----------
    gain : float
        Upward gain margin, a factor > 1 (inf: none).
    gain_lower : float
        Downward gain margin, a factor < 1 (0: none), for a loop that is unstable
        open (integral action on a double integrator).
    phase_deg : float
        Phase margin, deg (the smallest over the gain crossovers).
    crossover : float
        Its gain crossover frequency, rad/s.
    delay_s : float
        Delay margin, the smallest ``PM / w_c`` over the crossovers: extra delay
        the loop tolerates, s.
    """

    gain: float
    gain_lower: float
    phase_deg: float
    crossover: float
    delay_s: float

    def to_json(self) -> dict[str, float | None]:
        def db(x):
            return round(20 * math.log10(x), 2) if 0 < x < math.inf else None
        return {"gain_margin_db": db(self.gain), "gain_margin_lower_db": db(self.gain_lower),
                "phase_margin_deg": round(self.phase_deg, 2),
                "crossover_rad_s": round(self.crossover, 4),
                "delay_margin_ms": round(self.delay_s * 1e3, 1)}

    def text(self) -> str:
        j = self.to_json()
        gm = "none" if j["gain_margin_db"] is None else f"{j['gain_margin_db']:+.1f} dB"
        low = "" if j["gain_margin_lower_db"] is None else f" / {j['gain_margin_lower_db']:+.1f} dB"
        return (f"gain margin {gm}{low}, phase margin {self.phase_deg:.1f} deg at "
                f"{self.crossover:.2f} rad/s, delay margin {self.delay_s * 1e3:.0f} ms")


def _margins(loop) -> Margins:
    import control

    gm, pm, _, _, wgc, _ = control.stability_margins(loop, returnall=True)
    gm = np.atleast_1d(np.asarray(gm, float))
    up = gm[gm > 1.0]
    low = gm[(gm < 1.0) & (gm > 0.0)]
    pm = np.atleast_1d(np.asarray(pm, float))
    wgc = np.atleast_1d(np.asarray(wgc, float))
    if len(pm) == 0:
        return Margins(float(up.min()) if len(up) else math.inf,
                       float(low.max()) if len(low) else 0.0, math.inf, math.nan, math.inf)
    delays = np.radians(pm) / wgc
    j = int(np.argmin(pm))
    return Margins(float(up.min()) if len(up) else math.inf,
                   float(low.max()) if len(low) else 0.0, float(pm[j]), float(wgc[j]),
                   float(delays.min()))


def pid_margins(params: RigParams, gains: Any, pade_order: int = 6) -> Margins:
    """Margins of the outer PID loop of axis x: ``C(s) k / s^2 / (tau_i s + 1) e^{-sL}``.

    ``C`` the PID of eq. 16 with its derivative filter, ``k / s^2`` the ball
    (eq. 4), the closed inner loop as its first-order equivalent
    (:func:`~ballplate.control.design.inner_time_constant`) and ``L`` the camera
    latency plus half a frame, as a Pade approximant.

    Examples
    --------
    >>> from ballplate.control.registry import GainOverrides
    >>> print(pid_margins(RigParams(), GainOverrides()).text())
    gain margin ... phase margin 35.3 deg at 4.22 rad/s, delay margin 146 ms
    """
    import control

    from ballplate.control.design import inner_time_constant
    from ballplate.control.registry import PID_TABLE
    from ballplate.model.linear import ball_gain

    g = {k: v[0] for k, v in gains.values(PID_TABLE, params).items()}
    s = control.tf("s")
    C = g["kp"] + g["ki"] / s + g["kd"] * s / (g["tf"] * s + 1)
    k = ball_gain(params)
    tau = inner_time_constant(params)
    L = params.camera.latency + 0.5 * params.camera.period
    num, den = control.pade(L, pade_order)
    return _margins(C * k / s**2 / (tau * s + 1) * control.tf(num, den))


def lqr_margins(params: RigParams, gains: Any) -> Margins:
    """Margins of the LQR's discrete loop ``K (zI - A)^-1 B`` on its design model (the state
    fed back exactly: the Kalman filter's latency compensation taken as perfect), at the
    camera period.

    Examples
    --------
    >>> from ballplate.control.registry import GainOverrides
    >>> m = lqr_margins(RigParams(), GainOverrides())
    >>> print(m.text())
    gain margin none / -22.5 dB, phase margin 61.1 deg at 12.13 rad/s, delay margin 88 ms
    """
    import control

    from ballplate.control.lqr import LQRWeights, design_lqr
    from ballplate.control.registry import LQR_TABLE

    scales = gains.values(LQR_TABLE, params)
    scales.pop("step_time")  # the reference's shaping: not in the loop
    d = design_lqr(params, LQRWeights(**scales))
    loop = control.ss(d.A, d.B, d.K, np.zeros((1, 1)), d.dt)
    return _margins(loop)


MARGINS: dict[str, Callable[[RigParams, Any], Margins]] = {"pid": pid_margins,
                                                           "lqr": lqr_margins}
CANDIDATES: dict[str, Callable[..., list[Candidate]]] = {"pid": pid_candidates,
                                                         "lqr": lqr_candidates}


# ---- the search --------------------------------------------------------------------------------
@dataclass
class Tuned:
    """One controller's result: the chosen candidate, its score and figures, all scores."""

    controller: str
    chosen: Candidate
    score: float
    default_score: float
    figures: dict[str, Any]
    nominal: dict[str, Any]
    margins: Margins
    default_margins: Margins
    scores: list[tuple[str, float]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"controller": self.controller, "knobs": dict(self.chosen.knobs),
                "gains": self.chosen.gains.to_dict(),
                "score": _finite(self.score), "default_score": _finite(self.default_score),
                "predicted": self.figures, "nominal": self.nominal,
                "margins": self.margins.to_json(),
                "default_margins": self.default_margins.to_json(),
                "candidates": [{"knobs": k, "score": _finite(s)} for k, s in self.scores]}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _figures(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    def worst(m):
        v = np.array([r[m] for r in rows], float)
        return None if np.any(~np.isfinite(v)) else round(float(v.max()), 4)
    return {"samples": len(rows), "worst_error_mm": worst("final_error_mm"),
            "worst_settling_s": worst("settling_s"), "worst_overshoot_pct": worst("overshoot_pct"),
            "median_error_mm": round(float(np.median([r["final_error_mm"] for r in rows])), 4),
            "ball_lost": sum(bool(r["ball_lost"]) for r in rows),
            "failures": sum(bool(r["failure"]) for r in rows)}


@dataclass(frozen=True)
class _Batch:
    """Job ``c * n + k``: candidate ``c``'s gains on the ``k``-th of the ``n`` samples of all
    the specs, one after the other (one pool for all)."""

    specs: tuple[SweepSpec, ...]
    belief: RigParams
    gains: tuple[Any, ...]

    def __call__(self, j: int) -> dict[str, Any]:
        from ballplate.sweep import run_sample

        c, k = divmod(j, sum(s.samples for s in self.specs))
        part = 0
        while k >= self.specs[part].samples:
            k -= self.specs[part].samples
            part += 1
        row = run_sample(self.specs[part], self.belief, k, self.gains[c])
        return {**row, "candidate": c} | ({"part": part} if len(self.specs) > 1 else {})


def evaluate(spec: SweepSpec | Sequence[SweepSpec], belief: RigParams, gains: Sequence[Any],
             workers: int = 1, engine: str = "local") -> list[list[dict[str, Any]]]:
    """The rows (by sample) of ``spec``'s samples run with each of ``gains``, in memory.

    With several specs (the random plants and :func:`corner_specs`'), their samples one
    after the other, each row with ``"part"``: the index of its spec."""
    from ballplate.sweep import engines

    specs = (spec,) if isinstance(spec, SweepSpec) else tuple(spec)
    n = sum(s.samples for s in specs)
    out: list[list[dict[str, Any]]] = [[] for _ in gains]
    for row in engines.load(engine)(_Batch(specs, belief, tuple(gains)), range(n * len(gains)),
                                    workers):
        out[row.pop("candidate")].append(row)
    return [sorted(r, key=lambda r: (r.get("part", 0), r["sample"])) for r in out]


def tune(belief: RigParams, dists: Sequence[Distribution] | None = None, samples: int = 12,
         seed: int = 0, controllers: Sequence[str] = ("pid", "lqr"), workers: int = 1,
         grids: dict[str, dict[str, Sequence[float]]] | None = None, duration: float = 8.0,
         engine: str = "local", corners: int = 0, vision: bool = False) -> list[Tuned]:
    """Search each controller's knob grid for the lowest worst-case score (module docstring).

    Parameters
    ----------
    belief : RigParams
        What the controllers are designed from (the identified rig).
    dists : sequence of Distribution, optional
        The uncertainty; None: :data:`DEFAULT_UNCERTAINTY`.
    samples, seed : int
        Plants drawn per candidate (the same plants for every candidate) and their seed.
    workers, engine
        Where the runs go (``ballplate.sweep.engines``), all candidates in one pool.
    grids : dict, optional
        ``{"pid": {"omega": factors, "alpha": values}, "lqr": {"pos": factors,
        "integral": factors}}`` (default :data:`PID_GRID`, :data:`LQR_GRID` with
        ``vision``, else :data:`LQR_GRID_FAST`).
    duration : float
        Length of each Table 2 move, s.
    corners : int
        Plants at corners of the uncertainty box (:func:`corner_specs`) that every
        candidate also runs and is scored on, besides the ``samples`` random ones.
    vision : bool
        Run the candidates with the camera in the loop (rendered frames, the detector,
        the calibrated camera: the located position's real noise) instead of the fast
        path (the estimator's assumed 0.25 mm, which punishes stiff gains far more than
        the simulated camera's 0.005-0.02 mm does).
    """
    out = []
    grids = grids or {}
    for name in controllers:
        spec = uncertainty_spec(dists, belief, samples, seed, name, duration, vision)
        grid = grids.get(name)
        if grid is None and name == "lqr" and not vision:
            grid = LQR_GRID_FAST
        cands = CANDIDATES[name](belief, grid)
        specs = [spec, *(corner_specs(spec, corners) if corners > 0 else ())]
        all_rows = evaluate(specs, belief, [c.gains for c in cands], workers, engine)
        scores = [score(rows, name) for rows in all_rows]
        best = min(range(len(cands)), key=lambda j: (scores[j], j))
        c = cands[best]
        nominal_spec = replace(spec, params=(), samples=1)
        nominal = _figures(evaluate(nominal_spec, belief, [c.gains])[0])
        out.append(Tuned(name, c, scores[best], scores[0], _figures(all_rows[best]), nominal,
                         MARGINS[name](belief, c.gains),
                         MARGINS[name](belief, cands[0].gains),
                         [(dict(k.knobs), sc) for k, sc in zip(cands, scores, strict=True)]))
    return out


def merged_gains(tuned: Sequence[Tuned], base: Any = None) -> Any:
    """The rig file's gain overrides with every tuned table replaced."""
    from ballplate.control.registry import GainOverrides

    d = (base or GainOverrides()).to_dict()
    for t in tuned:
        d.update(t.chosen.gains.to_dict())
    return GainOverrides.from_dict(d)


def write_gains(rig_path: str | Path, gains: Any) -> None:
    """Store ``gains`` as the ``[controller.<table>]`` tables of the rig file at ``rig_path``
    (a new file if missing; the file is rewritten by ``save_rig``, with its comments
    regenerated)."""
    from ballplate.rig.rigfile import RigConfig, load_rig, save_rig

    p = Path(rig_path)
    rig = load_rig(p) if p.exists() else replace(RigConfig(), source=str(p))
    save_rig(replace(rig, controller=replace(rig.controller, gains=gains)), p, rig.params())


__all__ = [
    "DEFAULT_UNCERTAINTY",
    "TARGETS",
    "Candidate",
    "IdentifiedError",
    "Margins",
    "Tuned",
    "corner_design",
    "corner_specs",
    "ends",
    "evaluate",
    "identified_uncertainty",
    "lqr_candidates",
    "lqr_margins",
    "load_identified",
    "merged_gains",
    "pid_candidates",
    "pid_margins",
    "score",
    "tune",
    "uncertainty_spec",
    "write_gains",
]
