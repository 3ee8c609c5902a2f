"""The shared linearisation (ballplate.model.linear) and the linear models derived from it.

References: finite-difference Jacobians of plant_rhs and ball_rhs; python-control's
linearize of the plant's NonlinearIOSystem; eq. 4's coefficients written out from
the ball's parameters; the formulas of the models each derived model replaced
(the servo model, the actuator model, the ball gain, the LQR's design model, the
estimator's gains), written out here; matrix exponentials for the estimator's
hand-written propagation.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from ballplate import BallParams, RigParams
from ballplate.control.estimate import BallEstimator
from ballplate.model import linear
from ballplate.model import plant as pl
from ballplate.model.kernels import P_JM, P_JP, P_KB, P_KT, packed_params

IDEAL = RigParams().ideal()
_base = RigParams().ideal()
OTHER = _base.replace(  # a hollow ball, a deeper pivot, two different linkages
    ball=BallParams(radius=0.02, mass=0.05, inertia_ratio=2.0 / 3.0),
    plate=replace(_base.plate, surface_offset=0.03),
    linkage=replace(_base.linkage, crank_radius=(0.023, 0.03), lever_arm=(0.098, 0.11)),
)
IX = {n: i for i, n in enumerate(pl.STATE_NAMES)}


def _fd_jacobian(f, x0, u0, eps=1e-6):
    A = np.column_stack([(f(x0 + eps * e, u0) - f(x0 - eps * e, u0)) / (2 * eps)
                         for e in np.eye(x0.size)])
    B = np.column_stack([(f(x0, u0 + eps * e) - f(x0, u0 - eps * e)) / (2 * eps)
                         for e in np.eye(u0.size)])
    return A, B


# ---- the linearisation --------------------------------------------------------------------------
@pytest.mark.parametrize("params", [IDEAL, OTHER], ids=["default", "other"])
@pytest.mark.parametrize("ball_at", [(0.0, 0.0), (0.1, -0.05)])
def test_linearization_is_the_jacobian_of_plant_rhs(params, ball_at):
    lin = linear.linearize(params)
    x0 = np.zeros(13)
    x0[[IX["x"], IX["y"]]] = ball_at  # any ball position on the level plate is at rest
    # (the exact linkage's level tilt is zero to round-off)
    np.testing.assert_allclose(pl.plant_rhs(0.0, x0, np.zeros(2), params), 0.0, atol=1e-15)
    A, B = _fd_jacobian(lambda x, u: pl.plant_rhs(0.0, x, u, params), x0, np.zeros(2))
    np.testing.assert_allclose(lin.A, A, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(lin.B, B, rtol=1e-7, atol=1e-7)
    assert np.count_nonzero(lin.A) == 14 and np.count_nonzero(lin.B) == 6  # nothing missed


def test_python_control_linearize_of_the_iosys_gives_the_same_model():
    import control as ct

    lin = linear.linearize(IDEAL)
    sys = ct.linearize(pl.as_iosys(IDEAL), np.zeros(13), np.zeros(2))
    np.testing.assert_allclose(sys.A, lin.A, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(sys.B, lin.B, rtol=1e-5, atol=1e-5)
    # the readings at level: tilt = (d/L) crank (eq. 1), the ball position itself
    C = np.zeros((6, 13))
    C[0, IX["crank0"]] = C[2, IX["crank0"]] = lin.linkage_ratio[0]
    C[1, IX["crank1"]] = C[3, IX["crank1"]] = lin.linkage_ratio[1]
    C[4, IX["x"]] = C[5, IX["y"]] = 1.0
    np.testing.assert_allclose(sys.C, C, atol=1e-8)


def test_imperfections_are_not_in_the_linearization():
    full, ideal = linear.linearize(RigParams()), linear.linearize(IDEAL)
    np.testing.assert_array_equal(full.A, ideal.A)
    np.testing.assert_array_equal(full.B, ideal.B)


def test_linearization_is_cached_and_read_only():
    lin = linear.linearize(IDEAL)
    assert linear.linearize(RigParams().ideal()) is lin
    with pytest.raises(ValueError, match="read-only"):
        lin.A[0, 0] = 1.0
    A, B = lin.ss()
    A[0, 0] = 1.0
    assert lin.A[0, 0] == 0.0 and B.flags.writeable


def test_full_model_is_servo_then_linkage_then_eq4():
    # transfer function voltage -> ball position of the 13-state model equals the servo
    # (voltage -> tilt) times eq. 4 (tilt -> position, (k - c s^2) / s^2), with eq. 4's signs
    lin = linear.linearize(OTHER)
    k, c = lin.tilt_gain, lin.tilt_accel_gain
    for w in (0.3, 2.0, 15.0, 80.0):
        s = 1j * w
        G = np.linalg.solve(s * np.eye(13) - lin.A, lin.B)  # (13, 2) state responses
        for axis, row, sign in ((1, IX["x"], 1.0), (0, IX["y"], -1.0)):
            sm = linear.servo_model(OTHER, axis)
            servo = sm.gain / (s * (sm.tau * s + 1.0))
            assert G[row, axis] == pytest.approx(sign * servo * (k - c * s * s) / (s * s),
                                                 rel=1e-10)
            assert G[row, 1 - axis] == 0.0  # eq. 4 decouples the axes


# ---- eq. 4 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [IDEAL, OTHER], ids=["solid", "hollow"])
def test_eq4_coefficients_from_the_ball(params):
    b, h, g = params.ball, params.plate.surface_offset, params.g
    k = b.inertia / (b.mass * b.radius**2)
    lin = linear.linearize(params)
    assert lin.tilt_gain == pytest.approx(g / (1.0 + k), rel=1e-15)
    assert lin.tilt_accel_gain == pytest.approx(((1.0 + k) * b.radius + h) / (1.0 + k), rel=1e-15)
    assert linear.ball_gain(params) == lin.tilt_gain


def test_eq4_for_the_solid_ball_signs_included():
    A, B = linear.linear_model(IDEAL)
    r, h, g = IDEAL.ball.radius, IDEAL.plate.surface_offset, IDEAL.g
    # eq. 4: 7/5 x_dd + (7/5 r + h) beta_dd = g beta ; 7/5 y_dd - (7/5 r + h) alpha_dd = -g alpha
    assert 1.4 * A[1, 6] == pytest.approx(g)
    assert 1.4 * B[1, 1] == pytest.approx(-(1.4 * r + h))
    assert 1.4 * A[3, 4] == pytest.approx(-g)
    assert 1.4 * B[3, 0] == pytest.approx(1.4 * r + h)
    assert linear.ball_gain(IDEAL) == pytest.approx(5.0 / 7.0 * g, rel=1e-15)


def _ball_and_tilts(p, state, u):
    """eq. 4's state [x, xd, y, yd, alpha, alpha_d, beta, beta_d], input [alpha_dd, beta_dd],
    through the nonlinear ball_rhs."""
    motion = np.concatenate([state[[4, 6]], state[[5, 7]], u])
    d = pl.ball_rhs(0.0, np.array([state[0], state[2], state[1], state[3], 0.0]), motion, p)
    return np.array([state[1], d[2], state[3], d[3], state[5], u[0], state[7], u[1]])


@pytest.mark.parametrize("params", [IDEAL, OTHER], ids=["solid", "hollow"])
def test_linear_model_is_the_jacobian_of_ball_rhs_at_rest(params):
    A, B = linear.linear_model(params)
    Afd, Bfd = _fd_jacobian(lambda x, u: _ball_and_tilts(params, x, u), np.zeros(8), np.zeros(2))
    np.testing.assert_allclose(A, Afd, atol=1e-8)
    np.testing.assert_allclose(B, Bfd, atol=1e-8)


def test_axis_models_are_blocks_of_eq4_and_mirror_each_other():
    Ax, Bx = linear.axis_model(IDEAL, "x")
    Ay, By = linear.axis_model(IDEAL, "y")
    A, B = linear.linear_model(IDEAL)
    ix, iy = [0, 1, 6, 7], [2, 3, 4, 5]
    np.testing.assert_array_equal(Ax, A[np.ix_(ix, ix)])
    np.testing.assert_array_equal(Bx, B[np.ix_(ix, [1])])
    np.testing.assert_array_equal(Ay, A[np.ix_(iy, iy)])
    np.testing.assert_array_equal(By, B[np.ix_(iy, [0])])
    # mirror symmetry: the y axis is the x axis with the tilt (state and input) negated
    flip = np.diag([1.0, 1.0, -1.0, -1.0])
    np.testing.assert_allclose(Ay, flip @ Ax @ flip)
    np.testing.assert_allclose(By, -(flip @ Bx))
    with pytest.raises(ValueError, match="axis"):
        linear.axis_model(IDEAL, "z")


# ---- the servo model (inner PID design) ----------------------------------------------------------
@pytest.mark.parametrize("params", [RigParams(), OTHER], ids=["default", "other"])
def test_servo_model_equals_the_formula_it_replaced(params):
    for axis in (0, 1):
        m = params.motor
        ratio = float(params.linkage.ratio[axis])
        eta = m.gear_efficiency * m.motor_efficiency
        k_torque = eta * m.gear_ratio * m.torque_constant / m.resistance
        b_total = m.viscous_friction + k_torque * m.gear_ratio * m.back_emf_constant
        j_total = m.inertia + params.plate.inertia * ratio**2
        sm = linear.servo_model(params, axis)
        assert sm.gain == ratio * k_torque / b_total
        assert sm.tau == j_total / b_total


def test_servo_model_is_the_engaged_axis_of_the_full_linearization():
    lin = linear.linearize(OTHER)
    for a in (0, 1):
        # the axis's motor block (it does not depend on the ball or the other axis)
        idx = [IX[f"motor{a}"], IX[f"motor_rate{a}"], IX[f"crank{a}"], IX[f"crank_rate{a}"]]
        others = [i for i in range(13) if i not in idx]
        assert np.all(lin.A[np.ix_(idx, others)] == 0.0) and np.all(lin.B[idx, 1 - a] == 0.0)
        Am, Bm = lin.A[np.ix_(idx, idx)], lin.B[idx, a:a + 1]
        # the gearbox in contact: motor side = crank, x = T z with z = (crank, crank_rate)
        T = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
        Ti = np.linalg.pinv(T)
        Az = Ti @ Am @ T
        np.testing.assert_allclose(Am @ T, T @ Az, atol=1e-12)  # an invariant subspace
        np.testing.assert_allclose(Bm, T @ Ti @ Bm, atol=1e-12)
        n = lin.linkage_ratio[a]
        A, B = linear.servo_model(OTHER, a).ss()  # in tilt = n crank (eq. 1)
        np.testing.assert_allclose(A, Az, rtol=1e-13)
        np.testing.assert_allclose(B, n * Ti @ Bm, rtol=1e-13)


def test_servo_state_space_equals_the_actuator_model_it_replaced():
    # the deleted dynamics.actuator_model built the same model from the kernels' packed
    # constants, whose damping is summed in another order (equal to round-off)
    for params in (IDEAL, OTHER):
        p = packed_params(params)
        n = params.linkage.ratio[0]
        j = p[P_JM] + p[P_JP] * n * n
        A_old = np.array([[0.0, 1.0], [0.0, -p[P_KB] / j]])
        B_old = np.array([[0.0], [n * p[P_KT] / j]])
        A, B = linear.servo_model(params, 0).ss()
        np.testing.assert_allclose(A, A_old, rtol=1e-14, atol=0)
        np.testing.assert_allclose(B, B_old, rtol=1e-14, atol=0)


# ---- the estimator's and the LQR's model ---------------------------------------------------------
@pytest.mark.parametrize("params", [RigParams(), OTHER], ids=["default", "other"])
def test_estimator_model_and_ball_gain_equal_the_formulas_they_replaced(params):
    k = params.ball.inertia_ratio
    old_gain = params.g / (1.0 + k)  # dynamics.tilt_gain
    old_shift = ((1.0 + k) * params.ball.radius + params.plate.surface_offset) / (1.0 + k)
    m = linear.estimator_model(params)
    assert m.gain == old_gain and m.shift == old_shift
    assert linear.ball_gain(params) == old_gain
    np.testing.assert_array_equal(m.A, [[0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_array_equal(m.B, [[0.0], [old_gain]])
    est = BallEstimator(params)
    assert (est.k, est.c) == (old_gain, old_shift)


def test_estimator_model_is_eq4_in_the_shifted_position():
    # s = x + c beta obeys s_dd = k beta along any solution of eq. 4's x axis
    m = linear.estimator_model(OTHER)
    A4, B4 = linear.axis_model(OTHER, "x")
    rng = np.random.default_rng(2)
    for _ in range(5):
        z, u = rng.normal(size=4), rng.normal()
        dz = A4 @ z + B4[:, 0] * u  # (x_d, x_dd, beta_d, beta_dd)
        s_dd = dz[1] + m.shift * u  # beta_dd = u
        assert s_dd == pytest.approx(m.gain * z[2], rel=1e-13)


def test_axis_design_model_equals_the_formula_it_replaced():
    from scipy.signal import cont2discrete

    params = RigParams()
    k = params.g / (1.0 + params.ball.inertia_ratio)
    for dt, tau in ((0.02, 0.05), (1.0 / 30.0, 0.031)):
        Ac = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, k, 0.0], [0.0, 0.0, -1.0 / tau, 0.0],
                       [1.0, 0.0, 0.0, 0.0]])
        Bc = np.array([[0.0], [0.0], [1.0 / tau], [0.0]])
        Ad, Bd, *_ = cont2discrete((Ac, Bc, np.eye(4), np.zeros((4, 1))), dt, method="zoh")
        A, B = linear.axis_design_model(params, dt, tau)
        np.testing.assert_array_equal(A, Ad)
        np.testing.assert_array_equal(B, Bd)


def test_estimator_propagation_is_the_exact_discretisation_of_its_model():
    params = RigParams()
    m = linear.estimator_model(params)
    est = BallEstimator(params)
    times = [0.0, 0.013, 0.02, 0.041, 0.06]
    tilts = [(0.01, -0.02), (0.015, 0.0), (-0.01, 0.01), (0.0, 0.03), (0.005, 0.005)]
    for t, tilt in zip(times, tilts, strict=True):
        est.record_tilt(t, np.array(tilt))
    x0 = np.array([[0.01, -0.1], [-0.02, 0.05]])  # per axis (s, s_dot)
    got = est._propagate_mean(x0, 0.005, 0.055)

    # reference: the model with the axis tilt linear between samples, as an augmented
    # system (x, u, u_dot) through one matrix exponential per segment
    def axis_tilt(t):
        a = np.interp(t, times, [v[0] for v in tilts])
        b = np.interp(t, times, [v[1] for v in tilts])
        return np.array([b, -a])  # (u_x, u_y) = (beta, -alpha)

    knots = [0.005, 0.013, 0.02, 0.041, 0.055]
    want = x0.copy()
    for t0, t1 in zip(knots[:-1], knots[1:], strict=True):
        h = t1 - t0
        M = np.zeros((4, 4))
        M[0:2, 0:2], M[0:2, 2:3], M[2, 3] = m.A, m.B, 1.0
        E = scipy.linalg.expm(M * h)
        u0, u1 = axis_tilt(t0), axis_tilt(t1)
        for i in (0, 1):
            want[i] = (E @ np.array([*want[i], u0[i], (u1[i] - u0[i]) / h]))[0:2]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    # covariance: Van Loan's discretisation of white acceleration noise on the same model
    q, h = est.config.accel_psd, 0.037
    P0 = np.stack([np.array([[2e-7, 1e-7], [1e-7, 3e-4]]), np.array([[1e-7, 0.0], [0.0, 1e-4]])])
    Qc = q * np.array([[0.0, 0.0], [0.0, 1.0]])
    V = scipy.linalg.expm(np.block([[-m.A, Qc], [np.zeros((2, 2)), m.A.T]]) * h)
    F = V[2:, 2:].T
    Qd = F @ V[:2, 2:]
    np.testing.assert_allclose(est._propagate_cov(P0, h), F @ P0 @ F.T + Qd, rtol=1e-12)
