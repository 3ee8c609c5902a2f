"""``render_mode="human"``: off-screen drawing (``MPLBACKEND=Agg``), pacing at render_fps,
the one-line error where no window can be opened, and a real window on a virtual display
(Xvfb, which the Makefile installs like Chromium)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
matplotlib = pytest.importorskip("matplotlib")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import ballplate.gym  # noqa: E402  (registers the environments)
from ballplate.errors import DisplayError  # noqa: E402
from ballplate.gym.env import BallPlateEnv  # noqa: E402
from ballplate.gym.viewer import FrameViewer  # noqa: E402

SRC = str(Path(__file__).resolve().parents[2] / "src")
START = {"start": (0.0, 0.0), "target": (0.05, 0.05)}


@pytest.mark.parametrize("env_id", ballplate.gym.ENV_IDS)
def test_human_mode_passes_the_checker_without_warnings(env_id, offscreen):
    env = gymnasium.make(env_id, render_mode="human")
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array", "human"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    assert env.unwrapped.viewer.frames > 0 and env.unwrapped.render() is None
    env.close()


def test_human_window_shows_the_rgb_array_frame_on_every_step(offscreen):
    human = BallPlateEnv(task="reach", render_mode="human", randomize=False)
    ref = BallPlateEnv(task="reach", render_mode="rgb_array", randomize=False)
    human.reset(seed=0, options=START)
    ref.reset(seed=0, options=START)
    zero = np.zeros(2, np.float32)
    for _ in range(3):
        human.step(zero)
        ref.step(zero)
    viewer = human.viewer
    assert viewer.frames == 4 and not viewer.windowed  # reset + 3 steps
    shown, frame = viewer.pixels(), ref.render()
    assert shown.shape == frame.shape
    # below the text line the window holds the camera frame pixel for pixel, target included
    assert np.array_equal(shown[40:], frame[40:])
    # the text line differs from the frame (the time and the distance are written there)
    assert not np.array_equal(shown[:40], frame[:40])
    other = BallPlateEnv(task="reach", render_mode="human", randomize=False)
    other.reset(seed=1)
    assert other.viewer.figure is not viewer.figure  # each env its own window
    other.close()
    human.close()
    assert viewer.figure is None and viewer.closed
    human.step(zero)  # after close: nothing drawn, no error
    assert viewer.frames == 4


def test_frames_are_paced_at_render_fps(offscreen):
    now = [0.0]
    waits: list[float] = []

    def sleep(s: float) -> None:
        waits.append(s)
        now[0] += s

    viewer = FrameViewer(25.0, clock=lambda: now[0], sleep=sleep)
    frame = np.zeros((40, 60, 3), np.uint8)
    viewer.show(frame)  # the first frame: at once
    viewer.show(frame)  # the next one: 1/25 s after it
    now[0] += 0.01      # 10 ms of work between frames: the wait is what remains
    viewer.show(frame)
    now[0] += 0.1       # late (slower than 25 fps): no wait, the slot starts again
    viewer.show(frame)
    viewer.show(frame)
    assert waits == pytest.approx([0.04, 0.03, 0.04])
    assert viewer.frames == 5
    viewer.close()
    with pytest.raises(ValueError, match="fps must be > 0"):
        FrameViewer(0.0)


def _env_without_display() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    env["PYTHONPATH"] = SRC
    return env


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="always has a display")
def test_no_display_is_a_one_line_error():
    code = ("import gymnasium, ballplate.gym\n"
            "from ballplate.errors import DisplayError\n"
            "try:\n"
            "    gymnasium.make('ballplate/Hold-v0', render_mode='human')\n"
            "except DisplayError as exc:\n"
            "    print('ERR', exc)\n"
            "env = gymnasium.make('ballplate/Hold-v0')\n"  # no render mode: no error
            "env.reset(seed=0)\n"
            "print('OK', env.render())\n")
    out = subprocess.run([sys.executable, "-c", code], env=_env_without_display(),
                         capture_output=True, text=True, timeout=300)
    lines = out.stdout.splitlines()
    assert out.returncode == 0, out.stderr
    assert lines[0].startswith("ERR render_mode='human' cannot open a window: no display")
    assert "rgb_array" in lines[0] and "xvfb-run" in lines[0] and "MPLBACKEND=Agg" in lines[0]
    assert lines[1] == "OK None" and len(lines) == 2
    assert issubclass(DisplayError, ValueError)


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (make test "
                    "installs the xvfb package)")
def test_a_window_opens_on_a_virtual_display_and_closing_it_stops_the_drawing():
    pytest.importorskip("tkinter")
    code = ("import numpy as np, gymnasium, ballplate.gym\n"
            "import matplotlib.pyplot as plt\n"
            "env = gymnasium.make('ballplate/Track-v0', render_mode='human')\n"
            "v = env.unwrapped.viewer\n"
            "env.reset(seed=1)\n"
            "for _ in range(5):\n"
            "    env.step(np.zeros(2, np.float32))\n"
            "w, h = v.figure.canvas.get_width_height()\n"
            "print(v.backend, v.windowed, v.frames, abs(w - 640) <= 1, abs(h - 480) <= 1)\n"
            "tk = v.figure.canvas.manager.window\n"
            "tk.tk.call(tk.protocol('WM_DELETE_WINDOW'))\n"  # as the window's close button
            "env.step(np.zeros(2, np.float32))\n"
            "print(v.closed, v.frames)\n"
            "env.close()\n")
    env = _env_without_display()
    out = subprocess.run(["xvfb-run", "-a", sys.executable, "-c", code], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["tkagg True 6 True True", "True 6"]
