"""The simulator's hidden imperfections: latency jitter, per-axis amplifier gain, command delay.

Each is checked against an independent reference: the jitter's statistics and the
camera queue's order, an exact equivalence of the gain with a scaled voltage, and
an exact time shift of the whole run for the command delay.
"""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.model import dynamics as dyn
from ballplate.model.params import RigParams
from ballplate.model.sim import Plant
from ballplate.rig.simulated import FrameClock, SimulatedRig


def _latencies(params: RigParams, seed: int, n: int = 2000) -> np.ndarray:
    clock = FrameClock(params, seed=seed)
    cap = np.array([clock.capture_tick(k) for k in range(n)])
    dlv = np.array([clock.delivery_tick(k) for k in range(n)])
    return cap, dlv


def test_no_jitter_keeps_the_fixed_schedule():
    p = RigParams()
    cap, dlv = _latencies(p, seed=3, n=200)
    assert np.all(dlv - cap == 30)  # 30 ms at 1 kHz, every frame


def test_jitter_statistics_order_and_seed():
    p = RigParams().with_values({"camera.latency_jitter": 0.004})
    cap, dlv = _latencies(p, seed=1)
    lat = (dlv - cap) * p.physics_dt
    # delivery rounds up to the 2 ms inner tick: + 1 ms on average, + (2 ms)^2 / 12 variance
    assert np.mean(lat) == pytest.approx(0.031, abs=0.0005)
    assert np.std(lat) == pytest.approx(np.hypot(0.004, 0.002 / np.sqrt(12)), rel=0.1)
    assert np.all(np.diff(dlv) >= 0)      # first in, first out
    assert np.all(dlv >= cap)             # never before the capture
    assert np.max(lat) <= 0.030 + 3 * 0.004 + 0.002 + 1e-9   # truncated at 3 sigma
    again = _latencies(p, seed=1)[1]
    other = _latencies(p, seed=2)[1]
    assert np.array_equal(dlv, again) and not np.array_equal(dlv, other)


def test_newest_frame_agrees_with_the_jittered_schedule():
    p = RigParams().with_values({"camera.latency_jitter": 0.006})
    clock = FrameClock(p, seed=0)
    dlv = [clock.delivery_tick(k) for k in range(300)]
    for tick in range(0, 5000, 7):
        k = clock.newest(tick)
        assert k == sum(1 for d in dlv if d <= tick) - 1


def test_rig_frames_carry_the_jittered_latency():
    p = RigParams().with_values({"camera.latency_jitter": 0.003})
    rig = SimulatedRig(p, seed=4, render=False)
    lat = np.array([f.t_delivery - f.t_capture for f in (rig.read() for _ in range(300))])
    assert np.std(lat) > 0.002 and np.all(lat >= 0.0)


def test_motor_gain_error_is_the_commanded_voltage_scaled():
    ideal = RigParams().ideal()
    gain = ideal.with_values({"imperfections.motor_gain_error": [0.1, -0.05]})
    a = Plant(gain)
    b = Plant(ideal)
    for _ in range(50):
        a.step((2.0, -3.0), 1)
        b.step((2.2, -2.85), 1)
    assert np.allclose(a.crank_angle(), b.crank_angle(), rtol=0, atol=1e-12)
    # the torque model agrees, and saturation comes after the gain
    tau = dyn.motor_torque(gain, np.array([2.0, -3.0]), np.zeros(2))
    assert np.allclose(tau, dyn.motor_torque(ideal, np.array([2.2, -2.85]), np.zeros(2)))
    sat = dyn.motor_torque(gain, np.array([50.0, 50.0]), np.zeros(2))
    assert sat[0] == pytest.approx(sat[1])


def test_command_delay_shifts_the_run():
    ideal = RigParams().ideal()
    delayed = ideal.with_values({"imperfections.command_delay": 0.010})
    runs = []
    for p in (ideal, delayed):
        rig = SimulatedRig(p, seed=0, render=False)
        tilt = []
        rig.command_tilt((0.01, -0.02))
        for _ in range(200):
            rig.board.step()
            tilt.append(rig.measured_tilt().copy())
        runs.append(np.array(tilt))
    shift = 10 // 2  # 10 ms in 2 ms inner periods
    assert np.max(np.abs(runs[1][:shift])) < 1e-12   # nothing yet: the command is on its way
    assert np.allclose(runs[1][shift:], runs[0][:-shift], rtol=0, atol=1e-9)
    assert np.max(np.abs(runs[0][-1] - (0.01, -0.02))) < 1e-3


def test_level_drops_commands_still_on_their_way():
    p = RigParams().ideal().with_values({"imperfections.command_delay": 0.010})
    rig = SimulatedRig(p, seed=0, render=False)
    rig.command_tilt((0.02, 0.02))
    rig.level()
    for _ in range(100):
        rig.board.step()
    assert np.max(np.abs(rig.measured_tilt())) < 1e-3
