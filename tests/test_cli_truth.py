"""``--rig`` on the simulator commands: the belief-designed controller on the hidden truth."""

from __future__ import annotations

import json
import tomllib

import numpy as np
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.results import RunResult

SIM = '[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n'


def test_simulate_with_a_hidden_truth_differs_and_records_both(tmp_path):
    rows, configs, logs = {}, {}, {}
    for name, extra in (("plain", ""), ("hidden", "[sim.truth]\ncamera.latency = 0.060\n")):
        rig = tmp_path / f"{name}.toml"
        rig.write_text(SIM + extra)
        out = tmp_path / name
        r = CliRunner().invoke(main, ["simulate", "--target", "50,50", "--duration", "2",
                                      "--controller", "pid", "--rig", str(rig), "--json",
                                      "--quiet", "--out", str(out)])
        assert r.exit_code == 0, r.output
        rows[name] = json.loads(r.output)["rows"][0]
        configs[name] = tomllib.loads((out / "config.toml").read_text())
        logs[name] = RunResult.from_run_dir(out)
    assert rows["plain"]["final_mm"] != rows["hidden"]["final_mm"]
    plain, hidden = configs["plain"], configs["hidden"]
    # the belief and the truth, apart: the controller was told 30 ms, the plant has 60 ms
    assert plain["params"]["camera"]["latency"] == hidden["params"]["camera"]["latency"] == 0.03
    assert hidden["true_params"]["camera"]["latency"] == 0.06 and "true_params" not in plain
    assert hidden["rig"]["sim"]["truth"] == {"camera.latency": 0.06}
    # the camera stamped its frames with the believed latency; the log keeps the true instant
    h = logs["hidden"]
    np.testing.assert_allclose(h["t_capture_s"] - h["t_capture_true_s"], 0.03, atol=1e-9)
    np.testing.assert_allclose(h["latency_s"], 0.03, atol=1e-9)
    p = logs["plain"]
    np.testing.assert_array_equal(p["t_capture_s"], p["t_capture_true_s"])


def test_run_records_the_belief_and_the_truth(tmp_path):
    rig = tmp_path / "hidden.toml"
    rig.write_text(SIM + "[model]\nball.inertia_ratio = 0.4\n[sim.truth]\n"
                   "ball.inertia_ratio = 0.6666666666666666\n")
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--duration", "1", "--quiet",
                                  "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    cfg = tomllib.loads((tmp_path / "run" / "config.toml").read_text())
    assert cfg["params"]["ball"]["inertia_ratio"] == 0.4
    assert cfg["true_params"]["ball"]["inertia_ratio"] == 2 / 3
    assert cfg["rig"]["model"] == {"ball.inertia_ratio": 0.4}


def test_experiment_refuses_a_hidden_truth_on_a_real_board(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rig = tmp_path / "lab.toml"
    rig.write_text('[camera]\nsource = "0"\n[board]\nport = "/dev/ttyUSB0"\n'
                   "[sim.truth]\ncamera.latency = 0.06\n")
    for args in (["experiment", "table2"], ["experiment", "compare"],
                 ["simulate", "--target", "10,10"]):
        r = CliRunner().invoke(main, [*args, "--rig", str(rig), "--quiet"])
        assert r.exit_code == 2, r.output
        line = r.output.strip()
        assert "\n" not in line and "lab.toml: [sim.truth] gives the true plant" in line
    assert not (tmp_path / "runs").exists()
