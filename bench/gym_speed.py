"""Benchmark of the learning environments (issue 15): environment steps per second, one core.

The vector environment (:class:`ballplate.gym.vector.BallPlateVectorEnv`, 1,000 rigs
in one numba kernel, state observations, 50 Hz control, domain randomisation on,
the default rig's every imperfection, the board's inner loop at 500 Hz and the
plant at 1 kHz under it) and the single environment (``gymnasium.make``, with
its TimeLimit and checker wrappers), on the Reach task.  The actions come from a
PD law on the observations (so that the balls stay on the plate and every step is
a real step; episodes still end and autoreset every 400 steps); only the
environments' ``step`` calls are timed, by the process's CPU clock (the figure
per second of one core, also on a machine whose other cores' work preempts this
one) and by the wall clock.  Beside them, the peers' published figures as the
issue quotes them.

Run: ``python bench/gym_speed.py``.  Needs gymnasium (the test or ``rl`` extra).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402
from _table import pin_one_core, print_table  # noqa: E402

REPEATS = 5
N_ENVS = 1000
TARGET = 100_000.0  # env steps/s, 1,000 envs, one core (issue 15)
PEER = 12_000.0  # the fastest peer: about 200x real time at 60 Hz control (issue 15)


def _pd(obs: np.ndarray) -> np.ndarray:
    """Normalised tilt actions from a PD law on the observation (alpha on y, beta on x)."""
    a = np.empty(obs.shape[:-1] + (2,), np.float32)
    a[..., 0] = 1.0 * obs[..., 1] + 3.0 * obs[..., 3]
    a[..., 1] = -1.0 * obs[..., 0] - 3.0 * obs[..., 2]
    return np.clip(a, -1.0, 1.0)


def _vector(steps: int) -> tuple[list[float], list[float]]:
    from ballplate.gym.vector import BallPlateVectorEnv

    env = BallPlateVectorEnv(N_ENVS, task="reach")
    obs, _ = env.reset(seed=0)
    env.step(_pd(obs))  # compiled and warm
    cpu, wall = [], []
    for _ in range(REPEATS):
        spent_cpu = spent_wall = 0.0
        for _ in range(steps):
            act = _pd(obs)
            c0, t0 = time.process_time(), time.perf_counter()
            obs, *_ = env.step(act)
            spent_cpu += time.process_time() - c0
            spent_wall += time.perf_counter() - t0
        cpu.append(N_ENVS * steps / spent_cpu)
        wall.append(N_ENVS * steps / spent_wall)
    return cpu, wall


def _single(steps: int) -> tuple[list[float], list[float]]:
    import gymnasium

    import ballplate.gym  # noqa: F401  (registers the environments)

    env = gymnasium.make("ballplate/Reach-v0")
    obs, _ = env.reset(seed=0)
    cpu, wall = [], []
    for _ in range(REPEATS):
        spent_cpu = spent_wall = 0.0
        for _ in range(steps):
            act = _pd(obs)
            c0, t0 = time.process_time(), time.perf_counter()
            obs, _, term, trunc, _ = env.step(act)
            if term or trunc:
                obs, _ = env.reset()
            spent_cpu += time.process_time() - c0
            spent_wall += time.perf_counter() - t0
        cpu.append(steps / spent_cpu)
        wall.append(steps / spent_wall)
    return cpu, wall


def main() -> None:
    pin_one_core()
    vec, vec_wall = (float(np.median(r)) for r in _vector(100))
    one, one_wall = (float(np.median(r)) for r in _single(2000))
    rt = 50.0  # control steps per simulated second
    print_table([
        (f"vector env, {N_ENVS} rigs, state obs, 50 Hz: env steps per CPU s", f"{vec:,.0f}",
         f">= {TARGET:,.0f}", vec >= TARGET),
        ("  the same in simulated seconds per CPU second", f"{vec / rt:,.0f}x", "", None),
        ("  the same per wall-clock second (this machine's load)", f"{vec_wall:,.0f}", "",
         None),
        ("single env (gymnasium.make, wrappers): env steps per CPU s", f"{one:,.0f}",
         "(reference)", None),
        ("  the same in simulated seconds per CPU second", f"{one / rt:,.0f}x", "", None),
        ("  the same per wall-clock second (this machine's load)", f"{one_wall:,.0f}", "",
         None),
        ("fastest peer (PyBullet env, 60 Hz control), as quoted", f"{PEER:,.0f}",
         "(reference)", None),
        ("  the same in simulated seconds per wall second", "about 200x", "", None),
    ])


if __name__ == "__main__":
    main()
