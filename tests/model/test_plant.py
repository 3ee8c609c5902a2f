"""The numba kernels against the pure right-hand side ballplate.model.plant.plant_rhs.

plant_rhs assembles the plant from the public pure functions of
ballplate.model.dynamics (exact linkage, motor torque, ball acceleration); the
kernels read the linkage from a polynomial table, add the level offset by the
angle-sum formulas and fold the RK4 stages of motors and ball together.  The
ball's acceleration itself is one function in both (``kernels.ball_core``), proven
against an independent Lagrangian in test_dynamics.py; what is checked here is
everything around it: the motor and backlash equations, the linkage, the offset,
the modes and the RK4 assembly of the step.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ballplate import RigParams
from ballplate.model import dynamics as dyn
from ballplate.model import kernels as kn
from ballplate.model import plant, sim

IDEAL = RigParams().ideal()
FULL = RigParams()  # every imperfection on: level offset, rolling resistance, dead zone, backlash
SMOOTH = FULL.replace(imperfections=replace(FULL.imperfections, static_tilt=0.0,
                                            encoder_quantisation=False))


def _kernel(params):
    p = kn.packed_params(params)
    return p, kn.linkage_table(params, p)


def _random_state(params, rng, contact):
    """A kernel state (STATE_LEN,) away from every event: ball rolling (faster than
    ROLL_EPS) well inside the plate, cranks away from the stops, each gearbox in
    contact on the side ``contact[a]`` (+1/-1) or in the middle of its play (0)."""
    lo, hi = dyn.crank_limits(params)
    s = np.zeros(kn.STATE_LEN)
    s[kn.S_X:kn.S_Y + 1] = rng.uniform(-0.04, 0.04, 2)
    s[kn.S_VX:kn.S_VY + 1] = rng.choice([-1, 1], 2) * rng.uniform(0.01, 0.4, 2)
    s[kn.S_SPIN] = rng.uniform(-20.0, 20.0)
    half = 0.5 * params.imperfections.backlash
    for a in range(2):
        tc = rng.uniform(lo[a] + 0.1, hi[a] - 0.1)
        wc = rng.uniform(-4.0, 4.0)
        s[kn.S_TC + a], s[kn.S_WC + a] = tc, wc
        s[kn.S_MODE + a] = contact[a]
        if contact[a] != 0.0:
            s[kn.S_TM + a], s[kn.S_WM + a] = tc + contact[a] * half, wc
        else:
            s[kn.S_TM + a] = tc + rng.uniform(-0.3, 0.3) * half
            s[kn.S_WM + a] = wc + rng.uniform(-0.2, 0.2)
    return s


def _voltages(rng, contact):
    """Voltages that keep a gearbox in contact pushing on its side (|V| >= 6 V beats the
    back-emf of the rates drawn) and anything, saturation included, in the gap."""
    return np.array([c * rng.uniform(6.0, 12.0) if c != 0.0 else rng.uniform(-12.0, 12.0)
                     for c in contact])


CASES = [
    pytest.param(IDEAL, [(1.0, 1.0)], id="ideal"),
    pytest.param(SMOOTH, [(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (0.0, 0.0), (0.0, -1.0)],
                 id="imperfections"),
]


# ---- names and layout ------------------------------------------------------------------------
def test_names_follow_the_kernel_state_layout():
    assert len(plant.STATE_NAMES) == len(plant.STATE_UNITS) == kn.N_CONTINUOUS
    named = {"x": kn.S_X, "y": kn.S_Y, "vx": kn.S_VX, "vy": kn.S_VY, "spin": kn.S_SPIN,
             "motor0": kn.S_TM, "motor1": kn.S_TM + 1, "motor_rate0": kn.S_WM,
             "motor_rate1": kn.S_WM + 1, "crank0": kn.S_TC, "crank1": kn.S_TC + 1,
             "crank_rate0": kn.S_WC, "crank_rate1": kn.S_WC + 1}
    assert {n: plant.STATE_NAMES.index(n) for n in named} == named
    # the names the simulator's results use for the same signals, with the same units
    from ballplate.results import PLANT_COLUMNS

    for name, unit in zip(plant.STATE_NAMES, plant.STATE_UNITS, strict=True):
        if name in PLANT_COLUMNS:
            assert PLANT_COLUMNS[name].unit == unit
    assert set(plant.INPUT_NAMES) <= set(PLANT_COLUMNS)
    assert set(plant.OUTPUT_NAMES) <= set(PLANT_COLUMNS)


def test_modes_of_reads_the_discrete_part_of_a_state():
    p = sim.Plant(FULL, seed=3)  # backlash on: each gearbox starts in its play
    assert plant.modes_of(p.state) == plant.Modes((0.0, 0.0), False, True)
    assert plant.modes_of(sim.Plant(IDEAL, ball_pos=(0.3, 0.0)).state).on_plate is False
    s = p.state
    s[kn.S_STUCK], s[kn.S_MODE + 1] = 1.0, -1.0
    assert plant.modes_of(s) == plant.Modes((0.0, -1.0), True, True)


# ---- the kernel's derivative -----------------------------------------------------------------
@pytest.mark.parametrize(("params", "contacts"), CASES)
def test_kernel_derivative_equals_plant_rhs(params, contacts):
    p, tab = _kernel(params)
    rng = np.random.default_rng(17)
    out = np.empty(kn.N_CONTINUOUS)
    for contact in contacts:
        for _ in range(40):
            s = _random_state(params, rng, contact)
            v = rng.uniform(-12.0, 12.0, 2)
            kn.plant_derivative(p, tab, s, v[0], v[1], out)
            ref = plant.plant_rhs(0.0, s[:kn.N_CONTINUOUS], v, params, plant.modes_of(s))
            # the table is 1e-12 accurate; the rest is round-off
            np.testing.assert_allclose(out, ref, rtol=1e-11, atol=1e-12)


def test_stuck_or_departed_ball_has_no_derivative_in_either():
    p, tab = _kernel(SMOOTH)
    rng = np.random.default_rng(4)
    out = np.empty(kn.N_CONTINUOUS)
    for flag, value in ((kn.S_STUCK, 1.0), (kn.S_STATUS, kn.STATUS_EDGE)):
        s = _random_state(SMOOTH, rng, (1.0, 1.0))
        s[flag] = value
        kn.plant_derivative(p, tab, s, 3.0, -2.0, out)
        ref = plant.plant_rhs(0.0, s[:kn.N_CONTINUOUS], [3.0, -2.0], SMOOTH, plant.modes_of(s))
        assert np.all(out[:5] == 0.0) and np.all(ref[:5] == 0.0)
        assert np.all(ref[5:] != 0.0)  # the plate and the motors go on
        np.testing.assert_allclose(out, ref, rtol=1e-11, atol=1e-12)


# ---- the kernel's step -----------------------------------------------------------------------
def _rk4(f, x, dt):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@pytest.mark.parametrize(("params", "contacts"), CASES)
def test_kernel_step_is_the_rk4_step_of_plant_rhs(params, contacts):
    p, tab = _kernel(params)
    dt = params.physics_dt
    rng = np.random.default_rng(23)
    worst = 0.0
    for contact in contacts:
        for _ in range(25):
            s = _random_state(params, rng, contact)
            v = _voltages(rng, contact)
            modes = plant.modes_of(s)
            x0 = s[:kn.N_CONTINUOUS].copy()
            ref = _rk4(lambda x, v=v, modes=modes: plant.plant_rhs(0.0, x, v, params, modes),
                       x0, dt)
            kn.plant_steps(p, tab, s, v[0], v[1], 1, dt)
            # no event happened in the step: same modes, still on the plate
            assert plant.modes_of(s) == modes
            np.testing.assert_allclose(s[:kn.N_CONTINUOUS], ref, rtol=1e-12, atol=1e-13)
            worst = max(worst, float(np.max(np.abs(s[:kn.N_CONTINUOUS] - ref))))
            assert np.all(s[kn.S_TC:kn.S_TC + 2] != x0[kn.S_TC:kn.S_TC + 2])  # it moved
    assert worst < 1e-12


BATCH_TOL = 1e-12
"""How far the batch kernel's states may be from plant_steps' after the runs below (SI
units: m, m/s, rad, rad/s).  The vectorised loops do the same arithmetic in the same
order; what differs is the compiler's use of fused multiply-adds and reassociation
(kernels.FASTMATH) in vector and scalar code: the last bits, a few 1e-16 per step."""


def test_batch_kernel_is_the_same_step():
    p, tab = _kernel(SMOOTH)
    rng = np.random.default_rng(5)
    states = np.stack([_random_state(SMOOTH, rng, (1.0, -1.0)) for _ in range(4)])
    volts = np.stack([_voltages(rng, (1.0, -1.0)) for _ in range(4)])
    one = states.copy()
    kn.batch_steps(p, tab, states, volts, 3, SMOOTH.physics_dt, kn.batch_work(4))
    for i in range(4):
        kn.plant_steps(p, tab, one[i], volts[i, 0], volts[i, 1], 3, SMOOTH.physics_dt)
    np.testing.assert_allclose(states, one, rtol=0, atol=BATCH_TOL)
    np.testing.assert_array_equal(states[:, kn.N_CONTINUOUS:], one[:, kn.N_CONTINUOUS:])


def _mixed_states(params, rng, n):
    """``n`` kernel states that between them meet every event of a step: balls rolling,
    at rest (static friction), near and past the plate's edge, cranks at the stops and
    crossing table cells fast, gearboxes in contact either side and in their play."""
    lo, hi = dyn.crank_limits(params)
    half = 0.5 * params.imperfections.backlash
    out = []
    for i in range(n):
        s = _random_state(params, rng, rng.choice([-1.0, 0.0, 1.0], 2))
        kind = i % 5
        if kind == 1:  # at rest on a level plate, held where static friction is on
            s[kn.S_VX:kn.S_SPIN + 1] = 0.0
            s[kn.S_STUCK] = 1.0
            s[kn.S_TC:kn.S_TC + 2] = s[kn.S_WC:kn.S_WC + 2] = s[kn.S_WM:kn.S_WM + 2] = 0.0
            s[kn.S_TM:kn.S_TM + 2] = s[kn.S_MODE:kn.S_MODE + 2] * half
        elif kind == 2:  # rolling out over the edge
            s[kn.S_X] = 0.148 * rng.choice([-1.0, 1.0])
            s[kn.S_VX] = 0.3 * np.sign(s[kn.S_X])
        elif kind == 3:  # cranks at a stop, fast
            a = int(rng.integers(2))
            s[kn.S_TC + a] = hi[a] if rng.random() < 0.5 else lo[a]
            s[kn.S_TM + a] = s[kn.S_TC + a]
            s[kn.S_WC + a] = s[kn.S_WM + a] = 8.0 * rng.choice([-1.0, 1.0])
        elif kind == 4:  # the ball already gone
            s[kn.S_STATUS] = kn.STATUS_EDGE
        if half == 0.0:
            s[kn.S_MODE:kn.S_MODE + 2] = 1.0
            s[kn.S_TM:kn.S_TM + 2] = s[kn.S_TC:kn.S_TC + 2]
        out.append(s)
    return np.stack(out)


GAINS = RigParams().with_values({"imperfections.motor_gain_error": [0.1, -0.15],
                                 "imperfections.level_offset": [-0.001, 0.0012]})


@pytest.mark.parametrize("params", [FULL, IDEAL, SMOOTH, GAINS],
                         ids=["full", "ideal", "smooth", "gain_error"])
def test_batch_kernel_follows_plant_steps_through_every_event(params):
    p, tab = _kernel(params)
    rng = np.random.default_rng(11)
    n = 2 * kn.LANES + 7  # whole blocks and a part-filled one
    states = _mixed_states(params, rng, n)
    one = states.copy()
    work = kn.batch_work(n)
    dt = params.physics_dt
    seen = set()
    for k in range(30):
        volts = rng.uniform(-12.0, 12.0, (n, 2)) if k % 3 else rng.uniform(-0.5, 0.5, (n, 2))
        steps = int(rng.integers(1, 20))
        kn.batch_steps(p, tab, states, volts, steps, dt, work)
        for i in range(n):
            kn.plant_steps(p, tab, one[i], volts[i, 0], volts[i, 1], steps, dt)
        np.testing.assert_allclose(states[:, :kn.N_CONTINUOUS], one[:, :kn.N_CONTINUOUS],
                                   rtol=0, atol=BATCH_TOL)
        # the discrete modes, static friction and status are the same decisions
        np.testing.assert_array_equal(states[:, kn.N_CONTINUOUS:], one[:, kn.N_CONTINUOUS:])
        seen |= {f"status {int(c)}" for c in states[:, kn.S_STATUS]}
        seen |= {"held"} if np.any(states[:, kn.S_STUCK] == 1.0) else set()
        seen |= {f"mode {int(c)}" for c in states[:, kn.S_MODE:kn.S_MODE + 2].ravel()}
    assert {"status 0", "status 1", "mode 1"} <= seen
    if params.imperfections.static_tilt > 0.0:
        assert "held" in seen
    if params.imperfections.backlash > 0.0:
        assert {"mode 0", "mode -1"} <= seen


def test_the_batch_rest_acceleration_is_ball_core_at_zero_velocity():
    # the batch lanes' static-friction test uses the acceleration of a ball at rest
    # (kn._acc_rest): ball_core with zero velocity and spin, to round-off, on random plate
    # stages (tilts, tilt rates and accelerations) and positions
    rng = np.random.default_rng(13)
    bp = kn.ball_params(kn.packed_params(FULL))
    g, r, k, h, mu = bp[:5]
    for _ in range(200):
        a, b = rng.uniform(-0.3, 0.3, 2)
        stage = (math.sin(a), math.cos(a), math.sin(b), math.cos(b), *rng.uniform(-5, 5, 2),
                 *rng.uniform(-200, 200, 2))
        x, y = rng.uniform(-0.15, 0.15, 2)
        want = kn.ball_core(g, r, k, h, mu, x, y, 0.0, 0.0, 0.0, *stage)[:2]
        got = kn._acc_rest(g, r, k, h, x, y, stage)
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_batch_work_keeps_no_state_of_the_rollouts():
    # a work array reused for other states gives what a fresh one gives
    p, tab = _kernel(FULL)
    rng = np.random.default_rng(12)
    a, b = _mixed_states(FULL, rng, 40), _mixed_states(FULL, rng, 40)
    volts = rng.uniform(-6.0, 6.0, (40, 2))
    work = kn.batch_work(40)
    kn.batch_steps(p, tab, a.copy(), volts, 5, FULL.physics_dt, work)
    used, fresh = b.copy(), b.copy()
    kn.batch_steps(p, tab, used, volts, 5, FULL.physics_dt, work)
    kn.batch_steps(p, tab, fresh, volts, 5, FULL.physics_dt, kn.batch_work(40))
    np.testing.assert_array_equal(used, fresh)


def test_batch_work_is_aligned_and_alignment_changes_no_result():
    # batch_work starts on a cache line (the lanes' vector loads); a work array that does
    # not (as numpy's own large arrays, 16 bytes into a page) gives the same bits
    p, tab = _kernel(FULL)
    rng = np.random.default_rng(14)
    n = 3 * kn.LANES + 5
    states = _mixed_states(FULL, rng, n)
    volts = rng.uniform(-6.0, 6.0, (n, 2))
    work = kn.batch_work(n)
    assert work.ctypes.data % kn.WORK_ALIGN == 0 and np.all(work == -1.0)
    raw = np.full(work.size + 8, -1.0)
    k = next(i for i in range(8) if (raw.ctypes.data + 8 * i) % kn.WORK_ALIGN == 16)
    odd = raw[k:k + work.size].reshape(work.shape)
    aligned, shifted = states.copy(), states.copy()
    kn.batch_steps(p, tab, aligned, volts, 7, FULL.physics_dt, work)
    kn.batch_steps(p, tab, shifted, volts, 7, FULL.physics_dt, odd)
    np.testing.assert_array_equal(aligned, shifted)
    assert not np.array_equal(aligned, states)


# ---- readings, vectorisation, errors ---------------------------------------------------------
def test_plant_output_equals_the_plants_readings():
    rng = np.random.default_rng(9)
    for params in (IDEAL, FULL):
        lo, hi = dyn.crank_limits(params)
        for _ in range(10):
            pl = sim.Plant(params, seed=1, ball_pos=rng.uniform(-0.1, 0.1, 2),
                           crank=rng.uniform(lo + 0.05, hi - 0.05))
            pl.step(rng.uniform(-5, 5, 2), 7)
            y = plant.plant_output(pl.t, pl.state[:kn.N_CONTINUOUS], [0.0, 0.0], params)
            np.testing.assert_allclose(y[0:2], pl.tilt(), rtol=0, atol=1e-15)
            np.testing.assert_allclose(y[2:4], pl.measured_tilt(), rtol=0, atol=1e-15)
            np.testing.assert_array_equal(y[4:6], pl.ball_position())


def test_rhs_vectorises_over_leading_dimensions():
    rng = np.random.default_rng(6)
    xs = np.stack([_random_state(SMOOTH, rng, (1.0, 1.0))[:kn.N_CONTINUOUS] for _ in range(5)])
    us = rng.uniform(-5, 5, (5, 2))
    many = plant.plant_rhs(0.0, xs, us, SMOOTH)
    assert many.shape == (5, kn.N_CONTINUOUS)
    for i in range(5):
        np.testing.assert_array_equal(many[i], plant.plant_rhs(0.0, xs[i], us[i], SMOOTH))
    assert plant.plant_output(0.0, xs, us, SMOOTH).shape == (5, 6)


def test_bad_shapes_are_refused_with_the_argument_named():
    with pytest.raises(ValueError, match="state x"):
        plant.plant_rhs(0.0, np.zeros(12), [0.0, 0.0], IDEAL)
    with pytest.raises(ValueError, match="input u"):
        plant.plant_rhs(0.0, np.zeros(13), [0.0], IDEAL)
    with pytest.raises(ValueError, match="plate motion u"):
        plant.ball_rhs(0.0, np.zeros(5), np.zeros(4), IDEAL)


# ---- python-control ---------------------------------------------------------------------------
def test_iosys_simulated_by_python_control_follows_the_plant():
    import control as ct

    sys = plant.as_iosys(IDEAL)
    assert tuple(sys.state_labels) == plant.STATE_NAMES
    assert tuple(sys.input_labels) == plant.INPUT_NAMES
    assert tuple(sys.output_labels) == plant.OUTPUT_NAMES
    x0 = np.zeros(kn.N_CONTINUOUS)
    x0[[kn.S_X, kn.S_Y, kn.S_VX]] = [0.02, -0.01, 0.05]
    t = np.linspace(0.0, 0.1, 11)
    u = np.tile([[2.0], [-1.5]], (1, t.size))
    resp = ct.input_output_response(sys, t, u, x0, solve_ivp_method="DOP853",
                                    solve_ivp_kwargs={"rtol": 1e-11, "atol": 1e-13})
    pl = sim.Plant(IDEAL, ball_pos=(0.02, -0.01), ball_vel=(0.05, 0.0))
    pl.step([2.0, -1.5], 100)
    np.testing.assert_allclose(resp.states[:, -1], pl.state[:kn.N_CONTINUOUS], atol=1e-9)
    np.testing.assert_allclose(resp.outputs[0:2, -1], pl.tilt(), atol=1e-10)
    # the modes travel in the system's params: the gearbox in its play turns the motor only
    free = plant.as_iosys(FULL, plant.Modes(contact=(0.0, 0.0)))
    x1 = np.zeros(kn.N_CONTINUOUS)
    dx = free.dynamics(0.0, x1, [5.0, 5.0])
    assert np.all(dx[kn.S_WM:kn.S_WM + 2] > 0.0) and np.all(dx[kn.S_WC:kn.S_WC + 2] == 0.0)
    dx = free.dynamics(0.0, x1, [5.0, 5.0], params={"modes": plant.Modes()})
    assert np.all(dx[kn.S_WC:kn.S_WC + 2] > 0.0)
