"""Camera knocks (SimulatedRig.move_camera) and the drift watch (issue 10, item 4).

The loop localises with the camera calibrated on the simulator; at t = 5 s the
simulator's true camera is knocked from the progress callback.  Every result
runs on the nominal plant and on a mismatched one (tests/control/test_mismatch.py:
hollow ball, +15 ms latency, motor +10 %, friction x2, all at once).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.experiments import calibrated_camera, run_failure
from ballplate.loop import Loop, VisionLocator
from ballplate.model.params import RigParams
from ballplate.rig.simulated import FramePatches, SimulatedRig
from ballplate.vision.camera import Camera
from ballplate.vision.detect import detect_markers
from ballplate.vision.drift import DriftConfig, DriftWatch, correct_pose, marker_world

BELIEF = RigParams()
WATCH = DriftConfig()
TARGET = (0.05, 0.05)  # paper Table 2, first row, m
T_BUMP = 5.0  # s


def _run(truth: RigParams, knock: dict | None, config: DriftConfig | None = WATCH,
         duration: float = 10.0):
    """Table 2's first move with the calibrated camera; ``knock`` at T_BUMP."""
    rig = SimulatedRig(truth, seed=1)
    ctl = make_controller("default", BELIEF)
    watch = DriftWatch(BELIEF, config) if config is not None else None
    loop = Loop(rig, rig, ctl, VisionLocator(calibrated_camera(BELIEF, 0)[0], BELIEF), BELIEF,
                estimator=BallEstimator(BELIEF), watch=watch)
    knocked = []

    def progress(t: float) -> None:
        if knock is not None and t >= T_BUMP and not knocked:
            rig.move_camera(**knock)
            knocked.append(t)

    res = loop.run(Step((0.0, 0.0), TARGET, ctl.step_smooth_time), duration, progress=progress)
    err = np.hypot(res["x_m"] - TARGET[0], res["y_m"] - TARGET[1])
    return rig, loop, res, err, (knocked[0] if knocked else None)


def _mismatched(p: RigParams) -> RigParams:
    """Every mismatch at once (``ballplate.testing.mismatched_plant``)."""
    from ballplate.testing import mismatched_plant

    return mismatched_plant(p, "all")


PLANTS = {"nominal": BELIEF, "mismatched": _mismatched(BELIEF)}


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_a_one_degree_pitch_knock_is_seen_within_1s_and_corrected_within_3s(plant):
    rig, loop, res, err, t_k = _run(PLANTS[plant], {"pitch": math.radians(1.0)})
    assert res.status == "ok"
    kinds = [(a.kind, a.t_s) for a in loop.alarms]
    assert [k for k, _ in kinds] == ["camera_moved", "camera_corrected"]
    assert 0 < kinds[0][1] - t_k <= 1.0  # s
    after = res.t >= t_k + 3.0
    assert err[after].max() < 0.3e-3  # m: back under 0.3 mm within 3 s, and stays
    # the vision agrees with the truth again (the corrected camera)
    meas = np.hypot(res["x_meas_m"] - res["x_m"], res["y_meas_m"] - res["y_m"])
    assert np.nanmax(meas[after]) < 0.3e-3
    assert loop.watch.corrections[0]["residual_px"] < 0.5


def test_without_the_watch_the_knock_goes_unnoticed_and_costs_millimetres():
    """The failure the watch prevents: the vision says on target, the ball is 14 mm off.
    Nothing names the camera's move: the only alarm is the latency bank's misreading of
    the shifted positions as another camera latency (``camera_latency``, 20 ms after the
    knock; with ``EstimatorConfig.latency_gain`` 1, the bank before, no alarm at all)."""
    _, loop, res, err, t_k = _run(BELIEF, {"pitch": math.radians(1.0)}, config=None)
    last = res.t >= res.t[-1] - 1.0
    meas = np.hypot(res["x_meas_m"] - TARGET[0], res["y_meas_m"] - TARGET[1])
    assert err[last].min() > 10e-3 and np.nanmax(meas[last]) < 0.5e-3
    assert {a.kind for a in loop.alarms} <= {"camera_latency"}
    assert all(a.t_s > t_k for a in loop.alarms)


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_a_five_degree_knock_stops_the_run_with_the_plate_level(plant):
    rig, loop, res, err, t_k = _run(PLANTS[plant], {"pitch": math.radians(5.0)})
    assert res.status == "safe_stop"
    assert res.t[-1] - t_k <= 1.0  # stopped within 1 s of the knock
    assert [a.kind for a in loop.alarms] == ["camera_moved"]
    assert "plate levelled, run stopped" in res.meta["stop_reason"]
    reason = run_failure(res, rig.status)  # the CLI's exit 1 and its line
    assert reason is not None and reason.startswith("the camera moved")
    assert res["alpha_cmd_rad"][-1] == 0.0 and res["beta_cmd_rad"][-1] == 0.0
    assert rig.settle_level()  # the plate reads level
    assert np.abs(rig.measured_tilt()).max() < 2e-3


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_no_false_alarm_without_a_knock(plant):
    _, loop, res, err, _ = _run(PLANTS[plant], None)
    assert res.status == "ok" and len(loop.alarms) == 0
    assert loop.watch.drift_px < 1.0  # px: the calibrated camera explains the markers


def test_without_auto_correct_the_knock_is_reported_and_the_run_goes_on():
    """The knock is reported first; the uncorrected camera's positions then also make the
    latency bank adopt another latency (a ``camera_latency`` alarm after it; with
    ``EstimatorConfig.latency_gain`` 1, the bank before, none)."""
    _, loop, res, err, t_k = _run(BELIEF, {"pitch": math.radians(1.0)},
                                  DriftConfig(auto_correct=False), duration=7.0)
    assert res.status == "ok"
    kinds = [a.kind for a in loop.alarms]
    assert kinds[0] == "camera_moved" and set(kinds[1:]) <= {"camera_latency"}
    assert loop.watch.state == "moved" and not loop.watch.corrections


@pytest.mark.parametrize("knock", [{"roll": math.radians(1.0)}, {"yaw": math.radians(2.0)},
                                   {"shift": (0.008, -0.004, 0.01)}])
def test_roll_yaw_and_shift_knocks_are_corrected(knock):
    p = BELIEF
    rig = SimulatedRig(p, seed=2, ball_pos=(0.02, 0.0))
    loop = Loop(rig, rig, make_controller("default", p),
                VisionLocator(calibrated_camera(p, 0)[0], p), p, watch=DriftWatch(p))
    ref = Step((0.02, 0.0), (0.0, 0.0))
    loop.run(ref, 1.0)
    rig.move_camera(**knock)
    res = loop.run(ref, 2.0)
    alarms = list(loop.alarms)
    assert [a.kind for a in alarms] == ["camera_moved", "camera_corrected"]
    assert alarms[0].t_s - 1.0 <= 1.0  # s after the knock
    meas = np.hypot(res["x_meas_m"] - res["x_m"], res["y_meas_m"] - res["y_m"])
    assert np.nanmax(meas[res.t > alarms[1].t_s]) < 0.3e-3  # m, once corrected


def test_move_camera_moves_the_rendered_camera_only():
    p = BELIEF
    rig = SimulatedRig(p, seed=0)
    calibrated = calibrated_camera(p, 0)[0]
    M_cal, M_true = calibrated.M.copy(), rig.camera.M.copy()
    rig.move_camera(roll=0.01, pitch=-0.02, yaw=0.03, shift=(0.01, 0.0, -0.02))
    np.testing.assert_array_equal(calibrated.M, M_cal)  # the calibration is not touched
    assert not np.allclose(rig.camera.M, M_true)
    assert rig.renderer.camera is rig.camera
    # the rendered markers are where the moved camera puts them
    W = marker_world(p, (0.0, 0.0))
    found = detect_markers(rig.renderer.render_markers((0.0, 0.0)), rig.camera.project(W))
    assert np.nanmax(np.abs(found - rig.camera.project(W))) < 0.2  # px
    # the centre moved by the shift; a pure rotation keeps it
    C0 = Camera(M_true).centre
    np.testing.assert_allclose(rig.camera.centre - C0, (0.01, 0.0, -0.02), atol=1e-9)
    turned = Camera(M_true).moved(np.eye(3))
    np.testing.assert_allclose(turned.M, Camera(M_true).M, atol=1e-12)


def test_correct_pose_recovers_a_knocked_camera_from_noisy_markers():
    p = BELIEF
    cam = calibrated_camera(p, 0)[0]
    rng = np.random.default_rng(5)
    from ballplate.model.dynamics import plate_rotation

    knocked = cam.moved(plate_rotation(np.radians([0.7, -0.9])), shift=(0.004, 0.002, 0.0))
    tilt = np.radians([3.0, -2.0])
    W = marker_world(p, tilt)
    uv = knocked.project(W) + rng.normal(0, 0.05, (9, 2))
    fixed = correct_pose(cam, W, uv)
    g = np.linspace(-0.12, 0.12, 7)
    P = np.array([[x, y, 0.0] for x in g for y in g])
    assert np.abs(fixed.project(P) - knocked.project(P)).max() < 0.2  # px over the plate


def test_cli_simulate_takes_the_auto_correct_switch(tmp_path):
    import json

    from click.testing import CliRunner

    from ballplate.cli import main

    for flag in ("--auto-correct", "--no-auto-correct"):
        r = CliRunner().invoke(main, ["simulate", "--target", "5,0", "--duration", "1.2",
                                      flag, "--quiet", "--out", str(tmp_path / flag)])
        assert r.exit_code == 0, r.output
        summary = json.loads((tmp_path / flag / "summary.json").read_text())
        assert summary["alarm_count"] == 0


# ---- the watch reads marker windows, not the whole frame (CAP_WINDOWS) ----------------------
def test_marker_windows_give_the_whole_frame_measurement():
    p = BELIEF
    whole, windowed = SimulatedRig(p, seed=3, ball_pos=(0.03, -0.02)), SimulatedRig(
        p, seed=3, ball_pos=(0.03, -0.02))
    watch = DriftWatch(p)
    cam = whole.camera
    for rig in (whole, windowed):
        rig.move_camera(pitch=math.radians(0.5))  # the markers are off where cam puts them
    tilt = np.array([0.01, -0.02])
    for rig in (whole, windowed):
        rig.command_tilt(tilt)
    for _ in range(15):
        full = whole.read()
        wins = watch.windows(cam, tilt)
        part = windowed.read((300, 200, 64, 64), windows=wins)
    assert len(wins) == 9 and part.image.shape == (64, 64)
    # each window is that crop of the same frame (one noise draw per frame)
    assert np.array_equal(part.image, full.image[200:264, 300:364])
    for (u0, v0), patch in part.windows:
        h, w = patch.shape
        assert np.array_equal(patch, full.image[v0:v0 + h, u0:u0 + w])
    t_meas = part.truth["measured_tilt"]
    img = watch._from_windows(cam, part, t_meas)
    assert img is not None
    got = watch.measure(cam, img, t_meas)[2]
    want = watch.measure(cam, full.image, t_meas)[2]
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isfinite(got).all() and np.hypot(*(got - watch.measure(cam, img, t_meas)[1]).T
                                               ).min() > WATCH.threshold_px
    # windows that do not hold every search square (one missing): no check from them
    short = windowed.read((300, 200, 64, 64), windows=watch.windows(cam, tilt)[1:])
    assert watch._from_windows(cam, short, short.truth["measured_tilt"]) is None
    whole.read()  # the frame of `short`: the two rigs in step again
    # each window cut in two halves: every square is held by the union of two windows
    halves = []
    for u0, v0, w, h in watch.windows(cam, tilt):
        halves += [(u0, v0, w // 2, h), (u0 + w // 2, v0, w - w // 2, h)]
    split = windowed.read((300, 200, 64, 64), windows=halves)
    full = whole.read()
    img = watch._from_windows(cam, split, split.truth["measured_tilt"])
    assert img is not None
    assert np.array_equal(watch.measure(cam, img, split.truth["measured_tilt"])[2],
                          watch.measure(cam, full.image, split.truth["measured_tilt"])[2],
                          equal_nan=True)
    # one half missing: not held
    gap = windowed.read((300, 200, 64, 64), windows=halves[1:])
    assert watch._from_windows(cam, gap, gap.truth["measured_tilt"]) is None


def test_the_loop_reads_windows_on_watched_frames_and_still_corrects_a_knock():
    reads = []
    rig = SimulatedRig(BELIEF, seed=1)
    read = rig.read
    rig.read = lambda roi=None, windows=None: (reads.append((roi, windows)),
                                               read(roi, windows=windows))[1]
    watch = DriftWatch(BELIEF)
    loop = Loop(rig, rig, make_controller("default", BELIEF),
                VisionLocator(calibrated_camera(BELIEF, 0)[0], BELIEF), BELIEF, watch=watch)
    loop.run(Step((0.0, 0.0), (0.0, 0.0)), 0.5)
    watched = [r for r in reads if r[1]]
    assert len(watched) >= 3 and all(r[0] is not None for r in watched)
    assert not any(r[0] is None for r in reads[2:])  # no whole frame once tracking
    rig.move_camera(pitch=math.radians(1.0))
    loop.run(Step((0.0, 0.0), (0.0, 0.0)), 0.8)
    assert loop.alarms.kinds() == ["camera_moved", "camera_corrected"]


def test_compiled_marker_pixels_are_marker_world_projected():
    """drift._markers_seen (compiled) against marker_world (numpy, eq. 11) and
    Camera.project (eq. 6), to round-off, over tilts, for eq. 10's camera and a knocked
    one; and the search squares placed from them on the same pixels."""
    from ballplate.vision.camera import Camera
    from ballplate.vision.drift import _markers_seen, marker_world

    rng = np.random.default_rng(8)
    cam = Camera.from_params(BELIEF)
    for c in (cam, cam.moved(np.eye(3), shift=(0.01, -0.02, 0.03))):
        for _ in range(500):
            tilt = rng.uniform(-0.2, 0.2, 2)
            W, uv = _markers_seen(BELIEF, c, tilt)
            want = marker_world(BELIEF, tilt)
            assert np.abs(W - want).max() <= 1e-15
            assert np.abs(uv - c.project(want)).max() <= 1e-9
            assert np.array_equal(np.round(uv), np.round(c.project(want)))


def test_markers_expected_near_the_ball_are_not_searched_and_the_rest_unchanged():
    """A marker expected near the ball is left out of the search; every marker's result is
    that of searching all nine and discarding the ones near the ball afterwards."""
    from ballplate.vision.camera import Camera
    from ballplate.vision.detect import detect_markers
    from ballplate.vision.drift import _markers_seen
    from ballplate.vision.localize import ball_centre_world
    from ballplate.vision.render import Renderer

    p = BELIEF
    cam = Camera.from_params(p)
    watch = DriftWatch(p)
    tilt = np.array([0.01, -0.02])
    for pos in ((0.055, 0.055), (0.0, 0.0), (-0.1, 0.02), (0.118, 0.0)):
        img = Renderer(cam, p, seed=2).render(tilt, pos)
        W, exp = _markers_seen(p, cam, tilt)
        ball_uv = cam.sphere_image_centre(ball_centre_world(p, tilt, np.array(pos)),
                                          p.ball.radius)
        got = watch.measure(cam, img, tilt, ball_uv)[2]
        every = detect_markers(img, exp, search_radius=watch.config.search_px)
        r_px = p.ball.radius * 1e3 / watch._scale(cam) + 12.0
        near = (np.hypot(*(exp - ball_uv).T) < r_px + watch.config.search_px / 2) | (
            np.hypot(*(every - ball_uv).T) < r_px)
        every[near] = np.nan
        assert np.array_equal(got, every, equal_nan=True)
        assert np.isnan(got).any() == bool(near.any())


def test_compiled_search_squares_are_python_rounded_squares():
    """drift._squares (one compiled call) against the per-marker Python squares
    (``round`` half to even, clipped to the sensor), ties, edges, NaN and far pixels
    included (the reused canvas is exercised by the windows test above: its later frames
    are pasted over the earlier ones')."""
    from ballplate.vision.drift import _squares

    rng = np.random.default_rng(4)
    uv = np.concatenate([rng.uniform(-80, 720, (400, 2)), rng.integers(-60, 700, (100, 2)) + 0.5,
                         [[np.nan, 3.0], [np.inf, 2.0], [1e12, 5.0], [-1e12, 5.0]]])
    w, h, s = 640, 480, 40
    got = _squares(uv, s, w, h)
    for (eu, ev), (x0, y0, x1, y1) in zip(uv.tolist(), got.tolist(), strict=True):
        if not (math.isfinite(eu) and math.isfinite(ev)):
            assert x1 <= x0
            continue
        want = (max(round(eu) - s, 0), max(round(ev) - s, 0), min(round(eu) + s + 1, w),
                min(round(ev) + s + 1, h))
        if want[2] <= want[0] or want[3] <= want[1]:
            assert x1 <= x0 or y1 <= y0
        else:
            assert (x0, y0, x1, y1) == want


def test_windows_drawn_on_demand_give_the_measurement_of_the_drawn_windows():
    """A simulated frame's windows are drawn when looked at (``FramePatches``); the watch
    draws only the squares it searches.  Over frames of a tilting plate, a knocked camera
    and the ball near markers, the canvas gives the same markers as the windows drawn
    whole (``tuple(frame.windows)``, the eager path) and as the whole frame; the same
    frames are skipped (windows that do not hold a square)."""
    p = BELIEF
    lazy_rig, whole = (SimulatedRig(p, seed=4, ball_pos=(0.06, 0.055)) for _ in range(2))
    lazy_w, eager_w = DriftWatch(p), DriftWatch(p)
    cam = lazy_rig.camera
    for rig in (lazy_rig, whole):
        rig.move_camera(pitch=math.radians(0.3))
    rng = np.random.default_rng(0)
    guess = np.zeros(2)
    skipped = 0
    for k in range(30):
        tilt = rng.uniform(-0.05, 0.05, 2)
        for rig in (lazy_rig, whole):
            rig.command_tilt(tilt)
        wins = lazy_w.windows(cam, guess)
        frame = lazy_rig.read((300, 200, 72, 72), windows=wins)
        full = whole.read()
        assert isinstance(frame.windows, FramePatches) and frame.windows._items is None
        t_meas = frame.truth["measured_tilt"]
        img = lazy_w._from_windows(cam, frame, t_meas)
        assert frame.windows._items is None  # the windows themselves were never drawn
        eager = replace(frame, windows=tuple(frame.windows))
        ref = eager_w._from_windows(cam, eager, t_meas)
        assert (img is None) == (ref is None)
        guess = t_meas if k % 4 else t_meas + 0.6  # every 4th: windows off the squares
        if img is None:
            skipped += 1
            continue
        uv = frame.truth["ball_pos"]
        for ball_uv in (None, cam.project(np.array([[uv[0], uv[1], 0.0]]))[0]):
            got = lazy_w.measure(cam, img, t_meas, ball_uv)[2]
            assert np.array_equal(got, eager_w.measure(cam, ref, t_meas, ball_uv)[2],
                                  equal_nan=True)
            assert np.array_equal(got, lazy_w.measure(cam, full.image, t_meas, ball_uv)[2],
                                  equal_nan=True)
            assert np.isfinite(got).sum() >= (9 if ball_uv is None else 5)
    assert 0 < skipped < 30  # both kinds of frames were seen


def test_compiled_check_helpers_are_the_numpy_expressions_they_replace():
    """drift._search_plan, _hide_near, _drop_near and _drifts (compiled) against the numpy
    they replaced, bit for bit: the squares, the windows as corners, the squares no single
    window holds and the boxes drawn; the rows hidden near the ball (np.hypot); the drifts
    of the rows found.  Ties at the reach, NaN and infinite rows included."""
    from ballplate.vision.drift import (
        _drifts,
        _drop_near,
        _hide_near,
        _outside_windows,
        _search_plan,
        _squares,
    )

    rng = np.random.default_rng(8)
    for trial in range(200):
        uv = rng.uniform(-60, 700, (9, 2))
        uv[rng.random(9) < 0.1] = np.nan
        rects = np.column_stack([rng.integers(-20, 640, (4, 2)), rng.integers(0, 200, (4, 2))])
        if trial % 3 == 0:  # windows around the squares (mostly holding them)
            c = np.rint(np.nan_to_num(uv)).astype(np.int64)
            rects = np.column_stack([c - 48, np.full((9, 2), 97)])
        s = int(rng.integers(1, 50))
        sq, corners, out, n_out, boxes = _search_plan(uv, s, 640, 480, rects)
        want_corners = np.array([(u0, v0, u0 + pw, v0 + ph) for u0, v0, pw, ph in
                                 rects.tolist()], np.int64).reshape(-1, 4)
        assert np.array_equal(sq, _squares(uv, s, 640, 480))
        assert np.array_equal(corners, want_corners)
        assert np.array_equal(out, _outside_windows(sq, want_corners))
        assert n_out == int(out.sum())
        want_boxes = [(x0, y0, x1 - x0, y1 - y0) for x0, y0, x1, y1 in sq.tolist()
                      if x1 > x0 and y1 > y0]
        assert boxes.tolist() == [list(b) for b in want_boxes]
    for _ in range(200):
        exp = rng.uniform(0, 640, (9, 2))
        found = exp + rng.normal(0, 5, (9, 2))
        found[rng.random(9) < 0.2, int(rng.integers(2))] = np.nan
        found[rng.random(9) < 0.05] = np.inf
        ball = rng.uniform(0, 640, 2)
        reach = float(rng.uniform(10, 200))
        exp[0] = ball + [reach, 0.0]  # exactly at the reach: kept (strictly closer hidden)
        near = np.hypot(*(exp - ball).T) < reach
        look = exp.copy()
        look[near] = np.nan
        assert np.array_equal(_hide_near(exp, *ball.tolist(), reach), look, equal_nan=True)
        got = found.copy()
        _drop_near(got, *ball.tolist(), reach)
        want = found.copy()
        want[np.hypot(*(found - ball).T) < reach] = np.nan
        assert np.array_equal(got, want, equal_nan=True)
        ok = np.all(np.isfinite(found), axis=1)
        assert _drifts(found, exp).tolist() == np.hypot(*(found - exp)[ok].T).tolist()
