"""Reference trajectories: derivatives consistent, shapes and periods as specified."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ballplate.control.reference import Circle, Figure8, Square, Step, parse_trajectory

REFS = [
    Step((0.0, 0.0), (0.05, -0.02), smooth_time=1.2, t0=0.3),
    Circle((0.01, -0.02), 0.05, 8.0),
    Circle((0.0, 0.0), 0.05, 8.0, ramp_time=2.0),
    Figure8((0.0, 0.01), 0.06, 10.0),
    Square((0.0, 0.0), 0.04, 8.0),
]


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_velocity_and_acceleration_are_the_derivatives(ref):
    """Central differences of position/velocity agree with the analytic derivatives."""
    h = 1e-5
    for t in np.linspace(0.05, 7.9, 37):
        p0, v0, _ = ref(t - h)
        p1, v1, _ = ref(t + h)
        _, v, a = ref(t)
        np.testing.assert_allclose((p1 - p0) / (2 * h), v, atol=1e-6)
        np.testing.assert_allclose((v1 - v0) / (2 * h), a, atol=1e-4)


def test_step_endpoints_and_minimum_jerk_peak_acceleration():
    ref = Step((0.01, 0.02), (0.05, -0.02), smooth_time=2.0, t0=1.0)
    np.testing.assert_allclose(ref(0.5).position, [0.01, 0.02])
    np.testing.assert_allclose(ref(3.5).position, [0.05, -0.02])
    np.testing.assert_allclose(ref(2.0).position, [0.03, 0.0], atol=1e-15)  # half way at mid-time
    # min-jerk peak acceleration 10 / sqrt(3) D / T^2 at tau = T (1/2 - sqrt(3)/6)
    tau = 2.0 * (0.5 - math.sqrt(3) / 6)
    a = np.linalg.norm(ref(1.0 + tau).acceleration)
    d = math.hypot(0.04, 0.04)
    assert a == pytest.approx(10 / math.sqrt(3) * d / 4.0, rel=1e-9)


def test_raw_step_jumps_at_t0():
    ref = Step((0.0, 0.0), (0.05, 0.05))
    np.testing.assert_array_equal(ref(-1e-9).position, [0, 0])
    np.testing.assert_array_equal(ref(0.0).position, [0.05, 0.05])
    np.testing.assert_array_equal(ref(0.0).velocity, [0, 0])


def test_circle_radius_and_period():
    ref = Circle((0.01, 0.02), 0.05, 8.0)
    for t in np.linspace(0, 8, 17):
        assert np.linalg.norm(ref(t).position - [0.01, 0.02]) == pytest.approx(0.05)
    np.testing.assert_allclose(ref(8.0).position, ref(0.0).position, atol=1e-15)
    assert np.linalg.norm(ref(1.0).velocity) == pytest.approx(2 * math.pi * 0.05 / 8)


def test_square_visits_corners_at_quarter_periods():
    ref = Square((0.0, 0.0), 0.04, 8.0)
    for k, corner in enumerate([(1, 1), (-1, 1), (-1, -1), (1, -1), (1, 1)]):
        np.testing.assert_allclose(ref(2.0 * k).position, 0.04 * np.array(corner), atol=1e-15)
        np.testing.assert_allclose(ref(2.0 * k).velocity, [0, 0], atol=1e-15)


def test_figure8_period_and_extent():
    ref = Figure8((0.0, 0.0), 0.06, 10.0)
    xs = np.array([ref(t).position for t in np.linspace(0, 10, 1001)])
    assert xs[:, 0].max() == pytest.approx(0.06, rel=1e-4)
    assert xs[:, 1].max() == pytest.approx(0.03, rel=1e-4)
    np.testing.assert_allclose(ref(10.0).position, ref(0.0).position, atol=1e-15)


def test_parse_trajectory_mm_and_errors():
    ref = parse_trajectory("circle:50,8", (0.0, 0.01))
    assert isinstance(ref, Circle) and ref.radius == pytest.approx(0.05) and ref.period == 8.0
    assert isinstance(parse_trajectory("square:30,6", (0, 0)), Square)
    for bad in ("spiral:5,2", "circle", "circle:5", "circle:a,b", "circle:-5,8", "figure8:5,0"):
        with pytest.raises(ValueError, match="trajectory"):
            parse_trajectory(bad, (0, 0))


def test_step_in_floats_is_the_array_formula_bit_for_bit():
    """``Step.__call__`` works per axis in Python floats; the values are the (2,) array
    formula's, ``p0 + s d``, ``ds d``, ``dds d`` (min-jerk s, ds / T, dds / T^2), bit for
    bit, before, during and after the move, raw and smoothed, from arrays and int tuples."""
    from ballplate.control.reference import _min_jerk

    rng = np.random.default_rng(5)
    for k in range(200):
        start = rng.uniform(-0.1, 0.1, 2) if k % 3 else (0, 1)
        target = tuple(rng.uniform(-0.1, 0.1, 2))
        smooth, t0 = (0.0 if k % 4 == 0 else float(rng.uniform(0.1, 2.0))), float(rng.uniform(0, 1))
        ref = Step(start, target, smooth_time=smooth, t0=t0)
        p0 = np.asarray(start, float)
        d = np.asarray(target, float) - p0
        for t in rng.uniform(-1.0, 4.0, 20):
            tau = t - t0
            if smooth <= 0.0:
                s, ds, dds = (1.0 if tau >= 0 else 0.0), 0.0, 0.0
            else:
                s, ds, dds = _min_jerk(tau / smooth)
                ds /= smooth
                dds /= smooth * smooth
            got = ref(t)
            for a, b in zip(got, (p0 + s * d, ds * d, dds * d), strict=True):
                assert a.shape == (2,) and a.dtype == np.float64
                assert a.tobytes() == b.tobytes()  # the same bits, signed zeros included


@pytest.mark.parametrize("smooth_time", [0.0, 0.7])
def test_a_step_at_rest_hands_out_one_read_only_point_equal_to_the_computed_one(smooth_time):
    move = Step((0.01, -0.02), (-0.03, 0.04), smooth_time=smooth_time, t0=0.5)
    before = move(0.5 + smooth_time / 2)  # still moving (or, without smoothing, at rest)
    rest = move(0.5 + smooth_time)
    assert move(100.0) is rest and move(0.5 + smooth_time + 1e-9) is rest
    for got, want in zip(rest, move._point(50.0), strict=True):
        assert got.tobytes() == want.tobytes()  # bit for bit, signed zeros included
        assert not got.flags.writeable
    assert np.allclose(rest.position, [-0.03, 0.04], rtol=0.0, atol=1e-15)  # m
    assert rest.velocity.tolist() == [0.0, 0.0] and rest.acceleration.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError):
        rest.position[0] = 0.0
    if smooth_time > 0:  # a point of the move is computed afresh, writable
        assert before is not move(0.5 + smooth_time / 2) and before.position.flags.writeable
    assert move(0.4).position.tolist() == [0.01, -0.02]  # before t0: at the start
