"""Closed-loop benchmark (issue 4): Table 2 with the paper's PID and the default controller,
circle tracking, the speed of the camera-in-the-loop simulation and the wall time of
``ballplate demo``.

Prints a table: what was measured | figure (median) | target.  Runs on one core
(the numba and BLAS thread counts are pinned to 1 and the process to one CPU
where the OS allows it).  Run as ``python bench/bench_loop.py``.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics  # noqa: E402
import time  # noqa: E402

from _table import pin_one_core, print_table  # noqa: E402


def _speed(params, camera, repeats: int = 3, duration: float = 8.0) -> float:
    """Simulated seconds per CPU second of Loop.run (rendering + detection in the loop)."""
    from ballplate.control.estimate import BallEstimator
    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, VisionLocator
    from ballplate.rig.simulated import SimulatedRig

    ratios = []
    for rep in range(repeats + 1):
        rig = SimulatedRig(params, seed=rep)
        loop = Loop(rig, rig, make_controller("default", params), VisionLocator(camera, params),
                    params, estimator=BallEstimator(params))
        c0 = time.process_time()
        loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), duration)
        dt = time.process_time() - c0
        if rep:  # the first run warms the JIT and caches
            ratios.append(duration / dt)
    return statistics.median(ratios)


def _demo_wall_time() -> float:
    """Wall time of ``ballplate demo`` as a user runs it (a fresh process), s."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    exe = Path(sys.executable).with_name("ballplate")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([str(exe), "demo", "--quiet", "--out", str(Path(tmp) / "demo")],
                       check=True, capture_output=True)
        return time.perf_counter() - t0


def main() -> None:
    pin_one_core()
    from ballplate.experiments import calibrated_camera, simulate, table2
    from ballplate.model.params import RigParams

    params = RigParams()
    camera, source = calibrated_camera(params, 0)
    rows: list[tuple[str, str, str, bool]] = []

    pid = table2("pid", seed=0, params=params)
    for r in pid.rows:
        e = max(r["error_mm"])
        rows.append((f"pid, Table 2 target {tuple(r['target_mm'])}: max per-axis error",
                     f"{e:.3f} mm", "< 1 mm", e < 1.0))
    best = table2("default", seed=0, params=params)
    for r in best.rows:
        e = max(r["error_mm"])
        st = r["settling_time_s"]
        ov = r["overshoot_pct"]
        tgt = tuple(r["target_mm"])
        rows.append((f"{best.controller}, target {tgt}: max per-axis error", f"{e:.3f} mm",
                     "<= 0.2 mm", e <= 0.2))
        rows.append((f"{best.controller}, target {tgt}: settling (2 mm)",
                     "never" if st is None else f"{st:.2f} s", "<= 2.0 s",
                     st is not None and st <= 2.0))
        rows.append((f"{best.controller}, target {tgt}: overshoot", f"{ov:.2f} %", "<= 5 %",
                     ov <= 5.0))
    # the same on other seeds (camera noise, gear play, calibration): the figures above are
    # seed 0; here the median and the worst over seeds 0-4 of each run's worst row
    seeds = range(5)
    checks = (("pid", "< 1 mm", lambda v: v < 1.0), ("default", "<= 0.2 mm", lambda v: v <= 0.2))
    for name, target, meets in checks:
        runs = [pid if (name == "pid" and s == 0) else best if s == 0 else
                table2(name, seed=s, params=params) for s in seeds]
        worst_err = [max(max(r["error_mm"]) for r in run.rows) for run in runs]
        label = runs[0].controller
        rows.append((f"{label}, Table 2, seeds 0-4: max per-axis error, median over seeds",
                     f"{statistics.median(worst_err):.3f} mm", target,
                     meets(statistics.median(worst_err))))
        rows.append((f"{label}, Table 2, seeds 0-4: max per-axis error, worst seed",
                     f"{max(worst_err):.3f} mm", target, meets(max(worst_err))))
        if name == "default":
            st = [r["settling_time_s"] for run in runs for r in run.rows]
            ov = [r["overshoot_pct"] for run in runs for r in run.rows]
            st_ok = all(v is not None for v in st)
            rows.append((f"{label}, Table 2, seeds 0-4: settling (2 mm), worst row",
                         f"{max(st):.2f} s" if st_ok else "never", "<= 2.0 s",
                         st_ok and max(st) <= 2.0))
            rows.append((f"{label}, Table 2, seeds 0-4: overshoot, worst row",
                         f"{max(ov):.2f} %", "<= 5 %", max(ov) <= 5.0))
    circ = simulate((0.0, 0.0), (0.0, 0.0), controller="default", trajectory="circle:50,8",
                    seed=0, params=params, camera=camera)
    rms = circ.row["tracking_rms_mm"]
    rows.append((f"{circ.controller}, circle r = 50 mm, T = 8 s: tracking RMS after 1 period",
                 f"{rms:.3f} mm", "<= 2 mm", rms <= 2.0))
    speed = _speed(params, camera)
    rows.append(("closed loop, 50 fps rendered + detected, 500 Hz inner, 1 kHz physics: "
                 "simulated s per CPU s (median of 3)", f"{speed:.1f}x", ">= 20x",
                 speed >= 20.0))

    wall = _demo_wall_time()
    rows.append(("ballplate demo (Table 2 for pid and the default, camera in the loop): "
                 "wall time", f"{wall:.1f} s", "< 60 s", wall < 60.0))

    print(f"camera for localisation: {source}; rig: RigParams() (imperfections on), seed 0")
    print_table(rows)


if __name__ == "__main__":
    main()
