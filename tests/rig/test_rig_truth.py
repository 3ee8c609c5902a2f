"""The rig file's [model] (what the loop believes) and [sim.truth] (the simulated plant).

Each table takes the parameter file's dotted keys (SI) or nested tables; [model] is
applied last in RigConfig.params(), [sim.truth] over the belief in true_params();
bad keys and values stop with one line naming ``model.KEY`` / ``sim.truth.KEY``.
"""

from __future__ import annotations

import tomllib

import pytest

from ballplate.errors import RigFileError
from ballplate.model.params import RigParams
from ballplate.rig.rigfile import dump_rig, load_rig, rig_from_dict, save_model

SIM = '[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n'


def _rig(tmp_path, text: str, name: str = "lab.toml"):
    p = tmp_path / name
    p.write_text(text)
    return load_rig(p)


def test_model_comes_last_over_the_params_file_and_the_camera_keys(tmp_path):
    RigParams().with_values({"camera.latency": 0.05, "ball.radius": 0.02}).save_toml(
        tmp_path / "p.toml")
    rig = _rig(tmp_path, '[controller]\nparams = "p.toml"\n[camera]\nlatency_ms = 40\n'
               '[model]\ncamera.latency = 0.042\n"ball.inertia_ratio" = 0.6\n')
    p = rig.params()
    # the [camera] key beats the params file, [model] beats both; the rest of the file stays
    assert (p.camera.latency, p.ball.inertia_ratio, p.ball.radius) == (0.042, 0.6, 0.02)
    assert rig.true_params() == p  # no [sim.truth]: the truth is the belief
    assert not rig.has_truth


def test_truth_is_the_belief_with_sim_truth_over_it(tmp_path):
    nested = _rig(tmp_path, SIM + "[model]\nball.inertia_ratio = 0.4\n[sim.truth.camera]\n"
                  "latency = 0.06\nlatency_jitter = 0.005\n[sim.truth.imperfections]\n"
                  "motor_gain_error = [0.05, -0.05]\n", "a.toml")
    dotted = _rig(tmp_path, SIM + "[model]\nball.inertia_ratio = 0.4\n[sim.truth]\n"
                  'camera.latency = 0.06\n"camera.latency_jitter" = 0.005\n'
                  "imperfections.motor_gain_error = [0.05, -0.05]\n", "b.toml")
    assert nested.param_tables == dotted.param_tables and dotted.has_truth
    belief, truth = dotted.params(), dotted.true_params()
    assert belief.camera.latency == 0.03 and belief.imperfections.motor_gain_error == (0, 0)
    assert truth.camera.latency == 0.06 and truth.camera.latency_jitter == 0.005
    assert truth.imperfections.motor_gain_error == (0.05, -0.05)
    assert truth.ball.inertia_ratio == belief.ball.inertia_ratio == 0.4  # over the belief
    assert truth == belief.with_values({"camera.latency": 0.06, "camera.latency_jitter": 0.005,
                                        "imperfections.motor_gain_error": [0.05, -0.05]})


def test_tables_round_trip_through_the_writer(tmp_path):
    rig = _rig(tmp_path, SIM + "[model]\ncamera.latency = 0.035\n[sim.truth]\n"
               "ball.inertia_ratio = 0.6666666666666666\nimperfections.command_delay = 0.004\n")
    for comments in (True, False):
        text = dump_rig(rig, comments=comments)
        assert rig_from_dict(tomllib.loads(text), source=rig.source) == rig
    assert rig.to_dict()["sim"]["truth"] == {"ball.inertia_ratio": 2 / 3,
                                             "imperfections.command_delay": 0.004}
    assert rig.to_dict()["model"] == {"camera.latency": 0.035}


@pytest.mark.parametrize("text, expected", [
    (SIM + "[sim.truth]\ncamera.latncy = 0.06\n",
     "lab.toml: unknown key 'sim.truth.camera.latncy' (did you mean 'sim.truth.camera.latency'"),
    ("[model]\ncamera.latency = -0.01\n", "lab.toml: 'model.camera.latency' must be >= 0 s"),
    ("[model]\nimperfections.motor_gain_error = 0.05\n",
     "'model.imperfections.motor_gain_error' must be a list of 2 numbers"),
    ("[model]\ncamera = 3\n", "'model.camera' must be a table [model.camera]"),
    ("[model]\nball.colour = 1\n", "unknown key 'model.ball.colour'"),
    ("sim = 3\n", "lab.toml: 'sim' must be a table [sim]"),
    ("[sim.truht]\nx = 1\n", "unknown table 'sim.truht' (did you mean 'sim.truth'?"),
    ("[modle]\nx = 1\n", "unknown section 'modle' (did you mean 'model'?"),
    ('[camera]\nsource = "0"\n[board]\nport = "/dev/ttyUSB0"\n[sim.truth]\n'
     "camera.latency = 0.06\n", "lab.toml: [sim.truth] gives the true plant of a simulated "
     "rig, but board backend 'serial' drives a real one"),
])
def test_bad_tables_stop_with_one_line_naming_the_key(tmp_path, text, expected):
    with pytest.raises(RigFileError) as exc:
        _rig(tmp_path, text)
    assert expected in str(exc.value) and "\n" not in str(exc.value)


def test_save_model_replaces_the_table_and_keeps_the_rest(tmp_path):
    p = tmp_path / "lab.toml"
    original = (f'name = "lab"   # my rig\n{SIM}[model]\ncamera.latency = 0.03\n'
                "[model.ball]\nradius = 0.02\n\n[sim.truth]   # hidden\ncamera.latency = 0.06\n"
                "\n# the end\n")
    p.write_text(original)
    rig = save_model(p, {"camera.latency": {"value": 0.041, "ci95": [0.039, 0.043]},
                         "imperfections": {"motor_gain_error": (0.02, -0.01)}})
    text = p.read_text()
    assert text.startswith('name = "lab"   # my rig\n') and "# the end" in text
    assert "[sim.truth]   # hidden" in text and "[model.ball]" not in text
    assert rig.params().camera.latency == 0.041 and rig.params().ball.radius == 0.0127
    assert rig.params().imperfections.motor_gain_error == (0.02, -0.01)
    assert rig.true_params().camera.latency == 0.06
    assert save_model(p, {"camera.latency": 0.041,
                          "imperfections.motor_gain_error": [0.02, -0.01]}) == rig  # idempotent
    before = p.read_text()
    with pytest.raises(RigFileError, match="'model.camera.latency' must be >= 0"):
        save_model(p, {"camera.latency": -1.0})
    assert p.read_text() == before  # nothing written


@pytest.mark.parametrize("board", ["simulated", "emulator"])
def test_opened_rig_runs_the_truth_and_stamps_frames_with_the_belief(tmp_path, board):
    from ballplate.control.design import design_inner_pid
    from ballplate.rig.session import open_rig

    head = SIM if board == "simulated" else ""  # the template's default: the emulated board
    rig = _rig(tmp_path, head + "[sim.truth]\ncamera.latency = 0.06\nmotor.resistance = 3.0\n")
    opened = open_rig(rig, seed=0)
    try:
        frames = [opened.source.read() for _ in range(3)]
        plant = (opened.source.params if board == "simulated"
                 else opened.emulator.params)
        assert plant == rig.true_params() and opened.params == rig.params()
        firmware = (opened.source.firmware if board == "simulated"
                    else opened.emulator.core.firmware)
        # the board's inner loop is tuned for the motors the rig file believes in
        belief_gains = design_inner_pid(rig.params()).gains
        assert belief_gains != design_inner_pid(rig.true_params()).gains
        assert firmware._gains == type(firmware)(rig.params())._gains
        for f in frames:
            assert f.t_delivery - f.t_capture == pytest.approx(0.03, abs=1e-9)
            assert f.truth["latency"] == pytest.approx(0.06, abs=2.1e-3)  # + inner tick
    finally:
        opened.close()
