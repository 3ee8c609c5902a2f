"""The docstring examples of the model's modules run (doctest), and every public
function and class of the plant, its linearisation and the dynamics has one."""

from __future__ import annotations

import doctest
import importlib
import inspect

import pytest

MODULES = ["ballplate.model.kernels", "ballplate.model.dynamics", "ballplate.model.plant",
           "ballplate.model.linear"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.attempted > 0
    assert result.failed == 0


@pytest.mark.parametrize("name", MODULES[1:])
def test_every_public_function_has_an_example(name):
    module = importlib.import_module(name)
    missing = [n for n in module.__all__
               if (inspect.isfunction(getattr(module, n)) or inspect.isclass(getattr(module, n)))
               and ">>>" not in (getattr(module, n).__doc__ or "")]
    assert missing == []
