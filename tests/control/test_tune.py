"""Robust tuning (ballplate.tune) and the latency-aware outer PID design (issue 12)."""

from __future__ import annotations

import pytest

from ballplate.control.design import design_outer_pid
from ballplate.control.registry import PID_TABLE, GainOverrides
from ballplate.model.params import RigParams
from ballplate.sweep import run_case, table2_moves

BELIEF = RigParams()


def _pid_gains(design) -> GainOverrides:
    g = design.gains
    return GainOverrides.from_dict({"pid": {k: float(getattr(g, k)) for k in PID_TABLE.key_names}})


def _table2_worst(truth: RigParams, gains: GainOverrides, seeds=(0, 1, 2)) -> tuple[float, float]:
    """Worst final error (mm) and settling (s) of the paper's PID with ``gains``, believing
    the truth's latency (the design's model), on Table 2, fast path."""
    err = settle = 0.0
    for seed in seeds:
        for start, target in table2_moves():
            r = run_case(truth, truth, "pid", start, target, 8.0, seed=seed, gains=gains)
            assert r["failure"] == "", r
            err, settle = max(err, r["final_error_mm"]), max(settle, r["settling_s"])
    return err, settle


@pytest.mark.parametrize("latency", [0.03, 0.045, 0.06, 0.08])
def test_redesigning_the_pid_for_more_latency_is_never_worse_than_the_30ms_gains(latency):
    """The PID redesigned for the true latency, on that latency, against the 30 ms gains
    there (both believing the true latency elsewhere: estimator, inner loop)."""
    truth = BELIEF.with_values({"camera.latency": latency})
    old = _pid_gains(design_outer_pid(BELIEF))
    new = _pid_gains(design_outer_pid(truth))
    e_new, s_new = _table2_worst(truth, new)
    e_old, s_old = _table2_worst(truth, old)
    assert e_new <= e_old + 0.02 and s_new <= s_old + 0.05, (latency, e_new, e_old, s_new, s_old)


def test_the_old_rule_keeping_the_margin_at_60ms_was_worse():
    """Issue 12's Why: keeping 35 deg at 60 ms (a margin floor of 35 deg is the old rule)
    lowers the bandwidth and loses to the 30 ms gains; the test above would catch it."""
    truth = BELIEF.with_values({"camera.latency": 0.06})
    kept = design_outer_pid(truth, min_phase_margin_deg=35.0)
    assert kept.omega < design_outer_pid(BELIEF).omega
    e_kept, s_kept = _table2_worst(truth, _pid_gains(kept), seeds=(0,))
    e_old, s_old = _table2_worst(truth, _pid_gains(design_outer_pid(BELIEF)), seeds=(0,))
    assert e_kept > e_old + 0.2 and s_kept > s_old + 1.0  # measured 1.12 vs 0.55 mm, 4.6 vs 2.2 s


def test_beyond_the_margin_floor_the_bandwidth_drops_to_keep_it():
    d = design_outer_pid(BELIEF.with_values({"camera.latency": 0.15}))
    assert d.omega < design_outer_pid(BELIEF).omega
    assert 15.0 <= d.phase_margin_deg < 17.0
    faster = design_outer_pid(BELIEF.with_values({"camera.latency": 0.01}))
    assert faster.omega > design_outer_pid(BELIEF).omega  # less latency: more bandwidth


# ---- ballplate.tune ----------------------------------------------------------------------------
import json  # noqa: E402

import numpy as np  # noqa: E402
from click.testing import CliRunner  # noqa: E402

from ballplate.tune import (  # noqa: E402
    IdentifiedError,
    identified_uncertainty,
    lqr_margins,
    merged_gains,
    pid_margins,
    score,
    tune,
    uncertainty_spec,
    write_gains,
)

IDENTIFIED = {
    "camera.latency": {"value": 0.052, "ci95": [0.049, 0.055]},
    "ball.inertia_ratio": {"value": 0.62, "ci95": [0.6, 0.64]},
    "imperfections.motor_gain_error": {"value": [0.04, -0.03],
                                       "ci95": [[0.02, 0.06], [-0.05, -0.01]]},
}


def test_identified_values_become_the_belief_and_their_intervals_the_draws():
    from ballplate.sweep import draw_sample

    belief, dists = identified_uncertainty(IDENTIFIED, BELIEF)
    assert belief.camera.latency == 0.052 and belief.ball.inertia_ratio == 0.62
    assert belief.imperfections.motor_gain_error == (0.04, -0.03)
    spec = uncertainty_spec(dists, belief, 400, 0, "lqr")
    v = [draw_sample(spec, belief, i)[0] for i in range(400)]
    lat = np.array([x["camera.latency"] for x in v])
    assert lat.min() >= 0.049 and lat.max() <= 0.055
    assert abs(lat.mean() - 0.052) < 3e-4 and abs(lat.std() - 0.003 / 1.96) < 3e-4
    e = np.array([x["imperfections.motor_gain_error"] for x in v])
    assert np.all((e[:, 0] >= 0.02) & (e[:, 0] <= 0.06) & (e[:, 1] >= -0.05) & (e[:, 1] <= -0.01))


def test_identify_output_is_read_as_it_comes_derived_keys_skipped():
    # `ballplate identify --json` also reports the motor time constant (derived from
    # motor.inertia, reported beside it): tune takes the parameters and skips it
    data = {**IDENTIFIED,
            "motor.time_constant": {"value": [0.03, 0.031], "ci95": [[0.029, 0.031],
                                                                     [0.03, 0.032]]},
            "motor.inertia": {"value": 2.5e-3, "ci95": [2.4e-3, 2.6e-3]}}
    belief, dists = identified_uncertainty(data, BELIEF)
    assert belief.motor.inertia == 2.5e-3
    assert "motor.time_constant" not in {d.key for d in dists}


@pytest.mark.parametrize("data, match", [
    ({"camera.latency": {"value": 0.05}}, "'camera.latency' needs"),
    ({"camera.latency": {"value": 0.09, "ci95": [0.04, 0.06]}}, "must lie in ci95"),
    ({"imperfections.motor_gain_error": {"value": [0.0, 0.1], "ci95": [-0.1, 0.1]}},
     "motor_gain_error"),
    ({"camera.latncy": {"value": 0.05, "ci95": [0.04, 0.06]}}, "camera.latncy"),
    ([], "expected an object"),
])
def test_bad_identified_files_name_the_key(data, match):
    with pytest.raises(IdentifiedError, match=match):
        identified_uncertainty(data, BELIEF, "id.json")


def test_pid_margins_agree_with_the_exact_delay_loop():
    """python-control's margins on the Pade loop against the loop with the exact delay: the
    gain is 1 at the crossover, the phase there is -180 + PM, and adding the delay margin
    puts the loop on -1."""
    import math

    from ballplate.control.design import inner_time_constant
    from ballplate.model.linear import ball_gain

    g = design_outer_pid(BELIEF).gains
    m = pid_margins(BELIEF, GainOverrides())
    k, tau = ball_gain(BELIEF), inner_time_constant(BELIEF)
    delay = BELIEF.camera.latency + 0.5 * BELIEF.camera.period

    def loop(w, extra=0.0):
        s = 1j * w
        return ((g.kp + g.ki / s + g.kd * s / (g.tf * s + 1)) * k / s**2 / (tau * s + 1)
                * np.exp(-s * (delay + extra)))

    assert abs(abs(loop(m.crossover)) - 1.0) < 1e-3
    assert math.degrees(np.angle(loop(m.crossover))) == pytest.approx(-180 + m.phase_deg,
                                                                      abs=0.2)
    assert abs(loop(m.crossover, m.delay_s) + 1.0) < 5e-3
    assert m.delay_s == pytest.approx(math.radians(m.phase_deg) / m.crossover)


def test_lqr_margins_agree_with_the_discrete_loop():
    from ballplate.control.lqr import design_lqr

    d = design_lqr(BELIEF)
    m = lqr_margins(BELIEF, GainOverrides())

    def loop(w):
        z = np.exp(1j * w * d.dt)
        return (d.K @ np.linalg.solve(z * np.eye(4) - d.A, d.B))[0, 0]

    assert abs(abs(loop(m.crossover)) - 1.0) < 1e-3
    assert np.degrees(np.angle(loop(m.crossover))) == pytest.approx(-180 + m.phase_deg, abs=0.2)
    assert 0.0 < m.gain_lower < 1.0  # integral action: too little gain destabilises


def test_tune_picks_the_best_scored_candidate_reproducibly():
    grids = {"pid": {"omega": (1.0, 1.15), "alpha": (0.3,)},
             "lqr": {"pos": (1.0, 0.7), "integral": (1.0,)}}
    res = tune(BELIEF, samples=2, seed=5, grids=grids, duration=5.0)
    assert [t.controller for t in res] == ["pid", "lqr"]
    for t in res:
        scores = [s for _, s in t.scores]
        assert t.score == min(scores) and t.default_score == scores[0]
        assert t.score <= t.default_score
        assert t.figures["samples"] == 2 and t.margins.delay_s > 0
    again = tune(BELIEF, samples=2, seed=5, grids=grids, duration=5.0, controllers=("lqr",))
    assert again[0].scores == res[1].scores  # same seed, same plants, same scores
    assert score([{"final_error_mm": 0.1, "settling_s": 1.0, "overshoot_pct": 1.0,
                   "failure": "move 1: the ball left the plate"}], "lqr") == float("inf")


def test_write_gains_round_trips_through_the_rig_file(tmp_path):
    from ballplate.rig.rigfile import load_rig

    grids = {"lqr": {"pos": (1.0, 0.7), "integral": (1.0,)}}
    res = tune(BELIEF, samples=1, grids=grids, duration=4.0, controllers=("lqr",))
    path = tmp_path / "lab.toml"
    path.write_text('name = "lab"\n[controller]\nname = "pid"\n[controller.pid]\nkp = 1.5\n')
    gains = merged_gains(res, load_rig(path).controller.gains)
    write_gains(path, gains)
    rig = load_rig(path)
    assert rig.name == "lab" and rig.controller.name == "pid"
    assert rig.controller.gains == gains
    assert rig.controller.gains.table("pid") == {"kp": (1.5, 1.5)}  # kept
    assert rig.controller.gains.table("lqr") == {k: v for k, v in
                                                 res[0].chosen.gains.table("lqr").items()}


def test_cli_tune(tmp_path):
    from ballplate.cli import main

    ident = tmp_path / "id.json"
    ident.write_text(json.dumps(IDENTIFIED))
    rig = tmp_path / "lab.toml"
    rig.write_text('name = "lab"\n')
    r = CliRunner().invoke(main, ["tune", "--rig", str(rig), "--identified", str(ident),
                                  "--samples", "1", "--corners", "1", "--controllers", "lqr",
                                  "--out", str(tmp_path / "t"), "--write", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["uncertainty"] == "identified" and out["controllers"][0]["controller"] == "lqr"
    assert out["corners"] == 1 and out["controllers"][0]["predicted"]["samples"] == 2
    assert set(out["controllers"][0]["margins"]) >= {"phase_margin_deg", "delay_margin_ms"}
    assert (tmp_path / "t" / "tune.json").exists() and "[controller.lqr]" in rig.read_text()
    r = CliRunner().invoke(main, ["tune", "--write"])
    assert r.exit_code == 2 and "--write needs --rig" in r.output
    ident.write_text('{"camera.latency": {"value": 0.05}}')
    r = CliRunner().invoke(main, ["tune", "--identified", str(ident), "--out",
                                  str(tmp_path / "u")])
    assert r.exit_code == 2 and "'camera.latency' needs" in r.output


def test_corner_plants_sit_at_the_ends_of_every_range():
    """``corner_specs``: each key (and each axis) of every corner plant at one end of its
    range, both ends reached, and the plants differ from the random ones."""
    from ballplate.sweep import draw_sample
    from ballplate.tune import corner_specs, ends

    spec = uncertainty_spec(None, BELIEF, 4, 0, "lqr")
    corners = corner_specs(spec, 16)
    assert len(corners) == 16 and all(c.samples == 1 for c in corners)
    assert len({c.seed for c in corners} | {spec.seed}) == 17
    seen = {d.key: set() for d in spec.params}
    for c in corners:
        values, _, _ = draw_sample(c, BELIEF, 0)
        for d in spec.params:
            lo, hi = ends(d)
            # relative draws are factors on the belief's value
            raw = np.atleast_1d(values[d.key]) / (_belief_of(d.key) if d.relative else 1.0)
            for v in raw:
                assert min(abs(v - lo), abs(v - hi)) < 1e-9 * max(1.0, abs(hi)), (d.key, v)
                seen[d.key].add(round(float(v), 9))
    for d in spec.params:  # both ends reached (one for calibration.noise_px's single value)
        assert len(seen[d.key]) == len(set(ends(d))), (d.key, seen[d.key])
    # identified intervals per axis: the widest over the axes
    _, dists = identified_uncertainty(
        {"imperfections.motor_gain_error": {"value": [0.0, 0.01],
                                            "ci95": [[-0.02, 0.02], [-0.01, 0.05]]}}, BELIEF)
    assert ends(dists[0]) == (-0.02, 0.05)


def _corner_ends(corners, spec) -> np.ndarray:
    """Corner plants x key-axes: 1 where the plant's value is the high end of the range."""
    from ballplate.sweep import draw_sample
    from ballplate.tune import ends

    out = []
    for c in corners:
        values, _, _ = draw_sample(c, BELIEF, 0)
        row = []
        for d in spec.params:
            lo, hi = ends(d)
            if lo == hi:
                continue
            raw = np.atleast_1d(values[d.key]) / (_belief_of(d.key) if d.relative else 1.0)
            row += [int(abs(v - hi) < abs(v - lo)) for v in raw]
        out.append(row)
    return np.array(out)


@pytest.mark.parametrize(("corners", "seed"), [(16, 0), (8, 3), (16, 11)])
def test_balanced_corners_cover_both_ends_of_every_key_and_every_pair(corners, seed):
    """A power of two of corners (more than the 6 varying key-axes of the default
    uncertainty: latency, two frictions, the ball, the motors' two axes): every key-axis at
    its low end on half the plants and at its high end on the other half, every pair of
    key-axes at each of its four end combinations on a quarter (an orthogonal array; 16
    coin-flip corners, the former ``corner_spec``, put some pair's combination on at most
    one plant in 94 % of 2000 seeded draws, docs/robust.md)."""
    from ballplate.tune import corner_specs

    spec = uncertainty_spec(None, BELIEF, 4, seed, "lqr")
    d = _corner_ends(corner_specs(spec, corners), spec)
    assert d.shape == (corners, 6)
    assert (d.sum(axis=0) == corners // 2).all(), d.sum(axis=0)
    for a in range(6):
        for b in range(a + 1, 6):
            combos = np.bincount(2 * d[:, a] + d[:, b], minlength=4)
            assert (combos == corners // 4).all(), (a, b, combos)
    # the same seed, the same corners; another seed, another design
    assert (d == _corner_ends(corner_specs(spec, corners), spec)).all()
    other = uncertainty_spec(None, BELIEF, 4, seed + 1, "lqr")
    assert not (d == _corner_ends(corner_specs(other, corners), other)).all()


@pytest.mark.parametrize("corners", [1, 3, 6, 12])
def test_corners_not_a_power_of_two_are_balanced_per_key(corners):
    """Otherwise each key-axis is still at each end on half the plants (one more of one
    end for an odd count)."""
    from ballplate.tune import corner_specs

    spec = uncertainty_spec(None, BELIEF, 4, 2, "lqr")
    d = _corner_ends(corner_specs(spec, corners), spec)
    assert d.shape == (corners, 6)
    assert all(s in (corners // 2, corners - corners // 2) for s in d.sum(axis=0))


def _belief_of(key: str) -> np.ndarray:
    section, name = key.split(".")
    return np.asarray(getattr(getattr(BELIEF, section), name), float)


def test_tune_scores_the_corner_plants_too_and_runs_as_the_sweep_runs():
    grids = {"lqr": {"pos": (1.0,), "input": (1.0, 2.0)}}
    res = tune(BELIEF, samples=1, corners=2, seed=5, grids=grids, duration=3.0,
               controllers=("lqr",))
    t = res[0]
    assert t.figures["samples"] == 3  # 1 random + 2 corners
    assert [k for k, _ in t.scores] == [{"pos": 1.0, "input": 1.0}, {"pos": 1.0, "input": 2.0}]
    assert uncertainty_spec(None, BELIEF, 2, 0, "lqr", vision=True).vision


@pytest.mark.parametrize("kind", ["nominal", "hollow", "latency", "friction", "all"])
def test_the_stiffer_lqr_of_the_grid_holds_table2_on_mismatched_plants(kind):
    """The grid's ``input`` x2 (the knob that takes the hollow-ball overshoot down) on the
    believed plant and on plants it was not designed from, camera in the loop (with the
    fast path's assumed 0.25 mm noise it is the candidate tune rejects)."""
    from ballplate.control.lqr import LQRWeights
    from ballplate.testing import mismatched_plant

    w = LQRWeights()
    gains = GainOverrides.from_dict({"lqr": {"pos": w.pos, "vel": w.vel, "tilt": w.tilt,
                                             "integral": w.integral, "input": 2 * w.input}})
    truth = BELIEF if kind == "nominal" else mismatched_plant(BELIEF, kind)
    worst_err = worst_over = 0.0
    for start, target in table2_moves():
        r = run_case(truth, BELIEF, "lqr", start, target, 8.0, seed=1, vision=True,
                     gains=gains)
        assert r["failure"] == "" and not r["ball_lost"], r
        worst_err = max(worst_err, r["final_error_mm"])
        worst_over = max(worst_over, r["overshoot_pct"])
    bound = 0.2 if kind == "nominal" else 0.4  # mm: Table 2's target; the mismatch bound
    assert worst_err <= bound and worst_over <= 5.0, (kind, worst_err, worst_over)


@pytest.mark.parametrize(("vision", "inputs", "pos"), [(False, (1.0,), (0.7, 1.0, 1.4)),
                                                        (True, (1.0, 2.0), (1.0, 1.4))])
def test_a_fast_path_tune_does_not_search_the_stiffer_input(monkeypatch, vision, inputs, pos):
    """``input`` x2 chosen on fast-path plants failed on 200 of them (docs/robust.md): the
    default grid of a fast-path tune leaves it out, a camera-in-the-loop tune searches it,
    without ``pos`` x0.7 (with ``input`` x2 it failed on 22 of the 200 camera-in-the-loop
    plants)."""
    import ballplate.tune as tune_mod

    seen = {}

    class Seen(Exception):
        pass

    def capture(belief, grid):
        seen["grid"] = grid
        raise Seen

    monkeypatch.setitem(tune_mod.CANDIDATES, "lqr", capture)
    with pytest.raises(Seen):
        tune_mod.tune(RigParams(), controllers=("lqr",), vision=vision)
    grid = seen["grid"] or tune_mod.LQR_GRID  # None: lqr_candidates' own default
    assert grid["input"] == inputs
    assert grid["pos"] == pos


def test_the_lqr_grid_searches_the_step_time_as_a_factor_on_the_design():
    """``step_time`` is a knob of the LQR grid (x1, x1.1, x1.2 of the controller's 1 s; a
    fast-path tune's x1, x1.1): its candidates carry the step time in the
    ``[controller.lqr]`` table, the Bryson scales untouched, and the controller they build
    runs that step; the default is first."""
    from ballplate.control.lqr import LQRController
    from ballplate.control.registry import LQR_TABLE, make_controller
    from ballplate.tune import LQR_GRID, LQR_GRID_FAST, lqr_candidates

    assert LQR_GRID["step_time"] == (1.0, 1.1, 1.2)
    assert LQR_GRID_FAST["step_time"] == (1.0, 1.1)
    c = lqr_candidates(BELIEF, {"input": (1.0, 2.0), "step_time": (1.0, 1.1)})
    assert [x.label() for x in c] == ["input x1, step_time x1", "input x1, step_time x1.1",
                                      "input x2, step_time x1", "input x2, step_time x1.1"]
    design = LQR_TABLE.default_values(BELIEF)
    for cand in c:
        knobs = dict(cand.knobs)
        got = cand.gains.table("lqr")
        assert got["step_time"] == pytest.approx(LQRController.step_smooth_time
                                                 * knobs["step_time"], rel=1e-15)
        assert got["input"] == pytest.approx(design["input"] * knobs["input"], rel=1e-15)
        assert all(got[k] == design[k] for k in ("pos", "vel", "tilt", "integral"))
        ctl = make_controller("lqr", BELIEF, cand.gains)
        assert ctl.step_smooth_time == got["step_time"]
