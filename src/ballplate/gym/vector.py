"""``n`` simulated rigs behind Gymnasium's ``VectorEnv`` API, stepped by one numba kernel.

:class:`BallPlateVectorEnv` is :class:`ballplate.gym.core.Rigs` with ``n`` rigs: one
call of :func:`ballplate.gym.kernels.batch_step` per step for all of them, no
Python object per rig.  Rig ``i`` reset with ``seed=s`` is seeded ``s + i`` (as
Gymnasium's ``SyncVectorEnv``) and then steps exactly as
:class:`~ballplate.gym.env.BallPlateEnv` seeded ``s + i``.  Autoreset: Gymnasium's
``NEXT_STEP`` (default: the step after an episode ends resets that rig and returns
its first observation, reward 0) or ``SAME_STEP`` (reset at once; the last
observation in ``info["final_obs"]``, masked by ``info["_final_obs"]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ballplate.gym.core import EnvConfig, Rigs
from ballplate.gym.env import action_space, observation_space
from ballplate.model.params import RigParams


class BallPlateVectorEnv(VectorEnv):
    """``num_envs`` simulated rigs (state observations), stepped together.

    Parameters
    ----------
    num_envs : int
    task, action : str
        As :class:`~ballplate.gym.env.BallPlateEnv`.
    params : RigParams, optional
    randomize : bool
    autoreset_mode : AutoresetMode or str
        ``NEXT_STEP`` (default) or ``SAME_STEP``.
    max_episode_steps : int, optional
        Episode length in control steps (``gymnasium.make_vec`` passes the registered
        one); else ``episode_s``.
    render_mode : None
        The vector environment renders nothing.
    **config
        Other :class:`~ballplate.gym.core.EnvConfig` fields.

    Examples
    --------
    >>> envs = BallPlateVectorEnv(4, task="reach")
    >>> obs, info = envs.reset(seed=0)
    >>> obs.shape, envs.action_space.shape
    ((4, 12), (4, 2))
    >>> obs, rew, term, trunc, info = envs.step(np.zeros((4, 2), np.float32))
    >>> rew.shape, bool(term.any()), bool(trunc.any())
    ((4,), False, False)
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int, task: str = "reach", action: str = "tilt",
                 params: RigParams | None = None, randomize: bool = True,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, render_mode: str | None = None,
                 **config: Any) -> None:
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        if render_mode is not None:
            raise ValueError("the vector environment renders nothing (render_mode=None)")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.params = params or RigParams()
        if not randomize:
            config["randomize"] = None
        if max_episode_steps is not None:
            config["episode_s"] = max_episode_steps / config.get("control_hz", EnvConfig.control_hz)
        self.config = EnvConfig(task=task, action=action, **config)
        self.rigs = Rigs(self.params, num_envs, self.config)
        self.num_envs = self.rigs.n
        self.render_mode = None
        self.single_observation_space = observation_space()
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] = []
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every rig (rig ``i`` seeded ``seed + i``, or ``seed[i]`` from a list);
        ``options`` may fix ``"start"`` and ``"target"`` (m) for all of them."""
        n = self.num_envs
        if seed is None or isinstance(seed, int | np.integer):
            seeds = [None if seed is None else int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"seed: expected {n} seeds, got {len(seeds)}")
        super().reset(seed=seeds[0])
        opts = options or {}
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        for i in range(n):
            self.rigs.reset(i, self._rngs[i], opts.get("start"), opts.get("target"))
        self._autoreset[:] = False
        obs = np.stack([self.rigs.observe(i) for i in range(n)])
        return obs.astype(np.float32), {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        """One control period of every rig (autoreset as :attr:`autoreset_mode`)."""
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        r = self.rigs
        a = np.asarray(actions, np.float64).reshape(self.num_envs, 2)
        infos: dict[str, Any] = {}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            waiting = self._autoreset.copy()
            obs, rew, term = r.step(a, ~waiting)
            trunc = (r.k >= r.horizon) & ~waiting
            for i in np.flatnonzero(waiting):
                r.reset(i, self._rngs[i])
                obs[i] = r.observe(i)
                rew[i] = 0.0
                term[i] = False
            self._autoreset = term | trunc
        else:
            obs, rew, term = r.step(a)
            trunc = r.k >= r.horizon
            done = term | trunc
            if done.any():
                infos["final_obs"] = obs.astype(np.float32)
                infos["_final_obs"] = done.copy()
                for i in np.flatnonzero(done):
                    r.reset(i, self._rngs[i])
                    obs[i] = r.observe(i)
        return (obs.astype(np.float32), rew.copy(), term.copy(), np.asarray(trunc, np.bool_),
                infos)


__all__ = ["BallPlateVectorEnv"]
