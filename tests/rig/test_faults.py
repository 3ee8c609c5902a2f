"""Faults on the emulated rig (pyserial + pty + board emulator + rendered camera).

Issue 5, proof required: each fault ends with no uncaught exception, the plate
level at the end, a complete log and a clear one-line message: 30 % of frames
dropped at random; the ball hidden for 1 s; latency spikes of 100 ms; the serial
port closed mid-run; random garbage bytes on the line; a camera that delivers no
frames; SIGTERM mid-run; SIGKILL mid-run leaves a readable CSV.

Runs use the emulator's lock-step clock (docs/protocol.md, "Emulator"): the
camera advances the board by one frame period per frame; every command still
goes through pyserial and the pty.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator, EstimatorConfig
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.loop import Loop, VisionLocator
from ballplate.rig.emulator import FaultyCamera
from ballplate.rig.record import RunRecorder, load_log, load_summary
from ballplate.rig.rigfile import BoardConfig, ControllerConfig, RigConfig
from ballplate.rig.session import open_rig, run_session
from ballplate.vision.camera import Camera

BALLPLATE = str(Path(sys.executable).with_name("ballplate"))  # the installed entry point
TARGET = (0.05, 0.05)  # Table 2, row 1: (0, 0) -> (50, 50) mm


class _Hook:
    """A frame source wrapper calling ``action(frame)`` once, at the first frame after ``t``."""

    def __init__(self, source, t, action):
        self.source, self.t, self.action, self.done = source, t, action, False
        self.capabilities = source.capabilities  # it forwards everything the source declares

    def read(self, roi=None):
        frame = self.source.read(roi)
        if frame is not None and not self.done and frame.t_capture >= self.t:
            self.done = True
            self.action()
        return frame

    @property
    def status(self):
        return self.source.status

    def close(self):
        self.source.close()


def emulated_run(tmp_path, *, duration=6.0, faults=None, hook=None, emulator=None, seed=0,
                 timeout=1.0):
    # reply timeout 0.5 s (default 50 ms): robust on a loaded CI machine
    rig = RigConfig(controller=ControllerConfig(target=TARGET), board=BoardConfig(timeout=0.5))
    params = rig.params()
    opened = open_rig(rig, seed=seed, params=params)
    em = opened.emulator
    for k, v in (emulator or {}).items():
        setattr(em, k, v)
    if faults is not None:
        opened.source = FaultyCamera(opened.source, seed=seed, wait=em.advance, **faults)
    if hook is not None:
        t_at, action = hook
        opened.source = _Hook(opened.source, t_at, lambda: action(em))
    ctl = make_controller("default", params)
    locator = VisionLocator(Camera.from_params(params), params)

    def factory(source, actuator, recorder):
        est = BallEstimator(params, EstimatorConfig(coast_time=rig.limits.ball_lost))
        return Loop(source, actuator, ctl, locator, params, estimator=est, recorder=recorder)

    rec = RunRecorder(tmp_path / "run", config=rig.to_dict(), plots=False)
    warnings: list[str] = []
    res = run_session(opened, factory, Step((0.0, 0.0), TARGET, ctl.step_smooth_time),
                      duration, rec, timeout=timeout, warn=warnings.append)
    return res, load_log(rec.path), load_summary(rec.path), em, warnings


def assert_safe_end(res, log, summary, em, *, link_alive=True):
    # a clear message, one line, in the result and in summary.json
    assert res.message and "\n" not in res.message
    assert summary["status"] == res.status and summary["message"] == res.message
    # complete log: one full row per frame the loop finished (a fault may cut the frame
    # in flight: it has no row)
    n = len(log.get("t_s", []))
    assert n == summary["frames_logged"]
    in_flight = summary["timing"]["frames"] - n
    if res.meta["exit_code"] == 0:
        assert in_flight == 0
    else:
        assert in_flight in (0, 1)
    if n:
        assert np.all(np.isfinite(log["t_s"])) and np.all(np.diff(log["frame"]) >= 1)
    # the plate level at the end
    core = em.core
    if not link_alive:
        assert res.meta["level_at_end"] is None  # the host could not reach the board...
        core.advance(1.5)  # ...so the board's own watchdog levels the plate
        assert core.watchdog_trips == 1
    assert np.allclose(core.ref, 0.0, atol=1e-12)
    for _ in range(25):  # and it stays level (0.5 s more of the board's clock)
        assert np.max(np.abs(core.plant.measured_tilt())) < 2e-3
        core.advance(0.02)


def final_error(log, t_last=1.0):
    t = log["t_s"]
    sel = t >= t[-1] - t_last
    return np.abs([np.mean(log["x_m"][sel]) - TARGET[0], np.mean(log["y_m"][sel]) - TARGET[1]])


def test_thirty_percent_of_frames_dropped(tmp_path):
    res, log, summary, em, _ = emulated_run(tmp_path, duration=7.0,
                                            faults={"drop_fraction": 0.3})
    assert res.meta["exit_code"] == 0 and res.status == "ok"
    assert_safe_end(res, log, summary, em)
    timing = summary["timing"]
    frac = timing["dropped_frames"] / (timing["dropped_frames"] + timing["frames"])
    assert 0.24 < frac < 0.36  # binomial, n ~ 500: +-3 sigma is +-0.06
    assert int(log["dropped"].sum()) == timing["dropped_frames"]
    assert np.all(final_error(log) < 2e-3)  # still gets there


def test_ball_hidden_for_one_second(tmp_path):
    res, log, summary, em, _ = emulated_run(tmp_path, duration=8.0, faults={"hide": (2.0, 3.0)})
    assert res.meta["exit_code"] == 0
    assert_safe_end(res, log, summary, em)
    t, cmd = log["t_capture_s"], np.hypot(log["alpha_cmd_rad"], log["beta_cmd_rad"])
    assert np.all(log["found"][(t > 2.05) & (t < 2.95)] == 0)
    assert summary["lost_events"] >= 1
    # lost after the coast time (0.5 s): the plate is levelled smoothly
    lost = (t > 2.6) & (t < 3.0)
    assert np.all(log["status"][lost] == 3)
    assert cmd[(t > 2.9) & (t < 3.0)].max() < 0.3 * max(cmd[(t > 2.45) & (t < 2.55)].max(), 1e-3)
    assert np.max(np.abs(np.diff(cmd[lost]))) < 3.0 * 0.02 + 1e-9  # within the rate limit
    # found again, control resumes and reaches the target
    assert np.all(log["found"][t > 3.2] == 1)
    assert np.all(final_error(log) < 1e-3)


def test_latency_spikes_of_100_ms(tmp_path):
    res, log, summary, em, _ = emulated_run(tmp_path, duration=6.0,
                                            faults={"spike_every": 25, "spike": 0.1})
    assert res.meta["exit_code"] == 0
    assert_safe_end(res, log, summary, em)
    lat = log["latency_s"]  # capture -> delivery, as the loop saw it
    assert np.sum(lat > 0.1) >= 8  # 300 frames / 25 = 12 spikes, minus skipped stale frames
    assert summary["timing"]["dropped_frames"] >= 8  # stale frames skipped after each stall
    assert np.all(final_error(log) < 2e-3)


def test_serial_port_closed_mid_run(tmp_path):
    res, log, summary, em, _ = emulated_run(tmp_path, duration=6.0,
                                            hook=(2.0, lambda em: em.unplug()))
    assert res.meta["exit_code"] == 1 and res.status == "error"
    assert "port gone" in res.message and "watchdog levels the plate" in res.message
    assert_safe_end(res, log, summary, em, link_alive=False)
    assert 1.9 < log["t_s"][-1] < 2.2  # the log holds every frame up to the fault


def test_random_garbage_on_the_line(tmp_path):
    def garbage_both_ways(em):
        em.garbage_rate = 0.3  # junk before 30 % of the board's replies
        rng = np.random.default_rng(5)
        os.write(em._slave, rng.integers(0, 256, 300, dtype=np.uint8).tobytes())  # to the board

    res, log, summary, em, _ = emulated_run(tmp_path, duration=6.0,
                                            hook=(1.0, garbage_both_ways))
    assert res.meta["exit_code"] == 0 and res.status == "ok"
    assert_safe_end(res, log, summary, em)
    assert summary["board"]["garbage_bytes"] > 300
    assert em.core.decoder.stats.garbage_bytes >= 250
    assert np.all(final_error(log) < 1e-3)


def test_garbage_that_destroys_every_reply_stops_with_a_clear_line(tmp_path):
    res, log, summary, em, _ = emulated_run(
        tmp_path, duration=6.0, hook=(2.0, lambda em: setattr(em, "corrupt_rate", 1.0)))
    assert res.meta["exit_code"] == 1
    assert "garbage on the line" in res.message and "bad CRC" in res.message
    assert_safe_end(res, log, summary, em, link_alive=False)


def test_camera_that_delivers_no_frames(tmp_path):
    res, log, summary, em, _ = emulated_run(
        tmp_path, duration=6.0, faults={"no_frames_after": 2.0, "timeout": 0.1}, timeout=1.0)
    assert res.meta["exit_code"] == 1 and "camera delivers no frames" in res.message
    assert res.meta["level_at_end"] is True  # the link is alive: the host levelled the plate
    assert_safe_end(res, log, summary, em)
    assert em.core.watchdog_trips == 0  # heartbeats kept the board's watchdog fed
    assert summary["timing"]["camera_waits"] >= 10


def test_a_camera_with_no_frame_at_all(tmp_path):
    res, log, summary, em, _ = emulated_run(
        tmp_path, duration=3.0, faults={"no_frames_after": 0.0, "timeout": 0.1})
    assert res.meta["exit_code"] == 1 and "camera delivers no frames" in res.message
    assert log == {} and summary["timing"]["frames"] == 0 and summary["frames_logged"] == 0
    assert np.max(np.abs(em.core.plant.measured_tilt())) < 2e-3


# ---- the CLI in a subprocess: signals --------------------------------------------------------
def _start_run(tmp_path: Path, out: Path) -> subprocess.Popen:
    rig = tmp_path / "rig.toml"
    subprocess.run([BALLPLATE, "rig", "init", str(rig)],
                   check=True, capture_output=True)
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.Popen(
        [BALLPLATE, "run", "--rig", str(rig), "--out", str(out),
         "--duration", "600", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_rows(log_path: Path, n: int, proc: subprocess.Popen, limit: float = 60.0) -> None:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"run ended early: {proc.stderr.read()}")
        if log_path.exists() and log_path.read_text().count("\n") > n:
            return
        time.sleep(0.05)
    pytest.fail("the run did not log frames in time")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_mid_run_levels_flushes_and_exits_0(tmp_path, sig):
    """SIGTERM, and Ctrl-C (SIGINT): level the plate, flush the log, close, exit 0."""
    out = tmp_path / "run"
    proc = _start_run(tmp_path, out)
    _wait_rows(out / "log.csv", 100, proc)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert f"stopped by {sig.name}" in stdout and "Traceback" not in stderr
    summary = load_summary(out)
    assert summary["status"] == "stopped" and summary["level_at_end"] is True
    log = load_log(out)
    assert len(log["t_s"]) == summary["timing"]["frames"] > 100
    assert np.max(np.abs(summary["emulator"]["final_measured_tilt_rad"])) < 2e-3
    assert (out / "path.png").exists() and (out / "config.toml").exists()


def test_sigkill_mid_run_leaves_a_readable_csv(tmp_path):
    out = tmp_path / "run"
    proc = _start_run(tmp_path, out)
    _wait_rows(out / "log.csv", 100, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    text = (out / "log.csv").read_text()
    complete = text.count("\n") - 1  # rows ended by a newline (header excluded)
    log = load_log(out)
    n = len(log["t_s"])
    assert n == complete >= 100  # every finished row reads back; a torn last line is dropped
    # consecutive from frame 0 (captured when the camera starts): none missing
    assert np.array_equal(log["frame"], np.arange(n))
    for col in ("t_s", "x_meas_m", "alpha_cmd_rad", "latency_total_s"):
        assert np.all(np.isfinite(log[col])), col
    assert not (out / "summary.json").exists()  # killed: no summary, but the log is intact


def test_bad_rig_file_one_line_naming_the_key(tmp_path):
    rig = tmp_path / "bad.toml"
    rig.write_text('[board]\nport = "emulator"\nwatchdog_ms = "soon"\n')
    r = subprocess.run([BALLPLATE, "run", "--rig", str(rig)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "'board.watchdog_ms'" in lines[0] and str(rig) in lines[0]


def test_ball_leaving_the_plate_ends_the_run_with_the_plate_level(tmp_path):
    """A reference beyond the plate's edge drives the ball off: the run ends with a clear
    line, exit 0, and the board brings the empty plate to rest level; the log holds every
    frame."""
    rig = RigConfig(controller=ControllerConfig(target=TARGET), board=BoardConfig(timeout=0.5))
    params = rig.params()
    opened = open_rig(rig, seed=0, params=params)
    em = opened.emulator
    locator = VisionLocator(Camera.from_params(params), params)
    rec = RunRecorder(tmp_path / "run", config=rig.to_dict(), plots=False)
    ctl = make_controller("pid", params)
    res = run_session(opened, lambda s, a, r: Loop(s, a, ctl, locator, params, recorder=r),
                      Step((0.0, 0.0), (0.0, 0.4)), 10.0, rec)  # 400 mm: past the edge
    log, summary = load_log(rec.path), load_summary(rec.path)
    assert em.core.plant.status == "ball_left_plate"
    assert res.meta["exit_code"] == 0 and res.status == "source_ended"
    assert res.message.startswith("the ball left the plate")
    assert summary["level_at_end"] is True and log["t_s"][-1] < 5.0
    assert_safe_end(res, log, summary, em)
