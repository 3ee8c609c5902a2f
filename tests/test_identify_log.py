"""`ballplate identify RUN_DIR`: what an existing closed-loop run's log allows.

A simulated run with a hidden truth (``[sim.truth]``: a hollow ball, a level offset, a
rougher plate, 15 ms more latency) is fitted knowing only the run's belief; the 95 %
intervals must hold the truth.  Bad input: one line, exit 2.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.identify_log import RunLogError, fit_run_log
from ballplate.model.params import RigParams
from ballplate.results import RunResult

TRUTH = {
    "ball.inertia_ratio": 2.0 / 3.0,  # hollow
    "imperfections.level_offset": [2.5e-3, -1.5e-3],
    "imperfections.rolling_resistance": 3.0e-3,
    "imperfections.static_tilt": 4.0e-3,
    "camera.latency": 0.045,
    # no gear play: the simulator's ball does not feel the plate's jolt when the gears
    # re-engage (the tilt rate jumps, the ball sees no impulse), which the fit, counting
    # all of the plate's motion, does; with 2 mrad of play this hollow ball's interval
    # started at 0.677, above 2/3 (docs/identify.md)
    "imperfections.backlash": 0.0,
}


@pytest.fixture(scope="module")
def square_run(tmp_path_factory):
    """A closed-loop square trajectory on a rig whose truth the run does not believe."""
    tmp = tmp_path_factory.mktemp("runlog")
    rig = tmp / "lab.toml"
    rig.write_text('[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n\n'
                   + tomli_w.dumps({"sim": {"truth": TRUTH}}))
    out = tmp / "square"
    r = CliRunner().invoke(main, ["simulate", "--target", "0,0", "--trajectory", "square:50,4",
                                  "--duration", "9", "--rig", str(rig), "--out", str(out),
                                  "--quiet", "--seed", "3"])
    assert r.exit_code == 0, r.output
    return out


def test_run_log_fit_holds_the_hidden_truth(square_run, tmp_path):
    r = CliRunner().invoke(main, ["identify", str(square_run), "--json", "--out",
                                  str(tmp_path / "ident")])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    truth = RigParams().with_values(TRUTH)
    log = RunResult.from_run_dir(square_run).read(["t_s", "t_capture_true_s"])
    seen = float(np.mean(log["t_s"] - log["t_capture_true_s"]))  # latency + tick wait
    lat = obj["camera.latency"]
    assert lat["ci95"][0] <= seen <= lat["ci95"][1] and abs(lat["value"] - seen) < 3e-3
    k = obj["ball.inertia_ratio"]
    assert k["ci95"][0] <= truth.ball.inertia_ratio <= k["ci95"][1]
    assert k["value"] == pytest.approx(truth.ball.inertia_ratio, rel=0.12)
    off = obj["imperfections.level_offset"]
    for (lo, hi), t in zip(off["ci95"], truth.imperfections.level_offset, strict=True):
        assert lo <= t <= hi
    assert np.allclose(off["value"], truth.imperfections.level_offset, atol=6e-4)
    mu = obj["imperfections.rolling_resistance"]
    assert mu["ci95"][0] <= truth.imperfections.rolling_resistance <= mu["ci95"][1]
    # what a log cannot give is said, not guessed
    summary = json.loads((tmp_path / "ident" / "summary.json").read_text())
    assert "imperfections.static_tilt" in summary["not_fitted"]
    assert "motor.inertia" in summary["not_fitted"]
    assert "imperfections.static_tilt" not in obj
    RigParams().with_values({k: v["value"] for k, v in obj.items()})  # adoptable


def _eq4_log(tmp_path, name: str, beta, k: float, offset: float, latency: float) -> object:
    """A log of eq. 4 along x (tilt ``beta(t)`` + ``offset``, the plate's acceleration term,
    no rolling resistance), the ball located at capture = delivery - ``latency``, 20 um of
    seeded noise; y still."""
    from scipy.integrate import cumulative_trapezoid

    p = RigParams()
    g, r = p.g, p.ball.radius
    K = g / (1 + k)
    push = K * (r + p.plate.surface_offset + k * r) / g
    fine = np.arange(0.0, 6.0, 1e-4)
    u = beta(fine)
    v = cumulative_trapezoid(K * (u + offset), fine, initial=0.0)
    x = cumulative_trapezoid(v, fine, initial=0.0) - push * (u - u[0])
    t = np.arange(0.2, 6.0, 0.02)
    rng = np.random.default_rng(7)
    rows = {"t_s": t, "found": np.ones(t.size),
            "x_meas_m": np.interp(t - latency, fine, x) + 2e-5 * rng.standard_normal(t.size),
            "y_meas_m": 2e-5 * rng.standard_normal(t.size), "alpha_rad": 0 * t,
            "beta_rad": beta(t)}
    return _folder(tmp_path / name, rows)


def test_eq4_log_both_ways_gives_ratio_offset_and_latency(tmp_path):
    """An exact eq.-4 log (the ball out and back along x): the fit finds its inertia
    ratio, the x offset and the latency (independent reference: the integrated model)."""
    ident = fit_run_log(_eq4_log(tmp_path, "a", lambda t: 0.03 * np.cos(np.pi * t), 0.5,
                                 1.2e-3, 0.047))
    est = ident.estimates
    assert est["ball.inertia_ratio"].value == pytest.approx(0.5, rel=0.01)
    assert est["ball.inertia_ratio"].covers(0.5)
    assert est["camera.latency"].value == pytest.approx(0.047, abs=3e-3)
    assert est["camera.latency"].covers(0.047)
    # only x moved: the offsets are not both fixed
    assert "imperfections.level_offset" in ident.not_fitted


def test_eq4_log_one_way_gives_no_offset_apart_from_rolling_resistance(tmp_path):
    """The ball moving one way only: an offset and a rolling resistance push it alike, so
    neither is reported, nor the ratio (not calibrated on single moves); the latency is."""
    ident = fit_run_log(_eq4_log(tmp_path, "b", lambda t: 0.004 + 0.02 * np.sin(2 * t) ** 2,
                                 0.4, 1e-3, 0.03))
    assert "one way only" in ident.not_fitted["imperfections.level_offset"]
    assert "imperfections.rolling_resistance" in ident.not_fitted
    assert "one way only" in ident.not_fitted["ball.inertia_ratio"]
    assert ident.estimates["camera.latency"].covers(0.03)


def _folder(tmp_path, rows: dict, params: bool = True):
    out = tmp_path / "run"
    out.mkdir(parents=True)
    names = list(rows)
    n = len(rows[names[0]])
    lines = [",".join(names)] + [",".join(repr(float(rows[c][i])) for c in names)
                                 for i in range(n)]
    (out / "log.csv").write_text("\n".join(lines) + "\n")
    if params:
        (out / "config.toml").write_text(tomli_w.dumps({"params": RigParams().to_dict()}))
    return out


def _rows(duration: float, moving: bool) -> dict:
    t = np.arange(0.03, duration, 0.02)
    x = 0.05 * np.sin(2 * np.pi * t / 2.0) if moving else np.full(t.size, 0.01)
    return {"t_s": t, "found": np.ones(t.size), "x_meas_m": x, "y_meas_m": 0 * t,
            "alpha_rad": 0 * t, "beta_rad": 0 * t}


@pytest.mark.parametrize("case, match", [
    ("missing", "not a run folder"),
    ("column", "no column 'beta_rad'"),
    ("params", "no \\[params\\] table"),
    ("short", "lasts 0.96 s; at least 2 s"),
    ("still", "the ball never moved"),
])
def test_bad_run_folder_one_line_exit_2(tmp_path, case, match):
    if case == "missing":
        path = tmp_path / "nothing"
    elif case == "column":
        rows = _rows(4.0, True)
        del rows["beta_rad"]
        path = _folder(tmp_path, rows)
    elif case == "params":
        path = _folder(tmp_path, _rows(4.0, True), params=False)
    elif case == "short":
        path = _folder(tmp_path, _rows(1.0, True))
    else:
        path = _folder(tmp_path, _rows(4.0, False))
    with pytest.raises(RunLogError, match=match):
        fit_run_log(path)
    r = CliRunner().invoke(main, ["identify", str(path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and re.search(match, lines[0]), r.output
    assert not (tmp_path / "o").exists()  # nothing written for bad input
