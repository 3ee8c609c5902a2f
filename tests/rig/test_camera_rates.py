"""Any camera rate: the frame schedule on the physics clock, the simulator, rig files, replay."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.model.params import ParamsError, RatesParams, RigParams
from ballplate.rig.simulated import FrameClock, SimulatedRig

P = RigParams()
RATES = (25.0, 29.97, 30.0, 50.0, 60.0)


def _at(fps: float, params: RigParams = P) -> RigParams:
    return params.replace(camera=replace(params.camera, fps=fps))


# ---- the schedule ---------------------------------------------------------------------------
@pytest.mark.parametrize("fps", RATES)
def test_frame_clock_captures_at_the_nearest_tick_and_delivers_at_the_next_inner_tick(fps):
    p = _at(fps)
    clock = FrameClock(p)
    k = np.arange(3000)
    cap = np.array([clock.capture_tick(i) for i in k])
    dlv = np.array([clock.delivery_tick(i) for i in k])
    nominal = k * p.rates.physics_hz / fps  # ticks
    assert np.all(np.abs(cap - nominal) <= 0.5)  # the nearest physics tick
    assert np.all(np.diff(cap) > 0)
    lat = p.camera.latency * p.rates.physics_hz
    assert np.all(dlv % p.steps_per_inner == 0)  # seen at an inner-loop tick
    assert np.all(dlv - cap >= lat - 1e-9)  # never before the camera delivers it
    assert np.all(dlv - cap < lat + p.steps_per_inner)  # at the first inner tick after that
    # the newest frame delivered by a tick
    for i in (0, 1, 7, 1234):
        assert clock.newest(int(dlv[i])) == i and clock.newest(int(dlv[i]) - 1) == i - 1
    assert clock.newest(0) == -1


def test_frame_clock_at_50_fps_rounds_nothing():
    clock = FrameClock(P)
    assert [clock.capture_tick(k) for k in range(4)] == [0, 20, 40, 60]
    assert [clock.delivery_tick(k) for k in range(4)] == [30, 50, 70, 90]
    late = FrameClock(P, start_tick=14)  # a camera started later keeps the board's inner phase
    assert late.capture_tick(1) == 34 and late.delivery_tick(1) == 64


def test_the_zero_order_hold_split_at_a_capture_is_the_same_integration():
    """SimulatedBoard splits an inner period at capture ticks: Plant.step in pieces is exact."""
    from ballplate.model.sim import Plant

    a, b = Plant(P, seed=2, ball_pos=(0.01, 0.0)), Plant(P, seed=2, ball_pos=(0.01, 0.0))
    for v in ((3.0, -2.0), (-1.0, 0.5), (0.1, 4.0)):
        a.step(v, 2)
        b.step(v, 1)
        b.step(v, 1)
    np.testing.assert_array_equal(a.state, b.state)


def test_rates_check_keeps_the_physics_inner_ratio_and_takes_any_camera_rate():
    for fps in (*RATES, 500.0, 1.0, 23.976):
        assert _at(fps).camera.fps == fps
    with pytest.raises(ParamsError, match="rates.physics_hz.*integer multiple.*rates.inner_hz"):
        RigParams(rates=RatesParams(physics_hz=1000.0, inner_hz=300.0))
    with pytest.raises(ParamsError, match=r"camera.fps = 600 must be at most rates.inner_hz"):
        _at(600.0)
    for bad in (0.0, -30.0, float("nan"), float("inf")):
        with pytest.raises(ParamsError, match="camera.fps"):
            _at(bad)


@pytest.mark.parametrize("fps", RATES)
def test_simulated_frames_show_the_plant_at_their_true_capture_instant(fps):
    """Ideal rig, level plate, ball rolling at constant speed: truth = v t_capture exactly."""
    p = _at(fps, P.ideal())
    v = np.array([0.02, -0.01])
    rig = SimulatedRig(p, ball_vel=tuple(v), render=False)
    for k in range(40):
        f = rig.read()
        assert f.index == k
        assert abs(f.t_capture - k / fps) <= 0.5 * p.physics_dt + 1e-12
        np.testing.assert_allclose(f.truth["ball_pos"], v * f.t_capture, atol=1e-12)
        lat = f.t_delivery - f.t_capture
        assert p.camera.latency - 1e-12 <= lat < p.camera.latency + p.inner_dt
        assert rig.plant.t == f.t_delivery


# ---- closed loop at every rate ------------------------------------------------------------------
@pytest.fixture(scope="module")
def calibrated():
    from ballplate.experiments import calibrated_camera

    return calibrated_camera(P, 0)[0]  # the calibration does not depend on the frame rate


@pytest.mark.parametrize("fps", RATES)
def test_the_simulator_reaches_the_target_at_any_frame_rate(fps, calibrated):
    from ballplate.experiments import simulate

    run = simulate((0.0, 0.0), (0.04, -0.02), duration=4.0, controller="default", seed=1,
                   params=_at(fps), camera=calibrated)
    res, row = run.result, run.row
    assert run.plant_status == "ok" and res.status == "ok"
    assert len(res.t) == pytest.approx(4.0 * fps, abs=2)
    nominal = np.arange(len(res.t)) / fps  # each capture at the physics tick nearest k / fps
    np.testing.assert_allclose(res["t_capture_s"], nominal, rtol=0, atol=0.5e-3 + 1e-9)
    assert max(row["error_mm"]) < 0.5, row  # within half the paper's 1 mm
    assert row["settling_time_s"] is not None and row["settling_time_s"] <= 2.0
    assert row["overshoot_pct"] <= 5.0


def test_table2_holds_at_30_fps_camera_in_the_loop():
    """The default controller (LQR) meets issue 4's Table 2 targets at 30 fps too:
    <= 0.2 mm per axis, settling (2 mm) within 2 s, overshoot <= 5 %."""
    from ballplate.experiments import table2

    res = table2("default", seed=0, params=_at(30.0))
    assert res.controller == "lqr"
    for row, run in zip(res.rows, res.runs, strict=True):
        assert run.plant_status == "ok"
        assert len(run.result.t) == pytest.approx(8.0 * 30.0, abs=2)
        assert max(row["error_mm"]) <= 0.2, row
        assert row["settling_time_s"] is not None and row["settling_time_s"] <= 2.0
        assert row["overshoot_pct"] <= 5.0


# ---- rig files ------------------------------------------------------------------------------
@pytest.mark.parametrize("fps", RATES)
def test_rig_files_load_at_any_frame_rate(tmp_path, fps):
    from ballplate.rig.rigfile import load_rig

    path = tmp_path / "lab.toml"
    path.write_text(f"[camera]\nfps = {fps!r}\n")
    rig = load_rig(path)
    assert rig.camera.fps == fps and rig.params().camera.fps == fps


def test_a_rig_file_frame_rate_the_loop_cannot_follow_names_the_key(tmp_path):
    from ballplate.errors import RigFileError
    from ballplate.rig.rigfile import load_rig

    path = tmp_path / "lab.toml"
    path.write_text("[camera]\nfps = 1000.0\n")
    with pytest.raises(RigFileError) as ei:
        load_rig(path).params()
    assert str(path) in str(ei.value) and "camera.fps = 1000" in str(ei.value)


@pytest.mark.parametrize("fps", [30.0, 29.97])
def test_a_rig_file_at_30_and_29_97_fps_runs(tmp_path, fps):
    """`ballplate run --rig`: emulated board over the pty, simulated camera at the file's rate."""
    from ballplate.rig.record import load_log, load_summary

    rig = tmp_path / "lab.toml"
    # a generous reply timeout: the emulated board shares the machine with the test run
    rig.write_text(f"[camera]\nfps = {fps!r}\n[board]\ntimeout_ms = 500.0\n")
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--out", str(out), "--duration",
                                  "3", "--target", "40,-20", "--quiet"])
    assert r.exit_code == 0, r.output
    log, summary = load_log(out), load_summary(out)
    assert summary["rig"] == "emulator" and summary["status"] == "ok"
    assert len(log["t_s"]) == pytest.approx(3.0 * fps, abs=2)
    tc = log["t_capture_s"] - log["t_capture_s"][0]
    np.testing.assert_allclose(tc, np.arange(len(tc)) / fps, rtol=0, atol=1e-3 + 1e-9)
    assert summary["board"]["exchanges"] >= 2 * len(log["t_s"])  # every frame crossed the pty
    last = log["t_s"] >= log["t_s"][-1] - 0.5
    err = np.abs([log["x_m"][last].mean() - 0.04, log["y_m"][last].mean() + 0.02])
    assert np.all(err < 1e-3), err


# ---- replay ------------------------------------------------------------------------------------
def test_replay_of_a_29_97_fps_video_detects_the_ball(tmp_path):
    import cv2

    from ballplate.rig.record import load_log
    from ballplate.vision.camera import Camera
    from ballplate.vision.render import Renderer

    fps, n = 29.97, 45
    p = P.ideal()
    renderer = Renderer(Camera.from_params(p), p, seed=5)
    t = np.arange(n) / fps
    truth = np.stack([0.06 * np.cos(2.0 * t), 0.04 * np.sin(3.0 * t)], axis=1)  # m, level plate
    video = tmp_path / "plate.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps,
                             (p.camera.width, p.camera.height))
    for pos in truth:
        img = renderer.render(np.zeros(2), pos)
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    assert cv2.VideoCapture(str(video)).get(cv2.CAP_PROP_FPS) == pytest.approx(fps, abs=1e-3)
    rig = tmp_path / "lab.toml"
    rig.write_text("[camera]\nfps = 29.97\n")
    out = tmp_path / "replay"
    r = CliRunner().invoke(main, ["replay", str(video), "--rig", str(rig), "--out", str(out),
                                  "--quiet"])
    assert r.exit_code == 0, r.output
    assert f"replayed {n} frames" in r.output
    log = load_log(out)
    assert len(log["t_s"]) == n
    np.testing.assert_allclose(log["t_capture_s"] - log["t_capture_s"][0], t, atol=1e-6)
    assert np.all(log["found"] == 1)
    meas = np.stack([log["x_meas_m"], log["y_meas_m"]], axis=1)
    assert np.max(np.abs(meas - truth)) < 1e-3  # located where it was drawn, within 1 mm


def test_replay_of_a_video_faster_than_the_inner_loop_is_one_line_exit_2(tmp_path):
    import cv2

    video = tmp_path / "fast.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 1000.0, (64, 48))
    for _ in range(3):
        writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    rig = tmp_path / "lab.toml"
    rig.write_text("")
    r = CliRunner().invoke(main, ["replay", str(video), "--rig", str(rig), "--out",
                                  str(tmp_path / "out"), "--quiet"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and str(video) in lines[0] and "camera.fps = 1000" in lines[0]
