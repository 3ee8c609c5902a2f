"""What a calibration is worth in millimetres: the 1-sigma localisation error map.

Pure maths (numpy).  The DLT's 11 parameters (eq. 8, m34 = 1) get a
covariance from the reprojection Jacobian of the calibration points and the
noise sigma the fit estimated (:func:`dlt_covariance`, first order:
``sigma^2 (J^T J)^-1``); it is carried to the plate through the localisation
(:func:`ballplate.vision.localize.locate_ball`, eq. 11-14 and the ball-centre
plane) by its Jacobian with respect to M (central differences), giving the
1-sigma error of a located ball at each plate point and tilt
(:func:`localisation_sigma`), and over a grid (:func:`uncertainty_map`).  The
sigma is the RMS radial error, ``sqrt(trace(cov_xy))``.  Tested against Monte
Carlo refits of the calibration (``tests/vision/test_uncertainty.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ballplate.vision.camera import Camera

__all__ = ["UncertaintyMap", "dlt_covariance", "dlt_jacobian", "localisation_sigma",
           "uncertainty_map"]


def dlt_jacobian(M: np.ndarray, XYZ: np.ndarray) -> np.ndarray:
    """d(u, v) / d(m11 ... m33), (2n, 11): the pixels' derivatives by the 11 free entries
    of M (row-major, m34 = 1 held; eq. 6)."""
    M = np.asarray(M, float)
    X = np.column_stack([np.asarray(XYZ, float), np.ones(len(XYZ))])
    w = X @ M[2]
    u = (X @ M[0]) / w
    v = (X @ M[1]) / w
    J = np.zeros((2 * len(X), 12))
    J[0::2, 0:4] = X / w[:, None]
    J[1::2, 4:8] = X / w[:, None]
    J[0::2, 8:12] = -u[:, None] * X / w[:, None]
    J[1::2, 8:12] = -v[:, None] * X / w[:, None]
    return J[:, :11]


def dlt_covariance(M: np.ndarray, XYZ: np.ndarray, sigma_px: float) -> np.ndarray:
    """Covariance (11, 11) of M's free entries (M in the units of ``XYZ``, m34 = 1) for
    pixel noise ``sigma_px`` per axis on the calibration points ``XYZ`` (n, 3).

    Examples
    --------
    Twice the noise, twice the standard deviations:

    >>> from ballplate.model.params import RigParams
    >>> cam = Camera.from_params(RigParams())
    >>> X = np.array([[x, y, z] for x in (-0.1, 0, 0.1) for y in (-0.1, 0, 0.1)
    ...               for z in (-0.02, 0.02)])
    >>> a, b = dlt_covariance(cam.M, X, 0.1), dlt_covariance(cam.M, X, 0.2)
    >>> bool(np.allclose(np.sqrt(np.diag(b)), 2 * np.sqrt(np.diag(a))))
    True
    """
    J = dlt_jacobian(M, XYZ)
    return float(sigma_px) ** 2 * np.linalg.inv(J.T @ J)


def _locate(M: np.ndarray, width: int, height: int, uv: np.ndarray, tilt: np.ndarray,
            params) -> np.ndarray:
    from ballplate.vision.localize import locate_ball

    return locate_ball(Camera(M, width, height), uv, tilt, params, iterations=2)


def localisation_sigma(M: np.ndarray, cov: np.ndarray, params, pos: np.ndarray,
                       tilt: np.ndarray, width: int = 640, height: int = 480) -> np.ndarray:
    """1-sigma localisation error (n,), m, of a ball at plate positions ``pos`` (n, 2), m,
    and tilts ``tilt`` (n, 2), rad, from the covariance ``cov`` of M (:func:`dlt_covariance`).

    The ball's image is held (what the camera sees does not depend on the
    calibration); the located position moves with M by its Jacobian.
    """
    from ballplate.vision.localize import ball_centre_world

    M = np.asarray(M, float)
    pos = np.asarray(pos, float).reshape(-1, 2)
    tilt = np.asarray(tilt, float).reshape(-1, 2)
    cam = Camera(M, width, height)
    B = ball_centre_world(params, tilt, pos)
    uv = cam.sphere_image_centre(B, float(params.ball.radius))
    m = M.reshape(-1)[:11]
    J = np.empty((len(pos), 2, 11))
    for j in range(11):
        h = 1e-6 * max(abs(m[j]), 1e-3 * np.abs(m).max())
        d = np.zeros(12)
        d[j] = h
        hi = _locate(M + d.reshape(3, 4), width, height, uv, tilt, params)
        lo = _locate(M - d.reshape(3, 4), width, height, uv, tilt, params)
        J[:, :, j] = (hi - lo) / (2 * h)
    C = np.einsum("nij,jk,nlk->nil", J, cov, J)
    return np.sqrt(np.clip(C[:, 0, 0] + C[:, 1, 1], 0.0, None))


@dataclass(frozen=True)
class UncertaintyMap:
    """The 1-sigma localisation error over the plate (:func:`uncertainty_map`).

    Attributes
    ----------
    x, y : numpy.ndarray
        (n,) grid coordinates on the plate, m.
    sigma : numpy.ndarray
        (n, n) worst 1-sigma error over the tilts at each grid point, m
        (``sigma[i, j]`` at ``(x[j], y[i])``).
    rms_mm, worst_mm : float
        RMS and largest 1-sigma error over every point and tilt, mm.
    tilt_max : float
        Largest tilt of the map, rad.
    """

    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    rms_mm: float
    worst_mm: float
    tilt_max: float

    def to_dict(self) -> dict:
        """``rms_mm``, ``worst_mm``, ``tilt_max_deg``, ``grid_mm`` and ``sigma_mm`` (rows: y)."""
        return {"rms_mm": self.rms_mm, "worst_mm": self.worst_mm,
                "tilt_max_deg": math.degrees(self.tilt_max),
                "grid_mm": (self.x * 1e3).tolist(), "sigma_mm": (self.sigma * 1e3).tolist()}


def uncertainty_map(M: np.ndarray, cov: np.ndarray, params, n: int = 9,
                    extent: float = 0.12, tilt_max: float = math.radians(10.0),
                    n_tilt: int = 3, width: int = 640, height: int = 480) -> UncertaintyMap:
    """:func:`localisation_sigma` on an ``n x n`` grid over +-``extent`` (default
    +-120 mm, the markers' span, as the accuracy figures of docs/calibration.md),
    m, at ``n_tilt x n_tilt`` tilts up to +-``tilt_max``, rad.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> X = np.array([[x, y, z] for x in (-0.12, 0, 0.12) for y in (-0.12, 0, 0.12)
    ...               for z in (-0.02, 0.02)])
    >>> u = uncertainty_map(cam.M, dlt_covariance(cam.M, X, 0.05), p, n=5)
    >>> u.sigma.shape, bool(0 < u.rms_mm <= u.worst_mm < 1.0)
    ((5, 5), True)
    """
    g = np.linspace(-extent, extent, n)
    t = np.linspace(-tilt_max, tilt_max, n_tilt)
    P = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    T = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    pos = np.repeat(P, len(T), axis=0)
    tilt = np.tile(T, (len(P), 1))
    s = localisation_sigma(M, cov, params, pos, tilt, width, height).reshape(len(P), len(T))
    return UncertaintyMap(g, g, s.max(axis=1).reshape(n, n),
                          float(np.sqrt(np.mean(s**2)) * 1e3), float(s.max() * 1e3),
                          float(tilt_max))
