"""Reference trajectories for the ball: steps, circle, figure-8, square.

Every reference is a callable object ``ref(t) -> RefPoint`` giving the
position, velocity and acceleration (plate frame, m, m/s, m/s^2) at time
``t`` (s, from the start of the run).  The accelerations feed the
controllers' feedforward, so every trajectory here is twice differentiable
except the raw step (``smooth_time = 0``), whose derivatives are zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from ballplate import units


class RefPoint(NamedTuple):
    """Reference at one instant: position (m), velocity (m/s), acceleration (m/s^2), each (2,)."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class Reference(Protocol):
    """A reference trajectory: ``ref(t) -> RefPoint``."""

    def __call__(self, t: float) -> RefPoint:  # pragma: no cover - protocol
        ...


def _min_jerk(s: float) -> tuple[float, float, float]:
    """Quintic 10 s^3 - 15 s^4 + 6 s^5 and its first two derivatives, s in [0, 1]."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    s2 = s * s
    s3 = s2 * s
    return (
        10.0 * s3 - 15.0 * s3 * s + 6.0 * s3 * s2,
        30.0 * s2 - 60.0 * s3 + 30.0 * s3 * s,
        60.0 * s - 180.0 * s2 + 120.0 * s3,
    )


@dataclass(frozen=True)
class Step:
    """Point-to-point move from ``start`` to ``target`` (m), beginning at ``t0`` (s).

    With ``smooth_time = 0`` it is the paper's step r(t) (section 4): the
    reference jumps to the target at ``t0``.  With ``smooth_time = T > 0`` it
    follows the minimum-jerk quintic over T seconds (zero velocity and
    acceleration at both ends), which a controller with acceleration
    feedforward can follow without overshoot.

    Once at rest on the target (``t >= t0 + smooth_time``) every call returns the
    same :class:`RefPoint`, its arrays read-only (a loop asks for it every frame).

    Examples
    --------
    >>> Step((0.0, 0.0), (0.1, 0.0))(0.0).position   # the paper's step: at the target, m
    array([0.1, 0. ])
    >>> move = Step((0.0, 0.0), (0.1, 0.0), smooth_time=1.0)   # 100 mm in 1 s
    >>> ref = move(0.5)
    >>> ref.position, ref.velocity   # half way; peak speed 15/8 of 0.1 m/s, m and m/s
    (array([0.05, 0.  ]), array([0.1875, 0.    ]))
    >>> move(2.0).position, move(2.0).velocity   # at rest on the target
    (array([0.1, 0. ]), array([0., 0.]))
    >>> move(3.0) is move(2.0), move(2.0).position.flags.writeable   # one point, read-only
    (True, False)
    """

    start: tuple[float, float]
    target: tuple[float, float]
    smooth_time: float = 0.0
    t0: float = 0.0

    def __post_init__(self) -> None:
        if self.smooth_time < 0:
            raise ValueError(f"Step: smooth_time must be >= 0, got {self.smooth_time}")

    def __call__(self, t: float) -> RefPoint:
        tau = t - self.t0
        if tau >= self.smooth_time and tau >= 0:  # at rest on the target: the same point
            at_rest = self.__dict__.get("_at_rest")
            if at_rest is None:
                at_rest = self.__dict__["_at_rest"] = _read_only(self._point(tau))
            return at_rest
        return self._point(tau)

    def _point(self, tau: float) -> RefPoint:
        """The reference ``tau`` s after ``t0``."""
        # in Python floats, per axis: the same operations as on (2,) arrays, fewer of them
        (p0, p1), (q0, q1) = self.start, self.target
        p0, p1 = float(p0), float(p1)
        d0, d1 = float(q0) - p0, float(q1) - p1
        if self.smooth_time <= 0.0:
            s, ds, dds = (1.0 if tau >= 0 else 0.0), 0.0, 0.0
        else:
            T = self.smooth_time
            s, ds, dds = _min_jerk(tau / T)
            ds /= T
            dds /= T * T
        return RefPoint(np.array((p0 + s * d0, p1 + s * d1)), np.array((ds * d0, ds * d1)),
                        np.array((dds * d0, dds * d1)))


def _read_only(point: RefPoint) -> RefPoint:
    """``point`` with its arrays made read-only (a point handed out again and again)."""
    for a in point:
        a.flags.writeable = False
    return point


class _ClosedCurve:
    """A periodic shape around ``center``: a size times a unit shape, one lap per ``period``.

    Subclasses are frozen dataclasses with ``center``, their size field (named
    by ``_size_field``), ``period`` and ``ramp_time``, and give the unit shape
    and its two time derivatives in :meth:`_unit`.  With ``ramp_time`` > 0 the
    size grows from 0 along the minimum-jerk profile (:func:`_ramped`).
    """

    _size_field = "size"

    def __post_init__(self) -> None:
        if getattr(self, self._size_field) <= 0 or self.period <= 0:
            raise ValueError(f"{type(self).__name__}: {self._size_field} and period "
                             "must be positive")

    def _unit(self, w: float, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError  # pragma: no cover

    def __call__(self, t: float) -> RefPoint:
        p, v, a = self._unit(2.0 * math.pi / self.period, t)
        return _ramped(self.center, getattr(self, self._size_field), p, v, a, t, self.ramp_time)


@dataclass(frozen=True)
class Circle(_ClosedCurve):
    """Circle of ``radius`` (m) around ``center`` (m), one turn per ``period`` (s), anticlockwise.

    Starts at ``center + (radius, 0)``.  When ``ramp_time`` > 0 the radius
    grows from 0 with the minimum-jerk profile over that time, so the
    reference starts at the centre at rest.
    """

    center: tuple[float, float]
    radius: float
    period: float
    ramp_time: float = 0.0
    _size_field = "radius"

    def _unit(self, w: float, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c, s = math.cos(w * t), math.sin(w * t)
        p = np.array([c, s])
        return p, np.array([-s, c]) * w, -p * w * w


@dataclass(frozen=True)
class Figure8(_ClosedCurve):
    """Figure-8 (Gerono lemniscate as a Lissajous 1:2 curve) of half-width ``size`` (m).

    ``x = size sin(w t)``, ``y = (size / 2) sin(2 w t)`` around ``center``,
    one figure per ``period`` (s); it passes through the centre at t = 0.
    """

    center: tuple[float, float]
    size: float
    period: float
    ramp_time: float = 0.0

    def _unit(self, w: float, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.array([math.sin(w * t), 0.5 * math.sin(2 * w * t)]),
                np.array([w * math.cos(w * t), w * math.cos(2 * w * t)]),
                np.array([-w * w * math.sin(w * t), -2.0 * w * w * math.sin(2 * w * t)]))


@dataclass(frozen=True)
class Square:
    """Square of half-side ``size`` (m) around ``center``, one lap per ``period`` (s).

    Corners in order (+,+), (-,+), (-,-), (+,-); each side is a minimum-jerk
    move taking a quarter period, so the ball stops at every corner and the
    acceleration stays finite.  Starts at the corner (+size, +size).
    """

    center: tuple[float, float]
    size: float
    period: float

    def __post_init__(self) -> None:
        if self.size <= 0 or self.period <= 0:
            raise ValueError("Square: size and period must be positive")

    def __call__(self, t: float) -> RefPoint:
        corners = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
        q = self.period / 4.0
        k = math.floor(t / q)
        tau = t - k * q
        a0 = np.asarray(corners[k % 4]) * self.size
        a1 = np.asarray(corners[(k + 1) % 4]) * self.size
        s, ds, dds = _min_jerk(tau / q)
        d = a1 - a0
        return RefPoint(np.asarray(self.center, float) + a0 + s * d, ds / q * d, dds / q**2 * d)


def _ramped(center, size, p, v, a, t, ramp_time) -> RefPoint:
    """Scale a unit shape (p, v, a) by size, with an optional minimum-jerk ramp of the size."""
    c = np.asarray(center, float)
    if ramp_time <= 0.0:
        return RefPoint(c + size * p, size * v, size * a)
    s, ds, dds = _min_jerk(t / ramp_time)
    ds /= ramp_time
    dds /= ramp_time**2
    # product rule on size * s(t) * p(t)
    return RefPoint(
        c + size * s * p,
        size * (ds * p + s * v),
        size * (dds * p + 2.0 * ds * v + s * a),
    )


def parse_trajectory(spec: str, center: tuple[float, float]) -> Reference:
    """Build a trajectory from a CLI spec ``"circle:R,T"``, ``"figure8:R,T"`` or ``"square:R,T"``.

    Parameters
    ----------
    spec : str
        Kind, size R in **mm** and period T in s, e.g. ``"circle:50,8"``.
    center : tuple of float
        Centre of the trajectory, m.

    Raises
    ------
    ValueError
        With a one-line message naming the spec and what to fix.

    Examples
    --------
    >>> import math
    >>> ref = parse_trajectory("circle:50,8", (0.0, 0.0))   # R = 50 mm, T = 8 s
    >>> ref
    Circle(center=(0.0, 0.0), radius=0.05, period=8.0, ramp_time=0.0)
    >>> point = ref(1.3)
    >>> round(math.hypot(*point.position), 6)   # on the circle, m
    0.05
    >>> round(math.hypot(*point.velocity), 5), round(2 * math.pi * 0.05 / 8, 5)   # m/s
    (0.03927, 0.03927)
    >>> parse_trajectory("circle:50", (0.0, 0.0))
    Traceback (most recent call last):
    ...
    ValueError: trajectory 'circle:50': expected two numbers R,T after 'circle:' (R in mm, T in s)
    """
    kinds = {"circle": Circle, "figure8": Figure8, "square": Square}
    kind, sep, rest = spec.partition(":")
    if kind not in kinds or not sep:
        raise ValueError(
            f"trajectory '{spec}': expected circle:R,T | figure8:R,T | square:R,T (R in mm, T in s)"
        )
    try:
        r_mm, t_s = (float(v) for v in rest.split(","))
    except ValueError:
        raise ValueError(
            f"trajectory '{spec}': expected two numbers R,T after '{kind}:' (R in mm, T in s)"
        ) from None
    if not (r_mm > 0 and t_s > 0 and math.isfinite(r_mm) and math.isfinite(t_s)):
        raise ValueError(f"trajectory '{spec}': R and T must be positive")
    return kinds[kind](tuple(center), units.mm_to_m(r_mm), t_s)


def sample_ahead(ref: Reference, times: np.ndarray) -> np.ndarray:
    """``ref`` at each of ``times`` (s), one row per time: position, velocity and
    acceleration (x, y each; m, m/s, m/s^2), the values ``ref(t)`` gives (a loop's chunk
    of frames samples its reference ahead, ``ballplate.chunked``).  A :class:`Step` at rest
    on its target at the first time (and so at every later one) is its one point, copied.

    >>> sample_ahead(Step((0.0, 0.0), (0.1, 0.0), smooth_time=1.0), np.array([0.5, 2.0]))
    array([[0.05  , 0.    , 0.1875, 0.    , 0.    , 0.    ],
           [0.1   , 0.    , 0.    , 0.    , 0.    , 0.    ]])
    """
    times = np.asarray(times, float)
    out = np.empty((len(times), 6))
    if not len(times):
        return out
    if type(ref) is Step and bool(np.all(np.diff(times) >= 0)):
        tau = float(times[0]) - ref.t0
        if tau >= ref.smooth_time and tau >= 0:
            out[:] = np.concatenate(ref(float(times[0])))
            return out
    for i, t in enumerate(times.tolist()):
        point = ref(t)
        out[i, 0:2] = point.position
        out[i, 2:4] = point.velocity
        out[i, 4:6] = point.acceleration
    return out


def trajectory_period(ref: Reference) -> float | None:
    """Period of a periodic reference (s), None for a step."""
    return getattr(ref, "period", None)


__all__ = [
    "Circle",
    "Figure8",
    "RefPoint",
    "Reference",
    "Square",
    "Step",
    "parse_trajectory",
    "sample_ahead",
    "trajectory_period",
]
