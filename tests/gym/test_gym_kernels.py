"""The environments' numba inner loop against the board firmware driving the plant.

The reference is the Python path of the simulated rig: :class:`Firmware` (TILT,
then one ``tick`` per inner period on the encoder reading) and :class:`Plant`,
stepped by :class:`SimulatedBoard`.  The kernel must follow it: same crank angles,
same ball, over a sequence of tilt commands.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium")  # ballplate.gym needs it (the test and rl extras)

from ballplate.gym import kernels as K  # noqa: E402
from ballplate.gym.core import EnvConfig, Rigs  # noqa: E402
from ballplate.model.params import RigParams  # noqa: E402
from ballplate.model.sim import Plant  # noqa: E402
from ballplate.rig.firmware import Firmware  # noqa: E402
from ballplate.rig.simulated import SimulatedBoard  # noqa: E402


@pytest.mark.parametrize("ideal", [False, True], ids=["imperfect", "ideal"])
def test_inner_loop_kernel_follows_the_firmware_on_the_plant(ideal):
    params = RigParams().ideal() if ideal else RigParams()
    plant = Plant(params, seed=3, ball_pos=(0.02, -0.03))
    board = SimulatedBoard(params, plant, Firmware(params))
    rigs = Rigs(params, 1, EnvConfig(randomize=None))
    rigs.reset(0, np.random.default_rng(0))
    rigs.s[0] = plant.state
    rng = np.random.default_rng(1)
    ipc = int(rigs.cfg[K.C_IPC])
    worst_crank = worst_ball = 0.0
    for _ in range(100):  # 2 s of commands, one per control period
        a = rng.uniform(-0.4, 0.4, 2)
        board.firmware.tilt(*(a * 0.1))
        for _ in range(ipc):
            board.step()
        K.control_step(rigs.p[0], rigs.tab, rigs.s[0], rigs.fw[0], rigs.gains, rigs.cfg,
                       rigs.hist[0], rigs.obsm[0], a[0], a[1])
        worst_crank = max(worst_crank, np.abs(rigs.s[0, K.S_TC:K.S_TC + 2]
                                              - plant.crank_angle()).max())
        worst_ball = max(worst_ball, np.abs(rigs.s[0, 0:2] - plant.ball_position()).max())
    # the board keeps its references in float32 (1e-9 rad apart from the kernel's float64)
    assert worst_crank < 1e-6 and worst_ball < 1e-6, (worst_crank, worst_ball)
    assert np.abs(plant.crank_angle()).max() > 0.01  # the commands moved the plate


def test_observation_is_the_delayed_state_predicted_over_the_latency():
    params = RigParams()
    rigs = Rigs(params, 1, EnvConfig(randomize=None, position_noise=0.0, velocity_noise=0.0))
    rigs.reset(0, np.random.default_rng(0), start=(0.0, 0.0), target=(0.0, 0.0))
    lat = int(rigs.obsm[0, K.O_LAT])
    assert lat * params.inner_dt == pytest.approx(params.camera.latency)
    states = []
    for _ in range(10):
        rigs.step(np.array([[0.3, -0.2]]))
        h = int(rigs.obsm[0, K.O_HEAD])
        states.append(rigs.hist[0, (h - lat) % K.HIST_LEN].copy())
    obs = rigs.observe(0)
    x, y, vx, vy = states[-1]
    lat_s = lat * params.inner_dt
    assert obs[0] * 0.1 == pytest.approx(x + vx * lat_s, abs=1e-9)
    assert obs[1] * 0.1 == pytest.approx(y + vy * lat_s, abs=1e-9)
    assert obs[2] * 0.5 == pytest.approx(vx, abs=1e-9)
    # the history ring holds the state of each inner period: its newest is the present
    h = int(rigs.obsm[0, K.O_HEAD])
    assert np.array_equal(rigs.hist[0, h], rigs.s[0, 0:4])
