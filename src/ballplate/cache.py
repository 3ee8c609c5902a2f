"""A small on-disk cache for expensive, deterministic results (the simulated calibration).

An entry is keyed by everything the result depends on: a name, the inputs
(any value that :func:`key_of` can serialise: dataclasses such as
``RigParams``, numbers, strings, arrays) and the source code of the modules
that compute it, so editing the code, the parameters or the seed computes
afresh.  Entries are JSON files, written atomically (temporary file, then
rename), so a crash or two processes at once never leave a half-written entry;
an unreadable entry is recomputed.

Where: ``$BALLPLATE_CACHE_DIR``, else ``$XDG_CACHE_HOME/ballplate``, else
``~/.cache/ballplate``.  ``BALLPLATE_CACHE=off`` switches the cache off.

Examples
--------
>>> import tempfile, os
>>> os.environ["BALLPLATE_CACHE_DIR"] = tempfile.mkdtemp()
>>> calls = []
>>> def square(x):
...     calls.append(x)
...     return {"value": x * x}
>>> cached("demo", {"x": 3}, lambda: square(3), modules=())["value"]
9
>>> cached("demo", {"x": 3}, lambda: square(3), modules=())["value"], calls
(9, [3])
>>> del os.environ["BALLPLATE_CACHE_DIR"]
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ballplate import __version__

ENV_DIR = "BALLPLATE_CACHE_DIR"
ENV_SWITCH = "BALLPLATE_CACHE"


def cache_dir() -> Path:
    """The cache folder (not created here)."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ballplate"


def enabled() -> bool:
    """False when ``BALLPLATE_CACHE`` is ``off``, ``0`` or ``no``."""
    return os.environ.get(ENV_SWITCH, "on").strip().lower() not in ("off", "0", "no", "false")


def _plain(value: Any) -> Any:
    """A JSON-serialisable, order-stable form of ``value`` (floats exactly, via repr)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"__type__": type(value).__qualname__,
                **{f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _plain(value.tolist())
    if isinstance(value, float):
        return repr(value) if not math.isfinite(value) else value.hex()
    if value is None or isinstance(value, (bool, int, str)):
        return value
    raise TypeError(f"cache key: cannot serialise {type(value).__name__}")


def _source_digest(modules: Iterable[str]) -> str:
    h = hashlib.sha256()
    for name in sorted(modules):
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"cache key: no module {name}")
        h.update(name.encode())
        h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()


def key_of(name: str, inputs: Any, modules: Iterable[str] = ()) -> str:
    """The entry key: SHA-256 of the name, the inputs, the package version and the code."""
    payload = json.dumps({"name": name, "version": __version__, "inputs": _plain(inputs),
                          "code": _source_digest(modules)}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def cached(name: str, inputs: Any, compute: Callable[[], dict[str, Any]],
           modules: Iterable[str] = ()) -> dict[str, Any]:
    """``compute()`` once per distinct key; later calls read it back from disk.

    Parameters
    ----------
    name : str
        What is cached (part of the key and of the file name).
    inputs : object
        Everything the result depends on besides the code (serialised with :func:`_plain`).
    compute : callable
        Returns a JSON-serialisable dict (lists of floats for arrays).
    modules : iterable of str
        Dotted names of the modules whose source the result depends on.

    Returns
    -------
    dict
        What ``compute()`` returned, or the stored copy of it.
    """
    if not enabled():
        return compute()
    key = key_of(name, inputs, modules)
    path = cache_dir() / f"{name}-{key[:32]}.json"
    try:
        with open(path, encoding="utf-8") as f:
            entry = json.load(f)
        if entry.get("key") == key:
            return entry["value"]
    except (OSError, ValueError, KeyError, TypeError):
        pass  # missing or unreadable: compute afresh
    value = compute()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"key": key, "name": name, "value": value}, f)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only or full disk costs only the speed-up
    return value


__all__ = ["cache_dir", "cached", "enabled", "key_of"]
