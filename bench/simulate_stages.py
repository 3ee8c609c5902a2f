"""Where a ``ballplate simulate`` spends its wall time, stage by stage (issue 13, "Speed").

Runs ``ballplate simulate --target 50,50 --duration D`` (default 600 s, the default rig,
camera in the loop, drift watch) in this process on one core, with each stage's
function wrapped by a wall-clock timer, and prints one row per stage: its exclusive time
(s, its own minus the stages it calls), calls, and ms per frame; then start-up (process
start to the first frame), the frames, and the end (the last frame to the summary and
the plots written), in wall and in CPU time (``time.process_time``).  The timers add ~1
us a wrapped call (~15 a frame), so the total is a little above ``bench_speed.py --only
simulate``'s, and a stage of many short calls (the drift watch's Python, the estimator's
wrappers) reads several times what it costs alone; the stage figures are wall time on a
shared machine, so the load (``os.getloadavg``, 1 min) is printed with them.

What the start-up and the end are (measured on the default rig, ~0.85 s and ~1.0 s of CPU):
the start-up is mostly numba's (its import ~0.2 s; the first compiled function loaded from
the cache ~0.45 s, numba's type registries and LLVM set up once; every further one ~5 ms),
then the other imports (OpenCV, SciPy) and the plan (the LQR design's step response, the
view check, the calibration from its disk cache: a few ms each once numba is up); the end
is mostly the three plots (matplotlib's import ~0.3 s, drawing and writing the PNGs ~0.5
s, re-reading ``log.csv`` for them ~0.1 s) and the metrics (``step_metrics`` reads the log
too).  ``PYTHONDONTWRITEBYTECODE=1`` (the package's modules compiled from source at every
start; the installed libraries keep their own ``.pyc``) costs ~0.05-0.1 s of CPU a start:
``simulate --duration 2``, 4 runs each way interleaved, load 9, 1.81-2.16 s against
1.71-2.19 s with a warm ``PYTHONPYCACHEPREFIX``.  Run as
``python bench/simulate_stages.py [--duration S] [--kernels] [--fast] [--log] [--plots
RUN_DIR] [--fused [--camera]] [--drift] [--chunks]`` (not part
of ``make bench``: it wraps the package's functions in its own process).

``--kernels`` also lists every compiled (numba) function the run loads, in the order of
their first calls, with the wall time of each load from numba's cache (or compile, on a
fresh cache): a kernel loads on its first call, not at import, so a kernel a run never
calls costs it nothing.  The first load carries numba's one-time set-up (its type
registries, LLVM, and its BLAS check, which imports SciPy's linear algebra).

``--fast``: the fast path instead (``bench_speed.py --only fast``'s run: the same
:class:`~ballplate.loop.Loop` on ``SimulatedRig(render=False)`` with
:class:`~ballplate.loop.TruthLocator` and the default controller, a 50 mm step, default
60 s), its stages (:data:`FAST_STAGES`) timed in the thread's CPU time
(``time.thread_time``, steadier under load than the wall clock; each timer costs ~0.3-1
us a call, printed as ``timer (per call)`` and not taken off the figures), in us per frame.

``--fused``: the fast path (``--camera``: camera in the loop) with and without the
loop's fused frame (``Loop.fused``, :mod:`ballplate.control.fused`: the estimator's
update and prediction and the LQR in one compiled call), runs of each interleaved in
this process, thread CPU time per frame (median of ``--repeats``, default 7).

``--chunks``: the fast path with its frames in compiled chunks (``Loop.chunked``,
:mod:`ballplate.chunked`: many frames a compiled call) and frame by frame (the fused
frame), runs of each interleaved, thread CPU time per frame (median of ``--repeats``);
``--fast`` and ``--fused`` run frame by frame (their stages are a frame's).

``--plots RUN_DIR``: the end's plots alone, on a copy of a run folder's ``log.csv`` (e.g.
of ``ballplate simulate --duration 600 --out RUN_DIR``): matplotlib's import, then
``plot_run`` 3 times, split into ``tight_layout``, ``savefig`` (the drawing and the PNG)
and the rest, CPU time.  Measured on a 600 s run (30,000 rows, drawn from every 6th), load
10: import 0.41 s, plot_run 0.56-0.64 s (tight_layout 0.12-0.20, savefig 0.32-0.33, the
rest 0.11; the log's columns re-read alone 0.05); the PNG's compression is not where the
time goes (zlib level 1 or 3 instead of 6: the same pixels, 0.33 / 0.29 s against 0.31 s).

``--drift``: one drift check (:class:`~ballplate.vision.drift.DriftWatch`) piece by
piece: the checks of a seeded camera-in-the-loop run (default 6 s, a 50 mm step, seed 3)
captured as the loop makes them (its frames, tilts and ball pixels), then each piece run
again over all of them, ``--repeats`` rounds (default 7), CPU time (``time.process_time``),
the median round in us a check: the whole check, the marker windows asked for, the
search squares drawn and pasted (``_from_windows``: the renderer's ``paint.into``), the
marker search (``detect_markers``) and ``_measure`` on the pasted squares.  Taken again
over the same frames the pieces find the noise bank and the canvas warm in the caches:
in a run each check costs more (~330 us a check against ~230 here, thread CPU time, load
1.2).

``--log``: ``RunRecorder.write`` alone: the rows of a fast-path run (default 60 s, 3,000
rows of the loop's 22 columns) kept in memory, then written to a new run folder 7 times,
each timed in CPU time (``time.process_time``), the median in us a row.  Most of it is
``repr`` of ~20 floats (Python's shortest round-trip text, ~0.35 us each), which the
byte-identical log keeps.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()
C0 = time.process_time()  # the process's CPU time so far (the interpreter's start-up not in it)

import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from _table import pin_one_core  # noqa: E402

STAGES = (  # (module, owner, function, label): what each stage's timer wraps
    ("ballplate.experiments", None, "calibrated_camera", "calibration (cached on disk)"),
    ("ballplate.experiments", None, "step_metrics", "metrics (step_metrics)"),
    ("ballplate.experiments", None, "close_recorder", "end: summary.json and the plots"),
    ("ballplate.loop", "Loop", "step", "loop: Loop.step's own"),
    ("ballplate.loop", "Loop", "_command", "loop: command (+ limits)"),
    ("ballplate.loop", "Loop", "_row", "loop: the row"),
    ("ballplate.loop", "Loop", "_next_window", "loop: next window"),
    ("ballplate.rig.simulated", "SimulatedRig", "read", "camera: SimulatedRig.read's own"),
    ("ballplate.rig.simulated", "SimulatedBoard", "run_to", "board and plant (run_to)"),
    ("ballplate.vision.render", "Renderer", "render", "render: the ball window"),
    ("ballplate.vision.render", "Renderer", "render_windows",
     "render: ball + 9 marker windows (checked frames)"),
    ("ballplate.loop", "VisionLocator", "locate", "locator's own"),
    ("ballplate.loop", "VisionLocator", "roi", "locator: window"),
    ("ballplate.vision.detect", "BallDetector", "detect", "detect the ball"),
    ("ballplate.vision.localize", None, "locate_ball", "locate the ball (eq. 12-14)"),
    ("ballplate.vision.drift", "DriftWatch", "windows", "drift: marker windows"),
    ("ballplate.vision.drift", "DriftWatch", "check", "drift: check's own"),
    ("ballplate.vision.drift", "DriftWatch", "_from_windows", "drift: windows pasted"),
    ("ballplate.vision.drift", "DriftWatch", "_measure", "drift: measure's own"),
    ("ballplate.vision.detect", None, "detect_markers", "drift: marker search"),
    ("ballplate.control.estimate", "BallEstimator", "update", "estimator: update"),
    ("ballplate.control.estimate", "BallEstimator", "estimate", "estimator: estimate"),
    ("ballplate.control.estimate", "BallEstimator", "predict", "estimator: predict"),
    ("ballplate.control.estimate", "BallEstimator", "record_tilt", "estimator: record_tilt"),
    ("ballplate.control.estimate", "BallEstimator", "tilt_at", "estimator: tilt_at"),
    ("ballplate.control.lqr", "LQRController", "update", "controller (LQR)"),
    ("ballplate.rig.record", "RunRecorder", "write", "log: RunRecorder.write"),
)


FAST_STAGES = (  # the fast path's per-frame pieces (module, owner, function, label)
    ("ballplate.loop", "Loop", "step", "loop: Loop.step's own"),
    ("ballplate.loop", "Loop", "_command", "loop: command's own"),
    ("ballplate.loop", "Loop", "_limit", "loop: limits"),
    ("ballplate.loop", "Loop", "_watch", "loop: watch (alarms)"),
    ("ballplate.loop", "Loop", "_row", "loop: the row"),
    ("ballplate.results", "SignalBuffer", "append", "loop: the row kept (SignalBuffer)"),
    ("ballplate.loop", "TruthLocator", "locate", "locator (truth + noise)"),
    ("ballplate.control.reference", "Step", "__call__", "reference (Step)"),
    ("ballplate.rig.simulated", "SimulatedRig", "read", "rig: read's own"),
    ("ballplate.rig.simulated", "SimulatedRig", "command_tilt", "rig: command_tilt"),
    ("ballplate.rig.simulated", "SimulatedRig", "measured_tilt", "rig: measured_tilt"),
    ("ballplate.rig.simulated", "SimulatedBoard", "run_to", "board: run_to's own"),
    ("ballplate.rig.simulated", "SimulatedBoard", "fast_periods", "board: fast_periods"),
    ("ballplate.rig.simulated", "SimulatedBoard", "_run_compiled",
     "board: pack, unpack, captures"),
    ("ballplate.rig.board_kernel", None, "board_run", "board: board_run (compiled)"),
    ("ballplate.rig.simulated", "FrameClock", "delivery_tick", "board: delivery tick"),
    ("ballplate.control.estimate", "BallEstimator", "update", "estimator: update"),
    ("ballplate.control.estimate", "BallEstimator", "estimate", "estimator: estimate"),
    ("ballplate.control.estimate", "BallEstimator", "record_tilt", "estimator: record_tilt"),
    ("ballplate.control.lqr", "LQRController", "update", "controller (LQR)"),
    ("ballplate.control.fused", "FusedFrame", "frame", "fused frame's own (estimator + LQR)"),
    ("ballplate.control.fused", None, "_frame_nb", "fused frame: _frame_nb (compiled)"),
    ("ballplate.control.estimate", "BallEstimator", "kernel_updated",
     "fused frame: estimator bookkeeping"),
)


def _wrap(acc: dict, stack: list, owner, name: str, label: str,
          clock=time.perf_counter) -> None:
    """Replace ``owner.name`` by a timer adding its exclusive ``clock()`` time (default the
    wall clock) to ``acc[label]``."""
    fn = getattr(owner, name)

    def timed(*args, **kwargs):
        t = clock()
        stack.append(0.0)
        try:
            return fn(*args, **kwargs)
        finally:
            dt = clock() - t
            inner = stack.pop()
            entry = acc.setdefault(label, [0.0, 0])
            entry[0] += dt - inner
            entry[1] += 1
            if stack:
                stack[-1] += dt

    setattr(owner, name, timed)


def _watch_kernels(loads: list) -> None:
    """Append ``(label, s)`` to ``loads`` for every numba dispatcher's compile (a load from
    its cache, or a compile), timed inclusive of the kernels it compiles in turn."""
    from numba.core.dispatcher import Dispatcher

    compile_ = Dispatcher.compile

    def timed(self, sig):
        if sig in self.overloads or tuple(sig) in self.overloads:
            return compile_(self, sig)
        t = time.perf_counter()
        try:
            return compile_(self, sig)
        finally:
            loads.append((f"{self.py_func.__module__}.{self.py_func.__qualname__}",
                          time.perf_counter() - t))

    Dispatcher.compile = timed


def main(duration: float = 600.0, kernels: bool = False) -> None:
    import contextlib
    import importlib
    import io

    pin_one_core()
    loads: list[tuple[str, float]] = []
    if kernels:
        _watch_kernels(loads)
    acc: dict[str, list] = {}
    stack: list[float] = []
    marks: dict[str, float] = {}
    import ballplate.cli as cli
    from ballplate import loop

    for mod, owner, name, label in STAGES:
        m = importlib.import_module(mod)
        _wrap(acc, stack, m if owner is None else getattr(m, owner), name, label)
    step = loop.Loop.step

    def marked(self, *args, **kwargs):
        if "first" not in marks:
            marks["first"], marks["first_cpu"] = time.perf_counter(), time.process_time()
        try:
            return step(self, *args, **kwargs)
        finally:
            marks["last"], marks["last_cpu"] = time.perf_counter(), time.process_time()

    loop.Loop.step = marked
    tmp = tempfile.mkdtemp()
    try:
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # the run's own report
                cli.main(["simulate", "--target", "50,50", "--duration", str(duration),
                          "--out", str(Path(tmp) / "run"), "--quiet"], standalone_mode=False)
        except SystemExit as exc:
            if exc.code:
                raise
        total = time.perf_counter() - T0
        cpu = time.process_time() - C0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    frames = acc["loop: Loop.step's own"][1]
    print(f"`ballplate simulate --duration {duration:g}` in-process, one core, load "
          f"{os.getloadavg()[0]:.1f}: {frames} frames, {total:.2f} s wall; start-up (process "
          f"start to the first frame) {marks['first'] - T0:.2f} s, frames "
          f"{marks['last'] - marks['first']:.2f} s, end {T0 + total - marks['last']:.2f} s; "
          f"CPU time (steadier under load): {cpu:.2f} s, start-up {marks['first_cpu'] - C0:.2f}"
          f" s, frames {marks['last_cpu'] - marks['first_cpu']:.2f} s, end "
          f"{C0 + cpu - marks['last_cpu']:.2f} s")
    rows = sorted(acc.items(), key=lambda kv: -kv[1][0])
    w = max(len(k) for k, _ in rows)
    print(f"{'stage (exclusive wall time)':<{w}} | {'s':>7} | {'calls':>7} | ms / frame")
    print("-" * (w + 34))
    for label, (s, n) in rows:
        print(f"{label:<{w}} | {s:7.3f} | {n:7d} | {s / frames * 1e3:10.4f}")
    rest = total - sum(s for s, _ in acc.values())
    print(f"{'the rest (imports, set-up, the CLI)':<{w}} | {rest:7.3f} | {'':>7} | "
          f"{rest / frames * 1e3:10.4f}")
    if kernels:
        print(f"\n{len(loads)} compiled functions loaded (first call order), "
              f"{sum(s for _, s in loads):.3f} s wall in all:")
        for label, s in loads:
            print(f"  {s * 1e3:8.1f} ms  {label}")


def fast(duration: float = 60.0) -> None:
    """The fast path's stages, us of thread CPU time per frame (see the module's ``--fast``)."""
    import importlib

    from ballplate.control.estimate import BallEstimator
    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    pin_one_core()
    params = RigParams()

    def run(seed: int, d: float) -> tuple[Loop, float]:
        rig = SimulatedRig(params, seed=seed, render=False)
        loop = Loop(rig, rig, make_controller("default", params), TruthLocator(seed=seed),
                    params, estimator=BallEstimator(params))
        loop.chunked = False  # the stages of a frame: frame by frame
        c = time.thread_time()
        loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), d)
        return loop, time.thread_time() - c

    run(0, 2.0)  # the JIT and the caches warmed, untimed
    bare, cpu_bare = run(1, duration)  # the same run without the timers
    acc: dict[str, list] = {}
    stack: list[float] = []
    for mod, owner, name, label in FAST_STAGES:
        m = importlib.import_module(mod)
        _wrap(acc, stack, m if owner is None else getattr(m, owner), name, label,
              clock=time.thread_time)
    loop, cpu = run(1, duration)
    frames = loop.rows
    probe: dict[str, list] = {}

    class _Probe:
        def nothing(self) -> None:
            pass

    _wrap(probe, [], _Probe, "nothing", "timer", clock=time.thread_time)
    p = _Probe()
    for _ in range(frames):
        p.nothing()
    print(f"fast path, {duration:g} s ({frames} frames), one core, load "
          f"{os.getloadavg()[0]:.1f}: without the timers {cpu_bare / bare.rows * 1e6:.1f} us "
          f"of CPU a frame ({duration / cpu_bare:.0f}x real time per CPU s), with them "
          f"{cpu / frames * 1e6:.1f} us")
    rows = sorted(acc.items(), key=lambda kv: -kv[1][0])
    w = max(len(k) for k, _ in rows)
    print(f"{'stage (exclusive thread CPU time)':<{w}} | {'calls':>7} | us / frame")
    print("-" * (w + 24))
    for label, (s, n) in rows:
        print(f"{label:<{w}} | {n:7d} | {s / frames * 1e6:10.2f}")
    print(f"{'timer (per call)':<{w}} | {'':>7} | {probe['timer'][0] / frames * 1e6:10.2f}")


def log_rows(duration: float = 60.0, repeats: int = 7) -> None:
    """``RunRecorder.write`` alone, us of CPU time a row (see the module's ``--log``)."""
    import statistics

    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.record import RunRecorder
    from ballplate.rig.simulated import SimulatedRig

    pin_one_core()
    params = RigParams()
    rig = SimulatedRig(params, seed=1, render=False)
    loop = Loop(rig, rig, make_controller("default", params), TruthLocator(seed=1), params)
    rows: list[dict] = []
    loop._observers.append(type("_Keep", (), {"observe": staticmethod(rows.append)})())
    loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), duration)
    tmp = tempfile.mkdtemp()
    per_row = []
    try:
        for k in range(repeats):
            rec = RunRecorder(Path(tmp) / f"r{k}", plots=False)
            write = rec.write
            c = time.process_time()
            for row in rows:
                write(row)
            per_row.append((time.process_time() - c) / len(rows) * 1e6)
            rec.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"RunRecorder.write, {len(rows)} rows of a fast-path run ({len(rows[0])} columns), "
          f"one core, load {os.getloadavg()[0]:.1f}: median {statistics.median(per_row):.2f} us "
          f"of CPU a row (min {min(per_row):.2f}, max {max(per_row):.2f}, {repeats} repeats; "
          "the per-row write to the operating system included)")


def fused_ab(duration: float = 20.0, repeats: int = 7, vision: bool = False) -> None:
    """The loop with and without its fused frame (``Loop.fused``), interleaved in this
    process: thread CPU time per frame, the median of ``repeats`` each (see ``--fused``)."""
    import statistics

    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.experiments import calibrated_camera
    from ballplate.loop import Loop, TruthLocator, VisionLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    pin_one_core()
    params = RigParams()
    camera = calibrated_camera(params, 0)[0] if vision else None

    def run(fused: bool, seed: int, d: float) -> float:
        rig = SimulatedRig(params, seed=seed, render=vision)
        locator = VisionLocator(camera, params) if vision else TruthLocator(seed=seed)
        loop = Loop(rig, rig, make_controller("default", params), locator, params)
        loop.chunked = False  # the fused frame against the general one, frame by frame
        if not fused:
            loop.fused = False
        c = time.thread_time()
        loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), d)
        return (time.thread_time() - c) / loop.rows * 1e6

    run(True, 0, 2.0)  # the JIT and the caches warmed, untimed
    run(False, 0, 2.0)
    us: dict[bool, list[float]] = {False: [], True: []}
    for k in range(repeats):
        for fused in (False, True) if k % 2 == 0 else (True, False):
            us[fused].append(run(fused, k + 1, duration))
    period = params.camera.period
    what = "camera in the loop" if vision else "fast path"
    print(f"{what}, {duration:g} s runs, {repeats} of each interleaved, one core, load "
          f"{os.getloadavg()[0]:.1f} (thread CPU time per frame, median [min, max]):")
    for fused in (False, True):
        m = statistics.median(us[fused])
        print(f"  Loop.fused = {fused!s:<5}: {m:6.1f} us [{min(us[fused]):.1f}, "
              f"{max(us[fused]):.1f}] -> {period / (m * 1e-6):,.0f}x real time per CPU s")


def drift_check(duration: float = 6.0, repeats: int = 7) -> None:
    """One drift check piece by piece, CPU time over the checks of a run (see ``--drift``)."""
    import statistics

    import numpy as np

    import ballplate.vision.drift as drift
    from ballplate.control.reference import Step
    from ballplate.experiments import run_closed_loop
    from ballplate.model.params import RigParams
    from ballplate.vision.detect import detect_markers

    pin_one_core()
    params = RigParams()
    caps: list = []
    check = drift.DriftWatch.check

    def capture(self, loop, frame, tilt, ball_uv=None):
        if loop.t_run > 1.0:  # past the start (the step's first second)
            caps.append((loop.locator, frame, np.array(tilt),
                         None if ball_uv is None else np.array(ball_uv)))
        return check(self, loop, frame, tilt, ball_uv)

    drift.DriftWatch.check = capture
    try:
        run_closed_loop(params, "default", Step((0.0, 0.0), (0.05, 0.05)), (0.0, 0.0),
                        duration, seed=3)
    finally:
        drift.DriftWatch.check = check

    class Quiet:  # what check needs of the loop; no check of a steady run raises alarms
        def __init__(self, locator) -> None:
            self.locator, self.t_run = locator, 0.0

        def alarm(self, kind: str, message: str) -> None:
            raise RuntimeError(f"unexpected alarm {kind}: {message}")

        stop = alarm

    loop = Quiet(caps[0][0])
    cam = loop.locator.camera
    watch = drift.DriftWatch(params)
    search = watch.config.search_px
    pasted = [watch._from_windows(cam, f, t).copy() for _, f, t, _ in caps]
    seen = [drift._markers_seen(params, cam, t) for _, _, t, _ in caps]
    pieces = {
        "the whole check": lambda k: watch.check(loop, caps[k][1], caps[k][2], caps[k][3]),
        "marker windows asked for (windows)": lambda k: watch.windows(cam, caps[k][2]),
        "squares drawn and pasted (_from_windows)":
            lambda k: watch._from_windows(cam, caps[k][1], caps[k][2], seen[k][1]),
        "marker search, 9 squares (detect_markers)":
            lambda k: detect_markers(pasted[k], seen[k][1], search_radius=search),
        "measure (ball's markers dropped, search)":
            lambda k: watch._measure(cam, pasted[k], *seen[k], caps[k][3]),
    }
    us: dict[str, list[float]] = {name: [] for name in pieces}
    for _ in range(repeats):
        for name, piece in pieces.items():
            c = time.process_time()
            for k in range(len(caps)):
                piece(k)
            us[name].append((time.process_time() - c) / len(caps) * 1e6)
    print(f"one drift check, {len(caps)} checks of a {duration:g} s run, {repeats} rounds, "
          f"one core, load {os.getloadavg()[0]:.1f} (CPU time, median round [min, max]):")
    for name, v in us.items():
        print(f"  {name:<42} {statistics.median(v):7.1f} us [{min(v):.1f}, {max(v):.1f}]")
def chunks_ab(duration: float = 20.0, repeats: int = 7) -> None:
    """The fast path with its frames in compiled chunks (``Loop.chunked``,
    :mod:`ballplate.chunked`) and frame by frame (with the fused frame), interleaved in
    this process: thread CPU time per frame, the median of ``repeats`` each, and the
    share of the frames the chunks ran (see ``--chunks``)."""
    import statistics

    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    pin_one_core()
    params = RigParams()
    share: list[float] = []

    def run(chunked: bool, seed: int, d: float) -> float:
        rig = SimulatedRig(params, seed=seed, render=False)
        loop = Loop(rig, rig, make_controller("default", params), TruthLocator(seed=seed),
                    params)
        loop.chunked = chunked
        c = time.thread_time()
        loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), d)
        if chunked:
            share.append(loop.chunk_frames / loop.rows)
        return (time.thread_time() - c) / loop.rows * 1e6

    run(True, 0, 2.0)  # the JIT and the caches warmed, untimed
    run(False, 0, 2.0)
    share.clear()
    us: dict[bool, list[float]] = {False: [], True: []}
    for k in range(repeats):
        for chunked in (False, True) if k % 2 == 0 else (True, False):
            us[chunked].append(run(chunked, k + 1, duration))
    period = params.camera.period
    print(f"fast path, {duration:g} s runs, {repeats} of each interleaved, one core, load "
          f"{os.getloadavg()[0]:.1f} (thread CPU time per frame, median [min, max]; "
          f"{100 * statistics.median(share):.1f} % of the frames in chunks):")
    for chunked in (False, True):
        m = statistics.median(us[chunked])
        print(f"  Loop.chunked = {chunked!s:<5}: {m:6.1f} us [{min(us[chunked]):.1f}, "
              f"{max(us[chunked]):.1f}] -> {period / (m * 1e-6):,.0f}x real time per CPU s")


def plot_phases(run_dir: str, repeats: int = 3) -> None:
    """The end's plots of a run folder, phase by phase, in CPU time (see ``--plots``)."""
    import statistics

    pin_one_core()
    c = time.process_time()
    import matplotlib.backends.backend_agg  # noqa: F401 - the import timed
    from matplotlib.figure import Figure  # noqa: F401
    c_mpl = time.process_time() - c
    import ballplate.plots as plots
    from ballplate.results import RunResult

    src = Path(run_dir)
    tmp = Path(tempfile.mkdtemp())
    acc: dict[str, list[float]] = {"read": [], "tight_layout": [], "savefig": [], "all": []}
    save = plots._save

    def timed_save(fig, path, times):
        t = time.process_time()
        fig.tight_layout()
        times[0] += time.process_time() - t
        t = time.process_time()
        fig.savefig(path, dpi=110)
        times[1] += time.process_time() - t
        return path

    try:
        for name in ("log.csv", "config.toml", "summary.json"):
            if (src / name).exists():
                shutil.copy(src / name, tmp / name)
        rows = len(RunResult.from_run_dir(tmp))
        for _ in range(repeats):
            t = time.process_time()
            res = RunResult.from_run_dir(tmp)
            res.read(list(res.names), every=max(1, -(-len(res) // 5000)))
            acc["read"].append(time.process_time() - t)
            times = [0.0, 0.0]
            plots._save = lambda fig, path, times=times: timed_save(fig, path, times)
            t = time.process_time()
            plots.plot_run(tmp)
            acc["all"].append(time.process_time() - t)
            acc["tight_layout"].append(times[0])
            acc["savefig"].append(times[1])
    finally:
        plots._save = save
        shutil.rmtree(tmp, ignore_errors=True)
    med = {k: statistics.median(v) for k, v in acc.items()}
    print(f"plots of {src} ({rows} rows), one core, load {os.getloadavg()[0]:.1f}, CPU s "
          f"(median of {repeats}): matplotlib's import {c_mpl:.3f} (once); plot_run "
          f"{med['all']:.3f}: tight_layout {med['tight_layout']:.3f}, savefig (draw + PNG) "
          f"{med['savefig']:.3f}, the rest (the log re-read, the figures) "
          f"{med['all'] - med['tight_layout'] - med['savefig']:.3f}; the log's columns "
          f"re-read alone {med['read']:.3f}")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated s (default 600; with --fast 60)")
    ap.add_argument("--fast", action="store_true", help="the fast path's stages instead")
    ap.add_argument("--log", action="store_true",
                    help="RunRecorder.write alone, us of CPU a row (default 60 s of rows)")
    ap.add_argument("--kernels", action="store_true",
                    help="also list the compiled functions loaded, with each load's time")
    ap.add_argument("--fused", action="store_true",
                    help="the loop with and without its fused frame (Loop.fused), "
                         "interleaved: us of thread CPU a frame (default 20 s runs; with "
                         "--camera, camera in the loop)")
    ap.add_argument("--camera", action="store_true", help="with --fused: camera in the loop")
    ap.add_argument("--chunks", action="store_true",
                    help="the fast path in compiled chunks (Loop.chunked) and frame by frame, "
                         "interleaved: us of thread CPU a frame (default 20 s runs)")
    ap.add_argument("--repeats", type=int, default=7,
                    help="with --fused, --chunks: runs of each; with --drift: rounds")
    ap.add_argument("--drift", action="store_true",
                    help="one drift check piece by piece, CPU time (--repeats rounds)")
    ap.add_argument("--plots", metavar="RUN_DIR",
                    help="the end's plots of this run folder alone, phase by phase, CPU s")
    args = ap.parse_args()
    if args.plots:
        plot_phases(args.plots)
    elif args.drift:
        drift_check(6.0 if args.duration is None else args.duration, args.repeats)
    elif args.chunks:
        chunks_ab(20.0 if args.duration is None else args.duration, args.repeats)
    elif args.fused:
        fused_ab(20.0 if args.duration is None else args.duration, args.repeats,
                 vision=args.camera)
    elif args.log:
        log_rows(60.0 if args.duration is None else args.duration)
    elif args.fast:
        fast(60.0 if args.duration is None else args.duration)
    else:
        main(600.0 if args.duration is None else args.duration, args.kernels)
