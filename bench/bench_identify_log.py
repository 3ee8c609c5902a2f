"""`identify RUN_DIR` on closed-loop runs of simulated rigs with random hidden truths.

Each rig is the simulator with ``[sim.truth]`` = ``ballplate.identify.random_truth(seed)``
(camera in the loop, frames stamped with the believed latency); the run is
``ballplate simulate --target 0,0 --trajectory square:50,4 --duration 9`` (the ball goes
both ways along both axes).  ``fit_run_log`` knows only the run's belief (the default
parameters).  The latency is compared with the delay the loop really saw (the mean of
``t_s - t_capture_true_s``: the camera's latency plus the wait for the board's tick).

    PYTHONPATH=src python bench/bench_identify_log.py check FOLDER SEED...
    PYTHONPATH=src python bench/bench_identify_log.py calibrate FOLDER SEED...

``FOLDER`` keeps the runs (made once, reused).  ``check`` prints the worst error and the
95 % coverage per parameter; ``calibrate`` fits with the fits' own intervals and prints
the model error per parameter that makes ``mean(e^2 / (s^2 + sigma^2)) = 1`` (the values
of ``ballplate.identify_log.LOG_MODEL_ERROR``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import tomli_w
from _table import print_table
from scipy.optimize import brentq

from ballplate.identify import random_truth
from ballplate.identify_log import fit_run_log
from ballplate.model.params import RigParams
from ballplate.results import RunResult

KEYS = ("camera.latency", "ball.inertia_ratio", "imperfections.level_offset",
        "imperfections.rolling_resistance")


def make_run(folder: Path, seed: int) -> Path:
    """The closed-loop run of rig ``seed`` (made if missing)."""
    folder.mkdir(parents=True, exist_ok=True)
    rig = folder / f"rig{seed}.toml"
    rig.write_text('[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n\n'
                   + tomli_w.dumps({"sim": {"truth": random_truth(seed)}}))
    out = folder / f"run{seed}"
    if not (out / "summary.json").exists():
        subprocess.run([sys.executable, "-c", "from ballplate.cli import main; main()",
                        "simulate", "--target", "0,0",
                        "--trajectory", "square:50,4", "--duration", "9", "--rig", str(rig),
                        "--out", str(out), "--quiet", "--seed", str(seed)], check=False,
                       stdout=subprocess.DEVNULL)
    return out


def truths(run: Path) -> dict:
    res = RunResult.from_run_dir(run)
    truth = RigParams.from_dict(res.meta["config"]["true_params"])
    seen = res.read(["t_s", "t_capture_true_s"])
    return {"camera.latency": float(np.mean(seen["t_s"] - seen["t_capture_true_s"])),
            "ball.inertia_ratio": truth.ball.inertia_ratio,
            "imperfections.level_offset": truth.imperfections.level_offset,
            "imperfections.rolling_resistance": truth.imperfections.rolling_resistance}


def errors(run: Path, model_error=None) -> dict:
    """Per key: list of (error, sd of the fit's interval, covered) (per axis for offsets)."""
    ident = fit_run_log(run, model_error=model_error)
    tv = truths(run)
    out = {}
    for key in KEYS:
        e = ident.estimates.get(key)
        if e is None:
            out[key] = []
            continue
        vals = e.value if isinstance(e.value, tuple) else (e.value,)
        cis = e.ci95 if isinstance(e.value, tuple) else (e.ci95,)
        tt = tv[key] if isinstance(e.value, tuple) else (tv[key],)
        out[key] = [(v - t, (hi - lo) / 3.92, lo <= t <= hi)
                    for v, (lo, hi), t in zip(vals, cis, tt, strict=True)]
    return out


def main() -> None:
    mode, folder, seeds = sys.argv[1], Path(sys.argv[2]), [int(s) for s in sys.argv[3:]]
    runs = [make_run(folder, s) for s in seeds]
    # a run the simulator could not make (its summary's exit code) is left out, and said
    failed = [r for r in runs if json.loads((r / "summary.json").read_text()).get(
        "exit_code", 1) != 0] if runs else []
    for r in failed:
        print(f"{r}: the simulated run failed; left out")
    runs = [r for r in runs if r not in failed]
    t0 = time.perf_counter()
    res = [errors(r, {} if mode == "calibrate" else None) for r in runs]
    wall = (time.perf_counter() - t0) / max(len(runs), 1)
    if mode == "calibrate":
        for key in KEYS:
            e = np.array([x[0] for r in res for x in r[key]])
            s = np.array([x[1] for r in res for x in r[key]])
            f = lambda sig, e=e, s=s: float(np.mean(e**2 / (s**2 + sig**2))) - 1.0  # noqa: E731
            sigma = 0.0 if f(0.0) <= 0 else brentq(f, 0.0, 10 * float(np.max(np.abs(e))))
            print(f"{key}: sigma {sigma:.4g} (mean (e/s)^2 = {f(0.0) + 1:.2f}, n = {len(e)})")
        return
    rows = []
    scale = {"camera.latency": (1e3, "ms", "{:.2f}"), "ball.inertia_ratio": (1.0, "", "{:.3f}"),
             "imperfections.level_offset": (1e3, "mrad", "{:.3f}"),
             "imperfections.rolling_resistance": (1e3, "e-3", "{:.2f}")}
    for key in KEYS:
        xs = [x for r in res for x in r[key]]
        k, unit, fmt = scale[key]
        if key == "ball.inertia_ratio":
            tv = [truths(r)[key] for r in runs]
            worst = max(abs(x[0]) / t for r_, t in zip(res, tv, strict=True) for x in r_[key])
            rows.append((f"{key} worst error, %", f"{100 * worst:.1f}", "<= 5", worst <= 0.05))
        else:
            worst = max(abs(x[0]) for x in xs)
            rows.append((f"{key} worst error, {unit}", fmt.format(k * worst), "-", None))
        cov = float(np.mean([x[2] for x in xs]))
        rows.append((f"{key} 95 % coverage ({len(xs)})", f"{100 * cov:.0f} %", ">= 90 %",
                     cov >= 0.9))
    rows.append(("fit time per run (one process), s", f"{wall:.1f}", "-", None))
    print_table(rows, figure=f"worst of {len(runs)} runs")


if __name__ == "__main__":
    main()
