"""Every registered controller on plants it was not designed from.

The controller, the estimator and the loop believe the default rig
(``RigParams()``); the simulated plant is another one: a hollow ball
(I/(m r^2) = 2/3 instead of 2/5), 45 ms camera latency instead of 30 ms, motor
resistance +10 %, rolling resistance and static friction doubled, and all of
them at once.  Fast path (true capture-time position plus the estimator's
assumed 0.25 mm noise), the three Table 2 moves, 8 s each, seed 1.

Measured (worst of the three moves, mean over the last second):

| truth       | pid     | lqr     | mpc     |
|-------------|---------|---------|---------|
| hollow ball | 0.38 mm | 0.10 mm | 0.23 mm |
| latency     | 0.42 mm | 0.13 mm | 0.34 mm |
| motor       | 0.42 mm | 0.06 mm | 0.19 mm |
| friction x2 | 1.12 mm | 0.15 mm | 0.25 mm |
| all of them | 1.00 mm | 0.23 mm | 0.46 mm |

The paper's PID exceeds the paper's 1 mm with doubled friction (its integral
is slow against the static-friction dead zone); the bounds below hold what is
measured, with a margin, so a regression shows.  The LQR's column is with its command
low-passed at rest (``LQRController.rest_smooth_time``; before it: 0.43, 0.46, 0.38, 0.35,
0.43 mm, the plate jittering with the estimate's noise).
"""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.lqr import LQRController
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.loop import Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.registry import controllers
from ballplate.rig.simulated import SimulatedRig
from ballplate.testing import mismatched_plant

BELIEF = RigParams()
MOVES = ((0.05, 0.05), (0.04, -0.02), (-0.02, 0.03))  # paper Table 2 targets, m
BOUND_M = {"pid": 1.4e-3, "lqr": 0.4e-3, "mpc": 0.6e-3}


def _truth(kind: str) -> RigParams:
    return mismatched_plant(BELIEF, kind)


@pytest.mark.parametrize("kind", ["hollow", "latency", "motor", "friction", "all"])
@pytest.mark.parametrize("name", controllers.names(aliases=False))
def test_controller_reaches_table2_on_a_plant_it_was_not_designed_from(name, kind):
    truth = _truth(kind)
    assert truth != BELIEF
    for target in MOVES:
        rig = SimulatedRig(truth, seed=1, render=False)
        ctl = make_controller(name, BELIEF)
        loop = Loop(rig, rig, ctl, TruthLocator(seed=1), BELIEF,
                    estimator=BallEstimator(BELIEF))
        res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
        assert res.status == "ok" and loop.lost_events == 0, (name, kind, target, res.status)
        last = res.t >= res.t[-1] - 1.0
        err = max(abs(res["x_m"][last].mean() - target[0]),
                  abs(res["y_m"][last].mean() - target[1]))
        assert err <= BOUND_M.get(name, 1.0e-3), (name, kind, target, err)


def _rest_run(truth, seed: int, rest_smooth_time: float) -> tuple[float, float]:
    """Move (0, 0) -> (50, 50) mm, 8 s, fast path, frames stamped with the believed latency:
    the std of the command's frame-to-frame change over the last 2 s (rad) and the final
    error (mean of the last second, largest axis, m)."""
    target = MOVES[0]
    rig = SimulatedRig.mismatched(BELIEF, truth, seed=seed, render=False)
    ctl = make_controller("lqr", BELIEF)
    ctl.rest_smooth_time = rest_smooth_time
    loop = Loop(rig, rig, ctl, TruthLocator(seed=seed + 1), BELIEF,
                estimator=BallEstimator(BELIEF))
    res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
    assert res.status == "ok"
    tail = res.t >= res.t[-1] - 2.0
    jitter = max(float(np.std(np.diff(res[f"{a}_cmd_rad"][tail]))) for a in ("alpha", "beta"))
    last = res.t >= res.t[-1] - 1.0
    err = max(abs(res["x_m"][last].mean() - target[0]), abs(res["y_m"][last].mean() - target[1]))
    return jitter, err


@pytest.mark.parametrize("kind", ["friction", "all"])
def test_lqr_at_rest_no_longer_jitters_the_plate_and_walks_the_ball(kind):
    """The estimate of a ball at rest carries the located position's noise (0.25 mm), which
    the LQR law turned into plate jitter of ~10 mrad frame to frame: its tilt and angular
    acceleration (eq. 4's c beta_dd) broke the ball's static friction and walked it about
    the target.  With the command low-passed at rest (``rest_smooth_time``) the jitter is
    under a third and the final error, over seeds 0-2, lower (measured, std of the
    frame-to-frame change / mean final error: friction x2 8.2-8.8 -> 1.9-2.5 mrad,
    0.25 -> 0.08 mm; all mismatches 8.8-9.4 -> 2.3-2.9 mrad, 0.26 -> 0.11 mm)."""
    truth = _truth(kind)
    on = [_rest_run(truth, s, LQRController.rest_smooth_time) for s in range(3)]
    off = [_rest_run(truth, s, 0.0) for s in range(3)]
    for (j_on, _), (j_off, _) in zip(on, off, strict=True):
        assert j_on < j_off / 3.0, (kind, j_on, j_off)
    assert np.mean([e for _, e in on]) < np.mean([e for _, e in off]), (kind, on, off)


# The camera-in-the-loop plants of issue 12's sweep: the belief is an identified rig
# (latency 57 ms, inertia ratio 0.49), the gains those ``tune`` chose (LQR integral x0.7,
# input x2), the truth one of the sweep's worst plants.
_ID_BELIEF = BELIEF.with_values({"camera.latency": 0.057, "ball.inertia_ratio": 0.4875},
                                source="an identified rig")
_ID_GAINS = {"integral": 0.0028, "input": 0.06}


def _id_truth(latency: float, inertia_ratio: float, friction: float, stiction: float,
              motor: list[float]) -> RigParams:
    b = _ID_BELIEF
    return b.with_values({
        "camera.latency": latency, "ball.inertia_ratio": inertia_ratio,
        "imperfections.rolling_resistance": b.imperfections.rolling_resistance * friction,
        "imperfections.static_tilt": b.imperfections.static_tilt * stiction,
        "imperfections.motor_gain_error": motor}, source="a plant of issue 12's sweep")


def test_lqr_rest_low_pass_waits_for_the_arrival_on_an_early_camera(monkeypatch):
    """A solid ball, the camera at 34 ms believed 57, friction x2.6 and stiction x2.4
    (sample 59 of the sweep), camera in the loop: with the rest low-pass engaged on
    the first frame near the target (``rest_dwell`` 0) the arrival became a poorly damped
    oscillation about the 2 mm band and the move settled in 1.62 s; waiting
    ``rest_dwell`` (1 s) it settles in 1.08 s (measured, seed 2, 50 mm x 50 mm).  Measured
    with the latency bank of then (``latency_gain`` 1, ``latency_switch`` 6), which kept
    the estimate 23 ms too late through the arrival; the bank of now finds the camera in
    time and the move settles in 1.06 s with the dwell, 1.08 s without it (docs/robust.md,
    "A latency bank that converges"), so the bank of then is what shows the dwell's work."""
    import functools

    import ballplate.control.estimate as estimate
    from ballplate.control.registry import GainOverrides
    from ballplate.sweep import run_case

    monkeypatch.setattr(estimate, "EstimatorConfig", functools.partial(
        estimate.EstimatorConfig, latency_gain=1.0, latency_switch=6.0))
    truth = _id_truth(0.034, 0.4, 2.6, 2.4, [-0.096, 0.01])
    gains = GainOverrides.from_dict({"lqr": _ID_GAINS})
    waits = run_case(truth, _ID_BELIEF, "lqr", (0, 0), MOVES[0], 4.0, seed=2, vision=True,
                     gains=gains)
    monkeypatch.setattr(LQRController, "rest_dwell", 0.0)
    at_once = run_case(truth, _ID_BELIEF, "lqr", (0, 0), MOVES[0], 4.0, seed=2, vision=True,
                       gains=gains)
    assert not waits["failure"] and not at_once["failure"]
    assert waits["settling_s"] <= 1.2 < 1.4 <= at_once["settling_s"], (waits, at_once)
    assert waits["final_error_mm"] < 0.3


def _step_time_runs(truth, target, step_times):
    """The tuned LQR (``_ID_GAINS``) on ``truth``, camera in the loop, seed 0, one move
    from the centre to ``target`` (m) per ``[controller.lqr]`` ``step_time`` (s)."""
    from ballplate.control.registry import GainOverrides
    from ballplate.sweep import run_case

    return [run_case(truth, _ID_BELIEF, "lqr", (0, 0), target, 4.0, seed=0, vision=True,
                     gains=GainOverrides.from_dict({"lqr": {**_ID_GAINS, "step_time": t}}))
            for t in step_times]


def test_a_longer_lqr_step_overshoots_less_on_a_slow_late_ball():
    """A hollow ball (2/3, believed 0.49), the camera at 74 ms believed 57, friction x1.6,
    motor gains +7 % (sample 48 of the sweep), camera in the loop: the ``[controller.lqr]``
    ``step_time`` of 1.1 s instead of 1 s overshoots less on every move (measured, seeds
    0-2, the three Table 2 moves: at worst 4.6 -> 3.2 %) and settles no later."""
    truth = _id_truth(0.074, 0.6666666, 1.6, 0.9, [0.066, 0.069])
    for target in MOVES[1:]:
        runs = _step_time_runs(truth, target, (1.0, 1.1))
        one, longer = runs
        assert not one["failure"] and not longer["failure"]
        assert longer["overshoot_pct"] < one["overshoot_pct"] - 0.5, (target, runs)
        assert longer["overshoot_pct"] < 4.0 and longer["settling_s"] <= one["settling_s"] + 0.1


def test_a_1_2_s_lqr_step_overshoots_less_on_the_late_hollow_tail():
    """A hollow ball (2/3, believed 0.49), the camera at 72 ms believed 57, rolling
    resistance x0.4, static tilt x2.9, motor gains +3.7 / +4.2 % (sample 86 of the sweep's
    seed 2, its worst plant at 1.1 s), camera in the loop, the gains ``tune`` chose with
    the 1.2 s step in its grid and coin-flip corners (integral x0.7, input x2; with the
    balanced corners it chooses integral x1.4): a step over 1.2 s instead of
    1.1 s overshoots less on the two shorter moves (measured, seeds 0-2, integral x0.7
    and x1.4: 2.7-3.6 % -> 1.7-2.0 %) at the price of at most 0.1 s of settling."""
    truth = _id_truth(0.072, 0.6666666, 0.4, 2.92, [0.037, 0.042])
    for target in MOVES[1:]:
        runs = _step_time_runs(truth, target, (1.1, 1.2))
        short, longer = runs
        assert not short["failure"] and not longer["failure"]
        assert longer["overshoot_pct"] < short["overshoot_pct"] - 0.5, (target, runs)
        assert longer["overshoot_pct"] < 2.5 and longer["settling_s"] <= short["settling_s"] + 0.15
        assert longer["final_error_mm"] < 0.3


def test_the_latency_bank_converges_in_time_for_an_early_camera(monkeypatch):
    """A solid ball, the camera at 20 ms believed 57, friction x2.5, stiction x2.4, motor
    gains -8 / +3 % (sample 57 of the sweep's seed 1), camera in the loop, the shortest
    Table 2 move: the latency bank whose hypotheses fuse with a quarter of the filter's
    gain (``EstimatorConfig.latency_gain``, ``latency_switch`` 50) finds the camera
    in time and the ball overshoots about 1 % (measured, seeds 0-2: 1.12-1.17 %, final
    error 0.23-0.25 mm, settling 1.04-1.06 s); with the filter's own gain and a switch at
    6 (the bank before) it overshot 3.3-5.3 % (on the sweep's run of this plant the bank
    reached 47 ms only after 1.6 s)."""
    import functools

    import ballplate.control.estimate as estimate
    from ballplate.control.registry import GainOverrides
    from ballplate.sweep import run_case

    truth = _id_truth(0.020, 0.4, 2.51, 2.38, [-0.078, 0.031])
    gains = GainOverrides.from_dict({"lqr": {**_ID_GAINS, "step_time": 1.1}})
    runs = {}
    for label, cfg in (("new", estimate.EstimatorConfig),
                       ("old", functools.partial(estimate.EstimatorConfig, latency_gain=1.0,
                                                 latency_switch=6.0))):
        monkeypatch.setattr(estimate, "EstimatorConfig", cfg)
        runs[label] = run_case(truth, _ID_BELIEF, "lqr", (0, 0), MOVES[2], 4.0, seed=1,
                               vision=True, gains=gains)
    new, old = runs["new"], runs["old"]
    assert not new["failure"] and not old["failure"]
    assert new["overshoot_pct"] < 2.0 < 4.0 < old["overshoot_pct"], runs
    assert new["settling_s"] <= 1.2 and new["final_error_mm"] < 0.3, runs
