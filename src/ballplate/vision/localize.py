"""Ball localisation on the tilted plate (paper sec. 3, eq. 11-14), pure numpy.

Geometry (docs/develop.md): a point with plate coordinates ``p`` (z up from the
plate surface) is at ``W = R (p + (0, 0, h)) - (0, 0, h)`` in the world, with
``R = Ry(beta) Rx(alpha)`` (eq. 11) and ``h = plate.surface_offset`` (the
rotation centre is ``h`` below the surface).  The ball centre has plate
coordinates ``(x_b, y_b, r_b)``.

Two localisers:

* :func:`locate_paper`, the paper's method: the pixel's two DLT equations
  (eq. 13) with the plane of the plate surface through the world origin
  (eq. 12), solved together (eq. 14).  The printed second row of eq. 13-14 has
  ``v m34 - m14`` on the right; expanding eq. 6 gives ``v m34 - m24``, used here
  (``tests/test_localize.py`` proves it by round trip; the printed form fails).
* :func:`locate_ball`, which goes beyond it: the ray meets the plane of ball
  *centres* (the surface offset by ``r_b`` along its normal, rotating about the
  centre ``h`` below the surface), and the bias between the silhouette's centre
  (what a detector measures) and the image of the ball centre is removed by a
  fixed-point iteration on the exact projected-sphere ellipse centre.

All functions broadcast over leading dimensions.  One ball seen in one frame (the
closed loop's case, ``uv`` and ``tilt`` of shape (2,)) goes through one compiled
call (:func:`_locate_one`, the same maths in scalars; ``tests/vision/test_localize.py``
checks it against the broadcasting numpy path to 1e-12 m).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ballplate.model.dynamics import (
    ball_center_world,
    plate_rotation,
    plate_to_world,
    world_to_plate,
)
from ballplate.vision.camera import Camera

__all__ = [
    "ball_centre_pixel",
    "ball_centre_world",
    "locate_ball",
    "locate_paper",
    "plane_of_ball_centres",
    "plate_to_world",
    "rotation",
    "world_to_plate",
]


# The plate pose (eq. 11) lives in ballplate.dynamics, shared with the plant; these are
# the same functions under the names this module has always exported.
rotation = plate_rotation
"""Plate rotation ``R = Ry(beta) Rx(alpha)`` (paper eq. 11), (..., 3, 3), from (..., 2) rad."""


def _h(params) -> float:
    return float(params.plate.surface_offset)


def ball_centre_world(params, tilt: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """World position (..., 3), m, of the centre of a ball at plate position (..., 2), m,
    at a tilt (..., 2), rad (:func:`ballplate.model.dynamics.ball_center_world`, tilt first)."""
    return ball_center_world(params, pos, tilt)


def plane_of_ball_centres(params, tilt: np.ndarray, height: float | None = None):
    """Plane ``n . W = d`` of points at plate height ``height`` (default r_b).

    Returns
    -------
    n : numpy.ndarray
        (..., 3) unit normal ``R e_z``: ``(sin b cos a, -sin a, cos b cos a)``, the
        coefficients of eq. 12.
    d : numpy.ndarray
        (...) offset, m: ``(h + height) - h cos(a) cos(b)``.  With ``h = 0`` and
        ``height = 0`` it is eq. 12's plane through the origin.
    """
    R = rotation(tilt)
    n = R[..., :, 2]
    z = float(params.ball.radius) if height is None else float(height)
    h = _h(params)
    d = (h + z) - h * n[..., 2]
    return n, d


def _intersect(M: np.ndarray, uv: np.ndarray, n: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Solve eq. 14 generalised: the pixel's two rows of eq. 13 and ``n . W = d``."""
    uv = np.asarray(uv, dtype=float)
    u = uv[..., 0:1]
    v = uv[..., 1:2]
    m1, m2, m3 = M[0], M[1], M[2]
    # eq. 13, first row:  (m1 - u m3)[:3] . W = u m34 - m14
    # eq. 13, second row: (m2 - v m3)[:3] . W = v m34 - m24   (print: m14, wrong)
    r1 = m1[:3] - u * m3[:3]
    r2 = m2[:3] - v * m3[:3]
    shape = np.broadcast_shapes(r1.shape, np.shape(n))
    A = np.empty(shape[:-1] + (3, 3))
    A[..., 0, :] = r1
    A[..., 1, :] = r2
    A[..., 2, :] = n
    rhs = np.empty(shape[:-1] + (3,))
    rhs[..., 0] = u[..., 0] * m3[3] - m1[3]
    rhs[..., 1] = v[..., 0] * m3[3] - m2[3]
    rhs[..., 2] = d
    return np.linalg.solve(A, rhs[..., None])[..., 0]


def locate_paper(M: np.ndarray, uv: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """The paper's localisation (eq. 12-14): world point (..., 3) on the plate plane.

    Solves eq. 14 -- the plate plane through the origin (eq. 12) with the pixel's
    two DLT equations (eq. 13) -- with the corrected second row
    ``(m21 - m31 v) X + (m22 - m32 v) Y + (m23 - m33 v) Z = v m34 - m24``
    (printed: ``- m14``, which does not follow from eq. 6).

    Parameters
    ----------
    M : array_like
        (3, 4) projection matrix; the result is in the units M acts on (the paper's
        eq. 10 acts on mm, :class:`ballplate.vision.camera.Camera` on m).
    uv : array_like
        (..., 2) pixel coordinates of the ball, px.
    tilt : array_like
        (..., 2) plate angles (alpha, beta), rad.
    """
    M = np.asarray(M, dtype=float)
    n = rotation(tilt)[..., :, 2]
    return _intersect(M, uv, n, np.zeros(n.shape[:-1]))


def locate_ball(
    camera: Camera,
    uv: np.ndarray,
    tilt: np.ndarray,
    params,
    correct_bias: bool = True,
    iterations: int = 4,
) -> np.ndarray:
    """Plate-frame ball position (..., 2), m, from its image position (..., 2), px.

    The pixel ray is intersected with the plane of ball centres (plate height
    ``r_b``, rotating about the centre ``h`` below the surface; eq. 11-14
    generalised).  With ``correct_bias`` the measured ``uv`` is taken to be the
    centre of the ball's silhouette (an ellipse), not the image of its centre:
    the fixed point ``uv_c = uv - (e(B(uv_c)) - P(B(uv_c)))`` is iterated, where
    ``B`` is the ray-plane intersection, ``e`` the exact outline-ellipse centre
    (:meth:`Camera.sphere_image_centre`) and ``P`` the projection.  The bias
    changes slowly with position (about 0.1 px across the plate), so each
    iteration shrinks the error by ~1e-3; four iterations reach ~1e-12 m.

    Parameters
    ----------
    camera : Camera
        The camera (M acting on metres); lens distortion, if any, is removed first.
    uv : array_like
        (..., 2) measured ball centre, px.
    tilt : array_like
        (..., 2) plate angles (alpha, beta), rad (broadcast against ``uv``).
    params : RigParams
        Uses ``ball.radius`` and ``plate.surface_offset``.
    correct_bias : bool
        Remove the silhouette-centre bias (default True).
    iterations : int
        Fixed-point iterations for the bias correction.

    Examples
    --------
    Where the camera sees the centre of the silhouette of a ball at (50, -30) mm
    on a plate tilted by (3, -2) degrees, and back:

    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> tilt = np.radians([3.0, -2.0])
    >>> centre = ball_centre_world(p, tilt, np.array([0.05, -0.03]))   # world, m
    >>> uv = cam.sphere_image_centre(centre, p.ball.radius)
    >>> uv.round(2)   # px
    array([349.86, 373.13])
    >>> locate_ball(cam, uv, tilt, p).round(6)   # plate frame, m
    array([ 0.05, -0.03])
    >>> (locate_ball(cam, uv, tilt, p, correct_bias=False) * 1000).round(2)   # mm, biased
    array([ 49.98, -30.  ])
    """
    uv = np.asarray(uv, dtype=float)
    if camera.dist is not None:
        uv = camera.undistort(uv)
    M = camera.M
    tilt = np.asarray(tilt, dtype=float)
    if uv.shape == (2,) and tilt.shape == (2,):  # one ball, one frame: one compiled call
        x, y = _locate_one(M, float(uv[0]), float(uv[1]), float(tilt[0]), float(tilt[1]),
                           float(params.ball.radius), _h(params), int(iterations),
                           bool(correct_bias))
        return np.array((x, y))
    return _locate_numpy(M, camera, uv, tilt, params, correct_bias, iterations)


def _locate_numpy(M, camera, uv, tilt, params, correct_bias, iterations):
    """:func:`locate_ball` on broadcast arrays (undistorted ``uv``), numpy."""
    n, d = plane_of_ball_centres(params, tilt)
    B = _intersect(M, uv, n, d)
    if correct_bias:
        rb = float(params.ball.radius)
        uv_c = uv
        for _ in range(int(iterations)):
            bias = camera.sphere_image_centre(B, rb) - _proj(M, B)
            uv_c = uv - bias
            B = _intersect(M, uv_c, n, d)
    p = world_to_plate(params, np.broadcast_to(tilt, B.shape[:-1] + (2,)), B)
    return p[..., :2]


def _proj(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ M[:, :3].T + M[:, 3]
    return x[..., :2] / x[..., 2:3]


@numba.njit(cache=True)
def _solve_plane(M, u, v, n0, n1, n2, d):  # pragma: no cover - compiled
    """:func:`_intersect` for one pixel: the two rows of eq. 13 and ``n . W = d``, by
    Gaussian elimination with partial pivoting (as LAPACK's ``gesv``)."""
    A = np.empty((3, 4))
    for j in range(3):
        A[0, j] = M[0, j] - u * M[2, j]
        A[1, j] = M[1, j] - v * M[2, j]
    A[2, 0], A[2, 1], A[2, 2] = n0, n1, n2
    A[0, 3] = u * M[2, 3] - M[0, 3]
    A[1, 3] = v * M[2, 3] - M[1, 3]
    A[2, 3] = d
    for c in range(3):
        p = c
        for r in range(c + 1, 3):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(c, 4):
                A[c, j], A[p, j] = A[p, j], A[c, j]
        for r in range(c + 1, 3):
            f = A[r, c] / A[c, c]
            for j in range(c, 4):
                A[r, j] -= f * A[c, j]
    z = A[2, 3] / A[2, 2]
    y = (A[1, 3] - A[1, 2] * z) / A[1, 1]
    x = (A[0, 3] - A[0, 1] * y - A[0, 2] * z) / A[0, 0]
    return x, y, z


@numba.njit(cache=True)
def _locate_one(M, u, v, a, b, rb, h, iterations, correct_bias):  # pragma: no cover
    """:func:`locate_ball` for one pixel ``(u, v)`` (undistorted) at one tilt ``(a, b)``:
    plate ``(x, y)``, m.  The plane of ball centres (eq. 12 offset by ``rb``, about the
    centre ``h`` below the surface), the ray-plane solution (eq. 13-14) and the
    silhouette-bias fixed point, in scalars."""
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    # R = Ry(b) Rx(a) (eq. 11): rows (cb, sb sa, sb ca), (0, ca, -sa), (-sb, cb sa, cb ca)
    n0, n1, n2 = sb * ca, -sa, cb * ca
    d = (h + rb) - h * n2
    x, y, z = _solve_plane(M, u, v, n0, n1, n2, d)
    if correct_bias:
        r2 = rb * rb
        for _ in range(iterations):
            # the outline's centre C* (0, 0, 1)^T, C* = M Q* M^T (Camera.sphere_dual_conic):
            # its last column is M (Q* m3), m3 the last row of M
            cm = x * M[2, 0] + y * M[2, 1] + z * M[2, 2] + M[2, 3]
            w0 = x * cm - r2 * M[2, 0]
            w1 = y * cm - r2 * M[2, 1]
            w2 = z * cm - r2 * M[2, 2]
            w3 = cm
            e0 = M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2 + M[0, 3] * w3
            e1 = M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2 + M[1, 3] * w3
            e2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2 + M[2, 3] * w3
            # the image of the centre (eq. 6)
            p0 = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
            p1 = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
            p2 = cm
            uc = u - (e0 / e2 - p0 / p2)
            vc = v - (e1 / e2 - p1 / p2)
            x, y, z = _solve_plane(M, uc, vc, n0, n1, n2, d)
    # plate coordinates R^T (W + (0, 0, h)) - (0, 0, h), first two
    zh = z + h
    return cb * x - sb * zh, sb * sa * x + ca * y + cb * sa * zh


def ball_centre_pixel(camera: Camera, params, tilt, pos) -> tuple[float, float]:
    """Pixel ``(u, v)`` of the centre of a ball at plate position ``pos`` (2,), m, at a
    tilt (2,), rad: the projection (eq. 6) of :func:`ball_centre_world` in one compiled
    call (lens distortion, if any, applied by :meth:`Camera.project`).

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> u, v = ball_centre_pixel(cam, p, (0.0, 0.0), (0.05, -0.03))
    >>> round(u, 2), round(v, 2)   # px
    (347.49, 372.5)
    """
    a, b = float(tilt[0]), float(tilt[1])
    x, y = float(pos[0]), float(pos[1])
    if camera.dist is not None:
        uv = camera.project(ball_centre_world(params, np.array((a, b)), np.array((x, y))))
        return float(uv[0]), float(uv[1])
    return _centre_pixel(camera.M, a, b, x, y, float(params.ball.radius), _h(params))


@numba.njit(cache=True)
def _centre_pixel(M, a, b, x, y, rb, h):  # pragma: no cover - compiled
    """:func:`ball_centre_pixel` for a pinhole camera, in scalars."""
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    zh = rb + h
    # W = R (x, y, rb + h) - (0, 0, h), R = Ry(b) Rx(a) (eq. 11)
    w0 = cb * x + sb * sa * y + sb * ca * zh
    w1 = ca * y - sa * zh
    w2 = -sb * x + cb * sa * y + cb * ca * zh - h
    p0 = M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2 + M[0, 3]
    p1 = M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2 + M[1, 3]
    p2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2 + M[2, 3]
    return p0 / p2, p1 / p2
