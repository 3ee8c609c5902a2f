"""Localisation on the tilted plate (paper eq. 11-14) and its corrections."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import sympy as sp

from ballplate import units
from ballplate.model.params import PAPER_M_MM, RigParams
from ballplate.vision.camera import Camera
from ballplate.vision.localize import (
    ball_centre_world,
    locate_ball,
    locate_paper,
    plane_of_ball_centres,
    plate_to_world,
    rotation,
    world_to_plate,
)

TILT_MAX = math.radians(12.0)


@pytest.fixture(scope="module")
def params():
    return RigParams()


@pytest.fixture(scope="module")
def cam(params):
    return Camera.from_params(params)


def random_case(seed: int, n: int = 400, extent: float = 0.12):
    rng = np.random.default_rng(seed)
    tilt = rng.uniform(-TILT_MAX, TILT_MAX, (n, 2))
    pos = rng.uniform(-extent, extent, (n, 2))
    return tilt, pos


def test_rotation_is_eq11_from_sympy():
    a, b = sp.symbols("alpha beta")
    Ry = sp.Matrix([[sp.cos(b), 0, sp.sin(b)], [0, 1, 0], [-sp.sin(b), 0, sp.cos(b)]])
    Rx = sp.Matrix([[1, 0, 0], [0, sp.cos(a), -sp.sin(a)], [0, sp.sin(a), sp.cos(a)]])
    R_sym = sp.lambdify((a, b), Ry * Rx, "numpy")
    tilt, _ = random_case(1, n=20)
    for t in tilt:
        np.testing.assert_allclose(rotation(t), np.array(R_sym(*t), float), atol=1e-15)
    R = rotation(tilt)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_plane_normal_is_eq12(params):
    tilt, _ = random_case(2, n=50)
    a, b = tilt[:, 0], tilt[:, 1]
    n, d = plane_of_ball_centres(replace(params, plate=replace(params.plate, surface_offset=0.0)),
                                 tilt, height=0.0)
    eq12 = np.column_stack([np.sin(b) * np.cos(a), -np.sin(a), np.cos(b) * np.cos(a)])
    np.testing.assert_allclose(n, eq12, atol=1e-15)
    np.testing.assert_allclose(d, 0.0, atol=1e-15)


def test_plate_world_round_trip_and_rotation_centre(params):
    tilt, pos = random_case(3)
    p = np.column_stack([pos, np.random.default_rng(3).uniform(-0.02, 0.02, len(pos))])
    W = plate_to_world(params, tilt, p)
    np.testing.assert_allclose(world_to_plate(params, tilt, W), p, atol=1e-15)
    h = params.plate.surface_offset
    # the rotation centre (0, 0, -h) stays put; distances are preserved
    c = plate_to_world(params, tilt, np.broadcast_to([0.0, 0.0, -h], p.shape))
    np.testing.assert_allclose(c, np.broadcast_to([0.0, 0.0, -h], p.shape), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(W - c, axis=1), np.linalg.norm(p + [0, 0, h], axis=1))


def test_ball_centres_lie_on_their_plane(params):
    tilt, pos = random_case(4)
    B = ball_centre_world(params, tilt, pos)
    n, d = plane_of_ball_centres(params, tilt)
    np.testing.assert_allclose(np.einsum("ij,ij->i", n, B), d, atol=1e-15)


def test_locate_ball_round_trip_on_ball_centre_images(params, cam):
    """Project the ball centre for random tilts up to +-12 deg, locate it back."""
    tilt, pos = random_case(5)
    B = ball_centre_world(params, tilt, pos)
    est = locate_ball(cam, cam.project(B), tilt, params, correct_bias=False)
    assert np.abs(est - pos).max() < 1e-9


def test_locate_ball_removes_the_silhouette_bias(params, cam):
    tilt, pos = random_case(6)
    B = ball_centre_world(params, tilt, pos)
    e = cam.sphere_image_centre(B, params.ball.radius)  # what a perfect detector sees
    est = locate_ball(cam, e, tilt, params)
    assert np.abs(est - pos).max() < 1e-9
    raw = locate_ball(cam, e, tilt, params, correct_bias=False)
    assert np.abs(raw - pos).max() > 2e-5  # the bias is real: tens of micrometres


def test_locate_ball_broadcasts(params, cam):
    tilt, pos = random_case(7, n=35)
    B = ball_centre_world(params, tilt, pos)
    uv = cam.sphere_image_centre(B, params.ball.radius).reshape(5, 7, 2)
    est = locate_ball(cam, uv, tilt.reshape(5, 7, 2), params)
    assert est.shape == (5, 7, 2)
    np.testing.assert_allclose(est.reshape(-1, 2), pos, atol=1e-9)
    one = locate_ball(cam, uv[2, 3], tilt.reshape(5, 7, 2)[2, 3], params)
    np.testing.assert_allclose(one, pos.reshape(5, 7, 2)[2, 3], atol=1e-9)


def eq14_printed(M, uv, tilt, second_rhs_col: int):
    """Eq. 14 re-implemented from the print, with the second row's right-hand side
    ``v m34 - m_{second_rhs_col}`` (printed: m14 -> column index 0 of row 1)."""
    out = []
    for (u, v), (a, b) in zip(uv, tilt, strict=True):
        A = np.array(
            [
                [math.sin(b) * math.cos(a), -math.sin(a), math.cos(b) * math.cos(a)],
                [M[0, 0] - M[2, 0] * u, M[0, 1] - M[2, 1] * u, M[0, 2] - M[2, 2] * u],
                [M[1, 0] - M[2, 0] * v, M[1, 1] - M[2, 1] * v, M[1, 2] - M[2, 2] * v],
            ]
        )
        rhs = np.array([0.0, u * M[2, 3] - M[0, 3], v * M[2, 3] - second_rhs_col])
        out.append(np.linalg.solve(A, rhs))
    return np.array(out)


def test_eq14_second_row_needs_m24_not_m14():
    """Round trip with the paper's own M (eq. 10, mm): plate-surface points (plane
    through the origin, eq. 12) projected and located back.  With m24 the error is
    ~1e-9 mm; with the printed m14 it is tens of millimetres."""
    M = np.array(PAPER_M_MM)
    tilt, pos = random_case(9, n=100)
    R = rotation(tilt)
    Xw = np.einsum("nij,nj->ni", R, np.column_stack([units.m_to_mm(pos), np.zeros(len(pos))]))
    x = Xw @ M[:, :3].T + M[:, 3]
    uv = x[:, :2] / x[:, 2:3]
    good = eq14_printed(M, uv, tilt, second_rhs_col=M[1, 3])  # m24
    bad = eq14_printed(M, uv, tilt, second_rhs_col=M[0, 3])  # m14, as printed
    assert np.abs(good - Xw).max() < 1e-9
    assert np.abs(bad - Xw).max() > 10.0  # mm
    # locate_paper is the corrected form
    np.testing.assert_allclose(locate_paper(M, uv, tilt), Xw, atol=1e-9)


def test_paper_method_is_biased_by_the_ball_radius(params, cam):
    """The paper intersects with the plate surface through the origin: for a ball
    (centre r_b above the surface, rotating about h below) that is mm off."""
    tilt, pos = random_case(10, n=200)
    B = ball_centre_world(params, tilt, pos)
    e = cam.sphere_image_centre(B, params.ball.radius)
    W = locate_paper(cam.M, e, tilt)
    err = np.linalg.norm(world_to_plate(params, tilt, W)[:, :2] - pos, axis=1)
    assert err.max() > 1e-3  # over a millimetre somewhere on the plate


def test_one_ball_compiled_path_equals_the_numpy_path(params, cam):
    """locate_ball for one pixel (the compiled scalar path) against the broadcasting
    numpy path (a (1, 2) batch of the same pixel) to 1e-12 m, with and without the bias
    correction, over the plate, tilts and two cameras (eq. 10 and a calibrated one)."""
    from ballplate.experiments import calibrated_camera
    from ballplate.vision.localize import _locate_numpy

    rng = np.random.default_rng(11)
    cams = [cam, calibrated_camera(params, 0)[0]]
    n = 0
    for c in cams:
        for _ in range(200):
            tilt = rng.uniform(-0.15, 0.15, 2)
            pos = rng.uniform(-0.13, 0.13, 2)
            uv = c.sphere_image_centre(ball_centre_world(params, tilt, pos), params.ball.radius)
            uv = uv + rng.normal(0.0, 0.5, 2)
            for bias, it in ((True, 2), (True, 4), (False, 4)):
                one = locate_ball(c, uv, tilt, params, correct_bias=bias, iterations=it)
                ref = _locate_numpy(c.M, c, uv[None], tilt[None], params, bias, it)[0]
                assert one.shape == (2,)
                assert np.abs(one - ref).max() <= 1e-12
                n += 1
    assert n == 1200


def test_ball_centre_pixel_is_the_projection_of_the_ball_centre(params, cam):
    """The compiled ball_centre_pixel against Camera.project(ball_centre_world) (numpy) to
    1e-9 px, and the loop's window placed from it on the same pixels, over the plate and
    tilts, for eq. 10's camera and a calibrated one."""
    from ballplate.experiments import calibrated_camera
    from ballplate.vision.localize import ball_centre_pixel

    rng = np.random.default_rng(12)
    for c in (cam, calibrated_camera(params, 0)[0]):
        for _ in range(2000):
            tilt = rng.uniform(-0.15, 0.15, 2)
            pos = rng.uniform(-0.15, 0.15, 2)
            ref = c.project(ball_centre_world(params, tilt, pos))
            uv = np.array(ball_centre_pixel(c, params, tilt, pos))
            assert np.abs(uv - ref).max() <= 1e-9
            assert np.array_equal(np.round(uv - 36.0), np.round(ref - 36.0))
