"""Command-line behaviour across commands: bad input is exit 2 and one line on stderr.

Regression tests from a fresh-clone user test: click's own usage errors
were four lines (usage, hint, blank, error); negative seeds were runtime failures
(exit 1); ``run`` and ``emulate-board`` accepted positions and trajectories off the
plate; a device or video camera with the in-process emulator hung for ever (its
lock-step clock only advances with the simulated camera).
"""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from ballplate.cli import main


def _one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("ballplate: error: ") and "Traceback" not in r.output
    return lines[0]


@pytest.mark.parametrize("args, words", [
    (["simulate"], "Missing option '--target'"),
    (["simulate", "--target", "1,1", "--duration", "abc"], "'--duration'"),
    (["--bogus"], "--bogus"),
    (["simulat"], "Did you mean 'simulate'"),
    (["rig", "ini", "x.toml"], "rig: No such command 'ini'"),
    (["experiment", "table3"], "table3"),
    (["simulate", "--target", "1,1", "--seed", "-1"], "'--seed'"),
    (["run", "--seed", "-5"], "'--seed'"),
    (["emulate-board", "--seed", "-1"], "'--seed'"),
    (["calibrate", "--simulate", "--seed", "-2"], "'--seed'"),
    (["experiment", "table2", "--seed", "-1"], "'--seed'"),
])
def test_usage_errors_are_one_line_exit_2(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, args)
    line = _one_error_line(r)
    assert words in line and "--help" in line and "Usage:" not in r.output
    assert not (tmp_path / "runs").exists()


def test_no_command_still_shows_the_help():
    r = CliRunner().invoke(main, [])
    assert "Usage:" in r.output and "Commands:" in r.output and "simulate" in r.output
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0 and "Commands:" in r.output


def test_command_list_shows_whole_short_help():
    """click cut 'DLT camera calibration (paper eq.' at the first full stop."""
    r = CliRunner().invoke(main, ["--help"])
    line = next(ln for ln in r.output.splitlines() if ln.strip().startswith("calibrate"))
    assert "eq. 7-10" in line and not line.rstrip().endswith("eq.")


@pytest.mark.parametrize("args, words", [
    (["run", "--target", "500,0"], "--target [500.0, 0.0] mm is off the plate"),
    (["run", "--start", "0,-300"], "--start [0.0, -300.0] mm is off the plate"),
    (["run", "--trajectory", "circle:100,8"], "reaches [150.0, 50.0] mm"),
    (["simulate", "--target", "100,100", "--trajectory", "circle:50,8"], "off the plate"),
    (["simulate", "--target", "10,10", "--duration", "1"], "--duration 1: must be more"),
    (["emulate-board", "--ball", "200,0"], "--ball [200.0, 0.0] mm is off the plate"),
    (["emulate-board", "--duration", "-1"], "--duration -1"),
])
def test_run_positions_off_the_plate_are_bad_input(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = _one_error_line(CliRunner().invoke(main, args))
    assert words in line
    assert not (tmp_path / "runs").exists()  # nothing was run, no folder left behind


@pytest.mark.parametrize("body, words", [
    ('[controller]\ntarget_mm = [0, 140]\n', "'controller.target_mm' = [0.0, 140.0] mm is off"),
    ('[controller]\ntrajectory = "square:130,8"\n', "'controller.trajectory': trajectory"),
    ('[controller]\ntrajectory = "circle:5"\n', "'controller.trajectory': trajectory"),
    ('[camera]\nsource = "nope.mp4"\n[board]\nport = "/dev/ttyUSB9"\n',
     "'camera.source' = 'nope.mp4': no such video file"),
    ('[camera]\nsource = "lab.toml"\n', "cannot run with board backend 'emulator'"),
    ('[camera]\nsource = "0"\n', "run `ballplate emulate-board` and set board.port"),
    ('[camera]\nsource = "sim"\n[board]\nport = "/dev/ttyUSB9"\n',
     "(camera backend 'emulated') needs board backend 'emulator'"),
    ('[camera]\nbackend = "gige"\n', "'camera.backend' must be one of 'auto', 'opencv', 'video', "
                                      "'emulated', 'simulated', got 'gige'"),
    ('[camera]\nbackend = "opencv"\nsource = "front"\n[board]\nport = "/dev/ttyUSB9"\n',
     "'camera.source' = 'front': camera backend 'opencv' needs a device index"),
    ('[camera]\nsource = "0"\n[board]\nbackend = "replay"\n',
     "board backend 'replay' ('board.backend' = 'replay'), which takes camera backend 'video'"),
    ('[controller]\nname = "smc"\n', "'controller.name' must be one of 'pid', 'lqr', 'mpc', "
                                     "'default', 'policy:PATH', got 'smc'"),
])
def test_rig_file_mistakes_name_the_file_and_key(body, words, tmp_path, monkeypatch):
    """The camera cases used to hang: the in-process emulator's clock is lock-step."""
    monkeypatch.chdir(tmp_path)
    rig = tmp_path / "lab.toml"
    rig.write_text(body)
    line = _one_error_line(CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet"]))
    assert str(rig) in line and words in line
    assert not (tmp_path / "runs").exists()


def test_rig_init_into_a_missing_folder(tmp_path):
    target = tmp_path / "no" / "such" / "lab.toml"
    line = _one_error_line(CliRunner().invoke(main, ["rig", "init", str(target)]))
    assert str(target) in line and "cannot write" in line


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch):
    """The default folder name has whole seconds; a second run must not be refused."""
    import ballplate.rig.record

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ballplate.rig.record, "run_dir_name",
                        lambda name: f"20260101-000000-{name}")
    args = ["simulate", "--target", "5,0", "--duration", "1.2", "--quiet", "--json"]
    for _ in range(2):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert names == ["20260101-000000-simulate", "20260101-000000-simulate-2"]
    assert all((tmp_path / "runs" / n / "summary.json").exists() for n in names)


def test_replay_of_a_file_that_is_not_a_video(tmp_path, monkeypatch):
    """It was exit 1 with a message about the rig file's [camera] source."""
    monkeypatch.chdir(tmp_path)
    assert CliRunner().invoke(main, ["rig", "init", "lab.toml"]).exit_code == 0
    (tmp_path / "clip.avi").write_text("not a video\n")
    r = CliRunner().invoke(main, ["replay", "clip.avi", "--rig", "lab.toml", "--quiet"])
    line = _one_error_line(r)
    assert "clip.avi: cannot open as a video" in line
    assert not (tmp_path / "runs").exists()


def test_calibrate_simulate_refuses_a_threshold_it_would_ignore():
    """--simulate used to print 'threshold 1.00 px' whatever --threshold said."""
    line = _one_error_line(CliRunner().invoke(main, ["calibrate", "--simulate",
                                                     "--threshold", "0.02"]))
    assert "--threshold is used with POINTS.csv only" in line


def test_plot_redraws_each_run_of_a_table2_folder(tmp_path):
    """``experiment table2 --out DIR`` writes run1/..run3/; ``plot DIR`` redraws each."""
    r = CliRunner().invoke(main, ["experiment", "table2", "--quiet", "--out", str(tmp_path / "t2")])
    assert r.exit_code == 0, r.output
    for k in (1, 2, 3):
        (tmp_path / "t2" / f"run{k}" / "path.png").unlink()
    r = CliRunner().invoke(main, ["plot", str(tmp_path / "t2")])
    assert r.exit_code == 0, r.output
    assert all((tmp_path / "t2" / f"run{k}" / "path.png").stat().st_size > 0 for k in (1, 2, 3))
