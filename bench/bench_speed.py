"""Simulation throughput (issue 13, "Speed"), each figure beside its target and MuJoCo's.

Rows: the camera in the loop (50 fps rendered and detected, 500 Hz inner loop,
1 kHz physics), the fast path (``SimulatedRig(render=False)`` and
:class:`~ballplate.loop.TruthLocator` through the same :class:`~ballplate.loop.Loop`),
one rollout read every millisecond (:meth:`ballplate.model.sim.Plant.step_read`),
1000 rollouts stepped together (:class:`~ballplate.model.sim.BatchPlant`, one
core, and ``parallel=True`` on every core), and the wall time of a 600 s
``ballplate simulate`` in a fresh process.  MuJoCo's figure of the comparable
run (``bench/bench_mujoco.py``) stands beside ours where there is one.

Each figure is the median of 3 (after a warm-up run; the 600 s run once),
simulated s per wall s with simulated s per CPU s (``time.process_time``) in
brackets: on a shared machine the CPU figure is the steadier one.  The camera row also
gives the real-time factor of the median frame (camera period / median ``Loop.step``
wall time), the steadiest under load; the fast path runs most of its frames many at a
time in one compiled call (``ballplate.chunked``), so its row gives instead the same
run frame by frame (``Loop.chunked = False``, per CPU s, interleaved with it) and the
share of the frames the chunks ran.  The load
average (``os.getloadavg``, 1 min) is printed with each figure.

Each target holds for the host issue 13 was written on, where MuJoCo's one rollout ran at
:data:`MUJOCO_AT_TARGETS` (the issue's "Why").  MuJoCo is the yardstick of the host: the
table also gives each target scaled to this host by MuJoCo's one-rollout figure of the same
run (a speed target times ``anchor / MUJOCO_AT_TARGETS``, the 600 s ``simulate``'s wall-time
target divided by it) and whether the figure meets that, beside the verdict on the target as
written.  The anchor is then the median of three runs (:data:`ANCHOR_RUNS`): one 5 s run read
41-69x on one 2-core host within an hour.  Run as
``python bench/bench_speed.py`` (``--only fast``: that row alone; also ``camera``,
``rollout``, ``batch``, ``parallel``, ``simulate``).  Where the 600 s ``simulate`` spends
its time, stage by stage: ``python bench/simulate_stages.py``.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", str(os.cpu_count() or 1))
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics  # noqa: E402
import time  # noqa: E402

import bench_mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _table import pin_one_core, scaled  # noqa: E402

REPEATS = 3

MUJOCO_AT_TARGETS = 268.0
"""MuJoCo's one rollout, sim s per wall s, on the host issue 13's targets were set on (the
issue's "Why": "MuJoCo steps a comparable sphere-on-gimbal model at 268x from Python")."""

ANCHOR_RUNS = 3
"""MuJoCo's one-rollout runs whose median scales the targets (2 s of simulated time each)."""


def host_scale(anchor: float | None) -> float | None:
    """How fast this host is against issue 13's: MuJoCo's one rollout here over
    :data:`MUJOCO_AT_TARGETS` (None without MuJoCo).

    >>> host_scale(134.0), host_scale(None)
    (0.5, None)
    """
    return None if anchor is None else anchor / MUJOCO_AT_TARGETS


def _median(runs: list[tuple[float, float]]) -> tuple[float, float]:
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def _timed(fn) -> tuple[float, float]:
    """(wall s, CPU s) of ``fn()``."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def loop_speed(vision: bool, duration: float = 8.0) -> tuple[float, float, float]:
    """(sim s per wall s, per CPU s, camera period per median frame) of Loop.run, a 50 mm
    step, camera in the loop or not.  The third figure is the real-time factor of the
    median ``Loop.step`` (wall clock per frame): on a loaded machine the run's wall and CPU
    times carry the other processes' preemptions and cache misses, the median frame
    mostly not."""
    from ballplate.control.estimate import BallEstimator
    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.experiments import calibrated_camera
    from ballplate.loop import Loop, TruthLocator, VisionLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    params = RigParams()
    camera = calibrated_camera(params, 0)[0] if vision else None
    runs = []
    for rep in range(REPEATS + 1):
        rig = SimulatedRig(params, seed=rep, render=vision)
        locator = VisionLocator(camera, params) if vision else TruthLocator(seed=rep)
        loop = Loop(rig, rig, make_controller("default", params), locator, params,
                    estimator=BallEstimator(params))
        frames: list[int] = []
        step, clock = loop.step, time.perf_counter_ns

        def timed_step(*args, step=step, frames=frames, clock=clock):
            t = clock()
            row = step(*args)
            frames.append(clock() - t)
            return row

        loop.step = timed_step
        wall, cpu = _timed(lambda loop=loop: loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0),
                                                      duration))
        if rep:  # the first run warms the JIT and the caches
            runs.append((duration / wall, duration / cpu,
                         params.camera.period / (statistics.median(frames) * 1e-9)))
    return (*_median(runs), statistics.median(r[2] for r in runs))


def fast_speed(duration: float = 8.0) -> tuple[float, float, float, float]:
    """(sim s per wall s, per CPU s, per CPU s frame by frame, share of the frames run in
    compiled chunks) of the fast path's Loop.run, a 50 mm step: the loop as it runs
    (its frames in compiled chunks, ``ballplate.chunked``) and, interleaved with it, the
    same run frame by frame (``Loop.chunked = False``)."""
    from ballplate.control.estimate import BallEstimator
    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    params = RigParams()
    runs, single, share = [], [], []
    for rep in range(REPEATS + 1):
        for chunked in (True, False):
            rig = SimulatedRig(params, seed=rep, render=False)
            loop = Loop(rig, rig, make_controller("default", params), TruthLocator(seed=rep),
                        params, estimator=BallEstimator(params))
            loop.chunked = chunked
            wall, cpu = _timed(lambda loop=loop: loop.run(
                Step((0.0, 0.0), (0.05, 0.05), 1.0), duration))
            if not rep:  # the first runs warm the JIT and the caches
                continue
            if chunked:
                runs.append((duration / wall, duration / cpu))
                share.append(loop.chunk_frames / loop.rows)
            else:
                single.append(duration / cpu)
    return (*_median(runs), statistics.median(single), statistics.median(share))


def _pd(out: np.ndarray) -> tuple[float, float]:
    """Volts from a cascaded PD on ``Plant.step_read``'s output (bench/bench_plant.py's law)."""
    x, y, vx, vy, ta, tb, ra, rb = out[:8].tolist()
    beta_ref = -0.5 * x - 0.6 * vx
    alpha_ref = 0.5 * y + 0.6 * vy
    return (min(max(50.0 * (alpha_ref - ta) - 2.0 * ra, -10.0), 10.0),
            min(max(50.0 * (beta_ref - tb) - 2.0 * rb, -10.0), 10.0))


def rollout_speed(seconds: float = 5.0) -> tuple[float, float]:
    """(sim s per wall s of the plant's calls, per CPU s of the whole loop, the PD law
    included) of one rollout stepped and read every physics step (1 ms)."""
    from ballplate.model.params import RigParams
    from ballplate.model.sim import Plant

    params = RigParams()
    runs = []
    for rep in range(REPEATS + 1):
        plant = Plant(params, seed=1, ball_pos=(0.04, -0.03))
        n = int(round(seconds * params.rates.physics_hz)) if rep else 100
        clock = time.perf_counter
        t_plant = 0.0
        v = (0.0, 0.0)
        c0 = time.process_time()
        for _ in range(n):
            w0 = clock()
            out = plant.step_read(v, 1)
            t_plant += clock() - w0
            v = _pd(out)
        cpu = time.process_time() - c0
        if plant.status != "ok":
            raise RuntimeError(f"benchmark rollout ended early: {plant.status}")
        if rep:
            runs.append((plant.t / t_plant, plant.t / cpu))
    return _median(runs)


def batch_speed(parallel: bool, n: int = 1000, seconds: float = 2.0) -> tuple[float, float]:
    """(total sim s per wall s, per CPU s) of ``n`` rollouts, ``step(v, 10)`` at 100 Hz."""
    from ballplate.model.params import RigParams
    from ballplate.model.sim import BatchPlant

    params = RigParams()
    rng = np.random.default_rng(0)
    start = rng.uniform(-0.05, 0.05, (n, 2))
    volts = rng.uniform(-0.5, 0.5, (n, 2))
    runs = []
    for rep in range(REPEATS + 1):
        batch = BatchPlant(params, n, seed=0, ball_pos=start, parallel=parallel)
        calls = int(round(seconds * params.rates.physics_hz / 10)) if rep else 2
        wall, cpu = _timed(lambda b=batch, c=calls: [b.step(volts * (-1) ** k, 10)
                                                     for k in range(c)])
        if rep:
            total = float(np.sum(batch.t))
            runs.append((total / wall, total / cpu))
    return _median(runs)


def simulate_wall(duration: float = 600.0) -> tuple[float, float]:
    """(wall s, CPU s of the child) of ``ballplate simulate`` for ``duration`` s, a fresh
    process (imports, calibration, the run, its folder and plots)."""
    import resource
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    exe = Path(sys.executable).with_name("ballplate")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ballplate"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([*cmd, "simulate", "--target", "50,50", "--duration", str(duration),
                        "--out", str(Path(tmp) / "run")], check=True, capture_output=True)
        wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _load() -> str:
    return f"{os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "-"


def _x(fig: tuple[float, ...] | None, unit: str = "x") -> str:
    if fig is None:
        return "not installed"
    frame = f"; median frame {fig[2]:,.0f}{unit}" if len(fig) > 2 else ""
    return f"{fig[0]:,.0f}{unit} ({fig[1]:,.0f}{unit}{frame})"


ROWS = ("parallel", "camera", "fast", "rollout", "batch", "simulate")
"""The rows, in order (``--only NAME`` runs one; MuJoCo's anchor runs with every row)."""


def _anchor() -> tuple[float, float] | None:
    """MuJoCo's one rollout: the medians of :data:`ANCHOR_RUNS` runs (None without it)."""
    runs = [bench_mujoco.single(2.0) for _ in range(ANCHOR_RUNS)]
    return None if runs[0] is None else _median(runs)


def main(only: str | None = None) -> None:
    # (what, figure, target, target value, a wall-time target, MuJoCo, load, the figure's
    # value): the verdicts are taken below, once the anchor is known
    rows: list[tuple[str, str, str, float, bool, str, str, float]] = []
    want = set(ROWS) if only is None else {only}
    if "parallel" in want:  # the threaded batch first, on every core; then one core
        par = batch_speed(parallel=True)
        cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                 else os.cpu_count())
        rows.append((f"1000 rollouts, BatchPlant(parallel=True), "
                     f"{os.environ['NUMBA_NUM_THREADS']} threads on {cores} cores: total sim s"
                     " / wall s", _x(par, ""), ">= 20,000", 20000.0, False, "-", _load(),
                     par[0]))
    pin_one_core()
    mj_one = _anchor()
    mj_batch = bench_mujoco.batch()
    load_mj = _load()
    scale = host_scale(None if mj_one is None else mj_one[0])
    if "camera" in want:
        cam = loop_speed(vision=True)
        rows.append(("camera in the loop (50 fps rendered + detected, 500 Hz inner, 1 kHz "
                     "physics)", _x(cam), ">= 100x", 100.0, False, "-", _load(), cam[0]))
    if "fast" in want:
        fast = fast_speed()
        rows.append(("fast path (SimulatedRig(render=False), TruthLocator, the same Loop; "
                     "its frames in compiled chunks)",
                     f"{fast[0]:,.0f}x ({fast[1]:,.0f}x; frame by frame {fast[2]:,.0f}x; "
                     f"{100 * fast[3]:.0f} % in chunks)", ">= 1,000x", 1000.0, False, "-",
                     _load(), fast[0]))
    if "rollout" in want:
        one = rollout_speed()
        rows.append(("one rollout read every 1 ms (Plant.step_read(v, 1); 1 kHz RK4)", _x(one),
                     ">= 500x", 500.0, False, _x(mj_one), _load(), one[0]))
    if "batch" in want:
        ser = batch_speed(parallel=False)
        rows.append(("1000 rollouts stepped together, BatchPlant, one core: total sim s / "
                     "wall s", _x(ser, ""), ">= 20,000", 20000.0, False, _x(mj_batch, ""),
                     _load(), ser[0]))
    if "simulate" in want:
        wall, cpu = simulate_wall()
        rows.append(("`ballplate simulate --duration 600` (camera in the loop, drift watch), "
                     "fresh process: wall s (CPU s), one run", f"{wall:.1f} s ({cpu:.1f} s)",
                     "< 10 s", 10.0, True, "-", _load(), wall))
    print("(simulated s per wall s, per CPU s in brackets (loop rows: and the median frame's "
          "real-time factor); median of 3; MuJoCo: "
          f"bench/bench_mujoco.py, semi-implicit Euler, one thread, load {load_mj} when "
          f"it ran: one rollout {_x(mj_one)} (median of {ANCHOR_RUNS}), 1000 together "
          f"{_x(mj_batch, '')})")
    if scale is not None:
        print(f"(this host against issue 13's: MuJoCo's one rollout {mj_one[0]:,.0f}x here, "
              f"{MUJOCO_AT_TARGETS:,.0f}x there: x{scale:.2f}; 'on this host' is each target "
              "scaled by it)")
    head = ("what was measured", "figure (median)", "target", "on this host", "MuJoCo", "load",
            "met", "met here")
    table = [head]
    for what, fig, target, value, is_time, mj, load, got in rows:
        here = scaled(value, scale, is_time)
        met = got < value if is_time else got >= value
        met_here = None if here is None else (got < here if is_time else got >= here)
        shown = "-" if here is None else (f"< {here:,.1f} s" if is_time
                                          else f">= {here:,.0f}")
        table.append((what, fig, target, shown, mj, load, "yes" if met else "NO",
                      "-" if met_here is None else ("yes" if met_here else "NO")))
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]
    for k, r in enumerate(table):
        print(" | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            print("-" * (sum(widths) + 3 * (len(head) - 1)))


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=ROWS, help="run this row alone (and MuJoCo's anchor)")
    main(ap.parse_args().only)
