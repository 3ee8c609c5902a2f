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

All functions broadcast over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from ballplate.model.dynamics import (
    ball_center_world,
    plate_rotation,
    plate_to_world,
    world_to_plate,
)
from ballplate.vision.camera import Camera

__all__ = [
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
