"""Adding a camera backend is one class and one registration (docs/develop.md, "Adding a
camera or a board backend"): a camera defined here, registered from the test as a plug-in
would, is chosen by a rig file's ``[camera] backend``, runs through ``ballplate run``, and
passes the conformance checker; a camera that cannot work with the board is refused."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.interfaces import CAP_ROI, CAP_STATUS, CAP_TRUTH
from ballplate.registry import cameras
from ballplate.rig.record import load_log, load_summary
from ballplate.testing import check_frame_source


class CountingCamera:
    """The simulated rig's frames, counted: stands in for a new camera driver."""

    capabilities = frozenset({CAP_ROI, CAP_TRUTH, CAP_STATUS})
    opened: list[CountingCamera] = []

    def __init__(self, inner) -> None:
        self.inner = inner
        self.frames = 0
        CountingCamera.opened.append(self)

    @property
    def status(self) -> str:
        return self.inner.status

    def read(self, roi=None):
        frame = self.inner.read(roi)
        self.frames += frame is not None
        return frame

    def close(self) -> None:
        self.inner.close()


def open_counting(ctx):
    """Camera backend entry point: ``entry(ctx) -> FrameSource``."""
    return CountingCamera(ctx.simulated)


@pytest.fixture
def counting():
    cameras.register("counting", open_counting, source=None, boards=("simulated",),
                     description="the simulated rig's frames, counted (a test plug-in)")
    CountingCamera.opened.clear()
    yield
    cameras.unregister("counting")


def test_a_registered_camera_runs_through_a_rig_file(counting, tmp_path):
    rig = tmp_path / "lab.toml"
    rig.write_text('[camera]\nbackend = "counting"\n[board]\nbackend = "simulated"\n'
                   '[controller]\ntarget_mm = [30.0, -20.0]\n')
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--duration", "4", "--quiet",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert load_summary(out)["backends"] == {"camera": "counting", "board": "simulated"}
    (cam,) = CountingCamera.opened
    log = load_log(out)
    assert cam.frames >= len(log["t_s"]) > 150  # every logged frame came through it
    last = log["t_s"] >= log["t_s"][-1] - 1.0
    err = [abs(log["x_m"][last].mean() - 0.030), abs(log["y_m"][last].mean() + 0.020)]
    assert max(err) < 1e-3, err


def test_it_is_listed_checked_and_refused_with_a_board_it_does_not_name(counting, tmp_path):
    assert "counting" in cameras.names()
    r = CliRunner().invoke(main, ["rig", "init", str(tmp_path / "t.toml")])
    assert r.exit_code == 0
    assert "#   counting: the simulated rig's frames, counted" in (tmp_path / "t.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text('[camera]\nbackend = "counting"\n[board]\nbackend = "emulator"\n')
    r = CliRunner().invoke(main, ["run", "--rig", str(bad), "--quiet"])
    assert r.exit_code == 2 and "needs board backend 'simulated'" in r.output, r.output


def test_it_passes_the_frame_source_checker(counting):
    from ballplate.model.params import RigParams
    from ballplate.rig.simulated import SimulatedRig

    def make():
        return CountingCamera(SimulatedRig(RigParams(), seed=1, ball_pos=(0.01, 0.02)))

    check_frame_source(make(), again=make)
    assert np.all([c.frames > 0 for c in CountingCamera.opened])
