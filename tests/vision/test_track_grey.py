"""The tracked grey window in one compiled call (:func:`detect._track_grey`): Otsu, the
outline, the round-outline gates and the soft centre of ``BallDetector._blob``, the same
answer bit for bit; ``_blob`` itself for every case the compiled call does not settle."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.vision import detect as D
from ballplate.vision.camera import Camera
from ballplate.vision.detect import BallDetector
from ballplate.vision.localize import ball_centre_world
from ballplate.vision.render import Renderer


def _same(a, b) -> bool:
    """Two detections field for field, NaN equal to NaN."""
    return (a.found, a.reason, a.partial) == (b.found, b.reason, b.partial) and all(
        x == y or (math.isnan(x) and math.isnan(y))
        for x, y in ((a.u, b.u), (a.v, b.v), (a.radius_px, b.radius_px),
                     (a.size_ratio, b.size_ratio)))


def _gates(det):
    """The detector's gates as ``_track_grey`` takes them."""
    return det.min_contrast, det.amin, det.amax, det.max_roundness, det.soft_level


def _cases(cam, p, seed, n, margin):
    """``n`` (tilt, position, true outline centre) with the ball's image at least
    ``margin`` px inside the frame (negative: up to that far beyond its edge)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        tilt, pos = rng.uniform(-0.17, 0.17, 2), rng.uniform(-0.1, 0.1, 2)
        u, v = cam.sphere_image_centre(ball_centre_world(p, tilt, pos), p.ball.radius)
        if margin <= u <= cam.width - 1 - margin and margin <= v <= cam.height - 1 - margin:
            out.append((tilt, pos, np.array([u, v])))
    return out


def _window(det, img, pu, pv):
    """The contiguous window ``BallDetector._window`` cuts at (pu, pv) and its origin."""
    H, W = img.shape
    half = det.window // 2
    x0, y0 = int(round(pu)) - half, int(round(pv)) - half
    x0c, y0c = max(x0, 0), max(y0, 0)
    x1c, y1c = min(x0 + det.window, W), min(y0 + det.window, H)
    if x1c - x0c < 4 or y1c - y0c < 4:
        return None, 0, 0
    return np.ascontiguousarray(img[y0c:y1c, x0c:x1c]), x0c, y0c


@pytest.mark.parametrize("sigma", [0.0, 4.0, 10.0, 25.0])
@pytest.mark.parametrize("known", [True, False], ids=["camera", "no-camera"])
def test_the_compiled_grey_window_is_blobs_answer_bit_for_bit(sigma, known):
    """Rendered grey windows (noise sigma 0-25, the ball anywhere on the sensor and up
    to 10 px beyond its edge, predictions off by up to 8 px), with and without a camera
    model: wherever ``_track_grey`` answers, it is ``_blob``'s detection field for
    field; ``_window`` (which calls it) always is; and it answers nearly every window
    that holds the whole ball."""
    p = replace(RigParams(), camera=replace(RigParams().camera, noise_sigma=sigma))
    cam = Camera.from_params(p)
    with_cam = BallDetector(cam, p)
    det = with_cam if known else BallDetector(None, None, radius_range_px=(with_cam.rmin,
                                                                           with_cam.rmax))
    ren = Renderer(cam, p, seed=int(sigma) + 1)
    rng = np.random.default_rng(5)
    grid, _, gu_last, gv_last, scale = det._fit_grids()
    sensor = (0, 0, cam.width, cam.height)
    answered, whole = 0, 0
    for tilt, pos, e in _cases(cam, p, int(sigma) + 2, 40, margin=-10):
        img = ren.render(tilt, pos)
        for off in (0.0, 3.0, 8.0):
            pu, pv = e + rng.uniform(-off, off, 2)
            patch, x0, y0 = _window(det, img, pu, pv)
            if patch is None:
                continue
            ref = det._blob(patch, x0, y0, 0, 0, sensor)
            st, u, v, r, ratio = D._track_grey(patch, float(x0), float(y0), grid, gu_last,
                                               gv_last, scale, *_gates(det))
            assert st in (0, 1)
            if st == 0:
                answered += 1
                assert _same(D._found(u, v, r, False, ratio), ref), (off, e)
            assert _same(det._window(img, pu, pv, det.window, 0, 0, sensor), ref)
            m = with_cam.rmax + 3.0  # the whole ball on the sensor, in the window
            inside = (e.min() > m and e[0] < cam.width - 1 - m and e[1] < cam.height - 1 - m
                      and off <= 3.0)
            whole += inside
            answered_inside = st == 0 and inside
            if inside and sigma < 25:
                assert answered_inside, (off, e, ref)
    assert answered >= 0.75 * whole > 0


def test_the_general_path_answers_what_the_compiled_window_does_not():
    """A ball cut by the sensor's edge (its outline fit), a window that cuts the ball (the
    window is moved and the ball found), a bright bar touching the ball (not round), two
    blobs of the ball's size (no certain largest one), a dark window: ``_track_grey``
    declines each, and the detection is ``_blob``'s."""
    p = replace(RigParams(), camera=replace(RigParams().camera, noise_sigma=4.0))
    cam = Camera.from_params(p)
    det = BallDetector(cam, p)
    grid, _, gu_last, gv_last, scale = det._fit_grids()
    ren = Renderer(cam, p, seed=3)
    sensor = (0, 0, cam.width, cam.height)
    (tilt, pos, e), = _cases(cam, p, 9, 1, margin=60)
    img = ren.render(tilt, pos)
    r = int(round(det.rmin))
    bar = img.copy()
    cv2.rectangle(bar, (int(e[0]), int(e[1]) - 2), (int(e[0]) + 3 * r, int(e[1]) + 2), 255, -1)
    twin = img.copy()
    cv2.circle(twin, (int(e[0]) + 2 * r + 6, int(e[1])), r + 2, 230, -1, cv2.LINE_AA)
    dark = np.full_like(img, 30)
    # a ball whose centre is within 5 px of the sensor's edge
    t2, q2, e2 = next(c for c in _cases(cam, p, 4, 400, margin=-5)
                      if min(c[2][0], c[2][1], cam.width - 1 - c[2][0],
                             cam.height - 1 - c[2][1]) < 5)
    edge = ren.render(t2, q2)
    for frame, (pu, pv), wide in ((edge, e2, False), (img, e + (det.window / 2 - 2, 0), False),
                                  (bar, e, True), (twin, e + (r + 3, 0), True),
                                  (dark, e, False)):
        win = 2 * det.window if wide else det.window
        det_w = BallDetector(cam, p, window=win)
        patch, x0, y0 = _window(det_w, frame, pu, pv)
        st = D._track_grey(patch, float(x0), float(y0), grid, gu_last, gv_last, scale,
                           *_gates(det_w))[0]
        assert st == 1
        assert _same(det_w._window(frame, pu, pv, win, 0, 0, sensor),
                     det_w._blob(patch, x0, y0, 0, 0, sensor))
    # and the whole detection of the cut window still finds the ball (moved there)
    found = det.detect(img, predicted_uv=e + (det.window / 2 - 2, 0))
    assert found.found and np.hypot(*(found.uv - e)) < 0.3


def test_the_twice_dilated_mask_is_opencvs():
    """``_dilate2`` is ``cv2.dilate(binary, ones((3, 3)), iterations=2)`` of ``patch >
    level`` on random images, sparse and dense, 1 x 1 to 40 x 40 px."""
    rng = np.random.default_rng(1)
    for k in range(400):
        h, w = (int(x) for x in rng.integers(1, 41, 2))
        img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        level = int(rng.choice([0, 128, 240, 250, 254, 255]))
        ref = cv2.dilate(((img > level) * 255).astype(np.uint8), np.ones((3, 3), np.uint8),
                         iterations=2)
        got = D._dilate2(img, level, np.empty((h, w), np.uint8))
        np.testing.assert_array_equal(got != 0, ref != 0, err_msg=f"case {k}")


@pytest.mark.parametrize("polarity", ["bright", "any"])
def test_a_detector_whose_gates_are_changed_uses_the_new_gates(polarity):
    """The compiled window calls (the grey one, and the ball map's that a grey frame of
    either polarity falls back on) take the detector's gates as they are at each window:
    one changed after the detector was made (``min_contrast``, ``amax``) is taken up."""
    p = RigParams()
    cam = Camera.from_params(p)
    det = BallDetector(cam, p, polarity=polarity)
    ren = Renderer(cam, p, seed=2)
    (tilt, pos, e), = _cases(cam, p, 3, 1, margin=60)
    img = ren.render(tilt, pos)
    assert det.detect(img, predicted_uv=e).found
    det.min_contrast = 400.0  # no ball is that much brighter than the plate
    d = det.detect(img, predicted_uv=e)
    assert not d.found and "contrast" in d.reason
    det.min_contrast = 20.0
    assert det.detect(img, predicted_uv=e).found
    det.amax = 0.5 * det.amin  # no ball of an accepted size
    d = det.detect(img, predicted_uv=e)
    assert not d.found and "radius" in d.reason
