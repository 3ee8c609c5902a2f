"""The calibration's 1-sigma localisation map against Monte Carlo refits (issue 10, item 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.rig.calibration import tilt_grid
from ballplate.vision.calibrate import dlt
from ballplate.vision.camera import Camera
from ballplate.vision.drift import marker_world
from ballplate.vision.localize import ball_centre_world, locate_ball
from ballplate.vision.uncertainty import (
    dlt_covariance,
    dlt_jacobian,
    localisation_sigma,
    uncertainty_map,
)

P = RigParams()


def _calibration_points() -> np.ndarray:
    """The 81 marker points of the 3 x 3 tilt procedure, m."""
    return np.vstack([marker_world(P, t) for t in tilt_grid()])


def test_jacobian_is_the_derivative_of_the_projection():
    cam = Camera.from_params(P)
    X = _calibration_points()[:12]
    J = dlt_jacobian(cam.M, X)
    m = cam.M.reshape(-1)
    for j in range(11):
        h = 1e-7 * max(abs(m[j]), 1.0)
        d = np.zeros(12)
        d[j] = h
        hi = Camera((m + d).reshape(3, 4)).project(X).reshape(-1)
        lo = Camera((m - d).reshape(3, 4)).project(X).reshape(-1)
        np.testing.assert_allclose(J[:, j], (hi - lo) / (2 * h), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("sigma_px", [0.05, 0.5])
def test_uncertainty_map_agrees_with_monte_carlo_within_20_percent(sigma_px):
    cam = Camera.from_params(P)
    X = _calibration_points()
    cov = dlt_covariance(cam.M, X, sigma_px)
    g = np.linspace(-0.12, 0.12, 5)
    t = np.radians([-10.0, 0.0, 10.0])
    pos = np.repeat(np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), 9, axis=0)
    tilt = np.tile(np.stack(np.meshgrid(t, t), -1).reshape(-1, 2), (25, 1))
    lin = localisation_sigma(cam.M, cov, P, pos, tilt)
    # Monte Carlo: refit the DLT on noisy pixels, locate the same ball images
    B = ball_centre_world(P, tilt, pos)
    uv = cam.sphere_image_centre(B, P.ball.radius)
    rng = np.random.default_rng(7)
    uv_cal = cam.project(X)
    sq = np.zeros(len(pos))
    n = 400
    for _ in range(n):
        M = dlt(uv_cal + rng.normal(0.0, sigma_px, uv_cal.shape), X)
        sq += np.sum((locate_ball(Camera(M), uv, tilt, P, iterations=2) - pos) ** 2, axis=1)
    mc = np.sqrt(sq / n)
    # per point within 20 % (the Monte Carlo's own spread at n = 400 is ~3.5 %)
    assert np.all(np.abs(mc / lin - 1.0) < 0.2), np.abs(mc / lin - 1.0).max()
    # the summary figures too
    u = uncertainty_map(cam.M, cov, P, n=5, n_tilt=3)
    assert u.worst_mm == pytest.approx(mc.max() * 1e3, rel=0.2)
    assert u.rms_mm == pytest.approx(math.sqrt(np.mean(mc**2)) * 1e3, rel=0.2)
