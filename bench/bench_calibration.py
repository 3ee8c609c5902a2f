"""Calibration benchmark (issue 10): robust fit of Table 1, automatic calibration through
the simulated rig's backends, its uncertainty against Monte Carlo, Table 2 with it, and
the drift watch on camera knocks.

Run: ``python bench/bench_calibration.py``.  Prints a table
``what was measured | figure | target``; one core.  Every control result also runs on a
mismatched plant (hollow ball, +15 ms latency, motor +10 %, friction x2 at once;
tests/control/test_mismatch.py).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _table import pin_one_core, print_table  # noqa: E402

from ballplate import units  # noqa: E402
from ballplate.control.estimate import BallEstimator  # noqa: E402
from ballplate.control.reference import Step  # noqa: E402
from ballplate.control.registry import make_controller  # noqa: E402
from ballplate.experiments import calibrated_camera, table2  # noqa: E402
from ballplate.loop import Loop, VisionLocator  # noqa: E402
from ballplate.model.params import PAPER_M_MM, RigParams  # noqa: E402
from ballplate.rig.calibration import calibrate_rig, localisation_error, tilt_grid  # noqa: E402
from ballplate.rig.simulated import SimulatedRig  # noqa: E402
from ballplate.vision.calibrate import calibrate, dlt, read_points  # noqa: E402
from ballplate.vision.camera import Camera  # noqa: E402
from ballplate.vision.drift import DriftWatch, marker_world  # noqa: E402
from ballplate.vision.localize import ball_centre_world, locate_ball  # noqa: E402
from ballplate.vision.uncertainty import dlt_covariance, localisation_sigma  # noqa: E402

P = RigParams()
TABLE1 = Path(__file__).resolve().parents[1] / "data" / "table1.csv"
MISPRINTED = {"x+ @1", "x-y- @2", "x+y+ @3"}


def _mismatched(p: RigParams) -> RigParams:
    """Every mismatch at once (``ballplate.testing.mismatched_plant``)."""
    from ballplate.testing import mismatched_plant

    return mismatched_plant(p, "all")


def table1_rows() -> list:
    pts = read_points(TABLE1)
    M10 = units.projection_mm_to_m(np.array(PAPER_M_MM))
    g = np.linspace(-0.12, 0.12, 9)
    plate = np.array([[x, y, 0.0] for x in g for y in g])
    sets, named, dist = set(), set(), []
    for seed in range(20):
        r = calibrate(pts.uv, pts.XYZ, robust=True, labels=pts.labels, seed=seed)
        sets.add(frozenset(lab for lab, ok in zip(pts.labels, r.inliers, strict=True)
                           if not ok))
        named.add(frozenset(lab for lab, s in zip(pts.labels, r.suspect, strict=True) if s))
        dist.append(np.linalg.norm(Camera(r.M).project(plate) - Camera(M10).project(plate),
                                   axis=1))
    d = np.array(dist)
    rejected = sorted(next(iter(sets)))
    return [
        ("Table 1 robust: rejected rows, seeds 0-19", f"{', '.join(rejected)} ({len(sets)} set)",
         "only misprinted, same every seed", len(sets) == 1 and set(rejected) <= MISPRINTED),
        ("Table 1 robust: rows named (rejected + suspect)",
         ", ".join(sorted(next(iter(named)))), "the misprinted rows",
         len(named) == 1 and next(iter(named)) == MISPRINTED),
        ("Table 1 robust: noise sigma from the data", f"{r.sigma_px:.2f} px", "-", None),
        ("Table 1 robust: M vs eq. 10 over the plate, mean / max",
         f"{d.mean():.2f} / {d.max():.2f} px", "close to eq. 10 (was ~10 px)",
         bool(d.mean() < 3.0)),
    ]


def calibration_rows() -> list:
    rows = []
    for plant, truth in (("nominal", P), ("mismatched", _mismatched(P))):
        res, walls = [], []
        for seed in range(3):
            rig = SimulatedRig(truth, seed=seed)
            t0 = time.perf_counter()
            cal = calibrate_rig(rig, rig, truth, Camera.from_params(truth))
            walls.append(time.perf_counter() - t0)
            res.append(localisation_error(cal.camera, truth, Camera.from_params(truth))
                       + (cal.uncertainty.worst_mm,))
        a = np.median(np.array(res), axis=0)
        worst = np.max(np.array(res), axis=0)
        rows.append((f"auto calibration (9 tilts, {plant}): localisation RMS, median of 3",
                     f"{a[0]:.3f} mm (worst {worst[0]:.3f})", "<= 0.1 mm", worst[0] <= 0.1))
        rows.append((f"auto calibration ({plant}): localisation max, median of 3",
                     f"{a[1]:.3f} mm (worst {worst[1]:.3f})", "<= 0.3 mm", worst[1] <= 0.3))
        if plant == "nominal":
            rows.append(("auto calibration: 1-sigma map worst (from the fit)",
                         f"{a[2]:.4f} mm", "-", None))
            rows.append(("auto calibration: time (9 poses, 4 frames each)",
                         f"{np.median(walls):.2f} s", "-", None))
    return rows


def uncertainty_rows() -> list:
    cam = Camera.from_params(P)
    X = np.vstack([marker_world(P, t) for t in tilt_grid()])
    sigma = 0.05
    cov = dlt_covariance(cam.M, X, sigma)
    g = np.linspace(-0.12, 0.12, 5)
    t = np.radians([-10.0, 0.0, 10.0])
    pos = np.repeat(np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), 9, axis=0)
    tilt = np.tile(np.stack(np.meshgrid(t, t), -1).reshape(-1, 2), (25, 1))
    lin = localisation_sigma(cam.M, cov, P, pos, tilt)
    uv = cam.sphere_image_centre(ball_centre_world(P, tilt, pos), P.ball.radius)
    rng = np.random.default_rng(7)
    uv_cal = cam.project(X)
    sq = np.zeros(len(pos))
    for _ in range(400):
        M = dlt(uv_cal + rng.normal(0.0, sigma, uv_cal.shape), X)
        sq += np.sum((locate_ball(Camera(M), uv, tilt, P, iterations=2) - pos) ** 2, axis=1)
    mc = np.sqrt(sq / 400)
    dev = np.abs(mc / lin - 1.0).max()
    return [("uncertainty map vs Monte Carlo (400 refits), worst point",
             f"{100 * dev:.1f} % (map worst {lin.max() * 1e3:.4f} mm, MC {mc.max() * 1e3:.4f})",
             "within 20 %", dev <= 0.2)]


def _knock_run(truth: RigParams, deg: float):
    rig = SimulatedRig(truth, seed=1)
    ctl = make_controller("default", P)
    loop = Loop(rig, rig, ctl, VisionLocator(calibrated_camera(P, 0)[0], P), P,
                estimator=BallEstimator(P), watch=DriftWatch(P))
    hit = []

    def progress(t):
        if t >= 5.0 and not hit:
            rig.move_camera(pitch=math.radians(deg))
            hit.append(t)

    res = loop.run(Step((0, 0), (0.05, 0.05), ctl.step_smooth_time), 10.0, progress=progress)
    err = np.hypot(res["x_m"] - 0.05, res["y_m"] - 0.05)
    alarm = next((a.t_s - hit[0] for a in loop.alarms if a.kind == "camera_moved"), math.inf)
    after = err[res.t >= hit[0] + 3.0]
    level = rig.settle_level()
    return res, alarm, (after.max() if len(after) else math.nan), level


def drift_rows() -> list:
    rows = []
    for plant, truth in (("nominal", P), ("mismatched", _mismatched(P))):
        res, alarm, err3, _ = _knock_run(truth, 1.0)
        rows.append((f"1 deg pitch knock at 5 s ({plant}): alarm after", f"{alarm:.2f} s",
                     "<= 1 s", alarm <= 1.0))
        rows.append((f"1 deg knock ({plant}): error from 3 s after, max",
                     f"{err3 * 1e3:.3f} mm", "< 0.3 mm", err3 < 0.3e-3))
        res, alarm, _, level = _knock_run(truth, 5.0)
        ok = res.status == "safe_stop" and level and res.t[-1] - 5.0 <= 1.0
        rows.append((f"5 deg knock ({plant}): stop", f"{res.status} at {res.t[-1]:.2f} s, "
                     f"level {level}", "safe stop, plate level", ok))
    return rows


def _table2_mismatched() -> float:
    truth = _mismatched(P)
    worst = 0.0
    for target in ((0.05, 0.05), (0.04, -0.02), (-0.02, 0.03)):
        rig = SimulatedRig(truth, seed=0)
        ctl = make_controller("default", P)
        loop = Loop(rig, rig, ctl, VisionLocator(calibrated_camera(P, 0)[0], P), P,
                    estimator=BallEstimator(P), watch=DriftWatch(P))
        res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
        last = res.t >= res.t[-1] - 1.0
        worst = max(worst, abs(res["x_m"][last].mean() - target[0]),
                    abs(res["y_m"][last].mean() - target[1]))
    return worst * 1e3


def table2_rows() -> list:
    rows = []
    for name, target in (("default", 0.2), ("pid", 1.0)):
        r = table2(name, seed=0)
        worst = max(max(row["error_mm"]) for row in r.rows)
        rows.append((f"Table 2 with the auto calibration, {name}: worst axis error",
                     f"{worst:.3f} mm", f"<= {target:g} mm", worst <= target))
    w = _table2_mismatched()
    rows.append(("Table 2, default, mismatched plant: worst axis error", f"{w:.3f} mm",
                 "<= 0.6 mm (mismatch bound)", w <= 0.6))
    return rows


def main() -> None:
    pin_one_core()
    rows = table1_rows() + calibration_rows() + uncertainty_rows() + table2_rows() + drift_rows()
    print_table(rows, figure="figure")


if __name__ == "__main__":
    main()
