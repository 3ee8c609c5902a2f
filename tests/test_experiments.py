"""Table 2 reproduced camera in the loop, metric definitions, and the CLI contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.experiments import (
    ExperimentError,
    load_table2,
    simulate,
    step_metrics,
    table2,
)
from ballplate.loop import LOOP_COLUMNS, LoopResult

ROW_KEYS = {"start_mm", "target_mm", "final_mm", "measured_mm", "error_mm", "settling_time_s",
            "overshoot_pct", "tracking_rms_mm"}


def test_table2_csv_is_the_printed_table():
    """Paper Table 2, rows 1-3 as printed (initial, expected, actual position, X/Y error, mm)."""
    rows = load_table2()
    assert [r.target for r in rows] == [(50, 50), (40, -20), (-20, 30)]
    assert [r.start for r in rows] == [(0, 0)] * 3
    assert [r.actual for r in rows] == [(49.21, 50.93), (39.62, -20.90), (-20.33, 30.65)]
    assert [r.error for r in rows] == [(0.79, 0.93), (0.38, 0.90), (0.33, 0.65)]
    for r in rows:  # the printed errors are |actual - target|
        np.testing.assert_allclose(np.abs(np.subtract(r.actual, r.target)), r.error, atol=1e-9)


@pytest.mark.parametrize("controller", ["pid", "lqr"])
def test_table2_targets_reached_camera_in_the_loop(controller):
    """Each Table 2 experiment ends within the paper's 1 mm per axis (Table 2, sec. 5), on the
    default rig with rendered frames and the calibrated camera; the vision estimate agrees."""
    res = table2(controller, seed=0)
    assert "three-tilt calibration" in res.camera_source
    assert len(res.rows) == 3
    for row, paper in zip(res.rows, res.paper, strict=True):
        assert set(row) == ROW_KEYS
        assert row["target_mm"] == list(paper.target)
        assert max(row["error_mm"]) < 1.0
        assert np.max(np.abs(np.subtract(row["measured_mm"], row["final_mm"]))) < 0.3
        assert row["settling_time_s"] is not None and row["settling_time_s"] < 5.0


def _synthetic(t, x, y, ref=None):
    sig = {c: np.full(t.shape, np.nan) for c in LOOP_COLUMNS}
    sig.update(t_s=t, x_m=x, y_m=y, x_meas_m=x, y_meas_m=y)
    if ref is not None:
        sig.update(x_ref_m=ref[0], y_ref_m=ref[1])
    return LoopResult(sig, "ok")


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
        simulate((0, 0), (0.01, 0), controller="mpc", vision=False)
    with pytest.raises(ExperimentError, match="duration"):
        simulate((0, 0), (0.01, 0), duration=0.5, vision=False)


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
    r = CliRunner().invoke(main, ["simulate", "--target", "0,0", "--trajectory", "circle:40,4",
                                  "--duration", "6", "--json"])
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)["rows"][0]
    assert row["tracking_rms_mm"] is not None and row["tracking_rms_mm"] < 3.0


@pytest.mark.parametrize("args, words", [
    (["simulate", "--target", "50"], "--target '50'"),
    (["simulate", "--target", "400,0"], "off the plate"),
    (["simulate", "--target", "0,0", "--controller", "mpc"], "unknown"),
    (["simulate", "--target", "0,0", "--trajectory", "circle:5"], "trajectory"),
    (["experiment", "table2", "--controller", "nope"], "unknown"),
])
def test_cli_bad_input_is_one_line_exit_2(args, words):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.output
