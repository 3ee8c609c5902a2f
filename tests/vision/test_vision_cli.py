"""`ballplate detect`, `ballplate vision setup`, ball_not_found and ball_size in runs,
the [detector] and [scene] rig sections, colour frames from a camera."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.experiments import run_failure
from ballplate.loop import Loop, VisionLocator
from ballplate.model.params import RigParams
from ballplate.rig.rigfile import dump_rig, load_rig, rig_from_dict
from ballplate.rig.simulated import SimulatedRig
from ballplate.vision.scene import SCENES, silhouette_centre


def _run_video(tmp_path, name="orange_on_grey", n=40):
    """A video (lossless FFV1) of a simulated run's full frames, and its true centres."""
    p = RigParams()
    rig = SimulatedRig(p, seed=0, ball_pos=(0.04, -0.02), ball_vel=(-0.15, 0.1),
                       scene=SCENES[name])
    path = tmp_path / "run.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 50.0, (640, 480))
    if not w.isOpened():
        pytest.skip("no FFV1 encoder in this OpenCV build")
    rows = ["index,u,v"]
    for k in range(n):
        f = rig.read()
        w.write(f.image)
        e = silhouette_centre(rig.camera, p, f.truth["tilt"], f.truth["ball_pos"])
        rows.append(f"{k},{e[0]:.5f},{e[1]:.5f}")
    w.release()
    (tmp_path / "truth.csv").write_text("\n".join(rows) + "\n")
    return path, tmp_path / "truth.csv"


def test_detect_on_a_video_of_a_run_matches_the_simulator_truth(tmp_path):
    video, truth = _run_video(tmp_path)
    r = CliRunner().invoke(main, ["detect", str(video), "--truth", str(truth), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert set(out) == {"frames", "found_pct", "median_ms", "error"}
    assert len(out["frames"]) == 40 and out["found_pct"] == 100.0 and out["median_ms"] > 0
    assert set(out["frames"][0]) == {"index", "found", "u", "v", "radius_px", "reason"}
    assert out["error"]["n"] == 40 and out["error"]["rms_px"] < 0.1
    # with the rig file's camera model too, and in words
    rig = tmp_path / "lab.toml"
    rig.write_text("")
    r = CliRunner().invoke(main, ["detect", str(video), "--rig", str(rig), "--truth", str(truth)])
    assert r.exit_code == 0 and "found in 40 of 40 frames (100.0 %)" in r.stdout
    assert "centre error over 40 frames: RMS" in r.stdout


def test_detect_on_images_and_folders_and_bad_input(tmp_path):
    p = RigParams()
    from ballplate.vision.camera import Camera
    from ballplate.vision.render import Renderer

    plain = SCENES["dark_on_light"].replace(markers=False)  # a plain plate: no marker dots
    ren = Renderer(Camera.from_params(p), p, seed=0, scene=plain)
    shots = tmp_path / "shots"
    shots.mkdir()
    cv2.imwrite(str(shots / "b.png"), ren.render((0, 0), (0.02, 0.0)))
    cv2.imwrite(str(shots / "a.png"), ren.render((0, 0), None))  # no ball, first by name
    r = CliRunner().invoke(main, ["detect", str(shots), "--json"])
    out = json.loads(r.stdout)
    assert [f["found"] for f in out["frames"]] == [False, True] and out["found_pct"] == 50.0
    assert out["frames"][0]["u"] is None and out["frames"][0]["reason"]
    one = CliRunner().invoke(main, ["detect", str(shots / "b.png")])
    assert one.exit_code == 0 and "found in 1 of 1 frames" in one.stdout
    for args, msg in [([str(tmp_path / "nope.png")], "no such file"),
                      ([str(tmp_path)], "no images in this folder"),
                      ([str(shots), "--truth", str(tmp_path / "t.csv")], "cannot read")]:
        bad = CliRunner().invoke(main, ["detect", *args])
        assert bad.exit_code == 2 and msg in bad.stderr and "Traceback" not in bad.output
    (tmp_path / "t.csv").write_text("index,u,v\n0,1.0,x\n")
    bad = CliRunner().invoke(main, ["detect", str(shots), "--truth", str(tmp_path / "t.csv")])
    assert bad.exit_code == 2 and "row 2" in bad.stderr


def test_vision_setup_writes_the_detector_section(tmp_path):
    from ballplate.vision.camera import Camera
    from ballplate.vision.render import Renderer

    p = RigParams()
    small = p.replace(ball=replace(p.ball, radius=0.7 * p.ball.radius))
    ren = Renderer(Camera.from_params(small), small, seed=0, scene=SCENES["orange_on_grey"])
    shots = tmp_path / "shots"
    shots.mkdir()
    for k, x in enumerate((-0.05, 0.0, 0.04)):
        cv2.imwrite(str(shots / f"{k}.png"), ren.render((0.0, 0.0), (x, 0.02)))
    cv2.imwrite(str(tmp_path / "empty.png"), ren.render((0.0, 0.0), None))
    rig = tmp_path / "lab.toml"
    r = CliRunner().invoke(main, ["vision", "setup", str(shots), "--rig", str(rig),
                                  "--background", str(tmp_path / "empty.png")])
    assert r.exit_code == 0, r.output
    assert "ball found in 3 of 3 frames" in r.stdout and "looks -30 %" in r.stderr
    cfg = load_rig(rig)
    assert cfg.detector.radius_scale == pytest.approx(0.7, abs=0.04)
    assert cfg.detector.ball_lab[2] > 170  # orange: b* well above neutral (128)
    det = cfg.detector.make(Camera.from_params(p), p)
    d = det.detect(cv2.imread(str(shots / "1.png")))
    assert d.found and not d.size_mismatch  # the gate now follows the measured size
    nothing = CliRunner().invoke(main, ["vision", "setup", str(tmp_path / "empty.png"),
                                        "--rig", str(rig), "--background",
                                        str(tmp_path / "empty.png")])
    assert nothing.exit_code == 2 and "found in none" in nothing.stderr


def test_rig_file_detector_and_scene_sections_round_trip():
    import tomllib

    rig = rig_from_dict({"detector": {"ball_lab": [150, 160, 180], "radius_scale": 0.8},
                         "scene": {"enabled": True, "shadow": 0.5, "distractor": True,
                                   "distortion": [-0.1, 0, 0, 0, 0]},
                         "limits": {"ball_not_found_ms": 1500}})
    assert rig_from_dict(tomllib.loads(dump_rig(rig))) == rig
    sc = rig.scene.scene()
    assert sc.shadow == 0.5 and sc.distractor_xy == (-0.06, 0.03) and sc.distortion[0] == -0.1
    assert rig.detector.model().lab == (150.0, 160.0, 180.0)
    assert rig.limits.ball_not_found == 1.5
    plain = rig_from_dict({})
    assert plain.scene.scene() is None and plain.detector.model().lab is None
    with pytest.raises(Exception, match="detector.polarity"):
        rig_from_dict({"detector": {"polarity": "dark"}})


def test_never_found_ends_the_run_ball_not_found_with_an_alarm():
    p = RigParams()
    rig = SimulatedRig(p, seed=0, ball_pos=(0.13, -0.13))  # out of the camera's view
    loop = Loop(rig, rig, make_controller("default", p), VisionLocator(rig.camera, p), p,
                not_found_timeout=1.0)
    r = loop.run(Step((0.0, 0.0), (0.0, 0.0)), duration=5.0)
    assert r.status == "ball_not_found" and len(r) == 50
    (alarm,) = r.meta["alarms"]
    assert alarm["kind"] == "ball_not_found" and alarm["t_s"] == pytest.approx(1.01, abs=0.02)
    reason = run_failure(r)
    assert reason == alarm["message"] and "not found in the first 1.01 s" in reason
    assert "\n" not in reason


def test_cli_run_never_found_exits_1_with_the_status_in_the_summary(tmp_path, monkeypatch):
    import ballplate.experiments

    monkeypatch.setattr(ballplate.experiments, "check_in_view", lambda *a, **k: None)
    rig = tmp_path / "lab.toml"
    rig.write_text('[limits]\nball_not_found_ms = 1000\n[controller]\nstart_mm = [130, -130]\n'
                   '[camera]\nsource = "sim"\nbackend = "simulated"\n[board]\n'
                   'backend = "simulated"\n')
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--duration", "4", "--quiet",
                                  "--out", str(out)])
    assert r.exit_code == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "the ball was not found in the first 1.0" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ball_not_found" and summary["exit_code"] == 1
    assert summary["alarms"][0]["kind"] == "ball_not_found"
    assert (out / "alarms.jsonl").read_text().count("ball_not_found") == 1


def test_a_ball_of_the_wrong_size_is_tracked_and_warned_about_once():
    p = RigParams()
    real = p.replace(ball=replace(p.ball, radius=1.3 * p.ball.radius))
    rig = SimulatedRig(real, seed=0, ball_pos=(0.03, 0.0), scene=SCENES["orange_on_grey"])
    ctl = make_controller("default", p)
    loop = Loop(rig, rig, ctl, VisionLocator(rig.camera, p), p)
    r = loop.run(Step((0.03, 0.0), (0.0, 0.0), smooth_time=ctl.step_smooth_time), duration=2.0)
    assert r.status == "ok" and np.all(r["found"] == 1)
    sizes = [a for a in r.meta["alarms"] if a["kind"] == "ball_size"]
    assert len(sizes) == 1 and "+3" in sizes[0]["message"]


def test_a_colour_video_is_delivered_in_colour_and_a_grey_one_in_grey(tmp_path):
    from ballplate.rig.cameras import OpenCVCamera

    for name, colour in (("c.avi", True), ("g.avi", False)):
        w = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter_fourcc(*"FFV1"), 25.0,
                            (64, 48))
        if not w.isOpened():
            pytest.skip("no FFV1 encoder in this OpenCV build")
        img = np.zeros((48, 64, 3), np.uint8)
        img[..., 2 if colour else slice(None)] = 200
        for _ in range(2):
            w.write(img)
        w.release()
        cam = OpenCVCamera(str(tmp_path / name))
        f = cam.read(roi=(10, 10, 20, 16))
        assert cam.colour is colour and f.image.shape == ((16, 20, 3) if colour else (16, 20))
        cam.close()
