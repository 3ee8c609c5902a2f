"""Gymnasium environments of the simulated rig, registered as ``ballplate/...``.

Importing this package registers (``gymnasium.make`` / ``gymnasium.make_vec``):

================================  ==============================================
``ballplate/Hold-v0``              hold the ball at a target against a push
``ballplate/Reach-v0``             reach a random target from a random start
``ballplate/Track-v0``             track a circle (random radius, period, phase)
================================  ==============================================

Each takes ``action="tilt"|"voltage"``, ``observation="state"|"pixels"``,
``render_mode="rgb_array"|"human"`` (a window: :mod:`ballplate.gym.viewer`),
``randomize=True|False`` and the other
:class:`~ballplate.gym.core.EnvConfig` fields as keyword arguments; episodes last
8 s (400 steps at 50 Hz).  ``gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`` gives
:class:`~ballplate.gym.vector.BallPlateVectorEnv` (N rigs in one numba kernel).
Needs the ``ballplate[rl]`` extra (or gymnasium alone); docs/gym.md.

Example
-------
>>> import gymnasium
>>> import ballplate.gym
>>> env = gymnasium.make("ballplate/Reach-v0")
>>> obs, info = env.reset(seed=0)
>>> obs.shape, env.spec.max_episode_steps
((12,), 400)
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError("ballplate.gym needs gymnasium: pip install 'ballplate[rl]'") from exc

from ballplate.gym.core import ACTIONS, TASKS, EnvConfig, Randomization, Rigs

EPISODE_STEPS = 400
"""Registered episode length, control steps (8 s at 50 Hz)."""

ENV_IDS = tuple(f"ballplate/{task.capitalize()}-v0" for task in TASKS)
"""The registered environment ids."""

for _task, _id in zip(TASKS, ENV_IDS, strict=True):
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point="ballplate.gym.env:BallPlateEnv",
                           vector_entry_point="ballplate.gym.vector:BallPlateVectorEnv",
                           max_episode_steps=EPISODE_STEPS, kwargs={"task": _task})

__all__ = ["ACTIONS", "ENV_IDS", "EPISODE_STEPS", "TASKS", "EnvConfig", "Randomization", "Rigs"]
