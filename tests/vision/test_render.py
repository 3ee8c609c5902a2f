"""Synthetic frames: geometry of the ball and markers, ROI identity, noise, blur."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ballplate.errors import CameraModelError as CameraError
from ballplate.model.dynamics import plate_rotation
from ballplate.model.params import RigParams
from ballplate.vision.camera import Camera
from ballplate.vision.localize import ball_centre_world
from ballplate.vision.render import MARKERS_PLATE, Renderer, RenderStyle

FLAT = RenderStyle(ambient=1.0, diffuse=0.0)  # uniformly bright ball: intensity = coverage


@pytest.fixture(scope="module")
def ideal():
    return RigParams().ideal()


@pytest.fixture(scope="module")
def cam(ideal):
    return Camera.from_params(ideal)


def test_roi_is_pixel_identical_to_the_crop_of_the_full_frame():
    p = RigParams()  # noise on (sigma 2)
    cam = Camera.from_params(p)
    full = Renderer(cam, p, seed=7)
    part = Renderer(cam, p, seed=7)
    rng = np.random.default_rng(0)
    for _ in range(6):
        tilt = rng.uniform(-0.15, 0.15, 2)
        pos = rng.uniform(-0.1, 0.1, 2)
        vel = rng.uniform(-0.5, 0.5, 2)
        occ = (300.0, 200.0, 330.5, 260.25)
        kw = dict(ball_vel=vel, lighting=rng.uniform(0.7, 1.3), occluder=occ)
        x0, y0 = int(rng.integers(0, 560)), int(rng.integers(0, 400))
        a = full.render(tilt, pos, **kw)
        b = part.render(tilt, pos, roi=(x0, y0, 64, 80), **kw)
        assert b.shape == (80, 64) and b.dtype == np.uint8
        np.testing.assert_array_equal(b, a[y0 : y0 + 80, x0 : x0 + 64])


def test_same_seed_same_frames_other_seed_other_noise():
    p = RigParams()
    cam = Camera.from_params(p)
    f1 = [Renderer(cam, p, seed=3).render((0.0, 0.05), (0.01, 0.0)) for _ in range(2)]
    np.testing.assert_array_equal(f1[0], f1[1])
    f2 = Renderer(cam, p, seed=4).render((0.0, 0.05), (0.01, 0.0))
    assert np.any(f2 != f1[0])


def test_noise_has_the_configured_sigma(ideal, cam):
    sigma = 4.0
    p = replace(ideal, camera=replace(ideal.camera, noise_sigma=sigma))
    clean = Renderer(cam, ideal, seed=0).render((0.0, 0.0), None).astype(float)
    noisy = Renderer(cam, p, seed=1).render((0.0, 0.0), None).astype(float)
    d = (noisy - clean)[100:380, 200:440]  # plate area, far from 0 and 255
    assert abs(d.mean()) < 0.1
    # rounding both frames to grey levels adds ~2/12 to the variance
    assert d.std() == pytest.approx(np.sqrt(sigma**2 + 2 / 12), rel=0.05)


def test_ball_silhouette_is_the_projected_sphere(ideal, cam):
    """Noise-free, uniformly bright ball: the coverage (frame minus the ball-free
    frame, scaled) has the area and centre of the outline ellipse of the sphere."""
    ren = Renderer(cam, ideal, seed=0, style=FLAT)
    rng = np.random.default_rng(2)
    for _ in range(5):
        tilt = rng.uniform(-0.2, 0.2, 2)
        pos = rng.uniform(-0.1, 0.1, 2)
        B = ball_centre_world(ideal, tilt, pos)
        ctr, a, b, _ = cam.sphere_ellipse(B, ideal.ball.radius)
        bg = ren.render(tilt, None).astype(float)
        fr = ren.render(tilt, pos).astype(float)
        cov = (fr - bg) / (FLAT.ball_grey - bg)
        cov[np.abs(fr - bg) < 0.5] = 0.0
        area = cov.sum()
        assert area == pytest.approx(np.pi * a * b, rel=5e-3)
        yy, xx = np.mgrid[: cov.shape[0], : cov.shape[1]]
        c = np.array([(cov * xx).sum(), (cov * yy).sum()]) / area
        np.testing.assert_allclose(c, ctr, atol=0.03)  # rounding to grey levels


def test_markers_are_drawn_where_eq11_puts_them(ideal, cam):
    ren = Renderer(cam, ideal, seed=0)
    st = ren.style
    for tilt in [(0.0, 0.0), (0.19, 0.19), (-0.19, -0.19)]:
        fr = ren.render_markers(tilt).astype(float)
        exp = ren.marker_pixels(tilt)
        np.testing.assert_allclose(exp, cam.project(ren.marker_world(tilt)), atol=1e-9)
        for (u, v) in exp:
            x0, y0 = int(round(u)) - 15, int(round(v)) - 15
            patch = fr[y0 : y0 + 31, x0 : x0 + 31]
            level = np.median(patch)
            w = np.clip((level - patch) / (level - st.marker_grey * level / st.plate_grey), 0, 1)
            yy, xx = np.mgrid[:31, :31]
            c = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum() + (x0, y0)
            np.testing.assert_allclose(c, (u, v), atol=0.05)
    assert len(MARKERS_PLATE) == 9


def test_lighting_scales_every_grey_level(ideal, cam):
    ren = Renderer(cam, ideal, seed=0)
    a = ren.render((0.05, 0.0), (0.0, 0.02)).astype(float)
    b = ren.render((0.05, 0.0), (0.0, 0.02), lighting=0.7).astype(float)
    np.testing.assert_allclose(b, np.round(a * 0.7), atol=1.0)


def test_motion_blur_keeps_the_mass_and_smears_along_the_motion(ideal, cam):
    ren = Renderer(cam, ideal, seed=0, style=FLAT)
    tilt, pos = np.zeros(2), np.array([0.02, -0.01])
    bg = ren.render(tilt, None).astype(float)
    sharp = ren.render(tilt, pos).astype(float) - bg
    vel = np.array([1.0, 0.0])  # 1 m/s along plate x: 4 mm over the 4 ms exposure
    blur = ren.render(tilt, pos, ball_vel=vel).astype(float) - bg
    assert blur.sum() == pytest.approx(sharp.sum(), rel=1e-2)
    # direction of motion in the image
    ends = cam.project(ball_centre_world(ideal, tilt, np.stack([pos - vel * 0.002,
                                                               pos + vel * 0.002])))
    d = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    yy, xx = np.mgrid[: bg.shape[0], : bg.shape[1]]

    def spread(img):
        m = img.sum()
        c = np.array([(img * xx).sum(), (img * yy).sum()]) / m
        proj = (xx - c[0]) * d[0] + (yy - c[1]) * d[1]
        return c, (img * proj**2).sum() / m

    c0, s0 = spread(sharp)
    c1, s1 = spread(blur)
    np.testing.assert_allclose(c1, c0, atol=0.05)  # centred on mid-exposure
    L = np.linalg.norm(ends[1] - ends[0])
    assert s1 - s0 == pytest.approx(L**2 / 12, rel=0.15)  # a box of length L adds L^2/12


def test_roi_outside_the_sensor_is_refused(ideal, cam):
    with pytest.raises(ValueError, match="inside"):
        Renderer(cam, ideal).render((0, 0), None, roi=(600, 0, 64, 64))


def test_distorted_camera_is_refused(ideal):
    M = ideal.camera.matrix
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    with pytest.raises(CameraError, match="pinhole"):
        Renderer(Camera(M, K=K, dist=[0.1, 0, 0, 0]), ideal)


def test_blur_samples_on_their_own_boxes_give_the_pixels_of_the_union_box():
    """The kernel tests each motion-blur sample's outline only inside that sample's own
    box (1.5 px wider than its tangent box); the reference tests every sample on the
    union of the boxes.  The same pixels on full frames over the plate, tilts, fast
    balls (up to 3 m/s, 16 samples), lighting and occluders, and on ROIs of them."""
    p = RigParams()
    cam = Camera.from_params(p)
    rng = np.random.default_rng(5)
    fast, ref = Renderer(cam, p, seed=3), Renderer(cam, p, seed=3)
    ref._sample_boxes = False
    blurred = 0
    for k in range(40):
        tilt = rng.uniform(-0.15, 0.15, 2)
        pos = rng.uniform(-0.14, 0.14, 2)
        vel = rng.uniform(-1.0, 1.0, 2) * (0.0, 0.3, 1.0, 3.0)[k % 4]
        kw = {"ball_vel": vel, "lighting": float(rng.uniform(0.7, 1.3))}
        if k % 5 == 0:
            u0, v0 = rng.uniform(100, 400, 2)
            kw["occluder"] = (u0, v0, u0 + 80.5, v0 + 60.25)
        a, b = fast.render(tilt, pos, **kw), ref.render(tilt, pos, **kw)
        assert np.array_equal(a, b)
        blurred += len(fast._ball_positions(np.eye(3), pos, vel)) > 1
        uv = cam.project(ball_centre_world(p, tilt, pos))
        roi = (int(np.clip(uv[0] - 36, 0, 568)), int(np.clip(uv[1] - 36, 0, 408)), 72, 72)
        patch, whole = Renderer(cam, p, seed=9).render(tilt, pos, roi=roi, **kw), \
            Renderer(cam, p, seed=9).render(tilt, pos, **kw)
        assert np.array_equal(patch, whole[roi[1]:roi[1] + 72, roi[0]:roi[0] + 72])
    assert blurred >= 25  # most frames are blurred


def test_compiled_frame_geometry_equals_the_numpy_geometry():
    """_frame_geometry (one compiled call per frame) against the renderer's numpy steps:
    the plate homography, the blur samples' world centres (their number the same), the
    plate shading, to round-off; and the same pixels from a renderer using the numpy
    geometry, blurred and not, with and without a ball."""
    from ballplate.model.dynamics import plate_rotation
    from ballplate.vision.render import _frame_geometry

    p = RigParams()
    cam = Camera.from_params(p)
    ren = Renderer(cam, p, seed=4)
    ref = Renderer(cam, p, seed=4)
    ref._compiled_geometry = False
    rng = np.random.default_rng(6)
    st = ren.style
    for k in range(60):
        tilt = rng.uniform(-0.15, 0.15, 2)
        pos = rng.uniform(-0.14, 0.14, 2)
        vel = rng.uniform(-1.0, 1.0, 2) * (0.0, 0.1, 0.5, 3.0)[k % 4]
        R = plate_rotation(tilt)
        Hinv, *_, centres, ls = _frame_geometry(
            cam.M, tilt[0], tilt[1], True, pos[0], pos[1], vel[0], vel[1],
            p.camera.exposure, p.ball.radius, p.plate.surface_offset, 16, ren._markers_h,
            st.marker_radius, ren._light, st.ambient, st.diffuse)
        want_hinv = np.linalg.inv(ren._homography(R))
        assert np.abs(Hinv / Hinv[2, 2] - want_hinv / want_hinv[2, 2]).max() <= 1e-12 * np.abs(
            want_hinv / want_hinv[2, 2]).max()
        want = ren._ball_positions(R, pos, vel)
        assert centres.shape == want.shape
        assert np.abs(centres - want).max() <= 1e-15
        want_ls = (st.ambient + st.diffuse * max(float(R[:, 2] @ ren._light), 0.0)) / (
            st.ambient + st.diffuse * ren._light[2])
        assert abs(ls - want_ls) <= 1e-15
        ball = None if k % 10 == 9 else pos
        assert np.array_equal(ren.render(tilt, ball, ball_vel=vel),
                              ref.render(tilt, ball, ball_vel=vel))


def test_pixels_inside_the_plate_edge_skip_their_division_and_stay_the_same():
    """Pixels a pixel's worth inside the plate's edge are drawn as the plate's full grey
    without their plate coordinates (the edge ramp is exactly 1 there); the reference
    computes every pixel's.  The same pixels on full frames and on windows, over tilts,
    moved cameras (the plate's image at odd angles, partly out of view), balls, blur,
    lighting and occluders."""
    from ballplate.model.dynamics import plate_rotation
    from ballplate.vision.drift import DriftWatch

    p = RigParams()
    base = Camera.from_params(p)
    rng = np.random.default_rng(11)
    for k in range(80):
        cam = base if k % 4 else base.moved(plate_rotation(rng.uniform(-0.12, 0.12, 2)),
                                            rng.uniform(-0.06, 0.06, 3))
        fast, ref = Renderer(cam, p, seed=k), Renderer(cam, p, seed=k)
        ref._inner_plate = False
        tilt = rng.uniform(-0.2, 0.2, 2)
        pos = None if k % 9 == 4 else rng.uniform(-0.14, 0.14, 2)
        kw = {"ball_vel": rng.uniform(-1.0, 1.0, 2) * (0.0, 0.5, 3.0)[k % 3],
              "lighting": float(rng.uniform(0.7, 1.3))}
        if k % 5 == 0:
            u0, v0 = rng.uniform(0, 500, 2)
            kw["occluder"] = (u0, v0, u0 + 80.5, v0 + 60.25)
        if k % 2:
            assert np.array_equal(fast.render(tilt, pos, **kw), ref.render(tilt, pos, **kw))
        else:
            rois = DriftWatch(p).windows(cam, tilt) + [(int(rng.integers(0, 560)),
                                                         int(rng.integers(0, 400)), 72, 72)]
            for a, b in zip(fast.render_windows(tilt, pos, rois=rois, **kw),
                            ref.render_windows(tilt, pos, rois=rois, **kw), strict=True):
                assert np.array_equal(a, b)


def test_noise_offsets_drawn_in_blocks_give_the_frames_drawn_one_by_one():
    """The grey renderer draws 256 frames' noise offsets at once; the reference draws each
    frame's (``_offset_block = 1``, the stream of one ``integers(0, 64, size=2)`` a frame).
    The same frames over 600 of them (three blocks), and the generator at the same state
    after a whole block."""
    p = RigParams()
    cam = Camera.from_params(p)
    fast, ref = Renderer(cam, p, seed=7), Renderer(cam, p, seed=7)
    ref._offset_block = 1
    rng = np.random.default_rng(2)
    for k in range(600):
        tilt, pos = rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.1, 0.1, 2)
        roi = (int(rng.integers(0, 600)), int(rng.integers(0, 440)), 40, 40)
        assert np.array_equal(fast.render(tilt, pos, roi=roi), ref.render(tilt, pos, roi=roi))
        if k == 511:
            assert fast.rng.random() == ref.rng.random()
    # a generator assigned to rng (as the gym's pixel observations do, one a frame) starts
    # afresh: the frame is the one drawn with that generator's first offsets
    for seed in (3, 4, 3):
        fast.rng, ref.rng = np.random.default_rng(seed), np.random.default_rng(seed)
        assert np.array_equal(fast.render((0.0, 0.0), (0.01, 0.0), roi=(300, 220, 40, 40)),
                              ref.render((0.0, 0.0), (0.01, 0.0), roi=(300, 220, 40, 40)))


def test_a_painter_draws_its_frame_later_whatever_came_since():
    """``Renderer.painter`` holds one frame: patches drawn after other frames and after a
    ``set_camera`` are still that frame's (the crops of its full frame, drawn by a
    renderer of the same seed); the frames after it are those of a renderer that drew
    no patches of it later."""
    p = RigParams()
    cam = Camera.from_params(p)
    a, b = Renderer(cam, p, seed=9), Renderer(cam, p, seed=9)
    tilt, pos, kw = (0.02, -0.01), (0.03, 0.04), {"ball_vel": (0.2, -0.1), "lighting": 0.9}
    paint = a.painter(tilt, pos, **kw)
    full = b.render(tilt, pos, **kw)
    first, = paint([(250, 180, 90, 70)])
    nxt = a.render((0.0, 0.01), (0.0, 0.0))
    a.set_camera(cam.moved(plate_rotation(np.array([0.0, 0.02]))))  # a knocked camera
    later = paint([(0, 0, 640, 480), (600, 440, 40, 40)])
    assert np.array_equal(first, full[180:250, 250:340])
    assert np.array_equal(later[0], full) and np.array_equal(later[1], full[440:, 600:])
    assert np.array_equal(nxt, b.render((0.0, 0.01), (0.0, 0.0)))
    with pytest.raises(ValueError, match="inside the 640x480 sensor"):
        paint([(630, 0, 20, 20)])


def test_a_painter_draws_patches_in_place_as_pasted_patches():
    """``paint.into(canvas, rois)`` (one compiled call) leaves on the canvas the pixels of
    ``paint(rois)`` pasted at their places (overlapping ones, one over the ball, a corner,
    the edge of the sensor), and nothing else of the canvas changes."""
    p = RigParams()
    cam = Camera.from_params(p)
    paint = Renderer(cam, p, seed=3).painter((0.015, -0.02), (0.04, -0.03),
                                              ball_vel=(0.3, 0.1), lighting=1.1)
    rois = [(0, 0, 81, 81), (300, 250, 97, 97), (340, 280, 60, 50), (559, 399, 81, 81),
            (360, 300, 1, 1)]
    rng = np.random.default_rng(0)
    canvas = rng.integers(0, 256, (cam.height, cam.width), dtype=np.uint8)
    want = canvas.copy()
    for (x0, y0, w, h), patch in zip(rois, paint(rois), strict=True):
        want[y0:y0 + h, x0:x0 + w] = patch
    assert paint.into(canvas, rois) is canvas
    assert np.array_equal(canvas, want)
    with pytest.raises(ValueError, match="inside the 640x480 sensor"):
        paint.into(canvas, [(630, 0, 20, 20)])
    with pytest.raises(ValueError, match=r"canvas must be uint8 \(480, 640\)"):
        paint.into(np.zeros((480, 640)), rois)


def test_a_patch_wholly_inside_the_plate_is_found_and_is_inside():
    """render._patch_inner (the kernel's whole-patch test): where it says a patch lies
    inside the square of half-side ``inner``, every pixel's plate coordinates (numpy,
    through the image-to-plate homography) do; the drift watch's search squares on the
    level plate are such patches (so the pixel test above runs the path), the sensor's
    corner is not."""
    from ballplate.vision.drift import DriftWatch
    from ballplate.vision.render import _patch_inner

    p = RigParams()
    base = Camera.from_params(p)
    rng = np.random.default_rng(5)
    hw = p.plate.half_width
    seen = 0
    for k in range(60):
        cam = base if k % 3 else base.moved(plate_rotation(rng.uniform(-0.1, 0.1, 2)),
                                            rng.uniform(-0.05, 0.05, 3))
        ren = Renderer(cam, p, seed=k)
        tilt = rng.uniform(-0.2, 0.2, 2) * (k % 2)
        Hinv = np.linalg.inv(ren.plate_homography(tilt))
        inner = float(rng.uniform(0.5, 1.0)) * hw
        rois = DriftWatch(p).windows(cam, tilt) + [
            (int(rng.integers(0, 560)), int(rng.integers(0, 400)), int(rng.integers(1, 80)),
             int(rng.integers(1, 80))) for _ in range(10)]
        for x0, y0, w, h in rois:
            if not _patch_inner(Hinv, x0, y0, w, h, inner):
                continue
            seen += 1
            u, v = np.meshgrid(np.arange(x0, x0 + w, dtype=float),
                               np.arange(y0, y0 + h, dtype=float))
            q = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]).T @ Hinv.T
            xy = q[:, :2] / q[:, 2:3]
            assert np.abs(xy).max() < inner
    assert seen > 100
    assert not _patch_inner(np.linalg.inv(Renderer(base, p).plate_homography((0.0, 0.0))),
                            0, 0, 20, 20, hw)
    assert not _patch_inner(np.eye(3), 0, 0, 5, 5, 0.0)  # inner <= 0: the reference
