"""The benchmarks' shared helpers (``bench/_table.py``): the host-scaled targets."""

from __future__ import annotations

import doctest
import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture(scope="module")
def table():
    spec = importlib.util.spec_from_file_location("_bench_table", BENCH / "_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_doctests(table):
    assert doctest.testmod(table).failed == 0


def test_scaled_targets_go_with_the_host(table):
    # a host half as fast as issue 13's: half the speed, twice the wall time
    assert table.scaled(20000.0, 0.5) == 10000.0
    assert table.scaled(10.0, 0.5, time_target=True) == 20.0
    # a faster host makes each target harder, not easier
    assert table.scaled(500.0, 2.0) == 1000.0
    assert table.scaled(10.0, 2.0, time_target=True) == 5.0
    assert table.scaled(100.0, None) is None
