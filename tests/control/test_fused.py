"""The fused frame (ballplate.control.fused): one compiled call for the estimator's update
and prediction and the LQR's law, the same run bit for bit as the general path."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate import RigParams, SimulatedRig, make_controller
from ballplate.control.estimate import BallEstimator
from ballplate.control.fused import FusedFrame
from ballplate.control.reference import Circle, Step
from ballplate.loop import LOOP_COLUMNS, Loop, TruthLocator
from ballplate.testing import mismatched_plant


def _run(fused: bool, params, truth=None, faults=(), move=None, duration=6.0, seed=0,
         sigma=2.5e-4):
    rig = SimulatedRig.mismatched(params, truth, seed=seed, ball_pos=(0.05, 0.03),
                                  render=False)
    if faults:
        rig.inject_faults(list(faults))
    ctl = make_controller("default", params)
    loop = Loop(rig, rig, ctl, TruthLocator(sigma=sigma, seed=seed + 1), params)
    assert loop._fused is not None
    loop.fused = fused  # the switch, read every frame
    loop.chunked = False  # frame by frame (the chunks: tests/test_chunked.py)
    move = move or Step((0.05, 0.03), (0.0, 0.0), smooth_time=ctl.step_smooth_time)
    r = loop.run(move, duration=duration)
    return r, loop


CASES = {
    "nominal step": dict(),
    "circle": dict(move=Circle((0.0, 0.0), 0.05, 8.0, ramp_time=1.0)),
    # a believed latency 30 ms off: the latency bank switches hypotheses
    "latency bank": dict(truth="latency"),
    "all mismatches": dict(truth="all"),
    # an occlusion beyond the coast time: lost, levelled, found again (controller reset)
    "lost and found": dict(faults=("occlusion@1.5+1",)),
    # no frames for 0.5 s: the controller restarts after the gap (RESUME_GAP)
    "frames dropped": dict(faults=("drop@2+0.5",)),
    # a push: gated-out measurements, then the restart on their straight path
    "push": dict(faults=("push:vx=300@2",)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_loop_is_the_general_loop_bit_for_bit(case, monkeypatch):
    kw = dict(CASES[case])
    p = RigParams()
    truth = kw.pop("truth", None)
    kw["truth"] = mismatched_plant(p, truth) if truth else None
    calls = []
    frame = FusedFrame.frame
    monkeypatch.setattr(FusedFrame, "frame", lambda self, *a: calls.append(1) or frame(self, *a))
    a, la = _run(True, p, **kw)
    n_fused = len(calls)
    b, lb = _run(False, p, **kw)
    assert n_fused == len(a) and len(calls) == n_fused  # every frame fused, then none
    assert a.status == b.status and len(a) == len(b) > 100
    for col in LOOP_COLUMNS:
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    assert a.meta == b.meta  # alarms, lost events, the latency in use
    ea, eb = la.estimator, lb.estimator
    assert (ea.n_rejected, ea.n_reacquired, ea.n_latency_switches) == (
        eb.n_rejected, eb.n_reacquired, eb.n_latency_switches)
    np.testing.assert_array_equal(ea.x, eb.x)
    np.testing.assert_array_equal(ea.P, eb.P)
    np.testing.assert_array_equal(la.controller._st, lb.controller._st)


def test_the_cases_reach_the_paths_they_are_for():
    """The cases above do what they are for (else the comparison could not fail there)."""
    p = RigParams()
    _, lost = _run(True, p, faults=("occlusion@1.5+1",))
    assert lost.lost_events >= 1
    _, bank = _run(True, p, truth=mismatched_plant(p, "latency"))
    assert bank.estimator.n_latency_switches >= 1
    _, push = _run(True, p, faults=("push:vx=300@2",))
    assert push.estimator.n_rejected >= 1


def test_a_part_without_the_compiled_interface_falls_back():
    p = RigParams()
    est = BallEstimator(p)
    assert FusedFrame.offer(est, make_controller("lqr", p)) is not None
    assert FusedFrame.offer(est, make_controller("pid", p)) is None  # no fused_law
    assert FusedFrame.offer(object(), make_controller("lqr", p)) is None  # no fused_filter
    rig = SimulatedRig(p, render=False)
    assert Loop(rig, rig, make_controller("pid", p), TruthLocator(), p)._fused is None
    assert Loop(rig, rig, make_controller("mpc", p), TruthLocator(), p)._fused is None
    assert Loop(rig, rig, make_controller("lqr", p), TruthLocator(), p)._fused is not None

    class Logged(BallEstimator):  # its own update: the fused frame would skip it
        def update(self, t_capture, position):
            return super().update(t_capture, position)

    class Plain(type(make_controller("lqr", p))):  # its own reset
        def reset(self):
            super().reset()

    assert FusedFrame.offer(Logged(p), make_controller("lqr", p)) is None
    assert FusedFrame.offer(est, Plain(p)) is None

    class Off(Loop):
        fused = False

    assert Off(rig, rig, make_controller("lqr", p), TruthLocator(), p)._fused is None


def test_parts_that_switch_their_kernels_off_run_the_general_methods():
    """``compiled = False`` on either part: the fused frame calls the Python methods,
    the same run as a loop without it."""
    p = RigParams()
    runs = []
    for fused in (True, False):
        rig = SimulatedRig(p, seed=2, ball_pos=(0.04, -0.02), render=False)
        ctl = make_controller("lqr", p)
        ctl.compiled = False
        loop = Loop(rig, rig, ctl, TruthLocator(seed=3), p)
        if not fused:
            loop.fused = False
        runs.append(loop.run(Step((0.04, -0.02), (0.0, 0.0)), duration=2.0))
    for col in LOOP_COLUMNS:
        np.testing.assert_array_equal(runs[0][col], runs[1][col], err_msg=col)


def test_frame_equals_the_three_calls():
    """FusedFrame.frame against update, estimate and the controller's update, frame by
    frame on the same inputs (a jump that is gated out, a miss, a reset)."""
    p = RigParams()
    est_a, est_b = BallEstimator(p), BallEstimator(p)
    ctl_a, ctl_b = make_controller("lqr", p), make_controller("lqr", p)
    fused = FusedFrame.offer(est_a, ctl_a)
    rng = np.random.default_rng(0)
    ref = Step((0.0, 0.0), (0.0, 0.0), smooth_time=1.0)
    for k in range(200):
        t_cap, t_now = 0.02 * k, 0.02 * k + 0.03
        tilt = rng.normal(0.0, 0.01, 2)
        est_a.record_tilt(t_now, tilt)
        est_b.record_tilt(t_now, tilt)
        z = np.array([0.05 - 1e-4 * k, 0.02]) + rng.normal(0.0, 2.5e-4, 2)
        if k in (50, 51):
            z = z + 0.1  # gated out
        if k % 37 == 5:
            z = None
        reset = k == 120
        r = ref(t_now)
        acc_a, e_a, cmd = fused.frame(t_cap, z, t_now, r, reset)
        acc_b = est_b.update(t_cap, z)
        e_b = est_b.estimate(t_now)
        assert acc_a == acc_b and e_a.status == e_b.status
        for name in ("position", "velocity", "std", "tilt", "measured", "model_position",
                     "model_velocity"):
            np.testing.assert_array_equal(getattr(e_a, name), getattr(e_b, name))
        if e_b.status in ("tracking", "coasting"):
            if reset:
                ctl_b.reset()
            if cmd is None:  # left to the general methods this frame
                if reset:
                    ctl_a.reset()
                cmd = ctl_a.update(t_now, e_a, r)
            np.testing.assert_array_equal(cmd, ctl_b.update(t_now, e_b, r))
        else:
            assert cmd is None
        np.testing.assert_array_equal(ctl_a._st, ctl_b._st)
