"""The detector's first-call warm-up happens before a run asks for its first frame."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# A fresh interpreter: in this one earlier tests may have loaded the kernels already.
_SCRIPT = r"""
from ballplate import Loop, Step, VisionLocator, make_controller
from ballplate.rig.rigfile import BoardConfig, CameraConfig, RigConfig
from ballplate.rig.session import open_rig, run_session
from ballplate.vision import detect
from ballplate.vision.camera import Camera

opened = open_rig(RigConfig(camera=CameraConfig(backend="simulated"),
                            board=BoardConfig(backend="simulated")), seed=0)
p = opened.params
seen = []
read = opened.source.read
def first_read(roi=None):
    if not seen:  # the kernels compiled or loaded when the first frame is asked for?
        seen.append(len(detect._soft_moments.signatures) * len(detect._ellipse_spread.signatures)
                    * len(detect._track_grey.signatures))
    return read(roi)
opened.source.read = first_read
ctl = make_controller("default", p)
def loop(source, actuator, recorder):
    return Loop(source, actuator, ctl, VisionLocator(Camera.from_params(p), p), p,
                recorder=recorder)
r = run_session(opened, loop, Step((0.0, 0.0), (0.0, 0.0)), 0.1, None)
print(r.status, seen[0])
"""


def test_detector_kernels_are_loaded_before_the_first_frame_is_requested():
    """Without the warm-up the first frame's detection loads the numba kernels (0.23 s
    measured with a video camera and a separate emulator: the frames queued behind it came
    in a burst and the frame jitter read 18 ms on a 20 ms period; with it 0.1 ms)."""
    import ballplate

    src = str(Path(ballplate.__file__).resolve().parents[1])  # the ballplate under test
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    status, loaded = r.stdout.split()[-2:]
    assert status == "ok"
    assert int(loaded) > 0


def test_warm_up_detects_its_synthetic_ball():
    from ballplate.model.params import RigParams
    from ballplate.vision.camera import Camera
    from ballplate.vision.detect import BallDetector

    p = RigParams()
    det = BallDetector(Camera.from_params(p), p).warm_up()
    assert det.found and not det.partial  # so the full path (both kernels) ran
