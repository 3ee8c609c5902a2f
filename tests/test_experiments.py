"""Table 2 reproduced camera in the loop, metric definitions, and the CLI contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.control.registry import controller_names, resolve_name
from ballplate.experiments import (
    ExperimentError,
    check_on_plate,
    load_table2,
    simulate,
    step_metrics,
    table2,
)
from ballplate.loop import LOOP_COLUMNS
from ballplate.results import RunResult

ROW_KEYS = {"start_mm", "target_mm", "final_mm", "measured_mm", "error_mm", "settling_time_s",
            "overshoot_pct", "tracking_rms_mm", "tracking_max_mm", "tracking_lag_s"}


def test_table2_csv_is_the_printed_table():
    """Paper Table 2, rows 1-3 as printed (initial, expected, actual position, X/Y error, mm)."""
    rows = load_table2()
    assert [r.target for r in rows] == [(50, 50), (40, -20), (-20, 30)]
    assert [r.start for r in rows] == [(0, 0)] * 3
    assert [r.actual for r in rows] == [(49.21, 50.93), (39.62, -20.90), (-20.33, 30.65)]
    assert [r.error for r in rows] == [(0.79, 0.93), (0.38, 0.90), (0.33, 0.65)]
    for r in rows:  # the printed errors are |actual - target|
        np.testing.assert_allclose(np.abs(np.subtract(r.actual, r.target)), r.error, atol=1e-9)


@pytest.fixture(scope="module")
def table2_runs():
    """Table 2 camera in the loop for every registered controller, same rig and seed."""
    return {name: table2(name, seed=0) for name in controller_names(aliases=False)}


@pytest.mark.parametrize("controller", controller_names(aliases=False))
def test_table2_targets_reached_camera_in_the_loop(controller, table2_runs):
    """Each Table 2 experiment ends within the paper's 1 mm per axis (Table 2, sec. 5), on the
    default rig with rendered frames and the calibrated camera; the vision estimate agrees.
    The default controller also meets issue 4's targets: <= 0.2 mm per axis, settling
    (2 mm band) <= 2.0 s, overshoot <= 5 %."""
    res = table2_runs[controller]
    assert "rig calibration (9 tilts" in res.camera_source
    assert len(res.rows) == 3
    best = controller == resolve_name("default")
    for row, paper in zip(res.rows, res.paper, strict=True):
        assert set(row) == ROW_KEYS
        assert row["target_mm"] == list(paper.target)
        assert max(row["error_mm"]) < (0.2 if best else 1.0)
        assert np.max(np.abs(np.subtract(row["measured_mm"], row["final_mm"]))) < 0.3
        assert row["settling_time_s"] is not None
        assert row["settling_time_s"] <= (2.0 if best else 5.0)
        if best:
            assert row["overshoot_pct"] <= 5.0


def test_controllers_rank_on_the_same_rig_and_seeds(table2_runs):
    """On Table 2 (worst per-axis error and worst settling time over the three rows, all
    runs on RigParams() with seed 0) the default (LQR) beats the paper's PID on both, and
    the MPC settles faster than the default with a final error as small within the floor
    the calibrated camera leaves (0.02 mm; both are under 0.1 mm).  The MPC is not the
    default yet because it has not run on a real rig
    (``ballplate.control.registry.DEFAULT_CONTROLLER``)."""
    def worst(res):
        return (max(max(r["error_mm"]) for r in res.rows),
                max(r["settling_time_s"] for r in res.rows))

    default = resolve_name("default")
    # the same rig and seed: every controller's run starts from the same first frame
    first = {n: res.runs[0].result.xy()[0] for n, res in table2_runs.items()}
    for n in first:
        np.testing.assert_array_equal(first[n], first[default])
    assert set(table2_runs) == {"pid", default, "mpc"}
    e_pid, s_pid = worst(table2_runs["pid"])
    e_def, s_def = worst(table2_runs[default])
    e_mpc, s_mpc = worst(table2_runs["mpc"])
    assert e_def < e_pid and s_def < s_pid, ((e_def, s_def), (e_pid, s_pid))
    assert s_mpc < s_def and e_mpc < e_def + 0.02 and e_mpc < 0.1, (
        (e_mpc, s_mpc), (e_def, s_def))


def _synthetic(t, x, y, ref=None):
    sig = {c: np.full(t.shape, np.nan) for c in LOOP_COLUMNS}
    sig.update(t_s=t, x_m=x, y_m=y, x_meas_m=x, y_meas_m=y)
    if ref is not None:
        sig.update(x_ref_m=ref[0], y_ref_m=ref[1])
    return RunResult("loop", sig, status="ok")


def test_settling_and_overshoot_of_a_known_response():
    """x = D (1 - e^{-zwt}(cos + ...)): analytic overshoot exp(-pi z/sqrt(1-z^2))."""
    z, w = 0.5, 4.0
    t = np.arange(0, 10, 0.001)
    wd = w * np.sqrt(1 - z * z)
    s = 1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t))
    d = np.array([0.03, 0.04])  # 50 mm step
    res = _synthetic(t, d[0] * s, d[1] * s)
    row = step_metrics(res, (0, 0), d)
    assert row["overshoot_pct"] == pytest.approx(100 * np.exp(-np.pi * z / np.sqrt(1 - z * z)),
                                                 rel=1e-3)
    # settles when the envelope-bounded error last leaves 2 mm: compute directly
    err = np.abs(0.05 * (s - 1))
    last_out = t[np.nonzero(err > 0.002)[0][-1] + 1]
    assert row["settling_time_s"] == pytest.approx(last_out, abs=1e-9)
    assert row["final_mm"] == pytest.approx([30.0, 40.0], abs=1e-6)
    assert row["tracking_rms_mm"] is None


def test_tracking_rms_after_the_first_period():
    t = np.arange(0, 16, 0.02)
    ref = (0.05 * np.cos(t), 0.05 * np.sin(t))
    res = _synthetic(t, ref[0] + 0.001, ref[1], ref=ref)
    row = step_metrics(res, (0, 0), (0, 0), period=8.0)
    assert row["tracking_rms_mm"] == pytest.approx(1.0, rel=1e-9)
    assert row["settling_time_s"] is None
    # regression (U1): a run shorter than one period gave NaN, which --json printed as NaN
    # (not JSON); nothing to measure is None, like the other metrics
    short = step_metrics(res, (0, 0), (0, 0), period=20.0)
    assert short["tracking_rms_mm"] is None
    json.loads(json.dumps(short, allow_nan=False))


def _circle(t):
    w = 2 * np.pi / 8.0  # r = 50 mm, T = 8 s
    return np.stack([0.05 * np.cos(w * t), 0.05 * np.sin(w * t)], axis=1)


def _latent(t_cap, true, latency=0.03, lag=0.0):
    """A loop-like result: truth at capture, reference logged at delivery (capture + latency)."""
    t = t_cap + latency
    sig = {c: np.full(t.shape, np.nan) for c in LOOP_COLUMNS}
    ref = _circle(t)
    sig.update(t_s=t, t_capture_s=t_cap, x_m=true[:, 0], y_m=true[:, 1], x_meas_m=true[:, 0],
               y_meas_m=true[:, 1], x_ref_m=ref[:, 0], y_ref_m=ref[:, 1])
    return RunResult("loop", sig, status="ok")


def test_tracking_compares_the_ball_and_the_reference_at_the_same_instant():
    """The ball exactly on the circle at every capture, the reference logged 30 ms later:
    the row-by-row difference is 30 ms of path (1.18 mm); the metric finds 0."""
    t_cap = np.arange(0, 20, 0.02)
    res = _latent(t_cap, _circle(t_cap))
    row = step_metrics(res, (0, 0), (0, 0), period=8.0)
    # what is left is the linear interpolation of the logged reference between frames:
    # at most r (w h)^2 / 8 for a sampling step h = 20 ms (0.0015 mm)
    interp = 1e3 * 0.05 * (2 * np.pi / 8.0 * 0.02) ** 2 / 8
    assert row["tracking_rms_mm"] <= interp * 1.01 and row["tracking_max_mm"] <= interp * 1.01
    assert row["tracking_lag_s"] == pytest.approx(0.0, abs=1e-9)
    naive = np.linalg.norm(res.xy() - np.stack([res["x_ref_m"], res["y_ref_m"]], 1), axis=1)
    assert 1e3 * np.sqrt(np.mean(naive[t_cap >= 8] ** 2)) == pytest.approx(
        1e3 * 0.05 * 2 * np.sin(np.pi / 8 * 0.03), rel=1e-3)  # the chord of 30 ms: 1.18 mm
    # the same with the reference itself given: the same figures
    from ballplate.control.reference import parse_trajectory

    ref = parse_trajectory("circle:50,8", (0.0, 0.0))
    exact = step_metrics(res, (0, 0), (0, 0), period=8.0, reference=ref)
    assert exact["tracking_rms_mm"] < 1e-6 and exact["tracking_lag_s"] == 0.0


@pytest.mark.parametrize("lag", [0.05, 0.12, 0.3])
def test_a_planted_lag_is_found(lag):
    """The ball follows the circle ``lag`` s late: the lag is found to the 5 ms grid and the
    RMS is the chord of that lag (analytic: 2 r sin(pi lag / T))."""
    t_cap = np.arange(0, 24, 0.02)
    res = _latent(t_cap, _circle(t_cap - lag))
    row = step_metrics(res, (0, 0), (0, 0), period=8.0)
    assert row["tracking_lag_s"] == pytest.approx(lag, abs=2.5e-3)
    chord = 1e3 * 2 * 0.05 * np.sin(np.pi * lag / 8.0)
    assert row["tracking_rms_mm"] == pytest.approx(chord, rel=1e-3)
    assert row["tracking_max_mm"] == pytest.approx(chord, rel=1e-3)


def test_settling_is_read_at_the_capture_instant():
    """An exponential approach captured at t_cap: the settling time is the capture time
    the ball entered the band, not the delivery time 30 ms later."""
    t_cap = np.arange(0, 6, 0.02)
    x = 0.05 * (1 - np.exp(-t_cap / 0.4))
    res = _latent(t_cap, np.stack([x, 0 * x], 1))
    row = step_metrics(res, (0, 0), (0.05, 0))
    first_in = t_cap[np.nonzero(np.abs(x - 0.05) <= 0.002)[0][0]]
    assert row["settling_time_s"] == pytest.approx(first_in, abs=1e-9)


def test_never_settling_gives_none():
    t = np.arange(0, 5, 0.02)
    res = _synthetic(t, 0.01 * np.sin(t), 0 * t)
    assert step_metrics(res, (0, 0), (0.05, 0))["settling_time_s"] is None


def test_cli_experiment_table2_json_and_run_folder(tmp_path):
    out = tmp_path / "t2"
    r = CliRunner().invoke(main, ["experiment", "table2", "--json", "--out", str(out)])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["controller"] == "lqr" and len(obj["rows"]) == 3
    assert [row["target_mm"] for row in obj["rows"]] == [[50, 50], [40, -20], [-20, 30]]
    assert all(set(row) == ROW_KEYS for row in obj["rows"])
    assert json.loads((out / "summary.json").read_text()) == obj
    assert (out / "fig6.png").stat().st_size > 10_000
    for i in (1, 2, 3):
        assert (out / f"run{i}" / "log.csv").exists()


def test_simulate_rejects_bad_input():
    with pytest.raises(ExperimentError, match="start .* off the plate"):
        simulate((0.2, 0.0), (0.0, 0.0), vision=False)
    with pytest.raises(ExperimentError, match="trajectory"):
        simulate((0, 0), (0, 0), trajectory="spiral:5,5", vision=False)
    with pytest.raises(ExperimentError, match="unknown controller"):
        simulate((0, 0), (0.01, 0), controller="smc", vision=False)
    with pytest.raises(ExperimentError, match="duration"):
        simulate((0, 0), (0.01, 0), duration=0.5, vision=False)


def test_trajectories_leaving_the_plate_are_rejected():
    """Regression (U1): a trajectory whose path left the plate ran until the ball fell off.
    A circle of radius R about c reaches c + R; at the limit it passes, past it it fails."""
    from ballplate.control.reference import Circle, Figure8, Square
    from ballplate.model.params import RigParams

    params = RigParams()
    hw = params.plate.half_width - params.ball.radius
    check_on_plate(Circle((0.0, 0.0), hw - 1e-6, 8.0), params, "circle")
    check_on_plate(Square((0.0, 0.0), hw - 1e-6, 8.0), params, "square")
    for ref in (Circle((0.002, 0.0), hw, 8.0), Circle((0.0, -0.002), hw, 8.0),
                Figure8((0.0, 0.0), hw + 1e-3, 8.0), Square((0.0, 0.01), hw, 8.0)):
        with pytest.raises(ExperimentError, match="off the plate"):
            check_on_plate(ref, params, "spec")
    with pytest.raises(ExperimentError, match=r"trajectory 'circle:50,8' reaches \[150.0, 100.0\]"):
        simulate((0, 0), (0.1, 0.1), trajectory="circle:50,8", vision=False)


def test_cli_simulate_json_contract(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["simulate", "--start", "10,-5", "--target", "-20,25",
                                  "--duration", "4", "--json", "--out", str(out)])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert set(obj) == {"controller", "rows"} and obj["controller"] == "lqr"
    (row,) = obj["rows"]
    assert set(row) == ROW_KEYS and row["start_mm"] == [10.0, -5.0]
    assert max(row["error_mm"]) < 1.0
    assert (out / "log.csv").exists() and (out / "summary.json").exists()
    assert any(out.glob("*.png"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"] == obj["rows"]


def test_cli_trajectory_reports_tracking(tmp_path):
    """--trajectory: the ball starts at --start, the reference is centred on --target."""
    out = tmp_path / "circle"
    r = CliRunner().invoke(main, ["simulate", "--start", "-10,5", "--target", "20,-10",
                                  "--trajectory", "circle:40,4", "--duration", "6", "--json",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)["rows"][0]
    assert row["tracking_rms_mm"] is not None and row["tracking_rms_mm"] < 3.0
    assert row["start_mm"] == [-10.0, 5.0] and row["target_mm"] == [20.0, -10.0]
    from ballplate.rig.record import load_log

    log = load_log(out)
    t = log["t_s"]
    np.testing.assert_allclose([log["x_m"][0], log["y_m"][0]], [-0.010, 0.005], atol=2e-4)
    one = (t >= 1.0) & (t < 5.0)  # one whole period of the reference
    ref = np.stack([log["x_ref_m"][one], log["y_ref_m"][one]], axis=1)
    np.testing.assert_allclose(ref.mean(axis=0), [0.020, -0.010], atol=2e-4)
    np.testing.assert_allclose(np.linalg.norm(ref - [0.020, -0.010], axis=1), 0.040, rtol=1e-6)


def test_progress_bar_on_stderr_keeps_json_stdout_clean(tmp_path, monkeypatch):
    """And without --out a run still gets its folder, runs/<timestamp>-simulate."""
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, ["simulate", "--target", "10,0", "--duration", "2", "--json"])
    assert r.exit_code == 0, r.output
    json.loads(r.stdout)  # stdout is the JSON object alone
    assert "simulate lqr" not in r.stderr  # no bar (nor its label alone) off a terminal
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.endswith("-simulate") and (folder / "log.csv").exists()
    quiet = CliRunner().invoke(main, ["simulate", "--target", "10,0", "--duration", "2",
                                      "--json", "--quiet", "--out", str(tmp_path / "q")])
    assert quiet.exit_code == 0 and quiet.stderr == ""


def test_every_command_has_help_with_examples():
    """--help works on every command and group and shows examples (issue 5: a CLI people
    enjoy)."""
    import click

    def walk(cmd, path):
        yield path
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                yield from walk(sub, [*path, name])

    paths = list(walk(main, []))
    assert ["experiment", "table2"] in paths and ["simulate"] in paths and ["demo"] in paths
    for path in paths:
        r = CliRunner().invoke(main, [*path, "--help"])
        assert r.exit_code == 0 and "Examples:" in r.output, path


@pytest.mark.parametrize("args, words", [
    (["simulate", "--target", "50"], "--target '50'"),
    (["simulate", "--target", "400,0"], "off the plate"),
    (["simulate", "--target", "0,0", "--controller", "smc"], "unknown"),
    (["simulate", "--target", "0,0", "--trajectory", "circle:5"], "trajectory"),
    (["experiment", "table2", "--controller", "nope"], "unknown"),
])
def test_cli_bad_input_is_one_line_exit_2(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.output
    assert not (tmp_path / "runs").exists()  # bad input leaves no run folder behind


def test_cli_demo_runs_pid_and_the_default_side_by_side(tmp_path, table2_runs):
    """`ballplate demo`: Table 2 for the paper's PID and the default controller on the same
    rig and seeds (its rows are those of table2() for each), both figures, one summary."""
    out = tmp_path / "demo"
    r = CliRunner().invoke(main, ["demo", "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    best = resolve_name("default")
    assert [run["controller"] for run in summary["runs"]] == ["pid", best]
    for run in summary["runs"]:
        assert run["rows"] == table2_runs[run["controller"]].rows
        assert (out / f"fig6_{run['controller']}.png").stat().st_size > 10_000
    assert f"{best} err X,Y mm" in r.stdout and "pid err X,Y mm" in r.stdout


@pytest.mark.parametrize("spec", ["circle:50,8", "figure8:50,8", "square:40,8"])
def test_default_controller_tracks_the_trajectories_camera_in_the_loop(spec):
    """Issue 4's tracking target, circle of 50 mm radius with an 8 s period: RMS distance
    to the moving reference after the first period <= 2 mm; the figure-8 and the square of
    the same scale are held to the same bound.  The metric is checked on the log: the true
    position at each capture against the reference at that capture instant."""
    from ballplate.control.reference import parse_trajectory

    run = simulate((0.0, 0.0), (0.0, 0.0), controller="default", trajectory=spec, seed=0)
    assert run.plant_status == "ok" and run.period == 8.0
    rms = run.row["tracking_rms_mm"]
    assert rms is not None and rms <= 2.0
    res = run.result
    tc = res["t_capture_s"]
    after = tc >= 8.0
    ref = parse_trajectory(spec, (0.0, 0.0))
    ref_c = np.array([ref(float(t)).position for t in tc[after]])
    err = np.linalg.norm(res.xy()[after] - ref_c, axis=1)
    assert rms == pytest.approx(1000.0 * np.sqrt(np.mean(err**2)), abs=1e-3)
    assert run.row["tracking_max_mm"] == pytest.approx(1000.0 * err.max(), abs=1e-3)
    assert 0.0 <= run.row["tracking_lag_s"] < 0.1


def test_simulated_paths_localise_with_a_camera_they_calibrated(monkeypatch, tmp_path):
    """Issue 10 item 5: run_closed_loop(camera=None) and `ballplate run` on the simulator
    localise with a camera calibrated on the simulator, never its true camera."""
    import ballplate.experiments as ex
    import ballplate.loop
    from ballplate.control.reference import Step
    from ballplate.model.params import RigParams

    p = RigParams()
    used = []
    real = ballplate.loop.VisionLocator

    class Spy(real):
        def __init__(self, camera, params, *a, **k):
            used.append(np.asarray(camera.M, float))
            super().__init__(camera, params, *a, **k)

    monkeypatch.setattr(ex, "VisionLocator", Spy)
    monkeypatch.setattr(ballplate.loop, "VisionLocator", Spy)
    ex.run_closed_loop(p, "default", Step((0, 0), (0, 0)), np.zeros(2), 0.1, seed=0)
    calibrated = np.asarray(ex.calibrated_camera(p, 0)[0].M, float)
    true = p.camera.matrix
    assert len(used) == 1
    np.testing.assert_array_equal(used[0], calibrated)
    assert not np.array_equal(used[0], true)
    # the CLI's run on the simulator, too; the summary says which camera
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, ["run", "--duration", "0.2", "--quiet", "--out", "runs"])
    assert r.exit_code in (0, 1), r.output
    np.testing.assert_array_equal(used[-1], calibrated)
    summary = json.loads(next(tmp_path.glob("runs/**/summary.json")).read_text())
    assert summary["camera"].startswith("rig calibration (9 tilts")
