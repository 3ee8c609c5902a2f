"""The soak (issue 11): a simulated hour with a fault every minute, cycling through every
fault kind (``docs/faults.md``), logged to a run folder; then figures:

* memory: the process's resident set (``VmRSS`` in ``/proc/self/status``) after a
  warm-up (the first 5 minutes, a third of a shorter run: compiled kernels, caches,
  the first faults) against the end, and its peak (``VmHWM``); target flat within 30 MB;
* estimate drift: the estimate's error against the true ball position at the same
  instant (the time the command acts, when the plant is where the loop's estimate
  says it should be), per-minute medians, the first 10 minutes against the last 10;
* timing drift: per-minute medians of the capture-to-command latency (simulated)
  and of the CPU time per frame (the loop's own work, the whole simulated rig
  included; CPU time, not wall time, and the 10th percentile in each minute, as the
  machine is shared and its neighbours slow the caches too), first 10 minutes
  against the last 10;
* faults recovered (``recovered`` alarms, judged from the logged rows) and the
  median time to recover per kind.

The hour runs on the fast path (true capture-time position plus the estimator's
noise, no rendering: about a minute of wall time per simulated hour on one core,
against about ten with the camera in the loop on this shared machine), with
every kind that does not need a picture (``lighting`` does); a shorter part runs
the camera in the loop (renderer + detector) with every kind, ``lighting`` too.

Run as ``python bench/soak.py`` (``make soak``: the hour and 10 camera-in-the-loop
minutes) or ``python bench/soak.py --short`` (``make bench``: 10 + 3 minutes).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _table import pin_one_core, print_table  # noqa: E402

from ballplate import units  # noqa: E402
from ballplate.control.estimate import BallEstimator  # noqa: E402
from ballplate.control.reference import Step  # noqa: E402
from ballplate.control.registry import make_controller  # noqa: E402
from ballplate.loop import Loop, TruthLocator, VisionLocator  # noqa: E402
from ballplate.model.params import RigParams  # noqa: E402
from ballplate.registry import faults  # noqa: E402
from ballplate.rig.faults import fault_cycle  # noqa: E402
from ballplate.rig.record import RunRecorder  # noqa: E402
from ballplate.rig.simulated import SimulatedRig  # noqa: E402

TARGET = (0.05, 0.05)  # m: Table 2, row 1
EVERY_S = 60.0
WARMUP_S = 300.0
DRIFT_WINDOW_MIN = 10
RSS_BUDGET_MB = 30.0


def _status_mb(key: str) -> float:
    """``VmRSS`` / ``VmHWM`` of this process, MiB (nan where /proc is missing)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class _Probe:
    """Per frame: estimate error against the truth now, latency, CPU time; RSS on cue.

    Kept in arrays allocated up front, so the probe itself does not grow the RSS."""

    def __init__(self, rig: SimulatedRig, frames: int, warmup: float) -> None:
        self.rig = rig
        self.warmup = warmup
        self.n = 0
        self.t, self.err, self.lat, self.cpu = (np.full(frames, np.nan) for _ in range(4))
        self._last = time.process_time()
        self.rss_warm = self.hwm_warm = float("nan")

    def __call__(self, row: dict[str, float]) -> None:
        now = time.process_time()
        i = self.n
        if i < len(self.t):
            # the plant is at the row's t_s (the command's time): truth and estimate agree
            p = self.rig.plant.ball_position()
            self.t[i] = row["t_s"]
            self.err[i] = math.hypot(row["x_est_m"] - p[0], row["y_est_m"] - p[1])
            self.lat[i] = row["latency_s"]
            self.cpu[i] = now - self._last
            self.n = i + 1
        self._last = now
        if self.rss_warm != self.rss_warm and row["t_s"] >= self.warmup:
            self.rss_warm, self.hwm_warm = _status_mb("VmRSS"), _status_mb("VmHWM")

    def per_minute(self, values: np.ndarray, q: float = 50.0) -> np.ndarray:
        """The ``q`` th percentile of ``values`` in each whole minute of the run."""
        t = self.t[:self.n]
        v = values[:self.n]
        minute = (t // 60.0).astype(int)
        whole = int(t[-1] // 60.0)  # the last, partial minute is left out
        return np.array([np.percentile(v[minute == m], q) for m in range(whole)
                         if np.any(minute == m)])


def soak(minutes: float, render: bool, out: Path, seed: int = 0) -> dict:
    """Run the soak; returns its figures (see the module docstring)."""
    duration = minutes * 60.0
    kinds = [k for k in faults.names(aliases=False)
             if faults.metadata(k).get("example") and (render or not faults.metadata(k)["render"])]
    specs = fault_cycle(duration, EVERY_S, kinds, first=EVERY_S / 2)
    p = RigParams()
    rig = SimulatedRig(p, seed=seed, ball_pos=(0.0, 0.0), render=render)
    inj = rig.inject_faults(specs)
    warmup = min(WARMUP_S, duration / 3.0)
    probe = _Probe(rig, int(duration * p.camera.fps) + 10, warmup)
    inner = rig.observe

    def observe(row: dict[str, float]) -> None:  # the loop hands the rig every row
        inner(row)
        probe(row)

    rig.observe = observe  # type: ignore[method-assign]
    est = BallEstimator(p)
    watch = None
    if render:  # a calibrated camera and the drift watch, as `simulate` runs (camera bumps)
        from ballplate.experiments import calibrated_camera, drift_watch

        locator = VisionLocator(calibrated_camera(p, seed)[0], p)
        watch = drift_watch(p)
    else:
        locator = TruthLocator(sigma=est.config.meas_sigma, seed=seed + 1)
    ctl = make_controller("default", p)
    rec = RunRecorder(out, plots=False, config={"soak": {
        "minutes": minutes, "render": render, "seed": seed,
        "faults": [s.text() for s in specs]}})
    loop = Loop(rig, rig, ctl, locator, p, estimator=est, recorder=rec, watch=watch)
    if render:
        locator.warm_up()
    t0 = time.perf_counter()
    res = loop.run(Step((0.0, 0.0), TARGET, smooth_time=ctl.step_smooth_time), duration,
                   log=rec.path)
    wall = time.perf_counter() - t0
    rss_end, hwm_end = _status_mb("VmRSS"), _status_mb("VmHWM")
    rec.close({"status": res.status, "faults": inj.report(), "plant_status": rig.status})
    err_min = probe.per_minute(probe.err)
    lat_min = probe.per_minute(probe.lat)
    cpu_min = probe.per_minute(probe.cpu, q=10.0)  # the quiet frames: less of the neighbours
    n = min(DRIFT_WINDOW_MIN, len(err_min) // 2)
    by_kind: dict[str, list[float]] = defaultdict(list)
    for r in inj.records:
        if r["recover_s"] is not None:
            by_kind[r["kind"]].append(r["recover_s"])
    return {
        "minutes": minutes, "render": render, "status": res.status, "plant": rig.status,
        "rows": probe.n, "wall_s": wall, "folder": str(rec.path),
        "warmup_s": warmup, "rss_warm": probe.rss_warm, "rss_end": rss_end,
        "hwm_warm": probe.hwm_warm, "hwm_end": hwm_end,
        "err_first": float(np.median(err_min[:n])), "err_last": float(np.median(err_min[-n:])),
        "lat_first": float(np.median(lat_min[:n])), "lat_last": float(np.median(lat_min[-n:])),
        "cpu_first": float(np.median(cpu_min[:n])),
        "cpu_last": float(np.median(cpu_min[-n:])), "window": n,
        "faults": len(inj.records),
        "recovered": sum(r["recover_s"] is not None for r in inj.records),
        "missed": [r["fault"] for r in inj.records if r["recover_s"] is None],
        "by_kind": {k: (float(np.median(v)), float(np.max(v)), len(v))
                    for k, v in sorted(by_kind.items())},
    }


def _rows(f: dict) -> list[tuple[str, str, str, bool | None]]:
    mode = "camera in the loop" if f["render"] else "fast path"
    n = f["window"]
    grow = f["rss_end"] - f["rss_warm"]
    peak = f["hwm_end"] - f["hwm_warm"]

    def within(a: float, b: float, rel: float, floor: float) -> bool:
        return abs(b - a) <= max(rel * abs(a), floor)

    rows = [
        (f"{mode}: simulated time, frames", f"{f['minutes']:g} min, {f['rows']}",
         f"{f['minutes']:g} min", f["status"] == "ok" and f["plant"] == "ok"),
        (f"{mode}: wall time", f"{f['wall_s']:.0f} s", "", None),
        (f"RSS growth, after {f['warmup_s'] / 60:.3g} min warm-up to the end", f"{grow:+.1f} MB",
         f"<= {RSS_BUDGET_MB:.0f} MB", grow <= RSS_BUDGET_MB),
        ("peak RSS (VmHWM) growth, same span", f"{peak:+.1f} MB",
         f"<= {RSS_BUDGET_MB:.0f} MB", peak <= RSS_BUDGET_MB),
        (f"estimate error vs truth, per-min median, first {n} min",
         f"{units.m_to_mm(f['err_first']):.3f} mm", "", None),
        (f"estimate error vs truth, per-min median, last {n} min",
         f"{units.m_to_mm(f['err_last']):.3f} mm", "within 20 % of first",
         within(f["err_first"], f["err_last"], 0.2, 1e-5)),
        (f"latency capture->command, first / last {n} min",
         f"{units.s_to_ms(f['lat_first']):.1f} / {units.s_to_ms(f['lat_last']):.1f} ms",
         "equal", within(f["lat_first"], f["lat_last"], 0.0, 1e-6)),
        (f"CPU time per frame (p10 a minute), first / last {n} min",
         f"{units.s_to_ms(f['cpu_first']):.3f} / {units.s_to_ms(f['cpu_last']):.3f} ms",
         "last <= 1.2 x first", f["cpu_last"] <= 1.2 * f["cpu_first"]),
        ("faults recovered", f"{f['recovered']}/{f['faults']}", f"{f['faults']}/{f['faults']}",
         f["recovered"] == f["faults"]),
    ]
    for kind, (med, mx, k) in f["by_kind"].items():
        rows.append((f"time to recover: {kind} (x{k}, max {mx:.2f} s)", f"{med:.2f} s", "",
                     None))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--short", action="store_true",
                    help="10 fast-path minutes and 3 camera-in-the-loop minutes (make bench)")
    ap.add_argument("--minutes", type=float, default=60.0, help="fast-path soak length")
    ap.add_argument("--camera-minutes", type=float, default=10.0,
                    help="camera-in-the-loop soak length (0: none)")
    ap.add_argument("--out", default=None, help="folder for the run folders (default: a "
                    "temporary one)")
    args = ap.parse_args(argv)
    if args.short:
        args.minutes, args.camera_minutes = 10.0, 3.0
    pin_one_core()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.out) if args.out else Path(tmp)
        ok = True
        for minutes, render in ((args.minutes, False), (args.camera_minutes, True)):
            if minutes <= 0:
                continue
            f = soak(minutes, render, base / ("soak-camera" if render else "soak-fast"))
            print(f"\nsoak, {'camera in the loop' if render else 'fast path'}: a fault every "
                  f"{EVERY_S:.0f} s through {len(f['by_kind'])} kinds; log in {f['folder']}"
                  + ("" if args.out else " (temporary)"))
            rows = _rows(f)
            print_table(rows, figure="figure")
            if f["missed"]:
                print("not recovered:", ", ".join(f["missed"]))
            ok &= all(r[3] is not False for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
