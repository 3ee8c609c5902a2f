"""The full pinhole model with lens distortion and the choice by held-out error."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.rig.calibration import tilt_grid
from ballplate.rig.rigfile import CalibrationConfig, RigConfig, load_rig, save_calibration
from ballplate.vision.calibrate import dlt
from ballplate.vision.camera import Camera
from ballplate.vision.drift import marker_world
from ballplate.vision.localize import ball_centre_world, locate_ball
from ballplate.vision.pinhole import choose_model, fit_pinhole

P = RigParams()
X = np.vstack([marker_world(P, t) for t in tilt_grid()])  # 81 markers at 9 tilts, m
POSE = np.repeat(np.arange(9), 9)
K = np.array([[1400.0, 0.0, 330.0], [0.0, 1390.0, 250.0], [0.0, 0.0, 1.0]])
DISTORTED = Camera.from_krt(K, np.diag([1.0, -1.0, -1.0]), [0.01, -0.02, 0.82],
                            dist=[-0.25, 0.1, 0.0, 0.0, 0.0])


def test_a_distorted_lens_chooses_the_full_model_and_recovers_it():
    rng = np.random.default_rng(1)
    uv = DISTORTED.project(X) + rng.normal(0.0, 0.03, (len(X), 2))
    c = choose_model(uv, X, POSE, dlt)
    assert c.chosen == "pinhole"
    assert c.held_out_px["pinhole"] < 0.05 < 0.1 < c.held_out_px["dlt"]  # px
    fit = fit_pinhole(uv, X, Camera(dlt(uv, X)))
    np.testing.assert_allclose(fit.K, K, rtol=0.02)
    # located with the full model, balls land where they are (the DLT is off by more)
    pos = np.array([[0.1, -0.1], [-0.1, 0.08], [0.0, 0.0]])
    tilt = np.zeros((3, 2))
    e = DISTORTED.project(ball_centre_world(P, tilt, pos))  # the centres' images, distorted
    full = np.abs(locate_ball(fit.camera, e, tilt, P) - pos).max()
    lin = np.abs(locate_ball(Camera(dlt(uv, X)), e, tilt, P) - pos).max()
    assert full < 0.1e-3 < lin  # m


def test_the_papers_skewed_camera_keeps_the_dlt():
    """Eq. 10 has 13.6 px of skew, which OpenCV's pinhole model cannot hold: the DLT
    predicts held-out poses better and is kept."""
    rng = np.random.default_rng(2)
    uv = Camera.from_params(P).project(X) + rng.normal(0.0, 0.03, (len(X), 2))
    c = choose_model(uv, X, POSE, dlt)
    assert c.chosen == "dlt" and c.held_out_px["dlt"] < c.held_out_px["pinhole"]


def test_choose_model_needs_three_poses():
    with pytest.raises(ValueError, match="need at least 3"):
        choose_model(X[:18], X[:18], POSE[:18], dlt)


def test_a_stored_pinhole_calibration_round_trips_through_the_rig_file(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n')
    from ballplate import units

    cal = CalibrationConfig(
        M_mm=tuple(map(tuple, units.projection_m_to_mm(DISTORTED.M).tolist())),
        model="pinhole", K_px=tuple(map(tuple, K.tolist())), dist=(-0.25, 0.1, 0.0, 0.0, 0.0))
    rig = save_calibration(path, cal)
    cam = load_rig(path).calibration.camera(640, 480)
    assert rig.calibration == cal and cam.dist is not None
    np.testing.assert_allclose(cam.project(X), DISTORTED.project(X), atol=1e-6)
    assert RigConfig().calibration.model == "dlt" and not RigConfig().calibration.stored
