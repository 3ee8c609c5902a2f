"""The pure fits of system identification against analytic references (known delays,
parabolas, eq. 4's roll law, a first-order step) and their 95 % intervals' coverage."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.model.identify import (
    Estimate,
    ar1_inflation,
    double_integral,
    fit_delay,
    fit_least_squares,
    fit_quadratic,
    fit_roll_traces,
    fit_rolls,
    inertia_ratio,
)


def _signals(delay: float, jitter: float, seed: int, noise: float = 0.02):
    """A tilt pair sampled at 50 Hz and an 18-channel linear image of it, captured
    ``delay`` (+ jitter) before the observation's stamp."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 6.0, 0.02)

    def tilt(tt):
        return np.column_stack([0.02 * np.sin(2 * np.pi * (1.5 * tt + 0.4 * tt**2)),
                                0.015 * np.sin(2 * np.pi * 2.3 * tt + 0.3)])

    G = rng.normal(0.0, 20.0, (2, 18))
    c = rng.uniform(100.0, 500.0, 18)
    lag = delay + jitter * rng.standard_normal(len(t))
    obs = c + tilt(t - lag) @ G + noise * rng.standard_normal((len(t), 18))
    return t, tilt(t), obs


@pytest.mark.parametrize("delay", [0.0173, 0.0437, 0.0781])
def test_fit_delay_recovers_a_sub_sample_delay(delay):
    t, ref, obs = _signals(delay, 0.0, seed=1)
    fit = fit_delay(t, ref, t, obs)
    assert abs(fit.delay.value - delay) < 2e-4  # s, a hundredth of the 20 ms sampling
    assert fit.delay.covers(delay)
    assert fit.jitter.value < 5e-4


def test_fit_delay_jitter():
    t, ref, obs = _signals(0.05, 0.002, seed=2)
    fit = fit_delay(t, ref, t, obs)
    assert abs(fit.delay.value - 0.05) < 5e-4
    assert abs(fit.jitter.value - 0.002) < 6e-4
    assert fit.jitter.covers(0.002)


def test_fit_delay_interval_coverage():
    hits = 0
    for seed in range(20):
        t, ref, obs = _signals(0.031, 0.0, seed=100 + seed, noise=0.2)
        hits += fit_delay(t, ref, t, obs).delay.covers(0.031)
    assert hits >= 17  # 95 % intervals: at least 17 of 20


def test_fit_quadratic_exact_and_noisy():
    t = np.linspace(0.0, 1.2, 60)
    a, sd = fit_quadratic(t, -0.03 + 0.1 * t + 0.5 * 0.21 * t**2)
    assert a == pytest.approx(0.21, abs=1e-12) and sd < 1e-9
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(40):
        a, sd = fit_quadratic(t, 0.5 * 0.21 * t**2 + 1e-4 * rng.standard_normal(t.size))
        hits += abs(a - 0.21) < 1.96 * sd
    assert hits >= 34


def test_fit_rolls_recovers_eq4_gain_offsets_and_resistance():
    k_true, g = 0.5, 9.81
    K = g / (1 + k_true)  # eq. 4's tilt gain for I/(m r^2) = 0.5
    u = np.array([0.015, -0.015, 0.03, -0.03] * 2)
    s = np.sign(u)
    ax = np.repeat([0, 1], 4)
    o = np.where(ax == 0, 1.2e-3, -2.1e-3)
    rng = np.random.default_rng(4)
    hits = np.zeros(3)
    for _ in range(40):
        a = K * (u + o - 2e-3 * s) + 3e-4 * rng.standard_normal(8)
        fit = fit_rolls(u, s, a, np.full(8, 3e-4), ax)
        k = inertia_ratio(fit.gain, g)
        hits += [k.covers(k_true), fit.offsets[1].covers(-2.1e-3),
                 fit.rolling_resistance.covers(2e-3)]
    assert np.all(hits >= 34), hits
    exact = fit_rolls(u, s, K * (u + o - 2e-3 * s), np.full(8, 1e-6), ax)
    assert inertia_ratio(exact.gain, g).value == pytest.approx(k_true, abs=1e-9)
    assert exact.offsets[0].value == pytest.approx(1.2e-3, abs=1e-12)


def test_double_integral_of_a_ramp():
    t = np.linspace(0.3, 1.3, 51)
    # int int (s - 0.3) = (t - 0.3)^3 / 6 from the window's start
    assert np.allclose(double_integral(t, t - 0.3, t), (t - 0.3) ** 3 / 6, rtol=1e-5, atol=1e-8)


def _settling_rolls(rng, K, offsets, mu, tilt_sd=0.0, noise=2e-5):
    """Roll trajectories on a plate whose tilt still settles (a decaying overshoot of
    20 % with 0.15 s time constant) and whose held tilt is off by ``tilt_sd`` per roll,
    integrated exactly (eq. 4 with offsets and rolling resistance)."""
    traces = []
    for ax in (0, 1):
        for u in (0.015, -0.015, 0.03, -0.03):
            s = np.sign(u)
            t = 0.12 + np.arange(0.0, 1.1 - 10 * abs(u), 0.02)
            tau = t - t[0]
            c = 0.2 * u * np.exp(-t[0] / 0.15)  # the overshoot left at the window's start
            du = rng.normal(0.0, tilt_sd) if tilt_sd else 0.0
            # x'' = K (u + du + c exp(-tau / T) + o - mu s), integrated twice in closed form
            T = 0.15
            pos = (-0.07 * s + 0.02 * s * tau
                   + 0.5 * K * (u + du + offsets[ax] - mu * s) * tau**2
                   + K * c * T * T * (np.exp(-tau / T) - 1 + tau / T))
            tilt = u + c * np.exp(-tau / T)  # the encoder (without du: it does not see it)
            traces.append({"t": t, "pos": pos + noise * rng.standard_normal(t.size),
                           "t_tilt": t, "tilt": tilt, "axis": ax, "dir": s})
    return traces


def test_fit_roll_traces_follows_a_settling_plate_and_covers():
    g, k_true = 9.81, 0.55
    K = g / (1 + k_true)
    offsets, mu = (1.1e-3, -2.3e-3), 2.5e-3
    exact = fit_roll_traces(_settling_rolls(np.random.default_rng(0), K, offsets, mu,
                                            noise=0.0))
    assert exact.gain.value == pytest.approx(K, rel=1e-4)  # linear interpolation of u
    assert exact.offsets[1].value == pytest.approx(-2.3e-3, abs=1e-6)
    assert exact.rolling_resistance.value == pytest.approx(mu, abs=1e-6)
    # the plate's mean tilt over each window instead (the earlier per-roll fit) is biased
    tr = _settling_rolls(np.random.default_rng(0), K, offsets, mu, noise=0.0)
    acc = [fit_quadratic(r["t"], r["pos"])[0] for r in tr]
    mean_fit = fit_rolls(np.array([np.mean(r["tilt"]) for r in tr]),
                         np.array([r["dir"] for r in tr]), np.array(acc), np.full(8, 1e-4),
                         np.array([r["axis"] for r in tr]))
    assert abs(mean_fit.gain.value / K - 1) > 10 * abs(exact.gain.value / K - 1)
    # intervals with per-roll tilt errors of an encoder count (1.1e-4 rad sd)
    rng = np.random.default_rng(1)
    hits = np.zeros(3)
    for _ in range(40):
        fit = fit_roll_traces(_settling_rolls(rng, K, offsets, mu, tilt_sd=1.1e-4),
                              tilt_sd=1.1e-4)
        hits += [inertia_ratio(fit.gain, g).covers(k_true), fit.offsets[0].covers(1.1e-3),
                 fit.rolling_resistance.covers(mu)]
    assert np.all(hits >= 34), hits


def test_least_squares_first_order_step_and_coverage():
    t = np.linspace(0.0, 0.5, 120)
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(20):
        data = 1.5 * (1 - np.exp(-t / 0.037)) + 0.01 * rng.standard_normal(t.size)
        fit = fit_least_squares(lambda x, d=data: x[0] * (1 - np.exp(-t / x[1])) - d,
                                np.array([1.0, 0.1]), np.array([0.0, 1e-3]),
                                np.array([5.0, 1.0]))
        assert abs(fit.x[1] - 0.037) < 3e-3
        hits += fit.ci95[1, 0] <= 0.037 <= fit.ci95[1, 1]
    assert hits >= 17


def test_ar1_inflation_and_estimate_json():
    rng = np.random.default_rng(6)
    assert ar1_inflation(rng.standard_normal(20000)) == pytest.approx(1.0, abs=0.05)
    e = np.zeros(20000)
    for k in range(1, e.size):
        e[k] = 0.5 * e[k - 1] + rng.standard_normal()
    assert ar1_inflation(e) == pytest.approx(3.0, rel=0.1)  # (1 + 0.5) / (1 - 0.5)
    est = Estimate((1.0, 2.0), ((0.5, 1.5), (1.5, 2.5)))
    assert est.to_json() == {"value": [1.0, 2.0], "ci95": [[0.5, 1.5], [1.5, 2.5]]}
    assert est.covers((1.0, 2.4)) and not est.covers((1.0, 2.6))


def _jittery_signals(seed: int, jitter: float):
    """A slow tilt with a short fast burst at the end, observed with per-frame jitter:
    the plain least squares leans on the burst's few frames."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 6.0, 0.02)

    def tilt(tt):
        fast = 0.02 * np.sin(2 * np.pi * 6.0 * tt) * (tt > 5.0)
        return np.column_stack([0.02 * np.sin(2 * np.pi * 0.7 * tt) + fast,
                                0.01 * np.cos(2 * np.pi * 0.9 * tt)])

    G = rng.normal(0.0, 20.0, (2, 18))
    c = rng.uniform(100.0, 500.0, 18)
    lag = 0.04 + jitter * rng.standard_normal(len(t))
    obs = c + tilt(t - lag) @ G + 0.02 * rng.standard_normal((len(t), 18))
    return t, tilt(t), obs


def test_fit_delay_weighs_frames_by_their_jitter():
    # the mean delay (0.04 s) against a 2.5 ms jitter: weighting each frame by the inverse
    # of its variance averages every moving frame instead of the burst's (measured: RMS
    # error 0.39 -> 0.21 ms, half-width 0.76 -> 0.46 ms over these 30)
    err = {True: [], False: []}
    hits = 0
    for seed in range(30):
        t, ref, obs = _jittery_signals(seed, 0.0025)
        for w in (True, False):
            fit = fit_delay(t, ref, t, obs, weigh_jitter=w)
            err[w].append(fit.delay.value - 0.04)
            hits += w and fit.delay.covers(0.04)
    rms = {w: float(np.sqrt(np.mean(np.square(e)))) for w, e in err.items()}
    assert rms[True] < 0.7 * rms[False], rms
    assert hits >= 26


def _quantised_rolls(K, offsets, mu, q, dither, held_off, arm=0.019, hz=4.3):
    """Rolls on a plate whose tilt ``u + dither sin(2 pi hz t)`` is read by an encoder of
    ``q`` rad counts (rounded), the ball integrated in closed form with eq. 4's plate
    angular acceleration (lever ``arm``).  ``held_off(u)``: where within its count the
    held plate really is (true tilt less the encoder reading, rad)."""
    w = 2 * np.pi * hz
    traces = []
    for ax in (0, 1):
        for u in (0.015, -0.015, 0.03, -0.03):
            s = np.sign(u)
            t = 0.12 + np.arange(0.0, 1.1 - 10 * abs(u), 0.02)
            tau = t - t[0]
            base = q * np.round(u / q) + held_off(u)  # the true tilt without the dither
            true = base + dither * np.sin(w * t)
            # x'' = K (true + o - mu s) - arm true'', from rest-free start, closed form
            dbl = (-dither / w**2 * (np.sin(w * t) - np.sin(w * t[0]))
                   + dither / w * np.cos(w * t[0]) * tau)
            euler = -arm * dither * (np.sin(w * t) - np.sin(w * t[0])
                                     - w * np.cos(w * t[0]) * tau)
            pos = (-0.07 * s + 0.5 * K * (base + offsets[ax] - mu * s) * tau**2
                   + K * dbl + euler)
            enc = q * np.round(true / q) if dither else np.full(t.size, q * np.round(u / q))
            traces.append({"t": t, "pos": pos, "t_tilt": t, "tilt": enc, "axis": ax,
                           "dir": s})
    return traces


def test_fit_roll_traces_held_tilt_within_a_count_biases_and_a_dither_averages_it():
    g, k_true = 9.81, 0.52
    K = g / (1 + k_true)
    q = 3.7e-4  # one encoder count of tilt, rad
    offsets, mu = (1.1e-3, -2.3e-3), 2.5e-3

    def edge(u):  # a held 30 mrad plate stopped near its count's edge toward level
        return -np.sign(u) * 0.45 * q if abs(u) > 0.02 else 0.0

    held = fit_roll_traces(_quantised_rolls(K, offsets, mu, q, 0.0, edge), arm=0.019)
    assert abs(inertia_ratio(held.gain, g).value / k_true - 1) > 0.01  # the bias found
    dith = fit_roll_traces(_quantised_rolls(K, offsets, mu, q, 0.003, edge), arm=0.019)
    assert inertia_ratio(dith.gain, g).value == pytest.approx(k_true, rel=3e-3)
    assert dith.offsets[1].value == pytest.approx(-2.3e-3, abs=3e-5)
    # eq. 4's plate angular acceleration under the dither: left out, it costs accuracy
    bare = fit_roll_traces(_quantised_rolls(K, offsets, mu, q, 0.003, lambda u: 0.0))
    armed = fit_roll_traces(_quantised_rolls(K, offsets, mu, q, 0.003, lambda u: 0.0),
                            arm=0.019)
    assert abs(armed.gain.value / K - 1) < abs(bare.gain.value / K - 1)
