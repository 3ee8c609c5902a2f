"""The tracked window's fast path for a ball whose shaded rim is darker than the plate
(white on grey 185): edge points on rays from the prediction, a circle through them,
the shaded disc fitted on the rim band, one compiled call; the full window path
whenever that fit is poor."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ballplate.model.params import RigParams
from ballplate.vision import detect as D
from ballplate.vision.ballmodel import learn_ball_model
from ballplate.vision.detect import BallDetector
from ballplate.vision.render import Renderer
from ballplate.vision.scene import SCENES, scene_cases, silhouette_centre

P4 = replace(RigParams(), camera=replace(RigParams().camera, noise_sigma=4.0))


def _frames(scene, cam, n, seed, name="white_on_grey"):
    ren = Renderer(cam, P4, seed=seed, scene=scene)
    T, Q, V = scene_cases(name, cam, P4, n, seed=seed)
    return [(ren.render(t, q, ball_vel=v, t=0.02 * i), silhouette_centre(cam, P4, t, q))
            for i, (t, q, v) in enumerate(zip(T, Q, V, strict=True))]


def _detectors(scene, cam):
    """The detector after `vision setup` on 6 frames of white on grey, with and without
    the fast path."""
    shots = _frames(scene, cam, 6, seed=11)
    model, _ = learn_ball_model([f for f, _ in shots], BallDetector(cam, P4))
    return (BallDetector(cam, P4, model=model),
            BallDetector(cam, P4, model=model, track_fast=False))


class _Statuses:
    """Records the status of every :func:`detect._fast_track` call."""

    def __init__(self, monkeypatch):
        self.seen = []
        kernel = D._fast_track

        def recorded(*a):
            out = kernel(*a)
            self.seen.append(out[0])
            return out

        monkeypatch.setattr(D, "_fast_track", recorded)


def _same(a, b):
    return (a.found, a.reason, a.partial) == (b.found, b.reason, b.partial) and all(
        x == y or (math.isnan(x) and math.isnan(y))
        for x, y in ((a.u, b.u), (a.v, b.v), (a.radius_px, b.radius_px),
                     (a.size_ratio, b.size_ratio)))


def test_the_fast_path_agrees_with_the_full_path(monkeypatch):
    """Tracked windows of white on grey from guesses up to 3 px off: after the first
    window (the full path, whose shaded-disc answer makes the fast path's prior) the
    fast path answers (at most 2 of 40 windows go to the full path); its centres are
    within 0.15 px of the full path's and within 0.08 px RMS of the true silhouette
    centre (the full path: ~0.035)."""
    sc = SCENES["white_on_grey"]
    cam = sc.camera(P4)
    fast, full = _detectors(sc, cam)
    st = _Statuses(monkeypatch)
    rng = np.random.default_rng(0)
    err, gap = [], []
    for img, e in _frames(sc, cam, 40, seed=3):
        guess = e + rng.uniform(-3, 3, 2)
        a, b = fast.detect(img, predicted_uv=guess), full.detect(img, predicted_uv=guess)
        assert a.found and b.found, (a.reason, b.reason)
        assert not a.partial and abs(a.size_ratio - 1) < 0.05
        err.append(a.uv - e)
        gap.append(np.hypot(*(a.uv - b.uv)))
    assert len(st.seen) == 39  # every window but the first tried it
    assert st.seen.count(0) >= 37, st.seen
    assert max(gap) < 0.15, max(gap)
    assert math.sqrt(np.mean(np.sum(np.square(err), axis=1))) < 0.08


def test_the_fast_path_falls_back_to_the_full_path_on_a_poor_fit(monkeypatch):
    """Where the fast fit is poor the full window path answers, bit for bit as a
    detector without the fast path: a dark bar over a third of the ball (an occluder:
    the fit's outliers); the ball cut by the image border (the rays leave the image;
    the full path's partial fit); a white ball on a dark plate (its rim not darker
    than the plate: the prior is dropped).  A distractor disc of another colour under
    the ball's rim is not a poor fit: the fast path finds the ball there (within
    0.15 px; the full path's map may take the two for one region)."""
    sc = SCENES["white_on_grey"]
    cam = sc.camera(P4)
    fast, full = _detectors(sc, cam)
    st = _Statuses(monkeypatch)
    img, e = _frames(sc, cam, 1, seed=3)[0]
    assert fast.detect(img, predicted_uv=e + 1.0).found and fast._prior is not None
    prior = fast._prior.copy()
    # an occluder: a bar of the table's colour over the ball's left third
    occluded = img.copy()
    x0 = int(round(e[0] - 0.4 * 22))
    occluded[:, x0 - 30:x0] = (60, 70, 90)
    for du in (-2.0, 0.0, 2.0):
        fast._prior, fast._declined = prior, 0
        n0 = len(st.seen)
        a, b = (d.detect(occluded, predicted_uv=e + (du, 1.0)) for d in (fast, full))
        assert st.seen[n0:] == [5], st.seen[n0:]  # too many of the fit's pixels rejected
        assert _same(a, b), (a, b)
    # a distractor of radius 15 mm under the ball's rim (a third of the ball's radius)
    q = np.array([0.03, -0.02])
    rb = P4.ball.radius
    dist = replace(sc, distractor_xy=tuple(q + (rb + 0.015 - rb / 3) * np.array([0.6, 0.8])),
                   distractor_bgr=(40.0, 60.0, 150.0))
    img = Renderer(cam, P4, seed=7, scene=dist).render((0.0, 0.0), q)
    e = silhouette_centre(cam, P4, (0.0, 0.0), q)
    for du in (-2.0, 0.0, 2.0):
        fast._prior, fast._declined = prior, 0
        n0 = len(st.seen)
        a = fast.detect(img, predicted_uv=e + (du, 1.0))
        assert st.seen[n0:] == [0] and a.found and np.hypot(*(a.uv - e)) < 0.15
    # the ball cut by the image border (white on grey's colours, the border's places)
    for img, e in _frames(sc, cam, 4, seed=5, name="border"):
        fast._prior, fast._declined = prior, 0
        n0 = len(st.seen)
        a, b = (d.detect(img, predicted_uv=e + 1.0) for d in (fast, full))
        assert st.seen[n0:] == [1]  # a ray left the image
        assert _same(a, b) and a.found and a.partial
    # a white ball on a dark plate: the fast fit's rim is not darker than its plate
    wd = SCENES["white_on_dark"]
    img, e = _frames(wd, cam, 1, seed=2, name="white_on_dark")[0]
    fast._prior, fast._declined = prior, 0
    n0 = len(st.seen)
    a, b = (d.detect(img, predicted_uv=e + 1.0) for d in (fast, full))
    assert st.seen[n0:] and 0 not in st.seen[n0:]
    assert _same(a, b) and a.found
    assert fast._prior is None  # the full path did not need the shaded disc


def _shaded_sphere(h, w, c, R, light, plate=185.0, albedo=250.0, amb=0.7, diff=0.3,
                   ss=8):
    """An orthographic Lambert-shaded sphere of radius R px at centre c (px, pixel
    centres at integers) on a flat plate, each pixel the mean of ss x ss sub-pixel
    samples (exact coverage and shading to 1 / ss^2)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    yy, xx = np.mgrid[0:h, 0:w]
    X = xx[:, :, None, None] + o[None, None, None, :] - c[0]
    Y = yy[:, :, None, None] + o[None, None, :, None] - c[1]
    rho2 = (X * X + Y * Y) / (R * R)
    nz = np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
    lam = np.maximum(light[0] * X / R + light[1] * Y / R + light[2] * nz, 0.0)
    val = np.where(rho2 < 1.0, albedo * (amb + diff * lam), plate)
    return val.mean(axis=(2, 3))


def test_the_fast_path_finds_an_analytic_shaded_discs_centre(monkeypatch):
    """Independent reference: a Lambert-shaded sphere drawn analytically (sub-pixel
    coverage and shading, light from above and to one side: the rim 175 < the plate
    185), noise sigma 4 in each of 3 channels, with no camera model.  After the full
    path's first answer the fast path finds 30 more such discs at random sub-pixel
    centres from guesses up to 3 px off: centre error 0.12 px RMS at most (the full
    path: ~0.065 on these frames, the fast path ~0.095), none beyond 0.3 px, and a
    mean error (the model's bias) under 0.07 px a coordinate."""
    rng = np.random.default_rng(4)
    light = np.array([0.25, -0.15, 0.95])
    light /= np.linalg.norm(light)
    R = 20.0
    det = BallDetector(radius_range_px=(15.0, 26.0))
    st = _Statuses(monkeypatch)
    err = []
    for k in range(31):
        c = np.array([60.0, 55.0]) + rng.uniform(-0.5, 0.5, 2)
        grey = _shaded_sphere(110, 120, c, R, light)
        img = np.clip(grey[:, :, None] + rng.normal(0, 4, (110, 120, 3)), 0, 255)
        d = det.detect(img.astype(np.uint8), predicted_uv=c + rng.uniform(-3, 3, 2))
        assert d.found, d.reason
        if k > 0:
            err.append(d.uv - c)
    assert st.seen.count(0) >= 29, st.seen
    err = np.array(err)
    e = np.hypot(*err.T)
    assert e.max() < 0.3 and math.sqrt(np.mean(e**2)) < 0.12, (e.max(), e)
    assert np.abs(err.mean(axis=0)).max() < 0.07, err.mean(axis=0)


def test_the_ray_edges_and_their_circle_on_a_clean_disc():
    """The rays' edge points on a noise-free analytic disc lie within 0.6 px of its
    circle (a coarse edge: the crossing half-way from the plate to the limb, a third
    of the way for a dark limb, is ~0.3 px outside it, the limb's pixels holding some
    of the brighter inside), on the rays whose limb differs from the plate, and the
    circle through them (known radius, from a guess 4 px off) is within 0.35 px of
    the centre: a start for the fit.  A BGR frame and a grey one (the least limb
    contrast scales with the channels summed) give the same edges."""
    light = np.array([0.25, -0.15, 0.95])
    light /= np.linalg.norm(light)
    c, R = np.array([60.3, 54.8]), 20.0
    grey = np.round(_shaded_sphere(110, 120, c, R, light)).astype(np.uint8)
    guess = c + (3.0, -2.6)
    found = []
    for img in (np.repeat(grey[:, :, None], 3, axis=2), grey[:, :, None]):
        nch = img.shape[2]
        # the levels of the model (channel sums): plate, ambient rim, diffuse light
        th = np.array([0, 0, R, nch * 185.0, nch * 175.0, *(nch * 75.0 * light)])
        ex, ey = np.empty(D._FAST_RAYS), np.empty(D._FAST_RAYS)
        ne = D._ray_edges(img, guess[0], guess[1], th, D._FAST_RAYS, D._FAST_REACH, ex, ey)
        assert ne >= 8
        assert np.abs(np.hypot(ex[:ne] - c[0], ey[:ne] - c[1]) - R).max() < 0.6
        cx, cy, m = D._ray_centre(ex, ey, ne, guess[0], guess[1], R)
        assert m == ne and np.hypot(cx - c[0], cy - c[1]) < 0.35
        found.append(np.c_[ex[:ne], ey[:ne]])
    np.testing.assert_allclose(found[0], found[1], atol=1e-9)
