"""Ball and marker detection on rendered frames with known sub-pixel centres."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from ballplate.model.params import RigParams
from ballplate.vision.camera import Camera
from ballplate.vision.detect import BallDetector, Detection, detect_markers
from ballplate.vision.localize import ball_centre_world, locate_ball
from ballplate.vision.render import Renderer


def rig(sigma: float) -> RigParams:
    p = RigParams()
    return replace(p, camera=replace(p.camera, noise_sigma=sigma))


@pytest.fixture(scope="module")
def cam():
    return Camera.from_params(RigParams())


@pytest.fixture(scope="module")
def detector(cam):
    return BallDetector(cam, RigParams())


def truth(cam, p, tilt, pos):
    """Exact centre of the ball's outline ellipse (what the detector should report)."""
    return cam.sphere_image_centre(ball_centre_world(p, tilt, pos), p.ball.radius)


def cases(seed: int, n: int, extent: float = 0.1, margin: float = 30.0):
    """n random (tilt, position) pairs whose ball image lies wholly inside the frame."""
    rng = np.random.default_rng(seed)
    cam, p = Camera.from_params(RigParams()), RigParams()
    tilts, poss = [], []
    while len(tilts) < n:
        tilt, pos = rng.uniform(-0.17, 0.17, 2), rng.uniform(-extent, extent, 2)
        u, v = truth(cam, p, tilt, pos)
        if margin <= u <= 639 - margin and margin <= v <= 479 - margin:
            tilts.append(tilt)
            poss.append(pos)
    return np.array(tilts), np.array(poss)


def assert_partial_found(detector, frame, e, tol_px: float) -> None:
    """Full-frame and window detection both find the ball in partial (outline-fit)
    mode, within ``tol_px`` of the true outline centre ``e``."""
    for d in (detector.detect(frame), detector.detect(frame, predicted_uv=e)):
        assert d.found and d.partial
        assert np.linalg.norm(d.uv - e) < tol_px


def test_centre_accuracy_at_noise_sigma_4(cam, detector):
    p = rig(4.0)
    ren = Renderer(cam, p, seed=1)
    err_full, err_win = [], []
    rng = np.random.default_rng(9)
    for tilt, pos in zip(*cases(1, 40), strict=True):
        e = truth(cam, p, tilt, pos)
        fr = ren.render(tilt, pos)
        d_full = detector.detect(fr)
        d_win = detector.detect(fr, predicted_uv=e + rng.uniform(-4, 4, 2))
        assert d_full.found and d_win.found and not d_full.partial
        err_full.append(d_full.uv - e)
        err_win.append(d_win.uv - e)
    rms_full = np.sqrt(np.mean(np.sum(np.square(err_full), axis=1)))
    rms_win = np.sqrt(np.mean(np.sum(np.square(err_win), axis=1)))
    assert rms_full < 0.1 and rms_win < 0.1


def test_roi_patch_with_origin_gives_the_same_centre(cam, detector):
    p = rig(2.0)
    a, b = Renderer(cam, p, seed=5), Renderer(cam, p, seed=5)
    tilt, pos = np.array([0.05, -0.1]), np.array([0.03, 0.04])
    e = truth(cam, p, tilt, pos)
    full = a.render(tilt, pos)
    x0, y0 = int(round(e[0])) - 48, int(round(e[1])) - 48  # the window sits inside it
    patch = b.render(tilt, pos, roi=(x0, y0, 96, 96))
    d1 = detector.detect(full, predicted_uv=e, window=64)
    d2 = detector.detect(patch, predicted_uv=e, window=64, origin=(x0, y0),
                         sensor_shape=full.shape)
    assert d1.found and d2.found
    np.testing.assert_allclose(d2.uv, d1.uv, atol=1e-9)


@pytest.mark.parametrize("lighting", [0.7, 1.3])
def test_lighting_change_of_30_percent(cam, detector, lighting):
    p = rig(4.0)
    ren = Renderer(cam, p, seed=2)
    for tilt, pos in zip(*cases(2, 8), strict=True):
        d = detector.detect(ren.render(tilt, pos, lighting=lighting))
        assert d.found
        assert np.linalg.norm(d.uv - truth(cam, p, tilt, pos)) < 0.2


def test_noise_sigma_10(cam, detector):
    p = rig(10.0)
    ren = Renderer(cam, p, seed=3)
    errs = []
    for tilt, pos in zip(*cases(3, 15), strict=True):
        d = detector.detect(ren.render(tilt, pos))
        assert d.found
        errs.append(np.linalg.norm(d.uv - truth(cam, p, tilt, pos)))
    assert np.sqrt(np.mean(np.square(errs))) < 0.2


def test_partial_occlusion(cam, detector):
    p = rig(4.0)
    ren = Renderer(cam, p, seed=4)
    for k, (tilt, pos) in enumerate(zip(*cases(4, 8), strict=True)):
        e = truth(cam, p, tilt, pos)
        side = (-1) ** k
        # a dark bar hides ~35 % of the ball's width, from alternate sides
        if side > 0:
            occ = (e[0] + 7, e[1] - 40, e[0] + 60, e[1] + 40)
        else:
            occ = (e[0] - 60, e[1] - 40, e[0] - 7, e[1] + 40)
        assert_partial_found(detector, ren.render(tilt, pos, occluder=occ), e, 0.6)


def test_ball_cut_by_the_image_border(cam, detector):
    p = rig(4.0)
    ren = Renderer(cam, p, seed=5)
    # balls whose image centre is 8-12 px inside an edge: about a third of it is cut off
    targets = [(320.0, 470.0), (8.0, 240.0), (631.0, 200.0), (300.0, 10.0)]
    tilt = np.array([0.02, -0.03])
    for uv in targets:
        pos = locate_ball(cam, np.array(uv), tilt, p)
        e = truth(cam, p, tilt, pos)
        np.testing.assert_allclose(e, uv, atol=1e-6)
        assert_partial_found(detector, ren.render(tilt, pos), e, 1.0)


def test_not_found_cases_say_why(cam, detector):
    p = rig(4.0)
    ren = Renderer(cam, p, seed=6)
    empty = ren.render((0.0, 0.0), None)
    d = detector.detect(empty)
    assert not d.found and d.reason and np.isnan(d.u)
    assert not detector.detect(empty, predicted_uv=(320, 240)).found
    # off the image
    d = detector.detect(empty, predicted_uv=(-200, 900))
    assert not d.found and "outside" in d.reason
    # a small bright disc: wrong size
    img = empty.copy()
    cv2.circle(img, (330, 250), 7, 230, -1)
    d = detector.detect(img)
    assert not d.found and "radius" in d.reason
    # a bright square of the ball's area: wrong shape
    img = empty.copy()
    cv2.rectangle(img, (310, 230), (349, 269), 230, -1)
    for d in (detector.detect(img), detector.detect(img, predicted_uv=(330, 250))):
        assert not d.found and "round" in d.reason
    # a huge bright area
    img = empty.copy()
    cv2.circle(img, (330, 250), 60, 230, -1)
    assert not detector.detect(img).found
    # not an image
    d = detector.detect(np.zeros((10, 10), np.float32))
    assert not d.found and "uint8" in d.reason
    assert isinstance(d, Detection)


def test_explicit_radius_range(cam):
    det = BallDetector(radius_range_px=(30.0, 40.0))
    p = rig(2.0)
    fr = Renderer(cam, p, seed=0).render((0.0, 0.0), (0.0, 0.0))
    d = det.detect(fr)
    assert not d.found and "radius" in d.reason
    with pytest.raises(ValueError):
        BallDetector(radius_range_px=(5.0, 2.0))


def test_markers_are_found_to_a_few_hundredths_of_a_pixel(cam):
    p = rig(2.0)
    ren = Renderer(cam, p, seed=8)
    for tilt in [(0.0, 0.0), (0.19, 0.19), (-0.19, -0.19)]:
        exp = ren.marker_pixels(tilt)
        rng = np.random.default_rng(1)
        got = detect_markers(ren.render_markers(tilt), exp + rng.uniform(-5, 5, exp.shape))
        assert np.all(np.isfinite(got))
        assert np.abs(got - exp).max() < 0.08
    # far-off guesses find nothing rather than something wrong
    got = detect_markers(ren.render_markers((0.0, 0.0)), np.array([[20.0, 20.0]]))
    assert np.all(np.isnan(got))


def test_sensor_grids_are_shared_per_camera_model_with_the_same_values():
    import ballplate.vision.detect as detect_mod

    p = RigParams()
    cam = Camera.from_params(p)
    detect_mod._GRIDS.clear()
    first = BallDetector(cam, p)
    gu, gv, grid, shapes = first._grid()
    # a new detector of an equal camera (a new object, the same numbers) reuses them
    again = BallDetector(Camera(cam.M.copy(), cam.width, cam.height), p)
    assert again._grid()[2] is grid and again._whiten_grid is first._whiten_grid
    # ... and they are what a detector computes with no grids at hand
    detect_mod._GRIDS.clear()
    fresh = BallDetector(Camera(cam.M.copy(), cam.width, cam.height), p)
    for a, b in zip(fresh._grid(), (gu, gv, grid, shapes), strict=True):
        assert a is not b and np.array_equal(a, b, equal_nan=True)
    for a, b in zip(fresh._whiten_grid, first._whiten_grid, strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    # another camera, or another ball, has grids of its own
    moved = BallDetector(cam.moved(np.eye(3), shift=(0.0, 0.0, 0.05)), p)
    assert not np.allclose(moved._grid()[2], grid, equal_nan=True)
    big = replace(p, ball=replace(p.ball, radius=p.ball.radius * 1.5))
    assert np.nanmin(BallDetector(cam, big)._grid()[2] / grid) > 1.4
    assert len(detect_mod._GRIDS) == 3


def test_sensor_grids_are_read_back_from_disk_with_the_same_values(tmp_path, monkeypatch):
    """The grids are kept on disk (``ballplate.cache``): a new process (here, the process
    cache cleared) reads them back, the same values bit for bit as computed afresh with
    the disk cache off; another ball radius is an entry of its own."""
    import ballplate.vision.detect as detect_mod

    monkeypatch.setenv("BALLPLATE_CACHE_DIR", str(tmp_path))
    p = RigParams()
    cam = Camera.from_params(p)
    detect_mod._GRIDS.clear()
    first = BallDetector(cam, p)
    first._grid()
    assert len(list(tmp_path.glob("sensor_grids-*.json"))) == 1
    calls = []
    shape = BallDetector._expected_shape
    monkeypatch.setattr(BallDetector, "_expected_shape",
                        lambda self, uv: calls.append(uv) or shape(self, uv))
    detect_mod._GRIDS.clear()
    again = BallDetector(Camera(cam.M.copy(), cam.width, cam.height), p)
    again._grid()
    assert calls == []  # read back, not computed
    monkeypatch.setenv("BALLPLATE_CACHE", "off")
    detect_mod._GRIDS.clear()
    fresh = BallDetector(cam, p)
    fresh._grid()
    assert len(calls) == 33 * 25
    for a, b in zip((*again._grid(), *again._whiten_grid),
                    (*fresh._grid(), *fresh._whiten_grid), strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    monkeypatch.setenv("BALLPLATE_CACHE", "on")
    detect_mod._GRIDS.clear()
    big = replace(p, ball=replace(p.ball, radius=p.ball.radius * 1.5))
    BallDetector(cam, big)._grid()
    assert len(list(tmp_path.glob("sensor_grids-*.json"))) == 2
    detect_mod._GRIDS.clear()
