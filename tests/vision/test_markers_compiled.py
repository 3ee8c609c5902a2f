"""The compiled marker search (:func:`ballplate.vision.detect.detect_markers`) against
the OpenCV implementation it replaces (threshold, components, dilation, masked means
and moments by OpenCV calls), on rendered frames with noise, tilts, the ball beside or
over a marker, squares cut by the sensor's edge and guesses far off; and bit for bit
against the pixel-by-pixel compiled search its run-based labelling replaced."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numba
import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.vision import detect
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


def detect_markers_pixelwise(image, expected_uv, search_radius=20.0, radius_range_px=(3.0, 20.0),
                             min_contrast=20.0):
    """The reference for bit-for-bit checks: the marker search as compiled before the
    run-based labelling (a label image of every pixel of the square, a patch copy, a
    per-square mask), the same arithmetic for the centres."""
    img = np.ascontiguousarray(image)
    exp = np.asarray(expected_uv, dtype=float).reshape(-1, 2)
    out = np.full_like(exp, np.nan)
    H, W = img.shape
    s = int(math.ceil(search_radius))
    ok = np.isfinite(exp).all(axis=1)
    c = np.zeros(exp.shape, np.int64)
    c[ok] = np.round(exp[ok]).astype(np.int64)
    x0, y0 = np.maximum(c[:, 0] - s, 0), np.maximum(c[:, 1] - s, 0)
    x1, y1 = np.minimum(c[:, 0] + s + 1, W), np.minimum(c[:, 1] + s + 1, H)
    ok &= (x1 - x0 >= 5) & (y1 - y0 >= 5)
    _markers_pixelwise(img, exp, ok, x0, y0, x1, y1, float(radius_range_px[0]),
                       float(radius_range_px[1]), float(min_contrast), out)
    return out


@numba.njit(nogil=True)
def _markers_pixelwise(img, exp, ok, X0, Y0, X1, Y1, rmin, rmax, min_contrast, out):
    """The pixel-by-pixel marker search (a label image, union-find over provisional labels),
    results into ``out``."""
    hist = np.zeros(256, np.int64)
    for i in range(exp.shape[0]):
        if not ok[i]:
            continue
        eu, ev = exp[i, 0], exp[i, 1]
        x0, y0, x1, y1 = X0[i], Y0[i], X1[i], Y1[i]
        h, w = y1 - y0, x1 - x0
        patch = np.empty((h, w), np.uint8)  # dark dot -> bright blob
        hist[:] = 0
        for y in range(h):
            for x in range(w):
                q = 255 - img[y0 + y, x0 + x]
                patch[y, x] = q
                hist[q] += 1
        t = detect._otsu(hist, h * w)
        # 8-connected components of patch > t: union-find over provisional labels
        lab = np.zeros((h, w), np.int64)
        parent = np.empty(h * w + 1, np.int64)
        nprov = detect._label8(patch, t, lab, parent)
        if nprov == 0:
            continue
        # final labels in raster order of each component's first pixel, with its stats
        final = np.zeros(nprov + 1, np.int64)
        area = np.zeros(nprov + 1, np.int64)
        sx = np.zeros(nprov + 1, np.int64)
        sy = np.zeros(nprov + 1, np.int64)
        left = np.full(nprov + 1, w, np.int64)
        top = np.full(nprov + 1, h, np.int64)
        right = np.full(nprov + 1, -1, np.int64)
        bottom = np.full(nprov + 1, -1, np.int64)
        n = 0
        for y in range(h):
            for x in range(w):
                m = lab[y, x]
                if m == 0:
                    continue
                r = detect._find_root(parent, m)
                if final[r] == 0:
                    n += 1
                    final[r] = n
                k = final[r]
                lab[y, x] = k
                area[k] += 1
                sx[k] += x
                sy[k] += y
                left[k] = min(left[k], x)
                right[k] = max(right[k], x)
                top[k] = min(top[k], y)
                bottom[k] = max(bottom[k], y)
        # the component nearest to the expected position, of a dot's size
        kbest, dbest = 0, np.inf
        for k in range(1, n + 1):
            rr = math.sqrt(area[k] / math.pi)
            if not (rr >= rmin and rr <= rmax):
                continue
            d = math.hypot(sx[k] / area[k] + x0 - eu, sy[k] / area[k] + y0 - ev)
            if d < dbest:
                kbest, dbest = k, d
        if kbest == 0:
            continue
        k = kbest
        if left[k] == 0 or top[k] == 0 or right[k] + 1 >= w or bottom[k] + 1 >= h:
            continue  # cut by the search square: not a whole dot
        # the dot, and the dot with a 2 px ring (3x3 dilation twice: Chebyshev <= 2)
        fg_sum, fg_n = 0, 0
        mask = np.zeros((h, w), np.bool_)
        for y in range(top[k], bottom[k] + 1):
            for x in range(left[k], right[k] + 1):
                if lab[y, x] == k:
                    fg_sum += patch[y, x]
                    fg_n += 1
                    for yy in range(max(y - 2, 0), min(y + 3, h)):
                        for xx in range(max(x - 2, 0), min(x + 3, w)):
                            mask[yy, xx] = True
        # the square outside the ring: all of it (the histogram) less the ring's pixels
        bg_sum, bg_n = 0, h * w
        for q in range(256):
            bg_sum += q * hist[q]
        for y in range(max(top[k] - 2, 0), min(bottom[k] + 3, h)):
            for x in range(max(left[k] - 2, 0), min(right[k] + 3, w)):
                if mask[y, x]:
                    bg_sum -= patch[y, x]
                    bg_n -= 1
        # cv2.mean's arithmetic: the sum times the reciprocal of the count
        fg = float(fg_sum) * (1.0 / fg_n)
        bg = float(bg_sum) * (1.0 / bg_n) if bg_n > 0 else 0.0
        if fg - bg < min_contrast:
            continue
        bg32 = np.float32(bg)
        den32 = np.float32(0.6 * (fg - bg))
        one32, zero32 = np.float32(1.0), np.float32(0.0)
        m00, m10, m01 = 0.0, 0.0, 0.0
        for y in range(max(top[k] - 2, 0), min(bottom[k] + 3, h)):
            for x in range(max(left[k] - 2, 0), min(right[k] + 3, w)):
                if not mask[y, x]:
                    continue
                wt = (np.float32(patch[y, x]) - bg32) / den32
                wt = min(max(wt, zero32), one32)
                m00 += wt
                m10 += x * float(wt)
                m01 += y * float(wt)
        if m00 > 0:
            out[i, 0] = m10 / m00 + x0
            out[i, 1] = m01 / m00 + y0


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


def _identical(got, ref):
    assert got.dtype == ref.dtype and got.shape == ref.shape
    assert np.array_equal(got, ref, equal_nan=True)  # bit for bit, NaN rows alike


@pytest.mark.parametrize("sigma", [0.0, 2.0, 6.0, 25.0])
def test_run_labelling_matches_the_pixelwise_search_bit_for_bit(sigma):
    # rendered frames: tilts, the ball beside or over markers, noise from none to speckles
    # (many small components: run merging, ties of the nearest blob)
    p = RigParams()
    p = replace(p, camera=replace(p.camera, noise_sigma=sigma))
    ren = Renderer(Camera.from_params(p), p, seed=7)
    rng = np.random.default_rng(3)
    found = 0
    for tilt in [(0.0, 0.0), (0.19, -0.19), (-0.1, 0.15)]:
        exp = ren.marker_pixels(tilt)
        for ball in [None, (0.06, 0.06), (-0.12, 0.0)]:
            img = ren.render(tilt, ball)
            for search in (3.0, 12.5, 40.0, 47.0):
                guess = exp + rng.uniform(-8, 8, exp.shape)
                ref = detect_markers_pixelwise(img, guess, search_radius=search)
                _identical(detect_markers(img, guess, search_radius=search), ref)
                found += int(np.isfinite(ref[:, 0]).sum())
    assert found > (80 if sigma < 20 else 3)  # most found; at sigma 25 speckles hide most


def test_run_labelling_matches_the_pixelwise_search_on_hard_shapes():
    # binary noise, blurred textures, and shapes whose runs join late (U, spiral, comb,
    # diagonal touches): the same components, numbering and sums
    shapes = []
    u = np.full((60, 60), 200, np.uint8)
    u[10:40, 10:14] = 20
    u[10:40, 30:34] = 20
    u[36:40, 10:34] = 20  # a U: two runs joined two rows from its bottom
    shapes.append(u)
    d = np.full((60, 60), 200, np.uint8)
    for k in range(20):
        d[20 + k, 20 + k] = 10  # a diagonal line: 8-connected only at the corners
        d[20 + k, 45 - k] = 10
    shapes.append(d)
    comb = np.full((60, 60), 200, np.uint8)
    comb[15:45:2, 12:48] = 15
    comb[15:45, 47] = 15  # teeth joined by the spine on the right
    shapes.append(comb)
    sp = np.full((70, 70), 200, np.uint8)
    cv2.polylines(sp, [np.array([[35 + 2.2 * t * math.cos(t), 35 + 2.2 * t * math.sin(t)]
                                 for t in np.linspace(0.5, 14, 300)], np.int32)], False, 10, 2)
    shapes.append(sp)
    for seed in range(4):
        r = np.random.default_rng(seed)
        shapes.append(np.where(r.random((50, 70)) < 0.45, 20, 200).astype(np.uint8))
        shapes.append(cv2.GaussianBlur(r.integers(0, 256, (90, 120)).astype(np.uint8),
                                       (0, 0), 1.0 + seed))
    rng = np.random.default_rng(9)
    for img in shapes:
        h, w = img.shape
        g = np.vstack([rng.uniform(-5, [w + 5, h + 5], (25, 2)), [[w / 2, h / 2]]])
        for search, rr, contrast in ((20.0, (1.0, 40.0), 5.0), (30.0, (3.0, 20.0), 20.0),
                                     (6.0, (0.5, 9.0), 0.0)):
            _identical(detect_markers(img, g, search, rr, contrast),
                       detect_markers_pixelwise(img, g, search, rr, contrast))
