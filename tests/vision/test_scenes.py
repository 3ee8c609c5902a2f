"""Real scenes: the scene renderer, the colour / either-polarity detector, the ball
model learnt from frames, the size warning, Table 2 on a few scenes."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numba
import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.vision.ballmodel import BallModel, learn_ball_model
from ballplate.vision.camera import Camera
from ballplate.vision.detect import BallDetector
from ballplate.vision.render import Renderer
from ballplate.vision.scene import SCENES, Scene, scene_cases, silhouette_centre

P4 = replace(RigParams(), camera=replace(RigParams().camera, noise_sigma=4.0))
GLARE = {"shadow", "specular"}  # the centre target: 0.2 px with shadow or glare


def _frames(name, n, seed, params=P4):
    sc = SCENES[name]
    cam = sc.camera(params)
    ren = Renderer(cam, params, seed=seed, scene=sc)
    T, P, V = scene_cases(name, cam, params, n, seed=seed)
    return cam, [(ren.render(t, q, ball_vel=v, t=0.02 * i), silhouette_centre(cam, params, t, q))
                 for i, (t, q, v) in enumerate(zip(T, P, V, strict=True))]


def _learnt_detector(name, cam, params=P4):
    """The detector after `vision setup` on 6 other frames of the scene."""
    _, frames = _frames(name, 6, seed=11, params=params)
    model, rep = learn_ball_model([f for f, _ in frames], BallDetector(cam, params))
    assert rep["used"] == 6
    return BallDetector(cam, params, model=model)


@pytest.mark.parametrize("name", list(SCENES))
def test_scene_matrix_found_and_centre_error(name):
    cam, frames = _frames(name, 30, seed=3)
    det = _learnt_detector(name, cam)
    rng = np.random.default_rng(0)
    limit = 0.2 if name in GLARE else 0.1
    for mode in ("full", "window"):
        err = []
        for img, e in frames:
            d = det.detect(img) if mode == "full" else det.detect(
                img, predicted_uv=e + rng.uniform(-3, 3, 2))
            assert d.found, (mode, d.reason)
            err.append(d.uv - e)
        rms = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))
        assert rms <= limit, (mode, rms)


def test_no_setup_finds_any_colour_and_polarity_on_a_plain_plate():
    """Without a camera model or a colour model: radius 6-60 px, either polarity."""
    det = BallDetector(radius_range_px=(6.0, 60.0))
    rng = np.random.default_rng(1)
    for ball, plate, r in [((40, 120, 235), (185, 185, 185), 12),
                           ((30, 30, 30), (200, 200, 200), 8),
                           ((240, 240, 240), (60, 60, 60), 40),
                           ((60, 200, 60), (120, 60, 160), 55),
                           ((128, 128, 128), (40, 40, 40), 6)]:
        img = np.full((480, 640, 3), plate, np.uint8)
        c = (rng.uniform(100, 540), rng.uniform(100, 380))
        sh = 4  # sub-pixel centre: draw with 4 fractional bits
        cv2.circle(img, (int(round(c[0] * 16)), int(round(c[1] * 16))), r * 16, ball, -1,
                   cv2.LINE_AA, sh)
        img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
        for frame in (img, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)):
            d = det.detect(frame)
            assert d.found, (ball, plate, r, d.reason)
            assert np.hypot(d.u - c[0], d.v - c[1]) < 0.25
            assert abs(d.radius_px - r) < 1.5  # cv2.circle's edge lies ~0.5 px out


def test_the_window_is_all_that_is_read_while_tracking():
    """Garbage outside the window changes nothing: only the window is converted."""
    cam, frames = _frames("orange_on_grey", 3, seed=4)
    det = BallDetector(cam, P4)
    for img, e in frames:
        a = det.detect(img, predicted_uv=e)
        junk = np.random.default_rng(0).integers(0, 256, img.shape, dtype=np.uint8)
        x0, y0 = int(round(e[0])) - det.window // 2, int(round(e[1])) - det.window // 2
        w = det.window
        junk[y0:y0 + w, x0:x0 + w] = img[y0:y0 + w, x0:x0 + w]
        b = det.detect(junk, predicted_uv=e)
        assert a.found and (a.u, a.v) == (b.u, b.v)


def test_grey_frames_of_a_dark_ball_are_found_by_the_fallback_only():
    """A bright ball keeps the grey detector's path (the same numbers as before); a dark
    ball on a light plate is found by the either-polarity fallback, not by 'bright'."""
    sc = Scene(colour=False, ball_bgr=(50.0, 45.0, 40.0), plate_bgr=(210.0, 210.0, 205.0),
               marker_bgr=(120.0, 120.0, 120.0))
    cam = Camera.from_params(P4)
    img = Renderer(cam, P4, seed=0, scene=sc).render((0.0, 0.0), (0.05, -0.03))
    e = silhouette_centre(cam, P4, (0.0, 0.0), (0.05, -0.03))
    assert img.ndim == 2
    d = BallDetector(cam, P4).detect(img)
    assert d.found and np.hypot(*(d.uv - e)) < 0.1
    assert not BallDetector(cam, P4, polarity="bright").detect(img).found


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_a_ball_30_percent_off_the_configured_size_is_found_and_flagged(scale):
    p = P4.replace(ball=replace(P4.ball, radius=P4.ball.radius * scale))  # the real ball
    cam = Camera.from_params(P4)
    ren = Renderer(cam, p, seed=2, scene=SCENES["orange_on_grey"])
    det = BallDetector(cam, P4)  # configured with the rig file's ball
    T, Q, _ = scene_cases("orange_on_grey", cam, p, 10, seed=5)
    for t, q in zip(T, Q, strict=True):
        img = ren.render(t, q)
        e = silhouette_centre(cam, p, t, q)
        for d in (det.detect(img), det.detect(img, predicted_uv=e + 2.0)):
            assert d.found, d.reason
            assert d.size_mismatch and abs(d.size_ratio - scale) < 0.05
            assert np.hypot(*(d.uv - e)) < 0.15


def test_learnt_model_has_the_ball_colour_and_size():
    cam, frames = _frames("orange_on_grey", 5, seed=6)
    model, rep = learn_ball_model([f for f, _ in frames], BallDetector(cam, P4))
    ref = cv2.cvtColor(np.uint8([[SCENES["orange_on_grey"].ball_bgr]]), cv2.COLOR_BGR2Lab)[0, 0]
    # the mean over the ball's inner 70 % is the shaded colour: within a few units of hue
    assert abs(model.lab[1] - ref[1]) < 8 and abs(model.lab[2] - ref[2]) < 10
    assert abs(model.radius_scale - 1.0) < 0.05 and rep["used"] == 5
    # with a frame of the empty plate, the ball is what differs from it
    ren = Renderer(cam, P4, seed=9, scene=SCENES["distractor"])
    empty = ren.render((0.0, 0.0), None)
    shots = [ren.render((0.0, 0.0), (x, -0.03)) for x in (-0.08, 0.0, 0.05)]
    m2, rep2 = learn_ball_model(shots, BallDetector(cam, P4), background=empty)
    assert rep2["used"] == 3 and np.linalg.norm(np.subtract(m2.lab, model.lab)) < 10
    with pytest.raises(ValueError, match="none of the 1 frames"):
        learn_ball_model([empty], BallDetector(cam, P4), background=empty)
    assert BallModel(lab=m2.lab).tolerance == 40.0


def test_scene_renderer_roi_shadow_and_lens():
    p = RigParams()
    sc = SCENES["shadow"].replace(fresh_noise=False)
    cam = sc.camera(p)
    a = Renderer(cam, p, seed=3, scene=sc).render((0.02, 0.01), (0.03, 0.02))
    b = Renderer(cam, p, seed=3, scene=sc).render((0.02, 0.01), (0.03, 0.02),
                                                  roi=(300, 200, 64, 48))
    np.testing.assert_array_equal(b, a[200:248, 300:364])  # the bank: an ROI is the crop
    # the shadow: the umbra takes `shadow` of the diffuse light, on the far side from the lamp
    ideal = p.ideal()
    sc_ = SCENES["shadow"]
    s = Renderer(Camera.from_params(ideal), ideal, seed=0, scene=sc_)
    lit = Renderer(Camera.from_params(ideal), ideal, seed=0, scene=sc_.replace(shadow=0.0))
    img_s, img_l = (r.render((0.0, 0.0), (0.0, 0.0))[..., 0].astype(float) for r in (s, lit))
    ratio = img_s / img_l
    L = np.asarray(sc_.light_pos)
    ndl = L[2] / np.linalg.norm(L)  # at the plate centre
    expect = 1 - sc_.shadow * sc_.diffuse * ndl / (sc_.ambient + sc_.diffuse * ndl)
    assert ratio.min() == pytest.approx(expect, abs=0.03)
    vi, ui = np.unravel_index(np.argmin(ratio), ratio.shape)
    ball = silhouette_centre(Camera.from_params(ideal), ideal, (0.0, 0.0), (0.0, 0.0))
    lamp = Camera.from_params(ideal).project(np.array([L[0], L[1], 0.0]))  # below the lamp
    assert np.dot((ui, vi) - ball, lamp - ball) < 0
    assert np.mean(ratio < 0.99) < 0.01  # a shadow, not a darker plate
    # lens distortion: the ball is drawn where the camera model puts it
    d = SCENES["distortion"].camera(p)
    assert d.dist is not None
    img = Renderer(d, ideal, seed=0, scene=SCENES["distortion"]).render((0.0, 0.0), (0.1, 0.1))
    e = silhouette_centre(d, ideal, (0.0, 0.0), (0.1, 0.1))
    pin = silhouette_centre(Camera.from_params(ideal), ideal, (0.0, 0.0), (0.1, 0.1))
    got = BallDetector(d, ideal).detect(img)
    assert np.hypot(*(e - pin)) > 1.0  # the lens moves it by a pixel or more...
    assert np.hypot(*(got.uv - e)) < 0.1  # ...and it is found where the model says
    # fresh noise: two frames of the same scene differ, same seed same frames
    f = [Renderer(cam, p, seed=1, scene=SCENES["white_on_dark"]).render((0, 0), (0, 0))
         for _ in range(2)]
    np.testing.assert_array_equal(f[0], f[1])
    r = Renderer(cam, p, seed=1, scene=SCENES["white_on_dark"])
    assert np.any(r.render((0, 0), (0, 0)) != r.render((0, 0), (0, 0)))
    with pytest.raises(ValueError):
        Scene(ball_bgr=(300.0, 0.0, 0.0))


@pytest.mark.parametrize("name", ["orange_on_grey", "white_on_grey", "dark_on_light", "shadow",
                                  "distortion"])
def test_table2_on_a_scene_short_runs(name):
    """Table 2 with the default controller, camera in the loop, the scene drawn (5 s runs)."""
    from ballplate.experiments import table2

    res = table2("default", seed=0, duration=5.0, scene=SCENES[name])
    worst = max(max(row["error_mm"]) for row in res.rows)
    assert worst <= 0.2, worst


def test_a_white_ball_whose_rim_is_darker_than_the_plate_without_a_camera():
    """White ball (250) on a 185 plate: its shaded rim (0.7 x 250 = 175) is darker than the
    plate, so the part brighter than the plate is smaller than the ball and off its centre
    by ~2 px.  With no camera model (no size to compare with) the dark ring just outside
    that part sends the window to the shaded-disc fit, which finds the whole ball; a
    shadow (white on dark) leaves the outline as it was.  The tracked windows after
    the first take the fast path (no whitening without a camera either: 0.3 px)."""
    for name, limit, fast in (("white_on_grey", 0.25, False), ("white_on_grey", 0.3, True),
                              ("shadow", 0.1, True)):
        sc = SCENES[name]
        cam = sc.camera(P4)
        ren = Renderer(cam, P4, seed=3, scene=sc)
        det = BallDetector(radius_range_px=(6.0, 60.0), track_fast=fast)
        T, Q, _ = scene_cases(name, cam, P4, 10, seed=7)
        err = []
        for t, q in zip(T, Q, strict=True):
            img = ren.render(t, q)
            e = silhouette_centre(cam, P4, t, q)
            for d in (det.detect(img), det.detect(img, predicted_uv=e + 2.0)):
                assert d.found, d.reason
                err.append(np.hypot(*(d.uv - e)))
        assert max(err) < limit, (name, max(err))


def test_the_counting_median_is_numpys_median():
    from ballplate.vision.detect import _median_small

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 251, 252, 4800):
        grey = rng.integers(0, 256, n).astype(float)  # whole grey levels: counted
        assert _median_small(grey, n) == np.median(grey)
        assert _median_small(np.r_[grey, 99.0], n) == np.median(grey)  # only the first n
        frac = grey + 0.5  # not whole levels: numpy's median
        assert _median_small(frac, n) == np.median(frac)


def test_the_grey_ball_map_is_its_numpy_reference():
    """The ball map of a window whose ball and plate are both grey-ish (no chromatic
    plane), 3 channels and 1: ``clip(floor(100 + 100 (x - bg) . d / |d|^2 + 0.5))``,
    bg the median of the window's border, d the median of its centre box minus bg
    (numpy's medians and sums, channel by channel in order), bit for bit; on tracked
    windows of four scenes and on the same windows' first channel."""
    from ballplate.vision.detect import _ball_map

    def reference(px):
        h, w, nch = px.shape
        border = np.concatenate([px[0], px[-1], px[1:-1, 0], px[1:-1, -1]]).astype(float)
        bg = np.median(border, axis=0)
        rc = max(min(h, w) // 8, 1)
        box = px[h // 2 - rc:h // 2 + rc + 1, w // 2 - rc:w // 2 + rc + 1].reshape(-1, nch)
        d = np.median(box.astype(float), axis=0) - bg
        dd = 0.0
        for ch in range(nch):
            dd += d[ch] ** 2
        x = np.zeros((h, w))
        for ch in range(nch):
            x = x + (px[:, :, ch] - bg[ch]) * d[ch]
        return np.clip(np.floor(100.0 + x * (100.0 / dd) + 0.5), 0, 255).astype(np.uint8)

    n_windows = 0
    for name in ("dark_on_light", "shadow", "white_on_dark", "low_light"):
        cam, frames = _frames(name, 5, seed=6)
        for img, e in frames:
            x0, y0 = (int(round(c)) - 32 for c in e + 1.0)
            patch = np.ascontiguousarray(img[y0:y0 + 64, x0:x0 + 64])
            for px in (patch, np.ascontiguousarray(patch[:, :, :1])):
                out = np.empty(px.shape[:2], np.uint8)
                _ball_map(px, out, 25.0**2)
                ref = reference(px)
                assert (ref > 150).sum() > 500  # the ball is in the map
                np.testing.assert_array_equal(out, ref)
                n_windows += 1
    assert n_windows == 40


def test_the_compiled_otsu_and_moments_are_opencvs():
    """The window's compiled Otsu level and contour moments are OpenCV's, bit for bit."""
    from ballplate.vision.detect import _contour_moments, _otsu

    rng = np.random.default_rng(7)
    n_contours = 0
    for k in range(300):
        h, w = (int(x) for x in rng.integers(8, 80, 2))
        if k % 3 == 0:  # noise: many ragged contours
            img = rng.integers(0, 256, (h, w), dtype=np.uint8)
        else:  # an anti-aliased disc in noise
            img = np.full((h, w), int(rng.integers(60, 120)), np.uint8)
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                       int(rng.integers(2, 30)), int(rng.integers(130, 255)), -1, cv2.LINE_AA)
            img = np.clip(img + rng.normal(0, rng.uniform(0, 10), img.shape), 0, 255)
            img = img.astype(np.uint8)
        level, binary = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        assert _otsu(np.bincount(img.ravel(), minlength=256), h * w) == level
        for c in cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)[0]:
            m = cv2.moments(c)
            assert _contour_moments(c) == (m["m00"], m["m10"], m["m01"], m["mu20"],
                                           m["mu11"], m["mu02"])
            n_contours += 1
    assert n_contours > 1000


def _count_blob_calls(det):
    """Wrap ``det._blob`` (the general path) so that each call is counted: returns the
    original method and the list that grows by one per call."""
    general_blob, calls = det._blob, []

    def counted_blob(*a, **k):
        calls.append(1)
        return general_blob(*a, **k)

    det._blob = counted_blob
    return general_blob, calls


@pytest.mark.parametrize("name", ["orange_on_grey", "white_on_dark", "dark_on_light", "shadow",
                                  "white_on_grey", "border"])
def test_the_compiled_window_path_gives_the_general_paths_answer(name):
    """A tracked colour window: the compiled path (map, Otsu, outline, the clean outline's
    fit and shaded-disc test and fit, or the fit of an outline cut by the sensor's edge)
    is taken and gives what the general path (``_blob`` on the ball map) gives, bit for
    bit."""
    from ballplate.vision.detect import _ball_map_otsu

    cam, frames = _frames(name, 12, seed=4)
    det = _learnt_detector(name, cam)
    general_blob, calls = _count_blob_calls(det)
    taken = 0
    for img, e in frames:
        x0, y0 = (max(int(round(c)) - det.window // 2, 0) for c in e + 1.5)
        patch = img[y0:y0 + det.window, x0:x0 + det.window]
        n0 = len(calls)
        fast = det._mapped(patch, x0, y0, 0, 0, (0, 0, cam.width, cam.height))
        taken += len(calls) == n0
        bm = np.empty(patch.shape[:2], np.uint8)
        contrast, level, nfg, sfg = _ball_map_otsu(patch, bm, det.min_contrast**2)
        t, ref_binary = cv2.threshold(bm, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        assert level == t
        assert nfg == cv2.countNonZero(ref_binary)
        assert sfg == int(bm[ref_binary > 0].astype(np.int64).sum())
        general = general_blob(bm, x0, y0, 0, 0, (0, 0, cam.width, cam.height),
                               contrast=contrast)
        assert fast == general
        assert fast.found and np.hypot(*(fast.uv - e)) < 0.3
        assert fast.partial or name != "border"  # the border's ball is cut
    assert taken >= len(frames) - 2  # the usual case; a marker or the plate edge may touch it


def _same_detection(a, b):
    """Two detections field for field, NaN equal to NaN."""
    return (a.found, a.reason, a.partial) == (b.found, b.reason, b.partial) and all(
        x == y or (math.isnan(x) and math.isnan(y))
        for x, y in ((a.u, b.u), (a.v, b.v), (a.radius_px, b.radius_px),
                     (a.size_ratio, b.size_ratio)))


def test_the_compiled_window_path_settles_a_marker_touching_the_ball():
    """Dark on light, tracked windows from guesses up to 3 px off: where a calibration
    marker touches the ball (the map's outline is not round) the compiled path fits a
    circle to the whole outline, and where the merged blob reaches the window's edge it
    answers "blob cut by the window edge" at the outline's centroid; both are what the
    general path (``_blob`` on the map) gives, bit for bit, and ``_blob`` is never
    called."""
    from ballplate.vision.detect import _ball_map_otsu

    name = "dark_on_light"
    cam, frames = _frames(name, 80, seed=3)
    det = _learnt_detector(name, cam)
    general_blob, calls = _count_blob_calls(det)
    rng = np.random.default_rng(0)
    sensor = (0, 0, cam.width, cam.height)
    kinds = {"round": 0, "not round": 0, "cut": 0}
    for img, e in frames:
        x0, y0 = (max(int(round(c)) - det.window // 2, 0) for c in e + rng.uniform(-3, 3, 2))
        patch = img[y0:y0 + det.window, x0:x0 + det.window]
        fast = det._mapped(patch, x0, y0, 0, 0, sensor)
        bm = np.empty(patch.shape[:2], np.uint8)
        contrast = _ball_map_otsu(patch, bm, det.min_contrast**2)[0]
        general = general_blob(bm, x0, y0, 0, 0, sensor, contrast=contrast)
        assert _same_detection(fast, general), (fast, general)
        if fast.found:
            kinds["not round" if fast.partial else "round"] += 1
            assert np.hypot(*(fast.uv - e)) < 0.3
        else:
            assert fast.reason == "blob cut by the window edge"
            kinds["cut"] += 1
    assert not calls
    assert kinds["not round"] >= 3 and kinds["cut"] >= 2, kinds


def test_the_one_pixel_ring_test_is_hypots():
    """``_within_1px`` (squared distances, hypot only near either bound) is the compiled
    ``abs(math.hypot(dx, dy) - r) < 1`` on every point: random ones, and ones put
    within a few ulps of the ring's bounds, for radii from 0.5 to 40 px."""
    from ballplate.vision.detect import _within_1px

    @numba.njit
    def plain(dx, dy, r):  # libm's hypot, as the compiled code had it (Python's may
        return abs(math.hypot(dx, dy) - r) < 1.0  # differ by an ulp)

    rng = np.random.default_rng(7)
    n_in = n = 0
    for r in np.r_[0.5, 1.0, 1.0005, rng.uniform(1.5, 40.0, 30)]:
        ang = rng.uniform(0, 2 * np.pi, 400)
        dist = np.r_[rng.uniform(0, r + 3, 200), r - 1 + rng.normal(0, 1e-14, 100),
                     r + 1 + rng.normal(0, 1e-14, 100)]
        for a, d in zip(ang, dist, strict=True):
            dx, dy = d * math.cos(a), d * math.sin(a)
            want = plain(dx, dy, r)
            assert _within_1px(dx, dy, r) == want, (dx, dy, r)
            n_in += want
            n += 1
    assert 0.2 * n < n_in < 0.8 * n


def test_the_compiled_partial_fit_draws_the_general_paths_triples():
    """The compiled window path's RANSAC triples (one table row per outline length) are
    the general path's, drawn from ``default_rng(0)`` for that length."""
    from ballplate.vision.detect import _RANSAC_ROWS, _ransac_idx, _ransac_table

    tab = _ransac_table()
    assert tab.shape == (_RANSAC_ROWS, 64, 3)
    for n in (12, 13, 120, 377, _RANSAC_ROWS - 1):
        np.testing.assert_array_equal(tab[n], _ransac_idx(n))


def test_the_compiled_outline_is_opencvs():
    """The compiled window path's outline (8-connected blobs, the largest traced) is the
    one ``cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_NONE)`` and ``max(...,
    key=cv2.contourArea)`` give, the same points in the same order, whenever it says
    the choice is certain; and it is certain for a ball with specks, markers and
    holes around it."""
    from ballplate.vision.detect import _largest_outline

    rng = np.random.default_rng(11)
    certain = n_ball = 0
    for k in range(1500):
        h, w = (int(x) for x in rng.integers(3, 70, 2))
        if k % 3 == 0:  # noise: many ragged blobs, blobs in holes, ties
            img = (rng.random((h, w)) < rng.uniform(0.1, 0.9)).astype(np.uint8) * 255
        else:  # a ball, some other discs and rings, specks
            img = np.zeros((h, w), np.uint8)
            cv2.circle(img, (w // 2, h // 2), int(rng.integers(1, max(min(h, w) // 2, 2))),
                       255, -1)
            for _ in range(int(rng.integers(0, 4))):
                cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                           int(rng.integers(0, 12)), int(rng.choice([0, 255])),
                           int(rng.choice([-1, 1, 2])))
            speck = rng.random((h, w)) < rng.uniform(0, 0.03)
            img[speck] = 255 - img[speck]
        cs, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if k % 2:  # the binary image as a level's: a grey image above and below it
            level = int(rng.integers(40, 200))
            grey = np.where(img > 0, rng.integers(level + 1, 256, img.shape),
                            rng.integers(0, level + 1, img.shape)).astype(np.uint8)
            cnt, n = _largest_outline(grey, level)
        else:
            cnt, n = _largest_outline(img, 0)
        if n == 0:
            continue
        certain += 1
        n_ball += k % 3 != 0
        ref = max(cs, key=cv2.contourArea) if len(cs) > 1 else cs[0]
        np.testing.assert_array_equal(cnt, ref)
    assert certain > 900 and n_ball > 800
    # a blob in another's hole (skipped by RETR_EXTERNAL) is never taken for the outline
    ring = np.zeros((40, 40), np.uint8)
    cv2.circle(ring, (20, 20), 17, 255, 1)
    cv2.circle(ring, (20, 20), 12, 255, -1)
    assert _largest_outline(ring, 0)[1] == 0


def test_the_compiled_subsample_and_blobs_are_opencvs():
    """The full-frame search's sub-sampled copy is cv2.resize's (INTER_LINEAR at an even
    integer factor), its blobs cv2.connectedComponentsWithStats' (same order, areas and
    centroids) and their colours cv2.mean's, bit for bit."""
    from ballplate.vision.detect import _colour_blobs, _distance_map, _subsample

    rng = np.random.default_rng(3)
    for s in (4, 8):
        for shape in ((480, 640, 3), (96, 64, 1)):
            img = rng.integers(0, 256, shape, dtype=np.uint8)
            out = np.empty((shape[0] // s, shape[1] // s, shape[2]), np.uint8)
            _subsample(img, s, out)
            ref = cv2.resize(img, (shape[1] // s, shape[0] // s), interpolation=cv2.INTER_LINEAR)
            np.testing.assert_array_equal(out, ref.reshape(out.shape))
    n_blobs = 0
    for k in range(300):
        h, w = (int(x) for x in rng.integers(2, 90, 2))
        lab = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        if k % 2:  # discs of random colours on a plain ground
            lab[:] = 128
            for _ in range(int(rng.integers(1, 8))):
                cv2.circle(lab, (int(rng.integers(0, w)), int(rng.integers(0, h))),
                           int(rng.integers(0, 12)), [int(x) for x in rng.integers(0, 256, 3)], -1)
        ball, model = rng.uniform(0, 255, 3), bool(k % 3)
        dist = np.empty((h, w), np.uint8)
        dmax = _distance_map(lab, ball, model, dist, 60.0**2)
        _, binary = cv2.threshold(dist, 25.0, 255, cv2.THRESH_BINARY)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
        d2, areas, cc, cols = _colour_blobs(lab, ball, model, 60.0**2, 25)
        assert d2 == dmax
        np.testing.assert_array_equal(areas, stats[1:, cv2.CC_STAT_AREA].astype(float))
        np.testing.assert_array_equal(cc, cents[1:])
        for i in range(1, n):
            assert tuple(cols[i - 1]) == cv2.mean(lab, (labels == i).astype(np.uint8))[:3]
        n_blobs += n - 1
    assert n_blobs > 2000


@numba.njit
def _shaded_disc_reference(patch, cx, cy, r, Wh, reach):  # pragma: no cover - compiled
    """The shaded-disc fit written plainly (divisions, the dense Jacobian accumulation,
    every pixel of the window tested for the stage's set: the disc at stride 2, then
    the rim band ``rho >= r - 2`` and its inside at stride 2, from the first step
    under 0.5 px; the starting levels from
    the stride-2 grid; the scale from the residuals by numpy; converged at a step under
    0.03 px), the reference of ``detect._shaded_disc``."""
    h, w = patch.shape
    th = np.zeros(8)
    th[0], th[1], th[2] = cx, cy, r
    i0 = max(int(cy - r - reach - 2), 0)
    i1 = min(int(cy + r + reach + 3), h)
    j0 = max(int(cx - r - reach - 2), 0)
    j1 = min(int(cx + r + reach + 3), w)
    sb, nb, si, ni = 0.0, 0.0, 0.0, 0.0
    for i in range(h):  # the starting levels: the whole window's stride-2 grid (the box's)
        for j in range(w):
            if (i - i0) % 2 or (j - j0) % 2:
                continue
            rho = math.hypot(j - cx, i - cy)
            if r + 1.5 < rho < r + reach:
                sb += patch[i, j]
                nb += 1.0
            elif rho < r - 1.5:
                si += patch[i, j]
                ni += 1.0
    th[3] = sb / max(nb, 1.0)
    th[4] = si / max(ni, 1.0)
    JTJ = np.zeros((8, 8))
    JTr = np.zeros(8)
    J = np.zeros(8)
    res_abs = np.empty((i1 - i0) * (j1 - j0))
    sig = 1e9
    converged = False
    stride = 2
    for it in range(30):
        JTJ[:, :] = 0.0
        JTr[:] = 0.0
        cx, cy, r, bg, amb, gx, gy, gz = th[0], th[1], th[2], th[3], th[4], th[5], th[6], th[7]
        n = 0
        for i in range(i0, i1, stride):
            for j in range(j0, j1, stride):
                dx, dy = j - cx, i - cy
                qx = Wh[0, 0] * dx + Wh[0, 1] * dy
                qy = Wh[1, 0] * dx + Wh[1, 1] * dy
                rho = math.sqrt(qx * qx + qy * qy)
                if rho >= r + reach:
                    continue
                wsub = stride * stride
                if stride == 1 and rho < r - 2.0:  # inside the rim band: 1 in 4, weight 4
                    if (i - i0) % 2 or (j - j0) % 2:
                        continue
                    wsub = 4
                al = r + 0.5 - rho
                ramp = 1.0
                if al <= 0.0:
                    al, ramp = 0.0, 0.0
                elif al >= 1.0:
                    al, ramp = 1.0, 0.0
                ux, uy = (qx / rho, qy / rho) if rho > 0.0 else (0.0, 0.0)
                if rho < r:
                    nx, ny = qx / r, qy / r
                    nz = math.sqrt(1.0 - rho * rho / (r * r))
                else:
                    nx, ny, nz = ux, uy, 0.0
                lam = gx * nx + gy * ny + gz * nz
                act = 1.0 if lam >= 0.0 else 0.0
                s = amb + act * lam
                res = patch[i, j] - (bg + al * (s - bg))
                res_abs[n] = abs(res)
                n += 1
                z = res / (4.685 * sig)
                if z * z >= 1.0:
                    continue
                wt = (1.0 - z * z) ** 2 * wsub
                drx = -(Wh[0, 0] * ux + Wh[1, 0] * uy)
                dry = -(Wh[0, 1] * ux + Wh[1, 1] * uy)
                dlx, dly, dlr = 0.0, 0.0, 0.0
                if act > 0.0 and rho < r:
                    inz = 1.0 / max(nz, 0.15)
                    k = gz * rho / (r * r) * inz
                    dlx = -(gx * Wh[0, 0] + gy * Wh[1, 0]) / r - k * drx
                    dly = -(gx * Wh[0, 1] + gy * Wh[1, 1]) / r - k * dry
                    dlr = -(gx * qx + gy * qy) / (r * r) + k * rho / r
                J[0] = -(s - bg) * ramp * drx + al * dlx
                J[1] = -(s - bg) * ramp * dry + al * dly
                J[2] = (s - bg) * ramp + al * dlr
                J[3] = 1.0 - al
                J[4] = al
                J[5] = al * act * nx
                J[6] = al * act * ny
                J[7] = al * act * nz
                for a in range(8):
                    JTr[a] += wt * J[a] * res
                    for b in range(a, 8):
                        JTJ[a, b] += wt * J[a] * J[b]
        if n < 30:
            return th, False
        for a in range(8):
            for b in range(a):
                JTJ[a, b] = JTJ[b, a]
            JTJ[a, a] += 1e-6 * (1.0 + JTJ[a, a])
        res_n = res_abs[:n]
        low = res_n[res_n < 3.0 * sig]
        sig = max(1.2533 * (low.mean() if low.size else 0.0), 0.5)
        step = np.linalg.solve(JTJ, JTr)
        big = max(abs(step[0]), abs(step[1]), abs(step[2]))
        if big > 1.0:
            step *= 1.0 / big
        th += step
        if stride == 2 and big < 0.5:
            stride = 1
        elif it > 0 and big < 0.03:
            converged = True
            break
    return th, converged


def test_the_shaded_disc_fit_is_its_reference():
    """The shaded-disc fit (reciprocals instead of divisions, the normal equations by
    BLAS from the weighted Jacobian rows, the plate's and an unlit inside's entries in
    scalars, the rim band's inside skipped a row at a time, the robust scale summed in
    the pass) gives the dense reference's
    answer to 1e-9 (px, map levels): on the windows the detector fits (white on grey,
    from the starts it gives), from guesses moved by up to 2 px, with and without a
    whitener."""
    from ballplate.vision import detect as D

    cam, frames = _frames("white_on_grey", 8, seed=4)
    det = _learnt_detector("white_on_grey", cam)
    det.track_fast = False  # the full window path (and its fit) on every window
    calls, fit, track = [], D._shaded_disc, D._track_window

    def recorded(*a):
        calls.append(a)
        return fit(*a)

    def general(*a):  # the compiled window path declines: the Python path records its fits
        return (1, *track(*a)[1:])

    D._shaded_disc, D._track_window = recorded, general
    try:
        for img, e in frames:
            assert det.detect(img, predicted_uv=e + 1.0).found
    finally:
        D._shaded_disc, D._track_window = fit, track
    assert len(calls) == len(frames)
    rng = np.random.default_rng(2)
    cases = []
    for patch, cx, cy, r, Wh, reach in calls:
        cases.append((patch, cx, cy, r, Wh, reach))
        du, dv, dr = rng.uniform(-2, 2, 3)
        cases.append((patch, cx + du, cy + dv, r + dr, np.eye(2), reach))
    for case in cases:
        th, ok = D._shaded_disc(*case)
        th_ref, ok_ref = _shaded_disc_reference(*case)
        assert ok == ok_ref
        np.testing.assert_allclose(th, th_ref, rtol=0, atol=1e-9)


def test_the_shaded_disc_fits_start_is_the_ball_behind_its_lit_part():
    """The fit's start (``_lit_start``) moves the lit part's centre by ``r - r_lit``
    against the lit part's brightness moment (numpy's sum, independently): on white on
    grey, where the lit part's centre is 1.8-2.7 px off the ball's, the start is
    within 0.7 px of it (and of the fit's answer), so the fit needs fewer passes."""
    from ballplate.vision import detect as D

    cam, frames = _frames("white_on_grey", 12, seed=4)
    det = _learnt_detector("white_on_grey", cam)
    det.track_fast = False  # the full window path (and its fit) on every window
    seen, shaded, track = [], det._shaded, D._track_window

    def recorded(fit, patch, gx0, gy0):
        seen.append((fit, patch, gx0, gy0))
        return shaded(fit, patch, gx0, gy0)

    det._shaded = recorded
    D._track_window = lambda *a: (1, *track(*a)[1:])  # the Python path: its fits recorded
    try:
        found = [det.detect(img, predicted_uv=e + 1.0) for img, e in frames]
    finally:
        D._track_window = track
    assert len(seen) == len(frames)
    for (fit, patch, gx0, gy0), (_, e), d in zip(seen, frames, found, strict=True):
        cx, cy, r_lit = fit.u - gx0, fit.v - gy0, fit.radius_px
        r = r_lit / fit.size_ratio
        sx, sy = D._lit_start(patch, cx, cy, r, r_lit)
        yy, xx = np.mgrid[0:patch.shape[0], 0:patch.shape[1]]
        inside = (xx - cx) ** 2 + (yy - cy) ** 2 < (r_lit - 1.5) ** 2
        level = patch[inside] - patch[inside].mean()
        m = np.array([np.sum(level * (xx[inside] - cx)), np.sum(level * (yy[inside] - cy))])
        np.testing.assert_allclose([sx, sy], [cx, cy] - (r - r_lit) * m / np.hypot(*m),
                                   atol=1e-9)
        true = e - (gx0, gy0)
        assert 1.8 < np.hypot(cx - true[0], cy - true[1]) < 2.7
        assert np.hypot(sx - true[0], sy - true[1]) < 0.7
        assert np.hypot(sx + gx0 - d.u, sy + gy0 - d.v) < 0.7
    flat = np.full((40, 40), 120, np.uint8)  # no moment: the start stays
    assert D._lit_start(flat, 20.0, 20.0, 12.0, 10.0) == (20.0, 20.0)
