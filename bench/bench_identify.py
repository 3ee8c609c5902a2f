"""`identify` on 20 simulated rigs with random hidden truths (issue 12's proof).

Each rig is ``SimulatedRig.mismatched(belief, belief.with_values(random_truth(seed)))``
(frames stamped with the believed latency, as a real camera stamps them; camera in the
loop), identified knowing only the belief (the default parameters).  Prints, per
parameter, the worst error over the rigs, how often the 95 % interval held the truth,
and the target.  The latency is compared with the delay the loop really sees
(``seen_latency``: the camera's latency plus the wait for the board's next inner tick,
0-2 ms); its error against the camera's parameter is printed too.

    PYTHONPATH=src python bench/bench_identify.py [N_RIGS [FIRST_SEED [SAVE.json]]]
    PYTHONPATH=src python bench/bench_identify.py merge A.json B.json ...

(the second form prints the table of rigs run in separate processes and saved).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from _table import pin_one_core, print_table

from ballplate.control.design import design_inner_pid
from ballplate.identify import identify, random_truth, seen_latency
from ballplate.model.linear import servo_model
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig


def one(seed: int, belief: RigParams) -> dict:
    truth = belief.with_values(random_truth(seed), source=f"random_truth({seed})")
    design = design_inner_pid(belief)
    rig = SimulatedRig.mismatched(belief, truth, seed=seed, inner_design=design)  # real stamps
    est = identify(rig, rig, belief, inner_design=design).estimates
    tau = tuple(servo_model(truth, a).tau for a in (0, 1))
    lat = seen_latency(rig)
    off = truth.imperfections.level_offset
    e = {k: est[k] for k in ("camera.latency", "motor.time_constant", "ball.inertia_ratio",
                             "imperfections.level_offset")}
    return {
        "latency": (abs(e["camera.latency"].value - lat), e["camera.latency"].covers(lat)),
        "latency_param": (abs(e["camera.latency"].value - truth.camera.latency), None),
        "tau": (max(abs(v / t - 1) for v, t in zip(e["motor.time_constant"].value, tau,
                                                   strict=True)),
                e["motor.time_constant"].covers(tau)),
        "k": (abs(e["ball.inertia_ratio"].value / truth.ball.inertia_ratio - 1),
              e["ball.inertia_ratio"].covers(truth.ball.inertia_ratio)),
        "offset": (max(abs(v - t) for v, t in zip(e["imperfections.level_offset"].value, off,
                                                  strict=True)),
                   e["imperfections.level_offset"].covers(off)),
        "gain": (max(abs(v - t) for v, t in zip(est["imperfections.motor_gain_error"].value,
                                                truth.imperfections.motor_gain_error,
                                                strict=True)),
                 est["imperfections.motor_gain_error"].covers(
                     truth.imperfections.motor_gain_error)),
        "dead_zone": (abs(est["imperfections.motor_dead_zone"].value
                          - truth.imperfections.motor_dead_zone),
                      est["imperfections.motor_dead_zone"].covers(
                          truth.imperfections.motor_dead_zone)),
        "backlash": (abs(est["imperfections.backlash"].value - truth.imperfections.backlash),
                     est["imperfections.backlash"].covers(truth.imperfections.backlash)),
        "mu": (abs(est["imperfections.rolling_resistance"].value
                   - truth.imperfections.rolling_resistance),
               est["imperfections.rolling_resistance"].covers(
                   truth.imperfections.rolling_resistance)),
    }


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "merge":
        res, walls = [], []
        for path in sys.argv[2:]:
            with open(path, encoding="utf-8") as fh:
                saved = json.load(fh)
            res += saved["rigs"]
            walls += [saved["wall"]] * len(saved["rigs"])
        report(res, float(np.mean(walls)))
        return
    pin_one_core()
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    first = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    belief = RigParams()
    res, t0 = [], time.perf_counter()
    for seed in range(first, first + n):
        res.append(one(seed, belief))
        print(f"rig {seed}: " + ", ".join(f"{k} {v[0]:.4g}" + ("" if v[1] is None else
                                                              f" ({'in' if v[1] else 'OUT'})")
                                          for k, v in res[-1].items()), flush=True)
    wall = (time.perf_counter() - t0) / n
    if len(sys.argv) > 3:
        with open(sys.argv[3], "w", encoding="utf-8") as fh:
            json.dump({"rigs": res, "wall": wall}, fh, default=lambda o: o.item())
    report(res, wall)


def report(res: list[dict], wall: float) -> None:
    n = len(res)

    def worst(key):
        return max(r[key][0] for r in res)

    def cover(key):
        return float(np.mean([r[key][1] for r in res]))

    rows = [
        ("latency error (vs seen), ms", f"{1e3 * worst('latency'):.2f}", "<= 3",
         worst("latency") <= 3e-3),
        ("latency error (vs camera.latency), ms", f"{1e3 * worst('latency_param'):.2f}",
         "<= 3", worst("latency_param") <= 3e-3),
        ("motor time constant error, %", f"{100 * worst('tau'):.2f}", "<= 10",
         worst("tau") <= 0.10),
        ("inertia ratio error, %", f"{100 * worst('k'):.2f}", "<= 5", worst("k") <= 0.05),
        ("level offset error, mrad", f"{1e3 * worst('offset'):.3f}", "<= 0.3",
         worst("offset") <= 3e-4),
    ]
    rows += [(f"95 % interval coverage, {name}", f"{100 * cover(key):.0f} %", ">= 90 %",
              cover(key) >= 0.9)
             for name, key in (("latency", "latency"), ("time constant", "tau"),
                               ("inertia ratio", "k"), ("level offset", "offset"))]
    rows += [
        ("motor gain error: worst error / coverage", f"{100 * worst('gain'):.1f} % / "
         f"{100 * cover('gain'):.0f} %", "- / >= 90 %", cover("gain") >= 0.9),
        ("dead zone: worst error / coverage", f"{worst('dead_zone'):.3f} V / "
         f"{100 * cover('dead_zone'):.0f} %", "- / >= 90 %", cover("dead_zone") >= 0.9),
        ("backlash: worst error / coverage", f"{1e3 * worst('backlash'):.2f} mrad / "
         f"{100 * cover('backlash'):.0f} %", "- / >= 90 %", cover("backlash") >= 0.9),
        ("rolling resistance: worst error / coverage", f"{1e3 * worst('mu'):.2f}e-3 / "
         f"{100 * cover('mu'):.0f} %", "- / >= 90 %", cover("mu") >= 0.9),
    ]
    rows.append(("wall time per rig (one core), s", f"{wall:.1f}", "-", None))
    print_table(rows, figure=f"worst of {n} rigs")


if __name__ == "__main__":
    main()
