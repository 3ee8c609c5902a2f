"""Issue 12's acceptance: identify an unknown rig, tune for it, then a 200-sample mismatch sweep.

1. A simulated rig with a hidden truth (``random_truth(SEED)``), its frames stamped
   with the believed latency as a real camera's are (``SimulatedRig.mismatched``), is
   identified knowing only ``RigParams()`` (``ballplate.identify.identify``).
2. The identified values become the belief; ``ballplate.tune.tune`` chooses PID and
   LQR gains over the sweep's own ranges (``DEFAULT_UNCERTAINTY``: the issue's list),
   on 8 random plants and 16 at corners of the ranges (``tune.corner_specs``: a balanced
   design, every key's low and high end on 8 of them, every pair of keys' four end
   combinations on 4), run as the sweep runs them (fast path, or with ``--vision`` the
   camera in the loop).
3. ``ballplate.sweep.run_sweep``: 200 plants drawn around the identified belief —
   latency 20-80 ms, friction x0.5-3, ball radius +-20 % (the vision told), a hollow or
   a solid ball, motor gain +-10 % per axis, 1 px calibration noise — the three
   Table 2 moves each, fast path (the true position located back through the
   calibrated camera, plus the estimator's assumed noise, 0.25 mm per axis) or, with
   ``--vision``, the camera in the loop (rendered frames, the detector, the calibrated
   camera), for the default controller and the paper's PID with the tuned gains.  The
   calibrated camera is what the rig's procedure gives: the clicked calibration (1 px)
   as the start of the marker calibration (``calibrate --rig``; ``--clicks``: the
   clicked calibration itself, as before).

Prints the worst final error, settling and overshoot and the lost balls beside the
issue's targets (default controller: 0.3 mm, 1.5 s, 5 %, none lost; PID: < 1 mm).

    PYTHONPATH=src python bench/bench_robust.py [SAMPLES [WORKERS]] [--vision] [--clicks]
        [--keep DIR]     # DIR/default, DIR/pid: the sweeps' folders (tables, plots) kept
        [--seed N]       # the sweep's seed (default 0): another 200 plants, the same
                         # identified rig and tune -- plants no choice of the grid was made on
        [--tuned FILE]   # the tuned gains: read from FILE if it exists (identify and tune
                         # skipped), else tuned and written there (JSON, the rig file's
                         # [controller.*] tables); the tune depends only on the identified
                         # rig (SEED) and the code, not on --seed, so the sweeps of several
                         # seeds can share one
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time

from _table import print_table

from ballplate.control.design import design_inner_pid
from ballplate.control.registry import GainOverrides
from ballplate.identify import identify, random_truth
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig
from ballplate.sweep import run_sweep, spec_from_dict
from ballplate.tune import identified_uncertainty, merged_gains, tune

SEED = 7
SWEEP = {
    "camera.latency": {"uniform": [0.02, 0.08]},
    "imperfections.rolling_resistance": {"uniform": [0.5, 3.0], "relative": True},
    "imperfections.static_tilt": {"uniform": [0.5, 3.0], "relative": True},
    "ball.radius": {"uniform": [0.8, 1.2], "relative": True, "told": True},
    "ball.inertia_ratio": {"choice": [0.4, 0.6666666]},
    "imperfections.motor_gain_error": {"uniform": [-0.1, 0.1]},
    "calibration.noise_px": {"choice": [1.0]},
}
CORNERS = 16
"""Corner plants of the tune (assumption: 16, a two-level orthogonal array of the tune's six
varying key-axes, puts 4 of every pair of ends -- the early solid balls and the late hollow
ones among them -- into the score; 8 coin-flip corners left whole classes to chance,
docs/robust.md, "Balanced corners"; the cost, 24 plants instead of 16, is 1.5x the tune's
runs)."""
TARGETS = {"default": (0.3, 1.5, 5.0), "pid": (1.0, None, None)}


def _worst(rows, key):
    vals = [r[key] for r in rows]
    if key == "settling_s":
        return math.inf if any(not math.isfinite(v) for v in vals) else max(vals)
    return max(vals)


def _identify_and_tune(belief: RigParams, workers: int, vision: bool):
    """Steps 1 and 2: the identified rig (``identify --json``'s object), the tuned gains, a note."""
    truth = belief.with_values(random_truth(SEED), source=f"random_truth({SEED})")
    t0 = time.perf_counter()
    design = design_inner_pid(belief)
    rig = SimulatedRig.mismatched(belief, truth, seed=SEED, inner_design=design)
    ident = identify(rig, rig, belief, inner_design=design)
    ident_json = ident.to_json()
    known, _ = identified_uncertainty(ident_json, belief, "identify")
    t_id = time.perf_counter() - t0
    print(f"identified in {t_id:.0f} s: latency {known.camera.latency * 1e3:.1f} ms "
          f"(truth {truth.camera.latency * 1e3:.1f}), inertia ratio "
          f"{known.ball.inertia_ratio:.3f} (truth {truth.ball.inertia_ratio:.3f})", flush=True)
    t0 = time.perf_counter()
    tuned = tune(known, samples=8, corners=CORNERS, workers=workers, vision=vision)
    note = (f"tuned in {time.perf_counter() - t0:.0f} s: "
            + "; ".join(f"{t.controller} {dict(t.chosen.knobs)} score {t.score:.2f}"
                        for t in tuned))
    print(note, flush=True)
    return ident_json, merged_gains(tuned), note


def main() -> None:
    argv = sys.argv[1:]
    keep = None
    if "--keep" in argv:
        j = argv.index("--keep")
        keep = argv[j + 1]
        argv = argv[:j] + argv[j + 2:]
    tuned_path = None
    if "--tuned" in argv:
        j = argv.index("--tuned")
        tuned_path = argv[j + 1]
        argv = argv[:j] + argv[j + 2:]
    sweep_seed = 0
    if "--seed" in argv:
        j = argv.index("--seed")
        sweep_seed = int(argv[j + 1])
        argv = argv[:j] + argv[j + 2:]
    args = [a for a in argv if a not in ("--vision", "--clicks")]
    vision = "--vision" in argv
    calibration = "clicks" if "--clicks" in argv else "markers"
    samples = int(args[0]) if len(args) > 0 else 200
    workers = int(args[1]) if len(args) > 1 else min(2, os.cpu_count() or 1)
    belief = RigParams()
    if tuned_path is not None and os.path.exists(tuned_path):
        with open(tuned_path, encoding="utf-8") as f:
            saved = json.load(f)
        ident_json = saved["identified"]
        gains = GainOverrides.from_dict(saved["gains"], source=tuned_path)
        print(f"identified and tuned before: {tuned_path} ({saved['tuned']})", flush=True)
    else:
        ident_json, gains, note = _identify_and_tune(belief, workers, vision)
        if tuned_path is not None:
            with open(tuned_path, "w", encoding="utf-8") as f:
                json.dump({"identified": ident_json, "gains": gains.to_dict(), "tuned": note},
                          f, indent=1)
    known, _ = identified_uncertainty(ident_json, belief, "identify")
    rows_out = []
    for controller in ("default", "pid"):
        spec = spec_from_dict({"sweep": {"controller": controller, "samples": samples,
                                         "moves": "table2", "duration_s": 8.0,
                                         "seed": sweep_seed,
                                         "vision": vision, "calibration": calibration},
                               "params": SWEEP}, "bench_robust")
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            folder = d if keep is None else os.path.join(keep, controller)
            res = run_sweep(spec, folder, belief=known, workers=workers, gains=gains)
        rows = res.rows
        wall = time.perf_counter() - t0
        err, settle, over = (_worst(rows, k) for k in ("final_error_mm", "settling_s",
                                                       "overshoot_pct"))
        lost = sum(bool(r["ball_lost"]) or bool(r["off_plate"]) or bool(r["failure"])
                   for r in rows)
        te, ts, to = TARGETS[controller]
        rows_out += [
            (f"{controller}: worst final error, {len(rows)} plants ({wall:.0f} s)",
             f"{err:.3f} mm", f"<= {te} mm", err <= te),
            (f"{controller}: worst settling (2 mm band)", f"{settle:.2f} s",
             "-" if ts is None else f"<= {ts} s", None if ts is None else settle <= ts),
            (f"{controller}: worst overshoot", f"{over:.1f} %",
             "-" if to is None else f"<= {to} %", None if to is None else over <= to),
            (f"{controller}: balls lost / runs failed", f"{lost}", "0", lost == 0),
        ]
    print(f"{'camera in the loop' if vision else 'fast path'}, calibration: {calibration}, "
          f"sweep seed {sweep_seed}; "
          "load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    print_table(rows_out, "figure (worst)")


if __name__ == "__main__":
    main()
