"""A full pinhole camera with lens distortion, fitted with OpenCV, and the choice between
it and the linear DLT by held-out error (issue 10, item 2).

:func:`fit_pinhole` fits ``K`` (no skew: OpenCV's model), the distortion
``(k1, k2, p1, p2, k3)`` and the pose ``R, t`` to correspondences whose world
points are known in 3-D (the plate's markers at the encoder tilts, eq. 11), by
``cv2.calibrateCamera`` from the intrinsics of a DLT fit
(``Camera.decompose``); a mirrored DLT camera (``det R = -1``, as the paper's
eq. 10) is fitted as a proper camera of the mirrored world ``D X``,
``D = diag(1, 1, -1)``.  :func:`choose_model` fits both models leaving one
pose out at a time and keeps the one that predicts the held-out markers
better; the DLT (11 parameters, linear) wins ties within ``margin``.

Image work with OpenCV, on top of the geometry (:mod:`ballplate.vision.camera`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballplate.vision.camera import Camera

__all__ = ["ModelChoice", "PinholeFit", "choose_model", "fit_pinhole"]


@dataclass(frozen=True)
class PinholeFit:
    """A fitted pinhole camera with distortion.

    Attributes
    ----------
    K : numpy.ndarray
        (3, 3) intrinsics, px (zero skew).
    dist : numpy.ndarray
        (5,) OpenCV distortion ``(k1, k2, p1, p2, k3)``.
    camera : Camera
        ``M = K [R | t]`` (acting on m; mirrored back when the DLT start was) with
        ``K`` and ``dist``: projects with the distortion, locates without it.
    rms_px : float
        RMS reprojection error of the fit, px.
    """

    K: np.ndarray
    dist: np.ndarray
    camera: Camera
    rms_px: float


def fit_pinhole(uv: np.ndarray, XYZ: np.ndarray, start: Camera, *,
                distortion: bool = True) -> PinholeFit:
    """Fit a pinhole camera (with ``distortion``: k1, k2, p1, p2, k3) to ``uv`` (n, 2) px of
    world points ``XYZ`` (n, 3) m, n >= 6 and not all in one plane, from the camera ``start``
    (a DLT fit: its intrinsics, skew dropped, and its pose).

    Examples
    --------
    A camera with barrel distortion is recovered from its own projections:

    >>> from ballplate.model.params import RigParams
    >>> K = np.array([[1400.0, 0.0, 330.0], [0.0, 1400.0, 250.0], [0.0, 0.0, 1.0]])
    >>> true = Camera.from_krt(K, np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.8],
    ...                        dist=[-0.2, 0.05, 0.0, 0.0, 0.0])
    >>> g = np.linspace(-0.12, 0.12, 7)
    >>> X = np.array([[x, y, z] for x in g for y in g for z in (-0.02, 0.02)])
    >>> fit = fit_pinhole(true.project(X), X, Camera(true.M))
    >>> fit.rms_px < 1e-3, np.round(fit.dist[:2], 3).tolist()
    (True, [-0.2, 0.05])
    """
    import cv2

    d = start.decompose()
    D = np.eye(3) if d.proper else np.diag([1.0, 1.0, -1.0])
    K0 = d.K.copy()
    K0[0, 1] = 0.0
    obj = (np.asarray(XYZ, float) @ D.T).astype(np.float32).reshape(-1, 1, 3)
    img = np.asarray(uv, float).astype(np.float32).reshape(-1, 1, 2)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    if not distortion:
        flags |= (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
                  | cv2.CALIB_ZERO_TANGENT_DIST)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj], [img], (start.width, start.height), K0, np.zeros(5), flags=flags, criteria=crit)
    R = cv2.Rodrigues(rvecs[0])[0] @ D
    M = K @ np.column_stack([R, np.asarray(tvecs[0], float).reshape(3)])
    dist = np.asarray(dist, float).reshape(-1)[:5]
    return PinholeFit(K, dist, Camera(M, start.width, start.height, K=K, dist=dist),
                      float(rms))


@dataclass(frozen=True)
class ModelChoice:
    """Result of :func:`choose_model`: the held-out RMS error of each model, px, and the
    one chosen (``"dlt"`` or ``"pinhole"``)."""

    held_out_px: dict
    chosen: str


def choose_model(uv: np.ndarray, XYZ: np.ndarray, pose: np.ndarray, dlt_fit,
                 margin: float = 0.05) -> ModelChoice:
    """Leave one pose out at a time, fit the DLT (``dlt_fit(uv, XYZ) -> M``) and the full
    pinhole model on the rest, and predict the held-out pose's markers; the pinhole model
    is chosen only when its held-out RMS is lower by more than ``margin`` (relative).

    ``pose`` (n,) names the pose of each row; at least 3 poses are needed.
    """
    pose = np.asarray(pose)
    keys = np.unique(pose)
    if len(keys) < 3:
        raise ValueError(f"choose_model: {len(keys)} poses; need at least 3")
    err = {"dlt": [], "pinhole": []}
    for k in keys:
        test = pose == k
        M = dlt_fit(uv[~test], XYZ[~test])
        cam = Camera(M)
        err["dlt"].append(cam.project(XYZ[test]) - uv[test])
        try:
            pin = fit_pinhole(uv[~test], XYZ[~test], cam).camera
            err["pinhole"].append(pin.project(XYZ[test]) - uv[test])
        except Exception:  # noqa: BLE001 - OpenCV gives up: the model cannot be fitted
            err["pinhole"].append(np.full((int(test.sum()), 2), np.inf))
    rms = {m: float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for m, e in err.items()}
    chosen = "pinhole" if rms["pinhole"] < (1.0 - margin) * rms["dlt"] else "dlt"
    return ModelChoice(rms, chosen)
