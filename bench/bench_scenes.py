"""Scene-matrix benchmark (issue 9): the detector on real scenes, with no setup.

For every scene of ``ballplate.vision.scene.SCENES`` (640x480, noise sigma 4
unless the scene sets its own), with the detector after ``ballplate vision
setup`` on 6 other frames of the scene: frames found and centre error RMS in full-frame
and window mode, the median detection time per call (colour conversion
included) on one core (wall clock; in brackets the thread's CPU time), and
Table 2 with the default controller, camera in the loop, that scene drawn (worst
final error per axis over the three runs).  The peers' figures quoted in the
issue (their own frames) stand beside each row.

With ``--against FILE`` (another version of ``ballplate/vision/detect.py``, e.g.
``git show main:src/ballplate/vision/detect.py > /tmp/detect_main.py``), every scene
also runs that version's detector on the same frames with the same ball model: its
found % and centre RMS, and both versions' CPU time per call, full frame and window,
medians of seven interleaved rounds (on a shared machine the steady comparison).
Where the tracked window's fast path for a ball whose shaded rim is darker than the
plate is tried (white on grey), how many windows it answered.

Run: ``python bench/bench_scenes.py [--frames N] [--no-table2] [--against FILE]
[SCENE ...]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _table import pin_one_core, print_table  # noqa: E402

import ballplate.vision.detect as detect_mod  # noqa: E402
from ballplate.experiments import table2  # noqa: E402
from ballplate.model.params import RigParams  # noqa: E402
from ballplate.vision.ballmodel import learn_ball_model  # noqa: E402
from ballplate.vision.detect import BallDetector  # noqa: E402
from ballplate.vision.render import Renderer  # noqa: E402
from ballplate.vision.scene import SCENES, scene_cases, silhouette_centre  # noqa: E402

PEERS = {  # the figures on its own frames: Moab (orange only), a white-ball peer, Hough
    "orange": "Moab 7.6 ms / 0.087 px; Hough 1.9 ms / 0.5 px",
    "white": "white-ball peer 1.1 ms / 0.12 px; Hough 1.9 ms / 0.5 px",
    "other": "Hough 1.9 ms / 0.5 px",
}
GLARE = {"shadow", "specular"}  # centre target 0.2 px (shadow or glare), else 0.1 px


def _peer(name: str) -> str:
    sc = SCENES[name]
    b, g, r = sc.ball_bgr
    if r > 200 and b < 80:
        return PEERS["orange"]
    return PEERS["white"] if min(sc.ball_bgr) > 200 else PEERS["other"]


def _per_call(fn, items, repeats: int = 5) -> tuple[float, float]:
    """Median over ``repeats`` passes of the mean time per call over ``items``: wall
    clock and this thread's CPU time, s (on a loaded machine the CPU time is the
    steadier figure; the targets are judged on the wall clock)."""
    fn(items[0])
    out, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        for it in items:
            fn(it)
        out.append((time.perf_counter() - t0) / len(items))
        cpu.append((time.thread_time() - c0) / len(items))
    return float(np.median(out)), float(np.median(cpu))


def _load_detect(path: str):
    """The module of another version of ``detect.py`` at ``path`` (its own numba
    kernels, cached beside the file under a module name from its own), for the
    interleaved comparison."""
    spec = importlib.util.spec_from_file_location(f"against_{Path(path).stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _accuracy(det, frames, mode: str) -> tuple[float, float]:
    """Found % and centre error RMS (px) of ``det`` on the bench frames."""
    err, found = [], 0
    for img, e, guess in frames:
        d = det.detect(img) if mode == "full" else det.detect(img, predicted_uv=guess)
        if d.found:
            found += 1
            err.append(d.uv - e)
    rms = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1)))) if err else float("nan")
    return 100.0 * found / len(frames), rms


def _fast_share(det, frames) -> tuple[int, int]:
    """Tracked windows the shaded-rim fast path (``detect._fast_track``) answered, and
    those it was tried on, over one window-mode pass of ``det`` on the bench frames."""
    seen = []
    kernel = detect_mod._fast_track

    def counted(*a):
        out = kernel(*a)
        seen.append(out[0])
        return out

    detect_mod._fast_track = counted
    try:
        for img, _, guess in frames:
            det.detect(img, predicted_uv=guess)
    finally:
        detect_mod._fast_track = kernel
    return seen.count(0), len(seen)


def _interleaved(dets, frames, mode: str, rounds: int = 7) -> list[float]:
    """Thread CPU time per call (s) of each detector, medians over ``rounds`` rounds
    that run them one after the other on the same frames."""
    cpu = [[] for _ in dets]
    for _ in range(rounds):
        for k, det in enumerate(dets):
            c0 = time.thread_time()
            for img, _, guess in frames:
                if mode == "full":
                    det.detect(img)
                else:
                    det.detect(img, predicted_uv=guess)
            cpu[k].append((time.thread_time() - c0) / len(frames))
    return [float(np.median(c)) for c in cpu]


def scene_row(name: str, n: int, params: RigParams, against=None) -> dict:
    sc = SCENES[name]
    cam = sc.camera(params)
    ren = Renderer(cam, params, seed=1, scene=sc)
    # the detector after `ballplate vision setup` on 6 other frames of the scene
    T0, P0, V0 = scene_cases(name, cam, params, 6, seed=11)
    shots = Renderer(cam, params, seed=5, scene=sc)
    model, _ = learn_ball_model([shots.render(t, q, ball_vel=v)
                                 for t, q, v in zip(T0, P0, V0, strict=True)],
                                BallDetector(cam, params))
    det = BallDetector(cam, params, model=model)
    det.warm_up()
    T, P, V = scene_cases(name, cam, params, n, seed=3)
    rng = np.random.default_rng(0)
    frames = []
    for i, (t, q, v) in enumerate(zip(T, P, V, strict=True)):
        e = silhouette_centre(cam, params, t, q)
        frames.append((ren.render(t, q, ball_vel=v, t=0.02 * i), e, e + rng.uniform(-3, 3, 2)))
    out = {}
    other = None
    if against is not None:  # the other version's detector, the same ball model
        other = against.BallDetector(cam, params, model=model)
        other.warm_up()
    for mode in ("full", "window"):
        pct, rms = _accuracy(det, frames, mode)
        if mode == "full":
            t = _per_call(lambda f: det.detect(f[0]), frames)
        else:
            t = _per_call(lambda f: det.detect(f[0], predicted_uv=f[2]), frames * 10)
        out[mode] = (pct, rms, t)
        if mode == "window":
            out["fast"] = _fast_share(det, frames)
        if other is not None:
            out[mode, "against"] = (*_accuracy(other, frames, mode),
                                    *_interleaved((other, det), frames, mode))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--no-table2", action="store_true")
    ap.add_argument("--against", metavar="FILE",
                    help="another version of detect.py, compared on the same frames")
    a = ap.parse_args(argv)
    against = _load_detect(a.against) if a.against else None
    pin_one_core()
    cv2.setNumThreads(1)
    p = RigParams()
    p4 = replace(p, camera=replace(p.camera, noise_sigma=4.0))
    rows = []
    # the grey default detector on grey frames, timed in the same run (a load reference)
    cam = SCENES["white_on_dark"].camera(p4)
    ren = Renderer(cam, p4, seed=1)
    det = BallDetector(cam, p4)
    det.warm_up()
    T, P, _ = scene_cases("white_on_dark", cam, p4, 50, seed=3)
    grey = [(ren.render(t, q), silhouette_centre(cam, p4, t, q) + 2.0)
            for t, q in zip(T, P, strict=True)]
    tf, cf = _per_call(lambda f: det.detect(f[0]), grey)
    tw, cw = _per_call(lambda f: det.detect(f[0], predicted_uv=f[1]), grey * 10)
    rows.append(("reference: grey default detector (issue 3), full / window, same machine",
                 f"{tf * 1e3:.3f} / {tw * 1e3:.4f} ms (CPU {cf * 1e3:.3f} / {cw * 1e3:.4f})",
                 "<= 0.5 / 0.05 ms", tf <= 0.5e-3 and tw <= 0.05e-3))
    for name in a.scenes:
        r = scene_row(name, a.frames, p4, against)
        lim = 0.2 if name in GLARE else 0.1
        peer = _peer(name)
        for mode, tmax in (("full", 0.5e-3), ("window", 0.05e-3)):
            pct, rms, (t, c) = r[mode]
            rows.append((f"{name}, {mode}: found", f"{pct:.1f} %", ">= 99.5 %", pct >= 99.5))
            rows.append((f"{name}, {mode}: centre RMS", f"{rms:.3f} px", f"<= {lim} px",
                         rms <= lim))
            rows.append((f"{name}, {mode}: time [{peer}]",
                         f"{t * 1e3:.4f} ms (CPU {c * 1e3:.4f})", f"<= {tmax * 1e3:g} ms",
                         t <= tmax))
            if mode == "window" and r["fast"][1]:
                rows.append((f"{name}, window: answered by the shaded-rim fast path",
                             f"{r['fast'][0]} of {r['fast'][1]} tried", "-", None))
            if against is not None:
                pct0, rms0, c0, c1 = r[mode, "against"]
                rows.append((f"{name}, {mode}: found / RMS, --against -> this",
                             f"{pct0:.1f} % / {rms0:.4f} -> {pct:.1f} % / {rms:.4f} px", "-",
                             None))
                rows.append((f"{name}, {mode}: CPU per call, --against -> this (interleaved)",
                             f"{c0 * 1e3:.4f} -> {c1 * 1e3:.4f} ms", "-", None))
        if not a.no_table2:
            res = table2("default", seed=0, scene=SCENES[name])
            worst = max(max(row["error_mm"]) for row in res.rows)
            rows.append((f"{name}: Table 2 ({res.controller}, camera in the loop), worst",
                         f"{worst:.3f} mm", "<= 0.2 mm", worst <= 0.2))
        print(f"... {name} done", file=sys.stderr, flush=True)
    if hasattr(os, "getloadavg"):  # the machine may be shared: timings scale with its load
        rows.append(("load average (1, 5, 15 min) at the end of the run",
                     " / ".join(f"{x:.2f}" for x in os.getloadavg()), "-", None))
    print_table(rows)


if __name__ == "__main__":
    main()
