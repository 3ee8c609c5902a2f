"""The on-disk cache: keyed by inputs and code, atomic, robust to bad entries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ballplate import cache
from ballplate.model.params import RigParams


@pytest.fixture
def cdir(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV_DIR, str(tmp_path))
    monkeypatch.delenv(cache.ENV_SWITCH, raising=False)
    return tmp_path


def _counter():
    calls = []

    def compute():
        calls.append(1)
        return {"n": len(calls)}

    return calls, compute


def test_second_call_reads_the_disk(cdir):
    calls, compute = _counter()
    assert cache.cached("t", {"a": 1}, compute) == {"n": 1}
    assert cache.cached("t", {"a": 1}, compute) == {"n": 1}
    assert len(calls) == 1
    assert len(list(cdir.glob("t-*.json"))) == 1


def test_key_depends_on_inputs_params_and_code():
    p = RigParams()
    k = cache.key_of("c", {"params": p, "seed": 0}, ["ballplate.units"])
    assert k == cache.key_of("c", {"params": RigParams(), "seed": 0}, ["ballplate.units"])
    assert k != cache.key_of("c", {"params": p, "seed": 1}, ["ballplate.units"])
    lighter = p.replace(ball=p.ball.__class__(**{**p.ball.__dict__, "mass": p.ball.mass * 1.01}))
    assert k != cache.key_of("c", {"params": lighter, "seed": 0}, ["ballplate.units"])
    assert k != cache.key_of("c", {"params": p, "seed": 0}, ["ballplate.units", "ballplate.errors"])
    # floats are keyed exactly, not by their printed digits
    assert cache.key_of("c", 0.1 + 0.2) != cache.key_of("c", 0.3)


def test_code_change_invalidates(cdir, tmp_path, monkeypatch):
    mod = tmp_path / "pkg_for_cache_test.py"
    mod.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    calls, compute = _counter()
    cache.cached("code", {}, compute, modules=["pkg_for_cache_test"])
    mod.write_text("X = 2\n")
    cache.cached("code", {}, compute, modules=["pkg_for_cache_test"])
    assert len(calls) == 2


def test_corrupt_or_foreign_entry_is_recomputed(cdir):
    calls, compute = _counter()
    cache.cached("bad", {}, compute)
    (path,) = cdir.glob("bad-*.json")
    path.write_text("{ not json")
    assert cache.cached("bad", {}, compute) == {"n": 2}
    path.write_text(json.dumps({"key": "someone else's", "value": {"n": 99}}))
    assert cache.cached("bad", {}, compute) == {"n": 3}


def test_switched_off_and_unwritable(cdir, monkeypatch):
    calls, compute = _counter()
    monkeypatch.setenv(cache.ENV_SWITCH, "off")
    cache.cached("off", {}, compute)
    cache.cached("off", {}, compute)
    assert len(calls) == 2 and not list(cdir.iterdir())
    monkeypatch.setenv(cache.ENV_SWITCH, "on")
    blocker = cdir / "file"
    blocker.write_text("")
    monkeypatch.setenv(cache.ENV_DIR, str(blocker / "sub"))  # a folder that cannot exist
    assert cache.cached("ro", {}, compute) == {"n": 3}


def test_unserialisable_input_is_refused():
    with pytest.raises(TypeError, match="cannot serialise"):
        cache.key_of("x", object())


def test_calibrated_camera_uses_the_cache(cdir, monkeypatch):
    import ballplate.experiments as ex
    import ballplate.vision.calibrate as cal

    ex._calibration_matrix.cache_clear()
    first, _ = ex.calibrated_camera(RigParams(), seed=5)
    ex._calibration_matrix.cache_clear()

    def boom(*a, **k):
        raise AssertionError("recomputed although cached")

    monkeypatch.setattr(cal, "simulate_calibration", boom)
    again, _ = ex.calibrated_camera(RigParams(), seed=5)
    np.testing.assert_array_equal(first.M, again.M)  # bit for bit from the JSON entry
    ex._calibration_matrix.cache_clear()
