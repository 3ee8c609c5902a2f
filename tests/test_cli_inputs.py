"""What the command line takes and how a run that misses its goal ends (issue 11).

Regression tests from a new user's session: a target or start inside the plate
but outside the camera's view was accepted (the ball was lost or never seen, exit
0); trajectories needing more tilt than the limit gives were accepted (the ball
left the plate, exit 0); ``run --duration nan`` ran for ever; ``--target nan,0``
was "off the plate"; ``--duration inf`` "must be more than 1 s"; ``run --target
""`` ran to 50,50; ``--start`` was ignored with a serial board; ``rig init -``
wrote a file named "-"; ``simulate`` folders had no config.toml; a stray
"simulate lqr" line on stderr without a terminal; the emulator banner said
protocol v1 where the docs say 1.1.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner

import ballplate.experiments
from ballplate.cli import main
from ballplate.errors import ExperimentError
from ballplate.experiments import run_failure, table2
from ballplate.loop import STATUS_CODES
from ballplate.model.params import RigParams
from ballplate.results import RunResult


def _one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("ballplate: error: ") and "Traceback" not in r.output
    return lines[0]


VIEW_END = "in that direction the view ends at [72.9, -72.9] mm"


# ---- out of the camera's view: refused before anything runs ----------------------------
@pytest.mark.parametrize("args, words", [
    (["simulate", "--target", "100,-100"], "--target [100.0, -100.0] mm is outside the camera"),
    (["simulate", "--start", "130,-130", "--target", "0,0"],
     "--start [130.0, -130.0] mm is outside the camera"),
    (["run", "--target", "100,-100"], "--target [100.0, -100.0] mm is outside the camera"),
    (["run", "--start", "130,-130"], "--start [130.0, -130.0] mm is outside the camera"),
])
def test_points_out_of_view_are_refused(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = _one_error_line(CliRunner().invoke(main, [*args, "--quiet"]))
    assert words in line and "640x480 px" in line and "+-10 deg" in line and VIEW_END in line
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("body, words", [
    ("[controller]\ntarget_mm = [100, -100]\n",
     "'controller.target_mm' = [100.0, -100.0] mm is outside the camera's view"),
    ("[controller]\nstart_mm = [130, -130]\n",
     "'controller.start_mm' = [130.0, -130.0] mm is outside the camera's view"),
])
def test_rig_file_points_out_of_view_are_refused(body, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rig = tmp_path / "lab.toml"
    rig.write_text(body)
    line = _one_error_line(CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet"]))
    assert str(rig) in line and words in line and VIEW_END in line
    assert not (tmp_path / "runs").exists()


def test_table2_checks_every_row_before_it_runs(tmp_path):
    """A camera that does not see the rows: refused before the first run, no folder."""
    p = RigParams()
    small = p.replace(camera=dataclasses.replace(p.camera, width=320, height=240))
    with pytest.raises(ExperimentError, match="outside the camera's view"):
        table2(params=small, vision=False, out_dir=tmp_path / "t2")
    assert not (tmp_path / "t2").exists()


# ---- trajectories: on the plate, in view, within the tilt limit ------------------------
@pytest.mark.parametrize("args, words", [
    (["simulate", "--target", "0,0", "--trajectory", "circle:100,0.5"],
     "trajectory 'circle:100,0.5' needs 15.79 m/s^2, more than the 0.61 m/s^2"),
    (["run", "--target", "0,0", "--trajectory", "figure8:60,2"],
     "trajectory 'figure8:60,2' needs"),
    (["simulate", "--target", "0,0", "--trajectory", "square:50,3"],
     "trajectory 'square:50,3' needs 1.03 m/s^2"),
    (["simulate", "--target", "0,0", "--trajectory", "circle:110,8"],
     "outside the camera's view"),
    (["run", "--target", "0,0", "--trajectory", "circle:110,8"], "outside the camera's view"),
])
def test_impossible_trajectories_are_refused(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = _one_error_line(CliRunner().invoke(main, [*args, "--quiet"]))
    assert words in line
    assert not (tmp_path / "runs").exists()


def test_rig_file_trajectory_beyond_the_tilt_limit(tmp_path, monkeypatch):
    """The rig file's own tilt limit counts: 2 deg allows a fifth of the 10 deg default."""
    monkeypatch.chdir(tmp_path)
    rig = tmp_path / "lab.toml"
    rig.write_text('[limits]\ntilt_deg = 2.0\n[controller]\ntarget_mm = [0, 0]\n'
                   'trajectory = "circle:50,3"\n')
    line = _one_error_line(CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet"]))
    assert f"{rig}: 'controller.trajectory': trajectory 'circle:50,3' needs 0.22" in line
    assert "x 2 deg" in line
    assert not (tmp_path / "runs").exists()


# ---- a run that misses its goal: exit 1, the reason in summary.json --------------------
@pytest.fixture
def no_view_check(monkeypatch):
    """Let points out of view through, to see how such a run ends."""
    monkeypatch.setattr(ballplate.experiments, "check_in_view", lambda *a, **k: None)


@pytest.mark.parametrize("args, reason", [
    (["simulate", "--start", "130,-130", "--target", "0,0", "--duration", "1.5"],
     "the ball was never seen (75 frames;"),
    (["run", "--start", "130,-130", "--duration", "1.5"], "the ball was never seen (75 frames;"),
    (["simulate", "--target", "100,-100", "--duration", "4"], "the ball left the plate at t = "),
    (["run", "--target", "100,-100", "--duration", "4"], "the ball left the plate at t = "),
])
def test_a_run_that_misses_its_goal_exits_1_with_the_reason(args, reason, tmp_path,
                                                            no_view_check):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, [*args, "--quiet", "--out", str(out)])
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"ballplate: failed: {reason}")
    assert str(out) in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 1 and summary["reason"].startswith(reason)
    assert "\n" not in summary["reason"]


def test_run_failure_names_a_lost_ball_and_an_ended_source():
    t = np.arange(10) * 0.02
    tracked, lost = STATUS_CODES["tracking"], STATUS_CODES["lost"]
    status = np.array([tracked] * 6 + [lost] * 4, float)
    res = RunResult("loop", {"t_s": t, "status": status}, status="lost")
    assert run_failure(res) == "the ball was lost at t = 0.12 s and not found again"
    ok = RunResult("loop", {"t_s": t, "status": np.full(10, float(tracked))}, status="ok")
    assert run_failure(ok) is None
    ended = RunResult("loop", {"t_s": t, "status": np.full(10, float(tracked))},
                      status="source_ended")
    assert run_failure(ended) == ("the camera source ended at t = 0.18 s, before the end of "
                                  "the run")


def test_a_run_that_reaches_its_goal_exits_0(tmp_path):
    out = tmp_path / "ok"
    r = CliRunner().invoke(main, ["simulate", "--target", "20,0", "--duration", "2", "--quiet",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 0 and "reason" not in summary


# ---- options ------------------------------------------------------------------------------
@pytest.mark.parametrize("args, words", [
    (["run", "--duration", "nan"], "--duration nan: not a number"),
    (["run", "--duration", "inf"], "--duration inf: must be finite"),
    (["simulate", "--target", "0,0", "--duration", "nan"], "--duration nan: not a number"),
    (["simulate", "--target", "0,0", "--duration", "inf"], "--duration inf: must be finite"),
    (["simulate", "--target", "nan,0"], "--target 'nan,0': nan is not a number"),
    (["run", "--target", "0,inf"], "--target '0,inf': inf must be finite"),
    (["run", "--start", "nan,nan"], "--start 'nan,nan': nan is not a number"),
    (["run", "--target", ""], "--target '': expected two numbers X,Y"),
    (["run", "--start", ""], "--start '': expected two numbers X,Y"),
])
def test_option_values(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = _one_error_line(CliRunner().invoke(main, [*args, "--quiet"]))
    assert words in line and "off the plate" not in line
    assert not (tmp_path / "runs").exists()


def test_start_with_a_serial_board_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rig = tmp_path / "lab.toml"
    rig.write_text('[camera]\nsource = "0"\n[board]\nport = "/dev/ttyUSB9"\n')
    line = _one_error_line(CliRunner().invoke(main, ["run", "--rig", str(rig), "--start",
                                                     "10,10", "--quiet"]))
    assert "--start" in line and "board backend 'serial'" in line
    assert "the ball cannot be placed" in line
    assert not (tmp_path / "runs").exists()


def test_rig_init_dash_writes_to_stdout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, ["rig", "init", "-"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "-").exists()
    tomllib.loads(r.stdout)  # the template itself
    assert "[camera]" in r.stdout and "[board]" in r.stdout


def test_simulate_folder_records_its_configuration(tmp_path):
    out = tmp_path / "sim"
    r = CliRunner().invoke(main, ["simulate", "--start", "10,-5", "--target", "0,0",
                                  "--trajectory", "circle:20,2", "--duration", "1.5",
                                  "--seed", "7", "--controller", "pid", "--quiet",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    cfg = tomllib.loads((out / "config.toml").read_text())
    run = cfg["run"]
    assert run["seed"] == 7 and run["duration_s"] == 1.5 and run["controller"] == "pid"
    assert run["trajectory"] == "circle:20,2" and run["command"] == "simulate"
    assert run["start_m"] == pytest.approx([0.010, -0.005]) and run["target_m"] == [0.0, 0.0]
    assert cfg["params"]["ball"]["radius"] == RigParams().ball.radius


def test_no_progress_line_on_stderr_without_a_terminal(tmp_path):
    """click's bar prints its label alone when stderr is not a terminal: nothing now."""
    r = CliRunner().invoke(main, ["simulate", "--target", "10,0", "--duration", "1.5",
                                  "--out", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    assert r.stderr == ""


def test_emulator_banner_states_protocol_1_1():
    r = CliRunner().invoke(main, ["emulate-board", "--duration", "0.1", "--speed", "4"])
    assert r.exit_code == 0, r.output
    assert "(protocol 1.1, clock x4)" in r.stderr and "protocol v1" not in r.stderr
    help_line = next(ln for ln in CliRunner().invoke(main, ["--help"]).output.splitlines()
                     if "emulate-board" in ln)
    assert "protocol 1.1" in help_line


def _strict(text: str):
    """Parse JSON as strict parsers do: NaN and Infinity are not JSON."""
    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_never_seen_ball_still_writes_strict_json(tmp_path, no_view_check):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["simulate", "--start", "130,-130", "--target", "0,0",
                                  "--duration", "1.5", "--quiet", "--json", "--out", str(out)])
    assert r.exit_code == 1
    printed = _strict(r.stdout)
    summary = _strict((out / "summary.json").read_text())
    assert summary["exit_code"] == 1
    assert printed["rows"][0]["measured_mm"] == [None, None], printed
