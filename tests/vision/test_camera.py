"""Camera model (paper eq. 5-6, 10): projection, rays, decomposition, sphere outline."""

from __future__ import annotations

import numpy as np
import pytest

from ballplate import units
from ballplate.errors import CameraModelError as CameraError
from ballplate.model.params import PAPER_M_MM, RigParams
from ballplate.vision.camera import Camera, rq


def random_camera(rng) -> tuple[Camera, np.ndarray, np.ndarray, np.ndarray]:
    """A camera about 0.5-1.5 m above the origin looking roughly down."""
    K = np.array(
        [
            [rng.uniform(600, 1600), rng.uniform(-5, 5), rng.uniform(200, 440)],
            [0.0, rng.uniform(600, 1600), rng.uniform(150, 330)],
            [0.0, 0.0, 1.0],
        ]
    )
    down = np.diag([1.0, -1.0, -1.0])  # camera z toward -Z world
    # a small random rotation (axis-angle, Rodrigues) away from looking straight down
    ax = rng.normal(size=3) * 0.2
    th = np.linalg.norm(ax)
    k = ax / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    small = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    R = small @ down
    C = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.5)])
    t = -R @ C
    return Camera.from_krt(K, R, t), K, R, t


def test_default_camera_is_paper_eq10_in_metres():
    cam = Camera.from_params(RigParams())
    M_mm = units.projection_m_to_mm(cam.M)
    np.testing.assert_allclose(M_mm, np.array(PAPER_M_MM), rtol=1e-12, atol=1e-15)
    assert cam.M[2, 3] == 1.0
    assert (cam.width, cam.height) == (640, 480)


def test_centre_is_the_null_vector_of_M():
    cam = Camera.from_params(RigParams())
    _, _, Vt = np.linalg.svd(cam.M)
    C_ref = Vt[-1, :3] / Vt[-1, 3]  # independent: right null vector of M
    np.testing.assert_allclose(cam.centre, C_ref, rtol=1e-9)
    # the paper's camera hangs about 824 mm above the plate, offset (59, -50) mm
    np.testing.assert_allclose(units.m_to_mm(cam.centre), [59.3, -49.6, 823.9], atol=0.1)


def test_paper_camera_decomposes_only_with_an_improper_rotation():
    cam = Camera.from_params(RigParams())
    dec = cam.decompose()
    assert np.linalg.det(cam.M[:, :3]) < 0
    assert not dec.proper
    np.testing.assert_allclose(dec.R @ dec.R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(dec.R) == pytest.approx(-1.0)
    # principal point far from the image centre (320, 240), a small skew
    u0, v0 = dec.principal_point
    assert abs(u0 - 320) > 50 and abs(v0 - 240) > 150
    assert abs(dec.skew_px) > 5
    # recomposes M exactly
    Mr = dec.scale * dec.K @ np.column_stack([dec.R, dec.t])
    np.testing.assert_allclose(Mr, cam.M, rtol=1e-10, atol=1e-12)


def test_decompose_recovers_K_R_t_of_random_cameras():
    rng = np.random.default_rng(11)
    for _ in range(20):
        cam, K, R, t = random_camera(rng)
        dec = cam.decompose()
        assert dec.proper
        np.testing.assert_allclose(dec.K, K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(dec.R, R, atol=1e-9)
        np.testing.assert_allclose(dec.t, t, atol=1e-9)


def test_rq_of_random_matrices():
    rng = np.random.default_rng(2)
    for _ in range(20):
        A = rng.normal(size=(3, 3))
        K, Q = rq(A)
        np.testing.assert_allclose(K @ Q, A, atol=1e-12)
        assert np.allclose(np.tril(K, -1), 0) and np.all(np.diag(K) > 0)
        np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)


def test_project_then_ray_passes_through_the_point_in_front():
    rng = np.random.default_rng(5)
    cams = [Camera.from_params(RigParams())] + [random_camera(rng)[0] for _ in range(5)]
    for cam in cams:
        X = np.column_stack([rng.uniform(-0.15, 0.15, (50, 2)), rng.uniform(-0.05, 0.05, 50)])
        uv = cam.project(X)
        C, d = cam.ray(uv)
        s = np.einsum("ij,ij->i", X - C, d)
        assert np.all(s > 0)  # in front
        np.testing.assert_allclose(C + s[:, None] * d, X, atol=1e-12)
        assert np.all(cam.depth_sign(X) > 0)


def tangency_circle(C, c, r, n, ref) -> np.ndarray:
    """n points (n, 3) of the circle where rays from the camera centre C graze the sphere
    (centre c, radius r), m; ``ref`` picks the in-plane axes (any vector off C - c)."""
    w = C - c
    L = np.linalg.norm(w)
    e = w / L
    ctr = c + (r * r / L) * e  # centre of the tangency circle
    rho = r * np.sqrt(1 - (r / L) ** 2)
    a = np.cross(e, ref)
    a /= np.linalg.norm(a)
    b = np.cross(e, a)
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return ctr + rho * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)


def test_sphere_outline_centre_matches_a_conic_fitted_to_the_tangent_circle():
    """Independent reference: project points of the sphere's tangency circle (where
    rays from the camera centre graze it), fit a conic to them by SVD, take its centre."""
    cam = Camera.from_params(RigParams())
    rng = np.random.default_rng(8)
    C = cam.centre
    for _ in range(10):
        c = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), rng.uniform(0, 0.03)])
        r = 0.0127
        uv = cam.project(tangency_circle(C, c, r, 40, [1.0, 0.0, 0.0]))
        s = 100.0  # conditioning
        x, y = uv[:, 0] / s, uv[:, 1] / s
        D = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
        A, B, Cc, Dd, E, F = np.linalg.svd(D)[2][-1]
        Q = np.array([[A, B / 2], [B / 2, Cc]])
        centre_fit = np.linalg.solve(2 * Q, -np.array([Dd, E])) * s
        np.testing.assert_allclose(cam.sphere_image_centre(c, r), centre_fit, atol=1e-6)
        # the outline centre is not the image of the centre (the localisation bias)
        assert np.linalg.norm(centre_fit - cam.project(c)) > 1e-3


def test_sphere_on_the_principal_axis_has_no_bias():
    cam = Camera.from_params(RigParams())
    dec = cam.decompose()
    axis = dec.R[2] * np.sign(np.linalg.det(dec.R))  # viewing direction in world
    # the principal axis direction: the ray through the principal point
    C, d = cam.ray(dec.principal_point)
    c = C + 0.8 * d
    np.testing.assert_allclose(cam.sphere_image_centre(c, 0.0127), cam.project(c), atol=1e-9)
    assert abs(abs(axis @ d) - 1) < 1e-9


def test_sphere_ellipse_axes_match_the_tangent_cone():
    cam = Camera.from_params(RigParams())
    c = np.array([0.05, -0.03, 0.0127])
    ctr, a, b, _ = cam.sphere_ellipse(c, 0.0127)
    assert a >= b > 0
    # every projected tangency point lies on the ellipse: x^T C x = 0 for C = inv(C*)
    uv = cam.project(tangency_circle(cam.centre, c, 0.0127, 12, [0.0, 1.0, 0.0]))
    d = np.linalg.norm(uv - ctr, axis=1)
    assert np.all(d <= a + 1e-6) and np.all(d >= b - 1e-6)
    np.testing.assert_allclose(d.max(), a, rtol=2e-2)
    np.testing.assert_allclose(d.min(), b, rtol=2e-2)


def test_distortion_matches_opencv_and_undistort_inverts_it():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(4)
    _, K, R, t = random_camera(rng)
    K[0, 1] = 0.0  # OpenCV's projectPoints has no skew term
    dist = np.array([-0.2, 0.05, 1e-3, -5e-4, 0.01])
    cam = Camera.from_krt(K, R, t, dist=dist)
    X = np.column_stack([rng.uniform(-0.15, 0.15, (30, 2)), np.zeros(30)])
    rvec, _ = cv2.Rodrigues(R)
    ref, _ = cv2.projectPoints(X, rvec, t, K, dist)
    np.testing.assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=1e-6)
    pinhole = Camera.from_krt(K, R, t)
    np.testing.assert_allclose(cam.undistort(cam.project(X)), pinhole.project(X), atol=1e-8)


@pytest.mark.parametrize(
    "M, msg",
    [
        (np.zeros((3, 3)), "3x4"),
        (np.full((3, 4), np.nan), "NaN"),
        (np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0, 0, 1.0, 1.0]]), "singular"),
    ],
)
def test_bad_matrices_raise_camera_error(M, msg):
    with pytest.raises(CameraError, match=msg):
        Camera(M)


def test_distortion_needs_K():
    with pytest.raises(CameraError, match="intrinsics"):
        Camera(RigParams().camera.matrix, dist=[0.1, 0, 0, 0])
