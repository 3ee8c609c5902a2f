"""The live loop behind the dashboard, stepped by hand (unpaced, no thread, no web).

Every run is the seeded simulator with the camera in the loop (render, detect,
locate): same seed, same run.  Times are the loop's own clock (50 frames/s).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ballplate.control.registry import GainOverrides, make_controller
from ballplate.dashboard.engine import LiveLoop, make_trajectory
from ballplate.model.params import RigParams
from ballplate.rig.session import open_simulator

P = RigParams()
FPS = P.camera.fps


def run(live: LiveLoop, seconds: float) -> list[dict]:
    rows = []
    for _ in range(int(round(seconds * FPS))):
        rows.append(live.step_once())
    return rows


def err_mm(rows, target) -> np.ndarray:
    return np.array([math.hypot(r["x_m"] - target[0], r["y_m"] - target[1]) * 1e3 for r in rows])


@pytest.fixture
def live():
    lv = LiveLoop(open_simulator(P, seed=0), paced=False)
    yield lv
    lv.close()


def settle_time(rows, target, t_cmd, tol_mm=0.5) -> float:
    """Run time after ``t_cmd`` from which the true ball stays within ``tol_mm`` of ``target``."""
    e = err_mm(rows, target)
    bad = np.nonzero(e > tol_mm)[0]
    t = np.array([r["t_s"] for r in rows])
    return (t[bad[-1] + 1] if len(bad) else t[0]) - t_cmd


def test_target_settles_within_half_a_millimetre_in_three_seconds(live):
    run(live, 1.0)
    fut = live.post("target", target_m=(0.04, -0.03))
    rows = run(live, 4.0)
    t_cmd = fut.result(0)["t_s"]
    assert settle_time(rows, (0.04, -0.03), t_cmd) < 3.0
    assert err_mm(rows[-25:], (0.04, -0.03)).max() < 0.5


def cmd_steps(rows) -> np.ndarray:
    """Frame-to-frame change of the tilt command, largest axis, rad."""
    a = np.array([[r["alpha_cmd_rad"], r["beta_cmd_rad"]] for r in rows])
    return np.abs(np.diff(a, axis=0)).max(axis=1)


def change_mid_move(controller, to, edit, raw=False, at=0.6):
    """Change the gains ``at`` s into a 50 mm move (at 0.6 s the command changes fast); the
    steps of the command over the 10 frames before and the 4 after, and the live loop."""
    lv = LiveLoop(open_simulator(P, seed=0), controller=controller, paced=False)
    lv.post("target", target_m=(0.05, 0.02))
    rows = run(lv, at)
    gains = GainOverrides.from_dict(edit)
    built = make_controller(to, P, gains)
    if raw:  # no handover: the new controller as built, no state carried, no offset
        lv.switch.active = built
        how = "raw"
    else:
        how = lv.post("gains", controller=to, gains=gains, built=built)
    rows += run(lv, 0.1)
    steps = cmd_steps(rows)
    return steps[-15:-5], steps[-5:-1], lv, how, built


BOUND = 5e-4  # rad: handover steps may exceed the largest step before by this much


@pytest.mark.parametrize("controller, to, edit, at", [
    ("lqr", "lqr", {"lqr": {"pos": 0.002, "vel": 0.02}}, 0.6),
    ("pid", "pid", {"pid": {"kp": [0.9, 0.9], "kd": [0.5, 0.5]}}, 0.6),
    # another controller mid-move follows its own (faster) course: switched at rest here
    ("lqr", "pid", {}, 4.0),
])
def test_gain_change_is_bumpless_and_takes_effect(controller, to, edit, at):
    before, handover, lv, fut, built = change_mid_move(controller, to, edit, at=at)
    try:
        assert fut.result(0)["bumpless"] == ("set_gains" if controller == to == "pid"
                                             else "offset")
        # no jump: the command changes at the handover no faster than just before it
        assert handover.max() <= before.max() + BOUND
        # the gains took effect: the running controller is the new one
        info = lv.gain_info()
        assert info["controller"] == to
        if to == "lqr":
            assert np.allclose(lv.switch.active.K, built.K)
            assert not np.allclose(built.K, make_controller("lqr", P).K)
        else:
            gains = lv.switch.active.pids[0].gains
            assert gains == built.gains[0]
            table = next(t for t in info["tables"] if t["name"] == "pid")
            assert [k["value"] for k in table["keys"]][0] == [gains.kp, gains.kp]
        # and the loop brings the ball to the target
        assert err_mm(run(lv, 4.0)[-25:], (0.05, 0.02)).max() < 1.0
    finally:
        lv.close()


@pytest.mark.parametrize("controller, to, edit", [
    ("lqr", "lqr", {"lqr": {"pos": 0.002, "vel": 0.02}}),
    ("pid", "pid", {"pid": {"kp": [0.9, 0.9], "kd": [0.5, 0.5]}}),
])
def test_the_jump_check_sees_a_swap_without_the_handover(controller, to, edit):
    """The same changes swapped raw do jump: the check above can fail."""
    before, handover, lv, _, _ = change_mid_move(controller, to, edit, raw=True)
    lv.close()
    assert handover.max() > before.max() + BOUND


def test_level_levels_and_start_resumes(live):
    live.post("target", target_m=(0.06, 0.0))
    run(live, 1.0)  # moving: the plate is tilted
    assert max(abs(live.latest.row["beta_cmd_rad"]), abs(live.latest.row["alpha_cmd_rad"])) > 0.005
    assert live.post("level").done() is False
    rows = run(live, 2.0)
    assert live.mode == "level"
    last = rows[-1]
    assert max(abs(last["alpha_true_rad"]), abs(last["beta_true_rad"])) < math.radians(0.1)
    assert max(abs(last["alpha_cmd_rad"]), abs(last["beta_cmd_rad"])) < math.radians(0.05)
    live.post("start")
    rows = run(live, 4.0)
    assert live.mode == "running"
    assert err_mm(rows[-25:], (0.06, 0.0)).max() < 1.0


def test_a_trajectory_starts_and_is_followed(live):
    ref = make_trajectory("circle", 0.05, 8.0, (0.0, 0.0))
    path = np.array([ref(t).position for t in np.linspace(8.0, 16.0, 181)])
    fut = live.post("trajectory", reference=ref, spec={"kind": "circle"}, path=path)
    rows = run(live, 10.0)
    assert fut.result(0)["trajectory"] == {"kind": "circle"}
    late = [r for r in rows if r["t_s"] > 6.0]  # after the lead-in (1 s) and the ramp (4 s)
    radius = np.hypot([r["x_ref_m"] for r in late], [r["y_ref_m"] for r in late])
    assert np.allclose(radius, 0.05, atol=1e-9)
    track = np.hypot([r["x_m"] - r["x_ref_m"] for r in late],
                     [r["y_m"] - r["y_ref_m"] for r in late])
    assert np.median(track) < 2e-3
    assert live.latest.reference_path is path


def test_a_failing_command_leaves_the_loop_running(live):
    fut = live.post("target", target_m="not a point")
    live.step_once()
    with pytest.raises(Exception):  # noqa: B017 - any error: the request gets it
        fut.result(0)
    n = live.seq
    run(live, 0.2)
    assert live.seq == n + 10 and live.status == "live"


def test_record_toggle_writes_a_run_folder_with_the_gain_changes(live, tmp_path):
    live.out_root = str(tmp_path)
    fut = live.post("record", on=True)
    run(live, 0.5)
    folder = tmp_path / next(p.name for p in tmp_path.iterdir())
    assert fut.result(0)["recording"] == str(folder) == live.state()["recording"]
    gains = GainOverrides.from_dict({"lqr": {"pos": 0.003}})
    live.post("gains", controller="lqr", gains=gains, built=make_controller("lqr", P, gains))
    run(live, 0.5)
    done = live.post("record", on=False)
    live.step_once()
    assert done.result(0)["recorded"] == str(folder)
    assert live.state()["recording"] is None
    assert live.join_recordings(60.0)  # the summary and the plots: written off the loop thread
    assert {"log.csv", "summary.json", "config.toml", "gains.jsonl"} <= {
        p.name for p in folder.iterdir()}
    lines = (folder / "log.csv").read_text().splitlines()
    assert len(lines) == 1 + 50  # header + 1 s of frames
    assert {"t_s", "x_m", "proc_s", "latency_total_s"} <= set(lines[0].split(","))  # + timing
    events = [json.loads(x) for x in (folder / "gains.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events] == ["record", "change"]
    assert events[1]["gains"] == {"lqr": {"pos": 0.003}}
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["gain_changes"][-1]["gains"] == {"lqr": {"pos": 0.003}}
    assert summary["frames_logged"] == 50


def test_latency_budget_alarm():
    lv = LiveLoop(open_simulator(P, seed=0), paced=False, latency_budget=0.02)
    try:
        run(lv, 0.2)  # 30 ms latency > 20 ms: one alarm, not one per frame
        assert [a.kind for a in lv.loop.alarms] == ["latency"]
        assert lv.state()["alarms"][0]["kind"] == "latency"
    finally:
        lv.close()


class _Camera:
    """A camera with windows: the whole sensor is a known pattern, a window its crop."""

    capabilities = frozenset({"roi"})

    def __init__(self) -> None:
        self.image = (np.arange(480 * 640) % 251).astype(np.uint8).reshape(480, 640)
        self.asked: list = []

    def read(self, roi=None):
        from ballplate.interfaces import Frame

        self.asked.append(roi)
        if roi is None:
            return Frame(self.image.copy(), 0.0, len(self.asked))
        u0, v0, w, h = roi
        return Frame(self.image[v0:v0 + h, u0:u0 + w].copy(), 0.0, len(self.asked),
                     origin=(u0, v0))

    def close(self) -> None:
        pass


def test_the_tap_reads_the_whole_sensor_for_a_viewer_and_gives_the_loop_its_window():
    from ballplate.dashboard.engine import _Tap

    cam = _Camera()
    tap = _Tap(cam, full_ok=True)
    roi = (100, 50, 72, 72)
    plain = tap.read(roi)
    assert tap.full is None and cam.asked[-1] == roi  # no viewer: the window only
    tap.want_full = True
    cut = tap.read(roi)
    assert cam.asked[-1] is None and tap.want_full is False  # once, then windows again
    assert np.array_equal(cut.image, plain.image) and cut.origin == plain.origin == (100, 50)
    assert np.array_equal(tap.full, cam.image)
    tap.read(roi)
    assert cam.asked[-1] == roi and tap.full is None


def test_a_real_cameras_full_frame_is_encoded_as_is():
    import cv2

    from ballplate.dashboard.engine import Latest
    from ballplate.dashboard.view import ViewEncoder

    class Live:  # what the encoder reads of a live loop on a real camera
        simulated = False

    img = np.zeros((480, 640), np.uint8)
    img[200:240, 300:340] = 255
    latest = Latest(row={}, frame=None, full=img, roi=None, seq=1, capture_wall=0.0)
    jpeg = ViewEncoder(Live())._jpeg(latest)
    back = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 3
    assert ViewEncoder(Live())._jpeg(Latest({}, None, None, None, 2, 0.0)) is None
