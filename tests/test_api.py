"""The public API re-exported from ``ballplate`` resolves, lazily, to the defining module."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import ballplate


@pytest.mark.parametrize("name", [n for n in ballplate.__all__ if n != "__version__"])
def test_every_exported_name_resolves_to_its_module(name):
    obj = getattr(ballplate, name)
    module = importlib.import_module(ballplate._EXPORTS[name])
    assert getattr(module, name) is obj
    assert obj.__doc__, f"ballplate.{name} has no docstring"


def test_every_public_name_has_an_example():
    """Each public name's docstring carries a runnable example (run by ``--doctest-modules``)."""
    missing = [n for n in ballplate.__all__
               if n != "__version__" and ">>>" not in (getattr(ballplate, n).__doc__ or "")]
    assert missing == [], f"no '>>>' example in the docstring of: {', '.join(missing)}"


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ballplate.nope  # noqa: B018


def test_import_ballplate_loads_no_numerics():
    code = "import sys, ballplate; print('numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
