"""Vision benchmarks (issue 3): detection speed, centre accuracy, end-to-end accuracy.

Run: ``python bench/bench_vision.py``.  Prints a table
``what was measured | figure (median) | target``.  One core (thread counts
pinned to 1).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ballplate import units  # noqa: E402
from ballplate.model.params import RigParams  # noqa: E402
from ballplate.vision.calibrate import evaluation_grid, simulate_calibration  # noqa: E402
from ballplate.vision.camera import Camera  # noqa: E402
from ballplate.vision.detect import BallDetector  # noqa: E402
from ballplate.vision.localize import (  # noqa: E402
    ball_centre_world,
    locate_ball,
    locate_paper,
    world_to_plate,
)
from ballplate.vision.render import Renderer  # noqa: E402


def _per_call(fn, n: int, repeats: int = 7) -> float:
    """Median over ``repeats`` batches of the mean time per call, s."""
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return float(np.median(out))


def _frames(cam, p, n, seed):
    rng = np.random.default_rng(seed)
    ren = Renderer(cam, p, seed=seed)
    out = []
    while len(out) < n:
        tilt = rng.uniform(-0.17, 0.17, 2)
        pos = rng.uniform(-0.1, 0.1, 2)
        e = cam.sphere_image_centre(ball_centre_world(p, tilt, pos), p.ball.radius)
        if 30 <= e[0] <= 609 and 30 <= e[1] <= 449:
            out.append((ren.render(tilt, pos), e, tilt, pos))
    return out


def main() -> None:
    cv2.setNumThreads(1)
    rows: list[tuple[str, str, str]] = []
    p = RigParams()
    cam = Camera.from_params(p)
    det = BallDetector(cam, p)

    # ---- speed ----------------------------------------------------------------
    frames = _frames(cam, p, 20, seed=1)
    k = [0]

    def full():
        f = frames[k[0] % len(frames)]
        k[0] += 1
        det.detect(f[0])

    def window():
        f = frames[k[0] % len(frames)]
        k[0] += 1
        det.detect(f[0], predicted_uv=f[1] + 2.0, window=64)

    rows.append(("detection, full 640x480 frame", f"{_per_call(full, 200) * 1e3:.3f} ms",
                 "<= 0.5 ms"))
    rows.append(("detection, 64x64 window around a prediction",
                 f"{_per_call(window, 2000) * 1e3:.4f} ms", "<= 0.05 ms"))
    # colour (BGR) frames, orange ball on a grey plate: colour conversion included
    from ballplate.vision.scene import SCENES, scene_cases, silhouette_centre

    sc = SCENES["orange_on_grey"]
    cren = Renderer(cam, p, seed=1, scene=sc)
    T, Q, _ = scene_cases("orange_on_grey", cam, p, 20, seed=3)
    cframes = [(cren.render(t, q), silhouette_centre(cam, p, t, q) + 2.0)
               for t, q in zip(T, Q, strict=True)]
    cdet = BallDetector(cam, p)
    cdet.warm_up()

    def cfull():
        f = cframes[k[0] % len(cframes)]
        k[0] += 1
        cdet.detect(f[0])

    def cwindow():
        f = cframes[k[0] % len(cframes)]
        k[0] += 1
        cdet.detect(f[0], predicted_uv=f[1])

    rows.append(("detection, colour (BGR) full frame, orange on grey",
                 f"{_per_call(cfull, 200) * 1e3:.3f} ms", "<= 0.5 ms"))
    rows.append((f"detection, colour window ({cdet.window} px) around a prediction",
                 f"{_per_call(cwindow, 2000) * 1e3:.4f} ms", "<= 0.05 ms"))
    ren = Renderer(cam, p, seed=0)
    t_full = _per_call(lambda: ren.render((0.05, -0.03), (0.03, 0.02)), 50)
    t_roi = _per_call(lambda: ren.render((0.05, -0.03), (0.03, 0.02), roi=(290, 250, 64, 64)),
                      2000)
    rows.append(("render, full frame with ball", f"{t_full * 1e3:.2f} ms", "a few ms"))
    rows.append(("render, 64x64 ROI with ball", f"{t_roi * 1e3:.3f} ms", "0.1-0.2 ms"))

    # ---- centre accuracy at sigma 4 ------------------------------------------------
    p4 = replace(p, camera=replace(p.camera, noise_sigma=4.0))
    err = []
    for img, e, _, _ in _frames(cam, p4, 300, seed=2):
        d = det.detect(img)
        err.append(d.uv - e if d.found else (np.nan, np.nan))
    err = np.array(err)
    ok = np.all(np.isfinite(err), axis=1)
    rms = float(np.sqrt(np.mean(np.sum(err[ok] ** 2, axis=1))))
    rows.append((f"centre error, noise sigma 4 ({ok.sum()}/{len(err)} found), RMS",
                 f"{rms:.3f} px", "<= 0.1 px"))

    # ---- end to end ---------------------------------------------------------------
    sim = simulate_calibration(p, seed=3)
    est = Camera(sim.result.M, cam.width, cam.height)
    rows.append(("calibration from rendered markers (27 pts), residual RMS",
                 f"{sim.result.rms_px:.3f} px", "-"))
    pos, tilt = evaluation_grid(n_pos=7, n_tilt=5, tilt_max=np.radians(10.0))
    ren = Renderer(cam, p, seed=4)
    uv = np.full((len(pos), 2), np.nan)
    for i in range(len(pos)):
        d = det.detect(ren.render(tilt[i], pos[i]))
        if d.found:
            uv[i] = d.uv
    ok = np.all(np.isfinite(uv), axis=1)
    ours = locate_ball(est, uv[ok], tilt[ok], p)
    nobias = locate_ball(est, uv[ok], tilt[ok], p, correct_bias=False)
    W = locate_paper(est.M, uv[ok], tilt[ok])  # plate surface through the origin
    paper = world_to_plate(p, tilt[ok], W)[:, :2]

    def stats(xy):
        e = units.m_to_mm(np.linalg.norm(xy - pos[ok], axis=1))
        return float(np.sqrt(np.mean(e**2))), float(e.max())

    r, m = stats(ours)
    rows.append((f"end to end, {ok.sum()}/{len(pos)} frames (+-120 mm, tilts +-10 deg), RMS",
                 f"{r:.3f} mm", "<= 0.2 mm"))
    rows.append(("end to end, max", f"{m:.3f} mm", "<= 0.5 mm"))
    r, m = stats(nobias)
    rows.append(("  same, without the silhouette-bias correction, RMS / max",
                 f"{r:.3f} / {m:.3f} mm", "-"))
    r, m = stats(paper)
    rows.append(("  paper's method (eq. 12-14: surface plane, no bias), RMS / max",
                 f"{r:.2f} / {m:.2f} mm", "- (reference)"))

    if hasattr(os, "getloadavg"):  # the machine may be shared: timings scale with its load
        rows.append(("load average (1, 5, 15 min) at the end of the run",
                     " / ".join(f"{x:.2f}" for x in os.getloadavg()), "-"))
    w = max(len(a) for a, _, _ in rows)
    print(f"{'what was measured':<{w}} | {'figure (median)':>18} | target")
    print("-" * (w + 36))
    for a, b, c in rows:
        print(f"{a:<{w}} | {b:>18} | {c}")


if __name__ == "__main__":
    main()
