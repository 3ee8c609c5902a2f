"""Fault specs for the simulated rig: ``KIND[:K=V,K=V]@T[+D]`` parsed into :class:`FaultSpec`.

A fault is a registered kind (:data:`ballplate.registry.faults`, built-ins in
:mod:`ballplate.rig.faults`), a start time ``T`` and, for kinds that last, a
duration ``D`` (both s, counted from the rig's start, which is the run's start
for ``ballplate simulate`` and ``ballplate run``).  Each kind declares its
arguments (:class:`FaultArg`): name, unit at the edge (``mm/s``, ``ms``, ``px``,
``1``, ...), default, bounds and one line of help; :func:`parse_fault` converts them to
SI in one place (:func:`to_si`, through :mod:`ballplate.units`).  A bad spec is a
:class:`~ballplate.errors.FaultSpecError` naming the spec and what to fix (the
CLI exits 2).

This module is pure: it imports the registry (names and metadata only), never
the simulator.  What each kind does is documented in ``docs/faults.md``.

Examples
--------
>>> spec = parse_fault("push:vx=200,vy=-50@5")
>>> spec.kind, spec.t_s, spec.duration_s, dict(spec.args)   # s; m/s
('push', 5.0, None, {'vx': 0.2, 'vy': -0.05})
>>> spec.text()   # back in the units of the edge
'push:vx=200,vy=-50@5'
>>> parse_fault("latency:ms=120@3+1.5").args["ms"]   # s
0.12
>>> parse_fault("push:vz=1@5")
Traceback (most recent call last):
...
ballplate.errors.FaultSpecError: fault 'push:vz=1@5': unknown argument 'vz' of push (known: vx, vy)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from ballplate import units
from ballplate.errors import FaultSpecError, RegistryError

DURATION_REQUIRED = "required"
"""The kind lasts ``D`` s: ``@T+D`` must be given."""
DURATION_OPTIONAL = "optional"
"""Without ``+D`` the fault stays to the end of the run."""
DURATION_NONE = "none"
"""An instant (an impulse): no ``+D``."""

_TO_SI: dict[str, Callable[[float], float]] = {
    "mm/s": units.mm_to_m, "mm": units.mm_to_m, "ms": units.ms_to_s,
    "deg": units.deg_to_rad, "s": float, "px": float, "1": float,
}
_FROM_SI: dict[str, Callable[[float], float]] = {
    "mm/s": units.m_to_mm, "mm": units.m_to_mm, "ms": units.s_to_ms,
    "deg": units.rad_to_deg, "s": float, "px": float, "1": float,
}


def to_si(value: float, unit: str) -> float:
    """A value in the edge unit ``unit`` (``"mm/s"``, ``"mm"``, ``"ms"``, ``"deg"``,
    ``"s"``, ``"px"``, ``"1"``) in SI.

    >>> to_si(250.0, "mm/s"), to_si(40.0, "ms")   # m/s, s
    (0.25, 0.04)
    """
    return float(_TO_SI[unit](value))


def from_si(value: float, unit: str) -> float:
    """An SI value in the edge unit ``unit`` (the inverse of :func:`to_si`)."""
    return float(_FROM_SI[unit](value))


@dataclass(frozen=True)
class FaultArg:
    """One argument of a fault kind, declared in the units of the edge.

    Attributes
    ----------
    name : str
        ``K`` in ``K=V``.
    unit : str
        Unit of ``V`` as written (a key of :func:`to_si`).
    default : float
        Default, in ``unit``.
    help : str
        One line.
    lo, hi : float
        Allowed range, in ``unit`` (inclusive).
    integer : bool
        ``V`` must be a whole number (a motor's number).
    """

    name: str
    unit: str
    default: float
    help: str
    lo: float = -math.inf
    hi: float = math.inf
    integer: bool = False

    def __post_init__(self) -> None:
        if self.unit not in _TO_SI:
            raise ValueError(f"fault argument {self.name!r}: unknown unit {self.unit!r} "
                             f"(known: {', '.join(_TO_SI)})")

    def describe(self) -> str:
        """``vx (mm/s, default 0, -2000..2000): ...``, for help texts and docs."""
        rng = f", {_num(self.lo)}..{_num(self.hi)}" if math.isfinite(self.lo + self.hi) else ""
        return f"{self.name} ({self.unit}, default {_num(self.default)}{rng}): {self.help}"


@dataclass(frozen=True)
class FaultSpec:
    """One fault to inject: a registered kind at ``t_s`` for ``duration_s``.

    Attributes
    ----------
    kind : str
        A name of :data:`ballplate.registry.faults`.
    t_s : float
        Start, s from the rig's start.
    args : Mapping[str, float]
        Every argument of the kind (defaults filled in), SI.
    duration_s : float or None
        How long it lasts, s; None for an instant or a fault that stays.

    Examples
    --------
    >>> s = FaultSpec("drop", 3.0, {"fraction": 0.5}, 1.0)
    >>> s.t_end_s, s.text()   # s
    (4.0, 'drop:fraction=0.5@3+1')
    """

    kind: str
    t_s: float
    args: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    duration_s: float | None = None

    @property
    def t_end_s(self) -> float:
        """When it ends, s (``t_s`` for an instant, inf for a fault that stays)."""
        if self.duration_s is not None:
            return self.t_s + self.duration_s
        return self.t_s if fault_meta(self.kind)["duration"] == DURATION_NONE else math.inf

    def text(self) -> str:
        """The spec in the CLI's form, edge units (``parse_fault(s.text())`` gives ``s`` back).

        Only arguments that differ from their default are written.
        """
        declared = {a.name: a for a in fault_meta(self.kind)["args"]}
        parts = []
        for name, v in self.args.items():
            a = declared[name]
            edge = from_si(v, a.unit)
            if not math.isclose(edge, a.default, rel_tol=1e-12, abs_tol=1e-12):
                parts.append(f"{name}={_num(edge)}")
        head = self.kind + (":" + ",".join(parts) if parts else "")
        tail = f"{_num(self.t_s)}" + (f"+{_num(self.duration_s)}"
                                      if self.duration_s is not None else "")
        return f"{head}@{tail}"

    def arg(self, name: str) -> float:
        """Argument ``name``, SI."""
        return self.args[name]


def _num(x: float) -> str:
    return f"{x:.10g}"


def fault_meta(kind: str) -> Mapping[str, Any]:
    """The registered metadata of fault kind ``kind`` (``args``, ``duration``, ``boards``, ...)."""
    from ballplate.registry import faults

    return faults.metadata(kind)


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {spec!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise FaultSpecError(f"fault {spec!r}: {what} must be finite, got {text!r}")
    return v


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND[:K=V,K=V]@T[+D]`` (``T``, ``D`` in s; ``V`` in each argument's unit).

    Raises
    ------
    FaultSpecError
        Unknown kind or argument, a value that is not a number or out of its
        range, a missing or negative time, a duration where the kind takes
        none (or none where it needs one): one line naming the spec.

    Examples
    --------
    >>> parse_fault("drop@10+0.5").duration_s   # s
    0.5
    >>> parse_fault("drop@10")
    Traceback (most recent call last):
    ...
    ballplate.errors.FaultSpecError: fault 'drop@10': drop lasts a while: give its duration, ...
    """
    from ballplate.registry import faults

    spec = str(text).strip()
    head, at, when = spec.rpartition("@")
    if not at or not head:
        raise FaultSpecError(f"fault {spec!r}: write KIND[:K=V,...]@T[+D] (T, D in s), "
                             "e.g. push:vx=200@5")
    kind, _, arg_text = head.partition(":")
    kind = kind.strip()
    try:
        meta = faults.metadata(kind)
        kind = faults.resolve(kind)
    except RegistryError:
        raise FaultSpecError(f"fault {spec!r}: unknown kind {kind!r} "
                             f"(known: {', '.join(faults.names())})") from None
    t_text, plus, d_text = when.partition("+")
    t_s = _number(t_text.strip(), "the start time", spec)
    if t_s < 0:
        raise FaultSpecError(f"fault {spec!r}: the start time must be >= 0 s, got {t_s:g}")
    duration = _number(d_text.strip(), "the duration", spec) if plus else None
    how = meta["duration"]
    if duration is not None and duration <= 0:
        raise FaultSpecError(f"fault {spec!r}: the duration must be > 0 s, got {duration:g}")
    if how == DURATION_NONE and duration is not None:
        raise FaultSpecError(f"fault {spec!r}: {kind} is an instant: leave out '+{d_text}'")
    if how == DURATION_REQUIRED and duration is None:
        raise FaultSpecError(f"fault {spec!r}: {kind} lasts a while: give its duration, "
                             f"e.g. {kind}@{_num(t_s)}+1 (s)")
    declared = {a.name: a for a in meta["args"]}
    given: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in arg_text.split(","))):
        name, eq, value = (s.strip() for s in item.partition("="))
        if name not in declared:
            known = ", ".join(declared) or "none"
            raise FaultSpecError(f"fault {spec!r}: unknown argument {name!r} of {kind} "
                                 f"(known: {known})")
        if not eq:
            raise FaultSpecError(f"fault {spec!r}: write {name}=VALUE "
                                 f"({declared[name].unit})")
        if name in given:
            raise FaultSpecError(f"fault {spec!r}: argument {name!r} given twice")
        a = declared[name]
        v = _number(value, f"{name}", spec)
        if a.integer and v != int(v):
            raise FaultSpecError(f"fault {spec!r}: {name} must be a whole number, got {value}")
        if not a.lo <= v <= a.hi:
            raise FaultSpecError(f"fault {spec!r}: {name} must be within {_num(a.lo)}.."
                                 f"{_num(a.hi)} {a.unit}, got {value}")
        given[name] = v
    args = {n: to_si(given.get(n, a.default), a.unit) for n, a in declared.items()}
    check = meta.get("check")
    if check is not None:
        problem = check(args, duration)
        if problem:
            raise FaultSpecError(f"fault {spec!r}: {problem}")
    return FaultSpec(kind, t_s, MappingProxyType(args), duration)


def parse_faults(texts: Iterable[str] | str) -> tuple[FaultSpec, ...]:
    """Several specs: an iterable of them, or one string with ``;`` between specs
    (the rig file's ``faults`` key); sorted by start time.

    >>> [s.kind for s in parse_faults("drop@10+1; push:vx=100@2")]
    ['push', 'drop']
    """
    if isinstance(texts, str):
        texts = texts.split(";")
    specs = [parse_fault(t) for t in texts if str(t).strip()]
    return tuple(sorted(specs, key=lambda s: s.t_s))


def fault_help() -> list[str]:
    """One line per registered kind with its arguments, for help texts and docs."""
    from ballplate.registry import faults

    out = []
    for name in faults.names(aliases=False):
        meta = faults.metadata(name)
        args = "; ".join(a.describe() for a in meta["args"])
        out.append(f"{name}: {faults.spec(name).description}" + (f" [{args}]" if args else ""))
    return out


__all__ = [
    "DURATION_NONE",
    "DURATION_OPTIONAL",
    "DURATION_REQUIRED",
    "FaultArg",
    "FaultSpec",
    "fault_help",
    "fault_meta",
    "from_si",
    "parse_fault",
    "parse_faults",
    "to_si",
]
