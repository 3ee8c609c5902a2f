"""The simulated rig's timing and inner loop, the Loop's data flow, loss handling, seeds."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import controller_names, make_controller
from ballplate.interfaces import Actuator, FrameSource
from ballplate.loop import LOOP_COLUMNS, Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.rig.record import RunRecorder
from ballplate.rig.simulated import SimulatedRig

P = RigParams()


def test_rig_implements_both_interfaces():
    rig = SimulatedRig(P, render=False)
    assert isinstance(rig, FrameSource) and isinstance(rig, Actuator)


def test_frames_are_captured_a_latency_before_delivery_at_the_captured_state():
    """Ideal rig, level plate, ball rolling at constant speed: truth = v t_capture."""
    p = P.ideal()
    v = np.array([0.02, -0.01])
    rig = SimulatedRig(p, ball_vel=tuple(v), render=False)
    for k in range(6):
        f = rig.read()
        assert f.index == k
        assert f.t_capture == pytest.approx(k * p.camera.period)
        assert f.t_delivery - f.t_capture == pytest.approx(p.camera.latency)
        np.testing.assert_allclose(f.truth["ball_pos"], v * f.t_capture, atol=1e-12)
        assert rig.plant.t == pytest.approx(f.t_delivery)


def test_roi_frames_carry_their_origin_and_size():
    rig = SimulatedRig(P, seed=1)
    f = rig.read(roi=(300, 200, 72, 60))
    assert f.image.shape == (60, 72) and f.image.dtype == np.uint8
    assert f.origin == (300, 200)
    full = rig.read()
    assert full.image.shape == (P.camera.height, P.camera.width)


def test_encoder_reading_matches_the_plant_counts():
    rig = SimulatedRig(P, render=False)
    rig.command_tilt(np.array([0.03, -0.02]))
    for _ in range(5):
        rig.read()
        np.testing.assert_allclose(rig.board.encoder_reading(),
                                   rig.plant.encoder_counts() * P.encoder.resolution, atol=1e-15)
        # the firmware holds that reading between ticks and reports it in counts
        assert rig.firmware.reading == rig.board.encoder_reading()
        assert rig.firmware.counts == tuple(int(c) for c in rig.plant.encoder_counts())


def test_inner_loop_holds_the_commanded_tilt():
    """Default rig (backlash, dead zone, quantisation): within 2 encoder counts after 0.5 s."""
    rig = SimulatedRig(P, render=False)
    cmd = np.array([0.02, -0.015])
    rig.command_tilt(cmd)
    for _ in range(25):
        rig.read()
    count_tilt = P.encoder.resolution * P.linkage.ratio
    assert np.all(np.abs(rig.measured_tilt() - cmd) <= 2 * count_tilt + 1e-12)


class ListRecorder:
    """Keeps the rows in memory (a Recorder for the test)."""

    def __init__(self):
        self.rows, self.summary = [], None

    def write(self, row):
        self.rows.append(row)

    def close(self, summary=None):
        self.summary = summary


def _loop(params=P, seed=0, start=(0.0, 0.0), recorder=None, source=None, name="default"):
    rig = SimulatedRig(params, seed=seed, ball_pos=start, render=False)
    loop = Loop(source or rig, rig, make_controller(name, params), TruthLocator(seed=seed + 1),
                params, estimator=BallEstimator(params), recorder=recorder)
    return loop, rig


def test_recorder_gets_one_row_per_frame_with_the_columns():
    rec = ListRecorder()
    loop, _ = _loop(recorder=rec)
    res = loop.run(Step((0, 0), (0.02, 0.01), 1.0), 1.0)
    assert len(rec.rows) == len(res.t) and set(rec.rows[0]) == set(LOOP_COLUMNS)
    np.testing.assert_allclose(np.diff(res.t), P.camera.period)
    np.testing.assert_allclose(res["latency_s"], P.camera.latency)


def test_same_seed_same_run_and_other_seed_differs():
    ref = Step((0, 0), (0.03, -0.02), 1.0)
    a = _loop(seed=4)[0].run(ref, 2.0)
    b = _loop(seed=4)[0].run(ref, 2.0)
    c = _loop(seed=5)[0].run(ref, 2.0)
    for col in ("x_m", "y_m", "alpha_cmd_rad", "x_meas_m"):
        np.testing.assert_array_equal(a[col], b[col])
    assert not np.array_equal(a["x_m"], c["x_m"])


class Hide:
    """A FrameSource wrapper that hides the ball between two capture times."""

    def __init__(self, rig, t0, t1):
        self.rig, self.t0, self.t1 = rig, t0, t1

    def read(self, roi=None):
        f = self.rig.read(roi)
        if f is not None and self.t0 <= f.t_capture < self.t1:
            f.truth = {**f.truth, "visible": False}
        return f

    def close(self):
        self.rig.close()


def test_ball_lost_levels_the_plate_resets_and_resumes():
    rig = SimulatedRig(P, seed=2, render=False)
    hide = Hide(rig, 2.0, 3.5)
    ctl = make_controller("default", P)
    resets, reset = [], ctl.reset

    def counted_reset():  # the integrators are cleared when lost and again on resuming
        resets.append(list(ctl.z))
        reset()

    ctl.reset = counted_reset
    loop = Loop(hide, rig, ctl, TruthLocator(seed=3), P, estimator=BallEstimator(P))
    res = loop.run(Step((0, 0), (0.04, 0.03), 1.0), 7.0)
    t = res.t
    status = res["status"]
    assert loop.lost_events == 1
    assert len(resets) == 2 and resets[0] != [0.0, 0.0]  # it had integrated something
    assert ctl.z != [0.0, 0.0]  # and integrates again after resuming
    lost = (t > 2.0 + 0.5 + 0.05) & (t < 3.5)  # after coast_time the status is "lost"
    assert np.all(status[lost] == 3)
    cmd = np.stack([res["alpha_cmd_rad"], res["beta_cmd_rad"]], axis=1)
    assert np.all(np.abs(cmd[(t > 3.3) & (t < 3.5)]) < 2e-3)  # levelled
    assert np.all(np.abs(np.diff(cmd[lost], axis=0)) <= P.limits.tilt_rate_max * 0.02 + 1e-12)
    final = res.xy()[t > 6.0].mean(axis=0)
    np.testing.assert_allclose(final, [0.04, 0.03], atol=1e-3)  # resumed and got there
    assert res.status == "ok"


def test_ball_leaving_the_plate_ends_the_run_cleanly():
    class Shove:
        name, step_smooth_time = "shove", 0.0

        def update(self, t, est, ref):
            return np.array([0.0, 0.15])

        def reset(self):
            pass

    rig = SimulatedRig(P, render=False)
    loop = Loop(rig, rig, Shove(), TruthLocator(), P)
    res = loop.run(Step((0, 0), (0, 0)), 10.0)
    assert res.status == "source_ended" and rig.status == "ball_left_plate"
    assert np.all(np.isfinite(res["x_m"])) and res.t[-1] < 10.0
    # the empty plate still comes to rest level (the plant integrates plate and motors on)
    assert np.max(np.abs(rig.measured_tilt())) > 0.1
    t_left = rig.plant.t
    assert rig.settle_level(timeout=2.0)
    assert np.max(np.abs(rig.plant.tilt() - P.imperfections.level_offset)) < 2e-3
    assert t_left < rig.plant.t < t_left + 2.0


@pytest.mark.parametrize("name", controller_names(aliases=False))
def test_random_targets_from_random_starts(name):
    """Fast path: three random start/target pairs within +-80 mm, error < 1 mm per axis
    (the paper's positioning claim, sec. 5)."""
    rng = np.random.default_rng(11)
    for _ in range(3):
        start, target = rng.uniform(-0.08, 0.08, size=(2, 2))
        loop, rig = _loop(start=tuple(start), name=name, seed=int(rng.integers(100)))
        ctrl = loop.controller
        res = loop.run(Step(tuple(start), tuple(target), ctrl.step_smooth_time), 8.0)
        assert rig.status == "ok"
        final = res.xy()[res.t > res.t[-1] - 1.0].mean(axis=0)
        assert np.all(np.abs(final - target) < 1e-3), (start, target, final)


def test_latency_not_a_multiple_of_the_inner_period_is_rounded():
    p = replace(P, camera=replace(P.camera, latency=0.0311))
    rig = SimulatedRig(p, render=False)
    f = rig.read()
    assert f.t_delivery - f.t_capture == pytest.approx(0.032)


class Blank:
    """A FrameSource wrapper that blanks the image (no ball in view) between capture times."""

    def __init__(self, rig, t0, t1):
        self.rig, self.t0, self.t1 = rig, t0, t1
        self.rois = []

    def read(self, roi=None):
        self.rois.append(roi)
        f = self.rig.read(roi)
        if f is not None and self.t0 <= f.t_capture < self.t1:
            f.image = np.full_like(f.image, 40)
        return f

    def close(self):
        self.rig.close()


def test_vision_loss_and_reacquisition_with_the_detector():
    """Rendered frames: a blank stretch is a miss; the loop asks for the full frame after a
    miss, windows while tracking, and finds the ball again after the loss."""
    from ballplate.loop import VisionLocator
    from ballplate.vision.camera import Camera

    rig = SimulatedRig(P, seed=6)
    src = Blank(rig, 1.5, 2.3)
    loop = Loop(src, rig, make_controller("default", P),
                VisionLocator(Camera.from_params(P), P), P)
    res = loop.run(Step((0, 0), (-0.03, 0.02), 1.0), 5.0)
    t, found = res.t, res["found"].astype(bool)
    tc = res["t_capture_s"]
    assert not np.any(found[(tc >= 1.5) & (tc < 2.3)])
    assert np.all(found[(tc < 1.5) | (tc > 2.4)])
    assert loop.lost_events == 1
    rois = src.rois[1:len(t)]  # roi asked for frame k+1 after frame k
    assert all(r is not None for r, f in zip(rois, found[:-1], strict=True) if f)
    assert all(r is None for r, f in zip(rois, found[:-1], strict=True) if not f)
    final = res.xy()[t > 4.0].mean(axis=0)
    np.testing.assert_allclose(final, [-0.03, 0.02], atol=1e-3)


def test_a_measured_camera_latency_other_than_the_rig_files_is_reported(tmp_path):
    """True latency 70 ms, rig file 30 ms: the estimator's latency bank finds it, the loop
    raises a ``camera_latency`` alarm naming it, and the result gives the latency in use;
    on the true belief no alarm (a bank step of 5 ms is within its resolution)."""
    belief = RigParams()
    truth = belief.with_values({"camera.latency": 0.07})
    for plant, expect in ((truth, True), (belief, False)):
        for seed in (0, 1):
            rig = SimulatedRig.mismatched(belief, plant, seed=seed, render=False)
            rec = RunRecorder(tmp_path / f"{expect}-{seed}", plots=False)
            loop = Loop(rig, rig, make_controller("default", belief), TruthLocator(seed=seed),
                        belief, estimator=BallEstimator(belief), recorder=rec)
            res = loop.run(Step((0.03, -0.02), (-0.03, 0.02), 0.5), 8.0)
            rec.close()
            assert res.status == "ok"
            summary = json.loads((rec.path / "summary.json").read_text())
            assert summary["camera_latency_ms"] == round(loop.estimator.latency * 1000, 1)
            assert [a["kind"] for a in summary["alarms"]] == [a["kind"] for a in
                                                             res.meta["alarms"]]
            said = [a["message"] for a in res.meta["alarms"] if a["kind"] == "camera_latency"]
            lat = res.meta["camera_latency_s"]
            assert lat == loop.estimator.latency
            if expect:
                assert said and "(rig file: 30 ms)" in said[-1]
                assert abs(lat - 0.07) <= 0.0101
                reported = float(said[-1].split("latency of ")[1].split(" ms")[0]) / 1000
                assert abs(reported - lat) < 0.01 and abs(reported - 0.07) <= 0.0101
            else:
                assert not said and abs(lat - 0.03) <= 0.0051


def test_truth_locator_block_noise_is_one_draw_of_two_per_sighting():
    """Noise drawn in blocks: the same bits as ``normal(0, sigma, 2)`` per sighting, also
    across a block boundary."""
    from ballplate.interfaces import Frame

    loc, ref = TruthLocator(sigma=3e-4, seed=7), np.random.default_rng(7)
    pos = np.random.default_rng(5).uniform(-0.1, 0.1, (TruthLocator.NOISE_BLOCK + 9, 2))
    for k, bp in enumerate(pos):
        f = Frame(image=np.zeros((0, 0), np.uint8), t_capture=0.0, index=k,
                  truth={"ball_pos": bp})
        got = loc.locate(f, np.zeros(2)).position
        assert np.array_equal(got, bp + ref.normal(0.0, 3e-4, 2)), k


class _GeometricTruth(TruthLocator):
    """TruthLocator the loop takes to use the geometry: it is given the capture tilt and
    the loop predicts where to look each frame."""

    geometric = True

    def locate(self, frame, tilt, predicted_uv=None):
        assert tilt.shape == (2,) and np.all(np.isfinite(tilt))
        return super().locate(frame, tilt, predicted_uv)


def test_skipping_the_tilt_and_the_window_prediction_changes_no_row():
    """A locator without geometry (``geometric = False``) gets the same run as one to
    which the loop passes the capture tilt and for which it predicts the next window
    every frame (both unused)."""
    runs = []
    for loc in (TruthLocator(seed=2), _GeometricTruth(seed=2)):
        rig = SimulatedRig(P, seed=4, ball_pos=(0.04, -0.02), render=False)
        loop = Loop(rig, rig, make_controller("default", P), loc, P)
        runs.append(loop.run(Step((0.04, -0.02), (0.0, 0.01), 1.0), 2.0))
    a, b = runs
    assert len(a) == len(b) == 100
    for c in LOOP_COLUMNS:
        assert np.array_equal(a[c], b[c], equal_nan=True), c


class _SigintAt(TruthLocator):
    """Sends this process SIGINT from inside ``locate`` at the given frames (mid-frame)."""

    def __init__(self, frames, seed=1):
        super().__init__(seed=seed)
        self.frames, self.calls = set(frames), 0

    def locate(self, frame, tilt, predicted_uv=None):
        import os
        import signal

        if self.calls in self.frames:
            os.kill(os.getpid(), signal.SIGINT)
        self.calls += 1
        return super().locate(frame, tilt, predicted_uv)


def _sigint_loop(frames, recorder):
    rig = SimulatedRig(P, seed=0, render=False)
    return Loop(rig, rig, make_controller("default", P), _SigintAt(frames), P,
                estimator=BallEstimator(P), recorder=recorder)


def test_ctrl_c_mid_frame_is_taken_after_the_frame_is_logged_and_counted():
    """SIGINT in the middle of frame 5 (inside the locator): the frame is finished,
    logged and counted, then KeyboardInterrupt; the default handler is back after."""
    import signal

    rec = ListRecorder()
    loop = _sigint_loop({5}, rec)
    with pytest.raises(KeyboardInterrupt):
        loop.run(Step((0, 0), (0.02, 0.01), 1.0), 2.0)
    assert loop.rows == 6 == len(rec.rows)  # frames 0-5, each whole
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_second_ctrl_c_before_the_frame_ends_raises_at_once():
    rec = ListRecorder()
    loop = _sigint_loop({5}, rec)
    first = loop.locator.locate

    def twice(frame, tilt, predicted_uv=None):
        import os
        import signal

        out = first(frame, tilt, predicted_uv)
        if loop.locator.calls == 6:  # frame 5 again: the second Ctrl-C
            os.kill(os.getpid(), signal.SIGINT)
        return out

    loop.locator.locate = twice
    with pytest.raises(KeyboardInterrupt):
        loop.run(Step((0, 0), (0.02, 0.01), 1.0), 2.0)
    assert loop.rows == 5 == len(rec.rows)  # frame 5 cut short, not logged


def test_ctrl_c_in_the_last_frame_is_not_lost():
    whole = _sigint_loop(set(), ListRecorder())
    whole.run(Step((0, 0), (0.02, 0.01), 1.0), 0.2)
    n = whole.rows  # frames 0 .. n - 1, the last one ends the run
    loop = _sigint_loop({n - 1}, ListRecorder())
    with pytest.raises(KeyboardInterrupt):
        loop.run(Step((0, 0), (0.02, 0.01), 1.0), 0.2)
    assert loop.rows == n


@pytest.mark.parametrize("latency", [0.03, 0.06])
def test_the_compiled_estimator_and_lqr_give_the_python_loop_bit_for_bit(latency):
    """The fast path with the estimator's and the LQR's compiled steps logs the same bits,
    every column of every frame, as with their Python methods (``compiled = False``), on
    the believed plant and on one whose camera is 30 ms later than believed (the latency
    bank switches)."""
    truth = P.with_values({"camera.latency": latency})
    runs = []
    for compiled in (True, False):
        rig = SimulatedRig.mismatched(P, truth, seed=4, ball_pos=(0.04, -0.02), render=False)
        ctl = make_controller("default", P)
        est = BallEstimator(P)
        ctl.compiled = est.compiled = compiled
        loop = Loop(rig, rig, ctl, TruthLocator(seed=4), P, estimator=est)
        move = Step((0.04, -0.02), (-0.03, 0.03), smooth_time=ctl.step_smooth_time)
        r = loop.run(move, duration=4.0)
        runs.append(({k: r[k].tobytes() for k in r.names}, r.status, est.n_latency_switches))
    assert runs[0] == runs[1]
    assert runs[0][1] == "ok"
    assert (runs[0][2] > 0) == (latency > P.camera.latency)


def test_the_limit_clip_is_the_nested_min_max_bit_for_bit():
    # loop._clip replaces min(max(min(max(x, c - s), c + s), -m), m) in Loop._limit: the
    # same float for every input, NaN and infinities, ties and signed zeros included
    from ballplate.loop import _clip

    rng = np.random.default_rng(5)
    special = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-300, -1e-300, 0.1, -0.1, 0.2]
    xs = [*special, *rng.normal(0.0, 0.2, 400).tolist()]
    cs = [*special, *rng.normal(0.0, 0.15, 40).tolist()]
    for step in (0.0, 0.01, 0.1, math.inf, math.nan):
        for m in (0.1, 0.0, math.inf):
            for c in cs:
                for x in xs:
                    want = min(max(min(max(x, c - step), c + step), -m), m)
                    got = _clip(x, c, step, m)
                    assert repr(got) == repr(want), (x, c, step, m)
