"""`ballplate identify` on simulated rigs with hidden truths the identification is not told.

The rig is ``SimulatedRig(belief.with_values(truth))`` (camera in the loop); the
identification knows only the belief.  Issue 12's targets: latency within 3 ms,
motor time constant within 10 %, inertia ratio within 5 %, level offset within
0.3 mrad, and the 95 % intervals holding the truth (20 rigs: bench/bench_identify.py).
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner

import ballplate.identify as ident_mod
from ballplate.cli import main
from ballplate.control.design import design_inner_pid
from ballplate.identify import (
    DEFAULT_TRUTH,
    IdentifyConfig,
    IdentifyFailure,
    identify,
    random_truth,
    seen_latency,
)
from ballplate.model.linear import servo_model
from ballplate.model.params import RigParams
from ballplate.rig.simulated import SimulatedRig

PER_AXIS = ("imperfections.motor_gain_error", "imperfections.level_offset",
            "motor.time_constant")


def _check_targets(est, truth, rig) -> None:
    lat = seen_latency(rig)  # the camera's latency plus the wait for the next inner tick
    assert abs(est["camera.latency"].value - lat) < 3e-3
    assert abs(est["camera.latency"].value - truth.camera.latency) < 3e-3
    assert est["camera.latency"].covers(lat)
    tau = [servo_model(truth, a).tau for a in (0, 1)]
    assert np.allclose(est["motor.time_constant"].value, tau, rtol=0.10)
    k = truth.ball.inertia_ratio
    assert est["ball.inertia_ratio"].value == pytest.approx(k, rel=0.05)
    assert est["ball.inertia_ratio"].covers(k)
    off = truth.imperfections.level_offset
    assert np.allclose(est["imperfections.level_offset"].value, off, atol=3e-4)
    assert est["imperfections.level_offset"].covers(off)


def test_identify_a_random_hidden_truth():
    belief = RigParams()
    truth = belief.with_values(random_truth(2), source="random_truth(2)")
    design = design_inner_pid(belief)
    rig = SimulatedRig(truth, seed=2, inner_design=design)
    result = identify(rig, rig, belief, inner_design=design)
    _check_targets(result.estimates, truth, rig)
    adopted = result.params()  # the belief with the identified values
    assert adopted.ball.inertia_ratio == pytest.approx(result.estimates[
        "ball.inertia_ratio"].value)
    assert "motor.time_constant" not in result.model_values()  # derived, not adoptable


def test_the_built_in_rig_hides_its_truth_and_stamps_frames_as_a_camera_does():
    opened = ident_mod.open_for_identify(None)
    frame = opened.source.read()
    truth = RigParams().with_values(DEFAULT_TRUTH)
    assert frame.t_delivery - frame.t_capture == pytest.approx(RigParams().camera.latency)
    assert frame.truth["latency"] >= truth.camera.latency - 3 * truth.camera.latency_jitter
    assert opened.belief == RigParams()
    opened.close()


def _rig_text(values: dict) -> str:
    """A rig file of the simulator with ``values`` (dotted keys, SI) as its hidden truth."""
    import tomli_w

    return ('[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n\n'
            + tomli_w.dumps({"sim": {"truth": values}}))


def test_cli_identify_json_model_and_plots(tmp_path):
    from ballplate.rig.rigfile import load_rig

    out = tmp_path / "ident"
    rig = tmp_path / "lab.toml"
    rig.write_text(_rig_text(DEFAULT_TRUTH))
    r = CliRunner().invoke(main, ["identify", "--rig", str(rig), "--out", str(out), "--json",
                                  "--write"])
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    # adopted: the rig file's belief is now the identified rig, its truth untouched
    adopted = load_rig(rig)
    assert adopted.params().ball.inertia_ratio == pytest.approx(
        obj["ball.inertia_ratio"]["value"])
    assert adopted.params().camera.latency == pytest.approx(obj["camera.latency"]["value"])
    assert adopted.true_params().ball.inertia_ratio == pytest.approx(
        RigParams().with_values(DEFAULT_TRUTH).ball.inertia_ratio)
    for key in ("camera.latency", "camera.latency_jitter", "imperfections.motor_gain_error",
                "imperfections.motor_dead_zone", "imperfections.backlash",
                "imperfections.level_offset", "ball.inertia_ratio",
                "imperfections.rolling_resistance", "motor.time_constant", "motor.inertia"):
        v = obj[key]
        if key in PER_AXIS:
            assert len(v["value"]) == 2 and all(len(c) == 2 for c in v["ci95"])
        else:
            lo, hi = v["ci95"]
            assert lo <= v["value"] <= hi
    truth = RigParams().with_values(DEFAULT_TRUTH)
    assert abs(obj["camera.latency"]["value"] - truth.camera.latency) < 3e-3
    assert obj["ball.inertia_ratio"]["value"] == pytest.approx(truth.ball.inertia_ratio,
                                                                rel=0.05)
    model = tomllib.loads((out / "model.toml").read_text())["model"]
    assert "motor.time_constant" not in model
    RigParams().with_values(model, source="model.toml")  # adoptable as it is
    for name in ("identify_inner.png", "identify_latency.png", "identify_rolls.png",
                 "identify.json", "summary.json"):
        assert (out / name).exists(), name


def test_ball_off_the_plate_stops_it_with_one_line():
    rig = SimulatedRig(RigParams(), seed=0, ball_pos=(0.13, 0.0), ball_vel=(0.8, 0.0))
    with pytest.raises(IdentifyFailure, match="left the plate"):
        identify(rig, rig, RigParams())


def test_ball_never_held_stops_it():
    rig = SimulatedRig(RigParams(), seed=0)
    rig.remove_ball()
    with pytest.raises(IdentifyFailure, match="not held"):
        identify(rig, rig, RigParams(), config=IdentifyConfig(hold_timeout=0.5))


def test_cli_failure_exit_1_and_summary(tmp_path, monkeypatch):
    def off_plate(rig_path, seed=0):
        sim = SimulatedRig(RigParams(), seed=0, ball_pos=(0.13, 0.0), ball_vel=(0.8, 0.0))
        return ident_mod.Opened(sim, sim, RigParams(), lambda: sim.plant.t,
                                design_inner_pid(RigParams()), sim.close, what="test")

    monkeypatch.setattr(ident_mod, "open_for_identify", off_plate)
    out = tmp_path / "f"
    r = CliRunner().invoke(main, ["identify", "--out", str(out)])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "left the plate" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 1 and "left the plate" in summary["reason"]


def test_cli_bad_input_exit_2(tmp_path):
    r = CliRunner().invoke(main, ["identify", "--rig", str(tmp_path / "nope.toml")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(main, ["identify", "--write"])  # nowhere to write
    assert r.exit_code == 2 and "--write needs --rig" in r.output
    r = CliRunner().invoke(main, ["identify", "--seed", "-1"])
    assert r.exit_code == 2


def test_dense_reference_follows_the_model_between_encoder_readings():
    from types import SimpleNamespace

    from scipy.interpolate import CubicSpline

    belief = RigParams()
    design = design_inner_pid(belief)
    cfg = IdentifyConfig()
    script = ident_mod._excitation(cfg, 0, np.zeros(2))
    t_cmd = np.arange(0.0, ident_mod.excitation_duration(cfg), 0.02)  # one a frame
    cmds = np.column_stack([t_cmd, [np.nan_to_num(script(t)) for t in t_cmd]])
    x = np.array([1.1, 0.03, 0.25, 1.5])
    p = ident_mod.fitted_params(belief, 0, x)
    grid = np.arange(0.0, t_cmd[-1], 0.002)  # every inner tick
    truth = ident_mod.replay_inner(p, design, cmds, grid)
    smp = np.column_stack([t_cmd, ident_mod.replay_inner(p, design, cmds, t_cmd)])
    skip = ident_mod.LEAD_IN + cfg.step_time
    inner = [{"samples": smp, "t": t_cmd[t_cmd >= skip], "axis": 0,
              "fit": SimpleNamespace(x=x), "commands": cmds}]
    t_ref, ref = ident_mod.dense_reference(belief, design, inner, smp)
    sel = (grid >= skip) & (grid <= t_cmd[-1] - 0.04)
    dense = CubicSpline(t_ref, ref, axis=0)(grid[sel])[:, 0]
    plain = CubicSpline(t_cmd, smp[:, 1:], axis=0)(grid[sel])[:, 0]
    err_plain = np.max(np.abs(plain - truth[sel, 0]))
    assert err_plain > 2e-4  # rad: a 9 Hz chirp read at 50 Hz is missed between readings
    assert np.max(np.abs(dense - truth[sel, 0])) < 1e-3 * err_plain


def test_model_error_widens_in_quadrature_and_names_parameters():
    assert ident_mod._widen(1.0, (0.9, 1.2), 0.0) == pytest.approx((0.9, 1.2))
    lo, hi = ident_mod._widen(1.0, (0.9, 1.2), 0.1 / 1.96)
    assert (1.0 - lo, hi - 1.0) == pytest.approx((np.hypot(0.1, 0.1), np.hypot(0.2, 0.1)))
    assert set(ident_mod.MODEL_ERROR) <= set(ident_mod.ADOPTABLE)
    assert all(v >= 0.0 for v in ident_mod.MODEL_ERROR.values())


def _window_tilt_error(truth, design, script, seed):
    """Mean true tilt less mean encoder reading over a roll's window (read once a 20 ms
    frame, from ``roll_settle`` to 1 s after the step from level), for the command
    ``script(t)`` on beta, rad: the plant alone (Plant under the board's Firmware)."""
    from ballplate.model.sim import Plant
    from ballplate.rig.firmware import Firmware
    from ballplate.rig.simulated import SimulatedBoard

    plant = Plant(truth, seed=seed)  # the seed places the gears within their play
    board = SimulatedBoard(truth, plant, Firmware(truth, design=design))
    board.tilt(0.0, 0.0)
    board.run_to(200)
    true, enc = [], []
    for k in range(200, 1200, 20):
        t = (k - 200) * 1e-3
        board.tilt(0.0, float(script(t)[1]))
        board.run_to(k + 20)
        if t >= IdentifyConfig().roll_settle:
            true.append(plant.tilt()[1] - truth.imperfections.level_offset[1])
            enc.append(board.firmware.measured_tilt[1])
    return float(np.mean(true) - np.mean(enc))


def test_roll_dither_averages_the_encoder_count_a_held_plate_sits_in():
    # a held plate stops anywhere within its encoder count, for a whole roll: up to half
    # a count (0.18 mrad, 0.6 % of 30 mrad, ~2 % of the inertia ratio); the roll's
    # dither keeps it crossing counts, so the readings' mean is the tilt's
    from ballplate.identify import _roll_script

    belief = RigParams()
    design = design_inner_pid(belief)
    q = belief.encoder.resolution * belief.linkage.ratio[0]
    worst = {}
    for dither in (0.0, IdentifyConfig().roll_dither):
        cfg = IdentifyConfig(roll_dither=dither)
        errs = []
        for seed in range(200, 206):
            truth = belief.with_values(random_truth(seed))
            for u in (0.015, -0.015, 0.03, -0.03):
                script = _roll_script(np.array([np.nan, u]), 1, cfg)
                errs.append(abs(_window_tilt_error(truth, design, script, seed)))
        worst[dither] = max(errs)
    held, dithered = worst[0.0], worst[IdentifyConfig().roll_dither]
    assert held > 0.25 * q  # the effect: a quarter of a count or more (0.30 measured)
    assert dithered < 0.2 * q and dithered < 0.6 * held, (held / q, dithered / q)  # 0.13
