"""The Gymnasium environments: the checker, seeding, the vector env against the single env,
autoreset, termination and rendering."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import ballplate.gym  # noqa: E402  (registers the environments)
from ballplate.gym.env import BallPlateEnv  # noqa: E402
from ballplate.gym.vector import BallPlateVectorEnv  # noqa: E402

VARIANTS = ({}, {"action": "voltage"}, {"observation": "pixels", "render_mode": "rgb_array"},
            {"randomize": False}, {"observation": "pixels", "render_mode": "human"})


@pytest.mark.parametrize("kwargs", VARIANTS, ids=lambda k: ",".join(map(str, k.values())) or "-")
@pytest.mark.parametrize("env_id", ballplate.gym.ENV_IDS)
def test_every_registered_env_passes_the_checker_without_warnings(env_id, kwargs, offscreen):
    """The checker also makes and renders the env in every declared render mode, "human"
    included (drawn off-screen here: the ``offscreen`` fixture)."""
    env = gymnasium.make(env_id, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    assert env.spec.max_episode_steps == ballplate.gym.EPISODE_STEPS
    assert env.unwrapped.metadata["render_fps"] == 50


def _rollout(env, seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out, rewards = [obs], []
    for _ in range(n):
        obs, r, term, trunc, _ = env.step(rng.uniform(-0.3, 0.3, 2).astype(np.float32))
        out.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), np.array(rewards)


@pytest.mark.parametrize("env_id", ballplate.gym.ENV_IDS)
def test_same_seed_same_episode_other_seed_another(env_id):
    a = _rollout(gymnasium.make(env_id), 7, 60)
    b = _rollout(gymnasium.make(env_id), 7, 60)
    c = _rollout(gymnasium.make(env_id), 8, 60)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("task", ballplate.gym.TASKS)
def test_vector_env_steps_as_the_single_env_on_the_same_seeds(task):
    """Rig i of the vector env seeded s equals the single env seeded s + i, step for step,
    through its autoresets (episodes of 0.3 s, 15 steps, so there are some)."""
    n, seed, steps = 3, 40, 50
    vec = BallPlateVectorEnv(n, task=task, episode_s=0.3)
    singles = [BallPlateEnv(task=task, episode_s=0.3) for _ in range(n)]
    vobs, _ = vec.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(vobs, np.stack(sobs))
    rng = np.random.default_rng(0)
    pending = [False] * n
    resets = 0
    for _ in range(steps):
        act = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
        vobs, vrew, vterm, vtrunc, _ = vec.step(act)
        for i, e in enumerate(singles):
            if pending[i]:  # NEXT_STEP autoreset: this step is the reset
                o, _ = e.reset()
                r, te, tr = 0.0, False, False
                pending[i] = False
                resets += 1
            else:
                o, r, te, _, _ = e.step(act[i])
                tr = e.rigs.k[0] >= e.rigs.horizon
                pending[i] = te or tr
            assert np.array_equal(vobs[i], o), (i, vobs[i], o)
            assert vrew[i] == r and vterm[i] == te and vtrunc[i] == tr
    assert resets >= n * 2


def test_same_step_autoreset_gives_the_final_observation():
    vec = BallPlateVectorEnv(2, task="reach", episode_s=0.1, autoreset_mode="SameStep")
    ref = BallPlateVectorEnv(2, task="reach", episode_s=0.1)  # NEXT_STEP, same seeds
    vec.reset(seed=3)
    ref.reset(seed=3)
    zero = np.zeros((2, 2), np.float32)
    for _ in range(4):
        obs, _, _, trunc, info = vec.step(zero)
        robs, _, _, rtrunc, _ = ref.step(zero)
        assert not trunc.any() and np.array_equal(obs, robs)
    obs, _, _, trunc, info = vec.step(zero)
    last, _, _, rtrunc, _ = ref.step(zero)
    assert trunc.all() and rtrunc.all() and info["_final_obs"].all()
    assert np.array_equal(info["final_obs"], last)
    first, rew, term, trunc2, _ = ref.step(zero)  # NEXT_STEP: the reset comes one step later
    assert np.array_equal(obs, first) and not rew.any() and not term.any() and not trunc2.any()


def test_a_ball_pushed_off_the_plate_terminates_the_episode():
    env = BallPlateEnv(task="reach", randomize=False)
    env.reset(seed=0, options={"start": (0.12, 0.0), "target": (0.0, 0.0)})
    for _ in range(200):
        _, r, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))  # beta > 0: +x
        if term:
            break
    assert term and not trunc and r == 0.0 and env.rigs.k[0] < 100
    assert abs(env.rigs.s[0, 0]) > env.params.plate.half_width


def test_rgb_array_shows_the_ball_and_the_target():
    env = BallPlateEnv(task="reach", render_mode="rgb_array", randomize=False)
    env.reset(seed=0, options={"start": (0.0, 0.0), "target": (0.05, 0.05)})
    img = env.render()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    red = (img[:, :, 0] == 255) & (img[:, :, 1] == 0)
    assert red.sum() >= 20
    # the target cross sits where the camera sees the plate point (50, 50) mm
    v, u = np.argwhere(red).mean(axis=0)
    uv = env._camera.project(env._world(np.array([0.05, 0.05])))
    assert abs(u - uv[0]) < 1.5 and abs(v - uv[1]) < 1.5
    assert BallPlateEnv(task="reach").render() is None  # no render mode: nothing, no window


def test_bad_configuration_is_one_line():
    from ballplate.errors import ParamsError

    with pytest.raises(ParamsError, match="task must be one of hold, reach, track"):
        BallPlateEnv(task="juggle")
    with pytest.raises(ParamsError, match="control_hz = 60 must divide rates.inner_hz = 500"):
        BallPlateEnv(control_hz=60.0)


def test_vector_env_from_make_vec_is_the_numba_batch():
    vec = gymnasium.make_vec("ballplate/Reach-v0", num_envs=5,
                             vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped, BallPlateVectorEnv)
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (5, 12) and vec.unwrapped.rigs.horizon == ballplate.gym.EPISODE_STEPS
