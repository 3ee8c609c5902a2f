"""The constrained MPC: the LQR when nothing binds, hard constraints, preview, the targets."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.control.estimate import Estimate
from ballplate.control.lqr import LQRController, design_lqr
from ballplate.control.mpc import MPCController, MPCWeights, design_mpc
from ballplate.control.reference import Step, parse_trajectory
from ballplate.control.registry import make_controller
from ballplate.model.params import RigParams


def _estimate(pos, vel, tilt=(0.0, 0.0)):
    z = np.zeros(2)
    p, v = np.asarray(pos, float), np.asarray(vel, float)
    return Estimate(t=0.0, position=p, velocity=v, std=z, tilt=np.asarray(tilt, float),
                    measured=p, fresh=True, status="tracking", model_position=p,
                    model_velocity=v)


def test_unconstrained_first_move_is_the_lqr_law():
    """With no constraint active and a reference at rest (d = 0, no friction), the
    receding-horizon problem with the Riccati terminal cost is the LQR's: the first move
    equals the LQR's command to the solver's tolerance."""
    p = RigParams().ideal()
    rng = np.random.default_rng(4)
    ref = Step((0.0, 0.0), (0.0, 0.0))
    for _ in range(20):
        e = _estimate(rng.normal(0, 2e-4, 2), rng.normal(0, 1e-3, 2), rng.normal(0, 2e-4, 2))
        mpc = MPCController(p)
        lqr = LQRController(p, design_lqr(p, MPCWeights().lqr))  # the same cost
        lqr.rest_smooth_time = 0.0  # the law itself, not its low-pass at rest
        u_m = mpc.update(0.0, e, ref(0.0))
        u_l = lqr.update(0.0, e, ref(0.0))
        plan = np.vstack([np.zeros((2, 2)), mpc.last_plan])
        assert np.max(np.abs(np.diff(plan, axis=0))) < 0.9 * mpc.rate  # nothing binds
        assert np.max(np.abs(np.diff(plan, n=2, axis=0))) < 0.9 * mpc.accel
        np.testing.assert_allclose(u_m, u_l, atol=1e-6)


def test_constraints_hold_over_the_whole_plan():
    """Far from the target with a small rate limit: every planned move, not only the
    applied one, is within the tilt, tilt-rate and tilt-acceleration limits."""
    base = RigParams()
    p = base.replace(limits=base.limits.__class__(
        **{**base.limits.__dict__, "tilt_rate_max": 1.5, "tilt_command_max": 0.12}))
    mpc = MPCController(p)
    ref = Step((0.1, -0.08), (0.0, 0.0), smooth_time=0.0)
    e = _estimate((0.1, -0.08), (0.0, 0.0))
    u_prev = np.zeros((2, 2))  # the two last commands
    rate_bound = tilt_bound = accel_bound = False
    for k in range(30):
        mpc.update(0.02 * k, e, ref(0.02 * k))
        plan = mpc.last_plan
        tol = 1e-6
        assert np.all(np.abs(plan) <= mpc.lim + tol)
        seq = np.vstack([u_prev, plan])
        steps = np.diff(seq, axis=0)[1:]
        accel = np.diff(seq, n=2, axis=0)
        assert np.all(np.abs(steps) <= mpc.rate + tol), np.abs(steps).max()
        assert np.all(np.abs(accel) <= mpc.accel + tol), np.abs(accel).max()
        rate_bound |= bool(np.any(np.abs(steps) > mpc.rate - tol))
        tilt_bound |= bool(np.any(np.abs(plan) > mpc.lim - tol))
        accel_bound |= bool(np.any(np.abs(accel) > mpc.accel - tol))
        u_prev = np.vstack([u_prev[1], plan[0]])
    assert rate_bound and tilt_bound and accel_bound  # every limit was active
    assert mpc.fallbacks == 0


def test_the_horizon_and_weights_come_from_the_rig_file_table():
    from ballplate.control.registry import GainOverrides

    g = GainOverrides.from_dict({"mpc": {"horizon": 12, "pos": 0.003}})
    ctl = make_controller("mpc", RigParams(), g)
    assert ctl.design.horizon == 12 and ctl.design.H.shape == (12, 12)
    assert design_mpc(RigParams()).horizon == 25


def _tracking(controller, spec, params, vision=False, seed=0):
    from ballplate.experiments import simulate

    run = simulate((0.0, 0.0), (0.0, 0.0), controller=controller, trajectory=spec, seed=seed,
                   params=params, vision=vision)
    assert run.plant_status == "ok"
    return run.row


def test_preview_is_what_tracks(monkeypatch):
    """The same MPC without preview (the reference held over the horizon) tracks the circle
    worse: preview is doing the work (fast path, ideal plant)."""
    p = RigParams().ideal()
    with_preview = _tracking("mpc", "circle:50,8", p)["tracking_rms_mm"]
    monkeypatch.setattr(MPCController, "wants_preview", False)
    without = _tracking("mpc", "circle:50,8", p)["tracking_rms_mm"]
    assert with_preview < 0.8 * without, (with_preview, without)


@pytest.mark.parametrize(("spec", "bound_mm"), [("circle:50,8", 0.2), ("figure8:40,8", 0.3)])
def test_mpc_tracking_targets_camera_in_the_loop(spec, bound_mm):
    """Issue targets, time-aligned tracking RMS: circle r = 50 mm, T = 8 s <= 0.2 mm,
    figure-8 (40 mm, 8 s) <= 0.3 mm; the LQR does worse on the same runs."""
    p = RigParams()
    mpc = _tracking("mpc", spec, p, vision=True)
    lqr = _tracking("lqr", spec, p, vision=True)
    assert mpc["tracking_rms_mm"] <= bound_mm, mpc
    assert mpc["tracking_rms_mm"] < lqr["tracking_rms_mm"]


def test_mpc_table2_targets_camera_in_the_loop():
    """Table 2 moves, camera in the loop: <= 0.1 mm, settling <= 0.8 s, overshoot <= 2 %."""
    from ballplate.experiments import table2

    res = table2("mpc", seed=0)
    for row in res.rows:
        assert max(row["error_mm"]) <= 0.1, row
        assert row["settling_time_s"] is not None and row["settling_time_s"] <= 0.8, row
        assert row["overshoot_pct"] <= 2.0, row


def test_solve_stays_cheap_in_iterations():
    """Warm-started, the QPs of a circle converge: no fallback to the LQR law."""
    p = RigParams()
    mpc = MPCController(p)
    ref = parse_trajectory("circle:50,8", (0.0, 0.0))
    mpc.set_preview(ref, 0.0)
    for k in range(100):
        pt = ref(0.02 * k)
        mpc.update(0.02 * k, _estimate(pt.position, pt.velocity), pt)
    assert mpc.fallbacks == 0 and len(mpc.solve_times) == 200


def test_mpc_tracks_on_a_plant_it_was_not_designed_from():
    """The circle on the plant of every mismatch at once (hollow ball, +15 ms latency,
    motor +10 %, friction x2; tests/control/test_mismatch.py), fast path: the MPC believes
    RigParams() and still tracks within 1 mm, better than the LQR (measured 0.76 and
    1.14 mm)."""
    from ballplate.control.estimate import BallEstimator
    from ballplate.loop import Loop, TruthLocator
    from ballplate.rig.simulated import SimulatedRig
    from ballplate.testing import mismatched_plant

    BELIEF = RigParams()
    ref = parse_trajectory("circle:50,8", (0.0, 0.0))
    rms = {}
    for name in ("mpc", "lqr"):
        rig = SimulatedRig(mismatched_plant(BELIEF, "all"), seed=1, render=False)
        loop = Loop(rig, rig, make_controller(name, BELIEF), TruthLocator(seed=1), BELIEF,
                    estimator=BallEstimator(BELIEF))
        res = loop.run(ref, 17.0)
        assert res.status == "ok" and loop.lost_events == 0
        tc = res["t_capture_s"]
        after = tc >= 8.0
        rc = np.array([ref(float(t)).position for t in tc[after]])
        rms[name] = float(np.sqrt(np.mean(np.sum((res.xy()[after] - rc) ** 2, axis=1))))
    assert rms["mpc"] <= 1.0e-3 and rms["mpc"] < rms["lqr"], rms


def test_a_step_near_the_tilt_limit_keeps_the_ball_on_the_plate():
    """A 190 mm diagonal step whose preview asks for nearly the whole tilt range: the
    tilt-acceleration limit keeps the plate from throwing the ball (it lifted off at
    0.09 s without it) and the ball gets there (fast path)."""
    from ballplate.control.estimate import BallEstimator
    from ballplate.loop import Loop, TruthLocator
    from ballplate.rig.simulated import SimulatedRig

    p = RigParams()
    start, target = (0.0685, -0.0687), (-0.0592, 0.0717)
    rig = SimulatedRig(p, seed=5, ball_pos=start, render=False)
    ctl = make_controller("mpc", p)
    loop = Loop(rig, rig, ctl, TruthLocator(seed=6), p, estimator=BallEstimator(p))
    res = loop.run(Step(start, target, ctl.step_smooth_time), 8.0)
    assert rig.status == "ok" and res.status == "ok"
    final = res.xy()[res.t > res.t[-1] - 1.0].mean(axis=0)
    assert np.all(np.abs(final - target) < 1e-3)
