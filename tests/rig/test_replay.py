"""Replay of a recorded video with its tilt log: the tilt at each frame's capture time."""

from __future__ import annotations

import re

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.rig import replay as replay_mod
from ballplate.rig.record import VIDEO_NAME, load_log


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A simulated 2 s run on a circle with its annotated video (rig latency 30 ms)."""
    d = tmp_path_factory.mktemp("replay")
    runner = CliRunner()
    rig = d / "rig.toml"
    assert runner.invoke(main, ["rig", "init", str(rig)]).exit_code == 0
    run = d / "run"
    r = runner.invoke(main, ["run", "--rig", str(rig), "--out", str(run), "--duration", "2",
                             "--trajectory", "circle:50,8", "--video", "--quiet"])
    assert r.exit_code == 0, r.output
    assert (run / VIDEO_NAME).exists()
    return d, rig, run


def _replay(d, rig, run, name: str, latency_ms: float) -> float:
    """Replay ``run``'s video with a copy of ``rig`` at ``latency_ms``; rms |meas - run's|, m."""
    text = rig.read_text()
    assert re.search(r"^latency_ms = 30\.0$", text, re.M)
    rig_l = d / f"rig_{name}.toml"
    rig_l.write_text(re.sub(r"^latency_ms = 30\.0$", f"latency_ms = {latency_ms}", text,
                            flags=re.M))
    out = d / name
    r = CliRunner().invoke(main, ["replay", str(run / VIDEO_NAME), "--rig", str(rig_l), "--out",
                                  str(out), "--tilt-log", str(run / "log.csv"), "--quiet"])
    assert r.exit_code == 0, r.output
    a, b = load_log(run), load_log(out)
    assert len(b["t_s"]) == len(a["t_s"])
    err = np.hypot(a["x_meas_m"] - b["x_meas_m"], a["y_meas_m"] - b["y_meas_m"])
    assert np.isfinite(err).mean() > 0.95
    return float(np.sqrt(np.nanmean(err**2)))


def test_replay_uses_the_tilt_at_capture_time(recorded, monkeypatch):
    """Replayed localisation matches the run's x_meas/y_meas, whatever the rig's latency.

    The loop interpolates the encoder readings at each frame's capture time; replay
    feeds it, at each frame's delivery, the logged encoder tilt (read at ``t_s``)
    interpolated at the log's ``t_capture_s`` + the latency.  Measured (this 2 s
    circle, MJPG video): rms |replayed - logged| 0.051 mm with the recording's latency
    (30 ms) and 0.051 mm with a rig file saying 0 ms.  Taking the logged tilt by row
    (the delivery-time tilt, the old behaviour) gives 0.051 mm at 30 ms but 0.68 mm
    at 0 ms (13 times worse): the tilt lands one latency off the frame's capture.
    """
    d, rig, run = recorded
    same = _replay(d, rig, run, "same", 30.0)
    assert same < 1e-4  # 0.1 mm: the video is MJPG-compressed
    other = _replay(d, rig, run, "zero", 0.0)
    assert other < 1e-4

    def by_row(self):  # the old behaviour: the delivery-time tilt of the frame's row
        k = min(max(self.camera.index - 1, 0), len(self.tilts) - 1)
        return np.nan_to_num(self.tilts.tilt[k])

    monkeypatch.setattr(replay_mod.ReplayActuator, "measured_tilt", by_row)
    old = _replay(d, rig, run, "zero_by_row", 0.0)
    assert old > 3 * other


def test_replay_refuses_a_tilt_log_without_its_time_columns(recorded, tmp_path):
    d, rig, run = recorded
    log = tmp_path / "tilts.csv"
    log.write_text("t_s,alpha_rad,beta_rad\n0.0,0.0,0.0\n0.02,0.001,0.0\n")
    r = CliRunner().invoke(main, ["replay", str(run / VIDEO_NAME), "--rig", str(rig),
                                  "--out", str(tmp_path / "rep"), "--tilt-log", str(log),
                                  "--quiet"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.output
    assert str(log) in lines[0] and "t_capture_s" in lines[0] and "missing" in lines[0]


def test_tilt_log_interpolates_the_encoder_in_delivery_time():
    tl = replay_mod.TiltLog(np.array([0.0, 0.02, 0.04]), np.array([0.03, 0.05, 0.07]),
                            np.array([[0.0, 1.0], [0.2, np.nan], [0.4, 3.0]]))
    assert np.allclose(tl.encoder_at(0.04), [0.1, 1.5])  # NaN reading skipped
    assert np.allclose(tl.encoder_at(0.0), [0.0, 1.0])  # held before the first
    assert np.allclose(tl.encoder_at(1.0), [0.4, 3.0])  # and after the last
