"""The policy controller: policy files (.npz, .onnx), ``policy:PATH`` through the controller
registry, the loop with the camera, and the command line."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.control.policy import (
    INT_SCALE,
    OBS_LEN,
    POS_SCALE,
    TILT_SCALE,
    VEL_SCALE,
    load_policy,
    observation,
    save_mlp,
)
from ballplate.control.registry import controller_names, make_controller, resolve_name
from ballplate.errors import ControlError, RegistryError
from ballplate.experiments import simulate
from ballplate.model.params import RigParams
from ballplate.registry import controllers

KP, KD, KI = 1.0, 0.6, 1.5  # rad/m, rad s/m, rad/(m s): a PID on the ball, per axis


def _pid_layer() -> tuple[np.ndarray, np.ndarray]:
    """The PID as one linear layer on the observation: alpha = +(y terms), beta = -(x terms)."""
    W = np.zeros((2, OBS_LEN))
    for out, (e, v, i), sign in ((0, (1, 3, 11), 1.0), (1, (0, 2, 10), -1.0)):
        W[out, e] = sign * KP * POS_SCALE / TILT_SCALE
        W[out, v] = sign * KD * VEL_SCALE / TILT_SCALE
        W[out, i] = sign * KI * INT_SCALE / TILT_SCALE
    return W, np.zeros(2)


@pytest.fixture
def pid_npz(tmp_path):
    path = tmp_path / "pid.npz"
    W, b = _pid_layer()
    save_mlp(path, [W], [b], note="a linear PID")
    return path


def test_npz_policy_is_the_layer_it_stores(pid_npz):
    pol = load_policy(pid_npz)
    obs = np.random.default_rng(0).normal(size=OBS_LEN).astype(np.float32)
    W, b = _pid_layer()
    assert np.allclose(pol(obs), W.astype(np.float32) @ obs + b, atol=1e-6)


def test_a_two_layer_npz_with_a_normaliser(tmp_path):
    rng = np.random.default_rng(1)
    W0, b0, W1, b1 = (rng.normal(size=s) for s in ((8, OBS_LEN), 8, (2, 8), 2))
    mean, var = rng.normal(size=OBS_LEN), rng.uniform(0.5, 2.0, OBS_LEN)
    save_mlp(tmp_path / "p.npz", [W0, W1], [b0, b1], "relu", mean, var, 5.0)
    x = rng.normal(size=OBS_LEN)
    z = np.clip((x - mean) / np.sqrt(var + 1e-8), -5, 5)
    f32 = np.float32
    want = W1.astype(f32) @ np.maximum(W0.astype(f32) @ z + b0.astype(f32), 0) + b1.astype(f32)
    assert np.allclose(load_policy(tmp_path / "p.npz")(x), want, atol=1e-5)


def test_onnx_policy_gives_the_npz_actions(pid_npz, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from ballplate.control.policy import mlp_to_onnx

    rng = np.random.default_rng(2)
    W0, b0, W1, b1 = (rng.normal(size=s) for s in ((16, OBS_LEN), 16, (2, 16), 2))
    save_mlp(tmp_path / "m.npz", [W0, W1], [b0, b1], "tanh", rng.normal(size=OBS_LEN),
             rng.uniform(0.5, 2, OBS_LEN))
    mlp = load_policy(tmp_path / "m.npz")
    mlp_to_onnx(mlp, tmp_path / "m.onnx")
    onnx_pol = load_policy(tmp_path / "m.onnx")
    for _ in range(5):
        x = rng.normal(size=OBS_LEN).astype(np.float32)
        assert np.allclose(onnx_pol(x), mlp(x), atol=1e-5)


def test_policy_names_go_through_the_registry(pid_npz):
    name = f"policy:{pid_npz}"
    assert "policy:PATH" in controllers.families()
    assert "policy" not in controller_names()  # a family, not a controller without a file
    assert resolve_name(name) == name
    ctl = make_controller(name, RigParams())
    assert ctl.name == name and ctl.step_smooth_time == 0.0
    with pytest.raises(ControlError, match=r"^policy file '.*nope.npz' not found"):
        make_controller("policy:nope.npz", RigParams())
    with pytest.raises(RegistryError, match="unknown controller 'policy:'"):
        make_controller("policy:", RigParams())
    bad = pid_npz.with_suffix(".txt")
    bad.write_text("not a policy")
    with pytest.raises(ControlError, match="unknown suffix"):
        make_controller(f"policy:{bad}", RigParams())


def test_integral_advances_with_time_and_resets(pid_npz):
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint

    ctl = make_controller(f"policy:{pid_npz}", RigParams())
    z = np.zeros(2)
    est = Estimate(t=0.0, position=np.array([0.002, 0.0]), velocity=z, std=z, tilt=z,
                   measured=z, fresh=True, status="tracking", model_position=z,
                   model_velocity=z)
    ref = RefPoint(z, z, z)
    first = ctl.update(0.0, est, ref)
    ctl.update(0.5, est, ref)
    assert ctl.integral[0] == pytest.approx(0.001)  # 2 mm for 0.5 s
    ctl.reset()
    assert np.array_equal(ctl.update(1.0, est, ref), first)
    assert observation(z, z, z, z, z, [1.0, -1.0])[10] == 10.0  # clipped to OBS_CLIP


def test_policy_runs_in_simulate_with_the_camera(pid_npz):
    run = simulate((0.0, 0.0), (0.04, -0.02), duration=6.0, controller=f"policy:{pid_npz}",
                   seed=0, vision=True)
    assert run.plant_status == "ok" and run.result.status == "ok"
    assert max(run.row["error_mm"]) <= 2.0, run.row


def test_cli_simulate_with_a_policy(pid_npz):
    r = CliRunner().invoke(main, ["simulate", "--start", "0,0", "--target", "30,20",
                                  "--duration", "4", "--controller", f"policy:{pid_npz}",
                                  "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["controller"] == f"policy:{pid_npz}"
    r = CliRunner().invoke(main, ["simulate", "--target", "30,20", "--controller",
                                  "policy:missing.npz"])
    assert r.exit_code == 2 and "policy file" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_sb3_zip_policy_gives_the_model_s_deterministic_actions(tmp_path, monkeypatch):
    # tests/gym/ on the test path would pass for the old ``gym`` package, which
    # stable-baselines3 probes for its version: make that import fail as it does outside
    monkeypatch.setitem(sys.modules, "gym", None)
    sb3 = pytest.importorskip("stable_baselines3")
    gymnasium = pytest.importorskip("gymnasium")
    import ballplate.gym  # noqa: F401

    model = sb3.PPO("MlpPolicy", gymnasium.make("ballplate/Reach-v0"), n_steps=64,
                    batch_size=64, seed=0, device="cpu")
    model.save(tmp_path / "m.zip")
    pol = load_policy(tmp_path / "m.zip")
    x = np.random.default_rng(3).normal(size=OBS_LEN).astype(np.float32)
    want, _ = model.predict(x, deterministic=True)
    assert np.allclose(pol(x), want)
