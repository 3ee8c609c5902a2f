"""Tests of ballplate.model.dynamics (and its kernels) against independent references.

* an independent symbolic derivation: the Lagrangian of a sphere rolling on the
  moving plate, with the two rolling constraints through Lagrange multipliers
  (sympy), solved numerically on random states;
* the incline formula g sin(beta) / (1 + I / (m r^2)) and the paper's eq. 4 as the
  small-angle limit (the linear models: test_linear.py);
* finite-difference Jacobians, the printed eq. 11 matrix, the rod-length
  constraint of the linkage and the small-angle eq. 1.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ballplate import BallParams, RigParams
from ballplate.model import dynamics as dyn
from ballplate.model import kernels as kn

IDEAL = RigParams().ideal()


def _rig(radius=0.0127, mass=0.0674, ratio=0.4, h=0.010) -> RigParams:
    p = RigParams().ideal()
    return p.replace(ball=BallParams(radius=radius, mass=mass, inertia_ratio=ratio),
                     plate=replace(p.plate, surface_offset=h))


# ---- constant tilt -------------------------------------------------------------------
@pytest.mark.parametrize("ratio", [0.4, 2.0 / 3.0])
@pytest.mark.parametrize("beta", [-0.2, -0.01, 0.003, 0.1, 0.2])
def test_constant_tilt_acceleration_is_incline_formula(ratio, beta):
    p = _rig(ratio=ratio)
    acc = dyn.ball_acceleration(p, [0.03, -0.02], [0.0, 0.0], [0.0, beta], [0, 0], [0, 0])
    expected = p.g * math.sin(beta) / (1.0 + ratio)
    assert abs(acc[0] - expected) <= 1e-9
    assert abs(acc[1]) <= 1e-12


def test_alpha_tilt_accelerates_toward_minus_y():
    acc = dyn.ball_acceleration(IDEAL, [0, 0], [0, 0], [0.05, 0.0], [0, 0], [0, 0])
    assert acc[1] == pytest.approx(-IDEAL.g * math.sin(0.05) / 1.4, abs=1e-12)
    assert abs(acc[0]) < 1e-15


def test_fixed_tilt_with_both_angles_is_gravity_along_the_plate():
    # R = Ry(beta) Rx(alpha): gravity in plate components is -g * (third row of R)
    a, b = 0.13, -0.08
    acc = dyn.ball_acceleration(IDEAL, [0.05, 0.02], [0, 0], [a, b], [0, 0], [0, 0])
    R = dyn.plate_rotation([a, b])
    g_plate = R.T @ np.array([0.0, 0.0, -IDEAL.g])
    np.testing.assert_allclose(acc, g_plate[:2] / 1.4, atol=1e-12)


# ---- symbolic Lagrangian ----------------------------------------------------------------
@pytest.fixture(scope="module")
def lagrangian():
    """Equations of motion of the rolling ball from its Lagrangian (independent of dynamics.py).

    Generalised coordinates: the ball centre's plate coordinates x, y and the
    ball's orientation relative to the plate (body ZYX Euler angles); the plate
    angles alpha(t), beta(t) are prescribed.  L = T - V with
    T = m |v_G|^2 / 2 + I |omega_B|^2 / 2 (inertial velocities), V = m g z_G.
    Rolling without slipping (contact-point velocities of ball and plate equal,
    two plate-frame components) enters with Lagrange multipliers:
    d/dt dL/dq_dot - dL/dq = sum_j lambda_j d c_j / d q_dot.
    """
    sp = pytest.importorskip("sympy")
    from sympy.physics.vector import Point, ReferenceFrame, dynamicsymbols

    t = dynamicsymbols._t
    x, y, p1, p2, p3, al, be = dynamicsymbols("x y p1 p2 p3 alpha beta")
    m, r, h, inertia, g = sp.symbols("m r h I g", positive=True)
    N = ReferenceFrame("N")
    A = N.orientnew("A", "Axis", [be, N.y])
    P = A.orientnew("P", "Axis", [al, A.x])  # plate: R = Ry(beta) Rx(alpha)
    B = P.orientnew("B", "Body", [p1, p2, p3], "ZYX")
    O = Point("O")
    O.set_vel(N, 0)
    pos = x * P.x + y * P.y + (r + h) * P.z  # ball centre from the rotation centre
    v_g = pos.dt(N)
    w_b = B.ang_vel_in(N)
    T = sp.Rational(1, 2) * m * (v_g & v_g) + sp.Rational(1, 2) * inertia * (w_b & w_b)
    V = m * g * (pos & N.z)
    L = T - V
    w_p = P.ang_vel_in(N)
    slip = v_g + (w_b ^ (-r * P.z)) - (w_p ^ (x * P.x + y * P.y + h * P.z))
    cons = [slip & P.x, slip & P.y]
    q = [x, y, p1, p2, p3]
    lam = sp.symbols("l1 l2")
    eqs = []
    for qi in q:
        qdi = qi.diff(t)
        eqs.append(sp.diff(sp.diff(L, qdi), t) - sp.diff(L, qi)
                   - sum(lj * sp.diff(c, qdi) for lj, c in zip(lam, cons, strict=True)))
    eqs += [sp.diff(c, t) for c in cons]
    Q = sp.symbols("X Y P1 P2 P3")
    QD = sp.symbols("Xd Yd P1d P2d P3d")
    QDD = sp.symbols("Xdd Ydd P1dd P2dd P3dd")
    a0, a1, a2, b0, b1, b2 = sp.symbols("a0 a1 a2 b0 b1 b2")
    sub_d = {al.diff(t, 2): a2, al.diff(t): a1, be.diff(t, 2): b2, be.diff(t): b1}
    for qi, s1, s2 in zip(q, QD, QDD, strict=True):
        sub_d[qi.diff(t, 2)] = s2
        sub_d[qi.diff(t)] = s1
    sub_q = {**dict(zip(q, Q, strict=True)), al: a0, be: b0}

    def num(e):
        return e.subs(sub_d).subs(sub_q)

    E = sp.Matrix([num(e) for e in eqs])
    unknowns = list(QDD) + list(lam)
    M = E.jacobian(unknowns)
    f = -E.subs({u: 0 for u in unknowns})
    args = [m, r, h, inertia, g, *Q, *QD, a0, a1, a2, b0, b1, b2]
    eom = sp.lambdify(args, [M, f], "numpy", cse=True)
    w_rel = B.ang_vel_in(P)
    W = sp.Matrix([num(w_rel & P.x), num(w_rel & P.y), num(w_rel & P.z)])
    rates = sp.lambdify(list(Q), W.jacobian(list(QD[2:])), "numpy")
    spin_dot = sp.lambdify([*Q, *QD, *QDD], num(sp.diff(w_rel & P.z, t)), "numpy")
    return eom, rates, spin_dot


@pytest.mark.parametrize("ratio,radius,h", [(0.4, 0.0127, 0.010), (2.0 / 3.0, 0.02, 0.035)])
def test_matches_symbolic_lagrangian_on_random_states(lagrangian, ratio, radius, h):
    eom, rates, spin_dot = lagrangian
    p = _rig(radius=radius, ratio=ratio, h=h)
    m, r, g = p.ball.mass, p.ball.radius, p.g
    inertia = ratio * m * r * r
    rng = np.random.default_rng(20190103)
    for _ in range(25):
        pos = rng.uniform(-0.14, 0.14, 2)
        vel = rng.uniform(-0.4, 0.4, 2)
        tilt = rng.uniform(-0.2, 0.2, 2)
        rate = rng.uniform(-3.0, 3.0, 2)
        accel = rng.uniform(-40.0, 40.0, 2)
        spin = rng.uniform(-30.0, 30.0)
        euler = rng.uniform(-1.0, 1.0, 3)
        # Euler-angle rates that realise the rolling constraint and the spin
        w_rel = np.array([-vel[1] / r, vel[0] / r, spin])
        euler_d = np.linalg.solve(np.array(rates(pos[0], pos[1], *euler), float), w_rel)
        M, f = eom(m, r, h, inertia, g, pos[0], pos[1], *euler, vel[0], vel[1], *euler_d,
                   tilt[0], rate[0], accel[0], tilt[1], rate[1], accel[1])
        sol = np.linalg.solve(np.array(M, float), np.array(f, float).ravel())
        ours = dyn.ball_acceleration(p, pos, vel, tilt, rate, accel, spin)
        np.testing.assert_allclose(ours, sol[:2], rtol=1e-10, atol=1e-10)
        ref_spin = spin_dot(pos[0], pos[1], *euler, vel[0], vel[1], *euler_d, *sol[:5])
        ours_spin = dyn.spin_acceleration(p, pos, vel, tilt, rate, accel, spin)
        assert abs(ours_spin - ref_spin) <= 1e-10 * max(1.0, abs(ref_spin))


def test_vectorised_over_leading_dimensions():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-0.1, 0.1, (4, 3, 2))
    vel = rng.uniform(-0.1, 0.1, (4, 3, 2))
    tilt = rng.uniform(-0.1, 0.1, (3, 2))
    out = dyn.ball_acceleration(IDEAL, pos, vel, tilt, [0.5, -0.2], [3.0, 1.0])
    assert out.shape == (4, 3, 2)
    one = dyn.ball_acceleration(IDEAL, pos[2, 1], vel[2, 1], tilt[1], [0.5, -0.2], [3.0, 1.0])
    np.testing.assert_array_equal(out[2, 1], one)


def test_bad_shapes_are_rejected_with_the_argument_name():
    with pytest.raises(ValueError, match="tilt_rate"):
        dyn.ball_acceleration(IDEAL, [0, 0], [0, 0], [0, 0], [0, 0, 0], [0, 0])


# ---- eq. 4: the small-angle limit (the linear models: test_linear.py) ---------------
def test_small_angle_limit_is_eq4():
    # at small tilts, rates and speeds the nonlinear model approaches eq. 4 to first order
    rng = np.random.default_rng(11)
    r, h, g = IDEAL.ball.radius, IDEAL.plate.surface_offset, IDEAL.g
    for scale in (1e-2, 1e-3, 1e-4):
        pos = rng.uniform(-0.1, 0.1, 2)
        vel = scale * rng.uniform(-1, 1, 2)
        tilt = scale * rng.uniform(-1, 1, 2)
        rate = scale * rng.uniform(-1, 1, 2)
        accel = scale * rng.uniform(-1, 1, 2)
        acc = dyn.ball_acceleration(IDEAL, pos, vel, tilt, rate, accel)
        eq4_x = (g * tilt[1] - (1.4 * r + h) * accel[1]) / 1.4
        eq4_y = (-g * tilt[0] + (1.4 * r + h) * accel[0]) / 1.4
        # eq. 4 is the first-order part: the remainder is second order in the small
        # quantities (e.g. the Euler term y * Omega_dot_z ~ y (beta_dd alpha + beta_d
        # alpha_d), the centripetal terms ~ Omega^2 q), each below |q| scale^2 / (1 + k)
        err = np.abs(acc - [eq4_x, eq4_y])
        assert np.all(err <= 1.0 * scale * scale)
    acc = dyn.ball_acceleration(IDEAL, [0, 0], [0, 0], [1e-6, 2e-6], [0, 0], [3e-6, -1e-6])
    np.testing.assert_allclose(acc, [(g * 2e-6 + (1.4 * r + h) * 1e-6) / 1.4,
                                     (-g * 1e-6 + (1.4 * r + h) * 3e-6) / 1.4], rtol=1e-9)


def test_nonlinear_axis_symmetry():
    # a ball on the x axis of a plate tilted about Y only stays on the x axis; mirrored
    # states give mirrored accelerations
    rng = np.random.default_rng(5)
    for _ in range(10):
        x, vx, b, bd, bdd = rng.uniform(-0.2, 0.2, 5)
        acc = dyn.ball_acceleration(IDEAL, [x, 0], [vx, 0], [0, b], [0, bd], [0, bdd])
        assert abs(acc[1]) < 1e-15
        mir = dyn.ball_acceleration(IDEAL, [-x, 0], [-vx, 0], [0, -b], [0, -bd], [0, -bdd])
        assert mir[0] == pytest.approx(-acc[0], abs=1e-14)
        y, vy, a, ad, add = rng.uniform(-0.2, 0.2, 5)
        acc = dyn.ball_acceleration(IDEAL, [0, y], [0, vy], [a, 0], [ad, 0], [add, 0])
        assert abs(acc[0]) < 1e-15
        # alpha about X on the y axis is the same motion as beta about Y on the x axis
        # with y -> -x (eq. 4 signs): compare with the x-axis case
        ref = dyn.ball_acceleration(IDEAL, [-y, 0], [-vy, 0], [0, a], [0, ad], [0, add])
        assert acc[1] == pytest.approx(-ref[0], abs=1e-14)


def test_plate_reaction_and_normal_force():
    # level, still plate: the normal force is the weight
    n = dyn.normal_force(IDEAL, [0.05, 0.0], [0.1, 0.0], [0, 0], [0, 0], [0, 0])
    assert n == pytest.approx(IDEAL.ball.mass * IDEAL.g, rel=1e-14)
    # the plate dropping away under the ball faster than gravity: lift-off (N < 0)
    n = dyn.normal_force(IDEAL, [0.1, 0.0], [0, 0], [0, 0], [0, 0], [0, 200.0])
    assert n < 0
    ratios = dyn.ball_reaction_ratio(RigParams())
    assert 0 < ratios["torque"] < 0.05 and 0 < ratios["inertia"] < 0.05


def test_spin_is_driven_only_by_a_moving_plate():
    s = dyn.spin_acceleration(IDEAL, [0.05, 0.02], [0.1, -0.2], [0.1, 0.05], [0, 0], [0, 0], 3.0)
    assert s == 0.0
    s = dyn.spin_acceleration(IDEAL, [0.05, 0.02], [0.1, -0.2], [0.1, 0.05], [1.0, 0.5],
                              [2.0, 3.0], 3.0)
    assert s != 0.0


def test_rolling_resistance_decelerates_along_the_velocity():
    p = IDEAL.replace(imperfections=replace(IDEAL.imperfections, rolling_resistance=2e-3))
    vel = np.array([0.06, -0.08])
    acc = dyn.ball_acceleration(p, [0, 0], vel, [0, 0], [0, 0], [0, 0])
    expected = -2e-3 * p.g / 1.4 * vel / np.linalg.norm(vel)
    np.testing.assert_allclose(acc, expected, rtol=1e-12)


# ---- eq. 11 geometry -----------------------------------------------------------------------
def test_plate_rotation_is_eq11_and_plane_is_eq12():
    a, b = 0.3, -0.2
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    printed = np.array([[cb, sb * sa, sb * ca], [0, ca, -sa], [-sb, cb * sa, cb * ca]])
    np.testing.assert_allclose(dyn.plate_rotation([a, b]), printed, atol=1e-15)
    # eq. 12: X sin(b) cos(a) - Y sin(a) + Z cos(b) cos(a) = 0 for plate points with h = 0
    p0 = IDEAL.replace(plate=replace(IDEAL.plate, surface_offset=0.0))
    w = dyn.ball_center_world(p0, [0.07, -0.03], [a, b])
    w -= IDEAL.ball.radius * printed[:, 2]  # contact point = centre - r n
    assert abs(w[0] * sb * ca - w[1] * sa + w[2] * cb * ca) < 1e-15


def test_ball_center_world_level_and_rotation_centre():
    w = dyn.ball_center_world(IDEAL, [0.05, -0.02], [0.0, 0.0])
    np.testing.assert_allclose(w, [0.05, -0.02, IDEAL.ball.radius], atol=1e-16)
    # rotating about the centre h below the surface keeps the distance to it
    h, r = IDEAL.plate.surface_offset, IDEAL.ball.radius
    w = dyn.ball_center_world(IDEAL, [0.05, -0.02], [0.1, -0.15])
    d = np.linalg.norm(w - [0, 0, -h])
    assert d == pytest.approx(math.sqrt(0.05**2 + 0.02**2 + (r + h) ** 2), rel=1e-14)


# ---- linkage (eq. 1) ------------------------------------------------------------------------
def test_linkage_tends_to_eq1_for_small_angles():
    ratio = dyn.linkage_ratio(IDEAL)
    np.testing.assert_allclose(ratio, [23.0 / 98.0, 23.0 / 98.0], rtol=1e-15)
    for th in (1e-2, 1e-3, 1e-4, 1e-5):
        tilt = dyn.tilt_from_crank(IDEAL, [th, -th])
        rel = np.abs(tilt / (ratio * [th, -th]) - 1.0)
        assert np.all(rel < 1.0 * th)  # the error of eq. 1 is first order in theta
    np.testing.assert_allclose(dyn.linkage_slope(IDEAL, [0.0, 0.0]), ratio, rtol=1e-14)
    assert np.all(np.abs(dyn.tilt_from_crank(IDEAL, [0.0, 0.0])) < 1e-15)


def test_exact_linkage_satisfies_the_rod_length_and_round_trips():
    lk = IDEAL.linkage
    d, L, rod = lk.crank_radius[0], lk.lever_arm[0], lk.rod_length[0]
    theta = np.linspace(-1.0, 1.1, 41)
    th2 = np.stack([theta, theta], -1)
    phi = dyn.tilt_from_crank(IDEAL, th2)[:, 0]
    pin = np.stack([L - d + d * np.cos(theta), -rod + d * np.sin(theta)], -1)
    lever = np.stack([L * np.cos(phi), L * np.sin(phi)], -1)
    np.testing.assert_allclose(np.linalg.norm(lever - pin, axis=-1), rod, rtol=1e-14)
    np.testing.assert_allclose(dyn.crank_from_tilt(IDEAL, dyn.tilt_from_crank(IDEAL, th2)), th2,
                               atol=1e-12)


def test_linkage_derivatives_match_finite_differences():
    theta = np.stack([np.linspace(-1.0, 1.1, 23), np.linspace(1.1, -1.0, 23)], -1)
    e = 1e-5
    fd1 = (dyn.tilt_from_crank(IDEAL, theta + e) - dyn.tilt_from_crank(IDEAL, theta - e)) / (2 * e)
    np.testing.assert_allclose(dyn.linkage_slope(IDEAL, theta), fd1, atol=1e-9)
    fd2 = (dyn.linkage_slope(IDEAL, theta + e) - dyn.linkage_slope(IDEAL, theta - e)) / (2 * e)
    np.testing.assert_allclose(dyn.linkage_curvature(IDEAL, theta), fd2, atol=1e-8)


def test_crank_limits_reach_the_tilt_stops():
    lo, hi = dyn.crank_limits(IDEAL)
    tm = IDEAL.limits.tilt_max
    np.testing.assert_allclose(dyn.tilt_from_crank(IDEAL, lo), [-tm, -tm], atol=1e-13)
    np.testing.assert_allclose(dyn.tilt_from_crank(IDEAL, hi), [tm, tm], atol=1e-13)
    assert np.all(-lo != hi)  # the exact linkage is not odd


def test_linkage_table_matches_the_exact_linkage():
    p = RigParams()
    pk = kn.packed_params(p)
    tab = kn.linkage_table(p, pk)
    lo, hi = dyn.crank_limits(p)
    rng = np.random.default_rng(8)
    for a in range(2):
        d, L, rod = (p.linkage.crank_radius[a], p.linkage.lever_arm[a], p.linkage.rod_length[a])
        for th in rng.uniform(lo[a] - 0.05, hi[a] + 0.05, 300):
            got = np.array(kn.table_core(pk, tab, a, th))
            s, c, f1, f2 = kn.linkage_core(d, L, rod, math.sin(th), math.cos(th))
            ref = np.array([s, c, f1, f2, 1.0 / (pk[kn.P_JM] + pk[kn.P_JP] * f1 * f1),
                            f2 / f1])
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-13)


# ---- motor --------------------------------------------------------------------------------------
def test_motor_torque_saturation_and_dead_zone():
    p = RigParams()
    mo = p.motor
    k_v = mo.gear_efficiency * mo.motor_efficiency * mo.gear_ratio * mo.torque_constant
    k_v /= mo.resistance
    stall = dyn.motor_torque(p, 50.0, 0.0)  # saturated at the voltage limit
    assert stall == pytest.approx(k_v * (mo.voltage_limit - p.imperfections.motor_dead_zone))
    assert dyn.motor_torque(p, 0.5 * p.imperfections.motor_dead_zone, 0.0) == 0.0
    ideal = p.ideal()
    damping = k_v * mo.gear_ratio * mo.back_emf_constant + mo.viscous_friction
    assert dyn.motor_torque(ideal, 3.0, 2.0) == pytest.approx(k_v * 3.0 - damping * 2.0)
