"""PID unit cases, design checks against python-control, LQR cost = Riccati prediction."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
import scipy.linalg

from ballplate.control.cascade import CascadePID
from ballplate.control.design import (
    axis_to_tilt,
    ball_gain,
    design_inner_pid,
    design_outer_pid,
    loop_delay,
    servo_model,
    tilt_to_axis,
)
from ballplate.control.estimate import Estimate
from ballplate.control.lqr import LQRController, design_lqr
from ballplate.control.pid import PID, PIDGains
from ballplate.control.reference import RefPoint
from ballplate.control.registry import make_controller
from ballplate.errors import ControlError
from ballplate.model.linear import estimator_model
from ballplate.model.params import RigParams

P = RigParams()


def test_proportional_and_integral_terms():
    pid = PID(PIDGains(kp=2.0, ki=0.5, b=0.5), dt=0.1)
    u = [pid.update(r=1.0, y=0.2) for _ in range(10)]
    # u_n = kp (b r - y) + I_0 + ki n dt e (integral updated after the output), with the
    # bumpless start I_0 = kp (1 - b) y: the output would be 0 had r been at y
    for n, un in enumerate(u):
        assert un == pytest.approx(2.0 * (0.5 - 0.2) + 2.0 * 0.5 * 0.2 + 0.5 * n * 0.1 * 0.8)


def test_bumpless_start_away_from_the_origin():
    """Setpoint weight b < 1 gives no output at rest away from zero (r = y)."""
    pid = PID(PIDGains(kp=3.0, ki=1.0, kd=0.5, tf=0.05, b=0.3), dt=0.02)
    for _ in range(20):
        assert pid.update(0.05, 0.05) == pytest.approx(0.0, abs=1e-15)


def test_derivative_on_measurement_is_filtered_and_has_no_setpoint_kick():
    kd, tf, dt = 0.3, 0.05, 0.01
    pid = PID(PIDGains(kp=0.0, kd=kd, tf=tf), dt=dt)
    pid.update(0.0, 0.0)
    assert pid.update(5.0, 0.0) == 0.0  # setpoint step: no derivative kick
    u0 = pid.update(5.0, 1.0)  # measurement step of 1
    assert u0 == pytest.approx(-kd / (tf + dt))
    # then decays geometrically (backward Euler of kd s / (1 + tf s)), pole tf / (tf + dt)
    u1 = pid.update(5.0, 1.0)
    assert u1 / u0 == pytest.approx(tf / (tf + dt))
    # impulse-response area equals -kd (the filter's DC gain times the unit step in y)
    total = u0 + u1 + sum(pid.update(5.0, 1.0) for _ in range(2000))
    assert total * 1.0 == pytest.approx(-kd / dt, rel=1e-6)


def _saturated_run(antiwindup, aw_on=True):
    """Integrator plant y' = u with |u| <= 1; a big setpoint step; returns y trace, pid."""
    dt = 0.01
    pid = PID(PIDGains(kp=2.0, ki=2.0), dt=dt, u_min=-1.0, u_max=1.0, antiwindup=antiwindup,
              tt=None if aw_on else math.inf)
    y, ys = 0.0, []
    for _ in range(3000):
        u = pid.update(5.0, y)
        y += dt * u
        ys.append(y)
    return np.array(ys), pid


@pytest.mark.parametrize("mode", ["back_calculation", "conditional"])
def test_antiwindup_limits_overshoot_after_saturation(mode):
    ys, pid = _saturated_run(mode)
    ys_naive, _ = _saturated_run("back_calculation", aw_on=False)  # no tracking: windup
    over = ys.max() - 5.0
    over_naive = ys_naive.max() - 5.0
    assert over_naive > 2.0  # the naive PID winds up badly
    assert over < 0.2 * over_naive
    assert abs(ys[-1] - 5.0) < 1e-3


def test_output_and_rate_limits():
    pid = PID(PIDGains(kp=100.0), dt=0.01, u_min=-2.0, u_max=3.0, rate_max=50.0)
    u = [pid.update(10.0 * math.sin(0.3 * k), 0.0) for k in range(300)]
    du = np.diff([0.0, *u])
    assert max(u) <= 3.0 and min(u) >= -2.0
    assert np.max(np.abs(du)) <= 50.0 * 0.01 + 1e-12


def test_bumpless_gain_change():
    """After set_gains the output continues where it was (the integrator absorbs the change)."""
    pid = PID(PIDGains(kp=1.0, ki=0.4), dt=0.02)
    naive = PID(PIDGains(kp=1.0, ki=0.4), dt=0.02)
    y = 0.0
    for k in range(50):
        y = 0.3 * math.sin(0.1 * k)
        u_prev = pid.update(1.0, y)
        naive.update(1.0, y)
    new = PIDGains(kp=4.0, ki=1.5, b=0.5)
    pid.set_gains(new)
    naive.gains = new  # switching without compensation
    u_next = pid.update(1.0, y)  # same r and y
    # only the last integral increment (old ki, already applied) separates the two outputs
    assert u_next == pytest.approx(u_prev + 0.4 * 0.02 * (1.0 - y), abs=1e-12)
    assert abs(naive.update(1.0, y) - u_prev) > 0.5


def test_pid_rejects_bad_settings():
    with pytest.raises(ControlError, match="dt"):
        PID(PIDGains(1.0), dt=0.0)
    with pytest.raises(ControlError, match="antiwindup"):
        PID(PIDGains(1.0), dt=0.1, antiwindup="clamp")


def test_eq16_conversion():
    g = PIDGains.from_paper(Kp=2.0, Ti=4.0, Td=0.5)
    assert (g.kp, g.ki, g.kd) == (2.0, 0.5, 1.0)


def test_inner_design_places_the_poles():
    """Closed loop of servo model + PID (python-control feedback) has the designed poles."""
    d = design_inner_pid(P)
    sm = servo_model(P, 0)
    g = d.gains[0]
    s = ct.tf("s")
    loop = (g.kp + g.ki / s + g.kd * s) * sm.gain / (s * (sm.tau * s + 1))
    poles = np.sort_complex(ct.poles(ct.feedback(loop, 1)))
    w, z, a = d.omega, d.zeta, d.alpha
    want = np.sort_complex(np.roots(np.polymul([1, a * w], [1, 2 * z * w, w * w])))
    np.testing.assert_allclose(poles, want, rtol=1e-6)


def test_outer_design_phase_margin_with_delay_independently():
    """python-control's margin on a Pade-delayed loop confirms the designed phase margin."""
    d = design_outer_pid(P)
    g = d.gains
    k = ball_gain(P)
    s = ct.tf("s")
    num, den = ct.pade(loop_delay(P), 6)
    loop = (g.kp + g.ki / s + g.kd * s / (g.tf * s + 1)) * k / s**2 * ct.tf(num, den)
    gm, pm, wg, wp = ct.margin(loop)
    assert pm == pytest.approx(d.phase_margin_deg, abs=1.0)
    assert pm >= d.phase_margin_deg - 1.0 and gm > 2.0
    # and the loop is closed-loop stable
    assert np.all(np.real(ct.poles(ct.feedback(loop, 1))) < 0)


def test_lqr_gain_matches_scipy_riccati():
    d = design_lqr(P)
    X = scipy.linalg.solve_discrete_are(d.A, d.B, d.Q, d.R)
    K = np.linalg.solve(d.R + d.B.T @ X @ d.B, d.B.T @ X @ d.A)
    np.testing.assert_allclose(d.K, K, rtol=1e-6)
    np.testing.assert_allclose(d.P, X, rtol=1e-6)


def test_simulated_lqr_cost_equals_riccati_prediction():
    """Sum of x'Qx + u'Ru on the linear plant from x0 equals x0' P x0 (dlqr's cost)."""
    d = design_lqr(P)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x0 = rng.normal(size=4) * [0.05, 0.05, 0.02, 0.01]
        x, cost = x0.copy(), 0.0
        for _ in range(5000):
            u = -d.K @ x
            cost += x @ d.Q @ x + u @ d.R @ u
            x = d.A @ x + d.B @ u
        assert cost == pytest.approx(x0 @ d.P @ x0, rel=1e-9)


def _estimate(pos, vel=(0.0, 0.0), tilt=(0.0, 0.0)):
    """An estimate at rest-consistent states: model position p + c u (eq. 4 shift)."""
    u = np.array(tilt_to_axis(np.array(tilt)))
    return Estimate(t=0.0, position=np.array(pos), velocity=np.array(vel), std=np.zeros(2),
                    tilt=np.array(tilt), measured=np.array(pos), fresh=True, status="tracking",
                    model_position=np.array(pos) + estimator_model(P).shift * u,
                    model_velocity=np.array(vel))


@pytest.mark.parametrize("name", ["pid", "lqr", "default"])
def test_controller_signs_follow_eq4(name):
    """Ball beyond the reference in +x -> beta < 0; beyond in +y -> alpha > 0 (eq. 4)."""
    c = make_controller(name, P)
    ref = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    a, b = c.update(0.0, _estimate((0.02, 0.0)), ref)
    assert b < 0 and a == pytest.approx(0.0, abs=1e-12)
    c.reset()
    a, b = c.update(0.0, _estimate((0.0, 0.02)), ref)
    assert a > 0 and b == pytest.approx(0.0, abs=1e-12)


def test_lqr_feedforward_gives_the_reference_acceleration():
    c = LQRController(P)
    ref = RefPoint(np.zeros(2), np.zeros(2), np.array([0.3, -0.2]))
    ux_uy = np.array([0.3, -0.2]) / ball_gain(P)
    tilt = axis_to_tilt(*ux_uy)
    out = c.update(0.0, _estimate((0.0, 0.0), tilt=tilt), ref)
    np.testing.assert_allclose(out, tilt, rtol=1e-12)
    assert tilt_to_axis(out) == pytest.approx(tuple(ux_uy))


@pytest.mark.parametrize(("error", "moving", "integrates"),
                         [(0.001, True, True), (0.003, True, False), (0.003, False, True)])
def test_lqr_integral_rests_while_the_reference_moves_away_from_the_ball(error, moving,
                                                                         integrates):
    """Integral separation: a ball 3 mm behind a moving reference does not wind the
    integral (the feedforward's error, carried past the target as overshoot); 1 mm
    behind, or 3 mm off a reference at rest, it does, by dt times the error."""
    c = LQRController(P)
    v = (0.05, 0.0) if moving else (0.0, 0.0)  # the ball as fast as the reference
    c.update(0.0, _estimate((-error, 0.0), vel=v), RefPoint(np.zeros(2), np.array(v),
                                                            np.zeros(2)))
    assert c.z[0] == pytest.approx(-error * c.design.dt if integrates else 0.0, abs=1e-12)
    assert c.z[1] == 0.0


def test_controller_output_respects_tilt_limit():
    c = CascadePID(P)
    ref = RefPoint(np.array([0.1, 0.1]), np.zeros(2), np.zeros(2))
    for _ in range(500):
        out = c.update(0.0, _estimate((-0.1, -0.1)), ref)
        assert np.all(np.abs(out) <= P.limits.tilt_command_max + 1e-15)


def test_unknown_controller_name():
    from ballplate.errors import RegistryError

    with pytest.raises(RegistryError,
                       match=r"unknown controller 'smc' \(known: pid, lqr, mpc, default"):
        make_controller("smc", P)


# ---- gain overrides (rig file [controller.pid] / [controller.inner] / [controller.lqr]) -------
def test_gain_overrides_replace_only_the_given_gains():
    from ballplate.control.lqr import LQRWeights
    from ballplate.control.registry import GainOverrides

    g = GainOverrides.from_dict({"pid": {"kp": [2.0, 3.0], "b": 1.0},
                                 "inner": {"ki": 100.0}, "lqr": {"pos": 0.002}})
    assert g.table("pid") == {"kp": (2.0, 3.0), "b": (1.0, 1.0)} and "inner" in g
    design = design_outer_pid(P).gains
    pid = make_controller("pid", P, g)
    assert [p.gains.kp for p in pid.pids] == [2.0, 3.0]
    assert [p.gains.b for p in pid.pids] == [1.0, 1.0]
    for p in pid.pids:  # the rest keeps the model-derived values
        assert (p.gains.ki, p.gains.kd, p.gains.tf) == (design.ki, design.kd, design.tf)
    # the overridden P term acts: one sample at r = 0, y = 0.01 from a bumpless start
    out = pid.update(0.0, _estimate((0.01, 0.01)), RefPoint(np.zeros(2), np.zeros(2),
                                                           np.zeros(2)))
    ux, uy = tilt_to_axis(out)
    assert uy / ux == pytest.approx(3.0 / 2.0, rel=1e-9)
    lqr = make_controller("default", P, g)
    want = design_lqr(P, LQRWeights(pos=0.002)).K.ravel()
    np.testing.assert_allclose(lqr.K, want, rtol=1e-12)
    assert not np.allclose(want, design_lqr(P).K.ravel(), rtol=1e-3)
    inner = g.inner_design(P)
    base = design_inner_pid(P)
    assert [x.ki for x in inner.gains] == [100.0, 100.0]
    assert [x.kp for x in inner.gains] == [x.kp for x in base.gains]
    assert GainOverrides().to_dict() == {}
    assert g.to_dict()["pid"] == {"kp": [2.0, 3.0], "b": [1.0, 1.0]}


@pytest.mark.parametrize(("data", "key"), [
    ({"pidd": {"kp": 1.0}}, "'controller.pidd'"),
    ({"pid": {"kq": 1.0}}, "'controller.pid.kq'"),
    ({"pid": {"kp": -1.0}}, "'controller.pid.kp'"),
    ({"inner": {"kd": [1.0, 2.0, 3.0]}}, "'controller.inner.kd'"),
    ({"inner": {"tf": "fast"}}, "'controller.inner.tf'"),
    ({"lqr": {"pos": 0.0}}, "'controller.lqr.pos'"),
    ({"lqr": {"vel": [0.1, 0.1]}}, "'controller.lqr.vel'"),
    ({"lqr": 3}, "'controller.lqr'"),
])
def test_bad_gain_overrides_name_the_key(data, key):
    from ballplate.control.registry import GainOverrides

    with pytest.raises(ControlError) as ei:
        GainOverrides.from_dict(data, source="lab.toml")
    msg = str(ei.value)
    assert msg.startswith("lab.toml: ") and key in msg and "\n" not in msg


def test_dlqr_equals_python_control_dlqr():
    """The LQR's Riccati step gives python-control's dlqr to the last bit, on random systems."""
    import control as ct

    from ballplate.control.lqr import dlqr

    rng = np.random.default_rng(7)
    for n, m in ((2, 1), (4, 1), (5, 2)):
        A = rng.normal(size=(n, n)) * 0.5
        B = rng.normal(size=(n, m))
        Q = np.diag(rng.uniform(0.1, 10.0, n))
        R = np.diag(rng.uniform(0.1, 10.0, m))
        K, P = dlqr(A, B, Q, R)
        K_ct, P_ct, _ = ct.dlqr(A, B, Q, R)
        np.testing.assert_array_equal(K, K_ct)
        np.testing.assert_array_equal(P, P_ct)
        assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0


@pytest.mark.parametrize("scale", [1.0, 0.6, 1.7])
def test_inner_time_constant_equals_python_control_step_response(scale):
    """The closed inner loop's step response matches python-control's (same 63 % grid point)."""
    import math
    from dataclasses import replace

    import control as ct

    from ballplate.control.design import (
        design_inner_pid,
        inner_closed_loop,
        inner_time_constant,
        servo_model,
        step_response,
    )
    from ballplate.model.params import RigParams

    base = RigParams()
    p = base.replace(motor=replace(base.motor, resistance=base.motor.resistance * scale))
    design, sm = design_inner_pid(p), servo_model(p, 0)
    g = design.gains[0]
    s = ct.tf("s")
    plant = sm.gain / (s * (sm.tau * s + 1))
    closed = ct.minreal((g.kp * g.b + g.ki / s) * plant
                        / (1 + (g.kp + g.ki / s + g.kd * s / (g.tf * s + 1)) * plant),
                        verbose=False)
    t = np.linspace(0, 10.0 / design.omega * 10, 4000)
    y_ct = np.asarray(ct.step_response(closed, t).outputs).ravel()
    y = step_response(*inner_closed_loop(sm.gain, sm.tau, g), t)
    np.testing.assert_allclose(y, y_ct, atol=1e-10)
    assert inner_time_constant(p) == float(t[np.argmax(y_ct >= 1.0 - math.exp(-1.0))])


def test_lqr_low_passes_its_command_while_the_reference_rests():
    """Reference at rest, the ball near it: for ``rest_dwell`` the command is the LQR law
    ``v_k`` itself, then it follows ``u_k = u_(k-1) + dt / (tau + dt) (v_k - u_(k-1))``
    (the same law and integral as without the low-pass); reference moving: the law itself."""
    c = LQRController(P)
    plain = LQRController(P)
    plain.rest_smooth_time = 0.0
    tau, dt = c.rest_smooth_time, c.design.dt
    assert tau > 0.0 and c.rest_dwell > 0.0
    a = dt / (tau + dt)
    rest = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    u_prev = np.zeros(2)
    held, n_law, n_low = 0.0, 0, 0
    for k in range(int(c.rest_dwell / dt) + 12):
        est = _estimate((0.001 * (-1) ** k, -0.0005))  # noise-like position, 1 mm
        v = tilt_to_axis(plain.update(0.0, est, rest))
        u = tilt_to_axis(c.update(0.0, est, rest))
        held += dt  # the time near the target at rest, this frame included
        if held >= c.rest_dwell:
            expected = u_prev + a * (np.array(v) - u_prev)
            n_low += 1
        else:
            expected = np.array(v)
            n_law += 1
        np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-15)
        assert c.z == pytest.approx(plain.z, abs=1e-15)
        u_prev = np.array(u)
    assert n_law >= 2 and n_low >= 10
    moving = RefPoint(np.zeros(2), np.array([0.05, 0.0]), np.zeros(2))
    c.reset()
    plain.reset()
    c.rest_dwell = 0.0  # at once: the y axis, at rest, is low-passed from the first frame
    est = _estimate((0.001, 0.0), vel=(0.05, 0.0))
    u, v = c.update(0.0, est, moving), plain.update(0.0, est, moving)
    assert tilt_to_axis(u)[0] == pytest.approx(tilt_to_axis(v)[0], abs=1e-15)
    assert tilt_to_axis(u)[1] == pytest.approx(a * tilt_to_axis(v)[1], abs=1e-15)


def test_lqr_rest_dwell_starts_again_when_the_ball_leaves_the_band():
    """The dwell counts frames near a target at rest in a row: a frame 3 mm off (out of
    ``integral_band``) or a moving reference starts it again, so a ball that overshoots out
    of the band gets the law itself for ``rest_dwell`` after it comes back."""
    c = LQRController(P)
    plain = LQRController(P)
    plain.rest_smooth_time = 0.0
    dt = c.design.dt
    rest = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    moving = RefPoint(np.zeros(2), np.array([0.01, 0.01]), np.zeros(2))
    near, far = _estimate((0.001, 0.001)), _estimate((0.003, 0.003))
    n = int(round(c.rest_dwell / dt))
    for interrupt in (far, None):
        c.reset()
        plain.reset()
        for _ in range(n - 2):
            c.update(0.0, near, rest)
            plain.update(0.0, near, rest)
        if interrupt is not None:  # out of the band for one frame
            c.update(0.0, interrupt, rest)
            plain.update(0.0, interrupt, rest)
        else:  # the reference moves for one frame
            c.update(0.0, near, moving)
            plain.update(0.0, near, moving)
        for _ in range(n - 2):  # fewer than rest_dwell in a row since: still the law
            u, v = c.update(0.0, near, rest), plain.update(0.0, near, rest)
            np.testing.assert_array_equal(u, v)
        for _ in range(4):  # rest_dwell in a row: the low-pass
            u, v = c.update(0.0, near, rest), plain.update(0.0, near, rest)
        assert not np.allclose(u, v, rtol=0.0, atol=1e-12)


def test_lqr_gives_its_law_at_once_to_a_ball_far_from_a_target_at_rest():
    """The rest low-pass is for a ball near its target only: 3 mm off (a push, an
    overshoot), at rest or rolling, the command is the law itself."""
    rest = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    for est in (_estimate((0.003, 0.0)), _estimate((-0.003, 0.0), vel=(0.2, 0.0))):
        c = LQRController(P)
        plain = LQRController(P)
        plain.rest_smooth_time = 0.0
        u, v = tilt_to_axis(c.update(0.0, est, rest)), tilt_to_axis(plain.update(0.0, est, rest))
        assert u[0] == pytest.approx(v[0], abs=1e-15) and u[0] != 0.0


@pytest.mark.parametrize("dwell", [LQRController.rest_dwell, 0.0, 0.04])
def test_the_compiled_lqr_step_is_the_python_step_bit_for_bit(dwell):
    """``LQRController.compiled`` gives the same commands, integrals and last outputs as
    the Python law over random estimates and references: moving, at rest (the low-pass,
    after ``rest_dwell``: the default, none, two frames), saturating (rate and tilt
    limits), with and without the filter's shifted states."""
    rng = np.random.default_rng(0)
    fast, ref = LQRController(P), LQRController(P)
    fast.rest_dwell = ref.rest_dwell = dwell
    ref.compiled = False
    for k in range(4000):
        if k % 400 == 0:
            fast.reset()
            ref.reset()
        s = 10.0 ** rng.uniform(-4, -1)
        pos, vel = rng.normal(0.0, s, 2), rng.normal(0.0, s, 2)
        shifted = k % 3 != 0
        est = Estimate(t=0.0, position=pos, velocity=vel, std=np.zeros(2),
                       tilt=rng.normal(0.0, 0.02, 2), measured=pos, fresh=True,
                       status="tracking",
                       model_position=pos + rng.normal(0.0, 1e-4, 2) if shifted else None,
                       model_velocity=vel if shifted else None)
        still = rng.random() < 0.5
        point = RefPoint(rng.normal(0.0, s, 2),
                         np.zeros(2) if still else rng.normal(0.0, 0.05, 2),
                         np.zeros(2) if still and rng.random() < 0.7 else rng.normal(0, 0.3, 2))
        a, b = fast.update(0.0, est, point), ref.update(0.0, est, point)
        assert a.tobytes() == b.tobytes()
        assert fast.z == ref.z and fast.u == ref.u
        assert fast._st.tobytes() == ref._st.tobytes()


def test_lqr_held_carries_the_dwell_to_another_controller():
    """``held`` is each axis's time near a target at rest; a controller given another's
    ``z``, ``u`` and ``held`` (the dashboard's bumpless gain change) goes on exactly as it
    would have, low-pass included."""
    a, b = LQRController(P), LQRController(P)
    rest = RefPoint(np.zeros(2), np.zeros(2), np.zeros(2))
    near = _estimate((0.001, -0.0005))
    n = int(round(a.rest_dwell / a.design.dt)) + 3
    for _ in range(n):
        a.update(0.0, near, rest)
    assert a.held == pytest.approx([n * a.design.dt] * 2, rel=1e-9)
    b.z, b.u, b.held = a.z, a.u, a.held
    np.testing.assert_array_equal(a.update(0.0, near, rest), b.update(0.0, near, rest))
