"""Tests of the simulator (ballplate.model.sim) against analytic results and independent
integrators.

References: the incline solution a t^2 / 2; conservation of energy on a fixed
plate; scipy's DOP853 at tight tolerances on the right-hand sides of
ballplate.model.plant (ball_rhs, plant_rhs: the public pure functions of
ballplate.model.dynamics, exact linkage, motor torque, ball acceleration),
independent of the simulator's kernels, linkage table and RK4; and, for each
imperfection alone, the direction (or the analytic size) of its effect.
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ballplate import RigParams
from ballplate.model import dynamics as dyn
from ballplate.model import sim
from ballplate.model.plant import ball_rhs, plant_rhs

IDEAL = RigParams().ideal()


def _with(**imp) -> RigParams:
    """The ideal rig with the named imperfections switched on."""
    return IDEAL.replace(imperfections=replace(IDEAL.imperfections, **imp))


def _energy(p: RigParams, pos, vel, tilt, spin) -> np.ndarray:
    """Ball energy on a still plate: rolling + spin kinetic energy + potential, J."""
    m, r, k = p.ball.mass, p.ball.radius, p.ball.inertia_ratio
    v2 = np.sum(np.asarray(vel) ** 2, axis=-1)
    z = dyn.ball_center_world(p, pos, tilt)[..., 2]
    return 0.5 * m * (1 + k) * v2 + 0.5 * k * m * r * r * np.asarray(spin) ** 2 + m * p.g * z


# ---- the incline ---------------------------------------------------------------------------
@pytest.mark.parametrize("beta", [0.02, -0.035])
def test_constant_tilt_position_is_half_a_t_squared(beta):
    a = IDEAL.g * math.sin(beta) / (1.0 + IDEAL.ball.inertia_ratio)
    x0 = -0.1 * math.copysign(1.0, beta)
    res = sim.simulate_tilt(IDEAL, lambda t: ((0.0, beta), (0.0, 0.0), (0.0, 0.0)), 1.0,
                            ball_pos=(x0, 0.03))
    assert res.status == "ok"
    assert res.t[-1] == pytest.approx(1.0, abs=1e-12)
    assert (res["x"][-1] - x0) == pytest.approx(a / 2.0, rel=1e-6)
    np.testing.assert_allclose(res["x"] - x0, a * res.t**2 / 2.0, rtol=1e-6, atol=1e-15)
    assert np.all(res["y"] == 0.03)
    # the same through the full plant: crank held where the linkage gives beta, no voltage
    crank = dyn.crank_from_tilt(IDEAL, [0.0, beta])
    plant = sim.Plant(IDEAL, ball_pos=(x0, 0.03), crank=crank)
    plant.step([0.0, 0.0], 1000)
    assert plant.t == pytest.approx(1.0)
    assert plant.tilt()[1] == pytest.approx(beta, abs=1e-14)
    assert (plant.ball_position()[0] - x0) == pytest.approx(a / 2.0, rel=1e-6)


def test_energy_conserved_at_fixed_tilt_over_10_s():
    # both angles tilted, the ball thrown up the slope and sideways with some spin
    tilt_target = np.array([0.8e-3, 1.2e-3])
    crank = dyn.crank_from_tilt(IDEAL, tilt_target)
    plant = sim.Plant(IDEAL, ball_pos=(0.09, 0.04), ball_vel=(-0.045, 0.03), crank=crank,
                      spin=5.0)
    tilt = plant.tilt()
    rec = []
    for _ in range(100):
        plant.step([0.0, 0.0], 100)
        rec.append((plant.ball_position(), plant.ball_velocity(), plant.ball_spin()))
    assert plant.status == "ok" and plant.t == pytest.approx(10.0)
    np.testing.assert_allclose(plant.tilt(), tilt, atol=0.0)  # the plate did not move
    pos = np.array([r[0] for r in rec])
    vel = np.array([r[1] for r in rec])
    spin = np.array([r[2] for r in rec])
    e0 = _energy(IDEAL, [0.09, 0.04], [-0.045, 0.03], tilt, 5.0)
    e = _energy(IDEAL, pos, vel, tilt, spin)
    kinetic = 0.5 * IDEAL.ball.mass * 1.4 * np.sum(vel**2, axis=-1)
    assert np.max(np.abs(e - e0)) <= 1e-8 * abs(e0)
    assert np.max(np.abs(e - e0)) <= 1e-8 * np.max(kinetic)  # stricter: vs energy exchanged
    assert np.ptp(pos[:, 0]) > 0.05  # it really went somewhere


# ---- moving plate: independent integrator ------------------------------------------------------
def _tilt_traj(t):
    a = (0.03 * math.sin(6.0 * t), 0.18 * math.cos(6.0 * t), -1.08 * math.sin(6.0 * t))
    b = (0.025 * math.sin(9.0 * t + 0.4), 0.225 * math.cos(9.0 * t + 0.4),
         -2.025 * math.sin(9.0 * t + 0.4))
    return (a[0], b[0]), (a[1], b[1]), (a[2], b[2])


def test_ball_on_moving_plate_matches_scipy_reference():
    p = IDEAL
    res = sim.simulate_tilt(p, _tilt_traj, 1.5, ball_pos=(-0.02, -0.03), ball_vel=(0.05, 0.08),
                            spin=4.0)
    assert res.status == "ok"

    def rhs(t, z):
        return ball_rhs(t, z, np.concatenate(_tilt_traj(t)), p)

    ref = solve_ivp(rhs, (0, 1.5), [-0.02, -0.03, 0.05, 0.08, 4.0], method="DOP853",
                    rtol=1e-12, atol=1e-14, t_eval=res.t[::100])
    np.testing.assert_allclose(res["x"][::100], ref.y[0], atol=1e-9)
    np.testing.assert_allclose(res["y"][::100], ref.y[1], atol=1e-9)
    np.testing.assert_allclose(res["vx"][::100], ref.y[2], atol=1e-8)
    np.testing.assert_allclose(res["spin"][::100], ref.y[4], atol=1e-7)


def test_work_of_the_plate_equals_the_balls_energy_change():
    # work-energy theorem on the moving plate: dE/dt = F . v_plate(contact), with F the
    # plate's force on the ball (the contact transmits no torque), all in world coordinates
    p = IDEAL
    res = sim.simulate_tilt(p, _tilt_traj, 1.0, ball_pos=(-0.02, -0.03), ball_vel=(0.05, 0.08),
                            spin=4.0)
    assert res.status == "ok"
    m, r, h, g = p.ball.mass, p.ball.radius, p.plate.surface_offset, p.g
    inertia = p.ball.inertia
    tilt = np.stack([res["alpha"], res["beta"]], -1)
    R = dyn.plate_rotation(tilt)
    b = res["beta"]
    # world angular velocity of R = Ry(beta) Rx(alpha): beta_dot e_Y + alpha_dot Ry(beta) e_X
    omega = (res["alpha_rate"][:, None] * np.stack([np.cos(b), 0 * b, -np.sin(b)], -1)
             + res["beta_rate"][:, None] * np.array([0.0, 1.0, 0.0]))
    n = len(res.t)
    q = np.stack([res["x"], res["y"], np.full(n, r + h)], -1)
    contact = np.stack([res["x"], res["y"], np.full(n, h)], -1)
    v_rel = np.stack([res["vx"], res["vy"], np.zeros(n)], -1)
    w_rel = np.stack([-res["vy"] / r, res["vx"] / r, res["spin"]], -1)

    def world(vec):
        return np.einsum("nij,nj->ni", R, vec)

    v_in = np.cross(omega, world(q)) + world(v_rel)
    w_ball = omega + world(w_rel)
    z = world(q)[:, 2] - h
    energy = 0.5 * m * np.sum(v_in**2, -1) + 0.5 * inertia * np.sum(w_ball**2, -1) + m * g * z
    a_in = np.gradient(v_in, res.t, axis=0, edge_order=2)
    force = m * (a_in + np.array([0.0, 0.0, g]))
    power = np.sum(force * np.cross(omega, world(contact)), -1)
    work = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(res.t))])
    exchanged = np.max(np.abs(energy - energy[0]))
    assert exchanged > 1e-5  # the plate does real work on the ball
    assert np.max(np.abs(work - (energy - energy[0]))) <= 1e-4 * exchanged


def test_plant_matches_scipy_reference_of_motors_linkage_and_ball():
    p = IDEAL.replace(imperfections=replace(IDEAL.imperfections, level_offset=(2e-3, -1e-3)))
    volts = np.array([1.0, -1.2])
    off = np.array(p.imperfections.level_offset)
    z0 = np.zeros(13)
    z0[[0, 1]] = [0.01, 0.02]  # ball position
    z0[[5, 6]] = z0[[9, 10]] = [0.1, -0.05]  # motor side and crank (rigid gearbox)
    ref = solve_ivp(lambda t, z: plant_rhs(t, z, volts, p), (0, 0.3), z0, method="DOP853",
                    rtol=1e-12, atol=1e-14)
    plant = sim.Plant(p, ball_pos=(0.01, 0.02), crank=(0.1, -0.05))
    plant.step(volts, 300)
    assert plant.status == "ok"
    zf = ref.y[:, -1]
    np.testing.assert_allclose(plant.crank_angle(), zf[9:11], atol=1e-9)
    np.testing.assert_allclose(plant.crank_rate(), zf[11:13], atol=1e-8)
    np.testing.assert_allclose(plant.motor_angle(), zf[5:7], atol=1e-9)
    np.testing.assert_allclose(plant.ball_position(), zf[0:2], atol=1e-9)
    np.testing.assert_allclose(plant.ball_velocity(), zf[2:4], atol=1e-8)
    np.testing.assert_allclose(plant.tilt(), dyn.tilt_from_crank(p, zf[9:11]) + off, atol=1e-9)
    assert abs(plant.tilt()[0]) > 0.02  # the plate really moved


# ---- randomness ------------------------------------------------------------------------------
def _drive(plant, seconds=0.5):
    rng = np.random.default_rng(99)
    for _ in range(int(seconds * 100)):
        plant.step(rng.uniform(-3, 3, 2), 10)
    return plant.state


def test_same_seed_same_run_and_the_seed_matters():
    p = RigParams()  # backlash on: the seed draws where each gearbox starts in its play
    a = _drive(sim.Plant(p, seed=4, ball_pos=(0.01, 0.0)))
    b = _drive(sim.Plant(p, seed=4, ball_pos=(0.01, 0.0)))
    c = _drive(sim.Plant(p, seed=5, ball_pos=(0.01, 0.0)))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    plant = sim.Plant(p, seed=4, ball_pos=(0.01, 0.0))
    _drive(plant)
    plant.reset(ball_pos=(0.01, 0.0))
    np.testing.assert_array_equal(_drive(plant), a)


def test_batch_equals_single_rollouts():
    p = RigParams().replace(imperfections=replace(RigParams().imperfections, backlash=0.0))
    starts = np.array([[0.0, 0.0], [0.02, -0.01], [-0.03, 0.05]])
    batch = sim.BatchPlant(p, 3, seed=0, ball_pos=starts)
    volts = np.array([[1.0, -1.0], [0.5, 2.0], [-2.0, 0.3]])
    batch.step(volts, 300)
    for i in range(3):
        one = sim.Plant(p, ball_pos=starts[i])
        one.step(volts[i], 300)
        # the same steps to the last bits (tests/model/test_plant.py, BATCH_TOL)
        np.testing.assert_allclose(batch.state[i], one.state, rtol=0, atol=1e-12)
        assert batch.status[i] == one.status
        # the batch's numpy readings agree with the plant's compiled ones
        np.testing.assert_allclose(batch.tilt()[i], one.tilt(), rtol=0, atol=1e-14)
        np.testing.assert_allclose(batch.tilt_rate()[i], one.tilt_rate(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(batch.measured_tilt()[i], one.measured_tilt(), rtol=0,
                                   atol=1e-14)
    np.testing.assert_allclose(batch.t, 0.3)


def test_parallel_batch_is_the_serial_batch_bit_for_bit():
    p = RigParams()  # every imperfection on, backlash included
    rng = np.random.default_rng(4)
    starts = rng.uniform(-0.05, 0.05, (37, 2))
    serial = sim.BatchPlant(p, 37, seed=2, ball_pos=starts)
    threaded = sim.BatchPlant(p, 37, seed=2, ball_pos=starts, parallel=True)
    for k in range(5):
        volts = rng.uniform(-3.0, 3.0, (37, 2))
        serial.step(volts, 20 + k)
        threaded.step(volts, 20 + k)
    np.testing.assert_array_equal(threaded.state, serial.state)
    assert not np.array_equal(serial.state[0], serial.state[1])  # the rollouts differ


def test_step_read_is_step_then_the_readings():
    p = RigParams()
    fused = sim.Plant(p, seed=3, ball_pos=(0.03, -0.02), ball_vel=(0.1, 0.05))
    plain = sim.Plant(p, seed=3, ball_pos=(0.03, -0.02), ball_vel=(0.1, 0.05))
    rng = np.random.default_rng(0)
    for k in range(50):
        v = rng.uniform(-4.0, 4.0, 2)
        out = fused.step_read(v if k % 2 else tuple(v), k % 3 + 1).copy()
        plain.step(v, k % 3 + 1)
        np.testing.assert_array_equal(fused.state, plain.state)
        want = np.concatenate([plain.ball_position(), plain.ball_velocity(), plain.tilt(),
                               plain.tilt_rate(), plain.measured_tilt(),
                               plain.encoder_counts().astype(float)])
        np.testing.assert_array_equal(out, want)
        np.testing.assert_array_equal(fused.tilt(), plain.tilt())  # the getters agree too
    assert fused.t == plain.t
    with pytest.raises(ValueError, match="voltage"):
        fused.step_read((1.0, math.nan))
    with pytest.raises(ValueError, match="voltage"):
        fused.step_read((1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="n_steps"):
        fused.step_read((1.0, 2.0), 1.5)


# ---- imperfections, one at a time ---------------------------------------------------------
def _still(beta):
    return lambda t: ((0.0, beta), (0.0, 0.0), (0.0, 0.0))


def test_static_friction_holds_the_ball_below_the_dead_zone_tilt():
    p = _with(static_tilt=1e-3)
    below = sim.simulate_tilt(p, _still(0.9e-3), 1.0, ball_pos=(0.05, 0.0))
    assert np.all(below["x"] == 0.05) and np.all(below["vx"] == 0.0)
    above = sim.simulate_tilt(p, _still(1.1e-3), 1.0, ball_pos=(0.05, 0.0))
    ideal = sim.simulate_tilt(IDEAL, _still(1.1e-3), 1.0, ball_pos=(0.05, 0.0))
    assert above["x"][-1] > 0.05 + 1e-4
    assert above["x"][-1] == pytest.approx(ideal["x"][-1], rel=1e-3)  # static only at rest
    # the ideal ball rolls on the sub-threshold slope
    assert sim.simulate_tilt(IDEAL, _still(0.9e-3), 1.0, ball_pos=(0.05, 0.0))["x"][-1] > 0.0503


def test_static_friction_catches_a_ball_that_stops_on_a_gentle_slope():
    p = _with(static_tilt=1e-3)
    # thrown uphill on a slope below the dead zone: it stops and stays stopped
    res = sim.simulate_tilt(p, _still(0.5e-3), 3.0, ball_pos=(0.0, 0.0), ball_vel=(-0.005, 0.0))
    x_turn = res["x"].min()
    assert res["x"][-1] == x_turn and res["vx"][-1] == 0.0
    ideal = sim.simulate_tilt(IDEAL, _still(0.5e-3), 3.0, ball_pos=(0.0, 0.0),
                              ball_vel=(-0.005, 0.0))
    assert ideal["x"][-1] > x_turn + 1e-3  # the ideal ball rolls back down


def test_rolling_resistance_slows_the_ball_by_mu_g():
    mu, beta = 2e-3, 0.02
    p = _with(rolling_resistance=mu)
    res = sim.simulate_tilt(p, _still(beta), 1.0, ball_pos=(-0.1, 0.0))
    ideal = sim.simulate_tilt(IDEAL, _still(beta), 1.0, ball_pos=(-0.1, 0.0))
    a = p.g * (math.sin(beta) - mu * math.cos(beta)) / 1.4
    assert res["x"][-1] - (-0.1) == pytest.approx(a / 2, rel=1e-4)
    assert res["x"][-1] < ideal["x"][-1]
    # a rolling ball on a level plate decelerates and stops
    level = sim.simulate_tilt(p, _still(0.0), 2.0, ball_vel=(0.01, 0.0))
    stop_x = 0.01**2 / (2 * mu * p.g / 1.4)
    assert level["vx"][-1] == 0.0
    assert level["x"][-1] == pytest.approx(stop_x, rel=1e-2)


def test_motor_dead_zone_small_voltage_no_motion():
    dz = 0.3
    p = _with(motor_dead_zone=dz)
    plant = sim.Plant(p)
    plant.step([0.9 * dz, -0.9 * dz], 500)
    assert np.all(plant.crank_angle() == 0.0)
    plant.step([2 * dz, -2 * dz], 500)
    assert plant.crank_angle()[0] > 0.0 > plant.crank_angle()[1]
    # steady speed is that of the voltage less the dead zone
    fast = sim.Plant(p)
    ref = sim.Plant(IDEAL)
    fast.step([3.0, 3.0], 400)
    ref.step([3.0 - dz, 3.0 - dz], 400)
    np.testing.assert_allclose(fast.crank_rate(), ref.crank_rate(), rtol=1e-12)


def test_backlash_play_lag_and_hysteresis():
    b = 0.02
    p = _with(backlash=b)
    plant = sim.Plant(p, seed=1)
    g0 = plant.motor_angle() - plant.crank_angle()
    assert np.all(np.abs(g0) < 0.5 * b) and np.all(plant.crank_angle() == 0.0)
    ideal = sim.Plant(IDEAL)
    plant.step([1.5, -1.5], 1)
    ideal.step([1.5, -1.5], 1)
    # dead time: the motor turns through the play while the crank (encoder) stays put
    assert np.all(plant.crank_angle() == 0.0) and np.all(plant.motor_angle() != g0)
    assert np.all(np.abs(ideal.crank_angle()) > 0.0)
    gaps, crank, motor = [], [], []
    for k in range(130):
        v = 1.5 if k < 30 else -1.5
        plant.step([v, -v], 1)
        gaps.append(plant.motor_angle() - plant.crank_angle())
        crank.append(plant.crank_angle()[0])
        motor.append(plant.motor_angle()[0])
        if k == 29:  # accelerating forward: the motor side pushes on one flank of the play
            np.testing.assert_allclose(gaps[-1], [0.5 * b, -0.5 * b], atol=1e-12)
    gaps = np.array(gaps)
    assert np.all(np.abs(gaps) <= 0.5 * b + 1e-12)
    # accelerating backward: on the other flank (hysteresis of width b)
    np.testing.assert_allclose(gaps[-1], [-0.5 * b, 0.5 * b], atol=1e-12)
    # lag: after the reversal the crank turns back later than the motor side
    assert int(np.argmax(crank)) > int(np.argmax(motor))


def test_encoder_quantisation_puts_readings_on_the_count_grid():
    p = _with(encoder_quantisation=True)
    res = p.encoder.resolution
    plant = sim.Plant(p, crank=(0.0123, -0.0456))
    for _ in range(20):
        plant.step([0.7, -0.4], 7)
        counts = plant.encoder_counts()
        assert counts.dtype.kind == "i"
        np.testing.assert_allclose(plant.measured_tilt(), dyn.tilt_from_crank(p, counts * res),
                                   rtol=0, atol=1e-15)
        assert np.all(np.abs(plant.crank_angle() - counts * res) <= 0.5 * res + 1e-15)
    # without quantisation the encoders read the exact crank angle through the linkage
    smooth = sim.Plant(IDEAL, crank=(0.0123, -0.0456))
    np.testing.assert_allclose(smooth.measured_tilt(),
                               dyn.tilt_from_crank(IDEAL, [0.0123, -0.0456]), rtol=0, atol=1e-15)
    assert not np.array_equal(sim.Plant(p, crank=(0.0123, -0.0456)).measured_tilt(),
                              smooth.measured_tilt())


def test_level_offset_makes_the_ball_drift_on_a_level_plate():
    off = (1.5e-3, -1.0e-3)
    p = _with(level_offset=off)
    plant = sim.Plant(p)
    np.testing.assert_allclose(plant.tilt(), off, atol=1e-15)
    assert np.all(np.abs(plant.measured_tilt()) < 1e-15)  # the encoders cannot see it
    plant.step([0.0, 0.0], 1000)
    x, y = plant.ball_position()
    # beta < 0 -> toward -x, alpha > 0 -> toward -y (eq. 4 signs), a t^2 / 2 at 1 s
    assert x == pytest.approx(0.5 * p.g * math.sin(off[1]) / 1.4, rel=1e-5)
    assert y == pytest.approx(-0.5 * p.g * math.sin(off[0]) / 1.4, rel=1e-3)
    still = sim.Plant(IDEAL)
    still.step([0.0, 0.0], 1000)
    assert np.all(np.abs(still.ball_position()) < 1e-12)


# ---- limits and status --------------------------------------------------------------------
def test_tilt_stops_hold_at_full_voltage():
    plant = sim.Plant(IDEAL)
    lo, hi = dyn.crank_limits(IDEAL)
    for _ in range(100):
        plant.step([10.0, -10.0], 10)
        assert np.all(np.abs(plant.tilt()) <= IDEAL.limits.tilt_max + 1e-12)
    np.testing.assert_allclose(plant.crank_angle(), [hi[0], lo[1]], atol=1e-15)


def test_random_drives_keep_the_invariants():
    # rough voltages, the default rig with every imperfection: never NaN, the two sides of
    # the gear play never pass each other, the plate stays within its stops
    p = RigParams()
    rng = np.random.default_rng(2026)
    half_play = 0.5 * p.imperfections.backlash
    lo, hi = dyn.crank_limits(p)
    for trial in range(20):
        plant = sim.Plant(p, seed=trial, ball_pos=rng.uniform(-0.14, 0.14, 2),
                          ball_vel=rng.uniform(-0.5, 0.5, 2), crank=rng.uniform(-1.0, 1.1, 2))
        for _ in range(100):
            plant.step(rng.uniform(-15, 15, 2), int(rng.integers(1, 20)))
            assert np.all(np.isfinite(plant.state))
            assert np.all(np.isfinite(plant.measured_tilt()))
            assert np.all(np.abs(plant.motor_angle() - plant.crank_angle()) <= half_play + 1e-12)
            c = plant.crank_angle()
            assert np.all(c >= lo) and np.all(c <= hi)


def test_ball_leaving_the_plate_removes_the_ball_and_the_plate_goes_on():
    p = RigParams()
    half = p.plate.half_width
    # the run as a recorded result ends at the exit
    res = sim.simulate_voltage(p, lambda t: (0.0, 5.0), 3.0, ball_pos=(0.1, 0.0))
    assert res.status == "ball_left_plate" and "edge" in res.message
    t_exit = res.t[-1]
    assert 0.0 < t_exit < 3.0
    assert abs(res["x"][-1]) > half and np.all(np.abs(res["x"][:-1]) <= half)
    assert all(np.all(np.isfinite(v)) for v in res.signals.values())
    # the same run step by step: the ball is gone from t_exit on, the plate is not
    plant = sim.Plant(p, ball_pos=(0.1, 0.0))
    plant.step([0.0, 5.0], int(round(t_exit * p.rates.physics_hz)))
    assert plant.status == "ball_left_plate" and "edge" in plant.status_detail
    exit_pos, exit_vel = plant.ball_position(), plant.ball_velocity()
    np.testing.assert_array_equal(exit_pos, [res["x"][-1], res["y"][-1]])
    tilt_exit = plant.tilt()
    # a crude P law on the encoders levels the empty plate
    for _ in range(1500):
        plant.step(np.clip(-60.0 * plant.measured_tilt(), -10, 10), 2)
    assert plant.t == pytest.approx(t_exit + 3.0)
    assert plant.status == "ball_left_plate"  # for good
    assert abs(tilt_exit[1]) > 0.1 and np.all(np.abs(plant.measured_tilt()) < 2e-3)
    np.testing.assert_array_equal(plant.ball_position(), exit_pos)
    np.testing.assert_array_equal(plant.ball_velocity(), exit_vel)
    for v in (plant.ball_position(), plant.ball_velocity(), plant.tilt(), plant.tilt_rate(),
              plant.measured_tilt(), plant.ball_center_world(), plant.state):
        assert np.all(np.isfinite(v))
    # the motors alone after the exit follow the same law as with no ball at all (the
    # plate does not feel the ball): compare with a plant whose ball starts off the plate
    empty = sim.Plant(p, ball_pos=(0.2, 0.0))
    assert empty.status == "ball_left_plate"
    ref = sim.Plant(p, ball_pos=(0.0, 0.0))
    for pl in (empty, ref):
        pl.step([2.0, -3.0], 200)
    np.testing.assert_array_equal(empty.crank_angle(), ref.crank_angle())
    np.testing.assert_array_equal(empty.ball_position(), [0.2, 0.0])
    # BatchPlant: a rollout whose ball left goes on like the single plant (rollout 0 draws
    # its gear play first from the same seed, so it is the same rig)
    batch = sim.BatchPlant(p, 2, seed=0, ball_pos=[(0.2, 0.0), (0.0, 0.0)])
    batch.step([2.0, -3.0], 200)
    assert batch.status == ["ball_left_plate", "ok"]
    np.testing.assert_allclose(batch.state[0], empty.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.t, [0.2, 0.2])


def test_ball_lifts_off_a_violently_dropping_plate():
    def jerk(t):
        return (0.0, 0.0), (0.0, 0.0), (0.0, 300.0)

    res = sim.simulate_tilt(IDEAL, jerk, 0.01, ball_pos=(0.1, 0.0))
    assert res.status == "ball_left_plate"
    assert "lifted" in res.message
    assert all(np.all(np.isfinite(v)) for v in res.signals.values())


def test_driven_in_whole_physics_steps_only():
    plant = sim.Plant(IDEAL)
    for bad in (1.5, True, -1, "2"):
        with pytest.raises(ValueError, match="whole number of physics steps"):
            plant.step([0.0, 0.0], bad)
    with pytest.raises(ValueError, match="not a whole number of physics steps"):
        plant.advance([0.0, 0.0], 0.0105)
    plant.advance([0.0, 0.0], 0.02)
    assert plant.t == pytest.approx(0.02)
    assert sim.steps_for(IDEAL, 0.25) == 250
    with pytest.raises(ValueError, match="voltage"):
        plant.step([float("nan"), 0.0])
    with pytest.raises(ValueError, match="tilt stops"):
        sim.Plant(IDEAL, crank=(2.0, 0.0))


def test_ball_center_world_follows_the_plate():
    plant = sim.Plant(IDEAL, ball_pos=(0.05, -0.04), crank=(0.3, -0.2))
    np.testing.assert_allclose(plant.ball_center_world(),
                               dyn.ball_center_world(IDEAL, (0.05, -0.04), plant.tilt()))


# ---- results -----------------------------------------------------------------------------------
def test_sim_result_csv_has_units_and_round_trips(tmp_path):
    res = sim.simulate_voltage(IDEAL, lambda t: (1.0, -0.5), 0.05, ball_pos=(0.01, 0.0))
    path = tmp_path / "run.csv"
    res.to_csv(path)
    with path.open() as fh:
        header = next(csv.reader(fh))
    assert header[:3] == ["t_s", "x_m", "y_m"]
    assert "alpha_rad" in header and "voltage0_V" in header and "vx_m_s" in header
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape == (51, len(header))
    np.testing.assert_array_equal(data[:, 0], res.t)
    np.testing.assert_array_equal(data[:, header.index("beta_rad")], res["beta"])
    assert res["voltage0"][0] == 1.0
    out = tmp_path / "run.png"
    res.plot(out)
    assert out.stat().st_size > 1000
