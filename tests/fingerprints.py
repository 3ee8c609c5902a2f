"""Fingerprints of fixed-seed runs: plant rollouts, frames, detections, calibration, loops.

``python tests/fingerprints.py`` prints them as JSON; ``tests/test_fingerprints.py``
compares them with ``tests/data/fingerprints.json``, recorded with the library
versions it names.  A fingerprint is the SHA-256 (first 16 hex digits) of the
float64 bytes of the signals, in a fixed order, so any change of a bit shows.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np


def _h(*arrays) -> str:
    m = hashlib.sha256()
    for a in arrays:
        m.update(np.ascontiguousarray(np.asarray(a, float)).tobytes())
    return m.hexdigest()[:16]


def versions() -> dict[str, str]:
    """The numerical libraries whose builds the fingerprints depend on."""
    import cv2
    import numba
    import scipy

    return {"numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
            "opencv": cv2.__version__}


def fingerprints() -> dict[str, str]:
    from ballplate.control.reference import Step
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, TruthLocator, VisionLocator
    from ballplate.model import sim
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig
    from ballplate.vision.calibrate import simulate_calibration
    from ballplate.vision.camera import Camera
    from ballplate.vision.detect import BallDetector
    from ballplate.vision.render import Renderer

    P = RigParams()
    out = {}
    r = sim.simulate_voltage(P, lambda t: (1.0 if t < 0.2 else -0.5, 0.3), 1.0,
                             ball_pos=(0.02, -0.01), seed=3)
    out["simulate_voltage"] = _h(*[r[k] for k in sorted(r.names) if k != "t"])
    r = sim.simulate_tilt(P.ideal(), lambda t: ((0.01, -0.02), (0, 0), (0, 0)), 0.5,
                          ball_pos=(0.0, 0.01))
    out["simulate_tilt"] = _h(*[r[k] for k in sorted(r.names) if k != "t"])
    b = sim.BatchPlant(P, 8, seed=1)
    for _ in range(50):
        b.step(np.tile([0.5, -0.3], (8, 1)), 2)
    # the batch kernel's last bits differ between a kernel numba compiled in this process
    # and the same kernel loaded from numba's cache (its vectorised loops, see
    # kernels.batch_steps): the batch is hashed at 1e-9 (m, rad), far above that round-off
    out["batch"] = _h(np.round(b.ball_position(), 9), np.round(b.tilt(), 9))
    cam = Camera.from_params(P)
    ren = Renderer(cam, P, seed=2)
    imgs = [ren.render(np.array([0.01, -0.02]), np.array([0.03 * i, -0.02]),
                       ball_vel=np.array([0.1, 0])) for i in range(3)]
    out["render"] = _h(*imgs)
    det = BallDetector(cam, P)
    out["detect"] = _h([[d.u, d.v] for d in (det.detect(im) for im in imgs)])
    out["calibration"] = _h(simulate_calibration(P, seed=0).result.M)
    for ctrl in ("pid", "lqr"):
        for render in (False, True):
            rig = SimulatedRig(P, seed=4, ball_pos=(0.0, 0.0), render=render)
            loc = VisionLocator(rig.camera, P) if render else TruthLocator(seed=4)
            res = Loop(rig, rig, make_controller(ctrl, P), loc, P).run(
                Step((0.0, 0.0), (0.05, 0.05)), 1.0)
            # t_capture_true_s came later; without a believed latency it is t_capture_s
            assert np.array_equal(res["t_capture_true_s"], res["t_capture_s"])
            out[f"loop_{ctrl}_{'vision' if render else 'truth'}"] = _h(
                *[res[k] for k in sorted(res.names) if k != "t_capture_true_s"])
    return out


if __name__ == "__main__":
    json.dump({"versions": versions(), "fingerprints": fingerprints()}, sys.stdout, indent=1)
    print()
