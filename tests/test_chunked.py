"""The loop's compiled chunks (ballplate.chunked): the same run bit for bit as frame by frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ballplate import RigParams, SimulatedRig, make_controller, units
from ballplate.chunked import ChunkRun
from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Circle, Figure8, Square, Step, sample_ahead
from ballplate.loop import LOOP_COLUMNS, Loop, TruthLocator
from ballplate.testing import MISMATCHES, mismatched_plant


def _loop(chunked: bool, params, truth=None, start=(0.05, 0.03), seed=0, controller="default",
          sigma=2.5e-4, **rig_kw):
    rig = SimulatedRig.mismatched(params, truth, seed=seed, ball_pos=start, render=False,
                                  **rig_kw)
    ctl = make_controller(controller, params)
    loop = Loop(rig, rig, ctl, TruthLocator(sigma=sigma, seed=seed + 1), params,
                estimator=BallEstimator(params))
    loop.chunked = chunked
    return loop


def _same(a, b, la, lb) -> None:
    """Two runs and their loops: every column, the meta and the state left behind."""
    assert a.status == b.status and len(a) == len(b)
    for col in LOOP_COLUMNS:
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    assert a.meta == b.meta  # alarms (their times), lost events, the latency in use
    ea, eb = la.estimator, lb.estimator
    for name in ("t_meas", "t_last_accept", "_t_stamp", "last_nis", "_sel",
                 "n_latency_switches", "n_rejected", "n_reacquired", "fresh", "_tt", "_ua",
                 "initialised"):
        va, vb = getattr(ea, name), getattr(eb, name)
        assert va == vb or (va != va and vb != vb), name
    for name in ("x", "P", "_xb", "_score", "measured"):
        np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name), err_msg=name)
    # the live tilt samples (where they sit in the arrays is the arrays' business)
    np.testing.assert_array_equal(ea._hv[0], eb._hv[0])
    np.testing.assert_array_equal(ea._hv[1], eb._hv[1])
    if hasattr(la.controller, "_st"):  # the LQR's state
        np.testing.assert_array_equal(la.controller._st, lb.controller._st)
    np.testing.assert_array_equal(la.tilt_cmd, lb.tilt_cmd)
    for name in ("_t_last", "t_run", "_latency_moved", "_off_since", "_last_index", "rows",
                 "lost_events", "_raised", "_ramp_until", "_was_lost"):
        assert getattr(la, name) == getattr(lb, name), name
    assert repr(la._last_row) == repr(lb._last_row)  # the values and their types
    ra, rb = la.source, lb.source
    assert ra._next == rb._next
    ba, bb = ra.board, rb.board
    assert (ba.tick, ba._next_frame, ba._next_capture, ba._reading) == (
        bb.tick, bb._next_frame, bb._next_capture, bb._reading)
    assert [(k, t) for k, t, _ in ba.captures] == [(k, t) for k, t, _ in bb.captures]
    for (_, _, ta), (_, _, tb) in zip(ba.captures, bb.captures, strict=True):
        for key in ("ball_pos", "ball_vel", "tilt", "measured_tilt"):
            np.testing.assert_array_equal(ta[key], tb[key])
    np.testing.assert_array_equal(ra.plant._s, rb.plant._s)
    assert ra.plant._steps == rb.plant._steps
    fa, fb = ra.firmware, rb.firmware
    for name in ("ticks", "_last_heard", "_target", "_ref", "_crank_ref", "volts", "_reading",
                 "_tilt_read", "limited"):
        assert getattr(fa, name) == getattr(fb, name), name
    for pa, pb in zip(fa.pids, fb.pids, strict=True):
        assert (pa.integral, pa.dterm, pa.u, pa._y_prev, pa._r_prev, pa._fresh) == (
            pb.integral, pb.dterm, pb.u, pb._y_prev, pb._r_prev, pb._fresh)
    assert la.locator._noise[la.locator._next:la.locator._next + 8] == (
        lb.locator._noise[lb.locator._next:lb.locator._next + 8])


def _both(move, duration, **kw):
    out = []
    for chunked in (True, False):
        loop = _loop(chunked, **kw)
        out.append((loop.run(move, duration=duration), loop))
    (a, la), (b, lb) = out
    _same(a, b, la, lb)
    assert lb.chunk_frames == 0
    return a, la


P = RigParams()

CASES = {
    "nominal step": dict(move=Step((0.05, 0.03), (0.0, 0.0), smooth_time=1.0)),
    "raw step": dict(move=Step((0.05, 0.03), (-0.04, 0.02))),
    "circle": dict(move=Circle((0.0, 0.0), 0.05, 8.0), duration=12.0),
    "figure-8": dict(move=Figure8((0.0, 0.0), 0.04, 8.0, ramp_time=1.0), duration=10.0),
    "square": dict(move=Square((0.0, 0.0), 0.04, 8.0), duration=10.0),
    "pid (no fused law: frame by frame)": dict(controller="pid"),
    # the believed latency 30 ms off: the latency bank switches, camera_latency alarms
    "latency bank": dict(truth=P.with_values({"camera.latency": 0.06}), duration=20.0),
    # stamped with the believed latency, the truth's latency 200 ms: off the plate
    "off the plate": dict(truth=P.with_values({"camera.latency": 0.2}), seed=4,
                          start=(0.0, 0.0), move=Step((0.0, 0.0), (0.05, 0.05)),
                          duration=10.0),
    "no measurement noise": dict(sigma=0.0),
    # commands reach the board 4 or 24 ms after they are sent (queued in the kernel)
    "command delay": dict(truth=P.with_values({"imperfections.command_delay": 0.004})),
    "long command delay": dict(truth=P.with_values({"imperfections.command_delay": 0.024})),
    "jitter and delay": dict(truth=P.with_values({"camera.latency_jitter": 0.005,
                                                  "imperfections.command_delay": 0.004})),
    # 8 ms of latency jitter: frames delivered two at a tick, late-frame alarms
    "latency jitter": dict(truth=P.with_values({"camera.latency_jitter": 0.008}), seed=2),
}
CASES.update({f"mismatch {k}": dict(truth=mismatched_plant(P, k)) for k in MISMATCHES})


@pytest.mark.parametrize("case", sorted(CASES))
def test_chunks_are_the_frame_by_frame_run_bit_for_bit(case):
    kw = dict(CASES[case])
    move = kw.pop("move", Step((0.05, 0.03), (0.0, 0.0), smooth_time=1.0))
    duration = kw.pop("duration", 8.0)
    a, la = _both(move, duration, params=P, **kw)
    if kw.get("controller") == "pid":
        assert la.chunk_frames == 0
    elif case == "off the plate":  # it leaves in a frame a chunk began: that frame in Python
        assert a.status == "source_ended" and la.source.status == "ball_left_plate"
        assert la.chunk_frames >= 10
    else:
        assert la.chunk_frames > 0.5 * len(a)
    if case == "latency bank":
        assert la.estimator.n_latency_switches > 0
        assert any(x["kind"] == "camera_latency" for x in a.meta["alarms"])


def test_table2_moves_bit_for_bit():
    from ballplate.experiments import load_table2

    for row in load_table2()[:3]:  # mm
        start, target = (tuple(units.mm_to_m(v) for v in p) for p in (row.start, row.target))
        ref = Step(start, target, smooth_time=1.0)
        _, la = _both(ref, 5.0, params=P, start=start)
        assert la.chunk_frames > 200


def test_a_second_run_goes_on_from_the_state_chunks_left():
    """The Python objects a chunk leaves behind are the general path's: a second run, frame
    by frame on both loops, is the same."""
    move = Step((0.05, 0.03), (0.0, 0.0), smooth_time=1.0)
    la, lb = _loop(True, P), _loop(False, P)
    la.run(move, duration=3.0)
    lb.run(move, duration=3.0)
    assert la.chunk_frames > 100
    la.chunked = False
    a = la.run(move, duration=5.0, t0=0.0)
    b = lb.run(move, duration=5.0, t0=0.0)
    _same(a, b, la, lb)


def test_the_log_and_progress_are_the_same(tmp_path):
    from ballplate.rig.record import RunRecorder

    texts, shown = [], []
    for chunked in (True, False):
        rec = RunRecorder(tmp_path / f"run{chunked}", plots=False)
        loop = _loop(chunked, P)
        loop.recorder = rec
        ticks: list[float] = []
        loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=4.0, progress=ticks.append,
                 log=rec.path)
        rec.close()
        texts.append((rec.path / "log.csv").read_bytes())
        shown.append(ticks)
    assert texts[0] == texts[1] and shown[0] == shown[1] and len(shown[0]) == 200


def test_a_stop_asked_from_progress_ends_at_the_chunk():
    """``progress`` sees a chunk's rows after it ran: a stop asked there ends the run at the
    chunk's end, the rows up to it those of the frame-by-frame run."""
    runs = []
    for chunked in (True, False):
        loop = _loop(chunked, P)

        def progress(t, loop=loop):
            if t >= 2.0:
                loop.stop("asked")

        runs.append(loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=20.0,
                             progress=progress))
    a, b = runs
    assert a.status == b.status == "safe_stop" and len(a) >= len(b)
    for col in LOOP_COLUMNS:
        np.testing.assert_array_equal(a[col][:len(b)], b[col], err_msg=col)


def test_parts_without_the_protocol_run_frame_by_frame():
    class Locator(TruthLocator):  # its own locate: the noise protocol is not its own
        def locate(self, frame, tilt, predicted_uv=None):
            return super().locate(frame, tilt, predicted_uv)

    rig = SimulatedRig(P, render=False)
    assert ChunkRun.offer(Loop(rig, rig, make_controller("lqr", P), Locator(), P)) is None
    assert ChunkRun.offer(Loop(rig, rig, make_controller("pid", P), TruthLocator(), P)) is None
    loop = Loop(rig, rig, make_controller("lqr", P), TruthLocator(), P)
    assert ChunkRun.offer(loop) is not None
    loop.step = loop.step  # a wrapped step (a bench's timer) is called every frame
    assert ChunkRun.offer(loop) is None
    loop = Loop(rig, rig, make_controller("lqr", P), TruthLocator(), P)
    est = loop.estimator
    est.record_tilt = est.record_tilt  # an instance's own method
    assert ChunkRun.offer(loop) is None
    # a rig the kernel does not cover now: a firmware PID with a rate limit
    loop = _loop(True, P)
    loop.source.firmware.pids[0].rate_max = 50.0
    r = loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=2.0)
    assert loop.chunk_frames == 0 and len(r) == 100
    loop = _loop(True, P)
    loop.source.inject_faults(["push:vx=100@1"])
    loop2 = Loop(loop.source, loop.source, loop.controller, loop.locator, P)
    assert ChunkRun.offer(loop2) is None  # a device that observes every row


def test_ticks_ahead_are_the_clock_s():
    from ballplate.rig.simulated import FrameClock

    for fps in (25.0, 29.97, 30.0, 50.0, 60.0):
        for lat in (0.0, 0.03, 0.0333, 0.061):
            q = P.with_values({"camera.fps": fps, "camera.latency": lat})
            clock = FrameClock(q, start_tick=40)
            cap, dlv = clock.ticks_ahead(7, 300)
            assert cap.tolist() == [clock.capture_tick(k) for k in range(7, 307)]
            assert dlv.tolist() == [clock.delivery_tick(k) for k in range(7, 307)]
    jitter = P.with_values({"camera.latency_jitter": 0.004})
    a, b = FrameClock(jitter, seed=3), FrameClock(jitter, seed=3)
    cap, dlv = a.ticks_ahead(0, 200)  # drawn ahead, then asked frame by frame: the same
    assert dlv.tolist() == [b.delivery_tick(k) for k in range(200)] == [
        a.delivery_tick(k) for k in range(200)]
    assert len(set(np.diff(dlv).tolist())) > 3  # jittered
    a.delay = lambda tick: 0.0
    assert a.ticks_ahead(0, 3) is None  # a fault's hook: frame by frame


@pytest.mark.parametrize("ref", [Step((0.0, 0.0), (0.05, 0.0), 1.0), Step((0.0, 0.0), (0.0, 0.1)),
                                 Circle((0.0, 0.0), 0.05, 8.0, ramp_time=1.0),
                                 Figure8((0.01, 0.0), 0.04, 8.0), Square((0.0, 0.0), 0.04, 8.0)])
def test_sample_ahead_is_the_reference(ref):
    for t0 in (0.0, 0.53, 3.0):
        ts = t0 + 0.02 * np.arange(120)
        got = sample_ahead(ref, ts)
        want = np.array([np.concatenate(ref(t)) for t in ts.tolist()])
        np.testing.assert_array_equal(got, want)


def test_gated_frames_go_to_python_and_chunks_resume():
    """Measurements the gate refuses (a noisy locator) end a chunk; their frames run in
    Python and the chunks resume after them."""
    loop = _loop(True, P, sigma=2e-3)  # noisy: gated-out measurements now and then
    r = loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=10.0)
    b = _loop(False, P, sigma=2e-3)
    rb = b.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=10.0)
    _same(r, rb, loop, b)
    assert loop.estimator.n_rejected > 0 and 0 < loop.chunk_frames < len(r)
    assert math.isfinite(r["x_est_m"][-1])


def test_a_run_from_a_later_t0_in_chunks():
    move = Step((0.05, 0.03), (0.0, 0.0), smooth_time=1.0)
    later = Step((0.0, 0.0), (0.03, -0.02), smooth_time=1.0, t0=0.5)
    runs = []
    for chunked in (True, False):
        loop = _loop(chunked, P)
        loop.run(move, duration=3.0)
        t0 = loop.source.board.t
        runs.append((loop.run(later, duration=4.0, t0=t0), loop))
    (a, la), (b, lb) = runs
    _same(a, b, la, lb)
    assert la.chunk_frames > 150 and a["t_s"][0] < 0.05


def test_ctrl_c_is_taken_between_chunks():
    """Ctrl-C during a run in chunks: KeyboardInterrupt after the chunk under way, its rows
    counted; the state left is the frame-by-frame run's after as many frames."""
    import os
    import signal

    loop = _loop(True, P)
    asked: list[float] = []

    def progress(t):
        if t >= 1.0 and not asked:
            asked.append(t)
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=20.0, progress=progress)
    n = loop.rows
    assert asked and 50 < n <= 1 + 50 + ChunkRun.MAX_FRAMES and loop.chunk_frames > 0
    b = _loop(False, P)
    rb = b.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=(n - 1) * 0.02 + 0.03 - 1e-9)
    assert len(rb) == n
    ra = loop.result("ok")
    _same(ra, rb, loop, b)


def test_a_write_that_fails_mid_chunk_counts_the_rows_written():
    class Full:  # a recorder whose disk fills up at row 120
        def __init__(self):
            self.rows = []

        def write(self, row):
            if len(self.rows) == 120:
                raise OSError("disk full")
            self.rows.append(repr(row))

    logs = []
    for chunked in (True, False):
        loop = _loop(chunked, P)
        loop.recorder = rec = Full()
        with pytest.raises(OSError):
            loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=8.0)
        assert loop.rows == 120 and repr(loop._last_row) == rec.rows[-1]
        logs.append(rec.rows)
    assert logs[0] == logs[1]  # the same rows, their values and types


def test_a_method_patched_on_its_class_is_called_frame_by_frame(monkeypatch):
    from ballplate.rig.simulated import SimulatedBoard

    calls = []
    run_to = SimulatedBoard.run_to

    def counted(self, tick, stop_on_exit=False):
        calls.append(tick)
        return run_to(self, tick, stop_on_exit)

    monkeypatch.setattr(SimulatedBoard, "run_to", counted)
    loop = _loop(True, P)
    r = loop.run(Step((0.05, 0.03), (0.0, 0.0), 1.0), duration=2.0)
    assert loop.chunk_frames == 0 and len(calls) == len(r) == 100
