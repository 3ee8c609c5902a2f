"""Constrained MPC benchmark (issue 13): tracking and Table 2 camera in the loop beside the
LQR, and the solve time per frame at 50 fps.

Prints a table: what was measured | figure (median over seeds 0-2) | target.  Runs on one
core.  Run as ``python bench/bench_mpc.py``.  Tracking figures are time-aligned (the ball
and the reference at the same capture instant, ``ballplate.experiments.step_metrics``).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics  # noqa: E402

import numpy as np  # noqa: E402
from _table import pin_one_core, print_table  # noqa: E402

SEEDS = (0, 1, 2)


def _solve_times() -> tuple[np.ndarray, np.ndarray]:
    """Per-QP and per-frame (both axes + preview) times of the MPC along a circle, s."""
    import time

    from ballplate.control.estimate import Estimate
    from ballplate.control.mpc import MPCController
    from ballplate.control.reference import parse_trajectory
    from ballplate.model.params import RigParams

    ref = parse_trajectory("circle:50,8", (0.0, 0.0))
    mpc = MPCController(RigParams())
    mpc.set_preview(ref, 0.0)
    z = np.zeros(2)
    frame = []
    for k in range(2000):  # 40 s at 50 frames/s
        pt = ref(0.02 * k)
        e = Estimate(t=0.02 * k, position=pt.position, velocity=pt.velocity, std=z, tilt=z,
                     measured=z, fresh=True, status="tracking", model_position=pt.position,
                     model_velocity=pt.velocity)
        t0 = time.perf_counter()
        mpc.update(0.02 * k, e, pt)
        frame.append(time.perf_counter() - t0)
    return np.array(mpc.solve_times[100:]), np.array(frame[50:])


def main() -> None:
    pin_one_core()
    from ballplate.experiments import simulate, table2

    rows = []
    qp, frame = _solve_times()
    med, p99 = float(np.median(qp)) * 1e3, float(np.percentile(qp, 99)) * 1e3
    rows.append(("MPC QP solve (OSQP, one axis, warm), median", f"{med:.3f} ms", "<= 2 ms",
                 med <= 2.0))
    rows.append(("MPC QP solve, p99", f"{p99:.3f} ms", "<= 5 ms", p99 <= 5.0))
    fm, fp = float(np.median(frame)) * 1e3, float(np.percentile(frame, 99)) * 1e3
    rows.append(("MPC update per frame (2 axes + preview), median / p99",
                 f"{fm:.2f} / {fp:.2f} ms", "(budget 10 ms)", None))
    figs: dict[str, dict[str, list[float]]] = {"mpc": {}, "lqr": {}}
    for name in ("mpc", "lqr"):
        for spec in ("circle:50,8", "figure8:40,8"):
            vals = [simulate((0.0, 0.0), (0.0, 0.0), controller=name, trajectory=spec,
                             seed=s).row["tracking_rms_mm"] for s in SEEDS]
            figs[name][spec] = vals
        err, st, ov = [], [], []
        for s in SEEDS:
            t2 = table2(name, seed=s)
            err.append(max(max(r["error_mm"]) for r in t2.rows))
            st.append(max(r["settling_time_s"] for r in t2.rows))
            ov.append(max(r["overshoot_pct"] for r in t2.rows))
        figs[name]["err"], figs[name]["st"], figs[name]["ov"] = err, st, ov
    targets = {"circle:50,8": 0.2, "figure8:40,8": 0.3}
    for spec, bound in targets.items():
        m = statistics.median(figs["mpc"][spec])
        lq = statistics.median(figs["lqr"][spec])
        rows.append((f"{spec} tracking RMS, mpc (lqr {lq:.3f} mm)", f"{m:.3f} mm",
                     f"<= {bound} mm", m <= bound))
    m = figs["mpc"]
    worst_err, worst_st, worst_ov = max(m["err"]), max(m["st"]), max(m["ov"])
    lq = figs["lqr"]
    rows.append((f"Table 2 worst error over seeds, mpc (lqr {max(lq['err']):.3f} mm)",
                 f"{worst_err:.3f} mm", "<= 0.1 mm", worst_err <= 0.1))
    rows.append((f"Table 2 worst settling, mpc (lqr {max(lq['st']):.2f} s)",
                 f"{worst_st:.2f} s", "<= 0.8 s", worst_st <= 0.8))
    rows.append((f"Table 2 worst overshoot, mpc (lqr {max(lq['ov']):.2f} %)",
                 f"{worst_ov:.2f} %", "<= 2 %", worst_ov <= 2.0))
    print_table(rows, figure="figure")


if __name__ == "__main__":
    main()
