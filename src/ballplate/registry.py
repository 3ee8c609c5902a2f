"""Registries by name: controllers, camera backends and board backends.

A :class:`Registry` maps a name to an *entry point*, in the manner of
Gymnasium's ``register(id, entry_point)`` and dm_control's suite: the entry
point is the object itself or a ``"module:attr"`` string imported on first use,
so listing the names (the CLI's ``--controller`` choices, a rig file's check)
imports nothing heavy.  Each registration carries a one-line description and
metadata (a controller's gain tables, a backend's compatible partners).

Four registries hold what the package knows how to build:

* :data:`controllers`: outer controllers, ``entry(params, gains) -> Controller``
  (built-ins registered by :mod:`ballplate.control.registry`);
* :data:`cameras`: camera backends, ``entry(ctx) -> FrameSource``;
* :data:`boards`: board backends, ``entry()`` gives an object with
  ``start(ctx)`` and ``connect(ctx, source) -> Actuator``
  (camera and board built-ins registered by :mod:`ballplate.rig.backends`);
* :data:`faults`: fault kinds for simulated rigs (:func:`register_fault`,
  built-ins registered by :mod:`ballplate.rig.faults`).

A registry imports the module of its built-ins the first time it is asked
anything, so ``ballplate.registry.controllers.names()`` always lists them.

Examples
--------
>>> from ballplate.registry import Registry
>>> toys = Registry("toy")
>>> _ = toys.register("pd", "fractions:Fraction", description="a rational number")
>>> _ = toys.alias("default", "pd")
>>> toys.names()
('pd', 'default')
>>> toys.make("default", 3, 4)
Fraction(3, 4)
>>> toys.spec("nope")
Traceback (most recent call last):
...
ballplate.errors.RegistryError: unknown toy 'nope' (known: pd, default)
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from ballplate.errors import RegistryError


def load_entry_point(entry_point: Any) -> Any:
    """The object an entry point names: itself, or ``"module:attr"`` imported.

    Parameters
    ----------
    entry_point : object or str
        An object, or ``"package.module:name"`` (``name`` may be dotted,
        ``"module:Class.method"``).

    Raises
    ------
    RegistryError
        A string that is not ``"module:attr"``, or names nothing importable.
    """
    if not isinstance(entry_point, str):
        return entry_point
    module, sep, attr = entry_point.partition(":")
    if not sep or not module or not attr:
        raise RegistryError(f"entry point {entry_point!r}: expected 'package.module:name'")
    try:
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise RegistryError(f"entry point {entry_point!r} cannot be loaded ({exc})") from None
    return obj


@dataclass(frozen=True)
class Spec:
    """One registration.

    Attributes
    ----------
    name : str
        The registered name.
    entry_point : object or str
        What :meth:`Registry.make` calls: the object, or ``"module:attr"``.
    description : str
        One line for listings, help texts and templates.
    metadata : Mapping
        Read-only registry-specific data (e.g. a controller's ``gain_tables``).
    alias_of : str or None
        For an alias, the name it stands for.
    """

    name: str
    entry_point: Any
    description: str = ""
    metadata: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    alias_of: str | None = None

    def load(self) -> Any:
        """The entry point's object (imported on first use)."""
        return load_entry_point(self.entry_point)


class Registry:
    """Names to entry points, with descriptions and metadata.

    Parameters
    ----------
    kind : str
        What it holds, for messages: ``"controller"``, ``"camera backend"``.
    builtins : tuple of str
        Modules whose import registers the built-in entries; imported the
        first time the registry is used.
    """

    def __init__(self, kind: str, builtins: tuple[str, ...] = ()) -> None:
        self.kind = kind
        self._builtins = tuple(builtins)
        self._specs: dict[str, Spec] = {}
        self._families: dict[str, Spec] = {}
        self._loaded = not self._builtins
        self._lock = threading.RLock()

    # ---- population ------------------------------------------------------------------
    def _ensure_builtins(self) -> None:
        if self._loaded:
            return
        with self._lock:
            if self._loaded:
                return
            self._loaded = True  # before the import: the module registers into us
            try:
                for module in self._builtins:
                    importlib.import_module(module)
            except BaseException:
                self._loaded = False
                raise

    def register(self, name: str, entry_point: Any, *, description: str = "",
                 **metadata: Any) -> Spec:
        """Register ``name``.

        Parameters
        ----------
        name : str
            Lower-case letters, digits, ``-`` and ``_``, starting with a letter.
        entry_point : object or str
            The object :meth:`make` calls, or ``"module:attr"`` (imported on use).
        description : str
            One line.
        **metadata
            Kept read-only in :attr:`Spec.metadata`.

        Returns
        -------
        Spec

        Raises
        ------
        RegistryError
            A name already registered, or not a valid name.
        """
        self._ensure_builtins()
        _check_name(self.kind, name)
        if not isinstance(entry_point, str) and not callable(entry_point):
            raise RegistryError(f"{self.kind} '{name}': the entry point must be callable "
                                f"or 'module:attr', got {entry_point!r}")
        with self._lock:
            if name in self._specs:
                raise RegistryError(f"{self.kind} '{name}' is already registered "
                                    f"(known: {', '.join(self._specs)})")
            spec = Spec(name, entry_point, description, MappingProxyType(dict(metadata)))
            self._specs[name] = spec
        return spec

    def register_family(self, prefix: str, entry_point: Any, *, argument: str = "ARG",
                        description: str = "", **metadata: Any) -> Spec:
        """Register parameterised names ``prefix:VALUE`` (``policy:PATH``).

        ``spec("prefix:VALUE")`` gives a spec named so whose entry point is
        ``entry_point`` called with ``argument=VALUE`` after the usual arguments;
        :meth:`names` does not list families (:meth:`families` does).

        Examples
        --------
        >>> toys = Registry("toy")
        >>> _ = toys.register_family("frac", "fractions:Fraction", argument="N")
        >>> toys.families(), toys.spec("frac:3").name
        (('frac:N',), 'frac:3')
        """
        self._ensure_builtins()
        _check_name(self.kind, prefix)
        with self._lock:
            if prefix in self._families or prefix in self._specs:
                raise RegistryError(f"{self.kind} '{prefix}' is already registered")
            self._families[prefix] = Spec(f"{prefix}:{argument}", entry_point, description,
                                          MappingProxyType(dict(metadata)))
        return self._families[prefix]

    def families(self) -> tuple[str, ...]:
        """The parameterised names, as patterns (``"policy:PATH"``)."""
        self._ensure_builtins()
        return tuple(s.name for s in self._families.values())

    def alias(self, name: str, target: str, *, description: str = "") -> Spec:
        """Register ``name`` as another name for ``target`` (e.g. ``"default"``).

        Raises
        ------
        RegistryError
            ``name`` taken, or ``target`` unknown or itself an alias.
        """
        self._ensure_builtins()
        _check_name(self.kind, name)
        with self._lock:
            if name in self._specs:
                raise RegistryError(f"{self.kind} '{name}' is already registered "
                                    f"(known: {', '.join(self._specs)})")
            base = self.spec(target)
            if base.alias_of is not None:
                raise RegistryError(f"{self.kind} alias '{name}': '{target}' is itself an alias")
            spec = Spec(name, base.entry_point, description or base.description,
                        base.metadata, alias_of=base.name)
            self._specs[name] = spec
        return spec

    def unregister(self, name: str) -> None:
        """Remove ``name`` and any alias of it (tests, plug-ins being reloaded).

        Raises
        ------
        RegistryError
            ``name`` unknown.
        """
        self.spec(name)
        with self._lock:
            for other in [n for n, s in self._specs.items() if s.alias_of == name]:
                del self._specs[other]
            del self._specs[name]

    # ---- queries -----------------------------------------------------------------------
    def names(self, aliases: bool = True) -> tuple[str, ...]:
        """Registered names in registration order (with the aliases unless ``aliases=False``)."""
        self._ensure_builtins()
        return tuple(n for n, s in self._specs.items() if aliases or s.alias_of is None)

    def spec(self, name: str) -> Spec:
        """The registration of ``name`` (an alias's own, with ``alias_of`` set).

        Raises
        ------
        RegistryError
            ``name`` unknown: one line listing the known names.
        """
        self._ensure_builtins()
        try:
            return self._specs[name]
        except (KeyError, TypeError):
            prefix, sep, value = name.partition(":") if isinstance(name, str) else ("", "", "")
            fam = self._families.get(prefix)
            if fam is None or not sep or not value:
                raise self.unknown(name) from None
            return Spec(name, _Bound(fam.entry_point, value), fam.description, fam.metadata)

    def resolve(self, name: str) -> str:
        """The registered name ``name`` stands for (an alias's target, else itself)."""
        s = self.spec(name)
        return s.alias_of or s.name

    def metadata(self, name: str) -> Mapping[str, Any]:
        """The read-only metadata of ``name``."""
        return self.spec(name).metadata

    def load(self, name: str) -> Any:
        """The entry point of ``name``, imported."""
        return self.spec(name).load()

    def make(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Call the entry point of ``name`` with the given arguments."""
        return self.load(name)(*args, **kwargs)

    def unknown(self, name: Any) -> RegistryError:
        """The error for an unknown name: one line listing the known ones."""
        return RegistryError(f"unknown {self.kind} {name!r} (known: {', '.join(self.names())})")

    def __contains__(self, name: object) -> bool:
        self._ensure_builtins()
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, names={list(self._specs)})"


@dataclass(frozen=True)
class _Bound:
    """A family's entry point with its ``argument`` bound (imported on first call)."""

    entry_point: Any
    argument: str

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return load_entry_point(self.entry_point)(*args, argument=self.argument, **kwargs)


def _check_name(kind: str, name: Any) -> None:
    ok = (isinstance(name, str) and name[:1].isalpha() and name.isascii() and name == name.lower()
          and all(c.isalnum() or c in "-_" for c in name))
    if not ok:
        raise RegistryError(f"{kind} name {name!r}: use lower-case letters, digits, '-' or '_', "
                            "starting with a letter")


controllers = Registry("controller", builtins=("ballplate.control.registry",))
"""Outer controllers: ``entry(params: RigParams, gains: Mapping) -> Controller``.

Metadata: ``gain_tables`` (tuple of :class:`ballplate.control.registry.GainTable`),
the rig file's ``[controller.<table>]`` tables the controller reads."""

cameras = Registry("camera backend", builtins=("ballplate.rig.backends",))
"""Camera backends: ``entry(ctx: BackendContext) -> FrameSource``.

Metadata: ``source`` (what ``camera.source`` names: ``"device"``, ``"file"`` or
None), ``boards`` (board backends it works with; None: any that accept it)."""

boards = Registry("board backend", builtins=("ballplate.rig.backends",))
"""Board backends: ``entry()`` gives an object with ``start(ctx)`` (before the
camera opens) and ``connect(ctx, source) -> Actuator`` (after).

Metadata: ``port`` (what ``board.port`` names: ``"device"`` or None),
``cameras`` (camera backends it works with; None: any that accept it),
``realtime`` (its clock is the wall clock), ``plant`` (True: it simulates the plant, whose
truth a rig file's ``[sim.truth]`` may set)."""


sweep_engines = Registry("sweep engine", builtins=("ballplate.sweep",))
"""Where a Monte Carlo sweep's samples run (``ballplate sweep --engine``):
``entry(job, indices, workers) -> iterator of rows`` in the order they finish, ``job(i)``
a picklable callable giving sample ``i``'s row (:mod:`ballplate.sweep`)."""


faults = Registry("fault", builtins=("ballplate.rig.faults",))
"""Fault kinds for simulated rigs (``--fault KIND[:ARGS]@T[+D]``, :mod:`ballplate.faults`):
``entry(spec: FaultSpec, seed: int) -> fault`` with ``begin(rig) -> str`` and
``end(rig) -> str`` (the alarm's message), optionally ``install(rig)`` (hooks that
must be known ahead, e.g. which frames come late) and ``on_volts(volts)``.

Metadata: ``args`` (tuple of :class:`ballplate.faults.FaultArg`), ``duration``
(``"required"``, ``"optional"`` or ``"none"``), ``boards`` (board backends it
works on), ``render`` (needs rendered frames), ``check`` (optional
``check(args, duration) -> str`` naming a bad combination), ``example`` (a spec
with ``{t}`` for its start, used by docs and ``ballplate.rig.faults.fault_cycle``).  Register with
:func:`register_fault`."""


def register_fault(name: str, entry_point: Callable[..., Any] | str, *, description: str,
                   args: tuple[Any, ...] = (), duration: str = "required",
                   boards: tuple[str, ...] = ("simulated",), render: bool = False,
                   check: Callable[..., Any] | None = None, example: str = "",
                   **metadata: Any) -> Spec:
    """Register a fault kind (see :data:`faults`).

    Parameters
    ----------
    name : str
        ``--fault NAME...``.
    entry_point : callable or str
        ``entry(spec, seed) -> fault``.
    description : str
        One line: what it does.
    args : tuple of FaultArg
        Its arguments, in the units of the edge.
    duration : str
        ``"required"`` (lasts ``D`` s), ``"optional"`` (without ``D``: to the end),
        ``"none"`` (an instant).
    boards : tuple of str
        Board backends it can be injected on.
    render : bool
        It acts on rendered frames only (refused on the fast path).
    check : callable, optional
        ``check(args_si, duration) -> str`` (empty when fine).
    example : str
        A typical spec with ``{t}`` for its start time, e.g. ``"drop@{t}+1"``.
    """
    if duration not in ("required", "optional", "none"):
        raise RegistryError(f"fault '{name}': duration must be 'required', 'optional' or "
                            f"'none', got {duration!r}")
    return faults.register(name, entry_point, description=description, args=tuple(args),
                           duration=duration, boards=tuple(boards), render=bool(render),
                           check=check, example=example, **metadata)


def register_controller(name: str, entry_point: Callable[..., Any] | str, *,
                        description: str = "", gain_tables: tuple[Any, ...] = (),
                        **metadata: Any) -> Spec:
    """Register an outer controller (see :data:`controllers`).

    Parameters
    ----------
    name : str
        ``--controller NAME``, ``controller.name = "NAME"``.
    entry_point : callable or str
        ``entry(params, gains) -> Controller``; ``gains`` maps each of the
        controller's table names to its values (design defaults with the rig
        file's overrides).
    description : str
        One line, shown in help texts and the rig template.
    gain_tables : tuple of GainTable
        The rig file's ``[controller.<table>]`` tables it reads.
    """
    return controllers.register(name, entry_point, description=description,
                                gain_tables=tuple(gain_tables), **metadata)


__all__ = [
    "Registry",
    "Spec",
    "boards",
    "cameras",
    "controllers",
    "faults",
    "load_entry_point",
    "register_controller",
    "register_fault",
]
