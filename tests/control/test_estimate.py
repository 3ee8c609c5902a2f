"""Kalman estimator: NEES consistent with its covariance, latency compensation, gating, loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ballplate.control.estimate import BallEstimator, EstimatorConfig
from ballplate.model.params import RigParams

P = RigParams()
K = P.g / (1 + P.ball.inertia_ratio)
C = P.ball.radius + P.plate.surface_offset / (1 + P.ball.inertia_ratio)  # eq. 4 (7/5 r + h)/(7/5)


def _truth_run(rng, cfg, n=150, dt=0.02, tilt_fn=None):
    """Exact discrete truth of the filter's model: the shifted position s = p + c u is a
    double integrator driven by k u (eq. 4) plus white accel noise, with a piecewise-linear
    tilt input (``tilt_fn(t) -> (n, 2)`` alpha, beta, rad; default slow sines); returns
    times, tilts, axis tilts, true states (n, 2 axes, 2) of s."""
    q = cfg.accel_psd
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    Lq = np.linalg.cholesky(Q)
    t = np.arange(n) * dt
    tilt = (np.stack([0.02 * np.sin(1.3 * t + 0.4), 0.03 * np.cos(0.9 * t)], axis=1)
            if tilt_fn is None else tilt_fn(t))  # alpha, beta
    u = np.stack([tilt[:, 1], -tilt[:, 0]], axis=1)  # axis tilts
    x = np.zeros((n, 2, 2))
    x[0] = [[0.01, 0.0], [-0.02, 0.0]]
    for k in range(1, n):
        for i in range(2):
            a0, a1 = K * u[k - 1, i], K * u[k, i]
            p, v = x[k - 1, i]
            x[k, i] = [p + v * dt + dt * dt * (a0 / 3 + a1 / 6), v + dt * (a0 + a1) / 2]
            x[k, i] += Lq @ rng.normal(size=2)
    return t, tilt, u, x


def test_nees_is_consistent_with_the_covariance():
    """Monte Carlo NEES over 40 runs lies in the chi-square 99 % band (2 states per axis)."""
    cfg = EstimatorConfig()
    rng = np.random.default_rng(7)
    runs, n = 40, 150
    nees = np.zeros((runs, n - 20, 2))
    for r in range(runs):
        t, tilt, u, x = _truth_run(rng, cfg, n)
        est = BallEstimator(P, cfg)
        for k in range(n):
            est.record_tilt(t[k], tilt[k])
            z = x[k, :, 0] - C * u[k] + rng.normal(size=2) * cfg.meas_sigma  # ball position
            est.update(t[k], z)
            if k >= 20:  # after the initial transient
                for i in range(2):
                    e = x[k, i] - est.x[i]
                    nees[r, k - 20, i] = e @ np.linalg.solve(est.P[i], e)
    mean = nees.mean(axis=0)  # average over runs, per time and axis
    lo, hi = stats.chi2.ppf([0.005, 0.995], 2 * runs) / runs
    frac_inside = np.mean((mean > lo) & (mean < hi))
    assert frac_inside > 0.95
    assert nees.mean() == pytest.approx(2.0, rel=0.1)


def test_prediction_compensates_the_latency():
    """Ball accelerating on a fixed tilt: the estimate predicted to 'now' beats the late
    measurement by far."""
    cfg = EstimatorConfig(meas_sigma=1e-4)
    est = BallEstimator(P, cfg)
    beta = 0.02
    a = K * beta
    latency, dt = 0.03, 0.02
    rng = np.random.default_rng(1)
    for k in range(100):
        t_cap = k * dt
        t_now = t_cap + latency
        est.record_tilt(t_now - dt, (0.0, beta))
        est.record_tilt(t_now, (0.0, beta))
        est.update(t_cap, np.array([0.5 * a * t_cap**2, 0.0]) + rng.normal(size=2) * 1e-4)
        e = est.estimate(t_now)
    true_now = 0.5 * a * t_now**2
    assert abs(e.position[0] - true_now) < 3e-4
    assert abs(e.measured[0] - true_now) > 20 * abs(e.position[0] - true_now)
    assert e.velocity[0] == pytest.approx(a * t_now, rel=0.01)
    assert e.status == "tracking"


def test_outlier_is_gated_and_loss_is_reported_then_reacquired():
    est = BallEstimator(P, EstimatorConfig(coast_time=0.3))
    for k in range(30):
        est.record_tilt(k * 0.02, (0.0, 0.0))
        assert est.update(k * 0.02, np.array([0.01, 0.02]))
    x_before = est.x.copy()
    assert not est.update(0.60, np.array([0.05, 0.02]))  # 40 mm jump: rejected
    assert est.n_rejected == 1 and est.last_nis > 13.8
    np.testing.assert_allclose(est.x[:, 0], x_before[:, 0], atol=1e-4)
    assert est.estimate(0.62).status == "coasting"
    for k in range(31, 50):
        est.update(k * 0.02, None)
    e = est.estimate(50 * 0.02)
    assert e.status == "lost"
    np.testing.assert_allclose(e.position, [0.01, 0.02], atol=1e-3)  # coasted in place
    assert est.update(1.02, np.array([-0.03, 0.04]))  # re-initialised on the new sighting
    np.testing.assert_allclose(est.estimate(1.02).position, [-0.03, 0.04])


def _rolling(est, v, n=40, dt=0.02):
    """A ball rolling at constant velocity v (m/s) on a level plate, measured exactly."""
    for k in range(n):
        est.record_tilt(k * dt, (0.0, 0.0))
        assert est.update(k * dt, np.array([0.01 + v * k * dt, 0.0]))
    return n * dt


@pytest.mark.parametrize(("dv", "reacquired"), [(0.0, False), (0.2, True)])
def test_a_jump_is_reacquired_only_when_the_ball_moves_otherwise(dv, reacquired):
    """The ball's image jumps 14 mm: pushed (its velocity changed by 0.2 m/s) the filter
    restarts on the new path after three frames; a camera knock (the same velocity, beside
    the prediction) is not followed, the filter coasts for the drift watch to correct."""
    est = BallEstimator(P)
    v, dt = 0.03, 0.02
    t0 = _rolling(est, v)
    for j in range(4):
        t = t0 + j * dt
        est.record_tilt(t, (0.0, 0.0))
        est.update(t, np.array([0.01 + v * t + 0.014 + dv * j * dt, 0.0]))
    assert (est.n_reacquired > 0) == reacquired
    e = est.estimate(t0 + 3 * dt)
    expect = 0.01 + v * (t0 + 3 * dt) + (0.014 + dv * 3 * dt if reacquired else 0.0)
    assert e.position[0] == pytest.approx(expect, abs=1e-3)
    assert e.status == ("tracking" if reacquired else "coasting")


def test_tilt_interpolation_and_hold():
    est = BallEstimator(P)
    est.record_tilt(0.0, (0.0, 0.0))
    est.record_tilt(0.1, (0.01, -0.02))
    np.testing.assert_allclose(est.tilt_at(0.05), [0.005, -0.01])
    np.testing.assert_allclose(est.tilt_at(0.5), [0.01, -0.02])
    np.testing.assert_allclose(est.tilt_at(-1.0), [0.0, 0.0])


def test_init_status_before_any_measurement():
    est = BallEstimator(P)
    e = est.estimate(0.0)
    assert e.status == "init" and not e.fresh
    assert not est.update(0.0, None)


def test_position_nees_on_the_simulated_rig_is_consistent():
    """Closed loop on the full nonlinear plant with its imperfections (fast path, measurement
    noise as assumed): the position error normalised by the filter's variance has mean ~1
    (chi-square(1)), i.e. the covariance neither flatters nor wastes."""
    from ballplate.control.reference import Circle
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator
    from ballplate.rig.simulated import SimulatedRig

    est = BallEstimator(P)
    rig = SimulatedRig(P, seed=3, render=False)
    loop = Loop(rig, rig, make_controller("default", P), TruthLocator(est.config.meas_sigma, 4),
                P, estimator=est)
    nees = []
    ref = Circle((0.0, 0.0), 0.05, 8.0)
    for k in range(500):
        row = loop.step(ref)
        if k >= 25:
            u = np.array(est.tilt_at(est.t_meas))
            pos = est.x[:, 0] - est.c * np.array([u[1], -u[0]])  # back from the shifted state
            e = np.array([row["x_m"], row["y_m"]]) - pos
            nees.append(e**2 / est.P[:, 0, 0])
    mean = np.mean(nees, axis=0)
    assert np.all((mean > 0.7) & (mean < 1.3)), mean


@pytest.mark.parametrize(("latency_sigma", "accepted"), [(0.015, True), (0.0, False)])
def test_the_gate_allows_for_an_error_of_the_believed_latency(latency_sigma, accepted):
    # a ball rolling at 0.3 m/s, its frames stamped 30 ms later than they were captured
    # (true latency 60 ms, believed 30): each position lags the prediction by 9 mm
    est = BallEstimator(P, EstimatorConfig(latency_sigma=latency_sigma))
    v, late, dt = 0.3, 0.030, 0.02
    for k in range(40):
        t = k * dt
        est.record_tilt(t, (0.0, 0.0))
        ok = est.update(t, np.array([v * (t - late * (k >= 20)), 0.0]))
        if k == 20:
            assert ok is accepted, est.last_nis
    # along the motion only: the same 9 mm across it is still an outlier
    assert not est.update(40 * dt, np.array([v * 40 * dt, 0.009]))


def _busy_tilt(t):
    """Tilts (alpha, beta) of a plate under closed-loop control: +-20 mrad at 1-3 Hz, rad."""
    return np.stack([0.02 * np.sin(2 * np.pi * 1.1 * t) + 0.01 * np.sin(2 * np.pi * 2.9 * t),
                     0.02 * np.cos(2 * np.pi * 1.7 * t + 0.3)], axis=1)


def _late_frames(est, latency, rng, n=250, dt=0.02):
    """The exact truth of the filter's model (:func:`_truth_run`) seen through a camera of
    true latency ``latency`` (s, a whole number of frames) whose frames are stamped with
    the believed one, as the loop sees them: the encoder tilt recorded at each frame's
    delivery, then the frame captured ``latency`` earlier."""
    cfg = EstimatorConfig()
    t, tilt, u, x = _truth_run(rng, cfg, n, dt, _busy_tilt)
    lag = int(round(latency / dt))
    believed = est.params.camera.latency
    for k in range(n):
        est.record_tilt(t[k], tilt[k])
        j = k - lag  # the frame delivered at t[k] was captured at t[j]
        if j >= 0:
            z = x[j, :, 0] - C * u[j] + rng.normal(size=2) * cfg.meas_sigma
            est.update(t[k] - believed, z)  # stamped delivery minus the believed latency


@pytest.mark.parametrize("latency", [0.02, 0.04, 0.08])
def test_the_latency_bank_finds_the_true_latency(latency):
    """Believed 60 ms: the bank settles within two hypothesis steps (10 ms) of the truth,
    from the innovations alone (the ball accelerated by a known, varying tilt).  Measured:
    the best score lies 5 ms above the truth at every latency here (at accel_psd 3e-5 it
    is the truth), and the bank chooses it or the truth."""
    p = P.with_values({"camera.latency": 0.06})
    est = BallEstimator(p)
    _late_frames(est, latency, np.random.default_rng(3))
    assert abs(est.latency - latency) <= 2 * est.config.latency_step + 1e-9
    assert est.capture_time(1.0) == pytest.approx(1.0 - (est.latency - 0.06))
    lat, score = est.latency_scores()
    # the hypothesis in use scores within latency_switch of the best (the hysteresis)
    in_use = int(np.argmin(np.abs(lat - est.latency)))
    assert score[in_use] - score.min() <= est.config.latency_switch


def test_the_latency_bank_keeps_a_true_belief_and_the_plain_filter():
    """True latency as believed: the bank stays within a step of it; and until it switches
    the filter's states are the bits of the filter without a bank (``latency_span = 0``)."""
    p = P.with_values({"camera.latency": 0.04})
    est = BallEstimator(p)
    _late_frames(est, 0.04, np.random.default_rng(5))
    assert abs(est.latency - 0.04) <= est.config.latency_step + 1e-9
    held = BallEstimator(p, EstimatorConfig(latency_switch=math.inf))
    plain = BallEstimator(p, EstimatorConfig(latency_span=0.0))
    _late_frames(held, 0.04, np.random.default_rng(5))
    _late_frames(plain, 0.04, np.random.default_rng(5))
    assert held.n_latency_switches == 0 and held.latency == 0.04
    assert len(plain.latency_scores()[0]) == 1
    np.testing.assert_array_equal(held.x, plain.x)
    np.testing.assert_array_equal(held.P, plain.P)


def test_each_hypothesis_is_the_filter_that_believes_its_latency():
    """The bank's vectorised propagation: hypothesis h's mean is that of a filter without
    a bank believing latency L_h (the same stamps, captures read L_h - belief earlier),
    when the hypotheses fuse with the filter's own gain (``latency_gain`` 1)."""
    p = P.with_values({"camera.latency": 0.05})
    rng = np.random.default_rng(8)
    cfg = EstimatorConfig(latency_switch=1e9, latency_gain=1.0)  # never switch: the raw bank
    est = BallEstimator(p, cfg)
    lat, _ = est.latency_scores()
    t, tilt, u, x = _truth_run(rng, cfg, 120)
    plains = [BallEstimator(p.with_values({"camera.latency": float(L)}),
                            EstimatorConfig(latency_span=0.0)) for L in lat[::5]]
    for k in range(120):
        z = x[k, :, 0] - C * u[k] + rng.normal(size=2) * cfg.meas_sigma
        stamp = t[k] + 0.005
        for e in [est, *plains]:
            e.record_tilt(t[k] + 0.05, tilt[k])
        est.update(stamp, z)
        for L, e in zip(lat[::5], plains, strict=True):
            e.update(stamp - (L - 0.05), z)
    for h, e in zip(range(0, len(lat), 5), plains, strict=True):
        np.testing.assert_allclose(est._xb[h], e.x, rtol=0, atol=1e-12)


def test_acceleration_noise_at_rest_blends_into_the_rolling_density():
    """``accel_psd_rest`` at rest, ``accel_psd`` from ``rest_speed`` on, linear between:
    the position variance grows over 1 s by q dt^3 / 3 from a zero covariance."""
    cfg = EstimatorConfig(accel_psd=4e-4, accel_psd_rest=3e-5, rest_speed=0.02)
    est = BallEstimator(P, cfg)
    for v, q in ((0.0, 3e-5), (0.01, 3e-5 + 0.5 * (4e-4 - 3e-5)), (-0.05, 4e-4)):
        est.x = np.array([[0.0, v], [0.0, v]])
        grown = est._propagate_cov(np.zeros((2, 2, 2)), 1.0)
        np.testing.assert_allclose(grown[:, 0, 0], q / 3.0, rtol=1e-12)


def test_the_compiled_latency_bank_propagation_matches_the_tilt_integrals():
    """The bank's compiled segment-by-segment integration equals the numpy form from the
    tilt's first and second integrals (an independent derivation of the same exact
    double-integrator propagation), for hypotheses before, inside and beyond the samples."""
    p = RigParams()
    est = BallEstimator(p)
    rng = np.random.default_rng(5)
    t = 0.0
    for _ in range(40):  # uneven encoder samples at about 50 Hz
        t += rng.uniform(0.012, 0.028)
        est.record_tilt(t, rng.uniform(-0.02, 0.02, 2))
    est._xb = rng.normal(0.0, 0.05, est._xb.shape)
    for t_prev, t_stamp in ((0.1, 0.12), (0.3, 0.41), (t - 0.01, t + 0.05), (-0.2, -0.15)):
        est._t_stamp = t_prev
        ref = est._bank_propagate_reference(t_stamp)
        got = est._bank_propagate(t_stamp)
        assert est._t_stamp == t_stamp
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
        assert np.abs(got - est._xb).max() > 1e-6  # the hypotheses did move


def _drive(compiled: bool, seed: int, config: EstimatorConfig | None = None,
           history: float = 1.0) -> list:
    """A 12 s run of the estimator on a ball under a random-walk tilt, located 20 ms later
    than the filter believes, with outliers, a 0.8 s gap (lost, then re-initialised), a
    jump (reacquired) and repeated encoder stamps; everything it outputs and holds, frame
    by frame."""
    est = BallEstimator(P, config, history=history)
    est.compiled = compiled
    rng = np.random.default_rng(seed)
    pos, vel, tilt = np.array([0.02, -0.01]), np.zeros(2), np.zeros(2)
    out = []
    for f in range(600):
        t = 0.02 * f
        tilt = np.clip(tilt + rng.normal(0.0, 0.003, 2), -0.1, 0.1)
        vel = vel + 0.02 * K * np.array([tilt[1], -tilt[0]])
        pos = pos + 0.02 * vel
        est.record_tilt(t + 0.05, tilt)
        if rng.random() < 0.1:
            est.record_tilt(t + 0.05, 0.5 * tilt)  # the same stamp again
        if 200 <= f < 240:
            z = None
        elif 400 <= f < 404:
            z = pos + [0.01 + 0.001 * (f - 400), 0.0]  # jumped, on a straight path
        elif rng.random() < 0.03:
            z = pos + 0.05  # an outlier
        else:
            z = pos + rng.normal(0.0, 2.5e-4, 2)
        accepted = est.update(t, z)  # stamped 30 ms before delivery; really 50 ms
        e = est.estimate(t + 0.05)
        out.append((accepted, e.status, e.fresh, *(np.array(v).tobytes() for v in (
            e.position, e.velocity, e.std, e.tilt, e.measured, e.model_position,
            e.model_velocity, *est.predict(t + 0.07), est.x, est.P, est._xb, est._score)),
            est._sel, est.t_meas, est.n_rejected, est.n_reacquired, est.n_latency_switches))
    return out


@pytest.mark.parametrize(("seed", "history"), [(0, 1.0), (1, 1.0), (2, 3.0)])
@pytest.mark.parametrize("span", [0.05, 0.0])
def test_the_compiled_filter_is_the_python_filter_bit_for_bit(seed, history, span):
    """``BallEstimator.compiled`` (one compiled call per update, estimate and predict on
    the arrays it owns) gives the same bits as the Python methods, frame by frame, through
    gated outliers, a restart on a jumped path, a loss and re-initialisation, latency
    switches of the bank, repeated tilt stamps and the history's trimming (its arrays
    compacted at 1 s of history, grown at 3 s)."""
    cfg = EstimatorConfig(latency_span=span)
    fast, ref = _drive(True, seed, cfg, history), _drive(False, seed, cfg, history)
    assert fast == ref
    last = ref[-1]
    assert last[-3] > 0 and last[-2] > 0  # outliers were gated out, a path reacquired
    assert {row[1] for row in ref} >= {"tracking", "coasting", "lost"}
    if span:
        assert last[-1] > 0  # the bank did switch

