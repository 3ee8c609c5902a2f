"""Unit conversions at the edges (ballplate.units)."""

import math

import numpy as np
import pytest

from ballplate import units
from ballplate.model.params import PAPER_M_MM, RigParams


def test_length_conversions_scalar_and_array():
    assert units.mm_to_m(50.0) == pytest.approx(0.05)
    assert isinstance(units.mm_to_m(50), float)
    np.testing.assert_allclose(units.m_to_mm(np.array([0.04, -0.02])), [40.0, -20.0])
    np.testing.assert_allclose(units.mm_to_m(units.m_to_mm(np.array([1.234, -5e-4]))),
                               [1.234, -5e-4], rtol=0, atol=1e-15)


def test_angle_conversions():
    assert units.deg_to_rad(180.0) == pytest.approx(math.pi)
    np.testing.assert_allclose(units.rad_to_deg(np.array([math.pi / 2])), [90.0])


def test_projection_rescaling_keeps_the_image_of_every_point():
    """u ~ M_mm [X_mm, 1] and u ~ M_m [X_m, 1] must give the same pixel (eq. 5-6)."""
    M_mm = np.array(PAPER_M_MM)
    M_m = units.projection_mm_to_m(M_mm)
    rng = np.random.default_rng(0)
    X_mm = rng.uniform(-120, 120, size=(20, 3))
    h_mm = np.c_[X_mm, np.ones(20)] @ M_mm.T
    h_m = np.c_[X_mm / 1000.0, np.ones(20)] @ M_m.T
    np.testing.assert_allclose(h_mm[:, :2] / h_mm[:, 2:], h_m[:, :2] / h_m[:, 2:], rtol=1e-12)
    assert M_m[2, 3] == 1.0
    np.testing.assert_allclose(units.projection_m_to_mm(M_m), M_mm, rtol=1e-15)


def test_default_camera_is_the_paper_eq10():
    np.testing.assert_allclose(units.projection_m_to_mm(RigParams().camera.matrix),
                               np.array(PAPER_M_MM), rtol=1e-15)


def test_time_conversions():
    assert units.s_to_ms(0.03) == pytest.approx(30.0)
    assert units.ms_to_s(250) == pytest.approx(0.25)
    np.testing.assert_allclose(units.ms_to_s(units.s_to_ms(np.array([0.001, 2.5]))), [0.001, 2.5])
