"""Rig backends: a full run through pyserial and the emulator, rig files, camera, pacing, CLI."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.control.reference import Step
from ballplate.control.registry import gain_tables, make_controller
from ballplate.errors import CameraError, RigFileError
from ballplate.interfaces import Frame
from ballplate.loop import Loop, VisionLocator
from ballplate.model.params import PAPER_M_MM, CameraParams
from ballplate.rig.cameras import OpenCVCamera
from ballplate.rig.pacing import Pacer, StopRun
from ballplate.rig.record import RunRecorder, load_log, load_summary
from ballplate.rig.rigfile import (
    BoardConfig,
    ControllerConfig,
    RigConfig,
    load_calibration,
    load_rig,
    rig_from_dict,
    rig_template,
)
from ballplate.rig.session import open_rig, run_session
from ballplate.vision.camera import Camera

# Wu, Fu, Zhang, Xie 2019, Table 2: start (0, 0), targets in mm; every reported error < 1 mm.
TABLE2_TARGETS_MM = [(50.0, 50.0), (40.0, -20.0), (-20.0, 30.0)]


@pytest.mark.parametrize("target_mm", TABLE2_TARGETS_MM)
def test_table2_target_through_pyserial_and_the_emulator(tmp_path, target_mm):
    target = (target_mm[0] / 1000.0, target_mm[1] / 1000.0)
    rig = RigConfig(controller=ControllerConfig(target=target), board=BoardConfig(timeout=0.5))
    params = rig.params()
    opened = open_rig(rig, seed=1, params=params)  # board on a pty, camera rendering its plant
    em = opened.emulator
    ctl = make_controller("default", params)
    locator = VisionLocator(Camera.from_params(params), params)
    rec = RunRecorder(tmp_path / "run", config=rig.to_dict(), plots=False)
    res = run_session(opened, lambda s, a, r: Loop(s, a, ctl, locator, params, recorder=r),
                      Step((0.0, 0.0), target, ctl.step_smooth_time), 6.0, rec)
    assert res.meta["exit_code"] == 0 and res.status == "ok", res.message
    log = load_log(rec.path)
    last = log["t_s"] >= log["t_s"][-1] - 1.0
    err = np.abs([log["x_m"][last].mean() - target[0], log["y_m"][last].mean() - target[1]])
    assert np.all(err < 1e-3), err  # Table 2: within 1 mm per axis
    s = load_summary(rec.path)
    assert s["board"]["exchanges"] >= 2 * len(log["t_s"])  # every frame crossed the pty
    assert s["board"]["garbage_bytes"] == 0 and s["emulator"]["watchdog_trips"] == 0
    assert em.core.rx_frames == s["board"]["exchanges"] + 1  # + the final BYE


# ---- rig files -------------------------------------------------------------------------------
def test_template_loads_with_the_documented_defaults(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(rig_template())
    rig = load_rig(p)
    assert rig.camera.latency == 0.030
    assert rig.board.watchdog == 0.3 and rig.board.port == "emulator"
    assert rig.limits.tilt_max == math.radians(10.0)
    assert rig.limits.tilt_rate_max == 3.0
    assert rig.controller.target == (0.05, 0.05)
    assert rig == replace(RigConfig(), source=str(p))  # every default, exactly


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[board]\nprot = "/dev/ttyUSB0"\n', "'board.prot'"),
        ('[limits]\ntilt_deg = "ten"\n', "'limits.tilt_deg'"),
        ("[limits]\ntilt_deg = 45\n", "'limits.tilt_deg'"),
        ("[axes]\nsign = [1, 2]\n", "'axes.sign'"),
        ("[axes]\noffset_deg = [0.1]\n", "'axes.offset_deg'"),
        ("[camera]\nfps = -5\n", "'camera.fps'"),
        ("[camera]\nwidth = 640.5\n", "'camera.width'"),
        ('[cameras]\nsource = "0"\n', "'cameras'"),
        ('[camera]\nsource = "sim"\n[board]\nport = "/dev/ttyUSB0"\n', "'camera.source'"),
        ("[board\nport = 1\n", "not valid TOML"),
        ("[controller]\nkp = 1.0\n", "'controller.kp'"),
        ("[controller.pid]\nkq = 1.0\n", "'controller.pid.kq'"),
        ("[controller.pid]\nkp = [1.0, -2.0]\n", "'controller.pid.kp'"),
        ("[controller.inner]\nki = \"high\"\n", "'controller.inner.ki'"),
        ("[controller.lqr]\npos = 0\n", "'controller.lqr.pos'"),
        ("[controller.gains]\nkp = 1.0\n", "'controller.gains'"),
        ('nmae = "lab rig"\n', "unknown top-level key 'nmae'"),
    ],
)
def test_bad_rig_file_gets_one_line_naming_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(RigFileError) as ei:
        load_rig(p)
    msg = str(ei.value)
    assert key in msg and str(p) in msg and "\n" not in msg


def test_template_gain_tables_show_the_model_derived_gains(tmp_path):
    """Uncommenting every gain line of the template changes nothing: the values shown are
    the design's (docs/control.md), to the 6 digits printed."""
    from ballplate.control.design import design_inner_pid, design_outer_pid
    from ballplate.control.lqr import LQRController, LQRWeights

    lines = rig_template().splitlines()
    start = lines.index("[controller.pid]")
    gain_line = re.compile(r"^# [a-z_]+ = [\[0-9]")
    text = "\n".join(lines[:start] + [ln[2:] if gain_line.match(ln) else ln
                                       for ln in lines[start:]])
    p = tmp_path / "rig.toml"
    p.write_text(text)
    rig = load_rig(p)
    g = rig.controller.gains
    params = rig.params()
    # every registered table is in the template, every key shown with its declared default
    for table in gain_tables():
        got = g.table(table.name)
        assert set(got) == set(table.key_names), table.name
        for k, v in table.default_values(params).items():
            assert got[k] == pytest.approx(v, rel=1e-5), f"{table.name}.{k}"
    # and the declared defaults are the designs' (independently of the declarations)
    assert set(g.table("pid")) == set(g.table("inner")) == {"kp", "ki", "kd", "tf", "b"}
    outer = design_outer_pid(params).gains
    for k, v in g.table("pid").items():
        assert v == pytest.approx((getattr(outer, k),) * 2, rel=1e-5), k
    inner = design_inner_pid(params).gains
    for k, v in g.table("inner").items():
        assert v == pytest.approx((getattr(inner[0], k), getattr(inner[1], k)), rel=1e-5), k
    lqr = dict(g.table("lqr"))
    assert lqr.pop("step_time") == LQRController.step_smooth_time  # the reference's shaping
    assert LQRWeights(**lqr) == LQRWeights()


def test_rig_file_gains_reach_the_controllers_and_the_emulated_board(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text('[controller]\nname = "pid"\n[controller.pid]\nkp = [0.9, 1.1]\n'
                 '[controller.inner]\nkp = 250.0\n[controller.lqr]\ninput = 0.02\n')
    rig = load_rig(p)
    params = rig.params()
    pid = rig.controller.make_controller(params)
    assert [q.gains.kp for q in pid.pids] == [0.9, 1.1]
    lqr = rig.controller.make_controller(params, "lqr")
    from ballplate.control.lqr import LQRWeights, design_lqr

    np.testing.assert_allclose(lqr.K, design_lqr(params, LQRWeights(input=0.02)).K.ravel())
    opened = open_rig(rig, params=params)
    try:
        assert [g.kp for g in opened.emulator.core.firmware.gains] == [250.0, 250.0]
    finally:
        opened.close()
    assert rig.to_dict()["controller"]["gains"]["pid"] == {"kp": [0.9, 1.1]}


def test_missing_rig_file(tmp_path):
    with pytest.raises(RigFileError, match="cannot read the rig file"):
        load_rig(tmp_path / "nope.toml")


def test_calibration_file_round_trip(tmp_path):
    p = tmp_path / "calib.json"
    p.write_text(json.dumps({"M": [list(r) for r in PAPER_M_MM]}))
    got = np.array(load_calibration(p))
    assert np.allclose(got, CameraParams().matrix, rtol=1e-12)
    rig = rig_from_dict({"camera": {"calibration": "calib.json"}}, source=str(tmp_path / "r.toml"))
    assert np.allclose(rig.params().camera.matrix, CameraParams().matrix)
    p.write_text('{"M": [[1, 2, 3]]}')
    with pytest.raises(RigFileError, match="3x4 matrix"):
        load_calibration(p)
    p.write_text("{not json")
    with pytest.raises(RigFileError, match="not valid JSON"):
        load_calibration(p)


# ---- the OpenCV camera on a file -------------------------------------------------------------
def test_opencv_camera_plays_a_file(tmp_path):
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 120))
    for k in range(5):
        img = np.full((120, 160, 3), 40 * k, np.uint8)
        writer.write(img)
    writer.release()
    cam = OpenCVCamera(path, latency=0.02)
    assert cam.fps == pytest.approx(25.0)
    frames = [cam.read(roi=(10, 20, 32, 16)) for _ in range(5)]
    assert [f.index for f in frames] == [1, 2, 3, 4, 5]
    assert np.allclose([f.t_capture for f in frames], np.arange(5) / 25.0)
    assert np.allclose([f.t_delivery - f.t_capture for f in frames], 0.02)
    assert frames[0].image.shape == (16, 32) and frames[0].origin == (10, 20)
    assert abs(int(np.median(frames[3].image)) - 120) <= 3  # grey, as written (MJPG)
    assert cam.read() is None and cam.eof
    cam.close()
    with pytest.raises(CameraError, match="no such file"):
        OpenCVCamera(tmp_path / "missing.avi")


def test_paced_file_camera_on_a_stopped_clock_ends_with_a_message(tmp_path):
    """A rig clock that never advances (lock-step emulator, no one stepping it)
    must end the run with a one-line error within about a second, not hang."""
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 120))
    for _ in range(3):
        writer.write(np.zeros((120, 160, 3), np.uint8))
    writer.release()
    cam = OpenCVCamera(path, latency=0.02, clock=lambda: 5.0, paced=True)
    with pytest.raises(CameraError, match="rig clock does not advance"):
        for _ in range(3):
            cam.read()
    cam.close()


# ---- pacing ----------------------------------------------------------------------------------
class _ListSource:
    """Frames from a list (None entries: no frame came); test input, not a fake of our code."""

    capabilities = frozenset()

    def __init__(self, items):
        self.items = list(items)

    def read(self, roi=None):
        return self.items.pop(0) if self.items else None

    def close(self):
        pass


class _Board:
    capabilities = frozenset({"heartbeat"})

    def __init__(self):
        self.heartbeats = 0
        self.commands = []

    def heartbeat(self):
        self.heartbeats += 1

    def command_tilt(self, t):
        self.commands.append(np.asarray(t))

    def measured_tilt(self):
        return np.zeros(2)

    def level(self):
        pass

    def close(self):
        pass


def _frame(k, t):
    return Frame(np.zeros((4, 4), np.uint8), t, k, (0, 0), t + 0.03)


def test_pacer_counts_drops_and_times_each_frame():
    src = _ListSource([_frame(1, 0.0), _frame(2, 0.02), _frame(3, 0.04), _frame(6, 0.10)])
    board = _Board()
    warnings = []
    pacer = Pacer(src, board, clock=lambda: 0.0, budget=1.0, warn=warnings.append)
    rows = []

    class Rec:
        def write(self, row):
            rows.append(row)

    rec = pacer.recorder(Rec())
    for _ in range(4):
        pacer.source.read()
        pacer.actuator.command_tilt(np.zeros(2))
        rec.write({"t_s": 0.0})
    assert pacer.dropped == 2 and [r["dropped"] for r in rows] == [0, 0, 0, 2]
    assert any("2 frame(s) dropped" in w for w in warnings)
    assert all(r["proc_s"] >= 0 and r["cmd_s"] >= 0 for r in rows)
    assert all(r["latency_total_s"] >= 0.03 for r in rows)
    st = pacer.stats()
    assert st["frames"] == 4 and st["frame_interval_median_s"] == pytest.approx(0.02)
    assert st["frame_jitter_s"] == pytest.approx(np.std([0.02, 0.02, 0.06]))


def test_pacer_counts_and_warns_frames_over_the_processing_budget():
    """Processing (frame in -> command out) over the budget is counted per frame and warned
    about at most once a second; frame 1 (warm-up of caches and JITs) is exempt."""
    import time

    src = _ListSource([_frame(k, 0.02 * k) for k in range(1, 6)])
    warnings = []
    pacer = Pacer(src, _Board(), clock=lambda: 0.0, budget=1e-3, warn=warnings.append)
    rows = []

    class Rec:
        def write(self, row):
            rows.append(row)

    rec = pacer.recorder(Rec())
    for _ in range(5):
        pacer.source.read()
        time.sleep(3e-3)  # processing of 3 ms against a 1 ms budget
        pacer.actuator.command_tilt(np.zeros(2))
        rec.write({"t_s": 0.0})
    assert [r["over_budget"] for r in rows] == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert all(r["proc_s"] >= 3e-3 for r in rows)
    assert pacer.stats()["over_budget_frames"] == 4
    over = [w for w in warnings if "exceeds the budget of 1.0 ms" in w]
    assert len(over) == 1 and over[0].startswith("frame 2: processing")


def test_pacer_waits_with_heartbeats_then_gives_up():
    clock = {"t": 0.0}

    class Silent(_ListSource):
        def read(self, roi=None):
            clock["t"] += 0.1
            return None

    board = _Board()
    pacer = Pacer(Silent([]), board, clock=lambda: clock["t"], timeout=0.5)
    with pytest.raises(CameraError, match="camera delivers no frames"):
        pacer.source.read()
    assert board.heartbeats >= 5


def test_pacer_stop_flag():
    pacer = Pacer(_ListSource([_frame(1, 0.0)]), _Board())
    pacer.stop = "SIGTERM"
    with pytest.raises(StopRun, match="SIGTERM"):
        pacer.source.read()


# ---- CLI -------------------------------------------------------------------------------------
def test_cli_rig_init_run_plot_replay(tmp_path):
    runner = CliRunner()
    rig = tmp_path / "rig.toml"
    r = runner.invoke(main, ["rig", "init", str(rig)])
    assert r.exit_code == 0 and rig.exists()
    r = runner.invoke(main, ["rig", "init", str(rig)])
    assert r.exit_code == 2 and "--force" in r.output
    out = tmp_path / "run"
    r = runner.invoke(main, ["run", "--rig", str(rig), "--out", str(out), "--duration", "3",
                             "--target", "40,-20", "--video", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "run completed" in r.output
    for f in ("config.toml", "log.csv", "summary.json", "path.png", "xy_t.png", "tilt_t.png",
              "video.avi"):
        assert (out / f).exists(), f
    (out / "path.png").unlink()
    r = runner.invoke(main, ["plot", str(out)])
    assert r.exit_code == 0 and (out / "path.png").exists()
    # replay the annotated video: detection + localisation give the logged positions back
    rep = tmp_path / "replay"
    r = runner.invoke(main, ["replay", str(out / "video.avi"), "--rig", str(rig), "--out",
                             str(rep), "--tilt-log", str(out / "log.csv"), "--quiet"])
    assert r.exit_code == 0, r.output
    a, b = load_log(out), load_log(rep)
    assert set(a) == set(b)  # the same log
    n = min(len(a["t_s"]), len(b["t_s"]))
    assert n >= len(a["t_s"]) - 1
    d = np.abs(a["x_meas_m"][:n] - b["x_meas_m"][:n])
    assert np.nanmedian(d) < 1e-4  # 0.1 mm: the video is MJPG-compressed


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "--target", "50"], "--target '50'"),
        (["run", "--controller", "nope"], "controller 'nope'"),
        (["run", "--duration", "-1"], "--duration"),
        (["plot", "/nonexistent/run"], "cannot read the run log"),
        (["replay", "/nonexistent.avi", "--rig", "x.toml"], "no such video file"),
        (["emulate-board", "--speed", "0"], "--speed"),
    ],
)
def test_cli_user_errors_exit_2_with_one_line(args, needle):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_cli_run_without_a_rig_uses_the_simulator(tmp_path):
    out = tmp_path / "sim"
    r = CliRunner().invoke(main, ["run", "--out", str(out), "--duration", "2", "--quiet",
                                  "--controller", "pid", "--target", "-20,30"])
    assert r.exit_code == 0, r.output
    s = load_summary(out)
    assert s["rig"] == "simulated" and s["controller"] == "pid" and s["level_at_end"] is True
    assert s["target_mm"] == pytest.approx([-20.0, 30.0])
    log = load_log(out)
    assert len(log["t_s"]) == s["timing"]["frames"] and np.all(np.isfinite(log["x_m"]))


def test_cli_bad_gain_in_the_rig_file_is_one_line_exit_2(tmp_path):
    rig = tmp_path / "lab.toml"
    rig.write_text('[controller]\nname = "pid"\n[controller.pid]\nkq = 1.0\n')
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "'controller.pid.kq'" in lines[0] and str(rig) in lines[0]
    rig.write_text('[controller]\nname = "smc"\n')
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet"])
    assert r.exit_code == 2 and "'controller.name'" in r.output and str(rig) in r.output


def test_cli_device_failure_is_one_line_exit_1(tmp_path):
    """A board port that cannot be opened is a runtime failure: exit 1, one line, and the
    run folder says what happened (issue 5: exit codes 0 / 2 / 1)."""
    cv2 = pytest.importorskip("cv2")
    clip = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    rig = tmp_path / "lab.toml"
    rig.write_text(f'[camera]\nsource = "{clip}"\n[board]\nport = "{tmp_path / "ttyNONE"}"\n')
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--out", str(out), "--quiet"])
    assert r.exit_code == 1, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "cannot open" in lines[0] and "[board] port" in lines[0]
    s = load_summary(out)
    assert s["status"] == "error" and s["exit_code"] == 1
