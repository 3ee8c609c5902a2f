"""Calibration through the rig's backends (issue 10, item 2) and its check (item 6).

The simulated rig has a real rig's errors: whole encoder counts, gear backlash,
a level offset the encoders cannot see, sensor noise on the rendered frames.
Localisation is judged as a run uses it: balls imaged by the true camera,
located with the calibrated one at the tilt the encoders read.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.model.params import RigParams
from ballplate.rig.calibration import (
    calibrate_rig,
    check_calibration,
    encoder_tilt,
    localisation_error,
    tilt_grid,
)
from ballplate.rig.rigfile import load_rig
from ballplate.rig.simulated import SimulatedRig
from ballplate.vision.camera import Camera

P = RigParams()


def _mismatched(p: RigParams) -> RigParams:
    """Every mismatch at once (``ballplate.testing.mismatched_plant``)."""
    from ballplate.testing import mismatched_plant

    return mismatched_plant(p, "all")


@pytest.mark.parametrize(("plant", "seed"), [("nominal", 0), ("nominal", 1), ("mismatched", 2)])
def test_automatic_calibration_localises_within_the_issue_figures(plant, seed):
    truth = P if plant == "nominal" else _mismatched(P)
    rig = SimulatedRig(truth, seed=seed)
    cal = calibrate_rig(rig, rig, truth, Camera.from_params(truth))
    assert len(cal.tilts) == 9 and len(cal.result.inliers) == 81
    # the encoder tilts are what the fit used: whole counts, without the level offset
    np.testing.assert_allclose(cal.tilts, tilt_grid(), atol=2e-3)
    rms, worst = localisation_error(cal.camera, truth, Camera.from_params(truth))
    assert rms <= 0.1 and worst <= 0.3  # mm, issue 10 (measured 0.02 / 0.07)
    assert cal.result.sigma_px < 0.1 and cal.uncertainty.worst_mm < 0.05


@pytest.mark.parametrize("seed", [4, 5])
def test_noisy_clicks_are_refined_by_the_markers(seed):
    """Round trip: a calibration from 75 clicked points with 1 px noise (the paper's
    procedure, ``ballplate.sweep.noisy_camera``) as the starting camera of the marker
    procedure (``calibrate --rig`` with that calibration stored) on a mismatched rig: the
    localisation error shrinks from the clicks' to the markers' (measured RMS 0.19-0.23
    -> 0.022-0.026 mm, worst 0.43-0.66 -> 0.07-0.08 mm)."""
    from ballplate.sweep import noisy_camera

    truth = _mismatched(P)
    true_cam = Camera.from_params(truth)
    clicked = noisy_camera(truth, 1.0, seed)
    rms0, worst0 = localisation_error(clicked, P, true_cam)
    rig = SimulatedRig.mismatched(P, truth, seed=seed)
    cal = calibrate_rig(rig, rig, P, clicked)
    rms, worst = localisation_error(cal.camera, P, true_cam)
    assert rms0 > 0.1 and worst0 > 0.3  # mm: the clicks alone miss the sweep's 0.3 mm
    assert rms < rms0 / 4 and worst < worst0 / 3 and worst < 0.15


def test_the_rig_errors_are_in_the_data():
    """The encoder reading differs from the true tilt (level offset, whole counts): with the
    true tilts the world points would be off by tenths of a millimetre at the markers."""
    true = np.radians([[9.0, -9.0], [0.0, 0.0]])
    read = encoder_tilt(P, true)
    off = read - true
    assert np.all(np.abs(off) > 5e-4) and np.all(np.abs(off) < 3e-3)  # rad
    ideal = RigParams().ideal()
    np.testing.assert_allclose(encoder_tilt(ideal, true), true, atol=1e-12)


def test_check_holds_until_the_camera_is_knocked():
    rig = SimulatedRig(P, seed=3)
    cal = calibrate_rig(rig, rig, P, rig.camera, frames=2)
    ok = check_calibration(rig, rig, P, cal.camera)
    assert ok.found == ok.expected == 90 and ok.max_px < 0.3 and ok.max_mm < 0.2
    rig.move_camera(pitch=math.radians(0.5))
    moved = check_calibration(rig, rig, P, cal.camera)
    assert 10 < moved.rms_px < 15 and 5 < moved.rms_mm < 10  # 0.5 deg: ~12 px, ~7 mm


def _sim_rig(tmp_path):
    path = tmp_path / "sim.toml"
    path.write_text('# my lab rig: keep this comment\nname = "simlab"\n'
                    '[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n')
    return path


def test_cli_calibrate_rig_stores_and_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _sim_rig(tmp_path)
    r = CliRunner().invoke(main, ["calibrate", "--check", "--rig", str(path)])
    assert r.exit_code == 2 and "no calibration stored" in r.output
    r = CliRunner().invoke(main, ["calibrate", "--rig", str(path), "--poses", "2",
                                  "--frames", "2", "--out", "cal"])
    assert r.exit_code == 0, r.output
    assert "stored in [calibration]" in r.output and "1-sigma localisation error" in r.output
    text = path.read_text()
    assert text.startswith("# my lab rig: keep this comment")
    rig = load_rig(path)
    assert rig.calibration.stored and rig.calibration.poses == 4
    assert rig.calibration.uncertainty_worst < 1e-4  # m
    assert tomllib.loads(text)["calibration"]["markers"] == 36
    assert (tmp_path / "cal" / "uncertainty.png").stat().st_size > 0
    assert (tmp_path / "cal" / "calibration.json").exists()
    # calibrating again replaces the section, once
    r = CliRunner().invoke(main, ["calibrate", "--rig", str(path), "--poses", "2",
                                  "--frames", "1", "--out", "cal2", "--json"])
    assert r.exit_code == 0, r.output
    assert path.read_text().count("[calibration]") == 1
    r = CliRunner().invoke(main, ["calibrate", "--rig", str(path), "--check"])
    assert r.exit_code == 0 and "the calibration holds" in r.output
    # a run on this rig localises with the stored calibration
    r = CliRunner().invoke(main, ["run", "--rig", str(path), "--duration", "0.2", "--quiet",
                                  "--out", "run1"])
    assert r.exit_code in (0, 1), r.output
    import json

    summary = json.loads(next(tmp_path.glob("run1/**/summary.json")).read_text())
    assert summary["camera"] == f"the calibration stored in {path}"


def test_cli_calibrate_rig_refuses_mixed_inputs(tmp_path):
    path = _sim_rig(tmp_path)
    for extra in (["--simulate"], ["points.csv"], ["--threshold", "-1"]):
        r = CliRunner().invoke(main, ["calibrate", "--rig", str(path), *extra])
        assert r.exit_code == 2, (extra, r.output)
    r = CliRunner().invoke(main, ["calibrate", "--check"])
    assert r.exit_code == 2 and "--check needs --rig" in r.output


def test_a_poor_calibration_is_warned_about(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _sim_rig(tmp_path)
    path.write_text(path.read_text() + "[calibration]\naccuracy_mm = 0.01\n")
    r = CliRunner().invoke(main, ["calibrate", "--rig", str(path), "--poses", "2",
                                  "--frames", "1", "--out", "cal"])
    assert r.exit_code == 0, r.output
    assert "too poor for the rig's accuracy target" in r.output
    assert load_rig(path).calibration.accuracy == pytest.approx(1e-5)


class _Frames:
    """A frame source whose frames carry only their capture time (50 fps)."""

    def __init__(self):
        self.t = 0.0

    def read(self, roi=None):
        from types import SimpleNamespace

        self.t += 0.02
        return SimpleNamespace(t_capture=self.t)


class _Plate:
    """An actuator whose encoders read ``readings(k)`` at the k-th frame, rad."""

    def __init__(self, readings):
        self.readings, self.k = readings, -1

    def command_tilt(self, tilt):
        self.k += 1

    def measured_tilt(self):
        return self.readings(self.k)


COUNT = 2.87e-4  # rad of plate tilt per encoder count near 9 deg on the default rig


def test_a_pose_held_in_a_limit_cycle_of_counts_is_settled():
    """A dead zone with backlash makes the inner loop hunt one or two counts about the pose
    (seen on ``random_truth(5)``): the plate holds the pose, so after ``HUNT_WAIT`` it is
    settled."""
    from ballplate.rig.calibration import HUNT_WAIT, _settle

    pose = np.radians([-9.0, -9.0])
    cycle = [0, -1, -1, 0, 2]  # counts, period 5 frames, as the hunting rig reads
    plate = _Plate(lambda k: pose + COUNT * (0.23 + np.array([0, cycle[k % 5]])))
    frame = _settle(_Frames(), plate, pose, 3.0, None)
    assert HUNT_WAIT < frame.t_capture < HUNT_WAIT + 0.1  # a still plate was waited for first


def test_a_still_plate_is_settled_after_five_frames():
    from ballplate.rig.calibration import _settle

    pose = np.radians([9.0, 0.0])
    plate = _Plate(lambda k: pose + COUNT * (min(k, 3) - 3))  # a count a frame, then still
    assert _settle(_Frames(), plate, pose, 3.0, None).t_capture == pytest.approx(0.02 * 9)


def test_a_plate_creeping_through_the_band_is_not_settled():
    """A plate moving through the pose at 4 mrad/s (a count every 3.6 frames) stays within the
    band for 25 frames, yet it is moving: not settled, so the calibration says so."""
    from ballplate.rig.calibration import CalibrationError, _settle

    pose = np.radians([9.0, 0.0])
    plate = _Plate(lambda k: pose + COUNT * round(8e-5 * (k - 40) / COUNT) * np.array([1.0, 0.0]))
    with pytest.raises(CalibrationError, match="did not settle"):
        _settle(_Frames(), plate, pose, 3.0, None)


def test_a_hunting_rig_calibrates():
    """``random_truth(5)``: motor dead zone 0.12 V, backlash 2.9 mrad; its plate hunts a count
    or two about each pose and the calibration failed before a hunting plate counted as settled."""
    from ballplate.identify import random_truth

    truth = P.with_values(random_truth(5), source="random_truth(5)")
    rig = SimulatedRig.mismatched(P, truth, seed=5)
    cal = calibrate_rig(rig, rig, P, Camera.from_params(P))
    rms, worst = localisation_error(cal.camera, truth, Camera.from_params(truth))
    assert rms <= 0.1 and worst <= 0.3  # mm, issue 10
