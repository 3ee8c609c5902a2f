"""Benchmark of the simulated plant (issue 2): simulated seconds per wall-clock second.

Full nonlinear plant + motors (default rig, every imperfection on) at 1 kHz,
RK4, one core.  A simple stabilising PD law (numpy, outside the plant) keeps the
ball on the plate so that every step is a real step.  The figures time the
plant's calls (``step`` and the readings the controller needs); the PD law's
own numpy cost is left out of them and shown on its own row.

Run: ``python bench/bench_plant.py`` (or ``make bench``).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from ballplate import RigParams  # noqa: E402
from ballplate.model.sim import BatchPlant, Plant  # noqa: E402

REPEATS = 5


def _pd(pos, vel, tilt, rate):
    """Volts from a cascaded PD: ball -> tilt reference -> motor voltage (axes as eq. 4)."""
    beta_ref = -0.5 * pos[..., 0] - 0.6 * vel[..., 0]
    alpha_ref = 0.5 * pos[..., 1] + 0.6 * vel[..., 1]
    ref = np.stack([alpha_ref, beta_ref], -1)
    return np.clip(50.0 * (ref - tilt) - 2.0 * rate, -10.0, 10.0)


def _single(params: RigParams, seconds: float, steps_per_call: int) -> tuple[float, float]:
    """(sim s per wall s of the plant's calls, wall s of the PD law per sim s)."""
    plant = Plant(params, seed=1, ball_pos=(0.04, -0.03))
    calls = int(round(seconds * params.rates.physics_hz / steps_per_call))
    clock = time.perf_counter
    t_plant = t_law = 0.0
    for _ in range(calls):
        t0 = clock()
        readings = (plant.ball_position(), plant.ball_velocity(), plant.measured_tilt(),
                    plant.tilt_rate())
        t1 = clock()
        v = _pd(*readings)
        t2 = clock()
        plant.step(v, steps_per_call)
        t3 = clock()
        t_plant += (t1 - t0) + (t3 - t2)
        t_law += t2 - t1
    if plant.status != "ok":
        raise RuntimeError(f"benchmark rollout ended early: {plant.status}")
    return plant.t / t_plant, t_law / plant.t


def _batch(params: RigParams, n: int, seconds: float, steps_per_call: int) -> float:
    rng = np.random.default_rng(0)
    batch = BatchPlant(params, n, seed=0, ball_pos=rng.uniform(-0.05, 0.05, (n, 2)))
    calls = int(round(seconds * params.rates.physics_hz / steps_per_call))
    t_plant = 0.0
    for _ in range(calls):
        v = _pd(batch.ball_position(), batch.ball_velocity(), batch.measured_tilt(),
                batch.tilt_rate())
        t0 = time.perf_counter()
        batch.step(v, steps_per_call)
        t_plant += time.perf_counter() - t0
    if any(s != "ok" for s in batch.status):
        raise RuntimeError("a benchmark rollout ended early")
    return float(np.sum(batch.t)) / t_plant


def _chunk(params: RigParams) -> float:
    """Big steps: the kernel's own speed (ball kept on with a large plate; same cost per step)."""
    from dataclasses import replace

    wide = params.replace(plate=replace(params.plate, half_width=10.0))
    plant = Plant(wide, seed=1)
    t0 = time.perf_counter()
    for k in range(10):
        plant.step([0.3 * (-1) ** k, -0.2 * (-1) ** k], 1000)
    wall = time.perf_counter() - t0
    if plant.status != "ok":
        raise RuntimeError(f"benchmark rollout ended early: {plant.status}")
    return plant.t / wall


def main() -> None:
    params = RigParams()
    t0 = time.perf_counter()
    _single(params, 0.1, 2)  # JIT warm-up (compile, or load from numba's cache)
    _batch(params, 4, 0.1, 10)
    warm = time.perf_counter() - t0
    inner = [_single(params, 10.0, 2) for _ in range(REPEATS)]
    rows = [
        ("one rollout, 1 kHz, step(v, 2) + readings at 500 Hz, sim s / wall s",
         [r[0] for r in inner], ">= 200"),
        ("one rollout, 1 kHz, step(v, 1000) (1 s per call), sim s / wall s",
         [_chunk(params) for _ in range(REPEATS)], ">= 200"),
        ("batch of 1000 rollouts, step(v, 10), total sim s / wall s",
         [_batch(params, 1000, 2.0, 10) for _ in range(REPEATS)], ">= 5000"),
        ("(for scale) the numpy PD law at 500 Hz, wall ms per sim s",
         [1e3 * r[1] for r in inner], "-"),
    ]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"(JIT warm-up {warm:.1f} s; full nonlinear plant + motors, default rig with its "
          f"imperfections, 1 kHz RK4, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, "
          f"median of {REPEATS}; load average {load:.1f})")
    width = max(len(r[0]) for r in rows)
    print(f"{'what was measured':<{width}} | figure (median) | target")
    print(f"{'-' * width}-|-----------------|-------")
    for name, values, target in rows:
        print(f"{name:<{width}} | {np.median(values):15.0f} | {target}")


if __name__ == "__main__":
    main()
