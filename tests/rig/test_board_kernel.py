"""The compiled board (``ballplate.rig.board_kernel``) gives the Python board's run, bit for bit.

The reference is :meth:`SimulatedBoard.step` (``SimulatedBoard.compiled = False``):
the firmware in Python, one inner period at a time.  The same closed loop, same
seed, runs once on each path, over imperfection settings, command delays, frame
rates, latency jitter and faults (a push, a stalled motor, a cut cable that trips
the watchdog); every logged column, the plant state and the firmware state must be
equal.  Where the kernel does not cover a feature the board must step in Python.
"""

from __future__ import annotations

import numpy as np
import pytest

from ballplate.control.estimate import BallEstimator
from ballplate.control.pid import PID
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.loop import Loop, TruthLocator
from ballplate.model.params import RigParams
from ballplate.model.sim import Plant
from ballplate.rig.firmware import Firmware
from ballplate.rig.simulated import SimulatedBoard, SimulatedRig

P = RigParams()
CASES = {
    "default": (P, None),
    "ideal": (P.ideal(), None),
    "delay_gain_deadzone": (P.with_values({"imperfections.command_delay": 0.005,
                                           "imperfections.motor_gain_error": [0.1, -0.05],
                                           "imperfections.motor_dead_zone": 0.4,
                                           "imperfections.backlash": 0.004}), None),
    "no_quantisation_30fps_jitter": (P.with_values({"imperfections.encoder_quantisation": False,
                                                    "camera.fps": 30.0,
                                                    "camera.latency_jitter": 0.004}), None),
    "faults": (P, ["push:vx=300,vy=-200@0.4", "stall:motor=1@0.7+0.2",
                   "serial-loss@1.0+0.5"]),
}


def _run(params, faults, compiled, monkeypatch, duration=2.0):
    monkeypatch.setattr(SimulatedBoard, "compiled", compiled)
    rig = SimulatedRig(params, seed=5, render=False, ball_pos=(0.01, -0.02))
    if faults:
        rig.inject_faults(faults)
    loop = Loop(rig, rig, make_controller("default", params), TruthLocator(seed=5), params,
                estimator=BallEstimator(params))
    return loop.run(Step((0.0, 0.0), (0.05, 0.05), 0.3), duration), rig


def _firmware_state(fw):
    return (fw._ref, fw._target, fw._crank_ref, fw.ticks, fw.volts, fw.reading,
            fw.watchdog_trips, [(p.integral, p.dterm, p.u, p._y_prev, p._fresh)
                                for p in fw.pids])


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_board_is_the_python_board_bit_for_bit(case, monkeypatch):
    params, faults = CASES[case]
    ref, rig_ref = _run(params, faults, False, monkeypatch)
    out, rig = _run(params, faults, True, monkeypatch)
    assert len(out) == len(ref) > 50
    for name in ref.names:
        assert np.array_equal(out[name], ref[name], equal_nan=True), name
    assert np.array_equal(rig.plant.state, rig_ref.plant.state)
    assert rig.board.tick == rig_ref.board.tick and rig.plant.t == rig_ref.plant.t
    assert _firmware_state(rig.firmware) == _firmware_state(rig_ref.firmware)
    if case == "faults":  # the cut cable tripped the watchdog on both paths
        assert rig.firmware.watchdog_trips == rig_ref.firmware.watchdog_trips >= 1
        assert out.meta["alarms"] == ref.meta["alarms"]


def test_the_kernel_runs_the_quiet_periods_and_python_the_rest(monkeypatch):
    calls = []
    step = SimulatedBoard.step
    monkeypatch.setattr(SimulatedBoard, "step", lambda self: (calls.append(self.tick),
                                                             step(self))[1])
    rig = SimulatedRig(P, seed=1, render=False)
    for _ in range(20):
        rig.read()
        rig.command_tilt(np.array([0.01, -0.02]))
    assert calls == []  # nothing here that the kernel does not cover
    assert rig.frames.newest(rig.board.tick) == 19
    # a fault that changes the volts: its periods in Python, the others compiled
    rig = SimulatedRig(P, seed=1, render=False)
    rig.inject_faults(["stall:motor=2@0.1+0.05"])
    for _ in range(20):
        rig.read()
    n_inner = round(0.05 / P.inner_dt)
    assert n_inner <= len(calls) <= n_inner + 2


def test_features_the_kernel_does_not_cover_fall_back_to_python():
    plant = Plant(P, seed=0)
    fw = Firmware(P)
    board = SimulatedBoard(P, plant, fw)
    assert board.fast_periods(board.tick + 10 * board.steps_per_inner) == 10
    fw.motor(1.0, -1.0)  # open-loop volts
    assert board.fast_periods(board.tick + 100) == 0
    fw.level()
    assert board.fast_periods(board.tick + 100) > 0
    board.compiled = False  # the reference path on demand
    assert board.fast_periods(board.tick + 100) == 0
    board.compiled = True
    # a PID the kernel does not implement (output rate limit)
    pa = fw.pids[0]
    fw.pids[0] = PID(pa.gains, pa.dt, pa.u_min, pa.u_max, rate_max=100.0)
    assert board.fast_periods(board.tick + 100) == 0
    fw.pids[0] = pa
    # an armed watchdog: the kernel stops before the tick it trips at
    fw.hello(0.1, 1.0, 0.02)  # 20 ms (float32: a hair under 10 inner periods)
    n = board.fast_periods(board.tick + 1000)
    assert 0 < n < 1000 // board.steps_per_inner
    board._run_compiled(n, False)
    assert fw.watchdog_trips == 0 and board.fast_periods(board.tick + 1000) == 0
    board.step()  # the tick it trips at, in Python
    assert fw.watchdog_trips == 1 and board.fast_periods(board.tick + 1000) > 0


def test_watchdog_trip_and_motor_mode_same_as_python():
    boards = []
    for compiled in (False, True):
        plant = Plant(P, seed=2, ball_pos=(0.01, 0.0))
        board = SimulatedBoard(P, plant, Firmware(P))
        board.compiled = compiled
        board.firmware.hello(0.1, 1.0, 0.05)
        board.firmware.tilt(0.03, -0.02)
        board.run_to(board.tick + 200)  # trips after 50 ms, levels
        board.firmware.motor(0.5, -0.5)
        board.run_to(board.tick + 40)  # motor mode: Python
        board.firmware.hello(0.1, 1.0, 0.5)
        board.firmware.tilt(-0.01, 0.02)
        board.run_to(board.tick + 300)
        boards.append(board)
    a, b = boards
    assert np.array_equal(a.plant.state, b.plant.state)
    assert _firmware_state(a.firmware) == _firmware_state(b.firmware)
    assert a.firmware.watchdog_trips == 1


@pytest.mark.parametrize("case", ["default", "no_quantisation_30fps_jitter"])
def test_the_kernel_s_readings_are_the_plant_s_and_the_firmware_s(case, monkeypatch):
    """Each capture's truth (the plant's readings of the state copied out) and the encoder
    tilt the firmware reports come out of the kernel call: the same values, bit for bit,
    as the Python board's snapshots and the firmware's own linkage of its reading."""
    params = CASES[case][0]
    frames = []
    for compiled in (False, True):
        monkeypatch.setattr(SimulatedBoard, "compiled", compiled)
        rig = SimulatedRig(params, seed=3, render=False, ball_pos=(0.02, -0.01))
        seen = []
        for k in range(30):
            rig.command_tilt(np.array([0.02 * np.sin(0.3 * k), -0.015]))
            frame = rig.read()
            fw = rig.firmware
            if compiled:  # the kernel handed the firmware its encoder tilt
                assert fw._tilt_read is not None
                assert fw._tilt_read == fw._linkage_tilt()
            seen.append((frame.t_capture, frame.truth, rig.measured_tilt()))
        frames.append(seen)
    for (t_a, a, m_a), (t_b, b, m_b) in zip(*frames, strict=True):
        assert t_a == t_b and np.array_equal(m_a, m_b)
        assert a.keys() == b.keys()
        for key in a:
            assert np.array_equal(a[key], b[key]), key
