"""A simulated camera whose truth differs from the belief stamps frames as a real one.

The loop sees ``t_capture = t_delivery - believed latency``; the true capture
instant and latency stay in the frame's truth and in the log's
``t_capture_true_s``.  The run's metrics compare truth and reference at the TRUE
capture instant: checked against a recomputation from the plant's own time series
sampled at the camera's exposure times ``k / fps`` (independent of the log's stamps).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step, parse_trajectory, trajectory_period
from ballplate.control.registry import make_controller
from ballplate.experiments import step_metrics
from ballplate.loop import Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig

BELIEF = RigParams()
TRUTH = BELIEF.with_values({"camera.latency": 0.060})


def test_frames_are_stamped_with_the_believed_latency():
    rig = SimulatedRig.mismatched(BELIEF, TRUTH, render=False)
    for k in range(5):
        f = rig.read()
        assert f.t_delivery == pytest.approx(k / 50 + 0.060, abs=1e-12)  # the true latency
        assert f.t_delivery - f.t_capture == pytest.approx(0.030, abs=1e-12)  # as believed
        assert f.truth["t_capture"] == pytest.approx(k / 50, abs=1e-12)
        assert f.truth["latency"] == pytest.approx(0.060, abs=1e-12)
    plain = SimulatedRig(TRUTH, render=False).read()  # no belief given: the true instant
    assert plain.t_capture == 0.0 and "t_capture" not in plain.truth
    assert SimulatedRig.mismatched(BELIEF, BELIEF).believed_latency is None


def test_jittered_truth_stays_hidden_from_the_loop():
    truth = TRUTH.with_values({"camera.latency_jitter": 0.005})
    rig = SimulatedRig.mismatched(BELIEF, truth, render=False, seed=3)
    frames = [rig.read() for _ in range(40)]
    seen = np.array([f.t_delivery - f.t_capture for f in frames])
    true = np.array([f.truth["latency"] for f in frames])
    np.testing.assert_allclose(seen, 0.030, atol=1e-12)
    assert true.std() > 2e-3 and abs(true.mean() - 0.060) < 4e-3


def _run(reference, duration: float, name: str = "pid"):
    """A fast-path run on the 60 ms truth believed 30 ms, with the plant's own series."""
    rig = SimulatedRig.mismatched(BELIEF, TRUTH, render=False, seed=2)
    series: dict[int, np.ndarray] = {0: rig.plant.ball_position()}
    step = rig.board.step

    def recording_step() -> None:  # the plant's position after every inner tick
        step()
        series[round(rig.board.t * 1000)] = rig.plant.ball_position()

    rig.board.step = recording_step
    rig.board.compiled = False  # every inner tick through step (the compiled board skips it)
    loop = Loop(rig, rig, make_controller(name, BELIEF), TruthLocator(seed=2), BELIEF,
                estimator=BallEstimator(BELIEF))
    res = loop.run(reference, duration)
    assert res.status == "ok"
    # the exposure instants k / fps, from the camera's schedule, not from the log
    t_exp = np.arange(len(res)) / BELIEF.camera.fps
    pos = np.array([series[round(t * 1000)] for t in t_exp])
    return res, t_exp, pos


def test_log_separates_the_camera_stamp_from_the_true_capture():
    res, t_exp, pos = _run(Step((0.0, 0.0), (0.05, 0.05)), 1.0)
    np.testing.assert_allclose(res["t_capture_true_s"], t_exp, atol=1e-12)
    np.testing.assert_allclose(res["t_capture_s"] - res["t_capture_true_s"], 0.030, atol=1e-12)
    np.testing.assert_allclose(res["latency_s"], 0.030, atol=1e-12)  # what the loop sees
    np.testing.assert_array_equal(np.stack([res["x_m"], res["y_m"]], 1), pos)


def test_step_metrics_read_settling_at_the_true_capture_instants():
    start, target = np.zeros(2), np.array([0.05, 0.05])
    res, t_exp, pos = _run(Step(start, target), 5.0)
    row = step_metrics(res, start, target)
    outside = np.nonzero(np.linalg.norm(pos - target, axis=1) > 2e-3)[0]
    expected = float(t_exp[outside[-1] + 1])
    assert row["settling_time_s"] == pytest.approx(expected, abs=1e-9)
    # at the camera's stamps it would read 30 ms later: the test tells them apart
    assert not math.isclose(row["settling_time_s"], expected + 0.030, abs_tol=1e-3)


def test_tracking_compares_ball_and_reference_at_the_true_capture_instant():
    center = (0.0, 0.0)
    ref = parse_trajectory("circle:50,8", center)
    period = trajectory_period(ref)
    res, t_exp, pos = _run(ref, period + 2.0)
    row = step_metrics(res, center, center, period=period, reference=ref)
    after = t_exp >= period

    def rms(t_ref: np.ndarray) -> float:
        r = np.array([ref(float(t)).position for t in t_ref])
        return 1e3 * math.sqrt(np.mean(np.sum((pos[after] - r) ** 2, axis=1)))

    true_rms = rms(t_exp[after])
    assert row["tracking_rms_mm"] == pytest.approx(true_rms, abs=2e-4)
    # the reference at the camera's stamps (30 ms later on a 39 mm/s path) is another figure
    assert abs(rms(t_exp[after] + 0.030) - true_rms) > 0.3
