"""Train a PPO policy on ``ballplate/Reach-v0`` (stable-baselines3, CPU) and export it.

Needs the ``ballplate[rl]`` extra.  The environment is ballplate's vector env (all
rigs in one numba kernel), handed to stable-baselines3 through a small ``VecEnv``
adapter; observations and rewards are normalised by ``VecNormalize``, whose
observation statistics go into the exported policy.  Every ``--export-every``
steps and at the end the policy is written as ``OUT.npz`` (numpy MLP, what
``--controller policy:OUT.npz`` runs), with ``OUT.onnx`` beside it at the end (the
stable-baselines3 model itself expects normalised observations, so it is not the
policy file; it is saved as ``OUT_sb3.zip`` with ``OUT_vecnormalize.pkl`` to go on
training).

Example::

    nice -n 19 python examples/train_ppo.py --timesteps 3000000 --minutes 25 \\
        --seed 0 --out data/policies/ppo_reach
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np


def make_vec_env(num_envs: int, seed: int, task: str):
    """ballplate's vector env (SAME_STEP autoreset) as a stable-baselines3 ``VecEnv``."""
    from gymnasium.vector import AutoresetMode
    from stable_baselines3.common.vec_env import VecEnv

    from ballplate.gym.vector import BallPlateVectorEnv

    class BallPlateSB3(VecEnv):
        def __init__(self) -> None:
            self.env = BallPlateVectorEnv(num_envs, task=task,
                                          autoreset_mode=AutoresetMode.SAME_STEP)
            super().__init__(num_envs, self.env.single_observation_space,
                             self.env.single_action_space)
            self._seed = seed
            self._actions = np.zeros((num_envs, 2), np.float32)

        def reset(self):
            obs, _ = self.env.reset(seed=self._seed)
            self._seed += num_envs
            return obs

        def step_async(self, actions):
            self._actions = np.asarray(actions, np.float32)

        def step_wait(self):
            obs, rew, term, trunc, info = self.env.step(self._actions)
            done = term | trunc
            infos: list[dict[str, Any]] = [{} for _ in range(num_envs)]
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            return obs, rew.astype(np.float32), done, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.env, attr_name)] * len(self._idx(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self.env, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [getattr(self.env, method_name)(*args, **kwargs)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._idx(indices))

        def _idx(self, indices):
            if indices is None:
                return range(num_envs)
            return [indices] if isinstance(indices, int) else list(indices)

    return BallPlateSB3()


def export(model, vecnorm, out: Path, final: bool, **meta: str) -> None:
    """Write the policy's deterministic network (and the normaliser) as OUT.npz."""
    import torch.nn as nn

    from ballplate.control.policy import load_policy, mlp_to_onnx, save_mlp

    pol = model.policy
    layers = [m for m in pol.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    layers.append(pol.action_net)
    W = [m.weight.detach().cpu().numpy() for m in layers]
    b = [m.bias.detach().cpu().numpy() for m in layers]
    rms = vecnorm.obs_rms
    save_mlp(out.with_suffix(".npz"), W, b, "tanh", rms.mean, rms.var, vecnorm.clip_obs, **meta)
    if final:
        mlp_to_onnx(load_policy(out.with_suffix(".npz")), out.with_suffix(".onnx"))
        model.save(out.with_name(out.name + "_sb3.zip"))
        vecnorm.save(str(out.with_name(out.name + "_vecnormalize.pkl")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=3_000_000)
    ap.add_argument("--minutes", type=float, default=25.0, help="wall-time limit")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--task", default="reach")
    ap.add_argument("--export-every", type=int, default=200_000)
    ap.add_argument("--out", type=Path, default=Path("ppo_reach"))
    args = ap.parse_args()

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    venv = VecNormalize(VecMonitor(make_vec_env(args.envs, args.seed, args.task)),
                        norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=0.99)
    model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", n_steps=256, batch_size=1024,
                n_epochs=10, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, clip_range=0.2,
                ent_coef=0.0, policy_kwargs={"net_arch": [64, 64], "log_std_init": -1.0},
                verbose=1)
    t0 = time.monotonic()
    command = (f"examples/train_ppo.py --timesteps {args.timesteps} --minutes {args.minutes} "
               f"--envs {args.envs} --seed {args.seed} --task {args.task}")
    meta = {"command": command, "seed": str(args.seed), "task": args.task}

    class Stop(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_export = args.export_every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_export:
                self.next_export += args.export_every
                export(self.model, venv, args.out, False, steps=str(self.num_timesteps), **meta)
                print(f"exported at {self.num_timesteps} steps, "
                      f"{(time.monotonic() - t0) / 60:.1f} min", flush=True)
            return time.monotonic() - t0 < args.minutes * 60.0

    model.learn(total_timesteps=args.timesteps, callback=Stop())
    export(model, venv, args.out, True, steps=str(model.num_timesteps), **meta)
    print(f"done: {model.num_timesteps} steps in {(time.monotonic() - t0) / 60:.1f} min -> "
          f"{args.out}.npz", flush=True)


if __name__ == "__main__":
    main()
