"""Frames of another size than the rig file's camera (issue 11, item 3).

A 320x240 video against a 640x480 rig file found the ball in 0 of 100 frames and
exited 0; now the first frame ends the run: exit 2, one line naming the source,
both sizes and the keys to change.
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.errors import FrameSizeError
from ballplate.rig.record import load_summary

cv2 = pytest.importorskip("cv2")


def _video(path, width: int, height: int, frames: int = 5) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (width, height))
    for _ in range(frames):
        writer.write(np.full((height, width, 3), 60, np.uint8))
    writer.release()


def _one_line_naming(output: str, *needles: str) -> str:
    lines = output.strip().splitlines()
    assert len(lines) == 1, output
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_opencv_camera_refuses_a_first_frame_of_another_size(tmp_path):
    from ballplate.rig.cameras import OpenCVCamera

    path = tmp_path / "clip.avi"
    _video(path, 160, 120)
    cam = OpenCVCamera(path, expected_size=(640, 480), size_from="lab.toml")
    with pytest.raises(FrameSizeError) as info:
        cam.read(roi=(0, 0, 32, 32))  # checked on the whole frame, before the ROI is cut
    cam.close()
    msg = str(info.value)
    assert f"video file {path}" in msg and "160x120 px" in msg and "640x480 px" in msg
    assert "lab.toml" in msg and "camera.width = 160, camera.height = 120" in msg
    assert "camera.calibration" in msg and "\n" not in msg
    cam = OpenCVCamera(path, expected_size=(160, 120))  # the right size plays
    assert [cam.read().image.shape for _ in range(5)] == [(120, 160)] * 5
    cam.close()


def test_replay_of_a_video_of_another_size_is_exit_2_with_one_line(tmp_path):
    video = tmp_path / "small.avi"
    _video(video, 320, 240)
    rig = tmp_path / "lab.toml"
    rig.write_text("[camera]\nfps = 25\n")
    out = tmp_path / "replay"
    r = CliRunner().invoke(main, ["replay", str(video), "--rig", str(rig), "--out", str(out),
                                  "--quiet"])
    assert r.exit_code == 2, r.output
    _one_line_naming(r.output, str(video), "320x240", "640x480", str(rig), "camera.width")
    s = load_summary(out)
    assert s["status"] == "error" and s["exit_code"] == 2 and "320x240" in s["message"]
    # the rig file saying the video's size: replayed, no error
    rig.write_text("[camera]\nfps = 25\nwidth = 320\nheight = 240\n")
    r = CliRunner().invoke(main, ["replay", str(video), "--rig", str(rig), "--out",
                                  str(tmp_path / "replay2"), "--quiet"])
    assert "320x240" not in r.output


def test_run_with_a_video_camera_of_another_size_is_exit_2_with_one_line(tmp_path):
    from ballplate.model.params import RigParams
    from ballplate.rig.emulator import BoardEmulator

    video = tmp_path / "small.avi"
    _video(video, 320, 240)
    rig = tmp_path / "lab.toml"
    out = tmp_path / "run"
    with BoardEmulator(RigParams(), clock="realtime") as em:
        # generous link timeouts: the emulator shares the test's interpreter
        rig.write_text(f'[camera]\nsource = "{video}"\nfps = 25\n[board]\nport = "{em.port}"\n'
                       "timeout_ms = 500\nwatchdog_ms = 2000\n")
        r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--out", str(out), "--quiet",
                                      "--duration", "2"])
    assert r.exit_code == 2, r.output
    _one_line_naming(r.output, str(video), "320x240", "640x480", str(rig), "camera.height")
    s = load_summary(out)
    assert s["status"] == "error" and s["exit_code"] == 2 and s["timing"]["frames"] == 0
