"""One reader and writer for ballplate's configuration files, driven by field metadata.

Parameter files (:class:`ballplate.RigParams`, SI units) and rig files
(:class:`ballplate.rig.rigfile.RigConfig`, mm, ms and degrees for people) are
frozen dataclasses whose fields carry their own description in
``dataclasses.field(metadata=...)``, declared with :func:`param`,
:func:`section` and :func:`tables`:

========== =================================================================
key        meaning
========== =================================================================
doc        what the value is (one line or a few; used in errors, docstrings
           and the commented files this module writes)
unit       SI unit of the field (``"1"``: dimensionless, None: not a number)
file_unit  unit in the file, when it differs (``"mm"``, ``"ms"``, ``"deg"``);
           converted in one place, :data:`CONVERSIONS`, by ``ballplate.units``
key        name in the file (``latency_ms``), default the field name
bounds     allowed range, a :class:`Bounds` in SI (None: any finite value, so
           the value may be negative)
choices    allowed values (or a function returning them, e.g. a registry)
axes       names of the per-axis entries of a pair, e.g. ``("alpha", "beta")``
source     where a parameter's value comes from (paper, datasheet, assumption)
accept_int a string field that also takes a whole number (a device index)
in_file    False for a field that is not read from or written to files
tables     a :class:`TableCodec` that reads the section's extra subtables
========== =================================================================

The field's default decides its type: ``float`` (a TOML int is accepted),
``int``, ``bool``, ``str``, a tuple of those (a list in the file, of the
default's length; nested for a matrix) or a nested dataclass (a TOML table).

:func:`from_dict`, :func:`loads` and :func:`load` read; :func:`to_dict`,
:func:`dumps` and :func:`save` write, so that ``loads(cls, dumps(x)) == x``;
:func:`dumps` with ``comments=True`` writes every key under a comment with its
description, unit and bounds (the rig template is ``dumps(RigConfig())``).
Every bad value stops with one line naming the file and the dotted key, of
the class passed as ``error`` (a :class:`ballplate.errors.UserError`).

Examples
--------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Lamp:
...     delay: float = param(0.25, unit="s", file_unit="ms", key="delay_ms",
...                          bounds=POSITIVE, doc="switch-on delay")
...     colour: str = param("red", choices=("red", "green"), doc="colour")
>>> from_dict(Lamp, {"delay_ms": 40})
Lamp(delay=0.04, colour='red')
>>> print(dumps(Lamp(), comments=False), end="")
delay_ms = 250.0
colour = "red"
>>> from_dict(Lamp, {"dealy_ms": 40}, source="lamp.toml")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
ballplate.errors.ParamsError: lamp.toml: unknown top-level key 'dealy_ms' (did you mean ...
>>> from_dict(Lamp, {"delay_ms": -1}, source="lamp.toml")
Traceback (most recent call last):
...
ballplate.errors.ParamsError: lamp.toml: 'delay_ms' must be > 0 ms, got -1
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import textwrap
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, is_dataclass
from pathlib import Path
from typing import Any, Protocol

from ballplate import units
from ballplate.errors import ParamsError, UserError

CONVERSIONS: dict[tuple[str, str], tuple[Callable[[float], float], Callable[[float], float]]] = {
    ("mm", "m"): (units.mm_to_m, units.m_to_mm),
    ("ms", "s"): (units.ms_to_s, units.s_to_ms),
    ("deg", "rad"): (units.deg_to_rad, units.rad_to_deg),
    ("deg/s", "rad/s"): (units.deg_to_rad, units.rad_to_deg),
}
"""``(file unit, SI unit) -> (to SI, from SI)``: every unit conversion of the files."""

COMMENT_WIDTH = 92
"""Width of the comment lines :func:`dumps` writes, characters."""

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


# ---- bounds ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Bounds:
    """An allowed range ``lo .. hi`` in the field's SI unit; None: no limit on that side.

    Examples
    --------
    >>> b = Bounds(0.0, 1.0, lo_open=True)
    >>> (0.0 in b, 0.5 in b, 1.0 in b), b.describe()
    ((False, True, True), 'in (0, 1]')
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, value: float) -> bool:
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return not (self.hi is not None and (value >= self.hi if self.hi_open
                                             else value > self.hi))

    def describe(self, fmt: Callable[[float], str] = lambda v: f"{v:g}", unit: str = "") -> str:
        """``"> 0 ms"``, ``"in (0, 30] deg"``: the range with ``fmt`` applied to each end."""
        u = f" {unit}" if unit else ""
        if self.lo is not None and self.hi is not None:
            return (f"in {'(' if self.lo_open else '['}{fmt(self.lo)}, {fmt(self.hi)}"
                    f"{')' if self.hi_open else ']'}{u}")
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {fmt(self.lo)}{u}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {fmt(self.hi)}{u}"
        return "any value"


POSITIVE = Bounds(0.0, lo_open=True)
"""``> 0``."""
NONNEGATIVE = Bounds(0.0)
"""``>= 0``: zero allowed (often: switched off)."""


# ---- subtables read by someone else ------------------------------------------------------
class TableCodec(Protocol):
    """Reads and writes the subtables of a section that a field holds as one value.

    The rig file's ``[controller.pid]``, ``[controller.inner]`` and
    ``[controller.lqr]`` tables are one :class:`ballplate.control.GainOverrides`.
    A codec with ``closed = True`` gets only the subtables it :meth:`names`; any
    other is an unknown table, reported by the reader.
    """

    def names(self) -> Sequence[str]:
        """The subtable names it reads (for messages listing the known keys)."""

    def read(self, tables: dict[str, Any], source: str, prefix: str) -> Any:
        """The field's value from ``{name: table}``; raise a UserError naming the key."""

    def to_dict(self, value: Any) -> dict[str, dict[str, Any]]:
        """``{name: table}`` for the file (only what differs from the default)."""

    def emit(self, value: Any, prefix: str, comments: bool,
             context: Mapping[str, Any]) -> list[str]:
        """TOML lines of the subtables (``[prefix.name]`` headers), commented or not."""


# ---- declaring fields --------------------------------------------------------------------
def param(default: Any = MISSING, *, factory: Callable[[], Any] | None = None, doc: str,
          unit: str | None = None, file_unit: str | None = None, key: str | None = None,
          bounds: Bounds | None = None, choices: Sequence[Any] | Callable[[], Sequence[Any]]
          | None = None, axes: tuple[str, ...] | None = None, source: str | None = None,
          accept_int: bool = False, in_file: bool = True,
          explain: Callable[[], Sequence[str]] | None = None) -> Any:
    """A dataclass field with its metadata (see the module docstring for each key).

    Parameters
    ----------
    default, factory
        The default value, or a function making it (for tuples of tuples).
    doc : str
        What the value is.
    unit, file_unit : str, optional
        SI unit; unit in the file when it differs (needs an entry of :data:`CONVERSIONS`).
    key : str, optional
        Name in the file; default the field name.
    bounds, choices, axes, source, accept_int, in_file
        As in the module docstring.
    explain : callable, optional
        Returns lines that the commented file shows under the description (e.g. each
        registered choice with what it is), asked when the file is written.

    Raises
    ------
    ValueError
        At declaration, for a unit pair without a conversion or a key TOML would quote.
    """
    if file_unit is not None and file_unit != unit and (file_unit, unit) not in CONVERSIONS:
        raise ValueError(f"no conversion from {file_unit!r} to {unit!r} in CONVERSIONS")
    if key is not None and not _BARE_KEY.match(key):
        raise ValueError(f"file key {key!r} is not a bare TOML key")
    meta = {"doc": doc, "unit": unit, "file_unit": file_unit, "key": key, "bounds": bounds,
            "choices": choices, "axes": axes, "source": source, "accept_int": accept_int,
            "in_file": in_file, "explain": explain}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type, *, doc: str = "", key: str | None = None) -> Any:
    """A field holding a nested dataclass: a ``[table]`` of the file."""
    return dataclasses.field(default_factory=cls, metadata={"doc": doc, "key": key})


def tables(codec: TableCodec, *, factory: Callable[[], Any], doc: str) -> Any:
    """A field read from the section's subtables by ``codec`` (e.g. the gain tables)."""
    return dataclasses.field(default_factory=factory,
                             metadata={"doc": doc, "tables": codec})


@dataclass(frozen=True)
class FieldSpec:
    """A field's metadata, resolved: what :func:`param` declared, plus its name and default."""

    name: str
    default: Any
    doc: str = ""
    unit: str | None = None
    file_unit: str | None = None
    key: str = ""
    bounds: Bounds | None = None
    choices: Sequence[Any] | Callable[[], Sequence[Any]] | None = None
    axes: tuple[str, ...] | None = None
    source: str | None = None
    accept_int: bool = False
    in_file: bool = True
    tables: TableCodec | None = None
    explain: Callable[[], Sequence[str]] | None = None

    @property
    def is_section(self) -> bool:
        """A nested dataclass, a ``[table]`` of its own."""
        return is_dataclass(self.default) and self.tables is None

    @property
    def may_be_negative(self) -> bool:
        """Whether a negative number passes (False for fields that are not numbers)."""
        leaf = self.default
        while isinstance(leaf, tuple) and leaf:
            leaf = leaf[0]
        if not _is_number(leaf):
            return False
        return self.bounds is None or self.bounds.lo is None or self.bounds.lo < 0

    @property
    def shown_unit(self) -> str:
        """Unit of the value in the file ("" when dimensionless or not a number)."""
        u = self.file_unit or self.unit
        return "" if u in (None, "1") else u

    def allowed(self) -> tuple[Any, ...] | None:
        """The choices, calling a choices function (a tuple it returns is kept as it is:
        its own ``in`` may accept patterns, e.g. the ``policy:PATH`` controllers)."""
        if self.choices is None:
            return None
        c = self.choices() if callable(self.choices) else self.choices
        return c if isinstance(c, tuple) else tuple(c)

    def to_si(self, value: float) -> float:
        """A file value in SI."""
        if self.file_unit is None or self.file_unit == self.unit:
            return value
        return float(CONVERSIONS[self.file_unit, self.unit][0](value))

    def from_si(self, value: float) -> float:
        """An SI value in the file's unit, as the shortest decimal that reads back exactly."""
        if self.file_unit is None or self.file_unit == self.unit:
            return value
        x = float(CONVERSIONS[self.file_unit, self.unit][1](value))
        if not math.isfinite(x):
            return x
        for digits in range(1, 18):
            c = float(f"{x:.{digits}g}")
            if self.to_si(c) == value:
                return c
        lo = hi = x
        for _ in range(16):  # the conversion rounds: look a few ulps around
            lo, hi = math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)
            for c in (lo, hi):
                if self.to_si(c) == value:
                    return c
        return x

    def fmt_si(self, value: float) -> str:
        """An SI number as the file shows it, 6 significant digits (for messages)."""
        return f"{self.from_si(value):.6g}"

    def notes(self) -> str:
        """``"ms, >= 0"``, ``"per axis [alpha, beta], one of 1, -1"``: unit and limits."""
        parts = [self.shown_unit] if self.shown_unit else []
        if self.axes:
            parts.append(f"per axis [{', '.join(self.axes)}]")
        if self.bounds is not None:
            parts.append(self.bounds.describe(self.fmt_si))
        allowed = self.allowed() if not callable(self.choices) else None
        if allowed is not None:
            parts.append("one of " + ", ".join(_show(self.from_si(c)) if _is_number(c)
                                               else _show(c) for c in allowed))
        return ", ".join(parts)


def field_specs(cls: type) -> tuple[FieldSpec, ...]:
    """The :class:`FieldSpec` of every field of the dataclass ``cls``, in order."""
    return _field_specs(cls)


@functools.cache
def _field_specs(cls: type) -> tuple[FieldSpec, ...]:
    out = []
    for f in dataclasses.fields(cls):
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            raise TypeError(f"{cls.__name__}.{f.name} has no default")
        m = dict(f.metadata)
        out.append(FieldSpec(name=f.name, default=default, doc=m.get("doc", ""),
                             unit=m.get("unit"), file_unit=m.get("file_unit"),
                             key=m.get("key") or f.name, bounds=m.get("bounds"),
                             choices=m.get("choices"), axes=m.get("axes"),
                             source=m.get("source"), accept_int=m.get("accept_int", False),
                             in_file=m.get("in_file", True), tables=m.get("tables"),
                             explain=m.get("explain")))
    return tuple(out)


def documented(cls: type) -> type:
    """Class decorator: add a numpydoc ``Attributes`` section built from the metadata.

    Apply it over ``@dataclass``; each entry gives the description, the unit,
    the file key and unit when they differ, the bounds and the source.  The
    section goes before the docstring's first section that numpydoc places after
    ``Attributes`` (``Methods``, ``See Also``, ``Notes``, ``References``,
    ``Examples``), else at the end.

    Examples
    --------
    >>> from dataclasses import dataclass
    >>> @documented
    ... @dataclass(frozen=True)
    ... class Lamp:
    ...     "A lamp.\\n\\nExamples\\n--------\\nA lamp is off until switched on.\\n"
    ...     delay: float = param(0.25, unit="s", bounds=POSITIVE, doc="Switch-on delay")
    >>> print(Lamp.__doc__)
    A lamp.
    <BLANKLINE>
    Attributes
    ----------
    delay : float
        Switch-on delay, s, > 0.
    <BLANKLINE>
    Examples
    --------
    A lamp is off until switched on.
    <BLANKLINE>
    """
    lines = ["", "Attributes", "----------"]
    for sp in field_specs(cls):
        lines.append(f"{sp.name} : {_type_name(sp.default)}")
        text = sp.doc.rstrip(".")
        unit = "" if sp.unit in (None, "1") else sp.unit
        extras = [unit] if unit else []
        if sp.axes:
            extras.append(f"per axis ({', '.join(sp.axes)})")
        if sp.bounds is not None:
            extras.append(sp.bounds.describe())
        if sp.key != sp.name or sp.file_unit not in (None, sp.unit):
            extras.append(f"file key ``{sp.key}``"
                          + (f" in {sp.file_unit}" if sp.file_unit not in (None, sp.unit)
                             else ""))
        if sp.choices is not None and not callable(sp.choices):
            extras.append("one of " + ", ".join(_show(c) for c in sp.choices))
        if extras:
            text += ", " + ", ".join(extras)
        text += "."
        if sp.source:
            text += f"  Source: {sp.source.rstrip('.')}."
        lines += textwrap.wrap(text, 76, initial_indent="    ", subsequent_indent="    ")
    doc = _cleandoc(cls.__doc__)
    after = _LATER_SECTION.search(doc)
    if after is None:
        cls.__doc__ = doc + "\n" + "\n".join(lines) + "\n"
    else:
        head, tail = doc[:after.start()].rstrip("\n"), doc[after.start():]
        cls.__doc__ = head + "\n" + "\n".join(lines) + "\n\n" + tail + "\n"
    return cls


_LATER_SECTION = re.compile(r"^(Methods|See Also|Notes|References|Examples)\n-{3,}$",
                            re.MULTILINE)
"""A numpydoc section heading that comes after ``Attributes``."""


# ---- reading -----------------------------------------------------------------------------
def from_dict(cls: type, data: Mapping[str, Any], source: str = "<dict>", *,
              error: type[UserError] = ParamsError, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a nested dict in file form; missing keys keep defaults.

    ``prefix`` (e.g. ``"sim.truth."``) is put before every key the messages name, for a
    table that holds ``cls`` inside another file.

    Raises
    ------
    UserError
        Of class ``error``: one line naming ``source`` and the dotted key, for
        an unknown key (with a suggestion), a value of the wrong type, out of
        bounds or not finite, a section that is not a table.
    """
    return _Reader(source, error).section(cls, data, prefix)


def loads(cls: type, text: str, source: str = "<string>", *,
          error: type[UserError] = ParamsError) -> Any:
    """Parse TOML text into ``cls`` (a leading byte-order mark is ignored, empty text: defaults).

    Raises
    ------
    UserError
        Of class ``error``, for bad TOML or any :func:`from_dict` error.
    """
    try:
        data = tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: not valid TOML ({exc})") from None
    except RecursionError:  # tomllib recurses once per level of nested arrays or tables
        raise error(f"{source}: not valid TOML (arrays or tables nested too deeply)") from None
    return from_dict(cls, data, source, error=error)


def load(cls: type, path: str | Path, *, error: type[UserError] = ParamsError,
         what: str = "") -> Any:
    """Read a TOML file (UTF-8, with or without a byte-order mark) into ``cls``.

    Parameters
    ----------
    what : str
        Names the file in the "cannot read" message, e.g. ``"the rig file"``.

    Raises
    ------
    UserError
        Of class ``error``: missing or unreadable file, not UTF-8, bad TOML,
        or any :func:`from_dict` error; the message names the file.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        what = f" {what}" if what else ""
        raise error(f"{p}: cannot read{what} ({exc.strerror})") from None
    except ValueError:  # a name with a NUL character, e.g. from a file naming another file
        raise error(f"{str(p)!r}: not a file name (it contains a NUL character)") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not UTF-8 text (byte {exc.start}); save the file as UTF-8") from None
    return loads(cls, text, str(p), error=error)


class _Reader:
    def __init__(self, source: str, error: type[UserError]) -> None:
        self.source, self.error = source, error

    def fail(self, message: str) -> UserError:
        return self.error(f"{self.source}: {message}")

    def section(self, cls: type, data: Any, prefix: str) -> Any:
        if not isinstance(data, Mapping):
            name = prefix.rstrip(".")
            raise self.fail(f"'{name}' must be a table [{name}], got {data!r}")
        specs = [sp for sp in field_specs(cls) if sp.in_file]
        by_key = {sp.key: sp for sp in specs if sp.tables is None}
        codec = next((sp for sp in specs if sp.tables is not None), None)
        kwargs: dict[str, Any] = {}
        subtables: dict[str, Any] = {}
        for key, value in data.items():
            if key in by_key:
                sp = by_key[key]
                kwargs[sp.name] = self.value(sp, value, prefix + key)
            elif codec is not None and isinstance(value, Mapping) and (
                    not getattr(codec.tables, "closed", False) or key in codec.tables.names()):
                subtables[key] = value
            elif codec is not None and key in codec.tables.names():
                raise self.fail(f"'{prefix}{key}' must be a table [{prefix}{key}], got {value!r}")
            else:
                raise self.unknown(key, value, prefix, specs)
        if codec is not None:
            try:
                kwargs[codec.name] = codec.tables.read(subtables, self.source, prefix)
            except UserError as exc:
                raise (exc if isinstance(exc, self.error) else self.error(str(exc))) from None
        try:
            return cls(**kwargs)
        except UserError as exc:  # a check across fields (e.g. RigParams' rates)
            raise self.fail(str(exc)) from None

    def unknown(self, key: str, value: Any, prefix: str, specs: list[FieldSpec]) -> UserError:
        known, shown = [], []
        for sp in specs:
            if sp.tables is not None:
                names = list(sp.tables.names())
                known += names
                shown += [f"[{prefix}{n}]" for n in names]
            else:
                known.append(sp.key)
                shown.append(f"[{prefix}{sp.key}]" if sp.is_section else sp.key)
        if prefix:
            what = "table" if isinstance(value, Mapping) else "key"
        else:
            what = "section" if isinstance(value, Mapping) else "top-level key"
        close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
        hint = f"did you mean '{prefix}{close[0]}'? " if close else ""
        full = prefix + key
        quoted = f"'{full}'" if full.isprintable() else repr(full)  # a line break, escaped
        return self.fail(f"unknown {what} {quoted} ({hint}known: {', '.join(shown)})")

    def value(self, sp: FieldSpec, value: Any, key: str) -> Any:
        if sp.is_section:
            return self.section(type(sp.default), value, key + ".")
        if isinstance(sp.default, tuple):
            return self.sequence(sp, sp.default, value, key, "")
        return self.scalar(sp, sp.default, value, key, "")

    def sequence(self, sp: FieldSpec, default: tuple, value: Any, key: str, where: str) -> Any:
        if not isinstance(value, list) or len(value) != len(default):
            per_axis = f", one per axis [{', '.join(sp.axes)}]" if sp.axes and not where else ""
            raise self.fail(f"'{key}'{where} must be {_kind(default)}{per_axis}, got {value!r}")
        out = []
        for i, (d, v) in enumerate(zip(default, value, strict=True)):
            at = f"{where}[{i}]"
            out.append(self.sequence(sp, d, v, key, at) if isinstance(d, tuple)
                       else self.scalar(sp, d, v, key, at))
        return tuple(out)

    def scalar(self, sp: FieldSpec, default: Any, value: Any, key: str, where: str) -> Any:
        def bad(what: str, extra: str = "") -> UserError:
            return self.fail(f"'{key}'{where} must be {what}, got {value!r}{extra}")

        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise bad("true or false")
            v: Any = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad("a whole number")
            v = value
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise bad("a number")
            try:
                number = float(value)  # a TOML int may be too large for a float
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise bad("finite")
            v = sp.to_si(number)
        elif isinstance(default, str):
            if sp.accept_int and isinstance(value, int) and not isinstance(value, bool):
                v = str(value)
            elif not isinstance(value, str):
                raise bad("a string or a whole number" if sp.accept_int else "a string")
            else:
                v = value
        else:  # pragma: no cover - a declaration error, not a file error
            raise TypeError(f"{key}: unsupported default {default!r}")
        if sp.bounds is not None and _is_number(v) and v not in sp.bounds:
            raise bad(sp.bounds.describe(sp.fmt_si, sp.shown_unit))
        allowed = sp.allowed()
        if allowed is not None and v not in allowed:
            shown = [_show(sp.from_si(c)) if _is_number(c) else _show(c) for c in allowed]
            close = (difflib.get_close_matches(v, [str(c) for c in allowed], n=1, cutoff=0.6)
                     if isinstance(v, str) else [])
            raise bad("one of " + ", ".join(shown),
                      f" (did you mean {close[0]!r}?)" if close else "")
        return v


# ---- writing -----------------------------------------------------------------------------
def to_dict(obj: Any) -> dict[str, Any]:
    """The dataclass ``obj`` as a nested dict in file form (file keys and units, lists).

    ``from_dict(type(obj), to_dict(obj)) == obj`` for any value the reader accepts.
    """
    out: dict[str, Any] = {}
    for sp in field_specs(type(obj)):
        if not sp.in_file:
            continue
        value = getattr(obj, sp.name)
        if sp.tables is not None:
            out.update(sp.tables.to_dict(value))
        elif sp.is_section:
            out[sp.key] = to_dict(value)
        else:
            out[sp.key] = _file_value(sp, value)
    return out


def dumps(obj: Any, *, header: str = "", comments: bool = True,
          context: Mapping[str, Any] | None = None) -> str:
    """The dataclass ``obj`` as TOML text; ``loads(type(obj), dumps(obj)) == obj``.

    Parameters
    ----------
    header : str
        Comment lines at the top (without the ``#``).
    comments : bool
        Write each section's and key's description, unit and bounds above it
        (and the default, where the value differs from it).
    context : mapping, optional
        Passed to the :class:`TableCodec` of subtables (e.g. the parameters
        the gains shown are derived from).
    """
    lines = [f"# {ln}".rstrip() for ln in header.splitlines()]
    if lines:
        lines.append("")
    _emit(obj, "", comments, context or {}, lines)
    while lines and not lines[0]:
        lines.pop(0)
    return "\n".join(lines) + "\n"


def save(obj: Any, path: str | Path, *, header: str = "", comments: bool = True,
         context: Mapping[str, Any] | None = None) -> None:
    """Write :func:`dumps` of ``obj`` to ``path`` (UTF-8)."""
    Path(path).write_text(dumps(obj, header=header, comments=comments, context=context),
                          encoding="utf-8")


def toml_value(value: Any, inline: bool = False) -> str:
    """One TOML value (scalars formatted by ``tomli_w``); a matrix one row a line unless
    ``inline``.

    Examples
    --------
    >>> toml_value([1.5, -2.0]), toml_value('say "hi"'), toml_value(True)
    ('[1.5, -2.0]', '"say \\\\"hi\\\\""', 'true')
    """
    if isinstance(value, list | tuple):
        if value and isinstance(value[0], list | tuple) and not inline:
            return "[\n" + "".join(f"    {toml_value(v)},\n" for v in value) + "]"
        return "[" + ", ".join(toml_value(v, inline) for v in value) + "]"
    import tomli_w

    return tomli_w.dumps({"v": value})[len("v = "):].rstrip("\n")


def _emit(obj: Any, prefix: str, comments: bool, context: Mapping[str, Any],
          lines: list[str]) -> None:
    specs = [sp for sp in field_specs(type(obj)) if sp.in_file]
    for sp in specs:
        if sp.is_section or sp.tables is not None:
            continue
        value = getattr(obj, sp.name)
        if comments:
            notes = sp.notes()
            if value != sp.default:
                shown = toml_value(_file_value(sp, sp.default), inline=True)
                notes += ("; " if notes else "") + f"default {shown}"
            lines += comment_lines(sp.doc.rstrip("."), f"({notes})" if notes else "")
            if sp.explain is not None:
                lines += [f"#   {line}" for line in sp.explain()]
        lines.append(f"{sp.key} = {toml_value(_file_value(sp, value))}")
    for sp in specs:
        if sp.is_section:
            lines += ["", f"[{prefix}{sp.key}]"]
            if comments and sp.doc:
                lines += comment_lines(sp.doc)
            _emit(getattr(obj, sp.name), f"{prefix}{sp.key}.", comments, context, lines)
        elif sp.tables is not None:
            lines += sp.tables.emit(getattr(obj, sp.name), prefix.rstrip("."), comments, context)


def _file_value(sp: FieldSpec, value: Any) -> Any:
    if isinstance(value, tuple):
        return [_file_value(sp, v) for v in value]
    if isinstance(value, float):
        return sp.from_si(value)
    return value


def comment_lines(text: str, tail: str = "") -> list[str]:
    """``text`` as ``#`` comment lines of :data:`COMMENT_WIDTH`; ``tail`` kept whole at the end."""
    out: list[str] = []
    for para in text.split("\n"):
        out += textwrap.wrap(para, COMMENT_WIDTH, initial_indent="# ", subsequent_indent="# ",
                             break_long_words=False, break_on_hyphens=False) or ["#"]
    if tail:
        if len(out[-1]) + 1 + len(tail) <= COMMENT_WIDTH:
            out[-1] += " " + tail
        else:
            out.append("# " + tail)
    return out


# ---- small helpers -----------------------------------------------------------------------
def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _show(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return repr(v) if isinstance(v, str) else str(v)


def _kind(default: Any) -> str:
    if isinstance(default, tuple):
        inner = _kind(default[0]) if default else "value"
        inner = inner.removeprefix("a ").removeprefix("an ")
        plural = {"list": "lists", "number": "numbers", "whole number": "whole numbers",
                  "string": "strings", "true or false": "true/false values"}
        head, _, rest = inner.partition(" of ")
        name = plural.get(head, head) + (f" of {rest}" if rest else "")
        return f"a list of {len(default)} {name}"
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "a whole number"
    if isinstance(default, float):
        return "a number"
    return "a string"


def _type_name(default: Any) -> str:
    if isinstance(default, tuple):
        return "tuple of " + (_type_name(default[0]) if default else "float")
    return type(default).__name__


def _cleandoc(doc: str | None) -> str:
    import inspect

    return inspect.cleandoc(doc) if doc else ""


__all__ = [
    "CONVERSIONS",
    "NONNEGATIVE",
    "POSITIVE",
    "Bounds",
    "FieldSpec",
    "TableCodec",
    "comment_lines",
    "documented",
    "dumps",
    "field_specs",
    "from_dict",
    "load",
    "loads",
    "param",
    "save",
    "section",
    "tables",
    "to_dict",
    "toml_value",
]
