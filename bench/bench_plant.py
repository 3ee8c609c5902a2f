"""Benchmark of the simulated plant (issue 2): simulated seconds per wall-clock second.

Full nonlinear plant + motors (default rig, every imperfection on) at 1 kHz,
RK4, one core.  A simple stabilising PD law (numpy, outside the plant) keeps the
ball on the plate so that every step is a real step; its cost is included.

Run: ``python bench/bench_plant.py`` (or ``make bench``).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from ballplate import RigParams  # noqa: E402
from ballplate.sim import BatchPlant, Plant  # noqa: E402

REPEATS = 5


def _pd(pos, vel, tilt, rate):
    """Volts from a cascaded PD: ball -> tilt reference -> motor voltage (axes as eq. 4)."""
    beta_ref = -0.5 * pos[..., 0] - 0.6 * vel[..., 0]
    alpha_ref = 0.5 * pos[..., 1] + 0.6 * vel[..., 1]
    ref = np.stack([alpha_ref, beta_ref], -1)
    return np.clip(50.0 * (ref - tilt) - 2.0 * rate, -10.0, 10.0)


def _single(params: RigParams, seconds: float, steps_per_call: int) -> float:
    plant = Plant(params, seed=1, ball_pos=(0.04, -0.03))
    calls = int(round(seconds * params.rates.physics_hz / steps_per_call))
    t0 = time.perf_counter()
    for _ in range(calls):
        v = _pd(plant.ball_position(), plant.ball_velocity(), plant.measured_tilt(),
                plant.tilt_rate())
        plant.step(v, steps_per_call)
    wall = time.perf_counter() - t0
    if plant.status != "ok":
        raise RuntimeError(f"benchmark rollout ended early: {plant.status}")
    return plant.t / wall


def _batch(params: RigParams, n: int, seconds: float, steps_per_call: int) -> float:
    rng = np.random.default_rng(0)
    batch = BatchPlant(params, n, seed=0, ball_pos=rng.uniform(-0.05, 0.05, (n, 2)))
    calls = int(round(seconds * params.rates.physics_hz / steps_per_call))
    t0 = time.perf_counter()
    for _ in range(calls):
        v = _pd(batch.ball_position(), batch.ball_velocity(), batch.measured_tilt(),
                batch.tilt_rate())
        batch.step(v, steps_per_call)
    wall = time.perf_counter() - t0
    if any(s != "ok" for s in batch.status):
        raise RuntimeError("a benchmark rollout ended early")
    return float(np.sum(batch.t)) / wall


def main() -> None:
    params = RigParams()
    t0 = time.perf_counter()
    _single(params, 0.1, 2)  # JIT warm-up (compile, or load from numba's cache)
    _batch(params, 4, 0.1, 10)
    warm = time.perf_counter() - t0
    rows = [
        ("one rollout, step(v, 2) at 500 Hz (inner-loop use), sim s / wall s",
         [_single(params, 10.0, 2) for _ in range(REPEATS)], ">= 200"),
        ("one rollout, step(v, 10) at 100 Hz, sim s / wall s",
         [_single(params, 10.0, 10) for _ in range(REPEATS)], ">= 200"),
        ("batch of 1000 rollouts, step(v, 10), total sim s / wall s",
         [_batch(params, 1000, 2.0, 10) for _ in range(REPEATS)], ">= 5000"),
    ]
    print(f"(JIT warm-up {warm:.1f} s; full nonlinear plant + motors, 1 kHz RK4, "
          f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, median of {REPEATS})")
    width = max(len(r[0]) for r in rows)
    print(f"{'what was measured':<{width}} | figure (median) | target")
    print(f"{'-' * width}-|-----------------|-------")
    for name, values, target in rows:
        print(f"{name:<{width}} | {np.median(values):15.0f} | {target}")


if __name__ == "__main__":
    main()
