"""Lazy re-exports for a package's ``__init__`` (PEP 562): import a name on first use."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, exports: dict[str, str], namespace: dict[str, Any]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` re-exporting ``exports``.

    ``exports`` maps a public name to the module that defines it; the first
    access imports that module and caches the value in ``namespace`` (the
    package's ``globals()``).

    Examples
    --------
    >>> ns = {}
    >>> get, names = lazy_exports("demo", {"sqrt": "math"}, ns)
    >>> get("sqrt")(9.0), "sqrt" in ns, names()
    (3.0, True, ['sqrt'])
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted((set(namespace) - {"__builtins__"}) | set(exports)
                      if namespace else set(exports))

    return __getattr__, __dir__
