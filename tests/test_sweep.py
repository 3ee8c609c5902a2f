"""Monte Carlo sweeps (ballplate.sweep): seeded draws, the same table whatever the engine or the
worker count, resumed after a crash or a stop, spec errors naming the key, the CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.model.params import RigParams
from ballplate.sweep import (
    PSEUDO_KEYS,
    SweepSpecError,
    draw_sample,
    noisy_camera,
    read_table,
    run_case,
    run_sample,
    run_sweep,
    sensitivities,
    spec_from_dict,
)

SPEC = {
    "sweep": {"controller": "pid", "moves": [[0, 0, 40, -20]], "duration_s": 2.5,
              "samples": 4, "seed": 3},
    "params": {
        "camera.latency": {"uniform": [0.02, 0.08]},
        "imperfections.rolling_resistance": {"uniform": [0.5, 3.0], "relative": True},
        "imperfections.motor_gain_error": {"uniform": [-0.1, 0.1]},
        "ball.inertia_ratio": {"choice": [0.4, 0.6666]},
    },
}


def _spec(**sweep):
    return spec_from_dict({**SPEC, "sweep": {**SPEC["sweep"], **sweep}})


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The table of the spec run in this process: what every other way must give."""
    return run_sweep(_spec(), tmp_path_factory.mktemp("ref")).rows


def test_draws_depend_only_on_seed_and_index():
    s = _spec()
    belief = RigParams()
    a = [draw_sample(s, belief, i) for i in range(6)]
    assert [draw_sample(s, belief, i) for i in reversed(range(6))][::-1] == a
    assert draw_sample(_spec(samples=50), belief, 2) == a[2]  # not the number of samples
    assert draw_sample(_spec(seed=4), belief, 2) != a[2]
    lat = [v["camera.latency"] for v, _, _ in a]
    assert all(0.02 <= x <= 0.08 for x in lat) and len(set(lat)) == 6
    rr = belief.imperfections.rolling_resistance
    assert all(0.5 * rr <= v["imperfections.rolling_resistance"] <= 3 * rr for v, _, _ in a)
    e = [v["imperfections.motor_gain_error"] for v, _, _ in a]
    assert all(len(x) == 2 and x[0] != x[1] for x in e)  # per axis, independent
    assert {v["ball.inertia_ratio"] for v, _, _ in a} <= {0.4, 0.6666}


def test_draws_follow_their_distributions():
    s = spec_from_dict({"sweep": {"samples": 1},
                        "params": {"camera.latency": {"normal": [0.05, 0.01]},
                                   "ball.inertia_ratio": {"choice": [0.4, 0.6]}}})
    v = [draw_sample(s, RigParams(), i)[0] for i in range(2000)]
    lat = np.array([x["camera.latency"] for x in v])
    assert abs(lat.mean() - 0.05) < 1e-3 and abs(lat.std() - 0.01) < 1e-3
    share = np.mean([x["ball.inertia_ratio"] == 0.4 for x in v])
    assert 0.45 < share < 0.55


def test_a_sample_runs_the_truth_with_the_belief_controller():
    """The row's figures are those of run_case on the drawn truth, the controller believing
    the rig: more latency than believed makes the LQR overshoot more (issue 12's Why)."""
    s = _spec()
    row = run_sample(s, RigParams(), 1)
    values, seed, _ = draw_sample(s, RigParams(), 1)
    truth = RigParams().with_values(values)
    again = run_case(truth, RigParams(), "pid", (0.0, 0.0), (0.04, -0.02), 2.5, seed=seed)
    assert row["final_error_mm"] == again["final_error_mm"]
    assert row["seed"] == seed and row["camera.latency"] == values["camera.latency"]
    matched = run_case(RigParams(), RigParams(), "lqr", (0.0, 0.0), (0.04, -0.02), 4.0, seed=1)
    slow = run_case(RigParams().with_values({"camera.latency": 0.08}), RigParams(), "lqr",
                    (0.0, 0.0), (0.04, -0.02), 4.0, seed=1)
    assert slow["overshoot_pct"] > matched["overshoot_pct"] + 1.0  # measured 3.4 vs 2.0 %


def test_told_values_reach_the_belief_and_calibration_noise_the_camera():
    s = spec_from_dict({"sweep": {"samples": 1, "moves": [[0, 0, 30, 30]], "duration_s": 4.0,
                                  "controller": "lqr"},
                        "params": {"ball.radius": {"uniform": [0.8, 1.2], "relative": True,
                                                   "told": True},
                                   "calibration.noise_px": {"choice": [0.0]}}})
    assert "calibration.noise_px" in PSEUDO_KEYS
    row = run_sample(s, RigParams(), 0)
    assert row["failure"] == "" and row["final_error_mm"] < 1.0
    # no noise: the DLT fit is the true camera (a round trip through the projection)
    from ballplate.vision.camera import Camera

    true = Camera.from_params(RigParams())
    X = np.array([[0.03, -0.05, 0.0], [0.1, 0.1, 0.01]])
    assert np.allclose(noisy_camera(RigParams(), 0.0, 1).project(X), true.project(X), atol=1e-6)
    off = noisy_camera(RigParams(), 1.0, 1).project(X) - true.project(X)
    assert 0.01 < np.abs(off).max() < 3.0  # px


def test_calibration_noise_is_refined_by_the_rig_procedure_or_kept_as_clicked():
    """``sweep.calibration``: "markers" (default) runs the rig's marker procedure from the
    clicked calibration; "clicks" keeps the clicked DLT fit; the row says which."""
    from ballplate.rig.calibration import localisation_error
    from ballplate.sweep import marker_camera
    from ballplate.vision.camera import Camera

    body = {"sweep": {"samples": 1, "moves": [[0, 0, 30, 30]], "duration_s": 2.0,
                      "controller": "lqr"},
            "params": {"calibration.noise_px": {"choice": [1.0]}}}
    assert spec_from_dict(body).calibration == "markers"
    clicks = spec_from_dict({**body, "sweep": {**body["sweep"], "calibration": "clicks"}})
    assert run_sample(clicks, RigParams(), 0)["calibration"] == "clicks"
    p = RigParams()
    start = noisy_camera(p, 1.0, 2)
    cam, how = marker_camera(p, p, start, 2)
    true = Camera.from_params(p)
    assert how == "markers"
    assert localisation_error(cam, p, true)[1] < localisation_error(start, p, true)[1] / 3
    with pytest.raises(SweepSpecError, match="'sweep.calibration' must be one of"):
        spec_from_dict({**body, "sweep": {**body["sweep"], "calibration": "guess"}})


def test_local_pool_gives_the_same_table(reference, tmp_path):
    res = run_sweep(_spec(), tmp_path, workers=2)
    assert res.rows == reference
    assert [r["sample"] for r in read_table(tmp_path / "results.csv")] == [0, 1, 2, 3]


def test_resume_after_a_crash_runs_only_what_is_missing(reference, tmp_path):
    """A table with two finished rows and a torn third line (a crash mid-write): the resumed
    sweep runs the two missing samples only, and the table is the uninterrupted one."""
    first = run_sweep(_spec(samples=2), tmp_path)
    assert first.rows == reference[:2]
    with (tmp_path / "results.csv").open("a") as f:
        f.write("2,12345,0.03")  # torn: no newline, too few fields
    ran = []
    res = run_sweep(_spec(), tmp_path, progress=ran.append)
    assert res.skipped == 2 and ran == [2, 1, 1]  # 2 already done, then one by one
    assert res.rows == reference
    assert read_table(tmp_path / "results.csv") == reference


def test_resume_after_a_stop(reference, tmp_path):
    calls = []

    def stop_after_two(n):
        calls.append(n)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_spec(), tmp_path, progress=stop_after_two)
    assert len(read_table(tmp_path / "results.csv")) == 2
    res = run_sweep(_spec(), tmp_path)
    assert res.skipped == 2 and res.rows == reference


def test_a_folder_of_another_sweep_is_refused(tmp_path):
    run_sweep(_spec(samples=1), tmp_path)
    with pytest.raises(SweepSpecError, match="another sweep"):
        run_sweep(_spec(samples=1, seed=9), tmp_path)


def test_dask_cluster_gives_the_same_table(reference, tmp_path, monkeypatch):
    """A local dask cluster of two worker processes, started here, reached by its address."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        monkeypatch.setenv("BALLPLATE_DASK_SCHEDULER", cluster.scheduler_address)
        res = run_sweep(_spec(), tmp_path, engine="dask", workers=2)
        assert len(cluster.scheduler.workers) == 2
    assert res.rows == reference


@pytest.mark.parametrize("data, match", [
    ({"params": {"camera.latncy": {"uniform": [0, 1]}}}, "camera.latncy"),
    ({"params": {"camera.latency": {"uniform": [0.02]}}}, "camera.latency'.uniform"),
    ({"params": {"camera.latency": {"uniform": [0.02, 0.05], "normal": [1, 2]}}},
     "exactly one"),
    ({"params": {"ball.inertia_ratio": {"choice": [0.4, 0.9]}}}, "inertia_ratio"),
    ({"sweep": {"controler": "pid"}}, "sweep.controler"),
    ({"sweep": {"controller": "pdi"}}, "unknown controller 'pdi'"),
    ({"sweep": {"moves": [[0, 0, 50]]}}, "sweep.moves"),
    ({"faults": [{"spec": "nosuch@2"}]}, r"faults\[0\].spec"),
    ({"faults": [{"spec": "drop@2+1", "probability": 2}]}, "probability"),
    ({"grid": {}}, "unknown section 'grid'"),
])
def test_bad_specs_name_the_key(data, match):
    with pytest.raises(SweepSpecError, match=match):
        spec_from_dict(data, "s.toml")


def test_faults_are_drawn_with_their_probability():
    s = spec_from_dict({"faults": [{"spec": "drop@2+1", "probability": 0.3}]})
    got = [draw_sample(s, RigParams(), i)[2] for i in range(400)]
    share = np.mean([f == ("drop@2+1",) for f in got])
    assert 0.22 < share < 0.38 and all(f in ((), ("drop@2+1",)) for f in got)


def test_sensitivities_rank_the_parameter_that_matters():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(50):
        a, b = rng.uniform(size=2)
        rows.append({"sample": i, "seed": 0, "a": a, "b": b, "faults": "",
                     "final_error_mm": a ** 3, "settling_s": math.nan if i == 0 else 2 - a,
                     "overshoot_pct": 1.0, "ball_lost": False, "off_plate": False,
                     "failure": "", "worst_move": 0})
    s = sensitivities(rows)
    assert s["a"]["final_error_mm"] == pytest.approx(1.0)
    assert s["a"]["settling_s"] < -0.9  # the never-settled row counts as the longest
    assert abs(s["b"]["final_error_mm"]) < 0.35
    assert math.isnan(s["a"]["overshoot_pct"])  # constant


def test_cli_sweep_writes_the_table_and_plots_and_resumes(tmp_path, reference):
    import tomli_w

    spec = tmp_path / "spec.toml"
    spec.write_text(tomli_w.dumps(SPEC))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "4 samples (0 from an earlier run)" in r.output
    for name in ("results.csv", "histograms.png", "worst.png", "sensitivity.png",
                 "summary.json"):
        assert (out / name).exists(), name
    assert read_table(out / "results.csv") == reference
    r = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(out), "--quiet"])
    assert r.exit_code == 0 and "4 samples (4 from an earlier run)" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text('[params."camera.latncy"]\nuniform = [0.02, 0.08]\n')
    r = CliRunner().invoke(main, ["sweep", str(bad), "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "camera.latncy" in r.output
    r = CliRunner().invoke(main, ["sweep", str(spec), "--engine", "spark"])
    assert r.exit_code == 2 and "unknown sweep engine 'spark'" in r.output


def test_camera_in_the_loop_and_faults():
    """vision = true: rendered frames, the detector and the localisation camera (the DLT fit
    with calibration noise); a drawn fault reaches the rig and its row."""
    s = spec_from_dict({"sweep": {"samples": 1, "moves": [[0, 0, 30, 30]], "duration_s": 2.0,
                                  "vision": True, "controller": "lqr"},
                        "params": {"camera.latency": {"uniform": [0.02, 0.05]},
                                   "calibration.noise_px": {"choice": [1.0]}},
                        "faults": [{"spec": "push:vx=100@0.5"}]})
    row = run_sample(s, RigParams(), 0)
    assert row["faults"] == "push:vx=100@0.5"
    assert row["failure"] == "" and row["final_error_mm"] < 3.0 and not row["ball_lost"]
