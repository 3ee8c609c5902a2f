"""The committed trained policy (data/policies/ppo_reach.npz, PPO on ``ballplate/Reach-v0``):
Table 2 with the camera in the loop, and the mismatched plants of
``tests/control/test_mismatch.py``.  An ``.npz`` policy needs numpy only, so these
run on the base install.

Measured (``python examples/compare_policy.py data/policies/ppo_reach.npz``): see
docs/gym.md, "The trained policy".  The bound is the issue's: final error <= 2 mm
per axis and no ball lost, on every row and every plant.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.experiments import table2
from ballplate.loop import Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig


def _load_mismatch():
    """tests/control/test_mismatch.py, the one definition of the mismatched plants."""
    path = Path(__file__).resolve().parents[1] / "control" / "test_mismatch.py"
    spec = importlib.util.spec_from_file_location("_mismatch_plants", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MISMATCH = _load_mismatch()
POLICY = Path(__file__).resolve().parents[2] / "data" / "policies" / "ppo_reach.npz"
NAME = f"policy:{POLICY}"
BOUND_M = 2.0e-3


def test_the_policy_file_records_how_it_was_trained():
    with np.load(POLICY) as z:
        assert "train_ppo.py" in str(z["meta_command"]) and str(z["meta_seed"]) == "0"
        assert int(z["meta_steps"]) > 0


def test_trained_policy_meets_table2_with_the_camera_in_the_loop():
    res = table2(NAME, seed=0, vision=True)
    assert res.camera_source != "fast path"
    for row, run in zip(res.rows, res.runs, strict=True):
        assert run.result.status == "ok" and run.plant_status == "ok", row
        assert run.result.meta["lost_events"] == 0
        assert not [a for a in run.result.meta["alarms"] if a["kind"] == "ball_lost"]
        assert max(row["error_mm"]) <= 1e3 * BOUND_M, row


@pytest.mark.parametrize("kind", ["hollow", "latency", "motor", "friction", "all"])
def test_trained_policy_on_a_plant_it_was_not_trained_on(kind):
    truth = MISMATCH._truth(kind)
    for target in MISMATCH.MOVES:
        rig = SimulatedRig(truth, seed=1, render=False)
        ctl = make_controller(NAME, MISMATCH.BELIEF)
        loop = Loop(rig, rig, ctl, TruthLocator(seed=1), MISMATCH.BELIEF,
                    estimator=BallEstimator(MISMATCH.BELIEF))
        res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
        assert res.status == "ok" and loop.lost_events == 0, (kind, target, res.status)
        last = res.t >= res.t[-1] - 1.0
        err = max(abs(res["x_m"][last].mean() - target[0]),
                  abs(res["y_m"][last].mean() - target[1]))
        assert err <= BOUND_M, (kind, target, err)
    assert RigParams() == MISMATCH.BELIEF


def test_tracking_policy_follows_the_circle_with_the_camera_in_the_loop():
    """data/policies/ppo_track.npz (PPO on ``ballplate/Track-v0``): the README's circle
    (r = 50 mm, T = 8 s), tracking RMS within the README's 2 mm target."""
    from ballplate.experiments import simulate

    track = POLICY.with_name("ppo_track.npz")
    run = simulate((0.0, 0.0), (0.0, 0.0), controller=f"policy:{track}",
                   trajectory="circle:50,8", seed=0, vision=True)
    assert run.plant_status == "ok" and run.result.status == "ok"
    assert run.row["tracking_rms_mm"] <= 2.0, run.row
