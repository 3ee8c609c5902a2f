"""One result type (ballplate.results): CSV round trips, the column registry, streaming from
disk, bounded memory over long runs, bounded statistics and the plots."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from ballplate import results
from ballplate.control.estimate import BallEstimator
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.errors import RecordError
from ballplate.experiments import step_metrics
from ballplate.loop import LOOP_COLUMNS, Loop, TruthLocator
from ballplate.model import sim
from ballplate.model.params import RigParams
from ballplate.results import (
    INSTANTS,
    SCHEMAS,
    TIMING_COLUMNS,
    RunningStats,
    RunResult,
    SignalBuffer,
)
from ballplate.rig.record import RunRecorder, load_log
from ballplate.rig.session import OpenRig, run_session
from ballplate.rig.simulated import SimulatedRig

P = RigParams()
IDEAL = P.ideal()
SRC = str(Path(__file__).resolve().parents[1] / "src")


class ListRecorder:
    """Keeps the rows in memory (a Recorder for the tests)."""

    def __init__(self):
        self.rows = []

    def write(self, row):
        self.rows.append(row)

    def close(self, summary=None):
        pass


def _loop(seed=0, recorder=None, start=(0.0, 0.0)):
    rig = SimulatedRig(P, seed=seed, ball_pos=start, render=False)
    loop = Loop(rig, rig, make_controller("default", P), TruthLocator(seed=seed + 1), P,
                estimator=BallEstimator(P), recorder=recorder)
    return loop, rig


def _session(tmp_path, duration, seed=0, recorder=True, progress=None):
    rig = SimulatedRig(P, seed=seed, render=False)
    opened = OpenRig(rig, rig, P, clock=lambda: rig.plant.t, wait=None, kind="simulator")
    ctl = make_controller("default", P)
    rec = RunRecorder(tmp_path / "session", plots=False) if recorder else None
    res = run_session(opened, lambda s, a, r: Loop(s, a, ctl, TruthLocator(seed=1), P,
                                                   recorder=r),
                      Step((0.0, 0.0), (0.03, -0.02), ctl.step_smooth_time), duration, rec,
                      progress=progress)
    return res, rec


STEP = Step((0.0, 0.0), (0.04, 0.03), 1.0)


# ---- CSV round trips ---------------------------------------------------------------------
def test_plant_rollout_round_trips_through_csv_with_units(tmp_path):
    res = sim.simulate_voltage(IDEAL, lambda t: (1.0, -0.5), 0.2, ball_pos=(0.01, 0.0))
    res.to_csv(tmp_path / "log.csv")
    back = RunResult.from_run_dir(tmp_path)
    assert back.kind == "plant" and back.names == res.names and len(back) == len(res) == 201
    for n in res.names:
        np.testing.assert_array_equal(back[n], res[n])  # exact: repr() of every float
        assert back.unit(n) == res.unit(n) and back.columns[n] == res.columns[n]
    assert res.unit("vx") == "m/s" and res.columns["vx"].header == "vx_m_s"
    assert back.status == "incomplete"  # a folder without summary.json: the run never closed


def test_loop_run_round_trips_through_csv(tmp_path):
    res = _loop(seed=3)[0].run(STEP, 1.0)
    assert res.kind == "loop" and res.names == LOOP_COLUMNS
    path = res.to_csv(tmp_path / "copy.csv")
    back = RunResult.from_run_dir(path)
    assert back.kind == "loop" and back.names == res.names and back.status == "ok"
    for n in res.names:
        np.testing.assert_array_equal(back[n], res[n])
        assert back.unit(n) == res.unit(n) and back.columns[n].instant == res.columns[n].instant
    np.testing.assert_array_equal(back.xy("ref"), res.xy("ref"))


def test_a_run_backed_by_its_log_has_the_numbers_of_a_run_in_memory(tmp_path):
    """Same seed, one run kept in memory, one streamed to disk and read back: identical."""
    mem = _loop(seed=5)[0].run(STEP, 2.0)
    rec = RunRecorder(tmp_path / "run", plots=False)
    loop, _ = _loop(seed=5, recorder=rec)
    disk = loop.run(STEP, 2.0, log=rec.path)
    assert disk.log_path == rec.path / "log.csv" and mem.log_path is None
    assert disk.names == mem.names and len(disk) == len(mem) == rec.rows == loop.rows
    assert disk.status == mem.status and disk.meta == mem.meta
    for n in mem.names:
        np.testing.assert_array_equal(disk[n], mem[n])
    assert step_metrics(disk, (0, 0), (0.04, 0.03)) == step_metrics(mem, (0, 0), (0.04, 0.03))
    rec.close({"status": "ok", "message": "done"})
    folder = RunResult.from_run_dir(rec.path)
    assert folder.status == "ok" and folder.message == "done"
    assert folder.meta["frames_logged"] == len(mem)


def test_from_run_dir_without_a_log_is_a_one_line_error(tmp_path):
    with pytest.raises(RecordError, match="cannot read the run log"):
        RunResult.from_run_dir(tmp_path / "nope")


def test_session_result_reads_the_log_with_the_timing_columns(tmp_path):
    res, rec = _session(tmp_path, 1.0)
    assert res.kind == "session" and res.status == "ok" and res.meta["exit_code"] == 0
    assert res.log_path == rec.path / "log.csv"
    assert set(TIMING_COLUMNS) <= set(res.names) and len(res) == res.meta["timing"]["frames"]
    again = RunResult.from_run_dir(rec.path)  # the kind is told by the header
    assert again.kind == "session" and again.meta["status"] == "ok"
    np.testing.assert_array_equal(again["proc_s"], res["proc_s"])
    # no recorder: the loop's rows, kept in memory
    mem, _ = _session(tmp_path, 1.0, recorder=False)
    assert mem.kind == "session" and mem.log_path is None and mem.names == LOOP_COLUMNS
    np.testing.assert_array_equal(mem["x_m"], res["x_m"])


# ---- the column registry ----------------------------------------------------------------
def _check_columns(kind, written):
    table = SCHEMAS[kind]
    missing = sorted(set(written) - set(table))
    assert not missing, f"{kind}: columns written without registry metadata: {missing}"
    for name in written:
        c = table[name]
        assert c.unit and c.description, (kind, name)
        assert c.instant in INSTANTS, (kind, name, c.instant)
    return set(written)


def test_every_column_written_has_unit_instant_and_description(tmp_path):
    """Meta-test: the loop, both plant rollouts and a rig session write only registered
    columns, and every registered column is written by one of them (no stale entries)."""
    rec = ListRecorder()
    _loop(recorder=rec)[0].run(STEP, 0.2)
    loop_cols = _check_columns("loop", rec.rows[0])
    assert list(rec.rows[0]) == list(SCHEMAS["loop"])  # the registry's order is the log's
    plant = _check_columns("plant", sim.simulate_voltage(IDEAL, lambda t: (0.1, 0.0), 0.01).names)
    plant |= _check_columns("plant", sim.simulate_tilt(
        IDEAL, lambda t: ((0.0, 0.01), (0, 0), (0, 0)), 0.01).names)
    assert plant == set(SCHEMAS["plant"]) and loop_cols == set(SCHEMAS["loop"])
    _, srec = _session(tmp_path, 0.2)
    header = list(load_log(srec.path))
    assert set(_check_columns("session", header)) == set(SCHEMAS["session"])
    # the CSV headers of every kind carry the unit the registry gives
    for table in SCHEMAS.values():
        for c in table.values():
            if c.unit in ("s", "m", "rad"):
                assert c.header.endswith("_" + c.unit), c
    # the loop's truth and detection hold at capture, estimate and reference at delivery
    cols = SCHEMAS["loop"]
    assert {cols[n].instant for n in ("x_m", "alpha_true_rad", "x_meas_m", "u_px")} == {"capture"}
    assert {cols[n].instant for n in ("t_s", "x_est_m", "x_ref_m", "alpha_rad")} == {"delivery"}
    assert cols["alpha_cmd_rad"].instant == "command"


# ---- streaming from disk ---------------------------------------------------------------------
def test_chunks_tail_and_every_k_th_row_match_the_arrays(tmp_path):
    rec = RunRecorder(tmp_path / "run", plots=False)
    loop, _ = _loop(seed=2, recorder=rec)
    disk = loop.run(STEP, 3.0, log=rec.path)
    mem = RunResult("loop", load_log(rec.path))
    for res in (disk, mem):
        parts = list(res.chunks(["t_s", "x_m"], rows=7))
        assert [len(p["t_s"]) for p in parts[:-1]] == [7] * (len(parts) - 1)
        np.testing.assert_array_equal(np.concatenate([p["x_m"] for p in parts]), mem["x_m"])
        np.testing.assert_array_equal(res.tail(5)["y_est_m"], mem["y_est_m"][-5:])
        np.testing.assert_array_equal(res.read(["t_s"], every=4)["t_s"], mem["t_s"][::4])
    assert len(disk.tail(10_000)["t_s"]) == len(mem)


def test_step_metrics_do_not_depend_on_the_chunking(tmp_path, monkeypatch):
    rec = RunRecorder(tmp_path / "run", plots=False)
    loop, _ = _loop(seed=1, recorder=rec)
    disk = loop.run(Step((0.0, 0.0), (0.05, 0.05), 1.0), 4.0, log=rec.path)
    whole = step_metrics(disk, (0, 0), (0.05, 0.05))
    circle = step_metrics(disk, (0, 0), (0.05, 0.05), period=1.0)
    for k in (1, 3, 64, 150):  # chunk edges inside and around the settling
        monkeypatch.setattr(results, "CHUNK_ROWS", k)
        assert step_metrics(disk, (0, 0), (0.05, 0.05)) == whole, k
        other = step_metrics(disk, (0, 0), (0.05, 0.05), period=1.0)
        assert other["tracking_rms_mm"] == pytest.approx(circle["tracking_rms_mm"], abs=1e-4)
    assert whole["settling_time_s"] is not None and whole["overshoot_pct"] >= 0


def test_a_log_being_written_is_read_as_a_snapshot_of_complete_rows(tmp_path):
    f = tmp_path / "log.csv"
    f.write_text("t_s,x_m\n0.0,0.001\n0.02,nan\n0.04,\n0.06,0.0")  # last line cut short
    res = RunResult.from_run_dir(f)
    assert len(res) == 3 and res.tail(1)["t_s"].tolist() == [0.04]
    np.testing.assert_array_equal(res["x_m"], [0.001, np.nan, np.nan])
    with f.open("a") as fh:
        fh.write("3\n0.08,0.004\n")
    assert len(RunResult.from_run_dir(f)) == 5
    np.testing.assert_array_equal(res["t_s"], [0.0, 0.02, 0.04])  # the first one is unchanged


def test_signal_buffer_keeps_the_rows_across_chunks():
    buf = SignalBuffer(("a", "b"), chunk_rows=3)
    for k in range(10):
        buf.append({"a": k, "b": -k} if k != 4 else {"a": k})
    out = buf.arrays()
    assert len(buf) == 10 and out["a"].tolist() == list(range(10)) and out["a"].flags.c_contiguous
    assert np.isnan(out["b"][4]) and out["b"][9] == -9


# ---- bounded memory -------------------------------------------------------------------------
_PEAK_SCRIPT = textwrap.dedent("""
    import json, resource, sys, tempfile
    from pathlib import Path
    from ballplate.experiments import close_recorder, make_recorder, simulate
    duration = float(sys.argv[1])
    with tempfile.TemporaryDirectory() as tmp:
        rec = make_recorder(Path(tmp) / "run", name="simulate")
        run = simulate((0.0, 0.0), (0.05, 0.05), duration=duration, seed=0, vision=False,
                       recorder=rec)
        close_recorder(rec, {"rows": [run.row], "status": run.result.status})  # + the plots
        frames = len(run.result)
    print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "frames": frames}))
""")


def _peak_mb(duration: float) -> dict:
    env = {**os.environ, "PYTHONPATH": SRC, "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(duration)], env=env,
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_long_run_peaks_within_30_mb_of_a_short_one():
    """Issue 8 item 6: the run of ``ballplate simulate`` (fast path: no rendering), its run
    folder, metrics and plots; peak RSS of a 300 s run within 30 MB of a 10 s run's.  With
    every row kept as a dict (0.65 GB per simulated hour) the 300 s run alone would add ~50 MB."""
    short, long = _peak_mb(10.0), _peak_mb(300.0)
    assert long["frames"] >= 300 * P.camera.fps - 2 and short["frames"] <= 10 * P.camera.fps + 2
    assert long["peak_mb"] - short["peak_mb"] < 30.0, (short, long)


def test_nothing_in_a_session_grows_per_frame(tmp_path):
    """Python heap (tracemalloc sees numpy's buffers too) at 10 s and at 40 s of a rig session
    on the simulator, with the recorder, the pacer's statistics, the estimator's tilt history,
    the simulated rig's captures and a progress bar: flat, not a few hundred bytes a frame."""
    from ballplate.cli import _Progress

    bar = _Progress(40.0, show=True)
    seen: dict[int, int] = {}

    def progress(t):
        bar(t)
        k = int(round(t / P.camera.period))
        if k in (500, 2000):
            seen[k] = tracemalloc.get_traced_memory()[0]

    tracemalloc.start()
    try:
        res, _ = _session(tmp_path, 40.0, progress=progress)
    finally:
        tracemalloc.stop()
        bar.close()
    assert res.status == "ok" and len(res) >= 2000
    growth = seen[2000] - seen[500]
    assert growth < 20_000, f"{growth} bytes over 1500 frames"  # old pacer lists: 190 kB


# ---- bounded statistics -------------------------------------------------------------------
def test_running_stats_exact_then_within_their_accuracy():
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.lognormal(-4.0, 0.6, 20000), np.zeros(50),
                             -rng.uniform(0, 1e-3, 30)])
    exact, approx = RunningStats(exact=100_000), RunningStats(exact=1000, rel=1e-3)
    for v in values:
        exact.add(v)
        approx.add(v)
    for p in (0, 1, 50, 90, 99, 100):
        ref = float(np.percentile(values, p))
        assert exact.quantile(p) == ref
        # the histogram: every order statistic within rel of itself, so the percentile too
        lo, hi = np.percentile(values, p, method="lower"), np.percentile(values, p, method="higher")
        tol = 1e-3 * max(abs(lo), abs(hi)) + 1e-15
        assert min(lo, hi) - tol <= approx.quantile(p) <= max(lo, hi) + tol, p
    assert exact.std() == float(np.std(values))
    assert approx.std() == pytest.approx(np.std(values), rel=1e-9)
    assert len(approx._pos) + len(approx._neg) < 5000  # bins in use, not values
    s = RunningStats()
    assert s.quantile(50) is None and s.std() is None
    s.add(float("nan"))
    s.add(1.0)
    assert s.quantile(50) == 1.0 and np.isnan(s.std())


# ---- plots ------------------------------------------------------------------------------------
def _is_png(path: Path) -> bool:
    from matplotlib.image import imread

    img = imread(path)
    return img.ndim == 3 and img.shape[0] > 100 and np.unique(img[..., 0]).size > 10


def test_plot_smoke_every_kind(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    plant = sim.simulate_tilt(IDEAL, lambda t: ((0.0, 0.01), (0, 0), (0, 0)), 0.5)
    (png,) = plant.plot(tmp_path / "plant.png")
    assert _is_png(png)
    loop = _loop()[0].run(STEP, 1.0)
    files = loop.plot(tmp_path / "loop", max_points=20)  # every 3rd row drawn
    assert sorted(p.name for p in files) == ["path.png", "tilt_t.png", "xy_t.png"]
    assert all(_is_png(p) for p in files)
    res, rec = _session(tmp_path, 0.5)
    assert all(_is_png(p) for p in res.plot(rec.path))
    empty = RunResult("loop", {})
    assert empty.plot(tmp_path) == []


def test_results_and_the_model_import_no_matplotlib():
    code = ("import sys, ballplate.results, ballplate.model.sim; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('matplotlib', 'cv2', 'serial')))")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": SRC},
                         check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "[]"


def test_bad_results_are_refused():
    with pytest.raises(ValueError, match="result kind"):
        RunResult("rollout", {})
    with pytest.raises(ValueError, match="one length"):
        RunResult("loop", {"t_s": np.zeros(3), "x_m": np.zeros(2)})
    res = RunResult("loop", {"t_s": np.zeros(2)})
    with pytest.raises(KeyError, match="no signal 'x_m'"):
        res["x_m"]
    with pytest.raises(KeyError, match="plant rollout has no 'meas'"):
        sim.simulate_tilt(IDEAL, lambda t: ((0.0, 0.0), (0, 0), (0, 0)), 0.01).xy("meas")
