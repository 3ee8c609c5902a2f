"""Every controller on the mismatches of issue 12 ("Why"), with the camera's stamps of a real rig.

The controller, the estimator, the localisation and the board's inner-loop design
believe ``RigParams()``; the plant is another one (``SimulatedRig.mismatched``):
its frames are stamped ``t_delivery - believed latency`` as a real camera's are, so
a latency the loop is not told of is really hidden from it (unlike
tests/control/test_mismatch.py, whose frames carry their true capture instants).

Cases (the truth; everything else as believed):

* ``latency``: camera latency 60 ms, believed 30 ms;
* ``hollow``: a hollow ball, I/(m r^2) = 2/3, the controller not told;
* ``combined``: 60 ms latency + rolling resistance and static friction x3 + 1.5 px
  calibration noise + motor gain +5 % / -5 % (X / Y motor) + the hollow ball;
* ``jitter_delay``: latency jitter 5 ms (std) + command delay 4 ms.

Fast path (no rendering: the camera is not the point), the three Table 2 moves,
8 s each, seeds 0-2 (MPC, the slowest, 0-1).  The calibration noise is the fast
path's too: a DLT fitted to 81 marker images (9 points x 9 tilts up to 9 deg)
with 1.5 px of noise, then the true ball centre's image located through it at the
encoder tilt (``_CalibratedLocator``).

Measured before the estimator measured the latency itself (worst over the seeds and
moves: final error per axis, mean of the last second; settling in the 2 mm band;
overshoot):

| controller | latency                 | hollow      | combined     | jitter_delay |
|------------|-------------------------|-------------|--------------|--------------|
| pid        | 0.55 mm                 | 0.35 mm     | 1.55 mm      | 0.43 mm      |
| lqr        | 0.34 mm, overshoot 6.1 %| 0.48 mm     | 0.48 mm      | 0.44 mm      |
| mpc        | 4.8 mm, never settles   | 0.20 mm     | 0.33 mm      | 0.14 mm      |
| ppo_reach  | 0.45 mm, overshoot 81 % | 0.40 mm     | 0.59 mm      | 0.37 mm      |

One failed badly and was marked strict xfail: the MPC never settled on ``latency`` (a
limit cycle of 2-5 mm, overshoot 17-83 %). The estimator's latency bank
(``ballplate.control.estimate``, "Latency") finds the true 60 ms in the first move, and
the MPC now ends within its 0.5 mm bound there; ``FAILS`` is empty (a case that fails
again goes back in, strict: a fix shows as XPASS, which fails). The default LQR lost the
ball on the 70 mm move until the estimator's gate allowed for an error of the believed
latency (``EstimatorConfig.latency_sigma``): it had rejected the 60 ms old positions
stamped 30 ms old, then restarted on them, and the plate's jerk lifted the ball off. A
slower plant (the hollow ball, more friction) makes the same latency harmless:
``combined`` passes for both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.experiments import step_metrics
from ballplate.loop import Loop, Sighting, TruthLocator
from ballplate.model.params import RigParams
from ballplate.registry import controllers
from ballplate.rig.simulated import SimulatedRig
from ballplate.vision.calibrate import dlt
from ballplate.vision.camera import Camera
from ballplate.vision.localize import ball_centre_world, locate_ball

BELIEF = RigParams()
_IM = BELIEF.imperfections
CASES: dict[str, tuple[dict, float]] = {  # truth over the belief; calibration noise, px
    "latency": ({"camera.latency": 0.060}, 0.0),
    "hollow": ({"ball.inertia_ratio": 2.0 / 3.0}, 0.0),
    "combined": ({"camera.latency": 0.060, "ball.inertia_ratio": 2.0 / 3.0,
                  "imperfections.rolling_resistance": 3 * _IM.rolling_resistance,
                  "imperfections.static_tilt": 3 * _IM.static_tilt,
                  "imperfections.motor_gain_error": [0.05, -0.05]}, 1.5),
    "jitter_delay": ({"camera.latency_jitter": 0.005, "imperfections.command_delay": 0.004},
                     0.0),
}
MOVES = ((0.05, 0.05), (0.04, -0.02), (-0.02, 0.03))  # paper Table 2 targets from (0, 0), m
POLICY = Path(__file__).resolve().parents[2] / "data" / "policies" / "ppo_reach.npz"
NAMES = [*controllers.names(aliases=False), f"policy:{POLICY}"]
SEEDS = {"mpc": (0, 1)}  # the slowest controller on two seeds, the others on three
BOUND_M = {"pid": 0.8e-3, "lqr": 0.7e-3, "mpc": 0.5e-3, "policy": 0.8e-3}
"""Largest final error per axis, m: what is measured (table above) with a margin."""
COMBINED_M = {"pid": 2.0e-3, "lqr": 0.7e-3, "mpc": 0.5e-3, "policy": 0.9e-3}
"""The same for ``combined`` (the paper's PID is over its 1 mm there, as issue 12 says)."""
FAILS: dict[tuple[str, str], str] = {}
"""``(controller family, case) -> reason`` of the cases marked strict xfail (none today)."""


def _family(name: str) -> str:
    return name.split(":", 1)[0]


def _calibration(truth: RigParams, sigma_px: float, seed: int) -> Camera:
    """A DLT (paper eq. 7-9) from the true camera's images of 81 marker points with
    ``sigma_px`` of noise: 9 points (+-100 mm) at 9 tilts (+-9 deg per axis)."""
    cam = Camera.from_params(truth)
    grid = np.linspace(-0.1, 0.1, 3)
    tilts = [np.radians([a, b]) for a in (-9, 0, 9) for b in (-9, 0, 9)]
    X = np.array([ball_centre_world(truth, t, np.array([x, y]))
                  for t in tilts for x in grid for y in grid])
    uv = cam.project(X) + np.random.default_rng([seed, 0xCA1]).normal(0.0, sigma_px, X.shape[:1]
                                                                      + (2,))
    return Camera(dlt(uv, X), truth.camera.width, truth.camera.height)


class _CalibratedLocator:
    """The fast path through a calibration: the true ball centre's image (true camera,
    true tilt) located with ``camera`` at the loop's encoder tilt, plus the estimator's
    assumed measurement noise ``sigma`` (m)."""

    def __init__(self, truth: RigParams, camera: Camera, sigma: float, seed: int) -> None:
        self.truth, self.true_camera, self.camera = truth, Camera.from_params(truth), camera
        self.sigma, self.rng = sigma, np.random.default_rng(seed)

    def roi(self, predicted_pos, tilt):
        return None

    def locate(self, frame, tilt, predicted_uv=None) -> Sighting:
        t = frame.truth
        uv = self.true_camera.project(ball_centre_world(self.truth, t["tilt"], t["ball_pos"]))
        pos = locate_ball(self.camera, uv, tilt, BELIEF, correct_bias=False)
        return Sighting(True, np.asarray(pos, float) + self.rng.normal(0.0, self.sigma, 2))


def test_calibration_noise_is_what_it_says():
    """The noisy calibration moves located positions by a fraction of a mm, not more, and
    without noise it is the true camera (the locator adds no error of its own)."""
    truth = BELIEF.with_values(CASES["combined"][0])
    cam = Camera.from_params(truth)
    pos, tilt = np.array([0.05, -0.03]), np.radians([3.0, -2.0])
    uv = cam.project(ball_centre_world(truth, tilt, pos))
    exact = locate_ball(_calibration(truth, 0.0, 0), uv, tilt, BELIEF, correct_bias=False)
    np.testing.assert_allclose(exact, pos, atol=1e-9)
    moved = [np.abs(locate_ball(_calibration(truth, 1.5, s), uv, tilt, BELIEF,
                                correct_bias=False) - pos).max() for s in range(5)]
    assert 2e-5 < max(moved) < 1e-3  # m: 1.5 px on ~0.56 mm/px, averaged over 81 points


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("name", NAMES, ids=_family)
def test_controller_on_a_plant_it_was_not_designed_from(name, case, request):
    fam = _family(name)
    if (fam, case) in FAILS:
        request.applymarker(pytest.mark.xfail(reason=FAILS[fam, case], strict=True))
    values, sigma_px = CASES[case]
    truth = BELIEF.with_values(values)
    bound = (COMBINED_M if case == "combined" else BOUND_M)[fam]
    for seed in SEEDS.get(fam, (0, 1, 2)):
        camera = _calibration(truth, sigma_px, seed) if sigma_px else None
        for target in MOVES:
            rig = SimulatedRig.mismatched(BELIEF, truth, seed=seed, render=False)
            assert rig.believed_latency == BELIEF.camera.latency  # the stamps of a real camera
            ctl = make_controller(name, BELIEF)
            est = BallEstimator(BELIEF)
            sigma = est.config.meas_sigma
            loc = (TruthLocator(sigma=sigma, seed=seed + 1) if camera is None
                   else _CalibratedLocator(truth, camera, sigma, seed + 1))
            loop = Loop(rig, rig, ctl, loc, BELIEF, estimator=est)
            res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
            where = (fam, case, seed, target)
            assert res.status == "ok" and loop.lost_events == 0, (*where, res.status)
            row = step_metrics(res, (0.0, 0.0), target)
            assert max(row["error_mm"]) <= bound * 1e3, (*where, row["error_mm"])
