"""Projective camera model (paper eq. 5-6), pure numpy.

A camera is a 3x4 projection matrix ``M`` acting on homogeneous world points in
metres, ``w (u, v, 1)^T = M (X, Y, Z, 1)^T`` (paper eq. 6), normalised so that
``m34 = 1`` (paper, below eq. 9).  It can be built directly from ``M`` (what DLT
calibration gives) or from intrinsics and pose ``K [R | t]`` (paper eq. 5), with
optional Brown-Conrady lens distortion when ``K`` is known.

Pixel convention: integer ``(u, v)`` is the *centre* of pixel column ``u``, row
``v`` (OpenCV's convention); ``u`` to the right, ``v`` down.

Front of the camera: with ``m34 = 1`` the world origin has ``w = 1 > 0``; a
point is in front of the camera when its ``w`` has the sign of the origin's
(the plate centre is always in view).  This works for any ``M``, including the
paper's eq. 10, whose left 3x3 block has a negative determinant (see
:meth:`Camera.decompose`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballplate.errors import CameraModelError

__all__ = ["Camera", "CameraModelError", "Decomposition", "rq"]




@dataclass(frozen=True)
class Decomposition:
    """``M ~ K [R | t]`` (paper eq. 5), from an RQ decomposition of M's left block.

    Attributes
    ----------
    K : numpy.ndarray
        (3, 3) upper-triangular intrinsics, positive diagonal, ``K[2, 2] = 1``:
        ``K[0, 0] = a_x`` and ``K[1, 1] = a_y`` in px, ``K[0, 1]`` the skew in px,
        ``(K[0, 2], K[1, 2]) = (u_0, v_0)`` the principal point in px.
    R : numpy.ndarray
        (3, 3) orthonormal world-to-camera rotation.  ``det R = -1`` when M's left
        block has a negative determinant (a mirrored image frame); then no
        decomposition with positive focal lengths and a proper rotation exists.
    t : numpy.ndarray
        (3,) world origin in camera coordinates, m (the paper's P).
    proper : bool
        ``det R = +1``.
    scale : float
        lambda with ``M = lambda K [R | t]``.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    proper: bool
    scale: float

    @property
    def principal_point(self) -> np.ndarray:
        """(u_0, v_0), px."""
        return self.K[:2, 2].copy()

    @property
    def focal_px(self) -> np.ndarray:
        """(a_x, a_y), px."""
        return np.array([self.K[0, 0], self.K[1, 1]])

    @property
    def skew_px(self) -> float:
        """K[0, 1], px."""
        return float(self.K[0, 1])


def rq(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``A = K Q`` with K upper triangular and positive diagonal.

    Parameters
    ----------
    A : array_like
        (3, 3) non-singular matrix.

    Returns
    -------
    K, Q : numpy.ndarray
        K upper triangular with ``K[i, i] > 0``; Q orthonormal (``det Q = sign det A``).
    """
    A = np.asarray(A, dtype=float)
    # RQ via QR of the row-reversed transpose (the textbook trick).
    P = np.eye(3)[::-1]
    q, r = np.linalg.qr((P @ A).T)
    K = P @ r.T @ P
    Q = P @ q.T
    S = np.diag(np.sign(np.diag(K)))
    return K @ S, S @ Q


class Camera:
    """A projective camera ``w (u, v, 1) = M (X, 1)`` on world points in metres.

    Parameters
    ----------
    M : array_like
        (3, 4) projection matrix acting on metres (paper eq. 6).  It is scaled to
        ``m34 = 1`` (or to a unit third row when m34 is 0).
    width, height : int
        Sensor size, px.
    K : array_like, optional
        (3, 3) intrinsics, px, needed only with ``dist``.
    dist : array_like, optional
        OpenCV-order distortion ``(k1, k2, p1, p2[, k3])`` acting on normalised
        camera coordinates ``K^-1 x``.  Requires ``K``; ``M`` is then the
        undistorted (pinhole) camera and :meth:`project` applies the distortion.

    Raises
    ------
    CameraModelError
        For a matrix of the wrong shape, non-finite entries or a singular left block.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> cam = Camera.from_params(RigParams())   # the paper's eq. 10, acting on metres
    >>> cam.shape, cam.project([0.0, 0.0, 0.0]).round(2)   # (height, width); plate centre, px
    ((480, 640), array([378.86, 278.05]))
    >>> cam.centre.round(3)   # camera centre, m
    array([ 0.059, -0.05 ,  0.824])

    Back-projecting a pixel and meeting the plane Z = 0 gives the world point back:

    >>> C, d = cam.ray(cam.project([0.1, 0.05, 0.0]))
    >>> (C - C[2] / d[2] * d).round(6)   # m
    array([0.1 , 0.05, 0.  ])
    """

    def __init__(
        self,
        M: np.ndarray,
        width: int = 640,
        height: int = 480,
        *,
        K: np.ndarray | None = None,
        dist: np.ndarray | None = None,
    ) -> None:
        M = np.array(M, dtype=float)
        if M.shape != (3, 4):
            raise CameraModelError(f"camera matrix must be 3x4, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise CameraModelError("camera matrix has NaN or infinite entries")
        if abs(M[2, 3]) > 1e-12 * np.abs(M).max():
            M = M / M[2, 3]
        else:
            M = M / np.linalg.norm(M[2, :3])
        A = M[:, :3]
        if abs(np.linalg.det(A)) < 1e-15 * np.abs(A).max() ** 3:
            raise CameraModelError("camera matrix is singular (its left 3x3 block has rank < 3)")
        if int(width) <= 0 or int(height) <= 0:
            raise CameraModelError(f"image size must be positive, got {width}x{height}")
        self._M = M
        self._M.setflags(write=False)
        self._Ainv = np.linalg.inv(A)
        self._Ainv.setflags(write=False)
        self.width = int(width)
        self.height = int(height)
        # front: w of the sign of the world origin's (m34); +1 when m34 = 1.
        self._front = 1.0 if M[2, 3] >= 0 else -1.0
        if dist is not None:
            if K is None:
                raise CameraModelError("lens distortion needs the intrinsics K")
            d = np.zeros(5)
            dd = np.asarray(dist, dtype=float).ravel()
            if dd.size not in (4, 5) or not np.all(np.isfinite(dd)):
                raise CameraModelError("dist must be 4 or 5 finite numbers (k1, k2, p1, p2[, k3])")
            d[: dd.size] = dd
            self.dist: np.ndarray | None = d if np.any(d != 0) else None
        else:
            self.dist = None
        self.K = None if K is None else np.array(K, dtype=float)
        if self.K is not None and self.K.shape != (3, 3):
            raise CameraModelError(f"K must be 3x3, got shape {self.K.shape}")

    # ---- construction ------------------------------------------------------
    @classmethod
    def from_krt(
        cls,
        K: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        width: int = 640,
        height: int = 480,
        dist: np.ndarray | None = None,
    ) -> Camera:
        """Camera ``M = K [R | t]`` (paper eq. 5); R world-to-camera, t in m."""
        K = np.asarray(K, dtype=float)
        M = K @ np.hstack([np.asarray(R, float), np.asarray(t, float).reshape(3, 1)])
        return cls(M, width, height, K=K, dist=dist)

    @classmethod
    def from_params(cls, params) -> Camera:
        """The camera of ``params.camera`` (default: paper eq. 10 in metres, 640x480)."""
        c = params.camera
        return cls(c.matrix, c.width, c.height)

    # ---- properties --------------------------------------------------------
    @property
    def M(self) -> np.ndarray:
        """(3, 4) projection matrix, metres, ``m34 = 1`` (read-only)."""
        return self._M

    @property
    def centre(self) -> np.ndarray:
        """Camera centre C in world coordinates, m: ``M (C, 1) = 0``."""
        return -self._Ainv @ self._M[:, 3]

    @property
    def front(self) -> float:
        """+1 or -1: the sign of ``w`` (third row of ``M (X, 1)``) for points in front."""
        return self._front

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the image, px."""
        return (self.height, self.width)

    def moved(self, rotation: np.ndarray, shift=(0.0, 0.0, 0.0)) -> Camera:
        """The camera after its body turned by ``rotation`` about its centre, then shifted.

        The body motion is ``G: X -> rotation (X - C) + C + shift`` (world frame,
        m); the moved camera sees a world point X where this one saw
        ``G^-1 X``, so its matrix is ``M G^-1``.  Intrinsics are unchanged.

        Examples
        --------
        >>> from ballplate.model.params import RigParams
        >>> cam = Camera.from_params(RigParams())
        >>> far = cam.moved(np.eye(3), shift=(0.0, 0.0, 0.824))   # twice as high, m
        >>> (far.centre - cam.centre).round(6)
        array([0.   , 0.   , 0.824])
        """
        R = np.asarray(rotation, dtype=float).reshape(3, 3)
        C = self.centre
        Ginv = np.eye(4)
        Ginv[:3, :3] = R.T
        Ginv[:3, 3] = C - R.T @ (C + np.asarray(shift, dtype=float).reshape(3))
        return Camera(self._M @ Ginv, self.width, self.height, K=self.K, dist=self.dist)

    def decompose(self) -> Decomposition:
        """Split M into ``K [R | t]`` (paper eq. 5) by RQ decomposition.

        ``M = lambda K [R | t]`` with K upper triangular, positive diagonal and
        ``K[2, 2] = 1``; the sign of lambda is chosen so that the world origin is in
        front (``t_z > 0``).  When M's left block has a negative determinant, R
        comes out improper (``det R = -1``, ``proper = False``): such a camera
        images a mirrored world, or equivalently has a negative focal length.
        """
        A = self._M[:, :3]
        sign = self._front
        Kr, Rr = rq(sign * A)
        lam = Kr[2, 2] * sign
        K = Kr / Kr[2, 2]
        t = np.linalg.solve(K, self._M[:, 3] / lam)
        return Decomposition(K=K, R=Rr, t=t, proper=bool(np.linalg.det(Rr) > 0), scale=lam)

    # ---- projection --------------------------------------------------------
    def project_h(self, X: np.ndarray) -> np.ndarray:
        """Homogeneous image points ``M (X, 1)``, (..., 3), of world points (..., 3), m."""
        X = np.asarray(X, dtype=float)
        return X @ self._M[:, :3].T + self._M[:, 3]

    def project(self, X: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of world points (..., 3), m (lens distortion applied)."""
        x = self.project_h(X)
        uv = x[..., :2] / x[..., 2:3]
        if self.dist is not None:
            uv = self._distort(uv)
        return uv

    def depth_sign(self, X: np.ndarray) -> np.ndarray:
        """+1 for points in front of the camera, -1 behind, (...)."""
        return np.sign(self.project_h(X)[..., 2] * self._front)

    def ray(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels (..., 2) to rays ``C + s d`` (s > 0 in front).

        Returns
        -------
        C : numpy.ndarray
            (3,) camera centre, m.
        d : numpy.ndarray
            (..., 3) unit directions toward the scene.
        """
        uv = np.asarray(uv, dtype=float)
        if self.dist is not None:
            uv = self.undistort(uv)
        xh = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        d = xh @ self._Ainv.T * self._front
        return self.centre, d / np.linalg.norm(d, axis=-1, keepdims=True)

    # ---- lens distortion (Brown-Conrady, OpenCV's model) --------------------
    def _distort(self, uv: np.ndarray) -> np.ndarray:
        K = self.K
        k1, k2, p1, p2, k3 = self.dist
        xh = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        n = xh @ np.linalg.inv(K).T
        x, y = n[..., 0], n[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        out = np.stack([xd, yd, np.ones_like(xd)], axis=-1) @ K.T
        return out[..., :2]

    def undistort(self, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Inverse of the lens distortion: ideal pinhole pixels from observed ones.

        Fixed-point iteration on normalised coordinates (the scheme OpenCV's
        ``undistortPoints`` uses); identity when the camera has no distortion.
        """
        uv = np.asarray(uv, dtype=float)
        if self.dist is None:
            return uv.copy()
        K = self.K
        k1, k2, p1, p2, k3 = self.dist
        xh = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        nd = xh @ np.linalg.inv(K).T
        xd, yd = nd[..., 0], nd[..., 1]
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        out = np.stack([x, y, np.ones_like(x)], axis=-1) @ K.T
        return out[..., :2]

    # ---- the image of a sphere ----------------------------------------------
    def sphere_dual_conic(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Dual conic ``C* = M Q* M^T`` of the outline of a sphere, (..., 3, 3).

        The sphere's dual quadric is ``Q* = [[c c^T - r^2 I, c], [c^T, 1]]``: a
        plane ``pi`` is tangent to it iff ``pi^T Q* pi = 0``.  Its outline in the
        image (the tangent cone's trace, an ellipse) is the conic whose dual is
        ``M Q* M^T`` (Hartley and Zisserman, 2nd ed., sec. 8.3).
        """
        c = np.asarray(centre, dtype=float)
        Q = np.zeros(c.shape[:-1] + (4, 4))
        Q[..., :3, :3] = c[..., :, None] * c[..., None, :] - radius**2 * np.eye(3)
        Q[..., :3, 3] = c
        Q[..., 3, :3] = c
        Q[..., 3, 3] = 1.0
        return self._M @ Q @ self._M.T

    def sphere_image_centre(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Centre (..., 2), px, of the ellipse that outlines a sphere in the image.

        The centre of a conic is the pole of the line at infinity: with the dual
        conic C*, it is ``C* (0, 0, 1)^T``.  It differs from the image of the
        sphere's centre (the bias that :func:`ballplate.vision.localize.locate_ball`
        corrects).  Pinhole model (no lens distortion).
        """
        Cs = self.sphere_dual_conic(centre, radius)
        return Cs[..., :2, 2] / Cs[..., 2:3, 2]

    def sphere_ellipse(self, centre: np.ndarray, radius: float) -> tuple[np.ndarray, ...]:
        """Outline ellipse of a sphere: centre (2,), semi-axes (a >= b) px, angle rad.

        The angle is that of the major axis from the +u axis (toward +v).
        """
        Cs = self.sphere_dual_conic(np.asarray(centre, float), radius)
        Cs = Cs / Cs[2, 2]
        ctr = Cs[:2, 2]
        # For a centred ellipse x^T S^-1 x = 1 the dual is S - ... : the 2x2 block of
        # the normalised dual conic minus c c^T is -S (up to sign).
        S = ctr[:, None] * ctr[None, :] - Cs[:2, :2]
        w, V = np.linalg.eigh(S)
        w = np.abs(w)
        a, b = np.sqrt(w[1]), np.sqrt(w[0])
        ang = float(np.arctan2(V[1, 1], V[0, 1]))
        return ctr, a, b, ang

    def __repr__(self) -> str:
        return f"Camera({self.width}x{self.height}, centre={np.round(self.centre, 4).tolist()} m)"
