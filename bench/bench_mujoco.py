"""The MuJoCo anchor (issue 13): a comparable sphere on a tilting plate, stepped from Python.

The model: a 300 mm square plate on two hinges (about X, then Y) driven by
position servos, a 12.7 mm steel ball (free joint) rolling on it under
gravity, 1 kHz, RK4 (as our plant).  Two figures, the same two as ours in
``bench/bench_speed.py``:

* one rollout read every millisecond: per step, the ball position and
  velocity and the two plate angles are read, the two servo commands set
  (a PD law keeps the ball on the plate; its cost is left out, as ours), then
  one ``mj_step``;
* a batch of 1000 rollouts: ``mujoco.rollout.rollout`` (C++, open-loop
  controls), one thread.

Both return None when ``mujoco`` is not installed (``pip install .[bench]``).
Run: ``python bench/bench_mujoco.py``.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np
from _table import pin_one_core, print_table

XML = """
<mujoco model="ball on a tilting plate">
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="gimbal">
      <joint name="alpha" type="hinge" axis="1 0 0" range="-0.21 0.21" damping="0.05"/>
      <geom type="sphere" size="0.005" mass="0.05" contype="0" conaffinity="0"/>
      <body name="plate">
        <joint name="beta" type="hinge" axis="0 1 0" range="-0.21 0.21" damping="0.05"/>
        <geom name="plate" type="box" size="0.15 0.15 0.005" mass="1.2" friction="1 0.005 0.0001"/>
      </body>
    </body>
    <body name="ball" pos="0.04 -0.03 0.0177">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.0127" mass="0.0674" friction="1 0.005 0.0001"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="alpha" kp="40" kv="1"/>
    <position joint="beta" kp="40" kv="1"/>
  </actuator>
</mujoco>
"""
"""Plate 1.2 kg, ball 67.4 g, r = 12.7 mm: ``RigParams()``'s; the servos stand for our
motors and inner loop (assumption: stiff enough to follow a 50 fps outer law)."""


def _model():
    import mujoco

    return mujoco, mujoco.MjModel.from_xml_string(XML)


def _pd(pos, vel, tilt):  # noqa: ARG001 (the same readings as ours)
    """Plate-angle commands that keep the ball near the centre (eq. 4's sign convention)."""
    return (0.5 * pos[1] + 0.6 * vel[1], -0.5 * pos[0] - 0.6 * vel[0])


def single(seconds: float = 5.0, integrator: str = "EULER") -> tuple[float, float] | None:
    """(sim s per wall s of the MuJoCo calls, sim s per CPU s of the whole loop, the PD law
    included) of one rollout read and stepped every 1 ms; ``integrator`` "EULER" (MuJoCo's
    default, semi-implicit) or "RK4"."""
    try:
        mujoco, model = _model()
    except ImportError:
        return None
    model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator}")
    data = mujoco.MjData(model)
    n = int(round(seconds / model.opt.timestep))
    qpos, qvel, ctrl = data.qpos, data.qvel, data.ctrl
    clock = time.perf_counter
    t_mj = 0.0
    c0 = time.process_time()
    for _ in range(n):
        w0 = clock()
        pos = qpos[2:4].copy()  # ball x, y (the free joint's position)
        vel = qvel[2:4].copy()
        tilt = qpos[0:2].copy()  # plate alpha, beta
        w1 = clock()
        ctrl[:] = _pd(pos, vel, tilt)
        w2 = clock()
        mujoco.mj_step(model, data)
        t_mj += (w1 - w0) + (clock() - w2)
    cpu = time.process_time() - c0
    if abs(data.qpos[2]) > 0.15 or abs(data.qpos[3]) > 0.15:
        raise RuntimeError("the MuJoCo ball left the plate")
    return data.time / t_mj, data.time / cpu


def batch(n: int = 1000, seconds: float = 1.0,
          integrator: str = "EULER") -> tuple[float, float] | None:
    """(total sim s per wall s, per CPU s) of ``n`` rollouts by ``mujoco.rollout``, 1 thread."""
    try:
        mujoco, model = _model()
        from mujoco import rollout
    except ImportError:
        return None
    model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator}")
    data = mujoco.MjData(model)
    steps = int(round(seconds / model.opt.timestep))
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    rng = np.random.default_rng(0)
    states = np.tile(state0, (n, 1))
    # the ball's x, y in the state (after time): qpos starts at index 1
    states[:, 1 + 2:1 + 4] = rng.uniform(-0.05, 0.05, (n, 2))
    ctrl = np.tile(np.array([0.01, -0.01]), (n, steps, 1))
    rollout.rollout(model, data, states[:2], ctrl[:2, :10])  # warm-up
    w0, c0 = time.perf_counter(), time.process_time()
    rollout.rollout(model, data, states, ctrl)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return n * seconds / wall, n * seconds / cpu


def main() -> None:
    pin_one_core()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if single(0.2) is None:
        print("mujoco: not installed (pip install '.[bench]')")
        return
    import mujoco

    rows = []
    for integ in ("EULER", "RK4"):
        runs = [single(integrator=integ) for _ in range(3)]
        rows.append((f"MuJoCo ({integ}), one rollout, read + mj_step every 1 ms: "
                     "sim s / wall s (per CPU s)",
                     f"{statistics.median(r[0] for r in runs):.0f} "
                     f"({statistics.median(r[1] for r in runs):.0f})", "-", None))
    for integ in ("EULER", "RK4"):
        runs = [batch(integrator=integ) for _ in range(3)]
        rows.append((f"MuJoCo ({integ}), 1000 rollouts by mujoco.rollout, 1 thread: "
                     "total sim s / wall s (per CPU s)",
                     f"{statistics.median(r[0] for r in runs):.0f} "
                     f"({statistics.median(r[1] for r in runs):.0f})", "-", None))
    print(f"(mujoco {mujoco.__version__}; median of 3; load average "
          f"{os.getloadavg()[0]:.2f})")
    print_table(rows)


if __name__ == "__main__":
    main()
