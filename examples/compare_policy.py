"""A trained policy beside the paper's PID and the LQR: Table 2 with the camera in the loop,
then the mismatched plants of ``tests/control/test_mismatch.py``.

Example::

    python examples/compare_policy.py data/policies/ppo_reach.npz

Table 2: ``ballplate.experiments.table2`` (rendered frames, detection, DLT-calibrated
localisation, estimator, controller, board, plant), seed 0, 8 s per move; the error
is the mean of the last second's true position against the target, per axis.
Mismatch: every controller believes the default rig, the plant is another one
(hollow ball, +15 ms latency, motor +10 %, friction x2, all at once), fast path
(true capture-time position plus the estimator's noise), seed 1, 8 s per move.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.experiments import table2
from ballplate.loop import Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig

BELIEF = RigParams()
MOVES = ((0.05, 0.05), (0.04, -0.02), (-0.02, 0.03))  # paper Table 2 targets, m
KINDS = ("hollow", "latency", "motor", "friction", "all")


def _mismatch_plants():
    """tests/control/test_mismatch.py, the one definition of the mismatched plants."""
    path = Path(__file__).resolve().parents[1] / "tests" / "control" / "test_mismatch.py"
    spec = importlib.util.spec_from_file_location("_mismatch_plants", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def truth(kind: str) -> RigParams:
    """The mismatched plant of ``tests/control/test_mismatch.py``."""
    return _mismatch_plants()._truth(kind)


def mismatch(name: str, kind: str) -> tuple[float, bool]:
    """Worst per-axis final error over the three moves, mm, and whether every run was ok."""
    worst, ok = 0.0, True
    for target in MOVES:
        rig = SimulatedRig(truth(kind), seed=1, render=False)
        ctl = make_controller(name, BELIEF)
        loop = Loop(rig, rig, ctl, TruthLocator(seed=1), BELIEF, estimator=BallEstimator(BELIEF))
        res = loop.run(Step((0.0, 0.0), target, ctl.step_smooth_time), 8.0)
        ok = ok and res.status == "ok" and loop.lost_events == 0
        last = res.t >= res.t[-1] - 1.0
        err = max(abs(res["x_m"][last].mean() - target[0]),
                  abs(res["y_m"][last].mean() - target[1]))
        worst = max(worst, 1e3 * float(err))
    return worst, ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="policy file (.npz, .onnx, .zip)")
    ap.add_argument("--no-mismatch", action="store_true")
    args = ap.parse_args()
    names = ("pid", "lqr", f"policy:{args.policy}")
    short = {n: n if not n.startswith("policy:") else "policy" for n in names}
    print("Table 2, camera in the loop (seed 0): final error per axis X, Y (mm), settling "
          "(2 mm band, s), overshoot (%), ball lost")
    print(f"{'target mm':>10} | " + " | ".join(f"{short[n]:>26}" for n in names))
    results = {n: table2(n, seed=0, vision=True) for n in names}
    met = True
    for i, target in enumerate(MOVES):
        cells = []
        for n in names:
            row = results[n].rows[i]
            run = results[n].runs[i]
            lost = run.result.status != "ok" or run.plant_status != "ok"
            st = "-" if row["settling_time_s"] is None else f"{row['settling_time_s']:.2f}"
            cells.append(f"{row['error_mm'][0]:5.2f} {row['error_mm'][1]:5.2f} {st:>5} "
                         f"{row['overshoot_pct']:5.1f} {'LOST' if lost else 'ok':>4}")
            if n.startswith("policy:"):
                met = met and not lost and max(row["error_mm"]) <= 2.0
        print(f"{str(tuple(int(1e3 * v) for v in target)):>10} | " + " | ".join(
            f"{c:>26}" for c in cells))
    print(f"policy: final error <= 2 mm and no ball lost on every row: {'yes' if met else 'NO'}")
    if not args.no_mismatch:
        print("\nMismatched plants (fast path, seed 1): worst per-axis final error over the "
              "three moves (mm), all runs ok")
        print(f"{'plant':>10} | " + " | ".join(f"{short[n]:>12}" for n in names))
        for kind in KINDS:
            cells = []
            for n in names:
                err, ok = mismatch(n, kind)
                cells.append(f"{err:6.2f} {'ok' if ok else 'FAIL':>5}")
            print(f"{kind:>10} | " + " | ".join(f"{c:>12}" for c in cells))
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
