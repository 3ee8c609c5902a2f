"""The ball's colour and size model for :class:`~ballplate.vision.detect.BallDetector`,
and learning it from frames (``ballplate vision setup``).

A :class:`BallModel` says what colour the ball is, in CIE Lab with OpenCV's
8-bit scaling (``L`` 0-255, ``a`` and ``b`` offset by 128: the space of
``cv2.COLOR_BGR2Lab``; chroma and lightness apart, so a ball is told from a
plate of the same lightness), and how large it looks compared with what the
camera model predicts for the configured ball (``radius_scale``).  With no
model (the default) the detector takes the ball's colour from each frame and
finds a ball of any colour and contrast polarity.

:func:`learn_ball_model` measures a model from frames: with frames of the empty
plate, the ball is what differs from them; otherwise it is the most ball-like
round blob the model-free detector finds.

Examples
--------
>>> m = BallModel(lab=(160.0, 160.0, 185.0), radius_scale=0.7)
>>> m.lab, m.radius_scale
((160.0, 160.0, 185.0), 0.7)
>>> BallModel().lab is None   # no colour model: any colour, either polarity
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["BallModel", "learn_ball_model"]


@dataclass(frozen=True)
class BallModel:
    """Colour and size of the ball in the image.

    Attributes
    ----------
    lab : (float, float, float) or None
        Mean colour of the ball, OpenCV 8-bit Lab (``cv2.COLOR_BGR2Lab``); None
        learns it from every frame (any colour, either polarity).  Ignored on
        grey frames.
    tolerance : float
        Largest Lab distance of a candidate blob's mean colour from ``lab`` in a
        full-frame search, the lightness difference counting half (it follows
        the light; chroma follows the ball).  Assumption: 40 (shading spreads a ball's colour by
        ~20-30 units; another hue is > 60 away).
    radius_scale : float
        Measured image radius over the radius the camera model predicts for the
        configured ball (1: as configured).  Scales the detector's size gate.
    radius_px : float
        Median measured image radius, px (information; NaN when not measured).
    """

    lab: tuple[float, float, float] | None = None
    tolerance: float = 40.0
    radius_scale: float = 1.0
    radius_px: float = math.nan

    def __post_init__(self) -> None:
        if self.lab is not None and (len(self.lab) != 3 or not all(
                0.0 <= float(c) <= 255.0 for c in self.lab)):
            raise ValueError(f"BallModel.lab must be 3 numbers 0-255 (Lab), got {self.lab}")
        if not (self.tolerance > 0 and self.radius_scale > 0):
            raise ValueError("BallModel.tolerance and radius_scale must be > 0")


def _lab_of(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2Lab)


def _ball_colour(image: np.ndarray, u: float, v: float, r: float) -> np.ndarray:
    """Mean Lab colour inside 70 % of the radius around (u, v)."""
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.circle(mask, (int(round(u)), int(round(v))), max(int(0.7 * r), 1), 255, -1)
    return np.array(cv2.mean(_lab_of(image), mask)[:3])


def _from_background(image: np.ndarray, background: np.ndarray, detector):
    """(u, v, r) of the most ball-like round blob that differs from the empty plate."""
    d = cv2.absdiff(_lab_of(image), _lab_of(background)).astype(np.float32)
    dist = np.sqrt((d * d).sum(axis=2))
    dist = cv2.GaussianBlur(dist, (5, 5), 0)
    if dist.max() < 20:
        return None
    binary = (dist > max(15.0, 0.3 * float(dist.max()))).astype(np.uint8) * 255
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    best = None
    for c in contours:
        area = cv2.contourArea(c)
        if area < math.pi * 4**2:
            continue
        (u, v), r_enc = cv2.minEnclosingCircle(c)
        fill = area / (math.pi * r_enc * r_enc)  # 1 for a disc
        r = math.sqrt(area / math.pi)
        if not detector.amin <= r <= detector.amax or fill < 0.7:
            continue
        if best is None or fill > best[3]:
            best = (u, v, r, fill)
    return None if best is None else best[:3]


def learn_ball_model(frames, detector, background=None) -> tuple[BallModel, dict]:
    """Learn the ball's colour and size from frames.

    Parameters
    ----------
    frames : iterable of numpy.ndarray
        uint8 frames (BGR or grey) with the ball on the plate.
    detector : BallDetector
        A model-free detector (its camera model, if any, sets the expected size).
    background : numpy.ndarray, optional
        A frame of the empty plate: the ball is then what differs from it.

    Returns
    -------
    (BallModel, dict)
        The model, and a report ``{"frames", "used", "radius_px", "radius_scale",
        "lab"}`` (medians over the frames where the ball was found).

    Raises
    ------
    ValueError
        When the ball was found in none of the frames.
    """
    labs, radii, ratios, n = [], [], [], 0
    for img in frames:
        n += 1
        img = np.asarray(img)
        if background is not None:
            found = _from_background(img, background, detector)
            if found is None:
                continue
            det = detector.detect(img, predicted_uv=found[:2],
                                  window=int(2 * math.ceil(found[2] * 1.3) + 12))
        else:
            det = detector.detect(img)
        if not det.found:
            continue
        radii.append(det.radius_px)
        if math.isfinite(det.size_ratio):
            ratios.append(det.size_ratio)
        if img.ndim == 3:
            labs.append(_ball_colour(img, det.u, det.v, det.radius_px))
    if not radii:
        raise ValueError(f"the ball was found in none of the {n} frames; put it on the plate, "
                         "in view, and give a frame of the empty plate (--background)")
    lab = tuple(float(round(c, 1)) for c in np.median(labs, axis=0)) if labs else None
    scale = float(np.median(ratios)) if ratios else 1.0
    model = BallModel(lab=lab, radius_scale=round(scale, 3),
                      radius_px=round(float(np.median(radii)), 2))
    return model, {"frames": n, "used": len(radii), "radius_px": model.radius_px,
                   "radius_scale": model.radius_scale, "lab": lab}
