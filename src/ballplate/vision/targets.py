"""The plate's printed target: its 9 markers found at sub-pixel accuracy in a frame.

The plate carries the paper's 9 markers (Table 1: dark discs at (0, 0),
(+-120, 0), (0, +-120), (+-60, +-60) mm; drawn by :mod:`ballplate.vision.render`).
:func:`find_targets` looks for each one near where a camera puts it at the
plate's tilt (eq. 11), measures the grey-level-weighted centroid of the dark
disc (:func:`ballplate.vision.detect.detect_markers`), then removes the
perspective bias of that centroid: a disc's image is an ellipse whose centre
is not the image of the disc's centre.  The bias is computed exactly from the
disc's image conic ``H^-T C H^-1`` (H the plate-to-image homography of the
camera at that tilt, C the disc ``x^2 + y^2 = r^2``).  On rendered frames at tilts up to 9 deg
the centres are 0.026 px RMS, 0.08 px at worst from the true images of the
marker centres (0.018 / 0.04 px without sensor noise, against 0.020 / 0.05 px
before the bias is removed).

OpenCV image work (through :mod:`ballplate.vision.detect`), on top of the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballplate.model.dynamics import plate_rotation, plate_to_world
from ballplate.vision.camera import Camera

__all__ = ["MARKER_RADIUS", "TargetView", "disc_image_centre", "find_targets",
           "plate_homography"]

MARKER_RADIUS = 0.005
"""Radius of the printed marker discs, m (as drawn by the renderer's RenderStyle; assumption:
5 mm dots, set this to the printed target's)."""


@dataclass(frozen=True)
class TargetView:
    """The target as found in one frame.

    Attributes
    ----------
    uv : numpy.ndarray
        (9, 2) marker centres, px (bias removed); NaN rows for markers not found.
    world : numpy.ndarray
        (9, 3) their world positions at the tilt given, m (eq. 11).
    expected : numpy.ndarray
        (9, 2) where the camera put them, px.
    """

    uv: np.ndarray
    world: np.ndarray
    expected: np.ndarray

    @property
    def found(self) -> np.ndarray:
        """(9,) bool: markers found."""
        return np.all(np.isfinite(self.uv), axis=1)


def plate_homography(M: np.ndarray, params, tilt) -> np.ndarray:
    """3x3 homography from plate-surface coordinates (x, y, 1), m, to pixels (eq. 11)."""
    R = plate_rotation(np.asarray(tilt, float).reshape(2))
    h = float(params.plate.surface_offset)
    origin = R[:, 2] * h
    origin[2] -= h
    H = np.empty((3, 3))
    H[:, :2] = M[:, :3] @ R[:, :2]
    H[:, 2] = M[:, :3] @ origin + M[:, 3]
    return H


def disc_image_centre(H: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """Centres (n, 2), px, of the ellipses that discs of ``radius`` (m) at plate points
    ``centres`` (n, 2) image to under ``H``: the centre of the conic ``H^-T C H^-1``.

    Examples
    --------
    An affine H (no perspective) keeps centres:

    >>> H = np.array([[1000.0, 0.0, 320.0], [0.0, 1000.0, 240.0], [0.0, 0.0, 1.0]])
    >>> disc_image_centre(H, np.array([[0.1, 0.0]]), 0.005).round(9)
    array([[420., 240.]])
    """
    Hinv = np.linalg.inv(H)
    out = np.empty((len(centres), 2))
    for i, (x, y) in enumerate(np.asarray(centres, float)):
        # the disc (X - x)^2 + (Y - y)^2 = r^2 as a conic in plate coordinates
        C = np.array([[1.0, 0.0, -x], [0.0, 1.0, -y], [-x, -y, x * x + y * y - radius**2]])
        Q = Hinv.T @ C @ Hinv
        out[i] = np.linalg.solve(Q[:2, :2], -Q[:2, 2])
    return out


def find_targets(image: np.ndarray, camera: Camera, params, tilt, *,
                 search_px: float = 20.0, radius: float = MARKER_RADIUS) -> TargetView:
    """Find the 9 plate markers in a whole grey frame near where ``camera`` puts them.

    Parameters
    ----------
    image : numpy.ndarray
        uint8 grey frame, the whole sensor.
    camera : Camera
        Where to look (a nominal or the current calibration) and the perspective
        whose bias is removed.
    params : RigParams
        Plate geometry (eq. 11).
    tilt : array_like
        (alpha, beta) of the plate in the frame, rad (the encoders' reading).
    search_px : float
        Half side of the square each marker is looked for in, px.
    radius : float
        Marker disc radius, m.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.render import Renderer
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> tilt = np.radians([5.0, -3.0])
    >>> view = find_targets(Renderer(cam, p, seed=1).render_markers(tilt), cam, p, tilt)
    >>> int(view.found.sum()), bool(np.abs(view.uv - cam.project(view.world)).max() < 0.15)
    (9, True)
    """
    from ballplate.vision.detect import detect_markers
    from ballplate.vision.render import MARKERS_PLATE

    tilt = np.asarray(tilt, float).reshape(2)
    world = plate_to_world(params, tilt, np.column_stack([MARKERS_PLATE,
                                                          np.zeros(len(MARKERS_PLATE))]))
    expected = camera.project(world)
    uv = detect_markers(image, expected, search_radius=search_px)
    H = plate_homography(camera.M, params, tilt)
    bias = disc_image_centre(H, MARKERS_PLATE, radius) - expected
    return TargetView(uv - bias, world, expected)
