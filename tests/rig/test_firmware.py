"""The board firmware: one implementation, the same run through both paths, and its parts alone.

The identity test runs the same closed loop (default controller, camera rendered and
detected, same seed and reference) through the two paths:

* Loop + SimulatedRig (the firmware called directly);
* Loop + SerialBoard (pyserial over the emulator's pty, lock-step clock) + EmulatedCamera
  (the firmware behind the protocol).

Every column of the per-frame log must be identical, bit for bit.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import numpy as np
import pytest

from ballplate.control.design import design_inner_pid
from ballplate.control.estimate import BallEstimator
from ballplate.control.pid import PIDGains
from ballplate.control.reference import Step
from ballplate.control.registry import make_controller
from ballplate.loop import LOOP_COLUMNS, Loop, VisionLocator
from ballplate.model.dynamics import crank_from_tilt, tilt_from_crank
from ballplate.model.params import RigParams
from ballplate.rig.firmware import BoardLimits, Firmware, f32

P = RigParams()


# ---- the same seed gives the same log through both paths ---------------------------------------
def _run_both(params: RigParams, seed: int, start, target, duration: float):
    from ballplate.rig.emulator import BoardEmulator, EmulatedCamera
    from ballplate.rig.serial_board import SerialBoard
    from ballplate.rig.simulated import SimulatedRig
    from ballplate.vision.camera import Camera

    camera = Camera.from_params(params)
    ref = Step(start, target, 1.0)

    def run(source, actuator):
        loop = Loop(source, actuator, make_controller("default", params),
                    VisionLocator(camera, params), params, estimator=BallEstimator(params))
        return loop.run(ref, duration)

    rig = SimulatedRig(params, seed=seed, ball_pos=start)
    direct = run(rig, rig)
    with BoardEmulator(params, clock="lockstep", seed=seed, ball_pos=start) as em:
        board = SerialBoard(em.port, tilt_max=params.limits.tilt_command_max,
                            tilt_rate_max=params.limits.tilt_rate_max, watchdog=0.3,
                            clock=lambda: em.t)
        serial = run(EmulatedCamera(em, seed=seed), board)
        exchanges = board.stats()["exchanges"]
        board.close()
    return direct, serial, exchanges


def _digest(result) -> str:
    h = hashlib.sha256()
    for c in LOOP_COLUMNS:
        h.update(c.encode())
        h.update(np.ascontiguousarray(result[c], dtype=np.float64).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("fps", [50.0, 29.97])
def test_same_seed_same_log_through_the_simulated_rig_and_the_emulator(fps):
    params = P.replace(camera=replace(P.camera, fps=fps))
    direct, serial, exchanges = _run_both(params, seed=3, start=(0.04, -0.03),
                                          target=(-0.02, 0.03), duration=3.0)
    n = len(direct.t)
    assert n == len(serial.t) and n >= int(3.0 * fps)
    assert direct.status == serial.status == "ok"
    assert exchanges >= 2 * n  # a TILT and an encoder poll per frame went over the pty
    for c in LOOP_COLUMNS:  # every column both paths produce: all of them
        np.testing.assert_array_equal(direct[c], serial[c], err_msg=c)
    assert _digest(direct) == _digest(serial)
    # and it is a real run: the ball moved to the target under the camera
    assert np.all(direct["found"][5:] == 1)
    assert np.max(np.abs(direct.xy()[-1] - [-0.02, 0.03])) < 1e-3


# ---- the firmware alone ---------------------------------------------------------------------
def _settled_reading(fw: Firmware, tilt) -> tuple[float, float]:
    """The crank reading at which the encoders see ``tilt`` exactly."""
    c = crank_from_tilt(P, np.asarray(tilt, float))
    return float(c[0]), float(c[1])


def test_clamp_to_the_tilt_limit_in_float32():
    fw = Firmware(P)
    fw.tilt(0.5, -0.01)
    assert fw.target[0] == f32(P.limits.tilt_max) and fw.target[1] == f32(-0.01)
    assert fw.limited
    fw.tilt(0.1, 0.2)
    assert not fw.limited and fw.target.tolist() == [f32(0.1), f32(0.2)]
    assert fw.hello(0.15, 2.0, 0.3) == (f32(0.15), 2.0, f32(0.3))  # the stricter limits
    fw.tilt(-0.3, 0.1)
    assert fw.target.tolist() == [-f32(0.15), f32(0.1)] and fw.limited
    with pytest.raises(ValueError, match="NaN or inf"):
        fw.tilt(math.nan, 0.0)
    assert fw.target.tolist() == [-f32(0.15), f32(0.1)]  # a refused value changes nothing


def test_hello_takes_the_stricter_limits_and_refuses_bad_ones():
    fw = Firmware(P, limits=BoardLimits(tilt_max=0.1, tilt_rate_max=2.5, watchdog_max=1.0))
    assert fw.hello(0.3, 2.0, 5.0) == (f32(0.1), 2.0, 1.0)
    for bad in ((0.0, 1.0, 1.0), (0.1, -1.0, 1.0), (0.1, 1.0, math.inf)):
        with pytest.raises(ValueError, match="> 0"):
            fw.hello(*bad)
    assert (fw.tilt_max, fw.tilt_rate_max, fw.watchdog) == (f32(0.1), 2.0, 1.0)


def test_slew_rate_limit_on_the_tilt_reference():
    fw = Firmware(P)
    fw.hello(0.2, 2.0, 1.0)
    fw.tilt(0.1, -0.005)
    step = 2.0 * P.inner_dt
    refs = []
    for _ in range(60):
        fw.tick((0.0, 0.0))
        fw.heartbeat()
        refs.append(fw.reference)
    refs = np.array(refs)
    d = np.diff(np.vstack([[0.0, 0.0], refs]), axis=0)
    assert np.all(np.abs(d) <= step + 1e-8)  # float32 reference
    np.testing.assert_allclose(refs[:25, 0], step * np.arange(1, 26), rtol=1e-6)
    assert refs[-1].tolist() == [f32(0.1), f32(-0.005)]  # arrived exactly
    assert refs[0, 1] == f32(-0.004) and refs[1, 1] == f32(-0.005)  # 5 mrad: two ticks
    assert fw.ticks == 60 and fw.t == pytest.approx(60 * P.inner_dt)


def test_the_loop_closes_on_the_crank_angle_of_the_reference():
    """At the crank angle of the reference (exact inverse linkage) the PID sees no error."""
    fw = Firmware(P.ideal())
    tilt = np.array([0.15, -0.1])  # large tilts: the linkage is far from d/L here
    fw.tilt(*tilt)
    reading = _settled_reading(fw, [f32(0.15), f32(-0.1)])
    for _ in range(200):
        fw.tick(reading)
    v1 = fw.tick(reading)
    v2 = fw.tick(reading)
    assert v1 == v2  # error zero: the integrator holds, no derivative
    # one count off the reference: the proportional term moves by kp d/L per rad of
    # crank (eq. 1), the derivative's first step is -kd d/L res / (tf + dt); the integral
    # acts from the next sample on
    res = P.encoder.resolution
    v3 = fw.tick((reading[0] + res, reading[1]))
    g, r, dt = fw.gains[0], P.linkage.ratio[0], P.inner_dt
    assert v3[0] - v2[0] == pytest.approx(-g.kp * r * res - g.kd * r * res / (g.tf + dt),
                                          rel=1e-6)
    assert v3[1] == v2[1]


def test_readings_are_float32_through_the_exact_linkage():
    fw = Firmware(P)
    crank = (0.4 + P.encoder.resolution / 3, -0.3)
    fw.sense(crank)
    m = fw.measured_tilt
    exact = tilt_from_crank(P, np.array(crank))
    assert m.tolist() == [f32(exact[0]), f32(exact[1])]
    assert np.all(m.astype(np.float32).astype(float) == m)
    assert fw.counts == (round(crank[0] / P.encoder.resolution),
                         round(crank[1] / P.encoder.resolution))


def test_watchdog_levels_on_its_own_authority_and_latches():
    fw = Firmware(P)
    fw.tilt(0.05, 0.05)
    for _ in range(2000):  # never armed (no HELLO, as in the simulated rig): never trips
        fw.tick((0.0, 0.0))
    assert fw.watchdog_trips == 0 and fw.target.tolist() == [f32(0.05)] * 2
    fw.hello(0.2, 3.0, 0.1)  # 0.1 s = 50 ticks
    fw.tilt(0.05, 0.05)
    for _ in range(51):  # the 51st tick starts after 50 silent ticks: exactly the timeout
        fw.tick((0.0, 0.0))
    assert fw.watchdog_trips == 0  # not longer than the timeout yet
    fw.tick((0.0, 0.0))
    assert fw.watchdog_tripped and fw.watchdog_trips == 1
    assert fw.target.tolist() == [0.0, 0.0]
    refs = []
    for _ in range(30):
        fw.tick((0.0, 0.0))
        refs.append(fw.reference[0])
    assert np.all(np.diff(refs) <= 0) and refs[-1] == 0.0  # slewed back to level
    fw.tilt(0.05, 0.05)  # ignored while latched
    fw.motor(5.0, 5.0)
    assert fw.target.tolist() == [0.0, 0.0] and not fw.motor_mode and fw.watchdog_tripped
    fw.tick((0.0, 0.0))
    assert fw.watchdog_trips == 1  # latched: one trip, not one per tick
    fw.hello(0.2, 3.0, 0.1)  # re-armed
    assert not fw.watchdog_tripped
    fw.tilt(0.05, 0.05)
    assert fw.target.tolist() == [f32(0.05)] * 2
    fw.bye()  # disarmed: silence is no fault now
    for _ in range(200):
        fw.tick((0.0, 0.0))
    assert fw.watchdog_trips == 1 and fw.target.tolist() == [0.0, 0.0]


def test_motor_mode_and_back_to_the_loop():
    fw = Firmware(P)
    vmax = P.motor.voltage_limit
    fw.motor(2 * vmax, -1.5)
    assert fw.motor_mode
    assert fw.tick((0.3, -0.2)) == (vmax, f32(-1.5))  # open loop, clipped, whatever the reading
    reading = (0.3, -0.2)
    fw.level()  # back to the loop: the reference restarts at the measured tilt
    assert not fw.motor_mode and fw.target.tolist() == [0.0, 0.0]
    np.testing.assert_array_equal(fw.reference, fw.measured_tilt)
    refs = []
    for _ in range(40):
        fw.tick(reading)
        refs.append(fw.reference)
    assert np.all(np.abs(np.diff(refs, axis=0)) <= 3.0 * P.inner_dt + 1e-8)  # slews to level
    fw.motor(1.0, 1.0)
    fw.tick(reading)
    here = fw.measured_tilt
    fw.tilt(*here)  # TILT also leaves motor mode; the loop restarts bumplessly from 0 V
    assert not fw.motor_mode and fw.target.tolist() == here.tolist()
    v = fw.tick(reading)
    assert abs(v[0]) < 1e-3 and abs(v[1]) < 1e-3
    with pytest.raises(ValueError):
        fw.motor(math.inf, 0.0)


def test_watchdog_trip_leaves_motor_mode():
    fw = Firmware(P)
    fw.hello(0.2, 3.0, 0.02)
    fw.motor(3.0, 0.0)
    for _ in range(12):
        v = fw.tick((0.1, 0.0))
    assert fw.watchdog_tripped and not fw.motor_mode and v != (3.0, 0.0)


def test_gain_change_is_bumpless():
    """Steady state (reading at the reference): new gains do not move the volts.

    Without bumpless transfer the output would jump by
    r_c (kp1 (b1 - 1) - kp0 (b0 - 1)) with r_c the crank reference and kp the crank gains.
    """
    fw = Firmware(P)
    fw.tilt(0.03, 0.0)
    reading = _settled_reading(fw, [f32(0.03), 0.0])
    for _ in range(300):
        u0 = fw.tick(reading)
    assert fw.tick(reading) == u0  # settled
    g0 = fw.gains[0]
    g1 = PIDGains(kp=3.0 * g0.kp, ki=g0.ki, kd=g0.kd, tf=g0.tf, b=0.2)
    r = P.linkage.ratio[0]
    naive = reading[0] * (g1.kp * r * (g1.b - 1.0) - g0.kp * r * (g0.b - 1.0))
    assert abs(naive) > 1.0  # volts: a bump worth avoiding
    fw.set_gains(g1, fw.gains[1])
    u1 = fw.tick(reading)
    assert u1[0] == pytest.approx(u0[0], abs=1e-9) and u1[1] == u0[1]
    assert fw.gains[0] == PIDGains(*(f32(v) for v in (g1.kp, g1.ki, g1.kd, g1.tf, g1.b)))
    for bad in (PIDGains(kp=-1.0), PIDGains(kp=1.0, ki=math.nan), PIDGains(kp=1.0, tf=math.inf)):
        with pytest.raises(ValueError, match="gains"):
            fw.set_gains(bad, fw.gains[1])
    assert fw.gains[0].kp == f32(g1.kp)  # a refused change changes nothing


def test_design_gains_are_stored_in_float32():
    fw = Firmware(P)
    design = design_inner_pid(P).gains
    for g, d in zip(fw.gains, design, strict=True):
        assert g.kp == f32(d.kp) and g.b == f32(d.b) and g.kp == pytest.approx(d.kp, rel=1e-7)


def test_f32_is_numpys_float32_bit_for_bit():
    """``f32`` (``struct`` within float32's range, numpy beyond) gives numpy's nearest
    float32 for normal, subnormal, huge, tiny, signed-zero, infinite and NaN inputs, the
    halfway cases and the edge of the range included."""
    rng = np.random.default_rng(1)
    fmax = float(np.finfo(np.float32).max)
    ulp = 2.0 ** 104  # float32 spacing at its largest value
    vals = [*rng.normal(0, 1, 20000), *rng.normal(0, 1e-40, 5000), *rng.normal(0, 1e38, 5000),
            *(float(np.float32(v)) + float(np.spacing(np.float32(v))) / 2
              for v in rng.uniform(-2, 2, 5000)),  # halfway between two float32: to even
            0.0, -0.0, 1e-46, -1e-46, 1e-45, fmax, -fmax, fmax + ulp / 4, fmax + ulp / 2,
            -fmax - ulp, 1e39, math.inf, -math.inf, math.nan, 3, np.float64(0.1)]
    with np.errstate(over="ignore"):
        for v in vals:
            want = float(np.float32(v))
            got = f32(v)
            assert type(got) is float
            assert np.float64(got).tobytes() == np.float64(want).tobytes() or (
                math.isnan(got) and math.isnan(want)), v
