"""Calibrate ``ballplate.identify.MODEL_ERROR``: the model errors the fits' intervals miss.

Identifies rigs with random hidden truths (``random_truth`` seeds 100-119 by default, apart
from bench_identify.py's 0-19 that check the result) with ``model_error={}`` (the fits' own
intervals), and prints for each parameter the standard deviation ``sigma`` that makes
``mean(e^2 / (s^2 + sigma^2)) = 1`` over the rigs (``e`` the error, ``s`` the fit's standard
deviation, the 95 % half-width / 1.96; 0 where the fits' intervals are already wide enough),
with the coverage of the 95 % intervals without and with it.

    PYTHONPATH=src python bench/calibrate_identify.py [N_RIGS [FIRST_SEED [SAVE.json]]]
    PYTHONPATH=src python bench/calibrate_identify.py merge A.json B.json ...
"""

from __future__ import annotations

import json
import sys

import numpy as np
from _table import pin_one_core, print_table
from scipy.optimize import brentq

from ballplate.control.design import design_inner_pid
from ballplate.identify import identify, random_truth, seen_latency
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig


def one(seed: int, belief: RigParams) -> dict[str, list[tuple[float, float]]]:
    """(error, fit sd) pairs per MODEL_ERROR key (per axis where the key is per axis)."""
    tv = random_truth(seed)
    truth = belief.with_values(tv, source=f"random_truth({seed})")
    design = design_inner_pid(belief)
    rig = SimulatedRig.mismatched(belief, truth, seed=seed, inner_design=design)
    ident = identify(rig, rig, belief, inner_design=design, model_error={})
    est, inner = ident.estimates, ident.data["inner"]
    J0 = belief.motor.inertia
    out: dict[str, list[tuple[float, float]]] = {"motor.inertia": [],
                                                  "imperfections.motor_gain_error": []}
    for a, r in enumerate(inner):
        x, ci = r["fit"].x, r["fit"].ci95
        # the inertia relative to its own value (the model error is relative)
        out["motor.inertia"].append(((x[0] - truth.motor.inertia / J0) / x[0],
                                     (ci[0, 1] - ci[0, 0]) / 3.92 / x[0]))
        out["imperfections.motor_gain_error"].append(
            (x[1] - truth.imperfections.motor_gain_error[a], (ci[1, 1] - ci[1, 0]) / 3.92))
    for key, t in (("imperfections.motor_dead_zone", truth.imperfections.motor_dead_zone),
                   ("imperfections.backlash", truth.imperfections.backlash),
                   ("camera.latency", seen_latency(rig))):
        e = est[key]
        out[key] = [(e.value - t, (e.ci95[1] - e.ci95[0]) / 3.92)]
    return out


def sigma(pairs: list[tuple[float, float]]) -> tuple[float, float, float]:
    """(sigma, coverage without, coverage with)."""
    e = np.array([p[0] for p in pairs])
    s = np.array([p[1] for p in pairs])

    def f(sg: float) -> float:
        return float(np.mean(e**2 / (s**2 + sg**2))) - 1.0

    sg = 0.0 if f(0.0) <= 0.0 else float(brentq(f, 0.0, 100.0 * float(np.max(np.abs(e)))))
    return (sg, float(np.mean(np.abs(e) <= 1.96 * s)),
            float(np.mean(np.abs(e) <= 1.96 * np.sqrt(s**2 + sg**2))))


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "merge":
        res = []
        for path in sys.argv[2:]:
            with open(path, encoding="utf-8") as fh:
                res += json.load(fh)
        report(res)
        return
    pin_one_core()
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    first = int(sys.argv[2]) if len(sys.argv) > 2 else 100
    belief = RigParams()
    res = []
    for seed in range(first, first + n):
        res.append(one(seed, belief))
        print(f"rig {seed}: {res[-1]}", flush=True)
    if len(sys.argv) > 3:
        with open(sys.argv[3], "w", encoding="utf-8") as fh:
            json.dump(res, fh, default=lambda o: o.item())
    report(res)


def report(res: list[dict]) -> None:
    rows = []
    for key in res[0]:
        sg, before, after = sigma([p for r in res for p in r[key]])
        rows.append((key, f"{sg:.4g}", f"{100 * before:.0f} % -> {100 * after:.0f} %", None))
    print_table(rows, figure=f"sigma over {len(res)} rigs")


if __name__ == "__main__":
    main()
