"""The controller comparison: the same seeds and moves for every controller, one table."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.experiments import COMPARE_METRICS, compare, simulate, table2


@pytest.fixture(scope="module")
def fast_compare(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    return compare(["pid", "mpc"], seeds=[0], vision=False, out_dir=out), out


def test_figures_are_those_of_the_single_runs(fast_compare):
    """Every figure is the one the single experiment gives on the same seed."""
    res, _ = fast_compare
    fig = res.runs["mpc"][0]
    t2 = table2("mpc", seed=0, vision=False)
    assert fig["table2_error_mm"] == max(max(r["error_mm"]) for r in t2.rows)
    assert fig["table2_overshoot_pct"] == max(r["overshoot_pct"] for r in t2.rows)
    run = simulate((0.0, 0.0), (0.0, 0.0), controller="mpc", trajectory="figure8:40,8",
                   seed=0, vision=False)
    assert fig["figure8_rms_mm"] == run.row["tracking_rms_mm"]
    assert fig["figure8_lag_s"] == run.row["tracking_lag_s"]
    assert set(fig) == {k for k, _, _ in COMPARE_METRICS}


def test_table_and_files(fast_compare):
    res, out = fast_compare
    text = res.text()
    assert text.splitlines()[0].split()[-2:] == ["pid", "mpc"]
    assert len(text.splitlines()) == 1 + len(COMPARE_METRICS)
    assert (out / "compare.png").stat().st_size > 10_000
    assert (out / "mpc" / "seed0" / "circle" / "log.csv").exists()
    assert (out / "pid" / "seed0" / "table2" / "fig6.png").exists()
    # the paper's PID has no feedforward: it cannot follow a circle of 50 mm in 8 s
    assert res.median("pid", "circle_rms_mm") > 10 * res.median("mpc", "circle_rms_mm")
    assert res.failures == []


def test_cli_compare_json_and_bad_input(tmp_path):
    r = CliRunner().invoke(main, ["experiment", "compare", "--controllers", "lqr",
                                  "--fast", "--json", "--quiet", "--out", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["controllers"] == ["lqr"] and obj["seeds"] == [0]
    assert obj["median"]["lqr"]["circle_rms_mm"] < 1.0
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["exit_code"] == 0
    for args, words in ((["--seeds", "a,b"], "--seeds"), (["--seeds", "-1"], "--seeds"),
                        (["--controllers", "nope"], "nope"), (["--controllers", ","], "at least")):
        r = CliRunner().invoke(main, ["experiment", "compare", "--fast", "--quiet", *args])
        assert r.exit_code == 2, (args, r.output)
        assert words in r.output and "Traceback" not in r.output
