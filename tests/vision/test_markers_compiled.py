"""The compiled marker search (:func:`ballplate.vision.detect.detect_markers`) against
the OpenCV implementation it replaces (threshold, components, dilation, masked means
and moments by OpenCV calls), on rendered frames with noise, tilts, the ball beside or
over a marker, squares cut by the sensor's edge and guesses far off."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.vision.camera import Camera
from ballplate.vision.detect import detect_markers
from ballplate.vision.render import Renderer


def detect_markers_opencv(image, expected_uv, search_radius=20.0, radius_range_px=(3.0, 20.0),
                          min_contrast=20.0):
    """The reference: the marker search written with OpenCV calls, one square at a time."""
    img = np.asarray(image)
    exp = np.asarray(expected_uv, dtype=float).reshape(-1, 2)
    out = np.full_like(exp, np.nan)
    H, W = img.shape
    s = int(math.ceil(search_radius))
    kernel = np.ones((3, 3), np.uint8)
    for i, (eu, ev) in enumerate(exp):
        if not (np.isfinite(eu) and np.isfinite(ev)):
            continue
        x0, y0 = max(int(round(eu)) - s, 0), max(int(round(ev)) - s, 0)
        x1, y1 = min(int(round(eu)) + s + 1, W), min(int(round(ev)) + s + 1, H)
        if x1 - x0 < 5 or y1 - y0 < 5:
            continue
        patch = np.ascontiguousarray(255 - img[y0:y1, x0:x1])
        _, binary = cv2.threshold(patch, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n <= 1:
            continue
        rr = np.sqrt(stats[1:, cv2.CC_STAT_AREA] / math.pi)
        dist = np.hypot(cents[1:, 0] + x0 - eu, cents[1:, 1] + y0 - ev)
        good = (rr >= radius_range_px[0]) & (rr <= radius_range_px[1])
        if not np.any(good):
            continue
        k = int(np.argmin(np.where(good, dist, np.inf))) + 1
        left, t, w, h = stats[k, :4]
        if left == 0 or t == 0 or left + w >= patch.shape[1] or t + h >= patch.shape[0]:
            continue
        blob = (labels == k).astype(np.uint8) * 255
        fg = cv2.mean(patch, blob)[0]
        mask = cv2.dilate(blob, kernel, iterations=2)
        bg = cv2.mean(patch, cv2.bitwise_not(mask))[0]
        if fg - bg < min_contrast:
            continue
        wts = (patch.astype(np.float32) - np.float32(bg)) / np.float32(0.6 * (fg - bg))
        np.clip(wts, 0.0, 1.0, out=wts)
        wts[mask == 0] = 0.0
        m = cv2.moments(wts)
        if m["m00"] > 0:
            out[i] = (m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0)
    return out


def _same(got, ref):
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    ok = ~np.isnan(ref)
    assert np.abs(got[ok] - ref[ok]).max(initial=0.0) <= 1e-9


@pytest.mark.parametrize("sigma", [0.0, 2.0, 6.0])
def test_compiled_markers_match_opencv_on_rendered_frames(sigma):
    p = RigParams()
    p = replace(p, camera=replace(p.camera, noise_sigma=sigma))
    cam = Camera.from_params(p)
    ren = Renderer(cam, p, seed=4)
    rng = np.random.default_rng(11)
    found = 0
    for tilt in [(0.0, 0.0), (0.19, 0.19), (-0.19, 0.1), (0.05, -0.12)]:
        exp = ren.marker_pixels(tilt)
        for ball in [None, (0.0, 0.0), (0.1, 0.1), (-0.1, 0.0)]:
            img = ren.render(tilt, ball)
            for search in (20.0, 40.0):
                guess = exp + rng.uniform(-6, 6, exp.shape)
                ref = detect_markers_opencv(img, guess, search_radius=search)
                _same(detect_markers(img, guess, search_radius=search), ref)
                found += int(np.isfinite(ref[:, 0]).sum())
    assert found > 200  # most squares hold a dot: the centres, not only the misses, agree


def test_compiled_markers_match_opencv_on_odd_squares():
    p = RigParams()
    ren = Renderer(Camera.from_params(p), p, seed=2)
    img = ren.render((0.0, 0.0), (0.03, 0.0))
    rng = np.random.default_rng(5)
    # squares over the sensor's edges and corners, far-off guesses, NaN rows, tiny squares
    guesses = np.vstack([rng.uniform(-30, 670, (200, 2)) * [1.0, 480 / 640],
                         [[np.nan, 100.0], [2.0, 2.0], [-10.0, 240.0], [638.0, 479.0]]])
    for search in (3.0, 12.5, 40.0):
        _same(detect_markers(img, guesses, search_radius=search),
              detect_markers_opencv(img, guesses, search_radius=search))
    # random texture and blobs of every size: components, ties of size and contrast
    for seed in range(5):
        r = np.random.default_rng(seed)
        tex = r.integers(0, 256, (120, 160)).astype(np.uint8)
        tex = cv2.GaussianBlur(tex, (0, 0), 1.0 + seed)
        g = r.uniform(0, 160, (30, 2)) * [1.0, 0.75]
        for rng_px in ((1.0, 40.0), (3.0, 20.0)):
            _same(detect_markers(tex, g, 20.0, rng_px, 5.0),
                  detect_markers_opencv(tex, g, 20.0, rng_px, 5.0))


def test_detect_markers_rejects_a_colour_frame():
    with pytest.raises(ValueError, match="uint8"):
        detect_markers(np.zeros((10, 10, 3), np.uint8), [[5.0, 5.0]])
