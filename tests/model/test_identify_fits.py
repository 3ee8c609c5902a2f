"""The pure fits of system identification against analytic references (known delays,
parabolas, eq. 4's roll law, a first-order step) and their 95 % intervals' coverage."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.model.identify import (
    Estimate,
    ar1_inflation,
    fit_delay,
    fit_least_squares,
    fit_quadratic,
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
