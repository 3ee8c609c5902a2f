"""Faults injected into the simulated rig (ballplate.rig.faults): every registered kind
ends with the ball back on target or the plate level, a complete log and the alarms
saying what happened; same seed and faults, same run; no fault, the same bits.

Fast path (true capture-time position plus the estimator's noise) where the fault does
not need the picture; camera in the loop for occlusion and lighting.  The ball goes
from (0, 0) to (50, 50) mm (Table 2, row 1), 8 s, default controller.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.loop import Loop, TruthLocator, VisionLocator
from ballplate.model.params import RigParams
from ballplate.registry import faults
from ballplate.rig.faults import fault_cycle
from ballplate.rig.record import RunRecorder, load_log, load_summary
from ballplate.rig.simulated import SimulatedRig

BALLPLATE = str(Path(sys.executable).with_name("ballplate"))
TARGET = (0.05, 0.05)
DURATION = 8.0

# per registered kind: a spec and the alarms it must raise besides fault / fault_cleared /
# recovered, and whether it needs the camera in the loop
CASES = {
    "push": ("push:vx=300,vy=-200@4", set(), False),
    "latency": ("latency:ms=150@4+1", {"latency"}, False),
    # the loop waits for the next frame: it sees the gap, not a lost ball
    "drop": ("drop@4+1", {"frames_dropped"}, False),
    "occlusion": ("occlusion@4+1", {"ball_lost", "ball_found"}, True),
    "lighting": ("lighting:gain=0.3@4+2", set(), True),
    "serial-loss": ("serial-loss@4+0.5", {"board"}, False),
    "garbage": ("garbage:bytes=24,corrupt=0.5@4+1", {"board"}, False),
    "stall": ("stall:motor=2@1+1", {"motor"}, False),
    # camera in the loop with the drift watch: the knock seen and the pose re-estimated
    "camera-bump": ("camera-bump:pitch=1@4", {"camera_moved", "camera_corrected"}, "watch"),
}


def _run(specs, tmp_path=None, render=False, seed=0, plant_params=None, duration=DURATION,
         start=(0.0, 0.0), target=TARGET):
    """A loop run with faults; returns (result, rig, injector, recorder)."""
    belief = RigParams()
    rig = SimulatedRig(plant_params or belief, seed=seed, ball_pos=start, render=bool(render))
    inj = rig.inject_faults(specs)
    ctl = make_controller("default", belief)
    locator = (VisionLocator(rig.camera, belief) if render
               else TruthLocator(sigma=2.5e-4, seed=seed + 1))
    watch = None
    if render == "watch":  # the drift watch on, the locator with a calibrated camera
        from ballplate.experiments import calibrated_camera, drift_watch

        locator = VisionLocator(calibrated_camera(belief, 0)[0], belief)
        watch = drift_watch(belief)
    rec = RunRecorder(tmp_path / "run", plots=False) if tmp_path is not None else None
    loop = Loop(rig, rig, ctl, locator, belief, recorder=rec, watch=watch)
    res = loop.run(Step(start, target, smooth_time=ctl.step_smooth_time), duration,
                   log=rec.path if rec is not None else None)
    return res, rig, inj, rec


def test_every_registered_kind_has_a_case():
    assert set(CASES) == set(faults.names(aliases=False))


@pytest.mark.parametrize("kind", sorted(CASES))
def test_each_fault_recovers_with_a_complete_log_and_its_alarms(kind, tmp_path):
    spec, expected, render = CASES[kind]
    res, rig, inj, rec = _run([spec], tmp_path, render=render)
    rec.close({"status": res.status, "faults": inj.report()})
    assert res.status == "ok" and rig.status == "ok"
    log = load_log(rec.path)
    period = RigParams().camera.period
    assert log["t_s"][-1] >= DURATION - period  # rows to the end
    summary = load_summary(rec.path)
    kinds = [a["kind"] for a in summary["alarms"]]
    assert {"fault", "fault_cleared", "recovered"} | expected <= set(kinds), kinds
    assert kinds.index("fault") < kinds.index("fault_cleared") < kinds.index("recovered")
    (record,) = summary["faults"]
    assert record["recover_s"] is not None and 0.0 <= record["recover_s"] < 4.0
    # and the ball is on target at the end
    err = np.hypot(log["x_m"][-25:] - TARGET[0], log["y_m"][-25:] - TARGET[1])
    assert float(np.median(err)) < 2e-3


def test_a_push_is_seen_where_it_happens_and_is_caught():
    res, rig, inj, _ = _run(["push:vx=300@4"])
    t, x = res["t_s"], res["x_m"]
    after = t > 4.0
    assert float(x[after].max()) > TARGET[0] + 0.02  # it really went (> 20 mm)
    assert inj.records[0]["recover_s"] == pytest.approx(2.0, abs=1.0)


def test_latency_and_drops_show_in_the_logged_timing():
    res, *_ = _run(["latency:ms=150@2+1", "drop:fraction=0.5@5+1"])
    t, lat = res["t_s"], res["latency_s"]
    cap = res["t_capture_s"]
    spike = (cap >= 2.0) & (cap < 3.0)
    assert np.all(lat[spike] >= 0.18 - 1e-9) and np.all(lat[cap < 1.9] < 0.035)
    n_window = np.count_nonzero((cap >= 5.0) & (cap < 6.0))
    assert 15 <= n_window <= 35  # about half of the 50 frames
    # after the spike the queued frames come in a burst (at the same instant)
    assert np.all(np.diff(t) >= 0) and np.any(np.diff(t)[(t[1:] > 3.0) & (t[1:] < 3.3)] == 0)


def test_a_cut_cable_trips_the_watchdog_and_the_host_re_arms_it():
    res, rig, inj, _ = _run(["serial-loss@4+0.5"])
    t = res["t_s"]
    during = (t > 4.05) & (t < 4.5)
    # the host's reading is frozen at its last reply while the link is down
    assert np.ptp(res["beta_rad"][during]) == 0.0 and np.ptp(res["beta_cmd_rad"][during]) > 0
    board = [a.message for a in inj.alarms if a.kind == "board"]
    assert len(board) == 3, board
    assert "no reply" in board[0] and "watchdog" in board[1] and "answers again" in board[2]
    assert inj.watchdog_recoveries == 1 and rig.firmware.watchdog_trips == 1


def test_a_fault_on_a_mismatched_plant_recovers():
    truth = RigParams()
    truth = truth.replace(camera=replace(truth.camera, latency=0.045))
    im = truth.imperfections
    truth = truth.replace(imperfections=replace(im, rolling_resistance=2 * im.rolling_resistance,
                                                static_tilt=2 * im.static_tilt))
    res, rig, inj, _ = _run(["push:vx=-250,vy=200@3", "stall:motor=1@5.5+0.5"],
                            plant_params=truth)
    assert res.status == "ok" and rig.status == "ok"
    assert all(r["recover_s"] is not None for r in inj.records), inj.records


def test_same_seed_and_faults_same_run_other_seed_another():
    specs = ["drop:fraction=0.4@2+1", "garbage@3.5+1", "push:vy=150@5"]
    a = _run(specs, seed=3)[0]
    b = _run(specs, seed=3)[0]
    c = _run(specs, seed=4)[0]
    for col in ("t_s", "x_m", "y_m", "alpha_cmd_rad", "beta_cmd_rad"):
        assert np.array_equal(a[col], b[col])
    assert len(a) != len(c) or not np.array_equal(a["x_m"], c["x_m"])
    assert a.meta["alarms"] == b.meta["alarms"]


def test_faults_that_never_begin_leave_the_run_bit_identical():
    plain = _run([])[0]
    late = _run(["push:vx=300@100", "drop@100+1", "latency@100+1", "stall@100+1",
                 "garbage@100+1"])[0]
    assert len(plain) == len(late)
    for col in plain.signals:
        assert np.array_equal(plain[col], late[col], equal_nan=True), col


def test_a_camera_in_the_loop_run_without_faults_is_unchanged_by_the_injector():
    rig_a = SimulatedRig(RigParams(), seed=2, ball_pos=(0.02, -0.01))
    rig_b = SimulatedRig(RigParams(), seed=2, ball_pos=(0.02, -0.01))
    rig_b.inject_faults(["occlusion@50+1", "lighting:gain=0.5@50"])
    for _ in range(20):
        fa, fb = rig_a.read(), rig_b.read()
        assert np.array_equal(fa.image, fb.image) and fa.t_delivery == fb.t_delivery


def test_lighting_is_refused_on_the_fast_path():
    from ballplate.errors import FaultSpecError

    rig = SimulatedRig(RigParams(), render=False)
    with pytest.raises(FaultSpecError, match="camera in the loop"):
        rig.inject_faults(["lighting@1+1"])


def test_a_short_soak_recovers_every_fault_with_bounded_memory():
    """Two simulated minutes, a fault every 10 s through every fast-path kind."""
    kinds = [k for k in faults.names(aliases=False) if not faults.metadata(k)["render"]]
    specs = fault_cycle(120.0, 10.0, kinds)
    assert len(specs) == 11
    belief = RigParams()
    rig = SimulatedRig(belief, seed=5, ball_pos=(0.0, 0.0), render=False)
    inj = rig.inject_faults(specs)
    ctl = make_controller("default", belief)
    loop = Loop(rig, rig, ctl, TruthLocator(seed=6), belief)
    ref = Step((0.0, 0.0), TARGET, smooth_time=ctl.step_smooth_time)
    loop.run(ref, 20.0)  # warm up: caches, first faults
    tracemalloc.start()
    try:
        loop.run(ref, 60.0, t0=0.0)
        mid, _ = tracemalloc.get_traced_memory()
        res = loop.run(ref, 120.0, t0=0.0)
        end, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert res.status == "ok" and rig.status == "ok"
    missed = [r for r in inj.records if r["recover_s"] is None]
    assert missed == []
    # the in-memory rows of one run are released with it: a minute adds < 1 MB
    assert end - mid < 1_000_000, (mid, end)


def test_simulate_with_a_fault_end_to_end(tmp_path):
    out = tmp_path / "sim"
    p = subprocess.run([BALLPLATE, "simulate", "--target", "50,50", "--fault",
                        "push:vx=300@2", "--duration", "6", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 0
    (record,) = summary["faults"]
    assert record["fault"] == "push:vx=300@2" and record["recover_s"] is not None
    kinds = [a["kind"] for a in summary["alarms"]]
    assert kinds[:2] == ["fault", "fault_cleared"] and "recovered" in kinds
    assert 'faults = [\n    "push:vx=300@2",\n]' in (out / "config.toml").read_text()


def test_run_takes_faults_from_the_rig_file_and_the_command_line(tmp_path):
    rig = tmp_path / "sim.toml"
    rig.write_text('faults = "drop@2+1"\n[camera]\nsource = "sim"\n[board]\n'
                   'backend = "simulated"\n[controller]\nduration_s = 6\n')
    out = tmp_path / "run"
    p = subprocess.run([BALLPLATE, "run", "--rig", str(rig), "--fault", "stall:motor=2@4+0.5",
                        "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [r["fault"] for r in summary["faults"]] == ["drop@2+1", "stall:motor=2@4+0.5"]
    assert all(r["recover_s"] is not None for r in summary["faults"])
    assert "frames_dropped" in [a["kind"] for a in summary["alarms"]]


@pytest.mark.parametrize("args, says", [
    (["simulate", "--target", "50,50", "--fault", "push:vx=fast@2"], "not a number"),
    (["simulate", "--target", "50,50", "--fault", "drop@2"], "duration"),
    (["run", "--fault", "warp@1"], "unknown kind 'warp'"),
])
def test_a_bad_fault_exits_2_with_one_line(args, says, tmp_path):
    p = subprocess.run([BALLPLATE, *args, "--out", str(tmp_path / "x")], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    assert says in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_a_fault_in_a_rig_file_is_checked_and_refused_on_a_real_board(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('faults = "push:vx=1@3; pish@4"\n[camera]\nsource = "sim"\n'
                   '[board]\nbackend = "simulated"\n')
    p = subprocess.run([BALLPLATE, "run", "--rig", str(bad)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "bad.toml: 'faults': fault 'pish@4'" in p.stderr
    emu = tmp_path / "emu.toml"  # the default board is the emulator: a serial link
    emu.write_text('faults = "push:vx=100@3"\n')
    p = subprocess.run([BALLPLATE, "run", "--rig", str(emu)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "simulated only, not 'emulator'" in p.stderr


def test_garbage_on_the_emulator_goes_through_the_real_decoder(tmp_path):
    """The board emulator behind a pty: garbage before its replies reaches SerialBoard's
    decoder over pyserial; the host sees it in its link statistics."""
    rig = tmp_path / "emu.toml"  # camera "sim" and board "emulator": the defaults
    # a generous reply timeout: the emulated board shares the machine with the test run
    rig.write_text('faults = "garbage:bytes=30,corrupt=0@1.5+1"\n[controller]\n'
                   'duration_s = 4\n[board]\ntimeout_ms = 500.0\n')
    out = tmp_path / "run"
    p = subprocess.run([BALLPLATE, "run", "--rig", str(rig), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["board"]["garbage_bytes"] >= 30 * 40  # ~50 replies in the second
    board = [a["message"] for a in summary["alarms"] if a["kind"] == "board"]
    assert board and "garbage on the serial line" in board[0]
    (record,) = summary["faults"]
    assert record["kind"] == "garbage" and record["recover_s"] is not None


@pytest.mark.parametrize(("deg", "code"), [(1, 0), (5, 1)])
def test_cli_camera_bump_is_caught_by_the_drift_watch(deg, code, tmp_path):
    """`simulate --fault camera-bump:pitch=DEG@2`: 1 deg is seen within 1 s and corrected
    (exit 0); 5 deg stops the run safely with the plate levelled (exit 1, status safe_stop)."""
    from click.testing import CliRunner

    from ballplate.cli import main

    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["simulate", "--target", "20,0", "--duration", "4", "--quiet",
                                  "--fault", f"camera-bump:pitch={deg}@2", "--out", str(out)])
    assert r.exit_code == code, r.output
    summary = load_summary(out)
    alarms = [(a["kind"], a["t_s"]) for a in summary["alarms"]]
    moved = [t for k, t in alarms if k == "camera_moved"]
    assert moved and 2.0 < moved[0] <= 3.0
    if code == 0:
        assert "camera_corrected" in [k for k, _ in alarms]
        assert summary["faults"][0]["recover_s"] is not None
    else:
        assert summary["status"] == "safe_stop" and "plate levelled" in summary["reason"]
